"""``torchtrack sweep SWEEP.toml``: config sweeps, batched where the settings allow.

A sweep file names the sessions, a base config and the settings to try::

    [sweep]
    sessions = ["sessions/groove-a"]      # relative to the sweep file
    base_config = "default.toml"           # optional; the defaults when omitted
    out = "sweep-out"                      # optional (default: "sweep-out"); --out overrides
    frames = [0, 30]                       # optional frame range, end exclusive
    rank_by = "landmark_mean_mm"           # optional; --rank-by overrides
    max_batch = 64                         # optional: at most this many batch elements per run

    [sweep.synthetic.groove-b]             # optional: a synthetic session, rendered into
    protocol = "groove"                    # <out>/sessions/groove-b when it is not there yet
    frames = 30
    size = [320, 240]
    seed = 1

    [grid]                                 # the cartesian product of these values
    "filter.acc_std" = [30.0, 60.0]
    "matching.eps_scale" = [0.8, 1.0]

    [[list]]                               # and/or explicit settings, after the grid's
    "filter.iterations" = 3
    "filter.acc_std" = 120.0

Any key of :mod:`torchtrack.config` may be swept (``group.key``); every setting is validated
by the config's own checks before any work starts. Settings that differ only in
:data:`~torchtrack.tracker.PER_BATCH_SETTINGS` (the filter's noise levels, damping, initial
spreads, gates, lost thresholds, Huber threshold, common outline offset and search damping, the
matching's ``eps_scale`` and ``max_distance_px``, the
evidence's ``unsupported_weight``) are tracked together as one batch, in which every session's
frames are decoded once and its image evidence shared; the others become separate runs.

The output folder holds one result folder per setting and session
(``<out>/<setting>/<session>/``, the files of docs/session-format.md), the ranked table
``sweep.csv`` (also printed), ``sweep.json`` with the per-session figures, and TensorBoard
hparams under ``<out>/tb``. The base config's ``[output]`` table is overridden: the results'
own per-frame TensorBoard logs are written only with ``--run-logs``, progress bars follow
``--no-progress``.

A batched setting's estimates are those of its separate run up to the region of interest:
the evidence of a session is extracted in the union of its elements' regions, slightly larger
than each one's own (with regions covering the whole frame, ``appearance.roi_margin_px`` large,
they agree to round-off in float64). Settings that lose track of a limb are sensitive to such
small differences, and to float32 rounding, which differs between batch sizes. With
``--separate-evidence`` every setting's evidence is extracted in its own region: the
estimates are those of separate runs (float64: to round-off), and only the frame decoding and
the filter's batching are shared.

Metrics per setting, over its sessions: ``landmark_mean_mm`` (mean position error of the
landmarks, the geometry-free links on fixed joints such as fingertips, averaged over sessions),
``landmark_max_mm`` (worst over sessions), ``joint_mean_deg``, ``joint_max_deg``,
``lost_frames`` (summed), ``session_frames_per_s`` (throughput of the run the setting was
tracked in: settings batched together share it).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchtrack._files import short_repr
from torchtrack.errors import ConfigError, TorchtrackError

__all__ = [
    "METRICS",
    "Setting",
    "SweepSpec",
    "MAX_SETTINGS",
    "count_settings",
    "load_sweep",
    "plan_runs",
    "run_sweep",
    "rank_rows",
    "format_table",
    "add_arguments",
    "run_from_args",
]

#: Ranking metrics: name -> whether higher is better.
METRICS: dict[str, bool] = {
    "landmark_mean_mm": False,
    "landmark_max_mm": False,
    "joint_mean_deg": False,
    "joint_max_deg": False,
    "lost_frames": False,
    "session_frames_per_s": True,
}

_SWEEP_KEYS = ("sessions", "synthetic", "base_config", "out", "frames", "rank_by", "max_batch")
_SYNTH_KEYS = ("protocol", "frames", "size", "seed", "noise", "shape_error_mm", "rig")
_TOP_TABLES = ("sweep", "grid", "list")


@dataclass(frozen=True)
class Setting:
    """One point of the sweep.

    Attributes:
        index: position in the sweep: the grid's points (last key fastest), then the list's entries.
        name: its result folder, ``setting-00``...
        values: the swept keys (``"filter.acc_std"``) and the values this setting gives them.
        config: the full validated :class:`~torchtrack.config.TrackerConfig`.
    """

    index: int
    name: str
    values: dict[str, Any]
    config: Any


@dataclass(frozen=True)
class SyntheticSession:
    """A synthetic session the sweep renders when missing: ``name`` and the ``synthesize`` arguments."""

    name: str
    protocol: str
    options: dict[str, Any]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep file.

    Attributes:
        path: the sweep file.
        sessions: session folders (resolved against the sweep file's folder).
        synthetic: synthetic sessions to render under ``<out>/sessions/``.
        base_config: the config every setting starts from.
        base_source: where it came from (a path, or ``"defaults"``).
        out: the output folder named by the file (None: ``sweep-out`` beside it).
        frames: (start, end) or None.
        rank_by: the ranking metric.
        max_batch: at most this many batch elements per run (None: no limit).
        keys: the swept keys, in order of first appearance.
        settings: the settings.
    """

    path: Path
    sessions: tuple[Path, ...]
    synthetic: tuple[SyntheticSession, ...]
    base_config: Any
    base_source: str
    out: Path | None
    frames: tuple[int, int] | None
    rank_by: str
    max_batch: int | None
    keys: tuple[str, ...]
    settings: tuple[Setting, ...]


