"""Cotangent Laplacian and mass matrices of triangle meshes.

Conventions used throughout ``dsm_lite``:

* ``L = cotan_laplacian(V, F)`` is **positive semi-definite**: off-diagonal entries
  ``L_ij = -(cot α_ij + cot β_ij) / 2`` and ``L_ii = -Σ_j L_ij`` so every row sums to zero.
  It is minus libigl's ``igl.cotmatrix``; the paper writes ``cot α + cot β`` with the
  opposite sign, which changes the eigenvalues by a factor of -2 and leaves the eigenvectors
  alone.
* ``M = mass_matrix(V, F)`` is diagonal with positive entries (vertex areas).
* The eigenproblem solved by :mod:`dsm_lite.spectral` is ``L u = λ M u`` with ``UᵀMU = I``
  and ``0 = λ_0 ≤ λ_1 ≤ …``; on a mesh with boundary this is the free (Neumann) problem.

Both matrices are returned as ``scipy.sparse.csr_matrix`` of float64.
"""

import numpy as np
import scipy.sparse as sp

from dsm_lite.mesh import validate_mesh

__all__ = ["cotan_laplacian", "mass_matrix", "vertex_areas", "corner_cotangents"]

# Corner c of a face is opposite the edge (c+1, c+2) (indices mod 3).
_NEXT = np.array([1, 2, 0])
_PREV = np.array([2, 0, 1])


