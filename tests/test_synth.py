"""Synthetic sessions: the independent renderer, protocols, rigs and the session generator."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchtrack.errors import ConfigError
from torchtrack.synth.render import (
    PinholeCamera,
    Renderer,
    background_texture,
    deform_mesh,
    distort_normalized,
    quantize,
    undistort_normalized,
)

DIST = np.array([-0.28, 0.09, 0.0012, -0.0009, -0.01])


def _camera(f=800.0, size=(160, 120), dist=None, R=None, t=None):
    w, h = size
    K = np.array([[f, 0.0, (w - 1) / 2 + 0.3], [0.0, f * 1.01, (h - 1) / 2 - 0.2], [0.0, 0.0, 1.0]])
    return PinholeCamera(
        "c",
        K,
        np.zeros(5) if dist is None else np.asarray(dist, float),
        np.eye(3) if R is None else R,
        np.zeros(3) if t is None else t,
        (w, h),
    )


def _sphere_scene(renderer, centre, r, subdivisions=5):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r)
    s.apply_translation(centre)
    return renderer.build_scene([(s.vertices, s.vertex_normals, s.faces)], [0])


# ----------------------------------------------------------------------------- camera model


def test_undistort_inverts_distort():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.45, 0.45, size=(500, 2))
    back = undistort_normalized(distort_normalized(xy, DIST), DIST)
    np.testing.assert_allclose(back, xy, atol=1e-12)


def test_projection_matches_tracker_camera_model():
    """The renderer's own pinhole + distortion agrees with torchtrack.camera (written separately)."""
    from torchtrack.camera import Cameras

    cams = Cameras.look_at(
        ["a"], torch.tensor([[2.0, -1.5, 1.8]]), torch.tensor([[0.0, 0.0, 1.2]]), size=(160, 120), focal=150.0
    )
    cams = Cameras(cams.names, cams.K, torch.as_tensor(DIST)[None], cams.R, cams.t, cams.sizes)
    from torchtrack.synth.render import cameras_from_rig

    (cam,) = cameras_from_rig(cams)
    X = np.random.default_rng(1).uniform(-0.3, 0.3, size=(50, 3)) + [0.0, 0.0, 1.2]
    uv, _ = cam.project(X)
    ref = cams.project(torch.as_tensor(X))[0].numpy()
    np.testing.assert_allclose(uv, ref, atol=1e-9)
    d = cam.pixel_directions(uv)
    ref_d = cams.rays(torch.as_tensor(uv)[None])[0].numpy()
    np.testing.assert_allclose(d, ref_d, atol=1e-7)


# ----------------------------------------------------------------------------- rendering


def test_sphere_silhouette_area_is_analytic_and_edges_fractional():
    f, r, d = 400.0, 0.1, 2.5
    cam = _camera(f=f, size=(96, 96))
    cam = PinholeCamera(
        "c",
        np.array([[f, 0, 47.5], [0, f, 47.5], [0, 0, 1.0]]),
        np.zeros(5),
        np.eye(3),
        np.zeros(3),
        (96, 96),
    )
    ren = Renderer([cam], backgrounds=[np.full((96, 96), 0.5)])
    out = ren.render(_sphere_scene(ren, [0.0, 0.0, d], r))[0]
    rho = f * r / np.sqrt(d * d - r * r)
    assert out.coverage.sum() == pytest.approx(np.pi * rho**2, rel=0.01)
    edge = (out.coverage > 0) & (out.coverage < 1)
    assert edge.sum() > 0.5 * 2 * np.pi * rho  # the whole outline is anti-aliased
    fractional = out.image[edge]
    assert np.all((fractional > 0.0) & (fractional < 1.0))
    assert len(np.unique(np.round(out.coverage[edge], 4))) > 5
    # supersampling only near edges: close to one ray per pixel inside the region of interest
    assert out.n_rays < 96 * 96 + 16 * 8 * 2 * np.pi * rho


