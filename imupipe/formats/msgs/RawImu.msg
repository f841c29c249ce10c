# imupipe_msgs/RawImu: one lossless raw sample of the ArduIMU+ V3 sensors.
#
# All sensor values are raw ADC/register readings (lsb), exactly as the device
# reported them; no calibration, scaling or axis alignment has been applied.
# header.stamp is the sample time (imupipe t_ns).

std_msgs/Header header

# accelerometer, x y z (lsb)
int16[3] accel
# gyroscope, x y z (lsb)
int16[3] gyro
# magnetometer, x y z (lsb)
int16[3] mag
# magnetometer self-test reference reading, x y z (lsb)
int16[3] mag_ref
# temperature (lsb)
int16 temp
# device clock (ms, wraps at 2^32)
uint32 device_time_ms
