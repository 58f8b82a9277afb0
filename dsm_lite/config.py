"""Every setting of a training run in one dataclass, checked once; its help is the CLI's help.

:class:`TrainConfig` is saved in every checkpoint (``config``) and in a run's ``config.json``.
Each field carries its help text (``dataclasses.field(metadata={"help": ...})``): the class's
docstring and the ``dsm-lite train`` options (:mod:`dsm_lite.cli`) are both generated from it, so
they cannot drift apart. The feature pipeline's settings, which a folder's feature store records,
come out of it as one frozen :class:`~dsm_lite.store.FeatureSettings` (:attr:`TrainConfig.feature_settings`).

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import dataclasses
import math
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

from dsm_lite._checks import check_int
from dsm_lite.datasets import DEFAULT_PATTERN
from dsm_lite.dr import DEFAULT_REFINE
from dsm_lite.features import REPRESENTATIONS
from dsm_lite.model import NETWORKS
from dsm_lite.nn import PAPER_BASIS, PAPER_CHANNELS
from dsm_lite.store import DEFAULT_STORE_NAME, FeatureSettings

__all__ = ["TrainConfig", "NOISE", "SCHEDULES", "RESIDUALS", "FORMER", "DEVICES", "RESUME_MAY_CHANGE", "SYNTHETIC_ONLY",
           "config_flags"]

NOISE = ("stream", "per_mesh")
SCHEDULES = ("exponential", "onecycle")
RESIDUALS = ("sum", "mix", "identity")
DEVICES = ("auto", "cpu", "cuda")
#: Settings a resumed run may change: how long it trains (``epochs`` only under the exponential
#: schedule; ``patience``), where and on how many threads, and where the feature store lies and how
#: it is built (which does not change its contents).
RESUME_MAY_CHANGE = ("epochs", "patience", "threads", "device", "features", "workers", "chunk")
#: Settings of the synthetic data set alone: a folder run (``data`` set) does not record them.
SYNTHETIC_ONLY = ("n_meshes", "n_expressions", "n_vertices", "data_seed")


def _setting(default, text: str, value_type=None):
    """A field with its help ``text`` (and, for a None default, the type of its command-line value)."""
    return field(default=default, metadata={"help": text, "type": value_type})


@dataclass
class TrainConfig:
    """Every setting of a training run; saved in each checkpoint.

    Raises ``ValueError`` naming the setting and its value for anything out of range.

    ``data`` and ``features`` are made absolute (``~`` expanded, a relative path taken from the
    current folder) when a config is made, so that a run's stored config finds its folders from
    anywhere; :meth:`from_dict` keeps a stored absolute path as it is (an older run's relative one
    is taken from the current folder, as that run itself read it), and :meth:`data_folder` says
    when a run's folder has gone. A folder run does not record :data:`SYNTHETIC_ONLY`.
    """

    #: Set by :meth:`from_dict`: these are a run's stored settings (for :meth:`data_folder`'s message).
    _stored = False

    model: str = _setting("dsm", f"the network, one of {tuple(NETWORKS)}: 'dsm' (two conditioned VGAEs, low "
                                 "and high band) or 'baseline' (one whole-mesh VGAE)")
    gamma: float = _setting(1.0, "DSM's conditioning factor in [0, 1]: 1 = full mutual conditioning, 0 = none "
                                 "(ignored by the baseline)")
    representation: str = _setting("standardised_euclidean", f"the baseline's whole-mesh features, one of "
                                   f"{tuple(REPRESENTATIONS)} (ignored by DSM, which uses standardised coordinates "
                                   "for the low band and normalised DR for the high band)")
    n_meshes: int = _setting(200, "meshes in the synthetic data set (people x expressions)")
    n_expressions: int = _setting(5, "expressions per synthetic person (the first is neutral)")
    n_vertices: int = _setting(3500, "the synthetic template's resolution")
    data_seed: int = _setting(0, "seed of the synthetic data set: synthetic_faces(n_meshes, n_vertices, "
                                 "data_seed, n_expressions)")
    data: str | None = _setting(None, "a folder of OBJ/PLY/OFF meshes to train on instead of the synthetic faces "
                                      "(DSM only), encoded once into a feature store; files in subfolders are "
                                      "grouped into people by their first folder", value_type=str)
    pattern: str = _setting(DEFAULT_PATTERN, "glob pattern of the data's files, relative to the data folder")
    fix_winding: bool = _setting(False, "repair inconsistently wound faces of the data's files on load "
                                        "(trimesh.repair.fix_winding, alike in every file) instead of refusing them")
    features: str | None = _setting(None, "folder of the data's feature store (default: DATA/.dsm_lite_features), "
                                          "reused by later runs with the same files and settings", value_type=str)
    workers: int = _setting(0, "processes that build the feature store (0 = one per core, at most 8)")
    chunk: int = _setting(64, "meshes per step while building the feature store")
    split_seed: int = _setting(0, "seed of the by-person train/validation/test split")
    split: tuple = _setting((0.85, 0.05, 0.10), "shares of the people in training, validation and test")
    k: int | None = _setting(None, "eigenvectors in the low band (default: 4% of the vertices)", value_type=int)
    refine: int = _setting(DEFAULT_REFINE, "DR refinement steps when decoding meshes")
    epochs: int = _setting(100, "total epochs (when resuming: train on until this many)")
    batch_size: int = _setting(16, "meshes per step")
    lr: float = _setting(1e-3, "Adam's learning rate (the one-cycle schedule's peak; paper: 1e-4, decaying 1% "
                               "an epoch over 500 epochs)")
    schedule: str = _setting("onecycle", f"the learning rate's schedule, one of {SCHEDULES}: 'exponential', lr "
                                            "times (1 - lr_decay) after every epoch (the paper's), or 'onecycle', a "
                                            "linear rise from lr/25 over the first `warmup` of all steps, then a "
                                            "cosine fall to lr/10^4 at the last epoch")
    lr_decay: float = _setting(0.01, "the exponential schedule's decay: the learning rate is multiplied by "
                                     "1 - lr_decay after every epoch (paper: 1%)")
    warmup: float = _setting(0.3, "the one-cycle schedule's rising share of all steps, in (0, 1)")
    patience: int = _setting(0, "stop once the validation score that picks best.pt (dsm_lite.train) has not "
                                "improved for this many epochs, counted from the end of a one-cycle warm-up at the "
                                "earliest (0: train all `epochs`)")
    betas: tuple = _setting((0.9, 0.999), "Adam's betas")
    channels: tuple = _setting(PAPER_CHANNELS, "encoder output channels, the last the latent channels per band")
    n_basis: int = _setting(PAPER_BASIS, "matrices in each layer's weight basis")
    residual: str = _setting("identity", f"each block's residual branch, one of {RESIDUALS}: 'sum', the activation's "
                                         "output plus a learnt pooling of the input (the paper's words); 'mix', the "
                                         "two mixed as sqrt(1/2) each (the reference code's form, r = 1/2); "
                                         "'identity', 'sum' with the input itself as the branch of the latent-level "
                                         "blocks (FCMA's)")
    stride: int = _setting(2, "hierarchy stride (hops between centres)")
    radius: int = _setting(2, "pool neighbourhood radius (hops)")
    n_levels: int = _setting(4, "pooling levels")
    n_latent: int = _setting(8, "latent vertices (the last level's centres; the paper's 8)")
    seed: int = _setting(0, "seed of the weights, the shuffling and the sampling")
    noise: str = _setting("stream", "where a step's random draws come from: 'stream', torch's random stream "
                                    "(what the shipped models used), or 'per_mesh', each mesh's own generator "
                                    "seeded by (seed, epoch, mesh), so that any number of processes gives the "
                                    "same run")
    device: str = _setting("auto", f"one of {DEVICES}")
    threads: int = _setting(0, "torch CPU threads (0 = torch's default)")

    def __post_init__(self):
        for name, low in (("n_meshes", 1), ("n_expressions", 1), ("n_vertices", 1), ("data_seed", 0),
                          ("split_seed", 0), ("refine", 0), ("epochs", 1), ("batch_size", 1), ("n_basis", 1),
                          ("stride", 1), ("radius", 1), ("n_levels", 1), ("n_latent", 1), ("seed", 0),
                          ("threads", 0), ("workers", 0), ("chunk", 1), ("patience", 0)):
            setattr(self, name, check_int(getattr(self, name), name, low))   # plain ints: saved as JSON
        if self.k is not None:
            self.k = check_int(self.k, "k", 1)
        for name in ("gamma", "lr", "lr_decay", "warmup"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("data", "features"):            # paths are stored as absolute strings (JSON, checkpoints)
            value = getattr(self, name)
            if isinstance(value, (str, os.PathLike)):
                setattr(self, name, os.path.abspath(os.path.expanduser(os.fspath(value))))
        self.betas = tuple(float(b) for b in self.betas)
        self.split = tuple(float(f) for f in self.split)
        self.channels = tuple(check_int(c, "channels", 1) for c in self.channels)
        if self.model not in NETWORKS:
            raise ValueError(f"model must be one of {tuple(NETWORKS)}, got {self.model!r}")
        checks = [
            (0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma!r}"),
            (self.representation in REPRESENTATIONS,
             f"representation must be one of {tuple(REPRESENTATIONS)}, got {self.representation!r}"),
            (self.lr > 0, f"lr must be positive, got {self.lr!r}"),
            (0.0 <= self.lr_decay < 1.0, f"lr_decay must be in [0, 1), got {self.lr_decay!r}"),
            (self.schedule in SCHEDULES, f"schedule must be one of {SCHEDULES}, got {self.schedule!r}"),
            (self.residual in RESIDUALS, f"residual must be one of {RESIDUALS}, got {self.residual!r}"),
            (0.0 < self.warmup < 1.0, f"warmup must be in (0, 1), got {self.warmup!r}"),
            (len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
             f"betas must be two numbers in [0, 1), got {self.betas!r}"),
            (len(self.channels) == self.n_levels + 1,
             f"channels must be {self.n_levels + 1} positive integers (n_levels + 1), got {self.channels!r}"),
            (self.noise in NOISE, f"noise must be one of {NOISE}, got {self.noise!r}"),
            (self.data is None or isinstance(self.data, str), f"data must be a folder's path or None, got {self.data!r}"),
            (self.features is None or isinstance(self.features, str),
             f"features must be a folder's path or None, got {self.features!r}"),
            (self.data is None or NETWORKS[self.model].reads_band_features,
             f"a folder data set (data={self.data!r}) trains DSM only: its feature store holds DSM's two bands"),
            (self.device in DEVICES, f"device must be one of {DEVICES}, got {self.device!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        # FeatureSettings checks pattern, k, refine, split and fix_winding, which it keeps as a plain bool
        self.fix_winding = self.feature_settings.fix_winding

    @property
    def block_options(self) -> dict:
        """The VGAE blocks' keywords of :attr:`residual` (``mix``, ``latent_identity``)."""
        return {"mix": 0.5 if self.residual == "mix" else None, "latent_identity": self.residual == "identity"}

    @property
    def feature_settings(self) -> FeatureSettings:
        """The feature pipeline's settings (what a feature store is built with and records)."""
        return FeatureSettings(pattern=self.pattern, k=self.k, refine=self.refine, split=self.split,
                               split_seed=self.split_seed, fix_winding=self.fix_winding)

    def data_folder(self) -> Path:
        """The folder of a folder run's meshes, checked to exist.

        Returns
        -------
        pathlib.Path
            :attr:`data`.

        Raises
        ------
        ValueError
            For a synthetic run (``data`` is None).
        FileNotFoundError
            If the folder is missing; for a run's stored config (:meth:`from_dict`) saying that it
            was the run's data folder and may have moved.
        """
        if self.data is None:
            raise ValueError("this run trains on the synthetic faces: it has no data folder")
        folder = Path(self.data)
        if not folder.is_dir():
            if self._stored:
                store = "" if self.features is None else f" (and 'features': NEW_STORE if {self.features} moved too)"
                raise FileNotFoundError(
                    f"the run's data folder {folder} is missing: it may have moved or been removed. Move it back to "
                    f"{folder}, or give its new place: `dsm-lite evaluate RUN --data NEW` or `dsm-lite train "
                    f"--out RUN --resume --data NEW`; from Python run_meshes(model, data=NEW) or "
                    f"TrainConfig.from_dict({{**model.config, 'data': NEW}}){store}")
            raise FileNotFoundError(f"no folder at {folder} (data): give the folder of the meshes")
        return folder

    @property
    def store_folder(self) -> str | None:
        """The folder of a folder run's feature store: :attr:`features`, or ``DATA/.dsm_lite_features``
        (:data:`~dsm_lite.store.DEFAULT_STORE_NAME`) when that is None; None for a synthetic run."""
        if self.data is None:
            return None
        return self.features or os.path.join(self.data, DEFAULT_STORE_NAME)

    def to_dict(self) -> dict:
        """The settings as a JSON-ready dict (tuples as lists); a folder run's without :data:`SYNTHETIC_ONLY`."""
        skip = SYNTHETIC_ONLY if self.data is not None else ()
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if k not in skip}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A stored config from :meth:`to_dict`'s dict; ``ValueError`` naming unknown settings.

        A setting missing from ``d`` (a config saved before the setting existed) takes the value
        that such a run had, :data:`FORMER`, not today's default: a shipped model trained under the
        exponential schedule stays described as one. A folder run's :data:`SYNTHETIC_ONLY` take
        their defaults (an older folder run recorded the synthetic set's, which it never used).
        Paths are kept as stored (absolute since they are stored so; an older run's relative path
        is taken from the current folder).
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig settings {unknown}")
        if d.get("data") is not None:
            d = {k: v for k, v in d.items() if k not in SYNTHETIC_ONLY}
        cfg = cls(**{**{k: v for k, v in FORMER.items() if k not in d}, **d})
        cfg._stored = True
        return cfg


#: What a run whose stored config lacks a setting trained with: the settings added since the first
#: checkpoints, at the values every run had before them.
FORMER = {"schedule": "exponential", "patience": 0, "warmup": 0.3, "residual": "sum"}


def config_flags(cfg: TrainConfig) -> list:
    """The ``dsm-lite train`` flags that reproduce ``cfg``: one string per setting that differs
    from its default (``["--gamma 0.4", "--channels 8 8 8 4"]``)."""
    default = TrainConfig()
    flags = []
    for f in dataclasses.fields(TrainConfig):
        value = getattr(cfg, f.name)
        if value == getattr(default, f.name):
            continue
        flag = f"--{f.name.replace('_', '-')}"
        if isinstance(value, bool):                 # the command line's flag pair (--x / --no-x)
            flags.append(flag if value else f"--no-{flag[2:]}")
        else:
            flags.append(f"{flag} {' '.join(map(str, value)) if isinstance(value, tuple) else value}")
    return flags


def _attributes_section(cls) -> str:
    """The numpydoc Attributes section of ``cls``, from each field's type, default and help."""
    lines = ["", "    Attributes", "    ----------"]
    for f in dataclasses.fields(cls):
        text = f.metadata["help"][0].upper() + f.metadata["help"][1:] + "."
        lines += [f"    {f.name} : {f.type}, default {f.default!r}"]
        lines += textwrap.wrap(text, 100, initial_indent=" " * 8, subsequent_indent=" " * 8)
    return "\n".join(lines) + "\n"


TrainConfig.__doc__ += _attributes_section(TrainConfig)
