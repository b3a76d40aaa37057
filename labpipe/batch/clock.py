"""A reproducible clock for the files a batch writes.

Session files record when they were made: every provenance step has a
``time`` and the root attribute ``created`` is the time of writing (both
from :func:`labpipe.session._now`). Two runs of the same batch on the same
inputs would then write different bytes, and a stage redone after a crash
would differ from the uninterrupted run. Inside a batch stage those times
are instead a *stamp* fixed per session (by default the modification time
of the session's newest input file; see :mod:`labpipe.batch.spec`); the
wall-clock time each stage really ran is in the batch manifest.

labpipe.session offers no hook for its clock, so this module replaces the
``_now`` bound in the modules that write times with a function that
returns the stamp of the *current thread* when one is set and the real
time otherwise. The override is per thread (Dask workers may run several
tasks at once in threads) and is a no-op outside :func:`stamped`.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
import threading
from typing import Callable, Iterator

# Modules that bind ``_now`` at import (``from labpipe.session import _now``):
# the first two are always used by a batch; the others only once imported.
_CLOCK_USERS = ("labpipe.session", "labpipe.io.common")
_CLOCK_USERS_IF_LOADED = ("labpipe.lift.triangulate",)
_local = threading.local()
_install_lock = threading.Lock()


def _stamped_clock(real: Callable[[], str]) -> Callable[[], str]:
    def now() -> str:
        stamp = getattr(_local, "stamp", None)
        return stamp if stamp is not None else real()

    now.__labpipe_batch_clock__ = True  # type: ignore[attr-defined]
    return now


def _install() -> None:
    with _install_lock:
        modules = [importlib.import_module(name) for name in _CLOCK_USERS]
        modules += [sys.modules[name] for name in _CLOCK_USERS_IF_LOADED if name in sys.modules]
        for module in modules:
            current = getattr(module, "_now", None)
            if current is not None and not getattr(current, "__labpipe_batch_clock__", False):
                module._now = _stamped_clock(current)  # type: ignore[attr-defined]


@contextlib.contextmanager
def stamped(stamp: str) -> Iterator[None]:
    """Within the block, files written by this thread carry ``stamp`` as their time."""
    _install()
    previous = getattr(_local, "stamp", None)
    _local.stamp = stamp
    try:
        yield
    finally:
        _local.stamp = previous
