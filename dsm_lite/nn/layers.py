"""Spatially varying mesh convolution (vcConv), with pooling, unpooling and the residual branch.

Tensors are *vertex-major*: ``x`` has shape (n, B, c), vertices first, so that gathering the
neighbours of every vertex is one ``index_select`` on a contiguous first axis and every weight
product is a plain matrix product over the (vertex, mesh) rows.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

__all__ = ["gather", "VcConv", "MeshBlock"]


class _Gather(torch.autograd.Function):
    """``x[index]`` along the first axis, whose backward is one ``index_add_``.

    ``torch.index_select``'s own backward is much slower on the CPU for the repeated indices a
    neighbourhood table holds (measured 26x in a prototype); a scatter-add is what it computes.
    """

    @staticmethod
    def forward(ctx, x, index):
        ctx.save_for_backward(index)
        ctx.n = x.shape[0]
        return x.index_select(0, index)

    @staticmethod
    def backward(ctx, grad):
        (index,) = ctx.saved_tensors
        out = grad.new_zeros((ctx.n,) + grad.shape[1:])
        out.index_add_(0, index, grad)
        return out, None


def gather(x, index):
    """Rows ``x[index]`` of a tensor (n, ...) for a 1-D int64 ``index``, with a fast backward."""
    return _Gather.apply(x, index)


def _cached(module, name, tensors, compute):
    """``compute()``, reused while no gradient is recorded and ``tensors`` are unchanged.

    Inference (an editor decoding on every slider move) recomputes tensors that depend only on
    parameters: masked coefficients, their in-major gather, normalised residual weights. Under
    ``torch.no_grad`` the result is kept on the module, keyed on each tensor's storage and version
    counter, which every in-place change (an optimiser step, ``load_state_dict``) and every
    ``.to()`` / ``.double()`` changes. With gradients enabled nothing is cached.
    """
    if torch.is_grad_enabled():
        return compute()
    key = tuple((t.data_ptr(), t._version, t.dtype) for t in tensors)
    cache = module.__dict__.setdefault("_inference_cache", {})
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        hit = cache[name] = (key, compute())
    return hit[1]


def _pad_vertex(x):
    """Append the zero vertex that padded neighbourhood slots point to: (n, B, c) -> (n + 1, B, c)."""
    return torch.cat([x, x.new_zeros((1,) + x.shape[1:])], dim=0)


class VcConv(nn.Module):
    """Spatially varying convolution from ``n_in`` vertices to ``n_out`` vertices.

    Parameters
    ----------
    neighbourhood : (n_out, K) int array
        Input vertices each output vertex reads, padded with ``n_in``.
    n_in : int
        Input vertex count.
    in_channels, out_channels : int
    n_basis : int
        Matrices in the shared weight basis.
    order : {"auto", "gather", "scatter"}
        Evaluation order (same result): ``"gather"`` sums each output vertex's neighbours per basis
        matrix and then applies the stacked basis in one product; ``"scatter"`` applies every basis
        matrix at the input side, mixes per (output, neighbour) pair and scatter-adds the pairs into
        the outputs. ``"auto"`` picks the one with fewer multiply-adds (gather for pooling, scatter
        for unpooling and narrow outputs).

    Notes
    -----
    For output vertex :math:`p` with neighbours :math:`q_{p,s}` (slot :math:`s`),

    .. math::
        y_p = \\sum_s \\sum_{b=1}^{n_\\text{basis}} c_{p s b}\\, W_b\\, x_{q_{p,s}} + \\beta_p,

    with a basis :math:`W_b` (in x out) shared by all vertices, coefficients :math:`c_{psb}` per
    output vertex and slot (zero on padded slots), and a bias :math:`\\beta_p` per output vertex. No
    normalisation by neighbourhood size. Shapes: ``x`` (n_in, B, in_channels) ->
    (n_out, B, out_channels).
    """

    def __init__(self, neighbourhood, n_in, in_channels, out_channels, n_basis=35, order="auto"):
        super().__init__()
        nbr = np.asarray(neighbourhood, dtype=np.int64)
        if nbr.ndim != 2 or nbr.min() < 0 or nbr.max() > n_in:
            raise ValueError(f"neighbourhood must be an (n_out, K) table of indices in [0, {n_in}], "
                             f"got shape {nbr.shape}")
        if order not in ("auto", "gather", "scatter"):
            raise ValueError(f"order must be 'auto', 'gather' or 'scatter', got {order!r}")
        self.n_in, self.n_out, self.K = int(n_in), nbr.shape[0], nbr.shape[1]
        self.in_channels, self.out_channels, self.n_basis = in_channels, out_channels, n_basis
        mask = nbr < n_in
        self.register_buffer("neighbourhood", torch.from_numpy(nbr), persistent=False)
        self.register_buffer("mask", torch.from_numpy(mask.astype(np.float32))[..., None],
                             persistent=False)
        # The in-major table of the same pairs, for the scatter order: input q's pairs, padded.
        pairs_out, pairs_slot = np.nonzero(mask)
        pairs_in = nbr[pairs_out, pairs_slot]
        order_in = np.argsort(pairs_in, kind="stable")
        counts = np.bincount(pairs_in, minlength=self.n_in)
        width = max(int(counts.max()), 1) if counts.size else 1
        rank = np.arange(order_in.size) - np.repeat(np.cumsum(counts) - counts, counts)
        flat = np.full((self.n_in, width), self.n_out * self.K, dtype=np.int64)   # a zero slot
        target = np.full((self.n_in, width), self.n_out, dtype=np.int64)          # a dropped row
        flat[pairs_in[order_in], rank] = pairs_out[order_in] * self.K + pairs_slot[order_in]
        target[pairs_in[order_in], rank] = pairs_out[order_in]
        self.register_buffer("pair_coefficient", torch.from_numpy(flat.ravel()), persistent=False)
        self.register_buffer("pair_target", torch.from_numpy(target.ravel()), persistent=False)
        self.in_width = width
        n_pairs = int(mask.sum())
        gather_cost = n_pairs * in_channels * n_basis + self.n_out * n_basis * in_channels * out_channels
        scatter_cost = self.n_in * in_channels * n_basis * out_channels + self.n_in * width * n_basis * out_channels
        self.order = order if order != "auto" else ("gather" if gather_cost <= scatter_cost else "scatter")

        valid = mask.sum(axis=1).clip(1)
        self.weight = nn.Parameter(torch.randn(n_basis, in_channels, out_channels) / math.sqrt(in_channels))
        coeff = torch.randn(self.n_out, self.K, n_basis) / torch.from_numpy(np.sqrt(valid * n_basis)).float()[:, None, None]
        self.coefficients = nn.Parameter(coeff * self.mask)
        self.bias = nn.Parameter(torch.zeros(self.n_out, out_channels))

    def extra_repr(self):
        return (f"{self.n_in} -> {self.n_out} vertices, {self.in_channels} -> {self.out_channels} "
                f"channels, K={self.K}, n_basis={self.n_basis}, order={self.order!r}")

    def masked_coefficients(self):
        """The coefficients with padded slots zeroed: (n_out, K, n_basis)."""
        return self.coefficients * self.mask

    def forward(self, x, gathered=None):
        """Apply the layer to ``x`` (n_in, B, in_channels); returns (n_out, B, out_channels).

        ``gathered``, the neighbour rows ``x_pad[neighbourhood]`` as (n_out, K, B, in_channels),
        may be passed when the caller has them (the residual branch reuses them).
        """
        B = x.shape[1]
        c = _cached(self, "c", (self.coefficients, self.mask), self.masked_coefficients)
        if self.order == "gather":
            if gathered is None:
                gathered = self.gather_neighbours(x)
            # (n_out, n_basis, K) @ (n_out, K, B * in) -> per basis matrix, the weighted neighbour sum
            mixed = torch.bmm(c.transpose(1, 2), gathered.reshape(self.n_out, self.K, -1))
            mixed = mixed.view(self.n_out, self.n_basis, B, self.in_channels).permute(0, 2, 1, 3)
            y = mixed.reshape(self.n_out * B, -1) @ self.weight.reshape(-1, self.out_channels)
            y = y.view(self.n_out, B, self.out_channels)
        else:
            # every basis matrix applied at the input side: (n_in, n_basis, B * out)
            basis = (x.reshape(-1, self.in_channels) @ self.weight.permute(1, 0, 2).reshape(self.in_channels, -1))
            basis = basis.view(self.n_in, B, self.n_basis, self.out_channels).permute(0, 2, 1, 3)
            basis = basis.reshape(self.n_in, self.n_basis, B * self.out_channels)
            def in_major():
                c_flat = torch.cat([c.reshape(-1, self.n_basis), c.new_zeros(1, self.n_basis)])
                return gather(c_flat, self.pair_coefficient).view(self.n_in, self.in_width, self.n_basis)
            c_in = _cached(self, "c_in", (self.coefficients, self.mask), in_major)
            pairs = torch.bmm(c_in, basis).view(-1, B, self.out_channels)
            y = x.new_zeros(self.n_out + 1, B, self.out_channels)
            y.index_add_(0, self.pair_target, pairs)
            y = y[:-1]
        return y + self.bias[:, None, :]

    def gather_neighbours(self, x):
        """``x_pad[neighbourhood]``: (n_out, K, B, c) for ``x`` (n_in, B, c), padded slots zero."""
        rows = gather(_pad_vertex(x), self.neighbourhood.reshape(-1))
        return rows.view(self.n_out, self.K, *x.shape[1:])


class MeshBlock(nn.Module):
    """One encoder or decoder block: vcConv, ELU (unless last), plus a residual branch.

    Parameters
    ----------
    neighbourhood, n_in, in_channels, out_channels, n_basis
        As for :class:`VcConv`.
    activation : bool
        Apply ELU to the convolution's output (every layer but the network's last).
    residual : bool
        Add the residual branch.
    mix : float, optional
        Mix the two branches as :math:`\\sqrt{1-r}\\,y + \\sqrt{r}\\,\\text{residual}` with ``r = mix``
        (the reference code's form) instead of adding them.
    identity : bool
        The residual branch is the input itself (then :math:`A`), not a learnt pooling: FCMA's
        branch for a block that keeps its vertices (``n_out == n_in``).

    Notes
    -----
    .. math::
        y_p = \\mathrm{ELU}(\\mathrm{vcConv}(x)_p) + A \\sum_s \\frac{|\\rho_{ps}|\\, m_{ps}}
        {\\sum_{s'} |\\rho_{ps'}|\\, m_{ps'}}\\, x_{q_{p,s}},

    the residual branch pooling (or unpooling) the input over the same neighbourhood with learnt
    weights :math:`\\rho` normalised to sum to one over the real slots (mask :math:`m`), then a
    linear map :math:`A` where the channel count changes (identity otherwise). The paper adds the
    ELU output to the residual, as here; the reference code instead mixes
    :math:`\\sqrt{1-r}\\,\\mathrm{conv} + \\sqrt{r}\\,\\mathrm{residual}`.
    """

    def __init__(self, neighbourhood, n_in, in_channels, out_channels, n_basis=35, *, activation=True,
                 residual=True, order="auto", mix=None, identity=False):
        super().__init__()
        self.conv = VcConv(neighbourhood, n_in, in_channels, out_channels, n_basis, order)
        if mix is not None and not 0.0 < mix < 1.0:
            raise ValueError(f"mix must be in (0, 1) or None, got {mix!r}")
        if identity and self.conv.n_out != n_in:
            raise ValueError(f"an identity residual needs as many output vertices as inputs, got {n_in} -> {self.conv.n_out}")
        self.activation = activation
        self.residual, self.mix, self.identity = residual, mix, bool(identity and residual)
        if residual and not self.identity:
            self.rho = nn.Parameter(torch.ones(self.conv.n_out, self.conv.K))
        if residual:
            self.linear = (nn.Linear(in_channels, out_channels, bias=False)
                           if in_channels != out_channels else None)

    def residual_weights(self):
        """The normalised residual weights (n_out, K): non-negative, summing to one per vertex."""
        w = self.rho.abs() * self.conv.mask[..., 0]
        return w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)

    def forward(self, x):
        """``x`` (n_in, B, in_channels) -> (n_out, B, out_channels)."""
        gathered = self.conv.gather_neighbours(x) if (self.residual or self.conv.order == "gather") else None
        y = self.conv(x, gathered if self.conv.order == "gather" else None)
        if self.activation:
            y = torch.nn.functional.elu(y)
        if self.residual:
            n_out, K = self.conv.n_out, self.conv.K
            if self.identity:
                r = x
            else:
                w = _cached(self, "rho", (self.rho, self.conv.mask), self.residual_weights)
                r = torch.bmm(w[:, None, :], gathered.reshape(n_out, K, -1)).view(n_out, *x.shape[1:])
            if self.linear is not None:
                r = self.linear(r)
            y = y + r if self.mix is None else math.sqrt(1.0 - self.mix) * y + math.sqrt(self.mix) * r
        return y
