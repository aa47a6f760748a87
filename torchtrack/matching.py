"""Matching for MatchAndMeasure (:mod:`torchtrack.measure`): occluding-contour points to model nodes,
and the forces they apply.

For every contour point z of a camera, with its contour-plane normal k_z, the candidate
nodes S_i of part i are the visible occluding-contour nodes whose normal satisfies
``n . k_z >= epsilon_i`` (the occluding-contour theorem: at the contour n is parallel to
k_z). The nearest candidate in the image receives the point's force, which has the
paper's two parts, ``f_im = z - x_proj`` and ``f_3D = n - k_z``.

The measurement handed to the filter is the component of f_im along the image contour's
normal (a point-to-curve distance): the component along the contour only says where on
the discretised surface the nearest node happens to lie, and would bias the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["ContourObservations", "Matches", "match_points", "contour_measurements"]


@dataclass(frozen=True)
class ContourObservations:
    """Occluding-contour samples of every camera, padded to S points per camera.

    Attributes:
        z: (B, C, S, 2) contour points in image pixels (as measured, distortion included, like the
            projected nodes).
        normal: (B, C, S, 2) outward unit normals of the image contour.
        k: (B, C, S, 3) contour-plane unit normals k_z in the camera frame, pointing outwards.
        weight: (B, C, S) confidence in (0, 1].
        mask: (B, C, S) valid samples.
    """

    z: torch.Tensor
    normal: torch.Tensor
    k: torch.Tensor
    weight: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def empty(cls, B: int, C: int, *, dtype=torch.float32, device="cpu") -> ContourObservations:
        z = torch.zeros(B, C, 0, 2, dtype=dtype, device=device)
        return cls(z, z.clone(), torch.zeros(B, C, 0, 3, dtype=dtype, device=device),
                   torch.zeros(B, C, 0, dtype=dtype, device=device),
                   torch.zeros(B, C, 0, dtype=torch.bool, device=device))

    @classmethod
    def stack(cls, per_camera: list[list[dict | None]], *, dtype=torch.float32, device="cpu"):
        """Pad nested ``[b][c]`` dicts with keys z, normal, k, weight (or ``None``) into one batch."""
        B, C = len(per_camera), len(per_camera[0])
        S = max([0] + [len(e["z"]) for row in per_camera for e in row if e is not None])
        out = {
            "z": torch.zeros(B, C, S, 2, dtype=dtype, device=device),
            "normal": torch.zeros(B, C, S, 2, dtype=dtype, device=device),
            "k": torch.zeros(B, C, S, 3, dtype=dtype, device=device),
            "weight": torch.zeros(B, C, S, dtype=dtype, device=device),
        }
        mask = torch.zeros(B, C, S, dtype=torch.bool, device=device)
        for b, row in enumerate(per_camera):
            for c, e in enumerate(row):
                if e is None or len(e["z"]) == 0:
                    continue
                s = len(e["z"])
                for key in out:
                    out[key][b, c, :s] = torch.as_tensor(e[key], dtype=dtype, device=device)
                mask[b, c, :s] = True
        return cls(mask=mask, **out)


@dataclass(frozen=True)
class Matches:
    """Contour-point-to-node assignments.

    Attributes:
        node: (B, C, S) index of the node that receives each point's force (0 where invalid).
        valid: (B, C, S) the point applies a force.
        f_im: (B, C, S, 2) image force z - x_proj, pixels.
        f_3d: (B, C, S, 3) normal force n - k_z (camera frame).
        distance: (B, C, S) |f_im|, pixels.
    """

    node: torch.Tensor
    valid: torch.Tensor
    f_im: torch.Tensor
    f_3d: torch.Tensor
    distance: torch.Tensor

    @classmethod
    def fixed(cls, obs: ContourObservations, node: torch.Tensor, appearance) -> Matches:
        """The matches of observations whose nodes are already known (points found from their nodes,
        such as internal occluding contours): node (B, C, S), valid where ``obs.mask``."""
        B, C, S = node.shape
        valid = obs.mask
        uv_m = torch.gather(appearance.uv, 2, node.unsqueeze(-1).expand(B, C, S, 2))
        n_m = torch.gather(appearance.n_cam, 2, node.unsqueeze(-1).expand(B, C, S, 3))
        f_im = torch.where(valid.unsqueeze(-1), obs.z - uv_m, torch.zeros_like(uv_m))
        f_3d = torch.where(valid.unsqueeze(-1), n_m - obs.k, torch.zeros_like(n_m))
        distance = torch.where(valid, f_im.square().sum(-1).sqrt(), torch.zeros_like(valid, dtype=uv_m.dtype))
        return cls(node, valid, f_im, f_3d, distance)


def match_points(
    obs: ContourObservations,
    appearance,
    node_part: torch.Tensor,
    part_epsilon: torch.Tensor,
    *,
    camera_mask: torch.Tensor | None = None,
    eps_scale: float | torch.Tensor = 1.0,
    max_distance_px: float | torch.Tensor = 20.0,
    chunk: int = 8,
    method: str = "auto",
) -> Matches:
    """MatchPoints and MeasureDifference for every camera at once.

    Args:
        obs: the contour observations.
        appearance: the :class:`~torchtrack.appearance.Appearance` at the state being matched.
        node_part: (N,) part of every node.
        part_epsilon: (P,) normal-variation measure epsilon_i of every part.
        camera_mask: (B, C, P) the cameras each part selected (all when omitted): contour points of a
            camera apply forces only to the parts that selected it.
        eps_scale: multiplies epsilon_i: a float, or (B,) one value per batch element.
        max_distance_px: points farther than this from every candidate apply no force: a float, or (B,).
        chunk: batch elements processed at once (bounds the (S, N) distance matrices).
        method: ``"dense"`` scores every contour point against every candidate (one matrix per camera,
            fast on a GPU); ``"kdtree"`` asks a k-d tree (scipy) for each point's nearest candidates within
            ``max_distance_px`` and scores only those, falling back to all of them for a point whose
            :data:`KDTREE_NEIGHBOURS` nearest all fail the theorem's test: the same matches, several times
            faster on a CPU. ``"auto"``: k-d trees on the CPU, dense elsewhere.

    Returns:
        The :class:`Matches`.
    """
    B, C, S = obs.mask.shape
    scale = torch.as_tensor(eps_scale, dtype=part_epsilon.dtype, device=part_epsilon.device).reshape(-1, 1)
    eps = (part_epsilon.unsqueeze(0) * scale.expand(B, 1)).to(obs.z)[:, node_part]  # (B, N)
    cand = appearance.contour  # (B, C, N)
    if camera_mask is not None:
        cand = cand & camera_mask[:, :, node_part]
    node = torch.zeros(B, C, S, dtype=torch.long, device=obs.z.device)
    distance = torch.full((B, C, S), float("inf"), dtype=obs.z.dtype, device=obs.z.device)
    max_distance = torch.as_tensor(max_distance_px, dtype=distance.dtype, device=distance.device)
    if method == "auto":
        method = "kdtree" if obs.z.device.type == "cpu" else "dense"
    if method == "kdtree":
        _nearest_by_kdtree(obs, appearance, cand, eps, max_distance.reshape(-1).expand(B), node, distance)
    elif method == "dense":
        _nearest_dense(obs, appearance, cand, eps, chunk, node, distance)
    else:
        raise ValueError(f"method must be 'auto', 'kdtree' or 'dense', got {method!r}")
    valid = obs.mask & (distance <= max_distance.reshape(-1, 1, 1).expand(B, 1, 1))
    node = torch.where(valid, node, torch.zeros_like(node))
    uv_m = torch.gather(appearance.uv, 2, node.unsqueeze(-1).expand(B, C, S, 2))
    n_m = torch.gather(appearance.n_cam, 2, node.unsqueeze(-1).expand(B, C, S, 3))
    zero2 = torch.zeros_like(uv_m)
    f_im = torch.where(valid.unsqueeze(-1), obs.z - uv_m, zero2)
    f_3d = torch.where(valid.unsqueeze(-1), n_m - obs.k, torch.zeros_like(n_m))
    distance = torch.where(valid, distance, torch.zeros_like(distance))
    return Matches(node, valid, f_im, f_3d, distance)


#: the nearest candidates a k-d tree hands each contour point (:func:`match_points`)
KDTREE_NEIGHBOURS = 8


def _nearest_by_kdtree(obs, appearance, cand, eps, max_distance, node, distance) -> None:
    """Writes into ``node`` and ``distance`` (B, C, S) each point's nearest candidate that passes
    n . k_z >= epsilon_i, among those within ``max_distance`` (B,) (farther: distance inf).

    In numpy, whose calls on these few hundred points cost a fraction of torch's: a k-d tree per
    camera gives every point its :data:`KDTREE_NEIGHBOURS` nearest candidates, sorted by distance;
    the first that passes is the match. A point whose neighbours all lie within the bound and all
    fail asks for eight times as many, then for every candidate."""
    import numpy as np
    from scipy.spatial import cKDTree

    B, C, S = obs.mask.shape
    if S == 0:
        return
    uv = appearance.uv.detach().cpu().numpy()
    n_cam = appearance.n_cam.detach().cpu().numpy()
    z_all, k_all = obs.z.detach().cpu().numpy(), obs.k.detach().cpu().numpy()
    eps_all, cand_all = eps.detach().cpu().numpy(), cand.detach().cpu().numpy()
    mask_all = obs.mask.detach().cpu().numpy()
    node_out = np.zeros((B, C, S), dtype=np.int64)
    dist_out = np.full((B, C, S), np.inf, dtype=z_all.dtype)
    for b in range(B):
        bound = float(max_distance[b]) * (1 + 1e-9) + 1e-9
        for c in range(C):
            idx = np.flatnonzero(cand_all[b, c])
            Nc = len(idx)
            if Nc == 0:
                continue
            uv_c, n_c, eps_c = uv[b, c, idx], n_cam[b, c, idx], eps_all[b, idx]
            z, k = z_all[b, c], k_all[b, c]
            rows = np.flatnonzero(mask_all[b, c])  # the points (not the padding)
            if len(rows) == 0:
                continue
            tree = cKDTree(uv_c)
            for n_neighbours in (KDTREE_NEIGHBOURS, 8 * KDTREE_NEIGHBOURS):
                kq = min(n_neighbours, Nc)
                d, j = tree.query(z[rows], k=kq, distance_upper_bound=bound)
                d, j = d.reshape(len(rows), kq), j.reshape(len(rows), kq)
                found = j < Nc
                jj = np.where(found, j, 0)
                passes = found & (np.einsum("sd,skd->sk", k[rows], n_c[jj]) >= eps_c[jj])
                first = passes.argmax(1)  # the nearest that passes
                hit = passes.any(1)
                at = np.arange(len(rows))
                node_out[b, c, rows[hit]] = idx[jj[at, first][hit]]
                dist_out[b, c, rows[hit]] = d[at, first][hit]
                rows = rows[~hit & found[:, -1]]  # all neighbours within the bound failed: ask for more
                if len(rows) == 0 or kq == Nc:
                    break
            if len(rows) and kq < Nc:  # still unresolved: every candidate
                d2 = ((z[rows, None, :] - uv_c[None]) ** 2).sum(-1)
                d2[(k[rows] @ n_c.T) < eps_c] = np.inf
                arg = d2.argmin(1)
                best = d2[np.arange(len(rows)), arg]
                node_out[b, c, rows] = np.where(np.isfinite(best), idx[arg], 0)
                dist_out[b, c, rows] = np.sqrt(best)
    node.copy_(torch.from_numpy(node_out))
    distance.copy_(torch.from_numpy(dist_out))


def _nearest_dense(obs, appearance, cand, eps, chunk: int, node, distance) -> None:
    """:func:`_nearest_by_kdtree` by one score matrix per camera and chunk of batch elements (no bound)."""
    B, C, S = obs.mask.shape
    big = 1e30  # added to the score of the candidates that fail n . k_z >= epsilon_i
    # per camera and chunk of batch elements, only that camera's occluding-contour candidates enter the
    # (S, Nc) score matrices: gathered in node order, padded with candidates that pass no test. The
    # score is |u|^2 - 2 z . u (the squared distance less |z|^2, as one batched matmul, in coordinates
    # centred on the contour), plus ``big`` where the theorem's test fails: arithmetic, which is several
    # times faster on the CPU than masking these matrices.
    for c in range(C):
        for b0 in range(0, B, chunk):
            sl = slice(b0, b0 + chunk)
            cand_c = cand[sl, c]  # (b, N)
            Nc = int(cand_c.sum(-1).max()) if cand_c.numel() else 0
            if Nc == 0:
                continue
            order = torch.sort(cand_c.to(torch.int8), dim=-1, descending=True, stable=True).indices[:, :Nc]
            uv_c = torch.gather(appearance.uv[sl, c], 1, order.unsqueeze(-1).expand(-1, Nc, 2))
            n_c = torch.gather(appearance.n_cam[sl, c], 1, order.unsqueeze(-1).expand(-1, Nc, 3))
            real = torch.gather(cand_c, 1, order)
            eps_c = torch.where(real, torch.gather(eps[sl], 1, order), 2.0)  # padding: n . k_z >= 2 never holds
            # the centre of each element's own candidates: the padding (set by the other elements of the
            # chunk) must not change an element's rounding
            w = real.to(uv_c.dtype).unsqueeze(-1)
            centre = (uv_c * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)
            z_c, u_c = obs.z[sl, c] - centre, uv_c - centre
            score = torch.baddbmm((u_c * u_c).sum(-1).unsqueeze(1), z_c, u_c.transpose(1, 2), alpha=-2.0)
            fails = torch.sign(eps_c.unsqueeze(1) - obs.k[sl, c] @ n_c.transpose(1, 2)).clamp_(min=0.0)
            best, idx = score.add_(fails, alpha=big).min(dim=2)
            d = (best + (z_c * z_c).sum(-1)).clamp_(min=0.0).sqrt_()
            node[sl, c] = torch.gather(order, 1, idx)
            distance[sl, c] = torch.where(best < 0.5 * big, d, float("inf"))


def contour_measurements(
    obs: ContourObservations, matches: Matches, appearance, cameras, node_radius: torch.Tensor | None = None
):
    """The filter's measurement rows for a set of matches.

    Each valid match gives one row: the residual ``r = m . (z - x_proj)`` (m the image
    contour's outward normal) and its Jacobian with respect to the state u = (q_dot, q),
    ``G = [0, m^T H R L]``, built from the projection Jacobian H, the camera rotation R and
    the node Jacobian L (the paper's L_p = H R^-1 L in its notation).

    A matched node is rarely exactly on the rim: at an angle delta = acos(n . k_z) from it,
    on a surface of local radius rho, it lies rho (1 - cos delta) inside the occluding
    contour. With ``node_radius`` (rho per node) that sagitta is subtracted from the
    residual, which removes the inward bias of discrete nodes (its small dependence on the
    state is left out of G).

    Returns:
        residual (B, M), G (B, M, 2D), weight (B, M), mask (B, M) with M = C * S.
    """
    B, C, S = matches.valid.shape
    D = appearance.J.shape[-1]
    node = matches.node
    # world positions and Jacobians of the matched nodes
    x = appearance.x  # (B, N, 3)
    xm = torch.gather(x.unsqueeze(1).expand(B, C, -1, 3), 2, node.unsqueeze(-1).expand(B, C, S, 3))
    Jm = torch.gather(
        appearance.J.unsqueeze(1).expand(B, C, -1, 3, D), 2, node.view(B, C, S, 1, 1).expand(B, C, S, 3, D)
    )  # (B, C, S, 3, D)
    R = cameras.R.to(xm)
    Xc = torch.einsum("cij,bcsj->bcsi", R, xm) + cameras.t.to(xm).view(1, C, 1, 3)  # each camera its points
    Hc = cameras.projection_jacobian(Xc)  # (B, C, S, 2, 3) d uv / d Xc
    Hw = Hc @ R.view(1, C, 1, 3, 3)  # d uv / d x_world
    m = obs.normal
    row = torch.einsum("bcsi,bcsij,bcsjd->bcsd", m, Hw, Jm)  # (B, C, S, D)
    uv_m = torch.gather(appearance.uv, 2, node.unsqueeze(-1).expand(B, C, S, 2))
    r = (m * (obs.z - uv_m)).sum(-1)
    if node_radius is not None:
        n_m = torch.gather(appearance.n_cam, 2, node.unsqueeze(-1).expand(B, C, S, 3))
        cos = (n_m * obs.k).sum(-1).clamp(-1.0, 1.0)
        fx = cameras.K.to(r)[:, 0, 0].view(1, C, 1)
        r = r - node_radius.to(r)[node] * (1.0 - cos) * fx / Xc[..., 2].clamp_min(1e-3)
    residual = torch.where(matches.valid, r, torch.zeros_like(r))
    G = torch.cat([torch.zeros_like(row), row], -1)
    mask = matches.valid
    return (
        residual.reshape(B, C * S),
        G.reshape(B, C * S, 2 * D),
        obs.weight.reshape(B, C * S),
        mask.reshape(B, C * S),
    )
