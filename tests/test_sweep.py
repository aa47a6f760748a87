"""Config sweeps: the sweep file, per-batch settings in the tracker, batched runs against single ones."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.cli import main
from torchtrack.config import TrackerConfig
from torchtrack.evaluate import evaluate
from torchtrack.filter import discretize, ekf_predict
from torchtrack.io import read_joints_csv
from torchtrack.pipeline import track_sessions
from torchtrack.sweep import load_sweep, plan_runs, rank_rows
from torchtrack.synth.generate import synthesize
from torchtrack.tracker import PER_BATCH_SETTINGS, initial_state, shared_config

QUIET = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
# the per-element settings of a batch, without re-acquisition: at 160x120 the left forearm of these
# sessions is lost and searched again every frame, which costs seconds a frame and tests nothing about
# settings (a batch with re-acquisition against single runs: tests/test_tracking.py::test_batch_invariance)
PLAIN = QUIET.replace(search={"reacquire": False})
F64 = torch.float64


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("sweep")
    a = synthesize("groove", root / "a", frames=5, size=(160, 120), seed=0, progress=False)
    b = synthesize("groove", root / "b", frames=5, size=(160, 120), seed=1, progress=False)
    return a, b


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _q(folder: Path) -> np.ndarray:
    return read_joints_csv(folder / "joints.csv").q


# ------------------------------------------------------------------------------------------ the sweep file
@pytest.mark.parametrize(
    ("body", "expect"),
    [
        ('[sweep]\nsessions = ["s"]\nwobble = 1\n[grid]\n"filter.acc_std" = [1.0]\n', "wobble"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filter.wobble" = [1.0]\n', "wobble"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filterz.acc_std" = [1.0]\n', "filterz"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n', "empty grid"),
        ('[sweep]\nsessions = ["s"]\n', "empty grid"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filter.acc_std" = []\n', "filter.acc_std is an empty array"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filter.acc_std" = [30.0, -1.0]\n', "acc_std = -1.0 is out of range"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filter.iterations" = [2.5]\n', "iterations must be an integer"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"filter.acc_std" = 30.0\n', "must be an array"),
        ('[sweep]\nsessions = ["s"]\n[grid]\nacc_std = [30.0]\n', "'acc_std' must be 'table.key'"),
        ('[sweep]\nsessions = ["s"]\n[[list]]\n"selection.method" = "psychic"\n', "selection.method"),
        ('[sweep]\nsessions = ["s"]\n[grid]\n"evidence.canny_low" = [0.5]\n', "canny_low"),
        ('[sweep]\nsessions = ["s"]\n[grids]\n"filter.acc_std" = [1.0]\n', "unknown table [grids]"),
        ('[sweep]\nsessions = ["s"]\nframes = [5, 2]\n[grid]\n"filter.acc_std" = [1.0]\n', "frames"),
        ('[sweep]\n[grid]\n"filter.acc_std" = [1.0]\n', "names no session"),
        ('[sweep.synthetic.x]\nprotocol = "groove"\nsize = [4]\n[grid]\n"filter.acc_std" = [1.0]\n', "size"),
    ],
)
def test_sweep_file_mistakes_are_one_line_exit_2(tmp_path, capsys, body, expect):
    path = _write(tmp_path / "bad.toml", body)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchtrack: error: ") and str(path) in err[0], err
    assert expect in err[0], err[0]
    assert not (tmp_path / "out").exists()  # before any work


def test_bad_base_config_is_named(tmp_path, capsys):
    _write(tmp_path / "base.toml", "[filter]\nwobble = 1\n")
    path = _write(tmp_path / "s.toml", '[sweep]\nsessions = ["s"]\nbase_config = "base.toml"\n'
                                       '[grid]\n"filter.acc_std" = [1.0]\n')
    assert main(["sweep", str(path)]) == 2
    err = capsys.readouterr().err
    assert "base.toml" in err and "wobble" in err


def test_grid_and_list_settings(tmp_path):
    base = _write(tmp_path / "base.toml", "[filter]\niterations = 3\n")
    path = _write(tmp_path / "s.toml", """
