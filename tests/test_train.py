"""The trainer: learning, exact resumption, NaN stops, checkpoints that refuse bad files; the CLI."""

import json

import numpy as np
import pytest
import torch

import dsm_lite.train as train_mod
from dsm_lite.checkpoint import CheckpointError, load_history, load_model, plot_history
from dsm_lite.cli import main
from dsm_lite.config import TrainConfig
from dsm_lite.datasets import synthetic_faces
from dsm_lite.model import MeshModel
from dsm_lite.train import prepare_data, train

# a tiny model on a small mesh: 12 people x 2 expressions, 600 vertices, three levels
TINY = dict(n_meshes=24, n_expressions=2, n_vertices=600, split=(0.6, 0.2, 0.2), n_levels=3,
            channels=(8, 8, 8, 4), n_basis=4, batch_size=4, lr=1e-2, refine=0, threads=1)


def tiny(**kw):
    return TrainConfig(**{**TINY, **kw})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    model = train(tiny(epochs=8), out, progress=False)
    return out, model


@pytest.mark.slow
def test_a_few_epochs_improve_the_validation_loss(run):
    out, _ = run
    h = load_history(out)
    # one-cycle at a peak of 1e-2, measured: 10 %, 11 % and 54 % lower after 8 epochs
    assert h["val_l1_low"][-1] < 0.95 * h["val_l1_low"][0]
    assert h["val_l1_high"][-1] < 0.95 * h["val_l1_high"][0]
    assert h["train_l1_low"][-1] < 0.7 * h["train_l1_low"][0]
    assert (out / "losses.png").is_file() and json.loads((out / "config.json").read_text())["epochs"] == 8


@pytest.mark.slow
def test_best_checkpoint_has_the_lowest_validation_score_relative_to_the_mean(run):
    # each band's validation L1 over that of predicting the band's training mean, summed; the
    # reference is computed here in numpy from the features and the scales
    out, model = run
    h = load_history(out)
    data = prepare_data(tiny(epochs=8))
    (low_t, high_t), (low_v, high_v) = (tuple(f.numpy().astype(np.float64) for f in data.features[s])
                                        for s in ("train", "val"))
    ref = [np.mean(np.abs(v - t.mean(axis=0)) * s.numpy()) for t, v, s in
           ((low_t, low_v, model.net.low_scale), (high_t, high_v, model.net.high_scale))]
    score = h["val_l1_low"] / ref[0] + h["val_l1_high"] / ref[1]
    np.testing.assert_allclose(h["score"], score, rtol=1e-9)
    assert model.info["epoch"] == int(np.argmin(score))


def test_learning_rate_schedules_by_hand():
    from dsm_lite.train import LearningRate
    exp = LearningRate("exponential", steps_per_epoch=3, epochs=10, lr_decay=0.1)
    assert [exp(s) for s in range(7)] == [1, 1, 1, 0.9, 0.9, 0.9, pytest.approx(0.81)]
    one = LearningRate("onecycle", steps_per_epoch=5, epochs=4, warmup=0.25)   # 20 steps, 5 rising
    assert one(0) == pytest.approx(1 / 25) and one(5) == pytest.approx(1.0)
    assert one(2) == pytest.approx(1 / 25 + (1 - 1 / 25) * 2 / 5)
    assert one(19) == pytest.approx(1e-4) and one(12) == pytest.approx(1e-4 + (1 - 1e-4) * 0.5)   # mid-fall
    falls = [one(s) for s in range(5, 20)]
    assert all(a > b for a, b in zip(falls, falls[1:]))


