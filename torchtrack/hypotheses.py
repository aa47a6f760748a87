"""Several hypotheses per session, as rows of the filter's batch.

A session tracked with ``[hypotheses] count = K`` occupies K rows of the batch; its frames are
decoded once and its image evidence extracted once for all K (they share an image source of the
:class:`~torchtrack.tracker.Tracker`). Every frame, each row's weight is multiplied by the
likelihood of its state under the frame's silhouettes, ``exp(-score / temperature)`` with the
score of :class:`~torchtrack.search.SilhouetteScorer`; rows whose joints all agree within
``merge_rad`` merge (their weights add, the lower-weight row is freed), rows whose weight falls
below ``prune_weight`` are freed, and every free row is given a new hypothesis: an alternative of
the pose search where one is at hand, else the best row with the joints of its weakly observed
parts drawn anew around it. The best row of each session is the session's estimate. Rows that
copy another bit for bit (:func:`distinct_rows`) are computed once by the tracker's loop, so a
shadow hypothesis costs nothing and K equal hypotheses give the result of one.

The functions here are pure: they take weights and states as tensors and return new ones.
"""

from __future__ import annotations

import torch

__all__ = ["reweight", "merge_and_prune", "best_rows", "normalise", "distinct_rows"]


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


def distinct_rows(state, track, settle: torch.Tensor | None, group: torch.Tensor):
    """The rows of a batch of hypotheses that the next frame must compute: those that differ from
    every earlier row of their group.

    Rows of one group (one session, one config, one image source) whose filter state (``state.u``,
    ``state.P``), memory (``track.selected`` and the masks of ``track.appearance``) and ``settle``
    flag are equal bit for bit evolve alike, so each is computed once and its copies take the result:
    a shadow hypothesis (a copy of the best row at weight 0) or K equal ones cost one row.

    Args:
        state: the filter's :class:`~torchtrack.filter.EKFState` (B rows).
        track: the :class:`~torchtrack.tracker.TrackState` the last frame handed on.
        settle: (B,) bool or None, the rows whose start update is repeated.
        group: (B,) session of each row.

    Returns:
        ``(rows, copies)``: the distinct rows in order and, for every row, the position in ``rows`` of
        the row it equals; ``(None, None)`` when every row is distinct.
    """
    u, P = state.u.detach().cpu(), state.P.detach().cpu()
    # the memory beside the state: the cameras selected, and the masks the appearance kept from its prediction
    app = track.appearance
    memory = [m.cpu() for m in (track.selected, None if app is None else app.visible,
                                 None if app is None else app.contour) if m is not None]
    B = u.shape[0]
    first: dict[tuple, list[int]] = {}
    rows: list[int] = []
    copies = torch.empty(B, dtype=torch.long)
    for b in range(B):
        key = (int(group[b]), u[b].numpy().tobytes(), None if settle is None else bool(settle[b]))
        for i in first.get(key, []):
            r = rows[i]
            if torch.equal(P[r], P[b]) and all(torch.equal(m[r], m[b]) for m in memory):
                copies[b] = i
                break
        else:
            first.setdefault(key, []).append(len(rows))
            copies[b] = len(rows)
            rows.append(b)
    if len(rows) == B:
        return None, None
    return rows, copies
