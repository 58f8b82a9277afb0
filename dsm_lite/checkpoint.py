"""Checkpoints and the other files of a run: save, load, build a model from one, export it for shipping.

A run directory holds ``last.pt`` (everything needed to continue: parameters, optimiser and
schedule state, every process's random stream, the loss history), ``best.pt`` (the parameters of
the lowest validation loss), ``history.csv``, ``losses.png`` and ``config.json`` (:data:`RUN_FILES`),
beside the marker :data:`RUN_MARKER` and the lock file :data:`RUN_LOCK` of :func:`claim_run`, which
keep a second training and other people's files out of it. Checkpoints are dicts of tensors,
numbers and strings, written atomically with a checksum of their contents and read with
``torch.load(..., weights_only=True)``, so loading one can never run code:

==================  =====================================================================
``format``          :data:`CHECKPOINT_FORMAT`; ``version``: :data:`CHECKPOINT_VERSION`
``config``          the :class:`~dsm_lite.config.TrainConfig` as a dict
``faces_hash``      :func:`~dsm_lite.nn.connectivity_hash` of the template
``pipeline``        the fitted :class:`~dsm_lite.features.BandPipeline`: its state arrays as
                    ``.npz`` bytes (uint8 tensor); shipped files hold ``pipeline_compact``
                    instead (no eigenvectors: rebuilt on load and checked)
``representation``  the baseline's whole-mesh representation (name and state) or None
``alignment``       the aligned frame's scale and mean
``net``             parameters (``last.pt``; shipped files: float16, padded slots left out)
``best``            epoch, validation score and parameters of the best epoch so far
``history``         one dict per epoch (what ``history.csv`` holds)
``optimisers``, ``schedulers``, ``rank_rngs``   the rest of the training state
``code_range``      ``best.pt`` of a finished run, and shipped files: per band, the element-wise
                    ``min`` and ``max`` (n_latent, c) of the training set's codes (their means)
``meta``, ``metrics``   shipped files: provenance and the recorded evaluation
``checksum``        ``"sha256:..."`` of everything else (:func:`checkpoint_checksum`); files
                    written before it (the shipped models, older runs) have none
==================  =====================================================================

A command reads a checkpoint once (:func:`load_checkpoint`) and builds what it needs from the
dict (:func:`model_from_checkpoint`, :func:`shipped_checkpoint`).

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import numbers
import os
import re
import socket
import time
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from dsm_lite._checks import renamed
from dsm_lite._io import atomic_write
from dsm_lite.config import TrainConfig
from dsm_lite.dr import DeformationRepresentation
from dsm_lite.features import BandPipeline, make_representation
from dsm_lite.mesh import Alignment
from dsm_lite.model import MeshModel, build_network
from dsm_lite.nn import VcConv, connectivity_hash
from dsm_lite.spectral import SpectralBasis

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint",
           "checkpoint_checksum", "RUN_FILES", "RUN_MARKER", "RUN_LOCK", "claim_run", "foreign_files", "run_state",
           "model_from_checkpoint", "load_model", "shipped_checkpoint", "refuse_existing", "save_shipped", "export_model",
           "pipeline_state", "pipeline_from_state", "representation_state", "representation_from_state", "fitted_parts",
           "save_history", "load_history", "plot_history"]

CHECKPOINT_FORMAT = "dsm_lite.checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that is missing, corrupt, truncated, unsafe, or for other data."""


#: What a run writes into its folder; a folder holding any of them without :data:`RUN_MARKER`
#: (or a ``last.pt``) belongs to someone else (:func:`foreign_files`).
RUN_FILES = ("config.json", "history.csv", "losses.png", "best.pt", "last.pt")
#: Written into a run folder before a run writes anything else there: the folder is a run's.
RUN_MARKER = ".dsm_lite_run"
#: The file of a run folder that the training writing to it holds locked (:func:`claim_run`).
RUN_LOCK = ".dsm_lite_run.lock"

#: torch's words for a pickle that ``weights_only=True`` refuses for what it would build or call
#: (not for bytes it cannot parse, which are corrupt)
_UNSAFE = re.compile(r"GLOBAL|unrecognized function|Can only (create|build)")


