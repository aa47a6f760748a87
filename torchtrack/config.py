"""Tracker settings: small frozen dataclasses, loaded from TOML files such as those in ``configs/``.

A config file has one table per settings group (``[filter]``, ``[appearance]``, ``[evidence]``,
``[matching]``, ``[selection]``, ``[model]``, ``[output]``, ``[search]``, ``[hypotheses]``). Every key is optional; an
unknown table or key, a value of the wrong type or outside its range is a
:class:`~torchtrack.errors.ConfigError` naming the file and the key, raised before any
work starts. A key of :data:`MOVED_KEYS` still loads from its old table, with a deprecation
warning. The config actually used is written back into every run folder.

The package ships ``default.toml`` (every key at its default, with its description) and
``fast.toml``; :func:`load_config` takes them by name (``"fast"``), and :func:`shipped_configs`
says where they are, to copy and edit.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from torchtrack._files import read_toml
from torchtrack._resources import shipped_folder
from torchtrack.errors import ConfigError

__all__ = [
    "FilterSettings",
    "AppearanceSettings",
    "EvidenceSettings",
    "MatchingSettings",
    "SelectionSettings",
    "ModelSettings",
    "OutputSettings",
    "SearchSettings",
    "HypothesesSettings",
    "TrackerConfig",
    "load_config",
    "shipped_configs",
    "config_to_dict",
    "result_settings",
]


def _range(lo: float | None = None, hi: float | None = None, *, lo_open=False, choices=None):
    return {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}


@dataclass(frozen=True)
class FilterSettings:
    """The extended Kalman filter (state u = (q_dot, q), system model u_dot = A u + w).

    Attributes:
        damping: c in A = [[-c I, 0], [I, 0]], 1/s: between measurements the predicted velocity
            decays as e^{-c t}. The paper uses c = 1. Raise it for motion that stops and starts,
            lower it towards 0 for motion that keeps its speed.
        acc_std: standard deviation of the white generalised acceleration noise, rad/s^2 (m/s^2 for
            prismatic joints); sets Q. Raise it when the estimate lags behind fast motion, lower it
            when it jitters on slow motion or noisy images.
        meas_std_px: standard deviation of one contour-point measurement along the contour normal,
            pixels. Raise it for blurred, compressed or low-resolution images.
        iterations: linearisations of the iterated EKF update (1 = plain EKF); the first sees the
            outlines only, the later ones the internal contours too. Each one projects and matches
            the model again: fewer is faster. ``search_damping`` damps the first one; use at least
            3 with it.
        init_q_std: initial standard deviation of q around the given start pose (the session's
            [initial]), rad. Raise it when [initial] is only roughly known.
        init_qdot_std: initial standard deviation of q_dot around 0, rad/s. Raise it when the
            subject already moves at the first frame.
        gate_chi2: Mahalanobis gate of one measurement: a row whose normalised innovation squared
            under the prediction exceeds this is not used (chi-square, 1 degree of freedom: 16
            rejects about 6e-5 of the correct rows). Lower it to reject wrong matches sooner.
        lost_nis: a frame is *lost* when the mean normalised innovation squared of its matches
            exceeds this (about 1 when the model fits the images). Lower it to report divergence
            sooner, raise it if frames that fit are reported lost.
        lost_support: ... or when less than this fraction of a part's visible surface nodes projects
            inside the observed silhouettes; a lost part is searched again (``[search] reacquire``).
            Lower it for silhouettes that miss parts of the subject (low contrast, shadows).
        huber: Huber threshold of the iterated update, in standard deviations of a measurement: rows
            with larger residuals are down-weighted (iteratively reweighted least squares), which
            bounds the pull of wrong matches and local shape errors. Lower it when wrong matches pull
            the model off; 0 gives plain least squares.
        common_offset_std_px: standard deviation of an offset along the normals shared by all the
            contour points of one part in one camera (its outline dilated or eroded by the part's
            radius error, the silhouette threshold or blur), pixels. The update marginalises it, so
            the pose is not bent to explain a thicker or thinner outline. Raise it for a model whose
            girths are uncertain (a template rather than an acquired model); 0 treats every point as
            independent.
        search_damping: damping factor of the update's first linearisation (the outlines only: it
            chooses where the model is projected again and the internal contours are searched) along
            the combinations of joints that the outlines observe only by cancellation, such as a
            forearm's pitch while it crosses the torso: there an outline's shape error would move the
            estimate far and the search would then lock on to the wrong edges. Two joints correlated
            by rho get about ``search_damping * rho`` times their information along their
            difference (:func:`~torchtrack.filter.cancellation_damping`). The later linearisations
            are plain, so a fast motion still gets there; with fewer than 3 iterations it delays fast
            motion. 0: off.
        pose_prior_std: standard deviation of a weak prior that pulls every revolute joint with
            limits (not a free root's continuous yaw, nor a translation) towards the model's rest
            pose (clamped to its limits), rad, applied at every
            update as one more measurement per joint (robust: the Huber weights and the gate apply).
            A joint that the outlines observe is held by them; one they barely observe (a hanging
            arm's axial rotation against its forearm's pronation, a straight limb's twist) no
            longer drifts without bound. 0: off.
    """

    damping: float = field(default=1.0, metadata=_range(0.0, 100.0))
    acc_std: float = field(default=60.0, metadata=_range(0.0, 1e4, lo_open=True))
    meas_std_px: float = field(default=1.0, metadata=_range(0.0, 100.0, lo_open=True))
    iterations: int = field(default=3, metadata=_range(1, 50))
    init_q_std: float = field(default=0.02, metadata=_range(0.0, 10.0, lo_open=True))
    init_qdot_std: float = field(default=0.5, metadata=_range(0.0, 100.0, lo_open=True))
    gate_chi2: float = field(default=16.0, metadata=_range(0.0, 1e6, lo_open=True))
    lost_nis: float = field(default=50.0, metadata=_range(0.0, 1e9, lo_open=True))
    lost_support: float = field(default=0.6, metadata=_range(0.0, 1.0))
    huber: float = field(default=1.5, metadata=_range(0.0, 100.0))
    common_offset_std_px: float = field(default=0.5, metadata=_range(0.0, 100.0))
    search_damping: float = field(default=0.3, metadata=_range(0.0, 1e3))
    pose_prior_std: float = field(default=0.5, metadata=_range(0.0, 100.0))


@dataclass(frozen=True)
class AppearanceSettings:
    """SynthesizeAppearance: the model's nodes projected into every camera, their visibility and
    occluding contours, and the region of interest around them.

    Attributes:
        roi_margin_px: margin around the projected model's bounding box, pixels; the evidence is
            extracted inside that region only. Raise it when the subject moves farther than this
            between two frames.
        occlusion_tol_m: depth tolerance of the node visibility test, metres: a node is hidden when
            another part is nearer than its depth minus this. Raise it for coarse meshes.
        exact_self_occlusion: decide the rim nodes that the coarse depth buffer hides behind their
            own part by casting the camera's ray against the part's triangles (the buffer hides the
            rims of a limb inclined towards the camera). It costs time every frame; turn it on when
            limbs often point at a camera. The README gives its measured effect.
    """

    roi_margin_px: int = field(default=40, metadata=_range(0, 10000))
    occlusion_tol_m: float = field(default=0.03, metadata=_range(0.0, 10.0))
    exact_self_occlusion: bool = False


@dataclass(frozen=True)
class EvidenceSettings:
    """Image evidence of every camera: background subtraction, occluding contours, the smooth 2D
    contour model and the contour planes k_z (:func:`torchtrack.evidence.extract_evidence`).

    Constructed directly, the settings are checked as a config file's are (a
    :class:`~torchtrack.errors.ConfigError` names the key).

    Attributes:
        k_sigma: silhouette threshold in units of the background noise sigma, estimated per camera
            from its background image (threshold = k_sigma * sqrt(2) * sigma + margin). Raise it
            for flicker or compression noise, lower it for a subject of little contrast.
        margin: constant added to the threshold, grey levels in [0, 1] (0.02 is 5 of 255). Raise it
            for slow changes of the lighting that the noise level does not cover.
        min_area_px: silhouette components smaller than this many pixels are dropped (specks of
            noise). Lower it at low resolution, where a hand covers few pixels.
        use_canny: weigh contour points by the support of Canny edges on the outline: a point with
            no image edge nearby (a shadow, a blurred outline) counts less.
        canny_low: Canny hysteresis low threshold, on kornia's unnormalised Sobel magnitude of the
            [0, 1] grey levels.
        canny_high: Canny hysteresis high threshold. Lower both for images of little contrast.
        unsupported_weight: weight of contour points without a Canny edge nearby, in [0, 1]
            (1: the edges do not matter).
        refine_radius_px: half-length of the sub-pixel search profile along the normal, pixels.
            Raise it for blurred images.
        smoothness_px: smoothing length of the closed contour curve, pixels. Raise it for jagged
            silhouettes; lower it to keep small features.
        ctrl_spacing_px: control-point spacing of the contour curve, pixels; smaller follows finer
            detail, at more cost.
        contour_spacing_px: arc-length spacing of the contour samples z, pixels: each sample is one
            measurement row. Smaller gives more rows and a slower update.
        roi_pad_px: pixels added on every side of a camera's region of interest (the projected model's
            box, see ``[appearance] roi_margin_px``) before its silhouette is extracted.
        clean: morphological clean-up and small-component removal of the silhouette.
        min_area_fraction: silhouette components smaller than this fraction of the largest are dropped.
        trim_half_contrast: make the silhouette the half-coverage region (boundary pixels whose
            difference is below half that of their foreground neighbours are dropped).
        canny_sigma_px: standard deviation of Canny's Gaussian blur, pixels.
        canny_tolerance_px: Canny edges farther than this from the outline are discarded, pixels.
        canny_mkldnn: let Canny's convolutions use oneDNN (slower on one core for ROI-sized inputs).
        canny_method: ``"band"`` (Canny evaluated on the outline's band only) or ``"kornia"`` (on the
            whole region).
        refine_step_px: sampling step of the sub-pixel search profile, pixels.
        min_contrast: least foreground/background contrast of a refined contour point, grey levels in
            [0, 1]; 0 takes the background model's threshold.
        normal_window: half-width, in contour points, of the polyline's tangent estimate.
        min_contour_points: contours of fewer boundary cracks are ignored.
        include_holes: also use the contours of holes in the silhouette (their outward normal points
            into the hole).
        workers: threads extracting the cameras' evidence in parallel (1: in the tracking thread).
            The results do not depend on it; match it to the free cores.
        lookahead_px: a frame's evidence is extracted in the last frame's regions of interest grown by
            this many pixels when they hold this frame's own, else in its own. The next frame's evidence
            can then be extracted while this frame is tracked (with ``workers`` above 1), off the
            tracking thread. 0 extracts every frame in its own regions.
        prefetch: where the next frame's evidence is extracted ahead: ``"process"``, a worker process
            that decodes it too (Linux, from a fork server; elsewhere as ``"thread"``; the frames before
            it has started are extracted in the tracking thread), ``"thread"``, the evidence threads,
            which contend with the tracking thread for Python's interpreter lock, or ``"off"``. The
            results do not depend on it.
        colour: subtract the background in colour where frames and plate have it (the largest
            difference over R, G and B), so that a subject differing from the background in hue but
            not in brightness is found; off, every image is taken as its luminance. Turn it on for
            filmed colour footage; it costs about three times the subtraction's memory traffic.
        shadow_suppression: with ``colour``, a pixel that is only darker (a shadow) or brighter (a
            highlight) than the background, with the background's own chromaticity, is background
            (Horprasert et al.'s brightness and chromaticity distortions,
            :mod:`torchtrack.evidence.silhouette`). Turn it off for a subject of the background's colour.
        shadow_min_brightness: the darkest shadow taken for background, as the fraction of the background's
            brightness (0.5: half as bright). Lower it for deep shadows; raise it when dark clothing over a
            light floor of the same hue is lost.
        highlight_max_brightness: the brightest highlight taken for background, as a multiple of the
            background's brightness.
    """

    k_sigma: float = field(default=4.0, metadata=_range(0.0, 100.0, lo_open=True))
    margin: float = field(default=0.02, metadata=_range(0.0, 1.0))
    min_area_px: int = field(default=20, metadata=_range(0, 10**7))
    use_canny: bool = True
    canny_low: float = field(default=0.1, metadata=_range(0.0, 100.0, lo_open=True))
    canny_high: float = field(default=0.2, metadata=_range(0.0, 100.0, lo_open=True))
    unsupported_weight: float = field(default=0.3, metadata=_range(0.0, 1.0))
    refine_radius_px: float = field(default=3.0, metadata=_range(0.0, 50.0, lo_open=True))
    smoothness_px: float = field(default=2.0, metadata=_range(0.0, 1000.0))
    ctrl_spacing_px: float = field(default=3.0, metadata=_range(0.25, 100.0))
    contour_spacing_px: float = field(default=3.0, metadata=_range(0.25, 50.0))
    roi_pad_px: int = field(default=12, metadata=_range(0, 10000))
    clean: bool = True
    min_area_fraction: float = field(default=0.02, metadata=_range(0.0, 1.0))
    trim_half_contrast: bool = True
    canny_sigma_px: float = field(default=1.0, metadata=_range(0.0, 100.0, lo_open=True))
    canny_tolerance_px: int = field(default=2, metadata=_range(0, 1000))
    canny_mkldnn: bool = False
    canny_method: str = field(default="band", metadata=_range(choices=("band", "kornia")))
    refine_step_px: float = field(default=0.25, metadata=_range(0.0, 50.0, lo_open=True))
    min_contrast: float = field(default=0.0, metadata=_range(0.0, 1.0))
    normal_window: int = field(default=3, metadata=_range(1, 1000))
    min_contour_points: int = field(default=16, metadata=_range(0, 10**7))
    include_holes: bool = True
    workers: int = field(default=2, metadata=_range(1, 64))
    lookahead_px: int = field(default=24, metadata=_range(0, 10000))
    prefetch: str = field(default="process", metadata=_range(choices=("process", "thread", "off")))
    colour: bool = False
    shadow_suppression: bool = True
    shadow_min_brightness: float = field(default=0.5, metadata=_range(0.0, 1.0, lo_open=True))
    highlight_max_brightness: float = field(default=1.2, metadata=_range(1.0, 10.0))

    @property
    def shadow(self) -> tuple[float, float] | None:
        """The brightness range of :class:`~torchtrack.evidence.BackgroundModel`'s shadow test, or None."""
        if not (self.colour and self.shadow_suppression):
            return None
        return (self.shadow_min_brightness, self.highlight_max_brightness)

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_value(f, getattr(self, f.name), f"[evidence] {f.name}", None)
        if self.canny_low > self.canny_high:
            raise ConfigError(
                None, f"[evidence] canny_low ({self.canny_low}) must not exceed canny_high ({self.canny_high})"
            )


