"""Features at scale: a folder of meshes aligned, fitted and encoded in chunks, onto disk.

For a data set larger than memory (thousands of scans of 11,500-26,000 vertices), the DSM
network's inputs, the standardised low band and the normalised DR high band
(:class:`~dsm_lite.features.BandPipeline`), are computed once into float32 ``.npy`` files that
training reads batch by batch through memory maps. Every step works on ``chunk`` meshes at a time,
over worker processes, so that peak memory depends on the chunk, not on the data set:

1. **load**: every file is read (workers), checked against the first file's connectivity, hashed,
   centred, and written to a float64 staging array ``centred.npy``;
2. **align**: generalised Procrustes over the training meshes, one chunk at a time, as
   :func:`dsm_lite.mesh.align` does over all of them at once (the same result, to rounding), and
   the validation and test meshes aligned to its mean as :meth:`~dsm_lite.mesh.Alignment.align_new`;
3. **fit**: the eigenbasis of the mean, then (workers) each chunk's bands and the raw DR features
   of its high band, with the statistics of the training chunks merged into the two
   representations' states;
4. **encode**: (workers) each chunk's final float32 features.

A store folder holds ``manifest.json`` (the settings, every file's name, size and BLAKE2 digest,
the split, the pipeline's hash), ``pipeline.npz``, ``alignment.npz``, the staging array, and
``<split>.low.npy`` / ``<split>.high.npy``. The manifest is written last, so an interrupted build
leaves no store that looks complete. :func:`open_store` reuses a complete store and refuses one
whose files, settings or pipeline differ from what is asked (:class:`StoreMismatch`).

A build is checked before it writes anything (the files, the first mesh, the split), holds a lock
beside the store (``<store>.lock``, waited for :data:`LOCK_TIMEOUT` at most), and on failure removes
what it wrote. It removes only files of those names (and their temporaries), never the folder with
whatever else was put in it: other files in a store's folder are kept, through a rebuild too.

Used in: README.md ("Scaling up"): ``dsm-lite features`` and ``dsm-lite train --data FOLDER``
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dsm_lite._checks import check_int, renamed_keywords
from dsm_lite._io import atomic_savez, atomic_write
from dsm_lite.datasets import DEFAULT_PATTERN, check_mesh_sizes, mesh_files, train_val_test_split
from dsm_lite.dr import DEFAULT_REFINE, N_FEATURES, DeformationRepresentation
from dsm_lite.features import BandPipeline, make_representation
from dsm_lite.mesh import (Alignment, check_same_faces, kabsch, load_mesh, mirrored_meshes, procrustes_mean,
                           validate_mesh, warn_mirrored)
from dsm_lite.spectral import SpectralBasis, default_k

__all__ = ["FeatureSettings", "FeatureStore", "StoreMismatch", "WorkerError", "MemmapFeature", "build_store", "open_store",
           "stored_settings", "people_of", "pipeline_hash", "STORE_FORMAT", "STORE_VERSION", "DEFAULT_STORE_NAME",
           "LOCK_TIMEOUT"]

STORE_FORMAT = "dsm_lite.features"
#: Written first into a store being built: only a folder holding it is ever rebuilt (its STORE_FILES removed).
MARKER = ".dsm_lite_store"
STORE_VERSION = 1
#: The store's folder inside the data folder when none is given (``TrainConfig.store_folder``).
DEFAULT_STORE_NAME = ".dsm_lite_features"
SPLITS = ("train", "val", "test")
#: Every file a store writes: a rebuild, or a failed build, removes these (and their temporaries) only.
STORE_FILES = (MARKER, "manifest.json", "pipeline.npz", "alignment.npz", "basis.npz", "centred.npy",
               *(f"{split}.{band}.npy" for split in SPLITS for band in ("low", "high")))
#: Seconds a build or a check waits for the lock another process holds on the same store.
LOCK_TIMEOUT = 600.0


class StoreMismatch(ValueError):
    """A feature store built from other files, other settings or another pipeline than asked."""


class WorkerError(RuntimeError):
    """The store's worker processes stopped before their work was done, or a spawned worker was
    asked to build a store itself (a script without its ``if __name__ == "__main__":`` guard)."""


@dataclass(frozen=True)
class FeatureSettings:
    """What a feature store's contents depend on besides its files: checked once, recorded in its
    manifest (``settings``), and shared with :class:`dsm_lite.config.TrainConfig`
    (``TrainConfig.feature_settings``).

    Attributes
    ----------
    pattern : str
        Glob pattern of the data's files, relative to the data folder.
    k : int or None
        Eigenvectors in the low band (:func:`~dsm_lite.spectral.default_k`, 4 % of n, if None).
    refine : int
        The pipeline's DR refinement steps.
    split : (float, float, float)
        Shares of the people in training, validation and test.
    split_seed : int
        Seed of :func:`~dsm_lite.datasets.train_val_test_split`.
    fix_winding : bool
        Repair inconsistently wound faces of every file on load
        (:func:`dsm_lite.mesh.load_mesh`) instead of refusing them. A manifest written before
        this setting existed reads as False.

    Raises
    ------
    ValueError
        Naming the setting and its value.
    """

    pattern: str = DEFAULT_PATTERN
    k: int | None = None
    refine: int = DEFAULT_REFINE
    split: tuple = (0.85, 0.05, 0.10)
    split_seed: int = 0
    fix_winding: bool = False

    def __post_init__(self):
        if not isinstance(self.pattern, str) or not self.pattern:
            raise ValueError(f"pattern must be a glob pattern, got {self.pattern!r}")
        if self.k is not None:                       # plain ints kept: the manifest is JSON
            object.__setattr__(self, "k", check_int(self.k, "k", 1))
        object.__setattr__(self, "refine", check_int(self.refine, "refine", 0))
        object.__setattr__(self, "split_seed", check_int(self.split_seed, "split_seed", 0))
        if not isinstance(self.fix_winding, (bool, np.bool_)):
            raise ValueError(f"fix_winding must be True or False, got {self.fix_winding!r}")
        object.__setattr__(self, "fix_winding", bool(self.fix_winding))
        try:
            split = tuple(float(f) for f in self.split)
        except (TypeError, ValueError):
            split = ()
        if len(split) != 3 or min(split) < 0 or abs(sum(split) - 1) > 1e-9:
            raise ValueError(f"split must be three non-negative shares summing to 1, got {self.split!r}")
        object.__setattr__(self, "split", split)

    def resolved(self, n_vertices: int) -> "FeatureSettings":
        """These settings with ``k`` given (its default for ``n_vertices`` if None)."""
        return replace(self, k=default_k(n_vertices) if self.k is None else self.k)

    def to_dict(self) -> dict:
        """The settings as the manifest records them (JSON: the split as a list)."""
        return {**asdict(self), "split": list(self.split)}

    @classmethod
    def from_manifest(cls, recorded: dict) -> "FeatureSettings":
        """The settings a manifest records; one it lacks (an older store's) takes its default."""
        return cls(**{f.name: recorded[f.name] for f in fields(cls) if f.name in recorded})


#: The keywords that :func:`open_store` and :func:`build_store` took before :class:`FeatureSettings`.
_SETTINGS_KEYWORDS = {name: f"settings=FeatureSettings({name}=...)" for name in ("pattern", "k", "refine", "split",
                                                                                   "split_seed")}


# --------------------------------------------------------------------------------------------
# files and hashes


def _digest(path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pipeline_hash(pipeline: BandPipeline) -> str:
    """SHA-256 of everything a saved pipeline holds (:meth:`BandPipeline.state_arrays`)."""
    h = hashlib.sha256()
    for key, value in sorted(pipeline.state_arrays().items()):
        a = np.ascontiguousarray(value)
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def people_of(names) -> np.ndarray:
    """Which person each file shows, (B,) int64: the files of one first folder (``person_3/face_01``
    -> ``person_3``) are one person; a file directly in the folder is a person of its own."""
    keys = [("dir", n.split("/", 1)[0]) if "/" in n else ("file", n) for n in names]
    return np.unique(np.array([f"{kind}:{key}" for kind, key in keys]), return_inverse=True)[1].astype(np.int64)


# --------------------------------------------------------------------------------------------
# arrays on disk


def _rows(path, rows):
    """Rows of a ``.npy`` file, copied out of a memory map that is closed again (so no page of the
    file stays mapped, and counted in the resident memory, after the call)."""
    m = np.load(path, mmap_mode="r")
    out = np.array(m[rows])
    del m
    return out


def _write_rows(path, start, values):
    m = np.load(path, mmap_mode="r+")
    m[start:start + len(values)] = values
    m.flush()
    del m


def _new_array(path, shape, dtype):
    np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape).flush()


class MemmapFeature:
    """One feature array of a store, read a batch at a time: ``f[index]`` is a float32 tensor.

    Attributes
    ----------
    path : pathlib.Path
    shape : tuple
        (B, n, c).
    """

    def __init__(self, path):
        self.path = Path(path)
        m = np.load(self.path, mmap_mode="r")
        self.shape = tuple(m.shape)
        del m

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, index):
        import torch
        index = np.asarray(index.tolist() if hasattr(index, "tolist") else index, dtype=np.int64)
        return torch.from_numpy(_rows(self.path, index))

    def __repr__(self):
        return f"MemmapFeature({str(self.path)!r}, shape={self.shape})"


