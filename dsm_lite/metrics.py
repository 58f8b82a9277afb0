"""Reconstruction metrics: mean absolute coordinate error (L1) and the Dihedral Angle Mesh Error.

Both compare meshes that share one connectivity, vertex by vertex, and both are batched over a
leading axis of meshes. Every metric takes its arguments in one order, under one set of names:
the reference ``P_ref`` (the ground truth), the reconstruction ``P_rec`` (the compared mesh), and,
where the metric needs them, the shared triangles ``faces``; the earlier keyword spellings
(``P``, ``Q``, ``F``) raise a ``TypeError`` that names the new one. The paper reports
``L1 × 10³`` and ``DAME × 10²`` on meshes in the aligned frame (a cube of side 2, see
:func:`dsm_lite.mesh.align`).

DAME (Váša and Rus, "Dihedral Angle Mesh Error: a fast perception correlated distortion measure
for fixed connectivity triangle meshes", SGP 2012) is used here in the form the Deep Spectral
Meshes paper describes: differences of *oriented* dihedral angles over interior edges, a masking
term growing with the reference's dihedral angle, and face areas in place of the original
visibility term. Its constants are the two module-level names below; they come from public
descriptions of the metric and are kept here, in one place, so they can be checked against the
original paper.
"""

import numpy as np
import scipy.sparse as sp

from dsm_lite._checks import renamed_keywords
from dsm_lite.mesh import check_consistent_winding, edge_keys, validate_faces, validate_vertices

__all__ = [
    "l1_error",
    "dame",
    "dame_edge_map",
    "dame_vertex_map",
    "masking",
    "DameMetric",
    "MASKING_MAX",
    "MASKING_Z",
    "L1_SCALE",
    "DAME_SCALE",
]

#: The paper's units, for showing raw values: L1 is reported x 1e-3 and DAME x 1e-2, so a raw L1
#: times ``L1_SCALE`` is the paper's number, and a raw DAME times ``DAME_SCALE``. The package keeps
#: raw values; these scales are applied only where numbers are shown.
L1_SCALE, DAME_SCALE = 1e3, 1e2

#: Masking at a dihedral angle of ±π, relative to 1 on a flat edge.
MASKING_MAX = 100.0 / np.pi
#: Scale of the masking term :math:`m(\theta) = \exp((z\theta)^2)`: with
#: :math:`z = \sqrt{\ln(100/\pi)}/\pi` the term is 1 on flat edges and ``MASKING_MAX`` at ±π.
MASKING_Z = np.sqrt(np.log(MASKING_MAX)) / np.pi


@renamed_keywords(P="P_ref", Q="P_rec")
def l1_error(P_ref, P_rec, reduce="mesh"):
    """Mean absolute coordinate difference between reconstructions and their references.

    Parameters
    ----------
    P_ref : (n, 3) or (B, n, 3) float array
        Reference meshes.
    P_rec : (n, 3) or (B, n, 3) float array
        Reconstructions, in correspondence with ``P_ref``; leading axes broadcast (one reference
        against a batch). L1 is symmetric, so the order only matters for the names.
    reduce : {"mesh", "all"}
        ``"mesh"``: one value per mesh; ``"all"``: one value for the whole batch.

    Returns
    -------
    error : float or (B,) float64 array
        A float for a single pair or ``reduce="all"``.

    Notes
    -----
    .. math:: \\mathrm{L1}(P, P') = \\frac{1}{3n} \\sum_{i=1}^{n} \\sum_{a=1}^{3} |P_{ia} - P'_{ia}|

    with the reference :math:`P` and the reconstruction :math:`P'`.

    ``reduce="all"`` averages over meshes too, which equals the mean of the per-mesh values.

    Used in: notebooks/03_dr_features.ipynb
    """
    if reduce not in ("mesh", "all"):
        raise ValueError(f"reduce must be 'mesh' or 'all', got {reduce!r}")
    P_ref = validate_vertices(P_ref, "P_ref")
    P_rec = validate_vertices(P_rec, "P_rec")
    if P_ref.shape[-2] != P_rec.shape[-2]:
        raise ValueError(f"P_ref and P_rec must have the same number of vertices, got {P_ref.shape} and "
                         f"{P_rec.shape}")
    try:
        diff = np.abs(P_ref - P_rec)
    except ValueError:
        raise ValueError(f"P_ref and P_rec must hold the same number of meshes, got {P_ref.shape} and "
                         f"{P_rec.shape}") from None
    if reduce == "all":
        return float(diff.mean())
    per_mesh = diff.mean(axis=(-2, -1))
    return float(per_mesh) if per_mesh.ndim == 0 else per_mesh


