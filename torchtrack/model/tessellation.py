"""Tessellated shape models of the body parts and their nodes.

Each link's ``<visual>`` elements become one triangle mesh in the link frame: mesh files
are read with trimesh, URDF primitives are tessellated finely enough that vertex normals
describe the surface (a cylinder has rings along its length, a box is subdivided). The
mesh's vertices are the part's *nodes*; following the paper's matching step, each node m
carries its normal n_m and the variation of the normal around it,

    epsilon_m = min over mesh neighbours k of (n_m . n_k),

and a part's variation is epsilon_i = mean of epsilon_m over its nodes.
"""

from __future__ import annotations

import math
import os
from os import PathLike

import numpy as np
import trimesh

from torchtrack.errors import ModelError
from torchtrack.model.urdf import (
    BoxGeometry,
    CylinderGeometry,
    MeshGeometry,
    SphereGeometry,
    UrdfLink,
    UrdfVisual,
    origin_matrix,
)

__all__ = [
    "cylinder_mesh",
    "box_mesh",
    "sphere_mesh",
    "visual_mesh",
    "link_mesh",
    "clean_mesh",
    "vertex_normals",
    "node_epsilon",
    "farthest_point_sampling",
    "surface_nodes",
]

#: Largest mesh file read, bytes: a subject's part is a few thousand triangles.
MAX_MESH_BYTES = 256 << 20
#: Largest coordinate of a mesh in its link frame after scaling, metres.
MAX_MESH_EXTENT_M = 1000.0


def _revolve(profile: np.ndarray, sections: int) -> trimesh.Trimesh:
    """Revolve a profile ``(K, 2)`` of (radius, z) points about z; radius 0 gives one pole vertex."""
    theta = np.arange(sections) * (2.0 * math.pi / sections)
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # (S, 2)
    vertices, starts = [], []
    count = 0
    for rho, z in profile:  # profile points, not vertices: a few dozen at most
        starts.append(count)
        if rho <= 0.0:
            vertices.append(np.array([[0.0, 0.0, z]]))
            count += 1
        else:
            vertices.append(np.column_stack([rho * ring, np.full(sections, z)]))
            count += sections
    faces = []
    s = np.arange(sections)
    s1 = (s + 1) % sections
    for k in range(len(profile) - 1):
        a_pole, b_pole = profile[k, 0] <= 0.0, profile[k + 1, 0] <= 0.0
        a, b = starts[k], starts[k + 1]
        if a_pole and b_pole:
            continue
        if a_pole:
            faces.append(np.column_stack([np.full(sections, a), b + s1, b + s]))
        elif b_pole:
            faces.append(np.column_stack([a + s, a + s1, np.full(sections, b)]))
        else:
            faces.append(np.column_stack([a + s, b + s1, b + s]))
            faces.append(np.column_stack([a + s, a + s1, b + s1]))
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)


def cylinder_mesh(radius: float, length: float, sections: int = 48) -> trimesh.Trimesh:
    """A closed cylinder along z centred at the origin, with rings along its length and on its caps.

    The spacing of the rings matches the spacing of the ``sections`` around the
    circumference, so the side is covered by near-square quads.
    """
    step = 2.0 * math.pi * radius / sections
    n_len = int(min(max(math.ceil(length / step), 2), 400))
    n_cap = int(min(max(math.ceil(radius / step), 1), 50))
    h = 0.5 * length
    cap = np.linspace(0.0, radius, n_cap + 1)
    zs = np.linspace(-h, h, n_len + 1)
    profile = np.concatenate(
        [
            np.column_stack([cap, np.full(n_cap + 1, -h)]),
            np.column_stack([np.full(n_len - 1, radius), zs[1:-1]]),
            np.column_stack([cap[::-1], np.full(n_cap + 1, h)]),
        ]
    )
    return _revolve(profile, sections)


