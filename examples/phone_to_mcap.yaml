# Two phone sensor files (phyphox's CSV export: one file per sensor, each on its own
# rate) joined into one IMU stream and written as MCAP (Foxglove opens it).
#
#   imupipe run examples/phone_to_mcap.yaml
#   imupipe info examples/out/phone.mcap
#
# The rows are the accelerometer's (285.7 Hz); the gyroscope (142.9 Hz, sampled between
# the accelerometer's samples) is interpolated linearly onto them, and masked where its
# samples are more than 50 ms apart. Data: 20 s of BROAD trial 02 (CC BY 4.0), written
# the way phyphox exports (see data/phone/README.md).
imupipe: 1
description: phone accelerometer + gyroscope CSVs -> join -> MCAP

sources:
  accel:
    plugin: csv
    path: data/phone/Accelerometer.csv
    time: {column: Time (s), unit: s}
    columns:
      accel:
        columns: [Acceleration x (m/s^2), Acceleration y (m/s^2), Acceleration z (m/s^2)]
        unit: m/s^2
  gyro:
    plugin: csv
    path: data/phone/Gyroscope.csv
    time: {column: Time (s), unit: s}
    columns:
      gyro:
        columns: [Gyroscope x (rad/s), Gyroscope y (rad/s), Gyroscope z (rad/s)]
        unit: rad/s

stages:
  imu: {plugin: join, inputs: [accel, gyro], rate: accel, method: linear, max_gap: 0.05}

sinks:
  out: {plugin: mcap, inputs: [imu], path: out/phone.mcap}
