"""The calibrated camera rig: pinhole cameras with OpenCV distortion and their calibration files."""

from torchtrack.camera.calibration import load_calibration, save_calibration
from torchtrack.camera.pinhole import (
    RADIUS2_CAP,
    Cameras,
    distort_normalized,
    distortion_jacobian,
    matrix_to_rodrigues,
    min_depth,
    radial_limit,
    rodrigues_to_matrix,
    undistort_normalized,
)

__all__ = [
    "RADIUS2_CAP",
    "Cameras",
    "distort_normalized",
    "distortion_jacobian",
    "load_calibration",
    "matrix_to_rodrigues",
    "min_depth",
    "radial_limit",
    "rodrigues_to_matrix",
    "save_calibration",
    "undistort_normalized",
]
