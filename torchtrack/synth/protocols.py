"""Motion protocols for synthetic sessions: joint trajectories ``q(t)`` with ground truth.

Each protocol is a pure function of ``(model, n_frames, fps, seed)`` returning a
:class:`Motion`: joint values ``q: (T, D)`` in the model's joint order, plus the root pose
of the subject in the world and the working volume the rig should frame.

* ``groove`` — the paper's accuracy experiment: the right fingertip slides once around a
  circle of radius 114.3 mm in a horizontal plane (a glass plate on a table) in front of
  the subject's right side; solved by damped-least-squares inverse kinematics.
* ``twoarm`` — complex 3D motion of both arms crossing in front of the body (strong
  self-occlusion, as in the paper's Fig. 1), with gentle head motion.
* ``head`` — the head-motion case study: flexion, lateral bend and rotation of the neck,
  so a point on the chin traces a non-trivial 3D path.
* ``mocap`` — a real tennis serve (:mod:`torchtrack.synth.mocap`) retargeted to the model.
* ``fullbody`` — the same tennis serve on the full-body model, pelvis and legs included
  (:mod:`torchtrack.synth.fullbody`).
* ``walk`` — normal gait on a circle on the full-body model, from published joint-angle curves
  (:mod:`torchtrack.synth.walk`).
* ``acquire`` — the modelling protocol (``torchtrack acquire``): both arms held away from the
  body and moved through their range (abduction, elbow flexion, forward flexion, axial
  rotation), the head turning and nodding, so that every part is seen apart from the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = [
    "Motion",
    "PROTOCOLS",
    "GROOVE_RADIUS",
    "SUBJECT_ROOT_XYZ",
    "groove_circle",
    "minimum_jerk",
    "dls_ik",
    "make_motion",
    "forearm_clearance",
    "groove",
    "twoarm",
    "head",
    "protocol_model",
    "acquire",
]

#: Radius of the groove in the glass plate (paper: 114.3 mm +- 0.5 mm).
GROOVE_RADIUS = 0.1143
#: World position of the upper-body model's root (the pelvis) for every protocol.
SUBJECT_ROOT_XYZ = (0.0, 0.0, 1.0)
#: Groove plate, in the torso (root) frame: centre of the circle, in front of the right side.
GROOVE_CENTRE = (0.46, -0.24, 0.20)

PROTOCOLS = ("groove", "twoarm", "head", "mocap", "acquire", "fullbody", "walk")


@dataclass(frozen=True)
class Motion:
    """A protocol's joint trajectory and where it happens.

    Attributes:
        name: protocol name.
        model: ``"upper_body"``, ``"head_neck"`` or ``"full_body"`` (the asset the session uses).
        joint_names: the model's non-fixed joints, the columns of ``q``.
        q: (T, D) float64 joint values, radians.
        fps: frames per second.
        root_xyz: world position of the model root.
        root_rpy: world orientation of the model root (URDF roll, pitch, yaw).
        target: (3,) world point the rig looks at (centre of the working volume).
        extent: size in metres of the working volume the images must hold.
        distance: camera distance from ``target`` the rig should take (None: the rig's own).
        info: protocol-specific diagnostics (IK residuals in metres, ...).
    """

    name: str
    model: str
    joint_names: tuple[str, ...]
    q: np.ndarray
    fps: float
    root_xyz: tuple[float, float, float] = SUBJECT_ROOT_XYZ
    root_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    target: tuple[float, float, float] = (0.1, 0.0, 1.5)
    extent: float = 1.5
    info: dict = field(default_factory=dict)
    distance: float | None = None

    @property
    def n_frames(self) -> int:
        return int(self.q.shape[0])


def protocol_model(name: str) -> str:
    """The asset a protocol animates: ``"head_neck"`` for ``head``, ``"full_body"`` for ``fullbody``
    and ``walk``, else ``"upper_body"``."""
    return {"head": "head_neck", "fullbody": "full_body", "walk": "full_body"}.get(name, "upper_body")


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile ``10 t^3 - 15 t^4 + 6 t^5`` on ``tau`` clipped to [0, 1]."""
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    return t**3 * (10.0 - 15.0 * t + 6.0 * t * t)


def groove_circle(
    theta: np.ndarray, *, centre: Sequence[float] = GROOVE_CENTRE, radius: float = GROOVE_RADIUS
) -> np.ndarray:
    """Points of the groove circle (horizontal plane) in the torso frame.

    Args:
        theta: (T,) angles, radians (0 = farthest point from the body, counter-clockwise from above).

    Returns:
        (T, 3) points.
    """
    c = np.asarray(centre, dtype=np.float64)
    th = np.asarray(theta, dtype=np.float64)
    return np.stack([c[0] + radius * np.cos(th), c[1] + radius * np.sin(th), np.full_like(th, c[2])], 1)


def _index(names: Sequence[str], wanted: Sequence[str]) -> list[int]:
    missing = [w for w in wanted if w not in names]
    if missing:
        from torchtrack.errors import ModelError

        raise ModelError(None, f"model lacks joints or links {missing} needed by this protocol")
    return [list(names).index(w) for w in wanted]


def dls_ik(
    model,
    q0: np.ndarray,
    links: Sequence[int],
    points_local: np.ndarray,
    targets: np.ndarray,
    dofs: Sequence[int],
    *,
    weights: np.ndarray | None = None,
    q_posture: np.ndarray | None = None,
    posture_gain: float = 0.2,
    null_space: bool = True,
    damping: float = 1e-3,
    tol: float = 1e-6,
    max_iter: int = 200,
) -> tuple[np.ndarray, float]:
    """Damped-least-squares inverse kinematics of points on links (position only).

    Each step solves ``dq = J^T (J J^T + lambda^2 I)^-1 e`` over the active ``dofs`` and, with
    ``null_space``, adds the posture term ``(I - J^+ J) k (q_posture - q)`` (redundant dofs
    drift towards the posture without disturbing the task); without it the posture enters as a
    Tikhonov term (for over-determined fits). Joint limits are enforced by projection.

    Args:
        model: a ``BodyModel`` (float64 recommended) with ``point_jacobian``.
        q0: (D,) start (continuity: the previous frame's solution).
        links: (K,) link indices carrying the points.
        points_local: (K, 3) points in their link frames.
        targets: (K, 3) target positions in the model's root frame.
        dofs: active joint indices.
        weights: (K,) per-point weights, default ones.
        q_posture: (D,) posture for the regulariser, default ``q0``.
        posture_gain: gain of the posture term.
        damping: lambda.
        tol: stop when the weighted RMS residual is below ``tol`` (metres).
        max_iter: maximum iterations.

    Returns:
        (q (D,), RMS point residual in metres).
    """
    dt = getattr(model, "dtype", None) or torch.float64
    q = np.asarray(q0, dtype=np.float64).copy()
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    q = np.clip(q, lo, hi)
    li = torch.as_tensor(np.asarray(links), dtype=torch.long)
    pl = torch.as_tensor(np.asarray(points_local, dtype=np.float64), dtype=dt)
    tg = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(tg)) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = np.repeat(np.sqrt(w), 3)
    dofs = np.asarray(dofs)
    qp = q.copy() if q_posture is None else np.asarray(q_posture, dtype=np.float64)
    res = np.inf
    for _ in range(max_iter):
        x, J = model.point_jacobian(torch.as_tensor(q, dtype=dt)[None], li, pl)
        x = x[0].detach().cpu().double().numpy()
        J = J[0].detach().cpu().double().numpy()[:, :, dofs].reshape(-1, len(dofs))
        e = (tg - x).reshape(-1)
        res = float(np.sqrt(np.mean(np.sum((tg - x) ** 2, axis=1))))
        if res < tol and not null_space:
            break
        Jw, ew = J * sw[:, None], e * sw
        post = qp[dofs] - q[dofs]
        if null_space:
            A = Jw @ Jw.T + damping**2 * np.eye(len(ew))
            Jp = Jw.T @ np.linalg.solve(A, np.eye(len(ew)))
            dn = (np.eye(len(dofs)) - Jp @ Jw) @ (posture_gain * post)
            if res < tol and np.max(np.abs(dn)) < 1e-4:  # task met, posture (nearly) stationary
                break
            dq = Jp @ ew + dn
        else:
            A = Jw.T @ Jw + (damping**2 + posture_gain**2) * np.eye(len(dofs))
            dq = np.linalg.solve(A, Jw.T @ ew + posture_gain**2 * post)
        step = np.max(np.abs(dq))
        if step > 0.3:
            dq *= 0.3 / step
        q[dofs] = np.clip(q[dofs] + dq, lo[dofs], hi[dofs])
    else:  # no convergence test passed: report the residual of the returned q
        x, _ = model.point_jacobian(torch.as_tensor(q, dtype=dt)[None], li, pl)
        x = x[0].detach().cpu().double().numpy()
        res = float(np.sqrt(np.mean(np.sum((tg - x) ** 2, axis=1))))
    return q, res


