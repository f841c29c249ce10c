# The thesis algorithm end to end on a bundled 60 s ArduIMU+ V3 recording (50 Hz, raw
# counts), printed in the thesis firmware's console format.
#
#   imupipe run examples/thesis.yaml
#
# Every constant comes from the arduimu_v3 preset (imupipe/presets/arduimu_v3.yaml).
imupipe: 1
description: ArduIMU+ V3 thesis DCM, raw CSV -> console

sources:
  imu:
    plugin: csv
    path: data/synth-a.raw.csv

stages:
  scale:                       # counts -> g, deg/s, magnetometer ratio to mag_ref, degC
    plugin: scale
    inputs: [imu]
    preset: arduimu_v3
  offset:                      # accel/mag fixed offsets, gyro = mean of the first 200 samples
    plugin: offset
    inputs: [scale]
    preset: arduimu_v3
  axis_sign:                   # magnetometer x, y flipped onto the accelerometer's axes
    plugin: axis_sign
    inputs: [offset]
    preset: arduimu_v3
  dcm_init:                    # DCM0 from the mean of the first 20 samples
    plugin: dcm_init
    inputs: [axis_sign]
    samples: 20
  propagate:                   # weighted gyro/accel/mag propagation, as the firmware does it
    plugin: propagate
    inputs: [dcm_init]
    mode: thesis
    weights: {gyro: 0.86, accel: 0.07, mag: 0.07}
  declination:                 # Bucaramanga, 7°41'38" W, applied as the firmware prints it
    plugin: declination
    inputs: [propagate]
    preset: arduimu_v3
    apply_to: dcm
  angles:                      # formula 1 -> angles, formula 2 -> angles2
    plugin: angles
    inputs: [declination]

sinks:
  screen:
    plugin: console
    inputs: [angles]
    header: true
    every: 50                  # one block per second; every: 1 prints all 2981
