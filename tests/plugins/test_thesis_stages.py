"""Issue #3 acceptance: the seven stages reproduce the thesis reference vectors.

Everything runs through real graphs (YAML → build → executor), with the csv source
reading the bundled raw recording, exactly as a user's ``imupipe run`` does.
"""

from __future__ import annotations

import numpy as np
import pytest

from imupipe.errors import GraphError, NodeError
from imupipe.pipeline.batch import Batch
from imupipe.testing import build_yaml, run_yaml
from tests.conftest import DATA

VEC = DATA / "vectors"
DCM_TOL, ANGLE_TOL = 1e-9, 1e-7

CHAIN = """
imupipe: 1
sources: {{imu: {{plugin: csv, path: {raw}}}}}
stages:
  scale: {{plugin: scale, inputs: [imu], preset: arduimu_v3}}
  offset: {{plugin: offset, inputs: [scale], preset: arduimu_v3}}
  axis_sign: {{plugin: axis_sign, inputs: [offset], preset: arduimu_v3}}
{before}  dcm_init: {{plugin: dcm_init, inputs: [{init_in}], samples: 20}}
  propagate: {{plugin: propagate, inputs: [dcm_init], mode: thesis}}
{after}  angles: {{plugin: angles, inputs: [{angles_in}]}}
sinks:
  out: {{plugin: memory, inputs: [angles]}}
"""


def chain(decl: str | None = None, raw=VEC / "synth-a.raw.csv") -> str:
    before = after = ""
    init_in, angles_in = "axis_sign", "propagate"
    if decl == "mag":
        before = "  declination: {plugin: declination, inputs: [axis_sign], preset: arduimu_v3, apply_to: mag}\n"
        init_in = "declination"
    elif decl in ("dcm", "world"):
        after = f"  declination: {{plugin: declination, inputs: [propagate], preset: arduimu_v3, apply_to: {decl}}}\n"
        angles_in = "declination"
    return CHAIN.format(raw=raw, before=before, after=after, init_in=init_in, angles_in=angles_in)


def read_reference(name: str) -> dict[str, np.ndarray]:
    data = np.loadtxt(VEC / name, delimiter=",", skiprows=1)
    return {
        "t_ns": data[:, 0].astype(np.int64),
        "dcm": data[:, 1:10].reshape(-1, 3, 3),
        "angles": data[:, 10:13],
        "angles2": data[:, 13:16],
    }


def oriented(out: Batch) -> Batch:
    return out.take(out.mask("dcm"))


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("thesis")


@pytest.mark.parametrize("backend", ["numba", "python"])
def test_seven_stages_reproduce_expected(tmp, backend):
    res = run_yaml(chain(), tmp, overrides=[f"stages.propagate.backend={backend}"], batch_size=777)
    got, ref = oriented(res.output("out")), read_reference("synth-a.expected.csv")
    np.testing.assert_array_equal(got.t_ns, ref["t_ns"])
    assert np.abs(got["dcm"] - ref["dcm"]).max() < DCM_TOL
    assert np.abs(got["angles"] - ref["angles"]).max() < ANGLE_TOL
    assert np.abs(got["angles2"] - ref["angles2"]).max() < ANGLE_TOL
    # the first 19 samples carry no orientation
    assert (~res.output("out").mask("dcm")[:19]).all()


def test_declination_apply_to_dcm_reproduces_expected_decl(tmp):
    got = oriented(run_yaml(chain("dcm"), tmp).output("out"))
    ref = read_reference("synth-a.expected-decl.csv")
    np.testing.assert_array_equal(got.t_ns, ref["t_ns"])
    assert np.abs(got["dcm"] - ref["dcm"]).max() < DCM_TOL
    assert np.abs(got["angles"] - ref["angles"]).max() < ANGLE_TOL
    assert np.abs(got["angles2"] - ref["angles2"]).max() < ANGLE_TOL


def test_declination_apply_to_world_rotates_the_dcm_to_true_north(tmp):
    got = oriented(run_yaml(chain("world"), tmp).output("out"))
    ref = read_reference("synth-a.expected-decl.csv")
    assert np.abs(got["angles"] - ref["angles"]).max() < ANGLE_TOL  # formula 1 identical
    assert np.abs(got["dcm"][:, :, 2] - ref["dcm"][:, :, 2]).max() < DCM_TOL  # K untouched
    assert np.abs(got["dcm"][:, :, 0] - ref["dcm"][:, :, 0]).max() > 0.05  # I rotated


