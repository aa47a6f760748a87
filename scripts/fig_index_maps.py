"""The paper's Figs. 3 and 5: visibility- and observability-index maps of the right upper arm.

A camera sweeps a sphere around the upper-body model (centred on the right upper arm, radius
``--radius`` metres, looking at its centre); ``theta`` is the azimuth about the vertical axis from
the subject's front (+x, theta = -90 deg on the subject's right), ``phi`` the elevation above the
horizontal plane. For every direction:

* the visibility index of ``--part`` (visible over unoccluded projected area) from the part-box
  raster the tracker's selection uses (:func:`torchtrack.raster.part_box_visibility`), in a
  fixed pose (``--pose``);
* the observability index of a predicted motion of that part: a step of ``--step`` radians of
  ``--joint`` (default a small shoulder flexion), from the contours of the synthesised appearance
  before and after the step (:func:`torchtrack.selection.motion_observability`). The contours are
  made of surface nodes (``--nodes`` per part): with the tracker's 600 the map is speckled by the
  node spacing (about 1 px here, against a motion of 1-2 px); 2000 smooth it.

Each figure has (a) the intensity map (white: high), (b) its iso-contours, (c) the section along
theta at phi = 0 and (d) along phi at theta = 0, written as PNG (``fig3_visibility.png``,
``fig5_observability.png``) with the maps in ``index_maps.npz``.

    python scripts/fig_index_maps.py --out figures --n-theta 72 --n-phi 37
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

#: The arm pose of the maps: the right arm raised forward with the elbow bent, its forearm in front
#: of the chest for part of the sphere (as in the paper's Fig. 2).
DEFAULT_POSE = {"r_shoulder_flex": 0.5, "r_shoulder_abd": 0.2, "r_elbow": 1.2}


def sphere_cameras(centre: torch.Tensor, theta: np.ndarray, phi: np.ndarray, radius: float, size, focal):
    """Cameras on a sphere around ``centre`` (phi-major order), looking at it, world z up."""
    from torchtrack.camera import Cameras

    th, ph = np.meshgrid(np.radians(theta), np.radians(phi))  # (n_phi, n_theta)
    d = np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], -1).reshape(-1, 3)
    eyes = centre.numpy()[None] + radius * d
    C = len(eyes)
    return Cameras.look_at([f"s{i}" for i in range(C)], eyes, np.repeat(centre.numpy()[None], C, 0),
                           up=(0.0, 0.0, 1.0), size=size, focal=focal)  # fmt: skip


def index_maps(model, q, dq, part: int, cams, *, grid: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(C,) visibility index of ``part`` at ``q`` and observability index of the motion ``q -> q + dq``."""
    from torchtrack.appearance import synthesize_appearance
    from torchtrack.raster import model_part_box_visibility, part_meshes_tensors
    from torchtrack.selection import motion_observability

    meshes = part_meshes_tensors(model, 1000)
    vis, obs = [], []
    P = len(model.part_names)
    with torch.no_grad():
        for i in range(0, len(cams), chunk):
            sub = cams.subset(list(range(i, min(i + chunk, len(cams)))))
            vis.append(model_part_box_visibility(model, sub, q, meshes=meshes, grid=grid).index[0, :, part])
            a0 = synthesize_appearance(model, sub, q)
            a1 = synthesize_appearance(model, sub, q + dq)
            obs.append(motion_observability(a0, a1, model.node_part, P)[0, :, part])
    return torch.cat(vis).numpy(), torch.cat(obs).numpy()


