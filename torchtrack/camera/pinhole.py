"""Calibrated pinhole cameras with OpenCV (Brown-Conrady) lens distortion, batched over a rig.

Conventions (docs/session-format.md): the camera frame is OpenCV's (x right, y down, z forward),
``x_cam = R x_world + t``, pixel ``(0, 0)`` is the *centre* of the top-left pixel, so an image of
``(w, h)`` pixels covers ``[-0.5, w - 0.5) x [-0.5, h - 0.5)``.

The projection of a camera-frame point ``(x, y, z)`` is

    a, b = x / z, y / z                                   (normalised image plane)
    s = a^2 + b^2,  f = 1 + k1 s + k2 s^2 + k3 s^3
    a_d = a f + 2 p1 a b + p2 (s + 2 a^2)
    b_d = b f + p1 (s + 2 b^2) + 2 p2 a b
    u = fx a_d + skew b_d + cx,   v = fy b_d + cy

and its derivative with respect to ``(x, y, z)`` is the paper's matrix ``H`` (section 2), extended
by the distortion: with zero distortion and ``fx = fy = f`` it is
``[[f/z, 0, -x f/z^2], [0, f/z, -y f/z^2]]``.

Two guards keep every output finite:

* the depth is clamped at :func:`min_depth` (points behind the camera get a finite but meaningless
  pixel and are flagged invalid);
* the radial factor ``f`` is evaluated at ``min(s, r2_limit)``, where ``r2_limit`` is the first
  radius at which the radial map ``r -> r f(r^2)`` stops increasing (or :data:`RADIUS2_CAP`). Inside
  that radius the model is OpenCV's exactly; beyond it the map continues linearly, so points far
  outside the field of view never fold back into the image. Points beyond it are flagged invalid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

__all__ = [
    "RADIUS2_CAP",
    "Cameras",
    "distort_normalized",
    "distortion_jacobian",
    "matrix_to_rodrigues",
    "min_depth",
    "radial_limit",
    "rodrigues_to_matrix",
    "undistort_normalized",
]

#: Largest squared normalised radius (``tan^2`` of the off-axis angle, here about 89.4 degrees) at
#: which the radial polynomial is evaluated; keeps float32 finite for any input.
RADIUS2_CAP: float = 1.0e4


def min_depth(dtype: torch.dtype) -> float:
    """Smallest depth (metres) a projection divides by: ``sqrt(eps)`` of ``dtype``.

    Example:
        >>> min_depth(torch.float64) < 1e-7 < min_depth(torch.float32)
        True
    """
    return float(torch.finfo(dtype).eps) ** 0.5


# ----------------------------------------------------------------------------------------------
# Rotations (Rodrigues vectors).
# kornia's conversions are accurate to ~1e-15 in float64 from 0 to pi (they go through a unit
# quaternion), including rotations by exactly pi; the tests check this.


def rodrigues_to_matrix(rvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from Rodrigues (axis-angle) vectors.

    Args:
        rvec: (*, 3) axis times angle in radians.

    Returns:
        R: (*, 3, 3) rotation matrices.

    Example:
        >>> rodrigues_to_matrix(torch.zeros(3, dtype=torch.float64)).diagonal().tolist()
        [1.0, 1.0, 1.0]
    """
    shape = rvec.shape[:-1]
    return axis_angle_to_rotation_matrix(rvec.reshape(-1, 3)).reshape(*shape, 3, 3)


def matrix_to_rodrigues(R: torch.Tensor) -> torch.Tensor:
    """Rodrigues vectors (angle in ``[0, pi]``) of rotation matrices.

    Args:
        R: (*, 3, 3) rotation matrices.

    Returns:
        rvec: (*, 3).
    """
    shape = R.shape[:-2]
    return rotation_matrix_to_axis_angle(R.reshape(-1, 3, 3).contiguous()).reshape(*shape, 3)


# ----------------------------------------------------------------------------------------------
# Lens distortion on the normalised image plane.


