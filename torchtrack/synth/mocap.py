"""Real motion for synthetic sessions: a marker-based tennis serve retargeted to the model.

The clip (``tennis_serve.c3d``, 50 Hz, Plug-in-Gait markers prefixed ``Derrick:``) is read
with ezc3d. Short gaps (NaN) are interpolated linearly and the clip is cut to its longest
clean stretch. Per frame:

* a thorax frame is built from C7, CLAV, STRN and T10 (x forward, y left, z up);
* the right (and, when its markers are clean, the left) shoulder, elbow, wrist (mid of the
  two wrist markers) and finger markers are expressed in it, turned into segment directions
  and re-scaled to the model's own segment lengths, giving target positions of the model's
  elbow, wrist and fingertip;
* the head orientation (LFHD RFHD LBHD RBHD) relative to the thorax, taken relative to its
  mean over the clip's first half second, drives the neck joints;
* the arm joints are fitted over the whole clip so that they stay continuous (see
  :func:`_solve_arm`: local minima per frame, a dynamic-programming choice among them, and a
  trust-box tracking pass of at most :data:`MAX_ARM_STEP_RAD` per frame); a small
  least-squares problem fits the neck.

The fit residuals are reported in :attr:`Motion.info`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from torchtrack.errors import SessionError
from torchtrack.synth.protocols import Motion

__all__ = [
    "default_mocap_path", "read_c3d", "fill_gaps", "longest_clean", "clean_stretch", "serve_peak", "thorax_frames",
    "arm_directions", "solve_arms", "solve_neck", "tennis_serve",
]

_PREFIX = "Derrick:"


def default_mocap_path() -> Path:
    """The tennis-serve clip: in ``$TORCHTRACK_MOCAP_DIR`` when set, else the copy the package carries
    (``torchtrack/data/mocap``, with its licence)."""
    name = "tennis_serve.c3d"
    cands = []
    if os.environ.get("TORCHTRACK_MOCAP_DIR"):
        cands.append(Path(os.environ["TORCHTRACK_MOCAP_DIR"]) / name)
    cands.append(Path(__file__).resolve().parents[1] / "data" / "mocap" / name)
    for c in cands:
        if c.is_file():
            return c
    return cands[0]


def read_c3d(path: str | os.PathLike) -> tuple[list[str], np.ndarray, float]:
    """Read marker trajectories.

    Returns:
        (labels without the subject prefix, points (F, M, 3) in metres with NaN gaps, rate in Hz).

    Raises:
        SessionError: the file is missing or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise SessionError(path, "motion-capture file not found (set TORCHTRACK_MOCAP_DIR)")
    try:
        import ezc3d

        c = ezc3d.c3d(str(path))
        pts = np.asarray(c["data"]["points"], dtype=np.float64)
        labels = [str(s).split(":", 1)[-1] for s in c["parameters"]["POINT"]["LABELS"]["value"]]
        rate = float(np.asarray(c["parameters"]["POINT"]["RATE"]["value"]).ravel()[0])
        units = str(c["parameters"]["POINT"].get("UNITS", {}).get("value", ["m"])[0]).strip()
    except Exception as exc:  # ezc3d raises plain RuntimeErrors
        raise SessionError(path, f"cannot read C3D file ({exc})") from None
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (F, M, 3)
    if units == "mm":
        xyz *= 1e-3
    xyz[np.all(xyz == 0, axis=2)] = np.nan  # some writers mark gaps with zeros
    return labels, xyz, rate


