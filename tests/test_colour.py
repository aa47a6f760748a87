"""Colour evidence: frames and plates read in colour, shadows and highlights told from the subject by the
brightness and chromaticity distortions, a colour plate from colour frames, and a colour session tracked
as its grey twin is."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchtrack.config import EvidenceSettings
from torchtrack.errors import ConfigError
from torchtrack.evidence.plate import estimate_plate
from torchtrack.evidence.silhouette import BackgroundModel, luminance, subtract_background
from torchtrack.io.frames import read_png, write_png


def _floor(seed: int = 0, H: int = 60, W: int = 80):
    """A textured greenish-grey floor, RGB in [0, 1], with sensor noise."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, H // 10, W // 10, generator=g)  # smooth texture: the noise estimate sees none
    tone = 0.45 + 0.2 * torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear")[0]
    return (tone * torch.tensor([0.9, 1.0, 0.8])[:, None, None]).clamp(0, 1), g


def test_a_shadow_makes_no_silhouette_and_the_subject_stays():
    bg, g = _floor()
    frame = bg + 0.004 * torch.randn(bg.shape, generator=g)
    frame[:, 35:55, 5:40] = 0.55 * bg[:, 35:55, 5:40]  # the subject's shadow on the floor: darker, same hue
    frame[:, 5:20, 50:70] = 1.15 * bg[:, 5:20, 50:70]  # a highlight
    skin = torch.tensor([0.75, 0.52, 0.42])[:, None, None]
    frame[:, 10:30, 10:25] = skin + 0.004 * torch.randn(3, 20, 15, generator=g)  # the subject
    frame = frame.clamp(0, 1)
    suppressed = BackgroundModel.from_images(bg, shadow=(0.5, 1.2))
    _, mask = subtract_background(frame, suppressed)
    assert mask[12:28, 12:23].all()  # the subject
    assert not mask[35:55, 5:40].any() and not mask[5:20, 50:70].any()  # neither shadow nor highlight
    _, plain = subtract_background(frame, BackgroundModel.from_images(bg))
    assert plain[37:53, 7:38].all() and plain[7:18, 52:68].all()  # without the test both are silhouette
    # a shadow deeper than the range is the subject again
    frame[:, 35:55, 5:40] = 0.3 * bg[:, 35:55, 5:40]
    assert subtract_background(frame, suppressed)[1][37:53, 7:38].all()


def test_shadow_test_needs_colour_and_a_sane_range():
    bg, _ = _floor()
    frame = 0.6 * bg  # a darker grey image: without colour nothing tells it from a shadow ...
    grey = BackgroundModel.from_images(luminance(bg), shadow=(0.5, 1.2))
    assert subtract_background(luminance(frame), grey)[1][2:-2, 2:-2].all()  # ... so a grey model keeps it
    with pytest.raises(ConfigError):
        BackgroundModel.from_images(bg, shadow=(1.2, 1.5))
    assert EvidenceSettings().shadow is None  # colour is off by default
    assert EvidenceSettings(colour=True).shadow == (0.5, 1.2)
    assert EvidenceSettings(colour=True, shadow_suppression=False).shadow is None
    with pytest.raises(ConfigError, match="shadow_min_brightness"):
        EvidenceSettings(colour=True, shadow_min_brightness=0.0)


def test_colour_png_reads_as_rgb_and_as_luminance(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (3, 12, 16), dtype=np.uint8)
    write_png(tmp_path / "c.png", rgb)
    colour = read_png(tmp_path / "c.png", colour=True)
    assert colour.shape == (3, 12, 16) and np.array_equal(colour, rgb.astype(np.float32) / 255)
    grey = read_png(tmp_path / "c.png")
    want = np.tensordot([0.299, 0.587, 0.114], rgb.astype(np.float64), 1) / 255
    assert grey.shape == (12, 16) and np.abs(grey - want).max() < 1e-6
    write_png(tmp_path / "g.png", rgb[0])
    assert read_png(tmp_path / "g.png", colour=True).shape == (12, 16)  # a grey image stays grey


def test_colour_plate_from_colour_frames():
    bg, g = _floor(1, 40, 50)
    N = 15
    frames = bg[None].repeat(N, 1, 1, 1) + 0.003 * torch.randn(N, 3, 40, 50, generator=g)
    for k in range(N):
        frames[k, :, 5:25, 2 + 3 * k : 8 + 3 * k] = torch.tensor([0.8, 0.3, 0.3])[:, None, None]  # a walker
    est = estimate_plate(frames.clamp(0, 1).numpy())
    assert est.background.shape == (3, 40, 50)
    assert est.known.all()
    assert np.abs(est.background - bg.numpy()).max() < 0.02
    # the decisions are those of the luminance
    lum = estimate_plate((torch.tensor([0.299, 0.587, 0.114])[:, None, None] * frames.clamp(0, 1)).sum(1).numpy())
    assert np.array_equal(est.known, lum.known)


