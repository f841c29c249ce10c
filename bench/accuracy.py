"""Orientation accuracy on BROAD trials: thesis, robust (9D and 6D), VQF and Madgwick,
per trial, mean, worst trial and leave-one-out mean.

Usage::

    nice python bench/accuracy.py /work/shared/data/broad [--markdown] [--loo]
        [--estimators thesis,robust,vqf,madgwick,robust6d,vqf6d] [--cache /tmp/broad-npz]

For every trial (``NN_name.imu.csv`` + ``NN_name.truth.csv`` in the folder; ``.gz`` also
read) and estimator, prints the BROAD error metric (RMSE in degrees of the total, heading
and inclination errors over the movement phases; see ``imupipe.evaluation.broad``), then
per estimator the mean over trials (as BROAD averages), the worst trial, and the
leave-one-out (LOO) mean. All estimators run with one parameter set (their defaults): no
per-trial tuning, no declination (BROAD's north is the magnetic north the IMU sees). The
6D rows are scored on the inclination (their heading is free).

Leave-one-out (``--loo``, robust only): for each trial, the grid point of :data:`GRID`
with the lowest mean total RMSE on the *other* trials is chosen and scored on the left-out
trial; the LOO mean is the mean of those scores. It estimates what the way the defaults
were chosen gives on trials it never saw. If it is close to the mean with the defaults,
the defaults are not fitted to individual trials. The peers are not tuned here, so their
LOO mean is their mean.

Estimators:

* ``thesis``: the thesis kernel (``run_thesis``, weights 0.86/0.07/0.07, DCM0 from 20
  samples);
* ``robust``: imupipe's robust DCM mode (``run_robust``, ``RobustParams()`` defaults);
  ``robust6d``: the same without the magnetometer;
* ``vqf``: VQF 9D, online (``vqf.VQF`` defaults); ``vqf6d``: VQF 6D;
* ``madgwick``: Madgwick MARG (``ahrs``), beta 0.12 (BROAD's best common gain).

BROAD data: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD—A Benchmark for Robust
Inertial Orientation Estimation", Data 6(7), 2021, doi:10.3390/data6070072; CC BY 4.0.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from imupipe.algorithm import run_thesis
from imupipe.algorithm.robust import RobustParams, run_robust
from imupipe.evaluation import orientation_errors, read_broad_trial

METRICS = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")

#: The leave-one-out grid for the robust mode: the two time constants that set how much
#: the accelerometer and the magnetometer are trusted against the gyro, and the motion
#: bias estimate on or off. Everything else keeps VQF's published defaults.
GRID = {
    "tau_acc_s": (2.0, 3.0, 4.5),
    "tau_mag_s": (9.0, 20.0, 30.0, 45.0),
    "bias_tau_s": (None, 100.0, 300.0),
}

#: The leave-one-out grid for robust 6D (scored on the inclination): the accelerometer
#: time constant and the motion bias estimate (off, VQF's 100 s, 300 s), the two settings
#: that act without a magnetometer.
GRID_6D = {
    "tau_acc_s": (2.0, 3.0, 4.5),
    "bias_tau_s": (None, 100.0, 300.0),
}


def _thesis(tr):
    return run_thesis(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])[0]


def _robust(tr, params=None):
    return run_robust(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"], params)[0]


def _robust6d(tr, params=None):
    return run_robust(tr["t_ns"], tr["gyro"], tr["accel"], None, params)[0]


def _vqf(tr):
    from imupipe.algorithm.peers import vqf_dcm

    return vqf_dcm(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])


def _vqf6d(tr):
    from imupipe.algorithm.peers import vqf_dcm

    return vqf_dcm(tr["t_ns"], tr["gyro"], tr["accel"], None)


def _madgwick(tr):
    from imupipe.algorithm.peers import madgwick_dcm

    return madgwick_dcm(tr["t_ns"], tr["gyro"], tr["accel"], tr["mag"])


ESTIMATORS = {
    "thesis": _thesis,
    "robust": _robust,
    "vqf": _vqf,
    "madgwick": _madgwick,
    "robust6d": _robust6d,
    "vqf6d": _vqf6d,
}
SIX_D = {"robust6d", "vqf6d"}
TUNED = {"robust", "robust6d"}  # the estimators whose defaults were chosen on these trials
DEFAULT_ESTIMATORS = "thesis,robust,vqf,madgwick,robust6d,vqf6d"


def find_trials(folder: Path) -> list[Path]:
    prefixes = set()
    for p in sorted(folder.iterdir()):
        for suffix in (".imu.csv", ".imu.csv.gz"):
            if p.name.endswith(suffix):
                prefixes.add(p.with_name(p.name[: -len(suffix)]))
    return sorted(prefixes)


def load_trial(prefix: Path, cache: Path | None) -> dict[str, np.ndarray]:
    """The trial's arrays, from ``cache`` (``.npz``) when it holds them."""
    if cache is None:
        return read_broad_trial(prefix)
    path = cache / f"{prefix.name}.npz"
    if path.exists() and path.stat().st_mtime >= _mtime(prefix):
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    tr = read_broad_trial(prefix)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, **tr)
    return tr


