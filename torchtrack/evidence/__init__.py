"""Per-camera image evidence: silhouette, occluding contour, its smooth model and the planes ``k_z``.

The steps follow the paper's MatchAndMeasure: background subtraction gives the silhouette,
its outline is traced into ordered closed contours, refined to sub-pixel accuracy along the
normals and weighted by Canny support, and Fit2DDeformableModel fits a smooth closed curve to
each contour, from which the contour points ``z``, their tangents ``t_z`` and the contour-plane
normals ``k_z`` are sampled.

Orientation: contours keep the foreground on their left as seen on screen (image x right,
y down), the outward normal of a tangent ``t`` is ``(-t_y, t_x)``, and ``k_z`` points out of
the silhouette, so that a body's outward surface normal ``n`` at its occluding contour has
``n · k_z = 1``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from torchtrack.config import EvidenceSettings
from torchtrack.errors import ConfigError
from torchtrack.evidence.contour import (
    canny_on_outline,
    outline,
    refine_subpixel,
    signed_area,
    trace_contours,
)
from torchtrack.evidence.curve import (
    ClosedCurve,
    chord_length_params,
    contour_normals_2d,
    contour_plane_normals,
    fit_closed_curve,
    outward_normals_2d,
)
from torchtrack.evidence.silhouette import (
    BackgroundModel,
    clip_roi,
    dilate_box,
    estimate_noise_sigma,
    pad_roi,
    roi_from_mask,
    subtract_background,
)

__all__ = [
    "EvidenceSettings",
    "CameraEvidence",
    "extract_evidence",
    "extract_evidence_multi",
    "BackgroundModel",
    "estimate_noise_sigma",
    "subtract_background",
    "pad_roi",
    "roi_from_mask",
    "outline",
    "canny_on_outline",
    "trace_contours",
    "refine_subpixel",
    "signed_area",
    "ClosedCurve",
    "fit_closed_curve",
    "contour_plane_normals",
    "contour_normals_2d",
    "outward_normals_2d",
]


@dataclass(frozen=True)
class CameraEvidence:
    """Image evidence of one camera at one frame.

    Attributes:
        silhouette: ``(H, W)`` boolean silhouette (``False`` outside ``roi``).
        diff: ``(H, W)`` soft background difference ``max_c |I - B|``.
        roi: ``(x0, y0, x1, y1)`` the region that was processed.
        z: ``(S, 2)`` contour points sampled on the fitted curves (image pixels).
        tangents: ``(S, 2)`` unit tangents ``t_z``.
        normals_2d: ``(S, 2)`` unit outward 2D normals.
        k_z: ``(S, 3)`` unit contour-plane normals in the camera frame, pointing outwards.
        weights: ``(S,)`` confidences in [0, 1].
        contour_id: ``(S,)`` index into ``curves`` of each point.
        curves: the fitted closed curves, one per contour.
        is_hole: ``(len(curves),)`` whether each curve bounds a hole.
    """

    silhouette: torch.Tensor
    diff: torch.Tensor
    roi: tuple[int, int, int, int]
    z: torch.Tensor
    tangents: torch.Tensor
    normals_2d: torch.Tensor
    k_z: torch.Tensor
    weights: torch.Tensor
    contour_id: torch.Tensor
    curves: tuple[ClosedCurve, ...] = field(default=())
    is_hole: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))

    @property
    def empty(self) -> bool:
        """No contour was found (e.g. the subject left the view)."""
        return self.z.shape[0] == 0

    @property
    def num_points(self) -> int:
        """Number of contour points S."""
        return int(self.z.shape[0])


def _periodic_interp(s_data: torch.Tensor, v: torch.Tensor, s_query: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of samples ``v`` at sorted periodic parameters ``s_data`` (period 1)."""
    s_ext = torch.cat((s_data[-1:] - 1.0, s_data, s_data[:1] + 1.0))
    v_ext = torch.cat((v[-1:], v, v[:1]))
    q = torch.remainder(s_query, 1.0)
    i = torch.searchsorted(s_ext, q, right=True).clamp(1, s_ext.numel() - 1)
    a, b = s_ext[i - 1], s_ext[i]
    f = ((q - a) / (b - a).clamp_min(1e-12)).clamp(0, 1)
    return v_ext[i - 1] + f * (v_ext[i] - v_ext[i - 1])


