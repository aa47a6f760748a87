"""MatchAndMeasure on an analytic cylinder: the occluding-contour theorem in action.

A vertical cylinder seen from the side has two straight occluding contours, the images of
its two generator lines where the surface normal is orthogonal to the viewing ray. The
exact contour points (with their k_z) must match nodes on those generators, with normals
parallel to k_z and a vanishing image residual along the contour normal.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchtrack.appearance import synthesize_appearance
from torchtrack.camera import Cameras
from torchtrack.evidence import contour_plane_normals
from torchtrack.matching import ContourObservations, contour_measurements, match_points
from torchtrack.model import BodyModel

R, LENGTH, DIST = 0.05, 0.4, 1.5

URDF = f"""<?xml version="1.0"?>
<robot name="cyl">
  <link name="base"/>
  <link name="rod">
    <visual><geometry><cylinder radius="{R}" length="{LENGTH}"/></geometry></visual>
  </link>
  <joint name="turn" type="revolute">
    <parent link="base"/><child link="rod"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("cyl") / "cyl.urdf"
    path.write_text(URDF)
    model = BodyModel.from_urdf(path, node_budget=None, dtype=torch.float64)
    cams = Cameras.look_at(["side"], [[DIST, 0.0, 0.0]], [[0.0, 0.0, 0.0]], size=(320, 240), focal=400.0)
    return model, cams


def _exact_contour(cams: Cameras, n: int = 40):
    """Image points, outward normals and k_z of the cylinder's two occluding contours."""
    phi = math.acos(R / DIST)  # tangent points of the rays from the camera centre to the circle
    z = torch.linspace(-0.15, 0.15, n, dtype=torch.float64)
    pts, normals3 = [], []
    for s in (1.0, -1.0):
        p = torch.stack([torch.full_like(z, R * math.cos(phi)), torch.full_like(z, s * R * math.sin(phi)), z], -1)
        pts.append(p)
        normals3.append(p * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64) / R)
    X = torch.cat(pts)
    normals = torch.cat(normals3)
    uv = cams.project(X)[0]
    # the image contour is a vertical line; its outward 2D normal is the projected surface normal
    nc = (cams.R[0] @ normals.T).T
    m = nc[:, :2] / nc[:, :2].norm(dim=-1, keepdim=True)
    t = torch.stack([-m[:, 1], m[:, 0]], -1)  # outward normal on the left: (-t_y, t_x) = m
    k = contour_plane_normals(uv, t, cams.K[0], outward=m)
    return uv, m, k, nc


def _observations(uv, m, k) -> ContourObservations:
    """One camera's exact contour samples as a batch of one."""
    S = len(uv)
    return ContourObservations(
        z=uv.view(1, 1, S, 2), normal=m.view(1, 1, S, 2), k=k.view(1, 1, S, 3),
        weight=torch.ones(1, 1, S, dtype=torch.float64), mask=torch.ones(1, 1, S, dtype=torch.bool),
    )


def test_contour_plane_normal_is_the_surface_normal(scene):
    model, cams = scene
    _, _, k, nc = _exact_contour(cams)
    assert torch.allclose((k * nc).sum(-1), torch.ones(len(k), dtype=k.dtype), atol=1e-9)


