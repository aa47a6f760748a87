#!/usr/bin/env python
"""Generate the subject models shipped in ``assets/``.

Three URDF models of an adult male are written, each with its triangle meshes (ASCII OBJ):

* ``upper_body/``: a fixed torso, a 2-dof neck and head, and two 4-dof arms whose forearm
  mesh includes the wrist and a flat hand (the paper's forearm model); 10 dof.
* ``head_neck/``: the feeding-device case study: a fixed upper chest, a 3-dof neck, the
  same head and a chin landmark.
* ``full_body/``: the whole body, free in the room: a pelvis on six root joints, a 3-dof
  lumbar joint, the neck and head, arms with a pronation joint, legs and feet; 31 dof.

Every mesh is a loft of star-shaped cross-sections (rings of vertices joined by quads,
closed by end caps), so it is watertight, outward-oriented and free of self-intersections
by construction; the script checks all three before writing. The output is deterministic:
running it twice gives byte-identical files.

Usage::

    python scripts/make_assets.py            # rewrites assets/ next to this script's repository
    python scripts/make_assets.py --out DIR  # writes DIR/upper_body, DIR/head_neck, DIR/full_body, DIR/README.md

Frames: z up, metres, the subject faces +x, y is the subject's left.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["loft", "build_models", "write_models", "main"]

# ----------------------------------------------------------------------------------------
# Dimensions (metres). Change them here and re-run the script.
# ----------------------------------------------------------------------------------------

SHOULDER = (0.0, 0.19, 0.47)  # left shoulder centre in the torso frame (right: y -> -y)
NECK_BASE_Z = 0.55  # neck_flex joint, on the torso centreline
NECK_LENGTH = 0.08  # neck_flex -> neck_rot
UPPER_ARM_LENGTH = 0.30
UPPER_ARM_RADII = (0.052, 0.042)  # shoulder, elbow
FOREARM_LENGTH = 0.26  # elbow -> wrist
FOREARM_RADII = (0.042, 0.028)  # elbow, wrist (mean radius at the wrist)
HAND_LENGTH = 0.19  # wrist -> tip of the middle finger
HAND_WIDTH = 0.085
HAND_THICKNESS = 0.028
HEAD_SIZE = (0.19, 0.15, 0.23)  # depth (x), width (y), height (z) of the skull ellipsoid
HEAD_CENTRE = (0.012, 0.0, 0.065)  # skull centre in the head frame (origin at neck_rot)

EFFORT = 100.0  # N m, nominal (URDF requires it)
VELOCITY = 6.0  # rad/s, nominal

LIMITS = {
    "neck_flex": (-0.8, 1.0),
    "neck_lat": (-0.7, 0.7),
    "neck_rot": (-1.3, 1.3),
    "shoulder_flex": (-1.0, 3.0),
    "shoulder_abd": (-0.5, 2.8),
    "shoulder_rot": (-1.6, 1.6),
    "elbow": (0.0, 2.6),
}

DECIMALS = 6  # vertex coordinates in the OBJ files

# ----------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------


def pchip(x: np.ndarray, y: np.ndarray, xq: np.ndarray) -> np.ndarray:
    """Shape-preserving piecewise-cubic (Fritsch-Carlson) interpolation of ``y(x)`` at ``xq``.

    Args:
        x: (K,) strictly increasing knots.
        y: (K,) values at the knots.
        xq: (Q,) query points inside ``[x[0], x[-1]]``.

    Returns:
        (Q,) interpolated values; no overshoot between knots.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    h = np.diff(x)
    d = np.diff(y) / h
    m = np.zeros_like(y)
    m[0], m[-1] = d[0], d[-1]
    for k in range(1, len(x) - 1):
        if d[k - 1] * d[k] > 0.0:
            w1, w2 = 2.0 * h[k] + h[k - 1], h[k] + 2.0 * h[k - 1]
            m[k] = (w1 + w2) / (w1 / d[k - 1] + w2 / d[k])
    i = np.clip(np.searchsorted(x, xq, side="right") - 1, 0, len(x) - 2)
    t = (xq - x[i]) / h[i]
    t2, t3 = t * t, t * t * t
    return (
        (2 * t3 - 3 * t2 + 1) * y[i]
        + (t3 - 2 * t2 + t) * h[i] * m[i]
        + (-2 * t3 + 3 * t2) * y[i + 1]
        + (t3 - t2) * h[i] * m[i + 1]
    )


def superellipse(a: float, b: float, n: float, angles: np.ndarray) -> np.ndarray:
    """Points of the superellipse ``|x/a|^n + |y/b|^n = 1`` at parameter ``angles``.

    Args:
        a, b: semi-axes along x and y.
        n: exponent (2 = ellipse, larger = boxier).
        angles: (M,) increasing parameters in ``[0, 2 pi)``.

    Returns:
        (M, 2) points, counter-clockwise seen from +z, star-shaped about the origin.
    """
    c, s = np.cos(angles), np.sin(angles)
    e = 2.0 / n
    return np.stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e], axis=-1)


@dataclass(frozen=True)
class Section:
    """One planar cross-section of a loft, perpendicular to z.

    Attributes:
        z: height of the section plane.
        a, b: semi-axes along x and y.
        n: superellipse exponent.
        cx, cy: centre of the section.
        bump: optional radial factor ``f(angles) -> (M,)`` multiplying the radius (>= 0
            bumps keep the section star-shaped).
    """

    z: float
    a: float
    b: float
    n: float = 2.0
    cx: float = 0.0
    cy: float = 0.0
    bump: Callable[[np.ndarray], np.ndarray] | None = field(default=None, compare=False)

    def ring(self, angles: np.ndarray) -> np.ndarray:
        """Vertices of the section: (M, 3)."""
        p = superellipse(self.a, self.b, self.n, angles)
        if self.bump is not None:
            p = p * self.bump(angles)[:, None]
        return np.concatenate([p + [self.cx, self.cy], np.full((len(angles), 1), self.z)], axis=1)


def loft(
    sections: Sequence[np.ndarray],
    start_apex: np.ndarray | None = None,
    end_apex: np.ndarray | None = None,
) -> trimesh.Trimesh:
    """Join rings of vertices into a closed triangle mesh.

    Consecutive rings are joined by quads (two triangles each); each end is closed by a
    fan to ``start_apex`` / ``end_apex`` (default: the centroid of the end ring, a flat cap).
    The faces are oriented so that the normals point outwards (positive volume).

    Args:
        sections: K >= 2 rings, each (M, 3), all with the same M >= 3 and the same
            circulation; ring k's vertex j is joined to ring k+1's vertex j.
        start_apex: (3,) apex closing the first ring, or ``None``.
        end_apex: (3,) apex closing the last ring, or ``None``.

    Returns:
        A watertight mesh with ``K * M + 2`` vertices and ``2 * M * K`` faces.
    """
    rings = [np.asarray(r, float) for r in sections]
    k_rings, m = len(rings), len(rings[0])
    if k_rings < 2 or m < 3 or any(r.shape != (m, 3) for r in rings):
        raise ValueError("loft needs >= 2 rings of the same size (M >= 3)")
    first = rings[0].mean(axis=0) if start_apex is None else np.asarray(start_apex, float)
    last = rings[-1].mean(axis=0) if end_apex is None else np.asarray(end_apex, float)
    vertices = np.concatenate(rings + [first[None], last[None]], axis=0)
    s, e = k_rings * m, k_rings * m + 1
    j = np.arange(m)
    jn = (j + 1) % m
    faces = []
    for k in range(k_rings - 1):
        a, b = k * m + j, k * m + jn
        c, d = (k + 1) * m + jn, (k + 1) * m + j
        faces.append(np.stack([a, b, c], axis=1))
        faces.append(np.stack([a, c, d], axis=1))
    faces.append(np.stack([np.full(m, s), jn, j], axis=1))
    base = (k_rings - 1) * m
    faces.append(np.stack([np.full(m, e), base + j, base + jn], axis=1))
    faces = np.concatenate(faces, axis=0)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if mesh.volume < 0:
        mesh = trimesh.Trimesh(vertices, faces[:, ::-1].copy(), process=False)
    return mesh