def box_mesh(size, max_edge: float | None = None) -> trimesh.Trimesh:
    """A box centred at the origin with edge lengths ``size``, subdivided to edges below ``max_edge``.

    ``max_edge`` defaults to a quarter of the smallest side.
    """
    size = np.asarray(size, dtype=float)
    mesh = trimesh.creation.box(extents=size)
    max_edge = float(size.min()) / 4.0 if max_edge is None else float(max_edge)
    vertices, faces = trimesh.remesh.subdivide_to_size(
        mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=12
    )
    return trimesh.Trimesh(vertices, faces, process=False)


def sphere_mesh(radius: float, subdivisions: int = 3) -> trimesh.Trimesh:
    """An icosphere of the given radius centred at the origin (642 vertices at 3 subdivisions)."""
    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)


def visual_mesh(visual: UrdfVisual, *, urdf_path: str | PathLike | None = None) -> trimesh.Trimesh:
    """One ``<visual>``'s geometry as a mesh in the link frame (scale, then origin, applied).

    Raises:
        ModelError: a mesh file cannot be read or holds no triangles.
    """
    geom = visual.geometry
    if isinstance(geom, MeshGeometry):
        try:
            size = os.path.getsize(geom.path)
        except OSError as exc:
            raise ModelError(geom.path, f"cannot read the mesh ({exc.strerror or exc})") from None
        if size > MAX_MESH_BYTES:
            raise ModelError(geom.path, f"mesh file of {size} bytes exceeds the limit of {MAX_MESH_BYTES}")
        try:
            mesh = trimesh.load(geom.path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for unreadable files
            raise ModelError(geom.path, f"cannot read the mesh ({type(exc).__name__}: {exc})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ModelError(geom.path, "the mesh holds no triangles")
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), process=False)
        if not np.isfinite(mesh.vertices).all():
            raise ModelError(geom.path, "the mesh has non-finite vertex coordinates")
        mesh.apply_transform(np.diag([*geom.scale, 1.0]))
        if np.abs(mesh.vertices).max() > MAX_MESH_EXTENT_M:
            raise ModelError(
                geom.path,
                f"mesh coordinates reach beyond +-{MAX_MESH_EXTENT_M:g} m after scaling (millimetres without "
                "scale=\"0.001\"?)",
            )
    elif isinstance(geom, BoxGeometry):
        mesh = box_mesh(geom.size)
    elif isinstance(geom, CylinderGeometry):
        mesh = cylinder_mesh(geom.radius, geom.length)
    elif isinstance(geom, SphereGeometry):
        mesh = sphere_mesh(geom.radius)
    else:  # pragma: no cover - read_urdf admits nothing else
        raise ModelError(urdf_path, f"unsupported geometry {type(geom).__name__}")
    mesh.apply_transform(origin_matrix(visual.origin))
    return mesh


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge coincident vertices, drop degenerate/duplicate faces and unused vertices, orient outward.

    Winding is made consistent and, for every closed component, outward (volume > 0).
    """
    mesh = mesh.copy()
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh, multibody=True)
    return mesh


def link_mesh(link: UrdfLink, *, urdf_path: str | PathLike | None = None) -> trimesh.Trimesh | None:
    """All of a link's visuals merged into one clean, outward-oriented mesh in the link frame.

    Returns:
        The mesh, or ``None`` when the link has no visual geometry.
    """
    if not link.visuals:
        return None
    parts = [visual_mesh(v, urdf_path=urdf_path) for v in link.visuals]
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    mesh = clean_mesh(mesh)
    if len(mesh.faces) == 0:
        raise ModelError(urdf_path, f"link {link.name!r}: its visual geometry has no non-degenerate triangle")
    return mesh


def vertex_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """Area-weighted vertex normals: ``(V, 3)``; a vertex with no area around it gets a zero vector."""
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), |.| = 2 * area
    idx = f.ravel()
    w = np.repeat(cross, 3, axis=0)
    acc = np.stack([np.bincount(idx, weights=w[:, c], minlength=len(v)) for c in range(3)], axis=1)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    tiny = np.finfo(float).eps * max(float(np.abs(cross).max(initial=0.0)), 1e-300)
    return np.where(norm > tiny, acc / np.maximum(norm, tiny), 0.0)


def node_epsilon(mesh: trimesh.Trimesh, normals: np.ndarray) -> np.ndarray:
    """epsilon_m = min over mesh-neighbour vertices k of n_m . n_k: ``(V,)``.

    Vertices with a zero normal are ignored as neighbours; a vertex with no neighbour gets 1.
    """
    edges = np.asarray(mesh.edges_unique)
    valid = np.linalg.norm(normals, axis=1) > 0.5
    edges = edges[valid[edges[:, 0]] & valid[edges[:, 1]]]
    dots = np.clip(np.einsum("ij,ij->i", normals[edges[:, 0]], normals[edges[:, 1]]), -1.0, 1.0)
    eps = np.ones(len(normals))
    np.minimum.at(eps, edges[:, 0], dots)
    np.minimum.at(eps, edges[:, 1], dots)
    return eps


def farthest_point_sampling(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Deterministic farthest-point sampling.

    Args:
        points: ``(V, 3)``.
        k: how many to keep (all when ``k >= V``).
        seed: picks the starting point.

    Returns:
        The kept indices in increasing order: ``(min(k, V),)``.
    """
    n = len(points)
    if k >= n:
        return np.arange(n)
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = np.random.default_rng(seed).integers(n)
    dist = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for i in range(1, k):  # k iterations, each vectorised over all points
        chosen[i] = int(np.argmax(dist))
        np.minimum(dist, np.sum((points - points[chosen[i]]) ** 2, axis=1), out=dist)
    return np.sort(chosen)


