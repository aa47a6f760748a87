"""Whole-body motion for synthetic sessions: the tennis serve's every marker retargeted to the
full-body model (``assets/full_body``), pelvis and legs included.

The clip's Plug-in-Gait markers give, per frame:

* the **pelvis** frame (ISB convention: origin between the anterior iliac spines LASI/RASI,
  y to the left, x forward, z up) and the **hip joint centres** by the regression of
  Harrington et al. (J. Biomech. 40, 2007: ``x = -0.24 PD - 9.9 mm``,
  ``y = +/-(0.33 PW + 7.3 mm)``, ``z = -0.30 PW - 10.9 mm`` with PW the distance between the
  anterior spines and PD the depth from their mid-point to the posterior spines');
* **knee and ankle centres** half a joint width medial of the lateral KNE and ANK markers, and
  the **foot** direction from the heel (HEE) to the toe (TOE) marker;
* the **thorax** frame (C7, CLAV, STRN, T10), whose rotation from the pelvis, taken relative to
  its mean over the first half second, drives the lumbar joints; the arms and the neck follow
  as in :mod:`torchtrack.synth.mocap`, and the forearm's pronation follows the wrist bar
  (WRA on the thumb side, WRB on the little-finger side).

Segment directions are re-scaled to the model's own lengths. The pelvis moves as the markers'
pelvis does, its travel scaled by the ratio of the model's leg length to the subject's, so that
the feet stay on the floor; the clip is turned about the vertical and centred so that the
subject faces +x at the start and stays near the middle of the working volume. The legs are
fitted frame after frame by box-constrained Levenberg-Marquardt (the knee, the ankle, the heel
and the toe of each side), warm-started at the previous frame. Residuals are reported in
:attr:`~torchtrack.synth.protocols.Motion.info`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchtrack.synth.mocap import (
    _head_frames,
    _interp,
    _track_arm,
    _unit,
    _window,
    arm_directions,
    clean_stretch,
    default_mocap_path,
    read_c3d,
    serve_peak,
    solve_arms,
    solve_neck,
    thorax_frames,
)
from torchtrack.synth.protocols import Motion

__all__ = ["pelvis_frames", "hip_centres", "lumbar_angles", "root_angles", "full_body_serve", "FULL_BODY_MARKERS"]

#: The markers the whole-body protocol reads (Plug-in-Gait names, without the subject prefix).
FULL_BODY_MARKERS = (
    "LASI", "RASI", "LPSI", "RPSI", "C7", "CLAV", "STRN", "T10", "LFHD", "RFHD", "LBHD", "RBHD",
    *(f"{s}{m}" for s in "RL" for m in ("SHO", "ELB", "WRA", "WRB", "FIN", "KNE", "ANK", "HEE", "TOE")),
)  # fmt: skip

KNEE_HALF_WIDTH_M = 0.05  # lateral marker to knee centre (half a knee width plus the marker)
ANKLE_HALF_WIDTH_M = 0.04  # lateral malleolus marker to ankle centre
_LEG_WEIGHTS = np.array([1.0, 1.0, 0.5, 0.5])  # knee, ankle, heel, toe
_MAX_LEG_STEP_RAD = 0.3


def pelvis_frames(m: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """ISB pelvis frames: (R (F, 3, 3) pelvis-to-world, origin (F, 3) between the anterior spines)."""
    asis = 0.5 * (m["LASI"] + m["RASI"])
    psis = 0.5 * (m["LPSI"] + m["RPSI"])
    left = _unit(m["LASI"] - m["RASI"])
    fwd = asis - psis
    fwd = _unit(fwd - np.sum(fwd * left, -1, keepdims=True) * left)
    return np.stack([fwd, left, np.cross(fwd, left)], axis=-1), asis


def hip_centres(m: dict[str, np.ndarray], R: np.ndarray, origin: np.ndarray) -> dict[str, np.ndarray]:
    """Hip joint centres (world, (F, 3) per side "r", "l") by Harrington et al.'s regression."""
    pw = np.linalg.norm(m["LASI"] - m["RASI"], axis=-1).mean()
    pd = np.linalg.norm(0.5 * (m["LASI"] + m["RASI"]) - 0.5 * (m["LPSI"] + m["RPSI"]), axis=-1).mean()
    out = {}
    for side, sy in (("r", -1.0), ("l", 1.0)):
        local = np.array([-0.24 * pd - 0.0099, sy * (0.33 * pw + 0.0073), -0.30 * pw - 0.0109])
        out[side] = origin + R @ local
    return out


def root_angles(R: np.ndarray) -> np.ndarray:
    """(yaw, tilt, list) of ``R = Rz(yaw) Ry(tilt) Rx(list)`` (F, 3, 3) -> (F, 3); yaw unwrapped."""
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    tilt = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    lst = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    return np.stack([yaw, tilt, lst], axis=-1)


