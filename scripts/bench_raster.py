"""Benchmark the soft rasteriser's visibility index on the upper-body model: ms per call, peak memory.

Three cameras around the upper-body model; for each image size, the fine raster
(``raster_scale = 1``) and coarse ones, eager, forward only and forward + backward (gradient of the
visibility index with respect to the posed vertices). Prints milliseconds per call (median of
``--repeat``), the ratio to the fine raster, the visibility indices' largest difference from the
fine raster at the same sigma (coarse rasters use ``sigma >= 0.5 / scale`` pixels), and peak
memory (CUDA: allocator peak per configuration; CPU: process peak RSS).

Then the hard part-box raster of the tracker's selection (``part_box_visibility``, ``--grids``
samples per side of each part's box, no gradient), at every size: ms per call and its agreement with
the fine soft raster at ``sigma = 0.05`` px (nearly hard), over ``--poses`` random poses (seeded)
and the three cameras, for the parts of at least ``--min-area`` pixels: max and mean ``|VI - fine VI|``.

    python scripts/bench_raster.py --repeat 5
    python scripts/bench_raster.py --device cuda
    python scripts/bench_raster.py --scales --grids 16 32 48 --poses 8   # the part-box raster only
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import resource  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--sigma", type=float, default=0.5, help="sigma_px")
    p.add_argument("--max-faces", type=int, default=1000, help="decimate parts above this many faces (0: none)")
    p.add_argument("--scales", type=float, nargs="*", default=[1.0, 0.5, 0.25])
    p.add_argument("--grids", type=int, nargs="*", default=[16, 32, 48], help="part-box raster samples per side")
    p.add_argument("--poses", type=int, default=4, help="random poses of the part-box agreement check")
    p.add_argument("--min-area", type=float, default=100.0, help="parts smaller than this (px) are not compared")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 128, 320, 240, 640, 480], help="W H pairs")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from torchtrack import assets
    from torchtrack.camera import Cameras
    from torchtrack.model import BodyModel
    from torchtrack.raster import part_box_visibility, part_meshes_tensors, posed_vertices, soft_visibility

    dev = torch.device(args.device)
    dt = getattr(torch, args.dtype)
    model = BodyModel.from_urdf(assets.upper_body_urdf(), dtype=dt).to(device=dev)
    meshes = part_meshes_tensors(model, args.max_faces or None)
    q = torch.zeros(1, model.n_dof, dtype=dt, device=dev)
    T = model.link_poses(q)[0]
    centre = T[:, :3, 3].mean(0)
    X = (T[meshes.vert_link, :3, :3] @ meshes.verts[:, :, None])[..., 0] + T[meshes.vert_link, :3, 3]
    offs = torch.tensor([[0.3, -2.6, 0.2], [2.4, -1.0, 0.4], [-2.2, -1.2, 0.1]], dtype=dt, device=dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    print(f"device {dev}, {args.dtype}, {meshes.faces.shape[0]} faces, {len(model.part_names)} parts, 3 cameras, "
          f"sigma {args.sigma} px")  # fmt: skip
    sizes = list(zip(args.sizes[0::2], args.sizes[1::2]))
    g = torch.Generator().manual_seed(0)
    lo, hi = model.lower.clamp(-1.5, 1.5), model.upper.clamp(-1.5, 1.5)
    q_rand = torch.cat([q, (lo + (hi - lo) * torch.rand(max(args.poses - 1, 0), model.n_dof, generator=g).to(lo))])
    for W, H in sizes:
        cams = Cameras.look_at(
            ["a", "b", "c"], centre + offs, centre.expand(3, 3), up=torch.tensor([0.0, 0, 1]),
            size=(W, H), focal=0.9 * W, dtype=dt, device=dev,
        )  # fmt: skip
        Xc = cams.world_to_camera(X[None]).detach()
        fine_ms = None

        def run(x, s, sigma, cams=cams):
            return soft_visibility(x, meshes.faces, meshes.face_part, cams, n_parts=meshes.n_parts,
                                   sigma_px=sigma, raster_scale=s)  # fmt: skip

        for s in args.scales:
            sigma = max(args.sigma, 0.5 / s)  # a sigmoid narrower than half a cell aliases
            ref = run(Xc, 1.0, sigma).index  # the fine raster at the same sigma
            for backward in (False, True):
                if dev.type == "cuda":
                    torch.cuda.reset_peak_memory_stats()
                times = []
                for _ in range(args.repeat + 1):
                    x = Xc.clone().requires_grad_(backward)
                    sync()
                    t0 = time.perf_counter()
                    r = run(x, s, sigma)
                    if backward:
                        r.index.sum().backward()
                    sync()
                    times.append(1e3 * (time.perf_counter() - t0))
                ms = statistics.median(times[1:])  # the first call warms up
                if fine_ms is None:
                    fine_ms = ms
                mem = (
                    f"{torch.cuda.max_memory_allocated() / 2**20:.1f} MiB (CUDA peak)"
                    if dev.type == "cuda"
                    else f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB (process RSS peak)"
                )
                dvi = float((r.index.detach() - ref).abs().max())
                print(f"{W}x{H} scale {s:<5} sigma {sigma:<4} {'fwd+bwd' if backward else 'fwd    '} {ms:9.2f} ms  "
                      f"x{ms / fine_ms:5.2f} of fine fwd  max|VI - fine VI| {dvi:.4f}  {mem}")  # fmt: skip
        if not args.grids:
            continue
        with torch.no_grad():
            Xr = cams.world_to_camera(posed_vertices(model, meshes, q_rand))
            fine = soft_visibility(Xr, meshes.faces, meshes.face_part, cams, n_parts=meshes.n_parts, sigma_px=0.05)
        seen = fine.area > args.min_area
        for G in args.grids:
            times = []
            for _ in range(args.repeat + 1):
                sync()
                t0 = time.perf_counter()
                r = part_box_visibility(Xc, meshes.faces, meshes.face_part, cams, n_parts=meshes.n_parts, grid=G)
                sync()
                times.append(1e3 * (time.perf_counter() - t0))
            ms = statistics.median(times[1:])
            rb = part_box_visibility(Xr, meshes.faces, meshes.face_part, cams, n_parts=meshes.n_parts, grid=G)
            err = (rb.index - fine.index).abs()[seen]
            print(f"{W}x{H} part-box grid {G:<3} (hard, no grad) {ms:9.2f} ms  |VI - fine VI (sigma 0.05)| over "
                  f"{int(seen.sum())} part views of {len(q_rand)} poses: max {float(err.max()):.4f} "
                  f"mean {float(err.mean()):.4f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
