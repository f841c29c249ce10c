# Record a live ArduIMU+ V3 running firmware/arduimu_raw to a canonical CSV.
#
#   imupipe run examples/serial_to_csv.yaml --set sources.imu.port=/dev/ttyUSB0
#
# Without a board: `imupipe emulate examples/data/synth-a.raw.csv` prints a port
# path; pass it with --set sources.imu.port=PATH. Ctrl-C ends the recording cleanly.
imupipe: 1
description: serial raw -> csv
sources:
  imu:
    plugin: serial
    port: /dev/ttyUSB0      # device path or pyserial URL
    dialect: raw            # firmware/arduimu_raw; 115200 baud by default
    timeout: 5              # fail (exit 1) after 5 s without a valid frame
    reconnect: true         # unplugging the board is not the end of the run
    # count: 3000           # stop after 3000 samples (60 s at 50 Hz)
    # duration: 60          # or after 60 s
sinks:
  out:
    plugin: csv
    inputs: [imu]
    path: out/serial-raw.csv  # relative to this file's folder
