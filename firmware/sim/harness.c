/* omniball_sim: the reference firmware's ELF on a simulated ATmega2560 (simavr), in real time,
 * with UART0 bridged to a pseudo-terminal of its own.
 *
 *   omniball_sim FIRMWARE.elf
 *
 * stdout, line 1: the pty slave path (unique per instance; made with openpty, never simavr's
 * fixed /tmp/simavr-uart0). Then, every millisecond of MCU time, the pin-level duty:
 *   D <mcu_us> <duty1> .. <duty4>      (int16 counts: PWM compare / TOP, sign from DIR)
 * stdin, one command per line:
 *   E <c1> .. <c4>   encoder targets: quadrature edges are played on the A/B pins until the
 *                    firmware has seen each count (2x decoding: one count per A edge)
 *   F <bits>         fault inputs: 0x04 pulls D40 (over-current) low, 0x08 D41 (under-voltage)
 *   R                external reset of the MCU
 *   Q                print "S key=value ..." statistics
 * stdin EOF, SIGTERM or SIGINT: print the statistics line and exit 0 (never uart_pty_stop(),
 * which can hang; the caller signals and reaps this process).
 *
 * The pin and register addresses below are the ATmega2560 data-space addresses of the
 * registers firmware/avr/pins.h uses; keep the two in step.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_extint.h>
#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>
#include <sim_io.h>
#include <sim_cycle_timers.h>

#define MOTORS 4
#define F_CPU 16000000UL
#define PACE_CYCLES 1600u        /* compare MCU time with the wall clock every 100 us */
#define REPORT_CYCLES 16000u     /* duty report every 1 ms */
#define ENC_STEP_CYCLES 80u      /* a quadrature step every 5 us, motors round robin ... */
#define ENC_MOTOR_CYCLES 320u    /* ... and each motor's steps at least 20 us apart (a real
                                  * encoder at 12 500 counts/s; the ISR reads B in time) */
#define MAX_LAG_NS 100000000LL   /* behind by up to 100 ms: catch up; more: drop the debt */

/* ATmega2560 data-space addresses (avr/io.h: _SFR_MEM8/16 as is, _SFR_IO8 + 0x20). */
#define R_TCCR1A 0x80
#define R_TCCR4A 0xA0
#define R_PORTA 0x22
static const uint16_t R_OCR[MOTORS] = {0x88, 0x8A, 0xA8, 0xAA}; /* OCR1A OCR1B OCR4A OCR4B */
static const uint16_t R_ICR[MOTORS] = {0x86, 0x86, 0xA6, 0xA6}; /* ICR1 ICR1 ICR4 ICR4 */
static const uint16_t R_TCCRA[MOTORS] = {R_TCCR1A, R_TCCR1A, R_TCCR4A, R_TCCR4A};
static const uint8_t COM_BIT[MOTORS] = {1u << 7, 1u << 5, 1u << 7, 1u << 5}; /* COMnA1, COMnB1 */
/* Encoder A pins (port, bit): D2 PE4, D3 PE5, D18 PD3, D19 PD2; B pins D26..D29 = PA4..PA7. */
static const char ENC_A_PORT[MOTORS] = {'E', 'E', 'D', 'D'};
static const uint8_t ENC_A_BIT[MOTORS] = {4, 5, 3, 2};
static const uint8_t ENC_B_BIT[MOTORS] = {4, 5, 6, 7};

static const uint8_t GRAY_A[4] = {0, 1, 1, 0}, GRAY_B[4] = {0, 0, 1, 1}; /* quadrature phases */
static avr_t *avr;
static int pty_master = -1, pty_slave = -1;
static volatile sig_atomic_t stop_flag;
static uint8_t in_buf[4096];
static size_t in_len, in_pos;
static int uart_xon = 1;
static avr_irq_t *uart_in;
static avr_irq_t *enc_a[MOTORS], *enc_b[MOTORS], *fault_oc, *fault_uv;
static int64_t enc_target[MOTORS], enc_pos[MOTORS];
static uint8_t enc_phase[MOTORS], enc_next;
static uint64_t enc_ready[MOTORS]; /* MCU cycle from which motor i may step again */
static int enc_running;
static uint64_t cycle_base;         /* MCU cycles before the last reset */
static avr_cycle_count_t last_cycle;
static uint16_t fault_bits;
/* statistics */
static uint64_t probe_rise, lat_max, lat_sum, lat_count, rx_bytes, tx_bytes, tx_dropped;
static uint64_t pace_late_ns_max, resets;
static int probe_high;

