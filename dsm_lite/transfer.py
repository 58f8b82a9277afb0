"""Deformation transfer: give a target face the change a source face shows, and measure it.

A source person is seen twice, before and after a change (neutral and smiling, or young and old);
a target person is seen once, before. Transfer gives the target the source's change. Four ways:

* :func:`offset_transfer` adds the source's vertex offsets, :math:`T_1 = T_0 + (S_1 - S_0)`;
* :func:`gradient_transfer` carries the change as deformation gradients (Sumner and Popović's
  deformation transfer, through DR): the DR features of :math:`S_1` with :math:`S_0` as the
  reference, decoded with :math:`T_0` as the reference, so a part of the source that turns
  turns the target's part, whatever its shape;
* :func:`band_transfer` is the paper's proposal without a network: each band's features change by
  the source's change of that band's features, the low band in standardised coordinates and the
  high band in DR features relative to the mean face, and the bands are assembled;
* :func:`code_transfer` does the same in a model's latent space,
  :math:`z(T_1) = z(T_0) + z(S_1) - z(S_0)` per band, with a network or with its linear reference
  (:class:`~dsm_lite.evaluation.BandPCA`, the same arithmetic on PCA codes).

The bundled generator knows every face's factors, so a transfer has a ground truth: the target
person with the source's expression (:func:`expression_triples`), or the target person at the
source's later age (:func:`ageing_triples`). :func:`transfer_scores` scores every method against
it, per triple, with the target person as the group of the standard errors.

Used in: notebooks/09_deformation_transfer.ipynb
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsm_lite._checks import check_int
from dsm_lite.config import TrainConfig
from dsm_lite.datasets import sample_expressions, sample_identities
from dsm_lite.dr import DEFAULT_REFINE, DeformationRepresentation
from dsm_lite.evaluation import BandPCA, latent_size, reference_size, score
from dsm_lite.metrics import DAME_SCALE, L1_SCALE
from dsm_lite.mesh import validate_vertices
from dsm_lite.pretrained import UNSEEN_SEED
from dsm_lite.synthetic import AGE, SyntheticFaceModel

__all__ = ["METHODS", "offset_transfer", "gradient_transfer", "band_transfer", "code_transfer",
           "TransferTriples", "expression_triples", "ageing_triples", "linear_codec", "transfer_all",
           "transfer_scores", "YOUNG", "OLD", "expression_name", "TransferChoice"]

#: The methods of :func:`transfer_all`, in the order tables list them: "none" leaves the target
#: as it was (what any transfer must beat), "low-band" is :func:`band_transfer` of the low band
#: alone, "codes" uses the model and "pca-codes" its linear reference.
METHODS = ("none", "offsets", "gradients", "bands", "low-band", "codes", "pca-codes")

#: The ages of :func:`ageing_triples`: "before" uniform in ``YOUNG``, "after" uniform in ``OLD``.
YOUNG, OLD = (0.0, 0.3), (0.7, 1.0)


def _triple(source_neutral, source_changed, target_neutral):
    """The three stacks as (B, n, 3) float64 arrays of one shape, and whether they came as one mesh."""
    meshes = [validate_vertices(P, name) for P, name in ((source_neutral, "source_neutral"),
                                                       (source_changed, "source_changed"),
                                                       (target_neutral, "target_neutral"))]
    if len({P.shape for P in meshes}) != 1:
        raise ValueError("source_neutral, source_changed and target_neutral must have one shape, got "
                         + ", ".join(str(P.shape) for P in meshes))
    single = meshes[0].ndim == 2
    return [P[None] for P in meshes] if single else meshes, single


def _answer(P, single):
    return P[0] if single else P


def offset_transfer(source_neutral, source_changed, target_neutral):
    """The target plus the source's vertex offsets: :math:`T_0 + (S_1 - S_0)`.

    Parameters
    ----------
    source_neutral, source_changed, target_neutral : (B, n, 3) or (n, 3) float arrays
        Meshes of one connectivity in one frame: the source before and after its change, the
        target before.

    Returns
    -------
    target_changed : same shape
    """
    (S0, S1, T0), single = _triple(source_neutral, source_changed, target_neutral)
    return _answer(T0 + (S1 - S0), single)


def gradient_transfer(source_neutral, source_changed, target_neutral, faces, refine=DEFAULT_REFINE):
    """Deformation transfer through DR: the source's per-vertex deformation, applied to the target.

    Parameters
    ----------
    source_neutral, source_changed, target_neutral : (B, n, 3) or (n, 3) float arrays
        As for :func:`offset_transfer`.
    faces : (m, 3) int array
        Their shared triangles (as :class:`~dsm_lite.dr.DeformationRepresentation` needs them).
    refine : int
        DR refinement steps of the decode (:meth:`DeformationRepresentation.decode`).

    Returns
    -------
    target_changed : same shape

    Notes
    -----
    The features :math:`f = \\mathrm{DR}_{S_0}(S_1)` (each vertex's rotation and stretch from
    :math:`S_0` to :math:`S_1`) are decoded on the target, :math:`T_1 = \\mathrm{DR}^{-1}_{T_0}(f)`,
    with the centroid moved as the source's moved. A similarity of the source (a turn, a uniform
    scale) gives the same similarity of the target, about its centroid; vertex offsets would add
    the source's own shape's turn instead. One DR is built per distinct mesh of ``source_neutral``
    and of ``target_neutral`` (a cotangent fit and one factorisation each).
    """
    (S0, S1, T0), single = _triple(source_neutral, source_changed, target_neutral)
    refine = check_int(refine, "refine", 0)
    out = np.empty_like(T0)
    cache = {}

    def dr(P):
        key = P.tobytes()
        if key not in cache:
            cache[key] = DeformationRepresentation(P, faces)
        return cache[key]

    for b, (s0, s1, t0) in enumerate(zip(S0, S1, T0)):
        features = dr(s0).encode(s1)
        centroid = t0.mean(axis=0) + s1.mean(axis=0) - s0.mean(axis=0)
        out[b] = dr(t0).decode(features, refine=refine, centroid=centroid)
    return _answer(out, single)


def band_transfer(pipeline, source_neutral, source_changed, target_neutral, refine=None, bands=("low", "high")):
    """The paper's transfer without a network: each band's features change as the source's did.

    Parameters
    ----------
    pipeline : BandPipeline
        A fitted pipeline (a model's ``pipeline``); the meshes are in its aligned frame.
    source_neutral, source_changed, target_neutral : (B, n, 3) or (n, 3) float arrays
        As for :func:`offset_transfer`.
    refine : int, optional
        DR refinement steps of the high band's inverse (the pipeline's by default).
    bands : sequence of str
        The bands whose change is transferred, ``"low"`` and/or ``"high"``; a band left out keeps
        the target's own features (the target's wrinkles under the source's change of shape, say).

    Returns
    -------
    target_changed : same shape

    Notes
    -----
    With :math:`(F^\\ell, F^h)` = ``pipeline.encode``, the target's features become
    :math:`F(T_0) + F(S_1) - F(S_0)` band by band and ``pipeline.decode`` inverts and assembles
    them. The low band's standardisation is affine per coordinate, so its part is the low band's
    vertex offsets; the high band's part adds rotation vectors and stretches, relative to the mean
    face.
    """
    if isinstance(bands, str) or not set(bands) <= {"low", "high"}:
        raise ValueError(f"bands must be a sequence of 'low' and/or 'high', got {bands!r}")
    (S0, S1, T0), single = _triple(source_neutral, source_changed, target_neutral)
    (low_s0, high_s0), (low_s1, high_s1), (low_t0, high_t0) = (pipeline.encode(P) for P in (S0, S1, T0))
    low = low_t0 + (low_s1 - low_s0 if "low" in bands else 0.0)
    high = high_t0 + (high_s1 - high_s0 if "high" in bands else 0.0)
    return _answer(pipeline.decode(low, high, refine=refine), single)


def code_transfer(codec, source_neutral, source_changed, target_neutral, refine=None):
    """Transfer in a latent space: :math:`z(T_0) + z(S_1) - z(S_0)`, band by band, decoded.

    Parameters
    ----------
    codec : MeshModel or BandPCA
        Anything with ``encode(P) -> (z_low, z_high)`` and ``decode(z_low, z_high, refine=)``: a
        trained model or its linear reference (:func:`linear_codec`).
    source_neutral, source_changed, target_neutral : (B, n, 3) or (n, 3) float arrays
        As for :func:`offset_transfer`, in the codec's aligned frame.
    refine : int, optional
        DR refinement steps of the decode.

    Returns
    -------
    target_changed : same shape
    """
    (S0, S1, T0), single = _triple(source_neutral, source_changed, target_neutral)
    (zl_s0, zh_s0), (zl_s1, zh_s1), (zl_t0, zh_t0) = (codec.encode(P) for P in (S0, S1, T0))
    P = codec.decode(zl_t0 + zl_s1 - zl_s0, zh_t0 + zh_s1 - zh_s0, refine=refine)
    return _answer(P, single)


@dataclass(frozen=True)
class TransferTriples:
    """Transfer problems with their answers, in a model's aligned frame.

    Attributes
    ----------
    source_neutral, source_changed, target_neutral, truth : (B, n, 3) float64 arrays
        The source before and after its change, the target before, and the target after: the
        generator's face of the target person with the source's change.
    source, target : (B,) int64 arrays
        The people (indices into ``people``); never the same person in one triple.
    people : dict of str -> (N,) float64 array
        Their identity, detail and age parameters (:func:`~dsm_lite.datasets.sample_identities`).
    change : dict of str -> (B,) float64 array
        What changes, per triple: the expression intensities, or ``"age"`` before and after
        (``"age_before"``, ``"age_after"``).
    faces : (m, 3) int64 array
    """

    source_neutral: np.ndarray
    source_changed: np.ndarray
    target_neutral: np.ndarray
    truth: np.ndarray
    source: np.ndarray
    target: np.ndarray
    people: dict
    change: dict
    faces: np.ndarray

    def __len__(self):
        return len(self.truth)


def _generator(model) -> SyntheticFaceModel:
    """The generator of a model's training data (its resolution, default couplings and template)."""
    gen = SyntheticFaceModel(TrainConfig.from_dict(model.config).n_vertices)
    model.pipeline.check_faces(gen.faces)
    return gen


