"""The next frame's evidence, decoded and extracted in another process while this frame is tracked.

Image evidence (background subtraction, edges, contour tracing, the smooth contour model) depends
only on a frame's images and the box it is extracted in, not on the state being estimated. With
``[evidence] lookahead_px`` the box of frame k+1 is known once frame k's prediction is
(:meth:`~torchtrack.measure.ImageEvidence.prefetch`), so frame k+1 can be extracted while frame k
is matched and updated. Threads cannot do that on a CPU: the tracking loop and the extraction are
both full of small operations that hold the interpreter lock, and each halves the other's speed.
A worker process has its own interpreter:

* :class:`FrameLoader` decodes frame k of every session; it reopens the sessions in whichever
  process calls it, so that no file or decoder is shared across a fork.
* :class:`EvidenceProcess` is one worker with the tracker's background models, intrinsics and
  undistortion, which decodes the frame itself and returns each camera's evidence with the
  silhouette cropped to its box (a few hundred kB per frame through the pipe).

The worker comes from a fork server (a clean process started once, which forks the workers), not
from a fork of the tracking process: a fork inherits the locks of every other thread, and a video
decoder's threads (PyAV's) left one held, which hung the child. Until its first frame is back
(the fork server imports torch once, in about two seconds) the tracking thread extracts the frames
itself, and a worker silent for :data:`WORKER_TIMEOUT_S` is given up. The worker runs the same code
on the same inputs in one torch thread, as the tracking thread does with ``--threads 1``; the
results are the same bits. A worker that fails or dies costs only speed: the caller extracts the
frame itself, and an error that belongs to the input is raised there.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import sys
import types
from concurrent.futures import Future, ProcessPoolExecutor

import torch

__all__ = ["EvidenceProcess", "FrameLoader", "process_available"]


#: Seconds the tracking thread waits for a frame from a worker that has delivered before, then gives it up.
WORKER_TIMEOUT_S = 120.0

#: Extractions this process took from workers (for benchmarks and tests: whether the look-ahead ran).
TAKEN = {"extractions": 0}


def process_available() -> bool:
    """Whether a worker process can start here: from a fork server, on Linux (elsewhere the threads
    extract ahead)."""
    return sys.platform.startswith("linux") and "forkserver" in multiprocessing.get_all_start_methods()


class FrameLoader:
    """``loader(k) -> images[s][c]``: frame ``k`` of every session and camera, a tensor or a reason
    string (past the end, unusable frame), as the tracking loop reads them.

    Args:
        session_dirs: one folder per image source.
        camera_names: the rig's cameras, in order.
        colour: colour frames (3, H, W) RGB, else luminance (H, W).
        allow_outside_meshes: passed to :func:`~torchtrack.io.open_session`.
        sessions: the sessions already opened in this process (reused here, reopened elsewhere).
    """

    def __init__(self, session_dirs, camera_names, colour: bool = False, *, allow_outside_meshes: bool = False,
                 sessions=None) -> None:
        self.session_dirs = [str(d) for d in session_dirs]
        self.camera_names = list(camera_names)
        self.colour, self.allow = colour, allow_outside_meshes
        self._pid = os.getpid() if sessions is not None else None
        self._sessions = list(sessions) if sessions is not None else None

    def __getstate__(self) -> dict:  # another process opens its own sessions
        return {**self.__dict__, "_pid": None, "_sessions": None}

    def sessions(self):
        """This process's open sessions (opened on first use in a new process)."""
        if self._sessions is None or self._pid != os.getpid():
            from torchtrack.io import open_session

            self._sessions = [open_session(d, allow_outside_meshes=self.allow) for d in self.session_dirs]
            self._pid = os.getpid()
        return self._sessions

    def __call__(self, k: int):
        import numpy as np

        from torchtrack.io import FrameError

        out = []
        for s in self.sessions():
            row = []
            for c in self.camera_names:
                if k >= s.n_frames:
                    row.append("past the end of the session")
                    continue
                try:
                    if s.has_masks:  # a precomputed silhouette replaces background subtraction
                        row.append(torch.from_numpy(s.mask(c, k).astype(np.float32)))
                    else:
                        row.append(torch.from_numpy(s.frame(c, k, colour=self.colour)))
                except FrameError as exc:
                    row.append(f"unusable frame ({exc})")
            out.append(row)
        return out


