"""Per-band representations of meshes and the full encode/decode pipeline of the method.

The networks of Deep Spectral Meshes never see vertex positions directly. Every aligned mesh
``P`` is split around the training mean ``P̄`` into a low and a high frequency band,

    P̂ = P - P̄,   low = X P̂ + P̄,   high = (I - X) P̂ + P̄,   X = U Uᵀ M,

and each band gets its own representation: the low band standardised Euclidean coordinates
``F_low`` (B, n, 3), the high band normalised deformation representation ``F_high`` (B, n, 9).
Decoding inverts both and assembles ``P' = (I - X) P'_high + X P'_low``.

Two layers live here:

* Representations with one small interface, ``fit(P_train) -> self``, ``forward(P) -> features``,
  ``inverse(features, refine=None, anderson=0) -> P``, ``feature_scale``, ``state_dict()`` /
  ``load_state_dict(state)``: :class:`Euclidean`
  (identity), :class:`StandardisedEuclidean`, :class:`DRFeatures` (raw DR) and
  :class:`NormalisedDR`. They also serve the whole-mesh baselines of the paper's Table 3.
* :class:`BandPipeline`, fitted on a training split: the mean, the eigenbasis on the mean, the DR
  solver on the mean and one representation per band, saved to and loaded from one ``.npz``.

Conventions
-----------
* All statistics (mean mesh, standardiser, normaliser) come from the training split only.
* Translation: DR features carry none. The pipeline places a decoded high band so that its
  mass-weighted centroid is the mean's, which is exactly where the forward high band lies (the
  first eigenvector is constant, so the constant part of ``P̂`` belongs to the low band). The final
  assembly does not depend on that choice: ``(I - X)`` removes any translation of ``P'_high``.
"""

import warnings
from pathlib import Path

import numpy as np

from dsm_lite._checks import check_int
from dsm_lite._io import atomic_savez, read_saved
from dsm_lite.dr import DEFAULT_REFINE, N_FEATURES, DeformationRepresentation
from dsm_lite.mesh import DsmLiteWarning, check_finite, check_same_faces, validate_mesh
from dsm_lite.spectral import SpectralBasis, default_k

__all__ = [
    "Representation",
    "Euclidean",
    "StandardisedEuclidean",
    "DRFeatures",
    "NormalisedDR",
    "make_representation",
    "REPRESENTATIONS",
    "BandPipeline",
    "FRAME_TOLERANCE",
    "FrameWarning",
    "SCALE_FLOOR",
]

#: Per-coordinate standard deviations and per-channel half-ranges below this fraction of the
#: largest one are raised to it, so that a coordinate or channel that (almost) never varies in
#: training gives small, finite features instead of a division by (nearly) zero. A vertex that
#: never moves in training turns a deviation ``d`` into the feature ``d / (SCALE_FLOOR · max σ)``:
#: 1.5-2.3 for ``d = 1e-4`` on aligned synthetic faces (largest σ 0.043-0.066). Its training
#: features are then (nearly) constant instead of having unit spread; the inverse stays exact.
#: On the default synthetic faces aligned to the template (notebook 03's training split) 2 of the
#: 10,500 low-band coordinates fall below it: they move by about 6 µm, the largest by 7.7 mm.
SCALE_FLOOR = 1e-3
#: :meth:`BandPipeline.encode` warns (:class:`FrameWarning`) for a mesh whose size differs from the
#: training mean's by more than this factor either way, or whose centroid lies farther than the
#: mean's size from the mean's. Aligned synthetic faces lie within 0.89-1.09 of their mean's size;
#: the same faces in millimetres are about 100 times larger.
FRAME_TOLERANCE = 2.0

_FILE_VERSION = 1


class FrameWarning(DsmLiteWarning):
    """Meshes given to a fitted :class:`BandPipeline` do not lie in the aligned frame it was fitted
    in (raw millimetre meshes, say): their features will lie far outside what training saw."""


def _as_float(X, name):
    try:
        return np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array, got {type(X).__name__}: {err}") from None


def _check_stack(X, n_vertices, n_channels, name):
    """``X`` as float64 of shape (..., n_vertices, n_channels), finite; a clear error otherwise."""
    X = _as_float(X, name)
    if X.ndim < 2 or X.shape[-1] != n_channels:
        raise ValueError(f"{name} must have shape (..., {'n' if n_vertices is None else n_vertices}, "
                         f"{n_channels}), got {X.shape}")
    if n_vertices is not None and X.shape[-2] != n_vertices:
        raise ValueError(f"{name} has {X.shape[-2]} vertices (shape {X.shape}) but this was fitted on "
                         f"meshes of {n_vertices} vertices; data must share the fitted connectivity")
    return check_finite(X, name)


def _floored(scale):
    """``max(scale, SCALE_FLOOR · max scale)``; all ones when every scale is zero."""
    top = scale.max()
    if top == 0:
        return np.ones_like(scale)
    return np.maximum(scale, SCALE_FLOOR * top)


# --------------------------------------------------------------------------------------------
# representations


