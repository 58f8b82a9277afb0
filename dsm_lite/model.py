"""The Deep Spectral Meshes network (two conditioned VGAEs) and the whole-mesh baseline.

Networks work on feature tensors (B, n, c); :class:`MeshModel` wraps a trained network with its
fitted feature pipeline and alignment, so that meshes go in and meshes come out.

The two networks share one interface, which the trainer and :class:`MeshModel` call without asking
which network they hold:

==============================================  =============================================
``Net.build(cfg, hierarchy, pipeline, rep)``    the untrained network of a :class:`~dsm_lite.config.TrainConfig`
``Net.fit_representation(cfg, pipeline, P)``    the representation of its inputs (None: the pipeline's bands)
``Net.inputs(pipeline, rep, P)``                its input tensors for aligned meshes (a tuple)
``net(*inputs, noise=None)``                    outputs and codes (a dict); ``noise``: the step's draws
``net.noise_shapes()``                          per-mesh shapes of those draws
``net.losses(inputs, outputs)``                 the optimisers' losses and their parts (a dict)
``net.bands()``                                 the parts each optimiser updates, by loss name
``net.l1_scales()``                             the de-normalisation scales of its ``l1_names``
``net.codes(*inputs)``                          the codes' means as (z_low, z_high)
``net.decode(z_low, z_high)``                   normalised features from codes (a tuple)
``Net.meshes(pipeline, rep, outputs, ...)``     meshes from those features
==============================================  =============================================

:data:`NETWORKS` maps a config's ``model`` name to its class.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dsm_lite._checks import renamed
from dsm_lite.features import BandPipeline, Representation, make_representation
from dsm_lite.mesh import Alignment
from dsm_lite.nn import PAPER_BASIS, PAPER_CHANNELS, VGAE, Hierarchy, build_hierarchy, check_batch, kl_divergence

__all__ = ["KL_WEIGHT", "NETWORKS", "DSMNet", "WholeMeshNet", "MeshModel", "build_network", "conditioning"]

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
        De-standardisation scale of the low-band features (``feature_scale`` of the low band's
        representation).
    high_scale : (c,) or (n, c) array
        De-normalisation scale of the high-band features (``NormalisedDR.feature_scale``).
    gamma : float
        Conditioning factor in [0, 1].
    channels, n_basis
        As for :class:`~dsm_lite.nn.VGAE`.
    high_channels : int
        Channels of the high band's features (9 for DR).
    **blocks
        The VGAEs' block options (``mix``, ``latent_identity``; :class:`~dsm_lite.nn.VGAE`).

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
    units) and :math:`\\varphi` = ``kl_weight`` (:data:`KL_WEIGHT` unless changed). Since each loss depends only on its own
    band's parameters, the sum can be back-propagated once and each band's optimiser stepped on
    its own gradients.
    """

    #: Its inputs are the pipeline's two bands, which a feature store (:mod:`dsm_lite.store`) holds.
    reads_band_features = True
    #: The L1 parts of :meth:`losses`, each in its band's de-normalised units.
    l1_names = ("l1_low", "l1_high")

    def __init__(self, hierarchy: Hierarchy, low_scale, high_scale, gamma: float = 1.0,
                 channels=PAPER_CHANNELS, n_basis: int = PAPER_BASIS, high_channels: int = 9, **blocks):
        super().__init__()
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.gamma = float(gamma)
        self.kl_weight = KL_WEIGHT
        code = 2 * channels[-1]
        self.low = VGAE(hierarchy, 3, channels, n_basis, decoder_in=code, **blocks)
        self.high = VGAE(hierarchy, high_channels, channels, n_basis, decoder_in=code, **blocks)
        self.register_buffer("low_scale", torch.as_tensor(np.asarray(low_scale), dtype=torch.float32))
        self.register_buffer("high_scale", torch.as_tensor(np.asarray(high_scale), dtype=torch.float32))

    @classmethod
    def build(cls, cfg, hierarchy: Hierarchy, pipeline: BandPipeline, representation=None) -> "DSMNet":
        """The untrained network of a config (its ``gamma``, ``channels``, ``n_basis``)."""
        return cls(hierarchy, pipeline.low_rep.feature_scale, pipeline.high_rep.feature_scale, gamma=cfg.gamma,
                   channels=cfg.channels, n_basis=cfg.n_basis, high_channels=pipeline.high_rep.n_channels,
                   **cfg.block_options)

    @staticmethod
    def fit_representation(cfg, pipeline: BandPipeline, P_train):
        """None: DSM reads the pipeline's two bands, not a representation of the whole mesh."""
        return None

    @staticmethod
    def inputs(pipeline: BandPipeline, representation, P):
        """(F_low, F_high), float32 tensors (B, n, 3) and (B, n, 9), of aligned meshes ``P`` (B, n, 3)."""
        return tuple(_to_tensor(f) for f in pipeline.encode(P))

    @staticmethod
    def meshes(pipeline: BandPipeline, representation, outputs, refine=None, anderson=0):
        """Meshes (B, n, 3) from normalised band features (F_low', F_high'): ``pipeline.decode``."""
        return pipeline.decode(*(_to_array(o) for o in outputs), refine=refine, anderson=anderson)

    def l1_scales(self):
        """The de-normalisation scales of the L1 parts (in :attr:`l1_names`' order): (low, high)."""
        return self.low_scale, self.high_scale

    def bands(self):
        """The two bands' networks by loss name, each updated by its own optimiser."""
        return {"low": self.low, "high": self.high}

    def codes(self, F_low, F_high):
        """(z_low, z_high), the codes' means, each (B, n_latent, channels[-1])."""
        return self.low.encode(F_low)[0], self.high.encode(F_high)[0]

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
        it torch's global stream draws them. The inputs are not checked: this is the training
        step, fed by the trainer's own features (:meth:`codes` is the checked entry point).
        """
        noise = noise or {}
        mu_l, ls_l = self.low.encode_unchecked(F_low)
        mu_h, ls_h = self.high.encode_unchecked(F_high)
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
        return {"low": l1_low + self.kl_weight * kl_low, "high": l1_high + self.kl_weight * kl_high,
                "l1_low": l1_low, "l1_high": l1_high, "kl_low": kl_low, "kl_high": kl_high}


class WholeMeshNet(nn.Module):
    """The baseline: one VGAE of the same design on features of the whole mesh.

    Its latent has ``2 * channels[-1]`` channels per latent vertex, as many numbers as DSM's two
    codes together (64 with 8 latent vertices: the paper's comparison). No conditioning dropout.
    Loss: :math:`\\operatorname{mean}|s(F - D(Z))| + \\varphi\\,\\mathrm{KL}`, with :math:`s` the
    representation's de-normalisation scale. Its code is split into two halves of channels
    (first half "low", second "high") wherever an interface expects two codes; the halves carry no
    frequency meaning.
    """

    reads_band_features = False
    l1_names = ("l1",)

    def __init__(self, hierarchy: Hierarchy, scale, in_channels: int = 3, channels=PAPER_CHANNELS,
                 n_basis: int = PAPER_BASIS, **blocks):
        super().__init__()
        wide = tuple(channels[:-1]) + (2 * channels[-1],)
        self.net = VGAE(hierarchy, in_channels, wide, n_basis, **blocks)
        self.half = channels[-1]
        self.kl_weight = KL_WEIGHT
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale), dtype=torch.float32))

    @classmethod
    def build(cls, cfg, hierarchy: Hierarchy, pipeline: BandPipeline, representation: Representation) -> "WholeMeshNet":
        """The untrained network of a config, on the features of ``representation``."""
        return cls(hierarchy, representation.feature_scale, representation.n_channels, cfg.channels, cfg.n_basis,
                   **cfg.block_options)

    @staticmethod
    def fit_representation(cfg, pipeline: BandPipeline, P_train) -> Representation:
        """The config's whole-mesh ``representation``, fitted on the aligned training meshes (B, n, 3)
        (the DR ones on the pipeline's mean, with its refinement and mass weights)."""
        return make_representation(cfg.representation, dr=pipeline.dr, refine=cfg.refine,
                                   weights=pipeline.basis.mass).fit(P_train)

    @staticmethod
    def inputs(pipeline, representation: Representation, P):
        """(F,), a float32 tensor (B, n, c), of aligned meshes ``P`` (B, n, 3)."""
        return (_to_tensor(representation.forward(P)),)

    @staticmethod
    def meshes(pipeline, representation: Representation, outputs, refine=None, anderson=0):
        """Meshes (B, n, 3) from normalised features (F',): ``representation.inverse``."""
        (F,) = outputs
        return representation.inverse(_to_array(F), refine=refine, anderson=anderson)

    def l1_scales(self):
        """The de-normalisation scale of the L1 part, as a one-tuple."""
        return (self.scale,)

    def bands(self):
        """The one network, under the name of its optimiser."""
        return {"whole": self.net}

    def codes(self, F):
        """(z_low, z_high): the code's mean (B, n_latent, 2 c) as two halves of channels, each
        (B, n_latent, c)."""
        mu = self.net.encode(F)[0]
        return mu[..., :self.half], mu[..., self.half:]

    def decode(self, z_low, z_high):
        """Normalised features (F',), (B, n, c), from the code's two halves z_low, z_high (B, n_latent, channels[-1])."""
        z_low = check_batch(z_low, self.net.n_latent, self.half, "z_low")
        z_high = check_batch(z_high, self.net.n_latent, self.half, "z_high")
        return (self.net.decode_unchecked(torch.cat([z_low, z_high], dim=-1)),)

    def noise_shapes(self):
        """Per-mesh shape of the random draws of one training step: the code's normal draws."""
        return {"eps": (self.net.n_latent, self.net.channels[-1])}

    def forward(self, F, noise=None):
        """Reconstruction and code: a dict with out, mu, log_sigma. ``noise`` optionally holds
        ``eps`` (B, n_latent, 2 c), the code's standard-normal draws (torch's stream without it).
        Unchecked, as :meth:`DSMNet.forward`."""
        mu, log_sigma = self.net.encode_unchecked(F)
        z = VGAE.sample(mu, log_sigma, (noise or {}).get("eps")) if self.training else mu
        return {"out": self.net.decode_unchecked(z), "mu": mu, "log_sigma": log_sigma}

    def losses(self, batch, out):
        """The loss {"whole": L} and its parts (class docstring)."""
        (F,) = batch
        l1 = _l1(F, out["out"], self.scale)
        kl = kl_divergence(out["mu"], out["log_sigma"])
        return {"whole": l1 + self.kl_weight * kl, "l1": l1, "kl": kl}


#: The networks by the name a :class:`~dsm_lite.config.TrainConfig`'s ``model`` gives.
NETWORKS = {"dsm": DSMNet, "baseline": WholeMeshNet}


def build_network(cfg, pipeline: BandPipeline, representation: Representation | None = None):
    """The untrained network of a :class:`~dsm_lite.config.TrainConfig` (``NETWORKS[cfg.model]``), on
    the hierarchy of the pipeline's template (``cfg.n_levels``, ``stride``, ``radius``, ``n_latent``).

    The weights come from ``cfg.seed``; torch's global random stream is left as it was.
    """
    hierarchy = build_hierarchy(pipeline.faces, pipeline.n_vertices, cfg.n_levels, stride=cfg.stride,
                                radius=cfg.radius, n_latent=cfg.n_latent)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return NETWORKS[cfg.model].build(cfg, hierarchy, pipeline, representation)


def _to_tensor(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def _to_array(t):
    return t.detach().double().numpy()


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
    code_range : dict or None
        Where the training set's codes lie: ``{"low": (lo, hi), "high": (lo, hi)}``, each an
        array shaped like one code (n_latent, channels[-1]) holding the element-wise minimum and
        maximum of that band's code means over the training meshes (from the checkpoint of a
        finished run, :func:`dsm_lite.checkpoint.model_from_checkpoint`); None where unknown (a
        model built in memory, a checkpoint written before it was recorded). Decoding reads it to
        warn about codes far outside it.

    Codes: ``encode`` gives (z_low, z_high), each (B, n_latent, channels[-1]) (the baseline's one
    code split in two halves), and ``decode`` takes them back to meshes (B, n, 3).
    """

    def __init__(self, net, pipeline: BandPipeline, alignment: Alignment,
                 representation: Representation | None = None, config=None, code_range: dict | None = None):
        self.net, self.pipeline, self.alignment = net.eval(), pipeline, alignment
        self.representation, self.config = representation, dict(config or {})
        self.code_range = code_range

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
        """The template's triangles (m, 3)."""
        return self.pipeline.faces

    @property
    def kind(self):
        """The config's ``model`` name ("dsm", "baseline"), for display."""
        return self.config.get("model")

    def align(self, P_raw):
        """Raw meshes (B, n, 3) or (n, 3) into the model's aligned frame (its training mean and scale)."""
        return self.alignment.align_new(P_raw)[0]

    def features(self, P):
        """Network inputs of aligned meshes (B, n, 3), as float32 tensors (a tuple)."""
        return self.net.inputs(self.pipeline, self.representation, P)

    def meshes(self, outputs, refine=None, anderson=0):
        """Meshes (B, n, 3) from the network's normalised feature outputs (a tuple of tensors);
        ``refine`` and ``anderson`` set the DR inverse's refinement (the pipeline's steps and plain
        mixing by default)."""
        return self.net.meshes(self.pipeline, self.representation, outputs, refine, anderson)

    @torch.no_grad()
    def encode(self, P):
        """(z_low, z_high) numpy arrays (B, n_latent, channels[-1]): the codes' means."""
        return tuple(_to_array(z) for z in self.net.codes(*self.features(P)))

    @torch.no_grad()
    def decode(self, z_low, z_high, refine=None, anderson=0):
        """Meshes (B, n, 3) from codes (B, n_latent, channels[-1]) each."""
        return self.meshes(self.net.decode(_to_tensor(z_low), _to_tensor(z_high)), refine, anderson)

    def reconstruct(self, P, refine=None, anderson=0):
        """Encode and decode aligned meshes (B, n, 3) through the codes' means."""
        return self.decode(*self.encode(P), refine=refine, anderson=anderson)


__getattr__ = renamed(__name__, {"network_inputs": "NETWORKS[cfg.model].inputs(pipeline, representation, P), "
                                                   "or MeshModel.features(P)"})
