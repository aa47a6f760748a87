"""``torchtrack demo --real [PATH]``: Pose2Sim's filmed demo, from its videos to joint angles.

The footage (four cameras, portrait 1080x1920 at 60 fps, a subject balancing and lunging on a force
plate, a Qualisys calibration and one still per camera taken with the subject elsewhere; see
``data/pose2sim-demo/README.md``) goes through every step a user takes:

1. ``torchtrack import`` of the trial's videos at ``scale`` of their size, with the Qualisys calibration;
2. ``torchtrack background`` from the frames and the stills (nobody filmed the empty room);
3. ``torchtrack acquire`` of the subject's model from the trial (its first ``acquire_frames`` frames,
   default all), starting from the full-body template (the static trial shows the subject standing
   still, which reveals no joint centre along a limb; the trial's lunges do; acquiring tracks those
   frames with the template first, most of the step's cost);
4. ``torchtrack track`` with the acquired model and ``configs/filmed.toml`` (colour, shadows), the start
   found by the pose search, exported to TRC, MOT and BVH;
5. ``torchtrack playback`` overlays for every camera;
6. the agreement of the tracked model with the images, per camera (:func:`silhouette_agreement`).

Every step's time is printed and kept, with the agreement, in ``WORKDIR/real_demo.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchtrack.errors import TorchtrackError

__all__ = ["default_real_footage", "silhouette_agreement", "Agreement", "run_real_demo"]

#: Where the footage comes from when this copy of torchtrack carries none.
FOOTAGE_SOURCE = "Pose2Sim's repository (github.com/perfanalytics/pose2sim), folder Pose2Sim/Demo_SinglePerson"


def default_real_footage() -> Path | None:
    """The repository's copy of the footage (``data/pose2sim-demo``), or None (an installed wheel carries none)."""
    folder = Path(__file__).resolve().parent.parent / "data" / "pose2sim-demo"
    return folder if (folder / "balancing" / "videos").is_dir() else None


@dataclass(frozen=True)
class Agreement:
    """How well a tracked model explains the silhouettes, per camera (arrays over the frames).

    Attributes:
        cameras: the C camera names.
        frames: (T,) frame numbers.
        iou: (T, C) intersection over union of the model's silhouette and the observed one.
        outline_px: (T, C) mean distance of the model's outline to the observed outline, pixels.
        false_positive: (T, C) the fraction of the observed silhouette farther than ``margin_px`` from
            the model's silhouette: what the background left that is not the subject.
    """

    cameras: tuple[str, ...]
    frames: np.ndarray
    iou: np.ndarray
    outline_px: np.ndarray
    false_positive: np.ndarray

    def summary(self) -> dict:
        """Per camera the mean, and the worst frame with its value, of each measure."""
        out = {}
        for c, name in enumerate(self.cameras):
            iou, res, fp = self.iou[:, c], self.outline_px[:, c], self.false_positive[:, c]
            out[name] = {
                "iou_mean": round(float(iou.mean()), 4), "iou_worst": round(float(iou.min()), 4),
                "iou_worst_frame": int(self.frames[int(np.argmin(iou))]),
                "outline_px_mean": round(float(res.mean()), 3), "outline_px_worst": round(float(res.max()), 3),
                "outline_px_worst_frame": int(self.frames[int(np.argmax(res))]),
                "false_positive_mean": round(float(fp.mean()), 4), "false_positive_worst": round(float(fp.max()), 4),
            }
        return out


