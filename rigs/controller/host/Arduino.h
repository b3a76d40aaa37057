/*
 * The few Arduino calls labpipe_controller.ino uses, simulated on the host
 * (sketch_sim.cpp) so that the sketch's timing logic runs under test. Not
 * used by the Arduino IDE: it has its own Arduino.h.
 */
#ifndef LABPIPE_SIM_ARDUINO_H
#define LABPIPE_SIM_ARDUINO_H

#include <stddef.h>
#include <stdint.h>

#define HIGH 1
#define LOW 0
#define OUTPUT 1
#define LED_BUILTIN 13

unsigned long millis(void);
unsigned long micros(void);
void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t level);

class SimSerial {
public:
    void begin(unsigned long baud);
    int available(void);
    int read(void);
    int availableForWrite(void);
    size_t write(const uint8_t *data, size_t n);
};

extern SimSerial Serial;

#endif