# ---------------------------------------------------------------------------------------------- parsing
def _flatten(path: Path, table: str, data: dict) -> dict[str, Any]:
    """``{"filter.acc_std": v}`` from quoted dotted keys or nested tables (``filter.acc_std = v``)."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        items = [(f"{k}.{k2}", v2) for k2, v2 in v.items()] if isinstance(v, dict) else [(k, v)]
        for key, value in items:
            if key.count(".") != 1 or not all(key.split(".")):
                raise ConfigError(path, f"[{table}] key '{key}' must be 'table.key', e.g. 'filter.acc_std'")
            if key in out:
                raise ConfigError(path, f"[{table}] key '{key}' is given twice")
            out[key] = value
    return out


def _nest(values: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for key, v in values.items():
        group, name = key.split(".")
        out.setdefault(group, {})[name] = v
    return out


def _checked_config(path: Path, base: dict, values: dict[str, Any], where: str):
    """The validated config ``base`` + ``values``; a bad key or value is one ConfigError naming it."""
    from torchtrack.config import config_from_dict

    merged = {group: dict(v) for group, v in base.items()}
    for group, v in _nest(values).items():
        merged.setdefault(group, {}).update(v)
    try:
        return config_from_dict(merged, source=path)
    except ConfigError as exc:
        raise ConfigError(path, f"{where}: {exc.problem}") from None


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _parse_synthetic(path: Path, data) -> tuple[SyntheticSession, ...]:
    if not isinstance(data, dict):
        raise ConfigError(path, "[sweep] synthetic must be a table of [sweep.synthetic.NAME] tables")
    out = []
    for name, opts in data.items():
        where = f"[sweep.synthetic.{name}]"
        if not isinstance(opts, dict):
            raise ConfigError(path, f"{where} must be a table")
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise ConfigError(path, f"{where}: '{name}' is not a usable folder name")
        for k in opts:
            if k not in _SYNTH_KEYS:
                raise ConfigError(path, f"{where}: unknown key '{k}' (known: {', '.join(_SYNTH_KEYS)})")
        protocol = opts.get("protocol")
        if not isinstance(protocol, str):
            raise ConfigError(path, f"{where}: protocol (a string, e.g. \"groove\") is required")
        checks = {
            "frames": lambda v: _int(v) and 2 <= v <= 100_000,
            "size": lambda v: isinstance(v, list) and len(v) == 2 and all(_int(x) and 8 <= x <= 8192 for x in v),
            "seed": lambda v: _int(v) and 0 <= v < 2**63,
            "noise": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 255,
            "shape_error_mm": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1000,
            "rig": lambda v: isinstance(v, str),
        }
        what = {
            "frames": "an integer in 2..100000", "size": "[width, height], integers in 8..8192",
            "seed": "a 64-bit integer >= 0", "noise": "a number in 0..255 (grey levels)",
            "shape_error_mm": "a number in 0..1000", "rig": "a string",
        }
        for k, ok in checks.items():
            if k in opts and not ok(opts[k]):
                raise ConfigError(path, f"{where} {k} must be {what[k]}, got {short_repr(opts[k])}")
        options = {k: v for k, v in opts.items() if k != "protocol"}
        if "size" in options:
            options["size"] = tuple(options["size"])
        out.append(SyntheticSession(name, protocol, options))
    return tuple(out)


#: Most settings a sweep may expand to unless told otherwise (``--max-settings``).
MAX_SETTINGS = 10_000


def count_settings(grid_sizes: Sequence[int], n_listed: int) -> int:
    """Settings of a sweep: the product of the grid's value counts (none without a grid), plus the list's.

    >>> count_settings([3, 4], 2)
    14
    """
    return (math.prod(grid_sizes) if grid_sizes else 0) + n_listed


def load_sweep(path: str | Path, *, max_settings: int = MAX_SETTINGS) -> SweepSpec:
    """Read and validate a sweep file: every setting is checked before any work starts.

    The settings are counted before anything is expanded: a sweep of more than ``max_settings`` is
    refused at once, however large its grid.

    Raises:
        ConfigError: an unknown table or key, a bad value, an empty grid, more than ``max_settings``
            settings, a setting the config rejects.
    """
    from torchtrack._files import read_toml
    from torchtrack.config import config_to_dict, load_config

    path = Path(path)
    doc = read_toml(path, ConfigError, missing="sweep file not found")
    here = path.parent
    for table in doc:
        if table not in _TOP_TABLES:
            raise ConfigError(path, f"unknown table [{table}] (known: [sweep], [grid], [[list]])")
    sweep = doc.get("sweep", {})
    if not isinstance(sweep, dict):
        raise ConfigError(path, "[sweep] must be a table")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise ConfigError(path, f"unknown key '{key}' in [sweep] (known: {', '.join(_SWEEP_KEYS)})")

    sessions = sweep.get("sessions", [])
    if not isinstance(sessions, list) or not all(isinstance(s, str) and s for s in sessions):
        raise ConfigError(path, "[sweep] sessions must be a list of session folders (strings)")
    synthetic = _parse_synthetic(path, sweep.get("synthetic", {}))
    if not sessions and not synthetic:
        raise ConfigError(path, "[sweep] names no session: give sessions = [...] or [sweep.synthetic.NAME] tables")
    for key in ("base_config", "out"):
        if key in sweep and not (isinstance(sweep[key], str) and sweep[key]):
            raise ConfigError(path, f"[sweep] {key} must be a path (a string)")
    frames = sweep.get("frames")
    if frames is not None:
        if not (isinstance(frames, list) and len(frames) == 2 and all(_int(f) for f in frames)
                and 0 <= frames[0] < frames[1]):
            raise ConfigError(path, f"[sweep] frames must be [start, end] with 0 <= start < end, got {frames!r}")
        frames = (frames[0], frames[1])
    rank_by = sweep.get("rank_by", "landmark_mean_mm")
    if rank_by not in METRICS:
        raise ConfigError(path, f"[sweep] rank_by must be one of {', '.join(METRICS)}, got {rank_by!r}")
    max_batch = sweep.get("max_batch")
    if max_batch is not None and not (_int(max_batch) and max_batch >= 1):
        raise ConfigError(path, f"[sweep] max_batch must be an integer >= 1, got {max_batch!r}")

    if "base_config" in sweep:
        base_path = here / sweep["base_config"]
        base_cfg = load_config(base_path)  # its own errors name it
        base_source = str(base_path)
    else:
        base_cfg, base_source = load_config(None), "defaults"
    base = config_to_dict(base_cfg)

    grid_doc = doc.get("grid", {})
    if not isinstance(grid_doc, dict):
        raise ConfigError(path, "[grid] must be a table of 'table.key' = [values]")
    grid = _flatten(path, "grid", grid_doc)
    for key, values in grid.items():
        if not isinstance(values, list):
            raise ConfigError(path, f"[grid] {key} must be an array of values, got {short_repr(values)}")
        if not values:
            raise ConfigError(path, f"[grid] {key} is an empty array: nothing to sweep")
    entries = doc.get("list", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ConfigError(path, "[[list]] must be an array of tables")
    n_settings = count_settings([len(v) for v in grid.values()], len(entries))
    if n_settings > max_settings:
        sizes = " x ".join(str(len(v)) for v in grid.values()) or "0"
        raise ConfigError(
            path,
            f"the sweep has {n_settings} settings ([grid] {sizes}, [[list]] {len(entries)}), more than the "
            f"limit of {max_settings} (--max-settings)",
        )
    for key, values in grid.items():
        for v in values:  # each value on its own: the error names the key and the value
            _checked_config(path, base, {key: v}, f"[grid] {key}")
    listed = []
    for i, e in enumerate(entries, 1):
        flat = _flatten(path, f"list {i}", e)
        for key, v in flat.items():
            _checked_config(path, base, {key: v}, f"[[list]] entry {i} {key}")
        listed.append(flat)
    if not grid and not listed:
        raise ConfigError(path, "empty grid: the sweep has no settings ([grid] has no keys and there is no [[list]])")

    points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else []
    combos = points + listed
    keys: list[str] = []
    for c in combos:
        keys.extend(k for k in c if k not in keys)
    width = max(2, len(str(len(combos) - 1)))
    settings = []
    for i, values in enumerate(combos):
        cfg = _checked_config(path, base, values, f"setting {i} ({_label(values)})")
        full = config_to_dict(cfg)
        shown = {k: full[k.split(".")[0]][k.split(".")[1]] for k in keys}
        settings.append(Setting(i, f"setting-{i:0{width}d}", shown, cfg))
    return SweepSpec(
        path=path,
        sessions=tuple((here / s) for s in sessions),
        synthetic=synthetic,
        base_config=base_cfg,
        base_source=base_source,
        out=(here / sweep["out"]) if "out" in sweep else None,
        frames=frames,
        rank_by=rank_by,
        max_batch=max_batch,
        keys=tuple(keys),
        settings=tuple(settings),
    )


def _label(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in values.items()) or "base config"


# ---------------------------------------------------------------------------------------------- planning
def _shared_key(config) -> str:
    """The part of a config that one batch must share (everything outside PER_BATCH_SETTINGS)."""
    from torchtrack.config import config_to_dict
    from torchtrack.tracker import PER_BATCH_SETTINGS

    d = config_to_dict(config)
    for group, keys in PER_BATCH_SETTINGS.items():
        for k in keys:
            d[group].pop(k, None)
    return json.dumps(d, sort_keys=True)


def plan_runs(settings: Sequence[Setting], n_sessions: int, max_batch: int | None = None) -> list[list[Setting]]:
    """Group the settings into runs: settings that differ only in per-batch keys share a run.

    Args:
        settings: the sweep's settings.
        n_sessions: sessions tracked under every setting (batch elements per setting).
        max_batch: at most this many batch elements (settings x sessions) per run; None: no limit.

    Returns:
        the runs, each a list of settings, in the order of the settings' first appearance.
    """
    groups: dict[str, list[Setting]] = {}
    for s in settings:
        groups.setdefault(_shared_key(s.config), []).append(s)
    per_run = len(settings) if max_batch is None else max(1, max_batch // max(1, n_sessions))
    return [g[i : i + per_run] for g in groups.values() for i in range(0, len(g), per_run)]


# ---------------------------------------------------------------------------------------------- metrics
def _landmarks(session) -> list[str]:
    """The model's landmark links (fingertips, the chin); all links when there are none."""
    return list(session.urdf.landmark_links or session.urdf.link_names)


