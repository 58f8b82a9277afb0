"""Shared fixtures: small meshes built from scratch, independent of the data set generator."""

import os

import numpy as np
import pytest
import scipy.spatial


def grid_patch(n_side=12, jitter=0.25, seed=0, bump=0.3):
    """A jittered square grid lifted by a smooth bump: an open, slightly irregular surface.

    Returns V (n, 3) float64 and F (m, 3) int64 with normals facing +z.
    """
    rng = np.random.default_rng(seed)
    u = np.linspace(-1.0, 1.0, n_side)
    X, Y = np.meshgrid(u, u)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    interior = (np.abs(xy) < 1 - 1e-9).all(axis=1)
    xy[interior] += rng.uniform(-jitter, jitter, (interior.sum(), 2)) * (u[1] - u[0])
    F = scipy.spatial.Delaunay(xy).simplices.astype(np.int64)
    a, b, c = (xy[F[:, i]] for i in range(3))
    ccw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) > 0
    F[~ccw] = F[~ccw][:, [0, 2, 1]]
    z = bump * np.exp(-2.0 * (xy**2).sum(axis=1)) + 0.1 * xy[:, 0] * xy[:, 1]
    return np.column_stack([xy, z]), F


def random_rotations(n, rng):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix()


@pytest.fixture
def patch():
    return grid_patch()


@pytest.fixture
def shape_stack():
    """Eight distinct smooth shapes on one connectivity (B=8), in a common frame."""
    V, F = grid_patch(n_side=10, seed=1)
    rng = np.random.default_rng(2)
    P = np.stack(
        [
            V * rng.uniform(0.9, 1.1, 3)
            + 0.05 * np.sin(rng.uniform(1, 3) * V[:, [1, 0, 0]] + rng.uniform(0, 6, 3))
            for _ in range(8)
        ]
    )
    return P, F


@pytest.fixture(scope="session")
def igl():
    """libigl, the independent oracle for the Laplacian and mass matrices.

    Skipped with a message when it is not installed, except where ``DSM_REQUIRE_IGL=1`` (CI sets
    it, as it sets ``DSM_REQUIRE_BROWSER``): there a missing oracle fails instead of hiding tests.
    """
    try:
        import igl as module
    except ImportError as error:
        if os.environ.get("DSM_REQUIRE_IGL") == "1":
            pytest.fail(f"libigl is required (DSM_REQUIRE_IGL=1) but cannot be imported: {error}")
        pytest.skip(f"libigl not installed ({error}); install the test extras: pip install -e '.[test]'")
    return module


#: A network that trains in seconds: 12 people x 2 expressions at 600 vertices, three levels, one epoch.
TINY_RUN = dict(n_meshes=24, n_expressions=2, n_vertices=600, split=(0.6, 0.2, 0.2), n_levels=3,
                channels=(8, 8, 8, 4), n_basis=4, batch_size=4, epochs=1, refine=0, threads=1)


def train_tiny(out, **overrides):
    """Train :data:`TINY_RUN` (with ``overrides``) into ``out``; returns (loaded model, config)."""
    from dsm_lite.pretrained import load_pretrained
    from dsm_lite.config import TrainConfig
    from dsm_lite.train import train
    cfg = TrainConfig(**{**TINY_RUN, **overrides})
    train(cfg, out, progress=False)
    return load_pretrained(str(out)), cfg


def write_folder(folder, n_meshes=24, n_vertices=600, seed=3, n_expressions=3):
    """Synthetic faces as PLY files in ``folder``, one subfolder per person; returns the data set."""
    from dsm_lite.datasets import synthetic_faces
    from dsm_lite.mesh import save_mesh
    ds = synthetic_faces(n_meshes=n_meshes, n_vertices=n_vertices, seed=seed, n_expressions=n_expressions)
    for i, V in enumerate(ds.vertices):
        save_mesh(folder / f"person_{ds.identity[i]:03d}" / f"face_{i:04d}.ply", V, ds.faces)
    return ds


def write_spheres(folder, n_people=4, n_variants=3, seed=0, subdivisions=2, suffix=".obj"):
    """Meshes the package's generator did not make: icospheres (162 vertices at ``subdivisions=2``,
    642 at 3), one random stretch per person, small random displacements per variant, each in a
    random rigid pose, written with trimesh as ``folder/person_i/variant_j<suffix>``.

    Returns
    -------
    written : dict of str -> (n, 3) float64 array
        Each file's name relative to ``folder`` and the vertices written, in the order written.
    faces : (m, 3) int array
    """
    import trimesh
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    V0, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    written = {}
    for i in range(n_people):
        person = V0 * rng.uniform(0.8, 1.2, 3)
        for j in range(n_variants):
            V = (person + 0.02 * rng.standard_normal(V0.shape)) @ Rotation.random(random_state=rng).as_matrix().T
            name = f"person_{i}/variant_{j}{suffix}"
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            written[name] = V + rng.uniform(-5, 5, 3)
            trimesh.Trimesh(written[name], F, process=False).export(folder / name)
    return written, F


#: ``dsm-lite train`` flags of a tiny network trained for one epoch on one thread, no store workers.
TINY_NET = ["--n-levels", "3", "--channels", "8", "8", "8", "4", "--n-basis", "4", "--batch-size", "4",
            "--epochs", "1", "--threads", "1", "--workers", "1", "--quiet"]


def cli_failure(args, capsys):
    """(exit status, stderr) of a ``dsm-lite`` command (``dsm_lite.cli.main(args)``) that must fail."""
    from dsm_lite.cli import main
    with pytest.raises(SystemExit) as exited:
        main(args)
    return exited.value.code, capsys.readouterr().err
