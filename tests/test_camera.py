"""Tests of torchtrack.camera: projection, its Jacobian, distortion, rays, the calibration file."""

from __future__ import annotations

import math
import os

import pytest
import torch
from kornia.geometry.calibration import distort_points

from torchtrack.camera import (
    Cameras,
    distort_normalized,
    distortion_jacobian,
    load_calibration,
    matrix_to_rodrigues,
    rodrigues_to_matrix,
    save_calibration,
    undistort_normalized,
)
from torchtrack.errors import CalibrationError, TorchtrackError
from torchtrack.testing import assert_close, gradcheck64

F64 = torch.float64

# A realistic set of OpenCV coefficients per camera (barrel, pincushion, mixed, tangential).
DIST = torch.tensor(
    [
        [-0.21, 0.08, 0.0012, -0.0009, -0.015],
        [0.12, -0.05, -0.0005, 0.0011, 0.01],
        [-0.05, 0.01, 0.0, 0.0, 0.0],
        [-0.3, 0.12, 0.002, 0.001, -0.02],
    ],
    dtype=F64,
)

EYES = torch.tensor([[4.0, 0.0, 1.2], [0.0, 4.0, 1.5], [-3.0, -3.0, 2.0], [0.0, 0.0, 5.0]], dtype=F64)
TARGET = torch.tensor([0.0, 0.0, 1.0], dtype=F64)


def rig(distorted: bool = True, skew: bool = False) -> Cameras:
    """Four cameras around the origin, the last one looking straight down."""
    cams = Cameras.look_at(["east", "north", "sw", "top"], EYES, TARGET.expand(4, 3), focal=(800.0, 780.0))
    K = cams.K.clone()
    K[:, 0, 2] += torch.tensor([3.0, -2.5, 0.0, 7.0], dtype=F64)
    if skew:
        K[:, 0, 1] = 1.5
    return Cameras(cams.names, K, DIST if distorted else None, cams.R, cams.t, cams.sizes)


def points_in_view(n: int = 40) -> torch.Tensor:
    """World points in a 1 m box around the target: in front of every camera of :func:`rig`."""
    return TARGET + (torch.rand(n, 3, dtype=F64) - 0.5)


def project_reference(Xc: torch.Tensor, K: torch.Tensor, d: torch.Tensor) -> list[list[float]]:
    """OpenCV's projectPoints formula, one point at a time, in plain Python floats."""
    out = []
    k1, k2, p1, p2, k3 = d.tolist()
    for x, y, z in Xc.tolist():
        a, b = x / z, y / z
        r2 = a * a + b * b
        f = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        ad = a * f + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
        bd = b * f + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
        out.append(
            [K[0, 0].item() * ad + K[0, 1].item() * bd + K[0, 2].item(), K[1, 1].item() * bd + K[1, 2].item()]
        )
    return out


# ----------------------------------------------------------------------------------------------
# Projection


def test_optical_axis_projects_to_principal_point():
    cams = rig()
    Xc = torch.zeros(1, 4, 3, 3, dtype=F64)
    Xc[..., 2] = torch.tensor([0.5, 2.0, 30.0], dtype=F64)
    uv = cams.project_camera_points(Xc)[0]
    assert_close(uv, cams.K[:, None, :2, 2].expand(4, 3, 2))


def test_pinhole_formula_by_hand():
    K = torch.tensor([[[700.0, 0.0, 310.0], [0.0, 650.0, 250.0], [0.0, 0.0, 1.0]]], dtype=F64)
    cams = Cameras(["c"], K, None, torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64), [[640, 480]])
    x, y, z = 0.3, -0.2, 2.5
    uv = cams.project(torch.tensor([[x, y, z]], dtype=F64))
    assert uv.shape == (1, 1, 2)
    assert_close(uv[0, 0], torch.tensor([700 * x / z + 310, 650 * y / z + 250], dtype=F64))


