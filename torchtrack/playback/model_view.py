"""The free-viewpoint animation: the posed part meshes from a virtual camera (:class:`ModelRenderer`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from torchtrack.playback.style import _TEXT, _font, part_colour

__all__ = ["ModelRenderer"]


class ModelRenderer:
    """Flat-shaded painter's-algorithm renderer of the posed part meshes from a virtual camera.

    Front-facing triangles are projected with a pinhole camera, sorted far to near by their
    mean depth and filled as polygons (Pillow), each in its part's colour times a Lambertian
    term under a light above-left of the camera plus ambient. A floor grid at z = 0 comes
    first; an optional skeleton (link origins joined parent to child) is drawn over the meshes.

    Args:
        model: the :class:`~torchtrack.model.BodyModel` (its part meshes, in link frames).
        link_names: the link order of the poses given to :meth:`render` (``links.csv``'s).
        size: ``(width, height)`` of the frames (made even).
        edges: ``(E, 2)`` indices into ``link_names`` of the skeleton's bones (parent, child).
    """

    def __init__(self, model, link_names: Sequence[str], size: tuple[int, int] = (640, 480), edges=None) -> None:
        self.size = (int(size[0]) + 1) // 2 * 2, (int(size[1]) + 1) // 2 * 2
        self.part_names = tuple(model.part_names)
        verts, faces, face_part, vert_link = [], [], [], []
        offset = 0
        for p, name in enumerate(self.part_names):
            mesh = model.part_meshes[name]
            v = np.asarray(mesh.vertices, dtype=np.float64)
            f = np.asarray(mesh.faces, dtype=np.int64)
            verts.append(v)
            faces.append(f + offset)
            face_part.append(np.full(len(f), p))
            vert_link.append(np.full(len(v), list(link_names).index(name)))
            offset += len(v)
        self.vertices = np.concatenate(verts)  # (V, 3) link frames
        self.faces = np.concatenate(faces)  # (F, 3)
        self.face_part = np.concatenate(face_part)
        self.vertex_link = np.concatenate(vert_link)
        self.colours = np.array([part_colour(p) for p in range(len(self.part_names))], dtype=np.float64)
        self.edges = np.zeros((0, 2), dtype=np.int64) if edges is None else np.asarray(edges, dtype=np.int64)
        self.centre = np.zeros(3)
        self.radius = 1.0

    def world_vertices(self, poses: np.ndarray) -> np.ndarray:
        """``(V, 3)`` world vertices for link poses ``(L, 4, 4)``."""
        T = poses[self.vertex_link]
        return np.einsum("vij,vj->vi", T[:, :3, :3], self.vertices) + T[:, :3, 3]

    def fit(self, poses: np.ndarray, samples: int = 12) -> None:
        """Frame the subject: centre and radius of its vertices over some of ``poses (T, L, 4, 4)``."""
        idx = np.unique(np.linspace(0, len(poses) - 1, min(samples, len(poses))).round().astype(np.int64))
        pts = np.concatenate([self.world_vertices(poses[i]) for i in idx])
        lo, hi = pts.min(0), pts.max(0)
        self.centre = (lo + hi) / 2
        self.radius = float(max(np.linalg.norm(pts - self.centre, axis=1).max(), 1e-3))

    def camera(self, azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(K, R, t)`` of the virtual camera at an azimuth/elevation (degrees) around the subject.

        Azimuth is measured in the ground plane from the world +x axis towards +y; the camera
        looks at the subject's centre from 3.2 radii away, z up, the subject filling ~85 % of
        the shorter image side.
        """
        import torch

        from torchtrack.camera import Cameras

        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        d = 3.2 * self.radius
        eye = self.centre + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        W, H = self.size
        focal = 0.425 * min(W, H) * math.sqrt(d * d - self.radius**2) / self.radius
        cam = Cameras.look_at(["view"], torch.as_tensor(eye)[None], torch.as_tensor(self.centre)[None],
                              size=(W, H), focal=focal)
        return cam.K[0].numpy(), cam.R[0].numpy(), cam.t[0].numpy()

    def render(
        self,
        poses: np.ndarray,
        azimuth_deg: float,
        elevation_deg: float,
        *,
        skeleton: np.ndarray | None = None,
        lines: Sequence[str] = (),
    ) -> np.ndarray:
        """One frame.

        Args:
            poses: ``(L, 4, 4)`` world-from-link poses.
            azimuth_deg, elevation_deg: the viewpoint (:meth:`camera`).
            skeleton: ``(L, 4, 4)`` poses whose link origins are joined by ``edges`` and drawn on top
                (the ground truth), or ``None``.
            lines: text drawn in the top-left corner.

        Returns:
            ``(H, W, 3)`` uint8.
        """
        from PIL import Image, ImageDraw

        K, R, t = self.camera(azimuth_deg, elevation_deg)
        W, H = self.size
        near = 1e-3

        def project(X: np.ndarray):
            Xc = X @ R.T + t
            z = np.maximum(Xc[..., 2], near)
            uv = np.stack([K[0, 0] * Xc[..., 0] / z + K[0, 2], K[1, 1] * Xc[..., 1] / z + K[1, 2]], -1)
            return uv, Xc[..., 2]

        im = Image.new("RGB", (W, H), (40, 42, 48))
        draw = ImageDraw.Draw(im)
        # floor grid at z = 0 around the subject
        step = 0.25
        half = step * math.ceil(1.5 * self.radius / step)
        cx, cy = (np.round(self.centre[:2] / step) * step).tolist()
        ticks = np.arange(-half, half + 1e-9, step)
        for s in ticks:
            for a, b in (((cx + s, cy - half, 0.0), (cx + s, cy + half, 0.0)),
                         ((cx - half, cy + s, 0.0), (cx + half, cy + s, 0.0))):
                uv, z = project(np.array([a, b]))
                if (z > near).all():
                    draw.line([tuple(uv[0]), tuple(uv[1])], fill=(78, 82, 92), width=1)
        # meshes, far to near
        Xw = self.world_vertices(poses)
        uv, z = project(Xw)
        Xc = Xw @ R.T + t
        tri = Xc[self.faces]  # (F, 3, 3) camera frame
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        front = (np.einsum("fi,fi->f", n, tri[:, 0]) < 0) & (tri[..., 2] > near).all(1)
        idx = np.flatnonzero(front)
        depth = tri[idx, :, 2].mean(1)
        idx = idx[np.argsort(-depth, kind="stable")]
        nn = n[idx] / np.maximum(np.linalg.norm(n[idx], axis=1, keepdims=True), 1e-12)
        light = np.array([-0.4, -0.6, -1.0]) / np.linalg.norm([-0.4, -0.6, -1.0])  # towards the light, camera frame
        shade = 0.35 + 0.65 * np.clip(nn @ light, 0.0, 1.0)
        fill = np.clip(self.colours[self.face_part[idx]] * shade[:, None], 0, 255).round().astype(np.int64)
        pts = uv[self.faces[idx]].reshape(len(idx), 6).tolist()
        polygon = draw.polygon
        for xy, colour in zip(pts, map(tuple, fill.tolist())):
            polygon(xy, fill=colour)
        if skeleton is not None and len(self.edges):
            juv, jz = project(skeleton[:, :3, 3])
            for a, b in self.edges.tolist():
                if jz[a] > near and jz[b] > near:
                    draw.line([tuple(juv[a]), tuple(juv[b])], fill=(15, 15, 15), width=3)
                    draw.line([tuple(juv[a]), tuple(juv[b])], fill=(250, 250, 250), width=1)
            used = np.unique(self.edges)
            for j in used.tolist():
                if jz[j] > near:
                    x, y = juv[j]
                    draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=(250, 250, 250), outline=(15, 15, 15))
        font = _font(max(8, min(14, H // 30)))
        for i, text in enumerate(lines):
            draw.text((6, 4 + i * (font.size + 3 if hasattr(font, "size") else 14)), text, fill=_TEXT, font=font)
        return np.asarray(im)


def _skeleton_edges(description, link_names: Sequence[str]) -> np.ndarray:
    """``(E, 2)`` (parent, child) link indices of the URDF's joints whose links are both in ``link_names``;
    prismatic joints are no bones (a free root's translations would draw a line from the floor origin)."""
    idx = {n: i for i, n in enumerate(link_names)}
    e = [(idx[j.parent], idx[j.child]) for j in description.joints
         if j.parent in idx and j.child in idx and not j.is_prismatic]  # fmt: skip
    return np.asarray(e, dtype=np.int64).reshape(-1, 2)
