/*
 * BNO080/BNO085 UART-RVC frames -> prosip hub readings (portable C99, host-tested like prosip_hub.c).
 *
 * RVC mode (PS1 = 0, PS0 = 1) sends a 19-byte frame at 100 Hz, 115200 8N1, unsolicited:
 *   AA AA | index u8 | yaw, pitch, roll int16 LE (0.01 deg) | acc x, y, z int16 LE (mg) | 3 reserved |
 *   checksum = low byte of the sum of bytes 2..17.
 * Orientation: R = Rz(yaw) * Ry(pitch) * Rx(roll) in the RVC frame (z up); acceleration: specific force
 * in the sensor frame, gravity included — what the hub protocol wants. The same conversion as the
 * Python driver (prosip/drivers/bno08x.py), checked against it in tests/test_firmware_hub.py.
 */
#ifndef PROSIP_RVC_H
#define PROSIP_RVC_H

#include <stdint.h>

#include "prosip_hub.h"

#ifdef __cplusplus
extern "C" {
#endif

#define PROSIP_RVC_FRAME 19

typedef struct {
    uint8_t buf[PROSIP_RVC_FRAME];
    uint8_t n;
    uint32_t frames;          /* valid frames */
    uint32_t checksum_errors; /* frames whose checksum failed (the parser resynchronises) */
    uint32_t rejected;        /* checksum fine, values out of range */
} prosip_rvc_parser_t;

typedef struct {
    uint8_t index;
    int16_t yaw_cdeg, pitch_cdeg, roll_cdeg; /* 0.01 degree */
    int16_t acc_mg[3];
} prosip_rvc_report_t;

void prosip_rvc_init(prosip_rvc_parser_t *parser);

/* Feed one received byte; returns 1 when it completed a valid frame (written to *report), else 0. */
int prosip_rvc_feed(prosip_rvc_parser_t *parser, uint8_t byte, prosip_rvc_report_t *report);

/* Euler angles -> quaternion (w, x, y, z; w >= 0), mg -> m/s^2. The gyro is left at zero. */
void prosip_rvc_to_reading(const prosip_rvc_report_t *report, prosip_reading_t *reading);

#ifdef __cplusplus
}
#endif

#endif /* PROSIP_RVC_H */