def test_declination_apply_to_mag_stays_within_a_tenth_of_a_degree(tmp):
    got = oriented(run_yaml(chain("mag"), tmp).output("out"))
    ref = read_reference("synth-a.expected-decl.csv")
    dyaw = (got["angles"][:, 2] - ref["angles"][:, 2] + 180) % 360 - 180
    assert np.abs(dyaw).max() < 0.1


def test_formula1_rmse_against_truth_is_under_half_a_degree(tmp):
    got = oriented(run_yaml(chain("dcm"), tmp).output("out"))
    truth = np.loadtxt(VEC / "synth-a.truth.csv", delimiter=",", skiprows=1)
    t = truth[:, 0].astype(np.int64)
    idx = np.searchsorted(t, got.t_ns)
    assert (t[idx] == got.t_ns).all()
    err = got["angles"] - truth[idx, 1:4]
    err[:, 2] = (err[:, 2] + 180) % 360 - 180
    rmse = np.sqrt((err**2).mean(axis=0))
    print(f"formula-1 RMSE vs truth (roll, pitch, yaw) = {rmse.round(4).tolist()} deg")
    assert (rmse < 0.5).all(), rmse


def test_console_reproduces_the_thesis_print_format_byte_for_byte(tmp):
    text = chain("dcm").replace(
        "out: {plugin: memory, inputs: [angles]}",
        "out: {plugin: console, inputs: [angles], header: false, path: console.txt}",
    )
    run_yaml(text, tmp)
    want = (VEC / "synth-a.console.txt").read_bytes()
    got = (tmp / "console.txt").read_bytes()
    assert got[: len(want)] == want
    assert got.count(b"Formula 1:") == 2981


def test_console_header_and_every(tmp):
    text = chain("dcm").replace(
        "out: {plugin: memory, inputs: [angles]}",
        "out: {plugin: console, inputs: [angles], every: 100, path: c2.txt}",
    )
    run_yaml(text, tmp)
    got = (tmp / "c2.txt").read_bytes()
    assert got.startswith(
        b"Inicio del programa\r\nInicializacion del MPU6000:\r\n    3-Axis Gyroscope: ok!\n"
        b"Inicializacion del HMC5883L:\r\n    3-Axis Magnetometer: ok!\n\t\r\n|0.7911727935\t"
    )
    assert got.count(b"Formula 1:") == 30  # blocks 1, 101, ..., 2901


def write_raw(path, t, accel, gyro, mag, mag_ref=(1250, 1150, 1185), temp=-1883):
    n = len(t)
    cols = [
        "t_ns",
        *[f"{f}_{a} [lsb]" for f in ("accel", "gyro", "mag", "mag_ref") for a in "xyz"],
        "temp [lsb]",
    ]
    rows = [",".join(cols)]
    for i in range(n):
        vals = [t[i], *accel[i], *gyro[i], *mag[i], *mag_ref, temp]
        rows.append(",".join(str(int(v)) for v in vals))
    path.write_text("\n".join(rows) + "\n")


def steady(n: int, start: int = 0, period: int = 20_000_000):
    t = start + np.arange(n) * period
    accel = np.tile([118, -15, 4171 - 538], (n, 1))
    gyro = np.tile([-23, 14, 36], (n, 1))
    mag = np.tile([-300, -300, -240], (n, 1))
    return t, accel, gyro, mag


PHYSICAL = """
imupipe: 1
sources: {imu: {plugin: csv, path: phys.csv}}
stages:
  dcm_init: {plugin: dcm_init, inputs: [imu]}
  propagate: {plugin: propagate, inputs: [dcm_init]}
  angles: {plugin: angles, inputs: [propagate]}
sinks:
  out: {plugin: memory, inputs: [angles]}
"""


