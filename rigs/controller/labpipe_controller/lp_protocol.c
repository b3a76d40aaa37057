/*
 * labpipe serial protocol, controller side; see lp_protocol.h.
 *
 * The parser decodes COBS on the fly into a fixed buffer, so a controller
 * with 2 KB of RAM (Arduino Uno) spends ~270 bytes on it, and classifies a
 * chunk only when its closing 0x00 arrives. That is where it resynchronises:
 * whatever was lost or inserted costs at most the frame it hit.
 */
#include "lp_protocol.h"

#include <string.h>

void lp_parser_init(lp_parser *p)
{
    memset(p, 0, sizeof *p);
}

uint16_t lp_crc16(const uint8_t *data, size_t n)
{
    /* Bitwise rather than a 512-byte table: RAM is scarce on an Uno and 16
       bytes take ~50 us at 16 MHz, well inside one byte time at 115200 baud. */
    uint16_t crc = 0xFFFFu;
    size_t i;
    uint8_t bit;
    for (i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

static uint16_t get_u16(const uint8_t *b)
{
    return (uint16_t)((uint16_t)b[0] | ((uint16_t)b[1] << 8));
}

static uint32_t get_u32(const uint8_t *b)
{
    /* Widen before shifting: int may be 16 bits wide. */
    return (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24);
}

static int16_t get_i16(const uint8_t *b)
{
    /* Two's complement by arithmetic: converting an out-of-range unsigned
       value to int16_t directly is implementation-defined in C99. */
    uint16_t v = get_u16(b);
    return v >= 0x8000u ? (int16_t)((int32_t)v - 65536L) : (int16_t)v;
}

static void reset_chunk(lp_parser *p)
{
    p->len = 0;
    p->remaining = 0;
    p->code = 0;
    p->overflow = 0;
    p->nonempty = 0;
}

static void put(lp_parser *p, uint8_t b)
{
    if (p->overflow) {
        return;
    }
    if (p->len >= LP_MAX_BODY) {
        p->overflow = 1; /* keep counting nothing; the delimiter decides */
        return;
    }
    p->body[p->len++] = b;
}

/* Decode a CRC-checked body of n bytes (CRC excluded) into *m; 0 if it is
   not a message of this protocol. */
static int parse_body(const uint8_t *b, uint16_t n, lp_message *m)
{
    const uint8_t *pl = b + LP_HEADER_SIZE;
    uint16_t payload = (uint16_t)(n - LP_HEADER_SIZE);

    if ((b[0] >> 4) != LP_VERSION) {
        return 0;
    }
    memset(m, 0, sizeof *m);
    m->type = (uint8_t)(b[0] & 0x0Fu);
    m->seq = get_u16(b + 1);
    m->t_us = get_u32(b + 3);
    switch (m->type) {
    case LP_TRIGGER:
        if (payload != 7u || pl[2] > LP_OFF) {
            return 0;
        }
        m->rule_id = pl[0];
        m->channel = pl[1];
        m->action = pl[2];
        m->pulse_ms = get_u16(pl + 3);
        m->lead_ms = get_i16(pl + 5);
        return 1;
    case LP_POSE:
        /* 32-bit arithmetic: 4 * 255 * 255 wraps a 16-bit int and could
           match a short payload by accident. */
        if (payload < 2u || (uint32_t)payload != 2u + 4u * (uint32_t)pl[0] * (uint32_t)pl[1]) {
            return 0;
        }
        m->n_joints = pl[0];
        m->dims = pl[1];
        m->pose_data = pl + 2;
        return 1;
    case LP_HEARTBEAT:
        if (payload != 1u) {
            return 0;
        }
        m->status = pl[0];
        return 1;
    case LP_ACK:
        if (payload != 3u) {
            return 0;
        }
        m->acked_seq = get_u16(pl);
        m->status = pl[2];
        return 1;
    default:
        return 0;
    }
}

/* Classify the chunk that a delimiter just closed. */
static int finish_chunk(lp_parser *p, lp_message *out)
{
    uint16_t n;
    uint16_t crc;

    /* remaining != 0: the last COBS group announced more bytes than came. */
    if (p->overflow || p->remaining != 0 || p->len < LP_MIN_BODY) {
        p->resyncs++;
        return 0;
    }
    n = (uint16_t)(p->len - LP_CRC_SIZE);
    crc = get_u16(p->body + n);
    if (lp_crc16(p->body, n) != crc) {
        p->bad_crc++;
        return 0;
    }
    if (!parse_body(p->body, n, out)) {
        p->malformed++;
        return 0;
    }
    p->messages++;
    return 1;
}

int lp_parser_feed(lp_parser *p, uint8_t byte, lp_message *out)
{
    int got;

    if (byte == 0) {
        if (!p->nonempty) {
            return 0; /* back-to-back delimiters frame nothing */
        }
        got = finish_chunk(p, out);
        reset_chunk(p);
        return got;
    }
    p->nonempty = 1;
    if (p->remaining == 0) {
        /* A code byte. The group it ends stood for its data plus one 0x00,
           unless it was a full 254-byte group (code 0xFF); a group's zero is
           only written once we know another group follows, so the body's
           end carries none. */
        if (p->code != 0 && p->code != 0xFFu) {
            put(p, 0);
        }
        p->code = byte;
        p->remaining = (uint8_t)(byte - 1u);
    } else {
        put(p, byte);
        p->remaining--;
    }
    return 0;
}

float lp_pose_value(const lp_message *m, uint16_t i)
{
    /* The wire holds IEEE-754 binary32, little-endian, which is also the
       in-memory float of AVR and ARM: assemble the bits, copy them over. */
    uint32_t bits = get_u32(m->pose_data + 4u * (size_t)i);
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

/* Append the CRC to body (n bytes, room for 2 more) and COBS-frame it. */
static size_t frame(uint8_t *out, size_t cap, uint8_t *body, uint8_t n)
{
    size_t o = 0;
    size_t code_at;
    uint8_t code = 1;
    uint8_t i;
    uint16_t crc = lp_crc16(body, n);

    body[n++] = (uint8_t)(crc & 0xFFu);
    body[n++] = (uint8_t)(crc >> 8);
    if (cap < (size_t)n + n / 254u + 3u) {
        return 0;
    }
    out[o++] = 0; /* ends any partial frame the host holds */
    code_at = o++;
    for (i = 0; i < n; i++) {
        if (body[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = body[i];
            if (++code == 0xFFu) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    out[o++] = 0;
    return o;
}

static uint8_t put_header(uint8_t *b, uint8_t type, uint16_t seq, uint32_t t_us)
{
    b[0] = (uint8_t)((LP_VERSION << 4) | type);
    b[1] = (uint8_t)(seq & 0xFFu);
    b[2] = (uint8_t)(seq >> 8);
    b[3] = (uint8_t)(t_us & 0xFFu);
    b[4] = (uint8_t)((t_us >> 8) & 0xFFu);
    b[5] = (uint8_t)((t_us >> 16) & 0xFFu);
    b[6] = (uint8_t)((t_us >> 24) & 0xFFu);
    return LP_HEADER_SIZE;
}

size_t lp_encode_ack(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                     uint16_t acked_seq, uint8_t status)
{
    uint8_t body[LP_HEADER_SIZE + 3u + LP_CRC_SIZE];
    uint8_t n = put_header(body, LP_ACK, seq, t_us);
    body[n++] = (uint8_t)(acked_seq & 0xFFu);
    body[n++] = (uint8_t)(acked_seq >> 8);
    body[n++] = status;
    return frame(out, cap, body, n);
}

size_t lp_encode_heartbeat(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                           uint8_t status)
{
    uint8_t body[LP_HEADER_SIZE + 1u + LP_CRC_SIZE];
    uint8_t n = put_header(body, LP_HEARTBEAT, seq, t_us);
    body[n++] = status;
    return frame(out, cap, body, n);
}
