"""Pose search from the images alone: the initial pose, and the re-acquisition of a lost part.

The tracker's filter needs a start near the truth: its contour matches reach about
``max_distance_px`` and its linearisation holds for a few degrees. This module finds such a
start from nothing but the observed silhouettes, the calibration and the model, the way an
annealed particle search does (Deutscher et al., cited by the paper): many candidate poses
are scored at once, in the batch dimension, by how well the model's silhouette agrees with
the observed one in every camera, and the best are resampled with a shrinking spread.

The search goes down the kinematic tree: the trunk's own joints first (none for a torso fixed
in the world; the free pelvis's six, then the lumbar joints, for the whole body), then every
*limb* (a child part of the trunk with its whole subtree: an arm, a leg, the neck) on its
own, the limbs not yet found hidden so that their pixels cost every candidate alike. A second
pass searches each limb again with all the others drawn, in a narrower range around what the
first found. Joint limits bound every sample. The
:class:`~torchtrack.tracker.Tracker` then refines the result with its own iterated update.

Scoring (:class:`SilhouetteScorer`) works on a coarse cell grid (the longer image side in
``max_cells`` cells). The model's silhouette in a camera is the set of cells hit by dense
surface samples of its parts (a closed surface's projection covers its silhouette), closed by
one 3x3 closing. The score of a pose is, averaged over the cameras that see a silhouette,

    (sum of the model's cells outside the silhouette, each weighted by 1 + its distance to the
     silhouette in cells / 4, + the silhouette's cells the model misses) / silhouette cells,

so 0 is a perfect fit and a part far outside the silhouette is pulled back towards it.

Which rasteriser runs where: the search's scorers (:mod:`torchtrack.search.scorers`) are hard and
without gradient, for many candidates at once; the differentiable soft rasteriser
(:mod:`torchtrack.raster.soft`) runs in :mod:`torchtrack.search.refine`, the optional gradient
refinement of the found pose (``[search] refine_steps``); the tracker's visibility index is the hard
part-box raster (:mod:`torchtrack.raster.part_box`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchtrack.search.refine import refine_pose
from torchtrack.search.scorers import Backdrop, HullScorer, SilhouetteScorer

__all__ = [
    "SilhouetteScorer", "HullScorer", "Backdrop", "SearchResult", "search_pose", "reacquire_part", "part_tree",
    "limb_dofs", "limb_roots", "trunk_parts", "search_cells", "frame_hull", "frame_scorers", "find_start",
    "refine_pose",
]


def _parent_parts(model) -> list[int]:
    """Per part, the index of the nearest ancestor part (-1 for a root part)."""
    link_part = {int(lk): p for p, lk in enumerate(model.part_link.tolist())}
    parent = model.parent_index.tolist()
    out = []
    for lk in model.part_link.tolist():
        a = parent[lk]
        while a >= 0 and a not in link_part:
            a = parent[a]
        out.append(link_part.get(a, -1))
    return out


def part_tree(model) -> tuple[list[int], list[list[int]]]:
    """The parts as a tree: per part its parent part (-1 for a root) and its own joints.

    A part's *own* joints move its link but not its parent part's: a shoulder's three joints
    belong to the upper arm, the elbow to the forearm.

    Returns:
        parent: (P,) parent part index or -1; own: per part the indices into ``q`` of its own joints.
    """
    parent = _parent_parts(model)
    anc = model.ancestry.cpu()
    links = model.part_link.tolist()
    own = []
    for p, lk in enumerate(links):
        moves = anc[:, lk].clone()
        if parent[p] >= 0:
            moves &= ~anc[:, links[parent[p]]]
        own.append(torch.nonzero(moves).flatten().tolist())
    return parent, own


def _ancestors(parent: list[int], p: int) -> list[int]:
    """The parts above part ``p``, nearest first."""
    out = []
    while parent[p] >= 0:
        p = parent[p]
        out.append(p)
    return out


def _subtree(parent: list[int], p: int) -> list[int]:
    out, frontier = [p], [p]
    while frontier:
        frontier = [c for c in range(len(parent)) if parent[c] in frontier]
        out += frontier
    return out


def limb_dofs(model, part: int) -> tuple[list[int], list[int]]:
    """The parts of ``part``'s subtree and their own joints (the joints that move them but not the
    parent part)."""
    parent, own = part_tree(model)
    parts = _subtree(parent, part)
    return parts, sorted({j for p in parts for j in own[p]})


@dataclass(frozen=True)
class SearchResult:
    """The outcome of a pose search.

    Attributes:
        q: (D,) the best pose found.
        score: its score (:class:`SilhouetteScorer`; 0 is a perfect fit).
        alternatives: (A, D) distinct poses that score within the ambiguity ratio of the best (their
            searched joints differ from the best's by more than the ambiguity angle), best first.
        alternative_scores: (A,) their scores.
        evaluations: how many candidate poses were scored.
        part: for a re-acquisition, the part whose subtree's joints the best pose changed (the lost
            part, or a part above it when the search from there fit better); None for a whole pose.
    """

    q: torch.Tensor
    score: float
    alternatives: torch.Tensor
    alternative_scores: torch.Tensor
    evaluations: int
    part: int | None = None

    @property
    def ambiguous(self) -> bool:
        """Whether another, distinct pose fits about as well as the best."""
        return self.alternatives.shape[0] > 0


def _uniform(n: int, lo: torch.Tensor, hi: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """(n, d) scrambled Sobol points in the box [lo, hi]: every region of the joint space gets its
    share of a small population, which independent uniform draws do not promise."""
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
    u = torch.quasirandom.SobolEngine(len(lo), scramble=True, seed=seed).draw(n, dtype=torch.float64)
    return lo + u * (hi - lo)


def _bounds(model, dofs: list[int], q_ref: torch.Tensor):
    lo = model.lower[dofs].detach().cpu().double().clone()
    hi = model.upper[dofs].detach().cpu().double().clone()
    ref = q_ref[dofs].detach().cpu().double()
    span = torch.where(model._dof_rev[dofs].cpu(), torch.full_like(lo, math.pi), torch.full_like(lo, 0.5))
    lo = torch.where(torch.isfinite(lo), lo, ref - span)
    hi = torch.where(torch.isfinite(hi), hi, ref + span)
    return lo, hi


def _anneal(scorer, q_ref, dofs, parts, base, settings, gen, *, seeds=None, spread=None, box=None):
    """Annealed search over the joints ``dofs`` of ``q_ref`` (D,), drawing ``parts`` over ``base``.

    Round 0 scores ``seeds`` ((S, D) full poses, their ``dofs`` taken) and fills the population with
    uniform samples within the joint limits, or, with ``spread``, with Gaussian samples around
    ``q_ref`` of that fraction of each joint's range. Each later round keeps the ``elite`` best and
    resamples around them with a spread narrowed by ``decay``.

    Returns:
        the final population (N, D) as full poses sorted by score, its scores (N,), and the number
        of poses scored.
    """
    lo, hi = _bounds(scorer.model, dofs, q_ref)
    if box is not None:  # narrower bounds of some joints: {joint: (lo, hi)}
        for i, j in enumerate(dofs):
            if j in box:
                lo[i], hi[i] = max(float(lo[i]), box[j][0]), min(float(hi[i]), box[j][1])
    width = hi - lo
    N, E = settings.population * scorer.budget, min(settings.elite, settings.population)
    d = len(dofs)
    if spread is None:
        N = 6 * N  # a broad search's first round (on the coarse grid) covers the joint space densely
        pop = _uniform(N, lo, hi, gen)
    else:
        pop = q_ref[dofs].double() + torch.randn(N, d, generator=gen, dtype=torch.float64) * spread * width
    if seeds is not None and len(seeds):
        seeds = seeds[:, dofs][:N]
        pop[: len(seeds)] = seeds
    pop = torch.maximum(torch.minimum(pop, hi), lo)
    full = q_ref.double().expand(N, -1).clone()
    dtype, device = scorer.model.dtype, scorer.model.device

    def evaluate(x, coarse: bool):
        qq = full[: len(x)].clone()
        qq[:, dofs] = x
        return (scorer.coarse if coarse else scorer).score(qq.to(device=device, dtype=dtype), parts, base)

    # the first round and the first half of the others on the coarse grid, the rest on the fine one
    fine_from = settings.rounds // 2
    scores = evaluate(pop, fine_from > 0)
    evals = N
    N = settings.population * scorer.budget
    s0 = 0.15 if spread is None else spread
    for r in range(settings.rounds):
        if r == fine_from and r > 0:  # rescore the population on the fine grid
            scores = evaluate(pop, False)
            evals += len(pop)
        keep = _niches(pop, scores, width, E, radius=0.1 * settings.decay**r)
        elite, elite_s = pop[keep], scores[keep]
        sigma = s0 * (settings.decay**r) * width
        pick = torch.randint(0, E, (N - E,), generator=gen)
        children = elite[pick] + torch.randn(N - E, d, generator=gen, dtype=torch.float64) * sigma
        children = torch.maximum(torch.minimum(children, hi), lo)
        child_s = evaluate(children, r < fine_from)
        evals += N - E
        pop, scores = torch.cat([elite, children]), torch.cat([elite_s, child_s])
    if fine_from >= settings.rounds:
        scores, evals = evaluate(pop, False), evals + len(pop)
    order = torch.argsort(scores)
    out = full[: len(pop)].clone()
    out[:, dofs] = pop[order]
    return out, scores[order], evals


def _niches(pop: torch.Tensor, scores: torch.Tensor, width: torch.Tensor, k: int, radius: float) -> torch.Tensor:
    """Indices of ``k`` elites, best first, that differ pairwise by more than ``radius`` of a joint's
    range in some joint (filled up with the best of the rest): several basins survive a round, so the
    search does not collapse into the first that looks good."""
    order = torch.argsort(scores)[: 8 * k]  # the elites come from the best few
    x = (pop[order] / width.clamp_min(1e-9)).cpu().numpy()  # a loop of small steps: numpy's are cheaper
    chosen = [0]
    for i in range(1, len(order)):
        if len(chosen) == k:
            break
        if bool((np.abs(x[chosen] - x[i]).max(1) > radius).all()):
            chosen.append(i)
    if len(chosen) < k:
        rest = [i for i in range(len(order)) if i not in set(chosen)]
        chosen += rest[: k - len(chosen)]
    return order[torch.tensor(sorted(chosen))]


def _alternatives(pop, scores, dofs, ratio: float, angle: float):
    """Indices of poses of a sorted population distinct from the best (their ``dofs`` differ by more
    than ``angle``) and from each other, scoring within ``ratio`` of the best."""
    x = pop[:, dofs]
    best_s = float(scores[0])
    keep: list[int] = []
    for i in range(1, len(pop)):
        if float(scores[i]) > ratio * best_s + 1e-9:
            break
        if float((x[i] - x[0]).abs().max()) <= angle:
            continue
        if any(float((x[i] - x[j]).abs().max()) <= angle for j in keep):
            continue
        keep.append(i)
    return keep


def _unobserved(scorer, q, dofs, parts, base, step: float = 0.25, tol: float = 0.05) -> list[int]:
    """The joints of ``dofs`` that barely change the score of ``parts`` drawn at ``q`` (D,) over ``base``:
    moving one by ``step`` of its range either way changes the score by less than ``tol`` of it."""
    lo, hi = _bounds(scorer.model, dofs, q)
    trial = q.expand(2 * len(dofs) + 1, -1).clone()
    for i, j in enumerate(dofs):
        delta = step * float(hi[i] - lo[i])
        trial[1 + 2 * i, j] = min(float(hi[i]), float(q[j]) + delta)
        trial[2 + 2 * i, j] = max(float(lo[i]), float(q[j]) - delta)
    s = scorer.score(trial.to(device=scorer.model.device, dtype=scorer.model.dtype), parts, base)
    change = torch.maximum((s[1::2] - s[0]).abs(), (s[2::2] - s[0]).abs())
    return [j for i, j in enumerate(dofs) if float(change[i]) < tol * max(float(s[0]), 1e-6)]


def _levels(parent: list[int], p: int) -> list[list[int]]:
    """The subtree of part ``p`` level by level: [[p], its children, their children, ...]."""
    out, frontier = [], [p]
    while frontier:
        out.append(frontier)
        frontier = [c for c in range(len(parent)) if parent[c] in frontier]
    return out


def _search_limb(scorer, q, p, parent, own, base, settings, gen, *, spread=None):
    """Search the subtree of part ``p`` over ``base``: one stage per level of the subtree, each over the
    joints of the parts down to that level (the deeper ones hidden), seeded by the previous stage's best
    with the new joints drawn anew. Returns the last stage's population, scores, joints and count."""
    found: list[int] = []
    dofs: list[int] = []
    seeds = q[None].clone()
    evals = 0
    pop = scores = None
    E = min(settings.elite, settings.population)
    for level in _levels(parent, p):
        found_before = list(found)
        found += level
        new = sorted({j for x in level for j in own[x]})
        if not new:
            continue
        if pop is not None:
            # the previous stage's elites, each with fresh draws of the new joints and of the joints
            # that stage could not see (a straight upper arm's twist, which only the forearm shows)
            loose = _unobserved(scorer, pop[0], dofs, found_before, base)
            evals += 2 * len(dofs)
            redraw = sorted(set(new) | set(loose))
            lo, hi = _bounds(scorer.model, redraw, q)
            reps = max(1, (6 * settings.population * scorer.budget - 1) // E)
            seeds = pop[:E].repeat_interleave(reps, 0)
            seeds[:, redraw] = _uniform(len(seeds), lo, hi, gen)
            seeds = torch.cat([pop[:1], seeds])
        dofs = sorted(set(dofs) | set(new))
        pop, scores, n = _anneal(scorer, q, dofs, found, base, settings, gen, seeds=seeds, spread=spread)
        evals += n
    return pop, scores, dofs, evals


def search_pose(scorer: SilhouetteScorer, settings, q_start: torch.Tensor | None = None, *,
                hull: HullScorer | None = None, generator: torch.Generator | None = None) -> SearchResult:
    """Find the whole pose from the silhouettes, down the kinematic tree.

    The broad passes score against ``hull`` where one is given (three views or more see the
    subject in three dimensions), else against the silhouettes; a last, narrow pass polishes every
    limb against the silhouettes at the scorer's full grid.

    Args:
        scorer: the frame's :class:`SilhouetteScorer`.
        settings: :class:`~torchtrack.config.SearchSettings`.
        q_start: (D,) a guess, the first candidate of every stage (default: zeros clamped to the
            joint limits).
        hull: the frame's :class:`HullScorer`, or None.
        generator: random numbers (default: seeded from ``settings.seed``).

    Returns:
        the :class:`SearchResult`.
    """
    model = scorer.model
    gen = generator if generator is not None else torch.Generator().manual_seed(settings.seed)
    D = model.n_dof
    q = torch.zeros(D, dtype=torch.float64) if q_start is None else q_start.detach().cpu().double().clone()
    q = (model.clamp(q.to(model.lower)).detach().cpu().double() * 1e5).round() / 1e5
    parent, own = part_tree(model)
    P = len(parent)
    trunk = trunk_parts(model)
    limbs = limb_roots(model)
    limbs.sort(key=lambda p: -sum(len(scorer.points[x]) for x in _subtree(parent, p)))
    broad = hull if hull is not None else scorer
    evals = 0
    for t in trunk:  # a free-floating root, a bending trunk: their own joints first, every part drawn at the guess
        if own[t]:
            seeds, box = q[None], None
            if parent[t] < 0 and hull is not None:  # a free root: where the hull is, not anywhere in the room
                seeds, box = _root_box(model, q, t, hull)
            pop, _, n = _anneal(broad, q, sorted(own[t]), list(range(P)), None, settings, gen, seeds=seeds, box=box)
            q, evals = pop[0].clone(), evals + n
    found: list[int] = list(trunk)
    for p in limbs:  # first pass: each limb alone, over the parts found so far
        pop, _, dofs, n = _search_limb(broad, q, p, parent, own, Backdrop(q, found), settings, gen)
        if dofs:
            q = pop[0].clone()
        evals += n
        found += _subtree(parent, p)
    rivals: dict[int, torch.Tensor] = {}
    for k in range(settings.passes - 1):  # later passes: each limb again, among all the others
        for p in limbs:
            others = [x for x in range(P) if x not in _subtree(parent, p)]
            pop, s, dofs, n = _search_limb(broad, q, p, parent, own, Backdrop(q, others), settings, gen)
            evals += n
            if dofs:
                q = pop[0].clone()
                if k == settings.passes - 2:  # the last broad pass's distinct runners-up of this limb
                    keep = _alternatives(pop, s, dofs, float("inf"), settings.ambiguity_rad)[:2]
                    rivals[p] = pop[keep][:, dofs]
    score = None
    for p in limbs:  # the polish: each limb near the estimate, against the silhouettes
        others = [x for x in range(P) if x not in _subtree(parent, p)]
        parts, dofs = limb_dofs(model, p)
        if not dofs:
            continue
        pop, s, n = _anneal(scorer, q, dofs, parts, Backdrop(q, others), settings, gen, seeds=q[None], spread=0.03)
        evals += n
        q, score = pop[0].clone(), float(s[0])
    if score is None:
        score = float(scorer.score(q[None].to(model.lower))[0])
    # ambiguity: a runner-up that, with the rest of the pose as found, fits the silhouettes about as well
    alternatives = []
    for p, x in rivals.items():
        dofs = limb_dofs(model, p)[1]
        for row in x:
            a = q.clone()
            a[dofs] = row
            alternatives.append(a)
    A = torch.stack(alternatives) if alternatives else torch.zeros(0, D, dtype=torch.float64)
    S = scorer.score(A.to(model.lower)).double() if len(A) else torch.zeros(0, dtype=torch.float64)
    if len(S) and float(S.min()) < score:
        # a runner-up that, among the limbs found after it, fits better than the polished best: it wins
        i = int(torch.argmin(S))
        A[i], q = q.clone(), A[i].clone()
        S[i], score = score, float(S[i])
    close = S <= settings.ambiguity_ratio * score + 1e-9
    A, S = A[close], S[close]
    order = torch.argsort(S)
    if settings.refine_steps > 0:  # the soft silhouette's gradient: below the hard grid's resolution
        q = refine_pose(model, scorer.cameras, scorer.root, scorer.observed, q.to(model.lower), None,
                        settings.refine_steps)[0].detach().cpu().double()
        score = float(scorer.score(q[None].to(model.lower))[0])
    return SearchResult(q, score, A[order], S[order], evals + len(close))


def reacquire_part(scorer: SilhouetteScorer, settings, q: torch.Tensor, part: int, *,
                   hull: HullScorer | None = None, generator: torch.Generator | None = None) -> SearchResult:
    """Search a lost part and the parts below it again, keeping the rest of the pose.

    The search covers the part's own joints and those of its subtree, with every other part drawn
    at ``q`` (against ``hull`` where one is given, then polished against the silhouettes), and again
    from each part above it up to the limb's first part (a forearm may be lost because its upper arm
    is wrong, which an upper arm hidden inside the torso's silhouettes does not show by its support);
    the pose that fits the silhouettes best wins.

    Args:
        scorer: the frame's :class:`SilhouetteScorer`.
        settings: :class:`~torchtrack.config.SearchSettings`.
        q: (D,) the current estimate.
        part: index into ``model.part_names`` of the lost part.
        hull: the frame's :class:`HullScorer`, or None.
        generator: random numbers (default: seeded from ``settings.seed``).
    """
    model = scorer.model
    gen = generator if generator is not None else torch.Generator().manual_seed(settings.seed)
    parent, own = part_tree(model)
    broad = hull if hull is not None else scorer
    # rounded, so that an estimate that differs by float rounding (a batch of another size) searches alike
    q = (q.detach().cpu().double() * 1e5).round() / 1e5
    evals, p = 0, part
    best_q, best_p, score = q, part, float("inf")
    trunk = set(trunk_parts(model))
    starts = [q]
    if part in trunk and parent[part] < 0 and hull is not None:  # a free root that drifted: also from the hull
        moved = _centred_on(model, q, part, hull)
        if moved is not None:
            starts.append(moved)
    # a trunk part carries the whole body: searched near the estimate (its range would be the room)
    spread = TRUNK_SPREAD if part in trunk else None
    while True:
        parts = _subtree(parent, p)
        others = [x for x in range(len(parent)) if x not in parts]
        # the hull sees where a limb is in depth; the silhouettes, with every other part drawn, see an arm
        # hidden in a ghost of the hull (the volume before the torso that every camera's silhouette allows)
        for broad_scorer, start in ((b, s) for b in dict.fromkeys([broad, scorer]) for s in starts):
            pop, _, dofs, n = _search_limb(broad_scorer, start, p, parent, own, Backdrop(q, others), settings, gen,
                                           spread=spread)
            evals += n
            if not dofs:
                continue
            pop, s, n = _anneal(scorer, pop[0], dofs, parts, Backdrop(q, others), settings, gen,
                                seeds=pop[:1], spread=0.03)
            evals += n
            if float(s[0]) < score:  # scores of one frame's silhouettes compare across levels
                best_q, best_p, score = pop[0].clone(), p, float(s[0])
        if parent[p] < 0 or parent[p] in trunk:
            break  # the limb's first part: its parent is the trunk, whose state is kept
        p = parent[p]
    return SearchResult(best_q, score, torch.zeros(0, model.n_dof, dtype=torch.float64),
                        torch.zeros(0, dtype=torch.float64), evals, part=best_p)


#: Spread of a trunk part's re-acquisition around the estimate, as a fraction of each joint's range
#: (a free root's translation range is the room: 0.05 of 10 m is 0.5 m).
TRUNK_SPREAD = 0.05


def _root_translation(model, q: torch.Tensor, part: int, hull: HullScorer):
    """``part``'s link origin at ``q`` (3,) in the world and the prismatic joints that move it, with their
    (3, J) world axes there (empty when none does)."""
    lk = int(model.part_link[part])
    qq = q.to(device=model.device, dtype=model.dtype)[None]
    x, J = model.point_jacobian(qq, torch.tensor([lk]), torch.zeros(1, 3, dtype=model.dtype, device=model.device),
                                hull.root)
    J = J[0, 0].detach().cpu().double()  # (3, D): the link origin's Jacobian
    pris = [j for j in range(model.n_dof) if not bool(model._dof_rev[j]) and float(J[:, j].abs().sum()) > 0]
    return x[0, 0].detach().cpu().double(), pris, J[:, pris]


def _centred_on(model, q: torch.Tensor, part: int, hull: HullScorer) -> torch.Tensor | None:
    """``q`` (D,) with the root's prismatic joints moved so that ``part``'s link origin is over the middle
    of the box of the hull's largest part (:attr:`HullScorer.body`, its height kept), or None when no
    prismatic joint moves it."""
    x, pris, A = _root_translation(model, q, part, hull)
    if not pris:
        return None
    delta = 0.5 * (hull.body[0] + hull.body[1]) - x
    delta[2] = 0.0
    out = q.clone()
    out[pris] += torch.linalg.lstsq(A, delta[:, None]).solution[:, 0]
    return model.clamp(out.to(model.lower)).detach().cpu().double()


#: Margin of a free root's translation search around the visual hull's box, metres.
ROOT_BOX_MARGIN_M = 0.3


def _root_box(model, q: torch.Tensor, part: int, hull: HullScorer):
    """Seeds (the guess and the guess moved over the hull's middle, (S, D)) and the bounds of the root's
    prismatic joints ``{joint: (lo, hi)}`` that keep ``part`` over the box of the hull's largest part
    (plus a margin)."""
    moved = _centred_on(model, q, part, hull)
    if moved is None:
        return q[None], None
    extent = hull.body[1] - hull.body[0]
    _, pris, A = _root_translation(model, moved, part, hull)
    box = {}
    for i, j in enumerate(pris):
        half = 0.5 * float((A[:, i].abs() * extent).sum()) + ROOT_BOX_MARGIN_M
        box[j] = (float(moved[j]) - half, float(moved[j]) + half)
    return torch.stack([q, moved]), box


def trunk_parts(model) -> list[int]:
    """The parts the limbs hang from, in tree order: the root parts, and below them every part with
    two child parts or more (the full body's pelvis and torso; the upper body's torso)."""
    parent, _ = part_tree(model)
    P = len(parent)
    trunk = [p for p in range(P) if parent[p] < 0]
    for p in trunk:  # grows while it is walked: breadth first
        for c in range(P):
            if parent[c] == p and sum(parent[x] == c for x in range(P)) >= 2:
                trunk.append(c)
    return trunk


def limb_roots(model) -> list[int]:
    """The first part of every limb: the child parts of the trunk (:func:`trunk_parts`) outside it (an
    arm's upper arm, the head's neck, a leg's thigh)."""
    parent, _ = part_tree(model)
    trunk = set(trunk_parts(model))
    return [c for c in range(len(parent)) if parent[c] in trunk and c not in trunk]


def search_cells(model, cameras, settings) -> int:
    """The scoring grid's longer side for ``model`` seen by ``cameras``: ``settings.max_cells``, or more
    (up to four times) so that the thinnest part spans ``settings.cells_per_width`` cells.

    A part's width is its mean diameter, ``2 sqrt(V / (pi L))`` for a mesh of volume ``V`` and length
    ``L`` (its bounding box's longest side); it is seen at the median over the cameras of ``f / depth``
    pixels per metre, the depth from each camera to the point nearest all their optical axes.
    """
    base = int(settings.max_cells)
    if settings.cells_per_width <= 0 or not model.part_names or len(cameras) == 0:
        return base
    widths = []
    for name in model.part_names:
        mesh = model.part_meshes[name]
        length = float(np.max(mesh.extents))
        volume = abs(float(mesh.volume)) if mesh.is_volume else 0.0
        if length > 0 and volume > 0:
            widths.append(2.0 * math.sqrt(volume / (math.pi * length)))
    if not widths:
        return base
    cams = cameras.to(dtype=torch.float64, device="cpu")
    R, t = cams.R, cams.t
    centres = -(R.transpose(1, 2) @ t[:, :, None])[:, :, 0]
    axes = R[:, 2, :]  # each camera's optical axis in the world
    proj = torch.eye(3, dtype=torch.float64) - axes[:, :, None] * axes[:, None, :]
    A, b = proj.sum(0), (proj @ centres[:, :, None]).sum(0)
    if len(cams) < 2 or float(torch.linalg.matrix_rank(A)) < 3:
        return base
    point = torch.linalg.solve(A, b)[:, 0]
    depth = ((point - centres) * axes).sum(-1)
    f = cams.K[:, 0, 0]
    ok = depth > 0
    if not bool(ok.any()):
        return base
    px_per_m = float(torch.median(f[ok] / depth[ok]))
    cell_px = min(widths) * px_per_m / float(settings.cells_per_width)
    longest = max(max(int(w), int(h)) for w, h in cams.sizes.tolist())
    return int(min(4 * base, max(base, math.ceil(longest / max(cell_px, 1e-9)))))


def frame_hull(model, cameras, root, silhouettes, settings, views: int) -> HullScorer | None:
    """The frame's :class:`HullScorer` where at least three of its ``views`` cameras see a silhouette
    and the hull is large enough to score (eight voxels), else None."""
    if views < 3:
        return None
    hull = HullScorer(model, cameras, root, silhouettes, seed=settings.seed)
    return hull if hull.size >= 8 else None


def frame_scorers(model, cameras, root, silhouettes, settings):
    """The scorers of one frame: a :class:`SilhouetteScorer` and :func:`frame_hull`."""
    scorer = SilhouetteScorer(model, cameras, root, silhouettes, max_cells=settings.max_cells, seed=settings.seed)
    return scorer, frame_hull(model, cameras, root, silhouettes, settings, int(scorer.has_view.sum()))


def find_start(model, cameras, root, silhouettes, settings, q_given: torch.Tensor | None = None,
               *, mode: str | None = None) -> tuple[torch.Tensor, dict]:
    """The start pose of a session from its first frame with evidence.

    Args:
        model, cameras, root: the subject model, the rig and the root pose.
        silhouettes: per camera the frame's observed silhouette (H, W) bool, or None.
        settings: :class:`~torchtrack.config.SearchSettings`.
        q_given: (D,) the session's ``[initial]`` pose, or None where the session has none.
        mode: ``"auto"`` (keep ``q_given`` when it fits, else search) or ``"search"`` (default:
            ``settings.init``; ``"given"`` is the caller's: it needs no images).

    Returns:
        q (D,) and a record for ``run.json``: ``source`` (``"given"`` or ``"search"``), the given
        pose's ``support`` per part, and for a search its ``score``, ``evaluations``, ``seconds``,
        whether it is ``ambiguous`` and the ``alternatives`` as joint dicts with their scores.
    """
    import time

    mode = settings.init if mode is None else mode
    scorer = None
    info: dict = {"mode": mode}
    if q_given is not None:
        scorer, hull = frame_scorers(model, cameras, root, silhouettes, settings)
        sup = scorer.support(q_given[None].to(device=model.device, dtype=model.dtype))[0]
        info["given_support"] = {n: (None if v != v else round(float(v), 4)) for n, v in zip(model.part_names, sup)}
        fits = bool(((sup >= settings.fit_support) | torch.isnan(sup)).all())
        if mode == "auto" and fits:
            return q_given, {**info, "source": "given"}
    t0 = time.perf_counter()
    if scorer is None:
        scorer, hull = frame_scorers(model, cameras, root, silhouettes, settings)
    result = search_pose(scorer, settings, q_given, hull=hull)
    names = model.joint_names
    info.update(
        source="search", score=round(result.score, 5), evaluations=result.evaluations,
        seconds=round(time.perf_counter() - t0, 3), hull=hull is not None, ambiguous=result.ambiguous,
        alternatives=[{"score": round(float(s), 5), "q": {n: float(v) for n, v in zip(names, a.tolist())}}
                      for a, s in zip(result.alternatives, result.alternative_scores)],
    )
    return result.q.to(device=model.device, dtype=model.dtype), info
