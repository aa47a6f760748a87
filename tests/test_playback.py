"""``torchtrack playback``: overlays on the true outline, decodable videos, the plotted kinematics, one-line errors."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy import ndimage

from torchtrack.cli import main
from torchtrack.playback import (
    kinematics_figure,
    kinematics_series,
    landmark_links,
    load_playback,
    overlay_size,
    part_colour,
)

FRAMES = 5
SIZE = (320, 240)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny groove session, tracked, and its playback written by the command line."""
    from torchtrack.config import load_config
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth.generate import synthesize

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("playback")
    session = synthesize("groove", root / "groove", frames=FRAMES, size=SIZE, progress=False)
    config = load_config(None).replace(output={"progress": False, "tensorboard": False})
    out = root / "result"
    info = track_sessions([session], [out], config)
    assert info[0]["frame_counts"]["predicted"] == 0  # every frame has image evidence to draw
    assert main(["playback", str(session), str(out), "--no-progress"]) == 0
    return session, out


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _true_part_labels(session_dir: Path, frame: int) -> list[np.ndarray]:
    """Per camera, ``(H, W)`` part ids of the ground-truth pose, from the independent ray caster."""
    from torchtrack.io import open_session
    from torchtrack.synth.generate import posed_meshes
    from torchtrack.synth.render import Renderer, cameras_from_rig

    s = open_session(session_dir)
    model = s.load_model(node_budget=4, dtype=torch.float64)
    gt = s.ground_truth().links
    poses = gt.poses()[list(gt.frames).index(frame)]
    parts = []
    for name in model.part_names:
        mesh = model.part_meshes[name]
        parts.append((gt.link_names.index(name), np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals),
                      np.asarray(mesh.faces)))
    renderer = Renderer(cameras_from_rig(s.cameras), n_parts=len(parts))
    scene = renderer.build_scene(posed_meshes(parts, poses), list(range(len(parts))))
    return [v.part for v in renderer.render(scene)]


