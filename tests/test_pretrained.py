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