[sweep]
sessions = ["a", "../b"]
base_config = "base.toml"
out = "o"
[grid]
"filter.acc_std" = [30.0, 60.0]
matching.eps_scale = [0.8, 1.0, 1.2]
[[list]]
"model.node_budget" = 100
""")
    spec = load_sweep(path)
    assert spec.sessions == (tmp_path / "a", tmp_path / "../b") and spec.out == tmp_path / "o"
    assert spec.keys == ("filter.acc_std", "matching.eps_scale", "model.node_budget")
    assert len(spec.settings) == 7
    assert [s.name for s in spec.settings][:2] == ["setting-00", "setting-01"]
    default_budget = TrackerConfig().model.node_budget
    assert spec.settings[1].values == {"filter.acc_std": 30.0, "matching.eps_scale": 1.0,
                                       "model.node_budget": default_budget}
    last = spec.settings[-1]
    assert last.values == {"filter.acc_std": 60.0, "matching.eps_scale": 1.0, "model.node_budget": 100}
    assert all(s.config.filter.iterations == 3 for s in spec.settings), base  # from the base config


def test_shipped_sweep_files_are_valid(capsys):
    files = sorted((Path(__file__).parents[1] / "configs" / "sweeps").glob("*.toml"))
    assert files
    for path in files:
        spec = load_sweep(path)
        assert spec.settings and (spec.sessions or spec.synthetic)
        assert main(["sweep", str(path), "--dry-run"]) == 0
    assert "run 1:" in capsys.readouterr().out


def test_non_batchable_keys_become_separate_runs(tmp_path):
    path = _write(tmp_path / "s.toml", """
[sweep]
sessions = ["a"]
[grid]
"filter.acc_std" = [30.0, 60.0]
"filter.gate_chi2" = [9.0, 16.0]
"filter.iterations" = [1, 2]
"selection.min_visibility" = [0.2, 0.3]
""")
    spec = load_sweep(path)
    runs = plan_runs(spec.settings, n_sessions=2)
    assert len(runs) == 4 and all(len(r) == 4 for r in runs)
    for run in runs:
        assert len({(s.config.filter.iterations, s.config.selection.min_visibility) for s in run}) == 1
        assert len({(s.config.filter.acc_std, s.config.filter.gate_chi2) for s in run}) == 4
    # a batch limit splits a run: 4 settings x 2 sessions in batches of at most 5 elements
    limited = plan_runs(spec.settings, n_sessions=2, max_batch=5)
    assert len(limited) == 8 and all(len(r) == 2 for r in limited)


def test_rank_rows_orders_best_first_nan_last():
    rows = [{"index": i, "landmark_mean_mm": v, "session_frames_per_s": f}
            for i, (v, f) in enumerate([(3.0, 10.0), (math.nan, 30.0), (1.0, 5.0), (3.0, 20.0)])]
    assert [r["index"] for r in rank_rows(rows, "landmark_mean_mm")] == [2, 0, 3, 1]
    ranked = rank_rows(rows, "session_frames_per_s")  # higher is better
    assert [r["index"] for r in ranked] == [1, 3, 0, 2] and [r["rank"] for r in ranked] == [1, 2, 3, 4]


# ------------------------------------------------------------------------------------------ per-batch plumbing
def test_shared_config_names_a_setting_that_cannot_vary():
    cfgs = [QUIET, QUIET.replace(filter={"acc_std": 10.0, "gate_chi2": 4.0}, matching={"eps_scale": 0.5})]
    assert shared_config(cfgs) is cfgs[0]
    with pytest.raises(ValueError, match="filter.iterations"):
        shared_config([QUIET, QUIET.replace(filter={"iterations": 5})])
    with pytest.raises(ValueError, match="evidence.k_sigma"):
        shared_config([QUIET, QUIET.replace(evidence={"k_sigma": 3.0})])
    assert set(PER_BATCH_SETTINGS["filter"]) >= {"acc_std", "damping", "meas_std_px", "gate_chi2"}


def test_per_batch_discretisation_and_prediction():
    """Per-element damping and noise as (B, D): each element's Phi, Qd and prediction are its own."""
    D, dt = 3, 1 / 30
    damping, acc = torch.tensor([0.0, 1.0, 5.0], dtype=F64), torch.tensor([30.0, 60.0, 120.0], dtype=F64) ** 2
    Phi, Qd = discretize(dt, D, damping[:, None].expand(3, D), acc[:, None].expand(3, D), dtype=F64)
    assert Phi.shape == Qd.shape == (3, 2 * D, 2 * D)
    u = torch.randn(3, 2 * D, dtype=F64)
    A = torch.randn(3, 2 * D, 2 * D, dtype=F64)
    P = A @ A.transpose(-1, -2) + torch.eye(2 * D, dtype=F64)
    u2, P2 = ekf_predict(u, P, Phi, Qd)
    for b in range(3):
        Phi_b, Qd_b = discretize(dt, D, float(damping[b]), float(acc[b]), dtype=F64)
        torch.testing.assert_close(Phi[b], Phi_b, rtol=0, atol=1e-15)
        torch.testing.assert_close(Qd[b], Qd_b, rtol=1e-13, atol=1e-15)
        ub, Pb = ekf_predict(u[b : b + 1], P[b : b + 1], Phi_b, Qd_b)
        torch.testing.assert_close(u2[b], ub[0])
        torch.testing.assert_close(P2[b], Pb[0])