# --------------------------------------------------------------------------------------------
# files


def checkpoint_checksum(state: dict) -> str:
    """The checksum of a checkpoint dict: ``"sha256:<hex>"`` over everything but its ``checksum``.

    Every tensor contributes its dtype, shape and bytes (copied to the CPU, contiguous); dicts,
    lists and tuples their length and items in order (pickling keeps a dict's order); ``None``,
    booleans, numbers and strings their type and ``repr``. The cost, measured on a 120 MB checkpoint
    on two busy CPU cores: 0.17 s, beside 0.3-1.2 s for ``torch.save`` and the write, and 0.2 s for
    ``torch.load`` (which the check on load follows).

    Raises
    ------
    TypeError
        For a value that is none of these (which a safe load would refuse anyway).
    """
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in state.items() if k != "checksum"})
    return f"sha256:{h.hexdigest()}"


def _feed(h, value):
    if torch.is_tensor(value):
        t = value.detach().cpu().contiguous().reshape(-1)
        h.update(f"tensor {t.dtype} {tuple(value.shape)};".encode())
        h.update(t.view(torch.uint8).numpy())
    elif isinstance(value, Mapping):
        h.update(f"dict {len(value)};".encode())
        for key, item in value.items():
            _feed(h, key)
            _feed(h, item)
    elif isinstance(value, (list, tuple)):
        h.update(f"list {len(value)};".encode())
        for item in value:
            _feed(h, item)
    elif value is None or isinstance(value, (str, bytes)):
        text = repr(value)
        h.update(f"{type(value).__name__} {len(text)} {text};".encode())
    elif isinstance(value, (bool, np.bool_)):
        h.update(f"bool {bool(value)};".encode())
    elif isinstance(value, numbers.Real):
        # numpy scalars hash as the Python numbers they equal
        text = repr(int(value) if isinstance(value, numbers.Integral) else float(value))
        h.update(f"number {text};".encode())
    else:
        raise TypeError(f"a checkpoint holds tensors, dicts, lists, numbers, strings and None, got a "
                        f"{type(value).__name__}: {value!r:.80}")


def save_checkpoint(path, state: dict) -> Path:
    """Write a checkpoint dict atomically (temporary file, then rename), with its
    :func:`checkpoint_checksum` under ``checksum`` (``state`` itself is left as it is)."""
    state = {**state, "checksum": checkpoint_checksum(state)}

    def write(f):
        buffer = io.BytesIO()
        torch.save(state, buffer)
        f.write(buffer.getvalue())
    return atomic_write(path, write)


