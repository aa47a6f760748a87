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

__all__ = ["LossMemory", "reacquire", "manage_hypotheses"]


class LossMemory:
    """What :func:`reacquire` remembers between frames, per (element, part): the frame a part
    was lost at, the frame a failed search is tried again at, and the frame it was last re-acquired
    at. The loop holds it and passes it on."""

    def __init__(self) -> None:
        self._since: dict[tuple[int, int], int] = {}
        self._retry: dict[tuple[int, int], int] = {}
        self._found_at: dict[tuple[int, int], int] = {}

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

    def found(self, b: int, p: int) -> int:
        """Forget the part's loss; returns the frame it was lost at."""
        self._retry.pop((b, p), None)
        return self._since.pop((b, p), -1)


def reacquire(tracker, state: EKFState, P_start: torch.Tensor, status: list[str], support: torch.Tensor, images,
              notes, k: int, memory: LossMemory):
    """Search the lost parts of every lost element again in the frame's images
    (:func:`~torchtrack.search.reacquire_part`) and resume tracking them.

    A part is lost when its support (:meth:`Tracker.silhouette_support`) is below ``lost_support``; the
    search starts from the topmost lost part of each limb and keeps its parent chain. A part is
    found when its support at the found pose is at least ``[search] fit_support``; its joints (and
    those below it) then take the found values, zero velocity, the start variance of the velocity and
    ``[search] start_q_std`` for the joints; an element all of whose lost parts were found is
    tracked again at this frame, unless a part was also re-acquired at the frame before (it was lost
    again at once: the frame still counts as lost).
    A failed search is tried again ``[search] retry_frames`` later.

    Returns:
        the new state and, per element, the events of this frame (``lost``, ``reacquired`` or
        ``search failed``, with the part, the search score and the part's new support).
    """
    from torchtrack.search import frame_scorers, limb_dofs, part_tree, reacquire_part

    S = tracker.config.search
    D = tracker.model.n_dof
    parent, _ = part_tree(tracker.model)
    names = tracker.model.part_names
    u, P = state.u.clone(), state.P.clone()
    events: list[list[dict]] = [[] for _ in status]
    scorers: dict[int, tuple] = {}
    for b, st in enumerate(status):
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
            s = tracker.sources[b]
            if s not in scorers:
                root = tracker.root if tracker.root.dim() == 2 else tracker.root[b]
                sils = tracker.frame_silhouettes(images, s)
                scorers[s] = frame_scorers(tracker.model, tracker.cameras, root, sils, S)
            scorer, hull = scorers[s]
            if not bool(scorer.has_view.any()):
                remaining.append(p)
                continue
            res = reacquire_part(scorer, S, u[b, D:], p, hull=hull)
            found = float(scorer.support(res.q[None].to(u))[0, p])
            event = {"frame": k, "part": names[p], "score": round(res.score, 5), "support": round(found, 4)}
            if found >= S.fit_support:
                dofs = torch.tensor(limb_dofs(tracker.model, p)[1], dtype=torch.long, device=u.device)
                u[b, D + dofs] = res.q.to(u)[dofs]
                u[b, dofs] = 0.0  # the velocity of a part found again is unknown
                idx = torch.cat([dofs, D + dofs])
                P[b, idx, :] = 0.0
                P[b, :, idx] = 0.0
                P[b, dofs, dofs] = P_start[b, dofs, dofs]  # the velocity's start variance
                P[b, D + dofs, D + dofs] = S.start_q_std**2
                held = memory.held(b, p, k)
                event.update(event="reacquired", frames_lost=k - memory.found(b, p))
                notes[b].append(f"{names[p]}: re-acquired by search (support {100 * found:.0f}%)")
                if not held:  # found on the last frame too and lost again since: it does not hold yet
                    notes[b].append(f"{names[p]}: lost again one frame after its re-acquisition")
                    remaining.append(p)
            else:
                event.update(event="search failed")
                memory.failed(b, p, k + S.retry_frames)
                remaining.append(p)
            events[b].append(event)
        if not remaining and not any("update refused" in n for n in notes[b]):
            status[b] = "tracked"
    return EKFState(u, P), events


def manage_hypotheses(tracker, state: EKFState, log_w: torch.Tensor, group: torch.Tensor, P_start: torch.Tensor,
                      support: torch.Tensor, images, k: int):
    """Weigh every hypothesis by its silhouette score, merge and prune, and renew the free rows.

    A free row becomes a new hypothesis when the best row of its group has a weakly observed
    part (its silhouette support below ``[search] fit_support``): the best row with the joints of
    that part's limb drawn anew around it (``[hypotheses] spawn_std``, within the joint limits),
    its covariance widened by as much, at the weight ``prune_weight``; otherwise it shadows the
    best row at weight 0 (and is merged back into it on the next frame).

    Returns:
        the new state, the log weights (B,) and the best row of every group (S,).
    """
    from torchtrack.hypotheses import best_rows, merge_and_prune, normalise, reweight
    from torchtrack.search import SilhouetteScorer, limb_dofs, part_tree

    H, S = tracker.config.hypotheses, tracker.config.search
    B, D = state.u.shape[0], tracker.model.n_dof
    score = torch.full((B,), float("nan"), dtype=torch.float64)
    for src in sorted(set(tracker.sources)):
        rows = [b for b in range(B) if tracker.sources[b] == src]
        root = tracker.root if tracker.root.dim() == 2 else tracker.root[rows[0]]
        scorer = SilhouetteScorer(tracker.model, tracker.cameras, root, tracker.frame_silhouettes(images, src),
                                  max_cells=S.max_cells, seed=S.seed, coarse=False)
        if bool(scorer.has_view.any()):
            score[rows] = scorer.score(state.q[rows])
    log_w = reweight(log_w, score, group, H.temperature)
    keep, log_w = merge_and_prune(state.q.detach().cpu(), log_w, group, merge_rad=H.merge_rad,
                                  prune_weight=H.prune_weight)
    best = best_rows(log_w, group)
    u, P = state.u.clone(), state.P.clone()
    parent, _ = part_tree(tracker.model)
    gen = torch.Generator().manual_seed(S.seed + k)
    for g in range(len(best)):
        b = int(best[g])
        weak = [p for p in range(len(parent)) if bool(support[b, p] < S.fit_support)]
        dofs = sorted({j for p in weak for j in limb_dofs(tracker.model, p)[1]})
        for r in torch.nonzero((group == g) & ~keep).flatten().tolist():
            u[r], P[r] = state.u[b], state.P[b]
            tracker._copy_row_memory(r, b)
            if not dofs:
                continue  # a shadow of the best row, weight 0
            idx = torch.tensor(dofs, dtype=torch.long)
            step = torch.randn(len(dofs), generator=gen, dtype=torch.float64) * H.spawn_std
            q = state.q[b].clone()
            q[idx] += step.to(q)
            u[r, D:] = tracker.model.clamp(q)
            P[r, D + idx, D + idx] = P[r, D + idx, D + idx] + H.spawn_std**2
            log_w[r] = math.log(max(H.prune_weight, 1e-300))
    return EKFState(u, P), normalise(log_w, group), best
