"""An independent ray-casting renderer for synthetic sessions.

This renderer deliberately shares no code with the tracker's projection or soft
rasteriser: it reads the numbers of a calibration (``K``, OpenCV distortion, ``R``,
``t``) and does its own NumPy pinhole model, its own iterative undistortion of pixel
grids into rays, and casts those rays against the posed part meshes with Embree
(through trimesh). A bug in the tracker's camera model therefore shows up as a
tracking error on synthetic data instead of cancelling out.

Image formation, per camera:

1. one ray through every pixel centre (pixel ``(0, 0)`` is the centre of the top-left
   pixel) inside the subject's projected bounding box; the first hit gives the part id;
2. pixels whose 3x3 neighbourhood holds more than one id (background or part) are
   supersampled on a stratified ``S x S`` grid, so the cost stays near one ray per pixel;
3. Lambertian shading of smooth (interpolated) vertex normals under one directional key
   light plus ambient, with a per-part albedo; background samples take the camera's
   static background texture;
4. sensor noise (Gaussian, in grey levels) and 8-bit quantisation (:func:`quantize`).

Everything random is driven by explicit seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import ndimage

__all__ = [
    "PinholeCamera",
    "RenderSettings",
    "RenderOutput",
    "Renderer",
    "cameras_from_rig",
    "distort_normalized",
    "undistort_normalized",
    "background_texture",
    "quantize",
    "smooth_field",
    "deform_mesh",
    "has_embree",
]


def has_embree() -> bool:
    """Whether trimesh's Embree ray backend is importable."""
    try:
        import trimesh.ray

        return bool(trimesh.ray.has_embree)
    except Exception:  # pragma: no cover - depends on the platform
        return False


# ----------------------------------------------------------------------------- cameras


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """OpenCV's distortion of normalised image coordinates.

    Args:
        xy: (N, 2) undistorted normalised coordinates ``(X/Z, Y/Z)``.
        dist: (5,) ``k1 k2 p1 p2 k3``.

    Returns:
        (N, 2) distorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, *, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method (analytic 2x2 Jacobian).

    Args:
        xy_d: (N, 2) distorted normalised coordinates.
        dist: (5,) ``k1 k2 p1 p2 k3``.
        iterations: Newton steps; it stops early once the residual is below 1e-13.

    Returns:
        (N, 2) undistorted normalised coordinates.
    """
    xy_d = np.asarray(xy_d, dtype=np.float64)
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    if not np.any(np.asarray(dist, dtype=np.float64)):
        return xy_d.copy()
    xy = xy_d.copy()
    for _ in range(iterations):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        res = distort_normalized(xy, dist) - xy_d
        if np.max(np.abs(res)) < 1e-13:
            break
        a = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        c = b
        d = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        xy = xy - np.stack([(d * res[:, 0] - b * res[:, 1]) / det, (a * res[:, 1] - c * res[:, 0]) / det], 1)
    return xy


@dataclass(frozen=True)
class PinholeCamera:
    """One calibrated camera, as plain NumPy numbers (OpenCV conventions).

    Attributes:
        name: camera name.
        K: (3, 3) intrinsic matrix.
        dist: (5,) distortion ``k1 k2 p1 p2 k3``.
        R: (3, 3) world-to-camera rotation, ``x_cam = R x_world + t``.
        t: (3,) world-to-camera translation.
        size: ``(width, height)`` in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        """(3,) optical centre in the world frame."""
        return -self.R.T @ self.t

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera-frame points (N, 3)."""
        return np.asarray(X, dtype=np.float64) @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points with distortion.

        Args:
            X: (N, 3) world points.

        Returns:
            uv: (N, 2) pixels; depth: (N,) camera-frame z (points with depth <= 0 are invalid).
        """
        Xc = self.to_camera(X)
        z = Xc[:, 2]
        zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
        xy = distort_normalized(Xc[:, :2] / zs[:, None], self.dist)
        K = self.K
        u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
        v = K[1, 1] * xy[:, 1] + K[1, 2]
        return np.stack([u, v], axis=1), z

    def pixel_directions(self, uv: np.ndarray) -> np.ndarray:
        """Unit world-frame ray directions through pixels (distortion removed).

        Args:
            uv: (N, 2) pixel coordinates.

        Returns:
            (N, 3) unit directions from :attr:`centre`.
        """
        K = self.K
        uv = np.asarray(uv, dtype=np.float64)
        y = (uv[:, 1] - K[1, 2]) / K[1, 1]
        x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        xy = undistort_normalized(np.stack([x, y], 1), self.dist)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ self.R  # R^T d_cam
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def cameras_from_rig(cams) -> list[PinholeCamera]:
    """Read the numbers of a ``torchtrack.camera.Cameras`` (or any object with ``names``,
    ``K (C,3,3)``, ``dist (C,5)``, ``R (C,3,3)``, ``t (C,3)``, ``sizes (C,2)``) into NumPy
    cameras. Only the numbers are read: no projection code is shared."""
    K, dist, R, t, sizes = (_np(getattr(cams, a)) for a in ("K", "dist", "R", "t", "sizes"))
    out = []
    for i, name in enumerate(cams.names):
        d = np.zeros(5)
        d[: min(5, dist.shape[-1])] = dist[i, :5]
        out.append(
            PinholeCamera(
                str(name),
                K[i].copy(),
                d,
                R[i].copy(),
                t[i].copy(),
                (int(round(sizes[i, 0])), int(round(sizes[i, 1]))),
            )
        )
    return out


# ---------------------------------------------------------------------- backgrounds


def _upsampled_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Unit-variance smooth noise with correlation length ~``cell`` pixels."""
    h, w = shape
    gh, gw = int(np.ceil(h / cell)) + 4, int(np.ceil(w / cell)) + 4
    g = rng.standard_normal((gh, gw))
    ys = 1.5 + np.arange(h) / cell
    xs = 1.5 + np.arange(w) / cell
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    f = ndimage.map_coordinates(g, [yy, xx], order=3, mode="nearest")
    return (f - f.mean()) / (f.std() + 1e-12)


