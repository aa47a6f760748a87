"""The paper's observability index: how much a predicted motion changes a part's occluding contour.

Section "Observability Criterion": for every node ``C_i`` of the model's current occluding contour
(an ordered polyline per part and camera) take the nearest point ``P_i`` on the *predicted*
occluding contour; the index is the sum over consecutive nodes of the areas of the quadrilaterals
``(C_i, C_{i+1}, P_{i+1}, P_i)``. A camera in which the predicted motion hardly moves the outline
(e.g. a rotation about the part's axis of symmetry seen along that axis) gets a small index.

Conventions:

* "nearest point on the predicted contour" is the nearest point on its *polyline* (segments
  between consecutive valid nodes, closed by default), not merely the nearest node;
* each quad's area is the absolute value of its shoelace area; for a self-intersecting (bow-tie)
  quad that is the difference of its two lobes, as the shoelace formula gives;
* contours are closed by default: the last valid node is followed by the first;
* invalid (masked) nodes are skipped: the valid nodes, in their given order, form the polyline;
  with ``gaps=True`` they break it instead (a hidden stretch of outline sweeps no area).

The synthesised occluding contour of a part is a *band* of nodes (those whose normal is nearly
orthogonal to the viewing ray), hundreds of them on a large part; :func:`outline_by_angle` thins
it to one node per angular sector about the centroid, the outermost (the outline of a
star-shaped projection), already in polyline order. That bounds the nearest-point search at
``bins^2`` pairs per part and camera and removes the zigzag of a band taken in angular order (on a
sphere moved along the optical axis the band gives 70-85 % of the analytic annulus, the outline
93-99 %). Kept in sector slots, the empty sectors of a partly hidden outline are gaps that no quad
bridges (runs of one or two, from sparse nodes, are bridged).
"""

from __future__ import annotations

import math

import torch

