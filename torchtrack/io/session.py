"""Session archives (docs/session-format.md): validated, lazy reading, and atomic writing.

:func:`open_session` checks a session folder completely but cheaply (TOML files, the
calibration, the URDF and its meshes, the frame folders' listings, the *headers* of the
first frame, background and mask of each camera, the first frame of each video) and
returns a :class:`Session` whose frames are decoded only when asked for. Every problem is
a one-line :class:`~torchtrack.errors.SessionError` (or the calibration's / model's own
:class:`~torchtrack.errors.CalibrationError` / :class:`~torchtrack.errors.ModelError`)
naming the offending file.

A frame missing inside a camera's range is *not* an error of the session: the frame count
is the highest frame number + 1 and :meth:`Session.frame` raises
:class:`~torchtrack.io.frames.FrameError` for the missing one, so the tracker can carry
its state through it. A camera with both ``frames/<cam>/`` and ``videos/<cam>.mp4`` is read
from its frame folder.

:class:`~torchtrack.io.session_writer.SessionWriter` (in ``session_writer.py``, importable from
here too) builds a session in ``<root>.partial`` and renames it into place when complete.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchtrack._files import confined, is_inside, read_toml, short_repr
from torchtrack.errors import SessionError
from torchtrack.io.frames import FrameError, VideoReader, png_size, read_mask_png, read_png
from torchtrack.io.results import (
    GroundTruth,
    read_joints_csv,
    read_links_csv,
)

__all__ = ["Session", "open_session", "describe_session", "frame_name"]

_FRAME_RE = re.compile(r"^(0\d{5}|[1-9]\d{5,})\.png$")  # 000000.png ... 999999.png, 1000000.png ...
_BAD_NAME_RE = re.compile(r"[/\\\x00]")

#: Frame rates accepted, frames per second.
MIN_FPS, MAX_FPS = 0.01, 100_000.0
#: Most frames per camera: about 18 hours at 30 frames/s. The tracker keeps a record per frame.
MAX_FRAMES = 2_000_000
#: Longest camera name, in bytes of its file name: ``<name>.mp4`` and ``<name>.png`` must fit the
#: 255 bytes of a file name on common file systems.
MAX_CAMERA_NAME_BYTES = 200
#: Largest distance of the model's root from the world origin, metres.
MAX_ROOT_DISTANCE_M = 1000.0
#: Largest magnitude of a root angle, radians (any orientation is within 2 pi).
MAX_ROOT_ANGLE_RAD = 100.0
#: Largest magnitude of an initial joint value (radians, or metres for a prismatic joint).
MAX_INITIAL_VALUE = 100.0


def frame_name(k: int) -> str:
    """File name of frame ``k``: ``000000.png``, ``000001.png``, ..."""
    return f"{int(k):06d}.png"


# ----------------------------------------------------------------------------------------
# per-camera frame sources
# ----------------------------------------------------------------------------------------
class _FolderFrames:
    """One camera's ``frames/<cam>/`` (or ``masks/<cam>/``) folder."""

    kind = "frames"

    def __init__(self, folder: Path, present: frozenset[int], n_frames: int, size: tuple[int, int]) -> None:
        self.path = folder
        self.present = present
        self.n_frames = n_frames
        self.size = size

    def file(self, k: int) -> Path:
        return self.path / frame_name(k)

    def read(self, k: int, colour: bool = False) -> np.ndarray:
        return read_png(self.file(k), size=self.size, colour=colour)

    def read_mask(self, k: int) -> np.ndarray:
        return read_mask_png(self.file(k), size=self.size)

    @property
    def missing(self) -> tuple[int, ...]:
        return tuple(k for k in range(self.n_frames) if k not in self.present)


class _VideoFrames:
    """One camera's ``videos/<cam>.mp4``."""

    kind = "video"

    def __init__(self, reader: VideoReader) -> None:
        self.reader = reader
        self.path = reader.path
        self.n_frames = reader.n_frames
        self.size = reader.size

    def read(self, k: int, colour: bool = False) -> np.ndarray:
        return self.reader.read(k, colour)

    missing: tuple[int, ...] = ()