@dataclass(frozen=True)
class MatchingSettings:
    """MatchAndMeasure: contour points to model nodes by the occluding-contour theorem.

    Attributes:
        eps_scale: multiplies each part's normal-variation epsilon_i in the test n . k_z >= epsilon_i
            that makes a node a candidate for a contour point (dimensionless). Lower it to admit
            more candidates, raise it to admit only nodes whose normal is closer to the contour's.
        max_distance_px: a contour point farther than this from every candidate node applies no
            force, pixels. Raise it when the prediction can be farther off (fast motion), lower it to
            ignore clutter near the subject.
        rim_correction: subtract the sagitta of a matched node's offset from the exact rim (from the
            local surface radius and n . k_z) from its residual. It removes a bias of the discrete
            surface; off only to compare.
        inner_contours: also measure internal occluding contours (a part's rim in front of another
            part, inside the silhouette): the strongest intensity step along each predicted rim
            node's image normal (greyscale frames only; sessions of precomputed masks have none).
            They observe a limb in front of the torso, which the outlines cannot.
        inner_search_px: how far along the normal an internal contour is searched, pixels.
        inner_min_step: weakest intensity step accepted as an internal contour, grey levels in
            [0, 1] per pixel. Raise it when clothing texture gives false steps; lower it when limb
            and torso differ little in brightness.
        inner_weight: weight of an internal-contour measurement relative to an outline one (its
            variance is meas_std_px^2 / inner_weight).
    """

    eps_scale: float = field(default=1.0, metadata=_range(0.0, 2.0))
    max_distance_px: float = field(default=20.0, metadata=_range(0.0, 1e4, lo_open=True))
    rim_correction: bool = True
    inner_contours: bool = True
    inner_search_px: float = field(default=3.0, metadata=_range(0.0, 50.0, lo_open=True))
    inner_min_step: float = field(default=0.03, metadata=_range(0.0, 1.0))
    inner_weight: float = field(default=0.5, metadata=_range(0.0, 1.0, lo_open=True))


