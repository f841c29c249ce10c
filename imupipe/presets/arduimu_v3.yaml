# ArduIMU+ V3 thesis constants (docs/algorithm.md; spec: algorithm.md §2).
# One top-level key per stage; a stage uses  params = {**preset[stage], **explicit}.
# Stage order: scale -> offset -> axis_sign -> declination -> dcm_init -> propagate -> angles.
# Derived numbers are given as the float64 repr of the expression in the comment.
imupipe_preset: 1
name: arduimu_v3
description: >-
  ArduIMU+ V3 (MPU-6000 + HMC5883L) as configured and calibrated in the thesis
  "Calculo de la orientacion del sistema ArduIMU+ V3 mediante la implementacion de una
  matriz de direcciones coseno (DCM)" (R. H. Rodriguez Vasquez), annexes D-G.

scale:
  accel:
    lsb_per_unit: [4090, 4072, 4171]  # experimental scale, LSB per g (thesis Table 2)
    unit: g
  gyro:
    lsb_per_unit: 131                 # LSB per deg/s at +-250 deg/s
    unit: deg/s
  mag:
    # mag = gain * raw / mag_ref  (gain per axis, LSB/Gauss, thesis Table 6).
    # The HMC5883L self-test field is 1.16 Ga on X/Y and 1.08 Ga on Z; the firmware
    # multiplies z by 1.16/1.08 after the offset, folded here into gain_z and offset_z.
    gain: [1278.05, 1193.3, 1302.9377777777775]  # z = 1213.08*1.16/1.08
    ref_field: mag_ref
    ref_limits: [679.15, 1607.05]     # self-test: every mag_ref axis strictly inside
    unit: au
  temp:
    lsb_per_unit: 340                 # degC = raw/340 + 36.53 (MPU-6000)
    intercept: 36.53
    unit: degC

offset:
  # In each field's units after `scale` (g, deg/s, au).
  accel:
    value: [0.02885085574572127, -0.0036836935166994107, -0.12898585471110047]
    # = [118/4090, -15/4072, -538/4171]: the thesis offsets 118, -15, -538 LSB in g
    unit: g
  gyro:
    mean_of_first: 200                # start-up calibration, applied to every sample
  mag:
    value: [-38.5, -120.25, -76.79629629629629]  # z = -71.5*1.16/1.08
    unit: au

axis_sign:
  # imupipe's physical convention. The firmware's SENSOR_SIGN gyro -1,-1,-1 is the
  # kinematic sign, which the propagate stage applies itself (docs/algorithm.md).
  gyro: [1, 1, 1]
  accel: [1, 1, 1]
  mag: [-1, -1, 1]

declination:
  # East positive. Bucaramanga 7 41' 38" West = the firmware's 0.134283693 rad:
  degrees: -7.693888866330437         # = -0.134283693*180/pi

dcm_init:
  samples: 20

propagate:
  mode: thesis
  weights: {gyro: 0.86, accel: 0.07, mag: 0.07}
