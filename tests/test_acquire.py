"""The modelling phase: shape space, written models, the outline fit and ``torchtrack acquire``."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
import trimesh

from torchtrack.acquire import FitSettings, fit_shape, shape_space, signed_outline_distance, write_model
from torchtrack.acquire.fit import Kinematics, sample_map
from torchtrack.acquire.shape import deform_points, joint_origins, part_dimensions, template_offset
from torchtrack.assets import upper_body_urdf
from torchtrack.camera import Cameras
from torchtrack.errors import TorchtrackError
from torchtrack.model import BodyModel, read_urdf
from torchtrack.testing import gradcheck64, seed_everything

CHAIN_URDF = """<?xml version="1.0"?>
<robot name="chain">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 1.0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <link name="upper">
    <visual><origin xyz="0 0 -0.15" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.3"/></geometry></visual>
  </link>
  <joint name="j2" type="revolute">
    <parent link="upper"/><child link="lower"/>
    <origin xyz="0 0 -0.3" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <link name="lower">
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="capsule.obj"/></geometry></visual>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="lower"/><child link="tip"/><origin xyz="0 0 -0.3" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
"""


def _chain(tmp_path):
    """A cylinder and a capsule on two revolute joints, with a fingertip landmark at the capsule's end."""
    cap = trimesh.creation.capsule(height=0.3 - 2 * 0.04, radius=0.04, count=[24, 24])
    v, f = trimesh.remesh.subdivide_to_size(cap.vertices, cap.faces, max_edge=0.015)  # rings along its length
    v[:, 2] -= v[:, 2].max()  # from z = 0 down to z = -0.3
    folder = tmp_path / "chain"
    folder.mkdir()
    trimesh.Trimesh(v, f).export(folder / "capsule.obj")
    (folder / "chain.urdf").write_text(CHAIN_URDF)
    return BodyModel.from_urdf(folder / "chain.urdf", node_budget=400, dtype=torch.float64)


def _render_masks(model, q, cams):
    """Silhouettes (T, C, H, W) of a model at poses ``q`` by the independent ray-casting renderer."""
    from torchtrack.synth.generate import posed_meshes
    from torchtrack.synth.render import Renderer, cameras_from_rig

    parts = []
    for name in model.part_names:
        m = model.part_meshes[name]
        parts.append((model.link_names.index(name), np.asarray(m.vertices), np.asarray(m.vertex_normals),
                      np.asarray(m.faces)))
    renderer = Renderer(cameras_from_rig(cams), n_parts=len(parts), seed=0)
    poses = model.link_poses(q).numpy()
    out = []
    for k in range(len(q)):
        views = renderer.render(renderer.build_scene(posed_meshes(parts, poses[k]), list(range(len(parts)))))
        out.append([v.coverage >= 0.5 for v in views])
    return np.array(out)


def _rig():
    target = [[0.0, 0.0, 0.75]] * 3
    eyes = [[1.6, 0.0, 0.75], [0.0, 1.6, 0.75], [1.0, 1.0, 1.9]]
    # rolled about their axes, so that no outline runs along the pixel grid (where a binary silhouette's
    # quantisation does not average out along the outline)
    return Cameras.look_at(["a", "b", "c"], eyes, target, up=(0.25, -0.2, 1.0), size=(320, 240), focal=500.0)


def _chain_case(tmp_path, offset):
    """Template, shape space, rig, poses and the observed outlines of the chain deformed by ``offset``."""
    template = _chain(tmp_path)
    space = shape_space(template)
    true_urdf = write_model(template, space, torch.as_tensor(offset), tmp_path / "true")
    truth = BodyModel.from_urdf(true_urdf, dtype=torch.float64)
    q = torch.tensor([[0.3, 0.2], [-0.4, 0.9], [0.8, -0.6], [0.1, 1.4]], dtype=torch.float64)
    cams = _rig()
    masks = _render_masks(truth, q, cams)
    sdt = torch.from_numpy(np.stack([[signed_outline_distance(m) for m in row] for row in masks]))
    return template, space, cams, q, sdt