def silhouette_agreement(session_dir, result_dir, model_path, config=None, *, margin_px: int = 10,
                         scale: float = 0.5) -> Agreement:
    """The tracked model's silhouette against the observed one, every frame and camera.

    The model is drawn with the soft rasteriser (:func:`~torchtrack.raster.model_soft_coverage`) on a
    grid of ``scale`` cells per pixel and taken where its coverage exceeds one half; the observed
    silhouette (the background subtraction of ``config``'s evidence settings) is area-downsampled to
    the same grid and taken where it covers half a cell. The outline residual is, at the model's outline
    cells, the observed silhouette's signed distance (:func:`~torchtrack.acquire.fit.signed_outline_distance`,
    full resolution) plus the cell's distance inside the model's outline (from its soft coverage), in
    absolute value: how far apart the two outlines lie.

    Args:
        session_dir: the session.
        result_dir: its result folder (``joints.csv``).
        model_path: the URDF that was tracked.
        config: the :class:`~torchtrack.config.TrackerConfig` (its evidence settings; default its defaults).
        margin_px: the false-positive area lies farther than this from the model's silhouette.
        scale: the model's raster, cells per pixel.

    Returns:
        The :class:`Agreement`.
    """
    import torch.nn.functional as F

    from torchtrack.acquire.fit import signed_outline_distance
    from torchtrack.config import TrackerConfig
    from torchtrack.evidence.silhouette import dilate_box, erode3, session_background_model, subtract_background
    from torchtrack.io import open_session
    from torchtrack.io.results import read_joints_csv
    from torchtrack.model import BodyModel
    from torchtrack.raster.soft import SoftRasterSettings, model_soft_coverage

    config = TrackerConfig() if config is None else config
    session = open_session(session_dir)
    joints = read_joints_csv(Path(result_dir) / "joints.csv", error=TorchtrackError)
    model = BodyModel.from_urdf(model_path, node_budget=400, dtype=torch.float64)
    order = [joints.names.index(n) for n in model.joint_names]
    q_all = torch.as_tensor(np.asarray(joints.q, dtype=np.float64)[:, order])
    cams = session.cameras.to(dtype=torch.float64)
    root = torch.as_tensor(session.root_pose(), dtype=torch.float64)
    soft = SoftRasterSettings(sigma_px=0.5 / scale, raster_scale=scale)
    bgs = [session_background_model(session, c, config.evidence) for c in range(len(cams))]
    frames = np.asarray(joints.frames, dtype=np.int64)
    C = len(cams)
    iou, res, fp = (np.zeros((len(frames), C)) for _ in range(3))
    for i, k in enumerate(frames.tolist()):
        with torch.no_grad():
            cover = model_soft_coverage(model, cams, q_all[i][None], root, settings=soft)[0]  # (C, Hs, Ws)
        for c in range(C):
            w, h = session.camera_size(c)
            hs, ws = int(np.ceil(h * scale)), int(np.ceil(w * scale))
            mine = cover[c, :hs, :ws] > 0.5
            frame = torch.from_numpy(session.frame(c, int(k), colour=config.evidence.colour))
            _, observed = subtract_background(frame, bgs[c])
            cells = F.interpolate(observed.double()[None, None], size=(hs, ws), mode="area")[0, 0] >= 0.5
            union = (mine | cells).sum()
            iou[i, c] = float((mine & cells).sum()) / max(float(union), 1.0)
            rim = mine & ~erode3(mine)
            ys, xs = np.nonzero(rim.numpy())
            if len(ys):
                sdt = signed_outline_distance(observed.numpy())
                u = np.clip(np.round((xs + 0.5) / scale - 0.5).astype(int), 0, w - 1)
                v = np.clip(np.round((ys + 0.5) / scale - 0.5).astype(int), 0, h - 1)
                # a rim cell's centre lies inside the model's outline by D = sigma logit(c) (the soft coverage
                # is the sigmoid of the exact signed distance): the outlines are |sdt + D| apart there
                cov = cover[c, :hs, :ws].numpy()[ys, xs].clip(1e-9, 1 - 1e-9)
                inside = soft.sigma_px * np.log(cov / (1 - cov))
                d = np.abs(sdt[v, u] + inside)
                res[i, c] = float(np.mean(np.minimum(d, 100.0)))  # off the map's box: 100 px
            else:
                res[i, c] = np.nan
            near = dilate_box(mine, max(1, int(round(margin_px * scale))))
            fp[i, c] = float((cells & ~near).sum()) / max(float(cells.sum()), 1.0)
    return Agreement(tuple(session.camera_names), frames, iou, res, fp)


