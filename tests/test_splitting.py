"""Choosing k: the shared eigensolve gives the splits a fresh fit gives, the search finds known
minima with few evaluations, and choose_k returns the best split it scored."""

import math

import numpy as np
import pytest

from dsm_lite.datasets import synthetic_faces
from dsm_lite.evaluation import BandPCA, score
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import align
from dsm_lite.spectral import SpectralBasis
from dsm_lite.splitting import SplitSearch, choose_k, golden_search, split_objective


@pytest.fixture(scope="module")
def faces():
    ds = synthetic_faces(n_meshes=40, n_vertices=600, seed=0, n_expressions=2)
    P, _ = align(ds.vertices)
    return P[:30], P[30:], ds.faces


def test_a_shared_eigensolve_splits_as_a_fresh_fit(faces):
    train, val, F = faces
    mean = train.mean(axis=0)
    shared = BandPipeline.fit(train, F, 12, basis=SpectralBasis.from_mesh(mean, F, 40), refine=0)
    fresh = BandPipeline.fit(train, F, 12, refine=0)
    assert shared.k == fresh.k == 12
    np.testing.assert_allclose(shared.low_band(val), fresh.low_band(val), atol=1e-9)
    np.testing.assert_allclose(shared.decode(*shared.encode(val)), fresh.decode(*fresh.encode(val)), atol=1e-8)
    with pytest.raises(ValueError, match="fewer than k = 50"):
        BandPipeline.fit(train, F, 50, basis=SpectralBasis.from_mesh(mean, F, 40))
    with pytest.raises(ValueError, match="basis must be built on the training mean"):
        BandPipeline.fit(train, F, 12, basis=SpectralBasis.from_mesh(val[0], F, 20))


def test_the_objective_is_the_linear_models_held_out_error_over_the_mean_faces(faces):
    train, val, F = faces
    (s,) = split_objective(train, val, F, [12], n_components=8, refine=0)
    linear = BandPCA(BandPipeline.fit(train, F, 12, refine=0), 8).fit(train)
    by_hand = score(val, linear.reconstruct(val), F)
    mean_face = score(val, np.broadcast_to(train.mean(axis=0), val.shape), F)
    assert s.l1 == pytest.approx(by_hand.mean("l1"), rel=1e-6) and s.dame == pytest.approx(by_hand.mean("dame"), rel=1e-6)
    assert s.objective == pytest.approx(s.l1 / mean_face.mean("l1") + s.dame / mean_face.mean("dame"), rel=1e-12)
    assert s.objective < 2.0, "the linear model beats the mean face"


def test_golden_search_finds_a_known_minimum_with_few_evaluations():
    calls = []

    def bowl(k):
        calls.append(k)
        return (math.log(k) - math.log(37)) ** 2

    assert abs(golden_search(bowl, 3, 500) - 37) <= 2
    assert len(calls) <= 16 and len(calls) == len(set(calls)), "each k once"
    # a minimum at the range's end, and a range of two
    assert golden_search(lambda k: -k, 3, 500) == 500
    assert golden_search(lambda k: k, 3, 500) == 3
    assert golden_search(lambda k: abs(k - 4), 3, 4) == 4
    with pytest.raises(ValueError, match="lo < hi"):
        golden_search(lambda k: k, 9, 9)
    with pytest.raises(ValueError, match="ratio must be a number > 1"):
        golden_search(lambda k: k, 3, 9, ratio=1.0)


@pytest.mark.slow
def test_choose_k_returns_the_best_split_it_scored(faces):
    train, val, F = faces
    choice = choose_k(train, val, F, k_range=(4, 80), n_components=8, refine=0, grid_points=4, ratio=1.3)
    ks = [s.k for s in choice.curve]
    assert ks == sorted(ks) and 4 in ks and 80 in ks
    assert choice.k == min(choice.curve, key=lambda s: s.objective).k
    rows = choice.table().splitlines()
    assert len(rows) == 2 + len(ks) and sum("**" in row for row in rows) == 1
    assert f"| **{choice.k}** |" in choice.table()
    with pytest.raises(ValueError, match=r"k_range must be integers .* <= n - 1 = 599, got \(4, 600\)"):
        choose_k(train, val, F, k_range=(4, 600))


def test_split_search_names_bad_input(faces):
    train, val, F = faces
    with pytest.raises(ValueError, match="one n"):
        SplitSearch(train, val[:, :10], F, 20)
    with pytest.raises(ValueError, match="k_max must be an integer in"):
        SplitSearch(train, val, F, 600)


@pytest.mark.slow
def test_dsm_lite_choose_k_prints_the_curve_and_its_best_split(capsys):
    from dsm_lite.cli import main
    assert main(["choose-k", "--n-meshes", "40", "--n-expressions", "2", "--n-vertices", "600", "--max-train", "12",
                 "--k-range", "6", "60", "--components", "8", "--refine", "0"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("12 training and ") and "suggested k: " in out and "default is 24" in out
    best = int(out.split("suggested k: ")[1].split()[0])
    assert f"| **{best}** |" in out


def test_config_meshes_keeps_whole_people():
    from dsm_lite.config import TrainConfig
    from dsm_lite.splitting import config_meshes
    cfg = TrainConfig(n_meshes=40, n_expressions=2, n_vertices=600)
    P_train, P_val, F = config_meshes(cfg, max_train=7)
    assert len(P_train) == 8 and len(P_val) > 0 and P_train.shape[1:] == (600, 3) and F.shape[1] == 3


def test_golden_search_scores_the_final_brackets_ends():
    # a unimodal integer objective whose minimum the interior steps alone can miss by one
    seen = []
    best = golden_search(lambda k: seen.append(k) or abs(k - 32) + 0.01 * k, 3, 500, ratio=1.02)
    assert best == 32
    with pytest.raises(ValueError, match="k_range must be two integers"):
        choose_k(np.zeros((3, 10, 3)), np.zeros((2, 10, 3)), np.zeros((1, 3), int), k_range=(4,))