def _list_frames(folder: Path, real_root: Path) -> dict[int, Path]:
    """Frame number -> file for a folder of ``NNNNNN.png``; anything else (but hidden files) is an error.

    The folder and every linked entry must resolve inside ``real_root``, the session folder.
    """
    found: dict[int, Path] = {}
    confined(folder, real_root, SessionError)
    try:
        entries = list(os.scandir(folder))
    except OSError as exc:
        raise SessionError(folder, f"cannot list the folder ({exc.strerror or exc})") from None
    for entry in entries:
        if entry.name.startswith("."):
            continue
        m = _FRAME_RE.match(entry.name)
        if m is None or not entry.is_file():
            raise SessionError(
                Path(entry.path),
                "unexpected entry in a frame folder (frames are files 000000.png, 000001.png, ...)",
            )
        if entry.is_symlink():
            confined(entry.path, real_root, SessionError)
        found[int(m.group(1))] = Path(entry.path)
    return found


def _check_numbering(folder: Path, found: dict[int, Path], what: str) -> int:
    """Highest frame number + 1, after checking the numbering against the number of files.

    Numbering starts at 000000; at most half of the frames up to the highest number may be
    missing, and there are at most :data:`MAX_FRAMES`: a stray ``99999999.png`` is refused here,
    before anything is allocated per frame.
    """
    if not found:
        raise SessionError(folder, f"no {what} (expected 000000.png, 000001.png, ...)")
    first = min(found)
    if first != 0:
        raise SessionError(
            found[first], f"{what} must be numbered from 000000.png, but the first is {frame_name(first)}"
        )
    last = max(found)
    if last + 1 > MAX_FRAMES:
        raise SessionError(found[last], f"frame number {last} exceeds the limit of {MAX_FRAMES} frames per camera")
    if last + 1 > 2 * len(found):
        raise SessionError(
            found[last],
            f"frame number {last} but only {len(found)} {what} files: more than half of the frames "
            f"0..{last} would be missing (a stray file?)",
        )
    return last + 1


def _check_size(path: Path, size: tuple[int, int], cam: str) -> None:
    w, h = png_size(path)
    if (w, h) != tuple(size):
        raise SessionError(
            path,
            f"image is {w}x{h} but calibration gives camera {cam!r} size {size[0]}x{size[1]} "
            "(width x height)",
        )