def run_real_demo(footage: str | Path | None = None, workdir: str | Path = "torchtrack-real-demo", *,
                  scale: float = 0.5, frames: int | None = None, acquire_frames: int | None = None,
                  threads: int = 1) -> dict:
    """Run the filmed demo end to end (module docstring) under ``workdir``; returns what it prints as a dict.

    Args:
        footage: the Pose2Sim demo folder (default: the repository's ``data/pose2sim-demo``).
        workdir: the folder for the session, the model and the results (replaced step by step).
        scale: the videos' import scale.
        frames: track only the first this many frames (default all).
        acquire_frames: acquire the model from the first this many frames (default: all that are
            tracked; the template loses most frames, and the fit takes only those it tracked).
        threads: torch CPU threads.
    """
    from torchtrack.acquire import acquire
    from torchtrack.background import estimate_session_background
    from torchtrack.config import load_config
    from torchtrack.importer import import_session
    from torchtrack.pipeline import track_sessions
    from torchtrack.playback.render import render_playback

    if footage is None:
        footage = default_real_footage()
        if footage is None:
            raise TorchtrackError(None, f"this copy of torchtrack carries no footage; get it from {FOOTAGE_SOURCE} "
                                        "and pass its folder: torchtrack demo --real PATH")
    footage = Path(footage)
    videos, calib = footage / "balancing" / "videos", footage / "calibration" / "Calib.qca.txt"
    stills = footage / "calibration" / "extrinsics"
    for p in (videos, calib, stills):
        if not p.exists():
            raise TorchtrackError(p, "missing: the folder is not Pose2Sim's Demo_SinglePerson layout "
                                     "(balancing/videos, calibration/Calib.qca.txt, calibration/extrinsics)")
    torch.set_num_threads(threads)
    from torchtrack.assets import full_body_urdf

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    session, model_dir, result = work / "balancing", work / "model", work / "result"
    config = load_config("filmed").replace(output={"progress": False, "tensorboard": False})
    times: dict[str, float] = {}

    def step(name, fn):
        t0 = time.perf_counter()
        print(f"{name} ...", flush=True)
        out = fn()
        times[name] = round(time.perf_counter() - t0, 1)
        print(f"{name}: {times[name]:.1f} s", flush=True)
        return out

    for line in step("import", lambda: import_session(videos, [str(calib)], "qualisys", full_body_urdf(), session,
                                                      overwrite=True, scale=scale)):
        print("  " + line)
    report = step("background", lambda: estimate_session_background(session, [str(stills)], samples=50,
                                                                     overwrite=True))
    for cam, r in report["cameras"].items():
        print(f"  {cam}: {100 * r['known_fraction']:.1f}% known, {100 * r['filled_from_stills_fraction']:.1f}% "
              "from its still")
    n = None if frames is None else (0, int(frames))
    limits = [int(v) for v in (acquire_frames, frames) if v is not None]
    first = (0, min(limits)) if limits else None
    info = step("acquire", lambda: acquire(session, model_dir, frames=first, overwrite=True, n_frames=20,
                                           config=config, progress=False))
    print("  outline residual per camera: " + ", ".join(f"{c} {r:.2f} px" for c, r in info["residual_px"].items()))
    urdf = model_dir / "subject.urdf"
    run = step("track", lambda: track_sessions([session], [result], config, frames=n, overwrite=True, model=urdf,
                                               config_source="filmed")[0])
    counts = run["frame_counts"]
    print(f"  {counts['tracked']} tracked, {counts.get('lost', 0)} lost, start {run['start'].get('source')}")
    from torchtrack.export import export_results

    step("export", lambda: export_results(result, ("trc", "mot", "bvh"), model=urdf))
    step("playback", lambda: render_playback(session, result, what=("overlay",), overwrite=True))
    agreement = step("agreement", lambda: silhouette_agreement(session, result, urdf, config))
    summary = agreement.summary()
    for cam, s in summary.items():
        print(f"  {cam}: IoU {s['iou_mean']:.3f} (worst {s['iou_worst']:.3f} at frame {s['iou_worst_frame']}), "
              f"outline {s['outline_px_mean']:.2f} px (worst {s['outline_px_worst']:.2f} at frame "
              f"{s['outline_px_worst_frame']}), background false positives {100 * s['false_positive_mean']:.1f}% "
              f"(worst {100 * s['false_positive_worst']:.1f}%)")
    total = sum(times.values())
    print(f"total {total:.0f} s; results in {result}, overlays in {result / 'playback'}")
    acquired = {k: {"length_mm": v["length_mm"], "estimated": v["estimated"]} for k, v in info["parts"].items()}
    out = {"times_s": times, "total_s": round(total, 1), "frame_counts": counts, "agreement": summary,
           "acquired": acquired}
    (work / "real_demo.json").write_text(json.dumps(out, indent=1) + "\n")
    return out
