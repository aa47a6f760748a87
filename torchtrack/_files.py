"""Small file helpers shared by the readers: bounded TOML and CSV with one-line errors, path confinement.

Every file torchtrack reads may come from a stranger. The readers here bound what one file may
hold (its size, its nesting depth, the length of its strings and arrays, its integers) and turn
every failure of the parser (including Python's own limits, such as the digit limit of ``int`` and
the recursion limit) into one :class:`~torchtrack.errors.TorchtrackError` line naming the file.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from torchtrack.errors import TorchtrackError

__all__ = [
    "read_toml",
    "read_csv",
    "read_json",
    "is_inside",
    "confined",
    "short_repr",
    "atomic_target",
    "MAX_TOML_BYTES",
    "MAX_TOML_DEPTH",
    "MAX_TOML_STRING",
    "MAX_TOML_ARRAY",
    "MAX_CSV_BYTES",
    "MAX_CSV_FIELD",
    "MAX_CSV_COLUMNS",
]

#: Largest TOML file read (bytes): sessions, calibrations, configs and sweeps are a few kB.
MAX_TOML_BYTES = 2 << 20
#: Deepest nesting of tables and arrays in a TOML file (a calibration matrix is 3 deep).
MAX_TOML_DEPTH = 24
#: Longest TOML string or key (characters).
MAX_TOML_STRING = 16384
#: Most items in one TOML array (a sweep's value list, a session list).
MAX_TOML_ARRAY = 100_000
#: Largest integer magnitude: TOML's integers are 64-bit.
_MAX_INT = 2**63 - 1
#: Largest CSV file read (bytes): ground truth and results of about a day at 30 fps.
MAX_CSV_BYTES = 4 << 30
#: Largest JSON file read (``run.json``, ``eval.json``; bytes).
MAX_JSON_BYTES = 512 << 20
#: Longest CSV field (characters).
MAX_CSV_FIELD = 4096
#: Most columns of a CSV file.
MAX_CSV_COLUMNS = 10_000


def short_repr(value, limit: int = 60) -> str:
    """``repr(value)`` cut to about ``limit`` characters, so that an error message stays one short line."""
    if isinstance(value, (list, tuple, dict)) and len(value) > 8:
        return f"a {type(value).__name__} of {len(value)} items"
    try:
        text = repr(value)
    except ValueError:  # an int beyond Python's digit limit
        return "a number with too many digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_tree(doc: dict) -> str | None:
    """The first violated bound of a parsed TOML document, as a problem naming its key, or ``None``."""
    stack: list[tuple[object, str, int]] = [(doc, "", 1)]
    while stack:
        value, where, depth = stack.pop()
        if depth > MAX_TOML_DEPTH:
            return f"key '{where}' is nested more than {MAX_TOML_DEPTH} deep"
        if isinstance(value, dict):
            for k, v in value.items():
                if len(k) > MAX_TOML_STRING:
                    return f"a key of {len(k)} characters (at most {MAX_TOML_STRING})"
                stack.append((v, f"{where}.{k}" if where else k, depth + 1))
        elif isinstance(value, list):
            if len(value) > MAX_TOML_ARRAY:
                return f"key '{where}' holds an array of {len(value)} items (at most {MAX_TOML_ARRAY})"
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value))
        elif isinstance(value, str):
            if len(value) > MAX_TOML_STRING:
                return f"key '{where}' holds a string of {len(value)} characters (at most {MAX_TOML_STRING})"
        elif isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > _MAX_INT:
                return f"key '{where}' holds an integer beyond 64 bits"
    return None


def read_toml(path: Path, error: type[TorchtrackError] = TorchtrackError, *, missing: str = "file not found") -> dict:
    """Parse a TOML file within bounds; every failure is ``error(path, problem)`` on one line.

    The bounds: at most :data:`MAX_TOML_BYTES` bytes, tables and arrays nested at most
    :data:`MAX_TOML_DEPTH` deep, strings and keys of at most :data:`MAX_TOML_STRING` characters,
    arrays of at most :data:`MAX_TOML_ARRAY` items, 64-bit integers. Numbers are checked for range
    and finiteness by the reader of each key, which knows its physical meaning.

    Args:
        path: the file.
        error: the :class:`~torchtrack.errors.TorchtrackError` subclass to raise.
        missing: the problem reported when the file does not exist.
    """
    path = Path(path)
    if not path.exists():
        raise error(path, missing)
    if not path.is_file():
        raise error(path, "not a file")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
    except OSError as exc:
        raise error(path, f"cannot read the file ({exc.strerror or exc})") from None
    if len(data) > MAX_TOML_BYTES:
        raise error(path, f"file larger than {MAX_TOML_BYTES} bytes; not a torchtrack TOML file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(path, "malformed TOML: not UTF-8 text") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(path, f"malformed TOML: {exc}") from None
    except RecursionError:
        raise error(path, f"malformed TOML: arrays or tables nested more than {MAX_TOML_DEPTH} deep") from None
    except ValueError as exc:  # Python's own limits, e.g. the digits of an int
        problem = "an integer with too many digits" if "digits" in str(exc) else short_repr(str(exc), 120)
        raise error(path, f"malformed TOML: {problem}") from None
    problem = _check_tree(doc)
    if problem:
        raise error(path, problem)
    return doc


def read_csv(
    path: Path, error: type[TorchtrackError] = TorchtrackError
) -> tuple[list[str], Iterator[tuple[int, list[str]]]]:
    """Open a CSV file within bounds: its header and an iterator over ``(line number, fields)``.

    Blank rows are skipped. The bounds: at most :data:`MAX_CSV_BYTES` bytes, fields of at most
    :data:`MAX_CSV_FIELD` characters, at most :data:`MAX_CSV_COLUMNS` columns; the iterator
    raises ``error`` for a violation, for text that is not UTF-8 and for malformed CSV. The file
    is closed when the iterator is exhausted or garbage collected.

    Raises:
        TorchtrackError (``error``): the file is missing, too large, empty, or its header is malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise error(path, "missing file" if not path.exists() else "not a file")
    try:
        size = path.stat().st_size
        f = open(path, encoding="utf-8", newline="")  # noqa: SIM115 - closed by the generator
    except OSError as exc:
        raise error(path, f"cannot read the file ({exc.strerror or exc})") from None
    if size > MAX_CSV_BYTES:
        f.close()
        raise error(path, f"file of {size} bytes exceeds the limit of {MAX_CSV_BYTES}")
    old = csv.field_size_limit(MAX_CSV_FIELD)
    try:
        reader = csv.reader(f)
        try:
            header = next(reader, None)
        except UnicodeDecodeError:
            raise error(path, "not UTF-8 text") from None
        except csv.Error as exc:
            raise error(path, f"malformed CSV ({exc})") from None
    except BaseException:
        f.close()
        raise
    finally:
        csv.field_size_limit(old)
    if header is None:
        f.close()
        raise error(path, "empty file (no header)")
    if len(header) > MAX_CSV_COLUMNS:
        f.close()
        raise error(path, f"header of {len(header)} columns exceeds the limit of {MAX_CSV_COLUMNS}")
    header = [h.strip() for h in header]
    if header and header[0].startswith("\ufeff"):
        header[0] = header[0][1:]

    def rows() -> Iterator[tuple[int, list[str]]]:
        with f:
            while True:
                old = csv.field_size_limit(MAX_CSV_FIELD)
                try:
                    r = next(reader, None)
                except UnicodeDecodeError:
                    raise error(path, "not UTF-8 text") from None
                except csv.Error as exc:
                    raise error(path, f"line {reader.line_num}: malformed CSV ({exc})") from None
                finally:
                    csv.field_size_limit(old)
                if r is None:
                    return
                if len(r) > MAX_CSV_COLUMNS:
                    raise error(path, f"line {reader.line_num}: more than {MAX_CSV_COLUMNS} fields")
                if r and any(c.strip() for c in r):
                    yield reader.line_num, r

    return header, rows()


