"""The one exception type for errors a user can cause (bad files, bad settings).

The CLI prints it as a single line and exits non-zero; ``--debug`` shows the traceback.
Programming errors (bugs) are left as ordinary exceptions.
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path


class SiamdepthError(Exception):
    """A problem with the user's input, named in one line: ``<file>: <problem>``."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class SiamdepthWarning(UserWarning):
    """Something the user should know that does not stop the run (e.g. a calibration rescaled to the video)."""


def warn(message: str, path: str | Path | None = None) -> None:
    """Emit a ``SiamdepthWarning`` reading ``<path>: <message>`` (Python's warnings machinery)."""
    warnings.warn(SiamdepthWarning(f"{path}: {message}" if path is not None else message), stacklevel=2)


def install_warning_format() -> None:
    """Print ``SiamdepthWarning`` as one line ``warning: <file>: <problem>`` on stderr, without the source line
    Python's default adds (other warnings unchanged); idempotent. The CLI calls it, and so does a Ray worker."""
    if getattr(warnings.showwarning, "_siamdepth", False):
        return
    default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, SiamdepthWarning):
            print(f"warning: {message}", file=sys.stderr, flush=True)
        else:
            default(message, category, filename, lineno, file, line)

    show._siamdepth = True
    warnings.showwarning = show