# --------------------------------------------------------------------------------------------
# the store


@dataclass
class FeatureStore:
    """A complete store: its folder, manifest, pipeline and alignment.

    Attributes
    ----------
    path : pathlib.Path
    manifest : dict
    pipeline : BandPipeline
    alignment : Alignment
        Rotations and centroids of every mesh in file order, the common scale and mean.
    """

    path: Path
    manifest: dict
    pipeline: BandPipeline
    alignment: Alignment

    def index(self, split) -> np.ndarray:
        """File indices (b,) of a split, in the order of its feature rows."""
        return np.asarray(self.manifest["splits"][split], dtype=np.int64)

    def features(self, split) -> tuple:
        """(F_low, F_high) of a split as :class:`MemmapFeature` arrays ((b, n, 3) and (b, n, 9))."""
        return MemmapFeature(self.path / f"{split}.low.npy"), MemmapFeature(self.path / f"{split}.high.npy")

    def people(self, split) -> np.ndarray:
        return np.asarray(self.manifest["people"], dtype=np.int64)[self.index(split)]

    def meshes(self, split) -> np.ndarray:
        """The aligned meshes (b, n, 3) of a split, in memory (for evaluation)."""
        rows = self.index(split)
        Q = _rows(self.path / "centred.npy", rows)
        return self.alignment.scale * Q @ np.swapaxes(self.alignment.rotations[rows], -1, -2)