def _to_frame(model, stacks):
    """Generator-frame meshes into the model's aligned frame, each as the model aligns any mesh
    (:meth:`MeshModel.align`: rigid Procrustes to its training mean, its scale)."""
    return [model.align(P) for P in stacks]


def _pairs(n_triples, n_people, rng):
    """Target ``i % n_people`` and a different source person drawn uniformly, per triple."""
    target = np.arange(n_triples, dtype=np.int64) % n_people
    source = (target + rng.integers(1, n_people, n_triples)) % n_people
    return source, target


def _check_sizes(n_triples, n_people):
    n_triples = check_int(n_triples, "n_triples", 1)
    n_people = check_int(n_people, "n_people", 2)
    return n_triples, n_people


def _person(people, who, **values):
    """Parameter dict of a stack of faces: person ``who[b]`` for face b, with ``values`` set."""
    return {name: column[who] for name, column in people.items()} | values


def expression_triples(model, n_triples: int = 48, n_people: int = 24, seed: int = UNSEEN_SEED) -> TransferTriples:
    """Expression transfer problems: a source person's neutral and expressive faces, a target
    person's neutral face, and the target person with the source's expression.

    Parameters
    ----------
    model : MeshModel
        Fixes the resolution and the aligned frame (``model.alignment``).
    n_triples : int
        Triples, at least 1: triple ``i`` has target person ``i % n_people``, a different source
        person drawn at random, and its own expression (never neutral).
    n_people : int
        People drawn, at least 2.
    seed : int
        Seeds the people, the expressions and the pairing; the default is the people no shipped
        model trained on (:data:`~dsm_lite.pretrained.UNSEEN_SEED`).

    Returns
    -------
    TransferTriples
        ``change`` holds the expression intensities.

    Notes
    -----
    Every face is aligned on its own, as the model aligns any face (:meth:`MeshModel.align`): a
    network trained on aligned faces reads a face in another frame badly (mapping them all by the
    template's one similarity instead leaves them a few thousandths off the alignment each would
    get, and the shipped model's reconstruction error grows fivefold). So the source's offsets
    carry the small turn an expression's alignment differs by, as they would with scans.
    """
    n_triples, n_people = _check_sizes(n_triples, n_people)
    gen = _generator(model)
    source, target = _pairs(n_triples, n_people, np.random.default_rng(seed))
    return _expression_problems(model, gen, sample_identities(n_people, seed), source, target,
                                _expressions(n_triples, seed))