@dataclass(frozen=True)
class SelectionSettings:
    """SelectCameras.

    Attributes:
        method: ``"active"`` (default) the paper's ordering: the cameras in which a part is visible
            (with hysteresis), ordered by the observability of its predicted motion; ``"visible"`` the
            cameras in which a part is visible, the most visible first (cheaper, but with no memory
            between frames: a part sliding behind another can lose a camera for a frame); ``"all"``
            every camera. Every method takes the visibility index from the part-box raster.
        min_visibility: a part is visible from a camera when its visibility index (its visible
            projected area over its projected area without occlusion, in [0, 1]) is at least this.
        max_cameras: at most this many cameras per part (m in the paper), the most observant first.
            Lower it to save time on a rig of many cameras.
        raster_grid: samples per side of each part's projected bounding box in the part-box raster of
            the visibility index. More is finer and slower.
        min_observability: ``"active"`` also drops a visible camera whose observability index is
            below this fraction of the part's best camera's (a degenerate view). 0 (off) keeps every
            visible camera: the filter weighs each view by what its Jacobian observes, so a view
            degenerate for the predicted motion adds no wrong information along it...
        keep_observant: ... but never one of this many most observant visible cameras.
        release_visibility: ``"active"``: a camera a part selected at the previous frame stays visible
            to it while its visibility index is at least this (at most ``min_visibility``): hysteresis,
            so that a part sliding behind another keeps a view that still constrains it.
    """

    method: str = field(default="active", metadata=_range(choices=("active", "visible", "all")))
    min_visibility: float = field(default=0.2, metadata=_range(0.0, 1.0))
    max_cameras: int = field(default=8, metadata=_range(1, 1000))
    raster_grid: int = field(default=32, metadata=_range(4, 1024))
    min_observability: float = field(default=0.0, metadata=_range(0.0, 1.0))
    keep_observant: int = field(default=3, metadata=_range(1, 1000))
    release_visibility: float = field(default=0.1, metadata=_range(0.0, 1.0))


