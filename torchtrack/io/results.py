"""Results (and ground truth): ``joints.csv``, ``links.csv``, ``kinematics.csv``, ``run.json``.

The schemas are those of docs/session-format.md:

* ``joints.csv``: ``frame, time_s, <one column per joint>`` (radians / metres);
* ``links.csv``: long format ``frame, time_s, link, x, y, z, qw, qx, qy, qz`` (world frame,
  scalar-first unit quaternions, sign-continuous over time);
* ``kinematics.csv``: ``frame, time_s, link, vx, vy, vz, ax, ay, az``, finite differences of
  the ``links.csv`` positions over the actual time stamps;
* ``run.json``: whatever the caller passes (config, versions, device, timings, per-frame
  status), pretty-printed, written last: its presence means the results are complete.

Every file is written to a temporary name in the same folder and renamed, so a crash never
leaves a half-written file under a final name. Numbers are written with ``repr`` (shortest
round-trip form), so float64 values read back exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchtrack._files import atomic_target, read_csv, short_repr
from torchtrack.errors import TorchtrackError

__all__ = [
    "JOINT_COLUMNS",
    "LINK_COLUMNS",
    "KINEMATICS_COLUMNS",
    "JointTable",
    "LinkTable",
    "GroundTruth",
    "write_results",
    "write_joints_csv",
    "write_links_csv",
    "write_kinematics_csv",
    "read_joints_csv",
    "read_links_csv",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "continuous_quaternions",
    "finite_differences",
    "atomic_write_text",
]

#: Leading columns of ``joints.csv`` (joint columns follow).
JOINT_COLUMNS = ("frame", "time_s")
#: Columns of ``links.csv``.
LINK_COLUMNS = ("frame", "time_s", "link", "x", "y", "z", "qw", "qx", "qy", "qz")
#: Columns of ``kinematics.csv``.
KINEMATICS_COLUMNS = ("frame", "time_s", "link", "vx", "vy", "vz", "ax", "ay", "az")

_ROTATION_TOL = 1e-3  # largest |R^T R - I| entry accepted as a rotation (float32 poses pass)
_QUAT_NORM_TOL = 1e-3  # largest |‖q‖ - 1| accepted when reading


# ----------------------------------------------------------------------------------------
# containers
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointTable:
    """Joint values over time (``joints.csv``).

    Attributes:
        frames: ``(T,)`` int64 frame numbers, strictly increasing.
        times: ``(T,)`` float64 seconds, strictly increasing.
        names: ``D`` joint names, in column order.
        q: ``(T, D)`` float64 joint values (radians or metres).
    """

    frames: np.ndarray
    times: np.ndarray
    names: tuple[str, ...]
    q: np.ndarray

    def column(self, name: str) -> np.ndarray:
        """``(T,)`` values of one joint."""
        return self.q[:, self.names.index(name)]


@dataclass(frozen=True)
class LinkTable:
    """Link poses over time (``links.csv``).

    Attributes:
        frames: ``(T,)`` int64 frame numbers, strictly increasing.
        times: ``(T,)`` float64 seconds, strictly increasing.
        link_names: ``L`` link names, in order of first appearance.
        positions: ``(T, L, 3)`` float64 world positions of the link frames (metres).
        quats: ``(T, L, 4)`` float64 unit quaternions (w, x, y, z), world from link.
    """

    frames: np.ndarray
    times: np.ndarray
    link_names: tuple[str, ...]
    positions: np.ndarray
    quats: np.ndarray

    def poses(self) -> np.ndarray:
        """``(T, L, 4, 4)`` float64 homogeneous world-from-link transforms."""
        T = np.zeros(self.positions.shape[:-1] + (4, 4))
        T[..., :3, :3] = quaternion_to_matrix(self.quats)
        T[..., :3, 3] = self.positions
        T[..., 3, 3] = 1.0
        return T


@dataclass(frozen=True)
class GroundTruth:
    """A session's ``ground_truth/`` folder; either table may be absent."""

    joints: JointTable | None
    links: LinkTable | None


