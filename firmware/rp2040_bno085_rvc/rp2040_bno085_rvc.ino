// prosip reference hub: Raspberry Pi Pico (RP2040) + six BNO085 in UART-RVC mode -> USB serial.
//
// The board-specific part only: read six UARTs (two hardware UARTs, four PIO UARTs), keep each sensor's
// latest reading, and every 1/60 s send one prosip hub frame (docs/HUB_PROTOCOL.md) over USB-CDC.
// Protocol encoding and RVC parsing live in the portable library ../prosip_hub (host-tested).
// Wiring, pin map, parts and flashing: docs/HUB_FIRMWARE.md. Core: earlephilhower arduino-pico.

#include <Arduino.h>
#include <SerialPIO.h>

extern "C" {
#include <prosip_hub.h>
#include <prosip_rvc.h>
}

static const uint32_t BAUD = 115200;          // RVC output is fixed at 115200 8N1, 100 Hz
static const uint32_t FRAME_PERIOD_US = 16667; // 60 Hz, the model's rate
static const uint8_t SLOTS = 6;                // 0 left forearm, 1 right forearm, 2 left lower leg,
                                               // 3 right lower leg, 4 head, 5 pelvis

// RX pins (the BNO085's SDA/TX pin in RVC mode goes to these). Transmit is never used.
static const pin_size_t RX_PINS[SLOTS] = {1, 5, 10, 11, 12, 14};
SerialPIO pio2(SerialPIO::NOPIN, RX_PINS[2]);
SerialPIO pio3(SerialPIO::NOPIN, RX_PINS[3]);
SerialPIO pio4(SerialPIO::NOPIN, RX_PINS[4]);
SerialPIO pio5(SerialPIO::NOPIN, RX_PINS[5]);
static Stream *ports[SLOTS] = {&Serial1, &Serial2, &pio2, &pio3, &pio4, &pio5};

static prosip_rvc_parser_t parsers[SLOTS];
static prosip_reading_t latest[SLOTS];
static uint8_t fresh_mask = 0;  // slots with a new reading since the last frame
static prosip_hub_t hub;
static uint8_t wire[PROSIP_MAX_WIRE];
static uint32_t next_frame_us;

void setup() {
  Serial.begin(115200);  // USB-CDC: the baud rate is ignored
  Serial1.setRX(RX_PINS[0]);
  Serial2.setRX(RX_PINS[1]);
  Serial1.begin(BAUD);
  Serial2.begin(BAUD);
  pio2.begin(BAUD);
  pio3.begin(BAUD);
  pio4.begin(BAUD);
  pio5.begin(BAUD);
  for (uint8_t i = 0; i < SLOTS; i++) prosip_rvc_init(&parsers[i]);
  prosip_hub_init(&hub, PROSIP_FORMAT_I16, 0);  // int16 records: 103 bytes per frame
  size_t n = prosip_hub_text(wire, sizeof wire, "prosip-hub 1.0 board=rp2040 imu=bno085-rvc x6");
  Serial.write(wire, n);
  next_frame_us = micros() + FRAME_PERIOD_US;
}

void loop() {
  for (uint8_t i = 0; i < SLOTS; i++) {
    while (ports[i]->available() > 0) {
      prosip_rvc_report_t report;
      if (prosip_rvc_feed(&parsers[i], (uint8_t)ports[i]->read(), &report)) {
        prosip_rvc_to_reading(&report, &latest[i]);
        fresh_mask |= (uint8_t)(1u << i);
      }
    }
  }
  uint32_t now = micros();
  if ((int32_t)(now - next_frame_us) >= 0) {
    // A slot without a new reading since the last frame is sent with its valid bit clear.
    size_t n = prosip_hub_frame(&hub, wire, sizeof wire, now, latest, SLOTS, fresh_mask);
    if (Serial) Serial.write(wire, n);  // nobody listening: the frame is dropped, the counter still advances
    fresh_mask = 0;
    next_frame_us += FRAME_PERIOD_US;
    if ((int32_t)(now - next_frame_us) > (int32_t)FRAME_PERIOD_US) next_frame_us = now + FRAME_PERIOD_US;
  }
}
