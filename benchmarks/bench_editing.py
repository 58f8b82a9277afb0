"""Benchmark a slider move of the editor: one band's code edited, then decoded to vertex positions.

A move is ``edit_band`` (the low band's code along one latent entry) followed by ``decode``: both
decoders, the inverse of the band features (the DR inverse with its refinement steps for the high
band) and the final assembly. Timed at 3,500 vertices on the shipped ``dsm-gamma1.0`` model and at
11,500 on an untrained network of the same configuration with a pipeline fitted on 20 faces (the
time does not depend on the weights), each with refine = 0, 1 and ``DEFAULT_REFINE``, and the
default against the same refinement steps taken literally (every step re-encodes to DR features and
decodes them: the baseline, measured in the same run). Then the refinement Anderson-accelerated
(``DeformationRepresentation.decode(..., anderson=ANDERSON)``) at 2, 3, 4 and ``DEFAULT_REFINE``
steps, through ``editing.decode(..., anderson=ANDERSON)``; the editor's setting
(``EDITOR_REFINE`` steps with ``EDITOR_ANDERSON``) is marked. The network's share is timed beside them; within every move the settings run in turn, so that a change
in the machine's load reaches them all alike. Beside each row, the DR round trip's error on the high
band of held-out faces (10 test faces at 3,500, 5 at 11,500), relative to the band's deviation from
the mean: what refinement buys. Frame budgets: a move within 30 ms keeps a slider drag at about 30
frames a second at 3,500 vertices, and 100 ms, about the limit of a response that feels immediate,
is the budget at 11,500; the last lines name, per size, the row with the lowest error within it.

Usage: ``python benchmarks/bench_editing.py [--sizes 3500 11500] [--moves 15] [--threads 1]``
"""

import argparse
import functools
import os
import platform
import time

import numpy as np
import torch

import dsm_lite.dr as dr_module
from dsm_lite.config import TrainConfig
from dsm_lite.dr import DEFAULT_REFINE
from dsm_lite.editing import EDITOR_ANDERSON, EDITOR_REFINE, decode, edit_band, encode, latent_unit
from dsm_lite.model import MeshModel, build_network
from dsm_lite.pretrained import load_pretrained
from dsm_lite.train import prepare_data

#: Anderson memory of the accelerated rows: on the 3,500-vertex faces' high band memory 3 and 2
#: give the same error up to 3 steps, and memory 3 about a tenth less at 4 steps.
ANDERSON = 3


def budget_ms(n):
    """A move's frame budget (ms) at ``n`` vertices: 30 ms up to 3,500 vertices, 100 ms above."""
    return 30 if n <= 3500 else 100


def model_at(n_vertices):
    if n_vertices == 3500:
        model = load_pretrained("dsm-gamma1.0")
        cfg = TrainConfig.from_dict(model.config)
        faces = prepare_data(cfg, model.pipeline, model.representation, features=False).meshes["test"][:10]
        return model, faces, "shipped dsm-gamma1.0"
    cfg = TrainConfig(model="dsm", n_meshes=20, n_expressions=2, n_vertices=n_vertices, split=(0.5, 0.25, 0.25))
    data = prepare_data(cfg, features=False)
    model = MeshModel(build_network(cfg, data.pipeline).eval(), data.pipeline, data.alignment, None, cfg.to_dict())
    return model, data.meshes["test"], "untrained, same configuration"


def median_ms(fns, moves):
    """Median ms per call of each ``fn(i)``, the settings taken in turn within every move so that a
    change in the machine's load reaches all of them alike."""
    times = np.empty((moves, len(fns)))
    for i in range(moves):
        for j, fn in enumerate(fns):
            t = time.perf_counter()
            fn(i)
            times[i, j] = time.perf_counter() - t
    return 1e3 * np.median(times, axis=0)


