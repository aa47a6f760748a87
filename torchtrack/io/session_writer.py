"""Writing a session folder atomically (docs/session-format.md): :class:`SessionWriter`.

The session is built in ``<root>.partial`` and renamed into place when complete, so a
half-written session never carries the final name; before the rename it is opened with
:func:`~torchtrack.io.session.open_session`, the reader's own validation.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchtrack.errors import SessionError
from torchtrack.io.frames import write_png
from torchtrack.io.results import write_joints_csv, write_links_csv
from torchtrack.io.session import frame_name, open_session

__all__ = ["SessionWriter"]


def _to_image(img, what: str, size: tuple[int, int]) -> np.ndarray:
    if hasattr(img, "detach"):
        img = img.detach().cpu().numpy()
    a = np.asarray(img)
    if a.shape != (size[1], size[0]):
        raise ValueError(f"{what} must be (H, W) = ({size[1]}, {size[0]}), got shape {a.shape}")
    if a.dtype in (np.uint8, np.uint16, np.bool_):
        return a
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{what} holds non-finite values")
        return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    raise ValueError(f"{what} must be uint8, uint16, bool or float in [0, 1], got {a.dtype}")


class SessionWriter:
    """Write a session folder atomically: into ``<root>.partial``, renamed to ``root`` on :meth:`close`.

    Used as a context manager, an exception inside the ``with`` block removes the partial
    folder. ``close()`` writes ``session.toml`` and ``calibration.toml`` and, unless
    ``validate=False``, opens the result with :func:`open_session` before renaming it.

    Args:
        root: the session folder to create.
        name: ``[session] name``.
        fps: frames per second.
        model_dir: folder copied to ``<session>/model`` (the URDF and its meshes).
        urdf_name: the URDF's path inside ``model_dir``.
        cameras: the rig (:class:`torchtrack.camera.Cameras`).
        root_xyz, root_rpy: root link pose in the world.
        initial: joint values at frame 0.
        extra: further top-level TOML tables for ``session.toml``.
        overwrite: replace an existing session at ``root``.
        validate: check the finished session with :func:`open_session` before renaming.

    Example:
        >>> with SessionWriter(out, name="demo", fps=30, model_dir=m, urdf_name="s.urdf",
        ...                    cameras=cams) as w:  # doctest: +SKIP
        ...     w.write_background("front", bg)
        ...     w.write_frame("front", 0, img)
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        name: str,
        fps: float,
        model_dir: str | os.PathLike,
        urdf_name: str,
        cameras,
        root_xyz: Sequence[float] = (0.0, 0.0, 0.0),
        root_rpy: Sequence[float] = (0.0, 0.0, 0.0),
        initial: Mapping[str, float] | None = None,
        extra: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        validate: bool = True,
    ) -> None:
        self.root = Path(os.path.abspath(root))
        self.partial = self.root.with_name(self.root.name + ".partial")
        if self.root.exists():
            if not overwrite:
                raise SessionError(self.root, "a session exists here; pass overwrite=True to replace it")
            if not (self.root / "session.toml").is_file():
                raise SessionError(self.root, "exists and is not a session folder; refusing to replace it")
        if not math.isfinite(float(fps)) or float(fps) <= 0:
            raise ValueError(f"fps must be finite and positive, got {fps}")
        model_dir = Path(model_dir)
        if not (model_dir / urdf_name).is_file():
            raise SessionError(model_dir / urdf_name, "missing URDF")
        self.name, self.fps = str(name), float(fps)
        self.urdf_name = Path(urdf_name).as_posix()
        self.cameras = cameras
        self.camera_names = tuple(cameras.names)
        self.sizes = [(int(w), int(h)) for w, h in cameras.sizes.tolist()]
        self.root_xyz = [float(v) for v in root_xyz]
        self.root_rpy = [float(v) for v in root_rpy]
        self.initial = {str(k): float(v) for k, v in (initial or {}).items()}
        if len(self.root_xyz) != 3 or len(self.root_rpy) != 3:
            raise ValueError("root_xyz and root_rpy need 3 numbers each")
        if not all(math.isfinite(v) for v in (*self.root_xyz, *self.root_rpy, *self.initial.values())):
            raise ValueError("root pose and initial values must be finite")
        self.extra = dict(extra or {})
        for key in ("session", "model", "initial"):
            if key in self.extra:
                raise ValueError(f"extra may not hold the table [{key}]")
        self.overwrite, self.validate = overwrite, validate
        self._closed = False
        if self.partial.exists():
            shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True)
        try:
            shutil.copytree(model_dir, self.partial / "model")
        except BaseException:
            self.abort()
            raise

    # -- content -------------------------------------------------------------------------
    def _cam(self, cam: int | str) -> tuple[str, tuple[int, int]]:
        i = self.camera_names.index(cam) if isinstance(cam, str) else int(cam)
        return self.camera_names[i], self.sizes[i]

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the session writer is closed")

    def write_background(self, cam: int | str, img) -> None:
        """``background/<cam>.png`` from ``(H, W)`` uint8 / uint16 / float in ``[0, 1]``."""
        self._check_open()
        name, size = self._cam(cam)
        write_png(
            self.partial / "background" / f"{name}.png", _to_image(img, f"background of {name!r}", size)
        )

    def write_frame(self, cam: int | str, k: int, img) -> None:
        """``frames/<cam>/<k>.png`` from ``(H, W)`` uint8 / uint16 / float in ``[0, 1]`` (float: 8-bit)."""
        self._check_open()
        name, size = self._cam(cam)
        write_png(
            self.partial / "frames" / name / frame_name(k), _to_image(img, f"frame {k} of {name!r}", size)
        )

    def write_mask(self, cam: int | str, k: int, img) -> None:
        """``masks/<cam>/<k>.png`` (0 / 255) from a boolean ``(H, W)`` silhouette (others: at 0.5)."""
        self._check_open()
        name, size = self._cam(cam)
        a = _to_image(img, f"mask {k} of {name!r}", size)
        if a.dtype != np.bool_:
            a = a >= (128 if a.dtype == np.uint8 else 32768)
        write_png(self.partial / "masks" / name / frame_name(k), a)

    def write_ground_truth(self, joint_names, frames, times, q, link_names, link_poses) -> None:
        """``ground_truth/joints.csv`` and ``links.csv`` (same schemas as the results).

        Args:
            joint_names: D names. frames: ``(T,)``. times: ``(T,)`` seconds. q: ``(T, D)``.
            link_names: L names. link_poses: ``(T, L, 4, 4)`` world poses.
        """
        self._check_open()
        folder = self.partial / "ground_truth"
        write_joints_csv(folder / "joints.csv", joint_names, frames, times, q)
        write_links_csv(folder / "links.csv", link_names, frames, times, link_poses)

    # -- finishing -----------------------------------------------------------------------
    def _session_toml(self) -> dict:
        doc: dict[str, Any] = {
            "session": {"name": self.name, "fps": self.fps},
            "model": {
                "urdf": f"model/{self.urdf_name}",
                "root_xyz": self.root_xyz,
                "root_rpy": self.root_rpy,
            },
        }
        if self.initial:
            doc["initial"] = dict(self.initial)
        doc.update(self.extra)
        return doc

    def close(self) -> Path:
        """Write the TOML files, validate, and rename the partial folder to ``root``."""
        import tomli_w

        from torchtrack.camera import save_calibration

        if self._closed:
            return self.root
        try:
            text = tomli_w.dumps(self._session_toml())
            (self.partial / "session.toml").write_text(text, encoding="utf-8")
            save_calibration(self.cameras, self.partial / "calibration.toml")
            if self.validate:
                open_session(self.partial)
            if self.root.exists():
                if not self.overwrite:
                    raise SessionError(self.root, "a session appeared here while writing; not replaced")
                old = self.root.with_name(self.root.name + ".old")
                if old.exists():
                    shutil.rmtree(old)
                os.replace(self.root, old)
                os.replace(self.partial, self.root)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(self.partial, self.root)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.root

    def abort(self) -> None:
        """Remove the partial folder; nothing appears under ``root``."""
        self._closed = True
        shutil.rmtree(self.partial, ignore_errors=True)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()
