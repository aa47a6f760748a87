"""Observability index: quad areas, nearest points on polylines, the annulus of a pure depth change."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchtrack.observability import (
    nearest_on_polyline,
    observability_index,
    order_contour,
    outline_by_angle,
    quad_area,
)

F64 = torch.float64


def _shoelace(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _circle(r, n, phase=0.0, centre=(0.0, 0.0)):
    t = phase + 2 * math.pi * torch.arange(n, dtype=F64) / n
    return torch.stack([centre[0] + r * torch.cos(t), centre[1] + r * torch.sin(t)], -1)


def test_quad_area_known_polygons():
    t = lambda *p: torch.tensor(p, dtype=F64)  # noqa: E731
    assert float(quad_area(t(0, 0), t(1, 0), t(1, 1), t(0, 1))) == pytest.approx(1.0)
    assert float(quad_area(t(0, 1), t(1, 1), t(1, 0), t(0, 0))) == pytest.approx(1.0)  # clockwise
    # trapezoid with parallel sides 4 and 2, height 3
    assert float(quad_area(t(0, 0), t(4, 0), t(3, 3), t(1, 3))) == pytest.approx(9.0)


def test_quad_area_random_convex_vs_numpy():
    rng = np.random.default_rng(0)
    ang = np.sort(rng.uniform(0, 2 * np.pi, size=(50, 4)), axis=1)
    rad = rng.uniform(0.5, 3.0, size=(50, 1))
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1) + rng.normal(size=(50, 1, 2))
    got = quad_area(*torch.tensor(pts).unbind(1))
    want = np.array([_shoelace(p) for p in pts])
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_nearest_on_polyline_projects_onto_segments():
    square = torch.tensor([[0.0, 0], [2, 0], [2, 2], [0, 2]], dtype=F64)
    q = torch.tensor([[1.0, -3.0], [3.0, 1.0], [-1.0, -1.0], [1.0, 1.5]], dtype=F64)
    want = torch.tensor([[1.0, 0.0], [2.0, 1.0], [0.0, 0.0], [1.0, 2.0]], dtype=F64)
    torch.testing.assert_close(nearest_on_polyline(q, square), want)
    # open polyline: the closing edge (0, 2) -> (0, 0) is absent
    got = nearest_on_polyline(torch.tensor([[-1.0, 1.0]], dtype=F64), square, closed=False)
    assert float(got[0, 1]) in (0.0, 2.0)


@pytest.mark.parametrize("n", [16, 400])
def test_depth_translation_gives_the_annulus(n):
    # a circle of radius r at depth z seen after moving dz away: radius r z / (z + dz)
    r, z, dz = 40.0, 3.0, 0.5
    rp = r * z / (z + dz)
    cur = _circle(r, n, centre=(100.0, 80.0))
    pred = _circle(rp, n, centre=(100.0, 80.0))
    idx = observability_index(cur.view(1, 1, 1, n, 2), pred.view(1, 1, 1, n, 2))
    exact = 0.5 * n * math.sin(2 * math.pi / n) * (r * r - rp * rp)  # the quads tile the polygon ring
    assert float(idx) == pytest.approx(exact, rel=1e-9)
    if n >= 400:
        assert float(idx) == pytest.approx(math.pi * (r * r - rp * rp), rel=1e-3)
    # the predicted contour sampled elsewhere along the circle: nearest points still lie on it
    pred2 = _circle(rp, 4 * n, phase=0.3)
    idx2 = observability_index(cur.view(1, 1, 1, n, 2) - torch.tensor([100.0, 80.0], dtype=F64),
                               pred2.view(1, 1, 1, 4 * n, 2))  # fmt: skip
    assert float(idx2) == pytest.approx(math.pi * (r * r - rp * rp), rel=0.05)


def test_no_motion_and_pure_sliding_give_zero():
    cur = _circle(10.0, 64)
    assert float(observability_index(cur.view(1, 1, 1, 64, 2), cur.view(1, 1, 1, 64, 2))) == pytest.approx(0.0)
    # rotation of a circle about its centre (motion along its symmetry): the contour does not change
    rot = _circle(10.0, 64, phase=2 * math.pi / 64)
    same = observability_index(cur.view(1, 1, 1, 64, 2), rot.view(1, 1, 1, 64, 2))
    assert float(same) == pytest.approx(0.0, abs=1e-9)
    # off the nodes, only the chords' sagitta remains: << the annulus of a 1 % change of scale
    half = _circle(10.0, 64, phase=math.pi / 64)
    small = float(observability_index(cur.view(1, 1, 1, 64, 2), half.view(1, 1, 1, 64, 2)))
    assert small < 2 * math.pi * 10.0 * 10.0 * (1 - math.cos(math.pi / 64)) < math.pi * (100 - 99**2 / 100)


def test_batch_and_masks():
    g = torch.Generator().manual_seed(0)
    B, C, P, K = 2, 3, 4, 20
    cur = torch.randn(B, C, P, K, 2, generator=g, dtype=F64) * 5
    pred = cur + torch.randn(B, C, P, K, 2, generator=g, dtype=F64)
    cm = torch.rand(B, C, P, K, generator=g) > 0.3
    pm = torch.rand(B, C, P, K, generator=g) > 0.3
    cm[0, 0, 0] = False  # empty current contour
    pm[1, 2, 3] = False  # empty predicted contour
    out = observability_index(cur, pred, cm, pm)
    assert out.shape == (B, C, P)
    assert out[0, 0, 0] == 0 and out[1, 2, 3] == 0
    for b, c, p in [(0, 1, 2), (1, 0, 0), (1, 2, 1)]:
        one = observability_index(cur[b, c, p][cm[b, c, p]].view(1, 1, 1, -1, 2),
                                  pred[b, c, p][pm[b, c, p]].view(1, 1, 1, -1, 2))  # fmt: skip
        torch.testing.assert_close(out[b, c, p], one[0, 0, 0])
        # reference loop
        cc, pp = cur[b, c, p][cm[b, c, p]].numpy(), pred[b, c, p][pm[b, c, p]].numpy()
        near = nearest_on_polyline(torch.tensor(cc), torch.tensor(pp)).numpy()
        ref = sum(_shoelace(np.stack([cc[i], cc[(i + 1) % len(cc)], near[(i + 1) % len(cc)], near[i]]))
                  for i in range(len(cc)))  # fmt: skip
        assert float(out[b, c, p]) == pytest.approx(ref, rel=1e-10)


def test_gradients_are_finite():
    cur = _circle(10.0, 32).view(1, 1, 1, 32, 2).requires_grad_(True)
    pred = (_circle(8.0, 32) + 0.3).view(1, 1, 1, 32, 2).requires_grad_(True)
    observability_index(cur, pred).sum().backward()
    assert torch.isfinite(cur.grad).all() and torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("method", ["angle", "chain"])
def test_order_contour_recovers_a_shuffled_circle(method):
    n = 48
    circle = _circle(10.0, n, centre=(3.0, -2.0))
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(1))
    junk = torch.full((5, 2), 1e3, dtype=F64)
    pts = torch.cat([circle[perm], junk])
    mask = torch.cat([torch.ones(n, dtype=torch.bool), torch.zeros(5, dtype=torch.bool)])
    ordered, m = order_contour(pts[None], mask[None], method=method)
    assert m[0, :n].all() and not m[0, n:].any()
    steps = (ordered[0, :n] - ordered[0, :n].roll(-1, 0)).norm(dim=-1)
    side = 2 * 10.0 * math.sin(math.pi / n)
    torch.testing.assert_close(steps, torch.full_like(steps, side))  # consecutive neighbours
    idx = observability_index(ordered.view(1, 1, 1, -1, 2), circle.view(1, 1, 1, n, 2), m.view(1, 1, 1, -1))
    assert float(idx) == pytest.approx(0.0, abs=1e-9)


def test_shape_errors():
    with pytest.raises(ValueError):
        observability_index(torch.zeros(1, 1, 1, 4, 2), torch.zeros(1, 1, 2, 4, 2))
    with pytest.raises(ValueError):
        order_contour(torch.zeros(4, 2), method="spiral")


def test_outline_by_angle_thins_a_band_to_its_rim():
    """A band of nodes between radii 8 and 10 (as the synthesised contour band is): the outline keeps
    one node per sector, the outermost, in angular order; the observability of a change of scale is
    then the annulus between the two rims."""
    g = torch.Generator().manual_seed(0)
    n = 2000
    t = 2 * math.pi * torch.rand(n, generator=g, dtype=F64)
    r = 8.0 + 2.0 * torch.rand(n, generator=g, dtype=F64)
    r[:64] = 10.0  # the rim itself, in every sector
    t[:64] = 2 * math.pi * (torch.arange(64, dtype=F64) + 0.5) / 64
    band = torch.stack([r * torch.cos(t), r * torch.sin(t)], -1) + torch.tensor([50.0, 40.0], dtype=F64)
    mask = torch.rand(n, generator=g) > 0.1
    mask[:64] = True
    out, ok = outline_by_angle(band[None], mask[None], bins=64)
    assert out.shape == (1, 64, 2) and bool(ok.all())
    d = out[0] - torch.tensor([50.0, 40.0], dtype=F64)
    torch.testing.assert_close(d.norm(dim=-1), torch.full((64,), 10.0, dtype=F64), atol=0.05, rtol=0)
    ang = torch.atan2(d[:, 1], d[:, 0])
    assert bool((ang[1:] > ang[:-1]).all())  # increasing angle: a polyline
    # a 10 % smaller copy: the outlines sweep (close to) the annulus between the rims
    small = (band - torch.tensor([50.0, 40.0], dtype=F64)) * 0.9 + torch.tensor([50.0, 40.0], dtype=F64)
    out2, ok2 = outline_by_angle(small[None], mask[None], bins=64)
    oi = float(observability_index(out.view(1, 1, 1, 64, 2), out2.view(1, 1, 1, 64, 2), ok.view(1, 1, 1, 64),
                                   ok2.view(1, 1, 1, 64)))  # fmt: skip
    assert oi == pytest.approx(math.pi * (100 - 81), rel=0.01)
    # invalid nodes never come back; an empty input gives an empty outline
    none, ok0 = outline_by_angle(band[None], torch.zeros(1, n, dtype=torch.bool), bins=16)
    assert not bool(ok0.any()) and none.shape == (1, 16, 2)
    none, ok0 = outline_by_angle(torch.zeros(2, 3, 0, 2, dtype=F64), bins=16)
    assert not bool(ok0.any()) and none.shape == (2, 3, 16, 2)
    e, ek = none[:, :, None], ok0[:, :, None]
    assert float(observability_index(e, e, ek, ek).abs().sum()) == 0


def test_gaps_are_not_bridged_but_sparse_sectors_are():
    """An outline hidden over two opposite eighths of a turn: with gaps, the index is the annulus
    over the visible arcs; skipping the hidden nodes instead adds the bands between the chords across
    the gaps. A sector left empty by sparse nodes is bridged."""
    n = 64
    t = 2 * math.pi * (torch.arange(n, dtype=F64) + 0.5) / n
    ring = torch.stack([torch.cos(t), torch.sin(t)], -1)
    shown = torch.ones(n, dtype=torch.bool)
    shown[0:8] = shown[32:40] = False  # hidden stretches (symmetric: the centroid stays put)
    shown[20] = shown[52] = False  # sectors without a node
    cur, ok_c = outline_by_angle(10.0 * ring, shown, bins=n, compact=False)
    pred, ok_p = outline_by_angle(9.0 * ring, shown, bins=n, compact=False)
    assert int(ok_c.sum()) == n - 16 and bool(ok_c[20]) and bool(ok_c[52]) and not bool(ok_c[:8].any())
    v = lambda x: x.view(1, 1, 1, n, -1).squeeze(-1)  # noqa: E731
    a = lambda k: 0.5 * math.sin(2 * math.pi * k / n) * (100 - 81)  # noqa: E731  a ring quad over k sectors
    gap = float(observability_index(v(cur), v(pred), v(ok_c), v(ok_p), gaps=True))
    assert gap == pytest.approx(42 * a(1) + 2 * a(2), rel=1e-9)
    skipped = float(observability_index(v(cur), v(pred), v(ok_c), v(ok_p)))
    assert skipped == pytest.approx(42 * a(1) + 2 * a(2) + 2 * a(9), rel=1e-9)
