"""Per-frame tracking time of one session under two or more configs, alternated in one process.

A groove session (640x480, three cameras, upper body) is rendered once into a temporary folder
(or ``--session``) and tracked on one thread under each config in turn, ``--repeat`` rounds, so
that the machine's drift falls on every config alike. A config is a TOML file or ``defaults``.
Prints each config's median per-frame time and per-procedure split, and its ratio against the
first config.

    python scripts/bench_configs.py defaults old.toml --frames 30 --repeat 3
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


def _track(session: Path, out: Path, cfg, frames: int) -> dict:
    from torchtrack.pipeline import track_sessions

    info = track_sessions([session], [out], cfg, overwrite=True, frames=(0, frames))[0]
    n = len(info["frames"])
    per = {k: 1e3 * v / n for k, v in info["timings"]["per_procedure_s"].items()}
    return {"frame_ms": 1e3 * info["timings"]["tracking_s"] / n, **per}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+", help="TOML files or 'defaults'; the first is the baseline")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--session", help="use this session instead of rendering a groove one")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from torchtrack.config import load_config
    from torchtrack.synth.generate import synthesize

    configs = [
        load_config(None if c == "defaults" else c).replace(output={"progress": False, "tensorboard": False})
        for c in a.configs
    ]
    with tempfile.TemporaryDirectory() as tmp:
        session = Path(a.session) if a.session else Path(tmp) / "groove"
        if not a.session:
            synthesize("groove", session, frames=a.frames, progress=False)
        _track(session, Path(tmp) / "warm", configs[0], min(a.frames, 3))  # imports, caches
        runs: list[list[dict]] = [[] for _ in configs]
        for _ in range(a.repeat):
            for i, cfg in enumerate(configs):
                runs[i].append(_track(session, Path(tmp) / f"r{i}", cfg, a.frames))
    base = statistics.median(r["frame_ms"] for r in runs[0])
    for name, rs in zip(a.configs, runs):
        med = {k: statistics.median(r.get(k, 0.0) for r in rs) for k in rs[0]}
        split = ", ".join(f"{k} {v:.1f}" for k, v in med.items() if k != "frame_ms")
        print(f"{name:<24} {med['frame_ms']:7.1f} ms/frame  x{med['frame_ms'] / base:.3f}  ({split})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
