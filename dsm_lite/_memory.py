"""Peak resident memory of a process and its worker processes, for benchmarks and tests (psutil:
Linux, macOS and Windows).

A process's own peak is the high-water mark of its own address space. On Linux that is ``VmHWM``
(psutil reports no peak there), not ``resource.getrusage(...).ru_maxrss``: a process started by
``fork`` and ``exec`` keeps its parent's mark in ``ru_maxrss``, and ``RUSAGE_CHILDREN`` gives the
largest child, not the sum. A process tree's memory is the sum of the resident sets of the process
and its descendants, sampled on a thread.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import psutil


def own_peak_mb() -> float:
    """This process's peak resident memory since it started, in MB (1e6 bytes).

    Returns
    -------
    peak : float
        Linux: ``VmHWM`` of ``/proc/self/status``. Windows: psutil's peak working set
        (``memory_info().peak_wset``). macOS and the BSDs: ``ru_maxrss`` of ``RUSAGE_SELF``, which
        macOS gives in bytes and the BSDs in kilobytes.

    Raises
    ------
    OSError
        On Linux, if ``/proc/self/status`` has no ``VmHWM`` line.
    """
    if psutil.LINUX:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e6
        raise OSError("/proc/self/status has no VmHWM line")
    if psutil.WINDOWS:
        return psutil.Process().memory_info().peak_wset / 1e6
    import resource                          # POSIX only: not importable on Windows

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1e6 if psutil.MACOS else peak * 1024 / 1e6


def _tree_rss(root: int) -> int:
    """Resident bytes of process ``root`` and all its descendants, now; 0 once ``root`` has exited."""
    try:
        process = psutil.Process(root)
        tree = [process, *process.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0
    total = 0
    for member in tree:
        try:
            total += member.memory_info().rss
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue                         # gone between the listing and the read
    return total


class TreeMemory:
    """Sample the summed resident memory of a process and its descendants on a thread.

    Use as a context manager; ``peak_mb`` is the largest sum seen (MB), sampled every ``interval``
    seconds and once more on exit, so a spike shorter than that may be missed. ``pid``: the
    process to watch, this one by default, or e.g. a subprocess just started.
    """

    def __init__(self, interval: float = 0.02, pid: int | None = None):
        self.interval, self.peak_mb, self.pid = interval, 0.0, pid or os.getpid()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while True:
            self.peak_mb = max(self.peak_mb, _tree_rss(self.pid) / 1e6)
            if self._stop.wait(self.interval):
                return

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, _tree_rss(self.pid) / 1e6)
