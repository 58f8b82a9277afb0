"""Scores with their spread, the linear references against hand-built ones, and results files."""

import json

import numpy as np
import pytest

from dsm_lite.datasets import synthetic_faces
import dsm_lite.evaluation as evaluation
from dsm_lite.evaluation import (ResultRow, Score, comparison_table, linear_references,
                                 load_results, load_scores, load_sweep, markdown_table, paired_difference, pareto_front,
                                 pareto_models, plot_tradeoff, result_row, save_results, save_scores, score, verdict,
                                 within_noise)
from dsm_lite.features import BandPipeline
from dsm_lite.linear import PCA
from dsm_lite.mesh import align
from dsm_lite.metrics import DAME_SCALE, L1_SCALE, dame, l1_error


@pytest.fixture(scope="module")
def faces():
    ds = synthetic_faces(n_meshes=30, n_expressions=3, n_vertices=600, seed=5)
    P, _ = align(ds.vertices)
    return P[:24], P[24:], ds.faces


def test_score_keeps_per_mesh_values_and_their_standard_error(faces):
    train, test, F = faces
    rec = test + 0.01 * np.random.default_rng(0).standard_normal(test.shape)
    s = score(test, rec, F)
    np.testing.assert_allclose(s.l1, l1_error(test, rec))
    np.testing.assert_allclose(s.dame, dame(test, rec, F))
    assert s.mean("l1") == pytest.approx(np.mean(l1_error(test, rec)), rel=1e-12)      # raw, not the paper's units
    values = np.asarray(dame(test, rec, F))
    assert s.sem("dame") == pytest.approx(np.std(values, ddof=1) / np.sqrt(len(values)), rel=1e-12)
    assert s.summary() == {"l1": s.mean("l1"), "l1_se": s.sem("l1"), "dame": s.mean("dame"), "dame_se": s.sem("dame")}
    assert len(s) == len(test)
    with pytest.raises(ValueError, match="metric must be 'l1' or 'dame', got 'L2'"):
        s.mean("L2")
    with pytest.raises(ValueError, match="equal non-empty stacks"):
        score(test, rec[:2], F)


def test_grouped_standard_error_is_over_the_people_means():
    # two people, three meshes each: the error is that of two means, not of six values
    s = Score(np.array([1, 2, 3, 5, 6, 7]) * 1e-3, np.ones(6) * 1e-2, groups=np.array([4, 4, 4, 9, 9, 9]))
    assert s.mean("l1") == pytest.approx(4e-3) and s.n_groups == 2
    assert s.sem("l1") == pytest.approx(np.std([2e-3, 6e-3], ddof=1) / np.sqrt(2))     # = 2e-3
    ungrouped = Score(s.l1, s.dame)
    assert ungrouped.sem("l1") == pytest.approx(np.std([1, 2, 3, 5, 6, 7], ddof=1) / np.sqrt(6) * 1e-3)
    assert s.sem("l1") > ungrouped.sem("l1")          # correlated meshes: the per-mesh error was too small
    assert result_row("m", "test", s, 8).n_people == 2 and result_row("m", "test", ungrouped, 8).n_people == 0
    with pytest.raises(ValueError, match=r"Score.groups must be a 1-D array as long as l1 \(6\), got shape \(5,\)"):
        Score(s.l1, s.dame, groups=np.zeros(5))


def test_paired_difference_cancels_what_two_models_share():
    rng = np.random.default_rng(3)
    hardness = rng.lognormal(0, 1, 60) * 1e-3          # some faces are hard for every model
    people = np.repeat(np.arange(12), 5)
    a = Score(hardness * 1.10, hardness, people)
    b = Score(hardness, hardness * 1.2, people)
    d, se = paired_difference(a, b, "l1")
    assert d == pytest.approx(0.1 * hardness.mean())
    per_person = np.array([0.1 * hardness[people == p].mean() for p in range(12)])
    assert se == pytest.approx(np.std(per_person, ddof=1) / np.sqrt(12))
    assert within_noise(a, b, "l1")                     # unpaired, the 10 % is lost in the spread
    assert abs(d) > 2 * se                              # paired, it is plain
    assert paired_difference(a, b, "dame")[0] < 0
    with pytest.raises(ValueError, match="paired scores must be of the same meshes, got 60 and 59"):
        paired_difference(a, Score(b.l1[:59], b.dame[:59]), "l1")
    with pytest.raises(ValueError, match="different groups"):
        paired_difference(a, Score(b.l1, b.dame), "l1")


def test_scores_round_trip_through_npz(tmp_path):
    scores = {"train": Score(np.array([1e-3, 2e-3]), np.array([1e-2, 3e-2]), np.array([0, 1])),
              "test": Score(np.array([4e-3]), np.array([5e-2]))}
    save_scores(tmp_path / "m.scores.npz", scores)
    back = load_scores(tmp_path / "m.scores.npz")
    assert list(back) == ["train", "test"] and back == scores
    assert back["test"].groups is None
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FileNotFoundError, match="no scores file"):
        load_scores(tmp_path / "other.scores.npz")
    with pytest.raises(TypeError, match=r"save_scores\(path, scores\) takes the path first"):
        save_scores(scores, tmp_path / "swapped.scores.npz")


