#include "servo_frame.h"

namespace sweep {

uint16_t crc16_ccitt(const uint8_t* data, size_t n, uint16_t crc) {
  for (size_t i = 0; i < n; ++i) {
    crc ^= (uint16_t)data[i] << 8;
    for (uint8_t b = 0; b < 8; ++b) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

static uint8_t finish(uint8_t* out, uint8_t type, uint8_t len) {
  out[0] = FRAME_SYNC0;
  out[1] = FRAME_SYNC1;
  out[2] = type;
  out[3] = len;
  uint16_t crc = crc16_ccitt(out + 2, (size_t)len + 2);
  out[4 + len] = (uint8_t)(crc & 0xFF);
  out[5 + len] = (uint8_t)(crc >> 8);
  return (uint8_t)(len + 6);
}

uint8_t encode_sample(uint8_t* out, uint8_t seq, uint32_t t, uint16_t lag, uint16_t width, int16_t angle) {
  uint8_t* p = out + 4;
  p[0] = seq;
  p[1] = (uint8_t)t;
  p[2] = (uint8_t)(t >> 8);
  p[3] = (uint8_t)(t >> 16);
  p[4] = (uint8_t)(t >> 24);
  p[5] = (uint8_t)lag;
  p[6] = (uint8_t)(lag >> 8);
  p[7] = (uint8_t)width;
  p[8] = (uint8_t)(width >> 8);
  p[9] = (uint8_t)((uint16_t)angle);
  p[10] = (uint8_t)((uint16_t)angle >> 8);
  return finish(out, FRAME_SAMPLE, SAMPLE_PAYLOAD_LEN);
}

uint8_t encode_log(uint8_t* out, uint8_t cap, uint8_t level, const char* text) {
  uint8_t n = 0;
  while (text[n] && n < LOG_TEXT_MAX) ++n;
  if ((unsigned)cap < (unsigned)n + 7) return 0;
  out[4] = level;
  for (uint8_t i = 0; i < n; ++i) out[5 + i] = (uint8_t)text[i];
  return finish(out, FRAME_LOG, (uint8_t)(n + 1));
}

}  // namespace sweep
