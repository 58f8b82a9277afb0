"""Training: one configuration dataclass, a resumable loop, atomic checkpoints, evaluation.

A run directory holds ``last.pt`` (everything needed to continue: parameters, optimiser and
schedule state, the random stream, the loss history), ``best.pt`` (the model with the lowest
validation loss), ``history.csv``, ``losses.png`` and ``config.json``. Checkpoints are read with
``torch.load(..., weights_only=True)``: they hold tensors, numbers and strings only, so loading one
can never run code.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dsm_lite import distributed
from dsm_lite._checks import check_int
from dsm_lite._io import atomic_write
from dsm_lite.datasets import synthetic_faces, train_val_test_split
from dsm_lite.dr import DEFAULT_REFINE
from dsm_lite.features import BandPipeline, make_representation
from dsm_lite.mesh import Alignment, align
from dsm_lite.metrics import dame, l1_error
from dsm_lite.model import DSMNet, MeshModel, WholeMeshNet, network_inputs
from dsm_lite.nn import PAPER_BASIS, PAPER_CHANNELS, VcConv, build_hierarchy, connectivity_hash

__all__ = ["TrainConfig", "train", "load_model", "export_model", "ship", "unseen_faces", "unseen_meshes", "evaluate", "prepare_data", "split_datasets",
           "CheckpointError"]

CHECKPOINT_FORMAT = "dsm_lite.checkpoint"
CHECKPOINT_VERSION = 1
MODELS = ("dsm", "baseline")
NOISE = ("stream", "per_mesh")
#: Settings a resumed run may change: how long it trains, where and on how many threads, and where
#: the feature store lies and how it is built (which does not change its contents).
RESUME_MAY_CHANGE = ("epochs", "threads", "device", "features", "workers", "chunk")
BASELINE_REPRESENTATIONS = ("euclidean", "standardised_euclidean", "dr", "normalised_dr")


class CheckpointError(ValueError):
    """A checkpoint file that is missing, corrupt, truncated, or for other data."""


@dataclass
class TrainConfig:
    """Every setting of a training run; saved in each checkpoint.

    Attributes
    ----------
    model : {"dsm", "baseline"}
        The two-band DSM network or the whole-mesh baseline VGAE.
    gamma : float
        DSM's conditioning factor in [0, 1] (ignored by the baseline).
    representation : {"euclidean", "standardised_euclidean", "dr", "normalised_dr"}
        The baseline's whole-mesh features (ignored by DSM, which uses standardised coordinates for
        the low band and normalised DR for the high band).
    n_meshes, n_expressions, n_vertices, data_seed : int
        The data set: ``synthetic_faces(n_meshes, n_vertices, data_seed, n_expressions)``.
    data : str or None
        A folder of OBJ/PLY/OFF meshes to train on instead (DSM only): its files that match
        ``pattern`` are aligned and encoded once into a feature store (:mod:`dsm_lite.store`),
        and training reads batches from disk. Files in subfolders are grouped into people by
        their first folder (:func:`dsm_lite.store.people_of`) for the split.
    pattern : str
        Glob pattern of the data's files, relative to ``data``.
    features : str or None
        The feature store's folder (``<data>/.dsm_lite_features`` if None): reused by later runs
        with the same files and settings, refused if they differ.
    workers, chunk : int
        Processes (0: one per core, at most 8) and meshes per step while building the store.
    split_seed : int
    split : (float, float, float)
        Shares of the people in training, validation and test (``train_val_test_split``).
    k : int or None
        Eigenvectors in the low band (``default_k``: 4 % of n, if None).
    refine : int
        DR refinement steps when decoding meshes for evaluation.
    epochs, batch_size : int
    lr, lr_decay : float
        Adam's learning rate, multiplied by ``1 - lr_decay`` after every epoch (paper: 1e-4, 1 %).
    betas : (float, float)
    channels : tuple of int
        Encoder output channels, the last the latent channels per band.
    n_basis, stride, radius, n_levels, n_latent : int
        The network and its hierarchy (:func:`dsm_lite.nn.build_hierarchy`; the shipped models use
        ``n_latent = 8``, the paper's latent vertex count).
    seed : int
        Seeds the weights, the shuffling and the sampling.
    noise : {"stream", "per_mesh"}
        Where the training step's random draws (the codes' samples, the conditioning dropout) come
        from. "stream": torch's random stream, seeded by ``seed`` (each further process of a
        distributed run has a stream of its own); what the shipped models used. "per_mesh": each
        mesh's draws from a generator seeded by (seed, epoch, mesh), so that a run gives the same
        result on any number of processes.
    device : {"auto", "cpu", "cuda"}
    threads : int
        torch intra-op threads on the CPU (0: torch's default).
    """

    model: str = "dsm"
    gamma: float = 1.0
    representation: str = "standardised_euclidean"
    n_meshes: int = 200
    n_expressions: int = 5
    n_vertices: int = 3500
    data_seed: int = 0
    data: str | None = None
    pattern: str = "**/*"
    features: str | None = None
    workers: int = 0
    chunk: int = 64
    split_seed: int = 0
    split: tuple = (0.85, 0.05, 0.10)
    k: int | None = None
    refine: int = DEFAULT_REFINE
    epochs: int = 100
    batch_size: int = 16
    lr: float = 1e-4
    lr_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    channels: tuple = PAPER_CHANNELS
    n_basis: int = PAPER_BASIS
    stride: int = 2
    radius: int = 2
    n_levels: int = 4
    n_latent: int = 8
    seed: int = 0
    noise: str = "stream"
    device: str = "auto"
    threads: int = 0

    def __post_init__(self):
        for name, low in (("n_meshes", 1), ("n_expressions", 1), ("n_vertices", 1), ("data_seed", 0),
                          ("split_seed", 0), ("refine", 0), ("epochs", 1), ("batch_size", 1), ("n_basis", 1),
                          ("stride", 1), ("radius", 1), ("n_levels", 1), ("n_latent", 1), ("seed", 0),
                          ("threads", 0), ("workers", 0), ("chunk", 1)):
            check_int(getattr(self, name), name, low)
        if self.k is not None:
            check_int(self.k, "k", 1)
        for name in ("gamma", "lr", "lr_decay"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("data", "features"):            # paths are stored as strings (JSON, checkpoints)
            if isinstance(getattr(self, name), os.PathLike):
                setattr(self, name, os.fspath(getattr(self, name)))
        self.betas = tuple(float(b) for b in self.betas)
        self.split = tuple(float(f) for f in self.split)
        self.channels = tuple(check_int(c, "channels", 1) for c in self.channels)
        checks = [
            (self.model in MODELS, f"model must be one of {MODELS}, got {self.model!r}"),
            (0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma!r}"),
            (self.representation in BASELINE_REPRESENTATIONS,
             f"representation must be one of {BASELINE_REPRESENTATIONS}, got {self.representation!r}"),
            (self.lr > 0, f"lr must be positive, got {self.lr!r}"),
            (0.0 <= self.lr_decay < 1.0, f"lr_decay must be in [0, 1), got {self.lr_decay!r}"),
            (len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
             f"betas must be two numbers in [0, 1), got {self.betas!r}"),
            (len(self.split) == 3 and min(self.split) >= 0 and abs(sum(self.split) - 1) < 1e-9,
             f"split must be three non-negative shares summing to 1, got {self.split!r}"),
            (len(self.channels) == self.n_levels + 1,
             f"channels must be {self.n_levels + 1} positive integers (n_levels + 1), got {self.channels!r}"),
            (self.noise in NOISE, f"noise must be one of {NOISE}, got {self.noise!r}"),
            (self.data is None or isinstance(self.data, str), f"data must be a folder's path or None, got {self.data!r}"),
            (self.features is None or isinstance(self.features, str),
             f"features must be a folder's path or None, got {self.features!r}"),
            (isinstance(self.pattern, str) and self.pattern, f"pattern must be a glob pattern, got {self.pattern!r}"),
            (self.data is None or self.model == "dsm",
             f"a folder data set (data={self.data!r}) trains DSM only: its feature store holds DSM's two bands"),
            (self.device in ("auto", "cpu", "cuda"), f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self):
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig settings {unknown}")
        return cls(**d)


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


def split_datasets(cfg: TrainConfig) -> dict:
    """A config's data set, split by person: ``{"train", "val", "test"} -> FaceDataset`` (raw poses,
    with their factors, people and generator), the meshes :func:`prepare_data` aligns."""
    ds = synthetic_faces(n_meshes=cfg.n_meshes, n_vertices=cfg.n_vertices, seed=cfg.data_seed,
                         n_expressions=cfg.n_expressions)
    return dict(zip(("train", "val", "test"),
                    (ds.subset(index) for index in train_val_test_split(ds, cfg.split, seed=cfg.split_seed))))


def prepare_data(cfg: TrainConfig, pipeline: BandPipeline | None = None, representation=None, *,
                 features: bool = True, progress: bool = False) -> Data:
    """The data set of a config, split by person, aligned on the training people, with features.

    ``pipeline`` and ``representation`` (from a checkpoint) are used instead of fitting new ones.
    ``features=False`` leaves the network inputs out (``Data.features`` empty): enough to evaluate a
    loaded model, which computes its own inputs, in a fraction of the time.

    With ``cfg.data`` (a folder), the features are the feature store's memory-mapped arrays
    (:func:`dsm_lite.store.open_store`, built on first use, with progress bars if ``progress``), and
    ``Data.meshes`` is filled only when ``features=False`` (evaluation loads the aligned meshes).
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
    if cfg.model == "baseline" and representation is None:
        representation = make_representation(cfg.representation, dr=pipeline.dr, refine=cfg.refine,
                                              weights=pipeline.basis.mass).fit(P_train)
    people = {name: part.identity for name, part in parts.items() if part.identity is not None}
    data = Data(parts["train"].faces, meshes, alignment, pipeline, representation, people=people)
    if features:
        data.features = {name: network_inputs(cfg.model, pipeline, representation, P) for name, P in meshes.items()}
    return data