def read_json(path: Path, error: type[TorchtrackError] = TorchtrackError):
    """Parse a JSON file of at most :data:`MAX_JSON_BYTES`; every failure (also nesting past Python's
    recursion limit) is ``error(path, problem)`` on one line."""
    path = Path(path)
    if not path.is_file():
        raise error(path, "missing file" if not path.exists() else "not a file")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
    except OSError as exc:
        raise error(path, f"cannot read the file ({exc.strerror or exc})") from None
    if len(data) > MAX_JSON_BYTES:
        raise error(path, f"file larger than {MAX_JSON_BYTES} bytes")
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise error(path, "not UTF-8 text") from None
    except RecursionError:
        raise error(path, "not valid JSON (nested too deep)") from None
    except ValueError as exc:  # JSONDecodeError, and Python's int-digit limit
        raise error(path, f"not valid JSON ({short_repr(str(exc), 120)})") from None


def is_inside(path: Path, root: Path) -> bool:
    """Whether ``path`` lies under ``root`` (both already resolved)."""
    return Path(path).is_relative_to(root)


def confined(path: str | os.PathLike, real_root: Path, error: type[TorchtrackError] = TorchtrackError) -> Path:
    """``path`` with links resolved, after checking that it stays inside ``real_root`` (resolved).

    A link (or a ``..`` path) leading out of the session folder is refused before anything is
    read through it; the message names the path inside the session, never what it leads to.

    Raises:
        TorchtrackError (``error``): the path leads outside ``real_root``, or it cannot be resolved.
    """
    path = Path(path)
    try:
        real = Path(os.path.realpath(path))
    except (OSError, ValueError) as exc:
        raise error(path, f"cannot resolve the path ({getattr(exc, 'strerror', None) or exc})") from None
    if not is_inside(real, real_root):
        raise error(path, "is a link or path leading outside the session folder; it is not read")
    return real
@contextmanager
def atomic_target(
    path: str | os.PathLike, suffix: str = ".tmp", mode: int = 0o644, *, make_parents: bool = True
) -> Iterator[Path]:
    """A temporary file beside ``path`` to write into; renamed onto ``path`` when the block succeeds.

    On any exception the temporary file is removed and an earlier file at ``path`` stays as it
    was: a crash never leaves a half-written file under the final name.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_target(d / "a.txt") as tmp:
        ...     _ = tmp.write_text("hello")
        >>> (d / "a.txt").read_text()
        'hello'
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if make_parents:
        folder.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=folder)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, mode)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
