"""Evaluation: L1 and DAME per mesh with their spread, the linear references, and results tables.

The paper reports L1 (x 1e-3) and DAME (x 1e-2) as means over a split. The bundled test split is
small (100 meshes of 20 people), so every score here keeps its per-mesh values and reports the
standard error of the mean beside it, taken over people where it knows them (one person's five
expressions are not independent samples). :func:`within_noise` says when two rows cannot be told
apart, and :func:`paired_difference` compares two models on the same meshes, which is tighter.
Beside every network stand the **linear references** of the same latent size, which cost seconds
and say how much of a result is learned rather than linear (:func:`linear_references`): whole-mesh
PCA of Euclidean and of standardised coordinates (the classic morphable model), and a two-band PCA
(PCA of each band's features, decoded and assembled by the pipeline). :func:`comparison_table`
sets every model beside a reference, and :func:`pareto_front` and :func:`plot_tradeoff` show the
trade-off between the two metrics.

One trained model is scored by :func:`evaluate_model` beside the training mean face and PCA of its
latent size (what ``dsm-lite evaluate RUN`` prints through :func:`evaluation_markdown`); the whole
comparison by :func:`run_evaluation` (``dsm-lite evaluate --all``).

Results are rows (:class:`ResultRow`) with the command, seed, data set, epochs and wall time that
produced them, saved as CSV and JSON (:func:`save_results`, :func:`load_results`) and rendered
as markdown for the README (:func:`markdown_table`).

Every value is kept raw, in the metrics' own units (L1 in the aligned frame's units, DAME in
radians); :data:`L1_SCALE` and :data:`DAME_SCALE` turn them into the paper's units only where they
are shown: markdown tables, plots and printed reports.

Used in: notebooks/06_evaluation.ipynb
"""

from __future__ import annotations

import csv
import io
import json
import math
import dataclasses
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dsm_lite._checks import check_int, renamed
from dsm_lite._io import atomic_write, locked
from dsm_lite.linear import PCA
from dsm_lite.metrics import DAME_SCALE, L1_SCALE, dame, l1_error

__all__ = ["Score", "score", "within_noise", "linear_references", "BandPCA",
           "paired_difference", "PairedTest", "paired_test", "holm", "corrected_verdicts", "save_scores", "load_scores", "latent_size", "reference_size", "evaluate_model",
           "evaluation_markdown", "ResultRow", "result_row", "save_results", "load_results", "markdown_table",
           "verdict", "comparison_table", "plot_differences", "pareto_front", "pareto_models",
           "plot_tradeoff", "load_sweep", "results_markdown", "EVALUATION_MODELS",
           "EVALUATION_EPOCHS", "LINEAR_MODELS", "PROTOCOLS", "RESULTS_FOLDERS", "PROTOCOL_TITLES", "run_evaluation", "probe_learning_rates",
           "probed_rates", "next_probe_rate", "EVALUATION_PATIENCE", "PROBE_RATES", "PROBE_EPOCHS", "PROBE_BRACKET",
           "MAX_HALVINGS", "DIVERGED_FILE", "diverged_folder",
           "PEOPLE_SIZES", "people_curve", "plot_people_curve", "protocols_markdown"]

__getattr__ = renamed(__name__, {
    "pca_model": "dsm_lite.linear.PCA(n_components).fit(X_train), then inverse_transform(transform(X))",
    "write_results": "save_results(path, rows)",
    "read_results": "load_results(path)",
    "read_sweep": "load_sweep(out)",
})


@dataclass(frozen=True)
class Score:
    """Per-mesh L1 and DAME of reconstructions of one split.

    Attributes
    ----------
    l1, dame : (B,) float64 arrays
        Per mesh, in the metrics' own units, like every value a Score returns (multiply by
        :data:`L1_SCALE`, :data:`DAME_SCALE` for the paper's).
    groups : (B,) int array or None
        Which person each mesh shows. Given, the standard errors are taken over the people's
        means (a cluster standard error); without it, over the meshes.
    """

    l1: np.ndarray
    dame: np.ndarray
    groups: np.ndarray | None = None

    def __post_init__(self):
        for name in ("l1", "dame") + (("groups",) if self.groups is not None else ()):
            value = np.asarray(getattr(self, name))
            if value.shape != np.shape(self.l1) or value.ndim != 1:
                raise ValueError(f"Score.{name} must be a 1-D array as long as l1 ({len(self.l1)}), "
                                 f"got shape {value.shape}")
            object.__setattr__(self, name, value)

    def __len__(self):
        return len(self.l1)

    def __eq__(self, other):
        return isinstance(other, Score) and all(
            np.array_equal(getattr(self, f), getattr(other, f)) for f in ("l1", "dame", "groups"))

    @property
    def n_groups(self) -> int:
        """The number of people (of meshes, without ``groups``)."""
        return len(self) if self.groups is None else len(np.unique(self.groups))

    def values(self, metric: str) -> np.ndarray:
        """Per-mesh ``"l1"`` or ``"dame"``."""
        if metric not in ("l1", "dame"):
            raise ValueError(f"metric must be 'l1' or 'dame', got {metric!r}")
        return self.l1 if metric == "l1" else self.dame

    def mean(self, metric: str) -> float:
        """The split's mean of ``"l1"`` or ``"dame"``."""
        return float(np.mean(self.values(metric)))

    def group_means(self, metric: str) -> np.ndarray:
        """Each person's mean ``"l1"`` or ``"dame"``, in order of the person ids (the per-mesh
        values, without ``groups``)."""
        return _group_means(self.values(metric), self.groups)

    def sem(self, metric: str) -> float:
        """The standard error of that mean: the sample standard deviation of the per-person means
        (of the meshes, without ``groups``) over the square root of their number."""
        return _sem(self.values(metric), self.groups)

    def summary(self) -> dict:
        """The means and their standard errors as plain floats (raw, as a JSON record holds them):
        ``{"l1": ..., "l1_se": ..., "dame": ..., "dame_se": ...}``."""
        return {key: value for metric in ("l1", "dame")
                for key, value in ((metric, self.mean(metric)), (f"{metric}_se", self.sem(metric)))}


def _group_means(values, groups):
    if groups is None:
        return values
    inverse = np.unique(groups, return_inverse=True)[1]
    return np.bincount(inverse, weights=values) / np.bincount(inverse)


def _sem(values, groups):
    values = _group_means(values, groups)
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")


def score(P_ref, P_rec, faces, groups=None) -> Score:
    """Score reconstructions ``P_rec`` (B, n, 3) of meshes ``P_ref`` (B, n, 3) with faces (m, 3);
    ``groups`` (B,) says which person each mesh shows (see :class:`Score`)."""
    P_ref, P_rec = np.asarray(P_ref, dtype=np.float64), np.asarray(P_rec, dtype=np.float64)
    if P_ref.ndim != 3 or P_ref.shape != P_rec.shape or len(P_ref) == 0:
        raise ValueError(f"P_ref and P_rec must be equal non-empty stacks (B, n, 3), "
                         f"got {P_ref.shape} and {P_rec.shape}")
    return Score(np.asarray(l1_error(P_ref, P_rec), dtype=np.float64),
                 np.asarray(dame(P_ref, P_rec, faces), dtype=np.float64),
                 None if groups is None else np.asarray(groups, dtype=np.int64))


def within_noise(a: Score, b: Score, metric: str, z: float = 2.0) -> bool:
    """Whether two scores' means differ by less than ``z`` combined standard errors.

    Notes
    -----
    :math:`|\\bar a - \\bar b| < z \\sqrt{s_a^2 + s_b^2}` with :math:`s` the standard errors:
    a rule of thumb for independent samples, not a test that accounts for the meshes being the
    same (a paired comparison would be tighter).
    """
    return abs(a.mean(metric) - b.mean(metric)) < z * float(np.hypot(a.sem(metric), b.sem(metric)))