def test_outline_matches_generator_nodes(scene):
    model, cams = scene
    uv, m, k, _ = _exact_contour(cams)
    obs = _observations(uv, m, k)
    q = torch.zeros(1, 1, dtype=torch.float64)
    app = synthesize_appearance(model, cams, q)
    matches = match_points(obs, app, model.node_part, model.part_epsilon, max_distance_px=10.0)
    assert bool(matches.valid.all()), "every exact contour point finds a node"
    node = matches.node[0, 0]
    n_cam = app.n_cam[0, 0, node]
    # the matched nodes lie on the generators: their normals are parallel to k_z ...
    assert float((n_cam * k).sum(-1).min()) >= float(model.part_epsilon[0]) - 1e-9
    # ... hence nearly orthogonal to the viewing ray: k_z contains the ray, so |n . ray| <= sqrt(1 - eps^2)
    x = app.x[0, node]
    ray = x - cams.centres[0]
    cos = (app.n[0, node] * ray / ray.norm(dim=-1, keepdim=True)).sum(-1).abs()
    eps = float(model.part_epsilon[0])
    assert float(cos.max()) <= math.sqrt(1 - eps**2) + 1e-3
    assert float(cos.median()) < math.sin(2 * math.pi / 48)  # most within one tessellation step
    # the residual along the contour normal is the sagitta of the matched node's offset from the exact
    # rim, r (1 - n . k_z) in pixels at most: a fraction of a pixel
    res, G, w, mask = contour_measurements(obs, matches, app, cams)
    f_over_z = float(cams.K[0, 0, 0]) / (DIST - R)
    sagitta = R * (1 - (n_cam * k).sum(-1)) * f_over_z
    assert bool(mask.all())
    assert bool((res.abs()[0] <= sagitta + 0.02).all()) and float(res.abs().max()) < 0.5
    # no force from a camera the part did not select
    none = torch.zeros(1, 1, 1, dtype=torch.bool)
    assert not bool(match_points(obs, app, model.node_part, model.part_epsilon, camera_mask=none).valid.any())


def test_measurement_jacobian_matches_finite_differences(scene):
    """G = [0, m^T H R L] is the derivative of the measured normal distance."""
    model, cams = scene
    uv, m, k, _ = _exact_contour(cams)
    obs = _observations(uv, m, k)
    q = torch.full((1, 1), 0.1, dtype=torch.float64)
    app = synthesize_appearance(model, cams, q)
    matches = match_points(obs, app, model.node_part, model.part_epsilon, max_distance_px=10.0)
    res, G, _, _ = contour_measurements(obs, matches, app, cams)
    h = 1e-6
    res_p, _, _, _ = contour_measurements(obs, matches, synthesize_appearance(model, cams, q + h), cams)
    res_m, _, _, _ = contour_measurements(obs, matches, synthesize_appearance(model, cams, q - h), cams)
    d_res = (res_p - res_m) / (2 * h)  # residual = m . (z - proj): its derivative is -G
    torch.testing.assert_close(-d_res, G[..., 1], rtol=1e-5, atol=1e-6)


def test_node_rim_radius_of_a_cylinder(scene):
    """The side nodes' smallest radius of curvature is the cylinder's radius."""
    model, _ = scene
    x, n = model.nodes_local, model.normals_local
    side = (n[:, 2].abs() < 1e-6) & (x[:, 2].abs() < LENGTH / 2 - 0.02)
    assert int(side.sum()) > 100
    torch.testing.assert_close(model.node_radius[side], torch.full_like(model.node_radius[side], R), rtol=0.02, atol=0)


def test_end_on_cylinder_hides_its_far_rims(scene):
    # seen along its axis, every side node of the cylinder is on a rim (normal orthogonal to the ray),
    # but the far rings project inside the near one, behind the near cap: they are self-occluded and
    # no occluding contour. A convex part's front is at most a radius nearer than its rim, so nodes
    # up to 1.5 radii behind the near cap may stay; none farther.
    model, _ = scene
    near = 0.2  # distance of the near end ring from the camera (the far one: near + LENGTH)
    cams = Cameras.look_at(["end"], [[0.0, 0.0, near + LENGTH / 2]], [[0.0, 0.0, 0.0]], up=(0.0, 1.0, 0.0),
                           size=(320, 240), focal=100.0)
    app = synthesize_appearance(model, cams, torch.zeros(1, 1, dtype=torch.float64))
    centre = cams.project(torch.zeros(1, 3, dtype=torch.float64))[0, 0]
    radius = (app.uv[0, 0] - centre).norm(dim=-1)
    outline = 100.0 * R / near  # 25 px; the far ring lies at 100 R / far = 8.3 px
    contour = app.contour[0, 0]
    assert int(contour.sum()) >= 12
    assert float(radius[contour].max()) > outline - 1.0
    assert float(radius[contour].min()) > 100.0 * R / (near + 1.5 * R) - 1.0  # 18.2 px
    side = app.n_cam[0, 0, :, 2].abs() < 0.5
    deep = side & (app.depth[0, 0] > near + 2 * R)
    assert int(deep.sum()) > 100 and not bool(app.visible[0, 0][deep].any())  # all behind the near cap


