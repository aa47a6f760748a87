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
:mod:`torchtrack.selection`, :mod:`torchtrack.measure`, which draws on :mod:`torchtrack.evidence`
and :mod:`torchtrack.matching`). Each returns what it found; what one frame hands on to the next
besides the filter's state (the appearance at the updated state and the cameras selected) is a
:class:`TrackState`, which the loop passes on.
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

import copy
import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from torchtrack.appearance import Appearance, OccluderPoints, synthesize_appearance
from torchtrack.config import TrackerConfig, config_to_dict
from torchtrack.evidence.silhouette import luminance
from torchtrack.filter import EKFState, UpdateResult, discretize, ekf_predict, iterated_update
from torchtrack.hypotheses import distinct_rows
from torchtrack.matching import Matches
from torchtrack.measure import FrameEvidence, ImageEvidence, Measurement, MeasureSetup, measure, silhouette_support
from torchtrack.recovery import FrameViews, LossMemory, explain, manage_hypotheses, reacquire
from torchtrack.selection import CameraSelector

__all__ = [
    "FrameReport", "FrameUpdate", "Tracker", "TrackState", "FrameSource", "initial_state", "PER_BATCH_SETTINGS",
    "shared_config",
]

#: ``frame_source(k) -> images[s][c]``, one row per image source (per batch element unless the tracker
#: was given ``sources``): a float tensor (H, W) in [0, 1], or a string saying why there is no image
#: (a missing or corrupt frame). A source may also have ``ahead(k)``: a future of frame k's images
#: (or None), whose evidence is then extracted while the frame before it is tracked.
FrameSource = Callable[[int], Sequence[Sequence[torch.Tensor | str]]]

#: The settings that may differ between the batch elements of one :class:`Tracker`, per config group.
#: They enter the filter and the matching as (B,) tensors, whether or not the elements agree (and the
#: evidence as one extraction per distinct value); every other setting is shared by the whole batch.
PER_BATCH_SETTINGS: dict[str, tuple[str, ...]] = {
    "filter": (
        "damping", "acc_std", "meas_std_px", "init_q_std", "init_qdot_std", "gate_chi2", "lost_nis", "lost_support",
        "huber", "common_offset_std_px", "search_damping", "pose_prior_std",
    ),
    "matching": ("eps_scale", "max_distance_px"),
    "evidence": ("unsupported_weight",),
}


#: the tracker's attributes that hold one row per batch element (:meth:`Tracker.subset` takes their rows)
_PER_ROW_TENSORS = ("Phi", "Qd", "gate_chi2", "lost_nis", "huber", "offset_var", "search_damping", "prior_var")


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


def _channels(image: torch.Tensor, colour: bool) -> torch.Tensor:
    """A background image as the evidence takes it: its luminance unless ``[evidence] colour``."""
    return image if colour or image.dim() == 2 else luminance(image)


def _pose_prior(model) -> tuple[torch.Tensor, torch.Tensor]:
    """The joints the pose prior (``[filter] pose_prior_std``) holds, (J,) indices into q: the revolute
    joints with limits (a free root's yaw, continuous, must turn freely; its tilt and list are held
    towards upright), and their rest values (J,): 0 clamped to the limits."""
    lo, hi = model.lower.detach().cpu(), model.upper.detach().cpu()
    idx = [j for j in range(model.n_dof)
           if bool(model._dof_rev[j]) and math.isfinite(float(lo[j])) and math.isfinite(float(hi[j]))]  # fmt: skip
    joints = torch.tensor(idx, dtype=torch.long, device=model.device)
    rest = model.clamp(torch.zeros(model.n_dof, dtype=model.dtype, device=model.device))[joints]
    return joints, rest