def test_projection_with_distortion_matches_opencv_formula_and_kornia():
    cams = rig(skew=True)
    X = points_in_view()
    Xc = cams.world_to_camera(X)
    uv = cams.project(X)
    for c in range(4):
        ref = torch.tensor(project_reference(Xc[c], cams.K[c], cams.dist[c]), dtype=F64)
        assert_close(uv[c], ref)
    # kornia ignores the skew: compare on the skew-free rig, from ideal pinhole pixels
    cams = rig()
    uv = cams.project(X)
    Xc = cams.world_to_camera(X)
    ideal = torch.einsum("cij,cnj->cni", cams.K, Xc / Xc[..., 2:])[..., :2]
    assert_close(distort_points(ideal, cams.K, cams.dist), uv)


@pytest.mark.parametrize("distorted", [False, True])
def test_posed_points_project_as_their_world_positions(distorted):
    """Points fixed in moving frames: the folded (3, 4) matrices give the pixels and validity of the
    posed points' plain projection, a point behind a camera included."""
    from torchtrack.model.body import BodyModel

    torch.manual_seed(5)
    cams = rig(distorted=distorted, skew=True)
    T = torch.stack([BodyModel.root_transform(torch.rand(3) - 0.5, torch.rand(3) - 0.5).to(F64) for _ in range(4)])
    pts = (torch.rand(30, 3, dtype=F64) - 0.5) * 0.4
    pts[0] = (torch.tensor([0.0, 0.0, 6.0], dtype=F64) - T[0, :3, 3]) @ T[0, :3, :3]  # posed: above the top camera
    uv, valid = cams.project_posed(T, pts)
    X = torch.einsum("nij,mj->nmi", T[:, :3, :3], pts) + T[:, None, :3, 3]
    uv_ref, valid_ref = cams.project(X, return_valid=True)
    assert uv.shape == (4, 4, 30, 2) and torch.equal(valid, valid_ref) and not bool(valid.all())
    assert_close(uv[valid], uv_ref[valid], atol=1e-9, rtol=1e-12)


def test_world_to_camera_and_centres():
    cams = rig()
    X = points_in_view(5)
    Xc = cams.world_to_camera(X)
    for c in range(4):
        assert_close(Xc[c], X @ cams.R[c].T + cams.t[c])
    own = cams.world_to_camera(cams.centres)[range(4), range(4)]  # each centre in its own camera
    assert_close(own, torch.zeros(4, 3, dtype=F64), atol=1e-12, rtol=0)


def test_look_at_rig():
    cams = Cameras.look_at(["a", "b", "c", "top"], EYES, TARGET.expand(4, 3), size=(640, 480), focal=800.0)
    assert len(cams) == 4 and cams.names == ("a", "b", "c", "top")
    assert_close(cams.centres, EYES)
    eye3 = torch.eye(3, dtype=F64).expand(4, 3, 3)
    assert_close(cams.R @ cams.R.transpose(-1, -2), eye3)
    assert_close(torch.linalg.det(cams.R), torch.ones(4, dtype=F64))
    uv, depth, valid = cams.project(TARGET[None], return_depth=True, return_valid=True)
    assert_close(uv[:, 0], torch.tensor([319.5, 239.5], dtype=F64).expand(4, 2))
    assert_close(depth[:, 0], (EYES - TARGET).norm(dim=-1))
    assert bool(valid.all())
    # world up appears upwards (smaller v) in the side cameras; the top camera has image up = +x
    uv_up = cams.project((TARGET + torch.tensor([0.0, 0.0, 0.1], dtype=F64))[None])
    assert bool((uv_up[:3, 0, 1] < 239.5).all())
    uv_fwd = cams.project((TARGET + torch.tensor([0.1, 0.0, 0.0], dtype=F64))[None])
    assert uv_fwd[3, 0, 1] < 239.5 and abs(uv_fwd[3, 0, 0] - 319.5) < 1e-9
    with pytest.raises(ValueError):
        Cameras.look_at(["a"], TARGET[None], TARGET[None])


