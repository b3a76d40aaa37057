"""Batch processing of many recording sessions: resumable, incremental, parallel.

``labpipe batch EXP.toml`` (and :func:`run_batch`) takes every session a
batch file names (globs or a session table) through the chosen stages
(ingest, clean, lift, fit, train, predict, evaluate), skipping what is
already up to date, on local worker processes or a Dask cluster. See
``docs/batch.md``.

Modules: :mod:`~labpipe.batch.spec` (the ``[batch]`` table, discovery),
:mod:`~labpipe.batch.stages` (what each stage reads, writes and calls),
:mod:`~labpipe.batch.tasks` (one session's walk through its stages),
:mod:`~labpipe.batch.manifest` (records, journal and snapshot),
:mod:`~labpipe.batch.executors` (inline, processes, Dask),
:mod:`~labpipe.batch.report` (summary and ``report.md``),
:mod:`~labpipe.batch.run` (the whole run).
"""

from labpipe.batch.run import run_batch
from labpipe.batch.spec import BatchSpec, load_batch

__all__ = ["BatchSpec", "load_batch", "run_batch"]