# ----------------------------------------------------------------------------------------
# the session
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Session:
    """A validated session; frames are decoded on demand.

    Attributes:
        root: the session folder (absolute).
        name: ``[session] name`` (default: the folder's name).
        fps: frames per second.
        urdf_path: the subject model's URDF (absolute).
        root_xyz: ``(3,)`` position of the URDF root link in the world (metres).
        root_rpy: ``(3,)`` its roll, pitch, yaw (radians, URDF convention).
        initial: joint values at frame 0 (joints not listed start at 0).
        cameras: the rig (:class:`torchtrack.camera.Cameras`, C cameras).
        camera_names: the C camera names, calibration order.
        n_frames: frames per camera (highest frame number + 1).
        has_masks: the session holds ``masks/``.
        joint_names: the model's non-fixed joints, URDF order.
        link_names: the model's links, URDF order.
        extra: keys of ``session.toml`` not in the contract, nested as in the file.
        allow_outside_meshes: meshes may lie outside the session folder.
        urdf: the validated URDF description (:class:`torchtrack.model.urdf.UrdfDescription`).
    """

    root: Path
    name: str
    fps: float
    urdf_path: Path
    root_xyz: tuple[float, float, float]
    root_rpy: tuple[float, float, float]
    initial: dict[str, float]
    cameras: Any
    camera_names: tuple[str, ...]
    n_frames: int
    has_masks: bool
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    extra: dict[str, Any]
    allow_outside_meshes: bool
    urdf: Any = field(repr=False)
    _sources: tuple = field(repr=False)
    _masks: tuple | None = field(repr=False)
    _backgrounds: tuple = field(repr=False)

    # -- cameras -------------------------------------------------------------------------
    def camera_index(self, cam: int | str) -> int:
        """Index of a camera given by name or index (``KeyError`` / ``IndexError`` otherwise)."""
        if isinstance(cam, str):
            try:
                return self.camera_names.index(cam)
            except ValueError:
                raise KeyError(f"no camera named {cam!r}; cameras are {list(self.camera_names)}") from None
        if isinstance(cam, bool) or not isinstance(cam, (int, np.integer)):
            raise TypeError(f"a camera is a name or an index, got {type(cam).__name__}")
        C = len(self.camera_names)
        if not -C <= int(cam) < C:
            raise IndexError(f"camera index {cam} out of range for {C} cameras")
        return int(cam) % C

    def camera_size(self, cam: int | str) -> tuple[int, int]:
        """``(width, height)`` of a camera's images."""
        return self._sources[self.camera_index(cam)].size

    def source(self, cam: int | str) -> tuple[str, Path]:
        """``("frames", folder)`` or ``("video", file)`` for a camera."""
        src = self._sources[self.camera_index(cam)]
        return src.kind, src.path

    @property
    def times(self) -> np.ndarray:
        """``(n_frames,)`` time stamps ``k / fps`` in seconds (float64)."""
        return np.arange(self.n_frames, dtype=np.float64) / self.fps

    def _k(self, k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"a frame number is an int, got {type(k).__name__}")
        if not 0 <= int(k) < self.n_frames:
            raise IndexError(f"frame {k} outside 0..{self.n_frames - 1}")
        return int(k)

    # -- images --------------------------------------------------------------------------
    def frame(self, cam: int | str, k: int, *, colour: bool = False) -> np.ndarray:
        """Frame ``k`` of camera ``cam``: float32 ``(H, W)`` luminance in ``[0, 1]``, or with ``colour``
        a colour frame as ``(3, H, W)`` RGB.

        Raises:
            FrameError: the frame is missing, unreadable, corrupt or of the wrong size.
            IndexError: ``k`` outside ``[0, n_frames)``.
        """
        return self._sources[self.camera_index(cam)].read(self._k(k), colour)

    def frames(self, k: int, *, colour: bool = False) -> list[np.ndarray]:
        """Frame ``k`` of every camera, calibration order: C arrays ``(H_c, W_c)`` (or ``(3, H_c, W_c)``)."""
        k = self._k(k)
        return [src.read(k, colour) for src in self._sources]

    def missing_frames(self, cam: int | str) -> tuple[int, ...]:
        """Frame numbers absent from a camera's frame folder (always empty for a video)."""
        return self._sources[self.camera_index(cam)].missing

    def background(self, cam: int | str, *, colour: bool = False) -> np.ndarray | None:
        """The camera's background image, float32 ``(H, W)`` in ``[0, 1]`` (``(3, H, W)`` for a colour
        plate with ``colour``), or ``None`` if absent.

        Raises:
            FrameError: the file is unreadable or of the wrong size.
        """
        i = self.camera_index(cam)
        path = self._backgrounds[i]
        return None if path is None else read_png(path, size=self._sources[i].size, colour=colour)

    def background_known(self, cam: int | str) -> np.ndarray | None:
        """The pixels of the camera's background that are known, bool ``(H, W)``, or ``None`` when all
        are: ``background/<cam>.known.png`` beside a plate estimated from the frames
        (``torchtrack background``), white where known.

        Raises:
            FrameError: the file is unreadable or of the wrong size.
        """
        i = self.camera_index(cam)
        path = self._backgrounds[i]
        if path is None:
            return None
        known = path.with_name(f"{self.camera_names[i]}.known.png")
        return read_mask_png(known, size=self._sources[i].size) if known.exists() else None

    def mask(self, cam: int | str, k: int) -> np.ndarray | None:
        """Precomputed silhouette of frame ``k``: bool ``(H, W)``, or ``None`` when the session has no masks.

        Raises:
            FrameError: the mask file is missing, unreadable or of the wrong size.
        """
        if self._masks is None:
            return None
        return self._masks[self.camera_index(cam)].read_mask(self._k(k))

    # -- model and ground truth -----------------------------------------------------------
    def load_model(self, **kwargs):
        """The subject model: ``BodyModel.from_urdf(urdf_path, root=session root, ...)``.

        Keyword arguments go to :meth:`torchtrack.model.BodyModel.from_urdf` (``node_budget``,
        ``dtype``, ``device``).
        """
        from torchtrack.model import BodyModel

        kwargs.setdefault("root", self.root)
        kwargs.setdefault("allow_outside", self.allow_outside_meshes)
        return BodyModel.from_urdf(self.urdf_path, **kwargs)

    def root_pose(self, **kwargs):
        """``(4, 4)`` world pose of the URDF root link (``BodyModel.root_transform(root_xyz, root_rpy)``)."""
        from torchtrack.model import BodyModel

        return BodyModel.root_transform(self.root_xyz, self.root_rpy, **kwargs)

    def initial_q(self) -> np.ndarray:
        """``(D,)`` float64 joint values at frame 0 in ``joint_names`` order (unlisted joints 0)."""
        return np.array([self.initial.get(n, 0.0) for n in self.joint_names], dtype=np.float64)

    def ground_truth(self) -> GroundTruth | None:
        """``ground_truth/joints.csv`` and ``links.csv`` (either may be absent), or ``None``.

        Raises:
            SessionError: a malformed file, or frame numbers beyond the session's frames.
        """
        folder = self.root / "ground_truth"
        if not folder.is_dir():
            return None
        real_root = Path(os.path.realpath(self.root))
        confined(folder, real_root, SessionError)
        jp, lp = folder / "joints.csv", folder / "links.csv"
        if not jp.exists() and not lp.exists():
            raise SessionError(folder, "holds neither joints.csv nor links.csv")
        for p in (jp, lp):
            if p.exists() or p.is_symlink():
                confined(p, real_root, SessionError)
        last = self.n_frames - 1
        joints = read_joints_csv(jp, error=SessionError, max_frame=last) if jp.exists() else None
        links = read_links_csv(lp, error=SessionError, max_frame=last) if lp.exists() else None
        for path, table in ((jp, joints), (lp, links)):
            if table is not None and table.frames[-1] >= self.n_frames:
                raise SessionError(
                    path, f"frame {table.frames[-1]} is beyond the session's last frame {self.n_frames - 1}"
                )
        return GroundTruth(joints, links)

    @property
    def has_ground_truth(self) -> bool:
        return (self.root / "ground_truth").is_dir()