# ---------------------------------------------------------------------------- groove


#: Duration of one revolution of the groove experiment, seconds (a human pace).
GROOVE_PERIOD_S = 4.0


def groove(model, n_frames: int = 120, fps: float = 30.0, seed: int = 0) -> Motion:
    """The groove experiment: the right fingertip slides once around the circle.

    One revolution takes :data:`GROOVE_PERIOD_S` seconds whatever the clip length (the
    default 120 frames at 30 fps are exactly one revolution; a shorter clip covers an arc,
    a longer one rests at the end). The angle follows a smooth (minimum-jerk) speed profile
    from rest to rest; ``seed`` picks the starting angle. Only the four right-arm joints move.
    """
    names = list(model.joint_names)
    dofs = _index(names, ["r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow"])
    tip = _index(list(model.link_names), ["r_fingertip"])
    rng = np.random.default_rng(seed)
    theta0 = float(rng.uniform(0, 2 * np.pi))
    tau = np.clip(np.arange(n_frames) / (GROOVE_PERIOD_S * fps - 1.0), 0.0, 1.0)
    theta = theta0 + 2 * np.pi * minimum_jerk(tau)
    targets = groove_circle(theta)
    posture = np.zeros(len(names))
    posture[dofs] = [0.3, 0.2, 0.0, 1.3]
    q = posture.copy()
    # the first frame from a generic posture, then continuity from frame to frame
    q, _ = dls_ik(
        model,
        q,
        tip,
        np.zeros((1, 3)),
        targets[:1],
        dofs,
        q_posture=posture,
        tol=1e-7,
        posture_gain=0.5,
        max_iter=1000,
    )
    out = np.zeros((n_frames, len(names)))
    res = np.zeros(n_frames)
    for k in range(n_frames):
        q, res[k] = dls_ik(
            model,
            q,
            tip,
            np.zeros((1, 3)),
            targets[k : k + 1],
            dofs,
            q_posture=posture,
            posture_gain=0.5,
            tol=1e-6,
            max_iter=100,
        )
        out[k] = q
    return Motion(
        "groove",
        "upper_body",
        tuple(names),
        out,
        float(fps),
        target=(0.15, -0.05, 1.4),
        extent=1.3,
        info={
            "ik_residual_max_m": float(res.max()),
            "ik_residual_mean_m": float(res.mean()),
            "circle_centre_root": list(GROOVE_CENTRE),
            "circle_radius_m": GROOVE_RADIUS,
            "theta0": theta0,
        },
    )


