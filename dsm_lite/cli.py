"""The ``dsm-lite`` command: train a model, continue a run, evaluate one.

Examples::

    dsm-lite train --model dsm --gamma 0.4 --out runs/dsm-gamma0.4 --epochs 50 --patience 10
    dsm-lite train --out runs/dsm-gamma0.4 --resume                  # continue after an interruption
    dsm-lite train --nproc 2 --out runs/dsm --noise per_mesh         # two processes (DDP)
    torchrun --nproc_per_node 4 -m dsm_lite.cli train --out runs/dsm # the same, launched by torchrun
    dsm-lite features --data scans/ --workers 8                      # a folder's feature store, once
    dsm-lite train --data scans/ --out runs/scans                    # train on it
    dsm-lite evaluate runs/dsm-gamma0.4                              # L1 and DAME per split
    dsm-lite evaluate --probe                                        # each family's learning rate
    dsm-lite evaluate --all --seeds 0 1 2 --rates-from results/comparison/expressions/probes.json   # hours
    dsm-lite evaluate --all --protocol neutral                       # ... on the paper's neutral faces
    dsm-lite evaluate --tables                                       # every protocol's tables, as markdown
    dsm-lite evaluate --people                                       # held-out error against training people
    dsm-lite choose-k --data scans/                                  # suggest the split k of a folder
    dsm-lite ship runs/dsm-gamma0.4 dsm-gamma0.4                     # export as a shipped model
    dsm-lite ship runs/dsm-gamma0.4 dsm-gamma0.4 --force             # ... replacing the one of that name
    dsm-lite train --out runs/x --gamma 2 --debug                    # an error with its traceback

An error that is the user's to fix (a bad value, a missing file, a store or checkpoint that does not
fit) is one line, ``dsm-lite: error: ...``, with exit status 2; ``--debug`` shows its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

# dsm_lite.config (and torch) is imported inside the functions: worker processes that the feature
# store spawns import this module again as their __main__, and should not pay for torch.


#: Errors that are the user's to fix, not the package's: bad values (ValueError, with its
#: subclasses CheckpointError, StoreMismatch, FolderRunError, and TypeError), missing files and
#: folders, a file that ship would overwrite, a run that diverged, a feature store locked by another
#: process for too long; with :class:`dsm_lite.store.WorkerError` (a script that spawns workers without
#: its ``__main__`` guard, workers killed). ``dsm-lite`` reports them in one line (with the traceback
#: under ``--debug``); anything else is a bug and keeps its traceback. (A bug that raises one of
#: these, a numpy ValueError say, is one line too: ``--debug`` shows where it came from.)
USER_ERRORS = (ValueError, TypeError, FileNotFoundError, NotADirectoryError, FileExistsError, FloatingPointError,
               TimeoutError)

def _option_groups() -> dict:
    """``--help``'s headings of the settings: title -> (description, setting names); every other
    setting is listed under "network and training"."""
    from dsm_lite.config import SYNTHETIC_ONLY
    return {
        "the synthetic faces (without --data)": (None, SYNTHETIC_ONLY),
        "a folder of meshes (--data)": ("encoded once into its feature store, which later runs reuse; where the "
                                        "store exists, its settings ({}) are taken from it unless given",
                                        ("data", "pattern", "fix_winding", "features", "workers", "chunk")),
        "the split and the bands (either data)": (None, ("split", "split_seed", "k", "refine")),
    }


def _add_config_options(parser):
    """One option per :class:`~dsm_lite.config.TrainConfig` field, its help from the field's own.

    A bool field is a flag pair (``--x`` / ``--no-x``): ``type=bool`` would read any word,
    ``False`` included, as true. Every option defaults to None, "not given", so that
    :func:`_config_from` can tell a given value from the config's default.
    """
    from dsm_lite.config import TrainConfig
    from dsm_lite.store import FeatureSettings
    stored = ", ".join("--" + f.name.replace("_", "-") for f in dataclasses.fields(FeatureSettings))
    groups_spec = _option_groups()
    groups = {title: parser.add_argument_group(title, description and description.format(stored))
              for title, (description, _) in groups_spec.items()}
    group_of = {name: groups[title] for title, (_, names) in groups_spec.items() for name in names}
    others = parser.add_argument_group("network and training")
    for f in dataclasses.fields(TrainConfig):
        default = f.default
        kwargs = {"help": f"{f.metadata['help']} (default: {default})".replace("%", "%%"), "default": None}
        if isinstance(default, bool):
            kwargs.update(action=argparse.BooleanOptionalAction)
        elif isinstance(default, tuple):
            kwargs.update(nargs="+" if f.name == "channels" else len(default), type=type(default[0]))
        else:
            kwargs.update(type=f.metadata["type"] or type(default))
        group_of.get(f.name, others).add_argument("--" + f.name.replace("_", "-"), **kwargs)


def _given(args) -> dict:
    """The :class:`~dsm_lite.config.TrainConfig` settings given on the command line."""
    from dsm_lite.config import TrainConfig
    values = {}
    for f in dataclasses.fields(TrainConfig):
        given = getattr(args, f.name)
        if given is not None:
            values[f.name] = tuple(given) if isinstance(given, list) else given
    return values


def _config_from(args, base=None):
    """The run's settings: a resumed run's stored ``base`` with the flags given over it, or a new
    run's flags, the feature settings not given taken from an existing feature store of ``--data``."""
    from dsm_lite.config import TrainConfig
    given = _given(args)
    if base is not None:
        # an older run's stored settings may lack newer ones: from_dict fills them in
        return TrainConfig.from_dict({**base, **given})
    cfg = TrainConfig(**given)
    if cfg.data is None:
        return cfg
    from dsm_lite.store import stored_settings
    stored = stored_settings(cfg.store_folder)
    if stored is None:
        return cfg
    # the store's split, k, ...: a store built by `dsm-lite features --split ...` is reused without
    # repeating them, while a flag given that disagrees is still the store's StoreMismatch
    taken = {f.name: getattr(stored, f.name) for f in dataclasses.fields(stored) if f.name not in given}
    return TrainConfig(**{**given, **taken})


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


