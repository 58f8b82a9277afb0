"""Cotangent Laplacian and mass matrices: hand-computed cases, identities, a naive loop, libigl."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.spatial
import trimesh

from conftest import grid_patch
from dsm_lite.laplacian import corner_cotangents, cotan_laplacian, mass_matrix, vertex_areas



def obtuse_mesh(n_points=150, seed=3):
    """Delaunay triangulation of random points in a disc, bent: many obtuse and thin triangles."""
    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.uniform(0, 1, n_points))
    a = rng.uniform(0, 2 * np.pi, n_points)
    xy = np.column_stack([r * np.cos(a), r * np.sin(a)])
    F = scipy.spatial.Delaunay(xy).simplices.astype(np.int64)
    return np.column_stack([xy, 0.3 * xy[:, 0] ** 2 - 0.2 * xy[:, 1]]), F


def icosphere():
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


MESHES = {"grid-with-boundary": grid_patch(), "obtuse": obtuse_mesh(), "icosphere": icosphere()}


def naive_matrices(V, F):
    """Per-face loop with angles from arccos, the textbook way: (L dense, voronoi diag, bary diag)."""
    n = len(V)
    L = np.zeros((n, n))
    vor, bary = np.zeros(n), np.zeros(n)
    for face in F:
        angles = []
        for c in range(3):
            i, j, k = face[c], face[(c + 1) % 3], face[(c + 2) % 3]
            u, w = V[j] - V[i], V[k] - V[i]
            angles.append(np.arccos(u @ w / np.linalg.norm(u) / np.linalg.norm(w)))
        area = 0.5 * np.linalg.norm(np.cross(V[face[1]] - V[face[0]], V[face[2]] - V[face[0]]))
        for c in range(3):
            i, j, k = face[c], face[(c + 1) % 3], face[(c + 2) % 3]
            w = 0.5 / np.tan(angles[c])  # the angle at i is opposite edge (j, k)
            L[j, k] -= w
            L[k, j] -= w
            L[j, j] += w
            L[k, k] += w
            bary[i] += area / 3
            if max(angles) > np.pi / 2:
                vor[i] += area / 2 if angles[c] > np.pi / 2 else area / 4
            else:
                e_ij, e_ik = np.sum((V[j] - V[i]) ** 2), np.sum((V[k] - V[i]) ** 2)
                vor[i] += (e_ij / np.tan(angles[(c + 2) % 3]) + e_ik / np.tan(angles[(c + 1) % 3])) / 8
    return L, vor, bary


# ------------------------------------------------------------------ hand-computed cases


def test_right_triangle_by_hand():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    # Angles 90° at 0 (cot 0), 45° at 1 and 2 (cot 1): edge (1,2) weighs 0, the legs 1/2.
    expected = np.array([[1.0, -0.5, -0.5], [-0.5, 0.5, 0.0], [-0.5, 0.0, 0.5]])
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), expected, atol=1e-15)
    # Right angle: circumcentre on the hypotenuse, so the Voronoi areas are A/2, A/4, A/4.
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), [0.25, 0.125, 0.125], atol=1e-15)
    np.testing.assert_allclose(mass_matrix(V, F, kind="barycentric").diagonal(), [1 / 6] * 3)


def test_equilateral_triangle_by_hand():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    F = np.array([[0, 1, 2]])
    w = 0.5 / np.sqrt(3)  # cot 60° / 2
    expected = np.full((3, 3), -w) + np.eye(3) * 3 * w
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), expected, atol=1e-15)
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), [np.sqrt(3) / 12] * 3, atol=1e-15)


def test_obtuse_triangle_by_hand():
    # Angle at vertex 2 is obtuse: cot = -3/4, so L_01 = +3/8 is positive; cot at 0 and 1 is 2.
    V = np.array([[0.0, 0, 0], [2, 0, 0], [1, 0.5, 0]])
    F = np.array([[0, 1, 2]])
    np.testing.assert_allclose(corner_cotangents(V, F)[0], [[2.0, 2.0, -0.75]], atol=1e-15)
    expected = np.array([[1 - 0.375, 0.375, -1.0], [0.375, 1 - 0.375, -1.0], [-1.0, -1.0, 2.0]])
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), expected, atol=1e-15)
    # Mixed rule: half the area (1/2) to the obtuse corner, a quarter to the others.
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), [0.125, 0.125, 0.25], atol=1e-15)


def test_two_triangles_interior_edge_sums_both_cotangents():
    # A kite: faces (0,1,2) and (0,2,3) share the interior edge (0,2).
    V = np.array([[0.0, 0, 0], [1.0, -0.5, 0], [2.0, 0, 0], [0.8, 1.5, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    cot = corner_cotangents(V, F)[0]
    L = cotan_laplacian(V, F).toarray()
    assert L[0, 2] == pytest.approx(-(cot[0, 1] + cot[1, 2]) / 2, abs=1e-15)  # angles at 1 and 3
    assert L[0, 1] == pytest.approx(-cot[0, 2] / 2, abs=1e-15)                # boundary edge: one angle
    assert L[1, 3] == 0.0                                                     # not an edge
    L_ref, vor, bary = naive_matrices(V, F)
    np.testing.assert_allclose(L, L_ref, atol=1e-14)
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), vor, atol=1e-15)


# ------------------------------------------------------------------ identities and properties


@pytest.mark.parametrize("name", MESHES)
def test_vectorised_matches_naive_loop(name):
    V, F = MESHES[name]
    L_ref, vor, bary = naive_matrices(V, F)
    np.testing.assert_allclose(cotan_laplacian(V, F).toarray(), L_ref, atol=1e-11)
    np.testing.assert_allclose(mass_matrix(V, F).diagonal(), vor, rtol=1e-12)
    np.testing.assert_allclose(mass_matrix(V, F, kind="barycentric").diagonal(), bary, rtol=1e-12)
    np.testing.assert_allclose(vertex_areas(V, F), vor, rtol=1e-12)
    np.testing.assert_allclose(vertex_areas(V, F, "barycentric"), bary, rtol=1e-12)


@pytest.mark.parametrize("name", MESHES)
def test_unvalidated_calls_give_the_same_matrices(name):
    V, F = MESHES[name]
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    L_ref, vor, _ = naive_matrices(V, F)
    np.testing.assert_allclose(cotan_laplacian(V, F, validate=False).toarray(), L_ref, atol=1e-11)
    np.testing.assert_allclose(vertex_areas(V, F, validate=False), vor, rtol=1e-12)


@pytest.mark.parametrize("name", MESHES)
def test_laplacian_is_symmetric_psd_with_zero_row_sums(name):
    V, F = MESHES[name]
    L = cotan_laplacian(V, F)
    assert isinstance(L, sp.csr_matrix) and L.dtype == np.float64
    scale = abs(L).max()
    assert abs(L - L.T).max() <= 1e-15 * scale
    assert np.abs(L.sum(axis=1)).max() <= 1e-13 * scale
    assert np.linalg.eigvalsh(L.toarray())[0] >= -1e-12 * scale


def test_obtuse_mesh_really_has_obtuse_triangles_and_positive_off_diagonals():
    V, F = MESHES["obtuse"]
    assert (corner_cotangents(V, F)[0] < 0).any(axis=1).mean() > 0.2
    L = cotan_laplacian(V, F)
    off = L - sp.diags(L.diagonal())
    assert off.max() > 0  # some cotangent weights are negative, yet L stays PSD (above)


@pytest.mark.parametrize("kind", ["voronoi", "barycentric"])
@pytest.mark.parametrize("name", MESHES)
def test_mass_is_positive_diagonal_with_trace_equal_to_area(name, kind):
    V, F = MESHES[name]
    M = mass_matrix(V, F, kind=kind)
    assert isinstance(M, sp.csr_matrix) and M.nnz == len(V)
    assert np.all(M.diagonal() > 0)
    area = trimesh.Trimesh(V, F, process=False).area
    assert M.diagonal().sum() == pytest.approx(area, rel=1e-13)


def test_dirichlet_energy_of_a_linear_function_is_exact():
    # Piecewise-linear FEM is exact for linear u on a planar mesh: uᵀLu = |a|² area, and L u
    # vanishes at interior vertices (linear precision) — this fixes sign and factor of L.
    V, F = grid_patch(n_side=9, bump=0.0)
    V[:, 2] = 0.0
    a = np.array([0.7, -1.3, 0.0])
    u = V @ a
    L = cotan_laplacian(V, F)
    area = mass_matrix(V, F).diagonal().sum()
    assert u @ (L @ u) == pytest.approx(a @ a * area, rel=1e-12)
    boundary = np.any(np.abs(V[:, :2]) > 1 - 1e-9, axis=1)
    np.testing.assert_allclose((L @ u)[~boundary], 0.0, atol=1e-12)


def test_similarity_invariance():
    V, F = MESHES["obtuse"]
    R = scipy.spatial.transform.Rotation.from_rotvec([0.3, -1.1, 0.5]).as_matrix()
    W = 2.5 * V @ R.T + [1.0, -2.0, 3.0]
    np.testing.assert_allclose(cotan_laplacian(W, F).toarray(), cotan_laplacian(V, F).toarray(), atol=1e-12)
    np.testing.assert_allclose(mass_matrix(W, F).diagonal(), 2.5**2 * mass_matrix(V, F).diagonal(), rtol=1e-12)


# ------------------------------------------------------------------ libigl, an independent oracle


@pytest.mark.parametrize("name", MESHES)
def test_matches_libigl(name, igl):
    V, F = MESHES[name]
    L = cotan_laplacian(V, F)
    L_igl = -igl.cotmatrix(V, F)
    assert abs(L - L_igl).max() <= 1e-10 * abs(L_igl).max()
    M = mass_matrix(V, F)
    M_igl = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)
    assert abs(M - M_igl).max() <= 1e-10 * M_igl.diagonal().max()
    M_b = mass_matrix(V, F, kind="barycentric")
    M_igl_b = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC)
    assert abs(M_b - M_igl_b).max() <= 1e-10 * M_igl_b.diagonal().max()


# ------------------------------------------------------------------ input checks


@pytest.mark.parametrize(
    "V, F, message",
    [
        (np.zeros((3, 3)) + np.eye(3), np.array([[0, 1, 2, 0]]), r"faces must have shape \(m, 3\).*got \(1, 4\)"),
        (np.eye(3), np.array([[0, 1, 5]]), r"face 0 = \[0, 1, 5\] has an index outside \[0, 3\)"),
        (np.stack([np.eye(3)] * 2), np.array([[0, 1, 2]]), r"one mesh.*got \(2, 3, 3\)"),
    ],
    ids=["quad", "bad-index", "batched-vertices"],
)
def test_bad_input_is_refused(V, F, message):
    with pytest.raises(ValueError, match=message):
        cotan_laplacian(V, F)
    with pytest.raises(ValueError, match=message):
        mass_matrix(V, F)
    with pytest.raises(ValueError, match=message):
        vertex_areas(V, F)


def test_unknown_mass_kind_is_named():
    V, F = MESHES["icosphere"]
    with pytest.raises(ValueError, match=r"kind must be 'voronoi' or 'barycentric', got 'lumped'"):
        mass_matrix(V, F, kind="lumped")
    with pytest.raises(ValueError, match=r"kind must be 'voronoi' or 'barycentric', got 'lumped'"):
        vertex_areas(V, F, kind="lumped", validate=False)
