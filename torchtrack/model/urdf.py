"""Safe reading of the subject model's URDF.

The URDF is parsed with :mod:`defusedxml` (no DTDs, no entities, no external
references) and checked completely before anything else sees it: every problem is a
:class:`~torchtrack.errors.ModelError` whose one-line message names the file. The
result is a tree of small frozen dataclasses in URDF order; its ``text`` is the exact
text that passed these checks, ready for ``pytorch_kinematics.build_chain_from_urdf``.

Mesh paths are resolved to absolute paths and must stay inside ``root`` (by default
the URDF's folder) unless ``allow_outside=True``. ``package://<pkg>/<rest>`` is looked
up as ``<urdf folder>/<rest>``, then ``<root>/<pkg>/<rest>``, then ``<root>/<rest>``;
``file://<path>`` is an absolute path (or relative to the URDF's folder).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from xml.etree.ElementTree import Element, ParseError

import defusedxml
import defusedxml.ElementTree as SafeET
import numpy as np

from torchtrack._files import is_inside, short_repr
from torchtrack.errors import ModelError

__all__ = [
    "UrdfOrigin",
    "MeshGeometry",
    "BoxGeometry",
    "CylinderGeometry",
    "SphereGeometry",
    "UrdfVisual",
    "UrdfLink",
    "UrdfJoint",
    "UrdfDescription",
    "JOINT_TYPES",
    "read_urdf",
    "rpy_matrix",
    "origin_matrix",
]

#: Largest URDF file read, bytes.
MAX_URDF_BYTES = 16 << 20
#: Largest length, offset or mesh scale in a URDF (metres): a subject fits in a few metres.
MAX_LENGTH_M = 1000.0
#: Largest magnitude of an origin's roll, pitch or yaw (radians).
MAX_ANGLE_RAD = 1000.0
#: Most joints from the root link to any link: a person needs about a dozen, a generated chain of
#: thousands is a hostile or broken file (recursive readers and per-level loops would pay for it).
MAX_CHAIN_DEPTH = 64

#: Joint types the model supports (``continuous`` is a revolute joint without limits).
JOINT_TYPES: tuple[str, ...] = ("revolute", "continuous", "prismatic", "fixed")


@dataclass(frozen=True)
class UrdfOrigin:
    """A URDF ``<origin>``: translation ``xyz`` (m) and roll-pitch-yaw ``rpy`` (rad)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MeshGeometry:
    """A mesh file: ``path`` absolute and resolved, ``filename`` as written in the URDF."""

    path: Path
    filename: str
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class BoxGeometry:
    """A box centred on its origin with edge lengths ``size`` (m)."""

    size: tuple[float, float, float]


@dataclass(frozen=True)
class CylinderGeometry:
    """A cylinder along its local z axis, centred on its origin."""

    radius: float
    length: float


@dataclass(frozen=True)
class SphereGeometry:
    """A sphere centred on its origin."""

    radius: float


Geometry = MeshGeometry | BoxGeometry | CylinderGeometry | SphereGeometry


@dataclass(frozen=True)
class UrdfVisual:
    """One ``<visual>`` element: its geometry placed at ``origin`` in the link frame."""

    origin: UrdfOrigin
    geometry: Geometry


@dataclass(frozen=True)
class UrdfLink:
    """A link and all its ``<visual>`` elements, in file order."""

    name: str
    visuals: tuple[UrdfVisual, ...] = ()


@dataclass(frozen=True)
class UrdfJoint:
    """A joint. ``axis`` is a unit vector in the joint frame; ``continuous`` has infinite limits."""

    name: str
    type: str
    parent: str
    child: str
    origin: UrdfOrigin
    axis: tuple[float, float, float]
    lower: float
    upper: float

    @property
    def is_fixed(self) -> bool:
        return self.type == "fixed"

    @property
    def is_revolute(self) -> bool:
        return self.type in ("revolute", "continuous")

    @property
    def is_prismatic(self) -> bool:
        return self.type == "prismatic"