def lumbar_angles(R: np.ndarray) -> np.ndarray:
    """(flex, lat, rot) of ``R = Ry(flex) Rx(lat) Rz(rot)`` (F, 3, 3) -> (F, 3), the lumbar chain's order."""
    lat = np.arcsin(np.clip(-R[:, 1, 2], -1.0, 1.0))
    flex = np.arctan2(R[:, 0, 2], R[:, 2, 2])
    rot = np.arctan2(R[:, 1, 0], R[:, 1, 1])
    return np.stack([flex, lat, rot], axis=-1)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mean_rotation(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).mean().as_matrix()


def _leg_points(model, side: str) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Links, local points and rest positions (q = 0) of one leg's knee, ankle, heel and toe."""
    from torchtrack.errors import ModelError

    names = list(model.link_names)
    want = [f"{side}_knee_centre", f"{side}_ankle_centre", f"{side}_heel", f"{side}_toe", f"{side}_hip_centre"]
    missing = [w for w in want if w not in names]
    if missing:
        raise ModelError(None, f"model has no landmark links {missing} needed by the whole-body protocol")
    idx = [names.index(w) for w in want]
    lp0 = model.link_poses(torch.zeros(1, model.n_dof, dtype=model.dtype))[0].detach().cpu().double().numpy()
    return idx[:4], np.zeros((4, 3)), lp0[idx, :3, 3]


