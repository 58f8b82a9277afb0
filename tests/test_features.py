"""Per-band representations and the two-band pipeline: the standardiser's and normaliser's
statistics and exact inverses, the low band's exact round trip, the whole mesh's round trip equal
to the high band's DR loss, the translation convention, persistence, the warning for meshes outside
the aligned frame, and refusal of bad input (inconsistent winding included)."""

import inspect
import warnings

import numpy as np
import pytest

from dsm_lite.datasets import synthetic_faces, train_val_test_split
from dsm_lite.dr import DEFAULT_REFINE, DeformationRepresentation
from dsm_lite.features import (
    FRAME_TOLERANCE,
    REPRESENTATIONS,
    SCALE_FLOOR,
    BandPipeline,
    DRFeatures,
    Euclidean,
    FrameWarning,
    NormalisedDR,
    StandardisedEuclidean,
    make_representation,
)
from dsm_lite.mesh import DsmLiteWarning, align
from dsm_lite.spectral import default_k


@pytest.fixture(scope="module")
def data():
    """40 aligned synthetic faces (3,500 vertices) and their train / test split (34 / 4)."""
    ds = synthetic_faces(n_meshes=40, seed=0)
    P, _ = align(ds.vertices)
    train, _, test = train_val_test_split(len(P))
    return P[train], P[test], ds.faces


@pytest.fixture(scope="module")
def pipe(data):
    P_train, _, faces = data
    return BandPipeline.fit(P_train, faces, refine=0)


def weighted_centroid(P, w):
    return np.einsum("n,...nc->...c", w / w.sum(), P)


def m_norm(E, mass):
    return float(np.sqrt(np.einsum("bnc,n,bnc->", E, mass, E)))


# --------------------------------------------------------------------------------------------
# representations


def test_euclidean_is_the_identity(data):
    P_train, P_test, _ = data
    rep = Euclidean().fit(P_train)
    F = rep.forward(P_test)
    assert np.array_equal(F, P_test) and F is not P_test
    assert np.array_equal(rep.inverse(F), P_test)


def test_standardiser_hand_computed():
    # Two meshes of two vertices: vertex 0 x in {1, 3} (mean 2, std 1), everything else constant.
    P = np.zeros((2, 2, 3))
    P[:, 0, 0] = [1.0, 3.0]
    P[:, 1, 2] = 5.0
    rep = StandardisedEuclidean().fit(P)
    assert rep.mean[0, 0] == 2.0 and rep.std[0, 0] == 1.0 and rep.mean[1, 2] == 5.0
    # Constant coordinates get the floor, a fraction of the largest std (here 1).
    assert np.all(rep.scale[rep.std == 0] == SCALE_FLOOR)
    F = rep.forward(P)
    assert np.array_equal(F[:, 0, 0], [-1.0, 1.0])
    assert np.all(F[:, [0, 0, 1, 1, 1], [1, 2, 0, 1, 2]] == 0)
    Q = P.copy()
    Q[0, 1, 2] += 1e-6
    assert F.dtype == np.float64 and np.isclose(rep.forward(Q)[0, 1, 2], 1e-6 / SCALE_FLOOR)
    assert np.array_equal(rep.inverse(F), P)


def test_a_vertex_that_never_moves_gives_small_features(data):
    P_train, P_test, _ = data
    P = P_train.copy()
    P[:, 100] = P_train[0, 100]                   # vertex 100 is the same in every training mesh
    rep = StandardisedEuclidean().fit(P)
    assert np.all(rep.std[100] < 1e-15)                # zero up to the mean's round-off
    largest = P_train.std(axis=0).max()
    assert rep.std.max() == largest and 0.03 < largest < 0.08
    Q = P_test[0].copy()
    Q[100] = P_train[0, 100] + [1e-4, -1e-4, 0.0]
    F = rep.forward(Q)[100]
    # divided by the floor SCALE_FLOOR * (largest std), about 4e-5: features near 2, not thousands
    np.testing.assert_allclose(F, np.array([1e-4, -1e-4, 0.0]) / (SCALE_FLOOR * largest), rtol=1e-9, atol=1e-9)
    assert 1.0 < np.abs(F).max() < 4.0
    np.testing.assert_allclose(rep.inverse(rep.forward(Q)), Q, rtol=0, atol=1e-15)


