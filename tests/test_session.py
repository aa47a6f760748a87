"""Session archives: validation errors (one test each), lazy frame reading, videos, the writer."""

from __future__ import annotations

import math
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from torchtrack.errors import CalibrationError, ModelError, SessionError
from torchtrack.io import (
    FrameError,
    SessionWriter,
    describe_session,
    open_session,
    write_png,
    write_results,
    write_video,
)
from torchtrack.io.results import matrix_to_quaternion

W, H = 32, 24  # small images keep every test fast
CAMS = ("front", "left")
N = 4

URDF = """<?xml version="1.0"?>
<robot name="stick">
  <link name="pelvis">
    <visual><geometry><box size="0.3 0.2 0.1"/></geometry></visual>
  </link>
  <link name="thigh">
    <visual><origin xyz="0 0 -0.2"/><geometry><cylinder radius="0.05" length="0.4"/></geometry></visual>
  </link>
  <link name="shin">
    <visual><geometry>{shin}</geometry></visual>
  </link>
  <link name="toe"/>
  <joint name="hip" type="revolute">
    <parent link="pelvis"/><child link="thigh"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="knee" type="continuous">
    <parent link="thigh"/><child link="shin"/><origin xyz="0 0 -0.4"/><axis xyz="0 1 0"/>
  </joint>
  <joint name="toe_fixed" type="fixed">
    <parent link="shin"/><child link="toe"/><origin xyz="0.1 0 -0.4"/>
  </joint>
</robot>
"""
SPHERE = '<sphere radius="0.05"/>'
TETRA_OBJ = "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"

CALIBRATION = """
[cam_0]
name = "front"
size = [{w}, {h}]
matrix = [[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [1.5707963267948966, 0.0, 0.0]
translation = [0.0, 0.5, 3.0]
fisheye = false

[cam_1]
name = "left"
size = [{w}, {h}]
matrix = [[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [1.2, -1.2, -1.2]
translation = [0.0, 0.5, 3.0]
fisheye = false

[metadata]
units = "m"
"""

SESSION_TOML = """
[session]
name = "tiny"
fps = 25.0
operator = "kept"

[model]
urdf = "model/subject.urdf"
root_xyz = [0.0, 0.0, 1.0]
root_rpy = [0.0, 0.0, 0.5]

[initial]
hip = 0.3
knee = -0.2

[notes]
text = "unknown tables are kept"
"""


def pattern(cam: int, k: int, w: int = W, h: int = H) -> np.ndarray:
    """A distinct uint8 test image per camera and frame."""
    y, x = np.mgrid[0:h, 0:w]
    return ((x * 7 + y * 3 + 40 * cam + 11 * k) % 256).astype(np.uint8)


def make_session(root: Path, *, n: int = N, video: bool = False, masks: bool = False) -> Path:
    root.mkdir(parents=True)
    (root / "session.toml").write_text(SESSION_TOML)
    (root / "calibration.toml").write_text(CALIBRATION.format(w=W, h=H))
    (root / "model").mkdir()
    (root / "model" / "subject.urdf").write_text(URDF.format(shin=SPHERE))
    for c, cam in enumerate(CAMS):
        write_png(root / "background" / f"{cam}.png", np.full((H, W), 10 + c, np.uint8))
        if video:
            write_video(
                root / "videos" / f"{cam}.mp4", (pattern(c, k) for k in range(n)), 25.0, lossless=True
            )
        else:
            for k in range(n):
                write_png(root / "frames" / cam / f"{k:06d}.png", pattern(c, k))
        if masks:
            for k in range(n):
                write_png(root / "masks" / cam / f"{k:06d}.png", pattern(c, k) > 128)
    return root


@pytest.fixture
def session_dir(tmp_path) -> Path:
    return make_session(tmp_path / "s")


def expect(exc_type, path: Path, *words, **kw):
    """Open the session and assert a one-line error naming ``path`` and all ``words``."""

    root = kw.pop("root")
    with pytest.raises(exc_type) as info:
        open_session(root, **kw)
    err = info.value
    msg = str(err)
    assert "\n" not in msg
    assert Path(err.path) == Path(path).absolute(), msg
    for w in words:
        assert w in msg, msg
    return err


def edit_toml(root: Path, old: str, new: str) -> None:
    p = root / "session.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))