def resample_profile(
    knots_z: Sequence[float], knots: dict[str, Sequence[float]], n_rings: int
) -> list[dict[str, float]]:
    """Smoothly interpolate a lofted profile and place rings evenly along its arc length.

    Args:
        knots_z: (K,) increasing heights of the profile knots.
        knots: per-parameter (K,) knot values (``a``, ``b``, ``n``, ``cx`` ...).
        n_rings: number of rings wanted, end knots included.

    Returns:
        ``n_rings`` dicts with ``z`` and every parameter, ordered by increasing z.
    """
    zs = np.linspace(knots_z[0], knots_z[-1], 4001)
    vals = {k: pchip(knots_z, v, zs) for k, v in knots.items()}
    shape = [vals[k] for k in ("a", "b", "cx", "cy") if k in vals]
    steps = np.diff(zs) ** 2 + sum(np.diff(v) ** 2 for v in shape)
    arc = np.concatenate([[0.0], np.cumsum(np.sqrt(steps))])
    zq = np.interp(np.linspace(0.0, arc[-1], n_rings), arc, zs)
    return [
        {"z": float(z), **{k: float(pchip(knots_z, v, np.array([z]))[0]) for k, v in knots.items()}}
        for z in zq
    ]


def dome(
    centre_z: float, radius_a: float, radius_b: float, height: float, sign: int, n_rings: int, **extra
) -> list[dict[str, float]]:
    """Rings of a half-ellipsoid cap, ordered from its base (at ``centre_z``) towards its apex.

    Args:
        centre_z: height of the cap's base plane.
        radius_a, radius_b: semi-axes of the base.
        height: distance from the base to the apex.
        sign: +1 for a cap above the base, -1 below.
        n_rings: rings strictly between the base and the apex (the base ring included).
        extra: constant section parameters (``n``, ``cx``...).

    Returns:
        Ring parameter dicts; the apex is at ``centre_z + sign * height``.
    """
    phis = np.linspace(0.0, np.pi / 2, n_rings + 1)[:-1]
    return [
        {
            "z": centre_z + sign * height * np.sin(p),
            "a": radius_a * np.cos(p),
            "b": radius_b * np.cos(p),
            **extra,
        }
        for p in phis
    ]


def star_check(ring: np.ndarray, centre: np.ndarray) -> None:
    """Raise unless a planar ring is strictly star-shaped (monotone angle) about ``centre``."""
    d = ring[:, :2] - centre[:2]
    ang = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    steps = np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))
    if not (np.all(steps > 0) or np.all(steps < 0)):
        raise AssertionError("a cross-section is not star-shaped")


def loft_sections(
    rows: Sequence[dict],
    m: int,
    start_apex=None,
    end_apex=None,
    bump_of: Callable[[dict], Callable | None] | None = None,
    angles: np.ndarray | None = None,
) -> trimesh.Trimesh:
    """Loft planar superelliptical sections given as parameter dicts (see :class:`Section`)."""
    angles = 2 * np.pi * np.arange(m) / m if angles is None else angles
    rings = []
    for r in rows:
        sec = Section(
            z=r["z"],
            a=r["a"],
            b=r["b"],
            n=r.get("n", 2.0),
            cx=r.get("cx", 0.0),
            cy=r.get("cy", 0.0),
            bump=None if bump_of is None else bump_of(r),
        )
        ring = sec.ring(angles)
        star_check(ring, np.array([sec.cx, sec.cy]))
        rings.append(ring)
    return loft(rings, start_apex, end_apex)


def mirror_y(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Mirror a mesh through the x-z plane (y -> -y), keeping the normals outward."""
    v = mesh.vertices * [1.0, -1.0, 1.0]
    return trimesh.Trimesh(v, mesh.faces[:, ::-1].copy(), process=False)


# ----------------------------------------------------------------------------------------
# Body parts (each in its link frame)
# ----------------------------------------------------------------------------------------


def torso_rows(chest_only: bool) -> list[dict]:
    """Profile of the trunk, pelvis (z=0) to the shoulder line (z~0.50), superelliptical."""
    # fmt: off
    if not chest_only:
        z = [-0.085, -0.07, -0.04, 0.00, 0.06, 0.12, 0.20, 0.28, 0.36, 0.42, 0.46, 0.49, 0.515, 0.535,
             0.548]
        a = [0.050, 0.078, 0.097, 0.105, 0.098, 0.091, 0.094, 0.104, 0.110, 0.108, 0.100, 0.088, 0.070,
             0.052, 0.030]
        b = [0.080, 0.118, 0.146, 0.160, 0.150, 0.137, 0.140, 0.151, 0.163, 0.170, 0.172, 0.160, 0.125,
             0.087, 0.050]
        n = [2.2, 2.3, 2.5, 2.6, 2.6, 2.5, 2.6, 2.7, 2.8, 2.8, 2.7, 2.6, 2.4, 2.2, 2.0]
        n_rings = 34
    else:  # upper chest and shoulders of the head-and-neck model, wider caps (no arms)
        z = [0.262, 0.268, 0.28, 0.36, 0.42, 0.455, 0.485, 0.512, 0.535, 0.548]
        a = [0.080, 0.096, 0.104, 0.110, 0.108, 0.102, 0.090, 0.072, 0.052, 0.030]
        b = [0.120, 0.140, 0.151, 0.166, 0.190, 0.205, 0.190, 0.140, 0.087, 0.050]
        n = [2.7, 2.7, 2.7, 2.8, 2.8, 2.7, 2.6, 2.4, 2.2, 2.0]
        n_rings = 28
    # fmt: on
    return resample_profile(z, {"a": a, "b": b, "n": n}, n_rings)


def make_torso(chest_only: bool = False) -> trimesh.Trimesh:
    """Tapered superelliptical trunk with rounded shoulder caps (link ``torso``, pelvis origin)."""
    rows = torso_rows(chest_only)
    top = np.array([0.0, 0.0, rows[-1]["z"] + 0.004])
    return loft_sections(rows, 40, end_apex=top)


def make_neck() -> trimesh.Trimesh:
    """Neck (link ``neck``): a slightly forward-leaning tube whose lower end is a ball centred
    on the neck_flex / neck_lat axes, so that bending never exposes a cut edge at the torso."""
    z = [0.0, 0.04, 0.085, 0.125]
    a = [0.052, 0.049, 0.050, 0.052]
    b = [0.056, 0.053, 0.054, 0.056]
    cx = [0.0, 0.002, 0.006, 0.010]
    rows = dome(0.0, a[0], b[0], a[0], -1, 8)[::-1][:-1]
    rows += resample_profile(z, {"a": a, "b": b, "cx": cx}, 16)
    return loft_sections(rows, 36, start_apex=[0.0, 0.0, -a[0]])


def _gauss(x: np.ndarray, mu: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - mu) / sigma) ** 2)


def head_radius(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Distance from the skull centre to the head surface along (azimuth, elevation).

    An ellipsoid ``HEAD_SIZE`` with a narrower jaw, a flatter back of the lower head, a
    nose, a chin and ears; star-shaped about ``HEAD_CENTRE`` by construction.
    """
    ux, uy, uz = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)
    ra, rb, rc = (s / 2 for s in HEAD_SIZE)
    low = np.clip(-uz, 0.0, 1.0) ** 1.5
    back = np.clip(-ux, 0.0, 1.0)
    rb = rb * (1.0 - 0.24 * low)  # jaw narrower than the cranium
    ra = ra * (1.0 - 0.22 * low * back)  # the neck enters behind the jaw
    r = 1.0 / np.sqrt((ux / ra) ** 2 + (uy / rb) ** 2 + (uz / rc) ** 2)
    daz = np.angle(np.exp(1j * az))  # azimuth in (-pi, pi], 0 = straight ahead
    r = r + 0.024 * _gauss(daz, 0.0, 0.085) * _gauss(el, -0.20, 0.13) * (1 + 0.6 * np.clip(el + 0.2, 0, 1))
    r = r + 0.018 * _gauss(daz, 0.0, 0.24) * _gauss(el, -0.92, 0.14)  # chin
    r = r + 0.006 * _gauss(daz, 0.0, 0.45) * _gauss(el, 0.28, 0.12)  # brow
    for side in (np.pi / 2, -np.pi / 2):  # ears
        r = r + 0.011 * _gauss(np.angle(np.exp(1j * (az - side))), 0.0, 0.13) * _gauss(el, -0.02, 0.2)
    return r