class Representation:
    """Common interface of the per-band representations (not used on its own).

    Every representation has ``fit(P_train) -> self`` (statistics of the training meshes),
    ``forward(P) -> features`` mapping meshes (..., n, 3) to features (..., n, n_channels),
    ``inverse(features, refine=None, anderson=0) -> P`` back (the DR representations refine their
    inverse; the Euclidean ones have nothing to refine and take the same arguments, so that every
    representation is inverted alike), ``feature_scale`` (what one feature unit is in raw units),
    and ``state_dict()`` / ``load_state_dict(state)`` for persistence. Until fitted (or loaded) ``forward`` and ``inverse`` raise ``RuntimeError``; they raise
    ``ValueError`` for arrays of the wrong shape or vertex count, or with NaN or infinities.

    Attributes
    ----------
    name : str
        Key in :data:`REPRESENTATIONS` and in saved pipelines.
    n_channels : int
        Features per vertex: 3 for Euclidean coordinates, 9 for DR.
    n_vertices : int or None
        Vertex count of the data it was fitted on; None before :meth:`fit`.
    keeps_translation : bool
        Whether the features hold the meshes' translation (the Euclidean ones do; DR's one-ring
        gradients do not, so DR cannot represent a pipeline's low band).
    """

    name = None
    n_channels = 3
    #: Whether the features hold the meshes' translation (DR's one-ring gradients do not).
    keeps_translation = True

    def __init__(self):
        self.n_vertices = None

    @property
    def fitted(self):
        """Whether :meth:`fit` or :meth:`load_state_dict` has run."""
        return self.n_vertices is not None

    def __repr__(self):
        state = f"n_vertices={self.n_vertices}" if self.fitted else "not fitted"
        return f"{type(self).__name__}({state})"

    def _require_fitted(self):
        if not self.fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted; call fit(P_train) or "
                               "load_state_dict(state) first")

    def _train_stack(self, P_train):
        P = _check_stack(P_train, None, 3, "P_train")
        if P.ndim != 3 or P.shape[0] < 1 or P.shape[1] < 1:
            raise ValueError(f"P_train must have shape (B, n, 3) with B >= 1, got {P.shape}")
        return P

    def _meshes(self, P):
        self._require_fitted()
        return _check_stack(P, self.n_vertices, 3, "P")

    def _features(self, features):
        self._require_fitted()
        return _check_stack(features, self.n_vertices, self.n_channels, "features")

    @classmethod
    def make(cls, dr=None, refine=DEFAULT_REFINE, weights=None):
        """An unfitted instance from the parts any representation may need (:func:`make_representation`):
        the Euclidean ones need none of them."""
        return cls()

    @property
    def feature_scale(self):
        """(c,) or (n, c) float64 array: one feature unit in the representation's raw units.

        The de-normalisation scale by which the networks' L1 losses multiply feature errors
        (:class:`dsm_lite.model.DSMNet`): ones here, the standard deviations of
        :class:`StandardisedEuclidean`, the half ranges of :class:`NormalisedDR`.
        """
        return np.ones(self.n_channels)

    def fit(self, P_train):
        """Learn the representation's statistics from training meshes.

        Parameters
        ----------
        P_train : (B, n, 3) float array
            Training meshes (in the pipeline: one band of the aligned training split).

        Returns
        -------
        self
        """
        self.n_vertices = self._train_stack(P_train).shape[1]
        return self

    def state_dict(self):
        """The fitted state as a dict of numpy arrays (what a saved pipeline stores)."""
        self._require_fitted()
        return {"n_vertices": np.int64(self.n_vertices)}

    def load_state_dict(self, state):
        """Restore a state from :meth:`state_dict`.

        Parameters
        ----------
        state : dict of str -> array
            As returned by :meth:`state_dict` of the same class.

        Returns
        -------
        self
        """
        missing = [key for key in self._state_keys() if key not in state]
        if missing:
            raise ValueError(f"state for {type(self).__name__} lacks {missing}")
        self.n_vertices = int(state["n_vertices"])
        return self

    def _state_keys(self):
        return ["n_vertices"]


class Euclidean(Representation):
    """Vertex positions as they are: the features are ``P`` (..., n, 3).

    Notes
    -----
    The identity, :math:`f = P`; the "Euclidean" baseline of the paper's Table 3.

    Used in: notebooks/03_dr_features.ipynb
    """

    name = "euclidean"

    def forward(self, P):
        """Features of meshes ``P`` (..., n, 3): a float64 copy of ``P``."""
        return self._meshes(P).copy()

    def inverse(self, features, refine=None, anderson=0):
        """Meshes from ``features`` (..., n, 3): a float64 copy of them (``refine`` and
        ``anderson`` are accepted as every representation takes them, and have nothing to refine)."""
        return self._features(features).copy()


