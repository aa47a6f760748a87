"""The release: the wheel carries everything the commands need, and nothing names a machine's paths."""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]

#: The folders the wheel maps into the package, and the package they become.
MAPPED = {"assets": "torchtrack._assets", "configs": "torchtrack._configs"}


def _folders_with_files(root: Path, package: str) -> set[str]:
    out = set()
    for here, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if d != "__pycache__" and not d.startswith(".")]
        if any(not f.endswith(".pyc") for f in files):
            rel = Path(here).relative_to(root).parts
            out.add(".".join((package, *rel)))
    return out


def test_the_package_list_is_the_tree():
    assert SETUPTOOLS["package-dir"] == {package: folder for folder, package in MAPPED.items()}
    expected = _folders_with_files(REPO / "torchtrack", "torchtrack")
    for folder, package in MAPPED.items():
        expected |= _folders_with_files(REPO / folder, package)
    listed = set(SETUPTOOLS["packages"])
    assert listed == expected, f"add to / remove from pyproject.toml: {sorted(expected ^ listed)}"


def test_every_shipped_file_is_package_data():
    globs = SETUPTOOLS["package-data"]["*"]
    roots = [REPO / "torchtrack" / "data", *(REPO / folder for folder in MAPPED)]
    files = [p for root in roots for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    assert files
    left_out = [str(p.relative_to(REPO)) for p in files if not any(fnmatch.fnmatch(p.name, g) for g in globs)]
    assert not left_out, f"pyproject.toml's package-data globs miss {left_out}"


def test_version_has_one_source():
    import torchtrack

    assert PYPROJECT["project"]["dynamic"] == ["version"] and "version" not in PYPROJECT["project"]
    assert SETUPTOOLS["dynamic"]["version"] == {"attr": "torchtrack.__version__"}
    changelog = (REPO / "CHANGELOG.md").read_text(encoding="utf-8")
    first = re.search(r"^## \[?(\d+\.\d+\.\d+)", changelog, re.M)
    assert first and first.group(1) == torchtrack.__version__, "CHANGELOG.md's latest entry is the version"


def test_no_module_over_800_lines():
    long = {}
    for f in (REPO / "torchtrack").rglob("*.py"):
        n = len(f.read_text(encoding="utf-8").splitlines())
        if n > 800:
            long[str(f.relative_to(REPO))] = n
    assert not long, f"split along their seams: {long}"


#: An absolute path on a developer's machine: a home, a scratch or temporary folder, a Windows drive.
MACHINE_PATH = re.compile(
    r"(?<![\w.~$-])/(?:home|Users|root|work|tmp|mnt|scratch|media|private/var|var/folders)/"
    r"|\b[A-Za-z]:\\(?:Users|Documents)"
)
#: Where a path would mislead: the package, its data and configs, the documentation and the scripts.
SCANNED = ["torchtrack", "configs", "assets", "docs", "scripts", "README.md", "CHANGELOG.md", "pyproject.toml"]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".urdf", ".sh", ".cfg", ".json", ".rst"}


def test_no_machine_paths_in_the_package_and_docs():
    files = []
    for name in SCANNED:
        p = REPO / name
        files += [p] if p.is_file() else [f for f in p.rglob("*") if f.suffix in TEXT_SUFFIXES]
    assert len(files) > 50
    hits = []
    for f in files:
        for n, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                hits.append(f"{f.relative_to(REPO)}:{n}: {line.strip()}")
    assert not hits, "absolute machine paths:\n" + "\n".join(hits)


def test_the_session_format_is_in_the_repository():
    doc = REPO / "docs" / "session-format.md"
    assert doc.is_file()
    stale = []
    for f in [*(REPO / "torchtrack").rglob("*.py"), *(REPO / "scripts").glob("*.py"), REPO / "README.md"]:
        text = f.read_text(encoding="utf-8")
        if "SESSION_FORMAT" in text or "../shared/" in text:
            stale.append(str(f.relative_to(REPO)))
    assert not stale, f"cite docs/session-format.md instead: {stale}"


# --------------------------------------------------------------------------------------
# the wheel, installed where no source checkout is in sight


def _fresh_venv(tmp_path: Path) -> Path:
    """A venv without pip that sees this interpreter's packages (torch and the others) behind its own."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True, timeout=60,
    ).stdout.strip()
    import site

    outer = [*site.getsitepackages(), *([site.getusersitepackages()] if site.ENABLE_USER_SITE else [])]
    outer = [p for p in outer if Path(p).is_dir()]
    Path(purelib, "outer-site-packages.pth").write_text("\n".join(outer) + "\n", encoding="utf-8")
    return python


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """The wheel built from a copy of the source, installed into a fresh venv; the copy then removed."""
    pytest.importorskip("setuptools")
    pytest.importorskip("pip")
    tmp_path = tmp_path_factory.mktemp("wheel")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "torchtrack", "assets", "configs"):
        p = REPO / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(p, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TORCHTRACK_ASSETS", "TORCHTRACK_MOCAP_DIR")}
    env["OMP_NUM_THREADS"] = "1"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    built = subprocess.run(
        [*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist")],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("torchtrack-*.whl")
    python = _fresh_venv(tmp_path)
    done = subprocess.run(
        [*pip, "--python", str(python), "install", "--no-deps", "--no-index", str(wheel)],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    shutil.rmtree(src)  # nothing of the source tree is left to find
    run_dir = tmp_path / "run"
    run_dir.mkdir()

    def run(*args: str, timeout: int = 600) -> str:
        r = subprocess.run([*args], capture_output=True, text=True, env=env, cwd=run_dir, timeout=timeout)
        assert r.returncode == 0, f"{args}: {r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        return r.stdout

    exe = python.parent / ("torchtrack.exe" if os.name == "nt" else "torchtrack")
    return {"python": python, "exe": exe, "run": run, "dir": run_dir}


def test_the_wheel_carries_models_and_configs(installed):
    import torchtrack

    run, python = installed["run"], installed["python"]
    assert run(str(installed["exe"]), "--version").strip() == f"torchtrack {torchtrack.__version__}"
    where = run(str(python), "-c", "import torchtrack, torchtrack.assets as a, torchtrack.config as c; "
                "print(torchtrack.__file__); print(a.upper_body_urdf()); print(c.shipped_configs()['fast']); "
                "print(c.load_config('fast').filter)")
    package, urdf, fast = (Path(line).resolve() for line in where.splitlines()[:3])
    venv = python.parents[1].resolve()
    assert venv in package.parents
    assert urdf.is_file() and urdf.parents[1] == package.parent / "_assets"
    assert fast.is_file() and fast.parent == package.parent / "_configs"


@pytest.mark.slow
def test_synth_mocap_and_demo_run_from_the_wheel(installed):
    run, exe, where = installed["run"], str(installed["exe"]), installed["dir"]
    out = run(exe, "synth", "mocap", "serve", "--frames", "10", "--size", "160", "120", "--no-progress")
    assert "wrote" in out and (where / "serve" / "ground_truth").is_dir()
    out = run(exe, "demo", "--frames", "10", "--size", "320", "240", "--workdir", "demo")
    assert "right fingertip error" in out and (where / "demo" / "fig7_groove.png").is_file()