static uint64_t mcu_cycles(void) {
    if (avr->cycle < last_cycle)
        cycle_base += last_cycle; /* avr_reset() restarted the cycle counter */
    last_cycle = avr->cycle;
    return cycle_base + avr->cycle;
}

static int64_t wall_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void on_signal(int sig) {
    (void)sig;
    stop_flag = 1;
}

/* --- UART0 <-> pty --------------------------------------------------------------------- */
static void uart_flush_input(void) {
    while (uart_xon && in_pos < in_len) {
        avr_raise_irq(uart_in, in_buf[in_pos++]);
        rx_bytes++;
    }
    if (in_pos == in_len)
        in_pos = in_len = 0;
}

static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    if (write(pty_master, &b, 1) == 1)
        tx_bytes++;
    else
        tx_dropped++; /* nobody reads the pty and its buffer is full: the byte is lost */
}

static void on_xon(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
    uart_flush_input();
}

static void on_xoff(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

/* --- latency probe on D13 (PB7): high from a delimiter arriving to the frame applied ---- */
static void on_probe(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    uint64_t now = mcu_cycles();
    if (value && !probe_high) {
        probe_rise = now;
        probe_high = 1;
    } else if (!value && probe_high) {
        uint64_t d = now - probe_rise;
        probe_high = 0;
        lat_max = d > lat_max ? d : lat_max;
        lat_sum += d;
        lat_count++;
    }
}

/* --- duty report -------------------------------------------------------------------------- */
static int duty_counts(int i) {
    uint8_t on = avr->data[R_TCCRA[i]] & COM_BIT[i];
    uint32_t top = (uint32_t)avr->data[R_ICR[i]] | ((uint32_t)avr->data[R_ICR[i] + 1] << 8);
    uint32_t ocr = (uint32_t)avr->data[R_OCR[i]] | ((uint32_t)avr->data[R_OCR[i] + 1] << 8);
    if (!on || top == 0)
        return 0;
    uint32_t steps = ocr >= top ? top + 1 : ocr + 1; /* fast PWM: high for OCR + 1 of TOP + 1 */
    int c = (int)((steps * 32767u + (top + 1) / 2) / (top + 1));
    return (avr->data[R_PORTA] >> i) & 1u ? -c : c;
}

static avr_cycle_count_t report(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)param;
    /* The firmware writes all compare/DIR registers with interrupts off; the hardware's
     * double-buffered OCRs switch together at TOP. Sample outside such a block, as the pins
     * would show it, not half-way through the writes. */
    if (!avr->sreg[S_I] && avr->state == cpu_Running)
        return when + 8;
    printf("D %llu %d %d %d %d\n", (unsigned long long)(mcu_cycles() / (F_CPU / 1000000UL)),
           duty_counts(0), duty_counts(1), duty_counts(2), duty_counts(3));
    fflush(stdout);
    return when + REPORT_CYCLES;
}

/* --- quadrature encoders ---------------------------------------------------------------- */
static avr_cycle_count_t enc_step(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)param;
    for (int tries = 0; tries < MOTORS; tries++) {
        int i = enc_next;
        enc_next = (uint8_t)((enc_next + 1) % MOTORS);
        if (enc_pos[i] == enc_target[i] || mcu_cycles() < enc_ready[i])
            continue;
        enc_ready[i] = mcu_cycles() + ENC_MOTOR_CYCLES;
        int dir = enc_target[i] > enc_pos[i] ? 1 : -1;
        uint8_t p = enc_phase[i], q = (uint8_t)((p + (dir > 0 ? 1 : 3)) & 3u);
        enc_phase[i] = q;
        if (GRAY_A[p] != GRAY_A[q]) {
            avr_raise_irq(enc_a[i], GRAY_A[q]);
            enc_pos[i] += dir; /* an A edge: the firmware counts it */
        } else {
            avr_raise_irq(enc_b[i], GRAY_B[q]);
        }
        return when + ENC_STEP_CYCLES;
    }
    for (int i = 0; i < MOTORS; i++)
        if (enc_pos[i] != enc_target[i])
            return when + ENC_STEP_CYCLES; /* pending, only waiting for its spacing */
    enc_running = 0;
    return 0;
}