# -- shape space -----------------------------------------------------------------------------


def test_shape_space_of_the_upper_body():
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    space = shape_space(model)
    i = {n: k for k, n in enumerate(space.part_names)}
    np.testing.assert_allclose(space.axis[i["r_forearm"]], [0, 0, -1])
    assert space.length[i["r_forearm"]] == pytest.approx(0.45)  # to the fingertip landmark
    assert space.length[i["r_upper_arm"]] == pytest.approx(0.3)  # to the elbow
    assert space.length[i["torso"]] == pytest.approx(0.55)  # to the neck
    assert space.length_group[i["l_forearm"]] == space.length_group[i["r_forearm"]]
    assert len(set(shape_space(model, symmetric=False).length_group)) == len(space.part_names)


def test_hidden_parts_are_carried_by_the_parts_below_them():
    from torchtrack.assets import full_body_urdf

    space = shape_space(BodyModel.from_urdf(full_body_urdf(), dtype=torch.float64))
    names = space.part_names
    below = {names[p]: {names[c] for c in cs} for p, cs in enumerate(space.carries)}
    assert below["pelvis"] == {"torso", "r_thigh", "l_thigh"}  # through the hips' links without geometry
    assert below["neck"] == {"head"} and below["r_shank"] == {"r_foot"} and below["head"] == set()


def test_landmarks_and_joints_scale_with_their_segment():
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    space = shape_space(model)
    theta = torch.zeros(space.n_parts, 4, dtype=torch.float64)
    p = space.part_names.index("r_forearm")
    theta[p, 0] = math.log(1.1)
    theta[space.part_names.index("r_upper_arm"), 0] = math.log(0.9)
    o = joint_origins(space, theta)
    tip = model.link_names.index("r_fingertip")
    elbow = model.link_names.index("r_forearm")
    torch.testing.assert_close(o[tip], torch.tensor([0, 0, -0.45 * 1.1], dtype=torch.float64))
    torch.testing.assert_close(o[elbow], torch.tensor([0, 0, -0.3 * 0.9], dtype=torch.float64))
    # a girth scale moves the surface radially only
    theta[p, 1:] = math.log(1.2)
    pts = torch.tensor([[0.03, 0.0, -0.225]], dtype=torch.float64)
    out = deform_points(space, theta, torch.tensor([p]), pts)
    torch.testing.assert_close(out, torch.tensor([[0.036, 0.0, -0.225 * 1.1]], dtype=torch.float64))


def test_deformation_gradient_matches_finite_differences():
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    space = shape_space(model)
    seed_everything(0)
    pts = torch.randn(12, 3, dtype=torch.float64) * 0.1
    part = torch.arange(12) % space.n_parts
    theta = 0.05 * torch.randn(space.n_parts, 4, dtype=torch.float64)
    assert gradcheck64(lambda th: deform_points(space, th, part, pts), (theta,))


def test_kinematics_matches_the_body_model():
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    kin = Kinematics(model)
    seed_everything(1)
    q = torch.randn(5, model.n_dof, dtype=torch.float64)
    root = BodyModel.root_transform([0.1, -0.2, 1.0], [0.1, 0.2, 0.3])
    R, t = kin(q, joint_origins(shape_space(model), torch.zeros(7, 4, dtype=torch.float64)), root)
    T = model.link_poses(q, root)
    torch.testing.assert_close(R, T[..., :3, :3])
    torch.testing.assert_close(t, T[..., :3, 3])


# -- written models --------------------------------------------------------------------------


