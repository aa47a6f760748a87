"""SelectCameras: which cameras each body part takes its forces from.

The selection is a pluggable step. The built-in policies:

* ``"all"``: every camera for every part;
* ``"visible"``: the cameras from which a part is visible (visibility index at least
  ``min_visibility``), at most ``max_cameras`` of them, the most visible first;
* ``"active"``: the paper's ordering phase. A part is visible from a camera when its
  visibility index, from the soft rasteriser, is at least ``min_visibility``; the visible
  cameras are ordered by the observability index of the part's predicted motion (the area
  swept between its current and predicted occluding contours) and the best ``max_cameras``
  are used.
"""

from __future__ import annotations

import torch

__all__ = ["CameraSelector", "select_cameras", "part_contours", "motion_observability"]


def part_contours(appearance, node_part: torch.Tensor, n_parts: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each part's occluding-contour nodes in every camera, ordered into closed polylines.

    Returns:
        points: (B, C, P, K, 2) pixels, and mask: (B, C, P, K) (valid nodes first).
    """
    from torchtrack.observability import order_contour

    B, C, N, _ = appearance.uv.shape
    counts = torch.bincount(node_part, minlength=n_parts)
    K = int(counts.max()) if N else 0
    pts = appearance.uv.new_zeros(B, C, n_parts, K, 2)
    mask = torch.zeros(B, C, n_parts, K, dtype=torch.bool, device=appearance.uv.device)
    for p in range(n_parts):
        idx = torch.nonzero(node_part == p).flatten()
        pts[:, :, p, : len(idx)] = appearance.uv[:, :, idx]
        mask[:, :, p, : len(idx)] = appearance.contour[:, :, idx]
    return order_contour(pts, mask)


def motion_observability(current, predicted, node_part: torch.Tensor, n_parts: int) -> torch.Tensor:
    """(B, C, P) observability index of the motion from the ``current`` to the ``predicted`` appearance."""
    from torchtrack.observability import observability_index

    cur, cur_mask = part_contours(current, node_part, n_parts)
    pred, pred_mask = part_contours(predicted, node_part, n_parts)
    return observability_index(cur, pred, cur_mask, pred_mask)


def select_cameras(
    appearance,
    settings,
    *,
    visibility: torch.Tensor | None = None,
    observability: torch.Tensor | None = None,
) -> torch.Tensor:
    """The cameras selected by every part.

    Args:
        appearance: the :class:`~torchtrack.appearance.Appearance` of the predicted state.
        settings: :class:`~torchtrack.config.SelectionSettings`.
        visibility: (B, C, P) visibility indices (default: the appearance's coarse node-count index).
        observability: (B, C, P) observability indices; used by ``"active"`` to order the visible
            cameras (without it they are ordered by visibility).

    Returns:
        (B, C, P) bool: ``mask[b, c, p]`` when part p takes forces from camera c.
    """
    vi = appearance.part_visibility if visibility is None else visibility  # (B, C, P)
    if settings.method == "all":
        return torch.ones_like(vi, dtype=torch.bool)
    visible = vi >= settings.min_visibility
    C = vi.shape[1]
    m = min(settings.max_cameras, C)
    if m < C:
        score = vi if settings.method == "visible" or observability is None else observability
        score = torch.where(visible, score.to(vi.dtype), torch.full_like(vi, -1.0))
        rank = torch.argsort(torch.argsort(-score, dim=1), dim=1)  # 0 = best
        visible = visible & (rank < m)
    return visible


class CameraSelector:
    """SelectCameras for one model and rig, with what it keeps between frames (mesh tensors).

    Args:
        model: the :class:`~torchtrack.model.BodyModel`.
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        settings: :class:`~torchtrack.config.SelectionSettings`.
        root: (4, 4) or (B, 4, 4) root pose.
    """

    def __init__(self, model, cameras, settings, root: torch.Tensor) -> None:
        self.model, self.cameras, self.settings, self.root = model, cameras, settings, root
        self._meshes = None

    def __call__(self, predicted, q: torch.Tensor, current=None):
        """The cameras each part takes forces from, with the indices behind the choice.

        Args:
            predicted: the :class:`~torchtrack.appearance.Appearance` of the predicted state ``q``.
            q: (B, D) predicted joint values.
            current: the appearance at the last updated state (None on the first frame).

        Returns:
            mask (B, C, P), visibility (B, C, P) and observability (B, C, P) or None.
        """
        sel = self.settings
        if sel.method != "active":
            return select_cameras(predicted, sel), predicted.part_visibility, None
        from torchtrack.raster import RasterSettings, model_visibility, part_meshes_tensors

        if self._meshes is None:
            self._meshes = part_meshes_tensors(self.model, 1000)
        with torch.no_grad():
            vi = model_visibility(
                self.model, self.cameras, q, self.root, meshes=self._meshes,
                settings=RasterSettings(sigma_px=max(0.5, 0.5 / sel.raster_scale), raster_scale=sel.raster_scale),
            ).index.to(q.dtype)
        oi = None
        if current is not None and current.uv.shape[0] == q.shape[0]:
            oi = motion_observability(current, predicted, self.model.node_part, vi.shape[-1])
        return select_cameras(predicted, sel, visibility=vi, observability=oi), vi, oi
