"""The pose search: scorers against references, the start found from the images alone, and the
re-acquisition of a part that left the images."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.config import TrackerConfig
from torchtrack.evaluate import evaluate
from torchtrack.io import open_session, read_joints_csv
from torchtrack.io.frames import write_png
from torchtrack.pipeline import track_sessions
from torchtrack.search import HullScorer, SilhouetteScorer, search_pose
from torchtrack.synth.generate import synthesize

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})


def _silhouettes(session, k: int) -> list[torch.Tensor]:
    from torchtrack.evidence import BackgroundModel
    from torchtrack.evidence.silhouette import subtract_background

    out = []
    for c in session.cameras.names:
        bg = BackgroundModel.from_images(torch.from_numpy(session.background(c)).float(), k_sigma=4.0, margin=0.02)
        out.append(subtract_background(torch.from_numpy(session.frame(c, k)).float(), bg)[1])
    return out


def _truth(session_dir: Path) -> np.ndarray:
    return read_joints_csv(session_dir / "ground_truth" / "joints.csv").q


@pytest.fixture(scope="module")
def twoarm(tmp_path_factory) -> Path:
    return synthesize("twoarm", tmp_path_factory.mktemp("search") / "twoarm", frames=4, progress=False)


def _remove_initial(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    text = (dst / "session.toml").read_text()
    a, b = text.index("[initial]"), text.index("[synthetic]")
    (dst / "session.toml").write_text(text[:a] + text[b:])
    return dst


def test_scorer_silhouette_matches_ray_casting(twoarm):
    """The scorer's cell silhouette of a pose against rays cast through the cell centres at the mesh."""
    import trimesh

    s = open_session(twoarm)
    model = s.load_model(node_budget=200, dtype=torch.float64)
    root = torch.as_tensor(s.root_pose())
    q = torch.as_tensor(_truth(twoarm)[0])
    scorer = SilhouetteScorer(model, s.cameras, root, _silhouettes(s, 0), max_cells=64, coarse=False)
    mask = scorer.render(q[None], list(range(len(model.part_names))))[0]
    poses = model.link_poses(q[None], root)[0].numpy()
    mesh = trimesh.util.concatenate([
        model.part_meshes[n].copy().apply_transform(poses[int(model.part_link[p])])
        for p, n in enumerate(model.part_names)
    ])
    hits = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    cams = s.cameras.to(dtype=torch.float64)
    for c in range(len(cams)):
        W, H = cams.sizes[c].tolist()
        hc, wc = math.ceil(H * scorer.scale), math.ceil(W * scorer.scale)
        # a cell is covered when any of 3 x 3 rays through it hits the mesh (cell i spans [i, i + 1) / scale)
        v, u, j = torch.meshgrid(torch.arange(hc), torch.arange(wc), torch.arange(9), indexing="ij")
        du, dv = (j % 3 + 0.5) / 3, (j // 3 + 0.5) / 3
        uv = torch.stack([(u + du) / scorer.scale, (v + dv) / scorer.scale], -1).reshape(-1, 2)
        rays = cams.subset([c]).rays(uv[None].double())[0].numpy()
        origin = np.broadcast_to(cams.centres[c].numpy(), rays.shape)
        ref = torch.as_tensor(hits.intersects_any(origin, rays)).reshape(hc, wc, 9).any(-1)
        got = mask[c, :hc, :wc]
        iou = float((got & ref).sum()) / float((got | ref).sum())
        assert iou > 0.85, (c, iou)
    # the truth scores better than a pose with both arms moved
    off = q.clone()
    off[2:] += 0.3
    assert float(scorer.score(q[None])[0]) < float(scorer.score(off[None])[0])


def test_hull_contains_the_model(twoarm):
    """Every volume sample of the posed model lies in (or next to) the visual hull."""
    s = open_session(twoarm)
    model = s.load_model(node_budget=200)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    q = torch.as_tensor(_truth(twoarm)[0], dtype=torch.float32)
    hull = HullScorer(model, s.cameras, root, _silhouettes(s, 0))
    idx = hull._voxels(q[None], list(range(len(model.part_names))))[0]
    inside = torch.cat([hull.hull, torch.zeros(1, dtype=torch.bool)])[idx]
    assert float(inside.float().mean()) > 0.9
    assert float(hull.score(q[None])[0]) < float(hull.score((q + 0.3)[None])[0])


def test_hull_score_matches_a_set_of_voxels(twoarm):
    """The hull score against the obvious reference: every sample's voxel from its world position, each
    voxel counted once through a Python set (each sample off the grid at the full outside cost), the
    base's voxels weighing nothing."""
    s = open_session(twoarm)
    model = s.load_model(node_budget=200)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    hull = HullScorer(model, s.cameras, root, _silhouettes(s, 0))
    g = torch.Generator().manual_seed(3)
    q = torch.as_tensor(_truth(twoarm)[0], dtype=torch.float32) + 0.2 * torch.randn(5, model.n_dof, generator=g)
    q[-1, 2], q[-1, 3] = 3.0, 2.8  # the right arm raised sideways and up, out of the hull's box
    parts = [3, 4]
    nx, ny, nz = hull.shape
    poses = model.link_poses(q, root).double()
    base = torch.zeros(len(hull.hull) + 1, dtype=torch.bool)
    base[torch.nonzero(hull.hull).flatten()[::3]] = True  # a backdrop explaining every third hull voxel
    weight = torch.where(base & torch.cat([hull.hull, torch.zeros(1, dtype=torch.bool)]), 0.0, hull._weight)
    offs = []
    for use_base in (False, True):
        got = hull.score(q, parts, base if use_base else None, chunk=2)
        for n in range(len(q)):
            voxels, off = set(), 0
            for p in parts:
                T = poses[n, int(model.part_link[p])]
                X = hull.points[p].double() @ T[:3, :3].T + T[:3, 3]
                ijk = torch.floor((X - hull.lo) / hull.voxel).long()
                for i, j, k in ijk.tolist():
                    if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                        voxels.add((i * ny + j) * nz + k)
                    else:
                        off += 1
            w = weight if use_base else hull._weight
            offs.append(off)
            total = sum(float(w[v]) for v in voxels) + off * 6.0
            explained = float((base[:-1] & hull.hull).sum()) if use_base else 0.0
            want = (hull.size - explained + total) / hull.size
            assert float(got[n]) == pytest.approx(want, abs=2e-3), (use_base, n)
    assert max(offs) > 20  # the raised arm's samples off the grid were counted


def test_search_from_the_rest_pose_finds_the_arms(twoarm):
    """From nothing but the images the search lands near the true pose, where the rest pose is far."""
    s = open_session(twoarm)
    model = s.load_model(node_budget=400)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    sils = _silhouettes(s, 0)
    truth = torch.as_tensor(_truth(twoarm)[0], dtype=torch.float32)
    scorer = SilhouetteScorer(model, s.cameras, root, sils, max_cells=QUIET.search.max_cells)
    hull = HullScorer(model, s.cameras, root, sils)
    result = search_pose(scorer, QUIET.search, hull=hull)
    tips = [model.link_index("r_fingertip"), model.link_index("l_fingertip")]

    def tip_error_mm(q):
        T = model.link_poses(torch.stack([q.float(), truth]), root)[:, tips, :3, 3]
        return ((T[0] - T[1]).norm(dim=-1) * 1000).max().item()

    assert tip_error_mm(torch.zeros_like(truth)) > 200  # the guess is far
    assert tip_error_mm(result.q) < 40, result
    assert result.score < float(scorer.score(torch.zeros_like(truth)[None])[0])


def test_track_without_initial_searches_the_start(twoarm, tmp_path):
    """No [initial]: the start is searched and settled by the filter, within a few degrees."""
    s = _remove_initial(twoarm, tmp_path / "s")
    out = tmp_path / "out"
    info = track_sessions([s], [out], QUIET)[0]
    assert info["start"]["source"] == "search" and info["start"]["frame"] == 0
    assert info["frame_counts"]["lost"] == 0
    q = read_joints_csv(out / "joints.csv").q
    names = read_joints_csv(out / "joints.csv").names
    arms = [i for i, n in enumerate(names) if n.startswith(("r_", "l_"))]
    err = np.degrees(np.abs(q[:, arms] - _truth(twoarm)[: len(q)][:, arms]))
    assert err.max() < 6.0, err.max(0)
    tip = evaluate(s, out).link("r_fingertip")
    assert tip.max_mm < 10.0, tip


def test_given_start_is_kept_when_it_fits(twoarm, tmp_path):
    out = tmp_path / "out"
    info = track_sessions([twoarm], [out], QUIET)[0]
    assert info["start"]["source"] == "given"
    assert min(v for v in info["start"]["given_support"].values() if v is not None) >= QUIET.search.fit_support
    given = track_sessions([twoarm], [tmp_path / "given"], QUIET.replace(search={"init": "given"}))[0]
    np.testing.assert_array_equal(read_joints_csv(out / "joints.csv").q,
                                  read_joints_csv(tmp_path / "given" / "joints.csv").q)
    assert given["start"] == {"mode": "given", "source": "given", "frame": 0}


def test_empty_first_frame_waits_for_evidence(twoarm, tmp_path):
    s = _remove_initial(twoarm, tmp_path / "s")
    for cam in ("front", "side", "top"):  # nobody in the scene at frame 0
        shutil.copy(s / "background" / f"{cam}.png", s / "frames" / cam / "000000.png")
    out = tmp_path / "out"
    info = track_sessions([s], [out], QUIET)[0]
    assert info["start"]["frame"] == 1 and "waited" in info["start"]
    assert info["frames"][0]["status"] == "predicted"
    assert all(f["status"] == "tracked" for f in info["frames"][1:])


@pytest.mark.slow
def test_an_arm_blanked_for_frames_is_found_again(tmp_path):
    """The right arm's pixels are replaced by the background for four frames while it moves; it is
    found again within three frames of its return."""
    src = synthesize("twoarm", tmp_path / "src", frames=16, size=(320, 240), progress=False)
    s = open_session(src)
    model = s.load_model(node_budget=1500, dtype=torch.float64)
    root = torch.as_tensor(s.root_pose())
    truth = torch.as_tensor(_truth(src))
    arm = torch.isin(model.node_part, torch.tensor([model.part_names.index(n) for n in ("r_upper_arm", "r_forearm")]))
    blank = range(5, 9)
    for k in blank:
        x, _ = model.nodes(truth[k][None], root)
        uv = s.cameras.to(dtype=torch.float64).project(x[0, arm])
        for c, name in enumerate(s.cameras.names):
            img = s.frame(name, k).copy()
            bg = s.background(name)
            H, W = img.shape
            hit = np.zeros((H, W), dtype=bool)
            px = uv[c].round().long().numpy()
            ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
            hit[px[ok, 1], px[ok, 0]] = True
            from scipy import ndimage

            hit = ndimage.binary_dilation(hit, iterations=4)
            img[hit] = bg[hit]
            write_png(src / "frames" / name / f"{k:06d}.png", (np.clip(img, 0, 1) * 255).round().astype(np.uint8))
    out = tmp_path / "out"
    info = track_sessions([src], [out], QUIET)[0]
    back = max(blank) + 1
    events = [e for e in info["losses"] if e["part"].startswith("r_")]
    assert any(e["event"] == "reacquired" and back <= e["frame"] <= back + 3 for e in events), events
    # found again: within three frames of its return the right fingertip is back on the truth
    errors = [evaluate(src, out, frames=np.array([k])).link("r_fingertip").max_mm for k in range(back, back + 4)]
    assert min(errors) < 20.0, (errors, json.dumps(info["frames"], indent=1))


def test_an_arm_hidden_inside_the_silhouettes_is_found(tmp_path):
    """A left arm started twisted before the torso keeps its support in every camera of a ring, but
    leaves the true arm's pixels unexplained: it is searched again at once. With the check off it
    stays wrong."""
    import tomli_w

    from torchtrack._files import read_toml

    src = synthesize("twoarm", tmp_path / "src", frames=4, size=(320, 240), rig="ring4", seed=2, progress=False)
    names = read_joints_csv(src / "ground_truth" / "joints.csv").names
    q = _truth(src)[0].copy()
    q[names.index("l_shoulder_rot")] += math.radians(58)
    q[names.index("l_elbow")] += math.radians(104)
    doc = read_toml(src / "session.toml", ValueError)
    doc["initial"] = {n: float(v) for n, v in zip(names, q)}
    (src / "session.toml").write_text(tomli_w.dumps(doc))
    cfg = QUIET.replace(search={"init": "given"})
    info = track_sessions([src], [tmp_path / "on"], cfg)[0]
    found = [e for e in info["losses"] if e.get("reason") == "unexplained silhouette" and e["event"] == "reacquired"]
    assert found and found[0]["frame"] <= 1 and found[0]["part"] == "l_upper_arm", info["losses"]
    on = evaluate(src, tmp_path / "on", frames=np.arange(2, 4)).link("l_fingertip")
    assert on.max_mm < 15.0, on
    track_sessions([src], [tmp_path / "off"], cfg.replace(search={"unexplained": 1.0}))
    off = evaluate(src, tmp_path / "off", frames=np.arange(2, 4)).link("l_fingertip")
    assert off.max_mm > 100.0, off


def test_soft_refinement_brings_a_pose_a_few_degrees_off_closer(tmp_path):
    """Gradient steps of the soft silhouette move a pose 3 degrees off every joint towards the truth."""
    from torchtrack.search.refine import refine_pose

    src = synthesize("twoarm", tmp_path / "src", frames=2, size=(320, 240), progress=False)
    s = open_session(src)
    model = s.load_model(node_budget=400)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    truth = torch.as_tensor(_truth(src)[0], dtype=torch.float32)
    sign = torch.tensor([(-1.0) ** j for j in range(model.n_dof)])
    start = model.clamp(truth + math.radians(3.0) * sign)
    q, losses = refine_pose(model, s.cameras, root, _silhouettes(s, 0), start, None, 10)
    before = float((start - truth).abs().mean())
    after = float((q - truth).abs().mean())
    assert losses[-1] < losses[0]
    assert after < 0.7 * before, (math.degrees(before), math.degrees(after))
    assert bool(((q >= model.lower) & (q <= model.upper)).all())


def test_search_pose_refines_with_the_soft_silhouette(twoarm):
    """With ``refine_steps`` the found pose moves to lower soft disagreement, and the reported score
    is the hard score of the pose returned."""
    from torchtrack.search.refine import refine_pose

    s = open_session(twoarm)
    model = s.load_model(node_budget=400)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    sils = _silhouettes(s, 0)
    scorer = SilhouetteScorer(model, s.cameras, root, sils, max_cells=QUIET.search.max_cells)
    cheap = QUIET.search.__class__(**{**QUIET.search.__dict__, "population": 24, "rounds": 2, "passes": 1})
    plain = search_pose(scorer, cheap)
    refined = search_pose(scorer, cheap.__class__(**{**cheap.__dict__, "refine_steps": 4}))
    assert not torch.equal(plain.q, refined.q)
    _, before = refine_pose(model, s.cameras, root, sils, plain.q.float(), None, 0)
    _, after = refine_pose(model, s.cameras, root, sils, refined.q.float(), None, 0)
    assert float(after[0]) < float(before[0])
    assert refined.score == pytest.approx(float(scorer.score(refined.q[None].float())[0]))


def test_search_grid_fine_enough_for_the_thinnest_part():
    """``[search] cells_per_width``: the upper body seen as the synthetic rigs frame it keeps ``max_cells``;
    the whole body framed from farther gets a finer grid, on which its thinnest part spans the asked
    cells at the rig's target (the point the cameras look at), and never more than four times."""
    import math

    from torchtrack.assets import full_body_urdf, upper_body_urdf
    from torchtrack.config import SearchSettings
    from torchtrack.model import BodyModel
    from torchtrack.search import search_cells
    from torchtrack.synth.rigs import make_rig

    settings = SearchSettings()
    upper = BodyModel.from_urdf(upper_body_urdf(), node_budget=400)
    assert search_cells(upper, make_rig("orthogonal3", (640, 480)), settings) == settings.max_cells
    full = BodyModel.from_urdf(full_body_urdf(), node_budget=400)
    target = (0.0, 0.0, 0.95)
    cams = make_rig("ring4", (640, 480), target=target, extent=3.6, distance=3.0)
    cells = search_cells(full, cams, settings)
    assert settings.max_cells < cells <= 4 * settings.max_cells
    widths = [2 * math.sqrt(abs(m.volume) / (math.pi * max(m.extents))) for m in full.part_meshes.values()]
    px_per_m = float(cams.K[0, 0, 0]) / 3.0  # every camera 3 m from the target it looks at
    assert min(widths) * px_per_m / (640 / cells) == pytest.approx(settings.cells_per_width, rel=0.02)
    off = SearchSettings(cells_per_width=0.0)
    assert search_cells(full, cams, off) == settings.max_cells
    wide = make_rig("ring4", (640, 480), target=target, extent=5.5, distance=3.0)  # a wide lens: a small body
    assert search_cells(full, wide, settings) == 4 * settings.max_cells


def test_windowed_score_equals_the_whole_grid(monkeypatch):
    """A limb drawn over a backdrop scores the same in the window around its samples as on the whole grid,
    poses off the images' edges included."""
    from torchtrack.assets import full_body_urdf
    from torchtrack.model import BodyModel
    from torchtrack.search import scorers
    from torchtrack.search.scorers import Backdrop, SilhouetteScorer
    from torchtrack.synth.rigs import make_rig

    model = BodyModel.from_urdf(full_body_urdf(), node_budget=400, dtype=torch.float64)
    cams = make_rig("ring4", (320, 240), target=(0.0, 0.0, 0.95), extent=2.6, distance=3.0)
    sils = []
    for c in range(len(cams)):
        s = torch.zeros(240, 320, dtype=torch.bool)
        s[30 + 10 * c: 210, 120 - 5 * c: 200] = True  # any silhouette: the scores are compared, not judged
        sils.append(s)
    scorer = SilhouetteScorer(model, cams, torch.eye(4, dtype=torch.float64), sils, max_cells=200, coarse=False)
    arm = [model.part_names.index(n) for n in ("r_upper_arm", "r_forearm")]
    others = [p for p in range(len(model.part_names)) if p not in arm]
    gen = torch.Generator().manual_seed(0)
    q = torch.zeros(64, model.n_dof, dtype=torch.float64)
    J = list(model.joint_names)
    for n in ("r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow"):
        q[:, J.index(n)] = torch.rand(64, generator=gen, dtype=torch.float64) * 2.5
    q[:8, J.index("pelvis_tx")] = torch.linspace(-1.5, 1.5, 8, dtype=torch.float64)  # some at the edges
    base = Backdrop(torch.zeros(model.n_dof, dtype=torch.float64), others)
    monkeypatch.setattr(scorers, "WINDOW_FROM_CELLS", 10**6)
    dense = scorer.score(q, arm, base)
    monkeypatch.setattr(scorers, "WINDOW_FROM_CELLS", 0)
    window = scorer.score(q, arm, base)
    torch.testing.assert_close(window, dense, rtol=1e-6, atol=1e-6)
    assert float(dense.std()) > 0.01  # the poses differ in score


def test_a_free_root_is_searched_over_the_visual_hull():
    """The free root's start: the guess moved over the middle of the hull's box (its height kept), and
    translation bounds that keep the pelvis over the box; a fixed root has none."""
    from torchtrack.assets import full_body_urdf, upper_body_urdf
    from torchtrack.model import BodyModel
    from torchtrack.search import _centred_on, _root_box
    from torchtrack.synth.rigs import make_rig

    model = BodyModel.from_urdf(full_body_urdf(), node_budget=400, dtype=torch.float64)
    cams = make_rig("ring4", (320, 240), target=(1.0, -0.5, 0.95), extent=2.6, distance=3.0)
    sils = []
    for c in range(len(cams)):  # a box-shaped subject 1 m off the floor origin, seen by every camera ...
        s = torch.zeros(240, 320, dtype=torch.bool)
        # ... and a smaller one, a bystander, 1.5 m away
        for xs, ys, zs in (((0.8, 1.2), (-0.7, -0.3), (0.0, 1.8)), ((-0.6, -0.4), (0.4, 0.6), (0.0, 1.0))):
            X = torch.tensor([[x, y, z] for x in xs for y in ys for z in zs], dtype=torch.float64)
            uv = cams.subset([c]).project(X)[0]
            lo, hi = uv.min(0).values.floor().long().clamp_min(0), uv.max(0).values.ceil().long()
            s[lo[1]:hi[1], lo[0]:hi[0]] = True
        sils.append(s)
    hull = HullScorer(model, cams, torch.eye(4, dtype=torch.float64), sils)
    q = torch.zeros(model.n_dof, dtype=torch.float64)
    moved = _centred_on(model, q, 0, hull)
    middle = 0.5 * (hull.body[0] + hull.body[1])
    ijk = torch.floor((torch.tensor([-0.5, 0.5, 0.5], dtype=torch.float64) - hull.lo) / hull.voxel).long()
    assert bool(hull.hull.reshape(hull.shape)[tuple(ijk)])  # the bystander is in the hull ...
    assert float(hull.body[0][0]) > 0.5  # ... but not in its largest part's box
    pelvis = model.link_poses(moved[None])[0, model.link_index("pelvis"), :3, 3]
    torch.testing.assert_close(pelvis[:2], middle[:2], atol=1e-6, rtol=0)
    assert float(pelvis[2]) == pytest.approx(0.925)  # standing height kept
    assert 0.9 < float(middle[0]) < 1.1 and -0.6 < float(middle[1]) < -0.4  # the box is where the subject is
    seeds, box = _root_box(model, q, 0, hull)
    assert torch.equal(seeds[0], q) and torch.equal(seeds[1], moved)
    J = list(model.joint_names)
    lo, hi = box[J.index("pelvis_tx")]
    extent = hull.body[1] - hull.body[0]
    assert lo < float(moved[J.index("pelvis_tx")]) < hi
    assert hi - lo == pytest.approx(float(extent[0]) + 0.6)  # the box's width and the margin, not the room's 10 m
    upper = BodyModel.from_urdf(upper_body_urdf(), node_budget=400, dtype=torch.float64)
    assert _centred_on(upper, torch.zeros(upper.n_dof, dtype=torch.float64), 0, hull) is None