def feature_store(cfg: TrainConfig, pipeline: BandPipeline | None = None, progress: bool = False):
    """The :class:`~dsm_lite.store.FeatureStore` of a config's folder data set (built if missing)."""
    from dsm_lite.store import open_store
    store = cfg.features or str(Path(cfg.data) / ".dsm_lite_features")
    return open_store(store, cfg.data, pattern=cfg.pattern, k=cfg.k, refine=cfg.refine, split=cfg.split,
                      split_seed=cfg.split_seed, pipeline=pipeline, workers=cfg.workers, chunk=cfg.chunk,
                      progress=progress)


def _folder_data(cfg, pipeline, features, progress):
    # the features must come from the run's own pipeline; evaluation reads only the aligned meshes
    # (a model exported in float16 rebuilds its eigenbasis, which no longer hashes the same)
    store = feature_store(cfg, pipeline if features else None, progress)
    splits = ("train", "val", "test")
    meshes = {} if features else {name: store.meshes(name) for name in splits}
    return Data(store.pipeline.faces, meshes, store.alignment, store.pipeline,
                features={name: store.features(name) for name in splits} if features else {},
                people={name: store.people(name) for name in splits})


def _scales(cfg, pipeline, rep):
    """De-normalisation scales of the network's inputs, for its losses."""
    if cfg.model == "dsm":
        return pipeline.low_rep.scale, pipeline.high_rep.half_range
    for attr in ("scale", "half_range"):
        if getattr(rep, attr, None) is not None:
            return (getattr(rep, attr),)
    return (np.ones(rep.n_channels),)