def load_checkpoint(path) -> dict:
    """A checkpoint's dict, read without unpickling code, its checksum verified where it has one.

    Raises
    ------
    FileNotFoundError
        For no file at ``path``.
    CheckpointError
        For a file that is not a dsm_lite checkpoint of this version (corrupt, truncated, foreign),
        one that fails its checksum, or one that holds pickled Python objects (unsafe).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:   # torch raises several types for truncated or foreign files
        unsafe = _UNSAFE.search(str(err))
        if unsafe:
            line = next(line for line in str(err).splitlines() if unsafe.group(0) in line)
            raise CheckpointError(f"{path} holds pickled Python objects that a safe load refuses ({line.strip()}); "
                                  "dsm_lite never unpickles code, so it cannot be read") from None
        raise CheckpointError(f"could not read {path} as a dsm_lite checkpoint (corrupt or truncated?): "
                              f"{type(err).__name__}: {err}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a dsm_lite checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')}, this dsm_lite reads "
                              f"version {CHECKPOINT_VERSION}")
    if "checksum" in state:
        try:
            found = checkpoint_checksum(state)
        except TypeError:
            found = None
        if found != state["checksum"]:
            raise CheckpointError(f"{path} fails its checksum: corrupt (its contents changed after dsm_lite wrote "
                                  "it); use a good copy, or train again")
    return state


# --------------------------------------------------------------------------------------------
# run folders


def foreign_files(out) -> list:
    """The names of :data:`RUN_FILES` in folder ``out`` that no dsm_lite run wrote: all those present
    when ``out`` holds neither :data:`RUN_MARKER`, nor a ``last.pt``, nor a ``config.json`` that
    reads as a :class:`~dsm_lite.config.TrainConfig` (a run from before the marker, stopped in its
    first epoch or later), else none. Returns a list of file names."""
    out = Path(out)
    if (out / RUN_MARKER).is_file() or (out / "last.pt").is_file() or _is_run_config(out / "config.json"):
        return []
    return [name for name in RUN_FILES if (out / name).exists()]


def _is_run_config(path) -> bool:
    try:
        TrainConfig.from_dict(json.loads(Path(path).read_text()))
    except (OSError, ValueError, TypeError, AttributeError):
        return False
    return True


@contextmanager
def claim_run(out):
    """Hold run folder ``out`` for one training, while the ``with`` block runs.

    Refuses a folder holding :func:`foreign_files`, then takes an exclusive, non-blocking
    ``fcntl.flock`` on ``out/``:data:`RUN_LOCK` (creating the folder), writes this process's id,
    host and start time into it, and marks the folder with :data:`RUN_MARKER`. The lock goes
    with the open file: leaving the block, an exception, or the process being killed all release
    it, so a lock is never left stale. A block that fails in a folder the claim created, before
    anything but the marker and the lock was written there, leaves no folder behind.
    :func:`dsm_lite.train.train` claims its ``out`` (on rank 0 under torchrun); a script that
    writes into a run folder can claim it the same way.

    Parameters
    ----------
    out : str or os.PathLike
        The run folder.

    Yields
    ------
    out : pathlib.Path

    Raises
    ------
    ValueError
        If another process holds ``out`` (naming its id and start time), or ``out`` holds files
        that no run wrote (naming them).
    """
    out = Path(out)
    foreign = foreign_files(out)
    if foreign:
        raise ValueError(f"{out} holds {', '.join(foreign)}, which no dsm_lite run wrote (there is no {RUN_MARKER}); "
                         "a run would overwrite them: move them away, or give another run folder (--out)")
    import fcntl
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    handle = open(out / RUN_LOCK, "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "its lock file names no process yet"
            raise ValueError(f"{out} is in use by another training ({holder}); wait for it to end, or give "
                             "another run folder (--out)") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        handle.flush()
        marker = out / RUN_MARKER
        if not marker.is_file():
            marker.write_text(f"a dsm_lite run folder: runs write {', '.join(RUN_FILES)} here\n")
        yield out
    except BaseException:
        handle.close()
        if created and {p.name for p in out.iterdir()} <= {RUN_MARKER, RUN_LOCK}:
            for name in (RUN_MARKER, RUN_LOCK):
                (out / name).unlink(missing_ok=True)
            out.rmdir()
        raise
    finally:
        handle.close()                     # releases the lock (closing twice is harmless)


def run_state(cfg: TrainConfig, pipeline: BandPipeline, representation, alignment: Alignment) -> dict:
    """What every checkpoint of a run holds besides its epoch's state (the module's table)."""
    return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": cfg.to_dict(),
            "faces_hash": connectivity_hash(pipeline.faces), "pipeline": pipeline_state(pipeline),
            "representation": representation_state(representation),
            "alignment": {"scale": float(alignment.scale), "mean": torch.from_numpy(alignment.mean)}}


def save_history(out, history: list) -> Path:
    """Write a run's loss history (one dict per epoch) as ``out/history.csv``, atomically."""
    def write(f):
        text = io.StringIO()
        w = csv.DictWriter(text, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
        f.write(text.getvalue().encode())
    return atomic_write(Path(out) / "history.csv", write)


def load_history(source) -> dict:
    """A loss history as {column: float array}.

    ``source`` is a run directory (its ``history.csv``), a checkpoint file (shipped files too: each
    carries the history of the run it came from) or a model loaded from one (``model.info``).
    """
    if isinstance(source, MeshModel):
        rows = (getattr(source, "info", None) or {}).get("history")
        if not rows:
            raise ValueError("this model carries no training history (it was not loaded from a checkpoint)")
    elif Path(source).is_file():
        rows = load_checkpoint(source)["history"]
    else:
        with open(Path(source) / "history.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def plot_history(source, fig=None, title=None):
    """Training and validation L1 per epoch, one panel per band, on log scales.

    The bands' L1s are in different units (the low band's in aligned coordinates, the high band's
    in raw DR, say), so each has its own axis. A dotted line marks the epoch of the lowest
    validation score, the one ``best.pt`` keeps (:func:`dsm_lite.train.train`).

    Parameters
    ----------
    source : run folder, checkpoint or MeshModel
        As in :func:`load_history`.
    fig : matplotlib Figure or SubFigure, optional
        Where to draw. Without it a new figure is made, and a run folder's is saved as its
        ``losses.png``.
    title : str, optional
        The figure's title (default: a run's folder name).

    Returns
    -------
    axes : list of matplotlib Axes
        One per band (one for a whole-mesh network).

    Used in: ``04_vgae_training.ipynb``.
    """
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter
    h = load_history(source)
    bands = [key[len("train_l1"):] for key in h if key.startswith("train_l1")]   # "_low", "_high" or ""
    own = fig is None
    if own:
        fig = plt.figure(figsize=(3.6 * len(bands) + 0.6, 3.3), layout="constrained")
    axes = list(fig.subplots(1, len(bands), squeeze=False, gridspec_kw=dict(wspace=0.3))[0])
    if "score" in h:
        best = int(h["epoch"][np.argmin(h["score"])])
    else:                                           # runs older than the score: a model knows its epoch
        best = (getattr(source, "info", None) or {}).get("epoch") if isinstance(source, MeshModel) else None
    for ax, band in zip(axes, bands):
        ax.plot(h["epoch"], h[f"train_l1{band}"], "-", color="C0", label="training")
        if f"val_l1{band}" in h:                    # a run without a validation split has none
            ax.plot(h["epoch"], h[f"val_l1{band}"], "--", color="C1", label="validation")
        if best is not None:
            ax.axvline(best, color="0.5", lw=0.8, ls=":", label=f"kept (epoch {best})")
        ax.set_yscale("log")
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("epoch")
        ax.set_title(f"{band[1:]} band" if band else "whole mesh", fontsize=9)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("L1 of the de-normalised features")
    if title is None:
        title = "" if isinstance(source, MeshModel) else Path(source).stem
    fig.suptitle(title, fontsize=10)
    if own and not isinstance(source, MeshModel) and Path(source).is_dir():
        fig.savefig(Path(source) / "losses.png", dpi=110)
        plt.close(fig)
    return axes


# --------------------------------------------------------------------------------------------
# the pipeline and the representation as tensors


def pipeline_state(pipeline: BandPipeline) -> torch.Tensor:
    """The pipeline's state arrays (:meth:`BandPipeline.state_arrays`) as ``.npz`` bytes in a uint8 tensor."""
    buffer = io.BytesIO()
    np.savez(buffer, **pipeline.state_arrays())
    return torch.frombuffer(bytearray(buffer.getvalue()), dtype=torch.uint8)


def pipeline_from_state(blob: torch.Tensor) -> BandPipeline:
    """The pipeline of :func:`pipeline_state`'s bytes."""
    with np.load(io.BytesIO(blob.numpy().tobytes()), allow_pickle=False) as arrays:
        return BandPipeline.from_state_arrays({key: arrays[key] for key in arrays.files})


def representation_state(rep) -> dict | None:
    """A representation's name and state as tensors (None for None)."""
    if rep is None:
        return None
    return {"name": rep.name, "state": {k: (torch.from_numpy(np.asarray(v)) if not isinstance(v, str) else v)
                                        for k, v in rep.state_dict().items()}}


def representation_from_state(state, dr: DeformationRepresentation, refine: int, weights):
    """The representation of :func:`representation_state`, on the DR solver ``dr`` with vertex ``weights`` (n,)."""
    if state is None:
        return None
    rep = make_representation(state["name"], dr=dr, refine=refine, weights=weights)
    return rep.load_state_dict({k: (v.numpy() if torch.is_tensor(v) else v) for k, v in state["state"].items()})


def fitted_parts(state: dict, refine: int):
    """(pipeline, representation) of a run's checkpoint ``state``, or of any dict with its
    ``pipeline`` and ``representation`` entries (:func:`run_state`)."""
    pipeline = pipeline_from_state(state["pipeline"])
    return pipeline, representation_from_state(state["representation"], pipeline.dr, refine, pipeline.basis.mass)


def _compact_pipeline(pipeline):
    """A pipeline without its eigenvectors (rebuilt on load from the mean): for shipped files."""
    arrays = {"mean": pipeline.mean, "faces": pipeline.faces, "eigenvalues": pipeline.basis.eigenvalues,
              "refine": pipeline.refine, "normal_weight": pipeline.dr.normal_weight}
    state = {k: (torch.from_numpy(np.asarray(v)) if isinstance(v, np.ndarray) else v) for k, v in arrays.items()}
    state["low"] = representation_state(pipeline.low_rep)
    state["high"] = representation_state(pipeline.high_rep)
    return state


def _pipeline_from_compact(state, path):
    mean, faces = state["mean"].numpy(), state["faces"].numpy()
    lam = state["eigenvalues"].numpy()
    basis = SpectralBasis.from_mesh(mean, faces, lam.size)
    if not np.allclose(basis.eigenvalues, lam, rtol=1e-7, atol=1e-9):
        worst = int(np.argmax(np.abs(basis.eigenvalues - lam)))
        raise CheckpointError(f"{path}: the eigenbasis rebuilt from the stored mean differs from the stored "
                              f"one (eigenvalue {worst}: {basis.eigenvalues[worst]:.9g} vs {lam[worst]:.9g})")
    dr = DeformationRepresentation(mean, faces, normal_weight=float(state["normal_weight"]))
    refine = int(state["refine"])
    low, high = (representation_from_state(state[band], dr, refine, basis.mass) for band in ("low", "high"))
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


# --------------------------------------------------------------------------------------------
# models


def model_from_checkpoint(state: dict, path="the checkpoint", faces=None, which: str = "best") -> MeshModel:
    """A :class:`~dsm_lite.model.MeshModel` from a checkpoint's dict (:func:`load_checkpoint`).

    Parameters
    ----------
    state : dict
    path : str or os.PathLike
        Where it was read from, for messages.
    faces : (m, 3) int array, optional
        The connectivity of the data it will see; must equal the checkpoint's.
    which : {"best", "last"}
        For a run's checkpoint: the best-validation parameters or the latest.

    Returns
    -------
    MeshModel
        With ``info`` (the checkpoint's epoch, history, metrics and meta) and ``code_range``
        (its ``code_range`` as float64 arrays, None where it has none).

    Raises
    ------
    CheckpointError
        For an incomplete checkpoint, or a connectivity other than ``faces``.
    """
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    missing = [k for k in ("config", "faces_hash", "alignment", "representation", "net") if k not in state]
    shipped = "pipeline_compact" in state
    if missing or not ("pipeline" in state or shipped):
        raise CheckpointError(f"{path} is an incomplete dsm_lite checkpoint (missing {missing or ['pipeline']})")
    try:
        cfg = TrainConfig.from_dict(state["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: its config is not a valid TrainConfig: {err}") from None
    pipeline = _pipeline_from_compact(state["pipeline_compact"], path) if shipped else pipeline_from_state(state["pipeline"])
    if connectivity_hash(pipeline.faces) != state["faces_hash"]:
        raise CheckpointError(f"{path}: its pipeline's faces do not match its connectivity hash")
    if faces is not None and connectivity_hash(faces) != state["faces_hash"]:
        raise CheckpointError(f"{path} was trained on another connectivity ({pipeline.faces.shape[0]} "
                              f"faces, hash {state['faces_hash'][:12]}...) than the faces given "
                              f"({np.shape(faces)[0]} faces, hash {connectivity_hash(faces)[:12]}...)")
    rep = representation_from_state(state["representation"], pipeline.dr, cfg.refine, pipeline.basis.mass)
    alignment = Alignment(np.zeros((0, 3, 3)), np.zeros((0, 3)), float(state["alignment"]["scale"]),
                          state["alignment"]["mean"].numpy().astype(np.float64), 0)
    net = build_network(cfg, pipeline, rep)
    params = state["best"]["net"] if which == "best" and "best" in state else state["net"]
    params = _expand_parameters(net, params) if shipped else params
    try:
        net.load_state_dict(params)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: its parameters do not fit the network its config describes: {err}") from None
    ranges = state.get("code_range")
    code_range = None if ranges is None else {band: (r["min"].double().numpy(), r["max"].double().numpy())
                                              for band, r in ranges.items()}
    model = MeshModel(net, pipeline, alignment, rep, cfg.to_dict(), code_range=code_range)
    model.info = {k: state.get(k) for k in ("epoch", "history", "metrics", "meta")}
    return model


def load_model(path, faces=None, which: str = "best") -> MeshModel:
    """A :class:`~dsm_lite.model.MeshModel` from a checkpoint file: a run's ``best.pt`` or ``last.pt``,
    or a shipped model file (:func:`model_from_checkpoint` of :func:`load_checkpoint`).

    Raises
    ------
    FileNotFoundError, CheckpointError
        For a missing, corrupt or truncated file, or a connectivity other than ``faces``.
    """
    return model_from_checkpoint(load_checkpoint(path), path, faces, which)


def shipped_checkpoint(state: dict, model: MeshModel, *, meta=None, metrics=None) -> dict:
    """The shipped form of a run's checkpoint ``state`` whose model is ``model``: float16, no eigenvectors.

    Notes
    -----
    The parameters are stored in float16 with the padded coefficient slots left out (a quarter of
    them), and the pipeline without its eigenvectors: loading rebuilds the eigenbasis from the
    stored mean and checks it against the stored eigenvalues. Record ``metrics`` from the
    *shipped* model (:func:`load_model` on the written file), since float16 rounding changes them
    slightly. The training codes' ``code_range``, where the run recorded one, is carried over as
    it is (the full-precision network's).
    """
    shipped = {k: state[k] for k in ("format", "version", "faces_hash", "representation", "alignment", "config")}
    shipped.update(epoch=state["epoch"], history=state["history"], pipeline_compact=_compact_pipeline(model.pipeline),
                   net=_compact_parameters(model.net, state["best"]["net"] if "best" in state else state["net"]),
                   meta=dict(meta or {}), metrics=dict(metrics or {}))
    if state.get("code_range") is not None:
        shipped["code_range"] = state["code_range"]
    return shipped


def refuse_existing(dest, force: bool = False) -> None:
    """Refuse a shipped file ``dest`` (.pt) or its .json that exists already, unless ``force``.

    Raises
    ------
    FileExistsError
        Naming the file and saying how to replace it.
    """
    taken = [p for p in (Path(dest), Path(dest).with_suffix(".json")) if p.exists()]
    if taken and not force:
        raise FileExistsError(f"{taken[0]} exists already; ship to another name, or pass force=True (--force) "
                              "to replace it")


def save_shipped(dest, shipped: dict, *, force: bool = False) -> Path:
    """Write a shipped checkpoint to ``dest`` (.pt) and its config, epoch, meta and metrics beside it
    (.json); an existing ``dest`` or .json is refused unless ``force`` (:func:`refuse_existing`)."""
    refuse_existing(dest, force)
    dest = save_checkpoint(dest, shipped)
    text = json.dumps({"config": shipped["config"], "epoch": shipped["epoch"], "meta": shipped["meta"],
                       "metrics": shipped["metrics"]}, indent=2) + "\n"
    atomic_write(Path(dest).with_suffix(".json"), lambda f: f.write(text.encode()))
    return Path(dest)


def export_model(run, dest, *, meta=None, metrics=None, force: bool = False) -> Path:
    """Write a run's best model (a run directory's ``best.pt``, or a checkpoint) as a shipped file
    ``dest`` with a JSON beside it (:func:`shipped_checkpoint`, :func:`save_shipped`; an existing
    ``dest`` is refused unless ``force``)."""
    refuse_existing(dest, force)
    path = Path(run) / "best.pt" if Path(run).is_dir() else Path(run)
    state = load_checkpoint(path)
    return save_shipped(dest, shipped_checkpoint(state, model_from_checkpoint(state, path), meta=meta, metrics=metrics),
                        force=force)


__getattr__ = renamed(__name__, {"read_checkpoint": "dsm_lite.checkpoint.load_checkpoint(path)",
                                 "read_history": "dsm_lite.checkpoint.load_history(source)"})
