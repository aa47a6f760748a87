"""The differentiable soft rasteriser (visibility index, soft silhouette): off the tracker's path.

It runs where its gradient serves: :func:`soft_coverage`, the soft silhouette of a pose, scores and
refines the pose search's result against the observed silhouettes (:mod:`torchtrack.search.refine`,
``[search] refine_steps``). The tracker's SelectCameras takes its visibility index from the hard part-box
raster, :mod:`torchtrack.raster.part_box`. Both compute the paper's index (visible over
unoccluded projected area, :mod:`torchtrack.raster`); this one with a SoftRas-style soft
rasteriser written in plain torch, so that the index is differentiable in the vertex positions.

Coverage. At a pixel centre ``p`` part ``i`` covers with probability
``c_i(p) = sigmoid(D_i(p) / sigma)``, where ``D_i`` is the *exact* signed Euclidean distance from
``p`` to the part's projected outline, positive inside: the distance to the nearest outline edge
*segment* (an edge between a front- and a back-facing triangle, or a boundary edge), signed by a
hard inside test against the part's (front-facing) triangles. Distances to the edge *lines* are
not used: they leak far outside sliver triangles. Unlike SoftRas's per-triangle union
``1 - prod_j (1 - sigmoid(d_j / sigma))``, the edges *between* two front-facing triangles play no
part, so a finely tessellated surface does not lose about ``sigma`` pixels of area per pixel of
internal edge (5-10 % of a part at ``sigma = 0.5`` px), and a straight outline's soft area equals
its hard area for any ``sigma`` (a disc of radius ``R`` gains ``pi^3 sigma^2 / 3``).

Aggregation (probabilistic occlusion across parts, sorted per pixel). Each part has at a pixel
the depth of its nearest fragment (perspective-correct, barycentrics clamped to the triangle; for
outline fragments the nearest point of the edge). With the parts of a pixel sorted by depth, the
visible weight of part ``p`` is ``c_p * prod_{q nearer} (1 - c_q)``. The unoccluded area of a
part is the sum of ``c_p`` over the pixels, its visible area the sum of its visible weights, so
``0 <= VI <= 1`` for any ``sigma``. Self-occlusion within a part does not change its projected
area and is ignored. With ``gamma > 0`` (metres) the hard order is replaced by a soft one,
``T_p = prod_{q != p} (1 - c_q * sigmoid((z_p - z_q) / gamma))`` (``P x P`` per pixel), which
makes the index differentiable in depth too; ``gamma -> 0`` recovers the sorted product. The
hard sort and the inside test carry no gradient; the outline distances do.

Culling. Each outline edge enumerates only the pixel centres of its bounding box padded by
``cutoff * sigma`` (beyond it ``c < sigmoid(-cutoff)`` outside, and ``c = 1`` inside), each
triangle only those of its unpadded box, all clipped to the image, so the cost grows with the
covered pixels and the outline length (times ``(cutoff * sigma)^2`` per edge), not with
pixels x faces; distances are evaluated in chunks of at most ``chunk`` fragments. Back faces are
dropped from the inside test by default (``cull_backfaces``; for closed meshes the front faces
cover the silhouette); ``brute_force=True`` evaluates every (pixel, edge/face) pair instead, as
a reference.

Coarse raster. ``raster_scale = s < 1`` samples a grid of ``ceil(s W) x ceil(s H)`` cell
centres (cells of ``1/s`` pixels) with ``sigma`` in full-resolution pixels; areas are reported
in full-resolution pixels (``1/s^2`` per cell). Keep ``sigma_px`` near ``0.5 / s`` or above:
a sigmoid much narrower than a cell aliases.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import NamedTuple

import torch

from torchtrack.camera.pinhole import Cameras, min_depth
from torchtrack.raster.meshes import (
    PartMeshes,
    VisibilityResult,
    _camera_inputs,
    _mesh_inputs,
    part_meshes_tensors,
    posed_vertices,
)

__all__ = [
    "SoftRasterSettings", "soft_visibility", "model_soft_visibility", "soft_coverage", "model_soft_coverage",
    "triangle_signed_distance",
]


@dataclass(frozen=True)
class SoftRasterSettings:
    """Settings of :func:`soft_visibility`.

    Attributes:
        sigma_px: width of the coverage sigmoid, full-resolution pixels.
        gamma: depth temperature (metres) of the soft depth order; 0 sorts hard.
        raster_scale: sampling density (1: every pixel centre; 0.5: one sample per 2x2 pixels).
        cutoff: bounding boxes are padded by ``cutoff * sigma_px``.
        cull_backfaces: drop triangles facing away from the camera from the inside test.
        chunk: most fragments whose coverage is evaluated at once.
    """

    sigma_px: float = 0.5
    gamma: float = 0.0
    raster_scale: float = 1.0
    cutoff: float = 6.0
    cull_backfaces: bool = True
    chunk: int = 1 << 21


# ----------------------------------------------------------------------------------------------
# Geometry of one fragment.


def _seg_dist2(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, eps: float) -> torch.Tensor:
    """Squared distance from ``p`` to segment ``ab``; all (..., 2)."""
    ab = b - a
    ap = p - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(eps)).clamp(0.0, 1.0)
    d = ap - t[..., None] * ab
    return (d * d).sum(-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def triangle_signed_distance(p: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Exact signed distance from points to 2D triangles, positive inside.

    Args:
        p: (*, 2) points.
        tri: (*, 3, 2) triangles (either orientation).

    Returns:
        d: (*,) the distance to the nearest edge *segment*, negative outside. Degenerate
        triangles have no inside.

    Example:
        >>> tri = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]], dtype=torch.float64)
        >>> triangle_signed_distance(torch.tensor([[1.0, 1.0], [-3.0, -4.0]], dtype=torch.float64), tri[None])
        tensor([ 1., -5.], dtype=torch.float64)
    """
    eps = float(torch.finfo(p.dtype).eps)
    a, b, c = tri.unbind(-2)
    d2 = torch.minimum(torch.minimum(_seg_dist2(p, a, b, eps), _seg_dist2(p, b, c, eps)), _seg_dist2(p, c, a, eps))
    dist = d2.clamp_min(eps * eps).sqrt()
    area2 = _cross(b - a, c - a)
    e0, e1, e2 = _cross(b - a, p - a), _cross(c - b, p - b), _cross(a - c, p - c)
    s = torch.sign(area2)
    inside = (e0 * s > 0) & (e1 * s > 0) & (e2 * s > 0)
    return torch.where(inside, dist, -dist)


