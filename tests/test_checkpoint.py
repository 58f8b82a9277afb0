"""Checkpoint files and run folders: checksums, unsafe pickles, the run lock and foreign files."""

import json
import os
import subprocess
import sys
import zipfile

import pytest
import torch

from dsm_lite.checkpoint import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, RUN_LOCK, RUN_MARKER, CheckpointError,
                                 claim_run, load_checkpoint, plot_history, save_checkpoint)


def small_state():
    """A checkpoint-shaped dict: a large and a small tensor, nested numbers, strings and None."""
    g = torch.Generator().manual_seed(0)
    return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "net": {"weight": torch.randn(50_000, generator=g), "bias": torch.zeros(3, dtype=torch.float64)},
            "history": [{"epoch": 0, "lr": 1e-3, "score": float("inf")}], "representation": None,
            "optimisers": {"low": {"state": {0: {"step": torch.tensor(4.0)}}, "param_groups": [{"betas": (0.9, 0.999)}]}}}


def largest_storage(path):
    """(offset, size) in the file of the largest tensor storage: torch.save writes each storage
    as an uncompressed zip entry, whose data follow a 30-byte local header, its name and extra field."""
    with zipfile.ZipFile(path) as archive:
        entry = max((e for e in archive.infolist() if "/data/" in e.filename), key=lambda e: e.file_size)
    with open(path, "rb") as f:
        f.seek(entry.header_offset)
        header = f.read(30)
    start = entry.header_offset + 30 + int.from_bytes(header[26:28], "little") + int.from_bytes(header[28:30], "little")
    return start, entry.file_size


def test_a_checkpoint_with_flipped_bytes_inside_a_tensor_fails_its_checksum(tmp_path):
    state = small_state()
    path = save_checkpoint(tmp_path / "last.pt", state)
    assert "checksum" not in state                          # the caller's dict is left as it was
    loaded = load_checkpoint(path)
    assert loaded["checksum"].startswith("sha256:") and torch.equal(loaded["net"]["weight"], state["net"]["weight"])
    start, size = largest_storage(path)
    assert size == 50_000 * 4
    data = bytearray(path.read_bytes())
    middle = start + size // 2
    data[middle:middle + 100] = bytes(b ^ 0xFF for b in data[middle:middle + 100])
    path.write_bytes(bytes(data))
    flipped = torch.load(path, weights_only=True)            # torch itself reads it without a word
    assert not torch.equal(flipped["net"]["weight"], state["net"]["weight"])
    with pytest.raises(CheckpointError, match=f"{path} fails its checksum: corrupt"):
        load_checkpoint(path)


def test_a_changed_number_outside_the_tensors_fails_the_checksum_too(tmp_path):
    state = load_checkpoint(save_checkpoint(tmp_path / "a.pt", small_state()))
    state["history"][0]["lr"] = 1e-2                         # rewritten without save_checkpoint: the old checksum
    torch.save(state, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match="fails its checksum"):
        load_checkpoint(tmp_path / "b.pt")
    save_checkpoint(tmp_path / "c.pt", state)                # saved again: a new checksum over the new contents
    assert load_checkpoint(tmp_path / "c.pt")["history"][0]["lr"] == 1e-2


def test_files_without_a_checksum_still_load(tmp_path):
    from dsm_lite.pretrained import PRETRAINED_DIR
    torch.save(small_state(), tmp_path / "old.pt")
    assert "checksum" not in load_checkpoint(tmp_path / "old.pt")
    shipped = load_checkpoint(PRETRAINED_DIR / "dsm-gamma1.0.pt")      # with a checksum once shipped again
    assert "pipeline_compact" in shipped
    shipped.pop("checksum", None)                            # as the shipped files written before checksums
    torch.save(shipped, tmp_path / "shipped.pt")
    assert "pipeline_compact" in load_checkpoint(tmp_path / "shipped.pt")


def test_a_checkpoint_holds_only_what_a_safe_load_reads(tmp_path):
    with pytest.raises(TypeError, match="a checkpoint holds tensors.*got a set"):
        save_checkpoint(tmp_path / "never.pt", {**small_state(), "names": {"a"}})
    assert not (tmp_path / "never.pt").exists()


class Thing:
    """A harmless class of this module: a safe load still refuses to build it."""


