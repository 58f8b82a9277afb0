"""Latent codes of meshes and meshes of latent codes: the shipped models, their interface, and the
multi-frequency edits built on it.

Plain functions on arrays, so the tests call them without a browser: encode meshes to
``(z_low, z_high)``, decode codes to meshes (decoders, DR inverse, final assembly), move one band's
code along a direction while keeping the other (:func:`edit_band` with :func:`band_directions` or
:func:`latent_unit`), and interpolate two faces with separate weights for the bands
(:func:`interpolation_grid`, against :func:`vertex_interpolation`).

Used in: notebooks/04_vgae_training.ipynb, 05_multifrequency_editing.ipynb, 07_interpolation_and_conditioning.ipynb
"""

from __future__ import annotations

import warnings
from pathlib import Path
from dataclasses import dataclass

import numpy as np

from dsm_lite._checks import check_int, renamed, renamed_keywords
from dsm_lite.metrics import DAME_SCALE, dame_vertex_map
from dsm_lite.linear import PCA
from dsm_lite.mesh import Alignment, DsmLiteWarning, as_real_array, validate_vertices
from dsm_lite.model import MeshModel

__all__ = ["EDITOR_REFINE", "EDITOR_ANDERSON", "encode", "decode", "CodeRangeWarning", "FAR_OUTSIDE",
           "reconstruction_frame", "BANDS", "BandDirections", "band_directions", "code_directions", "latent_unit", "edit_band", "interpolate_codes",
           "interpolation_grid", "vertex_interpolation", "band_leakage", "band_change_ratio", "FaceEditor"]

#: DR refinement of the live editor (notebooks 05 and 07): 3 steps with Anderson mixing of memory 3
#: (``DeformationRepresentation.decode``'s ``anderson``) instead of the pipeline's 5 plain steps.
#: On the test faces' high band it leaves 2.15 % error against 1.98 % for 5 plain steps (and
#: 3.50 % for 3 plain ones) and costs two steps less; ``benchmarks/bench_editing.py`` times it.
EDITOR_REFINE, EDITOR_ANDERSON = 3, 3


def encode(model: MeshModel, P, aligned: bool = True):
    """Latent codes (z_low, z_high) of meshes, each (B, n_latent, c) float64.

    Parameters
    ----------
    model : MeshModel
    P : (B, n, 3) or (n, 3) real float array
        Meshes with the model's connectivity, B >= 1.
    aligned : bool
        Whether ``P`` is already in the model's aligned frame; if not, the model's stored
        alignment (its training mean and scale) is applied first (:meth:`MeshModel.align`).

    Returns
    -------
    z_low, z_high : (B, n_latent, c) float64 arrays, or (n_latent, c) for one mesh (n, 3)

    Raises
    ------
    ValueError
        For an empty stack, complex or non-finite coordinates, or a shape other than (n, 3) or
        (B, n, 3), naming the shape (and, for a complex array, its dtype).

    Notes
    -----
    The codes are the encoders' means (no sampling). A baseline model's single code is split into
    two halves of channels, which carry no frequency meaning.

    One code or a batch: every function of this module that takes codes takes either, as
    :func:`encode` returns them for one mesh or a stack, and answers in kind.
    """
    P = validate_vertices(P, "P")
    single = P.ndim == 2
    P = P[None] if single else P
    if len(P) == 0:
        raise ValueError(f"no meshes to encode: P has shape {P.shape}")
    if not aligned:
        P = model.align(P)
    z_low, z_high = model.encode(P)
    return (z_low[0], z_high[0]) if single else (z_low, z_high)


def _as_codes(z_low, z_high):
    """The module's one convention for codes: ``(z_low, z_high, single)``, both (B, n_latent, c)
    float64 arrays and whether they came as one code (n_latent, c) each.

    The code's size (n_latent, c) is the model's own and is checked where the network reads the
    codes; here only one code or a batch, and real numbers.
    """
    z_low, z_high = as_real_array(z_low, "z_low"), as_real_array(z_high, "z_high")
    if z_low.ndim not in (2, 3) or z_high.ndim != z_low.ndim:
        raise ValueError(f"z_low and z_high must both be one code (n_latent, c) or both a batch (B, n_latent, c), "
                         f"got shapes {z_low.shape} and {z_high.shape}")
    single = z_low.ndim == 2
    return (z_low[None], z_high[None], True) if single else (z_low, z_high, False)


