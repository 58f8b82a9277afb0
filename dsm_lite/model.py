"""The Deep Spectral Meshes network (two conditioned VGAEs) and the whole-mesh baseline.

Networks work on feature tensors (B, n, c); :class:`MeshModel` wraps a trained network with its
fitted feature pipeline and alignment, so that meshes go in and meshes come out.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dsm_lite.features import BandPipeline, DRFeatures, Representation
from dsm_lite.mesh import Alignment
from dsm_lite.nn import PAPER_BASIS, PAPER_CHANNELS, VGAE, Hierarchy, kl_divergence
from dsm_lite.nn.vgae import check_batch

__all__ = ["KL_WEIGHT", "DSMNet", "WholeMeshNet", "MeshModel", "conditioning", "network_inputs"]

#: phi, the KL weight of both losses (paper: 1e-6). The L1 term is a *mean* over vertices,
#: channels and meshes and the KL a mean over latent entries, so phi weighs two averages.
KL_WEIGHT = 1e-6


def conditioning(z, gamma: float, training: bool, uniform=None):
    """The conditioning dropout on the other band's code: keep each entry with probability gamma.

    Kept entries are scaled by 1/gamma (inverted dropout, as ``torch.nn.functional.dropout``), so a
    decoder sees codes of the same expected size in training and at test time, when nothing is
    dropped. The paper calls this a dropout layer and does not say whether it rescales.
    ``gamma = 1`` keeps everything (full conditioning); ``gamma = 0`` zeroes everything, at test
    time too: a decoder that never saw the other band's code in training must not read it later
    through weights that training never touched.

    ``uniform`` (the shape of ``z``, draws from U[0, 1)) decides which entries are kept in training
    (``uniform < gamma``); torch's global stream decides when it is None.
    """
    if gamma <= 0.0:
        return torch.zeros_like(z)
    if not training or gamma >= 1.0:
        return z
    if uniform is None:
        return torch.nn.functional.dropout(z, p=1.0 - gamma, training=True)
    return z * (uniform < gamma).to(z.dtype) / gamma


def _l1(target, output, scale):
    """Mean absolute error after de-normalising both sides: mean(|target - output| * scale)."""
    return ((target - output).abs() * scale).mean()


class DSMNet(nn.Module):
    """Two VGAEs, low band and high band, whose decoders both read the two codes.

    Parameters
    ----------
    hierarchy : Hierarchy
    low_scale : (n, 3) array
        De-standardisation scale of the low-band features (``StandardisedEuclidean.scale``).
    high_scale : (c,) or (n, c) array
        De-normalisation scale of the high-band features (``NormalisedDR.half_range``).
    gamma : float
        Conditioning factor in [0, 1].
    channels, n_basis
        As for :class:`~dsm_lite.nn.VGAE`.

    Notes
    -----
    :math:`Z = [Z_\\text{high} \\mid Z_\\text{low}]` (channels), sampled :math:`Z = \\mu + \\sigma
    \\varepsilon` in training and :math:`Z = \\mu` in eval mode. In training each decoder reads its
    own band's code as sampled and the other band's code *detached* (no gradient reaches the other
    encoder) and through :func:`conditioning`. Losses, one per band, each a mean:

    .. math::
        L_\\text{low} = \\operatorname{mean}|s_\\text{low}(F_\\text{low} - D_\\text{low}(Z))|
        + \\varphi\\,\\mathrm{KL}_\\text{low}, \\qquad
        L_\\text{high} = \\operatorname{mean}|s_\\text{high}(F_\\text{high} - D_\\text{high}(Z))|
        + \\varphi\\,\\mathrm{KL}_\\text{high},

    with :math:`s` the de-normalisation scales (so the L1 is in aligned-frame units and raw DR
    units) and :math:`\\varphi` = :data:`KL_WEIGHT`. Since each loss depends only on its own
    band's parameters, the sum can be back-propagated once and each band's optimiser stepped on
    its own gradients.
    """

    kind = "dsm"

    def __init__(self, hierarchy: Hierarchy, low_scale, high_scale, gamma: float = 1.0,
                 channels=PAPER_CHANNELS, n_basis: int = PAPER_BASIS, high_channels: int = 9):
        super().__init__()
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.gamma = float(gamma)
        code = 2 * channels[-1]
        self.low = VGAE(hierarchy, 3, channels, n_basis, decoder_in=code)
        self.high = VGAE(hierarchy, high_channels, channels, n_basis, decoder_in=code)
        self.register_buffer("low_scale", torch.as_tensor(np.asarray(low_scale), dtype=torch.float32))
        self.register_buffer("high_scale", torch.as_tensor(np.asarray(high_scale), dtype=torch.float32))

    def bands(self):
        """The two bands' networks by name, each updated by its own optimiser."""
        return {"low": self.low, "high": self.high}

    def encode(self, F_low, F_high):
        """(mu_low, log_sigma_low, mu_high, log_sigma_high), each (B, n_latent, channels[-1])."""
        return (*self.low.encode(F_low), *self.high.encode(F_high))

    def decode(self, z_low, z_high):
        """Normalised features (F_low', F_high') from the codes z_low, z_high (B, n_latent, c) each.

        Eval semantics: nothing is dropped (but with gamma = 0 a decoder never reads the other
        band's code, as in training).
        """
        c = self.low.channels[-1]
        z_low = check_batch(z_low, self.low.n_latent, c, "z_low")
        z_high = check_batch(z_high, self.high.n_latent, c, "z_high")
        if z_low.shape[0] != z_high.shape[0]:
            raise ValueError(f"z_low and z_high must hold the same number of codes, got {z_low.shape[0]} "
                             f"and {z_high.shape[0]}")
        out_low = self.low.decode_unchecked(torch.cat([conditioning(z_high, self.gamma, False), z_low], dim=-1))
        out_high = self.high.decode_unchecked(torch.cat([z_high, conditioning(z_low, self.gamma, False)], dim=-1))
        return out_low, out_high

    def noise_shapes(self):
        """Per-mesh shapes of the random draws of one training step (the keys of ``forward``'s
        ``noise``): the two codes' normal draws and the two dropout masks' uniform draws."""
        shape = (self.low.n_latent, self.low.channels[-1])
        return {"eps_low": shape, "eps_high": shape, "keep_low": shape, "keep_high": shape}

    def forward(self, F_low, F_high, noise=None):
        """Reconstructions and codes: a dict with out_low, out_high, mu_*, log_sigma_*.

        ``noise`` optionally holds the training step's random draws, each (B, n_latent, c):
        ``eps_low``/``eps_high`` standard normal (the codes' samples), ``keep_low``/``keep_high``
        uniform on [0, 1) (the conditioning dropout of each code, :func:`conditioning`). Without
        it torch's global stream draws them.
        """
        noise = noise or {}
        mu_l, ls_l, mu_h, ls_h = self.encode(F_low, F_high)
        z_l = VGAE.sample(mu_l, ls_l, noise.get("eps_low")) if self.training else mu_l
        z_h = VGAE.sample(mu_h, ls_h, noise.get("eps_high")) if self.training else mu_h
        other_h = conditioning(z_h.detach(), self.gamma, self.training, noise.get("keep_high"))
        other_l = conditioning(z_l.detach(), self.gamma, self.training, noise.get("keep_low"))
        out_low = self.low.decode_unchecked(torch.cat([other_h, z_l], dim=-1))
        out_high = self.high.decode_unchecked(torch.cat([z_h, other_l], dim=-1))
        return {"out_low": out_low, "out_high": out_high, "mu_low": mu_l, "log_sigma_low": ls_l,
                "mu_high": mu_h, "log_sigma_high": ls_h}

    def losses(self, batch, out):
        """Per-band losses {"low": L_low, "high": L_high} and their parts (class Notes)."""
        F_low, F_high = batch
        l1_low = _l1(F_low, out["out_low"], self.low_scale)
        l1_high = _l1(F_high, out["out_high"], self.high_scale)
        kl_low = kl_divergence(out["mu_low"], out["log_sigma_low"])
        kl_high = kl_divergence(out["mu_high"], out["log_sigma_high"])
        return {"low": l1_low + KL_WEIGHT * kl_low, "high": l1_high + KL_WEIGHT * kl_high,
                "l1_low": l1_low, "l1_high": l1_high, "kl_low": kl_low, "kl_high": kl_high}

    def split_code(self, mu_low, mu_high):
        """The two codes as (z_low, z_high), each (B, n_latent, channels[-1])."""
        return mu_low, mu_high


