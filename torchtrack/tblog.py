"""TensorBoard logging of a tracking run: forces, innovations, covariances, camera choices.

Tags, per part ``p`` and camera ``c``:

* ``force/<p>/<c>/mean_px`` and histogram ``force/<p>/<c>/magnitude_px``: |f_im| of the matched points;
* ``force/<p>/<c>/count``: number of contour points applying forces;
* ``force3d/<p>/<c>/mean``: |f_3D| = |n - k_z|;
* ``inner_force/<p>/<c>/...`` and ``inner_force3d/<p>/<c>/mean``: the same for the internal occluding
  contours (rims in front of another part, inside the silhouette);
* ``selection/<p>/<c>``: 1 when the part took forces from the camera; ``visibility/<p>/<c>`` and
  ``observability/<p>/<c>`` (active selection);
* ``filter/innovation_norm`` (Mahalanobis distance), ``filter/mean_nis``, ``filter/cov_trace_q``,
  ``filter/used``, ``filter/gated``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["ForceStats", "RunLogger", "force_stats"]

HISTOGRAM_BINS = 30
"""Buckets of the force histograms: equal widths from 0 to the frame's largest force."""


@dataclass(frozen=True)
class ForceStats:
    """Per camera and part (C, P) statistics of the force magnitudes |f_im| (px) of one batch row's matches.

    ``histogram`` (C, P, HISTOGRAM_BINS) counts them in buckets whose right edges are
    ``bucket_limits``, shared by every part and camera of the frame.
    """

    count: torch.Tensor
    mean: torch.Tensor
    mean_3d: torch.Tensor
    min: torch.Tensor
    max: torch.Tensor
    sum: torch.Tensor
    sum_squares: torch.Tensor
    histogram: torch.Tensor
    bucket_limits: torch.Tensor
    any_valid: list[bool]


def force_stats(matches, b: int, node_part: torch.Tensor, n_parts: int) -> ForceStats:
    """:class:`ForceStats` of row ``b`` of ``matches``, every part and camera in one pass.

    A frame logs several hundred values; one scatter over all of them and one transfer to
    Python replace a mask, a reduction and a histogram per part and camera.
    """
    valid = matches.valid[b].detach().cpu()  # (C, S)
    C = valid.shape[0]
    P = n_parts
    part_of = node_part.cpu()[matches.node[b].detach().cpu()]
    mag = matches.f_im[b].detach().cpu().to(torch.float64).norm(dim=-1)
    mag3 = matches.f_3d[b].detach().cpu().to(torch.float64).norm(dim=-1)
    group = (torch.arange(C).view(C, 1) * P + part_of)[valid]
    m, m3 = mag[valid], mag3[valid]
    G = C * P
    count = torch.bincount(group, minlength=G)
    total = torch.zeros(G, dtype=torch.float64).index_add_(0, group, m)
    squares = torch.zeros(G, dtype=torch.float64).index_add_(0, group, m * m)
    total3 = torch.zeros(G, dtype=torch.float64).index_add_(0, group, m3)
    lo = torch.full((G,), float("inf"), dtype=torch.float64).scatter_reduce_(0, group, m, "amin")
    hi = torch.full((G,), float("-inf"), dtype=torch.float64).scatter_reduce_(0, group, m, "amax")
    top = float(m.max()) if m.numel() else 1.0
    top = top if top > 0 else 1.0
    bucket = (m / top * HISTOGRAM_BINS).floor().clamp_(0, HISTOGRAM_BINS - 1).long()
    histogram = torch.bincount(group * HISTOGRAM_BINS + bucket, minlength=G * HISTOGRAM_BINS)
    n = count.clamp_min(1).to(torch.float64)
    return ForceStats(
        count=count.view(C, P), mean=(total / n).view(C, P), mean_3d=(total3 / n).view(C, P), min=lo.view(C, P),
        max=hi.view(C, P), sum=total.view(C, P), sum_squares=squares.view(C, P),
        histogram=histogram.view(C, P, HISTOGRAM_BINS),
        bucket_limits=torch.linspace(0.0, top, HISTOGRAM_BINS + 1, dtype=torch.float64)[1:],
        any_valid=valid.any(1).tolist(),
    )


