"""Write a synthetic session with ground truth: ``torchtrack synth PROTOCOL OUT``.

The subject model (an asset folder) is copied into the session unchanged; the images are
rendered from a *deformed* copy of its meshes (``shape_error_mm``: a smooth random field
along the normals), because a tracker never has the subject's exact shape. The images come
from :mod:`torchtrack.synth.render`, which shares no code with the tracker's camera model.

Everything is seeded: the same arguments give byte-identical frames.

Example:
    >>> from torchtrack.synth import synthesize
    >>> synthesize("groove", "groove", frames=3, size=(160, 120))  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torchtrack.errors import ConfigError

__all__ = ["synthesize", "posed_meshes", "add_arguments", "build_parser", "run_from_args", "main"]


def _asset(model_name: str) -> Path:
    from torchtrack import assets

    if model_name == "head_neck":
        return Path(assets.head_neck_urdf())
    if model_name == "full_body":
        return Path(assets.full_body_urdf())
    return Path(assets.upper_body_urdf())


def _toml_safe(v):
    if isinstance(v, dict):
        return {str(k): _toml_safe(x) for k, x in v.items() if x is not None}
    if isinstance(v, (list, tuple)):
        return [_toml_safe(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(float(v)) else str(float(v))
    return str(v)


def posed_meshes(parts, link_poses: np.ndarray):
    """Pose link-frame meshes.

    Args:
        parts: list of ``(link index, vertices (V, 3), normals (V, 3), faces (F, 3))`` in link frames.
        link_poses: (L, 4, 4) world poses of the links.

    Returns:
        list of ``(vertices (V, 3), normals (V, 3), faces (F, 3))`` in the world frame.
    """
    out = []
    for li, v, n, f in parts:
        R, t = link_poses[li, :3, :3], link_poses[li, :3, 3]
        out.append((v @ R.T + t, n @ R.T, f))
    return out


def synthesize(
    protocol: str,
    out: str | os.PathLike,
    *,
    frames: int | None = None,
    fps: float | None = None,
    size: Sequence[int] = (640, 480),
    noise: float = 2.0,
    seed: int = 0,
    shape_error_mm: float = 3.0,
    shape_error_rigid: bool = False,
    template_error: float = 0.0,
    rig: str | os.PathLike = "orthogonal3",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Render a synthetic session (images, backgrounds, calibration, model, ground truth).

    Args:
        protocol: one of ``groove``, ``twoarm``, ``head``, ``mocap``.
        out: session folder to write (atomically).
        frames: number of frames (protocol default when ``None``).
        fps: frame rate (30, or 50 for ``mocap``, when ``None``).
        size: ``(width, height)`` of every camera.
        noise: sensor noise sigma in grey levels (0..255).
        seed: seeds the motion, shape error, backgrounds, albedo and noise.
        shape_error_mm: RMS deviation of the rendered subject's true shape from the session model.
        shape_error_rigid: keep each part's rigid misfit in the shape error (by default it is removed:
            see :func:`~torchtrack.synth.render.deform_mesh`).
        template_error: the session's model file is a generic template whose segment lengths and
            girths are this many percent off the rendered subject (see
            :func:`torchtrack.acquire.shape.template_offset`); 0 hands over the subject's own model.
        rig: a rig name (see :mod:`torchtrack.synth.rigs`) or a calibration.toml.
        overwrite: replace an existing session at ``out``.
        progress: print a progress bar on stderr.

    Returns:
        the session folder.

    Raises:
        ConfigError: a bad argument; SessionError: ``out`` exists (without ``overwrite``).
    """
    from torchtrack.io import SessionWriter
    from torchtrack.model import BodyModel
    from torchtrack.synth.protocols import make_motion, protocol_model
    from torchtrack.synth.render import Renderer, cameras_from_rig, deform_mesh, quantize
    from torchtrack.synth.rigs import make_rig

    size = tuple(int(s) for s in size)
    if len(size) != 2 or min(size) < 8:
        raise ConfigError(None, f"size must be two integers >= 8, got {size}")
    if not (math.isfinite(noise) and noise >= 0):
        raise ConfigError(None, f"noise must be >= 0, got {noise}")
    if not (math.isfinite(shape_error_mm) and shape_error_mm >= 0):
        raise ConfigError(None, f"shape error must be >= 0 mm, got {shape_error_mm}")
    if not (math.isfinite(template_error) and 0 <= template_error < 50):
        raise ConfigError(None, f"template error must be in [0, 50) percent, got {template_error}")
    seed = int(seed)
    if seed < 0:
        raise ConfigError(None, f"seed must be >= 0, got {seed}")

    from torchtrack.synth.protocols import PROTOCOLS
    from torchtrack.synth.rigs import RIGS

    if protocol not in PROTOCOLS:
        raise ConfigError(None, f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    if str(rig) not in RIGS and not Path(rig).is_file():
        raise ConfigError(rig, f"not a rig name ({', '.join(RIGS)}) nor a calibration file")
    model_name = protocol_model(protocol)
    urdf = _asset(model_name)
    model = BodyModel.from_urdf(urdf, dtype=torch.float64)
    motion = make_motion(protocol, model, n_frames=frames, fps=fps, seed=seed)
    cams = make_rig(rig, size, target=motion.target, extent=motion.extent, distance=motion.distance)
    pcams = cameras_from_rig(cams)

    # the subject's true shape: the model's meshes plus a smooth seeded displacement field
    parts = []
    link_names = list(model.link_names)
    for pi, pname in enumerate(model.part_names):
        mesh = model.part_meshes[pname]
        rng = np.random.default_rng([seed, 7, pi])
        dm, _ = deform_mesh(mesh, shape_error_mm * 1e-3, rng, keep_rigid=shape_error_rigid)
        parts.append(
            (
                link_names.index(pname),
                np.asarray(dm.vertices, dtype=np.float64),
                np.asarray(dm.vertex_normals, dtype=np.float64),
                np.asarray(dm.faces, dtype=np.int64),
            )
        )

    root = BodyModel.root_transform(motion.root_xyz, motion.root_rpy, dtype=torch.float64)
    q = torch.as_tensor(motion.q, dtype=torch.float64)
    poses = model.link_poses(q, root).detach().cpu().numpy()  # (T, L, 4, 4)
    renderer = Renderer(pcams, n_parts=len(parts), seed=seed)

    initial = {n: float(v) for n, v in zip(motion.joint_names, motion.q[0]) if abs(float(v)) > 0.0}
    extra = {
        "synthetic": _toml_safe(
            {
                "protocol": protocol,
                "seed": seed,
                "noise_sigma": float(noise),
                "shape_error_mm": float(shape_error_mm),
                "shape_error_rigid": bool(shape_error_rigid),
                "rig": str(rig),
                "size": list(size),
                "renderer": "ray casting (trimesh + embree), 4x4 adaptive supersampling",
                "info": motion.info,
            }
        )
    }
    model_dir, urdf_name, tmp_model = urdf.parent, urdf.name, None
    if template_error > 0:  # the tracker gets a generic template, not the rendered subject's model
        import tempfile

        from torchtrack.acquire.shape import shape_space, template_offset, write_model

        space = shape_space(model)
        offset = template_offset(space, template_error, seed)
        tmp_model = Path(tempfile.mkdtemp(prefix="torchtrack-template-"))
        write_model(model, space, torch.as_tensor(offset), tmp_model / "model", urdf_name=urdf.name)
        model_dir = tmp_model / "model"
        extra["synthetic"]["template_error_percent"] = float(template_error)
        extra["synthetic"]["template_offset_log_scale"] = {
            name: [float(v) for v in offset[p]] for p, name in enumerate(space.part_names)
        }
    T = motion.n_frames
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=T, desc=f"synth {protocol}", unit="frame", file=sys.stderr)
        except ImportError:  # pragma: no cover
            bar = None
    try:  # the writer copies the model folder when it opens
        writer = SessionWriter(
            out,
            name=f"synthetic-{protocol}",
            fps=motion.fps,
            model_dir=model_dir,
            urdf_name=urdf_name,
            cameras=cams,
            root_xyz=motion.root_xyz,
            root_rpy=motion.root_rpy,
            initial=initial,
            extra=extra,
            overwrite=overwrite,
        )
    finally:
        if tmp_model is not None:
            shutil.rmtree(tmp_model, ignore_errors=True)
    with writer as w:
        for ci, cam in enumerate(pcams):  # an empty-scene capture with its own noise draw
            w.write_background(
                cam.name, quantize(renderer.backgrounds[ci], noise, np.random.default_rng([seed, 11, ci]))
            )
        for k in range(T):
            scene = renderer.build_scene(posed_meshes(parts, poses[k]), list(range(len(parts))))
            views = renderer.render(scene, frame_seed=k)
            for ci, (cam, v) in enumerate(zip(pcams, views)):
                w.write_frame(cam.name, k, quantize(v.image, noise, np.random.default_rng([seed, 13, k, ci])))
            if bar is not None:
                bar.update(1)
        w.write_ground_truth(
            list(motion.joint_names), np.arange(T), np.arange(T) / motion.fps, motion.q, link_names, poses
        )
    if bar is not None:
        bar.close()
    return Path(out)


