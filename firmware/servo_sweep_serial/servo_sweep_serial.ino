// Servo sweep for lidar_sweep, plain-serial build (no rosserial): drives the servo on pin 9 and streams
// checksummed sample frames that the servo_bridge node turns into lidar_sweep/ServoAngle. Everything but the
// serial plumbing is in the ServoSweep library (firmware/libraries/ServoSweep), shared with the rosserial sketch.
// Commands arrive as text lines ("min_deg=-30 max_deg=30 speed_dps=20\n"); replies come back as log frames.
#include <ServoSweep.h>

#ifndef SERVO_BAUD
#define SERVO_BAUD 115200
#endif
#define COMMAND_MAX 100

using namespace sweep;

static SweepParams params;
static SweepTrajectory trajectory;
static char command[COMMAND_MAX];
static uint8_t command_len;
static bool command_overflow;
static char reply[LOG_TEXT_MAX];
static uint8_t frame[LOG_TEXT_MAX + 8];

static void send_log(uint8_t level, const char* text) {
  uint8_t n = encode_log(frame, sizeof frame, level, text);
  Serial.write(frame, n);
}

static void queue_next_pulse() {
  uint16_t ticks = angle_to_ticks(params, trajectory.step(frame_period_us(params) * 1e-6f));
  servo_pwm_queue(ticks, ticks_to_angle_e4rad(params, ticks));
}

static void run_command() {
  SweepParams before = params;
  int8_t result = apply_command(command, &params, reply, sizeof reply);
  if (result != CMD_REJECTED) {
    trajectory.set_params(params);
    if (params.rate_hz != before.rate_hz) servo_pwm_set_period((uint16_t)frame_period_us(params));
  }
  send_log(result == CMD_OK ? LOG_INFO : (result == CMD_CLAMPED ? LOG_WARN : LOG_ERROR), reply);
}

void setup() {
  Serial.begin(SERVO_BAUD);
  params = default_params();
  trajectory.reset(params, 0.0f);  // start at the centre, at rest
  uint16_t ticks = angle_to_ticks(params, 0.0f);
  servo_pwm_begin((uint16_t)frame_period_us(params), ticks, ticks_to_angle_e4rad(params, ticks));
  format_params(params, reply, sizeof reply);
  send_log(LOG_INFO, reply);
}

void loop() {
  ServoPulse pulse;
  if (servo_pwm_poll(&pulse)) {
    queue_next_pulse();
    uint8_t n = encode_sample(frame, pulse.seq, pulse.edge_us, (uint16_t)(servo_pwm_now_us() - pulse.edge_us),
                              pulse.width_ticks, pulse.angle_e4rad);
    Serial.write(frame, n);
  }
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\n' || c == '\r') {
      if (command_overflow) {
        send_log(LOG_ERROR, "rejected: command line too long");
      } else if (command_len) {
        command[command_len] = 0;
        run_command();
      }
      command_len = 0;
      command_overflow = false;
    } else if (command_len < COMMAND_MAX - 1) {
      command[command_len++] = c;
    } else {
      command_overflow = true;
    }
  }
}
