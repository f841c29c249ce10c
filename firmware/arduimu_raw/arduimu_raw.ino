// arduimu_raw: stream raw ArduIMU+ V3 sensor records for imupipe (serial dialect "raw").
//
// One DIYd frame per sample at 50 Hz, 115200 baud 8N1:
//   'D' 'I' 'Y' 'd' | len=30 | id=0x10 | struct RawFrame (little-endian) | ck_a | ck_b
// ck_a/ck_b: 8-bit Fletcher (UBX style) over len, id and the payload.
//
// Sensor configuration as in the thesis firmware (algorithm.md §1, annexes A-E):
//   MPU-6000 over SPI (CS pin 4): SMPLRT_DIV 19 (1 kHz / 20 = 50 Hz), DLPF 20 Hz,
//   gyro +-250 deg/s (131 LSB per deg/s), accel +-8 g (4096 LSB/g), data-ready on INT0.
//   HMC5883L at I2C 0x1E: gain 1.3 Ga (1090 LSB/Gauss), 8-sample averaging,
//   single-measurement mode. Each sample takes one normal reading (mag) and one with
//   the self-test positive bias (mag_ref, the thesis's "bias" reading). The chip's
//   X, Z, Y register order is undone: the frame carries X, Y, Z.
//
// The frame layout below is checked against imupipe/serial/frames.py by
// tests/serial/test_firmware_layout.py (struct members, types, offsets, id, length),
// which also compiles the PORTABLE section on the host and compares its bytes with
// imupipe.serial.frames.encode_raw_records. Change both together.

#include <SPI.h>
#include <Wire.h>

// BEGIN PORTABLE
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define RAW_MSG_ID 0x10
#define RAW_MSG_LEN 30
#define RAW_FRAME_SIZE (RAW_MSG_LEN + 8)

struct RawFrame {
  uint32_t t_device_ms;  // millis() at the MPU-6000 data-ready interrupt
  int16_t accel[3];      // MPU-6000 ACCEL_XOUT..ZOUT
  int16_t temp;          // MPU-6000 TEMP_OUT (degC = raw / 340 + 36.53)
  int16_t gyro[3];       // MPU-6000 GYRO_XOUT..ZOUT
  int16_t mag[3];        // HMC5883L X, Y, Z, normal measurement
  int16_t mag_ref[3];    // HMC5883L X, Y, Z, positive self-test bias measurement
} __attribute__((packed));

// Compile-time check: the packed struct is exactly the payload.
typedef char raw_frame_size_check[(sizeof(struct RawFrame) == RAW_MSG_LEN) ? 1 : -1];

// 8-bit Fletcher checksum (UBX style): a += byte; b += a (mod 256).
static void fletcher8(const uint8_t *data, size_t n, uint8_t *ck_a, uint8_t *ck_b) {
  uint8_t a = 0;
  uint8_t b = 0;
  for (size_t i = 0; i < n; i++) {
    a += data[i];
    b += a;
  }
  *ck_a = a;
  *ck_b = b;
}

// One complete frame into out[RAW_FRAME_SIZE]. AVR is little-endian, so the packed
// struct's bytes are the little-endian payload.
static size_t encode_raw_frame(const struct RawFrame *rec, uint8_t *out) {
  out[0] = 'D';
  out[1] = 'I';
  out[2] = 'Y';
  out[3] = 'd';
  out[4] = RAW_MSG_LEN;
  out[5] = RAW_MSG_ID;
  memcpy(out + 6, rec, RAW_MSG_LEN);
  fletcher8(out + 4, RAW_MSG_LEN + 2, &out[6 + RAW_MSG_LEN], &out[7 + RAW_MSG_LEN]);
  return RAW_FRAME_SIZE;
}
// END PORTABLE

#define SERIAL_BAUD 115200

// ---------------------------------------------------------------- MPU-6000 (SPI)
#define MPU6000_CHIP_SELECT_PIN 4
#define MPUREG_SMPLRT_DIV 0x19
#define MPUREG_CONFIG 0x1A
#define MPUREG_GYRO_CONFIG 0x1B
#define MPUREG_ACCEL_CONFIG 0x1C
#define MPUREG_INT_PIN_CFG 0x37
#define MPUREG_INT_ENABLE 0x38
#define MPUREG_ACCEL_XOUT_H 0x3B
#define MPUREG_USER_CTRL 0x6A
#define MPUREG_PWR_MGMT_1 0x6B
#define BIT_H_RESET 0x80
#define MPU_CLK_SEL_PLLGYROZ 0x03
#define BIT_I2C_IF_DIS 0x10
#define BITS_DLPF_CFG_20HZ 0x04
#define BITS_FS_250DPS 0x00
#define BITS_FS_8G 0x10
#define BIT_RAW_RDY_EN 0x01
#define BIT_INT_ANYRD_2CLEAR 0x10
#define MPU_SMPLRT_DIV_50HZ 19

// ---------------------------------------------------------------- HMC5883L (I2C)
#define COMPASS_ADDRESS 0x1E
#define HMC_CONFIG_A 0x00
#define HMC_CONFIG_B 0x01
#define HMC_MODE 0x02
#define HMC_DATA_X_MSB 0x03
#define HMC_STATUS 0x09
#define HMC_GAIN_1_3GA 0x20
#define HMC_SINGLE 0x01
#define HMC_AVG8_75HZ ((0x03 << 5) | (0x06 << 2))
#define HMC_NORMAL 0x00
#define HMC_POSITIVE_BIAS 0x01
#define HMC_TIMEOUT_MS 15

volatile uint8_t mpu_newdata = 0;
volatile uint32_t mpu_t_ms = 0;

