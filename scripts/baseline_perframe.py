"""The naive per-frame baseline: joint angles fitted by L-BFGS to silhouette distance transforms
and an outline chamfer, with no filter, no contour model and no camera selection.

For every frame and camera the silhouette comes from background subtraction (or from the
session's precomputed masks, as the tracker does), and two distance transforms are taken with
:func:`scipy.ndimage.distance_transform_edt`: the distance to the silhouette (0 inside) and the
distance to its outline. The outline is the pixel-crack boundary of the silhouette (the points
half-way between a foreground pixel and a background 4-neighbour), rasterised on a grid of half
pixels, so that neither transform is biased by half a pixel towards the inside.

The loss of the joint values ``q`` sums, over the cameras, three robustified means (pixels):

* silhouette: the silhouette distance sampled (bilinearly, ``grid_sample``) at every projected
  surface node in front of the camera and on the image: every body point must image inside the
  silhouette;
* outline: the outline distance sampled at the projected nodes of the model's occluding contour,
  weighted by ``exp(-(n . r)^2 / (2 s^2))`` (``n`` the node normal, ``r`` the unit viewing ray);
* reverse chamfer: every image outline point to its nearest projected contour node
  (``|n . r| < contour_cos``), so the model cannot shrink away from the outline.

The occluding-contour nodes are those on the model's own image outline: a node that another
part hides, or whose outward side another part covers, lies on an internal edge that no
silhouette outline shows, and would pull the model towards the wrong outline. They are found by
ray casting the posed part meshes (trimesh) before each L-BFGS run.

Each frame starts from the previous frame's solution (frame 0 from the session's ``[initial]``
pose) and runs :class:`torch.optim.LBFGS` with a strong-Wolfe line search for a fixed budget of
iterations, coarse to fine over blurred copies of the distance transforms, with the joint
limits enforced by evaluating the data terms at ``clamp(q)`` plus a stiff quadratic penalty on
``q - clamp(q)``, and clamping after every L-BFGS step.

    python scripts/baseline_perframe.py SESSION --out OUT [--frames START END] [--max-iter N]
        [--threads 1] [--overwrite]

The result folder has the files of docs/session-format.md, scored by ``torchtrack eval`` exactly like
the tracker's.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from torchtrack.errors import ConfigError, TorchtrackError  # noqa: E402
from torchtrack.evidence import BackgroundModel, subtract_background  # noqa: E402

__all__ = [
    "BaselineSettings",
    "CameraTarget",
    "camera_target",
    "PosedSurface",
    "exposed_contour_nodes",
    "frame_loss",
    "fit_frame",
    "run_baseline",
    "main",
]


@dataclass(frozen=True)
class BaselineSettings:
    """Settings of the per-frame fit.

    Attributes:
        node_budget: surface nodes per part (the tracker's default is 600).
        max_iter: L-BFGS iterations per frame, over all levels and steps.
        steps_per_level: L-BFGS restarts per level; ``q`` is clamped to the limits between them.
        history_size: L-BFGS memory.
        levels_px: Gaussian blur (pixels) of the distance transforms at each coarse-to-fine level;
            0 is the unblurred transform. The iterations are split evenly over the levels.
        robust: ``"huber"`` or ``"cauchy"`` (redescending: occluded contour nodes far from any
            outline lose their pull).
        scale_px: the robust loss' scale (Huber's delta, Cauchy's c), pixels.
        contour_sigma: width ``s`` of the soft occluding-contour weight in ``n . r``.
        contour_cos: ``|n . r|`` below which a node is a contour node for the reverse chamfer.
        w_silhouette, w_outline, w_reverse: term weights.
        limit_weight: stiffness of the joint-limit penalty (per rad^2).
        occlusion: only contour nodes that no other part hides or borders count as outline
            nodes (ray cast on the posed meshes, see :class:`PosedSurface`).
        occlusion_offset_px: how far outside a contour node the covering test looks, pixels.
        occlusion_tol_m: depth tolerance of the hiding test, metres.
        k_sigma: background-subtraction threshold in units of the difference noise
            (:class:`~torchtrack.evidence.BackgroundModel`).
        margin: constant added to that threshold, image units.
        dtype: ``"float32"`` or ``"float64"``.
    """

    node_budget: int = 600
    max_iter: int = 60
    steps_per_level: int = 2
    history_size: int = 20
    levels_px: tuple[float, ...] = (0.0,)
    robust: str = "cauchy"
    scale_px: float = 3.0
    contour_sigma: float = 0.15
    contour_cos: float = 0.25
    w_silhouette: float = 1.0
    w_outline: float = 1.0
    w_reverse: float = 1.0
    limit_weight: float = 1e4
    occlusion: bool = True
    occlusion_offset_px: float = 1.5
    occlusion_tol_m: float = 0.005
    k_sigma: float = 3.0
    margin: float = 0.0
    dtype: str = "float64"

    def __post_init__(self) -> None:
        if self.node_budget < 8 or self.max_iter < 1 or self.steps_per_level < 1 or self.history_size < 1:
            raise ConfigError(None, "need node_budget >= 8, max_iter, steps_per_level, history_size >= 1")
        if not self.levels_px or any(not s >= 0 for s in self.levels_px):
            raise ConfigError(None, f"levels_px must be blur widths >= 0, got {self.levels_px}")
        if self.robust not in ("huber", "cauchy"):
            raise ConfigError(None, f"robust must be 'huber' or 'cauchy', not {self.robust!r}")
        if not (self.scale_px > 0 and self.contour_sigma > 0 and 0 < self.contour_cos <= 1):
            raise ConfigError(None, "need scale_px > 0, contour_sigma > 0, 0 < contour_cos <= 1")
        if not (self.k_sigma > 0 and self.margin >= 0):
            raise ConfigError(None, f"need k_sigma > 0 and margin >= 0, got {self.k_sigma}, {self.margin}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(None, f"dtype must be float32 or float64, not {self.dtype!r}")

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float64 if self.dtype == "float64" else torch.float32


# ----------------------------------------------------------------------------------------
# image evidence
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraTarget:
    """What one camera shows at one frame.

    Attributes:
        dt_silhouette: ``(1, 1, H, W)`` distance to the silhouette, pixels (0 inside).
        dt_outline: ``(1, 1, H, W)`` distance to the outline, pixels.
        outline: ``(M, 2)`` outline points ``(x, y)`` (crack midpoints, image border excluded).
        size: ``(W, H)``.
    """

    dt_silhouette: torch.Tensor
    dt_outline: torch.Tensor
    outline: torch.Tensor
    size: tuple[int, int]

    def blurred(self, sigma_px: float) -> CameraTarget:
        """The same target with both distance transforms Gaussian-blurred (a coarser level)."""
        if sigma_px <= 0:
            return self

        def blur(d: torch.Tensor) -> torch.Tensor:
            a = ndimage.gaussian_filter(d[0, 0].cpu().numpy(), sigma_px, mode="nearest")
            return torch.from_numpy(a).to(d)[None, None]

        return CameraTarget(blur(self.dt_silhouette), blur(self.dt_outline), self.outline, self.size)


def camera_target(mask: np.ndarray, dtype: torch.dtype = torch.float64) -> CameraTarget | None:
    """Distance transforms and outline points of a silhouette; ``None`` when it is empty.

    The silhouette is the union of its pixel squares, its outline the cracks between a
    foreground pixel and a background 4-neighbour (cracks on the image border are where the
    image cuts the subject, not where it ends, and are left out). Both are rasterised on the
    half-pixel grid ``(2H - 1, 2W - 1)``, transformed with ``sampling=0.5`` and sampled back at the
    pixel centres.

    Args:
        mask: ``(H, W)`` boolean silhouette.
        dtype: of the returned tensors.
    """
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return None
    H, W = m.shape
    fine_fg = np.zeros((2 * H - 1, 2 * W - 1), dtype=bool)
    fine_fg[::2, ::2] = m
    crack = np.zeros_like(fine_fg)
    crack[::2, 1::2] = m[:, 1:] != m[:, :-1]  # between horizontal neighbours: (x + 1/2, y)
    crack[1::2, ::2] = m[1:, :] != m[:-1, :]  # between vertical neighbours: (x, y + 1/2)
    if not crack.any():  # the silhouette fills the image
        return None
    # the region includes its boundary; odd-odd grid points between four foreground pixels too
    region = fine_fg | crack
    region[1::2, 1::2] = m[1:, 1:] & m[:-1, :-1] & m[1:, :-1] & m[:-1, 1:]
    dt_sil = ndimage.distance_transform_edt(~region, sampling=0.5)[::2, ::2]
    dt_out = ndimage.distance_transform_edt(~crack, sampling=0.5)
    # the outline transform keeps the half-pixel grid: between pixel centres it varies on a
    # half-pixel scale that bilinear sampling of the pixel grid would flatten
    ys, xs = np.nonzero(crack)
    pts = np.stack([xs * 0.5, ys * 0.5], axis=1)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(dtype)[None, None]  # noqa: E731
    return CameraTarget(t(dt_sil), t(dt_out), torch.from_numpy(pts).to(dtype), (W, H))


def _sample(dt: torch.Tensor, uv: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples of a distance transform at pixels, plus the distance outside its grid.

    ``dt`` is ``(1, 1, h, w)`` on the pixel grid (``h = H``) or on the half-pixel grid
    (``h = 2H - 1``): both span the pixel centres ``0 .. W - 1``, so the same normalised
    coordinates address either. ``uv: (N, 2)`` pixels. Returns ``(N,)``.
    """
    W, H = size
    lo = uv.new_zeros(2)
    hi = uv.new_tensor([W - 1.0, H - 1.0])
    inside = torch.maximum(torch.minimum(uv, hi), lo)
    out = (uv - inside).norm(dim=-1) if bool(((uv < lo) | (uv > hi)).any()) else uv.new_zeros(uv.shape[0])
    g = 2.0 * inside / hi.clamp_min(1.0) - 1.0  # align_corners=True: -1, 1 at the first, last pixel centre
    s = F.grid_sample(dt, g.view(1, 1, -1, 2), mode="bilinear", padding_mode="border", align_corners=True)
    return s.view(-1) + out


def _robust(d: torch.Tensor, kind: str, c: float) -> torch.Tensor:
    """Robust cost of non-negative distances ``d`` (pixels), ``0.5 d^2`` near 0."""
    if kind == "huber":
        return torch.where(d < c, 0.5 * d * d, c * (d - 0.5 * c))
    return 0.5 * c * c * torch.log1p((d / c) ** 2)


# ----------------------------------------------------------------------------------------
# the model's occluding contour
# ----------------------------------------------------------------------------------------
class PosedSurface:
    """The model's part meshes, posed and ray cast, to tell which contour nodes the outline shows.

    A node on a part's occluding contour (``|n . r|`` small) lies on the model's image outline
    only if no other part hides it (the ray from the camera to it meets no other part first)
    and no other part covers its outward side (the ray through the pixel ``offset_px`` outside
    its projection, along the projected normal, meets no other part): otherwise it is on an
    internal edge, which the silhouette's outline does not show.
    """

    def __init__(self, model) -> None:
        verts, faces, tri_part, vert_link = [], [], [], []
        n = 0
        for p, name in enumerate(model.part_names):
            mesh = model.part_meshes[name]
            v = np.asarray(mesh.vertices, dtype=np.float64)
            verts.append(v)
            faces.append(np.asarray(mesh.faces, dtype=np.int64) + n)
            tri_part.append(np.full(len(mesh.faces), p))
            vert_link.append(np.full(len(v), model.link_names.index(name)))
            n += len(v)
        self.vertices = np.concatenate(verts)
        self.faces = np.concatenate(faces)
        self.tri_part = np.concatenate(tri_part)
        self.vert_link = np.concatenate(vert_link)

    def intersector(self, link_poses: np.ndarray):
        """A ray intersector of the posed meshes; ``link_poses: (L, 4, 4)`` world poses."""
        import trimesh

        R, t = link_poses[self.vert_link, :3, :3], link_poses[self.vert_link, :3, 3]
        v = np.einsum("nij,nj->ni", R, self.vertices) + t
        mesh = trimesh.Trimesh(v, self.faces, process=False)
        if trimesh.ray.has_embree:
            return trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
        return trimesh.ray.ray_triangle.RayMeshIntersector(mesh)

    def hits_other_part(
        self, ray, origin: np.ndarray, dirs: np.ndarray, part: np.ndarray, before: np.ndarray | None
    ) -> np.ndarray:
        """Whether each ray meets a part other than ``part`` (closer than ``before`` if given).

        Args:
            ray: from :meth:`intersector`.
            origin: ``(3,)`` the camera centre.
            dirs: ``(K, 3)`` unit directions.
            part: ``(K,)`` the part each ray belongs to.
            before: ``(K,)`` distances, or ``None`` for any distance.

        Returns:
            ``(K,)`` bool.
        """
        out = np.zeros(len(dirs), dtype=bool)
        if len(dirs) == 0:
            return out
        origins = np.repeat(origin[None], len(dirs), 0)
        loc, iray, itri = ray.intersects_location(origins, dirs, multiple_hits=True)
        if len(iray) == 0:
            return out
        hit = self.tri_part[itri] != part[iray]
        if before is not None:
            hit &= np.linalg.norm(loc - origin, axis=-1) < before[iray]
        out[iray[hit]] = True
        return out


def exposed_contour_nodes(
    model, surface: PosedSurface, q: torch.Tensor, root: torch.Tensor, cameras, settings: BaselineSettings
) -> torch.Tensor:
    """``(C, N)`` bool: the nodes on the model's image outline at ``q: (D,)`` in each camera.

    Contour nodes (``|n . r| < contour_cos``) in front of the camera that no other part hides
    and whose outward side no other part covers (see :class:`PosedSurface`).
    """
    s = settings
    with torch.no_grad():
        qd = model.clamp(q.detach())[None]
        poses = model.link_poses(qd, root)[0].double().cpu().numpy()
        x, n = model.nodes(qd, root)
        x, n = x[0], n[0]
        centres = cameras.centres.to(x)
        rays = x[None] - centres[:, None]
        dist = rays.norm(dim=-1)
        rays = rays / dist[..., None].clamp_min(torch.finfo(x.dtype).eps)
        cos = (n[None] * rays).sum(-1)
        uv, depth = cameras.project(x, return_depth=True)
        step = 1e-3  # metres along the normal: the projected outward direction
        duv = cameras.project(x + step * n) - uv
        duv = duv / duv.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).eps)
        off_dirs = cameras.rays((uv + s.occlusion_offset_px * duv)[None])[0]  # (C, N, 3)
        cand = (cos.abs() < s.contour_cos) & (depth > 0)
    ray = surface.intersector(poses)
    part = model.node_part.cpu().numpy()
    out = cand.clone()
    for c in range(len(cameras)):
        idx = cand[c].nonzero().flatten()
        if idx.numel() == 0:
            continue
        i = idx.cpu().numpy()
        o = centres[c].double().cpu().numpy()
        hidden = surface.hits_other_part(
            ray, o, rays[c, idx].double().cpu().numpy(), part[i],
            dist[c, idx].double().cpu().numpy() - s.occlusion_tol_m,
        )
        internal = surface.hits_other_part(ray, o, off_dirs[c, idx].double().cpu().numpy(), part[i], None)
        out[c, idx] = torch.from_numpy(~(hidden | internal)).to(out.device)
    return out


