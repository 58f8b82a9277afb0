"""Benchmark the synthetic face generator: batched generation against one mesh at a time.

``synthetic_faces`` computes each person's identity heights and wrinkle patterns once for all of
their expressions and poses the meshes in vectorised chunks; the baseline calls
``SyntheticFaceModel.generate`` once per mesh (the obvious loop), measured in the same run on the
first meshes and compared per mesh.  Both give the same vertices (checked here).  Also times the
template itself (lattice, mouth slit, biharmonic jaw weights) at several resolutions.

Both sides of every ratio are measured in this run, so the ratios stand even on a busy machine;
the absolute times do not.  Prints a markdown table.

Usage: ``python benchmarks/bench_datasets.py [--loop-meshes 40]``
"""

import argparse
import os
import platform
import time

import numpy as np

from dsm_lite.datasets import sample_factors, synthetic_faces
from dsm_lite.synthetic import SyntheticFaceModel


def best_of(fn, repeat=3):
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--loop-meshes", type=int, default=40, help="meshes the one-at-a-time baseline generates")
    args = parser.parse_args()

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| what | batched | one mesh at a time | ratio |")
    print("|---|---|---|---|")
    for n_vertices, n_meshes in ((3500, 200), (3500, 2000), (11500, 200)):
        model = SyntheticFaceModel(n_vertices)
        factors = sample_factors(n_meshes)
        batched, P = best_of(lambda: model.generate(factors), repeat=1 if n_meshes > 500 else 3)
        k = min(args.loop_meshes, n_meshes)
        loop, Q = best_of(lambda: np.stack([model.generate({name: v[b] for name, v in factors.items()})
                                            for b in range(k)]), repeat=1)
        assert np.allclose(P[:k], Q, atol=1e-10)
        per_mesh = loop / k
        print(f"| {n_meshes} meshes of {n_vertices} vertices | {batched:.2f} s ({1e3 * batched / n_meshes:.2f} ms/mesh) "
              f"| {per_mesh * n_meshes:.2f} s ({1e3 * per_mesh:.2f} ms/mesh, from {k}) | {per_mesh * n_meshes / batched:.1f}x |")
    whole, ds = best_of(lambda: synthetic_faces(200), repeat=3)
    print(f"\n`synthetic_faces(200)` (template, 40 people x 5 expressions, poses): {whole:.2f} s")
    print("\n| template vertices | 200 | 3,500 | 11,500 | 50,000 |\n|---|---|---|---|---|")
    times = [best_of(lambda: SyntheticFaceModel(n), repeat=1)[0] for n in (200, 3500, 11500, 50000)]
    print("| `SyntheticFaceModel(n)` | " + " | ".join(f"{t:.2f} s" for t in times) + " |")


if __name__ == "__main__":
    main()