def corner_cotangents(V, F):
    """Cotangent of every interior angle of every face.

    Parameters
    ----------
    V : (n, 3) float64 array
        Vertex positions.
    F : (m, 3) int array
        Triangles, as indices into ``V``.

    Returns
    -------
    cot : (m, 3) float64 array
        ``cot[f, c]`` is the cotangent of the angle of face ``f`` at its corner ``c``,
        the angle opposite the edge ``(F[f, c+1], F[f, c+2])``.
    double_area : (m,) float64 array
        Twice the area of each face.

    Notes
    -----
    With :math:`u = v_{c+1} - v_c` and :math:`w = v_{c+2} - v_c`,
    :math:`\\cot\\theta_c = \\frac{u \\cdot w}{\\lVert u \\times w \\rVert}`; the denominator is
    twice the face area, the same for all three corners.

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    V, F = _validate_single(V, F)
    return _corner_cotangents(V, F)


def _validate_single(V, F):
    V, F = validate_mesh(V, F)
    if V.ndim != 2:
        raise ValueError(f"vertices must have shape (n, 3) (one mesh), got {V.shape}")
    return V, F


def _corner_cotangents(V, F):
    corners = V[F]                                   # (m, 3, 3): face, corner, xyz
    u = corners[:, _NEXT] - corners
    w = corners[:, _PREV] - corners
    double_area = np.linalg.norm(np.cross(u[:, 0], w[:, 0]), axis=-1)
    cot = np.einsum("fcx,fcx->fc", u, w) / double_area[:, None]
    return cot, double_area


def cotan_laplacian(V, F, *, validate=True):
    """Cotangent Laplacian, positive semi-definite, rows summing to zero.

    Parameters
    ----------
    V, F : (n, 3) float64 array, (m, 3) int array
        One edge-manifold mesh, with or without boundary, as in :func:`corner_cotangents`.
    validate : bool
        Check the mesh (:func:`dsm_lite.mesh.validate_mesh`, one mesh). ``False`` is for callers
        that have checked it already, at their own entry point, and pass ``V`` as float64 and
        ``F`` as int64 arrays.

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric, positive semi-definite, ``L @ ones == 0``. Equal to ``-igl.cotmatrix(V, F)``.

    Notes
    -----
    For an interior edge :math:`ij` with opposite angles :math:`\\alpha_{ij}, \\beta_{ij}`,

    .. math::
        L_{ij} = -\\tfrac12 (\\cot\\alpha_{ij} + \\cot\\beta_{ij}), \\qquad
        L_{ii} = -\\sum_{j \\ne i} L_{ij}.

    A boundary edge has one opposite angle and gets :math:`-\\tfrac12\\cot\\alpha_{ij}`
    (the natural, Neumann, boundary condition). ``L`` is the stiffness matrix of piecewise-linear
    finite elements, :math:`L_{ij} = \\int \\nabla\\varphi_i \\cdot \\nabla\\varphi_j`, so
    :math:`u^\\top L u = \\int |\\nabla u|^2 \\ge 0` for the interpolant of ``u``: obtuse angles
    give negative cotangents and may make off-diagonal entries positive, yet ``L`` stays
    positive semi-definite.

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    if validate:
        V, F = _validate_single(V, F)
    n = V.shape[0]
    cot, _ = _corner_cotangents(V, F)
    i = F[:, _NEXT].ravel()
    j = F[:, _PREV].ravel()
    half = 0.5 * cot.ravel()
    # Each face corner contributes to the edge opposite it; coo->csr sums the (up to) two
    # contributions of an interior edge.
    W = sp.coo_matrix((np.concatenate([half, half]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n, n)).tocsr()
    L = sp.diags_array(np.asarray(W.sum(axis=1)).ravel(), format="csr") - W
    return sp.csr_matrix(L)


def mass_matrix(V, F, kind="voronoi"):
    """Diagonal (lumped) mass matrix of vertex areas.

    Parameters
    ----------
    V, F : (n, 3) float64 array, (m, 3) int array
        One mesh, as in :func:`corner_cotangents`.
    kind : {"voronoi", "barycentric"}
        The rule of :func:`vertex_areas`. ``"voronoi"`` is equal to
        ``igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)``.

    Returns
    -------
    M : (n, n) scipy.sparse.csr_matrix, float64
        ``diag(vertex_areas(V, F, kind))``: diagonal with positive entries; its trace is the
        surface area.

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    return sp.csr_matrix(sp.diags_array(vertex_areas(V, F, kind), format="csr"))


def vertex_areas(V, F, kind="voronoi", *, validate=True):
    """The area of each vertex: the diagonal of :func:`mass_matrix`.

    Parameters
    ----------
    V, F : (n, 3) float64 array, (m, 3) int array
        One mesh, as in :func:`corner_cotangents`.
    kind : {"voronoi", "barycentric"}
        ``"voronoi"``: mixed Voronoi areas (Meyer et al. 2003). ``"barycentric"``: a third of
        each incident face's area.
    validate : bool
        Check the mesh first, as in :func:`cotan_laplacian`.

    Returns
    -------
    areas : (n,) float64 array
        Positive at every vertex of a face; they sum to the surface area.

    Notes
    -----
    Mixed Voronoi rule, per face with area :math:`A` and corner :math:`i` (edges
    :math:`e_{ij}, e_{ik}` from it, opposite angles at :math:`k` and :math:`j`):

    * no obtuse angle: :math:`a_i = \\tfrac18 (|e_{ij}|^2 \\cot\\theta_k + |e_{ik}|^2 \\cot\\theta_j)`,
      the part of the face's Voronoi cell of :math:`i`;
    * obtuse angle at :math:`i`: :math:`a_i = A/2`;
    * obtuse angle elsewhere: :math:`a_i = A/4`.

    :math:`M_{ii} = \\sum_{f \\ni i} a_i^f`. Right angles fall in the first case, where it equals
    the second and third, so the rule is continuous. Barycentric: :math:`a_i = A/3`.

    Used in: notebooks/01_laplacian_eigenbases.ipynb
    """
    if kind not in ("voronoi", "barycentric"):
        raise ValueError(f"kind must be 'voronoi' or 'barycentric', got {kind!r}")
    if validate:
        V, F = _validate_single(V, F)
    n = V.shape[0]
    cot, double_area = _corner_cotangents(V, F)
    area = 0.5 * double_area
    if kind == "barycentric":
        corner_area = np.repeat(area[:, None] / 3.0, 3, axis=1)
    else:
        corners = V[F]
        # Squared length of the edge opposite each corner.
        opposite_sq = np.sum((corners[:, _PREV] - corners[:, _NEXT]) ** 2, axis=-1)
        # Corner c touches the edges opposite c+1 and c+2; each is weighted by its own cotangent.
        corner_area = 0.125 * (opposite_sq[:, _NEXT] * cot[:, _NEXT]
                               + opposite_sq[:, _PREV] * cot[:, _PREV])
        obtuse = cot < 0
        obtuse_face = obtuse.any(axis=1)
        corner_area = np.where(obtuse_face[:, None],
                               np.where(obtuse, 0.5, 0.25) * area[:, None],
                               corner_area)
    return np.bincount(F.ravel(), weights=corner_area.ravel(), minlength=n)