class WholeMeshNet(nn.Module):
    """The baseline: one VGAE of the same design on features of the whole mesh.

    Its latent has ``2 * channels[-1]`` channels per latent vertex, as many numbers as DSM's two
    codes together (64 with 8 latent vertices: the paper's comparison). No conditioning dropout.
    Loss: :math:`\\operatorname{mean}|s(F - D(Z))| + \\varphi\\,\\mathrm{KL}`, with :math:`s` the
    representation's de-normalisation scale. Its code is split into two halves of channels
    (first half "low", second "high") wherever an interface expects two codes; the halves carry no
    frequency meaning.
    """

    kind = "baseline"

    def __init__(self, hierarchy: Hierarchy, scale, in_channels: int = 3, channels=PAPER_CHANNELS,
                 n_basis: int = PAPER_BASIS):
        super().__init__()
        wide = tuple(channels[:-1]) + (2 * channels[-1],)
        self.net = VGAE(hierarchy, in_channels, wide, n_basis)
        self.half = channels[-1]
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale), dtype=torch.float32))

    def bands(self):
        """The one network, under the name of its optimiser."""
        return {"whole": self.net}

    def encode(self, F):
        """(mu, log_sigma), each (B, n_latent, 2 * channels[-1]), of features F (B, n, c)."""
        return self.net.encode(F)

    def decode(self, z_low, z_high):
        """Normalised features (B, n, c) from the code's two halves z_low, z_high (B, n_latent, channels[-1])."""
        z_low = check_batch(z_low, self.net.n_latent, self.half, "z_low")
        z_high = check_batch(z_high, self.net.n_latent, self.half, "z_high")
        return self.net.decode_unchecked(torch.cat([z_low, z_high], dim=-1))

    def noise_shapes(self):
        """Per-mesh shape of the random draws of one training step: the code's normal draws."""
        return {"eps": (self.net.n_latent, self.net.channels[-1])}

    def forward(self, F, noise=None):
        """Reconstruction and code: a dict with out, mu, log_sigma. ``noise`` optionally holds
        ``eps`` (B, n_latent, 2 c), the code's standard-normal draws (torch's stream without it)."""
        out, mu, log_sigma = self.net(F, (noise or {}).get("eps"))
        return {"out": out, "mu": mu, "log_sigma": log_sigma}

    def losses(self, batch, out):
        (F,) = batch
        l1 = _l1(F, out["out"], self.scale)
        kl = kl_divergence(out["mu"], out["log_sigma"])
        return {"whole": l1 + KL_WEIGHT * kl, "l1": l1, "kl": kl}

    def split_code(self, mu):
        """The code (B, n_latent, 2 c) as two halves of channels (z_low, z_high), each (B, n_latent, c)."""
        return mu[..., :self.half], mu[..., self.half:]