static void mpu_write(uint8_t reg, uint8_t data) {
  digitalWrite(MPU6000_CHIP_SELECT_PIN, LOW);
  SPI.transfer(reg);
  SPI.transfer(data);
  digitalWrite(MPU6000_CHIP_SELECT_PIN, HIGH);
}

static void mpu_data_ready() {
  mpu_t_ms = millis();
  mpu_newdata++;
}

static void mpu_init() {
  pinMode(MPU6000_CHIP_SELECT_PIN, OUTPUT);
  digitalWrite(MPU6000_CHIP_SELECT_PIN, HIGH);
  SPI.begin();
  SPI.setClockDivider(SPI_CLOCK_DIV16);  // 1 MHz
  delay(10);
  mpu_write(MPUREG_PWR_MGMT_1, BIT_H_RESET);
  delay(100);
  mpu_write(MPUREG_PWR_MGMT_1, MPU_CLK_SEL_PLLGYROZ);
  delay(1);
  mpu_write(MPUREG_USER_CTRL, BIT_I2C_IF_DIS);
  delay(1);
  mpu_write(MPUREG_SMPLRT_DIV, MPU_SMPLRT_DIV_50HZ);
  delay(1);
  mpu_write(MPUREG_CONFIG, BITS_DLPF_CFG_20HZ);
  delay(1);
  mpu_write(MPUREG_GYRO_CONFIG, BITS_FS_250DPS);
  delay(1);
  mpu_write(MPUREG_ACCEL_CONFIG, BITS_FS_8G);
  delay(1);
  mpu_write(MPUREG_INT_ENABLE, BIT_RAW_RDY_EN);
  delay(1);
  mpu_write(MPUREG_INT_PIN_CFG, BIT_INT_ANYRD_2CLEAR);
  delay(1);
  attachInterrupt(0, mpu_data_ready, RISING);
}

// Burst read ACCEL_XOUT_H..GYRO_ZOUT_L (14 bytes, big-endian) in one transaction.
static void mpu_read(struct RawFrame *f) {
  uint8_t b[14];
  digitalWrite(MPU6000_CHIP_SELECT_PIN, LOW);
  SPI.transfer(MPUREG_ACCEL_XOUT_H | 0x80);
  for (uint8_t i = 0; i < 14; i++) b[i] = SPI.transfer(0);
  digitalWrite(MPU6000_CHIP_SELECT_PIN, HIGH);
  f->accel[0] = (int16_t)((b[0] << 8) | b[1]);
  f->accel[1] = (int16_t)((b[2] << 8) | b[3]);
  f->accel[2] = (int16_t)((b[4] << 8) | b[5]);
  f->temp = (int16_t)((b[6] << 8) | b[7]);
  f->gyro[0] = (int16_t)((b[8] << 8) | b[9]);
  f->gyro[1] = (int16_t)((b[10] << 8) | b[11]);
  f->gyro[2] = (int16_t)((b[12] << 8) | b[13]);
}

static void hmc_write(uint8_t reg, uint8_t value) {
  Wire.beginTransmission(COMPASS_ADDRESS);
  Wire.write(reg);
  Wire.write(value);
  Wire.endTransmission();
}

static uint8_t hmc_status() {
  Wire.beginTransmission(COMPASS_ADDRESS);
  Wire.write((uint8_t)HMC_STATUS);
  Wire.endTransmission();
  Wire.requestFrom(COMPASS_ADDRESS, 1);
  return Wire.available() ? Wire.read() : 0;
}

// One single measurement with the given measurement configuration (normal or positive
// bias); waits for RDY, then reads X, Z, Y and stores X, Y, Z.
static void hmc_measure(uint8_t bias, int16_t out[3]) {
  hmc_write(HMC_CONFIG_A, HMC_AVG8_75HZ | bias);
  hmc_write(HMC_MODE, HMC_SINGLE);
  uint32_t t0 = millis();
  delay(1);
  while (!(hmc_status() & 0x01) && (millis() - t0) < HMC_TIMEOUT_MS) {
  }
  Wire.beginTransmission(COMPASS_ADDRESS);
  Wire.write((uint8_t)HMC_DATA_X_MSB);
  Wire.endTransmission();
  Wire.requestFrom(COMPASS_ADDRESS, 6);
  uint8_t b[6];
  uint8_t i = 0;
  while (Wire.available() && i < 6) b[i++] = Wire.read();
  if (i == 6) {
    out[0] = (int16_t)((b[0] << 8) | b[1]);  // X
    out[2] = (int16_t)((b[2] << 8) | b[3]);  // Z (the chip sends X, Z, Y)
    out[1] = (int16_t)((b[4] << 8) | b[5]);  // Y
  }
}

static void hmc_init() {
  Wire.begin();
  hmc_write(HMC_CONFIG_B, HMC_GAIN_1_3GA);
  int16_t dummy[3];
  hmc_measure(HMC_NORMAL, dummy);  // the first reading after a gain change uses the old gain
}

static struct RawFrame frame;
static uint8_t out_buf[RAW_FRAME_SIZE];

void setup() {
  Serial.begin(SERIAL_BAUD);
  Serial.print("imupipe arduimu_raw v1: DIYd id 0x10 len 30, 50 Hz\r\n");
  memset(&frame, 0, sizeof(frame));
  mpu_init();
  hmc_init();
}

void loop() {
  if (!mpu_newdata) return;
  noInterrupts();
  frame.t_device_ms = mpu_t_ms;
  mpu_newdata = 0;
  interrupts();
  mpu_read(&frame);
  hmc_measure(HMC_NORMAL, frame.mag);
  hmc_measure(HMC_POSITIVE_BIAS, frame.mag_ref);
  size_t n = encode_raw_frame(&frame, out_buf);
  Serial.write(out_buf, n);  // write(), never print(): print(byte) sends decimal text
}