# ---------------------------------------------------------------------------- twoarm


#: Duration of the two-arm motion, seconds: a shorter clip shows its beginning at the same pace.
TWOARM_DURATION_S = 6.0


def _keyframe_path(keys: np.ndarray, n_frames: int, fps: float, duration: float) -> np.ndarray:
    """Minimum-jerk segments through keyframes (K, D) spread evenly over ``duration`` seconds."""
    n_seg = len(keys) - 1
    s = np.clip(np.arange(n_frames) / (duration * fps - 1.0), 0.0, 1.0) * n_seg
    seg = np.minimum(s.astype(int), n_seg - 1)
    a = minimum_jerk(s - seg)[:, None]
    return keys[seg] * (1 - a) + keys[seg + 1] * a


def twoarm(model, n_frames: int = 180, fps: float = 30.0, seed: int = 0) -> Motion:
    """Both arms move in 3D and cross in front of the body (forearms pass in front of the torso
    and of each other), plus gentle head motion. Keyframes joined by minimum-jerk segments with
    small seeded sinusoidal perturbations, clipped inside the joint limits."""
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    arm = ["shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow"]
    _index(names, [f"{s}_{a}" for s in "rl" for a in arm])
    rng = np.random.default_rng(seed)
    # keyframes per arm: (flex, abd, rot, elbow). In each crossing one forearm lies across the chest
    # (behind) and the other across it, farther forward (in front); the front arm swings in and out
    # of the crossing with its forearm pointing forward (axial rotation reduced) while the back arm
    # holds, so the forearms pass in front of each other without touching.
    rest_r, rest_l = [0.25, 0.20, 0.00, 0.50], [0.20, 0.25, 0.00, 0.60]
    crossings = [  # (right, left, which arm is in front)
        ([1.28, 0.10, 1.18, 1.10], [0.74, 0.09, 1.24, 2.05], "r"),
        ([0.73, -0.39, 0.98, 2.00], [1.26, 0.10, 0.99, 1.55], "l"),
        ([1.36, 0.10, 1.18, 1.36], [0.84, 0.03, 0.98, 2.07], "r"),
    ]
    opens = [
        ([1.20, 0.35, 0.30, 1.00], [0.50, 0.30, 0.20, 1.20]),
        ([1.70, 0.60, 0.20, 0.90], [0.50, 0.50, 0.30, 1.20]),
        ([0.60, 0.50, 0.20, 1.00], [1.30, 0.40, 0.10, 1.10]),
    ]
    rk, lk = [rest_r], [rest_l]
    for (cr, cl, front), (orr, ol) in zip(crossings, opens):
        rk.append(orr)
        lk.append(ol)
        pre_r = [cr[0] + 0.15, cr[1] + 0.15, cr[2] - 0.9, cr[3]] if front == "r" else cr
        pre_l = [cl[0] + 0.15, cl[1] + 0.15, cl[2] - 0.9, cl[3]] if front == "l" else cl
        rk += [pre_r, cr, pre_r]
        lk += [pre_l, cl, pre_l]
    rk.append([0.30, 0.30, 0.20, 0.60])
    lk.append([0.25, 0.25, 0.10, 0.60])
    right, left = np.array(rk), np.array(lk)
    keys = np.zeros((len(right), len(names)))
    for k, a in enumerate(arm):
        keys[:, J[f"r_{a}"]] = right[:, k]
        keys[:, J[f"l_{a}"]] = left[:, k]
    keys += rng.normal(0, 0.03, size=keys.shape) * (keys != 0)
    q = _keyframe_path(keys, n_frames, fps, TWOARM_DURATION_S)
    t = np.arange(n_frames) / fps
    dur = max(t[-1], 1e-6)
    for j in range(len(names)):  # small smooth wobble
        q[:, j] += 0.03 * np.sin(2 * np.pi * rng.uniform(0.2, 0.6) * t + rng.uniform(0, 2 * np.pi))
    for nm, amp in (("neck_flex", 0.15), ("neck_rot", 0.3), ("neck_lat", 0.1)):
        if nm in J:
            ph = rng.uniform(0, 2 * np.pi)
            q[:, J[nm]] = amp * np.sin(2 * np.pi * 0.35 * t + ph) * minimum_jerk(t / min(dur, 1.0))
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    margin = 0.02 * (hi - lo)
    q = np.clip(q, lo + margin, hi - margin)
    return Motion(
        "twoarm",
        "upper_body",
        tuple(names),
        q,
        float(fps),
        info={"forearm_axis_clearance_min_m": forearm_clearance(model, q)},
    )