def _session_metrics(session_dir: Path, result_dir: Path, landmarks: list[str]) -> dict[str, float]:
    from torchtrack.evaluate import evaluate

    run = json.loads((result_dir / "run.json").read_text())
    out = {
        "lost_frames": int(run["frame_counts"]["lost"]),
        "session_frames_per_s": float(run["timings"]["session_frames_per_s"] or math.nan),
        "tracking_s": float(run["timings"]["tracking_s"]),
        "batch": int(run["batch_size"]),
    }
    nan = math.nan
    acc = {"landmark_mean_mm": nan, "landmark_max_mm": nan, "joint_mean_deg": nan, "joint_max_deg": nan}
    if (session_dir / "ground_truth" / "links.csv").is_file():
        ev = evaluate(session_dir, result_dir)
        links = [e for e in ev.links if e.link in landmarks] or ev.links
        acc["landmark_mean_mm"] = sum(e.mean_mm for e in links) / len(links)
        acc["landmark_max_mm"] = max(e.max_mm for e in links)
        rot = [e for e in ev.joints if e.unit == "deg"]  # prismatic joints are in millimetres
        if rot:
            acc["joint_mean_deg"] = sum(e.mean_deg for e in rot) / len(rot)
            acc["joint_max_deg"] = max(e.max_deg for e in rot)
    return {**acc, **out}


