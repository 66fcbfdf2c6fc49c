/*
 * parms_sim.c -- run the PARMS firmware on a simulated ATmega2560 (simavr).
 *
 *   parms_sim [options] build/parms.elf
 *     --port N        TCP port on 127.0.0.1 for UART0 (0: pick a free one; default 0)
 *     --speed F       simulated seconds per wall second (1: real time, default;
 *                     0: as fast as possible)
 *     --dacs MODE     emulated I2C wiring: "mux" (TCA9548A at 0x70, an MCP4725 at
 *                     0x60 on channels 0..5; default) or "mixed" (MCP4725 at
 *                     0x60..0x65, no multiplexer)
 *     --missing J     leave out the DAC of column J (to test I2C faults)
 *     --max-seconds S exit after S wall seconds (default 900)
 *
 * UART0 is bridged to one TCP client at a time (pyserial opens it as
 * socket://127.0.0.1:PORT; a new client may connect after the old one left).
 * On stdout the harness prints "PORT <n>" once, then one line per event:
 *   EV <t_us> RELAY_ROWS 0x<mask>   scan-line relays (PORTA bits 0..5) changed
 *   EV <t_us> RELAY_COLS 0x<mask>   data-line relays (PORTC bits 0..5) changed
 *   EV <t_us> GPIO_ROWS 0x<mask>    scan-line levels (PORTL bits 0..5) changed
 *   EV <t_us> DAC <col> <code>      MCP4725 of column <col> written (fast mode)
 *   EV <t_us> MUX 0x<mask>          TCA9548A channel mask written
 *   EV <t_us> RX <n>                n bytes arrived from the host
 *   EV <t_us> CONNECT | DISCONNECT  host connected / left
 * t_us is simulated time in microseconds.
 *
 * simavr pitfalls handled here: the UART's poll-sleep flag is cleared (else
 * simulated time crawls), port changes are read from the IOPORT_IRQ_PIN_ALL
 * notification, TCP_NODELAY is set, host bytes are paced at the UART byte rate.
 */
#define _DEFAULT_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_twi.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>

#include "parms_config.h"

static avr_t *avr;
static int listen_fd = -1, client_fd = -1;

/* host -> MCU bytes waiting to be fed to the UART */
static uint8_t rxq[1 << 16];
static size_t rx_head = 0, rx_len = 0;
static int uart_xoff = 0;
static avr_irq_t *uart_in_irq;
/* MCU -> host */
static uint8_t txq[1 << 16];
static size_t tx_len = 0;

static double t_us(void) { return (double)avr->cycle * 1e6 / (double)avr->frequency; }

static void ev(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
#include <stdarg.h>
static void ev(const char *fmt, ...) {
  va_list ap;
  printf("EV %.0f ", t_us());
  va_start(ap, fmt);
  vprintf(fmt, ap);
  va_end(ap);
  printf("\n");
  fflush(stdout);
}

/* ------------------------------------------------------------------ UART */
static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (tx_len < sizeof(txq)) txq[tx_len++] = (uint8_t)value;
}
static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)value;
  (void)param;
  uart_xoff = 0;
}
static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  uart_xoff = value ? 1 : 0;
}

/* ----------------------------------------------------------------- ports */
static int last_port[3] = {-1, -1, -1};
static void port_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  int which = (int)(intptr_t)param;
  static const char *names[3] = {"RELAY_ROWS", "RELAY_COLS", "GPIO_ROWS"};
  int v = (int)(value & PARMS_LINE_MASK);
  if (v != last_port[which]) {
    last_port[which] = v;
    ev("%s 0x%02x", names[which], v);
  }
}

/* ------------------------------------------------------------------- I2C */
#define NDEV PARMS_COLS
static struct {
  int present, chan, addr; /* chan -1: directly on the bus */
} dac[NDEV];
static int mux_present = 1, mux_addr = PARMS_MUX_ADDR, mux_mask = 0;
static int sel = -2; /* -2 none, -1 mux, >= 0 dac index */
static int nbytes = 0;
static uint8_t bytes[4];
static avr_irq_t *twi_in_irq;