def test_old_names_raise_naming_the_new_ones():
    for old, new in (("write_results", r"save_results\(path, rows\)"), ("read_results", r"load_results\(path\)"),
                     ("read_sweep", r"load_sweep\(out\)"), ("pca_model", r"dsm_lite.linear.PCA\(n_components\)")):
        with pytest.raises(ImportError, match=f"dsm_lite.evaluation.{old} was renamed: use {new}"):
            getattr(evaluation, old)
    with pytest.raises(AttributeError, match="has no attribute 'nonsense'"):
        evaluation.nonsense


def test_within_noise_separates_different_and_equal_scores():
    rng = np.random.default_rng(1)
    a = Score(rng.normal(1e-3, 1e-4, 100), rng.normal(1e-2, 1e-3, 100))
    b = Score(a.l1 + 1e-7, a.dame * 1.0001)
    c = Score(a.l1 * 2, a.dame * 2)
    assert within_noise(a, b, "l1") and within_noise(a, b, "dame")
    assert not within_noise(a, c, "l1") and not within_noise(a, c, "dame")


@pytest.mark.slow
def test_linear_references_against_hand_built_models(faces):
    train, test, F = faces
    pipeline = BandPipeline.fit(train, F, refine=0)
    refs = linear_references(pipeline, train, test, 8)
    assert set(refs) == {"pca-euclidean", "pca-standardised", "pca-two-band"}
    flat = lambda X: X.reshape(len(X), -1)

    def projection(X_train, X, k):       # onto the mean plus the top k right singular vectors
        mean = X_train.mean(0)
        Vt = np.linalg.svd(X_train - mean, full_matrices=False)[2][:k]
        return (mean + (X - mean) @ Vt.T @ Vt).reshape(X.shape)

    np.testing.assert_allclose(refs["pca-euclidean"], projection(flat(train), flat(test), 8).reshape(test.shape),
                               atol=1e-12)
    sd = train.std(axis=0)
    mu = train.mean(axis=0)
    by_hand = projection(flat((train - mu) / sd), flat((test - mu) / sd), 8).reshape(test.shape) * sd + mu
    np.testing.assert_allclose(refs["pca-standardised"], by_hand, atol=1e-9)
    (low_t, high_t), (low, high) = pipeline.encode(train), pipeline.encode(test)
    two_band = pipeline.decode(projection(flat(low_t), flat(low), 4).reshape(low.shape),
                               projection(flat(high_t), flat(high), 4).reshape(high.shape))
    np.testing.assert_allclose(refs["pca-two-band"], two_band, atol=1e-12)
    # on the training meshes, more components fit better
    fit = lambda k: score(train, linear_references(pipeline, train, train, k)["pca-two-band"], F).mean("l1")
    assert fit(16) < fit(4)
    for rec in refs.values():
        assert score(test, rec, F).mean("l1") < score(test, np.broadcast_to(mu, test.shape), F).mean("l1")
    with pytest.raises(ValueError, match="must share n"):
        linear_references(pipeline, train, test[:, :10], 8)
    with pytest.raises(ValueError, match=r"n_components must be an integer in \[2, 23\], got 24"):
        linear_references(pipeline, train, test, 24)


