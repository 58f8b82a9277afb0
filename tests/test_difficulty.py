"""Tests of dsm_lite.difficulty: the mean face's error recomputed, and the bundled data set's
difficulty against the figures the method's claims need (PCA itself: tests/test_linear.py)."""

import numpy as np
import pytest

import dsm_lite.difficulty as difficulty_module
from dsm_lite.datasets import synthetic_faces, train_val_test_split
from dsm_lite.difficulty import difficulty, family_deformations
from dsm_lite.metrics import DAME_SCALE, L1_SCALE, dame
from dsm_lite.mesh import align
from dsm_lite.synthetic import DETAIL_FACTORS


def test_the_old_pca_functions_name_their_replacement():
    with pytest.raises(ImportError, match=r"pca_fit was renamed: use dsm_lite.linear.PCA\(n_components\).fit\(X\)"):
        from dsm_lite.difficulty import pca_fit  # noqa: F401
    with pytest.raises(ImportError, match="pca_reconstruct was renamed: use dsm_lite.linear.PCA"):
        difficulty_module.pca_reconstruct


def test_the_report_keeps_raw_errors_and_shows_the_paper_s_units():
    ds = synthetic_faces(40, 300, seed=0)
    report = difficulty(ds, components=(1, 4), n_detail_people=20, seed=0)
    # the mean face's error recomputed: the training people aligned, the held-out ones into their frame
    train, _, test = train_val_test_split(ds, (0.75, 0.0, 0.25), seed=0)
    P_train, alignment = align(ds.vertices[train], reference=ds.model.template)
    truth = alignment.align_new(ds.vertices[test])[0]
    guess = np.broadcast_to(P_train.mean(axis=0), truth.shape)
    assert report.mean_face["L1"] == pytest.approx(np.abs(truth - guess).mean(), rel=1e-12)
    assert report.mean_face["DAME"] == pytest.approx(np.mean(dame(truth, guess, ds.faces)), rel=1e-12)
    np.testing.assert_allclose(report.pca["L1 share"], report.pca["L1"] / report.mean_face["L1"])
    assert (f"L1 {L1_SCALE * report.mean_face['L1']:.2f} ×10⁻³, DAME {DAME_SCALE * report.mean_face['DAME']:.3f} ×10⁻²"
            in report.markdown())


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
