"""``summary.csv``: one row per session, built from the files of its result folder."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchtrack.batch.plan import _read_run
from torchtrack.errors import TorchtrackError

__all__ = ["SUMMARY_COLUMNS", "format_summary"]


#: Columns of ``summary.csv``, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "session",  # path relative to the archive (POSIX separators)
    "status",  # done, invalid or failed
    "frames",  # frames in the results
    "tracked",  # frames whose state update used image evidence
    "predicted",  # frames carried by prediction alone
    "lost",  # frames the filter reported lost
    "time_s",  # the session's share of its group's set-up + tracking time
    "session_frames_per_s",  # frames / time_s
    "landmark_mean_mm",  # mean position error of the landmark links (all links when the model has none)
    "landmark_max_mm",  # largest position error of those links
    "joint_mean_deg",  # mean absolute joint error
    "joint_max_deg",  # largest absolute joint error
    "error",  # one-line reason for invalid or failed; evaluation problems of a done session
)


# ----------------------------------------------------------------------------------------
# the summary
# ----------------------------------------------------------------------------------------
def _landmarks(session_dir: Path) -> list[str] | None:
    """Links without geometry on fixed joints (a fingertip, the chin), or ``None`` when unknown."""
    from torchtrack._files import read_toml
    from torchtrack.model import read_urdf

    try:
        urdf_rel = read_toml(session_dir / "session.toml")["model"]["urdf"]
        urdf = read_urdf(session_dir / urdf_rel, root=os.path.realpath(session_dir), allow_outside=True)
    except Exception:  # noqa: BLE001 - the summary then averages over every link
        return None
    return list(urdf.landmark_links) or None


def _accuracy(session_dir: Path, out: Path) -> tuple[dict[str, float | None], str | None]:
    blank: dict[str, float | None] = dict.fromkeys(
        ("landmark_mean_mm", "landmark_max_mm", "joint_mean_deg", "joint_max_deg"), None
    )
    if not (session_dir / "ground_truth" / "links.csv").is_file():
        return blank, None
    try:
        ev = json.loads((out / "eval.json").read_text(encoding="utf-8"))
        links, joints = ev["links"], ev["joints"]
    except (OSError, ValueError, KeyError, TypeError):
        from dataclasses import asdict

        from torchtrack.evaluate import evaluate
        from torchtrack.io.results import atomic_write_text

        try:
            evaluation = evaluate(session_dir, out)
        except TorchtrackError as exc:
            return blank, f"evaluation failed: {exc}"
        atomic_write_text(out / "eval.json", evaluation.to_json())
        links, joints = [asdict(e) for e in evaluation.links], [asdict(e) for e in evaluation.joints]
    wanted = _landmarks(session_dir)
    chosen = [e for e in links if wanted is None or e["link"] in wanted] or links
    acc = dict(blank)
    if chosen:
        acc["landmark_mean_mm"] = sum(e["mean_mm"] for e in chosen) / len(chosen)
        acc["landmark_max_mm"] = max(e["max_mm"] for e in chosen)
    joints = [e for e in joints if e.get("unit", "deg") == "deg"]  # prismatic joints are in millimetres
    if joints:
        acc["joint_mean_deg"] = sum(e["mean_deg"] for e in joints) / len(joints)
        acc["joint_max_deg"] = max(e["max_deg"] for e in joints)
    return acc, None


def _row(rel: str, session_dir: Path, out: Path, status: str, error: str | None) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(SUMMARY_COLUMNS)
    row.update(session=rel, status=status, error=error)
    if status != "done":
        return row
    info = _read_run(out) or {}
    frames = info.get("frames", [])
    row["frames"] = len(frames)
    for key in ("tracked", "predicted", "lost"):
        row[key] = sum(1 for f in frames if isinstance(f, dict) and f.get("status") == key)
    t = info.get("timings", {})
    wall = (t.get("setup_s") or 0.0) + (t.get("tracking_s") or 0.0)
    row["time_s"] = wall / max(int(info.get("batch_size") or 1), 1)
    row["session_frames_per_s"] = len(frames) / row["time_s"] if row["time_s"] > 0 else None
    acc, problem = _accuracy(session_dir, out)
    row.update(acc)
    row["error"] = problem
    return row


_FORMATS = {"time_s": "{:.3f}", "session_frames_per_s": "{:.2f}"}


def _cell(key: str, value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if not math.isfinite(value):
            return ""
        return _FORMATS.get(key, "{:.3f}").format(value)
    return str(value)


def _write_summary(path: Path, rows: list[dict[str, Any]]) -> None:
    import csv
    import io

    from torchtrack.io.results import atomic_write_text

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    for row in rows:
        writer.writerow([_cell(k, row[k]) for k in SUMMARY_COLUMNS])
    atomic_write_text(path, buf.getvalue())


def format_summary(rows: Sequence[dict[str, Any]], width: int = 60) -> str:
    """A short table of summary rows: status, frame counts, speed, landmark error, error message."""
    head = ("session", "status", "frames", "t/p/l", "time_s", "sfps", "lm_mm", "error")
    body = []
    for r in rows:
        tpl = "" if r["frames"] is None else f"{r['tracked']}/{r['predicted']}/{r['lost']}"
        err = r["error"] or ""
        body.append((
            r["session"], r["status"], _cell("frames", r["frames"]), tpl, _cell("time_s", r["time_s"]),
            _cell("session_frames_per_s", r["session_frames_per_s"]), _cell("lm", r["landmark_mean_mm"]),
            err if len(err) <= width else err[: width - 3] + "...",
        ))
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in [head, *body]]
    return "\n".join(lines)
