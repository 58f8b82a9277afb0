"""Triangle meshes with shared connectivity: validation, I/O, basic geometry and rigid alignment.

Every data set in this project is a stack of meshes that share one face array: vertex ``i`` of one
mesh corresponds to vertex ``i`` of every other.  The functions here keep that correspondence
intact (no vertex merging or reordering on load and save) and refuse input that would make later
stages silently wrong.

Conventions
-----------
- ``V`` : (n, 3) float64 vertex positions; a stack of meshes is ``P`` : (B, n, 3).
- ``F`` : (m, 3) int64 vertex indices, counter-clockwise seen from the side the normals face,
  consistently: the two faces of an interior edge traverse it in opposite directions
  (:func:`check_consistent_winding`).
- An alignment maps raw meshes to the aligned frame by ``P_aligned = s (P - c) Rᵀ`` per mesh.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import trimesh

from dsm_lite._checks import check_int
from dsm_lite._io import atomic_write

MESH_SUFFIXES = (".obj", ".ply", ".off")

#: A face whose area is below ``AREA_RTOL`` times the squared bounding-box diagonal counts as
#: zero-area: its normal, cotangent weights and Voronoi area would be dominated by round-off.
AREA_RTOL = 1e-14
#: :func:`align` warns that a mesh is mirrored against its target when the best orthogonal map
#: between them is a reflection and the smallest singular value of their cross-covariance is above
#: this fraction of the largest: a (nearly) planar mesh's mirror image is also a rotation of it.
MIRROR_RTOL = 1e-3


class DsmLiteWarning(UserWarning):
    """Base class of the warnings ``dsm_lite`` issues: a result was computed, but may not be what
    the caller meant.  ``warnings.simplefilter("error", DsmLiteWarning)`` turns them all into errors."""


class AlignmentWarning(DsmLiteWarning):
    """:func:`align` (or :meth:`Alignment.align_new`) stopped without converging, or met a mesh that
    is a mirror image of the one it is aligned to, which no rotation can undo."""


# --------------------------------------------------------------------------------------------
# validation


def check_finite(X: np.ndarray, name: str) -> np.ndarray:
    """Return ``X`` if every entry is finite; otherwise a ValueError naming the first bad entry.

    Parameters
    ----------
    X : (..., c) float array
        Per-vertex values with the channels last (positions, features).
    name : str
        What to call the array in the message.
    """
    bad = ~np.isfinite(X)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        affected = int(bad.any(axis=-1).sum()) if X.ndim > 1 else int(bad.sum())
        raise ValueError(f"{name} must be finite, got {X[where]} at index {where} ({affected} rows affected)")
    return X


def as_real_array(X, name: str) -> np.ndarray:
    """``X`` as a float64 array, or a ValueError naming ``name`` if it is complex or not numeric."""
    if np.iscomplexobj(X):
        raise ValueError(f"{name} must be real, got a complex array ({np.asarray(X).dtype}) of shape {np.shape(X)}")
    try:
        return np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array, got {type(X).__name__}: {err}") from None


def validate_vertices(V, name: str = "vertices") -> np.ndarray:
    """Check vertex positions and return them as float64.

    Parameters
    ----------
    V : (n, 3) or (B, n, 3) array_like
        One mesh's vertex positions, or a stack of meshes.
    name : str
        What to call the array in error messages.

    Returns
    -------
    V : (n, 3) or (B, n, 3) float64 array

    Raises
    ------
    ValueError
        If the shape is not (n, 3) or (B, n, 3), or a coordinate is NaN or infinite.
    """
    V = as_real_array(V, name)
    if V.ndim not in (2, 3) or V.shape[-1] != 3 or V.shape[-2] == 0:
        raise ValueError(f"{name} must have shape (n, 3) or (B, n, 3) with n >= 1, got {V.shape}")
    return check_finite(V, name)


def validate_faces(F, n_vertices: int) -> np.ndarray:
    """Check a triangle index array and return it as int64.

    Parameters
    ----------
    F : (m, 3) array_like of int
        Vertex indices of each triangle.
    n_vertices : int
        Number of vertices the indices refer to.

    Returns
    -------
    F : (m, 3) int64 array

    Raises
    ------
    ValueError
        If the shape is not (m, 3) (quads and polygons are refused), the indices are not integers,
        an index is outside ``[0, n_vertices)``, or a face repeats a vertex.
    """
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        hint = " (only triangle meshes are supported; triangulate quads first)" if F.ndim == 2 else ""
        raise ValueError(f"faces must have shape (m, 3) with m >= 1, got {F.shape}{hint}")
    if F.dtype.kind not in "iu":
        if F.dtype.kind == "f" and np.all(np.isfinite(F)) and np.all(F == np.round(F)):
            F = F.astype(np.int64)
        else:
            raise ValueError(f"faces must hold integer vertex indices, got dtype {F.dtype}")
    F = F.astype(np.int64, copy=False)
    out = (F < 0) | (F >= n_vertices)
    if out.any():
        f = int(np.argwhere(out)[0, 0])
        raise ValueError(
            f"face {f} = {F[f].tolist()} has an index outside [0, {n_vertices}) "
            f"({int(out.any(axis=1).sum())} faces affected)"
        )
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    if repeated.any():
        f = int(np.flatnonzero(repeated)[0])
        raise ValueError(f"face {f} = {F[f].tolist()} repeats a vertex (a degenerate triangle)")
    return F


def edge_keys(i, j, n: int) -> np.ndarray:
    """One integer key per undirected edge ``{i, j}``: ``min(i, j) * n + max(i, j)``.

    Parameters
    ----------
    i, j : (...,) int arrays
        Vertex indices of each edge's ends, in either order.
    n : int
        A bound on the vertex indices (the vertex count).

    Returns
    -------
    keys : (...,) int64 array
        Equal for the two directions of an edge; ``keys // n`` and ``keys % n`` give the ends
        back, smaller first.  Sorting and matching 1-D keys is much faster than rows.
    """
    i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
    return np.minimum(i, j) * n + np.maximum(i, j)


def edge_face_counts(F) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges of a face array and how many faces share each.

    Parameters
    ----------
    F : (m, 3) int array

    Returns
    -------
    edges : (e, 2) int64 array
        Sorted vertex pairs ``(i, j)`` with ``i < j``.
    counts : (e,) int64 array
        Number of faces that contain each edge: 1 on the boundary, 2 inside a manifold.
    """
    F = np.asarray(F, dtype=np.int64)
    # One integer key per edge: np.unique on 1-D keys is ~40x faster than on rows.
    n = int(F.max()) + 1
    keys, counts = np.unique(edge_keys(F.ravel(), F[:, [1, 2, 0]].ravel(), n), return_counts=True)
    return np.column_stack([keys // n, keys % n]), counts


def check_consistent_winding(F) -> None:
    """Refuse faces whose winding is inconsistent, naming a face wound against its neighbours.

    Parameters
    ----------
    F : (m, 3) int array
        Valid triangle indices (:func:`validate_faces`); open boundaries, several boundary loops
        and several connected components are fine.

    Raises
    ------
    ValueError
        If two faces traverse a shared edge in the same direction.  The message names the first
        face wound against the majority of its connected component, a neighbour it disagrees
        with, and how many faces are affected; or, when no choice of winding can be consistent
        (a Möbius strip), the first face of such a component.

    Notes
    -----
    Consistent winding means that every interior edge is traversed in opposite directions by its
    two faces, so that all face normals point to the same side of the surface.  Normals, DR's
    normal term, dihedral angles and the sign of anything measured against a normal depend on it;
    the Laplacian, the mass matrix and the eigenbasis do not.

    A face whose winding disagrees with a neighbour's is found from the orientation double cover:
    node :math:`f` is face :math:`f` as stored, node :math:`f + m` the face reversed; an edge
    joins :math:`f` to :math:`g` (and :math:`f + m` to :math:`g + m`) where the two faces agree
    and :math:`f` to :math:`g + m` (and :math:`f + m` to :math:`g`) where they traverse their
    shared edge in the same direction.  On an orientable component the cover falls into two
    components, one per consistent winding, and each face's stored winding lies in one of them;
    the faces on the smaller side (ties: the side without the component's lowest-numbered face)
    are the ones named, and the ones to flip.  If :math:`f` and :math:`f + m`
    are connected, the component is not orientable.  ``trimesh.repair.fix_winding`` (or
    ``load_mesh(path, fix_winding=True)``, or ``--fix-winding`` for ``dsm-lite train`` and ``features``)
    flips them.

    Used in: ``03_dr_features.ipynb``, through :class:`dsm_lite.dr.DeformationRepresentation`.
    """
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    tail, head = F.ravel(), F[:, [1, 2, 0]].ravel()          # half-edge 3f + c: F[f, c] -> F[f, c+1]
    key = edge_keys(tail, head, int(F.max()) + 1)
    order = np.argsort(key, kind="stable")
    shared = key[order[1:]] == key[order[:-1]]
    h0, h1 = order[:-1][shared], order[1:][shared]           # half-edges of one undirected edge
    same = tail[h0] == tail[h1]
    if not same.any():
        return
    f0, f1 = h0 // 3, h1 // 3
    cover = scipy.sparse.coo_matrix(
        (np.ones(2 * len(f0)), (np.concatenate([f0, f0 + m]),
                                np.concatenate([f1 + m * same, f1 + m * ~same]))), shape=(2 * m, 2 * m))
    _, label = scipy.sparse.csgraph.connected_components(cover, directed=False)
    as_stored, flipped = label[:m], label[m:]
    if (as_stored == flipped).any():
        f = int(np.flatnonzero(as_stored == flipped)[0])
        raise ValueError(f"faces are not consistently wound and cannot be: the component of face {f} = "
                         f"{F[f].tolist()} is not orientable (a Möbius strip); {int((as_stored == flipped).sum())} "
                         "faces affected")
    pair = np.minimum(as_stored, flipped)                    # one id per face component
    first = np.full(pair.max() + 1, m)
    np.minimum.at(first, pair, np.arange(m))
    size = np.bincount(pair)
    first_side = as_stored == as_stored[first[pair]]
    against = ~first_side == (2 * np.bincount(pair, weights=first_side)[pair] >= size[pair])
    f = int(np.flatnonzero(against)[0])
    k = int(np.flatnonzero(same & ((f0 == f) | (f1 == f)))[0])
    g = int(f1[k] if f0[k] == f else f0[k])
    edge = [int(tail[h0[k]]), int(head[h0[k]])]
    raise ValueError(f"faces are not consistently wound: face {f} = {F[f].tolist()} traverses edge {edge} in "
                     f"the same direction as its neighbour, face {g} = {F[g].tolist()}; {int(against.sum())} "
                     f"of {m} faces are wound against the rest of their connected component; repair them with "
                     "trimesh.repair.fix_winding, or load the mesh with load_mesh(path, fix_winding=True) from "
                     "Python, or pass --fix-winding to dsm-lite train/features")


def check_same_faces(faces, stored, what: str) -> None:
    """Refuse ``faces`` unless they equal ``stored`` exactly (same triangles, same order).

    Parameters
    ----------
    faces : (m, 3) int array_like
        The connectivity a caller wants to use.
    stored : (m, 3) int array
        The connectivity something was built on (a saved basis, a fitted pipeline).
    what : str
        What ``stored`` belongs to, for the message ("the basis saved in x.npz").

    Raises
    ------
    ValueError
        Naming the shapes, or the number of differing faces and the first of them.
    """
    faces = np.asarray(faces)
    if faces.shape != stored.shape:
        raise ValueError(f"faces of shape {faces.shape} do not match in shape: they differ from "
                         f"{what}, which has faces of shape {stored.shape}")
    differ = np.flatnonzero(np.any(faces != stored, axis=1))
    if differ.size:
        f = int(differ[0])
        raise ValueError(f"faces differ from {what} at {differ.size} faces "
                         f"(first: face {f} is {faces[f].tolist()}, stored {stored[f].tolist()})")


def validate_mesh(V, F, *, check_area: bool = True, check_manifold: bool = True, check_winding: bool = False):
    """Check a mesh (or a stack of meshes sharing faces) at a public entry point.

    Parameters
    ----------
    V : (n, 3) or (B, n, 3) array_like
        Vertex positions.
    F : (m, 3) array_like of int
        Shared triangle indices.
    check_area : bool
        Refuse faces whose area is zero up to round-off, in any mesh of the stack.
    check_manifold : bool
        Refuse edges shared by more than two faces.
    check_winding : bool
        Refuse inconsistently wound faces (:func:`check_consistent_winding`); for the stages
        whose results depend on which way the normals face.

    Returns
    -------
    V : (n, 3) or (B, n, 3) float64 array
    F : (m, 3) int64 array

    Raises
    ------
    ValueError
        Naming the first offending vertex, face or edge.

    Notes
    -----
    A face counts as zero-area when :math:`A_f < 10^{-14} d^2`, with :math:`d` the mesh's bounding
    box diagonal (``AREA_RTOL``).  Used in: every notebook, through the loaders.
    """
    V = validate_vertices(V)
    F = validate_faces(F, V.shape[-2])
    if check_manifold:
        edges, counts = edge_face_counts(F)
        bad = counts > 2
        if bad.any():
            e = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"mesh is not edge-manifold: edge {edges[e].tolist()} is shared by {counts[e]} faces "
                f"({int(bad.sum())} such edges)"
            )
    if check_area:
        areas = face_areas(V, F)
        diag = np.linalg.norm(V.max(axis=-2) - V.min(axis=-2), axis=-1)
        small = areas <= AREA_RTOL * np.asarray(diag)[..., None] ** 2
        if small.any():
            where = np.argwhere(small)[0]
            f = int(where[-1])
            mesh = f" in mesh {int(where[0])}" if V.ndim == 3 else ""
            raise ValueError(
                f"face {f} = {F[f].tolist()}{mesh} has zero area ({areas[tuple(where)]:.3g}); "
                f"{int(small.any(axis=0).sum()) if V.ndim == 3 else int(small.sum())} such faces"
            )
    if check_winding:
        check_consistent_winding(F)
    return V, F


# --------------------------------------------------------------------------------------------
# geometry


def face_normals(V, F, *, unit: bool = True) -> np.ndarray:
    """Face normals, batched over meshes.

    Parameters
    ----------
    V : (..., n, 3) float array
        Vertex positions of one mesh or of a batch of meshes.
    F : (m, 3) int array
        Triangles, shared by the batch, as indices into the vertex axis.
    unit : bool
        Return unit normals; otherwise the cross product, whose length is twice the face area.

    Returns
    -------
    N : (..., m, 3) float64 array
        :math:`(v_1 - v_0) \\times (v_2 - v_0)`, normalised when ``unit``.
    """
    V = np.asarray(V, dtype=np.float64)
    v0, v1, v2 = (V[..., F[:, c], :] for c in range(3))
    N = np.cross(v1 - v0, v2 - v0)
    if unit:
        length = np.linalg.norm(N, axis=-1, keepdims=True)
        N = N / np.where(length > 0, length, 1.0)
    return N


def face_areas(V, F) -> np.ndarray:
    """Triangle areas, batched over meshes.

    Parameters as in :func:`face_normals`: ``V`` (..., n, 3) float, ``F`` (m, 3) int.

    Returns
    -------
    A : (..., m) float64 array
        Half the length of each cross product of :func:`face_normals`.
    """
    return 0.5 * np.linalg.norm(face_normals(V, F, unit=False), axis=-1)


def vertex_normals(V, F) -> np.ndarray:
    """Area-weighted unit vertex normals, batched over meshes.

    Parameters as in :func:`face_normals`: ``V`` (..., n, 3) float, ``F`` (m, 3) int.

    Returns
    -------
    N : (..., n, 3) float64 array
        Unit vectors; a vertex in no face gets the zero vector.

    Notes
    -----
    :math:`n_i \\propto \\sum_{f \\ni i} (v_1 - v_0) \\times (v_2 - v_0)`, i.e. face normals weighted
    by twice the face area.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    Nf = face_normals(V, F, unit=False)  # (..., m, 3)
    n, m = V.shape[-2], F.shape[0]
    # Vertex-face incidence: one sparse product sums every face normal into its three corners.
    incidence = scipy.sparse.csr_matrix(
        (np.ones(3 * m), (F.T.ravel(), np.tile(np.arange(m), 3))), shape=(n, m)
    )
    lead = Nf.shape[:-2]
    flat = np.moveaxis(Nf, -2, 0).reshape(m, -1)
    N = np.moveaxis((incidence @ flat).reshape((n,) + lead + (3,)), 0, -2)
    length = np.linalg.norm(N, axis=-1, keepdims=True)
    return N / np.where(length > 0, length, 1.0)


# --------------------------------------------------------------------------------------------
# I/O


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"unsupported mesh format {path.suffix!r} for {path}; use one of {MESH_SUFFIXES}")
    return suffix[1:]


#: Bytes of each PLY scalar type, for the least size a binary body of the declared counts takes.
_PLY_BYTES = {b"char": 1, b"uchar": 1, b"int8": 1, b"uint8": 1, b"short": 2, b"ushort": 2, b"int16": 2,
              b"uint16": 2, b"int": 4, b"uint": 4, b"int32": 4, b"uint32": 4, b"float": 4, b"float32": 4,
              b"double": 8, b"float64": 8}


#: An OBJ vertex or face line with fewer than 3 entries (a file cut short ends in one), and a face line.
_SHORT_OBJ_LINE = re.compile(rb"^[ \t]*(v|f)(?:[ \t]+\S+){0,2}[ \t]*\r?$", re.MULTILINE)
_OBJ_FACE = re.compile(rb"^[ \t]*f[ \t]", re.MULTILINE)


def _incomplete(path: Path, number: int, line: bytes, more: bool, needs: str) -> ValueError:
    """The error for an incomplete line: truncated when nothing follows it, else damaged."""
    text = line.strip().decode("utf-8", "replace")[:60]
    if more:
        return ValueError(f"{path} is damaged: line {number} {text!r} is incomplete ({needs})")
    return ValueError(f"{path} is truncated: it ends in the incomplete line {number} {text!r} ({needs}); "
                      "write or copy the file again")


def _declared_obj(path: Path):
    """(None, face lines) of an OBJ file, refusing a vertex or face line with fewer than 3 entries."""
    data = path.read_bytes()
    short = _SHORT_OBJ_LINE.search(data)
    if short:
        needs = "a face needs 3 vertex indices" if short.group(1) == b"f" else "a vertex needs 3 coordinates"
        raise _incomplete(path, data.count(b"\n", 0, short.start()) + 1, short.group(0),
                          bool(data[short.end():].strip()), needs)
    return None, len(_OBJ_FACE.findall(data))


def _declared_ply(path: Path):
    """(vertices, faces) a PLY header declares, refusing a body too short to hold them."""
    elements, binary = [], True              # [name, count, least bytes of one record]
    with open(path, "rb") as f:
        magic = f.readline()
        for line in f:
            words = line.split()
            if words[:1] == [b"format"] and len(words) > 1:
                binary = words[1] != b"ascii"
            elif words[:1] == [b"element"] and len(words) == 3 and words[2].isdigit():
                elements.append([words[1], int(words[2]), 0])
            elif words[:1] == [b"property"] and elements and len(words) >= 3:
                if words[1] == b"list" and len(words) >= 5:
                    # a face has 3 vertex indices at least: shorter records are not triangles either
                    least = 3 if words[4] in (b"vertex_indices", b"vertex_index") else 0
                    elements[-1][2] += _PLY_BYTES.get(words[2], 1) + least * _PLY_BYTES.get(words[3], 1)
                else:
                    elements[-1][2] += _PLY_BYTES.get(words[1], 1)
            elif words[:1] == [b"end_header"]:
                break
        else:
            if magic.strip() == b"ply":
                raise ValueError(f"{path} is truncated: its header ends before end_header; write or copy the "
                                 "file again")
            return None, None                # not a PLY header: trimesh says what it is not
        counts = {name: count for name, count, _ in elements}
        declared = f"{counts.get(b'vertex', 0)} vertices and {counts.get(b'face', 0)} faces"
        if binary:
            need, have = sum(count * least for _, count, least in elements), path.stat().st_size - f.tell()
            if have < need:
                raise ValueError(f"{path} is truncated: its header declares {declared}, at least {need} bytes, "
                                 f"but only {have} bytes follow it; write or copy the file again")
        else:
            need, have = sum(counts.values()), sum(1 for line in f if line.strip())
            if have < need:
                raise ValueError(f"{path} is truncated: its header declares {declared}, {need} lines, but only "
                                 f"{have} lines follow it; write or copy the file again")
    return counts.get(b"vertex"), counts.get(b"face")


def _declared_off(path: Path):
    """(vertices, faces) an OFF header declares, refusing missing lines or a last one cut short."""
    with open(path, "rb") as f:
        lines = [(number, line) for number, line in enumerate(f, 1) if line.split(b"#")[0].strip()]
    words = [line.split(b"#")[0].split() for _, line in lines[:2]]
    if not words or not words[0][0].endswith(b"OFF"):
        return None, None
    head, start = words[0][1:], 1                   # "OFF nv nf ne", or the counts on the next line
    if not head and len(words) > 1:
        head, start = words[1], 2
    if len(head) < 2 or not (head[0].isdigit() and head[1].isdigit()):
        return None, None                    # trimesh names what is wrong with the header
    n_vertices, n_faces = int(head[0]), int(head[1])
    body = lines[start:start + n_vertices + n_faces]
    if len(body) < n_vertices + n_faces:
        raise ValueError(f"{path} is truncated: its header declares {n_vertices} vertices and {n_faces} faces, but "
                         f"only {len(body)} of their lines follow it; write or copy the file again")
    if not body:
        return n_vertices, n_faces
    number, line = body[-1]
    last = line.split(b"#")[0].split()
    if n_faces:
        short = not last[0].isdigit() or len(last) < 1 + max(3, int(last[0]))
    else:
        short = len(last) < 3
    if short:
        raise _incomplete(path, number, line, start + len(body) < len(lines),
                          "a vertex needs 3 coordinates, a face its count and 3 vertex indices at least")
    return n_vertices, n_faces


def _declared_counts(path: Path, file_type: str):
    """(vertices, faces) the file itself declares, before trimesh parses (and triangulates) it; None
    where the format does not say (an OBJ's vertices). Raises ``ValueError`` for a truncated file:
    trimesh would read it as fewer faces (which looks like polygons split into triangles) or fail
    with a parser's message."""
    return {"obj": _declared_obj, "ply": _declared_ply, "off": _declared_off}[file_type](path)


def load_mesh(path, *, fix_winding: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Load a triangle mesh, keeping its vertex order and faces exactly as stored.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.obj``, ``.ply`` or ``.off`` file.
    fix_winding : bool
        Repair inconsistently wound faces instead of refusing them (Notes).

    Returns
    -------
    V : (n, 3) float64 array
    F : (m, 3) int64 array
        As stored, except for the faces ``fix_winding`` flipped.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        If the format is unsupported, the file is truncated or damaged (a last line cut short, fewer
        vertices or faces than a PLY or OFF header declares: named so, not as polygons), holds no
        single triangle mesh, holds quads or other polygons, the mesh fails :func:`validate_mesh`,
        or its faces are inconsistently wound (:func:`check_consistent_winding`) and
        ``fix_winding`` is false or cannot help (a non-orientable surface).

    Notes
    -----
    trimesh is called with ``process=False`` and ``maintain_order=True`` so that it neither merges
    duplicate vertices nor reorders them: the correspondence between meshes of a data set lives in
    the vertex order.

    ``fix_winding=True`` lets ``trimesh.repair.fix_winding`` find the faces to flip, which depends
    on the connectivity only, so every file of a shared-connectivity data set is repaired alike.
    trimesh orients each connected component like one of its faces; where that turns most of a
    component's faces over, the complement is flipped instead, so the winding most of the file
    uses (and the side its normals face) is kept.  A face is flipped by swapping its last two
    vertices, so it keeps its first one; unflipped faces and the vertices are untouched.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no mesh file at {path}")
    file_type = _check_suffix(path)
    n_vertices, n_faces = _declared_counts(path, file_type)
    try:
        mesh = trimesh.load(path, file_type=file_type, process=False, maintain_order=True, force="mesh")
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"could not read {path} as a {file_type.upper()} mesh: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangle mesh")
    if n_faces is not None and n_faces < len(mesh.faces):
        # trimesh splits quads and polygons into triangles, which would silently change the
        # connectivity (and differ from how other tools triangulate them).
        raise ValueError(
            f"{path} has polygons with more than 3 vertices ({n_faces} faces read as "
            f"{len(mesh.faces)} triangles); only triangle meshes are supported: triangulate it first"
        )
    for what, declared, read in (("faces", n_faces, len(mesh.faces)), ("vertices", n_vertices, len(mesh.vertices))):
        if declared is not None and declared != read:
            raise ValueError(f"{path} is damaged: it declares {declared} {what} but {read} could be read; write "
                             "or copy the file again")
    try:
        V, F = validate_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        if fix_winding:
            F = _fixed_winding(mesh, F)
        check_consistent_winding(F)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return V, F


def _fixed_winding(mesh: trimesh.Trimesh, F: np.ndarray) -> np.ndarray:
    """``F`` with the faces flipped that ``trimesh.repair.fix_winding`` picks (see :func:`load_mesh`)."""
    trimesh.repair.fix_winding(mesh)
    turned = np.any(np.asarray(mesh.faces) != F, axis=1)   # trimesh reverses the faces it flips
    component = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(F))
    most = np.bincount(component, weights=turned) > 0.5 * np.bincount(component)
    flip = turned != most[component]
    F = F.copy()
    F[flip] = F[flip][:, [0, 2, 1]]
    return F


def _binary_ply(V: np.ndarray, F: np.ndarray) -> bytes:
    # trimesh writes PLY positions as float32, which would lose half the digits of every
    # coordinate; this writer keeps doubles (trimesh reads them back as such).
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by dsm_lite\n"
        f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    faces = np.empty(len(F), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    faces["count"] = 3
    faces["index"] = F
    return header.encode("ascii") + V.astype("<f8").tobytes() + faces.tobytes()


def save_mesh(path, V, F) -> Path:
    """Save a triangle mesh so that :func:`load_mesh` gives back the same arrays.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; the suffix (``.obj``, ``.ply``, ``.off``) picks the format.  PLY is written
        in binary with double-precision positions and round-trips them bit for bit; OBJ and OFF
        are text with 17 decimals.
    V : (n, 3) float array
    F : (m, 3) int array

    Returns
    -------
    path : pathlib.Path

    Notes
    -----
    The file is written next to its destination and renamed into place, so an interrupted save
    never leaves a truncated mesh behind.
    """
    path = Path(path)
    file_type = _check_suffix(path)
    V, F = validate_mesh(V, F, check_area=False)
    if V.ndim != 2:
        raise ValueError(f"save_mesh writes one mesh: vertices must have shape (n, 3), got {V.shape}")
    mesh = trimesh.Trimesh(vertices=V, faces=F, process=False)
    if file_type == "ply":
        data = _binary_ply(V, F)
    elif file_type == "obj":
        data = mesh.export(file_type="obj", digits=17, include_normals=False, include_texture=False)
    else:
        data = mesh.export(file_type="off", digits=17)
    data = data.encode() if isinstance(data, str) else data
    return atomic_write(path, lambda f: f.write(data))


# --------------------------------------------------------------------------------------------
# rigid alignment


def kabsch(A, B) -> np.ndarray:
    """Rotations that best map centred point sets ``A`` onto ``B`` (no reflection, no scaling).

    Parameters
    ----------
    A, B : (..., n, 3) float arrays
        Centred point sets in correspondence; leading axes broadcast.

    Returns
    -------
    R : (..., 3, 3) float64 array
        Proper rotations (det R = +1) minimising :math:`\\sum_i \\|R a_i - b_i\\|^2`.

    Notes
    -----
    With :math:`H = A^\\top B = U \\Sigma W^\\top`, :math:`R = W\\,\\mathrm{diag}(1, 1, d)\\,U^\\top`,
    :math:`d = \\operatorname{sign}\\det(W U^\\top)`, which excludes reflections.
    """
    H = np.swapaxes(A, -1, -2) @ B
    U, _, Wt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Wt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.broadcast_to(np.eye(3), d.shape + (3, 3)).copy()
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    return np.swapaxes(Wt, -1, -2) @ D @ np.swapaxes(U, -1, -2)


def mirrored_meshes(Q, target) -> np.ndarray:
    """Which centred meshes only a reflection maps onto ``target``: no rotation can align them.

    Parameters
    ----------
    Q : (B, n, 3) float64 array
        Meshes with their vertex centroids at the origin, in correspondence with ``target``.
    target : (n, 3) float64 array
        The mesh they are aligned to (centred here).

    Returns
    -------
    indices : (k,) int64 array
        Ascending indices ``b`` of the mirrored meshes; empty when none is.

    Notes
    -----
    With the cross-covariance :math:`H_b = Q_b^\\top (T - \\bar T)`, mesh :math:`b` is mirrored
    when :math:`\\det H_b < 0`, so that the best orthogonal map is a reflection, and
    :math:`\\sigma_3(H_b) > \\texttt{MIRROR\\_RTOL}\\,\\sigma_1(H_b)`: a (nearly) planar mesh's
    mirror image is also a rotation of it, and is not counted. The inputs are trusted (the
    public entry points that call this, :func:`align` and :meth:`Alignment.align_new`, check them).
    """
    H = np.swapaxes(Q, -1, -2) @ (target - target.mean(axis=0))
    sigma = np.linalg.svd(H, compute_uv=False)
    return np.flatnonzero((np.linalg.det(H) < 0) & (sigma[:, 2] > MIRROR_RTOL * sigma[:, 0]))


def warn_mirrored(what: str) -> None:
    """Issue the :class:`AlignmentWarning` for mirror images found by :func:`mirrored_meshes`.

    Parameters
    ----------
    what : str
        Which meshes are mirrored, the start of the message ("mesh 3 (1 of 20) is a mirror
        image of the data set's mean").

    Warns
    -----
    AlignmentWarning
        ``what`` followed by the remedy, attributed to the caller of the function that calls
        this (``stacklevel=3``): the user's call of the public entry point.
    """
    warnings.warn(f"{what}: no rotation aligns a mirror image, so its aligned copy stays mirrored; mirror "
                  "it back (negate one coordinate) first", AlignmentWarning, stacklevel=3)


@dataclass(frozen=True)
class Alignment:
    """Per-mesh rigid transforms and the common scale of an aligned data set.

    A raw mesh ``P_b`` maps to the aligned frame by ``scale * (P_b - centroids[b]) @ rotations[b].T``.

    Attributes
    ----------
    rotations : (B, 3, 3) float64 array
        Proper rotations, one per mesh.
    centroids : (B, 3) float64 array
        Vertex centroid of each raw mesh.
    scale : float
        The one uniform scale shared by the whole data set.
    mean : (n, 3) float64 array
        The generalised-Procrustes mean in the aligned frame.
    n_iterations : int
        Procrustes iterations used (0 for :meth:`align_new`, which reuses a fixed mean).
    """

    rotations: np.ndarray
    centroids: np.ndarray
    scale: float
    mean: np.ndarray
    n_iterations: int = 0

    def to_aligned(self, P) -> np.ndarray:
        """Map raw meshes, one per stored transform, to the aligned frame: (B, n, 3) -> (B, n, 3)."""
        P = self._check_stack(P)
        return self.scale * (P - self.centroids[:, None, :]) @ np.swapaxes(self.rotations, -1, -2)

    def to_input(self, P_aligned) -> np.ndarray:
        """Map aligned meshes back to each input mesh's own frame: (B, n, 3) -> (B, n, 3)."""
        P = self._check_stack(P_aligned)
        return (P / self.scale) @ self.rotations + self.centroids[:, None, :]

    def align_new(self, P) -> tuple[np.ndarray, "Alignment"]:
        """Align new meshes to this data set's mean and scale.

        Parameters
        ----------
        P : (n, 3) or (B, n, 3) float array
            Raw meshes with the data set's connectivity, in any rigid pose.

        Returns
        -------
        P_aligned : same shape as ``P``
        transforms : Alignment
            The new meshes' transforms (sharing this data set's ``scale`` and ``mean``).

        Warns
        -----
        AlignmentWarning
            For a mesh that is a mirror image of the mean (as in :func:`align`).
        """
        P = validate_vertices(P)
        single = P.ndim == 2
        P = P[None] if single else P
        if P.shape[1] != self.mean.shape[0]:
            raise ValueError(
                f"meshes have {P.shape[1]} vertices but the data set's mean has {self.mean.shape[0]}"
            )
        centroids = P.mean(axis=1)
        mirrored = mirrored_meshes(P - centroids[:, None], self.mean)
        if mirrored.size:
            warn_mirrored(f"mesh {int(mirrored[0])} ({mirrored.size} of {len(P)}) is a mirror image of the "
                          "data set's mean")
        R = kabsch(P - centroids[:, None], self.mean[None] / self.scale)
        transforms = Alignment(R, centroids, self.scale, self.mean, 0)
        aligned = transforms.to_aligned(P)
        return (aligned[0] if single else aligned), transforms

    def _check_stack(self, P) -> np.ndarray:
        P = validate_vertices(P)
        if P.ndim != 3 or P.shape[0] != len(self.rotations) or P.shape[1] != self.mean.shape[0]:
            raise ValueError(
                f"expected {len(self.rotations)} meshes of {self.mean.shape[0]} vertices, "
                f"shape ({len(self.rotations)}, {self.mean.shape[0]}, 3); got {P.shape}"
            )
        return P


def procrustes_mean(update, mean, size, max_iter: int = 100, tol: float = 1e-13):
    """Iterate generalised Procrustes' mean to a fixed point: ``mean <- update(mean)``.

    ``update`` maps a mean (n, 3) to the average of the meshes rotated onto it (however the meshes
    are held: :func:`align` has them in memory, :mod:`dsm_lite.store` reads them in chunks). Stops
    when the mean moves by at most ``tol * size`` in one iteration, or warns (AlignmentWarning)
    after ``max_iter``. Returns (mean, iterations).
    """
    for iteration in range(1, max_iter + 1):
        new_mean = update(mean)
        step = np.linalg.norm(new_mean - mean)
        mean = new_mean
        if step <= tol * size:
            return mean, iteration
    warnings.warn(f"generalised Procrustes did not converge in max_iter={max_iter} iterations: the mean "
                  f"still moved by {step / size:.3g} of its size in the last one (tol={tol:g}); the "
                  "alignment is the last iterate. Raise max_iter or tol", AlignmentWarning, stacklevel=3)
    return mean, max_iter


def align(P, *, reference=None, max_iter: int = 100, tol: float = 1e-13) -> tuple[np.ndarray, Alignment]:
    """Rigidly align a data set of meshes to its mean and scale it into a cube of side 2.

    Parameters
    ----------
    P : (B, n, 3) float array
        Raw meshes sharing connectivity, each in its own rigid pose.
    reference : (n, 3) float array, optional
        Fixes the orientation of the result: the converged mean is rotated onto it.  Default: the
        first mesh, so the aligned data set keeps that mesh's orientation.
    max_iter : int
        Most generalised-Procrustes iterations.
    tol : float
        Stop when the mean moves by less than ``tol`` times its size in one iteration.

    Returns
    -------
    P_aligned : (B, n, 3) float64 array
        Every mesh centred at the origin, rotated onto the common mean, all scaled by one factor so
        that every vertex lies in the unit ball, hence in the cube :math:`[-1, 1]^3`.
    transforms : Alignment
        Per-mesh rotations and centroids, the common scale and the mean; ``transforms.to_input``
        maps results back and ``transforms.align_new`` aligns further meshes.

    Warns
    -----
    AlignmentWarning
        If the iteration stops at ``max_iter`` without meeting ``tol`` (the result is then the last
        iterate), or a mesh is a mirror image of the mean (or the mean of ``reference``): the best
        orthogonal map between them has determinant -1, which no rotation reproduces
        (``MIRROR_RTOL``).

    Notes
    -----
    Generalised Procrustes analysis without per-mesh scaling (differences in size are shape):
    centre every mesh, then repeat :math:`R_b = \\mathrm{Kabsch}(P_b, \\bar P)`,
    :math:`\\bar P \\leftarrow \\frac1B \\sum_b P_b R_b^\\top` until :math:`\\bar P` is stable.  The
    scale :math:`s = 1 / \\max_{b,i} \\|R_b (p_{bi} - c_b)\\|` is rotation invariant, so aligning
    rigidly moved copies of a data set returns the same meshes up to one global rigid motion.
    Used in: ``00_synthetic_faces.ipynb``.
    """
    if np.ndim(P) != 3 or np.shape(P)[0] == 0:
        raise ValueError(f"align takes a stack of B >= 1 meshes of shape (B, n, 3), got {np.shape(P)}")
    P = validate_vertices(P)
    max_iter = check_int(max_iter, "max_iter", 1)
    if not (np.isscalar(tol) and tol >= 0):
        raise ValueError(f"tol must be a number >= 0, got {tol!r}")
    centroids = P.mean(axis=1)
    Q = P - centroids[:, None, :]
    if reference is None:
        target = Q[0]
    else:
        reference = validate_vertices(reference, "reference")
        if reference.shape != Q.shape[1:]:
            raise ValueError(f"reference must have shape {Q.shape[1:]}, got {reference.shape}")
        target = reference - reference.mean(axis=0)
        if np.linalg.matrix_rank(target, tol=1e-9 * max(np.abs(target).max(), 1e-300)) < 2:
            raise ValueError("reference must not lie on a line or at a point: it defines no orientation")
    sizes = np.linalg.norm(Q, axis=(1, 2))
    if (sizes == 0).any():
        raise ValueError(f"mesh {int(np.argmax(sizes == 0))} has all its vertices at one point; nothing to align")

    mean, iteration = procrustes_mean(lambda m: (Q @ np.swapaxes(kabsch(Q, m[None]), -1, -2)).mean(axis=0),
                                      Q[0], sizes[0], max_iter, tol)

    mirrored = mirrored_meshes(Q, mean)
    if mirrored.size:
        warn_mirrored(f"mesh {int(mirrored[0])} ({mirrored.size} of {len(Q)}) is a mirror image of the "
                      "data set's mean")
    if reference is not None and mirrored_meshes(mean[None], target).size:
        warn_mirrored("the data set's mean is a mirror image of reference")
    # Fix the remaining global rotation: rotate the converged mean onto the reference frame.
    G = kabsch(mean, target)
    R = kabsch(Q, (mean @ G.T)[None])
    rotated = Q @ np.swapaxes(R, -1, -2)
    scale = 1.0 / np.linalg.norm(rotated, axis=-1).max()
    P_aligned = scale * rotated
    return P_aligned, Alignment(R, centroids, float(scale), P_aligned.mean(axis=0), iteration)
