"""Benchmark the spectral core at the paper's scale, against the baselines, in one run.

1. Eigenbasis: ``SpectralBasis.from_mesh`` (spectrum slicing) against the plain
   ``scipy.sparse.linalg.eigsh(L, k, M=M, sigma=-1e-8)`` call, on the mean of a synthetic-face data
   set of about 11,500 vertices (FaceWarehouse's size), k = 500: time, and agreement of the
   eigenvalues, the eigenvectors' M-orthonormality and the spanned subspace.
2. Band splitting: ``basis.split`` on a batch of 200 meshes (one product ``U (Uᵀ (M P))`` for the
   whole batch) against the paper's method, forming the dense ``X = U Uᵀ M`` once and applying it
   mesh by mesh: time per mesh and memory.

Both sides of every ratio are measured in this run, so the ratios stand even on a busy machine;
the absolute times do not. Prints a markdown table.

Usage: ``python benchmarks/bench_spectral.py [--n-vertices 11500] [--k 500] [--n-meshes 200]``
"""

import argparse
import os
import platform
import time
import tracemalloc

import numpy as np
import scipy
import scipy.sparse.linalg as sla

from dsm_lite.datasets import synthetic_faces
from dsm_lite.laplacian import cotan_laplacian, mass_matrix
from dsm_lite.mesh import align
from dsm_lite.spectral import ARPACK_SIGMA, SpectralBasis

from threadpoolctl import threadpool_limits

MB = 1e6


def timed(f, *args, **kwargs):
    t = time.perf_counter()
    out = f(*args, **kwargs)
    return out, time.perf_counter() - t


def subspace_sine(U1, U2, mass):
    """Largest principal angle's sine between span U1 and span U2 (both M-orthonormal)."""
    rest = U2 - U1 @ (U1.T @ (mass[:, None] * U2))
    return float(np.sqrt(max(np.linalg.eigvalsh(rest.T @ (mass[:, None] * rest))[-1], 0.0)))


def clean_prefix(lam, rel=1e-6):
    """Length of the longest prefix not ending inside a cluster of (near-)equal eigenvalues."""
    k = lam.size - 1
    while k > 1 and lam[k] - lam[k - 1] <= rel * lam[k]:
        k -= 1
    return k


