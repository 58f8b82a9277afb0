"""Mesh validation (winding included), I/O round trips and winding repair, normals, and
generalised Procrustes alignment with its warnings."""

import warnings

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
import trimesh
from scipy.spatial.transform import Rotation

from conftest import grid_patch, random_rotations
from dsm_lite.datasets import synthetic_faces
from dsm_lite.mesh import (
    AlignmentWarning,
    DsmLiteWarning,
    align,
    check_consistent_winding,
    edge_face_counts,
    face_areas,
    face_normals,
    kabsch,
    load_mesh,
    mirrored_meshes,
    save_mesh,
    validate_mesh,
    vertex_normals,
)

TRI = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
TWO_FACES = np.array([[0, 1, 2], [1, 3, 2]])


# ------------------------------------------------------------------ validation


def test_valid_mesh_comes_back_as_float64_and_int64():
    V, F = validate_mesh(TRI.astype(np.float32), TWO_FACES.astype(np.int32))
    assert V.dtype == np.float64 and F.dtype == np.int64
    np.testing.assert_array_equal(F, TWO_FACES)


@pytest.mark.parametrize(
    "V, F, message",
    [
        (TRI, np.array([[0, 1, 3, 2]]), r"faces must have shape \(m, 3\).*got \(1, 4\).*triangulate quads"),
        (TRI, np.array([[0, 1, 4]]), r"face 0 = \[0, 1, 4\] has an index outside \[0, 4\)"),
        (TRI, np.array([[0, 1, 2], [-1, 1, 2]]), r"face 1 = \[-1, 1, 2\] has an index outside"),
        (TRI, np.array([[0, 1, 1]]), r"face 0 = \[0, 1, 1\] repeats a vertex"),
        (TRI, np.array([[0.0, 1.5, 2.0]]), r"integer vertex indices, got dtype float64"),
        (TRI[:, :2], TWO_FACES, r"vertices must have shape \(n, 3\) or \(B, n, 3\).*got \(4, 2\)"),
        (np.where(np.arange(12).reshape(4, 3) == 7, np.nan, TRI), TWO_FACES, r"must be finite, got nan at index \(2, 1\)"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]]), TWO_FACES, r"face 0 = \[0, 1, 2\] has zero area"),
    ],
    ids=["quad", "index-too-large", "negative-index", "repeated-vertex", "float-faces", "2d-vertices", "nan", "zero-area"],
)
def test_bad_meshes_are_refused_with_the_bad_value_named(V, F, message):
    with pytest.raises(ValueError, match=message):
        validate_mesh(V, F)


def test_non_manifold_edge_is_named():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge (0, 1) in three faces
    with pytest.raises(ValueError, match=r"not edge-manifold: edge \[0, 1\] is shared by 3 faces"):
        validate_mesh(V, F)


def test_zero_area_face_in_one_mesh_of_a_stack_names_the_mesh():
    P = np.stack([TRI, TRI, TRI])
    P[2, 3] = [2.0, -1.0, 0.0]  # vertex 3 onto the line through vertices 1 and 2
    with pytest.raises(ValueError, match=r"face 1 = \[1, 3, 2\] in mesh 2 has zero area"):
        validate_mesh(P, TWO_FACES)


# ------------------------------------------------------------------ winding


@pytest.fixture(scope="module")
def face_mesh():
    ds = synthetic_faces(n_meshes=1, seed=0)
    return ds.vertices[0], ds.faces


def flip_some(F, fraction, seed=0):
    """``F`` with a random ``fraction`` of its faces flipped (last two corners swapped), and which."""
    rng = np.random.default_rng(seed)
    flipped = np.sort(rng.choice(len(F), int(fraction * len(F)), replace=False))
    G = F.copy()
    G[flipped] = G[flipped][:, [0, 2, 1]]
    return G, flipped


def mobius_strip(n=12):
    """A strip of n quads (2n triangles) closed with a half twist: no consistent winding exists."""
    top, bottom = np.arange(n), np.arange(n, 2 * n)
    F = []
    for i in range(n):
        a, b = top[i], bottom[i]
        c, d = (bottom[i + 1], top[i + 1]) if i + 1 < n else (top[0], bottom[0])   # the twist
        F += [[a, b, c], [a, c, d]]
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = np.concatenate([np.column_stack([np.cos(t), np.sin(t), 0.2 + 0 * t]),
                        np.column_stack([np.cos(t), np.sin(t), -0.2 + 0 * t])])
    return V, np.array(F)