def build_net(cfg: TrainConfig, pipeline: BandPipeline, representation=None):
    """The untrained network of a config, on the hierarchy of the pipeline's template."""
    scales = _scales(cfg, pipeline, representation)
    faces = pipeline.faces
    with torch.random.fork_rng(devices=[]):      # the weights from cfg.seed, the caller's stream untouched
        torch.manual_seed(cfg.seed)
        return _net(cfg, faces, pipeline, scales)


def _net(cfg, faces, pipeline, scales):
    hierarchy = build_hierarchy(faces, pipeline.n_vertices, cfg.n_levels, stride=cfg.stride,
                                radius=cfg.radius, n_latent=cfg.n_latent)
    if cfg.model == "dsm":
        return DSMNet(hierarchy, *scales, gamma=cfg.gamma, channels=cfg.channels, n_basis=cfg.n_basis)
    in_channels = 9 if cfg.representation in ("dr", "normalised_dr") else 3
    return WholeMeshNet(hierarchy, scales[0], in_channels, cfg.channels, cfg.n_basis)


# --------------------------------------------------------------------------------------------
# checkpoints


def _pipeline_bytes(pipeline):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pipeline.npz"
        pipeline.save(path)
        return torch.frombuffer(bytearray(path.read_bytes()), dtype=torch.uint8)


def _pipeline_from_bytes(blob):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pipeline.npz"
        path.write_bytes(blob.numpy().tobytes())
        return BandPipeline.load(path)


def _compact_pipeline(pipeline):
    """A pipeline without its eigenvectors (rebuilt on load from the mean): for shipped files."""
    arrays = {"mean": pipeline.mean, "faces": pipeline.faces, "eigenvalues": pipeline.basis.eigenvalues,
              "refine": pipeline.refine, "normal_weight": pipeline.dr.normal_weight}
    state = {k: (torch.from_numpy(np.asarray(v)) if isinstance(v, np.ndarray) else v) for k, v in arrays.items()}
    state["low"] = _representation_state(pipeline.low_rep)
    state["high"] = _representation_state(pipeline.high_rep)
    return state


def _pipeline_from_compact(state, path):
    from dsm_lite.dr import DeformationRepresentation
    from dsm_lite.spectral import SpectralBasis
    mean, faces = state["mean"].numpy(), state["faces"].numpy()
    lam = state["eigenvalues"].numpy()
    basis = SpectralBasis.from_mesh(mean, faces, lam.size)
    if not np.allclose(basis.eigenvalues, lam, rtol=1e-7, atol=1e-9):
        worst = int(np.argmax(np.abs(basis.eigenvalues - lam)))
        raise CheckpointError(f"{path}: the eigenbasis rebuilt from the stored mean differs from the stored "
                              f"one (eigenvalue {worst}: {basis.eigenvalues[worst]:.9g} vs {lam[worst]:.9g})")
    dr = DeformationRepresentation(mean, faces, normal_weight=float(state["normal_weight"]))
    refine = int(state["refine"])
    low = _representation_from_state(state["low"], None, refine, dr=dr, weights=basis.mass)
    high = _representation_from_state(state["high"], None, refine, dr=dr, weights=basis.mass)
    return BandPipeline(mean, faces, basis, dr, low, high, refine)