def test_initial_state_per_batch():
    class _Model:
        n_dof = 2

    q0 = torch.zeros(2, 2, dtype=F64)
    cfgs = [QUIET, QUIET.replace(filter={"init_q_std": 0.1, "init_qdot_std": 2.0})]
    _, P = initial_state(_Model(), q0, cfgs)
    assert torch.allclose(P[0].diagonal(), torch.tensor([0.25, 0.25, 0.0004, 0.0004], dtype=F64))
    assert torch.allclose(P[1].diagonal(), torch.tensor([4.0, 4.0, 0.01, 0.01], dtype=F64))
    _, P1 = initial_state(_Model(), q0, QUIET)
    assert torch.equal(P1[1], P[0])


def test_match_points_per_batch_thresholds(sessions):
    """(B,) eps_scale and max_distance_px give each element the matches of its own float values."""
    from torchtrack.appearance import synthesize_appearance
    from torchtrack.io import open_session
    from torchtrack.matching import ContourObservations, match_points

    s = open_session(sessions[0])
    model = s.load_model(node_budget=200, dtype=F64)
    cams = s.cameras.to(dtype=F64)
    root = torch.as_tensor(s.root_pose(), dtype=F64)
    q = model.q_from_dict(s.initial).to(F64).expand(3, -1)
    app = synthesize_appearance(model, cams, q, root)
    # observations: the contour nodes themselves, displaced and with tilted k_z
    C, N = app.uv.shape[1:3]
    g = torch.Generator().manual_seed(0)
    z = app.uv + 4.0 * torch.randn(app.uv.shape, generator=g, dtype=F64)
    k = app.n_cam + 0.5 * torch.randn(app.n_cam.shape, generator=g, dtype=F64)
    obs = ContourObservations(z=z, normal=torch.zeros_like(z), k=k / k.norm(dim=-1, keepdim=True),
                              weight=torch.ones(3, C, N, dtype=F64), mask=app.contour.clone())
    eps, dist = [0.5, 1.0, 1.5], [3.0, 6.0, 20.0]
    batched = match_points(obs, app, model.node_part, model.part_epsilon,
                           eps_scale=torch.tensor(eps, dtype=F64), max_distance_px=torch.tensor(dist, dtype=F64))
    counts = []
    for b in range(3):
        alone = match_points(obs, app, model.node_part, model.part_epsilon, eps_scale=eps[b], max_distance_px=dist[b])
        assert torch.equal(batched.valid[b], alone.valid[b]) and torch.equal(batched.node[b], alone.node[b])
        counts.append(int(alone.valid[b].sum()))
    assert len(set(counts)) == 3, counts  # the thresholds matter


def test_batched_settings_equal_single_runs(sessions, tmp_path):
    """With the region of interest the whole frame (no union effect), each element of a batch of
    settings x sessions gives the results of its setting tracked alone, in float64."""
    a, b = sessions
    base = PLAIN.replace(appearance={"roi_margin_px": 10000})
    cfgs = [
        base,
        base.replace(filter={"acc_std": 20.0, "damping": 3.0, "meas_std_px": 2.0, "init_q_std": 0.04,
                             "init_qdot_std": 1.0, "gate_chi2": 9.0, "lost_nis": 20.0, "lost_support": 0.5,
                             "huber": 3.0, "common_offset_std_px": 1.5, "search_damping": 0.5},
                     matching={"eps_scale": 0.7, "max_distance_px": 12.0}),
        base.replace(filter={"acc_std": 150.0}, evidence={"unsupported_weight": 0.8}),  # evidence of its own
    ]
    elems = [(c, s) for c in range(3) for s in (a, b)]
    outs = [tmp_path / "batch" / f"{c}-{s.name}" for c, s in elems]
    infos = track_sessions([s for _, s in elems], outs, [cfgs[c] for c, _ in elems], dtype=F64)
    assert infos[3]["config"]["matching"]["eps_scale"] == 0.7 and infos[3]["batch_size"] == 6
    assert json.loads((outs[5] / "run.json").read_text())["config"]["evidence"]["unsupported_weight"] == 0.8
    spread = []
    for (c, s), out in zip(elems, outs):
        alone = tmp_path / "alone" / f"{c}-{s.name}"
        track_sessions([s], [alone], cfgs[c], dtype=F64)
        np.testing.assert_allclose(_q(out), _q(alone), atol=1e-9, rtol=0)
        spread.append(_q(out))
    assert np.abs(spread[0] - spread[2]).max() > 1e-4 and np.abs(spread[0] - spread[4]).max() > 1e-4


