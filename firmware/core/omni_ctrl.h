/* The controller of docs/protocol.md section 4: states, commands with the retry cache,
 * the setpoint seq window, the watchdog and the telemetry schedule. Talks to the chip only
 * through omni_hal.h. Integer arithmetic only; no heap. */
#ifndef OMNI_CTRL_H
#define OMNI_CTRL_H

#include "omni_proto.h"

#define OMNI_WATCHDOG_DEFAULT_MS 200u
#define OMNI_WATCHDOG_MIN_MS 20u
#define OMNI_WATCHDOG_MAX_MS 5000u
#define OMNI_TELEMETRY_PERIOD_US 10000UL
#define OMNI_REPLY_MAX 19u /* an ACK on the wire; a NAK is 11 */

typedef struct {
    uint16_t frames_ok, frames_bad, setpoints_stale, setpoints_wrong_n;
    uint16_t commands_executed, commands_duplicate, messages_unexpected;
    uint16_t telemetry_sent, telemetry_skipped, watchdog_trips;
} omni_counters_t;

typedef struct {
    uint8_t n;            /* motor count */
    uint8_t state;        /* enum omni_state */
    uint16_t faults;      /* OMNI_FAULT_* bits */
    int16_t duty[OMNI_MAX_MOTORS];
    uint8_t have_seq;     /* 0 after boot and HELLO: the next setpoint is accepted whatever its seq */
    uint16_t last_seq;
    uint32_t wd_ref_us;   /* ARM or the last accepted setpoint */
    uint16_t watchdog_ms;
    uint32_t boot_us;
    uint32_t tel_next_us; /* boot + k * period */
    uint8_t have_cmd;     /* the retry cache: last executed (seq, code, arg) and its reply */
    uint16_t cmd_seq;
    uint8_t cmd_code;
    uint32_t cmd_arg;
    uint8_t reply[OMNI_REPLY_MAX];
    uint8_t reply_len;
    omni_reader_t reader;
    omni_counters_t c;
} omni_ctrl_t;

/* Power-on: DISARMED, duty 0, watchdog 200 ms; boot_faults is OMNI_FAULT_RESET unless the
 * chip knows this was a clean power-on. */
void omni_ctrl_init(omni_ctrl_t *c, uint8_t motor_count, uint16_t boot_faults, uint32_t now_us);

/* One byte from the host, received at now_us. Returns 1 if it ended a frame (the frame has
 * been checked and, if valid, applied or answered), else 0. */
uint8_t omni_ctrl_rx(omni_ctrl_t *c, uint8_t byte, uint32_t now_us);

/* Timed work at now_us: fault inputs, the watchdog deadline, telemetry when due. Call it
 * after every wake-up (at least every millisecond). */
void omni_ctrl_poll(omni_ctrl_t *c, uint32_t now_us);

#endif