def _with_pose_prior(rows, u: torch.Tensor, joints: torch.Tensor, mean: torch.Tensor, var: torch.Tensor):
    """Measurement ``rows`` with one pseudo-measurement per prior joint appended, ``q_j = mean_j`` with
    variance ``var`` (B,) (a row of an element whose ``var`` is 0 is masked out); the rows are in no
    group."""
    if not bool((var > 0).any()) or len(joints) == 0:
        return rows
    residual, G, r_var, mask, *rest = rows
    B, N = u.shape
    D, J = N // 2, len(joints)
    q = u[:, D:][:, joints]
    res_p = mean.to(u).expand(B, J) - q
    G_p = u.new_zeros(B, J, N)
    G_p[:, torch.arange(J, device=u.device), D + joints] = 1.0
    on = (var > 0).unsqueeze(-1).expand(B, J)
    var_p = torch.where(on, var.to(u).unsqueeze(-1).expand(B, J), torch.ones_like(res_p))
    out = [torch.cat([residual, res_p.to(residual)], 1), torch.cat([G, G_p.to(G)], 1),
           torch.cat([r_var, var_p.to(r_var)], 1), torch.cat([mask, on.to(mask.device)], 1)]
    if rest:
        group = rest[0]
        out.append(torch.cat([group, torch.full((B, J), -1, dtype=group.dtype, device=group.device)], 1))
    return tuple(out)


def _per_batch(
    configs: Sequence[TrackerConfig], group: str, key: str, like: torch.Tensor, *, square=False
) -> torch.Tensor:
    """(B,) one setting over the batch (squared with ``square``), in the dtype and on the device of
    ``like``, whether or not the elements agree."""
    values = [getattr(getattr(cfg, group), key) for cfg in configs]
    values = [float(v) ** 2 if square else float(v) for v in values]
    return torch.tensor(values, dtype=like.dtype, device=like.device)


@dataclass(frozen=True)
class TrackState:
    """What one frame hands on to the next besides the filter's state.

    Attributes:
        appearance: the appearance at the last updated state: the current occluding contours of the
            observability index (None before the first frame).
        selected: (B, C, P) the cameras each part selected at the last frame: the hysteresis of the
            ``"active"`` selection (None before the first frame).
        roi: (B, C, 4) the regions of interest of the last frame's prediction: this frame's evidence
            is extracted in them, grown, when they hold its own (``[evidence] lookahead_px``).
    """

    appearance: Appearance | None = None
    selected: torch.Tensor | None = None
    roi: torch.Tensor | None = None

    def take_rows(self, rows: torch.Tensor) -> TrackState:
        """Row b gets the memory of row ``rows[b]`` ((B',) long): a renewed hypothesis continues its parent."""
        return take_rows(self, rows)


def take_rows(value, rows: torch.Tensor):
    """``value`` with row b of every batch-first tensor taken from row ``rows[b]`` ((B',) long): a
    tensor, a list (one item per batch element), None, or a tuple or a dataclass of these (the per-frame results:
    :class:`~torchtrack.appearance.Appearance`, :class:`~torchtrack.filter.EKFState`,
    :class:`~torchtrack.filter.UpdateResult`, :class:`~torchtrack.measure.Measurement`,
    :class:`FrameUpdate`, :class:`TrackState`, whose tensors all have the batch first)."""
    if value is None:
        return None
    rows = torch.as_tensor(rows, dtype=torch.long)
    if torch.is_tensor(value):
        return value[rows.to(value.device)] if value.dim() > 0 else value
    if isinstance(value, list):
        return [value[int(r)] for r in rows]
    if isinstance(value, tuple):
        return tuple(take_rows(v, rows) for v in value)
    if dataclasses.is_dataclass(value):
        return dataclasses.replace(value, **{f.name: take_rows(getattr(value, f.name), rows)
                                             for f in dataclasses.fields(value) if f.init})
    if isinstance(value, (bool, int, float, str)):
        return value  # a setting of the whole batch
    raise TypeError(f"cannot take rows of a {type(value).__name__}")