@pytest.mark.slow
def test_one_cycle_runs_step_their_rate_every_step_and_patience_stops_them(tmp_path, monkeypatch):
    cfg = tiny(epochs=6, schedule="onecycle", warmup=0.5, patience=1)
    # a validation score that improves only at epoch 1; the rate rises over epochs 0-2, so patience 1
    # counts from epoch 2 and stops the run after epoch 3 (not after epoch 2, within the warm-up)
    scores = iter([3.0, 2.0, 2.5, 2.4, 2.3, 2.2])
    real = train_mod.validation_loss
    monkeypatch.setattr(train_mod, "validation_loss", lambda *a, **k: {
        key: value * 0 + next(scores) * 1e-3 if key == "l1_low" else 0.0 for key, value in real(*a, **k).items()})
    train(cfg, tmp_path, progress=False, log=lambda *a: None)
    h = load_history(tmp_path)
    assert list(h["epoch"]) == [0, 1, 2, 3]
    steps = 4  # 15 training meshes, batches of 4
    np.testing.assert_allclose(h["lr"], [1e-2 * train_mod.LearningRate("onecycle", steps, 6, warmup=0.5)(e * steps)
                                         for e in range(4)])
    with pytest.raises(ValueError, match="one-cycle schedule spans the run's 6 epochs"):
        train(tiny(epochs=8, schedule="onecycle", warmup=0.5, patience=1), tmp_path, resume=True, progress=False)


def _params(path, which="last"):
    state = torch.load(path / "last.pt", weights_only=True)
    return state["net"] if which == "last" else state["best"]["net"]


@pytest.mark.slow
def test_killed_and_resumed_equals_uninterrupted(tmp_path, monkeypatch):
    cfg = tiny(epochs=4, gamma=0.5)
    train(cfg, tmp_path / "straight", progress=False)

    real = train_mod._batches
    def dying(n, batch_size, seed, epoch):         # the run is killed in the middle of epoch 2
        batches = real(n, batch_size, seed, epoch)
        if epoch == 2:
            def boom():
                yield batches[0]
                raise KeyboardInterrupt
            return boom()
        return batches
    monkeypatch.setattr(train_mod, "_batches", dying)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed", progress=False)
    monkeypatch.setattr(train_mod, "_batches", real)
    assert torch.load(tmp_path / "killed" / "last.pt", weights_only=True)["epoch"] == 1
    train(cfg, tmp_path / "killed", resume=True, progress=False)
    for which in ("last", "best"):
        a, b = _params(tmp_path / "straight", which), _params(tmp_path / "killed", which)
        assert all(torch.equal(a[k], b[k]) for k in a), which
    sa, sb = (torch.load(tmp_path / run / "last.pt", weights_only=True) for run in ("straight", "killed"))
    assert sa["best"]["epoch"] == sb["best"]["epoch"]
    assert sa["schedulers"] == sb["schedulers"]
    for name in sa["optimisers"]:
        for key, moments in sa["optimisers"][name]["state"].items():
            for m, value in moments.items():
                assert torch.equal(value, sb["optimisers"][name]["state"][key][m]), (name, key, m)
    ha, hb = load_history(tmp_path / "straight"), load_history(tmp_path / "killed")
    assert set(ha) == set(hb)
    for key in ha:
        if key != "seconds":
            np.testing.assert_array_equal(ha[key], hb[key], err_msg=key)
    best = torch.load(tmp_path / "killed" / "best.pt", weights_only=True)
    assert len(best["history"]) == 4 and best["epoch"] == sa["best"]["epoch"]
    straight = torch.load(tmp_path / "straight" / "best.pt", weights_only=True)
    for band in ("low", "high"):
        for end in ("min", "max"):
            assert torch.equal(best["code_range"][band][end], straight["code_range"][band][end]), (band, end)


@pytest.mark.slow
def test_resume_refuses_other_settings_and_a_fresh_run_refuses_an_old_one(run):
    out, _ = run
    with pytest.raises(ValueError, match="already holds a run"):
        train(tiny(epochs=8), out, progress=False)
    with pytest.raises(ValueError, match="settings differ.*'lr'"):
        train(tiny(epochs=9, lr=1e-3), out, resume=True, progress=False)
    with pytest.raises(ValueError, match="settings differ.*'gamma'"):
        train(tiny(epochs=9, gamma=0.5, threads=2), out, resume=True, progress=False)


@pytest.mark.slow
def test_a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    from dsm_lite.model import DSMNet
    real = DSMNet.losses
    calls = {"n": 0}
    def poisoned(self, batch, out):
        parts = real(self, batch, out)
        calls["n"] += 1
        if calls["n"] > 6:                          # a few steps into the second epoch
            parts["low"] = parts["low"] * float("nan")
        return parts
    monkeypatch.setattr(DSMNet, "losses", poisoned)
    with pytest.raises(FloatingPointError, match=r"loss became nan at epoch 1.*last good checkpoint"):
        train(tiny(epochs=3), tmp_path, progress=False)
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["epoch"] == 0 and all(torch.isfinite(v).all() for v in state["net"].values())


