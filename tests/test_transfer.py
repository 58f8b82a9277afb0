"""Deformation transfer: hand cases, similarities, an independent per-face deformation transfer, the
band split's bookkeeping, code arithmetic, and the ground truth the generator gives."""

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial.transform import Rotation

from conftest import grid_patch, train_tiny
from dsm_lite.datasets import sample_expressions, sample_identities, synthetic_faces
from dsm_lite.evaluation import BandPCA, score
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import align
from dsm_lite.pretrained import UNSEEN_SEED
from dsm_lite.train import prepare_data
from dsm_lite.transfer import (METHODS, OLD, YOUNG, ageing_triples, band_transfer, code_transfer, expression_triples,
                               gradient_transfer, linear_codec, offset_transfer, transfer_all, transfer_scores)


def bumpy(seed, n_side=14):
    """A grid patch with its own smooth relief: one connectivity, a different shape per seed."""
    V, F = grid_patch(n_side=n_side, seed=0)
    rng = np.random.default_rng(seed)
    a, f, p = rng.uniform(0.03, 0.08), rng.uniform(1.5, 3.0, 2), rng.uniform(0, 6, 2)
    V = V.copy()
    V[:, 2] += a * np.sin(f[0] * V[:, 0] + p[0]) * np.cos(f[1] * V[:, 1] + p[1])
    return V, F


def bend(V, amount=0.6):
    """A smooth bend: each point turned about the y axis by an angle growing with x."""
    out = np.empty_like(V)
    for i, (x, y, z) in enumerate(V):
        out[i] = Rotation.from_rotvec([0.0, amount * x, 0.0]).apply([x, y, z])
    return out


def test_offset_transfer_by_hand():
    S0 = np.zeros((2, 3))
    S1 = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    T0 = np.array([[5.0, 5, 5], [-1.0, 0, 1]])
    np.testing.assert_array_equal(offset_transfer(S0, S1, T0), [[6, 5, 5], [-1, 2, 1]])
    np.testing.assert_array_equal(offset_transfer(S0[None], S1[None], T0[None]), [[[6, 5, 5], [-1, 2, 1]]])


def test_transfers_name_mismatched_shapes():
    with pytest.raises(ValueError, match=r"one shape, got \(4, 3\), \(4, 3\), \(5, 3\)"):
        offset_transfer(np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="source_changed"):
        offset_transfer(np.zeros((4, 3)), np.full((4, 3), np.nan), np.zeros((4, 3)))


def test_gradient_transfer_carries_a_similarity_to_the_target():
    (S0, F), (T0, _) = bumpy(1), bumpy(2)
    Q = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    s, t = 1.15, np.array([0.4, -0.1, 0.25])
    S1 = s * (S0 - S0.mean(0)) @ Q.T + S0.mean(0) + t
    expected = s * (T0 - T0.mean(0)) @ Q.T + T0.mean(0) + t      # the same turn and scale, about the target's centroid
    out = gradient_transfer(S0, S1, T0, F)
    np.testing.assert_allclose(out, expected, atol=1e-9)
    # the offsets add the source's turned shape instead: the targets' difference of shape, unturned
    assert np.abs(offset_transfer(S0, S1, T0) - expected).max() > 0.02


def test_gradient_transfer_keeps_an_unchanged_target_and_reproduces_its_own_source():
    (S0, F), (T0, _) = bumpy(1), bumpy(2)
    np.testing.assert_allclose(gradient_transfer(S0, S0, T0, F), T0, atol=1e-9)
    S1 = bend(S0)
    # target = source: the DR round trip of S1 (the refined decode leaves a small fraction of the change)
    error = np.abs(gradient_transfer(S0, S1, S0, F) - S1).max()
    assert error < 0.02 * np.abs(S1 - S0).max()


