// Timer1 hardware PWM on OC1A (Arduino pin 9) and the device clock derived from it. ATmega328P only.
//
// Fast PWM mode 14 (TOP = ICR1), prescaler 8: 0.5 µs per tick, one pulse per frame. ICR1 is written before
// TCCR1B starts the clock (simavr only takes TOP then; hardware does not care). OCR1A is double-buffered and
// latched at BOTTOM, i.e. at the rising edge that starts each pulse, so a width written during frame n takes
// effect with the pulse of frame n + 1. The overflow interrupt (TOV1 at TOP, serviced just after BOTTOM) writes
// the queued width and keeps the books: which width and angle the pulse that has just started carries, and when
// (device µs) it started. Those facts, not the application's intentions, are what gets reported.
#ifndef SERVO_PWM_H
#define SERVO_PWM_H

#ifdef __AVR__
#include <stdint.h>

namespace sweep {

struct ServoPulse {
  uint8_t seq;          // frame counter (wraps); a gap means frames were not reported
  uint32_t edge_us;     // device time of the rising edge that started this pulse
  uint16_t width_ticks; // pulse width, 0.5 µs units
  int16_t angle_e4rad;  // the angle that width stands for (as queued with it)
};

// Start the PWM: first pulse width_ticks, frames of period_us (<= 32767). Device time 0 is the first edge.
void servo_pwm_begin(uint16_t period_us, uint16_t width_ticks, int16_t angle_e4rad);
// Queue the width (and its angle) for the next frame the interrupt can still reach: it is written at the next
// frame start and so takes effect one frame later. Until replaced, the same width is repeated.
void servo_pwm_queue(uint16_t width_ticks, int16_t angle_e4rad);
// Change the frame period from the next frame on.
void servo_pwm_set_period(uint16_t period_us);
// True once per new pulse (the latest, if several started since the last call), filling *out.
bool servo_pwm_poll(ServoPulse* out);
// Device clock in µs (wraps after 71 minutes), 0.5 µs resolution, from the frame count and TCNT1.
uint32_t servo_pwm_now_us();

}  // namespace sweep

#endif  // __AVR__
#endif
