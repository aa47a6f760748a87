"""MatchAndMeasure as a pure function of the state, and the loop's explicit per-frame state."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchtrack.config import TrackerConfig
from torchtrack.io import read_joints_csv
from torchtrack.measure import FrameEvidence, Measurement, measure
from torchtrack.synth.generate import synthesize
from torchtrack.tracker import TrackState

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A tracker of two rows on one small groove session, its frame source and the true joints."""
    from torchtrack.io import open_session
    from torchtrack.lookahead import FrameLoader
    from torchtrack.pipeline import _frame_source
    from torchtrack.tracker import Tracker

    path = synthesize("groove", tmp_path_factory.mktemp("measure") / "g", frames=3, size=(320, 240), seed=0,
                      progress=False)
    sess = open_session(path)
    model = sess.load_model(node_budget=200)
    cams = sess.cameras.to(dtype=torch.float32)
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    tr = Tracker(model, cams, QUIET, sess.fps, root, [[torch.from_numpy(sess.background(c)) for c in cams.names]],
                 sources=[0, 0])
    q = torch.as_tensor(read_joints_csv(path / "ground_truth" / "joints.csv").q[:3], dtype=torch.float32)
    yield tr, _frame_source(FrameLoader([path], cams.names, sessions=[sess])), q
    tr.close()


def _same(a, b) -> bool:
    """Equal tensors, or equal dataclasses of tensors, to the bit."""
    if a is None or b is None:
        return a is b
    if torch.is_tensor(a):
        return torch.equal(a, b)
    return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))


def _attributes(obj) -> dict[str, int]:
    return {k: id(v) for k, v in vars(obj).items()}


def test_measure_is_a_pure_function_of_its_inputs(rig):
    tr, frames, q_all = rig
    q = q_all[1:2].expand(2, -1).clone()
    q[1] += 0.02  # the second row a little off
    app = tr.synthesize_appearance(q)
    mask, _, _ = tr.select_cameras(app, q)
    evidence = tr.observe(frames(1), app)
    assert isinstance(evidence, FrameEvidence) and set(evidence.silhouettes) == {(b, c) for b in range(2)
                                                                                 for c in range(len(tr.cameras))}
    before = (_attributes(tr), _attributes(tr.selector), _attributes(tr.images))
    u = torch.cat([torch.zeros_like(q), q + 0.01], 1)  # away from the prediction: the internal contours too
    at_pred = torch.cat([torch.zeros_like(q), q], 1)
    fn = tr.match_and_measure(evidence, mask, app, q)
    first, again = fn(u), measure(u, evidence, app, q, mask, tr.setup)
    assert isinstance(first, Measurement) and first.inner is not None and bool(first.mask.any())
    assert _same(first, again)
    pred = fn(at_pred)
    assert pred.inner is None and _same(fn(u), first) and _same(fn(at_pred), pred)
    # nothing was written to the tracker, its selector or its evidence step
    assert (_attributes(tr), _attributes(tr.selector), _attributes(tr.images)) == before
    assert not any(k.startswith("last_") for k in vars(tr))
    # the rows are the filter's: r_var is meas_std_px^2 over the points' weights
    residual, G, r_var, valid, group = first.rows
    assert G.shape == (*residual.shape, 2 * tr.model.n_dof) and group.shape == valid.shape == r_var.shape
    assert bool((r_var[valid] >= QUIET.filter.meas_std_px**2).all())


def test_the_loop_passes_its_state_on_and_writes_nothing(rig):
    """Two frames of motion_estimation: the reports carry the matches, the tracker keeps no field of them."""
    from torchtrack.tracker import initial_state

    tr, frames, q_all = rig
    q0 = q_all[:1].expand(2, -1).clone()
    u0, P0 = initial_state(tr.model, q0, QUIET)
    list(tr.motion_estimation(0, 1, u0, P0, frames))  # starts the evidence threads and builds the meshes
    before = (_attributes(tr), _attributes(tr.selector), _attributes(tr.images))
    reports = list(tr.motion_estimation(0, 3, u0, P0, frames))
    assert (_attributes(tr), _attributes(tr.selector), _attributes(tr.images)) == before
    assert all(r.matches is not None and bool(r.matches.valid.any()) for r in reports)
    assert reports[-1].observability is not None  # the second frame on: the last appearance was handed on
    again = list(tr.motion_estimation(0, 3, u0, P0, frames))
    assert all(torch.equal(a.q, b.q) for a, b in zip(reports, again))


def test_selection_memory_is_the_callers(rig):
    """The selector keeps nothing between calls: the same TrackState gives the same choice."""
    tr, _, q_all = rig
    q = q_all[1:2].expand(2, -1).clone()
    app = tr.synthesize_appearance(q)
    current = tr.synthesize_appearance(q_all[0:1].expand(2, -1).clone())
    previous = torch.ones(2, len(tr.cameras), len(tr.model.part_names), dtype=torch.bool)
    track = TrackState(current, previous)
    first = tr.select_cameras(app, q, track)
    tr.select_cameras(app, q)  # a call without memory in between changes nothing
    second = tr.select_cameras(app, q, track)
    assert all(_same(a, b) for a, b in zip(first, second)) and first[2] is not None


def test_track_state_rows_follow_their_parents(rig):
    tr, _, q_all = rig
    q = torch.stack([q_all[0], q_all[2]])
    app = tr.synthesize_appearance(q)
    selected = torch.rand(2, len(tr.cameras), len(tr.model.part_names)) > 0.5
    uv0 = app.uv[0].clone()
    taken = TrackState(app, selected).take_rows(torch.tensor([1, 1]))
    assert torch.equal(taken.selected[0], selected[1]) and torch.equal(taken.appearance.uv[0], app.uv[1])
    assert torch.equal(taken.appearance.visible[0], app.visible[1]) and torch.equal(taken.appearance.J[1], app.J[1])
    assert torch.equal(app.uv[0], uv0) and not torch.equal(uv0, app.uv[1])  # the original is left as it was
    assert TrackState().take_rows(torch.tensor([0, 0])) == TrackState()


def test_per_batch_settings_are_batch_tensors_even_when_the_batch_agrees(rig):
    tr = rig[0]
    for v in (tr.setup.meas_var, tr.setup.eps_scale, tr.setup.max_distance_px, tr.gate_chi2, tr.lost_nis, tr.huber,
              tr.offset_var, tr.search_damping):
        assert torch.is_tensor(v) and v.shape == (2,)
    assert tr.Phi.shape[0] == 2
