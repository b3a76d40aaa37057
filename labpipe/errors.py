"""Errors a user can act on.

Every error raised for bad input names the file (and where it can, the line
or HDF5 dataset), what was expected and what was found, so that the command
line can print it as one line and exit with status 1.
"""

from __future__ import annotations

from pathlib import Path


class LabpipeError(Exception):
    """Base class for errors that the command line reports as one line."""


class InputError(LabpipeError):
    """A file cannot be used: wrong shape, not a number, truncated, foreign.

    Parameters
    ----------
    path
        The file at fault.
    problem
        What was expected and what was found.
    where
        Optional location inside the file, e.g. ``"line 12"`` or
        ``"dataset /keypoints"``.
    """

    def __init__(self, path: str | Path, problem: str, where: str | None = None) -> None:
        self.path = str(path)
        self.where = where
        self.problem = problem
        loc = f"{self.path}:{where}" if where else self.path
        super().__init__(f"{loc}: {problem}")


class SkeletonError(InputError):
    """A skeleton definition is invalid (cycle, unknown parent, bad field)."""


def first_line(exc: BaseException, limit: int = 160) -> str:
    """The first line of an exception's message, cut to ``limit`` characters (its type if it has none).

    Library errors (h5py, numpy, tomllib) can run to many lines; a labpipe
    message keeps one line per problem.
    """
    text = str(exc)
    return text.splitlines()[0][:limit] if text.strip() else type(exc).__name__
