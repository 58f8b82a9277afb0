"""The ``dsm-lite`` command line: one-line errors, flags of bool settings, a folder's store settings, ship --force.

The command's convention, tested here: ``main`` returns 0 on success; a bad command line or one of
the package's own errors prints ``dsm-lite: error: MESSAGE`` on stderr and raises ``SystemExit(2)``.
"""

import argparse
import json

import pytest
from conftest import TINY_NET, cli_failure

from dsm_lite.checkpoint import CheckpointError
from dsm_lite.cli import _add_config_options, _config_from, main
from dsm_lite.store import StoreMismatch, WorkerError


# --------------------------------------------------------------------------------------------
# one-line errors


def test_a_bad_value_is_one_line_on_stderr_with_status_2(tmp_path, capsys):
    status, err = cli_failure(["train", "--out", str(tmp_path / "run"), "--gamma", "2"], capsys)
    assert status == 2
    assert err == "dsm-lite: error: gamma must be in [0, 1], got 2.0\n"
    assert not (tmp_path / "run").exists()


def test_a_missing_run_folder_is_one_line(tmp_path, capsys):
    status, err = cli_failure(["evaluate", str(tmp_path / "nowhere")], capsys)
    assert status == 2
    assert err.startswith("dsm-lite: error: ") and str(tmp_path / "nowhere") in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_a_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "best.pt").write_bytes(b"not a checkpoint, only some bytes" * 10)
    status, err = cli_failure(["evaluate", str(tmp_path / "run")], capsys)
    assert status == 2
    assert err.startswith("dsm-lite: error: ") and str(tmp_path / "run" / "best.pt") in err
    assert err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_raises_the_error_with_its_traceback(tmp_path, capsys, where):
    command = ["train", "--out", str(tmp_path / "run"), "--gamma", "2"]
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\], got 2.0"):
        main(["--debug", *command] if where == "before" else [*command, "--debug"])
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("error", [ValueError("a bad value"), CheckpointError("a bad checkpoint"),
                                   StoreMismatch("a store of other settings"), TypeError("a bad type"),
                                   FileNotFoundError("no such file"), NotADirectoryError("a file, not a folder"),
                                   FileExistsError("already there"), FloatingPointError("the loss became nan"),
                                   TimeoutError("the store is locked"), WorkerError("the workers stopped")])
def test_the_package_s_own_errors_are_one_line(tmp_path, capsys, monkeypatch, error):
    def fails(*args, **kwargs):
        raise error

    monkeypatch.setattr("dsm_lite.train.train", fails)
    status, err = cli_failure(["train", "--out", str(tmp_path / "run")], capsys)
    assert (status, err) == (2, f"dsm-lite: error: {error}\n")


@pytest.mark.parametrize("error", [AttributeError("'NoneType' object has no attribute 'x'"), KeyError("x"),
                                   RuntimeError("a bug")])
def test_an_unexpected_error_keeps_its_traceback(tmp_path, capsys, monkeypatch, error):
    def fails(*args, **kwargs):
        raise error

    monkeypatch.setattr("dsm_lite.train.train", fails)
    with pytest.raises(type(error)):
        main(["train", "--out", str(tmp_path / "run")])
    assert capsys.readouterr().err == ""


# --------------------------------------------------------------------------------------------
# ship --force


def test_ship_refuses_an_existing_name_unless_forced(tmp_path, capsys):
    (tmp_path / "a.pt").write_bytes(b"the model shipped before")
    status, err = cli_failure(["ship", str(tmp_path / "run"), "a", "--to", str(tmp_path)], capsys)
    assert status == 2 and err.startswith(f"dsm-lite: error: {tmp_path / 'a.pt'} exists already")
    assert (tmp_path / "a.pt").read_bytes() == b"the model shipped before"
    # with --force the name is no obstacle: ship goes on to read the run (here: none there)
    status, err = cli_failure(["ship", str(tmp_path / "run"), "a", "--to", str(tmp_path), "--force"], capsys)
    assert status == 2 and err == f"dsm-lite: error: no checkpoint at {tmp_path / 'run'}\n"


# --------------------------------------------------------------------------------------------
# bool settings


def test_a_bool_setting_is_a_flag_pair():
    parser = argparse.ArgumentParser()
    _add_config_options(parser)
    assert parser.parse_args([]).fix_winding is None                   # not given: the config's default
    assert parser.parse_args(["--fix-winding"]).fix_winding is True
    assert parser.parse_args(["--no-fix-winding"]).fix_winding is False
    assert _config_from(parser.parse_args(["--fix-winding"])).fix_winding is True
    assert _config_from(parser.parse_args([])).fix_winding is False
    with pytest.raises(SystemExit):                                    # "False" is not read as true
        parser.parse_args(["--fix-winding", "False"])


# --------------------------------------------------------------------------------------------
# a folder's store settings


@pytest.mark.slow
def test_train_takes_the_split_k_and_refine_of_an_existing_store(tmp_path, capsys):
    from conftest import write_spheres
    data = tmp_path / "spheres"
    write_spheres(data)
    assert main(["features", "--data", str(data), "--split", "0.5", "0.25", "0.25", "--k", "10", "--refine", "0",
                 "--workers", "1", "--quiet"]) == 0
    assert "12 meshes of 162 vertices (train 6, val 3, test 3), k = 10" in capsys.readouterr().out
    assert main(["features", "--data", str(data), "--workers", "1", "--quiet"]) == 0     # checked, not rebuilt
    assert "(train 6, val 3, test 3), k = 10" in capsys.readouterr().out
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), *TINY_NET]) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (config["split"], config["k"], config["refine"]) == ([0.5, 0.25, 0.25], 10, 0)
    # a flag given still wins, and one that disagrees with the store is its StoreMismatch, in one line
    status, err = cli_failure(["train", "--data", str(data), "--out", str(tmp_path / "other"), "--k", "12", *TINY_NET],
                          capsys)
    assert status == 2 and err.startswith("dsm-lite: error: ") and "'k': (10, 12)" in err
    assert err.count("\n") == 1


def test_the_flags_of_a_config_with_a_bool_setting_read_back_as_it(tmp_path):
    from dsm_lite.config import TrainConfig, config_flags
    cfg = TrainConfig(data=str(tmp_path), fix_winding=True, gamma=0.4)
    flags = config_flags(cfg)
    assert "--fix-winding" in flags and "--gamma 0.4" in flags
    parser = argparse.ArgumentParser()
    _add_config_options(parser)
    assert _config_from(parser.parse_args(" ".join(flags).split())) == cfg


def test_probe_takes_families_and_names_a_wrong_one(capsys):
    status, err = cli_failure(["evaluate", "--probe", "--models", "dsm-gamma0.4"], capsys)
    assert status == 2 and "--models with --probe names network families" in err and "['dsm-gamma0.4']" in err