def make_head() -> tuple[trimesh.Trimesh, np.ndarray]:
    """Head mesh (link ``head``) and the chin landmark, both in the head frame."""
    m, k_rings = 40, 34
    t = 2 * np.pi * np.arange(m) / m
    az = t - 0.45 * np.sin(t)  # denser towards the face (az = 0)
    els = np.linspace(-np.pi / 2, np.pi / 2, k_rings + 2)[1:-1]
    c = np.array(HEAD_CENTRE)
    rings = []
    for el in els:
        r = head_radius(az, np.full_like(az, el))
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], axis=1)
        rings.append(c + r[:, None] * d)
    bottom = c + [0.0, 0.0, -head_radius(np.zeros(1), np.full(1, -np.pi / 2))[0]]
    top = c + [0.0, 0.0, head_radius(np.zeros(1), np.full(1, np.pi / 2))[0]]
    mesh = loft(rings, bottom, top)
    # Chin landmark: the midline surface point that protrudes most forward-and-down.
    el = np.linspace(-np.pi / 2, 0.0, 20001)
    r = head_radius(np.zeros_like(el), el)
    x, z = c[0] + r * np.cos(el), c[2] + r * np.sin(el)
    i = int(np.argmax(x - z))
    chin = np.array([x[i], 0.0, z[i]])
    return mesh, chin


def make_upper_arm() -> trimesh.Trimesh:
    """Right upper arm (link ``r_upper_arm``): shoulder ball, tapering shaft, elbow ball; along -z."""
    r0, r1 = UPPER_ARM_RADII
    length = UPPER_ARM_LENGTH
    rows = dome(0.0, r0, r0, r0, +1, 8)[::-1]  # top cap, apex first
    rows = rows[:-1]  # the base ring is the shaft's first ring
    for s in np.linspace(0.0, 1.0, 14):
        r = r0 + (r1 - r0) * (3 * s * s - 2 * s**3)
        bulge = 1.0 + 0.07 * np.sin(np.pi * s) ** 2  # biceps/triceps: deeper than wide
        rows.append({"z": -length * s, "a": r * bulge, "b": r * (1.0 - 0.03 * np.sin(np.pi * s) ** 2)})
    rows += dome(-length, r1, r1, r1, -1, 8)[1:]
    rows = rows[::-1]  # increasing z
    return loft_sections(rows, 32, start_apex=[0.0, 0.0, -length - r1], end_apex=[0.0, 0.0, r0])


def make_forearm_hand() -> tuple[trimesh.Trimesh, np.ndarray]:
    """Right forearm, wrist and flat hand as ONE mesh (link ``r_forearm``), and the fingertip.

    At q = 0 the arm hangs with the palm facing the thigh (+y for the right arm), the thumb
    forward (+x); the fingers are together.
    """
    r0, rw = FOREARM_RADII
    lf, lh = FOREARM_LENGTH, HAND_LENGTH
    hw, ht = HAND_WIDTH / 2, HAND_THICKNESS / 2
    tip_z = -(lf + lh)
    # forearm + hand knots (z decreasing): semi-axes a (x, thumb side), b (y, palm normal)
    # fmt: off
    z = [0.0, -0.04, -0.09, -0.16, -0.22, -lf, -lf - 0.022, -lf - 0.05, -lf - 0.10, -lf - 0.125,
         -lf - 0.15, -lf - 0.168]
    a = [r0, 0.046, 0.044, 0.037, 0.032, rw * 1.12, 0.036, hw, hw * 0.995, hw * 0.95, hw * 0.86, hw * 0.76]
    b = [r0, 0.045, 0.041, 0.031, 0.025, rw * 0.80, 0.018, ht, ht * 0.95, ht * 0.85, ht * 0.78, ht * 0.74]
    n = [2.0, 2.0, 2.0, 2.0, 2.1, 2.2, 2.5, 2.9, 3.0, 3.0, 2.8, 2.6]
    # fmt: on
    rows = resample_profile(z[::-1], {"a": a[::-1], "b": b[::-1], "n": n[::-1]}, 30)[::-1]
    # fingertip cap: a half-ellipse from the last knot to the tip of the middle finger
    rows += dome(z[-1], a[-1], b[-1], z[-1] - tip_z, -1, 7, n=2.6)[1:]
    rows = rows[::-1]  # increasing z
    top = dome(0.0, r0, r0, r0, +1, 7)[1:]
    rows = rows + top

    def thumb(r: dict) -> Callable[[np.ndarray], np.ndarray] | None:
        zz = r["z"]
        if not (-lf - 0.09 < zz < -lf + 0.005):
            return None
        w = _gauss(np.array(zz), -lf - 0.04, 0.017)
        return lambda ang: 1.0 + 0.28 * w * _gauss(np.angle(np.exp(1j * (ang - 0.35))), 0.0, 0.32)

    mesh = loft_sections(rows, 32, start_apex=[0.0, 0.0, tip_z], end_apex=[0.0, 0.0, r0], bump_of=thumb)
    return mesh, np.array([0.0, 0.0, tip_z])


# ----------------------------------------------------------------------------------------
# URDF writing
# ----------------------------------------------------------------------------------------


def fmt(x: float) -> str:
    """Deterministic short decimal for a float (no ``-0``)."""
    v = round(float(x), DECIMALS) + 0.0
    s = f"{v:.{DECIMALS}f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def vec(v: Sequence[float]) -> str:
    return " ".join(fmt(x) for x in v)


@dataclass
class Urdf:
    """A tiny URDF writer: links and joints are emitted in the order they are added."""

    name: str
    items: list[str] = field(default_factory=list)

    def link(self, name: str, mesh: str | None = None, comment: str | None = None) -> None:
        lines = []
        if comment:
            lines.append(f"  <!-- {comment} -->")
        if mesh is None:
            lines.append(f'  <link name="{name}"/>')
        else:
            lines += [
                f'  <link name="{name}">',
                "    <visual>",
                '      <origin xyz="0 0 0" rpy="0 0 0"/>',
                f'      <geometry><mesh filename="{mesh}"/></geometry>',
                "    </visual>",
                "  </link>",
            ]
        self.items.append("\n".join(lines))

    def joint(
        self,
        name: str,
        kind: str,
        parent: str,
        child: str,
        xyz: Sequence[float],
        axis: Sequence[float] | None = None,
        limit: tuple[float, float] | None = None,
    ) -> None:
        lines = [
            f'  <joint name="{name}" type="{kind}">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{child}"/>',
            f'    <origin xyz="{vec(xyz)}" rpy="0 0 0"/>',
        ]
        if axis is not None:
            lines.append(f'    <axis xyz="{vec(axis)}"/>')
        if limit is not None:
            lines.append(
                f'    <limit lower="{fmt(limit[0])}" upper="{fmt(limit[1])}" '
                f'effort="{fmt(EFFORT)}" velocity="{fmt(VELOCITY)}"/>'
            )
        lines.append("  </joint>")
        self.items.append("\n".join(lines))

    def text(self) -> str:
        head = [
            '<?xml version="1.0"?>',
            "<!-- Generated by scripts/make_assets.py; edit that script, not this file. -->",
            "<!-- Frames: z up, metres; the subject faces +x, y is the subject's left. -->",
            f'<robot name="{self.name}">',
        ]
        return "\n".join(head + self.items + ["</robot>", ""])