def _compact_parameters(net, params):
    """float16 parameters with the padded (always zero) coefficient slots left out."""
    masks = {f"{name}.coefficients": m.mask.bool().expand_as(m.coefficients)
             for name, m in net.named_modules() if isinstance(m, VcConv)}
    return {k: (v[masks[k]] if k in masks else v).half() if v.is_floating_point() else v
            for k, v in params.items()}


def _expand_parameters(net, params):
    out = {}
    for name, m in net.named_modules():
        if isinstance(m, VcConv):
            key = f"{name}.coefficients"
            full = torch.zeros_like(m.coefficients)
            full[m.mask.bool().expand_as(full)] = params[key].float()
            out[key] = full
    return {k: out.get(k, v.float() if v.is_floating_point() else v) for k, v in params.items()}


def _representation_state(rep):
    if rep is None:
        return None
    return {"name": rep.name, "state": {k: (torch.from_numpy(np.asarray(v)) if not isinstance(v, str) else v)
                                        for k, v in rep.state_dict().items()}}


def _representation_from_state(state, pipeline, refine, dr=None, weights=None):
    if state is None:
        return None
    dr = pipeline.dr if dr is None else dr
    weights = pipeline.basis.mass if weights is None else weights
    rep = make_representation(state["name"], dr=dr, refine=refine, weights=weights)
    return rep.load_state_dict({k: (v.numpy() if torch.is_tensor(v) else v) for k, v in state["state"].items()})


def save_checkpoint(path, state: dict) -> Path:
    """Write a checkpoint dict atomically (temporary file, then rename)."""
    def write(f):
        buffer = io.BytesIO()
        torch.save(state, buffer)
        f.write(buffer.getvalue())
    return atomic_write(path, write)


