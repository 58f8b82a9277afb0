"""Benchmark the spectral core at the paper's scale, against the baselines, in one run.

1. Eigenbasis: ``SpectralBasis.from_mesh`` (spectrum slicing) against the plain
   ``scipy.sparse.linalg.eigsh(L, k, M=M, sigma=-1e-8)`` call, on the mean of a synthetic-face data
   set of about 11,500 vertices (FaceWarehouse's size), k = 500: time, and agreement of the
   eigenvalues, the eigenvectors' M-orthonormality and the spanned subspace. Also the alternative
   measured for issue 8 and not adopted: the same slicing with scipy's ``eigsh`` per slice, given
   the slice's factorisation as ``OPinv``, in place of the hand-written block Lanczos; and the
   peak memory of the arrays each solver allocates.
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
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as sla

import dsm_lite.spectral as spectral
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


def peak_memory(f, *args, **kwargs):
    tracemalloc.start()
    f(*args, **kwargs)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def traced(f, *args, **kwargs):
    """(result, seconds, peak bytes of the Python and numpy allocations during the call)."""
    tracemalloc.start()
    out, t = timed(f, *args, **kwargs)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, t, peak


def eigsh_slices(L, mass, k, area, perimeter, per_slice=50):
    """Spectrum slicing with scipy's eigsh per slice: the alternative measured, not adopted.

    The bracket [0, λ_top] and SuperLU factorisations of ``SpectralBasis``; each slice asks
    ``eigsh(L, m, M, sigma=σ_j, OPinv=(L - σ_j M)⁻¹)`` for the m eigenvalues nearest σ_j (its
    share plus 8 % on each side). The inertia count c_j below σ_j numbers them: the a found below
    σ_j are λ_{c_j - a}, ..., λ_{c_j - 1}, the rest λ_{c_j}, ... Neighbouring slices must share
    indices and agree there (a value one slice missed would shift its numbering), the first must
    start at index 0 and the last must count c_top values below λ_top; they are joined at the
    widest gap of the shared values. Slices run in a thread pool with one BLAS thread each, like
    ``SpectralBasis``'s; 50 eigenvalues per slice was the fastest of 20, 30, 50 and 100 in trials
    on this 2-core machine.

    Returns the (n, k) eigenvectors, M-orthonormal, in ascending order of their eigenvalues.
    """
    M = sp.diags_array(mass, format="csr")
    slicer = spectral._Slicer(L, mass, area, perimeter, spectral._BLOCK, 0)
    lam_top, c_top = slicer._bracket(k)
    n_slices = int(np.ceil(c_top / per_slice))
    calib = c_top / slicer._weyl(lam_top)
    frac = (np.arange(n_slices) + 0.5) / n_slices
    shifts = spectral._weyl_inverse(frac * c_top / calib, area, perimeter)
    m = int(np.ceil((1 + 2 * spectral._OVERLAP) * c_top / n_slices))

    def solve(sigma, lu, j):
        OPinv = sla.LinearOperator(L.shape, matvec=lu.solve, dtype=np.float64)
        v0 = np.random.default_rng([0, j]).standard_normal(mass.size)
        return sla.eigsh(L, m, M=M, sigma=sigma, OPinv=OPinv, v0=v0)

    threads, blas_limit = spectral._slice_threads()
    with blas_limit, ThreadPoolExecutor(max_workers=threads) as pool:
        # Factorisations made in this thread only (SuperLU's memory is tracked per thread).
        factors = [spectral._factorise_near(L, M, s, slicer.scale) for s in shifts]
        runs = [pool.submit(solve, sigma, lu, j) for j, (sigma, lu, _) in enumerate(factors)]
        found = []
        for j, (sigma, _, count) in enumerate(factors):
            w, U = runs[j].result()
            runs[j] = None  # hold each slice's vectors once
            order = np.argsort(w)
            found.append((count - np.count_nonzero(w < sigma), w[order], U[:, order]))
            del w, U
    if found[0][0] != 0:
        raise RuntimeError("the first slice misses the lowest eigenvalues")
    first, w, _ = found[-1]
    if np.count_nonzero(w < lam_top) != c_top - first:
        raise RuntimeError("the last slice does not match the inertia count below λ_top")
    pieces, start = [], 0
    for (a, wa, Ua), (b, wb, _) in zip(found[:-1], found[1:]):
        end = a + wa.size
        if not (a < b < end < b + wb.size
                and np.allclose(wa[b - a:], wb[:end - b], rtol=0, atol=1e-8 * lam_top)):
            raise RuntimeError(f"slices starting at eigenvalues {a} and {b} share no agreeing values")
        # Cut c takes indices < c from the lower slice and >= c from the upper one.
        cuts = np.arange(b, end + 1)
        c = cuts[np.argmax(wb[cuts - b] - wa[cuts - 1 - a])]
        pieces.append(Ua[:, start - a:c - a])
        start = c
    first, _, U = found[-1]
    pieces.append(U[:, start - first:k - first])
    U = np.hstack(pieces)
    lam = np.einsum("ij,ij->j", U, L @ U) / np.einsum("ij,ij->j", U, mass[:, None] * U)
    return U[:, np.argsort(lam)]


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
    area, perimeter = float(M.diagonal().sum()), spectral._boundary_length(mean, F)
    # The plain call runs with the BLAS thread count as it comes and with one BLAS thread (often
    # faster on a busy machine); the faster run is the baseline, the second is also traced for
    # its memory (tracemalloc's cost is per allocation, negligible here). The fast solvers run
    # before, between and after them, so that on a machine whose load changes both sides of the
    # ratio see the same load.
    runs, alt_runs = [], []
    for i in range(max(args.repeat, 2)):
        if i < args.repeat:
            basis, t = timed(SpectralBasis.from_mesh, mean, F, k)
            runs.append(t)
            U_alt, t = timed(eigsh_slices, L, M.diagonal(), k, area, perimeter)
            alt_runs.append(t)
        if i == 0:
            (lam_ref, U_ref), t_plain_default = timed(sla.eigsh, L, k, M=M, sigma=ARPACK_SIGMA)
        elif i == 1:
            with threadpool_limits(limits=1):
                _, t_plain_single, peak_plain = traced(sla.eigsh, L, k, M=M, sigma=ARPACK_SIGMA)
    peak_ours = peak_memory(SpectralBasis.from_mesh, mean, F, k)
    peak_alt = peak_memory(eigsh_slices, L, M.diagonal(), k, area, perimeter)
    t_plain = min(t_plain_default, t_plain_single)
    t_ours, t_alt = float(np.median(runs)), float(np.median(alt_runs))
    lam, U, mass = basis.eigenvalues, basis.eigenvectors, basis.mass
    rel_diff = float(np.max(np.abs(lam[1:] - lam_ref[1:]) / lam_ref[1:]))
    orth = float(np.abs(U.T @ (mass[:, None] * U) - np.eye(k)).max())
    orth_ref = float(np.abs(U_ref.T @ (M @ U_ref) - np.eye(k)).max())
    kk = clean_prefix(lam_ref)
    sine = subspace_sine(U[:, :kk], U_ref[:, :kk], mass)
    lam_alt = np.einsum("ij,ij->j", U_alt, L @ U_alt)
    rel_alt = float(np.max(np.abs(lam_alt[1:] - lam_ref[1:]) / lam_ref[1:]))
    sine_alt = subspace_sine(U_alt[:, :kk], U_ref[:, :kk], mass)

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
        ("peak array memory of the eigensolve (MB)", f"{peak_plain / MB:.0f}", f"{peak_ours / MB:.0f}",
         f"{100 * peak_ours / peak_plain:.0f} %"),
        ("not adopted: slicing with eigsh per slice, time (s)", f"{t_plain:.2f}", f"{t_alt:.2f}",
         f"{t_plain / t_alt:.1f}× faster"),
        ("its eigenvalue difference / subspace distance", "(reference)", f"{rel_alt:.1e} / {sine_alt:.1e}", ""),
        ("its peak array memory (MB)", f"{peak_plain / MB:.0f}", f"{peak_alt / MB:.0f}",
         f"{100 * peak_alt / peak_plain:.0f} %"),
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
          f"the plain call does not); eigsh per slice: {', '.join(f'{t:.2f}' for t in alt_runs)} s. "
          f"Peak memory: what numpy allocates during the call (tracemalloc), not SuperLU's factors; "
          f"the (n, k) eigenvectors alone are {U.nbytes / MB:.0f} MB. Batch of {args.n_meshes} meshes "
          f"of {batch_bytes / MB:.0f} MB; "
          f"the dense X applied to {args.dense_meshes} of them one by one; the low bands of the two "
          f"methods agree to {agree:.1e} (relative).")


if __name__ == "__main__":
    main()
