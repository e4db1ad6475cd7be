#ifdef __AVR__
#include "servo_pwm.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

namespace sweep {

namespace {
volatile uint32_t edge_us;          // start of the frame in progress
volatile uint16_t cur_period_us;    // length of the frame in progress
volatile uint16_t pending_period_us;  // 0: no change pending
volatile uint16_t queued_ticks, written_ticks, latched_ticks;
volatile int16_t queued_angle, written_angle, latched_angle;
volatile uint8_t seq;
volatile bool fresh;
}  // namespace

void servo_pwm_begin(uint16_t period_us, uint16_t width_ticks, int16_t angle) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    TCCR1B = 0;  // stopped while configuring
    TCCR1A = 0;
    TCNT1 = 0;
    edge_us = 0;
    cur_period_us = period_us;
    pending_period_us = 0;
    queued_ticks = written_ticks = latched_ticks = width_ticks;
    queued_angle = written_angle = latched_angle = angle;
    seq = 0;
    fresh = true;
    DDRB |= _BV(DDB1);  // OC1A = PB1 = Arduino pin 9
    ICR1 = (uint16_t)(2u * period_us - 1u);  // before the clock starts (see header)
    OCR1A = width_ticks;
    TIFR1 = _BV(TOV1);
    TIMSK1 = _BV(TOIE1);
    TCCR1A = _BV(COM1A1) | _BV(WGM11);             // non-inverting on OC1A, WGM 14 (low bits)
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);  // WGM 14 (high bits), clk/8: starts counting
  }
}

void servo_pwm_queue(uint16_t width_ticks, int16_t angle) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    queued_ticks = width_ticks;
    queued_angle = angle;
  }
}

void servo_pwm_set_period(uint16_t period_us) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { pending_period_us = period_us; }
}

bool servo_pwm_poll(ServoPulse* out) {
  bool got = false;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    if (fresh) {
      fresh = false;
      got = true;
      out->seq = seq;
      out->edge_us = edge_us;
      out->width_ticks = latched_ticks;
      out->angle_e4rad = latched_angle;
    }
  }
  return got;
}

uint32_t servo_pwm_now_us() {
  uint32_t edge;
  uint16_t tcnt, period;
  bool overflow;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    tcnt = TCNT1;
    overflow = TIFR1 & _BV(TOV1);
    edge = edge_us;
    period = cur_period_us;
  }
  // TOV1 pending with a small count: the counter wrapped but the interrupt has not run yet.
  if (overflow && tcnt < period) edge += period;
  return edge + (tcnt >> 1);
}

// TOV1 is set at TOP; by the time this runs the counter has passed BOTTOM (one tick = 8 cycles is shorter than
// the interrupt entry), so the pulse of the new frame has started with the width written one interrupt ago.
ISR(TIMER1_OVF_vect) {
  edge_us += cur_period_us;
  latched_ticks = written_ticks;
  latched_angle = written_angle;
  OCR1A = queued_ticks;
  written_ticks = queued_ticks;
  written_angle = queued_angle;
  if (pending_period_us) {
    // ICR1 is not buffered in mode 14: written now, it sets the length of the frame that has just begun. The
    // clock is paused for the write because simulators take TOP only when the clock starts.
    uint8_t clock = TCCR1B;
    TCCR1B = clock & (uint8_t)~(_BV(CS12) | _BV(CS11) | _BV(CS10));
    ICR1 = (uint16_t)(2u * pending_period_us - 1u);
    TCCR1B = clock;
    cur_period_us = pending_period_us;
    pending_period_us = 0;
  }
  ++seq;
  fresh = true;
}

}  // namespace sweep
#endif  // __AVR__