def fill_gaps(x: np.ndarray, max_gap: int = 10) -> np.ndarray:
    """Linearly interpolate interior NaN runs of at most ``max_gap`` frames.

    Args:
        x: (F, ...) trajectory, NaN where missing.

    Returns:
        (F, ...) a copy with short interior gaps filled.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    flat = x.reshape(len(x), -1)
    for j in range(flat.shape[1]):
        col = flat[:, j]
        bad = np.isnan(col)
        if not bad.any() or bad.all():
            continue
        good = np.flatnonzero(~bad)
        idx = np.flatnonzero(bad)
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        for r in runs:
            if r[0] > good[0] and r[-1] < good[-1] and len(r) <= max_gap:
                col[r] = np.interp(r, good, col[good])
    return flat.reshape(x.shape)


def longest_clean(ok: np.ndarray) -> tuple[int, int]:
    """(start, stop) of the longest run of True in a (F,) boolean array (stop exclusive)."""
    ok = np.asarray(ok, dtype=bool)
    best, cur = (0, 0), None
    for i, v in enumerate(np.append(ok, False)):
        if v and cur is None:
            cur = i
        elif not v and cur is not None:
            if i - cur > best[1] - best[0]:
                best = (cur, i)
            cur = None
    return best


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def thorax_frames(m: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Thorax frames from C7, CLAV, STRN, T10 (x forward, y left, z up).

    Args:
        m: marker name -> (F, 3).

    Returns:
        (R (F, 3, 3) thorax-to-world rotations, origin (F, 3)).
    """
    up = _unit(0.5 * (m["C7"] + m["CLAV"]) - 0.5 * (m["T10"] + m["STRN"]))
    fwd = 0.5 * (m["CLAV"] + m["STRN"]) - 0.5 * (m["C7"] + m["T10"])
    fwd = _unit(fwd - np.sum(fwd * up, -1, keepdims=True) * up)
    left = np.cross(up, fwd)
    return np.stack([fwd, left, up], axis=-1), 0.5 * (m["C7"] + m["CLAV"])


def _head_frames(m: dict[str, np.ndarray]) -> np.ndarray:
    fwd = _unit(0.5 * (m["LFHD"] + m["RFHD"]) - 0.5 * (m["LBHD"] + m["RBHD"]))
    left = 0.5 * (m["LFHD"] + m["LBHD"]) - 0.5 * (m["RFHD"] + m["RBHD"])
    left = _unit(left - np.sum(left * fwd, -1, keepdims=True) * fwd)
    return np.stack([fwd, left, np.cross(fwd, left)], axis=-1)


def _arm_links(model, side: str) -> tuple[list[int], np.ndarray]:
    """Links and local points at the model's shoulder, elbow, wrist and fingertip of one side.

    The shoulder and elbow are the origins of the child links of ``<side>_shoulder_flex`` and
    ``<side>_elbow``; the wrist is the origin of the first link between the elbow and the
    fingertip that lies away from the elbow (else a point on the forearm's line).

    Returns:
        (link indices (4,), points (4, 3) in those links' frames).
    """
    from torchtrack.errors import ModelError

    names = list(model.link_names)
    child = {j.name: j.child for j in model.description.joints}
    tip = f"{side}_fingertip"
    for need in (f"{side}_shoulder_flex", f"{side}_elbow"):
        if need not in child:
            raise ModelError(None, f"model has no joint {need} needed by the mocap protocol")
    if tip not in names:
        raise ModelError(None, f"model has no link {tip} needed by the mocap protocol")
    sh, el, ti = (
        names.index(child[f"{side}_shoulder_flex"]),
        names.index(child[f"{side}_elbow"]),
        names.index(tip),
    )
    chain = []
    k = int(model.parent_index[ti])
    while k >= 0 and k != el:
        chain.append(k)
        k = int(model.parent_index[k])
    lp0 = model.link_poses(torch.zeros(1, model.n_dof, dtype=model.dtype))[0].detach().cpu().double().numpy()
    pts = np.zeros((4, 3))
    wrist = None
    for k in reversed(chain):  # closest to the elbow first
        if np.linalg.norm(lp0[k, :3, 3] - lp0[el, :3, 3]) > 0.05:
            wrist = k
            break
    if wrist is None:  # the hand has no frame of its own: a point on the elbow-fingertip line
        wrist = el
        d = lp0[ti, :3, 3] - lp0[el, :3, 3]
        pts[2] = lp0[el, :3, :3].T @ (d * (0.26 / 0.45))
    return [sh, el, wrist, ti], pts