def paired_difference(a: Score, b: Score, metric: str) -> tuple:
    """Mean and standard error of ``a - b`` on the same meshes (raw).

    The differences are taken mesh by mesh, so what the two models share (a hard face is hard for
    both) cancels; the standard error is over people when ``a`` has ``groups``. A difference more
    than two standard errors from zero is one the split can tell.
    """
    if len(a) != len(b) or (a.groups is None) != (b.groups is None) or (
            a.groups is not None and not np.array_equal(a.groups, b.groups)):
        raise ValueError(f"paired scores must be of the same meshes, got {len(a)} and {len(b)} meshes "
                         "(or different groups)")
    d = a.values(metric) - b.values(metric)
    return float(np.mean(d)), _sem(d, a.groups)


class PairedTest(NamedTuple):
    """A paired t-test of ``a - b`` (raw units; lower is better, so a negative difference favours ``a``)."""

    difference: float
    se: float
    t: float
    dof: int
    p: float


def paired_test(a: Score, b: Score, metric: str) -> PairedTest:
    r"""Two-sided paired t-test of ``a - b`` on the same meshes.

    Notes
    -----
    With people (``a.groups``) the test is over each person's mean difference: :math:`t = \bar d /
    (s_d / \sqrt{N})` on :math:`N - 1` degrees of freedom for :math:`N` people (one person's
    meshes are not independent), else over the meshes. The difference is the mean of the people's
    mean differences (the meshes' mean when every person has as many), its standard error
    :func:`paired_difference`'s; ``p`` is two-sided, from Student's t distribution.
    """
    from scipy.stats import t as student
    _, se = paired_difference(a, b, metric)
    d = float(np.mean(_group_means(a.values(metric) - b.values(metric), a.groups)))   # the people's mean
    dof = a.n_groups - 1
    if dof < 1:
        raise ValueError(f"a paired test needs at least two people (or meshes), got {a.n_groups}")
    t = d / se if se > 0 else (0.0 if d == 0 else math.copysign(math.inf, d))
    return PairedTest(d, se, float(t), int(dof), float(2 * student.sf(abs(t), dof)))


def holm(p_values, alpha: float = 0.05) -> np.ndarray:
    r"""Holm's step-down correction: which of a family of hypotheses to reject at family-wise level ``alpha``.

    The p-values are sorted, :math:`p_{(1)} \le \dots \le p_{(m)}`; the hypotheses are rejected
    in that order while :math:`p_{(i)} \le \alpha / (m - i + 1)`, and none after the first that
    fails. Returns a bool array in the order given.
    """
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1 or np.isnan(p).any() or (p < 0).any() or (p > 1).any():
        raise ValueError(f"p_values must be a 1-D array of probabilities, got {p_values!r}")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    reject = np.zeros(len(p), dtype=bool)
    for rank, i in enumerate(np.argsort(p, kind="stable")):
        if p[i] > alpha / (len(p) - rank):
            break
        reject[i] = True
    return reject


def corrected_verdicts(tests, alpha: float = 0.05) -> list:
    """``"better"``, ``"worse"`` or ``"within noise"`` for each :class:`PairedTest` of one family
    (one table's comparisons), with :func:`holm`'s correction at family-wise level ``alpha``."""
    tests = list(tests)
    reject = holm([t.p for t in tests], alpha) if tests else []
    return [("better" if t.difference < 0 else "worse") if r else "within noise" for t, r in zip(tests, reject)]


