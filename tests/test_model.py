"""Tests of the subject model: URDF reading, tessellation and nodes, kinematics and Jacobians."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from torchtrack.errors import ModelError
from torchtrack.model import (
    BodyModel,
    clean_mesh,
    cylinder_mesh,
    origin_matrix,
    read_urdf,
    rpy_matrix,
    surface_nodes,
)
from torchtrack.testing import assert_close

REPO = Path(__file__).resolve().parents[1]
UPPER_BODY = REPO / "assets" / "upper_body" / "upper_body.urdf"

LIMIT = 'effort="10" velocity="5"'


def write_urdf(folder: Path, body: str, name: str = "model.urdf") -> Path:
    path = folder / name
    path.write_text(f'<?xml version="1.0" encoding="UTF-8"?>\n<robot name="test">\n{body}\n</robot>\n')
    return path


def link(name: str, geometry: str = "", origin: str = "") -> str:
    if not geometry:
        return f'<link name="{name}"/>'
    return f'<link name="{name}"><visual>{origin}<geometry>{geometry}</geometry></visual></link>'


def joint(name, jtype, parent, child, xyz="0 0 0", rpy="0 0 0", axis="1 0 0", limit=(-2.0, 2.0)) -> str:
    lim = (
        f'<limit lower="{limit[0]}" upper="{limit[1]}" {LIMIT}/>'
        if jtype in ("revolute", "prismatic")
        else ""
    )
    return (
        f'<joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{lim}</joint>'
    )


# A branching tree: a torso with two limbs (3 dof and 2 dof), every joint type, and joints
# listed in an order that differs from the depth-first order pytorch-kinematics uses.
TREE = "\n".join(
    [
        link("torso", '<box size="0.3 0.2 0.5"/>'),
        link("r_upper", '<cylinder radius="0.04" length="0.3"/>', '<origin xyz="0 0 -0.15"/>'),
        link(
            "r_lower", '<cylinder radius="0.035" length="0.25"/>', '<origin xyz="0 0 -0.125" rpy="0 0.2 0"/>'
        ),
        link("r_hand", '<sphere radius="0.04"/>', '<origin xyz="0.01 0 -0.03"/>'),
        link("r_tip"),
        link("l_upper", '<cylinder radius="0.04" length="0.3"/>', '<origin xyz="0 0 -0.15"/>'),
        link("l_lower", '<sphere radius="0.05"/>', '<origin xyz="0 0 -0.1"/>'),
        joint("r_elbow", "revolute", "r_upper", "r_lower", "0 0 -0.3", "0.1 -0.2 0.3", "0 1 0"),
        joint("l_slide", "prismatic", "l_upper", "l_lower", "0 0 -0.3", "0 0 0", "0.3 0 -1", (-0.1, 0.1)),
        joint("r_shoulder", "revolute", "torso", "r_upper", "0 -0.2 0.2", "0.3 0 0", "1 0 0"),
        joint("r_wrist", "continuous", "r_lower", "r_hand", "0 0 -0.25", "0 0 0.4", "0 0 1"),
        joint("l_shoulder", "revolute", "torso", "l_upper", "0 0.2 0.2", "0 0.1 0", "0.2 1 0.1"),
        joint("r_tip_joint", "fixed", "r_hand", "r_tip", "0 0 -0.06"),
    ]
)


@pytest.fixture
def tree_path(tmp_path) -> Path:
    return write_urdf(tmp_path, TREE)


@pytest.fixture
def tree64(tree_path) -> BodyModel:
    return BodyModel.from_urdf(tree_path, node_budget=60, dtype=torch.float64)


def random_q(model: BodyModel, batch: int, generator=None) -> torch.Tensor:
    return (torch.rand(batch, model.n_dof, generator=generator, dtype=model.dtype) - 0.5) * 1.6


# ----------------------------------------------------------------------------------------- URDF
def test_read_urdf_order_and_fields(tree_path):
    desc = read_urdf(tree_path)
    assert desc.link_names == ("torso", "r_upper", "r_lower", "r_hand", "r_tip", "l_upper", "l_lower")
    assert desc.joint_names == ("r_elbow", "l_slide", "r_shoulder", "r_wrist", "l_shoulder")
    assert desc.root_link == "torso"
    slide = desc.joint("l_slide")
    np.testing.assert_allclose(np.linalg.norm(slide.axis), 1.0)
    np.testing.assert_allclose(slide.axis, np.array([0.3, 0, -1]) / math.hypot(0.3, 1.0))
    wrist = desc.joint("r_wrist")
    assert wrist.lower == -math.inf and wrist.upper == math.inf and wrist.is_revolute
    assert desc.joint("r_elbow").origin.rpy == (0.1, -0.2, 0.3)
    cyl = desc.link("r_upper").visuals[0]
    assert cyl.geometry.radius == 0.04 and cyl.geometry.length == 0.3 and cyl.origin.xyz == (0, 0, -0.15)
    assert not desc.text.lstrip().startswith("<?xml")


def test_default_axis_is_x(tmp_path):
    body = (
        link("a")
        + link("b")
        + '<joint name="j" type="continuous"><parent link="a"/><child link="b"/></joint>'
    )
    assert read_urdf(write_urdf(tmp_path, body)).joint("j").axis == (1.0, 0.0, 0.0)


BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE lolz [
 <!ENTITY lol "lol">
 <!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
 <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
]>
<robot name="&lol3;"><link name="a"/></robot>
"""

EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<robot name="x"><link name="&xxe;"/></robot>
"""


@pytest.mark.parametrize(
    "text", [BILLION_LAUGHS, EXTERNAL, '<!DOCTYPE robot>\n<robot name="x"><link name="a"/></robot>']
)
def test_dtd_and_entities_rejected(tmp_path, text):
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(ModelError, match="DTD") as info:
        read_urdf(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        read_urdf(tmp_path / "nope.urdf")
    path = tmp_path / "broken.urdf"
    path.write_text('<robot name="x"><link name="a"></robot>')
    with pytest.raises(ModelError, match="malformed XML") as info:
        read_urdf(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)
    path.write_text('<model><link name="a"/></model>')
    with pytest.raises(ModelError, match="expected <robot>"):
        read_urdf(path)


ERROR_CASES = {
    "floating": (link("a") + link("b") + joint("j", "floating", "a", "b"), "unsupported type 'floating'"),
    "planar": (link("a") + link("b") + joint("j", "planar", "a", "b"), "unsupported type 'planar'"),
    "unknown_link": (link("a") + link("b") + joint("j", "revolute", "a", "c"), "unknown child link 'c'"),
    "two_roots": (link("a") + link("b") + link("c") + joint("j", "fixed", "a", "b"), "more than one root"),
    "zero_axis": (link("a") + link("b") + joint("j", "revolute", "a", "b", axis="0 0 0"), "zero axis"),
    "nan": (link("a") + link("b") + joint("j", "revolute", "a", "b", xyz="0 nan 0"), "not finite"),
    "inf_size": (link("a", '<box size="1 inf 1"/>'), "not finite"),
    "bad_number": (link("a", '<sphere radius="big"/>'), "not a number"),
    "negative_radius": (link("a", '<sphere radius="-1"/>'), "must be positive"),
    "cycle": (
        link("a") + link("b") + link("c") + joint("j1", "fixed", "b", "c") + joint("j2", "fixed", "c", "b"),
        "cycle",
    ),
    "two_parents": (
        link("a") + link("b") + link("c") + joint("j1", "fixed", "a", "c") + joint("j2", "fixed", "b", "c"),
        "child of two joints",
    ),
    "no_limit": (
        link("a") + link("b") + '<joint name="j" type="revolute"><parent link="a"/><child link="b"/></joint>',
        "no <limit>",
    ),
    "bad_limits": (link("a") + link("b") + joint("j", "revolute", "a", "b", limit=(1, -1)), "above upper"),
    "unknown_type": (link("a") + link("b") + joint("j", "hinge", "a", "b"), "unknown type 'hinge'"),
    "capsule": (link("a", '<capsule radius="1" length="1"/>'), "unsupported geometry <capsule>"),
    "duplicate_link": (link("a") + link("a"), "defined twice"),
    "two_floating_roots": (  # two free chains, each of a prismatic and a revolute joint from its own root
        "".join(link(n) for n in ("w1", "s1", "p1", "w2", "s2", "p2"))
        + joint("x1", "prismatic", "w1", "s1", limit=(-1, 1)) + joint("y1", "revolute", "s1", "p1")
        + joint("x2", "prismatic", "w2", "s2", limit=(-1, 1)) + joint("y2", "revolute", "s2", "p2"),
        "more than one root link",
    ),
    "deep_chain": (
        "".join(link(f"l{i}") for i in range(80)) + "".join(joint(f"j{i}", "fixed", f"l{i}", f"l{i + 1}")
                                                            for i in range(79)),
        "more than 64 joints below the root link",
    ),
}


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_model_errors(tmp_path, case):
    body, message = ERROR_CASES[case]
    path = write_urdf(tmp_path, body)
    with pytest.raises(ModelError) as info:
        BodyModel.from_urdf(path)
    text = str(info.value)
    assert message in text and text.startswith(str(path)) and "\n" not in text


def write_ball(path: Path, radius: float = 1.0, flip: bool = False) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    if flip:
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    return mesh


def test_missing_mesh_names_the_file(tmp_path):
    path = write_urdf(tmp_path, link("a", '<mesh filename="meshes/gone.stl"/>'))
    with pytest.raises(ModelError, match="mesh file not found") as info:
        read_urdf(path)
    assert str(tmp_path / "meshes" / "gone.stl") in str(info.value)


def test_mesh_outside_root(tmp_path):
    write_ball(tmp_path / "outside.stl")
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    for filename in ("../outside.stl", str(tmp_path / "outside.stl"), f"file://{tmp_path / 'outside.stl'}"):
        path = write_urdf(model_dir, link("a", f'<mesh filename="{filename}"/>'))
        with pytest.raises(ModelError, match="outside the model folder"):
            read_urdf(path)
        desc = read_urdf(path, allow_outside=True)
        assert desc.links[0].visuals[0].geometry.path == (tmp_path / "outside.stl").resolve()
        assert read_urdf(path, root=tmp_path).links[0].visuals[0].geometry.path.is_file()
    # a symlink inside the folder that points outside is outside too
    (model_dir / "link.stl").symlink_to(tmp_path / "outside.stl")
    path = write_urdf(model_dir, link("a", '<mesh filename="link.stl"/>'))
    with pytest.raises(ModelError, match="outside"):
        read_urdf(path)


def test_package_and_file_uris(tmp_path):
    write_ball(tmp_path / "meshes" / "ball.stl")
    for filename in ("package://subject/meshes/ball.stl", f"file://{tmp_path / 'meshes' / 'ball.stl'}"):
        path = write_urdf(tmp_path, link("a", f'<mesh filename="{filename}" scale="0.5 0.5 0.5"/>'))
        geom = read_urdf(path).links[0].visuals[0].geometry
        assert geom.path == (tmp_path / "meshes" / "ball.stl").resolve() and geom.scale == (0.5, 0.5, 0.5)


def test_unreadable_mesh(tmp_path):
    (tmp_path / "junk.stl").write_bytes(b"\x00garbage" * 3)
    path = write_urdf(tmp_path, link("a", '<mesh filename="junk.stl"/>'))
    with pytest.raises(ModelError) as info:
        BodyModel.from_urdf(path)
    assert "junk.stl" in str(info.value) and "\n" not in str(info.value)


# ---------------------------------------------------------------------------------- tessellation
def slow_reference(mesh: trimesh.Trimesh):
    """Area-weighted vertex normals and epsilon_m with plain Python loops."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    normals = np.zeros_like(v)
    neighbours = [set() for _ in range(len(v))]
    for a, b, c in f:
        cross = np.cross(v[b] - v[a], v[c] - v[a])  # twice the area times the unit normal
        for i in (a, b, c):
            normals[i] += cross
        neighbours[a] |= {b, c}
        neighbours[b] |= {a, c}
        neighbours[c] |= {a, b}
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    eps = np.array([min(float(normals[m] @ normals[k]) for k in neighbours[m]) for m in range(len(v))])
    return normals, eps