def radial_limit(dist: torch.Tensor) -> torch.Tensor:
    """Squared normalised radius up to which the radial map ``r -> r (1 + k1 r^2 + k2 r^4 + k3 r^6)``
    increases: the first positive root of ``1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3``, capped at
    :data:`RADIUS2_CAP`. Computed on the CPU (it is a per-camera constant, not differentiated).

    Args:
        dist: (C, 5) OpenCV ``k1 k2 p1 p2 k3``.

    Returns:
        r2_limit: (C,) in ``dist``'s dtype and device.
    """
    d = dist.detach().to("cpu", torch.float64).numpy().reshape(-1, 5)
    out = []
    for k1, k2, _, _, k3 in d:
        coeffs = np.array([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0])
        nz = np.flatnonzero(coeffs != 0.0)
        coeffs = coeffs[nz[0] :]
        limit = RADIUS2_CAP
        if len(coeffs) > 1:
            roots = np.roots(coeffs)
            real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots.real))].real
            real = real[real > 0.0]
            if len(real):
                limit = min(limit, float(real.min()))
        out.append(limit)
    return torch.tensor(out, dtype=dist.dtype, device=dist.device)


def _distort(a, b, dist, r2_limit, jacobian: bool = False):
    """Core of :func:`distort_normalized` on broadcastable components; optionally with the
    symmetric 2x2 Jacobian ``[[dxa, dxb], [dxb, dyb]]``."""
    k1, k2, p1, p2, k3 = dist.unbind(-1)
    s = a * a + b * b
    sc = s if r2_limit is None else torch.minimum(s, r2_limit)
    f = 1.0 + sc * (k1 + sc * (k2 + sc * k3))
    ab = a * b
    xd = a * f + 2.0 * p1 * ab + p2 * (s + 2.0 * a * a)
    yd = b * f + p1 * (s + 2.0 * b * b) + 2.0 * p2 * ab
    if not jacobian:
        return xd, yd
    fp = k1 + sc * (2.0 * k2 + 3.0 * k3 * sc)
    if r2_limit is not None:
        fp = torch.where(s < r2_limit, fp, torch.zeros_like(fp))
    dxa = f + 2.0 * a * a * fp + 2.0 * p1 * b + 6.0 * p2 * a
    dxb = 2.0 * ab * fp + 2.0 * p1 * a + 2.0 * p2 * b
    dyb = f + 2.0 * b * b * fp + 6.0 * p1 * b + 2.0 * p2 * a
    return xd, yd, dxa, dxb, dyb


def distort_normalized(
    xy: torch.Tensor, dist: torch.Tensor, r2_limit: torch.Tensor | None = None
) -> torch.Tensor:
    """Apply OpenCV distortion on the normalised image plane (``z = 1``).

    Args:
        xy: (*, 2) ideal normalised coordinates ``(x/z, y/z)``.
        dist: (*, 5) ``k1 k2 p1 p2 k3``, broadcastable against ``xy``.
        r2_limit: (*,) optional squared radius at which the radial factor is frozen
            (see :func:`radial_limit`); ``None`` evaluates the polynomial everywhere.

    Returns:
        xy_d: (*, 2) distorted normalised coordinates.

    Example:
        >>> xy = torch.tensor([[0.1, -0.2]], dtype=torch.float64)
        >>> torch.equal(distort_normalized(xy, torch.zeros(5, dtype=torch.float64)), xy)
        True
    """
    xd, yd = _distort(xy[..., 0], xy[..., 1], dist, r2_limit)
    return torch.stack([xd, yd], dim=-1)


def distortion_jacobian(
    xy: torch.Tensor, dist: torch.Tensor, r2_limit: torch.Tensor | None = None
) -> torch.Tensor:
    """Jacobian of :func:`distort_normalized` with respect to ``xy``.

    Args:
        xy: (*, 2) ideal normalised coordinates.
        dist: (*, 5) ``k1 k2 p1 p2 k3``.
        r2_limit: (*,) optional, as in :func:`distort_normalized`.

    Returns:
        D: (*, 2, 2) with ``D[..., i, j] = d xy_d[i] / d xy[j]`` (symmetric).
    """
    _, _, dxa, dxb, dyb = _distort(xy[..., 0], xy[..., 1], dist, r2_limit, jacobian=True)
    return torch.stack([torch.stack([dxa, dxb], -1), torch.stack([dxb, dyb], -1)], -2)


