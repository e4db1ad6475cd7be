#include "sweep_trajectory.h"

#include <math.h>

namespace sweep {

static const float DEG_TO_E4RAD = 10000.0f * 3.14159265358979f / 180.0f;

SweepParams default_params() {
  SweepParams p;
  p.min_deg = -45.0f;
  p.max_deg = 45.0f;
  p.speed_dps = 30.0f;
  p.accel_dps2 = 120.0f;
  p.rate_hz = 50.0f;
  p.center_us = 1500.0f;
  p.us_per_deg = 10.0f;
  return p;
}

uint16_t angle_to_ticks(const SweepParams& p, float angle_deg) {
  float us = p.center_us + angle_deg * p.us_per_deg;
  if (us < SERVO_PULSE_MIN_US) us = SERVO_PULSE_MIN_US;
  if (us > SERVO_PULSE_MAX_US) us = SERVO_PULSE_MAX_US;
  return (uint16_t)(us * TICKS_PER_US + 0.5f);
}

float ticks_to_angle_deg(const SweepParams& p, uint16_t ticks) {
  return ((float)ticks / TICKS_PER_US - p.center_us) / p.us_per_deg;
}

int16_t ticks_to_angle_e4rad(const SweepParams& p, uint16_t ticks) {
  float e4 = ticks_to_angle_deg(p, ticks) * DEG_TO_E4RAD;
  if (e4 > 32767.0f) e4 = 32767.0f;
  if (e4 < -32767.0f) e4 = -32767.0f;
  return (int16_t)(e4 < 0 ? e4 - 0.5f : e4 + 0.5f);
}

void servo_angle_range(const SweepParams& p, float* lo_deg, float* hi_deg) {
  float a = (SERVO_PULSE_MIN_US - p.center_us) / p.us_per_deg;
  float b = (SERVO_PULSE_MAX_US - p.center_us) / p.us_per_deg;
  *lo_deg = a < b ? a : b;
  *hi_deg = a < b ? b : a;
}

uint32_t frame_period_us(const SweepParams& p) { return (uint32_t)(1e6f / p.rate_hz + 0.5f); }

SweepTrajectory::SweepTrajectory() : p_(default_params()), pos_(0), vel_(0), dir_(1) {}

void SweepTrajectory::reset(const SweepParams& p, float start_deg) {
  p_ = p;
  pos_ = start_deg;  // not clamped: from outside the limits step() brings the shaft in, without a jump
  vel_ = 0;
  dir_ = 1;
}

void SweepTrajectory::set_params(const SweepParams& p) { p_ = p; }

float SweepTrajectory::step(float dt) {
  const float a = p_.accel_dps2, vmax = p_.speed_dps;
  const float target = dir_ > 0 ? p_.max_deg : p_.min_deg;
  const bool inside = pos_ >= p_.min_deg && pos_ <= p_.max_deg;
  const float d = (target - pos_) * dir_;  // distance still to go towards the target
  const float v0 = vel_ * dir_;            // speed along the direction of travel (negative: moving away)
  float v1;                                // speed at the end of this step
  bool arrived = false;
  if (d <= 0) {
    v1 = v0 - a * dt;  // at or past the target: brake as hard as allowed, then come back
  } else {
    // Speed change without braking: towards the cruise speed at most `a`.
    float v_free = v0 < vmax ? fminf(vmax, v0 + a * dt) : fmaxf(vmax, v0 - a * dt);
    float d_after = d - (v0 + v_free) * 0.5f * dt;
    if (v0 > 0 && (d_after <= 0 || v_free * v_free > 2.0f * a * d_after)) {
      // Braking can wait no longer: decelerate at exactly v0^2 / 2d, which stops on the target (at most `a`,
      // because the previous step checked that this would be enough). Exact under constant acceleration, so
      // the stop does not depend on the step size.
      float decel = v0 * v0 / (2.0f * d);
      if (decel * dt >= v0) {
        v1 = 0;
        arrived = true;
      } else {
        v1 = v0 - decel * dt;
      }
    } else {
      v1 = v_free;
    }
  }
  if (arrived) {
    pos_ = target;
  } else {
    pos_ += (v0 + v1) * 0.5f * dt * dir_;
  }
  vel_ = v1 * dir_;
  // A pass that started inside the limits never leaves them. (A limit moved by a command to just ahead of a
  // fast shaft is a hard stop: the limits win over smoothness.)
  if (inside && (pos_ > p_.max_deg || pos_ < p_.min_deg)) {
    pos_ = pos_ > p_.max_deg ? p_.max_deg : p_.min_deg;
    vel_ = 0;
    v1 = 0;
    arrived = true;
  }
  // Turn around once stopped at the target, or once a shaft past it has stopped.
  if (arrived || (d <= 0 && v1 <= 0)) dir_ = (int8_t)-dir_;
  return pos_;
}

}  // namespace sweep
