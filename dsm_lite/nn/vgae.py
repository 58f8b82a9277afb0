"""A single-band variational graph autoencoder built from vcConv blocks on a template hierarchy.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import torch
from torch import nn

from dsm_lite._checks import check_int
from dsm_lite.nn.hierarchy import Hierarchy
from dsm_lite.nn.layers import MeshBlock

__all__ = ["VGAE", "kl_divergence", "check_batch", "PAPER_CHANNELS", "PAPER_BASIS"]

#: The paper's channels after the input: five encoder layers, the last giving the latent code.
PAPER_CHANNELS = (32, 64, 128, 128, 4)
#: Matrices in each layer's weight basis (paper: 35).
PAPER_BASIS = 35


def kl_divergence(mu, log_sigma):
    """KL(N(mu, sigma^2) || N(0, 1)), averaged over every latent entry.

    .. math::
        \\mathrm{KL} = \\operatorname{mean}\\bigl(-\\tfrac12 - \\log\\sigma + \\tfrac12\\mu^2
        + \\tfrac12\\sigma^2\\bigr),

    zero exactly at :math:`\\mu = 0, \\sigma = 1`. ``log_sigma`` is the log of the standard
    deviation, not of the variance.
    """
    return (-0.5 - log_sigma + 0.5 * mu ** 2 + 0.5 * torch.exp(2 * log_sigma)).mean()


def check_batch(x, n, c, name):
    """Refuse a batch that is not a (B, n, c) tensor of finite values, naming the problem."""
    if not torch.is_tensor(x) or x.ndim != 3 or tuple(x.shape[1:]) != (n, c):
        shape = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        raise ValueError(f"{name} must have shape (B, {n}, {c}), got {shape}")
    bad = ~torch.isfinite(x)
    if bad.any():
        where = [int(i) for i in torch.nonzero(bad)[0]]
        raise ValueError(f"{name} holds NaN or infinite values ({int(bad.sum())} entries, first at {where})")
    return x


class VGAE(nn.Module):
    """Encoder to (mu, log sigma) on the last level of a hierarchy, and a mirrored decoder.

    Parameters
    ----------
    hierarchy : Hierarchy
        Its number of levels is the number of pooling steps; one more block runs on the latent level.
    in_channels : int
        Feature channels per template vertex (3 for coordinates, 9 for DR).
    channels : sequence of int
        Output channels of the encoder blocks, ``len(hierarchy.levels) + 1`` of them; the last is
        the latent channel count. The decoder mirrors them.
    n_basis : int
        Basis matrices per layer.
    decoder_in : int, optional
        Channels of the code the decoder reads (``channels[-1]`` by default; the DSM model's
        decoders read both bands' codes).
    mix : float, optional
        Every block mixes its branches (:class:`~dsm_lite.nn.layers.MeshBlock`'s ``mix``).
    latent_identity : bool
        The latent-level blocks (the heads and the decoder's first) take the identity as their
        residual branch instead of a learnt average over the latent vertices (the default, as
        :class:`~dsm_lite.config.TrainConfig`'s ``residual="identity"``; False is the paper's
        pooled branch everywhere).

    Notes
    -----
    Encoder: one pooling block per level (in_channels -> channels[0] -> ... -> channels[-2]), then a
    block on the latent level that keeps its vertices, each reading all latent vertices within
    ``hierarchy.radius`` hops (with 8 latent vertices: all of them). That last block is doubled
    into a mean head and a log-standard-deviation head, initialised small (x0.1 and x0.01) so that
    training starts near the prior. Decoder, mirrored: a latent-level block (decoder_in ->
    channels[-2]), then one unpooling block per level, coarse to fine, the last to ``in_channels``
    with no activation. Every block has the residual branch of :class:`~dsm_lite.nn.layers.MeshBlock`.

    The paper lists five layers per encoder and four stride-2 poolings reach its 8 latent
    vertices; which layer keeps its resolution is not said. Here it is the latent-level one, not a
    full-resolution one: a full-resolution layer holds per-vertex coefficients for every template
    vertex (3,500 x 9 neighbours x 35 basis matrices = 1.1 million at one ring), and two of them
    per VGAE would double the model's size and step time. Shapes: features (B, n, c) in, codes (B, n_latent,
    channels[-1]) out, and back.
    """

    def __init__(self, hierarchy: Hierarchy, in_channels: int, channels=PAPER_CHANNELS,
                 n_basis: int = PAPER_BASIS, decoder_in: int | None = None, *, mix: float | None = None,
                 latent_identity: bool = True):
        super().__init__()
        levels = hierarchy.levels
        channels = tuple(check_int(c, "channels", 1) for c in channels)
        if len(channels) != len(levels) + 1:
            raise ValueError(f"channels needs {len(levels) + 1} entries for a hierarchy of "
                             f"{len(levels)} levels, got {channels}")
        in_channels = check_int(in_channels, "in_channels", 1)
        n_basis = check_int(n_basis, "n_basis", 1)
        decoder_in = channels[-1] if decoder_in is None else check_int(decoder_in, "decoder_in", 1)
        self.in_channels, self.channels, self.decoder_in = in_channels, channels, decoder_in
        self.n_vertices, self.n_latent = hierarchy.sizes[0], hierarchy.sizes[-1]
        latent = hierarchy.conv_neighbourhood(len(levels))

        widths = (in_channels,) + channels[:-1]                  # e.g. 3, 32, 64, 128, 128
        same = dict(mix=mix, identity=latent_identity)            # the latent-level blocks'
        self.encoder = nn.ModuleList(
            MeshBlock(lev.pool, lev.n_fine, c_in, c_out, n_basis, mix=mix)
            for lev, c_in, c_out in zip(levels, widths[:-1], widths[1:]))
        self.mu_head, self.log_sigma_head = (
            MeshBlock(latent, self.n_latent, channels[-2], channels[-1], n_basis, activation=False, **same)
            for _ in range(2))
        with torch.no_grad():        # start near the prior: small means, sigma near 1
            for head, scale in ((self.mu_head, 0.1), (self.log_sigma_head, 0.01)):
                for name, p in head.named_parameters():
                    if name != "rho":    # rho is normalised: scaling it would change nothing
                        p.mul_(scale)

        self.decoder = nn.ModuleList([MeshBlock(latent, self.n_latent, decoder_in, channels[-2], n_basis, **same)])
        back = widths[::-1]                                      # e.g. 128, 128, 64, 32, 3
        for i, (lev, c_in, c_out) in enumerate(zip(reversed(levels), back[:-1], back[1:])):
            last = i == len(levels) - 1
            self.decoder.append(MeshBlock(lev.unpool, lev.n_coarse, c_in, c_out, n_basis,
                                          activation=not last, mix=mix))

    def encode(self, features):
        """(mu, log_sigma), each (B, n_latent, channels[-1]), of features (B, n, in_channels)."""
        return self.encode_unchecked(check_batch(features, self.n_vertices, self.in_channels, "features"))

    def encode_unchecked(self, features):
        """:meth:`encode` without the input check, for the training step (whose features the
        trainer made itself: no check and no host synchronisation in the step)."""
        x = features.transpose(0, 1)
        for block in self.encoder:
            x = block(x)
        return self.mu_head(x).transpose(0, 1), self.log_sigma_head(x).transpose(0, 1)

    def decode(self, z):
        """Features (B, n, in_channels) from codes ``z`` (B, n_latent, decoder_in)."""
        return self.decode_unchecked(check_batch(z, self.n_latent, self.decoder_in, "z"))

    def decode_unchecked(self, z):
        """:meth:`decode` without the input check, for codes the model made itself (so that a NaN
        from a diverging network reaches the loss, where training reports it)."""
        x = z.transpose(0, 1)
        for block in self.decoder:
            x = block(x)
        return x.transpose(0, 1)

    @staticmethod
    def sample(mu, log_sigma, eps=None):
        """The reparameterised sample z = mu + sigma * eps with eps ~ N(0, 1) (gradients flow to both).

        ``eps`` (the shape of ``mu``) gives the standard-normal draws; torch's global stream draws
        them when it is None.
        """
        return mu + torch.exp(log_sigma) * (torch.randn_like(mu) if eps is None else eps)

    def forward(self, features, eps=None):
        """(reconstruction, mu, log_sigma): sample in training mode (with the draws ``eps``, as
        :meth:`sample`), the mean ``mu`` in eval mode."""
        mu, log_sigma = self.encode(features)
        z = self.sample(mu, log_sigma, eps) if self.training else mu
        return self.decode_unchecked(z), mu, log_sigma
