"""What limits the fit: DSM and the whole-mesh VGAE memorising 64 training faces, beside PCA.

Each row trains one network on the same 64 aligned training faces (the first 64 of the training
split of an 80-mesh synthetic data set: 16 people, five expressions each) for a fixed number of
optimiser steps and records its *in-sample* fit every 200 steps: the mean L1 and DAME of its
reconstructions (through the codes' means) of those 64 faces. Below the rows: the mean face and PCA
with 4 to 63 components fitted on the same faces (64 components would reproduce them exactly).
A network of 64 code numbers that cannot reconstruct 64 faces as well as PCA-16 is limited by its
optimisation or its architecture, not by the data; each row changes one thing against its
reference row, so that the table says which change moves the fit.

Each row is resumable: its state is saved every 200 steps in ``runs/fit/ROW.pt`` and the finished
row is written to ``results/fit/ROW.json`` (committed); a finished row is not run again.

Usage::

    python benchmarks/bench_fit.py [--rows NAME ...] [--steps 2000] [--threads 1]
    python benchmarks/bench_fit.py --table          # the table of the finished rows
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dsm_lite import metrics
from dsm_lite._io import atomic_write
from dsm_lite.config import TrainConfig, config_flags
from dsm_lite.linear import PCA
from dsm_lite.model import build_network
from dsm_lite.train import optimisers, prepare_data

ROOT = Path(__file__).resolve().parents[1]
RESULTS, WORK = ROOT / "results" / "fit", ROOT / "runs" / "fit"
N_FACES, EVERY = 64, 200
#: The data set: 80 meshes, 65 of them (13 people) in the training split.
DATA = dict(n_meshes=80)


@dataclass
class Row:
    """One experiment: a network and its settings, with what it changes against ``against``."""

    model: str
    settings: dict = field(default_factory=dict)     # TrainConfig overrides
    kl_weight: float | None = None                   # the networks' KL weight (None: KL_WEIGHT)
    log_sigma_bias: float | None = None              # the log-sigma heads' initial bias
    dtype: str = "float32"
    against: str = ""
    change: str = ""


#: The rows were measured with summed residuals, TrainConfig's default until identity residuals won here.
CONSTANT = dict(schedule="exponential", lr_decay=0.0, lr=1e-3, residual="sum")
ONECYCLE = dict(schedule="onecycle", lr=1e-3, residual="sum")
ROWS = {
    "vgae-constant": Row("baseline", CONSTANT, change="constant lr 1e-3 (the shipped models' recipe, without decay)"),
    "vgae-onecycle": Row("baseline", ONECYCLE, against="vgae-constant", change="one-cycle, peak 1e-3"),
    "vgae-onecycle-seed1": Row("baseline", dict(ONECYCLE, seed=1), against="vgae-onecycle",
                               change="another seed (weights, batches, sampling): the rows' noise"),
    "vgae-onecycle-3e-3": Row("baseline", dict(ONECYCLE, lr=3e-3), against="vgae-onecycle", change="peak 3e-3"),
    "vgae-onecycle-1e-2": Row("baseline", dict(ONECYCLE, lr=1e-2), against="vgae-onecycle", change="peak 1e-2"),
    "vgae-onecycle-batch8": Row("baseline", dict(ONECYCLE, batch_size=8), against="vgae-onecycle",
                                change="batch 8 (same steps, half the meshes)"),
    "vgae-onecycle-kl0": Row("baseline", ONECYCLE, kl_weight=0.0, against="vgae-onecycle", change="KL weight 0"),
    "vgae-onecycle-sigma": Row("baseline", ONECYCLE, log_sigma_bias=-4.0, against="vgae-onecycle",
                               change="log-sigma heads start at -4 (sigma 0.02, not 1)"),
    "vgae-onecycle-latent16": Row("baseline", dict(ONECYCLE, n_latent=16, channels=(32, 64, 128, 128, 2)),
                                  against="vgae-onecycle", change="16 latent vertices x 4 channels"),
    "vgae-onecycle-mix": Row("baseline", dict(ONECYCLE, residual="mix"), against="vgae-onecycle",
                             change="residual branches mixed sqrt(1/2) each (the reference code's form)"),
    "vgae-onecycle-identity": Row("baseline", dict(ONECYCLE, residual="identity"), against="vgae-onecycle",
                                  change="identity residuals at the latent level (FCMA's)"),
    "vgae-onecycle-float64": Row("baseline", ONECYCLE, dtype="float64", against="vgae-onecycle", change="float64"),
    "dsm-constant": Row("dsm", CONSTANT, change="constant lr 1e-3"),
    "dsm-onecycle": Row("dsm", ONECYCLE, against="dsm-constant", change="one-cycle, peak 1e-3"),
    "dsm-onecycle-identity": Row("dsm", dict(ONECYCLE, residual="identity"), against="dsm-onecycle",
                                 change="identity residuals at the latent level (FCMA's)"),
}


def _data(model: str):
    cfg = TrainConfig(model=model, **DATA)
    data = prepare_data(cfg)
    return data, tuple(f[:N_FACES] for f in data.features["train"]), data.meshes["train"][:N_FACES]


def _network(row: Row, cfg: TrainConfig, data):
    net = build_network(cfg, data.pipeline, data.representation)
    if row.kl_weight is not None:
        net.kl_weight = row.kl_weight
    if row.log_sigma_bias is not None:
        with torch.no_grad():
            for vgae in net.bands().values():              # every band is a VGAE
                vgae.log_sigma_head.conv.bias.fill_(row.log_sigma_bias)
    return net.to(getattr(torch, row.dtype))


@torch.no_grad()
def in_sample_fit(net, data, F, P):
    """(L1, DAME) means of the network's reconstructions of the faces ``P`` (features ``F``)."""
    net.eval()
    out = net.decode(*net.codes(*(f.to(net_dtype(net)) for f in F)))
    rec = type(net).meshes(data.pipeline, data.representation, out)
    net.train()
    return float(metrics.l1_error(P, rec).mean()), float(metrics.dame(P, rec, data.faces).mean())