def test_standardiser_all_constant_uses_unit_scale():
    P = np.ones((3, 4, 3))
    rep = StandardisedEuclidean().fit(P)
    assert np.all(rep.scale == 1.0)
    assert np.all(rep.forward(P) == 0) and np.array_equal(rep.inverse(rep.forward(P)), P)


def test_standardiser_statistics_and_inverse(data):
    P_train, P_test, _ = data
    rep = StandardisedEuclidean().fit(P_train)
    F = rep.forward(P_train)
    assert F.shape == P_train.shape
    np.testing.assert_allclose(F.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(F.std(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(rep.inverse(rep.forward(P_test)), P_test, rtol=0, atol=1e-12)


def test_normaliser_hand_computed(data):
    _, P_test, faces = data
    dr = DeformationRepresentation(P_test.mean(axis=0), faces)
    rep = NormalisedDR(dr)
    lo = np.full(9, -2.0)
    hi = np.full(9, 4.0)
    hi[8] = lo[8]   # a channel that never varied: its half-range is floored, features are 0
    rep.load_state_dict({"n_vertices": dr.n_vertices, "minimum": lo, "maximum": hi})
    assert np.array_equal(rep.centre[:8], np.ones(8)) and np.array_equal(rep.half_range[:8], np.full(8, 3.0))
    assert rep.half_range[8] == SCALE_FLOOR * 3.0
    raw = np.zeros((dr.n_vertices, 9))
    raw[:3, :8] = np.array([-2.0, 1.0, 4.0])[:, None]
    raw[:, 8] = -2.0
    F = rep.normalise(raw)
    assert np.array_equal(F[:3, 0], [-1.0, 0.0, 1.0]) and np.all(F[:, 8] == 0)
    assert np.array_equal(rep.denormalise(F), raw)


def test_normalised_dr_fills_the_interval(data):
    P_train, P_test, faces = data
    dr = DeformationRepresentation(P_train.mean(axis=0), faces)
    rep = NormalisedDR(dr).fit(P_train)
    F = rep.forward(P_train).reshape(-1, 9)
    assert np.all(np.abs(F) <= 1.0 + 1e-15)
    np.testing.assert_allclose(F.min(axis=0), -1.0, atol=1e-15)
    np.testing.assert_allclose(F.max(axis=0), 1.0, atol=1e-15)
    raw = dr.encode(P_test)
    np.testing.assert_allclose(rep.forward(P_test), rep.normalise(raw), rtol=0, atol=1e-15)
    np.testing.assert_allclose(rep.denormalise(rep.normalise(raw)), raw, rtol=0, atol=1e-12)
    # The inverse is the DR inverse of the denormalised features.
    np.testing.assert_allclose(rep.inverse(rep.normalise(raw)), DRFeatures(dr).fit(P_train).inverse(raw),
                               rtol=0, atol=1e-12)


def test_dr_features_place_the_translation_by_weights(pipe, data):
    _, P_test, _ = data
    low, high = pipe.split(P_test)
    mass = pipe.basis.mass
    uniform = DRFeatures(pipe.dr).fit(P_test)
    weighted = DRFeatures(pipe.dr, weights=mass).fit(P_test)
    F = uniform.forward(high)
    np.testing.assert_allclose(uniform.inverse(F).mean(axis=-2),
                               np.broadcast_to(pipe.mean.mean(axis=0), (4, 3)), atol=1e-14)
    np.testing.assert_allclose(weighted_centroid(weighted.inverse(F), mass),
                               np.broadcast_to(weighted_centroid(pipe.mean, mass), (4, 3)), atol=1e-14)
    # Same mesh up to a translation.
    diff = uniform.inverse(F) - weighted.inverse(F)
    np.testing.assert_allclose(diff, np.broadcast_to(diff[:, :1], diff.shape), atol=1e-14)


@pytest.mark.parametrize("name", sorted(REPRESENTATIONS))
def test_representation_state_round_trip(name, data):
    P_train, P_test, faces = data
    dr = DeformationRepresentation(P_train.mean(axis=0), faces)
    rep = make_representation(name, dr=dr).fit(P_train)
    state = {key: np.array(value) for key, value in rep.state_dict().items()}
    copy = make_representation(name, dr=dr).load_state_dict(state)
    assert copy.n_channels == rep.n_channels == (9 if "dr" in name else 3)
    F = rep.forward(P_test)
    assert np.array_equal(copy.forward(P_test), F)
    assert np.array_equal(copy.inverse(F), rep.inverse(F))


@pytest.mark.parametrize("name", sorted(REPRESENTATIONS))
def test_unfitted_representation_refuses(name, data):
    _, P_test, faces = data
    rep = make_representation(name, dr=DeformationRepresentation(P_test.mean(axis=0), faces))
    with pytest.raises(RuntimeError, match="not fitted"):
        rep.forward(P_test)
    with pytest.raises(RuntimeError, match="not fitted"):
        rep.state_dict()


def test_every_dr_decoder_defaults_to_the_one_refine_constant(data):
    _, P_test, faces = data
    dr = DeformationRepresentation(P_test.mean(axis=0), faces)
    reps = [DRFeatures(dr), NormalisedDR(dr), *(make_representation(name, dr=dr) for name in ("dr", "normalised_dr"))]
    assert [rep.refine for rep in reps] == [DEFAULT_REFINE] * 4
    for method in (BandPipeline.__init__, BandPipeline.fit):
        assert inspect.signature(method).parameters["refine"].default == DEFAULT_REFINE


def test_make_representation_refuses_bad_names_and_missing_dr():
    with pytest.raises(ValueError, match="must be one of"):
        make_representation("pca")
    with pytest.raises(ValueError, match="needs a DeformationRepresentation"):
        make_representation("normalised_dr")


# --------------------------------------------------------------------------------------------
# pipeline: bands, round trips, assembly


def test_pipeline_fits_the_training_mean(pipe, data):
    P_train, P_test, _ = data
    assert np.array_equal(pipe.mean, P_train.mean(axis=0))
    assert pipe.k == default_k(pipe.n_vertices) == 140
    low, high = pipe.split(P_test)
    np.testing.assert_allclose(low + high - pipe.mean, P_test, rtol=0, atol=1e-14)
    # X = U Uᵀ M is the M-orthogonal projector onto span U: the low band's deviation lies in that
    # span and the high band's is M-orthogonal to it; the two conditions fix both bands.
    U, mass = pipe.basis.eigenvectors, pipe.basis.mass
    low_dev, high_dev = pipe.low_band(P_test) - pipe.mean, pipe.high_band(P_test) - pipe.mean
    coefficients = np.linalg.lstsq(U, low_dev.transpose(1, 0, 2).reshape(len(U), -1), rcond=None)[0]
    np.testing.assert_allclose(U @ coefficients, low_dev.transpose(1, 0, 2).reshape(len(U), -1), rtol=0, atol=1e-12)
    assert np.abs(np.einsum("nk,n,bnc->bkc", U, mass, high_dev)).max() < 1e-12
    np.testing.assert_allclose(low_dev + high_dev, P_test - pipe.mean, rtol=0, atol=1e-14)
    F_low, F_high = pipe.encode(P_test)
    assert F_low.shape == (4, pipe.n_vertices, 3) and F_high.shape == (4, pipe.n_vertices, 9)
    # The standardiser and normaliser saw the training bands, not the raw meshes.
    low_train, _ = pipe.split(P_train)
    np.testing.assert_allclose(pipe.low_rep.mean, low_train.mean(axis=0), atol=1e-15)
    F_train = pipe.encode(P_train)[1].reshape(-1, 9)
    np.testing.assert_allclose(np.abs(F_train).max(axis=0), 1.0, atol=1e-15)


def test_low_band_round_trips_exactly(pipe, data):
    _, P_test, _ = data
    low = pipe.low_band(P_test)
    F_low, F_high = pipe.encode(P_test)
    np.testing.assert_allclose(pipe.decode_low(F_low), low, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pipe.low_band(pipe.decode(F_low, F_high)), low, rtol=0, atol=1e-12)


@pytest.mark.parametrize("refine", [0, 5])
def test_whole_mesh_round_trip_is_the_high_band_dr_error(pipe, data, refine):
    _, P_test, _ = data
    mass = pipe.basis.mass
    low, high = pipe.split(P_test)
    P_rec = pipe.decode(*pipe.encode(P_test), refine=refine)

    # The DR round trip of the high band alone, with the DR object, at the band's own centroid.
    high_rec = pipe.dr.decode(pipe.dr.encode(high), refine=refine)
    high_rec += (weighted_centroid(high, mass) - weighted_centroid(high_rec, mass))[:, None, :]
    dr_error = high_rec - high
    error = P_rec - P_test

    # Exactly the high-band part of the DR error: (I - X)(P'_high - P_high).
    np.testing.assert_allclose(error, dr_error - pipe.basis.project(dr_error), rtol=0, atol=1e-12)
    assert m_norm(error, mass) <= m_norm(dr_error, mass) * (1 + 1e-9)
    assert 0.9 < np.abs(error).mean() / np.abs(dr_error).mean() < 1.05
    relative = m_norm(error, mass) / m_norm(high - pipe.mean, mass)
    assert (0.1 < relative < 0.3) if refine == 0 else (relative < 0.03)


def test_assembly_recovers_the_mesh_and_ignores_high_band_translation(pipe, data):
    _, P_test, _ = data
    low, high = pipe.split(P_test)
    np.testing.assert_allclose(pipe.assemble(low, high), P_test, rtol=0, atol=1e-12)
    shifted = high + np.array([0.3, -0.2, 0.1])
    # a translation lies in the span of the eigenvectors only to the eigensolver's accuracy
    np.testing.assert_allclose(pipe.assemble(low, shifted), P_test, rtol=0, atol=1e-11)


def test_high_band_translation_convention(pipe, data):
    _, P_test, _ = data
    mass = pipe.basis.mass
    target = np.broadcast_to(weighted_centroid(pipe.mean, mass), (4, 3))
    high = pipe.high_band(P_test)
    np.testing.assert_allclose(weighted_centroid(high, mass), target, atol=1e-14)
    decoded = pipe.decode_high(pipe.encode(P_test)[1])
    np.testing.assert_allclose(weighted_centroid(decoded, mass), target, atol=1e-14)
    # The vertex centroid is not what the high band keeps.
    assert np.abs(high.mean(axis=-2) - pipe.mean.mean(axis=0)).max() > 1e-7


def test_euclidean_high_band_round_trips_exactly(data):
    P_train, P_test, faces = data
    pipe = BandPipeline.fit(P_train, faces, k=50, high="standardised_euclidean")
    F_low, F_high = pipe.encode(P_test)
    assert F_high.shape == P_test.shape
    np.testing.assert_allclose(pipe.decode(F_low, F_high), P_test, rtol=0, atol=1e-12)


def test_single_mesh_input(pipe, data):
    _, P_test, _ = data
    F_low, F_high = pipe.encode(P_test[0])
    assert F_low.shape == (pipe.n_vertices, 3) and F_high.shape == (pipe.n_vertices, 9)
    np.testing.assert_allclose(pipe.decode(F_low, F_high), pipe.decode(*pipe.encode(P_test))[0], atol=1e-13)


# --------------------------------------------------------------------------------------------
# persistence


def test_save_load_gives_identical_outputs(pipe, data, tmp_path):
    _, P_test, faces = data
    path = pipe.save(tmp_path / "pipeline.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipeline.npz"]
    loaded = BandPipeline.load(path, faces=faces)
    assert repr(loaded) == repr(pipe)
    F_low, F_high = pipe.encode(P_test)
    G_low, G_high = loaded.encode(P_test)
    assert np.array_equal(F_low, G_low) and np.array_equal(F_high, G_high)
    assert np.array_equal(loaded.decode(F_low, F_high, refine=2), pipe.decode(F_low, F_high, refine=2))
    assert np.array_equal(loaded.high_rep.minimum, pipe.high_rep.minimum)
    assert np.array_equal(loaded.low_rep.std, pipe.low_rep.std)


def test_load_refuses_other_connectivity(pipe, data, tmp_path):
    _, _, faces = data
    path = pipe.save(tmp_path / "pipeline.npz")
    flipped = faces.copy()
    flipped[7] = flipped[7, [0, 2, 1]]
    with pytest.raises(ValueError, match=r"face 7 is .* stored"):
        BandPipeline.load(path, faces=flipped)
    with pytest.raises(ValueError, match=r"faces of shape \(10, 3\)"):
        BandPipeline.load(path, faces=faces[:10])
    with pytest.raises(ValueError, match="face 7"):
        pipe.check_faces(flipped)
    other = synthetic_faces(n_meshes=1, n_vertices=1000).faces
    with pytest.raises(ValueError, match="differ from the connectivity saved in"):
        BandPipeline.load(path, faces=other)


def test_load_refuses_bad_files(pipe, tmp_path):
    with pytest.raises(FileNotFoundError):
        BandPipeline.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="could not read"):
        BandPipeline.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", mean=pipe.mean)
    with pytest.raises(ValueError, match="missing"):
        BandPipeline.load(tmp_path / "other.npz")
    path = pipe.save(tmp_path / "pipeline.npz")
    with np.load(path) as stored:
        arrays = dict(stored)
    arrays["version"] = np.int64(99)
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(ValueError, match="format version 99"):
        BandPipeline.load(tmp_path / "future.npz")


# --------------------------------------------------------------------------------------------
# bad inputs


def test_bad_feature_shapes(pipe, data):
    _, P_test, _ = data
    F_low, F_high = pipe.encode(P_test)
    with pytest.raises(ValueError, match=r"F_low must have shape \(\.\.\., 3500, 3\), got \(4, 3500, 9\)"):
        pipe.decode(F_high, F_high)
    with pytest.raises(ValueError, match=r"F_high must have shape \(\.\.\., 3500, 9\), got \(4, 3500, 3\)"):
        pipe.decode(F_low, F_low)
    with pytest.raises(ValueError, match="F_high has 3499 vertices"):
        pipe.decode(F_low, F_high[:, :-1])
    with pytest.raises(ValueError, match="same meshes"):
        pipe.decode(F_low[:3], F_high)
    with pytest.raises(ValueError, match=r"F_high must have shape"):
        pipe.decode_high(F_high[..., :8])


@pytest.mark.parametrize("band", ["low", "high"])
def test_nan_features(pipe, data, band):
    _, P_test, _ = data
    F = dict(zip(["low", "high"], pipe.encode(P_test)))
    F[band][2, 17, 1] = np.nan
    with pytest.raises(ValueError, match=rf"F_{band} must be finite, got nan at index \(2, 17, 1\)"):
        pipe.decode(F["low"], F["high"])


def test_data_of_other_connectivity(pipe, data):
    P_train, P_test, faces = data
    small = align(synthetic_faces(n_meshes=3, n_vertices=1000).vertices)[0]
    for method in (pipe.encode, pipe.split, pipe.low_band, pipe.high_band):
        with pytest.raises(ValueError, match="has 1000 vertices .* fitted on meshes of 3500 vertices"):
            method(small)
    with pytest.raises(ValueError, match="P_low has 1000 vertices"):
        pipe.assemble(small, P_test[:3])
    with pytest.raises(ValueError, match="vertices"):
        DRFeatures(pipe.dr).fit(small)
    with pytest.raises(ValueError, match="has 1000 vertices"):
        StandardisedEuclidean().fit(P_train).forward(small)
    # Reference (faces) and data of different connectivity when fitting.
    with pytest.raises(ValueError, match=r"face \d+ = \[.*\] has an index outside \[0, 1000\)"):
        BandPipeline.fit(small, faces)


def test_inconsistent_winding_is_refused_by_fit_and_constructor(pipe, data):
    P_train, _, faces = data
    rng = np.random.default_rng(5)
    flipped = np.sort(rng.choice(len(faces), len(faces) // 20, replace=False))     # 5 % of the faces
    G = faces.copy()
    G[flipped] = G[flipped][:, [0, 2, 1]]
    message = rf"not consistently wound: face {flipped[0]} = .* {len(flipped)} of {len(faces)} faces"
    with pytest.raises(ValueError, match=message):
        BandPipeline.fit(P_train, G)
    with pytest.raises(ValueError, match=message):
        BandPipeline(pipe.mean, G, pipe.basis, pipe.dr, pipe.low_rep, pipe.high_rep)


def test_encode_warns_for_meshes_outside_the_aligned_frame(pipe, data):
    _, P_test, _ = data
    with warnings.catch_warnings():
        warnings.simplefilter("error", DsmLiteWarning)
        pipe.encode(P_test)                        # aligned test meshes: no warning
        pipe.encode(1.5 * P_test[0])               # scaled within the tolerance
    millimetres = P_test.copy()
    millimetres[2] *= 90.0                         # one mesh in raw units
    with pytest.warns(FrameWarning, match=r"P\[2\] lies outside the aligned frame .* its size is 9\d\.\d "
                                          r"times the training mean's .* \(1 of 4 meshes outside a factor of 2"):
        F_low, _ = pipe.encode(millimetres)
    assert np.abs(F_low[2]).max() > 100 * np.abs(F_low[0]).max()     # what the warning is about
    assert FRAME_TOLERANCE == 2.0
    with pytest.warns(FrameWarning, match=r"^P lies outside .* size is 0\.4\d+ times"):
        pipe.encode(0.45 * P_test[0])
    size = np.sqrt(((pipe.mean - pipe.mean.mean(axis=0)) ** 2).sum(axis=1).mean())
    with pytest.warns(FrameWarning, match=r"P\[0\] lies outside .* centroid is 1\.50 mean sizes from the mean's"):
        pipe.encode(P_test[:1] + [1.5 * size, 0.0, 0.0])


def test_bad_pipeline_arguments(data):
    P_train, P_test, faces = data
    with pytest.raises(ValueError, match="low band needs a Euclidean"):
        BandPipeline.fit(P_train, faces, low="normalised_dr")
    with pytest.raises(ValueError, match="must be one of"):
        BandPipeline.fit(P_train, faces, high="pca")
    with pytest.raises(ValueError, match="refine must be an integer >= 0"):
        BandPipeline.fit(P_train, faces, refine=-1)
    with pytest.raises(ValueError, match=r"P_train must have shape \(B, n, 3\)"):
        BandPipeline.fit(P_train[0], faces)
    bad = P_train.copy()
    bad[3, 5, 0] = np.inf
    with pytest.raises(ValueError, match=r"P_train must be finite, got inf at index \(3, 5, 0\)"):
        BandPipeline.fit(bad, faces)


def test_bad_mesh_input(pipe, data):
    _, P_test, _ = data
    bad = P_test.copy()
    bad[1, 2, 2] = np.nan
    with pytest.raises(ValueError, match=r"P must be finite, got nan at index \(1, 2, 2\)"):
        pipe.encode(bad)
    with pytest.raises(ValueError, match=r"P must have shape \(\.\.\., 3500, 3\)"):
        pipe.encode(P_test[..., :2])
    with pytest.raises(ValueError, match="refine must be an integer >= 0"):
        pipe.decode(*pipe.encode(P_test), refine=1.5)


def test_a_pipeline_state_of_another_format_version_is_refused(pipe):
    arrays = pipe.state_arrays()
    assert BandPipeline.from_state_arrays(arrays).k == pipe.k
    with pytest.raises(ValueError, match="format version 99, this dsm_lite reads version 1"):
        BandPipeline.from_state_arrays({**arrays, "version": np.int64(99)})
    with pytest.raises(ValueError, match=r"lacks \['eigenvectors'\]"):
        BandPipeline.from_state_arrays({k: v for k, v in arrays.items() if k != "eigenvectors"})
