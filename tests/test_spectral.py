"""Eigenbasis (spectrum slicing against dense LAPACK and ARPACK), band splitting, persistence."""

import re
import tracemalloc
import warnings

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla
import trimesh

import dsm_lite.spectral as spectral
from conftest import grid_patch
from dsm_lite.laplacian import cotan_laplacian, mass_matrix
from dsm_lite.spectral import SpectralBasis, count_eigenvalues_below, eigenpairs


def icosphere(subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


_DENSE = {}


def dense_reference(V, F, k):
    """All eigenpairs by LAPACK on the dense generalised problem: (λ ascending, U with UᵀMU = I)."""
    key = (V.tobytes(), F.tobytes())
    if key not in _DENSE:
        _DENSE[key] = la.eigh(cotan_laplacian(V, F).toarray(), mass_matrix(V, F).toarray())
    lam, U = _DENSE[key]
    return lam[:k], U[:, :k], lam, U


def subspace_distance(U1, U2, mass):
    """‖P₁ − P₂‖₂ for the M-orthogonal projectors onto span U1 and span U2 (sine of the largest angle).

    Computed from the sines, ‖(I − P₁) U₂‖, after M-orthonormalising both bases, which stays
    accurate for tiny angles (1 − cos would drown them in rounding).
    """
    def orthonormal(U):
        R = np.linalg.cholesky(U.T @ (mass[:, None] * U)).T
        return la.solve_triangular(R, U.T, trans="T").T

    U1, U2 = orthonormal(U1), orthonormal(U2)
    rest = U2 - U1 @ (U1.T @ (mass[:, None] * U2))
    return float(np.sqrt(max(np.linalg.eigvalsh(rest.T @ (mass[:, None] * rest))[-1], 0.0)))


def clean_cut(lam, k, rel=1e-6):
    """Largest k' <= k whose λ_{k'-1} and λ_{k'} are separated, so span U[:, :k'] is well defined."""
    while k > 1 and lam[k] - lam[k - 1] <= rel * lam[k]:
        k -= 1
    return k


@pytest.fixture(scope="module")
def patch_mesh():
    return grid_patch(n_side=28, seed=4)  # 784 vertices, open boundary


@pytest.fixture(scope="module")
def sphere_mesh():
    return icosphere(3)  # 642 vertices, closed, icosahedral symmetry: multiplicities 3, 4, 5


@pytest.fixture(scope="module")
def patch_basis(patch_mesh):
    V, F = patch_mesh
    return SpectralBasis.from_mesh(V, F, 40)


# ------------------------------------------------------------------ inertia counts


@pytest.mark.parametrize("mesh", ["patch", "sphere"])
def test_inertia_count_matches_dense_eigenvalues(mesh, patch_mesh, sphere_mesh):
    V, F = patch_mesh if mesh == "patch" else sphere_mesh
    L, M = cotan_laplacian(V, F), mass_matrix(V, F)
    lam = la.eigh(L.toarray(), M.toarray(), eigvals_only=True)
    # Shifts at random places, just below and just above eigenvalues, inside clusters.
    rng = np.random.default_rng(0)
    shifts = np.concatenate([rng.uniform(-1.0, lam[200], 20),
                             lam[[5, 37, 100, 150]] * (1 - 1e-7), lam[[5, 37, 100, 150]] * (1 + 1e-7)])
    for sigma in shifts:
        assert count_eigenvalues_below(L, M, sigma) == np.count_nonzero(lam < sigma), sigma


def test_inertia_count_of_an_indefinite_matrix():
    # Not only Laplacians: a random sparse symmetric indefinite matrix against dense eigvalsh.
    rng = np.random.default_rng(1)
    A = sp.random(300, 300, density=0.02, random_state=rng)
    A = A + A.T + sp.diags(rng.normal(0, 1, 300))
    B = sp.diags(rng.uniform(0.5, 2.0, 300))
    lam = la.eigh(A.toarray(), B.toarray(), eigvals_only=True)
    for sigma in np.linspace(lam[0] - 1, lam[-1] + 1, 25):
        assert count_eigenvalues_below(A, B, sigma) == np.count_nonzero(lam < sigma)


def test_inertia_count_refuses_an_eigenvalue_as_shift():
    L = sp.csr_matrix(np.diag([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"sigma = 1.0 is an eigenvalue"):
        count_eigenvalues_below(L, sp.eye(3), 1.0)


# ------------------------------------------------------------------ the eigenbasis


@pytest.mark.parametrize("solver", ["slicing", "dense", "arpack"])
@pytest.mark.parametrize("mesh", ["patch", "sphere"])
@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_solvers_agree_with_dense_lapack(solver, mesh, patch_mesh, sphere_mesh):
    V, F = patch_mesh if mesh == "patch" else sphere_mesh
    k = 60
    lam_ref, U_ref, lam_all, _ = dense_reference(V, F, k)
    basis = SpectralBasis.from_mesh(V, F, k, solver=solver)
    lam, U, mass = basis.eigenvalues, basis.eigenvectors, basis.mass
    assert lam.shape == (k,) and U.shape == (len(V), k)
    assert np.all(np.diff(lam) >= 0)
    np.testing.assert_allclose(lam[1:], lam_ref[1:], rtol=1e-8)
    assert abs(lam[0]) <= 1e-10 * lam[1]
    np.testing.assert_allclose(U.T @ (mass[:, None] * U), np.eye(k), atol=1e-8)
    kk = clean_cut(lam_all, k)
    assert kk >= k - 6
    assert subspace_distance(U[:, :kk], U_ref[:, :kk], mass) <= 1e-7


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_sphere_multiplicities_are_all_found(sphere_mesh):
    V, F = sphere_mesh
    basis = SpectralBasis.from_mesh(V, F, 49, solver="slicing")
    lam = basis.eigenvalues
    # The continuous sphere has multiplicities 1, 3, 5, ... (2l + 1); the icosahedral mesh keeps
    # 1, 3, 5 exactly, then splits 7 into 3 + 4.
    groups = np.split(lam, np.flatnonzero(np.diff(lam) > 1e-6 * lam[-1]) + 1)
    assert [g.size for g in groups[:3]] == [1, 3, 5]
    assert sum(g.size for g in groups[3:5]) == 7
    np.testing.assert_allclose(groups[1], 2.0, rtol=0.02)  # λ = l(l+1) on the unit sphere, l = 1


def test_first_eigenvector_is_constant_and_signs_are_deterministic(patch_mesh, patch_basis):
    U, mass = patch_basis.eigenvectors, patch_basis.mass
    np.testing.assert_allclose(U[:, 0], 1.0 / np.sqrt(mass.sum()), rtol=1e-9)
    peak = U[np.argmax(np.abs(U), axis=0), np.arange(U.shape[1])]
    assert np.all(peak > 0)
    V, F = patch_mesh
    again = SpectralBasis.from_mesh(V, F, 40, solver="slicing")
    np.testing.assert_allclose(again.eigenvectors[:, :30], U[:, :30], atol=1e-7)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_slicing_on_several_slices_agrees_with_dense(monkeypatch):
    # Small slices force the joins between slices (and their inertia checks) on a small mesh.
    monkeypatch.setattr(spectral, "_SLICE_EIGENPAIRS", 12)
    V, F = grid_patch(n_side=30, seed=7)
    k = 70
    lam_ref, U_ref, lam_all, _ = dense_reference(V, F, k)
    basis = SpectralBasis.from_mesh(V, F, k, solver="slicing")
    np.testing.assert_allclose(basis.eigenvalues[1:], lam_ref[1:], rtol=1e-8)
    U, mass = basis.eigenvectors, basis.mass
    np.testing.assert_allclose(U.T @ (mass[:, None] * U), np.eye(k), atol=1e-8)
    kk = clean_cut(lam_all, k)
    assert subspace_distance(U[:, :kk], U_ref[:, :kk], mass) <= 1e-7


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_slicing_finds_multiplicities_above_the_block_size_across_many_joins(monkeypatch, sphere_mesh):
    # The icosphere's multiplicities 3, 4 and 5 against blocks of 4 and slices of 12 eigenpairs:
    # joins fall inside clusters, and a 5-fold eigenvalue needs one direction the block does not
    # start with. Every eigenvalue is found once, against dense LAPACK.
    assert spectral._BLOCK == 4
    monkeypatch.setattr(spectral, "_SLICE_EIGENPAIRS", 12)
    V, F = sphere_mesh
    k = 120
    lam_ref, U_ref, lam_all, _ = dense_reference(V, F, k)
    basis = SpectralBasis.from_mesh(V, F, k, solver="slicing")
    lam, U, mass = basis.eigenvalues, basis.eigenvectors, basis.mass
    np.testing.assert_allclose(lam[1:], lam_ref[1:], rtol=1e-10)
    sizes = np.diff(np.flatnonzero(np.diff(lam_ref, append=np.inf) > 1e-6 * lam_ref[-1]), prepend=-1)
    assert sizes.max() == 5
    np.testing.assert_allclose(U.T @ (mass[:, None] * U), np.eye(k), atol=1e-8)
    kk = clean_cut(lam_all, k)
    assert subspace_distance(U[:, :kk], U_ref[:, :kk], mass) <= 1e-7


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_slices_stop_growing_soon_after_their_window_converged(monkeypatch):
    # The first convergence check comes at 2 vectors per expected eigenvalue, later ones after
    # 2 more per unconverged Ritz pair: at the default slice size every slice ends below 3
    # vectors per value it converged (2.3-2.9 measured, against 3-4 with the earlier fixed
    # schedule), at most 60 % of its cap.
    slices = []
    start = spectral._Slicer._start_slice

    def record_slice(self, j):
        out = start(self, j)
        slices.append(out[0])
        return out

    monkeypatch.setattr(spectral._Slicer, "_start_slice", record_slice)
    V, F = grid_patch(n_side=50, seed=3)  # 2,500 vertices
    k = 250
    basis = SpectralBasis.from_mesh(V, F, k, solver="slicing")
    assert len(slices) == 3
    for S in slices:
        assert S.dim < 3 * S.values.size and S.dim <= 0.6 * S.max_dim
    # Converged pairs, and none missing below the last: the inertia count agrees.
    L, M = cotan_laplacian(V, F), mass_matrix(V, F)
    lam, U = basis.eigenvalues, basis.eigenvectors
    assert np.abs(L @ U - (M @ U) * lam).max() <= 1e-8 * lam[-1] * M.diagonal().max()
    assert count_eigenvalues_below(L, M, lam[-1] * (1 + 1e-9)) == k


def test_a_slice_that_misses_its_tolerance_stops_at_its_cap_and_falls_back(monkeypatch):
    # A tolerance below rounding: no slice can converge, so each grows its Lanczos basis to its
    # cap, and then ARPACK takes over. The cap, three vectors per eigenvalue between the
    # neighbouring shifts plus 16 blocks, is checked against counts of the dense eigenvalues.
    monkeypatch.setattr(spectral, "_SLICE_EIGENPAIRS", 12)
    monkeypatch.setattr(spectral, "_TOL", 1e-30)
    slices, plans = [], []
    start, plan = spectral._Slicer._start_slice, spectral._Slicer._plan

    def record_slice(self, j):
        out = start(self, j)
        slices.append((j, out[0]))
        return out

    def record_plan(self, lam_top, c_top):
        out = plan(self, lam_top, c_top)
        plans.append((lam_top, out[0]))
        return out

    monkeypatch.setattr(spectral._Slicer, "_start_slice", record_slice)
    monkeypatch.setattr(spectral._Slicer, "_plan", record_plan)
    V, F = grid_patch(n_side=30, seed=7)
    n, k = len(V), 70
    with pytest.warns(RuntimeWarning, match=r"reached its cap of \d+ vectors without converging; "
                                            r"falling back to ARPACK"):
        basis = SpectralBasis.from_mesh(V, F, k, solver="slicing")

    lam_ref, U_ref, lam_all, _ = dense_reference(V, F, k)
    (lam_top, shifts), = plans
    counts = [np.count_nonzero(lam_all < s) for s in [-np.inf, *shifts, lam_top]]
    assert len(shifts) >= 3 and slices
    for j, S in slices:
        cap = 3 * (counts[j + 2] - counts[j]) + 16 * S.b
        assert cap < n / 3
        assert S.dim == S.max_dim <= cap  # it grew until the cap, and no further
        assert S.Q.shape[1] <= S.max_dim + S.b  # nor was more allocated

    np.testing.assert_allclose(basis.eigenvalues[1:], lam_ref[1:], rtol=1e-8)
    U, mass = basis.eigenvectors, basis.mass
    np.testing.assert_allclose(U.T @ (mass[:, None] * U), np.eye(k), atol=1e-8)
    kk = clean_cut(lam_all, k)
    assert subspace_distance(U[:, :kk], U_ref[:, :kk], mass) <= 1e-7


def test_slicing_falls_back_to_arpack_with_a_warning(monkeypatch, patch_mesh):
    def broken(*args, **kwargs):
        raise RuntimeError("spectrum slicing could not match the inertia count")

    monkeypatch.setattr(spectral, "_slicing", broken)
    V, F = patch_mesh
    with pytest.warns(RuntimeWarning, match="falling back to ARPACK"):
        basis = SpectralBasis.from_mesh(V, F, 20, solver="slicing")
    np.testing.assert_allclose(basis.eigenvalues[1:], dense_reference(V, F, 20)[0][1:], rtol=1e-8)


def test_eigenpairs_function_on_matrices(patch_mesh):
    V, F = patch_mesh
    L, M = cotan_laplacian(V, F), mass_matrix(V, F)
    lam, U = eigenpairs(L, M.diagonal(), 15, solver="slicing")
    np.testing.assert_allclose(L @ U, (M @ U) * lam, atol=1e-8 * lam[-1] * M.diagonal().max())


@pytest.mark.slow
@pytest.mark.filterwarnings("error::RuntimeWarning")  # no silent fallback to ARPACK
def test_slicing_agrees_with_plain_eigsh_at_moderate_size():
    V, F = grid_patch(n_side=60, seed=5)  # 3,600 vertices
    k = 250
    basis = SpectralBasis.from_mesh(V, F, k, solver="slicing")
    L, M = cotan_laplacian(V, F), mass_matrix(V, F)
    lam_ref, U_ref = sla.eigsh(L, k + 1, M=M, sigma=-1e-8)
    np.testing.assert_allclose(basis.eigenvalues[1:], lam_ref[1:k], rtol=1e-8)
    U, mass = basis.eigenvectors, basis.mass
    np.testing.assert_allclose(U.T @ (mass[:, None] * U), np.eye(k), atol=1e-8)
    kk = clean_cut(lam_ref, k)
    assert subspace_distance(U[:, :kk], U_ref[:, :kk], mass) <= 1e-7


# ------------------------------------------------------------------ errors and disconnected meshes


@pytest.mark.parametrize("k, message", [(0, r"k \(below the vertex count n = 784\) must be an integer in \[1, 783\], got 0"),
                                        (784, r"k \(below the vertex count n = 784\) must be an integer in \[1, 783\], got 784"),
                                        (2.5, r"k \(below the vertex count n = 784\) must be an integer in \[1, 783\], got 2.5")])
def test_bad_k_is_refused(k, message, patch_mesh):
    V, F = patch_mesh
    with pytest.raises(ValueError, match=message):
        SpectralBasis.from_mesh(V, F, k)


def test_bad_solver_and_mass_are_refused(patch_mesh):
    V, F = patch_mesh
    with pytest.raises(ValueError, match=r"solver must be one of .* got 'lobpcg'"):
        SpectralBasis.from_mesh(V, F, 5, solver="lobpcg")
    with pytest.raises(ValueError, match=r"mass_kind must be 'voronoi' or 'barycentric', got 'full'"):
        SpectralBasis.from_mesh(V, F, 5, mass_kind="full")


def two_patches():
    V1, F1 = grid_patch(n_side=8, seed=1)
    V2, F2 = grid_patch(n_side=6, seed=2)
    return np.vstack([V1, V2 + [3.0, 0, 0]]), np.vstack([F1, F2 + len(V1)])


def test_disconnected_mesh_is_reported():
    V, F = two_patches()
    with pytest.raises(ValueError, match=r"2 connected components \(vertex counts \[64, 36\]\).*multiplicity 2"):
        SpectralBasis.from_mesh(V, F, 5)


@pytest.mark.parametrize("solver", ["dense", "slicing"])
def test_disconnected_mesh_when_allowed_has_one_zero_per_component(solver):
    V, F = two_patches()
    with pytest.warns(UserWarning, match="2 connected components"):
        basis = SpectralBasis.from_mesh(V, F, 6, solver=solver, allow_disconnected=True)
    assert basis.n_components == 2
    lam = basis.eigenvalues
    assert np.all(np.abs(lam[:2]) <= 1e-10 * lam[2])
    np.testing.assert_allclose(lam[2:], dense_reference(V, F, 6)[0][2:], rtol=1e-8)


def test_vertex_in_no_face_is_refused():
    V, F = grid_patch(n_side=6)
    V = np.vstack([V, [[5.0, 5.0, 5.0]]])
    with pytest.raises(ValueError, match=r"1 vertices are in no face \(first: \[36\]\)"):
        SpectralBasis.from_mesh(V, F, 3)


# ------------------------------------------------------------------ projection and bands


def test_project_equals_dense_projector_and_is_idempotent(patch_basis, patch_mesh):
    U, mass = patch_basis.eigenvectors, patch_basis.mass
    X = U @ U.T @ np.diag(mass)  # the paper's dense X, only on this small mesh, as an oracle
    rng = np.random.default_rng(0)
    P = rng.normal(size=(len(mass), 3))
    low = patch_basis.project(P)
    np.testing.assert_allclose(low, X @ P, atol=1e-12)
    np.testing.assert_allclose(patch_basis.project(low), low, atol=1e-12)


def test_project_keeps_eigenvectors_inside_and_kills_those_outside(patch_mesh, patch_basis):
    V, F = patch_mesh
    _, _, _, U_all = dense_reference(V, F, 0)
    inside = np.stack([U_all[:, 3], U_all[:, 20], U_all[:, 33]], axis=1)
    outside = np.stack([U_all[:, 45], U_all[:, 100], U_all[:, 700]], axis=1)
    np.testing.assert_allclose(patch_basis.project(inside), inside, atol=1e-9)
    np.testing.assert_allclose(patch_basis.project(outside), 0.0, atol=1e-9)


@pytest.mark.parametrize("chunk", [256, 7])
@pytest.mark.parametrize("shape", [(784, 3), (5, 784, 3), (2, 3, 784, 3), (784, 9)])
def test_batched_projection_equals_per_mesh_loop(shape, chunk, patch_basis, monkeypatch):
    monkeypatch.setattr(spectral, "_CHUNK_COLUMNS", chunk)  # 7: chunks of two meshes
    P = np.random.default_rng(1).normal(size=shape)
    low = patch_basis.project(P)
    assert low.shape == shape and low.flags.c_contiguous
    flat = P.reshape((-1,) + shape[-2:])
    loop = np.stack([patch_basis.eigenvectors @ (patch_basis.eigenvectors.T @ (patch_basis.mass[:, None] * p))
                     for p in flat])
    np.testing.assert_allclose(low.reshape(loop.shape), loop, atol=1e-12)


def test_split_sums_back_and_high_band_is_m_orthogonal_to_the_basis(patch_basis, monkeypatch):
    monkeypatch.setattr(spectral, "_CHUNK_COLUMNS", 7)
    P = np.random.default_rng(2).normal(size=(5, 784, 3))
    low, high = patch_basis.split(P)
    np.testing.assert_allclose(low + high, P, atol=1e-12)
    C = patch_basis.coefficients(high)
    assert C.shape == (5, 40, 3)
    np.testing.assert_allclose(C, 0.0, atol=1e-11)


def test_coefficients_synthesise_signals_in_the_span(patch_basis):
    C = np.random.default_rng(3).normal(size=(2, 40, 3))
    P = np.einsum("nk,bkc->bnc", patch_basis.eigenvectors, C)
    np.testing.assert_allclose(patch_basis.coefficients(P), C, atol=1e-10)


def test_bands_sum_to_the_input_and_match_nested_projections(patch_basis, monkeypatch):
    monkeypatch.setattr(spectral, "_CHUNK_COLUMNS", 7)
    P = np.random.default_rng(4).normal(size=(3, 784, 3))
    cutoffs = [5, 17, 40]
    bands = patch_basis.bands(P, cutoffs)
    assert len(bands) == 4
    np.testing.assert_allclose(sum(bands), P, atol=1e-12)
    previous = np.zeros_like(P)
    for band, k in zip(bands, cutoffs):
        nested = patch_basis.truncate(k).project(P)
        np.testing.assert_allclose(band, nested - previous, atol=1e-12)
        previous = nested
    np.testing.assert_allclose(bands[-1], P - patch_basis.project(P), atol=1e-12)


@pytest.mark.parametrize("cutoffs", [[0, 5], [5, 5], [10, 3], [41], [], [2.5]])
def test_bad_cutoffs_are_refused(cutoffs, patch_basis):
    with pytest.raises(ValueError, match=r"cutoffs must be strictly increasing integers in \[1, 40\]"):
        patch_basis.bands(np.zeros((784, 3)), cutoffs)


@pytest.mark.parametrize("shape", [(783, 3), (3,), (5, 3, 784), (784, 0)])
def test_wrong_signal_shape_is_named(shape, patch_basis):
    with pytest.raises(ValueError, match=r"P must have shape \(\.\.\., 784, c\) with c >= 1.*got " + re.escape(str(shape))):
        patch_basis.project(np.zeros(shape))


def test_complex_and_non_finite_signals_are_refused(patch_basis):
    with pytest.raises(ValueError, match=r"P must be real, got a complex array \(complex128\) of shape \(784, 3\)"):
        patch_basis.split(np.zeros((784, 3)) + 1j)
    P = np.zeros((2, 784, 3))
    P[1, 9, 2] = np.nan
    with pytest.raises(ValueError, match=r"P must be finite, got nan at index \(1, 9, 2\)"):
        patch_basis.bands(P, [5])


def test_projection_never_allocates_a_dense_n_by_n_matrix():
    V, F = grid_patch(n_side=45, seed=6)  # n = 2,025: a dense X would take 32.8 MB
    basis = SpectralBasis.from_mesh(V, F, 30)
    P = np.random.default_rng(5).normal(size=(8, len(V), 3))
    tracemalloc.start()
    basis.split(P)
    basis.bands(P, [10, 20])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.1 * len(V) ** 2 * 8


def test_truncate(patch_basis):
    small = patch_basis.truncate(10)
    assert small.k == 10
    np.testing.assert_array_equal(small.eigenvectors, patch_basis.eigenvectors[:, :10])
    small.eigenvectors[0, 0] = 99.0
    assert patch_basis.eigenvectors[0, 0] != 99.0
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 40\], got 41"):
        patch_basis.truncate(41)


# ------------------------------------------------------------------ persistence


def test_save_load_round_trip(tmp_path, patch_basis, patch_mesh):
    path = patch_basis.save(tmp_path / "sub" / "basis.npz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["basis.npz"]  # no temporary left
    loaded = SpectralBasis.load(path, faces=patch_mesh[1])
    for name in ("eigenvalues", "eigenvectors", "mass", "vertices", "faces"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(patch_basis, name))
    assert loaded.n_components == 1
    np.testing.assert_array_equal(SpectralBasis.load(path).eigenvalues, patch_basis.eigenvalues)


def test_load_refuses_other_connectivity(tmp_path, patch_basis, patch_mesh):
    path = patch_basis.save(tmp_path / "basis.npz")
    F = patch_mesh[1].copy()
    F[7] = F[7, [1, 2, 0]]  # same triangle, other corner order: still another face array
    with pytest.raises(ValueError, match=r"faces differ .* at 1 faces \(first: face 7 is"):
        SpectralBasis.load(path, faces=F)
    with pytest.raises(ValueError, match=r"faces of shape \(10, 3\) do not match .* shape \(" + str(len(F))):
        SpectralBasis.load(path, faces=F[:10])


def test_load_refuses_a_file_that_is_not_a_basis(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, eigenvalues=np.zeros(3))
    with pytest.raises(ValueError, match=r"not a saved SpectralBasis \(missing \['version'"):
        SpectralBasis.load(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="could not read"):
        SpectralBasis.load(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError):
        SpectralBasis.load(tmp_path / "missing.npz")


def test_save_failure_leaves_no_partial_file(tmp_path, patch_basis, monkeypatch):
    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", fail)
    with pytest.raises(OSError, match="disk full"):
        patch_basis.save(tmp_path / "basis.npz")
    assert list(tmp_path.iterdir()) == []


def test_repr_names_k_and_n(patch_basis):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        text = repr(patch_basis)
    assert "k=40" in text and "n_vertices=784" in text


def test_eigenpairs_refuses_bad_matrices(patch_mesh):
    V, F = patch_mesh
    L, mass = cotan_laplacian(V, F), mass_matrix(V, F).diagonal()
    with pytest.raises(ValueError, match=r"mass must be a positive finite \(n,\) array"):
        eigenpairs(L, -mass, 5)
    with pytest.raises(ValueError, match=r"L must be a sparse \(784, 784\) matrix, got ndarray"):
        eigenpairs(L.toarray(), mass, 5)
    with pytest.raises(ValueError, match=r"must be an integer in \[1, 783\], got 784"):
        eigenpairs(L, mass, 784)


def test_barycentric_mass_basis_solves_its_own_problem(patch_mesh):
    V, F = patch_mesh
    basis = SpectralBasis.from_mesh(V, F, 20, mass_kind="barycentric", solver="slicing")
    M = mass_matrix(V, F, kind="barycentric")
    np.testing.assert_allclose(basis.mass, M.diagonal())
    lam = la.eigh(cotan_laplacian(V, F).toarray(), M.toarray(), eigvals_only=True)[:20]
    np.testing.assert_allclose(basis.eigenvalues[1:], lam[1:], rtol=1e-8)


# ------------------------------------------------------------------ default split, band energy, band meshes


@pytest.mark.parametrize("n, k", [(3500, 140), (2500, 100), (11510, 460), (12, 1), (2, 1)])
def test_default_k_is_four_percent_of_n(n, k):
    assert spectral.default_k(n) == k
    assert isinstance(spectral.default_k(np.int64(n)), int)


@pytest.mark.parametrize("n", [1, 0, 2.5, True, "3500"])
def test_default_k_refuses_a_bad_vertex_count(n):
    with pytest.raises(ValueError, match=r"n_vertices must be an integer >= 2, got " + re.escape(repr(n))):
        spectral.default_k(n)


def test_energy_fraction_of_an_eigenvector_is_one_in_its_own_band(patch_mesh, patch_basis):
    V, F = patch_mesh
    _, _, _, U_all = dense_reference(V, F, 0)
    U = patch_basis.eigenvectors
    cutoffs = [5, 17, 40]
    for column, band in [(U[:, 0], 0), (U[:, 3], 0), (U[:, 5], 1), (U[:, 20], 2), (U[:, 39], 2),
                         (U_all[:, 60], 3), (U_all[:, 700], 3)]:
        expected = np.zeros(4)
        expected[band] = 1.0
        np.testing.assert_allclose(patch_basis.energy_fractions(column[:, None], cutoffs), expected, atol=1e-9)


def test_energy_fractions_sum_to_one_and_agree_with_dense_projectors(patch_basis, monkeypatch):
    monkeypatch.setattr(spectral, "_CHUNK_COLUMNS", 7)
    U, mass = patch_basis.eigenvectors, patch_basis.mass
    M = np.diag(mass)
    P = np.random.default_rng(6).normal(size=(2, 3, 784, 3))
    cutoffs = [4, 25, 40]
    fractions = patch_basis.energy_fractions(P, cutoffs)
    assert fractions.shape == (2, 3, 4)
    np.testing.assert_allclose(fractions.sum(axis=-1), 1.0, rtol=1e-12)
    def energy(Q):
        return np.trace(Q.T @ M @ Q)

    edges = [0, *cutoffs]
    for b, p in np.ndindex(2, 3):
        signal = P[b, p]
        total = energy(signal)
        bands = [U[:, a:z] @ U[:, a:z].T @ M @ signal for a, z in zip(edges[:-1], edges[1:])]
        dense = [energy(band) / total for band in bands] + [energy(signal - sum(bands)) / total]
        np.testing.assert_allclose(fractions[b, p], dense, rtol=1e-9, atol=1e-14)


def test_energy_fractions_default_to_the_low_and_high_band(patch_basis):
    P = np.random.default_rng(7).normal(size=(784, 3))
    low, high = patch_basis.split(P)
    energy = (patch_basis.mass[:, None] * np.stack([low, high, P]) ** 2).sum(axis=(1, 2))
    np.testing.assert_allclose(patch_basis.energy_fractions(P), energy[:2] / energy[2], rtol=1e-10)


def test_energy_fractions_refuse_zero_signals_and_bad_cutoffs(patch_basis):
    P = np.random.default_rng(8).normal(size=(3, 784, 3))
    P[1] = 0.0
    with pytest.raises(ValueError, match=r"1 signal\(s\) of P have zero energy \(first: flat index 1\)"):
        patch_basis.energy_fractions(P)
    with pytest.raises(ValueError, match=r"cutoffs must be strictly increasing integers in \[1, 40\]"):
        patch_basis.energy_fractions(P[0], [10, 50])


@pytest.fixture(scope="module")
def flat_patch_basis():
    V, F = grid_patch(n_side=20, seed=8)
    V[:, 2] = 0.0  # flat: every vertex normal is +z
    return SpectralBasis.from_mesh(V, F, 30)


def test_band_meshes_of_a_normal_displacement_inside_the_low_band(flat_patch_basis):
    # A bump along the (constant) normal shaped like eigenvector 3 lies wholly in the low band.
    f = flat_patch_basis.eigenvectors[:, 3]
    P_hat = np.zeros((flat_patch_basis.n_vertices, 3))
    P_hat[:, 2] = f
    meshes, normal = flat_patch_basis.band_meshes(P_hat, exaggeration=5.0)
    mean = flat_patch_basis.vertices
    np.testing.assert_allclose(meshes[0], mean + P_hat, atol=1e-14)
    np.testing.assert_allclose(meshes[1], mean + P_hat, atol=1e-10)
    np.testing.assert_allclose(meshes[2], mean, atol=1e-10)
    np.testing.assert_allclose(normal, np.stack([f, f, 0 * f]), atol=1e-10)
    # Cut below eigenvector 3, the same bump is all high band, shown five times as far out.
    meshes, normal = flat_patch_basis.band_meshes(P_hat, k=3, exaggeration=5.0)
    np.testing.assert_allclose(meshes[1], mean, atol=1e-10)
    np.testing.assert_allclose(meshes[2], mean + 5.0 * P_hat, atol=1e-10)
    np.testing.assert_allclose(normal, np.stack([f, 0 * f, f]), atol=1e-10)


def test_band_meshes_agree_with_a_dense_projector_from_lapack(patch_mesh, patch_basis):
    # The expectation shares no code with band_meshes, split or truncate: X_k = U_k U_kᵀ M from
    # scipy.linalg.eigh of the dense generalised problem, and normals summed face by face.
    V, F = patch_mesh
    k = 12
    _, _, lam_all, U_all = dense_reference(V, F, k)
    assert clean_cut(lam_all, k) == k  # λ_11 < λ_12: the span of the first 12 is well defined
    X = U_all[:, :k] @ U_all[:, :k].T @ mass_matrix(V, F).toarray()
    np.testing.assert_allclose(X @ X, X, atol=1e-10)
    P_hat = np.random.default_rng(9).normal(size=(len(V), 3))
    low = X @ P_hat
    high = P_hat - low
    face_normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for corner in range(3):
        np.add.at(N, F[:, corner], face_normals)
    N /= np.linalg.norm(N, axis=1, keepdims=True)

    meshes, normal = patch_basis.band_meshes(P_hat, k=k, exaggeration=10.0)
    np.testing.assert_allclose(meshes, np.stack([V + P_hat, V + low, V + 10.0 * high]), atol=1e-11)
    np.testing.assert_allclose(normal, [(P_hat * N).sum(1), (low * N).sum(1), (high * N).sum(1)], atol=1e-11)
    np.testing.assert_allclose(normal[1] + normal[2], normal[0], atol=1e-12)


def test_band_meshes_refuse_bad_arguments(patch_basis):
    P_hat = np.zeros((784, 3))
    with pytest.raises(ValueError, match=r"P_hat must have shape \(784, 3\) \(one mesh\), got \(2, 784, 3\)"):
        patch_basis.band_meshes(np.zeros((2, 784, 3)))
    with pytest.raises(ValueError, match=r"exaggeration must be a positive number, got 0"):
        patch_basis.band_meshes(P_hat, exaggeration=0)
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 40\], got 41"):
        patch_basis.band_meshes(P_hat, k=41)


def test_band_meshes_refuse_an_inconsistently_wound_mesh(patch_mesh):
    V, F = patch_mesh
    flipped = np.random.default_rng(3).choice(len(F), size=len(F) // 20, replace=False)
    G = F.copy()
    G[flipped] = G[flipped][:, [0, 2, 1]]
    basis = SpectralBasis.from_mesh(V, G, 20)  # the eigenbasis does not depend on winding
    with pytest.raises(ValueError, match=r"not consistently wound: face \d+ .*fix_winding"):
        basis.band_meshes(np.zeros_like(V))
    SpectralBasis.from_mesh(V, F, 20).band_meshes(np.zeros_like(V))  # consistent: fine


def test_inner_is_the_mass_weighted_dot_product_vertex_by_vertex(patch_basis):
    basis = patch_basis
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(2, 4, basis.n_vertices, 3))
    by_hand = np.array([sum(basis.mass[i] * A[b, i] @ B[b, i] for i in range(basis.n_vertices)) for b in range(4)])
    np.testing.assert_allclose(basis.inner(A, B), by_hand, rtol=1e-12)
    np.testing.assert_allclose(basis.inner(A[0]), basis.mass @ (A[0] ** 2).sum(axis=1), rtol=1e-12)
    with pytest.raises(ValueError, match="A and B must have one shape"):
        basis.inner(A, B[:2])
    with pytest.raises(ValueError, match="B must have shape"):
        basis.inner(A, B[..., :5, :])