def per_face_transfer(S0, S1, T0, F):
    """Deformation transfer by hand, per triangle (Sumner and Popović, edge form): each face's
    gradient Q_f maps the source's edges (with a fourth, normal vertex) from S0 to S1; the target's
    vertices minimise sum_f sum_(a,b) |(x_b - x_a) - Q_f (t_b - t_a)|^2 over the face's edges, with
    the centroid moved as the source's moved."""
    def frames(V):
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        n = np.cross(e1, e2)
        n /= np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
        return np.stack([e1, e2, n], axis=2)                      # columns (m, 3, 3)
    Q = frames(S1) @ np.linalg.inv(frames(S0))
    rows, cols, vals, rhs = [], [], [], []
    for f, tri in enumerate(F):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            r = len(rhs)
            rows += [r, r]; cols += [tri[b], tri[a]]; vals += [1.0, -1.0]
            rhs.append(Q[f] @ (T0[tri[b]] - T0[tri[a]]))
    A = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(len(rhs), len(T0)))
    rhs = np.array(rhs)
    x = np.column_stack([scipy.sparse.linalg.lsqr(A, rhs[:, c], atol=1e-14, btol=1e-14)[0] for c in range(3)])
    return x - x.mean(0) + T0.mean(0) + S1.mean(0) - S0.mean(0)


def test_gradient_transfer_agrees_with_a_per_face_deformation_transfer():
    (S0, F), (T0, _) = bumpy(1), bumpy(2)
    S1 = bend(S0)
    ours, by_hand = gradient_transfer(S0, S1, T0, F), per_face_transfer(S0, S1, T0, F)
    change = np.linalg.norm(by_hand - T0, axis=1).mean()
    assert change > 0.1                                           # a real deformation
    assert np.linalg.norm(ours - by_hand, axis=1).mean() < 0.05 * change
    # and both differ from adding offsets by more than they differ from each other
    assert np.linalg.norm(offset_transfer(S0, S1, T0) - by_hand, axis=1).mean() > 3 * np.linalg.norm(ours - by_hand, axis=1).mean()


@pytest.fixture(scope="module")
def pipe():
    ds = synthetic_faces(n_meshes=24, n_vertices=600, seed=0, n_expressions=2)
    P, _ = align(ds.vertices)
    return BandPipeline.fit(P[:20], ds.faces, refine=0), P, ds.faces


def test_band_transfer_moves_the_low_band_by_the_sources_low_change(pipe):
    pipeline, P, _ = pipe
    S0, T0, other = P[20], P[21], P[22]
    d = pipeline.basis.project(other - S0)                        # a change with nothing in the high band
    S1 = S0 + d
    for bands in (("low", "high"), ("low",)):
        out = band_transfer(pipeline, S0, S1, T0, bands=bands)
        np.testing.assert_allclose(pipeline.low_band(out), pipeline.low_band(T0) + d, atol=1e-9)
    # the high band alone carries none of it
    out = band_transfer(pipeline, S0, S1, T0, bands=("high",))
    np.testing.assert_allclose(pipeline.low_band(out), pipeline.low_band(T0), atol=1e-9)


def test_band_transfer_carries_a_high_band_change_in_the_high_band(pipe):
    pipeline, P, _ = pipe
    S0, T0 = P[20], P[21]
    detail = P[23] - pipeline.basis.project(P[23] - pipeline.mean) - pipeline.mean   # another face's high band
    S1 = S0 + detail
    kept = band_transfer(pipeline, S0, S0, T0)
    moved = band_transfer(pipeline, S0, S1, T0)
    change = pipeline.high_band(moved) - pipeline.high_band(kept)
    # along the source's own high-band change, most of its size, and none of it in the low band
    along = pipeline.basis.inner(change, detail) / pipeline.basis.inner(detail, detail)
    assert 0.6 < along < 1.4, along
    np.testing.assert_allclose(pipeline.low_band(moved), pipeline.low_band(kept), atol=1e-9)
    np.testing.assert_allclose(band_transfer(pipeline, S0, S1, T0, bands=("high",)), moved, atol=1e-12)


def test_band_transfer_of_the_low_band_ignores_the_sources_detail(pipe):
    pipeline, P, _ = pipe
    S0, T0 = P[20], P[21]
    wrinkled = S0 + (P[23] - pipeline.basis.project(P[23]))       # S0 with another face's high band added
    a = band_transfer(pipeline, S0, S0, T0, bands=("low",))
    b = band_transfer(pipeline, S0, wrinkled, T0, bands=("low",))
    np.testing.assert_allclose(a, b, atol=1e-12)
    # with nothing to transfer, the target comes back through the pipeline's round trip
    np.testing.assert_allclose(band_transfer(pipeline, S0, S0, T0), pipeline.decode(*pipeline.encode(T0[None]))[0],
                               atol=1e-12)
    with pytest.raises(ValueError, match="bands must be"):
        band_transfer(pipeline, S0, S0, T0, bands="low")