def _mtime(prefix: Path) -> float:
    files = [p for p in prefix.parent.iterdir() if p.name.startswith(prefix.name + ".")]
    return max(p.stat().st_mtime for p in files)


def score(dcm, tr) -> dict:
    return orientation_errors(dcm, tr["quat"], tr["movement"])


def grid_points(grid: dict | None = None) -> list[dict]:
    grid = GRID if grid is None else grid
    keys = list(grid)
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*grid.values())]


def _params6d(point: dict) -> RobustParams:
    """A 6D grid point as parameters (its names are the 6D defaults' fields)."""
    names = {"bias_tau_s": "bias_tau_6d_s", "tau_acc_s": "tau_acc_s"}
    return RobustParams(**{names[k]: v for k, v in point.items()})


def leave_one_out(trials: list[dict], names: list[str], *, six_d: bool = False) -> dict:
    """Robust-mode LOO over :data:`GRID` (total RMSE), or with ``six_d`` robust 6D over
    :data:`GRID_6D` (inclination RMSE): per left-out trial, the point chosen on the
    others and its score there; also the point the whole set would choose."""
    table = []  # [point][trial] RMSE
    points = grid_points(GRID_6D if six_d else GRID)
    label = "6D grid" if six_d else "grid"
    for k, point in enumerate(points):
        if six_d:
            params = _params6d(point)
            row = [score(_robust6d(tr, params), tr)["inclination_rmse_deg"] for tr in trials]
        else:
            params = RobustParams(**point)
            row = [score(_robust(tr, params), tr)["total_rmse_deg"] for tr in trials]
        table.append(row)
        print(f"  {label} {k + 1}/{len(points)} {point}: mean {np.mean(row):.4f}",
              file=sys.stderr)  # fmt: skip
    t = np.array(table)
    chosen, held_out = {}, {}
    for i, name in enumerate(names):
        others = np.delete(t, i, axis=1).mean(axis=1)
        j = int(np.argmin(others))
        chosen[name] = points[j]
        held_out[name] = float(t[j, i])
    best_all = points[int(np.argmin(t.mean(axis=1)))]
    return {"chosen": chosen, "held_out": held_out, "best_all": best_all, "table": t,
            "points": points}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="folder with BROAD trials (imupipe CSV form)")
    ap.add_argument("--estimators", default=DEFAULT_ESTIMATORS,
                    help="comma-separated subset of: " + ", ".join(ESTIMATORS))  # fmt: skip
    ap.add_argument("--markdown", action="store_true", help="print Markdown tables")
    ap.add_argument("--loo", action="store_true",
                    help=f"leave-one-out over the robust grid ({len(grid_points())} points)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder to keep the parsed trials in (.npz), for repeated runs")
    args = ap.parse_args(argv)
    names = [e.strip() for e in args.estimators.split(",") if e.strip()]
    unknown = [e for e in names if e not in ESTIMATORS]
    if unknown:
        ap.error(f"unknown estimators: {', '.join(unknown)}")
    prefixes = find_trials(args.folder)
    if not prefixes:
        ap.error(f"no *.imu.csv trials in {args.folder}")

    trial_names = [p.name for p in prefixes]
    trials = [load_trial(p, args.cache) for p in prefixes]
    results: dict[str, dict[str, dict]] = {e: {} for e in names}
    for name, tr in zip(trial_names, trials, strict=True):
        for est in names:
            t0 = time.perf_counter()
            res = score(ESTIMATORS[est](tr), tr)
            res["seconds"] = time.perf_counter() - t0
            results[est][name] = res
            print(f"  {name:40s} {est:9s} done in {res['seconds']:6.2f} s", file=sys.stderr)
    loo = {}
    if args.loo and "robust" in names:
        loo["robust"] = leave_one_out(trials, trial_names)
    if args.loo and "robust6d" in names:
        loo["robust6d"] = leave_one_out(trials, trial_names, six_d=True)
    (_markdown if args.markdown else _text)(names, trial_names, results, loo)
    return 0


def _key_metric(est: str) -> str:
    return "inclination_rmse_deg" if est in SIX_D else "total_rmse_deg"


