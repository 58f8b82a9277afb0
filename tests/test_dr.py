"""Deformation representation: exactness for similarities, rotations and scales, the polar rule for
reflections and half turns, agreement with a per-vertex loop and a least-squares oracle, the
low-pass behaviour and its refinement (plain and Anderson-accelerated), the projection of improper
stretches, and refusal of bad input (inconsistent winding included)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as la
import trimesh
from scipy.spatial.transform import Rotation

import dsm_lite.dr as dr_module
import dsm_lite.mesh as mesh_module
from conftest import grid_patch
from dsm_lite.datasets import synthetic_faces
from dsm_lite.dr import (
    DEFAULT_REFINE,
    STRETCH_FLOOR,
    DeformationRepresentation,
    WEIGHT_FLOOR,
    features_to_gradients,
    fit_weights,
    gradients_to_features,
    polar_decomposition,
)
from dsm_lite.laplacian import cotan_laplacian
from dsm_lite.mesh import align
from dsm_lite.spectral import SpectralBasis, default_k


def _load_loop_reference():
    """The per-vertex loop implementation lives with the benchmark that times it."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_dr.py"
    spec = importlib.util.spec_from_file_location("bench_dr", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.LoopDR


def relative(A, B):
    """max |A - B| relative to the spread of B."""
    return float(np.abs(A - B).max() / np.abs(B - B.mean(axis=-2, keepdims=True)).max())


def similarity(P, scale, rotvec, shift):
    return scale * P @ Rotation.from_rotvec(rotvec).as_matrix().T + np.asarray(shift)


def equilateral_grid(n_side):
    """A flat grid of equilateral triangles, unit edges, n_side × n_side vertices."""
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    V = np.column_stack([(i + 0.5 * (j % 2)).ravel(), (j * np.sqrt(3) / 2).ravel(), np.zeros(i.size)])
    index = np.arange(n_side * n_side).reshape(n_side, n_side)
    a, b = index[:-1, :-1], index[1:, :-1]
    c, d = index[1:, 1:], index[:-1, 1:]
    even = (np.arange(n_side - 1) % 2 == 0)[None, :]
    # Even rows split each quad along b-d, odd rows along a-c: the short diagonals.
    first = np.where(even[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    second = np.where(even[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
    return V, np.concatenate([first.reshape(-1, 3), second.reshape(-1, 3)])


def primitive(name):
    mesh = {
        "icosphere": lambda: trimesh.creation.icosphere(subdivisions=2),
        "box": lambda: trimesh.creation.box(extents=(1.0, 2.0, 0.5)),
        "cylinder": lambda: trimesh.creation.cylinder(radius=1.0, height=3.0, sections=16),
        "torus": lambda: trimesh.creation.torus(major_radius=1.0, minor_radius=0.3),
        "annulus": lambda: trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.4),
    }[name]()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def face():
    """Aligned synthetic faces at the default resolution, their mean and the default split."""
    ds = synthetic_faces()
    P, _ = align(ds.vertices)
    mean, F = P.mean(axis=0), ds.faces
    basis = SpectralBasis.from_mesh(mean, F, default_k(len(mean)))
    low, high = basis.split(P[:8] - mean)
    return P, mean, F, high + mean, DeformationRepresentation(mean, F)


@pytest.fixture(scope="module")
def patch_dr():
    V, F = grid_patch(n_side=12)
    return V, F, DeformationRepresentation(V, F)


# --------------------------------------------------------------------------------------------
# exact cases


def test_reference_encodes_to_zero_and_zero_decodes_to_reference(patch_dr):
    V, F, dr = patch_dr
    assert np.abs(dr.encode(V)).max() < 1e-13
    assert np.abs(dr.decode(np.zeros((len(V), 9))) - V).max() < 1e-13


def test_similarity_of_a_face_round_trips(face):
    _, mean, _, _, dr = face
    P = np.stack([similarity(mean, 1.0, [0, 0, 0], [0, 0, 0]),
                  similarity(mean, 2.5, [0.3, -1.2, 0.7], [10.0, -3.0, 2.0]),
                  similarity(mean, 0.01, [2.0, 1.0, -0.5], [0.0, 0.0, 100.0])])
    rec = dr.round_trip(P)
    for b in range(len(P)):
        assert relative(rec[b], P[b]) < 1e-10


@pytest.mark.parametrize("name", ["icosphere", "box", "cylinder", "torus", "annulus"])
def test_similarity_of_a_primitive_round_trips(name):
    V, F = primitive(name)
    dr = DeformationRepresentation(V, F)
    P = similarity(V, 3.0, [1.0, 2.0, -0.5], [4.0, 5.0, 6.0])
    assert relative(dr.round_trip(P), P) < 1e-10
    # decode alone puts the mesh at the reference's centroid
    rec = dr.decode(dr.encode(P))
    assert np.allclose(rec.mean(axis=0), V.mean(axis=0), atol=1e-12)


def test_rigid_rotation_encodes_its_rotation_vector(patch_dr):
    V, _, dr = patch_dr
    rotvec = np.array([0.4, -1.1, 0.8])
    f = dr.encode(similarity(V, 1.0, rotvec, [1.0, 2.0, 3.0]))
    assert np.abs(f[:, :3] - rotvec).max() < 1e-12
    assert np.abs(f[:, 3:]).max() < 1e-12


@pytest.mark.parametrize("s", [0.5, 1.0, 3.0])
def test_uniform_scale_encodes_as_pure_stretch(patch_dr, s):
    V, _, dr = patch_dr
    f = dr.encode(s * V - 7.0)
    assert np.abs(f[:, :3]).max() < 1e-12
    assert np.abs(f[:, 3:] - (s - 1.0) * np.array([1, 0, 0, 1, 0, 1])).max() < 1e-12


def test_translation_does_not_change_features(patch_dr):
    V, _, dr = patch_dr
    P = V + 0.05 * np.sin(3 * V[:, [1, 2, 0]])
    assert np.abs(dr.encode(P + [5.0, -2.0, 1.0]) - dr.encode(P)).max() < 1e-12


@pytest.mark.parametrize("angle", [np.pi - 1e-6, np.pi - 1e-9, np.pi])
def test_near_half_turn_of_the_whole_mesh(patch_dr, angle):
    V, _, dr = patch_dr
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    Q = Rotation.from_rotvec(angle * axis).as_matrix()
    P = V @ Q.T
    f = dr.encode(P)
    # at (or next to) a half turn the rotation vector is ±π·axis; the rotation itself is unique
    assert np.allclose(np.linalg.norm(f[:, :3], axis=1), angle, atol=1e-9)
    assert np.abs(Rotation.from_rotvec(f[:, :3]).as_matrix() - Q).max() < 1e-9
    assert np.abs(f[:, 3:]).max() < 1e-9
    assert relative(dr.round_trip(P), P) < 1e-9


def test_integrate_a_constant_gradient_gives_the_linear_map(patch_dr):
    V, _, dr = patch_dr
    A = 1.7 * Rotation.from_rotvec([0.2, 0.3, -0.4]).as_matrix()
    P = dr.integrate(np.broadcast_to(A, (len(V), 3, 3)), centroid=[1.0, 2.0, 3.0])
    expected = (V - V.mean(axis=0)) @ A.T + [1.0, 2.0, 3.0]
    assert np.abs(P - expected).max() < 1e-12


# --------------------------------------------------------------------------------------------
# polar decomposition, reflections, half turns


def random_matrices(rng, count=2000):
    T = rng.standard_normal((count, 3, 3))
    T[: count // 4] = np.eye(3) + 0.05 * rng.standard_normal((count // 4, 3, 3))     # typical DR
    T[count // 4: count // 2] *= rng.uniform(1e-3, 1e3, (count // 4, 1, 1))           # any scale
    U, _, Vt = np.linalg.svd(rng.standard_normal((50, 3, 3)))
    T[-50:] = U @ (np.array([1.0, 1e-4, 1e-9])[:, None] * Vt)                          # nearly singular
    return T


def test_polar_decomposition_factors():
    rng = np.random.default_rng(0)
    T = random_matrices(rng)
    R, S = polar_decomposition(T)
    scale = np.linalg.norm(T, axis=(1, 2))[:, None, None]
    assert (np.abs(R @ S - T) / scale).max() < 1e-13
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-13
    assert np.abs(np.linalg.det(R) - 1.0).max() < 1e-13
    assert np.abs(S - np.swapaxes(S, 1, 2)).max() < 1e-13 * scale.max()
    negative = (np.linalg.eigvalsh(S) < 0).sum(axis=1)
    det = np.linalg.det(T)
    assert det.min() < 0 < det.max()
    assert np.array_equal(negative, (det < 0).astype(int))


def test_polar_decomposition_agrees_with_scipy_where_det_is_positive():
    T = random_matrices(np.random.default_rng(1), 400)
    T = T[(np.linalg.det(T) > 0) & (np.linalg.cond(T) < 1e6)]
    R, S = polar_decomposition(T)
    for t, r, s in zip(T, R, S):
        u, p = la.polar(t)
        assert np.abs(r - u).max() < 1e-9
        assert np.abs(s - p).max() < 1e-12 * np.linalg.norm(t)


def test_reflection_moves_into_the_stretch():
    Q = np.diag([1.0, 1.0, -1.0]) * 2.0
    R, S = polar_decomposition(Q)
    assert np.allclose(R, np.eye(3)) and np.allclose(S, Q)
    T = Rotation.from_rotvec([0.5, 0.1, -0.2]).as_matrix() @ np.diag([3.0, 2.0, -1.0])
    R, S = polar_decomposition(T)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(np.sort(np.linalg.eigvalsh(S)), [-1.0, 2.0, 3.0])


def test_gradients_round_trip_through_features():
    rng = np.random.default_rng(2)
    T = random_matrices(rng)[:-50]
    half_turns = Rotation.from_rotvec(np.pi * np.array([[0, 0, 1.0], [1, 1, 0] / np.sqrt(2), [0.6, 0.8, 0]])
                                      ).as_matrix() @ np.diag([1.1, 0.9, 1.0])
    T = np.concatenate([T, half_turns, -half_turns])
    scale = np.linalg.norm(T, axis=(1, 2))[:, None, None]
    f = gradients_to_features(T)
    assert f.shape == (len(T), 9)
    assert (np.abs(features_to_gradients(f) - T) / scale).max() < 1e-12
    assert np.linalg.norm(f[:, :3], axis=1).max() <= np.pi + 1e-12


def test_rotation_features_are_exact_up_to_and_near_a_half_turn():
    rng = np.random.default_rng(9)
    axes = rng.standard_normal((600, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 300), np.pi - 10.0 ** -rng.uniform(3, 12, 200),
                             10.0 ** -rng.uniform(3, 12, 99), [0.0]])
    Q = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    ours = gradients_to_features(Q)[:, :3]
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), angles, atol=1e-9)
    far = angles < np.pi - 1e-6
    np.testing.assert_allclose(ours[far], (axes * angles[:, None])[far], atol=1e-9)
    # next to a half turn the axis sign is a matter of rounding: compare the rotations
    assert np.abs(Rotation.from_rotvec(ours).as_matrix() - Q).max() < 1e-12
    assert np.all(ours[-1] == 0.0)


@pytest.fixture(scope="module")
def mirrored_cone():
    """A trimesh cone, its DR, and the cone mirrored in x."""
    mesh = trimesh.creation.cone(radius=1.0, height=3.0, sections=8)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return V, DeformationRepresentation(V, F), V * [-1.0, 1.0, 1.0]


def test_mirrored_cone_tip_has_negative_determinant(mirrored_cone):
    V, dr, mirrored = mirrored_cone
    T = dr.deformation_gradients(mirrored)
    tip = int(np.argmax(V[:, 2]))
    assert np.linalg.det(T[tip]) < 0           # the edges outweigh the flipped normal at the tip
    f = dr.encode(mirrored)
    _, S = polar_decomposition(T[tip])
    assert (np.linalg.eigvalsh(S) < 0).sum() == 1
    assert np.abs(features_to_gradients(f) - T).max() < 1e-12
    assert np.isfinite(dr.decode(f, refine=2)).all()


def test_mirrored_flat_mesh_encodes_as_a_half_turn_and_round_trips():
    V, F = grid_patch(n_side=10, bump=0.0)
    V[:, 2] = 0.0
    dr = DeformationRepresentation(V, F)
    mirrored = V * [-1.0, 1.0, 1.0]             # flips every face normal of the shared faces
    f = dr.encode(mirrored)
    half_turn_about_y = Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix()
    assert np.abs(Rotation.from_rotvec(f[:, :3]).as_matrix() - half_turn_about_y).max() < 1e-10
    assert relative(dr.round_trip(mirrored), mirrored) < 1e-10


# --------------------------------------------------------------------------------------------
# independent references


def loop_weights(V, F):
    """Edges and DR weights computed from scratch, one face and one corner at a time: the cotangent
    of each corner's angle, half of it on the opposite edge, then ``max(|w|, WEIGHT_FLOOR·mean|w|)``."""
    w = {}
    for face in F.tolist():
        for c in range(3):
            o, i, j = face[c], face[(c + 1) % 3], face[(c + 2) % 3]
            u, v = V[i] - V[o], V[j] - V[o]
            cot = np.dot(u, v) / np.linalg.norm(np.cross(u, v))
            key = (min(i, j), max(i, j))
            w[key] = w.get(key, 0.0) + 0.5 * cot
    edges = np.array(sorted(w))
    c = np.abs([w[tuple(e)] for e in edges.tolist()])
    return edges, np.maximum(c, WEIGHT_FLOOR * c.mean())


def test_encode_matches_a_per_vertex_loop(patch_dr):
    rng = np.random.default_rng(3)
    V, F, dr = patch_dr
    LoopDR = _load_loop_reference()
    edges, weights = loop_weights(V, F)
    loop = LoopDR(V, F, edges, weights, dr.normal_weight)
    P = V + 0.03 * rng.standard_normal(V.shape) + 0.2 * np.sin(2 * V[:, [1, 2, 0]])
    assert np.abs(loop.encode(P) - dr.encode(P)).max() < 1e-12
    f = dr.encode(P)
    assert np.abs(loop.decode(f) - dr.decode(f, refine=0)).max() < 1e-12


def test_decode_solves_the_weighted_least_squares_problem(patch_dr):
    rng = np.random.default_rng(4)
    V, F, dr = patch_dr
    f = 0.1 * rng.standard_normal((len(V), 9))
    T = features_to_gradients(f)
    _, S = polar_decomposition(T)
    assert np.linalg.eigvalsh(S).min() > STRETCH_FLOOR     # decoded as given, not projected
    # Dense oracle: rows sqrt(c_ij) [(p'_i - p'_j) - (T_i + T_j)/2 (p_i - p_j)] for every edge.
    i, j = dr.edges.T
    w = np.sqrt(dr.weights)
    D = np.zeros((len(i), len(V)))
    D[np.arange(len(i)), i], D[np.arange(len(i)), j] = w, -w
    target = w[:, None] * np.einsum("eab,eb->ea", 0.5 * (T[i] + T[j]), V[i] - V[j])
    x = np.linalg.lstsq(D, target, rcond=None)[0]
    x += V.mean(axis=0) - x.mean(axis=0)
    assert np.abs(dr.decode(f, refine=0) - x).max() < 1e-10


def quad_grid(n_side, shift, height):
    """Rows shifted by ``shift`` on alternate rows, every quad split along its a-c diagonal."""
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    V = np.column_stack([(i + shift * (j % 2)).ravel(), (height * j).ravel(), np.zeros(i.size)])
    index = np.arange(n_side * n_side).reshape(n_side, n_side)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return V, F


@pytest.mark.parametrize("shift, height, expect", [(0.5, np.sqrt(3) / 2, "negative"), (0.0, 1.0, "zero")])
def test_fit_weights_are_absolute_cotangent_weights_with_a_floor(shift, height, expect):
    # shifted rows: the a-c diagonal of even rows faces two 120° angles, w = -1/sqrt(3);
    # a square grid: each diagonal faces two right angles, w = 0
    V, F = quad_grid(8, shift, height)
    V[:, 2] = 0.1 * np.sin(V[:, 0]) * np.cos(V[:, 1])
    edges, c = fit_weights(V, F)
    w = -np.asarray(cotan_laplacian(V, F)[edges[:, 0], edges[:, 1]]).ravel()
    if expect == "negative":
        assert (w < -0.5).sum() > 10
    else:
        assert (np.abs(w) < 1e-2).sum() > 10
    floor = WEIGHT_FLOOR * np.abs(w).mean()
    assert np.allclose(c, np.maximum(np.abs(w), floor), rtol=1e-14, atol=0)
    assert c.min() >= floor
    dr = DeformationRepresentation(V, F)
    assert np.abs(dr.laplacian @ np.ones(len(V))).max() < 1e-12
    assert np.linalg.eigvalsh(dr.laplacian.toarray())[1] > 0
    P = similarity(V, 1.3, [0.1, 0.2, 0.3], [1.0, 0.0, 0.0])
    assert relative(dr.round_trip(P), P) < 1e-10


def test_banded_and_sparse_lu_solvers_agree(patch_dr, monkeypatch):
    rng = np.random.default_rng(6)
    V, F, dr = patch_dr
    monkeypatch.setattr(dr_module, "_BANDED_MAX_ENTRIES", 0)
    lu = DeformationRepresentation(V, F)
    f = 0.1 * rng.standard_normal((3, len(V), 9))
    assert np.abs(lu.decode(f, refine=0) - dr.decode(f, refine=0)).max() < 1e-12


def test_batches_of_any_shape_match_single_meshes(patch_dr):
    rng = np.random.default_rng(7)
    V, _, dr = patch_dr
    P = V + 0.05 * rng.standard_normal((2, 3) + V.shape)
    f = dr.encode(P)
    assert f.shape == (2, 3, len(V), 9)
    assert np.abs(f[1, 2] - dr.encode(P[1, 2])).max() < 1e-14
    rec = dr.decode(f, refine=1, centroid=P.mean(axis=-2))
    assert rec.shape == P.shape
    assert np.abs(rec[0, 1] - dr.decode(f[0, 1], refine=1, centroid=P[0, 1].mean(axis=0))).max() < 1e-13
    T = dr.deformation_gradients(P)
    assert T.shape == (2, 3, len(V), 3, 3)
    assert np.abs(gradients_to_features(T) - f).max() < 1e-14


def test_chunked_batches_match_one_chunk(patch_dr, monkeypatch):
    rng = np.random.default_rng(8)
    V, _, dr = patch_dr
    P = V + 0.05 * rng.standard_normal((5,) + V.shape)
    f, rec = dr.encode(P), dr.decode(dr.encode(P), refine=1)
    monkeypatch.setattr(dr_module, "_CHUNK_VERTICES", 2 * len(V))   # two meshes per chunk
    assert np.abs(dr.encode(P) - f).max() < 1e-15
    assert np.abs(dr.decode(f, refine=1) - rec).max() < 1e-14


# --------------------------------------------------------------------------------------------
# low-pass behaviour and refinement


def test_transfer_function_on_an_equilateral_grid():
    V, F = equilateral_grid(40)
    dr = DeformationRepresentation(V, F)
    inner = np.all((V[:, :2] > 8) & (V[:, :2] < V[:, :2].max(axis=0) - 8), axis=1)

    def loss(wavelength, refine):
        P = V.copy()
        P[:, 2] = 0.02 * np.sin(2 * np.pi * V[:, 0] / wavelength)
        error = dr.round_trip(P, refine=refine) - P
        return np.linalg.norm(error[inner]) / np.linalg.norm((P - V)[inner])

    # measured 0.39 / 0.11 / 0.018 plain; 0.023 / 1e-4 / 1e-7 after 3 steps
    assert 0.3 < loss(4, 0) < 0.5
    assert 0.05 < loss(8, 0) < 0.2
    assert loss(20, 0) < 0.03
    assert loss(4, 3) < 0.05
    assert loss(8, 3) < 1e-3


@pytest.mark.parametrize("seed, jitter", [(0, 0.25), (1, 0.4)])
def test_refinement_contracts_every_mode(seed, jitter):
    """The Jacobian of the round trip at the reference has eigenvalues g with |1 - g| < 1, so the
    fixed-point refinement converges (slowly where g is small)."""
    V, F = grid_patch(n_side=10, jitter=jitter, seed=seed)
    dr = DeformationRepresentation(V, F)
    n, eps = len(V), 1e-7
    P = np.repeat(V[None], 3 * n, axis=0)
    P.reshape(3 * n, 3 * n)[np.arange(3 * n), np.arange(3 * n)] += eps
    G = (dr.round_trip(P, refine=0) - V).reshape(3 * n, 3 * n).T / eps
    g = np.linalg.eigvals(G)
    # measured: real parts in [0.03, 1], imaginary parts below 0.003
    assert g.real.min() > 0.01 and g.real.max() < 1 + 1e-5
    assert np.abs(1 - g).max() < 1


def test_decode_and_round_trip_refine_by_default(patch_dr):
    V, _, dr = patch_dr
    P = V + 0.2 * np.sin(2 * V[:, [1, 2, 0]])
    f = dr.encode(P)
    assert DEFAULT_REFINE > 0
    assert np.array_equal(dr.decode(f), dr.decode(f, refine=DEFAULT_REFINE))
    assert not np.allclose(dr.decode(f), dr.decode(f, refine=0), rtol=0, atol=1e-9)
    assert np.array_equal(dr.round_trip(P), dr.round_trip(P, refine=DEFAULT_REFINE))


def test_high_band_of_the_faces_round_trips_with_refinement(face):
    _, mean, _, high, dr = face
    f = dr.encode(high)
    centroid = high.mean(axis=1)
    errors = [np.linalg.norm(dr.decode(f, refine=r, centroid=centroid) - high) / np.linalg.norm(high - mean)
              for r in (0, 1, 3, 5)]
    # measured 23.2 %, 8.7 %, 3.0 %, 1.7 % on these 8 faces (one of them with the jaw half open)
    assert errors[0] > 0.1                     # the plain inverse damps the details
    assert np.all(np.diff(errors) < 0)
    assert errors[-1] < 0.02


# --------------------------------------------------------------------------------------------
# stretches that are not positive definite


def hand_projected(f, vertices):
    """``f`` (n, 9) with the stretch of each of ``vertices`` replaced by Q max(Λ, STRETCH_FLOOR) Qᵀ."""
    g = f.copy()
    for v in np.atleast_1d(vertices):
        S = np.eye(3)
        S[np.triu_indices(3)] += f[v, 3:]
        S = np.triu(S) + np.triu(S, 1).T
        lam, Q = np.linalg.eigh(S)
        g[v, 3:] = (Q @ np.diag(np.maximum(lam, STRETCH_FLOOR)) @ Q.T - np.eye(3))[np.triu_indices(3)]
    return g


@pytest.mark.parametrize("eigenvalues", [(1.2, 0.9, -0.3), (1.0, 1.0, 0.0), (-0.5, -0.2, 0.8)],
                         ids=["indefinite", "singular", "two-negative"])
def test_improper_stretches_are_projected_before_integrating(patch_dr, eigenvalues):
    rng = np.random.default_rng(10)
    V, _, dr = patch_dr
    f = 0.05 * rng.standard_normal((len(V), 9))
    Q = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    f[17, 3:] = (Q @ np.diag(eigenvalues) @ Q.T - np.eye(3))[np.triu_indices(3)]   # as a network might
    expected = hand_projected(f, 17)
    assert np.abs(expected - f).max() > 5e-3 and np.array_equal(np.delete(expected, 17, 0), np.delete(f, 17, 0))
    T = features_to_gradients(expected)
    assert np.abs(dr.decode(f, refine=0) - dr.integrate(T)).max() < 1e-13
    assert np.abs(dr.decode(f, refine=2) - dr.decode(expected, refine=2)).max() < 1e-13


def test_proper_stretches_decode_unchanged(patch_dr):
    rng = np.random.default_rng(11)
    V, _, dr = patch_dr
    f = 0.05 * rng.standard_normal((2, len(V), 9))
    assert np.abs(dr.decode(f, refine=0) - dr.integrate(features_to_gradients(f))).max() < 1e-13


def test_the_mirrored_cone_tip_decodes_with_its_stretch_projected(mirrored_cone):
    _, dr, mirrored = mirrored_cone
    f = dr.encode(mirrored)
    _, S = polar_decomposition(dr.deformation_gradients(mirrored))
    improper = np.flatnonzero(np.linalg.eigvalsh(S)[:, 0] < 0)
    assert len(improper) == 9                  # the tip and the rim; the flat base's centre is a half turn
    expected = dr.integrate(features_to_gradients(hand_projected(f, improper)))
    assert np.abs(dr.decode(f, refine=0) - expected).max() < 1e-13


def full_re_encoding(T):
    """What a refinement step's dec(enc(x)) integrates, the long way: polar, features, projection, back."""
    return features_to_gradients(dr_module._proper_stretch(gradients_to_features(T)))


def test_re_encoding_shortcut_equals_the_full_feature_round_trip():
    rng = np.random.default_rng(12)
    Q = Rotation.random(600, random_state=13).as_matrix()
    sigma = rng.uniform(0.5, 1.5, (600, 3))
    sigma[:100, 2] *= -1                                        # mirrored
    sigma[100:200, 2] = rng.uniform(0.0, 2 * STRETCH_FLOOR, 100)  # nearly singular, about the floor
    sigma[200:220] = STRETCH_FLOOR * np.array([1.0, 1.0, 1.0 - 1e-9])   # just below the floor
    W = Rotation.random(600, random_state=14).as_matrix()
    T = (Q * sigma[:, None, :]) @ W
    fast, slow = dr_module._re_encoded_gradients(T), full_re_encoding(T)
    assert np.abs(fast - slow).max() < 1e-12
    changed = ~np.isclose(slow, T, rtol=0, atol=1e-12).all(axis=(1, 2))
    assert changed[:100].all() and not changed[220:].any()      # only the improper ones are projected
    assert np.shares_memory(dr_module._re_encoded_gradients(T[300:]), T[300:])   # nothing to do: no copy


def test_refinement_equals_the_fixed_point_iteration_written_out(face):
    _, mean, _, high, dr = face
    rng = np.random.default_rng(15)
    f = dr.encode(high[:2]) + rng.standard_normal((2, len(mean), 9))   # wild, as an untrained network's
    target = dr.decode(f, refine=0)
    x = target
    for _ in range(3):
        x = x + (target - dr.decode(dr.encode(x), refine=0))
    assert relative(dr.decode(f, refine=3), x) < 1e-12
    T = dr.deformation_gradients(x)
    assert (~np.isclose(full_re_encoding(T), T, rtol=0, atol=1e-9).all(axis=(-1, -2))).sum() > 100   # mirrored fits


# --------------------------------------------------------------------------------------------
# Anderson-accelerated refinement


def anderson_written_out(dr, f, refine, memory):
    """Type-II Anderson on x <- x + dec(f) - dec(enc(x)), the long way: one mesh at a time, full
    feature round trips, the whole history kept and the least squares solved by lstsq."""
    out = []
    for g in f:
        target = dr.decode(g, refine=0)
        x, R, G = target, [], []
        for k in range(refine):
            r = target - dr.decode(dr.encode(x), refine=0)
            R.append(r.ravel())
            G.append((x + r).ravel())
            if k == 0:
                x = x + r
                continue
            dR = np.diff(np.array(R[-memory - 1:]), axis=0).T       # (3n, min(k, memory))
            dG = np.diff(np.array(G[-memory - 1:]), axis=0).T
            gamma = np.linalg.lstsq(dR, R[-1], rcond=None)[0]
            x = (G[-1] - dG @ gamma).reshape(x.shape)
        out.append(x)
    return np.array(out)


@pytest.mark.parametrize("memory", [1, 2, 3])
def test_anderson_equals_the_iteration_written_out(face, memory):
    _, mean, _, high, dr = face
    rng = np.random.default_rng(16)
    f = dr.encode(high[:2]) + rng.standard_normal((2, len(mean), 9))   # wild, as an untrained network's
    x = dr.decode(f, refine=4, anderson=memory)
    assert relative(x, anderson_written_out(dr, f, 4, memory)) < 1e-10      # measured 1e-11 to 2e-11
    T = dr.deformation_gradients(x)
    assert (~np.isclose(full_re_encoding(T), T, rtol=0, atol=1e-9).all(axis=(-1, -2))).sum() > 100   # mirrored fits


def test_anderson_converges_to_the_plain_iterations_fixed_point():
    """Features with no exact preimage (noisy, as a network's are): the plain iteration needs
    hundreds of steps on a jittered grid, the accelerated one reaches the same point in 40."""
    V, F = grid_patch(n_side=8)
    dr = DeformationRepresentation(V, F)
    rng = np.random.default_rng(3)
    f = dr.encode(V + 0.2 * np.sin(2 * V[:, [1, 2, 0]])) + 0.05 * rng.standard_normal((len(V), 9))
    fixed = dr.decode(f, refine=1000)
    assert relative(dr.decode(f, refine=500), fixed) < 1e-10        # converged
    # measured: plain 1.2e-3 after 40 steps; memory 1, 2, 3: 2e-5, 2.5e-6, 4e-7; 1e-10 at memory 3, 80 steps
    assert relative(dr.decode(f, refine=40), fixed) > 5e-4
    for memory in (1, 2, 3):
        assert relative(dr.decode(f, refine=40, anderson=memory), fixed) < 1e-4
    assert relative(dr.decode(f, refine=40, anderson=3), fixed) < 1e-6
    assert relative(dr.decode(f, refine=80, anderson=3), fixed) < 1e-8


def test_anderson_lowers_the_high_band_error_at_equal_steps(face):
    _, mean, _, high, dr = face
    f = dr.encode(high)
    centroid = high.mean(axis=1)

    def error(refine, anderson):
        return np.linalg.norm(dr.decode(f, refine=refine, centroid=centroid, anderson=anderson) - high) / \
            np.linalg.norm(high - mean)

    plain = np.array([error(r, 0) for r in (2, 3, 5)])
    # measured on these 8 faces: plain 4.6 %, 3.0 %, 1.7 %; memory 2 3.6 %, 2.0 %, 1.1 %
    for memory in (2, 3):
        accelerated = np.array([error(r, memory) for r in (2, 3, 5)])
        assert np.all(accelerated < 0.85 * plain)
        assert accelerated[-1] < 0.75 * plain[-1]
        assert accelerated[1] < 0.7 * plain[1] and accelerated[-1] < 0.013


def test_anderson_leaves_refine_0_and_1_and_the_default_unchanged(patch_dr):
    V, _, dr = patch_dr
    P = V + 0.2 * np.sin(2 * V[:, [1, 2, 0]])
    f = dr.encode(P)
    for refine in (0, 1):          # no history yet: the plain step
        assert np.array_equal(dr.decode(f, refine=refine, anderson=3), dr.decode(f, refine=refine))
    assert np.array_equal(dr.decode(f, anderson=0), dr.decode(f))
    assert np.array_equal(dr.round_trip(P, anderson=0), dr.round_trip(P))
    assert not np.allclose(dr.decode(f, anderson=2), dr.decode(f), rtol=0, atol=1e-9)
    assert np.array_equal(dr.round_trip(P, refine=3, anderson=2),
                          dr.decode(f, refine=3, centroid=P.mean(axis=0), anderson=2))


def test_anderson_decodes_each_mesh_of_a_batch_on_its_own(patch_dr, monkeypatch):
    rng = np.random.default_rng(9)
    V, _, dr = patch_dr
    P = V + 0.05 * rng.standard_normal((2, 3) + V.shape)
    P[1, 1] = V                                     # already the fixed point: zero residuals
    f = dr.encode(P)
    rec = dr.decode(f, refine=4, anderson=2)
    assert np.abs(rec[0, 2] - dr.decode(f[0, 2], refine=4, anderson=2)).max() < 1e-13
    assert np.abs(rec[1, 1] - V).max() < 1e-13
    monkeypatch.setattr(dr_module, "_CHUNK_VERTICES", 2 * len(V))   # two meshes per chunk
    assert np.abs(dr.decode(f, refine=4, anderson=2) - rec).max() < 1e-14


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_are_refused_with_clear_messages(patch_dr):
    V, F, dr = patch_dr
    n = len(V)
    with pytest.raises(ValueError, match=r"features must have shape \(\.\.\., 144, 9\), got \(144, 8\)"):
        dr.decode(np.zeros((n, 8)))
    with pytest.raises(ValueError, match="features has 143 vertices but the reference has 144"):
        dr.decode(np.zeros((n - 1, 9)))
    bad = np.zeros((2, n, 9))
    bad[1, 5, 3] = np.nan
    with pytest.raises(ValueError, match=r"features must be finite, got nan at index \(1, 5, 3\)"):
        dr.decode(bad)
    with pytest.raises(ValueError, match="P has 145 vertices but the reference has 144"):
        dr.encode(np.zeros((n + 1, 3)))
    with pytest.raises(ValueError, match=r"P must have shape \(\.\.\., 144, 3\), got \(144,\)"):
        dr.encode(np.zeros(n))
    P = V.copy()
    P[7, 1] = np.inf
    with pytest.raises(ValueError, match="P must be finite"):
        dr.encode(P)
    for refine in (-1, 1.5, True):
        with pytest.raises(ValueError, match="refine must be an integer >= 0"):
            dr.decode(np.zeros((n, 9)), refine=refine)
    for anderson in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match=f"anderson must be an integer >= 0, got {anderson!r}"):
            dr.decode(np.zeros((n, 9)), anderson=anderson)
    with pytest.raises(ValueError, match="anderson must be an integer >= 0, got -2"):
        dr.round_trip(V, anderson=-2)
    with pytest.raises(ValueError, match="centroid must have shape"):
        dr.decode(np.zeros((2, n, 9)), centroid=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"T must have shape \(\.\.\., 3, 3\)"):
        polar_decomposition(np.zeros((4, 2, 2)))


def test_an_inconsistently_wound_face_is_refused(face):
    _, mean, F, _, _ = face
    rng = np.random.default_rng(12)
    flipped = np.sort(rng.choice(len(F), len(F) // 20, replace=False))     # 5 % of the faces
    G = F.copy()
    G[flipped] = G[flipped][:, [0, 2, 1]]
    with pytest.raises(ValueError, match=rf"not consistently wound: face {flipped[0]} = "
                                         rf"\[{', '.join(map(str, G[flipped[0]]))}\] .*"
                                         rf"{len(flipped)} of {len(F)} faces .* fix_winding"):
        DeformationRepresentation(mean, G)


def test_the_winding_check_runs_once_per_connectivity(patch_dr, monkeypatch):
    V, F, _ = patch_dr
    calls = []
    check = mesh_module.check_consistent_winding
    monkeypatch.setattr(mesh_module, "check_consistent_winding", lambda faces: calls.append(1) or check(faces))
    dr = DeformationRepresentation(V, F)
    assert len(calls) == 1
    P = V + 0.01 * np.sin(3 * V[:, [1, 2, 0]])
    dr.decode(dr.encode(np.stack([P, V])))
    dr.round_trip(P)
    dr.deformation_gradients(P)
    assert len(calls) == 1                       # encodes and decodes trust the checked faces


def test_bad_reference_meshes_are_refused():
    V, F = grid_patch(n_side=6)
    with pytest.raises(ValueError, match="faces must have shape"):
        DeformationRepresentation(V, F[:, :2])
    with pytest.raises(ValueError, match="vertex 36 is in no face"):
        DeformationRepresentation(np.vstack([V, [[5.0, 5.0, 5.0]]]), F)
    two = np.vstack([V, V + [10.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="2 connected components"):
        DeformationRepresentation(two, np.vstack([F, F + len(V)]))
    with pytest.raises(ValueError, match=r"V_ref must have shape \(n, 3\)"):
        DeformationRepresentation(np.stack([V, V]), F)
    with pytest.raises(ValueError, match="normal_weight must be positive"):
        DeformationRepresentation(V, F, normal_weight=0.0)
