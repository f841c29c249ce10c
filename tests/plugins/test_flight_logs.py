"""The ``ulog`` and ``dataflash`` sources against the reference readers (pyulog, pymavlink):
every value and time stamp equal, on the bundled public logs and on synthetic ones."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from pymavlink import DFReader
from pyulog import ULog

from imupipe.formats import dataflash as df
from imupipe.formats.dataflash_write import synthetic_log
from imupipe.testing import run_yaml
from tests.conftest import DATA

LOGS = DATA / "logs"
ULG = LOGS / "sample_log_small.ulg"
BIN = LOGS / "pymavlink_test.BIN"


def pymavlink_messages(path: Path) -> dict[str, list]:
    """Every message DFReader gives, by type (its chatter about bad bytes silenced)."""
    out: dict[str, list] = {}
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        reader = DFReader.DFReader_binary(str(path))
        while (m := reader.recv_msg()) is not None:
            out.setdefault(m.get_type(), []).append(m)
    return out


def read_all(path: Path, backend: str = "auto") -> tuple[df.DataFlashLog, dict[str, np.ndarray]]:
    log = df.DataFlashLog(path, backend=backend)
    parts: dict[str, list[np.ndarray]] = {}
    for found in log.rounds(None):
        for t, offsets in found.offsets.items():
            fmt = log.formats[t]
            parts.setdefault(fmt.name, []).append(log.records(fmt, offsets))
    return log, {k: np.concatenate(v) for k, v in parts.items()}


def assert_same_as_pymavlink(path: Path, backend: str = "auto") -> dict[str, int]:
    ref = pymavlink_messages(path)
    log, got = read_all(path, backend)
    counts = {}
    for name, rec in got.items():
        fmt = log.by_name[name]
        assert len(rec) == len(ref[name]), name
        for col in fmt.columns:
            ours = df.values(fmt, rec, col)
            theirs = [getattr(m, col) for m in ref[name]]
            if ours.dtype.kind == "S":
                assert [v.split(b"\0")[0].decode("utf-8", "replace") for v in ours] == theirs
            elif fmt.format[fmt.columns.index(col)] == "a":
                assert np.array_equal(ours, np.array([list(v) for v in theirs]))
            else:
                assert np.array_equal(ours, np.array(theirs), equal_nan=True), (name, col)
        counts[name] = len(rec)
    # nothing DFReader reads is missing (FMT/FMTU/UNIT/MULT are read as metadata)
    assert set(ref) - set(got) <= {"FMT", "FMTU", "UNIT", "MULT"}
    log.close()
    return counts


# ----------------------------------------------------------------- DataFlash reader


def test_dataflash_reader_equals_pymavlink_on_the_public_log():
    counts = assert_same_as_pymavlink(BIN)
    assert counts["IMU"] == 45 and counts["IMU2"] == 45 and counts["MAG"] == 8


def test_dataflash_reader_equals_pymavlink_with_fmtu_instances_and_stray_bytes(tmp_path):
    path = tmp_path / "synthetic.bin"
    written = synthetic_log(path, 3.0, imu_hz=200, garbage_every=40)
    counts = assert_same_as_pymavlink(path)
    assert counts["IMU"] == written["IMU"] and counts["MAG"] == written["MAG"]
    log, _ = read_all(path)
    assert log.skipped == written["stray_bytes"] > 0
    assert log.by_name["MAG"].units["MagX"] == "Gauss"
    assert log.by_name["MAG"].mults["MagX"] == 1e-3


def test_dataflash_compiled_scan_equals_python_scan(tmp_path):
    path = tmp_path / "long.bin"
    synthetic_log(path, 20.0, imu_hz=400, garbage_every=997)
    _, py = read_all(path, "python")
    _, nb = read_all(path, "numba")
    assert py.keys() == nb.keys()
    for name in py:
        assert py[name].tobytes() == nb[name].tobytes()


def test_dataflash_cut_off_last_record_is_dropped(tmp_path):
    path = tmp_path / "cut.bin"
    synthetic_log(path, 1.0, imu_hz=100)
    data = path.read_bytes()
    path.write_bytes(data[:-5])
    log, got = read_all(path)
    assert log.truncated
    assert assert_same_as_pymavlink(path)["IMU"] == len(got["IMU"])


def test_not_a_dataflash_log(tmp_path):
    bad = tmp_path / "x.bin"
    bad.write_bytes(b"hello world")
    with pytest.raises(df.DataFlashError, match="not a DataFlash log"):
        df.DataFlashLog(bad)


# ----------------------------------------------------------------- dataflash source


def graph(source: str) -> str:
    return f"""
    imupipe: 1
    sources:
      log: {source}
    sinks:
      out: {{plugin: memory, inputs: [log]}}
    """


def held(t_rows: np.ndarray, t_src: np.ndarray, max_age_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the last source sample at or before each row, and whether it is fresh."""
    i = np.searchsorted(t_src, t_rows, side="right") - 1
    ok = (i >= 0) & (t_rows - t_src[np.clip(i, 0, None)] <= max_age_ns)
    return np.clip(i, 0, None), ok


