"""The batched fit of shape and poses to the observed outlines of many frames.

Unknowns: the shape parameters of every part (:mod:`torchtrack.acquire.shape`; tied lengths
share one value, parts that cannot be estimated keep the template's) and the joint values
``q: (T, D)`` of the T frames used, the frames in the batch dimension. The residual of a
model outline point is the observed silhouette's *signed distance* to its outline (pixels,
negative inside) sampled, bilinearly, at the point's projection: zero where the model's
predicted outline lies on the observed one, and with a gradient towards it from anywhere.

The model's outline points are its surface nodes on their part's occluding contour that lie
on the silhouette outline of the whole model (:func:`torchtrack.appearance.synthesize_appearance`,
which resolves occlusion between parts), each moved to the exact rim of its local
cross-section (centre ``x - rho n``, rim ``centre + rho n_perp`` with ``n_perp`` the normal
made orthogonal to the viewing ray; on a limb's side the ray's component along the part's axis
is left out, so that the rim stays on the node's cross-section). Which nodes they are is decided without gradient, at
the current estimate, before each of a few rounds of :class:`torch.optim.LBFGS`; within a
round the residuals are differentiable in the shape (through the part maps, the joint
origins and the forward kinematics written here) and in the poses.

In the last round a silhouette term joins the outlines (``silhouette_weight > 0``): the soft
silhouette of the shaped model (:func:`torchtrack.raster.soft.soft_coverage`, the differentiable
soft rasteriser) against the observed silhouettes, on a coarse grid and a few of the frames. The
outline residuals pull only where a model outline point lies; the soft silhouette's gradient
reaches every part whose projected area disagrees, a hidden neck or a limb seen end-on included.
Its disagreement ``sum over cells (c - o)^2 * cell^3 / perimeter`` (cells of ``cell`` pixels,
the observed outline's length in pixels) is about ``delta^2`` for an outline ``delta`` pixels
off, so that half of it weighs like the outline's Huber loss below ``huber_px``.

The cost is ``mean huber(r) + silhouette_weight * silhouette + prior``, the prior a weak pull of the
shape towards the template, a steep penalty on scale factors beyond ``exp(+-0.4)`` and one outside the
joint limits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.acquire.shape import N_SHAPE, ShapeSpace, deform_normals, deform_points, girth, joint_origins

__all__ = [
    "FitSettings",
    "FitResult",
    "Kinematics",
    "signed_outline_distance",
    "sample_map",
    "fit_shape",
]


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit_shape`.

    Attributes:
        rounds: outline selections, each followed by an L-BFGS run.
        iterations: L-BFGS iterations per round.
        huber_px: the Huber loss is quadratic below this residual (pixels).
        gate_px: outline points farther than this from the observed outline are left out of a round ...
        min_gate_px: ... and, once the fit is close, those farther than six times the median residual, but
            not less than this.
        contour_cos: nodes with ``|n . ray|`` below this are occluding-contour candidates.
        prior: weight of ``sum theta^2`` (pulls unobserved shape towards the template).
        min_points: a part needs this many outline points over all frames ...
        min_cameras: ... seen in this many cameras, or a part below it that has them
            (:attr:`~torchtrack.acquire.shape.ShapeSpace.carries`), else its shape stays the template's.
        silhouette_weight: weight of the soft-silhouette term in the last round (0: outlines only).
        silhouette_frames: how many of the frames (evenly spread) the silhouette term draws.
        silhouette_cells: the silhouette grid's longer side, cells.
        fit_shape: estimate the shape (False: poses only; a reference for tests).
    """

    rounds: int = 4
    iterations: int = 30
    huber_px: float = 1.5
    gate_px: float = 25.0
    min_gate_px: float = 2.0
    contour_cos: float = 0.3
    prior: float = 0.02
    min_points: int = 60
    min_cameras: int = 2
    silhouette_weight: float = 0.0
    silhouette_frames: int = 4
    silhouette_cells: int = 160
    fit_shape: bool = True


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit_shape` found.

    Attributes:
        theta: (P, 4) shape parameters (log scales).
        q: (T, D) joint values of the frames.
        estimated: (P,) bool, the parts whose shape was fitted.
        residual_px: (C,) mean absolute outline residual per camera at the end (pixels).
        points: (P,) outline points per part at the end.
        cost: the final cost.
    """

    theta: torch.Tensor
    q: torch.Tensor
    estimated: torch.Tensor
    residual_px: torch.Tensor
    points: torch.Tensor
    cost: float


class Kinematics:
    """Forward kinematics with the joint origins as an input (differentiable in them and in ``q``).

    The links are visited level by level through the tree (one batched step per depth).

    Args:
        model: a :class:`~torchtrack.model.BodyModel` (its tree, origin rotations, axes and joint types).
    """

    def __init__(self, model) -> None:
        from torchtrack.model.urdf import rpy_matrix

        names = list(model.link_names)
        index = {n: i for i, n in enumerate(names)}
        dof = {n: i for i, n in enumerate(model.joint_names)}
        L = len(names)
        parent = np.full(L, -1)
        rot = np.tile(np.eye(3), (L, 1, 1))
        axis = np.zeros((L, 3))
        link_dof = np.zeros(L, dtype=np.int64)
        rev, pris = np.zeros(L), np.zeros(L)
        for j in model.description.joints:
            c = index[j.child]
            parent[c] = index[j.parent]
            rot[c] = rpy_matrix(j.origin.rpy)
            axis[c] = j.axis
            if not j.is_fixed:
                link_dof[c] = dof[j.name]
                rev[c], pris[c] = float(j.is_revolute), float(j.is_prismatic)
        depth = np.zeros(L, dtype=np.int64)
        for c in range(L):
            a = c
            while parent[a] >= 0:
                a, depth[c] = parent[a], depth[c] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]
        order = np.concatenate(self.levels)
        pos = np.empty(L, dtype=np.int64)
        pos[order] = np.arange(L)
        self.parent_pos = [pos[parent[lv]] for lv in self.levels]
        self.perm = torch.as_tensor(pos)
        K = np.array([[[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]] for x in axis]).reshape(L, 3, 3)
        self.rot, self.K, self.K2 = (torch.as_tensor(v) for v in (rot, K, K @ K))
        self.rot_axis = torch.as_tensor(np.einsum("lij,lj->li", rot, axis))
        self.link_dof = torch.as_tensor(link_dof)
        self.rev, self.pris = torch.as_tensor(rev), torch.as_tensor(pris)

    def __call__(self, q: torch.Tensor, origins: torch.Tensor, root: torch.Tensor):
        """World link poses.

        Args:
            q: (B, D) joint values.
            origins: (L, 3) joint origins (the child link's origin in its parent's frame).
            root: (4, 4) world pose of the root link.

        Returns:
            ``R: (B, L, 3, 3)``, ``t: (B, L, 3)`` in ``link_names`` order.
        """
        B, dt = q.shape[0], q.dtype
        ql = q[:, self.link_dof] if q.shape[1] else q.new_zeros(B, len(self.link_dof))
        th = (ql * self.rev.to(dt))[..., None, None]
        Rj = torch.eye(3, dtype=dt) + torch.sin(th) * self.K.to(dt) + (1.0 - torch.cos(th)) * self.K2.to(dt)
        R_local = self.rot.to(dt) @ Rj  # (B, L, 3, 3)
        t_local = origins.to(dt) + self.rot_axis.to(dt) * (ql * self.pris.to(dt))[..., None]
        R = root[:3, :3].to(dt).expand(B, 1, 3, 3)
        t = root[:3, 3].to(dt).expand(B, 1, 3)
        for lv, pp in zip(self.levels[1:], self.parent_pos[1:]):
            Rp, tp = R[:, pp], t[:, pp]
            R = torch.cat([R, Rp @ R_local[:, lv]], 1)
            t = torch.cat([t, (Rp @ t_local[:, lv, :, None])[..., 0] + tp], 1)
        return R[:, self.perm], t[:, self.perm]


def signed_outline_distance(mask: np.ndarray, margin: int | None = 64) -> np.ndarray:
    """Signed distance (pixels) of every pixel centre to the outline of a binary silhouette.

    Negative inside, positive outside; the outline between an inside and an outside pixel
    centre lies half-way, where the bilinear interpolation of the map crosses zero.

    Args:
        mask: (H, W) bool.
        margin: the distances are computed in the silhouette's bounding box grown by this many
            pixels; beyond it the map is ``+inf`` (``None``: everywhere).

    Returns:
        (H, W) float32; ``+inf`` everywhere for an empty silhouette.
    """
    from scipy.ndimage import distance_transform_edt

    m = np.asarray(mask, dtype=bool)
    out = np.full(m.shape, np.inf, dtype=np.float32)
    if not m.any():
        return out
    if m.all():
        return np.full(m.shape, -np.inf, dtype=np.float32)
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    H, W = m.shape
    if margin is None:
        y0, y1, x0, x1 = 0, H, 0, W
    else:
        y0, y1 = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, H)
        x0, x1 = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, W)
    sub = m[y0:y1, x0:x1]
    inside = distance_transform_edt(sub) - 0.5
    # outside distances: the crop's border rows may be foreground (the image edge cuts the subject);
    # pixels beyond the image are unknown, so only true background counts as outside
    outside = distance_transform_edt(~sub) - 0.5 if (~sub).any() else np.full(sub.shape, np.inf)
    out[y0:y1, x0:x1] = np.where(sub, -inside, outside)
    return out


def sample_map(maps: torch.Tensor, image: torch.Tensor, uv: torch.Tensor):
    """Bilinear samples of per-image maps at pixel positions.

    Args:
        maps: (I, H, W).
        image: (K,) index into the first axis.
        uv: (K, 2) pixel coordinates (pixel centres at integers).

    Returns:
        ``values: (K,)`` (differentiable in ``uv``) and ``inside: (K,)`` bool (all four neighbours in the image).
    """
    _, H, W = maps.shape
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = torch.floor(u.detach()), torch.floor(v.detach())
    inside = (u0 >= 0) & (v0 >= 0) & (u0 <= W - 2) & (v0 <= H - 2)
    x0 = u0.clamp(0, W - 2).long()
    y0 = v0.clamp(0, H - 2).long()
    fu, fv = (u - x0.to(u)).clamp(0, 1), (v - y0.to(v)).clamp(0, 1)
    flat = maps.reshape(-1)
    base = image * (H * W) + y0 * W + x0
    m00, m01 = flat[base].to(u), flat[base + 1].to(u)
    m10, m11 = flat[base + W].to(u), flat[base + W + 1].to(u)
    val = (1 - fv) * ((1 - fu) * m00 + fu * m01) + fv * ((1 - fu) * m10 + fu * m11)
    ok = inside & torch.isfinite(val.detach())
    return torch.where(ok, val, torch.zeros_like(val)), ok


def _huber(r: torch.Tensor, k: float) -> torch.Tensor:
    a = r.abs()
    return torch.where(a < k, 0.5 * r * r, k * (a - 0.5 * k))


def _lbfgs(params: list[torch.Tensor], objective, iterations: int) -> float:
    """Minimise ``objective(*params)`` with L-BFGS (strong Wolfe line search); returns the last cost."""
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe",
        tolerance_grad=1e-9, tolerance_change=1e-12,
    )

    def closure():
        opt.zero_grad()
        loss = objective(*params)
        loss.backward()
        return loss

    return float(opt.step(closure).detach())


class _ShapedModel:
    """The template posed with a given shape, as :func:`~torchtrack.appearance.synthesize_appearance` reads a model."""

    def __init__(self, kin, space, nodes, normals, node_part, node_link, part_names, theta, origins):
        self._kin, self._origins = kin, origins
        self.node_part, self.part_names = node_part, part_names
        self._node_link = node_link
        self._x = deform_points(space, theta, node_part, nodes)
        self._n = deform_normals(space, theta, node_part, nodes, normals)

    def link_poses(self, q, root=None):
        R, t = self._kin(q, self._origins, root)
        top = torch.cat([R, t[..., None]], -1)
        bottom = torch.zeros_like(top[..., :1, :])
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], -2)

    def nodes_and_jacobian(self, q, root=None):
        R, t = self._kin(q, self._origins, root)
        Rn, tn = R[:, self._node_link], t[:, self._node_link]
        x = (Rn @ self._x[None, :, :, None])[..., 0] + tn
        n = (Rn @ self._n[None, :, :, None])[..., 0]
        return x, n, x.new_zeros(*x.shape, 0)


class _SilhouetteTerm:
    """The soft silhouettes of the shaped model against the observed ones, on a few frames (module docstring).

    Args:
        model, space, cameras, root, sdt: as :func:`fit_shape` takes them.
        frames: (F,) the frames drawn (indices into ``sdt``).
        settings: the :class:`FitSettings`.
    """

    def __init__(self, model, space, cameras, root, sdt, frames, settings: FitSettings) -> None:
        from torchtrack.raster.meshes import part_meshes_tensors
        from torchtrack.search.refine import silhouette_targets

        self.space, self.cameras, self.root, self.frames = space, cameras, root, frames
        sizes = cameras.sizes
        self.scale = min(1.0, float(settings.silhouette_cells) / float(sizes.max()))
        targets, has, perimeter = [], [], []
        for t in frames.tolist():
            inside = [sdt[t, c, : int(h), : int(w)] < 0 for c, (w, h) in enumerate(sizes.tolist())]
            tg, hv = silhouette_targets(inside, sizes, self.scale)
            targets.append(tg)
            has.append(hv)
            # the observed outline's length: inside pixels next to an outside one (sdt -1/2)
            perimeter.append(torch.stack([((m_sdt < 0) & (m_sdt > -1)).sum() for m_sdt in sdt[t]]).double())
        self.target = torch.stack(targets).double()  # (F, C, Hs, Ws)
        self.has = torch.stack(has)
        self.perimeter = torch.stack(perimeter).clamp_min(1.0)
        meshes = part_meshes_tensors(model, 600)
        self.verts, self.vert_link = meshes.verts.double(), meshes.vert_link
        self.vert_part = torch.as_tensor(space.link_part, dtype=torch.long)[meshes.vert_link]
        self.faces, self.face_part, self.n_parts = meshes.faces, meshes.face_part, meshes.n_parts
        self.sigma_px = 0.5 / self.scale  # half a cell: no aliasing, and narrow boxes

    def __call__(self, kin, theta: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """The mean disagreement over the frames and the cameras that see a silhouette."""
        from torchtrack.raster.soft import soft_coverage

        if not bool(self.has.any()):
            return theta.new_zeros(())
        R, t = kin(q[self.frames], joint_origins(self.space, theta), self.root)
        xl = deform_points(self.space, theta, self.vert_part, self.verts)
        xw = (R[:, self.vert_link] @ xl[None, :, :, None])[..., 0] + t[:, self.vert_link]
        cov = soft_coverage(self.cameras.world_to_camera(xw), self.faces, self.face_part, self.cameras,
                            n_parts=self.n_parts, sigma_px=self.sigma_px, raster_scale=self.scale, cutoff=4.0)
        cell = 1.0 / self.scale
        d = ((cov - self.target) ** 2).flatten(2).sum(-1) * cell**3 / self.perimeter  # (F, C)
        return (d * self.has).sum() / self.has.sum()


def fit_shape(
    model,
    space: ShapeSpace,
    cameras,
    root: torch.Tensor,
    sdt: torch.Tensor,
    q0: torch.Tensor,
    theta0: torch.Tensor | None = None,
    settings: FitSettings | None = None,
    *,
    hold_q: bool = False,
    frame_weight: torch.Tensor | None = None,
) -> FitResult:
    """Fit the shape and the poses of T frames to their observed outlines.

    Args:
        model: the template :class:`~torchtrack.model.BodyModel` (float64).
        space: its :class:`~torchtrack.acquire.shape.ShapeSpace`.
        cameras: the C cameras (float64).
        root: (4, 4) world pose of the model's root.
        sdt: (T, C, H, W) signed distance to each observed outline (:func:`signed_outline_distance`;
            infinite where a camera saw no silhouette).
        q0: (T, D) starting poses.
        theta0: (P, 4) starting shape (default: the template, zeros).
        settings: :class:`FitSettings` (default: its defaults).
        hold_q: keep the poses at ``q0`` (a shape-only refit).
        frame_weight: (T,) weights of the frames' residuals (default ones).

    Returns:
        The :class:`FitResult`.
    """
    from torchtrack.appearance import OccluderPoints, synthesize_appearance

    settings = FitSettings() if settings is None else settings
    dt = torch.float64
    T, C = sdt.shape[:2]
    P = space.n_parts
    kin = Kinematics(model)
    root = torch.as_tensor(root, dtype=dt)
    nodes, normals = model.nodes_local.to(dt), model.normals_local.to(dt)
    node_part, node_link = model.node_part, model.node_link
    rho = model.node_radius.to(dt)
    occ = OccluderPoints.from_model(model, max_per_part=1500)
    occ_part = torch.as_tensor(space.link_part, dtype=torch.long)[occ.link]
    maps = sdt.reshape(T * C, *sdt.shape[2:])
    w_frame = torch.ones(T, dtype=dt) if frame_weight is None else frame_weight.to(dt)

    group = torch.as_tensor(space.length_group, dtype=torch.long)
    theta_init = torch.zeros(P, N_SHAPE, dtype=dt) if theta0 is None else theta0.detach().to(dt).clone()
    # free parameters: one length per group, three girths per part
    length_free = theta_init[:, 0].clone()  # a group's value sits at its first part
    girth_free = theta_init[:, 1:].clone()
    q = q0.detach().to(dt).clone()
    estimated = torch.ones(P, dtype=torch.bool)
    lo, hi = model.lower.to(dt), model.upper.to(dt)
    lo = torch.where(torch.isfinite(lo), lo, torch.full_like(lo, -1e3))
    hi = torch.where(torch.isfinite(hi), hi, torch.full_like(hi, 1e3))

    def assemble(lf, gf):
        theta = torch.cat([lf[group][:, None], gf], 1)
        return theta * estimated[:, None].to(dt) + theta_init * (~estimated)[:, None].to(dt)

    def select(theta, q):
        """Outline nodes at the current estimate: (frame, camera, node) indices and rim offsets."""
        with torch.no_grad():
            origins = joint_origins(space, theta)
            shaped = _ShapedModel(kin, space, nodes, normals, node_part, node_link, space.part_names, theta, origins)
            R, t = kin(q, origins, root)
            pts = deform_points(space, theta, occ_part, occ.points.to(dt))
            occluders = dataclasses.replace(occ, points=pts)
            app = synthesize_appearance(shaped, cameras, q, root, occluders=occluders, contour_cos=settings.contour_cos)
            ti, ci, ni = app.contour.nonzero(as_tuple=True)
            order = torch.argsort(ci, stable=True)  # grouped by camera
            ti, ci, ni = ti[order], ci[order], ni[order]
            x, n = app.x[ti, ni], app.n[ti, ni]
            ray = x - cameras.centres.to(dt)[ci]
            ray = ray / ray.norm(dim=-1, keepdim=True)
            # on a limb's side the rim lies on the node's cross-section, the circle about the part's axis:
            # the ray counts only across the axis there; on a rounded end the rim is the sphere's
            u = torch.as_tensor(space.axis, dtype=dt)[node_part[ni]]
            u_w = (R[ti, node_link[ni]] @ u[..., None])[..., 0]
            side = (n * u_w).sum(-1, keepdim=True).abs() < 0.5
            ray_p = ray - (ray * u_w).sum(-1, keepdim=True) * u_w
            ray_p = torch.where(side, ray_p / ray_p.norm(dim=-1, keepdim=True).clamp_min(1e-9), ray)
            n_perp = n - (n * ray_p).sum(-1, keepdim=True) * ray_p
            n_perp = n_perp / n_perp.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            tt = (nodes[ni] * u).sum(-1) / torch.as_tensor(space.length, dtype=dt)[node_part[ni]]
            r_loc = rho[ni] * girth(theta[node_part[ni]], tt)
            delta = r_loc[:, None] * (n_perp - n)
        return ti, ci, ni, delta

    single = [cameras.subset([c]) for c in range(C)]

    def residuals(theta, q, ti, ci, ni, delta):
        """Residuals of the outline points (sorted by camera): every node is posed in every frame, then gathered."""
        origins = joint_origins(space, theta)
        R, t = kin(q, origins, root)
        xl = deform_points(space, theta, node_part, nodes)  # (N, 3)
        xw = (R[:, node_link] @ xl[None, :, :, None])[..., 0] + t[:, node_link]  # (T, N, 3)
        x = xw.reshape(-1, 3)[ti * xw.shape[1] + ni] + delta
        uv, first = [], 0
        for c, n in enumerate(torch.bincount(ci, minlength=C).tolist()):
            uv.append(single[c].project(x[first : first + n])[0] if n else x.new_zeros(0, 2))
            first += n
        return sample_map(maps, ti * C + ci, torch.cat(uv))

    silhouette = None
    if settings.silhouette_weight > 0 and settings.silhouette_frames > 0 and settings.fit_shape:
        used = torch.nonzero(w_frame > 0).flatten()
        pick = torch.linspace(0, len(used) - 1, min(settings.silhouette_frames, len(used))).round().long()
        silhouette = _SilhouetteTerm(model, space, cameras, root, sdt, used[pick], settings) if len(used) else None

    cost = math.nan
    r_val = torch.zeros(0, dtype=dt)
    keep_idx = (torch.zeros(0, dtype=torch.long),) * 3 + (torch.zeros(0, 3, dtype=dt),)
    for rnd in range(max(1, settings.rounds)):
        theta = assemble(length_free, girth_free)
        ti, ci, ni, delta = select(theta, q)
        with torch.no_grad():
            r, ok = residuals(theta, q, ti, ci, ni, delta)
            # the gate follows the fit: wide at the start, then a few times the median residual, which
            # drops the nodes taken for outline points that are not on it (where parts meet)
            med = float(r[ok].abs().median()) if ok.any() else settings.gate_px
            gate = min(settings.gate_px, max(settings.min_gate_px, 6.0 * med))
            keep = ok & (r.abs() < gate)
        ti, ci, ni, delta = ti[keep], ci[keep], ni[keep], delta[keep]
        if rnd == 0 and settings.fit_shape:
            part = node_part[ni]
            counts = torch.bincount(part, minlength=P)
            cams = torch.zeros(P, C, dtype=torch.bool)
            cams[part, ci] = True
            seen = (counts >= settings.min_points) & (cams.sum(1) >= settings.min_cameras)
            # a hidden part whose children are seen is observed through their joint origins
            through = torch.tensor([bool(seen[list(c)].any()) if c else False for c in space.carries], dtype=torch.bool)
            estimated = seen | through
        keep_idx = (ti, ci, ni, delta)
        lf, gf, qv = length_free.clone(), girth_free.clone(), q.clone()
        free = [x for x, on in ((lf, settings.fit_shape), (gf, settings.fit_shape), (qv, not hold_q)) if on]
        if not free or len(ti) == 0 or settings.iterations < 1:
            break
        for x in free:
            x.requires_grad_(True)
        sel = (ti, ci, ni, delta, w_frame[ti], float(w_frame[ti].sum()) or 1.0)
        soft = silhouette if rnd == max(1, settings.rounds) - 1 else None

        def objective(*_, sel=sel, lf=lf, gf=gf, qv=qv, soft=soft):
            ti, ci, ni, delta, weight, wsum = sel
            th = assemble(lf, gf)
            r, ok = residuals(th, qv, ti, ci, ni, delta)
            loss = (weight * _huber(r, settings.huber_px) * ok.to(dt)).sum() / wsum
            if soft is not None:
                loss = loss + settings.silhouette_weight * soft(kin, th, qv)
            loss = loss + settings.prior * (th * th).sum() + 1e3 * (torch.relu(th.abs() - 0.4) ** 2).sum()
            return loss + 1e3 * (torch.relu(qv - hi) ** 2 + torch.relu(lo - qv) ** 2).sum()

        cost = _lbfgs(free, objective, settings.iterations)
        length_free, girth_free, q = lf.detach(), gf.detach(), qv.detach()

    theta = assemble(length_free, girth_free).detach()
    ti, ci, ni, delta = keep_idx
    with torch.no_grad():
        r_val, ok = residuals(theta, q, ti, ci, ni, delta)
    a = r_val.abs() * ok
    per_cam = torch.zeros(C, dtype=dt).index_add(0, ci, a) / torch.bincount(ci[ok], minlength=C).clamp_min(1)
    points = torch.bincount(node_part[ni], minlength=P)
    return FitResult(theta=theta, q=q, estimated=estimated, residual_px=per_cam, points=points, cost=cost)
