"""Accuracy evaluation of orientation estimates against ground truth (BROAD metric)."""

from .broad import (
    dcm_to_quat_enu,
    error_angles,
    evaluate,
    nearest_rotation,
    orientation_errors,
    quat_enu_to_dcm,
    quat_from_rotmat,
    quat_mul,
    read_broad_trial,
    rotmat_from_quat,
)

__all__ = [
    "dcm_to_quat_enu",
    "error_angles",
    "evaluate",
    "nearest_rotation",
    "orientation_errors",
    "quat_enu_to_dcm",
    "quat_from_rotmat",
    "quat_mul",
    "read_broad_trial",
    "rotmat_from_quat",
]