def _expressions(n, seed):
    """``n`` expressions, none neutral: every second draw of a two-expression stream."""
    return {name: v[1::2] for name, v in sample_expressions(2 * n, 2, seed).items()}


def _expression_problems(model, gen, people, source, target, expression) -> TransferTriples:
    """The triples of people ``source`` and ``target`` (B,) with ``expression`` (B,) per factor."""
    neutral = {name: np.zeros(len(source)) for name in gen.expression_factors}
    stacks = [gen.generate(_person(people, who, **values))
              for who, values in ((source, neutral), (source, expression), (target, neutral), (target, expression))]
    return TransferTriples(*_to_frame(model, stacks), source, target, people, expression, gen.faces)


def ageing_triples(model, n_triples: int = 48, n_people: int = 24, seed: int = UNSEEN_SEED) -> TransferTriples:
    """Ageing transfer problems: a source person young and old, a target person young, and the
    target person at the source's old age (neutral faces throughout).

    Parameters
    ----------
    model, n_triples, n_people, seed
        As for :func:`expression_triples`; each triple draws its own ages, "before" uniform in
        :data:`YOUNG` and "after" uniform in :data:`OLD`, shared by source and target.

    Returns
    -------
    TransferTriples
        ``change`` holds ``"age_before"`` and ``"age_after"``.

    Notes
    -----
    Age changes both bands in the generator: it takes volume from the cheeks and jaw (low) and
    deepens each person's own wrinkles (high). The source's wrinkles are not the target's, so the
    part of the change a transfer can carry over is the low band's and the deepening's overall
    strength, not the target's wrinkle pattern: the ground truth deepens the target's own lines.
    """
    n_triples, n_people = _check_sizes(n_triples, n_people)
    gen = _generator(model)
    people = sample_identities(n_people, seed)
    rng = np.random.default_rng([seed, 1])
    source, target = _pairs(n_triples, n_people, rng)
    before, after = rng.uniform(*YOUNG, n_triples), rng.uniform(*OLD, n_triples)
    stacks = [gen.generate(_person(people, who, **{AGE: age}))
              for who, age in ((source, before), (source, after), (target, before), (target, after))]
    return TransferTriples(*_to_frame(model, stacks), source, target, people,
                           {"age_before": before, "age_after": after}, gen.faces)


