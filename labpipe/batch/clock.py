"""A reproducible clock for the files a batch writes.

Session files record when they were made: every provenance step has a
``time`` and the root attribute ``created`` is the time of writing. Two
runs of the same batch on the same inputs would then write different
bytes, and a stage redone after a crash would differ from the
uninterrupted run. Inside a batch stage those times are instead a *stamp*
fixed per session (by default the modification time of the session's
newest input file; see :mod:`labpipe.batch.spec`), set with
:func:`labpipe.session.provenance_time`; the wall-clock time each stage
really ran is in the batch manifest. The stamp is local to the thread (or
task) that set it, so Dask workers running several tasks in threads do
not see each other's.
"""

from __future__ import annotations

from labpipe.session import provenance_time as stamped

__all__ = ["stamped"]
