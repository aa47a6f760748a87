"""Tests of torchtrack.evidence on analytically rendered, exactly anti-aliased images."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchtrack.errors import ConfigError
from torchtrack.evidence import (
    BackgroundModel,
    EvidenceSettings,
    canny_on_outline,
    contour_normals_2d,
    contour_plane_normals,
    estimate_noise_sigma,
    extract_evidence,
    extract_evidence_multi,
    fit_closed_curve,
    outline,
    refine_subpixel,
    signed_area,
    subtract_background,
    trace_contours,
)
from torchtrack.evidence.curve import bspline_basis, chord_length_params
from torchtrack.evidence.silhouette import dilate3, dilate_box, erode3
from torchtrack.testing import gradcheck64

SIGMA = 2.0 / 255.0
FG = 0.8


# ----------------------------------------------------------------------------- rendering helpers
def disc(cx, cy, r):
    return lambda x, y: (x - cx) ** 2 + (y - cy) ** 2 < r * r


def ellipse(cx, cy, a, b, theta):
    c, s = math.cos(theta), math.sin(theta)

    def f(x, y):
        u, v = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
        return (u / a) ** 2 + (v / b) ** 2 < 1

    return f


def rounded_rect(cx, cy, hw, hh, rad, theta):
    c, s = math.cos(theta), math.sin(theta)

    def f(x, y):
        u, v = (c * (x - cx) + s * (y - cy)).abs(), (-s * (x - cx) + c * (y - cy)).abs()
        qx, qy = u - (hw - rad), v - (hh - rad)
        outside = torch.sqrt(qx.clamp_min(0) ** 2 + qy.clamp_min(0) ** 2)
        return outside + torch.maximum(qx, qy).clamp_max(0) - rad < 0

    return f


def coverage(inside, h, w, ss=16):
    """Exact-to-1/ss^2 area coverage: 16 x 16 supersampling on the pixels near the boundary."""
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    centre = inside(xx, yy)
    cov = centre.double()
    near = dilate3(dilate3(centre)) & ~erode3(erode3(centre))
    near[0, :] = near[-1, :] = near[:, 0] = near[:, -1] = True
    r, c = near.nonzero(as_tuple=True)
    o = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss - 0.5
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    sx = c.double()[:, None] + ox.reshape(1, -1)
    sy = r.double()[:, None] + oy.reshape(1, -1)
    cov[r, c] = inside(sx, sy).double().mean(-1)
    return cov


def texture(h, w, sharp=False):
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    t = 0.32 + 0.07 * torch.sin(xx / 6.0 + 0.3) * torch.cos(yy / 8.0) + 0.03 * torch.sin((xx + yy) / 11.0)
    if sharp:  # strong vertical stripes near the left border, far from the subject
        t = t + 0.25 * ((xx < 22) & ((xx // 4) % 2 == 0)).double()
    return t


def scene(inside, h, w, seed=0, sharp=False, fg=FG):
    """(frame, background, coverage): frame = a F + (1 - a) B + noise; background = B + other noise."""
    g = torch.Generator().manual_seed(seed)
    b = texture(h, w, sharp)
    a = coverage(inside, h, w)
    frame = a * fg + (1 - a) * b + SIGMA * torch.randn(h, w, generator=g, dtype=torch.float64)
    bg = b + SIGMA * torch.randn(h, w, generator=g, dtype=torch.float64)
    return frame.float().clamp(0, 1), bg.float().clamp(0, 1), a


def camera_K(f=500.0, cx=79.5, cy=63.5, dtype=torch.float64):
    return torch.tensor([[f, 0, cx], [0, f * 1.02, cy], [0, 0, 1]], dtype=dtype)


# ----------------------------------------------------------------------------- silhouette
def test_noise_sigma_textured_background():
    _, bg, _ = scene(disc(0, 0, 0), 240, 320)
    est = float(estimate_noise_sigma(bg))
    assert abs(est - SIGMA) / SIGMA < 0.15
    flat = 0.5 + SIGMA * torch.randn(200, 200, generator=torch.Generator().manual_seed(3))
    assert abs(float(estimate_noise_sigma(flat, "immerkaer")) - SIGMA) / SIGMA < 0.15
    # several background images: temporal estimate
    g = torch.Generator().manual_seed(4)
    stack = texture(60, 80).float() + SIGMA * torch.randn(5, 1, 60, 80, generator=g)
    model = BackgroundModel.from_images(stack)
    assert abs(float(model.sigma) - SIGMA) / SIGMA < 0.15
    assert model.threshold == pytest.approx(4 * math.sqrt(2) * float(model.sigma) + 0.02)
    with pytest.raises(ConfigError):
        estimate_noise_sigma(torch.zeros(2, 2))
    with pytest.raises(ConfigError):
        estimate_noise_sigma(torch.zeros(8, 8), method="nope")


@pytest.mark.parametrize(
    "shape",
    [
        disc(80.3, 62.7, 40.0),
        ellipse(81.2, 60.4, 55.0, 30.0, 0.4),
        rounded_rect(78.6, 64.1, 45.0, 28.0, 8.0, 0.5),
    ],
    ids=["disc", "ellipse", "rounded_rect"],
)
def test_silhouette_iou(shape):
    frame, bg, a = scene(shape, 128, 160)
    model = BackgroundModel.from_images(bg)
    diff, mask = subtract_background(frame, model)
    truth = a > 0.5
    iou = (mask & truth).sum().item() / (mask | truth).sum().item()
    assert iou > 0.98
    assert diff.shape == mask.shape == (128, 160)
    # one component only, no holes
    assert ndimage.label(mask.numpy())[1] == 1


def test_small_components_and_morphology():
    m = torch.zeros(40, 40, dtype=torch.bool)
    m[5:25, 5:25] = True
    m[30, 30] = True  # isolated pixel: removed by the opening
    m[33:36, 33:36] = True  # 9 px blob: below min_area_px
    m[12, 12] = False  # pinhole: filled by the closing
    bg = torch.zeros(1, 40, 40)
    model = BackgroundModel(background=bg, sigma=torch.tensor(0.0))
    _, mask = subtract_background(m.float(), model)
    expect = torch.zeros_like(m)
    expect[5:25, 5:25] = True
    assert torch.equal(mask, expect)


def test_components_and_hysteresis_match_pixel_labelling():
    """The run-based component removal and the sparse Canny hysteresis agree with ndimage.label."""
    from torchtrack.evidence.contour import _hysteresis
    from torchtrack.evidence.silhouette import remove_small_components

    g = torch.Generator().manual_seed(4)
    eight = np.ones((3, 3), dtype=bool)
    for t in range(40):
        h, w = 5 + t % 17, 3 + (7 * t) % 23
        m = torch.rand(h, w, generator=g) < (0.2, 0.5, 0.7, 0.9)[t % 4]
        lab, n = ndimage.label(m.numpy(), structure=eight)
        areas = np.bincount(lab.ravel(), minlength=n + 1)
        areas[0] = 0
        keep = areas >= max(3.0, 0.3 * areas.max())
        keep[0] = False
        assert torch.equal(remove_small_components(m, 0.3, 3), torch.from_numpy(keep[lab]))
        # hysteresis on a band of random pixels: weak components that contain a strong pixel
        band = np.flatnonzero(torch.rand(h * w, generator=g).numpy() < 0.8)
        weak = torch.rand(band.size, generator=g).numpy() < 0.6
        strong = weak & (torch.rand(band.size, generator=g).numpy() < 0.2)
        wmap = np.zeros(h * w, dtype=bool)
        wmap[band[weak]] = True
        lab, n = ndimage.label(wmap.reshape(h, w), structure=eight)
        good = np.zeros(n + 1, dtype=bool)
        good[lab.ravel()[band[strong]]] = True
        good[0] = False
        assert np.array_equal(_hysteresis(band, weak, strong, w), np.flatnonzero(good[lab.ravel()]))


def test_roi_equals_full_frame():
    frame, bg, _ = scene(ellipse(81.2, 60.4, 40.0, 25.0, 0.4), 128, 160, seed=5)
    model = BackgroundModel.from_images(bg)
    roi = (30, 20, 135, 105)
    d_full, m_full = subtract_background(frame, model)
    d_roi, m_roi = subtract_background(frame, model, roi)
    x0, y0, x1, y1 = roi
    assert torch.equal(m_roi[y0:y1, x0:x1], m_full[y0:y1, x0:x1])
    assert torch.equal(d_roi[y0:y1, x0:x1], d_full[y0:y1, x0:x1])
    assert not m_roi[:y0].any() and not m_roi[y1:].any() and float(d_roi[:, :x0].abs().sum()) == 0
    K = camera_K(dtype=torch.float32)
    cfg = EvidenceSettings(roi_pad_px=0)
    ev_full = extract_evidence(frame, model, K, None, cfg)
    ev_roi = extract_evidence(frame, model, K, roi, cfg)
    assert ev_roi.roi == roi and ev_full.num_points == ev_roi.num_points > 0
    torch.testing.assert_close(ev_roi.z, ev_full.z, rtol=0, atol=1e-4)
    torch.testing.assert_close(ev_roi.k_z, ev_full.k_z, rtol=0, atol=1e-5)
    torch.testing.assert_close(ev_roi.weights, ev_full.weights)


def test_empty_silhouette():
    frame, bg, _ = scene(disc(0, 0, 0), 64, 80, seed=2)
    model = BackgroundModel.from_images(bg)
    _, mask = subtract_background(frame, model)
    assert not mask.any()
    ev = extract_evidence(frame, model, camera_K(), None)
    assert ev.empty and ev.z.shape == (0, 2) and ev.k_z.shape == (0, 3) and ev.weights.shape == (0,)
    # an ROI entirely outside the image is empty too
    ev = extract_evidence(frame, model, camera_K(), (200, 200, 300, 300), EvidenceSettings(roi_pad_px=0))
    assert ev.empty
    assert trace_contours(mask) == ([], [])
    with pytest.raises(ConfigError):
        subtract_background(frame[:10], model)


# ----------------------------------------------------------------------------- contours
def _crack_midpoints_reference(m: np.ndarray) -> set:
    out = set()
    h, w = m.shape
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                rr, cc = r + dr, c + dc
                if not (0 <= rr < h and 0 <= cc < w and m[rr, cc]):
                    out.add((c + dc / 2, r + dr / 2))
    return out


def test_outline_against_reference():
    g = torch.Generator().manual_seed(1)
    m = torch.rand(3, 30, 40, generator=g) > 0.4
    ref = torch.zeros_like(m)
    pad = torch.nn.functional.pad(m, (1, 1, 1, 1))
    for b in range(3):
        for r in range(30):
            for c in range(40):
                nb = [pad[b, r, c + 1], pad[b, r + 2, c + 1], pad[b, r + 1, c], pad[b, r + 1, c + 2]]
                ref[b, r, c] = bool(m[b, r, c]) and not all(bool(v) for v in nb)
    assert torch.equal(outline(m), ref)


def test_trace_contours_random_masks():
    g = torch.Generator().manual_seed(7)
    for trial in range(4):
        raw = torch.rand(40, 50, generator=g) > 0.45
        m = torch.from_numpy(ndimage.binary_opening(raw.numpy(), iterations=1) if trial % 2 else raw.numpy())
        outer, holes = trace_contours(m, min_points=1, dtype=torch.float64)
        mn = m.numpy()
        # counts: 8-connected foreground components and 4-connected background holes
        n_fg = ndimage.label(mn, structure=np.ones((3, 3)))[1]
        n_bg = ndimage.label(np.pad(~mn, 1, constant_values=True))[1]
        assert len(outer) == n_fg
        assert len(holes) == n_bg - 1
        # every crack exactly once
        pts = torch.cat(outer + holes)
        got = {(float(x), float(y)) for x, y in pts.tolist()}
        assert got == _crack_midpoints_reference(mn) and len(got) == pts.shape[0]
        for c in outer + holes:
            step = (torch.roll(c, -1, 0) - c).norm(dim=-1)  # ordered and closed
            ok = ((step - 1).abs() < 1e-9) | ((step - math.sqrt(0.5)).abs() < 1e-9)  # straight or corner
            assert bool(ok.all())
        # orientation: outer negative area (counter-clockwise on screen), holes positive
        area = sum(float(signed_area(c)) for c in outer) - sum(float(signed_area(c)) for c in holes)
        assert all(float(signed_area(c)) < 0 for c in outer) and all(float(signed_area(c)) > 0 for c in holes)
        # crack-midpoint polygons cut a quarter pixel at each corner: area within the pixel count
        assert area < mn.sum() + 1e-9


def test_trace_contour_orientation_and_saddle():
    frame, bg, a = scene(disc(80.3, 62.7, 30.0), 128, 160)
    _, mask = subtract_background(frame, BackgroundModel.from_images(bg))
    outer, holes = trace_contours(mask)
    assert len(outer) == 1 and not holes
    c = outer[0]
    _, n = contour_normals_2d(c, window=1)
    # outward normals point away from the centre; the foreground is on the left (screen)
    radial = c - torch.tensor([80.3, 62.7])
    assert bool(((n * radial).sum(-1) > 0).all())
    # ring: outer + hole, the hole's outward normal points into the hole
    ring = disc(80, 64, 40)
    inner = disc(80.4, 63.6, 15)
    m = torch.from_numpy(((coverage(ring, 128, 160) > 0.5) & ~(coverage(inner, 128, 160) > 0.5)).numpy())
    outer, holes = trace_contours(m)
    assert len(outer) == 1 and len(holes) == 1
    _, nh = contour_normals_2d(holes[0])
    assert bool(((nh * (holes[0] - torch.tensor([80.4, 63.6]))).sum(-1) < 0).all())
    # saddle: diagonal pixels are one 8-connected contour
    s = torch.zeros(5, 5, dtype=torch.bool)
    s[1, 1] = s[2, 2] = True
    outer, holes = trace_contours(s, min_points=1)
    assert len(outer) == 1 and outer[0].shape[0] == 8 and not holes


def test_canny_on_outline_rejects_background_edges():
    frame, bg, a = scene(disc(95.3, 62.7, 30.0), 128, 160, sharp=True)
    _, mask = subtract_background(frame, BackgroundModel.from_images(bg))
    import kornia

    _, all_edges = kornia.filters.canny(frame[None, None], 0.1, 0.2)
    all_edges = all_edges[0, 0] > 0.5
    assert all_edges[:, :22].sum() > 100  # the stripes give many edges
    kept = canny_on_outline(frame, mask, None)
    # the band implementation agrees with kornia's canny restricted to the band
    ref = canny_on_outline(frame, mask, None, method="kornia")
    assert (kept & ref).sum() >= 0.98 * (kept | ref).sum() and kept.sum() > 50
    with pytest.raises(ConfigError):
        canny_on_outline(frame, mask, None, method="sobel")
    assert not kept[:, :40].any()  # all stripe edges are rejected
    near = outline(mask)
    for _ in range(2):
        near = dilate3(near)
    assert not (kept & ~near).any()
    # the outline is well supported
    edge_near = kept.clone()
    for _ in range(2):
        edge_near = dilate3(edge_near)
    assert (outline(mask) & edge_near).sum() > 0.9 * outline(mask).sum()
    # ROI result equals full-frame result inside the ROI; mkldnn on/off agree
    roi = (50, 20, 145, 110)
    kr = canny_on_outline(frame, mask, roi)
    assert torch.equal(kr[20:110, 50:145], canny_on_outline(frame, mask, roi, mkldnn=True)[20:110, 50:145])
    assert (kr[20:110, 50:145] == kept[20:110, 50:145]).float().mean() > 0.99


def _refined_disc(cx=63.37, cy=61.81, r=40.0, seed=0):
    frame, bg, _ = scene(disc(cx, cy, r), 128, 128, seed=seed)
    model = BackgroundModel.from_images(bg)
    _, mask = subtract_background(frame, model)
    outer, _ = trace_contours(mask)
    poly = outer[0]
    _, n = contour_normals_2d(poly, window=3)
    signed = (frame - bg)
    edges = canny_on_outline(frame, mask)
    refined, w = refine_subpixel(poly, n, signed, model.threshold, background=bg, edges=edges)
    return poly, refined, w


def test_subpixel_refinement_disc():
    cx, cy, r = 63.37, 61.81, 40.0
    poly, refined, w = _refined_disc(cx, cy, r)
    err0 = ((poly - torch.tensor([cx, cy])).norm(dim=-1) - r).abs()
    err = ((refined - torch.tensor([cx, cy])).norm(dim=-1) - r).abs()
    assert float(err.mean()) < 0.1 and float(err.max()) < 0.3
    assert float(err.mean()) < 0.5 * float(err0.mean())
    assert float(w.min()) >= 0.3 and float((w == 1).float().mean()) > 0.9


def test_subpixel_refinement_without_background_and_weights():
    cx, cy, r = 63.37, 61.81, 40.0
    frame, bg, _ = scene(disc(cx, cy, r), 128, 128)
    model = BackgroundModel.from_images(bg)
    _, mask = subtract_background(frame, model)
    poly = trace_contours(mask)[0][0]
    _, n = contour_normals_2d(poly, window=3)
    refined, w = refine_subpixel(poly, n, frame - bg, model.threshold)
    err = ((refined - torch.tensor([cx, cy])).norm(dim=-1) - r).abs()
    assert float(err.mean()) < 0.1 and bool((w == 1).all())
    # no edges at all: every point unsupported; too high a contrast threshold: weight 0, unmoved
    _, w2 = refine_subpixel(poly, n, frame - bg, model.threshold, edges=torch.zeros_like(mask))
    assert torch.allclose(w2, torch.full_like(w2, 0.3))
    r3, w3 = refine_subpixel(poly, n, frame - bg, 5.0)
    assert bool((w3 == 0).all()) and torch.equal(r3, poly)
    # the crop offset is honoured
    r4, _ = refine_subpixel(poly, n, (frame - bg)[10:, 5:], model.threshold, offset=(5.0, 10.0))
    torch.testing.assert_close(r4, refined, rtol=0, atol=1e-4)


# ----------------------------------------------------------------------------- curve
def _dense_fit_reference(points, weights, smoothness, n):
    s, total = chord_length_params(points)
    idx, b = bspline_basis(s, n)
    B = torch.zeros(points.shape[0], n, dtype=torch.float64)
    B.scatter_add_(1, idx, b)
    W = torch.diag(weights.double().clamp_min(1e-3) * total / points.shape[0])
    D = torch.zeros(n, n, dtype=torch.float64)
    i = torch.arange(n)
    D[i, (i - 1) % n] += 1
    D[i, i] += -2
    D[i, (i + 1) % n] += 1
    mu = smoothness**4 / (total / n) ** 3
    A = B.T @ W @ B + mu * D.T @ D
    return torch.linalg.solve(A, B.T @ W @ points.double())


def test_curve_banded_solve_matches_dense():
    g = torch.Generator().manual_seed(0)
    s = torch.arange(60, dtype=torch.float64) / 60 * 2 * math.pi
    noise = 0.2 * torch.randn(60, 2, generator=g, dtype=torch.float64)
    pts = torch.stack((30 + 12 * torch.cos(s), 20 - 9 * torch.sin(s)), -1) + noise
    w = torch.rand(60, generator=g, dtype=torch.float64)
    for n in (8, 9, 17):
        curve = fit_closed_curve(pts, w, 1.5, n_ctrl=n)
        torch.testing.assert_close(curve.ctrl, _dense_fit_reference(pts, w, 1.5, n), rtol=1e-9, atol=1e-9)


def test_curve_fit_tangent_and_curvature():
    cx, cy, r = 63.37, 61.81, 40.0
    _, refined, w = _refined_disc(cx, cy, r)
    curve = fit_closed_curve(refined.double(), w.double())
    z, t = curve.sample(1.0)
    assert abs(z.shape[0] - 2 * math.pi * r) < 3
    radial = z - torch.tensor([cx, cy], dtype=torch.float64)
    # counter-clockwise on screen
    true_t = torch.stack((radial[:, 1], -radial[:, 0]), -1) / radial.norm(dim=-1, keepdim=True)
    ang = torch.rad2deg(torch.acos((t * true_t).sum(-1).clamp(-1, 1)))
    assert float(ang.max()) < 1.0
    assert float((radial.norm(dim=-1) - r).abs().mean()) < 0.1
    _, _, k = curve.evaluate(curve.arc_length_params(2.0))
    assert abs(float(k.mean()) * r - 1) < 0.02 and float((k * r - 1).abs().max()) < 0.4
    # exact circle: curvature 1/r to the smoothing bias lambda / r^3
    s = torch.arange(400, dtype=torch.float64) / 400 * 2 * math.pi
    exact = torch.stack((cx + r * torch.cos(s), cy - r * torch.sin(s)), -1)
    c2 = fit_closed_curve(exact)
    _, t2, k2 = c2.evaluate(torch.rand(50, dtype=torch.float64))
    assert float((k2 * r - 1).abs().max()) < 2e-3
    # arc-length sampling is uniform
    z3, _ = c2.sample(2.0)
    step = (torch.roll(z3, -1, 0) - z3).norm(dim=-1)
    assert float(step.max() - step.min()) < 0.01


def test_curve_gradients():
    s = torch.arange(40, dtype=torch.float64) / 40 * 2 * math.pi
    pts = torch.stack((30 + 12 * torch.cos(s), 20 - 9 * torch.sin(s)), -1)
    params, length = chord_length_params(pts)
    K = camera_K()
    q = torch.tensor([0.05, 0.31, 0.77], dtype=torch.float64)

    def from_points(p):
        z, t, _ = fit_closed_curve(p, smoothness=1.0, n_ctrl=10, params=params, length_px=length).evaluate(q)
        return contour_plane_normals(z, t, K)

    assert gradcheck64(from_points, (pts,))
    ctrl = fit_closed_curve(pts, n_ctrl=10).ctrl.detach()

    def from_ctrl(c):
        from torchtrack.evidence import ClosedCurve

        z, t, k = ClosedCurve(c).evaluate(q)
        return torch.cat((contour_plane_normals(z, t, K), k[:, None]), -1)

    assert gradcheck64(from_ctrl, (ctrl,))
    z = torch.tensor([[10.0, 40.0], [100.0, 7.0]], dtype=torch.float64)
    t = torch.tensor([[0.3, -1.0], [-0.8, 0.1]], dtype=torch.float64)
    assert gradcheck64(lambda a, b, kk: contour_plane_normals(a, b, kk), (z, t, K))
    # no NaN gradient for a zero tangent
    t0 = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    contour_plane_normals(z[:1], t0, K).sum().backward()
    assert torch.isfinite(t0.grad).all()


# ----------------------------------------------------------------------------- k_z
def _orient(z, t, inner):
    """Flip tangents so that (-t_y, t_x) points away from an interior image point."""
    n = torch.stack((-t[:, 1], t[:, 0]), -1)
    sgn = torch.sign(((z - inner) * n).sum(-1, keepdim=True))
    return t * sgn


def _project(K, X):
    x = X @ K.T
    return x[:, :2] / x[:, 2:3]


def test_k_z_sphere_analytic():
    K = camera_K(f=600.0, cx=320.0, cy=240.0)
    C = torch.tensor([0.3, -0.2, 3.0], dtype=torch.float64)
    R = 0.4
    # rim: points on the sphere whose normal is perpendicular to the viewing ray
    d = C / C.norm()
    u = torch.linalg.cross(d, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    u = u / u.norm()
    v = torch.linalg.cross(d, u)
    cos_a = R / C.norm()  # n = -cos_a d + sin_a (cos p u + sin p v)
    sin_a = math.sqrt(1 - cos_a**2)
    p = torch.linspace(0, 2 * math.pi, 73, dtype=torch.float64)[:-1]
    n = -cos_a * d + sin_a * (torch.cos(p)[:, None] * u + torch.sin(p)[:, None] * v)
    X = C + R * n
    dX = R * sin_a * (-torch.sin(p)[:, None] * u + torch.cos(p)[:, None] * v)
    assert float((n * X).sum(-1).abs().max()) < 1e-12
    z = _project(K, X)
    t = _project(K, X + 1e-6 * dX) - _project(K, X - 1e-6 * dX)
    t = _orient(z, t, _project(K, C[None]))
    k = contour_plane_normals(z, t, K)
    dots = (k * n).sum(-1)
    assert float(dots.min()) > 0.999999
    # explicit outward normals give the same result; reversed tangents with outward kept too
    n2 = torch.stack((-t[:, 1], t[:, 0]), -1)
    torch.testing.assert_close(contour_plane_normals(z, -t, K, outward=n2), k)


def test_k_z_cylinder_analytic():
    K = camera_K(f=550.0, cx=330.0, cy=230.0)
    c = torch.tensor([0.1, 0.05, 2.5], dtype=torch.float64)
    a = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    a = a / a.norm()
    rho = 0.12
    u = torch.linalg.cross(a, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    u = u / u.norm()
    v = torch.linalg.cross(a, u)
    # generators: n = cos p u + sin p v with n . c = -rho (viewing ray tangent to the surface)
    A, B = float(u @ c), float(v @ c)
    base = math.atan2(B, A)
    delta = math.acos(-rho / math.hypot(A, B))
    s = torch.linspace(-0.3, 0.3, 25, dtype=torch.float64)[:, None]
    for phi in (base + delta, base - delta):
        n = math.cos(phi) * u + math.sin(phi) * v
        X = c + s * a + rho * n
        assert float((X @ n).abs().max()) < 1e-12  # occluding contour
        z = _project(K, X)
        t = _project(K, X + 1e-6 * a) - _project(K, X - 1e-6 * a)
        t = _orient(z, t, _project(K, c + s * a))
        k = contour_plane_normals(z, t, K)
        dots = k @ n
        assert float(dots.min()) > 0.999999  # n . k_z = 1, and the sign is right
        # the other generator's normal is on the wrong side
        assert float((k @ (math.cos(2 * base - phi) * u + math.sin(2 * base - phi) * v)).max()) < 0.999


def test_k_z_undistort_hook():
    K = camera_K()
    z = torch.tensor([[40.0, 30.0], [100.0, 90.0]], dtype=torch.float64)
    t = torch.tensor([[1.0, 0.2], [0.1, 1.0]], dtype=torch.float64)
    shift = torch.tensor([3.0, -2.0], dtype=torch.float64)
    k = contour_plane_normals(z, t, K, undistort=lambda p: p + shift)
    torch.testing.assert_close(k, contour_plane_normals(z + shift, t, K))


def _render_sphere(K, C, R, h, w, seed=0):
    """Anti-aliased sphere silhouette by supersampled ray tests."""
    Kinv = torch.linalg.inv(K)

    def inside(x, y):
        ray = torch.stack((x, y, torch.ones_like(x)), -1) @ Kinv.T
        ray = ray / ray.norm(dim=-1, keepdim=True)
        return ((C - (ray @ C)[..., None] * ray) ** 2).sum(-1) < R * R

    return scene(inside, h, w, seed=seed)


def test_pipeline_sphere_k_z():
    K = camera_K(f=300.0, cx=79.5, cy=63.5)
    C = torch.tensor([0.05, -0.03, 2.0], dtype=torch.float64)
    R = 0.3
    frame, bg, _ = _render_sphere(K, C, R, 128, 160)
    model = BackgroundModel.from_images(bg)
    ev = extract_evidence(frame, model, K.float(), (40, 20, 135, 110))
    assert not ev.empty and ev.is_hole.tolist() == [False] and ev.contour_id.max() == 0
    # plane tangent to the sphere with the centre on its inner side: k . C = -R (the ratio is |C| / R
    # times more sensitive than the angle of k)
    ratio = -(ev.k_z.double() @ C) / R
    assert float((ratio - 1).abs().max()) < 0.01
    # outward 2D normals point away from the projected centre
    c2 = _project(K, C[None]).float()
    assert bool(((ev.normals_2d * (ev.z - c2)).sum(-1) > 0).all())
    assert float(ev.weights.min()) >= 0.0 and float(ev.weights.mean()) > 0.9
    # cosine between k_z and the true rim normal in the azimuth of each ray
    zh = torch.cat((ev.z.double(), torch.ones(ev.num_points, 1, dtype=torch.float64)), -1)
    r = zh @ torch.linalg.inv(K).T
    d = C / C.norm()
    e = r - (r @ d)[:, None] * d
    e = e / e.norm(dim=-1, keepdim=True)
    q = R / float(C.norm())  # the rim normal: n = -q d + sqrt(1 - q^2) e
    n_true = -q * d + math.sqrt(1 - q**2) * e
    assert float((ev.k_z.double() * n_true).sum(-1).min()) > 0.999
    # a silhouette cut by the ROI gets no weight along the cut
    ev_cut = extract_evidence(frame, model, K.float(), (40, 20, 110, 110), EvidenceSettings(roi_pad_px=0))
    cut = ev_cut.z[:, 0] > 108.5
    assert bool(cut.any()) and float(ev_cut.weights[cut].mean()) < 0.05
    evs = extract_evidence_multi([frame, frame], [model, model], torch.stack((K, K)).float())
    assert len(evs) == 2 and evs[0].num_points == evs[1].num_points


def test_config_errors():
    from torchtrack.config import config_from_dict

    with pytest.raises(ConfigError, match="unknown key 'nope' in \\[evidence\\]"):
        config_from_dict({"evidence": {"nope": 1}})
    with pytest.raises(ConfigError, match="refine_step_px"):
        EvidenceSettings(refine_step_px=0)
    with pytest.raises(ConfigError, match="canny_method"):
        EvidenceSettings(canny_method="sobel")
    with pytest.raises(ConfigError, match="canny_low"):
        EvidenceSettings(canny_low=0.5, canny_high=0.2)
    assert config_from_dict({"evidence": {"roi_pad_px": 4}}).evidence.roi_pad_px == 4
    with pytest.raises(ConfigError):
        fit_closed_curve(torch.zeros(3, 2))
    with pytest.raises(ConfigError):
        contour_plane_normals(torch.zeros(2, 2), torch.zeros(3, 2), torch.eye(3))


def test_dilate_box_is_repeated_3x3_dilation():
    g = torch.Generator().manual_seed(5)
    m = torch.rand(2, 23, 31, generator=g) > 0.93
    ref = m
    for r in range(4):
        assert torch.equal(dilate_box(m, r), ref), r
        ref = dilate3(ref)