# ---------------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``synth`` arguments to a parser (shared by ``torchtrack synth`` and ``-m``)."""
    from torchtrack.synth.protocols import PROTOCOLS

    p.add_argument("protocol", choices=PROTOCOLS, help="motion protocol")
    p.add_argument("out", help="session folder to write")
    p.add_argument("--frames", type=int, default=None, help="number of frames (protocol default)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (30; mocap 50)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=(640, 480), help="image size")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, grey levels")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--shape-error",
        type=float,
        default=3.0,
        dest="shape_error",
        help="RMS deviation of the true shape from the model, mm",
    )
    p.add_argument(
        "--shape-error-rigid",
        action="store_true",
        help="keep each part's rigid misfit in the shape error (a constant pose offset; removed by default)",
    )
    p.add_argument(
        "--template-error",
        type=float,
        default=0.0,
        dest="template_error",
        metavar="PERCENT",
        help="hand the tracker a generic template with segment lengths and girths PERCENT %% off the subject",
    )
    p.add_argument(
        "--rig", default="orthogonal3", help="orthogonal3, ring4, degenerate4 or a calibration.toml"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing session")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def build_parser() -> argparse.ArgumentParser:
    """The stand-alone parser of ``python -m torchtrack.synth.generate``."""
    p = argparse.ArgumentParser(
        prog="python -m torchtrack.synth.generate", description="Write a synthetic session with ground truth."
    )
    return add_arguments(p)


def run_from_args(args: argparse.Namespace) -> Path:
    """Run :func:`synthesize` from parsed arguments."""
    return synthesize(
        args.protocol,
        args.out,
        frames=args.frames,
        fps=args.fps,
        size=tuple(args.size),
        noise=args.noise,
        seed=args.seed,
        shape_error_mm=args.shape_error,
        shape_error_rigid=getattr(args, "shape_error_rigid", False),
        template_error=getattr(args, "template_error", 0.0),
        rig=args.rig,
        overwrite=args.overwrite,
        progress=not getattr(args, "no_progress", False),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; user mistakes print one line and return 2."""
    from torchtrack.errors import TorchtrackError

    torch.set_num_threads(1)
    args = build_parser().parse_args(argv)
    try:
        out = run_from_args(args)
    except TorchtrackError as exc:
        print(f"torchtrack synth: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
