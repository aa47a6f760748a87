"""Recovery between StateUpdate and the next Predict: lost parts searched again, and the bookkeeping
of several hypotheses per session.

:func:`reacquire` searches a lost part and the parts below it in the frame's images
(:func:`~torchtrack.search.reacquire_part`) and resumes tracking it from what it found;
:class:`LossMemory` is what it remembers between frames, held by the loop and passed on.
:func:`manage_hypotheses` weighs, merges, prunes and renews the hypotheses of every session
(:mod:`torchtrack.hypotheses`). Both take the :class:`~torchtrack.tracker.Tracker` for its model,
rig, images and settings, and return the new state as a value.
"""

from __future__ import annotations

import math

import torch

from torchtrack.filter import EKFState

__all__ = ["FrameViews", "LossMemory", "reacquire", "explain", "manage_hypotheses"]


class FrameViews:
    """The search's scorers of one frame's images, built on first use and shared by the recovery steps
    of that frame: per source, the silhouette scorer of the tracker's grid (``[search] max_cells``,
    finer where the model's parts are thin in the images: :func:`~torchtrack.search.search_cells`),
    with the scorer of half the cells, which checks what the model leaves unexplained, and the visual
    hull where at least three cameras see a silhouette."""

    def __init__(self, tracker, images) -> None:
        self.tracker, self.images = tracker, images
        self._coarse: dict[int, object] = {}
        self._scorer: dict[int, object] = {}
        self._hull: dict[int, object] = {}

    def _root(self, source: int) -> torch.Tensor:
        t = self.tracker
        if t.root.dim() == 2:
            return t.root
        return t.root[t.sources.index(source)]

    def coarse(self, source: int):
        """The :class:`~torchtrack.search.SilhouetteScorer` of half the cells of ``source``'s frame."""
        from torchtrack.search import SilhouetteScorer

        if source not in self._coarse:
            t, S = self.tracker, self.tracker.search_settings
            self._coarse[source] = SilhouetteScorer(
                t.model, t.cameras, self._root(source), t.frame_silhouettes(self.images, source),
                max_cells=max(8, S.max_cells // 2), seed=S.seed, coarse=False)
        return self._coarse[source]

    def scorer(self, source: int):
        """The :class:`~torchtrack.search.SilhouetteScorer` of ``source``'s frame."""
        from torchtrack.search import SilhouetteScorer

        if source not in self._scorer:
            t, S = self.tracker, self.tracker.search_settings
            self._scorer[source] = SilhouetteScorer(
                t.model, t.cameras, self._root(source), t.frame_silhouettes(self.images, source),
                max_cells=S.max_cells, seed=S.seed, coarse=self.coarse(source))
        return self._scorer[source]

    def hull(self, source: int):
        """The :class:`~torchtrack.search.HullScorer` of ``source``'s frame, or None (fewer than three
        views, or a hull too small to score)."""
        from torchtrack.search import frame_hull

        if source not in self._hull:
            t = self.tracker
            self._hull[source] = frame_hull(t.model, t.cameras, self._root(source),
                                            t.frame_silhouettes(self.images, source), t.search_settings,
                                            int(self.scorer(source).has_view.sum()))
        return self._hull[source]


class LossMemory:
    """What :func:`reacquire` remembers between frames, per (element, part): the frame a part
    was lost at, the frame a failed search is tried again at, and the frame it was last re-acquired
    at. The loop holds it and passes it on."""

    def __init__(self) -> None:
        self._since: dict[tuple[int, int], int] = {}
        self._retry: dict[tuple[int, int], int] = {}
        self._found_at: dict[tuple[int, int], int] = {}
        self._tries: dict[tuple[int, int], int] = {}

    def lost(self, b: int, p: int, k: int) -> bool:
        """Note that part ``p`` of element ``b`` is lost at frame ``k``; True when it was not lost before."""
        if (b, p) in self._since:
            return False
        self._since[(b, p)] = k
        return True

    def lost_parts(self, b: int) -> list[int]:
        return [p for (e, p) in self._since if e == b]

    def due(self, b: int, p: int, k: int) -> bool:
        """Whether a search for the part is due at frame ``k``."""
        return self._retry.get((b, p), k) <= k

    def failed(self, b: int, p: int, retry_at: int) -> None:
        self._retry[(b, p)] = retry_at

    def held(self, b: int, p: int, k: int) -> bool:
        """Note a re-acquisition of the part at frame ``k``; False when it was re-acquired at frame
        ``k - 1`` as well (lost again at once: the frame still counts as lost)."""
        last = self._found_at.get((b, p))
        self._found_at[(b, p)] = k
        return last != k - 1

    def failed_again(self, b: int, p: int) -> int:
        """Count one more failure in a row of the search for part ``p`` (-1: the element's unexplained
        silhouette); returns the count."""
        n = self._tries.get((b, p), 0) + 1
        self._tries[(b, p)] = n
        return n

    def explained(self, b: int) -> None:
        """The element's silhouettes are explained again: forget its failed searches for them."""
        self._tries.pop((b, -1), None)
        self._retry.pop((b, -1), None)

    def found(self, b: int, p: int) -> int:
        """Forget the part's loss; returns the frame it was lost at."""
        self._retry.pop((b, p), None)
        self._tries.pop((b, p), None)
        return self._since.pop((b, p), -1)


#: A lost part's search that keeps failing is retried after ``retry_frames`` times 1, 2, then 4 frames.
MAX_BACKOFF_DOUBLINGS = 2


def reacquire(tracker, state: EKFState, P_start: torch.Tensor, status: list[str], support: torch.Tensor,
              views: FrameViews, notes, k: int, memory: LossMemory, rows=None):
    """Search the lost parts of every lost element again in the frame's images
    (:func:`~torchtrack.search.reacquire_part`) and resume tracking them.

    A part is lost when its support (:meth:`Tracker.silhouette_support`) is below ``lost_support``; the
    search starts from the topmost lost part of each limb and keeps the root part's state. A part is
    found when its support at the found pose is at least ``[search] fit_support``; the joints the
    search changed (those of the lost part's subtree, or of a part above it where the search from
    there fit better) then take the found values, zero velocity, the start variance of the velocity and
    ``[search] start_q_std`` for the joints; an element all of whose lost parts were found is
    tracked again at this frame, unless a part was also re-acquired at the frame before (it was lost
    again at once: the frame still counts as lost).
    A failed search is tried again ``[search] retry_frames`` later, then after twice and four times
    that when it keeps failing (:data:`MAX_BACKOFF_DOUBLINGS`). Only the elements ``rows`` are
    searched (default all): with hypotheses, the best of each session; a lost hypothesis beside it
    loses its weight instead.

    Returns:
        the new state and, per element, the events of this frame (``lost``, ``reacquired`` or
        ``search failed``, with the part, the search score and the part's new support).
    """
    from torchtrack.search import limb_dofs, part_tree, reacquire_part

    S = tracker.search_settings
    D = tracker.model.n_dof
    parent, _ = part_tree(tracker.model)
    names = tracker.model.part_names
    u, P = state.u.clone(), state.P.clone()
    events: list[list[dict]] = [[] for _ in status]
    for b in range(len(status)) if rows is None else sorted({int(r) for r in rows}):
        st = status[b]
        lost = [p for p in range(len(names)) if bool(support[b, p] < tracker.lost_support[b])]
        for p in [x for x in memory.lost_parts(b) if x not in lost]:
            memory.found(b, p)  # back inside the silhouettes by itself
        if st != "lost" or not lost:
            continue
        remaining = []
        for p in [x for x in lost if parent[x] not in lost]:
            if memory.lost(b, p, k):
                events[b].append({"frame": k, "part": names[p], "event": "lost",
                                  "support": round(float(support[b, p]), 4)})
            if not memory.due(b, p, k):
                remaining.append(p)
                continue
            scorer = views.scorer(tracker.sources[b])
            if not bool(scorer.has_view.any()):
                remaining.append(p)
                continue
            res = reacquire_part(scorer, S, u[b, D:], p, hull=views.hull(tracker.sources[b]))
            found = float(scorer.support(res.q[None].to(u))[0, p])
            event = {"frame": k, "part": names[p], "score": round(res.score, 5), "support": round(found, 4)}
            if found >= S.fit_support:
                _resume(u, P, P_start, b, limb_dofs(tracker.model, res.part)[1], res.q, S.start_q_std)
                held = memory.held(b, p, k)
                event.update(event="reacquired", frames_lost=k - memory.found(b, p))
                notes[b].append(f"{names[p]}: re-acquired by search (support {100 * found:.0f}%)")
                if not held:  # found on the last frame too and lost again since: it does not hold yet
                    notes[b].append(f"{names[p]}: lost again one frame after its re-acquisition")
                    remaining.append(p)
            else:
                event.update(event="search failed")
                # retried after retry_frames, then twice and four times that: a part that stays hidden (or
                # that the model cannot fit) costs a search every few frames, not every frame
                tries = memory.failed_again(b, p)
                memory.failed(b, p, k + S.retry_frames * 2 ** min(tries - 1, MAX_BACKOFF_DOUBLINGS))
                remaining.append(p)
            events[b].append(event)
        if not remaining and not any("update refused" in n for n in notes[b]):
            status[b] = "tracked"
    return EKFState(u, P), events


def _resume(u: torch.Tensor, P: torch.Tensor, P_start: torch.Tensor, b: int, dofs: list[int], q: torch.Tensor,
            q_std: float) -> None:
    """Resume tracking the joints ``dofs`` of element ``b`` from a searched pose ``q`` (D,), in place: the
    found angles with variance ``q_std**2``, zero velocity (a part found again moves at an unknown
    rate) with its start variance, and no correlation with the other joints."""
    D = P_start.shape[-1] // 2
    dofs = torch.tensor(dofs, dtype=torch.long, device=u.device)
    u[b, D + dofs] = q.to(u)[dofs]
    u[b, dofs] = 0.0
    idx = torch.cat([dofs, D + dofs])
    P[b, idx, :] = 0.0
    P[b, :, idx] = 0.0
    P[b, dofs, dofs] = P_start[b, dofs, dofs]
    P[b, D + dofs, D + dofs] = q_std**2


def _excess(frac: torch.Tensor) -> float:
    """The unexplained fraction of a pose that counts: the second largest over the cameras that see a
    silhouette (the largest where only one does), so that one camera's bad mask alone does not count."""
    f = frac[~torch.isnan(frac)].sort(descending=True).values
    return float(f[min(1, len(f) - 1)]) if len(f) else 0.0


def _explain_limbs(views: FrameViews, src: int, S, q: torch.Tensor, limbs: list[int], before: float, like):
    """Search the limbs one by one, greedily: each round searches every limb not yet moved from the
    pose so far and keeps the one that fits best, until the silhouettes are explained or no search
    fits better (two limbs can both be wrong, and one alone then explains little).

    Returns:
        the score of ``q``, the best found as (limbs moved, score, pose) or None, and its unexplained
        fraction (:func:`_excess`).
    """
    from torchtrack.search import reacquire_part

    scorer, hull = views.scorer(src), views.hull(src)
    score = float(scorer.score(q[None].to(like))[0])
    best, after, moved, q_cur, s_cur = None, before, [], q, score
    while len(moved) < len(limbs):
        round_best = None
        for p in [x for x in limbs if x not in moved]:
            res = reacquire_part(scorer, S, q_cur, p, hull=hull)
            s_new = float(scorer.score(res.q[None].to(like))[0])
            if round_best is None or s_new < round_best[1]:
                round_best = (p, s_new, res.q)
        if round_best is None or round_best[1] >= s_cur:
            break
        moved.append(round_best[0])
        q_cur, s_cur = round_best[2], round_best[1]
        best = (list(moved), s_cur, q_cur)
        after = _excess(scorer.coarse.unexplained(q_cur[None].to(like))[0])
        if after <= S.unexplained:
            break
    return score, best, after


def explain(tracker, state: EKFState, P_start: torch.Tensor, status: list[str], views: FrameViews, notes, k: int,
            memory: LossMemory, rows=None):
    """Search the limbs of every tracked element whose model leaves part of the silhouettes unexplained.

    A limb tracked in a wrong place that still lies inside the observed silhouettes (an arm
    before the torso, where the true arm is beside it) keeps its support, so :func:`reacquire`
    never sees it; the true arm's pixels are left uncovered instead. When more than ``[search]
    unexplained`` of the silhouette is uncovered (:meth:`SilhouetteScorer.unexplained` on the grid of
    half the cells, in the second worst camera), every limb (a child part of a root part, with its subtree) is searched
    again with the rest of the pose kept (:func:`~torchtrack.search.reacquire_part`), greedily, one
    limb after another while each fits better (two limbs may both be wrong), and the pose found is
    taken when it explains the silhouettes.
    Otherwise the search is tried again after ``[search] retry_frames`` times ``2^(n - 1)`` frames, ``n``
    the failures in a row, and the element keeps its status: the check triggers a search and is no verdict, since
    a silhouette may hold more than the subject (a shadow, a chair).

    Only the elements ``rows`` are checked (default all): with hypotheses, the best of each session,
    since the others differ from it on purpose.

    Returns:
        the new state and, per element, the events of this frame (``reacquired`` or ``search failed``,
        with ``reason`` ``"unexplained silhouette"``, the limb, the score and the unexplained fraction).
    """
    from torchtrack.search import limb_dofs, limb_roots

    S = tracker.search_settings
    events: list[list[dict]] = [[] for _ in status]
    if S.unexplained >= 1.0:
        return state, events
    D = tracker.model.n_dof
    names = tracker.model.part_names
    limbs = limb_roots(tracker.model)
    u, P = state.u.clone(), state.P.clone()
    done: dict[tuple, tuple] = {}  # rows of one source at one pose (a hypothesis' shadows) are checked once
    rows = range(len(status)) if rows is None else sorted({int(r) for r in rows})
    for b in rows:
        if status[b] != "tracked" or not memory.due(b, -1, k):
            continue
        src = tracker.sources[b]
        q = u[b, D:].detach().cpu().double()
        key = (src, q.numpy().tobytes())
        if key not in done:
            before = _excess(views.coarse(src).unexplained(q[None].to(u))[0])
            score, best, after = None, None, before
            if before > S.unexplained:
                score, best, after = _explain_limbs(views, src, S, q, limbs, before, u)
            done[key] = (before, score, best, after)
        before, score, best, after = done[key]
        if before <= S.unexplained:
            memory.explained(b)
            continue
        event = {"frame": k, "reason": "unexplained silhouette", "unexplained": round(before, 4)}
        if best is not None and after <= S.unexplained:
            found, s_new, q_new = best
            dofs = sorted({j for p in found for j in limb_dofs(tracker.model, p)[1]})  # limbs' roots
            _resume(u, P, P_start, b, dofs, q_new, S.start_q_std)
            memory.explained(b)
            part = ", ".join(names[p] for p in found)
            event.update(part=part, event="reacquired", score=round(s_new, 5), unexplained_after=round(after, 4))
            notes[b].append(f"{part}: searched again, {100 * before:.0f}% of the silhouette was unexplained")
            if not all([memory.held(b, p, k) for p in found]):  # every limb noted
                status[b] = "lost"
                notes[b].append(f"{part}: searched again one frame after the last search")
        else:  # the check triggers a search, it is no verdict: a silhouette may hold more than the subject
            tries = memory.failed_again(b, -1)  # doubling back-off: a silhouette with more than the subject in
            memory.failed(b, -1, k + S.retry_frames * 2 ** min(tries - 1, 20))  # it is searched rarely
            event.update(part=", ".join(names[p] for p in best[0]) if best is not None else "", event="search failed",
                         score=round(score, 5))
            notes[b].append(f"{100 * before:.0f}% of the silhouette unexplained; no limb's search explains it")
        events[b].append(event)
    return EKFState(u, P), events


def manage_hypotheses(tracker, state: EKFState, log_w: torch.Tensor, group: torch.Tensor, P_start: torch.Tensor,
                      support: torch.Tensor, views: FrameViews, k: int):
    """Weigh every hypothesis by its silhouette score, merge and prune, and renew the free rows.

    A free row becomes a new hypothesis when the best row of its group has a weakly observed
    part (its silhouette support below ``[search] fit_support``): the best row with the joints of
    that part's limb drawn anew around it (``[hypotheses] spawn_std``, within the joint limits),
    its covariance widened by as much, at the weight ``prune_weight``; otherwise it shadows the
    best row at weight 0 (and is merged back into it on the next frame).

    Returns:
        the new state, the log weights (B,), the best row of every group (S,), and (B,) the row each row
        continues: itself, or for a renewed row the best row of its group, whose memory it takes
        (:meth:`~torchtrack.tracker.TrackState.take_rows`).
    """
    from torchtrack.hypotheses import best_rows, distinct_rows, merge_and_prune, normalise, reweight
    from torchtrack.search import limb_dofs, part_tree
    from torchtrack.tracker import TrackState

    H, S = tracker.config.hypotheses, tracker.search_settings
    B, D = state.u.shape[0], tracker.model.n_dof
    score = torch.full((B,), float("nan"), dtype=torch.float64)
    distinct, copies = distinct_rows(state, TrackState(), None, group)  # a copy's score is its original's
    if distinct is None:
        distinct, copies = list(range(B)), torch.arange(B)
    for src in sorted(set(tracker.sources)):
        rows = [b for b in distinct if tracker.sources[b] == src]
        scorer = views.scorer(src)
        if rows and bool(scorer.has_view.any()):
            score[rows] = scorer.score(state.q[rows]).to(score)
    score = score[torch.tensor(distinct)[copies]]
    log_w = reweight(log_w, score, group, H.temperature)
    keep, log_w = merge_and_prune(state.q.detach().cpu(), log_w, group, merge_rad=H.merge_rad,
                                  prune_weight=H.prune_weight)
    best = best_rows(log_w, group)
    u, P = state.u.clone(), state.P.clone()
    continues = torch.arange(B)
    parent, _ = part_tree(tracker.model)
    gen = torch.Generator().manual_seed(S.seed + k)
    for g in range(len(best)):
        b = int(best[g])
        weak = [p for p in range(len(parent)) if bool(support[b, p] < S.fit_support)]
        dofs = sorted({j for p in weak for j in limb_dofs(tracker.model, p)[1]})
        for r in torch.nonzero((group == g) & ~keep).flatten().tolist():
            u[r], P[r] = state.u[b], state.P[b]
            continues[r] = b
            if not dofs:
                continue  # a shadow of the best row, weight 0
            idx = torch.tensor(dofs, dtype=torch.long)
            step = torch.randn(len(dofs), generator=gen, dtype=torch.float64) * H.spawn_std
            q = state.q[b].clone()
            q[idx] += step.to(q)
            u[r, D:] = tracker.model.clamp(q)
            P[r, D + idx, D + idx] = P[r, D + idx, D + idx] + H.spawn_std**2
            log_w[r] = math.log(max(H.prune_weight, 1e-300))
    return EKFState(u, P), normalise(log_w, group), best, continues
