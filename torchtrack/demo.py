"""``torchtrack demo``: the paper's groove experiment, end to end.

A synthetic groove session is rendered (the right fingertip slides along a circle of
radius 114.3 mm, three orthogonal cameras at 2.5 m), tracked with the default config,
and the fingertip error is printed beside the paper's. A figure like the paper's Fig. 7
shows the recovered and the ideal circle from three views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["run_demo", "plot_fig7", "PAPER_GROOVE_MEAN_MM", "PAPER_GROOVE_STD_MM"]

PAPER_GROOVE_MEAN_MM = 10.3
PAPER_GROOVE_STD_MM = 4.7


def plot_fig7(truth: np.ndarray, estimate: np.ndarray, path: Path, title: str = "") -> Path:
    """Three views of the fingertip path (metres in, millimetres drawn), like the paper's Fig. 7.

    Args:
        truth: (T, 3) ideal path.
        estimate: (T, 3) recovered path.
        path: PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, e = truth * 1000.0, estimate * 1000.0
    centre = t.mean(0)
    t, e = t - centre, e - centre
    views = [("top view (transverse plane)", 0, 1), ("front view", 1, 2), ("side view", 0, 2)]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
    for ax, (name, i, j) in zip(axes, views):
        ax.plot(t[:, i], t[:, j], "-", color="0.55", lw=2.5, label="ideal")
        ax.plot(e[:, i], e[:, j], "-", color="tab:red", lw=1.0, label="recovered")
        ax.set_title(name)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def run_demo(
    workdir: str | Path = "torchtrack-demo",
    *,
    frames: int = 120,
    size: tuple[int, int] = (640, 480),
    config_path: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Synthesise, track and evaluate the groove session under ``workdir``; returns the figures."""
    from torchtrack.config import load_config
    from torchtrack.evaluate import evaluate, format_evaluation
    from torchtrack.io import read_links_csv
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth.generate import synthesize

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    session = workdir / f"groove-{size[0]}x{size[1]}-{frames}"
    if not (session / "session.toml").is_file():
        print(f"rendering the groove session into {session} ...")
        synthesize("groove", session, frames=frames, size=size, progress=progress)
    config = load_config(config_path)
    config = config.replace(output={"progress": progress})
    out = workdir / "result"
    info = track_sessions([session], [out], config, overwrite=True, config_source=str(config_path or "defaults"))[0]
    ev = evaluate(session, out)
    tip = ev.link("r_fingertip")
    print(format_evaluation(ev))
    print()
    fps = info["timings"]["frames_per_s"]
    print(f"right fingertip error: mean {tip.mean_mm:.2f} mm, std {tip.std_mm:.2f} mm, max {tip.max_mm:.2f} mm"
          f"  ({ev.frames} frames, {fps:.1f} frames/s)")
    print(f"the paper (real data, 2.5 m): mean {PAPER_GROOVE_MEAN_MM:.1f} mm, std {PAPER_GROOVE_STD_MM:.1f} mm")
    gt = read_links_csv(session / "ground_truth" / "links.csv")
    est = read_links_csv(out / "links.csv")
    li = gt.link_names.index("r_fingertip")
    png = plot_fig7(
        np.asarray(gt.positions)[:, li], np.asarray(est.positions)[:, est.link_names.index("r_fingertip")],
        workdir / "fig7_groove.png",
        title=f"groove: fingertip error mean {tip.mean_mm:.2f} mm, std {tip.std_mm:.2f} mm",
    )
    print(f"figure: {png}")
    return {"mean_mm": tip.mean_mm, "std_mm": tip.std_mm, "max_mm": tip.max_mm, "frames_per_s": fps,
            "figure": str(png), "result": str(out), "session": str(session)}