def add_arm(u: Urdf, side: str) -> None:
    """Add one arm (``side`` = "r" or "l") to a URDF under ``torso``."""
    sy = -1.0 if side == "r" else 1.0
    p = f"{side}_"
    u.joint(
        p + "shoulder_flex",
        "revolute",
        "torso",
        p + "shoulder_flex_link",
        (SHOULDER[0], sy * SHOULDER[1], SHOULDER[2]),
        (0, -1, 0),
        LIMITS["shoulder_flex"],
    )
    u.link(p + "shoulder_flex_link")
    u.joint(
        p + "shoulder_abd",
        "revolute",
        p + "shoulder_flex_link",
        p + "shoulder_abd_link",
        (0, 0, 0),
        (sy, 0, 0),
        LIMITS["shoulder_abd"],
    )
    u.link(p + "shoulder_abd_link")
    u.joint(
        p + "shoulder_rot",
        "revolute",
        p + "shoulder_abd_link",
        p + "upper_arm",
        (0, 0, 0),
        (0, 0, -sy),
        LIMITS["shoulder_rot"],
    )
    u.link(p + "upper_arm", f"meshes/{p}upper_arm.obj")
    u.joint(
        p + "elbow",
        "revolute",
        p + "upper_arm",
        p + "forearm",
        (0, 0, -UPPER_ARM_LENGTH),
        (0, -1, 0),
        LIMITS["elbow"],
    )
    u.link(p + "forearm", f"meshes/{p}forearm.obj", "forearm, wrist and hand: one rigid part")
    u.joint(
        p + "fingertip_joint",
        "fixed",
        p + "forearm",
        p + "fingertip",
        (0, 0, -(FOREARM_LENGTH + HAND_LENGTH)),
    )
    u.link(p + "fingertip", comment="landmark: tip of the middle finger")


def obj_text(mesh: trimesh.Trimesh, title: str) -> str:
    """ASCII OBJ with fixed-precision vertices (deterministic)."""
    v = np.round(np.asarray(mesh.vertices, float), DECIMALS) + 0.0
    lines = [
        f"# {title}",
        "# Generated by scripts/make_assets.py; metres, link frame.",
        f"# {len(v)} vertices, {len(mesh.faces)} faces",
    ]
    lines += [f"v {x:.{DECIMALS}f} {y:.{DECIMALS}f} {z:.{DECIMALS}f}" for x, y, z in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces)]
    return "\n".join(lines) + "\n"


def validate(mesh: trimesh.Trimesh, name: str) -> None:
    """Raise unless the mesh (after rounding to the written precision) is a clean closed solid."""
    v = np.round(np.asarray(mesh.vertices, float), DECIMALS)
    m = trimesh.Trimesh(v, mesh.faces, process=False)
    problems = []
    if len(np.unique(v, axis=0)) != len(v):
        problems.append("duplicate vertices")
    if not m.is_watertight:
        problems.append("not watertight")
    if not m.is_winding_consistent:
        problems.append("inconsistent winding")
    if not m.volume > 0:
        problems.append("non-positive volume")
    if m.area_faces.min() < 1e-8:
        problems.append(f"degenerate face (area {m.area_faces.min():.2e})")
    if not 1000 <= len(m.faces) <= 3000:
        problems.append(f"{len(m.faces)} faces")
    if problems:
        raise AssertionError(f"{name}: " + ", ".join(problems))


# ----------------------------------------------------------------------------------------
# The full body: a free root, a lumbar joint, legs and feet
# ----------------------------------------------------------------------------------------

HIP = (0.0, 0.085, 0.0)  # left hip joint centre in the pelvis frame (right: y -> -y)
LUMBAR_Z = 0.10  # lumbar joint above the pelvis origin (the mid-point of the hip centres)
THIGH_LENGTH = 0.43  # hip -> knee
THIGH_RADII = (0.078, 0.050)  # hip, knee
SHANK_LENGTH = 0.42  # knee -> ankle
ANKLE_HEIGHT = 0.075  # ankle joint centre above the sole
FOOT_EXTENT = (-0.055, 0.205)  # heel and toe tip along the foot's x axis (ankle at 0)
HIP_HEIGHT = ANKLE_HEIGHT + SHANK_LENGTH + THIGH_LENGTH  # pelvis origin above the floor at q = 0
ROOT_RANGE_M = 5.0  # horizontal travel of the pelvis either way from the floor origin

#: Limits of the full body's anatomical joints (radians): normal ranges of motion of adults as
#: published by the American Academy of Orthopaedic Surgeons (Joint Motion: Method of Measuring
#: and Recording, 1965), rounded; the shoulder and neck are those of the upper body. The root's
#: limits are not anatomical: they keep the Euler chain away from its singularity (see README).
FULL_LIMITS = {
    "pelvis_tx": (-ROOT_RANGE_M, ROOT_RANGE_M),
    "pelvis_ty": (-ROOT_RANGE_M, ROOT_RANGE_M),
    "pelvis_tz": (-0.9, 0.5),
    "pelvis_tilt": (-1.2, 1.2),
    "pelvis_list": (-0.8, 0.8),
    "lumbar_flex": (-0.44, 1.4),  # extension 25 deg, flexion 80 deg (thoracolumbar)
    "lumbar_lat": (-0.61, 0.61),  # lateral bend 35 deg
    "lumbar_rot": (-0.79, 0.79),  # rotation 45 deg
    "pronation": (-1.4, 1.4),  # supination 80 deg, pronation 80 deg
    "hip_flex": (-0.52, 2.09),  # extension 30 deg, flexion 120 deg
    "hip_abd": (-0.52, 0.79),  # adduction 30 deg, abduction 45 deg
    "hip_rot": (-0.79, 0.79),  # external / internal rotation 45 deg
    "knee": (0.0, 2.36),  # flexion 135 deg
    "ankle": (-0.87, 0.35),  # plantar flexion 50 deg, dorsiflexion 20 deg
}


def make_pelvis() -> trimesh.Trimesh:
    """Pelvis (link ``pelvis``, origin at the mid-point of the hip centres): from the crotch to
    above the iliac crests, where the trunk's rounded lower end overlaps it."""
    # fmt: off
    z = [-0.105, -0.09, -0.06, -0.02, 0.02, 0.06, 0.10, 0.14, 0.165]
    a = [0.040, 0.072, 0.094, 0.105, 0.104, 0.098, 0.093, 0.088, 0.062]
    b = [0.070, 0.118, 0.148, 0.160, 0.158, 0.150, 0.140, 0.132, 0.094]
    n = [2.2, 2.3, 2.5, 2.6, 2.6, 2.6, 2.5, 2.5, 2.3]
    # fmt: on
    rows = resample_profile(z, {"a": a, "b": b, "n": n}, 24)
    return loft_sections(rows, 40, start_apex=[0.0, 0.0, z[0] - 0.004], end_apex=[0.0, 0.0, z[-1] + 0.006])


