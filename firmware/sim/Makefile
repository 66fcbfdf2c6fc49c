# simavr harness for the PARMS firmware: needs simavr, libsimavr-dev, libelf-dev.
#   make -C firmware/sim   -> firmware/build/parms_sim
BUILD ?= ../build
CFLAGS ?= -O2 -g -Wall -Wextra -std=gnu11
CPPFLAGS += -I../parms
LDLIBS += -lsimavr -lelf -lm

.PHONY: all clean
all: $(BUILD)/parms_sim

$(BUILD)/parms_sim: parms_sim.c ../parms/parms_config.h
	@mkdir -p $(BUILD)
	$(CC) $(CPPFLAGS) $(CFLAGS) -o $@ parms_sim.c $(LDLIBS)

clean:
	rm -f $(BUILD)/parms_sim
