"""The shipped subject models: URDF structure, mesh quality, sign conventions, determinism."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
import trimesh

from torchtrack import assets
from torchtrack.errors import ModelError, TorchtrackError

REPO = Path(__file__).resolve().parent.parent
UPPER_JOINTS = [
    "neck_flex", "neck_rot",
    "r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow",
    "l_shoulder_flex", "l_shoulder_abd", "l_shoulder_rot", "l_elbow",
]  # fmt: skip
HEAD_JOINTS = ["neck_flex", "neck_lat", "neck_rot"]
MODELS = {"upper_body": UPPER_JOINTS, "head_neck": HEAD_JOINTS}


def urdf_of(model: str) -> Path:
    return {"upper_body": assets.upper_body_urdf, "head_neck": assets.head_neck_urdf,
            "full_body": assets.full_body_urdf}[model]()  # fmt: skip


def chain_of(model: str) -> pk.Chain:
    return pk.build_chain_from_urdf(urdf_of(model).read_text()).to(dtype=torch.float64)


def mesh_files(model: str) -> dict[str, Path]:
    """{link name: mesh path} of the visual meshes named by a URDF."""
    path = urdf_of(model)
    out = {}
    for link in ET.parse(path).getroot().findall("link"):
        for mesh in link.findall("visual/geometry/mesh"):
            out[link.get("name")] = path.parent / mesh.get("filename")
    return out


def fk(chain: pk.Chain, values: dict[str, float]) -> dict[str, np.ndarray]:
    names = chain.get_joint_parameter_names()
    unknown = set(values) - set(names)
    assert not unknown, unknown
    q = torch.tensor([[values.get(n, 0.0) for n in names]], dtype=torch.float64)
    return {k: v.get_matrix()[0].numpy() for k, v in chain.forward_kinematics(q).items()}


# --------------------------------------------------------------------------------------
# locating the assets


def test_asset_paths():
    assert assets.upper_body_urdf() == REPO / "assets" / "upper_body" / "upper_body.urdf"
    assert assets.head_neck_urdf().is_file()
    assert assets.asset_path("upper_body", "meshes").is_dir()
    assert assets.asset_path("README.md").is_file()


def test_asset_path_errors(monkeypatch, tmp_path):
    with pytest.raises(ModelError, match="no such asset"):
        assets.asset_path("nope.urdf")
    with pytest.raises(ModelError, match="outside the assets folder"):
        assets.asset_path("..", "pyproject.toml")
    assert assets.asset_path("new.urdf", must_exist=False).name == "new.urdf"
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(TorchtrackError, match="assets folder is missing") as err:
        assets.upper_body_urdf()
    assert "\n" not in str(err.value) and str(tmp_path / "missing") in str(err.value)
    monkeypatch.setenv(assets.ENV_VAR, str(REPO / "assets"))
    assert assets.head_neck_urdf().is_file()


# --------------------------------------------------------------------------------------
# URDF structure


@pytest.mark.parametrize("model", MODELS)
def test_joint_names_and_limits(model):
    chain = chain_of(model)
    assert chain.get_joint_parameter_names() == MODELS[model]
    # the file order of non-fixed joints is the state order too
    root = ET.parse(urdf_of(model)).getroot()
    moving = [j for j in root.findall("joint") if j.get("type") != "fixed"]
    assert [j.get("name") for j in moving] == MODELS[model]
    for j in moving:
        lim = j.find("limit")
        lo, hi = float(lim.get("lower")), float(lim.get("upper"))
        assert lo < hi and float(lim.get("effort")) > 0 and float(lim.get("velocity")) > 0
        assert j.find("axis") is not None
    lo, hi = chain.get_joint_limits()
    assert all(a < b for a, b in zip(lo, hi))


def test_limits_and_axes_of_upper_body():
    root = ET.parse(assets.upper_body_urdf()).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}

    def limits(name):
        lim = joints[name].find("limit")
        return float(lim.get("lower")), float(lim.get("upper"))

    def axis(name):
        return tuple(float(v) for v in joints[name].find("axis").get("xyz").split())

    assert limits("r_elbow") == (0.0, 2.6) == limits("l_elbow")
    assert limits("r_shoulder_flex") == (-1.0, 3.0)
    assert limits("l_shoulder_abd") == (-0.5, 2.8)
    assert limits("neck_rot") == (-1.3, 1.3)
    assert axis("neck_flex") == (0, 1, 0) and axis("neck_rot") == (0, 0, 1)
    assert axis("r_shoulder_abd") == (-1, 0, 0) and axis("l_shoulder_abd") == (1, 0, 0)
    assert axis("r_elbow") == (0, -1, 0) == axis("l_elbow")
    assert axis("r_shoulder_rot") == (0, 0, 1) and axis("l_shoulder_rot") == (0, 0, -1)  # mirror image
    landmarks = {"chin", "r_fingertip", "l_fingertip"}
    links = {lk.get("name"): lk for lk in root.findall("link")}
    assert landmarks <= set(links)
    for name in landmarks:
        assert links[name].find("visual") is None
        parent_joint = next(j for j in joints.values() if j.find("child").get("link") == name)
        assert parent_joint.get("type") == "fixed"


@pytest.mark.parametrize("model", MODELS)
def test_readme_tables_match_urdfs(model):
    """The joint tables in assets/README.md state the axes and limits that the URDFs have."""
    text = (REPO / "assets" / "README.md").read_text()
    section = text.split(f"## `{model}/{model}.urdf`")[1].split("\n## ")[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| `") and cells[1] == "revolute":
            rows[cells[0].strip("`")] = cells
    root = ET.parse(urdf_of(model)).getroot()
    for j in root.findall("joint"):
        if j.get("type") == "fixed":
            continue
        cells = rows.pop(j.get("name"))
        axis = tuple(float(v) for v in j.find("axis").get("xyz").split())
        assert tuple(float(v) for v in cells[4].strip("()").split(",")) == axis
        lo, hi = (float(v) for v in cells[6].split(".."))
        assert (lo, hi) == (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
    assert not rows


# --------------------------------------------------------------------------------------
# meshes


def all_meshes():
    seen = {}
    for model in (*MODELS, "full_body"):
        for link, path in mesh_files(model).items():
            seen[path] = (model, link)
    return sorted(seen)


@pytest.mark.parametrize("path", all_meshes(), ids=lambda p: f"{p.parent.parent.name}/{p.name}")
def test_mesh_quality(path):
    assert path.is_file()
    assert path.stat().st_size < 250_000
    mesh = trimesh.load(path, force="mesh")
    assert 1000 <= len(mesh.faces) < 3500
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals
    assert mesh.area_faces.min() > 1e-8  # no degenerate faces
    # Outward and free of self-intersections: just inside every face the winding number is
    # exactly 1 and just outside exactly 0 (a fold or a pierced surface gives 2, -1 or 0 inside).
    # Ray parity for every face, exact winding numbers for every 6th one (to stay fast).
    c, n = mesh.triangles_center, mesh.face_normals
    assert mesh.contains(c - 5e-4 * n).mean() > 0.995 and mesh.contains(c + 5e-4 * n).mean() < 0.005
    c, n = c[::6], n[::6]
    w_in = winding_numbers(mesh, c - 5e-4 * n)
    w_out = winding_numbers(mesh, c + 5e-4 * n)
    np.testing.assert_allclose(w_in, 1.0, atol=1e-6)
    np.testing.assert_allclose(w_out, 0.0, atol=1e-6)


def winding_numbers(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of a closed triangle mesh at points (N, 3) -> (N,), exact
    solid angles (Van Oosterom & Strackee); 1 inside an outward-oriented simple solid, 0 outside."""
    tri = mesh.triangles[None]  # (1, F, 3, 3)
    out = []
    for i in range(0, len(points), chunk):
        d = tri - points[i : i + chunk, None, None, :]  # (n, F, 3, 3)
        a, b, c = d[..., 0, :], d[..., 1, :], d[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("...i,...i->...", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("...i,...i->...", a, b) * lc
               + np.einsum("...i,...i->...", b, c) * la + np.einsum("...i,...i->...", c, a) * lb)  # fmt: skip
        out.append(2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi))
    return np.concatenate(out)