def masking(theta):
    """DAME's masking term of a reference dihedral angle.

    Parameters
    ----------
    theta : float or array
        Oriented dihedral angles (radians) of the reference mesh.

    Returns
    -------
    m : float or array, same shape
        :math:`\\exp((z\\theta)^2)` with :math:`z` = ``MASKING_Z``: 1 at 0, ``MASKING_MAX`` at ±π.

    Used in: notebooks/03_dr_features.ipynb
    """
    return np.exp((MASKING_Z * np.asarray(theta)) ** 2)


def _angle_distance(theta, phi):
    """|wrap(theta - phi)| for angles in [-π, π]: the shorter way round the circle."""
    d = np.abs(theta - phi)
    return np.minimum(d, 2.0 * np.pi - d)


class DameMetric:
    """Dihedral Angle Mesh Error for meshes of one connectivity, with its edge tables precomputed.

    Parameters
    ----------
    faces : (m, 3) int array
        Triangles, consistently oriented, edge-manifold.
    n_vertices : int, optional
        Number of vertices of the meshes to compare; ``faces.max() + 1`` by default.

    Attributes
    ----------
    edges : (E, 2) int64 array
        Interior edges ``(a, b)``, in the direction edge ``a → b`` runs in face ``faces_of_edge[:, 0]``.
    faces_of_edge : (E, 2) int64 array
        The two faces of each interior edge. Boundary edges (one face) are left out.

    Raises
    ------
    ValueError
        If an edge has more than two faces, or two faces traverse a shared edge in the same
        direction (inconsistent orientation: the sign of a dihedral angle would be meaningless).

    Notes
    -----
    For an interior edge :math:`e = (a, b)` with unit normals :math:`n_0` (the face in which
    :math:`e` runs :math:`a \\to b`) and :math:`n_1`, and :math:`\\hat e` the unit vector from
    :math:`a` to :math:`b`, the oriented dihedral angle is

    .. math::
        \\theta_e = \\operatorname{atan2}\\bigl(\\hat e \\cdot (n_0 \\times n_1),\\ n_0 \\cdot n_1\\bigr)
        \\in (-\\pi, \\pi],

    zero on a flat edge, positive on a convex edge (one that bends away from the side the
    normals face, as on the outside of a closed mesh with counter-clockwise faces) and negative
    on a concave one; a fold the other way flips the sign, which an unsigned angle would miss. With
    :math:`\\theta_e` on the reference :math:`P` (``P_ref``) and :math:`\\theta'_e` on the
    reconstruction :math:`P'` (``P_rec``),

    .. math::
        \\mathrm{DAME}(P, P') = \\frac{\\sum_e |\\mathrm{wrap}(\\theta'_e - \\theta_e)|\\, m_e\\, w_e}{\\sum_e w_e},
        \\qquad m_e = e^{(z\\theta_e)^2}, \\qquad w_e = \\tfrac12 (A_{f_0} + A_{f_1}),

    with the face areas :math:`A` of the reference and :math:`z` = ``MASKING_Z``. DAME is
    invariant to a rigid motion or a uniform scale applied to both meshes. A degenerate face
    (zero area) has a zero normal and contributes a zero angle rather than NaN.

    Used in: notebooks/03_dr_features.ipynb
    """

    @renamed_keywords(F="faces")
    def __init__(self, faces, n_vertices=None):
        faces = np.asarray(faces)
        if n_vertices is None:
            if faces.ndim != 2 or faces.shape[-1] != 3 or faces.size == 0:
                raise ValueError(f"faces must have shape (m, 3) with m >= 1, got {faces.shape}")
            n_vertices = int(np.max(faces)) + 1
        self.faces = validate_faces(faces, n_vertices)
        self.n_vertices = int(n_vertices)
        n = self.n_vertices
        tail = self.faces.ravel()                               # half-edge h = 3f + c runs
        head = self.faces[:, [1, 2, 0]].ravel()                 # faces[f, c] -> faces[f, c+1]
        key = edge_keys(tail, head, n)
        order = np.argsort(key, kind="stable")
        key_sorted = key[order]
        starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
        counts = np.diff(np.r_[starts, len(key)])
        if (counts > 2).any():
            g = int(np.flatnonzero(counts > 2)[0])
            h = order[starts[g]]
            raise ValueError(f"mesh is not edge-manifold: edge {sorted([int(tail[h]), int(head[h])])} "
                             f"is shared by {counts[g]} faces")
        pairs = starts[counts == 2]
        h0, h1 = order[pairs], order[pairs + 1]
        same = tail[h0] == tail[h1]
        if same.any():
            check_consistent_winding(self.faces)  # raises, naming a face to flip
        self.edges = np.column_stack([tail[h0], head[h0]])
        self.faces_of_edge = np.column_stack([h0 // 3, h1 // 3])
        # Half-edge 3f + c runs faces[f, c] -> faces[f, c+1]; the face's third vertex is faces[f, c+2].
        opposite = self.faces[:, [2, 0, 1]].ravel()
        self._corners = np.stack([tail[h0], head[h0], opposite[h0], opposite[h1]])   # (4, E)
        E = len(self.edges)
        self._incidence = sp.csr_matrix((np.ones(2 * E), (self.edges.T.ravel(), np.tile(np.arange(E), 2))),
                                        shape=(n, E))

    def __repr__(self):
        return f"DameMetric(n_vertices={self.n_vertices}, n_interior_edges={len(self.edges)})"

    def _checked(self, P, name):
        P = validate_vertices(P, name)
        if P.shape[-2] != self.n_vertices:
            raise ValueError(f"{name} has {P.shape[-2]} vertices but the faces index {self.n_vertices} "
                             f"(shape {P.shape})")
        return P

    def dihedral_angles(self, P):
        """Oriented dihedral angle of every interior edge.

        Parameters
        ----------
        P : (n, 3) or (B, n, 3) float array

        Returns
        -------
        theta : (E,) or (B, E) float64 array
            In :math:`(-\\pi, \\pi]`, ordered as :attr:`edges`.
        """
        P = self._checked(P, "P")
        flat = P.reshape((-1,) + P.shape[-2:])
        theta = np.stack([self._geometry(Q)[0] for Q in flat])
        return theta.reshape(P.shape[:-2] + (len(self.edges),))

    def _geometry(self, P, weights=False):
        """Angles (and weights) of one mesh (n, 3), straight from the four vertices of each edge.

        With edge u = b - a and the opposite vertices at v = c - a (face 0) and w = d - a (face 1),
        n0 ∝ u × v and n1 ∝ w × u; the identities (u×v)·(w×u) = (u·w)(u·v) - |u|²(v·w) and
        û·((u×v) × (w×u)) = -|u| det[u, v, w] give the angle without forming face normals, and
        both face areas from the same vectors.
        """
        # Component-major layout: every product below runs over contiguous (E,) arrays.
        # (np.take gathers 4-5× faster than fancy indexing here.)
        X = np.ascontiguousarray(P.T).take(self._corners.ravel(), axis=1)
        (a0, b0, c0, d0), (a1, b1, c1, d1), (a2, b2, c2, d2) = X.reshape(3, 4, -1)
        u0, u1, u2 = b0 - a0, b1 - a1, b2 - a2
        v0, v1, v2 = c0 - a0, c1 - a1, c2 - a2
        w0, w1, w2 = d0 - a0, d1 - a1, d2 - a2
        uu = u0 * u0 + u1 * u1 + u2 * u2
        uv = u0 * v0 + u1 * v1 + u2 * v2
        uw = u0 * w0 + u1 * w1 + u2 * w2
        det = u0 * (v1 * w2 - v2 * w1) + u1 * (v2 * w0 - v0 * w2) + u2 * (v0 * w1 - v1 * w0)
        theta = np.arctan2(-np.sqrt(uu) * det, uw * uv - uu * (v0 * w0 + v1 * w1 + v2 * w2))
        if not weights:
            return theta, None
        # |u × v|² = |u|²|v|² - (u·v)², so the areas need no cross product either.
        area0 = np.sqrt(np.maximum(uu * (v0 * v0 + v1 * v1 + v2 * v2) - uv * uv, 0.0))
        area1 = np.sqrt(np.maximum(uu * (w0 * w0 + w1 * w1 + w2 * w2) - uw * uw, 0.0))
        return theta, 0.25 * (area0 + area1)

    def _pairs(self, P_ref, P_rec):
        """Yield (index, |Δθ| m, w) per interior edge for each pair of the broadcast batch."""
        lead = np.broadcast_shapes(P_ref.shape[:-2], P_rec.shape[:-2])
        count = int(np.prod(lead))
        refs = P_ref.reshape((-1,) + P_ref.shape[-2:])
        meshes = P_rec.reshape((-1,) + P_rec.shape[-2:])
        shared_ref, shared_mesh = len(refs) == 1, len(meshes) == 1
        if shared_ref:
            theta_ref, w = self._geometry(refs[0], weights=True)
            mask = masking(theta_ref)
        if shared_mesh:
            theta = self._geometry(meshes[0])[0]
        for k in range(count):
            if not shared_ref:
                theta_ref, w = self._geometry(refs[k], weights=True)
                mask = masking(theta_ref)
            if not shared_mesh:
                theta = self._geometry(meshes[k])[0]
            yield k, _angle_distance(theta, theta_ref) * mask, w

    def _inputs(self, P_ref, P_rec):
        P_ref, P_rec = self._checked(P_ref, "P_ref"), self._checked(P_rec, "P_rec")
        try:
            lead = np.broadcast_shapes(P_ref.shape[:-2], P_rec.shape[:-2])
        except ValueError:
            raise ValueError(f"P_ref and P_rec must hold the same number of meshes, got {P_ref.shape} and "
                             f"{P_rec.shape}") from None
        return P_ref, P_rec, lead

    @renamed_keywords(P="P_rec")
    def __call__(self, P_ref, P_rec):
        """DAME of the reconstructions ``P_rec`` against the references ``P_ref``.

        Parameters
        ----------
        P_ref : (n, 3) or (B, n, 3) float array
            Reference (ground-truth) meshes: their angles set the masking and their areas the
            weights.
        P_rec : (n, 3) or (B, n, 3) float array
            Reconstructions (the compared meshes); leading axes broadcast against ``P_ref``.

        Returns
        -------
        dame : float or (B,) float64 array
            A float when both inputs are single meshes.
        """
        P_ref, P_rec, lead = self._inputs(P_ref, P_rec)
        value = np.empty(int(np.prod(lead)))
        for k, err, w in self._pairs(P_ref, P_rec):
            total = w.sum()
            value[k] = err @ w / total if total > 0 else 0.0
        return float(value[0]) if lead == () else value.reshape(lead)

    @renamed_keywords(P="P_rec")
    def edge_map(self, P_ref, P_rec):
        """Masked angle error per interior edge, :math:`|\\mathrm{wrap}(\\theta'_e - \\theta_e)|\\, m_e`.

        Parameters as in :meth:`__call__`: ``P_ref``, ``P_rec`` (n, 3) or (B, n, 3) float arrays.

        Returns
        -------
        errors : (E,) or (B, E) float64 array
            Ordered as :attr:`edges`; DAME is their ``w``-weighted mean.
        """
        P_ref, P_rec, lead = self._inputs(P_ref, P_rec)
        out = np.empty((int(np.prod(lead)), len(self.edges)))
        for k, err, _ in self._pairs(P_ref, P_rec):
            out[k] = err
        return out.reshape(lead + (len(self.edges),))

    @renamed_keywords(P="P_rec")
    def vertex_map(self, P_ref, P_rec):
        """Area-weighted mean of the masked angle errors of the interior edges at each vertex.

        Parameters as in :meth:`__call__`: ``P_ref``, ``P_rec`` (n, 3) or (B, n, 3) float arrays.

        Returns
        -------
        errors : (n,) or (B, n) float64 array
            :math:`\\sum_{e \\ni i} |\\Delta\\theta_e| m_e w_e / \\sum_{e \\ni i} w_e`; 0 at a
            vertex with no interior edge.
        """
        P_ref, P_rec, lead = self._inputs(P_ref, P_rec)
        out = np.empty((int(np.prod(lead)), self.n_vertices))
        for k, err, w in self._pairs(P_ref, P_rec):
            num, den = self._incidence @ (err * w), self._incidence @ w
            out[k] = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
        return out.reshape(lead + (self.n_vertices,))


_METRICS = {}


def _metric(faces, n_vertices):
    """A cached DameMetric: the edge tables are built once per connectivity."""
    faces = np.ascontiguousarray(faces)
    key = (int(n_vertices), faces.shape, faces.dtype.str, faces.tobytes())
    metric = _METRICS.get(key)
    if metric is None:
        if len(_METRICS) >= 8:
            _METRICS.pop(next(iter(_METRICS)))
        metric = _METRICS[key] = DameMetric(faces, n_vertices)
    return metric


def _n_vertices(P_ref):
    shape = np.shape(P_ref)
    if len(shape) not in (2, 3) or shape[-1] != 3:
        raise ValueError(f"P_ref must have shape (n, 3) or (B, n, 3), got {shape}")
    return shape[-2]


_OLD_KEYWORDS = {"P": "P_rec", "F": "faces"}


@renamed_keywords(**_OLD_KEYWORDS)
def dame(P_ref, P_rec, faces):
    """Dihedral Angle Mesh Error of reconstructions ``P_rec`` against references ``P_ref``.

    Parameters
    ----------
    P_ref : (n, 3) or (B, n, 3) float array
        Reference meshes (angles for masking, areas for weights).
    P_rec : (n, 3) or (B, n, 3) float array
        Reconstructions (the compared meshes); leading axes broadcast against ``P_ref``.
    faces : (m, 3) int array
        Shared, consistently oriented triangles.

    Returns
    -------
    dame : float or (B,) float64 array

    Notes
    -----
    See :class:`DameMetric` for the formula. The edge tables of ``faces`` are cached, so repeated
    calls on one connectivity cost only the angle computations.

    Used in: notebooks/03_dr_features.ipynb
    """
    return _metric(faces, _n_vertices(P_ref))(P_ref, P_rec)


@renamed_keywords(**_OLD_KEYWORDS)
def dame_edge_map(P_ref, P_rec, faces):
    """Per-edge DAME terms, for pictures.

    Parameters as in :func:`dame`: ``P_ref``, ``P_rec`` (n, 3) or (B, n, 3) float, ``faces`` (m, 3)
    int.

    Returns
    -------
    edges : (E, 2) int64 array
        Interior edges.
    errors : (E,) or (B, E) float64 array
        :math:`|\\mathrm{wrap}(\\theta'_e - \\theta_e)|\\, m_e` per edge.

    Used in: notebooks/03_dr_features.ipynb
    """
    metric = _metric(faces, _n_vertices(P_ref))
    return metric.edges, metric.edge_map(P_ref, P_rec)


@renamed_keywords(**_OLD_KEYWORDS)
def dame_vertex_map(P_ref, P_rec, faces):
    """Per-vertex DAME density, for colouring a mesh.

    Parameters as in :func:`dame`: ``P_ref``, ``P_rec`` (n, 3) or (B, n, 3) float, ``faces`` (m, 3)
    int.

    Returns
    -------
    errors : (n,) or (B, n) float64 array
        Per vertex, the area-weighted mean of the masked angle errors of its interior edges
        (:meth:`DameMetric.vertex_map`).

    Used in: notebooks/03_dr_features.ipynb
    """
    return _metric(faces, _n_vertices(P_ref)).vertex_map(P_ref, P_rec)