def open_icosphere():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    keep = sphere.triangles_center[:, 2] < 0.5     # a hole at the top
    return sphere.vertices, sphere.faces[keep]


@pytest.mark.parametrize("make", [
    lambda: (trimesh.creation.icosphere().vertices, trimesh.creation.icosphere().faces),
    lambda: (trimesh.creation.box().vertices, trimesh.creation.box().faces),
    lambda: (trimesh.creation.torus(1.0, 0.3).vertices, trimesh.creation.torus(1.0, 0.3).faces),
    lambda: (trimesh.creation.annulus(0.5, 1.0, 0.4).vertices, trimesh.creation.annulus(0.5, 1.0, 0.4).faces),
    open_icosphere,
    grid_patch,
], ids=["icosphere", "box", "torus", "annulus", "open-icosphere", "grid-patch"])
def test_consistently_wound_primitives_pass(make):
    V, F = make()
    assert trimesh.Trimesh(V, F, process=False).is_winding_consistent   # trimesh agrees
    check_consistent_winding(F)
    validate_mesh(V, F, check_winding=True)


def test_the_face_with_its_mouth_slit_passes(face_mesh):
    V, F = face_mesh
    edges, counts = edge_face_counts(F)
    rim = edges[counts == 1]
    graph = scipy.sparse.coo_matrix((np.ones(len(rim)), (rim[:, 0], rim[:, 1])), shape=(len(V),) * 2)
    n_loops = scipy.sparse.csgraph.connected_components(graph, directed=False)[0] - (len(V) - len(np.unique(rim)))
    assert n_loops == 2          # the outline and the slit between the lips
    check_consistent_winding(F)


def test_two_triangles_one_flipped_by_hand():
    # [1, 3, 2] runs 2 -> 1 across the shared edge, [1, 2, 3] runs 1 -> 2 as face 0 does.
    # A tie (one face each way): face 0's winding is kept.
    with pytest.raises(ValueError, match=r"face 1 = \[1, 2, 3\] traverses edge \[1, 2\] in the same direction "
                                         r"as its neighbour, face 0 = \[0, 1, 2\]; 1 of 2 faces"):
        check_consistent_winding(np.array([[0, 1, 2], [1, 2, 3]]))


def test_flipped_faces_of_the_face_are_named(face_mesh):
    V, F = face_mesh
    G, flipped = flip_some(F, 0.05)
    first = flipped[0]
    message = (rf"face {first} = \[{', '.join(map(str, G[first]))}\] traverses edge .* neighbour, face \d+ .*; "
               rf"{len(flipped)} of {len(F)} faces are wound against the rest .* trimesh\.repair\.fix_winding")
    with pytest.raises(ValueError, match=message):
        check_consistent_winding(G)
    with pytest.raises(ValueError, match=message):
        validate_mesh(V, G, check_winding=True)
    validate_mesh(V, G)      # the check is opt-in: the Laplacian does not depend on the winding
    # With 95 % flipped, the 5 % left as they were are the ones named.
    with pytest.raises(ValueError, match=rf"face {first} = .* {len(flipped)} of {len(F)} faces"):
        check_consistent_winding(G[:, [0, 2, 1]])


def test_a_mobius_strip_cannot_be_wound_consistently():
    V, F = mobius_strip()
    assert not trimesh.Trimesh(V, F, process=False).is_winding_consistent
    with pytest.raises(ValueError, match=r"cannot be: the component of face 0 = \[0, 12, 13\] is not orientable"):
        check_consistent_winding(F)


def test_edge_face_counts_on_two_triangles():
    edges, counts = edge_face_counts(TWO_FACES)
    table = dict(zip(map(tuple, edges.tolist()), counts.tolist()))
    assert table == {(0, 1): 1, (0, 2): 1, (1, 2): 2, (1, 3): 1, (2, 3): 1}


# ------------------------------------------------------------------ geometry


def test_areas_and_normals_by_hand():
    V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0]])
    F = np.array([[0, 1, 2]])
    np.testing.assert_allclose(face_areas(V, F), [3.0])
    np.testing.assert_allclose(face_normals(V, F), [[0, 0, 1]])
    np.testing.assert_allclose(vertex_normals(V, F), np.tile([0, 0, 1.0], (3, 1)))


