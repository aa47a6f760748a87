"""The posed part meshes that both rasterisers of the visibility index take, and their result.

Neither rasteriser lives here: :mod:`torchtrack.raster.part_box` (the tracker's) and
:mod:`torchtrack.raster.soft` (differentiable, for the pose search and acquisition) both take
:class:`PartMeshes` posed by :func:`posed_vertices` and return a :class:`VisibilityResult`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.camera.pinhole import Cameras, min_depth

__all__ = ["VisibilityResult", "PartMeshes", "part_meshes_tensors", "posed_vertices"]


@dataclass(frozen=True)
class VisibilityResult:
    """Per batch, camera and part areas (full-resolution pixels) and the visibility index.

    Attributes:
        area: (B, C, P) projected area without occlusion.
        visible_area: (B, C, P) visible projected area.
        index: (B, C, P) ``visible_area / area`` in ``[0, 1]`` (0 where the part is not imaged).
    """

    area: torch.Tensor
    visible_area: torch.Tensor
    index: torch.Tensor


@dataclass(frozen=True)
class PartMeshes:
    """A body model's part meshes as tensors, ready to pose.

    Attributes:
        verts: (V, 3) vertices in their link frames.
        vert_link: (V,) index into ``model.link_names``.
        faces: (F, 3) vertex indices.
        face_part: (F,) index into ``model.part_names``.
        n_parts: P.
    """

    verts: torch.Tensor
    vert_link: torch.Tensor
    faces: torch.Tensor
    face_part: torch.Tensor
    n_parts: int


def _camera_inputs(cameras, size, C, like):
    """(C, 3, 3) K, (C, 2) sizes, and a projector ``Xc (B, C, V, 3) -> uv``."""
    if isinstance(cameras, Cameras):
        if len(cameras) != C:
            raise ValueError(f"verts_cam has {C} cameras but the rig has {len(cameras)}")
        return cameras.sizes.to(like.device), cameras.project_camera_points
    K = torch.as_tensor(cameras).to(like)
    if K.shape != (C, 3, 3):
        raise ValueError(f"K must have shape ({C}, 3, 3), got {tuple(K.shape)}")
    if size is None:
        raise ValueError("size (width, height) is required when cameras is a K tensor")
    sizes = torch.as_tensor(size, device=like.device).to(torch.int64).reshape(-1, 2).expand(C, 2)

    def project(Xc):
        z = Xc[..., 2].clamp_min(min_depth(Xc.dtype))
        a, b = Xc[..., 0] / z, Xc[..., 1] / z
        Kv = K[None, :, None]
        u = Kv[..., 0, 0] * a + Kv[..., 0, 1] * b + Kv[..., 0, 2]
        return torch.stack([u, Kv[..., 1, 1] * b + Kv[..., 1, 2]], -1)

    return sizes, project


def _mesh_inputs(verts_cam, faces, face_part, n_parts):
    """Checked ``(verts_cam (B, C, V, 3), faces (F, 3), face_part (F,), P)``; per-part lists concatenated."""
    if isinstance(verts_cam, (list, tuple)):  # per-part lists: (B, C, V_p, 3) and (F_p, 3)
        if not isinstance(faces, (list, tuple)) or len(faces) != len(verts_cam):
            raise ValueError("per-part verts_cam needs a list of per-part faces of the same length")
        offsets = [0]
        for v in verts_cam[:-1]:
            offsets.append(offsets[-1] + v.shape[-2])
        dev0 = verts_cam[0].device
        face_part = torch.cat([torch.full((len(f),), p, device=dev0) for p, f in enumerate(faces)])
        faces = torch.cat([torch.as_tensor(f, device=dev0).long() + o for f, o in zip(faces, offsets)])
        n_parts = len(verts_cam) if n_parts is None else n_parts
        verts_cam = torch.cat(list(verts_cam), dim=-2)
    if not torch.is_tensor(verts_cam) or not verts_cam.is_floating_point() or verts_cam.dim() != 4:
        raise ValueError(f"verts_cam must be a floating (B, C, V, 3) tensor, got {getattr(verts_cam, 'shape', None)}")
    dev, V = verts_cam.device, verts_cam.shape[-2]
    faces = torch.as_tensor(faces, device=dev).long().reshape(-1, 3)
    face_part = torch.as_tensor(face_part, device=dev).long().reshape(-1)
    if face_part.shape[0] != faces.shape[0]:
        raise ValueError(f"face_part must have shape ({faces.shape[0]},), got {tuple(face_part.shape)}")
    if n_parts is None:
        n_parts = int(face_part.max()) + 1 if face_part.numel() else 0
    P = int(n_parts)
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= V):
        raise ValueError(f"faces index vertices outside [0, {V})")
    if face_part.numel() and (int(face_part.min()) < 0 or int(face_part.max()) >= P):
        raise ValueError(f"face_part must lie in [0, {P})")
    return verts_cam, faces, face_part, P


def _cluster_decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int):
    """Vertex-clustering decimation to at most ~``max_faces`` faces (grid cells merge vertices)."""
    if len(faces) <= max_faces:
        return vertices, faces
    lo, hi = vertices.min(0), vertices.max(0)
    ext = float((hi - lo).max()) or 1.0
    n = max(2, int(math.sqrt(max_faces / 2.0) * 1.5))
    for _ in range(40):
        cell = ext / n
        key = np.floor((vertices - lo) / cell).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        new_faces = inv[faces]
        a, b, c = new_faces.T
        new_faces = new_faces[(a != b) & (b != c) & (a != c)]
        if len(new_faces) <= max_faces or n <= 2:
            break
        n = max(2, int(n * 0.85))
    counts = np.bincount(inv, minlength=inv.max() + 1)[:, None]
    verts = np.zeros((inv.max() + 1, 3))
    np.add.at(verts, inv, vertices)
    verts = verts / np.maximum(counts, 1)
    used = np.unique(new_faces)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    return verts[used], remap[new_faces]


def part_meshes_tensors(model, max_faces_per_part: int | None = None) -> PartMeshes:
    """Stack ``model.part_meshes`` (link frames) into tensors, optionally decimated.

    Args:
        model: a :class:`~torchtrack.model.BodyModel`.
        max_faces_per_part: decimate (vertex clustering) parts with more faces than this.

    Returns:
        :class:`PartMeshes` in the model's dtype and device.
    """
    verts, vlink, faces, fpart = [], [], [], []
    off = 0
    for p, name in enumerate(model.part_names):
        mesh = model.part_meshes[name]
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        if max_faces_per_part is not None:
            v, f = _cluster_decimate(v, f, int(max_faces_per_part))
        verts.append(v)
        vlink.append(np.full(len(v), int(model.part_link[p])))
        faces.append(f + off)
        fpart.append(np.full(len(f), p))
        off += len(v)
    t = lambda x, dt: torch.as_tensor(np.concatenate(x) if x else np.zeros((0,)), dtype=dt, device=model.device)  # noqa: E731
    return PartMeshes(
        verts=t(verts, model.dtype).reshape(-1, 3),
        vert_link=t(vlink, torch.long),
        faces=t(faces, torch.long).reshape(-1, 3),
        face_part=t(fpart, torch.long),
        n_parts=len(model.part_names),
    )


def posed_vertices(model, meshes: PartMeshes, q: torch.Tensor, root: torch.Tensor | None = None) -> torch.Tensor:
    """World positions (B, V, 3) of the mesh vertices of a body model posed at ``q: (B, D)``."""
    T = model.link_poses(q, root)  # (B, L, 4, 4)
    T = T.reshape(-1, *T.shape[-3:])
    Tv = T.index_select(1, meshes.vert_link.to(T.device))  # (B, V, 4, 4)
    v = meshes.verts.to(T)
    return (Tv[..., :3, :3] @ v[None, :, :, None])[..., 0] + Tv[..., :3, 3]