def linear_codec(model, P_train) -> BandPCA:
    """The model's linear reference as a codec: two-band PCA of the model's latent size (at most
    ``T - 1`` components, :func:`~dsm_lite.evaluation.reference_size`), fitted on aligned training
    meshes ``P_train`` (T, n, 3) through the model's pipeline."""
    P_train = validate_vertices(P_train, "P_train")
    size = reference_size(latent_size(model), None, len(P_train))
    return BandPCA(model.pipeline, size).fit(P_train)


def _check_methods(methods, linear):
    unknown = [m for m in methods if m not in METHODS]
    if isinstance(methods, str) or unknown:
        raise ValueError(f"unknown transfer methods {unknown or methods!r}: the methods are {', '.join(METHODS)}")
    if "pca-codes" in methods and linear is None:
        raise ValueError("'pca-codes' needs the linear reference: pass linear=linear_codec(model, P_train)")


def transfer_all(triples: TransferTriples, model, linear=None, methods=None, refine=None) -> dict:
    """Every method's transfers of ``triples``: ``{method: (B, n, 3) array}``.

    Parameters
    ----------
    triples : TransferTriples
    model : MeshModel
        Its pipeline serves "bands", its codes "codes".
    linear : BandPCA, optional
        The codec of "pca-codes" (:func:`linear_codec`); needed only if "pca-codes" is asked for.
    methods : sequence of str, optional
        A subset of :data:`METHODS`; default: all of them, "pca-codes" only when ``linear`` is given.
    refine : int, optional
        DR refinement steps of every DR decode (the pipeline's by default).
    """
    if methods is None:
        methods = [m for m in METHODS if m != "pca-codes" or linear is not None]
    _check_methods(methods, linear)
    refine = model.pipeline.refine if refine is None else refine
    args = (triples.source_neutral, triples.source_changed, triples.target_neutral)
    run = {
        "none": lambda: triples.target_neutral.copy(),
        "offsets": lambda: offset_transfer(*args),
        "gradients": lambda: gradient_transfer(*args, triples.faces, refine=refine),
        "bands": lambda: band_transfer(model.pipeline, *args, refine=refine),
        "low-band": lambda: band_transfer(model.pipeline, *args, refine=refine, bands=("low",)),
        "codes": lambda: code_transfer(model, *args, refine=refine),
        "pca-codes": lambda: code_transfer(linear, *args, refine=refine),
    }
    return {m: run[m]() for m in methods}


def transfer_scores(triples: TransferTriples, results: dict) -> dict:
    """L1 and DAME of each method's transfers against the ground truth: ``{method: Score}``, per
    triple, grouped by target person (the standard errors are over people)."""
    return {m: score(triples.truth, P, triples.faces, groups=triples.target) for m, P in results.items()}


