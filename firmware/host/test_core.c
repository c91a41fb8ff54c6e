/* Host unit tests of the portable core: framing vectors (shared with the Python side through
 * a file written by tests/test_firmware_core.py), strict COBS, the seq window across the
 * wrap, the command cache, the watchdog and the telemetry schedule.
 * Usage: test_core VECTOR_FILE   (lines: "name payload_hex wire_hex"). Exit 0 = all pass. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/omni_ctrl.h"
#include "hal_host.h"

static int failures, checks;
#define CHECK(cond)                                                                  \
    do {                                                                             \
        checks++;                                                                    \
        if (!(cond)) {                                                               \
            failures++;                                                              \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                            \
    } while (0)

static size_t unhex(const char *s, uint8_t *out, size_t cap) {
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void test_vectors(const char *path) {
    FILE *f = fopen(path, "r");
    char name[64], ph[512], wh[512];
    int count = 0;
    CHECK(f != NULL);
    if (!f)
        return;
    while (fscanf(f, "%63s %511s %511s", name, ph, wh) == 3) {
        uint8_t payload[256], wire[256], out[256];
        size_t pn = unhex(ph, payload, sizeof payload), wn = unhex(wh, wire, sizeof wire);
        uint8_t on = omni_frame(payload, (uint8_t)pn, out);
        if (on != wn || memcmp(out, wire, wn) != 0) {
            fprintf(stderr, "vector %s: omni_frame differs from the Python encoder\n", name);
            failures++;
        }
        omni_msg_t m;
        int err = omni_decode(wire + 1, (uint8_t)(wn - 2), &m);
        CHECK(err == OMNI_OK);
        CHECK(m.type == payload[1]);
        if (err == OMNI_OK && m.type == OMNI_SETPOINT) {
            CHECK(m.seq == omni_get16(payload + 2) && m.n == payload[5]);
            for (uint8_t i = 0; i < m.n; i++)
                CHECK(m.duty[i] == (int16_t)omni_get16(payload + 6 + 2 * i));
        }
        if (err == OMNI_OK && m.type == OMNI_COMMAND)
            CHECK(m.seq == omni_get16(payload + 2) && m.code == payload[4] && m.arg == omni_get32(payload + 5));
        /* Every single-bit flip of the body is rejected (CRC-16 catches all 1-bit errors). */
        for (size_t i = 1; i + 1 < wn; i++)
            for (uint8_t bit = 0; bit < 8; bit++) {
                uint8_t bad[256];
                memcpy(bad, wire, wn);
                bad[i] ^= (uint8_t)(1u << bit);
                if (bad[i] == 0)
                    continue; /* a new delimiter: a shorter body, covered by truncation */
                CHECK(omni_decode(bad + 1, (uint8_t)(wn - 2), &m) != OMNI_OK);
            }
        /* Every truncation is rejected. */
        for (size_t cut = 1; cut + 2 < wn; cut++)
            CHECK(omni_decode(wire + 1, (uint8_t)cut, &m) != OMNI_OK);
        count++;
    }
    fclose(f);
    CHECK(count >= 5);
    printf("framing vectors: %d\n", count);
}