def read_checkpoint(path) -> dict:
    """A checkpoint's dict, read without unpickling code; :class:`CheckpointError` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:   # torch raises several types for truncated or foreign files
        raise CheckpointError(f"could not read {path} as a dsm_lite checkpoint (corrupt or truncated?): "
                              f"{type(err).__name__}: {err}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a dsm_lite checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')}, this dsm_lite reads "
                              f"version {CHECKPOINT_VERSION}")
    return state


def load_model(path, faces=None, which: str = "best") -> MeshModel:
    """A :class:`~dsm_lite.model.MeshModel` from a checkpoint file.

    Parameters
    ----------
    path : str or os.PathLike
        A ``best.pt``/``last.pt`` of a run, or a shipped model file.
    faces : (m, 3) int array, optional
        The connectivity of the data it will see; must equal the checkpoint's.
    which : {"best", "last"}
        For a run's checkpoint: the best-validation parameters or the latest.

    Raises
    ------
    FileNotFoundError, CheckpointError
        For a missing, corrupt or truncated file, or a connectivity other than ``faces``.
    """
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    state = read_checkpoint(path)
    missing = [k for k in ("config", "faces_hash", "alignment", "representation", "net") if k not in state]
    if missing or not ("pipeline" in state or "pipeline_compact" in state):
        raise CheckpointError(f"{path} is an incomplete dsm_lite checkpoint (missing {missing or ['pipeline']})")
    try:
        cfg = TrainConfig.from_dict(state["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: its config is not a valid TrainConfig: {err}") from None
    shipped = "pipeline_compact" in state
    pipeline = (_pipeline_from_compact(state["pipeline_compact"], path) if shipped
                else _pipeline_from_bytes(state["pipeline"]))
    if connectivity_hash(pipeline.faces) != state["faces_hash"]:
        raise CheckpointError(f"{path}: its pipeline's faces do not match its connectivity hash")
    if faces is not None and connectivity_hash(faces) != state["faces_hash"]:
        raise CheckpointError(f"{path} was trained on another connectivity ({pipeline.faces.shape[0]} "
                              f"faces, hash {state['faces_hash'][:12]}...) than the faces given "
                              f"({np.shape(faces)[0]} faces, hash {connectivity_hash(faces)[:12]}...)")
    rep = _representation_from_state(state["representation"], pipeline, cfg.refine)
    alignment = Alignment(np.zeros((0, 3, 3)), np.zeros((0, 3)), float(state["alignment"]["scale"]),
                          state["alignment"]["mean"].numpy().astype(np.float64), 0)
    net = build_net(cfg, pipeline, rep)
    params = state["best"]["net"] if which == "best" and "best" in state else state["net"]
    params = _expand_parameters(net, params) if shipped else params
    try:
        net.load_state_dict(params)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: its parameters do not fit the network its config describes: {err}") from None
    model = MeshModel(net, pipeline, alignment, rep, cfg.to_dict())
    model.info = {k: state.get(k) for k in ("epoch", "history", "metrics", "meta")}
    return model


def export_model(run, dest, *, meta=None, metrics=None) -> Path:
    """Write a run's best model as a shipped file: float16, no eigenvectors, with a JSON beside it.

    Parameters
    ----------
    run : str or os.PathLike
        A run directory (its ``best.pt``) or a checkpoint.
    dest : str or os.PathLike
        The ``.pt`` file to write; ``dest`` with suffix ``.json`` gets ``meta`` and ``metrics``.
    meta, metrics : dict, optional
        What the JSON records (command, data set, wall time; the evaluation), also stored in the file.

    Notes
    -----
    The parameters are stored in float16 with the padded coefficient slots left out (a quarter of
    them), and the pipeline without its eigenvectors: loading rebuilds the eigenbasis from the
    stored mean and checks it against the stored eigenvalues. Record ``metrics`` from the
    *exported* model (:func:`load_model` on ``dest``), since float16 rounding changes them slightly.
    """
    run = Path(run)
    path = run / "best.pt" if run.is_dir() else run
    state = read_checkpoint(path)
    model = load_model(path)
    shipped = {k: state[k] for k in ("format", "version", "faces_hash", "representation", "alignment", "config")}
    shipped.update(epoch=state["epoch"], history=state["history"],
                   pipeline_compact=_compact_pipeline(model.pipeline),
                   net=_compact_parameters(model.net, state["best"]["net"] if "best" in state else state["net"]),
                   meta=dict(meta or {}), metrics=dict(metrics or {}))
    dest = save_checkpoint(dest, shipped)
    Path(dest).with_suffix(".json").write_text(json.dumps(
        {"config": state["config"], "epoch": state["epoch"], "meta": shipped["meta"],
         "metrics": shipped["metrics"]}, indent=2) + "\n")
    return Path(dest)


# --------------------------------------------------------------------------------------------
# the loop


def _optimisers(cfg, net):
    opts = {name: torch.optim.Adam(part.parameters(), lr=cfg.lr, betas=cfg.betas)
            for name, part in net.bands().items()}
    scheds = {name: torch.optim.lr_scheduler.ExponentialLR(opt, gamma=1.0 - cfg.lr_decay)
              for name, opt in opts.items()}
    return opts, scheds


def _batches(n, batch_size, seed, epoch):
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    order = torch.randperm(n, generator=g)
    return [order[i:i + batch_size] for i in range(0, n, batch_size)]


@torch.no_grad()
def validation_loss(net, features, device, batch_size=64, context=None):
    """Mean per-band L1 (de-normalised feature units) of a split through the codes' means.

    Under several processes (``context``) each rank scores its share of the meshes
    (:func:`dsm_lite.distributed.shard`) and the sums are added up across ranks. Returns {} for an
    empty split.
    """
    context = context or distributed.Context()
    net.eval()
    n = features[0].shape[0]
    mine = distributed.shard(torch.arange(n), context)
    totals = {}
    for i in range(0, len(mine), batch_size):
        batch = tuple(f[mine[i:i + batch_size]].to(device) for f in features)
        parts = net.losses(batch, net(*batch))
        for key, value in parts.items():
            if key.startswith("l1"):
                totals[key] = totals.get(key, 0.0) + float(value) * batch[0].shape[0]
    if n == 0:
        return {}
    keys = ["l1_low", "l1_high"] if net.kind == "dsm" else ["l1"]     # every rank, in one order
    return dict(zip(keys, (v / n for v in distributed.all_sum([totals.get(k, 0.0) for k in keys], context))))


def train(cfg: TrainConfig, out, *, resume: bool = False, progress: bool = True, log=print):
    """Train a model, checkpointing after every epoch; returns the run's :class:`MeshModel` (best).

    The same call trains on one process or, started by ``torchrun``, on several
    (:mod:`dsm_lite.distributed`): each process takes its share of every batch of
    ``cfg.batch_size`` meshes, DistributedDataParallel averages the gradients, and rank 0 alone
    writes checkpoints, logs and the progress bar.

    Parameters
    ----------
    cfg : TrainConfig
    out : str or os.PathLike
        Run directory. It must not hold a run unless ``resume`` is set.
    resume : bool
        Continue the run in ``out`` from its ``last.pt``: same parameters, optimiser states,
        learning-rate schedule and random stream, so the result equals an uninterrupted run. Only
        the settings in :data:`RESUME_MAY_CHANGE` may differ from the stored config: ``epochs``
        (to train longer), ``threads`` and ``device``, which change how the same run is computed
        (and so its rounding: bit-for-bit equality holds only if they stay the same), and the
        feature store's ``features``, ``workers`` and ``chunk``.
        With no ``last.pt`` in ``out`` a new run starts. A run with ``noise="stream"`` resumes on
        as many processes as it was started on; one with ``noise="per_mesh"`` on any number.
    progress : bool
        Show a tqdm progress bar with the losses (rank 0).

    Returns
    -------
    MeshModel or None
        The best model; None on ranks other than 0.

    Raises
    ------
    FloatingPointError
        If a loss becomes NaN or infinite (on any rank); the last good checkpoint is kept.
    ValueError
        For an existing run without ``resume``, or a config that differs from the run's.
    """
    context, device = distributed.start(cfg.device)
    try:
        return _train(cfg, Path(out), resume, progress, log, context, device)
    finally:
        distributed.stop(context)


def _setup(cfg, out, resume, progress=False):
    """The stored state (when resuming) and the prepared data: rank 0's part of the set-up."""
    last = out / "last.pt"
    state = None
    if resume and last.is_file():
        state = read_checkpoint(last)
        stored = TrainConfig.from_dict(state["config"])
        mine, theirs = cfg.to_dict(), stored.to_dict()
        diff = {k: (theirs[k], mine[k]) for k in mine if k not in RESUME_MAY_CHANGE and mine[k] != theirs[k]}
        if diff:
            raise ValueError(f"cannot resume {out}: settings differ from the run's (stored, given): {diff}")
    elif last.is_file():
        raise ValueError(f"{out} already holds a run; pass resume=True (--resume) to continue it")
    if state is not None:
        pipeline = _pipeline_from_bytes(state["pipeline"])
        rep = _representation_from_state(state["representation"], pipeline, cfg.refine)
        return state, prepare_data(cfg, pipeline, rep, progress=progress)
    return state, prepare_data(cfg, progress=progress)