def _fragment_depth(p: torch.Tensor, tri: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Perspective-correct depth at ``p`` (barycentrics clamped to the triangle). tri: (*, 3, 2), z: (*, 3)."""
    eps = float(torch.finfo(p.dtype).eps)
    a, b, c = tri.unbind(-2)
    area2 = _cross(b - a, c - a)
    area2 = torch.where(area2.abs() < eps, torch.full_like(area2, eps), area2)
    w0 = _cross(c - b, p - b) / area2
    w1 = _cross(a - c, p - c) / area2
    w = torch.stack([w0, w1, 1.0 - w0 - w1], -1).clamp(0.0, 1.0)
    w = w / w.sum(-1, keepdim=True).clamp_min(eps)
    return 1.0 / (w / z).sum(-1).clamp_min(eps)


# ----------------------------------------------------------------------------------------------
# Fragment enumeration.


def _enumerate(shapes: torch.Tensor, pad: float, W: torch.Tensor, H: torch.Tensor, brute_force: bool):
    """Pixel centres of every shape's bounding box padded by ``pad``, clipped to its image.

    Args:
        shapes: (n, k, 2) projected triangles (k = 3) or segments (k = 2).
        pad: pixels.
        W, H: (n,) image size of each shape.
        brute_force: every pixel of the image instead of the box.

    Returns:
        (index into shapes, x, y), long tensors of one entry per pixel.
    """
    n = shapes.shape[0]
    if brute_force:
        x0 = torch.zeros(n, dtype=torch.long, device=shapes.device)
        y0 = x0.clone()
        x1, y1 = W - 1, H - 1
    else:
        big = float(max(int(W.max()), int(H.max())) + 1) if n else 1.0
        lo = (shapes.amin(1) - pad).clamp(-1.0, big)
        hi = (shapes.amax(1) + pad).clamp(-1.0, big)
        x0 = torch.ceil(lo[:, 0]).long().clamp_min(0)
        y0 = torch.ceil(lo[:, 1]).long().clamp_min(0)
        x1 = torch.minimum(torch.floor(hi[:, 0]).long(), W - 1)
        y1 = torch.minimum(torch.floor(hi[:, 1]).long(), H - 1)
    w = (x1 - x0 + 1).clamp_min(0)
    h = (y1 - y0 + 1).clamp_min(0)
    cnt = w * h
    idx = torch.repeat_interleave(torch.arange(n, device=shapes.device), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(idx.numel(), device=shapes.device) - start[idx]
    wf = w[idx].clamp_min(1)
    return idx, x0[idx] + local % wf, y0[idx] + local // wf


def _facing(verts_cam: torch.Tensor, faces: torch.Tensor):
    """Front-facing (normal towards the camera centre) and in-front-of-the-camera flags, (B*C, F)."""
    with torch.no_grad():
        X = verts_cam.reshape(-1, verts_cam.shape[-2], 3)[:, faces]  # (BC, F, 3, 3)
        n = torch.linalg.cross(X[:, :, 1] - X[:, :, 0], X[:, :, 2] - X[:, :, 0], dim=-1)
        front = (n * X[:, :, 0]).sum(-1) < 0
        keep = (X[..., 2] > min_depth(X.dtype)).all(-1)
    return front, keep


def _edge_topology(faces: torch.Tensor, face_part: torch.Tensor):
    """Unique edges (E, 2), each face's edges (F, 3) and each edge's part (E,)."""
    e = torch.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1)  # (F, 3, 2)
    e = torch.sort(e, dim=-1).values
    V = int(faces.max()) + 1 if faces.numel() else 1
    key = (face_part[:, None] * V + e[..., 0]) * V + e[..., 1]  # (F, 3) one int64 per (part, edge)
    uniq, inv = torch.unique(key.reshape(-1), return_inverse=True)
    return torch.stack([(uniq // V) % V, uniq % V], -1), inv.reshape(-1, 3), uniq // (V * V)


def _seg_dist2_t(p, a, b, eps: float):
    """Squared distance from ``p`` to segment ``ab`` and the clamped parameter of the nearest point."""
    ab = b - a
    ap = p - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(eps)).clamp(0.0, 1.0)
    d = ap - t[..., None] * ab
    return (d * d).sum(-1), t


class _Coverage(NamedTuple):
    c: torch.Tensor  # (U, P) coverage of each part at each sampled pixel
    z: torch.Tensor | None  # (U, P) the part's nearest depth there
    pixel: torch.Tensor  # (U,) flat index into (B * C, Hmax, Wmax)
    shape: tuple  # (B, C, P)
    grid: tuple  # (Hmax, Wmax) of the sample grid
    grid_sizes: tuple  # (Ws, Hs), (C,) each camera's own grid
    scale: float


def _part_coverage(verts_cam, faces, face_part, cameras, size, n_parts, sigma_px, gamma, raster_scale,
                   cutoff, cull_backfaces, chunk, brute_force, depth: bool = True) -> _Coverage:
    """Per sampled (pixel, part) the coverage ``c_i(p)`` and the part's nearest depth there (the
    fragment enumeration shared by :func:`soft_visibility` and :func:`soft_coverage`)."""
    verts_cam, faces, face_part, P = _mesh_inputs(verts_cam, faces, face_part, n_parts)
    if sigma_px <= 0 or not (0 < raster_scale <= 1) or gamma < 0:
        raise ValueError("need sigma_px > 0, 0 < raster_scale <= 1 and gamma >= 0")
    dev, dt = verts_cam.device, verts_cam.dtype
    B, C, V, _ = verts_cam.shape
    sizes, project = _camera_inputs(cameras, size, C, verts_cam)
    eps = float(torch.finfo(dt).eps)

    uv = project(verts_cam)  # (B, C, V, 2)
    s = float(raster_scale)
    uv = (uv + 0.5) * s - 0.5  # sample grid coordinates
    sig = sigma_px * s
    Ws = torch.ceil(sizes[:, 0].to(torch.float64) * s).long()
    Hs = torch.ceil(sizes[:, 1].to(torch.float64) * s).long()
    Wmax, Hmax = int(Ws.max()), int(Hs.max())

    front, keep_f = _facing(verts_cam, faces)  # (B*C, F) each
    edges, face_edge, edge_part = _edge_topology(faces, face_part)
    E = edges.shape[0]
    BC = B * C
    # outline edges: a boundary edge, or between a front and a back face
    fe = face_edge.reshape(-1)
    n_tot = torch.zeros(E, dtype=torch.long, device=dev).index_add(0, fe, torch.ones_like(fe))
    n_front = torch.zeros(BC, E, dtype=torch.long, device=dev).index_add(
        1, face_edge.reshape(-1), (front & keep_f).long().repeat_interleave(3, dim=1)
    )
    n_keep = torch.zeros(BC, E, dtype=torch.long, device=dev).index_add(
        1, face_edge.reshape(-1), keep_f.long().repeat_interleave(3, dim=1)
    )
    outline = (n_keep == n_tot[None]) & ((n_tot[None] == 1) | ((n_front > 0) & (n_front < n_tot[None])))
    inside_faces = keep_f & front if cull_backfaces else keep_f

    uv_f = uv.reshape(BC, V, 2)
    z_v = verts_cam[..., 2].reshape(BC, V)
    cam_bc = torch.arange(BC, device=dev) % C
    pad = cutoff * sig

    # face fragments: hard inside test and depth, pixels of the unpadded bounding box
    with torch.no_grad():
        fb, ff = inside_faces.nonzero(as_tuple=True)
        tri = uv_f[fb[:, None], faces[ff]]  # (n, 3, 2)
        fid, px, py = _enumerate(tri.detach(), 0.0, Ws[cam_bc[fb]], Hs[cam_bc[fb]], brute_force)
        p = torch.stack([px, py], -1).to(dt)
        ins = triangle_signed_distance(p, tri[fid]) > 0
        fid, p = fid[ins], p[ins]
    f_bc, f_face = fb[fid], ff[fid]
    tri_g = uv_f[f_bc[:, None], faces[f_face]]
    if depth:
        with contextlib.nullcontext() if gamma > 0 else torch.no_grad():
            f_z = _fragment_depth(p, tri_g, z_v[f_bc[:, None], faces[f_face]])
    f_pix = (f_bc * Hmax + p[:, 1].long()) * Wmax + p[:, 0].long()
    f_key_part = face_part[f_face]

    # outline-edge fragments: exact distance, pixels of the padded bounding box, in chunks
    with torch.no_grad():
        eb, ee = outline.nonzero(as_tuple=True)
        seg = uv_f[eb[:, None], edges[ee]]  # (m, 2, 2)
        gid, qx, qy = _enumerate(seg.detach(), pad, Ws[cam_bc[eb]], Hs[cam_bc[eb]], brute_force)
    dists, ezs = [], []
    for i in range(0, gid.numel(), chunk):
        g = gid[i : i + chunk]
        q = torch.stack([qx[i : i + chunk], qy[i : i + chunk]], -1).to(dt)
        sab = uv_f[eb[g, None], edges[ee[g]]]
        d2, t = _seg_dist2_t(q, sab[:, 0], sab[:, 1], eps)
        dists.append(d2.clamp_min(eps * eps).sqrt())
        if depth:
            za, zb = z_v[eb[g, None], edges[ee[g]]].unbind(-1)
            with contextlib.nullcontext() if gamma > 0 else torch.no_grad():
                ezs.append(1.0 / ((1.0 - t) / za + t / zb).clamp_min(eps))
    e_d = torch.cat(dists) if dists else uv.new_zeros(0)
    e_bc = eb[gid]
    e_pix = (e_bc * Hmax + qy) * Wmax + qx
    e_part = edge_part[ee[gid]]

    # per (pixel, part): inside flag, distance to the outline, nearest depth
    with torch.no_grad():
        upix, inv = torch.unique(torch.cat([f_pix, e_pix]), return_inverse=True)
    U = upix.numel()
    f_key = inv[: f_pix.numel()] * P + f_key_part
    e_key = inv[f_pix.numel() :] * P + e_part
    inside = torch.zeros(U * P, dtype=torch.bool, device=dev)
    inside[f_key] = True
    dmin = uv.new_full((U * P,), 1e4 * sig).scatter_reduce(  # deep inside: c = 1
        0, e_key, e_d, reduce="amin", include_self=not brute_force
    )
    present = torch.zeros(U * P, dtype=torch.bool, device=dev)
    present[e_key] = True
    present |= inside
    dmin = torch.where(present, dmin, torch.full_like(dmin, pad))
    c = torch.sigmoid(torch.where(inside, dmin, -dmin) / sig)
    c = torch.where(present, c, torch.zeros_like(c)).reshape(U, P)
    zp = None
    if depth:
        e_z = torch.cat(ezs) if ezs else uv.new_zeros(0)
        zall = torch.cat([f_z, e_z])
        zfill = (float(zall.detach().max()) + 1.0) if zall.numel() else 1.0
        zp = (
            uv.new_full((U * P,), zfill)
            .scatter_reduce(0, torch.cat([f_key, e_key]), zall, reduce="amin", include_self=True)
            .reshape(U, P)
        )
    return _Coverage(c, zp, upix, (B, C, P), (Hmax, Wmax), (Ws, Hs), s)


def soft_visibility(
    verts_cam: torch.Tensor,
    faces: torch.Tensor,
    face_part: torch.Tensor | None,
    cameras,
    *,
    size=None,
    n_parts: int | None = None,
    sigma_px: float = 0.5,
    gamma: float = 0.0,
    raster_scale: float = 1.0,
    cutoff: float = 6.0,
    cull_backfaces: bool = True,
    chunk: int = 1 << 21,
    brute_force: bool = False,
) -> VisibilityResult:
    """Soft-rasterise triangle meshes in every camera; per part unoccluded and visible areas.

    Args:
        verts_cam: (B, C, V, 3) vertices in each camera's (OpenCV) frame, or a list of P per-part
            (B, C, V_p, 3) tensors.
        faces: (F, 3) vertex indices (counter-clockwise seen from outside when culling back faces),
            or a list of P per-part (F_p, 3) index tensors into the part's own vertices.
        face_part: (F,) part index of each face, in ``[0, n_parts)``; ``None`` with per-part lists.
        cameras: a :class:`~torchtrack.camera.Cameras` rig of C cameras (distortion included), or
            intrinsics ``K: (C, 3, 3)`` with ``size``.
        size: ``(width, height)`` or (C, 2), only with ``K``.
        n_parts: P (default ``face_part.max() + 1``).
        sigma_px, gamma, raster_scale, cutoff, cull_backfaces, chunk: see :class:`SoftRasterSettings`.
        brute_force: evaluate every (pixel, face) pair, without bounding-box truncation (a
            reference for tests; tiny images only).

    Returns:
        :class:`VisibilityResult` with (B, C, P) tensors.

    Example:
        >>> tri = torch.tensor([[[[-1.0, -1, 4], [1, -1, 4], [0, 1, 4]]]], dtype=torch.float64)
        >>> K = torch.tensor([[[10.0, 0, 7.5], [0, 10, 7.5], [0, 0, 1]]], dtype=torch.float64)
        >>> r = soft_visibility(tri, torch.tensor([[0, 2, 1]]), torch.tensor([0]), K, size=(16, 16))
        >>> round(float(r.index), 6)
        1.0
    """
    cov = _part_coverage(verts_cam, faces, face_part, cameras, size, n_parts, sigma_px, gamma, raster_scale,
                         cutoff, cull_backfaces, chunk, brute_force)
    c, zp, upix, (B, C, P), (Hmax, Wmax), s = cov.c, cov.z, cov.pixel, cov.shape, cov.grid, cov.scale
    dt, dev = c.dtype, c.device
    eps = float(torch.finfo(dt).eps)
    l1m = torch.log((1.0 - c).clamp_min(eps))  # log(1 - c_p)
    if gamma == 0:
        with torch.no_grad():
            order = torch.argsort(zp, dim=1, stable=True)
        ls = torch.gather(l1m, 1, order)
        Ts = torch.exp(torch.cumsum(ls, 1) - ls)  # transmittance in front of each part
        T = torch.empty_like(Ts).scatter(1, order, Ts)
    else:
        nearer = torch.sigmoid((zp[:, :, None] - zp[:, None, :]) / gamma)  # [u, j, k]: k in front of j
        occ = torch.log((1.0 - c[:, None, :] * nearer).clamp_min(eps))
        occ = occ * (1.0 - torch.eye(P, dtype=dt, device=dev))
        T = torch.exp(occ.sum(-1))
    bc_u = upix // (Hmax * Wmax)
    cell = 1.0 / (s * s)
    area = c.new_zeros(B * C, P).index_add(0, bc_u, c) * cell
    visible = c.new_zeros(B * C, P).index_add(0, bc_u, c * T) * cell
    area, visible = area.reshape(B, C, P), visible.reshape(B, C, P)
    index = visible / area.clamp_min(float(torch.finfo(dt).tiny) ** 0.5)
    index = torch.where(area > 0, index, torch.zeros_like(index))
    return VisibilityResult(area=area, visible_area=visible, index=index)


def soft_coverage(
    verts_cam: torch.Tensor,
    faces: torch.Tensor,
    face_part: torch.Tensor | None,
    cameras,
    *,
    size=None,
    n_parts: int | None = None,
    sigma_px: float = 0.5,
    raster_scale: float = 1.0,
    cutoff: float = 6.0,
    cull_backfaces: bool = True,
    chunk: int = 1 << 21,
    brute_force: bool = False,
) -> torch.Tensor:
    """Soft-rasterise triangle meshes in every camera; the soft silhouette image of their union.

    At every sample the union over parts ``1 - prod_i (1 - c_i(p))`` of the parts' coverages (the
    sum over parts of the visible weights that :func:`soft_visibility` aggregates), differentiable
    in the vertices. As ``sigma_px -> 0`` it tends to the hard coverage of the sample centres.

    Args:
        verts_cam, faces, face_part, cameras, size, n_parts, brute_force: as in :func:`soft_visibility`.
        sigma_px, raster_scale, cutoff, cull_backfaces, chunk: see :class:`SoftRasterSettings`.

    Returns:
        (B, C, Hs, Ws) coverage in [0, 1] on the sample grid of ``Hs = ceil(raster_scale * H)`` by
        ``Ws = ceil(raster_scale * W)`` cells of the largest image (cell ``(i, j)`` centred at pixel
        ``((j + 1/2) / s - 1/2, (i + 1/2) / s - 1/2)``, the centre of the pixels that an area
        downsampling by ``1/s`` averages); 0 beyond a smaller camera's own grid.

    Example:
        >>> tri = torch.tensor([[[[-1.0, -1, 4], [1, -1, 4], [0, 1, 4]]]], dtype=torch.float64)
        >>> K = torch.tensor([[[10.0, 0, 7.5], [0, 10, 7.5], [0, 0, 1]]], dtype=torch.float64)
        >>> img = soft_coverage(tri, torch.tensor([[0, 2, 1]]), torch.tensor([0]), K, size=(16, 16))
        >>> img.shape, round(float(img.sum()), 2)  # the hard area is 12.5 pixels; a corner gains
        (torch.Size([1, 1, 16, 16]), 15.83)
    """
    cov = _part_coverage(verts_cam, faces, face_part, cameras, size, n_parts, sigma_px, 0.0, raster_scale,
                         cutoff, cull_backfaces, chunk, brute_force, depth=False)
    (B, C, _), (Hmax, Wmax) = cov.shape, cov.grid
    union = 1.0 - torch.prod(1.0 - cov.c, dim=1)
    img = cov.c.new_zeros(B * C * Hmax * Wmax).index_put((cov.pixel,), union)
    return img.reshape(B, C, Hmax, Wmax)


def _model_camera_vertices(model, cameras, q, root, meshes, max_faces_per_part):
    if meshes is None:
        meshes = part_meshes_tensors(model, max_faces_per_part)
    return cameras.world_to_camera(posed_vertices(model, meshes, q, root)), meshes


def model_soft_coverage(
    model,
    cameras: Cameras,
    q: torch.Tensor,
    root: torch.Tensor | None = None,
    *,
    meshes: PartMeshes | None = None,
    max_faces_per_part: int | None = 1000,
    settings: SoftRasterSettings | None = None,
) -> torch.Tensor:
    """The soft silhouette of a posed body model in every camera (:func:`soft_coverage`).

    Args:
        model, cameras, root, meshes, max_faces_per_part, settings: as in :func:`model_soft_visibility`
            (``settings.gamma`` plays no part).
        q: (B, D) joint values (the coverage is differentiable in them).

    Returns:
        (B, C, Hs, Ws) coverage on the grid of ``settings.raster_scale``.
    """
    settings = SoftRasterSettings() if settings is None else settings
    Xc, meshes = _model_camera_vertices(model, cameras, q, root, meshes, max_faces_per_part)
    return soft_coverage(
        Xc,
        meshes.faces,
        meshes.face_part,
        cameras,
        n_parts=meshes.n_parts,
        sigma_px=settings.sigma_px,
        raster_scale=settings.raster_scale,
        cutoff=settings.cutoff,
        cull_backfaces=settings.cull_backfaces,
        chunk=settings.chunk,
    )


def model_soft_visibility(
    model,
    cameras: Cameras,
    q: torch.Tensor,
    root: torch.Tensor | None = None,
    *,
    meshes: PartMeshes | None = None,
    max_faces_per_part: int | None = 1000,
    settings: SoftRasterSettings | None = None,
) -> VisibilityResult:
    """The soft, differentiable visibility index of every part of a posed body model in every camera.

    Args:
        model: a :class:`~torchtrack.model.BodyModel`.
        cameras: C cameras.
        q: (B, D) joint values (the index is differentiable in them).
        root: (4, 4) or (B, 4, 4) root pose, or ``None``.
        meshes: from :func:`~torchtrack.raster.meshes.part_meshes_tensors` (pass it to avoid
            rebuilding it per call).
        max_faces_per_part: decimation when ``meshes`` is not given.
        settings: default :class:`SoftRasterSettings`.

    Returns:
        :class:`~torchtrack.raster.meshes.VisibilityResult` with (B, C, P) tensors; ``result.index``
        is the paper's VI.
    """
    settings = SoftRasterSettings() if settings is None else settings
    Xc, meshes = _model_camera_vertices(model, cameras, q, root, meshes, max_faces_per_part)
    return soft_visibility(
        Xc,
        meshes.faces,
        meshes.face_part,
        cameras,
        n_parts=meshes.n_parts,
        sigma_px=settings.sigma_px,
        gamma=settings.gamma,
        raster_scale=settings.raster_scale,
        cutoff=settings.cutoff,
        cull_backfaces=settings.cull_backfaces,
        chunk=settings.chunk,
    )