@dataclass(frozen=True)
class ModelSettings:
    """The subject model.

    Attributes:
        node_budget: surface nodes kept per part (farthest-point subsampling). More nodes give finer
            occluding contours and matches at more cost per frame; fewer suit low resolutions.
        allow_outside_meshes: let mesh paths point outside the session folder (only for sessions
            you trust).
    """

    node_budget: int = field(default=1200, metadata=_range(8, 10**6))
    allow_outside_meshes: bool = False


@dataclass(frozen=True)
class OutputSettings:
    """What a run writes besides the results.

    Attributes:
        tensorboard: write TensorBoard event files under ``<out>/tb``.
        progress: show a progress bar.
    """

    tensorboard: bool = True
    progress: bool = True


@dataclass(frozen=True)
class SearchSettings:
    """The pose search from the images (:mod:`torchtrack.search`): the initial pose, and the
    re-acquisition of a lost part.

    Attributes:
        init: ``"auto"`` searches when ``[initial]`` is absent from the session, and otherwise
            starts from ``[initial]`` unless it does not fit the first frame; ``"search"`` always
            searches; ``"given"`` always starts from ``[initial]`` (absent joints at 0).
        population: candidate poses scored at once in one round of the search. More explores more
            widely, at more memory and time per round.
        rounds: resampling rounds per stage; each narrows the spread by ``decay``.
        elite: best candidates kept and resampled from at each round.
        decay: the spread's factor per round, in (0, 1]; closer to 1 narrows more slowly.
        passes: passes over the limbs: the first searches each limb on its own over the parts
            found so far, the later ones each limb again among all the others, in a narrower range.
        max_cells: the scoring grid's longer side, cells (the images are scored at this resolution),
            at least; ``cells_per_width`` may ask for more.
        cells_per_width: the grid is made fine enough (up to four times ``max_cells``) that the
            model's thinnest part (its mean width, a forearm's) spans this many cells where the
            cameras look (the point nearest their optical axes): a whole body seen from a few
            metres has forearms a few pixels wide, which a coarse grid cannot place. 0: off.
        fit_support: ``init = "auto"`` keeps ``[initial]`` when at least this fraction of every
            part's surface samples falls inside the first frame's silhouettes; the re-acquisition
            of a part is accepted at the same fraction.
        settle: extra iterated updates of the filter on the start frame after a search, each from
            the previous one's result.
        start_q_std: standard deviation of the start state after a search (or a re-acquisition)
            around the found pose, rad.
        ambiguity_ratio: another pose is reported as an alternative when its score is within this
            factor of the best's...
        ambiguity_rad: ... and its searched joints differ from the best's by more than this, rad.
        reacquire: search a part again from the images when it is lost, and resume tracking it.
        retry_frames: a re-acquisition search that failed is tried again this many frames later.
        unexplained: a tracked element whose model leaves more than this fraction of the observed
            silhouette uncovered, in at least two cameras (or the only one that sees it), has a limb
            in a wrong place that still lies inside the silhouettes (an arm hidden before the
            torso), which no part's support shows: every limb is searched again and the best fit
            kept. Raise it for silhouettes with holes or shadows; 1 turns the check off.
        min_views: the start frame is the first with an observed silhouette in at least this many
            cameras; the frames before it are predicted only.
        seed: seeds the search's random samples (a run is deterministic).
        refine_steps: gradient steps of the soft silhouette's disagreement with the observed one
            (:mod:`torchtrack.search.refine`) on the whole found pose, about 0.15 s each on one
            core; the pose of the lowest disagreement is kept. It refines below the search's cell
            grid, which the tracker's settle updates also do from the contours; 0 (the default) saves
            its time, 6-10 where the start must be close before the first update (a wide lens, a
            fast first movement).
    """

    init: str = field(default="auto", metadata=_range(choices=("auto", "search", "given")))
    population: int = field(default=96, metadata=_range(8, 100000))
    rounds: int = field(default=6, metadata=_range(1, 1000))
    elite: int = field(default=12, metadata=_range(1, 100000))
    decay: float = field(default=0.6, metadata=_range(0.0, 1.0, lo_open=True))
    passes: int = field(default=2, metadata=_range(1, 20))
    max_cells: int = field(default=112, metadata=_range(16, 4096))
    cells_per_width: float = field(default=2.0, metadata=_range(0.0, 100.0))
    fit_support: float = field(default=0.75, metadata=_range(0.0, 1.0))
    settle: int = field(default=2, metadata=_range(0, 100))
    start_q_std: float = field(default=0.05, metadata=_range(0.0, 10.0, lo_open=True))
    ambiguity_ratio: float = field(default=1.1, metadata=_range(1.0, 100.0))
    ambiguity_rad: float = field(default=0.35, metadata=_range(0.0, 10.0, lo_open=True))
    reacquire: bool = True
    retry_frames: int = field(default=1, metadata=_range(1, 10**6))
    unexplained: float = field(default=0.04, metadata=_range(0.0, 1.0, lo_open=True))
    min_views: int = field(default=2, metadata=_range(1, 1000))
    seed: int = field(default=0, metadata=_range(0, 2**31 - 1))
    refine_steps: int = field(default=0, metadata=_range(0, 1000))


