"""A :class:`~imupipe.calibrate.session.Calibration` as preset sections.

Raw counts (``lsb``): the base preset (``arduimu_v3`` by default) with the measured
constants in place of its own: ``scale.accel`` (per-axis counts per g, and for the full
model the near-identity ``matrix``), ``offset.accel`` in g, ``offset.gyro`` in deg/s
(with ``per_degc``/``temp_ref`` when a drift was fitted), ``offset.mag`` (hard iron in
the scaled units, soft iron as ``matrix``). Physical units: only an ``offset`` section,
in the log's units, for the residual errors.
"""

from __future__ import annotations

import copy

import numpy as np

from imupipe.calibrate.session import Calibration
from imupipe.errors import ConfigError
from imupipe.pipeline.units import factor

__all__ = ["preset_sections"]


def _r(v, digits: int = 10):
    """Plain floats (nested lists) with ``digits`` significant digits: readable, and far
    below any fit's uncertainty whatever the unit (a field in tesla is 1e-5)."""
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        return float(f"{float(a):.{digits}g}")
    return [_r(x, digits) for x in a]


def _g_in(unit: str) -> float:
    """1 g in ``unit`` (g or m/s^2)."""
    return 1.0 if unit == "g" else factor("g", unit)


def preset_sections(cal: Calibration, base: dict | None, base_name: str) -> tuple[dict, dict]:
    """(sections, notes for the comments). Raises ConfigError if raw counts need a base
    preset that lacks a stage's scale."""
    rec = cal.rec
    units = rec.units
    base = copy.deepcopy(base or {})
    sections: dict[str, dict] = {}
    notes: dict[tuple, str] = {}
    scale: dict = {}
    offset: dict = {}
    raw = [f for f in ("accel", "gyro", "mag") if units.get(f) == "lsb"]
    base_scale = base.get("scale", {})
    for f in raw:
        if f == "mag" and cal.mag is None:
            continue
        if f != "mag" and f not in base_scale:
            raise ConfigError(
                f"{f} is in raw counts, but the base preset {base_name!r} has no scale for it"
            )

    a = cal.accel
    if a is not None:
        u = units["accel"]
        if u == "lsb":
            entry = {"lsb_per_unit": _r(a.scale, 8), "unit": "g"}
            if a.matrix is not None:
                entry["matrix"] = _r(a.matrix)
                notes[("scale", "accel", "matrix")] = "misalignment (full model, rows)"
            scale["accel"] = entry
            m = a.matrix if a.matrix is not None else np.eye(3)
            offset["accel"] = {"value": _r(m @ (a.offset / a.scale)), "unit": "g"}
            notes[("scale", "accel", "lsb_per_unit")] = f"counts per g ({a.model} model)"
            notes[("offset", "accel", "value")] = (
                f"= offset {np.round(a.offset, 1).tolist()} counts, in g"
            )
        else:
            gu = _g_in(u)
            m = a.matrix if a.matrix is not None else np.eye(3)
            offset["accel"] = {
                "value": _r(a.offset),
                "matrix": _r(gu * m / a.scale),
                "unit": u,
            }
            notes[("offset", "accel", "matrix")] = f"scale and misalignment ({a.model} model)"

    gb = cal.gyro
    if gb is not None:
        u = units["gyro"]
        if u == "lsb":
            scale["gyro"] = base_scale["gyro"]
            lsb = np.asarray(base_scale["gyro"]["lsb_per_unit"], dtype=np.float64)
            out_unit = base_scale["gyro"].get("unit", "deg/s")
            k = lsb
        else:
            out_unit, k = u, 1.0
        entry = {"value": _r(gb.bias / k), "unit": out_unit}
        if gb.drift is not None and _temp_ready(cal, base_scale):
            entry["per_degc"] = _r(gb.drift / k)
            entry["temp_ref"] = round(float(gb.temp_ref), 4)
            notes[("offset", "gyro", "per_degc")] = "bias drift with temperature"
        offset["gyro"] = entry
        notes[("offset", "gyro", "value")] = "bias at rest"

    mg = cal.mag
    if mg is not None:
        fit = mg.fit
        u = units.get("mag", "au")
        ref_scale = base_scale.get("mag") if u == "lsb" else None
        if u == "lsb" and ref_scale and "gain" in ref_scale and rec.mag_ref is not None:
            # keep the HMC5883L ratio to mag_ref; the fit was on raw counts
            ref = np.nanmean(rec.mag_ref, axis=0)
            d = np.asarray(ref_scale["gain"], dtype=np.float64) * np.ones(3) / ref
            soft = fit.matrix @ np.diag(1.0 / d)
            soft = soft / np.cbrt(np.linalg.det(soft))
            scale["mag"] = ref_scale
            offset["mag"] = {"value": _r(d * fit.center), "matrix": _r(soft), "unit": "au"}
        elif u == "lsb":
            scale["mag"] = {"lsb_per_unit": round(float(fit.radius), 4), "unit": "au"}
            offset["mag"] = {
                "value": _r(fit.center / fit.radius),
                "matrix": _r(fit.matrix),
                "unit": "au",
            }
        else:
            offset["mag"] = {"value": _r(fit.center), "matrix": _r(fit.matrix), "unit": u}
        notes[("offset", "mag", "value")] = "hard iron"
        notes[("offset", "mag", "matrix")] = f"soft iron ({fit.model} model, det 1)"

    if raw:
        if units.get("temp") == "lsb" and "temp" in base_scale:
            scale["temp"] = base_scale["temp"]
        sections["scale"] = scale
        sections["offset"] = offset
        for stage, params in base.items():
            if stage not in ("scale", "offset", "imupipe_preset", "name", "description"):
                sections[stage] = params
    else:
        sections["offset"] = offset
    return sections, notes


def _temp_ready(cal: Calibration, base_scale: dict) -> bool:
    """A graph using the preset will have temp in degC at the offset stage."""
    u = cal.rec.units.get("temp")
    return u == "degC" or (u == "lsb" and "temp" in base_scale)
