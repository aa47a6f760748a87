"""SelectCameras: which cameras each body part takes its forces from.

Visibility here, under every method, is the part-box raster's index
(:func:`~torchtrack.raster.part_box.model_part_box_visibility`: visible over unoccluded projected
area, a hard raster over each part's projected box), the tracker's only visibility index; the
differentiable soft rasteriser (:mod:`torchtrack.raster.soft`) does not run here.

The selection is a pluggable step. The built-in policies:

* ``"all"``: every camera for every part;
* ``"visible"``: the cameras from which a part is visible (its visibility index at least
  ``min_visibility``), at most ``max_cameras`` of them, the most visible first;
* ``"active"``: the paper's ordering phase. A part is visible from a camera when its visibility
  index is at least ``min_visibility`` (with hysteresis); the visible cameras are ordered by the
  observability index of the part's predicted motion (the area swept between its current and
  predicted occluding contours, :mod:`torchtrack.observability`) and the best ``max_cameras`` are
  used. With ``min_observability`` > 0, a visible camera whose view of the
  predicted motion is degenerate (its index below that fraction of the part's best camera's) is
  dropped too, but never one of the ``keep_observant`` (3) most observant. It is off by default: a
  camera looking along a forearm sees little of its predicted motion, yet its outline still pins the
  forearm across its axis, and dropping it lost the arm on the degenerate rig of the ablation.

The tracker passes the resulting (B, C, P) mask to :func:`~torchtrack.matching.match_points`: a
camera's contour points can only be matched to nodes of the parts that selected it.
"""

from __future__ import annotations

import torch

__all__ = ["CameraSelector", "select_cameras", "part_contours", "motion_observability"]


