"""The shipped models: each file is small, loads, and reproduces the metrics recorded beside it."""

import json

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
