"""SelectCameras: a camera that sees nothing of a part is not selected for it."""

from __future__ import annotations

import pytest
import torch

from torchtrack.appearance import synthesize_appearance
from torchtrack.camera import Cameras
from torchtrack.config import SelectionSettings
from torchtrack.model import BodyModel
from torchtrack.selection import motion_observability, select_cameras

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


@pytest.mark.parametrize("method", ["visible", "active"])
def test_camera_that_sees_nothing_of_a_part_is_not_selected(scene, method):
    model, cams = scene
    q = torch.zeros(1, 1, dtype=torch.float64)
    app = synthesize_appearance(model, cams, q)
    ball = model.part_names.index("ball")
    settings = SelectionSettings(method=method)
    if method == "active":
        from torchtrack.raster import RasterSettings, model_visibility

        vi = model_visibility(model, cams, q, settings=RasterSettings(sigma_px=0.5)).index
        assert float(vi[0, 0, ball]) < 0.05 and float(vi[0, 1, ball]) > 0.9
        mask = select_cameras(app, settings, visibility=vi)
    else:
        assert float(app.part_visibility[0, 0, ball]) < 0.05
        mask = select_cameras(app, settings)
    assert not bool(mask[0, 0, ball]) and bool(mask[0, 1, ball])
    assert bool(mask[0, :, model.part_names.index("torso")].all())


def test_active_selection_orders_by_observability():
    class App:
        part_visibility = torch.ones(1, 3, 1)

    oi = torch.tensor([[[5.0], [50.0], [20.0]]])  # camera 1 shows the motion best, then camera 2
    mask = select_cameras(App(), SelectionSettings(method="active", max_cameras=2), observability=oi)
    assert mask[0, :, 0].tolist() == [False, True, True]
    vi = torch.tensor([[[1.0], [0.1], [1.0]]])  # ... but camera 1 does not see the part
    mask = select_cameras(App(), SelectionSettings(method="active", max_cameras=2), visibility=vi, observability=oi)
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