def part_contours(
    appearance, node_part: torch.Tensor, n_parts: int, *, bins: int | None = 64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each part's occluding-contour nodes in every camera, ordered into closed polylines.

    Args:
        appearance: an :class:`~torchtrack.appearance.Appearance`.
        node_part: (N,) part of every node.
        n_parts: P.
        bins: thin each part's band of contour nodes to its outermost node in each of ``bins``
            angular sectors (:func:`~torchtrack.observability.outline_by_angle`), slot ``s`` holding
            sector ``s`` (an empty sector, a hidden stretch of the outline, is an invalid slot);
            ``None`` keeps every contour node, ordered by angle, valid nodes first.

    Returns:
        points: (B, C, P, K, 2) pixels, and mask: (B, C, P, K); K is ``bins``, or the largest number of
        contour nodes of a part in a camera.
    """
    from torchtrack.observability import order_contour, outline_by_angle

    B, C, N, _ = appearance.uv.shape
    dev = appearance.uv.device
    node_part = node_part.to(dev)
    counts = torch.bincount(node_part, minlength=n_parts)
    Kp = int(counts.max()) if N else 0
    # (P, Kp) node indices of every part
    perm = torch.argsort(node_part, stable=True)
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(Kp, device=dev)
    idx = perm[(start[:, None] + slot[None]).clamp(max=max(N - 1, 0))]  # beyond a part's count: masked
    mask = appearance.contour[:, :, idx] & (slot[None] < counts[:, None])  # (B, C, P, Kp)
    K = int(mask.sum(-1).max()) if mask.numel() else 0
    first = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)[..., :K]  # contour nodes first
    mask = torch.gather(mask, -1, first)
    nodes = torch.gather(idx.expand(B, C, -1, -1), -1, first)  # (B, C, P, K)
    flat = (torch.arange(B * C, device=dev).view(B, C, 1, 1) * N + nodes).reshape(-1)
    pts = appearance.uv.reshape(B * C * N, 2).index_select(0, flat).view(B, C, n_parts, K, 2)
    if bins is not None:
        return outline_by_angle(pts, mask, bins=bins, compact=False)
    return order_contour(pts, mask)


def motion_observability(
    current, predicted, node_part: torch.Tensor, n_parts: int, *, bins: int | None = 64
) -> torch.Tensor:
    """(B, C, P) observability index of the motion from the ``current`` to the ``predicted`` appearance.

    ``bins``: see :func:`part_contours`; with sectors, hidden stretches of an outline (empty
    sectors) are gaps that no quad bridges.
    """
    from torchtrack.observability import observability_index

    cur, cur_mask = part_contours(current, node_part, n_parts, bins=bins)
    pred, pred_mask = part_contours(predicted, node_part, n_parts, bins=bins)
    return observability_index(cur, pred, cur_mask, pred_mask, gaps=bins is not None)


def select_cameras(
    visibility: torch.Tensor,
    settings,
    *,
    observability: torch.Tensor | None = None,
    previous: torch.Tensor | None = None,
) -> torch.Tensor:
    """The cameras selected by every part.

    Args:
        visibility: (B, C, P) visibility indices of the predicted state.
        settings: :class:`~torchtrack.config.SelectionSettings`: the method, ``min_visibility``,
            ``max_cameras``, ``release_visibility``, and for ``"active"`` ``min_observability`` (a visible
            camera whose observability is below this fraction of the part's most observant visible
            camera, a degenerate view of the predicted motion, is dropped; 0 keeps them all) and
            ``keep_observant`` (this many of a part's most observant visible cameras are never dropped
            as degenerate).
        observability: (B, C, P) observability indices; ``"active"`` orders the visible cameras by it
            (without it, by visibility) and keeps the best ``max_cameras``.
        previous: (B, C, P) the cameras selected at the previous frame: ``"active"`` keeps them visible
            while their visibility index stays at least ``release_visibility`` (hysteresis: a part
            sliding behind another keeps a view that still constrains it).

    Returns:
        (B, C, P) bool: ``mask[b, c, p]`` when part p takes forces from camera c.

    Example:
        >>> from torchtrack.config import SelectionSettings
        >>> vi = torch.tensor([[[0.9], [0.1], [0.8], [0.7]]])  # (B, C, P) = (1, 4, 1)
        >>> oi = torch.tensor([[[30.0], [90.0], [60.0], [2.0]]])
        >>> s = SelectionSettings(method="active", max_cameras=2)
        >>> select_cameras(vi, s, observability=oi)[0, :, 0].tolist()
        [True, False, True, False]
    """
    vi = visibility  # (B, C, P)
    if settings.method == "all":
        return torch.ones_like(vi, dtype=torch.bool)
    visible = vi >= settings.min_visibility
    if settings.method == "active" and previous is not None and previous.shape == vi.shape:
        visible = visible | (previous & (vi >= min(settings.release_visibility, settings.min_visibility)))
    active = settings.method == "active" and observability is not None
    if active and settings.min_observability > 0:
        oi = torch.where(visible, observability.to(vi.dtype), torch.full_like(vi, -1.0))
        best = oi.amax(1, keepdim=True)
        rank = torch.argsort(torch.argsort(-oi, dim=1, stable=True), dim=1)
        visible = visible & ((oi >= settings.min_observability * best) | (rank < settings.keep_observant))
    C = vi.shape[1]
    m = min(settings.max_cameras, C)
    if m < C:
        score = observability.to(vi.dtype) if active else vi
        score = torch.where(visible, score, torch.full_like(vi, -1.0))
        rank = torch.argsort(torch.argsort(-score, dim=1, stable=True), dim=1)  # 0 = best
        visible = visible & (rank < m)
    return visible


class CameraSelector:
    """SelectCameras for one model and rig.

    Every method takes the visibility index from the part-box raster
    (:func:`~torchtrack.raster.part_box.model_part_box_visibility`: ``grid x grid`` samples over each
    part's projected box, on meshes decimated to ``max_faces_per_part``, built once). ``"active"``
    adds the observability index of the motion from the last updated state's appearance to the
    predicted one, on part outlines thinned to ``bins`` angular sectors, and the hysteresis of the
    last frame's choice. What a frame hands on to the next (that appearance and that choice) the
    caller passes in: the selector keeps nothing between calls.

    Args:
        model: the :class:`~torchtrack.model.BodyModel`.
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        settings: :class:`~torchtrack.config.SelectionSettings`.
        root: (4, 4) or (B, 4, 4) root pose.
        grid: samples per side of each part's box (default: the settings' ``raster_grid``).
        max_faces_per_part: mesh decimation of the visibility raster.
        bins: angular sectors of the outlines of the observability index.
    """

    def __init__(
        self,
        model,
        cameras,
        settings,
        root: torch.Tensor,
        *,
        grid: int | None = None,
        max_faces_per_part: int = 1000,
        bins: int = 64,
    ) -> None:
        self.model, self.cameras, self.settings, self.root = model, cameras, settings, root
        self.grid = int(settings.raster_grid if grid is None else grid)
        self.max_faces_per_part, self.bins = max_faces_per_part, bins
        self._meshes = None

    @property
    def meshes(self):
        """The decimated part meshes (:class:`~torchtrack.raster.meshes.PartMeshes`), built on first use."""
        if self._meshes is None:
            from torchtrack.raster.meshes import part_meshes_tensors

            self._meshes = part_meshes_tensors(self.model, self.max_faces_per_part)
        return self._meshes

    def visibility(self, q: torch.Tensor) -> torch.Tensor:
        """(B, C, P) visibility indices of the model posed at ``q: (B, D)`` (part-box raster)."""
        from torchtrack.raster.part_box import model_part_box_visibility

        r = model_part_box_visibility(self.model, self.cameras, q, self.root, meshes=self.meshes, grid=self.grid)
        return r.index.to(q.dtype)

    def __call__(self, predicted, q: torch.Tensor, current=None, previous: torch.Tensor | None = None):
        """The cameras each part takes forces from, with the indices behind the choice.

        Args:
            predicted: the :class:`~torchtrack.appearance.Appearance` of the predicted state ``q``.
            q: (B, D) predicted joint values.
            current: the appearance at the last updated state (None on the first frame).
            previous: (B, C, P) the cameras selected at the last frame (None on the first frame): the
                visibility hysteresis of ``"active"``.

        Returns:
            mask (B, C, P), visibility (B, C, P) and observability (B, C, P) or None.
        """
        sel = self.settings
        vi = self.visibility(q)
        if sel.method != "active":
            return select_cameras(vi, sel), vi, None
        oi = None
        if current is not None and current.uv.shape[0] == q.shape[0]:
            with torch.no_grad():
                oi = motion_observability(current, predicted, self.model.node_part, vi.shape[-1], bins=self.bins)
        return select_cameras(vi, sel, observability=oi, previous=previous), vi, oi