def make_trunk() -> trimesh.Trimesh:
    """Trunk of the full body (link ``torso``, origin at the lumbar joint): the upper body's
    torso above the waist, closed below by a rounded end inside the pelvis, so that bending
    the lumbar joint never opens a gap."""
    # fmt: off
    z = [0.06, 0.12, 0.20, 0.28, 0.36, 0.42, 0.46, 0.49, 0.515, 0.535, 0.548]
    a = [0.098, 0.091, 0.094, 0.104, 0.110, 0.108, 0.100, 0.088, 0.070, 0.052, 0.030]
    b = [0.150, 0.137, 0.140, 0.151, 0.163, 0.170, 0.172, 0.160, 0.125, 0.087, 0.050]
    n = [2.6, 2.5, 2.6, 2.7, 2.8, 2.8, 2.7, 2.6, 2.4, 2.2, 2.0]
    # fmt: on
    z = [v - LUMBAR_Z for v in z]
    rows = dome(z[0], a[0], b[0], 0.05, -1, 8, n=n[0])[::-1][:-1]
    rows += resample_profile(z, {"a": a, "b": b, "n": n}, 28)
    return loft_sections(rows, 40, start_apex=[0.0, 0.0, z[0] - 0.05], end_apex=[0.0, 0.0, z[-1] + 0.004])


def make_thigh() -> trimesh.Trimesh:
    """Right thigh (link ``r_thigh``): hip ball, a shaft tapering to the knee, knee ball; along -z."""
    r0, r1 = THIGH_RADII
    length = THIGH_LENGTH
    rows = dome(0.0, r0, r0, r0, +1, 8)[::-1][:-1]
    for s in np.linspace(0.0, 1.0, 14):
        r = r0 + (r1 - r0) * (3 * s * s - 2 * s**3)
        front = 1.0 + 0.06 * np.sin(np.pi * s) ** 2  # the quadriceps: deeper than wide
        rows.append({"z": -length * s, "a": r * front, "b": r, "cx": 0.006 * np.sin(np.pi * s)})
    rows += dome(-length, r1, r1, r1, -1, 8)[1:]
    return loft_sections(rows[::-1], 32, start_apex=[0.0, 0.0, -length - r1], end_apex=[0.0, 0.0, r0])


def make_shank() -> trimesh.Trimesh:
    """Right shank (link ``r_shank``): knee ball, the calf bulging backwards, the ankle; along -z."""
    length = SHANK_LENGTH
    s = [0.0, 0.12, 0.30, 0.55, 0.80, 1.0]
    r = [0.050, 0.053, 0.057, 0.045, 0.036, 0.034]
    cx = [0.0, -0.004, -0.010, -0.006, 0.0, 0.0]
    zs = [-length * v for v in s][::-1]
    rows = dome(-length, r[-1], r[-1], r[-1], -1, 7)[::-1][:-1]
    rows += resample_profile(zs, {"a": r[::-1], "b": [0.94 * v for v in r[::-1]], "cx": cx[::-1]}, 16)
    rows += dome(0.0, r[0], 0.94 * r[0], r[0], +1, 7)[1:]
    return loft_sections(rows, 32, start_apex=[0.0, 0.0, -length - r[-1]], end_apex=[0.0, 0.0, r[0]])


def make_foot() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    """Right foot (link ``r_foot``, origin at the ankle centre), flat sole ``ANKLE_HEIGHT`` below
    the ankle, heel behind it and toes along +x; and its heel and toe-tip landmarks."""
    # fmt: off
    xs = [-0.050, -0.035, -0.010, 0.03, 0.08, 0.12, 0.155, 0.180, 0.195]
    hh = [0.030, 0.040, 0.046, 0.045, 0.036, 0.026, 0.020, 0.016, 0.012]  # half height
    hw = [0.030, 0.034, 0.036, 0.039, 0.045, 0.049, 0.047, 0.040, 0.028]  # half width
    # fmt: on
    heel_x, toe_x = FOOT_EXTENT
    # lofted along its own z (the foot's x), then turned: (x, y, z) -> (z, y, -x)
    cx = [ANKLE_HEIGHT - h for h in hh]
    rows = resample_profile(xs, {"a": hh, "b": hw, "cx": cx, "n": [2.5] * len(xs)}, 30)
    heel = np.array([ANKLE_HEIGHT - hh[0], 0.0, heel_x])
    toe = np.array([ANKLE_HEIGHT - hh[-1], 0.0, toe_x])
    mesh = loft_sections(rows, 32, start_apex=heel, end_apex=toe)
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    mesh = trimesh.Trimesh(mesh.vertices @ turn.T, mesh.faces, process=False)
    return mesh, turn @ heel, turn @ toe


@dataclass(frozen=True)
class JointSpec:
    """One joint of the full body, with what its positive direction means."""

    name: str
    kind: str
    parent: str
    child: str
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] | None = None
    limit: tuple[float, float] | None = None
    meaning: str = ""