def _shared_setup(cfg, out, resume, context, progress=False):
    """(state, data, the pipeline's bytes) on every rank: rank 0 prepares them and sends them to the
    others, which get the pipeline, the representation and the training and validation features
    (no meshes)."""
    if not context.active:
        state, data = _setup(cfg, out, resume, progress)
        return state, data, _pipeline_bytes(data.pipeline)
    payload, failure = None, None
    if context.main:
        try:
            state, data = _setup(cfg, out, resume, progress)
            payload = {"state": state, "pipeline": _pipeline_bytes(data.pipeline),
                       "representation": _representation_state(data.representation),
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
        return state, data, payload["pipeline"]
    pipeline = _pipeline_from_bytes(payload["pipeline"])
    rep = _representation_from_state(payload["representation"], pipeline, cfg.refine)
    return (payload["state"], Data(pipeline.faces, {}, None, pipeline, rep, features=payload["features"]),
            payload["pipeline"])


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
    return {"cpu": torch.get_rng_state(), "cuda": _cuda_rng_state(device)}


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


def _train(cfg, out, resume, progress, log, context, device):
    last = out / "last.pt"
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    state, data, pipeline_bytes = _shared_setup(cfg, out, resume, context, progress and context.main)
    net = build_net(cfg, data.pipeline, data.representation).to(device)
    _seed_streams(cfg, context)
    opts, scheds = _optimisers(cfg, net)
    history, best = [], {"epoch": -1, "val": math.inf, "net": None}
    start = 0
    if state is not None:
        net.load_state_dict(state["net"])
        for name in opts:
            opts[name].load_state_dict(state["optimisers"][name])
            scheds[name].load_state_dict(state["schedulers"][name])
        history, best, start = state["history"], state["best"], state["epoch"] + 1
        _restore_rngs(cfg, state, context, device, out)
        if context.main:
            log(f"resuming {out} at epoch {start}")
    model = _wrap(net, context, device)
    static = None
    if context.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        static = {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "faces_hash": connectivity_hash(data.faces),
            "pipeline": pipeline_bytes,
            "representation": _representation_state(data.representation),
            "alignment": {"scale": float(data.alignment.scale), "mean": torch.from_numpy(data.alignment.mean)},
        }
        if state is not None:
            _write_outputs(out, static, cfg, history, best)
    train_features = data.features["train"]
    n_train = train_features[0].shape[0]
    shapes = net.noise_shapes()
    epochs = range(start, cfg.epochs)
    bar = None
    if progress and context.main:
        from tqdm.auto import tqdm
        bar = tqdm(epochs, desc=out.name, unit="epoch", initial=start, total=cfg.epochs)
        epochs = bar
    for epoch in epochs:
        t0 = time.perf_counter()
        net.train()
        sums, count = {}, 0
        for batch_index in _batches(n_train, cfg.batch_size, cfg.seed, epoch):
            idx, weight = distributed.shard(batch_index, context), 1.0
            if context.active:
                # the ranks' mean losses, weighted by their shares of the batch, average (as DDP
                # averages gradients) to the batch's mean loss; a rank left without a mesh runs
                # one with weight 0, since every rank must join every gradient reduction
                weight = len(idx) * context.world / len(batch_index)
                idx = idx if len(idx) else batch_index[:1]
            batch = tuple(f[idx].to(device) for f in train_features)
            noise = _mesh_noise(shapes, idx, cfg.seed, epoch, device) if cfg.noise == "per_mesh" else None
            parts = net.losses(batch, model(*batch, noise=noise))
            total = sum(parts[name] for name in opts)
            bad = distributed.ranks_where(not torch.isfinite(total), context)
            if bad:
                here = context.rank in bad
                value = float(total.detach()) if here else "non-finite"
                where = f" on rank(s) {bad}" if context.active else ""
                detail = f" ({ {k: round(float(v.detach()), 6) for k, v in parts.items()} })" if here else ""
                raise FloatingPointError(
                    f"loss became {value}{where} at epoch {epoch}{detail}; stopped, keeping the last good "
                    f"checkpoint {last} (epoch {epoch - 1}). Try a lower lr.")
            for opt in opts.values():
                opt.zero_grad(set_to_none=True)
            (total * weight if context.active else total).backward()   # each band's loss reaches only its own parameters
            for opt in opts.values():
                opt.step()
            n_mine = len(idx) if weight > 0 else 0
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach()) * n_mine
            count += n_mine
        keys = list(sums)
        *totals, count = distributed.all_sum([sums[k] for k in keys] + [count], context)
        row = {"epoch": epoch, "lr": opts[next(iter(opts))].param_groups[0]["lr"]}   # this epoch's rate
        for sched in scheds.values():
            sched.step()
        row.update({f"train_{k}": v / count for k, v in zip(keys, totals)})
        val = validation_loss(net, data.features["val"], device, context=context)
        if not all(math.isfinite(v) for v in val.values()):
            raise FloatingPointError(f"validation loss became {val} at epoch {epoch}; stopped, keeping the last "
                                     f"good checkpoint {last} (epoch {epoch - 1}). Try a lower lr.")
        row.update({f"val_{k}": v for k, v in val.items()})
        row["seconds"] = round(time.perf_counter() - t0, 3)
        history.append(row)
        # model selection: the summed per-band validation L1 (each band in its own de-normalised
        # units), or the summed training L1 when there is no validation split
        score = sum(val.values()) if val else sum(v for k, v in row.items() if k.startswith("train_l1"))
        if score < best["val"]:
            best = {"epoch": epoch, "val": score,
                    "net": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()} if context.main else None}
        rngs = distributed.gather(_rng_states(device), context)
        if context.main:
            # best.pt and the history first: a kill between the writes leaves last.pt one epoch
            # behind, and resuming redoes that epoch and rewrites all three
            _write_outputs(out, static, cfg, history, best)
            save_checkpoint(last, dict(static, config=cfg.to_dict(), epoch=epoch, history=history, best=best,
                                       net={k: v.detach().cpu() for k, v in net.state_dict().items()},
                                       optimisers={k: o.state_dict() for k, o in opts.items()},
                                       schedulers={k: s.state_dict() for k, s in scheds.items()},
                                       rng=rngs[0]["cpu"], cuda_rng=rngs[0]["cuda"], rank_rngs=rngs))
        if bar is not None:
            bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k.startswith(("train_l1", "val_l1"))})
    if bar is not None:
        bar.close()
    distributed.barrier(context)           # the last checkpoint is written before any rank returns
    if not context.main:
        return None
    plot_history(out)
    return load_model(out / "best.pt")