static void twi_hook(avr_irq_t *irq, uint32_t value, void *param) {
  if (getenv("PARMS_SIM_DEBUG")) fprintf(stderr, "twi %08x\n", value);
  (void)irq;
  (void)param;
  avr_twi_msg_irq_t v;
  v.u.v = value;
  if (v.u.twi.msg & TWI_COND_STOP) {
    sel = -2;
    nbytes = 0;
  }
  if (v.u.twi.msg & TWI_COND_START) {
    int a7 = v.u.twi.addr >> 1;
    sel = -2;
    nbytes = 0;
    if (mux_present && a7 == mux_addr) {
      sel = -1;
    } else {
      for (int k = 0; k < NDEV; k++) {
        if (!dac[k].present || dac[k].addr != a7) continue;
        if (dac[k].chan >= 0 && !(mux_present && (mux_mask >> dac[k].chan) & 1)) continue;
        sel = k;
        break;
      }
    }
    if (sel != -2 && !(v.u.twi.addr & 1)) avr_raise_irq(twi_in_irq, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
    return;
  }
  if ((v.u.twi.msg & TWI_COND_WRITE) && sel != -2) {
    avr_raise_irq(twi_in_irq, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
    if (nbytes < 4) bytes[nbytes] = v.u.twi.data;
    nbytes++;
    if (sel == -1) {
      mux_mask = v.u.twi.data;
      ev("MUX 0x%02x", mux_mask);
    } else if (nbytes == 2 && (bytes[0] & 0xC0) == 0) {
      /* MCP4725 fast mode: 0 0 PD1 PD0 D11..D8, D7..D0 */
      int code = ((bytes[0] & 0x0F) << 8) | bytes[1];
      ev("DAC %d %d%s", sel, code, (bytes[0] & 0x30) ? " PD" : "");
      nbytes = 0; /* fast mode may repeat within one transaction */
    }
  }
}

static void twi_status_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(stderr, "twi status %02x\n", value);
}

/* ---------------------------------------------------------------- socket */
static void set_nonblock(int fd) { fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK); }

static void net_poll(void) {
  if (client_fd < 0) {
    int fd = accept(listen_fd, NULL, NULL);
    if (fd >= 0) {
      int one = 1;
      setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
      set_nonblock(fd);
      client_fd = fd;
      tx_len = 0; /* the host flushes on open anyway */
      ev("CONNECT");
    }
    return;
  }
  uint8_t buf[4096];
  size_t room = sizeof(rxq) - rx_len;
  if (room > sizeof(buf)) room = sizeof(buf);
  ssize_t n = room ? recv(client_fd, buf, room, 0) : 0;
  if (n > 0) {
    for (ssize_t k = 0; k < n; k++) rxq[(rx_head + rx_len + (size_t)k) % sizeof(rxq)] = buf[k];
    rx_len += (size_t)n;
    ev("RX %zd", n);
  } else if (n == 0 && room) {
    close(client_fd);
    client_fd = -1;
    rx_len = 0;
    ev("DISCONNECT");
    return;
  } else if (errno != EAGAIN && errno != EWOULDBLOCK) {
    close(client_fd);
    client_fd = -1;
    rx_len = 0;
    ev("DISCONNECT");
    return;
  }
  if (tx_len) {
    ssize_t w = send(client_fd, txq, tx_len, MSG_NOSIGNAL);
    if (w > 0) {
      memmove(txq, txq + w, tx_len - (size_t)w);
      tx_len -= (size_t)w;
    }
  }
}

static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