class StandardisedEuclidean(Representation):
    """Vertex positions standardised per vertex coordinate over the training meshes.

    Attributes
    ----------
    mean : (n, 3) float64 array
        Training mean of every vertex coordinate.
    std : (n, 3) float64 array
        Training standard deviation (population, ``ddof = 0``) of every vertex coordinate.
    scale : (n, 3) float64 array
        ``std`` after the floor :data:`SCALE_FLOOR`: what :meth:`forward` divides by.

    Notes
    -----
    .. math::
        F_{bic} = \\frac{P_{bic} - \\mu_{ic}}{s_{ic}}, \\qquad
        \\mu_{ic} = \\frac1B \\sum_b P_{bic}, \\qquad
        s_{ic} = \\max\\bigl(\\sigma_{ic},\\ \\varepsilon \\max_{jd} \\sigma_{jd}\\bigr),

    with :math:`\\sigma_{ic}` the training standard deviation and :math:`\\varepsilon` =
    ``SCALE_FLOOR``; the inverse is :math:`P = s f + \\mu`. Training features have mean 0 and
    standard deviation 1 in every coordinate whose :math:`\\sigma` is above the floor. A vertex
    that never moves in training (:math:`\\sigma_{ic} = 0`) is divided by the floor
    :math:`\\varepsilon \\max \\sigma`, not by zero or round-off: a deviation :math:`d` there gives
    the feature :math:`d / (\\varepsilon \\max \\sigma)`, about 2 for :math:`d = 10^{-4}` on aligned
    synthetic faces (``SCALE_FLOOR``).

    Used in: notebooks/03_dr_features.ipynb
    """

    name = "standardised_euclidean"

    def __init__(self):
        super().__init__()
        self.mean = self.std = self.scale = None

    def fit(self, P_train):
        """Learn the per-vertex-coordinate mean and standard deviation; see :meth:`Representation.fit`."""
        P = self._train_stack(P_train)
        self.n_vertices = P.shape[1]
        self.mean, self.std = P.mean(axis=0), P.std(axis=0)
        self.scale = _floored(self.std)
        return self

    def forward(self, P):
        """Standardised features (..., n, 3) of meshes ``P`` (..., n, 3)."""
        return (self._meshes(P) - self.mean) / self.scale

    def inverse(self, features, refine=None, anderson=0):
        """Meshes (..., n, 3) from standardised ``features`` (..., n, 3) (``refine`` and ``anderson``
        as :meth:`Euclidean.inverse`: nothing to refine)."""
        return self._features(features) * self.scale + self.mean

    @property
    def feature_scale(self):
        """``scale`` (n, 3): a feature unit is one floored standard deviation."""
        return self.scale

    def state_dict(self):
        return {**super().state_dict(), "mean": self.mean, "std": self.std}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        shape = (self.n_vertices, 3)
        mean, std = (np.asarray(state[key], dtype=np.float64) for key in ("mean", "std"))
        if mean.shape != shape or std.shape != shape or not np.all(std >= 0):
            raise ValueError(f"standardiser state must hold mean and non-negative std of shape {shape}, "
                             f"got {mean.shape} and {std.shape}")
        self.mean, self.std = check_finite(mean, "mean"), check_finite(std, "std")
        self.scale = _floored(self.std)
        return self

    def _state_keys(self):
        return super()._state_keys() + ["mean", "std"]


class DRFeatures(Representation):
    """Raw DR features of meshes relative to a reference, and their inverse.

    Parameters
    ----------
    dr : DeformationRepresentation
        The DR solver on the reference mesh (in ``dsm_lite``: the training mean).
    refine : int
        Fixed-point refinement steps of the inverse (see ``DeformationRepresentation.decode``);
        :data:`dsm_lite.dr.DEFAULT_REFINE` by default.
    weights : (n,) float array, optional
        Positive vertex weights that fix the translation of decoded meshes: their weighted
        centroid :math:`\\sum_i w_i p_i / \\sum_i w_i` is the reference's. Default: uniform, the
        vertex centroid, which aligned meshes share with their mean. The pipeline passes the
        mass-matrix diagonal for the high band.

    Notes
    -----
    :math:`f = \\mathrm{DR}(P; \\bar P)`, per vertex the rotation vector of :math:`R_i` (3) and
    the upper triangle of :math:`S_i - I` (6) of :math:`T_i = R_i S_i`. The inverse
    :math:`\\mathrm{DR}^{-1}` integrates the gradients back (a Laplacian solve) and is lossy near
    the grid scale; ``refine`` steps remove most of that loss.

    Used in: notebooks/03_dr_features.ipynb
    """

    name = "dr"
    n_channels = N_FEATURES
    keeps_translation = False

    def __init__(self, dr, refine=DEFAULT_REFINE, weights=None):
        super().__init__()
        if not isinstance(dr, DeformationRepresentation):
            raise ValueError(f"dr must be a DeformationRepresentation, got {type(dr).__name__}")
        self.dr = dr
        self.refine = _check_refine(refine)
        n = dr.n_vertices
        w = np.ones(n) if weights is None else _as_float(weights, "weights")
        if w.shape != (n,) or not np.all(np.isfinite(w)) or not np.all(w > 0):
            raise ValueError(f"weights must be positive and finite, of shape ({n},), got shape {w.shape}")
        self.weights = w / w.sum()
        self._centroid = self.weights @ dr.vertices

    @classmethod
    def make(cls, dr=None, refine=DEFAULT_REFINE, weights=None):
        """An unfitted instance on the DR solver ``dr``, which it needs (see :meth:`Representation.make`)."""
        if dr is None:
            raise ValueError(f"representation {cls.name!r} needs a DeformationRepresentation (dr=)")
        return cls(dr, refine=refine, weights=weights)

    def fit(self, P_train):
        """Check the training meshes against the reference; see :meth:`Representation.fit`."""
        P = self._train_stack(P_train)
        if P.shape[1] != self.dr.n_vertices:
            raise ValueError(f"P_train has {P.shape[1]} vertices but the DR reference has "
                             f"{self.dr.n_vertices}; data must share the reference's connectivity")
        self.n_vertices = P.shape[1]
        return self

    def forward(self, P):
        """DR features (..., n, 9) of meshes ``P`` (..., n, 3)."""
        return self.dr.encode(self._meshes(P))

    def inverse(self, features, refine=None, anderson=0):
        """Meshes (..., n, 3) from DR ``features`` (..., n, 9).

        Parameters
        ----------
        features : (..., n, 9) float array
        refine : int, optional
            Refinement steps for this call; ``self.refine`` by default.
        anderson : int
            Anderson memory of the refinement (``DeformationRepresentation.decode``); 0, the
            default, runs the plain fixed-point steps.

        Returns
        -------
        P : (..., n, 3) float64 array
            Placed so that its ``weights``-centroid is the reference's.
        """
        return self._decode(self._features(features), refine, anderson)

    def _decode(self, raw, refine, anderson=0):
        steps = self.refine if refine is None else _check_refine(refine)
        P = self.dr.decode(raw, refine=steps, anderson=anderson)
        return P + (self._centroid - np.einsum("n,...nc->...c", self.weights, P))[..., None, :]

    def load_state_dict(self, state):
        super().load_state_dict(state)
        if self.n_vertices != self.dr.n_vertices:
            raise ValueError(f"state is for {self.n_vertices} vertices but the DR reference has "
                             f"{self.dr.n_vertices}")
        return self


