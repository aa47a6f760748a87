"""SynthesizeAppearance: the model's predicted appearance in every camera.

For a predicted state the model's surface nodes are projected into every camera, the
nodes on each part's *occluding contour* (normal orthogonal to the viewing ray) are
found, and self-occlusion between parts is resolved so that a hidden node receives no
force. Occlusion uses a coarse per-part depth buffer splatted from the part meshes'
vertices and face centroids: a node is hidden when another part lies nearer to the
camera in its cell; a visible contour node whose outward side is covered by another
part lies on an *internal* edge, not on the silhouette outline, and is not matched to
outline points either. Optionally, the rim nodes that the buffer hides behind their own part
are decided exactly, by the ray from the camera against the part's triangles.

This per-node occlusion decides which nodes take forces. The per-part visibility index that
SelectCameras uses is not computed here: it is the part-box raster's
(:mod:`torchtrack.raster.part_box`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["Appearance", "OccluderPoints", "synthesize_appearance"]


@dataclass(frozen=True)
class OccluderPoints:
    """Dense surface samples of every part, used to splat the occlusion depth buffer.

    Attributes:
        points: (M, 3) in the frame of their link.
        link: (M,) index into ``model.link_names``.
        part: (M,) index into ``model.part_names``.
        half_width: (P,) half the second-largest principal extent of every part: how far its front
            surface may lie in front of its rim (a forearm's radius, half a torso's width).
        triangles: per part, ``(v0, e1, e2)``, each (F, 3): the triangles of its mesh in the frame of
            its link, as a corner and two edge vectors (for exact ray casts against the part).
        triangle_link: (P,) index into ``model.link_names`` of the link each part's triangles move with.
    """

    points: torch.Tensor
    link: torch.Tensor
    part: torch.Tensor
    half_width: torch.Tensor
    triangles: tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], ...]
    triangle_link: torch.Tensor

    @classmethod
    def from_model(cls, model, max_per_part: int = 2500) -> OccluderPoints:
        pts, links, parts, half, tris = [], [], [], [], []
        dtype, device = model.nodes_local.dtype, model.nodes_local.device
        for p, name in enumerate(model.part_names):
            mesh = model.part_meshes[name]
            v = np.asarray(mesh.vertices, dtype=np.float64)
            tri = torch.as_tensor(np.array(mesh.triangles, dtype=np.float64), dtype=dtype, device=device)
            tris.append((tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
            axes = np.linalg.svd(v - v.mean(0), full_matrices=False)[2] if len(v) >= 3 else np.eye(3)
            extent = np.sort(np.ptp(v @ axes.T, axis=0))[::-1] if len(v) else np.zeros(3)
            half.append(0.5 * float(extent[1]))
            c = np.asarray(mesh.triangles_center, dtype=np.float64)
            s = np.concatenate([v, c], 0)
            if len(s) > max_per_part:  # deterministic thinning
                s = s[np.linspace(0, len(s) - 1, max_per_part).round().astype(np.int64)]
            pts.append(s)
            links.append(np.full(len(s), model.link_names.index(name)))
            parts.append(np.full(len(s), p))
        tri_link = [model.link_names.index(name) for name in model.part_names]
        return cls(
            torch.as_tensor(np.concatenate(pts), dtype=dtype, device=device),
            torch.as_tensor(np.concatenate(links), device=device),
            torch.as_tensor(np.concatenate(parts), device=device),
            torch.as_tensor(half, dtype=dtype, device=device),
            tuple(tris),
            torch.as_tensor(tri_link, dtype=torch.long, device=device),
        )


@dataclass(frozen=True)
class Appearance:
    """The synthesised appearance of the model for a batch of states.

    Attributes:
        x: (B, N, 3) world node positions.
        n: (B, N, 3) world outward unit normals.
        J: (B, N, 3, D) node Jacobians d x / d q.
        uv: (B, C, N, 2) projected nodes, pixels.
        depth: (B, C, N) depth along each camera's optical axis.
        n_cam: (B, C, N, 3) normals in each camera frame.
        visible: (B, C, N) in front of the camera, inside the image, not hidden by another part.
        contour: (B, C, N) visible nodes on their part's occluding contour that lie on the
            silhouette outline of the whole model.
        roi: (B, C, 4) integer boxes (x0, y0, x1, y1), inclusive-exclusive, around the projected model.
        inner_contour: (B, C, N) visible nodes on their part's occluding contour in front of another
            part (an internal occluding contour, inside the silhouette), or None where not computed.
    """

    x: torch.Tensor
    n: torch.Tensor
    J: torch.Tensor
    uv: torch.Tensor
    depth: torch.Tensor
    n_cam: torch.Tensor
    visible: torch.Tensor
    contour: torch.Tensor
    roi: torch.Tensor
    inner_contour: torch.Tensor | None = None


def _splat_depth(cell_idx: torch.Tensor, depth: torch.Tensor, part: torch.Tensor, n_parts: int, hw: tuple):
    """Per-part minimum depth per cell. cell_idx/depth: (B, C, M).

    Returns:
        (B, C, P, h, w) with the holes between splatted samples closed by a 3x3 minimum
        filter (for the occlusion test), and the raw splat (for the outline test, where a
        dilated buffer would wrongly cover the parts' own rims).
    """
    B, C, M = depth.shape
    h, w = hw
    flat = part.view(1, 1, M) * (h * w) + cell_idx
    buf = depth.new_full((B, C, n_parts * h * w), float("inf"))
    buf = buf.scatter_reduce(2, flat.expand(B, C, M), depth, reduce="amin", include_self=True)
    raw = buf.view(B, C, n_parts, h, w)
    return _min_filter3(raw), raw


def _min_filter3(x: torch.Tensor) -> torch.Tensor:
    """3x3 minimum filter over the last two dims (inf outside), separable: closes splatting holes.

    An order of magnitude faster on the CPU than ``-max_pool2d(-x)`` on these inf-filled buffers.
    """
    h, w = x.shape[-2:]
    p = F.pad(x.flatten(0, -3), (1, 1, 1, 1), value=float("inf"))
    r = torch.minimum(torch.minimum(p[..., :, 0:w], p[..., :, 1 : w + 1]), p[..., :, 2 : w + 2])
    out = torch.minimum(torch.minimum(r[..., 0:h, :], r[..., 1 : h + 1, :]), r[..., 2 : h + 2, :])
    return out.view(x.shape)


def segments_cross_triangles(
    direction: torch.Tensor, t_max: torch.Tensor, v0: torch.Tensor, e1: torch.Tensor, e2: torch.Tensor
) -> torch.Tensor:
    """Whether each segment ``t * direction``, ``0 < t < t_max``, from the origin crosses a triangle.

    Moller-Trumbore with the origin at 0, which leaves four terms per triangle: with ``s = -v0``,
    ``det = d . (e2 x e1)``, ``u det = d . (e2 x s)``, ``v det = d . (s x e1)`` and
    ``t det = e2 . (s x e1)``; every ray against every triangle is then three ``(K, 3) @ (3, F)``
    products.

    Args:
        direction: (K, 3) rays from the origin (a camera centre).
        t_max: (K,) the far end of each segment, in units of ``direction``.
        v0, e1, e2: (F, 3) triangles as a corner and the two edge vectors from it, in the rays' frame.

    Returns:
        (K,) bool.
    """
    a = torch.linalg.cross(e2, e1)  # minus the triangle's normal
    # a segment from outside a closed part into it enters through a face turned towards the origin
    front = (a * v0).sum(-1) > 0
    v0, e1, e2, a = v0[front], e1[front], e2[front], a[front]
    s = -v0
    q = torch.linalg.cross(s, e1)
    det = direction @ a.T  # (K, F)
    sign = torch.sign(det)
    u = (direction @ torch.linalg.cross(e2, s).T) * sign
    v = (direction @ q.T) * sign
    t = (e2 * q).sum(-1) * sign  # (K, F): t det |det| / det
    mag = det.abs()
    hit = (mag > 0) & (u >= 0) & (v >= 0) & (u + v <= mag) & (t > 0) & (t < t_max.unsqueeze(-1) * mag)
    return hit.any(-1)


def _self_blocked(occluders: OccluderPoints, cameras, poses, node_part, ask, Xc, self_tol):
    """(B, C, N): for the nodes ``ask`` (B, C, N), whether the ray from the camera crosses the node's own
    part more than ``self_tol`` (N,) nearer than the node: exact, against the part's triangles, in the
    frame of the camera (one small product per camera, batch element and part that has such nodes)."""
    b, c, n = ask.nonzero(as_tuple=True)
    out = torch.zeros_like(ask)
    if len(n) == 0:
        return out
    part = node_part[n]
    d = Xc[b, c, n]  # (K, 3) rays from the camera centre to the nodes
    t_max = 1.0 - self_tol[n] / d[:, 2]  # depth is linear along such a ray
    C, P = ask.shape[1], len(occluders.triangles)
    key = (b * C + c) * P + part
    blocked = torch.zeros_like(n, dtype=torch.bool)
    R_cam, t_cam = cameras.R.to(Xc), cameras.t.to(Xc)
    for g in key.unique().tolist():
        k = (key == g).nonzero().squeeze(1)
        bb, cc, pp = g // (C * P), (g // P) % C, g % P
        T = poses[bb, occluders.triangle_link[pp]]
        R = R_cam[cc] @ T[:3, :3]  # link frame -> camera frame
        t = R_cam[cc] @ T[:3, 3] + t_cam[cc]
        v0, e1, e2 = occluders.triangles[pp]
        blocked[k] = segments_cross_triangles(d[k], t_max[k], v0.to(Xc) @ R.T + t, e1.to(Xc) @ R.T, e2.to(Xc) @ R.T)
    out[b, c, n] = blocked
    return out


def synthesize_appearance(
    model,
    cameras,
    q: torch.Tensor,
    root: torch.Tensor | None = None,
    *,
    occluders: OccluderPoints | None = None,
    cell_px: int = 4,
    occlusion_tol: float = 0.03,
    contour_cos: float = 0.35,
    outline_probe_px: float = 4.0,
    roi_margin_px: int = 40,
    inner_gap: float = 0.05,
    inner_cos: float = 0.15,
    exact_self_occlusion: bool = False,
    reuse: Appearance | None = None,
) -> Appearance:
    """Project the model for states ``q`` into every camera and find its occluding contours.

    Args:
        model: a :class:`~torchtrack.model.BodyModel`.
        cameras: a :class:`~torchtrack.camera.Cameras` of C cameras.
        q: (B, D) joint values.
        root: (4, 4) or (B, 4, 4) pose of the model's root link in the world.
        occluders: dense part samples for the occlusion buffer (built from the model when omitted).
        cell_px: cell size of the occlusion buffer, pixels.
        occlusion_tol: a node is hidden when another part is nearer than its depth minus this, metres.
        contour_cos: nodes with |n . ray| below this are occluding-contour candidates.
        outline_probe_px: distance along the outward image normal probed for covering parts, pixels.
        roi_margin_px: margin of the region of interest around the projected model, pixels.
        inner_gap: a rim node is on an internal occluding contour when the part just outside its rim
            lies at least this far behind it, metres (nearer, as where a forearm meets its upper arm,
            the two surfaces blend and show no edge).
        inner_cos: internal-contour nodes have |n . ray| below this (nearer the exact rim than
            ``contour_cos``: their own image position is searched, not matched).
        exact_self_occlusion: decide the rim nodes that the depth buffer hides behind their own part
            (and that would lie on the outline) by casting the ray from the camera against the part's
            triangles; the buffer's closing takes the part's front from about three cells and so hides
            the rims of a limb inclined towards the camera.
        reuse: an appearance computed at a nearby state (the prediction) whose visibility, contour
            and region masks are kept: only positions, normals and Jacobians are recomputed. The
            iterated update uses this between its linearisations.

    Returns:
        The :class:`Appearance`.
    """
    if occluders is None:
        occluders = OccluderPoints.from_model(model)
    B = q.shape[0]
    x, n, J = model.nodes_and_jacobian(q, root)
    N = x.shape[1]
    C = len(cameras)
    Xc = cameras.world_to_camera(x)  # (B, C, N, 3)
    uv = cameras.project_camera_points(Xc)
    depth = Xc[..., 2]
    n_cam = torch.einsum("cij,bnj->bcni", cameras.R.to(n), n)
    if reuse is not None:
        return Appearance(
            x, n, J, uv, depth, n_cam, reuse.visible, reuse.contour, reuse.roi, reuse.inner_contour,
        )
    # (a * a).sum().sqrt() rather than .norm(): far faster on these strided einsum outputs on the CPU
    ray = Xc / (Xc * Xc).sum(-1, keepdim=True).sqrt().clamp_min(torch.finfo(x.dtype).eps)
    cos = (n_cam * ray).sum(-1)  # (B, C, N)

    W = cameras.sizes[:, 0].to(x).view(1, C, 1)
    H = cameras.sizes[:, 1].to(x).view(1, C, 1)
    in_front = depth > 1e-3
    inside = in_front & (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)

    # --- occlusion buffer from dense part samples --------------------------------------------
    poses = model.link_poses(q, root)  # (B, L, 4, 4)
    T = poses[:, occluders.link]  # (B, M, 4, 4)
    occ = (T[..., :3, :3] @ occluders.points.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]
    occ_c = cameras.world_to_camera(occ)
    occ_uv = cameras.project_camera_points(occ_c)
    occ_d = occ_c[..., 2]
    w_cells = int((cameras.sizes[:, 0].max().item() + cell_px - 1) // cell_px)
    h_cells = int((cameras.sizes[:, 1].max().item() + cell_px - 1) // cell_px)
    P = len(model.part_names)

    def cells(p_uv):
        cx = torch.floor((p_uv[..., 0] + 0.5) / cell_px).long()
        cy = torch.floor((p_uv[..., 1] + 0.5) / cell_px).long()
        ok = (cx >= 0) & (cx < w_cells) & (cy >= 0) & (cy < h_cells)
        return cy.clamp(0, h_cells - 1) * w_cells + cx.clamp(0, w_cells - 1), ok

    occ_idx, occ_ok = cells(occ_uv)
    occ_d = torch.where(occ_ok & (occ_d > 1e-3), occ_d, torch.full_like(occ_d, float("inf")))
    zbuf, zraw = _splat_depth(occ_idx, occ_d, occluders.part, P, (h_cells, w_cells))
    zbuf, zraw = zbuf.view(B, C, P, -1), zraw.view(B, C, P, -1)

    node_part = model.node_part
    own_part = F.one_hot(node_part, P).T.to(torch.bool).view(1, 1, P, N)  # (1, 1, P, N)
    inf = float("inf")

    def depths_at(buf, idx):
        """(B, C, P, N): every part's depth in the cells ``idx`` (B, C, N) of ``buf`` (B, C, P, cells)."""
        return torch.gather(buf, 3, idx.unsqueeze(2).expand(B, C, P, N))

    def other_part_depth(per_part):
        """(B, C, N): the depth of the nearest part other than the node's own, from :func:`depths_at`."""
        return per_part.masked_fill(own_part, inf).amin(2)

    node_idx, node_ok = cells(uv)
    at_node = depths_at(zbuf, node_idx)
    hidden = other_part_depth(at_node) < depth - occlusion_tol

    # --- occluding contour candidates: normal orthogonal to the viewing ray, on the outline -----
    on_rim = cos.abs() < contour_cos
    n2d = n_cam[..., :2]
    n2d = n2d / (n2d * n2d).sum(-1, keepdim=True).sqrt().clamp_min(1e-6)
    probe_idx, probe_ok = cells(uv + outline_probe_px * n2d)
    probe_other = other_part_depth(depths_at(zraw, probe_idx))
    other_outside = probe_ok & torch.isfinite(probe_other)
    # the part itself may cover the outside too: a forearm seen end-on has rim nodes all round its
    # length, and only the outermost ring lies on the outline (probed a cell further: the part's
    # own samples reach its outline)
    self_idx, self_ok = cells(uv + (outline_probe_px + cell_px) * n2d)
    own = torch.gather(zraw.flatten(2), 2, node_part.view(1, 1, N) * zraw.shape[-1] + self_idx)
    own_outside = self_ok & torch.isfinite(own)

    # self-occlusion: the part's own surface far in front of the node (a forearm seen end-on, behind
    # its hand). The front of a part lies at most about its half width in front of its rim, so a node
    # more than 1.5 half widths behind its part's front is hidden.
    own_front = torch.gather(at_node, 2, node_part.view(1, 1, 1, N).expand(B, C, 1, N)).squeeze(2)
    self_tol = torch.clamp(1.5 * occluders.half_width.to(depth)[node_part], min=occlusion_tol)
    self_hidden = own_front < depth - self_tol
    if exact_self_occlusion:
        # The closed buffer takes a part's front from a window of about three cells, and there the
        # front of a limb inclined towards the camera lies that far in front of its rim without hiding
        # it. The rim nodes that the buffer hides and that would lie on the outline are decided
        # exactly: the ray from the camera against the part's own triangles.
        ask = self_hidden & on_rim & inside & node_ok & ~hidden & ~own_outside
        exact = _self_blocked(occluders, cameras, poses, model.node_part, ask, Xc, self_tol)
        self_hidden = torch.where(ask, exact, self_hidden)
    hidden = hidden | self_hidden
    visible = inside & node_ok & ~hidden
    contour = visible & on_rim & ~(other_outside | own_outside)
    # an internal occluding contour: near the exact rim, with another part behind it just outside,
    # and not its own part (already at the nearer probe)
    own_near = torch.gather(zraw.flatten(2), 2, node_part.view(1, 1, N) * zraw.shape[-1] + probe_idx)
    inner_contour = (
        visible & (cos.abs() < inner_cos) & ~own_outside & ~(probe_ok & torch.isfinite(own_near))
        & other_outside & (probe_other > depth + inner_gap)
    )

    # --- regions of interest around the projected model --------------------------------------
    big = torch.finfo(x.dtype).max
    inside2 = inside.unsqueeze(-1)
    lo = torch.where(inside2, uv, torch.full_like(uv, big)).amin(2)  # (B, C, 2)
    hi = torch.where(inside2, uv, torch.full_like(uv, -big)).amax(2)
    any_in = inside.any(-1, keepdim=True)
    size = cameras.sizes.to(uv).view(1, C, 2)
    x0y0 = torch.where(any_in, (lo - roi_margin_px).floor().clamp(min=0), torch.zeros_like(lo))
    x1y1 = torch.where(any_in, torch.minimum((hi + roi_margin_px + 1).ceil(), size), torch.zeros_like(hi))
    roi = torch.cat([x0y0, x1y1], -1).long()
    return Appearance(x, n, J, uv, depth, n_cam, visible, contour, roi, inner_contour)