@renamed_keywords("open_store", **_SETTINGS_KEYWORDS)
def open_store(store, data, settings: FeatureSettings = FeatureSettings(), *, pipeline=None, workers=0, chunk=64,
               verify=True, progress=True, log=print) -> FeatureStore:
    """The feature store of a folder of meshes: reused if it matches, built if there is none.

    Parameters
    ----------
    store : str or os.PathLike
        The store's folder.
    data : str or os.PathLike
        The folder of OBJ/PLY/OFF meshes (one connectivity; subfolders are people, see
        :func:`people_of`).
    settings : FeatureSettings
        The files' pattern, ``k``, the refinement, the split by people and the winding repair.
    pipeline : BandPipeline, optional
        A fitted pipeline (from a checkpoint being resumed) the store must have been built with,
        or, for a new store, is used instead of fitting one.
    workers : int
        Worker processes (0: one per CPU core, at most 8); see Notes.
    chunk : int
        Meshes per step.
    verify : bool
        Re-hash every file of a store being reused (else only names and sizes are compared).
    progress : bool
        tqdm progress bars.
    log : callable
        Called with a line of text when an unfinished store is built again.

    Returns
    -------
    FeatureStore

    Raises
    ------
    StoreMismatch
        If ``store`` holds a complete store of other files (naming the first added, missing or
        changed one), other settings, or another pipeline than ``pipeline``.
    ValueError
        If ``store`` holds other files but no store, and as :func:`build_store`.
    TimeoutError
        If another process holds the store's lock (``<store>.lock``) for :data:`LOCK_TIMEOUT`.
    RuntimeError
        If worker processes could not run (see Notes).

    Notes
    -----
    **The** ``__main__`` **rule.** With more than one worker, the work runs in processes that
    ``multiprocessing`` spawns, and each of them imports the calling script again. A script that
    calls this function (or ``dsm_lite.train.train`` or ``prepare_data`` on a folder) at its top
    level must keep that code under ``if __name__ == "__main__":``. Without the guard the workers
    refuse to run the script's call, and this call fails with a ``RuntimeError`` that says so
    rather than waiting for them forever; ``workers=1`` needs no guard. A store of fewer than two
    chunks of meshes is built and verified in this process alone, and so is every store opened in
    a process that ``multiprocessing`` started (a worker never starts workers of its own).
    Notebooks and ``python -c`` need no guard.

    An unfinished store (a folder holding the store's marker but no manifest: an interrupted
    build) is built again: its files are removed, and anything else in the folder is kept.
    """
    _refuse_while_starting_a_worker("open_store")
    store, data = Path(store), Path(data)
    chunk = check_int(chunk, "chunk", 1)
    check_int(workers, "workers", 0)
    with _locked(store):
        manifest_path = store / "manifest.json"
        if manifest_path.is_file():
            manifest = json.loads(manifest_path.read_text())
            fix = f"remove {store} to build it again, or give another store folder (--features)"
            files = mesh_files(data, settings.pattern)
            _check_settings(manifest, store, settings, fix)
            _check_files(manifest, store, data, files, fix)
            if verify:
                with _Workers(workers, len(files), chunk) as pool:
                    _check_digests(manifest, store, data, pool, chunk, progress, fix)
            _check_pipeline(manifest, store, pipeline, fix)
            return _load_store(store, manifest)
        unfinished = store.exists() and any(store.iterdir())
        if unfinished and not (store / MARKER).is_file():
            raise ValueError(f"{store} is not empty and holds no feature store: give an empty or new folder "
                             "for the store (--features)")
        build = _Build(store, data, settings, chunk)         # checks what it can before removing or writing
        if unfinished:
            kept = _remove_store_files(store)
            log(f"{store} holds an unfinished feature store (no manifest): building it again"
                + (f", keeping the {len(kept)} other file(s) in it ({', '.join(kept[:3])})" if kept else ""))
        return build.run(pipeline, workers, progress)


