"""The tracker's visibility index: a hard raster over each part's projected box, no gradient.

SelectCameras (:class:`~torchtrack.selection.CameraSelector`) takes every part's visibility
index in every camera from :func:`model_part_box_visibility`, under every ``[selection]
method``; nothing else on the tracker computes one. The differentiable soft rasteriser,
:mod:`torchtrack.raster.soft`, is for the pose search and acquisition.

The index is a ratio of two areas of the same part, so it needs a fixed number of samples
*per part*, not per pixel: every part is sampled on a ``grid x grid`` lattice of cell centres
spanning its projected bounding box (clipped to the image), with hard coverage (front-facing
triangles, inclusive edge test) and a hard depth test (perspective-correct ``1/z``). Each
triangle is rasterised only on the lattices of the parts whose boxes it overlaps (its own, and
those of the parts it may hide), so the cost is about ``P * grid^2`` samples plus the overlaps,
whatever the image size; no outline distances are computed. With ``grid = 32`` the index agrees
with the fine soft raster at small ``sigma`` to within a few hundredths (tests/test_raster.py).
"""

from __future__ import annotations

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

__all__ = ["part_box_visibility", "model_part_box_visibility"]


def part_box_visibility(
    verts_cam: torch.Tensor,
    faces: torch.Tensor,
    face_part: torch.Tensor | None,
    cameras,
    *,
    size=None,
    n_parts: int | None = None,
    grid: int = 32,
) -> VisibilityResult:
    """Hard visibility index from a ``grid x grid`` raster over each part's projected bounding box.

    Every part is sampled at the ``grid^2`` cell centres of its projected bounding box (clipped to
    the image); a sample is covered when a front-facing triangle of the part contains it (edges
    included) and visible when no triangle of another part is nearer there (depth: ``1/z``
    interpolated linearly in the image, exact without distortion). A triangle faces the camera when
    its projection is clockwise on the y-down image (positive focal lengths), and is dropped when a
    vertex lies behind the camera. Each triangle is only rasterised on the lattices whose boxes it
    overlaps, and not at all on those of parts it lies entirely behind. Carries no gradient: the
    differentiable index is :func:`~torchtrack.raster.soft.soft_visibility`.

    Args:
        verts_cam: (B, C, V, 3) vertices in each camera's frame, or a list of P per-part tensors.
        faces: (F, 3) vertex indices (counter-clockwise seen from outside), or P per-part lists.
        face_part: (F,) part of each face; ``None`` with per-part lists.
        cameras: a :class:`~torchtrack.camera.Cameras` rig of C cameras, or ``K: (C, 3, 3)`` with ``size``.
        size: ``(width, height)`` or (C, 2), only with ``K``.
        n_parts: P (default ``face_part.max() + 1``).
        grid: samples per side of each part's box.

    Returns:
        :class:`VisibilityResult` with (B, C, P) tensors; areas in full-resolution pixels (the box's
        area over ``grid^2`` per sample).

    Example:
        >>> tri = torch.tensor([[[[-1.0, -1, 4], [1, -1, 4], [0, 1, 4]]]], dtype=torch.float64)
        >>> K = torch.tensor([[[10.0, 0, 7.5], [0, 10, 7.5], [0, 0, 1]]], dtype=torch.float64)
        >>> r = part_box_visibility(tri, torch.tensor([[0, 2, 1]]), torch.tensor([0]), K, size=(16, 16))
        >>> float(r.index), float(r.area)  # a right triangle with legs of 5 px
        (1.0, 12.5)
    """
    if int(grid) < 1:
        raise ValueError(f"grid must be a positive integer, got {grid}")
    G = int(grid)
    with torch.no_grad():
        verts_cam, faces, face_part, P = _mesh_inputs(verts_cam, faces, face_part, n_parts)
        verts_cam = verts_cam.detach()
        dev, dt = verts_cam.device, verts_cam.dtype
        B, C, V, _ = verts_cam.shape
        BC, F = B * C, faces.shape[0]
        sizes, project = _camera_inputs(cameras, size, C, verts_cam)
        tiny = float(torch.finfo(dt).tiny)
        uv = project(verts_cam).reshape(BC * V, 2)
        z = verts_cam[..., 2].reshape(BC * V)
        # every face in every view; keep those in front of the camera whose projection faces it
        # (clockwise on the y-down image: the normal points towards the camera)
        vid = (torch.arange(BC, device=dev)[:, None, None] * V + faces[None]).reshape(-1)
        tri = uv.index_select(0, vid).view(BC * F, 6).t()  # rows ax, ay, bx, by, cx, cy
        tz = z.index_select(0, vid).view(BC * F, 3)
        area2 = (tri[2] - tri[0]) * (tri[5] - tri[1]) - (tri[3] - tri[1]) * (tri[4] - tri[0])
        ok = (tz > min_depth(dt)).all(-1) & (area2 < 0)
        sel = ok.nonzero().squeeze(1)
        tri = tri.index_select(1, sel)  # (6, n)
        tb = torch.div(sel, F, rounding_mode="floor")
        tpart = face_part.index_select(0, sel - tb * F)
        tlo = torch.stack([torch.minimum(torch.minimum(tri[0], tri[2]), tri[4]),
                           torch.minimum(torch.minimum(tri[1], tri[3]), tri[5])], 1)  # fmt: skip
        thi = torch.stack([torch.maximum(torch.maximum(tri[0], tri[2]), tri[4]),
                           torch.maximum(torch.maximum(tri[1], tri[3]), tri[5])], 1)  # fmt: skip
        # every part's box, clipped to its image: (BC * P, 2)
        box = (tb * P + tpart)[:, None].expand(-1, 2)
        lo = uv.new_full((BC * P, 2), float("inf")).scatter_reduce(0, box, tlo, "amin").clamp_min(-0.5)
        hi = uv.new_full((BC * P, 2), -float("inf")).scatter_reduce(0, box, thi, "amax")
        hi = torch.minimum(hi, (sizes.to(dt) - 0.5).repeat(B, 1).repeat_interleave(P, 0))
        ext = (hi - lo).clamp_min(0.0)
        has_box = (ext > 0).all(-1)
        cell = ext / G
        # (triangle, lattice) pairs of the same view whose boxes overlap, but for triangles of other
        # parts that lie entirely behind the lattice's part (they hide nothing of it)
        tzs = tz.index_select(0, sel)
        tiz = 1.0 / tzs.t()  # (3, n)
        zfar = tz.new_full((BC * P,), -float("inf")).scatter_reduce(0, box[:, 0], tzs.amax(1), "amax")
        is_own = tpart[:, None] == torch.arange(P, device=dev)
        blo, bhi = lo.view(BC, P, 2).index_select(0, tb), hi.view(BC, P, 2).index_select(0, tb)
        ov = has_box.view(BC, P).index_select(0, tb) & (is_own | (tzs.amin(1)[:, None] < zfar.view(BC, P)[tb]))
        for d in (0, 1):
            ov = ov & (tlo[:, d, None] <= bhi[..., d]) & (thi[:, d, None] >= blo[..., d])
        ti, tgt = ov.nonzero(as_tuple=True)
        lat = tb.index_select(0, ti) * P + tgt
        # the pairs' triangles in lattice coordinates (sample (i, j) at (i, j)), one row per coordinate
        lo_l = lo.index_select(0, lat).t()
        inv_cell = 1.0 / cell.index_select(0, lat).clamp_min(tiny).t()
        t = tri.index_select(1, ti)
        ax, bx, cx = ((t[k] - lo_l[0]) * inv_cell[0] - 0.5 for k in (0, 2, 4))
        ay, by, cy = ((t[k] - lo_l[1]) * inv_cell[1] - 0.5 for k in (1, 3, 5))
        # edge functions w_k = -cross(edge opposite vertex k, p - its origin) (>= 0 inside a clockwise
        # triangle) and 1/z = sum_k w_k / z_k / sum_k w_k (affine in the image): coefficients of x, y, 1
        rows = []
        for (ox, oy), (ex, ey) in (((bx, by), (cx - bx, cy - by)), ((cx, cy), (ax - cx, ay - cy)),
                                   ((ax, ay), (bx - ax, by - ay))):  # fmt: skip
            rows.append((ey, -ex, ex * oy - ey * ox))
        area_g = (rows[0][2] + rows[1][2] + rows[2][2]).clamp_min(tiny)
        iz = tiz.index_select(1, ti) / area_g
        rows.append(tuple(rows[0][j] * iz[0] + rows[1][j] * iz[1] + rows[2][j] * iz[2] for j in range(3)))
        coef = [r for row in rows for r in row]  # 12 x (m,)
        # enumerate the lattice samples in every pair's box
        x0 = torch.ceil(torch.minimum(torch.minimum(ax, bx), cx)).clamp(0, G)
        y0 = torch.ceil(torch.minimum(torch.minimum(ay, by), cy)).clamp(0, G)
        w = (torch.floor(torch.maximum(torch.maximum(ax, bx), cx)).clamp(-1, G - 1) - x0 + 1).clamp_min(0)
        h = (torch.floor(torch.maximum(torch.maximum(ay, by), cy)).clamp(-1, G - 1) - y0 + 1).clamp_min(0)
        cnt = (w * h).long()
        total = int(cnt.sum())
        start = torch.cumsum(cnt, 0) - cnt
        mark = torch.zeros(total + 1, dtype=torch.long, device=dev).index_add_(0, start, torch.ones_like(start))
        fid = torch.cumsum(mark[:total], 0) - 1  # the pair of every sample
        tab = [r.to(torch.float64).index_select(0, fid) for r in (start, w, x0, y0)]
        local = torch.arange(total, device=dev, dtype=torch.float64) - tab[0]
        ly = torch.floor((local + 0.5) / tab[1])
        x64 = tab[2] + local - ly * tab[1]
        y64 = tab[3] + ly
        x, y = x64.to(dt), y64.to(dt)
        k = [r.index_select(0, fid) for r in coef]
        v = [torch.addcmul(torch.addcmul(k[3 * j + 2], k[3 * j], x), k[3 * j + 1], y) for j in range(4)]
        inside = (v[0] >= 0) & (v[1] >= 0) & (v[2] >= 0)
        base = (lat * 2 + (tpart.index_select(0, ti) != tgt).long()) * (G * G)
        slot = base.index_select(0, fid) + (y64 * G + x64).long()
        buf = uv.new_zeros(BC * P * 2 * G * G).scatter_reduce(
            0, slot, torch.where(inside, v[3], torch.zeros_like(v[3])), "amax"
        ).view(BC * P, 2, G * G)
        own, occluder = buf[:, 0], buf[:, 1]  # nearest 1/z of the part, and of any other part
        covered = own > 0
        seen = covered & (own >= occluder)
        cell_area = cell[:, 0] * cell[:, 1]
        area = (covered.sum(-1).to(dt) * cell_area).view(B, C, P)
        visible = (seen.sum(-1).to(dt) * cell_area).view(B, C, P)
        index = torch.where(area > 0, visible / area.clamp_min(tiny), torch.zeros_like(area))
    return VisibilityResult(area=area, visible_area=visible, index=index)