def forearm_clearance(model, q: np.ndarray) -> float:
    """Smallest distance between the two forearm axes (elbow to fingertip) over a trajectory (T, D)."""
    L = list(model.link_names)
    T = model.link_poses(torch.as_tensor(q, dtype=model.dtype)).detach().cpu().double().numpy()
    re, rt, le, lt = (
        T[:, L.index(n), :3, 3] for n in ("r_forearm", "r_fingertip", "l_forearm", "l_fingertip")
    )
    u = np.linspace(0.0, 1.0, 21)[None, :, None]
    A = re[:, None] + u * (rt - re)[:, None]
    B = le[:, None] + u * (lt - le)[:, None]
    return float(np.linalg.norm(A[:, :, None] - B[:, None, :], axis=-1).min())


# ---------------------------------------------------------------------------- head


def head(model, n_frames: int = 150, fps: float = 30.0, seed: int = 0) -> Motion:
    """Head motion of the rehabilitation case study: the subject nods (flexion), bends
    sideways and turns, with incommensurate rhythms, so the chin traces a 3D loop rather than
    a simple arc."""
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    dur = max(t[-1], 1e-6)
    env = minimum_jerk(t / min(0.8, dur))  # start at rest
    q = np.zeros((n_frames, len(names)))
    spec = {"neck_flex": (0.35, 1.0), "neck_lat": (0.18, 1.5), "neck_rot": (0.45, 0.5)}
    for nm, (amp, cyc) in spec.items():
        if nm not in J:
            continue
        ph = rng.uniform(0, 2 * np.pi)
        a = amp * rng.uniform(0.85, 1.15)
        w = 2 * np.pi * cyc * rng.uniform(0.9, 1.1) / dur
        q[:, J[nm]] = a * env * (np.sin(w * t + ph) - np.sin(ph))
    if "neck_flex" in J:  # a feeding motion: a forward-down bias
        q[:, J["neck_flex"]] += 0.15 * env
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    q = np.clip(q, lo, hi)
    return Motion(
        "head", "head_neck", tuple(names), q, float(fps), target=(0.03, 0.0, 1.62), extent=0.7, info={}
    )