def test_results_round_trip_through_json_and_csv(tmp_path):
    s = Score(np.array([1e-3, 2e-3, 3e-3]), np.array([1e-2, 1e-2, 4e-2]))
    rows = [result_row("dsm", "test", s, 64, command="dsm-lite train", seed=3, dataset="synthetic_faces()", epochs=5,
                       wall_seconds=12.5),
            result_row("pca-euclidean", "test", s, 64)]
    save_results(tmp_path / "results", rows)
    assert load_results(tmp_path / "results") == rows
    assert json.loads((tmp_path / "results.json").read_text())[0]["command"] == "dsm-lite train"
    csv_lines = (tmp_path / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("model,split,n_meshes,l1,l1_se") and len(csv_lines) == 3
    # rows hold raw values; the table shows them in the paper's units
    assert rows[0].l1 == pytest.approx(2e-3) and rows[0].dame_se == pytest.approx(np.std([1, 1, 4], ddof=1) / np.sqrt(3) * 1e-2)
    table = markdown_table(rows, "test")
    assert "| dsm | 64 | 1 | 5 | 2.000 ± 0.577 | 2.000 ± 1.000 | 3 |" in table
    assert "| pca-euclidean | 64 | 1 | – |" in table
    grouped = result_row("m", "test", Score(s.l1, s.dame, np.array([0, 0, 1])), 64, epochs=2)
    assert markdown_table([grouped], "test").endswith(" | 3 (2) |")
    with pytest.raises(ValueError, match="no rows for split 'train'"):
        markdown_table(rows, "train")
    with pytest.raises(FileNotFoundError, match="no results file"):
        load_results(tmp_path / "missing")
    assert isinstance(rows[1], ResultRow)
    # a model name with a dot of its own keeps it, with or without the suffix given
    save_results(tmp_path / "dsm-gamma0.4", rows)
    assert (tmp_path / "dsm-gamma0.4.json").is_file() and (tmp_path / "dsm-gamma0.4.csv").is_file()
    assert load_results(tmp_path / "dsm-gamma0.4") == load_results(tmp_path / "dsm-gamma0.4.json") == rows
    with pytest.raises(TypeError, match=r"save_results\(path, rows\) takes the path first"):
        save_results(rows, tmp_path / "swapped")


@pytest.mark.slow
def test_evaluate_model_scores_recomputed_by_hand(tmp_path):
    from conftest import train_tiny

    from dsm_lite.evaluation import evaluate_model, evaluation_markdown, latent_size
    from dsm_lite.train import prepare_data
    model, cfg = train_tiny(tmp_path / "run")
    data = prepare_data(cfg, model.pipeline, model.representation, features=False)
    assert latent_size(model) == cfg.n_latent * cfg.channels[-1] * 2 == 64
    results = evaluate_model(model, data.meshes, data.faces, data.people)
    train = data.meshes["train"]
    assert set(results) == set(data.meshes) and len(train) - 1 == 15     # PCA capped at 15, not 64
    flat = train.reshape(len(train), -1)
    mean = flat.mean(0)
    top = np.linalg.svd(flat - mean, full_matrices=False)[2][:15]
    for split, P in data.meshes.items():
        expected = {"model": model.reconstruct(P), "mean": np.broadcast_to(mean.reshape(-1, 3), P.shape),
                    "pca": (mean + (P.reshape(len(P), -1) - mean) @ top.T @ top).reshape(P.shape)}
        people = data.people[split]
        for method, R in expected.items():
            s = results[split][method]
            l1 = np.abs(P - R).mean(axis=(1, 2))               # L1: the mean absolute coordinate difference
            np.testing.assert_allclose(s.l1, l1, rtol=1e-9)
            np.testing.assert_allclose(s.dame, [dame(P[i], R[i], data.faces) for i in range(len(P))], rtol=1e-9)
            per_person = [l1[people == p].mean() for p in np.unique(people)]
            assert s.sem("l1") == pytest.approx(np.std(per_person, ddof=1) / np.sqrt(len(per_person)), rel=1e-9)
    assert results["train"]["pca"].mean("l1") < results["train"]["mean"].mean("l1")
    text = evaluation_markdown(results, latent_size(model))
    s = results["test"]["model"]
    assert (f"| model | 64 | 1 | – | {L1_SCALE * s.mean('l1'):.3f} ± {L1_SCALE * s.sem('l1'):.3f} | "
            f"{DAME_SCALE * s.mean('dame'):.3f} ± {DAME_SCALE * s.sem('dame'):.3f} | {len(s)} ({s.n_groups}) |") in text
    assert "| mean | 0 | 1 | – |" in text and "| pca | 15 | 1 | – |" in text and text.index("**train split**") < text.index("**test split**")
    assert results["train"]["pca"].mean("l1") < 1e-12            # 15 components span the 16 training meshes
    assert text.endswith("PCA has 15 components, capped from the model's latent size 64: with 16 training meshes "
                         "that is all they span, so PCA reproduces every training mesh and its training row is "
                         "zero by construction.\n")
    five = evaluate_model(model, {"train": train, "test": data.meshes["test"]}, data.faces, n_components=5)
    assert five["test"]["pca"].groups is None and "| pca | 5 | 1 | – |" in evaluation_markdown(five, 64, 5)
    assert "by construction" not in evaluation_markdown(five, 64, 5)
    with pytest.raises(ValueError, match=r"n_components must be an integer in \[1, 15\], got 16"):
        evaluate_model(model, data.meshes, data.faces, n_components=16)
    with pytest.raises(ValueError, match=r"meshes must hold a 'train' split of at least 2 meshes .* \['test'\]"):
        evaluate_model(model, {"test": data.meshes["test"]}, data.faces)
    with pytest.raises(ValueError, match=r"meshes\['test'\] must be a stack \(B, 600, 3\) .* got \(4, 500, 3\)"):
        evaluate_model(model, {"train": train, "test": data.meshes["test"][:4, :500]}, data.faces)


TINY = dict(n_vertices=600, n_expressions=2, split=(0.6, 0.2, 0.2), n_levels=3, channels=(8, 8, 8, 4), n_basis=4,
            batch_size=4, refine=0)


@pytest.mark.slow
def test_run_evaluation_trains_scores_and_resumes(tmp_path):
    from dsm_lite.evaluation import run_evaluation
    logged = []
    kw = dict(epochs=1, threads=1, models=["dsm-k10", "vgae-dr"], config=TINY | {"n_meshes": 20}, progress=False,
              log=logged.append)
    rows = run_evaluation(tmp_path, **kw)
    names = {(r.model, r.split) for r in rows}
    assert names == {(m, s) for m in ("pca-euclidean", "pca-standardised", "pca-two-band", "dsm-k10", "vgae-dr")
                     for s in ("train", "test")}
    assert (tmp_path / "dsm-k10" / "seed0" / "best.pt").is_file() and (tmp_path / "vgae-dr.csv").is_file()
    assert load_results(tmp_path / "results") == rows
    dsm = [r for r in rows if r.model == "dsm-k10"][0]
    assert dsm.epochs == 1 and dsm.latent_size == 64 and dsm.command.startswith("dsm-lite evaluate --all")
    assert dsm.steps == 3 and dsm.parameters == sum(p.numel() for p in load_model_net(tmp_path / "dsm-k10" / "seed0"))
    from dsm_lite.checkpoint import load_history
    assert dsm.wall_seconds >= round(float(np.sum(load_history(tmp_path / "dsm-k10" / "seed0")["seconds"])), 1) > 0
    assert all(np.isfinite([r.l1, r.dame, r.l1_se, r.dame_se]).all() for r in rows)
    for name, file in (("pca-euclidean", "pca-euclidean.scores.npz"), ("pca-two-band", "pca-two-band.scores.npz"),
                       ("dsm-k10", "dsm-k10.seed0.scores.npz"), ("vgae-dr", "vgae-dr.seed0.scores.npz")):
        scores = load_scores(tmp_path / file)            # per-mesh scores, errors over people
        for r in [r for r in rows if r.model == name]:
            s = scores[r.split]
            assert (r.l1, r.dame_se, r.n_meshes) == (pytest.approx(s.mean("l1")), pytest.approx(s.sem("dame")), len(s))
            assert r.n_people == s.n_groups < r.n_meshes
    logged.clear()
    assert run_evaluation(tmp_path, **kw) == rows            # everything there: nothing is trained again
    assert not any("scored" in line for line in logged)
    # a second seed trains only the new runs; the sweep's scores average each mesh over the seeds
    two = run_evaluation(tmp_path, **kw | {"seeds": (0, 1), "models": ["vgae-dr"]})
    assert sorted((r.seed, r.split) for r in two if r.model == "vgae-dr") == [(0, "test"), (0, "train"), (1, "test"), (1, "train")]
    assert [line for line in logged if "scored" in line] == [f"vgae-dr seed 1: scored -> {tmp_path / 'vgae-dr.json'}"]
    _, sweep = load_sweep(tmp_path)
    runs = [load_scores(tmp_path / f"vgae-dr.seed{s}.scores.npz")["test"] for s in (0, 1)]
    np.testing.assert_allclose(sweep["vgae-dr"]["test"].l1, (runs[0].l1 + runs[1].l1) / 2)
    assert not np.array_equal(runs[0].l1, runs[1].l1)       # the seeds train different networks
    text = markdown_table(two, "test")
    line = [ln for ln in text.splitlines() if ln.startswith("| vgae-dr |")][0]
    sd = np.std([r.l1 for r in two if r.model == "vgae-dr" and r.split == "test"], ddof=1) * L1_SCALE
    assert line.startswith("| vgae-dr | 64 | 2 | 1 | ") and f"({sd:.3f})" in line
    with pytest.raises(ValueError, match="unknown model 'dsm-k7'"):
        run_evaluation(tmp_path, epochs=1, models=["dsm-k7"])
    with pytest.raises(ValueError, match="protocol must be one of"):
        run_evaluation(tmp_path, protocol="smiles")


def load_model_net(run):
    from dsm_lite.checkpoint import load_model
    return load_model(run / "best.pt").net.parameters()


def test_the_next_probe_rate_moves_past_an_end_of_the_grid_until_the_best_is_inside():
    from dsm_lite.evaluation import next_probe_rate
    grid, inf = (5e-4, 1e-3, 2e-3), float("inf")
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.7, 2e-3: 0.6}, grid) == 4e-3          # still falling: go up
    assert next_probe_rate({5e-4: 0.4, 1e-3: 0.5, 2e-3: 0.6}, grid) == 2.5e-4        # still rising: go down
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.5, 2e-3: 0.6}, grid) is None          # a minimum inside
    assert next_probe_rate({5e-4: inf, 1e-3: inf, 2e-3: inf}, grid) == 2.5e-4        # all diverged: go down
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.7, 2e-3: 0.6, 4e-3: inf}, grid) is None   # 4e-3 diverged: 2e-3 it is
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.7, 2e-3: 0.6, 4e-3: 0.5}, grid) == 8e-3
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.7, 2e-3: 0.6, 4e-3: 0.5, 8e-3: 0.4}, grid) is None  # two added: enough
    assert next_probe_rate({5e-4: 0.8, 1e-3: 0.7, 2e-3: 0.6}, grid, bracket=0) is None
    assert next_probe_rate({1e-3: 0.5}, (1e-3,)) is None                             # one rate has no ends
    assert next_probe_rate({5e-4: 0.6, 1e-3: 0.6, 2e-3: 0.7}, grid) == 2.5e-4        # a tie: the lower rate is best
    thirds = (1 / 3 * 1e-3, 1e-3, 3e-3)                  # keys as the probes file writes them, six digits
    assert next_probe_rate({float(f"{lr:g}"): v for lr, v in zip(thirds, (0.8, 0.7, 0.6))}, thirds, bracket=1) == 6e-3


