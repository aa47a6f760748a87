"""Exports (TRC, MOT, C3D, BVH) read back with format parsers written from the specs, ezc3d and bvhio."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchtrack.assets import head_neck_urdf, upper_body_urdf
from torchtrack.errors import TorchtrackError
from torchtrack.export import (
    EXPORT_NAMES,
    euler_angles,
    export_results,
    write_bvh,
    write_c3d,
    write_mot,
    write_trc,
)
from torchtrack.io import read_joints_csv, read_links_csv, write_png, write_results
from torchtrack.model import BodyModel

pytestmark = pytest.mark.filterwarnings("ignore:Importing PyGLM:PendingDeprecationWarning")

FPS = 30.0
FRAMES = np.arange(3, 10)  # results need not start at frame 0


# ----------------------------------------------------------------------------------------
# readers written from the OpenSim file format descriptions
# ----------------------------------------------------------------------------------------
def parse_trc(path: Path) -> dict:
    """A ``PathFileType 4 (X/Y/Z)`` TRC file: header dict, marker names, frames, times, (T, M, 3)."""
    lines = path.read_text(encoding="utf-8").split("\n")
    first = lines[0].split("\t")
    assert first[:3] == ["PathFileType", "4", "(X/Y/Z)"], first
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    assert keys == [
        "DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
        "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames",
    ]  # fmt: skip
    header = dict(zip(keys, values))
    names_row = lines[3].split("\t")
    assert names_row[:2] == ["Frame#", "Time"]
    markers = names_row[2::3]
    n = int(header["NumMarkers"])
    assert len(markers) == n and all(c == "" for k, c in enumerate(names_row[2:]) if k % 3)
    axes = lines[4].split("\t")
    assert axes[:2] == ["", ""]
    assert axes[2:] == [f"{a}{k}" for k in range(1, n + 1) for a in "XYZ"]
    rows = [ln.split("\t") for ln in lines[5:] if ln.strip()]
    assert len(rows) == int(header["NumFrames"])
    assert all(len(r) == 2 + 3 * n for r in rows)
    frames = np.array([int(r[0]) for r in rows])
    data = np.array([[float(c) for c in r[1:]] for r in rows])
    return {
        "file": first[3],
        "header": header,
        "markers": markers,
        "frames": frames,
        "times": data[:, 0],
        "xyz": data[:, 1:].reshape(len(rows), n, 3),
    }


def parse_mot(path: Path) -> dict:
    """An OpenSim Storage ``.mot``: name, ``key=value`` header up to ``endheader``, labels, data."""
    lines = path.read_text(encoding="utf-8").split("\n")
    end = lines.index("endheader")
    name = lines[0]
    header = dict(ln.split("=", 1) for ln in lines[1:end] if "=" in ln)
    labels = lines[end + 1].split("\t")
    data = np.array([[float(c) for c in ln.split("\t")] for ln in lines[end + 2 :] if ln.strip()])
    assert data.shape == (int(header["nRows"]), int(header["nColumns"])) == (len(data), len(labels))
    return {"name": name, "header": header, "labels": labels, "data": data}


def y_up(p: np.ndarray) -> np.ndarray:
    """OpenSim axes from the z-up world, written out by hand: X = x, Y = z, Z = -y."""
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


# ----------------------------------------------------------------------------------------
# fixtures: a results folder from forward kinematics, and the session it names
# ----------------------------------------------------------------------------------------
CALIBRATION = """
[cam_0]
name = "front"
size = [8, 6]
matrix = [[10.0, 0.0, 3.5], [0.0, 10.0, 2.5], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [1.5707963267948966, 0.0, 0.0]
translation = [0.0, 1.0, 3.0]
fisheye = false

[metadata]
units = "m"
"""


def make_session(root: Path, n: int) -> Path:
    shutil.copytree(upper_body_urdf().parent, root / "model")
    (root / "session.toml").write_text(
        f'[session]\nname = "export"\nfps = {FPS}\n\n[model]\nurdf = "model/{upper_body_urdf().name}"\n'
        "root_xyz = [0.3, -0.2, 0.1]\nroot_rpy = [0.1, -0.2, 2.5]\n",
        encoding="utf-8",
    )
    (root / "calibration.toml").write_text(CALIBRATION, encoding="utf-8")
    write_png(root / "background" / "front.png", np.zeros((6, 8), np.uint8))
    for k in range(n):
        write_png(root / "frames" / "front" / f"{k:06d}.png", np.zeros((6, 8), np.uint8))
    return root


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel.from_urdf(upper_body_urdf(), node_budget=4, dtype=torch.float64)


def varied_q(model: BodyModel, T: int) -> np.ndarray:
    """Joint values sweeping most of each joint's range, different per joint."""
    lo = np.maximum(model.lower.numpy(), -3.0)
    hi = np.minimum(model.upper.numpy(), 3.0)
    s = np.linspace(0.05, 0.95, T)[:, None]
    phase = np.arange(model.n_dof)[None, :]
    return lo + (hi - lo) * (0.5 + 0.45 * np.sin(2 * np.pi * s + phase))


@pytest.fixture(scope="module")
def results(tmp_path_factory, model) -> Path:
    tmp = tmp_path_factory.mktemp("export")
    session = make_session(tmp / "session", int(FRAMES[-1]) + 1)
    q = varied_q(model, len(FRAMES))
    root = BodyModel.root_transform([0.3, -0.2, 0.1], [0.1, -0.2, 2.5], dtype=torch.float64)
    poses = model.link_poses(torch.from_numpy(q), root).numpy()
    return write_results(
        tmp / "results", joint_names=model.joint_names, frames=FRAMES, times=FRAMES / FPS, q=q,
        link_names=model.link_names, link_poses=poses, run_info={"session": str(session)},
    )  # fmt: skip


@pytest.fixture(scope="module")
def exported(results, tmp_path_factory) -> dict[str, Path]:
    """All four formats, the model found through run.json's session."""
    return export_results(results, out_dir=tmp_path_factory.mktemp("exported"))


# ----------------------------------------------------------------------------------------
# TRC
# ----------------------------------------------------------------------------------------
def test_trc_round_trip(results, exported):
    links = read_links_csv(results / "links.csv")
    trc = parse_trc(exported["trc"])
    h = trc["header"]
    assert trc["file"] == EXPORT_NAMES["trc"] and exported["trc"].name == EXPORT_NAMES["trc"]
    assert float(h["DataRate"]) == float(h["CameraRate"]) == float(h["OrigDataRate"]) == FPS
    assert int(h["NumFrames"]) == int(h["OrigNumFrames"]) == len(FRAMES)
    assert int(h["NumMarkers"]) == len(links.link_names) == 14
    assert h["Units"] == "mm"
    assert int(h["OrigDataStartFrame"]) == FRAMES[0] + 1
    assert trc["markers"] == list(links.link_names)
    np.testing.assert_array_equal(trc["frames"], FRAMES + 1)
    np.testing.assert_allclose(trc["times"], FRAMES / FPS, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trc["xyz"], y_up(links.positions) * 1000.0, rtol=0, atol=1e-6)
    # y is up: the head is above the torso and the fingertips' heights equal the world z
    head, torso = trc["markers"].index("head"), trc["markers"].index("torso")
    assert np.all(trc["xyz"][:, head, 1] > trc["xyz"][:, torso, 1] + 400.0)


def test_trc_world_axes_and_inferred_rate(results, tmp_path):
    links = read_links_csv(results / "links.csv")
    out = write_trc(tmp_path / "z.trc", links, y_up=False)  # rate from time stamps
    trc = parse_trc(out)
    assert float(trc["header"]["DataRate"]) == FPS
    np.testing.assert_allclose(trc["xyz"], links.positions * 1000.0, rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------
# MOT
# ----------------------------------------------------------------------------------------
def test_mot_round_trip(results, exported, model):
    joints = read_joints_csv(results / "joints.csv")
    mot = parse_mot(exported["mot"])
    assert mot["name"] == "coordinates"
    assert mot["header"] == {
        "version": "1", "nRows": str(len(FRAMES)), "nColumns": str(model.n_dof + 1), "inDegrees": "yes",
    }  # fmt: skip
    # the arm's flexion, adduction and elbow take OpenSim's names and signs, the rest keep ours
    renamed = {f"{s}_{ours}": (f"{theirs}_{s}", sign) for s in "rl" for ours, theirs, sign in (
        ("shoulder_flex", "arm_flex", 1), ("shoulder_abd", "arm_add", -1), ("elbow", "elbow_flex", 1))}
    assert mot["labels"] == ["time", *(renamed.get(n, (n,))[0] for n in model.joint_names)]
    signs = np.array([renamed.get(n, (n, 1))[1] for n in model.joint_names], dtype=float)
    np.testing.assert_allclose(mot["data"][:, 0], FRAMES / FPS, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mot["data"][:, 1:], np.degrees(joints.q) * signs, rtol=0, atol=1e-6)
    assert np.abs(mot["data"][:, 1:]).max() > 90.0  # really degrees
    plain = parse_mot(write_mot(exported["mot"].parent / "plain.mot", joints, model, opensim_names=False))
    assert plain["labels"] == ["time", *model.joint_names]
    np.testing.assert_allclose(plain["data"][:, 1:], np.degrees(joints.q), rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------
# C3D (ezc3d)
# ----------------------------------------------------------------------------------------
def test_c3d_read_by_ezc3d(results, exported, model):
    import ezc3d

    links = read_links_csv(results / "links.csv")
    joints = read_joints_csv(results / "joints.csv")
    c = ezc3d.c3d(str(exported["c3d"]))
    point, analog = c["parameters"]["POINT"], c["parameters"]["ANALOG"]
    assert list(point["LABELS"]["value"]) == list(model.link_names)
    assert float(point["RATE"]["value"][0]) == FPS
    assert list(point["UNITS"]["value"]) == ["mm"]
    assert c["header"]["points"]["first_frame"] == FRAMES[0]
    assert c["header"]["points"]["last_frame"] == FRAMES[-1]
    pts = c["data"]["points"]  # (4, L, T), world z up, mm
    assert pts.shape == (4, len(model.link_names), len(FRAMES))
    np.testing.assert_allclose(pts[:3].transpose(2, 1, 0), links.positions * 1000.0, rtol=0, atol=1e-3)
    assert list(analog["LABELS"]["value"]) == list(model.joint_names)
    assert list(analog["UNITS"]["value"]) == ["deg"] * model.n_dof
    assert float(analog["RATE"]["value"][0]) == FPS
    ana = c["data"]["analogs"]  # (1, D, T)
    np.testing.assert_allclose(ana[0].T, np.degrees(joints.q), rtol=0, atol=1e-4)


# ----------------------------------------------------------------------------------------
# BVH (bvhio)
# ----------------------------------------------------------------------------------------
def bvh_world_positions(path: Path) -> tuple[dict[str, np.ndarray], float]:
    """World position of every BVH joint per frame, from bvhio, and the frame time."""
    bvhio = pytest.importorskip("bvhio")

    container = bvhio.readAsBvh(str(path))
    root = bvhio.readAsHierarchy(str(path))
    layout = [j for j, _, _ in root.layout()]
    out = {j.Name: np.zeros((container.FrameCount, 3)) for j in layout}
    for i in range(container.FrameCount):
        root.loadPose(i, recursive=True)
        for j in layout:
            out[j.Name][i] = np.array(j.PositionWorld)
    return out, float(container.FrameTime)


def test_bvh_read_by_bvhio(results, exported, model):
    links = read_links_csv(results / "links.csv")
    pos, frame_time = bvh_world_positions(exported["bvh"])
    assert frame_time == pytest.approx(1.0 / FPS, rel=1e-12)
    assert set(pos) == set(model.link_names)  # intermediate shoulder links are joints too
    expected = y_up(links.positions) * 100.0  # cm
    for k, name in enumerate(links.link_names):
        np.testing.assert_allclose(pos[name], expected[:, k], rtol=0, atol=0.01, err_msg=name)  # 0.1 mm


def test_bvh_hierarchy_text(exported):
    text = exported["bvh"].read_text(encoding="utf-8")
    head = text.split("MOTION")[0]
    assert head.startswith("HIERARCHY\nROOT torso\n")
    assert "CHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation" in head
    assert head.count("JOINT ") == 13 and head.count("End Site") == 3  # chin and fingertips
    assert "JOINT r_shoulder_abd_link" in head
    # the neck's offset is the URDF joint origin, in centimetres
    assert "JOINT neck\n  {\n    OFFSET 0.0 0.0 55.0\n" in head


PRISMATIC_URDF = """<robot name="slider">
  <link name="world"/>
  <joint name="tx" type="prismatic">
    <parent link="world"/><child link="carriage"/>
    <origin xyz="0.1 0 0.2" rpy="0 0 0.3"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <link name="carriage"/>
  <joint name="hinge" type="revolute">
    <parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0.05 0" rpy="0.2 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <link name="arm">
    <visual><geometry><box size="0.05 0.05 0.4"/></geometry></visual>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="arm"/><child link="tip"/><origin xyz="0 0 -0.4"/>
  </joint>
  <link name="tip"/>
</robot>
"""


def test_prismatic_joints_mot_metres_and_bvh_position_channels(tmp_path):
    urdf = tmp_path / "slider.urdf"
    urdf.write_text(PRISMATIC_URDF, encoding="utf-8")
    m = BodyModel.from_urdf(urdf, node_budget=4, dtype=torch.float64)
    T = 5
    q = np.stack([np.linspace(-0.5, 1.5, T), np.linspace(-2.5, 2.5, T)], axis=1)
    root = BodyModel.root_transform([1.0, 2.0, 0.5], [0.0, 0.0, -0.7], dtype=torch.float64)
    poses = m.link_poses(torch.from_numpy(q), root).numpy()
    fr = np.arange(T)
    res = write_results(
        tmp_path / "res", joint_names=m.joint_names, frames=fr, times=fr / 50.0, q=q,
        link_names=m.link_names, link_poses=poses, run_info={},
    )  # fmt: skip
    paths = export_results(res, ("mot", "bvh"), model=urdf)
    mot = parse_mot(paths["mot"])
    np.testing.assert_allclose(mot["data"][:, 1], q[:, 0], rtol=0, atol=1e-12)  # metres
    np.testing.assert_allclose(mot["data"][:, 2], np.degrees(q[:, 1]), rtol=0, atol=1e-9)
    text = paths["bvh"].read_text(encoding="utf-8")
    assert "JOINT carriage\n  {\n    OFFSET 10.0 0.0 20.0\n    CHANNELS 6 Xposition" in text
    pos, frame_time = bvh_world_positions(paths["bvh"])
    assert frame_time == pytest.approx(1 / 50.0)
    expected = y_up(poses[..., :3, 3]) * 100.0
    for k, name in enumerate(m.link_names):
        np.testing.assert_allclose(pos[name], expected[:, k], rtol=0, atol=0.01, err_msg=name)
    # metres and millimetres scale everything, the world axes stay when asked
    out = write_bvh(tmp_path / "m.bvh", read_links_csv(res / "links.csv"), urdf, units="mm", y_up=False)
    pos_mm, _ = bvh_world_positions(out)
    np.testing.assert_allclose(pos_mm["tip"], poses[:, -1, :3, 3] * 1000.0, rtol=0, atol=0.1)


# ----------------------------------------------------------------------------------------
# the Euler decomposition against an explicit composition
# ----------------------------------------------------------------------------------------
def axis_rotation(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.radians(deg)
    c, s, o, i = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    m = {
        "X": [[i, o, o], [o, c, -s], [o, s, c]],
        "Y": [[c, o, s], [o, i, o], [-s, o, c]],
        "Z": [[c, -s, o], [s, c, o], [o, o, i]],
    }[axis]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


@pytest.mark.parametrize("order", ["YZX", "ZXY", "XYZ"])
def test_euler_angles_compose_back_and_unwrap(order):
    rng = np.random.default_rng(1)
    R = Rotation.random(50, random_state=3).as_matrix()
    ang = euler_angles(R, order)
    back = axis_rotation(order[0], ang[:, 0]) @ axis_rotation(order[1], ang[:, 1]) @ axis_rotation(order[2], ang[:, 2])
    np.testing.assert_allclose(back, R, rtol=0, atol=1e-10)
    # a steady turn about the first axis past 180 degrees gives no jump
    turn = np.linspace(0.0, 400.0, 41) + rng.normal(scale=0.1, size=41)
    ang = euler_angles(axis_rotation(order[0], turn), order)
    np.testing.assert_allclose(ang[:, 0], turn, atol=1e-9)
    assert np.abs(np.diff(ang, axis=0)).max() < 20.0


def test_bvh_root_order_is_regular_for_an_upright_subject_turning():
    """The y-up root of an upright subject is Rx(-90); turning about the vertical stays regular in YZX."""
    from torchtrack.export import Y_UP_FROM_Z_UP

    yaw = np.linspace(-170.0, 550.0, 73)
    R = Y_UP_FROM_Z_UP @ axis_rotation("Z", yaw)  # world z up -> y up
    ang = euler_angles(R, "YZX")
    np.testing.assert_allclose(ang, np.stack([yaw, 0 * yaw, -90 + 0 * yaw], axis=1), atol=1e-9)


# ----------------------------------------------------------------------------------------
# links from joints, explicit model, errors, atomicity
# ----------------------------------------------------------------------------------------
def test_links_from_joints_when_links_csv_is_absent(results, exported, tmp_path):
    res = tmp_path / "res"
    res.mkdir()
    shutil.copy(results / "joints.csv", res / "joints.csv")
    root = BodyModel.root_transform([0.3, -0.2, 0.1], [0.1, -0.2, 2.5], dtype=torch.float64).numpy()
    out = export_results(res, ("trc",), model=upper_body_urdf(), root=root)
    a, b = parse_trc(out["trc"]), parse_trc(exported["trc"])
    np.testing.assert_allclose(a["xyz"], b["xyz"], rtol=0, atol=1e-6)


def test_explicit_model_without_run_json(results, tmp_path, model):
    res = tmp_path / "res"
    res.mkdir()
    for name in ("joints.csv", "links.csv"):
        shutil.copy(results / name, res / name)
    assert set(export_results(res, model=model)) == {"trc", "mot", "c3d", "bvh"}
    assert export_results(res, ("trc",))["trc"].is_file()  # markers need no model
    with pytest.raises(TorchtrackError, match="pass model=") as info:
        export_results(res, ("bvh",))
    assert str(res) in str(info.value) and "\n" not in str(info.value)


def one_line(info, path) -> None:
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg


def test_bad_inputs_name_the_file(results, tmp_path):
    with pytest.raises(TorchtrackError) as info:
        export_results(tmp_path / "nowhere")
    one_line(info, tmp_path / "nowhere")
    res = tmp_path / "res"
    shutil.copytree(results, res)
    links = res / "links.csv"
    links.write_text(links.read_text().replace("torso", "torso,oops", 1), encoding="utf-8")
    with pytest.raises(TorchtrackError) as info:
        export_results(res, ("trc",), model=upper_body_urdf())
    one_line(info, links)
    (res / "run.json").write_text('{"session": "/no/such/session"}', encoding="utf-8")
    with pytest.raises(TorchtrackError) as info:
        export_results(res, ("mot",))
    one_line(info, res / "run.json")
    with pytest.raises(ValueError, match="unknown export format"):
        export_results(res, ("fbx",))


def test_model_mismatch_and_uneven_frames_keep_old_files(results, tmp_path):
    links = read_links_csv(results / "links.csv")
    joints = read_joints_csv(results / "joints.csv")
    dest = tmp_path / "motion.bvh"
    dest.write_text("old", encoding="utf-8")
    with pytest.raises(TorchtrackError, match="lack link") as info:
        write_bvh(dest, links, head_neck_urdf())  # another model
    one_line(info, dest)
    with pytest.raises(TorchtrackError, match="not a moving joint") as info:
        write_mot(tmp_path / "x.mot", joints, head_neck_urdf())
    one_line(info, tmp_path / "x.mot")
    gap = type(links)(np.array([0, 1, 3, 4, 5, 6, 7]), links.times, links.link_names, links.positions, links.quats)
    with pytest.raises(TorchtrackError, match="follows frame 1"):
        write_bvh(dest, gap, upper_body_urdf())
    with pytest.raises(TorchtrackError, match="follows frame 1"):
        write_c3d(tmp_path / "x.c3d", gap)
    assert dest.read_text(encoding="utf-8") == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motion.bvh"]  # no temporary files left