class NormalisedDR(DRFeatures):
    """DR features mapped per channel to [-1, 1] by the training minima and maxima.

    Parameters
    ----------
    dr, refine, weights
        As for :class:`DRFeatures`.

    Attributes
    ----------
    minimum, maximum : (9,) float64 arrays
        Per-channel extremes of the raw DR features over all training meshes and vertices.
    centre, half_range : (9,) float64 arrays
        ``(maximum + minimum) / 2`` and ``(maximum - minimum) / 2`` after the floor
        :data:`SCALE_FLOOR`.

    Notes
    -----
    With raw features :math:`f = \\mathrm{DR}(P; \\bar P)`,

    .. math::
        F_{bic} = \\frac{f_{bic} - c_c}{h_c}, \\qquad c_c = \\tfrac12(\\max f_c + \\min f_c), \\qquad
        h_c = \\max\\bigl(\\tfrac12(\\max f_c - \\min f_c),\\ \\varepsilon \\max_d h_d\\bigr),

    extremes over training meshes and vertices, :math:`\\varepsilon` = ``SCALE_FLOOR``. Training
    features fill :math:`[-1, 1]` in every channel, both ends attained. The inverse is
    :math:`\\mathrm{DR}^{-1}(h f + c)`; test meshes may fall slightly outside the interval.

    Used in: notebooks/03_dr_features.ipynb
    """

    name = "normalised_dr"

    def __init__(self, dr, refine=DEFAULT_REFINE, weights=None):
        super().__init__(dr, refine, weights)
        self.minimum = self.maximum = self.centre = self.half_range = None

    def fit(self, P_train):
        """Learn the per-channel training minima and maxima; see :meth:`Representation.fit`."""
        super().fit(P_train)
        raw = self.dr.encode(P_train).reshape(-1, N_FEATURES)
        self._set_range(raw.min(axis=0), raw.max(axis=0))
        return self

    def _set_range(self, minimum, maximum):
        self.minimum, self.maximum = minimum, maximum
        self.centre = 0.5 * (maximum + minimum)
        self.half_range = _floored(0.5 * (maximum - minimum))

    def normalise(self, raw):
        """Normalised features (..., n, 9) from raw DR features ``raw`` (..., n, 9)."""
        self._require_fitted()
        return (_check_stack(raw, self.n_vertices, N_FEATURES, "raw") - self.centre) / self.half_range

    @property
    def feature_scale(self):
        """``half_range`` (9,): a feature unit is half a channel's training range."""
        return self.half_range

    def denormalise(self, features):
        """Raw DR features (..., n, 9) from normalised ``features`` (..., n, 9)."""
        return self._features(features) * self.half_range + self.centre

    def forward(self, P):
        """Normalised DR features (..., n, 9) of meshes ``P`` (..., n, 3)."""
        return (super().forward(P) - self.centre) / self.half_range

    def inverse(self, features, refine=None, anderson=0):
        """Meshes (..., n, 3) from normalised DR ``features`` (..., n, 9), as :meth:`DRFeatures.inverse`."""
        return self._decode(self.denormalise(features), refine, anderson)

    def state_dict(self):
        return {**super().state_dict(), "minimum": self.minimum, "maximum": self.maximum}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        lo, hi = (check_finite(_as_float(state[key], key), key) for key in ("minimum", "maximum"))
        if lo.shape != (N_FEATURES,) or hi.shape != (N_FEATURES,) or np.any(hi < lo):
            raise ValueError(f"normaliser state must hold minimum <= maximum of shape ({N_FEATURES},), "
                             f"got {lo.shape} and {hi.shape}")
        self._set_range(lo, hi)
        return self

    def _state_keys(self):
        return super()._state_keys() + ["minimum", "maximum"]


