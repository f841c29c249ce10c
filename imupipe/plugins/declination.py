"""The ``declination`` stage (algorithm.md §2.6, §4.2): magnetic to true north."""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from typing import Literal

from pydantic import Field as P
from pydantic import model_validator

from imupipe.algorithm.declination import (
    add_declination_to_yaw,
    parse_declination,
    rotate_dcm_world,
    rotate_mag_about_up,
    wmm_declination,
)
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import Params
from imupipe.pipeline.plugin import Stage
from imupipe.pipeline.schema import Schema
from imupipe.plugins._common import as_float, orientation_mask
from imupipe.plugins.orientation import PHYSICAL_ACCEL, PHYSICAL_MAG


class WmmParams(Params):
    lat: float = P(ge=-90, le=90, description="latitude, degrees north")
    lon: float = P(ge=-180, le=360, description="longitude, degrees east")
    date: dt.date = P(description="date of the recording, e.g. 2024-05-01")
    altitude_km: float = P(0.0, description="altitude above the WGS-84 ellipsoid, km")


class DeclinationParams(Params):
    preset: str | None = P(
        None, description="take 'degrees' from a preset (arduimu_v3: 7°41'38\" W)"
    )
    degrees: float | str | None = P(
        None, description="east positive; also strings like 7°41'38\" W or -7.6939"
    )
    wmm: WmmParams | None = P(
        None, description="compute the declination with the World Magnetic Model (pygeomag)"
    )
    apply_to: Literal["mag", "dcm", "world"] = P(
        "mag",
        description="mag: rotate the magnetometer about up (before dcm_init); "
        "dcm: the firmware's placement after propagate (DCM left in magnetic north, "
        "printed yaws corrected); world: rotate the DCM's world frame about K",
    )

    @model_validator(mode="after")
    def _one_source(self):
        if (self.degrees is None) == (self.wmm is None):
            raise ValueError("give exactly one of 'degrees' and 'wmm'")
        if self.degrees is not None:
            parse_declination(self.degrees)
        return self


class Declination(Stage):
    """Turns magnetic north into true north (true heading = magnetic + declination).

    ``apply_to: mag`` rotates each magnetometer vector about the measured up direction,
    so the DCM is referenced to true north from DCM init on. ``apply_to: dcm`` is the
    firmware's placement, after ``propagate``: the DCM itself stays in magnetic north (as
    the thesis firmware prints it) and the yaw of both formulas is corrected, which is
    what ``synth-a.expected-decl.csv`` holds. ``apply_to: world`` rotates the DCM's world
    frame about K instead, giving a true-north DCM (formula-1 yaw identical to ``dcm``)."""

    name = "declination"
    summary = "Magnetic declination (east positive): apply_to mag, dcm or world"
    Params = DeclinationParams

    def __init__(self, params: DeclinationParams, ctx):
        super().__init__(params, ctx)
        if params.wmm is not None:
            w = params.wmm
            try:
                self.degrees = wmm_declination(w.lat, w.lon, w.date, w.altitude_km)
            except ImportError as exc:
                raise ValueError(f"{exc}; or give 'degrees' instead of 'wmm'") from None
            ctx.log.info("World Magnetic Model declination: %.4f°", self.degrees)
        else:
            self.degrees = parse_declination(params.degrees)
        self.on_angles = False

    def required_fields(self) -> Mapping[str, tuple[str, ...]]:
        if self.params.apply_to == "mag":
            return {"mag": PHYSICAL_MAG, "accel": PHYSICAL_ACCEL}
        return {"dcm": ()}

    def output_schema(self, schema: Schema) -> Schema:
        out = schema.with_metadata(
            declination_deg=self.degrees, declination_applied_to=self.params.apply_to
        )
        if self.params.apply_to == "dcm":
            self.on_angles = "angles" in schema or "angles2" in schema
            if not self.on_angles:
                previous = float(schema.metadata.get("yaw_declination_deg", 0.0))
                out = out.with_metadata(yaw_declination_deg=previous + self.degrees)
        return out

    def process(self, batch: Batch) -> Batch:
        mode = self.params.apply_to
        if mode == "mag":
            return batch.with_columns(
                {
                    "mag": rotate_mag_about_up(
                        as_float(batch, "mag"), as_float(batch, "accel"), self.degrees
                    )
                }
            )
        if mode == "world":
            dcm = rotate_dcm_world(as_float(batch, "dcm"), self.degrees)
            return batch.with_columns({"dcm": dcm}, {"dcm": orientation_mask(dcm)})
        if self.on_angles:  # angles already extracted upstream: correct them here
            cols = {
                name: add_declination_to_yaw(batch.columns[name], self.degrees)
                for name in ("angles", "angles2")
                if name in batch.columns
            }
            return batch.with_columns(cols, {n: batch.mask(n) for n in cols})
        return batch


@hookimpl
def imupipe_register_plugins(register):
    register(Declination)