@pytest.mark.parametrize("instance", [0, 1])
def test_dataflash_source_rows_are_pymavlinks_imu_messages(tmp_path, instance):
    ref = pymavlink_messages(BIN)
    imu = ref["IMU" if instance == 0 else "IMU2"]
    out = run_yaml(
        graph(f"{{plugin: dataflash, path: {BIN}, imu: {instance}, mag: {instance}}}"), tmp_path
    ).output("out")
    assert np.array_equal(out.t_ns, [m.TimeUS * 1000 for m in imu])
    acc = np.array([[m.AccX, m.AccY, m.AccZ] for m in imu])
    gyr = np.array([[m.GyrX, m.GyrY, m.GyrZ] for m in imu])
    assert np.array_equal(out["accel"], acc) and np.array_equal(out["gyro"], gyr)
    assert np.array_equal(out["temp"], [m.T for m in imu])
    # MAG (milligauss in this log, no FMTU) held onto the rows, in gauss
    mags = ref["MAG" if instance == 0 else "MAG2"]
    t_mag = np.array([m.TimeUS * 1000 for m in mags])
    i, ok = held(out.t_ns, t_mag, 500_000_000)
    want = np.array([[m.MagX / 1000.0, m.MagY / 1000.0, m.MagZ / 1000.0] for m in mags])[i]
    mask = out.mask("mag")
    assert mask is not None and np.array_equal(mask, ok) and not ok.all()
    assert np.array_equal(out["mag"][ok], want[ok])


def test_dataflash_source_new_layout_instance_field_and_baro_temp(tmp_path):
    path = tmp_path / "new.bin"
    synthetic_log(path, 2.0, imu_hz=100, imus=2)
    ref = pymavlink_messages(path)
    src = f"{{plugin: dataflash, path: {path}, imu: 1, mag: 1, temp: baro}}"
    out = run_yaml(graph(src), tmp_path).output("out")
    imu = [m for m in ref["IMU"] if m.I == 1]
    assert np.array_equal(out.t_ns, [m.TimeUS * 1000 for m in imu])
    assert np.array_equal(out["gyro"], [[m.GyrX, m.GyrY, m.GyrZ] for m in imu])
    mags = [m for m in ref["MAG"] if m.I == 1]
    i, ok = held(out.t_ns, np.array([m.TimeUS * 1000 for m in mags]), 500_000_000)
    # FMTU: MagX in Gauss with multiplier C (1e-3): DFReader's value / (1 / 1e-3)
    want = np.array([[m.MagX / (1 / 1e-3), m.MagY / (1 / 1e-3), m.MagZ / (1 / 1e-3)] for m in mags])
    assert np.array_equal(out["mag"][ok], want[i][ok])
    baro = ref["BARO"]
    i, ok = held(out.t_ns, np.array([m.TimeUS * 1000 for m in baro]), 500_000_000)
    # Temp is format 'c' (centi-degrees): DFReader divides by 100 itself; MULT is not applied twice
    assert np.array_equal(out["temp"][ok], np.array([m.Temp for m in baro])[i][ok])
    assert out["temp"][ok].min() >= 20 and out["temp"][ok].max() <= 40


def test_dataflash_source_missing_instance_is_a_located_error(tmp_path):
    from imupipe.errors import GraphError

    with pytest.raises(GraphError, match="no IMU instance 5"):
        run_yaml(graph(f"{{plugin: dataflash, path: {BIN}, imu: 5}}"), tmp_path)


# ----------------------------------------------------------------- ulog source


def pyulog_topic(name: str, instance: int = 0) -> dict[str, np.ndarray]:
    u = ULog(str(ULG))
    return next(d.data for d in u.data_list if d.name == name and d.multi_id == instance)


def test_ulog_sensor_combined_rows_equal_pyulog(tmp_path):
    sc = pyulog_topic("sensor_combined")
    out = run_yaml(graph(f"{{plugin: ulog, path: {ULG}}}"), tmp_path).output("out")
    assert np.array_equal(out.t_ns, sc["timestamp"].astype(np.int64) * 1000)
    gyro = np.stack([sc[f"gyro_rad[{i}]"] for i in range(3)], axis=1).astype(np.float64)
    accel = np.stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1)
    assert np.array_equal(out["gyro"], gyro)
    assert np.array_equal(out["accel"], accel.astype(np.float64))
    # vehicle_magnetometer, held onto the rows
    vm = pyulog_topic("vehicle_magnetometer")
    t_mag = vm["timestamp"].astype(np.int64) * 1000
    i, ok = held(out.t_ns, t_mag, 500_000_000)
    mag = np.stack([vm[f"magnetometer_ga[{k}]"] for k in range(3)], axis=1).astype(np.float64)
    m = out.mask("mag")
    assert np.array_equal(ok, np.ones(len(ok), bool) if m is None else m)
    assert np.array_equal(out["mag"][ok], mag[i][ok])
    # temp: sensor_accel 0's temperature (timestamp_sample), held up to temp_max_age
    sa = pyulog_topic("sensor_accel")
    i, ok = held(out.t_ns, sa["timestamp_sample"].astype(np.int64) * 1000, 5_000_000_000)
    assert np.array_equal(out["temp"][ok], sa["temperature"].astype(np.float64)[i][ok])


