"""Benchmark training steps: one VGAE and the DSM network, fast vcConv against the two-einsum form.

The fast layers (``dsm_lite.nn.layers``: vertex-major tensors, the cheaper contraction order per
layer, a gather whose backward is ``index_add_``) against a straightforward implementation of the
same layer with the same parameters: form every (vertex, slot) kernel from the basis with one
einsum, apply the kernels to the gathered neighbours with a second einsum, and gather with plain
indexing. Both are timed in the same run (fast, two-einsum, fast again; the median of a few steps
each, the better of the two fast medians), so the ratios hold on a busy machine.
Also one epoch of the bundled data set (170 training meshes) for DSM with the fast layers.

Usage: ``python benchmarks/bench_train.py [--sizes 3500 11500] [--batch 16] [--steps 3] [--threads 1]``
"""

import argparse
import os
import platform
import time

import numpy as np
import torch

from dsm_lite.datasets import synthetic_faces
from dsm_lite.model import DSMNet
from dsm_lite.nn import VGAE, VcConv, build_hierarchy


def two_einsum_forward(self, x, gathered=None):
    """The straightforward vcConv: per-(vertex, slot) kernels, then apply them (same result)."""
    x_pad = torch.cat([x, x.new_zeros((1,) + x.shape[1:])])
    nbr = x_pad[self.neighbourhood]                                     # (n_out, K, B, in)
    kernels = torch.einsum("psb,bio->psio", self.masked_coefficients(), self.weight)
    return torch.einsum("psio,psBi->pBo", kernels, nbr) + self.bias[:, None, :]


FAST_FORWARD = VcConv.forward


def step_time(make_step, steps, form):
    VcConv.forward = two_einsum_forward if form == "two-einsum" else FAST_FORWARD
    try:
        make_step()                                                     # warm-up
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            make_step()
            times.append(time.perf_counter() - t)
        return float(np.median(times))
    finally:
        VcConv.forward = FAST_FORWARD


def vgae_step(hierarchy, batch):
    torch.manual_seed(0)
    net = VGAE(hierarchy, 9)
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    x = torch.randn(batch, hierarchy.sizes[0], 9)

    def step():
        out, mu, log_sigma = net(x)
        loss = (out - x).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def dsm_step(hierarchy, batch):
    torch.manual_seed(0)
    n = hierarchy.sizes[0]
    net = DSMNet(hierarchy, np.ones((n, 3)), np.ones(9)).train()
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    batch_ = (torch.randn(batch, n, 3), torch.randn(batch, n, 9))

    def step():
        parts = net.losses(batch_, net(*batch_))
        opt.zero_grad()
        (parts["low"] + parts["high"]).backward()
        opt.step()
    return step


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[3500, 11500])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    rows = []
    for n in args.sizes:
        ds = synthetic_faces(n_meshes=1, n_expressions=1, n_vertices=n)
        h = build_hierarchy(ds.faces, ds.vertices.shape[1])
        for what, make in (("one VGAE (9 channels)", vgae_step), ("DSM (two VGAEs)", dsm_step)):
            step = make(h, args.batch)
            fast = step_time(step, args.steps, "fast")
            slow = step_time(step, args.steps, "two-einsum")
            fast2 = step_time(step, args.steps, "fast")
            fast = min(fast, fast2)
            rows.append((f"{what}, {n:,} vertices", slow, fast))
            print(f"  {rows[-1][0]}: two-einsum {slow:.3f} s, fast {fast:.3f} s", flush=True)

    from dsm_lite.config import TrainConfig
    from dsm_lite.train import _batches, prepare_data
    from dsm_lite.model import build_network
    cfg = TrainConfig(threads=args.threads)
    data = prepare_data(cfg)
    net = build_network(cfg, data.pipeline).train()
    opt = torch.optim.Adam(net.parameters(), cfg.lr)
    feats = data.features["train"]
    t = time.perf_counter()
    for idx in _batches(feats[0].shape[0], cfg.batch_size, 0, 0):
        batch = tuple(f[idx] for f in feats)
        parts = net.losses(batch, net(*batch))
        opt.zero_grad()
        (parts["low"] + parts["high"]).backward()
        opt.step()
    epoch = time.perf_counter() - t
    load = max(load, os.getloadavg()[0])

    print(f"\n{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s), "
          f"batch {args.batch}, float32, load average up to {load:.1f}\n")
    print("| training step | two-einsum form (s) | dsm_lite (s) | ratio |")
    print("|---|---:|---:|---:|")
    for name, slow, fast in rows:
        print(f"| {name} | {slow:.3f} | {fast:.3f} | {slow / fast:.1f}x faster |")
    print(f"| DSM, one epoch of the bundled data ({feats[0].shape[0]} meshes, 3,500 vertices) |  | "
          f"{epoch:.1f} |  |")


if __name__ == "__main__":
    main()