def test_frames_and_evidence_once_per_session(sessions, tmp_path, monkeypatch):
    """A session under three settings: each frame decoded once, its evidence extracted once per camera
    (and once more per camera for an element with evidence settings of its own)."""
    import torchtrack.evidence
    from torchtrack.io.session import Session

    reads, extractions = [], []
    real_frame, real_extract = Session.frame, torchtrack.evidence.extract_evidence
    monkeypatch.setattr(Session, "frame",
                        lambda self, cam, k, **kw: reads.append((cam, k)) or real_frame(self, cam, k, **kw))
    monkeypatch.setattr(torchtrack.evidence, "extract_evidence",
                        lambda *a, **kw: extractions.append(1) or real_extract(*a, **kw))
    a, _ = sessions
    plain = PLAIN.replace(evidence={"prefetch": "thread"})  # a worker process would extract out of sight
    cfgs = [plain, plain.replace(filter={"acc_std": 20.0}), plain.replace(matching={"eps_scale": 0.6})]
    track_sessions([a] * 3, [tmp_path / f"r{i}" for i in range(3)], cfgs)
    assert len(reads) == 5 * 3 and len(set(reads)) == 15  # 5 frames x 3 cameras
    assert len(extractions) == 5 * 3
    reads.clear()
    extractions.clear()
    cfgs[2] = plain.replace(evidence={"unsupported_weight": 0.9})
    track_sessions([a] * 3, [tmp_path / f"s{i}" for i in range(3)], cfgs)
    assert len(reads) == 15 and len(extractions) == 2 * 15
    reads.clear()
    extractions.clear()
    track_sessions([a] * 3, [tmp_path / f"t{i}" for i in range(3)], cfgs, share_evidence=False)
    assert len(reads) == 15 and len(extractions) == 3 * 15


def test_separate_evidence_equals_single_runs(sessions, tmp_path):
    """Without shared evidence every element keeps its own region of interest: single-run results exactly."""
    a, _ = sessions
    plain = {"huber": 0.0} if hasattr(QUIET.filter, "huber") else {}  # a robust threshold of 0: least squares
    cfgs = [PLAIN, PLAIN.replace(filter={"acc_std": 20.0, "meas_std_px": 2.0, **plain}, matching={"eps_scale": 0.7})]
    outs = [tmp_path / "batch" / str(c) for c in range(2)]
    track_sessions([a, a], outs, cfgs, dtype=F64, share_evidence=False)
    for c, out in enumerate(outs):
        track_sessions([a], [tmp_path / "alone" / str(c)], cfgs[c], dtype=F64)
        np.testing.assert_allclose(_q(out), _q(tmp_path / "alone" / str(c)), atol=1e-9, rtol=0)