def _undistort(xd, yd, dist, r2_limit, max_iters: int, tol: float | None):
    """Newton's method for ``distort(a, b) = (xd, yd)`` on broadcastable components.
    Returns ``(a, b, residual)`` with the residual in normalised units. Stops early once every
    residual is below ``tol`` (default: 8 ulp of ``1 + |xd| + |yd|``, i.e. rounding level)."""
    if tol is None:
        tol = 8.0 * float(torch.finfo(xd.dtype).eps) * (1.0 + xd.abs() + yd.abs())
    a, b = xd, yd
    tiny = torch.finfo(xd.dtype).tiny ** 0.5
    res = None
    for it in range(max_iters + 1):
        fx, fy, dxa, dxb, dyb = _distort(a, b, dist, r2_limit, jacobian=True)
        ex, ey = fx - xd, fy - yd
        res = torch.maximum(ex.abs(), ey.abs())
        if it == max_iters or (res.numel() == 0 or bool((res <= tol).all())):
            break
        det = dxa * dyb - dxb * dxb
        det = torch.where(det.abs() < tiny, torch.full_like(det, tiny), det)
        a = a - (dyb * ex - dxb * ey) / det
        b = b - (dxa * ey - dxb * ex) / det
    return a, b, res


def undistort_normalized(
    xy_d: torch.Tensor,
    dist: torch.Tensor,
    r2_limit: torch.Tensor | None = None,
    *,
    max_iters: int = 20,
    tol: float | None = None,
) -> torch.Tensor:
    """Invert :func:`distort_normalized` by Newton's method with the analytic Jacobian.

    Args:
        xy_d: (*, 2) distorted normalised coordinates.
        dist: (*, 5) ``k1 k2 p1 p2 k3``.
        r2_limit: (*,) optional, as in :func:`distort_normalized`.
        max_iters: Newton iterations at most (it stops early once every residual is below ``tol``).
        tol: residual in normalised units; default rounding level (8 ulp of ``1 + |x_d| + |y_d|``).

    Returns:
        xy: (*, 2) ideal normalised coordinates.
    """
    a, b, _ = _undistort(xy_d[..., 0], xy_d[..., 1], dist, r2_limit, max_iters, tol)
    return torch.stack([a, b], dim=-1)


# ----------------------------------------------------------------------------------------------
# Helpers for shapes.


def _check_points(x: torch.Tensor, name: str, core: int, last: int) -> None:
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    if x.dim() < core or x.shape[-1] != last:
        dims = "C, N" if core == 3 else "N"
        raise ValueError(f"{name} must have shape (*, {dims}, {last}), got {tuple(x.shape)}")


def _flatten(x: torch.Tensor, core: int) -> tuple[torch.Tensor, torch.Size]:
    """Flatten the leading dims of ``x`` beyond its ``core`` trailing ones into one."""
    batch = x.shape[: x.dim() - core]
    return x.reshape(-1, *x.shape[x.dim() - core :]), batch


def _as_float(x, dtype, device) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype, device=device)


# ----------------------------------------------------------------------------------------------


