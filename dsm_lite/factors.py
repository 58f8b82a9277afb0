"""Reading the generator's factors back from meshes: linear probes fitted on training faces.

The bundled faces come with the values that made them (``FaceDataset.factors``), so what an edit
does to a decoded face can be measured in the generator's own terms rather than only looked at:
how old the face now looks, how raised its brows are, how deep its forehead lines are. A
:class:`FactorProbe` is a ridge regression from a mesh's *descriptor* to one factor, fitted on the
training meshes and scored on held-out ones (:meth:`FactorProbe.score`, the coefficient of
determination R²). Each factor is read from the band that carries it:

* the **low band** (identity, expression and age) through its spectral coefficients
  :math:`U^\\top M (P - \\bar P)` (translation left out), linear in the mesh;
* the **high band** (the depth of each detail family, once age and expression have deepened it:
  :meth:`SyntheticFaceModel.detail_amplitude`) through a *detail map*: each vertex's high-band
  offset length :math:`a_i = \\lVert h_i \\rVert`, smoothed onto the first ``n_smooth``
  eigenvectors, :math:`U_{:m}^\\top M a`. A wrinkle's phase differs from face to face, its
  depth shows in that map's height over its region.

Probes are linear, so they read what a linear function of these descriptors can: each factor's
held-out R² says how well (notebook 07 prints them beside every number measured through a probe).

Used in: notebooks/07_interpolation_and_conditioning.ipynb
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsm_lite._checks import check_int
from dsm_lite.linear import Ridge
from dsm_lite.spectral import SpectralBasis

__all__ = ["DETAIL_SMOOTHING", "RIDGE_PENALTY", "band_descriptors", "factor_targets", "FactorProbe", "FactorProbes", "fit_probes",
           "band_swap", "swap_response", "swap_leakage"]

#: Eigenvectors the detail map is smoothed onto (the first ones of the model's basis).
DETAIL_SMOOTHING = 48
#: Ridge penalty of every probe, relative to the mean squared singular value of the standardised
#: training descriptors. Generalised cross-validation on the faces themselves picks penalties near
#: 1e-6, which read the faces almost exactly (R² 0.99 and above for every low-band factor) but
#: lean on directions a decoder does not reproduce: on the shipped gamma = 1 model's reconstructions
#: of test faces the jaw width probe's R² is then -3.4. At 0.1 the probes still read the faces
#: (low-band R² 0.98 and above) and read reconstructions with R² above 0.9 for most low-band
#: factors (age: about 0.5; notebook 07 prints a selection).
RIDGE_PENALTY = 0.1


def band_descriptors(basis: SpectralBasis, mean, P, n_smooth: int | None = None):
    """The two descriptors the probes read: low-band coefficients and the smoothed detail map.

    Parameters
    ----------
    basis : SpectralBasis
        The model's eigenbasis (``model.basis``); its ``k`` splits the bands.
    mean : (n, 3) float array
        The mean mesh deformations are taken from (``model.pipeline.mean``).
    P : (B, n, 3) or (n, 3) float array
        Aligned meshes.
    n_smooth : int, optional
        Eigenvectors the detail map is smoothed onto, at most ``basis.k`` (default:
        :data:`DETAIL_SMOOTHING`, or ``basis.k`` if that is fewer).

    Returns
    -------
    low : (B, 3 (k - 1)) float64 array
        :math:`U^\\top M (P - \\bar P)` without the first (constant) eigenvector's row, which holds
        only the translation, flattened.
    detail : (B, n_smooth) float64 array
        :math:`U_{:m}^\\top M a` with :math:`a_i` the length of vertex i's high-band offset.
    """
    P = np.asarray(P, dtype=np.float64)
    single = P.ndim == 2
    P = P[None] if single else P
    mean = np.asarray(mean, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != mean.shape or mean.shape != (basis.n_vertices, 3):
        raise ValueError(f"P must have shape (B, {basis.n_vertices}, 3) like the mean {mean.shape}, "
                         f"got {np.shape(P)}")
    m = min(DETAIL_SMOOTHING, basis.k) if n_smooth is None else check_int(n_smooth, "n_smooth", 1, basis.k)
    D = P - mean
    low = basis.coefficients(D)
    high = D - basis.eigenvectors @ low
    amplitude = np.linalg.norm(high, axis=-1)
    detail = amplitude @ (basis.mass[:, None] * basis.eigenvectors[:, :m])
    low = low[:, 1:].reshape(len(P), -1)
    return (low[0], detail[0]) if single else (low, detail)


def factor_targets(data, names=None) -> dict:
    """What the probes predict for a synthetic data set: its low-band factors as drawn, its detail
    families' depths as shown.

    Parameters
    ----------
    data : FaceDataset
        Generated faces (``data.model`` and ``data.factors`` set).
    names : sequence of str, optional
        Which targets; default all: the generator's ``low_factors``, ``"age"``, then its
        ``detail_factors``.

    Returns
    -------
    targets : dict of str -> (B,) float64 array
        Identity, expression and age values from ``data.factors``; for a detail family, its
        depth in mm after age and expression (``data.model.detail_amplitude``).
    """
    if data.model is None or not data.factors:
        raise ValueError("data must be generated faces with their factors (a loaded folder has none)")
    gen = data.model
    available = tuple(gen.low_factors) + ("age",) + tuple(gen.detail_factors)
    names = available if names is None else tuple(names)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise ValueError(f"unknown factor {unknown[0]!r}; probes read {available}")
    depth = gen.detail_amplitude(data.factors) if any(n in gen.detail_factors for n in names) else {}
    return {n: np.asarray(depth[n] if n in depth else data.factors[n], dtype=np.float64) for n in names}


@dataclass
class FactorProbe:
    """A ridge regression from one band's descriptor to one factor.

    Attributes
    ----------
    name : str
        The factor.
    band : {"low", "high"}
        Which descriptor of :func:`band_descriptors` it reads.
    ridge : dsm_lite.linear.Ridge
        The fitted regression: ``ridge.coef_`` (d,) on the descriptor's columns,
        ``ridge.intercept_``, and ``ridge.alpha_``, the absolute penalty :math:`\\lambda` used.
    """

    name: str
    band: str
    ridge: Ridge

    @classmethod
    def fit(cls, name: str, band: str, X, y, penalty: float = RIDGE_PENALTY) -> "FactorProbe":
        """Fit on descriptors ``X`` (B, d) and values ``y`` (B,).

        Notes
        -----
        ``Ridge(penalty, standardise=True, relative=True)``: each column of ``X`` is standardised
        and :math:`\\lambda` is ``penalty`` times the mean squared singular value of the result
        (:data:`RIDGE_PENALTY`; the formula in :class:`dsm_lite.linear.Ridge`).
        """
        if isinstance(penalty, bool) or not isinstance(penalty, (int, float, np.integer, np.floating)) or not (
                np.isfinite(penalty) and penalty > 0):
            raise ValueError(f"penalty must be a positive number, got {penalty!r}")
        try:
            ridge = Ridge(penalty, standardise=True, relative=True).fit(X, y)
        except ValueError as err:
            raise ValueError(f"probe {name!r}: {err}") from None
        return cls(name, band, ridge)

    def predict(self, X):
        """Predicted values (B,) for descriptors (B, d) of this probe's band."""
        return self.ridge.predict(self._descriptors(X))

    def score(self, X, y) -> float:
        """Coefficient of determination R² on (held-out) descriptors and values: 1 is exact, 0 is
        no better than predicting their own mean (:meth:`dsm_lite.linear.Ridge.score`)."""
        return self.ridge.score(self._descriptors(X), y)

    def _descriptors(self, X):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.ridge.coef_.size:
            raise ValueError(f"{self.name!r} reads {self.band}-band descriptors (B, {self.ridge.coef_.size}), "
                             f"got {X.shape}")
        return X


