"""Reading and writing ``calibration.toml``: the format of anipose/aniposelib and Pose2Sim.

One table per camera, in file order::

    [cam_0]
    name = "front"
    size = [640, 480]                      # width, height
    matrix = [[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]]
    distortions = [0.0, 0.0, 0.0, 0.0, 0.0]   # OpenCV k1 k2 p1 p2 k3
    rotation = [1.5708, 0.0, 0.0]          # Rodrigues vector, world -> camera
    translation = [0.0, 1.2, 2.5]          # x_cam = R x_world + t, metres
    fisheye = false

    [metadata]                             # optional, kept but not interpreted

Accepted variants (as Pose2Sim and OpenCV-based tools write them): a camera table under any name
(a table is a camera if its name starts with ``cam`` or it has a ``matrix`` key; ``[metadata]`` never
is); ``size`` as whole floats (``[1088.0, 1920.0]``); 4 distortion coefficients (``k3 = 0``) or
OpenCV's 8/12/14 when the extra ones are zero; vectors nested as ``(1, n)`` or ``(n, 1)``; ``rotation``
as a 3x3 rotation matrix. Fisheye cameras are not supported.

Values are read in float64 and written with ``repr`` (shortest round-trip form), so that writing a
rig and reading it back gives bitwise identical tensors, and so does reading, writing and reading.
"""

from __future__ import annotations

import os
from os import PathLike
from pathlib import Path

import numpy as np
import tomli_w
import torch

from torchtrack._files import atomic_target, read_toml
from torchtrack.camera.pinhole import Cameras, matrix_to_rodrigues
from torchtrack.errors import CalibrationError

__all__ = ["load_calibration", "save_calibration"]

_REQUIRED = ("name", "size", "matrix", "distortions", "rotation", "translation")
_NON_CAMERA = frozenset({"metadata"})
_BAD_NAME_CHARS = set('/\\:*?"<>|\0')


