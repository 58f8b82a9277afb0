"""The notebook exercise graders pass right answers and catch the usual wrong ones."""

import numpy as np

from dsm_lite.exercises import check_kabsch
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