def full_body_joints(head_top: np.ndarray, chin: np.ndarray, heel: np.ndarray, toe: np.ndarray) -> list[JointSpec]:
    """The full body's joints in file (= state) order, landmarks included."""
    L = FULL_LIMITS
    j = [
        JointSpec("pelvis_tx", "prismatic", "floor", "pelvis_tx_link", (0, 0, 0), (1, 0, 0), L["pelvis_tx"],
                  "forward (world +x)"),
        JointSpec("pelvis_ty", "prismatic", "pelvis_tx_link", "pelvis_ty_link", (0, 0, 0), (0, 1, 0),
                  L["pelvis_ty"], "to the left (world +y)"),
        JointSpec("pelvis_tz", "prismatic", "pelvis_ty_link", "pelvis_tz_link", (0, 0, HIP_HEIGHT), (0, 0, 1),
                  L["pelvis_tz"], "up (0 = standing height)"),
        JointSpec("pelvis_yaw", "continuous", "pelvis_tz_link", "pelvis_yaw_link", (0, 0, 0), (0, 0, 1), None,
                  "turn to the left (about world z)"),
        JointSpec("pelvis_tilt", "revolute", "pelvis_yaw_link", "pelvis_tilt_link", (0, 0, 0), (0, 1, 0),
                  L["pelvis_tilt"], "anterior tilt (pitch forward)"),
        JointSpec("pelvis_list", "revolute", "pelvis_tilt_link", "pelvis", (0, 0, 0), (1, 0, 0),
                  L["pelvis_list"], "list: the left hip up"),
        JointSpec("lumbar_flex", "revolute", "pelvis", "lumbar_flex_link", (0, 0, LUMBAR_Z), (0, 1, 0),
                  L["lumbar_flex"], "bend forward"),
        JointSpec("lumbar_lat", "revolute", "lumbar_flex_link", "lumbar_lat_link", (0, 0, 0), (1, 0, 0),
                  L["lumbar_lat"], "bend to the right"),
        JointSpec("lumbar_rot", "revolute", "lumbar_lat_link", "torso", (0, 0, 0), (0, 0, 1), L["lumbar_rot"],
                  "turn the chest to the left"),
        JointSpec("neck_flex", "revolute", "torso", "neck", (0, 0, NECK_BASE_Z - LUMBAR_Z), (0, 1, 0),
                  LIMITS["neck_flex"], "nod, chin down"),
        JointSpec("neck_rot", "revolute", "neck", "head", (0, 0, NECK_LENGTH), (0, 0, 1), LIMITS["neck_rot"],
                  "turn to the left"),
    ]  # fmt: skip
    for p, sy in (("r", -1.0), ("l", 1.0)):
        sh = (SHOULDER[0], sy * SHOULDER[1], SHOULDER[2] - LUMBAR_Z)
        j += [
            JointSpec(f"{p}_shoulder_flex", "revolute", "torso", f"{p}_shoulder_flex_link", sh, (0, -1, 0),
                      LIMITS["shoulder_flex"], "raise the arm forward"),
            JointSpec(f"{p}_shoulder_abd", "revolute", f"{p}_shoulder_flex_link", f"{p}_shoulder_abd_link",
                      (0, 0, 0), (sy, 0, 0), LIMITS["shoulder_abd"], "raise the arm sideways"),
            JointSpec(f"{p}_shoulder_rot", "revolute", f"{p}_shoulder_abd_link", f"{p}_upper_arm", (0, 0, 0),
                      (0, 0, -sy), LIMITS["shoulder_rot"], "internal rotation"),
            JointSpec(f"{p}_elbow", "revolute", f"{p}_upper_arm", f"{p}_elbow_link", (0, 0, -UPPER_ARM_LENGTH),
                      (0, -1, 0), LIMITS["elbow"], "flexion"),
            JointSpec(f"{p}_pronation", "revolute", f"{p}_elbow_link", f"{p}_forearm", (0, 0, 0), (0, 0, -sy),
                      L["pronation"], "pronation (the palm turns backwards)"),
        ]  # fmt: skip
    for p, sy in (("r", -1.0), ("l", 1.0)):
        j += [
            JointSpec(f"{p}_hip_flex", "revolute", "pelvis", f"{p}_hip_flex_link", (HIP[0], sy * HIP[1], HIP[2]),
                      (0, -1, 0), L["hip_flex"], "flexion (the thigh forward)"),
            JointSpec(f"{p}_hip_abd", "revolute", f"{p}_hip_flex_link", f"{p}_hip_abd_link", (0, 0, 0),
                      (sy, 0, 0), L["hip_abd"], "abduction (the thigh sideways, away)"),
            JointSpec(f"{p}_hip_rot", "revolute", f"{p}_hip_abd_link", f"{p}_thigh", (0, 0, 0), (0, 0, -sy),
                      L["hip_rot"], "internal rotation (the knee turns inwards)"),
            JointSpec(f"{p}_knee", "revolute", f"{p}_thigh", f"{p}_shank", (0, 0, -THIGH_LENGTH), (0, 1, 0),
                      L["knee"], "flexion"),
            JointSpec(f"{p}_ankle", "revolute", f"{p}_shank", f"{p}_foot", (0, 0, -SHANK_LENGTH), (0, -1, 0),
                      L["ankle"], "dorsiflexion (the toes up)"),
        ]  # fmt: skip
    lm = [JointSpec("head_top_joint", "fixed", "head", "head_top", tuple(head_top)),
          JointSpec("chin_joint", "fixed", "head", "chin", tuple(chin))]  # fmt: skip
    for p, sy in (("r", -1.0), ("l", 1.0)):
        lm += [
            JointSpec(f"{p}_shoulder_centre_joint", "fixed", "torso", f"{p}_shoulder_centre",
                      (SHOULDER[0], sy * SHOULDER[1], SHOULDER[2] - LUMBAR_Z)),
            JointSpec(f"{p}_elbow_centre_joint", "fixed", f"{p}_upper_arm", f"{p}_elbow_centre",
                      (0, 0, -UPPER_ARM_LENGTH)),
            JointSpec(f"{p}_wrist_centre_joint", "fixed", f"{p}_forearm", f"{p}_wrist_centre", (0, 0, -FOREARM_LENGTH)),
            JointSpec(f"{p}_fingertip_joint", "fixed", f"{p}_forearm", f"{p}_fingertip",
                      (0, 0, -(FOREARM_LENGTH + HAND_LENGTH))),
            JointSpec(f"{p}_hip_centre_joint", "fixed", "pelvis", f"{p}_hip_centre", (HIP[0], sy * HIP[1], HIP[2])),
            JointSpec(f"{p}_knee_centre_joint", "fixed", f"{p}_thigh", f"{p}_knee_centre", (0, 0, -THIGH_LENGTH)),
            JointSpec(f"{p}_ankle_centre_joint", "fixed", f"{p}_shank", f"{p}_ankle_centre", (0, 0, -SHANK_LENGTH)),
            JointSpec(f"{p}_heel_joint", "fixed", f"{p}_foot", f"{p}_heel", tuple(heel)),
            JointSpec(f"{p}_toe_joint", "fixed", f"{p}_foot", f"{p}_toe", tuple(toe)),
        ]  # fmt: skip
    return j + lm


#: Links of the full body that carry a mesh: link -> (mesh file, title).
FULL_MESHES = {
    "pelvis": ("pelvis.obj", "pelvis (root part)"),
    "torso": ("torso.obj", "trunk above the lumbar joint"),
    "neck": ("neck.obj", "neck"),
    "head": ("head.obj", "head"),
    "r_upper_arm": ("r_upper_arm.obj", "right upper arm"),
    "r_forearm": ("r_forearm.obj", "right forearm, wrist and hand"),
    "l_upper_arm": ("l_upper_arm.obj", "left upper arm"),
    "l_forearm": ("l_forearm.obj", "left forearm, wrist and hand"),
    "r_thigh": ("r_thigh.obj", "right thigh"),
    "r_shank": ("r_shank.obj", "right shank"),
    "r_foot": ("r_foot.obj", "right foot"),
    "l_thigh": ("l_thigh.obj", "left thigh"),
    "l_shank": ("l_shank.obj", "left shank"),
    "l_foot": ("l_foot.obj", "left foot"),
}


def head_top_point() -> np.ndarray:
    """The top of the skull in the head frame."""
    c = np.array(HEAD_CENTRE)
    return c + [0.0, 0.0, head_radius(np.zeros(1), np.full(1, np.pi / 2))[0]]


def build_full_body(head, chin, upper, forearm) -> tuple[dict[str, tuple[trimesh.Trimesh, str]], str, list[JointSpec]]:
    """The full body's meshes ``{relative path: (mesh, title)}``, its URDF text and its joints."""
    thigh, shank = make_thigh(), make_shank()
    foot, heel, toe = make_foot()
    right = {"pelvis": make_pelvis(), "torso": make_trunk(), "neck": make_neck(), "head": head,
             "r_upper_arm": upper, "r_forearm": forearm, "r_thigh": thigh, "r_shank": shank, "r_foot": foot}
    for name in ("upper_arm", "forearm", "thigh", "shank", "foot"):
        right[f"l_{name}"] = mirror_y(right[f"r_{name}"])
    meshes = {f"full_body/meshes/{f}": (right[lk], title) for lk, (f, title) in FULL_MESHES.items()}
    joints = full_body_joints(head_top_point(), chin, heel, toe)
    u = Urdf("full_body")
    u.link("floor", comment="root: the floor origin; the free pelvis hangs from it by six joints")
    made = {"floor"}
    for spec in joints:
        u.joint(spec.name, spec.kind, spec.parent, spec.child, spec.xyz, spec.axis, spec.limit)
        if spec.child not in made:
            mesh = FULL_MESHES.get(spec.child)
            comment = "landmark" if spec.kind == "fixed" else None
            u.link(spec.child, None if mesh is None else f"meshes/{mesh[0]}", comment)
            made.add(spec.child)
    return meshes, u.text(), joints


# ----------------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------------


