"""The articulated subject model: forward kinematics, nodes, normals and their Jacobians.

A :class:`BodyModel` is built from a URDF. Its generalized coordinates ``q: (B, D)`` are
the non-fixed joints in URDF order. Each link with visual geometry is a *part* whose
tessellated surface supplies the model nodes (positions, normals, epsilon_m) used by the
matching step; the nodes' Jacobian with respect to ``q`` is the geometric Jacobian,
computed analytically from one forward-kinematics pass:

* revolute (and continuous) joint j with world axis a_j through world point p_j:
  ``dx/dq_j = a_j x (x - p_j)`` and ``dn/dq_j = a_j x n``;
* prismatic joint j: ``dx/dq_j = a_j`` and ``dn/dq_j = 0``;

for every joint j on the path from the root to the node's link, zero otherwise.

Forward kinematics and the link transforms are evaluated by pytorch-kinematics for the whole
tree and the batch, on the model's device and in its dtype (:mod:`torchtrack.model.kinematics`
adapts the joint order, the free root and the layout); the Jacobians above are formed from
those link transforms. When the model is built, pytorch-kinematics' own URDF parser reads the
text too and must agree with the model's reading.
"""

from __future__ import annotations

import copy
import math
from os import PathLike

import numpy as np
import torch
import trimesh

from torchtrack.errors import ModelError
from torchtrack.model.kinematics import TreeKinematics, check_urdf_reading
from torchtrack.model.tessellation import link_mesh, node_rim_radius, surface_nodes
from torchtrack.model.urdf import UrdfDescription, origin_matrix, read_urdf

__all__ = ["BodyModel", "skew"]


