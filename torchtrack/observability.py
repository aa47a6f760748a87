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
* invalid (masked) nodes are skipped: the valid nodes, in their given order, form the polyline.
"""

from __future__ import annotations

import torch

__all__ = ["quad_area", "nearest_on_polyline", "observability_index", "order_contour"]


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


def nearest_on_polyline(
    points: torch.Tensor, polyline: torch.Tensor, mask: torch.Tensor | None = None, *, closed: bool = True
) -> torch.Tensor:
    """Nearest point on a polyline to each query point.

    Args:
        points: (*, K, 2) queries.
        polyline: (*, K2, 2) ordered nodes.
        mask: (*, K2) valid nodes (default all).
        closed: the last valid node joins the first.

    Returns:
        nearest: (*, K, 2); for a polyline of a single valid node, that node; with none, the query itself.
    """
    if mask is None:
        mask = torch.ones(polyline.shape[:-1], dtype=torch.bool, device=polyline.device)
    pts, valid, n = _compact(polyline, mask)
    K2 = pts.shape[-2]
    nxt, ok = _successor(n, K2, closed)
    a = pts
    b = torch.gather(pts, -2, nxt[..., None].expand(*nxt.shape, 2))
    single = (n == 1)[..., None] & valid  # a lone node is a degenerate segment
    ok = ok | single
    eps = float(torch.finfo(points.dtype).eps)
    ab = (b - a)[..., None, :, :]  # (*, 1, K2, 2)
    ap = points[..., :, None, :] - a[..., None, :, :]  # (*, K, K2, 2)
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(eps)).clamp(0.0, 1.0)
    foot = a[..., None, :, :] + t[..., None] * ab
    d2 = ((points[..., :, None, :] - foot) ** 2).sum(-1)
    d2 = torch.where(ok[..., None, :], d2, torch.full_like(d2, float("inf")))
    j = d2.argmin(-1)  # (*, K)
    best = torch.gather(foot, -2, j[..., None, None].expand(*j.shape, 1, 2)).squeeze(-2)
    return torch.where((n > 0)[..., None, None], best, points)


def observability_index(
    current: torch.Tensor,
    predicted: torch.Tensor,
    current_mask: torch.Tensor | None = None,
    predicted_mask: torch.Tensor | None = None,
    *,
    closed: bool = True,
) -> torch.Tensor:
    """The observability index of every part in every camera.

    Args:
        current: (B, C, P, K, 2) ordered nodes of the current occluding contour, pixels.
        predicted: (B, C, P, K2, 2) ordered nodes of the predicted occluding contour.
        current_mask: (B, C, P, K) valid current nodes (default all).
        predicted_mask: (B, C, P, K2) valid predicted nodes (default all).
        closed: both contours are closed curves.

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
    cur, _, n = _compact(current, current_mask.bool())
    near = nearest_on_polyline(cur, predicted, predicted_mask.bool(), closed=closed)
    K = cur.shape[-2]
    nxt, ok = _successor(n, K, closed)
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