# ----------------------------------------------------------------------------------------
# small numerics
# ----------------------------------------------------------------------------------------
def _np(x, dtype=np.float64) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices to unit quaternions (w, x, y, z), Shepperd's branch choice.

    Args:
        R: ``(*, 3, 3)`` rotation matrices.

    Returns:
        ``(*, 4)`` float64 unit quaternions (sign arbitrary).

    >>> matrix_to_quaternion(np.eye(3)).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    R = _np(R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    q_abs = np.sqrt(np.maximum(t, 0.0))  # 2|w|, 2|x|, 2|y|, 2|z|
    cand = np.stack(
        [
            np.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1),
            np.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], axis=-1),
            np.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], axis=-1),
        ],
        axis=-2,
    )  # (*, 4 candidates, 4)
    cand = cand / (2.0 * np.maximum(q_abs, 0.1))[..., None]
    best = np.argmax(q_abs, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None].repeat(4, axis=-1), axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) ``(*, 4)`` to rotation matrices ``(*, 3, 3)`` (float64)."""
    q = _np(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Choose each quaternion's sign so that consecutive ones have a non-negative dot product.

    The first one gets ``w >= 0``.

    Args:
        q: ``(T, *, 4)`` quaternions over time.

    Returns:
        ``(T, *, 4)`` the same rotations, sign-continuous along the first axis.
    """
    q = _np(q).copy()
    if q.shape[0] == 0:
        return q
    d = np.ones(q.shape[:-1])
    d[0] = np.where(q[0, ..., 0] < 0, -1.0, 1.0)
    if q.shape[0] > 1:
        d[1:] = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)
    return q * np.cumprod(d, axis=0)[..., None]