def _stored_config(out):
    """The settings of the run in ``out`` (its ``config.json``, which every epoch's checkpoint agrees
    with), or None where there is no run."""
    if not (out / "last.pt").is_file():
        return None
    if (out / "config.json").is_file():
        return json.loads((out / "config.json").read_text())
    from dsm_lite.checkpoint import load_checkpoint
    return load_checkpoint(out / "last.pt")["config"]


def main(argv=None):
    """Run ``dsm-lite`` with ``argv`` (default: the process's arguments).

    Returns 0 when the command succeeds. A bad command line, and any of :data:`USER_ERRORS` that
    the command raises, print ``dsm-lite: error: MESSAGE`` on stderr and raise ``SystemExit(2)``
    (argparse's own convention); with ``--debug`` the error is raised with its traceback instead.
    """
    parser = argparse.ArgumentParser(prog="dsm-lite", allow_abbrev=False, description="Deep Spectral Meshes, taught and "
                                     "reproduced: train and evaluate models on the synthetic faces or a folder of meshes.")
    debug_help = "on an error, show its full traceback instead of the one-line message"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    # also accepted after the command; SUPPRESS keeps a subcommand from resetting one given before it
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
    sub = parser.add_subparsers(dest="command", required=True)
    p_train = sub.add_parser("train", allow_abbrev=False, parents=[debug],
                             help="train a model (or continue a run with --resume)",
                             description="Train DSM or the baseline on the synthetic faces, or DSM on a folder of "
                             "meshes (--data), writing checkpoints (last.pt, best.pt), history.csv and losses.png "
                             "to --out. A folder is encoded once into its feature store (as `dsm-lite features` "
                             "does); where that store exists, the feature settings not given are its own.")
    p_train.add_argument("--out", required=True, help="run directory")
    p_train.add_argument("--resume", action="store_true",
                         help="continue the run in --out from its last checkpoint (settings are "
                         "read from it; only --epochs (under the exponential schedule), --patience, "
                         "--threads, --device and the feature store's --features, --workers and --chunk "
                         "may change; with no checkpoint there, a new run starts from the flags given)")
    p_train.add_argument("--quiet", action="store_true", help="no progress bar")
    p_train.add_argument("--nproc", type=int, default=None,
                         help="train on this many processes on this machine (torchrun --standalone "
                         "--nproc_per_node N); one per GPU on CUDA, gloo processes on the CPU")
    _add_config_options(p_train)
    p_feat = sub.add_parser("features", allow_abbrev=False, parents=[debug],
                            help="build (or check) the feature store of a folder of meshes",
                            description="Align and encode a folder data set (--data) into its feature store "
                            "once, in chunks over worker processes, as `dsm-lite train` with the same flags "
                            "would on first use; an existing store is checked against the files and against the "
                            "settings given (those not given are the store's). The other settings are accepted, so "
                            "that train's flags may be repeated, and ignored.")
    p_feat.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_options(p_feat)
    p_eval = sub.add_parser("evaluate", parents=[debug], help="L1 and DAME of a run or checkpoint on each split",
                            description="Reconstruct the run's train/validation/test meshes (the synthetic faces' "
                            "or its folder's) and print L1 and DAME, each with its standard error over people, "
                            "beside the mean face and PCA of the same latent size (the units and tables of --all).")
    p_eval.add_argument("run", nargs="?", help="a run directory (its best.pt) or a checkpoint file")
    p_eval.add_argument("--data", default=None,
                        help="a folder run's data folder where it is now, if it moved since the run")
    p_eval.add_argument("--json", help="also write the scores (raw units, with standard errors) to this file")
    p_eval.add_argument("--all", action="store_true",
                        help="train and score the whole comparison (dsm_lite.evaluation.EVALUATION_MODELS and "
                             "the linear references) into --out, resuming where a previous call stopped")
    p_eval.add_argument("--people", action="store_true",
                        help="train DSM on 200, 400 and 800 neutral faces and measure its high band's held-out error "
                             "beside PCA's (dsm_lite.evaluation.people_curve) into --out (default results/people)")
    p_eval.add_argument("--tables", action="store_true",
                        help="print the results in --out as the README's markdown tables, training nothing")
    p_eval.add_argument("--out", default=None,
                        help="with --all or --tables: folder of the runs and results (default: the protocol's, "
                             "dsm_lite.evaluation.RESULTS_FOLDERS; --tables alone prints every protocol's that exists)")
    p_eval.add_argument("--protocol", choices=("expressions", "neutral"), default="expressions",
                        help="with --all: the data set (dsm_lite.evaluation.PROTOCOLS)")
    p_eval.add_argument("--seeds", type=int, nargs="+", default=[0], help="with --all: training seeds of every network")
    p_eval.add_argument("--probe", action="store_true",
                        help="probe each network family's learning rate (short runs at each of --lrs) into "
                             "--out/probes.json, resuming where a previous call stopped")
    p_eval.add_argument("--lrs", type=float, nargs="+", default=None,
                        help="with --probe: the rates tried (default: dsm_lite.evaluation.PROBE_RATES)")
    p_eval.add_argument("--rates-from", default=None,
                        help="with --all or --people: a probes file (--probe's); each family trains at its best rate")
    p_eval.add_argument("--threads", type=int, default=2, help="with --all, --probe or --people: torch threads")
    p_eval.add_argument("--epochs", type=int, default=None, help="with --all or --people: epochs of every network (the cap)")
    p_eval.add_argument("--lr", type=float, default=None, help="with --people: DSM's learning rate (default: TrainConfig's)")
    p_eval.add_argument("--models", nargs="+", help="with --all: a subset of the networks; with --probe: of the "
                        "network families (DSM's variants share DSM's probe)")
    p_k = sub.add_parser("choose-k", allow_abbrev=False, parents=[debug],
                         help="suggest the split k of a data set (dsm_lite.splitting.choose_k)",
                         description="Score splits k of the synthetic faces, or of a folder (--data), by the held-out "
                         "error of two-band PCA of the networks' latent size through the pipeline, and print the "
                         "curve and the best k: about fifteen splits, each one DR encoding of the training meshes (tens of "
                         "seconds at 3,500 vertices), instead of a trained network per split.")
    p_k.add_argument("--max-train", type=int, default=None,
                     help="training meshes used, whole people (default: dsm_lite.splitting.MAX_TRAIN)")
    p_k.add_argument("--k-range", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                     help="the splits searched (default: dsm_lite.splitting.K_RANGE times n)")
    p_k.add_argument("--components", type=int, default=64, help="the linear model's latent size")
    _add_config_options(p_k)
    p_ship = sub.add_parser("ship", parents=[debug],
                            help="export a run's best model as a shipped float16 file with its metrics",
                            description="Write the best model of a run on the synthetic faces to "
                            "dsm_lite/pretrained/NAME.pt (or --to), evaluate the written file and record its "
                            "metrics in NAME.json beside it. A run on a folder of meshes is refused: its best.pt "
                            "is the model to use.")
    p_ship.add_argument("run", help="a run directory")
    p_ship.add_argument("name", help="the shipped name, e.g. dsm-gamma1.0")
    p_ship.add_argument("--to", help="folder to write to (default: the package's pretrained/ folder)")
    p_ship.add_argument("--force", action="store_true", help="replace an existing NAME.pt and NAME.json")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    from dsm_lite.store import WorkerError
    try:
        return _run(args, argv, parser)
    except (*USER_ERRORS, WorkerError) as err:
        if args.debug:
            raise
        parser.exit(2, f"{parser.prog}: error: {_one_line(err)}\n")


