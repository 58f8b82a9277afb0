"""Atomic file writes and checked reads, shared by every module that saves something (meshes, bases,
pipelines)."""

import os
import tempfile
import zipfile
from contextlib import contextmanager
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


@contextmanager
def locked(path):
    """Hold an exclusive lock on ``<path>.lock`` (beside ``path``) while the ``with`` block runs.

    For a read-modify-write of a file that several processes share (the results files of two
    sweep lanes): each reads the file again inside the block, changes its own part and writes it
    with :func:`atomic_write`, so that no process writes over another's new entries. The lock
    (``fcntl.flock``) goes with the process, however it ends.
    """
    import fcntl
    lock = Path(path).with_name(Path(path).name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def atomic_savez(path, **arrays) -> Path:
    """``numpy.savez`` through :func:`atomic_write`."""
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def read_saved(path, keys, what: str, version: int, missing_file: str) -> dict:
    """Read a file written by :func:`atomic_savez` that must hold ``keys``, refusing anything else.

    Parameters
    ----------
    path : str or os.PathLike
    keys : sequence of str
        The arrays the file must hold (``"version"`` among them).
    what : str
        What the file should be, for messages ("a saved SpectralBasis").
    version : int
        The format version this code reads.
    missing_file : str
        The message for a path that is not a file ("no saved basis at").

    Returns
    -------
    arrays : dict of str -> numpy array
        Every array in the file.

    Raises
    ------
    FileNotFoundError
        If ``path`` is not a file.
    ValueError
        If it is not a readable ``.npz``, lacks one of ``keys`` (naming them), or has another
        format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{missing_file} {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        raise ValueError(f"could not read {path} as {what}: {err}") from None
    missing = [key for key in keys if key not in arrays]
    if missing:
        raise ValueError(f"{path} is not {what} (missing {missing})")
    if int(arrays["version"]) != version:
        raise ValueError(f"{path} has format version {int(arrays['version'])}, this dsm_lite reads version {version}")
    return arrays
