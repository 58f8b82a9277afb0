"""Atomic writes: a failed save leaves the previous file and no temporary behind."""

import numpy as np
import pytest

from dsm_lite._io import atomic_savez, atomic_write


def test_a_failing_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")

    def fail(f):
        f.write(b"half of the new cont")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, fail)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]


def test_atomic_savez_round_trips_and_creates_folders(tmp_path):
    path = atomic_savez(tmp_path / "new" / "a.npz", x=np.arange(5), y=np.eye(2))
    with np.load(path) as data:
        np.testing.assert_array_equal(data["x"], np.arange(5))
        np.testing.assert_array_equal(data["y"], np.eye(2))


def test_locked_keeps_a_second_process_out_until_released(tmp_path):
    import subprocess
    import sys

    from dsm_lite._io import locked
    probe = ("import fcntl, sys; f = open(sys.argv[1], 'a')\n"
             "try:\n    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    sys.exit(3)\n")
    lock = tmp_path / "results.json.lock"                 # beside the file it guards

    def other():
        return subprocess.run([sys.executable, "-c", probe, str(lock)]).returncode

    with locked(tmp_path / "results.json"):
        assert lock.is_file() and other() == 3
    assert other() == 0