def skew(v: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix: ``skew(a) @ b == a x b``.

    Args:
        v: ``(*, 3)``.

    Returns:
        ``(*, 3, 3)``.
    """
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


_TENSORS = (
    "lower",
    "upper",
    "nodes_local",
    "normals_local",
    "node_part",
    "node_link",
    "node_epsilon",
    "node_radius",
    "part_epsilon",
    "part_link",
    "parent_index",
    "ancestry",
    "_origin_t",
    "_dof_link",
    "_dof_axis",
    "_dof_rev",
    "_part_mask",
    "_pad_nodes",
    "_pad_normals",
    "_pad_gather",
)


class BodyModel:
    """An articulated subject model read from a URDF.

    Attributes:
        description: the validated URDF.
        chain: the ``pytorch_kinematics.Chain`` that evaluates the forward kinematics, in the
            model's dtype on its device (``None`` for a model without joints); moved with the model.
        joint_names: non-fixed joints in URDF order; ``q``'s columns.
        link_names: every link in URDF order; ``link_poses``' second axis.
        part_names: links with visual geometry, URDF order.
        n_dof: ``D = len(joint_names)``.
        lower, upper: joint limits ``(D,)`` (``-inf``/``inf`` for continuous joints).
        part_meshes: each part's mesh in its link frame.
        nodes_local, normals_local: ``(N, 3)`` node positions and unit normals in their link frames,
            grouped by part in ``part_names`` order.
        node_part: ``(N,)`` index into ``part_names``; node_link: ``(N,)`` index into ``link_names``.
        node_epsilon: ``(N,)`` epsilon_m.
        node_radius: ``(N,)`` smallest local radius of curvature of the surface at each node, metres
            (the sagitta correction of occluding-contour matches uses it).
        part_epsilon: ``(P,)`` epsilon_i, the mean epsilon_m of the part's nodes.
        part_link: ``(P,)`` index into ``link_names`` of each part.
        parent_index: ``(L,)`` index of each link's parent link (-1 for the root link).
        ancestry: ``(D, L)`` bool, True where joint j moves link l.
        dtype, device: where the model's tensors live.
    """

    def __init__(
        self,
        description: UrdfDescription,
        *,
        node_budget: int | None = 400,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.description = description
        self.dtype = dtype
        self.device = torch.device(device)
        desc = description
        path = desc.path

        self.link_names: tuple[str, ...] = desc.link_names
        self.joint_names: tuple[str, ...] = desc.joint_names
        self.n_dof = len(self.joint_names)
        L, D = len(self.link_names), self.n_dof
        link_idx = {n: i for i, n in enumerate(self.link_names)}
        dof_idx = {n: i for i, n in enumerate(self.joint_names)}
        self._link_index = link_idx
        self._dof_index = dof_idx

        # -- the tree, in URDF order -------------------------------------------------------
        parent = np.full(L, -1, dtype=np.int64)
        origin = np.tile(np.eye(4), (L, 1, 1))
        link_dof = np.full(L, -1, dtype=np.int64)
        dof_link = np.zeros(D, dtype=np.int64)
        dof_axis = np.zeros((D, 3))
        dof_rev = np.zeros(D, dtype=bool)
        lower, upper = np.zeros(D), np.zeros(D)
        for joint in desc.joints:
            c = link_idx[joint.child]
            parent[c] = link_idx[joint.parent]
            origin[c] = origin_matrix(joint.origin)
            if joint.is_fixed:
                continue
            j = dof_idx[joint.name]
            link_dof[c] = j
            dof_link[j] = c
            dof_axis[j] = joint.axis
            dof_rev[j] = joint.is_revolute
            lower[j], upper[j] = joint.lower, joint.upper
        ancestry = np.zeros((D, L), dtype=bool)
        for lk in range(L):  # load time only
            a = lk
            while a >= 0:
                if link_dof[a] >= 0:
                    ancestry[link_dof[a], lk] = True
                a = parent[a]

        self._kin = TreeKinematics(desc, dtype=self.dtype, device=self.device)
        check_urdf_reading(desc, self._kin.chain64)
        self.chain = self._kin.chain

        # -- parts and nodes -----------------------------------------------------------------
        self.part_meshes: dict[str, trimesh.Trimesh] = {}
        nodes, normals, eps, node_part, node_link, part_eps, part_link = [], [], [], [], [], [], []
        radii = []
        for link in desc.links:
            mesh = link_mesh(link, urdf_path=path)
            if mesh is None:
                continue
            x, n, e, keep = surface_nodes(mesh, node_budget, seed=seed, return_index=True)
            radii.append(node_rim_radius(mesh)[keep])
            p = len(self.part_meshes)
            self.part_meshes[link.name] = mesh
            nodes.append(x)
            normals.append(n)
            eps.append(e)
            node_part.append(np.full(len(x), p))
            node_link.append(np.full(len(x), link_idx[link.name]))
            part_eps.append(float(e.mean()) if len(e) else 1.0)
            part_link.append(link_idx[link.name])
        self.part_names: tuple[str, ...] = tuple(self.part_meshes)
        P = len(self.part_names)
        cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape)  # noqa: E731
        nodes_np, normals_np = cat(nodes, (0, 3)), cat(normals, (0, 3))
        node_part_np = cat(node_part, (0,)).astype(np.int64)
        node_link_np = cat(node_link, (0,)).astype(np.int64)
        part_link_np = np.asarray(part_link, dtype=np.int64)
        # padded (P, M, 3) layout: one batched matmul transforms every part's nodes
        counts = np.bincount(node_part_np, minlength=P) if P else np.zeros(0, np.int64)
        M = int(counts.max()) if P else 0
        pad_nodes, pad_normals = np.zeros((P, M, 3)), np.zeros((P, M, 3))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if P else np.zeros(0, np.int64)
        slot = np.arange(len(nodes_np)) - starts[node_part_np] if P else np.zeros(0, np.int64)
        pad_nodes[node_part_np, slot] = nodes_np
        pad_normals[node_part_np, slot] = normals_np
        pad_gather = node_part_np * M + slot

        t = self._t
        self.lower, self.upper = t(lower), t(upper)
        self.nodes_local, self.normals_local = t(nodes_np), t(normals_np)
        self.node_part, self.node_link = t(node_part_np, torch.long), t(node_link_np, torch.long)
        self.node_epsilon, self.part_epsilon = t(cat(eps, (0,))), t(np.asarray(part_eps, dtype=float))
        self.node_radius = t(cat(radii, (0,)))
        self.part_link = t(part_link_np, torch.long)
        self.parent_index = t(parent, torch.long)
        self.ancestry = t(ancestry, torch.bool)
        self._origin_t = t(origin[:, :3, 3])  # joint origins (the pose search sizes its steps by them)
        self._dof_link, self._dof_axis, self._dof_rev = (
            t(dof_link, torch.long),
            t(dof_axis),
            t(dof_rev, torch.bool),
        )
        self._part_mask = t(ancestry[:, part_link_np].T)  # (P, D)
        self._padded = P * M != len(nodes_np)
        self._pad_nodes, self._pad_normals = t(pad_nodes), t(pad_normals)
        self._pad_gather = t(pad_gather, torch.long)

    # ------------------------------------------------------------------------------------
    @classmethod
    def from_urdf(
        cls,
        path: str | PathLike,
        *,
        root: str | PathLike | None = None,
        allow_outside: bool = False,
        node_budget: int | None = 400,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> BodyModel:
        """Read a URDF (see :func:`~torchtrack.model.urdf.read_urdf`) and build the model.

        Args:
            path: the URDF file.
            root: the folder mesh files must stay in (default: the URDF's folder).
            allow_outside: accept mesh files outside ``root``.
            node_budget: the most nodes per part (farthest-point sampled), ``None`` for every vertex.
            dtype: ``torch.float32`` or ``torch.float64``.
            device: where the model's tensors live.
            seed: seeds the node sampling.

        Raises:
            ModelError: the URDF or a mesh cannot be loaded.
        """
        desc = read_urdf(path, root=root, allow_outside=allow_outside)
        return cls(desc, node_budget=node_budget, dtype=dtype, device=device, seed=seed)

    def _t(self, a, dtype: torch.dtype | None = None) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), device=self.device).to(self.dtype if dtype is None else dtype)

    # ------------------------------------------------------------------------------------
    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None) -> BodyModel:
        """A copy of the model with its tensors (and chain) on ``device`` in ``dtype``."""
        new = copy.copy(self)
        new.device = self.device if device is None else torch.device(device)
        new.dtype = self.dtype if dtype is None else dtype
        if new.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {new.dtype}")
        for name in _TENSORS:
            value = getattr(self, name)
            if value.is_floating_point():
                setattr(new, name, value.to(device=new.device, dtype=new.dtype))
            else:
                setattr(new, name, value.to(new.device))
        new._kin = self._kin.to(new.dtype, new.device)
        new.chain = new._kin.chain
        return new

    def link_index(self, name: str) -> int:
        """The index of link ``name`` in ``link_names``."""
        try:
            return self._link_index[name]
        except KeyError:
            raise ModelError(self.description.path, f"unknown link {name!r}") from None

    def q_from_dict(self, values: dict[str, float]) -> torch.Tensor:
        """Joint values by name to ``q: (D,)`` (joints not named are 0).

        Raises:
            ModelError: a name is not a non-fixed joint of the model, or a value is not finite.
        """
        unknown = [k for k in values if k not in self._dof_index]
        if unknown:
            raise ModelError(
                None,
                f"unknown joint name(s) {', '.join(map(repr, unknown))} "
                f"(joints: {', '.join(self.joint_names)})",
            )
        q = torch.zeros(self.n_dof, dtype=torch.float64)
        for k, v in values.items():
            v = float(v)
            if not math.isfinite(v):
                raise ModelError(None, f"joint {k!r} has a non-finite value {v}")
            q[self._dof_index[k]] = v
        return q.to(device=self.device, dtype=self.dtype)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """``q: (*, D)`` clamped to the joint limits."""
        lo, hi = self.lower.to(q), self.upper.to(q)
        return torch.maximum(torch.minimum(q, hi), lo)

    @staticmethod
    def root_transform(xyz, rpy, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """The root link's world pose from a translation and URDF roll-pitch-yaw.

        ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; differentiable in tensor inputs.

        Args:
            xyz: ``(*, 3)`` metres.
            rpy: ``(*, 3)`` radians.
            dtype: default: the dtype of a tensor ``xyz``, else float64.

        Returns:
            ``(*, 4, 4)``.
        """
        if dtype is None:
            dtype = xyz.dtype if torch.is_tensor(xyz) and xyz.is_floating_point() else torch.float64
        if device is None:
            device = xyz.device if torch.is_tensor(xyz) else None
        xyz = torch.as_tensor(xyz, dtype=dtype, device=device)
        rpy = torch.as_tensor(rpy, dtype=dtype, device=device)
        xyz, rpy = torch.broadcast_tensors(xyz, rpy)
        cr, cp, cy = torch.cos(rpy).unbind(-1)
        sr, sp, sy = torch.sin(rpy).unbind(-1)
        o, i = torch.zeros_like(cr), torch.ones_like(cr)
        x, y, z = xyz.unbind(-1)
        rows = [
            cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x,
            sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y,
            -sp, cp * sr, cp * cr, z,
            o, o, o, i,
        ]  # fmt: skip
        return torch.stack(rows, dim=-1).reshape(*xyz.shape[:-1], 4, 4)

    # ------------------------------------------------------------------------------------
    def _prepare(self, q: torch.Tensor, root: torch.Tensor | None):
        """Flatten ``q: (*, D)`` to ``(B, D)``; return it, the leading shape and the root ``(B|1, 4, 4)``."""
        if not torch.is_tensor(q) or not q.is_floating_point():
            q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        if q.dim() == 0 or q.shape[-1] != self.n_dof:
            raise ValueError(f"q must have shape (*, {self.n_dof}), got {tuple(q.shape)}")
        lead = q.shape[:-1]
        q = q.reshape(math.prod(lead), self.n_dof)
        if root is not None:
            root = torch.as_tensor(root).to(dtype=q.dtype, device=q.device)
            if root.shape[-2:] != (4, 4):
                raise ValueError(f"root must have shape (4, 4) or (*, 4, 4), got {tuple(root.shape)}")
            root = root.reshape(1, 4, 4) if root.dim() == 2 else root.expand(*lead, 4, 4).reshape(-1, 4, 4)
        return q, lead, root

    def _buf(self, name: str, like: torch.Tensor) -> torch.Tensor:
        value = getattr(self, name)
        return (
            value.to(dtype=like.dtype, device=like.device)
            if value.is_floating_point()
            else value.to(like.device)
        )

    def _kinematics(self, q: torch.Tensor, root: torch.Tensor | None):
        """World rotations ``(B, L, 3, 3)`` and translations ``(B, L, 3)`` of every link, URDF order."""
        T = self._kin(q, root)
        return T[..., :3, :3], T[..., :3, 3]

    def _unpad(self, y: torch.Tensor) -> torch.Tensor:
        """``(B, P, M, *)`` padded per part to ``(B, N, *)`` (a free reshape when no part is padded)."""
        y = y.reshape(y.shape[0], y.shape[1] * y.shape[2], *y.shape[3:])
        return y[:, self._pad_gather.to(y.device)] if self._padded else y

    def _transform_nodes(self, R: torch.Tensor, t: torch.Tensor, with_normals: bool = True):
        """Nodes and normals ``(B, P, M, 3)`` (padded per part) from link poses, one matmul each."""
        part_link = self.part_link.to(R.device)
        RpT = R[:, part_link].transpose(-1, -2)  # (B, P, 3, 3)
        x = torch.matmul(self._buf("_pad_nodes", R), RpT) + t[:, part_link, None]
        if not with_normals:
            return x, None
        return x, torch.matmul(self._buf("_pad_normals", R), RpT)

    def _joint_frames(self, R: torch.Tensor, t: torch.Tensor):
        """Per joint ``W: (B, D, 3, 3)`` and ``c: (B, D, 3)`` with ``dx/dq_j = W_j x + c_j``."""
        dof_link = self._dof_link.to(R.device)
        a = (R[:, dof_link] @ self._buf("_dof_axis", R)[:, :, None])[..., 0]  # (B, D, 3) world axes
        p = t[:, dof_link]  # (B, D, 3) world points on the axes
        rev = self._dof_rev.to(R.device)[:, None]
        W = skew(a) * rev[..., None].to(R.dtype)
        c = torch.where(rev, -torch.linalg.cross(a, p, dim=-1), a)
        return W, c

    def _part_jacobian(self, W, c, y):
        """``J[b, p, m, :, j] = mask[p, j] * (W[b, j] @ y[b, p, m] + c[b, j])``: ``(B, P, M, 3, D)``.

        One batched matmul ``y (B*P, M, 3) @ W' (B*P, 3, 3 D)`` whose output is already laid
        out as ``(.., 3, D)``; the per-part ancestry mask is folded into ``W'`` and ``c``.
        """
        B, P, M, _ = y.shape
        D = W.shape[1]
        mask = self._buf("_part_mask", y)[None, :, None, None, :]  # (1, P, 1, 1, D)
        Wt = W.permute(0, 3, 2, 1)[:, None] * mask  # (B, P, k, i, D)
        Wt = Wt.reshape(B * P, 3, 3 * D)
        yf = y.reshape(B * P, M, 3)
        if c is None:
            J = torch.bmm(yf, Wt)
        else:
            cp = (c.transpose(1, 2)[:, None] * mask[:, :, 0]).reshape(B * P, 1, 3 * D)
            J = torch.baddbmm(cp, yf, Wt)
        return J.reshape(B, P, M, 3, D)

    @staticmethod
    def _point_jacobian(W, c, x, mask):
        """``J[b, k, :, j] = mask[k, j] * (W[b, j] @ x[b, k] + c[b, j])``: ``(B, K, 3, D)``."""
        J = torch.einsum("bdik,bnk->bnid", W, x) + c.transpose(1, 2)[:, None]
        return J * mask[:, None, :]

    @staticmethod
    def _restore(lead, *tensors):
        return tuple(None if x is None else x.reshape(*lead, *x.shape[1:]) for x in tensors)

    # -- public evaluation ----------------------------------------------------------------
    def link_poses(self, q: torch.Tensor, root: torch.Tensor | None = None) -> torch.Tensor:
        """World poses of every link.

        Args:
            q: ``(B, D)`` joint values (any leading dims, or ``(D,)``).
            root: the root link's world pose ``(4, 4)`` or ``(B, 4, 4)``; identity if ``None``.

        Returns:
            ``(B, L, 4, 4)`` in ``link_names`` order.
        """
        q, lead, root = self._prepare(q, root)
        (T,) = self._restore(lead, self._kin(q, root))
        return T

    def nodes(self, q: torch.Tensor, root: torch.Tensor | None = None):
        """World node positions and unit normals.

        Args:
            q: ``(B, D)``.
            root: ``(4, 4)``, ``(B, 4, 4)`` or ``None``.

        Returns:
            ``x: (B, N, 3)``, ``n: (B, N, 3)``.
        """
        q, lead, root = self._prepare(q, root)
        R, t = self._kinematics(q, root)
        if not self.part_names:
            empty = q.new_zeros(q.shape[0], 0, 3)
            return self._restore(lead, empty, empty)
        x, n = self._transform_nodes(R, t)
        return self._restore(lead, self._unpad(x), self._unpad(n))

    def nodes_and_jacobian(
        self, q: torch.Tensor, root: torch.Tensor | None = None, with_normal_jacobian: bool = False
    ):
        """Nodes, normals and their analytic Jacobians from one forward-kinematics pass.

        Args:
            q: ``(B, D)``.
            root: ``(4, 4)``, ``(B, 4, 4)`` or ``None``.
            with_normal_jacobian: also return the normals' Jacobian.

        Returns:
            ``x: (B, N, 3)``, ``n: (B, N, 3)``, ``J = dx/dq: (B, N, 3, D)`` and, if asked,
            ``Jn = dn/dq: (B, N, 3, D)``.
        """
        q, lead, root = self._prepare(q, root)
        R, t = self._kinematics(q, root)
        B, D = q.shape
        if not self.part_names:
            empty = q.new_zeros(B, 0, 3)
            J = q.new_zeros(B, 0, 3, D)
            return self._restore(lead, empty, empty, J, *((J,) if with_normal_jacobian else ()))
        x, n = self._transform_nodes(R, t)
        W, c = self._joint_frames(R, t)
        J = self._unpad(self._part_jacobian(W, c, x))
        out = [self._unpad(x), self._unpad(n), J]
        if with_normal_jacobian:
            out.append(self._unpad(self._part_jacobian(W, None, n)))
        return self._restore(lead, *out)

    def point_jacobian(
        self,
        q: torch.Tensor,
        link_index: torch.Tensor,
        points_local: torch.Tensor,
        root: torch.Tensor | None = None,
    ):
        """World positions and Jacobians of points fixed on links (landmarks, inverse kinematics).

        Args:
            q: ``(B, D)``.
            link_index: ``(K,)`` index into ``link_names`` of each point's link.
            points_local: ``(K, 3)`` or ``(B, K, 3)`` in the link frames.
            root: ``(4, 4)``, ``(B, 4, 4)`` or ``None``.

        Returns:
            ``x: (B, K, 3)``, ``J: (B, K, 3, D)``.
        """
        q, lead, root = self._prepare(q, root)
        R, t = self._kinematics(q, root)
        idx = torch.as_tensor(link_index, dtype=torch.long, device=q.device).reshape(-1)
        pts = torch.as_tensor(points_local).to(dtype=q.dtype, device=q.device)
        if pts.dim() > 2:
            pts = pts.reshape(-1, idx.numel(), 3)
        x = (R[:, idx] @ pts[..., None])[..., 0] + t[:, idx]
        W, c = self._joint_frames(R, t)
        mask = self.ancestry.to(q.device)[:, idx].T.to(q.dtype)
        return self._restore(lead, x, self._point_jacobian(W, c, x, mask))

    def __repr__(self) -> str:
        return (
            f"BodyModel({self.description.name!r}, dof={self.n_dof}, links={len(self.link_names)}, "
            f"parts={len(self.part_names)}, nodes={len(self.nodes_local)}, "
            f"dtype={self.dtype}, device={self.device})"
        )
