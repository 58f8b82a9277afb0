"""Choosing the split k: an objective for where the low band ends, cheap enough for many k.

The paper leaves k to the user and names the question as future work: "an objective function
relating the quality of generated meshes to parameter k … and an optimisation method to obtain the
optimal split efficiently." Training a network per k costs hours; a linear model through the same
pipeline costs seconds. :func:`split_objective` scores one k by the held-out error of the two-band
linear model of the networks' latent size (:class:`~dsm_lite.evaluation.BandPCA`: PCA of each band's
features, fitted on the training faces, through the pipeline's band inverses and assembly), and
:func:`choose_k` searches k: a coarse log-spaced grid, then a golden-section search on log k around
the grid's best, every k evaluated once.

The objective is the sum of the held-out L1 and DAME, each as a share of the mean face's:

.. math:: J(k) = \\frac{\\mathrm{L1}(k)}{\\mathrm{L1}_\\text{mean}} + \\frac{\\mathrm{DAME}(k)}{\\mathrm{DAME}_\\text{mean}}.

It sees what a split does to a model of fixed size: a small k leaves broad shape to the high band's
DR features, a large k leaves fine detail to the low band's coordinates; neither extreme fits well
with half the numbers per band. Whether its optimum is where a trained network's lies is a
measurement, not a given (notebook 02, section 7).

Used in: notebooks/02_band_splitting.ipynb; ``dsm-lite choose-k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dsm_lite._checks import check_int
from dsm_lite.dr import DeformationRepresentation
from dsm_lite.evaluation import BandPCA, score
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import validate_mesh
from dsm_lite.spectral import SpectralBasis

__all__ = ["K_RANGE", "GRID_POINTS", "MAX_TRAIN", "KScore", "KChoice", "SplitSearch", "split_objective",
           "golden_search", "choose_k", "config_meshes"]

#: The default search range of :func:`choose_k`, as fractions of the vertex count n (the package's
#: default is 4 %; the paper's k = 500 on 11,510 to 26,317 vertices is 2-4 %).
K_RANGE = (0.005, 0.16)
#: Points of :func:`choose_k`'s coarse log-spaced grid.
GRID_POINTS = 6
#: Training meshes :func:`config_meshes` keeps by default: each split costs one DR encoding of
#: every training mesh, and PCA of 32 components per band is settled well before the bundled 850.
MAX_TRAIN = 200


@dataclass(frozen=True)
class KScore:
    """One split's held-out score: ``k``, the linear model's mean ``l1`` and ``dame`` (raw units)
    and the ``objective`` (their sum as shares of the mean face's)."""

    k: int
    l1: float
    dame: float
    objective: float


@dataclass(frozen=True)
class KChoice:
    """What :func:`choose_k` found.

    Attributes
    ----------
    k : int
        The split with the lowest objective.
    curve : list of KScore
        Every split evaluated, in increasing k.
    mean_l1, mean_dame : float
        The mean face's held-out errors, the objective's units.
    n_components : int
        The linear model's latent size.
    n_vertices : int
    """

    k: int
    curve: list
    mean_l1: float
    mean_dame: float
    n_components: int
    n_vertices: int

    def table(self) -> str:
        """The curve as markdown: k, its share of n, L1 ×10⁻³, DAME ×10⁻², the objective; the
        chosen row in bold."""
        from dsm_lite.metrics import DAME_SCALE, L1_SCALE
        n = self.n_vertices
        lines = ["| k | k / n | L1 ×10⁻³ | DAME ×10⁻² | objective |", "|---:|---:|---:|---:|---:|"]
        for s in self.curve:
            cells = [f"{s.k}", f"{s.k / n:.1%}", f"{s.l1 * L1_SCALE:.3f}", f"{s.dame * DAME_SCALE:.3f}", f"{s.objective:.4f}"]
            lines.append("| " + " | ".join(f"**{c}**" if s.k == self.k else c for c in cells) + " |")
        return "\n".join(lines)


class SplitSearch:
    """The shared work of scoring many splits of one training set: one eigensolve at the largest k,
    one DR solver of the mean, the held-out meshes and the mean face's errors.

    Parameters
    ----------
    P_train, P_val : (T, n, 3) and (V, n, 3) float arrays
        Aligned training and held-out meshes of one connectivity (T - 1 >= the larger band's
        ``n_components - n_components // 2`` components).
    faces : (m, 3) int array
    k_max : int
        The largest k that will be asked for, in ``[2, n - 1]``.
    n_components : int
        The linear model's latent size (64, the paper's 8 x 8 codes).
    refine : int
        DR refinement steps of the high band's inverse.
    """

    def __init__(self, P_train, P_val, faces, k_max: int, n_components: int = 64, refine: int = 5):
        self.P_train = np.asarray(P_train, dtype=np.float64)
        self.P_val = np.asarray(P_val, dtype=np.float64)
        if self.P_train.ndim != 3 or self.P_val.ndim != 3 or self.P_train.shape[1:] != self.P_val.shape[1:]:
            raise ValueError(f"P_train and P_val must be stacks (B, n, 3) of one n, got {self.P_train.shape} "
                             f"and {self.P_val.shape}")
        self.mean, self.faces = validate_mesh(self.P_train.mean(axis=0), faces, check_winding=True)
        n = len(self.mean)
        self.k_max = check_int(k_max, "k_max", 2, n - 1)
        self.n_components = check_int(n_components, "n_components", 2, 2 * (len(self.P_train) - 1))
        self.refine = check_int(refine, "refine", 0)
        self.basis = SpectralBasis.from_mesh(self.mean, self.faces, self.k_max)
        self.dr = DeformationRepresentation(self.mean, self.faces)
        mean_face = score(self.P_val, np.broadcast_to(self.mean, self.P_val.shape), self.faces)
        self.mean_l1, self.mean_dame = mean_face.mean("l1"), mean_face.mean("dame")
        self._scores = {}

    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    def __call__(self, k: int) -> KScore:
        """The score of split ``k`` (in ``[1, k_max]``), computed once."""
        k = check_int(k, "k", 1, self.k_max)
        if k not in self._scores:
            pipeline = BandPipeline.fit(self.P_train, self.faces, k, refine=self.refine, basis=self.basis, dr=self.dr)
            linear = BandPCA(pipeline, self.n_components).fit(self.P_train)
            s = score(self.P_val, linear.reconstruct(self.P_val), self.faces)
            l1, dame = s.mean("l1"), s.mean("dame")
            self._scores[k] = KScore(k, l1, dame, l1 / self.mean_l1 + dame / self.mean_dame)
        return self._scores[k]

    @property
    def curve(self) -> list:
        """Every split scored so far, in increasing k."""
        return [self._scores[k] for k in sorted(self._scores)]


def split_objective(P_train, P_val, faces, ks, n_components: int = 64, refine: int = 5) -> list:
    """The objective of each split in ``ks``: a list of :class:`KScore` in the order given.

    Parameters
    ----------
    P_train, P_val, faces, n_components, refine
        As for :class:`SplitSearch`.
    ks : sequence of int
        Splits in ``[1, n - 1]``.
    """
    ks = [check_int(k, "k", 1) for k in ks]
    if not ks:
        raise ValueError("ks must hold at least one split")
    search = SplitSearch(P_train, P_val, faces, max(max(ks), 2), n_components, refine)
    return [search(k) for k in ks]


def golden_search(objective, lo: int, hi: int, grid_points: int = GRID_POINTS, ratio: float = 1.1) -> int:
    r"""The integer k in ``[lo, hi]`` with the lowest ``objective(k)`` that a grid and a golden-section
    search on :math:`\log k` find, calling ``objective`` at most once per k.

    Parameters
    ----------
    objective : callable
        ``objective(k) -> float`` for integers k.
    lo, hi : int
        The range, ``1 <= lo < hi``.
    grid_points : int
        Points of the coarse log-spaced grid over the range (at least 3).
    ratio : float
        Stop when the bracket's ends are within this factor of each other (or one apart), > 1.

    Returns
    -------
    k : int
        The best k evaluated.

    Notes
    -----
    The grid's best point and its two neighbours bracket the search; each golden-section step
    then shrinks the bracket on :math:`\log k` by 0.618, keeping the better interior point, with k
    rounded to an integer. Last, the best k's integer neighbours are scored, and theirs while one is
    better, so the answer is a local minimum over the integers. That assumes one minimum between the
    grid's neighbours; the grid guards against a second one elsewhere.
    """
    lo, hi = check_int(lo, "lo", 1), check_int(hi, "hi", 2)
    if lo >= hi:
        raise ValueError(f"the range must have lo < hi, got ({lo}, {hi})")
    grid_points = check_int(grid_points, "grid_points", 3)
    if not (isinstance(ratio, (int, float)) and ratio > 1):
        raise ValueError(f"ratio must be a number > 1, got {ratio!r}")
    seen = {}

    def at(k):
        k = int(min(max(round(k), lo), hi))
        if k not in seen:
            seen[k] = float(objective(k))
        return seen[k]

    grid = sorted({int(round(k)) for k in np.geomspace(lo, hi, grid_points)})
    best = min(range(len(grid)), key=lambda i: at(grid[i]))
    a, b = math.log(grid[max(best - 1, 0)]), math.log(grid[min(best + 1, len(grid) - 1)])
    golden = (math.sqrt(5) - 1) / 2
    c, d = b - golden * (b - a), a + golden * (b - a)
    while b - a > math.log(ratio) and round(math.exp(b)) - round(math.exp(a)) > 1:
        if at(math.exp(c)) <= at(math.exp(d)):
            b, d = d, c
            c = b - golden * (b - a)
        else:
            a, c = c, d
            d = a + golden * (b - a)
    while True:                             # the best k's integer neighbours too, until neither is better
        best = min(seen, key=seen.get)
        todo = [k for k in (best - 1, best + 1) if lo <= k <= hi and k not in seen]
        if not todo:
            return best
        for k in todo:
            at(k)


def choose_k(P_train, P_val, faces, k_range=None, n_components: int = 64, refine: int = 5,
             grid_points: int = GRID_POINTS, ratio: float = 1.1) -> KChoice:
    """The split with the lowest :func:`split_objective`, found with few evaluations.

    Parameters
    ----------
    P_train, P_val, faces, n_components, refine
        As for :class:`SplitSearch`.
    k_range : (int, int), optional
        The smallest and largest k to consider; :data:`K_RANGE` times n by default.
    grid_points : int
        Points of the coarse log-spaced grid over ``k_range`` (at least 3).
    ratio : float
        The golden-section search stops when its bracket's ends are within this factor of each
        other (or one apart), > 1.

    Returns
    -------
    KChoice

    Notes
    -----
    :func:`golden_search` over :class:`SplitSearch`'s objective; with the defaults about fifteen
    splits are scored in all, each once.
    """
    n = np.shape(P_train)[1]
    if k_range is not None and (isinstance(k_range, str) or len(k_range) != 2):
        raise ValueError(f"k_range must be two integers (low, high), got {k_range!r}")
    lo, hi = (max(1, round(K_RANGE[0] * n)), min(n - 1, round(K_RANGE[1] * n))) if k_range is None else k_range
    if not all(isinstance(k, (int, np.integer)) for k in (lo, hi)) or not 1 <= lo < hi <= n - 1:
        raise ValueError(f"k_range must be integers (low, high) with 1 <= low < high <= n - 1 = {n - 1}, got {k_range!r}")
    search = SplitSearch(P_train, P_val, faces, hi, n_components, refine)
    golden_search(lambda k: search(k).objective, lo, hi, grid_points, ratio)
    chosen = min(search.curve, key=lambda s: s.objective)
    return KChoice(chosen.k, search.curve, search.mean_l1, search.mean_dame, search.n_components, search.n_vertices)


def config_meshes(cfg, max_train: int | None = MAX_TRAIN):
    """The aligned training and validation meshes of a run's data, for :func:`choose_k`.

    Parameters
    ----------
    cfg : TrainConfig
        Its synthetic data set, or its folder (``cfg.data``, ``cfg.pattern``, ``cfg.fix_winding``),
        split by person with ``cfg.split`` and ``cfg.split_seed`` as training splits it.
    max_train : int, optional
        Keep the first this many training meshes (whole people, in the split's order); None keeps all.

    Returns
    -------
    P_train, P_val : (T, n, 3), (V, n, 3) float64 arrays
        The training meshes aligned by generalised Procrustes, the validation meshes onto their mean.
    faces : (m, 3) int64 array
    """
    from dsm_lite.datasets import load_mesh_folder, synthetic_faces, train_val_test_split
    from dsm_lite.mesh import align
    if cfg.data is None:
        ds = synthetic_faces(n_meshes=cfg.n_meshes, n_vertices=cfg.n_vertices, seed=cfg.data_seed,
                             n_expressions=cfg.n_expressions)
    else:
        ds = load_mesh_folder(cfg.data, cfg.pattern, fix_winding=cfg.fix_winding)
    train, val, _ = train_val_test_split(ds, cfg.split, seed=cfg.split_seed)
    if len(val) == 0:
        raise ValueError(f"the split {cfg.split} leaves no validation meshes to score the splits on")
    if max_train is not None and len(train) > check_int(max_train, "max_train", 2):
        if ds.identity is None:
            train = train[:max_train]
        else:                                               # whole people, up to the one at max_train
            people = ds.identity[train]
            train = train[people <= people[max_train - 1]]
    P_train, alignment = align(ds.vertices[train])
    return P_train, alignment.align_new(ds.vertices[val])[0], ds.faces
