"""``torchtrack track``: sessions in, results out.

Sessions that share a subject model, a rig and a frame rate are tracked together, as
one batch of the filter. Each gets a result folder holding the files of
docs/session-format.md, the config used (``config.toml``) and TensorBoard logs (``tb/``).

A batch element may also carry settings of its own (``config`` as one config per
element), and a session may appear more than once: its frames are then decoded once and
its image evidence shared (see :class:`~torchtrack.tracker.Tracker`). That is how a
config sweep tracks many settings in one run.
"""

from __future__ import annotations

import hashlib
import platform
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torchtrack.config import TrackerConfig, config_to_dict
from torchtrack.errors import TorchtrackError

__all__ = ["track_sessions", "start_poses", "package_versions"]


def package_versions() -> dict[str, str]:
    """Versions of torchtrack and the libraries that shape its results."""
    import importlib.metadata as md

    from torchtrack import __version__

    out = {"python": platform.python_version(), "torchtrack": __version__}  # the code that ran, installed or not
    for name in ("torch", "kornia", "pytorch-kinematics", "numpy", "trimesh", "scipy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _model_key(session) -> str:
    """A digest of the subject model: the URDF and the mesh files it references."""
    from torchtrack.model.urdf import MeshGeometry

    h = hashlib.sha256(Path(session.urdf_path).read_bytes())
    meshes = {v.geometry.filename: v.geometry.path for link in session.urdf.links for v in link.visuals
              if isinstance(v.geometry, MeshGeometry)}
    for name in sorted(meshes):  # as the URDF names them: the same model in two sessions hashes alike
        h.update(name.encode())
        h.update(Path(meshes[name]).read_bytes())
    return h.hexdigest()


def _check_compatible(sessions, same_model: bool = True) -> None:
    first = sessions[0]
    key = _model_key(first) if same_model else None
    for s in sessions[1:]:
        if s.fps != first.fps:
            raise TorchtrackError(s.root, f"frame rate {s.fps} differs from {first.root}'s {first.fps}")
        if same_model and _model_key(s) != key:
            raise TorchtrackError(s.root, f"subject model differs from {first.root}'s: track them separately")
        a, b = s.cameras, first.cameras
        same = (
            a.names == b.names
            and torch.equal(a.K, b.K) and torch.equal(a.dist, b.dist)
            and torch.equal(a.R, b.R) and torch.equal(a.t, b.t) and torch.equal(a.sizes, b.sizes)
        )
        if not same:
            raise TorchtrackError(s.root, f"camera rig differs from {first.root}'s: track them separately")
        if not np.allclose(s.root_pose(), first.root_pose()):
            raise TorchtrackError(s.root, f"model root pose differs from {first.root}'s")


def _frame_source(load):
    """``source(k) -> images[s][c]`` (or a reason string), one row per session, from ``load`` (a
    :class:`~torchtrack.lookahead.FrameLoader`); frame k+1 is decoded in the background while frame
    k is being tracked (decoding releases the GIL), and ``source.ahead(k + 1)`` is its future."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frames")
    pending: dict[int, object] = {}
    last: dict[int, object] = {}  # the frame asked for last: the start search and the loop both read it

    def source(k: int):
        if k in last:
            return last[k]
        fut = pending.pop(k, None)
        images = fut.result() if fut is not None else load(k)
        pending.clear()
        pending[k + 1] = pool.submit(load, k + 1)
        last.clear()
        last[k] = images
        return images

    source.ahead = pending.get  # type: ignore[attr-defined]  # frame k+1 is decoding once frame k is asked for
    source.close = lambda: pool.shutdown(wait=True, cancel_futures=True)  # type: ignore[attr-defined]
    return source


def _start_row(model, start: tuple[torch.Tensor, dict], k: int) -> torch.Tensor:
    """The start of hypothesis ``k`` of a session: the start pose for k = 0, then the search's
    alternatives (distinct poses that fit about as well), then the start pose again."""
    q, info = start
    alternatives = info.get("alternatives") or []
    if 1 <= k <= len(alternatives):
        return model.q_from_dict(alternatives[k - 1]["q"])
    return q


def _hypotheses_record(q: torch.Tensor, log_w: torch.Tensor, group: torch.Tensor, best: list[int]) -> list[dict]:
    """Per session: its best row's index among its hypotheses, their weights, and their spread (the
    largest weighted standard deviation of a joint), for ``run.json``."""
    out = []
    for g, b in enumerate(best):
        rows = torch.nonzero(group == g).flatten()
        w = log_w[rows].exp()
        mean = (w[:, None] * q[rows]).sum(0)
        spread = float(((w[:, None] * (q[rows] - mean) ** 2).sum(0)).sqrt().max())
        out.append({"best": int(b - rows[0]), "weights": [round(float(x), 4) for x in w],
                    "spread_rad": round(spread, 5)})
    return out


def start_poses(tracker, sessions, settings, source, start: int, end: int) -> list[tuple[torch.Tensor, dict]]:
    """The start pose of every session (image source) of ``tracker``, with its ``run.json`` record.

    ``[search] init`` decides (:func:`~torchtrack.search.find_start`): ``"given"`` takes
    ``[initial]`` (absent joints at 0); ``"auto"`` takes it when it fits the start frame and
    searches otherwise, or when the session has no ``[initial]``; ``"search"`` always searches. The
    search runs on the first frame from ``start`` whose silhouette is seen by at least
    ``min_views`` cameras; the frames before it are tracked from the found pose, predicted only.
    """
    from torchtrack.search import find_start

    model = tracker.model
    out: list[tuple[torch.Tensor, dict] | None] = [None] * len(sessions)
    todo = []
    for i, s in enumerate(sessions):
        given = model.q_from_dict(s.initial) if s.initial else None
        if settings.init == "given":
            q = given if given is not None else torch.zeros(model.n_dof, dtype=model.dtype, device=model.device)
            out[i] = (q, {"mode": "given", "source": "given", "frame": start})
        else:
            todo.append((i, given))
    k = start
    while todo and k < end:
        images = source(k)
        waiting = []
        for i, given in todo:
            sils = tracker.frame_silhouettes(images, i)
            views = sum(1 for m in sils if m is not None and bool(m.any()))
            if views < settings.min_views:
                waiting.append((i, given))
                continue
            root = tracker.root if tracker.root.dim() == 2 else tracker.root[tracker.sources.index(i)]
            q, info = find_start(model, tracker.cameras, root, sils, settings, given)
            if k > start:
                info["waited"] = f"frames {start}..{k - 1} have a silhouette in fewer than {settings.min_views} cameras"
            out[i] = (q, {**info, "frame": k})
        todo, k = waiting, k + 1
    for i, given in todo:  # no frame with enough evidence: start from [initial] or the rest pose
        q = given if given is not None else torch.zeros(model.n_dof, dtype=model.dtype, device=model.device)
        out[i] = (q, {"mode": settings.init, "source": "given", "frame": start,
                      "waited": f"no frame has a silhouette in {settings.min_views} cameras or more"})
    return out  # type: ignore[return-value]


def track_sessions(
    session_dirs: Sequence[str | Path],
    out_dirs: Sequence[str | Path],
    config: TrackerConfig | Sequence[TrackerConfig],
    *,
    overwrite: bool = False,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    frames: tuple[int, int] | None = None,
    config_source: str | None = None,
    share_evidence: bool = True,
    model: str | Path | None = None,
) -> list[dict]:
    """Track sessions (as one batch) and write one result folder each.

    Args:
        session_dirs: session folders, one per batch element; they must share model, rig and frame rate.
            A session named more than once (e.g. under several settings) is opened and decoded once.
        out_dirs: result folders, one per batch element.
        config: the tracker settings, or one config per batch element differing only in
            :data:`~torchtrack.tracker.PER_BATCH_SETTINGS` (else ``ValueError``); each result folder
            records its own.
        overwrite: replace earlier results.
        device: torch device of the filter and the model.
        dtype: float32 or float64.
        frames: (start, end) frame range, end exclusive (default: the whole sessions).
        config_source: where the config came from (recorded in run.json).
        share_evidence: elements of one session share its image evidence, extracted in the union of their
            regions of interest (False: each its own, as if tracked alone; see
            :class:`~torchtrack.tracker.Tracker`).
        model: a URDF to track with instead of the sessions' own models (e.g. one written by
            ``torchtrack acquire``); run.json records the model used.

    Returns:
        The run information written to each run.json.
    """
    import tomli_w
    from tqdm.auto import tqdm

    from torchtrack.io import open_session, write_results
    from torchtrack.io.outputs import ResultFolders
    from torchtrack.io.preflight import check_trackable
    from torchtrack.io.results import atomic_write_text
    from torchtrack.lookahead import FrameLoader
    from torchtrack.tblog import RunLogger
    from torchtrack.tracker import Tracker, initial_state, shared_config

    if len(session_dirs) != len(out_dirs) or not session_dirs:
        raise ValueError("give one output folder per session")
    configs = [config] * len(session_dirs) if isinstance(config, TrackerConfig) else list(config)
    if len(configs) != len(session_dirs):
        raise ValueError(f"{len(configs)} configs for {len(session_dirs)} sessions: give one config or one each")
    config = shared_config(configs)
    out_dirs = [Path(o) for o in out_dirs]
    resolved = [o.resolve() for o in out_dirs]
    if len(set(resolved)) != len(resolved):
        dup = next(o for o in resolved if resolved.count(o) > 1)
        raise TorchtrackError(dup, "two sessions would write the same result folder (same folder name?)")
    folders = ResultFolders(out_dirs, overwrite=overwrite)  # checked before anything is read or written
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise TorchtrackError(None, f"unknown device {device!r}: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TorchtrackError(None, f"device {device!r} asked for, but CUDA is not available here")
    allow = config.model.allow_outside_meshes
    unique: dict[Path, int] = {}  # each session folder is opened (and its frames decoded) once
    for p in session_dirs:
        unique.setdefault(Path(p).resolve(), len(unique))
    sources = [unique[Path(p).resolve()] for p in session_dirs]
    opened = [open_session(p, allow_outside_meshes=allow) for p in unique]
    _check_compatible(opened, same_model=model is None)
    sessions = [opened[i] for i in sources]  # per batch element
    first = sessions[0]
    n_frames = max(s.n_frames for s in sessions)
    start, end = (0, n_frames) if frames is None else frames
    if not (0 <= start < end <= n_frames):
        raise TorchtrackError(first.root, f"frame range {start}..{end} is outside 0..{n_frames}")
    for s in sessions:
        if start >= s.n_frames:
            raise TorchtrackError(s.root, f"frame range starts at {start}, past the session's {s.n_frames} frames")

    t_setup = time.perf_counter()
    if model is None:
        model_path = first.urdf_path
        model = first.load_model(node_budget=config.model.node_budget, dtype=dtype, device=device)
    else:
        from torchtrack.model import BodyModel

        model_path = Path(model).resolve()
        model = BodyModel.from_urdf(
            model_path, allow_outside=allow, node_budget=config.model.node_budget, dtype=dtype, device=device
        )
    check_trackable(first, model)  # the sessions share this model
    cameras = first.cameras.to(device=device, dtype=dtype)
    root = torch.as_tensor(first.root_pose(), dtype=dtype, device=device)
    for s in sessions:  # a model handed over from elsewhere must have the session's [initial] joints
        unknown = [k for k in s.initial if k not in model.joint_names]
        if unknown:
            raise TorchtrackError(
                s.root / "session.toml", f"[initial] names joint {unknown[0]!r}, which the model {model_path} lacks"
            )
    colour = config.evidence.colour
    backgrounds = [
        [None if s.has_masks else torch.from_numpy(s.background(c, colour=colour)) for c in cameras.names]
        for s in opened
    ]
    known = [[None if s.has_masks else s.background_known(c) for c in cameras.names] for s in opened]
    # K hypotheses of every session: K rows of the batch sharing its image source
    K = config.hypotheses.count
    group = torch.arange(len(sessions)).repeat_interleave(K)
    row_sources = [sources[int(g)] for g in group]
    row_configs = [configs[int(g)] for g in group]
    loader = FrameLoader(list(unique), cameras.names, colour, allow_outside_meshes=allow, sessions=opened)
    tracker = Tracker(
        model, cameras, row_configs, first.fps, root, backgrounds, sources=row_sources,
        share_evidence=share_evidence, known=known, frame_loader=loader,
    )
    source = _frame_source(loader)
    try:
        starts = start_poses(tracker, opened, tracker.search_settings, source, start, end)
    except BaseException:
        source.close()
        tracker.close()
        raise
    q0 = torch.stack([_start_row(model, starts[row_sources[r]], r % K) for r in range(len(group))])
    q0 = q0.to(device=device, dtype=dtype)
    searched = torch.tensor([starts[i][1]["source"] == "search" for i in row_sources])
    q_std = torch.where(searched, config.search.start_q_std, float("nan"))
    u0, P0 = initial_state(model, q0, row_configs, q_std=q_std)
    folders.create()  # validation is over: from here on, a failure discards what was written
    for o in out_dirs:
        if overwrite and (o / "tb").is_dir():
            shutil.rmtree(o / "tb")  # no mix of old and new TensorBoard runs
    logger = RunLogger(out_dirs, model.part_names, list(cameras.names)) if config.output.tensorboard else None
    setup_s = time.perf_counter() - t_setup

    reports = []
    totals: dict[str, float] = {}
    t_run = time.perf_counter()
    bar = tqdm(total=end - start, desc="tracking", unit="frame", disable=not config.output.progress)
    finished = False
    try:
        hyp = group if K > 1 else None
        for rep in tracker.motion_estimation(start, end, u0, P0, source, settle=searched, hypotheses=hyp):
            for key, v in rep.timings.items():
                totals[key] = totals.get(key, 0.0) + v
            best = rep.best.tolist()  # the row reported for every session
            if logger is not None:
                logger.log(rep, rows=best)
            mask = rep.camera_mask.cpu()
            selected = [
                {
                    part: [c for j, c in enumerate(cameras.names) if mask[b, j, p]]
                    for p, part in enumerate(model.part_names)
                }
                for b in best
            ]
            q_rep = rep.q.detach().cpu().double()
            reports.append(
                {"frame": rep.frame, "q": q_rep[best], "status": [rep.status[b] for b in best],
                 "notes": [rep.notes[b] for b in best], "selected": selected,
                 "events": [rep.events[b] for b in best] if rep.events else [],
                 "hypotheses": None if K == 1 else _hypotheses_record(q_rep, rep.log_weights, group, best)}
            )
            bar.update(1)
        finished = True
    finally:
        source.close()
        tracker.close()
        bar.close()
        if logger is not None:
            logger.close()
        if not finished:
            folders.discard_all()
    run_s = time.perf_counter() - t_run

    frames_arr = np.array([r["frame"] for r in reports])
    q_all = torch.stack([r["q"] for r in reports], 1)  # (B, T, D)
    infos = []
    failures: list[str] = []
    model64, root64 = model.to(dtype=torch.float64, device="cpu"), root.double().cpu()
    for b, (s, o) in enumerate(zip(sessions, out_dirs)):
        keep = frames_arr < s.n_frames
        fr = frames_arr[keep]
        q = q_all[b, torch.as_tensor(keep)]
        with torch.no_grad():
            poses = model64.link_poses(q, root64)
        status = [
            {"frame": int(r["frame"]), "status": r["status"][b], "notes": r["notes"][b], "cameras": r["selected"][b],
             **({} if r["hypotheses"] is None else {"hypotheses": r["hypotheses"][b]})}
            for r in reports
            if r["frame"] < s.n_frames
        ]
        counts = {k: sum(1 for x in status if x["status"] == k) for k in ("tracked", "predicted", "lost")}
        events = [e for r in reports if r["frame"] < s.n_frames for e in (r["events"][b] if r["events"] else [])]
        cfg_dict = config_to_dict(configs[b])
        info = {
            "session": str(s.root),
            "config": cfg_dict,
            "config_source": config_source,
            "model": str(model_path),
            "versions": package_versions(),
            "device": str(torch.device(device)),
            "dtype": str(dtype).replace("torch.", ""),
            "batch_size": len(sessions),
            "shared_evidence": share_evidence and len(set(sources)) < len(sources),
            "timings": {
                "setup_s": setup_s,
                "tracking_s": run_s,
                "frames_per_s": len(reports) / run_s if run_s > 0 else None,
                "session_frames_per_s": len(reports) * len(sessions) / run_s if run_s > 0 else None,
                "per_procedure_s": totals,
            },
            "frame_counts": counts,
            "start": starts[sources[b]][1],
            "losses": events,
            "frames": status,
        }
        try:
            if not np.isfinite(q.numpy()).all():
                raise TorchtrackError(o, "the estimate is not finite; nothing written")
            atomic_write_text(o / "config.toml", tomli_w.dumps(cfg_dict))
            write_results(
                o, joint_names=model.joint_names, frames=fr, times=fr / s.fps, q=q.numpy(),
                link_names=model.link_names, link_poses=poses.numpy(), run_info=info, overwrite=overwrite,
            )
        except (TorchtrackError, OSError) as exc:  # one bad session does not cost the others their results
            folders.discard(o)
            failures.append(str(exc) if isinstance(exc, TorchtrackError) else f"{o}: cannot write ({exc.strerror})")
            continue
        infos.append(info)
    if failures:
        raise TorchtrackError(None, "; ".join(failures))
    return infos