def _to_polyline(p: torch.Tensor, poly: torch.Tensor) -> torch.Tensor:
    """(N,) distance of points (N, 2) to a closed polyline (M, 2)."""
    a, b = poly, poly.roll(-1, 0)
    ab = b - a
    t = (((p[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    return (p[:, None] - a[None] - t[..., None] * ab[None]).norm(dim=-1).min(1).values


@pytest.fixture(scope="module")
def twoarm(tmp_path_factory):
    from torchtrack.synth.generate import synthesize

    return synthesize("twoarm", tmp_path_factory.mktemp("colour") / "s", frames=8, size=(240, 180), progress=False)


#: Per-channel gains of the subject's contrast whose BT.601 luminance is zero: the subject keeps the
#: background's brightness and differs in hue only (applied to images squeezed into [1/4, 3/4], so that no
#: channel clips).
_HUE_ONLY = np.array([0.5, -(0.299 + 0.114) * 0.5 / 0.587, 0.5])


def test_a_subject_of_the_backgrounds_brightness_is_tracked_in_colour(twoarm, tmp_path):
    """A grey session recoloured so that every frame's luminance is the plate's (the subject differs in hue
    only) tracks in colour as its grey twin does, whose frames hold the contrast of the colour frames' red
    channel (the largest difference over the channels); taken as luminance it sees no silhouette."""
    import shutil

    from torchtrack.config import TrackerConfig
    from torchtrack.evaluate import evaluate
    from torchtrack.pipeline import track_sessions

    hue, twin = tmp_path / "hue", tmp_path / "twin"
    shutil.copytree(twoarm, hue)
    shutil.copytree(twoarm, twin)
    for plate in (twoarm / "background").glob("*.png"):
        b = 0.25 + 0.5 * read_png(plate)
        write_png(hue / "background" / plate.name, np.round(np.repeat(b[None], 3, 0) * 255).astype(np.uint8))
        write_png(twin / "background" / plate.name, np.round(b * 255).astype(np.uint8))
        for f in sorted((twoarm / "frames" / plate.stem).glob("*.png")):
            x = np.round(255 * (b[None] + _HUE_ONLY[:, None, None] * (0.25 + 0.5 * read_png(f) - b)[None]))
            write_png(hue / "frames" / plate.stem / f.name, x.astype(np.uint8))
            write_png(twin / "frames" / plate.stem / f.name, x[0].astype(np.uint8))
        assert np.abs(read_png(hue / "frames" / plate.stem / f.name) - b).max() < 3 / 255  # no grey contrast

    quiet = TrackerConfig().replace(output={"progress": False, "tensorboard": False}, search={"reacquire": False})

    def tips(s, out, colour):
        info = track_sessions([s], [out], quiet.replace(evidence={"colour": colour}))
        errs = {e.link: e.mean_mm for e in evaluate(s, out).links if "fingertip" in e.link}
        return errs, info[0]["frame_counts"]

    # the evidence: the same silhouette, and outline points within a tenth of a pixel of the twin's outline in
    # the median; the three channels hold more contrast than the red alone (0.79 of the grey original's
    # against 0.5), so more points pass the contrast test, and near those that only colour refines the two
    # curves part (without Canny, which runs on the colour difference in colour and on the image in grey)
    from torchtrack.config import EvidenceSettings
    from torchtrack.evidence import extract_evidence
    from torchtrack.io import open_session

    plain = EvidenceSettings(use_canny=False)
    a, b = open_session(hue), open_session(twin)
    for cam in a.camera_names:
        bg_colour = BackgroundModel.from_images(torch.from_numpy(a.background(cam, colour=True)))
        ea = extract_evidence(torch.from_numpy(a.frame(cam, 3, colour=True)), bg_colour, a.cameras.K[0], config=plain)
        eb = extract_evidence(torch.from_numpy(b.frame(cam, 3)),
                              BackgroundModel.from_images(torch.from_numpy(b.background(cam))), b.cameras.K[0],
                              config=plain)
        assert torch.equal(ea.silhouette, eb.silhouette), cam
        d = _to_polyline(ea.z.double(), eb.z.double())  # across the outline (samples may slide along it)
        assert d.median() < 0.1 and ea.weights.sum() >= eb.weights.sum(), cam

    grey, counts_grey = tips(twin, tmp_path / "grey", False)
    colour, counts_colour = tips(hue, tmp_path / "colour", True)
    assert counts_colour == counts_grey and counts_colour["tracked"] == 8
    # the well-observed right arm; the left's error is chance at this resolution (it differs by tens of
    # percent between runs that differ by rounding)
    assert abs(colour["r_fingertip"] - grey["r_fingertip"]) < max(0.5, 0.1 * grey["r_fingertip"]), (grey, colour)
    _, counts = tips(hue, tmp_path / "luminance", False)
    assert counts["tracked"] == 0 and counts["predicted"] == 8  # the same frames as luminance: nothing to see