int main(int argc, char **argv) {
  int port = 0;
  double speed = 1.0, max_seconds = 900.0;
  const char *elf = NULL, *mode = "mux";
  int missing = -1;
  for (int k = 1; k < argc; k++) {
    if (!strcmp(argv[k], "--port") && k + 1 < argc)
      port = atoi(argv[++k]);
    else if (!strcmp(argv[k], "--speed") && k + 1 < argc)
      speed = atof(argv[++k]);
    else if (!strcmp(argv[k], "--dacs") && k + 1 < argc)
      mode = argv[++k];
    else if (!strcmp(argv[k], "--missing") && k + 1 < argc)
      missing = atoi(argv[++k]);
    else if (!strcmp(argv[k], "--max-seconds") && k + 1 < argc)
      max_seconds = atof(argv[++k]);
    else if (argv[k][0] != '-')
      elf = argv[k];
    else {
      fprintf(stderr, "parms_sim: unknown option %s\n", argv[k]);
      return 2;
    }
  }
  if (!elf) {
    fprintf(stderr, "usage: parms_sim [--port N] [--speed F] [--dacs mux|mixed] [--missing J] firmware.elf\n");
    return 2;
  }
  if (strcmp(mode, "mux") && strcmp(mode, "mixed")) {
    fprintf(stderr, "parms_sim: --dacs must be mux or mixed, got %s\n", mode);
    return 2;
  }
  mux_present = !strcmp(mode, "mux");
  for (int k = 0; k < NDEV; k++) {
    dac[k].present = (k != missing);
    dac[k].chan = mux_present ? k : -1;
    dac[k].addr = mux_present ? PARMS_DAC_BASE_ADDR : PARMS_DAC_BASE_ADDR + k;
  }

  elf_firmware_t fw;
  memset(&fw, 0, sizeof(fw));
  if (elf_read_firmware(elf, &fw) != 0) {
    fprintf(stderr, "parms_sim: cannot read %s\n", elf);
    return 1;
  }
  strcpy(fw.mmcu, "atmega2560");
  fw.frequency = 16000000;
  avr = avr_make_mcu_by_name(fw.mmcu);
  if (!avr) {
    fprintf(stderr, "parms_sim: simavr has no atmega2560\n");
    return 1;
  }
  avr_init(avr);
  avr->log = 0;
  avr_load_firmware(avr, &fw);

  /* UART0: clear poll-sleep (and stdio echo), hook output and flow control */
  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_hook, NULL);

  const char ports[3] = {PARMS_ROW_RELAY_PORT, PARMS_COL_RELAY_PORT, PARMS_ROW_GPIO_PORT};
  for (int k = 0; k < 3; k++)
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(ports[k]), IOPORT_IRQ_PIN_ALL), port_hook,
                            (void *)(intptr_t)k);

  twi_in_irq = avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT);
  if (getenv("PARMS_SIM_DEBUG"))
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_STATUS), twi_status_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), twi_hook, NULL);

  /* TCP listener */
  listen_fd = socket(AF_INET, SOCK_STREAM, 0);
  int one = 1;
  setsockopt(listen_fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
  struct sockaddr_in sa;
  memset(&sa, 0, sizeof(sa));
  sa.sin_family = AF_INET;
  sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  sa.sin_port = htons((uint16_t)port);
  if (bind(listen_fd, (struct sockaddr *)&sa, sizeof(sa)) != 0 || listen(listen_fd, 1) != 0) {
    fprintf(stderr, "parms_sim: cannot listen on 127.0.0.1:%d: %s\n", port, strerror(errno));
    return 1;
  }
  socklen_t sl = sizeof(sa);
  getsockname(listen_fd, (struct sockaddr *)&sa, &sl);
  set_nonblock(listen_fd);
  printf("PORT %d\n", ntohs(sa.sin_port));
  fflush(stdout);
  signal(SIGPIPE, SIG_IGN);

  const avr_cycle_count_t byte_cycles = (avr_cycle_count_t)(avr->frequency / 10000); /* 100 us per byte */
  avr_cycle_count_t next_byte = 0;
  double t0 = wall_s(), last_check = t0;
  pid_t parent = getppid();
  for (;;) {
    for (int k = 0; k < 4000; k++) {
      int st = avr_run(avr);
      if (st == cpu_Done || st == cpu_Crashed) {
        fprintf(stderr, "parms_sim: the AVR stopped (state %d)\n", st);
        return 3;
      }
      if (rx_len && !uart_xoff && avr->cycle >= next_byte) {
        uint8_t b = rxq[rx_head];
        rx_head = (rx_head + 1) % sizeof(rxq);
        rx_len--;
        next_byte = avr->cycle + byte_cycles;
        avr_raise_irq(uart_in_irq, b);
      }
    }
    net_poll();
    double now = wall_s();
    if (speed > 0) {
      double ahead = t_us() * 1e-6 / speed - (now - t0);
      if (ahead > 0.001) usleep((useconds_t)(ahead > 0.005 ? 5000 : ahead * 1e6));
    }
    if (now - last_check > 0.5) {
      last_check = now;
      if (getppid() != parent) return 0; /* the test process died: do not linger */
      if (now - t0 > max_seconds) return 0;
    }
  }
}
