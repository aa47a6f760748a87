"""Benchmark the foundation: body-model nodes and Jacobians, synthetic frames, peak memory.

Three groups of figures:

1. **Body model** (``assets/upper_body``, node budget 400 per part, the default, and 600):
   ``model.nodes(q, root)`` and ``model.nodes_and_jacobian(q, root)`` at B = 1, 64 and 1024,
   float32 and float64, random ``q`` drawn uniformly within the joint limits. Each call is timed
   in blocks after a warm-up, interleaved with blocks at B = 1 (same load for both); the figure is
   the median block. Reported: ms per call, calls/s, poses/s (B * calls/s), nodes/s or
   node-Jacobians/s (N * poses/s), and the per-pose speed-up of batching: poses/s at B divided
   by poses/s at B = 1, both measured in the same process.
2. **Synthetic sessions**: :func:`torchtrack.synth.generate.synthesize` writes ``--frames``
   frames of ``groove`` and ``twoarm`` (three cameras, ``orthogonal3`` rig) into a temporary
   folder at 640x480 and at 320x240. The frame loop is instrumented (the renderer's
   ``build_scene``/``render`` and the writer's ``write_frame`` are wrapped with timers) so the
   set-up (model, motion and inverse kinematics, backgrounds) is excluded: a frame is the time
   from building its scene to writing its last PNG; the median over frames is reported, with the
   render-only part (scene + ray casting, no noise or PNG) beside it, and the ratio
   640x480 / 320x240 from the same run of this script.
3. **Peak memory**: every case runs in a fresh interpreter (``--case``), which reports
   ``ru_maxrss`` after its set-up and at its end; the parent imports no torch, so its own
   resident set (which Linux carries into a child's ``ru_maxrss`` across ``exec``) is small.
   The Jacobian's tensor bytes (``J.numel() * J.element_size()``) are reported too.

Usage:
    python scripts/bench_foundation.py                       # one thread
    python scripts/bench_foundation.py --threads 2 --json foundation.json
    python scripts/bench_foundation.py --quick               # fewer repeats and frames
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["main"]

BATCHES = (1, 64, 1024)
BUDGETS = (None, 600)  # None: the model's default node budget
DTYPES = ("float32", "float64")
PROTOCOLS = ("groove", "twoarm")
SIZES = ((640, 480), (320, 240))
MARK = "@@BENCH@@ "
REPO = Path(__file__).resolve().parents[1]


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# ------------------------------------------------------------------------------------ workers


def _time_calls(fns, *, repeats: int, block_s: float, cap_s: float, min_repeats: int = 3) -> list[dict]:
    """Median seconds per call of each ``fn()`` over timed blocks of ``k`` calls, after a warm-up.

    The functions' blocks are interleaved (one block of each per round), so that a ratio between
    them sees the same machine load.
    """
    ks = []
    for fn in fns:
        t0 = time.perf_counter()
        fn()
        fn()  # warm-up: allocator, caches
        ks.append(max(1, int(block_s / max((time.perf_counter() - t0) / 2.0, 1e-7))))
    samples = [[] for _ in fns]
    start = time.perf_counter()
    for r in range(repeats):
        for fn, k, out in zip(fns, ks, samples):
            t = time.perf_counter()
            for _ in range(k):
                fn()
            out.append((time.perf_counter() - t) / k)
        if r + 1 >= min_repeats and time.perf_counter() - start > cap_s:
            break
    return [
        {
            "s_per_call": statistics.median(x),
            "min_s": min(x),
            "max_s": max(x),
            "blocks": len(x),
            "calls_per_block": k,
        }
        for x, k in zip(samples, ks)
    ]


def _budget_label(budget) -> str:
    """``"400*"`` for the model's default node budget (read from ``BodyModel.from_urdf``), else the number."""
    if budget is not None:
        return str(budget)
    import inspect

    from torchtrack.model import BodyModel

    return f"{inspect.signature(BodyModel.from_urdf).parameters['node_budget'].default}*"