def net_dtype(net):
    return next(net.parameters()).dtype


def run_row(name: str, steps: int, threads: int, log=print) -> dict:
    """Train row ``name`` for ``steps`` steps (resuming its saved state) and write its results file."""
    row = ROWS[name]
    torch.set_num_threads(threads)
    data, F, P = _data(row.model)
    per_epoch = math.ceil(N_FACES / row.settings.get("batch_size", 16))
    if EVERY % per_epoch:
        raise ValueError(f"{name}: {per_epoch} steps an epoch do not divide {EVERY}")
    cfg = TrainConfig(model=row.model, **DATA, **dict(row.settings, epochs=math.ceil(steps / per_epoch)))
    net = _network(row, cfg, data)
    F = tuple(f.to(net_dtype(net)) for f in F)
    opts, scheds = optimisers(cfg, net, per_epoch)
    state = dict(step=0, seconds=0.0, curve=[])
    work = WORK / f"{name}.pt"
    torch.manual_seed(cfg.seed)
    if work.is_file():
        saved = torch.load(work, weights_only=False)
        net.load_state_dict(saved["net"])
        for k in opts:
            opts[k].load_state_dict(saved["opts"][k])
            scheds[k].load_state_dict(saved["scheds"][k])
        torch.set_rng_state(saved["rng"])
        state = saved["state"]
        if saved["steps"] != steps:
            raise ValueError(f"{name} was started with --steps {saved['steps']} (its schedule spans them); "
                             f"delete {work} to start it again with {steps}")
        if saved.get("row", asdict(row)) != asdict(row):
            raise ValueError(f"{name}'s settings changed since its run started ({saved['row']} -> {asdict(row)}); "
                             f"delete {work} to start it again")
        log(f"{name}: resuming at step {state['step']}")
    if not state["curve"]:
        state["curve"].append((0,) + in_sample_fit(net, data, F, P))
    net.train()
    while state["step"] < steps:
        epoch = state["step"] // per_epoch
        started = time.perf_counter()
        order = torch.randperm(N_FACES, generator=torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch))
        for idx in order.split(cfg.batch_size):
            batch = tuple(f[idx] for f in F)
            parts = net.losses(batch, net(*batch))
            for opt in opts.values():
                opt.zero_grad(set_to_none=True)
            sum(parts[k] for k in opts).backward()
            for k in opts:
                opts[k].step()
                scheds[k].step()
        state["step"] += per_epoch
        state["seconds"] += time.perf_counter() - started
        if not all(math.isfinite(float(parts[k].detach())) for k in opts):
            state["diverged"] = state["step"]
            log(f"{name}: non-finite loss at step {state['step']}")
            break
        if state["step"] % EVERY == 0 or state["step"] >= steps:
            state["curve"].append((state["step"],) + in_sample_fit(net, data, F, P))
            log(f"{name}: step {state['step']}: L1 {state['curve'][-1][1] * 1e3:.3f}e-3, "
                f"DAME {state['curve'][-1][2] * 1e2:.3f}e-2 ({state['seconds']:.0f} s)")
            blob = io.BytesIO()
            torch.save(dict(net=net.state_dict(), opts={k: o.state_dict() for k, o in opts.items()},
                            scheds={k: s.state_dict() for k, s in scheds.items()},
                            rng=torch.get_rng_state(), state=state, steps=steps, row=asdict(row)), blob)
            atomic_write(work, lambda f: f.write(blob.getvalue()))
    result = dict(name=name, model=row.model, flags=config_flags(cfg), kl_weight=row.kl_weight,
                  log_sigma_bias=row.log_sigma_bias, dtype=row.dtype, against=row.against, change=row.change,
                  parameters=sum(p.numel() for p in net.parameters()), steps=state["step"],
                  seconds_per_step=state["seconds"] / max(state["step"], 1), threads=threads,
                  diverged=state.get("diverged"), curve=[list(c) for c in state["curve"]])
    text = json.dumps(result, indent=1) + "\n"
    atomic_write(RESULTS / f"{name}.json", lambda f: f.write(text.encode()))
    return result