def test_configs_that_cannot_share_a_batch_are_refused(sessions, tmp_path):
    a, _ = sessions
    with pytest.raises(ValueError, match="filter.iterations"):
        track_sessions([a, a], [tmp_path / "x", tmp_path / "y"], [QUIET, QUIET.replace(filter={"iterations": 1})])
    with pytest.raises(ValueError, match="configs"):
        track_sessions([a, a], [tmp_path / "x", tmp_path / "y"], [QUIET])
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------------------------------ the command
def test_sweep_end_to_end(sessions, tmp_path, capsys):
    a, b = sessions
    # a re-acquisition search starts from the state it is handed: batched and alone differ by the union
    # of the regions of interest, which a search can carry further than the tracker does; none here
    _write(tmp_path / "base.toml", "[search]\nreacquire = false\n")
    path = _write(tmp_path / "sweep.toml", f"""
[sweep]
sessions = ["{a}", "{b}"]
out = "out"
base_config = "base.toml"
[grid]
"filter.acc_std" = [30.0, 120.0]
"matching.eps_scale" = [0.8, 1.0]
[[list]]
"filter.iterations" = 1
""")
    assert main(["sweep", str(path), "--no-progress", "--dtype", "float64"]) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "out"
    assert "5 settings x 2 session(s) in 2 run(s)" in printed and "setting-04" in printed
    for k in range(5):
        for s in ("a", "b"):
            run = json.loads((out / f"setting-0{k}" / s / "run.json").read_text())
            assert run["batch_size"] == (8 if k < 4 else 2)  # 4 batched settings; iterations=1 alone
            assert (out / f"setting-0{k}" / s / "links.csv").is_file()
            assert not (out / f"setting-0{k}" / s / "tb").exists()  # per-frame logs only with --run-logs
    assert run["config"]["filter"]["iterations"] == 1
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert [r["rank"] for r in rows] == ["1", "2", "3", "4", "5"]
    err = [float(r["landmark_mean_mm"]) for r in rows]
    assert err == sorted(err)
    # the table's figures are the evaluator's: landmarks averaged over links, then over sessions
    r0 = rows[0]
    marks = ("chin", "r_fingertip", "l_fingertip")
    want = np.mean([np.mean([e.mean_mm for e in evaluate(s, out / r0["setting"] / s.name).links if e.link in marks])
                    for s in (a, b)])
    assert float(r0["landmark_mean_mm"]) == pytest.approx(want, rel=1e-9)
    assert {r["setting"]: r["filter.acc_std"] for r in rows}["setting-02"] == "120.0"
    # hparams: one TensorBoard run per setting, with the metrics
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(out / "tb" / "setting-02"))
    ev.Reload()
    assert "sweep/landmark_mean_mm" in ev.Tags()["scalars"]
    got = ev.Scalars("sweep/landmark_mean_mm")[0].value
    assert got == pytest.approx(float({r["setting"]: r for r in rows}["setting-02"]["landmark_mean_mm"]), rel=1e-5)
    # a batched setting is its single run up to the union of the regions of interest
    alone = tmp_path / "alone"
    cfg = QUIET.replace(filter={"acc_std": 120.0}, matching={"eps_scale": 0.8}, search={"reacquire": False})
    track_sessions([b], [alone], cfg, dtype=F64)
    np.testing.assert_allclose(_q(out / "setting-02" / "b"), _q(alone), atol=1e-3, rtol=0)

    # again: refused without --overwrite, kept with --resume, ranked by speed on request
    assert main(["sweep", str(path), "--no-progress"]) == 2
    assert "results exist" in capsys.readouterr().err
    stamp = (out / "setting-00" / "a" / "run.json").stat().st_mtime_ns
    assert main(["sweep", str(path), "--resume", "--rank-by", "session_frames_per_s"]) == 0
    assert "already tracked" in capsys.readouterr().out
    assert (out / "setting-00" / "a" / "run.json").stat().st_mtime_ns == stamp
    speed = [float(r["session_frames_per_s"]) for r in csv.DictReader((out / "sweep.csv").open())]
    assert speed == sorted(speed, reverse=True)


def test_synthetic_sessions_are_rendered_once(tmp_path, capsys):
    path = _write(tmp_path / "s.toml", """
[sweep]
[sweep.synthetic.tiny]
protocol = "groove"
frames = 3
size = [160, 120]
[list]
""".replace("[list]\n", '[[list]]\n"filter.acc_std" = 60.0\n'))
    out = tmp_path / "o"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress", "--run-logs"]) == 0
    assert "rendering groove" in capsys.readouterr().out
    assert any((out / "setting-00" / "tiny" / "tb").iterdir())
    assert (out / "sessions" / "tiny" / "session.toml").is_file()
    assert (out / "setting-00" / "tiny" / "joints.csv").is_file()
    assert main(["sweep", str(path), "--out", str(out), "--no-progress", "--overwrite"]) == 0
    assert "rendering" not in capsys.readouterr().out
    path.write_text(path.read_text().replace("frames = 3", "frames = 4"))
    assert main(["sweep", str(path), "--out", str(out), "--no-progress", "--overwrite"]) == 2
    assert "other options" in capsys.readouterr().err
