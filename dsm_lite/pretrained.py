"""The shipped models: their names, loading one, the faces none of them saw, and shipping a new one.

The package carries three trained models in ``dsm_lite/pretrained/`` (:data:`PRETRAINED`), each a
float16 checkpoint (``NAME.pt``, :func:`dsm_lite.checkpoint.shipped_checkpoint`) with a JSON beside
it recording how it was trained and what it measures (``NAME.json``). :func:`ship` writes both
from a run; :func:`load_pretrained` reads one back. README.md ("Shipped models") gives the commands
that trained them.

Used in: notebooks/04_vgae_training.ipynb, notebooks/05_multifrequency_editing.ipynb
"""

from __future__ import annotations

import os
from pathlib import Path

from dsm_lite.checkpoint import (load_checkpoint, load_model, model_from_checkpoint, refuse_existing, save_shipped,
                                 shipped_checkpoint)
from dsm_lite.config import TrainConfig, config_flags
from dsm_lite.datasets import synthetic_faces
from dsm_lite.model import MeshModel

__all__ = ["PRETRAINED", "PRETRAINED_DIR", "UNSEEN_SEED", "FolderRunError", "load_pretrained", "unseen_dataset",
           "unseen_meshes", "shipped_metrics", "ship"]

#: Where the shipped models live (inside the package, so they install with it).
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
#: The shipped models: DSM with full and partial conditioning, and the standardised-Euclidean baseline.
PRETRAINED = ("dsm-gamma1.0", "dsm-gamma0.4", "baseline-euclidean-std")
#: Generator seed of the faces no shipped model saw (neither in training nor in model selection).
UNSEEN_SEED = 12345


class FolderRunError(ValueError):
    """A run trained on a folder of meshes given to :func:`ship`, which measures on synthetic people."""


def load_pretrained(name) -> MeshModel:
    """A shipped model by name (see :data:`PRETRAINED`), or any checkpoint by path (a run directory
    means its ``best.pt``).

    Parameters
    ----------
    name : str or os.PathLike
        A shipped model's name, or the path of a run directory or a checkpoint.

    Raises
    ------
    TypeError
        For a ``name`` that is neither a string nor a path (naming it and listing the shipped models).
    ValueError
        For a name that is neither a shipped model (listing them) nor an existing path or ``.pt`` file.
    FileNotFoundError
        For a shipped model whose file is missing from this installation, or a ``.pt`` path with no file.
    """
    if not isinstance(name, (str, os.PathLike)):
        raise TypeError(f"load_pretrained takes a shipped model's name, one of {', '.join(PRETRAINED)}, or the path "
                        f"of a run directory or a checkpoint (.pt), got {name!r}")
    if name in PRETRAINED:
        path = PRETRAINED_DIR / f"{name}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"the shipped model {name!r} is not in {PRETRAINED_DIR} (train and "
                                    f"ship it as README.md's 'Shipped models' section says)")
        return load_model(path)
    path = Path(name)
    if path.suffix == ".pt" or path.exists():
        return load_model(path / "best.pt" if path.is_dir() else path)
    raise ValueError(f"unknown pretrained model {name!r}: the shipped models are {', '.join(PRETRAINED)}; "
                     "or give the path of a run directory or a checkpoint (.pt)")


def unseen_dataset(model: MeshModel, n_meshes: int = 100):
    """A :class:`~dsm_lite.datasets.FaceDataset` (raw poses, with factors and generator) of people from
    a generator seed no model saw (:data:`UNSEEN_SEED`), at the model's resolution."""
    cfg = TrainConfig.from_dict(model.config)
    ds = synthetic_faces(n_meshes=n_meshes, n_vertices=cfg.n_vertices, seed=UNSEEN_SEED,
                         n_expressions=cfg.n_expressions)
    model.pipeline.check_faces(ds.faces)
    return ds


