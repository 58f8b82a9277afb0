"""encode and decode: single and batched, aligned and raw meshes; the band edits and the editor."""

import numpy as np
import pytest
from conftest import train_tiny

from dsm_lite.datasets import synthetic_faces
from dsm_lite.editing import decode, encode
from dsm_lite.train import prepare_data


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("run"))


@pytest.mark.slow
def test_encode_decode_single_and_batched_meshes(model):
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation).meshes["test"]
    z_low, z_high = encode(m, P)
    assert z_low.shape == z_high.shape == (len(P), 8, 4)
    single = encode(m, P[0])
    np.testing.assert_allclose(single[0], z_low[0], atol=1e-6)
    Q = decode(m, z_low, z_high)
    assert Q.shape == P.shape
    np.testing.assert_allclose(decode(m, *single), Q[0], atol=1e-5)


@pytest.mark.slow
def test_raw_meshes_are_aligned_with_the_model_s_own_alignment(model):
    m, cfg = model
    raw = synthetic_faces(n_meshes=3, n_expressions=1, n_vertices=600, seed=4).vertices
    z_raw = encode(m, raw, aligned=False)
    z_aligned = encode(m, m.align(raw))
    np.testing.assert_allclose(z_raw[0], z_aligned[0])
    assert abs(np.abs(m.align(raw)).max() - 1.0) < 0.3          # the model's frame: a cube of side ~2


@pytest.mark.slow
def test_reconstruction_frame_shows_face_reconstruction_and_its_damage(model):
    from dsm_lite.editing import reconstruction_frame
    from dsm_lite.metrics import dame_vertex_map
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation).meshes["test"]
    meshes, scalars = reconstruction_frame(m, P, 1.2)            # a slider value: rounds to 1
    np.testing.assert_array_equal(meshes[0], P[1])
    np.testing.assert_allclose(meshes[1], m.reconstruct(P[1:2])[0])
    np.testing.assert_array_equal(meshes[2], meshes[1])
    assert not scalars[:2].any()
    np.testing.assert_allclose(scalars[2], dame_vertex_map(P[1], meshes[1], m.faces) * 1e2)
    assert scalars[2].max() > 0
    with pytest.raises(ValueError, match=r"index must be in \[0, 3\], got 7"):
        reconstruction_frame(m, P, 7)


# --------------------------------------------------------------------------------------------
# band edits and interpolation


@pytest.fixture(scope="module")
def test_meshes(model):
    m, cfg = model
    data = prepare_data(cfg, m.pipeline, m.representation, features=False)
    return data.meshes["train"], data.meshes["test"]


@pytest.mark.slow
def test_band_directions_are_orthonormal_and_ordered_by_variance(model, test_meshes):
    from dsm_lite.editing import band_directions
    m, _ = model
    train_meshes, _ = test_meshes
    for band, k in (("low", 0), ("high", 1)):
        d = band_directions(m, train_meshes, band)
        codes = encode(m, train_meshes)[k].reshape(len(train_meshes), -1)
        flat = d.directions.reshape(len(d), -1)
        assert len(d) == min(len(codes) - 1, codes.shape[1])
        np.testing.assert_allclose(flat @ flat.T, np.eye(len(d)), atol=1e-10)
        np.testing.assert_allclose(d.mean.ravel(), codes.mean(axis=0))
        assert np.all(np.diff(d.std) <= 1e-12) and d.std[0] > 0
        # the std along each direction, by a plain loop
        for i in range(len(d)):
            np.testing.assert_allclose(d.std[i], np.std((codes - codes.mean(0)) @ flat[i], ddof=1), rtol=1e-10)
        assert np.linalg.norm(d.step(0, 2.0)) == pytest.approx(2.0 * d.std[0])
    assert len(band_directions(m, train_meshes, "high", n_directions=3)) == 3


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::dsm_lite.editing.CodeRangeWarning")   # unit edits of a tiny model's codes
def test_a_band_edit_moves_only_that_band_s_code(model, test_meshes):
    from dsm_lite.editing import edit_band, latent_unit
    m, _ = model
    z_low, z_high = encode(m, test_meshes[1][:2])
    unit = latent_unit(z_low, 3, 1)
    assert unit.shape == z_low.shape[1:] and unit.sum() == 1 and unit[3, 1] == 1
    low2, high2 = edit_band(z_low, z_high, "low", 0.5 * unit)
    np.testing.assert_array_equal(high2, z_high)
    np.testing.assert_allclose(low2 - z_low, np.broadcast_to(0.5 * unit, z_low.shape))
    low3, high3 = edit_band(z_low, z_high, "high", np.zeros_like(unit))
    np.testing.assert_array_equal(low3, z_low)
    np.testing.assert_array_equal(decode(m, low3, high3), decode(m, z_low, z_high))
    assert not np.allclose(decode(m, low2, high2), decode(m, z_low, z_high))