class FactorProbes:
    """Probes for several factors that read meshes of one model's connectivity.

    Built by :func:`fit_probes`. ``probes[name]`` is each :class:`FactorProbe`;
    :meth:`predict` and :meth:`score` take meshes and compute the descriptors once for all.
    """

    def __init__(self, basis: SpectralBasis, mean, probes: dict, n_smooth: int | None):
        self.basis, self.mean, self.probes, self.n_smooth = basis, np.asarray(mean, dtype=np.float64), probes, n_smooth

    @property
    def names(self) -> tuple:
        return tuple(self.probes)

    def _read(self, P):
        low, detail = band_descriptors(self.basis, self.mean, np.asarray(P, dtype=np.float64), self.n_smooth)
        return {"low": np.atleast_2d(low), "high": np.atleast_2d(detail)}

    def predict(self, P) -> dict:
        """Predicted factors of aligned meshes (B, n, 3): dict of str -> (B,) float64 array."""
        X = self._read(P)
        return {name: probe.predict(X[probe.band]) for name, probe in self.probes.items()}

    def score(self, P, targets: dict) -> dict:
        """R² of every probe on aligned meshes (B, n, 3) with known ``targets`` (dict of str -> (B,))."""
        X = self._read(P)
        missing = [name for name in self.probes if name not in targets]
        if missing:
            raise ValueError(f"targets lack {missing[0]!r}; the probes read {self.names}")
        return {name: probe.score(X[probe.band], targets[name]) for name, probe in self.probes.items()}