class Cameras:
    """A calibrated rig of ``C`` pinhole cameras with OpenCV distortion, as batched tensors.

    The rotation is stored as Rodrigues vectors ``rvec`` (the calibration file's form) and ``R`` is
    always ``rodrigues_to_matrix(rvec)``, so a rig written to a calibration file and read back is
    bitwise the same. All floating tensors share one dtype and device (see :meth:`to`).

    Args:
        names: C camera names, unique.
        K: (C, 3, 3) intrinsics ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``, pixels.
        dist: (C, 5) OpenCV ``k1 k2 p1 p2 k3`` (``None``: no distortion).
        R: (C, 3, 3) world -> camera rotations (or ``None`` when ``rvec`` is given); re-derived from
            its Rodrigues vector, i.e. orthonormalised to rounding.
        t: (C, 3) world -> camera translations, ``x_cam = R x_world + t``, metres.
        sizes: (C, 2) image ``(width, height)`` in pixels (stored as int64).
        rvec: (C, 3) Rodrigues vectors, alternative to ``R``.
        dtype, device: of the floating tensors; default those of ``K`` if it is a floating tensor,
            else float64 on the CPU.

    Attributes:
        names: tuple of C names. K: (C, 3, 3). dist: (C, 5). rvec: (C, 3). R: (C, 3, 3). t: (C, 3).
        sizes: (C, 2) int64. r2_limit: (C,) validity radius of the distortion model
        (:func:`radial_limit`).

    Example:
        >>> cams = Cameras.look_at(["a"], torch.tensor([[3.0, 0, 1]]), torch.tensor([[0.0, 0, 1]]))
        >>> uv = cams.project(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
        >>> uv.round(decimals=9).tolist()
        [[[319.5, 239.5]]]
    """

    def __init__(
        self,
        names: Sequence[str],
        K,
        dist=None,
        R=None,
        t=None,
        sizes=None,
        *,
        rvec=None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if dtype is None:
            dtype = K.dtype if torch.is_tensor(K) and K.is_floating_point() else torch.float64
        if device is None:
            device = K.device if torch.is_tensor(K) else torch.device("cpu")
        names = tuple(str(n) for n in names)
        C = len(names)
        if len(set(names)) != C:
            raise ValueError(f"camera names must be unique, got {names}")
        K = _as_float(K, dtype, device)
        if K.shape != (C, 3, 3):
            raise ValueError(f"K must have shape ({C}, 3, 3), got {tuple(K.shape)}")
        dist = torch.zeros(C, 5) if dist is None else dist
        dist = _as_float(dist, dtype, device)
        if dist.shape != (C, 5):
            raise ValueError(f"dist must have shape ({C}, 5), got {tuple(dist.shape)}")
        if (R is None) == (rvec is None):
            raise ValueError("give exactly one of R and rvec")
        if rvec is None:
            R = _as_float(R, dtype, device)
            if R.shape != (C, 3, 3):
                raise ValueError(f"R must have shape ({C}, 3, 3), got {tuple(R.shape)}")
            rvec = matrix_to_rodrigues(R)
        rvec = _as_float(rvec, dtype, device)
        if rvec.shape != (C, 3):
            raise ValueError(f"rvec must have shape ({C}, 3), got {tuple(rvec.shape)}")
        if t is None:
            raise ValueError("t is required")
        t = _as_float(t, dtype, device)
        if t.shape != (C, 3):
            raise ValueError(f"t must have shape ({C}, 3), got {tuple(t.shape)}")
        if sizes is None:
            raise ValueError("sizes is required")
        sizes = torch.as_tensor(sizes, device=device)
        if sizes.shape != (C, 2):
            raise ValueError(f"sizes must have shape ({C}, 2), got {tuple(sizes.shape)}")
        if sizes.is_floating_point() and not torch.equal(sizes, sizes.round()):
            raise ValueError("sizes must be whole pixels")
        sizes = sizes.to(torch.int64).contiguous()
        if C and bool((sizes <= 0).any()):
            raise ValueError("sizes must be positive")
        self._set(names, K, dist, rvec, rodrigues_to_matrix(rvec), t, sizes, radial_limit(dist))

    def _set(self, names, K, dist, rvec, R, t, sizes, r2_limit) -> None:
        self._names, self._K, self._dist, self._rvec, self._R = names, K, dist, rvec, R
        self._t, self._sizes, self._r2_limit = t, sizes, r2_limit
        # decided once here (not per call: no device sync on the hot path)
        self._distortion_free = not bool((dist != 0).any()) if dist.numel() else True

    @property
    def distortion_free(self) -> bool:
        """True when every distortion coefficient is zero (projection skips the distortion model)."""
        return self._distortion_free

    @classmethod
    def _from_parts(cls, names, K, dist, rvec, R, t, sizes, r2_limit) -> Cameras:
        obj = cls.__new__(cls)
        obj._set(tuple(names), K, dist, rvec, R, t, sizes, r2_limit)
        return obj

    # -- fields ---------------------------------------------------------------------------------
    names = property(lambda self: self._names, doc="tuple of C camera names")
    K = property(lambda self: self._K, doc="(C, 3, 3) intrinsics")
    dist = property(lambda self: self._dist, doc="(C, 5) k1 k2 p1 p2 k3")
    rvec = property(lambda self: self._rvec, doc="(C, 3) Rodrigues vectors, world -> camera")
    R = property(lambda self: self._R, doc="(C, 3, 3) world -> camera rotations")
    t = property(lambda self: self._t, doc="(C, 3) world -> camera translations")
    sizes = property(lambda self: self._sizes, doc="(C, 2) int64 (width, height)")
    r2_limit = property(lambda self: self._r2_limit, doc="(C,) validity radius^2 of the distortion model")

    @property
    def dtype(self) -> torch.dtype:
        return self._K.dtype

    @property
    def device(self) -> torch.device:
        return self._K.device

    def __len__(self) -> int:
        return len(self._names)

    def __repr__(self) -> str:
        return f"Cameras(names={list(self._names)}, dtype={self.dtype}, device={self.device})"

    def index(self, name: str) -> int:
        """Position of the camera called ``name`` (``KeyError`` if none)."""
        try:
            return self._names.index(name)
        except ValueError:
            raise KeyError(f"no camera named {name!r}; cameras are {list(self._names)}") from None

    @property
    def centres(self) -> torch.Tensor:
        """(C, 3) camera centres in the world frame, ``-R^T t``."""
        return -torch.einsum("cji,cj->ci", self._R, self._t)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Cameras:
        """A copy with every tensor on ``device`` and every floating tensor in ``dtype``."""
        dev = self.device if device is None else torch.device(device)
        dt = self.dtype if dtype is None else dtype
        if not dt.is_floating_point:
            raise TypeError(f"dtype must be floating-point, got {dt}")
        f = [x.to(device=dev, dtype=dt) for x in (self._K, self._dist, self._rvec, self._R, self._t)]
        return Cameras._from_parts(
            self._names, *f[:4], f[4], self._sizes.to(dev), self._r2_limit.to(device=dev, dtype=dt)
        )

    def subset(self, indices) -> Cameras:
        """The cameras at ``indices``: ints, names, a slice, or a boolean mask over the C cameras."""
        C = len(self)
        if isinstance(indices, slice):
            idx = list(range(C))[indices]
        elif isinstance(indices, (int, str)):
            idx = [indices]
        elif torch.is_tensor(indices) and indices.dtype == torch.bool:
            if indices.shape != (C,):
                raise ValueError(f"a boolean mask must have shape ({C},), got {tuple(indices.shape)}")
            idx = indices.nonzero().flatten().tolist()
        else:
            idx = list(indices.tolist() if torch.is_tensor(indices) else indices)
        out = []
        for i in idx:
            if isinstance(i, str):
                i = self.index(i)
            i = int(i)
            if not -C <= i < C:
                raise IndexError(f"camera index {i} out of range for {C} cameras")
            out.append(i % C)
        if len(set(out)) != len(out):
            raise ValueError(f"repeated cameras in {idx}")
        ix = torch.tensor(out, dtype=torch.long, device=self.device)
        return Cameras._from_parts(
            [self._names[i] for i in out],
            *(x.index_select(0, ix) for x in (self._K, self._dist, self._rvec, self._R, self._t)),
            self._sizes.index_select(0, ix),
            self._r2_limit.index_select(0, ix),
        )

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def look_at(
        cls,
        names: Sequence[str],
        eyes,
        targets,
        up=(0.0, 0.0, 1.0),
        size=(640, 480),
        focal=800.0,
        principal=None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> Cameras:
        """Undistorted cameras at ``eyes`` looking at ``targets``, image "up" towards ``up``.

        When ``up`` is parallel to a viewing direction (a camera looking straight down at the
        floor, say) that camera uses the world axis least aligned with its view instead
        (the first such of x, y, z): a top camera over z-up uses +x, so image up is world +x.

        Args:
            names: C camera names.
            eyes: (C, 3) camera centres, world frame.
            targets: (C, 3) points each camera looks at (they project to the principal point).
            up: (3,) or (C, 3) world direction that appears upwards in the images.
            size: ``(width, height)`` or (C, 2).
            focal: focal length in pixels: a number, ``(fx, fy)``, or (C,) / (C, 2).
            principal: ``(cx, cy)`` or (C, 2); default the image centre ``((w - 1)/2, (h - 1)/2)``.

        Returns:
            Cameras with zero distortion.
        """
        names = list(names)
        C = len(names)
        eyes = _as_float(eyes, dtype, device).reshape(C, 3)
        targets = _as_float(targets, dtype, device).reshape(C, 3)
        up = _as_float(up, dtype, device).expand(C, 3).contiguous()
        sizes = torch.as_tensor(size, device=eyes.device).expand(C, 2)
        focal = _as_float(focal, dtype, device)
        focal = focal.reshape(C, 1).expand(C, 2) if focal.numel() == C and C != 2 else focal.expand(C, 2)
        if principal is None:
            principal = (sizes.to(dtype) - 1.0) / 2.0
        principal = _as_float(principal, dtype, device).expand(C, 2)

        z = targets - eyes
        dist_ = z.norm(dim=-1, keepdim=True)
        if C and bool((dist_ <= 0).any()):
            raise ValueError("every eye must differ from its target")
        z = z / dist_
        upn = up / up.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
        parallel = torch.linalg.cross(z, upn).norm(dim=-1) < 1e-6
        if bool(parallel.any()):
            axis = z.abs().argmin(dim=-1)
            alt = torch.eye(3, dtype=dtype, device=eyes.device)[axis]
            upn = torch.where(parallel[:, None], alt, upn)
        x = torch.linalg.cross(z, upn)
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.linalg.cross(z, x)
        R = torch.stack([x, y, z], dim=-2)
        t = -torch.einsum("cij,cj->ci", R, eyes)
        K = torch.zeros(C, 3, 3, dtype=dtype, device=eyes.device)
        K[:, 0, 0], K[:, 1, 1] = focal[:, 0], focal[:, 1]
        K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = principal[:, 0], principal[:, 1], 1.0
        return cls(names, K, None, R, t, sizes)

    # -- geometry -------------------------------------------------------------------------------
    def _params(self, like: torch.Tensor):
        """Camera parameters in ``like``'s dtype and device, shaped to broadcast over (B, C, N)."""
        K = self._K.to(like)
        v = lambda x: x.view(1, -1, 1)  # noqa: E731
        return dict(
            fx=v(K[:, 0, 0]), fy=v(K[:, 1, 1]), skew=v(K[:, 0, 1]), cx=v(K[:, 0, 2]), cy=v(K[:, 1, 2]),
            dist=self._dist.to(like).view(1, -1, 1, 5), r2=v(self._r2_limit.to(like)),
        )  # fmt: skip

    def world_to_camera(self, X: torch.Tensor) -> torch.Tensor:
        """World points in every camera's frame.

        Args:
            X: (*, N, 3) world points.

        Returns:
            Xc: (*, C, N, 3) with ``Xc[..., c, n, :] = R[c] X[..., n, :] + t[c]``.
        """
        _check_points(X, "X", 2, 3)
        Xf, batch = _flatten(X, 2)
        Xc = torch.einsum("cij,bnj->bcni", self._R.to(Xf), Xf) + self._t.to(Xf)[None, :, None, :]
        return Xc.reshape(*batch, *Xc.shape[1:])

    def _check_cam_points(self, x: torch.Tensor, name: str, last: int) -> None:
        _check_points(x, name, 3, last)
        if x.shape[-3] != len(self):
            raise ValueError(f"{name} must have shape (*, C={len(self)}, N, {last}), got {tuple(x.shape)}")

    def valid_camera_points(self, Xc: torch.Tensor) -> torch.Tensor:
        """Which camera-frame points the model images: in front (``z > min_depth``) and inside the
        distortion model's validity radius.

        Args:
            Xc: (*, C, N, 3) camera-frame points.

        Returns:
            valid: (*, C, N) bool.
        """
        self._check_cam_points(Xc, "Xc", 3)
        Xf, batch = _flatten(Xc, 3)
        z = Xf[..., 2]
        eps = min_depth(Xf.dtype)
        zc = z.clamp(min=eps)
        s = (Xf[..., 0] / zc) ** 2 + (Xf[..., 1] / zc) ** 2
        valid = (z > eps) & (s < self._params(Xf)["r2"])
        return valid.reshape(*batch, *valid.shape[1:])

    def project_camera_points(self, Xc: torch.Tensor, *, return_valid: bool = False):
        """Pixels of camera-frame points, with distortion.

        Args:
            Xc: (*, C, N, 3) points in each camera's frame.
            return_valid: also return the mask of :meth:`valid_camera_points`.

        Returns:
            uv: (*, C, N, 2) pixels (finite for every finite input); and ``valid: (*, C, N)`` bool if
            asked.
        """
        self._check_cam_points(Xc, "Xc", 3)
        Xf, batch = _flatten(Xc, 3)
        p = self._params(Xf)
        x, y, z = Xf.unbind(-1)
        zc = z.clamp(min=min_depth(Xf.dtype))
        if self._distortion_free:
            xd, yd = x / zc, y / zc
        else:
            xd, yd = _distort(x / zc, y / zc, p["dist"], p["r2"])
        uv = torch.stack([p["fx"] * xd + p["skew"] * yd + p["cx"], p["fy"] * yd + p["cy"]], dim=-1)
        uv = uv.reshape(*batch, *uv.shape[1:])
        return (uv, self.valid_camera_points(Xc)) if return_valid else uv

    def project(self, X: torch.Tensor, *, return_depth: bool = False, return_valid: bool = False):
        """Pixels of world points in every camera, with distortion.

        Args:
            X: (*, N, 3) world points.
            return_depth: also return the depths ``z`` in each camera frame, (*, C, N).
            return_valid: also return the validity mask (*, C, N) of :meth:`valid_camera_points`;
                a point behind a camera gets a finite, meaningless pixel and ``False`` here.

        Returns:
            uv: (*, C, N, 2); followed by ``depth`` and then ``valid`` when asked.

        Example:
            >>> cams = Cameras.look_at(["a"], [[0.0, -3.0, 1.0]], [[0.0, 0.0, 1.0]])
            >>> X = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
            >>> uv, depth = cams.project(X, return_depth=True)
            >>> uv.round(decimals=9).tolist(), depth.round(decimals=9).tolist()
            ([[[319.5, 239.5]]], [[3.0]])
        """
        Xc = self.world_to_camera(X)
        uv = self.project_camera_points(Xc)
        out = (uv,)
        if return_depth:
            out += (Xc[..., 2],)
        if return_valid:
            out += (self.valid_camera_points(Xc),)
        return out if len(out) > 1 else uv

    def project_posed(self, T: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels of points fixed in moving frames: ``points`` (M, 3) in each frame ``T`` (N, 4, 4), seen
        by every camera, as :meth:`project` of the posed points with ``return_valid``.

        Without distortion the pose, the extrinsics and the intrinsics fold into one (3, 4) matrix
        per frame and camera, and the M points take one matrix product instead of a chain of
        elementwise passes over (N, C, M) tensors: what a pose search, scoring hundreds of poses of a
        part's thousands of surface samples, spends its time on.

        Returns:
            uv: (N, C, M, 2) and valid: (N, C, M).
        """
        if not self._distortion_free:
            X = torch.einsum("nij,mj->nmi", T[:, :3, :3], points) + T[:, None, :3, 3]
            return self.project(X, return_valid=True)
        Rt = torch.cat([self.R.to(T), self.t.to(T).unsqueeze(-1)], -1)  # (C, 3, 4)
        A = torch.einsum("cij,cjk,nkl->ncil", self.K.to(T), Rt, T)  # (N, C, 3, 4); K's last row is (0, 0, 1)
        h = A[..., :3] @ points.to(T).T + A[..., 3:]  # (N, C, 3, M): (z u, z v, z)
        z = h[:, :, 2]
        eps = min_depth(T.dtype)
        zc = z.clamp(min=eps)
        return torch.stack([h[:, :, 0] / zc, h[:, :, 1] / zc], -1), z > eps

    def projection_jacobian(self, Xc: torch.Tensor) -> torch.Tensor:
        """Analytic ``d uv / d Xc``: the paper's ``H`` including distortion.

        Consistent with :meth:`project_camera_points` everywhere, its guards included (zero
        derivative in ``z`` below :func:`min_depth`, frozen radial factor beyond ``r2_limit``).

        Args:
            Xc: (*, C, N, 3) camera-frame points.

        Returns:
            H: (*, C, N, 2, 3).
        """
        self._check_cam_points(Xc, "Xc", 3)
        Xf, batch = _flatten(Xc, 3)
        p = self._params(Xf)
        x, y, z = Xf.unbind(-1)
        eps = min_depth(Xf.dtype)
        zc = z.clamp(min=eps)
        a, b = x / zc, y / zc
        if self._distortion_free:
            dxa, dxb, dyb = torch.ones_like(a), torch.zeros_like(a), torch.ones_like(a)
        else:
            _, _, dxa, dxb, dyb = _distort(a, b, p["dist"], p["r2"], jacobian=True)
        fx, fy, sk = p["fx"], p["fy"], p["skew"]
        m00, m01 = fx * dxa + sk * dxb, fx * dxb + sk * dyb
        m10, m11 = fy * dxb, fy * dyb
        inv = 1.0 / zc
        front = (z >= eps).to(Xf.dtype)
        row0 = torch.stack([m00 * inv, m01 * inv, -(m00 * a + m01 * b) * inv * front], dim=-1)
        row1 = torch.stack([m10 * inv, m11 * inv, -(m10 * a + m11 * b) * inv * front], dim=-1)
        H = torch.stack([row0, row1], dim=-2)
        return H.reshape(*batch, *H.shape[1:])

    def world_projection_jacobian(self, X: torch.Tensor) -> torch.Tensor:
        """``d uv / d X`` for world points: ``H R``.

        Args:
            X: (*, N, 3) world points.

        Returns:
            J: (*, C, N, 2, 3).
        """
        H = self.projection_jacobian(self.world_to_camera(X))
        return torch.einsum("...cnij,cjk->...cnik", H, self._R.to(H))

    def undistort_pixels(self, uv: torch.Tensor, *, max_iters: int = 20, return_residual: bool = False):
        """Pixels an ideal (distortion-free) camera with the same ``K`` would see.

        Args:
            uv: (*, C, N, 2) measured pixels.
            max_iters: Newton iterations at most.
            return_residual: also return the remaining reprojection error, pixels, (*, C, N).

        Returns:
            uv_ideal: (*, C, N, 2); and ``residual`` when asked.
        """
        ab, res = self._undistort_normalized(uv, max_iters)
        Xf, batch = _flatten(ab, 3)
        p = self._params(Xf)
        a, b = Xf.unbind(-1)
        out = torch.stack([p["fx"] * a + p["skew"] * b + p["cx"], p["fy"] * b + p["cy"]], dim=-1)
        out = out.reshape(*batch, *out.shape[1:])
        return (out, res) if return_residual else out

    def _undistort_normalized(self, uv: torch.Tensor, max_iters: int):
        self._check_cam_points(uv, "uv", 2)
        uf, batch = _flatten(uv, 3)
        p = self._params(uf)
        yd = (uf[..., 1] - p["cy"]) / p["fy"]
        xd = (uf[..., 0] - p["cx"] - p["skew"] * yd) / p["fx"]
        a, b, res = _undistort(xd, yd, p["dist"], p["r2"], max_iters, None)
        res_px = res * torch.maximum(p["fx"], p["fy"])
        ab = torch.stack([a, b], dim=-1)
        return ab.reshape(*batch, *ab.shape[1:]), res_px.reshape(*batch, *res_px.shape[1:])

    def normalized_rays_camera(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit directions, in each camera's frame, of the rays through measured pixels.

        Args:
            uv: (*, C, N, 2) pixels (with distortion).

        Returns:
            d: (*, C, N, 3) unit vectors with ``d_z > 0``.
        """
        ab, _ = self._undistort_normalized(uv, 20)
        d = torch.cat([ab, torch.ones_like(ab[..., :1])], dim=-1)
        return d / d.norm(dim=-1, keepdim=True)

    def rays(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit world directions of the rays through measured pixels (they start at :attr:`centres`).

        Args:
            uv: (*, C, N, 2) pixels.

        Returns:
            d: (*, C, N, 3) unit vectors in the world frame.
        """
        d = self.normalized_rays_camera(uv)
        return torch.einsum("cji,...cnj->...cni", self._R.to(d), d)

    def in_image(self, uv: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
        """Whether pixels fall on the image, ``[-0.5, w - 0.5) x [-0.5, h - 0.5)`` shrunk by ``margin``.

        Args:
            uv: (*, C, N, 2) pixels.
            margin: pixels kept clear of the border.

        Returns:
            inside: (*, C, N) bool (``False`` for NaN).
        """
        self._check_cam_points(uv, "uv", 2)
        wh = self._sizes.to(uv).view(-1, 1, 2)
        lo = -0.5 + margin
        return ((uv >= lo) & (uv < wh - 0.5 - margin)).all(dim=-1)
