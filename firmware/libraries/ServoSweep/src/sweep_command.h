// Validation of sweep parameters and parsing of run-time commands.
// A command is text, "key=value" pairs separated by spaces or commas, e.g. "min_deg=-30 max_deg=60 speed_dps=20".
// Keys: min_deg max_deg speed_dps accel_dps2 rate_hz center_us us_per_deg. A command is applied whole or not
// at all. Limits outside the servo's range are clamped (with a warning); nonsense (unknown key, bad number,
// speed or acceleration <= 0 or too large, rate outside [50, 300] Hz, empty span) rejects the whole command.
#ifndef SWEEP_COMMAND_H
#define SWEEP_COMMAND_H

#include <stdint.h>

#include "sweep_trajectory.h"

namespace sweep {

enum CommandResult { CMD_REJECTED = -1, CMD_OK = 0, CMD_CLAMPED = 1 };

// Checks and clamps *p in place (used for values from rosparam too). On CMD_REJECTED *p is unspecified.
// msg (msg_len bytes, always terminated) gets one short line saying what was done or why not.
int8_t validate_params(SweepParams* p, char* msg, uint8_t msg_len);

// Parses text onto a copy of *current; *current changes only if the result is not CMD_REJECTED.
// On success msg holds the applied parameters ("ok ..." or "clamped ...").
int8_t apply_command(const char* text, SweepParams* current, char* msg, uint8_t msg_len);

// Strict decimal parser for [begin, end): optional sign, digits, optional fraction. No exponent, no junk.
bool parse_decimal(const char* begin, const char* end, float* out);

// "min_deg=-45.0 max_deg=45.0 speed_dps=30.0 accel_dps2=120.0 rate_hz=50.0 center_us=1500.0 us_per_deg=10.0"
void format_params(const SweepParams& p, char* msg, uint8_t msg_len);

}  // namespace sweep

#endif
