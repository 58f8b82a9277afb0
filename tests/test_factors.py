"""Factor probes: descriptors against loops, the probe's ridge against its normal equations, reading held-out faces,
regenerating faces with a factor changed, and band swaps through a model."""

import numpy as np
import pytest
from conftest import train_tiny

from dsm_lite.datasets import synthetic_faces, train_val_test_split
from dsm_lite.factors import (FactorProbe, band_descriptors, band_swap, factor_targets, fit_probes,
                              swap_leakage, swap_response)
from dsm_lite.mesh import align
from dsm_lite.spectral import SpectralBasis


def split_faces(n_meshes, n_expressions, k):
    """Train and test data sets of 600-vertex faces (3 : 1 by person), their aligned meshes and the
    training mean's k-eigenvector basis."""
    ds = synthetic_faces(n_meshes=n_meshes, n_expressions=n_expressions, n_vertices=600, seed=3)
    train, _, test = train_val_test_split(ds, (0.75, 0.0, 0.25), seed=0)
    P, alignment = align(ds.vertices[train])
    basis = SpectralBasis.from_mesh(P.mean(axis=0), ds.faces, k)
    return ds.subset(train), ds.subset(test), P, alignment.align_new(ds.vertices[test])[0], basis


@pytest.fixture(scope="module")
def faces():
    return split_faces(120, 3, 24)


def test_descriptors_match_a_per_vertex_loop(faces):
    _, _, P, _, basis = faces
    mean = P.mean(axis=0)
    low, detail = band_descriptors(basis, mean, P[:3], n_smooth=5)
    U, M = basis.eigenvectors, basis.mass
    for b in range(3):
        D = P[b] - mean
        C = np.array([[sum(U[i, j] * M[i] * D[i, c] for i in range(len(D))) for c in range(3)]
                      for j in range(basis.k)])
        np.testing.assert_allclose(low[b], C[1:].ravel(), atol=1e-12)
        a = [np.linalg.norm(D[i] - U[i] @ C) for i in range(len(D))]
        np.testing.assert_allclose(detail[b], [sum(U[i, j] * M[i] * a[i] for i in range(len(D))) for j in range(5)],
                                   atol=1e-12)
    single = band_descriptors(basis, mean, P[1], n_smooth=5)
    np.testing.assert_allclose(single[0], low[1])
    np.testing.assert_allclose(single[1], detail[1])


def test_descriptors_ignore_translation(faces):
    _, _, P, _, basis = faces
    mean = P.mean(axis=0)
    moved = P[:4] + np.array([0.3, -0.2, 0.1])
    for a, b in zip(band_descriptors(basis, mean, P[:4]), band_descriptors(basis, mean, moved)):
        np.testing.assert_allclose(a, b, atol=1e-10)


def test_bad_descriptor_input_is_refused(faces):
    _, _, P, _, basis = faces
    with pytest.raises(ValueError, match=r"P must have shape \(B, 600, 3\)"):
        band_descriptors(basis, P.mean(axis=0), P[:, :500])
    with pytest.raises(ValueError, match=r"n_smooth must be an integer in \[1, 24\], got 30"):
        band_descriptors(basis, P.mean(axis=0), P, n_smooth=30)


def test_ridge_solves_its_normal_equations_and_recovers_a_linear_law():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((200, 12)) * rng.uniform(0.1, 5.0, 12) + rng.standard_normal(12)
    w = rng.standard_normal(12)
    y = X @ w + 0.7
    probe = FactorProbe.fit("y", "low", X, y, penalty=0.05)
    Xs = (X - X.mean(0)) / X.std(0)
    lam = 0.05 * np.mean(np.linalg.svd(Xs, compute_uv=False) ** 2)
    oracle = np.linalg.solve(Xs.T @ Xs + lam * np.eye(12), Xs.T @ (y - y.mean()))
    np.testing.assert_allclose(probe.ridge.coef_ * X.std(0), oracle, rtol=1e-10)   # coef_ in the columns' units
    assert probe.ridge.alpha_ == pytest.approx(lam)
    exact = FactorProbe.fit("y", "low", X, y, penalty=1e-12)
    np.testing.assert_allclose(exact.predict(X[:5]), y[:5], rtol=1e-8)
    assert exact.score(X, y) == pytest.approx(1.0)
    assert FactorProbe.fit("y", "low", X, y, penalty=1e6).score(X, y) < 0.01    # shrunk to the mean
    with pytest.raises(ValueError, match="penalty must be a positive number, got -1"):
        FactorProbe.fit("y", "low", X, y, penalty=-1)
    with pytest.raises(ValueError, match=r"reads low-band descriptors \(B, 12\), got \(3, 4\)"):
        exact.predict(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"reads low-band descriptors \(B, 12\), got \(3, 4\)"):
        exact.score(np.zeros((3, 4)), np.zeros(3))
    with pytest.raises(ValueError, match=r"probe 'age': y must be 200 finite values \(B,\) .* got shape \(5,\)"):
        FactorProbe.fit("age", "low", X, y[:5])
    bad = X.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="probe 'age': X must be finite, got 1 NaN"):
        FactorProbe.fit("age", "low", bad, y)