def _model_case(spec: dict, quick: bool) -> dict:
    import torch

    from torchtrack.assets import upper_body_urdf
    from torchtrack.model import BodyModel

    dtype = getattr(torch, spec["dtype"])
    kw = {} if spec["budget"] is None else {"node_budget": spec["budget"]}
    model = BodyModel.from_urdf(upper_body_urdf(), dtype=dtype, **kw)
    root = BodyModel.root_transform((0.1, -0.2, 1.0), (0.05, -0.1, 0.3), dtype=dtype)
    gen = torch.Generator().manual_seed(1234)  # the same B = 1 pose in every case
    lo, hi = model.lower.to(dtype), model.upper.to(dtype)
    N, D = model.nodes_local.shape[0], model.n_dof
    timing = {
        "repeats": 5 if quick else 15,
        "block_s": 0.02 if quick else 0.05,
        "cap_s": 1.0 if quick else 4.0,
    }

    def draw(B: int):
        return lo + (hi - lo) * torch.rand(B, D, generator=gen, dtype=dtype)

    rss_setup = _maxrss_mib()
    B = spec["B"]
    qs = {1: draw(1)} if B == 1 else {1: draw(1), B: draw(B)}  # B = 1 is the reference, in this process
    res = {}
    with torch.no_grad():
        for name in ("nodes", "nodes_and_jacobian"):
            fn = getattr(model, name)
            timed = _time_calls([lambda q=q, fn=fn: fn(q, root) for q in qs.values()], **timing)
            base, m = timed[0], timed[-1]
            m["poses_per_s"] = B / m["s_per_call"]
            m["B1_s_per_call"] = base["s_per_call"]
            m["speedup_vs_B1"] = m["poses_per_s"] * base["s_per_call"]
            res[name] = m
        J = model.nodes_and_jacobian(qs[B], root)[2]
    assert J.shape == (B, N, 3, D) and bool(torch.isfinite(J).all())
    res["jacobian_bytes"] = J.numel() * J.element_size()
    return {
        "N": N,
        "D": D,
        "budget": _budget_label(spec["budget"]),
        "rss_setup_mib": rss_setup,
        **res,
    }


def _synth_case(spec: dict, quick: bool) -> dict:
    from torchtrack.io import session as session_mod
    from torchtrack.synth import render as render_mod
    from torchtrack.synth.generate import synthesize

    Renderer, Writer = render_mod.Renderer, session_mod.SessionWriter
    orig_build, orig_render, orig_write = Renderer.build_scene, Renderer.render, Writer.write_frame
    starts, ends, render_s = [], {}, []

    def build_scene(meshes, part_ids):
        starts.append(time.perf_counter())
        scene = orig_build(meshes, part_ids)
        render_s.append(time.perf_counter() - starts[-1])
        return scene

    def render(self, scene, frame_seed=0):
        t = time.perf_counter()
        out = orig_render(self, scene, frame_seed)
        render_s[-1] += time.perf_counter() - t
        return out

    def write_frame(self, cam, k, img):
        orig_write(self, cam, k, img)
        ends[int(k)] = time.perf_counter()

    Renderer.build_scene = staticmethod(build_scene)
    Renderer.render = render
    Writer.write_frame = write_frame
    try:
        with tempfile.TemporaryDirectory(prefix="tt-bench-") as tmp:
            t0 = time.perf_counter()
            synthesize(
                spec["protocol"], Path(tmp) / "s", frames=spec["frames"], size=spec["size"], progress=False
            )
            total = time.perf_counter() - t0
    finally:
        Renderer.build_scene, Renderer.render, Writer.write_frame = (
            staticmethod(orig_build),
            orig_render,
            orig_write,
        )
    frames = [ends[k] - s for k, s in enumerate(starts)]
    return {
        "s_per_frame": statistics.median(frames),
        "s_per_frame_mean": statistics.fmean(frames),
        "render_s_per_frame": statistics.median(render_s),
        "setup_s": starts[0] - t0,
        "total_s": total,
        "n_frames": len(frames),
    }


def _run_case(spec: dict, threads: int, quick: bool) -> dict:
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, str(REPO))  # a source checkout without installing
    t = time.perf_counter()
    out = _model_case(spec, quick) if spec["kind"] == "model" else _synth_case(spec, quick)
    out["case_wall_s"] = time.perf_counter() - t
    out["rss_peak_mib"] = _maxrss_mib()
    out["torch_threads"] = torch.get_num_threads()
    return out


# ------------------------------------------------------------------------------------ driver


def _cases(quick: bool) -> list[dict]:
    cases = [
        {"kind": "model", "budget": b, "dtype": dt, "B": B} for b in BUDGETS for dt in DTYPES for B in BATCHES
    ]
    frames = 3 if quick else 6
    cases += [
        {"kind": "synth", "protocol": p, "size": list(s), "frames": frames} for p in PROTOCOLS for s in SIZES
    ]
    return cases


def _spawn(spec: dict, threads: int, quick: bool) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", json.dumps(spec)]
    cmd += ["--threads", str(threads)]
    if quick:
        cmd.append("--quick")
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    for line in p.stdout.splitlines():
        if line.startswith(MARK):
            return {**spec, **json.loads(line[len(MARK) :])}
    raise RuntimeError(f"case {spec} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")


def _si(x: float) -> str:
    for unit, f in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if x >= f:
            return f"{x / f:6.2f}{unit}"
    return f"{x:7.1f}"