def model_part_box_visibility(
    model,
    cameras: Cameras,
    q: torch.Tensor,
    root: torch.Tensor | None = None,
    *,
    meshes: PartMeshes | None = None,
    max_faces_per_part: int | None = 1000,
    grid: int = 32,
) -> VisibilityResult:
    """The tracker's visibility index of every part of a posed body model in every camera.

    Args:
        model: a :class:`~torchtrack.model.BodyModel`.
        cameras: C cameras.
        q: (B, D) joint values.
        root: (4, 4) or (B, 4, 4) root pose, or ``None``.
        meshes: from :func:`~torchtrack.raster.meshes.part_meshes_tensors` (pass it to avoid
            rebuilding it per call).
        max_faces_per_part: decimation when ``meshes`` is not given.
        grid: samples per side of each part's box (``[selection] raster_grid``).

    Returns:
        :class:`~torchtrack.raster.meshes.VisibilityResult` with (B, C, P) tensors; ``result.index``
        is the paper's VI. No gradient.
    """
    if meshes is None:
        meshes = part_meshes_tensors(model, max_faces_per_part)
    with torch.no_grad():
        Xc = cameras.world_to_camera(posed_vertices(model, meshes, q, root))
    return part_box_visibility(Xc, meshes.faces, meshes.face_part, cameras, n_parts=meshes.n_parts, grid=grid)
