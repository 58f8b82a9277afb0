"""Graders for the notebooks' "implement it" exercises.

Each ``check_…`` helper runs the reader's function on a few random cases, compares it with the
library's own implementation, and prints a verdict instead of raising, so a notebook with an
unfinished exercise still runs top to bottom.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
from scipy.spatial.transform import Rotation

from dsm_lite.dr import polar_decomposition
from dsm_lite.laplacian import cotan_laplacian
from dsm_lite.mesh import kabsch
from dsm_lite.spectral import SpectralBasis
from dsm_lite.synthetic import SyntheticFaceModel


def _report(name: str, errors: list[str]) -> bool:
    if errors:
        print(f"{name}: not yet. " + "; ".join(errors[:3]))
        return False
    print(f"{name}: correct.")
    return True


def check_kabsch(fn, n_cases: int = 5, seed: int = 0) -> bool:
    """Grade a reader's Kabsch rotation ``fn(A, B) -> R`` against :func:`dsm_lite.mesh.kabsch`.

    Parameters
    ----------
    fn : callable
        Takes two centred (n, 3) point sets and returns the (3, 3) proper rotation R minimising
        :math:`\\sum_i \\|R a_i - b_i\\|^2`.
    n_cases : int
        Random cases to try, including one where the best orthogonal map is a reflection.
    seed : int

    Returns
    -------
    passed : bool
        Also printed as a one-line verdict.

    Used in: ``00_synthetic_faces.ipynb``.
    """
    rng = np.random.default_rng(seed)
    errors = []
    for case in range(n_cases):
        A = rng.normal(size=(40, 3))
        A -= A.mean(axis=0)
        R_true = Rotation.random(random_state=rng).as_matrix()
        B = A @ R_true.T + 0.05 * rng.normal(size=A.shape)
        if case == n_cases - 1:
            B = B * [1.0, 1.0, -1.0]  # only a reflection fits well: the answer must stay a rotation
        B -= B.mean(axis=0)
        try:
            R = np.asarray(fn(A, B), dtype=float)
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if R.shape != (3, 3):
            errors.append(f"case {case}: expected a (3, 3) matrix, got shape {R.shape}")
        elif not np.allclose(R, kabsch(A, B), atol=1e-8):
            det = np.linalg.det(R)
            hint = " (det R = -1: a reflection)" if det < 0 else ""
            errors.append(f"case {case}: R differs from the reference by {np.abs(R - kabsch(A, B)).max():.2g}{hint}")
    return _report("check_kabsch", errors)


def check_triangle_laplacian(fn, n_cases: int = 6, seed: int = 0) -> bool:
    """Grade a reader's cotangent Laplacian of one triangle against :func:`dsm_lite.laplacian.cotan_laplacian`.

    Parameters
    ----------
    fn : callable
        Takes the (3, 3) float array of a triangle's corners ``p0, p1, p2`` (one per row) and
        returns the (3, 3) matrix :math:`L` of that single triangle: positive semi-definite,
        :math:`L_{ij} = -\\tfrac12 \\cot\\theta_k` for the corner :math:`k` opposite edge
        :math:`ij`, rows summing to zero.
    n_cases : int
        Cases to try: a right isosceles triangle, an obtuse one, then random triangles in 3D.
    seed : int

    Returns
    -------
    passed : bool
        Also printed as a one-line verdict, with a hint for the usual mistakes (the opposite sign
        convention, a missing factor 1/2, the angle at the wrong corner).

    Used in: ``01_laplacian_eigenbases.ipynb``.
    """
    rng = np.random.default_rng(seed)
    fixed = [np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
             np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.7, 0.3, 0.0]])]
    errors = []
    for case in range(n_cases):
        P = fixed[case] if case < len(fixed) else rng.normal(size=(3, 3))
        reference = cotan_laplacian(P, np.array([[0, 1, 2]])).toarray()
        try:
            answer = np.asarray(fn(P.copy()), dtype=float)
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if answer.shape != (3, 3):
            errors.append(f"case {case}: expected a (3, 3) matrix, got shape {answer.shape}")
            continue
        if np.allclose(answer, reference, atol=1e-9):
            continue
        if not answer.any():
            hint = " (all zeros: still the placeholder?)"
        elif np.allclose(answer, -reference, atol=1e-9):
            hint = " (the opposite sign: here L is positive semi-definite, its diagonal positive)"
        elif np.allclose(answer, 2.0 * reference, atol=1e-9):
            hint = " (twice too large: each weight is half the cotangent)"
        elif not np.allclose(answer.sum(axis=1), 0.0, atol=1e-9):
            hint = " (rows must sum to zero: set each diagonal entry to minus the rest of its row)"
        else:
            hint = " (check that edge ij is weighted by the angle at the third corner, opposite it)"
        errors.append(f"case {case}: differs from the reference by {np.abs(answer - reference).max():.2g}{hint}")
    return _report("check_triangle_laplacian", errors)


def check_projection(fn, seed: int = 0) -> bool:
    """Grade a reader's low-pass projection ``fn(U, mass, P) -> X P`` against :meth:`SpectralBasis.project`.

    Parameters
    ----------
    fn : callable
        Takes ``U`` ((n, k) float64 array, M-orthonormal eigenvectors), ``mass`` ((n,) float64
        array, the diagonal of M) and ``P`` ((n, c) float64 array) and returns the (n, c) low band
        :math:`X P = U U^\\top M P`, without forming the (n, n) matrix X (nor M as a dense matrix).
    seed : int
        Seed of the random signals.

    Returns
    -------
    passed : bool
        Also printed as a one-line verdict.

    Notes
    -----
    Runs on the eigenbasis (k = 30) of a 400-vertex synthetic face: random signals with 3 and 7
    channels, and three eigenvectors (which the projection must return unchanged). The peak memory
    allocated during each call (``tracemalloc``) must stay below a quarter of one dense (n, n)
    float64 matrix; any product that builds :math:`U U^\\top` or :math:`\\operatorname{diag}(m)`
    exceeds it. Common slips get a hint: the placeholder, leaving out M, returning the high band.

    Used in: ``02_band_splitting.ipynb``.
    """
    model = SyntheticFaceModel(n_vertices=400, seed=seed)
    basis = SpectralBasis.from_mesh(model.template, model.faces, 30)
    U, mass = basis.eigenvectors, basis.mass
    n = U.shape[0]
    dense_bytes = n * n * 8
    rng = np.random.default_rng(seed)
    cases = {"a random (n, 3) signal": rng.normal(size=(n, 3)),
             "a random (n, 7) signal": rng.normal(size=(n, 7)),
             "eigenvectors 2-4 (in the span of U)": U[:, 2:5].copy()}
    errors = []
    for name, P in cases.items():
        expected = basis.project(P)
        started = not tracemalloc.is_tracing()
        if started:
            tracemalloc.start()
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        try:
            result = fn(U.copy(), mass.copy(), P.copy())
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"{name}: raised {type(err).__name__}: {err}")
            continue
        finally:
            peak = tracemalloc.get_traced_memory()[1] - before
            if started:
                tracemalloc.stop()
        result = np.asarray(result, dtype=float)
        if result.shape != P.shape:
            errors.append(f"{name}: expected shape {P.shape}, got {result.shape}")
        elif not np.allclose(result, expected, atol=1e-10):
            hint = ""
            if not result.any():
                hint = " (all zeros: still the placeholder?)"
            elif np.allclose(result, U @ (U.T @ P), atol=1e-10):
                hint = " (this is U Uᵀ P: the mass matrix M is missing)"
            elif np.allclose(result, P - expected, atol=1e-10):
                hint = " (this is the high band P - X P)"
            errors.append(f"{name}: differs from the reference by {np.abs(result - expected).max():.2g}{hint}")
        elif peak > dense_bytes / 4:
            errors.append(f"{name}: right values, but the call allocated {peak / 1e6:.2f} MB, as much as an "
                          f"(n, n) matrix ({dense_bytes / 1e6:.2f} MB): multiply right to left, "
                          "U @ (U.T @ (mass[:, None] * P))")
    return _report("check_projection", errors)


def check_polar(fn, n_cases: int = 6, seed: int = 0) -> bool:
    """Grade a reader's polar decomposition ``fn(T) -> (R, S)`` against :func:`dsm_lite.dr.polar_decomposition`.

    Parameters
    ----------
    fn : callable
        Takes one (3, 3) float array ``T`` and returns the pair ``(R, S)`` of (3, 3) arrays with
        ``T = R S``, ``R`` a proper rotation (``det R = +1``) and ``S`` symmetric.
    n_cases : int
        Cases to try, at least 4: a rotation, a symmetric positive definite stretch, a reflection
        (``det T < 0``), then random matrices near the identity and in general position.
    seed : int

    Returns
    -------
    passed : bool
        Also printed as a one-line verdict, with a hint for the usual mistakes (the placeholder,
        the factors in the wrong order, a reflection left in ``R``, a product that is not ``T``).

    Notes
    -----
    With :math:`T = U \\Sigma V^\\top` and :math:`D = \\operatorname{diag}(1, 1, \\det(U V^\\top))`
    the reference is :math:`R = U D V^\\top`, :math:`S = V D \\Sigma V^\\top`; for distinct
    singular values it is unique, so any correct implementation matches it to rounding.

    Used in: ``03_dr_features.ipynb``.
    """
    rng = np.random.default_rng(seed)
    rotation = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix()
    Q = Rotation.random(random_state=rng).as_matrix()
    fixed = [rotation,
             Q @ np.diag([1.3, 0.9, 0.6]) @ Q.T,
             rotation @ np.diag([1.2, 1.0, -0.7])]
    errors = []
    for case in range(n_cases):
        if case < len(fixed):
            T = fixed[case]
        elif case % 2:
            T = rng.normal(size=(3, 3))
        else:
            T = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
        R_ref, S_ref = polar_decomposition(T)
        try:
            R, S = (np.asarray(X, dtype=float) for X in fn(T.copy()))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if R.shape != (3, 3) or S.shape != (3, 3):
            errors.append(f"case {case}: expected two (3, 3) matrices, got shapes {R.shape} and {S.shape}")
            continue
        if np.allclose(R, R_ref, atol=1e-8) and np.allclose(S, S_ref, atol=1e-8):
            continue
        if np.allclose(R, np.eye(3)) and np.allclose(S, np.eye(3)) and not np.allclose(T, np.eye(3)):
            hint = " (R = S = I: still the placeholder?)"
        elif np.allclose(S @ R, T, atol=1e-8) and not np.allclose(R @ S, T, atol=1e-8):
            hint = " (S R = T: that is the left polar decomposition; here T = R S, stretch first)"
        elif np.linalg.det(R) < 0:
            hint = " (det R = -1: a reflection; flip the last singular direction so R stays a rotation)"
        elif not np.allclose(R.T @ R, np.eye(3), atol=1e-8):
            hint = " (R is not orthogonal)"
        elif not np.allclose(S, S.T, atol=1e-8):
            hint = " (S is not symmetric)"
        elif not np.allclose(R @ S, T, atol=1e-8):
            hint = f" (R S differs from T by {np.abs(R @ S - T).max():.2g})"
        else:
            hint = " (R S = T, but S should be V D Σ Vᵀ: symmetric, with the sign flip on its smallest direction)"
        errors.append(f"case {case}: differs from the reference by "
                      f"{max(np.abs(R - R_ref).max(), np.abs(S - S_ref).max()):.2g}{hint}")
    return _report("check_polar", errors)


def check_kl(fn, seed: int = 0) -> bool:
    """Grade a reader's ``fn(mu, log_sigma) -> float``: KL(N(mu, sigma^2) || N(0, 1)), averaged.

    ``mu`` and ``log_sigma`` are (B, n_latent, c) numpy arrays, ``log_sigma`` the log of the
    standard deviation; the answer is the mean over all entries of
    :math:`-\\tfrac12 - \\log\\sigma + \\tfrac12\\mu^2 + \\tfrac12\\sigma^2`
    (:func:`dsm_lite.nn.kl_divergence`). Hints for a sum instead of a mean and for reading
    ``log_sigma`` as a log variance.

    Used in: ``04_vgae_training.ipynb``.
    """
    import torch

    from dsm_lite.nn import kl_divergence
    rng = np.random.default_rng(seed)
    errors = []
    for case, (scale_mu, scale_ls) in enumerate([(0.0, 0.0), (1.0, 0.0), (0.5, 0.4), (2.0, 1.0)]):
        mu, ls = scale_mu * rng.normal(size=(2, 8, 4)), scale_ls * rng.normal(size=(2, 8, 4))
        ref = float(kl_divergence(torch.from_numpy(mu), torch.from_numpy(ls)))
        try:
            got = float(fn(mu.copy(), ls.copy()))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if abs(got - ref) <= 1e-9 * max(1.0, abs(ref)):
            continue
        as_logvar = float(np.mean(-0.5 - 0.5 * ls + 0.5 * mu ** 2 + 0.5 * np.exp(ls)))
        if abs(got - ref * mu.size) <= 1e-9 * abs(ref * mu.size):
            hint = " (that is the sum over entries; take the mean)"
        elif abs(got - as_logvar) <= 1e-9 * max(1.0, abs(as_logvar)):
            hint = " (log_sigma read as log variance: sigma^2 = exp(2 log_sigma))"
        elif got == 0 and ref != 0:
            hint = " (0: still the placeholder?)"
        else:
            hint = ""
        errors.append(f"case {case}: got {got:.6g}, expected {ref:.6g}{hint}")
    return _report("check_kl", errors)


def check_vcconv(fn, seed: int = 0) -> bool:
    """Grade a reader's spatially varying convolution against :class:`dsm_lite.nn.VcConv`.

    ``fn(x, neighbourhood, coefficients, weight, bias) -> y`` with ``x`` (n_in, c_in),
    ``neighbourhood`` (n_out, K) int padded with ``n_in``, ``coefficients`` (n_out, K, n_basis),
    ``weight`` (n_basis, c_in, c_out), ``bias`` (n_out, c_out), all numpy; the answer is
    :math:`y_p = \\sum_s \\sum_b c_{psb} W_b^\\top x_{q(p,s)} + \\beta_p` over the real (unpadded)
    slots, shape (n_out, c_out).

    Used in: ``04_vgae_training.ipynb``.
    """
    import torch

    from dsm_lite.nn import VcConv
    rng = np.random.default_rng(seed)
    n_in, n_out, K, nb, c_in, c_out = 9, 4, 5, 3, 2, 3
    errors = []
    for case in range(3):
        nbr = np.stack([np.concatenate([rng.choice(n_in, size=K - 1 - (p % 2), replace=False),
                                        [n_in] * (1 + p % 2)]) for p in range(n_out)])
        layer = VcConv(nbr, n_in, c_in, c_out, n_basis=nb).double()
        with torch.no_grad():
            layer.coefficients.copy_(torch.from_numpy(rng.normal(size=(n_out, K, nb))))
            layer.bias.copy_(torch.from_numpy(rng.normal(size=(n_out, c_out))))
        x = rng.normal(size=(n_in, c_in))
        with torch.no_grad():
            ref = layer(torch.from_numpy(x)[:, None, :])[:, 0].numpy()
        coeffs = layer.coefficients.detach().numpy().copy()      # padded slots hold numbers too
        try:
            got = np.asarray(fn(x.copy(), nbr.copy(), coeffs, layer.weight.detach().numpy().copy(),
                                layer.bias.detach().numpy().copy()), dtype=float)
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if got.shape != ref.shape:
            errors.append(f"case {case}: expected shape {ref.shape}, got {got.shape}")
        elif not np.allclose(got, ref, atol=1e-9):
            hint = " (all zeros: still the placeholder?)" if not got.any() else (
                " (padded slots, index n_in, must contribute nothing)")
            errors.append(f"case {case}: differs from the reference by {np.abs(got - ref).max():.2g}{hint}")
    return _report("check_vcconv", errors)


def check_band_ratio(fn, seed: int = 0) -> bool:
    """Grade a reader's ``fn(basis, D) -> float``: the ratio of a change ``D``'s high band to its low band.

    ``basis`` is a :class:`SpectralBasis`, ``D`` an (n, 3) change of a mesh; the answer is
    :math:`\\lVert D_\\text{high}\\rVert_M / \\lVert D_\\text{low}\\rVert_M` with
    :math:`D_\\text{low} = U U^\\top M D`, :math:`D_\\text{high} = D - D_\\text{low}` and
    :math:`\\lVert X\\rVert_M^2 = \\sum_i m_i \\lVert x_i\\rVert^2` (what
    :func:`dsm_lite.editing.band_leakage` returns for a low-band edit). Hints for an unweighted
    norm and for the ratio upside down.

    Used in: ``05_multifrequency_editing.ipynb``.
    """
    rng = np.random.default_rng(seed)
    template = SyntheticFaceModel(n_vertices=400).template
    basis = SpectralBasis.from_mesh(template, SyntheticFaceModel(n_vertices=400).faces, 16)
    errors = []
    for case in range(4):
        smooth = basis.eigenvectors @ rng.normal(size=(16, 3))
        D = smooth + 10.0 ** -case * rng.normal(size=smooth.shape) * np.abs(smooth).mean()
        low, high = basis.split(D)
        norm = lambda X, w: float(np.sqrt(np.sum(w[:, None] * X ** 2)))
        ref = norm(high, basis.mass) / norm(low, basis.mass)
        try:
            got = float(fn(basis, D.copy()))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if abs(got - ref) <= 1e-8 * max(ref, 1e-12):
            continue
        ones = np.ones_like(basis.mass)
        if abs(got - norm(high, ones) / norm(low, ones)) <= 1e-8 * ref:
            hint = " (unweighted norms: weight each vertex by basis.mass)"
        elif got > 0 and abs(1.0 / got - ref) <= 1e-8 * ref:
            hint = " (upside down: the high band over the low band)"
        elif got == 0:
            hint = " (0: still the placeholder?)"
        else:
            hint = ""
        errors.append(f"case {case}: got {got:.6g}, expected {ref:.6g}{hint}")
    return _report("check_band_ratio", errors)


def check_interpolate_codes(fn, seed: int = 0) -> bool:
    """Grade a reader's ``fn(codes_1, codes_2, alpha, beta) -> (z_low, z_high)``: Z(α, β).

    The low band's code is :math:`(1 - \\beta) Z_1^\\text{low} + \\beta Z_2^\\text{low}` and the
    high band's :math:`(1 - \\alpha) Z_1^\\text{high} + \\alpha Z_2^\\text{high}`
    (:func:`dsm_lite.editing.interpolate_codes`). Hints for the two weights swapped and for the
    faces swapped.

    Used in: ``07_interpolation_and_conditioning.ipynb``.
    """
    from dsm_lite.editing import interpolate_codes
    rng = np.random.default_rng(seed)
    errors = []
    for case, (alpha, beta) in enumerate([(0.25, 0.5), (0.0, 1.0), (0.3, 0.9), (0.6, 0.6), (1.5, -0.2)]):
        c1, c2 = tuple(rng.normal(size=(8, 4)) for _ in range(2)), tuple(rng.normal(size=(8, 4)) for _ in range(2))
        ref = interpolate_codes(c1, c2, alpha, beta)
        try:
            got = tuple(np.asarray(z, dtype=np.float64) for z in fn(c1, c2, alpha, beta))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if len(got) == 2 and all(g.shape == r.shape and np.allclose(g, r, atol=1e-12) for g, r in zip(got, ref)):
            continue
        close = lambda a, b: len(a) == 2 and all(x.shape == y.shape and np.allclose(x, y) for x, y in zip(a, b))
        if close(got, interpolate_codes(c1, c2, beta, alpha)):
            hint = " (alpha and beta swapped: beta weighs the low band, alpha the high band)"
        elif close(got, interpolate_codes(c2, c1, alpha, beta)):
            hint = " (the faces swapped: weight 0 gives face 1)"
        else:
            hint = ""
        errors.append(f"case {case} (alpha={alpha}, beta={beta}): wrong codes{hint}")
    return _report("check_interpolate_codes", errors)


def _strict_front(P):
    """The front of the common slip: any other point no worse on both (a tie included) beats a point."""
    no_worse = (P[None, :, :] <= P[:, None, :]).all(-1) & ~np.eye(len(P), dtype=bool)
    return ~no_worse.any(1)


def check_pareto_front(fn, seed: int = 0) -> bool:
    """Grade a reader's ``fn(points) -> (N,) bool``: the points no other point beats on both coordinates.

    Lower is better on each coordinate, and a point is beaten only by one at most as large on both
    and smaller on one (:func:`dsm_lite.evaluation.pareto_front`), so tied points both stay on the
    front. Hints for a front of the largest values and for ties dropped.

    Used in: ``06_evaluation.ipynb``.
    """
    from dsm_lite.evaluation import pareto_front
    rng = np.random.default_rng(seed)
    cases = [np.array([[1.0, 3.0], [3.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), np.array([[1.0, 1.0], [1.0, 1.0], [2.0, 0.5]])]
    cases += [rng.integers(0, 5, (12, 2)).astype(float) for _ in range(3)] + [rng.normal(size=(20, 2))]
    errors = []
    for case, P in enumerate(cases):
        ref = pareto_front(P)
        try:
            got = np.asarray(fn(P.copy()))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if got.shape == ref.shape and np.array_equal(got.astype(bool), ref):
            continue
        if got.shape == ref.shape and np.array_equal(got.astype(bool), pareto_front(-P)):
            hint = " (that is the front of the largest values: lower L1 and DAME are better)"
        elif got.shape == ref.shape and np.array_equal(got.astype(bool), _strict_front(P)):
            hint = " (points missing: a tie does not beat a point, only a point no worse on both and better on one)"
        else:
            hint = ""
        errors.append(f"case {case} ({len(P)} points): wrong front{hint}")
    return _report("check_pareto_front", errors)


def check_holm(fn, seed: int = 0) -> bool:
    """Grade a reader's ``fn(p_values, alpha) -> (m,) bool``: Holm's step-down correction.

    Compares with :func:`dsm_lite.evaluation.holm` on hand-made families (one where Holm rejects
    more than Bonferroni, one where it must stop at the first failure, ties) and random ones.
    Hints for the uncorrected test (``p <= alpha``), for Bonferroni (``p <= alpha / m``) and for a
    step-down that does not stop at the first failure.

    Used in: ``08_what_we_learned.ipynb``.
    """
    from dsm_lite.evaluation import holm
    rng = np.random.default_rng(seed)
    cases = [(np.array([0.01, 0.02, 0.03, 0.5]), 0.05), (np.array([0.04, 0.001, 0.03]), 0.05),
             (np.array([0.001, 0.2, 0.012, 0.013]), 0.05), (np.array([0.01, 0.01, 0.01]), 0.05),
             (np.array([0.6]), 0.05)]
    cases += [(rng.uniform(0, 0.06, size=m), alpha) for m, alpha in ((6, 0.05), (10, 0.1), (4, 0.01))]

    def no_stop(p, alpha):                     # every p against its own threshold, without stopping
        order = np.argsort(p, kind="stable")
        reject = np.zeros(len(p), bool)
        reject[order] = p[order] <= alpha / (len(p) - np.arange(len(p)))
        return reject

    wrong = {"that is the uncorrected test, p <= alpha: several comparisons need a correction":
             lambda p, alpha: p <= alpha,
             "that is Bonferroni's p <= alpha / m: Holm's thresholds grow, alpha / m, alpha / (m - 1), ...":
             lambda p, alpha: p <= alpha / len(p),
             "the step-down stops at the first p-value above its threshold; none after it is rejected":
             no_stop}
    errors = []
    for case, (p, alpha) in enumerate(cases):
        ref = holm(p, alpha)
        try:
            got = np.asarray(fn(p.copy(), alpha))
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if got.shape == ref.shape and np.array_equal(got.astype(bool), ref):
            continue
        hints = [text for text, rule in wrong.items()
                 if got.shape == ref.shape and np.array_equal(got.astype(bool), rule(p, alpha))]
        errors.append(f"case {case} (p = {np.round(p, 4).tolist()}, alpha = {alpha}): expected "
                      f"{ref.tolist()}, got {got.tolist()}" + (f" ({hints[0]})" if hints else ""))
    return _report("check_holm", errors)


def check_low_band_transfer(fn, pipeline, meshes, n_cases: int = 3, seed: int = 0) -> bool:
    """Grade a reader's ``fn(pipeline, S0, S1, T0) -> T1``: the low band's change alone.

    Parameters
    ----------
    fn : callable
        Takes a fitted pipeline and three aligned meshes (n, 3) (the source before and after, the
        target before) and returns the target after (n, 3): its low band's features moved by the
        source's change of them, its high band's features kept.
    pipeline : BandPipeline
    meshes : (B, n, 3) float array
        Aligned meshes of the pipeline's connectivity (B >= 3) to draw the cases from.

    Compares with :func:`dsm_lite.transfer.band_transfer` with ``bands=("low",)``. Hints for
    adding the vertex offsets and for moving both bands.

    Used in: ``09_deformation_transfer.ipynb``.
    """
    from dsm_lite.transfer import band_transfer, offset_transfer
    rng = np.random.default_rng(seed)
    errors = []
    for case in range(n_cases):
        S0, S1, T0 = meshes[rng.choice(len(meshes), 3, replace=False)]
        ref = band_transfer(pipeline, S0, S1, T0, bands=("low",))
        try:
            got = np.asarray(fn(pipeline, S0.copy(), S1.copy(), T0.copy()), dtype=float)
        except Exception as err:  # the reader's code: report, don't crash the notebook
            errors.append(f"case {case} raised {type(err).__name__}: {err}")
            continue
        if got.shape == ref.shape and np.allclose(got, ref, atol=1e-9):
            continue
        hints = [text for text, other in (
            ("that adds the source's vertex offsets: transfer the low band's features only",
             offset_transfer(S0, S1, T0)),
            ("that moves both bands: keep the target's own high-band features",
             band_transfer(pipeline, S0, S1, T0))) if got.shape == ref.shape and np.allclose(got, other, atol=1e-9)]
        size = np.abs(got - ref).max() if got.shape == ref.shape else None
        errors.append(f"case {case}: " + (f"expected shape {ref.shape}, got {got.shape}" if size is None
                                          else f"off by up to {size:.3g}") + (f" ({hints[0]})" if hints else ""))
    return _report("check_low_band_transfer", errors)
