"""SelectCameras: a camera that sees nothing of a part is not selected for it."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from torchtrack.appearance import synthesize_appearance
from torchtrack.camera import Cameras
from torchtrack.config import SelectionSettings
from torchtrack.model import BodyModel
from torchtrack.selection import CameraSelector, motion_observability, part_contours, select_cameras

# a big box (a torso) and a small ball right behind it (seen from +x)
URDF = """<?xml version="1.0"?>
<robot name="hide">
  <link name="torso"><visual><geometry><box size="0.3 0.5 0.6"/></geometry></visual></link>
  <link name="ball"><visual><geometry><sphere radius="0.06"/></geometry></visual></link>
  <joint name="slide" type="prismatic">
    <parent link="torso"/><child link="ball"/><origin xyz="-0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("sel") / "hide.urdf"
    path.write_text(URDF)
    model = BodyModel.from_urdf(path, node_budget=400, dtype=torch.float64)
    # "front" looks along -x: the ball hides behind the box; "side" looks along +y and sees both
    cams = Cameras.look_at(
        ["front", "side"], [[3.0, 0.0, 0.0], [-0.15, -3.0, 0.0]], [[0.0, 0.0, 0.0], [-0.15, 0.0, 0.0]],
        size=(320, 240), focal=400.0,
    )
    return model, cams


@pytest.mark.parametrize("method", ["visible", "active", "all"])
def test_camera_that_sees_nothing_of_a_part_is_not_selected(scene, method):
    """Every method takes its visibility index from the part-box raster, the tracker's only one."""
    model, cams = scene
    q = torch.zeros(1, 1, dtype=torch.float64)
    app = synthesize_appearance(model, cams, q)
    ball = model.part_names.index("ball")
    settings = SelectionSettings(method=method)
    from torchtrack.raster import SoftRasterSettings, model_part_box_visibility, model_soft_visibility

    soft = model_soft_visibility(model, cams, q, settings=SoftRasterSettings(sigma_px=0.5)).index
    assert float(soft[0, 0, ball]) < 0.05 and float(soft[0, 1, ball]) > 0.9
    selector = CameraSelector(model, cams, settings, torch.eye(4, dtype=torch.float64))
    mask, vi, oi = selector(app, q)
    assert oi is None  # "active": no current contour on the first frame; the others have none
    part_box = model_part_box_visibility(model, cams, q, meshes=selector.meshes, grid=settings.raster_grid).index
    assert torch.equal(vi, part_box)
    torch.testing.assert_close(vi, soft, atol=0.03, rtol=0)
    if method == "all":
        assert bool(mask.all())
        return
    assert torch.equal(mask, select_cameras(vi, settings))
    assert not bool(mask[0, 0, ball]) and bool(mask[0, 1, ball])
    assert bool(mask[0, :, model.part_names.index("torso")].all())
    if method == "active":  # the tracker's path: the part-box raster, then the observability of the predicted motion
        q1 = q + 0.02
        app1 = synthesize_appearance(model, cams, q1)
        mask3, _, oi3 = selector(app1, q1, app, mask)  # the last frame: its appearance and its choice
        assert oi3.shape == (1, 2, 2) and float(oi3[0, 1, ball]) > 0
        assert not bool(mask3[0, 0, ball]) and bool(mask3[0, 1, ball])


def test_active_selection_orders_by_observability():
    oi = torch.tensor([[[5.0], [50.0], [20.0]]])  # camera 1 shows the motion best, then camera 2
    mask = select_cameras(torch.ones(1, 3, 1), SelectionSettings(method="active", max_cameras=2), observability=oi)
    assert mask[0, :, 0].tolist() == [False, True, True]
    vi = torch.tensor([[[1.0], [0.1], [1.0]]])  # ... but camera 1 does not see the part
    mask = select_cameras(vi, SelectionSettings(method="active", max_cameras=2), observability=oi)
    assert mask[0, :, 0].tolist() == [True, False, True]


def test_motion_observability_sees_motion_across_the_view_only(scene):
    """No motion sweeps no area; a slide of the ball across the side camera's view does."""
    model, cams = scene
    q0 = torch.zeros(1, 1, dtype=torch.float64)
    a0 = synthesize_appearance(model, cams, q0)
    assert float(motion_observability(a0, a0, model.node_part, 2).abs().max()) == pytest.approx(0.0, abs=1e-9)
    a1 = synthesize_appearance(model, cams, q0 + 0.05)
    oi = motion_observability(a0, a1, model.node_part, 2)
    ball = model.part_names.index("ball")
    assert float(oi[0, 1, ball]) > 10.0  # the side camera sees the ball slide by ~7 px