def _combine(per_session: list[dict[str, float]]) -> dict[str, float]:
    """Over sessions: means averaged, maxima the worst, lost frames summed, speed of the run."""

    def agg(key, fn):
        vals = [m[key] for m in per_session]
        return math.nan if any(v != v for v in vals) else fn(vals)

    mean = lambda v: sum(v) / len(v)  # noqa: E731
    return {
        "landmark_mean_mm": agg("landmark_mean_mm", mean),
        "landmark_max_mm": agg("landmark_max_mm", max),
        "joint_mean_deg": agg("joint_mean_deg", mean),
        "joint_max_deg": agg("joint_max_deg", max),
        "lost_frames": agg("lost_frames", sum),
        "session_frames_per_s": agg("session_frames_per_s", mean),
        "tracking_s": agg("tracking_s", mean),
        "batch": agg("batch", max),
    }


def rank_rows(rows: list[dict[str, Any]], rank_by: str) -> list[dict[str, Any]]:
    """Sort rows (dicts holding ``rank_by``) best first, NaN last, ties in sweep order; sets ``rank``."""
    if rank_by not in METRICS:
        raise ConfigError(None, f"rank-by must be one of {', '.join(METRICS)}, got {rank_by!r}")
    sign = -1.0 if METRICS[rank_by] else 1.0

    def key(r):
        v = r[rank_by]
        return (v != v, sign * v if v == v else 0.0, r["index"])

    ranked = sorted(rows, key=key)
    for i, r in enumerate(ranked, 1):
        r["rank"] = i
    return ranked


