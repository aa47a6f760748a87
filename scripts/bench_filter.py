"""Benchmark the EKF measurement update: information form vs innovation (textbook) form.

For D = 10 and 16 dof (20 and 32 states), M = 600 measurement rows and batch sizes B = 1, 8, 32, 64
(both forms) and 1024 (information form only), with the thread count pinned to 1 and to 2. Every
(threads, D, B) point runs in its own process (threads pinned from the start), both forms in the same
process, so the ratio info/innovation is measured under the same conditions. Reports ms per call (best
of several repeats) and the peak memory of each form: on CPU the growth of the process's peak resident
set during that form (approximate; the information form runs first), on CUDA the allocator's peak.

Usage:
    python scripts/bench_filter.py                      # full table on CPU, float64
    python scripts/bench_filter.py --device cuda --threads 1
    python scripts/bench_filter.py --quick              # small subset
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

__all__ = ["main"]

M_ROWS = 600
INNOVATION_MAX_B = 64


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _worker(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    from torchtrack.filter import ekf_update

    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    dev = torch.device(args.device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    B, D, M = args.B, args.D, M_ROWS
    N = 2 * D
    X = torch.randn(B, N, N, generator=gen, dtype=torch.float64)
    P = (X @ X.transpose(-1, -2) / N + 0.1 * torch.eye(N, dtype=torch.float64)).to(dev, dtype)
    u = torch.randn(B, N, generator=gen, dtype=torch.float64).to(dev, dtype)
    G = torch.randn(B, M, N, generator=gen, dtype=torch.float64).to(dev, dtype)
    e = torch.randn(B, M, generator=gen, dtype=torch.float64).to(dev, dtype)
    r = (0.5 + torch.rand(B, M, generator=gen, dtype=torch.float64)).to(dev, dtype)
    mask = torch.rand(B, M, generator=gen) > 0.1
    mask = mask.to(dev)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def bench(form: str) -> dict:
        def call():
            return ekf_update(u, P, e, G, r, mask, gate_chi2=13.8, block=2, form=form)

        if dev.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        rss0 = _rss_mib()
        call()  # warm-up
        sync()
        t0 = time.perf_counter()
        call()
        sync()
        one = time.perf_counter() - t0
        n = max(1, min(200, int(args.budget / max(one, 1e-6))))
        best = float("inf")
        for _ in range(args.repeats):
            sync()
            t0 = time.perf_counter()
            for _ in range(n):
                call()
            sync()
            best = min(best, (time.perf_counter() - t0) / n)
        if dev.type == "cuda":
            peak = (torch.cuda.max_memory_allocated() - base) / 2**20
        else:
            peak = _rss_mib() - rss0
        return {"ms": best * 1e3, "peak_mib": peak, "calls": n}

    out = {"threads": args.threads, "D": D, "N": N, "B": B, "M": M, "dtype": args.dtype, "device": str(dev)}
    with torch.no_grad():
        out["information"] = bench("information")
        if B <= INNOVATION_MAX_B:
            out["innovation"] = bench("innovation")
    print(json.dumps(out))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--dofs", default="10,16")
    p.add_argument("--batches", default="1,8,32,64,1024")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--budget", type=float, default=0.3, help="seconds per timing repeat (approx.)")
    p.add_argument("--quick", action="store_true", help="D=10, B=1,8 only")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration process")
    p.add_argument("--json", default=None, help="also write all results to this file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--B", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--D", type=int, default=10, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        args.threads = int(args.threads)
        _worker(args)
        return 0
    if args.quick:
        args.dofs, args.batches = "10", "1,8"
    threads = [int(t) for t in args.threads.split(",")]
    dofs = [int(d) for d in args.dofs.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(here)
    rows = []
    print(f"EKF update, M={M_ROWS} rows, {args.dtype}, device={args.device} (gate on, block=2, 10% masked)")
    header = (
        f"{'thr':>3} {'D':>3} {'N':>3} {'B':>5} | {'info ms':>9} {'innov ms':>9} {'info/innov':>10} | "
        f"{'info MiB':>9} {'innov MiB':>9}"
    )
    print(header)
    print("-" * len(header))
    for t in threads:
        env = dict(os.environ, OMP_NUM_THREADS=str(t), MKL_NUM_THREADS=str(t), PYTHONPATH=root)
        for D in dofs:
            for B in batches:
                cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--threads", str(t),
                       "--D", str(D), "--B", str(B), "--device", args.device, "--dtype", args.dtype,
                       "--repeats", str(args.repeats), "--budget", str(args.budget)]  # fmt: skip
                try:
                    cp = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
                except subprocess.TimeoutExpired:
                    print(f"{t:>3} {D:>3} {2 * D:>3} {B:>5} | timed out after {args.timeout:.0f} s")
                    continue
                if cp.returncode != 0:
                    print(f"{t:>3} {D:>3} {2 * D:>3} {B:>5} | failed: {cp.stderr.strip().splitlines()[-1:]}")
                    continue
                res = json.loads(cp.stdout.strip().splitlines()[-1])
                rows.append(res)
                info = res["information"]
                inn = res.get("innovation")
                inn_ms = f"{inn['ms']:9.3f}" if inn else f"{'-':>9}"
                ratio = f"{info['ms'] / inn['ms']:10.4f}" if inn else f"{'-':>10}"
                inn_mem = f"{inn['peak_mib']:9.1f}" if inn else f"{'-':>9}"
                print(
                    f"{t:>3} {D:>3} {2 * D:>3} {B:>5} | {info['ms']:9.3f} {inn_ms} {ratio} | "
                    f"{info['peak_mib']:9.1f} {inn_mem}",
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
