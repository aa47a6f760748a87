"""A walk for synthetic whole-body sessions: normal gait on a circle, from published joint-angle curves.

The sagittal angles of the hip, knee and ankle over the gait cycle are periodic cubic splines
through the characteristic values of normal adult walking tabulated by Perry & Burnfield
(*Gait Analysis: Normal and Pathological Function*, 2nd ed., SLACK, 2010, chapters 5 to 7),
at the phases where the book gives them (percent of the cycle from the right initial contact):

* **hip**: 20 degrees of flexion at initial contact, extending to 10 degrees of extension at
  the end of terminal stance (50 %), neutral at toe-off (62 %), 25 degrees of flexion in mid
  swing (87 %);
* **knee**: 5 degrees at initial contact, 18 in loading response (12 %), 5 in terminal
  stance (40 %), 40 at toe-off, 60 in initial swing (73 %);
* **ankle** (dorsiflexion positive): 0 at initial contact, -5 in loading response (7 %),
  10 at the end of terminal stance (48 %), -15 at toe-off, 0 from mid swing on;
* the **pelvis** rotates by +/-5 degrees (the swinging side forward) and drops by up to
  4 degrees on the swinging side; the **thorax** counter-rotates, the **arms** swing with the
  opposite leg (+/-15 degrees at the shoulder, the elbow flexed 15 to 35 degrees).

The left side follows the same curves half a cycle later. The gait cycle lasts
:data:`CYCLE_S`. Nothing prescribes the pelvis's position: it follows from the legs, keeping
the stance foot's lowest point (heel early in stance, toe late) where it was on the floor
and the lowest foot point at floor height, so the feet are planted and do not slide, while
the pelvis's yaw turns steadily (:data:`TURN_RATE`) so that the subject walks a circle
about the middle of the working volume, through more than half a turn in five seconds.
The rig stands 3 m from the middle. The foot is rigid (no toe joint), so at toe-off its toe
tip dips below the floor by a few centimetres where a real foot's toes bend.
"""

from __future__ import annotations

import numpy as np
import torch

from torchtrack.synth.protocols import Motion

__all__ = ["walk", "gait_angles", "contact_points", "CYCLE_S", "TURN_RATE", "BALL_FRACTION"]

#: Duration of one gait cycle (a cadence of 109 steps per minute).
CYCLE_S = 1.1
#: Pelvis yaw rate of the circle walked, rad/s.
TURN_RATE = 1.4
#: The ball of the foot (metatarsal heads), as a fraction of the way from the ankle to the toe tip.
BALL_FRACTION = 0.68

# (percent of the gait cycle, degrees) through which the periodic splines pass (see the module notes)
_HIP = [(0, 20), (15, 17), (50, -10), (62, 0), (73, 15), (87, 25), (100, 20)]
_KNEE = [(0, 5), (12, 18), (40, 5), (50, 8), (62, 40), (73, 60), (87, 25), (100, 5)]
_ANKLE = [(0, 0), (7, -5), (30, 4), (48, 10), (62, -15), (73, -5), (87, 0), (100, 0)]
_PELVIS_ROT = [(0, 5), (50, -5), (100, 5)]  # + : the right side forward
_PELVIS_LIST = [(0, 0), (15, -4), (50, 0), (65, 4), (100, 0)]  # + : the left hip up


def _curve(keys, phase: np.ndarray) -> np.ndarray:
    """A periodic cubic spline through ``keys`` (percent, degrees) at ``phase`` (cycles), in radians."""
    from scipy.interpolate import CubicSpline

    x, y = (np.array(v, dtype=np.float64) for v in zip(*keys))
    spline = CubicSpline(x / 100.0, y, bc_type="periodic")
    return np.radians(spline(np.mod(phase, 1.0)))


def gait_angles(phase: np.ndarray) -> dict[str, np.ndarray]:
    """The protocol's joint angles (radians) at gait-cycle phases ``phase`` (cycles from the right
    initial contact), by the model's joint names; the root's translation and yaw excluded."""
    out: dict[str, np.ndarray] = {}
    for side, shift in (("r", 0.0), ("l", 0.5)):
        p = phase - shift
        out[f"{side}_hip_flex"] = _curve(_HIP, p)
        out[f"{side}_knee"] = _curve(_KNEE, p)
        out[f"{side}_ankle"] = _curve(_ANKLE, p)
        out[f"{side}_hip_abd"] = np.radians(2.0) + 0.0 * p  # the feet a little apart
        # the arm swings with the opposite leg
        opposite = _curve(_HIP, p + 0.5) - np.radians(7.5)
        out[f"{side}_shoulder_flex"] = 0.6 * opposite
        out[f"{side}_shoulder_abd"] = np.radians(6.0) + 0.0 * p
        out[f"{side}_elbow"] = np.radians(25.0) + 0.4 * opposite
    rot = _curve(_PELVIS_ROT, phase)
    out["pelvis_list"] = _curve(_PELVIS_LIST, phase)
    out["lumbar_rot"] = -1.2 * rot  # the thorax turns against the pelvis
    out["_pelvis_rot"] = rot
    return out


