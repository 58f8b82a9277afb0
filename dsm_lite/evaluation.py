"""Evaluation: L1 and DAME per mesh with their spread, the linear references, and results tables.

The paper reports L1 (x 1e-3) and DAME (x 1e-2) as means over a split. The bundled test split is
small (100 meshes of 20 people), so every score here keeps its per-mesh values and reports the
standard error of the mean beside it, and :func:`within_noise` says when two rows cannot be told
apart. Beside every network stand the **linear references** of the same latent size, which cost
seconds and say how much of a result is learned rather than linear (:func:`linear_references`):
whole-mesh PCA of Euclidean and of standardised coordinates (the classic morphable model), and a
two-band PCA (PCA of each band's features, decoded and assembled by the pipeline).

Results are rows (:class:`ResultRow`) with the command, seed, data set, epochs and wall time that
produced them, written as CSV and JSON (:func:`write_results`, :func:`read_results`) and rendered
as markdown for the README (:func:`markdown_table`).

Used in: notebooks/06_evaluation.ipynb
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from dsm_lite._checks import check_int
from dsm_lite.metrics import dame, l1_error

__all__ = ["L1_SCALE", "DAME_SCALE", "Score", "score", "within_noise", "pca_model", "linear_references",
           "ResultRow", "result_row", "write_results", "read_results", "markdown_table"]

#: The paper's units: L1 is reported x 1e-3 and DAME x 1e-2.
L1_SCALE, DAME_SCALE = 1e3, 1e2


@dataclass(frozen=True)
class Score:
    """Per-mesh L1 and DAME of reconstructions of one split.

    Attributes
    ----------
    l1, dame : (B,) float64 arrays
        Per mesh, in the metrics' own units (multiply by :data:`L1_SCALE`, :data:`DAME_SCALE`
        for the paper's).
    """

    l1: np.ndarray
    dame: np.ndarray

    def __len__(self):
        return len(self.l1)

    def mean(self, metric: str) -> float:
        """The split's mean of ``"l1"`` or ``"dame"``, in the paper's units."""
        return float(np.mean(self._values(metric)))

    def sem(self, metric: str) -> float:
        """The standard error of that mean: the sample standard deviation over sqrt(B)."""
        v = self._values(metric)
        return float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")

    def _values(self, metric):
        if metric not in ("l1", "dame"):
            raise ValueError(f"metric must be 'l1' or 'dame', got {metric!r}")
        return self.l1 * L1_SCALE if metric == "l1" else self.dame * DAME_SCALE


def score(P_ref, P_rec, faces) -> Score:
    """Score reconstructions ``P_rec`` (B, n, 3) of meshes ``P_ref`` (B, n, 3) with faces (m, 3)."""
    P_ref, P_rec = np.asarray(P_ref, dtype=np.float64), np.asarray(P_rec, dtype=np.float64)
    if P_ref.ndim != 3 or P_ref.shape != P_rec.shape or len(P_ref) == 0:
        raise ValueError(f"P_ref and P_rec must be equal non-empty stacks (B, n, 3), got {P_ref.shape} and {P_rec.shape}")
    return Score(np.asarray(l1_error(P_ref, P_rec), dtype=np.float64), np.asarray(dame(P_ref, P_rec, faces), dtype=np.float64))


def within_noise(a: Score, b: Score, metric: str, z: float = 2.0) -> bool:
    """Whether two scores' means differ by less than ``z`` combined standard errors.

    Notes
    -----
    :math:`|\\bar a - \\bar b| < z \\sqrt{s_a^2 + s_b^2}` with :math:`s` the standard errors:
    a rule of thumb for independent samples, not a test that accounts for the meshes being the
    same (a paired comparison would be tighter).
    """
    return abs(a.mean(metric) - b.mean(metric)) < z * float(np.hypot(a.sem(metric), b.sem(metric)))


def pca_model(X_train, n_components: int):
    """A PCA reconstruction function fitted on rows ``X_train`` (T, d): ``X -> X's projection``."""
    from dsm_lite.difficulty import pca_fit, pca_reconstruct
    X_train = np.asarray(X_train, dtype=np.float64)
    n = check_int(n_components, "n_components", 1, len(X_train) - 1)
    mean, comps = pca_fit(X_train, n)
    return lambda X: pca_reconstruct(np.asarray(X, dtype=np.float64), mean, comps)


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
        The latent size (64 for the paper's 8 x 8): components of each whole-mesh PCA, split
        evenly between the bands for the two-band PCA.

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
    flat = lambda X: X.reshape(len(X), -1)
    out = {"pca-euclidean": pca_model(flat(P_train), n_components)(flat(P)).reshape(P.shape)}
    std = make_representation("standardised_euclidean").fit(P_train)
    rec = pca_model(flat(std.forward(P_train)), n_components)(flat(std.forward(P)))
    out["pca-standardised"] = std.inverse(rec.reshape(P.shape))
    half = check_int(n_components, "n_components", 2) // 2
    (low_t, high_t), (low, high) = pipeline.encode(P_train), pipeline.encode(P)
    low_rec = pca_model(flat(low_t), half)(flat(low)).reshape(low.shape)
    high_rec = pca_model(flat(high_t), n_components - half)(flat(high)).reshape(high.shape)
    out["pca-two-band"] = pipeline.decode(low_rec, high_rec)
    return out


@dataclass
class ResultRow:
    """One model on one split: means and standard errors in the paper's units, and provenance."""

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


def result_row(model: str, split: str, s: Score, latent_size: int, **provenance) -> ResultRow:
    """A :class:`ResultRow` from a :class:`Score` and the run's provenance (command, seed, ...)."""
    return ResultRow(model, split, len(s), s.mean("l1"), s.sem("l1"), s.mean("dame"), s.sem("dame"),
                     int(latent_size), **provenance)


def _atomic_write(path: Path, text: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_results(rows, path) -> None:
    """Write rows as ``path`` with suffix .json and .csv (same stem), each atomically."""
    path = Path(path)
    rows = [asdict(r) for r in rows]
    _atomic_write(path.with_suffix(".json"), json.dumps(rows, indent=1) + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, [f.name for f in fields(ResultRow)], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    _atomic_write(path.with_suffix(".csv"), buf.getvalue())


def read_results(path) -> list:
    """Rows written by :func:`write_results` (from the .json file)."""
    path = Path(path).with_suffix(".json")
    if not path.is_file():
        raise FileNotFoundError(f"no results file {path}")
    return [ResultRow(**r) for r in json.loads(path.read_text())]


def markdown_table(rows, split: str) -> str:
    """A markdown table of the rows of one split: L1 x 1e-3 and DAME x 1e-2, each ± its standard error."""
    chosen = [r for r in rows if r.split == split]
    if not chosen:
        raise ValueError(f"no rows for split {split!r}; splits present: {sorted({r.split for r in rows})}")
    lines = ["| model | latent | L1 ×10⁻³ | DAME ×10⁻² | meshes |", "|---|---:|---:|---:|---:|"]
    for r in chosen:
        lines.append(f"| {r.model} | {r.latent_size} | {r.l1:.3f} ± {r.l1_se:.3f} | {r.dame:.3f} ± {r.dame_se:.3f} | "
                     f"{r.n_meshes} |")
    return "\n".join(lines)
