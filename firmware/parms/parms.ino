/*
 * parms.ino -- PARMS controller firmware for the Arduino Mega 2560.
 *
 * Executes addressing schedules from the host (parmslab.scan): each step sets
 * which of the 12 lines are connected (relays), the scan-line GPIO levels
 * (0 V / 5 V), the data-line MCP4725 codes (12 bit, 0..5 V) and a dwell; or a
 * whole progressive-scan (PS) frame computed here from 36 pixel voltages.
 *
 * Protocol (version PARMS_PROTO_VERSION; parmslab/device/protocol.py is the
 * host side and documents it in full): ASCII frames
 *      $<body>*<CRC16 hex>\n
 * CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over <body>. Host bodies are
 * "<seq> <CMD> <args>", replies "<seq> OK <CMD> k=v ..." or
 * "<seq> ERR <code> <NAME> <detail>", unsolicited events "0 EVT <NAME> ...".
 *
 * Safety: a valid frame must arrive every wdog_ms (default 500 ms) while any
 * line is connected, else every relay opens and the DACs go to the safe code
 * (EVT WDOG). Every pixel voltage (data minus scan line, both connected) is
 * checked against the window before a step is queued; a refused step never
 * reaches the outputs. Switching is break-before-make: lines that open or
 * change level are disconnected first, the relays get relay_ms (default 10 ms)
 * to release, then levels are set, then relays close.
 *
 * Builds with the plain Makefile in this folder's parent (Debian gcc-avr,
 * avr-libc, arduino-core-avr) or with the Arduino IDE.
 */
#include <Arduino.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <string.h>
#include <stdlib.h>
#include "parms_config.h"

#if RELAY_ACTIVE_LOW
#define RELAY_BITS(m) ((uint8_t)(~(m) & PARMS_LINE_MASK))
#else
#define RELAY_BITS(m) ((uint8_t)((m) & PARMS_LINE_MASK))
#endif

struct StepRec {
  uint16_t relays;            /* bit i: row i, bit 6 + j: column j */
  uint8_t gpio;               /* bit i: row i at 5 V */
  uint16_t code[PARMS_COLS];  /* DAC codes of the columns */
  uint32_t dwell_ms;
};

/* ------------------------------------------------------------------ state */
static StepRec q[PARMS_QCAP];
static uint8_t q_head = 0, q_len = 0;

static bool running = false;
static uint32_t step_start = 0, step_dwell = 0, step_count = 0;

static uint16_t out_relays = 0;     /* relays currently closed */
static uint8_t out_gpio = 0;
static uint16_t out_code[PARMS_COLS];

static uint32_t last_valid = 0;
static uint16_t wdog_ms = PARMS_WDOG_MS;
static int16_t vmin_mv = PARMS_VMIN_MV, vmax_mv = PARMS_VMAX_MV;
static uint16_t safe_code = PARMS_SAFE_CODE;
static uint8_t relay_ms = PARMS_RELAY_MS;

static uint8_t mux_addr = (PARMS_DAC_MODE == 0) ? PARMS_MUX_ADDR : 0;
static uint8_t dac_addr[PARMS_COLS];
static uint8_t dac_chan[PARMS_COLS];
static int16_t mux_selected = -1;

static uint16_t n_crc = 0, n_frame = 0, n_cmd = 0, n_window = 0, n_wdog = 0, n_i2c = 0, n_ok = 0;

static char line[PARMS_LINE_MAX + 1];
static uint8_t line_len = 0;
static bool in_frame = false;
static uint32_t frame_start = 0;