def extract_evidence(
    frame: torch.Tensor,
    background_model: BackgroundModel,
    K: torch.Tensor,
    roi: tuple[int, int, int, int] | None = None,
    config: EvidenceSettings | None = None,
    *,
    undistort: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> CameraEvidence:
    """Silhouette, occluding contour points, tangents and ``k_z`` of one camera.

    Args:
        frame: ``(H, W)`` or ``(C, H, W)`` image in [0, 1].
        background_model: the camera's background.
        K: ``(3, 3)`` intrinsics (of the undistorted image when ``undistort`` is given).
        roi: region around the predicted silhouette ``(x0, y0, x1, y1)``; padded by
            ``config.roi_pad_px``; ``None`` processes the full frame.
        config: the :class:`~torchtrack.config.EvidenceSettings` (defaults if ``None``).
        undistort: optional callable mapping ``(N, 2)`` image pixels to undistorted pixels of ``K``;
            ``z`` stays in image pixels, ``k_z`` uses the undistorted rays.

    Returns:
        the :class:`CameraEvidence`; with no silhouette its point tensors have ``S = 0``.
    """
    cfg = config or EvidenceSettings()
    x = frame.unsqueeze(0) if frame.dim() == 2 else frame
    h, w = x.shape[-2:]
    region = clip_roi(None, w, h) if roi is None else pad_roi(clip_roi(roi, w, h), cfg.roi_pad_px, w, h)
    diff, mask = subtract_background(
        x,
        background_model,
        region,
        clean=cfg.clean,
        min_area_fraction=cfg.min_area_fraction,
        min_area_px=cfg.min_area_px,
        trim_half_contrast=cfg.trim_half_contrast,
    )
    dtype, dev = diff.dtype, diff.device
    outer, holes = trace_contours(mask, region, min_points=cfg.min_contour_points, dtype=dtype)
    contours = [(c, False) for c in outer] + ([(c, True) for c in holes] if cfg.include_holes else [])

    def _empty() -> CameraEvidence:
        z2 = torch.zeros(0, 2, dtype=dtype, device=dev)
        return CameraEvidence(
            silhouette=mask,
            diff=diff,
            roi=region,
            z=z2,
            tangents=z2.clone(),
            normals_2d=z2.clone(),
            k_z=torch.zeros(0, 3, dtype=dtype, device=dev),
            weights=torch.zeros(0, dtype=dtype, device=dev),
            contour_id=torch.zeros(0, dtype=torch.long, device=dev),
        )

    if not contours:
        return _empty()
    x0, y0, x1, y1 = region
    bg = background_model.background
    if x.shape[0] == 3 and bg.shape[0] == 1:
        x = (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2]).unsqueeze(0)
    bg_crop = bg[:, y0:y1, x0:x1].to(x)
    signed = x[:, y0:y1, x0:x1] - bg_crop
    edges = None
    if cfg.use_canny:
        # in colour, the edges of the colour difference: a subject that differs from the background in hue
        # only has no luminance edge, and the background's own edges cancel
        edges = canny_on_outline(
            diff if x.shape[0] == 3 else x,
            mask,
            region,
            low_threshold=cfg.canny_low,
            high_threshold=cfg.canny_high,
            sigma=cfg.canny_sigma_px,
            tolerance_px=cfg.canny_tolerance_px,
            mkldnn=cfg.canny_mkldnn,
            method=cfg.canny_method,
        )[y0:y1, x0:x1]
    threshold = background_model.threshold if cfg.min_contrast == 0 else cfg.min_contrast
    K = K.to(dtype)
    # every point is refined on its own profile: all contours go through one call
    polys = torch.cat([poly for poly, _ in contours])
    normals = torch.cat([contour_normals_2d(poly, cfg.normal_window)[1] for poly, _ in contours])
    refined_all, wts_all = refine_subpixel(
        polys,
        normals,
        signed,
        threshold,
        background=bg_crop,
        radius=cfg.refine_radius_px,
        step=cfg.refine_step_px,
        edges=edges,
        support_px=cfg.canny_tolerance_px,
        unsupported_weight=cfg.unsupported_weight,
        offset=(float(x0), float(y0)),
    )
    # cracks on the region's border are where the ROI or the image cuts the silhouette, not
    # where the subject ends: no evidence there
    px, py = polys[:, 0], polys[:, 1]
    on_border = (px < x0 - 0.25) | (px > x1 - 0.75) | (py < y0 - 0.25) | (py > y1 - 0.75)
    wts_all = torch.where(on_border, torch.zeros_like(wts_all), wts_all)
    if background_model.known is not None:  # nor where the silhouette meets pixels of unknown background
        unknown = dilate_box(~background_model.known.to(dev), 2)
        iu = px.round().long().clamp(0, w - 1)
        iv = py.round().long().clamp(0, h - 1)
        wts_all = torch.where(unknown[iv, iu], torch.zeros_like(wts_all), wts_all)
    sizes = [poly.shape[0] for poly, _ in contours]
    out_z, out_t, out_w, out_id, curves, hole_flags = [], [], [], [], [], []
    for (_, hole), refined, wts in zip(contours, refined_all.split(sizes), wts_all.split(sizes)):
        if float(wts.sum()) <= 0:
            continue
        curve = fit_closed_curve(refined, wts, cfg.smoothness_px, ctrl_spacing_px=cfg.ctrl_spacing_px)
        s_q = curve.arc_length_params(cfg.contour_spacing_px)
        z, t, _ = curve.evaluate(s_q)
        s_data, _ = chord_length_params(refined)
        out_w.append(_periodic_interp(s_data, wts, s_q))
        out_z.append(z)
        out_t.append(t)
        out_id.append(torch.full((z.shape[0],), len(curves), dtype=torch.long, device=dev))
        curves.append(curve)
        hole_flags.append(hole)
    if not curves:
        return _empty()
    z = torch.cat(out_z)
    t = torch.cat(out_t)
    n2 = outward_normals_2d(t)
    k = contour_plane_normals(z, t, K, undistort=undistort)
    return CameraEvidence(
        silhouette=mask,
        diff=diff,
        roi=region,
        z=z,
        tangents=t,
        normals_2d=n2,
        k_z=k,
        weights=torch.cat(out_w),
        contour_id=torch.cat(out_id),
        curves=tuple(curves),
        is_hole=torch.tensor(hole_flags, dtype=torch.bool, device=dev),
    )