def _one_line(err) -> str:
    """The message of ``err`` on one line (a message may quote a library's of several lines)."""
    return " ".join(line.strip() for line in str(err).splitlines() if line.strip()) or type(err).__name__


def _run(args, argv, parser):
    """The command that ``args`` names; 0 once it is done."""
    if args.command == "train" and args.nproc is not None:
        return _torchrun(args.nproc, argv, parser)
    if args.command == "train":
        from dsm_lite.train import train
        out = Path(args.out)
        cfg = _config_from(args, _stored_config(out) if args.resume else None)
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
        return _ship(args)
    if args.command == "choose-k":
        from dsm_lite.spectral import default_k
        from dsm_lite.splitting import MAX_TRAIN, choose_k, config_meshes
        cfg = _config_from(args)
        P_train, P_val, faces = config_meshes(cfg, args.max_train or MAX_TRAIN)
        choice = choose_k(P_train, P_val, faces, args.k_range and tuple(args.k_range), args.components, cfg.refine)
        print(f"{len(P_train)} training and {len(P_val)} validation meshes of {choice.n_vertices} vertices; "
              f"two-band PCA of {choice.n_components} numbers\n\n{choice.table()}\n\nsuggested k: {choice.k} "
              f"({choice.k / choice.n_vertices:.1%} of n; the default is {cfg.k or default_k(choice.n_vertices)})")
        return 0
    if args.tables:
        from dsm_lite.evaluation import protocols_markdown, results_markdown
        if args.out is not None:
            print(results_markdown(args.out), end="")
            return 0
        try:
            print(protocols_markdown(), end="")
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{err} (run --all first, or name --out)") from err
        return 0
    if args.probe:
        from dsm_lite.evaluation import EVALUATION_MODELS, PROBE_RATES, RESULTS_FOLDERS, probe_learning_rates
        out = args.out or RESULTS_FOLDERS[args.protocol]
        families = dict.fromkeys(settings.get("family", name) for name, settings in EVALUATION_MODELS.items())
        unknown = sorted(set(args.models or ()) - set(families))
        if unknown:
            raise ValueError(f"--models with --probe names network families, one of {list(families)}; got {unknown}")
        for family in [f for f in families if not args.models or f in args.models]:
            lr = probe_learning_rates(out, family, args.lrs or PROBE_RATES, protocol=args.protocol, threads=args.threads)
            print(f"{family}: lr {lr:g}")
        return 0
    if args.people:
        from dsm_lite.evaluation import EVALUATION_EPOCHS, people_curve
        from dsm_lite.evaluation import probed_rates
        lr = probed_rates(args.rates_from)["dsm"] if args.rates_from else args.lr
        config = {} if lr is None else {"lr": lr}
        for p in people_curve(args.out or "results/people", epochs=args.epochs or EVALUATION_EPOCHS, config=config,
                              threads=args.threads):
            print(f"{p['train_people']:4d} training people: test high-band L1 {p['high_l1']['test']:.5f}, "
                  f"PCA-{p['pca_components']} {p['pca_high_l1']['test']:.5f}")
        return 0
    if args.all:
        from dsm_lite.evaluation import EVALUATION_EPOCHS, RESULTS_FOLDERS, markdown_table, run_evaluation
        from dsm_lite.evaluation import probed_rates
        rates = probed_rates(args.rates_from) if args.rates_from else None
        rows = run_evaluation(args.out or RESULTS_FOLDERS[args.protocol], protocol=args.protocol, seeds=args.seeds,
                              epochs=args.epochs or EVALUATION_EPOCHS, models=args.models, rates=rates,
                              threads=args.threads)
        for split in sorted({r.split for r in rows}):
            print(f"\n{split}\n" + markdown_table(rows, split))
        return 0
    if args.run is None:
        parser.error("evaluate needs a run (or --all)")
    return _evaluate(Path(args.run), args.json, args.data)