def fit_probes(basis: SpectralBasis, mean, P, targets: dict, detail_names=None,
               n_smooth: int | None = None, penalty: float = RIDGE_PENALTY) -> FactorProbes:
    """One :class:`FactorProbe` per target, fitted on aligned meshes ``P`` (the training split).

    Parameters
    ----------
    basis : SpectralBasis
        The model's eigenbasis (``model.basis``).
    mean : (n, 3) float array
        The model's mean mesh (``model.pipeline.mean``).
    P : (B, n, 3) float array
        Aligned training meshes.
    targets : dict of str -> (B,) float array
        Values to predict (:func:`factor_targets` of the same meshes).
    detail_names : sequence of str, optional
        Targets read from the high band's detail map; the rest are read from the low band.
        Default: the synthetic generator's detail families.
    n_smooth : int, optional
        See :func:`band_descriptors`.
    penalty : float
        Relative ridge penalty of every probe (:meth:`FactorProbe.fit`).

    Returns
    -------
    probes : FactorProbes
    """
    from dsm_lite.synthetic import DETAIL_FACTORS
    detail_names = set(DETAIL_FACTORS if detail_names is None else detail_names)
    low, detail = band_descriptors(basis, mean, P, n_smooth)
    probes = {name: FactorProbe.fit(name, "high" if name in detail_names else "low",
                                    detail if name in detail_names else low, y, penalty)
              for name, y in targets.items()}
    return FactorProbes(basis, mean, probes, n_smooth)


def band_swap(model, P_own, P_other, refine=None) -> dict:
    """Faces decoded with one band's code taken from other faces, the other band's kept.

    Parameters
    ----------
    model : MeshModel
    P_own, P_other : (B, n, 3) float arrays
        Aligned meshes, paired: typically the same people before and after a change of one
        factor (:meth:`FaceDataset.with_factors`), so that ``P_other``'s low code is an edit of
        ``P_own``'s along that factor, "an older low band". :func:`swap_response` and
        :func:`swap_leakage` measure the result.
    refine : int, optional
        DR refinement steps of the decoder.

    Returns
    -------
    meshes : dict of str -> (B, n, 3) float64 array
        ``"own"``: both codes of ``P_own`` decoded; ``"low"``: the low code of ``P_other`` with
        the high code of ``P_own``; ``"high"``: the reverse.
    """
    from dsm_lite.editing import decode, encode
    P_own, P_other = np.asarray(P_own, dtype=np.float64), np.asarray(P_other, dtype=np.float64)
    if P_own.ndim != 3 or P_own.shape != P_other.shape:
        raise ValueError(f"P_own and P_other must be paired stacks (B, n, 3), got {P_own.shape} and {P_other.shape}")
    (l_own, h_own), (l_other, h_other) = encode(model, P_own), encode(model, P_other)
    decoded = decode(model, np.concatenate([l_own, l_other, l_own]), np.concatenate([h_own, h_own, h_other]),
                     refine=refine)
    return dict(zip(("own", "low", "high"), np.split(decoded, 3)))


def swap_response(probes: FactorProbes, meshes: dict) -> dict:
    """How the decoded faces' factors move when one band's code is taken from other faces.

    Parameters
    ----------
    probes : FactorProbes
    meshes : dict
        :func:`band_swap`'s decodings (``"own"``, ``"low"``, ``"high"``).

    Returns
    -------
    response : dict
        ``response["low"][name]`` and ``response["high"][name]``: (B,) float64 arrays, the probe
        ``name``'s reading of the ``"low"`` (or ``"high"``) faces minus its reading of the
        ``"own"`` faces. Compare with ``probes.predict(P_other)`` minus
        ``probes.predict(P_own)``: what the change does to the faces themselves.
    """
    own = probes.predict(meshes["own"])
    return {band: {name: value - own[name] for name, value in probes.predict(meshes[band]).items()}
            for band in ("low", "high")}


def swap_leakage(basis: SpectralBasis, meshes: dict) -> dict:
    """The other band's share of each swap's change in the decoded meshes.

    Returns
    -------
    leakage : dict of {"low", "high"} -> (B,) float64 array
        For the ``"low"`` swap, the mass-weighted norm of the change's high band over its low
        band's; for the ``"high"`` swap, the reverse (:func:`dsm_lite.editing.band_change_ratio`,
        as :func:`dsm_lite.editing.band_leakage` measures a direction's edit).
    """
    from dsm_lite.editing import band_change_ratio
    return {band: band_change_ratio(basis, meshes["own"], meshes[band], band) for band in ("low", "high")}
