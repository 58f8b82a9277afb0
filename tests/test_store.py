"""The feature store: the in-memory pipeline's features from chunks on disk, reuse, refusals, bounded memory."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import write_folder

from dsm_lite.checkpoint import load_checkpoint
from dsm_lite.config import TrainConfig
from dsm_lite.datasets import load_mesh_folder, train_val_test_split
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import align, save_mesh
import dsm_lite.store
from dsm_lite.store import (FeatureSettings, StoreMismatch, build_store, open_store, people_of, pipeline_hash,
                            stored_settings)
from dsm_lite.train import prepare_data, train

SPLIT = (0.6, 0.2, 0.2)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("faces")
    write_folder(root)
    return root


def _in_memory(folder, split=SPLIT, k=None):
    """The oracle: the whole folder in memory, aligned and encoded as the synthetic data sets are."""
    ds = load_mesh_folder(folder, "**/*")
    parts = train_val_test_split(people_of(ds.names), split, seed=0)
    P_train, alignment = align(ds.vertices[parts[0]])
    pipeline = BandPipeline.fit(P_train, ds.faces, k)
    meshes = [P_train] + [alignment.align_new(ds.vertices[idx])[0] for idx in parts[1:]]
    return dict(zip(("train", "val", "test"), zip(parts, meshes))), pipeline, alignment


def _read(feature):
    return feature[torch.arange(len(feature))].numpy()


@pytest.mark.parametrize("workers", [1, 2])
def test_store_holds_the_in_memory_pipelines_features(folder, tmp_path, workers):
    """Chunks of 5 meshes (the 12 training meshes in 3 chunks), over 1 and 2 worker processes."""
    store = build_store(tmp_path / "store", folder, FeatureSettings(split=SPLIT), workers=workers, chunk=5, progress=False)
    parts, pipeline, alignment = _in_memory(folder)
    assert np.abs(store.pipeline.mean - pipeline.mean).max() < 1e-12          # chunked Procrustes = align
    assert np.abs(store.pipeline.low_rep.std - pipeline.low_rep.std).max() < 1e-12   # merged moments
    assert np.abs(store.pipeline.high_rep.minimum - pipeline.high_rep.minimum).max() < 1e-12
    assert store.alignment.scale == pytest.approx(alignment.scale, rel=1e-13)
    for name, (index, P) in parts.items():
        assert store.index(name).tolist() == index.tolist()
        assert np.abs(store.meshes(name) - P).max() < 1e-12
        low, high = pipeline.encode(P)
        f_low, f_high = store.features(name)
        assert f_low.shape == low.shape and f_high.shape == high.shape
        assert np.abs(_read(f_low) - low).max() < 1e-5 * max(1.0, np.abs(low).max())    # float32 rounding
        assert np.abs(_read(f_high) - high).max() < 1e-6
    assert store.manifest["pipeline_sha256"] == pipeline_hash(store.pipeline)


def test_people_are_the_first_folders():
    assert people_of(["b/1", "a/2", "b/3/c"]).tolist() == [1, 0, 1]
    people = people_of(["x", "a/1", "y", "a/2"])                     # top-level files: one person each
    assert people[1] == people[3] and len({people[0], people[1], people[2]}) == 3


@pytest.fixture()
def built(folder, tmp_path):
    store = build_store(tmp_path / "store", folder, FeatureSettings(split=SPLIT), workers=1, chunk=8, progress=False)
    return store, tmp_path / "store"


def test_a_matching_store_is_reused_not_rebuilt(folder, built):
    store, path = built
    stamp = (path / "train.low.npy").stat().st_mtime_ns
    again = open_store(path, folder, FeatureSettings(split=SPLIT), workers=1, progress=False)
    assert (path / "train.low.npy").stat().st_mtime_ns == stamp
    assert again.manifest == store.manifest and pipeline_hash(again.pipeline) == pipeline_hash(store.pipeline)
    open_store(path, folder, FeatureSettings(split=SPLIT), pipeline=store.pipeline, workers=1, progress=False)


def _copy(folder, dest):
    import shutil
    shutil.copytree(folder, dest)
    return dest


def test_changed_files_are_refused_naming_the_file(folder, tmp_path):
    data = _copy(folder, tmp_path / "data")
    store = tmp_path / "store"
    build_store(store, data, FeatureSettings(split=SPLIT), workers=1, progress=False)
    victim = sorted(data.glob("**/*.ply"))[5]
    name = victim.relative_to(data).as_posix()
    raw = bytearray(victim.read_bytes())
    raw[-40] ^= 0xFF                                  # same size, other contents
    victim.write_bytes(bytes(raw))
    with pytest.raises(StoreMismatch, match=f"{name} changed .*contents differ"):
        open_store(store, data, FeatureSettings(split=SPLIT), workers=1, progress=False)
    victim.unlink()
    with pytest.raises(StoreMismatch, match=f"1 file\\(s\\) gone .* the first '{name}'"):
        open_store(store, data, FeatureSettings(split=SPLIT), workers=1, progress=False)
    (data / "extra.ply").write_bytes((data / sorted(p.relative_to(data).as_posix() for p in data.glob("**/*.ply"))[0])
                                     .read_bytes())
    with pytest.raises(StoreMismatch, match="new file"):
        open_store(store, data, FeatureSettings(split=SPLIT), workers=1, progress=False)


def test_other_settings_or_another_pipeline_are_refused(folder, built):
    store, path = built
    with pytest.raises(StoreMismatch, match="other settings .*'k': \\(24, 12\\)"):
        open_store(path, folder, FeatureSettings(split=SPLIT, k=12), workers=1, progress=False)
    with pytest.raises(StoreMismatch, match="other settings .*split_seed"):
        open_store(path, folder, FeatureSettings(split=SPLIT, split_seed=1), workers=1, progress=False)
    _, other, _ = _in_memory(folder, k=12)
    with pytest.raises(StoreMismatch, match="another pipeline"):
        open_store(path, folder, FeatureSettings(split=SPLIT, k=24), pipeline=other, workers=1, progress=False)


def test_a_file_of_another_connectivity_is_refused(tmp_path):
    data = tmp_path / "data"
    ds = write_folder(data, n_meshes=6, n_expressions=2)
    save_mesh(data / "zz.ply", ds.vertices[0], ds.faces[:, [0, 2, 1]])
    with pytest.raises(ValueError, match="zz.ply: .*one connectivity"):
        build_store(tmp_path / "store", data, FeatureSettings(split=(0.5, 0.25, 0.25)), workers=1, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]     # what the build wrote is gone, lock too


def test_an_unfinished_store_is_built_again(folder, tmp_path):
    path = tmp_path / "store"
    path.mkdir()
    (path / ".dsm_lite_store").write_text("")
    (path / "centred.npy").write_bytes(b"half a file")
    store = open_store(path, folder, FeatureSettings(split=SPLIT), workers=1, progress=False, log=lambda *a: None)
    assert (path / "manifest.json").is_file() and len(store.index("train")) == 12


def test_a_folder_that_is_not_a_store_is_never_deleted(folder, tmp_path):
    (tmp_path / "thesis.txt").write_text("years of work")
    with pytest.raises(ValueError, match="not empty and holds no feature store"):
        open_store(tmp_path, folder, FeatureSettings(split=SPLIT), workers=1, progress=False)
    assert (tmp_path / "thesis.txt").read_text() == "years of work"


def test_the_features_command_builds_then_reuses_the_store(folder, tmp_path, capsys):
    from dsm_lite.cli import main
    args = ["features", "--data", str(folder), "--features", str(tmp_path / "store"), "--split", *map(str, SPLIT),
            "--workers", "1", "--quiet"]
    assert main(args) == 0
    stamp = (tmp_path / "store" / "manifest.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (tmp_path / "store" / "manifest.json").stat().st_mtime_ns == stamp
    assert "24 meshes of 600 vertices (train 12, val 6, test 6), k = 24" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit:              # the package's own error: one line, status 2
        main(args + ["--k", "30"])
    assert exit.value.code == 2
    assert re.match(r"dsm-lite: error: .* other settings .*'k': \(24, 30\)", capsys.readouterr().err)


# the exponential schedule, so that a one-epoch run may resume for a second
TINY = dict(split=SPLIT, n_levels=3, channels=(8, 8, 8, 4), n_basis=4, batch_size=4, lr=1e-2, refine=0, threads=1,
            epochs=2, workers=1, schedule="exponential")


@pytest.mark.slow
def test_training_on_a_folder_reads_the_store_and_resumes(folder, tmp_path):
    cfg = TrainConfig(data=str(folder), features=str(tmp_path / "store"), **TINY)
    data = prepare_data(cfg)
    assert data.features["train"][0].shape == (12, 600, 3) and data.meshes == {}
    train(TrainConfig(**{**cfg.to_dict(), "epochs": 1}), tmp_path / "run", progress=False)
    train(cfg, tmp_path / "run", resume=True, progress=False)
    straight = train(cfg, tmp_path / "straight", progress=False)
    a, b = (load_checkpoint(tmp_path / run / "last.pt")["net"] for run in ("run", "straight"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert straight.info["epoch"] in (0, 1)
    evaluated = prepare_data(cfg, straight.pipeline, features=False)
    assert evaluated.meshes["test"].shape == (6, 600, 3)
    with pytest.raises(ValueError, match="trains DSM only"):
        TrainConfig(data=str(folder), model="baseline")
    assert TrainConfig(data=folder).data == str(folder)                # a Path is kept as its string
    from dsm_lite.cli import main
    with pytest.raises(SystemExit):                  # ship measures on unseen synthetic people: not for folders
        main(["ship", str(tmp_path / "straight"), "folder-model", "--to", str(tmp_path)])


_PEAK = """
import sys
from dsm_lite._memory import TreeMemory, own_peak_mb
from dsm_lite.store import build_store
with TreeMemory() as tree:
    build_store(sys.argv[1], sys.argv[2], workers=2, chunk=16, progress=False)