class CodeRangeWarning(DsmLiteWarning):
    """Codes that lie far outside the range of a model's training codes: what they decode to is an
    extrapolation the model never trained on (see :func:`decode`)."""


#: How far outside the training codes' range, in widths of that range, an entry of a code may lie
#: before :func:`decode` warns.
FAR_OUTSIDE = 1.0


def _warn_far_outside(model, codes):
    """Warn (:class:`CodeRangeWarning`) if an entry of ``codes`` (a pair of (B, n_latent, c) arrays)
    lies more than :data:`FAR_OUTSIDE` widths outside the model's ``code_range``, when it has one."""
    code_range = getattr(model, "code_range", None)
    if code_range is None:
        return
    far = []
    for band, z in zip(BANDS, codes):
        low, high = (np.asarray(bound, dtype=np.float64) for bound in code_range[band])
        width = high - low
        # an entry the training codes never varied has no width of its own: the band's widest stands in
        width = np.where(width > 0, width, width.max())
        outside = np.maximum(low - z, z - high).clip(min=0)
        widths = np.divide(outside, width, out=np.where(outside > 0, np.inf, 0.0), where=width > 0)
        if widths.max() > FAR_OUTSIDE:
            b, vertex, channel = np.unravel_index(np.argmax(widths), widths.shape)
            far.append(f"the {band} band's by up to {widths.max():.3g} widths of its range (code {b}, latent "
                       f"vertex {vertex}, channel {channel})")
    if far:
        warnings.warn(f"codes lie far outside the range of the model's training codes: {'; '.join(far)}; the "
                      f"decoded meshes are extrapolations", CodeRangeWarning, stacklevel=3)


