/*
 * prosip hub protocol, version 1 — the encoder a hub microcontroller runs (docs/HUB_PROTOCOL.md).
 *
 * Portable C99: no allocation, no globals, no floating-point formatting, byte order written explicitly
 * (little-endian on the wire whatever the CPU). The same file is compiled by the host's C compiler in
 * prosip's test suite (tests/test_firmware_hub.py) and its frames are decoded by the Python driver, so
 * the firmware and the daemon cannot drift apart. Also a BNO08x UART-RVC parser: prosip_rvc.h.
 */
#ifndef PROSIP_HUB_H
#define PROSIP_HUB_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PROSIP_HUB_PROTOCOL_VERSION 1
#define PROSIP_MSG_IMU_FRAME 0x01
#define PROSIP_MSG_TEXT 0x7F

#define PROSIP_FORMAT_F32 0 /* float32 records */
#define PROSIP_FORMAT_I16 1 /* int16 records: quaternion Q14, acc 1/256 m/s^2, gyro 1/512 rad/s */
#define PROSIP_FLAG_GYRO 0x01

#define PROSIP_MAX_SLOTS 8
#define PROSIP_HEADER_SIZE 12
#define PROSIP_CRC_SIZE 4
/* Longest message: header + 8 float32 records with gyro (40 bytes) + CRC = 336 bytes. */
#define PROSIP_MAX_MESSAGE (PROSIP_HEADER_SIZE + PROSIP_MAX_SLOTS * 40 + PROSIP_CRC_SIZE)
/* Longest frame on the wire: COBS adds one byte per 254 (+1), plus the two 0x00 delimiters. */
#define PROSIP_MAX_WIRE (PROSIP_MAX_MESSAGE + PROSIP_MAX_MESSAGE / 254 + 1 + 2)
/* Longest text payload: a text message must not be longer than an IMU frame. */
#define PROSIP_MAX_TEXT (PROSIP_MAX_MESSAGE - 2 - PROSIP_CRC_SIZE)

#define PROSIP_QUAT_SCALE 16384.0f
#define PROSIP_ACC_SCALE 256.0f
#define PROSIP_GYRO_SCALE 512.0f

/* One slot's reading: R_IS as (w, x, y, z) with I z-up; specific force in the sensor frame (gravity
 * included, +9.81 m/s^2 up when still); angular rate in rad/s (sent only with PROSIP_FLAG_GYRO). */
typedef struct {
    float quat[4];
    float acc[3];
    float gyro[3];
} prosip_reading_t;

/* Encoder state: the frame counter (wraps 65535 -> 0) and the record format. */
typedef struct {
    uint16_t seq;
    uint8_t format;
    uint8_t flags;
} prosip_hub_t;

/* CRC-32/ISO-HDLC (zlib): "123456789" -> 0xCBF43926. */
uint32_t prosip_crc32(const uint8_t *data, size_t len);

/* COBS-encode len bytes into out (room for len + len/254 + 1 bytes); returns the encoded length. */
size_t prosip_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);

/* Round to nearest and saturate at +-32767 (value * scale). */
int16_t prosip_quantise(float value, float scale);

/* The unencoded IMU-frame message (header, records, CRC). Slots whose valid_mask bit is clear are sent
 * as zeros. Returns the message length, 0 when the arguments are invalid or cap is too small. */
size_t prosip_imu_message(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us, const prosip_reading_t *readings,
                          uint8_t slot_count, uint8_t valid_mask, uint8_t format, uint8_t flags);

/* The unencoded text message (0x7F) for len bytes of UTF-8, truncated to PROSIP_MAX_TEXT. */
size_t prosip_text_message(uint8_t *out, size_t cap, const char *text, size_t len);

/* 0x00 | COBS(message) | 0x00 into wire; returns the bytes to send, 0 when cap is too small. */
size_t prosip_wire(uint8_t *wire, size_t cap, const uint8_t *message, size_t len);

void prosip_hub_init(prosip_hub_t *hub, uint8_t format, uint8_t flags);

/* One IMU frame ready to send (wire needs PROSIP_MAX_WIRE bytes); advances the frame counter. */
size_t prosip_hub_frame(prosip_hub_t *hub, uint8_t *wire, size_t cap, uint32_t t_us,
                        const prosip_reading_t *readings, uint8_t slot_count, uint8_t valid_mask);

/* A NUL-terminated log line ready to send (e.g. the boot banner "prosip-hub 1.0 imu=bno085-rvc"). */
size_t prosip_hub_text(uint8_t *wire, size_t cap, const char *text);

#ifdef __cplusplus
}
#endif

#endif /* PROSIP_HUB_H */