_WARNED: list[bool] = []


def _warn_once(exc: BaseException) -> None:
    """One warning per process that the worker failed: the run goes on, slower, with the same results."""
    if not _WARNED:
        _WARNED.append(True)
        import warnings

        warnings.warn(f"the evidence worker process failed ({type(exc).__name__}: {exc}); the frames' evidence "
                      "is extracted in the tracking thread instead (same results, slower)", RuntimeWarning,
                      stacklevel=3)


# the worker's loader and extraction inputs, set by its initializer
_STATE: dict[int, tuple] = {}
_TOKENS = itertools.count()


@contextlib.contextmanager
def _without_main():
    """Start processes as if ``__main__`` were empty: a worker needs nothing of the caller's script,
    and a fork server's child would otherwise import it again (running a script with no
    ``if __name__ == "__main__"`` guard a second time)."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


def _start_worker(token: int, state: tuple) -> None:
    torch.set_num_threads(1)
    _STATE[token] = state


def _extract_frame(token: int, k: int, jobs: list[tuple], silhouettes: list[tuple]) -> dict:
    """In the worker: frame ``k`` decoded, each ``(key, s, c, box, settings)`` of ``jobs`` extracted,
    and for each ``(key, s, min_area_px)`` of ``silhouettes`` the whole-frame silhouettes of source
    ``s``; ``{key: slim evidence or None where the image is a reason string}`` and ``{key: per camera
    the cropped silhouette or None}``."""
    from torchtrack.evidence import extract_evidence
    from torchtrack.evidence.silhouette import subtract_background

    loader, backgrounds, K, undistort = _STATE[token]
    images = loader(k)
    out = {}
    for key, s, c, box, config in jobs:
        img = images[s][c]
        if isinstance(img, str):
            out[key] = None
            continue
        out[key] = _slim(extract_evidence(img, backgrounds[s][c], K[c], box, config, undistort=undistort[c]))
    for key, s, min_area_px in silhouettes:
        out[key] = [None if isinstance(img, str) else
                    _crop(subtract_background(img, backgrounds[s][c], None, min_area_px=min_area_px)[1])
                    for c, img in enumerate(images[s])]
    return out


# What goes through the pipe is numpy: torch's own pickling of a tensor between processes puts each
# one in a shared-memory segment of its own, which cost more than the extraction.
_TENSOR_FIELDS = ("z", "tangents", "normals_2d", "k_z", "weights", "contour_id", "is_hole")


def _crop(mask: torch.Tensor) -> dict:
    """A boolean image as its bounding box's crop (what goes through the pipe)."""
    rows, cols = mask.any(1).nonzero().flatten(), mask.any(0).nonzero().flatten()
    if rows.numel() == 0:
        return {"shape": tuple(mask.shape), "roi": (0, 0, 0, 0), "crop": mask[:0, :0].numpy().copy()}
    x0, y0, x1, y1 = int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1
    return {"shape": tuple(mask.shape), "roi": (x0, y0, x1, y1), "crop": mask[y0:y1, x0:x1].numpy().copy()}


def _uncrop(d: dict) -> torch.Tensor:
    x0, y0, x1, y1 = d["roi"]
    mask = torch.zeros(d["shape"], dtype=torch.bool)
    mask[y0:y1, x0:x1] = torch.from_numpy(d["crop"])
    return mask


def _slim(e) -> dict:
    """What the tracking loop reads of a :class:`~torchtrack.evidence.CameraEvidence`, as numpy, with the
    silhouette cropped to the processed box (the rest of it is False)."""
    x0, y0, x1, y1 = e.roi
    out = {"shape": tuple(e.silhouette.shape), "roi": e.roi, "crop": e.silhouette[y0:y1, x0:x1].numpy().copy(),
           "dtype": e.diff.dtype}
    out.update({name: getattr(e, name).numpy() for name in _TENSOR_FIELDS})
    return out


