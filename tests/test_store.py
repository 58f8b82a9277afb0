"""The feature store: the in-memory pipeline's features from chunks on disk, reuse, refusals, bounded memory."""

import json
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
from dsm_lite.store import FeatureSettings, StoreMismatch, build_store, open_store, people_of, pipeline_hash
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
    with pytest.raises(StoreMismatch, match="'k': \\(24, 30\\)"):
        main(args + ["--k", "30"])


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
    settings = FeatureSettings(k=np.int64(12), split_seed=np.int64(3), refine=np.int64(2))
    assert json.loads(json.dumps(settings.to_dict())) == {"pattern": "**/*", "k": 12, "refine": 2,
                                                          "split": [0.85, 0.05, 0.1], "split_seed": 3}
    assert all(type(v) is int for v in (settings.k, settings.split_seed, settings.refine))