def save_scores(path, scores: dict) -> Path:
    """Save ``{split: Score}`` as the .npz file ``path``, atomically (per-mesh values, for paired
    comparisons); returns the path."""
    if not isinstance(scores, dict):
        raise TypeError(f"save_scores(path, scores) takes the path first; scores must be a dict split -> Score, "
                        f"got {type(scores).__name__}")
    arrays = {}
    for split, s in scores.items():
        arrays |= {f"{split}/l1": s.l1, f"{split}/dame": s.dame}
        if s.groups is not None:
            arrays[f"{split}/groups"] = s.groups
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def load_scores(path) -> dict:
    """``{split: Score}`` written by :func:`save_scores`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no scores file {path}")
    with np.load(path) as z:
        return {split: Score(z[f"{split}/l1"], z[f"{split}/dame"], z.get(f"{split}/groups"))
                for split in [k.split("/")[0] for k in z.files if k.endswith("/l1")]}


def _pca_reconstruction(X_train, X, n_components):
    """Rows ``X`` (B, d) projected by PCA of ``X_train`` (T, d): mean plus the first components."""
    pca = PCA(n_components).fit(X_train)
    return pca.inverse_transform(pca.transform(X))


def linear_references(pipeline, P_train, P, n_components: int) -> dict:
    """Reconstructions of aligned meshes ``P`` (B, n, 3) by the linear models of one latent size.

    Parameters
    ----------
    pipeline : BandPipeline
        The pipeline the networks use (fitted on ``P_train``): its band split and features.
    P_train : (T, n, 3) float array
        Aligned training meshes; every reference is fitted on them.
    P : (B, n, 3) float array
        Aligned meshes to reconstruct.
    n_components : int
        The latent size (64 for the paper's 8 x 8), in [2, T - 1]: components of each whole-mesh
        PCA, split evenly between the bands for the two-band PCA.

    Returns
    -------
    reconstructions : dict of str -> (B, n, 3) float64 array
        ``"pca-euclidean"``: PCA of the vertex coordinates; ``"pca-standardised"``: PCA of the
        coordinates standardised per vertex and axis (the classic morphable model);
        ``"pca-two-band"``: PCA of each band's features (``pipeline.encode``), decoded and
        assembled by ``pipeline.decode``.
    """
    from dsm_lite.features import make_representation
    P_train, P = np.asarray(P_train, dtype=np.float64), np.asarray(P, dtype=np.float64)
    if P_train.ndim != 3 or P.ndim != 3 or P_train.shape[1:] != P.shape[1:] or len(P_train) < 3 or len(P) == 0:
        raise ValueError(f"P_train (T >= 3, n, 3) and P (B >= 1, n, 3) must share n, got {P_train.shape} and {P.shape}")
    n_components = check_int(n_components, "n_components", 2, len(P_train) - 1)
    flat = lambda X: X.reshape(len(X), -1)
    out = {"pca-euclidean": _pca_reconstruction(flat(P_train), flat(P), n_components).reshape(P.shape)}
    std = make_representation("standardised_euclidean").fit(P_train)
    rec = _pca_reconstruction(flat(std.forward(P_train)), flat(std.forward(P)), n_components)
    out["pca-standardised"] = std.inverse(rec.reshape(P.shape))
    out["pca-two-band"] = BandPCA(pipeline, n_components).fit(P_train).reconstruct(P)
    return out


class BandPCA:
    """Two-band PCA: PCA of each band's features, the linear model of a two-band network's size.

    It has a network's interface (``encode`` to codes, ``decode`` to meshes), so whatever is done
    with a model's codes (arithmetic, interpolation) can be done with its linear reference.

    Parameters
    ----------
    pipeline : BandPipeline
        The band split and features (``pipeline.encode`` / ``pipeline.decode``).
    n_components : int
        The total latent size, at least 2: ``n_components // 2`` components for the low band's
        features, the rest for the high band's.

    Attributes
    ----------
    low_, high_ : PCA
        Each band's PCA, after :meth:`fit`.
    """

    def __init__(self, pipeline, n_components: int):
        self.pipeline = pipeline
        self.n_components = check_int(n_components, "n_components", 2)

    def fit(self, P_train) -> "BandPCA":
        """Fit both PCAs on aligned training meshes (T, n, 3); each band's PCA needs
        T > its components (``n_components // 2`` and the rest), which PCA's own check enforces."""
        half = self.n_components // 2
        low, high = self.pipeline.encode(np.asarray(P_train, dtype=np.float64))
        self.low_ = PCA(half).fit(low.reshape(len(low), -1))
        self.high_ = PCA(self.n_components - half).fit(high.reshape(len(high), -1))
        return self

    def encode(self, P):
        """Codes ``(z_low, z_high)`` of aligned meshes (B, n, 3): (B, n_components // 2) and the rest."""
        self._check_fitted()
        low, high = self.pipeline.encode(np.asarray(P, dtype=np.float64))
        return self.low_.transform(low.reshape(len(low), -1)), self.high_.transform(high.reshape(len(high), -1))

    def decode(self, z_low, z_high, refine=None, anderson=0):
        """Meshes (B, n, 3) from codes, through the pipeline's band inverses and assembly."""
        self._check_fitted()
        n = self.pipeline.n_vertices
        low = self.low_.inverse_transform(z_low).reshape(-1, n, 3)
        high = self.high_.inverse_transform(z_high)
        return self.pipeline.decode(low, high.reshape(len(high), n, -1), refine=refine, anderson=anderson)

    def reconstruct(self, P, refine=None, anderson=0):
        """Encode and decode aligned meshes (B, n, 3)."""
        return self.decode(*self.encode(P), refine=refine, anderson=anderson)

    def _check_fitted(self):
        if not hasattr(self, "low_"):
            raise ValueError("this BandPCA is not fitted yet: call fit(P_train) first")


def latent_size(model) -> int:
    """The total size of a model's latent code: every entry of its codes of one mesh (64 for the
    paper's 8 x 8), the size of the linear reference that stands beside it."""
    return int(sum(np.prod(code.shape[1:]) for code in model.encode(model.mean[None])))


def reference_size(latent, n_components, n_train) -> int:
    """PCA's size in :func:`evaluate_model`: ``n_components``, or the ``latent`` size capped at what
    ``n_train`` training meshes span (``n_train - 1`` components)."""
    if n_components is None:
        return min(int(latent), n_train - 1)
    return check_int(n_components, "n_components", 1, n_train - 1)


def evaluate_model(model, meshes: dict, faces, people: dict | None = None, *, splits=None,
                   n_components: int | None = None, refine: int | None = None) -> dict:
    """Score a model's reconstructions of aligned meshes beside the mean face and PCA of its latent size.

    Parameters
    ----------
    model : MeshModel
    meshes : dict of str -> (B, n, 3) float array
        Aligned meshes per split (``prepare_data(...).meshes``, and any others such as unseen
        people); must hold ``"train"``, on which the mean face and PCA are fitted (T >= 2 meshes).
        Splits without meshes are left out.
    faces : (m, 3) int array
        The triangles.
    people : dict of str -> (B,) int array, optional
        Which person each mesh of a split shows (``prepare_data(...).people``): that split's
        standard errors are then taken over people (:class:`Score`).
    splits : sequence of str, optional
        The splits to score (every split of ``meshes`` by default); ``"train"`` fits the
        references either way.
    n_components : int, optional
        PCA's size, in [1, T - 1]; default: the model's :func:`latent_size`, at most T - 1.
    refine : int, optional
        DR refinement steps of the model's decoder (its own by default).

    Returns
    -------
    scores : dict of str -> dict of str -> Score
        ``{split: {"model": ..., "mean": ..., "pca": ...}}``: the model's reconstructions, the
        training mean face as every mesh's prediction, and each mesh's projection onto the
        training PCA (:class:`dsm_lite.linear.PCA`). :func:`evaluation_markdown` shows them;
        ``Score.summary()`` gives each as raw floats.

    Raises
    ------
    ValueError
        Without a ``"train"`` split of at least two meshes, for meshes that are not (B, n, 3)
        stacks of the model's n vertices, or an ``n_components`` out of range.
    """
    n = len(model.mean)
    for split, P in meshes.items():
        if np.ndim(P) != 3 or np.shape(P)[1:] != (n, 3):
            raise ValueError(f"meshes[{split!r}] must be a stack (B, {n}, 3) of the model's meshes, got {np.shape(P)}")
    train = np.asarray(meshes.get("train", np.empty((0, n, 3))), dtype=np.float64)
    if len(train) < 2:
        raise ValueError(f"meshes must hold a 'train' split of at least 2 meshes (the references are fitted on it), "
                         f"got splits {sorted(meshes)} with {len(train)} training meshes")
    unknown = sorted(set(splits or ()) - set(meshes))
    if unknown:
        raise ValueError(f"splits {unknown} are not among the meshes given ({sorted(meshes)})")
    pca = PCA(reference_size(latent_size(model), n_components, len(train))).fit(train.reshape(len(train), -1))
    people = people or {}
    results = {}
    for split in (meshes if splits is None else splits):
        P = np.asarray(meshes[split], dtype=np.float64)
        if len(P) == 0:
            continue
        recs = {"model": model.reconstruct(P, refine=refine),
                "mean": np.broadcast_to(pca.mean_.reshape(n, 3), P.shape),
                "pca": pca.inverse_transform(pca.transform(P.reshape(len(P), -1))).reshape(P.shape)}
        results[split] = {method: score(P, rec, faces, people.get(split)) for method, rec in recs.items()}
    return results


def evaluation_markdown(results: dict, latent: int, n_components: int | None = None) -> str:
    """:func:`evaluate_model`'s scores as markdown, one table per split in the paper's units.

    Parameters
    ----------
    results : dict of str -> dict of str -> Score
        What :func:`evaluate_model` returned.
    latent : int
        The model's :func:`latent_size` (its rows' ``latent`` column).
    n_components : int, optional
        The PCA size passed to :func:`evaluate_model`, if one was.

    Returns
    -------
    text : str
        Per split a bold title and :func:`markdown_table` of the model, the mean face (latent 0)
        and PCA: L1 ×10⁻³ and DAME ×10⁻², each ± its standard error, as ``dsm-lite evaluate
        --tables`` shows the comparison. Where PCA spans every training mesh (``T - 1``
        components for ``T`` training meshes), a closing line says that its training row is zero
        by construction, and whether its size was capped below the model's latent size.
    """
    n_train = len(results["train"]["pca"])
    size = {"model": int(latent), "mean": 0, "pca": reference_size(latent, n_components, n_train)}
    rows = [result_row(method, split, s, size[method]) for split, methods in results.items()
            for method, s in methods.items()]
    text = "\n\n".join(f"**{split} split**\n\n" + markdown_table(rows, split) for split in results) + "\n"
    if size["pca"] == n_train - 1:
        capped = (f", capped from the model's latent size {int(latent)}" if size["pca"] < int(latent) else "")
        text += (f"\nPCA has {size['pca']} components{capped}: with {n_train} training meshes that is all they "
                 "span, so PCA reproduces every training mesh and its training row is zero by construction.\n")
    return text


@dataclass
class ResultRow:
    """One model on one split: means and standard errors (raw, as :class:`Score` gives them), and
    provenance.

    ``n_people`` is the number of people the standard errors are taken over (0 in rows written
    before they were; those errors are over the meshes). ``seed`` is the training seed: a network
    trained with several has one row per seed and split. ``epochs`` and ``steps`` are what it
    trained, ``parameters`` its size, ``lr``, ``schedule`` and ``patience`` its recipe (0 and "" for
    the linear references and rows written before); ``diverged`` the rates at which its training
    diverged before it trained at ``lr`` (comma-separated, "" where none). ``units`` is ``"raw"``: rows written before
    the package kept raw values held the paper's units and no ``units`` field, and
    :func:`load_results` refuses them.
    """

    model: str
    split: str
    n_meshes: int
    l1: float
    l1_se: float
    dame: float
    dame_se: float
    latent_size: int
    command: str = ""
    seed: int = 0
    dataset: str = ""
    epochs: int = 0
    wall_seconds: float = 0.0
    n_people: int = 0
    units: str = "raw"
    steps: int = 0
    parameters: int = 0
    lr: float = 0.0
    schedule: str = ""
    patience: int = 0
    diverged: str = ""


def result_row(model: str, split: str, s: Score, latent_size: int, **provenance) -> ResultRow:
    """A :class:`ResultRow` from a :class:`Score` and the run's provenance (command, seed, ...)."""
    return ResultRow(model, split, len(s), s.mean("l1"), s.sem("l1"), s.mean("dame"), s.sem("dame"),
                     int(latent_size), **provenance, n_people=s.n_groups if s.groups is not None else 0)


def _with(path, suffix):
    """``path`` with ``suffix``, replacing a .json or .csv one: model names have dots of their own
    (``dsm-gamma0.4``), which :meth:`Path.with_suffix` would cut."""
    path = Path(path)
    stem = path.name[:-len(path.suffix)] if path.suffix in (".json", ".csv") else path.name
    return path.with_name(stem + suffix)


def save_results(path, rows) -> None:
    """Save rows as ``path`` with suffix .json and .csv (same stem), each atomically."""
    if isinstance(path, (list, tuple)):
        raise TypeError("save_results(path, rows) takes the path first, got a list of rows as the path")
    rows = [asdict(r) for r in rows]
    text = json.dumps(rows, indent=1) + "\n"
    atomic_write(_with(path, ".json"), lambda f: f.write(text.encode()))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, [f.name for f in fields(ResultRow)], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(_with(path, ".csv"), lambda f: f.write(buf.getvalue().encode()))


def load_results(path) -> list:
    """Rows saved by :func:`save_results` (from the .json file)."""
    path = _with(path, ".json")
    if not path.is_file():
        raise FileNotFoundError(f"no results file {path}")
    rows = json.loads(path.read_text())
    old = [r.get("model") for r in rows if r.get("units") != "raw"]
    if old:
        raise ValueError(f"{path} holds rows in the paper's units (no units='raw': written by an older dsm_lite), "
                         f"the first of model {old[0]!r}; score them again (remove the file and its .scores.npz)")
    return [ResultRow(**r) for r in rows]


def markdown_table(rows, split: str) -> str:
    """A markdown table of the rows of one split: L1 x 1e-3 and DAME x 1e-2, each ± its standard
    error over people, and the meshes (people) they are taken over.

    A model with rows of several training seeds is one line: the mean over its seeds ± the mean of
    their standard errors over people, then the standard deviation over the seeds in brackets, with
    its epochs as the range they trained.
    """
    chosen = [r for r in rows if r.split == split]
    if not chosen:
        raise ValueError(f"no rows for split {split!r}; splits present: {sorted({r.split for r in rows})}")
    lines = ["| model | latent | seeds | epochs | L1 ×10⁻³ | DAME ×10⁻² | meshes (people) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for model in dict.fromkeys(r.model for r in chosen):
        mine = [r for r in chosen if r.model == model]
        r = mine[0]
        people = f" ({r.n_people})" if r.n_people else ""
        trained = sorted({m.epochs for m in mine if m.epochs})
        epochs = "–" if not trained else f"{trained[0]}" if len(trained) == 1 else f"{trained[0]}–{trained[-1]}"
        cells = []
        for metric, scale in (("l1", L1_SCALE), ("dame", DAME_SCALE)):
            values = [getattr(m, metric) for m in mine]
            cell = _shown(np.mean(values), np.mean([getattr(m, f"{metric}_se") for m in mine]), scale)
            cells.append(cell + (f" ({np.std(values, ddof=1) * scale:.3f})" if len(mine) > 1 else ""))
        lines.append(f"| {model} | {r.latent_size} | {len(mine)} | {epochs} | {cells[0]} | {cells[1]} | "
                     f"{r.n_meshes}{people} |")
    return "\n".join(lines)


def _shown(value, se, scale, sign=""):
    """A raw value and its standard error in the paper's units: ``"1.234 ± 0.056"``."""
    return f"{value * scale:{sign}.3f} ± {se * scale:.3f}"


def verdict(difference: float, se: float, z: float = 2.0) -> str:
    """``"better"``, ``"worse"`` or ``"within noise"``: a paired difference (lower is better) read at ``z`` errors."""
    return "within noise" if abs(difference) <= z * se else "better" if difference < 0 else "worse"


def comparison_table(scores: dict, reference, split: str, models=None, alpha: float = 0.05) -> str:
    """Markdown: each model's paired difference from its reference on one split, L1 and DAME.

    Parameters
    ----------
    scores : dict of str -> dict of str -> Score
        ``{model: {split: Score}}`` (:func:`load_sweep`).
    reference : str or dict of str -> str
        The model every other is compared with, or each model's own (``{"vgae-dr":
        "vgae-normalised-dr", ...}``: an ablation, each step against its own base).
    split : str
    models : sequence of str, optional
        The rows (default: every model with that split but the reference; the dict's keys).
    alpha : float
        The family-wise level of the table's verdicts.

    Notes
    -----
    Each cell is :func:`paired_difference` (model minus reference, shown in the paper's units, ±
    one standard error over people) and its verdict: a two-sided :func:`paired_test` on the
    people's degrees of freedom, Holm-corrected (:func:`holm`) over every comparison of the table
    (two per row). Negative and better means the model's error is lower.
    """
    if isinstance(reference, dict):
        references = dict(reference) if models is None else {m: reference[m] for m in models}
    else:
        if models is None:
            models = [m for m in scores if m != reference and split in scores[m]]
        references = {m: reference for m in models}
    for m, ref in references.items():
        for name in (m, ref):
            if name not in scores or split not in scores[name]:
                raise ValueError(f"no scores of {name!r} on split {split!r}")
    metrics = (("l1", L1_SCALE), ("dame", DAME_SCALE))
    tests = [paired_test(scores[m][split], scores[ref][split], metric) for m, ref in references.items()
             for metric, _ in metrics]
    verdicts = iter(corrected_verdicts(tests, alpha))
    one = len(set(references.values())) == 1
    title = f"model − {next(iter(references.values()))}" if one else "model − its reference"
    lines = [f"| {split}: {title} | ΔL1 ×10⁻³ | | ΔDAME ×10⁻² | |", "|---|---:|---|---:|---|"]
    cells = iter(tests)
    for m, ref in references.items():
        row = []
        for _, scale in metrics:
            test = next(cells)
            row += [_shown(test.difference, test.se, scale, "+"), next(verdicts)]
        lines.append(f"| {m if one else f'{m} − {ref}'} | " + " | ".join(row) + " |")
    if tests:
        lines.append(f"\nVerdicts: paired t-tests over {tests[0].dof + 1} people ({tests[0].dof} degrees of freedom), "
                     f"Holm-corrected over the table's {len(tests)} comparisons at {alpha:.0%}.")
    return "\n".join(lines)


def plot_differences(scores: dict, reference: str, models=None, axes=None, alpha: float = 0.05):
    r"""Each model's paired difference from ``reference`` (L1 and DAME, the paper's units) with its
    two-sided ``1 - alpha`` t interval over people, one axis per metric; returns the two Axes.

    Parameters
    ----------
    scores : dict of str -> Score
        One split's scores on the same meshes (``{model: Score}``).
    reference : str
    models : sequence of str, optional
        The rows, top to bottom (default: every model but the reference, in the dict's order).
    axes : two matplotlib Axes, optional
    alpha : float

    Notes
    -----
    The interval is :math:`\bar d \pm t_{1-\alpha/2,\,N-1}\, s_{\bar d}` with :func:`paired_test`'s
    difference, standard error and degrees of freedom; each interval is for its own comparison
    (uncorrected), so a table's Holm-corrected verdicts (:func:`comparison_table`) can be stricter.
    Left of the dotted zero line the model's error is lower.
    """
    import matplotlib.pyplot as plt
    from scipy.stats import t as student
    models = [m for m in scores if m != reference] if models is None else list(models)
    if axes is None:
        axes = plt.subplots(1, 2, figsize=(9, 0.45 * len(models) + 1.4), sharey=True)[1]
    for ax, (metric, scale, unit) in zip(axes, (("l1", L1_SCALE, "ΔL1 ×10⁻³"), ("dame", DAME_SCALE, "ΔDAME ×10⁻²"))):
        tests = [paired_test(scores[m], scores[reference], metric) for m in models]
        y = np.arange(len(models))[::-1]
        half = [student.ppf(1 - alpha / 2, t.dof) * t.se * scale for t in tests]
        ax.errorbar([t.difference * scale for t in tests], y, xerr=half, fmt="o", color="C0", capsize=3)
        ax.axvline(0.0, color="0.3", linestyle=":", linewidth=1)
        ax.set_yticks(y, models)
        ax.set(xlabel=f"{unit}, model − {reference}")
    axes[0].set_title(f"{1 - alpha:.0%} t intervals over {tests[0].dof + 1} people", fontsize=9, loc="left")
    return axes


def pareto_front(points) -> np.ndarray:
    """Which points no other point beats on both coordinates (lower is better on each).

    Parameters
    ----------
    points : (N, 2) float array
        One row per model: (L1, DAME), say.

    Returns
    -------
    front : (N,) bool array
        True where no other point is at most as large on both coordinates and smaller on one.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 2 or not np.isfinite(P).all():
        raise ValueError(f"points must be a finite (N, 2) array, got shape {P.shape}")
    no_worse = (P[None, :, :] <= P[:, None, :]).all(-1)      # [i, j]: j is no worse than i on both
    better = (P[None, :, :] < P[:, None, :]).any(-1)
    return ~(no_worse & better).any(1)


def pareto_models(rows, split: str) -> list:
    """The models of one split's rows on its L1-DAME Pareto front (:func:`pareto_front`), in row order."""
    chosen = [r for r in rows if r.split == split]
    if not chosen:
        raise ValueError(f"no rows for split {split!r}; splits present: {sorted({r.split for r in rows})}")
    return [r.model for r, on in zip(chosen, pareto_front([[r.l1, r.dame] for r in chosen])) if on]


def plot_tradeoff(rows, split: str, ax=None, label=True, log=True):
    """The L1-DAME scatter of one split with its Pareto front (the paper's scatter figure).

    Networks are dots (DSM variants blue, others orange) and the linear references (rows with
    ``epochs == 0``) open squares, each with bars of one standard error; the front
    (:func:`pareto_front`) is the dashed staircase and its members are ringed. ``log`` puts both
    axes on log scales, so that far-off models do not squeeze the rest into a corner. The axes
    show the paper's units.

    Returns
    -------
    ax : matplotlib Axes
    """
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter
    chosen = [r for r in rows if r.split == split]
    if not chosen:
        raise ValueError(f"no rows for split {split!r}; splits present: {sorted({r.split for r in rows})}")
    ax = ax or plt.subplots(figsize=(5.5, 4.2))[1]
    xy = np.array([[r.l1 * L1_SCALE, r.dame * DAME_SCALE] for r in chosen])
    front = pareto_front(xy)
    for r, (x, y) in zip(chosen, xy):
        linear = r.epochs == 0
        ax.errorbar(x, y, xerr=r.l1_se * L1_SCALE, yerr=r.dame_se * DAME_SCALE, fmt="s" if linear else "o", ms=6, capsize=2,
                    color="0.45" if linear else "C0" if r.model.startswith("dsm") else "C1",
                    mfc="white" if linear else None)
    steps = xy[front][np.argsort(xy[front][:, 0])]
    ax.step(steps[:, 0], steps[:, 1], where="post", ls="--", color="C3", lw=1, label="Pareto front")
    ax.plot(*steps.T, "o", ms=11, mfc="none", mec="C3")
    if log:
        ax.set(xscale="log", yscale="log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(LogLocator(subs=(1.0, 1.5, 2.0, 3.0, 5.0, 7.0)))
            axis.set_major_formatter(FormatStrFormatter("%g"))
            axis.set_minor_formatter(NullFormatter())
    ax.set(xlabel="L1 ×10⁻³ (lower is better)", ylabel="DAME ×10⁻² (lower is better)", title=f"{split} split")
    ax.legend(loc="upper left", fontsize=8)
    if label:
        _place_labels(ax, xy, [r.model for r in chosen])
    return ax


def _place_labels(ax, xy, names, fontsize=7):
    """Annotate points, each label at the first of a few offsets that overlaps no label placed yet."""
    ax.get_xlim(), ax.get_ylim()          # settle the autoscaled limits before converting to pixels
    pts = ax.transData.transform(xy)
    w_char, h = 0.6 * fontsize, 1.2 * fontsize
    boxes = []
    offsets = [(4, 3), (4, -11), (-4, 3), (-4, -11), (4, 13), (4, -21), (-4, 13), (-4, -21)]
    for (px, py), (x, y), name in zip(pts, xy, names):
        w = w_char * len(name)
        for dx, dy in offsets:
            x0 = px + dx if dx > 0 else px + dx - w
            box = (x0, py + dy, x0 + w, py + dy + h)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in boxes):
                break
        boxes.append(box)
        ax.annotate(name, (x, y), xytext=(dx, dy), textcoords="offset points", fontsize=fontsize,
                    ha="left" if dx > 0 else "right")


def load_sweep(out) -> tuple:
    """A sweep's rows and per-mesh scores, ``(rows, {model: {split: Score}})``.

    The linear references' rows (``out/linear.json``) come first, then those of every network of
    :data:`EVALUATION_MODELS` scored so far (``out/<name>.json``), so a sweep still running can be
    read. A network trained with several seeds has one row per seed, and its Score per split holds
    each mesh's value averaged over those seeds (what paired comparisons of the model test).
    """
    out = Path(out)
    rows = load_results(out / "linear")
    rows += [r for name in EVALUATION_MODELS if (out / f"{name}.json").is_file() for r in load_results(out / name)]
    scores = {}
    for name in dict.fromkeys(r.model for r in rows):
        if name in LINEAR_MODELS:
            scores[name] = load_scores(_scores_path(out, name))
            continue
        runs = [load_scores(_scores_path(out, name, seed)) for seed in sorted({r.seed for r in rows if r.model == name})]
        scores[name] = {split: Score(np.mean([run[split].l1 for run in runs], axis=0),
                                     np.mean([run[split].dame for run in runs], axis=0), runs[0][split].groups)
                        for split in runs[0]}
    return rows, scores


def results_markdown(out, reference: str = "pca-euclidean") -> str:
    """The README's results section for a sweep in ``out``: per split, the table of every row
    (:func:`markdown_table`) and every network's paired difference from ``reference``
    (:func:`comparison_table`)."""
    rows, scores = load_sweep(out)
    networks = [m for m in scores if any(r.model == m and r.epochs > 0 for r in rows)]
    parts = []
    for split in dict.fromkeys(r.split for r in rows):
        parts += [f"**{split} split**", markdown_table(rows, split), comparison_table(scores, reference, split, networks)]
    return "\n\n".join(parts) + "\n"


def protocols_markdown(root=".") -> str:
    """``dsm-lite evaluate --tables``: under a heading per protocol, :func:`results_markdown` of each
    protocol's folder (:data:`RESULTS_FOLDERS`, relative to ``root``) that holds results."""
    found = {p: Path(root) / folder for p, folder in RESULTS_FOLDERS.items() if (Path(root) / folder / "linear.json").is_file()}
    if not found:
        raise FileNotFoundError(f"no results in {', '.join(RESULTS_FOLDERS.values())} under {root}")
    return "\n".join(f"#### {PROTOCOL_TITLES[p]}\n\n" + results_markdown(folder) for p, folder in found.items())


# --------------------------------------------------------------------------------------------
# the whole comparison: every network trained until it stops improving, several seeds, two protocols

#: The networks of the comparison (paper Tables 3 and 4, the split k and the conditioning factor):
#: name -> settings of :class:`dsm_lite.config.TrainConfig` beyond the shared ones. ``k_fraction``
#: sets ``k`` as a fraction of the vertex count; ``family`` names the network whose learning-rate
#: probe it shares (its own by default: DSM's variants share DSM's).
EVALUATION_MODELS = {
    "dsm": {"model": "dsm", "gamma": 1.0},
    "dsm-gamma0.4": {"model": "dsm", "gamma": 0.4, "family": "dsm"},
    "dsm-k2": {"model": "dsm", "k_fraction": 0.02, "family": "dsm"},
    "dsm-k10": {"model": "dsm", "k_fraction": 0.10, "family": "dsm"},
    # two more splits, so that five values of k (1, 2, 4, 6, 10 % of n) test dsm_lite.splitting's objective
    "dsm-k1": {"model": "dsm", "k_fraction": 0.01, "family": "dsm"},
    "dsm-k6": {"model": "dsm", "k_fraction": 0.06, "family": "dsm"},
    "vgae-euclidean": {"model": "baseline", "representation": "euclidean"},
    "vgae-standardised": {"model": "baseline", "representation": "standardised_euclidean"},
    "vgae-dr": {"model": "baseline", "representation": "dr"},
    "vgae-normalised-dr": {"model": "baseline", "representation": "normalised_dr"},
}
#: Every network's epoch cap in :func:`run_evaluation` and :func:`people_curve`, and the epochs
#: without a better validation score after which a run stops.
EVALUATION_EPOCHS, EVALUATION_PATIENCE = 30, 10
#: The learning rates each family probes (``dsm-lite evaluate --probe``), and the probes' epochs.
PROBE_RATES, PROBE_EPOCHS = (5e-4, 1e-3, 2e-3), 6
#: The most rates a probe adds beyond either end of its grid to bracket the best one.
PROBE_BRACKET = 2

#: The data sets of a comparison: the bundled one, five expressions of each of 200 people, and the
#: paper's protocol ("only the shapes with a neutral expression are used"), one neutral face of each
#: of 800 people (FaceScape has 807). Both are split 85/5/10 by person.
PROTOCOLS = {"expressions": {"n_meshes": 1000, "n_expressions": 5},
             "neutral": {"n_meshes": 800, "n_expressions": 1}}

#: Where ``dsm-lite evaluate --all`` writes each protocol's comparison (relative to the working folder).
RESULTS_FOLDERS = {"expressions": "results/comparison/expressions", "neutral": "results/comparison/neutral"}
#: Each protocol's heading in ``dsm-lite evaluate --tables``.
PROTOCOL_TITLES = {"expressions": "Five expressions per person (200 people)",
                   "neutral": "Neutral faces only, one per person (800 people: the paper's protocol)"}

#: The linear references' rows in ``linear.json`` (:func:`linear_references`).
LINEAR_MODELS = ("pca-euclidean", "pca-standardised", "pca-two-band")


def _scores_path(out, name, seed=None):
    """A network's per-mesh scores of one training seed, ``NAME.seedS.scores.npz`` (a linear
    reference's, which has no seed: ``NAME.scores.npz``)."""
    return Path(out) / (f"{name}.scores.npz" if seed is None else f"{name}.seed{seed}.scores.npz")


def _protocol_settings(protocol):
    """The data-set settings of a protocol (a fresh dict); ``ValueError`` for an unknown one."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {tuple(PROTOCOLS)}, got {protocol!r}")
    return dict(PROTOCOLS[protocol])


def _family(name):
    return EVALUATION_MODELS[name].get("family", name)


def _config(name, epochs, n_meshes, threads, shared):
    from dsm_lite.config import TrainConfig
    settings = dict(EVALUATION_MODELS[name])
    settings.pop("family", None)
    fraction = settings.pop("k_fraction", None)
    cfg = TrainConfig(**{"n_meshes": n_meshes, "lr": 1e-3, "epochs": epochs, "threads": threads, **shared, **settings})
    if fraction is not None:
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "k": int(round(fraction * cfg.n_vertices))})
    return cfg


def _provenance(cfg, command, wall, steps=0, parameters=0):
    return {"command": command, "seed": cfg.seed,
            "dataset": f"synthetic_faces(n_meshes={cfg.n_meshes}, n_vertices={cfg.n_vertices}, "
                       f"seed={cfg.data_seed}, n_expressions={cfg.n_expressions})",
            "epochs": cfg.epochs, "wall_seconds": round(float(wall), 1), "steps": int(steps),
            "parameters": int(parameters)}


def _best_rate(scores: dict) -> float:
    """The rate of the best (lowest) score in ``{rate: score}``, the lower rate on a tie."""
    return min(scores, key=lambda lr: (scores[lr], lr))


def next_probe_rate(scores: dict, grid, bracket: int = PROBE_BRACKET):
    """The rate to probe next so that the best one is bracketed, or None.

    ``scores`` maps each probed rate to its score (``inf`` where it diverged), ``grid`` is the
    rates asked for. Where the best rate (the lower one on a tie) is the highest probed, the next
    is twice it; where it is the lowest, half it; at most ``bracket`` rates outside the grid's
    range are probed in all. With fewer than two rates there is no edge to move past.
    """
    lo, hi = min(grid), max(grid)
    # the probes file keys each rate by f"{lr:g}", six digits: a grid rate read back may differ by 1e-6
    outside = sum(1 for lr in scores if not lo * (1 - 1e-5) <= lr <= hi * (1 + 1e-5))
    if len(scores) < 2 or outside >= bracket:
        return None
    rates, best = sorted(scores), _best_rate(scores)
    if best == rates[-1]:
        return 2 * best
    if best == rates[0]:
        return best / 2
    return None


def probe_learning_rates(out, family: str, lrs=PROBE_RATES, *, epochs: int = PROBE_EPOCHS,
                         protocol: str = "expressions", threads: int = 2, config=None, bracket: int = PROBE_BRACKET,
                         progress: bool = False, log=print) -> float:
    """A network family's learning rate: the one whose short run scores best on validation.

    Each rate of ``lrs`` trains the family's network (:data:`EVALUATION_MODELS`) for ``epochs``
    epochs on the ``protocol``'s data set in ``out/probes/FAMILY-lrRATE`` (resumed if there), with
    the shared settings ``config`` (the default schedule, over the probe's epochs, and no
    patience); the score is the run's best validation score (:func:`dsm_lite.train.train`'s model
    selection). Where the best rate lies at an end of the rates probed, the grid is extended past
    it (:func:`next_probe_rate`, at most ``bracket`` rates), so that the rate chosen is a minimum,
    not an edge. The scores go to ``out/probes.json`` as each run finishes (a rate scored there is
    not run again), and the best rate is returned. A short probe favours fast rates over ones that
    would win in a long run, which the long run's schedule (a one-cycle warm-up and fall) tempers.
    """
    import time

    from dsm_lite.checkpoint import load_history
    from dsm_lite.train import train
    if family not in EVALUATION_MODELS or _family(family) != family:
        raise ValueError(f"family must be one of {sorted({_family(n) for n in EVALUATION_MODELS})}, got {family!r}")
    shared = {**_protocol_settings(protocol), **dict(config or {})}
    n_meshes = shared.pop("n_meshes")
    out, path = Path(out), Path(out) / "probes.json"
    lrs = [float(lr) for lr in lrs]
    if not lrs or min(lrs) <= 0:
        raise ValueError(f"lrs must be positive learning rates, got {lrs!r}")
    bracket = check_int(bracket, "bracket", 0)
    probes = json.loads(path.read_text()) if path.is_file() else {}
    mine = probes.setdefault(family, {"epochs": int(epochs), "scores": {}, "seconds": {}})
    if mine["epochs"] != int(epochs):
        raise ValueError(f"{path} probed {family} over {mine['epochs']} epochs, not {epochs}; remove its entry to probe again")
    rates = list(lrs)
    while True:
        for lr in rates:
            key = f"{lr:g}"
            if key in mine["scores"]:
                continue
            cfg = _config(family, epochs, n_meshes, threads, {**shared, "lr": lr})
            run = out / "probes" / f"{family}-lr{key}"
            start = time.perf_counter()
            try:
                train(cfg, run, resume=True, progress=progress, log=log)
                best = float(np.min(load_history(run)["score"]))
                mine["scores"][key] = best if math.isfinite(best) else math.inf
            except FloatingPointError:
                mine["scores"][key] = math.inf                 # diverged: the rate is too high
            mine["seconds"][key] = round(time.perf_counter() - start, 1)
            with locked(path):                      # another lane may probe another family into the same file
                probes = json.loads(path.read_text()) if path.is_file() else {}
                probes[family] = mine
                text = json.dumps(probes, indent=1) + "\n"
                atomic_write(path, lambda f: f.write(text.encode()))
            log(f"probe {family} lr {key}: best validation score {mine['scores'][key]:.4f}")
        extra = next_probe_rate({float(k): v for k, v in mine["scores"].items()}, lrs, bracket)
        if extra is None:
            break
        log(f"probe {family}: the best rate so far is an end of the rates probed; probing lr {extra:g}")
        rates = [extra]
    return probed_rates(path)[family]


def probed_rates(path) -> dict:
    """Each family's learning rate in a probes file (:func:`probe_learning_rates`): ``{family: lr}``,
    the rate of the best validation score (the lower rate on a tie)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no probes file {path} (dsm-lite evaluate --probe writes it)")
    probes = json.loads(path.read_text())
    diverged = [family for family, p in probes.items() if not any(math.isfinite(v) for v in p["scores"].values())]
    if diverged:
        raise FloatingPointError(f"{path}: every rate probed for {diverged[0]} diverged "
                                 f"({', '.join(sorted(probes[diverged[0]]['scores'], key=float))}); probe lower rates")
    return {family: _best_rate({float(lr): v for lr, v in p["scores"].items()}) for family, p in probes.items()}


#: How many times :func:`run_evaluation` halves a network's learning rate after its training diverged.
MAX_HALVINGS = 2
#: The file a diverged attempt keeps beside its checkpoints: the error that stopped it.
DIVERGED_FILE = "diverged.txt"


def diverged_folder(run, lr) -> Path:
    """Where :func:`run_evaluation` moves a run folder whose training diverged at rate ``lr``:
    its sibling ``NAME.diverged-lrRATE`` (``seed0`` -> ``seed0.diverged-lr0.004``)."""
    run = Path(run)
    return run.with_name(f"{run.name}.diverged-lr{lr:g}")


def _train_finite(cfg, run, *, progress, log):
    """Train ``cfg`` in ``run``; where the training diverges (a non-finite loss), move the attempt
    aside (:func:`diverged_folder`) and train again from the start in ``run`` at half the rate, at
    most :data:`MAX_HALVINGS` times, so that ``run`` always holds the run that trained. A rate
    whose attempt is already aside is not tried again. Returns the config that trained and the
    rates that diverged."""
    from dsm_lite.train import train
    diverged = []
    for _ in range(MAX_HALVINGS + 1):
        aside = diverged_folder(run, cfg.lr)
        if not aside.is_dir():
            try:
                train(cfg, run, resume=True, progress=progress, log=log)
                return cfg, diverged
            except FloatingPointError as error:
                if run.is_dir():                        # a failed first epoch leaves no folder
                    run.rename(aside)
                atomic_write(aside / DIVERGED_FILE, lambda f: f.write(f"lr {cfg.lr:g}: {error}\n".encode()))
        diverged.append(cfg.lr)
        if len(diverged) <= MAX_HALVINGS:
            log(f"{run}: diverged at lr {cfg.lr:g} (kept in {aside}); training again at {cfg.lr / 2:g}")
        cfg = dataclasses.replace(cfg, lr=cfg.lr / 2)
    raise FloatingPointError(f"{run}: training diverged at every rate tried ({', '.join(f'{lr:g}' for lr in diverged)}; "
                             f"each attempt is kept in {run.name}.diverged-lr*)")


def run_evaluation(out, *, protocol: str = "expressions", seeds=(0,), epochs: int = EVALUATION_EPOCHS,
                   threads: int = 2, models=None, splits=("train", "test"), config=None, rates=None,
                   progress: bool = True, log=print) -> list:
    """Train and score every network of :data:`EVALUATION_MODELS` and the linear references.

    Each network trains once per seed in ``out/NAME/seedS`` (resuming its run if one is there)
    and, once trained, is scored on ``splits``; its rows go to ``out/NAME.json`` and ``.csv`` and
    its per-mesh scores to ``out/NAME.seedS.scores.npz`` (:func:`load_scores`) at once, and a
    network whose files are there is skipped, so an interrupted sweep continues where it stopped.
    A network whose training diverges trains again from the start at half the rate (at most
    :data:`MAX_HALVINGS` times), its diverged attempt moved aside (:func:`diverged_folder`), so
    ``out/NAME/seedS`` always holds the run that trained; its rows record the rates that diverged.
    The linear references (:func:`linear_references`) go to ``out/linear.json`` and
    ``out/REFERENCE.scores.npz``. All rows together are written to ``out/results.json`` and ``.csv``.

    Parameters
    ----------
    out : str or os.PathLike
        Folder of the runs and results files.
    protocol : str
        The data set, one of :data:`PROTOCOLS`.
    seeds : sequence of int
        Training seeds (weights, batches and sampling) of every network; the data set and its
        split stay the same.
    epochs : int
        Every network's cap: a run stops earlier once its validation score has not improved for
        :data:`EVALUATION_PATIENCE` epochs (``config={"patience": p}`` changes that).
    threads : int
        torch threads.
    models : sequence of str, optional
        A subset of :data:`EVALUATION_MODELS` (all by default).
    splits : sequence of str
        The splits scored.
    config : dict, optional
        Further :class:`~dsm_lite.config.TrainConfig` settings shared by every network (the recipe:
        ``schedule``, ``patience``, ...; the tests train tiny ones: ``n_vertices``, ``channels``, ...).
    rates : dict of str -> float, optional
        Each family's learning rate (:func:`probed_rates` of a :func:`probe_learning_rates` file);
        without it every network trains at ``config``'s ``lr`` (1e-3 by default).

    Returns
    -------
    rows : list of ResultRow
    """
    import time

    from dsm_lite.checkpoint import load_history, load_model
    from dsm_lite.train import prepare_data
    out = Path(out)
    shared = {**_protocol_settings(protocol), "patience": EVALUATION_PATIENCE, **dict(config or {})}
    n_meshes = shared.pop("n_meshes")
    epochs = check_int(epochs, "epochs", 1)
    rates = dict(rates or {})
    seeds = [check_int(s, "seeds", 0) for s in seeds]
    names = list(EVALUATION_MODELS) if models is None else list(models)
    unknown = [n for n in names if n not in EVALUATION_MODELS]
    if unknown:
        raise ValueError(f"unknown model {unknown[0]!r}; the comparison has {tuple(EVALUATION_MODELS)}")
    missing = sorted({_family(n) for n in names} - set(rates)) if rates else []
    if missing:
        raise ValueError(f"rates has no learning rate for the families {missing}")
    command = (f"dsm-lite evaluate --all --out {out} --protocol {protocol} --epochs {epochs} "
               f"--seeds {' '.join(map(str, seeds))}" + (f" --models {' '.join(models)}" if models else ""))
    rows = []
    linear = out / "linear.json"
    if not (linear.is_file() and all(_scores_path(out, name).is_file() for name in LINEAR_MODELS)):
        cfg = _config("dsm", epochs, n_meshes, threads, shared)
        start = time.perf_counter()
        data = prepare_data(cfg, features=False)
        # the networks' latent size, or as many components as the training meshes span
        latent = min(cfg.n_latent * cfg.channels[-1] * 2, len(data.meshes["train"]) - 1)
        scores = {name: {} for name in LINEAR_MODELS}
        for split in splits:
            refs = linear_references(data.pipeline, data.meshes["train"], data.meshes[split], latent)
            for name, rec in refs.items():
                scores[name][split] = score(data.meshes[split], rec, data.faces, data.people.get(split))
        wall = time.perf_counter() - start
        for name in LINEAR_MODELS:
            save_scores(_scores_path(out, name), scores[name])
        save_results(linear, [result_row(name, split, s, latent, **_provenance(cfg, command, wall) | {"epochs": 0})
                              for name in LINEAR_MODELS for split, s in scores[name].items()])
        log(f"linear references: {len(LINEAR_MODELS) * len(splits)} rows -> {linear}")
    rows += load_results(linear)
    for name in names:
        path = out / f"{name}.json"
        done = load_results(path) if path.is_file() else []
        have = {r.seed for r in done}
        for seed in [s for s in seeds if s not in have or not _scores_path(out, name, s).is_file()]:
            settings = {**shared, "seed": seed} | ({"lr": rates[_family(name)]} if rates else {})
            cfg, run = _config(name, epochs, n_meshes, threads, settings), out / name / f"seed{seed}"
            cfg, diverged = _train_finite(cfg, run, progress=progress, log=log)
            start = time.perf_counter()
            model = load_model(run / "best.pt")
            data = prepare_data(cfg, model.pipeline, model.representation, features=False)
            history = load_history(run)
            # every epoch's time from the run's history (across interrupted calls), then the scoring's
            wall = float(np.sum(history["seconds"]))
            results = evaluate_model(model, {split: data.meshes[split] for split in ("train", *splits)}, data.faces,
                                     data.people)
            scores = {split: results[split]["model"] for split in splits}
            wall += time.perf_counter() - start
            save_scores(_scores_path(out, name, seed), scores)
            steps = len(history["epoch"]) * math.ceil(len(data.meshes["train"]) / cfg.batch_size)
            parameters = sum(p.numel() for p in model.net.parameters())
            provenance = _provenance(cfg, command, wall, steps, parameters) | {
                "epochs": len(history["epoch"]), "lr": cfg.lr, "schedule": cfg.schedule, "patience": cfg.patience,
                "diverged": ",".join(f"{lr:g}" for lr in diverged)}
            with locked(path):                  # read again: another lane may have added its seeds meanwhile
                done = [r for r in (load_results(path) if path.is_file() else []) if r.seed != seed]
                done += [result_row(name, split, s, latent_size(model), **provenance) for split, s in scores.items()]
                save_results(path, sorted(done, key=lambda r: r.seed))
            log(f"{name} seed {seed}: scored -> {path}")
        rows += load_results(path)
    save_results(out / "results", load_sweep(out)[0])          # every network's rows so far, this call's or not
    return rows


# --------------------------------------------------------------------------------------------
# how the error falls with the number of training people

#: Data-set sizes of :func:`people_curve`: neutral faces, one per person, so 170, 340 and 680 people
#: train (85 %).
PEOPLE_SIZES = (200, 400, 800)


def _high_band_l1(net, F, F_rec):
    """Mean high-band L1 in raw DR units of normalised features ``F_rec`` against ``F`` (tensors)."""
    return float(((F - F_rec).abs() * net.high_scale).mean())


def people_curve(out, sizes=PEOPLE_SIZES, *, epochs: int = EVALUATION_EPOCHS, threads: int = 2, config=None,
                 progress: bool = False, log=print) -> list:
    """DSM's high-band error on held-out people against the number of training people, beside PCA.

    For each size, DSM trains on that many neutral faces (the ``"neutral"`` protocol: one face per
    person, split 85/5/10) in ``out/dsm-N`` (resumed if there), with the shared settings ``config``.
    Each point records the high band's L1 (raw DR units, through the codes' means) on the training
    and test people, and that of PCA of the training people's high-band features with half the
    latent size (the high band's share of the code, 32 of 64), both through the same
    de-normalisation; and the mesh L1 and DAME of the test split beside PCA of the latent size.
    The points go to ``out/people.json`` as each is measured (a size measured there is skipped).

    Returns
    -------
    points : list of dict
        One per size, in order: ``n_meshes``, ``train_people``, ``epochs``, ``best_epoch``, ``lr``
        and ``diverged`` (the rate it trained at, and the comma-separated rates that diverged
        first: :func:`run_evaluation`'s rule),
        ``high_l1`` and ``pca_high_l1`` (each ``{"train": ..., "test": ...}``), ``test`` (the
        model's, the mean face's and PCA's mesh L1 and DAME, raw).
    """
    import torch

    from dsm_lite.checkpoint import load_history, load_model
    from dsm_lite.train import prepare_data
    out, path = Path(out), Path(out) / "people.json"
    points = {p["n_meshes"]: p for p in (json.loads(path.read_text()) if path.is_file() else [])}
    shared = {**_protocol_settings("neutral"), "patience": EVALUATION_PATIENCE, **dict(config or {})}
    shared.pop("n_meshes")
    for n in [check_int(n, "sizes", 10) for n in sizes]:
        if n in points:
            continue
        cfg, run = _config("dsm", epochs, n, threads, shared), out / f"dsm-{n}"
        cfg, diverged = _train_finite(cfg, run, progress=progress, log=log)
        model = load_model(run / "best.pt")
        data = prepare_data(cfg, model.pipeline, model.representation)
        net = model.net
        half = latent_size(model) // 2
        train_high = data.features["train"][1]
        pca = PCA(min(half, len(train_high) - 1)).fit(train_high.reshape(len(train_high), -1).double().numpy())
        high, linear = {}, {}
        with torch.no_grad():
            for split in ("train", "test"):
                F_low, F_high = data.features[split]
                rec = net.decode(*net.codes(F_low, F_high))[1]
                high[split] = _high_band_l1(net, F_high, rec)
                flat = F_high.reshape(len(F_high), -1).double().numpy()
                back = torch.from_numpy(pca.inverse_transform(pca.transform(flat))).float().view_as(F_high)
                linear[split] = _high_band_l1(net, F_high, back)
        mesh = evaluate_model(model, {"train": data.meshes["train"], "test": data.meshes["test"]}, data.faces,
                              data.people, splits=["test"])["test"]
        history = load_history(run)
        points[n] = {"n_meshes": n, "train_people": len(data.meshes["train"]), "epochs": len(history["epoch"]),
                     "best_epoch": int(model.info["epoch"]), "lr": cfg.lr,
                     "diverged": ",".join(f"{lr:g}" for lr in diverged),
                     "high_l1": high, "pca_high_l1": linear,
                     "pca_components": int(pca.n_components),
                     "test": {name: s.summary() for name, s in mesh.items()}}
        text = json.dumps([points[k] for k in sorted(points)], indent=1) + "\n"
        atomic_write(path, lambda f: f.write(text.encode()))
        log(f"people curve: {points[n]['train_people']} training people -> test high-band L1 {high['test']:.5f} "
            f"(PCA-{pca.n_components} {linear['test']:.5f})")
    return [points[k] for k in sorted(points) if k in set(sizes)]


def plot_people_curve(points, ax=None):
    """The held-out high-band L1 of :func:`people_curve`'s points against the training people,
    DSM's and PCA's, with the training people's (in-sample) dashed. Returns the Axes."""
    import matplotlib.pyplot as plt
    ax = ax or plt.subplots(figsize=(5.5, 3.8))[1]
    people = [p["train_people"] for p in points]
    for key, label, colour in (("high_l1", "DSM high band", "C0"), ("pca_high_l1", "PCA of the high band", "0.4")):
        for split, style in (("test", "-o"), ("train", "--")):
            ax.plot(people, [p[key][split] for p in points], style, color=colour,
                    label=f"{label}, {'held-out' if split == 'test' else 'training'} people")
    ax.set(xscale="log", xlabel="training people", ylabel="high-band L1 (raw DR units)",
           title="High-band error against the number of people")
    ax.set_xticks(people, [str(n) for n in people])
    ax.legend(fontsize=7)
    return ax