def _match_by_loops(obs, app, node_part, eps, camera_mask, max_distance):
    """The nearest candidate by the definition, one point at a time (float64)."""
    B, C, S = obs.mask.shape
    node = torch.zeros(B, C, S, dtype=torch.long)
    valid = torch.zeros(B, C, S, dtype=torch.bool)
    for b in range(B):
        for c in range(C):
            for s in range(S):
                if not obs.mask[b, c, s]:
                    continue
                best, arg = float("inf"), 0
                for i in range(app.uv.shape[2]):
                    part = int(node_part[i])
                    if not (app.contour[b, c, i] and camera_mask[b, c, part]):
                        continue
                    if float(obs.k[b, c, s] @ app.n_cam[b, c, i]) < float(eps[part]):
                        continue
                    d = float((obs.z[b, c, s] - app.uv[b, c, i]).norm())
                    if d < best:
                        best, arg = d, i
                if best <= max_distance:
                    node[b, c, s], valid[b, c, s] = arg, True
    return node, valid


@pytest.mark.parametrize("method,neighbours", [("dense", 8), ("kdtree", 8), ("kdtree", 1), ("kdtree", 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_match_points_agrees_with_a_loop_over_candidates(dtype, method, neighbours, monkeypatch):
    """Dense scores and k-d trees (with few neighbours, most points fall back to every candidate) find
    what a loop over the candidates finds."""
    from types import SimpleNamespace

    import torchtrack.matching

    monkeypatch.setattr(torchtrack.matching, "KDTREE_NEIGHBOURS", neighbours)

    g = torch.Generator().manual_seed(3)
    B, C, S, N, P = 2, 2, 25, 60, 3
    unit = lambda t: t / t.norm(dim=-1, keepdim=True)  # noqa: E731
    app = SimpleNamespace(
        uv=(300 + 40 * torch.rand(B, C, N, 2, generator=g, dtype=torch.float64)),
        n_cam=unit(torch.randn(B, C, N, 3, generator=g, dtype=torch.float64)),
        contour=torch.rand(B, C, N, generator=g) > 0.3,
    )
    obs = ContourObservations(
        z=300 + 40 * torch.rand(B, C, S, 2, generator=g, dtype=torch.float64),
        normal=unit(torch.randn(B, C, S, 2, generator=g, dtype=torch.float64)),
        k=unit(torch.randn(B, C, S, 3, generator=g, dtype=torch.float64)),
        weight=torch.ones(B, C, S, dtype=torch.float64),
        mask=torch.rand(B, C, S, generator=g) > 0.1,
    )
    node_part = torch.randint(0, P, (N,), generator=g)
    eps = torch.tensor([-0.2, 0.0, 0.3], dtype=torch.float64)
    camera_mask = torch.rand(B, C, P, generator=g) > 0.2
    ref_node, ref_valid = _match_by_loops(obs, app, node_part, eps, camera_mask, 8.0)
    def cast(ns):
        return type(ns)(**{k: v.to(dtype) if v.is_floating_point() else v for k, v in vars(ns).items()})

    m = match_points(cast(obs), cast(app), node_part, eps, camera_mask=camera_mask, max_distance_px=8.0, chunk=1,
                     method=method)
    assert ref_valid.any() and not ref_valid.all()
    assert torch.equal(m.valid, ref_valid)
    assert torch.equal(m.node[ref_valid], ref_node[ref_valid])
    exact = (obs.z - torch.gather(app.uv, 2, ref_node.unsqueeze(-1).expand(B, C, S, 2))).norm(dim=-1)
    atol = 1e-3 if dtype == torch.float32 else 1e-9
    assert torch.allclose(m.distance[ref_valid].double(), exact[ref_valid], atol=atol)


def test_segments_cross_triangles_against_trimesh_ray_casts():
    """The camera-frame Moller-Trumbore test against trimesh's ray casts, on closed meshes in front of
    the origin: a segment crosses a mesh exactly when the first crossing of its ray comes before its end."""
    import numpy as np
    import trimesh

    from torchtrack.appearance import segments_cross_triangles

    rng = np.random.default_rng(0)
    for mesh in (trimesh.creation.cylinder(radius=0.05, height=0.4, sections=24), trimesh.creation.icosphere(2, 0.1)):
        mesh.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1.0, 0.3, 0.0]))
        mesh.apply_translation([0.02, -0.03, 1.0])
        inside_box = mesh.bounds[0] + rng.random((300, 3)) * np.ptp(mesh.bounds, 0)
        targets = np.concatenate([mesh.sample(300, seed=1), inside_box])
        t_max = rng.uniform(0.3, 1.3, len(targets))
        tri = torch.tensor(mesh.triangles, dtype=torch.float64)
        got = segments_cross_triangles(
            torch.tensor(targets), torch.tensor(t_max), tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        )
        locs, ray, _ = mesh.ray.intersects_location(np.zeros_like(targets), targets, multiple_hits=True)
        first = np.full(len(targets), np.inf)
        np.minimum.at(first, ray, np.linalg.norm(locs, axis=1) / np.linalg.norm(targets[ray], axis=1))
        clear = np.abs(first - t_max) > 1e-6  # leave out segments that end on the surface itself
        assert clear.sum() > 500 and 0 < (first < t_max)[clear].sum() < clear.sum()
        np.testing.assert_array_equal(got.numpy()[clear], (first < t_max)[clear])