__all__ = ["quad_area", "nearest_on_polyline", "observability_index", "order_contour", "outline_by_angle"]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def quad_area(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Absolute shoelace area of quadrilaterals ``a b c d`` (in this vertex order).

    Args:
        a, b, c, d: (*, 2) vertices, broadcastable.

    Returns:
        area: (*,).

    Example:
        >>> o = torch.zeros(2)
        >>> float(quad_area(o, torch.tensor([1.0, 0.0]), torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0])))
        1.0
    """
    s = _cross(a, b) + _cross(b, c) + _cross(c, d) + _cross(d, a)
    return 0.5 * s.abs()


def _compact(points: torch.Tensor, mask: torch.Tensor):
    """Move the valid nodes to the front, keeping their order. points: (*, K, 2), mask: (*, K)."""
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)
    pts = torch.gather(points, -2, order[..., None].expand(*order.shape, 2))
    n = mask.sum(-1)
    valid = torch.arange(mask.shape[-1], device=mask.device) < n[..., None]
    return pts, valid, n


def _successor(n: torch.Tensor, K: int, closed: bool):
    """Index of the next node (mod the valid count when closed) and the validity of edge i -> i+1."""
    i = torch.arange(K, device=n.device).expand(*n.shape, K)
    nxt = torch.where(i + 1 < n[..., None], i + 1, torch.zeros_like(i))
    if closed:
        ok = (i < n[..., None]) & (n[..., None] >= 2)
    else:
        ok = i + 1 < n[..., None]
    return nxt, ok


def _gap_successor(mask: torch.Tensor, closed: bool):
    """With gaps: the next slot, and whether slot i and slot i + 1 are both valid (an edge)."""
    K = mask.shape[-1]
    i = torch.arange(K, device=mask.device)
    nxt = ((i + 1) % max(K, 1)).expand(*mask.shape[:-1], K)
    ok = mask & torch.gather(mask, -1, nxt)
    if not closed:
        ok = ok & (i + 1 < K)
    return nxt, ok


def nearest_on_polyline(
    points: torch.Tensor,
    polyline: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    closed: bool = True,
    gaps: bool = False,
) -> torch.Tensor:
    """Nearest point on a polyline to each query point.

    Args:
        points: (*, K, 2) queries.
        polyline: (*, K2, 2) ordered nodes.
        mask: (*, K2) valid nodes (default all).
        closed: the last valid node joins the first.
        gaps: invalid nodes break the polyline (segments join adjacent valid slots only; a valid node
            between two gaps is a point) instead of being skipped.

    Returns:
        nearest: (*, K, 2); for a polyline of a single valid node, that node; with none, the query itself.
    """
    if mask is None:
        mask = torch.ones(polyline.shape[:-1], dtype=torch.bool, device=polyline.device)
    mask = mask.bool()
    if gaps:
        a, n = polyline, mask.sum(-1)
        nxt, edge = _gap_successor(mask, closed)
        b = torch.where(edge[..., None], torch.gather(a, -2, nxt[..., None].expand(*nxt.shape, 2)), a)
        ok = mask  # every valid slot: its segment to the next one, or itself
    else:
        pts, valid, n = _compact(polyline, mask)
        K2 = pts.shape[-2]
        nxt, ok = _successor(n, K2, closed)
        a = pts
        b = torch.gather(pts, -2, nxt[..., None].expand(*nxt.shape, 2))
        single = (n == 1)[..., None] & valid  # a lone node is a degenerate segment
        ok = ok | single
    eps = float(torch.finfo(points.dtype).eps)
    ab = b - a  # (*, K2, 2)
    inv = 1.0 / (ab * ab).sum(-1).clamp_min(eps)
    ax, ay, abx, aby = a[..., None, :, 0], a[..., None, :, 1], ab[..., None, :, 0], ab[..., None, :, 1]
    apx = points[..., :, None, 0] - ax  # (*, K, K2), one coordinate at a time
    apy = points[..., :, None, 1] - ay
    t = ((apx * abx + apy * aby) * inv[..., None, :]).clamp(0.0, 1.0)
    dx = apx - t * abx
    dy = apy - t * aby
    d2 = dx * dx + dy * dy
    d2 = torch.where(ok[..., None, :], d2, torch.full_like(d2, float("inf")))
    j = d2.argmin(-1, keepdim=True)  # (*, K, 1)
    jj = j.expand(*j.shape[:-1], 2)  # (*, K, 2): the nearest segment of every query
    best = torch.gather(a, -2, jj) + torch.gather(t, -1, j) * torch.gather(ab, -2, jj)
    return torch.where((n > 0)[..., None, None], best, points)


def observability_index(
    current: torch.Tensor,
    predicted: torch.Tensor,
    current_mask: torch.Tensor | None = None,
    predicted_mask: torch.Tensor | None = None,
    *,
    closed: bool = True,
    gaps: bool = False,
) -> torch.Tensor:
    """The observability index of every part in every camera.

    Args:
        current: (B, C, P, K, 2) ordered nodes of the current occluding contour, pixels.
        predicted: (B, C, P, K2, 2) ordered nodes of the predicted occluding contour.
        current_mask: (B, C, P, K) valid current nodes (default all).
        predicted_mask: (B, C, P, K2) valid predicted nodes (default all).
        closed: both contours are closed curves.
        gaps: invalid nodes break both contours instead of being skipped: quads only join adjacent
            valid slots of the current contour, nearest points only lie on segments between adjacent
            valid slots of the predicted one (or on its isolated nodes). For outlines in angular
            sectors (:func:`outline_by_angle`), where an empty sector is a hidden stretch of outline.

    Returns:
        index: (B, C, P) sum of ``|area(C_i, C_{i+1}, P_{i+1}, P_i)|``, square pixels; 0 where a
        contour has fewer than two valid nodes (current) or none (predicted).

    Example:
        >>> sq = torch.tensor([[0.0, 0], [2, 0], [2, 2], [0, 2]]).view(1, 1, 1, 4, 2)
        >>> float(observability_index(sq, sq))
        0.0
    """
    if current.shape[-1] != 2 or predicted.shape[-1] != 2 or current.shape[:-2] != predicted.shape[:-2]:
        raise ValueError(
            f"current (*, K, 2) and predicted (*, K2, 2) must share leading dims, got "
            f"{tuple(current.shape)} and {tuple(predicted.shape)}"
        )
    if current_mask is None:
        current_mask = torch.ones(current.shape[:-1], dtype=torch.bool, device=current.device)
    if predicted_mask is None:
        predicted_mask = torch.ones(predicted.shape[:-1], dtype=torch.bool, device=predicted.device)
    if gaps:
        cur = current
        nxt, ok = _gap_successor(current_mask.bool(), closed)
    else:
        cur, _, n = _compact(current, current_mask.bool())
        nxt, ok = _successor(n, cur.shape[-2], closed)
    near = nearest_on_polyline(cur, predicted, predicted_mask.bool(), closed=closed, gaps=gaps)
    g = nxt[..., None].expand(*nxt.shape, 2)
    area = quad_area(cur, torch.gather(cur, -2, g), torch.gather(near, -2, g), near)
    has_pred = predicted_mask.bool().any(-1, keepdim=True)
    area = torch.where(ok & has_pred, area, torch.zeros_like(area))
    return area.sum(-1)


def order_contour(
    points: torch.Tensor, mask: torch.Tensor | None = None, *, method: str = "angle"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Order a part's contour nodes into a polyline.

    ``"angle"`` sorts the valid nodes by their angle about the valid nodes' centroid (exact for
    star-shaped outlines such as the projected limbs and the head); ``"chain"`` starts at the
    valid node of smallest ``x`` and repeatedly steps to the nearest unvisited valid node (follows
    non-star-shaped outlines when the nodes are dense). Invalid nodes go last in both.

    Args:
        points: (*, K, 2) unordered nodes.
        mask: (*, K) valid nodes (default all).
        method: ``"angle"`` or ``"chain"``.

    Returns:
        ordered: (*, K, 2) and its mask (*, K) (the valid nodes first).

    Example:
        >>> pts = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1]])
        >>> order_contour(pts)[0].tolist()
        [[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]
    """
    if mask is None:
        mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    mask = mask.bool()
    K = points.shape[-2]
    if method == "angle":
        w = mask[..., None].to(points.dtype)
        centroid = (points * w).sum(-2, keepdim=True) / w.sum(-2, keepdim=True).clamp_min(1.0)
        d = (points - centroid).detach()
        ang = torch.atan2(d[..., 1], d[..., 0])
        ang = torch.where(mask, ang, torch.full_like(ang, 10.0))
        order = torch.argsort(ang, dim=-1, stable=True)
    elif method == "chain":
        with torch.no_grad():
            D = torch.cdist(points.detach(), points.detach())
            inf = torch.full_like(D, float("inf"))
            D = torch.where(mask[..., None, :], D, inf)
            x = torch.where(mask, points[..., 0].detach(), torch.full_like(points[..., 0], float("inf")))
            cur = x.argmin(-1)
            visited = ~mask.clone()
            steps = [cur]
            for _ in range(K - 1):
                visited = visited.scatter(-1, cur[..., None], True)
                row = torch.gather(D, -2, cur[..., None, None].expand(*cur.shape, 1, K)).squeeze(-2)
                row = torch.where(visited, inf[..., 0, :], row)
                cur = row.argmin(-1)
                steps.append(cur)
            order = torch.stack(steps, -1)
            n = mask.sum(-1, keepdim=True)
            rest = torch.argsort(mask.to(torch.int8), dim=-1, stable=True)  # invalid first
            idx = torch.arange(K, device=points.device)
            # valid nodes in chain order, then the invalid ones
            tail = torch.gather(rest, -1, (idx - n).clamp(min=0))
            order = torch.where(idx < n, order, tail)
    else:
        raise ValueError(f"method must be 'angle' or 'chain', got {method!r}")
    ordered = torch.gather(points, -2, order[..., None].expand(*order.shape, 2))
    return ordered, torch.gather(mask, -1, order)