def stored_settings(store) -> FeatureSettings | None:
    """The settings a complete feature store was built with, as its manifest records them.

    Parameters
    ----------
    store : str or os.PathLike
        The store's folder.

    Returns
    -------
    FeatureSettings or None
        The recorded settings (``k`` resolved); None where ``store`` holds no complete store of
        this version (no folder, no manifest, or a manifest of another format), which
        :func:`open_store` would build, or refuse, itself.

    Notes
    -----
    ``dsm-lite train --data X`` takes the settings that it is not given from X's store this way,
    so that a store built by ``dsm-lite features --split ...`` is reused without repeating them.
    """
    path = Path(store) / "manifest.json"
    if not path.is_file():
        return None
    manifest = json.loads(path.read_text())
    if manifest.get("format") != STORE_FORMAT or manifest.get("version") != STORE_VERSION:
        return None
    return FeatureSettings.from_manifest(manifest["settings"])


def _refuse_while_starting_a_worker(where):
    """Refuse to build or check a store in a spawned process that is still importing its parent's
    script: its parent waits for it (and may hold the store's lock), so the store would never come."""
    # The flag multiprocessing's own check reads (spawn._check_not_importing_main) for the same mistake.
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise WorkerError(f"{where}() was called while this process was starting as a worker process: the "
                           f"script that started it calls {where}() at its top level, and every worker that "
                           "multiprocessing spawns imports that script again. Put the script's code under "
                           "`if __name__ == \"__main__\":`, or pass workers=1 (--workers 1)")


@contextmanager
def _locked(store, timeout=None):
    """Hold an exclusive lock on ``<store>.lock`` (beside the store): one build at a time, and no
    run reads a store another is building.

    Waits ``timeout`` seconds at most (:data:`LOCK_TIMEOUT` if None), then raises ``TimeoutError``
    naming the lock. A lock file this call created is removed again, with the folders created for
    it, when the work under the lock fails (which removes what it wrote); one left by an earlier
    build stays, as does the lock file of a store that was built or checked.
    """
    import fcntl
    timeout = LOCK_TIMEOUT if timeout is None else timeout
    lock = store.parent / f"{store.name}.lock"
    new_folders = [folder for folder in (lock.parent, *lock.parent.parents) if not folder.exists()]
    deadline = time.monotonic() + timeout
    while True:
        try:
            lock.parent.mkdir(parents=True, exist_ok=True)
            try:
                fd, created = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL), True
            except FileExistsError:
                fd, created = os.open(lock, os.O_RDWR), False
        except OSError as err:
            raise ValueError(f"cannot create the feature store at {store} ({err}); give a writable folder "
                             "(--features)") from None
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    os.close(fd)
                    raise TimeoutError(f"another process holds the lock {lock} on the feature store {store} (it "
                                       f"is building or checking the store) and has for {timeout:g} s: wait for "
                                       "it to finish, then run again") from None
                time.sleep(0.2)
        try:                                 # a holder that removed the file left this lock on nothing
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        yield
    except BaseException:
        if created:                           # a failed build removed what it wrote: nothing is left
            lock.unlink(missing_ok=True)
            for folder in new_folders:        # the deepest first; one that holds something stays
                try:
                    folder.rmdir()
                except OSError:
                    break
        raise
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _remove_store_files(store) -> list:
    """Remove the files a store writes (:data:`STORE_FILES` and their atomic-write temporaries) from
    ``store``; returns the names of everything else there, which stays."""
    for name in STORE_FILES:
        (store / name).unlink(missing_ok=True)
        for temporary in store.glob(f".{name}.*.tmp"):
            temporary.unlink(missing_ok=True)
    return sorted(p.name for p in store.iterdir()) if store.is_dir() else []


def _load_store(store, manifest):
    pipeline = BandPipeline.load(store / "pipeline.npz")
    with np.load(store / "alignment.npz") as a:
        alignment = Alignment(a["rotations"], a["centroids"], float(a["scale"]), a["mean"], int(a["n_iterations"]))
    return FeatureStore(store, manifest, pipeline, alignment)


def _check_settings(manifest, store, settings, fix):
    if manifest.get("format") != STORE_FORMAT or manifest.get("version") != STORE_VERSION:
        raise StoreMismatch(f"{store} is not a dsm_lite feature store of version {STORE_VERSION} "
                            f"(format {manifest.get('format')!r}, version {manifest.get('version')!r})")
    stored = FeatureSettings.from_manifest(manifest["settings"]).to_dict()
    asked = settings.resolved(manifest["n_vertices"]).to_dict()
    diff = {key: (stored[key], asked[key]) for key in asked if stored[key] != asked[key]}
    if diff:
        raise StoreMismatch(f"{store} was built with other settings (stored, asked): {diff}; {fix}")