@pytest.mark.slow
def test_a_probe_extends_its_grid_past_a_best_end_once_per_bracket_and_no_further(tmp_path):
    from dsm_lite.evaluation import probe_learning_rates
    kw = dict(epochs=2, threads=1, config=TINY | {"n_meshes": 20}, bracket=1, log=lambda *a: None)
    best = probe_learning_rates(tmp_path, "vgae-dr", [1e-3, 1e4], **kw)      # 1e4 diverges: 1e-3 is the low end
    scores = json.loads((tmp_path / "probes.json").read_text())["vgae-dr"]["scores"]
    assert set(scores) == {"0.001", "10000", "0.0005"} and best in (1e-3, 5e-4)
    assert probe_learning_rates(tmp_path, "vgae-dr", [1e-3, 1e4], **kw) == best   # nothing more to run
    assert set(json.loads((tmp_path / "probes.json").read_text())["vgae-dr"]["scores"]) == set(scores)


@pytest.mark.slow
def test_a_probe_picks_the_rate_with_the_best_validation_score_and_records_each(tmp_path):
    from dsm_lite.checkpoint import load_history
    from dsm_lite.evaluation import probe_learning_rates
    from dsm_lite.evaluation import probed_rates, run_evaluation
    kw = dict(epochs=2, threads=1, config=TINY | {"n_meshes": 20}, bracket=0, log=lambda *a: None)
    best = probe_learning_rates(tmp_path, "vgae-dr", [1e-3, 1e4], **kw)      # 1e4 diverges at once
    probes = json.loads((tmp_path / "probes.json").read_text())["vgae-dr"]
    assert probes["scores"]["10000"] == float("inf") and best == 1e-3
    assert probes["scores"]["0.001"] == pytest.approx(min(load_history(tmp_path / "probes" / "vgae-dr-lr0.001")["score"]))
    again = probe_learning_rates(tmp_path, "vgae-dr", [1e-3, 1e-2], **kw)     # only 1e-2 is new
    probes = json.loads((tmp_path / "probes.json").read_text())["vgae-dr"]
    assert set(probes["scores"]) == {"0.001", "10000", "0.01"}
    assert again == min((1e-3, 1e-2), key=lambda lr: probes["scores"][f"{lr:g}"])
    with pytest.raises(ValueError, match="probed vgae-dr over 2 epochs, not 3"):
        probe_learning_rates(tmp_path, "vgae-dr", [1e-3], **kw | {"epochs": 3})
    with pytest.raises(ValueError, match="family must be one of .* got 'dsm-k2'"):
        probe_learning_rates(tmp_path, "dsm-k2", [1e-3], **kw)            # DSM's variants share DSM's probe
    assert probed_rates(tmp_path / "probes.json") == {"vgae-dr": again}
    # the sweep trains each family at its rate, and needs one for every family it trains
    with pytest.raises(ValueError, match=r"no learning rate for the families \['dsm'\]"):
        run_evaluation(tmp_path / "sweep", epochs=1, models=["dsm-k2", "vgae-dr"], rates={"vgae-dr": 1e-3})
    rows = run_evaluation(tmp_path / "sweep", epochs=1, threads=1, models=["vgae-dr"], config=TINY | {"n_meshes": 20},
                          rates=probed_rates(tmp_path / "probes.json"), progress=False, log=lambda *a: None)
    from dsm_lite.checkpoint import load_model
    assert load_model(tmp_path / "sweep" / "vgae-dr" / "seed0" / "best.pt").config["lr"] == again
    assert {r.model for r in rows} >= {"vgae-dr"}


