/*
 * Host build of the controller's parser, for tests and for looking at a
 * capture of the wire:
 *
 *   host_decode < capture.bin
 *       one line per decoded message, then the counters, e.g.
 *       TRIGGER seq=7 t=123456 rule=1 channel=0 action=pulse pulse=5 lead=40
 *       bad_crc=0 malformed=0 resyncs=0 messages=1
 *       (the same text as labpipe.live.protocol.format_message)
 *   host_decode --ack SEQ T_US ACKED_SEQ STATUS > frame.bin
 *   host_decode --heartbeat SEQ T_US STATUS > frame.bin
 *       write the frame the firmware would send.
 *
 * It lives outside the sketch folder because the Arduino IDE compiles every
 * .c file in a sketch's folder, and this one has a main().
 *
 * Build: gcc -std=c99 -Wall -Werror -I../labpipe_controller \
 *            host_decode.c ../labpipe_controller/lp_protocol.c -o host_decode
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "lp_protocol.h"

static const char *action_name(uint8_t action)
{
    switch (action) {
    case LP_PULSE:
        return "pulse";
    case LP_ON:
        return "on";
    default:
        return "off";
    }
}

static void print_message(const lp_message *m)
{
    uint16_t i;
    uint16_t n;

    switch (m->type) {
    case LP_TRIGGER:
        printf("TRIGGER seq=%u t=%lu rule=%u channel=%u action=%s pulse=%u lead=%d\n",
               (unsigned)m->seq, (unsigned long)m->t_us, (unsigned)m->rule_id, (unsigned)m->channel,
               action_name(m->action), (unsigned)m->pulse_ms, (int)m->lead_ms);
        break;
    case LP_POSE:
        printf("POSE seq=%u t=%lu joints=%u dims=%u values=", (unsigned)m->seq, (unsigned long)m->t_us,
               (unsigned)m->n_joints, (unsigned)m->dims);
        n = (uint16_t)(m->n_joints * m->dims);
        for (i = 0; i < n; i++) {
            printf(i ? ",%.9g" : "%.9g", (double)lp_pose_value(m, i));
        }
        printf("\n");
        break;
    case LP_HEARTBEAT:
        printf("HEARTBEAT seq=%u t=%lu status=%u\n", (unsigned)m->seq, (unsigned long)m->t_us,
               (unsigned)m->status);
        break;
    default:
        printf("ACK seq=%u t=%lu acked=%u status=%u\n", (unsigned)m->seq, (unsigned long)m->t_us,
               (unsigned)m->acked_seq, (unsigned)m->status);
        break;
    }
}

static int decode_stdin(void)
{
    static lp_parser parser; /* static: 280 bytes, keep them off the stack */
    lp_message msg;
    int c;

    lp_parser_init(&parser);
    while ((c = getchar()) != EOF) {
        if (lp_parser_feed(&parser, (uint8_t)c, &msg)) {
            print_message(&msg);
        }
    }
    printf("bad_crc=%lu malformed=%lu resyncs=%lu messages=%lu\n", (unsigned long)parser.bad_crc,
           (unsigned long)parser.malformed, (unsigned long)parser.resyncs, (unsigned long)parser.messages);
    return 0;
}

static int write_frame(const uint8_t *frame, size_t n)
{
    if (n == 0 || fwrite(frame, 1, n, stdout) != n) {
        fprintf(stderr, "host_decode: could not write the frame\n");
        return 1;
    }
    return 0;
}

int main(int argc, char **argv)
{
    uint8_t frame[LP_MAX_FRAME];

    if (argc == 6 && strcmp(argv[1], "--ack") == 0) {
        return write_frame(frame, lp_encode_ack(frame, sizeof frame, (uint16_t)strtoul(argv[2], NULL, 10),
                                                (uint32_t)strtoul(argv[3], NULL, 10),
                                                (uint16_t)strtoul(argv[4], NULL, 10),
                                                (uint8_t)strtoul(argv[5], NULL, 10)));
    }
    if (argc == 5 && strcmp(argv[1], "--heartbeat") == 0) {
        return write_frame(frame, lp_encode_heartbeat(frame, sizeof frame, (uint16_t)strtoul(argv[2], NULL, 10),
                                                      (uint32_t)strtoul(argv[3], NULL, 10),
                                                      (uint8_t)strtoul(argv[4], NULL, 10)));
    }
    if (argc != 1) {
        fprintf(stderr, "usage: host_decode < bytes | host_decode --ack SEQ T_US ACKED STATUS"
                        " | host_decode --heartbeat SEQ T_US STATUS\n");
        return 2;
    }
    return decode_stdin();
}
