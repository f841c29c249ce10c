"""Orientation accuracy on BROAD trials: thesis mode, robust mode, VQF and Madgwick.

Usage::

    python bench/accuracy.py /work/shared/data/broad [--markdown] [--estimators thesis,robust]

For every trial (``NN_name.imu.csv`` + ``NN_name.truth.csv`` in the folder; ``.gz`` also
read) and estimator, prints the BROAD error metric (RMSE in degrees of the total, heading
and inclination errors over the movement phases; see ``imupipe.evaluation.broad``) and a
mean row per estimator (the mean of the per-trial RMSEs, as BROAD averages). All
estimators use one common parameter set (their defaults), no per-trial tuning and no
declination (BROAD's north is the magnetic north the IMU sees).

Estimators:

* ``thesis``: the thesis kernel (``run_thesis``, weights 0.86/0.07/0.07 per sample, DCM0
  from 20 samples);
* ``robust``: imupipe's robust DCM mode (``run_robust``, ``RobustParams()`` defaults);
* ``vqf``: VQF 9D, online (``vqf.VQF`` defaults);
* ``madgwick``: Madgwick MARG (``ahrs``), beta 0.12 (BROAD's best common gain).

BROAD data: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD—A Benchmark for Robust
Inertial Orientation Estimation", Data 6(7), 2021, doi:10.3390/data6070072; CC BY 4.0.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from imupipe.algorithm import run_thesis
from imupipe.algorithm.robust import run_robust
from imupipe.evaluation import orientation_errors, read_broad_trial

METRICS = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")


def _thesis(tr):
    return run_thesis(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])[0]


def _robust(tr):
    return run_robust(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])[0]


def _vqf(tr):
    from imupipe.algorithm.peers import vqf_dcm

    return vqf_dcm(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])


def _madgwick(tr):
    from imupipe.algorithm.peers import madgwick_dcm

    return madgwick_dcm(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])


ESTIMATORS = {"thesis": _thesis, "robust": _robust, "vqf": _vqf, "madgwick": _madgwick}


def find_trials(folder: Path) -> list[Path]:
    prefixes = set()
    for p in sorted(folder.iterdir()):
        for suffix in (".imu.csv", ".imu.csv.gz"):
            if p.name.endswith(suffix):
                prefixes.add(p.with_name(p.name[: -len(suffix)]))
    return sorted(prefixes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="folder with BROAD trials (imupipe CSV form)")
    ap.add_argument(
        "--estimators",
        default=",".join(ESTIMATORS),
        help="comma-separated subset of: " + ", ".join(ESTIMATORS),
    )
    ap.add_argument("--markdown", action="store_true", help="print Markdown tables")
    args = ap.parse_args(argv)
    names = [e.strip() for e in args.estimators.split(",") if e.strip()]
    unknown = [e for e in names if e not in ESTIMATORS]
    if unknown:
        ap.error(f"unknown estimators: {', '.join(unknown)}")
    trials = find_trials(args.folder)
    if not trials:
        ap.error(f"no *.imu.csv trials in {args.folder}")

    results: dict[str, dict[str, dict]] = {e: {} for e in names}
    for prefix in trials:
        tr = read_broad_trial(prefix)
        for est in names:
            t0 = time.perf_counter()
            dcm = ESTIMATORS[est](tr)
            elapsed = time.perf_counter() - t0
            res = orientation_errors(dcm, tr["quat"], tr["movement"])
            res["seconds"] = elapsed
            results[est][prefix.name] = res
            print(f"  {prefix.name:40s} {est:9s} done in {elapsed:6.2f} s", file=sys.stderr)

    trial_names = [p.name for p in trials]
    if args.markdown:
        for est in names:
            print(f"\n**{est}**\n")
            print("| trial | total RMSE (°) | heading RMSE (°) | inclination RMSE (°) |")
            print("|---|---:|---:|---:|")
            for tn in trial_names:
                r = results[est][tn]
                print(f"| {tn} | " + " | ".join(f"{r[m]:.2f}" for m in METRICS) + " |")
            means = [np.mean([results[est][tn][m] for tn in trial_names]) for m in METRICS]
            print("| **mean** | " + " | ".join(f"**{v:.2f}**" for v in means) + " |")
        return 0

    cols = ("total", "heading", "incl.")
    header = f"{'trial':40s} {'estimator':9s} " + " ".join(f"{c:>8s}" for c in cols)
    header += f" {'time s':>7s}"
    print(header)
    print("-" * len(header))
    for tn in trial_names:
        for est in names:
            r = results[est][tn]
            print(
                f"{tn:40s} {est:9s} "
                + " ".join(f"{r[m]:8.3f}" for m in METRICS)
                + f" {r['seconds']:7.2f}"
            )
    print("-" * len(header))
    for est in names:
        means = [np.mean([results[est][tn][m] for tn in trial_names]) for m in METRICS]
        print(f"{'mean':40s} {est:9s} " + " ".join(f"{v:8.3f}" for v in means))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
