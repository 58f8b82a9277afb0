"""Tests of dsm_lite.difficulty: PCA against an independent eigendecomposition, and the bundled
data set's difficulty against the figures the method's claims need."""

import numpy as np
import pytest

from dsm_lite.datasets import synthetic_faces
from dsm_lite.difficulty import difficulty, family_deformations, pca_fit, pca_reconstruct
from dsm_lite.synthetic import DETAIL_FACTORS


def test_pca_matches_the_covariance_eigenvectors():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 6)) @ rng.normal(size=(6, 6)) + 3.0
    mean, W = pca_fit(X, 3)
    np.testing.assert_allclose(mean, X.mean(axis=0))
    values, vectors = np.linalg.eigh(np.cov(X.T))
    top = vectors[:, ::-1][:, :3]
    np.testing.assert_allclose(np.abs(W @ top), np.eye(3), atol=1e-8)  # same directions, up to sign
    np.testing.assert_allclose(W @ W.T, np.eye(3), atol=1e-12)
    # all 5 directions of 6 samples reconstruct those samples exactly; 0 give the mean
    Y = X[:6]
    m, W5 = pca_fit(Y, 5)
    np.testing.assert_allclose(pca_reconstruct(Y, m, W5), Y, atol=1e-10)
    np.testing.assert_allclose(pca_reconstruct(Y, m, W5[:0]), np.broadcast_to(m, Y.shape))


def test_pca_reconstruction_is_the_least_squares_fit():
    rng = np.random.default_rng(1)
    X, Z = rng.normal(size=(30, 8)), rng.normal(size=(5, 8))
    mean, W = pca_fit(X, 4)
    rec = pca_reconstruct(Z, mean, W)
    coef, *_ = np.linalg.lstsq(W.T, (Z - mean).T, rcond=None)
    np.testing.assert_allclose(rec, mean + (W.T @ coef).T, atol=1e-12)


@pytest.mark.parametrize("args, match", [
    ((np.zeros((1, 3)), 0), r"shape \(B, d\) with B >= 2"),
    ((np.zeros((5, 3)), 5), r"n_components must be an integer in \[0, 4\], got 5"),
    ((np.zeros((5, 3)), 1.0), "n_components must be an integer"),
])
def test_pca_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        pca_fit(*args)


def test_difficulty_rejects_loaded_folders_and_bad_settings():
    ds = synthetic_faces(20, 300, seed=0)
    bare = ds.subset(slice(None))
    bare.model, bare.factors = None, {}
    with pytest.raises(ValueError, match="needs a synthetic data set"):
        difficulty(bare)
    with pytest.raises(ValueError, match=r"test_fraction must lie in \(0, 1\), got 1.5"):
        difficulty(ds, test_fraction=1.5)
    for components in [(4, 64), (2, -1), (1.9,), ()]:
        with pytest.raises(ValueError, match=r"components must be a non-empty sequence of integers in \[0, 14\]"):
            difficulty(ds, components=components)
    with pytest.raises(ValueError, match="n_detail_people must be an integer >= 2"):
        difficulty(ds, n_detail_people=1)
    with pytest.raises(ValueError, match="a test share of 0.25 of 1 people rounds to none"):
        difficulty(synthetic_faces(5, 300, seed=0))


def test_family_deformations_add_up_at_a_neutral_expression():
    ds = synthetic_faces(10, 500, seed=2, n_expressions=1)  # every mesh neutral
    # without the identity's x / y scalings every family is a height along the same base normal,
    # so at a neutral expression the families add up exactly
    factors = ds.factors | {name: np.zeros(10) for name in ("face_width", "face_length", "jaw_width")}
    parts = family_deformations(ds.model, factors)
    details = sum(parts[name] for name in DETAIL_FACTORS)
    np.testing.assert_allclose(details, parts["all details"], atol=1e-12)
    whole = ds.model.generate(factors) - ds.model.template
    np.testing.assert_allclose(whole, parts["identity"] + parts["age"] + details, atol=1e-10)


@pytest.fixture(scope="module")
def report():
    return difficulty()  # 400 meshes: 80 people in 5 expressions, 20 held out


@pytest.mark.slow
def test_the_faces_are_not_linear(report):
    """The issue's bar: what a linear model of the same size leaves on held-out people."""
    at64 = report.components.index(64)
    assert report.settings["test meshes"] == 100 and report.settings["people"] == 80
    assert report.pca["L1 share"][at64] >= 0.02
    assert report.pca["DAME share"][at64] >= 0.30
    assert report.detail_energy_left[at64] >= 0.25
    # more components always help, and the low band is far easier than the high one
    assert np.all(np.diff(report.pca["L1"]) < 0)
    assert report.bands["low"]["energy left"][at64] < 0.01 < 0.2 < report.bands["high"]["energy left"][at64]


@pytest.mark.slow
def test_the_bands_hold_what_they_should(report):
    bands = report.family_bands
    assert bands["identity"][0] >= 0.85 and bands["expression"][0] >= 0.85
    for name in DETAIL_FACTORS:
        assert bands[name][1] >= 0.80, name
    share = report.high_band_share
    assert share["skin_texture"] <= 0.20
    assert share["all details"] > 0.5  # most of the high band is structured detail
    assert share["all details"] - share["skin_texture"] > 3 * share["skin_texture"]


@pytest.mark.slow
def test_a_rotation_is_not_linear_but_dr_keeps_it(report):
    assert report.jaw["chin miss mm"] >= 1.0
    assert report.jaw["dr error"] < 0.01 < report.jaw["dr error plain"]
    text = report.markdown()
    assert "| whole mesh, DAME left |" in text and "skin_texture" in text
