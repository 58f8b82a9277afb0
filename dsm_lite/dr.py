"""Deformation representation (DR): per-vertex deformation gradients as rotation and stretch.

A deformed mesh ``P'`` that shares its connectivity with a reference mesh ``P`` (in
``dsm_lite`` the reference is the data set's mean face and ``P'`` a mesh's high band) is described
at every vertex by the 3×3 matrix ``T_i`` that best maps the reference's one-ring edges onto the
deformed ones. Its polar decomposition ``T_i = R_i S_i`` splits it into a rotation and a symmetric
stretch; the 9 features of a vertex are the rotation vector of ``R_i`` (3) and the upper triangle
of ``S_i - I`` (6). Rotation vectors and stretches can be added and scaled, which raw matrices and
raw coordinates of a rotated detail cannot do meaningfully.

:class:`DeformationRepresentation` precomputes everything that depends only on the reference
(weights, the per-vertex fitting operator, the factorised Laplacian of the inverse), so that
``encode`` and ``decode`` of a whole batch cost a few sparse products, one batched polar
decomposition and one multi-right-hand-side triangular solve.

Conventions
-----------
* Feature layout, per vertex: ``[r_x, r_y, r_z, s_00, s_01, s_02, s_11, s_12, s_22]`` with
  ``r = log R`` as a rotation vector (angle ``|r|`` in ``[0, π]`` about ``r / |r|``) and
  ``s_ab = (S - I)_ab``; ``S`` is symmetric, so this upper triangle determines it.
* Weights: the cotangent weights ``w_ij = (cot α_ij + cot β_ij) / 2`` of the reference (see
  :mod:`dsm_lite.laplacian`) after the rule in :func:`fit_weights`; the same weights are used to
  fit ``T_i`` and to integrate it back, which is what makes similarity transforms exact.
* Translation: features do not see it. Decoded meshes are placed with their vertex centroid at
  the reference's vertex centroid unless ``centroid=`` says otherwise.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as sla
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.spatial.transform import Rotation

from dsm_lite._checks import check_int
from dsm_lite.laplacian import corner_cotangents
from dsm_lite.mesh import check_finite, edge_face_counts, edge_keys, validate_mesh

__all__ = [
    "DeformationRepresentation",
    "polar_decomposition",
    "gradients_to_features",
    "features_to_gradients",
    "fit_weights",
    "DEFAULT_REFINE",
    "N_FEATURES",
    "NORMAL_WEIGHT",
    "STRETCH_FLOOR",
    "WEIGHT_FLOOR",
]

#: Features per vertex: 3 for the rotation vector, 6 for the upper triangle of ``S - I``.
N_FEATURES = 9
#: Weight of the normal pair in the one-ring fit, as a multiple of the mean edge weight of the
#: ring. Any positive value makes the 3×3 fit well posed at a flat vertex and keeps similarity
#: transforms exact; it trades clean features against a faithful round trip: a smaller weight
#: round-trips slightly better but lets the stretch along the normal soak up curvature changes, so
#: those features grow several times larger and noisy (notebook 03's exercise 1 measures the trade
#: on the synthetic faces' high bands).
NORMAL_WEIGHT = 0.1
#: Edge weights are at least this fraction of the mean absolute cotangent weight (see
#: :func:`fit_weights`), so that every edge of a ring takes part in the fit and the integration.
WEIGHT_FLOOR = 1e-3
#: Smallest eigenvalue of a stretch ``S`` that :meth:`DeformationRepresentation.decode` integrates;
#: below it (a singular or indefinite ``S``, which would collapse a one-ring or turn it inside out)
#: the eigenvalue is raised to it. The high bands of the 200 default synthetic faces have
#: eigenvalues in [0.64, 1.56], far above it.
STRETCH_FLOOR = 1e-2
#: Fixed-point refinement steps that every DR decode runs unless told otherwise
#: (:meth:`DeformationRepresentation.decode` and ``round_trip``, the DR representations of
#: :mod:`dsm_lite.features` and :class:`~dsm_lite.features.BandPipeline`). Chosen from notebook
#: 03's round-trip table (section 4: the synthetic faces' high band, people unseen in training),
#: whose asserts hold what this says: the error falls from about a quarter of the band to about
#: 2 % by the fifth step, and each later step buys less than half a point for another encode and
#: decode (``benchmarks/bench_dr.py`` times them). Features that carry noise, as a network's outputs do, decode
#: better with fewer steps (section 6.3); a live view that must redraw quickly can pass
#: ``refine=0``, or take fewer steps Anderson-accelerated (``decode``'s ``anderson``).
DEFAULT_REFINE = 5

# Tikhonov weight of the Anderson least-squares solve, relative to the trace of its Gram matrix:
# it bounds the solve's condition number near 1e10 when the residual differences become nearly
# parallel, as they do once the iteration has converged along all but a few modes.
_ANDERSON_REGULARISATION = 1e-10

_UPPER = np.triu_indices(3)
# Batches are encoded and decoded this many vertices (meshes × n) at a time, bounding the
# work space to a few (chunk, 3, 3) arrays whatever the batch size.
_CHUNK_VERTICES = 1 << 18
# Largest band (entries) of the reordered Laplacian factorised by banded Cholesky: 256 MB.
_BANDED_MAX_ENTRIES = 1 << 25


def polar_decomposition(T):
    """Polar decomposition ``T = R S`` with a proper rotation ``R`` and a symmetric ``S``.

    Parameters
    ----------
    T : (..., 3, 3) float array
        Matrices to decompose, any determinant.

    Returns
    -------
    R : (..., 3, 3) float64 array
        Rotations, ``Rᵀ R = I`` and ``det R = +1``.
    S : (..., 3, 3) float64 array
        Symmetric; positive definite where ``det T > 0``; with one negative eigenvalue where
        ``det T < 0``.

    Notes
    -----
    With the singular value decomposition :math:`T = U \\Sigma V^\\top` and
    :math:`D = \\operatorname{diag}(1, 1, \\det(U V^\\top))`,

    .. math::
        R = U D V^\\top, \\qquad S = V D \\Sigma V^\\top, \\qquad R S = U \\Sigma V^\\top = T.

    For :math:`\\det T > 0` this is the usual polar decomposition (:math:`S` positive definite).
    A reflection (:math:`\\det T < 0`) cannot be written as a rotation times a positive
    definite matrix; the rule above keeps :math:`R` a rotation and moves the reflection into
    :math:`S`, along its smallest singular direction, so that ``T`` is still recovered exactly.

    Used in: notebooks/03_dr_features.ipynb
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (3, 3):
        raise ValueError(f"T must have shape (..., 3, 3), got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("T must be finite, got NaN or infinite entries")
    U, sigma, Vt = np.linalg.svd(T)
    D = np.ones_like(sigma)
    det = np.linalg.det(U @ Vt)
    D[..., 2] = np.where(det < 0, -1.0, 1.0)
    R = (U * D[..., None, :]) @ Vt
    S = (np.swapaxes(Vt, -1, -2) * (D * sigma)[..., None, :]) @ Vt
    return R, 0.5 * (S + np.swapaxes(S, -1, -2))


def gradients_to_features(T):
    """DR features of deformation gradients: rotation vector of R, upper triangle of S - I.

    Parameters
    ----------
    T : (..., 3, 3) float array
        Deformation gradients.

    Returns
    -------
    features : (..., 9) float64 array
        ``[log R (3), (S - I)_00, _01, _02, _11, _12, _22]`` with ``T = R S`` from
        :func:`polar_decomposition`.

    Notes
    -----
    :math:`\\log R` is the rotation vector :math:`\\theta\\,\\hat a` with :math:`\\theta \\in
    [0, \\pi]`, from scipy's ``Rotation.as_rotvec`` (accurate up to and at :math:`\\pi`). At
    exactly :math:`\\pi` the axis sign is arbitrary (both vectors give the same rotation), so
    features of rotations near a half turn can flip sign between neighbouring vertices; the
    high band of a face rotates by a few degrees at most.

    Used in: notebooks/03_dr_features.ipynb
    """
    R, S = polar_decomposition(T)
    features = np.empty(R.shape[:-2] + (N_FEATURES,))
    features[..., :3] = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))
    features[..., 3:] = (S - np.eye(3))[..., _UPPER[0], _UPPER[1]]
    return features


