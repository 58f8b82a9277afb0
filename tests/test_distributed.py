"""Training on several processes: two gloo processes reproduce one process; resumption under DDP."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import write_folder

from dsm_lite import distributed
from dsm_lite.checkpoint import load_checkpoint
from dsm_lite.config import TrainConfig
from dsm_lite.train import train

# 15 people x 3 expressions, all in training: batches of 16 give three steps (16, 16, 13 meshes),
# the last split 7 / 6 between two ranks; the exponential schedule, so that a run may resume longer
TINY = dict(n_meshes=45, n_expressions=3, n_vertices=600, split=(1.0, 0.0, 0.0), n_levels=3,
            channels=(8, 8, 8, 4), n_basis=4, batch_size=16, lr=1e-3, refine=0, threads=1, epochs=1,
            schedule="exponential")


def _flags(cfg):
    flags = []
    for key, value in cfg.to_dict().items():
        if value is not None and value != getattr(TrainConfig(), key):
            flags += [f"--{key.replace('_', '-')}", *map(str, value if isinstance(value, list) else [value])]
    return flags


def _command(cfg, out, nproc, *extra):
    return [sys.executable, "-m", "dsm_lite.cli", "train", "--nproc", str(nproc), "--out", str(out), "--quiet",
            *_flags(cfg), *extra]


def _run(cfg, out, nproc=2, *extra):
    done = subprocess.run(_command(cfg, out, nproc, *extra), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return load_checkpoint(out / "last.pt")


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory):
    """``shared_run(cfg, nproc)``: (folder, last checkpoint) of a finished run, trained once per config
    in this module and shared by its tests, which only read it (or copy it before going on)."""
    runs, root = {}, tmp_path_factory.mktemp("shared")

    def get(cfg, nproc=2):
        key = (json.dumps(cfg.to_dict(), sort_keys=True), nproc)
        if key not in runs:
            out = root / f"run{len(runs)}"
            runs[key] = out, _run(cfg, out, nproc)
        return runs[key]
    return get


def _max_difference(a, b):
    return max(float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point())


def test_shard_gives_each_rank_an_interleaved_part_of_the_batch():
    batch = torch.tensor([9, 4, 7, 1, 3])
    parts = [distributed.shard(batch, distributed.Context(rank=r, world=2)) for r in range(2)]
    assert parts[0].tolist() == [9, 7, 3] and parts[1].tolist() == [4, 1]
    assert distributed.shard(batch, distributed.Context()).tolist() == batch.tolist()


def test_nproc_is_taken_out_of_the_command_torchrun_gets():
    from dsm_lite.cli import _without_nproc
    assert _without_nproc(["train", "--nproc", "2", "--out", "x", "--nproc=3", "--quiet"]) == ["train", "--out", "x",
                                                                                               "--quiet"]


def test_nproc_is_refused_where_abbreviated_or_already_under_torchrun(monkeypatch):
    from dsm_lite.cli import main
    with pytest.raises(SystemExit):                     # not read as --nproc (torchrun within torchrun)
        main(["train", "--np", "2", "--out", "x"])
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(SystemExit):
        main(["train", "--nproc", "2", "--out", "x"])


def test_a_single_process_run_sets_up_no_process_group(tmp_path, monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    train(TrainConfig(**TINY), tmp_path / "run", progress=False)
    assert not (torch.distributed.is_available() and torch.distributed.is_initialized())
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert len(state["rank_rngs"]) == 1 and torch.equal(state["rank_rngs"][0]["cpu"], state["rng"])


@pytest.mark.slow
@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_two_gloo_processes_give_the_parameters_of_one(tmp_path, gamma, shared_run):
    """Three steps at global batch 16 (8 per rank) equal one process at batch 16, to 1e-5.

    With per-mesh draws the codes' samples and (gamma < 1) the dropout masks do not depend on the
    rank. Measured: 1e-7 to 5e-7 apart. Without the loss weights of an unevenly split batch the
    last step alone puts them 9e-4 apart; with torch's stream (a stream per rank) the samples differ.
    """
    cfg = TrainConfig(**TINY, gamma=gamma, noise="per_mesh")
    train(cfg, tmp_path / "one", progress=False)                  # one process, no process group, in this one
    one = load_checkpoint(tmp_path / "one" / "last.pt")
    _, two = shared_run(cfg)
    assert _max_difference(one["net"], two["net"]) < 1e-5
    for key, value in one["history"][0].items():
        if key.startswith("train_"):
            assert two["history"][0][key] == pytest.approx(value, rel=1e-5), key
    _, stream = shared_run(TrainConfig(**TINY, gamma=gamma))
    assert _max_difference(one["net"], stream["net"]) > 1e-5


@pytest.mark.slow
def test_two_processes_on_a_folder_read_the_feature_store_and_match_one(tmp_path):
    """A folder data set: rank 0 builds the store, both ranks read their shards of each batch from it."""
    write_folder(tmp_path / "data", n_meshes=45, n_expressions=3)
    cfg = TrainConfig(**{**TINY, "n_meshes": 200}, data=str(tmp_path / "data"), features=str(tmp_path / "store"),
                      workers=1, noise="per_mesh", gamma=0.5)
    two = _run(cfg, tmp_path / "two", 2)
    assert (tmp_path / "store" / "manifest.json").is_file()
    train(cfg, tmp_path / "one", progress=False)                  # one process, reading the same store
    one = load_checkpoint(tmp_path / "one" / "last.pt")
    assert _max_difference(one["net"], two["net"]) < 1e-5


@pytest.mark.slow
def test_two_process_run_killed_and_resumed_ends_where_an_uninterrupted_one_does(tmp_path):
    cfg = TrainConfig(**{**TINY, "batch_size": 4, "epochs": 8, "gamma": 0.5})        # torch's stream, per rank
    straight = _run(cfg, tmp_path / "straight")
    killed = tmp_path / "killed"
    job = subprocess.Popen(_command(cfg, killed, 2), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    deadline = time.monotonic() + 300
    while not (killed / "last.pt").is_file() and job.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(job.pid, signal.SIGKILL)                 # torchrun and both workers, mid-run
    job.wait()
    stopped_at = load_checkpoint(killed / "last.pt")["epoch"]
    assert stopped_at < cfg.epochs - 1, "the run finished before it could be interrupted"
    resumed = _run(cfg, killed, 2, "--resume")
    assert resumed["epoch"] == straight["epoch"] == cfg.epochs - 1
    for part in ("net",):
        assert all(torch.equal(straight[part][k], resumed[part][k]) for k in straight[part])
    assert [r["train_l1_low"] for r in resumed["history"]] == [r["train_l1_low"] for r in straight["history"]]
    assert resumed["best"]["epoch"] == straight["best"]["epoch"]


@pytest.mark.slow
def test_a_stream_run_resumes_only_on_as_many_processes(tmp_path, shared_run):
    stream, _ = shared_run(TrainConfig(**TINY))
    shutil.copytree(stream, tmp_path / "run")
    with pytest.raises(ValueError, match="trained on 2 with noise='stream'"):
        train(TrainConfig(**{**TINY, "epochs": 2}), tmp_path / "run", resume=True, progress=False)
    # per-mesh draws: a run started on two processes goes on on one, and ends where one would have
    per_mesh = dict(TINY, noise="per_mesh", epochs=2)
    started, _ = shared_run(TrainConfig(**{**per_mesh, "epochs": 1}))
    shutil.copytree(started, tmp_path / "per_mesh")
    train(TrainConfig(**per_mesh), tmp_path / "per_mesh", resume=True, progress=False)
    train(TrainConfig(**per_mesh), tmp_path / "alone", progress=False)
    moved, alone = (load_checkpoint(tmp_path / name / "last.pt") for name in ("per_mesh", "alone"))
    assert moved["epoch"] == alone["epoch"] == 1
    assert _max_difference(moved["net"], alone["net"]) < 1e-5
