"""The thesis algorithm as a user would write it by hand: per sample, pure Python.

Reads a raw ArduIMU+ V3 CSV (LSB counts, the columns of examples/data/synth-a.raw.csv)
with the csv module, scales, subtracts the offsets (gyro: mean of the first 200
samples), aligns the axis signs, applies the declination to the magnetometer, forms the
initial DCM from the first 20 samples, propagates it (weights 0.86/0.07/0.07), extracts
both angle formulas and writes the orientation CSV that ``examples/thesis_to_csv.yaml``
writes (same header, same cells). It is the benchmark's per-sample baseline
(bench/README.md); ``python bench/run.py`` checks that it gives imupipe's numbers.

    python bench/baseline_pure_python.py IN.raw.csv OUT.csv [--limit N]
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from itertools import islice

# the arduimu_v3 preset (imupipe/presets/arduimu_v3.yaml)
ACC_LSB = (4090.0, 4072.0, 4171.0)
ACC_OFF = (118 / 4090, -15 / 4072, -538 / 4171)
GYRO_LSB = 131.0
MAG_GAIN = (1278.05, 1193.3, 1302.9377777777775)
MAG_OFF = (-38.5, -120.25, -76.79629629629629)
MAG_SIGN = (-1.0, -1.0, 1.0)
DECLINATION_DEG = -7.693888866330437
GYRO_SAMPLES = 200
INIT_SAMPLES = 20
SG, SA, SM = 0.86, 0.07, 0.07

R2D = 180.0 / math.pi
D2R = math.pi / 180.0

HEADER = ["t_ns"]
HEADER += [f"dcm_{r}{c} [1]" for r in range(3) for c in range(3)]
HEADER += [f"angles_{a} [deg]" for a in ("roll", "pitch", "yaw")]
HEADER += [f"angles2_{a} [deg]" for a in ("roll", "pitch", "yaw")]


def normalise(x, y, z):
    s = 1.0 / math.sqrt(x * x + y * y + z * z)
    return s * x, s * y, s * z


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def calibrate(row):
    """One raw row -> (t_ns, gyro deg/s without offset, accel g, mag au)."""
    t = int(row[0])
    acc = tuple(int(row[1 + i]) / ACC_LSB[i] - ACC_OFF[i] for i in range(3))
    gyro = tuple(int(row[4 + i]) / GYRO_LSB for i in range(3))
    mag = tuple(
        ((MAG_GAIN[i] * int(row[7 + i])) / int(row[10 + i]) - MAG_OFF[i]) * MAG_SIGN[i]
        for i in range(3)
    )
    return t, gyro, acc, mag


def declinate(mag, acc, c, s):
    """Rotate ``mag`` right-handedly about up (normalised accel) by the declination."""
    # (x0·y0 + x2·y2) + x1·y1: the summation order of numpy's einsum, which imupipe's
    # declination stage uses; any other order differs in the last bit now and then.
    n2 = (acc[0] * acc[0] + acc[2] * acc[2]) + acc[1] * acc[1]
    r = math.sqrt(n2)
    k = (acc[0] / r, acc[1] / r, acc[2] / r)
    kxv = cross(k, mag)
    kdv = (k[0] * mag[0] + k[2] * mag[2]) + k[1] * mag[1]
    return tuple(mag[i] * c + kxv[i] * s + k[i] * kdv * (1.0 - c) for i in range(3))


def initial_dcm(ta, tm):
    k = normalise(*ta)
    m = normalise(*tm)
    e = -1.0 * (k[0] * m[0] + k[1] * m[1] + k[2] * m[2])
    i = normalise(m[0] + e * k[0], m[1] + e * k[1], m[2] + e * k[2])
    j = normalise(*cross(k, i))
    return i, j, k


def step(i0, k0, dt, gyro, acc, mag, wg, wa, wm):
    """One weighted propagation step (annex F ``get_new_values``); returns I2, J2, K2."""
    k1 = normalise(*acc)
    u = tuple(k1[c] + -1.0 * k0[c] for c in range(3))
    da = tuple(R2D * v for v in cross(k0, u))
    mn = normalise(*mag)
    e = -1.0 * (k1[0] * mn[0] + k1[1] * mn[1] + k1[2] * mn[2])
    i1 = normalise(*(mn[c] + e * k1[c] for c in range(3)))
    u = tuple(i1[c] + -1.0 * i0[c] for c in range(3))
    dm = tuple(R2D * v for v in cross(i0, u))
    dg = tuple(dt * -g for g in gyro)
    th = tuple(D2R * (wm * dm[c] + (wg * dg[c] + wa * da[c])) for c in range(3))
    tk = cross(th, k0)
    ti = cross(th, i0)
    k2 = normalise(*(k0[c] + tk[c] for c in range(3)))
    i2 = normalise(*(i0[c] + ti[c] for c in range(3)))
    j2 = normalise(*cross(k2, i2))
    return i2, j2, k2


def angles(i, j, k):
    """Formula 1 and formula 2 (roll, pitch, yaw in degrees) of DCM = [I J K]."""
    d = (i[0], j[0], k[0], i[1], j[1], k[1], i[2], j[2], k[2])  # row-major
    pitch = math.asin(min(1.0, max(-1.0, d[2])))
    roll = math.atan2(-d[5], d[8])
    yaw = math.atan2(-d[1], d[0])
    f1 = (roll * R2D, pitch * R2D, yaw * R2D)
    lam = math.atan2(d[7] - d[3], d[4] + d[6])
    sig = math.atan2(d[7] + d[3], d[4] - d[6])
    roll = (sig + lam) / 2
    pitch = math.atan2(d[2], math.cos(roll) * d[8] - math.sin(roll) * d[5])
    yaw = (sig - lam) / 2
    return d, f1, (roll * R2D, pitch * R2D, yaw * R2D)


def run(in_path: str, out_path: str, limit: int | None = None) -> int:
    total = SG + SA + SM
    wg, wa, wm = SG / total, SA / total, SM / total
    delta = math.radians(DECLINATION_DEG)
    c, s = math.cos(delta), math.sin(delta)
    with open(in_path, newline="") as fin, open(out_path, "w", newline="") as fout:
        reader = csv.reader(fin)
        writer = csv.writer(fout, lineterminator="\n")
        next(reader)
        writer.writerow(HEADER)
        rows = islice(reader, limit) if limit is not None else reader
        # gyro start-up offset: the mean of the first 200 samples, applied to all
        first = [calibrate(r) for r in islice(rows, GYRO_SAMPLES)]
        sums = [0.0, 0.0, 0.0]
        for _, g, _, _ in first:
            for a in range(3):
                sums[a] = sums[a] + g[a]
        goff = [v / len(first) for v in sums]
        ta = [0.0, 0.0, 0.0]
        tm = [0.0, 0.0, 0.0]
        i0 = k0 = None
        prev_t = 0
        n = 0

        def samples():
            yield from first
            for r in rows:
                yield calibrate(r)

        empty = [""] * 15
        for t, g, acc, mag in samples():
            gyro = tuple(g[a] - goff[a] for a in range(3))
            mag = declinate(mag, acc, c, s)
            n += 1
            if i0 is None:
                for a in range(3):
                    ta[a] = acc[a] + ta[a]
                    tm[a] = mag[a] + tm[a]
                if n < INIT_SAMPLES:
                    writer.writerow([t, *empty])
                    continue
                i0, j0, k0 = initial_dcm(ta, tm)
            else:
                dt = (t - prev_t) / 1e9
                i0, j0, k0 = step(i0, k0, dt, gyro, acc, mag, wg, wa, wm)
            prev_t = t
            d, f1, f2 = angles(i0, j0, k0)
            writer.writerow([t, *d, *f1, *f2])
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--limit", type=int, default=None, help="only the first N samples")
    args = ap.parse_args(argv)
    n = run(args.input, args.output, args.limit)
    print(f"{n} samples", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