@pytest.mark.parametrize("instance", [0, 2])
def test_ulog_vehicle_imu_instance_deltas_over_dt(tmp_path, instance):
    vi = pyulog_topic("vehicle_imu", instance)
    src = f"{{plugin: ulog, path: {ULG}, imu_topic: vehicle_imu, instance: {instance}, temp: none}}"
    out = run_yaml(graph(src), tmp_path).output("out")
    assert np.array_equal(out.t_ns, vi["timestamp_sample"].astype(np.int64) * 1000)
    da = np.stack([vi[f"delta_angle[{i}]"] for i in range(3)], axis=1).astype(np.float64)
    dv = np.stack([vi[f"delta_velocity[{i}]"] for i in range(3)], axis=1).astype(np.float64)
    dta = vi["delta_angle_dt"].astype(np.float64) * 1e-6
    dtv = vi["delta_velocity_dt"].astype(np.float64) * 1e-6
    assert np.array_equal(out["gyro"], da / dta[:, None])
    assert np.array_equal(out["accel"], dv / dtv[:, None])
    assert "temp" not in out.columns


def test_ulog_raw_sensor_topics_and_sensor_mag(tmp_path):
    src = (
        f"{{plugin: ulog, path: {ULG}, imu_topic: sensor, instance: 1, "
        "mag_topic: sensor_mag, mag_instance: 1, temp: baro, max_age: 10}"
    )
    out = run_yaml(graph(src), tmp_path).output("out")
    sg = pyulog_topic("sensor_gyro", 1)
    assert np.array_equal(out.t_ns, sg["timestamp_sample"].astype(np.int64) * 1000)
    assert np.array_equal(out["gyro"], np.stack([sg[k] for k in "xyz"], axis=1).astype(float))
    sm = pyulog_topic("sensor_mag", 1)
    i, ok = held(out.t_ns, sm["timestamp_sample"].astype(np.int64) * 1000, 10_000_000_000)
    assert ok.any()
    want = np.stack([sm[k] for k in "xyz"], axis=1).astype(float)[i]
    assert np.array_equal(out["mag"][ok], want[ok])
    sb = pyulog_topic("sensor_baro", 0)
    i, ok = held(out.t_ns, sb["timestamp_sample"].astype(np.int64) * 1000, 5_000_000_000)
    assert np.array_equal(out["temp"][ok], sb["temperature"].astype(float)[i][ok])


def test_ulog_bad_file_is_a_located_error(tmp_path):
    from imupipe.errors import GraphError

    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"not a ulog at all")
    with pytest.raises(GraphError, match="not a ULog file"):
        run_yaml(graph(f"{{plugin: ulog, path: {bad}}}"), tmp_path)
    with pytest.raises(GraphError, match="no vehicle_imu instance 7"):
        run_yaml(
            graph(f"{{plugin: ulog, path: {ULG}, imu_topic: vehicle_imu, instance: 7}}"), tmp_path
        )


def test_ulog_old_sensor_combined_carries_mag_and_baro_temp(tmp_path):
    # PX4 < 1.9 (pyulog's sample.ulg): magnetometer_ga (and baro_temp_celcius) on the rows
    old = LOGS / "sample.ulg"
    sc = next(d.data for d in ULog(str(old)).data_list if d.name == "sensor_combined")
    out = run_yaml(graph(f"{{plugin: ulog, path: {old}}}"), tmp_path).output("out")
    assert np.array_equal(out.t_ns, sc["timestamp"].astype(np.int64) * 1000)
    mag = np.stack([sc[f"magnetometer_ga[{i}]"] for i in range(3)], axis=1).astype(np.float64)
    mag_ok = sc["magnetometer_timestamp_relative"] != 2147483647
    m = out.mask("mag")
    assert np.array_equal(np.ones(len(out), bool) if m is None else m, mag_ok)
    assert np.array_equal(out["mag"][mag_ok], mag[mag_ok])
    # its baro_timestamp_relative is invalid on every row (no baro logged): no temp field
    assert (sc["baro_timestamp_relative"] == 2147483647).all()
    assert "temp" not in out.columns