def test_distorted_sphere_centroid_matches_projection():
    cam = _camera(f=250.0, dist=DIST)
    ren = Renderer([cam], backgrounds=[np.zeros((120, 160))])
    X = np.array([0.5, -0.35, 2.0])
    out = ren.render(_sphere_scene(ren, X, 0.04, subdivisions=4))[0]
    c = out.coverage
    vv, uu = np.mgrid[0:120, 0:160]
    centroid = np.array([(c * uu).sum(), (c * vv).sum()]) / c.sum()
    uv, _ = cam.project(X[None])
    assert np.linalg.norm(centroid - uv[0]) < 0.1
    # and the centre pixel sits well away from where the undistorted model would put it
    x_lin = cam.K[0, 0] * X[0] / X[2] + cam.K[0, 2]
    assert abs(x_lin - uv[0, 0]) > 1.0


def test_shading_and_background_contrast():
    cam = _camera(f=300.0)
    bg = background_texture(cam.size, seed=3)
    assert 0.15 < bg.mean() < 0.35 and bg.max() <= 0.4 and bg.std() > 0.03
    ren = Renderer([cam], backgrounds=[bg])
    out = ren.render(_sphere_scene(ren, [0.0, 0.0, 2.0], 0.3))[0]
    inside = out.coverage == 1
    assert abs(out.image[inside].mean() - bg[inside].mean()) > 0.1  # distinguishable on average
    # even the shadowed rim stays brighter than the mean backdrop: the outline is observable
    assert np.percentile(out.image[inside], 1) > bg.max() + 0.05
    assert out.image[inside].std() > 0.01  # shaded, not flat


def test_quantize_seeded():
    img = np.full((20, 30), 0.5)
    a = quantize(img, 2.0, np.random.default_rng(5))
    b = quantize(img, 2.0, np.random.default_rng(5))
    c = quantize(img, 2.0, np.random.default_rng(6))
    assert a.dtype == np.uint8 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(a.astype(float).std() - 2.0) < 0.4
    assert np.array_equal(quantize(img, 0.0, np.random.default_rng(0)), np.full((20, 30), 128, np.uint8))


def test_shape_error_rms():
    mesh = trimesh.creation.capsule(height=0.25, radius=0.04, count=[24, 24])
    for rms in (0.003, 0.001):
        out, disp = deform_mesh(mesh, rms, np.random.default_rng(2))
        assert np.sqrt(np.mean(disp**2)) == pytest.approx(rms, rel=1e-9)
        merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        merged.merge_vertices()
        moved = np.linalg.norm(np.asarray(out.vertices) - np.asarray(merged.vertices), axis=1)
        assert np.sqrt(np.mean(moved**2)) == pytest.approx(rms, rel=1e-6)
        # smooth (low frequency): neighbouring vertices move alike
        e = out.edges_unique
        assert np.sqrt(np.mean((disp[e[:, 0]] - disp[e[:, 1]]) ** 2)) < 0.5 * rms  # white noise would give ~1.4 rms
    same, _ = deform_mesh(mesh, 0.003, np.random.default_rng(2))
    assert np.array_equal(
        np.asarray(same.vertices), np.asarray(deform_mesh(mesh, 0.003, np.random.default_rng(2))[0].vertices)
    )


def _rigid_fraction(model: trimesh.Trimesh, deformed: trimesh.Trimesh) -> float:
    """Fraction of the (area-weighted RMS) normal displacement of ``deformed`` from ``model`` that a
    rigid motion explains (point-to-plane fit), discretised over faces rather than vertices."""
    disp = np.asarray(deformed.vertices) - np.asarray(model.vertices)
    c, n, w = model.triangles_center, model.face_normals, np.sqrt(model.area_faces)
    d = np.einsum("fkj,fj->f", disp[model.faces], n) / 3.0 * w  # mean normal displacement per face
    A = np.concatenate([n, np.cross(c - c.mean(0), n)], 1) * w[:, None]
    fit = A @ np.linalg.lstsq(A, d, rcond=1e-2)[0]  # the spin about the axis moves no face: left out
    return float(np.linalg.norm(fit) / np.linalg.norm(d))