/* -------------------------------------------------------------------- CRC */
static uint16_t crc16(const char *s, uint8_t n) {
  uint16_t crc = 0xFFFF;
  for (uint8_t i = 0; i < n; i++) {
    crc ^= (uint16_t)((uint8_t)s[i]) << 8;
    for (uint8_t b = 0; b < 8; b++)
      crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

/* ----------------------------------------------------------------- output */
static char obuf[256];
static uint8_t olen = 0;

static void out_begin(const char *seq) {
  olen = 0;
  obuf[olen++] = '$';
  while (*seq && olen < 20) obuf[olen++] = *seq++;
}
static void out_str(const char *s) {
  while (*s && olen < sizeof(obuf) - 8) obuf[olen++] = *s++;
}
static void out_kv(const char *k, uint32_t v) {
  char num[12];
  out_str(" ");
  out_str(k);
  out_str("=");
  ultoa(v, num, 10);
  out_str(num);
}
static void out_kvh(const char *k, uint16_t v) {
  char num[8];
  out_str(" ");
  out_str(k);
  out_str("=");
  utoa(v, num, 16);
  out_str(num);
}
static void out_kvi(const char *k, int32_t v) {
  char num[12];
  out_str(" ");
  out_str(k);
  out_str("=");
  ltoa(v, num, 10);
  out_str(num);
}
static void out_end(void) {
  static const char hex[] = "0123456789ABCDEF";
  uint16_t c = crc16(obuf + 1, olen - 1);
  obuf[olen++] = '*';
  obuf[olen++] = hex[(c >> 12) & 15];
  obuf[olen++] = hex[(c >> 8) & 15];
  obuf[olen++] = hex[(c >> 4) & 15];
  obuf[olen++] = hex[c & 15];
  obuf[olen++] = '\n';
  Serial.write((const uint8_t *)obuf, olen);
}
static void send_err(const char *seq, uint8_t code, const char *name, const char *detail) {
  char num[6];
  out_begin(seq);
  out_str(" ERR ");
  utoa(code, num, 10);
  out_str(num);
  out_str(" ");
  out_str(name);
  if (detail && *detail) {
    out_str(" ");
    out_str(detail);
  }
  out_end();
}
static void send_evt(const char *name, int32_t a, int32_t b, bool two) {
  char num[12];
  out_begin("0");
  out_str(" EVT ");
  out_str(name);
  if (a >= 0) {
    out_str(" ");
    ltoa(a, num, 10);
    out_str(num);
  }
  if (two) {
    out_str(" ");
    ltoa(b, num, 10);
    out_str(num);
  }
  out_end();
}

/* -------------------------------------------------------------------- I2C */
/* A small blocking TWI master with bounded waits (no Wire library, so a dead
 * bus can never hang the watchdog logic). Returns false on NACK or timeout. */
static bool twi_wait(void) {
  for (uint16_t k = 0; k < 20000; k++)
    if (TWCR & _BV(TWINT)) return true;
  return false;
}
static void twi_stop(void) {
  TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
  for (uint16_t k = 0; k < 2000 && (TWCR & _BV(TWSTO)); k++) {
  }
}
static bool twi_write(uint8_t addr7, const uint8_t *data, uint8_t n) {
  TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN);
  if (!twi_wait()) goto fail;
  if ((TWSR & 0xF8) != 0x08 && (TWSR & 0xF8) != 0x10) goto fail;
  TWDR = (uint8_t)(addr7 << 1);
  TWCR = _BV(TWINT) | _BV(TWEN);
  /* SLA+W ACK is 0x18; simavr 1.6 reports 0x28 here (a real bus never does) */
  if (!twi_wait() || ((TWSR & 0xF8) != 0x18 && (TWSR & 0xF8) != 0x28)) goto fail;
  for (uint8_t i = 0; i < n; i++) {
    TWDR = data[i];
    TWCR = _BV(TWINT) | _BV(TWEN);
    if (!twi_wait() || (TWSR & 0xF8) != 0x28) goto fail;
  }
  twi_stop();
  return true;
fail:
  twi_stop();
  return false;
}
static bool dac_write(uint8_t j, uint16_t code) {
  if (mux_addr && dac_chan[j] < 8) {
    if (mux_selected != dac_chan[j]) {
      uint8_t sel = (uint8_t)(1u << dac_chan[j]);
      if (!twi_write(mux_addr, &sel, 1)) {
        mux_selected = -1;
        n_i2c++;
        return false;
      }
      mux_selected = dac_chan[j];
    }
  }
  /* MCP4725 fast-mode write: 0 0 PD1 PD0 D11..D8, D7..D0 (PD = 00: normal) */
  uint8_t b[2] = {(uint8_t)((code >> 8) & 0x0F), (uint8_t)(code & 0xFF)};
  if (!twi_write(dac_addr[j], b, 2)) {
    mux_selected = -1;
    n_i2c++;
    return false;
  }
  out_code[j] = code;
  return true;
}

/* ---------------------------------------------------------------- outputs */
static void write_relays(uint16_t m) {
  PORTA = (uint8_t)((PORTA & ~PARMS_LINE_MASK) | RELAY_BITS(m));
  PORTC = (uint8_t)((PORTC & ~PARMS_LINE_MASK) | RELAY_BITS(m >> 6));
  if (m)
    PORTB |= _BV(PARMS_LED_BIT);
  else
    PORTB &= (uint8_t)~_BV(PARMS_LED_BIT);
  out_relays = m;
}
static void write_gpio(uint8_t g) {
  PORTL = (uint8_t)((PORTL & ~PARMS_LINE_MASK) | (g & PARMS_LINE_MASK));
  out_gpio = g;
}
/* every line floats, DACs to the safe code, scan lines low */
static void go_safe(void) {
  write_relays(0);
  for (uint8_t j = 0; j < PARMS_COLS; j++) dac_write(j, safe_code);
  write_gpio(0);
  running = false;
}
static void abort_run(void) {
  go_safe();
  q_len = 0;
  q_head = 0;
}

/* break-before-make application of one step; false on an I2C fault */
static bool apply_step(const StepRec *s) {
  uint16_t keep = out_relays & s->relays;
  for (uint8_t i = 0; i < PARMS_ROWS; i++)
    if ((keep & (1u << i)) && (((out_gpio ^ s->gpio) >> i) & 1)) keep &= (uint16_t)~(1u << i);
  for (uint8_t j = 0; j < PARMS_COLS; j++)
    if ((keep & (1u << (6 + j))) && out_code[j] != s->code[j]) keep &= (uint16_t)~(1u << (6 + j));
  if (keep != out_relays) {
    write_relays(keep);
    if (relay_ms) delay(relay_ms); /* let the opened relays release before anything changes */
  }
  uint8_t g = 0;
  for (uint8_t i = 0; i < PARMS_ROWS; i++)
    if (s->relays & (1u << i)) g |= (uint8_t)(s->gpio & (1u << i));
  if (g != out_gpio) write_gpio(g);
  for (uint8_t j = 0; j < PARMS_COLS; j++)
    if ((s->relays & (1u << (6 + j))) && out_code[j] != s->code[j])
      if (!dac_write(j, s->code[j])) return false;
  if (s->relays != out_relays) write_relays(s->relays);
  return true;
}

static void start_next_step(void) {
  if (q_len == 0) {
    go_safe();
    send_evt("DONE", (int32_t)step_count, 0, false);
    return;
  }
  StepRec *s = &q[q_head];
  if (!apply_step(s)) {
    abort_run();
    send_evt("FAULT", PARMS_E_I2C, 0, false);
    return;
  }
  step_start = millis();
  step_dwell = s->dwell_ms;
  q_head = (uint8_t)((q_head + 1) % PARMS_QCAP);
  q_len--;
  step_count++;
  running = true;
  send_evt("STEP", (int32_t)step_count, q_len, true);
}

/* ------------------------------------------------------------ the window */
static bool pixel_ok(int32_t pix_codes) {
  int32_t lhs = pix_codes * (int32_t)PARMS_VREF_MV;
  return lhs >= (int32_t)vmin_mv * PARMS_DAC_FULL && lhs <= (int32_t)vmax_mv * PARMS_DAC_FULL;
}
static bool step_in_window(const StepRec *s) {
  for (uint8_t i = 0; i < PARMS_ROWS; i++) {
    if (!(s->relays & (1u << i))) continue;
    int32_t row = (s->gpio & (1u << i)) ? PARMS_DAC_FULL : 0;
    for (uint8_t j = 0; j < PARMS_COLS; j++)
      if ((s->relays & (1u << (6 + j))) && !pixel_ok((int32_t)s->code[j] - row)) return false;
  }
  return true;
}

/* -------------------------------------------------------------- commands */
#define MAXTOK 44
static char *tok[MAXTOK];
static uint8_t ntok = 0;

static bool parse_long(const char *s, long lo, long hi, long *out, int base) {
  char *end;
  if (!s || !*s) return false;
  long v = strtol(s, &end, base);
  if (*end || v < lo || v > hi) return false;
  *out = v;
  return true;
}

static void reply_ok(const char *seq, const char *cmd) {
  out_begin(seq);
  out_str(" OK ");
  out_str(cmd);
}

static void cmd_status(const char *seq) {
  reply_ok(seq, "STATUS");
  out_str(running ? " state=RUN" : " state=IDLE");
  out_kv("step", step_count);
  out_kv("queued", q_len);
  out_kvh("relays", out_relays);
  out_kvh("gpio", out_gpio);
  out_kv("crc", n_crc);
  out_kv("frame", n_frame);
  out_kv("cmd", n_cmd);
  out_kv("window", n_window);
  out_kv("wdog", n_wdog);
  out_kv("i2c", n_i2c);
  out_kv("ok", n_ok);
  out_kv("wdog_ms", wdog_ms);
  out_kv("relay_ms", relay_ms);
  out_kvi("vmin_mv", vmin_mv);
  out_kvi("vmax_mv", vmax_mv);
  out_end();
}

static void cmd_cfg(const char *seq) {
  long a, b, c;
  if (running) {
    send_err(seq, PARMS_E_BUSY, "BUSY", "CFG while running");
    return;
  }
  const char *what = ntok > 2 ? tok[2] : "";
  bool ok = false;
  if (!strcmp(what, "WDOG") && ntok == 4 && parse_long(tok[3], 100, 60000, &a, 10)) {
    wdog_ms = (uint16_t)a;
    ok = true;
  } else if (!strcmp(what, "WINDOW") && ntok == 5 && parse_long(tok[3], -PARMS_WINDOW_HARD_MV, 0, &a, 10) &&
             parse_long(tok[4], 0, PARMS_WINDOW_HARD_MV, &b, 10)) {
    vmin_mv = (int16_t)a;
    vmax_mv = (int16_t)b;
    ok = true;
  } else if (!strcmp(what, "MUX") && ntok == 4 && parse_long(tok[3], 0, 0x77, &a, 16) &&
             (a == 0 || a >= 0x70)) {
    mux_addr = (uint8_t)a;
    mux_selected = -1;
    ok = true;
  } else if (!strcmp(what, "DAC") && ntok == 6 && parse_long(tok[3], 0, PARMS_COLS - 1, &a, 10) &&
             parse_long(tok[4], 0x60, 0x67, &b, 16) && parse_long(tok[5], -1, 7, &c, 10)) {
    dac_addr[a] = (uint8_t)b;
    dac_chan[a] = c < 0 ? 0xFF : (uint8_t)c;
    mux_selected = -1;
    ok = true;
  } else if (!strcmp(what, "RELAY") && ntok == 4 && parse_long(tok[3], 0, 100, &a, 10)) {
    relay_ms = (uint8_t)a;
    ok = true;
  } else if (!strcmp(what, "SAFE") && ntok == 4 && parse_long(tok[3], 0, PARMS_DAC_FULL, &a, 10)) {
    safe_code = (uint16_t)a;
    ok = true;
  }
  if (!ok) {
    send_err(seq, PARMS_E_ARG, "ARG", "CFG WDOG ms|WINDOW vmin vmax|MUX hex|DAC j hex ch|RELAY ms|SAFE code");
    return;
  }
  reply_ok(seq, "CFG");
  out_str(" ");
  out_str(what);
  out_end();
}

static bool queue_push(const StepRec *s) {
  if (q_len >= PARMS_QCAP) return false;
  q[(q_head + q_len) % PARMS_QCAP] = *s;
  q_len++;
  return true;
}

/* STEP <relays hex> <gpio hex> <code0|-> ... <code5|-> <dwell ms> */
static void cmd_step(const char *seq) {
  long v;
  StepRec s;
  if (ntok != 2 + 2 + PARMS_COLS + 1) {
    send_err(seq, PARMS_E_ARG, "ARG", "STEP relays gpio c0..c5 dwell_ms");
    return;
  }
  if (!parse_long(tok[2], 0, 0xFFF, &v, 16)) {
    send_err(seq, PARMS_E_ARG, "ARG", "relays: hex mask 0..fff");
    return;
  }
  s.relays = (uint16_t)v;
  if (!parse_long(tok[3], 0, PARMS_LINE_MASK, &v, 16)) {
    send_err(seq, PARMS_E_ARG, "ARG", "gpio: hex mask 0..3f");
    return;
  }
  s.gpio = (uint8_t)v;
  for (uint8_t j = 0; j < PARMS_COLS; j++) {
    const char *t = tok[4 + j];
    bool on = s.relays & (1u << (6 + j));
    if (!strcmp(t, "-")) {
      if (on) {
        send_err(seq, PARMS_E_ARG, "ARG", "connected column needs a code 0..4095");
        return;
      }
      s.code[j] = out_code[j];
    } else if (parse_long(t, 0, PARMS_DAC_FULL, &v, 10)) {
      s.code[j] = on ? (uint16_t)v : out_code[j];
    } else {
      send_err(seq, PARMS_E_ARG, "ARG", "code: 0..4095 or -");
      return;
    }
  }
  if (!parse_long(tok[4 + PARMS_COLS], 1, 3600000L, &v, 10)) {
    send_err(seq, PARMS_E_ARG, "ARG", "dwell_ms: 1..3600000");
    return;
  }
  s.dwell_ms = (uint32_t)v;
  if (!step_in_window(&s)) {
    n_window++;
    send_err(seq, PARMS_E_WINDOW, "WINDOW", "pixel voltage outside the window");
    return;
  }
  if (!queue_push(&s)) {
    send_err(seq, PARMS_E_FULL, "FULL", "step queue full");
    return;
  }
  reply_ok(seq, "STEP");
  out_kv("queued", q_len);
  out_end();
}

static uint16_t mv_to_code(int32_t mv) {
  /* round half away from zero of mv * 4095 / 5000 = mv * 819 / 1000 */
  return (uint16_t)((mv * 819L + 500L) / 1000L);
}

/* FRAME <dwell ms> <v00 mV> ... <v55 mV>: positive round (scan line at 0 V, data
 * lines at V for V > 0), then negative round (scan line at 5 V, data lines at
 * 5 V + V for V < 0); all other lines float; one step per row and round. */
static void cmd_frame(const char *seq) {
  long v, dwell;
  int16_t mv[PARMS_ROWS][PARMS_COLS];
  if (ntok != 3 + PARMS_ROWS * PARMS_COLS) {
    send_err(seq, PARMS_E_ARG, "ARG", "FRAME dwell_ms v00..v55 (mV)");
    return;
  }
  if (!parse_long(tok[2], 1, 3600000L, &dwell, 10)) {
    send_err(seq, PARMS_E_ARG, "ARG", "dwell_ms: 1..3600000");
    return;
  }
  for (uint8_t k = 0; k < PARMS_ROWS * PARMS_COLS; k++) {
    if (!parse_long(tok[3 + k], -PARMS_VREF_MV, PARMS_VREF_MV, &v, 10)) {
      send_err(seq, PARMS_E_ARG, "ARG", "pixel: integer mV");
      return;
    }
    if (v < vmin_mv || v > vmax_mv) {
      n_window++;
      send_err(seq, PARMS_E_WINDOW, "WINDOW", "pixel voltage outside the window");
      return;
    }
    mv[k / PARMS_COLS][k % PARMS_COLS] = (int16_t)v;
  }
  if (q_len + 2 * PARMS_ROWS > PARMS_QCAP) {
    send_err(seq, PARMS_E_FULL, "FULL", "step queue full");
    return;
  }
  for (uint8_t round = 0; round < 2; round++) {
    for (uint8_t i = 0; i < PARMS_ROWS; i++) {
      StepRec s;
      s.relays = (uint16_t)(1u << i);
      s.gpio = round ? (uint8_t)(1u << i) : 0;
      s.dwell_ms = (uint32_t)dwell;
      for (uint8_t j = 0; j < PARMS_COLS; j++) {
        int16_t x = mv[i][j];
        s.code[j] = 0;
        if (round == 0 && x > 0) {
          s.relays |= (uint16_t)(1u << (6 + j));
          s.code[j] = mv_to_code(x);
        } else if (round == 1 && x < 0) {
          s.relays |= (uint16_t)(1u << (6 + j));
          s.code[j] = (uint16_t)(PARMS_DAC_FULL - mv_to_code(-x));
        }
      }
      queue_push(&s); /* floating columns: no DAC write (apply_step) */
    }
  }
  reply_ok(seq, "FRAME");
  out_kv("queued", q_len);
  out_end();
  if (!running) {
    step_count = 0;
    start_next_step();
  }
}

static void handle_body(char *body, uint8_t n) {
  /* body: "<seq> <CMD> args" */
  ntok = 0;
  char *p = body;
  body[n] = 0;
  while (*p && ntok < MAXTOK) {
    while (*p == ' ') *p++ = 0;
    if (!*p) break;
    tok[ntok++] = p;
    while (*p && *p != ' ') p++;
  }
  long seqv;
  if (ntok < 2 || !parse_long(tok[0], 0, 65535, &seqv, 10)) {
    n_frame++;
    send_err("0", PARMS_E_FRAME, "FRAME", "body must be: seq CMD args");
    return;
  }
  last_valid = millis();
  const char *seq = tok[0];
  const char *cmd = tok[1];
  if (!strcmp(cmd, "HELLO")) {
    char num[8];
    reply_ok(seq, "HELLO");
    out_str(" PARMS");
    out_kv("proto", PARMS_PROTO_VERSION);
    out_str(" fw=" PARMS_FW_VERSION);
    out_kv("rows", PARMS_ROWS);
    out_kv("cols", PARMS_COLS);
    out_kv("bits", PARMS_DAC_BITS);
    out_kv("vref_mv", PARMS_VREF_MV);
    out_kv("qcap", PARMS_QCAP);
    out_kv("line", PARMS_LINE_MAX);
    out_str(" mux=");
    utoa(mux_addr, num, 16);
    out_str(num);
    out_end();
  } else if (!strcmp(cmd, "PING")) {
    reply_ok(seq, "PING");
    out_kv("ms", millis());
    out_end();
  } else if (!strcmp(cmd, "STATUS")) {
    cmd_status(seq);
  } else if (!strcmp(cmd, "CFG")) {
    cmd_cfg(seq);
  } else if (!strcmp(cmd, "STEP")) {
    cmd_step(seq);
  } else if (!strcmp(cmd, "FRAME")) {
    cmd_frame(seq);
  } else if (!strcmp(cmd, "RUN")) {
    if (!running && q_len == 0) {
      send_err(seq, PARMS_E_STATE, "STATE", "no steps queued");
      return;
    }
    reply_ok(seq, "RUN");
    out_kv("queued", q_len);
    out_end();
    if (!running) {
      step_count = 0;
      start_next_step();
    }
  } else if (!strcmp(cmd, "STOP") || !strcmp(cmd, "CLEAR")) {
    abort_run();
    reply_ok(seq, cmd);
    out_end();
  } else {
    n_cmd++;
    send_err(seq, PARMS_E_CMD, "CMD", "unknown command");
    return;
  }
  n_ok++;
}

static int hexval(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  return -1;
}

static void handle_frame(void) {
  /* line = body '*' 4 hex */
  if (line_len < 6 || line[line_len - 5] != '*') {
    n_frame++;
    send_err("0", PARMS_E_FRAME, "FRAME", "missing *CRC");
    return;
  }
  uint16_t want = 0;
  for (uint8_t k = line_len - 4; k < line_len; k++) {
    int h = hexval(line[k]);
    if (h < 0) {
      n_frame++;
      send_err("0", PARMS_E_FRAME, "FRAME", "bad CRC digits");
      return;
    }
    want = (uint16_t)((want << 4) | (uint16_t)h);
  }
  uint8_t n = line_len - 5;
  if (crc16(line, n) != want) {
    n_crc++;
    send_err("0", PARMS_E_CRC, "CRC", "checksum mismatch");
    return;
  }
  handle_body(line, n);
}

static void poll_serial(void) {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '$') {
      if (in_frame) {
        n_frame++; /* truncated: a new frame began before this one ended */
        send_err("0", PARMS_E_FRAME, "FRAME", "truncated frame");
      }
      in_frame = true;
      line_len = 0;
      frame_start = millis();
    } else if (c == '\n' || c == '\r') {
      if (in_frame) {
        in_frame = false;
        handle_frame();
      }
    } else if (in_frame) {
      if (line_len >= PARMS_LINE_MAX) {
        in_frame = false;
        n_frame++;
        send_err("0", PARMS_E_FRAME, "FRAME", "frame too long");
      } else {
        line[line_len++] = c;
      }
    }
  }
  if (in_frame && millis() - frame_start > PARMS_FRAME_TIMEOUT_MS) {
    in_frame = false;
    n_frame++;
    send_err("0", PARMS_E_FRAME, "FRAME", "truncated frame (timeout)");
  }
}