def test_vertex_normals_match_a_per_face_loop_and_batch(patch):
    V, F = patch
    expected = np.zeros_like(V)
    for f in F:
        n = np.cross(V[f[1]] - V[f[0]], V[f[2]] - V[f[0]])
        expected[f] += n
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(vertex_normals(V, F), expected, atol=1e-14)
    R = random_rotations(1, 0)[0]
    batch = vertex_normals(np.stack([V, V @ R.T]), F)
    np.testing.assert_allclose(batch[0], expected, atol=1e-14)
    np.testing.assert_allclose(batch[1], expected @ R.T, atol=1e-13)


# ------------------------------------------------------------------ I/O


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off"])
def test_round_trip_keeps_vertex_order_and_faces(tmp_path, suffix):
    V, F = grid_patch(n_side=9, seed=3)
    rng = np.random.default_rng(4)
    order = rng.permutation(len(V))  # a vertex order trimesh's processing would not keep
    V, F = V[order], np.argsort(order)[F]
    # A seam: vertex 0 duplicated into a new vertex used by one face; merging would fuse them.
    V = np.vstack([V, V[F[0, 0]]])
    F[0, 0] = len(V) - 1
    save_mesh(tmp_path / f"m{suffix}", V * 123.456, F)
    V2, F2 = load_mesh(tmp_path / f"m{suffix}")
    np.testing.assert_array_equal(F2, F)
    if suffix == ".ply":
        np.testing.assert_array_equal(V2, V * 123.456)
    else:
        np.testing.assert_allclose(V2, V * 123.456, rtol=1e-15, atol=1e-13)


def test_save_is_atomic_and_leaves_no_temporary(tmp_path, patch):
    V, F = patch
    save_mesh(tmp_path / "a.ply", V, F)
    save_mesh(tmp_path / "a.ply", 2 * V, F)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply"]
    np.testing.assert_array_equal(load_mesh(tmp_path / "a.ply")[0], 2 * V)


def test_load_refuses_a_flipped_file_and_fix_winding_repairs_it(tmp_path, face_mesh):
    V, F = face_mesh
    G, flipped = flip_some(F, 0.05, seed=1)
    path = save_mesh(tmp_path / "flipped.ply", V, G)
    with pytest.raises(ValueError, match=rf"flipped\.ply: faces are not consistently wound: face {flipped[0]} "
                                         r".*fix_winding=True"):
        load_mesh(path)
    V2, F2 = load_mesh(path, fix_winding=True)
    np.testing.assert_array_equal(V2, V)            # vertices untouched, in order
    np.testing.assert_array_equal(F2, F)            # every flipped face back as it was made
    # Most faces turned over: the file's prevailing winding is kept, the few others follow it.
    path = save_mesh(tmp_path / "mostly_flipped.obj", V, G[:, [0, 2, 1]])
    np.testing.assert_array_equal(load_mesh(path, fix_winding=True)[1], F[:, [0, 2, 1]])
    # A consistent file loads unchanged either way.
    path = save_mesh(tmp_path / "good.off", V, F)
    np.testing.assert_array_equal(load_mesh(path, fix_winding=True)[1], F)


def test_fix_winding_cannot_orient_a_mobius_strip(tmp_path):
    path = save_mesh(tmp_path / "mobius.ply", *mobius_strip())
    with pytest.raises(ValueError, match=r"mobius\.ply: .* is not orientable"):
        load_mesh(path, fix_winding=True)


QUAD_FILES = {
    ".obj": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n",
    ".off": "OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
    ".ply": "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
}


@pytest.mark.parametrize("suffix", sorted(QUAD_FILES))
def test_loading_quads_is_refused_rather_than_silently_triangulated(tmp_path, suffix):
    path = tmp_path / f"quad{suffix}"
    path.write_text(QUAD_FILES[suffix])
    with pytest.raises(ValueError, match=r"quad\.\w+ has polygons with more than 3 vertices \(1 faces read as 2"):
        load_mesh(path)


def _sphere_file(tmp_path, suffix):
    """An icosphere of 162 vertices saved by save_mesh (binary PLY, text OBJ and OFF); its bytes."""
    sphere = trimesh.creation.icosphere(subdivisions=2)
    return save_mesh(tmp_path / f"sphere{suffix}", sphere.vertices, sphere.faces).read_bytes()


