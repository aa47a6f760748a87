"""MatchAndMeasure: a frame's image evidence matched to the model, as the filter's measurement.

The paper's procedure in three steps, each one function of its inputs:

* :class:`ImageEvidence` (``observe``): every camera's silhouette, occluding contours, smooth
  contour model and contour planes k_z (:func:`~torchtrack.evidence.extract_evidence`), in the
  predicted regions of interest, once per image source and evidence settings, for all the batch
  elements that share them: a :class:`FrameEvidence`.
* :func:`measure`: at a state u, the model projected again, its occluding-contour nodes matched to
  the contour points (:func:`~torchtrack.matching.match_points`), the internal occluding contours
  searched from their nodes (:func:`inner_contours`), and the rows the filter takes
  (:func:`~torchtrack.matching.contour_measurements`): a :class:`Measurement`.
* :func:`silhouette_support`: how much of each part's model lies inside the observed silhouettes.

:func:`measure` writes nothing: the same inputs give the same :class:`Measurement`, and the
iterated update calls it once per linearisation. What it needs besides the frame and the state
(the model, the rig, the settings) is a :class:`MeasureSetup`, fixed for a tracker. The image
evidence and the internal-contour search run on the CPU, the rows on the model's device.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from torchtrack.appearance import Appearance
from torchtrack.matching import ContourObservations, Matches, contour_measurements, match_points

__all__ = [
    "FrameEvidence",
    "ImageEvidence",
    "InnerContours",
    "MeasureSetup",
    "Measurement",
    "inner_contours",
    "measure",
    "row_groups",
    "silhouette_support",
]

#: pixels on either side of an internal contour point that must lie inside the observed silhouette
INNER_SIDE_PX = 2.5


@dataclass(frozen=True)
class FrameEvidence:
    """The image evidence of one frame, for every batch element.

    Attributes:
        images: ``images[s][c]``, the frame's input of every image source and camera: a float tensor
            (H, W) in [0, 1] (a precomputed mask where the source has no images), or a string saying
            why there is none.
        obs: the outline's contour points (B, C, S).
        silhouettes: ``(b, c) -> (H, W)`` bool, the observed silhouette of element b in camera c, where
            a non-empty one was extracted in its region of interest.
        notes: per batch element, per-camera remarks (missing frame, empty silhouette, out of view).
    """

    images: Sequence[Sequence[torch.Tensor | str]]
    obs: ContourObservations
    silhouettes: dict[tuple[int, int], torch.Tensor]
    notes: list[list[str]]


@dataclass(frozen=True)
class InnerContours:
    """Internal occluding contours found from their nodes (:func:`inner_contours`).

    Attributes:
        obs: the contour points (B, C, S), their normals (the nodes' image normals) and k_z.
        node: (B, C, S) the node that found each point (0 where ``obs.mask`` is False).
    """

    obs: ContourObservations
    node: torch.Tensor


@dataclass(frozen=True)
class Measurement:
    """The filter's measurement at one state: one row per contour point of every camera, the
    outline's C * S_out first, then the internal contours' C * S_in (M rows in all).

    Attributes:
        residual: (B, M) distance along the image contour's normal, pixels.
        G: (B, M, 2D) Jacobian of the residual with respect to the state u = (q_dot, q).
        r_var: (B, M) variance of every row, pixels^2 (``meas_std_px^2`` over the point's weight).
        mask: (B, M) the rows that apply a force.
        group: (B, M) the group of every row, ``(kind * C + camera) * P + part`` with kind 0 for the
            outline and 1 for the internal contours: the rows of a group share the offset of
            ``[filter] common_offset_std_px``.
        matches: the outline's matches.
        inner: the internal contours' matches (None where none were searched or found).
    """

    residual: torch.Tensor
    G: torch.Tensor
    r_var: torch.Tensor
    mask: torch.Tensor
    group: torch.Tensor
    matches: Matches
    inner: Matches | None

    @property
    def rows(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(residual, G, r_var, mask, group)``, what :func:`~torchtrack.filter.iterated_update`'s
        measurement function returns."""
        return self.residual, self.G, self.r_var, self.mask, self.group


@dataclass(frozen=True)
class MeasureSetup:
    """What a measurement takes besides the frame's evidence and the state, fixed for a tracker.

    Attributes:
        model: the :class:`~torchtrack.model.BodyModel`.
        cameras: the :class:`~torchtrack.camera.Cameras`, on the model's device and dtype.
        synthesize: ``(q (B, D), reuse) -> Appearance``, SynthesizeAppearance with the tracker's settings.
        settings: the :class:`~torchtrack.config.MatchingSettings`.
        meas_var: (B,) variance of one contour-point measurement, pixels^2.
        eps_scale: (B,) the factor of every part's epsilon_i in the matching.
        max_distance_px: (B,) the matching's farthest distance, pixels.
        K: (C, 3, 3) float32 CPU intrinsics, for the contour planes of the internal contours.
        undistort: per camera, ``uv (N, 2) -> undistorted uv``, or None without distortion.
        sources: (B,) the image source of every batch element.
        has_images: per image source: it delivers images (else precomputed masks, without internal
            contours).
    """

    model: object
    cameras: object
    synthesize: Callable[..., Appearance]
    settings: object
    meas_var: torch.Tensor
    eps_scale: torch.Tensor
    max_distance_px: torch.Tensor
    K: torch.Tensor
    undistort: tuple[Callable[[torch.Tensor], torch.Tensor] | None, ...]
    sources: tuple[int, ...]
    has_images: tuple[bool, ...]


class ImageEvidence:
    """The image evidence of one rig's frames: :meth:`__call__` gives a frame's :class:`FrameEvidence`.

    Args:
        camera_names: the C cameras' names (for the notes).
        backgrounds: ``backgrounds[s][c]``, the :class:`~torchtrack.evidence.BackgroundModel` of every
            image source and camera.
        K: (C, 3, 3) float32 CPU intrinsics.
        undistort: per camera, ``uv -> undistorted uv`` or None.
        groups: ``(source, settings, members)``: the batch elements ``members`` share the evidence of
            image source ``source`` under the :class:`~torchtrack.config.EvidenceSettings` ``settings``.
        has_images: per image source: it delivers images (else precomputed masks).
        min_area_px: the smallest silhouette component kept by :meth:`frame_silhouettes`.
        workers: threads extracting the cameras' evidence in parallel (1: in the calling thread); the
            results do not depend on it.
        dtype, device: those of the observations handed to the matching.
        prefetch: where :meth:`prefetch` extracts the next frame: ``"process"`` (a worker process,
            :mod:`torchtrack.lookahead`, with ``loader``; else as ``"thread"``), ``"thread"`` (the
            evidence threads) or ``"off"``. The results do not depend on it.
        loader: the :class:`~torchtrack.lookahead.FrameLoader` of the image sources, for ``"process"``.
    """

    def __init__(self, camera_names, backgrounds, K, undistort, groups, has_images, *, min_area_px: int,
                 workers: int, dtype, device, prefetch: str = "thread", loader=None) -> None:
        self.camera_names, self.backgrounds, self.K, self.undistort = list(camera_names), backgrounds, K, undistort
        self.groups, self.has_images, self.min_area_px = groups, has_images, min_area_px
        self.workers, self.dtype, self.device = workers, dtype, device
        self.prefetch_mode, self.loader = prefetch, loader
        # shared by regroup(): "pool", the evidence threads, started on first use; "ahead", the next
        # frame's extractions started by prefetch(): (its images' future, {job key: future})
        self._threads: dict = {}

    def close(self) -> None:
        """Stop the evidence threads and process (a later call starts them again)."""
        self._drop_ahead()
        pool = self._threads.pop("pool", None)
        if pool is not None:
            pool.shutdown(wait=True)
        process = self._threads.pop("process", None)
        if process is not None:
            process.close()

    def _process(self):
        """The :class:`~torchtrack.lookahead.EvidenceProcess`, started on first use; None where
        ``prefetch`` is not ``"process"``, without a loader, or where no worker can start (not on Linux)."""
        from torchtrack.lookahead import EvidenceProcess, process_available

        if self.prefetch_mode != "process" or self.loader is None or not process_available():
            return None
        if "process" not in self._threads:
            self._threads["process"] = EvidenceProcess(self.loader, self.backgrounds, self.K, self.undistort)
        return self._threads["process"]

    def _pool(self):
        if "pool" not in self._threads:
            from concurrent.futures import ThreadPoolExecutor

            self._threads["pool"] = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="evidence")
        return self._threads["pool"]

    def _drop_ahead(self) -> None:
        ahead = self._threads.pop("ahead", None)
        if ahead is not None:
            for fut in ahead[1].values():
                fut.cancel()

    def _jobs(self, images, roi, previous_roi, notes=None):
        """The extractions of a frame: ``(camera, members seeing it, key, (image, background, K, box,
        settings, undistort))`` per camera and image source, ``images`` a frame's images or None (only
        the keys, for :meth:`prefetch`).

        The box is the union of the members' regions of interest ``roi`` (B, C, 4) or, when the
        union of their ``previous_roi`` grown by ``[evidence] lookahead_px`` holds it (both clipped
        to the image), that grown box: the box the last frame's :meth:`prefetch` extracted in.
        """
        from torchtrack.evidence.silhouette import clip_roi

        jobs = []
        for c in range(len(self.camera_names)):
            name = self.camera_names[c]
            for s, ev_config, members in self.groups:
                img = None if images is None else images[s][c]
                if isinstance(img, str):
                    if notes is not None:
                        for b in members:
                            notes[b].append(f"{name}: {img}")
                    continue
                seen = []
                for b in members:
                    x0, y0, x1, y1 = (int(v) for v in roi[b, c])
                    if x1 - x0 < 4 or y1 - y0 < 4:
                        if notes is not None:
                            notes[b].append(f"{name}: the model is out of view")
                    else:
                        seen.append(b)
                if not seen:
                    continue
                box = _union(roi[seen, c])
                if previous_roi is not None and ev_config.lookahead_px > 0 and img is not None:
                    grown = _grow(_union(previous_roi[seen, c]), ev_config.lookahead_px)
                    h, w = img.shape[-2:]
                    if _holds(clip_roi(grown, w, h), clip_roi(box, w, h)):
                        box = grown
                key = (c, s, box, ev_config)
                jobs.append((c, seen, key, (img, self.backgrounds[s][c], self.K[c], box, ev_config,
                                            self.undistort[c])))
        return jobs

    def prefetch(self, k: int, images_ahead, roi: torch.Tensor) -> None:
        """Start extracting frame ``k``'s evidence, the next frame's, while this frame is tracked.

        ``images_ahead`` is frame ``k``'s images as a future (the frame source's look-ahead), and
        ``roi`` (B, C, 4) this frame's regions of interest: each camera is extracted in the box that
        the next call, handed ``roi`` as its ``previous_roi``, takes when its own regions lie inside
        (:meth:`_jobs`), in a worker process or the evidence threads (``prefetch``). That call takes
        these results in place of its own extraction; a job it does not take is cancelled. Nothing
        starts without a look-ahead.
        """
        self._drop_ahead()
        if self.prefetch_mode == "off" or images_ahead is None:
            return
        jobs = []
        for c, _, key, args in self._jobs(None, roi.cpu().numpy(), None):
            config = args[4]
            if config.lookahead_px > 0:
                grown = _grow(args[3], config.lookahead_px)
                jobs.append(((c, key[1], grown, config), key[1], c, grown, config))
        if not jobs:
            return
        process = self._process()
        if process is not None:  # the whole-frame silhouettes of the searches too, from the same decode
            sources = sorted({s for s, _, _ in self.groups if self.has_images[s]})
            started = process.submit(k, jobs, [(("silhouettes", s), s, self.min_area_px) for s in sources])
        else:
            pool = self._pool()

            def run(s, c, box, config):
                from torchtrack.evidence import extract_evidence

                img = images_ahead.result()[s][c]
                if isinstance(img, str):
                    return None
                return extract_evidence(img, self.backgrounds[s][c], self.K[c], box, config,
                                        undistort=self.undistort[c])

            started = {key: pool.submit(run, s, c, box, config) for key, s, c, box, config in jobs}
        self._threads["ahead"] = (images_ahead, started)

    def _ahead_for(self, images) -> dict:
        """The extractions :meth:`prefetch` started for ``images`` (none for other images)."""
        ahead = self._threads.get("ahead")
        if ahead is None:
            return {}
        fut, started = ahead
        if not fut.done() or fut.cancelled() or fut.exception() is not None or fut.result() is not images:
            return {}
        return started

    def regroup(self, groups) -> ImageEvidence:
        """The same evidence under other ``groups`` (``(source, settings, members)``), sharing the
        backgrounds and the threads: the evidence of a subset of the batch elements."""
        other = copy.copy(self)
        other.groups = groups
        return other

    def __call__(self, images, appearance: Appearance, previous_roi: torch.Tensor | None = None) -> FrameEvidence:
        """Image evidence in every camera: silhouettes, occluding contours, Fit2DDeformableModel, k_z.

        ``images[s][c]`` holds one row per image source. The evidence of a source and camera is
        extracted once for all the batch elements that share it (same source, same evidence
        settings), in the union of their regions of interest (``appearance.roi``), or in the last
        frame's (``previous_roi`` (B, C, 4)) grown by ``[evidence] lookahead_px`` where those hold
        them; an element whose model is out of view gets none.
        """
        from torchtrack.evidence import extract_evidence

        B, C = appearance.roi.shape[:2]
        rows: list[list[dict | None]] = [[None] * C for _ in range(B)]
        notes: list[list[str]] = [[] for _ in range(B)]
        silhouettes: dict[tuple[int, int], torch.Tensor] = {}
        previous = None if previous_roi is None else previous_roi.cpu().numpy()
        jobs = self._jobs(images, appearance.roi.cpu().numpy(), previous, notes)
        ahead = self._ahead_for(images)
        if ahead:
            self._drop_ahead_except({job[2] for job in jobs} | {k for k in ahead if k[0] == "silhouettes"})
            self._threads["silhouettes"] = (images, {k[1]: v for k, v in ahead.items() if k[0] == "silhouettes"})
        else:
            self._drop_ahead()

        def extract(args):
            img, background, K, box, config, undistort = args
            return extract_evidence(img, background, K, box, config, undistort=undistort)

        # the cameras' images are independent: extract them in parallel threads (torch and numpy release
        # the GIL), each result in its own slot, so the outcome does not depend on the thread count; an
        # extraction prefetch() started in the same box is taken as it is
        todo = [job for job in jobs if job[2] not in ahead]
        if self.workers > 1 and len(todo) > 1:
            computed = dict(zip((job[2] for job in todo), self._pool().map(extract, [job[3] for job in todo])))
        else:
            computed = {job[2]: extract(job[3]) for job in todo}
        found = [computed[job[2]] if job[2] in computed else _taken(ahead[job[2]]) for job in jobs]
        self._threads.pop("ahead", None)
        missing = [i for i, e in enumerate(found) if e is None]  # the look-ahead failed: extract them here
        for i, e in zip(missing, [extract(jobs[i][3]) for i in missing]):
            found[i] = e
        jobs = [(c, seen, args) for c, seen, _, args in jobs]
        for (c, seen, _), e in zip(jobs, found):
            if e.empty:
                for b in seen:
                    notes[b].append(f"{self.camera_names[c]}: empty silhouette")
                continue
            row = {"z": e.z, "normal": e.normals_2d, "k": e.k_z, "weight": e.weights}
            for b in seen:
                rows[b][c] = row
                silhouettes[(b, c)] = e.silhouette
        obs = ContourObservations.stack(rows, dtype=self.dtype, device=self.device)
        return FrameEvidence(images, obs, silhouettes, notes)

    def _drop_ahead_except(self, keys) -> None:
        """Cancel the prefetched extractions whose keys are not among ``keys`` (not needed any more)."""
        ahead = self._threads.get("ahead")
        if ahead is not None:
            for key, fut in ahead[1].items():
                if key not in keys:
                    fut.cancel()

    def frame_silhouettes(self, images, source: int) -> list[torch.Tensor | None]:
        """The observed silhouettes (H, W) bool of image source ``source`` over the whole frame, per
        camera (None without a usable image): the pose search looks everywhere, not only around the
        prediction."""
        from torchtrack.evidence.silhouette import subtract_background

        ahead = self._threads.get("silhouettes")
        if ahead is not None and ahead[0] is images and source in ahead[1]:
            found = _taken(ahead[1][source])  # extracted ahead with the frame's evidence
            if found is not None:
                return found
        out: list[torch.Tensor | None] = []
        for c in range(len(self.camera_names)):
            img = images[source][c]
            if isinstance(img, str):
                out.append(None)
            elif not self.has_images[source]:  # a precomputed mask
                out.append(torch.as_tensor(img) > 0.5)
            else:
                img = torch.as_tensor(img, dtype=torch.float32)
                out.append(subtract_background(img, self.backgrounds[source][c], None,
                                               min_area_px=self.min_area_px)[1])
        return out


def _taken(started):
    """A prefetched extraction's result, or None where it failed (extracted again by the caller,
    which raises the error if it belongs to the input)."""
    try:
        return started.result()
    except Exception:
        return None


def _union(boxes) -> tuple[int, int, int, int]:
    """The box (x0, y0, x1, y1) holding every row of ``boxes`` (n, 4)."""
    return (int(boxes[:, 0].min()), int(boxes[:, 1].min()), int(boxes[:, 2].max()), int(boxes[:, 3].max()))


def _grow(box: tuple[int, int, int, int], pad: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = box
    return (x0 - pad, y0 - pad, x1 + pad, y1 + pad)


def _holds(outer: tuple[int, int, int, int], inner: tuple[int, int, int, int]) -> bool:
    return outer[0] <= inner[0] and outer[1] <= inner[1] and outer[2] >= inner[2] and outer[3] >= inner[3]


def inner_contours(
    evidence: FrameEvidence, appearance: Appearance, camera_mask: torch.Tensor, setup: MeasureSetup
) -> InnerContours | None:
    """Internal occluding contours: for every predicted rim node in front of another part (whose
    part selected the camera), the strongest intensity step along its image normal.

    A step is kept only with the observed silhouette (``evidence.silhouettes``) on both of its
    sides, :data:`INNER_SIDE_PX` away: that rejects the outline's own edge and the searches of a part
    that has left the silhouette.

    Args:
        evidence: the frame's evidence.
        appearance: the appearance at the state searched from.
        camera_mask: (B, C, P) the cameras each part selected.
        setup: the model, rig and settings.

    Returns:
        the contour points with the nodes that found them, or None where the settings turn them off
        or no element found any.
    """
    from torchtrack.evidence.curve import contour_plane_normals
    from torchtrack.evidence.edges import search_along_normals
    from torchtrack.evidence.silhouette import luminance

    m = setup.settings
    if not m.inner_contours or appearance.inner_contour is None:
        return None
    model = setup.model
    B, C, N = appearance.inner_contour.shape
    wanted = (appearance.inner_contour & camera_mask[:, :, model.node_part]).cpu()
    rows: list[list[dict | None]] = [[None] * C for _ in range(B)]
    found_nodes: dict[tuple[int, int], torch.Tensor] = {}
    uv_all = appearance.uv.detach().to(device="cpu", dtype=torch.float32)
    n_all = appearance.n_cam.detach()[..., :2].to(device="cpu", dtype=torch.float32)
    for b in range(B):
        s = setup.sources[b]
        if not setup.has_images[s]:
            continue
        for c in range(C):
            img = evidence.images[s][c]
            idx = torch.nonzero(wanted[b, c]).flatten()
            if isinstance(img, str) or idx.numel() == 0 or (b, c) not in evidence.silhouettes:
                continue  # no frame, no rim to search, or no silhouette (none observed, or out of view)
            img = luminance(torch.as_tensor(img, dtype=torch.float32))
            n2 = n_all[b, c, idx]
            n2 = n2 / (n2 * n2).sum(-1, keepdim=True).sqrt().clamp_min(1e-6)
            z, _, ok = search_along_normals(
                img, uv_all[b, c, idx], n2, radius_px=m.inner_search_px, min_step=m.inner_min_step
            )
            # an internal contour has the silhouette on both sides: this rejects the outline's own
            # edge, and every search of a part that has left the silhouette
            sil = evidence.silhouettes[(b, c)]
            for side in (-INNER_SIDE_PX, INNER_SIDE_PX):
                ok &= _lookup(sil, z + side * n2)[0]
            if not bool(ok.any()):
                continue
            z, n2 = z[ok], n2[ok]
            tangent = torch.stack([n2[:, 1], -n2[:, 0]], -1)  # outward normal (-t_y, t_x) = n2
            k = contour_plane_normals(z, tangent, setup.K[c], outward=n2, undistort=setup.undistort[c])
            rows[b][c] = {"z": z, "normal": n2, "k": k, "weight": torch.full((len(z),), m.inner_weight)}
            found_nodes[(b, c)] = idx[ok]
    if not found_nodes:
        return None
    dtype, device = model.nodes_local.dtype, model.nodes_local.device
    obs = ContourObservations.stack(rows, dtype=dtype, device=device)
    node = torch.zeros(obs.mask.shape, dtype=torch.long)
    for (b, c), idx in found_nodes.items():
        node[b, c, : len(idx)] = idx
    return InnerContours(obs, node.to(device))


def row_groups(node: torch.Tensor, kind: int, node_part: torch.Tensor, n_parts: int) -> torch.Tensor:
    """(B, C * S) group of the rows of the nodes ``node`` (B, C, S): ``(kind * C + camera) * P + part``."""
    B, C, S = node.shape
    camera = torch.arange(C, device=node.device).view(1, C, 1)
    return ((kind * C + camera) * n_parts + node_part[node]).reshape(B, C * S)


def measure(
    u: torch.Tensor,
    evidence: FrameEvidence,
    predicted: Appearance,
    q_pred: torch.Tensor,
    camera_mask: torch.Tensor,
    setup: MeasureSetup,
) -> Measurement:
    """MatchAndMeasure at the state ``u`` (B, 2D): the frame's evidence matched to the model there.

    The model is projected again at ``u``, keeping the visibility and contour masks of the
    ``predicted`` appearance (computed at ``q_pred`` (B, D)); at the prediction itself that appearance
    is taken as it is. Away from the prediction the internal occluding contours are measured too
    (:func:`inner_contours`), searched from the nodes at ``u``: from the iterated update's second
    linearisation on, the search starts from an estimate already corrected by the outlines, nearer
    the edges than the prediction. Contour points of a camera are matched only to the parts that
    selected it (``camera_mask`` (B, C, P)).

    Returns:
        the :class:`Measurement`; nothing else is written.
    """
    model, m = setup.model, setup.settings
    D = model.n_dof
    at_prediction = u.shape == (q_pred.shape[0], 2 * D) and torch.equal(u[:, D:], q_pred)
    app = predicted if at_prediction else setup.synthesize(u[:, D:], reuse=predicted)
    obs = evidence.obs
    matches = match_points(
        obs, app, model.node_part, model.part_epsilon, camera_mask=camera_mask,
        eps_scale=setup.eps_scale, max_distance_px=setup.max_distance_px,
        chunk=1,  # one element at a time: its (C, S, Nc) temporaries stay in cache (faster for B > 1)
    )
    radius = model.node_radius if m.rim_correction else None
    P = len(model.part_names)
    residual, G, weight, mask = contour_measurements(obs, matches, app, setup.cameras, radius)
    group = row_groups(matches.node, 0, model.node_part, P)
    inner = None if at_prediction else inner_contours(evidence, app, camera_mask, setup)
    inner_matches = None if inner is None else Matches.fixed(inner.obs, inner.node, app)
    if inner is not None:
        rows = contour_measurements(inner.obs, inner_matches, app, setup.cameras, radius)
        rows = (*rows, row_groups(inner.node, 1, model.node_part, P))
        residual, G, weight, mask, group = (
            torch.cat(pair, 1) for pair in zip((residual, G, weight, mask, group), rows)
        )
    r_var = setup.meas_var.unsqueeze(-1) / weight.clamp_min(1e-3)
    return Measurement(residual, G, r_var, mask, group, matches, inner_matches)


def silhouette_support(
    appearance: Appearance, silhouettes: dict[tuple[int, int], torch.Tensor], node_part: torch.Tensor, n_parts: int
) -> torch.Tensor:
    """(B, P) fraction of each part's visible nodes that project inside the observed ``silhouettes``
    (:attr:`FrameEvidence.silhouettes`).

    NaN where no camera sees enough of the part (20 nodes). A tracked part whose model leaves the
    silhouettes has been lost, even when its remaining matches agree with each other.
    """
    B = appearance.visible.shape[0]
    inside = torch.zeros(B, n_parts, dtype=torch.float64)
    count = torch.zeros(B, n_parts, dtype=torch.float64)
    part = node_part.cpu()
    for (b, c), sil in silhouettes.items():
        hit, in_image = _lookup(sil, appearance.uv[b, c].detach().cpu())
        ok = appearance.visible[b, c].cpu() & in_image
        inside[b] += torch.bincount(part[ok], weights=hit[ok].double(), minlength=n_parts)
        count[b] += torch.bincount(part[ok], minlength=n_parts).double()
    return torch.where(count >= 20, inside / count.clamp_min(1), torch.full_like(count, float("nan")))


def _lookup(mask: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The boolean image ``mask`` (H, W) at the pixels nearest ``uv`` (M, 2, CPU): (M,) values (False
    outside the image) and (M,) whether each pixel is inside the image."""
    H, W = mask.shape
    px = uv.round().long()
    ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    hit = torch.zeros(len(uv), dtype=torch.bool)
    hit[ok] = mask[px[ok, 1], px[ok, 0]].bool()
    return hit, ok
