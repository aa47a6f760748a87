"""A fuzz corpus of hostile and broken input, generated here from one small synthetic session.

Each case copies the session (and, for ``eval``, a finished result of it), breaks it in one way and
runs one command through :func:`torchtrack.cli.main`. A case is either *refused* (exit status 2,
one to three lines on stderr starting ``torchtrack: error:``) or *carried through* as the session
format says (exit status 0, or 1 for a batch holding bad sessions, with its ``summary.csv``). Every
case, whatever its outcome, must also: raise nothing (no traceback), leave the session untouched,
write nothing outside its output folder, leave no result file without ``run.json``, and show
nothing of a file outside the session (a marker string planted there) in any output.

The memory limit needs a process of its own (a watchdog and a signal): it runs as a subprocess.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import struct
import subprocess
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from torchtrack.cli import main

SECRET = "OUTSIDE-SECRET-4d1c"
URDF = "model/upper_body.urdf"
CAMS = ("front", "side", "top")


# ----------------------------------------------------------------------------------------
# the base session and its result, made once
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Base:
    session: Path
    result: Path


def _cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    root = tmp_path_factory.mktemp("fuzz-base")
    s, r = root / "session", root / "result"
    assert _cli(["synth", "groove", str(s), "--frames", "3", "--size", "160", "120", "--no-progress"])[0] == 0
    rc, _, err = _cli(["track", str(s), "--out", str(r), "--no-progress"])
    assert rc == 0, err
    return Base(s, r)


# ----------------------------------------------------------------------------------------
# building blocks of mutations: each takes the workspace (holding s/, outside/, maybe res/)
# ----------------------------------------------------------------------------------------
Mut = Callable[[Path], None]


def edit(rel: str, pattern: str, new: str, count: int = 1) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        text = p.read_text(encoding="utf-8")
        assert re.search(pattern, text), (rel, pattern)
        p.write_text(re.sub(pattern, lambda m: new, text, count=count))

    return f


def append(rel: str, text: str) -> Mut:
    def f(ws: Path) -> None:
        with open(ws / "s" / rel, "a", encoding="utf-8") as fh:
            fh.write(text)

    return f


def prepend(rel: str, text: str) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        p.write_text(text + p.read_text(encoding="utf-8"), encoding="utf-8")

    return f


def outside(name: str, text: str) -> Mut:
    """A file outside the session folder (``ws/outside/name``)."""

    def f(ws: Path) -> None:
        (ws / "outside" / name).write_text(text)

    return f


def write(rel: str, data: bytes | str) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data.encode() if isinstance(data, str) else data)

    return f


def remove(rel: str) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()

    return f


def make_dir(rel: str) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
        p.mkdir(parents=True)

    return f


def link(rel: str, target: str) -> Mut:
    """Replace ``s/rel`` by a symbolic link to ``ws/target`` (``outside/...`` lies outside the session)."""

    def f(ws: Path) -> None:
        p = ws / "s" / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        p.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(ws / target, p)

    return f


def copy_outside(rel: str, name: str) -> Mut:
    """A copy of ``s/rel`` outside the session, as ``outside/name`` (a target for links)."""

    def f(ws: Path) -> None:
        src, dst = ws / "s" / rel, ws / "outside" / name
        shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)

    return f


def both(*muts: Mut) -> Mut:
    def f(ws: Path) -> None:
        for m in muts:
            m(ws)

    return f


def png(width: int, height: int, bits: int = 8, colour: int = 0, data: bytes | None = None) -> bytes:
    """A PNG written by hand: ``colour`` 0 grey, 2 RGB, 3 palette; ``data`` replaces the pixel stream."""

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    channels = {0: 1, 2: 3, 3: 1}[colour]
    row = 1 + width * channels * bits // 8
    raw = data if data is not None else zlib.compress(bytes(row * height))
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bits, colour, 0, 0, 0))
    if colour == 3:
        out += chunk(b"PLTE", bytes(range(3)) * 1)
    return out + chunk(b"IDAT", raw) + chunk(b"IEND", b"")


def grey_png(width: int = 160, height: int = 120, level: int = 128) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((height, width), level, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def truncated(rel: str, keep: int) -> Mut:
    def f(ws: Path) -> None:
        p = ws / "s" / rel
        p.write_bytes(p.read_bytes()[:keep])

    return f


def urdf_edit(pattern: str, new: str, count: int = 1) -> Mut:
    return edit(URDF, pattern, new, count)


def every_camera(make: Callable[[str], Mut]) -> Mut:
    return both(*(make(c) for c in CAMS))


# ----------------------------------------------------------------------------------------
# the corpus
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    id: str
    mutate: Mut | None
    expect: str  # "refuse", "ok" or "batch" (exit 1, bad sessions listed in summary.csv)
    cmd: str = "validate"  # validate, track, eval, batch, sweep, sweep-dry, config
    args: tuple[str, ...] = ()
    words: tuple[str, ...] = ()  # the error line names these
    slow: bool = False
    extra: dict = field(default_factory=dict)


def _toml_cases() -> list[Case]:
    t = "session.toml"
    deep = "[" * 5000 + "]" * 5000
    cases = [
        Case("toml-not-utf8", write(t, b"[session]\nname = \"\xff\xfe\"\nfps = 30.0\n"), "refuse", words=("UTF-8",)),
        Case("toml-malformed", write(t, "[session\nfps = 30\n"), "refuse", words=("session.toml", "malformed")),
        Case("toml-empty", write(t, ""), "refuse", words=("[session]",)),
        Case("toml-binary", write(t, bytes(range(256)) * 4), "refuse", words=("session.toml",)),
        Case("toml-nul", write(t, "[session]\nfps = 30.0\x00\n"), "refuse", words=("session.toml",)),
        Case("toml-huge-file", append(t, "\n[pad]\n" + "".join(f"k{i} = {i}\n" for i in range(300_000))), "refuse",
             words=("larger than",)),
        Case("toml-int-5000-digits", edit(t, r"fps = 30\.0", "fps = " + "9" * 5000), "refuse", words=("digits",)),
        Case("toml-int-extra-5000-digits", append(t, "\n[pad]\nn = " + "7" * 5000 + "\n"), "refuse",
             words=("digits",)),
        Case("toml-int-beyond-64-bit", append(t, "\n[pad]\nn = 99999999999999999999\n"), "refuse",
             words=("64 bits", "pad.n")),
        Case("toml-arrays-5000-deep", append(t, f"\n[pad]\nn = {deep}\n"), "refuse", words=("nested",)),
        Case("toml-arrays-100-deep", append(t, "\n[pad]\nn = " + "[" * 100 + "]" * 100 + "\n"), "refuse",
             words=("nested",)),
        Case("toml-inline-tables-deep", append(t, "\n[pad]\nn = " + "{a = " * 60 + "1" + "}" * 60 + "\n"), "refuse",
             words=("nested",)),
        Case("toml-dotted-keys-deep", append(t, "\n[pad]\n" + ".".join(["a"] * 60) + " = 1\n"), "refuse",
             words=("nested",)),
        Case("toml-long-string", append(t, f'\n[pad]\ns = "{"x" * 100_000}"\n'), "refuse", words=("string of",)),
        Case("toml-long-key", append(t, f'\n[pad]\n{"k" * 20_000} = 1\n'), "refuse", words=("key of",)),
        Case("toml-long-array", append(t, "\n[pad]\na = [" + ",".join(["1"] * 150_000) + "]\n"), "refuse",
             words=("array of",)),
        Case("toml-extra-table-kept", append(t, '\n[notes]\ntext = "from a stranger"\nn = 3\n'), "ok"),
        Case("toml-crlf", lambda ws: (ws / "s" / t).write_bytes((ws / "s" / t).read_bytes().replace(b"\n", b"\r\n")),
             "ok"),
        Case("toml-is-folder", make_dir(t), "refuse", words=("not a file",)),
        Case("toml-missing", remove(t), "refuse", words=("session.toml", "missing")),
        Case("toml-link-outside", both(copy_outside(t, "session.toml"), link(t, "outside/session.toml")), "refuse",
             words=("outside the session",)),
        Case("toml-link-loop", lambda ws: ((ws / "s" / t).unlink(), os.symlink(ws / "s" / t, ws / "s" / t)), "refuse",
             words=("session.toml",)),
        Case("toml-no-session-table", edit(t, r"\[session\]\nname = \"[^\"]*\"\nfps = 30\.0\n", ""), "refuse",
             words=("[session]",)),
        Case("toml-session-not-table", edit(t, r"\[session\]\nname = \"[^\"]*\"\nfps = 30\.0\n", "session = 3\n"),
             "refuse", words=("[session]",)),
        Case("toml-duplicate-key", edit(t, r"fps = 30\.0", "fps = 30.0\nfps = 31.0"), "refuse", words=("malformed",)),
        Case("toml-name-not-string", edit(t, r"name = \"[^\"]*\"", "name = 7"), "refuse", words=("name",)),
        Case("toml-name-long", edit(t, r"name = \"[^\"]*\"", f'name = "{"n" * 10_000}"'), "ok"),
    ]
    for v in ("nan", "inf", "-inf", "0.0", "-30.0", '"30"', "true", "1e308", "1e-300", "[30.0]"):
        cases.append(Case(f"fps-{v}", edit(t, r"fps = 30\.0", f"fps = {v}"), "refuse", words=("fps",)))
    for key, val in (
        ("urdf", "7"), ("urdf", '""'), ("urdf", '"../../outside/x.urdf"'), ("urdf", '"/etc/hostname"'),
        ("urdf", '"model/none.urdf"'), ("urdf", '"model"'),
    ):
        cases.append(Case(f"urdf-key-{val.strip(chr(34))[:16]}", edit(t, r'urdf = "[^"]*"', f"{key} = {val}"), "refuse",
                          words=("urdf",) if val != '"model"' else ()))
    for key, val, words in (
        ("root_xyz", "[1e300, 0.0, 1.0]", ("root_xyz",)), ("root_xyz", "[0.0, 1.0]", ("root_xyz",)),
        ("root_xyz", '["a", 0.0, 1.0]', ("root_xyz",)), ("root_xyz", "[nan, 0.0, 1.0]", ("root_xyz",)),
        ("root_xyz", "[1e4, 0.0, 1.0]", ("root_xyz",)), ("root_xyz", "[[0.0], 0.0, 1.0]", ("root_xyz",)),
        ("root_rpy", "[inf, 0.0, 0.0]", ("root_rpy",)), ("root_rpy", "[1e5, 0.0, 0.0]", ("root_rpy",)),
        ("root_rpy", "3.0", ("root_rpy",)),
    ):
        cases.append(
            Case(f"{key}-{val[:14]}", edit(t, key + r" = \[[^\]]*\]", f"{key} = {val}"), "refuse", words=words)
        )
    for val in ("1e300", "-1e300", "nan", "inf", '"a lot"', "[1.0]", "{a = 1}", "1e3"):
        cases.append(Case(f"initial-{val[:8]}", edit(t, r"r_elbow = [-0-9.e]+", f"r_elbow = {val}"), "refuse",
                          words=("[initial] r_elbow",)))
    cases += [
        Case("initial-unknown-joint", edit(t, r"r_elbow =", "r_elbw ="), "refuse", words=("unknown joint",)),
        Case("initial-fixed-joint", edit(t, r"r_elbow =", "chin_joint ="), "refuse", words=("unknown joint",)),
        Case("initial-not-table", both(edit(t, r"\[initial\]", "[initial_was]"), prepend(t, "initial = 3\n")),
             "refuse", words=("[initial]",)),
    ]
    return cases


def _calibration_cases() -> list[Case]:
    c = "calibration.toml"
    cases = [
        Case("calib-malformed", write(c, "[cam_0\n"), "refuse", words=("calibration.toml",)),
        Case("calib-missing", remove(c), "refuse", words=("calibration.toml",)),
        Case("calib-folder", make_dir(c), "refuse", words=("calibration.toml",)),
        Case("calib-link-outside", both(copy_outside(c, "calibration.toml"), link(c, "outside/calibration.toml")),
             "refuse", words=("outside the session",)),
        Case("calib-no-cameras", write(c, "[metadata]\nunits = \"m\"\n"), "refuse", words=("calibration.toml",)),
        Case("calib-name-300-bytes", edit(c, r'name = "front"', f'name = "{"f" * 300}"'), "refuse",
             words=("calibration.toml", "bytes")),
        Case("calib-name-slash", edit(c, r'name = "front"', 'name = "../front"'), "refuse", words=("name",)),
        Case("calib-name-dotdot", edit(c, r'name = "front"', 'name = ".."'), "refuse", words=("name",)),
        Case("calib-name-empty", edit(c, r'name = "front"', 'name = ""'), "refuse", words=("name",)),
        Case("calib-name-duplicate", edit(c, r'name = "side"', 'name = "front"'), "refuse", words=("calibration",)),
        Case("calib-name-nul", edit(c, r'name = "front"', 'name = "fr\\u0000ont"'), "refuse", words=("name",)),
        Case("calib-matrix-deep", edit(c, r"matrix = \[\[[^\n]*\n", "matrix = " + "[" * 40 + "]" * 40 + "\n"),
             "refuse", words=("calibration.toml",)),
        Case("calib-matrix-bigint", edit(c, r"\[\[211\.69111974174731", "[[" + "1" * 5000), "refuse",
             words=("digits",)),
    ]
    for key, pat, val in (
        ("size-negative", r"size = \[160, 120\]", "size = [-160, 120]"),
        ("size-huge", r"size = \[160, 120\]", "size = [1000000, 1000000]"),
        ("size-float", r"size = \[160, 120\]", "size = [160.5, 120]"),
        ("size-zero", r"size = \[160, 120\]", "size = [0, 0]"),
        ("size-wrong", r"size = \[160, 120\]", "size = [162, 120]"),
        ("matrix-nan", r"\[\[211\.69111974174731", "[[nan"),
        ("matrix-1e300", r"\[\[211\.69111974174731", "[[1e300"),
        ("matrix-negative-f", r"\[\[211\.69111974174731", "[[-211.0"),
        ("matrix-shape", r"matrix = \[\[[^\n]*\n", "matrix = [[1.0, 0.0], [0.0, 1.0]]\n"),
        ("matrix-string", r"matrix = \[\[[^\n]*\n", 'matrix = "identity"\n'),
        ("dist-inf", r"distortions = \[[^\]]*\]", "distortions = [inf, 0.0, 0.0, 0.0, 0.0]"),
        ("dist-1e30", r"distortions = \[[^\]]*\]", "distortions = [1e30, 0.0, 0.0, 0.0, 0.0]"),
        ("dist-count", r"distortions = \[[^\]]*\]", "distortions = [0.0, 0.0, 0.0]"),
        ("rotation-not-rotation", r"rotation = \[[^\]]*\]", "rotation = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]"),
        ("rotation-1e300", r"rotation = \[[^\]]*\]", "rotation = [1e300, 0.0, 0.0]"),
        ("translation-1e300", r"translation = \[[^\]]*\]", "translation = [0.0, 1e300, 2.5]"),
        ("translation-ragged", r"translation = \[[^\]]*\]", "translation = [[0.0], 1.0, 2.5]"),
        ("fisheye", r"fisheye = false", "fisheye = true"),
        ("fisheye-string", r"fisheye = false", 'fisheye = "no"'),
        ("missing-matrix", r"matrix = \[\[[^\n]*\n", ""),
    ):
        cases.append(Case(f"calib-{key}", edit(c, pat, val), "refuse", words=("calibration.toml",)
                          if key != "size-wrong" else ("162x120",)))
    return cases


def _gt_cases() -> list[Case]:
    lk, jt = "ground_truth/links.csv", "ground_truth/joints.csv"
    head = "frame,time_s,link,x,y,z,qw,qx,qy,qz\n"
    row = "0,0.0,torso,0.0,0.0,1.0,1.0,0.0,0.0,0.0\n"

    def rows(*lines: str) -> Mut:
        return write(lk, head + "".join(lines))

    cases = [
        Case("gt-link-outside", both(lambda ws: (ws / "outside" / "secret.csv").write_text(f"{SECRET},{SECRET}\n1,2\n"),
                                     link(lk, "outside/secret.csv")), "refuse", words=("outside the session",)),
        Case("gt-link-outside-eval", both(lambda ws: (ws / "outside" / "s.csv").write_text(f"{SECRET}\n"),
                                          link(lk, "outside/s.csv")), "refuse", cmd="eval",
             words=("outside the session",)),
        Case("gt-folder-link-outside", both(copy_outside("ground_truth", "gt"), link("ground_truth", "outside/gt")),
             "refuse", words=("outside the session",)),
        Case("gt-joints-link-outside", both(outside("j.csv", f"frame,time_s,{SECRET}\n"), link(jt, "outside/j.csv")),
             "refuse", words=("outside the session",)),
        Case("gt-not-utf8", write(lk, b"frame,time_s\xff\xfe\n"), "refuse", words=("UTF-8",)),
        Case("gt-nul", write(lk, head + "0,0.0,torso\x00,0,0,1,1,0,0,0\n"), "refuse", words=("links.csv",)),
        Case("gt-bad-header", write(lk, "a,b,c\n1,2,3\n"), "refuse", words=("header",)),
        Case("gt-empty", write(lk, ""), "refuse", words=("empty",)),
        Case("gt-header-only", write(lk, head), "refuse", words=("no data",)),
        Case("gt-field-100k", rows("0,0.0," + "t" * 100_000 + ",0,0,1,1,0,0,0\n"), "refuse", words=("malformed CSV",)),
        Case("gt-20000-columns", write(jt, "frame,time_s," + ",".join(f"j{i}" for i in range(20_000)) + "\n"),
             "refuse", words=("columns",)),
        Case("gt-frame-past-end", rows(row, "999,33.3,torso,0,0,1,1,0,0,0\n"), "refuse", words=("beyond",)),
        Case("gt-frame-past-end-eval", rows(row, "5,0.5,torso,0,0,1,1,0,0,0\n"), "refuse", cmd="eval",
             words=("beyond",)),
        Case("gt-joints-past-end", edit(jt, r"\n2,", "\n7,"), "refuse", words=("beyond",)),
        Case("gt-frame-negative", rows("-1,0.0,torso,0,0,1,1,0,0,0\n"), "refuse", words=("negative",)),
        Case("gt-frame-float", rows("0.5,0.0,torso,0,0,1,1,0,0,0\n"), "refuse", words=("whole number",)),
        Case("gt-frame-5000-digits", rows("9" * 5000 + ",0.0,torso,0,0,1,1,0,0,0\n"), "refuse",
             words=("links.csv",)),
        Case("gt-value-nan", rows("0,0.0,torso,nan,0,1,1,0,0,0\n"), "refuse", words=("finite",)),
        Case("gt-value-inf", rows("0,0.0,torso,inf,0,1,1,0,0,0\n"), "refuse", words=("finite",)),
        Case("gt-value-text", rows("0,0.0,torso,abc,0,1,1,0,0,0\n"), "refuse", words=("not a number",)),
        Case("gt-quaternion-not-unit", rows("0,0.0,torso,0,0,1,2,0,0,0\n"), "refuse", words=("quaternion",)),
        Case("gt-link-twice", rows(row, row), "refuse", words=("twice",)),
        Case("gt-fields-short", rows("0,0.0,torso,0,0\n"), "refuse", words=("fields",)),
        Case("gt-times-decrease", rows(row, "1,-1.0,torso,0,0,1,1,0,0,0\n"), "refuse", words=("time_s",)),
        Case("gt-folder-is-file", write("ground_truth", "x"), "ok"),
        Case("gt-links-folder", make_dir(lk), "refuse", words=("links.csv",)),
        Case("gt-joints-dup-column", edit(jt, r"frame,time_s,neck_flex", "frame,time_s,neck_rot"), "refuse",
             words=("twice",)),
        Case("gt-joints-nan", edit(jt, r"\n0,0\.0,0\.0", "\n0,0.0,nan"), "refuse", words=("finite",)),
        Case("gt-bom", lambda ws: (ws / "s" / lk).write_bytes(b"\xef\xbb\xbf" + (ws / "s" / lk).read_bytes()), "ok"),
        Case("gt-empty-folder", both(remove(lk), remove(jt)), "refuse", words=("neither",)),
    ]
    return cases


def _image_cases() -> list[Case]:
    f0, f1 = "frames/front/000000.png", "frames/front/000001.png"
    bg = "background/front.png"
    cases = [
        Case("png-truncated-first", truncated(f0, 100), "refuse", words=("000000.png",)),
        Case("png-text-first", write(f0, "not a png"), "refuse", words=("000000.png",)),
        Case("png-empty-first", write(f0, b""), "refuse", words=("000000.png",)),
        Case("png-jpeg-bytes", write(f0, b"\xff\xd8\xff\xe0" + bytes(200)), "refuse", words=("000000.png",)),
        Case("png-bomb-header", write(f0, png(60000, 60000)), "refuse", words=("pixels",)),
        Case("png-long-stream", write(f0, png(160, 120, data=zlib.compress(bytes(50_000_000)))), "ok"),
        Case("png-bad-crc", lambda ws: (ws / "s" / f0).write_bytes((ws / "s" / f0).read_bytes()[:-5] + b"XXXXX"),
             "ok"),
        Case("png-wrong-size-first", write(f0, grey_png(80, 60)), "refuse", words=("80x60",)),
        Case("png-16-bit", write(f0, png(160, 120, bits=16)), "ok"),
        Case("png-rgb", write(f0, png(160, 120, colour=2)), "ok"),
        Case("png-palette", write(f0, png(160, 120, colour=3)), "ok"),
        Case("png-truncated-later", truncated(f1, 60), "ok"),
        Case("png-truncated-later-track", truncated(f1, 60), "ok", cmd="track"),
        Case("png-missing-middle", remove(f1), "ok"),
        Case("png-missing-middle-track", remove(f1), "ok", cmd="track"),
        Case("png-wrong-size-later-track", write(f1, grey_png(80, 60)), "ok", cmd="track"),
        Case("frames-99999999", every_camera(lambda c: write(f"frames/{c}/99999999.png", grey_png())), "refuse",
             words=("99999999",)),
        Case("frames-99999999-track", every_camera(lambda c: write(f"frames/{c}/99999999.png", grey_png())),
             "refuse", cmd="track", words=("99999999",)),
        Case("frames-sparse", every_camera(lambda c: write(f"frames/{c}/000050.png", grey_png())), "refuse",
             words=("missing",)),
        Case("frames-from-1", remove(f0), "refuse", words=("numbered from",)),
        Case("frames-stray-file", write("frames/front/notes.txt", "x"), "refuse", words=("notes.txt",)),
        Case("frames-hidden-file", write("frames/front/.DS_Store", "x"), "ok"),
        Case("frames-entry-folder", make_dir("frames/front/000003.png"), "refuse", words=("000003.png",)),
        Case("frames-seven-digits", write("frames/front/0000001.png", grey_png()), "refuse",
             words=("0000001.png",)),
        Case("frames-unequal-counts", remove("frames/side/000002.png"), "refuse", words=("frames",)),
        Case("frames-camera-missing", remove("frames/top"), "refuse", words=("top",)),
        Case("frames-folder-link-outside", both(copy_outside("frames/front", "front"),
                                                link("frames/front", "outside/front")), "refuse",
             words=("outside the session",)),
        Case("frames-file-link-outside", both(copy_outside(f1, "f.png"), link(f1, "outside/f.png")), "refuse",
             words=("outside the session",)),
        Case("frames-file-link-inside", link(f1, "s/frames/front/000000.png"), "ok"),
        Case("frames-dangling-link", link(f1, "nowhere.png"), "refuse", words=("000001.png",)),
        Case("frames-root-is-file", both(remove("frames"), write("frames", "x")), "refuse", words=("front",)),
        Case("frames-extra-camera-folder", write("frames/ghost/000000.png", grey_png()), "ok"),
        Case("bg-missing", remove(bg), "refuse", words=("background",)),
        Case("bg-wrong-size", write(bg, grey_png(80, 60)), "refuse", words=("80x60",)),
        Case("bg-corrupt", truncated(bg, 80), "refuse", words=("front.png",)),
        Case("bg-link-outside", both(copy_outside(bg, "bg.png"), link(bg, "outside/bg.png")), "refuse",
             words=("outside the session",)),
        Case("bg-folder", make_dir(bg), "refuse", words=("front.png",)),
        Case("masks-partial", write("masks/front/000000.png", grey_png(level=255)), "refuse", words=("masks",)),
        Case("masks-beyond-end", every_camera(lambda c: both(*(write(f"masks/{c}/{k:06d}.png", grey_png(level=255))
                                                              for k in range(5)))), "refuse", words=("beyond",)),
        Case("masks-link-outside", both(every_camera(lambda c: both(*(write(f"masks/{c}/{k:06d}.png",
                                                                            grey_png(level=255)) for k in range(3)))),
                                        copy_outside("masks/top", "mtop"), link("masks/top", "outside/mtop")),
             "refuse", words=("outside the session",)),
        Case("video-garbage", both(remove("frames/front"), write("videos/front.mp4", bytes(range(256)) * 40)),
             "refuse", words=("front.mp4",)),
        Case("video-empty", both(remove("frames/front"), write("videos/front.mp4", b"")), "refuse",
             words=("front.mp4",)),
        Case("video-png-renamed", both(remove("frames/front"), write("videos/front.mp4", grey_png())), "refuse",
             words=("frames",)),
        Case("video-link-outside", both(remove("frames/front"), lambda ws: (ws / "outside" / "v.mp4").write_bytes(b"x"),
                                        link("videos/front.mp4", "outside/v.mp4")), "refuse",
             words=("outside the session",)),
        Case("video-folder", both(remove("frames/front"), make_dir("videos/front.mp4")), "refuse", words=("front",)),
    ]
    return cases


def _urdf_cases() -> list[Case]:
    laughs = (
        '<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
        + "".join(f'<!ENTITY lol{i} "{f"&lol{i - 1};" * 10 if i > 1 else "&lol;" * 10}">' for i in range(1, 10))
        + ']>\n<robot name="r"><link name="&lol9;"/></robot>\n'
    )
    xxe = (
        '<?xml version="1.0"?>\n<!DOCTYPE r [<!ENTITY x SYSTEM "file://{secret}">]>\n'
        '<robot name="&x;"><link name="a"/></robot>\n'
    )

    def xxe_mut(ws: Path) -> None:
        (ws / "outside" / "secret.txt").write_text(SECRET)
        (ws / "s" / URDF).write_text(xxe.format(secret=ws / "outside" / "secret.txt"))

    cases = [
        Case("urdf-no-visual", urdf_edit(r"(?s)<visual>.*?</visual>", "", count=0), "refuse", words=("no link with",)),
        Case("urdf-no-visual-track", urdf_edit(r"(?s)<visual>.*?</visual>", "", count=0), "refuse", cmd="track",
             words=("no link with",)),
        Case("urdf-malformed", urdf_edit(r"</robot>", "</robt>"), "refuse", words=("XML",)),
        Case("urdf-empty", write(URDF, ""), "refuse", words=("upper_body.urdf",)),
        Case("urdf-not-utf8", write(URDF, b"<robot name='\xff'/>"), "refuse", words=("upper_body.urdf",)),
        Case("urdf-billion-laughs", write(URDF, laughs), "refuse", words=("upper_body.urdf",)),
        Case("urdf-external-entity", xxe_mut, "refuse", words=("upper_body.urdf",)),
        Case("urdf-dtd", urdf_edit(r"<robot ", '<!DOCTYPE robot [<!ELEMENT robot ANY>]>\n<robot '), "refuse",
             words=("upper_body.urdf",)),
        Case("urdf-root-not-robot", write(URDF, '<?xml version="1.0"?><model name="x"/>'), "refuse",
             words=("<robot>",)),
        Case("urdf-no-link", write(URDF, '<?xml version="1.0"?><robot name="x"/>'), "refuse", words=("<link>",)),
        Case("urdf-deep-xml", write(URDF, '<robot name="x">' + "<a>" * 100_000 + "</a>" * 100_000 + "</robot>"),
             "refuse", words=("upper_body.urdf",)),
        Case("urdf-joint-type", urdf_edit(r'type="revolute"', 'type="ball"'), "refuse", words=("type",)),
        Case("urdf-joint-cycle", urdf_edit(r'<child link="neck"/>', '<child link="torso"/>'), "refuse",
             words=("upper_body.urdf",)),
        Case("urdf-zero-axis", urdf_edit(r'<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'), "refuse", words=("axis",)),
        Case("urdf-limits-reversed", urdf_edit(r'lower="-0.8" upper="1"', 'lower="1" upper="-0.8"'), "refuse",
             words=("limit",)),
        Case("urdf-origin-nan", urdf_edit(r'<origin xyz="0 0 0.55"', '<origin xyz="0 nan 0.55"'), "refuse",
             words=("finite",)),
        Case("urdf-origin-1e300", urdf_edit(r'<origin xyz="0 0 0"', '<origin xyz="1e300 0 0"'), "refuse",
             words=("within",)),
        Case("urdf-scale-1e300", urdf_edit(r'<mesh filename="meshes/torso.obj"/>',
                                           '<mesh filename="meshes/torso.obj" scale="1e300 1e300 1e300"/>'), "refuse",
             words=("scale",)),
        Case("urdf-scale-tiny", urdf_edit(r'<mesh filename="meshes/torso.obj"/>',
                                          '<mesh filename="meshes/torso.obj" scale="1e-30"/>'), "refuse",
             words=("torso",)),
        Case("urdf-long-attribute", urdf_edit(r'<origin xyz="0 0 0.55"', '<origin xyz="' + "1 " * 100_000 + '"'),
             "refuse", words=("origin",)),
        Case("mesh-missing", remove("model/meshes/torso.obj"), "refuse", words=("torso.obj",)),
        Case("mesh-garbage", write("model/meshes/torso.obj", bytes(range(256)) * 8), "refuse", words=("torso",)),
        Case("mesh-empty", write("model/meshes/torso.obj", ""), "refuse", words=("torso",)),
        Case("mesh-vertex-1e6", write("model/meshes/torso.obj", "v 0 0 0\nv 1e6 0 0\nv 0 1 0\nf 1 2 3\n"), "refuse",
             words=("torso.obj", "beyond")),
        Case("mesh-vertex-nan", write("model/meshes/torso.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"), "refuse",
             words=("torso.obj",)),
        Case("mesh-face-index", write("model/meshes/torso.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n"), "refuse",
             words=("torso",)),
        Case("urdf-huge-file", append(URDF, "<!--" + "x" * (20 << 20) + "-->\n"), "refuse", words=("larger than",)),
        Case("mesh-path-escape", urdf_edit(r"meshes/torso\.obj", "../../outside/torso.obj"), "refuse",
             words=("outside",)),
        Case("mesh-absolute", urdf_edit(r"meshes/torso\.obj", "/etc/hostname"), "refuse", words=("outside",)),
        Case("mesh-package-escape", urdf_edit(r"meshes/torso\.obj", "package://x/../../../outside/t.obj"), "refuse",
             words=("torso",)),
        Case("mesh-scheme", urdf_edit(r"meshes/torso\.obj", "http://example.com/t.obj"), "refuse", words=("scheme",)),
        Case("mesh-link-outside", both(copy_outside("model/meshes/torso.obj", "torso.obj"),
                                       link("model/meshes/torso.obj", "outside/torso.obj")), "refuse",
             words=("outside",)),
        Case("urdf-link-outside", both(copy_outside(URDF, "u.urdf"), link(URDF, "outside/u.urdf")), "refuse",
             words=("outside",)),
        Case("model-folder-missing", remove("model"), "refuse", words=("model",)),
    ]
    return cases


def _output_cases() -> list[Case]:
    def out_file(ws: Path) -> None:
        (ws / "out").write_text("x")

    def out_parent_file(ws: Path) -> None:
        (ws / "blocker").write_text("x")

    def out_with(name: str) -> Mut:
        def f(ws: Path) -> None:
            (ws / "out" / name).mkdir(parents=True)

        return f

    def finished(ws: Path) -> None:
        shutil.copytree(ws / "res", ws / "out")

    long = "o" * 300
    return [
        Case("out-is-file", out_file, "refuse", cmd="track", args=("--out", "{ws}/out"), words=("is a file",)),
        Case("out-parent-is-file", out_parent_file, "refuse", cmd="track", args=("--out", "{ws}/blocker/out"),
             words=("not a folder",)),
        Case("out-name-too-long", None, "refuse", cmd="track", args=("--out", "{ws}/" + long), words=("255",)),
        Case("out-run-json-folder", out_with("run.json"), "refuse", cmd="track", words=("run.json",)),
        Case("out-joints-folder", out_with("joints.csv"), "refuse", cmd="track", words=("joints.csv",)),
        Case("out-tb-file", lambda ws: ((ws / "out").mkdir(), (ws / "out" / "tb").write_text("x")), "refuse",
             cmd="track", words=("tb",)),
        Case("out-results-exist", finished, "refuse", cmd="track", words=("--overwrite",), extra={"eval": True}),
        Case("out-inside-proc", None, "refuse", cmd="track", args=("--out", "/proc/torchtrack-out"),
             words=("/proc",)),
        Case("out-unwritable", lambda ws: (ws / "ro").mkdir(mode=0o555), "refuse", cmd="track",
             args=("--out", "{ws}/ro/out"), words=("not writable",)),
        Case("batch-root-unwritable", lambda ws: (ws / "ro").mkdir(mode=0o555), "refuse", cmd="batch",
             args=("--out", "{ws}/ro/out"), words=("not writable",)),
        Case("eval-no-run-json", lambda ws: (ws / "res" / "run.json").unlink(), "refuse", cmd="eval",
             words=("run.json",)),
        Case("eval-result-missing", lambda ws: shutil.rmtree(ws / "res"), "refuse", cmd="eval", words=("res",)),
        Case("eval-links-folder", lambda ws: ((ws / "res" / "links.csv").unlink(), (ws / "res" / "links.csv").mkdir()),
             "refuse", cmd="eval", words=("links.csv",)),
        Case("eval-json-parent-file", out_parent_file, "refuse", cmd="eval", args=("--json", "{ws}/blocker/e.json"),
             words=("blocker",)),
        Case("eval-json-is-folder", lambda ws: (ws / "e.json").mkdir(), "refuse", cmd="eval",
             args=("--json", "{ws}/e.json"), words=("e.json",)),
        Case("eval-result-past-end", lambda ws: (ws / "res" / "links.csv").write_text(
            (ws / "res" / "links.csv").read_text() + "9,0.3,torso,0,0,1,1,0,0,0\n"), "refuse", cmd="eval",
             words=("beyond",)),
        Case("eval-ok", None, "ok", cmd="eval"),
        Case("eval-run-json-deep", lambda ws: (ws / "res" / "run.json").write_text("[" * 100_000 + "]" * 100_000),
             "refuse", cmd="eval", words=("run.json",)),
        Case("eval-run-json-garbage", lambda ws: (ws / "res" / "run.json").write_bytes(bytes(range(256))), "refuse",
             cmd="eval", words=("run.json",)),
        Case("eval-run-json-bigint", lambda ws: (ws / "res" / "run.json").write_text('{"a": ' + "9" * 5000 + "}"),
             "refuse", cmd="eval", words=("run.json",)),
        Case("batch-summary-folder", lambda ws: (ws / "out" / "summary.csv").mkdir(parents=True), "refuse",
             cmd="batch", words=("summary.csv",)),
        Case("batch-root-parent-file", out_parent_file, "refuse", cmd="batch", args=("--out", "{ws}/blocker/out"),
             words=("not a folder",)),
        Case("batch-root-is-file", out_file, "refuse", cmd="batch", words=("is a file",)),
        Case("batch-max-memory-bad", None, "refuse", cmd="batch", args=("--max-memory", "lots"),
             words=("--max-memory",)),
        Case("track-max-memory-bad", None, "refuse", cmd="track", args=("--max-memory=-1G",),
             words=("--max-memory",)),
        Case("track-max-memory-tiny", None, "refuse", cmd="track", args=("--max-memory", "1M"),
             words=("--max-memory",)),
        Case("track-frames-outside", None, "refuse", cmd="track", args=("--frames", "5", "9"), words=("frame range",)),
        Case("track-frames-negative", None, "refuse", cmd="track", args=("--frames", "-3", "2"),
             words=("frame range",)),
        Case("track-frames-huge", None, "refuse", cmd="track", args=("--frames", "0", "9" * 30),
             words=("frame range",)),
        Case("track-unknown-device", None, "refuse", cmd="track", args=("--device", "tpu:9"), words=("device",)),
        Case("track-threads-zero", None, "refuse", cmd="track", args=("--threads", "0"), words=("--threads",)),
    ]


def _config_cases() -> list[Case]:
    def cfg(text: str | bytes) -> Mut:
        def f(ws: Path) -> None:
            (ws / "cfg.toml").write_bytes(text.encode() if isinstance(text, str) else text)

        return f

    a = ("--config", "{ws}/cfg.toml")
    return [
        Case("config-malformed", cfg("[filter\n"), "refuse", cmd="track", args=a, words=("cfg.toml",)),
        Case("config-unknown-key", cfg("[filter]\nwobble = 1\n"), "refuse", cmd="track", args=a, words=("wobble",)),
        Case("config-out-of-range", cfg("[filter]\niterations = 0\n"), "refuse", cmd="track", args=a,
             words=("iterations",)),
        Case("config-nan", cfg("[filter]\nacc_std = nan\n"), "refuse", cmd="track", args=a, words=("acc_std",)),
        Case("config-bigint", cfg("[filter]\niterations = " + "9" * 5000 + "\n"), "refuse", cmd="track", args=a,
             words=("digits",)),
        Case("config-deep", cfg("[filter]\nx = " + "[" * 3000 + "]" * 3000 + "\n"), "refuse", cmd="track", args=a,
             words=("nested",)),
        Case("config-huge", cfg("[filter]\n" + "# pad\n" * 500_000), "refuse", cmd="track", args=a,
             words=("larger than",)),
        Case("config-binary", cfg(bytes(range(256))), "refuse", cmd="track", args=a, words=("cfg.toml",)),
        Case("config-missing", None, "refuse", cmd="track", args=a, words=("cfg.toml",)),
        Case("config-wrong-type", cfg('[filter]\niterations = "three"\n'), "refuse", cmd="track", args=a,
             words=("iterations",)),
    ]


def _sweep_cases() -> list[Case]:
    def sweep(body: str) -> Mut:
        def f(ws: Path) -> None:
            (ws / "sweep.toml").write_text(f'[sweep]\nsessions = ["{ws / "s"}"]\n' + body)

        return f

    def grid(n_keys: int, n_values: int) -> str:
        keys = ["huber", "damping", "acc_std", "meas_std_px", "gate_chi2", "lost_nis", "init_q_std",
                "init_qdot_std", "common_offset_std_px", "search_damping", "lost_support"][:n_keys]
        return "[grid]\n" + "".join(
            f'"filter.{k}" = [{", ".join(str(round(0.05 + 0.01 * i, 3)) for i in range(n_values))}]\n' for k in keys
        )

    dry = "sweep-dry"
    return [
        Case("sweep-1e6-dry", sweep(grid(2, 1000)), "refuse", cmd=dry, words=("1000000 settings",)),
        Case("sweep-1e6", sweep(grid(2, 1000)), "refuse", cmd="sweep", words=("1000000 settings",)),
        Case("sweep-1e20-dry", sweep(grid(10, 100)), "refuse", cmd=dry, words=("settings", "--max-settings")),
        Case("sweep-1e11", sweep(grid(11, 10)), "refuse", cmd="sweep", words=("settings",)),
        Case("sweep-list-20000", sweep("".join('[[list]]\n"filter.huber" = 1.0\n' for _ in range(20_000))), "refuse",
             cmd=dry, words=("20000 settings",)),
        Case("sweep-over-own-limit", sweep(grid(2, 10)), "refuse", cmd=dry, args=("--max-settings", "50"),
             words=("100 settings",)),
        Case("sweep-max-settings-zero", sweep(grid(1, 2)), "refuse", cmd=dry, args=("--max-settings", "0"),
             words=("--max-settings",)),
        Case("sweep-small-dry", sweep(grid(2, 3)), "ok", cmd=dry),
        Case("sweep-unknown-key", sweep('[grid]\n"filter.wobble" = [1, 2]\n'), "refuse", cmd=dry, words=("wobble",)),
        Case("sweep-empty-values", sweep('[grid]\n"filter.huber" = []\n'), "refuse", cmd=dry, words=("empty",)),
        Case("sweep-not-array", sweep('[grid]\n"filter.huber" = 1.0\n'), "refuse", cmd=dry, words=("array",)),
        Case("sweep-bad-value", sweep('[grid]\n"filter.iterations" = [1, 0]\n'), "refuse", cmd=dry,
             words=("iterations",)),
        Case("sweep-bigint", sweep('[grid]\n"filter.iterations" = [' + "9" * 5000 + "]\n"), "refuse", cmd=dry,
             words=("digits",)),
        Case("sweep-deep", sweep('[grid]\n"filter.huber" = ' + "[" * 2000 + "]" * 2000 + "\n"), "refuse", cmd=dry,
             words=("nested",)),
        Case("sweep-unknown-table", sweep("[wobble]\n"), "refuse", cmd=dry, words=("wobble",)),
        Case("sweep-no-settings", sweep(""), "refuse", cmd=dry, words=("settings",)),
        Case("sweep-synthetic-1e9-frames", lambda ws: (ws / "sweep.toml").write_text(
            '[sweep.synthetic.g]\nprotocol = "groove"\nframes = 1000000000\n[grid]\n"filter.huber" = [1.0]\n'),
             "refuse", cmd=dry, words=("frames",)),
        Case("sweep-synthetic-huge-size", lambda ws: (ws / "sweep.toml").write_text(
            '[sweep.synthetic.g]\nprotocol = "groove"\nsize = [100000, 100000]\n[grid]\n"filter.huber" = [1.0]\n'),
             "refuse", cmd=dry, words=("size",)),
        Case("sweep-synthetic-inf-noise", lambda ws: (ws / "sweep.toml").write_text(
            '[sweep.synthetic.g]\nprotocol = "groove"\nnoise = inf\n[grid]\n"filter.huber" = [1.0]\n'),
             "refuse", cmd=dry, words=("noise",)),
    ]


def _batch_cases() -> list[Case]:
    def archive(*bad: tuple[str, Mut]) -> Mut:
        """``s/`` becomes an archive: ``good/`` (the session as it is) and one broken copy per entry."""

        def f(ws: Path) -> None:
            src = ws / "session-copy"
            shutil.move(ws / "s", src)
            (ws / "s").mkdir()
            shutil.copytree(src, ws / "s" / "good")
            for name, mut in bad:
                shutil.copytree(src, ws / "s" / name)
                sub = ws / f"ws-{name}"
                sub.mkdir()
                (sub / "outside").mkdir()
                os.symlink(ws / "s" / name, sub / "s")
                mut(sub)
            shutil.rmtree(src)

        return f

    mixed = archive(
        ("bad-toml", write("session.toml", "[session\n")),
        ("no-visual", urdf_edit(r"(?s)<visual>.*?</visual>", "", count=0)),
        ("stray-frame", every_camera(lambda c: write(f"frames/{c}/99999999.png", grey_png()))),
        ("gt-outside", both(lambda ws: (ws / "outside" / "x.csv").write_text(f"{SECRET}\n"),
                            link("ground_truth/links.csv", "outside/x.csv"))),
        ("root-absurd", edit("session.toml", r"root_xyz = \[[^\]]*\]", "root_xyz = [1e300, 0.0, 1.0]")),
        ("long-camera", edit("calibration.toml", r'name = "front"', f'name = "{"f" * 300}"')),
    )
    return [
        Case("batch-mixed", mixed, "batch", cmd="batch",
             extra={"done": {"good"}, "invalid": {"bad-toml", "no-visual", "stray-frame", "root-absurd", "long-camera"},
                    # tracking needs no ground truth: tracked, its evaluation refused in the summary
                    "done_but": {"gt-outside": "outside the session"}}),
    ]


def _corpus() -> list[Case]:
    cases = (_toml_cases() + _calibration_cases() + _gt_cases() + _image_cases() + _urdf_cases() + _output_cases()
             + _config_cases() + _sweep_cases() + _batch_cases())
    ids = [c.id for c in cases]
    assert len(ids) == len(set(ids)), sorted({i for i in ids if ids.count(i) > 1})
    return cases


CORPUS = _corpus()


# ----------------------------------------------------------------------------------------
# running one case
# ----------------------------------------------------------------------------------------
def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """Relative path -> (size, mtime in ns) of everything under ``root`` (links not followed)."""
    out = {}
    if not root.exists():
        return out
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if not p.is_dir() else 0, st.st_mtime_ns)
    return out


def _argv(case: Case, ws: Path) -> list[str]:
    s, out, res = str(ws / "s"), str(ws / "out"), str(ws / "res")
    extra = [a.replace("{ws}", str(ws)) for a in case.args]
    if case.cmd == "validate":
        return ["validate", s, *extra]
    if case.cmd == "track":
        opts = [] if "--out" in extra else ["--out", out]
        return ["track", s, *opts, "--no-progress", *extra]
    if case.cmd == "eval":
        return ["eval", s, res, *extra]
    if case.cmd == "batch":
        opts = [] if "--out" in extra else ["--out", out]
        return ["batch", s, *opts, *extra]
    if case.cmd in ("sweep", "sweep-dry"):
        dry = ["--dry-run"] if case.cmd == "sweep-dry" else []
        return ["sweep", str(ws / "sweep.toml"), "--out", out, "--no-progress", *dry, *extra]
    raise AssertionError(case.cmd)


def _check_outputs(out: Path, complete: bool = True) -> None:
    """Nothing of the outside marker in any file under ``out``; with ``complete``, no result file without
    run.json."""
    for p in out.rglob("*") if out.is_dir() else []:
        if p.is_file() and not p.is_symlink():
            if complete and p.name in ("joints.csv", "links.csv", "kinematics.csv", "config.toml"):
                assert (p.parent / "run.json").is_file(), f"{p} without run.json"
            if p.stat().st_size < (8 << 20):
                assert SECRET.encode() not in p.read_bytes(), f"{p} shows a file from outside the session"


def run_case(case: Case, base: Base, ws: Path) -> None:
    shutil.copytree(base.session, ws / "s", symlinks=True)
    shutil.copytree(base.result, ws / "res", symlinks=True)
    (ws / "outside").mkdir()
    if case.mutate is not None:
        case.mutate(ws)
    top_before = {p.name for p in ws.iterdir()}
    session_before = _tree(ws / "s")
    out_before = _tree(ws / "out")
    res_before = _tree(ws / "res")

    rc, stdout, stderr = _cli(_argv(case, ws))

    shown = stdout + stderr
    assert "Traceback" not in shown, shown[-2000:]
    assert SECRET not in shown, "output shows a file from outside the session"
    lines = stderr.strip().splitlines()
    if case.expect == "refuse":
        assert rc == 2, (rc, stderr[-1000:], stdout[-500:])
        assert 1 <= len(lines) <= 3, stderr[-2000:]
        assert lines[-1].startswith("torchtrack: error:") or case.cmd in ("sweep", "sweep-dry"), lines
        for w in case.words:
            assert w in stderr, (w, stderr)
        assert not (ws / "out" / "run.json").exists() or "run.json" in out_before
        if case.cmd not in ("batch",):
            assert _tree(ws / "out") == out_before, "a refused command wrote into its output folder"
    elif case.expect == "ok":
        assert rc == 0, (rc, stderr[-2000:])
        if case.cmd == "track":
            assert (ws / "out" / "run.json").is_file()
    elif case.expect == "batch":
        assert rc == 1, (rc, stderr[-2000:])
        import csv

        rows = {r["session"]: r for r in csv.DictReader(open(ws / "out" / "summary.csv", encoding="utf-8"))}
        for name in case.extra["done"]:
            assert rows[name]["status"] == "done", rows[name]
            assert (ws / "out" / name / "run.json").is_file()
        for name, words in case.extra.get("done_but", {}).items():
            assert rows[name]["status"] == "done" and words in rows[name]["error"], rows[name]
        for name in case.extra["invalid"]:
            assert rows[name]["status"] == "invalid", rows[name]
            assert not (ws / "out" / name / "run.json").exists()
            assert "\n" not in rows[name]["error"] and len(rows[name]["error"]) < 400, rows[name]["error"]
    else:
        raise AssertionError(case.expect)

    # whatever the outcome: the session untouched, nothing written beside the output folder
    assert _tree(ws / "s") == session_before, "the command changed the session"
    new_top = {p.name for p in ws.iterdir()} - top_before
    assert new_top <= {"out"}, f"written outside the output folder: {sorted(new_top)}"
    if case.cmd != "eval" or case.expect == "refuse":
        assert {k for k in _tree(ws / "res")} == set(res_before), "the result folder changed"
    _check_outputs(ws / "out")
    _check_outputs(ws / "res", complete=False)  # the case may have made it incomplete


def _params():
    for c in CORPUS:
        marks = [pytest.mark.slow] if c.slow else []
        yield pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("case", list(_params()))
def test_fuzz_case(case: Case, base: Base, tmp_path: Path) -> None:
    if case.id == "out-inside-proc" and not Path("/proc").is_dir():
        pytest.skip("no /proc here")
    if case.id.endswith("-unwritable") and os.geteuid() == 0:
        pytest.skip("the superuser writes into any folder")
    run_case(case, base, tmp_path)


def test_corpus_covers_the_classes() -> None:
    """At least 150 mutations, spread over the classes of bad input the session format names."""
    assert len(CORPUS) >= 150
    prefixes = {c.id.split("-")[0] for c in CORPUS}
    for p in ("toml", "fps", "initial", "calib", "gt", "png", "frames", "bg", "masks", "video", "urdf", "mesh",
              "out", "eval", "batch", "config", "sweep"):
        assert p in prefixes, p
    assert sum(c.expect == "ok" for c in CORPUS) >= 15  # carried through, not only refused


# ----------------------------------------------------------------------------------------
# the memory limit: a process of its own
# ----------------------------------------------------------------------------------------
_HUNGRY = """
import sys
import numpy as np
import torchtrack.pipeline as pipeline
from torchtrack import limits
from torchtrack.cli import main