def _to_tensor(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def network_inputs(kind: str, pipeline: BandPipeline, representation, P):
    """The network's input tensors for aligned meshes ``P`` (B, n, 3), float32, as a tuple.

    DSM: (F_low, F_high) from the band pipeline; the baseline: (F,) from its whole-mesh
    representation.
    """
    if kind == "dsm":
        return tuple(_to_tensor(f) for f in pipeline.encode(P))
    return (_to_tensor(representation.forward(P)),)


class MeshModel:
    """A trained network with everything needed to go from meshes to codes and back.

    Attributes
    ----------
    net : DSMNet or WholeMeshNet
    pipeline : BandPipeline
        Fitted on the training split: its mean, eigenbasis and the representations (DSM uses both
        bands; the baseline uses the mean and basis only, for :attr:`basis`).
    representation : Representation or None
        The baseline's whole-mesh representation (None for DSM).
    alignment : Alignment
        The training alignment: mean and scale of the aligned frame.
    config : dict
        The training configuration it came from.

    Codes: ``encode`` gives (z_low, z_high), each (B, n_latent, channels[-1]) (the baseline's one
    code split in two halves), and ``decode`` takes them back to meshes (B, n, 3).
    """

    def __init__(self, net, pipeline: BandPipeline, alignment: Alignment,
                 representation: Representation | None = None, config=None):
        self.net, self.pipeline, self.alignment = net.eval(), pipeline, alignment
        self.representation, self.config = representation, dict(config or {})

    @property
    def mean(self):
        """The training mean face (n, 3), aligned frame."""
        return self.pipeline.mean

    @property
    def basis(self):
        """The :class:`~dsm_lite.spectral.SpectralBasis` of the mean."""
        return self.pipeline.basis

    @property
    def faces(self):
        return self.pipeline.faces

    @property
    def kind(self):
        return self.net.kind

    def align(self, P_raw):
        """Raw meshes (B, n, 3) or (n, 3) into the model's aligned frame (its training mean and scale)."""
        return self.alignment.align_new(P_raw)[0]

    def features(self, P):
        """Network inputs of aligned meshes (B, n, 3), as float32 tensors (a tuple)."""
        return network_inputs(self.kind, self.pipeline, self.representation, P)

    def meshes(self, outputs, refine=None, anderson=0):
        """Meshes (B, n, 3) from the network's normalised feature outputs (a tuple of tensors);
        ``refine`` and ``anderson`` set the DR inverse's refinement (the pipeline's steps and plain
        mixing by default)."""
        arrays = [o.detach().double().numpy() for o in outputs]
        if self.kind == "dsm":
            return self.pipeline.decode(*arrays, refine=refine, anderson=anderson)
        rep = self.representation
        if isinstance(rep, DRFeatures):
            return rep.inverse(arrays[0], refine=self.pipeline.refine if refine is None else refine, anderson=anderson)
        return rep.inverse(arrays[0])

    @torch.no_grad()
    def encode(self, P):
        """(z_low, z_high) numpy arrays (B, n_latent, channels[-1]): the codes' means."""
        mus = self.net.encode(*self.features(P))
        mus = mus[0::2]                                   # drop the log sigmas
        return tuple(m.numpy().astype(np.float64) for m in self.net.split_code(*mus))

    @torch.no_grad()
    def decode(self, z_low, z_high, refine=None, anderson=0):
        """Meshes (B, n, 3) from codes (B, n_latent, channels[-1]) each."""
        out = self.net.decode(_to_tensor(z_low), _to_tensor(z_high))
        return self.meshes(out if isinstance(out, tuple) else (out,), refine, anderson)

    def reconstruct(self, P, refine=None, anderson=0):
        """Encode and decode aligned meshes (B, n, 3) through the codes' means."""
        return self.decode(*self.encode(P), refine=refine, anderson=anderson)