# ----------------------------------------------------------------------------------------
# the loss and the fit
# ----------------------------------------------------------------------------------------
def frame_loss(
    q: torch.Tensor,
    model,
    root: torch.Tensor,
    cameras,
    targets: list[CameraTarget | None],
    settings: BaselineSettings,
    exposed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The baseline's loss at joint values ``q: (D,)`` and its terms (summed over cameras).

    Args:
        q: ``(D,)`` joint values (the data terms see ``clamp(q)``).
        model: the :class:`~torchtrack.model.BodyModel`.
        root: ``(4, 4)`` root pose.
        cameras: the rig (C cameras).
        targets: C per-camera targets (``None``: the camera gives no evidence at this frame).
        settings: the weights and the robust loss.
        exposed: ``(C, N)`` bool, the nodes that may lie on the image outline (from
            :func:`exposed_contour_nodes`); ``None``: every node.

    Returns:
        ``loss: ()`` and a dict of the unweighted terms.
    """
    s = settings
    qc = model.clamp(q)
    x, n = model.nodes(qc[None], root)  # (1, N, 3)
    x, n = x[0], n[0]
    uv, depth = cameras.project(x, return_depth=True)  # (C, N, 2), (C, N)
    rays = x[None] - cameras.centres.to(x)[:, None]  # (C, N, 3)
    rays = rays / rays.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).eps)
    cos = (n[None] * rays).sum(-1)  # (C, N)
    zero = x.new_zeros(())
    sil, out, rev = zero, zero, zero
    for c, tgt in enumerate(targets):
        if tgt is None:
            continue
        W, H = tgt.size
        with torch.no_grad():
            u = uv[c]
            on_image = (u[:, 0] >= -0.5) & (u[:, 0] < W - 0.5) & (u[:, 1] >= -0.5) & (u[:, 1] < H - 0.5)
            seen = (depth[c] > 0) & on_image
        if not bool(seen.any()):
            continue
        u = uv[c][seen]
        d_sil = _sample(tgt.dt_silhouette, u, tgt.size)
        sil = sil + _robust(d_sil, s.robust, s.scale_px).mean()
        ok = seen if exposed is None else seen & exposed[c]
        if not bool(ok.any()):
            continue
        uo, co = uv[c][ok], cos[c][ok]
        w = torch.exp(-0.5 * (co / s.contour_sigma) ** 2)
        d_out = _sample(tgt.dt_outline, uo, tgt.size)
        out = out + (w * _robust(d_out, s.robust, s.scale_px)).sum() / w.sum().clamp_min(1.0)
        contour = co.abs() < s.contour_cos
        if bool(contour.any()) and tgt.outline.shape[0]:
            uc = uo[contour]
            p = tgt.outline.to(uc)
            with torch.no_grad():
                j = torch.cdist(p, uc).argmin(dim=1)  # (M,) nearest contour node of each outline point
            d2 = ((p - uc[j]) ** 2).sum(-1)
            d_rev = (d2 + torch.finfo(d2.dtype).eps).sqrt()
            rev = rev + _robust(d_rev, s.robust, s.scale_px).mean()
    limit = ((q - qc) ** 2).sum()
    loss = s.w_silhouette * sil + s.w_outline * out + s.w_reverse * rev + s.limit_weight * limit
    terms = {"silhouette": sil, "outline": out, "reverse": rev}
    return loss, {k: float(v.detach()) for k, v in terms.items()}


def fit_frame(
    q0: torch.Tensor,
    model,
    root,
    cameras,
    targets: list[CameraTarget | None],
    settings: BaselineSettings,
    surface: PosedSurface | None = None,
) -> tuple[torch.Tensor, dict]:
    """Fit ``q`` to one frame's targets from ``q0: (D,)`` by L-BFGS, coarse to fine.

    The iterations are split into ``len(levels_px) * steps_per_level`` L-BFGS runs; before
    each, ``q`` is clamped to the limits and (with ``surface``) the model's outline nodes are
    found again.

    Returns:
        ``q: (D,)`` within the joint limits, and statistics (loss before/after, evaluations).
    """
    s = settings
    q = model.clamp(q0.detach().clone()).requires_grad_(True)
    n_steps = len(s.levels_px) * s.steps_per_level
    per_step = [s.max_iter // n_steps + (1 if i < s.max_iter % n_steps else 0) for i in range(n_steps)]
    evals = 0
    exposed = None if surface is None else exposed_contour_nodes(model, surface, q, root, cameras, s)
    with torch.no_grad():
        first, _ = frame_loss(q, model, root, cameras, targets, s, exposed)
    step = 0
    for sigma in s.levels_px:
        level = [None if t is None else t.blurred(sigma) for t in targets]
        for _ in range(s.steps_per_level):
            iters = per_step[step]
            step += 1
            if iters == 0:
                continue
            if surface is not None and step > 1:
                exposed = exposed_contour_nodes(model, surface, q, root, cameras, s)
            opt = torch.optim.LBFGS(
                [q], lr=1.0, max_iter=iters, max_eval=int(iters * 1.5) + 1, history_size=s.history_size,
                tolerance_grad=1e-9, tolerance_change=1e-12, line_search_fn="strong_wolfe",
            )

            def closure(level=level, exposed=exposed):
                nonlocal evals
                evals += 1
                q.grad = None
                loss, _ = frame_loss(q, model, root, cameras, level, s, exposed)
                loss.backward()
                return loss

            opt.step(closure)
            with torch.no_grad():
                q.copy_(model.clamp(q))
    with torch.no_grad():
        last, terms = frame_loss(q, model, root, cameras, targets, s, exposed)
    if not bool(torch.isfinite(q).all()):
        raise FloatingPointError("the fit produced non-finite joint values")
    return q.detach(), {"loss_start": float(first), "loss_end": float(last), "evaluations": evals, **terms}


def _silhouette(session, cam: str, k: int, backgrounds: dict) -> np.ndarray:
    """Frame ``k``'s silhouette in camera ``cam``: the session's mask, else background subtraction."""
    if session.has_masks:
        return session.mask(cam, k)
    _, mask = subtract_background(torch.from_numpy(session.frame(cam, k)), backgrounds[cam])
    return mask.numpy()


def run_baseline(
    session_dir: str | Path,
    out: str | Path,
    settings: BaselineSettings,
    *,
    frames: tuple[int, int] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Track a session frame by frame and write a result folder; returns the run information."""
    from torchtrack.io import FrameError, open_session, write_results
    from torchtrack.pipeline import package_versions

    out = Path(out)
    if (out / "run.json").exists() and not overwrite:
        raise TorchtrackError(out, "results exist; pass --overwrite to replace them")
    session = open_session(session_dir)
    start, end = (0, session.n_frames) if frames is None else frames
    if not 0 <= start < end <= session.n_frames:
        raise TorchtrackError(session.root, f"frame range {start}..{end} is outside 0..{session.n_frames}")
    dtype = settings.torch_dtype
    t0 = time.perf_counter()
    model = session.load_model(node_budget=settings.node_budget, dtype=dtype)
    cameras = session.cameras.to(dtype=dtype)
    root = torch.as_tensor(session.root_pose(), dtype=dtype)
    backgrounds = {}
    if not session.has_masks:
        for cam in session.camera_names:
            bg = session.background(cam)
            if bg is None:
                raise TorchtrackError(session.root / "background", f"camera {cam!r} has no background image")
            backgrounds[cam] = BackgroundModel.from_images(
                torch.from_numpy(bg), k_sigma=settings.k_sigma, margin=settings.margin
            )
    surface = PosedSurface(model) if settings.occlusion else None
    q = model.clamp(model.q_from_dict(session.initial))
    setup_s = time.perf_counter() - t0

    qs, status = [], []
    evidence_s = fit_s = 0.0
    t_run = time.perf_counter()
    for k in range(start, end):
        te = time.perf_counter()
        targets, notes = [], []
        for cam in session.camera_names:
            try:
                targets.append(camera_target(_silhouette(session, cam, k, backgrounds), dtype))
            except FrameError as exc:
                targets.append(None)
                notes.append(f"{cam}: unusable frame ({exc})")
            if targets[-1] is None and not notes[-1:]:
                notes.append(f"{cam}: empty silhouette")
        tf = time.perf_counter()
        evidence_s += tf - te
        if any(t is not None for t in targets):
            q, info = fit_frame(q, model, root, cameras, targets, settings, surface)
            state = "tracked"
        else:
            info, state = {}, "lost"  # nothing to fit: keep the previous solution
        fit_s += time.perf_counter() - tf
        qs.append(q.double().clone())
        status.append({"frame": k, "status": state, "notes": notes, **info})
        if progress:
            done = k - start + 1
            rate = done / (time.perf_counter() - t_run)
            msg = f"\rframe {k} ({done}/{end - start}, {rate:.2f} frames/s)"
            print(msg, end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    run_s = time.perf_counter() - t_run

    fr = np.arange(start, end)
    q_all = torch.stack(qs)  # (T, D)
    with torch.no_grad():
        poses = model.to(dtype=torch.float64).link_poses(q_all, root.double())
    info = {
        "session": str(session.root),
        "method": "per-frame L-BFGS on silhouette distance transforms and outline chamfer "
        "(no filter, no contour model, no camera selection)",
        "settings": asdict(settings),
        "versions": package_versions(),
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "timings": {
            "setup_s": setup_s,
            "tracking_s": run_s,
            "evidence_s": evidence_s,
            "fit_s": fit_s,
            "frames_per_s": len(qs) / run_s if run_s > 0 else None,
        },
        "frame_counts": {k: sum(1 for x in status if x["status"] == k) for k in ("tracked", "lost")},
        "frames": status,
    }
    write_results(
        out, joint_names=model.joint_names, frames=fr, times=fr / session.fps, q=q_all.numpy(),
        link_names=model.link_names, link_poses=poses.numpy(), run_info=info, overwrite=overwrite,
    )
    return info


def build_parser() -> argparse.ArgumentParser:
    d = BaselineSettings()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("session", help="session folder")
    p.add_argument("--out", required=True, help="result folder")
    p.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="frame range, END exclusive")
    p.add_argument("--max-iter", type=int, default=d.max_iter, help="L-BFGS iterations per frame")
    p.add_argument("--node-budget", type=int, default=d.node_budget, help="surface nodes per part")
    p.add_argument(
        "--levels", type=float, nargs="+", default=list(d.levels_px), metavar="SIGMA",
        help="coarse-to-fine blur of the distance transforms, pixels (e.g. 4 0)",
    )
    p.add_argument("--robust", choices=("huber", "cauchy"), default=d.robust)
    p.add_argument("--scale", type=float, default=d.scale_px, help="robust loss scale, pixels")
    p.add_argument(
        "--no-occlusion", action="store_true",
        help="count every |n . r|-contour node as an outline node (no ray-cast visibility test)",
    )
    p.add_argument("--k-sigma", type=float, default=d.k_sigma, help="silhouette threshold, noise sigmas")
    p.add_argument("--margin", type=float, default=d.margin, help="added to the silhouette threshold")
    p.add_argument("--dtype", choices=("float32", "float64"), default=d.dtype)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--overwrite", action="store_true", help="replace earlier results")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    try:
        settings = BaselineSettings(
            node_budget=args.node_budget, max_iter=args.max_iter, levels_px=tuple(args.levels),
            robust=args.robust, scale_px=args.scale, occlusion=not args.no_occlusion,
            k_sigma=args.k_sigma, margin=args.margin,
            dtype=args.dtype,
        )
        info = run_baseline(
            args.session, args.out, settings, frames=None if args.frames is None else tuple(args.frames),
            overwrite=args.overwrite, progress=not args.no_progress,
        )
        t = info["timings"]
        n = sum(info["frame_counts"].values())
        print(f"{args.out}: {n} frames in {t['tracking_s']:.1f} s ({t['frames_per_s']:.3f} frames/s, "
              f"evidence {t['evidence_s']:.1f} s, fit {t['fit_s']:.1f} s, {info['threads']} thread(s))")
        if (Path(args.session) / "ground_truth" / "links.csv").is_file():
            from torchtrack.evaluate import evaluate, format_evaluation

            print()
            print(format_evaluation(evaluate(args.session, args.out)))
    except TorchtrackError as exc:
        print(f"baseline: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