def contact_points(model, q: np.ndarray) -> dict[str, np.ndarray]:
    """Per side ("r", "l"), the world positions (F, 3, 3) of the foot's heel, ball and toe landmarks at
    ``q`` (F, D), the root at the floor origin. The ball (where the foot rolls in terminal stance) lies
    :data:`BALL_FRACTION` of the way from the ankle to the toe tip, on the sole: the floor at rest."""
    lnames = list(model.link_names)
    rest = model.link_poses(torch.zeros(1, model.n_dof, dtype=model.dtype))[0].detach().cpu().double().numpy()
    T = model.link_poses(torch.as_tensor(q, dtype=model.dtype)).detach().cpu().double().numpy()
    out = {}
    for s in "rl":
        f, toe = lnames.index(f"{s}_foot"), lnames.index(f"{s}_toe")
        toe_local = rest[f, :3, :3].T @ (rest[toe, :3, 3] - rest[f, :3, 3])
        ball_local = np.array([BALL_FRACTION * toe_local[0], 0.0, -rest[f, 2, 3]])  # the sole: z = 0 at rest
        ball = T[:, f, :3, 3] + T[:, f, :3, :3] @ ball_local
        out[s] = np.stack([T[:, lnames.index(f"{s}_heel"), :3, 3], ball, T[:, toe, :3, 3]], axis=1)
    return out


def walk(model, n_frames: int = 150, fps: float = 30.0, seed: int = 0) -> Motion:
    """The ``walk`` protocol: normal gait on a circle (see the module notes); ``seed`` shifts the
    starting phase of the gait cycle."""
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    t = np.arange(n_frames) / float(fps)
    phase = t / CYCLE_S + (np.random.default_rng(seed).uniform() if seed else 0.0)
    ang = gait_angles(phase)
    q = np.zeros((n_frames, len(names)))
    for n, v in ang.items():
        if n in J:
            q[:, J[n]] = v
    q[:, J["pelvis_yaw"]] = TURN_RATE * t + ang["_pelvis_rot"]
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    fin = np.isfinite(lo) & np.isfinite(hi)
    q[:, fin] = np.clip(q[:, fin], lo[fin], hi[fin])
    # the pelvis's position: the carrying foot stays planted, its lowest point on the floor
    pts = contact_points(model, q)
    own = {"r": np.mod(phase, 1.0), "l": np.mod(phase - 0.5, 1.0)}
    carry = np.where((own["r"] >= 0.06) & (own["r"] < 0.56), 0, 1)  # each foot carries half the cycle
    pos = np.zeros((n_frames, 3))
    for k in range(n_frames):
        s = "rl"[int(carry[k])]
        c = int(np.argmin(pts[s][k, :, 2]))
        pos[k, 2] = -pts[s][k, c, 2]
        if k:
            s0 = "rl"[int(carry[k - 1])]
            c0 = int(np.argmin(pts[s0][k - 1, :, 2]))  # the contact the last frame stood on
            pos[k, :2] = pos[k - 1, :2] - (pts[s0][k, c0, :2] - pts[s0][k - 1, c0, :2])
    pos[:, :2] -= pos[:, :2].mean(axis=0)
    q[:, J["pelvis_tx"]] += pos[:, 0]
    q[:, J["pelvis_ty"]] += pos[:, 1]
    q[:, J["pelvis_tz"]] += pos[:, 2]
    spread = float(np.linalg.norm(pos[:, :2], axis=1).max()) if n_frames else 0.0  # the body's centre from the target
    step = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) * fps if n_frames > 1 else np.zeros(1)
    info = {
        "source": "Perry & Burnfield (2010), Gait Analysis: Normal and Pathological Function, 2nd ed.",
        "cycle_s": CYCLE_S,
        "turn_rate_rad_s": TURN_RATE,
        "mean_speed_m_s": float(step.mean()),
        "yaw_turned_rad": float(q[-1, J["pelvis_yaw"]] - q[0, J["pelvis_yaw"]]),
        "path_radius_m": spread,
    }
    return Motion("walk", "full_body", tuple(names), q, float(fps), root_xyz=(0.0, 0.0, 0.0),
                  target=(0.0, 0.0, 0.95), extent=2.0 * (spread + 0.95), distance=3.0, info=info)  # fmt: skip