def test_shape_error_has_no_rigid_part():
    # an acquired model is registered to the subject: by default the field leaves no rigid misfit
    mesh = trimesh.creation.capsule(height=0.25, radius=0.04, count=[24, 24]).subdivide_to_size(0.01)
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    merged.merge_vertices()
    tilt = {}
    for keep in (False, True):
        t = []
        for seed in range(6):
            out, disp = deform_mesh(mesh, 0.003, np.random.default_rng(seed), keep_rigid=keep)
            assert np.sqrt(np.mean(disp**2)) == pytest.approx(0.003, rel=1e-9)
            t.append(_rigid_fraction(merged, out))
        tilt[keep] = np.mean(t)
    assert tilt[True] > 0.2  # kept, a good part of the field is a rigid misfit
    assert tilt[False] < 0.05


# ----------------------------------------------------------------------------- protocols, rigs


@pytest.fixture(scope="module")
def upper_body():
    from torchtrack.assets import upper_body_urdf
    from torchtrack.model import BodyModel

    return BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)


def test_groove_fingertip_on_circle(upper_body):
    from torchtrack.synth.protocols import GROOVE_CENTRE, GROOVE_RADIUS, groove

    m = groove(upper_body, n_frames=8, fps=30.0, seed=1)
    tip = upper_body.link_names.index("r_fingertip")
    p = upper_body.link_poses(torch.as_tensor(m.q))[:, tip, :3, 3].numpy()
    c = np.asarray(GROOVE_CENTRE)
    assert np.abs(np.linalg.norm(p[:, :2] - c[:2], axis=1) - GROOVE_RADIUS).max() < 1e-4
    assert np.abs(p[:, 2] - c[2]).max() < 1e-4
    assert m.info["ik_residual_max_m"] < 1e-4
    lo, hi = upper_body.lower.numpy(), upper_body.upper.numpy()
    assert np.all(m.q >= lo - 1e-12) and np.all(m.q <= hi + 1e-12)
    moving = np.flatnonzero(np.ptp(m.q, axis=0) > 0)
    assert {upper_body.joint_names[j] for j in moving} <= {
        "r_shoulder_flex",
        "r_shoulder_abd",
        "r_shoulder_rot",
        "r_elbow",
    }


def test_twoarm_smooth_within_limits_and_crossing(upper_body):
    from torchtrack.synth.protocols import forearm_clearance, twoarm

    m = twoarm(upper_body, n_frames=180, fps=30.0, seed=0)
    lo, hi = upper_body.lower.numpy(), upper_body.upper.numpy()
    assert np.all(m.q >= lo) and np.all(m.q <= hi)
    assert np.abs(np.diff(m.q, axis=0)).max() < 0.25  # smooth at 30 fps
    T = upper_body.link_poses(torch.as_tensor(m.q)).numpy()
    L = list(upper_body.link_names)
    ry, ly = T[:, L.index("r_fingertip"), 1, 3], T[:, L.index("l_fingertip"), 1, 3]
    assert (ry > 0.1).any() and (ly < -0.1).any()  # hands cross the midline
    assert forearm_clearance(upper_body, m.q) > 0.085  # forearms pass without touching


def test_head_protocol_chin_path():
    from torchtrack.assets import head_neck_urdf
    from torchtrack.model import BodyModel
    from torchtrack.synth.protocols import head

    model = BodyModel.from_urdf(head_neck_urdf(), dtype=torch.float64)
    m = head(model, n_frames=90, fps=30.0, seed=0)
    chin = model.link_names.index("chin")
    p = model.link_poses(torch.as_tensor(m.q))[:, chin, :3, 3].numpy()
    sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
    assert sv[2] > 0.05 * sv[0]  # a genuinely 3D path, not an arc in a plane
    assert np.ptp(p, axis=0).max() > 0.04