def test_batch_dims():
    cams = rig()
    X = torch.rand(2, 3, 7, 3, dtype=F64) - 0.5 + TARGET
    uv = cams.project(X)
    Xc = cams.world_to_camera(X)
    assert uv.shape == (2, 3, 4, 7, 2) and Xc.shape == (2, 3, 4, 7, 3)
    H = cams.projection_jacobian(Xc)
    J = cams.world_projection_jacobian(X)
    assert H.shape == J.shape == (2, 3, 4, 7, 2, 3)
    for i in range(2):
        for j in range(3):
            assert_close(uv[i, j], cams.project(X[i, j]))
            assert_close(J[i, j], cams.world_projection_jacobian(X[i, j]))
    assert cams.undistort_pixels(uv).shape == uv.shape
    assert cams.rays(uv).shape == Xc.shape
    assert cams.in_image(uv).shape == (2, 3, 4, 7)
    with pytest.raises(ValueError):
        cams.project_camera_points(torch.zeros(3, 5, 3, dtype=F64))  # C = 3 != 4
    with pytest.raises(TypeError):
        cams.project(torch.zeros(5, 3, dtype=torch.int64))


def test_behind_camera_points_are_flagged_and_finite():
    cams = rig()
    Xc = torch.tensor([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0], [0.3, -0.1, 1e-12], [0.1, 0.1, 2.0]], dtype=F64)
    Xc = Xc.expand(4, 4, 3).clone().requires_grad_(True)
    uv, valid = cams.project_camera_points(Xc, return_valid=True)
    assert bool(torch.isfinite(uv).all())
    assert valid.tolist() == [[False, False, False, True]] * 4
    uv.sum().backward()
    assert bool(torch.isfinite(Xc.grad).all())
    H = cams.projection_jacobian(Xc.detach())
    assert bool(torch.isfinite(H).all())
    ref = torch.func.jacrev(lambda p: cams.project_camera_points(p.expand(4, 4, 3)))(Xc.detach()[0])
    ref = torch.stack([ref[:, n, :, n, :] for n in range(4)], 1)
    assert_close(H, ref)  # consistent with the clamp: no depth derivative behind the camera
    # from the world side: depth is negative behind the camera
    X = (2 * cams.centres[0] - TARGET)[None]
    _, depth, valid = cams.project(X, return_depth=True, return_valid=True)
    assert depth[0, 0] < 0 and not valid[0, 0]
    # float32 with extreme inputs stays finite too
    c32 = cams.to(dtype=torch.float32)
    huge = torch.tensor([[[1e3, -1e3, -1e-3], [50.0, 50.0, 1e-4]]], dtype=torch.float32).expand(4, 2, 3)
    assert bool(torch.isfinite(c32.project_camera_points(huge)).all())


