# Thesis mode, robust mode, VQF and Madgwick side by side on real data with optical ground
# truth (a 60 s excerpt of BROAD trial 02, bundled with the tests), scored with BROAD's
# metric. Needs the estimators extra:  pip install -e '.[estimators]'
#
#   imupipe run examples/compare_estimators.yaml
#
# For a full BROAD trial:
#   imupipe run examples/compare_estimators.yaml \
#     --set sources.imu.path=02_undisturbed_slow_rotation_B.imu.csv \
#     --set sources.truth.path=02_undisturbed_slow_rotation_B.truth.csv
imupipe: 1
description: Orientation estimators compared against BROAD ground truth

sources:
  imu:                         # accel [m/s^2], gyro [rad/s], mag [uT], 285.7 Hz
    plugin: csv
    path: ../tests/data/broad/02_undisturbed_slow_rotation_B.60s.imu.csv.gz
  truth:                       # ENU quaternions (w, x, y, z) and the movement mask
    plugin: csv
    path: ../tests/data/broad/02_undisturbed_slow_rotation_B.60s.truth.csv.gz
    time: {column: t_ns, unit: ns}
    columns:
      quat_enu: {columns: [q_w, q_x, q_y, q_z], unit: "1"}
      movement: {columns: [movement], unit: "1"}

stages:
  init: {plugin: dcm_init, inputs: [imu]}
  thesis: {plugin: propagate, inputs: [init], mode: thesis}
  robust: {plugin: propagate, inputs: [init], mode: robust}
  vqf: {plugin: vqf, inputs: [imu]}
  madgwick: {plugin: madgwick, inputs: [imu], beta: 0.12}

sinks:
  score:
    plugin: evaluate
    inputs: [truth, thesis, robust, vqf, madgwick]
    truth: truth
    path: out/compare_estimators.json
