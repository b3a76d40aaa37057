/*
 * labpipe stimulus controller: turns labpipe's serial TRIGGER messages into
 * TTL edges.
 *
 * - Reads the binary protocol (docs/serial-protocol.md) byte by byte with
 *   the parser in lp_protocol.c; bad frames are skipped, never acted on.
 * - Drives one TTL output per channel. PULSE sets the pin high and a later
 *   loop() sets it low again: nothing here waits, so a pulse on one channel
 *   never delays a trigger on another, nor the serial input.
 * - Answers each TRIGGER with an ACK (SEND_ACKS) so that labpipe can measure
 *   the round trip and spot lost triggers.
 * - Watches the host: labpipe sends a HEARTBEAT every second. With no valid
 *   message for HOST_TIMEOUT_MS the LED blinks and, if OFF_ON_HOST_LOSS,
 *   every output is switched low (a crashed host must not leave a laser on).
 *   While the host is heard the LED is lit.
 *
 * Flashing and wiring: rigs/controller/README.md.
 */
#include "lp_protocol.h"

/* ---------------- configuration: edit for your rig ---------------- */

static const unsigned long BAUD = 115200;      /* must match the rig file's baudrate */
static const uint8_t TTL_PINS[] = {2, 3, 4, 5}; /* channel 0, 1, 2, 3 */
static const bool SEND_ACKS = true;             /* labpipe live --ack expects them */
static const uint32_t HOST_TIMEOUT_MS = 3000; /* 3 missed heartbeats */
static const bool OFF_ON_HOST_LOSS = true;
static const uint8_t STATUS_LED = LED_BUILTIN;

/* ------------------------------------------------------------------ */

#define N_CHANNELS (sizeof(TTL_PINS) / sizeof(TTL_PINS[0]))

/* Pulse bookkeeping per channel, in micros() time: 4 us resolution on a
   16 MHz AVR where millis() would make a 5 ms pulse last 4 to 6 ms.
   Times are uint32_t, the width of micros() and millis(): unsigned
   differences then stay right across their wrap (71 min / 49 days). */
static bool pulsing[N_CHANNELS];
static uint32_t pulse_start_us[N_CHANNELS];
static uint32_t pulse_len_us[N_CHANNELS];

static lp_parser parser;
static uint16_t tx_seq;             /* sequence numbers of our ACKs */
static bool host_heard;             /* a valid message arrived at least once */
static bool outputs_cleared;        /* already switched off for this host loss */
static uint32_t last_heard_ms;

static void set_output(uint8_t ch, bool high)
{
    digitalWrite(TTL_PINS[ch], high ? HIGH : LOW);
}

static void all_outputs_low(void)
{
    for (uint8_t ch = 0; ch < N_CHANNELS; ch++) {
        pulsing[ch] = false;
        set_output(ch, false);
    }
}

/* Execute a TRIGGER now; the ACK status to answer with. */
static uint8_t run_trigger(const lp_message *m, uint32_t now_us)
{
    if (m->channel >= N_CHANNELS) {
        return LP_ACK_REJECTED;
    }
    uint8_t ch = m->channel;
    switch (m->action) {
    case LP_PULSE:
        set_output(ch, true);
        pulsing[ch] = true; /* a pulse during a pulse restarts it */
        pulse_start_us[ch] = now_us;
        pulse_len_us[ch] = (uint32_t)m->pulse_ms * 1000UL;
        break;
    case LP_ON:
        pulsing[ch] = false;
        set_output(ch, true);
        break;
    default:
        pulsing[ch] = false;
        set_output(ch, false);
        break;
    }
    return LP_ACK_DONE;
}

static void send_ack(uint16_t acked_seq, uint8_t status)
{
    uint8_t frame[32];
    size_t n = lp_encode_ack(frame, sizeof frame, tx_seq++, (uint32_t)micros(), acked_seq, status);
    /* Skip the ACK rather than stall the loop when the host is not reading
       (native-USB boards block in write() once their buffer is full); the
       host reports it as an ack-timeout. */
    if (n > 0 && Serial.availableForWrite() >= (int)n) {
        Serial.write(frame, n);
    }
}

static void handle_message(const lp_message *m)
{
    host_heard = true;
    outputs_cleared = false;
    last_heard_ms = (uint32_t)millis();
    if (m->type != LP_TRIGGER) {
        return; /* HEARTBEAT: the timestamp above is all; POSE: unused here */
    }
    uint8_t status = run_trigger(m, (uint32_t)micros());
    if (SEND_ACKS) {
        send_ack(m->seq, status);
    }
}

static void end_pulses(void)
{
    uint32_t now_us = (uint32_t)micros();
    for (uint8_t ch = 0; ch < N_CHANNELS; ch++) {
        if (pulsing[ch] && (uint32_t)(now_us - pulse_start_us[ch]) >= pulse_len_us[ch]) {
            pulsing[ch] = false;
            set_output(ch, false);
        }
    }
}

static void watch_host(void)
{
    uint32_t now_ms = (uint32_t)millis();
    bool lost = !host_heard || (uint32_t)(now_ms - last_heard_ms) > HOST_TIMEOUT_MS;
    if (!lost) {
        digitalWrite(STATUS_LED, HIGH);
        return;
    }
    digitalWrite(STATUS_LED, (now_ms / 250UL) % 2UL ? HIGH : LOW); /* 2 Hz blink */
    if (host_heard && OFF_ON_HOST_LOSS && !outputs_cleared) {
        all_outputs_low();
        outputs_cleared = true;
    }
}

void setup()
{
    for (uint8_t ch = 0; ch < N_CHANNELS; ch++) {
        pinMode(TTL_PINS[ch], OUTPUT);
    }
    all_outputs_low();
    pinMode(STATUS_LED, OUTPUT);
    lp_parser_init(&parser);
    Serial.begin(BAUD);
}

void loop()
{
    lp_message msg;
    /* Pulse ends are checked after every byte (a 19-byte TRIGGER takes
       1.6 ms to arrive at 115200 baud); the byte budget keeps the host
       watch running under a flood of input. */
    for (uint8_t budget = 64; budget > 0 && Serial.available() > 0; budget--) {
        if (lp_parser_feed(&parser, (uint8_t)Serial.read(), &msg)) {
            handle_message(&msg);
        }
        end_pulses();
    }
    end_pulses();
    watch_host();
}