def test_free_fall_dead_magnetometer_and_bad_time_steps_never_put_nan_in_the_dcm(tmp):
    n = 600
    t = np.arange(n, dtype=np.int64) * 20_000_000
    accel = np.tile([0.0, 0.0, 1.0], (n, 1))
    gyro = np.tile([1.0, -2.0, 3.0], (n, 1))
    mag = np.tile([0.3, 0.0, -0.4], (n, 1))
    accel[300:305] = 0.0  # free fall
    accel[305] = np.nan
    mag[320:325] = 0.0  # dead magnetometer
    mag[325] = np.nan
    t[400] = t[399]  # dt = 0
    t[410] = t[409] - 5  # dt < 0
    t[450:] += 2_000_000_000  # a 2 s gap
    from imupipe.formats.csv_codec import format_rows, header_line
    from imupipe.pipeline.schema import Field, Schema

    schema = Schema(
        (Field("accel", (3,), "g"), Field("gyro", (3,), "deg/s"), Field("mag", (3,), "au"))
    )
    batch = Batch(t, {"accel": accel, "gyro": gyro, "mag": mag})
    (tmp / "phys.csv").write_bytes(header_line(schema).encode() + format_rows(batch, schema))
    res = run_yaml(PHYSICAL, tmp, name="phys.yaml")
    out = oriented(res.output("out"))
    assert len(out) == n - 19
    assert np.isfinite(out["dcm"]).all() and np.isfinite(out["angles"]).all()
    stats = res.report.node_stats["propagate"]
    assert stats["bad_accel"] == 6 and stats["bad_mag"] == 6
    assert stats["non_positive_dt"] == 2 and stats["gaps"] == 1


def test_too_few_samples_for_the_gyro_offset_is_a_clear_error(tmp):
    write_raw(tmp / "short.csv", *steady(150))
    with pytest.raises(NodeError) as info:
        run_yaml(chain(raw=tmp / "short.csv"), tmp)
    assert info.value.node_id == "offset"
    assert "ended after 150 samples" in str(info.value) and "first 200" in str(info.value)


def test_too_few_samples_for_the_init_window_is_a_clear_error(tmp):
    write_raw(tmp / "short.csv", *steady(250))
    text = chain(raw=tmp / "short.csv").replace("samples: 20", "samples: 300")
    with pytest.raises(NodeError) as info:
        run_yaml(text, tmp)
    assert info.value.node_id == "dcm_init" and "300-sample init window" in str(info.value)


def test_mag_ref_out_of_limits_warns_and_the_header_says_error(tmp, caplog):
    write_raw(tmp / "ref.csv", *steady(400), mag_ref=(1250, 1150, 1700))
    text = chain(raw=tmp / "ref.csv").replace(
        "out: {plugin: memory, inputs: [angles]}",
        "out: {plugin: console, inputs: [angles], path: c3.txt}",
    )
    res = run_yaml(text, tmp)
    assert "self-test limits" in caplog.text
    assert res.report.node_stats["scale"]["mag_ref_out_of_limits"] == 400
    assert b"    3-Axis Magnetometer: Error\t\r\n" in (tmp / "c3.txt").read_bytes()


def test_wrong_order_is_refused_at_build_time(tmp):
    with pytest.raises(GraphError) as info:
        build_yaml(
            chain().replace(
                "offset: {plugin: offset, inputs: [scale]", "offset: {plugin: offset, inputs: [imu]"
            ),
            tmp,
        )
    msg = str(info.value)
    assert (
        "stage 'offset'" in msg
        and "'imu'" in msg
        and "needs field 'accel' in g" in msg
        and "lsb" in msg
    )
    with pytest.raises(GraphError) as info:
        build_yaml(
            chain().replace(
                "propagate: {plugin: propagate, inputs: [dcm_init]",
                "propagate: {plugin: propagate, inputs: [imu]",
            ),
            tmp,
        )
    assert "stage 'propagate'" in str(info.value) and "needs field 'gyro' in deg/s or rad/s" in str(
        info.value
    )


def test_explicit_keys_override_the_preset(tmp):
    text = chain().replace(
        "{plugin: scale, inputs: [imu], preset: arduimu_v3}",
        "{plugin: scale, inputs: [imu], preset: arduimu_v3, gyro: {lsb_per_unit: 16.4, unit: deg/s}}",
    )
    g = build_yaml(text, tmp)
    assert g.nodes["scale"].params.gyro.lsb_per_unit == 16.4
    assert g.nodes["scale"].params.accel.lsb_per_unit == [4090, 4072, 4171]