def expression_name(expression: dict, i: int) -> str:
    """A menu label for expression ``i`` of ``{factor: (B,) intensities}``: its factors, strongest
    first, with their intensities ("smile 0.82 + jaw open 0.41")."""
    active = sorted(((v[i], name) for name, v in expression.items() if v[i] > 0), reverse=True)
    return " + ".join(f"{name.replace('_', ' ')} {value:.2f}" for value, name in active) or "neutral"


class TransferChoice:
    """One expression transfer at a time, picked by source person, target person and expression:
    the state behind :func:`dsm_lite.viewer.transfer_view`.

    Parameters
    ----------
    model : MeshModel
        Its frame and pipeline; its codes for "codes".
    n_people, n_expressions : int
        How many people and expressions the menus offer (at least 2 and 1), drawn as in
        :func:`expression_triples` (the same people and, for the first, the same expressions).
    methods : sequence of str
        The transfers shown (:data:`METHODS`).
    linear : BandPCA, optional
        Needed for "pca-codes".
    seed : int

    Attributes
    ----------
    people_names, expression_names : list of str
        The menus' labels ("person 1", ...; :func:`expression_name`).
    source, target, expression : int
        The current choice (first: person 1 onto person 2, expression 1).
    problem : TransferTriples
        The current triple, one long.
    results : dict of str -> (n, 3) float64 array
        Each method's transfer of it, aligned frame.
    """

    def __init__(self, model, n_people: int = 6, n_expressions: int = 6, methods=("offsets", "gradients", "bands", "codes"),
                 linear=None, seed: int = UNSEEN_SEED):
        n_people = check_int(n_people, "n_people", 2)
        n_expressions = check_int(n_expressions, "n_expressions", 1)
        _check_methods(methods, linear)
        self.model, self.methods, self.linear = model, tuple(methods), linear
        self._gen = _generator(model)
        self._people = sample_identities(n_people, seed)
        self._expressions = _expressions(n_expressions, seed)
        self.people_names = [f"person {i + 1}" for i in range(n_people)]
        self.expression_names = [expression_name(self._expressions, i) for i in range(n_expressions)]
        self._compute(0, 1, 0)

    def select(self, source=None, target=None, expression=None):
        """Change any of the three (indices into the menus; source and target two people); the
        choice is checked and computed (the triple and every method's transfer, once) before the
        state changes, so a refused or failed choice leaves it as it was."""
        choice = {"source": source, "target": target, "expression": expression}
        sizes = {"source": len(self.people_names), "target": len(self.people_names),
                 "expression": len(self.expression_names)}
        new = {name: getattr(self, name) if value is None else check_int(value, name, 0, sizes[name] - 1)
               for name, value in choice.items()}
        if new["source"] == new["target"]:
            raise ValueError(f"source and target must be two people, got {self.people_names[new['source']]} for both")
        self._compute(new["source"], new["target"], new["expression"])

    def _compute(self, source, target, expression):
        """The triple of the choice and every method's transfer; the state changes only once both exist."""
        one = lambda i: np.array([i], dtype=np.int64)
        change = {name: v[[expression]] for name, v in self._expressions.items()}
        problem = _expression_problems(self.model, self._gen, self._people, one(source), one(target), change)
        results = {m: P[0] for m, P in transfer_all(problem, self.model, self.linear, self.methods).items()}
        self.source, self.target, self.expression = source, target, expression
        self.problem, self.results = problem, results

    @property
    def faces(self) -> np.ndarray:
        return self.problem.faces

    def inputs(self) -> np.ndarray:
        """(4, n, 3): the source neutral and changed, the target neutral and the truth."""
        p = self.problem
        return np.stack([p.source_neutral[0], p.source_changed[0], p.target_neutral[0], p.truth[0]])

    def errors(self) -> np.ndarray:
        """(len(methods), n): each vertex's distance from the truth, in the raw meshes' units (mm)."""
        truth = self.problem.truth[0]
        return np.stack([np.linalg.norm(P - truth, axis=1) for P in self.results.values()]) / self.model.alignment.scale

    def scores(self) -> dict:
        """``{method: (L1, DAME)}`` of the current transfer, in the paper's units."""
        return {m: (s.mean("l1") * L1_SCALE, s.mean("dame") * DAME_SCALE)
                for m, s in transfer_scores(self.problem, {m: P[None] for m, P in self.results.items()}).items()}