def _arm_branches(du: np.ndarray, df: np.ndarray, side: str, rot_prev: float) -> list[np.ndarray]:
    """Closed-form (flex, abd, rot, elbow) candidates for upper-arm / forearm directions.

    For the assets' shoulder chain (flexion about -y, abduction about -x (right) / +x (left),
    axial rotation about z (right) / -z (left), elbow about -y; the left arm is the mirror
    image of the right one) the upper-arm direction is
    ``u = (cos a sin f, -sin a, -cos a cos f)`` for the right arm, which has two solutions
    ``(f, a)`` and ``(f + pi, pi - a)``. The results seed the numerical fit, which checks them.
    """
    m = np.array([1.0, -1.0, 1.0]) if side == "l" else np.ones(3)
    u, f = du * m, df * m
    out = []
    a0 = float(np.arcsin(np.clip(-u[1], -1, 1)))
    for a in (a0, np.pi - a0):
        ca = np.cos(a)
        if abs(ca) < 1e-6:
            fl = 0.0
        else:
            fl = float(np.arctan2(u[0] / ca, -u[2] / ca))
        fl = (fl + np.pi) % (2 * np.pi) - np.pi
        if fl < -1.5:
            fl += 2 * np.pi
        a = (a + np.pi) % (2 * np.pi) - np.pi
        c, s_ = np.cos(-fl), np.sin(-fl)
        Ry = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
        c, s_ = np.cos(-a), np.sin(-a)
        Rx = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
        fl_local = (Ry @ Rx).T @ f
        beta = float(np.arccos(np.clip(np.dot(u, f), -1, 1)))
        rot = float(np.arctan2(fl_local[1], fl_local[0])) if np.sin(beta) > 0.05 else rot_prev
        out.append(np.array([fl, a, rot, beta]))
    return out


#: Largest change of an arm joint between consecutive output frames, radians (the trust box of the
#: tracking IK; 0.3 rad per frame at 50 fps is 15 rad/s).
MAX_ARM_STEP_RAD = 0.3
_CONTINUITY_GAIN = 0.03  # metres of marker residual traded per radian of change from the previous frame
_ARM_WEIGHTS = np.array([1.0, 1.0, 0.3])  # elbow, wrist, fingertip


def _track_arm(
    model,
    q0: np.ndarray,
    links: list[int],
    points_local: np.ndarray,
    targets: np.ndarray,
    dofs: list[int],
    weights: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    reg: float,
    n_iter: int,
    ref: np.ndarray | None = None,
    damping: float = 1e-3,
    tol: float = 1e-7,
) -> tuple[np.ndarray, float]:
    """Box-constrained Levenberg-Marquardt IK of points on one arm with a continuity term.

    Minimises ``sum_k w_k |x_k(q) - t_k|^2 + reg^2 |q - q0|^2`` over ``dofs`` inside
    ``[lo, hi]`` (projected steps; a dof held at a bound by its gradient is frozen for that step);
    ``q0`` is replaced by ``ref`` (A,) in the regulariser when given.

    Args:
        model: ``BodyModel`` with ``point_jacobian``.
        q0: (D,) seed and continuity reference (the previous frame).
        links: (K,) links carrying the points; points_local: (K, 3).
        targets: (K, 3) in the model's root frame; weights: (K,).
        dofs: (A,) active joints; lo, hi: (A,) box (joint limits intersected with the trust box).

    Returns:
        (q (D,), unweighted RMS point residual in metres).
    """
    dt = getattr(model, "dtype", None) or torch.float64
    li = torch.as_tensor(np.asarray(links), dtype=torch.long)
    pl = torch.as_tensor(np.asarray(points_local, dtype=np.float64), dtype=dt)
    dofs = np.asarray(dofs)
    q = np.asarray(q0, dtype=np.float64).copy()
    q[dofs] = np.clip(q[dofs], lo, hi)
    ref = np.asarray(q0, dtype=np.float64)[dofs] if ref is None else np.asarray(ref, dtype=np.float64)
    sw = np.repeat(np.sqrt(weights), 3)
    eye = np.eye(len(dofs))

    def evaluate(qq):
        x, J = model.point_jacobian(torch.as_tensor(qq, dtype=dt)[None], li, pl)
        x = x[0].detach().cpu().double().numpy()
        J = J[0].detach().cpu().double().numpy()[:, :, dofs].reshape(-1, len(dofs))
        return x, J

    x, J = evaluate(q)
    for _ in range(n_iter):
        e = (targets - x).reshape(-1) * sw
        Jw = J * sw[:, None]
        g = Jw.T @ e + reg**2 * (ref - q[dofs])  # descent direction of the cost
        free = ~(((q[dofs] <= lo + 1e-12) & (g < 0)) | ((q[dofs] >= hi - 1e-12) & (g > 0)))
        if not free.any():
            break
        A = Jw.T @ Jw + (damping**2 + reg**2) * eye
        dq = np.zeros(len(dofs))
        dq[free] = np.linalg.solve(A[np.ix_(free, free)], g[free])
        step = np.max(np.abs(dq))
        if step > 0.3:
            dq *= 0.3 / step
        q[dofs] = np.clip(q[dofs] + dq, lo, hi)
        x, J = evaluate(q)
        if step < tol:
            break
    res = float(np.sqrt(np.mean(np.sum((targets - x) ** 2, axis=1))))
    return q, res


