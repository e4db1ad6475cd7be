/*
 * servo_sim: runs the plain-serial servo firmware in simavr (libsimavr), paced to wall-clock time, with its
 * UART on a pseudo-terminal, and logs what the servo would see.
 *
 *   servo_sim --elf FILE --log FILE [--seconds S] [--ppm P] [--link PATH]
 *
 * Prints "PTY <slave path>" on stdout once the pty exists (and symlinks it to --link if given).
 *
 * Pacing. Simulated cycle c happens at host time T0 + c / (16 MHz * (1 + P/1e6)): the harness runs the core
 * until the next event or 50 µs of simulated time, then sleeps until that instant, so simulated time tracks
 * the wall clock (a device whose clock runs P ppm fast, like an Uno's ceramic resonator, when P != 0). It only
 * ever sleeps, so if the host cannot keep up the simulation falls behind; the lag is measured and logged.
 *
 * The serial line. Bytes the firmware writes to UDR0 are serialised like on a wire at the baud the firmware
 * programmed (UBRR0, U2X0; 8N1): each is handed to the pty at the simulated instant its stop bit ends. Bytes
 * from the host are fed to the UART one byte-time apart. (simavr's uart_pty would hand bytes over when UDR0
 * is written and through a polling thread, which would blur the transmit timing that servo_bridge corrects.)
 *
 * The log (text, one event a line; cycles are simulated CPU cycles):
 *   H <realtime_T0_ns> <cycles_per_host_second>   once, first line: converts cycles to host time
 *   R <cycle>              pin 9 (OC1A) rising edge: a PWM frame starts
 *   F <cycle>              pin 9 falling edge
 *   W <cycle> <value>      firmware wrote OCR1A (Timer1 PWM IRQ); on hardware it is latched at the next BOTTOM
 *   X <cycle> <byte>       a byte left the device (end of its stop bit)
 *   I <cycle> <byte>       a byte from the host reached the UART
 *   G <cycle> <lag_ns>     the simulation was more than 2 ms behind the wall clock here (at most 10 a second)
 *   L <max_lag_ns> <dropped_bytes>   once, last line
 * simavr 1.6 does not move the pin 9 falling edge when OCR1A changes at run time, so the commanded width must
 * be taken from the W lines and the frame timing from the R lines.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"

#define F_CPU 16000000.0
#define TX_QUEUE 8192
#define RX_QUEUE 1024
#define UCSR0A_ADDR 0xC0
#define UBRR0L_ADDR 0xC4
#define UBRR0H_ADDR 0xC5

static avr_t *avr;
static FILE *log_file;
static volatile sig_atomic_t stop_requested;

static struct {
  avr_cycle_count_t finish[TX_QUEUE];
  uint8_t byte[TX_QUEUE];
  unsigned head, tail;
  avr_cycle_count_t line_free;
  unsigned long dropped;
} tx;

static struct {
  uint8_t byte[RX_QUEUE];
  unsigned head, tail;
  avr_cycle_count_t next_cycle;
} rx;

static void on_stop(int sig) {
  (void)sig;
  stop_requested = 1;
}

static avr_cycle_count_t cycles_per_byte(void) {
  unsigned ubrr = avr->data[UBRR0L_ADDR] | ((avr->data[UBRR0H_ADDR] & 0x0F) << 8);
  unsigned divisor = (avr->data[UCSR0A_ADDR] & 0x02) ? 8 : 16;  // U2X0 halves the divisor
  return (avr_cycle_count_t)10 * divisor * (ubrr + 1);          // start + 8 data + stop bits
}

static void on_pin9(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(log_file, "%c %" PRIu64 "\n", value ? 'R' : 'F', (uint64_t)avr->cycle);
}

static void on_ocr1a(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(log_file, "W %" PRIu64 " %u\n", (uint64_t)avr->cycle, value);
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  avr_cycle_count_t start = avr->cycle > tx.line_free ? avr->cycle : tx.line_free;
  avr_cycle_count_t finish = start + cycles_per_byte();
  tx.line_free = finish;
  if (tx.head - tx.tail >= TX_QUEUE) {
    tx.dropped++;
    return;
  }
  tx.finish[tx.head % TX_QUEUE] = finish;
  tx.byte[tx.head % TX_QUEUE] = (uint8_t)value;
  tx.head++;
}

static int64_t mono_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t real_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_REALTIME, &ts);
  return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_until_mono(int64_t t) {
  struct timespec ts = {(time_t)(t / 1000000000LL), (long)(t % 1000000000LL)};
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR && !stop_requested) {
  }
}

static void usage(void) {
  fprintf(stderr, "usage: servo_sim --elf FILE --log FILE [--seconds S] [--ppm P] [--link PATH]\n");
  exit(2);
}

int main(int argc, char **argv) {
  const char *elf = NULL, *log_path = NULL, *link_path = NULL;
  double seconds = 1e9, ppm = 0;
  for (int i = 1; i < argc; i++) {
    if (i + 1 >= argc) usage();
    if (!strcmp(argv[i], "--elf")) elf = argv[++i];
    else if (!strcmp(argv[i], "--log")) log_path = argv[++i];
    else if (!strcmp(argv[i], "--seconds")) seconds = atof(argv[++i]);
    else if (!strcmp(argv[i], "--ppm")) ppm = atof(argv[++i]);
    else if (!strcmp(argv[i], "--link")) link_path = argv[++i];
    else usage();
  }
  if (!elf || !log_path) usage();
  prctl(PR_SET_PDEATHSIG, SIGTERM);  // never outlive the test that started us
  prctl(PR_SET_TIMERSLACK, 1000UL);   // wake within ~1 µs of the pacing deadline, not the default 50 µs
  signal(SIGTERM, on_stop);
  signal(SIGINT, on_stop);

  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(elf, &fw) != 0) {
    fprintf(stderr, "servo_sim: cannot read firmware %s\n", elf);
    return 1;
  }
  avr = avr_make_mcu_by_name("atmega328p");
  if (!avr) {
    fprintf(stderr, "servo_sim: simavr has no atmega328p\n");
    return 1;
  }
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  avr->frequency = (uint32_t)F_CPU;
  avr->log = 0;

  log_file = fopen(log_path, "w");
  if (!log_file) {
    fprintf(stderr, "servo_sim: cannot write %s: %s\n", log_path, strerror(errno));
    return 1;
  }
  setvbuf(log_file, NULL, _IOFBF, 1 << 16);

  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~AVR_UART_FLAG_STDIO;
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, NULL);
  avr_irq_t *uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1), on_pin9, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_PWM0), on_ocr1a, NULL);

  int master = posix_openpt(O_RDWR | O_NOCTTY);
  if (master < 0 || grantpt(master) || unlockpt(master)) {
    fprintf(stderr, "servo_sim: cannot create a pty: %s\n", strerror(errno));
    return 1;
  }
  const char *slave_name = ptsname(master);
  // Hold the slave open in raw mode: no echo of our output back to us, and no EIO while no one has it open.
  int slave = open(slave_name, O_RDWR | O_NOCTTY);
  struct termios tio;
  if (slave < 0 || tcgetattr(slave, &tio)) {
    fprintf(stderr, "servo_sim: cannot open pty slave %s\n", slave_name);
    return 1;
  }
  cfmakeraw(&tio);
  tcsetattr(slave, TCSANOW, &tio);
  fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
  if (link_path) {
    unlink(link_path);
    if (symlink(slave_name, link_path)) {
      fprintf(stderr, "servo_sim: cannot link %s: %s\n", link_path, strerror(errno));
      return 1;
    }
  }
  printf("PTY %s\n", slave_name);
  fflush(stdout);

  const double cycles_per_s = F_CPU * (1.0 + ppm * 1e-6);
  const avr_cycle_count_t slice = (avr_cycle_count_t)(F_CPU * 50e-6);
  const avr_cycle_count_t end = (avr_cycle_count_t)(seconds * F_CPU);
  const int64_t t0_mono = mono_ns(), t0_real = real_ns();
  fprintf(log_file, "H %" PRId64 " %.3f\n", t0_real, cycles_per_s);
  int64_t max_lag = 0;
  avr_cycle_count_t next_lag_report = 0;
  int status = 0;

  while (!stop_requested && avr->cycle < end) {
    avr_cycle_count_t until = avr->cycle + slice;
    if (tx.head != tx.tail && tx.finish[tx.tail % TX_QUEUE] < until) until = tx.finish[tx.tail % TX_QUEUE];
    if (rx.head != rx.tail && rx.next_cycle > avr->cycle && rx.next_cycle < until) until = rx.next_cycle;
    while (avr->cycle < until) {
      int state = avr_run(avr);
      if (state == cpu_Done || state == cpu_Crashed) {
        fprintf(stderr, "servo_sim: firmware stopped (state %d) at cycle %" PRIu64 "\n", state,
                (uint64_t)avr->cycle);
        status = 1;
        goto done;
      }
    }
    int64_t due = t0_mono + (int64_t)((double)avr->cycle / cycles_per_s * 1e9);
    int64_t now = mono_ns();
    if (now < due) sleep_until_mono(due);
    else {
      if (now - due > max_lag) max_lag = now - due;
      if (now - due > 2000000 && avr->cycle >= next_lag_report) {
        fprintf(log_file, "G %" PRIu64 " %" PRId64 "\n", (uint64_t)avr->cycle, now - due);
        next_lag_report = avr->cycle + (avr_cycle_count_t)(F_CPU / 10);
      }
    }

    while (tx.head != tx.tail && tx.finish[tx.tail % TX_QUEUE] <= avr->cycle) {
      uint8_t b = tx.byte[tx.tail % TX_QUEUE];
      fprintf(log_file, "X %" PRIu64 " %u\n", (uint64_t)tx.finish[tx.tail % TX_QUEUE], b);
      if (write(master, &b, 1) != 1) tx.dropped++;  // nobody reading and the pty is full
      tx.tail++;
    }
    uint8_t buf[256];
    ssize_t n = read(master, buf, sizeof buf);
    for (ssize_t i = 0; i < n && rx.head - rx.tail < RX_QUEUE; i++) rx.byte[rx.head++ % RX_QUEUE] = buf[i];
    if (rx.head != rx.tail && avr->cycle >= rx.next_cycle) {
      uint8_t b = rx.byte[rx.tail++ % RX_QUEUE];
      fprintf(log_file, "I %" PRIu64 " %u\n", (uint64_t)avr->cycle, b);
      avr_raise_irq(uart_in, b);
      rx.next_cycle = avr->cycle + cycles_per_byte();
    }
  }
done:
  fprintf(log_file, "L %" PRId64 " %lu\n", max_lag, tx.dropped);
  fclose(log_file);
  if (link_path) unlink(link_path);
  close(slave);
  close(master);
  return status;
}
