"""Laplacian eigenbases and frequency-band splitting of meshes that share connectivity.

:class:`SpectralBasis` holds the ``k`` smallest eigenpairs of the generalised problem
``L u = λ M u`` (``L`` the positive semi-definite cotangent Laplacian, ``M`` the diagonal mass
matrix, see :mod:`dsm_lite.laplacian`), normalised so that ``UᵀMU = I``. It splits deformations
into frequency bands with the projector ``X = U Uᵀ M``, applied as ``U (Uᵀ (M P))`` so that no
dense ``(n, n)`` matrix is ever formed.

The eigenpairs come from *spectrum slicing*: the interval ``[0, λ_top]`` holding the ``k``
wanted eigenvalues is cut into slices, each solved by a block shift-invert Lanczos run around its
centre, and Sylvester's law of inertia (the number of negative pivots of an ``LDLᵀ``
factorisation of ``L - σM``) counts exactly how many eigenvalues lie below every shift, so that no
eigenvalue is lost or found twice where slices meet.
"""

import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as sla

from dsm_lite._checks import check_int
from dsm_lite._io import atomic_savez, read_saved
from dsm_lite.laplacian import cotan_laplacian, vertex_areas
from dsm_lite.mesh import (as_real_array, check_consistent_winding, check_finite, check_same_faces, edge_face_counts,
                           validate_mesh, vertex_normals)

from threadpoolctl import threadpool_limits

__all__ = ["SpectralBasis", "eigenpairs", "count_eigenvalues_below", "default_k", "DEFAULT_SPLIT_FRACTION"]

#: Meshes with at most this many vertices are solved densely by ``solver="auto"``.
DENSE_MAX_VERTICES = 1500
#: Shift used by the plain ARPACK reference solve, ``eigsh(L, k, M, sigma=ARPACK_SIGMA)``.
ARPACK_SIGMA = -1e-8

# Spectrum-slicing parameters, tuned on the 11,500-vertex benchmark mesh with k = 500
# (benchmarks/bench_spectral.py; 2 cores).
_SLICE_EIGENPAIRS = 100   # eigenpairs per slice: fewer means more factorisations, more means
                          # a longer Lanczos basis whose orthogonalisation grows quadratically
_BLOCK = 4                # block size: a slice resolves this multiplicity at once; a 5-fold
                          # eigenvalue (icosphere) is still found, from rounding, and the inertia
                          # counts check it, but a much higher one can exhaust a slice's cap and
                          # fall back to ARPACK (eigenpairs' min_block raises the block). Larger
                          # blocks need longer bases: the benchmark's slices sum to 1,536 /
                          # 1,758 / 1,936 vectors for b = 4 / 6 / 8
_OVERLAP = 0.03           # each slice also converges this fraction of its neighbours' intervals
_TOL = 1e-9               # relative residual of the shift-inverted Ritz pairs
_START_PER_EIGENPAIR = 2.0  # a slice's first convergence check: this many vectors per eigenvalue
                            # expected in its window (converged slices use 2.3-2.8)
_STEP_PER_MISSING = 2.0   # then it grows by this many vectors per unconverged Ritz pair
_CAP_PER_EIGENPAIR = 3    # a slice's Lanczos basis holds at most this many vectors per eigenvalue
_CAP_BLOCKS = 16          # between its neighbouring shifts, plus this many blocks (see _Slicer)
_CHUNK_COLUMNS = 256      # meshes × channels per product in project/split/bands: bounds the
                          # work space to two (n, 256) arrays while keeping the products BLAS-3
_FILE_VERSION = 1


# --------------------------------------------------------------------------------------------
# inertia and shift-invert factorisations


class _SingularShift(ArithmeticError):
    """L - σM is singular to working precision: σ sits on an eigenvalue."""


def _factorise(L, M, sigma):
    """Sparse ``LDLᵀ``-like factorisation of ``L - σM`` and its number of negative pivots.

    SuperLU with a symmetric fill-reducing ordering (minimum degree on ``A + Aᵀ``), a diagonal
    pivot threshold of 0 and symmetric mode never pivots rows, so that ``P A Pᵀ = L_f U_f`` with
    ``L_f`` unit lower triangular; for symmetric ``A`` uniqueness of the LU factorisation gives
    ``U_f = D L_fᵀ`` with ``D = diag(U_f)``, and Sylvester's law of inertia makes the number of
    negative entries of ``D`` the number of negative eigenvalues of ``A``.
    """
    A = sp.csc_matrix(L - sigma * M)
    try:
        lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options={"SymmetricMode": True, "Equil": False})
    except RuntimeError as err:  # SuperLU reports an exactly zero pivot this way
        raise _SingularShift(str(err)) from None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise RuntimeError("SuperLU pivoted rows; the inertia of its factorisation is undefined")
    pivots = lu.U.diagonal()
    if not np.all(np.isfinite(pivots)) or np.any(pivots == 0):
        raise _SingularShift(f"zero or non-finite pivot at shift {sigma}")
    return lu, int(np.count_nonzero(pivots < 0))


def _factorise_near(L, M, sigma, scale):
    """:func:`_factorise`, nudging ``sigma`` off an eigenvalue it happens to hit."""
    for attempt in range(5):
        try:
            return sigma, *_factorise(L, M, sigma)
        except _SingularShift:
            sigma = sigma + scale * 1e-7 * (attempt + 1)
    raise RuntimeError(f"could not factorise L - σM near σ = {sigma}")


