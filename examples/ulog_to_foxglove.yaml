# A PX4 flight log (ULog) -> robust DCM orientation -> MCAP for Foxglove: /imu/data
# (accel, gyro and the orientation), /imu/mag, /imu/temperature, /imupipe/attitude.
#
#   imupipe run examples/ulog_to_foxglove.yaml
#   imupipe run examples/ulog_to_foxglove.yaml --set sources.log.path=my_flight.ulg
#
# The log is pyulog's public sample (BSD-3-Clause, data/px4/README.md):
# sensor_combined at about 200 Hz, vehicle_magnetometer held onto its rows.
imupipe: 1
description: PX4 ULog -> robust orientation -> MCAP (Foxglove)

sources:
  log: {plugin: ulog, path: data/px4/sample_log_small.ulg, imu_topic: sensor_combined}

stages:
  init: {plugin: dcm_init, inputs: [log]}
  dcm: {plugin: propagate, inputs: [init], mode: robust}
  angles: {plugin: angles, inputs: [dcm]}

sinks:
  out: {plugin: mcap, inputs: [angles], path: out/ulog_orientation.mcap}
