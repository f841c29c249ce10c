# Column map of examples/data/fusion-sensor_data.csv (the csv source's time: and columns:),
# for `imupipe convert --columns` and `imupipe info --columns`.
time: {column: "Time (s)", unit: s}
columns:
  gyro:
    columns: ["Gyroscope X (deg/s)", "Gyroscope Y (deg/s)", "Gyroscope Z (deg/s)"]
    unit: deg/s
  accel:
    columns: ["Accelerometer X (g)", "Accelerometer Y (g)", "Accelerometer Z (g)"]
    unit: g
  mag:
    columns: ["Magnetometer X (uT)", "Magnetometer Y (uT)", "Magnetometer Z (uT)"]
    unit: uT