def test_visible_cameras_are_ordered_by_observability_and_degenerate_views_dropped():
    vi = torch.tensor([[[0.9, 0.9], [0.1, 0.9], [0.8, 0.9], [0.7, 0.0]]])  # (B, C, P) = (1, 4, 2)
    oi = torch.tensor([[[30.0, 5.0], [90.0, 0.3], [60.0, 2.0], [2.0, 50.0]]])
    s = SelectionSettings(method="active", max_cameras=8)
    # every visible camera: the ordering only matters with fewer than C allowed
    assert select_cameras(vi, s, observability=oi)[0].T.tolist() == [
        [True, False, True, True], [True, True, True, False]]  # fmt: skip
    s2 = SelectionSettings(method="active", max_cameras=2)
    assert select_cameras(vi, s2, observability=oi)[0].T.tolist() == [
        [True, False, True, False], [True, False, True, False]]  # fmt: skip
    # a visible camera whose view of the predicted motion is degenerate (below 10 % of the best),
    # beyond the two most observant ones
    m = select_cameras(vi, replace(s, min_observability=0.1, keep_observant=2), observability=oi)
    assert m[0].T.tolist() == [[True, False, True, False], [True, False, True, False]]
    m = select_cameras(vi, replace(s, min_observability=0.9, keep_observant=2), observability=oi)
    assert m[0].T.tolist() == [[True, False, True, False], [True, False, True, False]]
    m = select_cameras(vi, replace(s, min_observability=0.9, keep_observant=1), observability=oi)
    assert m[0].T.tolist() == [[False, False, True, False], [True, False, False, False]]
    # by default three cameras are kept: with three visible, nothing is degenerate
    m = select_cameras(vi, replace(s, min_observability=0.9), observability=oi)
    assert torch.equal(m, vi >= 0.2)
    # "visible" orders by visibility and ignores the observability
    s3 = SelectionSettings(method="visible", max_cameras=2)
    assert select_cameras(vi, s3, observability=oi)[0, :, 0].tolist() == [True, False, True, False]
    # no motion at all: nothing is degenerate relative to anything, every visible camera stays
    m0 = select_cameras(vi, replace(s, min_observability=0.1), observability=torch.zeros_like(oi))
    assert torch.equal(m0, vi >= 0.2)


