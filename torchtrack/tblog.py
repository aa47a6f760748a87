"""TensorBoard logging of a tracking run: forces, innovations, covariances, camera choices.

Tags, per part ``p`` and camera ``c``:

* ``force/<p>/<c>/mean_px`` and histogram ``force/<p>/<c>/magnitude_px``: |f_im| of the matched points;
* ``force/<p>/<c>/count``: number of contour points applying forces;
* ``force3d/<p>/<c>/mean``: |f_3D| = |n - k_z|;
* ``selection/<p>/<c>``: 1 when the part took forces from the camera; ``visibility/<p>/<c>`` and
  ``observability/<p>/<c>`` (active selection);
* ``filter/innovation_norm`` (Mahalanobis distance), ``filter/mean_nis``, ``filter/cov_trace_q``,
  ``filter/used``, ``filter/gated``.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["RunLogger"]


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

    def log(self, report) -> None:
        k = report.frame
        m = report.matches
        mask = report.camera_mask.detach().cpu()
        vis = report.part_visibility.detach().cpu()
        obs = None if report.observability is None else report.observability.detach().cpu()
        for b, w in enumerate(self.writers):
            if report.update is not None:
                up = report.update
                w.add_scalar("filter/innovation_norm", float(up.mahalanobis[b]), k)
                w.add_scalar("filter/used", int(up.n_used[b]), k)
                w.add_scalar("filter/gated", int(up.gated[b].sum()), k)
                if report.mean_nis is not None:
                    w.add_scalar("filter/mean_nis", float(report.mean_nis[b]), k)
            w.add_scalar("filter/cov_trace_q", float((report.q_std[b] ** 2).sum()), k)
            for c, cam in enumerate(self.cams):
                for p, part in enumerate(self.parts):
                    w.add_scalar(f"selection/{part}/{cam}", float(mask[b, c, p]), k)
                    w.add_scalar(f"visibility/{part}/{cam}", float(vis[b, c, p]), k)
                    if obs is not None:
                        w.add_scalar(f"observability/{part}/{cam}", float(obs[b, c, p]), k)
                if m is None:
                    continue
                valid = m.valid[b, c]
                if not bool(valid.any()):
                    continue
                part_of = report.node_part[m.node[b, c]]
                mag = m.f_im[b, c].norm(dim=-1)
                mag3 = m.f_3d[b, c].norm(dim=-1)
                for p, part in enumerate(self.parts):
                    sel = valid & (part_of == p)
                    n = int(sel.sum())
                    w.add_scalar(f"force/{part}/{cam}/count", n, k)
                    if n == 0:
                        continue
                    w.add_scalar(f"force/{part}/{cam}/mean_px", float(mag[sel].mean()), k)
                    w.add_scalar(f"force3d/{part}/{cam}/mean", float(mag3[sel].mean()), k)
                    w.add_histogram(f"force/{part}/{cam}/magnitude_px", mag[sel].detach().cpu().to(torch.float64), k)

    def close(self) -> None:
        for w in self.writers:
            w.flush()
            w.close()
