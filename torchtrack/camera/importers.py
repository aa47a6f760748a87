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
* ``opencv``: the YAML or XML files of OpenCV's ``cv::FileStorage`` (one or several files, merged:
  an intrinsics and an extrinsics file). A file with a ``names`` list holds several cameras, as
  EasyMocap and Pose2Sim write them: ``K_<name>``, ``dist_<name>``, ``R_<name>`` (Rodrigues) or
  ``Rot_<name>`` (matrix), ``T_<name>``, and the image size as ``W_<name>``/``H_<name>`` or
  ``size_<name>``. Otherwise the file is one camera (named after the file) with the keys of OpenCV's
  calibration sample: ``camera_matrix`` (or ``K``), ``distortion_coefficients`` (or ``dist``, ``D``),
  ``rvec`` or a rotation matrix ``R``, ``tvec`` (or ``T``), ``image_width``/``image_height`` (or
  ``image_size``). The rotation and translation map world to camera, as ``cv::solvePnP`` gives them.
  A camera without an image size in the file is refused: OpenCV files often have none, and guessing
  it from the principal point is wrong for most cameras.
* ``pose2sim``, ``anipose``: the ``calibration.toml`` those tools write (the project's own format):
  checked as :func:`~torchtrack.camera.load_calibration` checks it, and written back normalised.

Units: ``--units mm`` or ``m`` states the translation unit of the file (default: Qualisys mm,
TOML m; OpenCV files have no unit, so one is required where a translation exceeds 50, which no
metre rig has). Cameras come out in the file's order, except Qualisys's, which come in the natural order of
their names (``cam2`` before ``cam10``), as Pose2Sim orders them.
"""

from __future__ import annotations

import math
import re
from os import PathLike
from pathlib import Path

import numpy as np
import torch
from defusedxml import ElementTree as ET

from torchtrack.camera.calibration import load_calibration
from torchtrack.camera.pinhole import Cameras, matrix_to_rodrigues
from torchtrack.errors import CalibrationError

__all__ = ["FORMATS", "read_qualisys", "read_opencv", "import_calibration"]

#: the formats :func:`import_calibration` reads
FORMATS = ("qualisys", "opencv", "pose2sim", "anipose")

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
    except (ET.ParseError, UnicodeDecodeError, ValueError) as e:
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


def _opencv_matrix(rows, cols, data, where: str, path: Path) -> np.ndarray:
    try:
        a = np.asarray(data, dtype=np.float64).reshape(int(rows), int(cols))
    except (TypeError, ValueError):
        raise CalibrationError(path, f"{where}: an opencv-matrix whose data is not {rows} x {cols} numbers") from None
    return a


def _read_opencv_yaml(path: Path, text: str) -> dict:
    import yaml

    # OpenCV's "%YAML:1.0" directive and "!!opencv-matrix" tag are not YAML 1.1: drop both, read the
    # document with the safe loader, and turn every mapping of rows, cols and data into its matrix
    body = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    body = re.sub(r"!!opencv-matrix", "", body)
    try:
        doc = yaml.safe_load(body)
    except yaml.YAMLError as e:
        raise CalibrationError(path, f"not an OpenCV YAML file: {str(e).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise CalibrationError(path, "not an OpenCV YAML file: no top-level mapping")
    return {k: _opencv_matrix(v["rows"], v["cols"], v["data"], f"'{k}'", path)
            if isinstance(v, dict) and {"rows", "cols", "data"} <= set(v) else v for k, v in doc.items()}


def _read_opencv_xml(path: Path, text: str) -> dict:
    try:
        root = ET.fromstring(text)
    except (ET.ParseError, ValueError) as e:
        raise CalibrationError(path, f"not an OpenCV XML file: {e}") from None
    if root.tag != "opencv_storage":
        raise CalibrationError(path, f"not an OpenCV XML file: the root is <{root.tag}>, not <opencv_storage>")
    doc: dict = {}
    for el in root:
        if el.get("type_id") == "opencv-matrix":
            data = (el.findtext("data") or "").split()
            doc[el.tag] = _opencv_matrix(el.findtext("rows"), el.findtext("cols"), data, f"<{el.tag}>", path)
        elif len(el):  # a sequence: <names><_>"a"</_>...</names>
            doc[el.tag] = [(c.text or "").strip().strip('"') for c in el]
        else:
            words = (el.text or "").split()
            try:
                doc[el.tag] = [float(w) for w in words] if len(words) > 1 else float(words[0])
            except (ValueError, IndexError):
                doc[el.tag] = (el.text or "").strip().strip('"')
    return doc


def _first(doc: dict, keys: tuple[str, ...]):
    for k in keys:
        if k in doc:
            return doc[k]
    return None


def _opencv_camera(doc: dict, name: str, suffix: str, path: Path) -> dict:
    """One camera's values from the keys of ``doc`` ending in ``suffix`` (``""``: OpenCV's sample keys)."""
    where = f"camera {name!r}"

    def keys(*prefixes: str) -> tuple[str, ...]:
        return tuple(k + suffix for k in prefixes)

    def array(keys_, what: str, required: bool = True):
        v = _first(doc, keys_)
        if v is None:
            if required:
                raise CalibrationError(path, f"{where}: no {what} (looked for {', '.join(keys_)})")
            return None
        a = np.asarray(v, dtype=np.float64)
        if not np.isfinite(a).all():
            raise CalibrationError(path, f"{where}: {keys_[0]} is not finite")
        return a

    if suffix:
        K = array(keys("K_"), "intrinsic matrix")
        dist = array(keys("dist_", "D_"), "distortion", required=False)
        rot = array(keys("Rot_", "R_"), "rotation")
        t = array(keys("T_", "t_"), "translation")
        size = array(keys("size_", "image_size_"), "image size", required=False)
        if size is None and (f"W_{name}" in doc and f"H_{name}" in doc):
            size = np.array([float(doc[f"W_{name}"]), float(doc[f"H_{name}"])])
    else:
        K = array(("camera_matrix", "cameraMatrix", "K", "intrinsic"), "intrinsic matrix")
        dist = array(("distortion_coefficients", "dist_coeffs", "distCoeffs", "dist", "D"), "distortion", False)
        rot = array(("rvec", "R", "rotation"), "rotation")
        t = array(("tvec", "T", "translation"), "translation")
        size = array(("image_size", "size"), "image size", required=False)
        if size is None and "image_width" in doc and "image_height" in doc:
            size = np.array([float(doc["image_width"]), float(doc["image_height"])])
    if K.shape != (3, 3):
        raise CalibrationError(path, f"{where}: the intrinsic matrix is {K.shape}, not 3 x 3")
    if size is None or size.size != 2:
        raise CalibrationError(path, f"{where}: no image size in the file (give W/H or image_width/image_height)")
    dist = np.zeros(5) if dist is None else dist.reshape(-1)
    if len(dist) not in (4, 5, 8, 12, 14) or (dist[5:] != 0).any():
        raise CalibrationError(path, f"{where}: distortion must be OpenCV's k1 k2 p1 p2 [k3], got {len(dist)} values")
    dist = np.concatenate([dist[:5], np.zeros(5 - min(5, len(dist)))])
    if rot.size == 9:
        R = rot.reshape(3, 3)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise CalibrationError(path, f"{where}: the 3 x 3 rotation is not a rotation")
        rvec = matrix_to_rodrigues(torch.from_numpy(R.copy())).numpy()
    elif rot.size == 3:
        rvec = rot.reshape(3)
    else:
        raise CalibrationError(path, f"{where}: the rotation has {rot.size} values (3 or 9 expected)")
    if t.size != 3:
        raise CalibrationError(path, f"{where}: the translation has {t.size} values, not 3")
    return dict(name=name, K=K, dist=dist, rvec=rvec, t=t.reshape(3), size=size.reshape(2))


def read_opencv(paths, *, units: str | None = None) -> Cameras:
    """OpenCV ``FileStorage`` YAML or XML calibration files, merged, as a rig (float64, CPU).

    Args:
        paths: one file or several (an intrinsics and an extrinsics file).
        units: the translation unit, ``"mm"`` or ``"m"``; required when a translation exceeds 50.

    Raises:
        CalibrationError: one line naming the file and the camera at fault.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, PathLike)) else paths)]
    doc: dict = {}
    for path in paths:
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise CalibrationError(path, "no such file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise CalibrationError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
        head = text.lstrip()[:64]
        doc.update(_read_opencv_xml(path, text) if head.startswith("<") else _read_opencv_yaml(path, text))
    path = paths[0]
    if "names" in doc:
        names = [str(n) for n in doc["names"]]
        cams = [_opencv_camera(doc, n, n, path) for n in names]  # the keys K_<name>, ...
    else:
        cams = [_opencv_camera(doc, path.name.split(".")[0], "", path)]
    if not cams:
        raise CalibrationError(path, "the 'names' list is empty")
    if units is None:
        if max(float(np.abs(c["t"]).max()) for c in cams) > 50:
            raise CalibrationError(path, "translations beyond 50: give their unit (--units mm or --units m)")
        units = "m"
    if units not in _UNITS:
        raise CalibrationError(path, f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    for c in cams:
        c["t"] = c["t"] * _UNITS[units]
        if (c["size"] <= 0).any() or (c["size"] != np.round(c["size"])).any():
            raise CalibrationError(path, f"camera {c['name']!r}: image size {c['size'].tolist()} is not whole pixels")
    f64 = lambda k: torch.from_numpy(np.stack([c[k] for c in cams]))  # noqa: E731
    return Cameras([c["name"] for c in cams], f64("K"), f64("dist"), None, f64("t"), f64("size").to(torch.int64),
                   rvec=f64("rvec"), dtype=torch.float64)


def import_calibration(path: str | PathLike, fmt: str, *, units: str | None = None, binning: int = 1,
                       more=()) -> Cameras:
    """The rig of a calibration file of another tool (:data:`FORMATS`), float64 on the CPU.

    Args:
        path: the file.
        more: further files of the same calibration (OpenCV: an extrinsics file beside the intrinsics).
        fmt: its format.
        units: the unit of its translations, ``"mm"`` or ``"m"`` (default: the format's own, Qualisys
            mm, the TOML formats m).
        binning: Qualisys only: the cameras' pixel binning.

    Raises:
        CalibrationError: an unknown format, or the file's fault, in one line naming it.
    """
    path, more = Path(path), [Path(p) for p in more]
    if fmt not in FORMATS:
        raise CalibrationError(path, f"unknown calibration format {fmt!r}; choose from {', '.join(FORMATS)}")
    if fmt != "opencv" and more:
        raise CalibrationError(more[0], f"one {fmt} file is a whole calibration: give only {path.name}")
    if fmt == "qualisys":
        return read_qualisys(path, binning=binning, units=units or "mm")
    if binning != 1:
        raise CalibrationError(path, f"--binning applies to Qualisys calibrations, not to {fmt}")
    if fmt == "opencv":
        return read_opencv([path, *more], units=units)
    rig = load_calibration(path)
    units = units or "m"
    if units not in _UNITS:
        raise CalibrationError(path, f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    if units != "m":
        rig = Cameras(rig.names, rig.K, rig.dist, None, rig.t * _UNITS[units], rig.sizes, rvec=rig.rvec,
                      dtype=torch.float64)
    return rig
