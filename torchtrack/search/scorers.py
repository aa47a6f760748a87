"""Scorers of many candidate poses at once, for the pose search (:mod:`torchtrack.search`).

:class:`SilhouetteScorer` compares the model's silhouette with the observed one in every camera,
on a coarse cell grid; :class:`HullScorer` compares the model's volume with the visual hull of the
observed silhouettes. Both take a batch of poses ``(N, D)`` and return ``(N,)`` scores, lower
better; a :class:`Backdrop` holds the parts that stay still while others are searched. These are
hard scorers of many candidates, without gradient; the differentiable soft rasteriser
(:mod:`torchtrack.raster.soft`) refines one pose in :mod:`torchtrack.search.refine`, and the
tracker's visibility index is the hard part-box raster (:mod:`torchtrack.raster.part_box`).
"""

from __future__ import annotations

import math
import weakref

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["SilhouetteScorer", "HullScorer", "Backdrop"]


_SAMPLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cached(kind: str, mesh, spacing: float, seed: int, cap: int) -> np.ndarray:
    """The samples of ``mesh`` of one kind, spacing, seed and cap, drawn once per mesh (a scorer is
    built every frame a search or a hypothesis' weight needs one)."""
    table = _SAMPLES.setdefault(mesh, {})
    key = (kind, round(spacing, 6), seed, cap)
    if key not in table:
        rng = np.random.default_rng([seed, 1 if kind == "surface" else 2])
        fn = _sample_surface if kind == "surface" else _volume_samples
        table[key] = fn(mesh, spacing, rng, cap)
    return table[key]


def _sample_surface(mesh, spacing: float, rng: np.random.Generator, cap: int) -> np.ndarray:
    """About one point per ``spacing``^2 of the mesh's surface (at most ``cap``), area-weighted."""
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    total = float(areas.sum())
    n = int(min(cap, max(64, math.ceil(total / spacing**2))))
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    face = rng.choice(len(areas), size=n, p=areas / total)
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[face]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


#: :meth:`SilhouetteScorer.score` scores poses over a base in a window around them on grids whose longer
#: side exceeds this many cells (on smaller grids the whole grid costs about as much as a window).
WINDOW_FROM_CELLS = 160


