"""The notebook exercise graders pass right answers and catch the usual wrong ones."""

import numpy as np
import pytest

from dsm_lite.dr import polar_decomposition
from dsm_lite.exercises import check_kabsch, check_polar, check_projection, check_triangle_laplacian
from dsm_lite.mesh import kabsch


def test_check_kabsch_accepts_the_reference(capsys):
    assert check_kabsch(kabsch)
    assert "correct" in capsys.readouterr().out


def test_check_kabsch_catches_a_missing_reflection_fix(capsys):
    def without_fix(A, B):
        U, _, Wt = np.linalg.svd(A.T @ B)
        return Wt.T @ U.T

    assert not check_kabsch(without_fix)
    assert "det R = -1" in capsys.readouterr().out


def test_check_kabsch_reports_exceptions_and_shapes_without_raising(capsys):
    assert not check_kabsch(lambda A, B: 1 / 0)
    assert "ZeroDivisionError" in capsys.readouterr().out
    assert not check_kabsch(lambda A, B: np.eye(2))
    assert "expected a (3, 3) matrix" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# check_triangle_laplacian


def triangle_laplacian_by_hand(P):
    """The cotangent Laplacian of one triangle, written out corner by corner."""
    L = np.zeros((3, 3))
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        u, w = P[i] - P[k], P[j] - P[k]
        cot = u @ w / np.linalg.norm(np.cross(u, w))
        L[i, j] = L[j, i] = -0.5 * cot
    L[np.diag_indices(3)] = -L.sum(axis=1)
    return L


def test_check_triangle_laplacian_accepts_a_right_answer(capsys):
    assert check_triangle_laplacian(triangle_laplacian_by_hand)
    assert "correct" in capsys.readouterr().out
    # The right isosceles triangle of its first case, by hand: cot 90° = 0, cot 45° = 1.
    P = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert np.allclose(triangle_laplacian_by_hand(P), [[1, -0.5, -0.5], [-0.5, 0.5, 0], [-0.5, 0, 0.5]])


@pytest.mark.parametrize("wrong, hint", [
    (lambda P: -triangle_laplacian_by_hand(P), "opposite sign"),
    (lambda P: 2 * triangle_laplacian_by_hand(P), "twice too large"),
    (lambda P: triangle_laplacian_by_hand(P) - np.diag(np.diag(triangle_laplacian_by_hand(P))), "sum to zero"),
    (lambda P: triangle_laplacian_by_hand(P[[1, 2, 0]]), "third corner"),
    (lambda P: np.zeros((3, 3)), "placeholder"),
])
def test_check_triangle_laplacian_names_the_usual_mistakes(wrong, hint, capsys):
    assert not check_triangle_laplacian(wrong)
    out = capsys.readouterr().out
    assert "not yet" in out and hint in out


def test_check_triangle_laplacian_reports_exceptions_and_shapes_without_raising(capsys):
    assert not check_triangle_laplacian(lambda P: P[0, 3])
    assert "IndexError" in capsys.readouterr().out
    assert not check_triangle_laplacian(lambda P: np.eye(2))
    assert "expected a (3, 3) matrix" in capsys.readouterr().out


def reference_projection(U, mass, P):
    return U @ (U.T @ (mass[:, None] * P))


def test_check_projection_accepts_the_reference(capsys):
    assert check_projection(reference_projection)
    assert "check_projection: correct." in capsys.readouterr().out


def test_check_projection_catches_the_placeholder_a_missing_mass_matrix_and_the_high_band(capsys):
    assert not check_projection(lambda U, mass, P: np.zeros_like(P))
    assert "still the placeholder?" in capsys.readouterr().out
    assert not check_projection(lambda U, mass, P: U @ (U.T @ P))
    assert "the mass matrix M is missing" in capsys.readouterr().out
    assert not check_projection(lambda U, mass, P: P - reference_projection(U, mass, P))
    assert "the high band" in capsys.readouterr().out


def test_check_projection_catches_a_dense_projector_with_right_values(capsys):
    def dense(U, mass, P):
        X = U @ U.T @ np.diag(mass)  # the paper's dense X: right values, O(n²) memory
        return X @ P

    assert not check_projection(dense)
    out = capsys.readouterr().out
    assert "right values" in out and "as much as an (n, n) matrix" in out


def test_check_projection_reports_exceptions_and_shapes_without_raising(capsys):
    assert not check_projection(lambda U, mass, P: 1 / 0)
    assert "ZeroDivisionError" in capsys.readouterr().out
    assert not check_projection(lambda U, mass, P: P[:, :1])
    assert "expected shape (400, 3), got (400, 1)" in capsys.readouterr().out


