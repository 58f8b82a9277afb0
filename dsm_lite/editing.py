"""Latent codes of meshes and meshes of latent codes: the shipped models and their interface.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dsm_lite.metrics import dame_vertex_map
from dsm_lite.model import MeshModel
from dsm_lite.train import load_model

__all__ = ["PRETRAINED", "PRETRAINED_DIR", "load_pretrained", "encode", "decode", "reconstruction_frame"]

#: Where the shipped models live (inside the package, so they install with it).
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
#: The shipped models: DSM with full and partial conditioning, and the standardised-Euclidean baseline.
PRETRAINED = ("dsm-gamma1.0", "dsm-gamma0.4", "baseline-euclidean-std")


def load_pretrained(name: str) -> MeshModel:
    """A shipped model by name (see :data:`PRETRAINED`), or any checkpoint by path.

    Raises
    ------
    FileNotFoundError
        For an unknown name (listing the shipped ones) or a missing file.
    """
    if name in PRETRAINED:
        path = PRETRAINED_DIR / f"{name}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"the shipped model {name!r} is not in {PRETRAINED_DIR} (train and "
                                    f"ship it as README.md's 'Shipped models' section says)")
        return load_model(path)
    path = Path(name)
    if path.suffix == ".pt" or path.is_dir() or path.exists():
        return load_model(path / "best.pt" if path.is_dir() else path)
    raise FileNotFoundError(f"{name!r} is neither a shipped model {PRETRAINED} nor a checkpoint path")


def encode(model: MeshModel, P, aligned: bool = True):
    """Latent codes (z_low, z_high) of meshes, each (B, n_latent, c) float64.

    Parameters
    ----------
    model : MeshModel
    P : (B, n, 3) or (n, 3) float array
        Meshes with the model's connectivity.
    aligned : bool
        Whether ``P`` is already in the model's aligned frame; if not, the model's stored
        alignment (its training mean and scale) is applied first (:meth:`MeshModel.align`).

    Notes
    -----
    The codes are the encoders' means (no sampling). A baseline model's single code is split into
    two halves of channels, which carry no frequency meaning.
    """
    P = np.asarray(P, dtype=np.float64)
    single = P.ndim == 2
    P = P[None] if single else P
    if not aligned:
        P = model.align(P)
    z_low, z_high = model.encode(P)
    return (z_low[0], z_high[0]) if single else (z_low, z_high)


def decode(model: MeshModel, z_low, z_high, refine=None):
    """Meshes (B, n, 3) in the aligned frame from codes (B, n_latent, c): decoders, DR inverse, assembly."""
    z_low, z_high = np.asarray(z_low), np.asarray(z_high)
    single = z_low.ndim == 2
    P = model.decode(z_low[None] if single else z_low, z_high[None] if single else z_high, refine=refine)
    return P[0] if single else P


def reconstruction_frame(model: MeshModel, P, index, refine=None):
    """What a reconstruction view shows for mesh ``index`` of ``P``: [face, reconstruction, DAME map].

    Parameters
    ----------
    model : MeshModel
    P : (B, n, 3) float array
        Aligned meshes.
    index : int or float
        Which mesh (a slider's value; rounded).
    refine : int, optional
        DR refinement steps of the decoder.

    Returns
    -------
    meshes : (3, n, 3) float64 array
        The face, its reconstruction, and the reconstruction again (to carry the map).
    scalars : (3, n) float64 array
        Zero on the first two; on the third the per-vertex DAME of the reconstruction against the
        face, x 1e2 (:func:`dsm_lite.metrics.dame_vertex_map`).

    Used in: notebooks/04_vgae_training.ipynb (the live view's callback).
    """
    P = np.asarray(P, dtype=np.float64)
    i = int(round(float(index)))
    if not 0 <= i < len(P):
        raise ValueError(f"index must be in [0, {len(P) - 1}], got {index!r}")
    face = P[i]
    rec = model.reconstruct(face[None], refine=refine)[0]
    damage = dame_vertex_map(face, rec, model.faces) * 1e2
    zeros = np.zeros_like(damage)
    return np.stack([face, rec, rec]), np.stack([zeros, zeros, damage])
