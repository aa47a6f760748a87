"""The shape space of an acquired subject model: segment lengths and girth profiles per part.

Each part (a link with visual geometry) gets a frame-fixed *axis* ``u`` (unit, in its link
frame) and a template *segment length* ``ell`` (metres): the axis points to the part's
principal child joint (the farthest child joint whose origin lies within 30 degrees of the
direction from the link origin to the mesh centroid, a fingertip landmark included), and
``ell`` is that joint's distance along it; a part without such a child (a head) takes the
centroid direction and its mesh's largest coordinate along it. Its shape parameters are four
log scale factors ``theta = (log s, log g_0, log g_1, log g_2)``: the segment length scale
``s`` and the girth scales at the stations ``t = 0, 1/2, 1`` of the normalised axial
coordinate ``t = (v . u) / ell``. A point ``v`` of the part's link frame maps to

    f(v) = s (v . u) u + g(t) (v - (v . u) u),    g = piecewise linear in t, constant beyond the end stations,

so a radius at station ``t`` scales by ``g(t)`` and the segment (and everything beyond it
along the axis) by ``s``. The same map moves the part's mesh vertices, its child joint
origins (an elbow, the shoulders on the torso) and its landmarks on fixed joints (a
fingertip stays at the end of its hand, the chin on the head). Joint origins in links
without geometry are left as they are.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, tostring

import defusedxml.ElementTree as SafeET
import numpy as np
import torch

from torchtrack.errors import ModelError

__all__ = [
    "N_SHAPE",
    "STATIONS",
    "ShapeSpace",
    "shape_space",
    "girth",
    "deform_points",
    "deform_normals",
    "joint_origins",
    "part_dimensions",
    "template_offset",
    "write_model",
]

#: Shape parameters per part: log length scale and log girth scales at the stations.
N_SHAPE = 4
#: Stations of the girth profile along the normalised axial coordinate (inside the rounded ends).
STATIONS = (0.15, 0.5, 0.85)


@dataclass(frozen=True)
class ShapeSpace:
    """Where each part's shape parameters act.

    Attributes:
        part_names: the P parts (links with geometry), the model's ``part_names`` order.
        part_link: (P,) index into ``link_names`` of each part's link.
        axis: (P, 3) unit axis of each part in its link frame.
        length: (P,) template segment length ``ell`` (metres).
        link_part: (L,) the part each link is (-1 for links without geometry).
        origins: (L, 3) template joint origins (the child link's origin in its parent's frame; 0 for the root).
        origin_part: (L,) the part whose map moves each link's joint origin (its parent's part, or -1).
        length_group: (P,) parts with equal entries share their length parameter (left and right).
        radius: (P, 3) template mean radius (metres) at the stations, from the part's mesh.
        bands: per part and station, ``(t, r)``: the normalised axial coordinates and radial distances of the
            mesh vertices within 0.04 of the station, over which a radius is averaged.
        carries: per part, the parts that hang next below it (through links without geometry): its map
            moves their joint origins, so their outlines observe its shape even where its own is hidden
            (a pelvis between the thighs and the torso, a neck under the head).
    """

    part_names: tuple[str, ...]
    part_link: np.ndarray
    axis: np.ndarray
    length: np.ndarray
    link_part: np.ndarray
    origins: np.ndarray
    origin_part: np.ndarray
    length_group: np.ndarray
    radius: np.ndarray
    bands: tuple = ()
    carries: tuple = ()

    @property
    def n_parts(self) -> int:
        return len(self.part_names)


def _mirror_name(name: str) -> str | None:
    """The name of a part's mirror image (``r_x`` <-> ``l_x``, ``right_x`` <-> ``left_x``, ``x_r`` <-> ``x_l``)."""
    for a, b in (("r_", "l_"), ("right_", "left_"), ("R_", "L_")):
        if name.startswith(a):
            return b + name[len(a) :]
        if name.startswith(b):
            return a + name[len(b) :]
    for a, b in (("_r", "_l"), ("_right", "_left")):
        if name.endswith(a):
            return name[: -len(a)] + b
        if name.endswith(b):
            return name[: -len(b)] + a
    return None


