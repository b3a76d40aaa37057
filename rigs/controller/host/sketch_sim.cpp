/*
 * Runs labpipe_controller.ino on the host against a simulated clock, so its
 * pulse timing, ACKs and host watch can be tested without a board.
 *
 *   sketch_sim [--start-us N] [--us-per-byte N] [--run-ms N] [--tx FILE] < input.bin
 *
 * The bytes on stdin arrive one every --us-per-byte microseconds (87 =
 * 115200 baud 8N1) from time 0; the clock starts at --start-us (to test the
 * 32-bit wrap) and advances 5 us per loop() until --run-ms have passed.
 * Prints one line per output change, time relative to the start:
 *   EDGE t_us=1234 pin=2 level=1
 * and writes what the sketch sent on Serial to --tx.
 *
 * Build: g++ -std=c++11 -Wall -Werror -I. -I../labpipe_controller \
 *            sketch_sim.cpp ../labpipe_controller/lp_protocol.c -o sketch_sim
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <vector>

#include "Arduino.h"

static unsigned long sim_start_us;
static unsigned long sim_elapsed_us;
static std::vector<uint8_t> rx;
static size_t rx_next;
static unsigned long us_per_byte = 87;
static FILE *tx_file;
static uint8_t levels[256];

/* 32 bits like the boards' counters, so the sketch's wrap handling is tested. */
unsigned long micros(void) { return (uint32_t)(sim_start_us + sim_elapsed_us); }
unsigned long millis(void) { return (uint32_t)((sim_start_us + sim_elapsed_us) / 1000UL); }

void pinMode(uint8_t, uint8_t) {}

void digitalWrite(uint8_t pin, uint8_t level)
{
    if (levels[pin] != level) {
        levels[pin] = level;
        printf("EDGE t_us=%lu pin=%u level=%u\n", sim_elapsed_us, (unsigned)pin, (unsigned)level);
    }
}

void SimSerial::begin(unsigned long) {}

int SimSerial::available(void)
{
    size_t arrived = (size_t)(sim_elapsed_us / us_per_byte);
    if (arrived > rx.size()) {
        arrived = rx.size();
    }
    return (int)(arrived - rx_next);
}

int SimSerial::read(void) { return available() > 0 ? rx[rx_next++] : -1; }

int SimSerial::availableForWrite(void) { return 64; }

size_t SimSerial::write(const uint8_t *data, size_t n)
{
    if (tx_file) {
        fwrite(data, 1, n, tx_file);
    }
    return n;
}

SimSerial Serial;

/* The sketch itself, compiled as the C++ the Arduino IDE would make of it
   (the IDE also adds prototypes; the sketch defines before use, so needs none). */
#include "labpipe_controller.ino"

int main(int argc, char **argv)
{
    unsigned long run_ms = 100;
    for (int i = 1; i + 1 < argc; i += 2) {
        if (strcmp(argv[i], "--start-us") == 0) {
            sim_start_us = strtoul(argv[i + 1], NULL, 10);
        } else if (strcmp(argv[i], "--us-per-byte") == 0) {
            us_per_byte = strtoul(argv[i + 1], NULL, 10);
        } else if (strcmp(argv[i], "--run-ms") == 0) {
            run_ms = strtoul(argv[i + 1], NULL, 10);
        } else if (strcmp(argv[i], "--tx") == 0) {
            tx_file = fopen(argv[i + 1], "wb");
        }
    }
    int c;
    while ((c = getchar()) != EOF) {
        rx.push_back((uint8_t)c);
    }
    setup();
    for (sim_elapsed_us = 0; sim_elapsed_us <= run_ms * 1000UL; sim_elapsed_us += 5) {
        loop();
    }
    if (tx_file) {
        fclose(tx_file);
    }
    return 0;
}
