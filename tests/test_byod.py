"""Bring your own meshes: the README's folder path, end to end, on meshes the generator did not make.

A folder of deformed icospheres (8 people x 5 variants, OBJ and float32 PLY mixed, each in a
random rigid pose) goes through ``dsm-lite features``, ``train`` (one epoch of a tiny network) and
``evaluate``, then :func:`dsm_lite.train.run_meshes`, encode / edit / decode and the editor, as a
new user following the README would; then the mistakes such a user makes, each refused at the
public entry point with a message that names it, and nothing lost or left behind.
"""

import os
import re
import shutil
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import TINY_NET, cli_failure, write_spheres

from dsm_lite.checkpoint import claim_run, load_model
from dsm_lite.cli import main
from dsm_lite.config import TrainConfig
from dsm_lite.editing import (CodeRangeWarning, FaceEditor, band_directions, band_leakage, decode, edit_band,
                              encode)
from dsm_lite.mesh import save_mesh
from dsm_lite.pretrained import load_pretrained
from dsm_lite.train import run_meshes

pytestmark = pytest.mark.slow

SPLIT = ["--split", "0.5", "0.25", "0.25"]


def spheres(folder, n_people=8):
    """:func:`conftest.write_spheres` with 5 variants a person, every other file re-saved as a
    float32 binary PLY (and its OBJ removed); returns {name as on disk: vertices}, faces."""
    written, F = write_spheres(folder, n_people=n_people, n_variants=5, seed=4)
    files = {}
    for i, (name, V) in enumerate(written.items()):
        if i % 2:
            ply = name[:-len(".obj")] + ".ply"
            trimesh.Trimesh(V.astype(np.float32), F, process=False).export(folder / ply, encoding="binary")
            (folder / name).unlink()
            name, V = ply, V.astype(np.float32).astype(np.float64)
        files[name] = V
    return files, F


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    """A folder of 40 meshes, its feature store (split 4 / 2 / 2 people) and a one-epoch run on it."""
    root = tmp_path_factory.mktemp("byod")
    files, F = spheres(root / "scans")
    assert main(["features", "--data", str(root / "scans"), *SPLIT, "--workers", "1", "--quiet"]) == 0
    # train takes the store's split without being told it again
    assert main(["train", "--data", str(root / "scans"), "--out", str(root / "run"), *TINY_NET]) == 0
    return root, files, F


def test_features_train_evaluate_on_a_folder_of_obj_and_ply_files(folder_run, capsys, monkeypatch):
    root, files, F = folder_run
    cfg = TrainConfig.from_dict(load_model(root / "run" / "best.pt").config)
    assert (cfg.data, cfg.split) == (str(root / "scans"), (0.5, 0.25, 0.25))
    assert os.path.isabs(cfg.data) and "n_meshes" not in cfg.to_dict()      # a folder run's own settings only
    monkeypatch.chdir(root.parent)                          # evaluated from another folder, by absolute paths
    assert main(["evaluate", str(root / "run")]) == 0
    out = capsys.readouterr().out
    assert "**train split**" in out and "**test split**" in out and "| pca | 19 |" in out
    assert "PCA has 19 components, capped from the model's latent size 64" in out    # why its training row is 0


def test_a_run_s_meshes_are_its_files_aligned(folder_run):
    root, files, F = folder_run
    data = run_meshes(root / "run")
    assert {split: len(P) for split, P in data.meshes.items()} == {"train": 20, "val": 10, "test": 10}
    assert {split: len(np.unique(p)) for split, p in data.people.items()} == {"train": 4, "val": 2, "test": 2}
    np.testing.assert_array_equal(data.faces, F)
    raw = np.stack(list(files.values()))
    # every aligned mesh is one of the files under a similarity: its distances to the others' pattern
    for P in data.meshes["train"][:3]:
        gaps = [np.linalg.norm(np.linalg.norm(P - P.mean(0), axis=1) / np.linalg.norm(P - P.mean(0))
                               - np.linalg.norm(V - V.mean(0), axis=1) / np.linalg.norm(V - V.mean(0))) for V in raw]
        assert min(gaps) < 1e-6


