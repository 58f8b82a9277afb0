"""Atomic file writes, shared by every module that saves something (meshes, bases, pipelines)."""

import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write(path, write) -> Path:
    """Write a file through ``write(f)`` so that ``path`` never holds a partial file.

    The data goes to a temporary file in the destination's folder, which is then renamed into
    place with ``os.replace`` (atomic on POSIX and Windows); on any error the temporary file is
    removed and the previous contents of ``path``, if any, are untouched.

    Parameters
    ----------
    path : str or os.PathLike
    write : callable
        Called with the open binary file object.

    Returns
    -------
    path : pathlib.Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_savez(path, **arrays) -> Path:
    """``numpy.savez`` through :func:`atomic_write`."""
    return atomic_write(path, lambda f: np.savez(f, **arrays))
