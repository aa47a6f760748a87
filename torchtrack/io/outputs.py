"""Result folders checked before anything is written, and cleaned up when a run fails.

:func:`check_output_folder` decides, without writing, whether a folder can receive results: it
is a folder or can be created (its nearest existing ancestor is a writable folder), every path
component fits a file name, and none of the result files' names is taken by a folder.
:class:`ResultFolders` holds the result folders of one run: it checks them all first, creates
them only when the run's validation is over, and :meth:`ResultFolders.discard` removes what the
run wrote into a folder that did not get its ``run.json``, so a refused or failed session leaves
no half-made result behind.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path

from torchtrack.errors import TorchtrackError

__all__ = ["RESULT_FILES", "check_output_folder", "make_folder", "ResultFolders"]

#: Files a result folder receives (docs/session-format.md), ``run.json`` last.
RESULT_FILES = ("config.toml", "joints.csv", "links.csv", "kinematics.csv", "run.json")

_NAME_MAX = 255  # bytes of one path component on common file systems


def check_output_folder(
    path: str | os.PathLike, *, files: Iterable[str] = RESULT_FILES, error: type[TorchtrackError] = TorchtrackError
) -> Path:
    """Check that ``path`` can receive the named files; nothing is written.

    Args:
        path: the output folder (it may not exist yet).
        files: names of the files to be written into it.
        error: the error class raised.

    Returns:
        ``path`` made absolute.

    Raises:
        TorchtrackError (``error``): a path component too long for a file name; the folder is a file;
            it or the ancestor it would be created in is not a writable folder; a named file is a folder.
    """
    p = Path(os.path.abspath(path))
    for part in p.parts:
        if len(os.fsencode(part)) > _NAME_MAX:
            raise error(p, f"a component of the path is longer than {_NAME_MAX} bytes")
    if p.exists():
        if not p.is_dir():
            raise error(p, "the output folder is a file")
        if not os.access(p, os.W_OK | os.X_OK):
            raise error(p, "the output folder is not writable")
    else:
        anc = p.parent
        while not anc.exists() and not anc.is_symlink() and anc != anc.parent:
            anc = anc.parent
        if not anc.is_dir():
            raise error(p, f"cannot create the output folder: {anc} is not a folder")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise error(p, f"cannot create the output folder: {anc} is not writable")
    for name in files:
        f = p / name
        if f.is_dir() or (f.exists() and not f.is_file()):
            raise error(f, "a result file of this name cannot be written: the path is a folder or not a file")
    return p


def make_folder(path: str | os.PathLike, error: type[TorchtrackError] = TorchtrackError) -> Path:
    """``mkdir -p`` with an OS failure (a full disk, a read-only file system) as one error line."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise error(p, f"cannot create the output folder ({exc.strerror or exc})") from None
    return p


class ResultFolders:
    """The result folders of one run: checked at once, created later, cleaned up on failure.

    Args:
        outs: the result folders.
        overwrite: earlier results may be replaced (else a folder holding ``run.json`` is refused).

    Raises:
        TorchtrackError: a folder fails :func:`check_output_folder`, or holds results and
            ``overwrite`` is false.
    """

    def __init__(self, outs: Sequence[str | os.PathLike], *, overwrite: bool) -> None:
        self.outs = [Path(o) for o in outs]
        for o in self.outs:
            check_output_folder(o)
            if (o / "tb").exists() and not (o / "tb").is_dir():
                raise TorchtrackError(o / "tb", "the TensorBoard folder's name is taken by a file")
            if (o / "run.json").exists() and not overwrite:
                raise TorchtrackError(o, "results exist; pass --overwrite to replace them")
        self._created: dict[Path, list[Path]] = {}

    def create(self) -> None:
        """Create every folder (and its missing parents), remembering which were new."""
        for o in self.outs:
            new = []
            p = Path(os.path.abspath(o))
            while not p.exists() and p != p.parent:
                new.append(p)
                p = p.parent
            make_folder(o)
            self._created[o] = new

    def discard(self, out: str | os.PathLike) -> None:
        """Remove what this run wrote into ``out`` unless it holds ``run.json``.

        ``config.toml`` and ``tb/`` go; so do the folder and the parents this run created, when empty.
        """
        o = Path(out)
        if (o / "run.json").exists():
            return
        (o / "config.toml").unlink(missing_ok=True)
        if (o / "tb").is_dir() and not (o / "tb").is_symlink():
            shutil.rmtree(o / "tb", ignore_errors=True)
        for p in self._created.get(o, []):  # deepest first
            try:
                p.rmdir()
            except OSError:
                break

    def discard_all(self) -> None:
        """:meth:`discard` every folder."""
        for o in self.outs:
            self.discard(o)
