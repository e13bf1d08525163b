/*
 * bioai2d_frame.h - build bioai2d serial frames on a microcontroller.
 *
 * The protocol is docs/serial-protocol.md; this header is its C reference
 * for the sending side: plain C99, no allocation, no library, no Arduino
 * dependency (tests/test_serial_firmware.py compiles it on the host and checks
 * its bytes against bioai2d's own encoder).
 *
 *   uint8_t body[BIOAI2D_FRAME_SIZE(N, 4, 2)];
 *   uint8_t wire[BIOAI2D_WIRE_SIZE(sizeof body)];
 *   size_t len = bioai2d_frame(body, seq, values, N, 4, 2);  // header + values + CRC
 *   size_t n = bioai2d_cobs(wire, body, len);                // COBS + the 0x00 delimiter
 *   write(wire, n); seq += N;
 */
#ifndef BIOAI2D_FRAME_H
#define BIOAI2D_FRAME_H

#include <stddef.h>
#include <stdint.h>

#define BIOAI2D_TYPE_SAMPLES 0x01u
#define BIOAI2D_HEADER 8u
#define BIOAI2D_CRC 4u
#define BIOAI2D_MAX_FRAME 4096u
/* Bytes of a frame before COBS: header, n samples x channels x format bytes, CRC. */
#define BIOAI2D_FRAME_SIZE(n, channels, format) (BIOAI2D_HEADER + (n) * (channels) * (format) + BIOAI2D_CRC)
/* Bytes on the wire for a frame of len bytes: COBS overhead (1 per 254, at least 1) + delimiter. */
#define BIOAI2D_WIRE_SIZE(len) ((len) + (len) / 254u + 2u)

static inline void bioai2d_put_u32le(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

/*
 * CRC-32/ISO-HDLC, as zlib's crc32() and Ethernet: reflected polynomial
 * 0xEDB88320 (0x04C11DB7), init 0xFFFFFFFF, final xor 0xFFFFFFFF; the check
 * value of the 9 bytes "123456789" is 0xCBF43926. A nibble table (64 bytes)
 * is a good trade on small MCUs: two lookups per byte.
 */
static inline uint32_t bioai2d_crc32(const uint8_t *p, size_t n)
{
    static const uint32_t t[16] = {
        0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u, 0x4DB26158u, 0x5005713Cu,
        0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu, 0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
    };
    uint32_t c = 0xFFFFFFFFu;
    while (n--) {
        c ^= *p++;
        c = (c >> 4) ^ t[c & 15u];
        c = (c >> 4) ^ t[c & 15u];
    }
    return c ^ 0xFFFFFFFFu;
}

/*
 * A frame before COBS into out (BIOAI2D_FRAME_SIZE bytes): type, format,
 * channels, n, seq (u32 little-endian: the sequence number of the first
 * sample), then the values sample-major (s0c0 s0c1 .. s1c0 ..), each the low
 * `format` bytes of its two's complement, little-endian (2 = int16, 3 = int24,
 * 4 = int32), then the CRC-32 of all that, little-endian.
 * Returns the length, or 0 if the arguments do not make a valid frame.
 */
static inline size_t bioai2d_frame(uint8_t *out, uint32_t seq, const int32_t *values,
                                   uint8_t n, uint8_t channels, uint8_t format)
{
    size_t len = BIOAI2D_FRAME_SIZE((size_t)n, (size_t)channels, (size_t)format);
    size_t i, count = (size_t)n * channels;
    uint8_t *p = out + BIOAI2D_HEADER;
    uint8_t b;
    if (n == 0 || channels == 0 || format < 2 || format > 4 || len > BIOAI2D_MAX_FRAME)
        return 0;
    out[0] = BIOAI2D_TYPE_SAMPLES;
    out[1] = format;
    out[2] = channels;
    out[3] = n;
    bioai2d_put_u32le(out + 4, seq);
    for (i = 0; i < count; i++) {
        uint32_t v = (uint32_t)values[i];
        for (b = 0; b < format; b++)
            *p++ = (uint8_t)(v >> (8u * b));
    }
    bioai2d_put_u32le(p, bioai2d_crc32(out, (size_t)(p - out)));
    return len;
}

/*
 * COBS-encode src[0..n) into dst and append the 0x00 delimiter; dst needs
 * BIOAI2D_WIRE_SIZE(n) bytes. Returns the number of bytes to send. Each run
 * of non-zero bytes becomes a code byte (run length + 1) and the run; a run
 * of 254 bytes has code 0xFF and no implied zero after it (canonical form:
 * no trailing empty block when the data ends on a full run).
 */
static inline size_t bioai2d_cobs(uint8_t *dst, const uint8_t *src, size_t n)
{
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (src[i] == 0) {
            dst[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            dst[o++] = src[i];
            if (++code == 0xFFu && i + 1 < n) {
                dst[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    dst[o++] = 0x00u;
    return o;
}

#endif /* BIOAI2D_FRAME_H */