def features_to_gradients(features):
    """Deformation gradients ``T = exp(r) S`` from DR features (inverse of gradients_to_features).

    Parameters
    ----------
    features : (..., 9) float array
        Rotation vector (3) then the upper triangle of ``S - I`` (6).

    Returns
    -------
    T : (..., 3, 3) float64 array

    Notes
    -----
    :math:`T = \\exp([r]_\\times)\\,(I + \\Delta S)` with :math:`\\Delta S` the symmetric matrix
    whose upper triangle is ``features[..., 3:]``. Any rotation vector is accepted (angles above
    :math:`\\pi` wrap), so decoded network outputs need no clipping.

    Used in: notebooks/03_dr_features.ipynb
    """
    features = np.asarray(features, dtype=np.float64)
    if features.ndim < 1 or features.shape[-1] != N_FEATURES:
        raise ValueError(f"features must have shape (..., {N_FEATURES}), got {features.shape}")
    flat = features.reshape(-1, N_FEATURES)
    R = Rotation.from_rotvec(flat[:, :3]).as_matrix()
    S = np.empty_like(R)
    S[:, _UPPER[0], _UPPER[1]] = flat[:, 3:]
    S[:, _UPPER[1], _UPPER[0]] = flat[:, 3:]
    S += np.eye(3)
    return (R @ S).reshape(features.shape[:-1] + (3, 3))


def _proper_stretch(features):
    """``features`` (..., 9) with every stretch's eigenvalues raised to at least ``STRETCH_FLOOR``.

    Positive definiteness of ``S - STRETCH_FLOOR·I`` is tested by its leading principal minors
    (Sylvester), so that only the few failing stretches pay for an eigendecomposition.
    """
    f = features[..., 3:]
    a, b, c, d, e, g = np.moveaxis(f, -1, 0)      # upper triangle 00, 01, 02, 11, 12, 22 of S - I
    shift = 1.0 - STRETCH_FLOOR                    # diagonal of S - STRETCH_FLOOR·I is that of S - I plus this
    a, d, g = a + shift, d + shift, g + shift
    det = a * (d * g - e * e) - b * (b * g - e * c) + c * (b * e - d * c)
    bad = ~((a > 0) & (a * d - b * b > 0) & (det > 0))
    if not bad.any():
        return features
    upper = f[bad]
    S = np.empty((len(upper), 3, 3))
    S[:, _UPPER[0], _UPPER[1]] = upper
    S[:, _UPPER[1], _UPPER[0]] = upper
    S += np.eye(3)
    lam, Q = np.linalg.eigh(S)
    S = (Q * np.maximum(lam, STRETCH_FLOOR)[:, None, :]) @ np.swapaxes(Q, -1, -2)
    out = features.copy()
    out[bad, 3:] = (S - np.eye(3))[:, _UPPER[0], _UPPER[1]]
    return out