def _bridge(node: torch.Tensor, ok: torch.Tensor, bridge: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fill cyclic runs of at most ``bridge`` invalid slots between valid ones with the slot before them."""
    prev = torch.full_like(node, -1)  # the node of the nearest valid slot before, within ``bridge``
    gap_prev = torch.zeros_like(node)
    for s in range(bridge, 0, -1):  # nearest last, so it wins
        shifted_ok, shifted = ok.roll(s, -1), node.roll(s, -1)
        prev = torch.where(shifted_ok, shifted, prev)
        gap_prev = torch.where(shifted_ok, torch.full_like(gap_prev, s), gap_prev)
    gap_next = torch.zeros_like(node)
    for s in range(bridge, 0, -1):
        gap_next = torch.where(ok.roll(-s, -1), torch.full_like(gap_next, s), gap_next)
    fill = ~ok & (gap_prev > 0) & (gap_next > 0) & (gap_prev + gap_next - 1 <= bridge)
    return torch.where(fill, prev, node), ok | fill


def outline_by_angle(
    points: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    bins: int = 64,
    compact: bool = True,
    bridge: int = 2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Thin a band of contour nodes to its outline: the outermost node in each angular sector.

    The sectors are ``bins`` equal angles about the centroid of the valid nodes; the kept nodes come
    in increasing angle (polyline order for a star-shaped outline).

    Args:
        points: (*, K, 2) nodes.
        mask: (*, K) valid nodes (default all).
        bins: number of sectors; at most ``bins`` nodes are kept.
        compact: valid nodes first; otherwise slot ``s`` holds sector ``s`` (invalid when the sector is
            empty: a gap, for ``observability_index(..., gaps=True)``).
        bridge: without ``compact``, runs of at most this many empty sectors between two valid ones
            (sparse nodes rather than a hidden stretch of outline) are filled with the node before
            them, which joins the outline across them.

    Returns:
        outline: (*, bins, 2) and its mask (*, bins).

    Example:
        >>> pts = torch.tensor([[2.0, 1], [0.5, 0.25], [-1, 2], [-2, -1], [-0.5, -0.25], [1, -2]])
        >>> outline, ok = outline_by_angle(pts, bins=4)  # the two inner nodes go
        >>> outline.tolist(), ok.tolist()
        ([[-2.0, -1.0], [1.0, -2.0], [2.0, 1.0], [-1.0, 2.0]], [True, True, True, True])
    """
    if mask is None:
        mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    mask = mask.bool()
    lead, K = points.shape[:-2], points.shape[-2]
    if K == 0:  # no node at all
        return points.new_zeros(*lead, bins, 2), torch.zeros(*lead, bins, dtype=torch.bool, device=points.device)
    pts = points.reshape(-1, K, 2)
    m = mask.reshape(-1, K)
    n = pts.shape[0]
    with torch.no_grad():
        w = m[..., None].to(pts.dtype)
        centroid = (pts * w).sum(-2, keepdim=True) / w.sum(-2, keepdim=True).clamp_min(1.0)
        d = (pts - centroid).detach()
        ang = torch.atan2(d[..., 1], d[..., 0])
        sector = ((ang + math.pi) * (bins / (2 * math.pi))).floor().long().clamp(0, bins - 1)
        radius = torch.where(m, d.norm(dim=-1), torch.full_like(ang, -1.0))
        key = torch.arange(n, device=pts.device)[:, None] * bins + sector  # (n, K)
        best = radius.new_full((n * bins,), -1.0).scatter_reduce(0, key.reshape(-1), radius.reshape(-1), "amax")
        win = m & (radius == best[key])
        node = torch.full((n * bins,), -1, dtype=torch.long, device=pts.device)
        node = node.scatter_reduce(
            0, key[win], torch.arange(K, device=pts.device).expand(n, K)[win], "amax", include_self=True
        ).view(n, bins)
        ok = node >= 0
        if compact:
            first = torch.argsort((~ok).to(torch.int8), dim=-1, stable=True)  # valid sectors first, in order
            node, ok = torch.gather(node, -1, first), torch.gather(ok, -1, first)
        elif bridge > 0 and bins > bridge + 1:
            node, ok = _bridge(node, ok, bridge)
        node = node.clamp_min(0)
    out = torch.gather(pts, -2, node[..., None].expand(n, bins, 2))
    return out.view(*lead, bins, 2), ok.view(*lead, bins)