def count_eigenvalues_below(L, M, sigma):
    """Number of eigenvalues of ``L u = λ M u`` below ``sigma``, by Sylvester's law of inertia.

    Parameters
    ----------
    L : (n, n) scipy.sparse matrix
        Symmetric.
    M : (n, n) scipy.sparse matrix
        Symmetric positive definite.
    sigma : float
        The shift; it must not be an eigenvalue.

    Returns
    -------
    count : int
        :math:`\\#\\{i : \\lambda_i < \\sigma\\}`.

    Notes
    -----
    With :math:`L - \\sigma M = P^\\top L_f D L_f^\\top P` (a sparse factorisation without
    pivoting, computed by SuperLU), Sylvester's law of inertia gives
    :math:`\\#\\{\\lambda_i < \\sigma\\} = \\#\\{D_{jj} < 0\\}`, because :math:`M` is positive
    definite and so :math:`L - \\sigma M` has as many negative eigenvalues as there are generalised
    eigenvalues below :math:`\\sigma`.

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    L, M = sp.csr_matrix(L), sp.csr_matrix(M)
    if L.shape != M.shape or L.shape[0] != L.shape[1]:
        raise ValueError(f"L and M must be square of one shape, got {L.shape} and {M.shape}")
    try:
        return _factorise(L, M, float(sigma))[1]
    except _SingularShift:
        raise ValueError(f"sigma = {sigma} is an eigenvalue (L - sigma M is singular)") from None


# --------------------------------------------------------------------------------------------
# block shift-invert Lanczos on one slice


class _LanczosSlice:
    """Block Lanczos with full reorthogonalisation on ``S = (Ã - σI)^{-1}``.

    ``Ã = D^{-1/2} L D^{-1/2}`` with ``D = diag(M)`` (see :class:`_Slicer`), so that ``S`` is
    symmetric; ``lu`` factorises ``Ã - σI``. The eigenvalues ``θ = 1 / (λ - σ)`` of ``S`` are
    largest in magnitude for the ``λ`` nearest ``σ`` (on both sides), and its eigenvectors are
    ``y = D^{1/2} u``.  The basis grows block by block until every Ritz value in the slice's
    window has converged, or until it holds ``max_dim`` vectors (a multiple of the block size):
    then :meth:`converge` raises ``RuntimeError``.
    """

    def __init__(self, lu, n, sigma, block, rng, lo, hi, max_dim):
        self.lu, self.sigma, self.b = lu, sigma, block
        self.lo, self.hi = lo, hi
        self.max_dim = max(block, min(max_dim, n - block) // block * block)
        self.Q = np.empty((n, block), order="F")
        self.Q[:] = np.linalg.qr(rng.standard_normal((n, block)))[0]
        self.T = np.zeros((0, 0))
        self.dim = 0
        self.rng = rng

    def _grow(self, dim):
        # Amortised doubling keeps the basis in one Fortran-ordered array (contiguous columns).
        if self.Q.shape[1] < dim + self.b:
            cap = min(max(2 * self.Q.shape[1], dim + self.b), self.max_dim + self.b)
            Q = np.empty((self.Q.shape[0], cap), order="F")
            Q[:, :self.Q.shape[1]] = self.Q
            T = np.zeros((cap, cap))
            T[:self.T.shape[0], :self.T.shape[1]] = self.T
            self.Q, self.T = Q, T

    def extend(self, dim):
        """Grow the basis to ``dim`` columns (a multiple of the block size); False at the cap."""
        dim = min(dim, self.max_dim)
        b = self.b
        self._grow(dim)
        while self.dim < dim:
            j = self.dim
            cur = slice(j, j + b)
            Qj = self.Q[:, cur]
            W = self.lu.solve(Qj)
            size = np.linalg.norm(W, axis=0).max()
            A = Qj.T @ W
            W -= Qj @ A
            if j:
                W -= self.Q[:, j - b:j] @ self.T[j - b:j, cur]
            # One full reorthogonalisation pass after the three-term recurrence ("twice is
            # enough") keeps the basis orthonormal to working precision. It streams the whole
            # basis twice per block and is the largest cost besides the solves; written as
            # products with the (j, n) C-ordered transpose of the basis, OpenBLAS runs it
            # 25-30 % faster than as basis @ (basis.T @ W).
            basis = self.Q[:, :j + b]
            W -= ((W.T @ basis) @ basis.T).T
            Qn, R = np.linalg.qr(W)
            self.Q[:, j + b:j + 2 * b] = self._deflate(Qn, R, basis, size)
            self.T[cur, cur] = 0.5 * (A + A.T)
            self.T[j + b:j + 2 * b, cur] = R
            self.T[cur, j + b:j + 2 * b] = R.T
            self.dim = j + b
        return self.dim < self.max_dim

    def _deflate(self, Qn, R, basis, size):
        """Replace directions lost to an invariant subspace by fresh random ones.

        A column of ``R`` that is tiny next to ``size`` (the largest ``‖S q‖`` of the block)
        means the Krylov space has (numerically) stopped growing in that direction.
        """
        lost = np.abs(np.diag(R)) <= 1e-10 * size
        if lost.any():
            X = self.rng.standard_normal((Qn.shape[0], int(lost.sum())))
            keep = np.hstack([basis, Qn[:, ~lost]])
            for _ in range(2):
                X -= keep @ (keep.T @ X)
            Qn = Qn.copy()
            Qn[:, lost] = np.linalg.qr(X)[0]
            R[lost, :] = 0.0
        return Qn

    def _ritz(self):
        d, b = self.dim, self.b
        theta, Z = la.eigh(self.T[:d, :d], driver="evd")
        residual = np.linalg.norm(self.T[d:d + b, d - b:d] @ Z[d - b:, :], axis=0)
        with np.errstate(divide="ignore"):
            lam = self.sigma + 1.0 / theta
        inside = np.flatnonzero((lam >= self.lo) & (lam <= self.hi) & (theta != 0))
        inside = inside[np.argsort(lam[inside])]
        return lam[inside], residual[inside] / np.abs(theta[inside]), Z[:, inside]

    def converge(self, dim):
        """Grow the basis from ``dim`` columns on until every Ritz pair in the window converged.

        Sets ``values`` (the Ritz values λ in the window, ascending); :meth:`vectors` forms
        their Ritz vectors. After each check the basis grows by ``_STEP_PER_MISSING`` vectors per
        Ritz pair in the window that has not converged yet (at least two blocks): late in a run
        about every second new vector converges one more pair, so this lands near the smallest
        sufficient basis with few checks (each costs a dense eigensolve of the projected matrix).
        """
        b = self.b
        while True:
            more = self.extend(dim)
            lam, rel, Z = self._ritz()
            missing = int(np.count_nonzero(rel > _TOL))
            if not missing:
                self.values, self._Z = lam, Z
                return
            if not more:
                raise RuntimeError(f"the Lanczos basis of the slice at shift {self.sigma:.6g} reached "
                                   f"its cap of {self.dim} vectors without converging")
            dim = self.dim + max(2 * b, int(np.ceil(_STEP_PER_MISSING * missing / b)) * b)

    def vectors(self, which, out):
        """Write the Ritz vectors ``y`` of ``values[which]`` (indices) into ``out``, (n, which.size)."""
        np.matmul(self.Q[:, :self.dim], self._Z[:, which], out=out)


# --------------------------------------------------------------------------------------------
# solvers


def _slice_threads():
    """Slices solved at once: one per CPU, each with single-threaded BLAS.

    The slicing solver makes many small BLAS calls (blocks of a few vectors); multithreaded
    BLAS spends more time synchronising its threads on those than it saves, badly so when
    another process holds a core. One BLAS thread per slice and one slice per core scales
    instead; threadpoolctl sets the BLAS thread count.
    """
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, cpus or 1), threadpool_limits(limits=1)


def _weyl_count(lam, area, perimeter):
    """Weyl's law for the free (Neumann) problem: N(λ) ≈ (A λ + ℓ √λ) / 4π."""
    lam = np.maximum(lam, 0.0)
    return (area * lam + perimeter * np.sqrt(lam)) / (4 * np.pi)


