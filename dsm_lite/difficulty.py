"""How hard is a data set?  Linear baselines, band energies and the cost of linearity, measured.

A data set that a few principal components reconstruct exactly cannot tell two models apart: the
first version of the bundled faces was such a set (15 components held 99.99 % of its variance).
:func:`difficulty` measures what matters for the method's claims on held-out *people*:

* how much of the mean face's error (L1 and DAME, as the paper reports them) whole-mesh PCA
  leaves with more and more components, on whole meshes and on each frequency band;
* how much of the generated detail alone (identity and expression at the mean) PCA leaves: if a
  few patterns spanned it, any model could copy them;
* how the energy of each family of factors divides between the bands, and what share of the high
  band each detail family (and the random skin) carries;
* what linear interpolation costs on a rotation: halfway between a closed and a fully open jaw in
  vertex space is not the half-open jaw, while the deformation representation, which stores the
  rotation, round-trips the open jaw almost exactly.

Used in: ``00_synthetic_faces.ipynb`` and the README's table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dsm_lite._checks import check_int, renamed
from dsm_lite.datasets import FaceDataset, sample_identities, synthetic_faces, train_val_test_split
from dsm_lite.dr import DEFAULT_REFINE, DeformationRepresentation
from dsm_lite.metrics import DAME_SCALE, L1_SCALE, dame, l1_error
from dsm_lite.linear import PCA
from dsm_lite.mesh import align
from dsm_lite.spectral import SpectralBasis, default_k
from dsm_lite.synthetic import (AGE, DETAIL_FACTORS, EXPRESSION_FACTORS, IDENTITY_FACTORS, JAW_MAX_ANGLE,
                                SyntheticFaceModel)

__all__ = ["DifficultyReport", "difficulty", "family_deformations"]

#: Component counts the report tries by default (capped at the training set's rank).
COMPONENTS = (1, 4, 16, 32, 64, 128)

__getattr__ = renamed(__name__, {"pca_fit": "dsm_lite.linear.PCA(n_components).fit(X)",
                                 "pca_reconstruct": "dsm_lite.linear.PCA: pca.inverse_transform(pca.transform(X))"})


def family_deformations(model: SyntheticFaceModel, factors: dict) -> dict:
    """Each family's displacement from the template on its own, for every mesh.

    Parameters
    ----------
    model : SyntheticFaceModel
    factors : dict of str -> (B,) array
        Parameters of B meshes (a data set's ``factors``).

    Returns
    -------
    deformations : dict of str -> (B, n, 3) float64 array
        ``"identity"`` (identity factors alone), ``"expression"`` (expressions alone, on the mean
        identity), ``"age"`` (age alone: its volume loss), every detail family at its depth and
        shape on the mesh's own face (whose identity places it and whose age and expression deepen
        it), and ``"all details"``.  Each is ``generate(with the family) - generate(without it)``:
        against the template for the first three, against the mesh without its details for the
        others.
    """
    shape = {name: factors[name] for name in model.detail_parameters}
    coupling = {name: factors[name] for name in IDENTITY_FACTORS + EXPRESSION_FACTORS + (AGE,)}
    template = model.template
    out = {
        "identity": model.generate({name: factors[name] for name in IDENTITY_FACTORS}) - template,
        "expression": model.generate({name: factors[name] for name in EXPRESSION_FACTORS}) - template,
        "age": model.generate({AGE: factors[AGE]}) - template,
    }
    # Details ride on the face (the brow carries the forehead lines, a smile moves and deepens the
    # folds), so each family is measured against the same face without it.
    plain = model.generate(coupling)
    for name in DETAIL_FACTORS:
        out[name] = model.generate(coupling | shape | {name: factors[name]}) - plain
    out["all details"] = model.generate(coupling | shape | {name: factors[name] for name in DETAIL_FACTORS}) - plain
    return out


@dataclass
class DifficultyReport:
    """What :func:`difficulty` measured.  Errors are means over the held-out meshes.

    Attributes
    ----------
    components : tuple of int
        The PCA sizes tried.
    mean_face : dict
        ``{"L1": ..., "DAME": ...}`` of the training mean as the prediction of every held-out
        mesh, in the aligned frame (raw: :meth:`markdown` shows them in the paper's units).
    pca : dict of str -> (len(components),) array
        ``"L1"``, ``"DAME"`` of whole-mesh Euclidean PCA, and ``"L1 share"``, ``"DAME share"``:
        the same over the mean face's (raw, like ``mean_face``).
    bands : dict of str -> dict
        For ``"low"`` and ``"high"``: PCA fitted to that band's deformations alone, with the
        band's mean as reference: ``"L1"``, ``"DAME"``, their shares and ``"energy left"`` (the
        held-out band energy PCA leaves, over the band's energy about the training mean).
    detail_energy_left : (len(components),) array
        The share of held-out detail energy (detail alone, identity and expression at the mean)
        that PCA fitted on other people's detail leaves.
    family_bands : dict of str -> (float, float)
        Each family's energy share in the low and the high band (``family_deformations``, summed
        over the data set).
    high_band_share : dict of str -> float
        Each family's high-band energy over the data set's (the families overlap and interact, so
        the shares need not sum to 1).
    jaw : dict
        ``"chin miss mm"``: the distance at the chin between the vertex-space midpoint of a closed
        and a fully open jaw and the jaw opened half way; ``"dr error"`` and ``"dr error plain"``:
        DR round-trip error of the open jaw against the closed face, with and without refinement,
        over the open jaw's displacement.
    settings : dict
        The call's arguments and the resulting split sizes.
    """

    components: tuple
    mean_face: dict
    pca: dict
    bands: dict
    detail_energy_left: np.ndarray
    family_bands: dict
    high_band_share: dict
    jaw: dict
    settings: dict = field(default_factory=dict)

    def markdown(self) -> str:
        """The report as three markdown tables (PCA by components; band energies; the jaw)."""
        c = self.components
        head = "| components | " + " | ".join(str(k) for k in c) + " |\n|---|" + "---|" * len(c) + "\n"
        rows = [
            ("whole mesh, L1 left", self.pca["L1 share"]),
            ("whole mesh, DAME left", self.pca["DAME share"]),
            ("low band, energy left", self.bands["low"]["energy left"]),
            ("high band, energy left", self.bands["high"]["energy left"]),
            ("detail alone, energy left", self.detail_energy_left),
        ]
        pca = head + "".join(f"| {name} | " + " | ".join(f"{100 * v:.1f} %" for v in values) + " |\n"
                             for name, values in rows)
        families = "| family | low band | high band | share of the high band |\n|---|---|---|---|\n" + "".join(
            f"| {name} | {100 * low:.1f} % | {100 * high:.1f} % | {100 * self.high_band_share[name]:.1f} % |\n"
            for name, (low, high) in self.family_bands.items())
        jaw = (f"Vertex-space midpoint of a closed and a {JAW_MAX_ANGLE:g}° open jaw: {self.jaw['chin miss mm']:.2f} mm "
               f"from the {JAW_MAX_ANGLE / 2:g}° jaw at the chin. DR round trip of the open jaw: "
               f"{100 * self.jaw['dr error plain']:.1f} % without refinement, "
               f"{100 * self.jaw['dr error']:.2f} % with {self.settings['refine']} steps.\n")
        mean = (f"Mean face on held-out people: L1 {L1_SCALE * self.mean_face['L1']:.2f} ×10⁻³, "
                f"DAME {DAME_SCALE * self.mean_face['DAME']:.3f} ×10⁻².\n")
        return mean + "\n" + pca + "\n" + families + "\n" + jaw


def _energy_left(test, rec, mean):
    return float(((test - rec) ** 2).sum() / ((test - mean) ** 2).sum())


def _pca_curve(train, test, components):
    """Reconstructions of ``test`` (T, d) by PCA of ``train`` at each size in ``components``."""
    pca = PCA(max(components)).fit(train)
    codes = pca.transform(test)
    return pca.mean_, [pca.inverse_transform(codes[:, :k]) for k in components]


def difficulty(ds: FaceDataset | None = None, *, components=COMPONENTS, test_fraction: float = 0.25,
               n_detail_people: int = 400, k: int | None = None, refine: int = DEFAULT_REFINE,
               seed: int = 0) -> DifficultyReport:
    """Measure how hard a synthetic data set is for linear models, on held-out people.

    Parameters
    ----------
    ds : FaceDataset, optional
        Synthetic faces (with their ``model`` and ``factors``); default
        ``synthetic_faces(400, seed=0)``: 80 people in 5 expressions.
    components : sequence of int
        PCA sizes to try; each at most the number of training meshes minus one.
    test_fraction : float
        Share of the people held out, in ``(0, 1)``; PCA is fitted on the others.
    n_detail_people : int
        People drawn (``sample_identities``) to measure the detail alone, split the same way.
    k : int, optional
        Eigenvectors in the low band; default ``default_k(n)``.
    refine : int
        DR refinement steps for the jaw round trip (``DEFAULT_REFINE`` by default).
    seed : int
        Seeds the split of people and the detail draw.

    Returns
    -------
    DifficultyReport

    Raises
    ------
    ValueError
        For a data set without its generator (a loaded folder), a ``test_fraction`` outside
        ``(0, 1)`` or one that leaves no held-out person, too few detail people, or component
        counts that are not integers within what the training sets can span.

    Notes
    -----
    Meshes are aligned as the pipeline aligns them: ``align`` (to the template, one scale for the
    whole set) on the training meshes, and the held-out meshes into that frame with
    ``Alignment.align_new``, so that nothing of them leaks into the fit.  Whole-mesh PCA is fitted on the training
    people's meshes flattened to :math:`3n` coordinates; a held-out mesh's reconstruction is its
    projection onto the mean plus the first components.  Per band, the band of every mesh is
    taken with the eigenbasis of the training mean (:math:`\\hat P = P - \\bar P` split as in the
    pipeline) and PCA runs on that band alone.  Energies are sums of squares of coordinates; band
    energies use the mass matrix (``SpectralBasis.energy_fractions``).
    """
    if ds is None:
        ds = synthetic_faces(400, seed=0)
    if ds.model is None or not ds.factors:
        raise ValueError("difficulty needs a synthetic data set (with its model and factors), "
                         "not a loaded folder")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    n_detail_people = check_int(n_detail_people, "n_detail_people", 2)
    model = ds.model
    shares = (1.0 - test_fraction, 0.0, test_fraction)
    train, _, test = train_val_test_split(ds, shares, seed=seed)
    d_train, _, d_test = train_val_test_split(int(n_detail_people), shares, seed=seed)
    most = min(len(train), len(d_train)) - 1
    try:
        components = tuple(components)
    except TypeError:
        raise ValueError(f"components must be a sequence of integers, got {components!r}") from None
    bad = [c for c in components if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c <= most]
    if not components or bad:
        raise ValueError(f"components must be a non-empty sequence of integers in [0, {most}] (the training "
                         f"set's {len(train)} meshes and {len(d_train)} detail people bound them), got "
                         f"{list(components)}")
    components = tuple(int(c) for c in components)
    # Align as the pipeline does: on the training meshes only, the held-out ones into their frame.
    P = np.empty_like(ds.vertices)
    P[train], alignment = align(ds.vertices[train], reference=model.template)
    P[test] = alignment.align_new(ds.vertices[test])[0]
    F = ds.faces
    n = ds.n_vertices
    flat = P.reshape(len(P), -1)

    # whole-mesh PCA against the mean face
    mean, recs = _pca_curve(flat[train], flat[test], components)
    truth = P[test]
    mean_mesh = mean.reshape(n, 3)

    def scores(Q):
        return float(l1_error(truth, Q, reduce="all")), float(np.mean(dame(truth, Q, F)))

    ref_l1, ref_dame = scores(np.broadcast_to(mean_mesh, truth.shape))
    pca_scores = np.array([scores(r.reshape(truth.shape)) for r in recs])
    pca = {"L1": pca_scores[:, 0], "DAME": pca_scores[:, 1],
           "L1 share": pca_scores[:, 0] / ref_l1, "DAME share": pca_scores[:, 1] / ref_dame}

    # per band, with the training mean's eigenbasis
    basis = SpectralBasis.from_mesh(mean_mesh, F, default_k(n) if k is None else k)
    low, high = basis.split(P - mean_mesh)
    bands = {}
    for name, band in (("low", low), ("high", high)):
        X = band.reshape(len(P), -1)
        band_mean, band_recs = _pca_curve(X[train], X[test], components)
        band_truth = mean_mesh + band[test]
        ref = mean_mesh + band_mean.reshape(n, 3)
        l1_ref = l1_error(band_truth, np.broadcast_to(ref, band_truth.shape), reduce="all")
        dame_ref = np.mean(dame(band_truth, np.broadcast_to(ref, band_truth.shape), F))
        l1 = np.array([l1_error(band_truth, mean_mesh + r.reshape(band_truth.shape),
                                reduce="all") for r in band_recs])
        dm = np.array([np.mean(dame(band_truth, mean_mesh + r.reshape(band_truth.shape), F)) for r in band_recs])
        bands[name] = {"L1": l1, "DAME": dm, "L1 share": l1 / l1_ref, "DAME share": dm / dame_ref,
                       "energy left": np.array([_energy_left(X[test], r, band_mean) for r in band_recs])}

    # the detail alone, on many people, split the same way
    people = sample_identities(n_detail_people, seed + 1)
    detail_only = {name: people[name] for name in model.detail_parameters + DETAIL_FACTORS + (AGE,)}
    D = (model.generate(detail_only) - model.generate({AGE: people[AGE]})).reshape(n_detail_people, -1)
    d_mean, d_recs = _pca_curve(D[d_train], D[d_test], components)
    detail_left = np.array([_energy_left(D[d_test], r, d_mean) for r in d_recs])

    # energy of each family in each band, with the template's eigenbasis (the default split)
    template_basis = SpectralBasis.from_mesh(model.template, F, default_k(n) if k is None else k)
    parts = family_deformations(model, ds.factors)
    family_bands, high_energy = {}, {}
    for name, Dm in parts.items():
        energy = template_basis.inner(Dm)
        live = energy > 0
        if not live.any():
            continue
        fractions = template_basis.energy_fractions(Dm[live])
        low_share = float((fractions[:, 0] * energy[live]).sum() / energy[live].sum())
        family_bands[name] = (low_share, 1.0 - low_share)
        high_energy[name] = float(((1.0 - fractions[:, 0]) * energy[live]).sum())
    whole = model.generate(ds.factors) - model.template
    whole_energy = template_basis.inner(whole)
    whole_high = float(((1.0 - template_basis.energy_fractions(whole)[:, 0]) * whole_energy).sum())
    high_share = {name: energy / whole_high for name, energy in high_energy.items()}

    # the jaw: a rotation is not linear in positions
    closed = model.template
    opened = model.generate({"jaw_open": 1.0})
    half = model.generate({"jaw_open": 0.5})
    midline = np.flatnonzero(np.abs(closed[:, 0]) < 5.0)
    chin = int(midline[np.argmin(closed[midline, 1])])  # the lowest vertex near the midline
    miss = float(np.linalg.norm(0.5 * (closed + opened) - half, axis=1)[chin])
    dr = DeformationRepresentation(closed, F)
    features = dr.encode(opened)
    centre = opened.mean(axis=0)  # DR stores no translation: place the result where the truth is
    size = np.linalg.norm(opened - closed)
    jaw = {"chin miss mm": miss,
           "dr error": float(np.linalg.norm(dr.decode(features, refine=refine, centroid=centre) - opened) / size),
           "dr error plain": float(np.linalg.norm(dr.decode(features, refine=0, centroid=centre) - opened) / size)}

    settings = {"meshes": len(ds), "people": int(len(np.unique(ds.identity))) if ds.identity is not None else len(ds),
                "train meshes": len(train), "test meshes": len(test), "n_vertices": n, "k": basis.k,
                "refine": refine, "detail people": n_detail_people, "seed": seed}
    return DifficultyReport(components, {"L1": ref_l1, "DAME": ref_dame}, pca, bands, detail_left,
                            family_bands, high_share, jaw, settings)