_BRANCH_SIGMA_M = 0.02  # residual scale of the branch selection
_BRANCH_JUMP_RAD = 0.15  # joint-change scale of the branch selection


def _solve_arm(model, links, lpts, tg, dofs, du, df, side, lo, hi) -> np.ndarray:
    """Temporally continuous arm IK over a clip.

    1. Per frame, local minima of the marker fit within the joint limits, seeded by the
       closed-form branches and by the previous frame's minima (so each minimum is followed).
    2. Dynamic programming picks one minimum per frame minimising
       ``sum (r_k / sigma)^2 + sum (|q_k - q_{k-1}| / s)^2``: branch switches only where the
       branch followed so far leaves the joint limits for long enough to be worth it.
    3. A forward tracking pass pulls towards the selected minima from the previous frame's
       solution inside a trust box of :data:`MAX_ARM_STEP_RAD`, so a switch becomes a ramp of a
       few frames (a larger residual there) instead of a jump.

    Args:
        tg: (F, 3, 3) targets of the elbow, wrist and fingertip; du, df: (F, 3) upper-arm and
            forearm directions; lo, hi: (D,) joint limits.

    Returns:
        (F, A) joint values of ``dofs``.
    """
    dofs = np.asarray(dofs)
    n = len(tg)
    base = np.zeros(len(lo))
    lo_a, hi_a = lo[dofs], hi[dofs]

    def fit(seed, k, n_iter):
        qq = base.copy()
        qq[dofs] = seed
        qq, r = _track_arm(model, qq, links, lpts, tg[k], dofs, _ARM_WEIGHTS, lo_a, hi_a, reg=1e-3,
                           n_iter=n_iter, tol=1e-5)
        return qq[dofs], r

    cands: list[list[tuple[np.ndarray, float]]] = []
    for k in range(n):
        seeds = [(np.clip(b, lo_a, hi_a), 40) for b in _arm_branches(du[k], df[k], side, 0.0)]
        if k == 0:
            seeds.append((np.clip(np.zeros(len(dofs)), lo_a, hi_a), 40))
        else:
            seeds += [(c, 15) for c, _ in cands[-1]]
        found: list[tuple[np.ndarray, float]] = []
        for sd_, it in seeds:
            qa, r = fit(sd_, k, it)
            for i, (qb, rb) in enumerate(found):
                if np.max(np.abs(qa - qb)) < 0.05:
                    if r < rb:
                        found[i] = (qa, r)
                    break
            else:
                found.append((qa, r))
        found.sort(key=lambda c: c[1])
        cands.append(found[:4])
    # Viterbi over the minima
    cost = np.array([(r / _BRANCH_SIGMA_M) ** 2 for _, r in cands[0]])
    back = []
    for k in range(1, n):
        prev = np.stack([c for c, _ in cands[k - 1]])
        cur = np.stack([c for c, _ in cands[k]])
        step = np.sum((cur[:, None] - prev[None]) ** 2, axis=2) / _BRANCH_JUMP_RAD**2  # (cur, prev)
        tot = step + cost[None]
        back.append(np.argmin(tot, axis=1))
        cost = tot.min(axis=1) + np.array([(r / _BRANCH_SIGMA_M) ** 2 for _, r in cands[k]])
    idx = [int(np.argmin(cost))]
    for bk in reversed(back):
        idx.append(int(bk[idx[-1]]))
    sel = np.stack([cands[k][i][0] for k, i in enumerate(reversed(idx))])
    # continuous tracking towards the selection
    out = np.zeros((n, len(dofs)))
    out[0] = sel[0]
    for k in range(1, n):
        qq = base.copy()
        qq[dofs] = out[k - 1]
        qq, _ = _track_arm(model, qq, links, lpts, tg[k], dofs, _ARM_WEIGHTS,
                           np.maximum(lo_a, out[k - 1] - MAX_ARM_STEP_RAD),
                           np.minimum(hi_a, out[k - 1] + MAX_ARM_STEP_RAD),
                           reg=_CONTINUITY_GAIN, ref=sel[k], n_iter=20, tol=1e-5)
        out[k] = qq[dofs]
    return out


