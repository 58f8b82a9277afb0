"""load_pretrained, encode and decode: names, paths, aligned and raw meshes."""

import numpy as np
import pytest

from dsm_lite.editing import PRETRAINED, decode, encode, load_pretrained
from dsm_lite.datasets import synthetic_faces
from dsm_lite.train import TrainConfig, prepare_data, train


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(n_meshes=24, n_expressions=2, n_vertices=600, split=(0.6, 0.2, 0.2), n_levels=3,
                      channels=(8, 8, 8, 4), n_basis=4, batch_size=4, epochs=1, refine=0, threads=1)
    train(cfg, out, progress=False)
    return load_pretrained(str(out)), cfg


def test_unknown_names_list_the_shipped_ones():
    with pytest.raises(FileNotFoundError, match="dsm-gamma1.0"):
        load_pretrained("dsm-gamma0.7")


@pytest.mark.parametrize("name", PRETRAINED)
def test_a_missing_shipped_model_says_how_to_make_it(name, tmp_path, monkeypatch):
    import dsm_lite.editing
    monkeypatch.setattr(dsm_lite.editing, "PRETRAINED_DIR", tmp_path)     # an installation without the files
    with pytest.raises(FileNotFoundError, match="Shipped models"):
        load_pretrained(name)


@pytest.mark.slow
def test_encode_decode_single_and_batched_meshes(model):
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation).meshes["test"]
    z_low, z_high = encode(m, P)
    assert z_low.shape == z_high.shape == (len(P), 8, 4)
    single = encode(m, P[0])
    np.testing.assert_allclose(single[0], z_low[0], atol=1e-6)
    Q = decode(m, z_low, z_high)
    assert Q.shape == P.shape
    np.testing.assert_allclose(decode(m, *single), Q[0], atol=1e-5)


@pytest.mark.slow
def test_raw_meshes_are_aligned_with_the_model_s_own_alignment(model):
    m, cfg = model
    raw = synthetic_faces(n_meshes=3, n_expressions=1, n_vertices=600, seed=4).vertices
    z_raw = encode(m, raw, aligned=False)
    z_aligned = encode(m, m.align(raw))
    np.testing.assert_allclose(z_raw[0], z_aligned[0])
    assert abs(np.abs(m.align(raw)).max() - 1.0) < 0.3          # the model's frame: a cube of side ~2


@pytest.mark.slow
def test_reconstruction_frame_shows_face_reconstruction_and_its_damage(model):
    from dsm_lite.editing import reconstruction_frame
    from dsm_lite.metrics import dame, dame_vertex_map
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation).meshes["test"]
    meshes, scalars = reconstruction_frame(m, P, 1.2)            # a slider value: rounds to 1
    np.testing.assert_array_equal(meshes[0], P[1])
    np.testing.assert_allclose(meshes[1], m.reconstruct(P[1:2])[0])
    np.testing.assert_array_equal(meshes[2], meshes[1])
    assert not scalars[:2].any()
    np.testing.assert_allclose(scalars[2], dame_vertex_map(P[1], meshes[1], m.faces) * 1e2)
    assert scalars[2].max() > 0
    with pytest.raises(ValueError, match=r"index must be in \[0, 3\], got 7"):
        reconstruction_frame(m, P, 7)