def test_rigs():
    from torchtrack.synth.rigs import make_rig

    cams = make_rig("orthogonal3", size=(320, 240))
    assert cams.names == ("front", "side", "top")
    z = cams.R[:, 2, :].numpy()  # viewing directions
    np.testing.assert_allclose(z @ z.T, np.eye(3), atol=1e-12)
    target = np.array([0.1, 0.0, 1.5])
    np.testing.assert_allclose(np.linalg.norm(cams.centres.numpy() - target, axis=1), 2.5, atol=1e-12)
    assert cams.centres[0, 0] > 2 and cams.centres[1, 1] < -2 and cams.centres[2, 2] > 3
    big = make_rig("orthogonal3", size=(640, 480))
    assert big.K[0, 0, 0] == pytest.approx(2 * cams.K[0, 0, 0])
    assert len(make_rig("ring4")) == 4
    with pytest.raises(ConfigError):
        make_rig("nope")


def test_degenerate_rig_looks_along_forearm(upper_body):
    from torchtrack.synth.protocols import SUBJECT_ROOT_XYZ, twoarm
    from torchtrack.synth.rigs import make_rig

    cams = make_rig("degenerate4")
    assert cams.names[-1] == "axial"
    q = twoarm(upper_body, 180, 30.0, 0).q[90]
    T = upper_body.link_poses(torch.as_tensor(q)[None])[0].numpy()
    L = list(upper_body.link_names)
    a = T[L.index("r_fingertip"), :3, 3] - T[L.index("r_forearm"), :3, 3]
    view = cams.R[3, 2, :].numpy()
    ang = np.degrees(np.arccos(abs(view @ a) / np.linalg.norm(a)))
    assert ang < 12.0
    elbow = T[L.index("r_forearm"), :3, 3] + np.asarray(SUBJECT_ROOT_XYZ)
    uv = cams.project(torch.as_tensor(elbow)[None])[3, 0].numpy()
    assert np.all(uv > 0) and uv[0] < 640 and uv[1] < 480


def test_mocap_ik_residual(upper_body):
    from torchtrack.synth.mocap import default_mocap_path, tennis_serve

    if not default_mocap_path().is_file():
        pytest.skip("tennis_serve.c3d not available")
    m = tennis_serve(upper_body, n_frames=6, fps=50.0)
    assert m.q.shape == (6, upper_body.n_dof)
    assert m.info["ik_residual_arm_max_m"] < 0.10
    assert m.info["serve_peak_wrist_speed_mps"] > 5.0
    lo, hi = upper_body.lower.numpy(), upper_body.upper.numpy()
    assert np.all(m.q >= lo - 1e-9) and np.all(m.q <= hi + 1e-9)


def test_mocap_joint_trajectories_continuous(upper_body):
    """The default clip (150 frames at 50 fps) is continuous: no IK branch switch, bounded fit."""
    from torchtrack.synth.mocap import default_mocap_path, tennis_serve

    if not default_mocap_path().is_file():
        pytest.skip("tennis_serve.c3d not available")
    m = tennis_serve(upper_body)
    assert m.q.shape == (150, upper_body.n_dof) and m.fps == 50.0
    step = np.abs(np.diff(m.q, axis=0)).max()
    assert step < 0.35
    assert m.info["max_joint_step_rad"] == pytest.approx(step)
    # measured: RMS 0.045 m, max 0.23 m (the serve leaves the model's shoulder limits)
    assert m.info["ik_residual_arm_rms_m"] < 0.06
    assert m.info["ik_residual_arm_max_m"] < 0.30
    lo, hi = upper_body.lower.numpy(), upper_body.upper.numpy()
    assert np.all(m.q >= lo - 1e-9) and np.all(m.q <= hi + 1e-9)


