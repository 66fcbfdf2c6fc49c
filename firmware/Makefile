# Plain Makefile for the PARMS controller firmware (Arduino Mega 2560).
# Needs Debian's gcc-avr, avr-libc and arduino-core-avr (/usr/share/arduino).
#   make                 -> build/parms.elf, build/parms.hex
#   make DAC_MODE=1      -> six MCP4725 at mixed addresses 0x60..0x65 (no TCA9548A)
#   make RELAY_ACTIVE_LOW=1
#   make upload PORT=/dev/ttyACM0   (avrdude, stk500v2 bootloader of the Mega)
#   make sim             -> build/parms_sim (the simavr harness, see sim/)
ARDUINO_DIR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR    := $(ARDUINO_DIR)/cores/arduino
VARIANT_DIR := $(ARDUINO_DIR)/variants/mega
BUILD       ?= build
MCU         := atmega2560
F_CPU       := 16000000L
DAC_MODE    ?= 0
RELAY_ACTIVE_LOW ?= 0
PORT        ?= /dev/ttyACM0

CC      := avr-gcc
CXX     := avr-g++
OBJCOPY := avr-objcopy
SIZE    := avr-size

DEFS   := -DSERIAL_RX_BUFFER_SIZE=256 -DSERIAL_TX_BUFFER_SIZE=256 -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR \
          -DPARMS_DAC_MODE=$(DAC_MODE) -DRELAY_ACTIVE_LOW=$(RELAY_ACTIVE_LOW)
INC    := -I$(CORE_DIR) -I$(VARIANT_DIR) -Iparms
COMMON := -Os -g -Wall -ffunction-sections -fdata-sections -MMD $(DEFS) $(INC)
CFLAGS   := $(COMMON) -std=gnu11
# DECIMAL_DIG: Debian's arduino core with this avr-gcc needs it defined (known pitfall)
CXXFLAGS := $(COMMON) -std=gnu++11 -fpermissive -fno-exceptions -fno-threadsafe-statics -DDECIMAL_DIG=__DECIMAL_DIG__
ASFLAGS  := -x assembler-with-cpp $(COMMON)
LDFLAGS  := -Os -mmcu=$(MCU) -Wl,--gc-sections

CORE_C   := $(wildcard $(CORE_DIR)/*.c)
CORE_CPP := $(wildcard $(CORE_DIR)/*.cpp)
CORE_S   := $(wildcard $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))

.PHONY: all clean upload sim size
all: $(BUILD)/parms.hex size

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c Makefile
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@
$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp Makefile
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -c $< -o $@
$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(dir $@)
	$(CC) $(ASFLAGS) -c $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	avr-ar rcs $@ $^

$(BUILD)/parms.ino.o: parms/parms.ino parms/parms_config.h Makefile
	@mkdir -p $(BUILD)
	$(CXX) $(CXXFLAGS) -x c++ -include Arduino.h -c $< -o $@

$(BUILD)/parms.elf: $(BUILD)/parms.ino.o $(BUILD)/core.a
	$(CC) $(LDFLAGS) -o $@ $(BUILD)/parms.ino.o $(BUILD)/core.a -lm

$(BUILD)/parms.hex: $(BUILD)/parms.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/parms.elf
	$(SIZE) $<

upload: $(BUILD)/parms.hex
	avrdude -p m2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

sim:
	$(MAKE) -C sim

clean:
	rm -rf $(BUILD)

-include $(wildcard $(BUILD)/*.d $(BUILD)/core/*.d)