#: What :meth:`BandPipeline.state_arrays` always holds (beside the representations' states).
_STATE_KEYS = ("version", "mean", "faces", "eigenvalues", "eigenvectors", "mass", "n_components",
               "refine", "normal_weight", "low", "high")

#: Representation classes by name.
REPRESENTATIONS = {cls.name: cls for cls in (Euclidean, StandardisedEuclidean, DRFeatures, NormalisedDR)}


def _check_refine(refine):
    return check_int(refine, "refine", 0)


def make_representation(name, dr=None, refine=DEFAULT_REFINE, weights=None):
    """An unfitted representation by name.

    Parameters
    ----------
    name : {"euclidean", "standardised_euclidean", "dr", "normalised_dr"}
    dr : DeformationRepresentation, optional
        Required by the DR representations, ignored by the Euclidean ones.
    refine : int
        Refinement steps of a DR inverse (:data:`dsm_lite.dr.DEFAULT_REFINE` by default).
    weights : (n,) float array, optional
        Translation weights of a DR inverse (:class:`DRFeatures`).

    Returns
    -------
    Representation

    Used in: notebooks/03_dr_features.ipynb
    """
    if name not in REPRESENTATIONS:
        raise ValueError(f"representation must be one of {sorted(REPRESENTATIONS)}, got {name!r}")
    return REPRESENTATIONS[name].make(dr, refine, weights)


# --------------------------------------------------------------------------------------------
# the two-band pipeline


