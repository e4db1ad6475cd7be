# Firmware builds that need no Arduino IDE: host unit tests of the shared ServoSweep library (GoogleTest), the
# plain-serial sketch for the Uno with avr-gcc + Debian's Arduino core, and the simavr harness that runs it.
# Everything lands in build/ (git-ignored). The rosserial sketch needs ros_lib and is built with arduino-cli
# (see README.md).
#   make -C firmware host-tests   build + run the host unit tests
#   make -C firmware avr          build/avr/servo_sweep_serial.{elf,hex}
#   make -C firmware sim          build/sim/servo_sim (libsimavr harness)
#   make -C firmware size         flash/RAM of the AVR build (avr-size)
SHELL := /bin/bash
BUILD := build
LIB := libraries/ServoSweep/src
LIB_SRC := $(LIB)/sweep_trajectory.cpp $(LIB)/sweep_command.cpp $(LIB)/servo_frame.cpp
LIB_HDR := $(wildcard $(LIB)/*.h)

# ---- host unit tests ---------------------------------------------------------------------------------------
HOST_CXX ?= g++
HOST_CXXFLAGS := -std=c++11 -O2 -Wall -Wextra -Werror -I$(LIB)
HOST_TESTS := $(wildcard test/test_*.cpp)

.PHONY: all host-tests avr sim size clean
all: host-tests avr sim

$(BUILD)/host/sweep_tests: $(HOST_TESTS) $(LIB_SRC) $(LIB_HDR)
	@mkdir -p $(@D)
	$(HOST_CXX) $(HOST_CXXFLAGS) -o $@ $(HOST_TESTS) $(LIB_SRC) -lgtest -lgtest_main -pthread

host-tests: $(BUILD)/host/sweep_tests
	$(BUILD)/host/sweep_tests

# ---- AVR (Arduino Uno) -------------------------------------------------------------------------------------
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
CORE := $(ARDUINO_AVR)/cores/arduino
VARIANT := $(ARDUINO_AVR)/variants/standard
MCU := atmega328p
F_CPU := 16000000L
SERVO_BAUD ?= 115200
AVR_CC := avr-gcc
AVR_CXX := avr-g++
AVR_DEFS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR
AVR_COMMON := $(AVR_DEFS) -Os -g -Wall -ffunction-sections -fdata-sections -I$(CORE) -I$(VARIANT) -I$(LIB)
# Debian's Arduino core needs DECIMAL_DIG spelled out for C++ with this avr-gcc.
AVR_CXXFLAGS := $(AVR_COMMON) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -fpermissive \
  -DDECIMAL_DIG=__DECIMAL_DIG__ -DSERVO_BAUD=$(SERVO_BAUD)
AVR_CFLAGS := $(AVR_COMMON) -std=gnu11
AVR_LDFLAGS := -mmcu=$(MCU) -Os -Wl,--gc-sections

CORE_SRC := $(wildcard $(CORE)/*.c $(CORE)/*.cpp $(CORE)/*.S)
CORE_OBJ := $(patsubst $(CORE)/%,$(BUILD)/avr/core/%.o,$(CORE_SRC))
AVR_LIB_OBJ := $(patsubst $(LIB)/%.cpp,$(BUILD)/avr/lib/%.o,$(LIB_SRC) $(LIB)/servo_pwm.cpp)

$(BUILD)/avr/core/%.c.o: $(CORE)/%.c
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@
$(BUILD)/avr/core/%.cpp.o: $(CORE)/%.cpp
	@mkdir -p $(@D)
	$(AVR_CXX) $(AVR_CXXFLAGS) -c $< -o $@
$(BUILD)/avr/core/%.S.o: $(CORE)/%.S
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_COMMON) -x assembler-with-cpp -c $< -o $@
$(BUILD)/avr/core.a: $(CORE_OBJ)
	rm -f $@ && avr-ar rcs $@ $^

$(BUILD)/avr/lib/%.o: $(LIB)/%.cpp $(LIB_HDR)
	@mkdir -p $(@D)
	$(AVR_CXX) $(AVR_CXXFLAGS) -c $< -o $@

# A sketch is C++ with Arduino.h included first (what the IDE's preprocessing amounts to for these sketches).
$(BUILD)/avr/servo_sweep_serial.ino.o: servo_sweep_serial/servo_sweep_serial.ino $(LIB_HDR) Makefile
	@mkdir -p $(@D)
	$(AVR_CXX) $(AVR_CXXFLAGS) -x c++ -include Arduino.h -c $< -o $@

$(BUILD)/avr/servo_sweep_serial.elf: $(BUILD)/avr/servo_sweep_serial.ino.o $(AVR_LIB_OBJ) $(BUILD)/avr/core.a
	$(AVR_CC) $(AVR_LDFLAGS) -o $@ $^ -lm
$(BUILD)/avr/servo_sweep_serial.hex: $(BUILD)/avr/servo_sweep_serial.elf
	avr-objcopy -O ihex -R .eeprom $< $@

avr: $(BUILD)/avr/servo_sweep_serial.hex

size: avr
	avr-size -C --mcu=$(MCU) $(BUILD)/avr/servo_sweep_serial.elf

# ---- simavr harness ----------------------------------------------------------------------------------------
SIM_CFLAGS := -O2 -Wall -Wextra -std=gnu11 -I/usr/include/simavr
SIM_LIBS := -lsimavr -lpthread

$(BUILD)/sim/servo_sim: sim/servo_sim.c
	@mkdir -p $(@D)
	gcc $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)

sim: $(BUILD)/sim/servo_sim

clean:
	rm -rf $(BUILD)
