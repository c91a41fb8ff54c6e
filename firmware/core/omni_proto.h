/* Wire format of docs/protocol.md (version 1): CRC-16/XMODEM, strict COBS, frames.
 * Pure functions and a byte-at-a-time frame reader; no HAL, no floating point, no heap. */
#ifndef OMNI_PROTO_H
#define OMNI_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define OMNI_PROTOCOL_VERSION 1u
#define OMNI_SCHEMA_HASH 0x9f57242cUL
#define OMNI_MAX_MOTORS 8u
#define OMNI_DUTY_FULL_SCALE 32767
#define OMNI_MAX_BODY 128u     /* longest COBS body a receiver keeps (protocol.md section 2) */
#define OMNI_MAX_PAYLOAD 62u   /* 8-motor telemetry, before CRC */
#define OMNI_MAX_WIRE (OMNI_MAX_PAYLOAD + 2u + 1u + 2u) /* + crc + COBS code + 2 delimiters */

enum omni_msg_type { OMNI_SETPOINT = 1, OMNI_TELEMETRY = 2, OMNI_COMMAND = 3, OMNI_ACK = 4, OMNI_NAK = 5 };
enum omni_cmd { OMNI_HELLO = 1, OMNI_ARM = 2, OMNI_DISARM = 3, OMNI_CLEAR_FAULT = 4,
                OMNI_SET_WATCHDOG = 5, OMNI_ESTOP = 6 };
enum omni_state { OMNI_DISARMED = 0, OMNI_ARMED = 1, OMNI_FAULT = 2, OMNI_ESTOP_STATE = 3 };
enum omni_nak { OMNI_BAD_STATE = 1, OMNI_BAD_ARGUMENT = 2, OMNI_UNKNOWN_COMMAND = 3, OMNI_LATCHED = 4 };
#define OMNI_FAULT_LINK 0x01u
#define OMNI_FAULT_ESTOP 0x02u
#define OMNI_FAULT_OVERCURRENT 0x04u
#define OMNI_FAULT_UNDERVOLTAGE 0x08u
#define OMNI_FAULT_RESET 0x10u
#define OMNI_FAULT_MASK 0x1Fu

uint16_t omni_crc16_xmodem(const uint8_t *p, size_t n);

/* COBS-encode n bytes into out (room for n + 1 + n / 254); returns the encoded length. */
size_t omni_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);

/* Strict COBS decode of body (no 0x00 allowed, no code past the end, not empty).
 * Writes at most out_cap bytes; returns the decoded length or -1 if malformed/too long. */
int omni_cobs_decode(const uint8_t *body, size_t n, uint8_t *out, size_t out_cap);

/* Frame payload (header included) into a wire frame 00 | COBS(payload | crc_le) | 00.
 * out needs n + 5 bytes (n <= 252); returns the wire length. */
uint8_t omni_frame(const uint8_t *payload, uint8_t n, uint8_t *out);

/* A decoded, validated host message (SETPOINT or COMMAND; others are only counted). */
typedef struct {
    uint8_t type;
    uint16_t seq;
    /* SETPOINT */
    uint8_t enable;
    uint8_t n;
    int16_t duty[OMNI_MAX_MOTORS];
    /* COMMAND */
    uint8_t code;
    uint32_t arg;
} omni_msg_t;

/* Result of omni_decode: OMNI_OK, or the first check of section 2 that failed. */
enum omni_decode_err { OMNI_OK = 0, OMNI_E_COBS, OMNI_E_SHORT, OMNI_E_CRC, OMNI_E_VERSION,
                       OMNI_E_TYPE, OMNI_E_LENGTH, OMNI_E_FIELD };

/* Decode one COBS body in the receive check order of protocol.md section 2. Messages of
 * types the controller never receives (TELEMETRY, ACK, NAK) pass with only their type set. */
int omni_decode(const uint8_t *body, uint8_t n, omni_msg_t *msg);

/* Byte-at-a-time splitter: collects a body until 0x00; bodies over OMNI_MAX_BODY are
 * dropped up to the next 0x00 and counted as one bad frame. */
typedef struct {
    uint8_t buf[OMNI_MAX_BODY];
    uint8_t len;
    uint8_t overflow;
} omni_reader_t;

void omni_reader_reset(omni_reader_t *r);

/* Feed one byte. Returns 1 when a non-empty body is complete (body/len valid until the next
 * call), -1 when an oversize body ended, 0 otherwise. */
int omni_reader_feed(omni_reader_t *r, uint8_t byte, const uint8_t **body, uint8_t *len);

/* Little-endian field helpers. */
static inline void omni_put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void omni_put32(uint8_t *p, uint32_t v) {
    omni_put16(p, (uint16_t)v);
    omni_put16(p + 2, (uint16_t)(v >> 16));
}
static inline uint16_t omni_get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static inline uint32_t omni_get32(const uint8_t *p) {
    return (uint32_t)omni_get16(p) | ((uint32_t)omni_get16(p + 2) << 16);
}

/* Serial-number arithmetic: a newer than b (0 < (a - b) mod 65536 < 32768). */
static inline uint8_t omni_seq_newer(uint16_t a, uint16_t b) {
    uint16_t d = (uint16_t)(a - b);
    return (uint8_t)(d != 0u && d < 0x8000u);
}

#endif