real = pipeline.track_sessions
def hungry(*args, **kwargs):  # a tracking run that keeps allocating, 10 MiB at a time, up to 4 GiB
    blocks = [np.ones(10 << 20, np.uint8) for _ in range(400)]
    return real(*args, **kwargs)
pipeline.track_sessions = hungry
limit = limits.resident_bytes() + (300 << 20)
sys.exit(main(["track", sys.argv[1], "--out", sys.argv[2], "--no-progress", "--max-memory", str(limit)]))
"""


def test_max_memory_stops_with_one_line(base: Base, tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[1])}
    r = subprocess.run(
        [sys.executable, "-c", _HUNGRY, str(base.session), str(out)], capture_output=True, text=True, timeout=300,
        env=env,
    )
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "out of memory" in lines[0] and "--max-memory" in lines[0], r.stderr[-2000:]
    assert not out.exists()


def test_max_memory_from_the_environment_is_parsed_and_lifted(base: Base, tmp_path: Path, monkeypatch) -> None:
    from torchtrack import limits

    monkeypatch.setenv(limits.ENV_VAR, "plenty")
    rc, _, err = _cli(["track", str(base.session), "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and limits.ENV_VAR in err and not (tmp_path / "o").exists()
    monkeypatch.setenv(limits.ENV_VAR, "64G")
    rc, _, err = _cli(["validate", str(base.session)])
    assert rc == 0, err
    assert limits.memory_limit() is None and os.environ[limits.ENV_VAR] == "64G"  # lifted, the variable restored
    assert limits.parse_size("1.5G") == 3 << 29 and limits.parse_size("512 MiB") == 512 << 20


# ----------------------------------------------------------------------------------------
# a run that fails after its output folder was made leaves nothing behind
# ----------------------------------------------------------------------------------------
def test_a_refused_write_leaves_no_result_folder(base: Base, tmp_path: Path, monkeypatch) -> None:
    import torchtrack.io as tio
    from torchtrack.errors import TorchtrackError

    def refuse(out, **kwargs):
        raise TorchtrackError(out, "refused here")

    monkeypatch.setattr(tio, "write_results", refuse)
    rc, _, err = _cli(["track", str(base.session), "--out", str(tmp_path / "a" / "b"), "--no-progress"])
    assert rc == 2 and "refused here" in err
    assert not (tmp_path / "a").exists()  # no config.toml, no tb/, not even the folders


def test_running_out_of_memory_while_tracking_leaves_nothing(base: Base, tmp_path: Path, monkeypatch) -> None:
    from torchtrack.tracker import Tracker

    real = Tracker.motion_estimation

    def starved(self, *args, **kwargs):
        for k, rep in enumerate(real(self, *args, **kwargs)):
            if k == 1:
                raise MemoryError
            yield rep

    monkeypatch.setattr(Tracker, "motion_estimation", starved)
    out = tmp_path / "out"
    out.mkdir()  # an existing, empty folder stays as it was
    rc, _, err = _cli(["track", str(base.session), "--out", str(out), "--no-progress"])
    assert rc == 2 and err.strip().splitlines() == [err.strip()] and "out of memory" in err
    assert list(out.iterdir()) == []