def test_assets_size():
    files = [p for p in (REPO / "assets").rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 2_000_000


def test_meshes_named_by_urdfs_exist_and_are_relative():
    for model in (*MODELS, "full_body"):
        for mesh in ET.parse(urdf_of(model)).getroot().iter("mesh"):
            name = mesh.get("filename")
            assert name.startswith("meshes/") and (urdf_of(model).parent / name).is_file()


def test_head_is_not_rotationally_symmetric():
    head = trimesh.load(mesh_files("upper_body")["head"], force="mesh")
    lo, hi = head.bounds
    depth, width, height = hi - lo
    assert 0.18 < depth < 0.24 and 0.14 < width < 0.18 and 0.21 < height < 0.25
    # turning the head by 90 degrees changes its silhouette: the nose sticks out in front only
    assert hi[0] - 0.012 > -lo[0]  # head frame origin ~ above the neck; the face reaches further
    assert head.vertices[:, 0].max() - 0.012 > abs(head.vertices[:, 1]).max()


def test_left_meshes_mirror_right():
    files = mesh_files("upper_body")
    for part in ("upper_arm", "forearm"):
        r = trimesh.load(files[f"r_{part}"], force="mesh")
        left = trimesh.load(files[f"l_{part}"], force="mesh")
        np.testing.assert_allclose(left.vertices, r.vertices * [1, -1, 1], atol=1e-6)
        assert left.volume == pytest.approx(r.volume, rel=1e-6)


def test_forearm_includes_a_flat_hand():
    forearm = trimesh.load(mesh_files("upper_body")["r_forearm"], force="mesh")
    lo, hi = forearm.bounds
    assert lo[2] == pytest.approx(-0.45, abs=1e-6)  # the fingertip ends the mesh
    hand = forearm.section(plane_origin=[0, 0, -0.35], plane_normal=[0, 0, 1]).to_2D()[0]
    w, t = sorted(hand.extents)[::-1]
    assert 0.075 < w < 0.095 and 0.022 < t < 0.034


# --------------------------------------------------------------------------------------
# kinematics and sign conventions


def test_rest_pose_landmarks():
    frames = fk(chain_of("upper_body"), {})
    np.testing.assert_allclose(frames["r_fingertip"][:3, 3], [0, -0.19, 0.47 - 0.30 - 0.26 - 0.19], atol=0.03)
    np.testing.assert_allclose(frames["l_fingertip"][:3, 3], [0, 0.19, 0.47 - 0.30 - 0.26 - 0.19], atol=0.03)
    for model in MODELS:
        frames = fk(chain_of(model), {})
        head = trimesh.load(mesh_files(model)["head"], force="mesh")
        centre = frames["head"][:3, :3] @ head.bounds.mean(axis=0) + frames["head"][:3, 3]
        chin = frames["chin"][:3, 3]
        assert chin[0] > centre[0] + 0.04 and chin[2] < centre[2] - 0.05 and abs(chin[1]) < 1e-9
        # the chin landmark lies on the head's surface
        local = np.linalg.solve(frames["head"], np.r_[chin, 1.0])[:3]
        assert abs(trimesh.proximity.signed_distance(head, local[None])[0]) < 2e-3


def test_fingertip_on_the_forearm_mesh():
    forearm = trimesh.load(mesh_files("upper_body")["r_forearm"], force="mesh")
    tip = fk(chain_of("upper_body"), {})
    local = np.linalg.solve(tip["r_forearm"], tip["r_fingertip"][:, 3])[:3]
    assert forearm.vertices[np.argmin(forearm.vertices[:, 2])] == pytest.approx(local, abs=1e-6)


@pytest.mark.parametrize("side", ["r", "l"])
def test_shoulder_and_elbow_signs(side):
    chain = chain_of("upper_body")
    sy = -1.0 if side == "r" else 1.0
    shoulder = np.array([0.0, sy * 0.19, 0.47])
    arm = 0.30 + 0.26 + 0.19
    tip = f"{side}_fingertip"
    # flexion +90 deg: the arm points forward (+x)
    p = fk(chain, {f"{side}_shoulder_flex": math.pi / 2})[tip][:3, 3]
    np.testing.assert_allclose(p - shoulder, [arm, 0, 0], atol=1e-6)
    # abduction +90 deg: the arm points sideways away from the body
    p = fk(chain, {f"{side}_shoulder_abd": math.pi / 2})[tip][:3, 3]
    np.testing.assert_allclose(p - shoulder, [0, sy * arm, 0], atol=1e-6)
    # elbow flexion +90 deg: the forearm points forward
    p = fk(chain, {f"{side}_elbow": math.pi / 2})[tip][:3, 3]
    np.testing.assert_allclose(p - shoulder, [0.45, 0, -0.30], atol=1e-6)
    # rotation about the upper arm: positive = internal, the flexed forearm swings to the belly
    p = fk(chain, {f"{side}_elbow": math.pi / 2, f"{side}_shoulder_rot": 0.5})[tip][:3, 3]
    assert (p - shoulder)[1] * sy < -0.1
    # shoulder_rot axis follows the upper arm: after flexion it spins about the arm itself
    frames = fk(chain, {f"{side}_shoulder_flex": 1.0, f"{side}_shoulder_rot": 0.7})
    ref = fk(chain, {f"{side}_shoulder_flex": 1.0})
    np.testing.assert_allclose(frames[f"{side}_forearm"][:3, 3], ref[f"{side}_forearm"][:3, 3], atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_neck_signs(model):
    chain = chain_of(model)
    rest = fk(chain, {})["chin"][:3, 3]
    nod = fk(chain, {"neck_flex": 0.5})["chin"][:3, 3]
    assert nod[2] < rest[2] - 0.02  # positive flexion: chin down
    left = fk(chain, {"neck_rot": 0.5})["chin"][:3, 3]
    assert left[1] > 0.03  # positive rotation: the face turns to the subject's left
    if model == "head_neck":
        top = fk(chain, {"neck_lat": 0.4})["head"][:3, 3]
        assert top[1] < -0.02  # positive lateral bend: towards the right shoulder


# --------------------------------------------------------------------------------------
# determinism


def test_make_assets_reproduces_committed_files(tmp_path):
    out = tmp_path / "assets"
    subprocess.run(
        [sys.executable, str(REPO / "scripts" / "make_assets.py"), "--out", str(out)],
        check=True, capture_output=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    made = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    committed = sorted(p.relative_to(REPO / "assets") for p in (REPO / "assets").rglob("*") if p.is_file())
    assert made == committed
    for rel in made:
        assert (out / rel).read_bytes() == (REPO / "assets" / rel).read_bytes(), rel


# --------------------------------------------------------------------------------------
# through the project's own model loader


@pytest.mark.parametrize("model", MODELS)
def test_body_model_loads(model):
    model_mod = pytest.importorskip("torchtrack.model")
    if not hasattr(model_mod, "BodyModel"):
        pytest.skip("torchtrack.model.BodyModel is not available")
    body = model_mod.BodyModel.from_urdf(urdf_of(model), dtype=torch.float64)
    assert list(body.joint_names) == MODELS[model]
    assert body.n_dof == len(MODELS[model])
    assert set(body.part_names) == set(mesh_files(model))
    assert {"torso", "head", "chin"} <= set(body.link_names)
    q = torch.zeros(1, body.n_dof, dtype=torch.float64)
    poses = body.link_poses(q)
    ref = fk(chain_of(model), {})
    for i, link in enumerate(body.link_names):
        np.testing.assert_allclose(poses[0, i].numpy(), ref[link], atol=1e-9)


def test_landmark_links():
    from torchtrack.model import read_urdf

    upper = read_urdf(urdf_of("upper_body"), allow_outside=True)
    assert set(upper.landmark_links) == {"r_fingertip", "l_fingertip", "chin"}
    head = read_urdf(urdf_of("head_neck"), allow_outside=True)
    assert "chin" in head.landmark_links and not any(head.link(n).visuals for n in head.landmark_links)


# --------------------------------------------------------------------------------------
# the full body


FULL_JOINTS = [
    "pelvis_tx", "pelvis_ty", "pelvis_tz", "pelvis_yaw", "pelvis_tilt", "pelvis_list",
    "lumbar_flex", "lumbar_lat", "lumbar_rot", "neck_flex", "neck_rot",
    *(f"{s}_{j}" for s in "rl" for j in ("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow", "pronation")),
    *(f"{s}_{j}" for s in "rl" for j in ("hip_flex", "hip_abd", "hip_rot", "knee", "ankle")),
]  # fmt: skip
FULL_LANDMARKS = {"head_top", "chin"} | {
    f"{s}_{n}" for s in "rl"
    for n in ("shoulder_centre", "elbow_centre", "wrist_centre", "fingertip", "hip_centre", "knee_centre",
              "ankle_centre", "heel", "toe")
}  # fmt: skip


def test_full_body_structure_and_readme():
    from torchtrack.model import read_urdf

    chain = chain_of("full_body")
    assert chain.get_joint_parameter_names() == FULL_JOINTS
    desc = read_urdf(assets.full_body_urdf())
    assert set(desc.landmark_links) == FULL_LANDMARKS
    kinds = {j.name: j.type for j in desc.joints if j.type != "fixed"}
    assert [n for n, k in kinds.items() if k == "prismatic"] == ["pelvis_tx", "pelvis_ty", "pelvis_tz"]
    assert kinds["pelvis_yaw"] == "continuous" and desc.root_link == "floor"
    # the README's table states every moving joint's axis and limits as the file has them
    text = (REPO / "assets" / "README.md").read_text()
    section = text.split("## `full_body/full_body.urdf`")[1].split("\n## ")[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| `") and cells[1] in ("revolute", "prismatic", "continuous"):
            rows[cells[0].strip("`")] = cells
    assert list(rows) == FULL_JOINTS
    for j in desc.joints:
        if j.type == "fixed":
            continue
        cells = rows[j.name]
        np.testing.assert_allclose([float(v) for v in cells[4].strip("()").split(",")], j.axis, atol=1e-12)
        if j.type == "continuous":
            assert cells[6] == "none"
        else:
            lo, hi = (float(v.replace("m", "")) for v in cells[6].split(".."))
            assert (lo, hi) == (j.lower, j.upper)


def test_full_body_fk_matches_pytorch_kinematics_with_the_free_root():
    """The project's kinematics against pytorch-kinematics on random poses, the free root included (yaw
    beyond pi, translations of metres)."""
    from torchtrack.model import BodyModel

    body = BodyModel.from_urdf(assets.full_body_urdf(), dtype=torch.float64)
    chain = chain_of("full_body")
    gen = torch.Generator().manual_seed(3)
    lo, hi = body.lower.clone(), body.upper.clone()
    lo[3], hi[3] = -7.0, 7.0  # the continuous yaw: more than a turn either way
    q = lo + (hi - lo) * torch.rand(16, body.n_dof, generator=gen, dtype=torch.float64)
    ours = body.link_poses(q)
    ref = chain.forward_kinematics(q)
    for i, link in enumerate(body.link_names):
        np.testing.assert_allclose(ours[:, i].numpy(), ref[link].get_matrix().numpy(), atol=1e-6, err_msg=link)


def test_full_body_rest_pose_and_floor():
    frames = fk(chain_of("full_body"), {})
    z = {n: frames[n][2, 3] for n in FULL_LANDMARKS}
    assert 1.65 < z["head_top"] < 1.85  # an average adult
    for s, sy in (("r", -1), ("l", 1)):
        assert z[f"{s}_hip_centre"] > z[f"{s}_knee_centre"] > z[f"{s}_ankle_centre"] > 0.05
        assert 0.0 < z[f"{s}_heel"] < 0.05 and 0.0 < z[f"{s}_toe"] < 0.05
        assert frames[f"{s}_toe"][0, 3] > 0.15 > -0.03 > frames[f"{s}_heel"][0, 3]  # toes forward
        assert frames[f"{s}_hip_centre"][1, 3] * sy > 0.05
    # the sole is flat on the floor (z = 0) at q = 0, and the landmarks of the feet lie on their meshes
    for s in "rl":
        foot = trimesh.load(mesh_files("full_body")[f"{s}_foot"], force="mesh")
        sole = foot.vertices[:, 2].min() + frames[f"{s}_foot"][2, 3]
        assert abs(sole) < 1e-6
        for mark in ("heel", "toe"):
            local = np.linalg.solve(frames[f"{s}_foot"], frames[f"{s}_{mark}"][:, 3])[:3]
            assert abs(trimesh.proximity.signed_distance(foot, local[None])[0]) < 2e-3


@pytest.mark.parametrize("side", ["r", "l"])
def test_full_body_leg_and_forearm_signs(side):
    chain = chain_of("full_body")
    sy = -1.0 if side == "r" else 1.0
    rest = fk(chain, {})

    def at(values, link):
        return fk(chain, values)[link][:3, 3] - rest[link][:3, 3]

    knee, ankle, toe = f"{side}_knee_centre", f"{side}_ankle_centre", f"{side}_toe"
    assert at({f"{side}_hip_flex": 0.5}, knee)[0] > 0.1  # flexion: the knee forward
    assert at({f"{side}_hip_abd": 0.4}, knee)[1] * sy > 0.1  # abduction: away from the midline
    d = at({f"{side}_hip_rot": 0.5}, toe)
    assert d[1] * sy < -0.05  # internal rotation: the toes turn inwards
    assert at({f"{side}_knee": 0.8}, ankle)[0] < -0.1  # flexion: the shank backwards
    assert at({f"{side}_ankle": 0.3}, toe)[2] > 0.03  # dorsiflexion: the toes up
    # pronation turns the palm backwards: the thumb side (+x of the forearm at rest) turns inwards
    R = fk(chain, {f"{side}_pronation": 0.5})[f"{side}_forearm"][:3, :3]
    assert R[:, 0][1] * sy < -0.3
    # the root: yaw turns the subject to its left, tilt pitches it forward, list raises the left hip
    assert fk(chain, {"pelvis_yaw": math.pi / 2})[toe][1, 3] > 0.15  # the toes, forward at rest, point left
    assert fk(chain, {"pelvis_tilt": 0.3})["head_top"][0, 3] > rest["head_top"][0, 3] + 0.2
    assert fk(chain, {"pelvis_list": 0.2})["l_hip_centre"][2, 3] > rest["l_hip_centre"][2, 3] + 0.01
