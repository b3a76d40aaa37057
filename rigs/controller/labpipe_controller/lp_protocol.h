/*
 * labpipe serial protocol, controller side: a byte-at-a-time parser and the
 * encoders a controller needs (ACK, HEARTBEAT).
 *
 * Plain C99, no Arduino headers: the same file builds into the sketch and
 * into the host test program (rigs/controller/host/host_decode.c), which the
 * test suite checks against labpipe's Python decoder.
 *
 * Wire format (docs/serial-protocol.md): each frame is
 *     0x00 | COBS(body) | 0x00
 * body = ver/type u8 | seq u16 | t_us u32 | payload | crc u16, little-endian,
 * CRC-16/CCITT-FALSE over every body byte before the CRC.
 *
 * Written for 8-bit targets too: no type wider than needed, no
 * assumption that int has more than 16 bits, no dynamic memory.
 */
#ifndef LP_PROTOCOL_H
#define LP_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define LP_VERSION 1u
#define LP_HEADER_SIZE 7u
#define LP_CRC_SIZE 2u
#define LP_MIN_BODY (LP_HEADER_SIZE + LP_CRC_SIZE)
#define LP_MAX_BODY 255u /* the parser's buffer; same limit as labpipe.live.protocol.MAX_BODY */
/* Largest frame on the wire: two delimiters + COBS code bytes + body. */
#define LP_MAX_FRAME (LP_MAX_BODY + 4u)

enum lp_type { LP_TRIGGER = 1, LP_POSE = 2, LP_HEARTBEAT = 3, LP_ACK = 4 };
enum lp_action { LP_PULSE = 0, LP_ON = 1, LP_OFF = 2 };
enum lp_ack_status { LP_ACK_DONE = 0, LP_ACK_REJECTED = 1 };

/* One decoded message. Only the fields of its type are meaningful. */
typedef struct {
    uint8_t type;      /* enum lp_type */
    uint16_t seq;      /* sender's sequence number (wraps at 65536) */
    uint32_t t_us;     /* sender's clock, microseconds (wraps at 2^32) */
    /* TRIGGER */
    uint8_t rule_id;
    uint8_t channel;
    uint8_t action;    /* enum lp_action */
    uint16_t pulse_ms;
    int16_t lead_ms;   /* how far ahead the forecast that fired looked */
    /* HEARTBEAT (status) and ACK (status, acked_seq) */
    uint8_t status;
    uint16_t acked_seq;
    /* POSE: n_joints * dims little-endian float32 values, row-major, which
       point into the parser's buffer (valid until the next lp_parser_feed);
       read them with lp_pose_value. */
    uint8_t n_joints;
    uint8_t dims;
    const uint8_t *pose_data;
} lp_message;

/* Parser state. Counters classify each non-empty chunk between two 0x00
   bytes exactly like labpipe.live.protocol.Decoder. */
typedef struct {
    uint8_t body[LP_MAX_BODY];
    uint16_t len;        /* decoded body bytes so far */
    uint8_t remaining;   /* data bytes left in the current COBS group */
    uint8_t code;        /* code byte of the current group; 0 before the first */
    uint8_t overflow;    /* the chunk decodes to more than LP_MAX_BODY bytes */
    uint8_t nonempty;    /* a byte other than 0x00 arrived since the last delimiter */
    uint32_t messages;   /* decoded */
    uint32_t resyncs;    /* not frame-shaped: bad COBS, too short, too long */
    uint32_t bad_crc;    /* frame-shaped, CRC mismatch */
    uint32_t malformed;  /* CRC good, not a message (version, type, length, action) */
} lp_parser;

void lp_parser_init(lp_parser *p);

/* Feed one received byte. Returns 1 when it completed a message (now in
   *out), 0 otherwise. Never fails: bad input only moves a counter. */
int lp_parser_feed(lp_parser *p, uint8_t byte, lp_message *out);

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF; "123456789" gives 0x29B1. */
uint16_t lp_crc16(const uint8_t *data, size_t n);

/* Value i (row-major, 0 <= i < n_joints * dims) of a POSE message. */
float lp_pose_value(const lp_message *m, uint16_t i);

/* Frame an ACK / HEARTBEAT into out (room for at least 32 bytes).
   Returns the number of bytes to write, 0 if out is too small. */
size_t lp_encode_ack(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                     uint16_t acked_seq, uint8_t status);
size_t lp_encode_heartbeat(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                           uint8_t status);

#ifdef __cplusplus
}
#endif

#endif /* LP_PROTOCOL_H */
