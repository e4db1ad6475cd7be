// Servo sweep for lidar_sweep over rosserial: drives the servo on pin 9 and publishes lidar_sweep/ServoAngle on
// servo/angle, one message per PWM pulse, stamped with nh.now() for the instant the pulse started.
// Needs ros_lib generated from a workspace that contains lidar_sweep (see firmware/README.md). Everything but
// this rosserial glue is in the ServoSweep library, which is built and tested without rosserial.
#include <ros.h>
#include <std_msgs/String.h>
#include <lidar_sweep/ServoAngle.h>
#include <ServoSweep.h>

#ifndef SERVO_BAUD
#define SERVO_BAUD 57600  // serial_node.py's default
#endif

using namespace sweep;

// One publisher, one subscriber; 160-byte buffers hold a ServoAngle, a command and a log line. (The default
// NodeHandle, 25 of each with 512-byte buffers, does not fit the Uno's 2 KB of RAM.)
static ros::NodeHandle_<ArduinoHardware, 1, 1, 160, 160> nh;

static lidar_sweep::ServoAngle angle_msg;
static ros::Publisher angle_pub("servo/angle", &angle_msg);

static SweepParams params;
static SweepTrajectory trajectory;
static char reply[LOG_TEXT_MAX];

static void log_result(int8_t result) {
  if (result == CMD_OK) nh.loginfo(reply);
  else if (result == CMD_CLAMPED) nh.logwarn(reply);
  else nh.logerror(reply);
}

static void on_command(const std_msgs::String& msg) {
  SweepParams before = params;
  int8_t result = apply_command(msg.data, &params, reply, sizeof reply);
  if (result != CMD_REJECTED) {
    trajectory.set_params(params);
    if (params.rate_hz != before.rate_hz) servo_pwm_set_period((uint16_t)frame_period_us(params));
  }
  log_result(result);
}
static ros::Subscriber<std_msgs::String> command_sub("servo/sweep_command", &on_command);

// Start-up parameters from serial_node's private namespace (e.g. /serial_node/min_deg); absent ones keep defaults.
static void read_params() {
  SweepParams p = default_params();
  nh.getParam("~min_deg", &p.min_deg, 1, 500);
  nh.getParam("~max_deg", &p.max_deg, 1, 500);
  nh.getParam("~speed_dps", &p.speed_dps, 1, 500);
  nh.getParam("~accel_dps2", &p.accel_dps2, 1, 500);
  nh.getParam("~rate_hz", &p.rate_hz, 1, 500);
  nh.getParam("~center_us", &p.center_us, 1, 500);
  nh.getParam("~us_per_deg", &p.us_per_deg, 1, 500);
  int8_t result = validate_params(&p, reply, sizeof reply);
  log_result(result);
  if (result == CMD_REJECTED) p = default_params();
  params = p;
}

void setup() {
  nh.getHardware()->setBaud(SERVO_BAUD);
  nh.initNode();
  nh.advertise(angle_pub);
  nh.subscribe(command_sub);
  params = default_params();
  // Hold the centre until the host is there, so the parameters are known before the sweep starts.
  uint16_t ticks = angle_to_ticks(params, 0.0f);
  servo_pwm_begin((uint16_t)frame_period_us(params), ticks, ticks_to_angle_e4rad(params, ticks));
  while (!nh.connected()) nh.spinOnce();
  read_params();
  trajectory.reset(params, 0.0f);
  servo_pwm_set_period((uint16_t)frame_period_us(params));
  angle_msg.header.frame_id = "sweep_base";
}

void loop() {
  ServoPulse pulse;
  if (servo_pwm_poll(&pulse)) {
    uint16_t ticks = angle_to_ticks(params, trajectory.step(frame_period_us(params) * 1e-6f));
    servo_pwm_queue(ticks, ticks_to_angle_e4rad(params, ticks));
    // The pulse started (now - edge) µs ago: take that off nh.now(), which is host time as rosserial syncs it.
    ros::Time stamp = nh.now();
    uint32_t age_us = servo_pwm_now_us() - pulse.edge_us;
    stamp -= ros::Duration(0, (int32_t)(age_us * 1000UL));
    angle_msg.header.stamp = stamp;
    angle_msg.angle = pulse.angle_e4rad * 1e-4f;
    angle_pub.publish(&angle_msg);
  }
  nh.spinOnce();
}