def test_no_fold_back_beyond_the_distortion_limit():
    # strong barrel: r (1 + k1 r^2) peaks at r^2 = 1 / (3 * 0.4); points further out must not come back in
    K = torch.tensor([[[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]], dtype=F64)
    d = torch.tensor([[-0.4, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    cams = Cameras(["c"], K, d, torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64), [[640, 480]])
    assert abs(cams.r2_limit.item() - 1 / 1.2) < 1e-12
    a = torch.linspace(0.0, 3.0, 301, dtype=F64)
    Xc = torch.stack([a, torch.zeros_like(a), torch.ones_like(a)], -1)[None]
    uv, valid = cams.project_camera_points(Xc, return_valid=True)
    assert bool((uv[0, 1:, 0] > uv[0, :-1, 0]).all())  # monotonic
    assert torch.equal(valid[0], a**2 < 1 / 1.2)


# ----------------------------------------------------------------------------------------------
# Jacobians


def test_projection_jacobian_matches_jacrev_and_finite_differences():
    cams = rig(skew=True)
    Xc = cams.world_to_camera(points_in_view(12))  # (C, N, 3)
    H = cams.projection_jacobian(Xc)

    def one(c):
        return lambda p: cams.project_camera_points(p.expand(4, 1, 3))[c, 0]

    for c in range(4):
        for n in range(Xc.shape[1]):
            J = torch.func.jacrev(one(c))(Xc[c, n][None, None])[..., 0, 0, :]
            assert_close(H[c, n], J, rtol=1e-9, atol=1e-7)
    # central finite differences over all points at once
    h = 1e-6
    fd = torch.empty_like(H)
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = h
        fd[..., k] = (cams.project_camera_points(Xc + e) - cams.project_camera_points(Xc - e)) / (2 * h)
    assert_close(H, fd, rtol=1e-6, atol=1e-4)


def test_projection_jacobian_equals_paper_H_without_distortion():
    f = 812.5
    cams = Cameras.look_at(["a", "b"], EYES[:2], TARGET.expand(2, 3), focal=f)
    Xc = cams.world_to_camera(points_in_view(10))
    x, y, z = Xc.unbind(-1)
    zero = torch.zeros_like(z)
    Hp = torch.stack(
        [torch.stack([f / z, zero, -x * f / z**2], -1), torch.stack([zero, f / z, -y * f / z**2], -1)], -2
    )
    assert_close(cams.projection_jacobian(Xc), Hp)


def test_world_projection_jacobian_matches_jacrev():
    cams = rig()
    X = points_in_view(6)
    J = cams.world_projection_jacobian(X)
    ref = torch.func.jacrev(cams.project)(X)  # (C, N, 2, N, 3)
    ref = torch.stack([ref[:, n, :, n, :] for n in range(X.shape[0])], 1)
    assert_close(J, ref, rtol=1e-9, atol=1e-8)
    assert_close(J, cams.projection_jacobian(cams.world_to_camera(X)) @ cams.R[:, None])


def test_gradcheck_project_wrt_points():
    cams = rig(skew=True)
    X = points_in_view(5)
    assert gradcheck64(lambda p: cams.project(p), (X,))


def test_distortion_jacobian_pure_function():
    xy = (torch.rand(20, 2, dtype=F64) - 0.5) * 0.8
    d = DIST[0]
    D = distortion_jacobian(xy, d)
    ref = torch.func.vmap(torch.func.jacrev(lambda p: distort_normalized(p, d)))(xy)
    assert_close(D, ref)
    assert_close(undistort_normalized(distort_normalized(xy, d), d), xy)


# ----------------------------------------------------------------------------------------------
# Undistortion and rays


def test_distort_undistort_round_trip_over_image():
    cams = rig()
    w, h = 640, 480
    u, v = torch.meshgrid(
        torch.linspace(-0.5, w - 0.5, 33, dtype=F64),
        torch.linspace(-0.5, h - 0.5, 25, dtype=F64),
        indexing="xy",
    )
    uv = torch.stack([u, v], -1).reshape(1, -1, 2).expand(4, -1, 2)
    ideal, residual = cams.undistort_pixels(uv, return_residual=True)
    assert float(residual.max()) < 1e-6
    # re-distort the ideal pixels by projecting their rays
    rays_c = cams.normalized_rays_camera(uv)
    back = cams.project_camera_points(rays_c)
    assert float((back - uv).abs().max()) < 1e-6
    # ideal pixels are where an undistorted camera with the same K sees those rays
    ideal_cams = Cameras(cams.names, cams.K, None, cams.R, cams.t, cams.sizes)
    assert float((ideal_cams.project_camera_points(rays_c) - ideal).abs().max()) < 1e-6
    # and the other way: distorted projections undistort to the pinhole projections
    X = points_in_view()
    assert_close(cams.undistort_pixels(cams.project(X)), ideal_cams.project(X), rtol=0, atol=1e-6)


def test_rays_point_through_the_projected_points():
    cams = rig(skew=True)
    X = points_in_view(15)
    uv = cams.project(X)
    d = cams.rays(uv)
    assert_close(d.norm(dim=-1), torch.ones(4, 15, dtype=F64))
    towards = X[None] - cams.centres[:, None]
    towards = towards / towards.norm(dim=-1, keepdim=True)
    assert_close(d, towards, rtol=0, atol=1e-9)
    dc = cams.normalized_rays_camera(uv)
    assert bool((dc[..., 2] > 0).all())
    assert_close(torch.einsum("cij,cnj->cni", cams.R, d), dc)


def test_in_image():
    cams = rig()
    nan = float("nan")
    uv = torch.tensor(
        [[-0.5, -0.5], [639.49, 479.49], [639.5, 10.0], [-0.51, 3.0], [nan, 1.0], [0.5, 1.0]], dtype=F64
    )
    inside = cams.in_image(uv.expand(4, 6, 2))
    assert inside[0].tolist() == [True, True, False, False, False, True]
    assert cams.in_image(uv.expand(4, 6, 2), margin=1.0)[0].tolist() == [
        False,
        False,
        False,
        False,
        False,
        True,
    ]


# ----------------------------------------------------------------------------------------------
# Rotations


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 1.0, 3.0, math.pi - 1e-6, math.pi - 1e-9, math.pi])
def test_rodrigues_accuracy(angle):
    axis = torch.nn.functional.normalize(torch.randn(50, 3, dtype=F64), dim=-1)
    rv = axis * angle
    R = rodrigues_to_matrix(rv)
    assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand(50, 3, 3), atol=1e-14, rtol=0)
    back = rodrigues_to_matrix(matrix_to_rodrigues(R))
    assert_close(back, R, atol=1e-14, rtol=0)
    if angle < math.pi - 1e-7:  # the vector itself is unique below pi
        assert_close(matrix_to_rodrigues(R), rv, atol=1e-12, rtol=0)
    # a reference Rodrigues formula
    if angle > 1e-6:
        k = axis
        Kx = torch.zeros(50, 3, 3, dtype=F64)
        Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
        Kx = Kx - Kx.transpose(-1, -2)
        ref = torch.eye(3, dtype=F64) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
        assert_close(R, ref, atol=1e-14, rtol=0)


