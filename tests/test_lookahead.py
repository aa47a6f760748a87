"""The next frame's evidence extracted ahead (a worker process, threads, or not at all) changes no result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack import lookahead
from torchtrack.config import TrackerConfig
from torchtrack.io import read_joints_csv
from torchtrack.pipeline import track_sessions
from torchtrack.synth.generate import synthesize

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("ahead")
    a = synthesize("groove", root / "a", frames=12, size=(320, 240), seed=3, progress=False)
    b = synthesize("twoarm", root / "b", frames=12, size=(320, 240), seed=4, progress=False)
    _warm_fork_server(b)
    return a, b


def _warm_fork_server(session: Path) -> None:
    """Start the fork server once (it imports torch), so that the runs' workers start in a fraction
    of a second and deliver within their few frames."""
    from torchtrack.io import open_session

    sess = open_session(session)
    loader = lookahead.FrameLoader([session], sess.cameras.names, sessions=[sess])
    process = lookahead.EvidenceProcess(loader, [[None] * len(sess.cameras)], torch.eye(3).expand(3, 3, 3), [None] * 3)
    try:
        assert process.ready(timeout=120)
    finally:
        process.close()


def _run(session, out: Path, **evidence) -> tuple[np.ndarray, list]:
    info = track_sessions([session], [out], QUIET.replace(evidence=evidence))[0]
    frames = json.loads((out / "run.json").read_text())["frames"]
    return read_joints_csv(out / "joints.csv").q, [(f["status"], f["notes"]) for f in frames], info


@pytest.mark.parametrize("which", [0, 1])
def test_the_look_ahead_changes_no_result(sessions, tmp_path, which):
    """In a worker process, in the evidence threads or not at all, the next frame's evidence is the same,
    and so is every joint, status and note; with ``lookahead_px = 0`` no frame takes a grown box."""
    session = sessions[which]
    q_off, st_off, _ = _run(session, tmp_path / "off", prefetch="off")
    q_thread, st_thread, _ = _run(session, tmp_path / "thread", prefetch="thread")
    taken = lookahead.TAKEN["extractions"]
    q_proc, st_proc, _ = _run(session, tmp_path / "process", prefetch="process")
    assert lookahead.TAKEN["extractions"] > taken  # the worker delivered frames, which the run took
    np.testing.assert_array_equal(q_thread, q_off)
    np.testing.assert_array_equal(q_proc, q_off)
    assert st_thread == st_off and st_proc == st_off
    # the grown boxes are a result setting: they move the estimate, slightly
    q_own, _, _ = _run(session, tmp_path / "own", lookahead_px=0)
    assert np.abs(q_own - q_off).max() < 0.05


def test_a_failing_worker_costs_only_speed(sessions, tmp_path, monkeypatch):
    """A worker whose extraction fails (here: every frame) leaves the frames to the tracking thread:
    the results are those of a run without it."""
    q_off, st_off, _ = _run(sessions[0], tmp_path / "off", prefetch="off")

    from torchtrack.testing import failing_worker

    monkeypatch.setattr(lookahead, "_extract_frame", failing_worker)  # the worker imports it by name
    monkeypatch.setattr(lookahead, "_WARNED", [])
    with pytest.warns(RuntimeWarning, match="evidence worker process failed .*the worker failed"):
        q, st, _ = _run(sessions[0], tmp_path / "broken", prefetch="process")
    np.testing.assert_array_equal(q, q_off)
    assert st == st_off


def test_the_worker_decodes_and_crops_as_the_tracking_thread(sessions):
    """A loader reopened in a forked worker reads the frames the tracking thread reads, and the
    cropped silhouettes come back whole."""
    from torchtrack.evidence.silhouette import subtract_background
    from torchtrack.io import open_session
    from torchtrack.tracker import Tracker

    sess = open_session(sessions[1])
    loader = lookahead.FrameLoader([sessions[1]], sess.cameras.names, sessions=[sess])
    model = sess.load_model(node_budget=200)
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    bg = [[torch.from_numpy(sess.background(c)) for c in sess.cameras.names]]
    tr = Tracker(model, sess.cameras.to(dtype=torch.float32), QUIET, sess.fps, root, bg, frame_loader=loader)
    try:
        ev = tr.images
        process = lookahead.EvidenceProcess(loader, ev.backgrounds, ev.K, ev.undistort)
        try:
            part = process.submit(5, [], [(("silhouettes", 0), 0, ev.min_area_px)])[("silhouettes", 0)]
            part.frame.result(timeout=120)  # a result is taken without waiting only once the worker is warm
            masks = part.result()
        finally:
            process.close()
        images = loader(5)
        for c, img in enumerate(images[0]):
            expected = subtract_background(img, ev.backgrounds[0][c], None, min_area_px=ev.min_area_px)[1]
            assert masks[c].dtype == torch.bool and torch.equal(masks[c], expected)
    finally:
        tr.close()