def test_exact_self_occlusion_uncovers_the_rims_of_an_inclined_limb(scene):
    """A cylinder seen 20 degrees off its axis: the closed depth buffer hides rim nodes that its own
    front does not cover. The exact test uncovers them, and trimesh's ray casts agree that nothing of
    the part lies 1.5 radii in front of any uncovered node; seen end-on, the far rims stay hidden."""
    import numpy as np
    import trimesh

    model, _ = scene
    eye = 1.0 * np.array([0.0, math.sin(0.35), math.cos(0.35)])
    cams = Cameras.look_at(["tilt"], [eye.tolist()], [[0.0, 0.0, 0.0]], up=(1.0, 0.0, 0.0), size=(320, 240),
                           focal=400.0)
    q = torch.zeros(1, 1, dtype=torch.float64)
    coarse = synthesize_appearance(model, cams, q)
    exact = synthesize_appearance(model, cams, q, exact_self_occlusion=True)
    assert not bool((coarse.visible & ~exact.visible).any())  # the exact test only uncovers
    uncovered = (exact.visible & ~coarse.visible)[0, 0]
    assert int(uncovered.sum()) >= 10 and int((exact.contour & ~coarse.contour).sum()) >= 10
    pose = model.link_poses(q)[0, model.link_names.index("rod")].numpy()
    mesh = model.part_meshes["rod"].copy()
    mesh.apply_transform(pose)
    x = exact.x[0, uncovered].numpy()
    locs, ray, _ = trimesh.Trimesh(mesh.vertices, mesh.faces).ray.intersects_location(
        np.repeat(eye[None], len(x), 0), x - eye, multiple_hits=True
    )
    depth_along = np.linalg.norm(locs - eye, axis=1)
    node_dist = np.linalg.norm(x - eye, axis=1)[ray]
    assert not bool((depth_along < node_dist - 1.5 * R * 1.01).any())
    # seen along its axis, nothing of the far rings is uncovered
    near = 0.2
    end = Cameras.look_at(["end"], [[0.0, 0.0, near + LENGTH / 2]], [[0.0, 0.0, 0.0]], up=(0.0, 1.0, 0.0),
                          size=(320, 240), focal=100.0)
    app = synthesize_appearance(model, end, q, exact_self_occlusion=True)
    side = app.n_cam[0, 0, :, 2].abs() < 0.5
    deep = side & (app.depth[0, 0] > near + 2 * R)
    assert int(deep.sum()) > 100 and not bool(app.visible[0, 0][deep].any())
