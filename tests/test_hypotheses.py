"""Hypotheses as rows of the batch: weights, merging and pruning on hand-made values, and K rows of
equal state against a single one."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchtrack.config import ConfigError, TrackerConfig, config_from_dict
from torchtrack.hypotheses import best_rows, merge_and_prune, normalise, reweight
from torchtrack.io import read_joints_csv
from torchtrack.pipeline import track_sessions
from torchtrack.synth.generate import synthesize

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})


def test_reweight_multiplies_by_the_likelihood_and_normalises_per_group():
    log_w = torch.log(torch.tensor([0.5, 0.5, 0.2, 0.8], dtype=torch.float64))
    group = torch.tensor([0, 0, 1, 1])
    score = torch.tensor([0.10, 0.12, 0.3, float("nan")], dtype=torch.float64)
    w = reweight(log_w, score, group, temperature=0.02).exp()
    r = math.exp(-0.10 / 0.02) / (math.exp(-0.10 / 0.02) + math.exp(-0.12 / 0.02))
    np.testing.assert_allclose(w[:2].numpy(), [r, 1 - r], rtol=1e-12)
    r2 = 0.2 * math.exp(-0.3 / 0.02) / (0.2 * math.exp(-0.3 / 0.02) + 0.8)  # NaN: weight kept as it is
    np.testing.assert_allclose(w[2:].numpy(), [r2, 1 - r2], rtol=1e-12)


def test_merge_adds_weights_and_keeps_the_heavier():
    q = torch.tensor([[0.0, 0.0], [0.01, -0.01], [0.5, 0.0], [0.0, 0.0]], dtype=torch.float64)
    group = torch.tensor([0, 0, 0, 1])
    log_w = normalise(torch.log(torch.tensor([0.2, 0.5, 0.3, 1.0], dtype=torch.float64)), group)
    keep, new = merge_and_prune(q, log_w, group, merge_rad=0.03, prune_weight=0.0)
    assert keep.tolist() == [False, True, True, True]  # row 0 merged into row 1 (heavier)
    np.testing.assert_allclose(new.exp().numpy(), [0.0, 0.7, 0.3, 1.0], atol=1e-12)
    # the other group's identical pose is not merged across groups
    assert best_rows(new, group).tolist() == [1, 3]


def test_prune_drops_light_rows_but_never_the_best():
    q = torch.tensor([[0.0], [1.0], [2.0]], dtype=torch.float64)
    group = torch.tensor([0, 0, 0])
    log_w = torch.log(torch.tensor([0.01, 0.98, 0.01], dtype=torch.float64))
    keep, new = merge_and_prune(q, log_w, group, merge_rad=0.0, prune_weight=0.05)
    assert keep.tolist() == [False, True, False]
    np.testing.assert_allclose(new.exp().numpy(), [0.0, 1.0, 0.0])
    keep, _ = merge_and_prune(q, torch.log(torch.full((3,), 1e-9, dtype=torch.float64)), group,
                              merge_rad=0.0, prune_weight=0.5)
    assert int(keep.sum()) == 1  # all below the threshold: the best (first) survives


def test_ties_merge_into_the_first_row():
    q = torch.zeros(3, 2, dtype=torch.float64)
    group = torch.zeros(3, dtype=torch.long)
    keep, new = merge_and_prune(q, normalise(torch.zeros(3, dtype=torch.float64), group), group,
                                merge_rad=0.01, prune_weight=0.01)
    assert keep.tolist() == [True, False, False]
    assert best_rows(new, group).tolist() == [0]


@pytest.mark.parametrize("bad", [{"hypotheses": {"count": 0}}, {"search": {"population": 0}},
                                 {"search": {"rounds": 0}}, {"search": {"refine_steps": -1}},
                                 {"hypotheses": {"colour": 1}}])
def test_bad_settings_are_config_errors(bad):
    with pytest.raises(ConfigError):
        config_from_dict(bad)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return synthesize("twoarm", tmp_path_factory.mktemp("hyp") / "s", frames=4, size=(320, 240), progress=False)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_equal_hypotheses_track_as_one(session, tmp_path, dtype):
    """K rows of equal state give the single row's result bit for bit: rows equal bit for bit are
    computed once (copies take the result), so neither the batch size nor its rounding enters."""
    given = QUIET.replace(search={"init": "given"})  # no search, so no alternatives to start the rows
    one = tmp_path / "one"
    track_sessions([session], [one], given, dtype=dtype)
    many = tmp_path / "many"
    cfg = given.replace(hypotheses={"count": 3, "spawn_std": 0.0})
    info = track_sessions([session], [many], cfg, dtype=dtype)[0]
    assert (one / "joints.csv").read_bytes() == (many / "joints.csv").read_bytes()
    run = json.loads((many / "run.json").read_text())
    assert all(len(f["hypotheses"]["weights"]) == 3 for f in run["frames"])
    assert info["frame_counts"] == json.loads((one / "run.json").read_text())["frame_counts"]


def test_distinct_rows_finds_the_copies():
    """Rows equal bit for bit within a group are one row; a different group, covariance or memory
    keeps a row apart."""
    from torchtrack.filter import EKFState
    from torchtrack.hypotheses import distinct_rows
    from torchtrack.tracker import TrackState

    g = torch.Generator().manual_seed(0)
    u = torch.randn(2, 4, generator=g, dtype=torch.float64)
    P = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    state = EKFState(u[[0, 0, 1, 0, 0]], P[[0, 0, 1, 0, 0]].clone())
    group = torch.tensor([0, 0, 0, 0, 1])
    rows, copies = distinct_rows(state, TrackState(), None, group)
    assert rows == [0, 2, 4] and copies.tolist() == [0, 0, 1, 0, 2]
    state.P[3, 1, 1] += 1e-12  # a covariance apart
    rows, copies = distinct_rows(state, TrackState(), None, group)
    assert rows == [0, 2, 3, 4] and copies.tolist() == [0, 0, 1, 2, 3]
    selected = torch.zeros(5, 2, 3, dtype=torch.bool)
    selected[1, 0, 0] = True  # a camera choice apart
    assert distinct_rows(state, TrackState(None, selected), None, group) == (None, None)  # all apart
    assert distinct_rows(EKFState(u, P.clone()), TrackState(), None, torch.tensor([0, 0])) == (None, None)


def test_a_wrong_hypothesis_loses_its_weight(session):
    """Of two hypotheses, one with an arm raised far off the images, the right one carries the weight
    and is the one reported."""
    from torchtrack.io import open_session
    from torchtrack.tracker import Tracker, initial_state

    cfg = QUIET.replace(hypotheses={"count": 2}, search={"reacquire": False})
    sess = open_session(session)
    model = sess.load_model(node_budget=cfg.model.node_budget)
    alt = dict(sess.initial)
    alt["l_shoulder_abd"] = alt.get("l_shoulder_abd", 0.0) + 1.2
    q0 = torch.stack([model.q_from_dict(alt), model.q_from_dict(sess.initial)])
    bg = [[torch.from_numpy(sess.background(c)) for c in sess.cameras.names]]
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    tracker = Tracker(model, sess.cameras, cfg, sess.fps, root, bg, sources=[0, 0])
    u0, P0 = initial_state(model, q0, cfg)
    frames = lambda k: [[torch.from_numpy(sess.frame(c, k)) for c in sess.cameras.names]]  # noqa: E731
    reports = list(tracker.motion_estimation(0, 3, u0, P0, frames, hypotheses=torch.tensor([0, 0])))
    tracker.close()
    truth = read_joints_csv(session / "ground_truth" / "joints.csv").q
    assert all(int(r.best[0]) == 1 for r in reports)
    assert float(reports[-1].log_weights[1].exp()) > 0.9
    j = model.joint_names.index("l_shoulder_abd")
    q = reports[-1].q[:, j].double().numpy()
    assert abs(q[1] - truth[2, j]) < 0.05


def test_a_subset_is_the_tracker_built_for_its_rows(session):
    """Tracker.subset against the obvious reference, a tracker built for those rows: every per-row
    tensor, the measurement's settings and the evidence groups agree (a per-row setting the subset
    forgot would differ here)."""
    from torchtrack.io import open_session
    from torchtrack.tracker import Tracker

    sess = open_session(session)
    model = sess.load_model(node_budget=QUIET.model.node_budget)
    bg = [[torch.from_numpy(sess.background(c)) for c in sess.cameras.names]]
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    configs = [QUIET, QUIET.replace(filter={"acc_std": 20.0, "gate_chi2": 9.0, "huber": 2.0}),
               QUIET.replace(filter={"damping": 3.0, "search_damping": 0.3}, matching={"eps_scale": 0.7})]
    full = Tracker(model, sess.cameras, configs, sess.fps, root, bg, sources=[0, 0, 0])
    sub = full.subset([2, 0])
    alone = Tracker(model, sess.cameras, [configs[2], configs[0]], sess.fps, root, bg, sources=[0, 0])
    for name, value in vars(alone).items():
        if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == 2:
            assert torch.equal(getattr(sub, name), value), name
    for f in ("meas_var", "eps_scale", "max_distance_px", "sources"):
        a, b = getattr(sub.setup, f), getattr(alone.setup, f)
        assert (torch.equal(a, b) if torch.is_tensor(a) else a == b), f
    assert sub.lost_support == alone.lost_support and sub.configs == alone.configs
    assert [g[2] for g in sub.images.groups] == [g[2] for g in alone.images.groups]
    assert full.subset([2, 0]) is sub  # built once
    full.close()
    alone.close()