static void enc_kick(void) {
    if (!enc_running) {
        enc_running = 1;
        avr_cycle_timer_register(avr, ENC_STEP_CYCLES, enc_step, NULL);
    }
}

static void drive_faults(void) {
    avr_raise_irq(fault_oc, (fault_bits & 0x04u) ? 0 : 1);
    avr_raise_irq(fault_uv, (fault_bits & 0x08u) ? 0 : 1);
}

/* avr_reset() clears the PIN registers but an IRQ only propagates a change: toggle every
 * input we drive back to its level (the firmware has not enabled its interrupts yet). */
static void redrive_inputs(void) {
    for (uint8_t n = 0; n < 8; n++) /* avr_reset() restored simavr's level re-firing */
        avr_extint_set_strict_lvl_trig(avr, n, 0);
    avr_raise_irq(fault_oc, (fault_bits & 0x04u) ? 1 : 0);
    avr_raise_irq(fault_uv, (fault_bits & 0x08u) ? 1 : 0);
    drive_faults();
    for (int i = 0; i < MOTORS; i++) {
        uint8_t p = enc_phase[i];
        avr_raise_irq(enc_a[i], !GRAY_A[p]);
        avr_raise_irq(enc_a[i], GRAY_A[p]);
        avr_raise_irq(enc_b[i], !GRAY_B[p]);
        avr_raise_irq(enc_b[i], GRAY_B[p]);
    }
}

static void print_stats(void) {
    printf("S pc=0x%x state=%d cycles=%llu lat_max_cycles=%llu lat_mean_cycles=%llu frames_probed=%llu rx_bytes=%llu "
           "tx_bytes=%llu tx_dropped=%llu pace_late_us_max=%llu resets=%llu\n",
           (unsigned)avr->pc, avr->state, (unsigned long long)mcu_cycles(), (unsigned long long)lat_max,
           (unsigned long long)(lat_count ? lat_sum / lat_count : 0), (unsigned long long)lat_count,
           (unsigned long long)rx_bytes, (unsigned long long)tx_bytes, (unsigned long long)tx_dropped,
           (unsigned long long)(pace_late_ns_max / 1000), (unsigned long long)resets);
    fflush(stdout);
}

/* --- host commands on stdin --------------------------------------------------------------- */
static char cmd_buf[512];
static size_t cmd_len;

static void run_command(char *line) {
    long long c[MOTORS];
    unsigned bits;
    if (sscanf(line, "E %lld %lld %lld %lld", &c[0], &c[1], &c[2], &c[3]) == MOTORS) {
        for (int i = 0; i < MOTORS; i++)
            enc_target[i] = c[i];
        enc_kick();
    } else if (sscanf(line, "F %u", &bits) == 1) {
        fault_bits = (uint16_t)bits;
        drive_faults();
    } else if (line[0] == 'R') {
        mcu_cycles();
        avr_reset(avr);
        resets++;
        redrive_inputs();
        enc_running = 0; /* avr_reset() cleared the cycle timers: re-arm ours */
        avr_cycle_timer_register(avr, REPORT_CYCLES, report, NULL);
        enc_kick();
    } else if (line[0] == 'Q') {
        print_stats();
    }
}

static int read_stdin(void) {
    ssize_t n = read(STDIN_FILENO, cmd_buf + cmd_len, sizeof cmd_buf - 1 - cmd_len);
    if (n == 0)
        return 0; /* EOF: the parent is gone */
    if (n < 0)
        return errno == EAGAIN || errno == EINTR;
    cmd_len += (size_t)n;
    char *start = cmd_buf, *nl;
    while ((nl = memchr(start, '\n', (size_t)(cmd_buf + cmd_len - start))) != NULL) {
        *nl = 0;
        run_command(start);
        start = nl + 1;
    }
    cmd_len = (size_t)(cmd_buf + cmd_len - start);
    memmove(cmd_buf, start, cmd_len);
    if (cmd_len == sizeof cmd_buf - 1)
        cmd_len = 0; /* an overlong line: drop it */
    return 1;
}