@dataclass(frozen=True)
class UrdfDescription:
    """A validated URDF.

    Attributes:
        path: the URDF file (absolute).
        root: the folder mesh files may not leave (absolute, resolved).
        name: the ``<robot name>``.
        links: every link, in URDF order.
        joints: every joint, in URDF order.
        root_link: the one link that is no joint's child.
        text: the URDF text that passed the checks (without an XML declaration, so that
            lxml-based parsers accept it as a ``str``).
    """

    path: Path
    root: Path
    name: str
    links: tuple[UrdfLink, ...]
    joints: tuple[UrdfJoint, ...]
    root_link: str
    text: str

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(link.name for link in self.links)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Non-fixed joints, URDF order."""
        return tuple(j.name for j in self.joints if not j.is_fixed)

    @property
    def landmark_links(self) -> tuple[str, ...]:
        """Landmarks (a fingertip, the chin): links without geometry on fixed joints, carrying no
        further joint, in URDF order."""
        parents = {j.parent for j in self.joints}
        marks = {j.child for j in self.joints if j.is_fixed}
        return tuple(
            link.name for link in self.links if link.name in marks and link.name not in parents and not link.visuals
        )

    def link(self, name: str) -> UrdfLink:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    def joint(self, name: str) -> UrdfJoint:
        for joint in self.joints:
            if joint.name == name:
                return joint
        raise KeyError(name)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw to a rotation, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``: ``(3, 3)`` float64."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def origin_matrix(origin: UrdfOrigin) -> np.ndarray:
    """The homogeneous transform of a URDF ``<origin>``: ``(4, 4)`` float64."""
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(origin.rpy)
    T[:3, 3] = origin.xyz
    return T


_XML_DECL = re.compile(r"^\s*<\?xml[^>]*\?>", re.DOTALL)


class _Reader:
    """Holds the file being read so that every error names it."""

    def __init__(self, path: Path, root: Path, allow_outside: bool) -> None:
        self.path = path
        self.root = root
        self.allow_outside = allow_outside

    def fail(self, problem: str) -> ModelError:
        return ModelError(self.path, problem)

    # -- numbers ---------------------------------------------------------------------
    def floats(
        self, text: str | None, n: int, what: str, default: tuple[float, ...] | None = None, bound: float | None = None
    ):
        if text is None:
            if default is None:
                raise self.fail(f"{what} is missing")
            return default
        parts = text.split()
        if len(parts) != n:
            raise self.fail(f"{what} must have {n} number(s), got {short_repr(text)}")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            raise self.fail(f"{what} is not a number: {short_repr(text)}") from None
        if not all(math.isfinite(v) for v in values):
            raise self.fail(f"{what} is not finite: {short_repr(text)}")
        if bound is not None and not all(abs(v) <= bound for v in values):
            raise self.fail(f"{what} must lie within +-{bound:g}, got {short_repr(text)}")
        return values

    def positive(self, elem: Element, attr: str, what: str) -> float:
        (value,) = self.floats(elem.get(attr), 1, f"{what} {attr}", bound=MAX_LENGTH_M)
        if value <= 0.0:
            raise self.fail(f"{what} {attr} must be positive, got {value}")
        return value

    def origin(self, parent: Element, what: str) -> UrdfOrigin:
        elem = parent.find("origin")
        if elem is None:
            return UrdfOrigin()
        xyz = self.floats(elem.get("xyz"), 3, f"{what} origin xyz", (0.0, 0.0, 0.0), MAX_LENGTH_M)
        rpy = self.floats(elem.get("rpy"), 3, f"{what} origin rpy", (0.0, 0.0, 0.0), MAX_ANGLE_RAD)
        return UrdfOrigin(xyz, rpy)

    # -- meshes ----------------------------------------------------------------------
    def mesh_path(self, filename: str, what: str) -> Path:
        urdf_dir = self.path.parent
        if filename.startswith("package://"):
            rest = filename[len("package://") :]
            pkg, _, sub = rest.partition("/")
            if not sub:
                raise self.fail(f"{what} mesh filename {filename!r} names no file inside the package")
            candidates = [urdf_dir / sub, self.root / pkg / sub, self.root / sub]
        elif filename.startswith("file://"):
            rest = filename[len("file://") :]
            candidates = [Path(rest) if os.path.isabs(rest) else urdf_dir / rest]
        elif "://" in filename:
            raise self.fail(f"{what} mesh filename {filename!r} uses an unsupported URI scheme")
        else:
            candidates = [Path(filename) if os.path.isabs(filename) else urdf_dir / filename]
        resolved = [Path(os.path.realpath(c)) for c in candidates]
        inside = [r for r in resolved if self.allow_outside or is_inside(r, self.root)]
        if not inside:
            raise self.fail(
                f"{what} mesh {filename!r} resolves to {resolved[0]}, outside the model folder {self.root} "
                "(pass allow_outside=True to permit it)"
            )
        for r in inside:
            if r.is_file():
                return r
        raise self.fail(f"{what} mesh file not found: {inside[0]} (from {filename!r})")

    # -- elements --------------------------------------------------------------------
    def geometry(self, visual: Element, what: str) -> Geometry:
        geom = visual.find("geometry")
        if geom is None:
            raise self.fail(f"{what} has no <geometry>")
        shapes = [c for c in geom if isinstance(c.tag, str)]
        if len(shapes) != 1:
            raise self.fail(f"{what} <geometry> must hold exactly one shape, found {len(shapes)}")
        shape = shapes[0]
        if shape.tag == "mesh":
            filename = shape.get("filename")
            if not filename:
                raise self.fail(f"{what} mesh has no filename")
            scale_text = shape.get("scale")
            if scale_text is not None and len(scale_text.split()) == 1:
                (s,) = self.floats(scale_text, 1, f"{what} mesh scale", bound=MAX_LENGTH_M)
                scale = (s, s, s)
            else:
                scale = self.floats(scale_text, 3, f"{what} mesh scale", (1.0, 1.0, 1.0), MAX_LENGTH_M)
            if any(s == 0.0 for s in scale):
                raise self.fail(f"{what} mesh scale must not be zero, got {scale_text!r}")
            return MeshGeometry(self.mesh_path(filename, what), filename, scale)
        if shape.tag == "box":
            size = self.floats(shape.get("size"), 3, f"{what} box size", bound=MAX_LENGTH_M)
            if any(s <= 0.0 for s in size):
                raise self.fail(f"{what} box size must be positive, got {shape.get('size')!r}")
            return BoxGeometry(size)
        if shape.tag == "cylinder":
            return CylinderGeometry(
                self.positive(shape, "radius", f"{what} cylinder"),
                self.positive(shape, "length", f"{what} cylinder"),
            )
        if shape.tag == "sphere":
            return SphereGeometry(self.positive(shape, "radius", f"{what} sphere"))
        raise self.fail(f"{what} has unsupported geometry <{shape.tag}> (use mesh, box, cylinder or sphere)")

    def link(self, elem: Element) -> UrdfLink:
        name = elem.get("name")
        if not name:
            raise self.fail("a <link> has no name")
        visuals = []
        for k, visual in enumerate(elem.findall("visual")):
            what = f"link {name!r} visual {k}"
            visuals.append(UrdfVisual(self.origin(visual, what), self.geometry(visual, what)))
        return UrdfLink(name, tuple(visuals))

    def joint(self, elem: Element, links: set[str]) -> UrdfJoint:
        name = elem.get("name")
        if not name:
            raise self.fail("a <joint> has no name")
        what = f"joint {name!r}"
        jtype = elem.get("type")
        if jtype in ("floating", "planar"):
            raise self.fail(
                f"{what} has unsupported type {jtype!r} "
                "(model a free root with prismatic and revolute joints)"
            )
        if jtype not in JOINT_TYPES:
            raise self.fail(f"{what} has unknown type {jtype!r} (use one of {', '.join(JOINT_TYPES)})")
        ends = {}
        for tag in ("parent", "child"):
            sub = elem.find(tag)
            link = None if sub is None else sub.get("link")
            if not link:
                raise self.fail(f"{what} has no <{tag} link=...>")
            if link not in links:
                raise self.fail(f"{what} names unknown {tag} link {link!r}")
            ends[tag] = link
        if ends["parent"] == ends["child"]:
            raise self.fail(f"{what} connects link {ends['child']!r} to itself")
        axis_elem = elem.find("axis")
        axis = self.floats(
            None if axis_elem is None else axis_elem.get("xyz"), 3, f"{what} axis", (1.0, 0.0, 0.0), MAX_LENGTH_M
        )
        norm = math.sqrt(sum(a * a for a in axis))
        if jtype != "fixed" and norm < 1e-9:
            raise self.fail(f"{what} has a zero axis")
        axis = tuple(a / norm for a in axis) if norm >= 1e-9 else (1.0, 0.0, 0.0)
        lower, upper = -math.inf, math.inf
        if jtype in ("revolute", "prismatic"):
            limit = elem.find("limit")
            if limit is None:
                raise self.fail(f"{what} is {jtype} but has no <limit> (use type 'continuous' for no limits)")
            for attr in ("effort", "velocity"):  # required by the URDF specification
                (value,) = self.floats(limit.get(attr), 1, f"{what} <limit> {attr}")
                if value < 0.0:
                    raise self.fail(f"{what} <limit> {attr} must not be negative, got {value}")
            (lower,) = self.floats(limit.get("lower"), 1, f"{what} limit lower", (0.0,))
            (upper,) = self.floats(limit.get("upper"), 1, f"{what} limit upper", (0.0,))
            if lower > upper:
                raise self.fail(f"{what} has lower limit {lower} above upper limit {upper}")
        return UrdfJoint(
            name,
            jtype,
            ends["parent"],
            ends["child"],
            self.origin(elem, what),
            axis,
            float(lower),
            float(upper),
        )


def read_urdf(
    path: str | PathLike, *, root: str | PathLike | None = None, allow_outside: bool = False
) -> UrdfDescription:
    """Read and validate a URDF file.

    Args:
        path: the URDF file.
        root: the folder that mesh files must lie in (default: the URDF's folder).
        allow_outside: accept mesh files outside ``root``.

    Returns:
        The validated description; links and joints in URDF order.

    Raises:
        ModelError: the file is missing or malformed, holds a DTD or entities, names a
            mesh that is missing or outside ``root``, has an unsupported joint type, a joint
            naming an unknown link, more than one root link, a cycle, a zero axis or a
            non-finite number.
    """
    path = Path(os.path.abspath(path))
    if not path.is_file():
        raise ModelError(path, "URDF file not found")
    root_dir = Path(os.path.realpath(path.parent if root is None else root))
    reader = _Reader(path, root_dir, allow_outside)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_URDF_BYTES + 1)
    except OSError as exc:
        raise reader.fail(f"cannot read the file ({exc.strerror or exc})") from None
    if len(data) > MAX_URDF_BYTES:
        raise reader.fail(f"file larger than {MAX_URDF_BYTES} bytes; not a subject model")
    try:
        elem = SafeET.fromstring(data, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except defusedxml.DefusedXmlException:
        raise reader.fail(
            "DTDs, entity declarations and external references are not allowed in a URDF"
        ) from None
    except ParseError as exc:
        raise reader.fail(f"malformed XML ({exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise reader.fail("the file is not UTF-8 text") from None
    if elem.tag != "robot":
        raise reader.fail(f"the root element is <{elem.tag}>, expected <robot>")

    links: list[UrdfLink] = []
    for link_elem in elem.findall("link"):
        link = reader.link(link_elem)
        if any(existing.name == link.name for existing in links):
            raise reader.fail(f"link {link.name!r} is defined twice")
        links.append(link)
    if not links:
        raise reader.fail("the URDF has no <link>")
    link_names = {link.name for link in links}

    joints: list[UrdfJoint] = []
    parent_of: dict[str, str] = {}
    for joint_elem in elem.findall("joint"):
        joint = reader.joint(joint_elem, link_names)
        if any(existing.name == joint.name for existing in joints):
            raise reader.fail(f"joint {joint.name!r} is defined twice")
        if joint.child in parent_of:
            raise reader.fail(f"link {joint.child!r} is the child of two joints")
        parent_of[joint.child] = joint.name
        joints.append(joint)

    roots = [link.name for link in links if link.name not in parent_of]
    if len(roots) > 1:
        raise reader.fail(f"more than one root link: {', '.join(repr(r) for r in roots)}")
    if not roots:
        raise reader.fail("the joints form a cycle (no root link)")
    children: dict[str, list[str]] = {}
    for joint in joints:
        children.setdefault(joint.parent, []).append(joint.child)
    seen, stack, depth = {roots[0]}, [roots[0]], {roots[0]: 0}
    while stack:
        here = stack.pop()
        for child in children.get(here, []):
            if child not in seen:
                seen.add(child)
                stack.append(child)
                depth[child] = depth[here] + 1
                if depth[child] > MAX_CHAIN_DEPTH:
                    raise reader.fail(
                        f"link {child!r} is more than {MAX_CHAIN_DEPTH} joints below the root link {roots[0]!r} "
                        "(a joint chain deeper than torchtrack supports)"
                    )
    if len(seen) != len(links):
        missing = [link.name for link in links if link.name not in seen]
        raise reader.fail(f"links not connected to the root link (a cycle): {', '.join(map(repr, missing))}")

    return UrdfDescription(
        path=path,
        root=root_dir,
        name=elem.get("name", ""),
        links=tuple(links),
        joints=tuple(joints),
        root_link=roots[0],
        text=_XML_DECL.sub("", text, count=1),
    )