def _cuda_rng_state(device):
    return torch.cuda.get_rng_state_all() if device.type == "cuda" else []


def _write_outputs(out, static, cfg, history, best):
    """``best.pt`` and ``history.csv`` from the run's state (written before ``last.pt``)."""
    save_checkpoint(out / "best.pt", dict(static, config=cfg.to_dict(), epoch=best["epoch"],
                                          history=history, best=best, net=best["net"]))
    _write_history(out, history)


def _write_history(out, history):
    keys = list(history[0])
    def write(f):
        text = io.StringIO()
        w = csv.DictWriter(text, fieldnames=keys)
        w.writeheader()
        w.writerows(history)
        f.write(text.getvalue().encode())
    atomic_write(out / "history.csv", write)


def read_history(source) -> dict:
    """A loss history as {column: float array}.

    ``source`` is a run directory (its ``history.csv``), a checkpoint file (shipped files too: each
    carries the history of the run it came from) or a model loaded from one (``model.info``).
    """
    if isinstance(source, MeshModel):
        rows = (getattr(source, "info", None) or {}).get("history")
        if not rows:
            raise ValueError("this model carries no training history (it was not loaded from a checkpoint)")
    elif Path(source).is_file():
        rows = read_checkpoint(source)["history"]
    else:
        with open(Path(source) / "history.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def plot_history(source, ax=None, title=None):
    """Plot training and validation L1 per epoch (log scale); ``source`` as in :func:`read_history`.

    Without ``ax``, a run directory's plot is saved as its ``losses.png``.
    """
    import matplotlib.pyplot as plt
    h = read_history(source)
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6, 3.5))
    bands = []                                      # one colour per band, solid training, dashed validation
    for key in h:
        if "_l1" in key:
            band = key.split("_l1", 1)[1]
            bands += [band] if band not in bands else []
            style = "-" if key.startswith("train") else "--"
            ax.plot(h["epoch"], h[key], style, color=f"C{bands.index(band)}", label=key.replace("_", " "))
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("L1 (de-normalised units)")
    ax.legend(fontsize=8)
    if title is None:
        title = "" if isinstance(source, MeshModel) else Path(source).stem
    ax.set_title(title)
    if own and not isinstance(source, MeshModel) and Path(source).is_dir():
        fig.tight_layout()
        fig.savefig(Path(source) / "losses.png", dpi=110)
        plt.close(fig)
    return ax


