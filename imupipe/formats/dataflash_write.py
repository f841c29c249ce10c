"""Writing DataFlash logs: synthetic ArduPilot-style logs for tests and benchmarks.

The layout is ArduPilot 4.x's: FMT records first (FMT itself, UNIT, MULT, FMTU, IMU,
MAG, BARO), the UNIT and MULT tables and one FMTU per type, then the sensor records in
time order; ``IMU``, ``MAG`` and ``BARO`` number their instances in the ``I`` column.
pymavlink reads these files (the tests compare it with imupipe's reader).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imupipe.formats.dataflash import FMT_LEN, FMT_TYPE, MessageFormat

#: (type, name, format, columns, unit ids, multiplier ids)
LAYOUT = [
    (FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", "-----", "-----"),
    (174, "UNIT", "QbZ", "TimeUS,Id,Label", "s--", "F--"),
    (175, "MULT", "Qbd", "TimeUS,Id,Mult", "s--", "F--"),
    (177, "FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds", "s---", "F---"),
    (
        30,
        "IMU",
        "QBffffffIIfBBHH",
        "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
        "s#EEEooo--O--zz",
        "F-000000-----00",
    ),
    (
        31,
        "MAG",
        "QBhhhhhhhhhBI",
        "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S",
        "s#GGGGGGGGG-s",
        "F-CCCCCCCCC-F",
    ),
    (32, "BARO", "QBffcf", "TimeUS,I,Alt,Press,Temp,CRt", "s#mPOn", "F-00B0"),
]
UNITS = {"s": "s", "#": "instance", "E": "rad/s", "o": "m/s/s", "O": "degC", "G": "Gauss",
         "z": "Hz", "m": "m", "P": "Pa", "n": "m/s", "-": ""}  # fmt: skip
MULTS = {"-": 0.0, "F": 1e-6, "0": 1.0, "C": 1e-3, "B": 1e-2}


def _formats() -> dict[str, MessageFormat]:
    out = {}
    for t, name, fmt, cols, _, _ in LAYOUT:
        f = MessageFormat(t, name, 0, fmt, cols.split(","))
        f.length = f.packed_dtype().itemsize if name != "FMT" else FMT_LEN
        out[name] = f
    return out


def _records(fmt: MessageFormat, n: int) -> np.ndarray:
    rec = np.zeros(n, fmt.dtype())
    head = np.frombuffer(bytes([0xA3, 0x95, fmt.type]), "V3")[0]
    rec["_head"] = head
    return rec


def synthetic_log(
    path: Path,
    seconds: float,
    *,
    imu_hz: float = 400.0,
    imus: int = 2,
    mag_hz: float = 10.0,
    baro_hz: float = 10.0,
    seed: int = 0,
    garbage_every: int = 0,
) -> dict[str, int]:
    """Write a log of ``seconds`` with ``imus`` IMU (and as many MAG, one BARO)
    instances; ``garbage_every``: a run of stray bytes after every so many sensor
    records (DFReader and imupipe skip them). Returns the record count per type."""
    rng = np.random.default_rng(seed)
    fmts = _formats()
    parts: list[tuple[np.ndarray, np.ndarray]] = []  # (time, records) in type order

    # header: FMTs, UNIT, MULT, FMTU
    fmt_rec = _records(fmts["FMT"], len(LAYOUT))
    for i, (t, name, fmt, cols, _, _) in enumerate(LAYOUT):
        fmt_rec[i]["Type"], fmt_rec[i]["Length"] = t, fmts[name].length
        fmt_rec[i]["Name"], fmt_rec[i]["Format"] = name.encode(), fmt.encode()
        fmt_rec[i]["Columns"] = cols.encode()
    unit = _records(fmts["UNIT"], len(UNITS))
    for i, (k, label) in enumerate(UNITS.items()):
        unit[i]["Id"], unit[i]["Label"] = ord(k), label.encode()
    mult = _records(fmts["MULT"], len(MULTS))
    for i, (k, m) in enumerate(MULTS.items()):
        mult[i]["Id"], mult[i]["Mult"] = ord(k), m
    fmtu = _records(fmts["FMTU"], len(LAYOUT) - 1)
    for i, (t, _, _, _, units, mults) in enumerate(LAYOUT[1:]):
        fmtu[i]["FmtType"], fmtu[i]["UnitIds"], fmtu[i]["MultIds"] = (
            t,
            units.encode(),
            mults.encode(),
        )
    header = [fmt_rec, unit, mult, fmtu]

    def sensor(name: str, hz: float, instances: int) -> None:
        n = int(seconds * hz)
        for inst in range(instances):
            rec = _records(fmts[name], n)
            t_us = 1_000_000 + np.arange(n, dtype=np.int64) * round(1e6 / hz) + 37 * inst
            rec["TimeUS"] = t_us
            rec["I"] = inst
            if name == "IMU":
                for c in ("GyrX", "GyrY", "GyrZ"):
                    rec[c] = rng.normal(0, 0.5, n)
                for c, g in (("AccX", 0.0), ("AccY", 0.0), ("AccZ", -9.8)):
                    rec[c] = g + rng.normal(0, 0.3, n)
                rec["T"] = 40 + rng.normal(0, 0.1, n)
                rec["GHz"], rec["AHz"] = int(hz), int(hz)
            elif name == "MAG":
                for c in ("MagX", "MagY", "MagZ"):
                    rec[c] = rng.integers(-600, 600, n)
                rec["S"] = t_us // 1000
            else:
                rec["Press"] = 101325 + rng.normal(0, 5, n)
                rec["Temp"] = rng.integers(2000, 4000, n)
            parts.append((t_us, rec))

    sensor("IMU", imu_hz, imus)
    sensor("MAG", mag_hz, imus)
    sensor("BARO", baro_hz, 1)

    times = np.concatenate([t for t, _ in parts])
    lengths = np.concatenate([np.full(len(r), r.dtype.itemsize) for _, r in parts])
    order = np.argsort(times, kind="stable")
    counts = {name: 0 for name in fmts}
    extra = 0
    gaps = np.zeros(len(order), np.int64)
    if garbage_every:
        gaps[garbage_every::garbage_every] = 7
        extra = int(gaps.sum())
    sizes = lengths[order] + gaps
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    head_bytes = b"".join(h.tobytes() for h in header)
    body = np.full(int(sizes.sum()), 0x55, np.uint8)  # stray bytes are 0x55
    pos_of = np.empty(len(order), np.int64)
    pos_of[order] = starts + gaps  # stray bytes come before the record
    first = 0
    for _, rec in parts:
        k = len(rec)
        raw = rec.view(np.uint8).reshape(k, rec.dtype.itemsize)
        idx = pos_of[first : first + k, None] + np.arange(rec.dtype.itemsize)
        body[idx] = raw
        first += k
        counts[fmts_name(rec, fmts)] += k
    Path(path).write_bytes(head_bytes + body.tobytes())
    counts.update(FMT=len(fmt_rec), UNIT=len(unit), MULT=len(mult), FMTU=len(fmtu))
    counts["stray_bytes"] = extra
    return {k: v for k, v in counts.items() if v}


def fmts_name(rec: np.ndarray, fmts: dict[str, MessageFormat]) -> str:
    t = rec["_head"][0].tobytes()[2] if len(rec) else -1
    return next(name for name, f in fmts.items() if f.type == t)


__all__ = ["LAYOUT", "synthetic_log"]
