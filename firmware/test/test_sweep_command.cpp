// Host tests of parameter validation and command parsing.
#include <gtest/gtest.h>
#include <math.h>
#include <string.h>

#include "sweep_command.h"

using namespace sweep;

TEST(Decimal, StrictParsing) {
  float v = 0;
  const char* s = "-12.25";
  EXPECT_TRUE(parse_decimal(s, s + strlen(s), &v));
  EXPECT_FLOAT_EQ(v, -12.25f);
  const char* bad[] = {"", "-", ".", "1e3", "12a", "1.2.3", "nan", "--1"};
  for (const char* b : bad) EXPECT_FALSE(parse_decimal(b, b + strlen(b), &v)) << b;
}

TEST(Command, AppliesWholeCommand) {
  SweepParams p = default_params();
  char msg[160];
  EXPECT_EQ(apply_command("min_deg=-30 max_deg=60,speed_dps=20.5", &p, msg, sizeof msg), CMD_OK);
  EXPECT_FLOAT_EQ(p.min_deg, -30.0f);
  EXPECT_FLOAT_EQ(p.max_deg, 60.0f);
  EXPECT_FLOAT_EQ(p.speed_dps, 20.5f);
  EXPECT_STREQ(msg,
               "ok: min_deg=-30.0 max_deg=60.0 speed_dps=20.5 accel_dps2=120.0 rate_hz=50.0 center_us=1500.0 "
               "us_per_deg=10.0");
}

TEST(Command, ClampsLimitsToServoRange) {
  SweepParams p = default_params();
  char msg[160];
  EXPECT_EQ(apply_command("max_deg=150", &p, msg, sizeof msg), CMD_CLAMPED);
  EXPECT_FLOAT_EQ(p.max_deg, 100.0f);  // (2500 - 1500) / 10
  EXPECT_EQ(strncmp(msg, "clamped", 7), 0) << msg;
}

TEST(Command, RejectsNonsenseAndKeepsParameters) {
  const char* bad[] = {"speed_dps=0", "speed_dps=-5", "accel_dps2=0", "rate_hz=20", "rate_hz=1000",
                       "min_deg=10 max_deg=10.5", "foo=1", "min_deg", "min_deg=abc", "", "   ",
                       "us_per_deg=0.1", "center_us=3000", "min_deg=120 max_deg=130"};
  for (const char* b : bad) {
    SweepParams p = default_params();
    char msg[160];
    EXPECT_EQ(apply_command(b, &p, msg, sizeof msg), CMD_REJECTED) << b;
    EXPECT_EQ(memcmp(&p, &(const SweepParams&)default_params(), sizeof p), 0) << b;
    EXPECT_EQ(strncmp(msg, "rejected", 8), 0) << b << ": " << msg;
  }
}

TEST(Command, MessageNeverOverruns) {
  SweepParams p = default_params();
  char msg[12];
  memset(msg, 'x', sizeof msg);
  apply_command("min_deg=-30", &p, msg, 8);
  EXPECT_EQ(strlen(msg), 7u);
  EXPECT_EQ(msg[8], 'x');
}

TEST(Validate, NaNRejected) {
  SweepParams p = default_params();
  p.speed_dps = NAN;
  char msg[160];
  EXPECT_EQ(validate_params(&p, msg, sizeof msg), CMD_REJECTED);
}