@dataclass(frozen=True)
class HypothesesSettings:
    """Several hypotheses per session, tracked as rows of the filter's batch.

    Attributes:
        count: hypotheses per session (1: a single estimate, no weighting). Each distinct one costs
            about one more session's appearance, selection, matching and update per frame (the images
            and their evidence are shared); a row that copies another (a shadow of the best while no
            part is weakly observed) costs nothing.
        temperature: the silhouette score difference that divides a hypothesis' weight by e at
            each frame (weights follow exp(-score / temperature), the score of
            :class:`~torchtrack.search.SilhouetteScorer`). Lower it to follow the best fit faster.
        prune_weight: a hypothesis whose normalised weight falls below this is dropped and its row
            given to a new one.
        merge_rad: two hypotheses whose joints all differ by less than this merge (their weights add),
            rad.
        spawn_std: standard deviation, rad, of the new hypotheses drawn around the best one's
            joints of a weakly observed or lost part, where no search alternative is at hand.
    """

    count: int = field(default=1, metadata=_range(1, 4096))
    temperature: float = field(default=0.02, metadata=_range(0.0, 1e6, lo_open=True))
    prune_weight: float = field(default=0.02, metadata=_range(0.0, 1.0))
    merge_rad: float = field(default=0.03, metadata=_range(0.0, 10.0))
    spawn_std: float = field(default=0.15, metadata=_range(0.0, 10.0))


