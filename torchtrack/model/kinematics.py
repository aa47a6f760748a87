"""Forward kinematics of the whole tree, evaluated by pytorch-kinematics.

:class:`TreeKinematics` gives every link's world pose ``(B, L, 4, 4)`` for joint values
``q: (B, D)``. The transforms come from ``pytorch_kinematics.Chain.forward_kinematics_tensor``
(the version pinned in ``pyproject.toml``), called through its public API; this module adapts
the model's conventions to it:

* **Exact joint origins.** ``pk.build_chain_from_urdf`` turns each ``rpy`` into a float32
  quaternion, and ``Chain.to(torch.float64)`` cannot undo that rounding. The chain is built
  instead from the validated :class:`~torchtrack.model.urdf.UrdfDescription` with pk's public
  ``Frame``, ``Link``, ``Joint``, ``Transform3d`` and ``Chain``, in float64; a chain in another
  dtype or on another device is cast from that one, once, and kept.
* **Joint order.** ``q``'s columns are the non-fixed joints in URDF order; pk orders its
  columns depth-first. The columns are permuted on the way in.
* **Free root.** pk has no floating base: the root link's world pose ``(B | 1, 4, 4)`` is
  left-multiplied onto pk's transforms.
* **Layout.** pk returns frame-major ``(L, B, 4, 4)`` in its own frame order; the result is
  batch-first in URDF link order.
* **Autocast.** pk's forward kinematics fails under autocast (pytorch-kinematics #68); it runs
  with autocast off.
* **Gradients** are plain autograd through pk's operations (``analytical_grad=False``): pk's
  analytic backward is a custom ``autograd.Function`` without a vmap rule, so
  ``torch.func.jacrev`` and double backward would not go through it.

:func:`check_urdf_reading` parses the URDF text with ``pk.build_chain_from_urdf`` as well and
checks, through the same public API, that pk reads the tree, the joints and their poses as the
model does.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from torchtrack.errors import ModelError
from torchtrack.model.urdf import UrdfDescription, origin_matrix

__all__ = ["TreeKinematics", "build_chain", "check_urdf_reading"]

#: pk's names of the URDF joint types the model supports.
_PK_JOINT_TYPE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic", "fixed": "fixed"}


def build_chain(description: UrdfDescription):
    """A float64 ``pytorch_kinematics.Chain`` of the description's tree (``None`` without joints).

    Joint origins are the description's, exact in float64; links carry no offset of their own
    (a URDF link frame is its parent joint's frame), so each of pk's static offsets is the joint
    origin itself.
    """
    if not description.joints:
        return None
    import pytorch_kinematics as pk

    f64 = torch.float64
    frames = {
        link.name: pk.Frame(link.name, link=pk.Link(link.name), joint=pk.Joint(dtype=f64))
        for link in description.links
    }
    for joint in description.joints:  # URDF order: each parent's children in file order
        child = frames[joint.child]
        offset = pk.Transform3d(matrix=torch.as_tensor(origin_matrix(joint.origin), dtype=f64), dtype=f64)
        child.joint = pk.Joint(
            joint.name, offset=offset, joint_type=_PK_JOINT_TYPE[joint.type], axis=joint.axis, dtype=f64,
            limits=(joint.lower, joint.upper),
        )  # fmt: skip
        frames[joint.parent].add_child(child)
    return pk.Chain(frames[description.root_link], dtype=f64)


def _fk(chain, th: torch.Tensor) -> torch.Tensor:
    """pk's forward kinematics ``(L_pk, B, 4, 4)`` of ``th: (B, D)`` in pk's joint order, autocast off."""
    dev = th.device.type
    if dev in ("cpu", "cuda") and torch.is_autocast_enabled(dev):
        with torch.autocast(device_type=dev, enabled=False):
            return chain.forward_kinematics_tensor(th, analytical_grad=False)
    return chain.forward_kinematics_tensor(th, analytical_grad=False)


class TreeKinematics:
    """World poses of every link of a URDF tree, by pytorch-kinematics, batch-first in URDF order.

    Args:
        description: the validated URDF.
        dtype, device: where :attr:`chain` lives (the model's).

    Attributes:
        chain: the ``pytorch_kinematics.Chain`` in ``dtype`` on ``device`` (``None`` without joints).
        chain64: the float64 CPU chain from :func:`build_chain` that every other one is cast from.
        link_names: ``L`` links in URDF order (the result's second axis).
        joint_names: ``D`` non-fixed joints in URDF order (``q``'s columns).

    Example:
        >>> from torchtrack.model import read_urdf
        >>> kin = TreeKinematics(read_urdf("assets/upper_body/upper_body.urdf"))  # doctest: +SKIP
        >>> kin(torch.zeros(8, len(kin.joint_names))).shape  # doctest: +SKIP
        torch.Size([8, 14, 4, 4])
    """

    def __init__(
        self, description: UrdfDescription, *, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"
    ) -> None:
        self.link_names = description.link_names
        self.joint_names = description.joint_names
        self.chain64 = build_chain(description)
        self._cache: dict = {}
        if self.chain64 is not None:
            pk_joints = self.chain64.get_joint_parameter_names()
            urdf_col = {n: i for i, n in enumerate(self.joint_names)}
            self._perm = np.array([urdf_col[n] for n in pk_joints], dtype=np.int64)
            self._frames = np.array([self.chain64.frame_to_idx[n] for n in self.link_names], dtype=np.int64)
        self.chain = None if self.chain64 is None else self._entry(dtype, torch.device(device))[0]

    def _entry(self, dtype: torch.dtype, device: torch.device):
        """The chain in ``dtype`` on ``device`` with the column and frame indices there (cast once)."""
        key = (dtype, device.type, device.index)
        entry = self._cache.get(key)
        if entry is None:
            chain = copy.deepcopy(self.chain64).to(dtype=dtype, device=device)
            entry = (chain, torch.as_tensor(self._perm, device=device), torch.as_tensor(self._frames, device=device))
            self._cache[key] = entry
        return entry

    def to(self, dtype: torch.dtype, device: str | torch.device) -> TreeKinematics:
        """A copy whose :attr:`chain` is in ``dtype`` on ``device`` (the cast chains are shared)."""
        new = copy.copy(self)
        if self.chain64 is not None:
            new.chain = new._entry(dtype, torch.device(device))[0]
        return new

    def __call__(self, q: torch.Tensor, root: torch.Tensor | None = None) -> torch.Tensor:
        """World poses of every link.

        Args:
            q: ``(B, D)`` joint values in URDF joint order, float32 or float64; the result has
                its dtype and device.
            root: the root link's world pose ``(B, 4, 4)`` or ``(1, 4, 4)``; identity if ``None``.

        Returns:
            ``(B, L, 4, 4)`` in URDF link order.
        """
        B, L = q.shape[0], len(self.link_names)
        if self.chain64 is None:  # a single link: the root's pose
            T = torch.eye(4, dtype=q.dtype, device=q.device).expand(B, L, 4, 4)
        else:
            chain, perm, frames = self._entry(q.dtype, q.device)
            T = _fk(chain, q.index_select(1, perm)).index_select(0, frames).transpose(0, 1)  # (B, L, 4, 4)
        if root is None:
            return T.contiguous()
        return torch.matmul(root[:, None], T)


def check_urdf_reading(description: UrdfDescription, chain) -> None:
    """Check that ``pk.build_chain_from_urdf`` reads the URDF text as ``description`` does.

    The links, the non-fixed joints and the link poses at the zero pose and at a second fixed
    pose must agree with ``chain`` (from :func:`build_chain`); pk's parser rounds the joint
    origins to float32, hence the tolerance of 1e-5.

    Raises:
        ModelError: pk cannot parse the text, or reads it differently.
    """
    if chain is None:
        return
    import pytorch_kinematics as pk

    try:
        parsed = pk.build_chain_from_urdf(description.text).to(dtype=torch.float64)
    except Exception as exc:  # the third-party parser raises anything
        raise ModelError(
            description.path, f"pytorch-kinematics cannot read the URDF ({type(exc).__name__}: {exc})"
        ) from None
    problem = None
    joints = chain.get_joint_parameter_names()
    if sorted(parsed.get_frame_names(exclude_fixed=False)) != sorted(description.link_names):
        problem = "its links differ"
    elif sorted(parsed.get_joint_parameter_names()) != sorted(joints):
        problem = "its joints differ"
    else:
        names = list(description.link_names)
        D = len(joints)
        th = torch.stack([torch.zeros(D, dtype=torch.float64), 0.1 + 0.07 * torch.arange(D, dtype=torch.float64)])
        th_parsed = th[:, [joints.index(n) for n in parsed.get_joint_parameter_names()]]
        mine = chain.forward_kinematics_tensor(th, analytical_grad=False)[chain.get_frame_indices(*names)]
        theirs = parsed.forward_kinematics_tensor(th_parsed, analytical_grad=False)[parsed.get_frame_indices(*names)]
        bad = ((mine - theirs).abs().amax((1, 2, 3)) > 1e-5).nonzero()
        if len(bad):
            problem = f"the pose of link {names[int(bad[0])]!r} differs"
    if problem:
        raise ModelError(description.path, f"pytorch-kinematics reads the URDF differently: {problem}")
