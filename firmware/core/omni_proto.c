/* CRC, strict COBS and frame decoding of docs/protocol.md sections 2 and 3. */
#include "omni_proto.h"

/* Nibble table: crc16_xmodem of each 4-bit value shifted to the top (32 bytes, 2 lookups per
 * byte, several times faster than the bitwise loop of protocol.md on an AVR). */
static const uint16_t CRC_NIBBLE[16] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50a5, 0x60c6, 0x70e7,
    0x8108, 0x9129, 0xa14a, 0xb16b, 0xc18c, 0xd1ad, 0xe1ce, 0xf1ef,
};

uint16_t omni_crc16_xmodem(const uint8_t *p, size_t n) {
    uint16_t crc = 0;
    while (n--) {
        uint8_t b = *p++;
        crc = (uint16_t)((uint16_t)(crc << 4) ^ CRC_NIBBLE[(uint8_t)((crc >> 12) ^ (b >> 4))]);
        crc = (uint16_t)((uint16_t)(crc << 4) ^ CRC_NIBBLE[(uint8_t)((crc >> 12) ^ (b & 0x0Fu))]);
    }
    return crc;
}

size_t omni_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int omni_cobs_decode(const uint8_t *body, size_t n, uint8_t *out, size_t out_cap) {
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    for (size_t k = 0; k < n; k++)
        if (body[k] == 0)
            return -1;
    while (i < n) {
        uint8_t code = body[i];
        size_t end = i + code;
        if (end > n)
            return -1; /* the code runs past the end of the body */
        for (size_t k = i + 1; k < end; k++) {
            if (o >= out_cap)
                return -1;
            out[o++] = body[k];
        }
        i = end;
        if (code != 0xFF && i < n) { /* no implicit zero after a 0xFF block or the last one */
            if (o >= out_cap)
                return -1;
            out[o++] = 0;
        }
    }
    return (int)o;
}

uint8_t omni_frame(const uint8_t *payload, uint8_t n, uint8_t *out) {
    uint8_t raw[OMNI_MAX_PAYLOAD + 2];
    uint16_t crc = omni_crc16_xmodem(payload, n);
    for (uint8_t i = 0; i < n; i++)
        raw[i] = payload[i];
    omni_put16(raw + n, crc);
    out[0] = 0;
    size_t len = omni_cobs_encode(raw, (size_t)n + 2u, out + 1);
    out[len + 1] = 0;
    return (uint8_t)(len + 2);
}

static int decode_setpoint(const uint8_t *b, uint8_t len, omni_msg_t *m) {
    if (len < 4)
        return OMNI_E_LENGTH;
    uint8_t n = b[3];
    if (n < 1 || n > OMNI_MAX_MOTORS || len != (uint8_t)(4u + 2u * n))
        return OMNI_E_LENGTH;
    if (b[2] & (uint8_t)~1u)
        return OMNI_E_FIELD; /* unknown flag bits */
    m->seq = omni_get16(b);
    m->enable = b[2] & 1u;
    m->n = n;
    for (uint8_t i = 0; i < n; i++) {
        int16_t d = (int16_t)omni_get16(b + 4 + 2 * i);
        if (d < -OMNI_DUTY_FULL_SCALE)
            return OMNI_E_FIELD; /* -32768 is invalid */
        m->duty[i] = d;
    }
    return OMNI_OK;
}

static int decode_command(const uint8_t *b, uint8_t len, omni_msg_t *m) {
    if (len != 7)
        return OMNI_E_LENGTH;
    m->seq = omni_get16(b);
    m->code = b[2];
    m->arg = omni_get32(b + 3);
    if (m->code < OMNI_HELLO || m->code > OMNI_ESTOP)
        return OMNI_E_FIELD; /* an enum value this protocol version does not define */
    return OMNI_OK;
}

int omni_decode(const uint8_t *body, uint8_t n, omni_msg_t *m) {
    uint8_t raw[OMNI_MAX_BODY];
    int len = omni_cobs_decode(body, n, raw, sizeof raw);
    if (len < 0)
        return OMNI_E_COBS;
    if (len < 4)
        return OMNI_E_SHORT;
    uint8_t plen = (uint8_t)(len - 2);
    if (omni_crc16_xmodem(raw, plen) != omni_get16(raw + plen))
        return OMNI_E_CRC;
    if (raw[0] != OMNI_PROTOCOL_VERSION)
        return OMNI_E_VERSION;
    m->type = raw[1];
    switch (m->type) {
    case OMNI_SETPOINT:
        return decode_setpoint(raw + 2, (uint8_t)(plen - 2), m);
    case OMNI_COMMAND:
        return decode_command(raw + 2, (uint8_t)(plen - 2), m);
    case OMNI_TELEMETRY:
    case OMNI_ACK:
    case OMNI_NAK:
        return OMNI_OK; /* valid but never meant for a controller: the caller counts it */
    default:
        return OMNI_E_TYPE;
    }
}

void omni_reader_reset(omni_reader_t *r) {
    r->len = 0;
    r->overflow = 0;
}

int omni_reader_feed(omni_reader_t *r, uint8_t byte, const uint8_t **body, uint8_t *len) {
    if (byte == 0) {
        if (r->overflow) {
            r->overflow = 0;
            r->len = 0;
            return -1;
        }
        if (r->len == 0)
            return 0; /* consecutive delimiters are idle fill */
        *body = r->buf;
        *len = r->len;
        r->len = 0;
        return 1;
    }
    if (r->overflow)
        return 0;
    if (r->len >= OMNI_MAX_BODY) {
        r->overflow = 1;
        r->len = 0;
        return 0;
    }
    r->buf[r->len++] = byte;
    return 0;
}