class RunLogger:
    """Writes one TensorBoard run per batch element under ``<out>/tb``.

    Args:
        out_dirs: one result folder per batch element.
        part_names: the model's part names.
        camera_names: the rig's camera names.
    """

    def __init__(self, out_dirs: list[Path], part_names: list[str], camera_names: list[str]):
        from torch.utils.tensorboard import SummaryWriter

        self.writers = [SummaryWriter(log_dir=str(Path(d) / "tb")) for d in out_dirs]
        self.parts = list(part_names)
        self.cams = list(camera_names)

    def log(self, report, rows: list[int] | None = None) -> None:
        """Log one frame: writer i logs batch row ``rows[i]`` (default: row i), and with hypotheses the
        ``hyp/...`` scalars of its session (its best row's weight, how many hypotheses carry weight).

        Every value of a frame goes into one event (one summary with a value per tag), which TensorBoard
        reads as separate series: a frame has several hundred of them."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        k = report.frame
        m = report.matches
        mask = report.camera_mask.detach().cpu()
        vis = report.part_visibility.detach().cpu()
        obs = None if report.observability is None else report.observability.detach().cpu()
        rows = list(range(len(self.writers))) if rows is None else rows
        for g, (b, w) in enumerate(zip(rows, self.writers)):
            values: list = []

            def scalar(tag: str, value, values=values) -> None:
                values.append(Summary.Value(tag=tag, simple_value=float(value)))

            if report.log_weights is not None:  # the K hypotheses of session g are rows g K .. g K + K - 1
                K = len(report.log_weights) // len(rows)
                weights = report.log_weights[g * K:(g + 1) * K].exp()
                scalar("hyp/best_weight", weights.max())
                scalar("hyp/weighted", (weights > 1e-3).sum())
            if report.update is not None:
                up = report.update
                scalar("filter/innovation_norm", up.mahalanobis[b])
                scalar("filter/used", up.n_used[b])
                scalar("filter/gated", up.gated[b].sum())
                if report.mean_nis is not None:
                    scalar("filter/mean_nis", report.mean_nis[b])
            scalar("filter/cov_trace_q", (report.q_std[b] ** 2).sum())
            sel, vis_b = mask[b].to(torch.float64).tolist(), vis[b].to(torch.float64).tolist()
            obs_b = None if obs is None else obs[b].to(torch.float64).tolist()
            for c, cam in enumerate(self.cams):
                for p, part in enumerate(self.parts):
                    scalar(f"selection/{part}/{cam}", sel[c][p])
                    scalar(f"visibility/{part}/{cam}", vis_b[c][p])
                    if obs_b is not None:
                        scalar(f"observability/{part}/{cam}", obs_b[c][p])
            for tags, matches in ((("force", "force3d"), m), (("inner_force", "inner_force3d"), report.inner_matches)):
                if matches is not None:
                    self._forces(values, tags, force_stats(matches, b, report.node_part, len(self.parts)))
            w._get_file_writer().add_summary(Summary(value=values), k)

    def _forces(self, values: list, tags: tuple[str, str], stats: ForceStats) -> None:
        """Count, mean and histogram of |f_im|, and mean |f_3D|, per part and camera, appended to ``values``."""
        from tensorboard.compat.proto.summary_pb2 import HistogramProto, Summary

        prefix, prefix3d = tags
        count, mean, mean3 = stats.count.tolist(), stats.mean.tolist(), stats.mean_3d.tolist()
        lo, hi, total, squares = (t.tolist() for t in (stats.min, stats.max, stats.sum, stats.sum_squares))
        hist, limits = stats.histogram.tolist(), stats.bucket_limits.tolist()
        for c, cam in enumerate(self.cams):
            if not stats.any_valid[c]:
                continue
            for p, part in enumerate(self.parts):
                n = count[c][p]
                values.append(Summary.Value(tag=f"{prefix}/{part}/{cam}/count", simple_value=float(n)))
                if n == 0:
                    continue
                values.append(Summary.Value(tag=f"{prefix}/{part}/{cam}/mean_px", simple_value=mean[c][p]))
                values.append(Summary.Value(tag=f"{prefix3d}/{part}/{cam}/mean", simple_value=mean3[c][p]))
                histo = HistogramProto(min=lo[c][p], max=hi[c][p], num=n, sum=total[c][p], sum_squares=squares[c][p],
                                       bucket_limit=limits, bucket=hist[c][p])
                values.append(Summary.Value(tag=f"{prefix}/{part}/{cam}/magnitude_px", histo=histo))

    def close(self) -> None:
        for w in self.writers:
            w.flush()
            w.close()
