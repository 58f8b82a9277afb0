"""L1 error and DAME: hand-computed values, identities and invariances, a per-edge loop and
trimesh's unsigned dihedral angles as references, maps for pictures, and refusal of bad input."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from conftest import grid_patch
from dsm_lite.mesh import edge_face_counts
from dsm_lite.metrics import (
    MASKING_MAX,
    MASKING_Z,
    DameMetric,
    dame,
    dame_edge_map,
    dame_vertex_map,
    l1_error,
    masking,
)

# A four-triangle fan over the rectangle (±1, 0), (0, ±2) with its apex at height h. Every face
# normal is ∝ (±h b, ±h a, a b) with a = 1, b = 2, so at h = 1 each has length 3 and the dihedral
# angles across the spokes are arccos(7/9) (towards the short half-axis, x) and arccos(1/9) (the
# long one, y); all four faces have area 3/2, so the area weights are equal.
FAN = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
THETA_X, THETA_Y = np.arccos(7 / 9), np.arccos(1 / 9)


def fan(h):
    return np.array([[0, 0, h], [1, 0, 0], [0, 2, 0], [-1, 0, 0], [0, -2, 0]], dtype=float)


def perturbed_patch(seed=0, amplitude=0.02):
    V, F = grid_patch(n_side=10, seed=seed)
    rng = np.random.default_rng(seed)
    return V, V + amplitude * rng.standard_normal(V.shape), F


def loop_dame(P_ref, P, F):
    """DAME edge by edge from face normals, as the formula reads (independent of the vectorised code)."""
    def normal(Q, f):
        a, b, c = Q[F[f]]
        n = np.cross(b - a, c - a)
        return n / np.linalg.norm(n)

    def area(Q, f):
        a, b, c = Q[F[f]]
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a))

    runs = {}
    for f, face in enumerate(F.tolist()):
        for k in range(3):
            runs[(face[k], face[(k + 1) % 3])] = f
    total, weight = 0.0, 0.0
    for (a, b), f0 in runs.items():
        f1 = runs.get((b, a))
        if f1 is None or a > b:                        # a boundary edge, or seen from (b, a)
            continue

        def angle(Q):
            e = (Q[b] - Q[a]) / np.linalg.norm(Q[b] - Q[a])
            n0, n1 = normal(Q, f0), normal(Q, f1)
            return np.arctan2(e @ np.cross(n0, n1), n0 @ n1)

        theta_ref, theta = angle(P_ref), angle(P)
        diff = (theta - theta_ref + np.pi) % (2 * np.pi) - np.pi
        w = 0.5 * (area(P_ref, f0) + area(P_ref, f1))
        total += abs(diff) * np.exp((MASKING_Z * theta_ref) ** 2) * w
        weight += w
    return total / weight


# --------------------------------------------------------------------------------------------
# hand-computed values


def test_masking_constants():
    assert MASKING_MAX == pytest.approx(100 / np.pi)
    assert MASKING_Z == pytest.approx(np.sqrt(np.log(100 / np.pi)) / np.pi)
    assert masking(0.0) == 1.0
    assert masking(np.pi) == pytest.approx(100 / np.pi)
    assert masking(-np.pi) == pytest.approx(100 / np.pi)


def test_dihedral_angles_of_the_fan_by_hand():
    metric = DameMetric(FAN)
    assert len(metric.edges) == 4                     # the four spokes; the rim is boundary
    theta = metric.dihedral_angles(fan(1.0))
    towards_x = np.isin(metric.edges, [1, 3]).any(axis=1)
    assert np.allclose(np.abs(theta[towards_x]), THETA_X)
    assert np.allclose(np.abs(theta[~towards_x]), THETA_Y)
    # spoke 0 -> 1 runs that way in face 0 (normal (2, 1, 2)/3); face 3 has normal (2, -1, 2)/3:
    # ê·(n0 × n1) = (1, 0, -1)/√2 · (4, 0, -4)/9 > 0, so convex edges are positive
    assert np.all(theta > 0)
    assert np.allclose(metric.dihedral_angles(fan(-1.0)), -theta)  # folded the other way
    assert np.allclose(metric.dihedral_angles(fan(0.0)), 0.0)


def test_dame_of_the_fan_by_hand():
    mx, my = np.exp((MASKING_Z * THETA_X) ** 2), np.exp((MASKING_Z * THETA_Y) ** 2)
    # reference folded, compared mesh flat: masking by the reference's angles, equal weights
    assert dame(fan(1.0), fan(0.0), FAN) == pytest.approx((THETA_X * mx + THETA_Y * my) / 2, rel=1e-14)
    # reference flat: no masking
    assert dame(fan(0.0), fan(1.0), FAN) == pytest.approx((THETA_X + THETA_Y) / 2, rel=1e-14)
    # folded up against folded down: oriented angles differ by twice the fold
    assert dame(fan(1.0), fan(-1.0), FAN) == pytest.approx(THETA_X * mx + THETA_Y * my, rel=1e-14)


def test_dame_of_a_hinge_by_hand():
    # two right triangles sharing the edge (0, 1) along x; the second one is rotated about the
    # edge by phi, so the only interior edge has dihedral angle ±phi
    phi = 0.3
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
    folded = flat.copy()
    folded[3] = [0, -np.cos(phi), np.sin(phi)]
    F = np.array([[0, 1, 2], [1, 0, 3]])
    assert dame(flat, folded, F) == pytest.approx(phi, rel=1e-14)
    assert dame(folded, flat, F) == pytest.approx(phi * np.exp((MASKING_Z * phi) ** 2), rel=1e-14)


def test_l1_error_by_hand():
    P = np.zeros((2, 3))
    Q = np.array([[1.0, -2.0, 0.0], [0.0, 0.0, 3.0]])
    assert l1_error(P, Q) == pytest.approx(1.0)
    batch = np.stack([Q, 2 * Q, 0 * Q])
    assert np.allclose(l1_error(P, batch), [1.0, 2.0, 0.0])
    assert l1_error(P, batch, reduce="all") == pytest.approx(1.0)
    assert isinstance(l1_error(P, Q), float)


# --------------------------------------------------------------------------------------------
# identities, invariances, references


def test_identical_meshes_have_zero_dame():
    V, P, F = perturbed_patch()
    assert dame(V, V, F) == 0.0
    assert np.all(dame(np.stack([V, P]), np.stack([V, P]), F) == 0.0)
    assert np.all(dame_vertex_map(P, P, F) == 0.0)


def test_dame_is_invariant_to_rigid_motion_and_uniform_scale_of_both():
    V, P, F = perturbed_patch(seed=1, amplitude=0.05)
    value = dame(V, P, F)
    assert value > 0
    Q = Rotation.from_rotvec([0.7, -0.2, 1.9]).as_matrix()
    for s in (1.0, 0.01, 250.0):
        moved = lambda X: s * X @ Q.T + [3.0, -1.0, 8.0]
        assert dame(moved(V), moved(P), F) == pytest.approx(value, rel=1e-10)


def test_dame_matches_a_loop_over_edges():
    V, P, F = perturbed_patch(seed=2, amplitude=0.05)
    assert dame(V, P, F) == pytest.approx(loop_dame(V, P, F), rel=1e-12)
    assert dame(P, V, F) == pytest.approx(loop_dame(P, V, F), rel=1e-12)


def test_unsigned_dihedral_angles_match_trimesh():
    V, P, F = perturbed_patch(seed=3, amplitude=0.05)
    mesh = trimesh.Trimesh(P, F, process=False)
    metric = DameMetric(F)
    theta = metric.dihedral_angles(P)
    ours = {tuple(sorted(f)): abs(t) for f, t in zip(metric.faces_of_edge.tolist(), theta)}
    theirs = {tuple(sorted(f)): a for f, a in zip(mesh.face_adjacency.tolist(), mesh.face_adjacency_angles)}
    assert ours.keys() == theirs.keys()
    assert max(abs(ours[k] - theirs[k]) for k in ours) < 1e-10


def test_boundary_edges_are_ignored():
    V, P, F = perturbed_patch(seed=4)
    edges, counts = edge_face_counts(F)
    metric = DameMetric(F)
    assert len(metric.edges) == (counts == 2).sum()
    assert set(map(tuple, np.sort(metric.edges, axis=1).tolist())) == set(map(tuple, edges[counts == 2].tolist()))
    # a lone triangle has no interior edge: nothing to measure
    tri = np.array([[0, 1, 2]])
    assert dame(np.eye(3), 2 * np.eye(3), tri) == 0.0


def test_batches_broadcast_and_match_single_pairs():
    V, P, F = perturbed_patch(seed=5)
    rng = np.random.default_rng(5)
    batch = P + 0.01 * rng.standard_normal((4,) + P.shape)
    values = dame(V, batch, F)
    assert values.shape == (4,)
    assert np.allclose(values, [dame(V, b, F) for b in batch], rtol=1e-14)
    refs = np.stack([V, P, batch[0], batch[1]])
    assert np.allclose(dame(refs, batch, F), [dame(r, b, F) for r, b in zip(refs, batch)], rtol=1e-14)
    assert np.allclose(dame(refs, P, F), [dame(r, P, F) for r in refs], rtol=1e-14)


def test_edge_and_vertex_maps_are_consistent_with_dame():
    V, P, F = perturbed_patch(seed=6)
    edges, errors = dame_edge_map(V, P, F)
    metric = DameMetric(F)
    assert np.array_equal(edges, metric.edges)
    w = metric._geometry(V, weights=True)[1]
    assert np.sum(errors * w) / np.sum(w) == pytest.approx(dame(V, P, F), rel=1e-14)
    vmap = dame_vertex_map(V, P, F)
    assert vmap.shape == (len(V),) and np.all(vmap >= 0)
    # the fan's apex touches all four spokes: its value is their weighted mean, i.e. the DAME
    apex = dame_vertex_map(fan(1.0), fan(0.0), FAN)
    assert apex[0] == pytest.approx(dame(fan(1.0), fan(0.0), FAN), rel=1e-14)
    assert dame_vertex_map(np.stack([V, P]), P, F).shape == (2, len(V))


def hinge_strip(phi, psi, degenerate):
    """Faces A = (0, 1, 2), B = (1, 0, 3), C = (2, 1, 4) in the plane z = 0 (A and B right triangles
    of area 1/2), B turned about edge (0, 1) by phi and C about edge (1, 2) by psi; with
    ``degenerate`` C is collapsed instead, vertex 4 at the midpoint of edge (1, 2) (area 0)."""
    half = 0.5 * (1 + np.cos(psi))
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -np.cos(phi), np.sin(phi)],
                  [half, half, np.sin(psi) / np.sqrt(2)]])
    if degenerate:
        V[4] = [0.5, 0.5, 0.0]
    return V, np.array([[0, 1, 2], [1, 0, 3], [2, 1, 4]])


def test_a_degenerate_face_contributes_a_zero_angle_and_no_area():
    phi, psi = 0.3, 0.5
    collapsed, F = hinge_strip(phi, 0.0, degenerate=True)
    folded, _ = hinge_strip(0.0, psi, degenerate=False)
    m = lambda theta: np.exp((MASKING_Z * theta) ** 2)
    # Reference collapsed: edge (0, 1) has angle phi and weight (1/2 + 1/2)/2; edge (1, 2) has the
    # zero angle of the collapsed face (masking 1) and weight (1/2 + 0)/2. The compared mesh bends
    # only edge (1, 2), by psi.
    assert dame(collapsed, folded, F) == pytest.approx((phi * m(phi) / 2 + psi / 4) / (3 / 4), rel=1e-14)
    # Compared mesh collapsed: its angle at (1, 2) is zero; C's area in the reference is
    # |edge (1, 2)| · (√2 / 2) / 2 = 1/2, so both edges weigh 1/2.
    assert dame(folded, collapsed, F) == pytest.approx((phi + psi * m(psi)) / 2, rel=1e-14)
    edges, errors = dame_edge_map(collapsed, folded, F)
    by_edge = {tuple(sorted(e)): err for e, err in zip(edges.tolist(), errors)}
    assert by_edge == pytest.approx({(0, 1): phi * m(phi), (1, 2): psi}, rel=1e-14)


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_are_refused():
    V, P, F = perturbed_patch()
    with pytest.raises(ValueError, match="P_rec has 99 vertices but the faces index 100"):
        dame(V, P[:-1], F)
    bad = P.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="P_rec must be finite"):
        dame(V, bad, F)
    with pytest.raises(ValueError, match="same number of meshes"):
        dame(np.stack([V] * 2), np.stack([P] * 3), F)
    with pytest.raises(ValueError, match=r"not consistently wound: face \d+"):
        dame(V, P, _flip_neighbour(F))
    with pytest.raises(ValueError, match="not edge-manifold"):
        dame(np.eye(4)[:, :3], np.eye(4)[:, :3], np.array([[0, 1, 2], [1, 0, 3], [0, 1, 3]]))
    with pytest.raises(ValueError, match="faces must have shape"):
        DameMetric(F[:, :2])
    with pytest.raises(ValueError, match="P_ref and P_rec must have the same number of vertices"):
        l1_error(V, V[:-1])
    with pytest.raises(ValueError, match="reduce must be 'mesh' or 'all'"):
        l1_error(V, P, reduce="sum")


def test_every_metric_takes_reference_reconstruction_and_faces_by_name():
    V, P, F = perturbed_patch()
    metric = DameMetric(faces=F)
    assert l1_error(P_ref=V, P_rec=P) == l1_error(V, P)
    assert dame(P_ref=V, P_rec=P, faces=F) == dame(V, P, F)
    assert metric(P_ref=V, P_rec=P) == dame(V, P, F)
    np.testing.assert_array_equal(dame_edge_map(P_ref=V, P_rec=P, faces=F)[1], metric.edge_map(V, P))
    np.testing.assert_array_equal(dame_vertex_map(P_ref=V, P_rec=P, faces=F), metric.vertex_map(V, P))


@pytest.mark.parametrize("call, old, new", [
    (lambda V, P, F: l1_error(P=V, P_rec=P), "P", "P_ref"),
    (lambda V, P, F: l1_error(V, Q=P), "Q", "P_rec"),
    (lambda V, P, F: dame(V, P=P, F=F), "P", "P_rec"),
    (lambda V, P, F: dame(V, P, F=F), "F", "faces"),
    (lambda V, P, F: dame_edge_map(V, P, F=F), "F", "faces"),
    (lambda V, P, F: dame_vertex_map(V, P=P, faces=F), "P", "P_rec"),
    (lambda V, P, F: DameMetric(F=F), "F", "faces"),
    (lambda V, P, F: DameMetric(F)(V, P=P), "P", "P_rec"),
    (lambda V, P, F: DameMetric(F).edge_map(V, P=P), "P", "P_rec"),
    (lambda V, P, F: DameMetric(F).vertex_map(V, P=P), "P", "P_rec"),
])
def test_old_keyword_spellings_are_refused_naming_the_new_one(call, old, new):
    with pytest.raises(TypeError, match=rf"the keyword '{old}' was renamed '{new}'"):
        call(*perturbed_patch())


def _shares_edge(f, g):
    return len(set(f.tolist()) & set(g.tolist())) == 2


def _flip_neighbour(F):
    """F with one face that shares an edge with face 0 reversed."""
    for k in range(1, len(F)):
        if _shares_edge(F[0], F[k]):
            G = F.copy()
            G[k] = G[k, ::-1]
            return G
    raise AssertionError("face 0 has no neighbour")