def test_mocap_gap_helpers():
    from torchtrack.synth.mocap import fill_gaps, longest_clean

    x = np.arange(20.0)[:, None].repeat(3, 1)
    x[3:5] = np.nan
    x[10:18] = np.nan
    y = fill_gaps(x, max_gap=4)
    np.testing.assert_allclose(y[3:5], x[[2, 2]] + [[1], [2]])
    assert np.isnan(y[10:18]).all()
    assert longest_clean(~np.isnan(y).any(1)) == (0, 10)


# ----------------------------------------------------------------------------- sessions


def test_groove_session(tmp_path):
    from torchtrack.io import open_session
    from torchtrack.synth.generate import synthesize
    from torchtrack.synth.protocols import GROOVE_CENTRE, GROOVE_RADIUS, SUBJECT_ROOT_XYZ

    out = synthesize("groove", tmp_path / "g", frames=3, size=(160, 120), progress=False)
    s = open_session(out)
    assert s.n_frames == 3 and s.camera_names == ("front", "side", "top")
    for cam in s.camera_names:
        for k in range(3):
            assert s.frame(cam, k).shape == (120, 160)
        assert s.background(cam).shape == (120, 160)
    gt = s.ground_truth()
    tip = gt.links.positions[:, gt.links.link_names.index("r_fingertip")]
    c = np.asarray(GROOVE_CENTRE) + np.asarray(SUBJECT_ROOT_XYZ)
    assert np.abs(np.linalg.norm(tip[:, :2] - c[:2], axis=1) - GROOVE_RADIUS).max() < 2e-4
    assert set(gt.links.link_names) >= {"r_fingertip", "l_fingertip", "chin"}
    np.testing.assert_allclose(s.initial_q(), gt.joints.q[0], atol=1e-12)
    # the subject is visible: frame differs from the background where it stands
    diff = np.abs(s.frame("front", 0) - s.background("front"))
    assert (diff > 0.1).mean() > 0.01
    # and the model in the session is the undeformed asset
    from torchtrack.assets import upper_body_urdf

    assert (out / "model" / "upper_body.urdf").read_bytes() == upper_body_urdf().read_bytes()


def test_sessions_deterministic(tmp_path):
    from torchtrack.synth.generate import synthesize

    kw = dict(frames=2, size=(96, 72), progress=False)
    a = synthesize("groove", tmp_path / "a", seed=4, **kw)
    b = synthesize("groove", tmp_path / "b", seed=4, **kw)
    c = synthesize("groove", tmp_path / "c", seed=5, **kw)
    for rel in ("frames/front/000001.png", "background/top.png", "ground_truth/joints.csv"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes()
    assert (a / "frames/front/000001.png").read_bytes() != (c / "frames/front/000001.png").read_bytes()


def test_cli_arguments(tmp_path):
    from torchtrack.synth.generate import build_parser, main

    args = build_parser().parse_args(
        [
            "head",
            str(tmp_path / "h"),
            "--frames",
            "2",
            "--size",
            "64",
            "48",
            "--noise",
            "0",
            "--shape-error",
            "1.5",
            "--rig",
            "ring4",
        ]
    )
    assert args.protocol == "head" and tuple(args.size) == (64, 48) and args.shape_error == 1.5
    with pytest.raises(SystemExit):
        build_parser().parse_args(["dance", "x"])
    assert main(["groove", str(tmp_path / "bad"), "--size", "4", "4"]) == 2
    assert main(["groove", str(tmp_path / "bad"), "--rig", str(tmp_path / "missing.toml")]) == 2


@pytest.mark.slow
def test_head_session_full_size(tmp_path):
    from torchtrack.io import open_session
    from torchtrack.synth.generate import synthesize

    out = synthesize("head", tmp_path / "h", frames=10, progress=False)
    s = open_session(out)
    assert s.frame("front", 9).shape == (480, 640)