def _weyl_inverse(count, area, perimeter):
    root = (-perimeter + np.sqrt(perimeter ** 2 + 16 * np.pi * area * count)) / (2 * area)
    return root ** 2


def _boundary_length(V, F):
    edges, counts = edge_face_counts(F)
    once = edges[counts == 1]
    return float(np.linalg.norm(V[once[:, 0]] - V[once[:, 1]], axis=1).sum())


def _slicing(L, mass, k, *, area, perimeter, min_block, seed):
    """The k smallest eigenvectors by spectrum slicing, M-orthonormal, in ascending order.

    Raises RuntimeError when the inertia counts cannot be matched.
    """
    threads, blas_limit = _slice_threads()
    with blas_limit:
        return _Slicer(L, mass, area, perimeter, max(_BLOCK, min_block), seed).run(k, threads)


class _Slicer:
    """Spectrum slicing of ``L u = λ M u`` over ``[0, λ_top]``; see the module docstring."""

    def __init__(self, L, mass, area, perimeter, block, seed):
        # Slices work on the congruent standard problem Ã y = λ y, Ã = D^{-1/2} L D^{-1/2},
        # y = D^{1/2} u (D = diag(M)): it has the same eigenvalues and inertias, and its
        # shift-invert operator needs no scaling around each solve.
        self.sqrt_mass = np.sqrt(mass)
        scale = sp.diags_array(1.0 / self.sqrt_mass, format="csr")
        self.L, self.M = sp.csr_matrix(scale @ L @ scale), sp.eye_array(mass.size, format="csr")
        self.area, self.perimeter = area, perimeter
        self.block, self.seed = block, seed

    def _weyl(self, lam):
        return _weyl_count(lam, self.area, self.perimeter)

    def _bracket(self, k):
        """λ_top with at least k (and not many more) eigenvalues below it, and their count.

        Weyl's law gives a first guess; inertia counts correct it, assuming the count grows
        linearly in λ.
        """
        want = k + max(2, int(0.02 * k))
        lam_top = self.scale = _weyl_inverse(want, self.area, self.perimeter)
        for attempt in range(6):
            lam_top, _, count = _factorise_near(self.L, self.M, lam_top, self.scale)
            if count < k:
                lam_top *= max(1.1, 1.05 * want / max(count, 1))
            elif count > 1.3 * want + 10 and attempt < 5:
                lam_top *= want / count
            else:
                return lam_top, count
        raise RuntimeError(f"could not bracket the {k} smallest eigenvalues (counted {count})")

    def _plan(self, lam_top, c_top):
        """Shifts at equal predicted counts, and each slice's window [lo, hi].

        A window reaches a little past the midpoints to the neighbouring shifts, so that
        neighbouring windows overlap; the ends need no overlap (nothing lies below 0, nothing is
        wanted above λ_top).
        """
        n_slices = max(1, int(np.ceil(c_top / _SLICE_EIGENPAIRS)))
        self.calib = c_top / self._weyl(lam_top)
        frac = (np.arange(n_slices) + 0.5) / n_slices
        shifts = _weyl_inverse(frac * c_top / self.calib, self.area, self.perimeter)
        gaps = np.diff(np.concatenate([[0.0], shifts, [lam_top]]))
        lo = shifts - (1 + _OVERLAP) * gaps[:-1] / 2
        hi = shifts + (1 + _OVERLAP) * gaps[1:] / 2
        lo[0] = -_OVERLAP * shifts[0]
        hi[-1] = lam_top + _OVERLAP * gaps[-1]
        return shifts, lo, hi

    def _factor(self, j):
        """(σ, factorisation, count below σ) at shift j, computed once; the count is kept."""
        if j not in self._factors:
            self._factors[j] = _factorise_near(self.L, self.M, self.shifts[j], self.scale)
            self.counts[j] = self._factors[j][2]
        return self._factors[j]

    def _start_slice(self, j):
        """Slice j, the count below its shift, and its initial basis size.

        The basis is capped by inertia counts: window j lies between the shifts j - 1 and j + 1
        (0 and λ_top at the ends), so it holds at most ``m = count(σ_{j+1}) - count(σ_{j-1})``
        eigenvalues (about twice its share), and the basis may grow to ``3 m`` vectors plus
        16 blocks (the last window's few eigenvalues past λ_top fit in those). Converged slices
        use about 40 % of that; without the cap a slice that misses its tolerance would
        grow towards ``n`` vectors (7 GB at 30,000 vertices) before falling back. The
        factorisation at shift j + 1 is made now for the count and kept for slice j + 1.
        """
        sigma, lu, count = self._factor(j)
        del self._factors[j]
        above = self._factor(j + 1)[2] if j + 1 < self.shifts.size else self.c_top
        below = self.counts[j - 1] if j else 0
        cap = _CAP_PER_EIGENPAIR * (above - below) + _CAP_BLOCKS * self.block
        lo, hi = self.lo[j], self.hi[j]
        S = _LanczosSlice(lu, self.sqrt_mass.size, sigma, self.block,
                          np.random.default_rng([self.seed, j]), lo, hi, cap)
        expected = self.calib * (self._weyl(hi) - self._weyl(max(lo, 0.0)))
        start = _START_PER_EIGENPAIR * max(expected, self.block)
        return S, count, int(np.ceil(start / self.block)) * self.block

    def _counted(self, values, point, count):
        """Whether ``count`` values lie below ``point``, up to values within rounding of it."""
        tol = 1e-9 * self.lam_top
        return np.count_nonzero(values < point - tol) <= count <= np.count_nonzero(values < point + tol)

    def run(self, k, threads):
        self.lam_top, c_top = self._bracket(k)
        self.c_top = c_top
        self.shifts, self.lo, self.hi = self._plan(self.lam_top, c_top)
        self._factors, self.counts = {}, {}
        n_slices = self.shifts.size
        threads = min(threads, n_slices)
        U = np.empty((self.sqrt_mass.size, k), order="F")
        prev, cut, n_done = None, -np.inf, 0
        # Slices converge in a thread pool and are joined in order: the inertia count at each
        # shift checks the interval that slice shares with the previous one, joined at the
        # widest gap of their overlap. On a mismatch both grow their bases and try again.
        # Values join in ascending order, so the first k joined are the k smallest; a slice's
        # Ritz vectors are formed (into U) only for the values it contributes.
        # Factorisations stay in this thread: SuperLU tracks its memory per thread, and a
        # factor freed by a thread other than its creator leaks.
        with ThreadPoolExecutor(max_workers=threads) as pool:
            running = {}

            def submit(j):
                if j < n_slices:
                    S, count, dim = self._start_slice(j)
                    running[j] = (S, count, pool.submit(S.converge, dim))

            for j in range(threads):
                submit(j)
            for j in range(n_slices):
                cur, count, done = running.pop(j)
                submit(j + threads)
                done.result()
                for _ in range(4):
                    mu = -np.inf if prev is None else self._cut(prev, cur, j)
                    theirs = (np.empty(0) if prev is None
                              else prev.values[(prev.values >= cut) & (prev.values < mu)])
                    mine = cur.values[cur.values >= mu]
                    ok = self._counted(np.concatenate([theirs, mine]), cur.sigma, count - n_done)
                    if j == n_slices - 1:
                        ok = ok and self._counted(mine, self.lam_top, c_top - n_done - theirs.size)
                    if ok:
                        break
                    for S in (prev, cur):
                        if S is not None:
                            grow = max(4 * self.block, S.dim // 4 // self.block * self.block)
                            S.converge(S.dim + grow)
                else:
                    raise RuntimeError(f"spectrum slicing could not match the inertia count {count} "
                                       f"below the shift {cur.sigma:.6g}")
                if prev is not None:
                    self._emit(prev, (prev.values >= cut) & (prev.values < mu), U, n_done)
                    n_done += theirs.size
                prev, cut = cur, mu
        self._emit(prev, prev.values >= cut, U, n_done)
        return U

    def _emit(self, S, which, U, start):
        """Write the eigenvectors ``u`` of slice S's values ``which`` into ``U[:, start:]``."""
        which = np.flatnonzero(which)[:max(U.shape[1] - start, 0)]
        if which.size:
            block = U[:, start:start + which.size]
            S.vectors(which, out=block)
            block /= self.sqrt_mass[:, None]

    def _cut(self, prev, cur, j):
        """The middle of the widest gap between the eigenvalues in the overlap of two windows."""
        zone_lo, zone_hi = self.lo[j], self.hi[j - 1]
        zone = np.concatenate([prev.values, cur.values])
        pts = np.concatenate([[zone_lo], np.sort(zone[(zone > zone_lo) & (zone < zone_hi)]), [zone_hi]])
        g = int(np.argmax(np.diff(pts)))
        return 0.5 * (pts[g] + pts[g + 1])


def _dense(L, mass, k):
    s = 1.0 / np.sqrt(mass)
    A = (s[:, None] * L.toarray()) * s[None, :]
    _, Y = la.eigh(A, subset_by_index=(0, k - 1))
    return s[:, None] * Y


def _arpack(L, mass, k, seed):
    M = sp.diags_array(mass, format="csr")
    v0 = np.random.default_rng(seed).standard_normal(mass.size)
    _, U = sla.eigsh(L, k, M=M, sigma=ARPACK_SIGMA, v0=v0)
    return U


_SOLVERS = ("auto", "slicing", "arpack", "dense")


def eigenpairs(L, mass, k, *, solver="auto", area=None, perimeter=0.0, min_block=1, seed=0):
    """The ``k`` smallest eigenpairs of ``L u = λ M u`` for a diagonal ``M``.

    Parameters
    ----------
    L : (n, n) scipy.sparse matrix
        Symmetric positive semi-definite (e.g. :func:`dsm_lite.laplacian.cotan_laplacian`).
    mass : (n,) float64 array
        Positive diagonal of ``M``.
    k : int
        Number of eigenpairs, ``1 <= k < n``.
    solver : {"auto", "slicing", "arpack", "dense"}
        ``"slicing"``: spectrum slicing (module docstring). ``"arpack"``: the plain
        ``scipy.sparse.linalg.eigsh(L, k, M=M, sigma=-1e-8)`` call (with a seeded start vector),
        the reference it is measured against. ``"dense"``: LAPACK on the dense matrix, for small
        meshes. ``"auto"``: dense up to ``DENSE_MAX_VERTICES`` vertices, slicing above.
    area, perimeter : float
        Surface area and boundary length, for the Weyl's-law estimate of ``λ_k`` used by slicing
        (default area: ``mass.sum()``).
    min_block : int
        Smallest Lanczos block size; at least the largest expected eigenvalue multiplicity that
        is not broken by the mesh (the number of connected components, for the zero eigenvalue).
    seed : int
        Seed of the random start vectors (results are deterministic per seed).

    Returns
    -------
    eigenvalues : (k,) float64 array
        Ascending Rayleigh quotients :math:`u_i^\\top L u_i`.
    eigenvectors : (n, k) float64 array
        :math:`U^\\top M U = I`; each column's entry of largest magnitude is positive.

    Notes
    -----
    Slicing falls back to ARPACK, with a ``RuntimeWarning``, in the unlikely cases that its
    inertia counts cannot be matched or that a slice's Lanczos basis reaches its cap without
    converging (three vectors per eigenvalue between the neighbouring shifts, plus 16 blocks:
    at most a few hundred vectors, where an uncapped basis would grow towards ``n``).

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    mass = np.asarray(mass, dtype=np.float64)
    n = mass.size
    if mass.ndim != 1 or not np.all(np.isfinite(mass)) or not np.all(mass > 0):
        raise ValueError(f"mass must be a positive finite (n,) array, got shape {mass.shape}")
    if not sp.issparse(L) or L.shape != (n, n):
        raise ValueError(f"L must be a sparse ({n}, {n}) matrix, got {type(L).__name__} "
                         f"of shape {getattr(L, 'shape', None)}")
    k = check_int(k, f"k (below the vertex count n = {n})", 1, n - 1)
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {_SOLVERS}, got {solver!r}")
    if solver == "auto":
        solver = "dense" if n <= DENSE_MAX_VERTICES else "slicing"
    L = sp.csr_matrix(L)
    if solver == "dense":
        U = _dense(L, mass, k)
    elif solver == "arpack":
        U = _arpack(L, mass, k, seed)
    else:
        try:
            U = _slicing(L, mass, k, area=float(mass.sum()) if area is None else area,
                         perimeter=perimeter, min_block=min_block, seed=seed)
        except RuntimeError as err:
            warnings.warn(f"{err}; falling back to ARPACK", RuntimeWarning, stacklevel=2)
            U = _arpack(L, mass, k, seed)
    # Rayleigh quotients against the exact L (the solves are only accurate to ~1e-10), then
    # one M-normalisation and a deterministic sign per vector, in place (U is (n, k): every
    # copy costs tens of milliseconds at the benchmark's size).
    norm2 = np.einsum("ij,i,ij->j", U, mass, U)
    lam = np.einsum("ij,ij->j", U, L @ U) / norm2
    order = np.argsort(lam, kind="stable")
    if np.any(order != np.arange(k)):  # slicing already returns them in order
        lam, norm2, U = lam[order], norm2[order], U[:, order]
    peak = U[np.argmax(np.abs(U), axis=0), np.arange(k)]
    U *= (np.where(peak < 0, -1.0, 1.0) / np.sqrt(norm2))[None, :]
    return lam, U


# --------------------------------------------------------------------------------------------
# the default split

#: The default low band holds this fraction of a mesh's vertex count in eigenvectors.
DEFAULT_SPLIT_FRACTION = 0.04


def default_k(n_vertices):
    """The default split: how many eigenvectors the low band holds on a mesh of ``n_vertices``.

    Parameters
    ----------
    n_vertices : int
        Vertex count ``n >= 2``.

    Returns
    -------
    k : int
        ``round(0.04 n)`` clipped to ``[1, n - 1]``; 140 for the synthetic faces' 3,500 vertices.

    Notes
    -----
    :math:`k = \\operatorname{round}(f n)` with :math:`f` = ``DEFAULT_SPLIT_FRACTION`` = 0.04.
    A fixed fraction of :math:`n` cuts at a fixed wavelength in edge lengths at every resolution:
    by Weyl's law :math:`\\lambda_k \\approx 4 \\pi k / A`, the eigenvector :math:`u_k` oscillates
    with wavelength :math:`2\\pi / \\sqrt{\\lambda_k} = \\sqrt{\\pi A / k}`, and a triangulation with
    edge length :math:`h` covers :math:`A \\approx n \\tfrac{\\sqrt 3}{2} h^2`, so the cut lies at
    :math:`\\sqrt{\\pi \\sqrt 3 / (2 f)}\\, h \\approx 8.2\\, h` (the boundary term of Weyl's law
    lengthens it on open meshes: notebook 02, section 2, measures it on the synthetic faces). The
    paper's k = 500 on meshes of 11,510 to 26,317 vertices is 2-4 % of n.

    Used in: notebooks/02_band_splitting.ipynb and every later notebook.
    """
    n_vertices = check_int(n_vertices, "n_vertices", 2)
    return int(min(max(round(DEFAULT_SPLIT_FRACTION * int(n_vertices)), 1), n_vertices - 1))


# --------------------------------------------------------------------------------------------
# the basis object


class SpectralBasis:
    """The ``k`` smallest eigenpairs of a mesh's Laplacian, and frequency-band splitting with them.

    Parameters
    ----------
    eigenvalues : (k,) float64 array
        Ascending.
    eigenvectors : (n, k) float64 array
        M-orthonormal columns.
    mass : (n,) float64 array
        Diagonal of the mass matrix ``M``.
    vertices : (n, 3) float64 array
        The mesh the basis was computed on (usually a data set's mean).
    faces : (m, 3) int64 array
        Its connectivity, shared by every mesh the basis is applied to.
    n_components : int
        Connected components of the mesh (the multiplicity of the eigenvalue 0).

    Attributes
    ----------
    eigenvalues, eigenvectors, mass, vertices, faces, n_components
        As above. ``eigenvectors`` is ``U``, ``mass`` the diagonal of ``M``.

    Notes
    -----
    Convention: :math:`L u = \\lambda M u` with :math:`L` positive semi-definite
    (:math:`L_{ij} = -(\\cot\\alpha_{ij} + \\cot\\beta_{ij})/2`), so
    :math:`0 = \\lambda_0 \\le \\lambda_1 \\le \\dots`, and :math:`U^\\top M U = I`. The low-pass
    projector :math:`X = U U^\\top M` satisfies :math:`X^2 = X`; it is applied as
    :math:`U (U^\\top (M P))`, costing :math:`O(nk)` memory and time per mesh.

    Use :meth:`from_mesh` to compute a basis and :meth:`load` to read a saved one.

    Used in: notebooks/01_laplacian_eigenbases.ipynb, notebooks/02_band_splitting.ipynb
    """

    def __init__(self, eigenvalues, eigenvectors, mass, vertices, faces, n_components=1):
        lam = np.asarray(eigenvalues, dtype=np.float64)
        U = np.asarray(eigenvectors, dtype=np.float64)
        mass = np.asarray(mass, dtype=np.float64)
        V, F = validate_mesh(vertices, faces, check_area=False, check_manifold=False)
        n = V.shape[0]
        if V.ndim != 2:
            raise ValueError(f"vertices must have shape (n, 3), got {V.shape}")
        if U.ndim != 2 or U.shape[0] != n or U.shape[1] < 1:
            raise ValueError(f"eigenvectors must have shape ({n}, k) with k >= 1, got {U.shape}")
        if lam.shape != (U.shape[1],):
            raise ValueError(f"eigenvalues must have shape ({U.shape[1]},), got {lam.shape}")
        if mass.shape != (n,) or not np.all(mass > 0):
            raise ValueError(f"mass must be a positive array of shape ({n},), got shape {mass.shape}")
        self.eigenvalues, self.eigenvectors, self.mass = lam, U, mass
        self.vertices, self.faces = V, F
        self.n_components = int(n_components)
        self._winding_checked = False  # band_meshes checks it once, not on every slider move

    # ---- construction --------------------------------------------------------------------

    @classmethod
    def from_mesh(cls, V, F, k, *, mass_kind="voronoi", solver="auto", allow_disconnected=False, seed=0):
        """Compute the ``k`` smallest eigenpairs of ``L u = λ M u`` on a mesh.

        Parameters
        ----------
        V : (n, 3) float64 array
            Vertex positions (for a data set: the mean shape).
        F : (m, 3) int array
            Triangles.
        k : int
            Number of eigenpairs, ``1 <= k < n``.
        mass_kind : {"voronoi", "barycentric"}
            How the vertex areas of ``M`` are computed: the ``kind`` of
            :func:`dsm_lite.laplacian.mass_matrix`. The areas become the attribute ``mass``.
        solver : {"auto", "slicing", "arpack", "dense"}
            See :func:`eigenpairs`; ``"auto"`` is dense for small meshes and spectrum slicing
            otherwise, which agrees with the plain ARPACK call and is faster (the README's
            spectral table, measured by ``benchmarks/bench_spectral.py``).
        allow_disconnected : bool
            A mesh with several connected components has one zero eigenvalue per component, and
            any combination of the per-component constants is an eigenvector: the low band then
            mixes components arbitrarily. Such a mesh raises ``ValueError`` unless this is True,
            in which case a ``UserWarning`` is issued and ``n_components`` records the count.
        seed : int
            Seed of the solver's random start vectors.

        Returns
        -------
        basis : SpectralBasis
            ``k`` eigenpairs of this mesh, with its mass diagonal, vertices and faces.

        Raises
        ------
        ValueError
            For an invalid mesh, ``k`` outside ``[1, n)``, an unknown ``mass_kind`` or ``solver``,
            a vertex in no face, or a disconnected mesh (unless ``allow_disconnected``).

        Notes
        -----
        The eigenvalues are the Rayleigh quotients :math:`\\lambda_i = u_i^\\top L u_i` of the
        returned M-orthonormal eigenvectors, in ascending order.

        Used in: notebooks/01_laplacian_eigenbases.ipynb
        """
        V, F = validate_mesh(V, F)
        if V.ndim != 2:
            raise ValueError(f"vertices must have shape (n, 3) (one mesh), got {V.shape}")
        n = V.shape[0]
        k = check_int(k, f"k (below the vertex count n = {n})", 1, n - 1)
        if mass_kind not in ("voronoi", "barycentric"):
            raise ValueError(f"mass_kind must be 'voronoi' or 'barycentric', got {mass_kind!r}")
        if solver not in _SOLVERS:
            raise ValueError(f"solver must be one of {_SOLVERS}, got {solver!r}")
        unused = np.setdiff1d(np.arange(n), F)
        if unused.size:
            raise ValueError(f"{unused.size} vertices are in no face (first: {unused[:5].tolist()}); "
                             "they have no area, so the mass matrix would be singular")
        n_components, labels = _components(F, n)
        if n_components > 1:
            sizes = np.bincount(labels)
            msg = (f"mesh has {n_components} connected components (vertex counts "
                   f"{sizes[:6].tolist()}{' ...' if n_components > 6 else ''}), so the eigenvalue 0 "
                   f"has multiplicity {n_components} and its eigenvectors mix the components")
            if not allow_disconnected:
                raise ValueError(msg + "; pass allow_disconnected=True to compute it anyway")
            warnings.warn(msg, UserWarning, stacklevel=2)
        L = cotan_laplacian(V, F, validate=False)
        m = vertex_areas(V, F, mass_kind, validate=False)
        lam, U = eigenpairs(L, m, k, solver=solver, area=float(m.sum()),
                            perimeter=_boundary_length(V, F), min_block=n_components + 1, seed=seed)
        return cls(lam, U, m, V, F, n_components)

    # ---- properties ----------------------------------------------------------------------

    @property
    def k(self):
        """Number of eigenpairs."""
        return self.eigenvalues.size

    @property
    def n_vertices(self):
        """Number of mesh vertices ``n``."""
        return self.eigenvectors.shape[0]

    @property
    def mass_matrix(self):
        """``M`` as an ``(n, n)`` diagonal ``scipy.sparse.csr_matrix``."""
        return sp.csr_matrix(sp.diags_array(self.mass, format="csr"))

    def __repr__(self):
        return (f"SpectralBasis(k={self.k}, n_vertices={self.n_vertices}, "
                f"eigenvalues=[{self.eigenvalues[0]:.3g} .. {self.eigenvalues[-1]:.6g}])")

    def truncate(self, k):
        """A basis with the first ``k`` eigenpairs of this one (sharing no arrays with it).

        Parameters
        ----------
        k : int
            ``1 <= k <= self.k``.

        Returns
        -------
        basis : SpectralBasis
        """
        k = check_int(k, "k", 1, self.k)
        return SpectralBasis(self.eigenvalues[:k].copy(), self.eigenvectors[:, :k].copy(),
                             self.mass.copy(), self.vertices.copy(), self.faces.copy(),
                             self.n_components)

    # ---- projection ----------------------------------------------------------------------

    def _checked(self, P, name="P"):
        """``P`` as float64 of shape (..., n, c) with c >= 1, with a message naming what is wrong."""
        P = as_real_array(P, name)
        if P.ndim < 2 or P.shape[-2] != self.n_vertices or P.shape[-1] == 0:
            raise ValueError(f"{name} must have shape (..., {self.n_vertices}, c) with c >= 1 "
                             f"(n = {self.n_vertices} vertices), got {P.shape}")
        return check_finite(P, name)

    def _chunks(self, P):
        """Yield (slice, M P as (n, b·c)) over chunks of the batch axis of ``P`` (B, n, c)."""
        n, c = P.shape[1:]
        step = max(1, _CHUNK_COLUMNS // c)
        for start in range(0, P.shape[0], step):
            chunk = P[start:start + step]
            weighted = np.empty((n, chunk.shape[0], c))
            np.multiply(chunk.transpose(1, 0, 2), self.mass[:, None, None], out=weighted)
            yield slice(start, start + step), weighted.reshape(n, -1)

    def _split_bands(self, P, edges, remainder):
        """Bands by eigenvector index ranges ``edges``, and optionally the remainder."""
        P = self._checked(P)
        flat = P.reshape((-1,) + P.shape[-2:])
        n, c = flat.shape[1:]
        out = [np.empty(flat.shape) for _ in range(len(edges) - 1 + remainder)]
        U = self.eigenvectors
        for rows, weighted in self._chunks(flat):
            C = U.T @ weighted
            for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
                out[j][rows] = (U[:, a:b] @ C[a:b]).reshape(n, -1, c).transpose(1, 0, 2)
            if remainder:
                np.subtract(flat[rows], out[0][rows], out=out[-1][rows])
                for band in out[1:-1]:
                    out[-1][rows] -= band[rows]
        return [band.reshape(P.shape) for band in out]

    def inner(self, A, B=None):
        r"""The mass-weighted inner product of per-vertex signals, one number per signal.

        Parameters
        ----------
        A, B : (..., n, c) float arrays
            Signals of the same shape (``B`` defaults to ``A``: the squared M-norm).

        Returns
        -------
        ip : (...) float64 array
            :math:`\langle A, B\rangle_M = \sum_i m_i\, a_i \cdot b_i`, :math:`m_i` the diagonal of
            :math:`M` (:attr:`mass`).

        Used in: notebooks/05_multifrequency_editing.ipynb, notebooks/07_interpolation_and_conditioning.ipynb
        """
        A = self._checked(A, "A")
        B = A if B is None else self._checked(B, "B")
        if A.shape != B.shape:
            raise ValueError(f"A and B must have one shape, got {A.shape} and {B.shape}")
        return self._inner(A, B)

    def _inner(self, A, B):
        return np.einsum("...nc,n,...nc->...", A, self.mass, B)

    def coefficients(self, P):
        """Spectral coefficients ``Uᵀ M P``.

        Parameters
        ----------
        P : (..., n, c) float array
            Per-vertex signals (e.g. deformations, ``c = 3``), any leading batch axes.

        Returns
        -------
        C : (..., k, c) float64 array
            :math:`C = U^\\top M P`; :math:`P = U C` exactly when ``P`` is in the span of ``U``.

        Used in: notebooks/01_laplacian_eigenbases.ipynb
        """
        P = self._checked(P)
        flat = P.reshape((-1,) + P.shape[-2:])
        c = flat.shape[2]
        C = np.empty((flat.shape[0], self.k, c))
        for rows, weighted in self._chunks(flat):
            C[rows] = (self.eigenvectors.T @ weighted).reshape(self.k, -1, c).transpose(1, 0, 2)
        return C.reshape(P.shape[:-2] + C.shape[1:])

    def project(self, P):
        """Low-pass projection ``X P = U (Uᵀ (M P))``, batched, never forming ``X``.

        Parameters
        ----------
        P : (..., n, c) float array
            Per-vertex signals, usually deformations ``P - P̄`` of shape (n, 3) or (B, n, 3).

        Returns
        -------
        low : (..., n, c) float64 array
            The part of ``P`` spanned by the first ``k`` eigenvectors.

        Notes
        -----
        :math:`X = U U^\\top M` is the M-orthogonal projector onto the span of :math:`U`
        (:math:`X^2 = X`). The meshes of a batch go through the products :math:`(k, n)(n, bc)`
        and :math:`(n, k)(k, bc)` a chunk of ``b`` meshes at a time (``bc`` a few hundred
        columns), so besides the result the work space is :math:`O(n \\cdot bc)`, never
        :math:`O(n^2)`.

        Used in: notebooks/02_band_splitting.ipynb
        """
        return self._split_bands(P, [0, self.k], remainder=False)[0]

    def split(self, P):
        """Split into a low band ``X P`` and a high band ``P - X P``.

        Parameters
        ----------
        P : (..., n, c) float array
            Per-vertex signals, usually deformations from the mean, (n, 3) or (B, n, 3).

        Returns
        -------
        low, high : (..., n, c) float64 arrays
            ``low + high == P`` up to one rounding per entry.

        Notes
        -----
        :math:`P_\\text{low} = U U^\\top M P`, :math:`P_\\text{high} = (I - U U^\\top M) P`;
        computed as in :meth:`project`.

        Used in: notebooks/02_band_splitting.ipynb
        """
        low, high = self._split_bands(P, [0, self.k], remainder=True)
        return low, high

    def bands(self, P, cutoffs):
        """Split into several frequency bands by eigenvector index.

        Parameters
        ----------
        P : (..., n, c) float array
            Per-vertex signals.
        cutoffs : sequence of int
            Strictly increasing indices ``0 < k_1 < ... < k_J <= k``.

        Returns
        -------
        bands : list of J + 1 (..., n, c) float64 arrays
            Band ``j < J`` is spanned by eigenvectors ``[k_{j-1}, k_j)`` (``k_0 = 0``); the last is
            the remainder ``P - Σ_j band_j``, so the bands sum to ``P``.

        Notes
        -----
        :math:`B_j = U_{[k_{j-1}, k_j)} \\, C_{[k_{j-1}, k_j)}` with :math:`C = U^\\top M P`
        computed once for all bands.

        Used in: notebooks/02_band_splitting.ipynb
        """
        return self._split_bands(P, self._band_edges(cutoffs), remainder=True)

    def _band_edges(self, cutoffs):
        """``[0, k_1, ..., k_J]`` from cutoffs, checked to be strictly increasing in [1, k]."""
        cuts = np.asarray(cutoffs)
        if (cuts.ndim != 1 or cuts.size == 0 or cuts.dtype.kind not in "iu"
                or np.any(np.diff(cuts) <= 0) or cuts[0] <= 0 or cuts[-1] > self.k):
            raise ValueError(f"cutoffs must be strictly increasing integers in [1, {self.k}], "
                             f"got {list(np.atleast_1d(cutoffs))}")
        return np.concatenate([[0], cuts])

    def energy_fractions(self, P, cutoffs=None):
        """Fraction of each signal's M-weighted energy that lies in each frequency band.

        Parameters
        ----------
        P : (..., n, c) float array
            Per-vertex signals, e.g. deformations (n, 3) or (B, n, 3); none may be zero.
        cutoffs : sequence of int, optional
            Band edges as for :meth:`bands`; default ``[self.k]``: the low and the high band.

        Returns
        -------
        fractions : (..., J + 1) float64 array
            Per signal, the energy of each of the bands of :meth:`bands` over the signal's energy;
            they sum to 1, the last is the remainder above the last cutoff.

        Raises
        ------
        ValueError
            For a signal of zero energy (its fractions are undefined), or bad cutoffs.

        Notes
        -----
        The energy is :math:`\\|P\\|_M^2 = \\operatorname{tr}(P^\\top M P)`. Since
        :math:`U^\\top M U = I`, band :math:`j` (eigenvectors :math:`[k_{j-1}, k_j)`) holds
        :math:`\\|C_{[k_{j-1}, k_j)}\\|_F^2` of it, with :math:`C = U^\\top M P`, and the remainder
        (M-orthogonal to all of them) holds :math:`\\|P\\|_M^2 - \\|C_{[0, k_J)}\\|_F^2`, clipped at 0
        against rounding. Costs one :meth:`coefficients` product; no band is synthesised.

        Used in: notebooks/02_band_splitting.ipynb
        """
        P = self._checked(P)
        edges = self._band_edges([self.k] if cutoffs is None else cutoffs)
        per_vector = (self.coefficients(P) ** 2).sum(axis=-1)[..., :edges[-1]]
        captured = np.add.reduceat(per_vector, edges[:-1], axis=-1)
        total = self._inner(P, P)
        zero = np.flatnonzero(np.ravel(total) == 0)
        if zero.size:
            raise ValueError(f"{zero.size} signal(s) of P have zero energy (first: flat index {zero[0]}), "
                             "so their band fractions are undefined")
        rest = np.maximum(total - captured.sum(axis=-1), 0.0)
        return np.concatenate([captured, rest[..., None]], axis=-1) / total[..., None]

    def band_meshes(self, P_hat, k=None, exaggeration=1.0):
        """A mesh and its low- and high-band meshes at a split of ``k`` eigenvectors, for display.

        Parameters
        ----------
        P_hat : (n, 3) float array
            The mesh's deformation from the mean, :math:`\\hat P = P - \\bar P`, with
            :math:`\\bar P` = ``self.vertices``, the mesh this basis was computed on.
        k : int, optional
            The split, in ``[1, self.k]``; default ``self.k``. A basis computed once at the
            largest ``k`` a slider offers serves every smaller one (through :meth:`truncate`).
        exaggeration : float
            Positive factor on the high band of the third mesh (1: as it is), since its
            deviation from the mean is often too small to see.

        Returns
        -------
        meshes : (3, n, 3) float64 array
            :math:`\\bar P + \\hat P`, :math:`\\bar P + X_k \\hat P` and
            :math:`\\bar P + s\\,(I - X_k) \\hat P`, with ``s = exaggeration``.
        normal_displacement : (3, n) float64 array
            :math:`\\hat P`, :math:`X_k \\hat P` and :math:`(I - X_k) \\hat P` (never exaggerated)
            projected on the unit vertex normals of :math:`\\bar P`: how far each vertex moves
            out of (> 0) or into the mean surface, in the units of ``P_hat``.

        Raises
        ------
        ValueError
            For a bad ``P_hat`` or ``exaggeration``, or faces that are not consistently wound
            (naming a face to flip): the normals would point both ways.

        Notes
        -----
        :math:`X_k = U_k U_k^\\top M` with :math:`U_k` the first :math:`k` eigenvectors, applied
        as :meth:`split` does: a few products with ``U``, cheap enough for a slider (notebook 02
        times a call beside its live view).

        Used in: notebooks/02_band_splitting.ipynb
        """
        P_hat = self._checked(P_hat, "P_hat")
        if P_hat.shape != (self.n_vertices, 3):
            raise ValueError(f"P_hat must have shape ({self.n_vertices}, 3) (one mesh), got {P_hat.shape}")
        if not (np.isscalar(exaggeration) and np.isfinite(exaggeration) and exaggeration > 0):
            raise ValueError(f"exaggeration must be a positive number, got {exaggeration!r}")
        if not self._winding_checked:  # the normal displacements need one outward side
            check_consistent_winding(self.faces)
            self._winding_checked = True
        low, high = (self if k is None else self.truncate(k)).split(P_hat)
        mean = self.vertices
        meshes = np.stack([mean + P_hat, mean + low, mean + exaggeration * high])
        normal = vertex_normals(mean, self.faces)
        return meshes, np.einsum("bnc,nc->bn", np.stack([P_hat, low, high]), normal)

    # ---- persistence ---------------------------------------------------------------------

    def save(self, path):
        """Write the basis to an ``.npz`` file, atomically.

        Parameters
        ----------
        path : str or os.PathLike
            Destination, written as given (``.npz`` is the conventional suffix).

        Returns
        -------
        path : pathlib.Path

        Notes
        -----
        Written to a temporary file in the destination's folder and renamed into place
        (``os.replace``), so a crash never leaves a truncated basis behind.
        """
        return atomic_savez(path, version=np.int64(_FILE_VERSION), eigenvalues=self.eigenvalues,
                            eigenvectors=self.eigenvectors, mass=self.mass, vertices=self.vertices,
                            faces=self.faces, n_components=np.int64(self.n_components))

    @classmethod
    def load(cls, path, faces=None):
        """Read a basis written by :meth:`save`.

        Parameters
        ----------
        path : str or os.PathLike
            An ``.npz`` file from :meth:`save`.
        faces : (m, 3) int array, optional
            The connectivity the caller will apply the basis to. If given, it must equal the
            stored faces exactly (same triangles, same order).

        Returns
        -------
        basis : SpectralBasis
            The saved arrays, unchanged (no eigenproblem is solved).

        Raises
        ------
        ValueError
            If the file is not a saved basis, or ``faces`` differ from the stored ones (the
            message names the first differing face).
        """
        path = Path(path)
        keys = ("version", "eigenvalues", "eigenvectors", "mass", "vertices", "faces", "n_components")
        arrays = read_saved(path, keys, "a saved SpectralBasis", _FILE_VERSION, "no saved basis at")
        if faces is not None:
            check_same_faces(faces, arrays["faces"], f"the basis saved in {path}")
        return cls(arrays["eigenvalues"], arrays["eigenvectors"], arrays["mass"],
                   arrays["vertices"], arrays["faces"], int(arrays["n_components"]))


def _components(F, n):
    rows = F[:, [0, 1, 2]].ravel()
    cols = F[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    return csgraph.connected_components(graph, directed=False)