def arm_directions(m: dict[str, np.ndarray], R_th: np.ndarray, s: np.ndarray, sides) -> dict[str, tuple]:
    """Per side, the upper-arm, forearm and hand directions in the thorax frame ``R_th`` (F, 3, 3) from the
    shoulder (4 cm below the acromion marker), elbow, wrist-bar and finger markers, at the clip's
    fractional frames ``s`` (each (S, 3), interpolated: not exactly unit)."""
    def local(name: str) -> np.ndarray:  # markers in the thorax frame
        return np.einsum("fji,fj->fi", R_th, m[name])

    up = np.array([0.0, 0.0, 1.0])
    out = {}
    for sd in sides:
        S = local(f"{sd.upper()}SHO") - 0.04 * up  # joint centre below the acromion marker
        E = local(f"{sd.upper()}ELB")
        W = 0.5 * (local(f"{sd.upper()}WRA") + local(f"{sd.upper()}WRB"))
        F = local(f"{sd.upper()}FIN")
        out[sd] = (_interp(_unit(E - S), s), _interp(_unit(W - E), s), _interp(_unit(F - W), s))
    return out


def solve_arms(model, directions: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], out: np.ndarray) -> np.ndarray:
    """Fit the arms to segment directions in the torso frame, writing their joints into ``out``.

    The directions are re-scaled to the model's own segment lengths from its shoulder centre
    at q = 0, so only the joints of the arms move (:func:`_solve_arm`).

    Args:
        directions: side ("r", "l") -> unit (F, 3) upper-arm, forearm and hand directions in the
            model's torso frame.
        out: (F, D) joint values, updated in place.

    Returns:
        (F, sides) RMS residual of the elbow and wrist targets, metres.
    """
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    dt = getattr(model, "dtype", torch.float64)
    lp0 = model.link_poses(torch.zeros(1, len(names), dtype=dt))[0].detach().cpu().double().numpy()
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    res = np.zeros((len(out), len(directions)))
    for si, (sd, (du, df, dh)) in enumerate(directions.items()):
        links, lpts = _arm_links(model, sd)
        P = np.einsum("kij,kj->ki", lp0[links, :3, :3], lpts) + lp0[links, :3, 3]
        L = np.linalg.norm(np.diff(P, axis=0), axis=1)
        dofs = [J[f"{sd}_{x}"] for x in ("shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow")]
        e_t = P[0] + L[0] * du
        w_t = e_t + L[1] * df
        tg = np.stack([e_t, w_t, w_t + L[2] * dh], axis=1)  # (F, 3, 3)
        out[:, dofs] = _solve_arm(model, links[1:], lpts[1:], tg, dofs, du, df, sd, lo, hi)
        for k in range(len(out)):
            q = torch.as_tensor(out[k], dtype=dt)[None]
            x, _ = model.point_jacobian(q, links[1:3], lpts[1:3])
            x = x[0].detach().cpu().double().numpy()
            res[k, si] = float(np.sqrt(np.mean(np.sum((x - tg[k, :2]) ** 2, 1))))
    return res


