"""Tests of dsm_lite.linear: PCA against the covariance's eigendecomposition and least squares,
ridge against its normal equations solved by scipy, and hand cases of both."""

import numpy as np
import pytest
import scipy.linalg

from dsm_lite.linear import PCA, Ridge


def test_pca_of_three_points_on_a_line_by_hand():
    X = np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]])
    pca = PCA(1).fit(X)
    np.testing.assert_allclose(pca.mean_, [2.0, 1.0])
    sign = np.sign(pca.components_[0, 0])
    np.testing.assert_allclose(pca.components_, [[sign, 0.0]], atol=1e-15)
    np.testing.assert_allclose(pca.explained_variance_, [4.0])       # (4 + 0 + 4) / (3 - 1)
    np.testing.assert_allclose(pca.transform(X), sign * np.array([[-2.0], [0.0], [2.0]]), atol=1e-15)
    np.testing.assert_allclose(pca.inverse_transform(pca.transform([[3.0, 5.0]])), [[3.0, 1.0]])


def test_pca_matches_the_covariance_eigenvectors():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 6)) @ rng.normal(size=(6, 6)) + 3.0
    pca = PCA(3).fit(X)
    assert pca.fit(X) is pca
    np.testing.assert_allclose(pca.mean_, X.mean(axis=0))
    values, vectors = np.linalg.eigh(np.cov(X.T))
    np.testing.assert_allclose(np.abs(pca.components_ @ vectors[:, ::-1][:, :3]), np.eye(3), atol=1e-8)
    np.testing.assert_allclose(pca.explained_variance_, values[::-1][:3], rtol=1e-10)
    np.testing.assert_allclose(pca.components_ @ pca.components_.T, np.eye(3), atol=1e-12)


def test_pca_reconstruction_is_the_least_squares_projection():
    rng = np.random.default_rng(1)
    X, Z = rng.normal(size=(30, 8)), rng.normal(size=(5, 8))
    pca = PCA(4).fit(X)
    rec = pca.inverse_transform(pca.transform(Z))
    W = pca.components_
    coef, *_ = scipy.linalg.lstsq(W.T, (Z - pca.mean_).T)
    np.testing.assert_allclose(rec, pca.mean_ + (W.T @ coef).T, atol=1e-12)
    # the codes on the first j components are PCA(j)'s reconstruction; none give the mean
    np.testing.assert_allclose(pca.inverse_transform(pca.transform(Z)[:, :2]),
                               PCA(2).fit(X).inverse_transform(PCA(2).fit(X).transform(Z)), atol=1e-12)
    np.testing.assert_allclose(PCA(0).fit(X).inverse_transform(np.zeros((5, 0))), np.broadcast_to(X.mean(0), Z.shape))


def test_pca_with_every_direction_reconstructs_its_training_rows():
    X = np.random.default_rng(2).normal(size=(6, 10))
    pca = PCA(5).fit(X)
    np.testing.assert_allclose(pca.inverse_transform(pca.transform(X)), X, atol=1e-12)
    wide = PCA(3).fit(np.random.default_rng(3).normal(size=(20, 3)))   # d < B - 1: all d directions
    assert wide.components_.shape == (3, 3)


@pytest.mark.parametrize("make, match", [
    (lambda: PCA(2).fit(np.zeros((1, 3))), r"X must have shape \(B, d\) with B >= 2, got \(1, 3\)"),
    (lambda: PCA(2).fit(np.zeros(4)), r"X must have shape \(B, d\) with B >= 2, got \(4,\)"),
    (lambda: PCA(5).fit(np.zeros((5, 3))), r"n_components must be an integer in \[0, 3\], got 5"),
    (lambda: PCA(1.0), r"n_components must be an integer >= 0, got 1.0"),
    (lambda: PCA(1).fit([[0.0, np.nan], [1.0, 2.0]]), "X must be finite, got 1 NaN or infinite entries"),
    (lambda: PCA(1).transform(np.zeros((2, 3))), "not fitted yet"),
    (lambda: PCA(1).fit(np.eye(3)).transform(np.zeros((2, 4))), r"X must have shape \(B, 3\) .* got \(2, 4\)"),
    (lambda: PCA(1).fit(np.eye(3)).inverse_transform(np.zeros((2, 2))),
     r"Z must have shape \(B, j\) with j <= n_components = 1, got \(2, 2\)"),
])
def test_pca_names_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_ridge_in_one_dimension_by_hand():
    # x = (-1, 1), y = (-1, 1): w = Σxy / (Σx² + α) = 2 / 3 with α = 1; predictions ±2/3
    ridge = Ridge(1.0).fit([[-1.0], [1.0]], [-1.0, 1.0])
    np.testing.assert_allclose(ridge.coef_, [2 / 3])
    assert ridge.intercept_ == pytest.approx(0.0) and ridge.alpha_ == 1.0
    assert ridge.score([[-1.0], [1.0]], [-1.0, 1.0]) == pytest.approx(1 - 2 * (1 / 3) ** 2 / 2)   # 8/9
    shifted = Ridge(1.0).fit([[9.0], [11.0]], [4.0, 6.0])      # the intercept absorbs both means
    np.testing.assert_allclose(shifted.coef_, [2 / 3])
    assert shifted.intercept_ == pytest.approx(5.0 - 10.0 * 2 / 3)