def _feature_round_trip(T):
    """What decoding the features of gradients ``T`` integrates: polar decomposition, rotation
    vectors, the stretch projection, and back (at every matrix)."""
    return features_to_gradients(_proper_stretch(gradients_to_features(T)))


def _re_encoded_gradients(T):
    """:func:`_feature_round_trip` of ``T``, doing the work only where it is not the identity.

    With ``T = R S`` (:func:`polar_decomposition`) the round trip rebuilds ``R`` from its rotation
    vector and ``S`` from its upper triangle, so it returns ``T`` itself (to rounding) unless the
    stretch is projected: the eigenvalues of ``S`` are the singular values of ``T``, the smallest
    with the sign of ``det T``, so ``T`` passes unchanged exactly where ``det T > 0`` and
    ``TᵀT - STRETCH_FLOOR² I`` is positive definite (Sylvester's leading minors). Only the other
    matrices, mirrored or nearly singular fits, pay for the decomposition. This is what makes the
    refinement steps of :meth:`DeformationRepresentation.decode` cheap.
    """
    c0, c1, c2 = T[..., :, 0], T[..., :, 1], T[..., :, 2]
    det = np.einsum("...i,...i->...", c0, np.cross(c1, c2))
    g00, g01, g02 = (c0 * c0).sum(-1), (c0 * c1).sum(-1), (c0 * c2).sum(-1)
    g11, g12, g22 = (c1 * c1).sum(-1), (c1 * c2).sum(-1), (c2 * c2).sum(-1)
    floor = STRETCH_FLOOR ** 2
    a, d, g = g00 - floor, g11 - floor, g22 - floor
    minor3 = a * (d * g - g12 * g12) - g01 * (g01 * g - g12 * g02) + g02 * (g01 * g12 - d * g02)
    bad = ~((det > 0) & (a > 0) & (a * d - g01 * g01 > 0) & (minor3 > 0))
    if not bad.any():
        return T
    out = T.copy()
    out[bad] = _feature_round_trip(T[bad])
    return out


# --------------------------------------------------------------------------------------------
# reference-mesh quantities


def fit_weights(V, F):
    """Edge weights used by DR: cotangent weights, made positive.

    Parameters
    ----------
    V : (n, 3) float64 array
        Reference vertex positions.
    F : (m, 3) int array
        Triangles.

    Returns
    -------
    edges : (e, 2) int64 array
        Unique undirected edges ``(i, j)``, ``i < j``.
    weights : (e,) float64 array
        Positive weight of each edge.

    Notes
    -----
    With the cotangent weight :math:`w_{ij} = \\tfrac12(\\cot\\alpha_{ij} + \\cot\\beta_{ij})`
    (one angle on a boundary edge),

    .. math::
        c_{ij} = \\max\\bigl(|w_{ij}|,\\ \\varepsilon\\,\\overline{|w|}\\bigr),
        \\qquad \\varepsilon = \\texttt{WEIGHT\\_FLOOR} = 10^{-3}.

    A negative :math:`w_{ij}` (a non-Delaunay edge, whose opposite angles sum to more than
    :math:`\\pi`) would reward a fit that *mismatches* that edge and can make the integration
    system indefinite; its absolute value keeps the edge's influence and makes the
    integration matrix a graph Laplacian with positive weights, positive semi-definite with the
    constants as its only null space on a connected mesh. The floor keeps edges whose
    cotangents cancel (the diagonals of a right-angled grid) in the fit.

    Used in: notebooks/03_dr_features.ipynb
    """
    cot, _ = corner_cotangents(V, F)
    F = np.asarray(F, dtype=np.int64)
    n = V.shape[0]
    edges, _ = edge_face_counts(F)
    # Corner c of a face is opposite the edge (F[c+1], F[c+2]).
    i = F[:, [1, 2, 0]].ravel()
    j = F[:, [2, 0, 1]].ravel()
    index = np.searchsorted(edge_keys(edges[:, 0], edges[:, 1], n), edge_keys(i, j, n))
    w = 0.5 * np.bincount(index, weights=cot.ravel(), minlength=len(edges))
    c = np.abs(w)
    return edges, np.maximum(c, WEIGHT_FLOOR * c.mean())


def _area_normals(P, F, incidence):
    """Sum of the incident faces' (v1 - v0) × (v2 - v0), per vertex: (b, n, 3) -> (b, n, 3)."""
    b, n, _ = P.shape
    v0, v1, v2 = (P.take(F[:, c], axis=1) for c in range(3))
    N = np.cross(v1 - v0, v2 - v0)                                    # (b, m, 3)
    flat = incidence @ N.transpose(1, 0, 2).reshape(len(F), 3 * b)    # (n, 3b)
    return flat.reshape(n, b, 3).transpose(1, 0, 2)


