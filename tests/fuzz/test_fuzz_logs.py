"""MCAP and bag corruption (docs/reliability.md, "Corrupt logs"): seeded bit flips and
cuts of real files imupipe wrote; ``convert`` to CSV, in process.

Promises checked: never a traceback; exit 0 only with every value equal to the
original's (a row or a cell may be missing, never altered) and any loss named in a
warning; a cut file gives a clean prefix with a warning; ``--strict`` gives exit 1 and
no output for any loss; nothing is left at the final name or as a temporary file after
a failure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from imupipe.cli.app import app
from tests.fuzz.conftest import read_rows, rng, seeds

runner = CliRunner()


def convert(src: Path, dst: Path, *extra: str):
    result = runner.invoke(app, ["convert", str(src), str(dst), "-q", *extra])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output
    return result


@pytest.fixture(scope="module")
def truth(imu_logs, tmp_path_factory):
    folder = tmp_path_factory.mktemp("truth")
    out = {}
    for name, path in imu_logs.items():
        r = convert(path, folder / f"{name}.csv")
        assert r.exit_code == 0, r.output
        out[name] = read_rows(folder / f"{name}.csv")
    return out


def no_leftovers(folder: Path) -> bool:
    return not list(folder.glob(".*.part"))


def check_values(rows: np.ndarray, ref: np.ndarray) -> tuple[bool, bool]:
    """(every present value equals the reference row of the same t_ns, anything lost)"""
    idx = np.searchsorted(ref[:, 0], rows[:, 0])
    assert (idx < len(ref)).all() and (ref[idx, 0] == rows[:, 0]).all(), "a new time stamp"
    same = (rows == ref[idx]) | np.isnan(rows)
    lost = len(rows) < len(ref) or bool(np.isnan(rows).any() & ~np.isnan(ref[idx]).any())
    return bool(same.all()), lost


def flip(data: bytes, r) -> bytes:
    d = bytearray(data)
    for _ in range(r.choice((1, 1, 1, 2, 8))):
        pos = r.randrange(8, len(d))
        d[pos] ^= 1 << r.randrange(8)
    return bytes(d)


@pytest.mark.parametrize("name", ["zstd.mcap", "none.mcap", "lz4.mcap"])
@pytest.mark.parametrize("seed", seeds())
def test_mcap_bit_flips_never_alter_a_value(imu_logs, truth, tmp_path, name, seed):
    r = rng(seed, f"flip:{name}")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(flip(imu_logs[name].read_bytes(), r))
    out = tmp_path / "out.csv"
    res = convert(bad, out)
    if res.exit_code == 0:
        same, lost = check_values(read_rows(out), truth[name])
        assert same, f"seed {seed}: exit 0 with an altered value\n{res.output}"
        if lost:
            assert "WARNING" in res.output, f"seed {seed}: data lost without a warning"
    else:
        assert res.exit_code in (1, 2), res.output
        assert not out.exists()
    assert no_leftovers(tmp_path)
    strict = tmp_path / "strict.csv"
    res2 = convert(bad, strict, "--strict")
    if res2.exit_code == 0:
        assert np.array_equal(read_rows(strict), truth[name], equal_nan=True), res2.output
    else:
        assert res2.exit_code in (1, 2) and not strict.exists(), res2.output
    assert no_leftovers(tmp_path)


@pytest.mark.parametrize("name", ["zstd.mcap", "log.bag"])
@pytest.mark.parametrize("seed", seeds())
def test_a_cut_log_gives_a_clean_prefix_and_says_so(imu_logs, truth, tmp_path, name, seed):
    """#12 item 7: how many messages were recovered and where the file ends; no row mixes
    a newer sample with an older value of another field."""
    r = rng(seed, f"cut:{name}")
    data = imu_logs[name].read_bytes()
    cut = tmp_path / f"cut{Path(name).suffix}"
    cut.write_bytes(data[: r.randrange(len(data) // 10, len(data) - 1)])
    out = tmp_path / "out.csv"
    res = convert(cut, out)
    if res.exit_code == 0:
        rows = read_rows(out)
        ref = truth[name]
        assert np.array_equal(rows, ref[: len(rows)], equal_nan=True), f"seed {seed}"
        assert "truncated" in res.output or "cut short" in res.output, res.output
        assert "recovered" in res.output
        if name.endswith(".bag"):
            assert "no checksums" in res.output  # ROS 1 bags have no CRC: said
    else:
        assert res.exit_code in (1, 2) and not out.exists(), res.output
    res2 = convert(cut, tmp_path / "strict.csv", "--strict")
    assert res2.exit_code != 0 and not (tmp_path / "strict.csv").exists()
    assert no_leftovers(tmp_path)


@pytest.mark.parametrize("seed", seeds())
def test_bag_bit_flips_give_a_message_not_a_traceback(imu_logs, tmp_path, seed):
    r = rng(seed, "flip:bag")
    bad = tmp_path / "bad.bag"
    bad.write_bytes(flip(imu_logs["log.bag"].read_bytes(), r))
    res = convert(bad, tmp_path / "out.csv")
    assert res.exit_code in (0, 1, 2), res.output
    assert no_leftovers(tmp_path)


def test_a_lost_mag_chunk_masks_mag_instead_of_carrying_it_over(imu_logs, truth, tmp_path):
    """A damaged chunk of one topic: its field is missing in the rows after the loss (until
    the next message of that topic), never the value from before the loss."""
    from mcap.reader import make_reader

    path = imu_logs["none.mcap"]
    data = bytearray(path.read_bytes())
    with path.open("rb") as f:  # the reference reader: which chunk holds only /imu/mag
        summary = make_reader(f).get_summary()
    mag = next(c.id for c in summary.channels.values() if c.topic == "/imu/mag")
    chunks = [
        c for c in summary.chunk_indexes if set(c.message_index_offsets) == {mag}
    ]
    target = chunks[len(chunks) // 2]
    target = (target.chunk_start_offset, target.chunk_length)
    data[target[0] + 9 + 32 + 4 + 8 + 100] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    res = convert(bad, tmp_path / "out.csv")
    assert res.exit_code == 0, res.output
    assert "/imu/mag lost over log times" in res.output, res.output[-600:]
    rows = read_rows(tmp_path / "out.csv")
    ref = truth["none.mcap"]
    same, lost = check_values(rows, ref)
    assert same and lost
    mag = rows[:, -3:]
    assert np.isnan(mag).all(axis=1).sum() >= 50  # the lost stretch is masked, not filled