def polar_by_svd(T):
    U, sigma, Vt = np.linalg.svd(T)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt, Vt.T @ D @ np.diag(sigma) @ Vt


def test_check_polar_accepts_the_reference_and_an_svd_by_hand(capsys):
    assert check_polar(polar_decomposition)
    assert check_polar(polar_by_svd)
    assert capsys.readouterr().out.count("check_polar: correct.") == 2
    # By hand: a rotation about z times a stretch along x decomposes into exactly those factors.
    c, s = np.cos(0.4), np.sin(0.4)
    R_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R, S = polar_by_svd(R_z @ np.diag([2.0, 1.0, 1.0]))
    assert np.allclose(R, R_z) and np.allclose(S, np.diag([2.0, 1.0, 1.0]))


def test_check_polar_catches_a_missing_reflection_fix(capsys):
    def without_fix(T):
        U, sigma, Vt = np.linalg.svd(T)
        return U @ Vt, Vt.T @ np.diag(sigma) @ Vt

    assert not check_polar(without_fix)
    out = capsys.readouterr().out
    assert "case 2" in out and "det R = -1" in out


@pytest.mark.parametrize("wrong, hint", [
    (lambda T: (np.eye(3), np.eye(3)), "placeholder"),
    (lambda T: (polar_by_svd(T.T)[0].T, polar_by_svd(T.T)[1]), "left polar decomposition"),
    (lambda T: (polar_by_svd(T)[0], polar_by_svd(T)[1] + np.triu(np.full((3, 3), 0.1), 1)), "not symmetric"),
    (lambda T: (polar_by_svd(T)[0], 2 * polar_by_svd(T)[1]), "R S differs from T"),
])
def test_check_polar_names_the_usual_mistakes(wrong, hint, capsys):
    assert not check_polar(wrong)
    out = capsys.readouterr().out
    assert "not yet" in out and hint in out


def test_check_polar_reports_exceptions_and_shapes_without_raising(capsys):
    assert not check_polar(lambda T: 1 / 0)
    assert "ZeroDivisionError" in capsys.readouterr().out
    assert not check_polar(lambda T: (np.eye(2), np.eye(3)))
    assert "expected two (3, 3) matrices" in capsys.readouterr().out


def test_check_kl_grades_right_and_wrong_answers(capsys):
    from dsm_lite.exercises import check_kl
    right = lambda mu, ls: np.mean(-0.5 - ls + 0.5 * mu ** 2 + 0.5 * np.exp(2 * ls))
    assert check_kl(right)
    assert not check_kl(lambda mu, ls: np.sum(-0.5 - ls + 0.5 * mu ** 2 + 0.5 * np.exp(2 * ls)))
    assert "take the mean" in capsys.readouterr().out
    assert not check_kl(lambda mu, ls: np.mean(-0.5 - 0.5 * ls + 0.5 * mu ** 2 + 0.5 * np.exp(ls)))
    assert "log variance" in capsys.readouterr().out


def test_check_vcconv_grades_a_loop_and_catches_padding(capsys):
    from dsm_lite.exercises import check_vcconv

    def loop(x, nbr, c, W, bias, skip_padding=True):
        y = bias.copy()
        for p in range(nbr.shape[0]):
            for s, q in enumerate(nbr[p]):
                if q == x.shape[0] and skip_padding:
                    continue
                xq = x[q] if q < x.shape[0] else x[-1]
                y[p] += np.einsum("b,bio->o", c[p, s], W * xq[None, :, None])
        return y
    assert check_vcconv(loop)
    assert not check_vcconv(lambda *a: loop(*a, skip_padding=False))
    assert "padded slots" in capsys.readouterr().out
    assert not check_vcconv(lambda x, nbr, c, W, b: np.zeros((nbr.shape[0], W.shape[2])))


def test_check_band_ratio_grades_right_and_wrong_answers(capsys):
    from dsm_lite.exercises import check_band_ratio

    def right(basis, D):
        low, high = basis.split(D)
        return np.sqrt(np.sum(basis.mass[:, None] * high ** 2) / np.sum(basis.mass[:, None] * low ** 2))

    assert check_band_ratio(right)
    assert "correct" in capsys.readouterr().out
    assert not check_band_ratio(lambda basis, D: np.linalg.norm(basis.split(D)[1]) / np.linalg.norm(basis.split(D)[0]))
    assert "unweighted" in capsys.readouterr().out
    assert not check_band_ratio(lambda basis, D: 1.0 / right(basis, D))
    assert "upside down" in capsys.readouterr().out
    assert not check_band_ratio(lambda basis, D: 0.0)
    assert "placeholder" in capsys.readouterr().out