_COLUMNS = ("landmark_mean_mm", "landmark_max_mm", "joint_mean_deg", "joint_max_deg", "lost_frames",
            "session_frames_per_s", "batch", "run")


def _cell(v, metric: bool) -> str:
    if isinstance(v, float):
        return "nan" if v != v else (f"{v:.2f}" if metric else f"{v:g}")
    return str(v)


def format_table(rows: list[dict[str, Any]], keys: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the printed table (the CSV has the same columns, at full precision)."""
    header = ["rank", "setting", *keys, *_COLUMNS]
    cells = [[_cell(r["values"][h], False) if h in keys else _cell(r[h], True) for h in header] for r in rows]
    return header, cells


def _print_table(header: list[str], cells: list[list[str]], log: Callable[[str], None]) -> None:
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
    log("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    for c in cells:
        log("  ".join(x.rjust(w) for x, w in zip(c, widths)))


def _write_csv(path: Path, header: list[str], rows: list[dict[str, Any]], keys: Sequence[str]) -> None:
    import csv
    import io

    from torchtrack.io.results import atomic_write_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([r["rank"], r["setting"], *(r["values"][k] for k in keys),
                    *(repr(r[c]) if isinstance(r[c], float) else r[c] for c in _COLUMNS)])
    atomic_write_text(path, buf.getvalue())


def _no_nan(x):
    """NaN as null: strict JSON."""
    if isinstance(x, float) and x != x:
        return None
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    return x


def _hparam_value(v):
    return v if isinstance(v, (bool, int, float, str)) else str(v)


def _write_hparams(tb_dir: Path, rows: list[dict[str, Any]], keys: Sequence[str]) -> None:
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(log_dir=str(tb_dir))
    try:
        for r in sorted(rows, key=lambda r: r["index"]):
            hp = {k: _hparam_value(r["values"][k]) for k in keys}
            metrics = {f"sweep/{m}": float(r[m]) for m in METRICS}
            w.add_hparams(hp, metrics, run_name=r["setting"])
    finally:
        w.close()


# ---------------------------------------------------------------------------------------------- running
def _session_labels(paths: Sequence[Path]) -> list[str]:
    labels: list[str] = []
    for p in paths:
        name = p.resolve().name or "session"
        label, n = name, 2
        while label in labels:
            label, n = f"{name}-{n}", n + 1
        labels.append(label)
    return labels


def _prepare_synthetic(spec: SweepSpec, out: Path, log: Callable[[str], None]) -> list[Path]:
    """Render the missing synthetic sessions; check the present ones were made with the same options."""
    from torchtrack.io import open_session
    from torchtrack.synth.generate import synthesize

    paths = []
    for syn in spec.synthetic:
        folder = out / "sessions" / syn.name
        where = f"[sweep.synthetic.{syn.name}]"
        if (folder / "session.toml").is_file():
            s = open_session(folder)
            made = s.extra.get("synthetic", {})
            o = syn.options
            want = {"protocol": syn.protocol, "seed": o.get("seed", 0), "size": list(o.get("size", (640, 480))),
                    "noise_sigma": float(o.get("noise", 2.0)), "rig": str(o.get("rig", "orthogonal3")),
                    "shape_error_mm": float(o.get("shape_error_mm", 3.0))}
            have = {k: made.get(k) for k in want}
            frames_ok = "frames" not in o or s.n_frames == o["frames"]
            if have != want or not frames_ok:
                raise ConfigError(spec.path, f"{where}: {folder} exists but was made with other options; remove it")
        elif folder.exists():
            raise ConfigError(spec.path, f"{where}: {folder} exists and is not a session; remove it")
        else:
            log(f"rendering {syn.protocol} into {folder}")
            try:
                synthesize(syn.protocol, folder, progress=False, **syn.options)
            except ConfigError as exc:
                raise ConfigError(spec.path, f"{where}: {exc.problem}") from None
        paths.append(folder)
    return paths


def _same_settings(a: dict, b: dict) -> bool:
    """Configs equal in every setting that can change results (:func:`~torchtrack.config.result_settings`)."""
    from torchtrack.config import result_settings

    return result_settings(a) == result_settings(b)


def run_sweep(
    spec: SweepSpec,
    out: str | Path | None = None,
    *,
    rank_by: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    device: str = "cpu",
    dtype=None,
    progress: bool | None = None,
    run_logs: bool = False,
    max_batch: int | None = None,
    share_evidence: bool = True,
    log: Callable[[str], None] = print,
    model: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Track every session under every setting, evaluate, rank and write the tables.

    Args:
        spec: the sweep (:func:`load_sweep`).
        out: the output folder (default: the sweep file's ``out``, else ``sweep-out`` beside it).
        rank_by: the ranking metric (default: the sweep file's, else ``landmark_mean_mm``).
        overwrite: replace earlier results.
        resume: keep the finished results of settings tracked before (their recorded config must match).
        device: torch device.
        dtype: torch.float32 (default) or torch.float64.
        progress: show progress bars (default: the base config's choice).
        run_logs: also write every result's per-frame TensorBoard logs (``<result>/tb``; they cost about
            as much as the tracking of a batched run). The sweep's hparams are written either way.
        max_batch: at most this many batch elements per run (default: the sweep file's, else no limit).
        share_evidence: the settings of a run share each session's image evidence, extracted in the union of
            their regions of interest; False: each its own (results identical to separate runs, slower).
        log: where the lines of the report go.
        model: track every session with this URDF instead of its own model.

    Returns:
        the ranked rows: ``rank``, ``index``, ``setting``, ``values``, the metrics, ``run`` and ``sessions``
        (per-session figures).
    """
    import shutil

    import torch

    from torchtrack.config import config_to_dict
    from torchtrack.io import open_session
    from torchtrack.io.results import atomic_write_text
    from torchtrack.pipeline import track_sessions

    dtype = torch.float32 if dtype is None else dtype
    rank_by = rank_by or spec.rank_by
    if rank_by not in METRICS:
        raise ConfigError(None, f"--rank-by must be one of {', '.join(METRICS)}, got {rank_by!r}")
    if overwrite and resume:
        raise TorchtrackError(None, "--overwrite and --resume exclude each other")
    out = Path(out) if out is not None else (spec.out or spec.path.parent / "sweep-out")
    if out.exists() and not out.is_dir():
        raise TorchtrackError(out, "the sweep's output folder is a file")
    for p in spec.sessions:
        if not (p / "session.toml").is_file():
            raise TorchtrackError(p, "not a session folder (no session.toml)")
    synth_labels = [s.name for s in spec.synthetic]
    labels = _session_labels(spec.sessions)
    labels = [*labels, *(n if n not in labels else f"{n}-synthetic" for n in synth_labels)]
    max_batch = max_batch if max_batch is not None else spec.max_batch
    n_sessions = len(labels)
    runs = plan_runs(spec.settings, n_sessions, max_batch)

    # results already there: refused, replaced or (resume) kept -- decided before any work
    done: set[int] = set()
    for s in spec.settings:
        present = [out / s.name / lab for lab in labels if (out / s.name / lab / "run.json").is_file()]
        if not present:
            continue
        if not overwrite and not resume:
            raise TorchtrackError(
                present[0], "results exist; pass --overwrite to replace them or --resume to keep them"
            )
        if resume and len(present) == n_sessions:
            want = json.loads(json.dumps(config_to_dict(s.config)))
            for p in present:
                have = json.loads((p / "run.json").read_text()).get("config", {})
                if not _same_settings(have, want):
                    raise TorchtrackError(p, f"results were tracked with other settings than {s.name}'s; "
                                             "pass --overwrite")
            done.add(s.index)

    sessions = [*spec.sessions, *_prepare_synthetic(spec, out, log)]
    opened = [open_session(p, allow_outside_meshes=spec.base_config.model.allow_outside_meshes) for p in sessions]
    marks = [_landmarks(s) for s in opened]
    if spec.frames is not None:
        start, end = spec.frames
        longest = max(opened, key=lambda s: s.n_frames)
        bad = next((s for s in opened if start >= s.n_frames), longest if end > longest.n_frames else None)
        if bad is not None:
            raise ConfigError(spec.path, f"[sweep] frames = [{start}, {end}] lies outside {bad.root}'s "
                                         f"{bad.n_frames} frames")
    if rank_by not in ("lost_frames", "session_frames_per_s"):
        for p in sessions:
            if not (p / "ground_truth" / "links.csv").is_file():
                raise TorchtrackError(p, f"no ground truth to rank by {rank_by}; rank by session_frames_per_s")
    if overwrite and (out / "tb").is_dir():
        shutil.rmtree(out / "tb")  # no mix of old and new hparams

    show = spec.base_config.output.progress if progress is None else progress
    log(f"{len(spec.settings)} settings x {n_sessions} session(s) in {len(runs)} run(s) -> {out}")
    run_of: dict[int, int] = {}
    for r, run in enumerate(runs, 1):
        for s in run:
            run_of[s.index] = r
        todo = [s for s in run if s.index not in done]
        if not todo:
            log(f"run {r}/{len(runs)}: {', '.join(s.name for s in run)} already tracked")
            continue
        elems = [(s, p, lab) for s in todo for p, lab in zip(sessions, labels)]
        configs = [s.config.replace(output={"progress": show, "tensorboard": run_logs}) for s, _, _ in elems]
        log(f"run {r}/{len(runs)}: {len(todo)} setting(s) x {n_sessions} session(s) = {len(elems)} batch elements")
        track_sessions(
            [p for _, p, _ in elems], [out / s.name / lab for s, _, lab in elems], configs,
            overwrite=overwrite or resume, device=device, dtype=dtype, frames=spec.frames,
            config_source=f"{spec.path} ({spec.base_source})", share_evidence=share_evidence, model=model,
        )

    rows = []
    for s in spec.settings:
        per = [_session_metrics(p, out / s.name / lab, m) for p, lab, m in zip(sessions, labels, marks)]
        rows.append({"index": s.index, "setting": s.name, "values": dict(s.values), **_combine(per),
                     "run": run_of[s.index], "sessions": dict(zip(labels, per))})
    rows = rank_rows(rows, rank_by)
    header, cells = format_table(rows, spec.keys)
    _write_csv(out / "sweep.csv", header, rows, spec.keys)
    doc = {"sweep": str(spec.path), "rank_by": rank_by, "sessions": dict(zip(labels, map(str, sessions))),
           "keys": list(spec.keys), "rows": _no_nan(rows)}
    atomic_write_text(out / "sweep.json", json.dumps(doc, indent=2, default=str))
    _write_hparams(out / "tb", rows, spec.keys)
    log(f"ranked by {rank_by} ({'higher' if METRICS[rank_by] else 'lower'} is better):")
    _print_table(header, cells, log)
    log(f"wrote {out / 'sweep.csv'}")
    return rows


# ---------------------------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's arguments."""
    parser.add_argument("sweep", help="sweep file (TOML): [sweep] sessions, [grid] and/or [[list]] settings")
    parser.add_argument("--out", help="output folder (default: the sweep file's 'out', else sweep-out beside it)")
    parser.add_argument("--rank-by", choices=tuple(METRICS), help="ranking metric (default: landmark_mean_mm)")
    parser.add_argument("--overwrite", action="store_true", help="replace earlier results")
    parser.add_argument("--resume", action="store_true", help="keep the finished settings of an earlier sweep")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--max-batch", type=int, help="at most this many batch elements (settings x sessions) per run")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--run-logs", action="store_true", help="also write each result's per-frame TensorBoard logs (slow)"
    )
    parser.add_argument(
        "--separate-evidence", action="store_true",
        help="extract every setting's evidence in its own region of interest: results identical to separate runs "
             "(slower)",
    )
    parser.add_argument("--dry-run", action="store_true", help="check the sweep file and print the plan only")
    parser.add_argument("--model", metavar="URDF", help="track every session with this model (e.g. from acquire)")
    parser.add_argument(
        "--max-settings", type=int, default=MAX_SETTINGS,
        help=f"refuse a sweep of more settings than this (default {MAX_SETTINGS}), also under --dry-run",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    if args.max_settings < 1:
        raise TorchtrackError(None, f"--max-settings must be at least 1, got {args.max_settings}")
    spec = load_sweep(args.sweep, max_settings=args.max_settings)  # validated before any work starts
    if args.max_batch is not None and args.max_batch < 1:
        raise TorchtrackError(None, f"--max-batch must be at least 1, got {args.max_batch}")
    if args.dry_run:
        n = len(spec.sessions) + len(spec.synthetic)
        runs = plan_runs(spec.settings, n, args.max_batch if args.max_batch is not None else spec.max_batch)
        print(f"{len(spec.settings)} settings x {n} session(s) in {len(runs)} run(s)")
        for r, run in enumerate(runs, 1):
            print(f"run {r}: " + "; ".join(f"{s.name} ({_label(s.values)})" for s in run))
        return 0
    import torch

    if args.threads is not None:
        if args.threads < 1:
            raise TorchtrackError(None, f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    run_sweep(
        spec, args.out, rank_by=args.rank_by, overwrite=args.overwrite, resume=args.resume, device=args.device,
        dtype={"float32": torch.float32, "float64": torch.float64}[args.dtype],
        progress=False if args.no_progress else None, run_logs=args.run_logs, max_batch=args.max_batch,
        share_evidence=not args.separate_evidence, model=args.model,
    )
    return 0
