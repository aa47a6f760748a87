"""The TensorBoard logger's per-part force statistics against a loop over parts and cameras."""

import numpy as np
import pytest
import torch

from torchtrack.matching import Matches
from torchtrack.tblog import HISTOGRAM_BINS, force_stats


def _matches(seed: int, B=2, C=3, S=40, N=30) -> Matches:
    g = torch.Generator().manual_seed(seed)
    node = torch.randint(0, N, (B, C, S), generator=g)
    valid = torch.rand(B, C, S, generator=g) > 0.3
    valid[B - 1, 2] = False  # a camera with no match
    f_im = torch.randn(B, C, S, 2, generator=g, dtype=torch.float64) * 3
    f_3d = torch.randn(B, C, S, 3, generator=g, dtype=torch.float64) * 0.2
    return Matches(node, valid, f_im, f_3d, f_im.norm(dim=-1))


@pytest.mark.parametrize("seed", [0, 1])
def test_force_stats_match_a_loop_over_parts_and_cameras(seed):
    P, N = 4, 30
    node_part = torch.randint(0, P, (N,), generator=torch.Generator().manual_seed(seed + 10))
    m = _matches(seed)
    for b in range(2):
        stats = force_stats(m, b, node_part, P)
        top = float(m.f_im[b][m.valid[b]].norm(dim=-1).max())
        edges = np.linspace(0.0, top, HISTOGRAM_BINS + 1)
        np.testing.assert_allclose(stats.bucket_limits.numpy(), edges[1:])
        for c in range(3):
            assert stats.any_valid[c] == bool(m.valid[b, c].any())
            for p in range(P):
                sel = m.valid[b, c] & (node_part[m.node[b, c]] == p)
                mag = m.f_im[b, c][sel].norm(dim=-1).numpy()
                assert int(stats.count[c, p]) == len(mag)
                if len(mag) == 0:
                    assert int(stats.histogram[c, p].sum()) == 0
                    continue
                mag3 = m.f_3d[b, c][sel].norm(dim=-1).numpy()
                np.testing.assert_allclose(float(stats.mean[c, p]), mag.mean(), rtol=1e-12)
                np.testing.assert_allclose(float(stats.mean_3d[c, p]), mag3.mean(), rtol=1e-12)
                np.testing.assert_allclose(float(stats.min[c, p]), mag.min())
                np.testing.assert_allclose(float(stats.max[c, p]), mag.max())
                np.testing.assert_allclose(float(stats.sum_squares[c, p]), (mag ** 2).sum(), rtol=1e-12)
                counts, _ = np.histogram(mag, bins=edges)  # numpy's last bucket is closed, as ours
                np.testing.assert_array_equal(stats.histogram[c, p].numpy(), counts)


def test_a_frame_logs_every_series_in_one_event(tmp_path):
    """The values of a frame, written as one event, read back as one series per tag."""
    from types import SimpleNamespace

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchtrack.tblog import RunLogger

    P, N = 4, 30
    node_part = torch.randint(0, P, (N,), generator=torch.Generator().manual_seed(7))
    m = _matches(0, B=1)
    parts, cams = ["a", "b", "c", "d"], ["x", "y", "z"]
    logger = RunLogger([tmp_path], parts, cams)
    for k in range(3):
        report = SimpleNamespace(
            frame=k, matches=m, inner_matches=None, camera_mask=torch.ones(1, 3, P, dtype=torch.bool),
            part_visibility=torch.full((1, 3, P), 0.5), observability=None, log_weights=None,
            update=SimpleNamespace(mahalanobis=torch.tensor([2.0 + k]), n_used=torch.tensor([5]),
                                   gated=torch.zeros(1, 4, dtype=torch.bool)),
            mean_nis=torch.tensor([1.5]), q_std=torch.full((1, 2), 0.1), node_part=node_part)
        logger.log(report)
    logger.close()
    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"scalars": 0, "histograms": 0}).Reload()
    assert [e.value for e in events.Scalars("filter/innovation_norm")] == [2.0, 3.0, 4.0]
    assert [e.step for e in events.Scalars("visibility/c/y")] == [0, 1, 2]
    stats = force_stats(m, 0, node_part, P)
    mean = events.Scalars("force/b/x/mean_px")[0].value
    np.testing.assert_allclose(mean, float(stats.mean[0, 1]), rtol=1e-6)
    histo = events.Histograms("force/b/x/magnitude_px")[0].histogram_value
    assert histo.num == int(stats.count[0, 1]) and sum(histo.bucket) == histo.num