DOLLY = """<?xml version="1.0"?>
<robot name="dolly">
  <link name="base"/>
  <link name="ball"><visual><geometry><sphere radius="0.1"/></geometry></visual></link>
  <joint name="along" type="prismatic">
    <parent link="base"/><child link="ball"/><origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.mark.parametrize("dz", [-0.5, 0.3])
def test_observability_of_a_translation_along_the_optical_axis_is_the_annulus(tmp_path, dz):
    """A sphere of radius R at distance d images as a disc of radius f R / sqrt(d^2 - R^2); moving it
    along the optical axis sweeps the annulus between the two discs."""
    path = tmp_path / "dolly.urdf"
    path.write_text(DOLLY)
    model = BodyModel.from_urdf(path, node_budget=800, dtype=torch.float64)
    f, R, d = 800.0, 0.1, 3.0
    cams = Cameras.look_at(["axis"], [[d, 0.0, 0.0]], [[0.0, 0.0, 0.0]], size=(320, 240), focal=f)
    a0 = synthesize_appearance(model, cams, torch.zeros(1, 1, dtype=torch.float64))
    a1 = synthesize_appearance(model, cams, torch.full((1, 1), dz, dtype=torch.float64))
    r0, r1 = (f * R / math.sqrt(x * x - R * R) for x in (d, d - dz))
    exact = math.pi * abs(r0 * r0 - r1 * r1)
    oi = float(motion_observability(a0, a1, model.node_part, 1)[0, 0, 0])
    assert oi == pytest.approx(exact, rel=0.1)
    # the outline is the disc's rim: its nodes lie about r0 from the centre
    pts, ok = part_contours(a0, model.node_part, 1)
    rad = (pts[0, 0, 0][ok[0, 0, 0]] - torch.tensor([159.5, 119.5], dtype=torch.float64)).norm(dim=-1)
    assert ok.sum() >= 48 and float((rad - r0).abs().max()) < 0.05 * r0


def test_contour_points_apply_forces_only_to_the_parts_that_selected_the_camera(scene):
    """match_points with a camera mask: no point of a camera is matched to a part that left it out."""
    from torchtrack.matching import ContourObservations, match_points

    model, cams = scene
    q = torch.zeros(1, 1, dtype=torch.float64)
    app = synthesize_appearance(model, cams, q)
    ball, torso = model.part_names.index("ball"), model.part_names.index("torso")
    # observations: the model's own contour nodes, with their camera-frame normals as k_z
    C = len(cams)
    rows = []
    for c in range(C):
        sel = app.contour[0, c]
        n = app.n_cam[0, c][sel]
        rows.append({"z": app.uv[0, c][sel], "normal": torch.nn.functional.normalize(n[:, :2], dim=-1), "k": n,
                     "weight": torch.ones(int(sel.sum()), dtype=torch.float64)})  # fmt: skip
    obs = ContourObservations.stack([rows], dtype=torch.float64)
    eps = torch.full((2,), 0.5, dtype=torch.float64)
    full = match_points(obs, app, model.node_part, eps)
    part_of = model.node_part[full.node]
    assert bool((full.valid[0, 1] & (part_of[0, 1] == ball)).any())  # the side camera feeds the ball...
    mask = torch.ones(1, C, 2, dtype=torch.bool)
    mask[0, 1, ball] = False  # ... until the ball leaves it out
    m = match_points(obs, app, model.node_part, eps, camera_mask=mask)
    part_of = model.node_part[m.node]
    assert not bool((m.valid[0, 1] & (part_of[0, 1] == ball)).any())
    assert bool((m.valid[0, 1] & (part_of[0, 1] == torso)).any())
    assert torch.equal(m.valid[0, 0], full.valid[0, 0]) and torch.equal(m.node[0, 0], full.node[0, 0])


def test_active_selection_in_the_tracking_loop(tmp_path):
    """method = "active" end to end: the tracker's contract holds and the choices reach run.json."""
    import json

    from torchtrack.config import TrackerConfig
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth.generate import synthesize

    session = synthesize("groove", tmp_path / "s", frames=3, size=(240, 180), progress=False)
    cfg = TrackerConfig().replace(selection={"method": "active"}, output={"progress": False, "tensorboard": False})
    info = track_sessions([session], [tmp_path / "r"], cfg)[0]
    frames = json.loads((tmp_path / "r" / "run.json").read_text())["frames"]
    assert [f["frame"] for f in frames] == [0, 1, 2] and sum(info["frame_counts"].values()) == 3
    for f in frames:
        assert set(f["cameras"]) == {"torso", "neck", "head", "r_upper_arm", "r_forearm", "l_upper_arm", "l_forearm"}
        assert all(set(c) <= {"front", "side", "top"} for c in f["cameras"].values())
        assert len(f["cameras"]["r_forearm"]) >= 2  # the tracked arm is seen from two cameras at least


def test_active_selection_keeps_a_fading_view_until_the_release_threshold():
    """Hysteresis: a camera selected at the previous frame stays while its index is at least
    release_visibility; a camera not selected before needs min_visibility."""
    vi = torch.tensor([[[0.9], [0.15], [0.05]]])  # (B, C, P) = (1, 3, 1)
    oi = torch.tensor([[[10.0], [10.0], [10.0]]])
    s = SelectionSettings(method="active", min_visibility=0.2, release_visibility=0.1)
    kw = {"observability": oi}
    assert select_cameras(vi, s, **kw)[0, :, 0].tolist() == [True, False, False]
    before = torch.tensor([[[True], [True], [True]]])
    assert select_cameras(vi, s, previous=before, **kw)[0, :, 0].tolist() == [True, True, False]
    assert select_cameras(vi, s, previous=~before, **kw)[0, :, 0].tolist() == [True, False, False]
    # the visible method has no memory
    visible = SelectionSettings(method="visible", min_visibility=0.2, release_visibility=0.1)
    assert select_cameras(vi, visible, previous=before, **kw)[0, :, 0].tolist() == [True, False, False]
