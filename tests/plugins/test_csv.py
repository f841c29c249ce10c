"""The csv source and sink: exact round trips, foreign CSVs, bad rows, atomic output."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from imupipe.errors import DataError, GraphError, NodeError
from imupipe.formats.csv_codec import format_rows, header_line
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.schema import Field, Schema
from imupipe.testing import build_yaml, run_yaml
from tests.conftest import DATA

PASS = """
imupipe: 1
sources: {{imu: {{plugin: csv, path: {src}}}}}
sinks: {{out: {{plugin: csv, inputs: [imu], path: {dst}{extra}}}}}
"""


def passthrough(tmp_path, src, dst="out.csv", extra="", batch_size=4096):
    run_yaml(PASS.format(src=src, dst=dst, extra=extra), tmp_path, batch_size=batch_size)
    return tmp_path / dst


RAW_HEADER = (
    "t_ns,accel_x [lsb],accel_y [lsb],accel_z [lsb],temp [lsb],gyro_x [lsb],gyro_y [lsb],"
    "gyro_z [lsb],mag_x [lsb],mag_y [lsb],mag_z [lsb]\n"
)


def test_canonical_raw_csv_is_byte_identical(tmp_path):
    rng = np.random.default_rng(1)
    rows = [
        ",".join(
            map(
                str,
                [
                    1_700_000_000_000_000_000 + i * 20_000_000,
                    *rng.integers(-32768, 32768, 10).tolist(),
                ],
            )
        )
        for i in range(5000)
    ]
    src = tmp_path / "raw.csv"
    src.write_text(RAW_HEADER + "\n".join(rows) + "\n")
    out = passthrough(tmp_path, "raw.csv", batch_size=333)
    assert out.read_bytes() == src.read_bytes()


def test_canonical_float_csv_with_gaps_nan_and_exponents_is_byte_identical(tmp_path):
    header = (
        "t_ns,dcm_00 [1],dcm_01 [1],dcm_02 [1],dcm_10 [1],dcm_11 [1],dcm_12 [1],"
        "dcm_20 [1],dcm_21 [1],dcm_22 [1],angles_roll [deg],angles_pitch [deg],"
        "angles_yaw [deg],temp [degC]\n"
    )
    rng = np.random.default_rng(2)
    lines = []
    for i in range(3000):
        if i < 19:
            lines.append(f"{i}," + "," * 12 + repr(float(rng.normal())))
            continue
        vals = rng.normal(size=13) * 10.0 ** rng.integers(-8, 20, 13)
        cells = [repr(float(v)) for v in vals]
        if i % 97 == 0:
            cells[3] = "nan"
        if i % 101 == 0:
            cells[5] = "inf"
        if i % 103 == 0:
            cells[7] = "-0.0"
        lines.append(f"{i}," + ",".join(cells))
    src = tmp_path / "att.csv"
    src.write_text(header + "\n".join(lines) + "\n")
    out = passthrough(tmp_path, "att.csv", batch_size=256)
    assert out.read_bytes() == src.read_bytes()


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    floats=hnp.arrays(
        np.float64, st.tuples(st.integers(1, 40), st.just(3)), elements=finite_or_not
    ),
    ints=hnp.arrays(np.int64, st.just(3), elements=st.integers(-(2**62), 2**62)),
    missing=st.lists(st.booleans(), min_size=1, max_size=40),
)
def test_property_round_trip_is_exact(tmp_path, floats, ints, missing):
    n = floats.shape[0]
    present = np.array((missing * n)[:n])
    t = np.arange(n, dtype=np.int64) * 7 - 3
    batch = Batch(
        t,
        {"gyro": floats, "count": np.full(n, ints[0]), "mag_ref": np.tile(ints, (n, 1))},
        {"gyro": present},
    )
    schema = Schema(
        (
            Field("gyro", (3,), "rad/s"),
            Field("count", (), "1", np.dtype(np.int64)),
            Field("mag_ref", (3,), "lsb", np.dtype(np.int64)),
        )
    )
    src = tmp_path / "h.csv"
    src.write_bytes(header_line(schema).encode() + format_rows(batch, schema))
    out = passthrough(tmp_path, "h.csv", "h2.csv", batch_size=7)
    assert out.read_bytes() == src.read_bytes()
    # and the values read back bit for bit
    res = run_yaml(
        "imupipe: 1\nsources: {imu: {plugin: csv, path: h.csv}}\n"
        "sinks: {out: {plugin: memory, inputs: [imu]}}\n",
        tmp_path,
    )
    got = res.output("out")
    np.testing.assert_array_equal(got.t_ns, t)
    m = got.mask("gyro")
    m = np.ones(n, bool) if m is None else m
    np.testing.assert_array_equal(m, present)
    got_g, want_g = got["gyro"][present], floats[present]
    assert np.array_equal(got_g, want_g, equal_nan=True)
    finite = ~np.isnan(want_g)
    np.testing.assert_array_equal(got_g[finite].view(np.int64), want_g[finite].view(np.int64))
    np.testing.assert_array_equal(got["mag_ref"], np.tile(ints, (n, 1)))


FUSION = f"""
imupipe: 1
sources:
  imu:
    plugin: csv
    path: {DATA / "sensor_data.csv"}
    time: {{column: "Time (s)", unit: s}}
    columns:
      gyro: {{columns: ["Gyroscope X (deg/s)", "Gyroscope Y (deg/s)", "Gyroscope Z (deg/s)"], unit: deg/s}}
      accel: {{columns: ["Accelerometer X (g)", "Accelerometer Y (g)", "Accelerometer Z (g)"], unit: g}}
      mag: {{columns: ["Magnetometer X (uT)", "Magnetometer Y (uT)", "Magnetometer Z (uT)"], unit: uT}}
