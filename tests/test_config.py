"""TrainConfig: folder runs that travel (absolute paths, a missing folder named), record only their own
settings, and take the store's settings (fix_winding, the default pattern)."""

import os

import pytest

from dsm_lite.config import SYNTHETIC_ONLY, TrainConfig
from dsm_lite.datasets import DEFAULT_PATTERN


def test_a_new_configs_folders_are_made_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = TrainConfig(data="spheres", features=tmp_path / "stores" / ".." / "store")
    assert cfg.data == str(tmp_path / "spheres") and cfg.features == str(tmp_path / "store")
    assert TrainConfig(data="~/spheres").data == os.path.join(os.path.expanduser("~"), "spheres")
    assert TrainConfig().data is None and TrainConfig().features is None


def test_a_stored_config_keeps_its_absolute_folders_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    stored = TrainConfig(data="spheres").to_dict()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert TrainConfig.from_dict(stored).data == str(tmp_path / "spheres")
    older = {**stored, "data": "spheres"}                 # an older run stored the path as it was given
    assert TrainConfig.from_dict(older).data == str(tmp_path / "elsewhere" / "spheres")


def test_store_folder_is_the_features_setting_or_the_data_folders_default(tmp_path):
    assert TrainConfig().store_folder is None
    assert TrainConfig(data=tmp_path).store_folder == str(tmp_path / ".dsm_lite_features")
    assert TrainConfig(data=tmp_path, features=tmp_path / "s").store_folder == str(tmp_path / "s")


def test_a_runs_missing_data_folder_is_named_as_the_runs_and_maybe_moved(tmp_path):
    (tmp_path / "spheres").mkdir()
    cfg = TrainConfig(data=tmp_path / "spheres")
    assert cfg.data_folder() == tmp_path / "spheres"
    (tmp_path / "spheres").rename(tmp_path / "moved")
    with pytest.raises(FileNotFoundError, match=rf"the run's data folder {tmp_path / 'spheres'} is missing: it may "
                                                r"have moved or been removed\. Move it back .*\{\*\*model.config, 'data': NEW\}\)"):
        TrainConfig.from_dict(cfg.to_dict()).data_folder()
    with pytest.raises(FileNotFoundError, match=rf"'features': NEW_STORE if {tmp_path / 'store'} moved too"):
        TrainConfig.from_dict({**cfg.to_dict(), "features": str(tmp_path / "store")}).data_folder()
    with pytest.raises(FileNotFoundError, match=rf"no folder at {tmp_path / 'spheres'} \(data\)"):
        cfg.data_folder()                                 # a new config: the user's own mistake
    with pytest.raises(ValueError, match="synthetic faces: it has no data folder"):
        TrainConfig().data_folder()


def test_a_folder_run_records_only_the_settings_that_apply_to_it(tmp_path):
    cfg = TrainConfig(data=tmp_path)
    assert not set(SYNTHETIC_ONLY) & set(cfg.to_dict())
    assert set(SYNTHETIC_ONLY) <= set(TrainConfig().to_dict())        # a synthetic run keeps them
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    older = {**cfg.to_dict(), "n_meshes": 50, "n_vertices": 900, "data_seed": 3, "n_expressions": 2}
    again = TrainConfig.from_dict(older)                  # an older folder run's checkpoint still loads
    assert again == cfg and (again.n_meshes, again.n_vertices) == (200, 3500)
    synthetic = TrainConfig.from_dict({**TrainConfig().to_dict(), "n_meshes": 50})
    assert synthetic.n_meshes == 50


def test_fix_winding_and_the_pattern_reach_the_feature_settings():
    assert TrainConfig().fix_winding is False and TrainConfig().pattern == DEFAULT_PATTERN == "**/*"
    assert TrainConfig(fix_winding=True).feature_settings.fix_winding is True
    with pytest.raises(ValueError, match="fix_winding must be True or False, got 'no'"):
        TrainConfig(fix_winding="no")
    stored = TrainConfig().to_dict()
    del stored["fix_winding"]                             # a run from before the setting
    assert TrainConfig.from_dict(stored).fix_winding is False
