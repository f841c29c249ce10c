"""The numerical core of the ArduIMU+ V3 thesis algorithm (no framework code).

Pure numpy functions (and a numba-compiled kernel, compiled lazily on first use) on
columnar arrays: vectors ``(n, 3)``, DCMs ``(n, 3, 3)``. See docs/algorithm.md.

Modules: :mod:`.calibration` (scale/offset/axis_sign maps), :mod:`.declination`,
:mod:`.dcm` (init window and propagation), :mod:`.angles`, :mod:`.console_format`,
:mod:`.arduino`.
"""

from .angles import extract_angles, formula1, formula2
from .arduino import arduino_float, arduino_float_array
from .calibration import (
    MeanOffsetEstimator,
    apply_axis_sign,
    mag_ref_ok,
    scale_affine,
    scale_by,
    scale_with_ref,
    subtract_offset,
)
from .console_format import format_block, format_blocks, format_header
from .dcm import (
    COUNTER_NAMES,
    DEFAULT_WEIGHTS,
    InitAccumulator,
    ThesisState,
    initial_dcm,
    propagate_thesis,
    resolve_backend,
    run_thesis,
)
from .declination import (
    THESIS_DECLINATION_DEG,
    add_declination_to_yaw,
    parse_declination,
    rotate_dcm_world,
    rotate_mag_about_up,
    wmm_declination,
)

__all__ = [
    "COUNTER_NAMES",
    "DEFAULT_WEIGHTS",
    "THESIS_DECLINATION_DEG",
    "InitAccumulator",
    "MeanOffsetEstimator",
    "ThesisState",
    "add_declination_to_yaw",
    "apply_axis_sign",
    "arduino_float",
    "arduino_float_array",
    "extract_angles",
    "format_block",
    "format_blocks",
    "format_header",
    "formula1",
    "formula2",
    "initial_dcm",
    "mag_ref_ok",
    "parse_declination",
    "propagate_thesis",
    "resolve_backend",
    "rotate_dcm_world",
    "rotate_mag_about_up",
    "run_thesis",
    "scale_affine",
    "scale_by",
    "scale_with_ref",
    "subtract_offset",
    "wmm_declination",
]