class BandPipeline:
    """Aligned meshes to per-band features (F_low, F_high) and back, fitted on a training split.

    Build one with :meth:`fit` or :meth:`load`; the constructor takes fitted parts.

    Attributes
    ----------
    mean : (n, 3) float64 array
        :math:`\\bar P`, the vertex-wise mean of the aligned training meshes.
    faces : (m, 3) int64 array
        The shared connectivity.
    basis : SpectralBasis
        ``k`` eigenpairs of the Laplacian of the mean.
    dr : DeformationRepresentation
        DR solver with the mean as reference.
    low_rep, high_rep : Representation
        The fitted representations of the low and the high band.
    refine : int
        Default DR refinement steps of :meth:`decode`.

    Notes
    -----
    Forward, with :math:`X = U U^\\top M` applied as ``basis.split`` does (never dense):

    .. math::
        \\hat P = P - \\bar P, \\quad P_\\text{low} = X \\hat P + \\bar P, \\quad
        P_\\text{high} = (I - X) \\hat P + \\bar P, \\quad
        F_\\text{low} = \\mathrm{std}(P_\\text{low}), \\quad
        F_\\text{high} = \\mathrm{norm}(\\mathrm{DR}(P_\\text{high}; \\bar P)).

    Inverse: :math:`P'_\\text{low} = \\mathrm{std}^{-1}(F_\\text{low})`,
    :math:`P'_\\text{high} = \\mathrm{DR}^{-1}(\\mathrm{norm}^{-1}(F_\\text{high}))` and

    .. math::
        P' = (I - X) P'_\\text{high} + X P'_\\text{low}
           = P'_\\text{high} + X (P'_\\text{low} - P'_\\text{high}),

    the right-hand form costing one projection. Since :math:`X^2 = X`, the low band of
    :math:`P'` is exactly :math:`X(P'_\\text{low} - \\bar P) + \\bar P`: the low band round-trips
    to rounding, and :math:`P' - P = (I - X)(P'_\\text{high} - P_\\text{high})`, the part of the DR
    round-trip error that lies in the high band (never more than all of it in the M-norm).
    ``tests/test_features.py`` checks both on held-out synthetic faces, with and without
    refinement; notebook 03 (section 7) prints the errors of one test face.

    Translation: the first eigenvector is constant, so :math:`X` keeps constants and
    :math:`(I - X)` removes them; :math:`P_\\text{high}` therefore has the mass-weighted centroid
    of :math:`\\bar P`, and :math:`\\mathrm{DR}^{-1}` places :math:`P'_\\text{high}` there too.
    :math:`P'` does not depend on that placement. For the same reason the low band must keep a
    Euclidean representation: it carries the constant part of the mesh, which DR cannot encode.

    Used in: notebooks/03_dr_features.ipynb
    """

    def __init__(self, mean, faces, basis, dr, low_rep, high_rep, refine=DEFAULT_REFINE):
        self.mean, self.faces = validate_mesh(mean, faces, check_winding=True)
        n = self.n_vertices
        if basis.n_vertices != n or dr.n_vertices != n:
            raise ValueError(f"basis ({basis.n_vertices}) and dr ({dr.n_vertices}) must have the "
                             f"mean's {n} vertices")
        for band, rep in (("low", low_rep), ("high", high_rep)):
            if not rep.fitted or rep.n_vertices != n:
                raise ValueError(f"the {band}-band representation must be fitted on meshes of {n} "
                                 f"vertices, got {rep!r}")
        if not low_rep.keeps_translation:
            raise ValueError(f"the low band needs a Euclidean representation (it holds the mesh's "
                             f"translation, which DR cannot encode), got {low_rep.name!r}")
        self.basis, self.dr = basis, dr
        self.low_rep, self.high_rep = low_rep, high_rep
        self.refine = _check_refine(refine)

    @classmethod
    def fit(cls, P_train, faces, k=None, *, refine=DEFAULT_REFINE, low="standardised_euclidean",
            high="normalised_dr", basis=None, dr=None):
        """Fit the mean, the eigenbasis, the DR solver and both representations on a training split.

        Parameters
        ----------
        P_train : (B, n, 3) float array
            Aligned training meshes (``dsm_lite.mesh.align``), sharing ``faces``.
        faces : (m, 3) int array
            Their connectivity, consistently wound (:func:`dsm_lite.mesh.check_consistent_winding`).
        k : int, optional
            Eigenvectors in the low band; ``default_k(n)`` (4 % of n) by default.
        refine : int
            Default DR refinement steps of :meth:`decode` (:data:`dsm_lite.dr.DEFAULT_REFINE`
            by default).
        low : {"standardised_euclidean", "euclidean"}
            Low-band representation.
        high : {"normalised_dr", "dr", "standardised_euclidean", "euclidean"}
            High-band representation.
        basis : SpectralBasis, optional
            An eigenbasis of the training mean with at least ``k`` eigenpairs, truncated to ``k``
            (several splits of one training set share one eigensolve); computed by default.
        dr : DeformationRepresentation, optional
            A DR solver with the training mean as reference, likewise shared; built by default.

        Returns
        -------
        pipeline : BandPipeline

        Raises
        ------
        ValueError
            For a bad stack or mesh (inconsistently wound faces included, naming a face to flip),
            ``k`` outside ``[1, n)``, an unknown representation, or a DR representation for the
            low band.
        """
        P = _check_stack(P_train, None, 3, "P_train")
        if P.ndim != 3 or P.shape[0] < 1:
            raise ValueError(f"P_train must have shape (B, n, 3) with B >= 1, got {P.shape}")
        for band, name in (("low", low), ("high", high)):
            if name not in REPRESENTATIONS:
                raise ValueError(f"{band} must be one of {sorted(REPRESENTATIONS)}, got {name!r}")
        if not REPRESENTATIONS[low].keeps_translation:
            euclidean = [name for name, rep in REPRESENTATIONS.items() if rep.keeps_translation]
            raise ValueError(f"the low band needs a Euclidean representation ({' or '.join(map(repr, euclidean))}: "
                             f"it holds the mesh's translation, which DR cannot encode), got low={low!r}")
        refine = _check_refine(refine)
        mean, faces = validate_mesh(P.mean(axis=0), faces, check_winding=True)
        n = mean.shape[0]
        k = default_k(n) if k is None else k
        for name, given in (("basis", basis), ("dr", dr)):
            if given is not None and (given.n_vertices != n or not np.allclose(given.vertices, mean)):
                raise ValueError(f"{name} must be built on the training mean of P_train ({n} vertices)")
        if basis is not None and basis.k < k:
            raise ValueError(f"basis holds {basis.k} eigenpairs, fewer than k = {k}")
        basis = SpectralBasis.from_mesh(mean, faces, k) if basis is None else basis.truncate(k)
        dr = DeformationRepresentation(mean, faces) if dr is None else dr
        low_train, high_train = cls._bands(basis, mean, P)
        low_rep = make_representation(low).fit(low_train)
        high_rep = make_representation(high, dr=dr, refine=refine, weights=basis.mass).fit(high_train)
        return cls(mean, faces, basis, dr, low_rep, high_rep, refine)

    # ---- properties ----------------------------------------------------------------------

    @property
    def n_vertices(self):
        """Vertex count ``n`` of the fitted connectivity."""
        return self.mean.shape[0]

    @property
    def k(self):
        """Eigenvectors in the low band."""
        return self.basis.k

    def __repr__(self):
        return (f"BandPipeline(n_vertices={self.n_vertices}, k={self.k}, low={self.low_rep.name!r}, "
                f"high={self.high_rep.name!r}, refine={self.refine})")

    def check_faces(self, faces):
        """Raise ``ValueError`` unless ``faces`` (m, 3) equal the fitted ones, naming the first difference."""
        check_same_faces(faces, self.faces, "the pipeline's connectivity")

    # ---- bands ---------------------------------------------------------------------------

    @staticmethod
    def _bands(basis, mean, P):
        low, high = basis.split(P - mean)
        return low + mean, high + mean

    def _meshes(self, P):
        return _check_stack(P, self.n_vertices, 3, "P")

    def split(self, P):
        """Low and high band meshes of aligned meshes.

        Parameters
        ----------
        P : (..., n, 3) float array
            Aligned meshes with the fitted connectivity.

        Returns
        -------
        low, high : (..., n, 3) float64 arrays
            :math:`X \\hat P + \\bar P` and :math:`(I - X) \\hat P + \\bar P`; ``low + high - mean``
            is ``P``.

        Used in: notebooks/03_dr_features.ipynb
        """
        return self._bands(self.basis, self.mean, self._meshes(P))

    def low_band(self, P):
        """The low band :math:`X(P - \\bar P) + \\bar P` (..., n, 3) of meshes ``P`` (..., n, 3)."""
        return self.basis.project(self._meshes(P) - self.mean) + self.mean

    def high_band(self, P):
        """The high band :math:`(I - X)(P - \\bar P) + \\bar P` (..., n, 3) of meshes ``P`` (..., n, 3)."""
        return self.split(P)[1]

    # ---- encode / decode -----------------------------------------------------------------

    def encode(self, P):
        """Per-band features of aligned meshes.

        Parameters
        ----------
        P : (..., n, 3) float array
            Aligned meshes with the fitted connectivity (typically (B, n, 3)).

        Returns
        -------
        F_low : (..., n, 3) float64 array
            Low-band features (standardised coordinates by default).
        F_high : (..., n, c) float64 array
            High-band features, ``c = high_rep.n_channels`` (9: normalised DR by default).

        Raises
        ------
        ValueError
            If ``P`` is not (..., n, 3) with the fitted ``n``, or is not finite.

        Warns
        -----
        FrameWarning
            For meshes outside the aligned frame of the training data: a size (RMS distance of
            the vertices from their centroid) more than ``FRAME_TOLERANCE`` times larger or
            smaller than the mean's, or a centroid farther from the mean's than the mean's size.
            Raw meshes must be aligned with the training alignment first
            (``Alignment.align_new``). The features are still returned: an experiment may scale
            a mesh on purpose.
        """
        P = self._meshes(P)
        self._warn_outside_frame(P)
        low, high = self._bands(self.basis, self.mean, P)
        return self.low_rep.forward(low), self.high_rep.forward(high)

    def _warn_outside_frame(self, P):
        centre, centre_mean = P.mean(axis=-2), self.mean.mean(axis=0)
        size = np.sqrt(((P - centre[..., None, :]) ** 2).sum(axis=-1).mean(axis=-1))
        size_mean = np.sqrt(((self.mean - centre_mean) ** 2).sum(axis=-1).mean())
        ratio = size / size_mean
        shift = np.linalg.norm(centre - centre_mean, axis=-1) / size_mean
        outside = (ratio > FRAME_TOLERANCE) | (ratio < 1 / FRAME_TOLERANCE) | (shift > 1)
        if outside.any():
            where = tuple(int(i) for i in np.argwhere(outside)[0]) if outside.ndim else ()
            name = f"P[{', '.join(map(str, where))}]" if where else "P"
            warnings.warn(
                f"{name} lies outside the aligned frame the pipeline was fitted in: its size is "
                f"{ratio[where]:.3g} times the training mean's and its centroid is {shift[where]:.2f} mean "
                f"sizes from the mean's ({int(outside.sum())} of {outside.size} meshes outside a factor "
                f"of {FRAME_TOLERANCE:g} or one size); align raw meshes with the training alignment first "
                "(Alignment.align_new)", FrameWarning, stacklevel=3)

    def decode_low(self, F_low):
        """Low-band meshes :math:`P'_\\text{low}` (..., n, 3) from features ``F_low`` (..., n, 3)."""
        return self.low_rep.inverse(_check_stack(F_low, self.n_vertices, 3, "F_low"))

    def decode_high(self, F_high, refine=None, anderson=0):
        """High-band meshes :math:`P'_\\text{high}` (..., n, 3) from features ``F_high`` (..., n, c).

        Parameters
        ----------
        F_high : (..., n, c) float array
            ``c = high_rep.n_channels``.
        refine : int, optional
            DR refinement steps for this call; ``self.refine`` by default (ignored by a Euclidean
            high-band representation, which inverts exactly).
        anderson : int
            Anderson memory of the refinement (``DeformationRepresentation.decode``); 0 (plain
            steps) by default; ignored like ``refine``.

        Returns
        -------
        P_high : (..., n, 3) float64 array
            With the mean's mass-weighted centroid when the representation is DR.
        """
        F_high = _check_stack(F_high, self.n_vertices, self.high_rep.n_channels, "F_high")
        return self.high_rep.inverse(F_high, refine=self.refine if refine is None else refine, anderson=anderson)

    def assemble(self, P_low, P_high):
        """The final mesh :math:`P' = (I - X) P'_\\text{high} + X P'_\\text{low}`.

        Parameters
        ----------
        P_low, P_high : (..., n, 3) float arrays
            Decoded low- and high-band meshes (same shape).

        Returns
        -------
        P : (..., n, 3) float64 array
            Computed as :math:`P'_\\text{high} + X (P'_\\text{low} - P'_\\text{high})`, one
            low-rank projection.

        Used in: notebooks/03_dr_features.ipynb
        """
        P_low = _check_stack(P_low, self.n_vertices, 3, "P_low")
        P_high = _check_stack(P_high, self.n_vertices, 3, "P_high")
        if P_low.shape != P_high.shape:
            raise ValueError(f"P_low and P_high must have the same shape, got {P_low.shape} and "
                             f"{P_high.shape}")
        return P_high + self.basis.project(P_low - P_high)

    def decode(self, F_low, F_high, refine=None, anderson=0):
        """Meshes from per-band features: both inverses and the final assembly.

        Parameters
        ----------
        F_low : (..., n, 3) float array
        F_high : (..., n, c) float array
            Same leading shape as ``F_low``; ``c = high_rep.n_channels``.
        refine : int, optional
            DR refinement steps; ``self.refine`` by default.
        anderson : int
            Anderson memory of the refinement; 0 (plain steps) by default.

        Returns
        -------
        P : (..., n, 3) float64 array
            :math:`(I - X) P'_\\text{high} + X P'_\\text{low}` (class Notes).

        Raises
        ------
        ValueError
            For features of the wrong shape (naming the expected one), with NaN or infinite
            entries, or of different leading shapes.
        """
        F_low = _check_stack(F_low, self.n_vertices, 3, "F_low")
        F_high = _check_stack(F_high, self.n_vertices, self.high_rep.n_channels, "F_high")
        if F_low.shape[:-1] != F_high.shape[:-1]:
            raise ValueError(f"F_low and F_high must describe the same meshes, got shapes "
                             f"{F_low.shape} and {F_high.shape}")
        return self.assemble(self.decode_low(F_low), self.decode_high(F_high, refine, anderson))

    # ---- persistence ---------------------------------------------------------------------

    def save(self, path):
        """Write the fitted pipeline to an ``.npz`` file, atomically.

        Parameters
        ----------
        path : str or os.PathLike
            Destination, written as given.

        Returns
        -------
        path : pathlib.Path

        Notes
        -----
        Stores the format version, the mean and faces, the eigenbasis (eigenvalues, eigenvectors,
        mass), ``k``, ``refine``, the DR normal weight, the representation names and their states
        (``low.*``, ``high.*``). Written to a temporary file beside the destination and renamed
        into place (``os.replace``), so a crash never leaves a truncated file.
        """
        return atomic_savez(path, **self.state_arrays())

    def state_arrays(self) -> dict:
        """Everything :meth:`save` stores, as a dict of numpy arrays (what a pipeline hash covers)."""
        arrays = {
            "version": np.int64(_FILE_VERSION), "mean": self.mean, "faces": self.faces,
            "eigenvalues": self.basis.eigenvalues, "eigenvectors": self.basis.eigenvectors,
            "mass": self.basis.mass, "n_components": np.int64(self.basis.n_components),
            "refine": np.int64(self.refine), "normal_weight": np.float64(self.dr.normal_weight),
            "low": np.str_(self.low_rep.name), "high": np.str_(self.high_rep.name),
        }
        for band, rep in (("low", self.low_rep), ("high", self.high_rep)):
            arrays.update({f"{band}.{key}": value for key, value in rep.state_dict().items()})
        return arrays

    @classmethod
    def load(cls, path, faces=None):
        """Read a pipeline written by :meth:`save`.

        Parameters
        ----------
        path : str or os.PathLike
        faces : (m, 3) int array, optional
            The connectivity of the data it will be applied to; if given it must equal the stored
            faces exactly.

        Returns
        -------
        pipeline : BandPipeline
            Gives the same outputs as the pipeline that was saved.

        Raises
        ------
        FileNotFoundError
            If there is no file at ``path``.
        ValueError
            If the file is not a saved pipeline, has another format version, or ``faces`` differ
            from the stored ones (naming the first differing face).
        """
        path = Path(path)
        arrays = read_saved(path, _STATE_KEYS, "a saved BandPipeline", _FILE_VERSION, "no saved pipeline at")
        return cls.from_state_arrays(arrays, faces, where=f"the connectivity saved in {path}")

    @classmethod
    def from_state_arrays(cls, arrays: dict, faces=None, where: str = "the pipeline's connectivity"):
        """The pipeline that :meth:`state_arrays` described (what :meth:`load` reads from a file).

        Parameters
        ----------
        arrays : dict of str -> numpy array
            As returned by :meth:`state_arrays`.
        faces : (m, 3) int array, optional
            If given, must equal the stored faces exactly.
        where : str
            What the stored faces are, for the message when ``faces`` differ.

        Raises
        ------
        ValueError
            If ``arrays`` lacks one of the keys (naming them) or ``faces`` differ.
        """
        missing = [key for key in _STATE_KEYS if key not in arrays]
        if missing:
            raise ValueError(f"a pipeline's state lacks {missing}")
        if int(arrays["version"]) != _FILE_VERSION:
            raise ValueError(f"a pipeline's state has format version {int(arrays['version'])}, this dsm_lite reads "
                             f"version {_FILE_VERSION}")
        mean, stored_faces = arrays["mean"], arrays["faces"]
        if faces is not None:
            check_same_faces(faces, stored_faces, where)
        basis = SpectralBasis(arrays["eigenvalues"], arrays["eigenvectors"], arrays["mass"], mean,
                              stored_faces, int(arrays["n_components"]))
        dr = DeformationRepresentation(mean, stored_faces, normal_weight=float(arrays["normal_weight"]))
        refine = int(arrays["refine"])
        reps = []
        for band in ("low", "high"):
            name = str(arrays[band])
            rep = make_representation(name, dr=dr, refine=refine, weights=basis.mass)
            prefix = f"{band}."
            rep.load_state_dict({key[len(prefix):]: value for key, value in arrays.items()
                                 if key.startswith(prefix)})
            reps.append(rep)
        return cls(mean, stored_faces, basis, dr, *reps, refine)
