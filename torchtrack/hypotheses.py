"""Several hypotheses per session, as rows of the filter's batch.

A session tracked with ``[hypotheses] count = K`` occupies K rows of the batch; its frames are
decoded once and its image evidence extracted once for all K (they share an image source of the
:class:`~torchtrack.tracker.Tracker`). Every frame, each row's weight is multiplied by the
likelihood of its state under the frame's silhouettes, ``exp(-score / temperature)`` with the
score of :class:`~torchtrack.search.SilhouetteScorer`; rows whose joints all agree within
``merge_rad`` merge (their weights add, the lower-weight row is freed), rows whose weight falls
below ``prune_weight`` are freed, and every free row is given a new hypothesis: an alternative of
the pose search where one is at hand, else the best row with the joints of its weakly observed
parts drawn anew around it. The best row of each session is the session's estimate.

The functions here are pure: they take weights and states as tensors and return new ones.
"""

from __future__ import annotations

import torch

__all__ = ["reweight", "merge_and_prune", "best_rows", "normalise"]


def normalise(log_w: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """Log weights ``log_w: (B,)`` normalised to sum to one within each ``group: (B,)`` (session)."""
    out = log_w.clone()
    for g in torch.unique(group):
        sel = group == g
        out[sel] = log_w[sel] - torch.logsumexp(log_w[sel], 0)
    return out


def reweight(log_w: torch.Tensor, score: torch.Tensor, group: torch.Tensor, temperature: float) -> torch.Tensor:
    """Multiply every row's weight by ``exp(-score / temperature)`` and normalise per group.

    Args:
        log_w: (B,) log weights.
        score: (B,) silhouette scores (lower is better); NaN leaves a row's weight as it is.
        group: (B,) session of each row.
        temperature: the score difference that divides a weight by e.
    """
    s = torch.where(torch.isnan(score), torch.zeros_like(score), score)
    return normalise(log_w - s.to(log_w) / temperature, group)


def merge_and_prune(q: torch.Tensor, log_w: torch.Tensor, group: torch.Tensor, *, merge_rad: float,
                    prune_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge coinciding hypotheses and drop the improbable ones.

    Rows of one group whose joints all differ by less than ``merge_rad`` merge into the one of
    higher weight (ties: the lower row index), which takes their summed weight. Then every row
    whose normalised weight is below ``prune_weight`` is dropped, except the best of its group.

    Args:
        q: (B, D) joint values.
        log_w: (B,) log weights, normalised per group.
        group: (B,) session of each row.
        merge_rad: largest joint difference of coinciding hypotheses, rad.
        prune_weight: smallest weight kept.

    Returns:
        keep (B,) bool (False: the row is free for a new hypothesis) and the new log weights (B,)
        (-inf for the rows dropped).
    """
    B = q.shape[0]
    w = log_w.exp()
    keep = torch.ones(B, dtype=torch.bool)
    order = sorted(range(B), key=lambda i: (-float(w[i]), i))
    w = w.clone()
    for a_pos, a in enumerate(order):
        if not keep[a]:
            continue
        for b in order[a_pos + 1:]:
            if keep[b] and int(group[b]) == int(group[a]) and float((q[a] - q[b]).abs().max()) < merge_rad:
                w[a] += w[b]
                w[b] = 0.0
                keep[b] = False
    for g in torch.unique(group):
        rows = torch.nonzero(group == g).flatten()
        best = rows[torch.argmax(w[rows])]
        low = (w[rows] < prune_weight) & (rows != best)
        keep[rows[low]] = False
        w[rows[low]] = 0.0
    new = torch.where(keep, torch.log(w.clamp_min(1e-300)), torch.full_like(w, float("-inf")))
    return keep, normalise(new, group)


def best_rows(log_w: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """(S,) the row of highest weight of every group 0..S-1 (ties: the lowest row)."""
    S = int(group.max()) + 1
    out = torch.zeros(S, dtype=torch.long)
    for g in range(S):
        rows = torch.nonzero(group == g).flatten()
        out[g] = rows[torch.argmax(log_w[rows])]
    return out
