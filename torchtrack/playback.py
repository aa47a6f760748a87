"""``torchtrack playback SESSION OUT``: overlays, a free-viewpoint animation and kinematics plots of a result.

The paper's motion-playback part, drawn from a result folder written by ``torchtrack track``:

* **Overlays, one per camera.** The input frames with the estimated model's occluding
  contour (the contour nodes of :meth:`~torchtrack.tracker.Tracker.synthesize_appearance`),
  the image contour points ``z`` (:meth:`~torchtrack.tracker.Tracker.observe`) and the
  forces (a line from each contour point to the projection of the node it is matched to,
  :func:`~torchtrack.matching.match_points`), coloured by body part. Everything is
  re-derived at the *estimated* state of ``joints.csv`` with the tracker's own components
  and settings (the config recorded in ``run.json``); the parts' camera choices are those
  the tracker made (``run.json``'s per-frame ``"cameras"``), so forces appear only for the
  parts that selected the camera. A panel beside the image lists every part with its
  colour, whether it selected this camera in this frame and how many forces it receives.
* **A free-viewpoint animation** of the subject model: the part meshes posed by
  ``links.csv``, seen from a virtual camera orbiting the subject (or from a fixed
  azimuth/elevation), painted as flat-shaded triangles in far-to-near order over a floor
  grid at z = 0, with the ground-truth skeleton drawn over them when the session has
  ``ground_truth/links.csv``.
* **Kinematics plots** of chosen links (default: the landmark links, leaves on fixed
  joints such as fingertips and the chin): position, velocity and acceleration against
  time (``links.csv``, ``kinematics.csv``) and the path in three planes, with the ground
  truth dashed where present.

Layout, under ``OUT/playback/``::

    overlay_<cam>.mp4             overlay_<cam>_<frame:06d>.png
    model.mp4                     model_<frame:06d>.png
    kinematics_<link>.png

Every file is written to a temporary name and renamed, so nothing half-written ever
appears under a final name; existing files are replaced only with ``overwrite``.
"""

from __future__ import annotations

import argparse
import csv
import functools
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from torchtrack._files import atomic_target, read_json
from torchtrack.errors import TorchtrackError

__all__ = [
    "PART_COLOURS",
    "PlaybackInputs",
    "CameraOverlay",
    "LinkSeries",
    "PlaybackReport",
    "OverlayRenderer",
    "ModelRenderer",
    "part_colour",
    "force_colour",
    "load_playback",
    "landmark_links",
    "read_kinematics_csv",
    "kinematics_series",
    "kinematics_figure",
    "draw_overlay",
    "overlay_size",
    "render_playback",
    "add_arguments",
    "run_from_args",
]

#: Part colours (RGB), in ``model.part_names`` order, repeating after twelve parts. None of
#: them is grey, so a drawn part pixel never equals a (grey) image pixel.
PART_COLOURS: tuple[tuple[int, int, int], ...] = (
    (230, 25, 75),
    (60, 180, 75),
    (255, 200, 20),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 220, 230),
    (240, 50, 230),
    (170, 230, 50),
    (0, 128, 128),
    (170, 110, 40),
    (128, 0, 0),
)

_IMAGE_CONTOUR = (235, 235, 235)  # observed contour points z: light grey
_DIM = 0.8  # the input frame is dimmed so that the part colours stand out
_PANEL_BG = (24, 24, 24)
_TEXT = (235, 235, 235)
_MUTED = (130, 130, 130)
_WHAT = ("overlay", "model", "kinematics")


def part_colour(p: int) -> tuple[int, int, int]:
    """RGB colour of part ``p`` (index into ``model.part_names``): its contour dots and swatch."""
    return PART_COLOURS[p % len(PART_COLOURS)]


def force_colour(p: int) -> tuple[int, int, int]:
    """RGB colour of the force lines of part ``p``: its colour halfway to white."""
    return tuple(int(round((c + 255) / 2)) for c in part_colour(p))  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlaybackInputs:
    """A result folder checked against its session.

    Attributes:
        session: the :class:`~torchtrack.io.Session`.
        result: the result folder.
        run: ``run.json`` as a dict.
        joints: ``joints.csv`` (T frames).
        links: ``links.csv`` (the same T frames).
        frame_info: ``run.json``'s per-frame entries by frame number.
        config: the :class:`~torchtrack.config.TrackerConfig` the result was tracked with.
        dtype: ``"float32"`` or ``"float64"``, as tracked.
    """

    session: Any
    result: Path
    run: dict
    joints: Any
    links: Any
    frame_info: dict[int, dict]
    config: Any
    dtype: str

    @property
    def frames(self) -> np.ndarray:
        """``(T,)`` frame numbers of the result."""
        return self.joints.frames

    def row(self, frame: int) -> int:
        """Row of ``frame`` in ``joints.csv`` / ``links.csv``."""
        i = int(np.searchsorted(self.joints.frames, frame))
        if i >= len(self.joints.frames) or self.joints.frames[i] != frame:
            raise TorchtrackError(self.result / "joints.csv", f"holds no frame {frame}")
        return i