@dataclass
class FrameUpdate:
    """StateUpdate at one frame, with the verdict on every batch element (:meth:`Tracker.accept`).

    Attributes:
        state: the filter's state after the update (the prediction where it was refused).
        update: the filter's update result (None without image evidence).
        status: per batch element, ``"tracked"``, ``"predicted"`` or ``"lost"`` (see :class:`FrameReport`).
        notes: per batch element, the frame's remarks.
        mean_nis: (B,) mean normalised innovation squared of the valid rows (None without an update).
        support: (B, P) silhouette support of the parts at ``state`` (:func:`~torchtrack.measure.silhouette_support`).
        appearance: the appearance at ``state``: the next frame's current contours.
        measurement: the measurement of the update's last linearisation (None without an update).
    """

    state: EKFState
    update: UpdateResult | None
    status: list[str]
    notes: list[list[str]]
    mean_nis: torch.Tensor | None
    support: torch.Tensor
    appearance: Appearance
    measurement: Measurement | None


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
        known: ``known[s][c]``, the pixels (H, W) bool of each background that are known (an estimated
            plate, :mod:`torchtrack.evidence.plate`), or None where all are; default: all.
        frame_loader: the :class:`~torchtrack.lookahead.FrameLoader` of the image sources, with which a
            worker process decodes and extracts the next frame (``[evidence] prefetch = "process"``);
            without it the next frame is extracted in the evidence threads.

    Example:
        Two settings of one session, its frames decoded once per frame::

            tracker = Tracker(model, cameras, [cfg, cfg.replace(filter={"acc_std": 30.0})], fps, root,
                              [backgrounds_of_the_session], sources=[0, 0])
    """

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
        known=None,
        frame_loader=None,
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
        meas_var = _per_batch(self.configs, "filter", "meas_std_px", like, square=True)
        self.gate_chi2 = _per_batch(self.configs, "filter", "gate_chi2", like)
        self.lost_nis = _per_batch(self.configs, "filter", "lost_nis", like)
        self.lost_support = [cfg.filter.lost_support for cfg in self.configs]
        # Huber thresholds of the update, 0 (plain least squares) as infinity
        huber = _per_batch(self.configs, "filter", "huber", like)
        self.huber = torch.where(huber > 0, huber, torch.full_like(huber, float("inf")))
        self.offset_var = _per_batch(self.configs, "filter", "common_offset_std_px", like, square=True)
        self.search_damping = _per_batch(self.configs, "filter", "search_damping", like)
        self.prior_var = _per_batch(self.configs, "filter", "pose_prior_std", like, square=True)
        self._prior_joints, self._prior_mean = _pose_prior(model)
        from torchtrack.search import search_cells

        #: ``[search]`` with the scoring grid fine enough for this model in these cameras (:func:`search_cells`)
        self.search_settings = dataclasses.replace(
            self.config.search, max_cells=search_cells(model, self.cameras, self.config.search))
        a = self.config.appearance
        self._synthesize = functools.partial(
            synthesize_appearance, model, self.cameras, root=self.root, occluders=self.occluders,
            occlusion_tol=a.occlusion_tol_m, roi_margin_px=a.roi_margin_px, exact_self_occlusion=a.exact_self_occlusion,
        )
        ev = self.config.evidence
        sizes = self.cameras.sizes.tolist()
        background_models = [
            [
                BackgroundModel(torch.zeros(1, sizes[c][1], sizes[c][0]), torch.tensor(0.0), margin=0.5)
                if bg is None
                else BackgroundModel.from_images(
                    _channels(torch.as_tensor(bg, dtype=torch.float32), ev.colour), k_sigma=ev.k_sigma,
                    margin=ev.margin, shadow=ev.shadow,
                    known=None if known is None or known[s][c] is None else torch.as_tensor(known[s][c]),
                )
                for c, bg in enumerate(row)
            ]
            for s, row in enumerate(backgrounds)
        ]
        has_images = tuple(any(bg is not None for bg in row) for row in backgrounds)  # else precomputed masks
        K = self.cameras.K.to(device="cpu", dtype=torch.float32)  # image evidence runs on the CPU
        undistort = [None] * len(self.cameras)
        for c in range(len(self.cameras)):
            if bool((self.cameras.dist[c] != 0).any()):
                one = self.cameras.subset([c]).to(device="cpu", dtype=torch.float32)
                undistort[c] = _PixelUndistortion(one)
        # the evidence is extracted once per (source, evidence settings): its batch elements share it
        groups: dict[tuple, list[int]] = {}
        for b, cfg in enumerate(self.configs):
            key = (self.sources[b], cfg.evidence, None if share_evidence else b)
            groups.setdefault(key, []).append(b)
        shared = [(s, e, bs) for (s, e, _), bs in groups.items()]
        self.images = ImageEvidence(
            self.cameras.names, background_models, K, tuple(undistort), shared, has_images,
            min_area_px=ev.min_area_px, workers=ev.workers, dtype=dtype, device=device, prefetch=ev.prefetch,
            loader=frame_loader,
        )
        self.setup = MeasureSetup(
            model, self.cameras, self._synthesize, self.config.matching, meas_var,
            _per_batch(self.configs, "matching", "eps_scale", like),
            _per_batch(self.configs, "matching", "max_distance_px", like), K, tuple(undistort), tuple(self.sources),
            has_images,
        )
        self.selector = CameraSelector(model, self.cameras, self.config.selection, self.root)

    def close(self) -> None:
        """Stop the evidence threads (a later :meth:`observe` starts them again)."""
        self.images.close()

    def subset(self, rows: Sequence[int]) -> Tracker:
        """The tracker of the batch elements ``rows`` alone, as if built for them: the same model, rig,
        backgrounds and evidence threads, each element with its own settings and image source.

        The loop runs a frame on the distinct rows of a batch of hypotheses only (their copies take
        the result), so a shadow or a duplicate hypothesis costs nothing.
        """
        rows = tuple(int(r) for r in rows)
        cache = self.__dict__.setdefault("_subsets", {})
        if rows in cache:
            return cache[rows]
        if len(cache) >= 64:
            cache.clear()
        idx = torch.tensor(rows, dtype=torch.long, device=self.Phi.device)
        sub = copy.copy(self)
        sub.__dict__.pop("_subsets", None)
        sub.sources, sub.configs = [self.sources[r] for r in rows], [self.configs[r] for r in rows]
        sub.config = shared_config(sub.configs)
        for name in _PER_ROW_TENSORS:
            setattr(sub, name, getattr(self, name).index_select(0, idx))
        sub.lost_support = [self.lost_support[r] for r in rows]
        if self.root.dim() == 3:
            sub.root = self.root.index_select(0, idx)
            sub._synthesize = functools.partial(self._synthesize.func, *self._synthesize.args,
                                                **{**self._synthesize.keywords, "root": sub.root})
            self.selector.meshes  # built once, shared  # noqa: B018
            sub.selector = copy.copy(self.selector)
            sub.selector.root = sub.root
        position = {r: i for i, r in enumerate(rows)}
        groups = [(src, ev, sorted(position[b] for b in members if b in position))
                  for src, ev, members in self.images.groups]
        sub.images = self.images.regroup([g for g in groups if g[2]])
        sub.setup = dataclasses.replace(
            self.setup, synthesize=sub._synthesize, meas_var=self.setup.meas_var.index_select(0, idx),
            eps_scale=self.setup.eps_scale.index_select(0, idx),
            max_distance_px=self.setup.max_distance_px.index_select(0, idx), sources=tuple(sub.sources),
        )
        cache[rows] = sub
        return sub

    # -- the paper's procedures ------------------------------------------------------------------
    def predict(self, state: EKFState) -> EKFState:
        """Predict: propagate mean and covariance by the exact discretisation of u_dot = A u + w."""
        u, P = ekf_predict(state.u, state.P, self.Phi, self.Qd)
        return EKFState(u, P)

    def synthesize_appearance(self, q: torch.Tensor, reuse: Appearance | None = None) -> Appearance:
        """SynthesizeAppearance: project the nodes, find occluding contours and occlusions."""
        return self._synthesize(q, reuse=reuse)

    def select_cameras(self, appearance: Appearance, q: torch.Tensor, track: TrackState | None = None):
        """SelectCameras: (B, C, P) cameras each part takes forces from, with the indices behind it.

        ``track`` is what the last frame handed on (None on the first frame): its appearance at the
        updated state (the observability index's current contours) and its choice (the hysteresis).

        Returns:
            mask (B, C, P), visibility (B, C, P) and observability (B, C, P) or None.
        """
        track = track or TrackState()
        return self.selector(appearance, q, track.appearance, track.selected)

    def observe(self, images, appearance: Appearance, previous_roi: torch.Tensor | None = None) -> FrameEvidence:
        """Image evidence in every camera (:class:`~torchtrack.measure.ImageEvidence`): silhouettes,
        occluding contours, Fit2DDeformableModel, k_z, in the regions of interest of ``appearance``,
        or in the last frame's (``previous_roi``) grown by ``[evidence] lookahead_px`` where they hold them."""
        return self.images(images, appearance, previous_roi)

    def match_and_measure(
        self, evidence: FrameEvidence, camera_mask: torch.Tensor, predicted: Appearance, q_pred: torch.Tensor
    ) -> Callable[[torch.Tensor], Measurement]:
        """MatchAndMeasure as a function of the state, ``u -> Measurement``: :func:`torchtrack.measure.measure`
        of this frame's ``evidence``, the ``predicted`` appearance (at ``q_pred``) and the cameras each
        part selected (``camera_mask``)."""
        return functools.partial(
            measure, evidence=evidence, predicted=predicted, q_pred=q_pred, camera_mask=camera_mask, setup=self.setup
        )

    def silhouette_support(self, appearance: Appearance, evidence: FrameEvidence) -> torch.Tensor:
        """(B, P) fraction of each part's visible nodes inside the silhouettes of ``evidence``
        (:func:`torchtrack.measure.silhouette_support`)."""
        return silhouette_support(appearance, evidence.silhouettes, self.model.node_part, len(self.model.part_names))

    def state_update(self, predicted: EKFState, measure) -> tuple[UpdateResult, Measurement]:
        """StateUpdate: iterated EKF update with Mahalanobis gating and joint limits, on the rows of
        ``measure`` (``u -> Measurement``); returns the update and the measurement of its last
        linearisation."""
        last: list[Measurement] = []

        def rows(u: torch.Tensor):
            last.append(measure(u))
            return _with_pose_prior(last[-1].rows, u, self._prior_joints, self._prior_mean, self.prior_var)

        update = iterated_update(
            predicted.u, predicted.P, rows, iterations=self.config.filter.iterations, gate_chi2=self.gate_chi2,
            lower=self.model.lower, upper=self.model.upper, huber=self.huber, group_var=self.offset_var,
            search_damping=self.search_damping,
        )
        # the verdicts (lost, gated, NIS) and the logs see the image's rows only, not the pose prior's
        M = last[-1].rows[0].shape[1]
        if update.used.shape[1] > M:
            used = update.used[:, :M]
            update = dataclasses.replace(update, innovation=update.innovation[:, :M], gated=update.gated[:, :M],
                                         nis=update.nis[:, :M], used=used, n_used=used.sum(1))
        return update, last[-1]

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
        state, track, memory = EKFState(u_start, P_start), TrackState(), LossMemory()
        group = None if hypotheses is None else torch.as_tensor(hypotheses, dtype=torch.long).cpu()
        log_w = None if group is None else _uniform_log_weights(group)
        best = torch.arange(u_start.shape[0]) if group is None else None
        if settle is not None:
            settle = torch.as_tensor(settle, dtype=torch.bool)
            settle = settle if bool(settle.any()) else None
        for k in range(start, end):
            clock = _Clock()
            # rows equal bit for bit evolve alike: the frame runs on the distinct ones, copies take their result
            rows, copies = (None, None) if group is None else distinct_rows(state, track, settle, group)
            t = self if rows is None else self.subset(rows)
            own = (state, track, settle, P_start) if rows is None else take_rows((state, track, settle, P_start), rows)
            with clock("predict"):
                predicted = t.predict(own[0]) if k > start else own[0]
            with clock("synthesize"):
                appearance = t.synthesize_appearance(predicted.q)
            with clock("select"):
                selection = t.select_cameras(appearance, predicted.q, own[1])
            with clock("evidence"):
                images = frames(k)
                evidence = t.observe(images, appearance, own[1].roi)
                ahead = getattr(frames, "ahead", None)  # the next frame's images, as a future
                if ahead is not None and k + 1 < end:  # its evidence, extracted while this frame is tracked
                    t.images.prefetch(k + 1, ahead(k + 1), appearance.roi)
            with clock("match_update"):
                measure = t.match_and_measure(evidence, selection[0], appearance, predicted.q)
                step = t.accept(predicted, evidence, measure, appearance)
            if settle is not None and step.update is not None:
                with clock("settle"):
                    step = t.settle(step, own[3], own[2], selection[0], images)
                settle = None
            roi = appearance.roi
            if rows is not None:
                step, selection, roi = take_rows((step, tuple(selection), roi), copies)
            camera_mask, visibility, observability = selection
            state, views = step.state, FrameViews(self, images)
            track = TrackState(step.appearance, camera_mask, roi)
            events: list[list[dict]] = [[] for _ in step.status]
            if self.config.search.reacquire and step.update is not None:
                with clock("reacquire"):
                    state, events = self.recover(step, P_start, views, k, memory, rows=best)
            if group is not None:
                with clock("hypotheses"):
                    state, log_w, best, continues = manage_hypotheses(self, state, log_w, group, P_start,
                                                                      step.support, views, k)
                    track = track.take_rows(continues)
            yield self._report(k, state, step, (camera_mask, visibility, observability), events, best, log_w,
                               clock.seconds)

    def recover(self, step: FrameUpdate, P_start: torch.Tensor, views: FrameViews, k: int, memory: LossMemory,
                rows=None) -> tuple[EKFState, list[list[dict]]]:
        """The lost parts of every lost element searched again (:func:`~torchtrack.recovery.reacquire`),
        then the limbs of the elements whose model leaves silhouette unexplained
        (:func:`~torchtrack.recovery.explain`), among the elements ``rows`` (default all).

        ``step.status`` and ``step.notes`` are brought up to date. Returns the new state and, per
        element, the events of the frame.
        """
        state, events = step.state, [[] for _ in step.status]
        if "lost" in step.status:
            state, events = reacquire(self, state, P_start, step.status, step.support, views, step.notes, k, memory,
                                      rows=rows)
        state, more = explain(self, state, P_start, step.status, views, step.notes, k, memory, rows=rows)
        return state, [a + m for a, m in zip(events, more)]

    def _report(self, k: int, state: EKFState, step: FrameUpdate, selection, events, best, log_w, timings):
        """The :class:`FrameReport` of frame ``k`` from what its procedures returned."""
        (camera_mask, visibility, observability), D, m = selection, self.model.n_dof, step.measurement
        return FrameReport(
            frame=k, q=state.q.clone(), q_std=state.P.diagonal(dim1=-2, dim2=-1)[:, D:].clamp_min(0).sqrt(),
            status=step.status, notes=step.notes, camera_mask=camera_mask, part_visibility=visibility,
            observability=observability, matches=None if m is None else m.matches, update=step.update,
            node_part=self.model.node_part, timings=timings, mean_nis=step.mean_nis,
            inner_matches=None if m is None else m.inner, events=events, best=best,
            log_weights=None if log_w is None else log_w.clone(),
        )

    def settle(self, first: FrameUpdate, P_start: torch.Tensor, rows: torch.Tensor, camera_mask, images) -> FrameUpdate:
        """Repeat the start frame's update for the elements ``rows`` (B,) bool, each time from the last
        result with the start covariance ``P_start``; the other elements keep ``first``, the result of
        :meth:`accept`, which this returns in the same form."""
        state, update, measurement, appearance = first.state, first.update, first.measurement, first.appearance
        status, notes = list(first.status), list(first.notes)
        support = first.support.clone()
        mean_nis = None if first.mean_nis is None else first.mean_nis.clone()
        rows = torch.as_tensor(rows, device=state.u.device)
        for _ in range(self.config.search.settle):
            again = EKFState(state.u, P_start)
            app = self.synthesize_appearance(again.q)
            evidence = self.observe(images, app)
            new = self.accept(again, evidence, self.match_and_measure(evidence, camera_mask, app, again.q), app)
            appearance = new.appearance
            if new.update is None:
                break
            state = EKFState(torch.where(rows[:, None], new.state.u, state.u),
                             torch.where(rows[:, None, None], new.state.P, state.P))
            for b in torch.nonzero(rows.cpu()).flatten().tolist():
                status[b], notes[b] = new.status[b], new.notes[b]
                support[b] = new.support[b]
                if mean_nis is not None and new.mean_nis is not None:
                    mean_nis[b] = new.mean_nis[b]
            update, measurement = new.update, new.measurement
        if not bool(rows.all()):  # the next frame's "current" contour at the state each element keeps
            appearance = self.synthesize_appearance(state.q)
        return FrameUpdate(state, update, status, notes, mean_nis, support, appearance, measurement)

    def frame_silhouettes(self, images, source: int) -> list[torch.Tensor | None]:
        """The observed silhouettes (H, W) bool of image source ``source`` over the whole frame, per
        camera (None without a usable image): the pose search looks everywhere, not only around the
        prediction (:meth:`~torchtrack.measure.ImageEvidence.frame_silhouettes`)."""
        return self.images.frame_silhouettes(images, source)

    def accept(self, predicted: EKFState, evidence: FrameEvidence, measure, appearance: Appearance) -> FrameUpdate:
        """StateUpdate where there is evidence, and the verdict on every batch element.

        An update is refused (the element is *lost* and predicted through) when its innovation
        is far beyond its covariance or every match was gated; an accepted update is still
        *lost* when a part's model has left the observed silhouettes.

        Args:
            predicted: the predicted state.
            evidence: the frame's image evidence.
            measure: MatchAndMeasure, ``u -> Measurement`` (:meth:`match_and_measure`).
            appearance: the appearance at the prediction.

        Returns:
            the :class:`FrameUpdate`, with the silhouette support of the parts at the new state.
        """
        B = predicted.u.shape[0]
        notes = [list(n) for n in evidence.notes]
        has_obs = evidence.obs.mask.flatten(1).any(1)
        if not bool(has_obs.any()):
            no_support = torch.full((B, len(self.model.part_names)), float("nan"), dtype=torch.float64)
            return FrameUpdate(predicted, None, ["predicted"] * B, notes, None, no_support, appearance, None)
        update, measurement = self.state_update(predicted, measure)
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
        current = self.synthesize_appearance(state.q, reuse=appearance)
        support = self.silhouette_support(current, evidence)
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
        return FrameUpdate(state, update, status, notes, mean_nis, support, current, measurement)


class _PixelUndistortion:
    """``uv (N, 2) -> undistorted uv`` of one camera (a class, not a closure: the evidence worker
    receives it pickled)."""

    def __init__(self, camera) -> None:
        self.camera = camera

    def __call__(self, uv: torch.Tensor) -> torch.Tensor:
        return self.camera.undistort_pixels(uv[None].to(torch.float32))[0].to(uv)


def _uniform_log_weights(group: torch.Tensor) -> torch.Tensor:
    """(B,) equal normalised log weights of the hypotheses of every group ``group`` (B,)."""
    from torchtrack.hypotheses import normalise

    return normalise(torch.zeros(len(group), dtype=torch.float64), group)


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