def _station_bands(v: np.ndarray, axis: np.ndarray, ell: float) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Per station, ``(t, r)`` of the vertices within 0.04 of it (the nearest ring when none is)."""
    a = v @ axis
    r = np.linalg.norm(v - a[:, None] * axis, axis=1)
    t = a / ell
    out = []
    for centre in STATIONS:
        near = np.abs(t - centre) < 0.04
        if not near.any():
            near = np.abs(t - centre) <= np.abs(t - centre).min() + 1e-9
        out.append((t[near], r[near]))
    return tuple(out)


def _station_radii(v: np.ndarray, axis: np.ndarray, ell: float) -> np.ndarray:
    """(3,) mean radial distance of the vertices near each station (metres)."""
    return np.array([float(r.mean()) for _, r in _station_bands(v, axis, ell)])


def shape_space(model, *, symmetric: bool = True) -> ShapeSpace:
    """Axes, segment lengths and tied groups of a body model's parts.

    Args:
        model: a :class:`~torchtrack.model.BodyModel` (the template).
        symmetric: left and right parts (``r_``/``l_`` prefixes and the like) share their length.

    Returns:
        The :class:`ShapeSpace`.
    """
    desc = model.description
    names = list(model.link_names)
    L = len(names)
    index = {n: i for i, n in enumerate(names)}
    parts = list(model.part_names)
    part_of = {n: p for p, n in enumerate(parts)}
    origins = np.zeros((L, 3))
    parent = np.full(L, -1)
    for j in desc.joints:
        c = index[j.child]
        origins[c] = j.origin.xyz
        parent[c] = index[j.parent]
    children: dict[int, list[int]] = {}
    for c in range(L):
        if parent[c] >= 0:
            children.setdefault(int(parent[c]), []).append(c)
    axes, lengths, radii, bands = [], [], [], []
    for name in parts:
        li = index[name]
        v = np.asarray(model.part_meshes[name].vertices, dtype=np.float64)
        centroid = v.mean(0)
        cdir = centroid / max(np.linalg.norm(centroid), 1e-12) if np.linalg.norm(centroid) > 1e-6 else np.r_[0, 0, 1.0]
        best = None
        for c in children.get(li, []):
            o = origins[c]
            d = float(np.linalg.norm(o))
            if d > 1e-6 and float(o @ cdir) / d > math.cos(math.radians(30.0)) and (best is None or d > best[1]):
                best = (o / d, d)
        if best is None:
            u = cdir
            ell = float((v @ u).max())
        else:
            u, ell = best
        ell = max(ell, 1e-3)
        axes.append(u)
        lengths.append(ell)
        bands.append(_station_bands(v, u, ell))
        radii.append([float(r.mean()) for _, r in bands[-1]])
    link_part = np.array([part_of.get(n, -1) for n in names])
    origin_part = np.array([link_part[parent[c]] if parent[c] >= 0 else -1 for c in range(L)])
    carries = []
    for name in parts:
        below, stack = [], list(children.get(index[name], []))
        while stack:
            c = stack.pop()
            if link_part[c] >= 0:
                below.append(int(link_part[c]))
            else:
                stack.extend(children.get(c, []))
        carries.append(tuple(sorted(below)))
    group = np.arange(len(parts))
    if symmetric:
        for p, name in enumerate(parts):
            m = _mirror_name(name)
            if m in part_of and part_of[m] < p:
                group[p] = group[part_of[m]]
    return ShapeSpace(
        part_names=tuple(parts),
        part_link=np.array([index[n] for n in parts]),
        axis=np.array(axes).reshape(-1, 3),
        length=np.array(lengths),
        link_part=link_part,
        origins=origins,
        origin_part=origin_part,
        length_group=group,
        radius=np.array(radii).reshape(-1, len(STATIONS)),
        bands=tuple(bands),
        carries=tuple(carries),
    )


def _station_weights(t: torch.Tensor) -> torch.Tensor:
    """(K, 3) weights of the stations in the piecewise-linear profile at normalised axial coordinates ``t: (K,)``."""
    a, m, b = STATIONS
    tc = t.clamp(a, b)
    w0 = ((m - tc) / (m - a)).clamp_min(0.0)
    w2 = ((tc - m) / (b - m)).clamp_min(0.0)
    return torch.stack([w0, 1.0 - w0 - w2, w2], -1)


def girth(theta: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Girth scale ``g(t)`` of each point: piecewise linear between the stations, constant beyond.

    Args:
        theta: (K, 4) the shape parameters of each point's part.
        t: (K,) normalised axial coordinates.

    Returns:
        (K,) scale factors.
    """
    return (_station_weights(t) * torch.exp(theta[:, 1:])).sum(-1)