def _edge_scaled(N):
    """``N / sqrt|N|``: an area vector rescaled to the length of an edge (zero stays zero)."""
    length = np.linalg.norm(N, axis=-1, keepdims=True)
    return N / np.sqrt(np.where(length > 0, length, 1.0))


def _factorise(A):
    """A solver ``b -> A⁻¹ b`` for a sparse symmetric positive definite ``A``, factorised once.

    Reverse Cuthill-McKee reordering gives a surface mesh's Laplacian a band of width about
    ``sqrt(n)``; LAPACK's banded Cholesky then factorises it in milliseconds and solves hundreds
    of right-hand sides 5-10× faster than SuperLU's multi-column solve. A band too wide for
    ``_BANDED_MAX_ENTRIES`` falls back to SuperLU with a fill-reducing ordering.
    """
    N = A.shape[0]
    perm = reverse_cuthill_mckee(sp.csr_matrix(A), symmetric_mode=True)
    Ap = sp.coo_matrix(sp.csr_matrix(A)[perm][:, perm])
    upper = Ap.row <= Ap.col
    row, col, data = Ap.row[upper], Ap.col[upper], Ap.data[upper]
    width = int((col - row).max())
    if (width + 1) * N > _BANDED_MAX_ENTRIES:
        return sla.splu(sp.csc_matrix(A), permc_spec="COLAMD", diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True}).solve
    band = np.zeros((width + 1, N))
    band[width + row - col, col] = data
    factor = cholesky_banded(band, lower=False, check_finite=False)
    inverse = np.argsort(perm)
    return lambda b: cho_solve_banded((factor, False), b[perm], check_finite=False)[inverse]