def decode(model: MeshModel, z_low, z_high, refine=None, anderson=0):
    """Meshes in the aligned frame from codes: both decoders, the band inverses, the final assembly.

    Parameters
    ----------
    model : MeshModel
    z_low, z_high : (B, n_latent, c) or (n_latent, c) float arrays
        Codes, as :func:`encode` returns them.
    refine : int, optional
        DR refinement steps (the pipeline's by default).
    anderson : int
        Anderson memory of the refinement (0: plain steps); the editor uses
        :data:`EDITOR_REFINE` steps with :data:`EDITOR_ANDERSON`.

    Returns
    -------
    P : (B, n, 3) or (n, 3) float64 array

    Warns
    -----
    CodeRangeWarning
        Where the model knows the range of its training codes (``model.code_range``, a dict band ->
        (low, high), each (n_latent, c)) and an entry of a code lies outside it by more than
        :data:`FAR_OUTSIDE` times the range's width there, naming the band and how far.
    """
    z_low, z_high, single = _as_codes(z_low, z_high)
    _warn_far_outside(model, (z_low, z_high))
    P = model.decode(z_low, z_high, refine=refine, anderson=anderson)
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
        face in the paper's units, x :data:`~dsm_lite.metrics.DAME_SCALE`
        (:func:`dsm_lite.metrics.dame_vertex_map`): what the live view colours.

    Used in: notebooks/04_vgae_training.ipynb (the live view's callback).
    """
    P = np.asarray(P, dtype=np.float64)
    i = int(round(float(index)))
    if not 0 <= i < len(P):
        raise ValueError(f"index must be in [0, {len(P) - 1}], got {index!r}")
    face = P[i]
    rec = model.reconstruct(face[None], refine=refine)[0]
    damage = dame_vertex_map(face, rec, model.faces) * DAME_SCALE
    zeros = np.zeros_like(damage)
    return np.stack([face, rec, rec]), np.stack([zeros, zeros, damage])


# --------------------------------------------------------------------------------------------
# editing: one band's code moved, the other kept

#: The two codes a model answers with, in the order ``encode`` returns them.
BANDS = ("low", "high")


def _band(band):
    if band not in BANDS:
        raise ValueError(f"band must be one of {BANDS}, got {band!r}")
    return BANDS.index(band)


@dataclass(frozen=True)
class BandDirections:
    """Principal directions of one band's codes over a set of meshes, by decreasing variance.

    ``mean`` (n_latent, c) is the codes' mean, ``directions`` (k, n_latent, c) orthonormal (as
    flattened vectors), ``std`` (k,) the codes' standard deviation along each.
    """

    band: str
    mean: np.ndarray
    directions: np.ndarray
    std: np.ndarray

    def __len__(self):
        return len(self.directions)

    def step(self, i, amount: float):
        """Direction ``i`` scaled to ``amount`` standard deviations of the codes along it."""
        i = check_int(i, "i", 0, len(self) - 1)
        return float(amount) * self.std[i] * self.directions[i]


def band_directions(model: MeshModel, P, band: str, n_directions: int | None = None) -> BandDirections:
    """Principal directions of one band's codes over meshes ``P`` (the training split, as a rule).

    Parameters
    ----------
    model : MeshModel
    P : (B, n, 3) float array
        Aligned meshes; B >= 2.
    band : {"low", "high"}
        Which code. For a baseline model, which half of its single code (``encode``'s Notes).
    n_directions : int, optional
        How many to keep (all ``min(B - 1, n_latent * c)`` by default).

    Returns
    -------
    BandDirections

    See Also
    --------
    code_directions : both bands from one encoding of ``P``.
    """
    _band(band)
    return code_directions(model, P, n_directions)[band]


def code_directions(model: MeshModel, P, n_directions: int | None = None) -> dict:
    """:func:`band_directions` for both bands, encoding ``P`` once: dict band -> BandDirections."""
    codes = encode(model, np.asarray(P, dtype=np.float64))
    if codes[0].ndim != 3 or len(codes[0]) < 2:
        raise ValueError(f"P must hold at least 2 meshes (B, n, 3), got shape {np.shape(P)}")
    return {band: _principal_directions(band, z, n_directions) for band, z in zip(BANDS, codes)}


def _principal_directions(band, codes, n_directions):
    X = codes.reshape(len(codes), -1)
    most = min(len(X) - 1, X.shape[1])
    n_directions = most if n_directions is None else check_int(n_directions, "n_directions", 1, most)
    pca = PCA(n_directions).fit(X)
    return BandDirections(band, pca.mean_.reshape(codes.shape[1:]), pca.components_.reshape((-1,) + codes.shape[1:]),
                          np.sqrt(pca.explained_variance_))


def latent_unit(z, vertex: int, channel: int):
    """The unit code with a one at latent ``vertex``, ``channel`` and zeros elsewhere, shaped like one code of ``z``."""
    shape = np.shape(z)[-2:]
    unit = np.zeros(shape)
    unit[check_int(vertex, "vertex", 0, shape[0] - 1), check_int(channel, "channel", 0, shape[1] - 1)] = 1.0
    return unit


def edit_band(z_low, z_high, band: str, delta):
    """Codes with ``delta`` added to one band's code and the other band's code unchanged.

    Parameters
    ----------
    z_low, z_high : (B, n_latent, c) or (n_latent, c) float arrays
        Codes, as :func:`encode` returns them.
    band : {"low", "high"}
        The band whose code moves.
    delta : (n_latent, c) float array
        One code's shape (for example ``BandDirections.step(i, amount)`` or
        ``amount * latent_unit(z, vertex, channel)``), added to every code of a batch.

    Returns
    -------
    z_low, z_high : new float64 arrays shaped like the codes given; decode them with :func:`decode`.
    """
    z_low, z_high, single = _as_codes(z_low, z_high)
    z = [z_low.copy(), z_high.copy()]
    k = _band(band)
    delta = np.asarray(delta, dtype=np.float64)
    if delta.shape != z[k].shape[-2:]:
        raise ValueError(f"delta must have one code's shape {z[k].shape[-2:]}, got {delta.shape}")
    if not np.isfinite(delta).all():
        raise ValueError("delta must be finite, got NaN or infinite entries")
    z[k] = z[k] + delta
    return (z[0][0], z[1][0]) if single else (z[0], z[1])


def interpolate_codes(codes_1, codes_2, alpha, beta):
    """``Z(α, β)``: the low band's code ``(1 - β) Z₁ˡ + β Z₂ˡ``, the high band's ``(1 - α) Z₁ʰ + α Z₂ʰ``.

    ``codes_1``, ``codes_2`` are ``(z_low, z_high)`` pairs as :func:`encode` returns them: one code
    (n_latent, c) each, or batches (B, n_latent, c) (one code against a batch is applied to every
    code of it); the answer is one code when both are. ``alpha`` weighs the high band (detail) and
    ``beta`` the low band (shape), as notebooks/07_interpolation_and_conditioning.ipynb sets out.
    Weights outside [0, 1] extrapolate.
    """
    (l1, h1, single_1), (l2, h2, single_2) = _as_codes(*codes_1), _as_codes(*codes_2)
    alpha, beta = float(alpha), float(beta)
    if not (np.isfinite(alpha) and np.isfinite(beta)):
        raise ValueError(f"alpha and beta must be finite, got {alpha!r}, {beta!r}")
    low, high = (1 - beta) * l1 + beta * l2, (1 - alpha) * h1 + alpha * h2
    return (low[0], high[0]) if single_1 and single_2 else (low, high)


def interpolation_grid(model: MeshModel, P_1, P_2, alphas, betas, refine=None, anderson=0):
    """Decoded meshes of ``Z(α, β)`` between two faces, one row per ``β`` (shape), one column per ``α`` (detail).

    Returns a (len(betas), len(alphas), n, 3) array in the aligned frame; the whole grid is
    decoded as one batch. See :func:`vertex_interpolation` for the comparison in vertex space.
    """
    codes_1, codes_2 = encode(model, P_1), encode(model, P_2)
    if codes_1[0].ndim != 2 or codes_2[0].ndim != 2:
        raise ValueError(f"P_1 and P_2 must be single meshes (n, 3), got {np.shape(P_1)} and {np.shape(P_2)}")
    alphas, betas = np.atleast_1d(np.asarray(alphas, dtype=np.float64)), np.atleast_1d(np.asarray(betas, dtype=np.float64))
    grid = [interpolate_codes(codes_1, codes_2, a, b) for b in betas for a in alphas]
    z_low, z_high = np.stack([g[0] for g in grid]), np.stack([g[1] for g in grid])
    P = decode(model, z_low, z_high, refine=refine, anderson=anderson)
    return P.reshape(len(betas), len(alphas), *P.shape[1:])


def vertex_interpolation(P_1, P_2, t):
    """Interpolation in vertex space, ``(1 - t) P_1 + t P_2``.

    Parameters
    ----------
    P_1, P_2 : (n, 3) float arrays
    t : float or (T,) float array

    Returns
    -------
    P : (n, 3) float64 array for a scalar ``t``, else (T, n, 3)
    """
    P_1, P_2 = np.asarray(P_1, dtype=np.float64), np.asarray(P_2, dtype=np.float64)
    if P_1.shape != P_2.shape:
        raise ValueError(f"P_1 and P_2 must have the same shape, got {P_1.shape} and {P_2.shape}")
    t = np.asarray(t, dtype=np.float64)
    return (1 - t[..., None, None]) * P_1 + t[..., None, None] * P_2


def band_leakage(model: MeshModel, z_low, z_high, band: str, delta, refine=None):
    """How much an edit of one band's code moves the *other* band of the decoded mesh.

    Decodes the codes before and after :func:`edit_band`, splits the change of each mesh into its
    low and high band with the model's eigenbasis (``basis.split``, linear), and returns, per mesh,
    the mass-weighted norm of the change in the band *not* edited over that in the band edited:
    0 is a perfectly separated edit, 1 an edit that moves both bands alike. (Both bands are
    synthesised: ``basis.energy_fractions`` would skip that but finds the high band's energy as a
    difference, which loses leakages below about 1e-8 to rounding.)

    Parameters
    ----------
    model : MeshModel
    z_low, z_high : (B, n_latent, c) or (n_latent, c) float arrays
        Codes, as :func:`encode` returns them.
    band : {"low", "high"}
        The band whose code is edited.
    delta : (n_latent, c) or (K, n_latent, c) float array
        The edit (as for :func:`edit_band`), or K edits, each applied to every code; the codes
        before the edits are decoded once and all edits in one batch.
    refine : int, optional
        DR refinement steps of the decoder.

    Returns
    -------
    ratio : (B,) or (K, B) float64 array; () or (K,) for one code

    Notes
    -----
    The final assembly puts the low decoder's output in the low band and the high decoder's in
    the high band, so the other band moves only through conditioning: the other decoder reading the
    edited code. With γ = 0 it reads none and the ratio is 0 (to rounding).
    """
    _band(band)
    z_low, z_high, single_code = _as_codes(z_low, z_high)
    delta = np.asarray(delta, dtype=np.float64)
    single_delta = delta.ndim == 2
    deltas = delta[None] if single_delta else delta
    edits = [edit_band(z_low, z_high, band, d) for d in deltas]
    B = len(z_low)
    decoded = decode(model, np.concatenate([z_low] + [e[0] for e in edits]),
                     np.concatenate([z_high] + [e[1] for e in edits]), refine=refine)
    before, after = decoded[:B], decoded[B:].reshape((len(deltas),) + decoded[:B].shape)
    ratio = band_change_ratio(model.basis, before, after, band)
    ratio = ratio[:, 0] if single_code else ratio
    return ratio[0] if single_delta else ratio


def band_change_ratio(basis, before, after, band: str):
    """The other band's share of a change of meshes: ``‖Δ_other‖_M / ‖Δ_band‖_M`` per mesh.

    Parameters
    ----------
    basis : SpectralBasis
        Splits the change ``after - before`` into its low and high band (``basis.split``).
    before, after : (..., n, 3) float arrays
        The meshes before and after an edit of ``band`` (broadcast against each other).
    band : {"low", "high"}
        The band the edit meant to move.

    Returns
    -------
    ratio : (...) float64 array
        :math:`\\lVert \\Delta_\\text{other}\\rVert_M / \\lVert \\Delta_\\text{band}\\rVert_M` with
        :math:`\\lVert X\\rVert_M^2 = \\sum_i m_i \\lVert x_i\\rVert^2` (see :func:`band_leakage`).
    """
    k = _band(band)
    parts = basis.split(np.asarray(after, dtype=np.float64) - np.asarray(before, dtype=np.float64))
    edited, other = np.sqrt(basis.inner(parts[k])), np.sqrt(basis.inner(parts[1 - k]))
    if np.any(edited == 0):
        raise ValueError("the edit does not move the band it edits (a zero delta?)")
    return other / edited


# --------------------------------------------------------------------------------------------
# an editing session: the state behind the multi-frequency editor


def _one_frame(frames, i):
    """Mesh ``i``'s transform of ``frames`` as an Alignment of its own (what ``to_input`` of one mesh needs)."""
    return Alignment(frames.rotations[i:i + 1], frames.centroids[i:i + 1], frames.scale, frames.mean)