# ----------------------------------------------------------------------------------------
def test_files_exist_and_videos_decode(tracked):
    import av

    session, out = tracked
    folder = out / "playback"
    stills = (0, FRAMES // 2, FRAMES - 1)
    inputs = load_playback(session, out)
    for cam in inputs.session.camera_names:
        video = folder / f"overlay_{cam}.mp4"
        pngs = [np.asarray(Image.open(folder / f"overlay_{cam}_{k:06d}.png")) for k in stills]
        w, h = overlay_size(inputs.session.camera_size(cam), inputs.session.load_model(node_budget=4).part_names)
        assert pngs[0].shape == (h, w, 3) and w > SIZE[0] and h == SIZE[1]
        with av.open(str(video)) as container:
            decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert len(decoded) == FRAMES
        assert decoded[0].shape == (h, w, 3)
        for k, png in zip(stills, pngs):  # the video shows the stills (up to compression)
            assert np.abs(decoded[k].astype(float) - png).mean() < 6.0
    with av.open(str(folder / "model.mp4")) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == FRAMES and decoded[0].shape == (480, 640, 3)
    model_png = np.asarray(Image.open(folder / f"model_{stills[1]:06d}.png"))
    assert model_png.shape == (480, 640, 3)
    px = model_png.reshape(-1, 3).astype(int)
    assert ((px.max(1) - px.min(1)) > 60).sum() > 5000  # the shaded, coloured meshes fill part of the view
    for link in ("chin", "r_fingertip", "l_fingertip"):
        assert (folder / f"kinematics_{link}.png").is_file()
    assert not list(folder.glob(".*"))  # no temporary file left behind


def test_overlay_contour_lies_on_the_true_outline_of_its_part(tracked):
    """Pixels in a part's colour lie within a few pixels of the true silhouette outline and of
    that part's true image region (ray-cast at the ground-truth pose, independent of the tracker)."""
    session, out = tracked
    inputs = load_playback(session, out)
    parts = inputs.session.load_model(node_budget=4).part_names
    k = 0  # the tracker starts from the known pose: a drawing error cannot hide behind a tracking error
    labels = _true_part_labels(session, k)
    checked = 0
    for c, cam in enumerate(inputs.session.camera_names):
        img = np.asarray(Image.open(out / "playback" / f"overlay_{cam}_{k:06d}.png"))[: SIZE[1], : SIZE[0]]
        label = labels[c]
        background = label < 0
        outline = ndimage.binary_dilation(background, structure=np.ones((3, 3), bool)) & ~background
        to_outline = ndimage.distance_transform_edt(~outline)
        near = []
        for p, name in enumerate(parts):
            drawn = (img == np.array(part_colour(p), dtype=np.uint8)).all(-1)
            if drawn.sum() < 15 or (label == p).sum() < 15:
                continue
            to_part = ndimage.distance_transform_edt(label != p)[drawn]
            assert np.quantile(to_part, 0.9) <= 3.0, (cam, name, np.quantile(to_part, [0.5, 0.9]))
            near.append(to_outline[drawn])
            checked += 1
        d = np.concatenate(near)
        assert np.median(d) <= 1.5 and np.quantile(d, 0.95) <= 3.5, (cam, np.quantile(d, [0.5, 0.95]))
    assert checked >= 12  # most parts in every camera were drawn and checked


def test_overlay_contour_check_fails_for_a_wrong_camera(tracked):
    """The outline check above can fail: another camera's overlay does not lie on this camera's outline."""
    session, out = tracked
    inputs = load_playback(session, out)
    k = FRAMES - 1
    labels = _true_part_labels(session, k)
    names = inputs.session.camera_names
    img = np.asarray(Image.open(out / "playback" / f"overlay_{names[1]}_{k:06d}.png"))[: SIZE[1], : SIZE[0]]
    drawn = np.zeros(img.shape[:2], bool)
    for p in range(7):
        drawn |= (img == np.array(part_colour(p), dtype=np.uint8)).all(-1)
    background = labels[0] < 0
    outline = ndimage.binary_dilation(background, structure=np.ones((3, 3), bool)) & ~background
    d = ndimage.distance_transform_edt(~outline)[drawn]
    assert np.quantile(d, 0.95) > 4.0


def test_forces_are_drawn_only_for_selected_parts(tracked):
    from torchtrack.playback import OverlayRenderer

    session, out = tracked
    inputs = load_playback(session, out)
    renderer = OverlayRenderer(inputs)
    k = FRAMES // 2
    run_cams = inputs.frame_info[k]["cameras"]
    n_forces = 0
    for ov in renderer.analyse(k):
        for p, part in enumerate(renderer.part_names):
            assert bool(ov.selected[p]) == (ov.camera in run_cams[part])
            if not ov.selected[p]:
                assert not (ov.force_part == p).any()
        n_forces += len(ov.force_part)
        # a force runs from an image contour point to its node's projection: short on a tracked frame
        assert np.median(np.linalg.norm(ov.force_from - ov.force_to, axis=1)) < 3.0
    assert n_forces > 50


def test_plotted_kinematics_are_the_result_files(tracked):
    session, out = tracked
    inputs = load_playback(session, out)
    assert set(landmark_links(inputs.session.urdf)) == {"chin", "r_fingertip", "l_fingertip"}
    link = "r_fingertip"
    series = kinematics_series(inputs, [link])[link]
    fig = kinematics_figure(series)
    axes = {ax.get_gid(): ax for ax in fig.axes}
    lines = {gid: {ln.get_label(): ln for ln in axes[gid].lines} for gid in ("position", "velocity", "acceleration")}
    kin = [r for r in _read_csv(out / "kinematics.csv") if r["link"] == link]
    pos = [r for r in _read_csv(out / "links.csv") if r["link"] == link]
    truth = [r for r in _read_csv(session / "ground_truth" / "links.csv") if r["link"] == link]
    t = np.array([float(r["time_s"]) for r in kin])
    p = np.array([[float(r[c]) for c in "xyz"] for r in pos])
    g = np.array([[float(r[c]) for c in "xyz"] for r in truth])
    for j, c in enumerate("xyz"):
        ln = lines["velocity"][f"v{c}"]
        np.testing.assert_array_equal(ln.get_xdata(), t)
        np.testing.assert_array_equal(ln.get_ydata(), [float(r[f"v{c}"]) for r in kin])
        np.testing.assert_array_equal(lines["acceleration"][f"a{c}"].get_ydata(), [float(r[f"a{c}"]) for r in kin])
        np.testing.assert_allclose(lines["position"][c].get_ydata(), (p[:, j] - p[:, j].mean()) * 1000, atol=1e-9)
        np.testing.assert_allclose(
            lines["position"][f"{c} truth"].get_ydata(), (g[:, j] - p[:, j].mean()) * 1000, atol=1e-9
        )
        assert lines["velocity"][f"v{c} truth"].get_linestyle() == "--"
    # a sub-range plots the same numbers, cut
    part = kinematics_series(inputs, [link], (1, 3))[link]
    np.testing.assert_array_equal(part.velocity, series.velocity[1:3])
    assert part.truth_position.shape == (2, 3)


def test_no_video_writes_stills_only_and_overwrite_is_required(tracked, tmp_path, capsys):
    session, out = tracked
    copy = tmp_path / "result"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("playback"))
    args = ["playback", str(session), str(copy), "--no-video", "--no-progress", "--cameras", "front",
            "--stills", "1,3", "--links", "head", "--only", "overlay,kinematics"]
    assert main(args) == 0
    names = sorted(p.name for p in (copy / "playback").iterdir())
    assert names == ["kinematics_head.png", "overlay_front_000001.png", "overlay_front_000003.png"]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0]
    assert main([*args, "--overwrite"]) == 0


def _error(capsys, args) -> str:
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchtrack: error: "), err
    return err[0]


def test_bad_inputs_are_one_line_exit_2(tracked, tmp_path, capsys):
    session, out = tracked
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "run.json" in _error(capsys, ["playback", str(session), str(empty)])
    assert "missing result folder" in _error(capsys, ["playback", str(session), str(tmp_path / "nowhere")])

    broken = tmp_path / "broken"
    shutil.copytree(out, broken, ignore=shutil.ignore_patterns("playback"))
    (broken / "run.json").write_text("{not json")
    assert "run.json" in _error(capsys, ["playback", str(session), str(broken)])

    other = tmp_path / "other"  # a result whose joints are not this session model's
    shutil.copytree(out, other, ignore=shutil.ignore_patterns("playback"))
    text = (other / "joints.csv").read_text()
    (other / "joints.csv").write_text(text.replace("r_elbow", "knee", 1))
    msg = _error(capsys, ["playback", str(session), str(other)])
    assert "joints.csv" in msg and "knee" in msg

    base = ["playback", str(session), str(out), "--overwrite", "--no-video"]
    assert "calibration.toml" in _error(capsys, [*base, "--cameras", "back"])
    assert "links.csv" in _error(capsys, [*base, "--links", "tail"])
    assert "frame range" in _error(capsys, [*base, "--frames", "2", "99"])
    assert "still frame" in _error(capsys, [*base, "--stills", "42"])