def solve_neck(model, D_head: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Fit the neck joints so that the head turns by ``D_head`` (F, 3, 3) from its rest pose,
    relative to the torso; writes into ``out`` (F, D) and returns the (F,) residual angles."""
    names = list(model.joint_names)
    J = {n: i for i, n in enumerate(names)}
    dt = getattr(model, "dtype", torch.float64)
    neck = [J[n] for n in ("neck_flex", "neck_lat", "neck_rot") if n in J]
    head_link = next((i for i, n in enumerate(model.link_names) if n in ("head", "skull", "head_link")), None)
    if head_link is None:
        head_link = list(model.link_names).index("chin") if "chin" in model.link_names else None
    res = np.zeros(len(out))
    if not neck or head_link is None:
        return res
    lo = model.lower.detach().cpu().double().numpy()
    hi = model.upper.detach().cpu().double().numpy()
    torso = _torso_link(model)
    from scipy.optimize import least_squares

    def head_in_torso(qq):
        T = model.link_poses(torch.as_tensor(qq, dtype=dt)[None])[0].detach().cpu().double().numpy()
        return T[torso, :3, :3].T @ T[head_link, :3, :3]

    base = np.zeros(len(names))
    R_head0 = head_in_torso(base)
    for k in range(len(out)):
        q = out[k].copy()
        if k:
            q[neck] = out[k - 1, neck]  # continuity of the neck fit
        Rt = D_head[k] @ R_head0
        qn0, qb = q[neck].copy(), base.copy()

        def resid(v, qn0=qn0, Rt=Rt, qb=qb):
            qq = qb.copy()
            qq[neck] = v
            return np.concatenate([_rotvec(Rt.T @ head_in_torso(qq)), 0.02 * (v - qn0)])

        sol = least_squares(resid, qn0, bounds=(lo[neck] - 1e-12, hi[neck] + 1e-12), xtol=1e-10, diff_step=1e-6)
        q[neck] = sol.x
        res[k] = float(np.linalg.norm(resid(sol.x)[:3]))
        out[k] = q
    return res


def _torso_link(model) -> int:
    """Index of the link the neck and shoulders hang from (``torso``, else the root link)."""
    names = list(model.link_names)
    return names.index("torso") if "torso" in names else 0


def clean_stretch(path, labels: list[str], xyz: np.ndarray, need) -> tuple[dict[str, np.ndarray], int]:
    """The markers over the clip's longest stretch where every marker of ``need`` is present (short
    gaps filled first): (name -> (F, 3), the stretch's first frame in the clip).

    Raises:
        SessionError: a marker of ``need`` missing from the clip, or no clean stretch of 10 frames.
    """
    missing = [n for n in need if n not in labels]
    if missing:
        raise SessionError(path, f"markers {missing} missing")
    xyz = fill_gaps(xyz)
    m_all = {n: xyz[:, labels.index(n)] for n in labels}
    ok = np.all([~np.isnan(m_all[n]).any(1) for n in need], axis=0)
    a, b = longest_clean(ok)
    if b - a < 10:
        raise SessionError(path, "no clean stretch of at least 10 frames")
    return {n: v[a:b] for n, v in m_all.items()}, a


def serve_peak(m: dict[str, np.ndarray], rate: float) -> tuple[int, np.ndarray]:
    """The frame of the right wrist's fastest motion (the serve) and the wrist speeds (F - 1,), m/s."""
    wr = 0.5 * (m["RWRA"] + m["RWRB"])
    speed = np.linalg.norm(np.diff(wr, axis=0), axis=1) * rate
    return int(np.argmax(speed)), speed


def _window(n_src: int, n_out: int, rate: float, fps: float, peak: int) -> np.ndarray:
    """Source-frame times (fractional indices) of an output window placed around ``peak``."""
    span = (n_out - 1) * rate / fps
    start = peak - 0.6 * span
    start = float(np.clip(start, 0.0, max(n_src - 1 - span, 0.0)))
    return np.clip(start + np.arange(n_out) * rate / fps, 0, n_src - 1)


def _interp(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    i0 = np.floor(s).astype(int)
    i1 = np.minimum(i0 + 1, len(x) - 1)
    a = (s - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1 - a) + x[i1] * a


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def tennis_serve(model, n_frames: int = 150, fps: float = 50.0, seed: int = 0, *, path=None) -> Motion:
    """The ``mocap`` protocol: a window of ``n_frames`` at ``fps`` around the fast serve.

    ``seed`` is unused (the motion is recorded); it is accepted for a uniform signature.
    """
    del seed
    path = default_mocap_path() if path is None else Path(path)
    labels, xyz, rate = read_c3d(path)
    need = [
        "C7",
        "CLAV",
        "STRN",
        "T10",
        "RSHO",
        "RELB",
        "RWRA",
        "RWRB",
        "RFIN",
        "LFHD",
        "RFHD",
        "LBHD",
        "RBHD",
    ]
    left_need = ["LSHO", "LELB", "LWRA", "LWRB", "LFIN"]
    m, a = clean_stretch(path, labels, xyz, need)
    n_src = len(m[need[0]])
    peak, speed = serve_peak(m, rate)
    s = _window(n_src, n_frames, rate, fps, peak)
    R_th, _ = thorax_frames(m)
    R_hd = _head_frames(m)
    R_rel = np.einsum("fji,fjk->fik", R_th, R_hd)  # head in thorax
    n0 = max(1, int(round(0.5 * rate)))
    from scipy.spatial.transform import Rotation

    R_ref = Rotation.from_matrix(R_rel[:n0]).mean().as_matrix()
    use_left = all(n in m for n in left_need) and not any(np.isnan(m[n]).any() for n in left_need)

    pts = arm_directions(m, R_th, s, ["r"] + (["l"] if use_left else []))
    D_head = _interp(np.einsum("fij,kj->fik", R_rel, R_ref), s)  # rotation since neutral

    names = list(model.joint_names)
    out = np.zeros((n_frames, len(names)))
    res_arm = solve_arms(model, pts, out)
    res_head = solve_neck(model, D_head, out)
    info = {
        "source": str(path),
        "source_rate_hz": rate,
        "source_frames": [int(a + s[0]), int(a + s[-1])],
        "serve_peak_frame": int(a + peak),
        "serve_peak_wrist_speed_mps": float(speed[peak]),
        "left_arm_follows_markers": bool(use_left),
        "ik_residual_arm_rms_m": float(np.sqrt(np.mean(res_arm**2))),
        "ik_residual_arm_max_m": float(res_arm.max()),
        "ik_residual_head_max_rad": float(res_head.max()),
        # bounded by MAX_ARM_STEP_RAD for the arms (continuity of the retargeted shoulder)
        "max_joint_step_rad": float(np.abs(np.diff(out, axis=0)).max()) if n_frames > 1 else 0.0,
    }
    return Motion(
        "mocap", "upper_body", tuple(names), out, float(fps), target=(0.1, 0.0, 1.55), extent=1.7, info=info
    )
