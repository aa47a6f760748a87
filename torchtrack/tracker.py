"""The motion-estimation loop (the paper's MotionEstimation procedure), batched.

::

    procedure MotionEstimation(startT, endT, M, u_start, P_start)
        u(t_k|t_k) <- u_start; P(t_k|t_k) <- P_start
        while t_k < endT:
            u(t_k+1|t_k), P(t_k+1|t_k) <- Predict(u(t_k|t_k), P(t_k|t_k))
            SynthesizeAppearance(u(t_k+1|t_k))
            {BC_1 .. BC_m} <- SelectCameras(u(t_k+1|t_k), M)
            MatchAndMeasure(u(t_k+1|t_k), {BC_1 .. BC_m})
            StateUpdate(u(t_k+1|t_k), P(t_k|t_k), P(t_k+1|t_k))
            t_k <- t_k + 1

:meth:`Tracker.motion_estimation` is that loop; each procedure is one method, with its
home in a module of its own (:mod:`torchtrack.filter`, :mod:`torchtrack.appearance`,
:mod:`torchtrack.selection`, :mod:`torchtrack.matching`, :mod:`torchtrack.evidence`).
The batch dimension B holds sessions (any other batch of states, such as hypotheses,
goes through the same code). The filter, the appearance and the matching run on the
model's device; image evidence runs on the CPU.

Batch elements may also differ in their settings (a config sweep): each gets its own
:class:`~torchtrack.config.TrackerConfig`, in which only the keys of
:data:`PER_BATCH_SETTINGS` may differ. Elements may share an image source (``sources``):
the frames of a source are decoded once, and its image evidence is extracted once per
camera, in the union of its elements' regions of interest, for all elements that share
the evidence settings.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from torchtrack.appearance import Appearance, OccluderPoints, synthesize_appearance
from torchtrack.config import TrackerConfig, config_to_dict
from torchtrack.filter import EKFState, UpdateResult, discretize, ekf_predict, iterated_update
from torchtrack.matching import ContourObservations, Matches, contour_measurements, match_points
from torchtrack.recovery import FrameViews, LossMemory, explain, manage_hypotheses, reacquire
from torchtrack.selection import CameraSelector

__all__ = ["FrameReport", "Tracker", "FrameSource", "initial_state", "PER_BATCH_SETTINGS", "shared_config"]

#: ``frame_source(k) -> images[s][c]``, one row per image source (per batch element unless the tracker
#: was given ``sources``): a float tensor (H, W) in [0, 1], or a string saying why there is no image
#: (a missing or corrupt frame).
FrameSource = Callable[[int], Sequence[Sequence[torch.Tensor | str]]]

#: The settings that may differ between the batch elements of one :class:`Tracker`, per config group.
#: They enter the filter and the matching as (B,) tensors, whether or not the elements agree (and the
#: evidence as one extraction per distinct value); every other setting is shared by the whole batch.
PER_BATCH_SETTINGS: dict[str, tuple[str, ...]] = {
    "filter": (
        "damping", "acc_std", "meas_std_px", "init_q_std", "init_qdot_std", "gate_chi2", "lost_nis", "lost_support",
        "huber", "common_offset_std_px", "search_damping",
    ),
    "matching": ("eps_scale", "max_distance_px"),
    "evidence": ("unsupported_weight",),
}


def shared_config(configs: Sequence[TrackerConfig]) -> TrackerConfig:
    """The settings a batch shares: ``configs[0]``, after checking that the configs differ only in
    :data:`PER_BATCH_SETTINGS`.

    Raises:
        ValueError: a setting outside :data:`PER_BATCH_SETTINGS` differs (the message names it), or
            ``configs`` is empty.
    """
    if not configs:
        raise ValueError("need at least one config")
    first = config_to_dict(configs[0])
    for b, cfg in enumerate(configs[1:], 1):
        d = config_to_dict(cfg)
        for group, values in first.items():
            per_batch = PER_BATCH_SETTINGS.get(group, ())
            for key, value in values.items():
                if key not in per_batch and d[group][key] != value:
                    raise ValueError(
                        f"batch element {b} differs from element 0 in {group}.{key} ({d[group][key]!r} != "
                        f"{value!r}), which cannot vary within a batch: track it in a separate run"
                    )
    return configs[0]


def _per_batch(
    configs: Sequence[TrackerConfig], group: str, key: str, like: torch.Tensor, *, square=False
) -> torch.Tensor:
    """(B,) one setting over the batch (squared with ``square``), in the dtype and on the device of
    ``like``, whether or not the elements agree."""
    values = [getattr(getattr(cfg, group), key) for cfg in configs]
    values = [float(v) ** 2 if square else float(v) for v in values]
    return torch.tensor(values, dtype=like.dtype, device=like.device)


@dataclass(frozen=True)
class InnerContours:
    """Internal occluding contours found from their nodes (:meth:`Tracker.observe_inner`).

    Attributes:
        obs: the contour points (B, C, S), their normals (the nodes' image normals) and k_z.
        node: (B, C, S) the node that found each point (0 where ``obs.mask`` is False).
    """

    obs: ContourObservations
    node: torch.Tensor


@dataclass
class FrameReport:
    """What happened at one frame, for every batch element.

    Attributes:
        frame: frame number.
        q: (B, D) estimate after the update.
        q_std: (B, D) posterior standard deviations.
        status: per batch element: ``"tracked"``, ``"predicted"`` (no usable image evidence: missing
            frames, empty silhouettes, subject out of view) or ``"lost"``: the innovation is far beyond
            its covariance (the update is refused and the state predicted through), or a part's model
            has left the observed silhouettes (the update is kept; the estimate is unreliable).
        notes: per batch element, per-camera remarks (missing frame, empty silhouette...).
        camera_mask: (B, C, P) the cameras each part selected.
        part_visibility: (B, C, P) visibility indices (the part-box raster, :mod:`torchtrack.raster.part_box`).
        observability: (B, C, P) observability indices of the predicted motion (``"active"`` selection).
        matches: the outline matches of the final iteration (None when no update ran).
        inner_matches: the internal occluding contours of the final iteration (None without).
        events: per batch element, the losses and re-acquisitions of parts at this frame (dicts with
            ``frame``, ``part``, ``event`` and the search's ``score`` and ``support``).
        best: (S,) the best row of every session when the elements are hypotheses (else (B,) 0..B-1).
        log_weights: (B,) the hypotheses' log weights (None without hypotheses).
        update: the filter's update result (None when no update ran).
        node_part: (N,) part of every node (to group forces by part).
        timings: seconds spent per procedure.
    """

    frame: int
    q: torch.Tensor
    q_std: torch.Tensor
    status: list[str]
    notes: list[list[str]]
    camera_mask: torch.Tensor
    part_visibility: torch.Tensor
    matches: Matches | None
    update: UpdateResult | None
    node_part: torch.Tensor
    timings: dict[str, float] = field(default_factory=dict)
    mean_nis: torch.Tensor | None = None
    observability: torch.Tensor | None = None
    inner_matches: Matches | None = None
    events: list[list[dict]] = field(default_factory=list)
    best: torch.Tensor | None = None
    log_weights: torch.Tensor | None = None


class Tracker:
    """Batched model-based tracker of one subject model seen by one calibrated rig.

    Args:
        model: the :class:`~torchtrack.model.BodyModel` (its dtype and device are the tracker's).
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        config: the :class:`~torchtrack.config.TrackerConfig` of the whole batch, or one per batch
            element, differing only in :data:`PER_BATCH_SETTINGS` (else ``ValueError``).
        fps: frame rate of the sessions.
        root: (4, 4) or (B, 4, 4) pose of the model's root in the world.
        backgrounds: ``backgrounds[s][c]``: background images (H, W) in [0, 1] of every image source;
            ``None`` where the session has precomputed masks, which the frame source then delivers in
            place of the images.
        sources: (B,) the image source (row of ``backgrounds`` and of the frame source's images) of every
            batch element; default: one source per element.
        share_evidence: extract the evidence of a source once for all its elements with the same evidence
            settings, in the union of their regions of interest; with False every element gets its own, in
            its own region, as if tracked alone (exact, slower).

    Example:
        Two settings of one session, its frames decoded once per frame::

            tracker = Tracker(model, cameras, [cfg, cfg.replace(filter={"acc_std": 30.0})], fps, root,
                              [backgrounds_of_the_session], sources=[0, 0])
    """

    #: pixels on either side of an internal contour point that must lie inside the observed silhouette
    INNER_SIDE_PX = 2.5

    def __init__(
        self,
        model,
        cameras,
        config: TrackerConfig | Sequence[TrackerConfig],
        fps: float,
        root: torch.Tensor,
        backgrounds,
        *,
        sources: Sequence[int] | None = None,
        share_evidence: bool = True,
    ):
        from torchtrack.evidence import BackgroundModel

        self.model = model
        dtype, device = model.nodes_local.dtype, model.nodes_local.device
        self.cameras = cameras.to(device=device, dtype=dtype)
        n_sources = len(backgrounds)
        if sources is None:
            sources = list(range(n_sources))
        self.sources = [int(s) for s in sources]
        if any(not 0 <= s < n_sources for s in self.sources):
            raise ValueError(f"sources must index the {n_sources} rows of backgrounds, got {self.sources}")
        self.configs = [config] * len(self.sources) if isinstance(config, TrackerConfig) else list(config)
        if len(self.configs) != len(self.sources):
            raise ValueError(f"{len(self.configs)} configs for {len(self.sources)} batch elements")
        self.config = shared_config(self.configs)
        self.fps = float(fps)
        self.root = root.to(device=device, dtype=dtype)
        self.occluders = OccluderPoints.from_model(model)
        D = model.n_dof
        B = len(self.sources)
        like = model.nodes_local
        c = _per_batch(self.configs, "filter", "damping", like)
        acc_var = _per_batch(self.configs, "filter", "acc_std", like, square=True)
        # per-batch values enter discretize as (B, D): a (B,) tensor would read as one value per dof
        self.Phi, self.Qd = discretize(
            1.0 / self.fps, D, damping=c[:, None].expand(B, D), q_acc_var=acc_var[:, None].expand(B, D),
            dtype=dtype, device=device,
        )
        self.meas_var = _per_batch(self.configs, "filter", "meas_std_px", like, square=True)
        self.gate_chi2 = _per_batch(self.configs, "filter", "gate_chi2", like)
        self.lost_nis = _per_batch(self.configs, "filter", "lost_nis", like)
        self.lost_support = [cfg.filter.lost_support for cfg in self.configs]
        # Huber thresholds of the update, 0 (plain least squares) as infinity
        huber = _per_batch(self.configs, "filter", "huber", like)
        self.huber = torch.where(huber > 0, huber, torch.full_like(huber, float("inf")))
        self.offset_var = _per_batch(self.configs, "filter", "common_offset_std_px", like, square=True)
        self.search_damping = _per_batch(self.configs, "filter", "search_damping", like)
        self.eps_scale = _per_batch(self.configs, "matching", "eps_scale", like)
        self.max_distance_px = _per_batch(self.configs, "matching", "max_distance_px", like)
        ev = self.config.evidence
        sizes = self.cameras.sizes.tolist()
        self.backgrounds = [
            [
                BackgroundModel(torch.zeros(1, sizes[c][1], sizes[c][0]), torch.tensor(0.0), margin=0.5)
                if bg is None
                else BackgroundModel.from_images(
                    torch.as_tensor(bg, dtype=torch.float32), k_sigma=ev.k_sigma, margin=ev.margin
                )
                for c, bg in enumerate(row)
            ]
            for row in backgrounds
        ]
        self._has_images = [any(bg is not None for bg in row) for row in backgrounds]  # else precomputed masks
        self.K = self.cameras.K.to(device="cpu", dtype=torch.float32)  # image evidence runs on the CPU
        self._undistort = [None] * len(self.cameras)
        for c in range(len(self.cameras)):
            if bool((self.cameras.dist[c] != 0).any()):
                one = self.cameras.subset([c]).to(device="cpu", dtype=torch.float32)
                self._undistort[c] = lambda uv, cam=one: cam.undistort_pixels(uv[None].to(torch.float32))[0].to(uv)
        # the evidence is extracted once per (source, evidence settings): its batch elements share it
        groups: dict[tuple, list[int]] = {}
        for b, cfg in enumerate(self.configs):
            key = (self.sources[b], cfg.evidence, None if share_evidence else b)
            groups.setdefault(key, []).append(b)
        self.evidence_groups: list[tuple[int, object, list[int]]] = [(s, e, bs) for (s, e, _), bs in groups.items()]
        self.last_matches: Matches | None = None
        self.last_inner_matches: Matches | None = None  # the internal contours of the last linearisation
        self.last_appearance: Appearance | None = None  # at the last updated state (the "current" contour)
        self.last_silhouettes: dict[tuple[int, int], torch.Tensor] = {}
        self.selector = CameraSelector(model, self.cameras, self.config.selection, self.root)
        self._workers = ev.workers
        self._pool = None  # the evidence threads, started on first use

    def close(self) -> None:
        """Stop the evidence threads (a later :meth:`observe` starts them again)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # -- the paper's procedures ------------------------------------------------------------------
    def predict(self, state: EKFState) -> EKFState:
        """Predict: propagate mean and covariance by the exact discretisation of u_dot = A u + w."""
        u, P = ekf_predict(state.u, state.P, self.Phi, self.Qd)
        return EKFState(u, P)

    def synthesize_appearance(self, q: torch.Tensor, reuse: Appearance | None = None) -> Appearance:
        """SynthesizeAppearance: project the nodes, find occluding contours and occlusions."""
        a = self.config.appearance
        return synthesize_appearance(
            self.model, self.cameras, q, self.root, occluders=self.occluders,
            occlusion_tol=a.occlusion_tol_m, roi_margin_px=a.roi_margin_px,
            exact_self_occlusion=a.exact_self_occlusion, reuse=reuse,
        )

    def select_cameras(self, appearance: Appearance, q: torch.Tensor):
        """SelectCameras: (B, C, P) cameras each part takes forces from, with the indices behind it.

        Returns:
            mask (B, C, P), visibility (B, C, P) and observability (B, C, P) or None.
        """
        return self.selector(appearance, q, self.last_appearance)

    def observe(self, images, appearance: Appearance) -> tuple[ContourObservations, list[list[str]]]:
        """Image evidence in every camera: silhouettes, occluding contours, Fit2DDeformableModel, k_z.

        ``images[s][c]`` holds one row per image source. The evidence of a source and camera is
        extracted once for all the batch elements that share it (same source, same evidence
        settings), in the union of their regions of interest; an element whose model is out of
        view gets none.
        """
        from torchtrack.evidence import extract_evidence

        B, C = appearance.roi.shape[:2]
        rows: list[list[dict | None]] = [[None] * C for _ in range(B)]
        notes: list[list[str]] = [[] for _ in range(B)]
        self.last_silhouettes = {}
        roi = appearance.roi.cpu().numpy()
        jobs = []
        for c in range(C):
            name = self.cameras.names[c]
            for s, ev_config, members in self.evidence_groups:
                img = images[s][c]
                if isinstance(img, str):
                    for b in members:
                        notes[b].append(f"{name}: {img}")
                    continue
                seen = []
                for b in members:
                    x0, y0, x1, y1 = (int(v) for v in roi[b, c])
                    if x1 - x0 < 4 or y1 - y0 < 4:
                        notes[b].append(f"{name}: the model is out of view")
                    else:
                        seen.append(b)
                if not seen:
                    continue
                box = roi[seen, c]
                union = (int(box[:, 0].min()), int(box[:, 1].min()), int(box[:, 2].max()), int(box[:, 3].max()))
                jobs.append((c, seen, (img, self.backgrounds[s][c], self.K[c], union, ev_config, self._undistorter(c))))

        def extract(args):
            img, background, K, box, config, undistort = args
            return extract_evidence(img, background, K, box, config, undistort=undistort)

        # the cameras' images are independent: extract them in parallel threads (torch and numpy release
        # the GIL), each result in its own slot, so the outcome does not depend on the thread count
        if self._workers > 1 and len(jobs) > 1:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=self._workers, thread_name_prefix="evidence")
            found = list(self._pool.map(extract, [job[2] for job in jobs]))
        else:
            found = [extract(job[2]) for job in jobs]
        for (c, seen, _), e in zip(jobs, found):
            if e.empty:
                for b in seen:
                    notes[b].append(f"{self.cameras.names[c]}: empty silhouette")
                continue
            row = {"z": e.z, "normal": e.normals_2d, "k": e.k_z, "weight": e.weights}
            for b in seen:
                rows[b][c] = row
                self.last_silhouettes[(b, c)] = e.silhouette
        dtype, device = self.model.nodes_local.dtype, self.model.nodes_local.device
        return ContourObservations.stack(rows, dtype=dtype, device=device), notes

    def observe_inner(self, images, appearance: Appearance, camera_mask: torch.Tensor) -> InnerContours | None:
        """Internal occluding contours: for every predicted rim node in front of another part (whose
        part selected the camera), the strongest intensity step along its image normal.

        A step is kept only with the observed silhouette (of :meth:`observe`, this frame) on both of its
        sides, :attr:`INNER_SIDE_PX` away: that rejects the outline's own edge and the searches of a part
        that has left the silhouette.

        Returns:
            the contour points with the nodes that found them, or None where the config turns them off
            or no element found any.
        """
        from torchtrack.evidence.curve import contour_plane_normals
        from torchtrack.evidence.edges import search_along_normals

        m = self.config.matching
        if not m.inner_contours or appearance.inner_contour is None:
            return None
        B, C, N = appearance.inner_contour.shape
        wanted = (appearance.inner_contour & camera_mask[:, :, self.model.node_part]).cpu()
        rows: list[list[dict | None]] = [[None] * C for _ in range(B)]
        found_nodes: dict[tuple[int, int], torch.Tensor] = {}
        uv_all = appearance.uv.detach().to(device="cpu", dtype=torch.float32)
        n_all = appearance.n_cam.detach()[..., :2].to(device="cpu", dtype=torch.float32)
        for b in range(B):
            s = self.sources[b]
            if not self._has_images[s]:
                continue
            for c in range(C):
                img = images[s][c]
                idx = torch.nonzero(wanted[b, c]).flatten()
                if isinstance(img, str) or idx.numel() == 0 or (b, c) not in self.last_silhouettes:
                    continue  # no frame, no rim to search, or no silhouette (none observed, or out of view)
                img = torch.as_tensor(img, dtype=torch.float32)
                n2 = n_all[b, c, idx]
                n2 = n2 / (n2 * n2).sum(-1, keepdim=True).sqrt().clamp_min(1e-6)
                z, _, ok = search_along_normals(
                    img, uv_all[b, c, idx], n2, radius_px=m.inner_search_px, min_step=m.inner_min_step
                )
                # an internal contour has the silhouette on both sides: this rejects the outline's own
                # edge, and every search of a part that has left the silhouette
                sil = self.last_silhouettes[(b, c)]
                for side in (-self.INNER_SIDE_PX, self.INNER_SIDE_PX):
                    ok &= _lookup(sil, z + side * n2)[0]
                if not bool(ok.any()):
                    continue
                z, n2 = z[ok], n2[ok]
                tangent = torch.stack([n2[:, 1], -n2[:, 0]], -1)  # outward normal (-t_y, t_x) = n2
                k = contour_plane_normals(z, tangent, self.K[c], outward=n2, undistort=self._undistorter(c))
                rows[b][c] = {"z": z, "normal": n2, "k": k, "weight": torch.full((len(z),), m.inner_weight)}
                found_nodes[(b, c)] = idx[ok]
        if not found_nodes:
            return None
        dtype, device = self.model.nodes_local.dtype, self.model.nodes_local.device
        obs = ContourObservations.stack(rows, dtype=dtype, device=device)
        node = torch.zeros(obs.mask.shape, dtype=torch.long)
        for (b, c), idx in found_nodes.items():
            node[b, c, : len(idx)] = idx
        return InnerContours(obs, node.to(device))

    def _undistorter(self, c: int):
        """``uv (N, 2) -> undistorted uv`` for camera ``c``, or None when it has no distortion."""
        return self._undistort[c]

    def match_and_measure(
        self,
        obs: ContourObservations,
        camera_mask: torch.Tensor,
        predicted: Appearance,
        q_pred: torch.Tensor,
        images=None,
    ):
        """MatchAndMeasure as the filter's measurement function ``u -> (residual, G, r_var, mask)``.

        Each call re-projects the model at ``u`` (keeping the visibility and contour masks of the
        ``predicted`` appearance, computed at ``q_pred``) and re-matches (iterated EKF); the first
        call, at the prediction itself, takes that appearance as it is. Given the frame's ``images``,
        the later calls also measure the internal occluding contours (:meth:`observe_inner`), searched
        from the nodes at ``u``: from the second linearisation on, the search starts from an estimate
        already corrected by the outlines, nearer the edges than the prediction. The last outline
        matches are kept in ``self.last_matches``.

        Every row is labelled with its group, one per (camera, part) for the outline and another for the
        internal contours: the rows of a group share the offset of ``[filter] common_offset_std_px``.
        """
        m = self.config.matching
        var = self.meas_var.unsqueeze(-1)  # (B, 1)
        D = self.model.n_dof

        def measure(u: torch.Tensor):
            at_prediction = u.shape == (q_pred.shape[0], 2 * D) and torch.equal(u[:, D:], q_pred)
            app = predicted if at_prediction else self.synthesize_appearance(u[:, D:], reuse=predicted)
            matches = match_points(
                obs, app, self.model.node_part, self.model.part_epsilon, camera_mask=camera_mask,
                eps_scale=self.eps_scale, max_distance_px=self.max_distance_px,
                chunk=1,  # one element at a time: its (C, S, Nc) temporaries stay in cache (faster for B > 1)
            )
            radius = self.model.node_radius if m.rim_correction else None
            residual, G, weight, mask = contour_measurements(obs, matches, app, self.cameras, radius)
            group = self._groups(matches.node, 0)
            inner = None if at_prediction or images is None else self.observe_inner(images, app, camera_mask)
            self.last_inner_matches = None if inner is None else Matches.fixed(inner.obs, inner.node, app)
            if inner is not None:
                rows = contour_measurements(inner.obs, self.last_inner_matches, app, self.cameras, radius)
                rows = (*rows, self._groups(inner.node, 1))
                residual, G, weight, mask, group = (
                    torch.cat(pair, 1) for pair in zip((residual, G, weight, mask, group), rows)
                )
            r_var = var / weight.clamp_min(1e-3)
            self.last_matches = matches
            return residual, G, r_var, mask, group

        return measure

    def _groups(self, node: torch.Tensor, kind: int) -> torch.Tensor:
        """(B, C * S) group of the rows of the nodes ``node`` (B, C, S): ``(kind * C + camera) * P + part``."""
        B, C, S = node.shape
        camera = torch.arange(C, device=node.device).view(1, C, 1)
        return ((kind * C + camera) * len(self.model.part_names) + self.model.node_part[node]).reshape(B, C * S)

    def silhouette_support(self, appearance: Appearance) -> torch.Tensor:
        """(B, P) fraction of each part's visible nodes that project inside the observed silhouettes.

        NaN where no camera sees enough of the part. A tracked part whose model leaves the
        silhouettes has been lost, even when its remaining matches agree with each other.
        """
        B = appearance.visible.shape[0]
        P = len(self.model.part_names)
        inside = torch.zeros(B, P, dtype=torch.float64)
        count = torch.zeros(B, P, dtype=torch.float64)
        part = self.model.node_part.cpu()
        for (b, c), sil in self.last_silhouettes.items():
            hit, in_image = _lookup(sil, appearance.uv[b, c].detach().cpu())
            ok = appearance.visible[b, c].cpu() & in_image
            inside[b] += torch.bincount(part[ok], weights=hit[ok].double(), minlength=P)
            count[b] += torch.bincount(part[ok], minlength=P).double()
        return torch.where(count >= 20, inside / count.clamp_min(1), torch.full_like(count, float("nan")))

    def state_update(self, predicted: EKFState, measure) -> UpdateResult:
        """StateUpdate: iterated EKF update with Mahalanobis gating and joint limits."""
        return iterated_update(
            predicted.u, predicted.P, measure, iterations=self.config.filter.iterations, gate_chi2=self.gate_chi2,
            lower=self.model.lower, upper=self.model.upper, huber=self.huber, group_var=self.offset_var,
            search_damping=self.search_damping,
        )

    # -- the loop ----------------------------------------------------------------------------------
    def motion_estimation(
        self, start: int, end: int, u_start: torch.Tensor, P_start: torch.Tensor, frames: FrameSource,
        *, settle: torch.Tensor | None = None, hypotheses: torch.Tensor | None = None,
    ):
        """MotionEstimation(startT, endT, M, u_start, P_start): yields a :class:`FrameReport` per frame.

        The start state is refined by an update on frame ``start`` itself (the paper takes it as
        known), then every following frame is predicted, matched and updated. A part that is lost
        is searched again in the frame's images and its tracking resumed (``[search] reacquire``).

        Args:
            settle: (B,) bool, the elements whose start came from a pose search: their first update
                is repeated ``[search] settle`` more times, each from the last one's result with the
                start covariance, since a search is only as precise as its coarse grid.
            hypotheses: (B,) the session (group) of every element when elements are hypotheses of
                their session (:mod:`torchtrack.hypotheses`): they are weighed, merged, pruned and
                renewed after every update, and each report names the best row of every group.
        """
        state = EKFState(u_start, P_start)
        group = None if hypotheses is None else torch.as_tensor(hypotheses, dtype=torch.long).cpu()
        log_w = None
        if group is not None:
            from torchtrack.hypotheses import normalise

            log_w = normalise(torch.zeros(len(group), dtype=torch.float64), group)
        best = torch.arange(u_start.shape[0]) if group is None else None
        if settle is not None and not bool(torch.as_tensor(settle).any()):
            settle = None
        memory = LossMemory()
        for k in range(start, end):
            clock = _Clock()
            with clock("predict"):
                predicted = self.predict(state) if k > start else state
            with clock("synthesize"):
                appearance = self.synthesize_appearance(predicted.q)
            with clock("select"):
                camera_mask, visibility, observability = self.select_cameras(appearance, predicted.q)
            with clock("evidence"):
                images = frames(k)
                obs, notes = self.observe(images, appearance)
            with clock("match_update"):
                measure = self.match_and_measure(obs, camera_mask, appearance, predicted.q, images)
                state, update, status, mean_nis, support = self.accept(predicted, obs, measure, appearance, notes)
            if settle is not None and update is not None:
                with clock("settle"):
                    state, update, status, mean_nis, support = self.settle(
                        (state, update, status, mean_nis, support), P_start, settle, camera_mask, images, notes
                    )
                settle = None
            events: list[list[dict]] = [[] for _ in status]
            views = FrameViews(self, images)
            if self.config.search.reacquire and update is not None:
                with clock("reacquire"):
                    if "lost" in status:
                        state, events = reacquire(self, state, P_start, status, support, views, notes, k, memory,
                                                  rows=best)
                    state, more = explain(self, state, P_start, status, views, notes, k, memory, rows=best)
                    events = [a + m for a, m in zip(events, more)]
            if group is not None:
                with clock("hypotheses"):
                    state, log_w, best = manage_hypotheses(self, state, log_w, group, P_start, support, views, k)
            D = self.model.n_dof
            yield FrameReport(
                frame=k, q=state.q.clone(), q_std=state.P.diagonal(dim1=-2, dim2=-1)[:, D:].clamp_min(0).sqrt(),
                status=status, notes=notes, camera_mask=camera_mask, part_visibility=visibility,
                observability=observability, matches=self.last_matches, update=update,
                node_part=self.model.node_part, timings=clock.seconds, mean_nis=mean_nis,
                inner_matches=self.last_inner_matches, events=events, best=best,
                log_weights=None if log_w is None else log_w.clone(),
            )

    def settle(self, first, P_start: torch.Tensor, rows: torch.Tensor, camera_mask, images, notes):
        """Repeat the start frame's update for the elements ``rows`` (B,) bool, each time from the last
        result with the start covariance ``P_start``; the other elements keep ``first``, the result of
        :meth:`accept`, which this returns in the same form."""
        state, update, status, mean_nis, support = first
        rows = torch.as_tensor(rows, device=state.u.device)
        for _ in range(self.config.search.settle):
            again = EKFState(state.u, P_start)
            app = self.synthesize_appearance(again.q)
            obs, new_notes = self.observe(images, app)
            measure = self.match_and_measure(obs, camera_mask, app, again.q, images)
            new_state, new_update, new_status, new_nis, new_support = self.accept(again, obs, measure, app, new_notes)
            if new_update is None:
                break
            state = EKFState(torch.where(rows[:, None], new_state.u, state.u),
                             torch.where(rows[:, None, None], new_state.P, state.P))
            for b in torch.nonzero(rows.cpu()).flatten().tolist():
                status[b], notes[b] = new_status[b], new_notes[b]
                support[b] = new_support[b]
                if mean_nis is not None and new_nis is not None:
                    mean_nis[b] = new_nis[b]
            update = new_update
        if not bool(rows.all()):  # the next frame's "current" contour at the state each element keeps
            self.last_appearance = self.synthesize_appearance(state.q)
        return state, update, status, mean_nis, support

    def _copy_row_memory(self, dst: int, src: int) -> None:
        """Give batch row ``dst`` the memory of row ``src``: the camera choice of the last frame (the
        selection's hysteresis) and the last appearance (the observability index)."""
        sel = self.selector
        if getattr(sel, "_previous", None) is not None:
            sel._previous[dst] = sel._previous[src]
        app = self.last_appearance
        if app is not None:
            for f in dataclasses.fields(app):
                v = getattr(app, f.name)
                if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == len(self.sources):
                    v[dst] = v[src]

    def frame_silhouettes(self, images, source: int) -> list[torch.Tensor | None]:
        """The observed silhouettes (H, W) bool of image source ``source`` over the whole frame, per
        camera (None without a usable image): the pose search looks everywhere, not only around the
        prediction."""
        from torchtrack.evidence.silhouette import subtract_background

        out: list[torch.Tensor | None] = []
        for c in range(len(self.cameras)):
            img = images[source][c]
            if isinstance(img, str):
                out.append(None)
            elif not self._has_images[source]:  # a precomputed mask
                out.append(torch.as_tensor(img) > 0.5)
            else:
                img = torch.as_tensor(img, dtype=torch.float32)
                out.append(subtract_background(img, self.backgrounds[source][c], None,
                                               min_area_px=self.config.evidence.min_area_px)[1])
        return out

    def accept(self, predicted: EKFState, obs: ContourObservations, measure, appearance: Appearance, notes):
        """StateUpdate where there is evidence, and the verdict on every batch element.

        An update is refused (the element is *lost* and predicted through) when its innovation
        is far beyond its covariance or every match was gated; an accepted update is still
        *lost* when a part's model has left the observed silhouettes.

        Returns:
            the new state, the update (None without evidence), the statuses, the mean NIS and the (B, P)
            silhouette support of the parts at the new state (:meth:`silhouette_support`).
        """
        B = predicted.u.shape[0]
        self.last_matches = self.last_inner_matches = None
        has_obs = obs.mask.flatten(1).any(1)
        if not bool(has_obs.any()):
            self.last_appearance = appearance
            no_support = torch.full((B, len(self.model.part_names)), float("nan"), dtype=torch.float64)
            return predicted, None, ["predicted"] * B, None, no_support
        update = self.state_update(predicted, measure)
        # the NIS of every valid row, gated ones included: the used rows alone never exceed the gate
        valid = update.used | update.gated
        mean_nis = (update.nis * valid).sum(1) / valid.sum(1).clamp_min(1).to(update.nis.dtype)
        all_gated = (update.n_used == 0) & update.gated.any(1)
        lost = (mean_nis > self.lost_nis) | all_gated
        ok = has_obs & ~lost & (update.n_used > 0)
        state = EKFState(
            torch.where(ok.unsqueeze(-1), update.u, predicted.u), torch.where(ok.view(B, 1, 1), update.P, predicted.P)
        )
        # the appearance at the accepted state: silhouette support now, "current" contour next frame
        self.last_appearance = self.synthesize_appearance(state.q, reuse=appearance)
        support = self.silhouette_support(self.last_appearance)
        status = ["tracked"] * B
        for b in range(B):
            if bool(lost[b]):
                status[b] = "lost"
                why = "every match gated" if bool(all_gated[b]) else f"mean NIS {float(mean_nis[b]):.1f}"
                notes[b].append(f"{why}: update refused")
            elif not bool(has_obs[b]) or int(update.n_used[b]) == 0:
                status[b] = "predicted"
            else:
                for p, name in enumerate(self.model.part_names):
                    f = float(support[b, p])
                    if f == f and f < self.lost_support[b]:  # not NaN and too low
                        status[b] = "lost"
                        notes[b].append(f"{name}: {100 * f:.0f}% of its visible surface inside the silhouettes")
        return state, update, status, mean_nis, support


def _lookup(mask: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The boolean image ``mask`` (H, W) at the pixels nearest ``uv`` (M, 2, CPU): (M,) values (False
    outside the image) and (M,) whether each pixel is inside the image."""
    H, W = mask.shape
    px = uv.round().long()
    ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    hit = torch.zeros(len(uv), dtype=torch.bool)
    hit[ok] = mask[px[ok, 1], px[ok, 0]].bool()
    return hit, ok


class _Clock:
    """Seconds per named step: ``with clock("predict"): ...``; totals in ``clock.seconds``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def initial_state(
    model, q0: torch.Tensor, config: TrackerConfig | Sequence[TrackerConfig], q_std: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """u_start = (0, q0) and a diagonal P_start from the config, or from one config per batch element.

    Args:
        model: the body model.
        q0: (B, D) start joint values.
        config: the config of the batch, or B configs (their ``init_q_std`` and ``init_qdot_std``).
        q_std: (B,) standard deviation of q per element, rad, where it is known better than the
            config's ``init_q_std`` (a searched start: NaN keeps the config's).

    Returns:
        u (B, 2D) and P (B, 2D, 2D).
    """
    configs = [config] * q0.shape[0] if isinstance(config, TrackerConfig) else list(config)
    if len(configs) != q0.shape[0]:
        raise ValueError(f"{len(configs)} configs for {q0.shape[0]} start states")

    def var(key: str) -> torch.Tensor:
        return _per_batch(configs, "filter", key, q0, square=True).unsqueeze(-1)  # (B, 1): over the dofs

    q_var = var("init_q_std")
    if q_std is not None:
        std = torch.as_tensor(q_std, dtype=q0.dtype, device=q0.device)
        q_var = torch.where(torch.isnan(std)[:, None], q_var, (std**2)[:, None])
    s = EKFState.from_prior(q0, q_var=q_var, q_dot_var=var("init_qdot_std"))
    return s.u, s.P