def test_written_model_reads_back_with_the_template_tree(tmp_path):
    import pytorch_kinematics as pk

    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    space = shape_space(model)
    theta = torch.as_tensor(template_offset(space, 10.0, seed=3))
    urdf = write_model(model, space, theta, tmp_path / "subject", urdf_name="subject.urdf")
    desc, tmpl = read_urdf(urdf), model.description
    assert desc.link_names == tmpl.link_names and desc.joint_names == tmpl.joint_names
    for a, b in zip(desc.joints, tmpl.joints):
        assert (a.name, a.type, a.parent, a.child, a.axis, a.lower, a.upper) == (
            b.name, b.type, b.parent, b.child, b.axis, b.lower, b.upper)
    assert desc.landmark_links == tmpl.landmark_links
    fitted = BodyModel.from_urdf(urdf, dtype=torch.float64)  # checks pytorch-kinematics reads it alike
    chain = pk.build_chain_from_urdf(desc.text)
    assert sorted(chain.get_joint_parameter_names()) == sorted(tmpl.joint_names)
    # the written joint origins are the shape space's
    o = joint_origins(space, theta).numpy()
    for j in desc.joints:
        np.testing.assert_allclose(j.origin.xyz, o[model.link_names.index(j.child)], atol=1e-6)
    # a fresh shape space of the written model measures the fitted dimensions
    d_fit = part_dimensions(space, theta)
    d_read = part_dimensions(shape_space(fitted), torch.zeros_like(theta))
    for name in space.part_names:
        assert d_read[name]["length_mm"] == pytest.approx(d_fit[name]["length_mm"], abs=0.01)
        for k in range(3):
            assert d_read[name][f"radius_{k}_mm"] == pytest.approx(d_fit[name][f"radius_{k}_mm"], abs=0.01)


def test_write_model_refuses_an_existing_folder_and_non_finite_shapes(tmp_path):
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    space = shape_space(model)
    theta = torch.zeros(space.n_parts, 4, dtype=torch.float64)
    (tmp_path / "there").mkdir()
    with pytest.raises(TorchtrackError, match="exists"):
        write_model(model, space, theta, tmp_path / "there")
    theta[0, 0] = float("nan")
    with pytest.raises(TorchtrackError, match="not finite"):
        write_model(model, space, theta, tmp_path / "nan")
    assert not (tmp_path / "nan").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["there"]  # no temporary left behind


# -- the fit ---------------------------------------------------------------------------------


def test_signed_outline_distance_is_zero_half_way_between_pixels():
    mask = np.zeros((20, 30), bool)
    mask[5:15, 8:20] = True
    d = torch.from_numpy(signed_outline_distance(mask))[None]
    uv = torch.tensor([[7.5, 10.0], [19.5, 10.0], [12.0, 4.5], [12.0, 10.0], [25.0, 10.0]], dtype=torch.float64)
    v, ok = sample_map(d, torch.zeros(5, dtype=torch.long), uv)
    assert ok.all()
    torch.testing.assert_close(v[:3], torch.zeros(3, dtype=torch.float64), atol=1e-6, rtol=0)
    assert v[3] < -4 and v[4] == pytest.approx(5.5)


@pytest.mark.parametrize("silhouette_weight", [0.0, 0.5])
def test_fit_recovers_known_scales_of_a_rendered_chain(tmp_path, silhouette_weight):
    offset = np.array([[math.log(1.1), math.log(0.9), math.log(1.1), math.log(0.92)],
                       [math.log(0.92), math.log(1.1), math.log(1.08), math.log(0.9)]])
    template, space, cams, q, sdt = _chain_case(tmp_path, offset)
    q0 = q + 0.03  # poses known only roughly
    fit = fit_shape(template, space, cams, torch.eye(4, dtype=torch.float64), sdt, q0,
                    settings=FitSettings(silhouette_weight=silhouette_weight))
    assert fit.estimated.all()
    err = (fit.theta.exp() - torch.as_tensor(offset).exp()).abs()
    assert err[:, 0].max() < 0.01  # segment lengths within 1 % (3 mm)
    assert err[:, 1:].max() < 0.04  # radii within 4 % (2 mm)
    assert fit.residual_px.max() < 0.5
    # without the optimiser the template's scales are 8-10 % off: the checks above would fail
    skipped = fit_shape(template, space, cams, torch.eye(4, dtype=torch.float64), sdt, q0,
                        settings=FitSettings(fit_shape=False))
    assert (skipped.theta.exp() - torch.as_tensor(offset).exp()).abs()[:, 0].max() > 0.05


