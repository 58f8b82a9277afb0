"""Benchmark training at data-set scale: epochs on one process against two gloo processes, and the feature store.

Part 1, for each resolution (3,500, 11,500 and 26,000 vertices): a folder of synthetic faces is
written and its feature store built once (time and peak memory); then the real command,
``dsm-lite train --data FOLDER``, trains DSM for two epochs of two steps (batch 16) on one process
(torch threads = cores) and with ``--nproc 2`` (two gloo processes, 8 meshes and one thread each).
The second epoch's wall time (from the run's history) and the peak resident memory of the whole
process tree (launcher and workers, sampled every 20 ms) are reported, with the ratio of the two
configurations measured in the same run. With ``--device cuda`` the same runs use the GPU(s)
(``--nproc`` = GPUs, nccl).

Part 2 (``--precompute N``): N faces at 11,500 vertices written as PLY files, their store built in a
fresh process over two workers (time, peak memory of it and its workers), then reused (the files
re-hashed) and refused after one file changed.

Usage: ``python benchmarks/bench_scale.py [--sizes 3500 11500 26000] [--precompute 2000] [--root DIR]``
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

from dsm_lite._memory import TreeMemory
from dsm_lite.datasets import synthetic_faces
from dsm_lite.mesh import save_mesh


def write_faces(folder, n_meshes, n_vertices, n_expressions=4, block=100):
    """Synthetic faces as PLY files, one subfolder per person, generated ``block`` meshes at a time."""
    folder = Path(folder)
    if (folder / "done").is_file():
        return
    shutil.rmtree(folder, ignore_errors=True)
    for start in range(0, n_meshes, block):
        ds = synthetic_faces(n_meshes=min(block, n_meshes - start), n_vertices=n_vertices, seed=1000 + start,
                             n_expressions=n_expressions)
        for i, V in enumerate(ds.vertices):
            save_mesh(folder / f"p{start // n_expressions + ds.identity[i]:05d}" / f"m{start + i:05d}.ply", V, ds.faces)
    (folder / "done").write_text("")


def measured(command, env=None):
    """Run a command; (return code, wall seconds, peak MB of its process tree, output tail)."""
    t = time.perf_counter()
    job = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env={**os.environ, **(env or {})})
    with TreeMemory(pid=job.pid) as tree:
        out, _ = job.communicate()
    return job.returncode, time.perf_counter() - t, tree.peak_mb, out[-2000:]


def dsm_lite(*args):
    return [sys.executable, "-m", "dsm_lite.cli", *map(str, args)]


def train_flags(folder, store, out, device, threads):
    return ["train", "--data", folder, "--features", store, "--out", out, "--split", 1, 0, 0, "--batch-size", 16,
            "--epochs", 2, "--quiet", "--device", device, "--threads", threads, "--noise", "per_mesh"]


def part_training(root, sizes, device, nproc):
    rows = []
    for n in sizes:
        folder, store = root / f"faces{n}", root / f"store{n}"
        write_faces(folder, 32, n)
        if not (store / "manifest.json").is_file():
            shutil.rmtree(store, ignore_errors=True)
            rc, seconds, peak, out = measured(dsm_lite("features", "--data", folder, "--features", store,
                                                       "--split", 1, 0, 0, "--workers", 2, "--chunk", 8, "--quiet"))
            assert rc == 0, out
            print(f"{n} vertices: feature store of 32 meshes in {seconds:.0f} s, peak {peak:.0f} MB", flush=True)
        result = {"n": n}
        for label, procs in (("1 process", 1), (f"{nproc} processes", nproc))[:2 if nproc > 1 else 1]:
            out_dir = root / f"run{n}-{procs}"
            shutil.rmtree(out_dir, ignore_errors=True)
            threads = os.cpu_count() if procs == 1 and device == "cpu" else 1
            extra = ["--nproc", procs] if procs > 1 else []
            rc, seconds, peak, out = measured(dsm_lite(*train_flags(folder, store, out_dir, device, threads), *extra))
            assert rc == 0, out
            history = torch.load(out_dir / "last.pt", weights_only=True)["history"]
            result[label] = {"epoch_s": history[1]["seconds"], "peak_mb": peak, "wall_s": seconds}
            print(f"{n} vertices, {label}: epoch {history[1]['seconds']:.2f} s (2 steps of 16), "
                  f"peak {peak:.0f} MB, command {seconds:.0f} s", flush=True)
        rows.append(result)
    return rows


_BUILD = """
import sys, time
from dsm_lite._memory import TreeMemory, own_peak_mb
from dsm_lite.store import build_store, open_store, StoreMismatch
if __name__ == "__main__":
    t = time.perf_counter()
    with TreeMemory() as tree:
        build_store(sys.argv[1], sys.argv[2], workers=2, chunk=64, progress=False)
    built = time.perf_counter() - t
    t = time.perf_counter()
    open_store(sys.argv[1], sys.argv[2], workers=2, progress=False)
    print(built, tree.peak_mb, own_peak_mb(), time.perf_counter() - t)