def full_body_serve(model, n_frames: int = 150, fps: float = 50.0, seed: int = 0, *, path=None) -> Motion:
    """The ``fullbody`` protocol: ``n_frames`` at ``fps`` around the fast serve, the whole body.

    ``n_frames * rate / fps`` beyond the clip's length is cut to the clip (1092 frames at 50 Hz
    is the whole clip). ``seed`` is unused (the motion is recorded).
    """
    del seed
    path = default_mocap_path() if path is None else Path(path)
    labels, xyz, rate = read_c3d(path)
    m, a = clean_stretch(path, labels, xyz, FULL_BODY_MARKERS)
    n_src = len(m["LASI"])
    n_frames = int(min(n_frames, np.floor((n_src - 1) * fps / rate) + 1))
    peak, speed = serve_peak(m, rate)
    s = _window(n_src, n_frames, rate, fps, peak)
    n0 = max(1, int(round(0.5 * rate)))

    # the lab turned about the vertical so that the subject faces +x at the window's start
    R_pel, o_pel = pelvis_frames(m)
    yaw0 = float(root_angles(R_pel[int(s[0]) : int(s[0]) + n0])[:, 0].mean())
    turn = _rz(-yaw0)
    m = {n: v @ turn.T for n, v in m.items()}
    R_pel, o_pel = pelvis_frames(m)
    hjc = hip_centres(m, R_pel, o_pel)
    R_th, _ = thorax_frames(m)
    lateral = {"r": -R_pel[:, :, 1], "l": R_pel[:, :, 1]}
    knee = {sd: m[f"{sd.upper()}KNE"] - KNEE_HALF_WIDTH_M * lateral[sd] for sd in "rl"}
    ankle = {sd: m[f"{sd.upper()}ANK"] - ANKLE_HALF_WIDTH_M * lateral[sd] for sd in "rl"}

    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    need = ["pelvis_tx", "pelvis_ty", "pelvis_tz", "pelvis_yaw", "pelvis_tilt", "pelvis_list",
            "lumbar_flex", "lumbar_lat", "lumbar_rot"]  # fmt: skip
    absent = [n for n in need if n not in J]
    if absent:
        from torchtrack.errors import ModelError

        raise ModelError(None, f"model has no joints {absent} needed by the whole-body protocol")
    dt = model.dtype
    lp0 = model.link_poses(torch.zeros(1, len(names), dtype=dt))[0].detach().cpu().double().numpy()
    lnames = list(model.link_names)
    pelvis0 = lp0[lnames.index("pelvis"), :3, 3]
    model_leg = {}
    for sd in "rl":
        _, _, rest = _leg_points(model, sd)
        model_leg[sd] = np.linalg.norm(rest[4] - rest[0]) + np.linalg.norm(rest[0] - rest[1])
    subj_leg = np.mean([np.linalg.norm(hjc[sd] - knee[sd], axis=1).mean()
                        + np.linalg.norm(knee[sd] - ankle[sd], axis=1).mean() for sd in "rl"])  # fmt: skip
    scale = float(np.mean(list(model_leg.values())) / subj_leg)

    # the root: the mid-point of the hip centres, scaled and centred; the pelvis orientation
    mid = 0.5 * (hjc["r"] + hjc["l"])
    win_mid = _interp(mid, s)
    centre = win_mid[:, :2].mean(axis=0)
    out = np.zeros((n_frames, len(names)))
    root_pos = scale * win_mid
    root_pos[:, :2] -= scale * centre
    out[:, J["pelvis_tx"]] = root_pos[:, 0] - pelvis0[0]
    out[:, J["pelvis_ty"]] = root_pos[:, 1] - pelvis0[1]
    out[:, J["pelvis_tz"]] = root_pos[:, 2] - pelvis0[2]
    # rotations are interpolated as matrices re-orthonormalised (the window's steps are small)
    R_pel_w = _orthonormal(_interp(R_pel, s))
    ang = root_angles(R_pel_w)
    for c, n in enumerate(("pelvis_yaw", "pelvis_tilt", "pelvis_list")):
        out[:, J[n]] = ang[:, c]

    # the lumbar joints: the thorax in the pelvis, relative to its neutral (first half second)
    R_rel = np.einsum("fji,fjk->fik", R_pel, R_th)
    R_ref = _mean_rotation(R_rel[int(s[0]) : int(s[0]) + n0])
    D_lumbar = _orthonormal(_interp(np.einsum("fij,kj->fik", R_rel, R_ref), s))
    lum = lumbar_angles(D_lumbar)
    for c, n in enumerate(("lumbar_flex", "lumbar_lat", "lumbar_rot")):
        out[:, J[n]] = lum[:, c]
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    finite = np.isfinite(lo) & np.isfinite(hi)
    out[:, finite] = np.clip(out[:, finite], lo[finite], hi[finite])

    # arms and neck in the model's torso frame: the markers' thorax frame turned by R_ref
    thorax = arm_directions(m, R_th, s, "rl")
    directions = {sd: tuple(_unit(d @ R_ref.T) for d in v) for sd, v in thorax.items()}
    arm_q = np.zeros_like(out)
    res_arm = solve_arms(model, directions, arm_q)
    arm_cols = [J[f"{sd}_{x}"] for sd in "rl" for x in ("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow")]
    out[:, arm_cols] = arm_q[:, arm_cols]
    pron = _pronation(model, m, R_th, R_ref, s, out)
    for sd in "rl":
        if f"{sd}_pronation" in J:
            j = J[f"{sd}_pronation"]
            out[:, j] = np.clip(pron[sd], lo[j], hi[j])
    R_hd = _head_frames(m)
    R_head = np.einsum("fji,fjk->fik", R_th, R_hd)
    R_href = _mean_rotation(R_head[int(s[0]) : int(s[0]) + n0])
    D_head = _orthonormal(_interp(np.einsum("fij,kj->fik", R_head, R_href), s))
    res_head = solve_neck(model, D_head, out)

    # the legs, in the pelvis frame, re-scaled to the model's segments
    res_leg = np.zeros((n_frames, 2))
    for si, sd in enumerate("rl"):
        links, lpts, rest = _leg_points(model, sd)
        H = rest[4]
        Lt, Ls = np.linalg.norm(rest[4] - rest[0]), np.linalg.norm(rest[0] - rest[1])
        heel_l, toe_l = rest[2] - rest[1], rest[3] - rest[1]  # in the foot frame at q = 0

        def pelvis_local(v):
            return np.einsum("fji,fj->fi", R_pel, v - o_pel)

        hk = _unit(_interp(pelvis_local(knee[sd]) - pelvis_local(hjc[sd]), s))
        ka = _unit(_interp(pelvis_local(ankle[sd]) - pelvis_local(knee[sd]), s))
        fx = _unit(_interp(pelvis_local(m[f"{sd.upper()}TOE"]) - pelvis_local(m[f"{sd.upper()}HEE"]), s))
        fz = -ka - np.sum(-ka * fx, -1, keepdims=True) * fx  # towards the knee, square to the foot
        fz = _unit(fz)
        Rf = np.stack([fx, np.cross(fz, fx), fz], axis=-1)
        k_t = H + Lt * hk
        a_t = k_t + Ls * ka
        tg = np.stack([k_t, a_t, a_t + Rf @ heel_l, a_t + Rf @ toe_l], axis=1)  # (F, 4, 3)
        dofs = [J[f"{sd}_{x}"] for x in ("hip_flex", "hip_abd", "hip_rot", "knee", "ankle")]
        res_leg[:, si] = _solve_leg(model, links, lpts, tg, dofs, lo, hi, out)

    # the floor: the feet's lowest points rest on z = 0 in most frames (their tenth percentile)
    T = model.link_poses(torch.as_tensor(out, dtype=dt)).detach().cpu().double().numpy()
    feet = [lnames.index(f"{sd}_{p}") for sd in "rl" for p in ("heel", "toe")]
    lift = -float(np.percentile(T[:, feet, 2, 3].min(axis=1), 10.0))
    out[:, J["pelvis_tz"]] += lift
    info = {
        "source": str(path),
        "floor_lift_m": lift,
        "source_rate_hz": rate,
        "source_frames": [int(a + s[0]), int(a + s[-1])],
        "serve_peak_frame": int(a + peak),
        "serve_peak_wrist_speed_mps": float(speed[peak]),
        "leg_scale": scale,
        "ik_residual_arm_rms_m": float(np.sqrt(np.mean(res_arm**2))),
        "ik_residual_leg_rms_m": float(np.sqrt(np.mean(res_leg**2))),
        "ik_residual_leg_max_m": float(res_leg.max()),
        "ik_residual_head_max_rad": float(res_head.max()),
    }
    reach = root_pos[:, :2]
    spread = float(np.max(np.linalg.norm(reach - reach.mean(0), axis=1))) if n_frames else 0.0
    target = (float(reach[:, 0].mean()), float(reach[:, 1].mean()), 1.05)
    return Motion("fullbody", "full_body", tuple(names), out, float(fps), root_xyz=(0.0, 0.0, 0.0),
                  target=target, extent=2.0 * (spread + 1.15), distance=3.0, info=info)  # fmt: skip


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotations (F, 3, 3) of interpolated matrices (SVD)."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    return u @ vt


