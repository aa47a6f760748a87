"""Overlays, one per camera: the estimated model's occluding contour, the image contour and the
forces, re-derived with the tracker's own components (:class:`OverlayRenderer`, :func:`draw_overlay`)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from torchtrack.errors import TorchtrackError
from torchtrack.playback.inputs import PlaybackInputs
from torchtrack.playback.style import _DIM, _IMAGE_CONTOUR, _MUTED, _PANEL_BG, _TEXT, _font, force_colour, part_colour

__all__ = ["CameraOverlay", "OverlayRenderer", "overlay_size", "draw_overlay"]


@dataclass(frozen=True)
class CameraOverlay:
    """What an overlay shows for one camera at one frame (pixels as measured, distortion included).

    Attributes:
        camera: the camera's name.
        frame: the frame number.
        image: ``(H, W)`` float32 in [0, 1] (the frame, ``(3, H, W)`` RGB for a run in colour, or the mask of a
            session with masks), or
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
        self.colour = cfg.evidence.colour  # the run's own inputs: its evidence is re-derived as it was
        backgrounds = [[None if s.has_masks else torch.from_numpy(s.background(c, colour=self.colour))
                        for c in self.camera_names]]
        known = [[None if s.has_masks else s.background_known(c) for c in self.camera_names]]
        self.tracker = Tracker(self.model, cams, cfg, s.fps, root, backgrounds, known=known)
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
            return torch.from_numpy(s.frame(cam, k, colour=self.colour))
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
        dim = np.rint(np.clip(ov.image, 0.0, 1.0) * (255.0 * _DIM)).astype(np.uint8)
        rgb = np.ascontiguousarray(np.moveaxis(dim, 0, -1)) if dim.ndim == 3 else np.repeat(dim[..., None], 3, axis=2)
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
