"""Benchmark the synthetic-session renderer: seconds per frame and peak memory.

Renders ``--frames`` frames of a protocol with a rig at a given image size, on one thread,
and prints the seconds per synthetic frame (all cameras, ray casting + shading + noise, PNG
writing excluded) and the peak resident memory of the process.

    python scripts/bench_synth.py --protocol twoarm --frames 10 --size 640 480
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocol", default="twoarm")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--size", type=int, nargs=2, default=(640, 480))
    p.add_argument("--rig", default="orthogonal3")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)

    from torchtrack.model import BodyModel
    from torchtrack.synth.generate import _asset, posed_meshes
    from torchtrack.synth.protocols import make_motion, protocol_model
    from torchtrack.synth.render import Renderer, cameras_from_rig, deform_mesh, has_embree, quantize
    from torchtrack.synth.rigs import make_rig

    t0 = time.perf_counter()
    model = BodyModel.from_urdf(_asset(protocol_model(a.protocol)), dtype=torch.float64)
    motion = make_motion(a.protocol, model, seed=a.seed)
    t_motion = time.perf_counter() - t0
    rig = make_rig(a.rig, tuple(a.size), target=motion.target, extent=motion.extent, distance=motion.distance)
    cams = cameras_from_rig(rig)
    names = list(model.link_names)
    parts = []
    for i, pn in enumerate(model.part_names):
        dm, _ = deform_mesh(model.part_meshes[pn], 3e-3, np.random.default_rng([a.seed, 7, i]))
        parts.append(
            (names.index(pn), np.asarray(dm.vertices), np.asarray(dm.vertex_normals), np.asarray(dm.faces))
        )
    root = BodyModel.root_transform(motion.root_xyz, motion.root_rpy, dtype=torch.float64)
    poses = model.link_poses(torch.as_tensor(motion.q), root).numpy()
    ren = Renderer(cams, n_parts=len(parts), seed=a.seed)
    ks = np.linspace(0, motion.n_frames - 1, a.frames).round().astype(int)
    ren.render(ren.build_scene(posed_meshes(parts, poses[ks[0]]), list(range(len(parts)))))  # warm ray caches
    rays = 0
    t1 = time.perf_counter()
    for k in ks:
        views = ren.render(
            ren.build_scene(posed_meshes(parts, poses[k]), list(range(len(parts)))), frame_seed=int(k)
        )
        for ci, v in enumerate(views):
            quantize(v.image, 2.0, np.random.default_rng([a.seed, 13, int(k), ci]))
            rays += v.n_rays
    dt = (time.perf_counter() - t1) / len(ks)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
    px = sum(c.size[0] * c.size[1] for c in cams)
    print(
        f"protocol {a.protocol}, rig {a.rig} ({len(cams)} cameras), {a.size[0]}x{a.size[1]}, "
        f"embree {has_embree()}"
    )
    print(f"motion ({motion.n_frames} frames incl. IK): {t_motion:.2f} s")
    print(
        f"seconds per synthetic frame: {dt:.3f}  ({rays / len(ks) / 1e3:.0f} k rays/frame, "
        f"{rays / len(ks) / px:.2f} rays per pixel of the full images)"
    )
    print(f"peak memory (ru_maxrss): {peak:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