def build_models() -> dict[str, str]:
    """All output files as ``{relative path: text}``."""
    head, chin = make_head()
    upper, (forearm, tip) = make_upper_arm(), make_forearm_hand()
    meshes = {
        "upper_body/meshes/torso.obj": (make_torso(False), "torso (pelvis to shoulders)"),
        "upper_body/meshes/neck.obj": (make_neck(), "neck"),
        "upper_body/meshes/head.obj": (head, "head"),
        "upper_body/meshes/r_upper_arm.obj": (upper, "right upper arm"),
        "upper_body/meshes/r_forearm.obj": (forearm, "right forearm, wrist and hand"),
        "upper_body/meshes/l_upper_arm.obj": (mirror_y(upper), "left upper arm"),
        "upper_body/meshes/l_forearm.obj": (mirror_y(forearm), "left forearm, wrist and hand"),
        "head_neck/meshes/chest.obj": (make_torso(True), "upper chest and shoulders"),
        "head_neck/meshes/neck.obj": (make_neck(), "neck"),
        "head_neck/meshes/head.obj": (head, "head"),
    }
    files = {}
    for path, (mesh, title) in meshes.items():
        validate(mesh, path)
        files[path] = obj_text(mesh, title)

    u = Urdf("upper_body")
    u.link("torso", "meshes/torso.obj", "root (fixed base); origin at the pelvis centre")
    u.joint("neck_flex", "revolute", "torso", "neck", (0, 0, NECK_BASE_Z), (0, 1, 0), LIMITS["neck_flex"])
    u.link("neck", "meshes/neck.obj")
    u.joint("neck_rot", "revolute", "neck", "head", (0, 0, NECK_LENGTH), (0, 0, 1), LIMITS["neck_rot"])
    u.link("head", "meshes/head.obj")
    u.joint("chin_joint", "fixed", "head", "chin", chin)
    u.link("chin", comment="landmark: lowest front point of the chin")
    add_arm(u, "r")
    add_arm(u, "l")
    files["upper_body/upper_body.urdf"] = u.text()

    h = Urdf("head_neck")
    h.link(
        "torso",
        "meshes/chest.obj",
        "root (fixed base): upper chest and shoulders; origin at the pelvis centre",
    )
    h.joint(
        "neck_flex",
        "revolute",
        "torso",
        "neck_flex_link",
        (0, 0, NECK_BASE_Z),
        (0, 1, 0),
        LIMITS["neck_flex"],
    )
    h.link("neck_flex_link")
    h.joint("neck_lat", "revolute", "neck_flex_link", "neck", (0, 0, 0), (1, 0, 0), LIMITS["neck_lat"])
    h.link("neck", "meshes/neck.obj")
    h.joint("neck_rot", "revolute", "neck", "head", (0, 0, NECK_LENGTH), (0, 0, 1), LIMITS["neck_rot"])
    h.link("head", "meshes/head.obj")
    h.joint("chin_joint", "fixed", "head", "chin", chin)
    h.link("chin", comment="landmark: lowest front point of the chin")
    files["head_neck/head_neck.urdf"] = h.text()

    full_meshes, full_urdf, full_joints = build_full_body(head, chin, upper, forearm)
    for path, (mesh, title) in full_meshes.items():
        validate(mesh, path)
        files[path] = obj_text(mesh, title)
    files["full_body/full_body.urdf"] = full_urdf
    meshes.update(full_meshes)

    faces = {p: len(m.faces) for p, (m, _) in meshes.items()}
    files["README.md"] = readme_text(chin, tip, faces, meshes, full_joints)
    return files


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub markdown table; the first column is set as code."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        first = ", ".join(f"`{x}`" for x in r[0].split(", "))
        lines.append("| " + " | ".join([first, *r[1:]]) + " |")
    return "\n".join(lines)


def full_body_readme(joints: Sequence[JointSpec]) -> str:
    """The README section of ``full_body/full_body.urdf``, from the same joint list as the file."""
    cols = ("joint", "type", "parent -> child", "origin (parent frame)", "axis", "positive", "limits")
    moving, marks = [], []
    for j in joints:
        origin = "0" if not any(j.xyz) else "(" + ", ".join(fmt(v) for v in j.xyz) + ")"
        if j.kind == "fixed":
            marks.append(f"`{j.child}` (on `{j.parent}` at {origin})")
            continue
        axis = "(" + ", ".join(fmt(v) for v in j.axis) + ")"
        unit = " m" if j.kind == "prismatic" else ""
        lim = "none" if j.limit is None else f"{fmt(j.limit[0])} .. {fmt(j.limit[1])}{unit}"
        moving.append((j.name, j.kind, f"{j.parent} -> {j.child}", origin, axis, j.meaning, lim))
    table = markdown_table(cols, moving)
    sx, sy, sz = SHOULDER
    return f"""## `full_body/full_body.urdf` ({len(moving)} dof)

The whole body of an average adult male ({fmt(HIP_HEIGHT + NECK_BASE_Z + NECK_LENGTH + head_top_point()[2])} m tall
standing), free in the room: the upper body's neck, head and arms (each with a forearm
pronation joint) on a trunk that bends at a lumbar joint, a pelvis, and two legs with feet.

**The free root.** URDF has no floating joint that every reader accepts, so the root link
`floor` (no geometry, the floor origin of the world: z = 0 is the floor) carries the pelvis by
three prismatic joints along the world axes, then three revolute joints: yaw about the world
vertical, then tilt about the turned left axis, then list about the tilted forward axis
(intrinsic z-y-x Euler angles). At q = 0 the subject stands upright on the floor, facing +x, the
pelvis origin (the mid-point of the hip centres) {fmt(HIP_HEIGHT)} m above the floor. The chain is
singular where the tilt reaches +/-90 degrees (yaw and list turn about the same axis); the tilt's
limits (+/-{fmt(FULL_LIMITS["pelvis_tilt"][1])} rad) keep it more than 20 degrees away. The yaw is
`continuous`: a subject who turns round keeps an unwrapped yaw (2 pi after one full turn), and
its outputs never jump by 2 pi.

{table}

Limits are the normal adult ranges of motion of the American Academy of Orthopaedic Surgeons
(*Joint Motion: Method of Measuring and Recording*, 1965), rounded: lumbar (thoracolumbar)
flexion 80 / extension 25 / lateral bend 35 / rotation 45 degrees, hip flexion 120 / extension
30 / abduction 45 / adduction 30 / rotation 45, knee flexion 135, ankle plantar flexion 50 /
dorsiflexion 20, forearm pronation and supination 80; the shoulders, elbows and neck keep the
upper body's limits. The legs' axes are chosen like the arms' so that each joint has the same
anatomical meaning on both sides; the left side is the mirror image of the right.

Links and frames (at q = 0, in the pelvis frame): `pelvis` origin at the mid-point of the hip
centres (0, +/-{fmt(HIP[1])}, {fmt(HIP[2])}); `torso` origin at the lumbar joint (0, 0, {fmt(LUMBAR_Z)}), its
mesh the upper body's trunk above the waist with a rounded lower end inside the pelvis; the
shoulders at (0, +/-{fmt(sy)}, {fmt(sz)}) and the neck base at (0, 0, {fmt(NECK_BASE_Z)}) as in the upper body;
`*_elbow_link` (no geometry) between the elbow and the pronation joint, whose axis is the
forearm's; `*_thigh` {fmt(THIGH_LENGTH)} m to the knee (radius {fmt(THIGH_RADII[0])} tapering to {fmt(THIGH_RADII[1])});
`*_shank` {fmt(SHANK_LENGTH)} m to the ankle, the calf bulging backwards; `*_foot` origin at the ankle
centre, a flat sole {fmt(ANKLE_HEIGHT)} m below it, from the heel ({fmt(FOOT_EXTENT[0])} m) to the toe tip
({fmt(FOOT_EXTENT[1])} m) along +x. Links without geometry between the root's and the shoulders' and
hips' joints are named after the joint (`pelvis_tx_link`, `r_hip_flex_link`, ...).

Landmarks (links without geometry on fixed joints, reported in `links.csv` and written to the
TRC file): {", ".join(marks)}.
"""


