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

    def log(self, report, rows: list[int] | None = None) -> None:
        """Log one frame: writer i logs batch row ``rows[i]`` (default: row i), and with hypotheses the
        ``hyp/...`` scalars of its session (its best row's weight, how many hypotheses carry weight)."""
        k = report.frame
        m = report.matches
        mask = report.camera_mask.detach().cpu()
        vis = report.part_visibility.detach().cpu()
        obs = None if report.observability is None else report.observability.detach().cpu()
        rows = list(range(len(self.writers))) if rows is None else rows
        for g, (b, w) in enumerate(zip(rows, self.writers)):
            if report.log_weights is not None:  # the K hypotheses of session g are rows g K .. g K + K - 1
                K = len(report.log_weights) // len(rows)
                weights = report.log_weights[g * K:(g + 1) * K].exp()
                w.add_scalar("hyp/best_weight", float(weights.max()), k)
                w.add_scalar("hyp/weighted", int((weights > 1e-3).sum()), k)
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
                inner = report.inner_matches
                for tags, matches in ((("force", "force3d"), m), (("inner_force", "inner_force3d"), inner)):
                    if matches is not None:
                        self._log_forces(w, k, tags, cam, matches, b, c, report.node_part)

    def _log_forces(self, w, k: int, tags: tuple[str, str], cam: str, matches, b: int, c: int, node_part) -> None:
        """Count, mean and histogram of |f_im|, and mean |f_3D|, per part, of one camera's matches."""
        prefix, prefix3d = tags
        valid = matches.valid[b, c]
        if not bool(valid.any()):
            return
        part_of = node_part[matches.node[b, c]]
        mag = matches.f_im[b, c].norm(dim=-1)
        mag3 = matches.f_3d[b, c].norm(dim=-1)
        for p, part in enumerate(self.parts):
            sel = valid & (part_of == p)
            n = int(sel.sum())
            w.add_scalar(f"{prefix}/{part}/{cam}/count", n, k)
            if n == 0:
                continue
            w.add_scalar(f"{prefix}/{part}/{cam}/mean_px", float(mag[sel].mean()), k)
            w.add_scalar(f"{prefix3d}/{part}/{cam}/mean", float(mag3[sel].mean()), k)
            w.add_histogram(f"{prefix}/{part}/{cam}/magnitude_px", mag[sel].detach().cpu().to(torch.float64), k)

    def close(self) -> None:
        for w in self.writers:
            w.flush()
            w.close()