def _check_files(manifest, store, data, files, fix):
    names = [f["name"] for f in manifest["files"]]
    if names != files:
        added, missing = sorted(set(files) - set(names)), sorted(set(names) - set(files))
        what = (f"{len(added)} new file(s) in {data}, the first {added[0]!r}" if added else
                f"{len(missing)} file(s) gone from {data}, the first {missing[0]!r}")
        raise StoreMismatch(f"{store} was built from another file list: {what}; {fix}")
    for f in manifest["files"]:
        size = (data / f["name"]).stat().st_size
        if size != f["size"]:
            raise StoreMismatch(f"{data / f['name']} changed since {store} was built (size {f['size']} -> "
                                f"{size} bytes); {fix}")


def _check_digests(manifest, store, data, pool, chunk, progress, fix):
    digests = pool.map(_digest, [data / f["name"] for f in manifest["files"]], progress, "verify files",
                       chunksize=chunk, unit="file")
    for f, digest in zip(manifest["files"], digests):
        if digest != f["blake2b"]:
            raise StoreMismatch(f"{data / f['name']} changed since {store} was built (its contents differ); {fix}")


def _check_pipeline(manifest, store, pipeline, fix):
    if pipeline is not None and pipeline_hash(pipeline) != manifest["pipeline_sha256"]:
        raise StoreMismatch(f"{store} was built with another pipeline than the one given (hash "
                            f"{manifest['pipeline_sha256'][:12]}... against {pipeline_hash(pipeline)[:12]}...); {fix}")


# --------------------------------------------------------------------------------------------
# workers


def _pool(workers):
    """Worker processes, spawned (a forked copy of a process running torch's threads may deadlock),
    one BLAS thread each."""
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_init_worker)


def _n_workers(workers):
    workers = check_int(workers, "workers", 0)
    return workers or min(os.cpu_count() or 1, 8)


class _Workers:
    """Worker processes for ``n_items`` items in chunks of ``chunk``, or this process alone: for
    ``workers=1``, for fewer than two chunks (nothing to share out), and in a process that
    multiprocessing started (so that workers never start workers)."""

    def __init__(self, workers, n_items, chunk):
        alone = n_items < 2 * chunk or multiprocessing.parent_process() is not None
        self.n = 1 if alone else _n_workers(workers)
        self.pool = _pool(self.n) if self.n > 1 else None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.pool is not None:             # after a failed task, the chunks not started are dropped
            self.pool.shutdown(wait=True, cancel_futures=exc[0] is not None)

    def imap(self, fn, items, progress, desc, chunksize=1, unit="chunk"):
        """``fn(item) for item in items``, in order, as they finish, with a progress bar."""
        from tqdm.auto import tqdm
        values = map(fn, items) if self.pool is None else self._results(fn, items, chunksize)
        return tqdm(values, total=len(items), desc=desc, disable=not progress, unit=unit)

    def map(self, fn, items, progress, desc, chunksize=1, unit="chunk"):
        """``[fn(item) for item in items]``, in order, with a progress bar."""
        return list(self.imap(fn, items, progress, desc, chunksize, unit))

    def _results(self, fn, items, chunksize):
        try:
            yield from self.pool.map(fn, items, chunksize=chunksize)
        except concurrent.futures.process.BrokenProcessPool:
            raise WorkerError(
                f"the feature store's {self.n} worker processes stopped before their work was done (their "
                "messages are above). A script must keep its code under `if __name__ == \"__main__\":` (each "
                "spawned worker imports the script again); a worker killed for lack of memory needs a smaller "
                "chunk (--chunk); workers=1 (--workers 1) works in this process alone") from None


class LoadTask(NamedTuple):
    """Read files ``names`` of ``folder`` into rows ``start:`` of the staging array ``staging``."""
    folder: str
    names: list
    start: int
    staging: str
    n_vertices: int
    faces: np.ndarray
    fix_winding: bool


class FitTask(NamedTuple):
    """Bands and raw DR features of the meshes ``rows`` into rows ``out_start:`` of ``out_name``."""
    store: str
    rows: np.ndarray
    out_name: str
    out_start: int
    rotations: np.ndarray
    scale: float
    is_train: bool


class EncodeTask(NamedTuple):
    """Final features of the meshes ``rows`` into rows ``start:`` of a split's two arrays."""
    store: str
    rows: np.ndarray
    split: str
    start: int
    rotations: np.ndarray
    scale: float