def finite_differences(times: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration of ``x`` sampled at (possibly irregular) ``times``.

    Inside, three-point central differences on the non-uniform grid (second-order
    velocity, exact for quadratics); at the ends, the one-sided second-order formula for
    the velocity and the nearest three-point second difference for the acceleration (both
    also exact for quadratics). With two samples the velocity is their difference quotient
    and the acceleration zero; with one sample both are zero.

    Args:
        times: ``(T,)`` strictly increasing seconds.
        x: ``(T, *)`` samples.

    Returns:
        ``(v, a)``, each ``(T, *)`` float64.
    """
    t = _np(times)
    x = _np(x)
    T = t.shape[0]
    v = np.zeros_like(x)
    a = np.zeros_like(x)
    if T < 2:
        return v, a
    if T == 2:
        v[:] = (x[1] - x[0]) / (t[1] - t[0])
        return v, a
    shape = (-1,) + (1,) * (x.ndim - 1)
    h1 = (t[1:-1] - t[:-2]).reshape(shape)  # t_i - t_{i-1}
    h2 = (t[2:] - t[1:-1]).reshape(shape)  # t_{i+1} - t_i
    xm, x0, xp = x[:-2], x[1:-1], x[2:]
    v[1:-1] = (h1 * h1 * xp - h2 * h2 * xm + (h2 * h2 - h1 * h1) * x0) / (h1 * h2 * (h1 + h2))
    acc = 2.0 * (h1 * xp - (h1 + h2) * x0 + h2 * xm) / (h1 * h2 * (h1 + h2))
    a[1:-1] = acc
    a[0], a[-1] = acc[0], acc[-1]
    # one-sided second-order velocity at the ends (Lagrange derivative over three points)
    d1, d2 = t[1] - t[0], t[2] - t[0]
    v[0] = (-(d1 + d2) / (d1 * d2)) * x[0] + (d2 / (d1 * (d2 - d1))) * x[1] - (d1 / (d2 * (d2 - d1))) * x[2]
    e1, e2 = t[-1] - t[-2], t[-1] - t[-3]  # backwards distances
    v[-1] = (
        ((e1 + e2) / (e1 * e2)) * x[-1] - (e2 / (e1 * (e2 - e1))) * x[-2] + (e1 / (e2 * (e2 - e1))) * x[-3]
    )
    return v, a


# ----------------------------------------------------------------------------------------
# atomic writing
# ----------------------------------------------------------------------------------------
def atomic_write_text(path: str | os.PathLike, chunks: str | Iterable[str]) -> None:
    """Write text to ``path`` through a temporary file in the same folder, then rename.

    ``chunks`` may be a generator: if it raises, the temporary file is removed and
    nothing appears under ``path`` (an earlier file of that name stays as it was).
    """
    with atomic_target(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        if isinstance(chunks, str):
            f.write(chunks)
        else:
            for chunk in chunks:
                f.write(chunk)
        f.flush()
        os.fsync(f.fileno())


def _csv_lines(header: Sequence[str], rows: Iterable[Sequence[Any]], block: int = 2048) -> Iterator[str]:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    n = 0
    for row in rows:
        w.writerow(row)
        n += 1
        if n % block == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    yield buf.getvalue()


def _fmt(values) -> list[str]:
    return [repr(v) for v in values.tolist()]


# ----------------------------------------------------------------------------------------
# validation of the writer's inputs
# ----------------------------------------------------------------------------------------
def _check_series(where, frames, times) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(frames.detach().cpu() if hasattr(frames, "detach") else frames)
    if f.ndim != 1:
        raise ValueError(f"frames must be (T,), got shape {f.shape}")
    if f.size and not np.all(np.equal(np.mod(f, 1), 0)):
        raise ValueError("frames must be whole numbers")
    f = f.astype(np.int64)
    t = _np(times)
    if t.shape != f.shape:
        raise ValueError(f"times must be (T,) = {f.shape}, got shape {t.shape}")
    if f.size == 0:
        raise ValueError("no frames to write")
    if f[0] < 0 or np.any(np.diff(f) <= 0):
        raise TorchtrackError(where, "frame numbers must be non-negative and strictly increasing")
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise TorchtrackError(where, f"non-finite time stamp at frame {f[k]}; nothing written")
    if np.any(np.diff(t) <= 0):
        raise TorchtrackError(where, "time stamps must be strictly increasing; nothing written")
    return f, t


def _check_names(names, what: str) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    if any(not n or n != n.strip() for n in names):
        raise ValueError(f"{what} names must be non-empty without surrounding spaces: {names}")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate {what} names: {names}")
    return names


def _check_joints(where, joint_names, frames, times, q):
    names = _check_names(joint_names, "joint")
    f, t = _check_series(where, frames, times)
    q = _np(q)
    if q.shape != (f.size, len(names)):
        raise ValueError(f"q must be (T, D) = ({f.size}, {len(names)}), got shape {q.shape}")
    bad = ~np.isfinite(q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise TorchtrackError(
            where,
            f"non-finite value of joint {names[j]!r} at frame {f[i]} "
            f"({int(bad.sum())} in all); nothing written",
        )
    if names and (set(names) & set(JOINT_COLUMNS)):
        raise ValueError(f"joint names may not be {JOINT_COLUMNS}")
    return names, f, t, q


def _poses_to_table(where, link_names, frames, times, link_poses):
    names = _check_names(link_names, "link")
    f, t = _check_series(where, frames, times)
    P = _np(link_poses)
    if P.shape != (f.size, len(names), 4, 4):
        raise ValueError(
            f"link_poses must be (T, L, 4, 4) = ({f.size}, {len(names)}, 4, 4), got shape {P.shape}"
        )
    bad = ~np.isfinite(P).all(axis=(-2, -1))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise TorchtrackError(
            where,
            f"non-finite pose of link {names[j]!r} at frame {f[i]} "
            f"({int(bad.sum())} in all); nothing written",
        )
    R = P[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(R)
    bad = (err > _ROTATION_TOL) | (det <= 0)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise TorchtrackError(where, f"pose of link {names[j]!r} at frame {f[i]} is not a rigid transform")
    quats = continuous_quaternions(matrix_to_quaternion(R))
    return LinkTable(f, t, names, P[..., :3, 3].copy(), quats)


# ----------------------------------------------------------------------------------------
# writers
# ----------------------------------------------------------------------------------------
def _joint_lines(names, f, t, q) -> Iterator[str]:
    rows = ([str(int(fr)), repr(float(tt)), *_fmt(qq)] for fr, tt, qq in zip(f, t, q))
    return _csv_lines((*JOINT_COLUMNS, *names), rows)


def _link_rows(table: LinkTable) -> Iterator[list[str]]:
    for i, (fr, tt) in enumerate(zip(table.frames, table.times)):
        frame, time = str(int(fr)), repr(float(tt))
        for j, name in enumerate(table.link_names):
            yield [frame, time, name, *_fmt(table.positions[i, j]), *_fmt(table.quats[i, j])]


def _kinematics_rows(table: LinkTable) -> Iterator[list[str]]:
    v, a = finite_differences(table.times, table.positions)
    for i, (fr, tt) in enumerate(zip(table.frames, table.times)):
        frame, time = str(int(fr)), repr(float(tt))
        for j, name in enumerate(table.link_names):
            yield [frame, time, name, *_fmt(v[i, j]), *_fmt(a[i, j])]


def write_joints_csv(path, joint_names: Sequence[str], frames, times, q) -> None:
    """Write ``joints.csv`` atomically.

    Args:
        path: destination file.
        joint_names: ``D`` names, in column order.
        frames: ``(T,)`` frame numbers.
        times: ``(T,)`` seconds.
        q: ``(T, D)`` joint values.

    Raises:
        TorchtrackError: non-finite values, non-increasing frames or times.
    """
    names, f, t, q = _check_joints(path, joint_names, frames, times, q)
    atomic_write_text(path, _joint_lines(names, f, t, q))


def write_links_csv(path, link_names: Sequence[str], frames, times, link_poses) -> LinkTable:
    """Write ``links.csv`` atomically from ``(T, L, 4, 4)`` world poses; return the table written."""
    table = _poses_to_table(path, link_names, frames, times, link_poses)
    atomic_write_text(path, _csv_lines(LINK_COLUMNS, _link_rows(table)))
    return table


def write_kinematics_csv(path, table: LinkTable) -> None:
    """Write ``kinematics.csv`` (finite differences of ``table.positions``) atomically."""
    atomic_write_text(path, _csv_lines(KINEMATICS_COLUMNS, _kinematics_rows(table)))


def _jsonable(obj):
    if hasattr(obj, "detach"):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _find_nonfinite(obj, where: str = "") -> str | None:
    if isinstance(obj, float) and not math.isfinite(obj):
        return where or "(top level)"
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = _find_nonfinite(v, f"{where}.{k}" if where else str(k))
            if hit:
                return hit
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = _find_nonfinite(v, f"{where}[{i}]")
            if hit:
                return hit
    return None


def _run_json(path: Path, run_info: dict) -> str:
    if not isinstance(run_info, dict):
        raise TypeError(f"run_info must be a dict, got {type(run_info).__name__}")
    try:
        plain = json.loads(json.dumps(run_info, default=_jsonable))  # numpy/torch/Path -> plain JSON types
    except TypeError as exc:
        raise TypeError(f"run_info: {exc}") from None
    bad = _find_nonfinite(plain)
    if bad:
        raise TorchtrackError(path, f"run information {bad!r} is not a finite number; JSON has no NaN or inf")
    return json.dumps(plain, indent=2, allow_nan=False, ensure_ascii=False) + "\n"


def write_results(
    out: str | os.PathLike,
    *,
    joint_names: Sequence[str],
    frames,
    times,
    q,
    link_names: Sequence[str],
    link_poses,
    run_info: dict,
    overwrite: bool = False,
) -> Path:
    """Write a results folder: ``joints.csv``, ``links.csv``, ``kinematics.csv``, then ``run.json``.

    All inputs are checked before anything is written; each file goes to a temporary name
    and is renamed into place; ``run.json`` comes last, so its presence marks complete
    results. When overwriting, the old ``run.json`` is removed first.

    Args:
        out: results folder (created if needed).
        joint_names: ``D`` non-fixed joint names (URDF order).
        frames: ``(T,)`` frame numbers.
        times: ``(T,)`` seconds.
        q: ``(T, D)`` joint values.
        link_names: ``L`` link names.
        link_poses: ``(T, L, 4, 4)`` world-from-link transforms.
        run_info: JSON-serialisable dict (numpy, torch and paths are converted).
        overwrite: replace earlier results in ``out``.

    Returns:
        The results folder.

    Raises:
        TorchtrackError: results exist and ``overwrite`` is false; a non-finite joint value,
            pose, time or run-information number (nothing is written).
    """
    out = Path(out)
    run_path = out / "run.json"
    if out.exists() and not out.is_dir():
        raise TorchtrackError(out, "results folder is a file")
    if run_path.exists() and not overwrite:
        raise TorchtrackError(out, "results exist; pass overwrite=True / --overwrite")
    names, f, t, q = _check_joints(out, joint_names, frames, times, q)
    table = _poses_to_table(out, link_names, f, t, link_poses)
    run_text = _run_json(run_path, run_info)
    out.mkdir(parents=True, exist_ok=True)
    run_path.unlink(missing_ok=True)  # the old marker goes first: a crash below leaves no false "complete"
    atomic_write_text(out / "joints.csv", _joint_lines(names, f, t, q))
    atomic_write_text(out / "links.csv", _csv_lines(LINK_COLUMNS, _link_rows(table)))
    atomic_write_text(out / "kinematics.csv", _csv_lines(KINEMATICS_COLUMNS, _kinematics_rows(table)))
    atomic_write_text(run_path, run_text)
    return out


# ----------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------
def _rows(path: Path, error, max_frame: int | None = None) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header and non-blank rows of a bounded CSV file (:func:`torchtrack._files.read_csv`).

    With ``max_frame``, reading stops at the first row whose first field is a frame number beyond
    it, so a file far longer than its session is refused before it is held in memory.
    """
    header, it = read_csv(path, error)
    rows = []
    for line, r in it:
        if max_frame is not None:
            try:
                fr = int(r[0].strip()) if len(r[0]) < 20 else None
            except ValueError:
                fr = None
            if fr is not None and fr > max_frame:
                raise error(path, f"line {line}: frame {fr} is beyond the session's last frame {max_frame}")
        rows.append((line, r))
    return header, rows


def _parse_frame(path, line, s, error) -> int:
    try:
        v = int(s.strip()) if len(s) < 20 else None
    except ValueError:
        v = None
    if v is None:
        raise error(path, f"line {line}: frame {short_repr(s, 24)} is not a whole number")
    if v < 0:
        raise error(path, f"line {line}: negative frame {v}")
    return v


def _parse_floats(path, line, cells, cols, error) -> list[float]:
    out = []
    for s, col in zip(cells, cols):
        try:
            v = float(s)
        except ValueError:
            raise error(path, f"line {line}: {col} = {short_repr(s, 24)} is not a number") from None
        if not math.isfinite(v):
            raise error(path, f"line {line}: {col} = {short_repr(s, 24)} is not finite")
        out.append(v)
    return out


def _check_order(path, frames: np.ndarray, times: np.ndarray, lines: list[int], error) -> None:
    bad = np.flatnonzero(np.diff(frames) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise error(path, f"line {lines[i]}: frame {frames[i]} does not follow frame {frames[i - 1]}")
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise error(path, f"line {lines[i]}: time_s {times[i]!r} does not increase (frame {frames[i]})")


def read_joints_csv(
    path: str | os.PathLike, *, error: type[TorchtrackError] = TorchtrackError, max_frame: int | None = None
) -> JointTable:
    """Read and validate a ``joints.csv``.

    Args:
        path: the file.
        error: error class raised (a :class:`TorchtrackError` subclass).
        max_frame: the highest frame number allowed (a session's last frame), or ``None``.

    Raises:
        TorchtrackError: wrong header, a malformed or non-finite number, frames or times
            not strictly increasing, no rows.
    """
    path = Path(path)
    header, rows = _rows(path, error, max_frame)
    if tuple(header[:2]) != JOINT_COLUMNS:
        raise error(path, f"header must start with frame,time_s, got {short_repr(','.join(header[:2]), 40)}")
    names = tuple(header[2:])
    if any(not n for n in names):
        raise error(path, "empty joint name in the header")
    if not all(n.isprintable() for n in names):
        raise error(path, "a joint name in the header holds a control character")
    seen: set[str] = set()
    dup = sorted({n for n in names if n in seen or seen.add(n)})
    if dup:
        raise error(path, f"joint column {short_repr(dup[0], 40)} appears twice in the header")
    if not rows:
        raise error(path, "no data rows")
    frames, times, q, lines = [], [], [], []
    cols = ("time_s", *names)
    for line, r in rows:
        if len(r) != len(header):
            raise error(path, f"line {line}: {len(r)} fields, the header has {len(header)}")
        frames.append(_parse_frame(path, line, r[0], error))
        vals = _parse_floats(path, line, r[1:], cols, error)
        times.append(vals[0])
        q.append(vals[1:])
        lines.append(line)
    f = np.asarray(frames, dtype=np.int64)
    t = np.asarray(times, dtype=np.float64)
    _check_order(path, f, t, lines, error)
    return JointTable(f, t, names, np.asarray(q, dtype=np.float64).reshape(len(rows), len(names)))


def read_links_csv(
    path: str | os.PathLike, *, error: type[TorchtrackError] = TorchtrackError, max_frame: int | None = None
) -> LinkTable:
    """Read and validate a ``links.csv`` (long format) into ``(T, L)`` arrays.

    Every frame must list every link exactly once, with one time stamp; quaternions must
    be unit length (to 1e-3; they are renormalised) and are returned as stored.

    Raises:
        TorchtrackError: wrong header, malformed/non-finite numbers, a link missing from or
            repeated in a frame, inconsistent times, non-unit quaternions, no rows.
    """
    path = Path(path)
    header, rows = _rows(path, error, max_frame)
    if tuple(header) != LINK_COLUMNS:
        raise error(path, f"header must be {','.join(LINK_COLUMNS)}, got {short_repr(','.join(header), 80)}")
    if not rows:
        raise error(path, "no data rows")
    link_index: dict[str, int] = {}
    frame_pos: dict[int, int] = {}
    frames, times, lines = [], [], []
    cells: list[dict[int, list[float]]] = []
    for line, r in rows:
        if len(r) != len(LINK_COLUMNS):
            raise error(path, f"line {line}: {len(r)} fields, the header has {len(LINK_COLUMNS)}")
        fr = _parse_frame(path, line, r[0], error)
        vals = _parse_floats(path, line, [r[1], *r[3:]], ("time_s", *LINK_COLUMNS[3:]), error)
        link = r[2].strip()
        if not link:
            raise error(path, f"line {line}: empty link name")
        if not link.isprintable():
            raise error(path, f"line {line}: link name {short_repr(link, 40)} holds a control character")
        j = link_index.setdefault(link, len(link_index))
        i = frame_pos.get(fr)
        if i is None:
            if frames and fr < frames[-1]:
                raise error(
                    path,
                    f"line {line}: frame {fr} comes after frame {frames[-1]} (rows must be frame by frame)",
                )
            i = frame_pos[fr] = len(frames)
            frames.append(fr)
            times.append(vals[0])
            lines.append(line)
            cells.append({})
        elif i != len(frames) - 1:
            raise error(
                path, f"line {line}: frame {fr} resumes after other frames (rows must be frame by frame)"
            )
        if vals[0] != times[i]:
            raise error(
                path, f"line {line}: time_s {vals[0]!r} differs from {times[i]!r} earlier in frame {fr}"
            )
        if j in cells[i]:
            raise error(path, f"line {line}: link {short_repr(link, 40)} appears twice in frame {fr}")
        cells[i][j] = vals[1:]
    names = tuple(link_index)
    L = len(names)
    for i, c in enumerate(cells):
        if len(c) != L:
            missing = next(n for k, n in enumerate(names) if k not in c)
            raise error(path, f"frame {frames[i]} lacks link {short_repr(missing, 40)}")
    data = np.asarray([[c[j] for j in range(L)] for c in cells], dtype=np.float64)  # (T, L, 7)
    f = np.asarray(frames, dtype=np.int64)
    t = np.asarray(times, dtype=np.float64)
    _check_order(path, f, t, lines, error)
    quats = data[..., 3:]
    norm = np.linalg.norm(quats, axis=-1)
    bad = np.abs(norm - 1.0) > _QUAT_NORM_TOL
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise error(path, f"quaternion of link {names[j]!r} at frame {f[i]} has norm {norm[i, j]:.6g}, not 1")
    return LinkTable(f, t, names, data[..., :3].copy(), quats / norm[..., None])