def load_playback(session_dir: str | os.PathLike, result_dir: str | os.PathLike) -> PlaybackInputs:
    """Open a session and a result folder of it, and check that they belong together.

    Raises:
        TorchtrackError: a missing or malformed result file; joint or link names of the
            result that are not the session model's; frames beyond the session's.
    """
    from torchtrack.config import TrackerConfig, config_from_dict
    from torchtrack.io import open_session, read_joints_csv, read_links_csv

    result = Path(result_dir)
    if not result.is_dir():
        raise TorchtrackError(result, "missing result folder" if not result.exists() else "not a folder")
    run_path = result / "run.json"
    if not run_path.is_file():
        raise TorchtrackError(run_path, "missing: not a finished result folder of 'torchtrack track'")
    run = read_json(run_path)
    if not isinstance(run, dict) or not isinstance(run.get("frames"), list):
        raise TorchtrackError(run_path, "no per-frame 'frames' list: not a result of 'torchtrack track'")
    session = open_session(session_dir)
    joints = read_joints_csv(result / "joints.csv")
    if tuple(joints.names) != tuple(session.joint_names):
        extra = [n for n in joints.names if n not in session.joint_names]
        lacking = [n for n in session.joint_names if n not in joints.names]
        if extra:
            why = f"joint {extra[0]!r} is not a joint of the model {session.urdf_path.name}"
        elif lacking:
            why = f"it lacks joint {lacking[0]!r} of the model {session.urdf_path.name}"
        else:
            why = f"its joint columns are not in the order of the model {session.urdf_path.name}"
        raise TorchtrackError(result / "joints.csv", f"not a result of this session: {why}")
    if joints.frames[-1] >= session.n_frames:
        raise TorchtrackError(
            result / "joints.csv",
            f"frame {joints.frames[-1]} is beyond the session's last frame {session.n_frames - 1}",
        )
    links = read_links_csv(result / "links.csv")
    lacking = [n for n in session.link_names if n not in links.link_names]
    if lacking:
        raise TorchtrackError(result / "links.csv", f"not a result of this session: it lacks link {lacking[0]!r}")
    if not np.array_equal(links.frames, joints.frames):
        raise TorchtrackError(result / "links.csv", "its frames differ from those of joints.csv")
    frame_info: dict[int, dict] = {}
    for entry in run["frames"]:
        if isinstance(entry, dict) and isinstance(entry.get("frame"), int):
            frame_info[int(entry["frame"])] = entry
    cfg = run.get("config")
    config = config_from_dict(cfg, source=run_path) if isinstance(cfg, dict) else TrackerConfig()
    dtype = run.get("dtype") if run.get("dtype") in ("float32", "float64") else "float32"
    return PlaybackInputs(session, result, run, joints, links, frame_info, config, dtype)


def landmark_links(description) -> tuple[str, ...]:
    """The model's landmark links (:attr:`~torchtrack.model.urdf.UrdfDescription.landmark_links`).

    Args:
        description: a :class:`~torchtrack.model.urdf.UrdfDescription` (``session.urdf``).
    """
    return description.landmark_links


# ----------------------------------------------------------------------------------------
# overlays
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraOverlay:
    """What an overlay shows for one camera at one frame (pixels as measured, distortion included).

    Attributes:
        camera: the camera's name.
        frame: the frame number.
        image: ``(H, W)`` float32 in [0, 1] (the frame, or the mask of a session with masks), or
            ``None`` when the frame is unusable.
        note: why there is no evidence (missing frame, empty silhouette...), or ``""``.
        status: the tracker's status of the frame (``run.json``), or ``""``.
        contour_uv: ``(M, 2)`` projected occluding-contour nodes of the estimated model.
        contour_part: ``(M,)`` their parts.
        z: ``(S, 2)`` occluding-contour points of the image.
        force_from: ``(F, 2)`` contour points that apply a force.
        force_to: ``(F, 2)`` projections of the nodes that receive them.
        force_part: ``(F,)`` parts of those nodes.
        selected: ``(P,)`` bool: the part selected this camera in this frame.
    """

    camera: str
    frame: int
    image: np.ndarray | None
    note: str
    status: str
    contour_uv: np.ndarray
    contour_part: np.ndarray
    z: np.ndarray
    force_from: np.ndarray
    force_to: np.ndarray
    force_part: np.ndarray
    selected: np.ndarray


class OverlayRenderer:
    """Re-derives contours and matches at the estimated states with the tracker's own components.

    Args:
        inputs: the checked result (:func:`load_playback`).
        cameras: names of the cameras to draw (default: all).

    Raises:
        TorchtrackError: ``run.json``'s camera choices name parts or cameras the session lacks.
    """

    def __init__(self, inputs: PlaybackInputs, cameras: Sequence[str] | None = None) -> None:
        import torch

        from torchtrack.tracker import Tracker

        s = inputs.session
        self.inputs = inputs
        self.camera_names = tuple(s.camera_names if cameras is None else cameras)
        cfg = inputs.config
        self.dtype = getattr(torch, inputs.dtype)
        self.model = s.load_model(node_budget=cfg.model.node_budget, dtype=self.dtype)
        self.part_names = self.model.part_names
        idx = [s.camera_index(c) for c in self.camera_names]
        cams = s.cameras.subset(idx).to(dtype=self.dtype)
        root = torch.as_tensor(s.root_pose(), dtype=self.dtype)
        backgrounds = [[None if s.has_masks else torch.from_numpy(s.background(c)) for c in self.camera_names]]
        self.tracker = Tracker(self.model, cams, cfg, s.fps, root, backgrounds)
        self._check_selection()

    def _check_selection(self) -> None:
        run_path = self.inputs.result / "run.json"
        cams = set(self.inputs.session.camera_names)
        for k, entry in self.inputs.frame_info.items():
            sel = entry.get("cameras")
            if sel is None:
                continue
            if not isinstance(sel, dict):
                raise TorchtrackError(run_path, f"frame {k}: 'cameras' must map parts to camera lists")
            for part, names in sel.items():
                if part not in self.part_names:
                    raise TorchtrackError(
                        run_path, f"frame {k}: part {part!r} is not a part of the session's model (not its result?)"
                    )
                if not isinstance(names, list) or any(n not in cams for n in names):
                    raise TorchtrackError(
                        run_path, f"frame {k}: part {part!r} selects cameras {names!r} the session does not have"
                    )

    def selected(self, frame: int) -> np.ndarray:
        """``(C, P)`` bool: the cameras each part selected at ``frame`` (all where ``run.json`` does not say)."""
        C, P = len(self.camera_names), len(self.part_names)
        sel = self.inputs.frame_info.get(int(frame), {}).get("cameras")
        if sel is None:
            return np.ones((C, P), dtype=bool)
        out = np.zeros((C, P), dtype=bool)
        for p, part in enumerate(self.part_names):
            for c, cam in enumerate(self.camera_names):
                out[c, p] = cam in sel.get(part, [])
        return out

    def _image(self, cam: str, k: int):
        """The tracker's input for camera ``cam`` at frame ``k``: a tensor, or why there is none."""
        import torch

        from torchtrack.io import FrameError

        s = self.inputs.session
        try:
            if s.has_masks:
                return torch.from_numpy(s.mask(cam, k).astype(np.float32))
            return torch.from_numpy(s.frame(cam, k))
        except FrameError as exc:
            return f"unusable frame ({exc})"

    def analyse(self, frame: int) -> list[CameraOverlay]:
        """The overlays of every drawn camera at ``frame`` (one of the result's frames)."""
        import torch

        from torchtrack.matching import match_points

        i = self.inputs.row(frame)
        q = torch.as_tensor(self.inputs.joints.q[i], dtype=self.dtype)[None]
        tr, model, m = self.tracker, self.model, self.inputs.config.matching
        sel = self.selected(frame)
        with torch.no_grad():
            app = tr.synthesize_appearance(q)
            images = [[self._image(c, frame) for c in self.camera_names]]
            evidence = tr.observe(images, app)
            obs, notes = evidence.obs, evidence.notes
            mask = torch.as_tensor(sel)[None]
            matches = match_points(
                obs, app, model.node_part, model.part_epsilon, camera_mask=mask,
                eps_scale=m.eps_scale, max_distance_px=m.max_distance_px,
            )
        part = model.node_part.cpu().numpy()
        uv = app.uv[0].detach().cpu().double().numpy()  # (C, N, 2)
        contour = (app.contour[0] & app.visible[0]).cpu().numpy()
        z = obs.z[0].cpu().double().numpy()
        zmask = obs.mask[0].cpu().numpy()
        node = matches.node[0].cpu().numpy()
        valid = matches.valid[0].cpu().numpy()
        status = str(self.inputs.frame_info.get(int(frame), {}).get("status", ""))
        out = []
        for c, cam in enumerate(self.camera_names):
            img = images[0][c]
            note = next((n.split(": ", 1)[1] for n in notes[0] if n.startswith(f"{cam}: ")), "")
            ok = valid[c]
            out.append(
                CameraOverlay(
                    camera=cam, frame=int(frame), image=None if isinstance(img, str) else img.numpy(),
                    note=note, status=status, contour_uv=uv[c][contour[c]], contour_part=part[contour[c]],
                    z=z[c][zmask[c]], force_from=z[c][ok], force_to=uv[c][node[c][ok]],
                    force_part=part[node[c][ok]], selected=sel[c].copy(),
                )
            )
        return out