def plot(path: Path, values: np.ndarray, theta: np.ndarray, phi: np.ndarray, title: str, label: str) -> None:
    """The four panels of the paper's figure: intensity map, iso-contours, theta and phi sections."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    ext = (theta[0], theta[-1], phi[0], phi[-1])
    im = ax[0, 0].imshow(values, origin="lower", extent=ext, aspect="auto", cmap="gray", interpolation="nearest")
    fig.colorbar(im, ax=ax[0, 0], label=label)
    ax[0, 0].set_title(f"(a) {title}: intensity map")
    cs = ax[0, 1].contour(theta, phi, values, levels=10, cmap="viridis")
    ax[0, 1].clabel(cs, fontsize=7, fmt="%.3g")
    ax[0, 1].set_title("(b) iso-contours")
    for a in (ax[0, 0], ax[0, 1]):
        a.set_xlabel("theta (deg, azimuth from the front)")
        a.set_ylabel("phi (deg, elevation)")
    i0 = int(np.argmin(np.abs(phi)))
    j0 = int(np.argmin(np.abs(theta)))
    ax[1, 0].plot(theta, values[i0], "k.-")
    ax[1, 0].set_title(f"(c) along theta, phi = {phi[i0]:.0f} deg")
    ax[1, 0].set_xlabel("theta (deg)")
    ax[1, 1].plot(phi, values[:, j0], "k.-")
    ax[1, 1].set_title(f"(d) along phi, theta = {theta[j0]:.0f} deg")
    ax[1, 1].set_xlabel("phi (deg)")
    for a in (ax[1, 0], ax[1, 1]):
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="figures", help="output folder")
    p.add_argument("--part", default="r_upper_arm", help="link (part) name, see assets/upper_body")
    p.add_argument("--joint", default="r_shoulder_flex", help="joint of the predicted motion")
    p.add_argument("--step", type=float, default=0.05, help="predicted motion: radians of --joint")
    p.add_argument("--pose", default=json.dumps(DEFAULT_POSE), help="joint values (JSON) of the pose")
    p.add_argument("--n-theta", type=int, default=72, help="azimuth samples over [-180, 180)")
    p.add_argument("--n-phi", type=int, default=37, help="elevation samples over [-85, 85]")
    p.add_argument("--radius", type=float, default=2.5, help="sphere radius, metres")
    p.add_argument("--size", type=int, nargs=2, default=(320, 240), help="image size of the sweeping camera")
    p.add_argument("--grid", type=int, default=32, help="part-box raster samples per side")
    p.add_argument("--chunk", type=int, default=48, help="cameras per batch")
    p.add_argument("--nodes", type=int, default=2000, help="surface nodes per part (the tracker uses 600)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from torchtrack import assets
    from torchtrack.model import BodyModel
    from torchtrack.synth.rigs import focal_for

    model = BodyModel.from_urdf(assets.upper_body_urdf(), node_budget=args.nodes, dtype=torch.float64)
    if args.part not in model.part_names:
        p.error(f"--part must be one of {', '.join(model.part_names)}")
    if args.joint not in model.joint_names:
        p.error(f"--joint must be one of {', '.join(model.joint_names)}")
    part = model.part_names.index(args.part)
    q = model.q_from_dict(json.loads(args.pose))[None].to(torch.float64)
    dq = torch.zeros_like(q)
    dq[0, model.joint_names.index(args.joint)] = args.step
    links = model.link_poses(q)[0]
    # the centre of the part: the mean of its mesh vertices, posed
    v = torch.as_tensor(np.asarray(model.part_meshes[args.part].vertices), dtype=torch.float64)
    T = links[int(model.part_link[part])]
    centre = (T[:3, :3] @ v.mean(0) + T[:3, 3]).detach()
    theta = np.linspace(-180.0, 180.0, args.n_theta, endpoint=False)
    phi = np.linspace(-85.0, 85.0, args.n_phi)
    size = tuple(args.size)
    cams = sphere_cameras(centre, theta, phi, args.radius, size, focal_for(size, 1.6, args.radius))
    t0 = time.perf_counter()
    vi, oi = index_maps(model, q, dq, part, cams, grid=args.grid, chunk=args.chunk)
    vi, oi = vi.reshape(len(phi), len(theta)), oi.reshape(len(phi), len(theta))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "index_maps.npz", theta_deg=theta, phi_deg=phi, visibility=vi, observability=oi,
             pose=json.dumps(json.loads(args.pose)), part=args.part, joint=args.joint, step=args.step)  # fmt: skip
    plot(out / "fig3_visibility.png", vi, theta, phi, f"visibility index of {args.part}", "VI")
    plot(out / "fig5_observability.png", oi, theta, phi,
         f"observability of {args.joint} +{args.step:g} rad, {args.part}", "OI (px^2)")  # fmt: skip
    i0, j0 = int(np.argmin(np.abs(phi))), int(np.argmin(np.abs(theta)))
    print(f"{len(cams)} directions in {time.perf_counter() - t0:.1f} s; VI in [{vi.min():.2f}, {vi.max():.2f}], "
          f"{100 * (vi < 0.2).mean():.0f}% of the sphere below 0.2; OI in [{oi.min():.0f}, {oi.max():.0f}] px^2")
    print(f"front (theta 0, phi 0): VI {vi[i0, j0]:.2f}, OI {oi[i0, j0]:.0f}; wrote {out}/fig3_visibility.png, "
          f"{out}/fig5_observability.png, {out}/index_maps.npz")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
