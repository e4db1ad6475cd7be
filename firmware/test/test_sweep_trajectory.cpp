// Host tests of the sweep trajectory and the pulse-width map (the code the Uno runs, built with g++).
#include <gtest/gtest.h>
#include <math.h>

#include "sweep_trajectory.h"

using namespace sweep;

namespace {

struct Trace {
  float min_pos = 1e9f, max_pos = -1e9f, max_speed = 0, max_accel = 0;
  int reversals = 0;
};

// Steps n frames of dt and records the extremes of position, speed and acceleration (finite differences).
Trace run(SweepTrajectory& t, int n, float dt) {
  Trace tr;
  float prev = t.position_deg(), prev_v = t.velocity_dps();
  int8_t dir = t.direction();
  for (int i = 0; i < n; ++i) {
    float pos = t.step(dt);
    float v = (pos - prev) / dt;
    tr.min_pos = fminf(tr.min_pos, pos);
    tr.max_pos = fmaxf(tr.max_pos, pos);
    tr.max_speed = fmaxf(tr.max_speed, fabsf(v));
    tr.max_accel = fmaxf(tr.max_accel, fabsf(t.velocity_dps() - prev_v) / dt);
    if (t.direction() != dir) ++tr.reversals;
    dir = t.direction();
    prev = pos;
    prev_v = t.velocity_dps();
  }
  return tr;
}

}  // namespace

TEST(PulseMap, CentreAndSlope) {
  SweepParams p = default_params();
  EXPECT_EQ(angle_to_ticks(p, 0.0f), 3000);     // 1500 µs
  EXPECT_EQ(angle_to_ticks(p, 10.0f), 3200);    // +100 µs at 10 µs/deg
  EXPECT_EQ(angle_to_ticks(p, -45.0f), 2100);
  EXPECT_NEAR(ticks_to_angle_deg(p, 3201), 10.05f, 1e-4);
  EXPECT_EQ(ticks_to_angle_e4rad(p, 3200), 1745);  // 10 deg = 0.17453 rad
  EXPECT_EQ(ticks_to_angle_e4rad(p, 2800), -1745);
}

TEST(PulseMap, ClampsToServoRangeAndHonoursSign) {
  SweepParams p = default_params();
  EXPECT_EQ(angle_to_ticks(p, 500.0f), 2 * SERVO_PULSE_MAX_US);
  EXPECT_EQ(angle_to_ticks(p, -500.0f), 2 * SERVO_PULSE_MIN_US);
  p.us_per_deg = -10.0f;  // a longer pulse turns the shaft negatively
  EXPECT_EQ(angle_to_ticks(p, 10.0f), 2800);
  EXPECT_NEAR(ticks_to_angle_deg(p, 2800), 10.0f, 1e-4);
  float lo, hi;
  servo_angle_range(p, &lo, &hi);
  EXPECT_FLOAT_EQ(lo, -100.0f);
  EXPECT_FLOAT_EQ(hi, 100.0f);
}

TEST(PulseMap, FramePeriod) {
  SweepParams p = default_params();
  EXPECT_EQ(frame_period_us(p), 20000u);
  p.rate_hz = 300;
  EXPECT_EQ(frame_period_us(p), 3333u);
}

TEST(Trajectory, SweepsBetweenLimitsAtSpeedWithBoundedAcceleration) {
  SweepParams p = default_params();  // ±45 deg, 30 deg/s, 120 deg/s^2
  SweepTrajectory t;
  t.reset(p, 0.0f);
  Trace tr = run(t, 50 * 60, 0.02f);  // one minute at 50 Hz
  EXPECT_GE(tr.min_pos, -45.0f);
  EXPECT_LE(tr.max_pos, 45.0f);
  EXPECT_NEAR(tr.min_pos, -45.0f, 0.01f);
  EXPECT_NEAR(tr.max_pos, 45.0f, 0.01f);
  EXPECT_LE(tr.max_speed, 30.0f * 1.0001f);
  EXPECT_NEAR(tr.max_speed, 30.0f, 0.01f);
  EXPECT_LE(tr.max_accel, 120.0f * 1.001f);
  // A pass: 90 deg at 30 deg/s plus 0.25 s lost per turnaround (v/a / 2 at each end) = 3.25 s; 60 s from the
  // centre gives 18 reversals.
  EXPECT_EQ(tr.reversals, 18);
}

