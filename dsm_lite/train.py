"""Training: one resumable loop, the same on one CPU, one GPU or several processes under torchrun.

:func:`train` reads top to bottom: set up (claim the run folder, read the checkpoint being resumed,
prepare the data, build the network and its optimisers), then per epoch :func:`_train_epoch` (one
:func:`_step` per batch), :func:`_end_epoch` (losses reduced and checked, validation, the history
row, model selection) and :func:`_save` (``best.pt``, ``history.csv``, then ``last.pt``), and at the
end the range of the best network's training codes into ``best.pt``. A training step holds
no checks and no host synchronisation: its losses add up on the device and are read once per epoch,
where a non-finite loss stops the run before anything is written, keeping the last good checkpoint.
The files of a run are :mod:`dsm_lite.checkpoint`'s; the settings :class:`~dsm_lite.config.TrainConfig`'s.
:func:`run_meshes` gives back any run's aligned meshes, split as it was trained.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dsm_lite import checkpoint, config, distributed
from dsm_lite._checks import renamed
from dsm_lite._io import atomic_write
from dsm_lite.datasets import synthetic_faces, train_val_test_split
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import Alignment, align
from dsm_lite.model import NETWORKS, MeshModel, build_network

__all__ = ["train", "prepare_data", "run_meshes", "split_datasets", "feature_store", "Data", "validation_loss",
           "mean_l1", "optimisers", "LearningRate"]


# --------------------------------------------------------------------------------------------
# data


@dataclass
class Data:
    """A prepared data set: aligned meshes per split, the fitted pipeline and representation."""

    faces: np.ndarray
    meshes: dict                 # split name -> (B, n, 3) aligned
    alignment: Alignment
    pipeline: BandPipeline
    representation: object = None
    features: dict = field(default_factory=dict)    # split name -> tuple of float32 tensors
    people: dict = field(default_factory=dict)      # split name -> (B,) which person each mesh shows


def split_datasets(cfg: config.TrainConfig) -> dict:
    """A config's data set, split by person: ``{"train", "val", "test"} -> FaceDataset`` (raw poses,
    with their factors, people and generator), the meshes :func:`prepare_data` aligns."""
    ds = synthetic_faces(n_meshes=cfg.n_meshes, n_vertices=cfg.n_vertices, seed=cfg.data_seed,
                         n_expressions=cfg.n_expressions)
    return dict(zip(("train", "val", "test"),
                    (ds.subset(index) for index in train_val_test_split(ds, cfg.split, seed=cfg.split_seed))))


def prepare_data(cfg: config.TrainConfig, pipeline: BandPipeline | None = None, representation=None, *,
                 features: bool = True, progress: bool = False) -> Data:
    """The data set of a config, split by person, aligned on the training people, with features.

    ``pipeline`` and ``representation`` (from a checkpoint) are used instead of fitting new ones.
    ``features=False`` leaves the network inputs out (``Data.features`` empty): enough to evaluate a
    loaded model, which computes its own inputs, in a fraction of the time.

    With ``cfg.data`` (a folder), the features are the feature store's memory-mapped arrays
    (:func:`dsm_lite.store.open_store`, built on first use, with progress bars if ``progress``), and
    ``Data.meshes`` is filled only when ``features=False`` (evaluation loads the aligned meshes).

    Worker processes: with ``cfg.data`` and ``cfg.workers`` other than 1, building or checking the
    feature store may start workers by ``spawn``, each of which imports the calling script afresh;
    in a script, keep the call under ``if __name__ == "__main__":`` (notebooks and the
    ``dsm-lite`` command need nothing) or set ``workers=1``. :func:`run_meshes` starts none.
    """
    if cfg.data is not None:
        return _folder_data(cfg, pipeline, features, progress)
    parts = split_datasets(cfg)
    P_train, alignment = align(parts["train"].vertices)
    meshes = {"train": P_train}
    for name in ("val", "test"):
        meshes[name] = alignment.align_new(parts[name].vertices)[0] if len(parts[name]) else P_train[:0]
    if pipeline is None:
        pipeline = BandPipeline.fit(P_train, parts["train"].faces, cfg.k, refine=cfg.refine)
    network = NETWORKS[cfg.model]
    if representation is None:
        representation = network.fit_representation(cfg, pipeline, P_train)
    people = {name: part.identity for name, part in parts.items() if part.identity is not None}
    data = Data(parts["train"].faces, meshes, alignment, pipeline, representation, people=people)
    if features:
        data.features = {name: network.inputs(pipeline, representation, P) for name, P in meshes.items()}
    return data


def feature_store(cfg: config.TrainConfig, pipeline: BandPipeline | None = None, progress: bool = False):
    """The :class:`~dsm_lite.store.FeatureStore` of a config's folder data set (built if missing).

    Worker processes: as :func:`prepare_data` says (a script needs an ``if __name__ == "__main__":``
    guard, or ``workers=1``). :func:`run_meshes` starts none.
    """
    from dsm_lite.store import open_store
    return open_store(cfg.store_folder, cfg.data_folder(), cfg.feature_settings, pipeline=pipeline, workers=cfg.workers,
                      chunk=cfg.chunk, progress=progress)


def run_meshes(source, *, data=None, workers: int = 1, progress: bool = False) -> Data:
    """A run's aligned training, validation and test meshes, with their faces and people.

    Parameters
    ----------
    source : str, os.PathLike or MeshModel
        A run folder (its ``best.pt``), a checkpoint file (a run's or a shipped one), or a model
        loaded from one (:func:`dsm_lite.checkpoint.load_model`).
    data : str or os.PathLike, optional
        A folder run's data folder where it is now, if it moved since the run (its feature store,
        unless the run named one elsewhere, is looked for inside it).
    workers : int
        Worker processes that check a folder run's feature store (as ``TrainConfig.workers``): 1,
        the default, starts none, so that a plain script without an ``if __name__ == "__main__":``
        guard may call it; ``dsm-lite evaluate`` passes the run's own.
    progress : bool
        Progress bars while a folder run's feature store is checked (or built again, if it is gone).

    Returns
    -------
    Data
        ``meshes``: {"train", "val", "test"} -> (B, n, 3) float64 aligned meshes, in the model's
        frame; ``people``: split -> (B,) int64, which person each shows; ``faces`` (m, 3);
        ``alignment``, ``pipeline`` and ``representation`` the run's; no ``features``.

    Raises
    ------
    TypeError
        For a ``source`` that is neither a path nor a :class:`~dsm_lite.model.MeshModel`.
    ValueError
        For ``data`` given for a run on the synthetic faces.
    FileNotFoundError, dsm_lite.checkpoint.CheckpointError
        For a path with no readable checkpoint.

    Notes
    -----
    A run on the synthetic faces generates its data set again from its config
    (:func:`prepare_data` with ``features=False``); a run on a folder (``cfg.data``) reads the
    meshes from its feature store, checked with ``workers`` whatever the run used.
    """
    if isinstance(source, MeshModel):
        model = source
    elif isinstance(source, (str, os.PathLike)):
        path = Path(source)
        model = checkpoint.load_model(path / "best.pt" if path.is_dir() else path)
    else:
        raise TypeError(f"source must be a run folder, a checkpoint file or a MeshModel, got {source!r}")
    if data is not None and model.config.get("data") is None:
        raise ValueError(f"data={str(data)!r} is for a run on a folder of meshes; this one trained on the synthetic faces")
    cfg = config.TrainConfig.from_dict({**model.config, "workers": workers,
                                        **({} if data is None else {"data": str(data)})})
    return prepare_data(cfg, model.pipeline, model.representation, features=False, progress=progress)


def _folder_data(cfg, pipeline, features, progress):
    # the features must come from the run's own pipeline; evaluation reads only the aligned meshes
    # (a model exported in float16 rebuilds its eigenbasis, which no longer hashes the same)
    store = feature_store(cfg, pipeline if features else None, progress)
    splits = ("train", "val", "test")
    meshes = {} if features else {name: store.meshes(name) for name in splits}
    return Data(store.pipeline.faces, meshes, store.alignment, store.pipeline,
                features={name: store.features(name) for name in splits} if features else {},
                people={name: store.people(name) for name in splits})




# --------------------------------------------------------------------------------------------
# the loop


def train(cfg: config.TrainConfig, out, *, resume: bool = False, progress: bool = True, log=print):
    """Train a model, checkpointing after every epoch; returns the run's :class:`MeshModel` (best).

    The same call trains on one process or, started by ``torchrun``, on several
    (:mod:`dsm_lite.distributed`): each process takes its share of every batch of
    ``cfg.batch_size`` meshes, DistributedDataParallel averages the gradients, and rank 0 alone
    writes checkpoints, logs and the progress bar.

    Parameters
    ----------
    cfg : TrainConfig
    out : str or os.PathLike
        Run directory. It must not hold a run unless ``resume`` is set, nor files of the names a
        run writes (:data:`~dsm_lite.checkpoint.RUN_FILES`) that no run wrote there.
    resume : bool
        Continue the run in ``out`` from its ``last.pt``: same parameters, optimiser states,
        learning-rate schedule and random stream, so the result equals an uninterrupted run. Only
        the settings in :data:`~dsm_lite.config.RESUME_MAY_CHANGE` may differ from the stored
        config: ``epochs`` (to train longer), ``threads`` and ``device``, which change how the same
        run is computed (and so its rounding: bit-for-bit equality holds only if they stay the
        same), and the feature store's ``features``, ``workers`` and ``chunk``; a folder run's
        ``data`` too, for its folder's new place (the store checks the files and the pipeline).
        With no ``last.pt`` in ``out`` a new run starts. A run with ``noise="stream"`` resumes on
        as many processes as it was started on; one with ``noise="per_mesh"`` on any number.
    progress : bool
        Show a tqdm progress bar with the losses (rank 0).

    Notes
    -----
    ``best.pt`` holds the epoch of the lowest validation *score* (the history's ``score``): each
    band's validation L1 divided by that of predicting the band's training mean
    (:func:`mean_l1`), summed over the bands. The bands' L1s are in different units (aligned
    coordinates, raw DR), so a plain sum would let the larger decide; relative to the mean, each
    counts as much. The bands are selected together, at one epoch: each decoder reads the other
    band's code, so the two halves of one epoch belong together. With ``cfg.patience`` the run
    stops once the score has not improved for that many epochs (``epochs`` is then a cap); under
    the one-cycle schedule the count starts at the end of the warm-up at the earliest.

    While it runs, the training holds ``out`` (:func:`dsm_lite.checkpoint.claim_run`, rank 0): a
    second training into the same folder is refused at once, and the lock goes when this one
    ends, fails or is killed. At the end, ``best.pt`` is written once more with the range of the
    training set's codes under its parameters (``code_range``, :attr:`MeshModel.code_range`).

    Worker processes: as :func:`prepare_data` says (a script needs an ``if __name__ == "__main__":``
    guard, or ``workers=1``).

    Returns
    -------
    MeshModel or None
        The best model; None on ranks other than 0.

    Raises
    ------
    FloatingPointError
        If a loss becomes NaN or infinite (on any rank); the last good checkpoint is kept.
    ValueError
        For an existing run without ``resume``, a config that differs from the run's, a run folder
        that another training holds (naming its process and start time), or one holding files
        that no run wrote (naming them).
    """
    context, device = distributed.start(cfg.device)
    try:
        with contextlib.ExitStack() as held:          # the run folder's lock (rank 0), however the run ends
            if cfg.threads:
                torch.set_num_threads(cfg.threads)
            out = Path(out)
            state, data, static = _shared_setup(cfg, out, resume, context, held, progress and context.main)
            run = _start(cfg, out, data, state, static, context, device, log)
            bar = None
            if progress and context.main:
                from tqdm.auto import tqdm
                bar = tqdm(total=cfg.epochs, initial=run.start, desc=out.name, unit="epoch")
            # patience counts from the later of the best epoch and the end of a one-cycle warm-up: the
            # rate must have begun to fall before a plateau can end the run
            rising = math.ceil(cfg.warmup * cfg.epochs) - 1 if cfg.schedule == "onecycle" else -1
            for epoch in range(run.start, cfg.epochs):
                if cfg.patience and epoch - 1 - max(run.best["epoch"], rising) >= cfg.patience:
                    if context.main:
                        log(f"{out}: stopped at epoch {epoch}: no better validation score for {cfg.patience} "
                            f"epochs since epoch {run.best['epoch']}")
                    break
                started = time.perf_counter()
                sums, count = _train_epoch(run, epoch)
                row = _end_epoch(run, epoch, sums, count, started)
                _save(run, epoch)
                if bar is not None:
                    bar.update()
                    bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k.startswith(("train_l1", "val_l1"))})
            if bar is not None:
                bar.close()
            if context.main:
                _write_best(run, code_range=_code_range(run))
            # every file is written before any rank returns: a rank that left early would take down
            # the process group while rank 0 still works
            distributed.barrier(context)
            if not context.main:
                return None
            checkpoint.plot_history(out)
            return checkpoint.load_model(out / "best.pt")
    finally:
        distributed.stop(context)


@dataclass
class _Run:
    """A run on this process: its settings and data, the network and its optimisers, and its state."""

    cfg: config.TrainConfig
    out: Path
    data: "Data"
    context: distributed.Context
    device: torch.device
    net: torch.nn.Module
    model: torch.nn.Module                 # ``net``, wrapped in DistributedDataParallel under several processes
    opts: dict
    scheds: dict
    static: dict | None                    # what every checkpoint holds (rank 0)
    reference: dict = field(default_factory=dict)   # each band's L1 of the training mean (selection's units)
    lr: float = 0.0                                  # the learning rate of the epoch's first step
    history: list = field(default_factory=list)
    best: dict = field(default_factory=lambda: {"epoch": -1, "val": math.inf, "net": None})
    start: int = 0


def _start(cfg, out, data, state, static, context, device, log) -> _Run:
    """The network, its optimisers and, when resuming, their stored states; ``config.json`` written."""
    net = build_network(cfg, data.pipeline, data.representation).to(device)
    _seed_streams(cfg, context)
    opts, scheds = optimisers(cfg, net, math.ceil(len(data.features["train"][0]) / cfg.batch_size))
    run = _Run(cfg, out, data, context, device, net, net, opts, scheds, static,
               reference=mean_l1(net, data.features["train"], data.features["val"]))
    if state is not None:
        if any("lr_lambdas" not in state["schedulers"][name] for name in opts):
            raise ValueError(f"cannot resume {out}: it was trained by an older dsm_lite, whose schedule stepped once an "
                             "epoch and whose model selection summed raw L1s; its best.pt loads, but a new run is needed "
                             "to train on")
        net.load_state_dict(state["net"])
        for name in opts:
            opts[name].load_state_dict(state["optimisers"][name])
            scheds[name].load_state_dict(state["schedulers"][name])
        run.history, run.best, run.start = state["history"], state["best"], state["epoch"] + 1
        _restore_rngs(cfg, state, context, device, out)
        if context.main:
            log(f"resuming {out} at epoch {run.start}")
    run.model = _wrap(net, context, device)
    if context.main:
        text = json.dumps(cfg.to_dict(), indent=2) + "\n"
        atomic_write(out / "config.json", lambda f: f.write(text.encode()))
        if state is not None:
            _write_best(run)
    return run


def _step(run: _Run, batch_index, epoch: int):
    """One optimiser step on a batch: ({loss part: its sum over this rank's meshes}, on the device),
    and the number of this rank's meshes. No checks, no host synchronisation."""
    context, device = run.context, run.device
    idx, weight = distributed.shard(batch_index, context), 1.0
    if context.active:
        # the ranks' mean losses, weighted by their shares of the batch, average (as DDP averages
        # gradients) to the batch's mean loss; a rank left without a mesh runs one with weight 0,
        # since every rank must join every gradient reduction
        weight = len(idx) * context.world / len(batch_index)
        idx = idx if len(idx) else batch_index[:1]
    batch = tuple(f[idx].to(device) for f in run.data.features["train"])
    noise = _mesh_noise(run.net.noise_shapes(), idx, run.cfg.seed, epoch, device) if run.cfg.noise == "per_mesh" else None
    parts = run.net.losses(batch, run.model(*batch, noise=noise))
    total = sum(parts[name] for name in run.opts)
    for opt in run.opts.values():
        opt.zero_grad(set_to_none=True)
    (total * weight).backward()               # each band's loss reaches only its own parameters
    for opt in run.opts.values():
        opt.step()
    for sched in run.scheds.values():
        sched.step()
    n_mine = len(idx) if weight > 0 else 0
    return {key: value.detach().double() * n_mine for key, value in parts.items()}, n_mine


def _train_epoch(run: _Run, epoch: int):
    """Every batch of an epoch: the loss parts summed over this rank's meshes (device tensors), and their number."""
    run.net.train()
    run.lr = next(iter(run.opts.values())).param_groups[0]["lr"]
    sums, count = {}, 0
    for batch_index in _batches(len(run.data.features["train"][0]), run.cfg.batch_size, run.cfg.seed, epoch):
        parts, n = _step(run, batch_index, epoch)
        sums = {key: sums.get(key, 0.0) + value for key, value in parts.items()}
        count += n
    return sums, count


def _end_epoch(run: _Run, epoch: int, sums: dict, count: int, started: float) -> dict:
    """The epoch's history row: training losses read once and reduced over the ranks, checked, the
    validation losses, the next epoch's learning rate; the best parameters kept."""
    context, last = run.context, run.out / "last.pt"
    keys = list(sums)
    local = torch.stack([sums[k] for k in keys]).cpu().tolist()          # the epoch's one read of the losses
    bad = distributed.ranks_where(not all(math.isfinite(v) for v in local), context)
    if bad:
        mine = {k: round(v / max(count, 1), 6) for k, v in zip(keys, local)}
        where = f" on rank(s) {bad}" if context.active else ""
        value = sum(mine[k] for k in run.opts) if context.rank in bad else "non-finite"
        raise FloatingPointError(f"the epoch's mean loss became {value}{where} at epoch {epoch} ({mine}); stopped, keeping the last good "
                                 f"checkpoint {last} (epoch {epoch - 1}). Try a lower lr.")
    *totals, count = distributed.all_sum(local + [count], context)
    row = {"epoch": epoch, "lr": run.lr}                 # the rate of the epoch's first step
    row.update({f"train_{k}": v / count for k, v in zip(keys, totals)})
    val = validation_loss(run.net, run.data.features["val"], run.device, context=context)
    if not all(math.isfinite(v) for v in val.values()):
        raise FloatingPointError(f"validation loss became {val} at epoch {epoch}; stopped, keeping the last "
                                 f"good checkpoint {last} (epoch {epoch - 1}). Try a lower lr.")
    row.update({f"val_{k}": v for k, v in val.items()})
    row["seconds"] = round(time.perf_counter() - started, 3)
    run.history.append(row)
    # model selection: each band's validation L1 relative to that of the training mean, summed over
    # the bands (training L1 when there is no validation split)
    l1 = val or {k: row[f"train_{k}"] for k in run.net.l1_names}
    score = row["score"] = sum(l1[k] / run.reference[k] for k in run.net.l1_names)
    if score < run.best["val"]:
        params = {k: v.detach().cpu().clone() for k, v in run.net.state_dict().items()} if context.main else None
        run.best = {"epoch": epoch, "val": score, "net": params}
    return row


def _save(run: _Run, epoch: int):
    """Rank 0 writes ``best.pt`` and ``history.csv``, then ``last.pt`` with every rank's random stream.

    In that order: a kill between the writes leaves ``last.pt`` one epoch behind, and resuming
    redoes that epoch and rewrites all three.
    """
    rngs = distributed.gather(_rng_states(run.device), run.context)
    if not run.context.main:
        return
    _write_best(run)
    checkpoint.save_checkpoint(run.out / "last.pt", dict(
        run.static, epoch=epoch, history=run.history, best=run.best,
        net={k: v.detach().cpu() for k, v in run.net.state_dict().items()},
        optimisers={k: o.state_dict() for k, o in run.opts.items()},
        schedulers={k: s.state_dict() for k, s in run.scheds.items()},
        rng=rngs[0]["cpu"], cuda_rng=rngs[0]["cuda"], rank_rngs=rngs))


def _write_best(run: _Run, code_range=None):
    state = dict(run.static, epoch=run.best["epoch"], history=run.history, best=run.best, net=run.best["net"])
    if code_range is not None:
        state["code_range"] = code_range
    checkpoint.save_checkpoint(run.out / "best.pt", state)
    checkpoint.save_history(run.out, run.history)


@torch.no_grad()
def _code_range(run: _Run, batch_size=64) -> dict:
    """The element-wise range of the codes' means over the training set, under the best epoch's
    parameters: ``{"low" | "high": {"min", "max"}}``, float32 tensors shaped like one code
    (n_latent, c), read in batches (the features may be memory-mapped)."""
    run.net.load_state_dict(run.best["net"])         # training is over: the network may take the kept parameters
    run.net.eval()
    features = run.data.features["train"]
    low = high = None
    for chunk in _chunks(len(features[0]), batch_size):
        codes = run.net.codes(*(f[chunk].to(run.device) for f in features))
        lows, highs = [z.amin(0) for z in codes], [z.amax(0) for z in codes]
        low = lows if low is None else [torch.minimum(a, b) for a, b in zip(low, lows)]
        high = highs if high is None else [torch.maximum(a, b) for a, b in zip(high, highs)]
    return {band: {"min": a.cpu(), "max": b.cpu()} for band, a, b in zip(("low", "high"), low, high)}


def _setup(cfg, out, resume, held, progress=False):
    """The stored state (when resuming) and the prepared data: rank 0's part of the set-up, which
    first claims ``out`` for the run (:func:`dsm_lite.checkpoint.claim_run`, held by ``held``)."""
    held.enter_context(checkpoint.claim_run(out))
    last = out / "last.pt"
    if not last.is_file():
        return None, prepare_data(cfg, progress=progress)
    if not resume:
        raise ValueError(f"{out} already holds a run; pass resume=True (--resume) to continue it")
    state = checkpoint.load_checkpoint(last)
    mine, theirs = cfg.to_dict(), config.TrainConfig.from_dict(state["config"]).to_dict()
    # a folder run may resume from its folder's new place: the store checks the files and the pipeline
    movable = ("data",) if mine["data"] is not None and theirs["data"] is not None else ()
    diff = {k: (theirs.get(k), mine[k]) for k in mine
            if k not in config.RESUME_MAY_CHANGE + movable and mine.get(k) != theirs.get(k)}
    if diff:
        raise ValueError(f"cannot resume {out}: settings differ from the run's (stored, given): {diff}")
    if theirs["schedule"] == "onecycle" and theirs["epochs"] != mine["epochs"]:
        raise ValueError(f"cannot resume {out} with epochs={mine['epochs']}: its one-cycle schedule spans the run's "
                         f"{theirs['epochs']} epochs (a longer run needs a new one)")
    return state, prepare_data(cfg, *checkpoint.fitted_parts(state, cfg.refine), progress=progress)


def _shared_setup(cfg, out, resume, context, held, progress=False):
    """(state, data, static) on every rank: rank 0 prepares them and sends the others the pipeline,
    the representation and the training and validation features (no meshes); ``static``, what
    every checkpoint holds (:func:`dsm_lite.checkpoint.run_state`), is rank 0's alone. ``held``, an
    ExitStack, keeps rank 0's claim on ``out`` until the run ends."""
    if not context.active:
        state, data = _setup(cfg, out, resume, held, progress)
        return state, data, checkpoint.run_state(cfg, data.pipeline, data.representation, data.alignment)
    payload, failure = None, None
    if context.main:
        try:
            state, data = _setup(cfg, out, resume, held, progress)
            static = checkpoint.run_state(cfg, data.pipeline, data.representation, data.alignment)
            payload = {"state": state, "pipeline": static["pipeline"], "representation": static["representation"],
                       "features": {name: data.features[name] for name in ("train", "val")}}
        except Exception as err:      # every rank must hear of it, or the others wait for ever
            failure = err
            payload = {"error": f"{type(err).__name__}: {err}"}
    payload = distributed.broadcast(payload, context)
    if failure is not None:
        raise failure
    if "error" in payload:
        raise RuntimeError(f"rank 0 could not set up the run: {payload['error']}")
    if context.main:
        return state, data, static
    pipeline, rep = checkpoint.fitted_parts(payload, cfg.refine)
    return payload["state"], Data(pipeline.faces, {}, None, pipeline, rep, features=payload["features"]), None


def _mesh_key(seed, epoch, mesh):
    return ((seed * 1_000_003 + epoch) * 1_000_003 + mesh) % (2 ** 63)


def _mesh_noise(shapes, index, seed, epoch, device):
    """The random draws of a batch under ``noise="per_mesh"``: every mesh's from its own generator,
    seeded by (seed, epoch, mesh), so they do not depend on the batch, the rank or the device.

    ``shapes`` is the network's :meth:`noise_shapes`; keys ``eps_*`` are standard normal, the rest
    uniform on [0, 1). Returns {key: (b, ...) tensor} for the meshes ``index`` (b,).
    """
    draws = {key: [] for key in shapes}
    for mesh in index.tolist():
        g = torch.Generator().manual_seed(_mesh_key(seed, epoch, mesh))
        for key, shape in shapes.items():
            draws[key].append(torch.randn(shape, generator=g) if key.startswith("eps") else torch.rand(shape, generator=g))
    return {key: torch.stack(values).to(device) for key, values in draws.items()}


def _seed_streams(cfg, context):
    """Seed torch's stream (the sampling and dropout of ``noise="stream"``): rank 0 with ``cfg.seed``
    (a single process is unchanged), other ranks with streams of their own."""
    torch.manual_seed(cfg.seed if context.main else cfg.seed + 7_919 * context.rank)


def _rng_states(device):
    return {"cpu": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else []}


def _restore_rngs(cfg, state, context, device, out):
    ranks = state.get("rank_rngs") or [{"cpu": state["rng"], "cuda": state.get("cuda_rng") or []}]
    if len(ranks) == context.world:
        mine = ranks[context.rank]
    elif cfg.noise == "per_mesh":             # the stream draws nothing here: the seeds are enough
        _seed_streams(cfg, context)
        return
    else:
        raise ValueError(f"cannot resume {out} on {context.world} process(es): it was trained on {len(ranks)} "
                         "with noise='stream', whose random draws belong to each process; resume it on "
                         f"{len(ranks)}, or train with noise='per_mesh', which any number of processes reproduces")
    torch.set_rng_state(mine["cpu"])
    if device.type == "cuda" and mine["cuda"]:
        torch.cuda.set_rng_state_all(mine["cuda"])


def _wrap(net, context, device):
    """The network as the loop calls it: DistributedDataParallel around it under several processes.

    DSM's two band networks sit in one module whose forward runs both, so one wrapper averages the
    gradients of both; each band keeps its own optimiser over its own (disjoint) parameters. The
    buffers (scales, hierarchy) are constants: synchronised once, at the start, not every step.
    """
    if not context.active:
        return net
    from torch.nn.parallel import DistributedDataParallel
    return DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None,
                                   forward_sync_buffers=False)


@dataclass
class LearningRate:
    r"""The learning rate's factor (times ``cfg.lr``) at each optimiser step of a run: a picklable
    callable for :class:`torch.optim.lr_scheduler.LambdaLR`, stepped once per step.

    ``"exponential"``: :math:`(1 - d)^{\lfloor s / S \rfloor}` at step :math:`s` with :math:`S` steps an
    epoch (the rate of an epoch is constant). ``"onecycle"`` over :math:`T` = epochs x :math:`S` steps: a
    linear rise from 1/25 to 1 over the first ``warmup`` share, then a half cosine down to 10⁻⁴ at the
    last step.
    """

    schedule: str
    steps_per_epoch: int
    epochs: int
    lr_decay: float = 0.0
    warmup: float = 0.3

    START, END = 1 / 25, 1e-4

    def __call__(self, step: int) -> float:
        if self.schedule == "exponential":
            return (1.0 - self.lr_decay) ** (step // self.steps_per_epoch)
        total = self.epochs * self.steps_per_epoch
        rise = max(1, round(self.warmup * total))
        if step < rise:
            return self.START + (1.0 - self.START) * step / rise
        t = min(1.0, (step - rise) / max(1, total - 1 - rise))
        return self.END + (1.0 - self.END) * 0.5 * (1.0 + math.cos(math.pi * t))


def optimisers(cfg: config.TrainConfig, net, steps_per_epoch: int):
    """Adam for each band of ``net`` (``net.bands()``) and its learning-rate schedule
    (:class:`LearningRate`, a LambdaLR stepped after every optimiser step): two dicts by band name."""
    factor = LearningRate(cfg.schedule, steps_per_epoch, cfg.epochs, cfg.lr_decay, cfg.warmup)
    opts = {name: torch.optim.Adam(part.parameters(), lr=cfg.lr, betas=cfg.betas)
            for name, part in net.bands().items()}
    scheds = {name: torch.optim.lr_scheduler.LambdaLR(opt, factor) for name, opt in opts.items()}
    return opts, scheds


def _batches(n, batch_size, seed, epoch):
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    order = torch.randperm(n, generator=g)
    return [order[i:i + batch_size] for i in range(0, n, batch_size)]


def mean_l1(net, train, val, batch_size=64) -> dict:
    """Each band's L1 of predicting the training mean, ``{name: value}`` for ``net.l1_names``: the
    mean of ``|s (F - mean(F_train))|`` over the validation features (the training ones when there
    are none), with ``s`` the band's de-normalisation scale. Model selection divides by it, so that
    bands in different units weigh the same."""
    rows = val if len(val[0]) else train
    out = {}
    for name, T, F, scale in zip(net.l1_names, train, rows, net.l1_scales()):
        scale = scale.cpu().double()
        mean = sum(T[chunk].double().sum(0) for chunk in _chunks(len(T), batch_size)) / len(T)
        total = sum(float(((F[chunk].double() - mean).abs() * scale).sum()) for chunk in _chunks(len(F), batch_size))
        out[name] = total / (len(F) * mean.numel())
    return out


def _chunks(n, size):
    """Index tensors of consecutive rows [0, n), ``size`` at a time (feature arrays may be memory-mapped)."""
    return [torch.arange(i, min(i + size, n)) for i in range(0, n, size)]


@torch.no_grad()
def validation_loss(net, features, device, batch_size=64, context=None) -> dict:
    """Mean per-band L1 (de-normalised feature units) of a split through the codes' means:
    ``{name: value}`` for the network's ``l1_names``.

    Under several processes (``context``) each rank scores its share of the meshes
    (:func:`dsm_lite.distributed.shard`) and the sums are added up across ranks. The sums stay on
    the device until the end. Returns {} for an empty split.
    """
    context = context or distributed.Context()
    net.eval()
    n = features[0].shape[0]
    mine = distributed.shard(torch.arange(n), context)
    keys = net.l1_names                                          # every rank, in one order
    totals = torch.zeros(len(keys), dtype=torch.float64, device=device)
    for i in range(0, len(mine), batch_size):
        batch = tuple(f[mine[i:i + batch_size]].to(device) for f in features)
        parts = net.losses(batch, net(*batch))
        totals += torch.stack([parts[k].double() for k in keys]) * batch[0].shape[0]
    if n == 0:
        return {}
    return dict(zip(keys, (v / n for v in distributed.all_sum(totals.cpu().tolist(), context))))


__getattr__ = renamed(__name__, {
    "TrainConfig": "dsm_lite.config.TrainConfig", "RESUME_MAY_CHANGE": "dsm_lite.config.RESUME_MAY_CHANGE",
    "load_model": "dsm_lite.checkpoint.load_model", "export_model": "dsm_lite.checkpoint.export_model",
    "read_checkpoint": "dsm_lite.checkpoint.load_checkpoint", "save_checkpoint": "dsm_lite.checkpoint.save_checkpoint",
    "CheckpointError": "dsm_lite.checkpoint.CheckpointError", "read_history": "dsm_lite.checkpoint.load_history",
    "ship": "dsm_lite.pretrained.ship", "unseen_faces": "dsm_lite.pretrained.unseen_dataset",
    "unseen_meshes": "dsm_lite.pretrained.unseen_meshes", "UNSEEN_SEED": "dsm_lite.pretrained.UNSEEN_SEED",
    "build_net": "dsm_lite.model.build_network(cfg, pipeline, representation)",
    "evaluate": "dsm_lite.evaluation.evaluate_model(model, meshes, faces, people)",
    "plot_history": "dsm_lite.checkpoint.plot_history", "NOISE": "dsm_lite.config.NOISE",
    "MODELS": "dsm_lite.model.NETWORKS", "BASELINE_REPRESENTATIONS": "dsm_lite.features.REPRESENTATIONS",
    "CHECKPOINT_FORMAT": "dsm_lite.checkpoint.CHECKPOINT_FORMAT", "CHECKPOINT_VERSION": "dsm_lite.checkpoint.CHECKPOINT_VERSION",
})
