"""Peak memory (dsm_lite._memory): a known allocation shows in the process's own peak and in the
sampled memory of a process tree, and a finished process counts as nothing."""

import subprocess
import sys
import time

import psutil

from dsm_lite._memory import TreeMemory, own_peak_mb

ALLOCATED_MB = 100
# Allocates and touches ALLOCATED_MB, frees it, and prints the peak before, during and after.
_OWN = f"""
import numpy as np
from dsm_lite._memory import own_peak_mb
before = own_peak_mb()
block = np.ones({ALLOCATED_MB * 1_000_000 // 8})
during = own_peak_mb()
del block
print(before, during, own_peak_mb())
"""
# Holds ALLOCATED_MB until its parent closes stdin.
_HOLD = f"""
import sys
import numpy as np
block = np.ones({ALLOCATED_MB * 1_000_000 // 8})
print("holding", flush=True)
sys.stdin.read()
"""


def test_own_peak_rises_by_an_allocation_and_stays_after_it_is_freed():
    done = subprocess.run([sys.executable, "-c", _OWN], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    before, during, after = map(float, done.stdout.split())
    assert during - before >= 0.95 * ALLOCATED_MB
    assert after - before >= 0.95 * ALLOCATED_MB    # a high-water mark: freeing does not lower it


def test_tree_memory_counts_a_child_process():
    with TreeMemory(interval=0.01) as tree:
        child = subprocess.Popen([sys.executable, "-c", _HOLD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 text=True)
        assert child.stdout.readline() == "holding\n"
        child_rss = psutil.Process(child.pid).memory_info().rss / 1e6
        own_rss = psutil.Process().memory_info().rss / 1e6
        time.sleep(10 * tree.interval)      # several samples while the child holds its block
        child.communicate("", timeout=60)
    assert child_rss >= 0.95 * ALLOCATED_MB
    assert tree.peak_mb >= 0.95 * (own_rss + child_rss)


def test_a_finished_process_has_no_memory():
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait(timeout=60)
    with TreeMemory(pid=done.pid) as tree:
        pass
    assert tree.peak_mb == 0.0