def _cut_at_line(data: bytes, kind: bytes, keep: int) -> bytes:
    """``data`` up to its last line starting with ``kind``, keeping ``keep`` bytes of that line."""
    start = data.rindex(b"\n" + kind) + 1
    return data[:start + keep]


TRUNCATED = {
    # an OBJ that ends in a bare "f" (read before as 320 faces of 321: "polygons with more than 3 vertices")
    "obj ends in a bare f": (".obj", lambda b: b + b"f\n",
                             r"truncated: it ends in the incomplete line 485 'f' \(a face needs 3 vertex indices\)"),
    "obj cut in a face": (".obj", lambda b: _cut_at_line(b, b"f ", 5), r"truncated: it ends in the incomplete line "
                                                                       r"\d+ 'f \d+'"),
    "obj cut in a vertex": (".obj", lambda b: b[:b.index(b"\nv ", 600) + 8], r"truncated: .* \(a vertex needs 3 "
                                                                             r"coordinates\)"),
    "binary ply cut": (".ply", lambda b: b[:-100], r"truncated: its header declares 162 vertices and 320 faces, at "
                                                  r"least 8048 bytes, but only 7948 bytes follow it"),
    "ply cut in its header": (".ply", lambda b: b[:60], "truncated: its header ends before end_header"),
    "off with fewer lines": (".off", lambda b: b[:len(b) // 2], r"truncated: its header declares 162 vertices and "
                                                                r"320 faces, but only \d+ of their lines follow it"),
    "off cut in its last face": (".off", lambda b: b.rstrip()[:-4], r"truncated: it ends in the incomplete line 484"),
}


@pytest.mark.parametrize("case", sorted(TRUNCATED))
def test_a_truncated_file_is_called_truncated(tmp_path, case):
    suffix, cut, match = TRUNCATED[case]
    path = tmp_path / f"cut{suffix}"
    path.write_bytes(cut(_sphere_file(tmp_path, suffix)))
    with pytest.raises(ValueError, match=r"cut\.\w+ is " + match):
        load_mesh(path)


def test_an_ascii_ply_with_fewer_lines_than_its_header_or_an_obj_damaged_inside(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=1)
    text = sphere.export(file_type="ply", encoding="ascii")
    (tmp_path / "short.ply").write_bytes(text[:text.rindex(b"\n3 ")])            # the last face gone
    with pytest.raises(ValueError, match=r"short\.ply is truncated: its header declares 42 vertices and 80 faces, 122 "
                                         r"lines, but only 121 lines follow it"):
        load_mesh(tmp_path / "short.ply")
    data = _sphere_file(tmp_path, ".obj")
    at = data.index(b"\nf ") + 1
    (tmp_path / "hole.obj").write_bytes(data[:at] + b"f 1 2\n" + data[at:])
    with pytest.raises(ValueError, match=r"hole\.obj is damaged: line \d+ 'f 1 2' is incomplete"):
        load_mesh(tmp_path / "hole.obj")


def test_the_winding_error_names_the_python_and_the_command_line_ways(tmp_path, face_mesh):
    V, F = face_mesh
    path = save_mesh(tmp_path / "flipped.obj", V, flip_some(F, 0.05, seed=2)[0])
    with pytest.raises(ValueError, match=r"load_mesh\(path, fix_winding=True\) from Python, or pass --fix-winding "
                                         r"to dsm-lite train/features"):
        load_mesh(path)


def test_io_errors(tmp_path, patch):
    V, F = patch
    with pytest.raises(FileNotFoundError, match="no mesh file at"):
        load_mesh(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match=r"unsupported mesh format '.stl'"):
        save_mesh(tmp_path / "m.stl", V, F)
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 2 0\nf 1 2 3\nf 1 5 3\nf 1 3 4\nf 1 3 2\n")
    with pytest.raises(ValueError, match=r"quad.obj: mesh is not edge-manifold: edge \[0, 2\]"):
        load_mesh(tmp_path / "quad.obj")
    (tmp_path / "garbage.ply").write_bytes(b"not a ply file at all")
    with pytest.raises(ValueError, match=r"garbage.ply"):
        load_mesh(tmp_path / "garbage.ply")


# ------------------------------------------------------------------ alignment


def test_kabsch_recovers_a_rotation_and_refuses_reflections():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(30, 3))
    A -= A.mean(axis=0)
    R = random_rotations(1, rng)[0]
    np.testing.assert_allclose(kabsch(A, A @ R.T), R, atol=1e-12)
    # scipy as an independent oracle on noisy data
    B = A @ R.T + 0.05 * rng.normal(size=A.shape)
    B -= B.mean(axis=0)
    expected, _ = Rotation.align_vectors(B, A)
    np.testing.assert_allclose(kabsch(A, B), expected.as_matrix(), atol=1e-10)
    mirrored = A * [1, 1, -1]
    assert np.linalg.det(kabsch(A, mirrored)) == pytest.approx(1.0)