def readme_text(chin: np.ndarray, tip: np.ndarray, faces: dict[str, int], meshes: dict, full_joints) -> str:
    lim = {k: f"{fmt(lo)} .. {fmt(hi)}" for k, (lo, hi) in LIMITS.items()}
    ext = {}
    for p, (m, _) in meshes.items():
        lo, hi = m.bounds
        ext[p] = " x ".join(f"{d:.3f}" for d in hi - lo)
    mesh_rows = "\n".join(f"| `{p}` | {faces[p]} | {ext[p]} |" for p in faces)
    sx, sy, sz = SHOULDER
    hx, hy, hz = HEAD_SIZE
    chin_world = np.array(chin) + [0.0, 0.0, NECK_BASE_Z + NECK_LENGTH]
    chin_s, tip_s, chin_w = (vec(v).replace(" ", ", ") for v in (chin, tip, chin_world))
    nb, nl, ua = fmt(NECK_BASE_Z), fmt(NECK_LENGTH), fmt(-UPPER_ARM_LENGTH)
    fwd, side, internal = (
        "raise the arm forward",
        "raise the arm sideways, away from the body",
        ("internal rotation (forearm towards the belly)"),
    )
    upper = [
        ("neck_flex", "revolute", "torso -> neck", f"(0, 0, {nb})", "(0, 1, 0)", "nod, chin down"),
        ("neck_rot", "revolute", "neck -> head", f"(0, 0, {nl})", "(0, 0, 1)", "turn to the left"),
    ]
    for p, s in (("r", -1), ("l", 1)):
        upper += [
            (f"{p}_shoulder_flex", "revolute", f"torso -> {p}_shoulder_flex_link",
             f"({fmt(sx)}, {fmt(s * sy)}, {fmt(sz)})", "(0, -1, 0)", fwd),
            (f"{p}_shoulder_abd", "revolute", f"{p}_shoulder_flex_link -> {p}_shoulder_abd_link", "0",
             f"({s}, 0, 0)", side),
            (f"{p}_shoulder_rot", "revolute", f"{p}_shoulder_abd_link -> {p}_upper_arm", "0",
             f"(0, 0, {-s})", internal),
            (f"{p}_elbow", "revolute", f"{p}_upper_arm -> {p}_forearm", f"(0, 0, {ua})", "(0, -1, 0)",
             "flexion"),
        ]  # fmt: skip
    upper = [r + (lim[r[0][2:] if r[0][:2] in ("r_", "l_") else r[0]],) for r in upper]
    upper += [("chin_joint", "fixed", "head -> chin", f"({chin_s})", "", "", ""),
              ("r_fingertip_joint, l_fingertip_joint", "fixed", "*_forearm -> *_fingertip", f"({tip_s})",
               "", "", "")]  # fmt: skip
    head = [
        ("neck_flex", "revolute", "torso -> neck_flex_link", f"(0, 0, {nb})", "(0, 1, 0)", "nod, chin down",
         lim["neck_flex"]),
        ("neck_lat", "revolute", "neck_flex_link -> neck", "0", "(1, 0, 0)",
         "lateral bend to the right (right ear towards the right shoulder)", lim["neck_lat"]),
        ("neck_rot", "revolute", "neck -> head", f"(0, 0, {nl})", "(0, 0, 1)", "turn to the left",
         lim["neck_rot"]),
        ("chin_joint", "fixed", "head -> chin", f"({chin_s})", "", "", ""),
    ]  # fmt: skip
    cols = ("joint", "type", "parent -> child", "origin (parent frame)", "axis", "positive", "limits (rad)")
    upper_table, head_table = (markdown_table(cols, rows) for rows in (upper, head))
    return f"""# Subject models

Generated by `scripts/make_assets.py` (numpy + trimesh, deterministic). Do not edit these
files by hand: change the dimensions at the top of the script and run

```
python scripts/make_assets.py              # rewrites assets/
python scripts/make_assets.py --out DIR    # writes the same files under DIR
```

`tests/test_assets.py` checks that a fresh run reproduces the committed files byte for byte.
From Python, `torchtrack.assets.upper_body_urdf()`, `torchtrack.assets.head_neck_urdf()` and
`torchtrack.assets.full_body_urdf()` give the paths (`asset_path(*parts)` for anything else).

The models describe an adult male. **Frames: z up, metres; the subject faces +x and y is
the subject's left.** Every joint origin has `rpy = 0`, so at q = 0 every link frame is
parallel to the root's frame. Meshes are in their link's frame, ASCII OBJ, watertight,
outward-oriented, lofts of smooth star-shaped cross-sections (no self-intersections).
Landmarks are small links on `fixed` joints, without geometry, so that they are reported
in `links.csv`.

## `upper_body/upper_body.urdf` (10 dof)

The model of the paper's arm experiments: a fixed torso, a neck and head, and two arms
whose forearm part includes the wrist and a flat hand (fingers together), as the paper's
forearm models do (the subject did not flex his wrists while the models were acquired).

{upper_table}

The non-fixed joints appear in the file in the order of the table (this is the order of
the state vector and of the columns of `joints.csv`). The shoulder is a 3-dof chain
flexion -> abduction -> axial rotation whose intermediate links (`*_shoulder_flex_link`,
`*_shoulder_abd_link`) have no geometry; all three axes pass through the shoulder centre.
The left arm is the mirror image of the right one (y -> -y), with the axes chosen so that
every joint has the same anatomical meaning on both sides. Effort ({fmt(EFFORT)}) and
velocity ({fmt(VELOCITY)}) limits are nominal.

Links and frames (at q = 0, in the torso frame):

- `torso`: root, fixed base; origin at the pelvis centre. Tapered superelliptical trunk from
  below the pelvis to the shoulder line (z ~ 0.50), about 0.34 m wide at the shoulders and
  0.22 m deep, with rounded shoulder caps.
- `neck`: origin at the base of the neck (0, 0, {fmt(NECK_BASE_Z)}); a tube about 0.11 m across.
- `head`: origin at the top of the neck (0, 0, {fmt(NECK_BASE_Z + NECK_LENGTH)}), the centre of
  `neck_rot`; skull about {fmt(hx)} x {fmt(hy)} x {fmt(hz)} m (depth x width x height) centred at
  {vec(HEAD_CENTRE).replace(" ", ", ")} in the head frame, with a nose, a chin, a brow and ears, so
  that its yaw is observable (no rotational symmetry).
- `chin`: the midline point of the chin that protrudes most forward-and-down, at
  ({chin_s}) in the head frame, ({chin_w}) in the torso frame.
- `r_upper_arm` / `l_upper_arm`: origin at the shoulder centre (0, -/+{fmt(sy)}, {fmt(sz)}); hangs
  along -z, {fmt(UPPER_ARM_LENGTH)} m to the elbow, radius {fmt(UPPER_ARM_RADII[0])} tapering to
  {fmt(UPPER_ARM_RADII[1])}, with rounded shoulder and elbow ends.
- `r_forearm` / `l_forearm`: origin at the elbow; ONE mesh with the forearm ({fmt(FOREARM_LENGTH)} m,
  radius {fmt(FOREARM_RADII[0])} tapering to about {fmt(FOREARM_RADII[1])}), the wrist and a flat hand
  ({fmt(HAND_LENGTH)} m long, {fmt(HAND_WIDTH)} m wide, {fmt(HAND_THICKNESS)} m thick, fingers together). At
  q = 0 the palm faces the thigh and the thumb points forward (+x).
- `r_fingertip` / `l_fingertip`: tip of the middle finger, ({tip_s}) in the
  forearm frame; at q = 0 at (0, -/+{fmt(sy)}, {fmt(sz - UPPER_ARM_LENGTH - FOREARM_LENGTH - HAND_LENGTH)})
  in the torso frame.

## `head_neck/head_neck.urdf` (3 dof)

The paper's case study (design of a head-controlled feeding device from the trajectory of
a point on the chin): a fixed `torso` that is only the upper chest and shoulders (mesh
`chest.obj`; same frame as above, origin at the pelvis centre, so the neck base is again at
z = {fmt(NECK_BASE_Z)}), a 3-dof neck and the same head and `chin` landmark.

{head_table}

{full_body_readme(full_joints)}

## Meshes

| file | faces | bounding box (m, link frame) |
|---|---|---|
{mesh_rows}
"""


def write_models(out: Path) -> list[Path]:
    """Write every file under ``out`` (creating folders); return the written paths."""
    written = []
    for rel, text in build_models().items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = Path(__file__).resolve().parent.parent / "assets"
    parser.add_argument("--out", type=Path, default=default, help=f"output folder (default: {default})")
    args = parser.parse_args(argv)
    paths = write_models(args.out)
    total = sum(p.stat().st_size for p in paths)
    print(f"wrote {len(paths)} files under {args.out} ({total / 1024:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