@pytest.mark.slow
def test_the_k_fraction_sets_the_split(tmp_path):
    from dsm_lite.evaluation import _config
    assert _config("dsm-k2", 3, 20, 1, {"n_vertices": 3500}).k == 70
    assert _config("dsm-k10", 3, 20, 1, {"n_vertices": 600}).k == 60
    assert _config("dsm", 3, 20, 1, {}).k is None


def test_pareto_front_by_hand_and_against_a_loop():
    # (1, 3) and (3, 1) trade off; (2, 2) is between them; (3, 3) is beaten by (2, 2); a tie stays
    P = np.array([[1, 3], [3, 1], [2, 2], [3, 3], [2, 2]])
    assert pareto_front(P).tolist() == [True, True, True, False, True]
    rng = np.random.default_rng(4)
    for _ in range(5):
        Q = rng.integers(0, 6, (30, 2)).astype(float)      # integers: ties on one coordinate are common
        loop = [not any((Q[j] <= Q[i]).all() and (Q[j] < Q[i]).any() for j in range(len(Q))) for i in range(len(Q))]
        assert pareto_front(Q).tolist() == loop
    with pytest.raises(ValueError, match=r"points must be a finite \(N, 2\) array, got shape \(3,\)"):
        pareto_front([1.0, 2.0, 3.0])