TEST(Trajectory, PeriodMatchesTrapezoidProfile) {
  SweepParams p = default_params();
  SweepTrajectory t;
  t.reset(p, p.min_deg);
  // Time from min to max: cruise (90 - 2*3.75)/30 = 2.75 s + 2 * 0.25 s of acceleration = 3.25 s.
  int8_t dir = t.direction();
  int frames = 0, first = -1, second = -1;
  while (second < 0 && frames < 100000) {
    t.step(0.001f);
    ++frames;
    if (t.direction() != dir) {
      dir = t.direction();
      if (first < 0) first = frames;
      else second = frames;
    }
  }
  EXPECT_NEAR(first * 0.001, 3.25, 0.005);
  EXPECT_NEAR((second - first) * 0.001, 3.25, 0.005);
}

TEST(Trajectory, StartOutsideTheLimitsMovesInWithoutAJump) {
  SweepParams p = default_params();
  p.min_deg = 10.0f;
  p.max_deg = 60.0f;  // the servo holds the centre, 0, when the sweep starts
  SweepTrajectory t;
  t.reset(p, 0.0f);
  Trace first = run(t, 100, 0.02f);
  EXPECT_LE(first.max_speed, 30.0f * 1.0001f);
  EXPECT_LE(first.max_accel, 120.0f * 1.001f);
  EXPECT_GE(first.min_pos, 0.0f);
  Trace tr = run(t, 2000, 0.02f);
  EXPECT_NEAR(tr.min_pos, 10.0f, 0.01f);
  EXPECT_NEAR(tr.max_pos, 60.0f, 0.01f);
  p.min_deg = -60.0f;
  p.max_deg = -10.0f;
  t.reset(p, 0.0f);  // above max_deg this time: it turns and comes down
  run(t, 200, 0.02f);
  tr = run(t, 2000, 0.02f);
  EXPECT_NEAR(tr.min_pos, -60.0f, 0.01f);
  EXPECT_NEAR(tr.max_pos, -10.0f, 0.01f);
}

TEST(Trajectory, ShortSpanNeverReachesCruiseSpeed) {
  SweepParams p = default_params();
  p.min_deg = -1.0f;
  p.max_deg = 1.0f;  // 2 deg < v^2/a = 7.5 deg: triangular profile, peak sqrt(a * span) = 15.5 deg/s
  SweepTrajectory t;
  t.reset(p, 0.0f);
  Trace tr = run(t, 2000, 0.02f);
  EXPECT_GE(tr.min_pos, -1.0f);
  EXPECT_LE(tr.max_pos, 1.0f);
  EXPECT_LE(tr.max_speed, sqrtf(120.0f * 2.0f) * 1.01f);
  EXPECT_GT(tr.reversals, 20);
}

TEST(Trajectory, ParameterChangeKeepsPositionAndObeysNewLimits) {
  SweepParams p = default_params();
  SweepTrajectory t;
  t.reset(p, 0.0f);
  run(t, 100, 0.02f);  // moving at speed, near +26 deg
  float before = t.position_deg();
  SweepParams q = p;
  q.min_deg = -10.0f;
  q.max_deg = 10.0f;  // the shaft is now outside: it brakes and comes back, no jump
  q.speed_dps = 60.0f;
  q.accel_dps2 = 600.0f;  // v^2/a = 6 deg < the 20 deg span: cruise speed is reached
  t.set_params(q);
  float after = t.step(0.02f);
  EXPECT_LT(fabsf(after - before), 60.0f * 0.02f);  // at most a step at the new speed: no jump
  Trace settle = run(t, 200, 0.02f);
  EXPECT_LE(settle.max_accel, 600.0f * 1.001f);
  Trace tr = run(t, 2000, 0.02f);
  EXPECT_GE(tr.min_pos, -10.0f);
  EXPECT_LE(tr.max_pos, 10.0f);
  EXPECT_NEAR(tr.max_speed, 60.0f, 0.6f);
  EXPECT_LE(tr.max_speed, 60.0f * 1.0001f);
}

// Braking starts on a step boundary, so a turnaround can take up to about a step longer than the ideal profile;
// the time between reversals stays within one frame of the ideal 3.25 s at every frame rate.
TEST(Trajectory, PassTimeWithinOneFrameAtAnyRate) {
  const float rates[] = {50.0f, 120.0f, 300.0f};
  for (float rate : rates) {
    SweepParams p = default_params();
    p.rate_hz = rate;
    const float dt = frame_period_us(p) * 1e-6f;
    SweepTrajectory t;
    t.reset(p, p.min_deg);
    int8_t dir = t.direction();
    int frames = 0, last = -1, passes = 0;
    while (passes < 10 && frames < 100000) {
      t.step(dt);
      ++frames;
      if (t.direction() != dir) {
        dir = t.direction();
        if (last >= 0) {
          EXPECT_NEAR((frames - last) * dt, 3.25f, dt * 1.01f) << "rate " << rate;
          ++passes;
        }
        last = frames;
      }
    }
    EXPECT_EQ(passes, 10);
  }
}
