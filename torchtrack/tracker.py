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
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from torchtrack.appearance import Appearance, OccluderPoints, synthesize_appearance
from torchtrack.config import TrackerConfig
from torchtrack.filter import EKFState, UpdateResult, discretize, ekf_predict, iterated_update
from torchtrack.matching import ContourObservations, Matches, contour_measurements, match_points
from torchtrack.selection import CameraSelector

__all__ = ["FrameReport", "Tracker", "FrameSource", "initial_state"]

#: ``frame_source(k) -> images[b][c]``: a float tensor (H, W) in [0, 1], or a string saying why there
#: is no image (a missing or corrupt frame).
FrameSource = Callable[[int], Sequence[Sequence[torch.Tensor | str]]]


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
        part_visibility: (B, C, P) visibility indices.
        observability: (B, C, P) observability indices of the predicted motion (``"active"`` selection).
        matches: the matches of the final iteration (None when no update ran).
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


class Tracker:
    """Batched model-based tracker of one subject model seen by one calibrated rig.

    Args:
        model: the :class:`~torchtrack.model.BodyModel` (its dtype and device are the tracker's).
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        config: the :class:`~torchtrack.config.TrackerConfig`.
        fps: frame rate of the sessions.
        root: (4, 4) or (B, 4, 4) pose of the model's root in the world.
        backgrounds: ``backgrounds[b][c]``: background images (H, W) in [0, 1]; ``None`` where the session
            has precomputed masks, which the frame source then delivers in place of the images.
    """

    def __init__(self, model, cameras, config: TrackerConfig, fps: float, root: torch.Tensor, backgrounds):
        from torchtrack.evidence import BackgroundModel

        self.model = model
        dtype, device = model.nodes_local.dtype, model.nodes_local.device
        self.cameras = cameras.to(device=device, dtype=dtype)
        self.config = config
        self.fps = float(fps)
        self.root = root.to(device=device, dtype=dtype)
        self.occluders = OccluderPoints.from_model(model)
        fs = config.filter
        D = model.n_dof
        self.Phi, self.Qd = discretize(
            1.0 / self.fps, D, damping=fs.damping, q_acc_var=fs.acc_std**2, dtype=dtype, device=device
        )
        ev = config.evidence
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
        self.K = self.cameras.K.to(device="cpu", dtype=torch.float32)  # image evidence runs on the CPU
        self._undistort = [None] * len(self.cameras)
        for c in range(len(self.cameras)):
            if bool((self.cameras.dist[c] != 0).any()):
                one = self.cameras.subset([c]).to(device="cpu", dtype=torch.float32)
                self._undistort[c] = lambda uv, cam=one: cam.undistort_pixels(uv[None].to(torch.float32))[0].to(uv)
        self.evidence_config = ev.evidence_config()
        self.last_matches: Matches | None = None
        self.last_appearance: Appearance | None = None  # at the last updated state (the "current" contour)
        self.last_silhouettes: dict[tuple[int, int], torch.Tensor] = {}
        self.selector = CameraSelector(model, self.cameras, config.selection, self.root)

    # -- the paper's procedures ------------------------------------------------------------------
    def predict(self, state: EKFState) -> EKFState:
        """Predict: propagate mean and covariance by the exact discretisation of u_dot = A u + w."""
        u, P = ekf_predict(state.u, state.P, self.Phi, self.Qd)
        return EKFState(u, P)

    def synthesize_appearance(self, q: torch.Tensor, reuse: Appearance | None = None) -> Appearance:
        """SynthesizeAppearance: project the nodes, find occluding contours and occlusions."""
        m = self.config.matching
        return synthesize_appearance(
            self.model, self.cameras, q, self.root, occluders=self.occluders,
            occlusion_tol=m.occlusion_tol_m, roi_margin_px=self.config.evidence.roi_margin_px, reuse=reuse,
        )

    def select_cameras(self, appearance: Appearance, q: torch.Tensor):
        """SelectCameras: (B, C, P) cameras each part takes forces from, with the indices behind it.

        Returns:
            mask (B, C, P), visibility (B, C, P) and observability (B, C, P) or None.
        """
        return self.selector(appearance, q, self.last_appearance)

    def observe(self, images, appearance: Appearance) -> tuple[ContourObservations, list[list[str]]]:
        """Image evidence in every camera: silhouettes, occluding contours, Fit2DDeformableModel, k_z."""
        from torchtrack.evidence import extract_evidence

        B, C = len(images), len(images[0])
        rows, notes = [], []
        self.last_silhouettes = {}
        roi = appearance.roi.cpu().numpy()
        for b in range(B):
            row, note = [], []
            for c in range(C):
                img = images[b][c]
                name = self.cameras.names[c]
                if isinstance(img, str):
                    row.append(None)
                    note.append(f"{name}: {img}")
                    continue
                x0, y0, x1, y1 = (int(v) for v in roi[b, c])
                if x1 - x0 < 4 or y1 - y0 < 4:
                    row.append(None)
                    note.append(f"{name}: the model is out of view")
                    continue
                e = extract_evidence(
                    img, self.backgrounds[b][c], self.K[c], (x0, y0, x1, y1), self.evidence_config,
                    undistort=self._undistorter(c),
                )
                if e.empty:
                    note.append(f"{name}: empty silhouette")
                    row.append(None)
                    continue
                row.append({"z": e.z, "normal": e.normals_2d, "k": e.k_z, "weight": e.weights})
                self.last_silhouettes[(b, c)] = e.silhouette
            rows.append(row)
            notes.append(note)
        dtype, device = self.model.nodes_local.dtype, self.model.nodes_local.device
        return ContourObservations.stack(rows, dtype=dtype, device=device), notes

    def _undistorter(self, c: int):
        """``uv (N, 2) -> undistorted uv`` for camera ``c``, or None when it has no distortion."""
        return self._undistort[c]

    def match_and_measure(self, obs: ContourObservations, camera_mask: torch.Tensor, predicted: Appearance):
        """MatchAndMeasure as the filter's measurement function ``u -> (residual, G, r_var, mask)``.

        Each call re-projects the model at ``u`` (keeping the visibility and contour masks of the
        predicted appearance) and re-matches (iterated EKF); the last matches are kept in
        ``self.last_matches``.
        """
        m = self.config.matching
        var = self.config.filter.meas_std_px**2
        D = self.model.n_dof

        def measure(u: torch.Tensor):
            app = self.synthesize_appearance(u[:, D:], reuse=predicted)
            matches = match_points(
                obs, app, self.model.node_part, self.model.part_epsilon, camera_mask=camera_mask,
                eps_scale=m.eps_scale, max_distance_px=m.max_distance_px,
            )
            residual, G, weight, mask = contour_measurements(
                obs, matches, app, self.cameras, self.model.node_radius if m.rim_correction else None
            )
            r_var = var / weight.clamp_min(1e-3)
            self.last_matches = matches
            return residual, G, r_var, mask

        return measure

    def silhouette_support(self, appearance: Appearance) -> torch.Tensor:
        """(B, P) fraction of each part's visible nodes that project inside the observed silhouettes.

        NaN where no camera sees enough of the part. A tracked part whose model leaves the
        silhouettes has been lost, even when its remaining matches agree with each other.
        """
        B, C, N = appearance.visible.shape
        P = len(self.model.part_names)
        inside = torch.zeros(B, P, dtype=torch.float64)
        count = torch.zeros(B, P, dtype=torch.float64)
        part = self.model.node_part.cpu()
        for (b, c), sil in self.last_silhouettes.items():
            vis = appearance.visible[b, c].cpu()
            uv = appearance.uv[b, c].detach().cpu().round().long()
            H, W = sil.shape
            ok = vis & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            hit = torch.zeros(N, dtype=torch.bool)
            hit[ok] = sil[uv[ok, 1], uv[ok, 0]]
            inside[b] += torch.bincount(part[ok], weights=hit[ok].double(), minlength=P)
            count[b] += torch.bincount(part[ok], minlength=P).double()
        return torch.where(count >= 20, inside / count.clamp_min(1), torch.full_like(count, float("nan")))

    def state_update(self, predicted: EKFState, measure) -> UpdateResult:
        """StateUpdate: iterated EKF update with Mahalanobis gating and joint limits."""
        f = self.config.filter
        return iterated_update(
            predicted.u, predicted.P, measure, iterations=f.iterations, gate_chi2=f.gate_chi2,
            lower=self.model.lower, upper=self.model.upper,
        )

    # -- the loop ----------------------------------------------------------------------------------
    def motion_estimation(
        self, start: int, end: int, u_start: torch.Tensor, P_start: torch.Tensor, frames: FrameSource
    ):
        """MotionEstimation(startT, endT, M, u_start, P_start): yields a :class:`FrameReport` per frame.

        The start state is refined by an update on frame ``start`` itself (the paper takes it as
        known), then every following frame is predicted, matched and updated.
        """
        state = EKFState(u_start, P_start)
        for k in range(start, end):
            clock = _Clock()
            with clock("predict"):
                predicted = self.predict(state) if k > start else state
            with clock("synthesize"):
                appearance = self.synthesize_appearance(predicted.q)
            with clock("select"):
                camera_mask, visibility, observability = self.select_cameras(appearance, predicted.q)
            with clock("evidence"):
                obs, notes = self.observe(frames(k), appearance)
            with clock("match_update"):
                measure = self.match_and_measure(obs, camera_mask, appearance)
                state, update, status, mean_nis = self.accept(predicted, obs, measure, appearance, notes)
            D = self.model.n_dof
            yield FrameReport(
                frame=k, q=state.q.clone(), q_std=state.P.diagonal(dim1=-2, dim2=-1)[:, D:].clamp_min(0).sqrt(),
                status=status, notes=notes, camera_mask=camera_mask, part_visibility=visibility,
                observability=observability, matches=self.last_matches, update=update,
                node_part=self.model.node_part, timings=clock.seconds, mean_nis=mean_nis,
            )

    def accept(self, predicted: EKFState, obs: ContourObservations, measure, appearance: Appearance, notes):
        """StateUpdate where there is evidence, and the verdict on every batch element.

        An update is refused (the element is *lost* and predicted through) when its innovation
        is far beyond its covariance or every match was gated; an accepted update is still
        *lost* when a part's model has left the observed silhouettes.

        Returns:
            the new state, the update (None without evidence), the statuses and the mean NIS.
        """
        B = predicted.u.shape[0]
        self.last_matches = None
        has_obs = obs.mask.flatten(1).any(1)
        if not bool(has_obs.any()):
            self.last_appearance = appearance
            return predicted, None, ["predicted"] * B, None
        update = self.state_update(predicted, measure)
        # the NIS of every valid row, gated ones included: the used rows alone never exceed the gate
        valid = update.used | update.gated
        mean_nis = (update.nis * valid).sum(1) / valid.sum(1).clamp_min(1).to(update.nis.dtype)
        all_gated = (update.n_used == 0) & update.gated.any(1)
        lost = (mean_nis > self.config.filter.lost_nis) | all_gated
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
                    if f == f and f < self.config.filter.lost_support:  # not NaN and too low
                        status[b] = "lost"
                        notes[b].append(f"{name}: {100 * f:.0f}% of its visible surface inside the silhouettes")
        return state, update, status, mean_nis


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


def initial_state(model, q0: torch.Tensor, config: TrackerConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """u_start = (0, q0) and a diagonal P_start from the config. q0: (B, D)."""
    f = config.filter
    s = EKFState.from_prior(q0, q_var=f.init_q_std**2, q_dot_var=f.init_qdot_std**2)
    return s.u, s.P