class _Bad(Exception):
    """A problem with one key of one table, turned into a CalibrationError by the loader."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _numeric_array(value, key: str) -> np.ndarray:
    """A (nested) TOML array of numbers as float64; raises _Bad for anything else."""

    def walk(v):
        if isinstance(v, list):
            return [walk(e) for e in v]
        if _is_number(v):
            try:
                return float(v)
            except OverflowError:
                raise _Bad(f"key '{key}' holds a number too large for float64: {v}") from None
        raise _Bad(f"key '{key}' must hold numbers, found {type(v).__name__} {v!r}")

    if not isinstance(value, list):
        raise _Bad(f"key '{key}' must be an array, found {type(value).__name__} {value!r}")
    nested = walk(value)
    try:
        arr = np.array(nested, dtype=np.float64)
    except ValueError:
        raise _Bad(f"key '{key}' is a ragged array: {value!r}") from None
    if not np.isfinite(arr).all():
        raise _Bad(f"key '{key}' has a non-finite value: {value!r}")
    return arr


def _vector(value, key: str, lengths: tuple[int, ...], what: str) -> np.ndarray:
    arr = _numeric_array(value, key)
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1 or arr.shape[0] not in lengths:
        raise _Bad(f"key '{key}' must be {what}, got shape {arr.shape}")
    return arr


def _check_name(name) -> None:
    if not isinstance(name, str) or not name.strip():
        raise _Bad(f"key 'name' must be a non-empty string, found {name!r}")
    if name in (".", "..") or any(c in _BAD_NAME_CHARS for c in name) or name != name.strip():
        raise _Bad(f"key 'name' {name!r} cannot name a folder (no path separators, no surrounding spaces)")


# physical ranges of a camera: anything beyond is a corrupt or hostile file
_MAX_SIDE_PX = 65536
_MAX_PIXELS = 1 << 26  # the image decoder's limit (torchtrack.io.frames.MAX_PIXELS)
_MAX_MATRIX_PX = 1e7
_MAX_DISTORTION = 1e4
_MAX_TRANSLATION_M = 1e4
_MAX_ROTATION = 1e3


def _parse_camera(table: dict) -> dict:
    missing = [k for k in _REQUIRED if k not in table]
    if missing:
        raise _Bad(f"missing key '{missing[0]}'")

    name = table["name"]
    _check_name(name)

    size = _vector(table["size"], "size", (2,), "[width, height]")
    if (size <= 0).any():
        raise _Bad(f"key 'size' must be positive, got {size.tolist()}")
    if (size != np.round(size)).any():
        raise _Bad(f"key 'size' must be whole pixels, got {size.tolist()}")
    if (size > _MAX_SIDE_PX).any() or size[0] * size[1] > _MAX_PIXELS:
        raise _Bad(f"key 'size' is implausibly large: {size.tolist()} (at most {_MAX_PIXELS} pixels)")

    K = _numeric_array(table["matrix"], "matrix")
    if K.shape != (3, 3):
        raise _Bad(f"key 'matrix' must be 3x3, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _Bad(f"key 'matrix' must have positive focal lengths, got fx={K[0, 0]!r} fy={K[1, 1]!r}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise _Bad("key 'matrix' must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]")
    if np.abs(K).max() > _MAX_MATRIX_PX:
        raise _Bad(f"key 'matrix' has an entry beyond +-{_MAX_MATRIX_PX:g} pixels")

    dist = _vector(table["distortions"], "distortions", (4, 5, 8, 12, 14), "4 or 5 OpenCV coefficients")
    if (dist[5:] != 0).any():
        raise _Bad(
            "key 'distortions' has non-zero rational/prism/tilt terms beyond k1 k2 p1 p2 k3 (not supported)"
        )
    dist = np.concatenate([dist[:5], np.zeros(max(0, 5 - len(dist)))])
    if np.abs(dist).max() > _MAX_DISTORTION:
        raise _Bad(f"key 'distortions' has a coefficient beyond +-{_MAX_DISTORTION:g}")

    rot = _numeric_array(table["rotation"], "rotation")
    if rot.shape == (3, 3):
        if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
            raise _Bad("key 'rotation' is a 3x3 matrix that is not a rotation")
        rvec = matrix_to_rodrigues(torch.from_numpy(rot.copy())).numpy()
    else:
        rvec = _vector(table["rotation"], "rotation", (3,), "a Rodrigues vector of 3 values or a 3x3 matrix")

    tvec = _vector(table["translation"], "translation", (3,), "3 values")
    if np.abs(tvec).max() > _MAX_TRANSLATION_M:
        raise _Bad(f"key 'translation' has a value beyond +-{_MAX_TRANSLATION_M:g} m: {tvec.tolist()}")
    if np.abs(rvec).max() > _MAX_ROTATION:
        raise _Bad(f"key 'rotation' has a value beyond +-{_MAX_ROTATION:g} rad")

    fisheye = table.get("fisheye", False)
    if not isinstance(fisheye, bool):
        raise _Bad(f"key 'fisheye' must be true or false, found {fisheye!r}")
    if fisheye:
        raise _Bad("key 'fisheye' is true: fisheye (Kannala-Brandt) cameras are not supported")
    return dict(name=name, size=size, K=K, dist=dist, rvec=rvec, t=tvec)


def load_calibration(path: str | PathLike, *, return_metadata: bool = False):
    """Read a rig from an anipose/Pose2Sim ``calibration.toml``.

    Args:
        path: the file.
        return_metadata: also return the ``[metadata]`` table (``{}`` if absent).

    Returns:
        Cameras in float64 on the CPU, in the file's table order (and the metadata dict if asked).

    Raises:
        CalibrationError: one line naming the file, the table and the key at fault.
    """
    path = Path(path)
    doc = read_toml(path, CalibrationError)

    cams = []
    for key, table in doc.items():
        if key in _NON_CAMERA or not isinstance(table, dict):
            continue
        if not (key.startswith("cam") or "matrix" in table):
            continue
        try:
            cams.append((key, _parse_camera(table)))
        except _Bad as e:
            raise CalibrationError(path, f"[{key}] {e}") from None
    if not cams:
        raise CalibrationError(path, "no camera tables (expected [cam_0], [cam_1], ... with a 'matrix' key)")

    seen: dict[str, str] = {}
    for key, c in cams:
        if c["name"] in seen:
            raise CalibrationError(
                path, f"[{key}] key 'name' {c['name']!r} duplicates the name of [{seen[c['name']]}]"
            )
        seen[c["name"]] = key

    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        raise CalibrationError(path, "key 'metadata' must be a table")

    f64 = lambda k: torch.from_numpy(np.stack([c[k] for _, c in cams]))  # noqa: E731
    rig = Cameras(
        [c["name"] for _, c in cams],
        f64("K"),
        f64("dist"),
        None,
        f64("t"),
        f64("size").to(torch.int64),
        rvec=f64("rvec"),
        dtype=torch.float64,
    )
    return (rig, metadata) if return_metadata else rig


def _floats(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def save_calibration(cams: Cameras, path: str | PathLike, metadata: dict | None = None) -> None:
    """Write a rig as ``calibration.toml`` (tables ``[cam_0]``, ``[cam_1]``, ... in rig order), atomically.

    Floats are written in their shortest round-trip form, so :func:`load_calibration` gives back
    bitwise the same float64 tensors.

    Args:
        cams: the rig (any dtype and device; float32 values are written exactly).
        path: destination; written to a temporary file in the same folder, then renamed over it.
        metadata: optional ``[metadata]`` table (any TOML-serialisable dict).

    Raises:
        CalibrationError: non-finite parameters, unserialisable metadata, or an unwritable path.
    """
    path = Path(path)
    c64 = cams.to(device="cpu", dtype=torch.float64)
    blocks = []
    for i, name in enumerate(c64.names):
        try:
            _check_name(name)
        except _Bad as e:
            raise CalibrationError(path, f"camera {i}: {e}") from None
        values = {
            "matrix": c64.K[i],
            "distortions": c64.dist[i],
            "rotation": c64.rvec[i],
            "translation": c64.t[i],
        }
        for key, v in values.items():
            if not bool(torch.isfinite(v).all()):
                raise CalibrationError(path, f"camera {name!r} has a non-finite '{key}': {v.tolist()}")
        K = c64.K[i].tolist()
        w, h = (int(s) for s in c64.sizes[i].tolist())
        blocks.append(
            "\n".join(
                [
                    f"[cam_{i}]",
                    tomli_w.dumps({"name": name}).strip(),
                    f"size = [{w}, {h}]",
                    "matrix = [" + ", ".join(_floats(row) for row in K) + "]",
                    f"distortions = {_floats(c64.dist[i].tolist())}",
                    f"rotation = {_floats(c64.rvec[i].tolist())}",
                    f"translation = {_floats(c64.t[i].tolist())}",
                    "fisheye = false",
                ]
            )
        )
    if metadata is not None:
        if not isinstance(metadata, dict):
            raise CalibrationError(path, f"metadata must be a dict, got {type(metadata).__name__}")
        try:
            blocks.append(tomli_w.dumps({"metadata": metadata}).strip())
        except (TypeError, ValueError) as e:
            raise CalibrationError(path, f"metadata cannot be written as TOML: {e}") from None
    text = "\n\n".join(blocks) + "\n"
    _atomic_write(path, text)


def _atomic_write(path: Path, text: str) -> None:
    try:
        with atomic_target(path, make_parents=False) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as e:
        raise CalibrationError(path, f"cannot write: {e.strerror or e}") from None