def _load_task(task: LoadTask):
    """Load a chunk of files, check them against the first file's faces, write them centred."""
    folder, names, start, staging, n, faces, fix_winding = task
    digests, centroids, sizes, block = [], [], [], []
    for name in names:
        path = Path(folder) / name
        digests.append((_digest(path), path.stat().st_size))
        V, F = load_mesh(path, fix_winding=fix_winding)
        if V.shape[0] != n:
            raise ValueError(f"{name} has {V.shape[0]} vertices but the first file has {n}; "
                             "all meshes must share one connectivity")
        try:
            check_same_faces(F, faces, "the first file's")
        except ValueError as error:
            raise ValueError(f"{name}: {error}; all meshes must share one connectivity") from None
        c = V.mean(axis=0)
        centroids.append(c)
        sizes.append(np.linalg.norm(V - c))
        block.append(V - c)
    _write_rows(staging, start, np.stack(block))
    return digests, np.stack(centroids), np.array(sizes)


_WORKER = {}


def _init_worker():
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)           # the processes share the cores: one BLAS thread each


def _fit_task(task: FitTask):
    """Bands and raw DR features of a chunk: writes the DR features, returns the training statistics."""
    store, rows, out_name, out_start, rotations, scale, is_train = task
    basis, dr, mean = _worker_basis(store)
    P = scale * _rows(Path(store) / "centred.npy", rows) @ np.swapaxes(rotations, -1, -2)
    low, high = basis.split(P - mean)
    raw = dr.encode(high + mean)
    _write_rows(Path(store) / out_name, out_start, raw.astype(np.float32))
    if not is_train:
        return None
    low = low + mean
    flat = raw.reshape(-1, N_FEATURES)
    return len(rows), low.mean(axis=0), ((low - low.mean(axis=0)) ** 2).sum(axis=0), flat.min(axis=0), flat.max(axis=0)


def _worker_basis(store):
    """(basis, DR solver, mean) of a store being built: a given pipeline's, or the new basis's."""
    key = ("basis", str(store))
    if key not in _WORKER:
        _WORKER.clear()
        if (Path(store) / "pipeline.npz").is_file():
            pipeline = BandPipeline.load(Path(store) / "pipeline.npz")
            _WORKER[key] = pipeline.basis, pipeline.dr, pipeline.mean
        else:
            basis = SpectralBasis.load(Path(store) / "basis.npz")
            _WORKER[key] = basis, DeformationRepresentation(basis.vertices, basis.faces), basis.vertices
    return _WORKER[key]


def _worker_pipeline(store):
    key = ("pipeline", str(store))
    if key not in _WORKER:
        _WORKER.clear()
        _WORKER[key] = BandPipeline.load(Path(store) / "pipeline.npz")
    return _WORKER[key]


def _encode_task(task: EncodeTask):
    """A chunk's final float32 features, from its aligned meshes and its raw DR features."""
    store, rows, split, start, rotations, scale = task
    pipeline = _worker_pipeline(store)
    P = scale * _rows(Path(store) / "centred.npy", rows) @ np.swapaxes(rotations, -1, -2)
    low = pipeline.low_rep.forward(pipeline.low_band(P))
    high_path = Path(store) / f"{split}.high.npy"
    raw = _rows(high_path, np.arange(start, start + len(rows))).astype(np.float64)
    _write_rows(Path(store) / f"{split}.low.npy", start, low.astype(np.float32))
    _write_rows(high_path, start, pipeline.high_rep.normalise(raw).astype(np.float32))


# --------------------------------------------------------------------------------------------
# building


def _chunks(index, chunk):
    return [index[i:i + chunk] for i in range(0, len(index), chunk)]


class _Moments:
    """Population mean and standard deviation of (n, 3) arrays, merged chunk by chunk (Chan et al.'s
    pairwise update), with the per-channel extremes of the DR features beside them."""

    def __init__(self):
        self.count, self.mean, self.m2, self.minimum, self.maximum = 0, None, None, None, None

    def add(self, count, mean, m2, minimum, maximum):
        if self.mean is None:
            self.count, self.mean, self.m2, self.minimum, self.maximum = count, mean, m2, minimum, maximum
            return
        delta, total = mean - self.mean, self.count + count
        self.mean = self.mean + delta * (count / total)
        self.m2 = self.m2 + m2 + delta ** 2 * (self.count * count / total)
        self.count = total
        self.minimum, self.maximum = np.minimum(self.minimum, minimum), np.maximum(self.maximum, maximum)

    @property
    def std(self):
        return np.sqrt(self.m2 / self.count)