def test_top_camera_rotation_is_pi():
    cams = Cameras.look_at(["top"], [[0.0, 0.0, 5.0]], [[0.0, 0.0, 0.0]])
    assert abs(cams.rvec.norm().item() - math.pi) < 1e-9
    assert_close(cams.R[0], torch.tensor([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=F64))


# ----------------------------------------------------------------------------------------------
# dtype, device, subset


def test_float32_path():
    cams = rig()
    c32 = cams.to(dtype=torch.float32)
    X = points_in_view(20)
    uv32 = c32.project(X.float())
    assert uv32.dtype == torch.float32
    assert float((uv32.double() - cams.project(X)).abs().max()) < 1e-3
    J32 = c32.world_projection_jacobian(X.float())
    assert J32.dtype == torch.float32
    assert_close(J32.double(), cams.world_projection_jacobian(X), rtol=1e-4, atol=1e-3)
    ideal, res = c32.undistort_pixels(uv32, return_residual=True)
    assert float(res.max()) < 1e-3
    assert float((c32.rays(uv32).norm(dim=-1) - 1).abs().max()) < 1e-6


def test_to_moves_everything(device):
    cams = rig()
    moved = cams.to(device=device, dtype=torch.float32)
    for name in ("K", "dist", "rvec", "R", "t", "r2_limit"):
        x = getattr(moved, name)
        assert x.dtype == torch.float32 and x.device.type == device.type, name
    assert moved.sizes.dtype == torch.int64 and moved.sizes.device.type == device.type
    assert moved.centres.device.type == device.type
    X = points_in_view(3).to(device, torch.float32)
    assert moved.project(X).device.type == device.type
    assert cams.dtype == F64  # the original is untouched
    back = moved.to(device="cpu", dtype=F64)
    assert_close(back.K, cams.K)


def test_subset_and_index():
    cams = rig()
    sub = cams.subset(["top", 0])
    assert sub.names == ("top", "east") and len(sub) == 2
    assert torch.equal(sub.R[0], cams.R[3]) and torch.equal(sub.dist[1], cams.dist[0])
    assert cams.subset(torch.tensor([False, True, True, False])).names == ("north", "sw")
    assert cams.subset(slice(1, 3)).names == ("north", "sw")
    X = points_in_view(4)
    assert torch.equal(sub.project(X), cams.project(X)[[3, 0]])
    assert cams.index("sw") == 2
    with pytest.raises(KeyError):
        cams.index("nope")
    with pytest.raises(ValueError):
        Cameras(["a", "a"], cams.K[:2], None, cams.R[:2], cams.t[:2], cams.sizes[:2])


# ----------------------------------------------------------------------------------------------
# Calibration files

CALIB = """\
[cam_0]
name = "front"
size = [640, 480]
matrix = [[812.3456789012345, 0.0, 321.12345678901234], [0.0, 809.8765432109876, 238.765], [0.0, 0.0, 1.0]]
distortions = [-0.2123456789, 0.0876543210987, 0.00123, -0.000987, -0.0154321]
rotation = [3.141592653589793, 0.0, 0.0]
translation = [0.0123456789, 1.2, 2.5]
fisheye = false

[cam_1]
name = "side"
size = [1280, 720]
matrix = [[1000.1, 0.3, 639.5], [0.0, 1000.2, 359.5], [0.0, 0.0, 1.0]]
distortions = [0.1, -0.05, 0.0, 0.001, 0.0]
rotation = [1.2091995761561452, 1.2091995761561452, -1.2091995761561452]
translation = [-0.1, 0.2, 4.0]
fisheye = false

[cam_2]
name = "almost_pi"
size = [640, 480]
matrix = [[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [2.2214414690791831, -2.2214414690791831, 1e-9]
translation = [0.0, 0.0, 3.0]
fisheye = false

[metadata]
adjusted = false
error = 0.123
"""


def _assert_same(a: Cameras, b: Cameras) -> None:
    assert a.names == b.names
    for name in ("K", "dist", "rvec", "R", "t", "sizes"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and torch.equal(x, y), name


def test_calibration_read_write_read_is_bitwise(tmp_path):
    p = tmp_path / "calibration.toml"
    p.write_text(CALIB)
    cams, meta = load_calibration(p, return_metadata=True)
    assert cams.names == ("front", "side", "almost_pi") and cams.dtype == F64
    assert meta == {"adjusted": False, "error": 0.123}
    assert cams.K[0, 0, 0].item() == 812.3456789012345 and cams.dist[0, 1].item() == 0.0876543210987
    assert cams.sizes.tolist() == [[640, 480], [1280, 720], [640, 480]]
    q = tmp_path / "again.toml"
    save_calibration(cams, q, metadata=meta)
    again, meta2 = load_calibration(q, return_metadata=True)
    _assert_same(cams, again)
    assert meta2 == meta
    save_calibration(again, q)
    _assert_same(cams, load_calibration(q))


def test_calibration_write_read_is_bitwise(tmp_path):
    cams = rig(skew=True)
    # add a camera rotated by almost exactly pi about a generic axis
    extra = Cameras(
        ["pi"], cams.K[:1], DIST[:1] * 0.5, None, torch.tensor([[0.1, -0.2, 3.0]], dtype=F64), [[800, 600]],
        rvec=torch.nn.functional.normalize(torch.tensor([[1.0, -2.0, 0.5]], dtype=F64)) * (math.pi - 1e-10),
    )  # fmt: skip
    cat = lambda name: torch.cat([getattr(cams, name), getattr(extra, name)])  # noqa: E731
    cams = Cameras(
        cams.names + extra.names, cat("K"), cat("dist"), None, cat("t"), cat("sizes"), rvec=cat("rvec")
    )
    p = tmp_path / "calibration.toml"
    save_calibration(cams, p)
    _assert_same(cams, load_calibration(p))
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    # float32 rigs are written exactly too
    c32 = cams.to(dtype=torch.float32)
    save_calibration(c32, p)
    assert torch.equal(load_calibration(p).to(dtype=torch.float32).K, c32.K)


def test_pose2sim_variants(tmp_path):
    R = rodrigues_to_matrix(torch.tensor([0.3, -1.1, 0.4], dtype=F64))
    rows = ", ".join("[" + ", ".join(repr(v) for v in r) + "]" for r in R.tolist())
    p = tmp_path / "Calib_board.toml"
    p.write_text(
        f"""\
[int_cam01_img]
name = "cam01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1682.6, 0.0, 534.0], [ 0.0, 1681.4, 963.1], [ 0.0, 0.0, 1.0]]
distortions = [ -0.0468, 0.1125, -0.0009, -0.0002]
rotation = [{rows}]
translation = [[0.37], [0.87], [3.78]]
fisheye = false

[cam_02]
name = "cam02"
size = [1920, 1080]
matrix = [[1500.0, 0.0, 959.5], [0.0, 1500.0, 539.5], [0.0, 0.0, 1.0]]
distortions = [[0.01, 0.02, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0]]
rotation = [0.1, 0.2, 0.3]
translation = [0.0, 0.0, 2.0]

[metadata]
adjusted = false
"""
    )
    cams = load_calibration(p)
    assert cams.names == ("cam01", "cam02")
    assert cams.sizes.tolist() == [[1088, 1920], [1920, 1080]]
    assert cams.dist[0].tolist() == [-0.0468, 0.1125, -0.0009, -0.0002, 0.0]
    assert cams.dist[1].tolist() == [0.01, 0.02, 0.0, 0.0, 0.001]
    assert_close(cams.R[0], R, atol=1e-14, rtol=0)
    assert cams.t[0].tolist() == [0.37, 0.87, 3.78]


def test_save_is_atomic_and_keeps_old_file_on_error(tmp_path):
    p = tmp_path / "calibration.toml"
    p.write_text(CALIB)
    cams = load_calibration(p)
    bad = Cameras(
        cams.names, cams.K, cams.dist, None, cams.t.clone().fill_(float("nan")), cams.sizes, rvec=cams.rvec
    )
    with pytest.raises(CalibrationError, match="non-finite 'translation'"):
        save_calibration(bad, p)
    assert p.read_text() == CALIB
    assert sorted(os.listdir(tmp_path)) == ["calibration.toml"]
    with pytest.raises(CalibrationError, match="cannot name a folder"):
        save_calibration(Cameras(["a/b"], cams.K[:1], None, cams.R[:1], cams.t[:1], cams.sizes[:1]), p)
    with pytest.raises(CalibrationError, match="cannot write"):
        save_calibration(cams, tmp_path / "missing_dir" / "c.toml")


def _edit(table: str, key: str, value: str | None) -> str:
    """CALIB with ``key`` of ``table`` replaced by ``value`` (``None`` deletes the line)."""
    out, current = [], None
    for line in CALIB.splitlines():
        if line.startswith("["):
            current = line.strip("[]")
        if current == table and line.split(" = ")[0] == key:
            if value is not None:
                out.append(f"{key} = {value}")
            continue
        out.append(line)
    return "\n".join(out) + "\n"


ERROR_CASES = {
    "malformed": ("[cam_0\nname = 1\n", "malformed TOML"),
    "no_cameras": ('[metadata]\nunits = "m"\n', "no camera tables"),
    "missing_matrix": (_edit("cam_1", "matrix", None), "[cam_1] missing key 'matrix'"),
    "missing_translation": (_edit("cam_0", "translation", None), "[cam_0] missing key 'translation'"),
    "missing_name": (_edit("cam_2", "name", None), "[cam_2] missing key 'name'"),
    "matrix_shape": (
        _edit("cam_0", "matrix", "[[800.0, 0.0], [0.0, 800.0]]"),
        "[cam_0] key 'matrix' must be 3x3",
    ),
    "matrix_ragged": (
        _edit("cam_0", "matrix", "[[800.0, 0.0, 1.0], [0.0, 800.0]]"),
        "[cam_0] key 'matrix' is a ragged",
    ),
    "matrix_last_row": (
        _edit("cam_0", "matrix", "[[800.0, 0.0, 1.0], [0.0, 800.0, 2.0], [0.0, 0.1, 1.0]]"),
        "[cam_0] key 'matrix' must be [[fx",
    ),
    "rotation_shape": (_edit("cam_1", "rotation", "[0.1, 0.2]"), "[cam_1] key 'rotation' must be"),
    "rotation_not_rotation": (
        _edit("cam_1", "rotation", "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]"),
        "[cam_1] key 'rotation' is a 3x3 matrix that is not a rotation",
    ),
    "translation_shape": (
        _edit("cam_1", "translation", "[1.0, 2.0, 3.0, 4.0]"),
        "[cam_1] key 'translation' must be",
    ),
    "distortions_shape": (
        _edit("cam_0", "distortions", "[0.1, 0.2, 0.3]"),
        "[cam_0] key 'distortions' must be",
    ),
    "distortions_rational": (
        _edit("cam_0", "distortions", "[0.1, 0.2, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0]"),
        "[cam_0] key 'distortions' has non-zero",
    ),
    "size_shape": (_edit("cam_0", "size", "[640]"), "[cam_0] key 'size' must be [width, height]"),
    "size_not_whole": (_edit("cam_0", "size", "[640.5, 480]"), "[cam_0] key 'size' must be whole pixels"),
    "size_huge": (_edit("cam_0", "size", "[1e40, 480]"), "[cam_0] key 'size' is implausibly large"),
    "size_zero": (_edit("cam_0", "size", "[0, 480]"), "[cam_0] key 'size' must be positive"),
    "size_negative": (_edit("cam_2", "size", "[640, -480]"), "[cam_2] key 'size' must be positive"),
    "focal_zero": (
        _edit("cam_1", "matrix", "[[0.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]]"),
        "[cam_1] key 'matrix' must have positive focal",
    ),
    "focal_negative": (
        _edit("cam_1", "matrix", "[[1000.0, 0.0, 639.5], [0.0, -1000.0, 359.5], [0.0, 0.0, 1.0]]"),
        "[cam_1] key 'matrix' must have positive focal",
    ),
    "nan": (_edit("cam_0", "translation", "[0.0, nan, 2.5]"), "[cam_0] key 'translation' has a non-finite"),
    "inf": (
        _edit("cam_2", "distortions", "[inf, 0.0, 0.0, 0.0, 0.0]"),
        "[cam_2] key 'distortions' has a non-finite",
    ),
    "string_value": (
        _edit("cam_0", "rotation", '[0.0, "x", 0.0]'),
        "[cam_0] key 'rotation' must hold numbers",
    ),
    "bool_value": (
        _edit("cam_0", "translation", "[0.0, true, 0.0]"),
        "[cam_0] key 'translation' must hold numbers",
    ),
    "not_array": (_edit("cam_0", "size", "640"), "[cam_0] key 'size' must be an array"),
    "duplicate_names": (
        _edit("cam_2", "name", '"front"'),
        "[cam_2] key 'name' 'front' duplicates the name of [cam_0]",
    ),
    "bad_name": (_edit("cam_1", "name", '"../evil"'), "[cam_1] key 'name' '../evil' cannot name a folder"),
    "empty_name": (_edit("cam_1", "name", '""'), "[cam_1] key 'name' must be a non-empty string"),
    "fisheye": (_edit("cam_1", "fisheye", "true"), "[cam_1] key 'fisheye' is true: fisheye"),
    "fisheye_type": (_edit("cam_1", "fisheye", '"no"'), "[cam_1] key 'fisheye' must be true or false"),
}


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_calibration_errors(tmp_path, case):
    text, expected = ERROR_CASES[case]
    p = tmp_path / "calibration.toml"
    p.write_text(text)
    with pytest.raises(CalibrationError) as info:
        load_calibration(p)
    msg = str(info.value)
    assert isinstance(info.value, TorchtrackError)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: "), msg
    assert expected in msg, msg


def test_calibration_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(CalibrationError, match="file not found") as info:
        load_calibration(p)
    assert str(info.value).startswith(str(p))