def deform_points(space: ShapeSpace, theta: torch.Tensor, part: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply each point's part map ``f`` (module docstring) to link-frame points.

    Args:
        space: the shape space.
        theta: (P, 4) shape parameters.
        part: (K,) part index of each point.
        points: (K, 3) template points in their link frames.

    Returns:
        (K, 3) deformed points, differentiable in ``theta``.
    """
    u = torch.as_tensor(space.axis, dtype=points.dtype, device=points.device)[part]
    ell = torch.as_tensor(space.length, dtype=points.dtype, device=points.device)[part]
    scale = torch.exp(theta.to(points.dtype))  # (P, 4): exp before the gather, P rows rather than K
    a = (points * u).sum(-1)
    radial = points - a[:, None] * u
    g = (_station_weights(a / ell) * scale[part, 1:]).sum(-1)
    return (scale[part, 0] * a)[:, None] * u + g[:, None] * radial


def deform_normals(space: ShapeSpace, theta: torch.Tensor, part: torch.Tensor, points, normals) -> torch.Tensor:
    """Unit normals of the deformed surface (the inverse transpose of ``f`` without the taper term).

    Args:
        theta: (P, 4); part: (K,); points, normals: (K, 3) template points and unit normals.

    Returns:
        (K, 3) unit normals.
    """
    u = torch.as_tensor(space.axis, dtype=normals.dtype, device=normals.device)[part]
    ell = torch.as_tensor(space.length, dtype=normals.dtype, device=normals.device)[part]
    th = theta[part]
    g = girth(th, (points * u).sum(-1) / ell)
    na = (normals * u).sum(-1)
    n = (na / torch.exp(th[:, 0]))[:, None] * u + (normals - na[:, None] * u) / g[:, None]
    return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).eps)


def joint_origins(space: ShapeSpace, theta: torch.Tensor) -> torch.Tensor:
    """(L, 3) joint origins of the deformed model, differentiable in ``theta: (P, 4)``."""
    o = torch.as_tensor(space.origins, dtype=theta.dtype, device=theta.device)
    moved = torch.as_tensor(np.flatnonzero(space.origin_part >= 0), device=theta.device)
    if moved.numel() == 0:
        return o
    part = torch.as_tensor(space.origin_part, device=theta.device)[moved]
    return o.index_copy(0, moved, deform_points(space, theta, part, o[moved]))


def part_dimensions(space: ShapeSpace, theta) -> dict[str, dict[str, float]]:
    """Each part's segment length and station radii (millimetres) under ``theta: (P, 4)``.

    A radius is the mean radial distance of the template's mesh vertices near the station, each
    scaled by the girth at its own axial coordinate: what the same measurement gives on the
    written mesh.
    """
    th = torch.as_tensor(np.asarray(torch.as_tensor(theta).detach().cpu(), dtype=np.float64))
    out = {}
    for p, name in enumerate(space.part_names):
        radii = {}
        for k, (t, r) in enumerate(space.bands[p]):
            g = girth(th[p].expand(len(t), N_SHAPE), torch.as_tensor(t)).numpy()
            radii[f"radius_{k}_mm"] = float(1e3 * np.mean(r * g))
        out[name] = {"length_mm": float(1e3 * space.length[p] * math.exp(float(th[p, 0]))), **radii}
    return out


def template_offset(space: ShapeSpace, percent: float, seed: int = 0) -> np.ndarray:
    """Shape parameters ``(P, 4)`` of a template ``percent`` % off: every length and girth scaled by
    ``1 + percent / 100`` or its inverse, the direction drawn per part and quantity (tied lengths alike)."""
    rng = np.random.default_rng([int(seed), 31])
    sign = rng.choice([-1.0, 1.0], size=(space.n_parts, N_SHAPE))
    sign[:, 0] = sign[space.length_group, 0]
    return sign * math.log1p(percent / 100.0)


def _fmt(x: float) -> str:
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def write_model(model, space: ShapeSpace, theta, out_dir: str | os.PathLike, *, urdf_name: str | None = None) -> Path:
    """Write the deformed model: a URDF with the template's links, joints, axes and limits, and one OBJ per part.

    The folder is written atomically (a temporary folder beside it, renamed at the end); it must not exist.

    Args:
        model: the template :class:`~torchtrack.model.BodyModel`.
        space: its shape space.
        theta: (P, 4) shape parameters.
        out_dir: the folder to create.
        urdf_name: file name of the URDF (default: the template's).

    Returns:
        The written URDF's path.
    """
    out_dir = Path(out_dir)
    th = torch.as_tensor(np.asarray(torch.as_tensor(theta).detach().cpu()), dtype=torch.float64)
    if not torch.isfinite(th).all():
        raise ModelError(out_dir, "the fitted shape is not finite; nothing written")
    desc = model.description
    root = SafeET.fromstring(desc.text.encode("utf-8"), forbid_dtd=True, forbid_entities=True, forbid_external=True)
    origins = joint_origins(space, th).numpy()
    index = {n: i for i, n in enumerate(model.link_names)}
    for elem in root.findall("joint"):
        child = elem.find("child").get("link")
        o = elem.find("origin")
        if o is None:
            o = SubElement(elem, "origin", {"rpy": "0 0 0"})
        o.set("xyz", " ".join(_fmt(x) for x in origins[index[child]]))
    meshes = {}
    for elem in root.findall("link"):
        name = elem.get("name")
        for v in elem.findall("visual") + elem.findall("collision"):
            elem.remove(v)
        if name not in space.part_names:
            continue
        p = space.part_names.index(name)
        mesh = model.part_meshes[name]
        v = torch.as_tensor(np.asarray(mesh.vertices, dtype=np.float64))
        vd = deform_points(space, th, torch.full((len(v),), p, dtype=torch.long), v).numpy()
        meshes[f"meshes/{name}.obj"] = (vd, np.asarray(mesh.faces))
        visual = Element("visual")
        SubElement(visual, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
        geom = SubElement(visual, "geometry")
        SubElement(geom, "mesh", {"filename": f"meshes/{name}.obj"})
        elem.insert(0, visual)
    text = '<?xml version="1.0"?>\n' + re.sub(r"\n\s*\n", "\n", tostring(root, encoding="unicode")) + "\n"
    urdf_name = urdf_name or Path(desc.path).name
    if out_dir.exists():
        raise ModelError(out_dir, "exists; refusing to replace it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        (tmp / "meshes").mkdir()
        for rel, (v, f) in meshes.items():
            lines = [f"v {_fmt(a)} {_fmt(b)} {_fmt(c)}" for a, b, c in v]
            lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
            (tmp / rel).write_text("\n".join(lines) + "\n", encoding="utf-8")
        (tmp / urdf_name).write_text(text, encoding="utf-8")
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / urdf_name