def test_sphere_nodes(tmp_path):
    r, centre = 0.07, np.array([0.1, -0.2, 0.3])
    path = write_urdf(
        tmp_path, link("ball", f'<sphere radius="{r}"/>', f'<origin xyz="{" ".join(map(str, centre))}"/>')
    )
    model = BodyModel.from_urdf(path, node_budget=None, dtype=torch.float64)
    x = model.nodes_local.numpy() - centre
    n = model.normals_local.numpy()
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), r, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-12)
    assert np.degrees(np.arccos(np.clip(np.sum(n * x / r, axis=1), -1, 1))).max() < 1.0
    assert model.node_epsilon.min() > 0.98
    # against the loop reference, on the full mesh and after subsampling
    mesh = model.part_meshes["ball"]
    ref_n, ref_eps = slow_reference(mesh)
    np.testing.assert_allclose(n, ref_n, atol=1e-12)
    np.testing.assert_allclose(model.node_epsilon.numpy(), ref_eps, atol=1e-12)
    assert math.isclose(float(model.part_epsilon[0]), ref_eps.mean(), rel_tol=1e-12)
    _, _, eps, keep = surface_nodes(mesh, 50, return_index=True)
    assert len(keep) == 50 and math.isclose(eps.mean(), ref_eps[keep].mean(), rel_tol=1e-12)
    sub = BodyModel.from_urdf(path, node_budget=50, dtype=torch.float64)
    assert math.isclose(float(sub.part_epsilon[0]), ref_eps[keep].mean(), rel_tol=1e-12)