"""


def part_precompute(root, n_meshes):
    folder, store = root / f"faces11500x{n_meshes}", root / f"store11500x{n_meshes}"
    t = time.perf_counter()
    write_faces(folder, n_meshes, 11500)
    print(f"{n_meshes} faces at 11,500 vertices written in {time.perf_counter() - t:.0f} s "
          f"({sum(p.stat().st_size for p in folder.glob('**/*.ply')) / 1e9:.2f} GB)", flush=True)
    shutil.rmtree(store, ignore_errors=True)
    script = root / "build_store.py"
    script.write_text(_BUILD)
    done = subprocess.run([sys.executable, script, store, folder], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    built, tree_peak, main_peak, reuse = map(float, done.stdout.split())
    size = sum(p.stat().st_size for p in store.iterdir()) / 1e9
    victim = sorted(folder.glob("**/*.ply"))[n_meshes // 2]
    original = victim.read_bytes()
    changed = bytearray(original)
    changed[-8] ^= 1
    victim.write_bytes(bytes(changed))
    from dsm_lite.store import StoreMismatch, open_store
    try:
        open_store(store, folder, workers=2, progress=False)
        refused = "NOT refused"
    except StoreMismatch as err:
        refused = str(err).split(";")[0]
    finally:
        victim.write_bytes(original)
    print(f"store of {n_meshes} meshes at 11,500 vertices: built in {built:.0f} s, peak {tree_peak:.0f} MB "
          f"(main process {main_peak:.0f} MB), {size:.2f} GB on disk; reused (files re-hashed) in {reuse:.1f} s; "
          f"one byte changed: {refused}", flush=True)
    return {"n_meshes": n_meshes, "build_s": built, "peak_mb": tree_peak, "main_peak_mb": main_peak,
            "disk_gb": size, "reuse_s": reuse, "refused": refused}


def machine(device):
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    text = f"{os.cpu_count()} cores ({cpu}), torch {torch.__version__}"
    if device == "cuda":
        text += ", " + ", ".join(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))
    return text + f", load average {os.getloadavg()[0]:.1f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[3500, 11500, 26000])
    parser.add_argument("--precompute", type=int, default=2000, help="meshes of part 2 (0: skip it)")
    parser.add_argument("--root", default="runs/bench_scale", help="folder of the data, stores and runs")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = parser.parse_args()
    root = Path(args.root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    nproc = torch.cuda.device_count() if args.device == "cuda" else 2
    print(f"machine: {machine(args.device)}", flush=True)
    rows = part_training(root, args.sizes, args.device, nproc) if args.sizes else []
    if rows and nproc > 1:
        print(f"\n| vertices | 1 process: epoch (s) | peak (MB) | {nproc} processes: epoch (s) | peak (MB) | "
              f"{nproc} processes vs 1 |\n|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            one, many = r["1 process"], r[f"{nproc} processes"]
            print(f"| {r['n']:,} | {one['epoch_s']:.2f} | {one['peak_mb']:,.0f} | {many['epoch_s']:.2f} | "
                  f"{many['peak_mb']:,.0f} | {one['epoch_s'] / many['epoch_s']:.2f}× |")
    result = {"machine": machine(args.device), "device": args.device, "training": rows}
    if args.precompute:
        result["precompute"] = part_precompute(root, args.precompute)
    (root / f"results-{args.device}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"machine after: {machine(args.device)}")


if __name__ == "__main__":
    main()
