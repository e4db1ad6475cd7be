// The servo sweep: parameters, the pulse-width <-> angle map and the back-and-forth trajectory.
// Plain C++ (no Arduino, no rosserial, no STL) so the same code runs on the Uno and in host unit tests.
#ifndef SWEEP_TRAJECTORY_H
#define SWEEP_TRAJECTORY_H

#include <stdint.h>

// The servo's mechanical pulse range (µs). Limits given in degrees are clamped into it.
#ifndef SERVO_PULSE_MIN_US
#define SERVO_PULSE_MIN_US 500
#endif
#ifndef SERVO_PULSE_MAX_US
#define SERVO_PULSE_MAX_US 2500
#endif

namespace sweep {

// Timer1 runs at 2 MHz (16 MHz / 8): one tick is 0.5 µs.
const uint8_t TICKS_PER_US = 2;

// Accepted ranges; anything outside is nonsense and rejected (limits are clamped instead, see sweep_command).
const float RATE_MIN_HZ = 50.0f, RATE_MAX_HZ = 300.0f;   // PWM frames (= reports) per second
const float SPEED_MAX_DPS = 1000.0f, ACCEL_MAX_DPS2 = 20000.0f;
const float US_PER_DEG_MIN = 1.0f, US_PER_DEG_MAX = 50.0f;  // |us_per_deg|
const float SPAN_MIN_DEG = 1.0f;

struct SweepParams {
  float min_deg;     // sweep limits, degrees from the centre (angle 0)
  float max_deg;
  float speed_dps;   // cruise speed, degrees per second
  float accel_dps2;  // acceleration used for the turnarounds, degrees per second squared
  float rate_hz;     // PWM frame rate; one angle report per frame
  float center_us;   // pulse width at angle 0
  float us_per_deg;  // pulse-width change per degree; negative if a longer pulse turns the shaft negatively
};

// Defaults used when nothing else is configured.
SweepParams default_params();

// ---- The pulse-width <-> angle map: the only place it is defined. --------------------------------
// width_us = center_us + angle_deg * us_per_deg, clamped to [SERVO_PULSE_MIN_US, SERVO_PULSE_MAX_US].
uint16_t angle_to_ticks(const SweepParams& p, float angle_deg);
float ticks_to_angle_deg(const SweepParams& p, uint16_t ticks);
// Reported angle in 1e-4 rad (the plain-serial frame's unit; ±3.27 rad fits int16).
int16_t ticks_to_angle_e4rad(const SweepParams& p, uint16_t ticks);
// The angle range the servo's pulse range allows under this map (lo < hi).
void servo_angle_range(const SweepParams& p, float* lo_deg, float* hi_deg);
// PWM frame period in whole microseconds for the configured rate (the device clock advances by this per frame).
uint32_t frame_period_us(const SweepParams& p);

// ---- The trajectory. -------------------------------------------------------------------------------
// Back and forth between min_deg and max_deg at speed_dps with turnarounds at constant acceleration (a
// trapezoidal speed profile: velocity is continuous everywhere, so the servo is never asked to jerk).
// It is advanced in steps of one PWM frame; step() returns the commanded angle at the end of the step, which
// is the angle for the pulse that starts then, so the angle at the time t of a pulse's edge is what the pulse
// carries. Integration is exact for the piecewise-constant acceleration and braking is solved exactly, so the
// step size only moves each turnaround by a fraction of a step.
class SweepTrajectory {
 public:
  SweepTrajectory();
  // Start at rest at start_deg (where the servo is; it may lie outside the limits), heading for max_deg.
  void reset(const SweepParams& p, float start_deg);
  // New parameters take effect from the current position and velocity: no jump. If the shaft is outside the
  // new limits it brakes and comes back in at the new acceleration.
  void set_params(const SweepParams& p);
  float step(float dt_s);
  float position_deg() const { return pos_; }
  float velocity_dps() const { return vel_; }
  int8_t direction() const { return dir_; }
  const SweepParams& params() const { return p_; }

 private:
  SweepParams p_;
  float pos_, vel_;
  int8_t dir_;  // +1 heading for max_deg, -1 for min_deg
};

}  // namespace sweep

#endif