def _ship(args):
    from dsm_lite.metrics import DAME_SCALE, L1_SCALE
    from dsm_lite.pretrained import PRETRAINED_DIR, ship
    dest = Path(args.to or PRETRAINED_DIR) / f"{args.name}.pt"
    metrics = ship(args.run, dest, force=args.force)
    test = metrics["test"]["model"]
    print(f"wrote {dest} ({dest.stat().st_size / 1e6:.1f} MB); test L1 {test['l1'] * L1_SCALE:.3f}e-3, "
          f"DAME {test['dame'] * DAME_SCALE:.3f}e-2")
    return 0


def _evaluate(path, json_path, data_folder=None):
    """``dsm-lite evaluate RUN``: the run's splits (:func:`dsm_lite.train.run_meshes`) scored by
    :func:`dsm_lite.evaluation.evaluate_model`."""
    from dsm_lite.checkpoint import load_model
    from dsm_lite.evaluation import evaluate_model, evaluation_markdown, latent_size, reference_size
    from dsm_lite.train import run_meshes
    path = path / "best.pt" if path.is_dir() else path
    model = load_model(path)
    data = run_meshes(model, data=data_folder, workers=model.config.get("workers", 0))
    scores = evaluate_model(model, data.meshes, data.faces, data.people)
    print(f"{path}\n\n" + evaluation_markdown(scores, latent_size(model)), end="")
    if json_path:
        from dsm_lite._io import atomic_write
        record = {split: {method: s.summary() for method, s in row.items()} for split, row in scores.items()}
        record["pca_components"] = reference_size(latent_size(model), None, len(data.meshes["train"]))
        text = json.dumps(record, indent=2) + "\n"
        atomic_write(json_path, lambda f: f.write(text.encode()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
