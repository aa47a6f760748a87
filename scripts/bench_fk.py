"""Benchmark forward kinematics by pytorch-kinematics against the model's FK before it.

The body model evaluates its forward kinematics with pytorch-kinematics
(:mod:`torchtrack.model.kinematics`). The FK it replaced (the model's own level-by-level pass
over 3x3 rotations) is read from git, ``torchtrack/model/body.py`` at ``--baseline``, and
loaded beside the present one: both models are built from the same URDF and node budget.

Two models:

* ``upper_body``: ``assets/upper_body`` (10 dof, 14 links), the asset the tracker uses;
* ``full_body``: a fuller tree written by this script into a temporary folder (the upper body
  with a free root of three prismatic and three revolute joints, and two legs of hip, knee and
  ankle: 28 dof, 32 links, primitive shapes). ``assets/`` holds no full-body model.

For each, at B = 1, 8 and 64 (float32, random ``q`` within +-0.8 rad, a root pose): the link
poses (``model.link_poses(q, root)``, FK alone) and the tracker's call
(``model.nodes_and_jacobian(q, root)``: FK, nodes and their analytic Jacobians). Each figure is
the median of ``--blocks`` blocks of calls, blocks of the two implementations interleaved so
that both see the same load; on the CPU a block is timed by this thread's CPU time, so run it
with one torch thread. Printed: microseconds per call, the ratio pk / before, and the
largest difference of the link poses (metres, rotation entries) between the two, and of each
from a float64 reference.

Usage:
    OMP_NUM_THREADS=1 python scripts/bench_fk.py
    python scripts/bench_fk.py --device cuda --baseline 93bd0ee
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from torchtrack.assets import upper_body_urdf  # noqa: E402
from torchtrack.model import BodyModel  # noqa: E402

__all__ = ["main", "full_body_urdf"]

#: The last commit whose body model ran its own forward kinematics.
BASELINE = "93bd0ee"
BATCHES = (1, 8, 64)
LIMIT = 'effort="10" velocity="5"'


def full_body_urdf(folder: Path) -> Path:
    """Write the upper body with a free root and two legs (primitive shapes) into ``folder``."""
    text = upper_body_urdf().read_text()
    body = text[text.index(">", text.index("<robot")) + 1 : text.rindex("</robot>")]
    mesh_dir = upper_body_urdf().parent
    body = body.replace('filename="meshes/', f'filename="{mesh_dir}/meshes/')

    def link(name, geometry=""):
        if not geometry:
            return f'<link name="{name}"/>'
        return f'<link name="{name}"><visual>{geometry}</visual></link>'

    def joint(name, jtype, parent, child, xyz="0 0 0", axis="1 0 0", lim=(-2.0, 2.0)):
        limit = f'<limit lower="{lim[0]}" upper="{lim[1]}" {LIMIT}/>' if jtype != "continuous" else ""
        return (f'<joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{xyz}"/><axis xyz="{axis}"/>{limit}</joint>')  # fmt: skip

    parts = [link("world")]
    chain = ["world", "root_x", "root_y", "root_z", "root_yaw", "root_pitch"]
    axes = ["1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0"]
    for k, name in enumerate(chain[1:] + ["torso"]):
        if name != "torso":
            parts.append(link(name))
        jtype = "prismatic" if k < 3 else "continuous"
        parts.append(joint(f"{name}_joint", jtype, chain[k], name, axis=axes[k], lim=(-5.0, 5.0)))
    thigh = '<origin xyz="0 0 -0.22"/><geometry><cylinder radius="0.08" length="0.44"/></geometry>'
    shank = '<origin xyz="0 0 -0.21"/><geometry><cylinder radius="0.055" length="0.42"/></geometry>'
    foot = '<origin xyz="0.06 0 -0.03"/><geometry><box size="0.24 0.09 0.06"/></geometry>'
    for s, y in (("r", -0.1), ("l", 0.1)):
        parts += [link(f"{s}_hip_flex_link"), link(f"{s}_hip_abd_link"), link(f"{s}_thigh", thigh),
                  link(f"{s}_shank", shank), link(f"{s}_ankle_link"), link(f"{s}_foot", foot),
                  joint(f"{s}_hip_flex", "revolute", "torso", f"{s}_hip_flex_link", f"0 {y} -0.05", "0 -1 0"),
                  joint(f"{s}_hip_abd", "revolute", f"{s}_hip_flex_link", f"{s}_hip_abd_link", axis="1 0 0"),
                  joint(f"{s}_hip_rot", "revolute", f"{s}_hip_abd_link", f"{s}_thigh", axis="0 0 1"),
                  joint(f"{s}_knee", "revolute", f"{s}_thigh", f"{s}_shank", "0 0 -0.44", "0 1 0"),
                  joint(f"{s}_ankle", "revolute", f"{s}_shank", f"{s}_ankle_link", "0 0 -0.42", "0 -1 0"),
                  joint(f"{s}_ankle_inv", "revolute", f"{s}_ankle_link", f"{s}_foot", axis="1 0 0")]  # fmt: skip
    path = folder / "full_body.urdf"
    path.write_text('<robot name="full_body">\n' + body + "\n".join(parts) + "\n</robot>\n")
    return path


def load_baseline(rev: str):
    """The ``BodyModel`` class of ``torchtrack/model/body.py`` at git revision ``rev``."""
    source = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{rev}:torchtrack/model/body.py"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    folder = Path(tempfile.mkdtemp(prefix="bench_fk_"))
    path = folder / "body_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("torchtrack_body_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.BodyModel


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _block_us(fn, calls: int, device: torch.device) -> float:
    """Microseconds per call: this thread's CPU time on the CPU (other processes' load does not
    count; run with one torch thread), wall time on CUDA."""
    clock = time.perf_counter if device.type == "cuda" else time.thread_time
    _sync(device)
    t0 = clock()
    for _ in range(calls):
        fn()
    _sync(device)
    return 1e6 * (clock() - t0) / calls


def compare(name: str, urdf: Path, before_cls, args, device: torch.device) -> list[dict]:
    new = BodyModel.from_urdf(urdf, allow_outside=True, node_budget=args.node_budget, device=device)
    old = before_cls.from_urdf(urdf, allow_outside=True, node_budget=args.node_budget, device=device)
    ref = BodyModel.from_urdf(urdf, allow_outside=True, node_budget=8, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    print(f"\n{name}: {new.n_dof} dof, {len(new.link_names)} links, {len(new.nodes_local)} nodes "
          f"(node budget {args.node_budget}), float32 on {device}")  # fmt: skip
    print(f"{'call':<20} {'B':>4} {'before us':>11} {'pk us':>11} {'pk/before':>10} "
          f"{'|pk-before|':>12} {'|before-f64|':>13} {'|pk-f64|':>10}")  # fmt: skip
    rows = []
    for B in BATCHES:
        q64 = (torch.rand(B, new.n_dof, generator=g, dtype=torch.float64) - 0.5) * 1.6
        root64 = BodyModel.root_transform([0.1, -0.2, 1.0], [0.1, 0.2, 0.3])
        q, root = q64.float().to(device), root64.float().to(device)
        T_new, T_old = new.link_poses(q, root), old.link_poses(q, root)
        T_ref = ref.link_poses(q.double().cpu(), root64)
        diff = float((T_new - T_old).abs().max())
        err_old = float((T_old.double().cpu() - T_ref).abs().max())
        err = float((T_new.double().cpu() - T_ref).abs().max())
        for call in ("link_poses", "nodes_and_jacobian"):
            f_new = functools.partial(getattr(new, call), q, root)
            f_old = functools.partial(getattr(old, call), q, root)
            calls = max(1, args.calls // (1 + B // 8))
            for f in (f_new, f_old):  # warm-up
                _block_us(f, 2, device)
            times = {"pk": [], "before": []}
            for _ in range(args.blocks):
                times["before"].append(_block_us(f_old, calls, device))
                times["pk"].append(_block_us(f_new, calls, device))
            med = {k: statistics.median(v) for k, v in times.items()}
            row = dict(model=name, call=call, B=B, before_us=med["before"], pk_us=med["pk"],
                       ratio=med["pk"] / med["before"], diff=diff, err_before=err_old, err=err)  # fmt: skip
            rows.append(row)
            print(f"{call:<20} {B:>4} {row['before_us']:>11.1f} {row['pk_us']:>11.1f} {row['ratio']:>10.2f} "
                  f"{diff:>12.1e} {err_old:>13.1e} {err:>10.1e}")  # fmt: skip
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default=BASELINE, help="git revision of the FK before pytorch-kinematics")
    p.add_argument("--device", default="cpu")
    p.add_argument("--node-budget", type=int, default=400)
    p.add_argument("--blocks", type=int, default=7, help="timed blocks per figure (the median is printed)")
    p.add_argument("--calls", type=int, default=40, help="calls per block at B = 1 (fewer at larger B)")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), baseline {args.baseline}")
    before_cls = load_baseline(args.baseline)
    with tempfile.TemporaryDirectory() as tmp:
        models = [("upper_body", upper_body_urdf()), ("full_body", full_body_urdf(Path(tmp)))]
        rows = []
        for name, urdf in models:
            rows += compare(name, urdf, before_cls, args, device)
    worst = max(rows, key=lambda r: r["ratio"])
    print(f"\nslowest ratio pk/before: {worst['ratio']:.2f} ({worst['model']}, {worst['call']}, B = {worst['B']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