class SilhouetteScorer:
    """Scores many poses at once by their silhouettes' agreement with the observed ones.

    Args:
        model: the :class:`~torchtrack.model.BodyModel`.
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        root: (4, 4) pose of the model's root in the world.
        silhouettes: per camera an observed silhouette (H, W) bool at the camera's image size, or
            None where the camera has no usable image.
        max_cells: the longer side of the largest image in grid cells.
        max_points_per_part: cap on the surface samples of one part.
        seed: seeds the surface sampling.
        coarse: the scorer of the grid of half the cells (``.coarse``): True builds it, a scorer is
            taken as it, False makes this scorer its own.
    """

    def __init__(self, model, cameras, root, silhouettes, *, max_cells: int = 112,
                 max_points_per_part: int = 6000, seed: int = 0,
                 coarse: bool | SilhouetteScorer = True) -> None:
        self.model = model
        self.cameras = cameras.to(device=model.device, dtype=model.dtype)
        self.root = torch.as_tensor(root).to(device=model.device, dtype=model.dtype)
        sizes = self.cameras.sizes.tolist()
        self.scale = float(max_cells) / max(max(w, h) for w, h in sizes)
        self.h = max(math.ceil(h * self.scale) for _, h in sizes)
        self.w = max(math.ceil(w * self.scale) for w, _ in sizes)
        C = len(self.cameras)
        sil = torch.zeros(C, self.h, self.w, dtype=torch.bool)
        inside = torch.zeros(C, self.h, self.w, dtype=torch.bool)  # cells inside each image
        self.has_view = torch.zeros(C, dtype=torch.bool)
        for c, (W, H) in enumerate(sizes):
            hc, wc = math.ceil(H * self.scale), math.ceil(W * self.scale)
            inside[c, :hc, :wc] = True
            s = silhouettes[c] if c < len(silhouettes) else None
            if s is None:
                continue
            s = torch.as_tensor(s).float()
            if tuple(s.shape) != (H, W):
                raise ValueError(f"silhouette of camera {c} is {tuple(s.shape)}, the camera's image is {(H, W)}")
            cell = F.interpolate(s[None, None], size=(hc, wc), mode="area")[0, 0] >= 0.5
            sil[c, :hc, :wc] = cell
            self.has_view[c] = bool(cell.any())
        self.silhouette, self.inside = sil, inside
        #: the observed silhouettes as given (the soft refinement samples them on its own grid)
        self.observed = [silhouettes[c] if c < len(silhouettes) else None for c in range(C)]
        self.area = sil.flatten(1).sum(1).double()
        from scipy import ndimage

        dist = np.stack([
            ndimage.distance_transform_edt(~sil[c].numpy()) if bool(self.has_view[c]) else np.zeros((self.h, self.w))
            for c in range(C)
        ])
        outside_cost = torch.as_tensor(1.0 + np.minimum(dist, 40.0) / 4.0, dtype=torch.float32)
        weight = torch.where(sil, -1.0, outside_cost)
        self._weight = weight[self.has_view].flatten(1)  # (views, h*w)
        self._weight_grid = torch.where(self.has_view.view(C, 1, 1), weight, 0.0)  # (C, h, w), 0 without a view
        # dense surface samples: about two per cell at the nearest part's depth
        depth = (self.cameras.world_to_camera(self.root[None, :3, 3])[..., 2]).abs().min().item()
        f = float(self.cameras.K[:, 0, 0].min())
        spacing = 0.7 * depth / (f * self.scale)
        self.points = [
            torch.as_tensor(_cached("surface", model.part_meshes[name], spacing, seed, max_points_per_part),
                            dtype=model.dtype, device=model.device)
            for name in model.part_names
        ]
        self.part_link = model.part_link.tolist()
        self.budget = 1
        #: the same scorer on a grid of half the cells (4x cheaper), for the search's first rounds
        if isinstance(coarse, SilhouetteScorer):
            self.coarse = coarse
        elif coarse:
            self.coarse = SilhouetteScorer(model, cameras, root, silhouettes, max_cells=max(8, max_cells // 2),
                                           max_points_per_part=max_points_per_part, seed=seed, coarse=False)
        else:
            self.coarse = self

    # -- rendering ------------------------------------------------------------------------------
    def _project(self, q: torch.Tensor, p: int, poses: torch.Tensor | None = None):
        """(N, C, M) flat cell index of part ``p``'s samples at ``q: (N, D)`` and whether each lands
        in the grid; ``poses`` (N, L, 4, 4) are the link poses at ``q`` where the caller has them."""
        with torch.no_grad():
            T = (self.model.link_poses(q, self.root) if poses is None else poses)[:, self.part_link[p]]  # (N, 4, 4)
            uv, valid = self.cameras.project_posed(T, self.points[p])  # (N, C, M, 2), (N, C, M)
        cell = (uv * self.scale).floor().to(device="cpu", dtype=torch.int32)
        x, y = cell[..., 0], cell[..., 1]
        ok = valid.cpu() & (x >= 0) & (x < self.w) & (y >= 0) & (y < self.h)
        return y * self.w + x, ok

    def _cells(self, q: torch.Tensor, parts: list[int]) -> torch.Tensor:
        """(N, C, h, w) bool: cells hit by the samples of ``parts`` posed at ``q: (N, D)``."""
        N, C = q.shape[0], len(self.cameras)
        hw = self.h * self.w
        out = torch.zeros(N * C * hw + 1, dtype=torch.bool)  # the last cell takes the samples off the grid
        offset = (torch.arange(N * C, dtype=torch.int64) * hw).view(N, C, 1)
        with torch.no_grad():
            poses = self.model.link_poses(q, self.root)
        for p in parts:
            idx, ok = self._project(q, p, poses)
            out[torch.where(ok, idx + offset, N * C * hw)] = True
        return out[:-1].view(N, C, self.h, self.w)

    @staticmethod
    def _grow(m: torch.Tensor, erode: bool) -> torch.Tensor:
        """3x3 dilation (or erosion) of boolean images ``m: (..., h, w)``, by shifted ORs (ANDs)."""
        op = torch.logical_and if erode else torch.logical_or
        out = m.clone()
        out[..., 1:, :] = op(out[..., 1:, :], m[..., :-1, :])
        out[..., :-1, :] = op(out[..., :-1, :], m[..., 1:, :])
        row = out.clone()
        out[..., :, 1:] = op(out[..., :, 1:], row[..., :, :-1])
        out[..., :, :-1] = op(out[..., :, :-1], row[..., :, 1:])
        return out

    def render(self, q: torch.Tensor, parts: list[int], base: torch.Tensor | None = None) -> torch.Tensor:
        """(N, C, h, w) bool silhouettes of ``parts`` at ``q: (N, D)``, united with ``base``
        ((C, h, w), already closed), then closed by one 3x3 closing."""
        m = self._grow(self._grow(self._cells(q, parts), erode=False), erode=True)  # fills gaps between samples
        if base is not None:
            m |= base
        return m & self.inside

    def score_masks(self, m: torch.Tensor) -> torch.Tensor:
        """(N,) scores of rendered silhouettes ``m: (N, C, h, w)`` (lower is better, 0 perfect).

        Per camera, ``(|S| + sum over the model's cells of w) / |S|`` with ``w = -1`` inside the
        silhouette ``S`` (a cell of it explained) and the outside cost elsewhere.
        """
        views = self.has_view
        if not bool(views.any()):
            return torch.zeros(m.shape[0], dtype=torch.float64)
        N = m.shape[0]
        hw = self.h * self.w
        total = torch.einsum("nck,ck->nc", m[:, views].reshape(N, -1, hw).float(), self._weight)
        area = self.area[views]
        return ((area + total.double()) / area.clamp_min(1)).mean(1)

    def score(self, q: torch.Tensor, parts: list[int] | None = None, base=None, chunk: int = 256) -> torch.Tensor:
        """(N,) scores of poses ``q: (N, D)``, drawing ``parts`` (default all) over ``base`` (a
        :class:`Backdrop`, or a (C, h, w) mask of this scorer's grid).

        On a grid whose longer side exceeds :data:`WINDOW_FROM_CELLS`, poses drawn over a base are
        scored in a window around their parts' samples (:meth:`_score_window`): the same score, at
        the cost of the window rather than of the whole grid."""
        parts = list(range(len(self.model.part_names))) if parts is None else parts
        if isinstance(base, Backdrop):
            base = base.mask(self)
        windowed = base is not None and max(self.h, self.w) > WINDOW_FROM_CELLS
        def one(x):
            return self._score_window(x, parts, base) if windowed else self.score_masks(self.render(x, parts, base))

        out = [one(q[i:i + chunk]) for i in range(0, q.shape[0], chunk)]
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)

    def _score_window(self, q: torch.Tensor, parts: list[int], base: torch.Tensor) -> torch.Tensor:
        """:meth:`score_masks` of :meth:`render` ``(q, parts, base)``, computed in a window per camera.

        The rendered silhouette is ``(closing(cells) | base) & inside``, the disjoint union of
        ``base & inside``, whose weighted sum is the same for every pose, and of
        ``closing(cells) & ~base & inside``, which is empty two cells away from the parts' samples:
        only the window of the samples' box, padded by two cells, is drawn and closed.
        """
        N, C = q.shape[0], len(self.cameras)
        views = self.has_view
        if not bool(views.any()):
            return torch.zeros(N, dtype=torch.float64)
        with torch.no_grad():
            poses = self.model.link_poses(q, self.root)
        proj = [self._project(q, p, poses) for p in parts]
        big = 1 << 30
        y_lo = torch.full((C,), big, dtype=torch.int64)
        y_hi = torch.full((C,), -1, dtype=torch.int64)
        x_lo, x_hi = y_lo.clone(), y_hi.clone()
        for idx, ok in proj:
            y, x = (idx // self.w).long(), (idx % self.w).long()
            y_lo = torch.minimum(y_lo, torch.where(ok, y, big).transpose(0, 1).reshape(C, -1).amin(1))
            y_hi = torch.maximum(y_hi, torch.where(ok, y, -1).transpose(0, 1).reshape(C, -1).amax(1))
            x_lo = torch.minimum(x_lo, torch.where(ok, x, big).transpose(0, 1).reshape(C, -1).amin(1))
            x_hi = torch.maximum(x_hi, torch.where(ok, x, -1).transpose(0, 1).reshape(C, -1).amax(1))
        seen = y_hi >= 0
        Hm = int(((y_hi - y_lo + 5) * seen).max().clamp(1, self.h))
        Wm = int(((x_hi - x_lo + 5) * seen).max().clamp(1, self.w))
        y0 = torch.where(seen, (y_lo - 2).clamp(0, self.h - Hm), torch.zeros_like(y_lo))
        x0 = torch.where(seen, (x_lo - 2).clamp(0, self.w - Wm), torch.zeros_like(x_lo))
        hw = Hm * Wm
        out = torch.zeros(N * C * hw + 1, dtype=torch.bool)  # the last cell takes the samples off the window
        offset = (torch.arange(N * C, dtype=torch.int64) * hw).view(N, C, 1)
        for idx, ok in proj:
            ly = (idx // self.w).long() - y0.view(1, C, 1)
            lx = (idx % self.w).long() - x0.view(1, C, 1)
            inwin = ok & (ly >= 0) & (ly < Hm) & (lx >= 0) & (lx < Wm)
            out[torch.where(inwin, ly * Wm + lx + offset, N * C * hw)] = True
        m = self._grow(self._grow(out[:-1].view(N, C, Hm, Wm), erode=False), erode=True)
        rows = (y0.view(C, 1) + torch.arange(Hm).view(1, Hm)).view(C, Hm, 1)
        cols = (x0.view(C, 1) + torch.arange(Wm).view(1, Wm)).view(C, 1, Wm)
        cam = torch.arange(C).view(C, 1, 1)
        free = (~base & self.inside)[cam, rows, cols]  # (C, Hm, Wm): cells the base does not draw
        weight = self._weight_grid[cam, rows, cols] * free
        total = torch.einsum("nchw,chw->nc", m.float(), weight)
        fixed = ((base & self.inside).float() * self._weight_grid).flatten(1).sum(1)  # (C,)
        total = total[:, views].double() + fixed[views].double()
        area = self.area[views]
        return ((area + total) / area.clamp_min(1)).mean(1)

    def unexplained(self, q: torch.Tensor) -> torch.Tensor:
        """(N, C) fraction of each camera's observed silhouette cells that the model at ``q: (N, D)``
        does not cover (NaN for a camera without a silhouette). A limb tracked in a wrong place that
        still lies inside the silhouettes (an arm hidden before the torso) leaves its true image
        unexplained, which no part's support shows."""
        m = self.render(q, list(range(len(self.model.part_names))))
        missed = (self.silhouette[None] & ~m).flatten(2).sum(2).double()
        frac = missed / self.area.clamp_min(1)
        return torch.where(self.has_view[None], frac, torch.full_like(frac, float("nan")))

    def support(self, q: torch.Tensor) -> torch.Tensor:
        """(N, P) fraction of each part's samples that fall inside the observed silhouettes, over the
        cameras that see one (NaN for a part no such camera images)."""
        P, C = len(self.model.part_names), len(self.cameras)
        out = torch.full((q.shape[0], P), float("nan"), dtype=torch.float64)
        sil = self.silhouette.flatten(1)  # (C, h*w)
        with torch.no_grad():
            poses = self.model.link_poses(q, self.root)
        for p in range(P):
            idx, ok = self._project(q, p, poses)
            ok &= self.has_view.view(1, C, 1)
            cam = torch.arange(C).view(1, C, 1).expand_as(idx)
            hit = sil[cam, idx.clamp(0, self.h * self.w - 1).long()] & ok
            n = ok.flatten(1).sum(1)
            frac = hit.flatten(1).sum(1).double() / n.clamp_min(1).double()
            out[:, p] = torch.where(n > 0, frac, out[:, p])
        return out


def _volume_samples(mesh, spacing: float, rng: np.random.Generator, cap: int) -> np.ndarray:
    """Points filling the mesh's volume on a jittered lattice of ``spacing`` (at most ``cap``; the
    surface samples of a mesh that is not closed)."""
    lo, hi = mesh.bounds
    axes = [np.arange(a + 0.5 * spacing, b, spacing) for a, b in zip(lo, hi)]
    if min(len(a) for a in axes) == 0 or not mesh.is_watertight:
        return _sample_surface(mesh, spacing, rng, cap)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    grid = grid + rng.uniform(-0.25, 0.25, grid.shape) * spacing
    inside = grid[mesh.contains(grid)]
    if len(inside) < 8:
        return _sample_surface(mesh, spacing, rng, cap)
    return inside[rng.permutation(len(inside))[:cap]]


def _largest_part_box(hull: torch.Tensor, lo: torch.Tensor, voxel: float) -> tuple[torch.Tensor, torch.Tensor]:
    """World box (lo, hi) of the largest 26-connected part of a voxel grid (the whole grid when empty)."""
    from scipy import ndimage

    grid = hull.numpy()
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return lo.clone(), lo + torch.tensor(grid.shape, dtype=torch.float64) * voxel
    big = 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    idx = torch.as_tensor(np.argwhere(labels == big), dtype=torch.float64)
    return lo + idx.amin(0) * voxel, lo + (idx.amax(0) + 1) * voxel


class HullScorer:
    """Scores many poses at once against the visual hull of the observed silhouettes.

    The hull is carved on a voxel grid around the model's reach: a voxel is *in* when every camera
    that images it sees silhouette there and at least two do. A pose's parts are volume samples;
    its score is ``(|H| + sum over the distinct voxels its samples occupy of w) / |H|`` with
    ``w = -1`` for a hull voxel (one explained), 0 for one a :class:`Backdrop` already explains and
    ``1 + distance to the hull / 2 voxels`` (at most 6) outside. In three dimensions a limb cannot
    hide inside another part's silhouettes, as it can in every single view, and each candidate costs
    a few hundred look-ups rather than a few thousand projections.

    Args:
        model, cameras, root, silhouettes: as for :class:`SilhouetteScorer`.
        voxel: the voxel size, metres.
        seed: seeds the volume samples.
        coarse: build ``.coarse``, the same scorer at twice the voxel size (eight times fewer samples),
            for the search's first rounds; else ``.coarse`` is this scorer.
    """

    def __init__(self, model, cameras, root, silhouettes, *, voxel: float = 0.02, seed: int = 0,
                 coarse: bool = True) -> None:
        from scipy import ndimage

        self.model = model
        self.coarse = (HullScorer(model, cameras, root, silhouettes, voxel=2 * voxel, seed=seed, coarse=False)
                       if coarse else self)
        #: population factor: a hull candidate costs a fraction of a silhouette one
        self.budget = 4
        self.cameras = cameras.to(device=model.device, dtype=model.dtype)
        self.root = torch.as_tensor(root).to(device=model.device, dtype=model.dtype)
        reach = _reach(model)
        centre = self.root[:3, 3].detach().cpu().double()
        sils = [None if c >= len(silhouettes) or silhouettes[c] is None else torch.as_tensor(silhouettes[c]).bool()
                for c in range(len(self.cameras))]
        cams = self.cameras.to(dtype=torch.float32, device="cpu")
        # coarse carvings find the box the subject occupies, each in the box of the one before at half
        # its step (conservative but the last: a voxel stays if its bounding sphere may touch every
        # silhouette, so that a thin limb is not carved away), and the fine carving fills only that box
        anchor, fine = centre - reach, 4 * voxel
        n_fine = int(math.ceil(2 * reach / fine))
        a, b = torch.zeros(3, dtype=torch.long), torch.full((3,), n_fine, dtype=torch.long)  # box, in fine steps
        k = 2 ** max(0, math.ceil(math.log2(2 * reach / 24 / fine)))  # the first level's step, in fine steps
        dists = [None if s is None else torch.as_tensor(ndimage.distance_transform_edt(~s.numpy()), dtype=torch.float32)
                 for s in sils]  # fmt: skip
        lo, hi = anchor, anchor + n_fine * fine
        while True:
            a = torch.div(a, k, rounding_mode="floor") * k  # each level's lattice: anchor + multiples of its step
            shape = tuple(int(v) for v in torch.div(b - a + k - 1, k, rounding_mode="floor").clamp_min(1))
            # conservative but the last level: plain centres at the fine step, as the fine carving
            inside, _ = _carve(cams, sils, anchor + a * fine, k * fine, shape, dists=None if k == 1 else dists)
            idx = torch.nonzero(inside.reshape(shape))
            if not len(idx):
                break
            a, b = a + (idx.amin(0) - 1) * k, a + (idx.amax(0) + 2) * k
            if k == 1:
                lo, hi = anchor + a * fine, anchor + b * fine
                break
            k //= 2
        self.lo, self.voxel = lo, float(voxel)
        self.shape = tuple(int(math.ceil(float(hi[i] - lo[i]) / voxel)) for i in range(3))
        self._lo32, self._shape32 = lo.float(), torch.tensor(self.shape, dtype=torch.int32)
        inside, seen = _carve(cams, sils, lo, voxel, self.shape)
        hull = inside.reshape(self.shape)
        self.hull = hull.flatten()
        self.size = float(self.hull.sum())
        #: world box ``(lo, hi)`` of the hull's largest 26-connected part, the subject's: where other
        #: silhouettes coincide (a bystander or a ghost seen by some cameras) the hull has smaller parts
        self.body = _largest_part_box(hull, lo, float(voxel))
        dist = ndimage.distance_transform_edt(~hull.numpy())
        outside = torch.as_tensor(1.0 + np.minimum(dist, _HULL_FAR) / 2.0, dtype=torch.float32).flatten()
        self._weight = torch.where(self.hull, -1.0, outside)
        # the last slot: samples off the grid, which lies around the hull: outside it, at the full cost
        self._weight = torch.cat([self._weight, torch.full((1,), 1.0 + _HULL_FAR / 2.0)])
        self.points = [
            torch.as_tensor(_cached("volume", model.part_meshes[n], voxel, seed, 4000), dtype=model.dtype,
                            device=model.device)
            for n in model.part_names
        ]
        self.part_link = model.part_link.tolist()
        self._points_t = [p.detach().float().cpu().t().contiguous() for p in self.points]  # (3, M) per part
        self._first: torch.Tensor | None = None  # score()'s grid of first samples, _NO_SAMPLE between calls

    def _voxels(self, q: torch.Tensor, parts: list[int]) -> torch.Tensor:
        """(N, M) flat voxel index of the samples of ``parts`` at ``q: (N, D)`` (the extra slot off the grid).

        Each coordinate of the samples is one matrix product straight into voxel units (an (N, M)
        plane, contiguous), not an (N, M, 3) array: the CPU's elementwise kernels vectorise over long
        rows, not over a last axis of 3.
        """
        nx, ny, nz = self.shape
        with torch.no_grad():
            T = self.model.link_poses(q, self.root).detach().float().cpu()
            inv = 1.0 / self.voxel
            R = T[..., :3, :3] * inv  # (N, L, 3, 3): world axes in voxels
            off = (T[..., :3, 3] - self._lo32) * inv  # (N, L, 3): link origins in voxel coordinates
            out = []
            for p in parts:
                link, pts = self.part_link[p], self._points_t[p]
                f = [torch.addmm(off[:, link, i:i + 1], R[:, link, i, :], pts).floor_() for i in range(3)]
                ok = (f[0] >= 0) & (f[0] < nx) & (f[1] >= 0) & (f[1] < ny) & (f[2] >= 0) & (f[2] < nz)
                flat = f[0].mul_(ny).add_(f[1]).mul_(nz).add_(f[2])  # exact: integers below 2^24
                out.append(torch.where(ok, flat, float(nx * ny * nz)))
        return torch.cat(out, 1).to(torch.int32)

    def render(self, q: torch.Tensor, parts: list[int], base=None) -> torch.Tensor:
        """(N, V + 1) bool occupancy of the voxels by ``parts`` at ``q: (N, D)``."""
        idx = self._voxels(q, parts).long()
        out = torch.zeros(q.shape[0], len(self._weight), dtype=torch.bool)
        out.scatter_(1, idx, True)
        return out

    def score(self, q: torch.Tensor, parts: list[int] | None = None, base=None, chunk: int = 512) -> torch.Tensor:
        """(N,) scores of poses ``q: (N, D)``, drawing ``parts`` (default all) over ``base`` (a
        :class:`Backdrop`); lower is better, 0 fills the hull exactly."""
        parts = list(range(len(self.model.part_names))) if parts is None else parts
        w = self._weight
        if isinstance(base, Backdrop):
            base = base.mask(self)
        if base is not None:
            w = torch.where(base & torch.cat([self.hull, torch.zeros(1, dtype=torch.bool)]), torch.zeros(()), w)
        # each voxel counted once (but the samples off the grid, each at the full cost of the outside): the
        # first sample in it, found on a grid of a few candidates' voxels that
        # holds the lowest sample index of each (kept between calls, a fresh one costs its page faults, and
        # only the cells written are reset), so the cost grows with the samples, not with the voxels
        w = w.double()
        rows = max(1, min(chunk, 2_000_000 // len(w)))
        if self._first is None or self._first.shape != (rows, len(w)):
            self._first = torch.full((rows, len(w)), _NO_SAMPLE, dtype=torch.int32)
        out = []
        off_grid = len(w) - 1
        for i in range(0, q.shape[0], chunk):
            idx = self._voxels(q[i:i + chunk], parts).long()
            order = torch.arange(idx.shape[1], dtype=torch.int32).expand(min(rows, len(idx)), -1)
            for j in range(0, len(idx), rows):
                part = idx[j:j + rows]
                seen = order[: len(part)]
                grid = self._first[: len(part)].scatter_reduce_(1, part, seen, "amin")
                # each sample off the grid counts: they fill voxels of their own outside the box
                first = (grid.gather(1, part) == seen) | (part == off_grid)
                out.append((w[part] * first).sum(1))
                grid.scatter_(1, part, _NO_SAMPLE)
        base_explained = 0.0 if base is None else float((base[:-1] & self.hull).sum())
        total = torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)
        return (self.size - base_explained + total) / max(self.size, 1.0)


_HULL_FAR = 10.0  # voxels: beyond this distance from the hull a sample costs no more (1 + 10 / 2)
_NO_SAMPLE = 2**31 - 1  # a voxel of HullScorer's grid that no sample has reached


def _carve(cams, sils, lo: torch.Tensor, step: float, shape, dists=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Carve the voxel centres ``lo + (i + 1/2) step`` of a grid of ``shape``: (V,) whether no camera
    sees the voxel outside its silhouette and at least two see it, and (V,) how many see it.

    With ``dists`` (per camera, each pixel's distance to the silhouette), a voxel counts as inside a
    silhouette when its bounding sphere's image (with a margin) may reach it: conservative, for
    coarse grids."""
    axes = [lo[i] + (torch.arange(shape[i], dtype=torch.float64) + 0.5) * step for i in range(3)]
    X = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()
    seen = torch.zeros(len(X), dtype=torch.int32)
    inside = torch.ones(len(X), dtype=torch.bool)
    for c, sil in enumerate(sils):
        if sil is None or not bool(sil.any()):
            continue
        H, W = sil.shape
        cam = cams.subset([c])
        uv, depth, valid = cam.project(X, return_depth=True, return_valid=True)
        px = uv[0].round().long()
        ok = valid[0] & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
        hit = torch.zeros(len(X), dtype=torch.bool)
        if dists is None:
            hit[ok] = sil[px[ok, 1], px[ok, 0]]
        else:
            f = float(cam.K[0, :2, :2].abs().max())
            reach_px = 1.3 * f * (0.87 * step) / depth[0, ok].clamp_min(1e-3) + 1.0
            hit[ok] = dists[c][px[ok, 1], px[ok, 0]] <= reach_px
        seen += ok.int()
        inside &= hit | ~ok
    return inside & (seen >= 2), seen


def _reach(model) -> float:
    """An upper bound on how far any part of the model gets from its root: the joint offsets along
    the longest chain plus the farthest mesh vertex from its link's origin (prismatic travel added)."""
    parent = model.parent_index.tolist()
    offset = model._origin_t.detach().cpu().double().norm(dim=-1).tolist()
    span = 0.0
    for j in range(model.n_dof):
        if not bool(model._dof_rev[j]):
            lo, hi = float(model.lower[j]), float(model.upper[j])
            span += max(abs(lo), abs(hi)) if math.isfinite(lo) and math.isfinite(hi) else 1.0
    best = 0.0
    for p, name in enumerate(model.part_names):
        lk = int(model.part_link[p])
        d, a = 0.0, lk
        while a >= 0:
            d += offset[a]
            a = parent[a]
        v = np.asarray(model.part_meshes[name].vertices)
        best = max(best, d + float(np.linalg.norm(v, axis=1).max()))
    return 1.05 * best + span


class Backdrop:
    """The parts held still while others are searched: ``parts`` drawn at ``q`` (D,), rendered once
    per scorer grid on first use."""

    def __init__(self, q: torch.Tensor, parts: list[int]) -> None:
        self.q, self.parts = q, list(parts)
        self._masks: dict[int, torch.Tensor | None] = {}

    def mask(self, scorer: SilhouetteScorer) -> torch.Tensor | None:
        key = id(scorer)
        if key not in self._masks:
            m = scorer.model
            self._masks[key] = scorer.render(self.q[None].to(device=m.device, dtype=m.dtype), self.parts)[0] \
                if self.parts else None
        return self._masks[key]


