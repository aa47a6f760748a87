"""The whole body: its protocol's inverse kinematics, a leg hidden behind the other, a root that turns
through a full turn in every output."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchtrack.assets import full_body_urdf
from torchtrack.model import BodyModel


@pytest.fixture(scope="module")
def body():
    return BodyModel.from_urdf(full_body_urdf(), dtype=torch.float64, node_budget=1200)


def test_whole_body_protocol_follows_the_markers(body):
    """``synth fullbody``: the legs' IK meets the retargeted knee and ankle targets, the pose keeps to
    the joint limits and the feet stay on the floor."""
    from torchtrack.synth.fullbody import full_body_serve

    motion = full_body_serve(body, n_frames=25)
    info = motion.info
    assert motion.model == "full_body" and motion.q.shape == (25, body.n_dof)
    assert info["ik_residual_leg_rms_m"] < 0.03 and info["ik_residual_leg_max_m"] < 0.06
    assert info["ik_residual_arm_rms_m"] < 0.08
    q = torch.as_tensor(motion.q)
    assert bool((q >= body.lower - 1e-9).all() and (q <= body.upper + 1e-9).all())
    assert np.abs(np.diff(motion.q, axis=0)).max() < 0.35  # continuous at 50 fps
    T = body.link_poses(q).numpy()
    names = list(body.link_names)
    feet = [names.index(f"{s}_{p}") for s in "rl" for p in ("heel", "toe")]
    lowest = T[:, feet, 2, 3].min(axis=1)
    assert lowest.min() > -0.06 and np.median(np.abs(lowest)) < 0.03


def test_a_leg_hidden_behind_the_other_gets_no_force_from_that_camera(body):
    """Legs crossing seen from the side: the far shank is hidden behind the near leg, so the side camera
    is not selected for it and none of its contour points is matched to it; the front camera still is."""
    from torchtrack.appearance import synthesize_appearance
    from torchtrack.camera import Cameras
    from torchtrack.config import SelectionSettings
    from torchtrack.matching import ContourObservations, match_points
    from torchtrack.selection import CameraSelector

    q = torch.zeros(1, body.n_dof, dtype=torch.float64)
    J = list(body.joint_names)
    q[0, J.index("l_hip_abd")] = -0.12  # the left foot crosses towards the midline, behind the right leg
    q[0, J.index("r_hip_abd")] = -0.05
    # "side" on the subject's right looks along +y at the shanks; "front" looks along -x
    cams = Cameras.look_at(["side", "front"], [[0.0, -3.5, 0.45], [3.5, 0.0, 0.45]],
                           [[0.0, 0.0, 0.45], [0.0, 0.0, 0.45]], size=(320, 240), focal=500.0)  # fmt: skip
    app = synthesize_appearance(body, cams, q)
    selector = CameraSelector(body, cams, SelectionSettings(method="visible"), torch.eye(4, dtype=torch.float64))
    mask, vi, _ = selector(app, q)
    l_shank, r_shank = body.part_names.index("l_shank"), body.part_names.index("r_shank")
    assert float(vi[0, 0, l_shank]) < 0.2 and float(vi[0, 0, r_shank]) > 0.8
    assert not bool(mask[0, 0, l_shank]) and bool(mask[0, 1, l_shank]) and bool(mask[0, 0, r_shank])
    # contour points of every camera, the model's own contour: the side camera's feed no left-shank node
    rows = []
    for c in range(len(cams)):
        sel = app.contour[0, c]
        n = app.n_cam[0, c][sel]
        rows.append({"z": app.uv[0, c][sel], "normal": torch.nn.functional.normalize(n[:, :2], dim=-1), "k": n,
                     "weight": torch.ones(int(sel.sum()), dtype=torch.float64)})  # fmt: skip
    obs = ContourObservations.stack([rows], dtype=torch.float64)
    eps = torch.full((len(body.part_names),), 0.5, dtype=torch.float64)
    m = match_points(obs, app, body.node_part, eps, camera_mask=mask)
    part_of = body.node_part[m.node]
    assert not bool((m.valid[0, 0] & (part_of[0, 0] == l_shank)).any())
    assert bool((m.valid[0, 1] & (part_of[0, 1] == l_shank)).any())


def test_root_yaw_through_a_full_turn_in_every_output(body, tmp_path):
    """A subject walking a circle turns by 2.2 pi: joints.csv keeps the unwrapped yaw, kinematics.csv has
    no jump in the pelvis velocity, the MOT's yaw column is continuous degrees and the BVH's world
    positions are the links' (its Euler channels with no jump)."""
    from torchtrack.export import export_results
    from torchtrack.io import read_joints_csv, write_results

    n, fps = 60, 30.0
    t = np.arange(n) / fps
    turn = np.linspace(0.0, 2.2 * math.pi, n)
    J = list(body.joint_names)
    q = np.zeros((n, body.n_dof))
    q[:, J.index("pelvis_tx")] = 0.8 * np.sin(turn)
    q[:, J.index("pelvis_ty")] = 0.8 * (1 - np.cos(turn))
    q[:, J.index("pelvis_yaw")] = turn
    q[:, J.index("r_hip_flex")] = 0.3 * np.sin(4 * turn)
    q[:, J.index("l_hip_flex")] = -0.3 * np.sin(4 * turn)
    poses = body.link_poses(torch.as_tensor(q)).numpy()
    res = write_results(tmp_path / "res", joint_names=J, frames=np.arange(n), times=t, q=q,
                        link_names=body.link_names, link_poses=poses, run_info={})  # fmt: skip
    back = read_joints_csv(res / "joints.csv")
    np.testing.assert_allclose(np.asarray(back.q)[:, J.index("pelvis_yaw")], turn, atol=1e-9)
    kin = np.genfromtxt(res / "kinematics.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    pel = kin[kin["link"] == "pelvis"]
    speed = np.hypot(pel["vx"], pel["vy"])
    expected = 0.8 * (2.2 * math.pi / (t[-1]))
    assert np.abs(speed[1:-1] - expected).max() < 0.02 * expected  # a steady walk, no spike at +-pi
    paths = export_results(res, ("mot", "bvh"), model=full_body_urdf())
    from test_export import bvh_world_positions, parse_mot, y_up

    mot = parse_mot(paths["mot"])
    col = mot["labels"].index("pelvis_yaw")  # the root keeps its own names
    np.testing.assert_allclose(mot["data"][:, col], np.degrees(turn), atol=1e-6)
    col = mot["labels"].index("hip_flexion_r")  # a hip has OpenSim's
    np.testing.assert_allclose(mot["data"][:, col], np.degrees(q[:, J.index("r_hip_flex")]), atol=1e-6)
    assert "hip_adduction_l" in mot["labels"] and "knee_angle_r" in mot["labels"] and "l_hip_abd" not in mot["labels"]
    pos, _ = bvh_world_positions(paths["bvh"])
    expected_pos = y_up(poses[..., :3, 3]) * 100.0
    for k, name in enumerate(body.link_names):
        np.testing.assert_allclose(pos[name], expected_pos[:, k], rtol=0, atol=0.05, err_msg=name)
    motion = paths["bvh"].read_text(encoding="utf-8").split("Frame Time:")[1].strip().splitlines()[1:]
    values = np.array([[float(v) for v in line.split()] for line in motion])
    assert np.abs(np.diff(values, axis=0)).max() < 45.0  # degrees or centimetres per frame: no wrap


def test_walk_plants_its_feet_and_turns_more_than_half_a_turn(body):
    """``synth walk``: the published curves give a walking speed, the carrying foot does not slide on the
    floor, and the circle turns the root by more than pi in five seconds."""
    from torchtrack.synth.walk import gait_angles, walk

    motion = walk(body, n_frames=150)
    info = motion.info
    assert 0.8 < info["mean_speed_m_s"] < 1.5 and info["yaw_turned_rad"] > math.pi
    # the hip's curve is Perry's: 20 degrees at initial contact, 10 of extension at the end of stance
    ang = gait_angles(np.array([0.0, 0.5]))
    np.testing.assert_allclose(np.degrees(ang["r_hip_flex"]), [20.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(np.degrees(ang["l_hip_flex"]), [-10.0, 20.0], atol=1e-9)
    # the carrying foot's contact (the lowest of its heel, ball and toe) stays where it is on the floor
    from torchtrack.synth.walk import contact_points

    pts_all = contact_points(body, motion.q)
    phase = np.mod(np.arange(150) / motion.fps / 1.1, 1.0)
    carry = np.where((phase >= 0.06) & (phase < 0.56), "r", "l")
    slide = []
    for k in range(1, 150):
        if carry[k] != carry[k - 1]:
            continue
        pts = pts_all[carry[k]]
        c = int(np.argmin(pts[k - 1, :, 2]))
        assert abs(pts[k - 1, c, 2]) < 1e-6  # on the floor
        slide.append(np.linalg.norm(pts[k, c, :2] - pts[k - 1, c, :2]))
    assert len(slide) > 100 and max(slide) < 1e-6
    # the ball lies on the sole, between the ankle and the toe, at rest
    rest = contact_points(body, np.zeros((1, body.n_dof)))["r"][0]
    assert abs(rest[1, 2]) < 1e-9 and 0.1 < rest[1, 0] < rest[2, 0]