@functools.lru_cache(maxsize=16)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _stamp(rgb: np.ndarray, uv: np.ndarray, colour, radius: int) -> None:
    """Paint ``(2r+1)^2`` squares centred on the (rounded) pixels ``uv (M, 2)``, in place."""
    if len(uv) == 0:
        return
    H, W = rgb.shape[:2]
    px = np.rint(uv).astype(np.int64)
    d = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(d, d)
    x = (px[:, :1] + dx.reshape(1, -1)).ravel()
    y = (px[:, 1:] + dy.reshape(1, -1)).ravel()
    ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    rgb[y[ok], x[ok]] = colour


@dataclass(frozen=True)
class _PanelLayout:
    width: int
    font_size: int
    row: int


@functools.lru_cache(maxsize=64)
def _panel_layout(part_names: tuple[str, ...], height: int) -> _PanelLayout:
    rows = len(part_names) + 6  # camera/frame, status, one per part, blank, three keys
    font_size = int(max(7, min(14, height // rows - 2)))
    font = _font(font_size)
    texts = [f"{n}  [x] 000" for n in part_names] + ["frame 000000  t 000.00 s", "dots: model contour"]
    width = int(max(font.getlength(t) for t in texts)) + font_size + 16
    return _PanelLayout(width, font_size, font_size + 2)


def overlay_size(camera_size: tuple[int, int], part_names: Sequence[str]) -> tuple[int, int]:
    """``(width, height)`` of the overlay frames of a camera of ``camera_size``: the image, its panel, even."""
    w, h = camera_size
    layout = _panel_layout(tuple(part_names), h)
    return (w + layout.width + 1) // 2 * 2, (h + 1) // 2 * 2


def draw_overlay(ov: CameraOverlay, part_names: Sequence[str], size: tuple[int, int], fps: float) -> np.ndarray:
    """Draw one overlay frame.

    The left ``W x H`` region is the (dimmed) input frame with the force lines (in
    :func:`force_colour`), the image contour points (light grey) and, on top, the model's
    occluding-contour nodes (in :func:`part_colour`); the panel on the right lists the parts.

    Args:
        ov: what to draw (:meth:`OverlayRenderer.analyse`).
        part_names: the model's parts (colour order).
        size: the camera's ``(width, height)``.
        fps: frame rate (for the time stamp).

    Returns:
        ``(H', W', 3)`` uint8, of :func:`overlay_size`.
    """
    from PIL import Image, ImageDraw

    W, H = size
    if ov.image is not None:
        grey = np.rint(np.clip(ov.image, 0.0, 1.0) * (255.0 * _DIM)).astype(np.uint8)
        rgb = np.repeat(grey[..., None], 3, axis=2)
    else:
        rgb = np.zeros((H, W, 3), dtype=np.uint8)
    im = Image.fromarray(rgb)
    draw = ImageDraw.Draw(im)
    for a, b, p in zip(ov.force_from.tolist(), ov.force_to.tolist(), ov.force_part.tolist()):
        draw.line([tuple(a), tuple(b)], fill=force_colour(p), width=1)
    rgb = np.asarray(im).copy()
    _stamp(rgb, ov.z, _IMAGE_CONTOUR, 0)
    radius = max(1, int(round(min(W, H) / 320)))
    for p in range(len(part_names)):
        _stamp(rgb, ov.contour_uv[ov.contour_part == p], part_colour(p), radius)

    out_w, out_h = overlay_size(size, part_names)
    canvas = np.zeros((out_h, out_w, 3), dtype=np.uint8)
    canvas[:H, :W] = rgb
    canvas[:, W:] = _PANEL_BG
    im = Image.fromarray(canvas)
    draw = ImageDraw.Draw(im)
    layout = _panel_layout(tuple(part_names), H)
    font, r = _font(layout.font_size), layout.row
    x0, y = W + 6, 3
    draw.text((x0, y), f"{ov.camera}  frame {ov.frame}  t {ov.frame / fps:.2f} s", fill=_TEXT, font=font)
    y += r
    status = ov.status + (f" ({ov.note})" if ov.note else "")
    draw.text((x0, y), status or "-", fill=_MUTED if not ov.status else _TEXT, font=font)
    y += r
    n_forces = np.bincount(ov.force_part, minlength=len(part_names)) if len(ov.force_part) else None
    s = layout.font_size
    for p, name in enumerate(part_names):
        draw.rectangle([x0, y + 2, x0 + s - 3, y + s - 1], fill=part_colour(p))
        mark = "[x]" if ov.selected[p] else "[ ]"
        n = 0 if n_forces is None else int(n_forces[p])
        draw.text((x0 + s + 2, y), f"{name}  {mark} {n}", fill=_TEXT if ov.selected[p] else _MUTED, font=font)
        y += r
    y += r // 2
    for text in ("[x] part uses camera", "dots: model contour", "lines: forces, grey: z"):
        draw.text((x0, y), text, fill=_MUTED, font=font)
        y += r
    return np.asarray(im)


# ----------------------------------------------------------------------------------------
# free-viewpoint animation
# ----------------------------------------------------------------------------------------
class ModelRenderer:
    """Flat-shaded painter's-algorithm renderer of the posed part meshes from a virtual camera.

    Front-facing triangles are projected with a pinhole camera, sorted far to near by their
    mean depth and filled as polygons (Pillow), each in its part's colour times a Lambertian
    term under a light above-left of the camera plus ambient. A floor grid at z = 0 comes
    first; an optional skeleton (link origins joined parent to child) is drawn over the meshes.

    Args:
        model: the :class:`~torchtrack.model.BodyModel` (its part meshes, in link frames).
        link_names: the link order of the poses given to :meth:`render` (``links.csv``'s).
        size: ``(width, height)`` of the frames (made even).
        edges: ``(E, 2)`` indices into ``link_names`` of the skeleton's bones (parent, child).
    """

    def __init__(self, model, link_names: Sequence[str], size: tuple[int, int] = (640, 480), edges=None) -> None:
        self.size = (int(size[0]) + 1) // 2 * 2, (int(size[1]) + 1) // 2 * 2
        self.part_names = tuple(model.part_names)
        verts, faces, face_part, vert_link = [], [], [], []
        offset = 0
        for p, name in enumerate(self.part_names):
            mesh = model.part_meshes[name]
            v = np.asarray(mesh.vertices, dtype=np.float64)
            f = np.asarray(mesh.faces, dtype=np.int64)
            verts.append(v)
            faces.append(f + offset)
            face_part.append(np.full(len(f), p))
            vert_link.append(np.full(len(v), list(link_names).index(name)))
            offset += len(v)
        self.vertices = np.concatenate(verts)  # (V, 3) link frames
        self.faces = np.concatenate(faces)  # (F, 3)
        self.face_part = np.concatenate(face_part)
        self.vertex_link = np.concatenate(vert_link)
        self.colours = np.array([part_colour(p) for p in range(len(self.part_names))], dtype=np.float64)
        self.edges = np.zeros((0, 2), dtype=np.int64) if edges is None else np.asarray(edges, dtype=np.int64)
        self.centre = np.zeros(3)
        self.radius = 1.0

    def world_vertices(self, poses: np.ndarray) -> np.ndarray:
        """``(V, 3)`` world vertices for link poses ``(L, 4, 4)``."""
        T = poses[self.vertex_link]
        return np.einsum("vij,vj->vi", T[:, :3, :3], self.vertices) + T[:, :3, 3]

    def fit(self, poses: np.ndarray, samples: int = 12) -> None:
        """Frame the subject: centre and radius of its vertices over some of ``poses (T, L, 4, 4)``."""
        idx = np.unique(np.linspace(0, len(poses) - 1, min(samples, len(poses))).round().astype(np.int64))
        pts = np.concatenate([self.world_vertices(poses[i]) for i in idx])
        lo, hi = pts.min(0), pts.max(0)
        self.centre = (lo + hi) / 2
        self.radius = float(max(np.linalg.norm(pts - self.centre, axis=1).max(), 1e-3))

    def camera(self, azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(K, R, t)`` of the virtual camera at an azimuth/elevation (degrees) around the subject.

        Azimuth is measured in the ground plane from the world +x axis towards +y; the camera
        looks at the subject's centre from 3.2 radii away, z up, the subject filling ~85 % of
        the shorter image side.
        """
        import torch

        from torchtrack.camera import Cameras

        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        d = 3.2 * self.radius
        eye = self.centre + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        W, H = self.size
        focal = 0.425 * min(W, H) * math.sqrt(d * d - self.radius**2) / self.radius
        cam = Cameras.look_at(["view"], torch.as_tensor(eye)[None], torch.as_tensor(self.centre)[None],
                              size=(W, H), focal=focal)
        return cam.K[0].numpy(), cam.R[0].numpy(), cam.t[0].numpy()

    def render(
        self,
        poses: np.ndarray,
        azimuth_deg: float,
        elevation_deg: float,
        *,
        skeleton: np.ndarray | None = None,
        lines: Sequence[str] = (),
    ) -> np.ndarray:
        """One frame.

        Args:
            poses: ``(L, 4, 4)`` world-from-link poses.
            azimuth_deg, elevation_deg: the viewpoint (:meth:`camera`).
            skeleton: ``(L, 4, 4)`` poses whose link origins are joined by ``edges`` and drawn on top
                (the ground truth), or ``None``.
            lines: text drawn in the top-left corner.

        Returns:
            ``(H, W, 3)`` uint8.
        """
        from PIL import Image, ImageDraw

        K, R, t = self.camera(azimuth_deg, elevation_deg)
        W, H = self.size
        near = 1e-3

        def project(X: np.ndarray):
            Xc = X @ R.T + t
            z = np.maximum(Xc[..., 2], near)
            uv = np.stack([K[0, 0] * Xc[..., 0] / z + K[0, 2], K[1, 1] * Xc[..., 1] / z + K[1, 2]], -1)
            return uv, Xc[..., 2]

        im = Image.new("RGB", (W, H), (40, 42, 48))
        draw = ImageDraw.Draw(im)
        # floor grid at z = 0 around the subject
        step = 0.25
        half = step * math.ceil(1.5 * self.radius / step)
        cx, cy = (np.round(self.centre[:2] / step) * step).tolist()
        ticks = np.arange(-half, half + 1e-9, step)
        for s in ticks:
            for a, b in (((cx + s, cy - half, 0.0), (cx + s, cy + half, 0.0)),
                         ((cx - half, cy + s, 0.0), (cx + half, cy + s, 0.0))):
                uv, z = project(np.array([a, b]))
                if (z > near).all():
                    draw.line([tuple(uv[0]), tuple(uv[1])], fill=(78, 82, 92), width=1)
        # meshes, far to near
        Xw = self.world_vertices(poses)
        uv, z = project(Xw)
        Xc = Xw @ R.T + t
        tri = Xc[self.faces]  # (F, 3, 3) camera frame
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        front = (np.einsum("fi,fi->f", n, tri[:, 0]) < 0) & (tri[..., 2] > near).all(1)
        idx = np.flatnonzero(front)
        depth = tri[idx, :, 2].mean(1)
        idx = idx[np.argsort(-depth, kind="stable")]
        nn = n[idx] / np.maximum(np.linalg.norm(n[idx], axis=1, keepdims=True), 1e-12)
        light = np.array([-0.4, -0.6, -1.0]) / np.linalg.norm([-0.4, -0.6, -1.0])  # towards the light, camera frame
        shade = 0.35 + 0.65 * np.clip(nn @ light, 0.0, 1.0)
        fill = np.clip(self.colours[self.face_part[idx]] * shade[:, None], 0, 255).round().astype(np.int64)
        pts = uv[self.faces[idx]].reshape(len(idx), 6).tolist()
        polygon = draw.polygon
        for xy, colour in zip(pts, map(tuple, fill.tolist())):
            polygon(xy, fill=colour)
        if skeleton is not None and len(self.edges):
            juv, jz = project(skeleton[:, :3, 3])
            for a, b in self.edges.tolist():
                if jz[a] > near and jz[b] > near:
                    draw.line([tuple(juv[a]), tuple(juv[b])], fill=(15, 15, 15), width=3)
                    draw.line([tuple(juv[a]), tuple(juv[b])], fill=(250, 250, 250), width=1)
            used = np.unique(self.edges)
            for j in used.tolist():
                if jz[j] > near:
                    x, y = juv[j]
                    draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=(250, 250, 250), outline=(15, 15, 15))
        font = _font(max(8, min(14, H // 30)))
        for i, text in enumerate(lines):
            draw.text((6, 4 + i * (font.size + 3 if hasattr(font, "size") else 14)), text, fill=_TEXT, font=font)
        return np.asarray(im)


def _skeleton_edges(description, link_names: Sequence[str]) -> np.ndarray:
    """``(E, 2)`` (parent, child) link indices of the URDF's joints whose links are both in ``link_names``."""
    idx = {n: i for i, n in enumerate(link_names)}
    e = [(idx[j.parent], idx[j.child]) for j in description.joints if j.parent in idx and j.child in idx]
    return np.asarray(e, dtype=np.int64).reshape(-1, 2)


# ----------------------------------------------------------------------------------------
# kinematics
# ----------------------------------------------------------------------------------------
def read_kinematics_csv(
    path: str | os.PathLike,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], np.ndarray, np.ndarray]:
    """Read a ``kinematics.csv``.

    Returns:
        ``frames (T,)``, ``times (T,)``, ``link_names`` (L), ``velocity (T, L, 3)``, ``acceleration (T, L, 3)``.

    Raises:
        TorchtrackError: missing file, wrong header, malformed numbers, a link missing from a frame.
    """
    from torchtrack.io.results import KINEMATICS_COLUMNS

    path = Path(path)
    if not path.is_file():
        raise TorchtrackError(path, "missing file" if not path.exists() else "not a file")
    try:
        with open(path, encoding="utf-8", newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TorchtrackError(path, f"malformed CSV ({exc})") from None
    if tuple(header) != KINEMATICS_COLUMNS:
        raise TorchtrackError(path, f"header must be {','.join(KINEMATICS_COLUMNS)}")
    frame_pos: dict[int, int] = {}
    link_pos: dict[str, int] = {}
    times: list[float] = []
    cells: dict[tuple[int, int], list[float]] = {}
    for line, r in rows:
        if len(r) != len(KINEMATICS_COLUMNS):
            raise TorchtrackError(path, f"line {line}: {len(r)} fields, the header has {len(KINEMATICS_COLUMNS)}")
        try:
            fr = int(r[0])
            vals = [float(v) for v in (r[1], *r[3:])]
        except ValueError:
            raise TorchtrackError(path, f"line {line}: a field is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise TorchtrackError(path, f"line {line}: a number is not finite")
        i = frame_pos.setdefault(fr, len(frame_pos))
        if i == len(times):
            times.append(vals[0])
        j = link_pos.setdefault(r[2].strip(), len(link_pos))
        cells[(i, j)] = vals[1:]
    if not rows:
        raise TorchtrackError(path, "no data rows")
    T, L = len(frame_pos), len(link_pos)
    if len(cells) != T * L:
        raise TorchtrackError(path, "some frame lacks some link")
    data = np.array([[cells[(i, j)] for j in range(L)] for i in range(T)], dtype=np.float64)
    return np.array(list(frame_pos), dtype=np.int64), np.array(times), tuple(link_pos), data[..., :3], data[..., 3:]


@dataclass(frozen=True)
class LinkSeries:
    """The plotted series of one link.

    Attributes:
        link: the link's name.
        frames: ``(T,)`` frame numbers.
        times: ``(T,)`` seconds.
        position: ``(T, 3)`` world position (``links.csv``), metres.
        velocity: ``(T, 3)`` (``kinematics.csv``), m/s.
        acceleration: ``(T, 3)`` (``kinematics.csv``), m/s^2.
        truth_times: ``(T',)`` seconds of the ground truth over the same frame range, or ``None``.
        truth_position, truth_velocity, truth_acceleration: ``(T', 3)`` ground truth (the
            derivatives are the same finite differences as ``kinematics.csv``'s), or ``None``.
    """

    link: str
    frames: np.ndarray
    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    truth_times: np.ndarray | None = None
    truth_position: np.ndarray | None = None
    truth_velocity: np.ndarray | None = None
    truth_acceleration: np.ndarray | None = None


def kinematics_series(
    inputs: PlaybackInputs, links: Sequence[str], frames: tuple[int, int] | None = None
) -> dict[str, LinkSeries]:
    """The series :func:`kinematics_figure` plots, for each of ``links``.

    Args:
        inputs: the checked result.
        links: link names (of ``links.csv``).
        frames: ``(start, end)`` frame range, end exclusive (default: all the result's frames).

    Raises:
        TorchtrackError: an unknown link; ``kinematics.csv`` disagrees with ``links.csv``.
    """
    from torchtrack.io.results import finite_differences

    kin_path = inputs.result / "kinematics.csv"
    kf, kt, knames, vel, acc = read_kinematics_csv(kin_path)
    lt = inputs.links
    for name in links:
        if name not in lt.link_names:
            raise TorchtrackError(
                inputs.result / "links.csv", f"no link {name!r}; links are {', '.join(lt.link_names)}"
            )
        if name not in knames:
            raise TorchtrackError(kin_path, f"no link {name!r}")
    if not np.array_equal(kf, lt.frames):
        raise TorchtrackError(kin_path, "its frames differ from those of links.csv")
    lo, hi = (int(lt.frames[0]), int(lt.frames[-1]) + 1) if frames is None else frames
    keep = (lt.frames >= lo) & (lt.frames < hi)
    gt = inputs.session.ground_truth()
    gtl = None if gt is None else gt.links
    out = {}
    for name in links:
        j, kj = lt.link_names.index(name), knames.index(name)
        truth: dict[str, np.ndarray | None] = dict(
            truth_times=None, truth_position=None, truth_velocity=None, truth_acceleration=None
        )
        if gtl is not None and name in gtl.link_names:
            g = gtl.link_names.index(name)
            gv, ga = finite_differences(gtl.times, gtl.positions[:, g])
            gk = (gtl.frames >= lo) & (gtl.frames < hi)
            truth = dict(
                truth_times=gtl.times[gk], truth_position=gtl.positions[gk, g], truth_velocity=gv[gk],
                truth_acceleration=ga[gk],
            )
        out[name] = LinkSeries(
            link=name, frames=lt.frames[keep], times=lt.times[keep], position=lt.positions[keep, j],
            velocity=vel[keep, kj], acceleration=acc[keep, kj], **truth,
        )
    return out


def kinematics_figure(series: LinkSeries):
    """A matplotlib :class:`~matplotlib.figure.Figure` (Agg, no pyplot) of one link's kinematics.

    Left column: position (in millimetres about the estimate's mean position), velocity
    (m/s) and acceleration (m/s^2) against time, in axes with gid ``"position"``,
    ``"velocity"``, ``"acceleration"``; lines labelled ``x``/``vx``/``ax``..., the ground
    truth dashed with the suffix `` truth``. Right column: the path in the top (x-y),
    front (x-z) and side (y-z) planes, in millimetres about the same mean.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 8), dpi=100, layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=(2.2, 1))
    centre = series.position.mean(0)
    about = ", ".join(f"{v:.3f}" for v in centre)
    rel_truth = None if series.truth_position is None else (series.truth_position - centre) * 1000.0
    rows = (
        ("position", "", f"position − ({about}) m, in mm", (series.position - centre) * 1000.0, rel_truth),
        ("velocity", "v", "velocity (m/s)", series.velocity, series.truth_velocity),
        ("acceleration", "a", "acceleration (m/s²)", series.acceleration, series.truth_acceleration),
    )
    first = None
    left = []
    for r, (gid, prefix, ylabel, est, truth) in enumerate(rows):
        ax = fig.add_subplot(gs[r, 0], sharex=first)
        first = first or ax
        left.append(ax)
        ax.set_gid(gid)
        for j, comp in enumerate("xyz"):
            ax.plot(series.times, est[:, j], color=f"C{j}", lw=1.4, label=f"{prefix}{comp}")
            if truth is not None:
                ax.plot(series.truth_times, truth[:, j], color=f"C{j}", lw=1.0, ls="--", label=f"{prefix}{comp} truth")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if r == 0:
            ax.legend(ncol=6 if truth is not None else 3, fontsize=8, loc="best")
    left[-1].set_xlabel("time (s)")
    for r, (name, i, j) in enumerate((("top view", 0, 1), ("front view", 0, 2), ("side view", 1, 2))):
        ax = fig.add_subplot(gs[r, 1])
        ax.set_gid(f"path_{name.split()[0]}")
        p = (series.position - centre) * 1000.0
        ax.plot(p[:, i], p[:, j], color="tab:red", lw=1.2, label="estimate")
        if series.truth_position is not None:
            g = (series.truth_position - centre) * 1000.0
            ax.plot(g[:, i], g[:, j], color="0.3", lw=1.0, ls="--", label="truth")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if r == 0:
            ax.legend(fontsize=8)
    fig.suptitle(f"{series.link}: trajectory, velocity and acceleration")
    return fig


# ----------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------
def _rate(fps: float) -> Fraction:
    return Fraction(float(fps)).limit_denominator(1001)


@contextmanager
def _video(path: Path, fps: float, crf: int = 20) -> Iterator[Callable[[np.ndarray], None]]:
    """``with _video(path, fps) as add: add(rgb)...``: an H.264 MP4 (yuv420p) written atomically."""
    import av

    with atomic_target(path, suffix=".mp4") as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
        stream = None

        def add(rgb: np.ndarray) -> None:
            nonlocal stream
            if stream is None:
                h, w = rgb.shape[:2]
                stream = container.add_stream("libx264", rate=_rate(fps))
                stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                stream.options = {"crf": str(crf)}
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)

        yield add
        if stream is None:
            raise ValueError(f"{path}: no frames to write")
        for packet in stream.encode():
            container.mux(packet)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    with atomic_target(path, suffix=".png") as tmp:
        Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG")


def _safe_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


@dataclass
class PlaybackReport:
    """What :func:`render_playback` wrote.

    Attributes:
        folder: ``OUT/playback``.
        files: every file written.
        frames: the frames drawn (in the videos, or the stills alone with ``video=False``).
        seconds: wall-clock seconds per stage: ``overlay`` (re-deriving and drawing every camera),
            ``model`` (rendering), ``encode`` (video encoding and PNG writing), ``kinematics``.
        frames_drawn: frames drawn per stage.
    """

    folder: Path
    files: list[Path] = field(default_factory=list)
    frames: list[int] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    frames_drawn: dict[str, int] = field(default_factory=dict)

    def per_frame(self, stage: str) -> float | None:
        """Seconds per frame of a stage (``None`` if it drew nothing)."""
        n = self.frames_drawn.get(stage, 0)
        return self.seconds.get(stage, 0.0) / n if n else None


def render_playback(
    session_dir: str | os.PathLike,
    result_dir: str | os.PathLike,
    *,
    frames: tuple[int, int] | None = None,
    cameras: Sequence[str] | None = None,
    links: Sequence[str] | None = None,
    stills: Sequence[int] | None = None,
    video: bool = True,
    fps: float | None = None,
    overwrite: bool = False,
    view: tuple[float, float] | None = None,
    elevation: float = 15.0,
    view_size: tuple[int, int] = (640, 480),
    what: Sequence[str] = _WHAT,
    progress: bool = False,
) -> PlaybackReport:
    """Write the playback of a result folder into ``result_dir/playback/``.

    Args:
        session_dir: the session that was tracked.
        result_dir: the result folder of ``torchtrack track``.
        frames: ``(start, end)`` frame range, end exclusive (default: every frame of the result).
        cameras: cameras to overlay (default: all).
        links: links to plot (default: :func:`landmark_links`).
        stills: frames written as PNG (default: the first, middle and last of the range).
        video: write the MP4s (else only the stills and plots).
        fps: frame rate of the videos (default: the session's).
        overwrite: replace files from an earlier playback.
        view: fixed ``(azimuth, elevation)`` in degrees of the model animation (azimuth from world +x
            towards +y, see :meth:`ModelRenderer.camera`); default: one turn over the range from
            azimuth 0 at ``elevation``.
        elevation: elevation of the orbit, degrees.
        view_size: ``(width, height)`` of the model animation.
        what: any of ``"overlay"``, ``"model"``, ``"kinematics"``.
        progress: show a progress bar.

    Raises:
        TorchtrackError: bad inputs (see :func:`load_playback`), an unknown camera or link, a frame
            range or still outside the result, a file that exists without ``overwrite``.
    """
    inputs = load_playback(session_dir, result_dir)
    s = inputs.session
    rf = inputs.frames
    what = tuple(what)
    bad = [w for w in what if w not in _WHAT]
    if bad or not what:
        raise TorchtrackError(None, f"unknown output {bad[0] if bad else ''!r}; choose from {', '.join(_WHAT)}")
    if frames is None:
        lo, hi = int(rf[0]), int(rf[-1]) + 1
    else:
        lo, hi = int(frames[0]), int(frames[1])
        if not (rf[0] <= lo < hi <= rf[-1] + 1):
            raise TorchtrackError(
                inputs.result / "joints.csv",
                f"frame range {lo}..{hi} is outside the result's frames {rf[0]}..{rf[-1] + 1}",
            )
    sel_frames = [int(f) for f in rf if lo <= f < hi]
    if not sel_frames:
        raise TorchtrackError(inputs.result / "joints.csv", f"holds no frame in {lo}..{hi}")
    if stills is None:
        stills = sorted({sel_frames[0], sel_frames[len(sel_frames) // 2], sel_frames[-1]})
    stills = sorted({int(k) for k in stills})
    off = [k for k in stills if k not in sel_frames]
    if off:
        raise TorchtrackError(inputs.result / "joints.csv", f"still frame {off[0]} is not a result frame in {lo}..{hi}")
    cams = tuple(s.camera_names if cameras is None else cameras)
    for c in cams:
        if c not in s.camera_names:
            raise TorchtrackError(
                s.root / "calibration.toml", f"no camera named {c!r}; cameras are {', '.join(s.camera_names)}"
            )
    links = tuple(landmark_links(s.urdf) if links is None else links)
    for name in links:
        if name not in inputs.links.link_names:
            raise TorchtrackError(
                inputs.result / "links.csv", f"no link {name!r}; links are {', '.join(inputs.links.link_names)}"
            )
    fps = s.fps if fps is None else float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise TorchtrackError(None, f"--fps must be a positive number, got {fps}")
    w, h = int(view_size[0]), int(view_size[1])
    if w < 16 or h < 16 or w * h > 1 << 26:
        raise TorchtrackError(None, f"the view size must be at least 16x16 pixels and at most 64 Mpx, got {w}x{h}")

    folder = inputs.result / "playback"
    plan: list[Path] = []
    if "overlay" in what:
        for c in cams:
            if video:
                plan.append(folder / f"overlay_{_safe_name(c)}.mp4")
            plan += [folder / f"overlay_{_safe_name(c)}_{k:06d}.png" for k in stills]
    if "model" in what:
        if video:
            plan.append(folder / "model.mp4")
        plan += [folder / f"model_{k:06d}.png" for k in stills]
    if "kinematics" in what:
        plan += [folder / f"kinematics_{_safe_name(n)}.png" for n in links]
    if len(set(plan)) != len(plan):
        raise TorchtrackError(folder, "two cameras or links share a file name after sanitising")
    if not overwrite:
        exists = next((p for p in plan if p.exists()), None)
        if exists is not None:
            raise TorchtrackError(exists, "exists; pass --overwrite to replace the playback")

    report = PlaybackReport(folder, frames=sel_frames if video else list(stills))
    drawn = sel_frames if video else list(stills)
    still_set = set(stills)
    folder.mkdir(parents=True, exist_ok=True)

    def bar(total: int, desc: str):
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=desc, unit="frame", disable=not progress)

    if "overlay" in what:
        renderer = OverlayRenderer(inputs, cams)
        sizes = {c: s.camera_size(c) for c in cams}
        t_draw = t_io = 0.0
        with ExitStack() as stack, bar(len(drawn), "overlays") as pbar:
            sinks = {}
            if video:
                for c in cams:
                    p = folder / f"overlay_{_safe_name(c)}.mp4"
                    sinks[c] = stack.enter_context(_video(p, fps))
            for k in drawn:
                t0 = time.perf_counter()
                images = {ov.camera: draw_overlay(ov, renderer.part_names, sizes[ov.camera], s.fps)
                          for ov in renderer.analyse(k)}
                t1 = time.perf_counter()
                for c in cams:
                    if video:
                        sinks[c](images[c])
                    if k in still_set:
                        p = folder / f"overlay_{_safe_name(c)}_{k:06d}.png"
                        _write_png(p, images[c])
                        report.files.append(p)
                t_draw += t1 - t0
                t_io += time.perf_counter() - t1
                pbar.update(1)
        if video:
            report.files += [folder / f"overlay_{_safe_name(c)}.mp4" for c in cams]
        report.seconds["overlay"] = t_draw
        report.seconds["encode"] = report.seconds.get("encode", 0.0) + t_io
        report.frames_drawn["overlay"] = len(drawn)
        model = renderer.model
    else:
        model = None

    if "model" in what:
        if model is None:
            import torch

            model = s.load_model(node_budget=4, dtype=torch.float64)
        lt = inputs.links
        gt = s.ground_truth()
        gtl = None if gt is None else gt.links
        mr = ModelRenderer(model, lt.link_names, (w, h), edges=None)
        poses = lt.poses()
        rows = {int(f): i for i, f in enumerate(lt.frames)}
        mr.fit(poses[[rows[k] for k in sel_frames]])
        if gtl is not None:
            mr.edges = _skeleton_edges(s.urdf, gtl.link_names)
            gt_rows = {int(f): i for i, f in enumerate(gtl.frames)}
            gt_poses = gtl.poses()
        t_draw = t_io = 0.0
        n = len(sel_frames)
        with ExitStack() as stack, bar(len(drawn), "model") as pbar:
            add = stack.enter_context(_video(folder / "model.mp4", fps)) if video else None
            for k in drawn:
                t0 = time.perf_counter()
                i = sel_frames.index(k)
                az, el = view if view is not None else (360.0 * i / max(n, 1), elevation)
                skel = gt_poses[gt_rows[k]] if gtl is not None and k in gt_rows else None
                text = [f"frame {k}  t {k / s.fps:.2f} s", f"azimuth {az % 360:.0f}  elevation {el:.0f}"]
                if skel is not None:
                    text.append("white: ground-truth skeleton")
                img = mr.render(poses[rows[k]], az, el, skeleton=skel, lines=text)
                t1 = time.perf_counter()
                if add is not None:
                    add(img)
                if k in still_set:
                    p = folder / f"model_{k:06d}.png"
                    _write_png(p, img)
                    report.files.append(p)
                t_draw += t1 - t0
                t_io += time.perf_counter() - t1
                pbar.update(1)
        if video:
            report.files.append(folder / "model.mp4")
        report.seconds["model"] = t_draw
        report.seconds["encode"] = report.seconds.get("encode", 0.0) + t_io
        report.frames_drawn["model"] = len(drawn)

    if "kinematics" in what and links:
        t0 = time.perf_counter()
        for name, series in kinematics_series(inputs, links, (lo, hi)).items():
            p = folder / f"kinematics_{_safe_name(name)}.png"
            fig = kinematics_figure(series)
            with atomic_target(p, suffix=".png") as tmp:
                fig.savefig(tmp, format="png")
            report.files.append(p)
        report.seconds["kinematics"] = time.perf_counter() - t0
    return report


# ----------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------
def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return names


def _frame_list(text: str) -> tuple[int, ...]:
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated frame numbers or 'none', got {text!r}") from None


def _what(text: str) -> tuple[str, ...]:
    names = _names(text)
    bad = [n for n in names if n not in _WHAT]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown output(s) {', '.join(bad)}; choose from {', '.join(_WHAT)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's arguments."""
    parser.add_argument("session", help="session folder that was tracked")
    parser.add_argument("out", help="result folder written by 'torchtrack track' (output goes to OUT/playback/)")
    parser.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="frame range, END exclusive")
    parser.add_argument(
        "--cameras", type=_names, metavar="NAMES", help="comma-separated cameras to overlay (default all)"
    )
    parser.add_argument(
        "--links", type=_names, metavar="NAMES",
        help="comma-separated links to plot (default: the landmarks, e.g. fingertips and chin)",
    )
    parser.add_argument(
        "--stills", type=_frame_list, metavar="FRAMES",
        help="comma-separated frames written as PNG, or 'none' (default: first, middle and last)",
    )
    parser.add_argument("--only", type=_what, metavar="WHAT", help="comma-separated subset of overlay,model,kinematics")
    parser.add_argument("--no-video", action="store_true", help="write only the stills and plots, no MP4")
    parser.add_argument("--fps", type=float, help="frame rate of the videos (default: the session's)")
    parser.add_argument(
        "--view", nargs=2, type=float, metavar=("AZIMUTH", "ELEVATION"),
        help="fixed viewpoint of the model animation, degrees (azimuth from world +x towards +y; default: one orbit)",
    )
    parser.add_argument(
        "--view-size", nargs=2, type=int, default=(640, 480), metavar=("W", "H"), help="model animation size"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace files of an earlier playback")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    report = render_playback(
        args.session, args.out, frames=None if args.frames is None else tuple(args.frames), cameras=args.cameras,
        links=args.links, stills=args.stills, video=not args.no_video, fps=args.fps, overwrite=args.overwrite,
        view=None if args.view is None else tuple(args.view), view_size=tuple(args.view_size),
        what=args.only or _WHAT, progress=not args.no_progress,
    )
    print(f"wrote {len(report.files)} files to {report.folder}")
    for stage, label in (("overlay", "overlays"), ("model", "model animation")):
        per = report.per_frame(stage)
        if per is not None:
            print(f"{label}: {1000 * per:.1f} ms/frame over {report.frames_drawn[stage]} frames")
    if report.seconds.get("encode"):
        print(f"encoding and writing: {report.seconds['encode']:.2f} s")
    return 0