def _procrustes(staging, train, sizes, chunk, max_iter=100, tol=1e-13):
    """Generalised Procrustes over the centred training meshes, a chunk at a time.

    The iteration of :func:`dsm_lite.mesh.align` with its defaults (the first mesh as reference):
    returns the rotations (b, 3, 3), the scale and the aligned mean (n, 3), and the iterations.
    """
    Q0 = _rows(staging, train[:1])[0]

    def update(mean):
        total = np.zeros_like(mean)
        for rows in _chunks(train, chunk):
            Q = _rows(staging, rows)
            total += (Q @ np.swapaxes(kabsch(Q, mean[None]), -1, -2)).sum(axis=0)
        return total / len(train)

    mean, iteration = procrustes_mean(update, Q0, sizes[0], max_iter, tol)
    G = kabsch(mean, Q0)
    frame = (mean @ G.T)[None]
    rotations, radius, total, mirrored = [], 0.0, np.zeros_like(mean), 0
    for rows in _chunks(train, chunk):
        Q = _rows(staging, rows)
        mirrored += mirrored_meshes(Q, mean).size
        R = kabsch(Q, frame)
        rotated = Q @ np.swapaxes(R, -1, -2)
        radius = max(radius, float(np.linalg.norm(rotated, axis=-1).max()))
        total += rotated.sum(axis=0)
        rotations.append(R)
    if mirrored:
        warn_mirrored(f"{mirrored} of {len(train)} training meshes are mirror images of the data set's mean")
    scale = 1.0 / radius
    return np.concatenate(rotations), scale, scale * total / len(train), iteration


@renamed_keywords("build_store", **_SETTINGS_KEYWORDS)
def build_store(store, data, settings: FeatureSettings = FeatureSettings(), *, pipeline=None, workers=0, chunk=64,
                progress=True) -> FeatureStore:
    """Build the feature store of a folder of meshes (see the module's docstring and :func:`open_store`).

    Parameters are :func:`open_store`'s; so is the ``__main__`` rule for scripts (its Notes): with
    more than one worker, a script that calls this at its top level must keep that code under
    ``if __name__ == "__main__":``, or it fails with a ``RuntimeError`` saying so.

    Returns
    -------
    FeatureStore

    Raises
    ------
    ValueError
        For a file whose connectivity differs from the first file's, or whose size is far from the
        others' (:func:`~dsm_lite.datasets.check_mesh_sizes`), naming it; bad settings, a split the
        people cannot fill (:func:`~dsm_lite.datasets.train_val_test_split`), or ``store`` already
        holding something. The files, the first mesh and the split are checked before anything is
        written; a build that fails later removes what it wrote.
    TimeoutError
        If another process holds the store's lock for :data:`LOCK_TIMEOUT`.
    RuntimeError
        If worker processes could not run (:func:`open_store`'s Notes).
    """
    _refuse_while_starting_a_worker("build_store")
    store, data = Path(store), Path(data)
    chunk = check_int(chunk, "chunk", 1)
    check_int(workers, "workers", 0)
    with _locked(store):
        if store.exists() and any(store.iterdir()):
            raise ValueError(f"{store} is not empty; give an empty or new folder for the feature store")
        return _Build(store, data, settings, chunk).run(pipeline, workers, progress)