# ---------------------------------------------------------------------------- dispatch

def acquire(model, n_frames: int = 150, fps: float = 30.0, seed: int = 0) -> Motion:
    """The modelling protocol: arms apart from the body and moving through their range, head turning.

    Keyframes (both arms alike, seeded small perturbations) joined by minimum-jerk segments over
    the whole clip (150 frames at 30 fps by default: about a second per movement; fewer frames
    play it faster): arms abducted with straight elbows, elbows flexed, arms raised forward and
    rotated, back out; the neck turns left and right and nods. Every arm keyframe holds the upper
    arm at least 0.5 rad away from the torso, so each part shows its own outline in the front view.
    """
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    arm = ["shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow"]
    _index(names, [f"{s}_{a}" for s in "rl" for a in arm])
    rng = np.random.default_rng(seed)
    arm_keys = np.array(  # (flex, abd, rot, elbow)
        [
            [0.10, 0.55, 0.00, 0.20],
            [0.00, 1.20, 0.00, 0.10],
            [0.00, 1.20, 0.60, 1.40],
            [0.80, 0.90, -0.40, 0.60],
            [0.40, 0.70, 0.80, 1.60],
            [0.10, 1.00, 0.00, 0.30],
        ]
    )
    neck = {"neck_rot": [0.0, 0.7, -0.7, 0.0, 0.5, 0.0], "neck_flex": [0.0, 0.3, 0.3, -0.3, 0.0, 0.2]}
    keys = np.zeros((len(arm_keys), len(names)))
    for k, a in enumerate(arm):
        keys[:, J[f"r_{a}"]] = arm_keys[:, k]
        keys[:, J[f"l_{a}"]] = arm_keys[:, k]
    for nm, vals in neck.items():
        if nm in J:
            keys[:, J[nm]] = vals
    keys += rng.normal(0, 0.03, size=keys.shape) * (keys != 0)
    q = _keyframe_path(keys, n_frames, fps, max(n_frames / fps, 1e-6))
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    margin = 0.02 * (hi - lo)
    q = np.clip(q, lo + margin, hi - margin)
    return Motion("acquire", "upper_body", tuple(names), q, float(fps))


_DEFAULT_FRAMES = {"groove": 120, "twoarm": 180, "head": 150, "mocap": 150, "acquire": 150, "fullbody": 150,
                   "walk": 150}  # fmt: skip
_DEFAULT_FPS = {"groove": 30.0, "twoarm": 30.0, "head": 30.0, "mocap": 50.0, "acquire": 30.0, "fullbody": 50.0,
                "walk": 30.0}  # fmt: skip


def make_motion(
    name: str, model, *, n_frames: int | None = None, fps: float | None = None, seed: int = 0
) -> Motion:
    """Build protocol ``name`` for ``model`` (see :data:`PROTOCOLS`).

    Raises:
        ConfigError: unknown protocol or a non-positive frame count / rate.
    """
    from torchtrack.errors import ConfigError

    if name not in PROTOCOLS:
        raise ConfigError(None, f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")
    n = _DEFAULT_FRAMES[name] if n_frames is None else int(n_frames)
    f = _DEFAULT_FPS[name] if fps is None else float(fps)
    if n < 1:
        raise ConfigError(None, f"frames must be >= 1, got {n}")
    if not f > 0:
        raise ConfigError(None, f"fps must be > 0, got {f}")
    if name == "groove":
        return groove(model, n, f, seed)
    if name == "twoarm":
        return twoarm(model, n, f, seed)
    if name == "head":
        return head(model, n, f, seed)
    if name == "acquire":
        return acquire(model, n, f, seed)
    if name == "fullbody":
        from torchtrack.synth.fullbody import full_body_serve

        return full_body_serve(model, n, f, seed)
    if name == "walk":
        from torchtrack.synth.walk import walk

        return walk(model, n, f, seed)
    from torchtrack.synth.mocap import tennis_serve

    return tennis_serve(model, n, f, seed)
