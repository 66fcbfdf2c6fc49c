/*
 * parms_config.h -- wiring and defaults of the PARMS controller (Arduino Mega 2560).
 *
 * Shared by the sketch (parms.ino) and the simavr harness (../sim/parms_sim.c),
 * so the harness reports exactly the pins the firmware drives. Plain C.
 *
 * Wiring (6 x 6 array, the paper's rig):
 *   scan-line relays  rows 0..5  -> PORTA bits 0..5 = Arduino D22..D27
 *   data-line relays  cols 0..5  -> PORTC bits 0..5 = Arduino D37..D32
 *   scan-line levels  rows 0..5  -> PORTL bits 0..5 = Arduino D49..D44 (0 V / 5 V GPIO)
 *   data-line DACs    cols 0..5  -> MCP4725 on I2C (SDA D20, SCL D21), 12 bit, 0..5 V
 *   status LED                   -> PORTB bit 7 = D13 (on while lines are connected)
 * Relay outputs are active high (pin high = relay closed = line connected); build
 * with RELAY_ACTIVE_LOW=1 for active-low relay boards.
 *
 * DAC addressing (six MCP4725 cannot share one bus with one address variant):
 *   PARMS_DAC_MODE 0 "mux":   a TCA9548A at PARMS_MUX_ADDR, column j on channel j,
 *                             every DAC at 0x60;
 *   PARMS_DAC_MODE 1 "mixed": no multiplexer, columns at 0x60..0x65 (MCP4725A0 with
 *                             A0 = 0/1, A1 parts 0x62/0x63, A2 parts 0x64/0x65).
 * Both can be changed at run time with "CFG MUX" / "CFG DAC".
 */
#ifndef PARMS_CONFIG_H
#define PARMS_CONFIG_H

#define PARMS_PROTO_VERSION 1
#define PARMS_FW_VERSION "0.1.0"

#define PARMS_ROWS 6
#define PARMS_COLS 6
#define PARMS_DAC_BITS 12
#define PARMS_DAC_FULL 4095
#define PARMS_VREF_MV 5000

/* port letters, for the harness; the sketch uses the matching registers */
#define PARMS_ROW_RELAY_PORT 'A'
#define PARMS_COL_RELAY_PORT 'C'
#define PARMS_ROW_GPIO_PORT 'L'
#define PARMS_LED_PORT 'B'
#define PARMS_LED_BIT 7
#define PARMS_LINE_MASK 0x3F

#ifndef PARMS_DAC_MODE
#define PARMS_DAC_MODE 0
#endif
#ifndef PARMS_MUX_ADDR
#define PARMS_MUX_ADDR 0x70
#endif
#define PARMS_DAC_BASE_ADDR 0x60

/* host watchdog: no valid frame for this long -> every relay opens, DACs safe */
#ifndef PARMS_WDOG_MS
#define PARMS_WDOG_MS 500
#endif
/* relay release time: after lines are disconnected, wait this long before levels
 * change and other relays close (mechanical relays release in a few ms), ms */
#ifndef PARMS_RELAY_MS
#define PARMS_RELAY_MS 10
#endif
/* default pixel voltage window, mV (the actuator's [-1, 1] V) */
#define PARMS_VMIN_MV (-1000)
#define PARMS_VMAX_MV 1000
/* CFG WINDOW can widen the window (IR-drop compensation overdrives) up to this, mV */
#define PARMS_WINDOW_HARD_MV 2000
/* safe DAC code when everything floats */
#define PARMS_SAFE_CODE 0
/* step queue capacity (a PS frame of a 6 x 6 array is 12 steps) */
#define PARMS_QCAP 48
/* a started frame must end within this long, ms */
#define PARMS_FRAME_TIMEOUT_MS 250
/* longest frame body, characters */
#define PARMS_LINE_MAX 250

/* error codes (NAK "ERR <code> <name>") */
#define PARMS_E_CRC 1
#define PARMS_E_FRAME 2
#define PARMS_E_CMD 3
#define PARMS_E_ARG 4
#define PARMS_E_WINDOW 5
#define PARMS_E_BUSY 6
#define PARMS_E_STATE 7
#define PARMS_E_I2C 8
#define PARMS_E_FULL 9

#endif
