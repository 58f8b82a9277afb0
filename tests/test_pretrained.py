"""The shipped models: each file is small, loads, and reproduces the metrics recorded beside it."""

import json
import re

import pytest

from dsm_lite.config import TrainConfig
from dsm_lite.pretrained import PRETRAINED, PRETRAINED_DIR, load_pretrained, shipped_metrics

MAX_BYTES = 20_000_000


@pytest.mark.slow
@pytest.mark.parametrize("name", PRETRAINED)
def test_a_shipped_model_reproduces_its_recorded_metrics(name):
    path = PRETRAINED_DIR / f"{name}.pt"
    assert path.is_file(), f"{name} is not in {PRETRAINED_DIR} (README: Shipped models)"
    assert path.stat().st_size < MAX_BYTES
    recorded = json.loads(path.with_suffix(".json").read_text())
    model = load_pretrained(name)
    assert model.kind == ("baseline" if name.startswith("baseline") else "dsm")
    metrics = shipped_metrics(model, TrainConfig.from_dict(model.config), splits=("test", "unseen"))
    for split in ("test", "unseen"):
        for method in ("model", "mean", "pca"):
            for key in ("l1", "dame"):
                assert metrics[split][method][key] == pytest.approx(recorded["metrics"][split][method][key], rel=1e-6)


def test_unknown_names_list_the_shipped_ones():
    with pytest.raises(ValueError, match="unknown pretrained model 'dsm-gamma0.7': the shipped models are "
                                         "dsm-gamma1.0, dsm-gamma0.4, baseline-euclidean-std"):
        load_pretrained("dsm-gamma0.7")


@pytest.mark.parametrize("name", PRETRAINED)
def test_a_missing_shipped_model_says_how_to_make_it(name, tmp_path, monkeypatch):
    import dsm_lite.pretrained
    monkeypatch.setattr(dsm_lite.pretrained, "PRETRAINED_DIR", tmp_path)     # an installation without the files
    with pytest.raises(FileNotFoundError, match="Shipped models"):
        load_pretrained(name)


@pytest.mark.parametrize("module, old, new", [
    ("dsm_lite.train", "TrainConfig", "dsm_lite.config.TrainConfig"),
    ("dsm_lite.train", "load_model", "dsm_lite.checkpoint.load_model"),
    ("dsm_lite.train", "read_checkpoint", "dsm_lite.checkpoint.load_checkpoint"),
    ("dsm_lite.train", "unseen_faces", "dsm_lite.pretrained.unseen_dataset"),
    ("dsm_lite.train", "evaluate", "dsm_lite.evaluation.evaluate_model"),
    ("dsm_lite.editing", "load_pretrained", "dsm_lite.pretrained.load_pretrained"),
])
def test_moved_names_raise_an_error_naming_where_they_went(module, old, new):
    import importlib
    with pytest.raises(ImportError, match=f"{module}.{old} was renamed: use {new}"):
        exec(f"from {module} import {old}", {})
    with pytest.raises(ImportError, match=new):
        getattr(importlib.import_module(module), old)


@pytest.mark.parametrize("name", [None, 3, b"dsm-gamma1.0"])
def test_a_name_that_is_neither_a_string_nor_a_path_is_refused_naming_it(name):
    with pytest.raises(TypeError, match=rf"load_pretrained takes a shipped model's name, one of dsm-gamma1.0, "
                                        rf"dsm-gamma0.4, baseline-euclidean-std, .*got {re.escape(repr(name))}"):
        load_pretrained(name)


def test_a_path_that_holds_no_checkpoint_lists_the_shipped_names(tmp_path):
    with pytest.raises(ValueError, match="unknown pretrained model .*nowhere.*: the shipped models are dsm-gamma1.0"):
        load_pretrained(tmp_path / "nowhere")


@pytest.mark.parametrize("existing", ["m.pt", "m.json"])
def test_ship_refuses_an_existing_name_before_any_work(tmp_path, existing):
    from dsm_lite.pretrained import ship
    (tmp_path / existing).write_text("someone's file")
    with pytest.raises(FileExistsError, match=rf"{tmp_path / existing} exists already; .*force=True \(--force\)"):
        ship(tmp_path / "no-run-here", tmp_path / "m.pt")     # refused before the run is even looked for
    assert (tmp_path / existing).read_text() == "someone's file"


@pytest.mark.slow
def test_ship_with_force_replaces_an_existing_name(tmp_path):
    from conftest import train_tiny
    from dsm_lite.pretrained import ship
    train_tiny(tmp_path / "run")
    (tmp_path / "m.pt").write_text("an older model")
    metrics = ship(tmp_path / "run", tmp_path / "m.pt", force=True, command="test")
    assert load_pretrained(str(tmp_path / "m.pt")).info["metrics"] == metrics
    assert json.loads((tmp_path / "m.json").read_text())["meta"]["command"] == "test"
    ship(tmp_path / "run", tmp_path / "n.pt", force=True)     # the command recorded is the one that ran
    assert json.loads((tmp_path / "n.json").read_text())["meta"]["command"].endswith(
        f"dsm-lite ship --force {tmp_path / 'run'} n")
    from dsm_lite.checkpoint import export_model              # the same refusal where any shipped file is written
    with pytest.raises(FileExistsError, match=rf"{tmp_path / 'm.pt'} exists already"):
        export_model(tmp_path / "run", tmp_path / "m.pt")
    export_model(tmp_path / "run", tmp_path / "m.pt", force=True)