/* Wait (servicing the pty and stdin) until the wall clock catches up with the MCU. */
static int pace(int64_t start_ns) {
    int64_t mcu_ns = (int64_t)(mcu_cycles() * 1000ULL / (F_CPU / 1000000ULL));
    for (;;) {
        int64_t ahead = mcu_ns - (wall_ns() - start_ns);
        if (ahead < -MAX_LAG_NS)
            return 2; /* starved: the caller moves the time base */
        if (ahead < 0 && (uint64_t)-ahead > pace_late_ns_max)
            pace_late_ns_max = (uint64_t)-ahead;
        struct pollfd fds[2] = {{pty_master, POLLIN, 0}, {STDIN_FILENO, POLLIN, 0}};
        struct timespec ts = {0, ahead > 0 ? ahead : 0};
        int r = ppoll(fds, 2, &ts, NULL);
        if (stop_flag)
            return 0;
        if (r > 0 && (fds[0].revents & POLLIN) && in_len < sizeof in_buf) {
            ssize_t n = read(pty_master, in_buf + in_len, sizeof in_buf - in_len);
            if (n > 0) {
                in_len += (size_t)n;
                uart_flush_input();
            }
        }
        if (r > 0 && (fds[1].revents & (POLLIN | POLLHUP)) && !read_stdin())
            return 0;
        if (ahead <= 0 || r == 0)
            return 1;
    }
}

static int open_pty(void) {
    char name[128];
    struct termios tio;
    if (openpty(&pty_master, &pty_slave, name, NULL, NULL) < 0)
        return -1;
    /* Raw both ends at once; the slave stays open here so the master never reads EIO while
     * the host has the port closed. */
    tcgetattr(pty_slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_slave, TCSANOW, &tio);
    tcgetattr(pty_master, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_master, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    printf("%s\n", name);
    fflush(stdout);
    return 0;
}

/* simavr logs to stdout, which carries this harness's protocol: warnings go to stderr. */
static void log_stderr(avr_t *a, const int level, const char *format, va_list ap) {
    (void)a;
    if (level <= LOG_WARNING)
        vfprintf(stderr, format, ap);
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    (void)how_long; /* pacing is done in pace(), with the pty and stdin serviced */
}

static void connect_pins(void) {
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, NULL);
    for (int i = 0; i < MOTORS; i++) {
        enc_a[i] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(ENC_A_PORT[i]), ENC_A_BIT[i]);
        enc_b[i] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), ENC_B_BIT[i]);
    }
    /* The pins start low. simavr re-fires a low-level INT from a cycle timer that a later
     * switch to any-edge mode does not cancel: with strict level triggering off the encoder
     * interrupts fire on edges only, as the firmware configures them. */
    for (uint8_t n = 0; n < 8; n++)
        avr_extint_set_strict_lvl_trig(avr, n, 0);
    fault_oc = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 1);
    fault_uv = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 0);
    drive_faults();
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7), on_probe, NULL);
}

int main(int argc, char **argv) {
    elf_firmware_t fw;
    if (argc != 2) {
        fprintf(stderr, "usage: %s FIRMWARE.elf\n", argv[0]);
        return 2;
    }
    avr_global_logger_set(log_stderr);
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "omniball_sim: cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        fprintf(stderr, "omniball_sim: simavr has no atmega2560\n");
        return 2;
    }
    avr_init(avr);
    avr->frequency = F_CPU;
    avr->log = 0;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->sleep = no_sleep;
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);
    if (open_pty() != 0) {
        fprintf(stderr, "omniball_sim: openpty: %s\n", strerror(errno));
        return 1;
    }
    connect_pins();
    avr_cycle_timer_register(avr, REPORT_CYCLES, report, NULL);
    int64_t start_ns = wall_ns();
    uint64_t next_pace = PACE_CYCLES;
    int state = cpu_Running;
    while (!stop_flag && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(avr);
        if (mcu_cycles() >= next_pace) {
            int r = pace(start_ns);
            if (r == 0)
                break;
            if (r == 2) /* the host was starved: carry on from now rather than race */
                start_ns = wall_ns() - (int64_t)(mcu_cycles() * 1000ULL / (F_CPU / 1000000ULL));
            next_pace = mcu_cycles() + PACE_CYCLES;
        }
    }
    print_stats();
    if (state == cpu_Crashed)
        fprintf(stderr, "omniball_sim: the MCU crashed at cycle %llu\n", (unsigned long long)mcu_cycles());
    close(pty_master);
    close(pty_slave);
    return state == cpu_Crashed ? 1 : 0;
}