# ----------------------------------------------------------------------------------------
# a valid session
# ----------------------------------------------------------------------------------------
def test_valid_session_opens_and_reads_frames(session_dir):
    s = open_session(session_dir)
    assert s.name == "tiny" and s.fps == 25.0 and s.n_frames == N
    assert s.camera_names == CAMS and not s.has_masks
    assert s.root_xyz == (0.0, 0.0, 1.0) and s.root_rpy == (0.0, 0.0, 0.5)
    assert s.initial == {"hip": 0.3, "knee": -0.2}
    assert s.joint_names == ("hip", "knee")
    assert s.link_names == ("pelvis", "thigh", "shin", "toe")
    assert s.extra == {"session": {"operator": "kept"}, "notes": {"text": "unknown tables are kept"}}
    assert s.urdf_path == (session_dir / "model" / "subject.urdf").absolute()
    np.testing.assert_array_equal(s.initial_q(), [0.3, -0.2])
    for c, cam in enumerate(CAMS):
        for k in range(N):
            img = s.frame(cam, k)
            assert img.dtype == np.float32 and img.shape == (H, W)
            np.testing.assert_array_equal(img, (pattern(c, k) / 255.0).astype(np.float32))
        assert s.camera_size(cam) == (W, H)
        np.testing.assert_allclose(s.background(c), (10 + c) / 255.0, rtol=1e-6)
        assert s.mask(cam, 0) is None
    both = s.frames(2)
    assert len(both) == 2
    np.testing.assert_array_equal(both[1], s.frame(1, 2))
    np.testing.assert_array_equal(s.frame(-1, 0), s.frame("left", 0))
    np.testing.assert_allclose(s.times, np.arange(N) / 25.0)
    with pytest.raises(IndexError):
        s.frame("front", N)
    with pytest.raises(KeyError):
        s.frame("back", 0)
    assert s.ground_truth() is None
    assert pickle.loads(pickle.dumps(s)).frame(0, 1).shape == (H, W)


def test_open_session_is_lazy(session_dir, monkeypatch):
    import torchtrack.io.frames as frames

    calls = []
    real = frames._decode
    monkeypatch.setattr(frames, "_decode", lambda *a, **k: calls.append(a) or real(*a, **k))
    s = open_session(session_dir)
    assert calls == []  # only headers were read
    s.frame(0, 1)
    assert len(calls) == 1


def test_model_and_root_pose_use_the_real_model(session_dir):
    s = open_session(session_dir)
    model = s.load_model(node_budget=20, dtype=torch.float64)
    assert tuple(model.joint_names) == s.joint_names
    assert tuple(model.link_names) == s.link_names
    T = s.root_pose()
    assert T.shape == (4, 4)
    c, sn = math.cos(0.5), math.sin(0.5)
    expected = torch.tensor([[c, -sn, 0, 0], [sn, c, 0, 0], [0, 0, 1, 1.0], [0, 0, 0, 1]], dtype=T.dtype)
    torch.testing.assert_close(T, expected)
    assert len(s.cameras) == 2 and s.cameras.sizes.tolist() == [[W, H], [W, H]]


def test_16bit_and_colour_png(session_dir):
    a16 = (np.arange(W * H, dtype=np.uint32).reshape(H, W) * 83 % 65536).astype(np.uint16)
    write_png(session_dir / "frames" / "front" / "000001.png", a16)
    rgb = np.stack([pattern(0, 0), pattern(1, 1), pattern(0, 3)], axis=-1)
    Image.fromarray(rgb, "RGB").save(session_dir / "frames" / "front" / "000002.png")
    rgba = np.concatenate([rgb, np.full((H, W, 1), 7, np.uint8)], axis=-1)
    Image.fromarray(rgba, "RGBA").save(session_dir / "frames" / "front" / "000003.png")
    s = open_session(session_dir)
    np.testing.assert_allclose(s.frame(0, 1), a16 / 65535.0, rtol=0, atol=1e-7)
    lum = (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]) / 255.0
    np.testing.assert_allclose(s.frame(0, 2), lum, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s.frame(0, 3), lum, rtol=0, atol=1e-6)  # alpha ignored


