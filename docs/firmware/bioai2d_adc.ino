// bioai2d_adc.ino - reference firmware: the pad's four electrode voltages to bioai2d over serial.
//
// Streams docs/serial-protocol.md: COBS-framed binary frames (sequence number,
// 4 channels of signed counts, CRC-32), or text lines for a quick look. Read it
// with the `serial` stage:
//
//   source: {plugin: serial, params: {port: /dev/serial/by-id/usb-..., scale: 8.06e-4}}
//
// What to adapt (marked ADAPT below): the sampling (here the MCU's own ADC on
// A0..A3, paced by micros(); for 10 kHz use a timer interrupt or DMA, or an
// external ADC such as a 24-bit ADS131M04 over SPI), the counts -> volts scale
// you give the stage, and the format. Boards with native USB (Teensy, RP2040,
// SAMD21/51, ESP32-S2/S3) ignore the baud rate and easily carry 10 kHz x 4
// channels (94 kB/s with int16); over a real UART that needs >= 1 Mbaud.
//
// Rules the host relies on (see the protocol page):
//   * seq counts samples, not frames: it advances by SAMPLES_PER_FRAME per
//     frame, including frames that could not be sent. Never skip that, and
//     never hold frames back to "catch up": a frame that does not fit into the
//     USB buffer is dropped, and the host then sees an exact gap.
//   * channel k is electrode Ek (E1..E4), in that order in every sample.
//   * sampling must never wait on the host: the write below only happens
//     when the whole frame fits.

#include "bioai2d_frame.h"

#define RATE_HZ 10000u        // ADAPT: samples per second per channel (the stage's `rate`)
#define SAMPLES_PER_FRAME 10u // 1..255; 10 at 10 kHz = a frame per ms
#define CHANNELS 4u
#define FORMAT 2u             // 2 = int16, 3 = int24, 4 = int32 (what your counts need)
#define LINE_MODE 0           // 1: "seq,c1,c2,c3,c4" text lines (stage: mode: line, line_values: counts)
#define BAUD 2000000UL        // UART only; USB CDC ignores it

static const uint8_t PINS[CHANNELS] = {A0, A1, A2, A3};  // ADAPT: E1, E2, E3, E4

static uint32_t seq = 0;
static int32_t values[SAMPLES_PER_FRAME * CHANNELS];
static uint8_t body[BIOAI2D_FRAME_SIZE(SAMPLES_PER_FRAME, CHANNELS, FORMAT)];
static uint8_t wire[BIOAI2D_WIRE_SIZE(sizeof body)];
static uint32_t next_us;
static uint8_t k = 0;

// ADAPT: one sample of the four channels, as signed counts. The MCU's ADC is
// unipolar, so the front end biases the signal at mid-scale and mid-scale is
// subtracted here (then the stage's offset is 0 and its scale is
// V_ref / 2^bits, e.g. 3.3 / 4096 = 8.06e-4 V per count at 12 bits).
static void read_sample(int32_t *out)
{
    for (uint8_t c = 0; c < CHANNELS; c++)
        out[c] = (int32_t)analogRead(PINS[c]) - 2048;
}

void setup()
{
    Serial.begin(BAUD);
#if defined(analogReadResolution) || defined(ARDUINO_ARCH_SAMD) || defined(ARDUINO_ARCH_RP2040) || defined(TEENSYDUINO)
    analogReadResolution(12);
#endif
#if !LINE_MODE
    Serial.write((uint8_t)0x00);  // a delimiter first: the host's parser is in sync from the first frame
#endif
    next_us = micros();
}

void loop()
{
    // An absolute schedule (next_us += period), so jitter does not add up to drift.
    if ((int32_t)(micros() - next_us) < 0)
        return;
    next_us += 1000000UL / RATE_HZ;
    read_sample(&values[k * CHANNELS]);
    if (++k < SAMPLES_PER_FRAME)
        return;
    k = 0;

#if LINE_MODE
    // Text: about 30 bytes per sample, so ~1 kHz at 115200 baud; fine over USB.
    for (uint8_t j = 0; j < SAMPLES_PER_FRAME; j++) {
        Serial.print(seq + j);
        for (uint8_t c = 0; c < CHANNELS; c++) {
            Serial.print(',');
            Serial.print(values[j * CHANNELS + c]);
        }
        Serial.print('\n');
    }
#else
    size_t len = bioai2d_frame(body, seq, values, SAMPLES_PER_FRAME, CHANNELS, FORMAT);
    size_t n = bioai2d_cobs(wire, body, len);
    if (Serial.availableForWrite() >= (int)n)  // never block the sampling on a slow host
        Serial.write(wire, n);
#endif
    seq += SAMPLES_PER_FRAME;  // sent or dropped: the count goes on
}
