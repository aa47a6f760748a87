"""Local refinement of a pose by the gradient of its soft silhouette, for the pose search.

Of the rasterisers, this is where the differentiable soft one
(:func:`torchtrack.raster.model_soft_coverage`) runs: it draws the pose's soft silhouette on a
coarse grid in every camera, and a few Adam steps on the joints, clamped to their limits, reduce its
disagreement with the observed silhouettes, area-downsampled to the same grid. The search's own
scorers (:mod:`torchtrack.search.scorers`) are hard and without gradient; the tracker's visibility
index is the hard part-box raster (:mod:`torchtrack.raster.part_box`).

The disagreement of a pose, summed over the cameras that see a silhouette, is

    sum over cells of (soft coverage - observed fraction)^2 / observed cells,

0 for a perfect fit at the grid's resolution.
"""

from __future__ import annotations

import math
import weakref

import torch
import torch.nn.functional as F

from torchtrack.raster.meshes import part_meshes_tensors
from torchtrack.raster.soft import SoftRasterSettings, model_soft_coverage

__all__ = ["silhouette_targets", "soft_silhouette_loss", "refine_pose"]

_MESHES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _meshes(model, max_faces_per_part: int):
    """The model's decimated part meshes, built once per model and face budget."""
    table = _MESHES.setdefault(model, {})
    if max_faces_per_part not in table:
        table[max_faces_per_part] = part_meshes_tensors(model, max_faces_per_part)
    return table[max_faces_per_part]


def silhouette_targets(silhouettes, sizes: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The observed silhouettes area-downsampled to the soft rasteriser's grid of ``raster_scale = scale``.

    Args:
        silhouettes: per camera an (H, W) mask at the camera's image size, or None.
        sizes: (C, 2) image sizes (width, height).
        scale: the grid's cells per pixel, in (0, 1].

    Returns:
        target: (C, Hs, Ws) the observed fraction of each cell (0 beyond a camera's own grid);
        has_view: (C,) bool, whether the camera sees a silhouette.
    """
    dims = [(math.ceil(int(w) * scale), math.ceil(int(h) * scale)) for w, h in sizes.tolist()]
    Ws, Hs = max(w for w, _ in dims), max(h for _, h in dims)
    target = torch.zeros(len(dims), Hs, Ws)
    has = torch.zeros(len(dims), dtype=torch.bool)
    for c, (wc, hc) in enumerate(dims):
        s = silhouettes[c] if c < len(silhouettes) else None
        if s is None:
            continue
        s = torch.as_tensor(s).float().cpu()
        target[c, :hc, :wc] = F.interpolate(s[None, None], size=(hc, wc), mode="area")[0, 0]
        has[c] = bool(s.any())
    return target, has


def soft_silhouette_loss(coverage: torch.Tensor, target: torch.Tensor, has_view: torch.Tensor) -> torch.Tensor:
    """(B,) squared disagreement of soft silhouettes (B, C, Hs, Ws) with ``target`` (C, Hs, Ws), per
    camera divided by its observed cells, summed over the cameras with ``has_view`` (C,)."""
    t = target.to(coverage)[has_view]
    d = (coverage[:, has_view] - t) ** 2
    return (d.flatten(2).sum(-1) / t.flatten(1).sum(-1).clamp_min(1.0)).sum(-1)


def refine_pose(model, cameras, root, silhouettes, q: torch.Tensor, dofs: list[int] | None = None,
                steps: int = 5, *, max_cells: int = 160, sigma_cells: float = 0.75, lr: float = 0.01,
                max_faces_per_part: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    """A few gradient steps on the joints ``dofs`` of ``q`` towards the observed silhouettes.

    Args:
        model: the :class:`~torchtrack.model.BodyModel`.
        cameras: the :class:`~torchtrack.camera.Cameras` of the rig.
        root: (4, 4) pose of the model's root in the world.
        silhouettes: per camera an observed (H, W) silhouette at the camera's image size, or None.
        q: (D,) the start pose.
        dofs: indices of the joints moved (default: all).
        steps: Adam steps.
        max_cells: the grid's longer side, cells (the soft rasteriser's ``raster_scale``).
        sigma_cells: the coverage sigmoid's width, cells.
        lr: Adam's step, rad (metres for a prismatic joint).
        max_faces_per_part: decimation of the part meshes.

    Returns:
        q: (D,) the pose of the lowest disagreement seen (``q`` itself when no step lowered it), in
        ``q``'s dtype and device; losses: (steps + 1,) the disagreement at the start and after each step.
    """
    dofs = list(range(model.n_dof)) if dofs is None else list(dofs)
    cams = cameras.to(device=model.device, dtype=model.dtype)
    root = torch.as_tensor(root).to(device=model.device, dtype=model.dtype)
    scale = min(1.0, float(max_cells) / max(max(int(w), int(h)) for w, h in cams.sizes.tolist()))
    target, has = silhouette_targets(silhouettes, cams.sizes, scale)
    q0 = q.detach().to(device=model.device, dtype=model.dtype)
    losses = torch.zeros(steps + 1, dtype=torch.float64)
    if not bool(has.any()) or not dofs:
        return q.detach().clone(), losses
    target, has = target.to(q0), has.to(q0.device)
    settings = SoftRasterSettings(sigma_px=sigma_cells / scale, raster_scale=scale)
    meshes = _meshes(model, max_faces_per_part)
    idx = torch.tensor(dofs, device=q0.device)
    x = q0[idx].clone()
    m, v = torch.zeros_like(x), torch.zeros_like(x)  # Adam's moments (torch.optim's first use costs seconds)
    b1, b2 = 0.9, 0.999
    best, best_loss = q0.clone(), math.inf
    for k in range(steps + 1):
        with torch.enable_grad() if k < steps else torch.no_grad():
            x.requires_grad_(k < steps)
            full = q0.index_put((idx,), x)
            cov = model_soft_coverage(model, cams, full[None], root, meshes=meshes, settings=settings)
            loss = soft_silhouette_loss(cov, target, has)[0]
        losses[k] = float(loss.detach())
        if losses[k] < best_loss:
            best, best_loss = full.detach().clone(), float(losses[k])
        if k == steps:
            break
        (g,) = torch.autograd.grad(loss, x)
        with torch.no_grad():
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            step = lr * (m / (1 - b1 ** (k + 1))) / ((v / (1 - b2 ** (k + 1))).sqrt() + 1e-8)
            x = model.clamp(q0.index_put((idx,), x.detach() - step))[idx]
    return best.to(q), losses
