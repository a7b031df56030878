/* prosip hub protocol encoder (see prosip_hub.h and docs/HUB_PROTOCOL.md). */
#include "prosip_hub.h"

#include <string.h>

uint32_t prosip_crc32(const uint8_t *data, size_t len) {
    uint32_t c = 0xFFFFFFFFu;
    while (len--) {
        c ^= *data++;
        for (int k = 0; k < 8; k++) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
    }
    return ~c;
}

size_t prosip_cobs_encode(const uint8_t *in, size_t len, uint8_t *out) {
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
            continue;
        }
        out[o++] = in[i];
        if (++code == 0xFF) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        }
    }
    out[code_at] = code;
    return o;
}

int16_t prosip_quantise(float value, float scale) {
    float v = value * scale;
    if (!(v == v)) return 0; /* NaN: the host rejects the record anyway (its valid bit should be clear) */
    if (v >= 32767.0f) return 32767;
    if (v <= -32767.0f) return -32767;
    return (int16_t)(v < 0.0f ? v - 0.5f : v + 0.5f); /* round half away from zero */
}

static void put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v) {
    for (int k = 0; k < 4; k++) p[k] = (uint8_t)((v >> (8 * k)) & 0xFFu);
}

static void put_f32(uint8_t *p, float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits); /* IEEE-754 binary32 on every supported target */
    put_u32(p, bits);
}

static size_t put_value(uint8_t *p, float value, uint8_t format, float scale) {
    if (format == PROSIP_FORMAT_F32) {
        put_f32(p, value);
        return 4;
    }
    put_u16(p, (uint16_t)prosip_quantise(value, scale));
    return 2;
}

static size_t finish(uint8_t *out, size_t n) {
    put_u32(out + n, prosip_crc32(out, n));
    return n + PROSIP_CRC_SIZE;
}

size_t prosip_imu_message(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us, const prosip_reading_t *readings,
                          uint8_t slot_count, uint8_t valid_mask, uint8_t format, uint8_t flags) {
    if (slot_count < 1 || slot_count > PROSIP_MAX_SLOTS) return 0;
    if (format != PROSIP_FORMAT_F32 && format != PROSIP_FORMAT_I16) return 0;
    if (flags & ~PROSIP_FLAG_GYRO) return 0;
    size_t values = (flags & PROSIP_FLAG_GYRO) ? 10 : 7;
    size_t record = values * (format == PROSIP_FORMAT_F32 ? 4 : 2);
    size_t total = PROSIP_HEADER_SIZE + slot_count * record + PROSIP_CRC_SIZE;
    if (cap < total) return 0;
    size_t n = 0;
    out[n++] = PROSIP_HUB_PROTOCOL_VERSION;
    out[n++] = PROSIP_MSG_IMU_FRAME;
    put_u16(out + n, seq);
    n += 2;
    put_u32(out + n, t_us);
    n += 4;
    out[n++] = slot_count;
    out[n++] = (uint8_t)(valid_mask & (uint8_t)((1u << slot_count) - 1u));
    out[n++] = format;
    out[n++] = flags;
    for (uint8_t slot = 0; slot < slot_count; slot++) {
        if (!(valid_mask & (1u << slot)) || readings == NULL) {
            memset(out + n, 0, record);
            n += record;
            continue;
        }
        const prosip_reading_t *r = &readings[slot];
        for (int k = 0; k < 4; k++) n += put_value(out + n, r->quat[k], format, PROSIP_QUAT_SCALE);
        for (int k = 0; k < 3; k++) n += put_value(out + n, r->acc[k], format, PROSIP_ACC_SCALE);
        if (flags & PROSIP_FLAG_GYRO)
            for (int k = 0; k < 3; k++) n += put_value(out + n, r->gyro[k], format, PROSIP_GYRO_SCALE);
    }
    return finish(out, n);
}

size_t prosip_text_message(uint8_t *out, size_t cap, const char *text, size_t len) {
    if (len > PROSIP_MAX_TEXT) len = PROSIP_MAX_TEXT;
    if (cap < 2 + len + PROSIP_CRC_SIZE) return 0;
    out[0] = PROSIP_HUB_PROTOCOL_VERSION;
    out[1] = PROSIP_MSG_TEXT;
    if (len) memcpy(out + 2, text, len);
    return finish(out, 2 + len);
}

size_t prosip_wire(uint8_t *wire, size_t cap, const uint8_t *message, size_t len) {
    if (len == 0 || cap < len + len / 254 + 1 + 2) return 0;
    wire[0] = 0x00;
    size_t n = 1 + prosip_cobs_encode(message, len, wire + 1);
    wire[n++] = 0x00;
    return n;
}

void prosip_hub_init(prosip_hub_t *hub, uint8_t format, uint8_t flags) {
    hub->seq = 0;
    hub->format = format;
    hub->flags = flags;
}

size_t prosip_hub_frame(prosip_hub_t *hub, uint8_t *wire, size_t cap, uint32_t t_us,
                        const prosip_reading_t *readings, uint8_t slot_count, uint8_t valid_mask) {
    uint8_t message[PROSIP_MAX_MESSAGE];
    size_t len = prosip_imu_message(message, sizeof message, hub->seq, t_us, readings, slot_count, valid_mask,
                                    hub->format, hub->flags);
    if (len == 0) return 0;
    size_t n = prosip_wire(wire, cap, message, len);
    if (n) hub->seq = (uint16_t)(hub->seq + 1u); /* wraps 65535 -> 0 */
    return n;
}

size_t prosip_hub_text(uint8_t *wire, size_t cap, const char *text) {
    uint8_t message[PROSIP_MAX_MESSAGE];
    size_t len = prosip_text_message(message, sizeof message, text, strlen(text));
    return len ? prosip_wire(wire, cap, message, len) : 0;
}
