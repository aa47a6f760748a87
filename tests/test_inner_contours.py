"""Internal occluding contours: the edge search along normals, and which rim nodes search.

A rod in front of a plate: seen from the front, the rod's two rims lie inside the plate's
silhouette (internal contours); seen from the side, where nothing lies behind the rod's
outer rim, that rim is on the outline instead.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchtrack.appearance import synthesize_appearance
from torchtrack.camera import Cameras
from torchtrack.evidence.edges import search_along_normals
from torchtrack.model import BodyModel


def _disc_image(centre, radius, size=(120, 120), inside=0.7, outside=0.2, noise=0.0, seed=0):
    """An anti-aliased disc (16 x 16 supersampling), with Gaussian noise."""
    H, W = size
    s = 16
    off = (torch.arange(s, dtype=torch.float64) + 0.5) / s - 0.5
    ys = (torch.arange(H, dtype=torch.float64).view(H, 1) + off.view(1, s)).reshape(-1)
    xs = (torch.arange(W, dtype=torch.float64).view(W, 1) + off.view(1, s)).reshape(-1)
    cover = ((xs.view(1, -1) - centre[0]) ** 2 + (ys.view(-1, 1) - centre[1]) ** 2 < radius**2).double()
    cover = cover.view(H, s, W, s).mean((1, 3))
    img = outside + (inside - outside) * cover
    g = torch.Generator().manual_seed(seed)
    return (img + noise * torch.randn(H, W, generator=g, dtype=torch.float64)).float()


@pytest.mark.parametrize("noise", [0.0, 2.0 / 255])
def test_search_finds_a_disc_edge_to_subpixel_accuracy(noise):
    centre, radius = (60.3, 57.8), 31.4
    img = _disc_image(centre, radius, noise=noise)
    a = torch.linspace(0, 2 * math.pi, 73)[:-1]
    n = torch.stack([a.cos(), a.sin()], -1)
    start = radius + 2.0 * torch.sin(3 * a)  # up to 2 px off, inwards and outwards
    uv = torch.tensor(centre) + start.unsqueeze(-1) * n
    z, strength, found = search_along_normals(img, uv, n, radius_px=3.0)
    assert bool(found.all())
    r = (z.double() - torch.tensor(centre, dtype=torch.float64)).norm(dim=-1)
    assert float((r - radius).abs().max()) < (0.06 if noise == 0 else 0.15)
    assert float(strength.min()) > 0.12  # a step of 0.5, smoothed over about a pixel


def test_search_rejects_flat_images_and_edges_out_of_reach():
    flat = torch.full((50, 50), 0.5) + 0.002 * torch.randn(50, 50, generator=torch.Generator().manual_seed(1))
    uv = torch.tensor([[25.0, 25.0], [10.0, 40.0]])
    n = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    _, _, found = search_along_normals(flat, uv, n, min_step=0.03)
    assert not bool(found.any())
    img = _disc_image((25.0, 25.0), 10.0, size=(50, 50))
    # 6 px from the edge, with a 3 px search: the peak sits on the range's end, which is no edge
    _, _, found = search_along_normals(img, torch.tensor([[41.0, 25.0]]), torch.tensor([[1.0, 0.0]]), radius_px=3.0)
    assert not bool(found.any())
    z, _, found = search_along_normals(img, torch.tensor([[41.0, 25.0]]), torch.tensor([[-1.0, 0.0]]), radius_px=8.0)
    assert bool(found.all()) and abs(float(z[0, 0]) - 35.0) < 0.05  # the sign of the normal does not matter


def test_search_rejects_bad_input():
    with pytest.raises(ValueError, match="image must be"):
        search_along_normals(torch.zeros(2, 5, 5), torch.zeros(1, 2), torch.ones(1, 2))
    z, s, ok = search_along_normals(torch.zeros(5, 5), torch.zeros(0, 2), torch.zeros(0, 2))
    assert z.shape == (0, 2) and s.shape == (0,) and ok.shape == (0,)


ROD_R, PLATE_X = 0.05, -0.25

URDF = f"""<?xml version="1.0"?>
<robot name="rod_and_plate">
  <link name="plate">
    <visual><origin xyz="{PLATE_X} 0 0"/><geometry><box size="0.1 0.8 0.8"/></geometry></visual>
  </link>
  <link name="rod">
    <visual><geometry><cylinder radius="{ROD_R}" length="0.4"/></geometry></visual>
  </link>
  <joint name="slide" type="prismatic">
    <parent link="plate"/><child link="rod"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def rod_and_plate(tmp_path_factory):
    path = tmp_path_factory.mktemp("rod") / "rod.urdf"
    path.write_text(URDF)
    return BodyModel.from_urdf(path, node_budget=None, dtype=torch.float64)


def test_rims_in_front_of_another_part_are_internal_contours(rod_and_plate):
    model = rod_and_plate
    rod = model.part_names.index("rod")
    # the front camera looks along -x at the rod, with the plate behind it; the side camera along -y
    cams = Cameras.look_at(
        ["front", "side"], [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
        size=(320, 240), focal=300.0,
    ).to(dtype=torch.float64)
    app = synthesize_appearance(model, cams, torch.zeros(1, 1, dtype=torch.float64))
    is_rod = model.node_part == rod
    front_inner = app.inner_contour[0, 0]
    assert int(front_inner.sum()) >= 10
    assert bool(is_rod[front_inner].all())  # only the rod passes in front of another part
    # its rims: normals orthogonal to the front camera's rays, on both sides (y = +-R)
    ray = app.x[0, front_inner] - torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    cos = (app.n[0, front_inner] * ray).sum(-1) / ray.norm(dim=-1)
    assert float(cos.abs().max()) < 0.15
    y = app.x[0, front_inner, 1]
    assert bool((y > 0.8 * ROD_R).any()) and bool((y < -0.8 * ROD_R).any())
    # most of the rod's rims are not on the outline of the whole model: the plate is around them (the
    # rest probe holes between the plate's sparse occluder samples)
    assert int((app.contour[0, 0] & is_rod).sum()) < 0.2 * int(front_inner.sum())
    # from the side the rod stands clear of the plate (0.2 m in front of it): both its rims are outline
    assert not bool(app.inner_contour[0, 1].any())
    assert bool((app.contour[0, 1] & is_rod).any())