def peak_memory(f, *args):
    tracemalloc.start()
    f(*args)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-vertices", type=int, default=11500)
    parser.add_argument("--k", type=int, default=500)
    parser.add_argument("--n-meshes", type=int, default=200)
    parser.add_argument("--dense-meshes", type=int, default=20,
                        help="meshes the dense X is applied to, one by one, for its per-mesh time")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the fast side (median taken)")
    args = parser.parse_args()
    load_start = os.getloadavg()

    ds = synthetic_faces(n_meshes=args.n_meshes, n_vertices=args.n_vertices, seed=0)
    P, _ = align(ds.vertices)
    mean, F = P.mean(axis=0), ds.faces
    deformations = P - mean
    n, k = mean.shape[0], args.k

    # ---- 1. eigenbasis ----------------------------------------------------------------------
    L, M = cotan_laplacian(mean, F), mass_matrix(mean, F)
    runs = []
    for _ in range(args.repeat):
        basis, t = timed(SpectralBasis.from_mesh, mean, F, k)
        runs.append(t)
    # The plain call with the BLAS thread count as it comes and with one BLAS thread (often
    # faster on a busy machine); the faster run is the baseline.
    (lam_ref, U_ref), t_plain_default = timed(sla.eigsh, L, k, M=M, sigma=ARPACK_SIGMA)
    with threadpool_limits(limits=1):
        _, t_plain_single = timed(sla.eigsh, L, k, M=M, sigma=ARPACK_SIGMA)
    t_plain = min(t_plain_default, t_plain_single)
    t_ours = float(np.median(runs))
    lam, U, mass = basis.eigenvalues, basis.eigenvectors, basis.mass
    rel_diff = float(np.max(np.abs(lam[1:] - lam_ref[1:]) / lam_ref[1:]))
    orth = float(np.abs(U.T @ (mass[:, None] * U) - np.eye(k)).max())
    orth_ref = float(np.abs(U_ref.T @ (M @ U_ref) - np.eye(k)).max())
    kk = clean_prefix(lam_ref)
    sine = subspace_sine(U[:, :kk], U_ref[:, :kk], mass)

    # ---- 2. band splitting -----------------------------------------------------------------
    split_runs = [timed(basis.split, deformations)[1] for _ in range(args.repeat)]
    t_split = float(np.median(split_runs)) / args.n_meshes
    split_peak = peak_memory(basis.split, deformations)
    low_all, high_all = basis.split(deformations)
    sum_error = float(np.abs(low_all + high_all - deformations).max() / np.abs(deformations).max())
    del low_all, high_all

    X, t_form = timed(lambda: U @ (U.T * mass[None, :]))
    t0 = time.perf_counter()
    for b in range(args.dense_meshes):
        low_dense = X @ deformations[b]
    t_apply = (time.perf_counter() - t0) / args.dense_meshes
    low, _ = basis.split(deformations[: args.dense_meshes])
    agree = float(np.abs(low[-1] - low_dense).max() / np.abs(low_dense).max())
    x_bytes, u_bytes = X.nbytes, U.nbytes + mass.nbytes
    batch_bytes = deformations.nbytes
    workspace = split_peak - 2 * batch_bytes  # what split allocates besides its two outputs
    del X

    # ---- report -------------------------------------------------------------------------------
    load_end = os.getloadavg()
    print(f"# bench_spectral: synthetic face mean, n = {n} vertices, m = {len(F)} faces, k = {k}, "
          f"batch of {args.n_meshes} meshes\n")
    print(f"machine: {os.cpu_count()} CPUs, load average {load_start[0]:.1f} at start and "
          f"{load_end[0]:.1f} at end; Python {platform.python_version()}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}\n")
    rows = [
        ("eigenbasis time (s)", f"{t_plain:.2f}", f"{t_ours:.2f}", f"{t_plain / t_ours:.1f}× faster"),
        ("largest relative eigenvalue difference, i ≥ 1", "(reference)", f"{rel_diff:.1e}", ""),
        ("λ₀ (should be 0)", f"{lam_ref[0]:.1e}", f"{lam[0]:.1e}", ""),
        ("largest entry of abs(UᵀMU − I)", f"{orth_ref:.1e}", f"{orth:.1e}", ""),
        (f"subspace distance ‖P₁ − P₂‖, first {kk} vectors", "(reference)", f"{sine:.1e}", ""),
        ("form dense X = U Uᵀ M (s, once)", f"{t_form:.2f}", "never formed", ""),
        ("band split, per mesh (ms)", f"{1e3 * t_apply:.2f}", f"{1e3 * t_split:.3f}",
         f"{t_apply / t_split:.0f}× faster"),
        (f"band split, {args.n_meshes} meshes incl. forming X (s)",
         f"{t_form + args.n_meshes * t_apply:.2f}", f"{args.n_meshes * t_split:.2f}",
         f"{(t_form + args.n_meshes * t_apply) / (args.n_meshes * t_split):.0f}× faster"),
        ("low + high − P̂, max relative", "", f"{sum_error:.1e}", ""),
        ("operator memory: X (n² doubles) vs U and diag M (MB)", f"{x_bytes / MB:.0f}",
         f"{u_bytes / MB:.1f}", f"{100 * u_bytes / x_bytes:.1f} %"),
        ("work space of the split besides its outputs (MB)", "–", f"{workspace / MB:.1f}", ""),
        ("memory needed besides inputs and outputs (MB)", f"{x_bytes / MB:.0f}",
         f"{(u_bytes + workspace) / MB:.0f}", f"{100 * (u_bytes + workspace) / x_bytes:.1f} %"),
    ]
    print("| quantity | plain eigsh / dense X | dsm_lite | ratio |")
    print("|---|---:|---:|---:|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    single = f"{t_plain_single:.2f} s"
    print(f"\nplain eigsh: {t_plain_default:.2f} s with the default BLAS threads, {single} with one "
          f"BLAS thread; the faster is the baseline. SpectralBasis.from_mesh runs: "
          f"{', '.join(f'{t:.2f}' for t in runs)} s (median used; they include building L and M, "
          f"the plain call does not). Batch of {args.n_meshes} meshes of {batch_bytes / MB:.0f} MB; "
          f"the dense X applied to {args.dense_meshes} of them one by one; the low bands of the two "
          f"methods agree to {agree:.1e} (relative).")


if __name__ == "__main__":
    main()
