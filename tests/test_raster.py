"""Both rasterisers of the visibility index (the soft one and the tracker's part-box raster) against ray
casting (trimesh + embree) and brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from torchtrack.camera import Cameras
from torchtrack.raster import (
    SoftRasterSettings,
    model_part_box_visibility,
    model_soft_visibility,
    part_box_visibility,
    part_meshes_tensors,
    soft_coverage,
    soft_visibility,
    triangle_signed_distance,
)

F64 = torch.float64


def _scene(meshes):
    v, f, fp, off = [], [], [], 0
    for p, m in enumerate(meshes):
        v.append(np.asarray(m.vertices))
        f.append(np.asarray(m.faces) + off)
        fp.append(np.full(len(m.faces), p))
        off += len(m.vertices)
    return np.concatenate(v), np.concatenate(f), np.concatenate(fp)


def _raycast_vi(verts_cam: np.ndarray, faces, face_part, K: np.ndarray, size, P):
    """Hard visibility through every pixel centre: (area, visible, VI) per part, one camera."""
    W, H = size
    ys, xs = np.mgrid[0:H, 0:W]
    a = (xs - K[0, 2] - K[0, 1] * (ys - K[1, 2]) / K[1, 1]) / K[0, 0]
    d = np.stack([a, (ys - K[1, 2]) / K[1, 1], np.ones_like(a)], -1).reshape(-1, 3)
    o = np.zeros_like(d)
    hit = RayMeshIntersector(trimesh.Trimesh(verts_cam, faces, process=False)).intersects_first(o, d)
    area, vis = np.zeros(P), np.zeros(P)
    for p in range(P):
        vis[p] = np.sum((hit >= 0) & (face_part[np.maximum(hit, 0)] == p))
        alone = RayMeshIntersector(trimesh.Trimesh(verts_cam, faces[face_part == p], process=False))
        area[p] = np.sum(alone.intersects_first(o, d) >= 0)
    return area, vis, vis / np.maximum(area, 1)


def _spheres():
    a = trimesh.creation.icosphere(3, radius=0.3)
    b = trimesh.creation.icosphere(3, radius=0.3)
    a.apply_translation([0.1, 0.0, 2.0])
    b.apply_translation([-0.2, 0.05, 2.6])  # partly behind a
    return _scene([a, b])


def _arm_torso_world():
    torso = trimesh.creation.box(extents=[0.35, 0.2, 0.6])
    torso.apply_translation([0.0, 0.0, 1.2])
    arm = trimesh.creation.cylinder(radius=0.045, height=0.55, sections=24)
    arm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2.4, [0, 1, 0]))
    arm.apply_translation([0.05, -0.2, 1.25])  # in front of the torso for the cameras at -y
    return _scene([torso, arm])


def _rig(size=(128, 112), focal=190.0):
    eyes = torch.tensor([[0.3, -2.5, 1.4], [-1.2, -2.2, 1.0]], dtype=F64)
    targets = torch.tensor([[0.0, 0.0, 1.2], [0.0, 0.0, 1.2]], dtype=F64)
    return Cameras.look_at(["a", "b"], eyes, targets, up=torch.tensor([0.0, 0, 1], dtype=F64), size=size, focal=focal)


def test_signed_distance_is_exact_for_slivers():
    tri = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 0.01]], dtype=F64)
    p = torch.tensor([[20.0, 0.0], [5.0, 3.0], [-1.0, 0.0], [5.0, 0.004]], dtype=F64)
    d = triangle_signed_distance(p, tri.expand(4, 3, 2))
    # a line-distance version would give ~0 for the first point (it lies on the long edge's line)
    torch.testing.assert_close(d[:3], torch.tensor([-10.0, -2.995, -1.0], dtype=F64), atol=2e-3, rtol=0)
    assert 0 < d[3] < 0.005


@pytest.mark.parametrize("gamma", [0.0, 1e-4])
def test_two_spheres_match_ray_casting(gamma):
    v, f, fp = _spheres()
    K = np.array([[120.0, 0, 47.5], [0, 120, 47.5], [0, 0, 1]])
    size = (96, 96)
    area, _, vi = _raycast_vi(v, f, fp, K, size, 2)
    assert 0.3 < vi[1] < 0.7 and vi[0] == 1.0
    r = soft_visibility(
        torch.tensor(v)[None, None], torch.tensor(f), torch.tensor(fp), torch.tensor(K)[None], size=size,
        sigma_px=0.05, gamma=gamma,
    )  # fmt: skip
    assert r.index.shape == (1, 1, 2)
    np.testing.assert_allclose(r.index[0, 0].numpy(), vi, atol=0.02)
    np.testing.assert_allclose(r.area[0, 0].numpy(), area, rtol=0.02)


def test_arm_in_front_of_torso_matches_ray_casting_two_cameras():
    v, f, fp = _arm_torso_world()
    cams = _rig()
    Xc = cams.world_to_camera(torch.tensor(v)[None])  # (1, C, V, 3)
    r = soft_visibility(Xc, torch.tensor(f), torch.tensor(fp), cams, sigma_px=0.05, gamma=1e-4)
    for c in range(len(cams)):
        area, _, vi = _raycast_vi(Xc[0, c].numpy(), f, fp, cams.K[c].numpy(), tuple(cams.sizes[c].tolist()), 2)
        assert vi[0] < 0.97 and vi[1] == 1.0  # the arm hides part of the torso
        np.testing.assert_allclose(r.index[0, c].numpy(), vi, atol=0.02)
        np.testing.assert_allclose(r.area[0, c].numpy(), area, rtol=0.03)


def test_soft_area_is_unbiased_for_wide_sigma():
    v, f, fp = _spheres()
    K = torch.tensor([[[120.0, 0, 47.5], [0, 120, 47.5], [0, 0, 1]]], dtype=F64)
    args = (torch.tensor(v)[None, None], torch.tensor(f), torch.tensor(fp), K)
    sharp = soft_visibility(*args, size=(96, 96), sigma_px=0.05)
    soft = soft_visibility(*args, size=(96, 96), sigma_px=1.0)
    # a straight outline is unbiased; a disc of radius R gains pi * (pi^2 sigma^2 / 3) (the logistic's
    # variance), about 10 px here
    excess = (soft.area - sharp.area)[0, 0]
    assert (excess > 0).all() and (excess < 2 * np.pi**3 / 3).all()
    assert (soft.index <= 1).all() and (soft.index >= 0).all()


def test_coarse_raster_agrees_with_fine():
    v, f, fp = _arm_torso_world()
    cams = _rig(size=(96, 84), focal=140.0)
    Xc = cams.world_to_camera(torch.tensor(v)[None])
    args = (Xc, torch.tensor(f), torch.tensor(fp), cams)
    fine = soft_visibility(*args, sigma_px=1.0)
    coarse = soft_visibility(*args, sigma_px=1.0, raster_scale=0.5)
    torch.testing.assert_close(coarse.index, fine.index, atol=0.03, rtol=0)
    torch.testing.assert_close(coarse.area, fine.area, rtol=0.03, atol=0)


def test_culling_matches_brute_force():
    a = trimesh.creation.icosphere(1, radius=0.3)
    b = trimesh.creation.icosphere(1, radius=0.25)
    a.apply_translation([0.05, 0.0, 2.0])
    b.apply_translation([-0.15, 0.05, 2.5])
    v, f, fp = _scene([a, b])
    K = torch.tensor([[[40.0, 0, 11.5], [0, 40, 11.5], [0, 0, 1]]], dtype=F64)
    args = (torch.tensor(v)[None, None], torch.tensor(f), torch.tensor(fp), K)
    for kw in ({}, {"gamma": 0.01}, {"cull_backfaces": False}, {"raster_scale": 0.5}):
        fast = soft_visibility(*args, size=(24, 24), sigma_px=0.7, cutoff=12.0, **kw)
        slow = soft_visibility(*args, size=(24, 24), sigma_px=0.7, brute_force=True, **kw)
        # truncation at 12 sigma changes each pixel by at most sigmoid(-12) = 6e-6
        tol = 24 * 24 * float(torch.sigmoid(torch.tensor(-12.0)))
        torch.testing.assert_close(fast.area, slow.area, atol=tol, rtol=0)
        torch.testing.assert_close(fast.visible_area, slow.visible_area, atol=tol, rtol=0)
        assert (fast.visible_area < fast.area - 1).any()  # an actual occlusion


@pytest.mark.parametrize("gamma", [0.0, 0.05])
def test_gradcheck_small_scene(gamma):
    tet = trimesh.creation.icosphere(0, radius=0.3)  # 20 faces
    v = np.concatenate([tet.vertices + [0.05, 0.0, 2.0], tet.vertices * 0.8 + [-0.2, 0.05, 2.3]])
    f = np.concatenate([tet.faces, tet.faces + len(tet.vertices)])
    fp = np.repeat([0, 1], len(tet.faces))
    K = torch.tensor([[[18.0, 0, 5.5], [0, 18, 5.5], [0, 0, 1]]], dtype=F64)
    g = torch.Generator().manual_seed(3)
    v = torch.tensor(v) + 0.01 * torch.randn(v.shape, generator=g, dtype=F64)

    def vi(x):
        r = soft_visibility(x[None, None], torch.tensor(f), torch.tensor(fp), K, size=(12, 12), sigma_px=1.0,
                            gamma=gamma, brute_force=True)  # fmt: skip
        return r.index

    x = v.clone().requires_grad_(True)
    vi(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(vi, (v.clone().requires_grad_(True),), eps=1e-6, atol=1e-5)


def test_model_soft_visibility_matches_ray_casting():
    from torchtrack import assets
    from torchtrack.model import BodyModel

    model = BodyModel.from_urdf(assets.upper_body_urdf(), dtype=F64)
    meshes = part_meshes_tensors(model, max_faces_per_part=400)
    assert meshes.faces.shape[0] <= 7 * 400
    centre = model.link_poses(torch.zeros(model.n_dof, dtype=F64))[..., :3, 3].mean(0)
    eyes = centre + torch.tensor([[0.4, -2.5, 0.2], [2.5, 0.3, 0.1]], dtype=F64)
    cams = Cameras.look_at(["a", "b"], eyes, centre.expand(2, 3), up=torch.tensor([0.0, 0, 1], dtype=F64),
                           size=(64, 64), focal=60.0)  # fmt: skip
    q = torch.zeros(1, model.n_dof, dtype=F64)
    r = model_soft_visibility(model, cams, q, meshes=meshes, settings=SoftRasterSettings(sigma_px=0.05))
    P = len(model.part_names)
    assert r.index.shape == (1, 2, P)
    T = model.link_poses(q)[0]
    v = meshes.verts.numpy()
    R, t = T[meshes.vert_link, :3, :3].numpy(), T[meshes.vert_link, :3, 3].numpy()
    Xw = np.einsum("vij,vj->vi", R, v) + t
    Xc = cams.world_to_camera(torch.tensor(Xw)[None])[0].numpy()
    for c in range(2):
        area, _, vi = _raycast_vi(Xc[c], meshes.faces.numpy(), meshes.face_part.numpy(), cams.K[c].numpy(), (64, 64), P)
        seen = area > 20  # parts of at least a few pixels
        np.testing.assert_allclose(r.index[0, c].numpy()[seen], vi[seen], atol=0.05)


def test_bad_inputs():
    K = torch.eye(3, dtype=F64)[None]
    with pytest.raises(ValueError):
        soft_visibility(torch.zeros(3, 3), torch.zeros(1, 3), torch.zeros(1), K, size=(4, 4))
    with pytest.raises(ValueError):
        soft_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 2]]), torch.zeros(1), K)  # no size
    with pytest.raises(ValueError):
        soft_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 2]]), torch.zeros(1), K, size=(4, 4),
                        sigma_px=0.0)  # fmt: skip
    with pytest.raises(ValueError):
        soft_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 3]]), torch.zeros(1), K, size=(4, 4))
    with pytest.raises(ValueError):
        soft_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 2]]), torch.ones(1), K, size=(4, 4), n_parts=1)
    empty = soft_visibility(torch.ones(2, 1, 3, 3), torch.zeros(0, 3), torch.zeros(0), K, size=(4, 4), n_parts=2)
    assert empty.index.shape == (2, 1, 2) and (empty.index == 0).all()


def test_per_part_lists_match_concatenated():
    a = trimesh.creation.icosphere(2, radius=0.3)
    b = trimesh.creation.box(extents=[0.5, 0.5, 0.2])
    a.apply_translation([0.05, 0.0, 2.0])
    b.apply_translation([-0.15, 0.05, 2.5])
    v, f, fp = _scene([a, b])
    K = torch.tensor([[[60.0, 0, 23.5], [0, 60, 23.5], [0, 0, 1]]], dtype=F64)
    whole = soft_visibility(torch.tensor(v)[None, None], torch.tensor(f), torch.tensor(fp), K, size=(48, 48))
    lists = soft_visibility(
        [torch.tensor(a.vertices)[None, None], torch.tensor(b.vertices)[None, None]],
        [torch.tensor(a.faces), torch.tensor(b.faces)], None, K, size=(48, 48),
    )  # fmt: skip
    torch.testing.assert_close(lists.index, whole.index)
    assert 0.1 < float(whole.index[0, 0, 1]) < 0.95


def test_model_soft_visibility_gradient_in_q_is_finite_float32():
    from torchtrack import assets
    from torchtrack.model import BodyModel

    model = BodyModel.from_urdf(assets.upper_body_urdf())
    meshes = part_meshes_tensors(model, max_faces_per_part=300)
    centre = model.link_poses(torch.zeros(model.n_dof))[..., :3, 3].mean(0)
    cams = Cameras.look_at(["a"], centre[None] + torch.tensor([[0.4, -2.5, 0.2]]), centre[None],
                           up=torch.tensor([0.0, 0, 1]), size=(64, 48), focal=50.0, dtype=torch.float32)  # fmt: skip
    q = (0.3 * torch.ones(2, model.n_dof)).requires_grad_(True)
    r = model_soft_visibility(model, cams, q, meshes=meshes, settings=SoftRasterSettings(sigma_px=1.0, gamma=0.01))
    assert r.index.shape == (2, 1, len(model.part_names))
    r.index.sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------
# The tracker's hard part-box raster (part_box_visibility).


@pytest.mark.parametrize("cx", [47.5, 12.0])  # 12: the near sphere is cut by the image's left edge
def test_part_box_raster_two_spheres_match_ray_casting(cx):
    v, f, fp = _spheres()
    K = np.array([[120.0, 0, cx], [0, 120, 47.5], [0, 0, 1]])
    size = (96, 96)
    area, _, vi = _raycast_vi(v, f, fp, K, size, 2)
    assert 0.1 < vi[1] < 0.8 and vi[0] == 1.0
    r = part_box_visibility(torch.tensor(v)[None, None], torch.tensor(f), torch.tensor(fp), torch.tensor(K)[None],
                        size=size, grid=48)  # fmt: skip
    np.testing.assert_allclose(r.index[0, 0].numpy(), vi, atol=0.02)
    np.testing.assert_allclose(r.area[0, 0].numpy(), area, rtol=0.03)
    assert not r.index.requires_grad


def test_part_box_raster_arm_in_front_of_torso_matches_ray_casting():
    v, f, fp = _arm_torso_world()
    cams = _rig()
    Xc = cams.world_to_camera(torch.tensor(v)[None])
    r = part_box_visibility(Xc, torch.tensor(f), torch.tensor(fp), cams, grid=32)
    for c in range(len(cams)):
        area, _, vi = _raycast_vi(Xc[0, c].numpy(), f, fp, cams.K[c].numpy(), tuple(cams.sizes[c].tolist()), 2)
        assert vi[0] < 0.97 and vi[1] == 1.0
        np.testing.assert_allclose(r.index[0, c].numpy(), vi, atol=0.02)
        np.testing.assert_allclose(r.area[0, c].numpy(), area, rtol=0.05)


def test_part_box_raster_agrees_with_the_fine_soft_raster_on_the_body_model():
    """The coarse (32 x 32 samples per part box) hard index against the full-resolution soft one at
    sigma = 0.05 px, six views of three poses of the upper body at 320x240; and a batch equals its
    elements."""
    from torchtrack import assets
    from torchtrack.model import BodyModel

    model = BodyModel.from_urdf(assets.upper_body_urdf(), dtype=F64)
    meshes = part_meshes_tensors(model, max_faces_per_part=1000)
    g = torch.Generator().manual_seed(0)
    lo, hi = model.lower.clamp(-1.5, 1.5), model.upper.clamp(-1.5, 1.5)
    q = torch.cat([torch.zeros(1, model.n_dof, dtype=F64), lo + (hi - lo) * torch.rand(2, model.n_dof, generator=g,
                                                                                     dtype=F64)])  # fmt: skip
    centre = model.link_poses(q[:1])[0, :, :3, 3].mean(0)
    d = torch.tensor([[1, 0, 0.2], [0, -1, 0.1], [0, 0, 1], [-1, 0.3, 0], [0.7, 0.7, -0.3], [-0.6, -0.6, 0.5]],
                     dtype=F64)  # fmt: skip
    d = d / d.norm(dim=-1, keepdim=True)
    up = torch.tensor([[0.0, 0, 1]] * 2 + [[1.0, 0, 0]] + [[0.0, 0, 1]] * 3, dtype=F64)
    cams = Cameras.look_at([f"c{i}" for i in range(6)], centre + 2.5 * d, centre.expand(6, 3), up=up,
                           size=(320, 240), focal=300.0)  # fmt: skip
    fine = model_soft_visibility(model, cams, q, meshes=meshes, settings=SoftRasterSettings(sigma_px=0.05))
    coarse = model_part_box_visibility(model, cams, q, meshes=meshes, grid=32)
    seen = fine.area > 120  # below, the fine raster's own pixel quantisation reaches a few hundredths
    err = (coarse.index - fine.index).abs()[seen]
    assert seen.sum() > 80 and float(err.max()) < 0.03 and float(err.mean()) < 0.01
    assert ((fine.index[seen] < 0.9) & (fine.index[seen] > 0.1)).sum() >= 10  # real occlusions among them
    torch.testing.assert_close(coarse.area[seen], fine.area[seen], rtol=0.05, atol=0)
    one = model_part_box_visibility(model, cams, q[1:2], meshes=meshes, grid=32)
    torch.testing.assert_close(one.index, coarse.index[1:2])


def test_part_box_raster_bad_inputs_and_empty():
    K = torch.eye(3, dtype=F64)[None]
    with pytest.raises(ValueError):
        part_box_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 2]]), torch.zeros(1), K, size=(4, 4), grid=0)
    with pytest.raises(ValueError):
        part_box_visibility(torch.zeros(1, 1, 3, 3), torch.tensor([[0, 1, 2]]), torch.zeros(1), K)  # no size
    behind = torch.tensor([[[[-1.0, -1, -4], [1, -1, -4], [0, 1, -4]]]], dtype=F64)
    r = part_box_visibility(behind, torch.tensor([[0, 2, 1]]), torch.tensor([0]), K, size=(8, 8), n_parts=2)
    assert r.index.shape == (1, 1, 2) and (r.area == 0).all() and (r.index == 0).all()
    empty = part_box_visibility(torch.ones(2, 1, 3, 3, dtype=F64), torch.zeros(0, 3), torch.zeros(0), K, size=(4, 4),
                            n_parts=2)  # fmt: skip
    assert empty.index.shape == (2, 1, 2) and (empty.index == 0).all()


def test_soft_coverage_matches_ray_casting_for_small_sigma():
    """The coarse soft silhouette, thresholded, is the ray-cast coverage of the cell centres but near the
    outline; its sum is the hard area."""
    v, f, fp = _arm_torso_world()
    cams = _rig(size=(128, 112))
    Xc = cams.world_to_camera(torch.tensor(v)[None])
    s = 0.5
    img = soft_coverage(Xc, torch.tensor(f), torch.tensor(fp), cams, sigma_px=0.05, raster_scale=s)
    assert img.shape == (1, 2, 56, 64)
    mesh = trimesh.Trimesh(v, f, process=False)
    for c in range(len(cams)):
        ys, xs = torch.meshgrid(torch.arange(56, dtype=F64), torch.arange(64, dtype=F64), indexing="ij")
        uv = torch.stack([(xs + 0.5) / s - 0.5, (ys + 0.5) / s - 0.5], -1).reshape(1, -1, 2)
        rays = cams.subset([c]).rays(uv)[0].numpy()
        origin = np.broadcast_to(cams.centres[c].numpy(), rays.shape)
        ref = torch.as_tensor(RayMeshIntersector(mesh).intersects_any(origin, rays)).reshape(56, 64)
        got = img[0, c] > 0.5
        assert 100 < int(ref.sum()) < 56 * 64 / 2
        assert int((got != ref).sum()) <= 0.01 * int(ref.sum()), c
        # the soft values are hard but within a sigmoid's width of the outline
        assert float((img[0, c] - ref.double()).abs().sum()) < 0.03 * int(ref.sum())


def test_soft_coverage_gradcheck():
    """Float64 gradcheck of the soft silhouette in the vertices, on a tiny image, two overlapping parts."""
    a = trimesh.creation.icosphere(0, radius=0.3)
    b = trimesh.creation.icosphere(0, radius=0.25)
    a.apply_translation([0.05, 0.0, 2.0])
    b.apply_translation([-0.2, 0.1, 2.4])
    v, f, fp = _scene([a, b])
    K = torch.tensor([[[30.0, 0, 6.3], [0, 30, 5.8], [0, 0, 1]]], dtype=F64)

    def fn(x):
        return soft_coverage(x, torch.tensor(f), torch.tensor(fp), K, size=(13, 12), sigma_px=1.0)

    x = torch.tensor(v)[None, None].requires_grad_(True)
    out = fn(x)
    assert 0.05 < float(out.detach().mean()) < 0.9
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-5)
