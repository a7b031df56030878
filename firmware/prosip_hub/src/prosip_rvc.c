/* BNO08x UART-RVC parser (see prosip_rvc.h). */
#include "prosip_rvc.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define STANDARD_GRAVITY 9.80665f
#define MAX_ACC_MG 16000 /* beyond +-16 g the value is corrupt (the BNO08x saturates at +-8 g) */

void prosip_rvc_init(prosip_rvc_parser_t *parser) { memset(parser, 0, sizeof *parser); }

static int16_t le16(const uint8_t *p) { return (int16_t)(uint16_t)(p[0] | (p[1] << 8)); }

/* Drop the first byte of the buffer and keep what may start the next frame (resynchronisation). */
static void shift(prosip_rvc_parser_t *parser) {
    uint8_t i = 1;
    while (i < parser->n && parser->buf[i] != 0xAA) i++;
    parser->n = (uint8_t)(parser->n - i);
    memmove(parser->buf, parser->buf + i, parser->n);
}

int prosip_rvc_feed(prosip_rvc_parser_t *parser, uint8_t byte, prosip_rvc_report_t *report) {
    parser->buf[parser->n++] = byte;
    for (;;) {
        if (parser->n >= 1 && parser->buf[0] != 0xAA) {
            shift(parser);
            continue;
        }
        if (parser->n >= 2 && parser->buf[1] != 0xAA) {
            shift(parser);
            continue;
        }
        if (parser->n < PROSIP_RVC_FRAME) return 0;
        uint8_t sum = 0;
        for (int i = 2; i < 18; i++) sum = (uint8_t)(sum + parser->buf[i]);
        if (sum != parser->buf[18]) {
            parser->checksum_errors++;
            shift(parser);
            continue;
        }
        const uint8_t *f = parser->buf;
        prosip_rvc_report_t r;
        r.index = f[2];
        r.yaw_cdeg = le16(f + 3);
        r.pitch_cdeg = le16(f + 5);
        r.roll_cdeg = le16(f + 7);
        for (int k = 0; k < 3; k++) r.acc_mg[k] = le16(f + 9 + 2 * k);
        parser->n = 0;
        if (abs(r.yaw_cdeg) > 18000 || abs(r.pitch_cdeg) > 9000 || abs(r.roll_cdeg) > 18000 ||
            abs(r.acc_mg[0]) > MAX_ACC_MG || abs(r.acc_mg[1]) > MAX_ACC_MG || abs(r.acc_mg[2]) > MAX_ACC_MG) {
            parser->rejected++;
            return 0;
        }
        parser->frames++;
        *report = r;
        return 1;
    }
}

void prosip_rvc_to_reading(const prosip_rvc_report_t *report, prosip_reading_t *reading) {
    const float to_half_rad = 3.14159265358979f / 180.0f / 100.0f / 2.0f;
    float cy = cosf(report->yaw_cdeg * to_half_rad), sy = sinf(report->yaw_cdeg * to_half_rad);
    float cp = cosf(report->pitch_cdeg * to_half_rad), sp = sinf(report->pitch_cdeg * to_half_rad);
    float cr = cosf(report->roll_cdeg * to_half_rad), sr = sinf(report->roll_cdeg * to_half_rad);
    float q[4] = {cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                  cr * cp * sy - sr * sp * cy};
    float sign = q[0] < 0.0f ? -1.0f : 1.0f;
    for (int k = 0; k < 4; k++) reading->quat[k] = sign * q[k];
    for (int k = 0; k < 3; k++) {
        reading->acc[k] = report->acc_mg[k] * (STANDARD_GRAVITY / 1000.0f);
        reading->gyro[k] = 0.0f;
    }
}