def test_cylinder_nodes():
    r, length = 0.04, 0.3
    mesh = clean_mesh(cylinder_mesh(r, length))
    assert mesh.is_watertight and mesh.volume > 0
    assert math.isclose(mesh.volume, math.pi * r * r * length, rel_tol=0.01)
    x, n, eps = surface_nodes(mesh, None)
    side = np.abs(x[:, 2]) < length / 2 - 1e-9
    assert side.sum() > 48 * 10
    radius = np.linalg.norm(x[side, :2], axis=1)
    np.testing.assert_allclose(radius, r, rtol=1e-12)
    radial = np.column_stack([x[side, :2] / radius[:, None], np.zeros(side.sum())])
    np.testing.assert_allclose(n[side], radial, atol=1e-12)
    cap = np.abs(np.linalg.norm(x[:, :2], axis=1)) < r - 1e-9
    np.testing.assert_allclose(n[cap], np.sign(x[cap, 2:3]) * np.array([[0, 0, 1.0]]), atol=1e-12)
    ref_n, ref_eps = slow_reference(mesh)
    np.testing.assert_allclose(n, ref_n, atol=1e-12)
    np.testing.assert_allclose(eps, ref_eps, atol=1e-12)
    assert np.median(eps[side]) > math.cos(math.radians(8))


def test_mesh_file_scaled_placed_and_reoriented(tmp_path):
    write_ball(tmp_path / "meshes" / "ball.obj", radius=1.0, flip=True)  # inward-facing on disk
    mesh = '<mesh filename="meshes/ball.obj" scale="0.1 0.1 0.1"/>'
    visual = f'<origin xyz="0 0 0.5" rpy="0.3 0 0"/><geometry>{mesh}'
    path = write_urdf(tmp_path, f'<link name="head"><visual>{visual}</geometry></visual></link>')
    model = BodyModel.from_urdf(path, node_budget=120, dtype=torch.float64)
    assert model.part_names == ("head",) and len(model.nodes_local) == 120
    x = model.nodes_local.numpy() - [0, 0, 0.5]
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 0.1, rtol=1e-6)
    assert (np.sum(model.normals_local.numpy() * x, axis=1) > 0.099).all()  # outward