@dataclass(frozen=True)
class TrackerConfig:
    """All tracker settings."""

    filter: FilterSettings = field(default_factory=FilterSettings)
    appearance: AppearanceSettings = field(default_factory=AppearanceSettings)
    evidence: EvidenceSettings = field(default_factory=EvidenceSettings)
    matching: MatchingSettings = field(default_factory=MatchingSettings)
    selection: SelectionSettings = field(default_factory=SelectionSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    search: SearchSettings = field(default_factory=SearchSettings)
    hypotheses: HypothesesSettings = field(default_factory=HypothesesSettings)

    def replace(self, **groups: dict[str, Any]) -> TrackerConfig:
        """A copy with some keys changed: ``cfg.replace(filter={"iterations": 5})``."""
        return config_from_dict(_merge(config_to_dict(self), _move_keys(groups, None)), source=None)


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) for k, v in base.items()}
    for group, values in over.items():
        out.setdefault(group, {}).update(values)
    return out


def _check_value(f: dataclasses.Field, value: Any, where: str, source) -> Any:
    default = f.default
    meta = f.metadata
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(source, f"{where} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, f"{where} must be an integer, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(source, f"{where} must be finite, got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(source, f"{where} must be a string, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(source, f"{where} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(source, f"{where} = {value!r} is out of range: it must be {op} {lo}")
    if hi is not None and value > hi:
        raise ConfigError(source, f"{where} = {value!r} is out of range: it must be <= {hi}")
    return value


#: Keys of earlier versions, still accepted (and ignored) so that their configs and results load.
RETIRED_KEYS = {("selection", "raster_scale"): "replaced by raster_grid"}

#: Keys of earlier versions that live in another table now, ``(table, key) -> (table, key)``: they still
#: load from the old table, with a deprecation warning.
MOVED_KEYS = {
    ("evidence", "roi_margin_px"): ("appearance", "roi_margin_px"),
    ("matching", "occlusion_tol_m"): ("appearance", "occlusion_tol_m"),
    ("matching", "exact_self_occlusion"): ("appearance", "exact_self_occlusion"),
}


def _move_keys(data: dict[str, Any], source: str | Path | None, *, warn: bool = True) -> dict[str, Any]:
    """``data`` with the keys of :data:`MOVED_KEYS` moved to their new tables (a copy where any moved).

    Raises:
        ConfigError: a key is given in both its old and its new table, with different values.
    """
    out = data
    for (old_group, key), (new_group, new_key) in MOVED_KEYS.items():
        old_table = data.get(old_group)
        if not isinstance(old_table, dict) or key not in old_table:
            continue
        if out is data:
            out = {g: dict(t) if isinstance(t, dict) else t for g, t in data.items()}
        new_table = out.setdefault(new_group, {})
        if not isinstance(new_table, dict):
            raise ConfigError(source, f"[{new_group}] must be a table")
        value = out[old_group].pop(key)
        if new_key in new_table and new_table[new_key] != value:
            raise ConfigError(
                source, f"[{old_group}] {key} and [{new_group}] {new_key} differ: give only [{new_group}] {new_key}"
            )
        new_table[new_key] = value
        if warn:
            where = f"{source}: " if source is not None else ""
            warnings.warn(f"{where}[{old_group}] {key} is deprecated: write [{new_group}] {new_key}",
                          FutureWarning, stacklevel=3)
    return out


def config_from_dict(data: dict[str, Any], source: str | Path | None = None) -> TrackerConfig:
    """Build a validated :class:`TrackerConfig` from nested dicts (the TOML tables).

    The keys of :data:`RETIRED_KEYS` are accepted and ignored; those of :data:`MOVED_KEYS` are read
    from their old tables too, with a :class:`FutureWarning`.
    """
    data = _move_keys(data, source)
    groups = {f.name: f for f in fields(TrackerConfig)}
    kwargs = {}
    for group, values in data.items():
        if group not in groups:
            raise ConfigError(source, f"unknown table [{group}] (known: {', '.join(groups)})")
        if not isinstance(values, dict):
            raise ConfigError(source, f"[{group}] must be a table")
        cls = groups[group].default_factory
        known = {f.name: f for f in fields(cls)}
        checked = {}
        for key, value in values.items():
            if not isinstance(key, str):
                raise ConfigError(source, f"bad key {key!r} in [{group}]")
            if (group, key) in RETIRED_KEYS:
                continue
            if key not in known:
                raise ConfigError(source, f"unknown key '{key}' in [{group}] (known: {', '.join(known)})")
            checked[key] = _check_value(known[key], value, f"[{group}] {key}", source)
        try:
            kwargs[group] = cls(**checked)
        except ConfigError as exc:  # a check across keys, in the settings' own constructor
            raise ConfigError(source, exc.problem) from None
    return TrackerConfig(**kwargs)


def shipped_configs() -> dict[str, Path]:
    """The configs torchtrack ships with, by name: ``{"default": .../default.toml, "fast": ...}``.

    They are the repository's ``configs/*.toml`` (``torchtrack/_configs`` in an installed wheel); the
    example sweeps are in the ``sweeps/`` folder beside them. Empty when the package carries none.
    """
    folder = shipped_folder("configs")
    if folder is None:
        return {}
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def load_config(path: str | Path | None) -> TrackerConfig:
    """Load and validate a TOML config; ``None`` gives the defaults.

    Args:
        path: a TOML file, or the name of a shipped config (``"default"``, ``"fast"``: see
            :func:`shipped_configs`) when no file or folder of that name exists.

    Raises:
        ConfigError: the file is missing or unreadable, or a table, key or value is invalid.
    """
    if path is None:
        return TrackerConfig()
    path = Path(path)
    missing = "config file not found"
    if not path.exists() and path.suffix == "" and len(path.parts) == 1:
        shipped = shipped_configs()
        if path.name in shipped:
            path = shipped[path.name]
        else:
            missing += f", nor a shipped config ({', '.join(shipped) or 'none installed'})"
    data = read_toml(path, ConfigError, missing=missing)
    return config_from_dict(data, source=path)


def config_to_dict(cfg: TrackerConfig) -> dict[str, dict[str, Any]]:
    """Nested plain dicts, ready for ``tomli_w.dumps`` or JSON."""
    return {f.name: dataclasses.asdict(getattr(cfg, f.name)) for f in fields(cfg)}


def result_settings(config: dict[str, Any]) -> dict[str, Any]:
    """A config as nested dicts (:func:`config_to_dict`, or as ``run.json`` records it) without the
    settings that cannot change a run's results: the ``[output]`` table (progress bar, TensorBoard
    logs), ``[evidence] workers`` (threads) and ``[evidence] prefetch`` (where the look-ahead runs).
    Two runs with equal result settings are interchangeable, which is what resuming a batch or a
    sweep checks.

    A config recorded by an earlier version reads as it would load: its :data:`MOVED_KEYS` in their
    new tables, and a key it lacks (a setting added since, whose default is what ran before) at its
    default."""
    try:
        config = _move_keys(config, None, warn=False)
    except ConfigError:  # both places given and different: compare as recorded
        pass
    defaults = config_to_dict(TrackerConfig())
    out: dict[str, Any] = {}
    for group, table in config.items():
        if group == "output":
            continue
        if isinstance(table, dict):
            table = {**defaults.get(group, {}), **table}
        if group == "evidence" and isinstance(table, dict):
            table = {k: v for k, v in table.items() if k not in ("workers", "prefetch")}
        out[group] = table
    for group, table in defaults.items():
        if group not in out and group != "output":
            out[group] = table
    return out
