"""Presets: parameter sets shipped as package data (``imupipe/presets/*.yaml``).

A preset is a mapping with one key per stage (``scale``, ``offset``, ``axis_sign``,
``declination``, ``dcm_init``, ``propagate``), each holding that stage's parameters, so
a stage does ``params = {**preset[stage], **explicit}``. Other top-level keys
(``imupipe_preset``, ``name``, ``description``) are metadata. A graph may also name a
preset file by path (``preset: ./my_board.yaml``, read by :mod:`imupipe.presets.files`).
"""

from __future__ import annotations

import copy
import functools
from importlib import resources
from typing import Any

__all__ = ["available_presets", "load_preset"]


def available_presets() -> list[str]:
    """Names of the presets shipped with imupipe."""
    root = resources.files(__name__)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


@functools.cache
def _load(name: str) -> dict[str, Any]:
    from ruamel.yaml import YAML

    res = resources.files(__name__).joinpath(f"{name}.yaml")
    if not res.is_file():
        raise KeyError(name)
    data = YAML(typ="safe", pure=True).load(res.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise ValueError(f"preset {name!r} is not a mapping")
    return data


def load_preset(name: str) -> dict[str, Any]:
    """The preset ``name`` (e.g. ``"arduimu_v3"``) as a fresh dict (safe to modify)."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"invalid preset name {name!r}")
    try:
        data = _load(name)
    except KeyError:
        known = ", ".join(available_presets()) or "none"
        raise ValueError(f"unknown preset {name!r}; available: {known}") from None
    return copy.deepcopy(data)
