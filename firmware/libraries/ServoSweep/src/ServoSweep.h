// Umbrella header: lets the Arduino IDE / arduino-cli find this library from `#include <ServoSweep.h>`.
#ifndef SERVO_SWEEP_H
#define SERVO_SWEEP_H
#include "sweep_trajectory.h"
#include "sweep_command.h"
#include "servo_frame.h"
#include "servo_pwm.h"
#endif