class DeformationRepresentation:
    """Encode meshes as per-vertex DR features relative to a reference mesh, and decode them.

    Parameters
    ----------
    V_ref : (n, 3) float array
        Reference vertex positions (in ``dsm_lite``, the aligned mean face).
    F : (m, 3) int array
        Triangles shared by the reference and every mesh to encode; a connected, edge-manifold,
        consistently wound mesh (:func:`dsm_lite.mesh.check_consistent_winding`), with or without
        boundary.
    normal_weight : float
        Weight of the normal pair relative to the ring's mean edge weight
        (``NORMAL_WEIGHT``).

    Attributes
    ----------
    vertices : (n, 3) float64 array
        The reference.
    faces : (m, 3) int64 array
    edges : (e, 2) int64 array
        Unique edges ``i < j``.
    weights : (e,) float64 array
        Positive edge weights :math:`c_{ij}` (:func:`fit_weights`).
    laplacian : (n, n) scipy.sparse.csr_matrix
        :math:`L_{ii} = \\sum_j c_{ij}`, :math:`L_{ij} = -c_{ij}`: the matrix of the integration
        step, built from the same weights as the fit.

    Notes
    -----
    **Encoding.** Per vertex :math:`i`, with reference edges :math:`e_{ij} = p_j - p_i`, deformed
    edges :math:`e'_{ij} = p'_j - p'_i` and the edge-scaled normals
    :math:`\\nu_i = N_i / \\sqrt{|N_i|}`, :math:`N_i = \\sum_{f \\ni i} (v_1 - v_0) \\times (v_2 - v_0)`
    (on the reference, and :math:`\\nu'_i` likewise on the deformed mesh),

    .. math::
        T_i = \\arg\\min_T \\sum_{j \\in \\mathcal N(i)} c_{ij} \\lVert e'_{ij} - T e_{ij} \\rVert^2
              + c^\\nu_i \\lVert \\nu'_i - T \\nu_i \\rVert^2
            = \\Bigl(\\sum_j c_{ij} e'_{ij} e_{ij}^\\top + c^\\nu_i \\nu'_i \\nu_i^\\top\\Bigr) A_i^{-1},

    :math:`A_i = \\sum_j c_{ij} e_{ij} e_{ij}^\\top + c^\\nu_i \\nu_i \\nu_i^\\top`, with
    :math:`c^\\nu_i` = ``normal_weight`` × the mean :math:`c_{ij}` of the ring. The one-ring edges
    of a surface vertex are nearly coplanar, so without the normal pair :math:`A_i` would be
    nearly singular. Under a similarity :math:`p' = sQp + t` the area vector becomes
    :math:`N' = s^2 Q N` and :math:`\\nu' = s Q \\nu`, so every pair is matched exactly by
    :math:`T = sQ`: similarity transforms are encoded exactly. Then :math:`T_i = R_i S_i`
    (:func:`polar_decomposition`) and the features are :math:`\\log R_i` and the upper triangle
    of :math:`S_i - I`.

    A mirror image (:math:`Q` a reflection) flips every face normal of the shared connectivity,
    :math:`N' = -s^2 Q N`; where a ring is flat the fit then returns the rotation by
    :math:`\\pi` that agrees with both, where its edges dominate it returns :math:`\\det T < 0`,
    which :func:`polar_decomposition` stores in :math:`S`.

    **Decoding.** From :math:`T_i = \\exp(\\log R_i) S_i`, solve

    .. math::
        \\min_{p'} \\sum_{ij} c_{ij} \\bigl\\lVert (p'_i - p'_j) - \\tfrac12 (T_i + T_j)(p_i - p_j) \\bigr\\rVert^2
        \\iff L p' = b, \\quad b_i = \\sum_j c_{ij}\\, \\tfrac12 (T_i + T_j)(p_i - p_j),

    with vertex 0 anchored (``L`` has the constants as null space and :math:`\\sum_i b_i = 0`, so
    the anchored solution solves every equation). ``L`` is factorised once, here (banded
    Cholesky after reverse Cuthill-McKee reordering); a decode is one triangular solve with the
    :math:`3B` right-hand sides of a chunk of meshes. The result is then translated so that its
    vertex centroid is the reference's (or ``centroid``).

    DR is not lossless: the one-ring fit and the averaging :math:`\\tfrac12(T_i + T_j)` act as a
    low-pass filter near the grid scale. A sinusoidal height field on a flat grid loses much of
    its amplitude in a round trip at a wavelength of a few edges and little at twenty (notebook
    03, section 5, draws this transfer function; ``tests/test_dr.py`` holds its bounds).
    ``decode(f, refine=r)`` runs the fixed-point iteration
    :math:`x \\leftarrow x + \\mathrm{dec}(f) - \\mathrm{dec}(\\mathrm{enc}(x))` from
    :math:`x = \\mathrm{dec}(f)`, which restores most of what the round trip damps; it runs
    ``DEFAULT_REFINE`` steps unless told otherwise, and ``anderson=m`` accelerates them
    (:meth:`decode`).

    Used in: notebooks/03_dr_features.ipynb
    """

    def __init__(self, V_ref, F, *, normal_weight=NORMAL_WEIGHT):
        V, F = validate_mesh(V_ref, F, check_winding=True)
        if V.ndim != 2:
            raise ValueError(f"V_ref must have shape (n, 3) (one reference mesh), got {V.shape}")
        if not (np.isfinite(normal_weight) and normal_weight > 0):
            raise ValueError(f"normal_weight must be positive, got {normal_weight}")
        n, m = len(V), len(F)
        unused = np.setdiff1d(np.arange(n), F)
        if unused.size:
            raise ValueError(f"vertex {int(unused[0])} is in no face ({unused.size} such vertices); "
                             "DR needs every vertex to have a one-ring")
        self.vertices, self.faces, self.normal_weight = V, F, float(normal_weight)
        self.edges, self.weights = fit_weights(V, F)

        i, j = self.edges.T
        C = sp.coo_matrix((np.concatenate([self.weights] * 2), (np.concatenate([i, j]), np.concatenate([j, i]))),
                          shape=(n, n)).tocsr()
        n_components, labels = csgraph.connected_components(C, directed=False)
        if n_components > 1:
            raise ValueError(f"the reference mesh has {n_components} connected components; DR needs a "
                             f"connected mesh (vertex {int(np.flatnonzero(labels != labels[0])[0])} is "
                             "not connected to vertex 0)")
        degree = np.asarray(C.sum(axis=1)).ravel()
        self.laplacian = sp.csr_matrix(sp.diags_array(degree) - C)
        self._incidence = sp.csr_matrix((np.ones(3 * m), (F.T.ravel(), np.tile(np.arange(m), 3))), shape=(n, m))

        # Directed edges of every ring (row i, column j), in CSR order.
        coo = C.tocoo()
        rows, cols, c = coo.row, coo.col, coo.data
        e = V[cols] - V[rows]                                   # e_ij = p_j - p_i
        nu = _edge_scaled(_area_normals(V[None], F, self._incidence)[0])
        ring_size = np.bincount(rows, minlength=n)
        c_nu = self.normal_weight * degree / ring_size
        A = np.zeros((n, 3, 3))
        np.add.at(A, rows, c[:, None, None] * e[:, :, None] * e[:, None, :])
        A += c_nu[:, None, None] * nu[:, :, None] * nu[:, None, :]
        eig = np.linalg.eigvalsh(A)
        bad = eig[:, 0] <= 1e-12 * eig[:, 2]
        if bad.any():
            raise ValueError(f"the one-ring fit is singular at vertex {int(np.flatnonzero(bad)[0])} "
                             f"({int(bad.sum())} such vertices): its edges and normal do not span 3D")
        A_inv = np.linalg.inv(A)
        # T_i = sum_j (p'_j - p'_i) g_ij^T + nu'_i mu_i^T with g_ij = c_ij A_i^-1 e_ij and
        # mu_i = c_nu_i A_i^-1 nu_i; G stacks the three components of g as sparse (n, n) blocks,
        # so one product G @ P' gives every T_i of every mesh.
        g = c[:, None] * np.einsum("kab,kb->ka", A_inv[rows], e)
        diag = -np.stack([np.bincount(rows, weights=g[:, a], minlength=n) for a in range(3)], axis=1)
        self._mu = c_nu[:, None] * np.einsum("nab,nb->na", A_inv, nu)
        self._G = self._stacked(rows, cols, g, diag, n, vertical=True)
        # b_i = 1/2 T_i delta_i + 1/2 sum_j T_j c_ij d_ij with d_ij = p_i - p_j and
        # delta_i = sum_j c_ij d_ij; H holds c_ij d_ij off the diagonal and delta_i on it.
        d = -e
        delta = np.stack([np.bincount(rows, weights=c * d[:, a], minlength=n) for a in range(3)], axis=1)
        self._H = self._stacked(rows, cols, c[:, None] * d, delta, n, vertical=False)
        # Vertex 0 anchored: the rest of L is symmetric positive definite on a connected mesh.
        self._solve = _factorise(self.laplacian[1:, 1:])
        self._centroid = V.mean(axis=0)

    @staticmethod
    def _stacked(rows, cols, off, diag, n, vertical):
        """Three sparse (n, n) blocks with ``off[:, a]`` at (rows, cols) and ``diag[:, a]`` on the diagonal."""
        blocks = []
        for a in range(3):
            r = np.concatenate([rows, np.arange(n)])
            k = np.concatenate([cols, np.arange(n)])
            blocks.append(sp.csr_matrix((np.concatenate([off[:, a], diag[:, a]]), (r, k)), shape=(n, n)))
        return sp.csr_matrix(sp.vstack(blocks) if vertical else sp.hstack(blocks))

    @property
    def n_vertices(self):
        """Number of vertices of the reference, ``n``."""
        return self.vertices.shape[0]

    def __repr__(self):
        return f"DeformationRepresentation(n_vertices={self.n_vertices}, n_faces={len(self.faces)})"

    # ---------------------------------------------------------------------------------------
    # checks and batching

    def _checked(self, X, width, name):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim < 2 or X.shape[-1] != width:
            raise ValueError(f"{name} must have shape (..., {self.n_vertices}, {width}), got {X.shape}")
        if X.shape[-2] != self.n_vertices:
            raise ValueError(f"{name} has {X.shape[-2]} vertices but the reference has {self.n_vertices} "
                             f"(shape {X.shape}); meshes must share the reference's connectivity")
        return check_finite(X, name)

    def _batched(self, X, fn, out_width, centre=None):
        """Apply ``fn`` ((b, n, w) [, (b, 1, 3) centroids] -> (b, n, out_width)) over the leading
        axes of ``X``, a chunk of meshes at a time."""
        lead, n = X.shape[:-2], self.n_vertices
        flat = X.reshape((-1,) + X.shape[-2:])
        centre = None if centre is None else centre.reshape(-1, 1, 3)
        out = np.empty((len(flat), n, out_width))
        step = max(1, _CHUNK_VERTICES // n)
        for start in range(0, len(flat), step):
            s = slice(start, start + step)
            out[s] = fn(flat[s]) if centre is None else fn(flat[s], centre[s])
        return out.reshape(lead + (n, out_width))

    # ---------------------------------------------------------------------------------------
    # encoding

    def _gradients(self, P):
        b, n, _ = P.shape
        T = (self._G @ P.transpose(1, 0, 2).reshape(n, 3 * b)).reshape(3, n, b, 3).transpose(2, 1, 3, 0)
        nu = _edge_scaled(_area_normals(P, self.faces, self._incidence))
        return T + nu[..., :, None] * self._mu[:, None, :]

    def deformation_gradients(self, P):
        """Per-vertex deformation gradients ``T_i`` from the reference to ``P``.

        Parameters
        ----------
        P : (..., n, 3) float array
            Deformed meshes with the reference's connectivity.

        Returns
        -------
        T : (..., n, 3, 3) float64 array
            The weighted one-ring fits (class Notes), before polar decomposition.
        """
        P = self._checked(P, 3, "P")
        T = self._batched(P, lambda Q: self._gradients(Q).reshape(len(Q), self.n_vertices, 9), 9)
        return T.reshape(P.shape[:-1] + (3, 3))

    def _encode(self, P):
        return gradients_to_features(self._gradients(P))

    def encode(self, P):
        """DR features of deformed meshes.

        Parameters
        ----------
        P : (..., n, 3) float array
            Meshes with the reference's connectivity (any leading batch axes).

        Returns
        -------
        features : (..., n, 9) float64 array
            Rotation vector of ``R_i`` then the upper triangle (00, 01, 02, 11, 12, 22) of
            ``S_i - I``, per vertex; zero for the reference itself.

        Raises
        ------
        ValueError
            If ``P`` is not (..., n, 3) with the reference's ``n``, or holds NaN or infinities.

        Notes
        -----
        See the class Notes for the fit. Translation-invariant; a rotation ``Q`` of the whole
        mesh gives ``log Q`` at every vertex and ``S - I = 0``; a uniform scale ``s`` gives
        ``R = I``, ``S - I = (s - 1) I``.

        Used in: notebooks/03_dr_features.ipynb
        """
        P = self._checked(P, 3, "P")
        return self._batched(P, self._encode, N_FEATURES)

    # ---------------------------------------------------------------------------------------
    # decoding

    def _integrate(self, T, centroid):
        b, n = T.shape[:2]
        rhs = 0.5 * (self._H @ T.transpose(3, 1, 0, 2).reshape(3 * n, 3 * b))   # (n, 3b)
        x = np.zeros((n, 3 * b))
        x[1:] = self._solve(rhs[1:])
        x = x.reshape(n, b, 3).transpose(1, 0, 2)
        return x + (centroid - x.mean(axis=1, keepdims=True))

    def _decode(self, features, centroid):
        return self._integrate(features_to_gradients(_proper_stretch(features)), centroid)

    def integrate(self, T, centroid=None):
        """Vertex positions whose edges best follow given per-vertex gradients.

        Parameters
        ----------
        T : (..., n, 3, 3) float array
            Per-vertex deformation gradients.
        centroid : (3,) or (..., 3) float array, optional
            Vertex centroid of the results; the reference's by default.

        Returns
        -------
        P : (..., n, 3) float64 array
            :math:`\\arg\\min_{p'} \\sum_{ij} c_{ij} \\lVert (p'_i - p'_j) - \\tfrac12(T_i + T_j)(p_i - p_j)\\rVert^2`
            (class Notes), with the given centroid.
        """
        T = np.asarray(T, dtype=np.float64)
        if T.ndim < 3 or T.shape[-2:] != (3, 3):
            raise ValueError(f"T must have shape (..., {self.n_vertices}, 3, 3), got {T.shape}")
        flat = self._checked(T.reshape(T.shape[:-2] + (9,)), 9, "T")
        centre = self._centre(centroid, flat.shape[:-2])
        return self._batched(flat, lambda X, c: self._integrate(X.reshape(X.shape[:2] + (3, 3)), c), 3, centre)

    def _centre(self, centroid, lead):
        if centroid is None:
            return np.broadcast_to(self._centroid, lead + (3,))
        c = np.asarray(centroid, dtype=np.float64)
        try:
            c = np.broadcast_to(c, lead + (3,))
        except ValueError:
            raise ValueError(f"centroid must have shape (3,) or {lead + (3,)}, got {c.shape}") from None
        if not np.isfinite(c).all():
            raise ValueError(f"centroid must be finite, got {c}")
        return c

    def decode(self, features, refine=DEFAULT_REFINE, centroid=None, *, anderson=0):
        """Meshes from DR features.

        Parameters
        ----------
        features : (..., n, 9) float array
            DR features as returned by :meth:`encode`.
        refine : int
            Fixed-point refinement steps; 0 gives the plain inverse (default:
            ``DEFAULT_REFINE``).
        centroid : (3,) or (..., 3) float array, optional
            Vertex centroid of the decoded meshes; the reference's by default (features carry
            no translation).
        anderson : int
            Memory :math:`m` of Anderson acceleration of the refinement: each step after the first
            mixes the last :math:`m + 1` iterates (see Notes). 0 (the default) runs the plain
            fixed-point iteration; ``refine`` counts steps, each one gradient fit and one solve,
            either way.

        Returns
        -------
        P : (..., n, 3) float64 array

        Raises
        ------
        ValueError
            If ``features`` is not (..., n, 9) with the reference's ``n``, holds NaN or
            infinities, or ``refine`` or ``anderson`` is not a non-negative integer.

        Notes
        -----
        ``refine = 0`` solves :math:`L p' = b` (class Notes). With ``refine = r > 0``,
        :math:`x_0 = \\mathrm{dec}(f)` and

        .. math::
            x_{k+1} = x_k + \\mathrm{dec}(f) - \\mathrm{dec}(\\mathrm{enc}(x_k)),

        a fixed-point iteration for :math:`\\mathrm{dec}(\\mathrm{enc}(x)) = \\mathrm{dec}(f)`.
        Linearised, :math:`\\mathrm{dec}\\circ\\mathrm{enc}` has real eigenvalues
        :math:`g \\in (0, 1]` (checked numerically on regular and jittered grids), so each mode of
        the error shrinks by :math:`1 - g` per step. On a regular grid its modes are sinusoids,
        and a wavelength of 4 edges (:math:`g \\approx 0.6`) converges in a few steps; on an
        irregular triangulation some modes near the grid scale have :math:`g \\ll 1` and
        converge slowly. Each step costs one gradient fit and one solve: re-encoding to features and
        decoding them gives the fitted gradients back wherever no stretch is projected, so that round
        trip runs only at mirrored or nearly singular fits (:func:`_re_encoded_gradients`).
        Notebook 03 measures the error step by step, on the synthetic faces' high band (section
        4) and on a grid (section 5), and ``benchmarks/bench_dr.py`` what the steps cost: that is
        how ``DEFAULT_REFINE`` was chosen.
        ``tests/test_dr.py`` holds both errors to bounds.

        **Anderson acceleration** (``anderson = m > 0``, type II). Write the step as
        :math:`x_{k+1} = G(x_k) = x_k + r_k` with the residual
        :math:`r_k = \\mathrm{dec}(f) - \\mathrm{dec}(\\mathrm{enc}(x_k))`. With
        :math:`m_k = \\min(m, k)` and the differences of the last :math:`m_k + 1` residuals and
        steps, :math:`\\Delta R_k = [r_{k-m_k+1} - r_{k-m_k}, \\dots, r_k - r_{k-1}]` and
        :math:`\\Delta G_k` likewise of :math:`G(x_j)`, as columns of length :math:`3n` (a whole
        mesh, flattened; each mesh of a batch on its own),

        .. math::
            \\gamma_k = \\arg\\min_\\gamma \\lVert r_k - \\Delta R_k \\gamma \\rVert^2
                          + \\lambda_k \\lVert \\gamma \\rVert^2, \\qquad
            x_{k+1} = G(x_k) - \\Delta G_k \\gamma_k,

        with :math:`\\lambda_k = 10^{-10} \\operatorname{tr}(\\Delta R_k^\\top \\Delta R_k)`, solved
        through the :math:`m_k \\times m_k` normal equations. The first step has no history and
        is the plain one (so ``refine = 1`` decodes the same either way). For a linear map and a
        memory of at least ``refine - 1``, each iterate is one plain step from GMRES's iterate
        on the same residuals (Walker and Ni, 2011); a smaller memory windows that history.
        Instead of shrinking every mode by its own :math:`1 - g`, a step takes the combination
        of recent steps that cancels the residual best, which is what the slow modes
        (:math:`g \\ll 1`) need. The mixing costs a few vector products per step, a few per cent
        of the step's fit and solve. On the bundled faces' high band
        (``benchmarks/bench_editing.py``) memory 2 or 3 takes the error of 3 steps to about that
        of 5 plain ones.

        **Stretches that are not positive definite.** :math:`T_i = \\exp(r_i) S_i` keeps the
        orientation of the ring only when :math:`S_i` is positive definite, as :meth:`encode`
        gives it wherever the deformed ring is not mirrored. A network's output, or :meth:`encode`
        at a locally mirrored vertex (:func:`polar_decomposition` puts the reflection into
        :math:`S`), can have :math:`S_i` singular or indefinite. Such a stretch is projected, not
        refused: with :math:`S_i = Q \\Lambda Q^\\top`, decode integrates

        .. math::
            \\tilde S_i = Q \\max(\\Lambda, s_\\min) Q^\\top, \\qquad s_\\min = \\texttt{STRETCH\\_FLOOR} = 10^{-2},

        the symmetric matrix nearest to :math:`S_i` (Frobenius norm) with no eigenvalue below
        :math:`s_\\min`. Features whose stretches all have eigenvalues above :math:`s_\\min` decode
        unchanged; the refinement steps use the same rule.

        Used in: notebooks/03_dr_features.ipynb
        """
        refine = check_int(refine, "refine", 0)
        anderson = check_int(anderson, "anderson", 0)
        features = self._checked(features, N_FEATURES, "features")
        centre = self._centre(centroid, features.shape[:-2])

        def run(f, c):
            target = self._decode(f, c)

            def residual(x):    # dec(enc(x)) without the feature round trip's identity work
                return target - self._integrate(_re_encoded_gradients(self._gradients(x)), c)

            if anderson:
                return _anderson(residual, target, refine, anderson)
            x = target
            for _ in range(refine):
                x = x + residual(x)
            return x

        return self._batched(features, run, 3, centre)

    def round_trip(self, P, refine=DEFAULT_REFINE, *, anderson=0):
        """``decode(encode(P), refine, anderson=anderson)`` placed at ``P``'s own centroid, for
        measuring DR's loss.

        Parameters
        ----------
        P : (..., n, 3) float array
        refine : int
            Refinement steps of :meth:`decode` (default: ``DEFAULT_REFINE``; 0 measures the
            plain inverse).
        anderson : int
            Anderson memory of the refinement (:meth:`decode`); 0, the default, runs it plain.

        Returns
        -------
        P_rec : (..., n, 3) float64 array
            Exactly ``P`` for similarity transforms of the reference; smoothed near the grid
            scale otherwise.

        Used in: notebooks/03_dr_features.ipynb
        """
        P = self._checked(P, 3, "P")
        return self.decode(self.encode(P), refine=refine, centroid=P.mean(axis=-2), anderson=anderson)


def _anderson(residual, x, steps, memory):
    """``steps`` Anderson-accelerated steps of ``x <- x + residual(x)`` (type II, ``memory``
    residual differences), each mesh of the batch solved on its own.

    Parameters
    ----------
    residual : callable, (b, n, 3) float64 array -> (b, n, 3) float64 array
        One evaluation per step.
    x : (b, n, 3) float64 array
        Starting point.
    steps, memory : int
        ``steps >= 0``, ``memory >= 1``.

    Returns
    -------
    x : (b, n, 3) float64 array
        The iterate after ``steps`` evaluations of ``residual``;
        :meth:`DeformationRepresentation.decode` (Notes) gives the update.
    """
    b = len(x)
    slots = max(1, min(memory, steps - 1))
    dR = np.empty((b, slots, x[0].size))      # rows: differences of residuals, a ring buffer
    dG = np.empty_like(dR)                    # and of the plain steps' results x + r
    previous = None
    for k in range(steps):
        r = residual(x)
        g = x + r
        if previous is not None:
            dR[:, (k - 1) % slots] = (r - previous[0]).reshape(b, -1)
            dG[:, (k - 1) % slots] = (g - previous[1]).reshape(b, -1)
        previous = r, g
        used = min(k, slots)
        if not used:
            x = g
            continue
        R, Gd = dR[:, :used], dG[:, :used]
        # einsum, not matmul: BLAS would wake its thread pool for products this thin, which
        # costs more than the products (milliseconds on a loaded machine).
        gram = np.einsum("bkn,bln->bkl", R, R)
        trace = np.einsum("bkk->b", gram)
        # A mesh whose residuals stopped changing (already at the fixed point) gets gamma = 0.
        lam = np.where(trace > 0, _ANDERSON_REGULARISATION * trace, 1.0)
        rhs = np.einsum("bkn,bn->bk", R, r.reshape(b, -1))
        gamma = np.linalg.solve(gram + lam[:, None, None] * np.eye(used), rhs[..., None])[..., 0]
        x = g - np.einsum("bkn,bk->bn", Gd, gamma).reshape(x.shape)
    return x