def _pronation(model, m, R_th, R_ref, s, q: np.ndarray) -> dict[str, np.ndarray]:
    """Per side, the forearm rotation that turns the model's thumb side (+x of the forearm at
    pronation 0) onto the wrist bar's direction (WRB -> WRA), about the forearm's axis."""
    names = list(model.link_names)
    out = {}
    qq = torch.as_tensor(q, dtype=model.dtype)
    T = model.link_poses(qq).detach().cpu().double().numpy()
    torso = names.index("torso")
    for sd in "rl":
        bar = np.einsum("ij,fkj,fk->fi", R_ref, R_th, m[f"{sd.upper()}WRA"] - m[f"{sd.upper()}WRB"])
        bar = _interp(bar, s)
        fa = names.index(f"{sd}_forearm")
        R_f = np.einsum("fji,fjk->fik", T[:, torso, :3, :3], T[:, fa, :3, :3])  # forearm in torso
        local = np.einsum("fji,fj->fi", R_f, bar)
        ang = np.unwrap(np.arctan2(local[:, 1], local[:, 0]))
        axis_sign = 1.0 if sd == "r" else -1.0  # pronation turns about +z (right), -z (left)
        out[sd] = axis_sign * ang
    return out


def _solve_leg(model, links, lpts, tg, dofs, lo, hi, out: np.ndarray) -> np.ndarray:
    """Fit one leg's joints frame after frame (warm start, trust box); writes ``out``; returns
    the (F,) RMS residual of the knee and ankle targets in metres.

    The targets are in the frame of the model at q = 0 (root and trunk at rest), like the arms'.
    """
    dofs = np.asarray(dofs)
    lo_a, hi_a = lo[dofs], hi[dofs]
    base = np.zeros(len(lo))
    res = np.zeros(len(tg))
    prev = None
    for k in range(len(tg)):
        if prev is None:
            best = None
            for seed in (np.zeros(len(dofs)), np.array([0.3, 0.0, 0.0, 0.6, 0.0]), np.array([-0.3, 0, 0, 0.2, 0])):
                qq = base.copy()
                qq[dofs] = np.clip(seed, lo_a, hi_a)
                qq, r = _track_arm(model, qq, links, lpts, tg[k], dofs, _LEG_WEIGHTS, lo_a, hi_a, reg=1e-3,
                                   n_iter=60, tol=1e-6)
                if best is None or r < best[1]:
                    best = (qq, r)
            qq = best[0]
        else:
            qq = base.copy()
            qq[dofs] = prev
            qq, _ = _track_arm(model, qq, links, lpts, tg[k], dofs, _LEG_WEIGHTS,
                               np.maximum(lo_a, prev - _MAX_LEG_STEP_RAD), np.minimum(hi_a, prev + _MAX_LEG_STEP_RAD),
                               reg=1e-3, n_iter=25, tol=1e-6)  # fmt: skip
        prev = qq[dofs].copy()
        out[k, dofs] = prev
        x, _ = model.point_jacobian(torch.as_tensor(qq, dtype=model.dtype)[None], links[:2], lpts[:2])
        x = x[0].detach().cpu().double().numpy()
        res[k] = float(np.sqrt(np.mean(np.sum((x - tg[k, :2]) ** 2, axis=1))))
    return res