# ----------------------------------------------------------------------------------------
# TOML helpers
# ----------------------------------------------------------------------------------------
def _load_toml(path: Path) -> dict:
    return read_toml(path, SessionError, missing="missing file")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _table(path: Path, doc: dict, key: str, required_key: str | None) -> dict:
    t = doc.get(key)
    if t is None:
        if required_key is not None:
            raise SessionError(path, f"missing required key [{key}] {required_key}")
        return {}
    if not isinstance(t, dict):
        raise SessionError(path, f"[{key}] must be a table, got {type(t).__name__}")
    return t


def _vector3(path: Path, table: dict, section: str, key: str, bound: float, unit: str) -> tuple[float, float, float]:
    v = table.get(key, [0.0, 0.0, 0.0])
    if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v):
        raise SessionError(path, f"[{section}] {key} must be a list of 3 numbers, got {short_repr(v)}")
    if not all(math.isfinite(x) for x in v):
        raise SessionError(path, f"[{section}] {key} must be finite, got {short_repr(v)}")
    if not all(abs(x) <= bound for x in v):
        raise SessionError(path, f"[{section}] {key} must lie within +-{bound:g} {unit}, got {short_repr(v)}")
    return tuple(float(x) for x in v)


def _joint_list(names: Sequence[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


# ----------------------------------------------------------------------------------------
# opening
# ----------------------------------------------------------------------------------------
def open_session(path: str | os.PathLike, *, allow_outside_meshes: bool = False,
                 require_background: bool = True) -> Session:
    """Open and validate a session folder.

    Args:
        path: the session folder.
        allow_outside_meshes: accept a URDF and meshes outside the session folder.
        require_background: refuse a session with neither ``background/`` nor ``masks/`` (False: open
            it, its backgrounds ``None``, to estimate them from its frames, ``torchtrack background``).

    Returns:
        The session, frames not yet decoded.

    Raises:
        SessionError: a missing or malformed file, a missing required key, a bad number, an
            unknown joint in ``[initial]``, a missing camera folder or background, a wrong
            image size, unequal frame counts, bad frame numbering, an incomplete ``masks/``,
            an unreadable video.
        CalibrationError: ``calibration.toml`` is malformed.
        ModelError: the URDF or one of its meshes is missing, malformed or outside the folder.
    """
    from torchtrack.camera import load_calibration
    from torchtrack.model import read_urdf

    root = Path(os.path.abspath(path))
    if not root.exists():
        raise SessionError(root, "session folder not found")
    if not root.is_dir():
        raise SessionError(root, "not a folder (a session is a folder)")
    real_root = Path(os.path.realpath(root))

    # -- session.toml ------------------------------------------------------------------
    toml_path = root / "session.toml"
    if toml_path.is_symlink():
        confined(toml_path, real_root, SessionError)
    doc = _load_toml(toml_path)
    sess = _table(toml_path, doc, "session", "fps")
    if "fps" not in sess:
        raise SessionError(toml_path, "missing required key [session] fps")
    fps = sess["fps"]
    if not _is_number(fps):
        raise SessionError(toml_path, f"[session] fps must be a number, got {short_repr(fps)}")
    if not math.isfinite(fps) or fps <= 0:
        raise SessionError(toml_path, f"[session] fps must be finite and positive, got {fps!r}")
    if not MIN_FPS <= fps <= MAX_FPS:
        raise SessionError(toml_path, f"[session] fps must lie within {MIN_FPS:g}..{MAX_FPS:g}, got {fps!r}")
    name = sess.get("name", root.name)
    if not isinstance(name, str):
        raise SessionError(toml_path, f"[session] name must be a string, got {short_repr(name)}")
    model = _table(toml_path, doc, "model", "urdf")
    if "urdf" not in model:
        raise SessionError(toml_path, "missing required key [model] urdf")
    urdf_rel = model["urdf"]
    if not isinstance(urdf_rel, str) or not urdf_rel.strip():
        raise SessionError(toml_path, f"[model] urdf must be a path (a string), got {short_repr(urdf_rel)}")
    root_xyz = _vector3(toml_path, model, "model", "root_xyz", MAX_ROOT_DISTANCE_M, "m")
    root_rpy = _vector3(toml_path, model, "model", "root_rpy", MAX_ROOT_ANGLE_RAD, "rad")
    initial_raw = _table(toml_path, doc, "initial", None)
    for key, value in initial_raw.items():
        if not _is_number(value):
            raise SessionError(toml_path, f"[initial] {key} must be a number, got {short_repr(value)}")
        if not math.isfinite(value):
            raise SessionError(toml_path, f"[initial] {key} must be finite, got {value!r}")
        if abs(value) > MAX_INITIAL_VALUE:
            raise SessionError(
                toml_path,
                f"[initial] {key} must lie within +-{MAX_INITIAL_VALUE:g} (rad or m), got {short_repr(value)}",
            )
    extra: dict[str, Any] = {k: v for k, v in doc.items() if k not in ("session", "model", "initial")}
    for section, table, known in (
        ("session", sess, ("name", "fps")),
        ("model", model, ("urdf", "root_xyz", "root_rpy")),
    ):
        unknown = {k: v for k, v in table.items() if k not in known}
        if unknown:
            extra[section] = unknown

    # -- calibration.toml --------------------------------------------------------------
    calib_path = root / "calibration.toml"
    if not calib_path.is_file():
        raise SessionError(calib_path, "missing file" if not calib_path.exists() else "not a file")
    confined(calib_path, real_root, SessionError)
    cameras = load_calibration(calib_path)  # CalibrationError as is
    names = tuple(cameras.names)
    if not names:
        raise SessionError(calib_path, "no cameras")
    for cam in names:
        if not cam or cam != cam.strip() or cam in (".", "..") or _BAD_NAME_RE.search(cam):
            raise SessionError(calib_path, f"camera name {short_repr(cam)} cannot name a folder")
        if len(os.fsencode(cam)) > MAX_CAMERA_NAME_BYTES:
            raise SessionError(
                calib_path,
                f"camera name {short_repr(cam, 30)} is {len(os.fsencode(cam))} bytes long; "
                f"a camera name, which names its files, has at most {MAX_CAMERA_NAME_BYTES}",
            )
    sizes = [(int(w), int(h)) for w, h in cameras.sizes.tolist()]

    # -- model -------------------------------------------------------------------------
    model_dir = root / "model"
    if not model_dir.is_dir():
        raise SessionError(model_dir, "missing model folder (the subject model: a URDF and its meshes)")
    urdf_path = Path(os.path.abspath(root / urdf_rel))
    if not allow_outside_meshes and not is_inside(Path(os.path.realpath(urdf_path)), real_root):
        raise SessionError(
            toml_path,
            f"[model] urdf {urdf_rel!r} lies outside the session folder (pass allow_outside_meshes=True)",
        )
    if not urdf_path.is_file():
        raise SessionError(urdf_path, f"missing URDF (named by [model] urdf in {toml_path.name})")
    urdf = read_urdf(urdf_path, root=real_root, allow_outside=allow_outside_meshes)  # ModelError as is
    joint_names = tuple(urdf.joint_names)
    for key in initial_raw:
        if key not in joint_names:
            close = difflib.get_close_matches(key, joint_names, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise SessionError(
                toml_path,
                f"[initial] names unknown joint {key!r}; {hint}the model's non-fixed joints are "
                f"{_joint_list(list(joint_names))}",
            )
    initial = {k: float(v) for k, v in initial_raw.items()}

    # -- cameras' images ---------------------------------------------------------------
    masks_dir = root / "masks"
    has_masks = masks_dir.is_dir()
    sources: list = []
    backgrounds: list[Path | None] = []
    for cam, size in zip(names, sizes):
        folder, video = root / "frames" / cam, root / "videos" / f"{cam}.mp4"
        if folder.is_dir():
            found = _list_frames(folder, real_root)
            n = _check_numbering(folder, found, "frames")
            _check_size(found[0], size, cam)
            sources.append(_FolderFrames(folder, frozenset(found), n, size))
        elif video.exists():
            confined(video, real_root, SessionError)
            try:
                reader = VideoReader(video, size=size)
            except FrameError as exc:
                raise SessionError(exc.path, exc.problem) from None
            if reader.n_frames > MAX_FRAMES:
                raise SessionError(
                    video, f"the video claims {reader.n_frames} frames, beyond the limit of {MAX_FRAMES}"
                )
            sources.append(_VideoFrames(reader))
        else:
            raise SessionError(folder, f"missing camera folder for camera {cam!r} (and no videos/{cam}.mp4)")
        bg = root / "background" / f"{cam}.png"
        if bg.exists():
            confined(bg, real_root, SessionError)
            _check_size(bg, size, cam)
            backgrounds.append(bg)
        elif not has_masks and require_background:
            raise SessionError(
                bg, f"missing background image of camera {cam!r} (required when there is no masks/; "
                f"without an empty plate, estimate one from the frames: torchtrack background SESSION)"
            )
        else:
            backgrounds.append(None)

    counts = [s.n_frames for s in sources]
    for cam, src in zip(names[1:], sources[1:]):
        if src.n_frames != counts[0]:
            raise SessionError(
                src.path,
                f"camera {cam!r} has {src.n_frames} frames but camera {names[0]!r} has {counts[0]} "
                f"(frame counts: {', '.join(f'{c} {n}' for c, n in zip(names, counts))})",
            )
    n_frames = counts[0]

    masks = None
    if has_masks:
        masks = []
        for cam, size in zip(names, sizes):
            folder = masks_dir / cam
            if not folder.is_dir():
                raise SessionError(
                    folder, f"missing mask folder of camera {cam!r} (masks/ must hold every camera)"
                )
            found = _list_frames(folder, real_root)
            n = _check_numbering(folder, found, "masks")
            if n > n_frames:
                raise SessionError(found[n - 1], f"mask beyond the last frame {frame_name(n_frames - 1)}")
            _check_size(found[0], size, cam)
            masks.append(_FolderFrames(folder, frozenset(found), n_frames, size))
        masks = tuple(masks)

    link_names = tuple(urdf.link_names)
    return Session(
        root=root,
        name=name,
        fps=float(fps),
        urdf_path=urdf_path,
        root_xyz=root_xyz,
        root_rpy=root_rpy,
        initial=initial,
        cameras=cameras,
        camera_names=names,
        n_frames=n_frames,
        has_masks=has_masks,
        joint_names=joint_names,
        link_names=link_names,
        extra=extra,
        allow_outside_meshes=allow_outside_meshes,
        urdf=urdf,
        _sources=tuple(sources),
        _masks=masks,
        _backgrounds=tuple(backgrounds),
    )


def describe_session(session: Session) -> str:
    """A few lines describing a session (for ``torchtrack validate``)."""
    s = session
    secs = s.n_frames / s.fps
    lines = [
        f"session {s.name!r} at {s.root}",
        f"  {s.n_frames} frames at {s.fps:g} fps ({secs:.2f} s)",
        f"  {len(s.camera_names)} camera(s):",
    ]
    for i, cam in enumerate(s.camera_names):
        w, h = s.camera_size(i)
        kind, _ = s.source(i)
        missing = s.missing_frames(i)
        miss = ""
        if missing:
            shown = ", ".join(str(k) for k in missing[:8]) + (", ..." if len(missing) > 8 else "")
            miss = f", {len(missing)} missing frame(s): {shown}"
        bg = "background" if s._backgrounds[i] is not None else "no background"
        lines.append(f"    {cam}: {w}x{h}, {'video' if kind == 'video' else 'PNG frames'}, {bg}{miss}")
    gt = s.root / "ground_truth"
    gt_parts = [f for f in ("joints.csv", "links.csv") if (gt / f).exists()]
    lines.append(f"  masks: {'yes' if s.has_masks else 'no'}")
    lines.append(f"  ground truth: {'yes (' + ', '.join(gt_parts) + ')' if gt_parts else 'no'}")
    try:
        rel = s.urdf_path.relative_to(s.root)
    except ValueError:
        rel = s.urdf_path
    lines.append(
        f"  model: {rel}, {len(s.link_names)} links, "
        f"{len(s.joint_names)} joints: {_joint_list(list(s.joint_names))}"
    )
    if s.initial:
        lines.append(f"  initial: {len(s.initial)} joint(s) set, others 0")
    return "\n".join(lines)


def __getattr__(name: str):
    # SessionWriter lives in session_writer.py, which imports this module: loaded on first use here
    if name == "SessionWriter":
        from torchtrack.io.session_writer import SessionWriter

        return SessionWriter
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