def test_box_and_budget_deterministic(tmp_path):
    path = write_urdf(tmp_path, TREE)
    a = BodyModel.from_urdf(path, node_budget=37)
    b = BodyModel.from_urdf(path, node_budget=37)
    counts = torch.bincount(a.node_part, minlength=len(a.part_names))
    assert (counts == 37).all() and len(a.part_epsilon) == len(a.part_names) == 6
    torch.testing.assert_close(a.nodes_local, b.nodes_local, rtol=0, atol=0)
    torch.testing.assert_close(a.node_epsilon, b.node_epsilon, rtol=0, atol=0)
    c = BodyModel.from_urdf(path, node_budget=37, seed=3)
    assert not torch.equal(a.nodes_local, c.nodes_local)
    assert torch.all(a.node_epsilon <= 1) and torch.all(a.node_epsilon >= -1)
    # box nodes lie on the box surface, with normals pointing away from its centre
    box = a.nodes_local[a.node_part == 0].double()
    half = torch.tensor([0.15, 0.1, 0.25], dtype=torch.float64)
    assert torch.allclose((box.abs() / half).max(dim=1).values, torch.ones(len(box), dtype=torch.float64))
    assert (torch.sum(a.normals_local[a.node_part == 0].double() * box, dim=1) > 0).all()


