"""The command line: user mistakes are one line on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from torchtrack.cli import main


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "torchtrack", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "groove"
    assert main(["synth", "groove", str(out), "--frames", "3", "--size", "160", "120", "--no-progress"]) == 0
    return out


def test_synth_session_validates(session, capsys):
    assert main(["validate", str(session)]) == 0
    out = capsys.readouterr().out
    assert "front" in out and out.strip().endswith("ok")


def test_validate_error_is_one_line_exit_2(session, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(session, broken)
    shutil.rmtree(broken / "frames" / "side")
    r = _run("validate", str(broken))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchtrack: error: ")
    assert "side" in lines[0]


def test_malformed_toml_is_one_line_exit_2(session, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(session, broken)
    (broken / "session.toml").write_text("[session\nfps = 30\n")
    r = _run("validate", str(broken))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "session.toml" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_bad_config_fails_before_any_work(session, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[filter]\niterations = 3\nwobble = 1\n")
    out = tmp_path / "result"
    r = _run("track", str(session), "--out", str(out), "--config", str(cfg))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "wobble" in r.stderr and "bad.toml" in r.stderr
    assert not out.exists()  # nothing was started
    cfg.write_text("[filter]\niterations = 0\n")
    r = _run("track", str(session), "--out", str(out), "--config", str(cfg))
    assert r.returncode == 2 and "out of range" in r.stderr and not out.exists()


def test_synth_bad_protocol_exits_2():
    r = _run("synth", "juggling", "/nonexistent/out")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_shipped_configs_are_valid():
    from torchtrack.config import load_config

    configs = sorted((Path(__file__).parents[1] / "configs").glob("*.toml"))
    assert configs, "configs/ ships at least one config"
    for path in configs:
        load_config(path)


def test_default_config_file_matches_the_code():
    import importlib.util

    from torchtrack.config import TrackerConfig, load_config

    path = Path(__file__).parents[1] / "configs" / "default.toml"
    assert load_config(path) == TrackerConfig()
    script = path.parents[1] / "scripts" / "write_default_config.py"
    spec = importlib.util.spec_from_file_location("write_default_config", script)
    writer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(writer)
    assert path.read_text(encoding="utf-8") == writer.render(), "run scripts/write_default_config.py"


def test_shipped_configs_load_by_name(tmp_path, monkeypatch):
    from torchtrack.config import load_config, shipped_configs
    from torchtrack.errors import ConfigError

    shipped = shipped_configs()
    assert {"default", "fast"} <= set(shipped)
    assert load_config("fast") == load_config(shipped["fast"])
    with pytest.raises(ConfigError, match=r"nor a shipped config \(default, fast"):
        load_config("nope")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast").write_text("[filter]\niterations = 7\n")  # a file of that name comes first
    assert load_config("fast").filter.iterations == 7


def test_version(capsys):
    import torchtrack

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"torchtrack {torchtrack.__version__}"


def test_retired_keys_load_and_threads_do_not_count_as_settings():
    from torchtrack.config import TrackerConfig, config_from_dict, config_to_dict, result_settings

    cfg = config_from_dict({"selection": {"raster_scale": 0.25, "min_visibility": 0.3}})  # an older config
    assert cfg.selection.min_visibility == 0.3
    a = config_to_dict(TrackerConfig())
    b = config_to_dict(TrackerConfig().replace(evidence={"workers": 1}, output={"progress": False}))
    c = config_to_dict(TrackerConfig().replace(evidence={"k_sigma": 5.0}))
    assert a != b and result_settings(a) == result_settings(b)
    assert result_settings(a) != result_settings(c)
