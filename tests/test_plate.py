"""A background plate from the frames: the temporal median, unknown pixels, ghosts filled from a still,
unknown pixels that make no silhouette, and a session tracked on its estimated plate."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from torchtrack.evidence.plate import estimate_plate
from torchtrack.evidence.silhouette import BackgroundModel, subtract_background


def _scene(seed: int = 0):
    """A textured background; a body (rows 20-40, columns 20-30) in every frame, an arm moving along
    its right side, a flickering screen (rows 2-8, columns 50-60), and a still of the empty scene with
    someone standing in its corner (rows 50-60, columns 2-10)."""
    g = np.random.default_rng(seed)
    H, W, N = 64, 64, 24
    bg = (0.3 + 0.4 * g.random((H, W))).astype(np.float32)
    frames = np.repeat(bg[None], N, 0) + g.normal(0, 0.004, (N, H, W)).astype(np.float32)
    frames[:, 20:40, 20:30] = 0.9  # the body never leaves
    for k in range(N):
        r = 5 + 2 * k % 40
        frames[k, r:r + 6, 30:44] = 0.05  # the arm sweeps up and down beside it
        frames[k, 2:8, 50:60] = g.random((6, 10))  # the screen
    still = bg + g.normal(0, 0.004, (H, W)).astype(np.float32)
    still[50:60, 2:10] = 0.95
    return bg, np.clip(frames, 0, 1), np.clip(0.9 * still + 0.05, 0, 1)  # the still under other light


def test_median_unknown_and_ghost_from_a_still():
    bg, frames, still = _scene()
    alone = estimate_plate(frames)
    assert not alone.known[2:8, 50:60].any()  # no value of the screen is its background
    assert alone.known[30:60, 45:64].all() and np.abs(alone.background - bg)[30:60, 45:64].max() < 0.02
    assert np.abs(alone.background[20:40, 20:30] - 0.9).max() < 0.02  # the body is a ghost: unfound
    assert not alone.ghost.any()
    with_still = estimate_plate(frames, [still])
    assert with_still.ghost[22:38, 22:28].all() and not with_still.ghost[50:60, 2:10].any()
    assert np.abs(with_still.background - bg)[20:40, 20:30].max() < 0.03  # filled, the exposure matched
    assert np.abs(with_still.background - bg)[50:60, 2:10].max() < 0.02  # the still's person is not taken
    assert with_still.known[20:40, 20:30].all()


def test_unknown_pixels_make_no_silhouette():
    g = torch.Generator().manual_seed(0)
    bg = 0.5 + 0.01 * torch.randn(40, 40, generator=g)
    known = torch.ones(40, 40, dtype=torch.bool)
    known[:, :20] = False
    frame = bg.clone()
    frame[10:30, 5:15] = 0.95  # something in the unknown half ...
    frame[10:30, 25:35] = 0.95  # ... and something in the known half
    _, with_known = subtract_background(frame, BackgroundModel.from_images(bg, known=known))
    _, without = subtract_background(frame, BackgroundModel.from_images(bg))
    assert without[10:30, 5:15].all() and not with_known[:, :20].any()
    assert with_known[12:28, 27:33].all()


def _plate(session, cam):
    from torchtrack.io.frames import read_mask_png, read_png

    return read_png(session / "background" / f"{cam}.png"), read_mask_png(session / "background" / f"{cam}.known.png")


@pytest.fixture(scope="module")
def twoarm(tmp_path_factory):
    from torchtrack.synth.generate import synthesize

    return synthesize("twoarm", tmp_path_factory.mktemp("plate") / "s", frames=12, size=(240, 180), progress=False)


def test_a_session_tracks_on_its_estimated_plate(twoarm, tmp_path, capsys):
    """No background/: estimated from the frames and a still per camera (someone in its corner), the
    plate matches the true one where known and tracking matches the true plate's; without the still the
    standing torso stays a ghost in the plate, which the known mask does not reveal."""
    from torchtrack.cli import main
    from torchtrack.config import TrackerConfig
    from torchtrack.evaluate import evaluate
    from torchtrack.io.frames import read_png, write_png
    from torchtrack.pipeline import track_sessions

    quiet = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
    session = tmp_path / "s"
    shutil.copytree(twoarm, session)
    truth = {p.stem: read_png(p) for p in (twoarm / "background").glob("*.png")}
    shutil.rmtree(session / "background")
    stills = tmp_path / "stills"
    stills.mkdir()
    for cam, img in truth.items():
        a = np.round(img * 255).astype(np.uint8)
        a[4:40, 4:24] = 20
        write_png(stills / f"{cam}_ext.png", a)
    assert main(["track", str(session), "--out", str(tmp_path / "refused")]) == 2
    assert "torchtrack background" in capsys.readouterr().err
    assert main(["background", str(session), "--stills", str(stills)]) == 0
    report = json.loads((session / "background" / "estimate.json").read_text())
    for cam, img in truth.items():
        est, known = _plate(session, cam)
        assert known.mean() > 0.99 and (np.abs(est - img)[known] > 0.05).mean() < 1e-3, cam
        assert report["cameras"][cam]["filled_from_stills_fraction"] > 0.01  # the torso's ghost
    assert main(["background", str(session)]) == 2 and "--overwrite" in capsys.readouterr().err

    def tips(s, out):
        track_sessions([s], [out], quiet)
        return {e.link: e.mean_mm for e in evaluate(s, out).links if "fingertip" in e.link}

    plate, estimated = tips(twoarm, tmp_path / "plate"), tips(session, tmp_path / "estimated")
    for link in plate:  # the plates differ by their noise: a few pixels of silhouette, a few % of the error
        assert abs(estimated[link] - plate[link]) < max(1.5, 0.1 * plate[link]), (link, plate, estimated)
    assert main(["background", str(session), "--overwrite"]) == 0  # no still: the torso's ghost stays
    for cam, img in truth.items():
        est, known = _plate(session, cam)
        assert (np.abs(est - img)[known] > 0.05).mean() > 0.01, cam


def test_bad_stills_are_refused_before_anything_is_written(twoarm, tmp_path, capsys):
    from torchtrack.cli import main
    from torchtrack.io.frames import write_png

    session = tmp_path / "s"
    shutil.copytree(twoarm, session)
    shutil.rmtree(session / "background")
    odd = tmp_path / "nobody.png"
    write_png(odd, np.zeros((180, 240), np.uint8))
    assert main(["background", str(session), "--stills", str(odd)]) == 2
    assert "names no camera" in capsys.readouterr().err and not (session / "background").exists()
    small = tmp_path / "front.png"
    write_png(small, np.zeros((10, 10), np.uint8))
    assert main(["background", str(session), "--stills", str(small)]) == 2
    assert "10x10" in capsys.readouterr().err and not (session / "background").exists()


def test_a_bystander_where_the_still_shows_someone_else_keeps_the_median():
    """The subject sways on its spot (its ghost varies over most of its region); right behind it a
    bystander stands still in every frame where the still shows another person (the two regions where the
    still differs merge): the ghost is filled from the still, the bystander stays in the plate, as the
    frames show it. (A bystander apart from the subject, a region of its own that never varies, cannot be
    told from a subject that never moved, and is taken from the still.)"""
    g = np.random.default_rng(3)
    H, W, N = 64, 64, 30
    bg = (0.3 + 0.4 * g.random((H, W))).astype(np.float32)
    frames = np.repeat(bg[None], N, 0) + g.normal(0, 0.004, (N, H, W)).astype(np.float32)
    for k in range(N):
        dy, dx = g.integers(-6, 7, 2)
        frames[k, 18 + dy : 42 + dy, 16 + dx : 30 + dx] = 0.9  # the subject, swaying
    frames[:, 14:46, 36:42] = 0.15  # the bystander, still
    still = bg + g.normal(0, 0.004, (H, W)).astype(np.float32)
    still[14:46, 26:43] = 0.95  # someone else, standing there (partly behind the subject) in the still
    est = estimate_plate(np.clip(frames, 0, 1), [np.clip(still, 0, 1)])
    assert np.abs(est.background - bg)[22:38, 20:26].max() < 0.03  # the ghost's core, filled
    assert np.abs(est.background - 0.15)[16:44, 37:41].max() < 0.02  # the bystander kept
    assert not est.ghost[16:44, 37:41].any()