# ----------------------------------------------------------------------------------- kinematics
def test_known_revolute_and_prismatic(tmp_path):
    body = (
        link("base")
        + link("arm", '<box size="0.1 0.1 0.1"/>')
        + link("slider", '<sphere radius="0.02"/>')
        + joint("hinge", "revolute", "base", "arm", xyz="1 0 0", axis="0 0 1")
        + joint("slide", "prismatic", "arm", "slider", xyz="0.5 0 0", axis="1 0 0", limit=(0, 1))
    )
    model = BodyModel.from_urdf(write_urdf(tmp_path, body), dtype=torch.float64)
    q = model.q_from_dict({"hinge": math.pi / 2, "slide": 0.25})
    x, _ = model.point_jacobian(q, [model.link_index("arm")], torch.tensor([[1.0, 0, 0]]))
    assert_close(x, torch.tensor([[1.0, 1.0, 0.0]]))
    T = model.link_poses(q)
    assert_close(T[model.link_index("slider"), :3, 3], torch.tensor([1.0, 0.75, 0.0]))
    assert_close(T[model.link_index("slider"), :3, :3], torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
    # root transform: a quarter turn about x, then a shift
    root = BodyModel.root_transform([0.0, 0.0, 2.0], [math.pi / 2, 0.0, 0.0])
    Tr = model.link_poses(q, root=root)
    assert_close(Tr[model.link_index("slider"), :3, 3], torch.tensor([1.0, 0.0, 2.75]))
    assert_close(Tr, root @ T)
    x_root, n_root = model.nodes(q, root=root)
    x0, n0 = model.nodes(q)
    assert_close(x_root, x0 @ root[:3, :3].T + root[:3, 3])
    assert_close(n_root, n0 @ root[:3, :3].T)


def test_root_transform_convention():
    rpy = [0.3, -0.7, 1.9]
    T = BodyModel.root_transform([1.0, 2.0, 3.0], rpy)
    expected = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic x, y, z: Rz @ Ry @ Rx
    np.testing.assert_allclose(T[:3, :3].numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(rpy_matrix(rpy), expected, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3].numpy(), [1, 2, 3])
    np.testing.assert_allclose(T[3].numpy(), [0, 0, 0, 1])


def reference_link_poses(desc, q: np.ndarray, root: np.ndarray) -> np.ndarray:
    """The slow, obvious FK: per link, the product of homogeneous matrices from the root, float64.

    ``q: (D,)`` in URDF joint order, ``root: (4, 4)``; returns ``(L, 4, 4)`` in URDF link order.
    """
    by_child = {j.child: j for j in desc.joints}
    col = {n: i for i, n in enumerate(desc.joint_names)}
    out = []
    for name in desc.link_names:
        path = []
        while name in by_child:
            path.append(by_child[name])
            name = by_child[name].parent
        T = root.copy()
        for j in reversed(path):
            M = np.eye(4)
            if j.is_revolute:
                M[:3, :3] = Rotation.from_rotvec(np.asarray(j.axis) * q[col[j.name]]).as_matrix()
            elif j.is_prismatic:
                M[:3, 3] = np.asarray(j.axis) * q[col[j.name]]
            T = T @ origin_matrix(j.origin) @ M
        out.append(T)
    return np.stack(out)


@pytest.mark.parametrize("which", ["tree", "upper_body"])
def test_fk_matches_homogeneous_matrix_products(tree_path, which):
    path = tree_path if which == "tree" else UPPER_BODY
    m64 = BodyModel.from_urdf(path, node_budget=8, dtype=torch.float64)
    m32 = m64.to(dtype=torch.float32)
    q = random_q(m64, 4, torch.Generator().manual_seed(3))
    roots = BodyModel.root_transform(torch.randn(4, 3, dtype=torch.float64), torch.randn(4, 3, dtype=torch.float64))
    T64, T32 = m64.link_poses(q, root=roots), m32.link_poses(q.float(), root=roots.float())
    assert T64.dtype == torch.float64 and T32.dtype == torch.float32
    for b in range(4):
        ref = torch.as_tensor(reference_link_poses(m64.description, q[b].numpy(), roots[b].numpy()))
        torch.testing.assert_close(T64[b], ref, rtol=0, atol=1e-12)
        torch.testing.assert_close(T32[b].double(), ref, rtol=0, atol=2e-6)  # float32 rounding


def test_fk_is_evaluated_by_pytorch_kinematics(tree64, monkeypatch):
    """One call of pk's forward kinematics per evaluation, for the whole tree and batch, in q's dtype."""
    import pytorch_kinematics as pk

    calls = []
    fk = pk.Chain.forward_kinematics_tensor

    def counted(chain, th, *args, **kwargs):
        calls.append((th.shape, th.dtype, chain.dtype))
        return fk(chain, th, *args, **kwargs)

    monkeypatch.setattr(pk.Chain, "forward_kinematics_tensor", counted)
    q = random_q(tree64, 5)
    tree64.nodes_and_jacobian(q)
    assert calls == [((5, tree64.n_dof), torch.float64, torch.float64)]
    m32 = tree64.to(dtype=torch.float32)
    assert m32.chain.dtype == torch.float32 and tree64.chain.dtype == torch.float64
    calls.clear()
    T = m32.link_poses(q)  # a float64 q on a float32 model: a float64 chain, cast once and kept
    assert T.dtype == torch.float64 and calls == [((5, tree64.n_dof), torch.float64, torch.float64)]
    torch.testing.assert_close(T, tree64.link_poses(q), rtol=0, atol=0)


def test_fk_under_autocast(tree_path):
    model = BodyModel.from_urdf(tree_path, node_budget=8)
    q = random_q(model, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        T = model.link_poses(q)
    assert T.dtype == torch.float32
    torch.testing.assert_close(T, model.link_poses(q))


def test_fk_matches_pytorch_kinematics_own_urdf_parser(tree64):
    import pytorch_kinematics as pk

    parsed = pk.build_chain_from_urdf(tree64.description.text).to(dtype=torch.float64)
    names = parsed.get_joint_parameter_names()
    assert list(names) != list(tree64.joint_names)  # the URDF order differs from the DFS order
    q = random_q(tree64, 6)
    fk = parsed.forward_kinematics(q[:, [tree64.joint_names.index(n) for n in names]])
    T = tree64.link_poses(q)
    for i, name in enumerate(tree64.link_names):
        torch.testing.assert_close(T[:, i], fk[name].get_matrix(), rtol=0, atol=1e-6)  # its parser rounds to float32


def test_a_urdf_that_pytorch_kinematics_reads_differently_is_refused(tree_path, monkeypatch):
    import pytorch_kinematics as pk

    build = pk.build_chain_from_urdf
    moved = tree_path.read_text().replace('xyz="0 0 -0.25" rpy="0 0 0.4"', 'xyz="0 0 -0.26" rpy="0 0 0.4"')
    assert moved != tree_path.read_text()
    monkeypatch.setattr(pk, "build_chain_from_urdf", lambda text: build(moved.split("?>", 1)[1]))
    with pytest.raises(ModelError, match="reads the URDF differently: the pose of link 'r_hand' differs"):
        BodyModel.from_urdf(tree_path, node_budget=8)


def test_jacobian_against_jacrev_and_finite_differences(tree64):
    torch.manual_seed(1)
    root = BodyModel.root_transform([0.1, -0.3, 1.0], [0.2, -0.1, 0.7])
    for q in random_q(tree64, 3):
        x, n, J, Jn = tree64.nodes_and_jacobian(q, root=root, with_normal_jacobian=True)
        assert J.shape == (len(tree64.nodes_local), 3, tree64.n_dof) and Jn.shape == J.shape
        x_ref, n_ref = tree64.nodes(q, root=root)
        assert_close(x, x_ref)
        assert_close(n, n_ref)
        J_ref = torch.func.jacrev(lambda qq: tree64.nodes(qq, root=root)[0])(q)
        Jn_ref = torch.func.jacrev(lambda qq: tree64.nodes(qq, root=root)[1])(q)
        assert_close(J, J_ref, atol=1e-12, rtol=1e-10)
        assert_close(Jn, Jn_ref, atol=1e-12, rtol=1e-10)
        h = 1e-6
        E = torch.eye(tree64.n_dof, dtype=torch.float64)
        J_fd = torch.stack(
            [
                (tree64.nodes(q + h * e, root=root)[0] - tree64.nodes(q - h * e, root=root)[0]) / (2 * h)
                for e in E
            ],
            dim=-1,
        )
        assert_close(J, J_fd, atol=1e-8, rtol=1e-6)
    # a node on the left limb does not move with a right-limb joint
    left = tree64.node_link == tree64.link_index("l_lower")
    assert torch.all(J[left][..., tree64.joint_names.index("r_elbow")] == 0)
    prismatic = tree64.joint_names.index("l_slide")
    assert torch.all(Jn[..., prismatic] == 0)


def test_point_jacobian(tree64):
    idx = torch.tensor([tree64.link_index(n) for n in ("r_tip", "l_lower", "torso", "r_hand")])
    pts = torch.tensor([[0.0, 0, 0], [0.01, 0.02, -0.03], [0.1, 0, 0.2], [0, 0, -0.05]], dtype=torch.float64)
    q = random_q(tree64, 1)[0]
    x, J = tree64.point_jacobian(q, idx, pts)
    J_ref = torch.func.jacrev(lambda qq: tree64.point_jacobian(qq, idx, pts)[0])(q)
    assert_close(J, J_ref, atol=1e-12, rtol=1e-10)
    T = tree64.link_poses(q)
    assert_close(x, (T[idx, :3, :3] @ pts[..., None])[..., 0] + T[idx, :3, 3])
    assert torch.all(J[2] == 0)  # the torso is the root link


def test_parts_of_different_sizes(tree_path):
    """Parts with fewer vertices than the budget: the padded layout keeps every node's own value."""
    model = BodyModel.from_urdf(tree_path, node_budget=700, dtype=torch.float64)
    counts = torch.bincount(model.node_part)
    assert counts.min() < 700 and counts.max() == 700
    q = random_q(model, 3)
    x, n, J, Jn = model.nodes_and_jacobian(q, with_normal_jacobian=True)
    xp, Jp = model.point_jacobian(q, model.node_link, model.nodes_local)
    assert_close(x, xp)
    assert_close(J, Jp)
    T = model.link_poses(q)
    R = T[:, model.node_link, :3, :3]
    assert_close(n, (R @ model.normals_local[..., None])[..., 0])
    a_cross_n = torch.func.jacrev(lambda qq: model.nodes(qq)[1])(q[1])
    assert_close(Jn[1], a_cross_n)


def test_batch_equals_per_sample(tree64):
    q = random_q(tree64, 5)
    roots = BodyModel.root_transform(
        torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    )
    x, n, J, Jn = tree64.nodes_and_jacobian(q, root=roots, with_normal_jacobian=True)
    T = tree64.link_poses(q, root=roots)
    assert x.shape == (5, len(tree64.nodes_local), 3) and T.shape == (5, len(tree64.link_names), 4, 4)
    for b in range(5):
        xb, nb, Jb, Jnb = tree64.nodes_and_jacobian(q[b : b + 1], root=roots[b], with_normal_jacobian=True)
        for big, small in ((x, xb), (n, nb), (J, Jb), (Jn, Jnb)):
            assert_close(big[b], small[0], atol=1e-13, rtol=1e-12)
        assert_close(T[b], tree64.link_poses(q[b], root=roots[b]))


def test_dtypes_devices_and_copies(tree_path, device):
    m32 = BodyModel.from_urdf(tree_path, node_budget=50, device=device)
    assert m32.nodes_local.dtype == torch.float32 and m32.nodes_local.device.type == device.type
    q = torch.zeros(4, m32.n_dof, device=device)
    x, n, J = m32.nodes_and_jacobian(q)
    assert x.dtype == torch.float32 and J.dtype == torch.float32 and x.device.type == device.type
    assert m32.chain.dtype == torch.float32
    m32.chain.forward_kinematics(q)  # the chain moved with the model
    m64 = m32.to(dtype=torch.float64)
    assert m64.nodes_local.dtype == torch.float64 and m32.nodes_local.dtype == torch.float32
    assert m64.chain.dtype == torch.float64
    x64, _, J64 = m64.nodes_and_jacobian(q.double())
    assert_close(x, x64.float())
    assert_close(J, J64.float(), atol=1e-5)
    assert m32.q_from_dict({"r_elbow": 0.5}).dtype == torch.float32
    assert m32.clamp(torch.full((m32.n_dof,), 9.0, device=device))[m32.joint_names.index("r_wrist")] == 9.0
    assert torch.isfinite(m32.lower).sum() == m32.n_dof - 1  # the continuous wrist is unlimited


def test_q_from_dict(tree64):
    q = tree64.q_from_dict({"r_wrist": 0.3, "l_shoulder": -1.0})
    assert q.shape == (tree64.n_dof,) and q[tree64.joint_names.index("r_wrist")] == 0.3
    with pytest.raises(ModelError, match="'r_knee'") as info:
        tree64.q_from_dict({"r_knee": 0.1, "r_wrist": 0.0})
    assert "r_wrist" in str(info.value)  # lists the known joints
    with pytest.raises(ModelError, match="unknown joint name"):
        tree64.q_from_dict({"r_tip_joint": 0.0})  # fixed joints are not coordinates
    with pytest.raises(ModelError, match="non-finite"):
        tree64.q_from_dict({"r_wrist": float("nan")})
    with pytest.raises(ModelError, match="unknown link"):
        tree64.link_index("nose")


def test_single_link_model(tmp_path):
    model = BodyModel.from_urdf(write_urdf(tmp_path, link("rock", '<sphere radius="0.1"/>')))
    assert model.n_dof == 0 and model.chain is None
    x, n, J = model.nodes_and_jacobian(torch.zeros(2, 0))
    assert x.shape == (2, len(model.nodes_local), 3) and J.shape == (2, len(model.nodes_local), 3, 0)


# ------------------------------------------------------------------------------ the asset model
@pytest.mark.skipif(not UPPER_BODY.is_file(), reason="assets/upper_body/upper_body.urdf is not there")
def test_upper_body_asset():
    model = BodyModel.from_urdf(UPPER_BODY)
    for side in ("r", "l"):
        for name in ("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow"):
            assert f"{side}_{name}" in model.joint_names
        assert f"{side}_fingertip" in model.link_names
    assert {"neck_flex", "neck_rot"} <= set(model.joint_names) and "chin" in model.link_names
    assert len(model.part_names) >= 5 and torch.all(model.part_epsilon > -1)
    q = random_q(model, 64)
    x, n, J = model.nodes_and_jacobian(q)
    assert J.shape == (64, len(model.nodes_local), 3, model.n_dof) and torch.isfinite(J).all()
    assert_close(n.norm(dim=-1), torch.ones(n.shape[:-1]))