sinks:
  out: {{plugin: memory, inputs: [imu]}}
"""


def test_foreign_csv_through_a_column_map(tmp_path):
    res = run_yaml(FUSION, tmp_path)
    out = res.output("out")
    schema = res.graph.schemas["imu"]
    assert [(f.name, f.unit) for f in schema] == [("gyro", "deg/s"), ("accel", "g"), ("mag", "uT")]
    assert len(out) == 13514
    assert out.t_ns[0] == 0 and out.t_ns[1] == 10_078_907
    np.testing.assert_array_equal(out["gyro"][0], [0.01644619, -0.1517251, 0.1080897])
    np.testing.assert_array_equal(out["accel"][0], [0.001015204, -0.02045836, 0.9970807])
    np.testing.assert_array_equal(out["mag"][0], [15.3017, 0.4328527, -41.06483])
    assert (np.diff(out.t_ns) > 0).all()


def test_foreign_csv_unknown_column_did_you_mean(tmp_path):
    with pytest.raises(GraphError) as info:
        build_yaml(FUSION.replace('"Gyroscope X (deg/s)"', '"Gyroscope X (deg/sec)"'), tmp_path)
    (d,) = info.value.diagnostics
    assert "no column 'Gyroscope X (deg/sec)'" in d.message and "did you mean" in d.message


def test_foreign_csv_without_a_map_says_how(tmp_path):
    with pytest.raises(GraphError) as info:
        build_yaml(PASS.format(src=DATA / "sensor_data.csv", dst="o.csv", extra=""), tmp_path)
    assert "column map" in str(info.value) and "'Time (s)'" in str(info.value)


@pytest.mark.parametrize(
    ("bad_line", "message"),
    [
        ("3,1,2", "expected 11 columns, got 3"),
        ("3,1,2,x,4,5,6,7,8,9,10", "column 4 (accel_z [lsb]) is not a number: 'x'"),
    ],
)
def test_bad_rows_name_file_and_line(tmp_path, bad_line, message):
    good = ",".join(["1"] * 11)
    (tmp_path / "bad.csv").write_text(RAW_HEADER + "\n".join([good] * 6 + [bad_line, good]) + "\n")
    with pytest.raises(NodeError) as info:
        passthrough(tmp_path, "bad.csv", batch_size=4)
    assert f"bad.csv:8: {message}" in str(info.value)
    assert info.value.node_id == "imu"


def test_truncated_last_line_keeps_every_complete_row(tmp_path, caplog):
    good = [",".join([str(i)] + ["1"] * 10) for i in range(10)]
    (tmp_path / "cut.csv").write_text(RAW_HEADER + "\n".join(good) + "\n10,1,1,1,")
    out = passthrough(tmp_path, "cut.csv", batch_size=4)
    assert out.read_text() == RAW_HEADER + "\n".join(good) + "\n"
    assert "incomplete" in caplog.text


def test_sink_refuses_to_overwrite_the_graph_input(tmp_path):
    (tmp_path / "in.csv").write_text(RAW_HEADER + ",".join(["1"] * 11) + "\n")
    with pytest.raises(GraphError) as info:
        build_yaml(PASS.format(src="in.csv", dst="./in.csv", extra=""), tmp_path)
    assert "refusing to overwrite" in str(info.value)
    assert (tmp_path / "in.csv").read_text().count("\n") == 2


def test_sink_is_atomic_and_takes_fields(tmp_path):
    (tmp_path / "in.csv").write_text(RAW_HEADER + ",".join(["1"] * 11) + "\n")
    (tmp_path / "out.csv").write_text("old\n")
    graph = build_yaml(
        PASS.format(src="in.csv", dst="out.csv", extra=", fields: [gyro, temp]"), tmp_path
    )
    sink = graph.sinks()["out"]
    sink.open()
    sink.write(
        Batch(
            np.array([5]),
            {
                "gyro": np.array([[1, 2, 3]]),
                "temp": np.array([4]),
                "accel": np.zeros((1, 3), int),
                "mag": np.zeros((1, 3), int),
            },
        ),
        "imu",
    )
    assert (tmp_path / "out.csv").read_text() == "old\n"  # untouched until close
    sink.close()
    assert (tmp_path / "out.csv").read_text() == (
        "t_ns,gyro_x [lsb],gyro_y [lsb],gyro_z [lsb],temp [lsb]\n5,1,2,3,4\n"
    )
    assert not list(tmp_path.glob(".*.part"))


def test_sink_unknown_field(tmp_path):
    (tmp_path / "in.csv").write_text(RAW_HEADER + ",".join(["1"] * 11) + "\n")
    with pytest.raises(GraphError) as info:
        build_yaml(PASS.format(src="in.csv", dst="o.csv", extra=", fields: [gyro, dcm]"), tmp_path)
    assert "['dcm'] are not in its input" in str(info.value)


def test_relative_paths_resolve_against_the_graph_folder(tmp_path, monkeypatch):
    sub = tmp_path / "g"
    sub.mkdir()
    (sub / "in.csv").write_text(RAW_HEADER + ",".join(["1"] * 11) + "\n")
    monkeypatch.chdir(tmp_path)
    passthrough(sub, "in.csv", "o.csv")
    assert (sub / "o.csv").exists() and not (tmp_path / "o.csv").exists()


def test_data_error_type():
    assert issubclass(DataError, Exception)


def test_gzip_compressed_csv_reads_like_the_plain_file(tmp_path):
    import gzip

    plain = (DATA / "vectors" / "synth-a.raw.csv").read_bytes()
    (tmp_path / "raw.csv.gz").write_bytes(gzip.compress(plain))
    out = passthrough(tmp_path, "raw.csv.gz", "back.csv", batch_size=500)
    assert out.read_bytes() == plain


@pytest.mark.parametrize("backend", ["numba", "python"])
def test_sink_writes_the_same_bytes_with_either_formatter(tmp_path, monkeypatch, backend):
    """Long streams format with the compiled kernel on the writer thread, short ones with
    orjson: the file is the same either way (and the same as its canonical input)."""
    pytest.importorskip("numba")
    import imupipe.plugins.csvfile as csvfile

    monkeypatch.setattr(csvfile, "auto_backend", lambda *a, **k: backend)
    rng = np.random.default_rng(3)
    n = 5000
    floats = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-8, 20, (n, 3))
    floats[::97] = np.nan
    floats[::89, 1] = -np.inf
    present = rng.random(n) > 0.05
    batch = Batch(
        np.arange(n, dtype=np.int64) * 20_000_000,
        {"gyro": floats, "temp": rng.integers(-(2**40), 2**40, n)},
        {"gyro": present},
    )
    schema = Schema((Field("gyro", (3,), "rad/s"), Field("temp", (), "lsb", np.dtype(np.int64))))
    src = tmp_path / "in.csv"
    src.write_bytes(header_line(schema).encode() + format_rows(batch, schema))
    threads = []
    render = csvfile.RowBlock.render

    def spy(self, out=None):
        threads.append(threading.current_thread())
        return render(self, out)

    monkeypatch.setattr(csvfile.RowBlock, "render", spy)
    out = passthrough(tmp_path, "in.csv", batch_size=333)
    assert out.read_bytes() == src.read_bytes()
    if backend == "numba":  # formatted by the kernel, on the writer thread mostly
        assert len(threads) == -(-n // 333)
        assert any(t is not threading.main_thread() for t in threads)
    else:
        assert threads == []


def test_a_formatting_error_on_the_writer_thread_reaches_commit(tmp_path):
    from imupipe.plugins.csvfile import AtomicFile

    def broken():
        raise ValueError("cannot format")

    out = AtomicFile(tmp_path / "o.csv")
    out.write(b"header\n")
    out.write(broken)
    with pytest.raises(ValueError, match="cannot format"):
        out.commit()
    assert not (tmp_path / "o.csv").exists()
    # what was written before the failure is kept (a full disk must not lose a recording)
    (kept,) = tmp_path.glob(".o.csv.*.part")
    assert kept == out.tmp and kept.read_bytes() == b"header\n"


def test_when_the_writer_is_behind_the_caller_formats_in_order(tmp_path):
    """When BEHIND_CHUNKS chunks wait for the writer thread, the next chunk is formatted
    by the caller (both cores format), and the file still gets every chunk in order."""
    import threading

    from imupipe.plugins.csvfile import AtomicFile

    started, release = threading.Event(), threading.Event()
    where: dict[int, threading.Thread] = {}

    def first():
        started.set()
        release.wait()  # the writer thread is busy until the caller formats chunk `last`
        return b"0\n"

    last = AtomicFile.BEHIND_CHUNKS + 1

    def chunk(i):
        def make():
            where[i] = threading.current_thread()
            if i == last:
                release.set()
            return f"{i}\n".encode()

        return make

    out = AtomicFile(tmp_path / "o.csv")
    out.write(first)
    started.wait()
    for i in range(1, last + 1):
        out.write(chunk(i))
    out.commit()
    assert (tmp_path / "o.csv").read_bytes() == b"".join(f"{i}\n".encode() for i in range(last + 1))
    assert where[last] is threading.main_thread()
    assert all(where[i] is not threading.main_thread() for i in range(1, last))


def test_the_writer_puts_the_file_on_disk_as_it_goes(tmp_path, monkeypatch):
    """A long output is fdatasynced while it is written (imupipe.outputs.WriteBehind),
    so the fsync before the rename has little left; the bytes are the same."""
    import os

    from imupipe import outputs
    from imupipe.plugins.csvfile import AtomicFile

    synced = []
    real = os.fdatasync
    monkeypatch.setattr(
        os, "fdatasync", lambda fd: (synced.append(os.fstat(fd).st_size), real(fd))[1]
    )
    monkeypatch.setattr(outputs, "SYNC_BYTES", 100)
    out = AtomicFile(tmp_path / "o.csv")
    for _ in range(5):
        out.write(b"x" * 60)
    out.commit()
    assert (tmp_path / "o.csv").read_bytes() == b"x" * 300
    assert out.behind.syncs == len(synced) >= 1
    assert all(size >= 120 for size in synced)  # the first after 100 bytes or more


def test_read_ahead_keeps_order_raises_in_place_and_stops_when_closed():
    import threading

    from imupipe.plugins.csvfile import read_ahead

    assert list(read_ahead(iter(range(50)))) == list(range(50))

    def failing():
        yield 1
        yield 2
        raise ValueError("bad block")

    got = []
    with pytest.raises(ValueError, match="bad block"):
        for x in read_ahead(failing()):
            got.append(x)
    assert got == [1, 2]

    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    before = threading.active_count()
    it = read_ahead(endless(), depth=2)
    assert next(it) == 0
    it.close()  # an error downstream: the thread stops, at most a few items ahead
    assert threading.active_count() == before
    assert len(produced) <= 5


def test_read_ahead_with_two_workers_keeps_order_and_raises_in_place():
    """``work`` on two threads: results in input order, whichever thread ends first; an
    exception of ``work`` surfaces at its item, after the items before it; closing stops
    the feeder and both workers."""
    import threading

    from imupipe.plugins.csvfile import read_ahead

    release = threading.Event()

    def work(i):
        if i == 0:
            release.wait()  # item 0 ends after item 1: the order must still hold
        if i == 1:
            release.set()
        return i * i

    assert list(read_ahead(iter(range(40)), work=work, workers=2)) == [i * i for i in range(40)]

    def fails_at_5(i):
        if i == 5:
            raise ValueError("bad block 5")
        return i

    got = []
    with pytest.raises(ValueError, match="bad block 5"):
        for x in read_ahead(iter(range(40)), work=fails_at_5, workers=2):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]

    before = threading.active_count()
    it = read_ahead(iter(range(10**9)), depth=2, work=lambda i: i, workers=2)
    assert next(it) == 0
    it.close()
    assert threading.active_count() == before


def test_parse_workers_follow_the_cores_this_process_may_use(monkeypatch):
    import os

    from imupipe.plugins import csvfile

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert csvfile.parse_workers() == 1  # e.g. taskset -c 0: no second parser
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert csvfile.parse_workers() == 2


@pytest.mark.parametrize("bad_row", [None, 30_000, 69_999])
def test_a_long_raw_csv_through_the_read_ahead_path(tmp_path, monkeypatch, bad_row):
    """The compiled parser on the read-ahead thread: same bytes as the input, and a bad
    cell anywhere is the same one-line error with its line number."""
    pytest.importorskip("numba")
    import imupipe.plugins.csvfile as csvfile

    monkeypatch.setattr(csvfile, "auto_backend", lambda *a, **k: "numba")
    rng = np.random.default_rng(5)
    n = 70_000  # several 1 MB blocks
    rows = rng.integers(-30000, 30000, (n, 10))
    lines = [f"{i * 20_000_000}," + ",".join(map(str, r)) for i, r in enumerate(rows)]
    if bad_row is not None:
        lines[bad_row] = lines[bad_row].replace(",", ",x", 1)
    src = tmp_path / "in.csv"
    src.write_text(RAW_HEADER + "\n".join(lines) + "\n")
    if bad_row is None:
        assert passthrough(tmp_path, "in.csv").read_bytes() == src.read_bytes()
        return
    from imupipe.errors import NodeError

    with pytest.raises(NodeError) as info:
        passthrough(tmp_path, "in.csv")
    assert f"in.csv:{bad_row + 2}:" in str(info.value)


def test_the_sink_reuses_a_buffer_only_after_its_bytes_are_written(tmp_path):
    """AtomicFile hands a written chunk's buffer back (``recycle``); the pool gives it out
    again; the file holds every chunk's own bytes."""
    from imupipe.plugins.csvfile import AtomicFile, BufferPool

    pool = BufferPool(keep=2)
    out = AtomicFile(tmp_path / "o.csv", recycle=pool.give)
    seen = []

    def chunk(i):
        def make():
            buf = pool.take(4)
            seen.append(id(buf))
            buf[:4] = np.frombuffer(f"{i:03d}\n".encode(), np.uint8)
            return memoryview(buf)[:4]

        return make

    for i in range(50):
        out.write(chunk(i))
    out.commit()
    assert (tmp_path / "o.csv").read_text() == "".join(f"{i:03d}\n" for i in range(50))
    assert len(set(seen)) < 50  # buffers came back and were used again
    assert pool.take(10**6).size == 10**6  # too small a spare: a new buffer
