# Watch a live ArduIMU+ V3 (firmware/arduimu_raw) in Foxglove, and record it.
#
#   imupipe run examples/foxglove.yaml --set sources.imu.port=/dev/ttyUSB0
#
# then in Foxglove: Open connection -> Foxglove WebSocket -> ws://localhost:8765, and
# Layout -> Import from file -> examples/foxglove-layout.json. See docs/viewing.md.
# Without a board: `imupipe emulate examples/data/synth-a.raw.csv` prints a port path.
imupipe: 1
description: ArduIMU+ V3 live, thesis DCM -> Foxglove (and an MCAP with /tf)
sources:
  imu:
    plugin: serial
    port: /dev/ttyUSB0
    dialect: raw
stages:
  scale: {plugin: scale, inputs: [imu], preset: arduimu_v3}
  offset: {plugin: offset, inputs: [scale], preset: arduimu_v3}
  axis_sign: {plugin: axis_sign, inputs: [offset], preset: arduimu_v3}
  dcm_init: {plugin: dcm_init, inputs: [axis_sign], samples: 20}
  propagate: {plugin: propagate, inputs: [dcm_init], mode: thesis}
  declination: {plugin: declination, inputs: [propagate], preset: arduimu_v3, apply_to: dcm}
  angles: {plugin: angles, inputs: [declination]}
sinks:
  live:
    plugin: foxglove
    inputs: [imu, angles]       # raw counts from the board, calibrated values and attitude
    port: 8765                  # ws://localhost:8765
  file:
    plugin: mcap
    inputs: [angles]
    path: out/live.mcap
    transforms: true            # /tf for Foxglove's 3D panel
