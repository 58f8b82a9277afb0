"""Linear models of row vectors: principal components and the ridge probe, with scikit-learn's names.

:class:`PCA` is the linear reference of every comparison (whole-mesh PCA, the morphable model),
the measure of a data set's difficulty and the source of the editor's principal directions;
:class:`Ridge` is the linear probe that reads the generator's factors back from meshes. Both follow
scikit-learn's estimator interface (``fit`` returns the estimator; ``transform`` /
``inverse_transform``, ``predict`` / ``score``; fitted attributes end in ``_``) without depending
on it, and compute in float64 through numpy's SVD.

Used in: notebooks/04_vgae_training.ipynb, 06_evaluation.ipynb (through ``dsm_lite.evaluation``),
07_interpolation_and_conditioning.ipynb (through ``dsm_lite.factors``).
"""

from __future__ import annotations

import numpy as np

from dsm_lite._checks import check_int

__all__ = ["PCA", "Ridge"]


def _rows(X, name: str, at_least: int) -> np.ndarray:
    """``X`` as a finite (B, d) float64 array with B >= ``at_least``."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) < at_least:
        raise ValueError(f"{name} must have shape (B, d) with B >= {at_least}, got {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError(f"{name} must be finite, got {np.count_nonzero(~np.isfinite(X))} NaN or infinite entries")
    return X


class PCA:
    """Principal component analysis of row vectors (a mesh flattened to ``3 n`` coordinates, say).

    Parameters
    ----------
    n_components : int
        How many components to keep; at most ``min(B - 1, d)`` for B training rows of d
        coordinates (B rows span B - 1 directions about their mean), checked by :meth:`fit`.
        0 keeps only the mean.

    Attributes
    ----------
    n_components : int
    mean_ : (d,) float64 array
        The training rows' mean.
    components_ : (n_components, d) float64 array
        Orthonormal rows, by decreasing variance, with the signs numpy's SVD gives them.
    explained_variance_ : (n_components,) float64 array
        The training rows' variance along each component (over ``B - 1``).

    Notes
    -----
    With the centred training rows :math:`X - \\bar x = U S V^\\top` (thin SVD), the components are
    the first rows of :math:`V^\\top`, that is the leading eigenvectors of the covariance
    :math:`\\frac{1}{B-1}(X - \\bar x)^\\top (X - \\bar x)`, whose eigenvalues
    :math:`s_i^2 / (B - 1)` are ``explained_variance_``. A row :math:`x` has codes
    :math:`z = W (x - \\bar x)` (``transform``, with :math:`W` = ``components_``) and
    :math:`\\bar x + W^\\top z` is its reconstruction (``inverse_transform``): the orthogonal
    projection onto the mean plus the span of the components, the best fit of that rank in
    least squares.
    """

    def __init__(self, n_components: int):
        self.n_components = check_int(n_components, "n_components", 0)

    def fit(self, X) -> "PCA":
        """Fit the mean and components to training rows ``X`` (B, d), B >= 2; returns ``self``."""
        X = _rows(X, "X", 2)
        check_int(self.n_components, "n_components", 0, min(len(X) - 1, X.shape[1]))
        self.mean_ = X.mean(axis=0)
        _, s, Vt = np.linalg.svd(X - self.mean_, full_matrices=False)
        self.components_ = Vt[:self.n_components]
        self.explained_variance_ = s[:self.n_components] ** 2 / (len(X) - 1)
        return self

    def transform(self, X) -> np.ndarray:
        """Codes (B, n_components) of rows ``X`` (B, d): :math:`W (x - \\bar x)` per row."""
        self._check_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.mean_.size:
            raise ValueError(f"X must have shape (B, {self.mean_.size}) like the training rows, got {X.shape}")
        return (X - self.mean_) @ self.components_.T

    def inverse_transform(self, Z) -> np.ndarray:
        """Rows (B, d) of codes ``Z`` (B, j): :math:`\\bar x + W_{:j}^\\top z` per row.

        ``j`` may be fewer than ``n_components``: the codes on the first ``j`` components, so one
        fit of the largest size gives every smaller PCA's reconstruction
        (``inverse_transform(transform(X)[:, :j])``).
        """
        self._check_fitted()
        Z = np.asarray(Z, dtype=np.float64)
        if Z.ndim != 2 or Z.shape[1] > self.n_components:
            raise ValueError(f"Z must have shape (B, j) with j <= n_components = {self.n_components}, got {Z.shape}")
        return self.mean_ + Z @ self.components_[:Z.shape[1]]

    def _check_fitted(self):
        if not hasattr(self, "mean_"):
            raise ValueError("this PCA is not fitted yet: call fit(X) first")


class Ridge:
    """Ridge regression of one value on row vectors, with an intercept.

    Parameters
    ----------
    alpha : float
        The penalty :math:`\\alpha > 0`.
    standardise : bool
        Scale each column of the training rows to unit standard deviation before the penalty
        applies (columns that do not vary are left as they are); ``coef_`` is in the columns' own
        units either way.
    relative : bool
        Read ``alpha`` relative to the mean squared singular value of the centred (and, with
        ``standardise``, scaled) training rows, so that one value suits descriptors of any size.

    Attributes
    ----------
    alpha_ : float
        The absolute penalty :math:`\\lambda` the fit used.
    coef_ : (d,) float64 array
        Weights on the rows' columns.
    intercept_ : float

    Notes
    -----
    With the centred (and scaled: :math:`D` = diag of the columns' standard deviations, else
    :math:`I`) training rows :math:`\\tilde X = (X - \\bar x) D^{-1} = U S V^\\top`, the weights
    on :math:`\\tilde X` solve the normal equations
    :math:`(\\tilde X^\\top \\tilde X + \\lambda I) w = \\tilde X^\\top (y - \\bar y)`, that is
    :math:`w = V \\,\\mathrm{diag}\\bigl(s / (s^2 + \\lambda)\\bigr) U^\\top (y - \\bar y)`, with
    :math:`\\lambda = \\alpha` or, ``relative``, :math:`\\alpha` times the mean of :math:`s^2`.
    In the columns' own units ``coef_`` is :math:`D^{-1} w` and ``intercept_`` is
    :math:`\\bar y - \\bar x^\\top D^{-1} w`.
    """

    def __init__(self, alpha: float = 1.0, *, standardise: bool = False, relative: bool = False):
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.integer, np.floating)) or not (
                np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be a positive number, got {alpha!r}")
        self.alpha, self.standardise, self.relative = float(alpha), bool(standardise), bool(relative)

    def fit(self, X, y) -> "Ridge":
        """Fit to training rows ``X`` (B, d), B >= 2, and values ``y`` (B,); returns ``self``."""
        X = _rows(X, "X", 2)
        y = np.asarray(y, dtype=np.float64)
        if y.shape != (len(X),) or not np.isfinite(y).all():
            raise ValueError(f"y must be {len(X)} finite values (B,) like the rows of X, got shape {y.shape}"
                             + ("" if y.shape != (len(X),) else " with NaN or infinite entries"))
        x_mean, y_mean = X.mean(axis=0), y.mean()
        scale = X.std(axis=0) if self.standardise else np.ones(X.shape[1])
        scale = np.where(scale > 0, scale, 1.0)
        U, s, Vt = np.linalg.svd((X - x_mean) / scale, full_matrices=False)
        self.alpha_ = self.alpha * float(np.mean(s ** 2)) if self.relative else self.alpha
        w = Vt.T @ (s / (s ** 2 + self.alpha_) * (U.T @ (y - y_mean)))
        self.coef_ = w / scale
        self.intercept_ = float(y_mean - x_mean @ self.coef_)
        return self

    def predict(self, X) -> np.ndarray:
        """Predicted values (B,) of rows ``X`` (B, d): :math:`X w + b`."""
        if not hasattr(self, "coef_"):
            raise ValueError("this Ridge is not fitted yet: call fit(X, y) first")
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.coef_.size:
            raise ValueError(f"X must have shape (B, {self.coef_.size}) like the training rows, got {X.shape}")
        return X @ self.coef_ + self.intercept_

    def score(self, X, y) -> float:
        """The coefficient of determination on rows ``X`` (B, d) and values ``y`` (B,).

        Notes
        -----
        :math:`R^2 = 1 - \\sum_i (y_i - \\hat y_i)^2 / \\sum_i (y_i - \\bar y)^2`: 1 is exact, 0 no
        better than predicting the values' own mean, and below 0 worse.
        """
        y = np.asarray(y, dtype=np.float64)
        predicted = self.predict(X)
        if y.shape != predicted.shape:
            raise ValueError(f"y must hold one value per row of X, shape {predicted.shape}, got {y.shape}")
        return float(1.0 - np.sum((y - predicted) ** 2) / np.sum((y - y.mean()) ** 2))
