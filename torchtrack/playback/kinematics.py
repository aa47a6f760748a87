"""Kinematics plots: position, velocity and acceleration of chosen links, ground truth dashed."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchtrack.errors import TorchtrackError
from torchtrack.playback.inputs import PlaybackInputs

__all__ = ["read_kinematics_csv", "LinkSeries", "kinematics_series", "kinematics_figure"]


def read_kinematics_csv(
    path: str | os.PathLike,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], np.ndarray, np.ndarray]:
    """Read a ``kinematics.csv``.

    Returns:
        ``frames (T,)``, ``times (T,)``, ``link_names`` (L), ``velocity (T, L, 3)``, ``acceleration (T, L, 3)``.

    Raises:
        TorchtrackError: missing file, wrong header, malformed numbers, a link missing from a frame.
    """
    from torchtrack.io.results import KINEMATICS_COLUMNS

    path = Path(path)
    if not path.is_file():
        raise TorchtrackError(path, "missing file" if not path.exists() else "not a file")
    try:
        with open(path, encoding="utf-8", newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TorchtrackError(path, f"malformed CSV ({exc})") from None
    if tuple(header) != KINEMATICS_COLUMNS:
        raise TorchtrackError(path, f"header must be {','.join(KINEMATICS_COLUMNS)}")
    frame_pos: dict[int, int] = {}
    link_pos: dict[str, int] = {}
    times: list[float] = []
    cells: dict[tuple[int, int], list[float]] = {}
    for line, r in rows:
        if len(r) != len(KINEMATICS_COLUMNS):
            raise TorchtrackError(path, f"line {line}: {len(r)} fields, the header has {len(KINEMATICS_COLUMNS)}")
        try:
            fr = int(r[0])
            vals = [float(v) for v in (r[1], *r[3:])]
        except ValueError:
            raise TorchtrackError(path, f"line {line}: a field is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise TorchtrackError(path, f"line {line}: a number is not finite")
        i = frame_pos.setdefault(fr, len(frame_pos))
        if i == len(times):
            times.append(vals[0])
        j = link_pos.setdefault(r[2].strip(), len(link_pos))
        cells[(i, j)] = vals[1:]
    if not rows:
        raise TorchtrackError(path, "no data rows")
    T, L = len(frame_pos), len(link_pos)
    if len(cells) != T * L:
        raise TorchtrackError(path, "some frame lacks some link")
    data = np.array([[cells[(i, j)] for j in range(L)] for i in range(T)], dtype=np.float64)
    return np.array(list(frame_pos), dtype=np.int64), np.array(times), tuple(link_pos), data[..., :3], data[..., 3:]


@dataclass(frozen=True)
class LinkSeries:
    """The plotted series of one link.

    Attributes:
        link: the link's name.
        frames: ``(T,)`` frame numbers.
        times: ``(T,)`` seconds.
        position: ``(T, 3)`` world position (``links.csv``), metres.
        velocity: ``(T, 3)`` (``kinematics.csv``), m/s.
        acceleration: ``(T, 3)`` (``kinematics.csv``), m/s^2.
        truth_times: ``(T',)`` seconds of the ground truth over the same frame range, or ``None``.
        truth_position, truth_velocity, truth_acceleration: ``(T', 3)`` ground truth (the
            derivatives are the same finite differences as ``kinematics.csv``'s), or ``None``.
    """

    link: str
    frames: np.ndarray
    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    truth_times: np.ndarray | None = None
    truth_position: np.ndarray | None = None
    truth_velocity: np.ndarray | None = None
    truth_acceleration: np.ndarray | None = None


def kinematics_series(
    inputs: PlaybackInputs, links: Sequence[str], frames: tuple[int, int] | None = None
) -> dict[str, LinkSeries]:
    """The series :func:`kinematics_figure` plots, for each of ``links``.

    Args:
        inputs: the checked result.
        links: link names (of ``links.csv``).
        frames: ``(start, end)`` frame range, end exclusive (default: all the result's frames).

    Raises:
        TorchtrackError: an unknown link; ``kinematics.csv`` disagrees with ``links.csv``.
    """
    from torchtrack.io.results import finite_differences

    kin_path = inputs.result / "kinematics.csv"
    kf, kt, knames, vel, acc = read_kinematics_csv(kin_path)
    lt = inputs.links
    for name in links:
        if name not in lt.link_names:
            raise TorchtrackError(
                inputs.result / "links.csv", f"no link {name!r}; links are {', '.join(lt.link_names)}"
            )
        if name not in knames:
            raise TorchtrackError(kin_path, f"no link {name!r}")
    if not np.array_equal(kf, lt.frames):
        raise TorchtrackError(kin_path, "its frames differ from those of links.csv")
    lo, hi = (int(lt.frames[0]), int(lt.frames[-1]) + 1) if frames is None else frames
    keep = (lt.frames >= lo) & (lt.frames < hi)
    gt = inputs.session.ground_truth()
    gtl = None if gt is None else gt.links
    out = {}
    for name in links:
        j, kj = lt.link_names.index(name), knames.index(name)
        truth: dict[str, np.ndarray | None] = dict(
            truth_times=None, truth_position=None, truth_velocity=None, truth_acceleration=None
        )
        if gtl is not None and name in gtl.link_names:
            g = gtl.link_names.index(name)
            gv, ga = finite_differences(gtl.times, gtl.positions[:, g])
            gk = (gtl.frames >= lo) & (gtl.frames < hi)
            truth = dict(
                truth_times=gtl.times[gk], truth_position=gtl.positions[gk, g], truth_velocity=gv[gk],
                truth_acceleration=ga[gk],
            )
        out[name] = LinkSeries(
            link=name, frames=lt.frames[keep], times=lt.times[keep], position=lt.positions[keep, j],
            velocity=vel[keep, kj], acceleration=acc[keep, kj], **truth,
        )
    return out


def kinematics_figure(series: LinkSeries):
    """A matplotlib :class:`~matplotlib.figure.Figure` (Agg, no pyplot) of one link's kinematics.

    Left column: position (in millimetres about the estimate's mean position), velocity
    (m/s) and acceleration (m/s^2) against time, in axes with gid ``"position"``,
    ``"velocity"``, ``"acceleration"``; lines labelled ``x``/``vx``/``ax``..., the ground
    truth dashed with the suffix `` truth``. Right column: the path in the top (x-y),
    front (x-z) and side (y-z) planes, in millimetres about the same mean.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 8), dpi=100, layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=(2.2, 1))
    centre = series.position.mean(0)
    about = ", ".join(f"{v:.3f}" for v in centre)
    rel_truth = None if series.truth_position is None else (series.truth_position - centre) * 1000.0
    rows = (
        ("position", "", f"position − ({about}) m, in mm", (series.position - centre) * 1000.0, rel_truth),
        ("velocity", "v", "velocity (m/s)", series.velocity, series.truth_velocity),
        ("acceleration", "a", "acceleration (m/s²)", series.acceleration, series.truth_acceleration),
    )
    first = None
    left = []
    for r, (gid, prefix, ylabel, est, truth) in enumerate(rows):
        ax = fig.add_subplot(gs[r, 0], sharex=first)
        first = first or ax
        left.append(ax)
        ax.set_gid(gid)
        for j, comp in enumerate("xyz"):
            ax.plot(series.times, est[:, j], color=f"C{j}", lw=1.4, label=f"{prefix}{comp}")
            if truth is not None:
                ax.plot(series.truth_times, truth[:, j], color=f"C{j}", lw=1.0, ls="--", label=f"{prefix}{comp} truth")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if r == 0:
            ax.legend(ncol=6 if truth is not None else 3, fontsize=8, loc="best")
    left[-1].set_xlabel("time (s)")
    for r, (name, i, j) in enumerate((("top view", 0, 1), ("front view", 0, 2), ("side view", 1, 2))):
        ax = fig.add_subplot(gs[r, 1])
        ax.set_gid(f"path_{name.split()[0]}")
        p = (series.position - centre) * 1000.0
        ax.plot(p[:, i], p[:, j], color="tab:red", lw=1.2, label="estimate")
        if series.truth_position is not None:
            g = (series.truth_position - centre) * 1000.0
            ax.plot(g[:, i], g[:, j], color="0.3", lw=1.0, ls="--", label="truth")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if r == 0:
            ax.legend(fontsize=8)
    fig.suptitle(f"{series.link}: trajectory, velocity and acceleration")
    return fig
