"""Results files: round trip, kinematics, quaternion continuity, atomicity, refusal to overwrite, readers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import torchtrack.io.results as results
from torchtrack.errors import SessionError, TorchtrackError
from torchtrack.io import finite_differences, read_joints_csv, read_links_csv, write_results
from torchtrack.io.results import (
    KINEMATICS_COLUMNS,
    continuous_quaternions,
    matrix_to_quaternion,
    quaternion_to_matrix,
)

JOINTS = ["hip_x", "hip_y", "knee"]
LINKS = ["pelvis", "thigh", "shin", "toe tip"]


def random_poses(rng, T: int, L: int) -> np.ndarray:
    P = np.tile(np.eye(4), (T, L, 1, 1))
    P[..., :3, :3] = Rotation.random(T * L, random_state=rng).as_matrix().reshape(T, L, 3, 3)
    P[..., :3, 3] = rng.normal(size=(T, L, 3))
    return P


def make_inputs(T: int = 7, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.02, 0.05, size=T))
    return dict(
        joint_names=JOINTS,
        frames=np.arange(T) + 3,
        times=times,
        q=rng.normal(size=(T, len(JOINTS))),
        link_names=LINKS,
        link_poses=random_poses(rng, T, len(LINKS)),
        run_info={
            "config": {"sigma": 0.5},
            "device": "cpu",
            "frame_ms": np.array([1.5, 2.5]),
            "missing": [5],
            "out": Path("results/x"),
            "n": np.int64(3),
        },
    )


def read_csv_rows(path: Path) -> list[list[str]]:
    return [line.split(",") for line in path.read_text().splitlines()]


def test_round_trip(tmp_path):
    inp = make_inputs()
    out = write_results(tmp_path / "out", **inp)
    assert sorted(p.name for p in out.iterdir()) == ["joints.csv", "kinematics.csv", "links.csv", "run.json"]
    j = read_joints_csv(out / "joints.csv")
    assert j.names == tuple(JOINTS)
    np.testing.assert_array_equal(j.frames, inp["frames"])
    np.testing.assert_array_equal(j.times, inp["times"])  # repr round-trips exactly
    np.testing.assert_allclose(j.q, inp["q"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(j.column("knee"), inp["q"][:, 2])
    lt = read_links_csv(out / "links.csv")
    assert lt.link_names == tuple(LINKS)
    np.testing.assert_array_equal(lt.frames, inp["frames"])
    np.testing.assert_allclose(lt.positions, inp["link_poses"][..., :3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(lt.poses(), inp["link_poses"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(lt.quats, axis=-1), 1.0, atol=1e-12)
    info = json.loads((out / "run.json").read_text())
    assert info == {
        "config": {"sigma": 0.5},
        "device": "cpu",
        "frame_ms": [1.5, 2.5],
        "missing": [5],
        "out": "results/x",
        "n": 3,
    }
    assert (out / "run.json").read_text().startswith("{\n  ")  # pretty
    header = read_csv_rows(out / "links.csv")[0]
    assert header == ["frame", "time_s", "link", "x", "y", "z", "qw", "qx", "qy", "qz"]
    assert read_csv_rows(out / "joints.csv")[0] == ["frame", "time_s", *JOINTS]
    assert read_csv_rows(out / "kinematics.csv")[0] == list(KINEMATICS_COLUMNS)


def test_torch_and_float32_inputs(tmp_path):
    inp = make_inputs(T=4)
    inp = {
        **inp,
        "q": torch.tensor(inp["q"], dtype=torch.float32),
        "link_poses": torch.tensor(inp["link_poses"], dtype=torch.float32),
    }
    write_results(tmp_path / "o", **inp)
    j = read_joints_csv(tmp_path / "o" / "joints.csv")
    np.testing.assert_array_equal(j.q, inp["q"].double().numpy())  # float32 values written exactly


def test_matrix_to_quaternion_against_scipy():
    rng = np.random.default_rng(1)
    R = Rotation.random(500, random_state=rng)
    angles = np.array([np.pi, np.pi - 1e-7, 1e-9, 0.0])  # half-turns and near-identity
    axes = rng.normal(size=(4, 3))
    R2 = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    for rot in (R, R2):
        q = matrix_to_quaternion(rot.as_matrix())
        ref = rot.as_quat()[:, [3, 0, 1, 2]]  # scipy is scalar-last
        dots = np.abs(np.sum(q * ref, axis=-1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(q), rot.as_matrix(), atol=1e-12)


def test_quaternion_sign_continuity(tmp_path):
    T = 200
    t = np.linspace(0.0, 2.0, T)
    angle = 4.0 * np.pi * t / 2.0  # two full turns about a tilted axis: q = -q at every 2*pi
    axis = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    R = Rotation.from_rotvec(angle[:, None] * axis).as_matrix()
    P = np.tile(np.eye(4), (T, 1, 1, 1))
    P[:, 0, :3, :3] = R
    raw = matrix_to_quaternion(R)
    assert (np.sum(raw[1:] * raw[:-1], axis=-1) < 0).any()  # the canonical form does flip
    write_results(
        tmp_path / "o",
        joint_names=[],
        frames=np.arange(T),
        times=t,
        q=np.zeros((T, 0)),
        link_names=["spinner"],
        link_poses=P,
        run_info={},
    )
    q = read_links_csv(tmp_path / "o" / "links.csv").quats[:, 0]
    assert q[0, 0] >= 0
    assert (np.sum(q[1:] * q[:-1], axis=-1) > 0.9).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
    # a half-way quaternion (w = cos(pi/2) = 0 at one full turn) is continuous with its neighbours
    qc = continuous_quaternions(raw[:, None])[:, 0]
    np.testing.assert_allclose(np.abs(qc), np.abs(raw), atol=1e-15)


def test_kinematics_of_constant_acceleration(tmp_path):
    rng = np.random.default_rng(2)
    T, L = 9, 2
    t = np.cumsum(rng.uniform(0.02, 0.06, size=T))  # irregular time stamps
    x0, v0, a = rng.normal(size=(L, 3)), rng.normal(size=(L, 3)), rng.normal(size=(L, 3))
    pos = x0 + v0 * t[:, None, None] + 0.5 * a * t[:, None, None] ** 2
    P = np.tile(np.eye(4), (T, L, 1, 1))
    P[..., :3, 3] = pos
    write_results(
        tmp_path / "o",
        joint_names=["j"],
        frames=np.arange(T),
        times=t,
        q=np.zeros((T, 1)),
        link_names=["a", "b"],
        link_poses=P,
        run_info={},
    )
    rows = read_csv_rows(tmp_path / "o" / "kinematics.csv")[1:]
    assert len(rows) == T * L
    assert [r[2] for r in rows[:4]] == ["a", "b", "a", "b"]
    k = np.array([[float(x) for x in r[3:]] for r in rows]).reshape(T, L, 6)
    np.testing.assert_array_equal(np.array([float(r[1]) for r in rows]).reshape(T, L)[:, 0], t)
    v_exact = v0 + a * t[:, None, None]
    np.testing.assert_allclose(k[..., :3], v_exact, rtol=0, atol=1e-9)  # inside and at the ends
    np.testing.assert_allclose(k[..., 3:], np.broadcast_to(a, (T, L, 3)), rtol=0, atol=1e-7)


def test_finite_differences_against_numpy_gradient():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.01, 0.05, size=30))
    x = np.sin(3 * t)[:, None] * np.array([1.0, -2.0])
    v, a = finite_differences(t, x)
    np.testing.assert_allclose(v, np.gradient(x, t, axis=0, edge_order=2), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(v[1:-1], 3 * np.cos(3 * t[1:-1])[:, None] * [1.0, -2.0], atol=0.03)  # O(h^2)
    np.testing.assert_allclose(
        a[2:-2], -9 * np.sin(3 * t[2:-2])[:, None] * [1.0, -2.0], atol=1.0
    )  # O(h) on an irregular grid
    v1, a1 = finite_differences(t[:1], x[:1])
    assert not v1.any() and not a1.any()
    v2, a2 = finite_differences(t[:2], x[:2])
    np.testing.assert_allclose(v2, np.broadcast_to((x[1] - x[0]) / (t[1] - t[0]), (2, 2)))
    assert not a2.any()


def test_refuses_to_overwrite(tmp_path):
    inp = make_inputs()
    write_results(tmp_path / "o", **inp)
    before = (tmp_path / "o" / "joints.csv").read_text()
    with pytest.raises(TorchtrackError) as info:
        write_results(tmp_path / "o", **{**inp, "q": inp["q"] + 1})
    assert info.value.path == str(tmp_path / "o") and "results exist" in str(info.value)
    assert "overwrite" in str(info.value)
    assert (tmp_path / "o" / "joints.csv").read_text() == before
    write_results(tmp_path / "o", **{**inp, "q": inp["q"] + 1}, overwrite=True)
    np.testing.assert_allclose(read_joints_csv(tmp_path / "o" / "joints.csv").q, inp["q"] + 1, atol=1e-12)


@pytest.mark.parametrize("crash_in", ["_link_rows", "_kinematics_rows"])
def test_crash_mid_write_leaves_no_partial_file(tmp_path, monkeypatch, crash_in):
    inp = make_inputs(T=50)
    real = getattr(results, crash_in)

    def crashing(table):
        for i, row in enumerate(real(table)):
            if i == 120:  # after some rows have been written to the temporary file
                raise OSError("disk full")
            yield row

    monkeypatch.setattr(results, crash_in, crashing)
    out = tmp_path / "o"
    with pytest.raises(OSError, match="disk full"):
        write_results(out, **inp)
    names = sorted(p.name for p in out.iterdir())
    final = {"_link_rows": "links.csv", "_kinematics_rows": "kinematics.csv"}[crash_in]
    assert final not in names and "run.json" not in names
    assert all(not n.endswith(".tmp") for n in names), names
    assert "joints.csv" in names  # written completely before the crash


def test_crash_during_overwrite_removes_the_completion_marker(tmp_path, monkeypatch):
    inp = make_inputs()
    out = write_results(tmp_path / "o", **inp)

    def boom(table):
        raise OSError("disk full")
        yield  # pragma: no cover

    monkeypatch.setattr(results, "_kinematics_rows", boom)
    with pytest.raises(OSError):
        write_results(out, **inp, overwrite=True)
    assert not (out / "run.json").exists()  # the results are visibly incomplete
    assert (out / "kinematics.csv").exists()  # the old complete file was never half-overwritten


@pytest.mark.parametrize("what", ["q", "link_poses", "times"])
def test_non_finite_values_are_refused(tmp_path, what):
    inp = make_inputs()
    bad = np.array(inp[what], dtype=np.float64)
    bad.reshape(-1)[5] = np.nan
    with pytest.raises(TorchtrackError, match="non-finite") as info:
        write_results(tmp_path / "o", **{**inp, what: bad})
    assert "\n" not in str(info.value)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_non_finite_run_info_is_refused(tmp_path):
    inp = make_inputs()
    with pytest.raises(TorchtrackError, match="timings.frame_ms\\[1\\]"):
        write_results(tmp_path / "o", **{**inp, "run_info": {"timings": {"frame_ms": [1.0, math.inf]}}})
    assert not (tmp_path / "o").exists()


def test_non_rigid_pose_is_refused(tmp_path):
    inp = make_inputs()
    P = inp["link_poses"].copy()
    P[2, 1, :3, :3] *= 1.1
    with pytest.raises(TorchtrackError, match="'thigh' at frame 5 is not a rigid"):
        write_results(tmp_path / "o", **{**inp, "link_poses": P})


# ----------------------------------------------------------------------------------------
# readers: one-line errors naming the file and line
# ----------------------------------------------------------------------------------------
@pytest.fixture
def written(tmp_path) -> Path:
    return write_results(tmp_path / "o", **make_inputs(T=4))


def _edit(path: Path, fn) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


@pytest.mark.parametrize(
    "edit,words",
    [
        (lambda ls: ["frame,t," + ls[0].split(",", 2)[2], *ls[1:]], ("header must start",)),
        (
            lambda ls: [ls[0], ls[1].replace(ls[1].split(",")[3], "nan"), *ls[2:]],
            ("line 2", "hip_y", "not finite"),
        ),
        (lambda ls: [ls[0], ls[1] + ",1.0", *ls[2:]], ("line 2", "fields")),
        (lambda ls: [ls[0], ls[2], ls[1], *ls[3:]], ("line 3", "does not follow")),
        (lambda ls: [ls[0], "x" + ls[1], *ls[2:]], ("line 2", "whole number")),
        (lambda ls: [ls[0]], ("no data rows",)),
        (lambda ls: [ls[0] + ",knee", *(r + ",0" for r in ls[1:])], ("'knee' appears twice",)),
    ],
)
def test_joints_reader_errors(written, edit, words):
    p = written / "joints.csv"
    _edit(p, edit)
    with pytest.raises(TorchtrackError) as info:
        read_joints_csv(p)
    assert info.value.path == str(p) and "\n" not in str(info.value)
    for w in words:
        assert w in str(info.value), str(info.value)
    with pytest.raises(SessionError):
        read_joints_csv(p, error=SessionError)


def _set_field(line: str, i: int, value: str) -> str:
    f = line.split(",")
    f[i] = value
    return ",".join(f)


@pytest.mark.parametrize(
    "edit,words",
    [
        (lambda ls: [ls[0].replace("qw", "w"), *ls[1:]], ("header must be",)),
        (lambda ls: [ls[0], *ls[1:3], *ls[4:]], ("lacks link",)),  # frame 3 without 'shin'
        (lambda ls: [ls[0], ls[1], ls[1], *ls[2:]], ("line 3", "appears twice")),
        (lambda ls: [ls[0], _set_field(ls[1], 6, "2.0"), *ls[2:]], ("norm", "not 1")),
        (lambda ls: [ls[0], _set_field(ls[1], 4, "inf"), *ls[2:]], ("line 2", "y = 'inf'")),
        (lambda ls: [ls[0], _set_field(ls[2], 1, "9.0"), *ls[2:]], ("differs",)),
        (lambda ls: [ls[0], *ls[5:9], *ls[1:5], *ls[9:]], ("comes after",)),
    ],
)
def test_links_reader_errors(written, edit, words):
    p = written / "links.csv"
    _edit(p, edit)
    with pytest.raises(TorchtrackError) as info:
        read_links_csv(p)
    assert info.value.path == str(p) and "\n" not in str(info.value)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_links_reader_accepts_any_link_order_within_a_frame(written):
    p = written / "links.csv"
    ref = read_links_csv(p)
    _edit(p, lambda ls: [ls[0], *reversed(ls[1:5]), *ls[5:]])  # frame 0's links reversed
    lt = read_links_csv(p)
    assert lt.link_names == tuple(reversed(LINKS))
    np.testing.assert_array_equal(lt.positions[:, ::-1], ref.positions)


def test_missing_file(tmp_path):
    with pytest.raises(TorchtrackError, match="missing file"):
        read_joints_csv(tmp_path / "joints.csv")
