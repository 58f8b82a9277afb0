"""Peak resident memory of a process and its worker processes (Linux ``/proc``), for benchmarks and tests.

``resource.getrusage(...).ru_maxrss`` is no use here: a process started by ``fork`` and ``exec``
keeps its parent's high-water mark, and ``RUSAGE_CHILDREN`` gives the largest child, not the sum.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def own_peak_mb() -> float:
    """This process's peak resident memory since it started (``VmHWM``), in MB (1e6 bytes)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024 / 1e6
    raise OSError("/proc/self/status has no VmHWM line")


def _tree_rss(root: int) -> int:
    """Resident bytes of process ``root`` and all its descendants, now."""
    parent, rss = {}, {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            pages = int((entry / "statm").read_text().split()[1])
        except (OSError, ValueError, IndexError):
            continue                        # gone between the listing and the read
        parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        rss[int(entry.name)] = pages * _PAGE
    total, stack = 0, [root]
    children = {}
    for pid, ppid in parent.items():
        children.setdefault(ppid, []).append(pid)
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, ()))
    return total


class TreeMemory:
    """Sample the summed resident memory of a process and its descendants on a thread.

    Use as a context manager; ``peak_mb`` is the largest sum seen (MB), sampled every ``interval``
    seconds, so a spike shorter than that may be missed. ``pid``: the process (this one by
    default); :meth:`watch` switches to another, e.g. a subprocess just started.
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
