"""Silence output that C libraries (OSQP, qpOASES) write straight to file descriptor 1."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def c_stdout_silenced() -> Iterator[None]:
    """Redirect file descriptor 1 to /dev/null for the duration of the block.

    Python's own ``print`` inside the block is silenced too; write results after the block.
    Without a real stdout file descriptor (e.g. under pytest's capture) it does nothing.
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), fd)
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