def node_rim_radius(mesh: trimesh.Trimesh, normals: np.ndarray | None = None) -> np.ndarray:
    """Smallest local radius of curvature at every vertex, metres (mesh units).

    For every mesh edge the radius is the edge length over the angle between its vertices'
    normals; a vertex takes the smallest over its edges (the cross-section of a limb, where
    occluding contours run along the limb). Clamped to [1 mm, 1 m].

    Args:
        mesh: the part's mesh.
        normals: (V, 3) unit vertex normals (computed when omitted).

    Returns:
        (V,) radii.
    """
    normals = vertex_normals(mesh) if normals is None else normals
    v = np.asarray(mesh.vertices, dtype=float)
    e = np.asarray(mesh.edges_unique)
    rho = np.full(len(v), 1.0)
    if len(e):
        d = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        ang = np.arccos(np.clip((normals[e[:, 0]] * normals[e[:, 1]]).sum(1), -1.0, 1.0))
        r = d / np.maximum(ang, 1e-9)
        np.minimum.at(rho, e[:, 0], r)
        np.minimum.at(rho, e[:, 1], r)
    return np.clip(rho, 1e-3, 1.0)


def surface_nodes(mesh: trimesh.Trimesh, budget: int | None, seed: int = 0, *, return_index: bool = False):
    """A part's nodes: mesh vertices with their normals and epsilon_m.

    Normals and epsilon_m are computed on the full mesh, then the vertices are
    subsampled to ``budget`` by farthest-point sampling. The part's epsilon_i is the
    mean of the returned ``eps_m``.

    Args:
        mesh: the part's mesh (clean and outward-oriented, see :func:`clean_mesh`).
        budget: the most nodes to keep, ``None`` for all.
        seed: picks the sampling's starting vertex.
        return_index: also return the kept vertex indices.

    Returns:
        ``nodes: (N, 3)``, ``normals: (N, 3)`` (unit), ``eps_m: (N,)`` float64, and with
        ``return_index`` the vertex indices ``(N,)``.
    """
    normals = vertex_normals(mesh)
    eps = node_epsilon(mesh, normals)
    candidates = np.flatnonzero(np.linalg.norm(normals, axis=1) > 0.5)
    vertices = np.asarray(mesh.vertices, dtype=float)
    keep = (
        candidates
        if budget is None
        else candidates[farthest_point_sampling(vertices[candidates], budget, seed)]
    )
    out = (vertices[keep], normals[keep], eps[keep])
    return (*out, keep) if return_index else out