def test_silhouette_term_is_least_at_the_true_shape_with_the_gradient_of_finite_differences(tmp_path):
    from torchtrack.acquire.fit import Kinematics, _SilhouetteTerm

    offset = np.array([[math.log(1.1), math.log(0.9), math.log(1.1), math.log(0.92)],
                       [math.log(0.92), math.log(1.1), math.log(1.08), math.log(0.9)]])
    template, space, cams, q, sdt = _chain_case(tmp_path, offset)
    root = torch.eye(4, dtype=torch.float64)
    term = _SilhouetteTerm(template, space, cams, root, sdt, torch.arange(len(q)), FitSettings())
    kin = Kinematics(template)
    truth = torch.as_tensor(offset)
    at_truth, at_template = float(term(kin, truth, q)), float(term(kin, torch.zeros_like(truth), q))
    assert at_truth < 0.25 * at_template  # about (px off)^2, with a floor from the grid's blur at the truth
    theta = (0.5 * truth).clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(term(kin, theta, q), theta)
    h = 1e-6
    for idx in [(0, 0), (0, 2), (1, 1), (1, 3)]:
        e = torch.zeros_like(truth)
        e[idx] = h
        fd = (float(term(kin, theta.detach() + e, q)) - float(term(kin, theta.detach() - e, q))) / (2 * h)
        assert fd == pytest.approx(float(grad[idx]), rel=1e-3, abs=1e-6), idx


def test_an_exact_template_does_not_drift(tmp_path):
    template, space, cams, q, sdt = _chain_case(tmp_path, np.zeros((2, 4)))
    fit = fit_shape(template, space, cams, torch.eye(4, dtype=torch.float64), sdt, q + 0.03)
    assert fit.theta[:, 0].abs().max() < 0.005
    assert fit.theta[:, 1:].abs().max() < 0.03
    assert (fit.q - q).abs().max() < 0.01


def test_parts_never_seen_keep_the_template(tmp_path):
    template = _chain(tmp_path)
    space = shape_space(template)
    sdt = torch.full((2, 3, 240, 320), float("inf"))  # no silhouette anywhere
    q0 = torch.zeros(2, 2, dtype=torch.float64)
    fit = fit_shape(template, space, _rig(), torch.eye(4, dtype=torch.float64), sdt, q0)
    assert not fit.estimated.any()
    assert torch.equal(fit.theta, torch.zeros_like(fit.theta))
    assert torch.isfinite(fit.q).all() and torch.isfinite(fit.residual_px).all()


def test_acquire_protocol_keeps_the_arms_apart():
    from torchtrack.synth.protocols import acquire as protocol

    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    m = protocol(model, n_frames=150, fps=30.0, seed=0)
    j = {n: i for i, n in enumerate(m.joint_names)}
    assert m.q.shape == (150, model.n_dof)
    assert (m.q >= model.lower.numpy()).all() and (m.q <= model.upper.numpy()).all()
    for side in "rl":
        assert m.q[:, j[f"{side}_shoulder_abd"]].min() > 0.45  # upper arms held away from the torso
        assert np.ptp(m.q[:, j[f"{side}_elbow"]]) > 1.0  # elbows through their range
    assert np.ptp(m.q[:, j["neck_rot"]]) > 1.0
    assert np.abs(np.diff(m.q, axis=0)).max() < 0.1  # smooth at 30 frames/s


def test_a_template_error_session_hands_over_an_offset_model(acquire_session):
    from torchtrack.io import open_session

    s = open_session(acquire_session)
    off = s.extra["synthetic"]["template_offset_log_scale"]
    model = BodyModel.from_urdf(s.urdf_path, dtype=torch.float64)
    truth = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    a, b = shape_space(model), shape_space(truth)
    for p, name in enumerate(a.part_names):
        assert a.length[p] / b.length[p] == pytest.approx(math.exp(off[name][0]), rel=1e-4)
        assert abs(math.log(a.length[p] / b.length[p])) == pytest.approx(math.log(1.05), rel=1e-3)


