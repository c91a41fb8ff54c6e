/* Controller behaviour, docs/protocol.md section 4. Mirrors drivers/sim/firmware.py. */
#include "omni_ctrl.h"

#include "omni_hal.h"

static void zero_duty(omni_ctrl_t *c) {
    for (uint8_t i = 0; i < c->n; i++)
        c->duty[i] = 0;
    hal_apply_duty(c->duty, c->n);
}

static void enter(omni_ctrl_t *c, uint8_t state) {
    c->state = state;
    zero_duty(c); /* every transition zeroes the outputs; only a setpoint drives them */
}

void omni_ctrl_init(omni_ctrl_t *c, uint8_t motor_count, uint16_t boot_faults, uint32_t now_us) {
    uint8_t *p = (uint8_t *)c;
    for (size_t i = 0; i < sizeof *c; i++)
        p[i] = 0;
    c->n = motor_count;
    c->faults = boot_faults & OMNI_FAULT_MASK;
    c->watchdog_ms = OMNI_WATCHDOG_DEFAULT_MS;
    c->boot_us = c->wd_ref_us = now_us;
    c->tel_next_us = now_us + OMNI_TELEMETRY_PERIOD_US;
    enter(c, OMNI_DISARMED);
}

static void send_telemetry(omni_ctrl_t *c, uint32_t now_us) {
    uint8_t p[OMNI_MAX_PAYLOAD], wire[OMNI_MAX_WIRE];
    uint8_t n = c->n, k = 9;
    p[0] = OMNI_PROTOCOL_VERSION;
    p[1] = OMNI_TELEMETRY;
    omni_put16(p + 2, c->have_seq ? c->last_seq : 0u);
    omni_put32(p + 4, now_us - c->boot_us);
    p[8] = n;
    for (uint8_t i = 0; i < n; i++, k += 4)
        omni_put32(p + k, (uint32_t)hal_encoder(i));
    for (uint8_t i = 0; i < n; i++, k += 2)
        omni_put16(p + k, (uint16_t)c->duty[i]);
    omni_put16(p + k, c->faults);
    p[k + 2] = c->state;
    uint8_t len = omni_frame(p, (uint8_t)(k + 3), wire);
    /* Never block: with no room the wire is behind, and the next, newer frame replaces it. */
    if (hal_uart_write(wire, len))
        c->c.telemetry_sent++;
    else
        c->c.telemetry_skipped++;
}

static void trip(omni_ctrl_t *c, uint16_t fault) {
    c->faults |= fault;
    if (c->state != OMNI_ESTOP_STATE)
        c->state = OMNI_FAULT;
    zero_duty(c);
}

void omni_ctrl_poll(omni_ctrl_t *c, uint32_t now_us) {
    uint16_t hw = hal_fault_inputs() & (OMNI_FAULT_OVERCURRENT | OMNI_FAULT_UNDERVOLTAGE);
    if (hw && ((c->faults & hw) != hw || c->state == OMNI_ARMED || c->state == OMNI_DISARMED))
        trip(c, hw);
    if (c->state == OMNI_ARMED && now_us - c->wd_ref_us >= (uint32_t)c->watchdog_ms * 1000UL) {
        c->c.watchdog_trips++;
        trip(c, OMNI_FAULT_LINK);
    }
    if ((int32_t)(now_us - c->tel_next_us) >= 0) {
        send_telemetry(c, now_us);
        /* Keep the boot-aligned schedule; after a stall skip the missed slots, not burst. */
        do
            c->tel_next_us += OMNI_TELEMETRY_PERIOD_US;
        while ((int32_t)(now_us - c->tel_next_us) >= 0);
    }
}

static void handle_setpoint(omni_ctrl_t *c, const omni_msg_t *m, uint32_t now_us) {
    if (m->n != c->n) {
        c->c.setpoints_wrong_n++;
        return;
    }
    if (c->have_seq && !omni_seq_newer(m->seq, c->last_seq)) {
        c->c.setpoints_stale++; /* stale or duplicate: no duty change, no watchdog feed */
        return;
    }
    c->have_seq = 1;
    c->last_seq = m->seq;
    c->wd_ref_us = now_us;
    uint8_t drive = c->state == OMNI_ARMED && m->enable;
    for (uint8_t i = 0; i < c->n; i++)
        c->duty[i] = drive ? m->duty[i] : 0;
    hal_apply_duty(c->duty, c->n);
}

