"""The notebook exercise graders pass right answers and catch the usual wrong ones."""

import numpy as np
import pytest

from dsm_lite.exercises import check_kabsch, check_projection, check_triangle_laplacian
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