def unseen_meshes(model: MeshModel, n_meshes: int = 100):
    """The meshes (B, n, 3) of :func:`unseen_dataset`, aligned into the model's frame."""
    return model.align(unseen_dataset(model, n_meshes).vertices)


def shipped_metrics(model: MeshModel, cfg: TrainConfig, splits=None) -> dict:
    """What a shipped file records: ``{split: {method: {"l1", "l1_se", "dame", "dame_se"}}}``, raw
    units, for the run's splits and the unseen people (``splits``: a subset), beside the mean face and
    PCA of the model's latent size (:func:`dsm_lite.evaluation.evaluate_model`), and
    ``"pca_components"``, that PCA's size."""
    from dsm_lite.evaluation import evaluate_model, latent_size, reference_size
    from dsm_lite.train import prepare_data
    data = prepare_data(cfg, model.pipeline, model.representation, features=False)
    unseen = unseen_dataset(model)
    meshes = {**data.meshes, "unseen": model.align(unseen.vertices)}
    people = {**data.people, "unseen": unseen.identity}
    scores = evaluate_model(model, meshes, data.faces, people, splits=splits)
    metrics = {split: {method: s.summary() for method, s in row.items()} for split, row in scores.items()}
    return metrics | {"pca_components": reference_size(latent_size(model), None, len(data.meshes["train"]))}


def ship(run, dest, *, force: bool = False, command: str | None = None, wall_seconds: float | None = None) -> dict:
    """Export a run's best model to ``dest`` (.pt, with a .json beside it) and record its metrics,
    measured on the exported float16 file itself (:func:`shipped_metrics`). Returns the metrics.

    ``force`` lets it replace an existing ``dest`` or its .json; ``command`` is recorded as how the
    model was made (default: the ``dsm-lite train`` command of its config and the ``dsm-lite
    ship`` that wrote it); ``wall_seconds``, the training time (default: the sum of its epochs').

    Raises
    ------
    FileExistsError
        For a ``dest`` (or its .json) that exists already, unless ``force``: checked before
        anything is read or written.
    FolderRunError
        For a run on a folder of meshes: its metrics are measured on unseen synthetic people.
    """
    refuse_existing(dest, force)
    path = Path(run) / "best.pt" if Path(run).is_dir() else Path(run)
    state = load_checkpoint(path)
    cfg = TrainConfig.from_dict(state["config"])
    if cfg.data is not None:
        raise FolderRunError(f"{run} was trained on a folder ({cfg.data}); ship exports models trained on the synthetic "
                         "faces (it measures them on unseen synthetic people); use its best.pt directly "
                         "(load_model, dsm-lite evaluate)")
    if command is None:
        command = (f"dsm-lite train {' '.join(config_flags(cfg))} --out {run} && "
                   f"dsm-lite ship {'--force ' if force else ''}{run} {Path(dest).stem}")
    meta = {"command": command, "seed": cfg.seed,
            "dataset": f"synthetic_faces(n_meshes={cfg.n_meshes}, n_vertices={cfg.n_vertices}, "
                       f"seed={cfg.data_seed}, n_expressions={cfg.n_expressions})",
            "split": f"train_val_test_split(ds, {list(cfg.split)}, seed={cfg.split_seed}) by person",
            "unseen": f"synthetic_faces(n_meshes=100, seed={UNSEEN_SEED}) aligned by the model",
            "epochs_trained": len(state["history"]), "best_epoch": state["epoch"],
            "wall_seconds": wall_seconds if wall_seconds is not None
            else round(sum(r["seconds"] for r in state["history"]), 1)}
    shipped = shipped_checkpoint(state, model_from_checkpoint(state, path), meta=meta)
    # refused above if it existed: from here on the file is this call's own, written and then rewritten
    save_shipped(dest, shipped, force=True)
    shipped["metrics"] = shipped_metrics(load_model(dest), cfg)
    save_shipped(dest, shipped, force=True)
    return shipped["metrics"]