/* Execute a (new) command; fills the reply payload p and returns its length. */
static uint8_t execute(omni_ctrl_t *c, const omni_msg_t *m, uint32_t now_us, uint8_t *p) {
    uint8_t nak = 0;
    switch (m->code) {
    case OMNI_HELLO:
        c->faults &= (uint16_t)~OMNI_FAULT_RESET;
        c->have_seq = 0; /* a new host session may start anywhere */
        break;
    case OMNI_ARM:
        if (c->faults)
            nak = OMNI_LATCHED;
        else if (c->state != OMNI_DISARMED)
            nak = OMNI_BAD_STATE;
        else {
            enter(c, OMNI_ARMED);
            c->wd_ref_us = now_us; /* the watchdog runs from ARM */
        }
        break;
    case OMNI_DISARM:
        if (c->state == OMNI_ARMED)
            enter(c, OMNI_DISARMED); /* in FAULT/ESTOP an ACKed no-op */
        break;
    case OMNI_CLEAR_FAULT:
        c->faults = 0;
        enter(c, OMNI_DISARMED);
        break;
    case OMNI_SET_WATCHDOG:
        if (m->arg < OMNI_WATCHDOG_MIN_MS || m->arg > OMNI_WATCHDOG_MAX_MS)
            nak = OMNI_BAD_ARGUMENT;
        else
            c->watchdog_ms = (uint16_t)m->arg;
        break;
    case OMNI_ESTOP:
        c->faults |= OMNI_FAULT_ESTOP;
        enter(c, OMNI_ESTOP_STATE);
        break;
    default:
        nak = OMNI_UNKNOWN_COMMAND; /* unreachable: omni_decode drops undefined codes */
        break;
    }
    p[0] = OMNI_PROTOCOL_VERSION;
    omni_put16(p + 2, m->seq);
    p[4] = m->code;
    if (nak) {
        p[1] = OMNI_NAK;
        p[5] = nak;
        return 6;
    }
    p[1] = OMNI_ACK;
    p[5] = c->state;
    omni_put16(p + 6, c->faults);
    uint8_t hello = m->code == OMNI_HELLO;
    p[8] = hello ? OMNI_PROTOCOL_VERSION : 0u;
    p[9] = hello ? c->n : 0u;
    omni_put32(p + 10, hello ? OMNI_SCHEMA_HASH : 0UL);
    return 14;
}

static void handle_command(omni_ctrl_t *c, const omni_msg_t *m, uint32_t now_us) {
    if (c->have_cmd && m->seq == c->cmd_seq && m->code == c->cmd_code && m->arg == c->cmd_arg) {
        c->c.commands_duplicate++; /* a retry: the same answer, not executed again */
    } else {
        uint8_t p[14];
        uint8_t len = execute(c, m, now_us, p);
        c->reply_len = omni_frame(p, len, c->reply);
        c->have_cmd = 1;
        c->cmd_seq = m->seq;
        c->cmd_code = m->code;
        c->cmd_arg = m->arg;
        c->c.commands_executed++;
    }
    /* The TX queue holds several replies; if it is full the host's retry gets the reply. */
    (void)hal_uart_write(c->reply, c->reply_len);
}

uint8_t omni_ctrl_rx(omni_ctrl_t *c, uint8_t byte, uint32_t now_us) {
    const uint8_t *body;
    uint8_t len;
    omni_msg_t m;
    int r = omni_reader_feed(&c->reader, byte, &body, &len);
    if (r < 0)
        c->c.frames_bad++;
    if (r == 0)
        return 0;
    if (r < 0)
        return 1;
    if (omni_decode(body, len, &m) != OMNI_OK) {
        c->c.frames_bad++; /* dropped silently: its seq cannot be trusted */
        return 1;
    }
    c->c.frames_ok++;
    if (m.type == OMNI_SETPOINT)
        handle_setpoint(c, &m, now_us);
    else if (m.type == OMNI_COMMAND)
        handle_command(c, &m, now_us);
    else
        c->c.messages_unexpected++;
    return 1;
}