def _print_tables(results: list[dict], meta: dict) -> None:
    print(
        f"torchtrack foundation benchmark: torch {meta['torch']}, {meta['threads']} thread(s), "
        f"{meta['cpus']} CPUs, load average {meta['load_before']} -> {meta['load_after']}, "
        f"wall {meta['wall_s']:.0f} s"
    )
    print("timings are medians of timed blocks; a shared machine makes them noisy\n")
    print("upper-body model: model.nodes / model.nodes_and_jacobian (root given), q uniform within limits")
    hdr = (
        f"{'budget':>7} {'N':>5} {'dtype':>7} {'B':>5} | {'function':<18} {'ms/call':>9} {'calls/s':>8} "
        f"{'poses/s':>8} {'nodes/s':>8} {'vs B=1':>7} | {'J MiB':>8} {'rss0':>6} {'peak':>6}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        if r["kind"] != "model":
            continue
        for fn in ("nodes", "nodes_and_jacobian"):
            m = r[fn]
            cps = 1.0 / m["s_per_call"]
            mem = (
                f"{r['jacobian_bytes'] / 2**20:8.2f} {r['rss_setup_mib']:6.0f} {r['rss_peak_mib']:6.0f}"
                if fn == "nodes_and_jacobian"
                else " " * 22
            )
            print(
                f"{r['budget']:>7} {r['N']:>5} {r['dtype']:>7} {r['B']:>5} | {fn:<18} "
                f"{m['s_per_call'] * 1e3:9.3f} {_si(cps):>8} {_si(m['poses_per_s']):>8} "
                f"{_si(m['poses_per_s'] * r['N']):>8} {m['speedup_vs_B1']:6.1f}x | {mem}"
            )
    print(
        "budget * is the model's default; nodes/s counts node-Jacobians/s (3 x D blocks) for "
        "nodes_and_jacobian;\n'vs B=1' is the per-pose speed-up over B=1 in the same process; "
        "rss0 / peak: ru_maxrss (MiB) of the case's\nprocess after set-up and at its end\n"
    )
    print("synthetic sessions (orthogonal3 rig, 3 cameras; set-up excluded)")
    hdr = (
        f"{'protocol':>8} {'size':>8} {'frames':>6} | {'s/frame':>8} {'render':>8} {'mean':>8} "
        f"{'set-up s':>8} | {'vs 320':>7} | {'peak':>6}"
    )
    print(hdr)
    print("-" * len(hdr))
    synth = [r for r in results if r["kind"] == "synth"]
    for r in synth:
        small = [x for x in synth if x["protocol"] == r["protocol"] and x["size"] == [320, 240]]
        ratio = r["s_per_frame"] / small[0]["s_per_frame"] if small else float("nan")
        r["ratio_vs_320x240"] = ratio
        rtxt = "      -" if r["size"] == [320, 240] else f"{ratio:6.2f}x"
        print(
            f"{r['protocol']:>8} {r['size'][0]:>4}x{r['size'][1]:<3} {r['n_frames']:>6} | "
            f"{r['s_per_frame']:8.3f} {r['render_s_per_frame']:8.3f} {r['s_per_frame_mean']:8.3f} "
            f"{r['setup_s']:8.2f} | {rtxt} | {r['rss_peak_mib']:6.0f}"
        )
    print(
        "s/frame: median over frames of scene + ray casting + noise + three PNGs; render: scene + ray "
        "casting only;\nvs 320: s/frame over that of 320x240 (4x fewer pixels); peak: ru_maxrss (MiB)"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads in every case (default 1)")
    p.add_argument("--quick", action="store_true", help="fewer repeats and frames")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="save the results as JSON")
    p.add_argument("--case", default=None, help=argparse.SUPPRESS)  # internal: one case, JSON spec
    a = p.parse_args(argv)
    if a.threads < 1:
        p.error("--threads must be >= 1")

    if a.case is not None:
        print(MARK + json.dumps(_run_case(json.loads(a.case), a.threads, a.quick)), flush=True)
        return 0

    meta = {
        "threads": a.threads,
        "quick": a.quick,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
    }
    t0 = time.perf_counter()
    results = []
    for spec in _cases(a.quick):
        print(f"  running {json.dumps(spec)}", file=sys.stderr, flush=True)
        results.append(_spawn(spec, a.threads, a.quick))
    meta["wall_s"] = time.perf_counter() - t0
    meta["load_after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    meta["torch"] = subprocess.run(
        [sys.executable, "-c", "import torch; print(torch.__version__)"], capture_output=True, text=True
    ).stdout.strip()
    _print_tables(results, meta)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
        print(f"\nwrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