def test_align_fits_the_unit_cube_without_per_mesh_scaling(shape_stack):
    P, F = shape_stack
    rng = np.random.default_rng(6)
    R = random_rotations(len(P), rng)
    raw = 80.0 * P @ np.swapaxes(R, 1, 2) + rng.normal(scale=30, size=(len(P), 1, 3))
    aligned, tf = align(raw)
    assert np.abs(aligned).max() <= 1.0 + 1e-12
    assert np.linalg.norm(aligned, axis=-1).max() == pytest.approx(1.0)
    np.testing.assert_allclose(aligned.mean(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(tf.rotations), 1.0, atol=1e-12)
    # One scale for all: every mesh's edge lengths shrink by the same factor.
    e = F[:, :2]
    ratio = np.linalg.norm(np.diff(aligned[:, e], axis=2), axis=-1) / np.linalg.norm(np.diff(raw[:, e], axis=2), axis=-1)
    np.testing.assert_allclose(ratio, tf.scale, rtol=1e-10)
    # The transforms map results back to the input frame, and forth.
    np.testing.assert_allclose(tf.to_input(aligned), raw, atol=1e-10)
    np.testing.assert_allclose(tf.to_aligned(raw), aligned, atol=1e-12)
    # The mean is the Procrustes fixed point: scipy's best rotation of each centred raw mesh onto
    # it is the stored rotation, and the scaled average of the rotated meshes is the mean again.
    centred = raw - raw.mean(axis=1, keepdims=True)
    best = np.stack([Rotation.align_vectors(tf.mean, c)[0].as_matrix() for c in centred])
    np.testing.assert_allclose(best, tf.rotations, atol=1e-9)
    np.testing.assert_allclose(tf.scale * np.einsum("bij,bnj->ni", best, centred) / len(raw), tf.mean, atol=1e-9)


def test_normal_alignment_warns_of_nothing(shape_stack):
    P, _ = shape_stack
    rng = np.random.default_rng(10)
    raw = 50.0 * P @ np.swapaxes(random_rotations(len(P), rng), 1, 2) + rng.normal(scale=20, size=(len(P), 1, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DsmLiteWarning)
        _, tf = align(raw, reference=P[0])
        tf.align_new(raw[:2])


def test_align_warns_when_it_stops_before_converging(shape_stack):
    P, _ = shape_stack
    moved = P @ np.swapaxes(random_rotations(len(P), 11), 1, 2)
    with pytest.warns(AlignmentWarning, match=r"did not converge in max_iter=1 iterations: the mean still moved "
                                              r"by [0-9.e-]+ of its size"):
        _, tf = align(moved, max_iter=1)
    assert tf.n_iterations == 1


def test_align_warns_for_a_mirrored_mesh(shape_stack):
    P, _ = shape_stack
    mirrored = P.copy()
    mirrored[3] *= [-1.0, 1.0, 1.0]
    with pytest.warns(AlignmentWarning, match=r"mesh 3 \(1 of 8\) is a mirror image of the data set's mean: no "
                                              r"rotation aligns"):
        _, tf = align(mirrored)
    with pytest.warns(AlignmentWarning, match=r"mesh 1 \(1 of 2\) is a mirror image of the data set's mean"):
        tf.align_new(np.stack([P[0], P[5] * [1.0, -1.0, 1.0]]))
    with pytest.warns(AlignmentWarning, match=r"the data set's mean is a mirror image of reference"):
        align(P, reference=P[0] * [1.0, 1.0, -1.0])


def test_mirrored_meshes_names_the_rotated_mirror_images_only(shape_stack):
    P, _ = shape_stack
    target = P[0] - P[0].mean(axis=0)
    R = random_rotations(6, np.random.default_rng(4))
    # By construction: 1 and 4 are rotated mirror images of the target, the rest rotated copies.
    reflect = np.array([[1.0, 1, 1], [-1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, -1], [1, 1, 1]])
    Q = (target[None] * reflect[:, None]) @ np.swapaxes(R, 1, 2)
    np.testing.assert_array_equal(mirrored_meshes(Q, target), [1, 4])
    flat = target * [1.0, 1.0, 0.0]                # a plane's mirror image is its half turn
    assert mirrored_meshes((flat * [-1.0, 1.0, 1.0])[None], flat).size == 0


def test_a_mirrored_flat_mesh_is_a_rotation_and_does_not_warn():
    V, F = grid_patch(n_side=8, bump=0.0)
    V[:, 2] = 0.0
    P = np.stack([V, V * [-1.0, 1.0, 1.0]])       # the mirror image of a plane is its half turn
    with warnings.catch_warnings():
        warnings.simplefilter("error", AlignmentWarning)
        aligned, _ = align(P)
    np.testing.assert_allclose(aligned[1], aligned[0], atol=1e-12)


def test_realigning_rigidly_moved_meshes_gives_the_same_data_set(shape_stack):
    P, _ = shape_stack
    aligned, _ = align(P)
    rng = np.random.default_rng(7)
    R = random_rotations(len(P), rng)
    moved = 3.7 * aligned @ np.swapaxes(R, 1, 2) + rng.normal(scale=5, size=(len(P), 1, 3))
    again, tf = align(moved)
    G = kabsch(again.reshape(-1, 3), aligned.reshape(-1, 3))  # the one global rotation
    np.testing.assert_allclose(again @ G.T, aligned, atol=1e-8)
    assert tf.n_iterations < 100


def test_reference_fixes_the_orientation(shape_stack):
    P, _ = shape_stack
    rng = np.random.default_rng(8)
    moved = P @ np.swapaxes(random_rotations(len(P), rng), 1, 2)
    aligned, _ = align(moved, reference=P[0])
    expected, _ = align(P, reference=P[0])
    np.testing.assert_allclose(aligned, expected, atol=1e-8)


def test_align_new_maps_a_moved_member_onto_its_aligned_self(shape_stack):
    P, _ = shape_stack
    aligned, tf = align(P)
    R = random_rotations(2, 9)
    new = 0.01 * P[[2, 5]] @ np.swapaxes(R, 1, 2) + 4.0  # scale is not undone: it is data-set wide
    out, tf_new = tf.align_new(new / 0.01 - 400.0)
    np.testing.assert_allclose(out, aligned[[2, 5]], atol=1e-6)
    np.testing.assert_allclose(tf_new.to_input(out), new / 0.01 - 400.0, atol=1e-9)
    single, _ = tf.align_new(P[2])
    assert single.shape == P[2].shape


def test_align_errors(shape_stack):
    P, _ = shape_stack
    with pytest.raises(ValueError, match=r"B >= 1 meshes .*got \(0, 100, 3\)"):
        align(P[:0])
    with pytest.raises(ValueError, match=r"max_iter must be an integer >= 1, got 2.5"):
        align(P, max_iter=2.5)
    with pytest.raises(ValueError, match=r"tol must be a number >= 0, got -1"):
        align(P, tol=-1)
    with pytest.raises(ValueError, match=r"reference must not lie on a line"):
        align(P, reference=np.outer(np.arange(100.0), [1.0, 2.0, 3.0]))
    collapsed = P.copy()
    collapsed[3] = 7.0
    with pytest.raises(ValueError, match=r"mesh 3 has all its vertices at one point"):
        align(collapsed)
    with pytest.raises(ValueError, match=r"vertices must be real, got a complex array"):
        align(P + 1j)
    with pytest.raises(ValueError, match=r"stack of B >= 1 meshes of shape \(B, n, 3\), got \(100, 3\)"):
        align(P[0])
    with pytest.raises(ValueError, match=r"reference must have shape \(100, 3\), got \(99, 3\)"):
        align(P, reference=P[0, :99])
    _, tf = align(P)
    with pytest.raises(ValueError, match=r"meshes have 99 vertices but the data set's mean has 100"):
        tf.align_new(P[:, :99])
    with pytest.raises(ValueError, match=r"expected 8 meshes of 100 vertices"):
        tf.to_input(P[:3])