def background_texture(size: tuple[int, int], seed: int) -> np.ndarray:
    """A static, procedural, dark-grey studio backdrop.

    Smooth multi-scale noise, a vertical illumination gradient, a few soft-edged panels and
    thin straight lines (like wall joints and furniture edges), seeded and resolution-aware
    (features scale with the image width).

    Args:
        size: ``(width, height)``.
        seed: random seed.

    Returns:
        (H, W) float64 intensities in [0, 1], mean close to 0.25, at most 0.40: a studio backdrop darker
        than the subject's shadowed side (the paper's setting: a controlled static background).
    """
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 0.25)
    for frac, amp in ((0.25, 0.06), (0.1, 0.04), (0.04, 0.025), (0.015, 0.015)):
        img += amp * _upsampled_noise(rng, (h, w), max(2.0, frac * w))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ang = rng.uniform(0, 2 * np.pi)
    ramp = np.cos(ang) * (xx / w - 0.5) + np.sin(ang) * (yy / h - 0.5)
    img += 0.08 * ramp
    blur = max(0.6, 0.003 * w)
    for _ in range(int(rng.integers(3, 7))):  # soft panels
        x0, y0 = rng.uniform(-0.1, 0.9) * w, rng.uniform(-0.1, 0.9) * h
        pw, ph = rng.uniform(0.08, 0.4) * w, rng.uniform(0.08, 0.4) * h
        m = ((xx >= x0) & (xx < x0 + pw) & (yy >= y0) & (yy < y0 + ph)).astype(np.float64)
        img += rng.uniform(-0.07, 0.07) * ndimage.gaussian_filter(m, blur)
    for _ in range(int(rng.integers(3, 8))):  # straight lines
        th = rng.uniform(0, np.pi)
        c = rng.uniform(-0.4, 0.4) * w
        dist_line = np.abs(np.cos(th) * (xx - w / 2) + np.sin(th) * (yy - h / 2) - c)
        width = rng.uniform(0.6, 2.0) * max(1.0, w / 640)
        img += rng.uniform(-0.1, 0.1) * np.clip(1.0 - dist_line / width, 0.0, 1.0)
    return np.clip(img, 0.03, 0.40)