# --------------------------------------------------------------------------------------------
# evaluation


def evaluate(model: MeshModel, meshes: dict, faces, *, splits=None, pca_components: int | None = None,
             refine=None) -> dict:
    """L1 and DAME of a model on aligned meshes, beside the mean face and PCA of the same latent size.

    Parameters
    ----------
    model : MeshModel
    meshes : dict of name -> (B, n, 3) aligned meshes
        Must contain "train" (PCA and the mean are fitted on it).
    faces : (m, 3) int array
    splits : sequence of str, optional
        The splits to measure (all of ``meshes`` by default); "train" fits the references either way.
    pca_components : int, optional
        PCA size; the model's total latent size (64 for the paper's 8 x 8) by default.
    refine : int, optional
        DR refinement steps of the decoder (the model's default if None).

    Returns
    -------
    metrics : dict
        ``{split: {method: {"l1": float, "dame": float}}}`` with methods "model", "mean" and
        "pca"; L1 and DAME are means over the split's meshes.
    """
    from dsm_lite.difficulty import pca_fit, pca_reconstruct
    train = meshes["train"]
    if pca_components is None:
        pca_components = _latent_size(model)
    pca_components = min(pca_components, train.shape[0] - 1)
    mean_x, comps = pca_fit(train.reshape(len(train), -1), pca_components)
    unknown = sorted(set(splits or ()) - set(meshes))
    if unknown:
        raise ValueError(f"splits {unknown} are not among the meshes given ({sorted(meshes)})")
    results = {}
    for name in (meshes if splits is None else splits):
        P = meshes[name]
        if P.shape[0] == 0:
            continue
        recs = {"model": model.reconstruct(P, refine=refine),
                "mean": np.broadcast_to(train.mean(axis=0), P.shape),
                "pca": pca_reconstruct(P.reshape(len(P), -1), mean_x, comps).reshape(P.shape)}
        results[name] = {m: {"l1": float(np.mean(l1_error(P, R))), "dame": float(np.mean(dame(P, R, faces)))}
                         for m, R in recs.items()}
    results["pca_components"] = pca_components
    return results


#: Generator seed of the faces no shipped model saw (neither in training nor in model selection).
UNSEEN_SEED = 12345


def unseen_faces(model: MeshModel, n_meshes: int = 100):
    """A data set (raw poses, with factors and generator) of people from a generator seed no model
    saw (:data:`UNSEEN_SEED`), at the model's resolution."""
    cfg = TrainConfig.from_dict(model.config)
    ds = synthetic_faces(n_meshes=n_meshes, n_vertices=cfg.n_vertices, seed=UNSEEN_SEED,
                         n_expressions=cfg.n_expressions)
    model.pipeline.check_faces(ds.faces)
    return ds


def unseen_meshes(model: MeshModel, n_meshes: int = 100):
    """Aligned meshes of :func:`unseen_faces`."""
    return model.align(unseen_faces(model, n_meshes).vertices)


def ship(run, dest, *, command: str, wall_seconds: float | None = None) -> dict:
    """Export a run's best model to ``dest`` and record its metrics, measured on the exported file.

    Evaluates the float16 file itself on the run's train / validation / test splits and on
    :func:`unseen_meshes`, beside the mean face and PCA of the same latent size, then writes the
    file again with those metrics and the JSON beside it. Returns the metrics.
    """
    state = read_checkpoint(Path(run) / "best.pt" if Path(run).is_dir() else run)
    cfg = TrainConfig.from_dict(state["config"])
    meta = {"command": command, "seed": cfg.seed,
            "dataset": f"synthetic_faces(n_meshes={cfg.n_meshes}, n_vertices={cfg.n_vertices}, "
                       f"seed={cfg.data_seed}, n_expressions={cfg.n_expressions})",
            "split": f"train_val_test_split(ds, {list(cfg.split)}, seed={cfg.split_seed}) by person",
            "unseen": f"synthetic_faces(n_meshes=100, seed={UNSEEN_SEED}) aligned by the model",
            "epochs_trained": len(state["history"]), "best_epoch": state["epoch"],
            "wall_seconds": wall_seconds if wall_seconds is not None
            else round(sum(r["seconds"] for r in state["history"]), 1)}
    export_model(run, dest, meta=meta)
    model = load_model(dest)
    data = prepare_data(cfg, model.pipeline, model.representation, features=False)
    metrics = evaluate(model, {**data.meshes, "unseen": unseen_meshes(model)}, data.faces)
    export_model(run, dest, meta=meta, metrics=metrics)
    return metrics


def _latent_size(model):
    z = model.encode(model.mean[None])
    return int(sum(np.prod(c.shape[1:]) for c in z))