class SplitCodec:
    """A codec by hand: the code of a mesh is the mesh itself (low) and zeros (high); decoding adds them."""

    def encode(self, P):
        return P.copy(), np.zeros_like(P)

    def decode(self, z_low, z_high, refine=None):
        return z_low + z_high


def test_code_transfer_is_arithmetic_on_codes(pipe):
    _, P, _ = pipe
    np.testing.assert_allclose(code_transfer(SplitCodec(), P[:3], P[3:6], P[6:9]), offset_transfer(P[:3], P[3:6], P[6:9]),
                               atol=1e-15)


def test_code_transfer_with_pca_projects_the_band_transfer(pipe):
    pipeline, P, _ = pipe
    linear = BandPCA(pipeline, 8).fit(P[:20])
    S0, S1, T0 = P[20:21], P[21:22], P[22:23]
    (l0, h0), (l1, h1), (lt, ht) = (pipeline.encode(X) for X in (S0, S1, T0))
    flat = lambda X: X.reshape(1, -1)
    low = linear.low_.inverse_transform(linear.low_.transform(flat(lt + l1 - l0))).reshape(lt.shape)
    high = linear.high_.inverse_transform(linear.high_.transform(flat(ht + h1 - h0))).reshape(ht.shape)
    np.testing.assert_allclose(code_transfer(linear, S0, S1, T0), pipeline.decode(low, high), atol=1e-10)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("run"))


def test_code_transfer_with_a_network_reconstructs_when_nothing_changes(model):
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation, features=False).meshes["test"]
    np.testing.assert_allclose(code_transfer(m, P[0], P[0], P[1]), m.reconstruct(P[1:2])[0], atol=1e-6)
    np.testing.assert_allclose(code_transfer(m, P[0], P[1], P[0]), m.reconstruct(P[1:2])[0], atol=1e-6)


def test_expression_triples_are_the_generators_faces(model):
    m, _ = model
    triples = expression_triples(m, n_triples=6, n_people=4)
    assert len(triples) == 6 and (triples.source != triples.target).all()
    np.testing.assert_array_equal(triples.target, [0, 1, 2, 3, 0, 1])
    gen = synthetic_faces(n_meshes=1, n_vertices=600).model
    people = sample_identities(4, UNSEEN_SEED)
    drawn = sample_expressions(12, 2, UNSEEN_SEED)
    for i in range(6):
        expression = {name: v[2 * i + 1] for name, v in drawn.items()}
        assert any(value > 0 for value in expression.values())
        face = lambda who, expr: m.align(gen.generate({name: v[who] for name, v in people.items()} | expr))
        neutral = {name: 0.0 for name in expression}
        s, t = triples.source[i], triples.target[i]
        np.testing.assert_allclose(triples.truth[i], face(t, expression), atol=1e-12)
        np.testing.assert_allclose(triples.source_changed[i], face(s, expression), atol=1e-12)
        np.testing.assert_allclose(triples.source_neutral[i], face(s, neutral), atol=1e-12)
        np.testing.assert_allclose(triples.target_neutral[i], face(t, neutral), atol=1e-12)
    with pytest.raises(ValueError, match="n_people"):
        expression_triples(m, n_people=1)


def test_ageing_triples_age_the_target_to_the_sources_later_age(model):
    m, _ = model
    triples = ageing_triples(m, n_triples=5, n_people=3)
    before, after = triples.change["age_before"], triples.change["age_after"]
    assert ((YOUNG[0] <= before) & (before <= YOUNG[1]) & (OLD[0] <= after) & (after <= OLD[1])).all()
    gen = synthetic_faces(n_meshes=1, n_vertices=600).model
    people = sample_identities(3, UNSEEN_SEED)
    for i in range(5):
        face = lambda who, age: m.align(gen.generate({name: v[who] for name, v in people.items()} | {"age": age}))
        np.testing.assert_allclose(triples.truth[i], face(triples.target[i], after[i]), atol=1e-12)
        np.testing.assert_allclose(triples.source_neutral[i], face(triples.source[i], before[i]), atol=1e-12)
    # getting older is a real change, and mostly the offsets carry it
    scores = transfer_scores(triples, transfer_all(triples, m, methods=("none", "offsets")))
    assert scores["offsets"].mean("l1") < scores["none"].mean("l1")