def test_corrupt_png_is_a_frame_error(session_dir):
    good = (session_dir / "frames" / "left" / "000002.png").read_bytes()
    (session_dir / "frames" / "left" / "000002.png").write_bytes(good[: len(good) // 2])  # truncated data
    (session_dir / "frames" / "left" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    s = open_session(session_dir)  # frame 0 is fine: the session opens
    for k in (2, 3):
        with pytest.raises(FrameError) as info:
            s.frame("left", k)
        assert Path(info.value.path).name == f"00000{k}.png" and "\n" not in str(info.value)
    assert isinstance(info.value, SessionError)
    s.frame("left", 1)


def test_wrong_size_later_frame_is_a_frame_error(session_dir):
    write_png(session_dir / "frames" / "front" / "000002.png", np.zeros((H, W + 2), np.uint8))
    s = open_session(session_dir)
    with pytest.raises(FrameError, match=f"{W + 2}x{H}.*{W}x{H}"):
        s.frame("front", 2)


def test_missing_middle_frame(session_dir):
    (session_dir / "frames" / "front" / "000001.png").unlink()
    (session_dir / "frames" / "left" / "000002.png").unlink()
    s = open_session(session_dir)
    assert s.n_frames == N
    assert s.missing_frames("front") == (1,) and s.missing_frames("left") == (2,)
    with pytest.raises(FrameError) as info:
        s.frame("front", 1)
    assert info.value.path.endswith("000001.png") and "missing" in str(info.value)
    s.frame("front", 2)
    assert "1 missing frame(s): 1" in describe_session(s)


def test_video_session(tmp_path):
    s = open_session(make_session(tmp_path / "v", n=12, video=True))
    assert s.n_frames == 12 and s.source("front")[0] == "video"
    for k in [0, 1, 2, 11, 3, 0, 7]:  # forwards, then backwards (re-seek)
        for c, cam in enumerate(CAMS):
            np.testing.assert_allclose(s.frame(cam, k) * 255.0, pattern(c, k), atol=1.01)
    assert "video" in describe_session(s)
    s2 = pickle.loads(pickle.dumps(s))
    np.testing.assert_allclose(s2.frame(1, 5) * 255.0, pattern(1, 5), atol=1.01)


def test_masks_and_no_background(tmp_path):
    root = make_session(tmp_path / "m", masks=True)
    shutil.rmtree(root / "background")
    s = open_session(root)
    assert s.has_masks and s.background("front") is None
    for c, cam in enumerate(CAMS):
        m = s.mask(cam, 2)
        assert m.dtype == np.bool_
        np.testing.assert_array_equal(m, pattern(c, 2) > 128)
    (root / "masks" / "left" / "000001.png").unlink()
    s = open_session(root)
    with pytest.raises(FrameError):
        s.mask("left", 1)


def test_describe_session(session_dir):
    text = describe_session(open_session(session_dir))
    for part in (
        "'tiny'",
        "25 fps",
        f"front: {W}x{H}",
        "masks: no",
        "ground truth: no",
        "2 joints: hip, knee",
    ):
        assert part in text, text
    assert len(text.splitlines()) <= 10


def test_ground_truth(session_dir):
    frames = np.arange(N)
    times = frames / 25.0
    q = np.random.default_rng(1).normal(size=(N, 2))
    poses = np.tile(np.eye(4), (N, 1, 1, 1))
    poses[..., :3, 3] = np.random.default_rng(2).normal(size=(N, 1, 3))
    write_results(
        session_dir / "ground_truth",
        joint_names=["hip", "knee"],
        frames=frames,
        times=times,
        q=q,
        link_names=["toe"],
        link_poses=poses,
        run_info={},
    )
    gt = open_session(session_dir).ground_truth()
    np.testing.assert_array_equal(gt.joints.q, q)
    np.testing.assert_array_equal(gt.links.positions, poses[..., :3, 3])
    assert "ground truth: yes" in describe_session(open_session(session_dir))
    jp = session_dir / "ground_truth" / "joints.csv"
    jp.write_text(jp.read_text().replace("frame,time_s", "frame,time"))
    with pytest.raises(SessionError) as info:
        open_session(session_dir).ground_truth()
    assert info.value.path == str(jp) and "frame,time_s" in str(info.value)


# ----------------------------------------------------------------------------------------
# validation: one test per error
# ----------------------------------------------------------------------------------------
def test_missing_session_folder(tmp_path):
    expect(SessionError, tmp_path / "nope", "not found", root=tmp_path / "nope")


def test_missing_session_toml(session_dir):
    (session_dir / "session.toml").unlink()
    expect(SessionError, session_dir / "session.toml", "missing", root=session_dir)


def test_missing_calibration_toml(session_dir):
    (session_dir / "calibration.toml").unlink()
    expect(SessionError, session_dir / "calibration.toml", "missing", root=session_dir)


def test_missing_model_folder(session_dir):
    shutil.rmtree(session_dir / "model")
    expect(SessionError, session_dir / "model", "missing model folder", root=session_dir)


def test_missing_urdf(session_dir):
    (session_dir / "model" / "subject.urdf").unlink()
    expect(SessionError, session_dir / "model" / "subject.urdf", "missing URDF", root=session_dir)


def test_urdf_outside_session(session_dir, tmp_path):
    shutil.copy(session_dir / "model" / "subject.urdf", tmp_path / "elsewhere.urdf")
    edit_toml(session_dir, 'urdf = "model/subject.urdf"', 'urdf = "../elsewhere.urdf"')
    expect(SessionError, session_dir / "session.toml", "outside the session folder", root=session_dir)
    assert open_session(session_dir, allow_outside_meshes=True).urdf_path == (tmp_path / "elsewhere.urdf")


def test_malformed_session_toml(session_dir):
    edit_toml(session_dir, "fps = 25.0", "fps = = 25.0")
    expect(SessionError, session_dir / "session.toml", "malformed TOML", "line 4", root=session_dir)


@pytest.mark.parametrize(
    "old,new,words",
    [
        ("fps = 25.0", "rate = 25.0", ("missing required key", "[session] fps")),
        (
            'urdf = "model/subject.urdf"',
            'file = "model/subject.urdf"',
            ("missing required key", "[model] urdf"),
        ),
        ("[session]", "[sessions]", ("missing required key", "[session] fps")),
    ],
)
def test_missing_required_key(session_dir, old, new, words):
    edit_toml(session_dir, old, new)
    expect(SessionError, session_dir / "session.toml", *words, root=session_dir)


@pytest.mark.parametrize("fps", ["nan", "inf", "0.0", "-30.0", '"30"', "true"])
def test_bad_fps(session_dir, fps):
    edit_toml(session_dir, "fps = 25.0", f"fps = {fps}")
    expect(SessionError, session_dir / "session.toml", "[session] fps", root=session_dir)


@pytest.mark.parametrize(
    "old,new,words",
    [
        ("root_xyz = [0.0, 0.0, 1.0]", "root_xyz = [0.0, nan, 1.0]", ("root_xyz", "finite")),
        ("root_xyz = [0.0, 0.0, 1.0]", "root_xyz = [0.0, 1.0]", ("root_xyz", "3 numbers")),
        ("root_rpy = [0.0, 0.0, 0.5]", "root_rpy = [inf, 0.0, 0.5]", ("root_rpy", "finite")),
        ("root_rpy = [0.0, 0.0, 0.5]", "root_rpy = [0.0, 0.0, 0.5, 0.0]", ("root_rpy", "3 numbers")),
    ],
)
def test_bad_root_pose(session_dir, old, new, words):
    edit_toml(session_dir, old, new)
    expect(SessionError, session_dir / "session.toml", *words, root=session_dir)


def test_unknown_initial_joint(session_dir):
    edit_toml(session_dir, "knee = -0.2", "kneee = -0.2")
    expect(SessionError, session_dir / "session.toml", "unknown joint 'kneee'", "'knee'", root=session_dir)


def test_fixed_joint_in_initial_is_unknown(session_dir):
    edit_toml(session_dir, "knee = -0.2", "toe_fixed = 0.1")
    expect(SessionError, session_dir / "session.toml", "unknown joint 'toe_fixed'", root=session_dir)


@pytest.mark.parametrize("value", ["nan", "-inf", '"a lot"'])
def test_bad_initial_value(session_dir, value):
    edit_toml(session_dir, "knee = -0.2", f"knee = {value}")
    expect(SessionError, session_dir / "session.toml", "[initial] knee", root=session_dir)


def test_calibration_error_passes_through(session_dir):
    p = session_dir / "calibration.toml"
    p.write_text(p.read_text().replace("translation = [0.0, 0.5, 3.0]\n", "", 1))
    err = expect(CalibrationError, p, "translation", root=session_dir)
    assert type(err) is CalibrationError


def test_missing_mesh_is_a_model_error(session_dir):
    urdf = session_dir / "model" / "subject.urdf"
    urdf.write_text(URDF.format(shin='<mesh filename="meshes/shin.obj"/>'))
    expect(ModelError, urdf, "shin.obj", root=session_dir)
    (session_dir / "model" / "meshes").mkdir()
    (session_dir / "model" / "meshes" / "shin.obj").write_text(TETRA_OBJ)
    open_session(session_dir)


def test_mesh_outside_session_is_a_model_error(session_dir, tmp_path):
    (tmp_path / "shin.obj").write_text(TETRA_OBJ)
    urdf = session_dir / "model" / "subject.urdf"
    urdf.write_text(URDF.format(shin='<mesh filename="../../shin.obj"/>'))
    expect(ModelError, urdf, "outside", root=session_dir)
    s = open_session(session_dir, allow_outside_meshes=True)
    assert s.load_model(node_budget=10).n_dof == 2


def test_missing_camera_folder(session_dir):
    shutil.rmtree(session_dir / "frames" / "left")
    expect(
        SessionError, session_dir / "frames" / "left", "missing camera folder", "left.mp4", root=session_dir
    )


def test_missing_background(session_dir):
    (session_dir / "background" / "front.png").unlink()
    expect(SessionError, session_dir / "background" / "front.png", "missing background", root=session_dir)


def test_background_of_wrong_size(session_dir):
    write_png(session_dir / "background" / "left.png", np.zeros((H + 1, W), np.uint8))
    expect(
        SessionError, session_dir / "background" / "left.png", f"{W}x{H + 1}", f"{W}x{H}", root=session_dir
    )


def test_first_frame_of_wrong_size(session_dir):
    write_png(session_dir / "frames" / "left" / "000000.png", np.zeros((H, W - 2), np.uint8))
    expect(
        SessionError,
        session_dir / "frames" / "left" / "000000.png",
        f"{W - 2}x{H}",
        f"{W}x{H}",
        root=session_dir,
    )


def test_unequal_frame_counts(session_dir):
    write_png(session_dir / "frames" / "left" / f"{N + 1:06d}.png", pattern(1, 0))  # left: N + 2 frames
    expect(SessionError, session_dir / "frames" / "left", f"{N + 2} frames", f"has {N}", root=session_dir)


def test_frames_not_numbered_from_zero(session_dir):
    (session_dir / "frames" / "front" / "000000.png").unlink()
    expect(
        SessionError,
        session_dir / "frames" / "front" / "000001.png",
        "numbered from 000000",
        root=session_dir,
    )


@pytest.mark.parametrize("bad", ["frame1.png", "1.png", "0000001.png", "000004.jpg"])
def test_badly_named_frame_file(session_dir, bad):
    write_png(session_dir / "frames" / "front" / "x.png", pattern(0, 0))
    (session_dir / "frames" / "front" / "x.png").rename(session_dir / "frames" / "front" / bad)
    expect(SessionError, session_dir / "frames" / "front" / bad, "unexpected entry", root=session_dir)


def test_empty_frame_folder(session_dir):
    for p in (session_dir / "frames" / "left").iterdir():
        p.unlink()
    (session_dir / "frames" / "left" / ".DS_Store").write_text("")  # hidden files are ignored
    expect(SessionError, session_dir / "frames" / "left", "no frames", root=session_dir)


def test_masks_missing_a_camera(tmp_path):
    root = make_session(tmp_path / "m", masks=True)
    shutil.rmtree(root / "masks" / "front")
    expect(SessionError, root / "masks" / "front", "missing mask folder", root=root)


def test_mask_beyond_last_frame(tmp_path):
    root = make_session(tmp_path / "m", masks=True)
    write_png(root / "masks" / "left" / f"{N:06d}.png", pattern(1, 0) > 0)
    expect(SessionError, root / "masks" / "left" / f"{N:06d}.png", "beyond the last frame", root=root)


def test_unreadable_video(tmp_path):
    root = make_session(tmp_path / "v", n=3, video=True)
    (root / "videos" / "left.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(200))
    expect(SessionError, root / "videos" / "left.mp4", "unreadable video", root=root)


def test_video_of_wrong_size(tmp_path):
    root = make_session(tmp_path / "v", n=3, video=True)
    write_video(root / "videos" / "left.mp4", [np.zeros((H, W + 2), np.uint8)] * 3, 25.0)
    expect(SessionError, root / "videos" / "left.mp4", f"{W + 2}x{H}", f"{W}x{H}", root=root)


def test_unequal_video_frame_counts(tmp_path):
    root = make_session(tmp_path / "v", n=3, video=True)
    write_video(root / "videos" / "left.mp4", [pattern(1, 0)] * 5, 25.0)
    expect(SessionError, root / "videos" / "left.mp4", "5 frames", "has 3", root=root)


# ----------------------------------------------------------------------------------------
# the writer
# ----------------------------------------------------------------------------------------
def _writer_inputs(tmp_path):
    from torchtrack.camera import Cameras

    model = tmp_path / "model_src"
    model.mkdir()
    (model / "subject.urdf").write_text(URDF.format(shin=SPHERE))
    eyes = torch.tensor([[3.0, 0.0, 1.0], [0.0, 3.0, 1.0]], dtype=torch.float64)
    cams = Cameras.look_at(list(CAMS), eyes, torch.tensor([[0.0, 0.0, 1.0]] * 2), size=(W, H), focal=30.0)
    return model, cams


def test_session_writer_round_trip(tmp_path):
    model, cams = _writer_inputs(tmp_path)
    out = tmp_path / "written"
    T = 3
    rng = np.random.default_rng(3)
    q = rng.normal(size=(T, 2))
    poses = np.tile(np.eye(4), (T, 4, 1, 1))
    poses[..., :3, 3] = rng.normal(size=(T, 4, 3))
    kw = dict(
        name="synthetic",
        fps=30.0,
        model_dir=model,
        urdf_name="subject.urdf",
        cameras=cams,
        root_xyz=(0.0, 0.1, 0.9),
        initial={"knee": 0.5},
        extra={"generator": {"seed": 3}},
    )
    with SessionWriter(out, **kw) as w:
        assert w.partial.is_dir() and not out.exists()
        for c, cam in enumerate(CAMS):
            w.write_background(cam, np.full((H, W), 0.25))
            for k in range(T):
                w.write_frame(c, k, pattern(c, k))
                w.write_mask(cam, k, pattern(c, k) > 100)
        w.write_ground_truth(
            ["hip", "knee"], np.arange(T), np.arange(T) / 30.0, q, ["pelvis", "thigh", "shin", "toe"], poses
        )
    assert out.is_dir() and not (tmp_path / "written.partial").exists()
    s = open_session(out)
    assert (s.name, s.fps, s.n_frames, s.has_masks) == ("synthetic", 30.0, T, True)
    assert s.root_xyz == (0.0, 0.1, 0.9) and s.initial == {"knee": 0.5}
    assert s.extra == {"generator": {"seed": 3}}
    torch.testing.assert_close(s.cameras.K, cams.K, rtol=0, atol=0)
    torch.testing.assert_close(s.cameras.R, cams.R, rtol=0, atol=1e-15)
    for c, cam in enumerate(CAMS):
        np.testing.assert_allclose(s.background(cam), 64 / 255.0, rtol=1e-6)
        for k in range(T):
            np.testing.assert_array_equal(s.frame(cam, k) * 255.0, pattern(c, k).astype(np.float32))
            np.testing.assert_array_equal(s.mask(cam, k), pattern(c, k) > 100)
    gt = s.ground_truth()
    np.testing.assert_array_equal(gt.joints.q, q)
    np.testing.assert_allclose(gt.links.poses(), poses, atol=1e-12)
    np.testing.assert_allclose(np.abs(gt.links.quats[..., 0]), 1.0)
    assert matrix_to_quaternion(np.eye(3)).tolist() == [1.0, 0.0, 0.0, 0.0]

    # an existing session is not replaced without overwrite=True ...
    with pytest.raises(SessionError, match="overwrite=True"):
        SessionWriter(out, **kw)
    # ... and a failure inside the block leaves the old session and no partial folder
    with pytest.raises(RuntimeError, match="boom"):
        with SessionWriter(out, overwrite=True, **{**kw, "name": "second"}) as w:
            w.write_background(0, np.zeros((H, W), np.uint8))
            raise RuntimeError("boom")
    assert not (tmp_path / "written.partial").exists()
    assert open_session(out).name == "synthetic"


def test_session_writer_validates_before_renaming(tmp_path):
    model, cams = _writer_inputs(tmp_path)
    out = tmp_path / "bad"
    w = SessionWriter(out, name="x", fps=30.0, model_dir=model, urdf_name="subject.urdf", cameras=cams)
    for c in range(2):
        w.write_background(c, np.zeros((H, W), np.uint8))
        w.write_frame(c, 0, pattern(c, 0))
    w.write_frame(1, 1, pattern(1, 1))  # unequal frame counts
    with pytest.raises(SessionError, match="frames but camera"):
        w.close()
    assert not out.exists() and not w.partial.exists()
    w = SessionWriter(out, name="x", fps=30.0, model_dir=model, urdf_name="subject.urdf", cameras=cams)
    with pytest.raises(ValueError, match="must be"):
        w.write_frame(0, 0, np.zeros((H + 1, W), np.uint8))
    w.abort()
    assert not w.partial.exists() and not out.exists()


# ----------------------------------------------------------------------------------------
# frame readers
# ----------------------------------------------------------------------------------------
def test_video_reader_random_access(tmp_path):
    from torchtrack.io import VideoReader

    frames = [pattern(0, k) for k in range(90)]
    write_video(tmp_path / "v.mp4", frames, 30.0, lossless=True, gop=10)
    r = VideoReader(tmp_path / "v.mp4", size=(W, H))
    assert (r.n_frames, r.size) == (90, (W, H))
    order = [*range(0, 90, 7), 89, 0, 55, 54, 3, *np.random.default_rng(0).integers(0, 90, 25).tolist()]
    for k in order:
        np.testing.assert_allclose(r.read(k) * 255.0, frames[k], atol=1.01, err_msg=f"frame {k}")
    assert r._regular  # time stamps were regular: seeks were used, not restarts
    with pytest.raises(IndexError):
        r.read(90)


def test_video_frame_count_by_decoding(tmp_path):
    import av

    from torchtrack.io import VideoReader

    path = tmp_path / "frag.mp4"
    with av.open(str(path), "w", options={"movflags": "frag_keyframe+empty_moov"}) as c:
        s = c.add_stream("libx264", rate=25)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.gop_size = 4
        for k in range(11):
            for p in s.encode(av.VideoFrame.from_ndarray(np.full((H, W), 20 * k, np.uint8), format="gray")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    with av.open(str(path)) as c:
        assert c.streams.video[0].frames == 0  # the container does not say
    r = VideoReader(path)
    assert r.n_frames == 11
    for k in (10, 2, 7, 0):
        assert abs(float(r.read(k).mean()) * 255.0 - 20 * k) < 2.0


def _png_header_only(width: int, height: int) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    )


def test_png_over_the_pixel_limit_is_refused_from_its_header(tmp_path):
    from torchtrack.io import read_png

    path = tmp_path / "bomb.png"
    path.write_bytes(_png_header_only(12000, 12000))
    with pytest.raises(FrameError, match="limit"):
        read_png(path)
    path.write_bytes(b"GIF89a" + bytes(20))  # only PNG is decoded
    with pytest.raises(FrameError, match="not a readable PNG"):
        read_png(path)


def test_to_luminance_of_8_bit_grey_is_the_exact_quotient():
    from torchtrack.io.frames import to_luminance

    a = np.arange(256, dtype=np.uint8).reshape(16, 16)
    out = to_luminance(a, max_value=255)
    assert out.dtype == np.float32 and out.shape == (16, 16)
    assert np.array_equal(out, (a.astype(np.float64) / 255.0).astype(np.float32))
    grey_alpha = np.stack([a, np.full_like(a, 7)], -1)
    assert np.array_equal(to_luminance(grey_alpha, max_value=255), out)
    wide = a.astype(np.uint16) * 257  # the same levels in 16 bits
    assert np.allclose(to_luminance(wide, max_value=65535), out, atol=1e-7)
