// Host tests of the plain-serial frames. The golden bytes are also decoded by test/test_servo_bridge_link.py,
// so the firmware and lidar_sweep.servo_link cannot drift apart.
#include <gtest/gtest.h>
#include <string.h>

#include "servo_frame.h"

using namespace sweep;

TEST(Crc, KnownCheckValue) {
  const uint8_t data[] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
  EXPECT_EQ(crc16_ccitt(data, sizeof data), 0x29B1);  // CRC-16/CCITT-FALSE check value
}

TEST(Frame, SampleGolden) {
  uint8_t buf[SAMPLE_FRAME_LEN];
  uint8_t n = encode_sample(buf, 7, 0x12345678u, 321, 3200, -1745);
  ASSERT_EQ(n, 17);
  const uint8_t golden[] = {0xA5, 0x5A, 0x01, 0x0B, 0x07, 0x78, 0x56, 0x34, 0x12,
                            0x41, 0x01, 0x80, 0x0C, 0x2F, 0xF9, 0x00, 0x00};
  EXPECT_EQ(memcmp(buf, golden, 15), 0);
  uint16_t crc = crc16_ccitt(buf + 2, 13);
  EXPECT_EQ(buf[15], crc & 0xFF);
  EXPECT_EQ(buf[16], crc >> 8);
  printf("golden sample frame:");
  for (int i = 0; i < n; ++i) printf(" %02X", buf[i]);
  printf("\n");
}

TEST(Frame, LogTruncatesAndChecksCapacity) {
  uint8_t buf[200];
  uint8_t n = encode_log(buf, sizeof buf, LOG_WARN, "hello");
  EXPECT_EQ(n, 5 + 7);
  EXPECT_EQ(buf[3], 6);
  EXPECT_EQ(buf[4], LOG_WARN);
  EXPECT_EQ(memcmp(buf + 5, "hello", 5), 0);
  EXPECT_EQ(encode_log(buf, 8, LOG_INFO, "hello"), 0);
  char long_text[300];
  memset(long_text, 'a', sizeof long_text - 1);
  long_text[sizeof long_text - 1] = 0;
  EXPECT_EQ(encode_log(buf, sizeof buf, LOG_INFO, long_text), LOG_TEXT_MAX + 7);
}
