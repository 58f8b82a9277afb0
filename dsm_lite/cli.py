"""The ``dsm-lite`` command: train a model, continue a run, evaluate one.

Examples::

    dsm-lite train --model dsm --gamma 0.4 --out runs/dsm-gamma0.4 --epochs 200
    dsm-lite train --out runs/dsm-gamma0.4 --resume --epochs 300     # continue, train longer
    dsm-lite train --nproc 2 --out runs/dsm --noise per_mesh         # two processes (DDP)
    torchrun --nproc_per_node 4 -m dsm_lite.cli train --out runs/dsm # the same, launched by torchrun
    dsm-lite features --data scans/ --workers 8                      # a folder's feature store, once
    dsm-lite train --data scans/ --out runs/scans                    # train on it
    dsm-lite evaluate runs/dsm-gamma0.4                              # L1 and DAME per split
    dsm-lite evaluate --all --out results/evaluation                 # the whole comparison (hours)
    dsm-lite evaluate --tables --out results/evaluation              # its tables, as markdown
    dsm-lite ship runs/dsm-gamma0.4 dsm-gamma0.4                     # export as a shipped model
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

# dsm_lite.train (and torch) is imported inside the functions: worker processes that the feature
# store spawns import this module again as their __main__, and should not pay for torch.

_HELP = {
    "model": "'dsm' (two conditioned VGAEs, low and high band) or 'baseline' (one whole-mesh VGAE)",
    "gamma": "DSM conditioning factor in [0, 1]: 1 = full mutual conditioning, 0 = none",
    "representation": "baseline features: euclidean, standardised_euclidean or normalised_dr",
    "n_meshes": "meshes in the synthetic data set (people x expressions)",
    "n_expressions": "expressions per person (the first is neutral)",
    "n_vertices": "template resolution",
    "data_seed": "seed of the synthetic data set",
    "data": "a folder of OBJ/PLY/OFF meshes to train on instead of the synthetic faces (DSM only)",
    "pattern": "glob pattern of the data's files (subfolders are people)",
    "features": "folder of the data's feature store (default: DATA/.dsm_lite_features)",
    "workers": "processes that build the feature store (0 = one per core, at most 8)",
    "chunk": "meshes per step while building the feature store",
    "split_seed": "seed of the by-person train/validation/test split",
    "split": "shares of the people in train, validation, test",
    "k": "eigenvectors in the low band (default: 4%% of the vertices)",
    "refine": "DR refinement steps when decoding meshes",
    "epochs": "total epochs (with --resume: train on until this many)",
    "batch_size": "meshes per step",
    "lr": "Adam learning rate",
    "lr_decay": "learning-rate decay per epoch (0.01 = 1%%)",
    "betas": "Adam betas",
    "channels": "encoder channels, the last the latent channels per band",
    "n_basis": "matrices in each layer's weight basis",
    "stride": "hierarchy stride (hops between centres)",
    "radius": "pool neighbourhood radius (hops)",
    "n_levels": "pooling levels",
    "n_latent": "latent vertices (the last level's centres)",
    "seed": "seed of weights, shuffling and sampling",
    "noise": "random draws from torch's stream, or per mesh (the same run on any number of processes)",
    "device": "auto, cpu or cuda",
    "threads": "torch CPU threads (0 = torch's default)",
}


def _add_config_options(parser):
    from dsm_lite.train import TrainConfig
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        kwargs = {"help": f"{_HELP.get(f.name, '')} (default: {default})", "default": None}
        if isinstance(default, tuple):
            kwargs.update(nargs="+" if f.name == "channels" else len(default), type=type(default[0]))
        elif default is None:
            kwargs.update(type=str if f.name in ("data", "features") else int)
        else:
            kwargs.update(type=type(default))
        parser.add_argument(flag, **kwargs)


def _config_from(args, base=None):
    from dsm_lite.train import TrainConfig
    values = dict(base or {})
    for f in dataclasses.fields(TrainConfig):
        given = getattr(args, f.name)
        if given is not None:
            values[f.name] = tuple(given) if isinstance(given, list) else given
    return TrainConfig.from_dict(values)


def _flags(cfg):
    """The command-line flags that reproduce ``cfg`` (only the settings that differ from the defaults)."""
    from dsm_lite.train import TrainConfig
    default = TrainConfig()
    flags = []
    for f in dataclasses.fields(TrainConfig):
        value, base = getattr(cfg, f.name), getattr(default, f.name)
        if value != base:
            shown = " ".join(map(str, value)) if isinstance(value, tuple) else str(value)
            flags.append(f"--{f.name.replace('_', '-')} {shown}")
    return flags


def _without_nproc(argv):
    out, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item == "--nproc":
            skip = True
        elif not item.startswith("--nproc="):
            out.append(item)
    return out


def _torchrun(nproc, argv, parser):
    """``dsm-lite train --nproc N ...``: the same command under ``torchrun --standalone`` on N processes."""
    import subprocess
    if nproc < 1:
        parser.error(f"--nproc must be at least 1, got {nproc}")
    launched = [name for name in ("TORCHELASTIC_RUN_ID", "LOCAL_RANK", "WORLD_SIZE") if name in os.environ]
    if launched:
        parser.error(f"--nproc starts torchrun, but this process already runs under it ({launched[0]} is set): "
                     "leave --nproc out of a command that torchrun launches")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "dsm_lite.cli", *_without_nproc(argv)]
    return subprocess.call(command)


def main(argv=None):
    from dsm_lite.train import TrainConfig, evaluate, load_model, prepare_data, read_checkpoint, ship, train
    parser = argparse.ArgumentParser(prog="dsm-lite", allow_abbrev=False, description="Deep Spectral Meshes, taught and "
                                     "reproduced: train and evaluate models on the synthetic faces.")
    sub = parser.add_subparsers(dest="command", required=True)
    p_train = sub.add_parser("train", allow_abbrev=False, help="train a model (or continue a run with --resume)",
                             description="Train DSM or the baseline on the synthetic faces, writing "
                             "checkpoints (last.pt, best.pt), history.csv and losses.png to --out.")
    p_train.add_argument("--out", required=True, help="run directory")
    p_train.add_argument("--resume", action="store_true",
                         help="continue the run in --out from its last checkpoint (settings are "
                         "read from it; only --epochs, --threads, --device and the feature store's "
                         "--features, --workers and --chunk may change; with no "
                         "checkpoint there, a new run starts from the flags given)")
    p_train.add_argument("--quiet", action="store_true", help="no progress bar")
    p_train.add_argument("--nproc", type=int, default=None,
                         help="train on this many processes on this machine (torchrun --standalone "
                         "--nproc_per_node N); one per GPU on CUDA, gloo processes on the CPU")
    _add_config_options(p_train)
    p_feat = sub.add_parser("features", allow_abbrev=False, help="build (or check) the feature store of a folder of meshes",
                            description="Align and encode a folder data set (--data) into its feature store "
                            "once, in chunks over worker processes, as `dsm-lite train` with the same flags "
                            "would on first use; an existing store is checked against the files and settings.")
    p_feat.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_options(p_feat)
    p_eval = sub.add_parser("evaluate", help="L1 and DAME of a run or checkpoint on each split",
                            description="Reconstruct the run's train/validation/test meshes and print "
                            "L1 and DAME beside the mean face and PCA of the same latent size.")
    p_eval.add_argument("run", nargs="?", help="a run directory (its best.pt) or a checkpoint file")
    p_eval.add_argument("--json", help="also write the metrics to this file")
    p_eval.add_argument("--all", action="store_true",
                        help="train and score the whole comparison (dsm_lite.evaluation.EVALUATION_MODELS and "
                             "the linear references) into --out, resuming where a previous call stopped")
    p_eval.add_argument("--tables", action="store_true",
                        help="print the results in --out as the README's markdown tables, training nothing")
    p_eval.add_argument("--out", default="results/evaluation",
                        help="with --all or --tables: folder of the runs and results")
    p_eval.add_argument("--epochs", type=int, default=None, help="with --all: epochs of every network")
    p_eval.add_argument("--models", nargs="+", help="with --all: a subset of the networks")
    p_ship = sub.add_parser("ship", help="export a run's best model as a shipped float16 file with its metrics",
                            description="Write the run's best model to dsm_lite/pretrained/NAME.pt (or --to), "
                            "evaluate the written file and record its metrics in NAME.json beside it.")
    p_ship.add_argument("run", help="a run directory")
    p_ship.add_argument("name", help="the shipped name, e.g. dsm-gamma1.0")
    p_ship.add_argument("--to", help="folder to write to (default: the package's pretrained/ folder)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)

    if args.command == "train" and args.nproc is not None:
        return _torchrun(args.nproc, argv, parser)
    if args.command == "train":
        out = Path(args.out)
        base = None
        if args.resume and (out / "last.pt").is_file():
            base = read_checkpoint(out / "last.pt")["config"]
        cfg = _config_from(args, base)
        train(cfg, out, resume=args.resume, progress=not args.quiet)
        return 0
    if args.command == "features":
        if args.data is None:
            parser.error("features needs --data FOLDER")
        from dsm_lite.train import feature_store
        store = feature_store(_config_from(args), progress=not args.quiet)
        size = sum(p.stat().st_size for p in store.path.iterdir())
        counts = ", ".join(f"{name} {len(store.index(name))}" for name in ("train", "val", "test"))
        print(f"{store.path}: {store.manifest['n_meshes']} meshes of {store.manifest['n_vertices']} vertices "
              f"({counts}), k = {store.pipeline.k}, {size / 1e6:.0f} MB")
        return 0
    if args.command == "ship":
        from dsm_lite.editing import PRETRAINED_DIR
        if read_checkpoint(Path(args.run) / "best.pt")["config"].get("data"):
            parser.error("ship exports models trained on the synthetic faces (it measures them on unseen synthetic "
                         "people); a run on a folder is used from its best.pt (load_model, dsm-lite evaluate)")
        dest = Path(args.to or PRETRAINED_DIR) / f"{args.name}.pt"
        cfg = TrainConfig.from_dict(read_checkpoint(Path(args.run) / "best.pt")["config"])
        command = "dsm-lite train " + " ".join(_flags(cfg)) + f" --out {args.run} && dsm-lite ship {args.run} {args.name}"
        metrics = ship(args.run, dest, command=command)
        test = metrics["test"]["model"]
        print(f"wrote {dest} ({dest.stat().st_size / 1e6:.1f} MB); test L1 {test['l1'] * 1e3:.3f}e-3, "
              f"DAME {test['dame'] * 1e2:.3f}e-2")
        return 0
    if args.tables:
        from dsm_lite.evaluation import results_markdown
        print(results_markdown(args.out), end="")
        return 0
    if args.all:
        from dsm_lite.evaluation import EVALUATION_EPOCHS, markdown_table, run_evaluation
        rows = run_evaluation(args.out, epochs=args.epochs or EVALUATION_EPOCHS, models=args.models)
        for split in sorted({r.split for r in rows}):
            print(f"\n{split}\n" + markdown_table(rows, split))
        return 0
    if args.run is None:
        parser.error("evaluate needs a run (or --all)")
    path = Path(args.run)
    path = path / "best.pt" if path.is_dir() else path
    model = load_model(path)
    cfg = TrainConfig.from_dict(model.config)
    data = prepare_data(cfg, model.pipeline, model.representation, features=False)
    metrics = evaluate(model, data.meshes, data.faces)
    print(f"{path}: L1 x 1e-3 / DAME x 1e-2 (PCA with {metrics['pca_components']} components)")
    print(f"{'split':8s} {'model':>16s} {'mean face':>16s} {'PCA':>16s}")
    for split in ("train", "val", "test"):
        if split in metrics:
            row = metrics[split]
            cells = [f"{row[m]['l1'] * 1e3:7.3f} / {row[m]['dame'] * 1e2:6.3f}" for m in ("model", "mean", "pca")]
            print(f"{split:8s} " + " ".join(f"{c:>16s}" for c in cells))
    if args.json:
        Path(args.json).write_text(json.dumps(metrics, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
