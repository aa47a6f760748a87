"""End-to-end tracking on small synthetic sessions: accuracy, batch invariance, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.config import TrackerConfig
from torchtrack.evaluate import evaluate
from torchtrack.io import read_joints_csv
from torchtrack.pipeline import track_sessions
from torchtrack.synth.generate import synthesize

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})


@pytest.fixture(scope="module")
def groove(tmp_path_factory) -> Path:
    return synthesize("groove", tmp_path_factory.mktemp("trk") / "groove", frames=10, progress=False)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("small")
    a = synthesize("groove", root / "a", frames=5, size=(320, 240), seed=0, progress=False)
    b = synthesize("groove", root / "b", frames=5, size=(320, 240), seed=1, progress=False)
    return a, b


def test_short_groove_track_is_accurate(groove, tmp_path):
    out = tmp_path / "result"
    info = track_sessions([groove], [out], QUIET.replace(output={"tensorboard": True}))[0]
    # the left arm hangs hidden behind the torso in the side view and may swing off for a frame or
    # two at the start, which is reported as lost; the right arm, tracked, is what is measured
    counts = info["frame_counts"]
    assert counts["predicted"] == 0 and counts["lost"] <= 1 and counts["tracked"] + counts["lost"] == 10
    for name in ("joints.csv", "links.csv", "kinematics.csv", "run.json", "config.toml"):
        assert (out / name).is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tb")).Reload()
    tags = set(events.Tags()["scalars"])
    for tag in ("force/r_forearm/front/mean_px", "filter/innovation_norm", "filter/cov_trace_q"):
        assert tag in tags, tag
    assert any(t.startswith("inner_force/") for t in tags)  # the internal contours' forces too
    assert "force/r_forearm/front/magnitude_px" in events.Tags()["histograms"]
    tip = evaluate(groove, out).link("r_fingertip")
    # 640x480, noise 2 grey levels, 3 mm shape error, three orthogonal cameras at 2.5 m
    assert tip.mean_mm < 6.0 and tip.max_mm < 12.0, tip
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["filter"]["iterations"] == QUIET.filter.iterations
    assert len(run["frames"]) == 10 and run["versions"]["torch"]


def test_batch_invariance(small, tmp_path):
    """Sessions tracked in one batch give the results each gets alone."""
    a, b = small
    cfg = QUIET
    kw = {"dtype": torch.float64}
    track_sessions([a, b], [tmp_path / "ab_a", tmp_path / "ab_b"], cfg, **kw)
    track_sessions([a], [tmp_path / "a"], cfg, **kw)
    track_sessions([b], [tmp_path / "b"], cfg, **kw)
    for batched, alone in (("ab_a", "a"), ("ab_b", "b")):
        qa = read_joints_csv(tmp_path / batched / "joints.csv").q
        qb = read_joints_csv(tmp_path / alone / "joints.csv").q
        np.testing.assert_allclose(qa, qb, atol=1e-7)


def _status(out: Path) -> list[dict]:
    return json.loads((out / "run.json").read_text())["frames"]


def test_missing_and_corrupt_frames_are_predicted_through(small, tmp_path):
    src, _ = small
    s = tmp_path / "s"
    shutil.copytree(src, s)
    for cam in ("front", "side", "top"):
        (s / "frames" / cam / "000002.png").unlink()  # frame 2 missing everywhere
    (s / "frames" / "side" / "000003.png").write_bytes(b"not a png")  # one corrupt frame
    out = tmp_path / "out"
    track_sessions([s], [out], QUIET)
    st = _status(out)
    assert st[2]["status"] == "predicted" and len(st[2]["notes"]) == 3
    assert st[3]["status"] == "tracked" and "side" in st[3]["notes"][0]
    # the other frames are measured as usual (the hanging left arm of this small groove may still be
    # reported lost on one of them: that is the arm, not the frames)
    for f in st[:2] + st[4:]:
        assert f["status"] != "predicted" and not any("unusable frame" in n for n in f["notes"])
    assert [f["status"] for f in st[:2]] == ["tracked"] * 2
    assert np.isfinite(read_joints_csv(out / "joints.csv").q).all()


def test_empty_silhouette_is_predicted_through(small, tmp_path):
    src, _ = small
    s = tmp_path / "s"
    shutil.copytree(src, s)
    for cam in ("front", "side", "top"):  # the empty scene: nobody there at frame 1
        shutil.copy(s / "background" / f"{cam}.png", s / "frames" / cam / "000001.png")
    out = tmp_path / "out"
    track_sessions([s], [out], QUIET)
    st = _status(out)
    assert st[1]["status"] == "predicted"
    assert all("empty silhouette" in n for n in st[1]["notes"])
    # measured again on the next frame; the hanging left arm of this small groove may be reported lost
    # there (as it is on frame 4 without any gap), and then searched again, but nothing else
    assert st[2]["status"] in ("tracked", "lost")
    assert all(n.startswith("l_") and ("inside the silhouettes" in n or "re-acquired" in n) for n in st[2]["notes"])


def test_subject_out_of_view_is_predicted(small, tmp_path):
    src, _ = small
    s = tmp_path / "s"
    shutil.copytree(src, s)
    text = (s / "session.toml").read_text()
    (s / "session.toml").write_text(text.replace("[model]", "[model]\nroot_xyz = [40.0, 40.0, 1.0]", 1)
                                    .replace("root_xyz = [\n    0.0,\n    0.0,\n    1.0,\n]\n", "", 1))
    out = tmp_path / "out"
    track_sessions([s], [out], QUIET)
    st = _status(out)
    assert all(f["status"] == "predicted" for f in st)
    assert all("out of view" in n for f in st for n in f["notes"])


def test_results_are_not_overwritten_by_accident(small, tmp_path):
    from torchtrack.errors import TorchtrackError

    a, _ = small
    out = tmp_path / "out"
    track_sessions([a], [out], QUIET)
    with pytest.raises(TorchtrackError, match="results exist"):
        track_sessions([a], [out], QUIET)
    track_sessions([a], [out], QUIET, overwrite=True)


def test_a_part_off_the_silhouettes_is_marked_lost(small, tmp_path):
    """A wrong start leaves the right arm's model outside the silhouettes: the frame is marked lost."""
    import tomllib

    import tomli_w

    src, _ = small
    s = tmp_path / "s"
    shutil.copytree(src, s)
    doc = tomllib.loads((s / "session.toml").read_text())
    doc["initial"]["r_shoulder_abd"] = doc["initial"].get("r_shoulder_abd", 0.0) + 1.2  # arm raised sideways
    (s / "session.toml").write_text(tomli_w.dumps(doc))
    out = tmp_path / "out"
    track_sessions([s], [out], QUIET.replace(search={"init": "given", "reacquire": False}))
    first = _status(out)[0]
    assert first["status"] == "lost"
    assert any("r_" in n and "inside the silhouettes" in n for n in first["notes"])
    # by default the start does not fit the first frame: it is searched, and the arm is not lost
    found = tmp_path / "found"
    track_sessions([s], [found], QUIET)
    run = json.loads((found / "run.json").read_text())
    assert run["start"]["source"] == "search"
    assert run["start"]["given_support"]["r_upper_arm"] < QUIET.search.fit_support
    assert run["frames"][0]["status"] == "tracked"