def test_plot_tradeoff_rings_the_front(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    s = lambda l1, d: Score(np.array([l1, l1]) * 1e-3, np.array([d, d]) * 1e-2)
    rows = [result_row("a", "test", s(1, 3), 8, epochs=5), result_row("b", "test", s(3, 1), 8, epochs=5),
            result_row("pca", "test", s(4, 4), 8), result_row("a", "train", s(1, 1), 8, epochs=5)]
    ax = plot_tradeoff(rows, "test")
    ringed = [line for line in ax.lines if line.get_marker() == "o" and line.get_markerfacecolor() == "none"]
    assert len(ringed) == 1 and sorted(ringed[0].get_xdata()) == [1.0, 3.0]
    assert [t.get_text() for t in ax.texts] == ["a", "b", "pca"] and ax.get_title() == "test split"
    with pytest.raises(ValueError, match="no rows for split 'val'"):
        plot_tradeoff(rows, "val")


def test_plot_differences_draws_each_paired_difference_with_its_t_interval():
    import matplotlib
    matplotlib.use("Agg")
    from scipy.stats import t as student
    from dsm_lite.evaluation import plot_differences
    groups = np.repeat(np.arange(6), 2)
    base = Score(np.full(12, 1e-3), np.full(12, 1e-2), groups)
    spread = np.array([1, -1, 2, 0, 3, 1, 0, 2, 1, 1, 2, 3], dtype=float)
    worse = Score(base.l1 + (2 + spread) * 1e-4, base.dame + spread * 1e-3, groups)
    axes = plot_differences({"base": base, "worse": worse}, "base")
    # by hand: six people's mean differences, their mean and a t(5) interval, in the paper's units
    for ax, diff, scale in ((axes[0], (2 + spread) * 1e-4, 1e3), (axes[1], spread * 1e-3, 1e2)):
        per_person = diff.reshape(6, 2).mean(axis=1) * scale
        half = student.ppf(0.975, 5) * per_person.std(ddof=1) / np.sqrt(6)
        (points,) = [line for line in ax.lines if line.get_marker() == "o"]
        assert points.get_xdata()[0] == pytest.approx(per_person.mean())
        segments = ax.collections[0].get_segments()
        assert segments[0][:, 0] == pytest.approx([per_person.mean() - half, per_person.mean() + half])
    assert [t.get_text() for t in axes[0].get_yticklabels()] == ["worse"]


def test_read_sweep_pairs_rows_with_their_scores(tmp_path):
    scores = {"test": Score(np.array([1e-3, 3e-3]), np.array([1e-2, 2e-2]), np.array([0, 1]))}
    for name in ("pca-euclidean", "vgae-dr.seed0", "dsm-gamma0.4.seed0"):
        save_scores(tmp_path / f"{name}.scores.npz", scores)
    save_results(tmp_path / "linear", [result_row("pca-euclidean", "test", scores["test"], 8)])
    for name in ("vgae-dr", "dsm-gamma0.4"):
        save_results(tmp_path / name, [result_row(name, "test", scores["test"], 8, epochs=3)])
    rows, back = load_sweep(tmp_path)     # a sweep still running: the networks scored so far, in the sweep's order
    assert [r.model for r in rows] == ["pca-euclidean", "dsm-gamma0.4", "vgae-dr"]
    assert back == {"pca-euclidean": scores, "dsm-gamma0.4": scores, "vgae-dr": scores}
    with pytest.raises(FileNotFoundError, match="no results file"):
        load_sweep(tmp_path / "empty")


def test_results_markdown_and_the_cli_print_the_same_tables(tmp_path, capsys):
    from dsm_lite.cli import main
    from dsm_lite.evaluation import results_markdown
    people = np.repeat(np.arange(3), 2)
    for name, factor in (("pca-euclidean", 1.0), ("dsm", 2.0)):
        scores = {split: Score(np.linspace(1, 2, 6) * 1e-3 * factor, np.linspace(1, 3, 6) * 1e-2, people)
                  for split in ("train", "test")}
        save_scores(tmp_path / (f"{name}.scores.npz" if name.startswith("pca") else f"{name}.seed0.scores.npz"), scores)
        save_results(tmp_path / ("linear" if name.startswith("pca") else name),
                     [result_row(name, split, s, 8, epochs=0 if name.startswith("pca") else 4)
                      for split, s in scores.items()])
    text = results_markdown(tmp_path)
    assert text.index("**train split**") < text.index("**test split**")
    assert "| dsm | 8 | 1 | 4 | 3.000 ± " in text and "| test: model − pca-euclidean |" in text
    assert "| dsm | +1.500 ± " in text and "| pca-euclidean | +" not in text     # the reference is not compared with itself
    assert main(["evaluate", "--tables", "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out == text


def test_the_readme_tables_are_the_results_files():
    """The README's results section is ``dsm-lite evaluate --tables`` of the committed results."""
    from pathlib import Path

    from dsm_lite.evaluation import results_markdown
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    begin, end = "<!-- results: dsm-lite evaluate --tables -->\n", "<!-- end results -->"
    assert begin in readme and end in readme, "README.md lacks the results section's markers"
    assert readme.split(begin, 1)[1].split(end, 1)[0] == results_markdown(root / "results" / "evaluation")


def test_group_means_and_pareto_models():
    s = Score(np.array([1, 3, 5, 7]) * 1e-3, np.ones(4) * 1e-2, groups=np.array([2, 2, 0, 0]))
    np.testing.assert_allclose(s.group_means("l1"), [6e-3, 2e-3])             # in order of the person ids
    np.testing.assert_allclose(Score(s.l1, s.dame).group_means("l1"), [1e-3, 3e-3, 5e-3, 7e-3])
    one = lambda l1, d: Score(np.array([l1]) * 1e-3, np.array([d]) * 1e-2)
    rows = [result_row(m, "test", one(*v), 8) for m, v in (("a", (1, 3)), ("b", (3, 1)), ("c", (4, 4)))]
    assert pareto_models(rows, "test") == ["a", "b"]
    with pytest.raises(ValueError, match="no rows for split 'train'"):
        pareto_models(rows, "train")


def test_results_in_the_paper_s_units_from_an_older_package_are_refused(tmp_path):
    row = {"model": "dsm", "split": "test", "n_meshes": 2, "l1": 1.3, "l1_se": 0.1, "dame": 2.2, "dame_se": 0.2,
           "latent_size": 64}
    (tmp_path / "old.json").write_text(json.dumps([row]))
    with pytest.raises(ValueError, match="old.json holds rows in the paper's units .* model 'dsm'"):
        load_results(tmp_path / "old")
    (tmp_path / "new.json").write_text(json.dumps([dict(row, units="raw")]))
    assert load_results(tmp_path / "new")[0].l1 == 1.3


def _people_scores(rng, shift, people=12, per=3):
    groups = np.repeat(np.arange(people), per)
    l1 = 1e-3 + 1e-4 * rng.standard_normal(people * per) + shift
    return Score(l1, 0.02 + 1e-3 * rng.standard_normal(people * per), groups)


def test_a_paired_test_runs_over_the_people_as_scipy_s_on_their_means():
    from scipy.stats import ttest_rel
    from dsm_lite.evaluation import paired_test
    rng = np.random.default_rng(3)
    a, b = _people_scores(rng, 5e-5), _people_scores(rng, 0.0)
    test = paired_test(a, b, "l1")
    oracle = ttest_rel(a.group_means("l1"), b.group_means("l1"))
    assert test.dof == 11 and test.t == pytest.approx(oracle.statistic, rel=1e-10)
    assert test.p == pytest.approx(oracle.pvalue, rel=1e-10)
    assert test.difference == pytest.approx(np.mean(a.l1 - b.l1), rel=1e-12)
    with pytest.raises(ValueError, match="at least two people"):
        paired_test(Score(a.l1[:3], a.dame[:3], a.groups[:3]), Score(b.l1[:3], b.dame[:3], b.groups[:3]), "l1")


def test_holm_rejects_in_order_while_each_p_value_clears_its_threshold():
    from dsm_lite.evaluation import holm
    # thresholds 0.05/4, 0.05/3, 0.05/2, 0.05: 0.005 and 0.01 clear theirs, 0.03 > 0.025 stops the rest
    assert holm([0.01, 0.04, 0.03, 0.005]).tolist() == [True, False, False, True]
    assert holm([0.01, 0.02, 0.03, 0.04]).tolist() == [True, False, False, False]   # 0.02 > 0.05/3
    assert holm([0.04, 0.015, 0.02, 0.01]).tolist() == [True, True, True, True]
    assert holm([0.2, 0.001]).tolist() == [False, True] and holm([]).tolist() == []
    rng = np.random.default_rng(0)
    for _ in range(50):                 # between Bonferroni's rejections and the uncorrected ones
        p = rng.uniform(0, 0.1, size=6)
        r = holm(p)
        assert (r >= (p <= 0.05 / 6)).all() and (r <= (p <= 0.05)).all()
    with pytest.raises(ValueError, match="probabilities"):
        holm([0.5, 1.5])


def test_the_comparison_table_s_verdicts_are_holm_corrected_t_tests():
    from dsm_lite.evaluation import paired_test
    rng = np.random.default_rng(1)
    ref = _people_scores(rng, 0.0)
    scores = {"ref": {"test": ref}, "clear": {"test": Score(ref.l1 - 2e-4, ref.dame + 1e-3 * rng.standard_normal(36), ref.groups)},
              "close": {"test": Score(ref.l1 + 1e-6 * rng.standard_normal(36), ref.dame, ref.groups)}}
    text = comparison_table(scores, "ref", "test")
    clear = text.splitlines()[2]
    assert clear.startswith("| clear | -0.200 ± 0.000 | better |")
    assert "| close |" in text and text.count("within noise") == 3
    assert "paired t-tests over 12 people (11 degrees of freedom), Holm-corrected over the table's 4 comparisons at 5%" in text
    # a p-value below 5 % but above 5 %/4 is a verdict only without the correction
    p = paired_test(scores["close"]["test"], ref, "l1").p
    assert p > 0.05 / 4


@pytest.mark.slow
def test_the_people_curve_measures_the_high_band_beside_pca(tmp_path):
    from dsm_lite.checkpoint import load_model
    from dsm_lite.config import TrainConfig
    from dsm_lite.evaluation import people_curve
    from dsm_lite.train import prepare_data, validation_loss
    tiny = {k: v for k, v in TINY.items() if k not in ("n_expressions", "split")}
    points = people_curve(tmp_path, (20,), epochs=1, threads=1, config=tiny, log=lambda *a: None)
    (p,) = points
    assert p["n_meshes"] == 20 and p["train_people"] == 17 and p["epochs"] == 1
    assert json.loads((tmp_path / "people.json").read_text()) == points
    model = load_model(tmp_path / "dsm-20" / "best.pt")
    cfg = TrainConfig(**{**tiny, "n_meshes": 20, "n_expressions": 1, "epochs": 1})
    data = prepare_data(cfg, model.pipeline)
    # the codes' means decoded, as the trainer's validation pass (eval mode) measures the high band
    assert p["high_l1"]["test"] == pytest.approx(validation_loss(model.net, data.features["test"], "cpu")["l1_high"], rel=1e-5)
    # PCA with 16 components spans the 17 training people exactly: no in-sample error, some held out
    assert p["pca_components"] == 16 and p["pca_high_l1"]["train"] < 1e-6 < p["pca_high_l1"]["test"]
    assert set(p["test"]) == {"model", "mean", "pca"}
    assert people_curve(tmp_path, (20,), epochs=1, config=tiny, log=lambda *a: 1 / 0) == points   # nothing trained again


def test_an_ablation_table_compares_each_model_with_its_own_reference():
    rng = np.random.default_rng(2)
    base = _people_scores(rng, 0.0)
    scores = {name: {"test": Score(base.l1 + shift, base.dame + shift, base.groups)}
              for name, shift in (("a", 0.0), ("a-off", 5e-4), ("b", 1e-3), ("b-off", 1e-3 + 5e-4))}
    text = comparison_table(scores, {"a-off": "a", "b-off": "b"}, "test")
    assert text.splitlines()[0].startswith("| test: model − its reference |")
    assert "| a-off − a | +0.500 ± 0.000 | worse |" in text and "| b-off − b | +0.500 ± 0.000 | worse |" in text
    assert "Holm-corrected over the table's 4 comparisons" in text
    with pytest.raises(ValueError, match="no scores of 'c'"):
        comparison_table(scores, {"a-off": "c"}, "test")


def test_the_cli_prints_every_protocol_s_tables(tmp_path, capsys, monkeypatch):
    import shutil

    from dsm_lite.cli import main
    from dsm_lite.evaluation import PROTOCOL_TITLES, RESULTS_FOLDERS, results_markdown
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        main(["evaluate", "--tables"])
    assert "no results in results/comparison/expressions" in capsys.readouterr().err
    people = np.repeat(np.arange(3), 2)
    for protocol, folder in RESULTS_FOLDERS.items():
        out = tmp_path / folder
        for name, factor in (("pca-euclidean", 1.0), ("dsm", 2.0 if protocol == "neutral" else 3.0)):
            scores = {"test": Score(np.linspace(1, 2, 6) * 1e-3 * factor, np.linspace(1, 3, 6) * 1e-2, people)}
            linear = name.startswith("pca")
            save_scores(out / (f"{name}.scores.npz" if linear else f"{name}.seed0.scores.npz"), scores)
            save_results(out / ("linear" if linear else name), [result_row(name, "test", scores["test"], 8, epochs=0 if linear else 4)])
    assert main(["evaluate", "--tables"]) == 0
    text = capsys.readouterr().out
    first, second = (f"#### {PROTOCOL_TITLES[p]}\n\n" + results_markdown(RESULTS_FOLDERS[p]) for p in ("expressions", "neutral"))
    assert text == first + "\n" + second
    shutil.rmtree(tmp_path / RESULTS_FOLDERS["neutral"])                  # only the protocols that have results
    assert main(["evaluate", "--tables"]) == 0 and capsys.readouterr().out == first


@pytest.mark.slow
def test_a_sweep_run_that_diverges_trains_again_at_half_the_rate_and_says_so(tmp_path, monkeypatch):
    import dataclasses

    import dsm_lite.train as train_module
    real, tried = train_module.train, []

    def train(cfg, run, **kw):                  # above 1e-2 the network trains an epoch, then diverges
        tried.append(cfg.lr)
        if cfg.lr > 1e-2:
            real(dataclasses.replace(cfg, epochs=1), run, **kw)
            raise FloatingPointError(f"the epoch's mean loss became nan at epoch 1 (lr {cfg.lr:g})")
        return real(cfg, run, **kw)

    monkeypatch.setattr(train_module, "train", train)
    kw = dict(epochs=2, threads=1, models=["vgae-dr"], config=TINY | {"n_meshes": 20}, progress=False,
              log=lambda *a: None)
    rows = evaluation.run_evaluation(tmp_path, rates={"vgae-dr": 4e-2}, **kw)
    mine = [r for r in rows if r.model == "vgae-dr"]
    assert tried == [4e-2, 2e-2, 1e-2] and {(r.lr, r.diverged) for r in mine} == {(1e-2, "0.04,0.02")}
    # the folder everything else reads holds the run that trained; each diverged attempt is kept aside
    from dsm_lite.checkpoint import load_model
    assert load_model(tmp_path / "vgae-dr" / "seed0" / "best.pt").config["lr"] == 1e-2
    for lr in ("0.04", "0.02"):
        aside = tmp_path / "vgae-dr" / f"seed0.diverged-lr{lr}"
        assert (aside / "diverged.txt").read_text().startswith(f"lr {lr}: the epoch's mean loss became nan")
        assert load_model(aside / "best.pt").config["lr"] == float(lr)         # its epoch before diverging
    # resumed after losing its results, the sweep goes straight to the rate that trained
    for stale in tmp_path.glob("vgae-dr.*"):
        stale.unlink()
    tried.clear()
    again = evaluation.run_evaluation(tmp_path, rates={"vgae-dr": 4e-2}, **kw)
    assert tried == [1e-2] and {r.diverged for r in again if r.model == "vgae-dr"} == {"0.04,0.02"}
    # a network that diverges at every rate it may try stops the sweep, naming them
    with pytest.raises(FloatingPointError, match=r"diverged at every rate tried \(0.32, 0.16, 0.08;"):
        evaluation.run_evaluation(tmp_path / "worse", rates={"vgae-dr": 0.32}, **kw)


def test_probed_rates_refuse_a_family_whose_every_rate_diverged(tmp_path):
    from dsm_lite.evaluation import probed_rates
    path = tmp_path / "probes.json"
    path.write_text(json.dumps({"dsm": {"epochs": 6, "scores": {"0.001": 0.5, "0.002": float("inf")}, "seconds": {}},
                                "vgae-dr": {"epochs": 6, "scores": {"0.001": float("inf"), "0.0005": float("inf")},
                                            "seconds": {}}}))
    with pytest.raises(FloatingPointError, match=r"every rate probed for vgae-dr diverged \(0.0005, 0.001\)"):
        probed_rates(path)
