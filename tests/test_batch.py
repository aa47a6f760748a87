"""``torchtrack batch``: every session of an archive, grouped, resumable, on local workers or Ray."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchtrack.batch import SUMMARY_COLUMNS, find_sessions
from torchtrack.cli import main

GOOD = ("a", "x/b")
TIMINGS = ("time_s", "session_frames_per_s")
ACCURACY = ("landmark_mean_mm", "landmark_max_mm", "joint_mean_deg", "joint_max_deg")


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """Two tiny sessions (one nested) and a broken one beside the nested one."""
    from torchtrack.synth.generate import synthesize

    root = tmp_path_factory.mktemp("batch") / "archive"
    synthesize("groove", root / "a", frames=4, size=(240, 180), progress=False, seed=1)
    synthesize("groove", root / "x" / "b", frames=4, size=(240, 180), progress=False, seed=2)
    shutil.copytree(root / "a", root / "x" / "broken")
    (root / "x" / "broken" / "session.toml").write_text("[session\nfps = 30\n")
    return root


def _batch(archive: Path, out: Path, *extra: str) -> int:
    return main(["batch", str(archive), "--out", str(out), *extra])


def _summary(out: Path) -> list[dict[str, str]]:
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == list(SUMMARY_COLUMNS)
    return rows


def _same_summary(a: list[dict[str, str]], b: list[dict[str, str]], accuracy_tol: float = 0.0) -> None:
    """Equal rows and statuses; timings may differ, accuracy by at most ``accuracy_tol``."""
    assert [r["session"] for r in a] == [r["session"] for r in b]
    for ra, rb in zip(a, b):
        for key in SUMMARY_COLUMNS:
            if key in TIMINGS:
                assert (ra[key] == "") == (rb[key] == ""), key
            elif key in ACCURACY and ra[key] and rb[key]:
                assert abs(float(ra[key]) - float(rb[key])) <= accuracy_tol, (ra["session"], key)
            else:
                assert ra[key] == rb[key], (ra["session"], key)


@pytest.fixture(scope="module")
def grouped(archive, tmp_path_factory) -> Path:
    """An uninterrupted run with the default batch size: both good sessions in one group."""
    out = tmp_path_factory.mktemp("grouped") / "results"
    assert _batch(archive, out) == 1  # a session is invalid
    return out


@pytest.fixture(scope="module")
def single(archive, tmp_path_factory) -> Path:
    """An uninterrupted run with one session per group, in this process."""
    out = tmp_path_factory.mktemp("single") / "results"
    assert _batch(archive, out, "--batch-size", "1", "--workers", "1") == 1
    return out


def test_find_sessions_nested_skips_hidden_partial_and_inner(tmp_path):
    for rel in ("a", "x/y", ".hidden/s", "z.partial", "a/inner", "x/y/deeper"):
        (tmp_path / rel).mkdir(parents=True)
        (tmp_path / rel / "session.toml").write_text("")
    (tmp_path / "empty" / "folder").mkdir(parents=True)
    assert [rel for rel, _ in find_sessions(tmp_path)] == ["a", "x/y"]


def test_summary_rows(grouped, archive):
    rows = _summary(grouped)
    assert [r["session"] for r in rows] == ["a", "x/b", "x/broken"]
    by = {r["session"]: r for r in rows}
    broken = by["x/broken"]
    assert broken["status"] == "invalid"
    assert "session.toml" in broken["error"] and "malformed TOML" in broken["error"]
    assert "\n" not in broken["error"] and broken["frames"] == ""
    for rel in GOOD:
        r = by[rel]
        assert r["status"] == "done" and r["error"] == ""
        assert int(r["frames"]) == 4
        assert int(r["tracked"]) + int(r["predicted"]) + int(r["lost"]) == 4
        assert float(r["time_s"]) > 0 and float(r["session_frames_per_s"]) > 0
        for key in ACCURACY:  # ground truth exists: every accuracy column is filled
            assert float(r[key]) >= 0, key
        assert float(r["landmark_max_mm"]) >= float(r["landmark_mean_mm"])
        info = json.loads((grouped / rel / "run.json").read_text())
        assert info["batch_size"] == 2  # compatible sessions shared the filter's batch
        assert Path(info["session"]) == archive / rel
        assert (grouped / rel / "eval.json").is_file()
    assert not (grouped / "x" / "broken").exists()
    assert not list(grouped.rglob("*.tmp"))


def test_summary_mirrors_tracking_results(grouped):
    info = json.loads((grouped / "a" / "run.json").read_text())
    row = next(r for r in _summary(grouped) if r["session"] == "a")
    assert int(row["lost"]) == info["frame_counts"]["lost"]
    assert int(row["tracked"]) == info["frame_counts"]["tracked"]


def test_rerun_keeps_finished_sessions_and_redoes_lost_ones(grouped, single, archive, tmp_path, capsys):
    out = tmp_path / "results"
    shutil.copytree(grouped, out)
    before = (out / "a" / "run.json").stat().st_mtime_ns
    (out / "x" / "b" / "run.json").unlink()  # as if killed between joints.csv and run.json
    for stale in (".joints.csv.k1l2m3.tmp", ".run.json.n4o5p6.tmp"):
        (out / "x" / "b" / stale).write_text("half")
    (out / "x" / "b" / "eval.json").write_text("{stale")
    (out / ".summary.csv.q7r8.tmp").write_text("half")
    capsys.readouterr()
    assert _batch(archive, out) == 1
    printed = capsys.readouterr().out
    assert "1 tracked now, 1 kept from an earlier run" in printed and "x/broken" in printed
    assert (out / "a" / "run.json").stat().st_mtime_ns == before  # not redone
    assert (out / "x" / "b" / "run.json").is_file()
    assert not list(out.rglob("*.tmp"))
    assert json.loads((out / "x" / "b" / "eval.json").read_text())["frames"] == 4
    # a is kept from the grouped run; x/b ran alone this time (a batch of 1), as in the single run: batches
    # of different sizes round differently, which a weakly observed joint of these small images amplifies
    rows, kept, alone = _summary(out), _summary(grouped), _summary(single)
    _same_summary([rows[0], rows[2]], [kept[0], kept[2]])
    _same_summary([rows[1]], [alone[1]])


def test_resume_after_kill_9(archive, single, tmp_path):
    out = tmp_path / "results"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torchtrack", "batch", str(archive), "--out", str(out), "--batch-size", "1"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not list(out.rglob("run.json")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL  # killed mid-run, not finished
    finished = {p: p.stat().st_mtime_ns for p in out.rglob("run.json")}
    assert 1 <= len(finished) < len(GOOD)
    assert not (out / "summary.csv").exists()
    assert main(cmd[3:]) == 1  # the same command again
    for p, mtime in finished.items():
        assert p.stat().st_mtime_ns == mtime  # finished sessions are not redone
    _same_summary(_summary(out), _summary(single))  # same grouping as the uninterrupted run: equal figures
    for rel in GOOD:
        assert (out / rel / "joints.csv").read_bytes() == (single / rel / "joints.csv").read_bytes()


def test_failed_group_is_retried_one_by_one(archive, tmp_path, monkeypatch):
    import torchtrack.pipeline as pipeline
    from torchtrack.errors import TorchtrackError

    real = pipeline.track_sessions

    def flaky(sessions, outs, *args, **kwargs):
        for s in sessions:
            if Path(s).name == "b":
                raise TorchtrackError(s, "the estimate is not finite; nothing written")
        return real(sessions, outs, *args, **kwargs)

    monkeypatch.setattr(pipeline, "track_sessions", flaky)
    out = tmp_path / "results"
    assert _batch(archive, out) == 1
    by = {r["session"]: r for r in _summary(out)}
    assert by["a"]["status"] == "done" and by["a"]["error"] == ""
    assert by["x/b"]["status"] == "failed" and "not finite" in by["x/b"]["error"]
    assert by["x/b"]["frames"] == "" and not (out / "x" / "b" / "run.json").exists()
    a_info = json.loads((out / "a" / "run.json").read_text())
    assert a_info["batch_size"] == 1  # tracked alone after its group failed
    monkeypatch.setattr(pipeline, "track_sessions", real)
    assert _batch(archive, out) == 1  # a failed session is tried again by the next run
    by = {r["session"]: r for r in _summary(out)}
    assert by["x/b"]["status"] == "done" and by["a"]["status"] == "done"


def test_two_workers_give_the_same_results(archive, single, tmp_path):
    out = tmp_path / "results"
    assert _batch(archive, out, "--batch-size", "1", "--workers", "2") == 1
    _same_summary(_summary(out), _summary(single))
    for rel in GOOD:
        assert (out / rel / "joints.csv").read_bytes() == (single / rel / "joints.csv").read_bytes()


def test_ray_local_gives_the_same_results(archive, single, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "results"
    assert _batch(archive, out, "--batch-size", "1", "--ray", "local", "--workers", "2") == 1
    _same_summary(_summary(out), _summary(single))
    for rel in GOOD:
        assert (out / rel / "joints.csv").read_bytes() == (single / rel / "joints.csv").read_bytes()


def test_user_mistakes_are_one_line_before_any_work(archive, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[filter]\nwobble = 1\n")
    out = tmp_path / "results"
    assert _batch(archive, out, "--config", str(cfg)) == 2
    err = capsys.readouterr().err
    assert "wobble" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert _batch(tmp_path / "nowhere", out) == 2
    assert "archive folder not found" in capsys.readouterr().err and not out.exists()
    assert _batch(archive, out, "--batch-size", "0") == 2
    assert "--batch-size" in capsys.readouterr().err


def test_results_made_with_other_settings_are_an_error(grouped, archive, tmp_path, capsys):
    out = tmp_path / "results"
    shutil.copytree(grouped, out)
    cfg = tmp_path / "other.toml"
    cfg.write_text("[filter]\niterations = 7\n")
    capsys.readouterr()
    assert _batch(archive, out, "--config", str(cfg)) == 2
    assert "iterations" in capsys.readouterr().err


def test_results_over_another_frame_range_are_an_error(grouped, archive, tmp_path, capsys):
    out = tmp_path / "results"
    shutil.copytree(grouped, out)  # whole sessions (4 frames)
    capsys.readouterr()
    assert _batch(archive, out, "--frames", "0", "2") == 2
    assert "frames 0..4" in capsys.readouterr().err
    assert _batch(archive, out) == 1  # the same range: kept (1: the archive holds a broken session)


def test_a_second_batch_on_the_same_root_is_refused(archive, tmp_path, capsys):
    import fcntl

    out = tmp_path / "results"
    out.mkdir()
    with open(out / ".batch.lock", "a+b") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert _batch(archive, out) == 2
    assert "another torchtrack batch" in capsys.readouterr().err
    assert not (out / "summary.csv").exists()


class _DyingBackend:
    """Runs groups at once; a group holding ``bad`` is lost with its worker, every time."""

    limit = 2

    def __init__(self) -> None:
        self.tasks: list[tuple[int, list]] = []
        self.submitted: list[list[str]] = []

    def submit(self, tag: int, members: list) -> None:
        self.tasks.append((tag, members))
        self.submitted.append([m[0] for m in members])

    def wait(self):
        tag, members = self.tasks.pop(0)
        if any(m[0] == "bad" for m in members):
            yield tag, None, RuntimeError("worker died")
        else:
            yield tag, [(m[0], None) for m in members], None


def test_group_lost_with_its_worker_is_split_and_retried():
    from torchtrack.batch.work import _run_groups

    backend, echoed = _DyingBackend(), []
    groups = [[("a", "", ""), ("bad", "", "")], [("c", "", "")]]
    outcome = _run_groups(groups, backend, echoed.extend)
    assert outcome["a"] is None and outcome["c"] is None
    assert "died" in outcome["bad"] and "worker died" in outcome["bad"]
    assert backend.submitted == [["a", "bad"], ["c"], ["a"], ["bad"], ["bad"]]  # split, then one more try
    assert sorted(rel for rel, _ in echoed) == ["a", "bad", "c"]