def test_check_interpolate_codes_grades_right_and_wrong_answers(capsys):
    from dsm_lite.exercises import check_interpolate_codes

    def right(c1, c2, alpha, beta):
        return (1 - beta) * c1[0] + beta * c2[0], (1 - alpha) * c1[1] + alpha * c2[1]

    assert check_interpolate_codes(right)
    assert not check_interpolate_codes(lambda c1, c2, a, b: right(c1, c2, b, a))
    assert "alpha and beta swapped" in capsys.readouterr().out
    assert not check_interpolate_codes(lambda c1, c2, a, b: right(c2, c1, a, b))
    assert "the faces swapped" in capsys.readouterr().out
    assert not check_interpolate_codes(lambda c1, c2, a, b: (c1[0], c1[1]))


def test_check_pareto_front_grades_right_and_wrong_answers(capsys):
    from dsm_lite.exercises import check_pareto_front

    def right(P):   # a naive loop, written independently of the library's broadcast
        return np.array([not any((q <= p).all() and (q < p).any() for q in P) for p in P])

    assert check_pareto_front(right)
    assert not check_pareto_front(lambda P: right(-P))
    assert "front of the largest values" in capsys.readouterr().out
    strict = lambda P: np.array([not any((q <= p).all() for j, q in enumerate(P) if j != i) for i, p in enumerate(P)])
    assert not check_pareto_front(strict)
    assert "a tie does not beat a point" in capsys.readouterr().out
    assert not check_pareto_front(lambda P: np.ones(len(P), bool))
    assert not check_pareto_front(lambda P: 1 / 0)
    assert "raised ZeroDivisionError" in capsys.readouterr().out


def test_check_holm_grades_right_and_wrong_answers(capsys):
    from dsm_lite.evaluation import holm
    from dsm_lite.exercises import check_holm

    def by_hand(p, alpha):                      # Holm written out: thresholds alpha / m, alpha / (m - 1), ...
        reject = np.zeros(len(p), bool)
        for rank, i in enumerate(sorted(range(len(p)), key=lambda i: p[i])):
            if p[i] > alpha / (len(p) - rank):
                break
            reject[i] = True
        return reject

    assert check_holm(by_hand) and check_holm(holm)
    assert "correct" in capsys.readouterr().out
    assert not check_holm(lambda p, alpha: p <= alpha)
    assert "uncorrected" in capsys.readouterr().out
    assert not check_holm(lambda p, alpha: p <= alpha / len(p))
    assert "Bonferroni" in capsys.readouterr().out

    def no_stop(p, alpha):
        order = np.argsort(p)
        reject = np.zeros(len(p), bool)
        reject[order] = p[order] <= alpha / (len(p) - np.arange(len(p)))
        return reject

    assert not check_holm(no_stop)
    assert "stops at the first" in capsys.readouterr().out
    assert not check_holm(lambda p, alpha: 1 / 0)
    assert "ZeroDivisionError" in capsys.readouterr().out


def test_check_low_band_transfer_grades_right_and_wrong_answers(capsys):
    from dsm_lite.datasets import synthetic_faces
    from dsm_lite.exercises import check_low_band_transfer
    from dsm_lite.features import BandPipeline
    from dsm_lite.mesh import align
    from dsm_lite.transfer import band_transfer, offset_transfer

    ds = synthetic_faces(n_meshes=12, n_vertices=600, seed=0, n_expressions=2)
    P, _ = align(ds.vertices)
    pipeline = BandPipeline.fit(P, ds.faces, refine=0)

    def by_hand(pipeline, S0, S1, T0):              # the features written out, one band moved
        (l0, _), (l1, _), (lt, ht) = (pipeline.encode(X[None]) for X in (S0, S1, T0))
        return pipeline.decode(lt + l1 - l0, ht)[0]

    assert check_low_band_transfer(by_hand, pipeline, P)
    assert "correct" in capsys.readouterr().out
    assert not check_low_band_transfer(lambda pipe, S0, S1, T0: offset_transfer(S0, S1, T0), pipeline, P)
    assert "vertex offsets" in capsys.readouterr().out
    assert not check_low_band_transfer(lambda pipe, S0, S1, T0: band_transfer(pipe, S0, S1, T0), pipeline, P)
    assert "keep the target's own high-band" in capsys.readouterr().out
    assert not check_low_band_transfer(lambda pipe, S0, S1, T0: T0[:5], pipeline, P)
    assert "expected shape (600, 3), got (5, 3)" in capsys.readouterr().out
    assert not check_low_band_transfer(lambda *args: 1 / 0, pipeline, P)
    assert "ZeroDivisionError" in capsys.readouterr().out
