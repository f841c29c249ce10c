# The thesis algorithm on the bundled recording, written to CSV (orientation only).
#
#   imupipe run examples/thesis_to_csv.yaml
#   imupipe run examples/thesis_to_csv.yaml --set sinks.out.path=my.csv
imupipe: 1
description: ArduIMU+ V3 thesis DCM, raw CSV -> orientation CSV

sources:
  imu: {plugin: csv, path: data/synth-a.raw.csv}

stages:
  scale: {plugin: scale, inputs: [imu], preset: arduimu_v3}
  offset: {plugin: offset, inputs: [scale], preset: arduimu_v3}
  axis_sign: {plugin: axis_sign, inputs: [offset], preset: arduimu_v3}
  declination: {plugin: declination, inputs: [axis_sign], preset: arduimu_v3, apply_to: mag}
  dcm_init: {plugin: dcm_init, inputs: [declination]}
  propagate: {plugin: propagate, inputs: [dcm_init]}
  angles: {plugin: angles, inputs: [propagate]}

sinks:
  out:
    plugin: csv
    inputs: [angles]
    path: out/synth-a.orientation.csv
    fields: [dcm, angles, angles2]