def quantize(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise and 8-bit quantisation.

    Args:
        img: (H, W) intensities in [0, 1].
        sigma: Gaussian noise standard deviation in grey levels (0..255 scale).
        rng: the noise generator.

    Returns:
        (H, W) uint8 image.
    """
    x = 255.0 * np.asarray(img, dtype=np.float64)
    if sigma > 0:
        x = x + rng.normal(0.0, sigma, size=x.shape)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------- shape error


#: Default wavelength of the shape-error field, metres.
SHAPE_ERROR_WAVELENGTH = 0.12


def smooth_field(
    points: np.ndarray, rng: np.random.Generator, *, wavelength: float, n_modes: int = 24
) -> np.ndarray:
    """A smooth random scalar field: a sum of random plane waves with wavelengths around
    ``wavelength`` (low frequency: a few bumps per body part).

    Args:
        points: (N, 3) positions.
        rng: generator.
        wavelength: typical wavelength in the units of ``points``.
        n_modes: number of plane waves.

    Returns:
        (N,) field values (not normalised).
    """
    d = rng.standard_normal((n_modes, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = (2 * np.pi / wavelength) * rng.uniform(0.5, 1.5, size=n_modes)
    phase = rng.uniform(0, 2 * np.pi, size=n_modes)
    amp = rng.standard_normal(n_modes)
    return np.cos(points @ (d * k[:, None]).T + phase) @ amp


def rigid_normal_basis(vertices: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(V, 6) normal displacements of the six rigid motions: a motion ``t + w x p`` moves vertex p
    along its normal n by ``n . t + (p x n) . w``."""
    return np.concatenate([normals, np.cross(vertices, normals)], axis=1)


def deform_mesh(
    mesh: trimesh.Trimesh,
    rms: float,
    rng: np.random.Generator,
    *,
    wavelength: float | None = None,
    keep_rigid: bool = False,
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Displace a mesh's vertices along their normals by a smooth random field of given RMS.

    Coincident vertices are merged first so the surface stays closed (no cracks at seams).

    By default the field's rigid component is removed (its area-weighted least-squares fit by the
    six rigid motions of the part), then the rest is scaled to the RMS. An acquired model is
    registered to the subject, so its rigid misfit is a pose offset, not a shape error; kept, a
    rigid tilt about a joint axis is exactly a constant joint offset that no tracker can tell
    apart from the pose, and the "ground truth" pose is then no longer the best pose of the model.

    Args:
        mesh: the part mesh (any frame).
        rms: root-mean-square displacement over the vertices, in mesh units (0 returns a copy).
        rng: generator.
        wavelength: field wavelength, default :data:`SHAPE_ERROR_WAVELENGTH` (12 cm: a few bumps
            per body part, like the local errors of an acquired model, rather than one tilt of a
            whole part).
        keep_rigid: keep the field's rigid component.

    Returns:
        (deformed mesh, displacement (V,) along the normals of the returned mesh's vertices).
    """
    m = trimesh.Trimesh(
        np.asarray(mesh.vertices, dtype=np.float64).copy(), np.asarray(mesh.faces).copy(), process=False
    )
    m.merge_vertices()
    v = np.asarray(m.vertices, dtype=np.float64)
    if rms <= 0 or len(v) == 0:
        return m, np.zeros(len(v))
    if wavelength is None:
        wavelength = SHAPE_ERROR_WAVELENGTH
    f = smooth_field(v, rng, wavelength=wavelength)
    n = np.asarray(m.vertex_normals, dtype=np.float64)
    if not keep_rigid:
        area = np.zeros(len(v))
        np.add.at(area, np.asarray(m.faces).ravel(), np.repeat(m.area_faces / 3.0, 3))
        w = np.sqrt(area / area.sum())[:, None]
        A = rigid_normal_basis(v - v.mean(0), n)
        coef, *_ = np.linalg.lstsq(A * w, f * w[:, 0], rcond=None)
        f = f - A @ coef
    f = f * (rms / max(float(np.sqrt(np.mean(f * f))), 1e-15))
    out = trimesh.Trimesh(v + f[:, None] * n, np.asarray(m.faces), process=False)
    return out, f


# ---------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class RenderSettings:
    """Renderer settings.

    Attributes:
        supersample: ``S``: mixed pixels get ``S x S`` stratified samples.
        ambient: ambient light term.
        diffuse: Lambertian key-light term.
        light: direction *towards* the key light (world frame, normalised internally).
        albedo: mean part albedo.
        albedo_spread: per-part albedo offsets are drawn uniformly in ``+-albedo_spread``.
        margin_px: pixels added around the projected bounding box of the subject.
    """

    supersample: int = 4
    ambient: float = 0.6
    diffuse: float = 0.4
    light: tuple[float, float, float] = (0.8, -0.45, 1.0)
    albedo: float = 0.92
    albedo_spread: float = 0.06
    margin_px: int = 3


@dataclass
class RenderOutput:
    """One rendered view (noise-free).

    Attributes:
        image: (H, W) float64 intensities in [0, 1].
        coverage: (H, W) float64 fraction of the pixel covered by the subject.
        part: (H, W) int32 part id hit by the pixel-centre ray, -1 for background.
        n_rays: number of rays cast for this view.
    """

    image: np.ndarray
    coverage: np.ndarray
    part: np.ndarray
    n_rays: int = 0


@dataclass
class _Scene:
    vertices: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    face_part: np.ndarray  # (F,)
    intersector: object = field(default=None)
    plane_n: np.ndarray | None = None
    plane_d: np.ndarray | None = None


class Renderer:
    """Ray-casting renderer for a fixed rig and fixed per-camera backgrounds.

    Args:
        cameras: the rig (:class:`PinholeCamera` list, see :func:`cameras_from_rig`).
        backgrounds: one (H, W) float background per camera, default :func:`background_texture`
            seeded with ``seed + 1000 * i``.
        settings: :class:`RenderSettings`.
        n_parts: number of part ids (for the per-part albedo).
        seed: seeds the per-part albedo and the stratified jitter.
    """

    def __init__(
        self,
        cameras: Sequence[PinholeCamera],
        *,
        backgrounds: Sequence[np.ndarray] | None = None,
        settings: RenderSettings = RenderSettings(),
        n_parts: int = 1,
        seed: int = 0,
    ) -> None:
        self.cameras = list(cameras)
        self.settings = settings
        if backgrounds is None:
            backgrounds = [
                background_texture(c.size, seed * 7919 + 1000 * i + 17) for i, c in enumerate(self.cameras)
            ]
        self.backgrounds = [np.asarray(b, dtype=np.float64) for b in backgrounds]
        for c, b in zip(self.cameras, self.backgrounds):
            if b.shape != (c.size[1], c.size[0]):
                raise ValueError(
                    f"background of camera {c.name} has shape {b.shape}, expected {c.size[::-1]}"
                )
        rng = np.random.default_rng(seed + 424242)
        self.albedo = np.clip(
            settings.albedo + rng.uniform(-1, 1, max(n_parts, 1)) * settings.albedo_spread, 0, 1
        )
        s = int(settings.supersample)
        self._sub = (np.arange(s) + 0.5) / s - 0.5  # stratum centres, jittered per pixel below
        self._seed = seed
        light = np.asarray(settings.light, dtype=np.float64)
        self._light = light / np.linalg.norm(light)
        self._dir_cache: dict[int, np.ndarray] = {}

    # -- scene
    @staticmethod
    def build_scene(
        meshes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], part_ids: Sequence[int]
    ) -> _Scene:
        """Concatenate posed part meshes into one ray-casting scene.

        Args:
            meshes: per part ``(vertices (V_i, 3), vertex_normals (V_i, 3), faces (F_i, 3))``, world frame.
            part_ids: the part id of each entry.
        """
        vs, ns, fs, ps = [], [], [], []
        off = 0
        for (v, n, f), pid in zip(meshes, part_ids):
            vs.append(np.asarray(v, dtype=np.float64))
            ns.append(np.asarray(n, dtype=np.float64))
            fs.append(np.asarray(f, dtype=np.int64) + off)
            ps.append(np.full(len(f), int(pid), dtype=np.int32))
            off += len(v)
        V, N, F, P = (np.concatenate(x) for x in (vs, ns, fs, ps))
        scene = _Scene(V, N, F, P)
        mesh = trimesh.Trimesh(V, F, process=False)
        if has_embree():
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        else:  # pragma: no cover - slow fallback
            from trimesh.ray.ray_triangle import RayMeshIntersector
        scene.intersector = RayMeshIntersector(mesh)
        tri = V[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        scene.plane_n = n
        scene.plane_d = np.einsum("fi,fi->f", n, tri[:, 0])
        return scene

    def _pixel_dirs(self, ci: int) -> np.ndarray:
        if ci not in self._dir_cache:
            cam = self.cameras[ci]
            w, h = cam.size
            vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
            self._dir_cache[ci] = cam.pixel_directions(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(h, w, 3)
        return self._dir_cache[ci]

    def _cast(self, scene: _Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays; return (part id or -1 (N,), shade (N,) with NaN for misses)."""
        n = len(dirs)
        part = np.full(n, -1, dtype=np.int32)
        shade = np.full(n, np.nan)
        if n == 0:
            return part, shade
        origins = np.broadcast_to(origin, dirs.shape)
        tri = np.asarray(scene.intersector.intersects_first(origins, dirs))
        hit = tri >= 0
        if not hit.any():
            return part, shade
        ti, d = tri[hit], dirs[hit]
        part[hit] = scene.face_part[ti]
        # exact hit point in float64 (ray-plane), then barycentric interpolation of normals
        pn = scene.plane_n[ti]
        denom = np.einsum("ni,ni->n", pn, d)
        denom = np.where(np.abs(denom) < 1e-300, 1e-300, denom)
        s = (scene.plane_d[ti] - pn @ origin) / denom
        p = origin + s[:, None] * d
        fv = scene.faces[ti]
        a, b, c = scene.vertices[fv[:, 0]], scene.vertices[fv[:, 1]], scene.vertices[fv[:, 2]]
        area2 = np.einsum("ni,ni->n", pn, pn) + 1e-300
        wa = np.einsum("ni,ni->n", np.cross(b - p, c - p), pn) / area2
        wb = np.einsum("ni,ni->n", np.cross(c - p, a - p), pn) / area2
        wc = 1.0 - wa - wb
        nrm = (
            wa[:, None] * scene.normals[fv[:, 0]]
            + wb[:, None] * scene.normals[fv[:, 1]]
            + wc[:, None] * scene.normals[fv[:, 2]]
        )
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-300
        facing = np.einsum("ni,ni->n", nrm, d)
        nrm = np.where(facing[:, None] > 0, -nrm, nrm)  # face the camera
        lam = np.clip(nrm @ self._light, 0.0, None)
        st = self.settings
        alb = self.albedo[np.clip(part[hit], 0, len(self.albedo) - 1)]
        shade[hit] = np.clip(alb * (st.ambient + st.diffuse * lam), 0.0, 1.0)
        return part, shade

    def _roi(self, ci: int, scene: _Scene) -> tuple[int, int, int, int]:
        cam = self.cameras[ci]
        w, h = cam.size
        uv, z = cam.project(scene.vertices)
        if np.any(z <= 1e-6):  # camera inside or beside the subject: cast everything
            return 0, w, 0, h
        m = self.settings.margin_px + 1
        u0, v0 = np.floor(uv.min(0)).astype(int) - m
        u1, v1 = np.ceil(uv.max(0)).astype(int) + m + 1
        return max(0, u0), min(w, u1), max(0, v0), min(h, v1)

    def render_view(self, ci: int, scene: _Scene, frame_seed: int = 0) -> RenderOutput:
        """Render camera ``ci`` of a scene built by :meth:`build_scene` (noise-free)."""
        cam = self.cameras[ci]
        w, h = cam.size
        bg = self.backgrounds[ci]
        img = bg.copy()
        cov = np.zeros((h, w))
        part = np.full((h, w), -1, dtype=np.int32)
        u0, u1, v0, v1 = self._roi(ci, scene)
        if u1 <= u0 or v1 <= v0:
            return RenderOutput(img, cov, part, 0)
        origin = cam.centre
        dirs = self._pixel_dirs(ci)[v0:v1, u0:u1].reshape(-1, 3)
        p, sh = self._cast(scene, origin, dirs)
        rw, rh = u1 - u0, v1 - v0
        p = p.reshape(rh, rw)
        sh = sh.reshape(rh, rw)
        part[v0:v1, u0:u1] = p
        n_rays = len(dirs)
        # mixed pixels: the 3x3 neighbourhood has more than one id
        mixed = ndimage.maximum_filter(part, size=3, mode="nearest") != ndimage.minimum_filter(
            part, size=3, mode="nearest"
        )
        hit = part >= 0
        sub = hit & ~mixed
        full_sh = np.full((h, w), np.nan)
        full_sh[v0:v1, u0:u1] = sh
        img[sub] = full_sh[sub]
        cov[sub] = 1.0
        mv, mu = np.nonzero(mixed)
        if len(mv):
            s = int(self.settings.supersample)
            rng = np.random.default_rng([self._seed, frame_seed, ci])
            gx, gy = np.meshgrid(self._sub, self._sub)
            jit = rng.uniform(-0.5 / s, 0.5 / s, size=(len(mv), s * s, 2))
            du = gx.ravel()[None, :] + jit[..., 0]
            dv = gy.ravel()[None, :] + jit[..., 1]
            uv = np.stack([(mu[:, None] + du).ravel(), (mv[:, None] + dv).ravel()], 1)
            sd = cam.pixel_directions(uv)
            sp, ssh = self._cast(scene, origin, sd)
            n_rays += len(sd)
            sp = sp.reshape(len(mv), s * s)
            ssh = ssh.reshape(len(mv), s * s)
            hits = sp >= 0
            c = hits.mean(1)
            val = np.where(hits, np.nan_to_num(ssh), bg[mv, mu][:, None]).mean(1)
            img[mv, mu] = val
            cov[mv, mu] = c
        return RenderOutput(img, cov, part, n_rays)

    def render(self, scene: _Scene, frame_seed: int = 0) -> list[RenderOutput]:
        """Render every camera of the rig (noise-free)."""
        return [self.render_view(i, scene, frame_seed) for i in range(len(self.cameras))]