static void test_crc_and_cobs(void) {
    uint8_t out[300], dec[300];
    CHECK(omni_crc16_xmodem((const uint8_t *)"123456789", 9) == 0x31C3);
    const uint8_t zero_in[] = {0x01, 0x00, 0x02};
    CHECK(omni_cobs_decode(zero_in, 3, dec, sizeof dec) == -1);   /* 0x00 inside a body */
    const uint8_t overrun[] = {0x05, 0x01, 0x02};
    CHECK(omni_cobs_decode(overrun, 3, dec, sizeof dec) == -1);   /* code past the end */
    CHECK(omni_cobs_decode(overrun, 0, dec, sizeof dec) == -1);   /* empty */
    const uint8_t ok[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    CHECK(omni_cobs_decode(ok, 5, dec, sizeof dec) == 4 && dec[2] == 0 && dec[3] == 0x33);
    /* Round trip, including the 254-byte block boundary. */
    for (size_t n = 0; n <= 260; n += 1) {
        uint8_t in[300];
        for (size_t i = 0; i < n; i++)
            in[i] = (uint8_t)((i * 37u + n) % 7u == 0 ? 0 : (i * 13u + 1u));
        size_t en = omni_cobs_encode(in, n, out);
        CHECK(en <= n + 1 + n / 254);
        CHECK(memchr(out, 0, en) == NULL);
        int dn = omni_cobs_decode(out, en, dec, sizeof dec);
        CHECK(dn == (int)n && memcmp(dec, in, n) == 0);
    }
}

static void test_seq_newer(void) {
    CHECK(omni_seq_newer(0, 65535));
    CHECK(omni_seq_newer(32767, 0));
    CHECK(!omni_seq_newer(32768, 0));
    CHECK(!omni_seq_newer(5, 5));
    CHECK(!omni_seq_newer(65535, 0));
    CHECK(omni_seq_newer(100, 65000));
}

/* --- controller helpers ---------------------------------------------------------------- */
static omni_ctrl_t ctl;

static void feed(const uint8_t *p, uint8_t n) {
    uint8_t wire[OMNI_MAX_WIRE];
    uint8_t len = omni_frame(p, n, wire);
    for (uint8_t i = 0; i < len; i++)
        omni_ctrl_rx(&ctl, wire[i], host_now_us);
}

static void command(uint16_t seq, uint8_t code, uint32_t arg) {
    uint8_t p[9] = {1, OMNI_COMMAND};
    omni_put16(p + 2, seq);
    p[4] = code;
    omni_put32(p + 5, arg);
    feed(p, 9);
}

static void setpoint(uint16_t seq, uint8_t enable, int16_t d) {
    uint8_t p[14] = {1, OMNI_SETPOINT};
    omni_put16(p + 2, seq);
    p[4] = enable;
    p[5] = 4;
    for (uint8_t i = 0; i < 4; i++)
        omni_put16(p + 6 + 2 * i, (uint16_t)(int16_t)(d * (i + 1)));
    feed(p, 14);
}

/* The last reply on the wire: its payload type and byte 5 (state for ACK, reason for NAK). */
static int last_reply(uint8_t *type, uint8_t *b5) {
    omni_reader_t r;
    const uint8_t *body;
    uint8_t len, raw[OMNI_MAX_BODY];
    int found = 0;
    omni_reader_reset(&r);
    for (uint16_t i = 0; i < host_tx_len; i++) {
        if (omni_reader_feed(&r, host_tx[i], &body, &len) != 1)
            continue;
        int n = omni_cobs_decode(body, len, raw, sizeof raw);
        if (n >= 8 && (raw[1] == OMNI_ACK || raw[1] == OMNI_NAK)) {
            *type = raw[1];
            *b5 = raw[5];
            found = 1;
        }
    }
    return found;
}

static void boot(uint32_t t0) {
    host_tx_len = 0;
    host_now_us = t0;
    host_fault_bits = 0;
    omni_ctrl_init(&ctl, 4, OMNI_FAULT_RESET, t0);
}

static void test_boot_reset_and_hello(void) {
    uint8_t type = 0, b5 = 0;
    boot(0);
    CHECK(ctl.state == OMNI_DISARMED && ctl.faults == OMNI_FAULT_RESET && ctl.watchdog_ms == 200);
    command(1, OMNI_ARM, 0);
    CHECK(last_reply(&type, &b5) && type == OMNI_NAK && b5 == OMNI_LATCHED);
    command(2, OMNI_HELLO, 0);
    CHECK(ctl.faults == 0);
    command(3, OMNI_ARM, 0);
    CHECK(last_reply(&type, &b5) && type == OMNI_ACK && b5 == OMNI_ARMED);
}

static void test_command_cache(void) {
    uint8_t type = 0, b5 = 0;
    boot(1000);
    command(1, OMNI_HELLO, 0);
    command(7, OMNI_ARM, 0);
    uint16_t first_end = host_tx_len;
    uint8_t first[OMNI_REPLY_MAX];
    memcpy(first, ctl.reply, ctl.reply_len);
    command(7, OMNI_ARM, 0); /* executed again it would be NAK BAD_STATE */
    CHECK(host_tx_len == first_end + ctl.reply_len);
    CHECK(memcmp(host_tx + first_end, first, ctl.reply_len) == 0);
    CHECK(ctl.c.commands_executed == 2 && ctl.c.commands_duplicate == 1);
    command(7, OMNI_DISARM, 0); /* same seq, other code: a new command */
    CHECK(ctl.state == OMNI_DISARMED && ctl.c.commands_executed == 3);
    command(8, OMNI_SET_WATCHDOG, 19);
    CHECK(last_reply(&type, &b5) && type == OMNI_NAK && b5 == OMNI_BAD_ARGUMENT);
    command(8, OMNI_SET_WATCHDOG, 20); /* other arg: new */
    CHECK(ctl.watchdog_ms == 20);
}

static void test_seq_window_across_wrap(void) {
    boot(0);
    command(1, OMNI_HELLO, 0);
    command(2, OMNI_ARM, 0);
    setpoint(65535, 1, 100);
    CHECK(host_duty[0] == 100 && host_duty[3] == 400);
    setpoint(0, 1, 7); /* wraps: newer */
    CHECK(host_duty[0] == 7 && ctl.last_seq == 0);
    const uint16_t stale[] = {0, 65535, 65000, 32769};
    for (int i = 0; i < 4; i++) {
        setpoint(stale[i], 1, 999);
        CHECK(host_duty[0] == 7);
    }
    CHECK(ctl.c.setpoints_stale == 4);
    setpoint(32767, 1, 11); /* the longest step forward allowed */
    CHECK(host_duty[0] == 11);
    command(3, OMNI_HELLO, 0); /* restarts the window */
    setpoint(1, 1, 5);
    CHECK(host_duty[0] == 5);
    setpoint(2, 0, 5); /* enable = 0 */
    CHECK(host_duty[0] == 0);
}

static void test_watchdog_across_clock_wrap(void) {
    boot(0xFFFFFFFFUL - 150000UL); /* the micros() clock wraps during the test */
    command(1, OMNI_HELLO, 0);
    command(2, OMNI_ARM, 0);
    setpoint(10, 1, 1000);
    uint32_t t_sp = host_now_us;
    for (uint32_t dt = 0; dt < 199000UL; dt += 1000UL) {
        host_now_us = t_sp + dt;
        omni_ctrl_poll(&ctl, host_now_us);
        CHECK(ctl.state == OMNI_ARMED);
    }
    host_now_us = t_sp + 200000UL;
    omni_ctrl_poll(&ctl, host_now_us);
    CHECK(ctl.state == OMNI_FAULT && (ctl.faults & OMNI_FAULT_LINK) && host_duty[0] == 0);
    setpoint(11, 1, 1000); /* latched */
    CHECK(host_duty[0] == 0 && ctl.state == OMNI_FAULT);
}

static void test_telemetry_schedule(void) {
    boot(5);
    for (uint32_t t = 5; t <= 5 + 100000UL; t += 1000UL) {
        host_now_us = t;
        omni_ctrl_poll(&ctl, t);
    }
    CHECK(ctl.c.telemetry_sent == 10);
    host_now_us += 55000UL; /* a 55 ms stall: one frame, no burst, schedule kept */
    omni_ctrl_poll(&ctl, host_now_us);
    CHECK(ctl.c.telemetry_sent == 11);
    CHECK(ctl.tel_next_us == 5 + 160000UL);
    host_tx_cap = host_tx_len; /* a full TX queue: skipped, never blocking */
    host_now_us = 5 + 170000UL;
    omni_ctrl_poll(&ctl, host_now_us);
    CHECK(ctl.c.telemetry_skipped == 1);
    host_tx_cap = HOST_TX_CAP;
}

static void test_fault_inputs(void) {
    boot(0);
    command(1, OMNI_CLEAR_FAULT, 0);
    command(2, OMNI_ARM, 0);
    setpoint(1, 1, 500);
    host_fault_bits = OMNI_FAULT_OVERCURRENT;
    omni_ctrl_poll(&ctl, 1000);
    CHECK(ctl.state == OMNI_FAULT && ctl.faults == OMNI_FAULT_OVERCURRENT && host_duty[1] == 0);
    host_fault_bits = 0;
    command(3, OMNI_CLEAR_FAULT, 0);
    command(4, OMNI_ARM, 0);
    CHECK(ctl.state == OMNI_ARMED);
    command(5, OMNI_ESTOP, 0);
    command(6, OMNI_DISARM, 0);
    CHECK(ctl.state == OMNI_ESTOP_STATE && ctl.faults == OMNI_FAULT_ESTOP);
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s VECTOR_FILE\n", argv[0]);
        return 2;
    }
    test_vectors(argv[1]);
    test_crc_and_cobs();
    test_seq_newer();
    test_boot_reset_and_hello();
    test_command_cache();
    test_seq_window_across_wrap();
    test_watchdog_across_clock_wrap();
    test_telemetry_schedule();
    test_fault_inputs();
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