def test_innovation_beyond_its_covariance_is_lost(small, tmp_path):
    """With a gate no match can pass, every update is refused and every frame is marked lost."""
    a, _ = small
    out = tmp_path / "out"
    track_sessions([a], [out], QUIET.replace(filter={"gate_chi2": 1e-12}))
    st = _status(out)
    assert all(f["status"] == "lost" and "every match gated" in f["notes"][-1] for f in st)


def test_bad_run_requests_fail_before_any_work(small, tmp_path):
    from torchtrack.errors import TorchtrackError

    a, b = small
    with pytest.raises(TorchtrackError, match="same result folder"):
        track_sessions([a, b], [tmp_path / "x", tmp_path / "x"], QUIET)
    (tmp_path / "file").write_text("")
    with pytest.raises(TorchtrackError, match="is a file"):
        track_sessions([a], [tmp_path / "file"], QUIET)
    with pytest.raises(TorchtrackError, match="device"):
        track_sessions([a], [tmp_path / "y"], QUIET, device="nonsense")
    with pytest.raises(TorchtrackError, match="outside"):
        track_sessions([a], [tmp_path / "z"], QUIET, frames=(3, 99))
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_measurement_rows_are_grouped_by_camera_and_part(small):
    """Every row of the measurement carries the group of its (outline or internal, camera, part), whose
    rows share the outline offset of ``common_offset_std_px``."""
    from torchtrack.io import open_session
    from torchtrack.lookahead import FrameLoader
    from torchtrack.pipeline import _frame_source
    from torchtrack.tracker import Tracker

    sess = open_session(small[0])
    model = sess.load_model(node_budget=QUIET.model.node_budget)
    cams = sess.cameras.to(dtype=torch.float32)
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    tr = Tracker(model, cams, QUIET, sess.fps, root, [[torch.from_numpy(sess.background(c)) for c in cams.names]])
    q = torch.as_tensor(read_joints_csv(small[0] / "ground_truth" / "joints.csv").q[1:2], dtype=torch.float32)
    images = _frame_source(FrameLoader([small[0]], cams.names, sessions=[sess]))(1)
    app = tr.synthesize_appearance(q)
    mask, _, _ = tr.select_cameras(app, q)
    evidence = tr.observe(images, app)
    measure = tr.match_and_measure(evidence, mask, app, q)
    u = torch.cat([torch.zeros_like(q), q + 0.01], 1)  # away from the prediction: internal contours too
    m = measure(u)
    residual, G, r_var, valid, group = m.rows
    C, P = len(cams), len(model.part_names)
    outline, inner = m.matches, m.inner
    assert inner is not None and bool(inner.valid.any())
    # rows: the outline's C x S_out, then the internal contours' C x S_in, camera-major
    s_out, s_in = outline.node.shape[-1], inner.node.shape[-1]
    row = torch.arange(residual.shape[1])
    is_inner = row >= C * s_out
    camera = torch.where(is_inner, (row - C * s_out) // s_in, row // s_out)
    node = torch.cat([outline.node.reshape(-1), inner.node.reshape(-1)])
    expected = (is_inner.long() * C + camera) * P + model.node_part[node]
    assert group.shape == residual.shape and torch.equal(group[0][valid[0]], expected[valid[0]])
    assert bool(is_inner[valid[0]].any()) and bool((~is_inner)[valid[0]].any())


@pytest.mark.slow
@pytest.mark.parametrize(
    ("protocol", "frames", "mean_mm", "std_mm", "max_mm", "max_lost"),
    [("groove", 120, 1.5, 1.0, 5.0, 2), ("twoarm", 120, 3.0, 3.0, 15.0, 0)],
)
def test_full_protocols(protocol, frames, mean_mm, std_mm, max_mm, max_lost, tmp_path):
    """The full-size sessions of the closing notes (640x480, noise 2, shape error 3 mm): the moving
    fingertips within the tracking-core targets (groove, right: mean <= 1.5 mm, std <= 1 mm; twoarm,
    both: mean <= 3 mm, max <= 15 mm, no lost frame). On groove the left arm, hidden behind the
    torso in the side view, swings off for a few frames at the start and is rightly reported lost."""
    session = synthesize(protocol, tmp_path / protocol, frames=frames, progress=False)
    out = tmp_path / "result"
    info = track_sessions([session], [out], QUIET)[0]
    assert info["frame_counts"]["lost"] <= max_lost and info["frame_counts"]["predicted"] == 0
    errors = evaluate(session, out)
    for name in ("r_fingertip", "l_fingertip") if protocol == "twoarm" else ("r_fingertip",):
        tip = errors.link(name)
        assert tip.mean_mm <= mean_mm and tip.std_mm <= std_mm and tip.max_mm <= max_mm, (name, tip)