def _unslim(d: dict):
    """The :class:`~torchtrack.evidence.CameraEvidence` of :func:`_slim`'s dict; its ``diff`` and
    ``curves`` are left empty (the tracking loop does not read them)."""
    from torchtrack.evidence import CameraEvidence

    return CameraEvidence(silhouette=_uncrop(d), diff=torch.zeros(0, 0, dtype=d["dtype"]), roi=d["roi"],
                          **{name: torch.from_numpy(d[name]) for name in _TENSOR_FIELDS})


class _Part:
    """One key of a frame's future in the worker: ``result()`` is its evidence (or its list of
    silhouettes), or None where the worker had none, is still starting, or failed (the caller then
    computes it itself)."""

    def __init__(self, process: EvidenceProcess, frame: Future, key, convert) -> None:
        self.process, self.frame, self.key, self.convert = process, frame, key, convert

    def result(self):
        if not self.process.usable or (not self.process.warm and not self.frame.done()):
            return None  # not started yet (or given up): waiting would cost more than extracting
        try:
            d = self.frame.result(timeout=WORKER_TIMEOUT_S)[self.key]
        except Exception as exc:  # the worker failed, died or hung: the caller extracts the frame itself
            if not isinstance(exc, (TypeError, KeyError)):
                self.process.usable = False
            _warn_once(exc)
            return None
        if d is None:
            return None
        TAKEN["extractions"] += 1
        return self.convert(d)

    def cancel(self) -> bool:
        return self.frame.cancel()


def _uncrop_all(masks: list) -> list:
    return [None if m is None else _uncrop(m) for m in masks]


class EvidenceProcess:
    """One worker process that decodes frames with ``loader`` and extracts their evidence.

    Args:
        loader: the :class:`FrameLoader` of the tracker's image sources.
        backgrounds: ``backgrounds[s][c]``, the background models.
        K: (C, 3, 3) intrinsics.
        undistort: per camera, the undistortion (picklable) or None.

    Attributes:
        warm: the worker has delivered a frame (from then on its frames are waited for).
        usable: False once the worker failed, died or hung: no more frames go to it.
    """

    def __init__(self, loader: FrameLoader, backgrounds, K, undistort) -> None:
        self.token = next(_TOKENS)
        self.warm, self.usable = False, True
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["torchtrack.lookahead", "torchtrack.evidence", "torchtrack.io"])
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_start_worker,
                                         initargs=(self.token, (loader, backgrounds, K, tuple(undistort))))

    def _delivered(self, frame: Future) -> None:
        if not frame.cancelled() and frame.exception() is None:
            self.warm = True

    def ready(self, timeout: float | None = None) -> bool:
        """Wait until the worker runs (it has started and answered); False when it failed or ``timeout``
        seconds passed."""
        try:
            with _without_main():  # the first submit starts the worker
                fut = self._pool.submit(int, 0)
            fut.result(timeout=timeout)
        except Exception:
            return False
        return True

    def submit(self, k: int, jobs: list[tuple], silhouettes: list[tuple] = ()) -> dict:
        """Start frame ``k``'s ``jobs`` ``(key, source, camera, box, settings)`` and whole-frame
        ``silhouettes`` ``(key, source, min_area_px)``: ``{key: part}``, each with ``cancel()`` and
        ``result()``: the :class:`~torchtrack.evidence.CameraEvidence`, or the list of every camera's
        silhouette (H, W) bool (None without an image), or None (compute it yourself)."""
        if not self.usable:
            return {}
        try:
            with _without_main():  # the first submit starts the worker
                frame = self._pool.submit(_extract_frame, self.token, k, list(jobs), list(silhouettes))
        except Exception as exc:  # a broken pool, or a process that may not start: no look-ahead
            self.usable = False
            _warn_once(exc)
            return {}
        frame.add_done_callback(self._delivered)  # warm once any frame is back, taken in time or not
        parts = {job[0]: _Part(self, frame, job[0], _unslim) for job in jobs}
        for key, *_ in silhouettes:
            parts[key] = _Part(self, frame, key, _uncrop_all)
        return parts

    def close(self) -> None:
        """Stop the worker (a worker given up is terminated, not waited for)."""
        if self.usable:
            self._pool.shutdown(wait=True, cancel_futures=True)
            return
        processes = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            p.terminate()