def _summary(est, trial_names, results, loo):
    vals = [results[est][tn][_key_metric(est)] for tn in trial_names]
    worst = int(np.argmax(vals))
    loo_mean = None
    if est in loo:
        loo_mean = float(np.mean([loo[est]["held_out"][tn] for tn in trial_names]))
    elif est not in TUNED:
        loo_mean = float(np.mean(vals))  # not tuned on these trials
    return float(np.mean(vals)), trial_names[worst][:2], vals[worst], loo_mean


def _short(tn: str) -> str:
    return tn.split("_", 1)[0] + " " + tn.split("_", 1)[1].replace("_", " ")


def _markdown(names, trial_names, results, loo):
    nine = [e for e in names if e not in SIX_D]
    six = [e for e in names if e in SIX_D]
    for group, label in ((nine, "total RMSE (°)"), (six, "inclination RMSE (°), 6D")):
        if not group:
            continue
        # 6D: robust and VQF are a few 1e-5 apart: more digits (mean and LOO mean: two more)
        pr = 3 if group is six else 2
        print("\n| trial | " + " | ".join(group) + " |")
        print("|---|" + "---:|" * len(group))
        for tn in trial_names:
            cells = [f"{results[e][tn][_key_metric(e)]:.{pr}f}" for e in group]
            print(f"| {_short(tn)} | " + " | ".join(cells) + " |")
        sums = {e: _summary(e, trial_names, results, loo) for e in group}
        print("| **mean** | " + " | ".join(f"**{sums[e][0]:.{pr + 2}f}**" for e in group)
              + " |")  # fmt: skip
        print("| worst trial | " + " | ".join(f"{sums[e][2]:.{pr}f} ({sums[e][1]})" for e in group)
              + " |")  # fmt: skip
        cells = ["—" if sums[e][3] is None else f"{sums[e][3]:.{pr + 2}f}" for e in group]
        print("| leave-one-out mean | " + " | ".join(cells) + " |")
        print(f"\n({label})")
    if nine:
        print("\n| trial | " + " | ".join(f"{e} heading | {e} incl." for e in nine) + " |")
        print("|---|" + "---:|" * (2 * len(nine)))
        for tn in trial_names:
            cells = []
            for e in nine:
                r = results[e][tn]
                cells += [f"{r['heading_rmse_deg']:.2f}", f"{r['inclination_rmse_deg']:.2f}"]
            print(f"| {_short(tn)} | " + " | ".join(cells) + " |")
    if loo:
        _print_loo(trial_names, loo, markdown=True)


def _print_loo(trial_names, loos, *, markdown: bool):
    for est, loo in loos.items():
        what = "robust 6D, inclination RMSE" if est == "robust6d" else "robust, total RMSE"
        print(f"\nleave-one-out, {what}:")
        if markdown:
            print("\n| left out | chosen on the other trials | score on the left-out trial |")
            print("|---|---|---:|")
        for tn in trial_names:
            c = loo["chosen"][tn]
            point = ", ".join(f"{k}={v}" for k, v in c.items())
            if markdown:
                print(f"| {_short(tn)} | {point} | {loo['held_out'][tn]:.2f} |")
            else:
                print(f"LOO {tn:40s} {point:55s} {loo['held_out'][tn]:8.3f}")
        best = ", ".join(f"{k}={v}" for k, v in loo["best_all"].items())
        print(f"\nchosen on all {len(trial_names)} trials: {best}")


def _text(names, trial_names, results, loo):
    cols = ("total", "heading", "incl.")
    header = f"{'trial':40s} {'estimator':9s} " + " ".join(f"{c:>8s}" for c in cols)
    header += f" {'time s':>7s}"
    print(header)
    print("-" * len(header))
    for tn in trial_names:
        for est in names:
            r = results[est][tn]
            print(f"{tn:40s} {est:9s} " + " ".join(f"{r[m]:8.3f}" for m in METRICS)
                  + f" {r['seconds']:7.2f}")  # fmt: skip
    print("-" * len(header))
    for est in names:
        means = [np.mean([results[est][tn][m] for tn in trial_names]) for m in METRICS]
        print(f"{'mean':40s} {est:9s} " + " ".join(f"{v:8.3f}" for v in means))
    print()
    for est in names:
        mean, wn, wv, lm = _summary(est, trial_names, results, loo)
        what = "inclination" if est in SIX_D else "total"
        lm_s = "—" if lm is None else f"{lm:.4f}"
        print(f"{est:9s} {what:11s} mean {mean:.4f}  worst {wv:.3f} (trial {wn})  "
              f"leave-one-out mean {lm_s}")  # fmt: skip
    if loo:
        _print_loo(trial_names, loo, markdown=False)


if __name__ == "__main__":
    raise SystemExit(main())
