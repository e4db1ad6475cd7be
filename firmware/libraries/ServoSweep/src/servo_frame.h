// Frames of the plain-serial link (device -> host), decoded by lidar_sweep.servo_link on the host.
//
//   0xA5 0x5A  type  len  payload[len]  crc_lo crc_hi
//
// crc: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over type, len and payload. Little-endian fields.
// type 1, sample (len 11): seq u8, t_edge_us u32, tx_lag_us u16, width_ticks u16, angle_e4rad i16
//   t_edge_us   device clock (µs, wraps) at the start of the PWM pulse whose width is width_ticks (0.5 µs units);
//               the shaft is commanded to angle_e4rad (1e-4 rad) from that instant on.
//   tx_lag_us   device time from t_edge_us to the moment the frame's first byte was handed to the UART; the host
//               uses it, with the frame's transmit time, to tie device time to host time.
// type 2, log (len 1 + n): level u8 (0 info, 1 warn, 2 error), n bytes of text (no terminator).
// Host -> device: one text command per line ("key=value ...\n", see sweep_command.h).
#ifndef SERVO_FRAME_H
#define SERVO_FRAME_H

#include <stddef.h>
#include <stdint.h>

namespace sweep {

const uint8_t FRAME_SYNC0 = 0xA5, FRAME_SYNC1 = 0x5A;
const uint8_t FRAME_SAMPLE = 1, FRAME_LOG = 2;
const uint8_t SAMPLE_PAYLOAD_LEN = 11;
const uint8_t SAMPLE_FRAME_LEN = 4 + SAMPLE_PAYLOAD_LEN + 2;  // 17 bytes
const uint8_t LOG_TEXT_MAX = 120;

enum LogLevel { LOG_INFO = 0, LOG_WARN = 1, LOG_ERROR = 2 };

uint16_t crc16_ccitt(const uint8_t* data, size_t n, uint16_t crc = 0xFFFF);

// Write a sample frame into out (SAMPLE_FRAME_LEN bytes); returns the length.
uint8_t encode_sample(uint8_t* out, uint8_t seq, uint32_t t_edge_us, uint16_t tx_lag_us, uint16_t width_ticks,
                      int16_t angle_e4rad);

// Write a log frame (text truncated to LOG_TEXT_MAX) into out (cap bytes); returns the length, 0 if cap is short.
uint8_t encode_log(uint8_t* out, uint8_t cap, uint8_t level, const char* text);

}  // namespace sweep

#endif