@pytest.mark.slow
def test_interpolation_grid_corners_are_the_two_faces_and_mixed_corners_swap_bands(model, test_meshes):
    from dsm_lite.editing import interpolate_codes, interpolation_grid, vertex_interpolation
    m, _ = model
    P1, P2 = test_meshes[1][0], test_meshes[1][1]
    c1, c2 = encode(m, P1), encode(m, P2)
    mid = interpolate_codes(c1, c2, 0.25, 0.75)
    np.testing.assert_allclose(mid[0], 0.25 * c1[0] + 0.75 * c2[0])       # beta weighs the low band
    np.testing.assert_allclose(mid[1], 0.75 * c1[1] + 0.25 * c2[1])       # alpha the high band
    grid = interpolation_grid(m, P1, P2, alphas=[0.0, 1.0], betas=[0.0, 0.5, 1.0])
    assert grid.shape == (3, 2) + P1.shape
    np.testing.assert_allclose(grid[0, 0], decode(m, *c1), atol=1e-10)
    np.testing.assert_allclose(grid[2, 1], decode(m, *c2), atol=1e-10)
    np.testing.assert_allclose(grid[0, 1], decode(m, c1[0], c2[1]), atol=1e-10)   # shape of 1, detail of 2
    np.testing.assert_allclose(grid[2, 0], decode(m, c2[0], c1[1]), atol=1e-10)
    lerp = vertex_interpolation(P1, P2, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(lerp[0], P1)
    np.testing.assert_allclose(lerp[1], 0.5 * (P1 + P2))
    np.testing.assert_array_equal(vertex_interpolation(P1, P2, 1.0), P2)


@pytest.mark.slow
def test_editing_refuses_bad_input_by_name(model, test_meshes):
    from dsm_lite.editing import band_directions, edit_band, interpolate_codes, interpolation_grid, latent_unit, vertex_interpolation
    m, _ = model
    train_meshes, test = test_meshes
    z_low, z_high = encode(m, test[:2])
    with pytest.raises(ValueError, match="band must be one of"):
        edit_band(z_low, z_high, "middle", np.zeros(z_low.shape[1:]))
    with pytest.raises(ValueError, match=r"delta must have one code's shape \(8, 4\), got \(4, 8\)"):
        edit_band(z_low, z_high, "low", np.zeros((4, 8)))
    with pytest.raises(ValueError, match="delta must be finite"):
        edit_band(z_low, z_high, "low", np.full(z_low.shape[1:], np.nan))
    with pytest.raises(ValueError, match="vertex"):
        latent_unit(z_low, 8, 0)
    with pytest.raises(ValueError, match="n_directions"):
        band_directions(m, train_meshes, "low", n_directions=0)
    with pytest.raises(ValueError, match="at least 2 meshes"):
        band_directions(m, train_meshes[:1], "low")
    with pytest.raises(ValueError, match="alpha and beta must be finite"):
        interpolate_codes((z_low[0], z_high[0]), (z_low[1], z_high[1]), np.nan, 0.0)
    with pytest.raises(ValueError, match="single meshes"):
        interpolation_grid(m, test[:2], test[2], [0.0], [0.0])
    with pytest.raises(ValueError, match="same shape"):
        vertex_interpolation(test[0], test[0][:10], 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("gamma", [0.0, 1.0])
@pytest.mark.filterwarnings("ignore::dsm_lite.editing.CodeRangeWarning")     # a one-epoch model's codes vary little
def test_band_leakage_is_zero_without_conditioning_and_not_with_it(tmp_path, gamma):
    from dsm_lite.editing import band_leakage, latent_unit
    m, cfg = train_tiny(tmp_path / "run", gamma=gamma)
    P = prepare_data(cfg, m.pipeline, m.representation, features=False).meshes["test"]
    z_low, z_high = encode(m, P)
    for band in ("low", "high"):
        ratio = band_leakage(m, z_low, z_high, band, 2.0 * latent_unit(z_low, 1, 2))
        assert ratio.shape == (len(P),)
        if gamma == 0:
            assert ratio.max() < 1e-9          # the other decoder never reads the edited code
        else:
            assert ratio.min() > 1e-4          # it does, and the other band moves
    deltas = np.stack([2.0 * latent_unit(z_low, 1, 2), -1.5 * latent_unit(z_low, 3, 0)])
    stacked = band_leakage(m, z_low, z_high, "high", deltas)        # two edits in one batch
    assert stacked.shape == (2, len(P))
    for delta, row in zip(deltas, stacked):
        np.testing.assert_allclose(row, band_leakage(m, z_low, z_high, "high", delta), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="does not move"):
        band_leakage(m, z_low, z_high, "low", np.zeros(z_low.shape[1:]))


# --------------------------------------------------------------------------------------------
# the face editor's state


@pytest.fixture(scope="module")
def partial_model(tmp_path_factory):
    """A second tiny DSM model on the same data, trained with partial conditioning (gamma 0.4)."""
    return train_tiny(tmp_path_factory.mktemp("gamma0.4"), gamma=0.4)[0]


@pytest.fixture
def editor(model, partial_model, test_meshes):
    from dsm_lite.editing import FaceEditor
    train_meshes, test = test_meshes
    return FaceEditor({"full": model[0], "partial": partial_model}, test, train_meshes, n_directions=3)


def by_hand(m, face, train_meshes, low=(0, 0, 0), high=(0, 0, 0)):
    """The edited face computed from the library's parts: directions, steps, edit_band, decode."""
    from dsm_lite.editing import band_directions, edit_band
    z = encode(m, face)
    for band, amounts in (("low", low), ("high", high)):
        d = band_directions(m, train_meshes, band, 3)
        z = edit_band(*z, band, sum(d.step(i, a) for i, a in enumerate(amounts)))
    return decode(m, *z)


@pytest.mark.slow
def test_face_editor_with_zero_amounts_shows_the_reconstruction(model, editor, test_meshes):
    m, _ = model
    _, test = test_meshes
    assert editor.model_names == ("full", "partial") and editor.model_name == "full" and editor.model is m
    assert editor.face_index == 0 and editor.face_names == ["face 0", "face 1", "face 2", "face 3"]
    np.testing.assert_array_equal(editor.low, np.zeros(3))
    np.testing.assert_array_equal(editor.high, np.zeros(3))
    np.testing.assert_array_equal(editor.start(), test[0])
    np.testing.assert_allclose(editor.positions(), m.reconstruct(test[:1])[0], atol=1e-10)
    np.testing.assert_array_equal(editor.reconstruction(), editor.positions())
    assert editor.change().shape == (len(test[0]),) and not editor.change().any()


@pytest.mark.slow
def test_face_editor_moves_each_band_by_its_direction_steps(model, editor, test_meshes):
    from dsm_lite.editing import band_directions
    m, _ = model
    train_meshes, test = test_meshes
    editor.set_amounts(low=[0.0, 1.5, 0.0])
    expected = by_hand(m, test[0], train_meshes, low=(0, 1.5, 0))
    np.testing.assert_allclose(editor.positions(), expected, atol=1e-10)
    assert np.abs(expected - editor.reconstruction()).max() > 1e-4, "the edit moves the face"
    editor.set_amounts(high=[-2.0, 0.0, 0.5])                       # the low amounts are kept
    np.testing.assert_array_equal(editor.low, [0.0, 1.5, 0.0])
    expected = by_hand(m, test[0], train_meshes, low=(0, 1.5, 0), high=(-2, 0, 0.5))
    np.testing.assert_allclose(editor.positions(), expected, atol=1e-10)
    distance = np.linalg.norm(expected - m.reconstruct(test[:1])[0], axis=1)
    np.testing.assert_allclose(editor.change(), distance, atol=1e-10)
    np.testing.assert_allclose(editor.change(raw=True), distance / m.alignment.scale, atol=1e-8)
    np.testing.assert_allclose(editor.directions("high").std, band_directions(m, train_meshes, "high", 3).std)


@pytest.mark.slow
def test_face_editor_reset_restores_the_reconstruction(editor):
    rec = editor.reconstruction()
    editor.set_amounts(low=[1.0, -1.0, 2.0], high=[0.5, 0.5, 0.5])
    assert editor.change().max() > 0
    editor.reset()
    np.testing.assert_array_equal(editor.low, np.zeros(3))
    np.testing.assert_array_equal(editor.high, np.zeros(3))
    np.testing.assert_array_equal(editor.positions(), rec)
    assert not editor.change().any()


@pytest.mark.slow
def test_face_editor_select_switches_model_and_face_and_keeps_the_amounts(model, partial_model, editor, test_meshes):
    m, _ = model
    train_meshes, test = test_meshes
    editor.set_amounts(low=[1.0, 0.0, 0.0], high=[0.0, 0.0, -1.0])
    editor.select(model="partial")
    assert editor.model_name == "partial" and editor.model is partial_model and editor.face_index == 0
    np.testing.assert_array_equal(editor.low, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(editor.high, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(editor.positions(), by_hand(partial_model, test[0], train_meshes, (1, 0, 0), (0, 0, -1)),
                               atol=1e-10)
    np.testing.assert_allclose(editor.reconstruction(), partial_model.reconstruct(test[:1])[0], atol=1e-10)
    editor.select(face=2)
    assert editor.model_name == "partial" and editor.face_index == 2
    np.testing.assert_array_equal(editor.start(), test[2])
    np.testing.assert_allclose(editor.positions(), by_hand(partial_model, test[2], train_meshes, (1, 0, 0), (0, 0, -1)),
                               atol=1e-10)
    editor.select(model="full", face=np.int64(1))
    np.testing.assert_allclose(editor.positions(), by_hand(m, test[1], train_meshes, (1, 0, 0), (0, 0, -1)), atol=1e-10)


@pytest.mark.slow
def test_face_editor_decodes_once_per_change_and_caches_the_reconstructions(model, editor, monkeypatch):
    m, _ = model
    decodes = []
    original = m.decode
    monkeypatch.setattr(m, "decode", lambda *args, **kwargs: decodes.append(1) or original(*args, **kwargs))
    editor.set_amounts(low=[0.5, 0.0, 0.0])
    first = editor.positions()
    editor.change()
    np.testing.assert_array_equal(editor.positions(), first)
    assert len(decodes) == 1, "positions() and change() of one state share one decode"
    first[:] = 0.0                                          # a copy: the editor's state is untouched
    assert editor.positions().any()
    editor.reset()
    editor.positions()
    editor.select(model="partial")                          # another model: its own decodes
    editor.select(model="full")
    editor.positions()
    assert len(decodes) == 1, "the reconstruction at zero amounts is cached per (model, face)"


@pytest.mark.slow
def test_face_editor_refuses_bad_input_by_name(model, partial_model, editor, test_meshes):
    import copy
    from dsm_lite.editing import FaceEditor
    m, _ = model
    train_meshes, test = test_meshes

    def with_faces(F):
        other = copy.copy(m)
        other.pipeline = copy.copy(m.pipeline)
        other.pipeline.faces = F
        return other

    flipped = m.faces.copy()
    flipped[0] = flipped[0, ::-1]
    n, n_faces = len(m.mean), len(m.faces)
    cases = [
        (dict(models={"a": m, "b": with_faces(flipped)}),
         r"models must share one connectivity .* but 'a' and 'b' differ: the same counts but different triangles"),
        (dict(models={"a": m, "b": partial_model, "c": with_faces(m.faces[:-1])}),
         rf"'a' and 'c' differ: {n} vertices and {n_faces} triangles against {n} and {n_faces - 1}"),
        (dict(models={}), r"models must be a non-empty dict"),
        (dict(models={"a": m, "b": "dsm-gamma1.0"}), r"models\['b'\] must be a MeshModel, got str"),
        (dict(meshes=test[0]),
         rf"meshes must be a stack of at least 1 aligned meshes \(B, {n}, 3\) .* got shape \({n}, 3\)"),
        (dict(meshes=test[:, :-5]), rf"meshes must be a stack .* got shape \(4, {n - 5}, 3\)"),
        (dict(training_meshes=train_meshes[:1]), r"training_meshes must be a stack of at least 2"),
        (dict(n_directions=0), r"n_directions must be an integer in \[1, 15\], got 0"),
        (dict(n_directions=16), r"n_directions must be an integer in \[1, 15\], got 16"),
        (dict(refine=-1), r"refine must be an integer >= 0, got -1"),
        (dict(face_names=["a", "b"]), r"face_names must hold one name per face \(4\)"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            FaceEditor(**{"models": {"a": m}, "meshes": test, "training_meshes": train_meshes, **change})
    for old, new in (("faces", "meshes"), ("training_faces", "training_meshes")):   # the old keywords, named
        with pytest.raises(TypeError, match=f"FaceEditor: the keyword '{old}' was renamed '{new}'"):
            FaceEditor({"a": m}, **{"meshes": test, "training_meshes": train_meshes, old: test})
    with pytest.raises(TypeError, match="unexpected keyword argument 'mesh'"):
        FaceEditor({"a": m}, test, train_meshes, mesh=test)
    with pytest.raises(TypeError, match="FaceEditor: the keyword 'faces' was renamed 'meshes'"):
        FaceEditor({"a": m}, faces=test, training_faces=train_meshes)

    editor.set_amounts(low=[1.0, 0.0, 0.0])
    before = editor.positions()
    with pytest.raises(ValueError, match=r"model must be one of \('full', 'partial'\), got 'dsm'"):
        editor.select(model="dsm")
    with pytest.raises(ValueError, match=r"face must be an integer in \[0, 3\], got 4"):
        editor.select(model="partial", face=4)
    assert editor.model_name == "full" and editor.face_index == 0, "a refused selection changes nothing"
    with pytest.raises(ValueError, match=r"low must hold one amount per direction, shape \(3,\), got \(2,\)"):
        editor.set_amounts(low=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"high amounts must be finite"):
        editor.set_amounts(low=[0.0, 0.0, 0.0], high=[0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="band must be one of"):
        editor.directions("middle")
    np.testing.assert_array_equal(editor.low, [1.0, 0.0, 0.0])      # a refused change keeps both bands
    np.testing.assert_array_equal(editor.positions(), before)


@pytest.mark.slow
def test_anderson_mixing_reaches_the_dr_inverse(model):
    import torch
    m, cfg = model
    P = prepare_data(cfg, m.pipeline, m.representation, features=False).meshes["test"][:3]
    z = encode(m, P)
    mixed = decode(m, *z, refine=3, anderson=3)
    assert not np.allclose(mixed, decode(m, *z, refine=3))
    with torch.no_grad():
        F_low, F_high = (o.double().numpy() for o in m.net.decode(torch.tensor(z[0], dtype=torch.float32),
                                                                 torch.tensor(z[1], dtype=torch.float32)))
    pipe = m.pipeline
    by_hand = pipe.assemble(pipe.decode_low(F_low), pipe.high_rep.inverse(F_high, refine=3, anderson=3))
    np.testing.assert_allclose(mixed, by_hand, atol=1e-12)
    np.testing.assert_array_equal(decode(m, *z), decode(m, *z, anderson=0))
    with pytest.raises(ValueError, match="anderson must be an integer >= 0, got -1"):
        decode(m, *z, refine=3, anderson=-1)


# --------------------------------------------------------------------------------------------
# one code or a batch, refused input, codes outside the training codes' range


@pytest.mark.slow
def test_encode_refuses_an_empty_stack_and_complex_input(model, test_meshes):
    m, _ = model
    _, test = test_meshes
    with pytest.raises(ValueError, match=r"no meshes to encode: P has shape \(0, 600, 3\)"):
        encode(m, test[:0])
    with pytest.raises(ValueError, match=r"P must be real, got a complex array \(complex128\) of shape \(4, 600, 3\)"):
        encode(m, test + 1e-3j)
    with pytest.raises(ValueError, match=r"P must be real, got a complex array \(complex64\) of shape \(600, 3\)"):
        encode(m, test[0].astype(np.complex64))


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::dsm_lite.editing.CodeRangeWarning")     # the edits are large on purpose
def test_every_function_that_takes_codes_takes_one_code_as_encode_returns_it(model, test_meshes):
    from dsm_lite.editing import band_leakage, edit_band, interpolate_codes, latent_unit
    m, _ = model
    _, test = test_meshes
    z_low, z_high = encode(m, test[:2])
    one = encode(m, test[0])
    unit = latent_unit(one[0], 1, 2)
    # band_leakage once concatenated single codes into one code of twice the latent vertices
    ratio = band_leakage(m, *one, "high", 2.0 * unit)
    assert ratio.shape == ()
    np.testing.assert_allclose(ratio, band_leakage(m, z_low, z_high, "high", 2.0 * unit)[0], rtol=1e-6)
    assert band_leakage(m, *one, "low", np.stack([unit, -unit])).shape == (2,)
    edited = edit_band(*one, "low", unit)
    assert edited[0].shape == edited[1].shape == one[0].shape
    np.testing.assert_allclose(edited[0], edit_band(z_low, z_high, "low", unit)[0][0], atol=1e-6)
    mid = interpolate_codes(one, encode(m, test[1]), 0.5, 0.5)
    assert mid[0].shape == one[0].shape
    batch = interpolate_codes(one, (z_low, z_high), 0.5, 0.5)           # one code against a batch
    np.testing.assert_allclose(batch[1], 0.5 * (one[1] + z_high))
    for call in (lambda: decode(m, one[0], z_high), lambda: edit_band(z_low, one[1], "low", unit),
                 lambda: band_leakage(m, one[0], z_high, "low", unit)):
        with pytest.raises(ValueError, match=r"z_low and z_high must both be one code \(n_latent, c\) or both a "
                                             r"batch \(B, n_latent, c\), got shapes"):
            call()
    with pytest.raises(ValueError, match=r"z_high must be real, got a complex array"):
        decode(m, one[0], one[1] + 1j)


@pytest.mark.slow
def test_decode_warns_for_codes_far_outside_the_training_codes_range(model, test_meshes, monkeypatch):
    import warnings

    from dsm_lite.editing import CodeRangeWarning, edit_band, latent_unit
    m, _ = model
    train_meshes, test = test_meshes
    z_low, z_high = encode(m, train_meshes)
    low, high = z_high.min(axis=0), z_high.max(axis=0)
    monkeypatch.setattr(m, "code_range", {"low": (z_low.min(axis=0), z_low.max(axis=0)), "high": (low, high)},
                        raising=False)
    one = encode(m, test[0])
    width = (high - low)[1, 2]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        decode(m, z_low, z_high)                                         # the training codes themselves
        decode(m, *edit_band(*one, "high", (high[1, 2] + 0.5 * width - one[1][1, 2]) * latent_unit(one[1], 1, 2)))
    far = edit_band(*one, "high", (high[1, 2] + 2.5 * width - one[1][1, 2]) * latent_unit(one[1], 1, 2))
    with pytest.warns(CodeRangeWarning, match=r"the high band's by up to 2.5 widths of its range \(code 0, "
                                              r"latent vertex 1, channel 2\)") as caught:
        decode(m, *far)
    assert len(caught) == 1 and "low band" not in str(caught[0].message)
    below = edit_band(*one, "low", -100.0 * latent_unit(one[0], 3, 0))
    with pytest.warns(CodeRangeWarning, match=r"the low band's by up to [\d.e+]+ widths"):
        decode(m, *below)
    monkeypatch.setattr(m, "code_range", None)                           # a model that does not know its range
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        decode(m, *far)


@pytest.mark.slow
def test_the_editor_saves_an_edit_where_its_raw_mesh_was(model, test_meshes, tmp_path):
    from scipy.spatial.transform import Rotation
    from dsm_lite.datasets import synthetic_faces
    from dsm_lite.editing import FaceEditor
    from dsm_lite.mesh import load_mesh
    m, cfg = model
    train_meshes, _ = test_meshes
    raw = synthetic_faces(n_meshes=3, n_vertices=cfg.n_vertices, seed=77).vertices          # posed, in mm
    aligned, frames = m.alignment.align_new(raw)
    editor = FaceEditor({"full": m}, aligned, train_meshes, n_directions=2, frames=frames)
    editor.select(face=1)
    editor.set_amounts(low=[1.5, 0.0])
    for suffix in (".obj", ".ply"):
        path = editor.save(tmp_path / f"edited{suffix}")
        V, F = load_mesh(path)
        np.testing.assert_array_equal(F, m.faces)
        # by hand: the aligned frame's map s (p - c) R^T undone, then aligned again
        R, c, s = frames.rotations[1], frames.centroids[1], m.alignment.scale
        np.testing.assert_allclose(V, editor.positions() / s @ R + c, atol=1e-9)
        np.testing.assert_allclose(s * (V - c) @ R.T, editor.positions(), atol=1e-9)
    # the unedited reconstruction, saved, sits on the raw mesh: nearer to it than to it turned by 10 degrees
    editor.reset()
    V, _ = load_mesh(editor.save(tmp_path / "reconstruction.ply"))
    from dsm_lite.mesh import kabsch
    turn = Rotation.from_matrix(kabsch(V - V.mean(0), raw[1] - raw[1].mean(0))).magnitude()
    pose = Rotation.from_matrix(frames.rotations[1]).magnitude()             # the raw mesh's own turn from the frame
    assert np.degrees(turn) < 2 < np.degrees(pose) and np.linalg.norm(V.mean(0) - raw[1].mean(0)) < 1.0
    # a face without a known frame is only scaled back
    plain = FaceEditor({"full": m}, aligned, train_meshes, n_directions=2)
    np.testing.assert_allclose(plain.raw_positions(), plain.positions() / s, atol=1e-12)
    with pytest.raises(ValueError, match=r"frames must hold one transform per face \(3\), got 2"):
        FaceEditor({"full": m}, aligned, train_meshes, frames=m.alignment.align_new(raw[:2])[1])


@pytest.mark.slow
def test_the_editor_opens_a_mesh_of_its_connectivity_and_refuses_others(model, test_meshes, tmp_path):
    import trimesh
    from dsm_lite.datasets import synthetic_faces
    from dsm_lite.editing import FaceEditor
    from dsm_lite.mesh import save_mesh
    m, cfg = model
    train_meshes, test = test_meshes
    editor = FaceEditor({"full": m}, test, train_meshes, n_directions=2)
    scan = synthetic_faces(n_meshes=1, n_vertices=cfg.n_vertices, seed=91).vertices[0]
    index = editor.open(save_mesh(tmp_path / "my_scan.ply", scan, m.faces))
    assert index == len(test) == editor.face_index and editor.face_names[-1] == "my_scan"
    np.testing.assert_allclose(editor.start(), m.align(scan), atol=1e-12)
    np.testing.assert_allclose(editor.raw_positions(), editor.reconstruction() / m.alignment.scale
                               @ m.alignment.align_new(scan)[1].rotations[0] + scan.mean(0), atol=1e-9)
    sphere = trimesh.creation.icosphere(subdivisions=2)
    save_mesh(tmp_path / "sphere.obj", sphere.vertices, sphere.faces)
    with pytest.raises(ValueError, match=r"sphere.obj has 162 vertices and 320 triangles; the models' connectivity "
                                         rf"has {cfg.n_vertices} vertices"):
        editor.open(tmp_path / "sphere.obj")
    shuffled = m.faces[:, [1, 2, 0]][::-1].copy()
    save_mesh(tmp_path / "other.ply", scan, shuffled)
    with pytest.raises(ValueError, match="the same counts but other triangles"):
        editor.open(tmp_path / "other.ply")
    assert len(editor.meshes) == len(test) + 1, "a refused file adds nothing"
