"""Library noise off the user's terminal: what Blender's C code and its GPU drivers print
(``EGL_BAD_MATCH`` while the headless render finds a context, ``Saved: '....tmp.png'``,
``Info: Saved copy as ...``) goes to a log file in the output folder instead.

They write to the process's file descriptors 1 and 2, not to Python's ``sys.stdout``, so the
descriptors themselves are pointed at the log for the duration and restored after; Python's own
lines (Sinew's ``[sinew] ...``) still reach the terminal."""

import os
import sys
from contextlib import contextmanager

LOG_NAME = "blender.log"


def _on_descriptor(stream, fd):
    try:
        return stream.fileno() == fd
    except (AttributeError, OSError, ValueError):  # replaced by a test's capture, say
        return False


@contextmanager
def native_output_to(path):
    """Descriptors 1 and 2 append to ``path`` inside the block; an empty log is removed after."""
    streams = {"stdout": 1, "stderr": 2}
    for name in streams:
        getattr(sys, name).flush()
    saved = {fd: os.dup(fd) for fd in streams.values()}
    originals = {name: getattr(sys, name) for name in streams}
    log = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for name, fd in streams.items():
            if _on_descriptor(originals[name], fd):  # Python's prints keep going to the terminal
                setattr(sys, name, os.fdopen(saved[fd], "w", buffering=1, closefd=False))
            os.dup2(log, fd)
        yield path
    finally:
        for name, fd in streams.items():
            getattr(sys, name).flush()
            setattr(sys, name, originals[name])
            os.dup2(saved[fd], fd)
        for fd in [*saved.values(), log]:
            os.close(fd)
        if os.path.getsize(path) == 0:
            os.remove(path)