class Touch:
    """Pickles as a call of os.system that would create a file."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return os.system, (f"touch {self.path}",)


@pytest.mark.parametrize("payload", ["touch", "thing"])
def test_a_crafted_pickle_is_called_unsafe_and_runs_nothing(tmp_path, payload):
    ran = tmp_path / "ran"
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "net": Touch(ran) if payload == "touch" else Thing()}, tmp_path / "crafted.pt")
    with pytest.raises(CheckpointError, match=r"crafted.pt holds pickled Python objects that a safe load refuses "
                                              r"\(.*GLOBAL .*\); dsm_lite never unpickles code"):
        load_checkpoint(tmp_path / "crafted.pt")
    assert not ran.exists()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")       # bytes torch cannot parse: corrupt
    with pytest.raises(CheckpointError, match=r"corrupt or truncated\?"):
        load_checkpoint(tmp_path / "junk.pt")


def test_a_run_folder_is_claimed_by_one_process_at_a_time(tmp_path):
    out = tmp_path / "run"
    with claim_run(out):
        assert (out / RUN_MARKER).is_file()
        with pytest.raises(ValueError, match=rf"run is in use by another training \(pid {os.getpid()} on .+, "
                                             r"started \d{4}-\d\d-\d\d \d\d:\d\d:\d\d\); wait for it to end"):
            with claim_run(out):
                pass
    with claim_run(out):                                     # released when the first one ended
        pass
    with pytest.raises(KeyError):
        with claim_run(out):
            raise KeyError("a run that fails")
    with claim_run(out):                                     # and when it failed
        pass


_HOLDER = """
import sys, time
from dsm_lite.checkpoint import claim_run
with claim_run(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.mark.slow
def test_the_lock_of_a_killed_process_goes_with_it(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ValueError, match=rf"in use by another training \(pid {holder.pid} on "):
            with claim_run(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()
    with claim_run(tmp_path):
        pass


def test_files_that_no_run_wrote_are_never_claimed(tmp_path):
    (tmp_path / "config.json").write_text("{\"mine\": 1}")
    (tmp_path / "history.csv").write_text("my own numbers\n")
    with pytest.raises(ValueError, match=f"{tmp_path} holds config.json, history.csv, which no dsm_lite run wrote"):
        with claim_run(tmp_path):
            pass
    assert (tmp_path / "config.json").read_text() == "{\"mine\": 1}"
    assert not (tmp_path / RUN_LOCK).exists() and not (tmp_path / RUN_MARKER).exists()
    (tmp_path / "last.pt").write_bytes(b"")                  # a run folder from before the marker
    with claim_run(tmp_path):
        pass
    assert (tmp_path / RUN_MARKER).is_file()
    (tmp_path / "last.pt").unlink()                          # now marked: its own files are its own
    with claim_run(tmp_path):
        pass


def test_a_run_stopped_in_its_first_epoch_before_the_marker_is_its_own(tmp_path):
    from dsm_lite.config import TrainConfig
    (tmp_path / "config.json").write_text(json.dumps(TrainConfig(epochs=3).to_dict()))   # no last.pt, no marker
    with claim_run(tmp_path):
        pass
    assert (tmp_path / RUN_MARKER).is_file()


def test_a_failed_start_in_a_new_folder_leaves_no_folder(tmp_path):
    with pytest.raises(ZeroDivisionError):
        with claim_run(tmp_path / "new"):
            1 / 0
    assert not (tmp_path / "new").exists()
    (tmp_path / "kept").mkdir()                             # a folder that was there already stays
    with pytest.raises(ZeroDivisionError):
        with claim_run(tmp_path / "kept"):
            1 / 0
    assert (tmp_path / "kept").is_dir()
    with pytest.raises(ZeroDivisionError):                  # and one the block wrote into stays, with its files
        with claim_run(tmp_path / "written"):
            (tmp_path / "written" / "history.csv").write_text("epoch\n")
            1 / 0
    assert (tmp_path / "written" / "history.csv").is_file()


def test_a_whole_mesh_history_plots_in_one_panel_saved_beside_the_run(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    val, score = [3, 2, 1.5, 1.8], [3, 2, 1.9, 1.7]            # the score, not the L1, picks the kept epoch: 3
    rows = "epoch,lr,train_whole,train_l1,train_kl,val_l1,seconds,score\n" + "".join(
        f"{e},0.001,{1 / (e + 1)},{1 / (e + 1)},0.1,{v},1.0,{c}\n" for e, (v, c) in enumerate(zip(val, score)))
    (tmp_path / "history.csv").write_text(rows)
    (axes,) = plot_history(tmp_path)
    assert axes.get_title() == "whole mesh" and axes.lines[2].get_xdata()[0] == 3   # the kept epoch
    assert (tmp_path / "losses.png").stat().st_size > 1000


def test_a_history_without_validation_plots_its_training_curves(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    rows = "epoch,lr,train_low,train_high,train_l1_low,train_l1_high,seconds\n" + "".join(
        f"{e},0.001,{1 / (e + 1)},{2 / (e + 1)},{1 / (e + 1)},{2 / (e + 1)},1.0\n" for e in range(3))
    (tmp_path / "history.csv").write_text(rows)
    axes = plot_history(tmp_path)
    assert [ax.get_title() for ax in axes] == ["low band", "high band"]
    assert [[line.get_label() for line in ax.lines] for ax in axes] == [["training"], ["training"]]