print(own_peak_mb(), tree.peak_mb)
"""


@pytest.mark.slow
def test_peak_memory_follows_the_chunk_not_the_data_set(tmp_path):
    """Four times the meshes (100 -> 400 at 4,000 vertices: 9.6 -> 38 MB of coordinates, 19 -> 77 MB
    of features) leave the peak resident memory of the main process within a few MB, and of it with
    its two workers within the noise of sampling them every 20 ms, well below the ~115 MB that
    holding the data set would add. Measured: main 163 -> 168 MB; with the workers 502 -> 520 MB,
    520 -> 518 MB, ... from run to run."""
    peaks = {}
    for n in (100, 400):
        write_folder(tmp_path / f"data{n}", n_meshes=n, n_vertices=4000, n_expressions=4, seed=n)
        done = subprocess.run([sys.executable, "-c", _PEAK, str(tmp_path / f"store{n}"), str(tmp_path / f"data{n}")],
                              capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
        peaks[n] = [float(v) for v in done.stdout.split()]      # MB: the main process, it and its workers
    main, tree = (big - small for small, big in zip(peaks[100], peaks[400]))
    assert main < 15, peaks            # VmHWM: exact
    assert tree < 40, peaks            # sampled
    manifest = json.loads((tmp_path / "store400" / "manifest.json").read_text())
    assert manifest["n_meshes"] == 400


def test_settings_are_checked_once_and_old_keywords_name_the_settings_object(folder, tmp_path):
    from dsm_lite.store import FeatureSettings
    with pytest.raises(ValueError, match=r"split must be three non-negative shares summing to 1, got \(0.5, 0.5\)"):
        FeatureSettings(split=(0.5, 0.5))
    with pytest.raises(ValueError, match="k must be an integer >= 1, got 0"):
        FeatureSettings(k=0)
    with pytest.raises(ValueError, match="pattern must be a glob pattern, got ''"):
        FeatureSettings(pattern="")
    assert FeatureSettings(k=None).resolved(1000).k == 40 and FeatureSettings(k=7).resolved(1000).k == 7
    with pytest.raises(TypeError, match=r"open_store: the keyword 'split' was renamed 'settings=FeatureSettings\(split=...\)'"):
        open_store(tmp_path / "s", folder, split=SPLIT)
    with pytest.raises(TypeError, match="build_store: the keyword 'k' was renamed"):
        build_store(tmp_path / "s", folder, k=3)


def test_settings_given_as_numpy_integers_are_kept_as_plain_ones_for_the_manifest():
    settings = FeatureSettings(k=np.int64(12), split_seed=np.int64(3), refine=np.int64(2), fix_winding=np.bool_(True))
    assert json.loads(json.dumps(settings.to_dict())) == {"pattern": "**/*", "k": 12, "refine": 2,
                                                          "split": [0.85, 0.05, 0.1], "split_seed": 3,
                                                          "fix_winding": True}
    assert all(type(v) is int for v in (settings.k, settings.split_seed, settings.refine))
    assert type(settings.fix_winding) is bool
    with pytest.raises(ValueError, match="fix_winding must be True or False, got 'yes'"):
        FeatureSettings(fix_winding="yes")


# --------------------------------------------------------------------------------------------
# meshes the generator did not make; nothing hangs, nothing left behind, nothing foreign removed


def sphere_paths(folder, n_people=8):
    """Write :func:`conftest.write_spheres`'s folder of two variants per person; the files' paths."""
    from conftest import write_spheres
    return [folder / name for name in write_spheres(folder, n_people=n_people, n_variants=2)[0]]


SPHERE_SPLIT = FeatureSettings(split=(0.5, 0.25, 0.25))


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    root = tmp_path_factory.mktemp("spheres")
    sphere_paths(root)
    return root


def _no_pool(workers):
    raise AssertionError(f"a pool of {workers} workers was started")


def test_small_stores_are_built_and_verified_without_workers(spheres, tmp_path, monkeypatch):
    """16 meshes: under two chunks of 64, so no pool even where workers are asked for; in chunks of 4 they
    would be shared out."""
    monkeypatch.setattr(dsm_lite.store, "_pool", _no_pool)
    store = build_store(tmp_path / "store", spheres, SPHERE_SPLIT, workers=2, progress=False)
    assert store.manifest["workers"] == 1 and len(store.index("train")) == 8
    open_store(tmp_path / "store", spheres, SPHERE_SPLIT, workers=2, progress=False)      # verified alone too
    with pytest.raises(AssertionError, match="a pool of 2 workers"):
        build_store(tmp_path / "other", spheres, SPHERE_SPLIT, workers=2, chunk=4, progress=False)


def test_a_process_that_multiprocessing_started_starts_no_workers(spheres, tmp_path, monkeypatch):
    monkeypatch.setattr(dsm_lite.store, "_pool", _no_pool)
    monkeypatch.setattr(dsm_lite.store.multiprocessing, "parent_process", lambda: object())
    store = build_store(tmp_path / "store", spheres, SPHERE_SPLIT, workers=2, chunk=4, progress=False)
    assert store.manifest["workers"] == 1


_NO_GUARD = """
import sys
from dsm_lite.store import FeatureSettings, build_store
build_store(sys.argv[1], sys.argv[2], FeatureSettings(split=(0.5, 0.25, 0.25)), workers=2, chunk=4, progress=False)
"""


@pytest.mark.slow
def test_a_script_without_the_main_guard_fails_at_once_instead_of_hanging(spheres, tmp_path):
    """Each spawned worker imports the script again and meets its build_store call: it refuses, and the
    parent says why (before, the workers waited for the lock the parent held, and it for them)."""
    script = tmp_path / "script.py"
    script.write_text(_NO_GUARD)
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "out" / "store"), str(spheres)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 1
    assert "build_store() was called while this process was starting as a worker process" in done.stderr
    assert re.search(r"WorkerError: the feature store.s 2 worker processes stopped .* `if __name__ == \"__main__\":`",
                     done.stderr)
    assert not (tmp_path / "out").exists()                 # no store, no lock, no folder made for them


def test_a_lock_held_by_another_process_times_out_naming_the_lock(spheres, tmp_path, monkeypatch):
    import fcntl
    monkeypatch.setattr(dsm_lite.store, "LOCK_TIMEOUT", 0.3)
    lock = tmp_path / "store.lock"
    with open(lock, "w") as held:             # another open file: flock refuses it as it would another process
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(TimeoutError, match=f"another process holds the lock {lock} .* for 0.3 s"):
            open_store(tmp_path / "store", spheres, SPHERE_SPLIT, workers=1, progress=False)
    assert not (tmp_path / "store").exists()
    open_store(tmp_path / "store", spheres, SPHERE_SPLIT, workers=1, progress=False)     # released: it goes on


def test_a_rebuild_removes_only_the_files_the_store_wrote(spheres, tmp_path):
    path = tmp_path / "store"
    (path / "mine").mkdir(parents=True)
    (path / ".dsm_lite_store").write_text("")
    (path / "centred.npy").write_bytes(b"half a file")
    (path / ".manifest.json.x1y2.tmp").write_bytes(b"{")          # an interrupted atomic write
    (path / "notes.txt").write_text("kept")
    (path / "mine" / "a.txt").write_text("kept too")
    lines = []
    store = open_store(path, spheres, SPHERE_SPLIT, workers=1, progress=False, log=lines.append)
    assert lines == [f"{path} holds an unfinished feature store (no manifest): building it again, keeping the 2 "
                     "other file(s) in it (mine, notes.txt)"]
    assert (path / "notes.txt").read_text() == "kept" and (path / "mine" / "a.txt").read_text() == "kept too"
    assert not (path / ".manifest.json.x1y2.tmp").exists() and len(store.index("train")) == 8
    assert open_store(path, spheres, SPHERE_SPLIT, workers=1, progress=False).manifest == store.manifest


def test_a_failed_start_leaves_no_store_folder_and_no_lock(spheres, tmp_path):
    """8 people and the default split: refused before anything is written, even the folders above the store."""
    with pytest.raises(ValueError, match=r"rounds to none; .* needs 10 people .* try --split 0.75 0.125 0.125"):
        open_store(tmp_path / "new" / "store", spheres, workers=1, progress=False)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()                                 # a folder given empty stays, empty
    with pytest.raises(ValueError, match="rounds to none"):
        build_store(tmp_path / "empty", spheres, workers=1, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["empty"] and list((tmp_path / "empty").iterdir()) == []


def test_a_mesh_at_another_scale_or_in_two_formats_is_refused(tmp_path):
    import trimesh
    paths = sphere_paths(tmp_path / "data", n_people=4)
    mesh = trimesh.load(paths[5], process=False, maintain_order=True)
    trimesh.Trimesh(mesh.vertices * 1e6, mesh.faces, process=False).export(paths[5])
    with pytest.raises(ValueError, match=r"person_2/variant_1.obj is 1\.\d+e\+06 times the median mesh's size "
                                         r".* 1 of 8 meshes are more than 10 times"):
        build_store(tmp_path / "store", tmp_path / "data", SPHERE_SPLIT, workers=1, progress=False)
    assert not (tmp_path / "store").exists()
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(paths[5])
    save_mesh(paths[5].with_suffix(".ply"), mesh.vertices, mesh.faces)
    with pytest.raises(ValueError, match=r"person_2/variant_1.obj and person_2/variant_1.ply would both be named"):
        build_store(tmp_path / "store", tmp_path / "data", SPHERE_SPLIT, workers=1, progress=False)


def test_fix_winding_is_a_recorded_setting_that_older_manifests_read_as_off(tmp_path):
    import trimesh
    paths = sphere_paths(tmp_path / "data", n_people=4)
    for path in paths:                                        # every file wound the same wrong way
        mesh = trimesh.load(path, process=False, maintain_order=True)
        F = np.asarray(mesh.faces).copy()
        F[:7] = F[:7, [0, 2, 1]]
        trimesh.Trimesh(mesh.vertices, F, process=False).export(path)
    with pytest.raises(ValueError, match=r"load_mesh\(path, fix_winding=True\) from Python, or pass --fix-winding"):
        build_store(tmp_path / "store", tmp_path / "data", SPHERE_SPLIT, workers=1, progress=False)
    repaired = FeatureSettings(split=(0.5, 0.25, 0.25), fix_winding=True)
    store = build_store(tmp_path / "store", tmp_path / "data", repaired, workers=1, progress=False)
    assert store.manifest["settings"]["fix_winding"] is True and stored_settings(tmp_path / "store").fix_winding
    with pytest.raises(StoreMismatch, match=r"'fix_winding': \(True, False\)"):
        open_store(tmp_path / "store", tmp_path / "data", SPHERE_SPLIT, workers=1, progress=False)
    manifest = json.loads((tmp_path / "store" / "manifest.json").read_text())
    del manifest["settings"]["fix_winding"]                   # as a store built before the setting
    (tmp_path / "store" / "manifest.json").write_text(json.dumps(manifest))
    assert stored_settings(tmp_path / "store").fix_winding is False
    with pytest.raises(StoreMismatch, match=r"'fix_winding': \(False, True\)"):
        open_store(tmp_path / "store", tmp_path / "data", repaired, workers=1, progress=False)


def test_stored_settings_are_a_complete_stores_or_none(spheres, tmp_path):
    assert stored_settings(tmp_path / "missing") is None
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / ".dsm_lite_store").write_text("")
    assert stored_settings(tmp_path / "unfinished") is None
    build_store(tmp_path / "store", spheres, FeatureSettings(split=(0.5, 0.25, 0.25), split_seed=3), workers=1,
                progress=False)
    assert stored_settings(tmp_path / "store") == FeatureSettings(split=(0.5, 0.25, 0.25), split_seed=3, k=6)
