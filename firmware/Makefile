# Reference motor-controller firmware (docs/protocol.md) for the ATmega2560 (Arduino Mega 2560).
#   make -C firmware          ELF + HEX for the AVR, prints flash/RAM (avr-size)
#   make -C firmware host     the core's host unit tests (gcc -Wall -Wextra -Werror)
#   make -C firmware sim      the simavr harness (firmware/sim)
#   make -C firmware arduino  an Arduino-IDE sketch folder in build/arduino/omniball_fw
#   make -C firmware flash PORT=/dev/ttyACM0   avrdude over the Mega's bootloader
# Toolchain: Debian gcc-avr avr-libc simavr libsimavr-dev libelf-dev pkg-config
# (../.ci/ensure-avr installs them when missing and root).
BUILD ?= build
MCU := atmega2560
F_CPU := 16000000UL
BAUD ?= 115200
BAUDS := 115200 1000000
PORT ?= /dev/ttyACM0
CORE := core/omni_proto.c core/omni_ctrl.c
AVR_SRC := $(CORE) avr/hal_avr.c avr/main.c
WARN := -std=c99 -Wall -Wextra -Werror -Wshadow -Wconversion -Wstrict-prototypes
AVR_CFLAGS := -std=c99 -Wall -Wextra -Werror -Wshadow -Os -mmcu=$(MCU) -DF_CPU=$(F_CPU) -ffunction-sections -fdata-sections
HOST_CFLAGS := $(WARN) -O2 -g
SIM_CFLAGS := -std=gnu99 -Wall -Wextra -Werror -O2 $(shell pkg-config --cflags simavr simavrparts 2>/dev/null)
SIM_LIBS := $(shell pkg-config --libs simavr simavrparts 2>/dev/null || echo -lsimavr) -lelf -lutil -lm

.PRECIOUS: $(BUILD)/omniball_fw_%.elf
.PHONY: all avr host sim arduino flash clean
all: avr
# One image per baud rate (UART0 rate is fixed at build time): omniball_fw_<baud>.{elf,hex}.
avr: $(foreach b,$(BAUDS),$(BUILD)/omniball_fw_$(b).hex)
	avr-size -C --mcu=$(MCU) $(BUILD)/omniball_fw_$(BAUD).elf

$(BUILD)/omniball_fw_%.elf: $(AVR_SRC) core/*.h avr/*.h | $(BUILD)
	avr-gcc $(AVR_CFLAGS) -DOMNI_BAUD=$*UL -Wl,--gc-sections -o $@ $(AVR_SRC)

$(BUILD)/omniball_fw_%.hex: $(BUILD)/omniball_fw_%.elf
	avr-objcopy -O ihex -R .eeprom $< $@

host: $(BUILD)/test_core
$(BUILD)/test_core: $(CORE) host/*.c host/*.h core/*.h | $(BUILD)
	gcc $(HOST_CFLAGS) -o $@ $(CORE) host/hal_host.c host/test_core.c

sim: $(BUILD)/omniball_sim
$(BUILD)/omniball_sim: sim/harness.c | $(BUILD)
	gcc $(SIM_CFLAGS) -o $@ sim/harness.c $(SIM_LIBS)

# An Arduino-IDE sketch folder with the same sources (copied, so the tree has one copy).
arduino: | $(BUILD)
	rm -rf $(BUILD)/arduino && mkdir -p $(BUILD)/arduino/omniball_fw/src/core $(BUILD)/arduino/omniball_fw/src/avr
	cp core/*.c core/*.h $(BUILD)/arduino/omniball_fw/src/core/
	cp avr/*.c avr/*.h $(BUILD)/arduino/omniball_fw/src/avr/
	printf '%s\n' '// omniball reference firmware: the sources are in src/ (firmware/ in the omniball tree).' \
	  '// Their main() and interrupt handlers replace the Arduino core (no Serial, no millis()).' \
	  > $(BUILD)/arduino/omniball_fw/omniball_fw.ino
	@echo "sketch folder: $(BUILD)/arduino/omniball_fw"

flash: $(BUILD)/omniball_fw_$(BAUD).hex
	avrdude -p m2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)