def high_band_error(model, faces, refine, anderson=0):
    pipeline = model.pipeline
    _, high = pipeline.basis.split(faces - pipeline.mean)
    high = high + pipeline.mean
    rec = pipeline.dr.round_trip(high, refine=refine, anderson=anderson)
    return float(np.linalg.norm(rec - high) / np.linalg.norm(high - pipeline.mean))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[3500, 11500])
    parser.add_argument("--moves", type=int, default=15, help="slider moves timed per setting (median taken)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    rows = []
    for n in args.sizes:
        model, faces, what = model_at(n)
        z_low, z_high = encode(model, faces[:1])
        unit = latent_unit(z_low, 2, 1)

        def move(i, refine, anderson=0):
            decode(model, *edit_band(z_low, z_high, "low", 0.05 * (i % 7) * unit), refine=refine, anderson=anderson)

        tl, th = torch.tensor(z_low, dtype=torch.float32), torch.tensor(z_high, dtype=torch.float32)

        def net(i):
            with torch.no_grad():
                model.net.decode(tl, th)

        plain, fast_steps = (0, 1, DEFAULT_REFINE), (2, 3, 4, DEFAULT_REFINE)
        net_ms, *ms = median_ms([net] + [functools.partial(move, refine=r) for r in plain]
                                + [functools.partial(move, refine=r, anderson=ANDERSON) for r in fast_steps], args.moves)
        for refine, t in zip(plain, ms):
            rows.append((n, what, refine, "dsm_lite", t, net_ms, high_band_error(model, faces, refine)))
        fast = dr_module._re_encoded_gradients
        dr_module._re_encoded_gradients = dr_module._feature_round_trip   # every step, every vertex
        try:
            literal, = median_ms([lambda i: move(i, DEFAULT_REFINE)], max(3, args.moves // 3))
        finally:
            dr_module._re_encoded_gradients = fast
        rows.append((n, what, DEFAULT_REFINE, "literal steps (baseline)", literal, net_ms, rows[-1][-1]))
        for refine, t in zip(fast_steps, ms[len(plain):]):
            editor = " (the editor's)" if (refine, ANDERSON) == (EDITOR_REFINE, EDITOR_ANDERSON) else ""
            rows.append((n, what, refine, f"Anderson, memory {ANDERSON}{editor}", t, net_ms,
                         high_band_error(model, faces, refine, ANDERSON)))
    load_end = os.getloadavg()
    print(f"# bench_editing: slider move -> vertex positions (edit_band + decode), {args.threads} thread(s)\n")
    print(f"machine: {os.cpu_count()} CPUs, load average {load_start[0]:.1f} at start and {load_end[0]:.1f} at "
          f"end; Python {platform.python_version()}, torch {torch.__version__}\n")
    print("| vertices | model | refine | form | per move (ms) | of which the network (ms) | high-band DR error | frame budget |")
    print("|---:|---|---:|---|---:|---:|---:|---|")
    for n, what, refine, form, ms, net_ms, err in rows:
        budget = budget_ms(n)
        verdict = "within" if ms <= budget else "over"
        print(f"| {n:,} | {what} | {refine} | {form} | {ms:.1f} | {net_ms:.1f} | {100 * err:.1f} % | "
              f"{budget} ms: {verdict} |")
    for n in args.sizes:
        fast_ms = [r[4] for r in rows if r[0] == n and r[2] == DEFAULT_REFINE and r[3] == "dsm_lite"][0]
        literal_ms = [r[4] for r in rows if r[0] == n and r[3].startswith("literal")][0]
        print(f"\n{n:,} vertices: the refined move is {literal_ms / fast_ms:.1f}x faster than with literal steps.", end="")
    print()
    for n in args.sizes:
        budget = budget_ms(n)
        within = [r for r in rows if r[0] == n and r[4] <= budget and not r[3].startswith("literal")]
        if within:
            best = min(within, key=lambda r: r[-1])
            print(f"\n{n:,} vertices: lowest high-band error within {budget} ms: refine {best[2]}, {best[3]} "
                  f"({best[4]:.1f} ms, {100 * best[-1]:.1f} %).", end="")
        else:
            print(f"\n{n:,} vertices: no setting within {budget} ms.", end="")
    print()


if __name__ == "__main__":
    main()