def references():
    """{name: (L1, DAME)} of the mean face and PCA-k on the same 64 faces, in sample."""
    data, _, P = _data("baseline")
    X = P.reshape(len(P), -1)
    out = {"mean face": (metrics.l1_error(P, np.broadcast_to(P.mean(0), P.shape)).mean(),
                         metrics.dame(P, np.broadcast_to(P.mean(0), P.shape), data.faces).mean())}
    for k in (4, 8, 16, 32, 63):
        pca = PCA(k).fit(X)
        rec = pca.inverse_transform(pca.transform(X)).reshape(P.shape)
        out[f"PCA-{k}"] = (metrics.l1_error(P, rec).mean(), metrics.dame(P, rec, data.faces).mean())
    return out


def _at(curve, step):
    hits = [c for c in curve if c[0] == step]
    return f"{hits[0][1] * 1e3:.2f}" if hits else ""


def table() -> str:
    rows = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))]
    order = {name: i for i, name in enumerate(ROWS)}
    rows.sort(key=lambda r: order.get(r["name"], len(order)))
    lines = ["| row | changes (against) | parameters | L1 at 400 | 1,000 | 2,000 steps | DAME | s / step |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        end = r["curve"][-1]
        against = f" ({r['against']})" if r["against"] else ""
        note = f", diverged at step {r['diverged']}" if r.get("diverged") else ""
        lines.append(f"| {r['name']} | {r['change']}{against}{note} | {r['parameters'] / 1e6:.1f} M | "
                     f"{_at(r['curve'], 400)} | {_at(r['curve'], 1000)} | {_at(r['curve'], 2000)} | "
                     f"{end[2] * 1e2:.2f} | {r['seconds_per_step']:.2f} |")
    for name, (l1, dame) in references().items():
        lines.append(f"| {name} | fitted on the same 64 faces |  |  |  | {l1 * 1e3:.2f} | {dame * 1e2:.2f} |  |")
    return ("In-sample L1 (x 1e-3) and DAME (x 1e-2) of 64 training faces (DAME at the last evaluation); s / step "
            f"is wall time with {rows[0]['threads'] if rows else 1} thread(s), beside another row and other work on "
            "the same 2 cores: a rough guide.\n\n" + "\n".join(lines))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS), metavar="NAME")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--table", action="store_true", help="print the table of the finished rows and stop")
    args = ap.parse_args()
    if not args.table:
        for name in args.rows:
            if (RESULTS / f"{name}.json").is_file():
                print(f"{name}: finished (results/fit/{name}.json)")
                continue
            run_row(name, args.steps, args.threads)
    print(table())


if __name__ == "__main__":
    main()