# one epoch on 20 meshes leaves the training codes narrowly spread: the test faces' lie outside them
@pytest.mark.filterwarnings("ignore::dsm_lite.editing.CodeRangeWarning")
def test_encode_edit_decode_and_the_editor_on_the_folder_model(folder_run):
    from dsm_lite.viewer import band_editor, change_clim
    root, files, F = folder_run
    model = load_model(root / "run" / "best.pt")
    assert model.code_range is not None
    data = run_meshes(model)
    raw = files["person_0/variant_0.obj"]
    z_low, z_high = encode(model, raw, aligned=False)               # a raw file, aligned by the model
    assert z_low.shape == z_high.shape == (model.config["n_latent"], 4)
    # the model's frame (its stored mean and scale) is the one the store's chunked Procrustes made
    stored = np.concatenate(list(data.meshes.values()))
    aligned = model.align(raw[None])[0]
    assert np.abs(stored - aligned).max(axis=(1, 2)).min() < 1e-6 * np.abs(aligned).max()
    np.testing.assert_allclose(np.concatenate(encode(model, aligned)), np.concatenate((z_low, z_high)), atol=1e-9)
    directions = band_directions(model, data.meshes["train"], "high", 2)
    moved = edit_band(z_low, z_high, "high", directions.step(0, 1.0))
    np.testing.assert_array_equal(moved[0], z_low)                  # the low band's code is untouched
    assert not np.allclose(decode(model, *moved), decode(model, z_low, z_high))
    assert band_leakage(model, z_low, z_high, "high", directions.step(0, 1.0)).shape == ()
    editor = FaceEditor({"mine": model}, data.meshes["test"], data.meshes["train"], n_directions=2)
    view = band_editor(editor)
    size = np.linalg.norm(raw.max(0) - raw.min(0))                  # unit spheres: about 3.5 across
    assert view.viewer.clim == change_clim(model) and size / 100 < view.viewer.clim[1] < size / 10


def test_a_moved_data_folder_is_named_and_can_be_pointed_at(folder_run, tmp_path):
    root, files, F = folder_run
    shutil.copytree(root / "run", tmp_path / "run")
    moved = tmp_path / "moved"
    shutil.copytree(root / "scans", moved)                          # the store travels inside it
    model = load_model(tmp_path / "run" / "best.pt")
    model.config["data"] = str(tmp_path / "gone")                  # as if its folder had been moved away
    with pytest.raises(FileNotFoundError, match=r"the run's data folder .*gone is missing: it may have moved"):
        run_meshes(model)
    assert len(run_meshes(model, data=moved).meshes["test"]) == 10


def test_a_second_training_into_a_held_folder_is_refused(folder_run, tmp_path, capsys):
    root, files, F = folder_run
    with claim_run(tmp_path / "run"):
        status, err = cli_failure(["train", "--data", str(root / "scans"), "--out", str(tmp_path / "run"), *TINY_NET],
                              capsys)
    assert status == 2 and err.startswith(f"dsm-lite: error: {tmp_path / 'run'} is in use by another training (pid ")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_the_user_s_own_files_in_out_are_never_overwritten(folder_run, tmp_path, capsys):
    root, files, F = folder_run
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "config.json").write_text('{"my": "notes"}')
    status, err = cli_failure(["train", "--data", str(root / "scans"), "--out", str(tmp_path / "mine"), *TINY_NET],
                          capsys)
    assert status == 2 and "holds config.json, which no dsm_lite run wrote" in err
    assert (tmp_path / "mine" / "config.json").read_text() == '{"my": "notes"}'


def test_a_folder_run_is_not_shipped(folder_run, tmp_path, capsys):
    root, files, F = folder_run
    status, err = cli_failure(["ship", str(root / "run"), "mine", "--to", str(tmp_path)], capsys)
    assert status == 2 and err.startswith(f"dsm-lite: error: {root / 'run'} was trained on a folder")
    assert not list(tmp_path.iterdir())


def test_too_few_people_for_the_split_says_what_is_needed_and_leaves_nothing(tmp_path, capsys):
    spheres(tmp_path / "scans")
    status, err = cli_failure(["features", "--data", str(tmp_path / "scans"), "--workers", "1", "--quiet"], capsys)
    assert status == 2 and "of 8 people rounds to none" in err and "try --split" in err
    assert sorted(p.name for p in (tmp_path / "scans").iterdir()) == [f"person_{i}" for i in range(8)]