class FaceEditor:
    """One editing session: a model, a starting face, and amounts along each band's principal directions.

    The state behind :func:`dsm_lite.viewer.band_editor`, kept here as plain arrays so that the
    tests drive it without a browser. Each band's code of the starting face is moved along the
    first ``n_directions`` principal directions of that band's codes over ``training_meshes``
    (:func:`band_directions`), by amounts in standard deviations of the codes along each.

    Parameters
    ----------
    models : dict of str -> MeshModel
        The models to switch between (for example the shipped ones, :func:`dsm_lite.pretrained.load_pretrained`),
        sharing one connectivity: equal ``model.faces`` and vertex count n. The first is selected.
    meshes : (B, n, 3) float array
        Aligned starting faces to choose from (in the models' frame, like ``prepare_data``'s).
    training_meshes : (T, n, 3) float array
        Aligned meshes (the training split, as a rule) whose codes give the principal directions,
        computed once per model and band on the model's first selection; T >= 2.
    n_directions : int
        Directions per band, in [1, T - 1] (and at most a code's size, checked on selection).
    refine : int, optional
        DR refinement steps of every decode; default: each model's own.
    face_names : list of B str, optional
        Names of the starting faces (default "face 0", "face 1", ...).
    anderson : int
        Anderson memory of that refinement (0: plain steps; :data:`EDITOR_ANDERSON` with
        ``refine=EDITOR_REFINE`` is what the notebooks' editor uses).
    frames : Alignment, optional
        Each starting face's own transform into the aligned frame (``model.alignment.align_new(raw)[1]``
        for faces aligned from raw meshes), so that :meth:`save` writes an edit where the raw mesh
        was; without it a saved face is only scaled back to the raw meshes' units.

    Attributes
    ----------
    models : dict of str -> MeshModel
    meshes : (B, n, 3) float64 array
    training_meshes : (T, n, 3) float64 array
    n_directions : int
    refine : int or None
    anderson : int
    face_names : list of B str

    Raises
    ------
    TypeError
        For the keywords of earlier versions, ``faces`` and ``training_faces`` (now ``meshes`` and
        ``training_meshes``: ``faces`` is the triangles everywhere else), naming the new one.

    Notes
    -----
    With amounts :math:`a_i` (low band) and :math:`b_i` (high band), principal directions
    :math:`d_i` and standard deviations :math:`\\sigma_i` of each band's codes, the edited codes of
    a starting face with codes :math:`(z_\\text{low}, z_\\text{high})` are

    .. math::
        z'_\\text{low} = z_\\text{low} + \\sum_i a_i \\sigma^\\text{low}_i d^\\text{low}_i, \\qquad
        z'_\\text{high} = z_\\text{high} + \\sum_i b_i \\sigma^\\text{high}_i d^\\text{high}_i,

    each sum the :meth:`BandDirections.step` of the amounts (:func:`edit_band` adds them). The
    codes of each (model, face) pair and their decoding (the reconstruction, all amounts zero) are
    computed once and cached; a change of amounts costs one decode, at the next :meth:`positions`
    or :meth:`change`, and none while all amounts are zero.

    Used in: notebooks/05_multifrequency_editing.ipynb
    """

    @renamed_keywords("FaceEditor", faces="meshes", training_faces="training_meshes")
    def __init__(self, models, meshes, training_meshes, n_directions=3, refine=None, face_names=None, anderson=0,
                 frames=None):
        if not isinstance(models, dict) or not models:
            raise ValueError(f"models must be a non-empty dict name -> MeshModel, got {models!r}")
        for name, model in models.items():
            if not isinstance(model, MeshModel):
                raise ValueError(f"models[{name!r}] must be a MeshModel, got {type(model).__name__}")
        names = list(models)
        first = models[names[0]]
        n = len(first.mean)
        for name in names[1:]:
            other = models[name]
            if len(other.mean) != n or not np.array_equal(other.faces, first.faces):
                counts = [(len(m.mean), len(m.faces)) for m in (first, other)]
                detail = ("the same counts but different triangles" if counts[0] == counts[1] else
                          "{} vertices and {} triangles against {} and {}".format(*counts[0], *counts[1]))
                raise ValueError(f"models must share one connectivity (model.faces and the vertex count), but "
                                 f"{names[0]!r} and {name!r} differ: {detail}")
        for name in names[1:]:
            other = models[name].alignment
            if not (np.isclose(other.scale, first.alignment.scale) and np.allclose(other.mean, first.alignment.mean)):
                raise ValueError(f"models must share one aligned frame (alignment scale and mean): {names[0]!r} has "
                                 f"scale {first.alignment.scale:.6g}, {name!r} {other.scale:.6g} (trained on other data?)")
        self.models = dict(models)
        self.meshes = self._meshes(meshes, "meshes", n, 1)
        self.training_meshes = self._meshes(training_meshes, "training_meshes", n, 2)
        self.n_directions = check_int(n_directions, "n_directions", 1, len(self.training_meshes) - 1)
        self.refine = None if refine is None else check_int(refine, "refine", 0)
        self.anderson = check_int(anderson, "anderson", 0)
        if face_names is None:
            face_names = [f"face {i}" for i in range(len(self.meshes))]
        elif isinstance(face_names, str) or len(face_names) != len(self.meshes):
            raise ValueError(f"face_names must hold one name per face ({len(self.meshes)}), got {face_names!r}")
        self.face_names = [str(name) for name in face_names]
        if frames is not None and len(frames.rotations) != len(self.meshes):
            raise ValueError(f"frames must hold one transform per face ({len(self.meshes)}), got {len(frames.rotations)}")
        self._frames = [None] * len(self.meshes) if frames is None else [_one_frame(frames, i) for i in range(len(self.meshes))]
        self._directions = {}   # (model name, band) -> BandDirections
        self._start = {}        # (model name, face index) -> (z_low, z_high, reconstruction)
        self._low, self._high = np.zeros(self.n_directions), np.zeros(self.n_directions)
        self._edited = None     # the decoded edit of the current state, until the state changes
        self._model_name, self._face_index = names[0], 0
        self.select()

    @staticmethod
    def _meshes(P, name, n, at_least):
        P = validate_vertices(P, name)
        if P.ndim != 3 or P.shape[1] != n or len(P) < at_least:
            raise ValueError(f"{name} must be a stack of at least {at_least} aligned meshes (B, {n}, 3) with the "
                             f"models' {n} vertices, got shape {P.shape}")
        return P

    @property
    def model_names(self) -> tuple:
        """The names of the models, in the order given."""
        return tuple(self.models)

    @property
    def model_name(self) -> str:
        """The name of the selected model."""
        return self._model_name

    @property
    def model(self) -> MeshModel:
        """The selected model."""
        return self.models[self._model_name]

    @property
    def face_index(self) -> int:
        """Which of ``meshes`` is the starting face."""
        return self._face_index

    @property
    def low(self) -> np.ndarray:
        """(n_directions,) float64 array: a copy of the low band's amounts, in standard deviations."""
        return self._low.copy()

    @property
    def high(self) -> np.ndarray:
        """(n_directions,) float64 array: a copy of the high band's amounts, in standard deviations."""
        return self._high.copy()

    def directions(self, band: str) -> BandDirections:
        """The selected model's principal directions of ``band``'s codes (``n_directions`` of them)."""
        return self._directions[(self._model_name, BANDS[_band(band)])]

    def select(self, model=None, face=None):
        """Switch the model and/or the starting face; the amounts are kept.

        Parameters
        ----------
        model : str, optional
            One of :attr:`model_names`; default: keep the selected one.
        face : int, optional
            Index into ``meshes``; default: keep the selected one.

        Notes
        -----
        The first selection of a model computes its principal directions (one encoding of
        ``training_meshes``); the first of a (model, face) pair encodes the face and decodes its
        reconstruction. Nothing changes if either raises.
        """
        name = self._model_name if model is None else model
        if name not in self.models:
            raise ValueError(f"model must be one of {self.model_names}, got {model!r}")
        index = self._face_index if face is None else check_int(face, "face", 0, len(self.meshes) - 1)
        chosen = self.models[name]
        if (name, BANDS[0]) not in self._directions:
            both = code_directions(chosen, self.training_meshes, self.n_directions)
            self._directions.update({(name, band): d for band, d in both.items()})
        if (name, index) not in self._start:
            z_low, z_high = encode(chosen, self.meshes[index])
            self._start[(name, index)] = (z_low, z_high, decode(chosen, z_low, z_high, refine=self.refine,
                                                                  anderson=self.anderson))
        self._model_name, self._face_index, self._edited = name, index, None

    def set_amounts(self, low=None, high=None):
        """Set the amounts of one band or both, in standard deviations along each direction.

        Parameters
        ----------
        low, high : (n_directions,) float array_like, optional
            New amounts of the low and the high band, by decreasing variance of the direction;
            None keeps that band's.
        """
        new = {}
        for band, amounts in (("low", low), ("high", high)):
            if amounts is None:
                continue
            a = as_real_array(amounts, band)
            if a.shape != (self.n_directions,):
                raise ValueError(f"{band} must hold one amount per direction, shape ({self.n_directions},), "
                                 f"got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{band} amounts must be finite, got {a}")
            new[band] = a.copy()
        self._low, self._high = new.get("low", self._low), new.get("high", self._high)
        if new:
            self._edited = None

    def reset(self):
        """All amounts back to zero: :meth:`positions` is the reconstruction again."""
        self.set_amounts(low=np.zeros(self.n_directions), high=np.zeros(self.n_directions))

    def start(self) -> np.ndarray:
        """(n, 3) float64 array: the starting face (aligned frame), as given."""
        return self.meshes[self._face_index].copy()

    def reconstruction(self) -> np.ndarray:
        """(n, 3) float64 array: the selected model's reconstruction of the starting face (all amounts zero)."""
        return self._start[(self._model_name, self._face_index)][2].copy()

    def _edit(self):
        if self._edited is None:
            z_low, z_high, reconstruction = self._start[(self._model_name, self._face_index)]
            if not (self._low.any() or self._high.any()):
                self._edited = reconstruction
            else:
                low, high = self.directions("low"), self.directions("high")
                z = edit_band(z_low, z_high, "low", np.tensordot(self._low * low.std, low.directions, axes=1))
                z = edit_band(*z, "high", np.tensordot(self._high * high.std, high.directions, axes=1))
                self._edited = decode(self.model, *z, refine=self.refine, anderson=self.anderson)
        return self._edited

    def positions(self) -> np.ndarray:
        """(n, 3) float64 array: the edited face in the aligned frame (the codes' edit, decoded)."""
        return self._edit().copy()

    def raw_positions(self) -> np.ndarray:
        """(n, 3) float64 array: the edited face in the frame of the mesh it started from: the
        alignment undone (:meth:`Alignment.to_input`) where the face's transform is known
        (``frames``, :meth:`open`), else only the scale, in the raw meshes' units."""
        frame = self._frames[self._face_index]
        return self._edit() / self.model.alignment.scale if frame is None else frame.to_input(self._edit()[None])[0]

    def open(self, path, name=None) -> int:
        """Load a mesh file as a new starting face and select it; returns its index.

        Parameters
        ----------
        path : str or Path
            An OBJ, PLY or OFF file (:func:`dsm_lite.mesh.load_mesh`) with the models' connectivity:
            the same vertex count and triangles (a user's scan for a model trained on their folder).
        name : str, optional
            Its name among the faces (default: the file's stem).

        Raises
        ------
        ValueError
            For a mesh of another connectivity, with both meshes' vertex and triangle counts.
        """
        from dsm_lite.mesh import load_mesh
        V, F = load_mesh(path)
        faces = self.model.faces
        if len(V) != len(self.meshes[0]) or not np.array_equal(F, faces):
            counts = (f"{len(V)} vertices and {len(F)} triangles" if (len(V), len(F)) != (len(self.meshes[0]), len(faces))
                      else "the same counts but other triangles")
            raise ValueError(f"{path} has {counts}; the models' connectivity has {len(self.meshes[0])} vertices and "
                             f"{len(faces)} triangles: only a mesh of that connectivity can be edited")
        aligned, frame = self.model.alignment.align_new(V)
        before = self.meshes
        self.meshes = np.concatenate([self.meshes, aligned[None]])
        self.face_names.append(str(name) if name is not None else Path(path).stem)
        self._frames.append(frame)
        try:
            self.select(face=len(self.meshes) - 1)
        except BaseException:                       # nothing added if the new face cannot be encoded
            self.meshes = before
            self.face_names.pop()
            self._frames.pop()
            raise
        return self._face_index

    def save(self, path) -> Path:
        """Write the edited face (:meth:`raw_positions`) with the models' triangles as OBJ or PLY
        (by the suffix; :func:`dsm_lite.mesh.save_mesh`, atomic); returns the path written."""
        from dsm_lite.mesh import save_mesh
        return save_mesh(path, self.raw_positions(), self.model.faces)

    def change(self, raw: bool = False) -> np.ndarray:
        """(n,) float64 array: how far each vertex of the edited face is from the reconstruction.

        Parameters
        ----------
        raw : bool
            In the raw meshes' units (millimetres for the synthetic faces), dividing the aligned
            frame's distances by the selected model's alignment scale; default: aligned units.
        """
        distance = np.linalg.norm(self._edit() - self._start[(self._model_name, self._face_index)][2], axis=1)
        return distance / self.model.alignment.scale if raw else distance


__getattr__ = renamed(__name__, {name: f"dsm_lite.pretrained.{name}"
                                 for name in ("load_pretrained", "PRETRAINED", "PRETRAINED_DIR")})