@pytest.mark.parametrize("standardise, relative", [(False, False), (True, False), (True, True)])
def test_ridge_solves_its_normal_equations(standardise, relative):
    rng = np.random.default_rng(0)
    X = rng.standard_normal((200, 12)) * rng.uniform(0.1, 5.0, 12) + rng.standard_normal(12)
    y = X @ rng.standard_normal(12) + 0.7 + 0.1 * rng.standard_normal(200)
    ridge = Ridge(0.05, standardise=standardise, relative=relative).fit(X, y)
    scale = X.std(0) if standardise else np.ones(12)
    Xs = (X - X.mean(0)) / scale
    lam = 0.05 * np.mean(np.linalg.svd(Xs, compute_uv=False) ** 2) if relative else 0.05
    assert ridge.alpha_ == pytest.approx(lam)
    # (Xsᵀ Xs + λ I) w = Xsᵀ (y - ȳ) as the least-squares problem [Xs; √λ I] w = [y - ȳ; 0]
    w, *_ = scipy.linalg.lstsq(np.vstack([Xs, np.sqrt(lam) * np.eye(12)]), np.concatenate([y - y.mean(), np.zeros(12)]))
    np.testing.assert_allclose(ridge.coef_, w / scale, rtol=1e-9)
    np.testing.assert_allclose(ridge.predict(X[:7]), Xs[:7] @ w + y.mean(), rtol=1e-9)
    predicted = Xs @ w + y.mean()
    assert ridge.score(X, y) == pytest.approx(1 - np.sum((y - predicted) ** 2) / np.sum((y - y.mean()) ** 2))


def test_ridge_recovers_a_linear_law_and_shrinks_to_the_mean():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((50, 4))
    y = X @ np.array([1.0, -2.0, 0.5, 3.0]) + 0.7
    exact = Ridge(1e-12).fit(X, y)
    np.testing.assert_allclose(exact.coef_, [1.0, -2.0, 0.5, 3.0], rtol=1e-9)
    assert exact.intercept_ == pytest.approx(0.7) and exact.score(X, y) == pytest.approx(1.0)
    shrunk = Ridge(1e6, relative=True).fit(X, y)
    assert shrunk.score(X, y) < 0.01 and shrunk.intercept_ == pytest.approx(y.mean(), abs=1e-3)
    constant = Ridge(1.0, standardise=True).fit(np.c_[X, np.ones(50)], y)   # a column that does not vary
    assert np.isfinite(constant.coef_).all() and constant.coef_[-1] == 0.0


@pytest.mark.parametrize("make, match", [
    (lambda: Ridge(-1), "alpha must be a positive number, got -1"),
    (lambda: Ridge(0.0), "alpha must be a positive number, got 0.0"),
    (lambda: Ridge("1"), "alpha must be a positive number, got '1'"),
    (lambda: Ridge().fit(np.zeros((1, 3)), [0.0]), r"X must have shape \(B, d\) with B >= 2, got \(1, 3\)"),
    (lambda: Ridge().fit(np.eye(3), [0.0, 1.0]), r"y must be 3 finite values \(B,\) like the rows of X, got shape \(2,\)"),
    (lambda: Ridge().fit(np.eye(3), [0.0, np.inf, 1.0]), "y must be 3 finite values .* NaN or infinite"),
    (lambda: Ridge().predict(np.eye(3)), "not fitted yet"),
    (lambda: Ridge().fit(np.eye(3), [0.0, 1.0, 2.0]).predict(np.zeros((2, 4))),
     r"X must have shape \(B, 3\) like the training rows, got \(2, 4\)"),
    (lambda: Ridge().fit(np.eye(3), [0.0, 1.0, 2.0]).score(np.eye(3), [1.0]),
     r"y must hold one value per row of X, shape \(3,\), got \(1,\)"),
])
def test_ridge_names_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()