@pytest.mark.parametrize("mistake, message", [
    ("scaled", r"person_3/variant_1.obj is \d\.\d\de\+0[56] times the median mesh.s size"),
    ("two formats", r"person_3/variant_1.obj and person_3/variant_1.ply would both be named"),
    ("truncated", r"person_3/variant_1.obj .*truncated"),
])
def test_a_bad_file_among_good_ones_is_refused_naming_it(tmp_path, capsys, mistake, message):
    files, F = spheres(tmp_path / "scans")
    path = tmp_path / "scans" / "person_3" / "variant_1.obj"
    V = files["person_3/variant_1.obj"]
    if mistake == "scaled":
        save_mesh(path, V * 1e6, F)
    elif mistake == "two formats":
        save_mesh(path.with_suffix(".ply"), V, F)
    else:
        path.write_text(path.read_text().rstrip("\n").rsplit("\n", 1)[0] + "\nf\n")
    status, err = cli_failure(["features", "--data", str(tmp_path / "scans"), *SPLIT, "--workers", "1", "--quiet"], capsys)
    assert status == 2
    assert re.search(message, err), err
    assert not (tmp_path / "scans" / ".dsm_lite_features").exists()


def test_bad_codes_and_bad_arguments_in_python(folder_run):
    root, files, F = folder_run
    model = load_model(root / "run" / "best.pt")
    with pytest.raises(ValueError, match=r"no meshes to encode: P has shape \(0, 162, 3\)"):
        encode(model, np.zeros((0, 162, 3)))
    with pytest.raises(ValueError, match="complex"):
        encode(model, np.zeros((1, 162, 3), dtype=complex))
    with pytest.raises(TypeError, match=r"load_pretrained takes a shipped model's name.*got None"):
        load_pretrained(None)
    z_low, z_high = encode(model, run_meshes(model).meshes["train"][0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", CodeRangeWarning)
        decode(model, z_low, z_high)                                    # a training face's code: no warning
    with pytest.warns(CodeRangeWarning, match="high"):
        decode(model, z_low, np.full_like(z_high, 1e30))


def test_a_checkpoint_with_flipped_bytes_is_refused(folder_run, tmp_path, capsys):
    root, files, F = folder_run
    shutil.copytree(root / "run", tmp_path / "run")
    path = tmp_path / "run" / "best.pt"
    with zipfile.ZipFile(path) as z:                                    # torch's stored (uncompressed) entries
        entry = max(z.infolist(), key=lambda e: e.file_size)
    blob = bytearray(path.read_bytes())
    name_length, extra_length = (int.from_bytes(blob[entry.header_offset + k:entry.header_offset + k + 2], "little")
                                 for k in (26, 28))
    start = entry.header_offset + 30 + name_length + extra_length + entry.file_size // 2   # inside the largest tensor
    blob[start:start + 100] = bytes(255 - b for b in blob[start:start + 100])
    path.write_bytes(bytes(blob))
    status, err = cli_failure(["evaluate", str(tmp_path / "run")], capsys)
    assert status == 2 and err == f"dsm-lite: error: {path} fails its checksum: corrupt (its contents changed after " \
                                  "dsm_lite wrote it); use a good copy, or train again\n"


@pytest.mark.filterwarnings("ignore::dsm_lite.editing.CodeRangeWarning")
def test_the_readme_s_python_runs_on_the_folder_model(folder_run, monkeypatch):
    """README, "Your own meshes", step 4, as printed: with the run and a file of this folder."""
    root, files, F = folder_run
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme[readme.index("## Your own meshes"):readme.index("## Scaling up")]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    code = next(block for block in blocks if "band_editor(" in block)
    code = code.replace("scans/person_017/smile.obj", str(root / "scans" / "person_0" / "variant_0.obj"))
    monkeypatch.chdir(root)                                 # runs/scans/best.pt: the fixture's run, linked there
    (root / "runs").mkdir(exist_ok=True)
    if not (root / "runs" / "scans").exists():
        (root / "runs" / "scans").symlink_to(root / "run")
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["edited"].shape == (162, 3) and not np.allclose(namespace["edited"], namespace["V"])


def test_a_run_resumes_from_its_folder_s_new_place(folder_run, tmp_path, capsys):
    root, files, F = folder_run
    shutil.copytree(root / "run", tmp_path / "run")
    shutil.copytree(root / "scans", tmp_path / "moved")
    assert main(["train", "--out", str(tmp_path / "run"), "--resume", "--data", str(tmp_path / "moved"), "--quiet"]) == 0
    (tmp_path / "moved" / "person_0" / "variant_0.obj").unlink()     # not the run's files any more: refused
    status, err = cli_failure(["train", "--out", str(tmp_path / "run"), "--resume", "--data", str(tmp_path / "moved"),
                               "--quiet"], capsys)
    assert status == 2 and "was built from another file list" in err