# -- the command -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def acquire_session(tmp_path_factory):
    from torchtrack.synth import synthesize

    out = tmp_path_factory.mktemp("acq") / "session"
    return synthesize("acquire", out, frames=4, size=(320, 240), template_error=5.0, progress=False)


def test_acquire_writes_a_model_and_refuses_to_replace_it(acquire_session, tmp_path):
    from torchtrack.acquire import acquire
    from torchtrack.cli import main

    out = tmp_path / "model"
    info = acquire(acquire_session, out, n_frames=3, rounds=1, progress=False,
                   settings=FitSettings(rounds=2, iterations=10))
    assert (out / "subject.urdf").is_file() and (out / "meshes").is_dir()
    doc = json.loads((out / "acquire.json").read_text())
    assert doc["frames"] == info["frames"] == sorted(set(info["frames"])) and 1 <= len(doc["frames"]) <= 3
    assert set(doc["residual_px"]) == {"front", "side", "top"}
    for part in doc["parts"].values():
        assert set(part) >= {"length_mm", "length_mm_std", "radius_mm", "radius_mm_std", "estimated"}
        assert all(math.isfinite(v) for v in [part["length_mm"], *part["radius_mm"]])
    assert read_urdf(out / "subject.urdf").joint_names == read_urdf(upper_body_urdf()).joint_names
    # an existing model folder is refused, and --overwrite only replaces an acquired model
    assert main(["acquire", str(acquire_session), "--out", str(out)]) == 2
    (tmp_path / "other").mkdir()
    with pytest.raises(TorchtrackError, match="not an acquired model"):
        acquire(acquire_session, tmp_path / "other", overwrite=True, progress=False)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_acquire_names_a_joint_the_template_lacks(acquire_session, tmp_path, capsys):
    from torchtrack.cli import main

    text = (acquire_session / "model" / "upper_body.urdf").read_text()
    shutil.copytree(acquire_session / "model" / "meshes", tmp_path / "meshes")
    (tmp_path / "t.urdf").write_text(text.replace('"r_elbow"', '"r_elbow_renamed"'))
    code = main(["acquire", str(acquire_session), "--out", str(tmp_path / "m"), "--template", str(tmp_path / "t.urdf")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "r_elbow" in err and "session.toml" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()


def test_track_with_another_model_records_it(acquire_session, tmp_path):
    from torchtrack.config import TrackerConfig
    from torchtrack.pipeline import track_sessions

    config = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
    (info,) = track_sessions([acquire_session], [tmp_path / "r"], config, frames=(0, 2), model=upper_body_urdf())
    assert info["model"] == str(upper_body_urdf().resolve())
    assert json.loads((tmp_path / "r" / "run.json").read_text())["model"] == info["model"]


def test_batch_and_sweep_take_a_model(tmp_path):
    from torchtrack.batch import run_batch
    from torchtrack.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["track", "s", "--out", "o", "--model", "m.urdf"]).model == "m.urdf"
    assert parser.parse_args(["batch", "a", "--out", "o", "--model", "m.urdf"]).model == "m.urdf"
    assert parser.parse_args(["sweep", "s.toml", "--model", "m.urdf"]).model == "m.urdf"
    with pytest.raises(TorchtrackError, match="model URDF not found"):
        run_batch(tmp_path, tmp_path / "out", model=tmp_path / "missing.urdf")


def test_acquire_refuses_a_negative_silhouette_weight_and_an_unknown_config(tmp_path, capsys):
    from torchtrack.cli import main

    for extra, said in ((["--silhouette-weight", "-1"], "--silhouette-weight"), (["--config", "nosuch"], "nosuch")):
        assert main(["acquire", str(tmp_path / "s"), "--out", str(tmp_path / "m"), *extra]) == 2
        err = capsys.readouterr().err
        assert said in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m").exists()