@pytest.mark.slow
def test_a_diverging_network_stops_with_a_floating_point_error(tmp_path):
    # lr = 1e4: Adam moves every weight by about 1e4 a step, and the activations overflow at once
    with pytest.raises(FloatingPointError, match=r"loss became (nan|inf) at epoch 0.*Try a lower lr"):
        train(tiny(epochs=2, lr=1e4), tmp_path, progress=False)
    assert not (tmp_path / "last.pt").exists()


def test_the_history_records_each_epoch_s_own_learning_rate(run, tmp_path):
    from dsm_lite.train import LearningRate
    out, _ = run                  # the default schedule, one-cycle over 8 epochs of 4 steps
    h = load_history(out)
    np.testing.assert_allclose(h["lr"], [1e-2 * LearningRate("onecycle", 4, 8)(4 * e) for e in h["epoch"]])
    assert h["lr"][0] == pytest.approx(1e-2 / 25) and h["lr"].max() > 0.9e-2
    train(tiny(epochs=3, schedule="exponential"), tmp_path, progress=False)       # the paper's: 1 % less each epoch
    np.testing.assert_allclose(load_history(tmp_path)["lr"], 1e-2 * 0.99 ** np.arange(3))


@pytest.mark.slow
def test_checkpoints_refuse_corrupt_truncated_and_foreign_files(run, tmp_path):
    out, _ = run
    data = (out / "best.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_model(tmp_path / "truncated.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_model(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a dsm_lite checkpoint"):
        load_model(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_model(tmp_path / "missing.pt")
    torch.save({"format": "dsm_lite.checkpoint", "version": 1, "net": {}}, tmp_path / "partial.pt")
    with pytest.raises(CheckpointError, match=r"incomplete.*'config'"):
        load_model(tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="which must be"):
        load_model(out / "best.pt", which="newest")
    other = synthetic_faces(n_meshes=1, n_expressions=1, n_vertices=800)
    with pytest.raises(CheckpointError, match="another connectivity"):
        load_model(out / "best.pt", faces=other.faces)


_FRESH_PROCESS = """
import sys, numpy as np
from dsm_lite.checkpoint import load_model
model = load_model(sys.argv[1])
np.save(sys.argv[3], model.reconstruct(np.load(sys.argv[2])))
"""


@pytest.mark.slow
def test_a_checkpoint_rebuilds_the_network_training_kept_in_memory(tmp_path, monkeypatch):
    """The model read back from best.pt, in this process and in a fresh one, reconstructs as the
    network and pipeline that training held in memory at its best epoch (captured before any write)."""
    import copy
    import subprocess
    import sys
    import dsm_lite.train as train_mod
    from dsm_lite.datasets import train_val_test_split
    from dsm_lite.mesh import align
    kept, real = {}, train_mod._end_epoch

    def end_epoch(run, epoch, *args):
        row = real(run, epoch, *args)
        if run.best["epoch"] == epoch:                     # a new best: the network as it is now, in memory
            kept.update(net=copy.deepcopy(run.net).eval(), data=run.data)
        return row
    monkeypatch.setattr(train_mod, "_end_epoch", end_epoch)
    cfg = tiny(epochs=3)
    train(cfg, tmp_path / "run", progress=False)
    monkeypatch.undo()
    data = kept["data"]
    in_memory = MeshModel(kept["net"], data.pipeline, data.alignment, data.representation, cfg.to_dict())
    loaded = load_model(tmp_path / "run" / "best.pt")
    P = data.meshes["test"]
    np.testing.assert_allclose(loaded.reconstruct(P), in_memory.reconstruct(P), atol=1e-12)
    np.save(tmp_path / "P.npy", P)
    subprocess.run([sys.executable, "-c", _FRESH_PROCESS, str(tmp_path / "run" / "best.pt"), str(tmp_path / "P.npy"),
                    str(tmp_path / "rec.npy")], check=True)
    np.testing.assert_allclose(np.load(tmp_path / "rec.npy"), in_memory.reconstruct(P), atol=1e-12)
    # and the frame it was fitted in, recomputed here from the data set: the aligned training mean
    ds = synthetic_faces(n_meshes=cfg.n_meshes, n_vertices=cfg.n_vertices, seed=cfg.data_seed,
                         n_expressions=cfg.n_expressions)
    P_train, alignment = align(ds.vertices[train_val_test_split(ds, cfg.split, seed=cfg.split_seed)[0]])
    np.testing.assert_allclose(loaded.mean, P_train.mean(axis=0), atol=1e-12)
    assert loaded.alignment.scale == pytest.approx(alignment.scale, rel=1e-12)


@pytest.mark.slow
def test_a_loaded_model_refuses_bad_meshes(run):
    out, model = run
    P = prepare_data(TrainConfig.from_dict(model.config), model.pipeline, model.representation, features=False).meshes["test"]
    z_low, z_high = model.encode(P)
    assert z_low.shape == z_high.shape == (len(P), 8, 4)
    bad = P.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN|finite"):
        model.encode(bad)
    with pytest.raises(ValueError, match="shape"):
        model.encode(P[:, :100])
    raw = synthetic_faces(n_meshes=2, n_expressions=1, n_vertices=600, seed=9).vertices
    assert model.align(raw).shape == raw.shape


@pytest.mark.slow
def test_prepared_data_without_features_holds_the_same_meshes(run):
    out, model = run
    cfg = TrainConfig.from_dict(model.config)
    data = prepare_data(cfg, model.pipeline, model.representation)
    bare = prepare_data(cfg, model.pipeline, model.representation, features=False)
    assert bare.features == {} and set(data.features) == {"train", "val", "test"}
    for split in data.meshes:
        np.testing.assert_array_equal(bare.meshes[split], data.meshes[split])


@pytest.mark.slow
def test_a_loaded_model_carries_its_history_and_plots_it(run):
    out, model = run
    loaded = load_model(out / "best.pt")
    from_csv = load_history(out)
    for other in (load_history(loaded), load_history(out / "last.pt")):
        assert other.keys() == from_csv.keys()
        for key in from_csv:
            np.testing.assert_allclose(other[key], from_csv[key], rtol=1e-12)
    history = load_history(loaded)
    axes = plot_history(loaded, title="shipped")
    assert axes[0].figure._suptitle.get_text() == "shipped"
    assert [ax.get_title() for ax in axes] == ["low band", "high band"]
    kept = int(history["epoch"][np.argmin(history["score"])])
    for ax, band in zip(axes, ("low", "high")):                  # each band on its own axis, in its own units
        train_line, val_line, kept_line = ax.lines
        np.testing.assert_array_equal(train_line.get_ydata(), history[f"train_l1_{band}"])
        np.testing.assert_array_equal(val_line.get_ydata(), history[f"val_l1_{band}"])
        assert list(kept_line.get_xdata()) == [kept, kept] and kept == loaded.info["epoch"]
    with pytest.raises(ValueError, match="no training history"):
        load_history(MeshModel(loaded.net, loaded.pipeline, loaded.alignment, loaded.representation, loaded.config))


@pytest.mark.parametrize("bad, message", [
    (dict(model="vae"), "model must be one of"), (dict(gamma=-0.1), "gamma must be in"),
    (dict(epochs=0), "epochs must be an integer >= 1, got 0"), (dict(lr=0.0), "lr must be positive"),
    (dict(channels=(8, 8, 4)), "channels must be 5"), (dict(device="tpu"), "device must be"),
    (dict(representation="pca"), "representation must be one of"),
    (dict(epochs=2.5), r"epochs must be an integer >= 1, got 2.5"), (dict(n_latent=0), "n_latent must be"),
    (dict(split=(0.5, 0.5)), "split must be three"), (dict(lr=float("nan")), "lr must be a finite number"),
    (dict(k=0), "k must be an integer >= 1"), (dict(schedule="cosine"), "schedule must be one of"),
    (dict(warmup=1.0), r"warmup must be in \(0, 1\), got 1.0"), (dict(patience=-1), "patience must be an integer >= 0"),
])
def test_config_values_out_of_range_are_named(bad, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**bad)


def test_cli_help_and_the_docstring_give_every_setting_s_own_help(capsys):
    import dataclasses
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    doc = " ".join(TrainConfig.__doc__.split())
    for flag in ("--resume", "--out", "--quiet", "--nproc"):
        assert flag in text
    for f in dataclasses.fields(TrainConfig):
        help_text = " ".join(f.metadata["help"].split())
        assert f"--{f.name.replace('_', '-')}" in text and help_text in text, f.name
        assert f"{f.name} : " in doc and help_text[1:] in doc, f.name


@pytest.mark.slow
def test_cli_trains_resumes_and_evaluates(tmp_path, capsys):
    args = ["train", "--out", str(tmp_path / "r"), "--quiet", "--model", "baseline", "--n-meshes", "24",
            "--n-expressions", "2", "--n-vertices", "600", "--split", "0.6", "0.2", "0.2", "--n-levels", "3",
            "--channels", "8", "8", "8", "4", "--n-basis", "4", "--refine", "0", "--epochs", "1", "--threads", "1",
            "--schedule", "exponential"]       # a one-cycle run's length is fixed: this one may train longer
    assert main(args) == 0
    assert main(["train", "--out", str(tmp_path / "r"), "--resume", "--epochs", "2", "--quiet"]) == 0
    assert len(load_history(tmp_path / "r")["epoch"]) == 2
    assert main(["evaluate", str(tmp_path / "r"), "--json", str(tmp_path / "m.json")]) == 0
    text = capsys.readouterr().out
    assert "L1 ×10⁻³" in text and "| pca |" in text and "± " in text
    record = json.loads((tmp_path / "m.json").read_text())
    assert set(record["test"]) == {"model", "mean", "pca"} and set(record["test"]["model"]) == {"l1", "l1_se", "dame", "dame_se"}
    assert main(["ship", str(tmp_path / "r"), "tiny", "--to", str(tmp_path / "shipped")]) == 0
    meta = json.loads((tmp_path / "shipped" / "tiny.json").read_text())["meta"]
    assert "--model baseline" in meta["command"] and "--n-vertices 600" in meta["command"]
    assert meta["command"].endswith(f"dsm-lite ship {tmp_path / 'r'} tiny")


@pytest.mark.slow
def test_a_shipped_file_is_small_and_reproduces_its_recorded_metrics(run, tmp_path):
    from dsm_lite.editing import decode, encode
    from dsm_lite.pretrained import load_pretrained, ship, shipped_metrics
    out, model = run
    metrics = ship(out, tmp_path / "m.pt", command="test")
    assert (tmp_path / "m.pt").stat().st_size < 0.6 * (out / "best.pt").stat().st_size
    shipped = load_pretrained(str(tmp_path / "m.pt"))
    assert json.loads((tmp_path / "m.json").read_text())["metrics"]["test"] == shipped.info["metrics"]["test"]
    assert shipped_metrics(shipped, TrainConfig.from_dict(shipped.config)) == metrics
    data = prepare_data(TrainConfig.from_dict(shipped.config), shipped.pipeline, shipped.representation, features=False)
    P = data.meshes["test"]
    np.testing.assert_allclose(shipped.reconstruct(P), model.reconstruct(P), atol=2e-3)   # float16
    z = encode(shipped, P)
    np.testing.assert_allclose(decode(shipped, *z), shipped.reconstruct(P))


def test_a_stored_config_without_the_newer_settings_keeps_what_its_run_had():
    from dsm_lite.config import FORMER
    stored = {k: v for k, v in TrainConfig(lr=1e-3).to_dict().items() if k not in FORMER}
    old = TrainConfig.from_dict(stored)
    assert (old.schedule, old.patience, old.residual) == ("exponential", 0, "sum")
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()      # a complete dict: as saved
    with pytest.raises(ValueError, match=r"unknown TrainConfig settings \['colour'\]"):
        TrainConfig.from_dict({"colour": 1})


def test_a_run_of_the_older_trainer_is_refused_for_resuming_but_its_best_model_loads(run, tmp_path):
    import shutil
    out, _ = run
    shutil.copytree(out, tmp_path / "old")
    state = torch.load(tmp_path / "old" / "last.pt", weights_only=True)
    for name in state["schedulers"]:              # an ExponentialLR's state, as the older trainer saved
        state["schedulers"][name] = {"gamma": 0.99, "base_lrs": [1e-2], "last_epoch": 8, "_step_count": 9}
    from dsm_lite.checkpoint import save_checkpoint
    save_checkpoint(tmp_path / "old" / "last.pt", state)
    with pytest.raises(ValueError, match="trained by an older dsm_lite"):
        train(tiny(epochs=8), tmp_path / "old", resume=True, progress=False)
    assert load_model(tmp_path / "old" / "best.pt").info["epoch"] == load_model(out / "best.pt").info["epoch"]


# --------------------------------------------------------------------------------------------
# run folders: one training at a time, never another's files


def test_a_second_training_into_a_held_folder_is_refused_and_one_after_it_trains(tmp_path):
    import os
    from dsm_lite.checkpoint import claim_run
    out = tmp_path / "run"
    with claim_run(out):                               # the first training, holding the folder
        for resume in (False, True):
            with pytest.raises(ValueError, match=rf"in use by another training \(pid {os.getpid()} .*started "):
                train(tiny(epochs=1), out, resume=resume, progress=False)
    assert not (out / "config.json").exists()
    train(tiny(epochs=1), out, progress=False)
    assert (out / "last.pt").is_file()
    with pytest.raises(ValueError, match="settings differ"):           # a failed start lets the folder go too
        train(tiny(epochs=1, lr=1e-3), out, resume=True, progress=False)
    with claim_run(out):
        pass


def test_a_training_never_overwrites_files_no_run_wrote(tmp_path):
    (tmp_path / "config.json").write_text("my settings")
    (tmp_path / "losses.png").write_bytes(b"my picture")
    with pytest.raises(ValueError, match=r"holds config.json, losses.png, which no dsm_lite run wrote.*--out"):
        train(tiny(epochs=1), tmp_path, progress=False)
    assert (tmp_path / "config.json").read_text() == "my settings"


@pytest.mark.slow
def test_a_run_killed_in_its_first_epoch_starts_again_in_its_own_folder(tmp_path, monkeypatch):
    def dying(n, batch_size, seed, epoch):
        raise KeyboardInterrupt
    monkeypatch.setattr(train_mod, "_batches", dying)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(epochs=1), tmp_path, progress=False)
    monkeypatch.undo()
    assert (tmp_path / "config.json").is_file() and not (tmp_path / "last.pt").exists()
    train(tiny(epochs=1), tmp_path, progress=False)
    assert (tmp_path / "last.pt").is_file()


@pytest.mark.slow
def test_a_run_folder_from_before_the_marker_still_resumes(run, tmp_path):
    import shutil
    from dsm_lite.checkpoint import RUN_LOCK, RUN_MARKER
    out, _ = run
    shutil.copytree(out, tmp_path / "old")
    for name in (RUN_MARKER, RUN_LOCK):
        (tmp_path / "old" / name).unlink()
    model = train(tiny(epochs=8), tmp_path / "old", resume=True, progress=False, log=lambda *a: None)
    assert model.info["epoch"] == load_model(out / "best.pt").info["epoch"]
    assert (tmp_path / "old" / RUN_MARKER).is_file()


# --------------------------------------------------------------------------------------------
# a run's meshes and the range of its codes


def similarity_residual(A, B):
    """How far B (n, 3) is from A after the best rotation, scale and translation of A, relative to B's size."""
    A, B = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    scale = np.trace(np.diag(S) @ D) / (A ** 2).sum()
    return np.linalg.norm(scale * A @ R - B) / np.linalg.norm(B)


@pytest.mark.slow
def test_run_meshes_of_a_folder_run_are_its_files_aligned_and_start_no_worker(tmp_path, monkeypatch):
    import dsm_lite.store
    from dsm_lite.train import run_meshes
    from conftest import write_spheres
    written, _ = write_spheres(tmp_path / "data")
    cfg = TrainConfig(data=str(tmp_path / "data"), split=(0.5, 0.25, 0.25), n_levels=3, channels=(8, 8, 8, 4),
                      n_basis=4, batch_size=4, epochs=1, refine=0, threads=1, workers=1)
    model = train(cfg, tmp_path / "run", progress=False)
    # as a run that built its store with a worker per core, in chunks small enough for workers to start
    model.config.update(workers=0, chunk=2)
    asked, real = [], dsm_lite.store.open_store
    monkeypatch.setattr(dsm_lite.store, "open_store", lambda *a, **k: asked.append(k["workers"]) or real(*a, **k))
    monkeypatch.setattr(dsm_lite.store, "_pool", lambda workers: pytest.fail("run_meshes started worker processes"))
    data = run_meshes(model)
    assert asked == [1]
    names = list(written)
    found = {}
    for split, P in data.meshes.items():
        assert P.shape == (len(data.people[split]), 162, 3)
        for mesh, person in zip(P, data.people[split]):
            residuals = [similarity_residual(written[name], mesh) for name in names]
            best = int(np.argmin(residuals))
            assert residuals[best] < 1e-6, split                 # a file, moved and scaled (OBJ keeps 8 digits)
            found[names[best]] = (split, person)
    assert sorted(found) == names                                # every file once, in one split
    for folder in {name.split("/")[0] for name in names}:        # a person's variants: one split, one id
        assert len({found[n] for n in names if n.startswith(folder + "/")}) == 1, folder
    assert len({person for _, person in found.values()}) == 4    # and each person an id of its own
    assert [len(data.people[s]) for s in ("train", "val", "test")] == [6, 3, 3]
    np.testing.assert_allclose(data.meshes["train"].mean(axis=0), model.mean, atol=1e-9)   # the model's frame
    for source in (tmp_path / "run", str(tmp_path / "run" / "best.pt")):
        np.testing.assert_array_equal(run_meshes(source).meshes["test"], data.meshes["test"])


@pytest.mark.slow
def test_run_meshes_of_a_synthetic_run_are_its_split_aligned(run):
    from dsm_lite.datasets import train_val_test_split
    from dsm_lite.mesh import align
    from dsm_lite.train import run_meshes
    out, model = run
    cfg = tiny(epochs=8)
    ds = synthetic_faces(n_meshes=cfg.n_meshes, n_vertices=cfg.n_vertices, seed=cfg.data_seed,
                         n_expressions=cfg.n_expressions)
    index = dict(zip(("train", "val", "test"), train_val_test_split(ds, cfg.split, seed=cfg.split_seed)))
    P_train, alignment = align(ds.vertices[index["train"]])
    expected = {"train": P_train, **{s: alignment.align_new(ds.vertices[index[s]])[0] for s in ("val", "test")}}
    for source in (out, out / "best.pt", model):
        data = run_meshes(source)
        for split in expected:
            np.testing.assert_allclose(data.meshes[split], expected[split], atol=1e-12)
            np.testing.assert_array_equal(data.people[split], ds.identity[index[split]])
        np.testing.assert_array_equal(data.faces, ds.faces)
    with pytest.raises(TypeError, match="source must be a run folder, a checkpoint file or a MeshModel, got 3"):
        run_meshes(3)


@pytest.mark.slow
def test_best_pt_records_the_range_of_the_training_codes_and_a_shipped_file_carries_it(run, tmp_path):
    from dsm_lite.checkpoint import export_model, load_checkpoint, save_checkpoint
    from dsm_lite.train import run_meshes
    out, model = run
    data = run_meshes(out)
    codes = model.encode(data.meshes["train"])
    assert set(model.code_range) == {"low", "high"}
    for band, z in zip(("low", "high"), codes):
        lo, hi = model.code_range[band]
        assert lo.shape == hi.shape == z.shape[1:]
        np.testing.assert_allclose(lo, z.min(axis=0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(hi, z.max(axis=0), rtol=1e-5, atol=1e-6)
    assert any((z < model.code_range[b][0] - 1e-6).any() or (z > model.code_range[b][1] + 1e-6).any()
               for b, z in zip(("low", "high"), model.encode(data.meshes["test"])))   # others' codes leave it
    shipped = load_model(export_model(out, tmp_path / "m.pt"))
    for band in ("low", "high"):
        for a, b in zip(shipped.code_range[band], model.code_range[band]):
            np.testing.assert_array_equal(a, b)
    state = load_checkpoint(out / "best.pt")
    del state["code_range"]                                   # a checkpoint from before it was recorded
    assert load_model(save_checkpoint(tmp_path / "old.pt", state)).code_range is None
    assert load_model(out / "last.pt", which="last").code_range is None