/* ------------------------------------------------------------ setup/loop */
void setup() {
  MCUSR = 0;
  wdt_disable();
  /* lines float from the first microseconds */
  PORTA &= (uint8_t)~PARMS_LINE_MASK;
  PORTC &= (uint8_t)~PARMS_LINE_MASK;
#if RELAY_ACTIVE_LOW
  PORTA |= PARMS_LINE_MASK;
  PORTC |= PARMS_LINE_MASK;
#endif
  DDRA |= PARMS_LINE_MASK;
  DDRC |= PARMS_LINE_MASK;
  PORTL &= (uint8_t)~PARMS_LINE_MASK;
  DDRL |= PARMS_LINE_MASK;
  DDRB |= _BV(PARMS_LED_BIT);
  for (uint8_t j = 0; j < PARMS_COLS; j++) {
#if PARMS_DAC_MODE == 0
    dac_addr[j] = PARMS_DAC_BASE_ADDR;
    dac_chan[j] = j;
#else
    dac_addr[j] = (uint8_t)(PARMS_DAC_BASE_ADDR + j);
    dac_chan[j] = 0xFF;
#endif
    out_code[j] = 0xFFFF;
  }
  /* I2C at 100 kHz: SCL = F_CPU / (16 + 2 TWBR) */
  TWSR = 0;
  TWBR = (uint8_t)((F_CPU / 100000UL - 16) / 2);
  TWCR = _BV(TWEN);
  Serial.begin(115200);
  go_safe();
  last_valid = millis();
#ifndef PARMS_NO_HW_WDT
  wdt_enable(WDTO_2S);
#endif
  send_evt("BOOT", PARMS_PROTO_VERSION, 0, false);
}

void loop() {
#ifndef PARMS_NO_HW_WDT
  wdt_reset();
#endif
  poll_serial();
  uint32_t now = millis();
  if ((out_relays || running) && now - last_valid > wdog_ms) {
    abort_run();
    n_wdog++;
    send_evt("WDOG", (int32_t)n_wdog, 0, false);
  }
  if (running && now - step_start >= step_dwell) start_next_step();
  /* idle until the next interrupt (UART byte, or the 1 ms timer tick): saves power
   * on the board, and lets simavr skip the idle cycles */
  if (Serial.available() == 0) {
    set_sleep_mode(SLEEP_MODE_IDLE);
    sleep_mode();
  }
}