def extract_evidence_multi(
    frames: Sequence[torch.Tensor],
    background_models: Sequence[BackgroundModel],
    Ks: torch.Tensor | Sequence[torch.Tensor],
    rois: Sequence[tuple[int, int, int, int] | None] | None = None,
    config: EvidenceSettings | None = None,
    *,
    undistort: Sequence[Callable[[torch.Tensor], torch.Tensor] | None] | None = None,
) -> list[CameraEvidence]:
    """:func:`extract_evidence` for C cameras.

    Args:
        frames: C images ``(H_c, W_c)`` or ``(C_ch, H_c, W_c)`` (cameras may differ in size).
        background_models: C background models.
        Ks: ``(C, 3, 3)`` intrinsics or a sequence of ``(3, 3)``.
        rois: C regions (or ``None`` for full frames).
        config: shared settings.
        undistort: C optional undistortion callables.

    Returns:
        one :class:`CameraEvidence` per camera.
    """
    c = len(frames)
    if len(background_models) != c or len(Ks) != c:
        raise ConfigError(None, f"need one background model and one K per camera ({c} frames)")
    rois = [None] * c if rois is None else list(rois)
    und = [None] * c if undistort is None else list(undistort)
    if len(rois) != c or len(und) != c:
        raise ConfigError(None, f"need one roi and one undistort entry per camera ({c} frames)")
    return [
        extract_evidence(frames[i], background_models[i], Ks[i], rois[i], config, undistort=und[i]) for i in range(c)
    ]
