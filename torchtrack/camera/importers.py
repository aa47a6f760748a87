"""Calibrations from other tools, read into a :class:`~torchtrack.camera.Cameras` rig.

``torchtrack calibration import FILE --from FORMAT --out calibration.toml`` writes what these read
as the project's own ``calibration.toml`` (:func:`~torchtrack.camera.save_calibration`).

* ``qualisys``: a Qualisys Track Manager export, ``.qca.txt`` (XML). Per camera, ``transform`` holds
  the camera's position in the world (``x y z``, millimetres by default) and its orientation, whose
  *columns* are the entries ``r11 r12 r13``, ``r21 r22 r23``, ``r31 r32 r33`` (the camera's x, y and z
  axes in the world); the camera looks along its -z axis with its y axis up. OpenCV's camera looks
  along +z with y down, so the world-to-camera rotation is ``diag(1, -1, -1) R^T``. ``intrinsic``
  stores the focal lengths and the principal point in Qualisys's sub-pixel unit, 64 per pixel, on the
  sensor, from which ``fov_video`` (inclusive pixel bounds) is the window the video records: the
  principal point is moved by the window's corner, and the image size is the window's. A
  ``--binning`` factor divides both, for a camera that bins pixels. The distortion coefficients are
  divided by 64 as well, as Pose2Sim reads them (``Pose2Sim/calibration.py``, ``read_qca``); the
  demo calibration of ``data/pose2sim-demo`` was written by that tool, and this keeps its projection.
* ``pose2sim``, ``anipose``: the ``calibration.toml`` those tools write (the project's own format):
  checked as :func:`~torchtrack.camera.load_calibration` checks it, and written back normalised.

Units: ``--units mm`` or ``m`` states the translation unit of the file (default: Qualisys mm,
TOML m). Cameras come out in the file's order, except Qualisys's, which come in the natural order of
their names (``cam2`` before ``cam10``), as Pose2Sim orders them.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from os import PathLike
from pathlib import Path

import numpy as np
import torch

from torchtrack.camera.calibration import load_calibration
from torchtrack.camera.pinhole import Cameras, matrix_to_rodrigues
from torchtrack.errors import CalibrationError

__all__ = ["FORMATS", "read_qualisys", "import_calibration"]

#: the formats :func:`import_calibration` reads
FORMATS = ("qualisys", "pose2sim", "anipose")

#: Qualisys stores intrinsics (and, as Pose2Sim reads them, distortions) in 1/64 pixel
QUALISYS_SUBPIXEL = 64.0

_UNITS = {"mm": 1e-3, "m": 1.0}


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _attr(element, key: str, path: Path, where: str) -> float:
    value = element.get(key)
    if value is None:
        raise CalibrationError(path, f"{where}: missing attribute '{key}'")
    try:
        x = float(value)
    except ValueError:
        raise CalibrationError(path, f"{where}: attribute '{key}' is not a number: {value!r}") from None
    if not math.isfinite(x):
        raise CalibrationError(path, f"{where}: attribute '{key}' is not finite: {value!r}")
    return x


def read_qualisys(path: str | PathLike, *, binning: int = 1, units: str = "mm") -> Cameras:
    """A Qualisys ``.qca.txt`` calibration as a rig (float64, CPU), cameras in natural name order.

    Args:
        path: the file.
        binning: the cameras' pixel binning (1: none); sizes and intrinsics are divided by it.
        units: the unit of the camera positions, ``"mm"`` (Qualisys's) or ``"m"``.

    Raises:
        CalibrationError: one line naming the file, the camera and the attribute at fault.
    """
    path = Path(path)
    if int(binning) < 1:
        raise CalibrationError(path, f"binning must be a positive integer, got {binning}")
    if units not in _UNITS:
        raise CalibrationError(path, f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise CalibrationError(path, "no such file") from None
    except (ET.ParseError, UnicodeDecodeError) as e:
        raise CalibrationError(path, f"not a Qualisys XML calibration: {e}") from None
    except OSError as e:
        raise CalibrationError(path, f"cannot read: {e.strerror or e}") from None
    cams = root.findall("cameras/camera")
    if not cams:
        raise CalibrationError(path, "no <cameras><camera> elements: not a Qualisys calibration")
    flip = np.diag([1.0, -1.0, -1.0])  # Qualisys camera (looks along -z, y up) -> OpenCV (+z, y down)
    scale = _UNITS[units]
    rows = []
    for i, cam in enumerate(cams):
        name = cam.get("serial") or f"cam{i + 1}"
        where = f"camera {name!r}"
        if cam.get("active", "1") == "0":
            continue
        fov, intr, tr = cam.find("fov_video"), cam.find("intrinsic"), cam.find("transform")
        for tag, el in (("fov_video", fov), ("intrinsic", intr), ("transform", tr)):
            if el is None:
                raise CalibrationError(path, f"{where}: missing <{tag}>")
        left, top = _attr(fov, "left", path, where), _attr(fov, "top", path, where)
        right, bottom = _attr(fov, "right", path, where), _attr(fov, "bottom", path, where)
        w, h = (right - left + 1) / binning, (bottom - top + 1) / binning
        if w < 1 or h < 1 or w != round(w) or h != round(h):
            raise CalibrationError(path, f"{where}: <fov_video> gives an image of {w} x {h} px")
        sub = QUALISYS_SUBPIXEL * binning
        fu, fv = _attr(intr, "focalLengthU", path, where) / sub, _attr(intr, "focalLengthV", path, where) / sub
        cu = _attr(intr, "centerPointU", path, where) / sub - left / binning
        cv = _attr(intr, "centerPointV", path, where) / sub - top / binning
        if fu <= 0 or fv <= 0:
            raise CalibrationError(path, f"{where}: focal lengths must be positive, got {fu} and {fv} px")
        skew = float(intr.get("skew", 0.0) or 0.0) / sub
        dist = [float(intr.get(k, 0.0) or 0.0) / sub for k in
                ("radialDistortion1", "radialDistortion2", "tangentalDistortion1", "tangentalDistortion2",
                 "radialDistortion3")]
        r = np.array([[_attr(tr, f"r{a}{b}", path, where) for b in (1, 2, 3)] for a in (1, 2, 3)])
        R_cam_to_world = r.T  # the entries r_a1 r_a2 r_a3 are column a
        if np.abs(R_cam_to_world.T @ R_cam_to_world - np.eye(3)).max() > 1e-5 or np.linalg.det(r) < 0:
            raise CalibrationError(path, f"{where}: <transform> r11..r33 is not a rotation")
        centre = np.array([_attr(tr, k, path, where) for k in "xyz"]) * scale
        R = flip @ R_cam_to_world.T
        t = -R @ centre
        K = np.array([[fu, skew, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        rows.append((name, K, np.array(dist), R, t, (int(round(w)), int(round(h)))))
    if not rows:
        raise CalibrationError(path, "no active camera")
    names = [r[0] for r in rows]
    if len(set(names)) != len(names):
        raise CalibrationError(path, f"camera serials repeat: {names}")
    rows.sort(key=lambda r: _natural_key(r[0]))
    f64 = lambda k: torch.from_numpy(np.stack([r[k] for r in rows]))  # noqa: E731
    R = f64(3)
    return Cameras([r[0] for r in rows], f64(1), f64(2), None, f64(4), torch.tensor([r[5] for r in rows]),
                   rvec=matrix_to_rodrigues(R), dtype=torch.float64)


def import_calibration(path: str | PathLike, fmt: str, *, units: str | None = None, binning: int = 1) -> Cameras:
    """The rig of a calibration file of another tool (:data:`FORMATS`), float64 on the CPU.

    Args:
        path: the file.
        fmt: its format.
        units: the unit of its translations, ``"mm"`` or ``"m"`` (default: the format's own, Qualisys
            mm, the TOML formats m).
        binning: Qualisys only: the cameras' pixel binning.

    Raises:
        CalibrationError: an unknown format, or the file's fault, in one line naming it.
    """
    path = Path(path)
    if fmt not in FORMATS:
        raise CalibrationError(path, f"unknown calibration format {fmt!r}; choose from {', '.join(FORMATS)}")
    if fmt == "qualisys":
        return read_qualisys(path, binning=binning, units=units or "mm")
    if binning != 1:
        raise CalibrationError(path, f"--binning applies to Qualisys calibrations, not to {fmt}")
    rig = load_calibration(path)
    units = units or "m"
    if units not in _UNITS:
        raise CalibrationError(path, f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    if units != "m":
        rig = Cameras(rig.names, rig.K, rig.dist, None, rig.t * _UNITS[units], rig.sizes, rvec=rig.rvec,
                      dtype=torch.float64)
    return rig
