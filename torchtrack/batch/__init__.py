"""``torchtrack batch``: track every session of an archive, resumably.

Every folder under ``ARCHIVE`` that holds a ``session.toml`` is a session (nested folders
are fine; a session's own sub-folders are not searched, nor hidden folders or the
``*.partial`` folders a session writer leaves while it works). The results of
``ARCHIVE/a/b`` go to ``ROOT/a/b``; ``ROOT/summary.csv`` gets one row per session.

Sessions that share a subject model (its digest), a camera rig (frame sizes included), a
model root pose, a frame rate and a frame count are tracked together, in the filter's
batch dimension, in groups of at most ``--batch-size``. Groups are formed from the sorted
session list alone, never from ``--workers``, so the results do not depend on how many
workers ran them. Groups run in the calling process (``--workers 1``), in local worker
processes (``--workers N``) or as Ray tasks (``--ray ADDRESS`` or ``--ray local``).

Resuming: a session whose result folder holds ``run.json`` (written last, atomically) is
finished and is not tracked again; any other session is (re)tracked from scratch, its
stale temporary files, TensorBoard logs and ``eval.json`` removed first. Every summary row
is built from the files of the result folder (``run.json``, then ``eval.json``), so a row
reads the same whether the session was tracked by this run or by an earlier, interrupted
one. Finished results made with another config, dtype or frame range are an error, not
silently mixed in.

Statuses in ``summary.csv``:

* ``done``: results are complete (tracked by this run or an earlier one);
* ``invalid``: the session fails validation (:func:`torchtrack.io.open_session`) or the
  frame range does not fit it; nothing was tracked;
* ``failed``: tracking raised (alone, after its group failed); no results were kept.

A session that is not ``done`` is tried again by the next run over the same ``ROOT``.

The package's modules: ``plan.py`` (finding, checking and grouping the sessions), ``work.py``
(one group's work and the places it runs), ``summary.py`` (``summary.csv``) and ``run.py``
(:func:`run_batch` and the command).
"""

from torchtrack.batch.plan import BatchOptions, find_sessions
from torchtrack.batch.run import add_arguments, run_batch, run_from_args
from torchtrack.batch.summary import SUMMARY_COLUMNS, format_summary
from torchtrack.batch.work import track_group

__all__ = [
    "SUMMARY_COLUMNS",
    "BatchOptions",
    "add_arguments",
    "find_sessions",
    "format_summary",
    "run_batch",
    "run_from_args",
    "track_group",
]