def test_targets_are_the_drawn_factors_and_the_shown_depths(faces):
    train, *_ = faces
    targets = factor_targets(train)
    np.testing.assert_array_equal(targets["face_width"], train.factors["face_width"])
    np.testing.assert_array_equal(targets["age"], train.factors["age"])
    np.testing.assert_allclose(targets["forehead_lines"], train.model.detail_amplitude(train.factors)["forehead_lines"])
    assert set(targets) == set(train.model.low_factors) | {"age"} | set(train.model.detail_factors)
    with pytest.raises(ValueError, match="unknown factor 'wrinkle_seed'"):
        factor_targets(train, ["wrinkle_seed"])


@pytest.fixture(scope="module")
def larger():
    return split_faces(240, 2, 40)


@pytest.mark.slow
def test_low_band_probes_read_held_out_faces(larger):
    train, test, P, P_test, basis = larger
    names = ["face_width", "jaw_width", "jaw_open", "brow_raise", "age"]
    probes = fit_probes(basis, P.mean(axis=0), P, factor_targets(train, names))
    r2 = probes.score(P_test, factor_targets(test, names))
    assert min(r2.values()) > 0.8, r2
    assert probes.probes["age"].band == "low"
    shuffled = fit_probes(basis, P.mean(axis=0), P, {"face_width": np.random.default_rng(1).permutation(
        train.factors["face_width"])})
    assert shuffled.score(P_test, factor_targets(test, ["face_width"]))["face_width"] < 0.2


def test_the_detail_map_reads_a_wrinkle_depth(larger):
    """With everything else fixed, the deviation from the smooth face is the depth times one pattern,
    so the detail map is linear in the depth and a probe reads held-out depths almost exactly."""
    train, *_ = larger
    gen = train.model
    depth = np.random.default_rng(2).uniform(0.0, 2.0, 40)
    P = gen.generate({"forehead_lines": depth, "skin_texture": np.zeros(40)})
    smooth = gen.generate({"forehead_lines": 0.0, "skin_texture": 0.0})
    basis = SpectralBasis.from_mesh(smooth, train.faces, 40)
    probes = fit_probes(basis, smooth, P[:30], {"forehead_lines": depth[:30]})
    assert probes.probes["forehead_lines"].band == "high"
    assert probes.score(P[30:], {"forehead_lines": depth[30:]})["forehead_lines"] > 0.99


def test_with_factors_regenerates_the_same_people_in_their_poses(faces):
    train, *_ = faces
    part = train.subset(slice(0, 4))
    same = part.with_factors(age=part.factors["age"])
    np.testing.assert_allclose(same.vertices, part.vertices, atol=1e-9)
    older = part.with_factors(age=1.0)
    assert np.all(older.factors["age"] == 1.0) and np.all(part.factors["age"] < 1.0)
    np.testing.assert_array_equal(older.factors["face_width"], part.factors["face_width"])
    moved = np.linalg.norm(older.vertices - part.vertices, axis=-1)
    assert moved.max() > 0.5                                    # mm: deeper lines, thinner cheeks
    np.testing.assert_array_equal(older.rotations, part.rotations)
    with pytest.raises(ValueError, match="unknown factor 'agee'"):
        part.with_factors(agee=1.0)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("run"))[0]


@pytest.mark.slow
def test_band_swap_takes_one_code_from_the_other_faces(model):
    from dsm_lite.editing import decode, encode
    from dsm_lite.pretrained import unseen_dataset
    ds = unseen_dataset(model, 4)
    P, Q = model.align(ds.vertices), model.align(ds.with_factors(age=1.0).vertices)
    swapped = band_swap(model, P, Q)
    (lp, hp), (lq, hq) = encode(model, P), encode(model, Q)
    np.testing.assert_allclose(swapped["own"], decode(model, lp, hp), atol=1e-9)
    np.testing.assert_allclose(swapped["low"], decode(model, lq, hp), atol=1e-9)
    np.testing.assert_allclose(swapped["high"], decode(model, lp, hq), atol=1e-9)
    same = band_swap(model, P, P)
    np.testing.assert_allclose(same["low"], same["own"], atol=1e-9)
    with pytest.raises(ValueError, match="paired stacks"):
        band_swap(model, P, Q[:2])


@pytest.mark.slow
def test_swap_response_and_leakage_measure_the_swapped_faces(model):
    from dsm_lite.editing import band_change_ratio
    from dsm_lite.pretrained import unseen_dataset
    ds = unseen_dataset(model, 4)
    P, Q = model.align(ds.vertices), model.align(ds.with_factors(brow_raise=1.0).vertices)
    probes = fit_probes(model.basis, model.pipeline.mean, P, {"a": np.arange(4.0), "forehead_lines": np.ones(4) + np.arange(4)})
    swapped = band_swap(model, P, Q)
    response = swap_response(probes, swapped)
    for band in ("low", "high"):
        expected = probes.predict(swapped[band])["a"] - probes.predict(swapped["own"])["a"]
        np.testing.assert_allclose(response[band]["a"], expected)
    assert set(response["low"]) == {"a", "forehead_lines"}
    leakage = swap_leakage(model.basis, swapped)
    for band in ("low", "high"):             # a per-vertex loop over the change's two bands
        D = swapped[band] - swapped["own"]
        low, high = model.basis.split(D)
        M = model.basis.mass
        norm = lambda X: np.sqrt(np.array([sum(M[i] * X[b, i] @ X[b, i] for i in range(X.shape[1])) for b in range(len(X))]))
        expected = norm(high) / norm(low) if band == "low" else norm(low) / norm(high)
        np.testing.assert_allclose(leakage[band], expected, rtol=1e-10)
    with pytest.raises(ValueError, match="does not move"):
        band_change_ratio(model.basis, P, P, "low")
