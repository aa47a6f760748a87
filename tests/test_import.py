"""torchtrack import: a session from videos, a calibration of another tool and a model."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from torchtrack.cli import main


@pytest.fixture(scope="module")
def filmed(tmp_path_factory):
    """A rendered session turned into what a user brings: videos named after the cameras' numbers, a
    calibration file and a model folder."""
    from torchtrack.io import open_session
    from torchtrack.io.frames import write_video
    from torchtrack.synth.generate import synthesize

    root = tmp_path_factory.mktemp("filmed")
    s = synthesize("twoarm", root / "s", frames=6, size=(240, 180), progress=False)
    session = open_session(s)
    videos = root / "videos"
    videos.mkdir()
    for cam in session.camera_names:
        write_video(videos / f"{cam}.mp4", [session.frame(cam, k) for k in range(session.n_frames)], session.fps)
    return s, videos, session


def test_import_writes_a_session_the_tracker_opens(filmed, tmp_path, capsys):
    from torchtrack.camera import load_calibration
    from torchtrack.io import open_session

    src, videos, session = filmed
    out = tmp_path / "imported"
    urdf = next((src / "model").glob("*.urdf"))
    args = ["import", str(videos), "--calibration", str(src / "calibration.toml"), "--model", str(urdf),
            "--out", str(out)]
    assert main(args) == 0
    assert "3 cameras, 6 frames at 30 fps" in capsys.readouterr().out
    imported = open_session(out, require_background=False)
    assert imported.camera_names == session.camera_names and imported.n_frames == 6 and imported.fps == session.fps
    assert load_calibration(out / "calibration.toml").names == session.camera_names
    assert np.abs(imported.frame("front", 3) - session.frame("front", 3)).mean() < 0.02  # the codec's loss
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err
    with pytest.raises(Exception, match="background"):
        open_session(out)  # no plate yet: torchtrack background makes one


def test_videos_pair_by_number_and_a_resampled_width_is_stated(filmed, tmp_path, capsys):
    from torchtrack.camera import load_calibration

    src, videos, session = filmed
    renamed = tmp_path / "videos"
    renamed.mkdir()
    for i, cam in enumerate(session.camera_names):
        shutil.copy(videos / f"{cam}.mp4", renamed / f"camera_{i + 1}.mp4")
    calib = (src / "calibration.toml").read_text()
    for i, cam in enumerate(session.camera_names):
        calib = calib.replace(f'name = "{cam}"', f'name = "cam0{i + 1}"')
    calib = calib.replace("size = [240, 180]", "size = [242, 180]", 1)  # the first camera calibrated 2 px wider
    (tmp_path / "calibration.toml").write_text(calib)
    urdf = next((src / "model").glob("*.urdf"))
    out = tmp_path / "s"
    assert main(["import", str(renamed), "--calibration", str(tmp_path / "calibration.toml"), "--model", str(urdf),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "cam01: the video is 240x180, the calibration 242x180" in printed and "cam03 <- camera_3.mp4" in printed
    before, after = load_calibration(tmp_path / "calibration.toml"), load_calibration(out / "calibration.toml")
    assert after.sizes[0].tolist() == [240, 180]
    np.testing.assert_allclose(after.K[0, 0].numpy(), before.K[0, 0].numpy() * 240 / 242)
    np.testing.assert_allclose(after.K[0, 1].numpy(), before.K[0, 1].numpy())
    (renamed / "camera_3.mp4").rename(renamed / "extra.mp4")
    assert main(["import", str(renamed), "--calibration", str(tmp_path / "calibration.toml"), "--model", str(urdf),
                 "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert "do not pair up" in err and "extra.mp4" in err and not (tmp_path / "t").exists()
    calib = calib.replace("size = [242, 180]", "size = [320, 180]", 1)
    (tmp_path / "calibration.toml").write_text(calib)
    (renamed / "extra.mp4").rename(renamed / "camera_3.mp4")
    assert main(["import", str(renamed), "--calibration", str(tmp_path / "calibration.toml"), "--model", str(urdf),
                 "--out", str(tmp_path / "u")]) == 2
    assert "calibrated at 320x180" in capsys.readouterr().err and not (tmp_path / "u").exists()


def test_scaled_import_keeps_the_projections(filmed, tmp_path, capsys):
    """--scale 0.5: videos at half size, and the scaled intrinsics project every point where the full-size
    ones do, scaled (pixel centres at integers: c' = (c + 1/2) s - 1/2)."""
    import torch
    from PIL import Image

    from torchtrack.io import open_session

    src, videos, session = filmed
    out = tmp_path / "half"
    urdf = next((src / "model").glob("*.urdf"))
    assert main(["import", str(videos), "--calibration", str(src / "calibration.toml"), "--model", str(urdf),
                 "--out", str(out), "--scale", "0.5"]) == 0
    assert "re-encoded at 0.5" in capsys.readouterr().out
    half = open_session(out, require_background=False)
    assert half.n_frames == 6 and half.camera_size("front") == (120, 90)
    X = torch.tensor([[0.1, -0.2, 1.2], [0.3, 0.25, 1.0], [-0.2, 0.1, 1.4]], dtype=torch.float64)
    full_uv = session.cameras.to(dtype=torch.float64).project(X)
    half_uv = half.cameras.to(dtype=torch.float64).project(X)
    torch.testing.assert_close(half_uv, (full_uv + 0.5) * 0.5 - 0.5, atol=1e-9, rtol=0)
    small = np.asarray(Image.fromarray(session.frame("front", 3)).resize((120, 90), Image.BOX))
    assert np.abs(half.frame("front", 3) - small).mean() < 0.02  # the same frame, area-resampled
    assert main(["import", str(videos), "--calibration", str(src / "calibration.toml"), "--model", str(urdf),
                 "--out", str(tmp_path / "bad"), "--scale", "1.5"]) == 2
    assert "--scale" in capsys.readouterr().err and not (tmp_path / "bad").exists()