def test_transfer_all_runs_every_method_and_scores_by_target_person(model):
    m, cfg = model
    triples = expression_triples(m, n_triples=4, n_people=2)
    train = prepare_data(cfg, m.pipeline, m.representation, features=False).meshes["train"]
    results = transfer_all(triples, m, linear_codec(m, train))
    assert list(results) == list(METHODS)
    np.testing.assert_array_equal(results["none"], triples.target_neutral)
    scores = transfer_scores(triples, results)
    for name, s in scores.items():
        np.testing.assert_array_equal(s.groups, triples.target)
        np.testing.assert_allclose(s.l1, np.abs(results[name] - triples.truth).mean(axis=(1, 2)), rtol=1e-12)
    assert scores["none"].n_groups == 2
    with pytest.raises(ValueError, match="unknown transfer methods \\['warp'\\]"):
        transfer_all(triples, m, methods=("offsets", "warp"))
    with pytest.raises(ValueError, match="'pca-codes' needs the linear reference"):
        transfer_all(triples, m, methods=("offsets", "pca-codes"))
    assert list(transfer_all(triples, m)) == [name for name in METHODS if name != "pca-codes"]


def test_transfer_choice_follows_its_menus(model):
    from dsm_lite.transfer import TransferChoice, expression_name
    m, _ = model
    choice = TransferChoice(m, n_people=3, n_expressions=2)
    assert choice.people_names == ["person 1", "person 2", "person 3"] and len(choice.expression_names) == 2
    assert (choice.source, choice.target, choice.expression) == (0, 1, 0)
    # the first expression and people are those of expression_triples' draws
    triples = expression_triples(m, n_triples=1, n_people=3)
    for name, v in triples.change.items():
        assert v[0] == choice.problem.change[name][0]
    choice.select(target=2, expression=1)
    assert (choice.source, choice.target, choice.expression) == (0, 2, 1)
    np.testing.assert_allclose(choice.results["offsets"], offset_transfer(*choice.inputs()[:3]), atol=1e-12)
    errors = choice.errors()
    np.testing.assert_allclose(errors[0], np.linalg.norm(choice.results["offsets"] - choice.inputs()[3], axis=1)
                               / m.alignment.scale, atol=1e-12)
    assert list(choice.scores()) == ["offsets", "gradients", "bands", "codes"]
    with pytest.raises(ValueError, match=r"target must be an integer in \[0, 2\], got 3"):
        choice.select(target=3)
    with pytest.raises(ValueError, match="source and target must be two people, got person 3 for both"):
        choice.select(source=2, expression=0)
    assert (choice.source, choice.target, choice.expression) == (0, 2, 1), "a refused choice changes nothing"
    with pytest.raises(ValueError, match="needs the linear reference"):
        TransferChoice(m, methods=("pca-codes",))
    assert expression_name({"smile": np.array([0.5]), "jaw_open": np.array([0.8]), "frown": np.array([0.0])}, 0) \
        == "jaw open 0.80 + smile 0.50"


def test_the_readme_transfer_tables_are_notebook_09s():
    """The README's two tables are the ones notebook 09 printed when it was last executed."""
    import json
    from pathlib import Path
    root = Path(__file__).parent.parent
    nb = json.loads((root / "notebooks" / "09_deformation_transfer.ipynb").read_text())
    printed = ["".join(o["text"]) for c in nb["cells"] if c["cell_type"] == "code"
               and "comparison_table" in "".join(c["source"]) for o in c["outputs"] if o.get("output_type") == "stream"]
    tables = ["\n".join(line for line in text.splitlines() if line.startswith("|")) for text in printed]
    assert len(tables) == 2 and all(t.startswith(("| expression", "| ageing")) for t in tables)
    readme = (root / "README.md").read_text()
    for table in tables:
        assert table in readme, f"README.md lacks notebook 09's table:\n{table}"
