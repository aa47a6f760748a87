"""Where the folders that torchtrack ships with live: the subject models and the configs.

The repository keeps them at its top level (``assets/``, ``configs/``); the wheel carries them
inside the package as ``torchtrack/_assets`` and ``torchtrack/_configs`` (``pyproject.toml`` maps
the folders). :func:`shipped_folder` finds the installed copy first, then the source checkout's
(a checkout on ``PYTHONPATH`` or an editable install), so the same code serves both.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["shipped_folder"]


def shipped_folder(name: str) -> Path | None:
    """The shipped folder ``name`` (``"assets"`` or ``"configs"``), or ``None`` when neither copy exists.

    Args:
        name: the folder's name in the repository; the wheel names it ``_<name>`` inside the package.

    Returns:
        ``torchtrack/_<name>`` of an installed wheel, else ``<name>/`` beside the package of a source
        checkout, else ``None``.
    """
    package = resources.files("torchtrack")
    if isinstance(package, Path):  # a package on the file system (not in a zip archive)
        for folder in (package / f"_{name}", package.parent / name):
            if folder.is_dir():
                return folder.resolve()
    return None