class _Build:
    """The four steps of :func:`build_store` over one store folder and its files; made (the files
    listed, the first mesh read, the split drawn) before anything is written."""

    def __init__(self, store, data, settings, chunk):
        self.store, self.data, self.chunk = store, data, chunk
        self.files = mesh_files(data, settings.pattern)
        self.V0, self.F0 = load_mesh(data / self.files[0], fix_winding=settings.fix_winding)
        self.settings = settings.resolved(self.V0.shape[0])
        self.people = people_of(self.files)
        self.parts = dict(zip(SPLITS, train_val_test_split(self.people, settings.split, seed=settings.split_seed)))
        self.staging = store / "centred.npy"
        self.digests = self.pool = self.progress = None

    def run(self, pipeline: BandPipeline | None, workers, progress) -> FeatureStore:
        """Write the store; on any failure, remove what was written (and the folder, if made here)."""
        made = not self.store.exists()
        self.store.mkdir(parents=True, exist_ok=True)
        (self.store / MARKER).write_text("a dsm_lite feature store; see manifest.json\n")
        _WORKER.clear()                  # (when the work runs in this process) nothing of an earlier store
        try:
            with _Workers(workers, len(self.files), self.chunk) as self.pool:
                self.progress = progress
                alignment = self.align(*self.load())
                pipeline = self.fit(alignment, pipeline)
                self.encode(alignment)
                return FeatureStore(self.store, self.write_manifest(pipeline), pipeline, alignment)
        except BaseException:
            if not _remove_store_files(self.store) and made:
                self.store.rmdir()
            raise

    @property
    def n_vertices(self):
        return self.V0.shape[0]

    def _tasks(self):
        """(split, start, rows) of every chunk of every split."""
        return [(name, start, rows) for name, index in self.parts.items()
                for start, rows in zip(range(0, len(index), self.chunk), _chunks(index, self.chunk))]

    def load(self):
        """1. Every file read, checked, hashed and centred into the staging array: (centroids, sizes)."""
        _new_array(self.staging, (len(self.files), self.n_vertices, 3), np.float64)
        tasks = [LoadTask(str(self.data), self.files[i:i + self.chunk], i, str(self.staging), self.n_vertices, self.F0,
                          self.settings.fix_winding) for i in range(0, len(self.files), self.chunk)]
        loaded = self.pool.map(_load_task, tasks, self.progress, "load meshes")
        self.digests = [d for part in loaded for d in part[0]]
        centroids = np.concatenate([part[1] for part in loaded])
        sizes = np.concatenate([part[2] for part in loaded])
        check_mesh_sizes(sizes, self.files)
        return centroids, sizes

    def align(self, centroids, sizes) -> Alignment:
        """2. The training meshes by generalised Procrustes, the others to their mean."""
        from tqdm.auto import tqdm
        train = self.parts["train"]
        R_train, scale, mean, iterations = _procrustes(self.staging, train, sizes[train], self.chunk)
        rotations = np.zeros((len(self.files), 3, 3))
        rotations[train] = R_train
        others = np.concatenate([self.parts["val"], self.parts["test"]])
        for rows in tqdm(_chunks(others, self.chunk), desc="align", disable=not self.progress or not len(others)):
            rotations[rows] = kabsch(_rows(self.staging, rows), mean[None] / scale)
        atomic_savez(self.store / "alignment.npz", rotations=rotations, centroids=centroids, scale=np.float64(scale),
                     mean=mean, n_iterations=np.int64(iterations))
        return Alignment(rotations, centroids, scale, mean, iterations)

    def fit(self, alignment: Alignment, pipeline: BandPipeline | None) -> BandPipeline:
        """3. The eigenbasis of the mean (or the given pipeline's), then both bands' training statistics."""
        mean, faces = validate_mesh(alignment.mean, self.F0, check_winding=True)
        if pipeline is None:
            basis = SpectralBasis.from_mesh(mean, faces, self.settings.k)
            basis.save(self.store / "basis.npz")
        else:
            pipeline.check_faces(faces)
            basis = pipeline.basis
            pipeline.save(self.store / "pipeline.npz")
        n = self.n_vertices
        for name, rows in self.parts.items():
            _new_array(self.store / f"{name}.low.npy", (len(rows), n, 3), np.float32)
            _new_array(self.store / f"{name}.high.npy", (len(rows), n, N_FEATURES), np.float32)
        tasks = [FitTask(str(self.store), rows, f"{name}.high.npy", start, alignment.rotations[rows], alignment.scale,
                         name == "train") for name, start, rows in self._tasks()]
        moments = _Moments()
        for stats in self.pool.imap(_fit_task, tasks, self.progress, "fit bands"):
            if stats is not None:               # merged as they come: nothing kept per chunk
                moments.add(*stats)
        if pipeline is None:
            low_rep = make_representation("standardised_euclidean").load_state_dict(
                {"n_vertices": np.int64(n), "mean": moments.mean, "std": moments.std})
            dr = DeformationRepresentation(mean, faces)
            high_rep = make_representation("normalised_dr", dr=dr, refine=self.settings.refine,
                                           weights=basis.mass).load_state_dict(
                {"n_vertices": np.int64(n), "minimum": moments.minimum, "maximum": moments.maximum})
            pipeline = BandPipeline(mean, faces, basis, dr, low_rep, high_rep, self.settings.refine)
        pipeline.save(self.store / "pipeline.npz")
        return pipeline

    def encode(self, alignment: Alignment):
        """4. Every chunk's final float32 features."""
        tasks = [EncodeTask(str(self.store), rows, name, start, alignment.rotations[rows], alignment.scale)
                 for name, start, rows in self._tasks()]
        self.pool.map(_encode_task, tasks, self.progress, "encode features")
        (self.store / "basis.npz").unlink(missing_ok=True)

    def write_manifest(self, pipeline: BandPipeline) -> dict:
        """The manifest, written last: only a complete store has one."""
        settings = replace(self.settings, k=pipeline.k, refine=pipeline.refine)
        manifest = {
            "format": STORE_FORMAT, "version": STORE_VERSION, "n_vertices": self.n_vertices,
            "n_meshes": len(self.files), "settings": settings.to_dict(),
            "pipeline_sha256": pipeline_hash(pipeline), "data": str(self.data.resolve()),
            "files": [{"name": f, "size": size, "blake2b": d} for f, (d, size) in zip(self.files, self.digests)],
            "people": self.people.tolist(), "splits": {name: rows.tolist() for name, rows in self.parts.items()},
            "chunk": self.chunk, "workers": self.pool.n,
        }
        atomic_write(self.store / "manifest.json", lambda f: f.write((json.dumps(manifest, indent=1) + "\n").encode()))
        return manifest
