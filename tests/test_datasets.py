"""Tests of dsm_lite.datasets: the synthetic face generator, the folder loader and the splits."""

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg

from dsm_lite.datasets import (
    DEFAULT_PATTERN,
    EXCLUSIVE_EXPRESSIONS,
    EXPRESSION_RANGE,
    FaceDataset,
    check_mesh_sizes,
    graded_rectangle,
    load_mesh_folder,
    mesh_files,
    sample_expressions,
    sample_factors,
    sample_identities,
    sample_poses,
    synthetic_faces,
    train_val_test_split,
)
from dsm_lite.synthetic import (
    AGE_DETAIL_GAIN,
    DETAIL_DEPTH,
    DETAIL_SHAPE,
    EXPRESSION_DETAIL_GAIN,
    EXPRESSION_FACTORS,
    JAW_HINGE,
    JAW_MAX_ANGLE,
    MOUTH_CORNER,
    MOUTH_T,
    SyntheticFaceModel,
    _slit_distance,
)
from dsm_lite.laplacian import cotan_laplacian, mass_matrix
from dsm_lite.mesh import edge_face_counts, face_areas, face_normals, save_mesh, validate_mesh, vertex_normals


@pytest.fixture(scope="module")
def model():
    return SyntheticFaceModel()


@pytest.fixture(scope="module")
def small_model():
    return SyntheticFaceModel(800)


def nearest(model, s, t):
    """Index of the template vertex whose parameter point is closest to (s, t)."""
    return int(np.argmin(np.hypot(model.uv[:, 0] - s, model.uv[:, 1] - t)))


def region(model, predicate):
    s, t = model.uv.T
    return predicate(s, t)


# --------------------------------------------------------------------------------------------
# template


@pytest.mark.parametrize("n", [200, 999, 3500, 15000, 50000])
def test_template_has_exactly_the_requested_vertices_and_is_a_disc_with_a_mouth_slit(n):
    model = SyntheticFaceModel(n)
    V, F = validate_mesh(model.template, model.faces)
    assert V.shape == (n, 3) and V.dtype == np.float64
    assert F.dtype == np.int64 and F.shape[1] == 3
    assert model.uv.shape == (n, 2)
    assert np.unique(F).size == n  # no unreferenced vertex
    edges, counts = edge_face_counts(F)
    assert counts.max() == 2
    assert n - len(edges) + len(F) == 0  # Euler characteristic of a disc with one hole
    # Consistent orientation: every directed edge occurs once, so neighbours traverse it oppositely.
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert (face_normals(V, F)[:, 2] > 0).all()  # facing the viewer at +z
    # Two boundary loops: the rim, and the slit between the lips (both copies of its vertices).
    boundary = np.unique(edges[counts == 1])
    slit = np.concatenate([model.slit_upper, model.slit_lower, model.slit_corners])
    np.testing.assert_array_equal(np.sort(np.concatenate([slit, model.rim])), boundary)
    ring = edges[counts == 1]
    on_rim = np.isin(ring, model.rim).all(axis=1)
    assert on_rim.sum() == len(model.rim)  # the rim is one closed loop through its vertices
    # ... visited in order: consecutive rim vertices share a boundary edge
    pairs = np.sort(np.column_stack([model.rim, np.roll(model.rim, -1)]), axis=1)
    assert {tuple(p) for p in pairs} == {tuple(p) for p in np.sort(ring[on_rim], axis=1)}
    assert len(model.slit_upper) == len(model.slit_lower) >= 1


def test_the_slit_copies_coincide_at_rest_and_part_when_the_jaw_opens(model):
    up, low = model.slit_upper, model.slit_lower
    np.testing.assert_array_equal(model.uv[up], model.uv[low])
    np.testing.assert_array_equal(model.template[up], model.template[low])
    # no face joins the two lips across the slit
    joined = np.isin(model.faces, up).any(axis=1) & np.isin(model.faces, low).any(axis=1)
    assert not joined.any()
    # the slit runs between the mouth corners, on the line between the lips
    s, t = model.uv[up].T
    assert np.abs(s).max() < MOUTH_CORNER and np.allclose(t, MOUTH_T)
    opened = model.generate({"jaw_open": 1.0})
    gap = np.linalg.norm(opened[up] - opened[low], axis=1)
    assert gap.max() > 25.0  # a wide open mouth at the middle (mm)
    assert gap[np.argmin(np.abs(s))] == pytest.approx(gap.max(), rel=0.1)


def test_jaw_weights_are_one_on_the_lower_lip_zero_on_the_upper_and_smooth(model):
    w = model.jaw_weights
    assert w.min() >= 0.0 and w.max() <= 1.0
    middle = np.abs(model.uv[model.slit_upper, 0]) < MOUTH_CORNER - 8.0
    np.testing.assert_array_equal(w[model.slit_lower[middle]], 1.0)
    np.testing.assert_array_equal(w[model.slit_upper[middle]], 0.0)
    # towards the corners the two lips' weights meet gradually
    gap = w[model.slit_lower] - w[model.slit_upper]
    assert (gap > 0).all() and gap[~middle].min() < 0.8
    assert w[nearest(model, 0, -85)] == 1.0 and w[nearest(model, 0, 0)] == 0.0
    # smooth: away from the slit, neighbouring weights differ by little
    edges, _ = edge_face_counts(model.faces)
    far = (_slit_distance(model.uv[edges[:, 0]]) > 4 * model.edge_length)
    assert np.abs(np.diff(w[edges[far]], axis=1)).max() < 0.2


def test_jaw_opening_is_a_rotation_of_the_lower_face_about_the_hinge(model):
    # Where the weight is 1 the mesh turns rigidly by the documented angle about the hinge axis.
    for value in (0.4, 1.0):
        opened = model.generate({"jaw_open": value})
        rigid = model.jaw_weights == 1.0
        A, B = model.template[rigid], opened[rigid]
        angle = np.deg2rad(JAW_MAX_ANGLE * value)
        hinge = np.array([0.0, *JAW_HINGE])
        c, s_ = np.cos(angle), np.sin(angle)
        R = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
        np.testing.assert_allclose(B, (A - hinge) @ R.T + hinge, atol=1e-9)
        # and the upper face does not move at all
        still = model.jaw_weights == 0.0
        np.testing.assert_array_equal(opened[still], model.template[still])


def test_vertex_interpolation_misses_the_half_open_jaw(model):
    closed, opened, half = (model.generate({"jaw_open": a}) for a in (0.0, 1.0, 0.5))
    chin = nearest(model, 0, -88)
    miss = np.linalg.norm(0.5 * (closed + opened)[chin] - half[chin])
    # the chord of a 25 degree arc of radius r falls r (1 - cos 12.5 deg) short of the arc
    r = np.linalg.norm(closed[chin, 1:] - np.array(JAW_HINGE))
    assert miss == pytest.approx(r * (1 - np.cos(np.deg2rad(JAW_MAX_ANGLE / 2))), rel=1e-6)
    assert miss > 1.0


def test_template_triangles_are_well_shaped(model):
    P = model.uv[model.faces]
    e = np.roll(P, -1, axis=1) - P
    f = np.roll(P, 1, axis=1) - P
    cos = (e * f).sum(-1) / np.linalg.norm(e, axis=-1) / np.linalg.norm(f, axis=-1)
    assert np.degrees(np.arccos(cos)).min() > 15.0
    edge = np.linalg.norm(e, axis=-1)
    assert 0.7 < np.median(edge) / model.edge_length < 1.3


def test_face_has_human_proportions(model):
    width, height, depth = np.ptp(model.template, axis=0)
    assert 125 < width < 155 and 180 < height < 200 and 40 < depth < 90
    tip = np.argmax(model.template[:, 2])
    assert abs(model.template[tip, 0]) < 3 and -25 < model.template[tip, 1] < -5  # nose tip, midline


def test_model_is_deterministic_per_seed():
    a, b, c = SyntheticFaceModel(600, seed=3), SyntheticFaceModel(600, seed=3), SyntheticFaceModel(600, seed=4)
    assert np.array_equal(a.uv, b.uv) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.template, b.template)
    assert not np.allclose(a.uv, c.uv)


# --------------------------------------------------------------------------------------------
# generate


def test_generate_shapes_and_mean(small_model):
    m = small_model
    assert np.array_equal(m.generate(), m.template)
    assert np.array_equal(m.generate(m.defaults()), m.template)
    assert m.generate({"chin": 1.0}).shape == (800, 3)
    assert m.generate({"chin": [1.0, 2.0], "age": 0.5}).shape == (2, 800, 3)
    assert m.generate({"chin": [1.0]}).shape == (1, 800, 3)
    assert set(m.defaults()) == set(m.parameter_names)


def test_generate_batch_matches_one_at_a_time(small_model):
    factors = sample_factors(12, n_expressions=3, seed=4)
    batch = small_model.generate(factors)
    assert (factors["jaw_open"] > 0).any() and (factors["jaw_open"] == 0).any()
    for b in range(12):
        single = small_model.generate({name: v[b] for name, v in factors.items()})
        np.testing.assert_array_equal(batch[b], single)  # bit for bit, whatever shares the batch


def test_face_width_and_length_scale_the_extents(model):
    w0, h0, _ = np.ptp(model.template, axis=0)
    wider = np.ptp(model.generate({"face_width": 1.0}), axis=0)
    longer = np.ptp(model.generate({"face_length": 1.0}), axis=0)
    assert wider[0] == pytest.approx(1.05 * w0) and wider[1] == pytest.approx(h0)
    assert longer[1] == pytest.approx(1.04 * h0) and longer[0] == pytest.approx(w0)


def test_jaw_width_widens_the_lower_face_only(model):
    D = model.factor_deformation("jaw_width")
    lower = region(model, lambda s, t: (t < -50) & (np.abs(s) > 30))
    upper = region(model, lambda s, t: t > 30)
    assert (D[lower, 0] * np.sign(model.template[lower, 0]) > 0.5).all()
    assert np.abs(D[upper]).max() < 0.05


def test_nose_projection_moves_the_tip_forward(model):
    tip = np.argmax(model.template[:, 2])
    for value, sign in [(1.0, 1), (-1.0, -1)]:
        dz = model.factor_deformation("nose_projection", value)[tip, 2]
        assert sign * dz > 2.0
    far = region(model, lambda s, t: np.hypot(s, t + 5) > 50)
    assert np.abs(model.factor_deformation("nose_projection")[far]).max() < 1e-3


def test_nose_size_swells_the_nose_only(model):
    N = vertex_normals(model.template, model.faces)
    D = (model.factor_deformation("nose_size") * N).sum(axis=1)
    nose = region(model, lambda s, t: (np.abs(s) < 10) & (t > -25) & (t < 5))
    far = region(model, lambda s, t: np.hypot(s, (t + 8) / 1.8) > 45)
    assert D[nose].min() > 0.3
    assert np.linalg.norm(model.factor_deformation("nose_size"), axis=1).max() == pytest.approx(2.5, rel=0.02)
    assert np.abs(D[far]).max() < 0.01


def test_eye_spacing_moves_the_eyes_apart_nonlinearly(model):
    # Moving the right eye outwards deepens the surface on its outer side and fills its inner
    # side; the displacement is not linear in the factor (a moved bump is not a scaled one).
    D1, D2 = model.factor_deformation("eye_spacing", 1.0), model.factor_deformation("eye_spacing", 2.0)
    assert np.abs(D2 - 2 * D1).max() > 0.05 * np.abs(D1).max()
    height = normal_height(model, D2)
    s, t = model.uv.T
    eye = (s > 10) & (s < 60) & (t > 8) & (t < 25)
    deeper, filled = s[eye][np.argmin(height[eye])], s[eye][np.argmax(height[eye])]
    assert deeper > 32.0 > filled and height[eye].min() < -0.5


def test_chin_and_cheek_fullness_push_outwards(model):
    N = vertex_normals(model.template, model.faces)
    chin, cheek = nearest(model, 0, -80), nearest(model, 40, -22)
    assert model.factor_deformation("chin")[chin] @ N[chin] > 2.0
    assert model.factor_deformation("cheek_fullness")[cheek] @ N[cheek] > 2.0


def test_brow_height_raises_the_brow_ridge(model):
    N = vertex_normals(model.template, model.faces)
    D = (model.factor_deformation("brow_height") * N).sum(axis=1)
    above, crest, below = (nearest(model, 28, t) for t in (37, 30, 23))
    assert D[above] > 0.4 and D[below] < -0.4 and abs(D[crest]) < 0.5 * D[above]


def test_forehead_slope_tilts_the_forehead_back(model):
    D = model.factor_deformation("forehead_slope")
    top, below = nearest(model, 0, 88), region(model, lambda s, t: t < -10)
    assert D[top, 2] < -4.0
    assert np.abs(D[below]).max() < 0.01


def test_mouth_corners_move_along_curved_paths(model):
    corner = nearest(model, MOUTH_CORNER, MOUTH_T)
    for name, up in (("smile", True), ("frown", False)):
        path = np.stack([model.generate({name: a})[corner] for a in np.linspace(0, 1, 9)])
        step = path[-1] - path[0]
        assert (step[1] > 3.0) if up else (step[1] < -3.0), name
        assert step[0] > (2.0 if up else 0.0), name  # outwards
        # curved: the midpoint lies off the chord between the ends
        off = np.linalg.norm(path[4] - 0.5 * (path[0] + path[-1]))
        assert off > 0.05 * np.linalg.norm(step), name


def test_expressions_act_where_they_should(model):
    N = vertex_normals(model.template, model.faces)
    brow, forehead_top = nearest(model, 28, 32), nearest(model, 0, 92)
    raised = model.factor_deformation("brow_raise")
    assert raised[brow, 1] > 4.0 and abs(raised[forehead_top, 1]) < 0.5 * raised[brow, 1]
    puff = model.factor_deformation("cheek_puff")
    cheek = nearest(model, 44, -44)
    assert puff[cheek] @ N[cheek] > 5.0
    pout = model.factor_deformation("pucker")
    lip = nearest(model, 0, MOUTH_T + 3)
    assert pout[lip] @ N[lip] > 4.0
    inner = nearest(model, 12, 30)
    knit = model.factor_deformation("brow_furrow")
    assert knit[inner, 0] < -1.0  # towards the midline
    lids = model.factor_deformation("squint")
    lower_lid = nearest(model, 32, 6)
    assert lids[lower_lid, 1] > 1.5
    lower = region(model, lambda s, t: t < -30)
    for name in ("brow_raise", "brow_furrow", "squint"):
        assert np.abs(model.factor_deformation(name)[lower]).max() < 0.05, name


def test_expressions_keep_every_triangle_the_right_way_round(model):
    # Extreme combinations still give a valid surface: no triangle flips against the template.
    full = {name: 1.0 for name in model.expression_factors}
    for combo in (full, {**full, "jaw_open": 0.0}, {"smile": 1.0, "jaw_open": 1.0, "squint": 1.0},
                  {"pucker": 1.0, "brow_furrow": 1.0, "brow_raise": 1.0}):
        P = model.generate(combo | {"face_width": 2.0, "jaw_width": -2.0, "eye_spacing": 2.0})
        n0, n1 = face_normals(model.template, model.faces), face_normals(P, model.faces)
        assert (np.einsum("fc,fc->f", n0, n1) > 0.0).all(), combo


def test_detail_factors_are_small_local_and_linear_in_depth(model):
    supports = {
        "forehead_lines": lambda s, t: t < 20,
        "glabella_lines": lambda s, t: (np.abs(s) > 40) | (t < 0),
        "crows_feet": lambda s, t: np.abs(s) < 25,
        "nasolabial_folds": lambda s, t: t > 10,
    }
    for name in model.detail_factors:
        D = model.factor_deformation(name)
        assert 0.05 < np.abs(D).max() < 1.0, name  # identity factors move several mm
        assert np.abs(D[model.rim]).max() < 0.01 * np.abs(D).max(), name  # the outline stays smooth
        np.testing.assert_allclose(model.factor_deformation(name, 2.0), 2 * D, atol=1e-12)
        if name in supports:
            outside = region(model, supports[name])
            assert np.abs(D[outside]).max() < 0.01 * np.abs(D).max(), name


def normal_height(model, D):
    return (D * vertex_normals(model.template, model.faces)).sum(axis=1)


def test_detail_shape_parameters_move_space_and_count_the_lines(model):
    """The forehead lines' zero crossings on the midline: offset moves them, spacing spaces them,
    count adds lines (each one a groove between raised shoulders)."""
    s, t = model.uv.T
    pick = (np.abs(s) < model.edge_length) & (t > 40) & (t < 92)
    order = np.argsort(t[pick])

    def grooves(**shape):
        params = {"forehead_lines": 1.0, "forehead_tilt": 0.0, "forehead_bow": 0.0,
                  "wrinkle_irregularity": 0.0} | shape
        h = normal_height(model, model.generate(params) - model.template)[pick][order]
        y = t[pick][order]
        minima = (h[1:-1] < h[:-2]) & (h[1:-1] < h[2:]) & (h[1:-1] < -0.15)
        return y[1:-1][minima]

    base = grooves()
    assert len(base) == 3  # the default count
    moved = grooves(forehead_offset=5.0)
    assert len(moved) == 3 and np.median(moved - base) == pytest.approx(5.0, abs=model.edge_length)
    wide, narrow = np.diff(grooves(forehead_spacing=7.0)).mean(), np.diff(grooves(forehead_spacing=5.5)).mean()
    assert wide > narrow + 2.0
    assert len(grooves(forehead_count=2.0)) == 2


def test_irregularity_moves_each_line_its_own_way(model):
    regular = {"forehead_lines": 1.0, "wrinkle_irregularity": 0.0}
    a, b = (model.generate(regular | {"wrinkle_seed": seed}) for seed in (1, 2))
    np.testing.assert_array_equal(a, b)  # without irregularity the seed does nothing
    a, b = (model.generate(regular | {"wrinkle_seed": seed, "wrinkle_irregularity": 1.0}) for seed in (1, 2))
    assert np.abs(a - b).max() > 0.2


def test_every_person_has_other_wrinkles(model):
    people = sample_identities(6, seed=0)
    detail = {name: people[name] for name in model.detail_parameters + model.detail_factors}
    D = model.generate(detail) - model.template
    H = np.stack([normal_height(model, d) for d in D])
    corr = np.corrcoef(H)
    assert np.abs(corr[np.triu_indices(6, 1)]).max() < 0.7  # not one pattern rescaled


def test_detail_wavelengths_stay_within_what_dr_carries():
    # The forehead lines along the midline: minima (grooves) at least about 5 edges apart.
    for n in (2500, 8000):
        m = SyntheticFaceModel(n)
        s, t = m.uv.T
        pick = (np.abs(s) < m.edge_length) & (t > 40) & (t < 92)
        order = np.argsort(t[pick])
        for spacing in (DETAIL_SHAPE["forehead_spacing"][0], DETAIL_SHAPE["forehead_spacing"][1]):
            D = m.generate({"forehead_lines": 1.0, "forehead_spacing": spacing, "forehead_tilt": 0.0,
                            "forehead_bow": 0.0, "wrinkle_irregularity": 0.0}) - m.template
            h = normal_height(m, D)[pick][order]
            y = t[pick][order]
            minima = y[1:-1][(h[1:-1] < h[:-2]) & (h[1:-1] < h[2:]) & (h[1:-1] < -0.15)]
            assert np.diff(minima).mean() == pytest.approx(spacing * m.edge_length, rel=0.15)
    assert min(spec[0] for name, spec in DETAIL_SHAPE.items() if name.endswith("_spacing")) >= 5.5


def test_age_removes_cheek_and_jaw_volume(model):
    N = vertex_normals(model.template, model.faces)
    D = model.factor_deformation("age", 1.0)
    for point in [(40, -22), (-40, -22), (42, -66)]:
        i = nearest(model, *point)
        assert D[i] @ N[i] < -2.0
    np.testing.assert_allclose(model.factor_deformation("age", 0.5), 0.5 * D, atol=1e-12)


@pytest.mark.parametrize("coupling", [0.0, 0.5, 1.0])
def test_age_deepens_details_by_the_documented_coupling(coupling):
    m = SyntheticFaceModel(800, age_coupling=coupling)
    details = {name: 1.0 for name in m.detail_factors}
    young = m.generate(details) - m.template
    for age in (0.5, 1.0):
        old = m.generate({**details, "age": age}) - m.generate({"age": age})
        np.testing.assert_allclose(old, (1 + AGE_DETAIL_GAIN * coupling * age) * young, atol=1e-10)


@pytest.mark.parametrize("coupling", [0.0, 1.0])
def test_expressions_deepen_their_own_wrinkles(coupling):
    m = SyntheticFaceModel(800, expression_coupling=coupling)
    for detail, gains in EXPRESSION_DETAIL_GAIN.items():
        for expression, gain in gains.items():
            amp = m.detail_amplitude({detail: 1.0, expression: [0.0, 0.5, 1.0]})[detail]
            expected = DETAIL_DEPTH[detail] * (1 + gain * coupling * np.array([0.0, 0.5, 1.0]))
            np.testing.assert_allclose(amp, expected)
            # and the mesh: the wrinkle rides on the expression, deeper by that factor
            with_ = m.generate({detail: 1.0, expression: 1.0}) - m.generate({expression: 1.0})
            without = m.factor_deformation(detail)
            scale = np.linalg.norm(with_) / np.linalg.norm(without)
            assert scale == pytest.approx(1 + gain * coupling, rel=0.15), (detail, expression)


def test_age_volume_loss_does_not_depend_on_coupling():
    a, b = SyntheticFaceModel(800, age_coupling=0.0), SyntheticFaceModel(800, age_coupling=1.0)
    np.testing.assert_array_equal(a.factor_deformation("age"), b.factor_deformation("age"))


@pytest.mark.slow
def test_band_energy_identity_and_expression_below_details_above_four_percent(model, igl):
    V, F = model.template, model.faces
    L = -igl.cotmatrix(V, F)
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    k = round(0.04 * len(V))
    _, U = scipy.sparse.linalg.eigsh(L, k, scipy.sparse.diags(mass), sigma=-1e-8)

    def low_fraction(D):
        return ((U.T @ (mass[:, None] * D)) ** 2).sum() / (mass[:, None] * D**2).sum()

    for name in model.low_factors + ("age",):
        assert low_fraction(model.factor_deformation(name)) > 0.85, name
    for name in model.detail_factors:
        assert low_fraction(model.factor_deformation(name)) < 0.2, name


def test_generate_rejects_bad_factors(small_model):
    with pytest.raises(ValueError, match=r"unknown factor names \['nose_lenght', 'zzz'\]"):
        small_model.generate({"nose_lenght": 1.0, "zzz": 0.0, "chin": 1.0})
    with pytest.raises(ValueError, match="age must lie in"):
        small_model.generate({"age": 1.5})
    with pytest.raises(ValueError, match=r"jaw_open must lie in \[0, 1\]"):
        small_model.generate({"jaw_open": -0.1})
    with pytest.raises(ValueError, match="share one length"):
        small_model.generate({"chin": [1, 2], "age": [0.1, 0.2, 0.3]})
    with pytest.raises(ValueError, match="finite"):
        small_model.generate({"chin": np.nan})
    with pytest.raises(ValueError, match=r"shape \(B,\)"):
        small_model.generate({"chin": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="dict"):
        small_model.generate([("chin", 1.0)])
    with pytest.raises(ValueError, match="detail depth crows_feet must be >= 0"):
        small_model.generate({"crows_feet": -1.0})
    with pytest.raises(ValueError, match="forehead_spacing must be > 0"):
        small_model.generate({"forehead_spacing": 0.0})
    with pytest.raises(ValueError, match="skin_seed must hold non-negative integers"):
        small_model.generate({"skin_seed": 1.5})
    with pytest.raises(ValueError, match="wrinkle_seed must hold non-negative integers"):
        small_model.generate({"wrinkle_seed": -1})
    with pytest.raises(ValueError, match=r"identity factor chin must lie in \[-5, 5\] standard deviations"):
        small_model.generate({"chin": [0.0, -6.0]})
    with pytest.raises(ValueError, match=r"wrinkle_irregularity must lie in \[0, 1\], got 2.0"):
        small_model.generate({"wrinkle_irregularity": 2.0})
    with pytest.raises(ValueError, match=r"forehead_count must be at most 5 \(the lines the family draws\)"):
        small_model.generate({"forehead_count": 9.0})
    with pytest.raises(ValueError, match="forehead_width must be > 0"):
        small_model.generate({"forehead_width": 0.0})
    with pytest.raises(ValueError, match="unknown factor name 'nose'"):
        small_model.factor_deformation("nose")
    with pytest.raises(ValueError, match="a detail shape parameter"):
        small_model.factor_deformation("forehead_spacing")


@pytest.mark.parametrize("kwargs, match", [
    ({"n_vertices": 100}, r"\[200, 50000\], got 100"),
    ({"n_vertices": 60000}, "got 60000"),
    ({"n_vertices": 3500.0}, "integer"),
    ({"age_coupling": 1.5}, "age_coupling"),
    ({"expression_coupling": -0.5}, "expression_coupling must be a number in"),
])
def test_model_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SyntheticFaceModel(**kwargs)


# --------------------------------------------------------------------------------------------
# synthetic_faces


@pytest.fixture(scope="module")
def faces():
    return synthetic_faces(n_meshes=40, n_vertices=1200, seed=5)


def test_synthetic_faces_shapes_and_types(faces):
    assert isinstance(faces, FaceDataset) and len(faces) == 40 and faces.n_vertices == 1200
    assert faces.vertices.shape == (40, 1200, 3) and faces.vertices.dtype == np.float64
    assert faces.faces.dtype == np.int64 and np.array_equal(faces.faces, faces.model.faces)
    assert list(faces.factors) == list(SyntheticFaceModel.parameter_names)
    assert all(v.shape == (40,) and v.dtype == np.float64 for v in faces.factors.values())
    assert faces.rotations.shape == (40, 3, 3) and faces.translations.shape == (40, 3)
    assert faces.names[:2] == ["face_0000_expr_0", "face_0000_expr_1"] and len(set(faces.names)) == 40
    validate_mesh(faces.vertices, faces.faces)


def test_identities_times_expressions(faces):
    # 40 meshes, 5 expressions each: 8 people; a person's meshes share every non-expression value
    np.testing.assert_array_equal(faces.identity, np.repeat(np.arange(8), 5))
    np.testing.assert_array_equal(faces.expression, np.tile(np.arange(5), 8))
    for name in SyntheticFaceModel.parameter_names:
        values = faces.factors[name].reshape(8, 5)
        if name in EXPRESSION_FACTORS:
            assert np.all(values[:, 0] == 0.0), name  # expression 0 is neutral
        else:
            assert np.all(values == values[:, :1]), name
    expressive = np.stack([faces.factors[name] for name in EXPRESSION_FACTORS], axis=1)[faces.expression > 0]
    assert (expressive > 0).any(axis=1).all()  # every other expression uses at least one factor


def test_expression_draws_combine_but_respect_exclusions():
    x = sample_expressions(4000, n_expressions=5, seed=3)
    X = np.stack([x[name] for name in EXPRESSION_FACTORS], axis=1)
    active = X > 0
    used = active[np.arange(4000) % 5 > 0]
    assert 0.25 < used.mean() < 0.45
    assert (used.sum(axis=1) >= 2).mean() > 0.4  # combined expressions are common
    lo, hi = EXPRESSION_RANGE
    assert X[active].min() >= lo and X.max() <= hi
    column = {name: i for i, name in enumerate(EXPRESSION_FACTORS)}
    for a, b in EXCLUSIVE_EXPRESSIONS:
        assert not (active[:, column[a]] & active[:, column[b]]).any(), (a, b)


def test_synthetic_faces_factor_distributions():
    f = synthetic_faces(n_meshes=2000, n_vertices=300, seed=1, n_expressions=5).factors
    people = slice(None, None, 5)
    for name in SyntheticFaceModel.identity_factors:
        assert abs(f[name][people].mean()) < 0.2 and 0.8 < f[name][people].std() < 1.2, name
    for name in SyntheticFaceModel.detail_factors:
        assert f[name].min() >= 0.5 and f[name].max() <= 1.0, name
    for name, (low, high, _) in DETAIL_SHAPE.items():
        assert f[name].min() >= low and f[name].max() <= high and np.ptp(f[name]) > 0.8 * (high - low), name
    assert 0 <= f["age"].min() < 0.05 and 0.95 < f["age"].max() <= 1
    assert len(np.unique(f["skin_seed"][people])) == 400


def test_synthetic_faces_are_deterministic_per_seed():
    a, b = synthetic_faces(6, 500, seed=2), synthetic_faces(6, 500, seed=2)
    c = synthetic_faces(6, 500, seed=3)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.rotations, b.rotations)
    assert all(np.array_equal(a.factors[k], b.factors[k]) for k in a.factors)
    assert not np.allclose(a.vertices, c.vertices)
    assert np.array_equal(a.faces, c.faces)  # other factors, one connectivity
    assert not np.array_equal(a.model.uv, synthetic_faces(6, 500, seed=2, model_seed=1).model.uv)


@pytest.mark.parametrize("k", [1, 7])
def test_the_first_faces_do_not_depend_on_how_many_are_drawn(faces, k):
    fewer = synthetic_faces(n_meshes=k, n_vertices=1200, seed=5)
    np.testing.assert_array_equal(fewer.vertices, faces.vertices[:k])
    np.testing.assert_array_equal(fewer.rotations, faces.rotations[:k])
    np.testing.assert_array_equal(fewer.identity, faces.identity[:k])
    assert all(np.array_equal(fewer.factors[name], faces.factors[name][:k]) for name in fewer.factors)


def test_poses_are_proper_rotations_and_undo_exactly(faces):
    R = faces.rotations
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.max() <= 30.0 + 1e-9 and angle.max() > 15.0
    assert np.abs(faces.translations).max() <= 40.0
    np.testing.assert_allclose(faces.unposed(), faces.model.generate(faces.factors), atol=1e-10)
    # the poses are real: the posed meshes differ from the generator's output
    assert np.abs(faces.vertices - faces.unposed()).max() > 10.0


def test_unrigid_faces_are_the_posed_ones_with_their_poses_undone():
    still, posed = synthetic_faces(5, 400, seed=0, rigid=False), synthetic_faces(5, 400, seed=0)
    np.testing.assert_allclose(still.vertices, posed.unposed(), atol=1e-10)
    np.testing.assert_array_equal(still.rotations, np.broadcast_to(np.eye(3), (5, 3, 3)))
    assert not still.translations.any()
    assert (still.vertices[:, :, 2].max(axis=1) > 10).all()  # every face looks along +z


def test_subset_keeps_everything_in_step(faces):
    sub = faces.subset(np.array([3, 7]))
    assert len(sub) == 2 and sub.names == ["face_0000_expr_3", "face_0001_expr_2"]
    np.testing.assert_array_equal(sub.vertices, faces.vertices[[3, 7]])
    np.testing.assert_array_equal(sub.factors["age"], faces.factors["age"][[3, 7]])
    np.testing.assert_array_equal(sub.rotations, faces.rotations[[3, 7]])
    np.testing.assert_array_equal(sub.identity, [0, 1])
    np.testing.assert_array_equal(sub.expression, [3, 2])


@pytest.mark.parametrize("kwargs, match", [
    ({"n_meshes": 0}, "n_meshes must be an integer >= 1, got 0"),
    ({"n_meshes": 2.5}, "n_meshes must be an integer"),
    ({"n_expressions": 0}, "n_expressions must be an integer >= 1"),
    ({"n_vertices": 10}, r"n_vertices must be an integer in \[200, 50000\], got 10"),
    ({"age_coupling": -0.1}, "age_coupling"),
    ({"expression_coupling": 2.0}, "expression_coupling"),
    ({"max_angle": 200.0}, r"max_angle must be in \[0, 180\]"),
    ({"max_shift": -1.0}, "max_shift must be finite and >= 0, got -1.0"),
    ({"max_shift": np.inf}, "max_shift must be finite and >= 0, got inf"),
    ({"max_angle": "30"}, "max_angle must be a number, got '30'"),
])
def test_synthetic_faces_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        synthetic_faces(**{"n_meshes": 2, "n_vertices": 300, **kwargs})


@pytest.mark.parametrize("args, match", [
    ((-1,), "n_meshes must be an integer >= 1, got -1"),
    ((2.5,), "n_meshes must be an integer >= 1, got 2.5"),
    ((3, 0, -5.0), r"max_angle must be in \[0, 180\] degrees, got -5.0"),
    ((3, 0, 30.0, np.nan), "max_shift must be finite and >= 0, got nan"),
])
def test_sample_poses_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        sample_poses(*args)


# --------------------------------------------------------------------------------------------
# folders of meshes


@pytest.fixture
def folder(tmp_path):
    ds = synthetic_faces(3, 300, seed=0)
    # written out of order and in two formats: the loader sorts by name
    for name, b, suffix in [("c_face", 2, ".ply"), ("a_face", 0, ".ply"), ("b_face", 1, ".obj")]:
        save_mesh(tmp_path / f"{name}{suffix}", ds.vertices[b], ds.faces)
    (tmp_path / "notes.txt").write_text("not a mesh")
    return tmp_path, ds


def test_folder_round_trip(folder):
    path, ds = folder
    loaded = load_mesh_folder(path)
    assert loaded.names == ["a_face", "b_face", "c_face"]
    np.testing.assert_array_equal(loaded.faces, ds.faces)
    np.testing.assert_allclose(loaded.vertices, ds.vertices, rtol=0, atol=1e-12)
    assert loaded.factors == {} and loaded.rotations is None and loaded.model is None
    assert load_mesh_folder(path, pattern="*.ply").names == ["a_face", "c_face"]


def test_folder_with_other_vertex_count_names_the_file(folder):
    path, ds = folder
    other = SyntheticFaceModel(320)
    save_mesh(path / "d_face.ply", other.template, other.faces)
    with pytest.raises(ValueError, match=r"d_face\.ply has 320 vertices but a_face\.ply has 300"):
        load_mesh_folder(path)


def test_folder_with_other_faces_names_the_file(folder):
    path, ds = folder
    F = ds.faces.copy()
    F[[4, 9]] = F[[9, 4]]
    save_mesh(path / "b2_face.ply", ds.vertices[0], F)
    with pytest.raises(ValueError, match=r"b2_face\.ply: faces differ from a_face\.ply at 2 faces \(first: face 4"):
        load_mesh_folder(path)


def test_folder_names_tell_subfolders_apart(tmp_path):
    ds = synthetic_faces(4, 300, seed=0)
    for b, name in enumerate(["person_1/neutral.ply", "person_1/smile.obj", "person_2/neutral.ply", "top.off"]):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        save_mesh(tmp_path / name, ds.vertices[b], ds.faces)
    loaded = load_mesh_folder(tmp_path, pattern="**/*")
    assert loaded.names == ["person_1/neutral", "person_1/smile", "person_2/neutral", "top"]
    np.testing.assert_allclose(loaded.vertices, ds.vertices, rtol=0, atol=1e-12)
    assert load_mesh_folder(tmp_path, pattern="*/neutral.ply").names == ["person_1/neutral", "person_2/neutral"]


def test_folder_refuses_two_files_that_would_share_a_name(folder):
    path, ds = folder
    save_mesh(path / "a_face.obj", ds.vertices[0], ds.faces)
    with pytest.raises(ValueError, match=r"a_face\.obj and a_face\.ply would both be named 'a_face'"):
        load_mesh_folder(path)
    assert load_mesh_folder(path, pattern="*.ply").names == ["a_face", "c_face"]


def test_folder_with_flipped_faces_is_refused_or_repaired_alike(tmp_path):
    ds = synthetic_faces(2, 300, seed=0)
    flipped = np.random.default_rng(0).choice(len(ds.faces), len(ds.faces) // 20, replace=False)
    F = ds.faces.copy()
    F[flipped] = F[flipped][:, [0, 2, 1]]
    for b in range(2):
        save_mesh(tmp_path / f"face_{b}.ply", ds.vertices[b], F)
    with pytest.raises(ValueError, match=rf"face_0\.ply: faces are not consistently wound: face {flipped.min()} "
                                         r".*fix_winding=True"):
        load_mesh_folder(tmp_path)
    loaded = load_mesh_folder(tmp_path, fix_winding=True)
    np.testing.assert_array_equal(loaded.faces, ds.faces)
    np.testing.assert_array_equal(loaded.vertices, ds.vertices)


def _spheres(folder, n_people=3):
    """(P (B, 162, 3), faces) of :func:`conftest.write_spheres`'s folder of two variants per person."""
    from conftest import write_spheres
    written, F = write_spheres(folder, n_people=n_people, n_variants=2)
    return np.stack(list(written.values())), F


def test_a_folder_of_person_subfolders_loads_by_default_as_the_cli_reads_it(tmp_path):
    from dsm_lite.config import TrainConfig
    from dsm_lite.store import FeatureSettings
    P, F = _spheres(tmp_path)
    loaded = load_mesh_folder(tmp_path)
    assert loaded.names == [f"person_{i}/variant_{j}" for i in range(3) for j in range(2)]
    np.testing.assert_allclose(loaded.vertices, P, rtol=0, atol=1e-7)        # OBJ: 8 decimals
    assert mesh_files(tmp_path) == [f"{name}.obj" for name in loaded.names]
    assert TrainConfig().pattern == FeatureSettings().pattern == DEFAULT_PATTERN


def test_mesh_files_refuses_the_same_mesh_in_two_formats(tmp_path):
    P, F = _spheres(tmp_path, n_people=1)
    save_mesh(tmp_path / "person_0" / "variant_1.ply", P[1], F)
    with pytest.raises(ValueError, match=r"person_0/variant_1.obj and person_0/variant_1.ply would both be named "
                                         r"'person_0/variant_1' \(the same mesh in two formats\?\)"):
        mesh_files(tmp_path)
    assert mesh_files(tmp_path, "**/*.obj") == ["person_0/variant_0.obj", "person_0/variant_1.obj"]


@pytest.mark.parametrize("scale, factor", [(1e6, r"[\d.]+e\+0[56] times"), (1e-6, r"1/[\d.]+e\+0[56] of")])
def test_a_mesh_far_from_the_others_size_is_refused_naming_it(tmp_path, scale, factor):
    P, F = _spheres(tmp_path)
    save_mesh(tmp_path / "person_1" / "variant_0.obj", P[2] * scale, F)
    with pytest.raises(ValueError, match=rf"person_1/variant_0.obj is {factor} the median mesh's size .* 1 of 6 "
                                         r"meshes are more than 10 times larger or smaller .* other units"):
        load_mesh_folder(tmp_path)


def test_check_mesh_sizes_by_hand():
    check_mesh_sizes([1.0, 1.1, 0.9, 9.9], ["a", "b", "c", "d"])          # 9.9 / 1.05: within 10
    with pytest.raises(ValueError, match=r"^d is 11 times the median .* 1 of 4 meshes"):
        check_mesh_sizes([1.0, 1.0, 1.0, 11.0], ["a", "b", "c", "d"])
    with pytest.raises(ValueError, match=r"^b is 1/20 of the median .* 2 of 5 meshes"):
        check_mesh_sizes([1.0, 0.05, 1.0, 1.0, 12.0], list("abcde"))      # the furthest is named
    with pytest.raises(ValueError, match="^c has all its vertices at one point"):
        check_mesh_sizes([1.0, 1.0, 0.0], ["a", "b", "c"])
    check_mesh_sizes([1.0, 2.5], ["a", "b"], max_factor=3)
    with pytest.raises(ValueError, match="more than 2 times"):
        check_mesh_sizes([1.0, 2.5, 1.0], ["a", "b", "c"], max_factor=2)


def test_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no folder"):
        load_mesh_folder(tmp_path / "missing")
    (tmp_path / "file.obj").write_text("")
    with pytest.raises(NotADirectoryError):
        load_mesh_folder(tmp_path / "file.obj")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .obj/.ply/.off files matching"):
        load_mesh_folder(empty)


# --------------------------------------------------------------------------------------------
# splits


def test_split_sizes_disjoint_and_covering():
    train, val, test = train_val_test_split(200)
    assert (len(train), len(val), len(test)) == (170, 10, 20)
    everything = np.concatenate([train, val, test])
    assert np.array_equal(np.sort(everything), np.arange(200))
    assert all(part.dtype == np.int64 for part in (train, val, test))
    assert [len(p) for p in train_val_test_split(7, (0.5, 0.25, 0.25))] == [3, 2, 2]


def test_split_keeps_each_person_in_one_part():
    ds = synthetic_faces(200, 300, seed=0)
    train, val, test = train_val_test_split(ds)
    assert (len(train), len(val), len(test)) == (170, 10, 20)
    people = [set(ds.identity[part]) for part in (train, val, test)]
    assert not (people[0] & people[1] or people[0] & people[2] or people[1] & people[2])
    assert [len(p) for p in people] == [34, 2, 4]
    # the same split from the identity array; an int treats every item as its own person
    for a, b in zip(train_val_test_split(ds.identity), (train, val, test)):
        np.testing.assert_array_equal(a, b)
    loaded = FaceDataset(vertices=ds.vertices[:20], faces=ds.faces)
    for a, b in zip(train_val_test_split(loaded), train_val_test_split(20)):
        np.testing.assert_array_equal(a, b)
    # uneven groups: the parts hold whole people
    groups = np.array([0, 0, 0, 1, 2, 2, 3, 3, 3, 3, 4])
    train, val, test = train_val_test_split(groups, (0.6, 0.2, 0.2), seed=1)
    assert sorted(np.concatenate([train, val, test]).tolist()) == list(range(11))
    for part in (val, test):
        assert len(set(groups[part])) == 1 and set(np.flatnonzero(groups == groups[part][0])) == set(part)


def test_split_is_deterministic_per_seed():
    a, b, c = train_val_test_split(50, seed=1), train_val_test_split(50, seed=1), train_val_test_split(50, seed=2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[2], c[2])


@pytest.mark.parametrize("args, match", [
    ((0,), "n must be an integer >= 1"),
    ((10.0,), "an integer n >= 1, got 10.0"),
    ((10, (0.5, 0.5)), "three non-negative"),
    ((10, (1.2, -0.1, -0.1)), "three non-negative"),
    ((10, (0.5, 0.3, 0.3)), "sum to 1"),
    ((2, (0.1, 0.45, 0.45)), "leave no training people out of 2"),
    ((10, (0.9, 0.04, 0.06)), "a validation share of 0.04 of 10 people rounds to none"),
    ((np.array([0.5, 1.5]),), "1-D int array of identities"),
    ((np.zeros((2, 2), dtype=int),), "1-D int array of identities"),
])
def test_split_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        train_val_test_split(*args)


def test_the_split_error_says_how_many_people_the_shares_need_and_suggests_a_split():
    with pytest.raises(ValueError) as error:
        train_val_test_split(8)
    assert str(error.value) == (
        "a validation share of 0.05 of 8 people rounds to none; at these shares the split needs 10 people at least "
        "(validation 0.05: 10, test 0.1: 5); for 8 people try --split 0.75 0.125 0.125 "
        "(split=(0.75, 0.125, 0.125) from Python)")
    assert [len(p) for p in train_val_test_split(10)] == [8, 1, 1]         # 10 is enough, 9 is not
    with pytest.raises(ValueError, match="rounds to none"):
        train_val_test_split(9)
    with pytest.raises(ValueError, match="2 people are too few to leave one for training"):
        train_val_test_split(2)
    with pytest.raises(ValueError, match=r"leave no training people out of 4; a training share of 0 leaves no one to "
                                         r"train on at any size .* try --split 0.5 0.25 0.25"):
        train_val_test_split(4, (0.0, 0.5, 0.5))


@pytest.mark.parametrize("shares", [(0.85, 0.05, 0.10), (0.9, 0.0, 0.1), (0.98, 0.01, 0.01), (0.5, 0.49, 0.01)])
def test_the_suggested_split_gives_every_part_a_person(shares):
    import re
    for n in range(3, 120):
        try:
            train_val_test_split(n, shares)
        except ValueError as error:
            found = re.search(r"try --split (\S+) (\S+) (\S+) \(split=\((.*)\) from Python\)", str(error))
            assert found, str(error)
            suggested = [float(f) for f in found.groups()[:3]]
            assert [float(f) for f in found.group(4).split(", ")] == suggested
            parts = train_val_test_split(n, suggested)
            assert all(len(part) > 0 for part, share in zip(parts, shares) if share > 0), (n, suggested)
            # as much training as the asked shares leave, less one person for each part they round to none
            assert len(parts[0]) == n - sum(max(1, int(np.floor(f * n + 0.5))) for f in shares[1:] if f > 0)


# --------------------------------------------------------------------------------------------
# graded_rectangle


@pytest.mark.parametrize("n, grading", [(60, 1.0), (400, 3.0), (1500, 6.0), (3000, 12.0)])
def test_graded_rectangle_is_a_valid_flat_rectangle(n, grading):
    V, F = graded_rectangle(n, grading, size=(2.0, 1.25))
    V, F = validate_mesh(V, F)
    assert abs(len(V) - n) <= 0.15 * n if n < 100 else abs(len(V) - n) <= 0.03 * n
    assert np.array_equal(np.unique(F), np.arange(len(V))), "every vertex is in a face"
    assert np.all(V[:, 2] == 0) and V[:, 0].min() == 0 and V[:, 0].max() == 2.0
    assert V[:, 1].min() == 0 and V[:, 1].max() == 1.25
    for corner in [(0, 0), (2.0, 0), (0, 1.25), (2.0, 1.25)]:
        assert np.any(np.all(V[:, :2] == corner, axis=1)), corner
    assert np.all(face_normals(V, F)[:, 2] > 0.99), "counter-clockwise seen from +z"
    assert np.isclose(face_areas(V, F).sum(), 2.0 * 1.25, rtol=1e-12), "tiles the rectangle exactly"
    # A disc: every edge in one or two faces, boundary edges only on the four sides, Euler 1.
    edges, counts = edge_face_counts(F)
    assert set(counts.tolist()) == {1, 2}
    side = V[edges[counts == 1]].mean(axis=1)[:, :2]  # boundary edges' midpoints
    assert np.all(np.isclose(side, 0).any(axis=1) | np.isclose(side, [2.0, 1.25]).any(axis=1))
    assert len(V) - len(edges) + len(F) == 1


@pytest.mark.parametrize("grading", [1.0, 4.0, 10.0])
def test_graded_rectangle_edge_length_grows_by_the_grading(grading):
    V, F = graded_rectangle(4000, grading, size=(2.0, 1.0), jitter=0.1, seed=3)
    edges, _ = edge_face_counts(F)
    length = np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1)
    x = V[edges].mean(axis=1)[:, 0]
    # log h(x) = log h0 + x log(g) / a: a straight line in x with slope log(g) / a.
    slope = np.polyfit(x, np.log(length), 1)[0]
    assert np.isclose(slope, np.log(grading) / 2.0, atol=0.05), slope
    ends = [np.median(length[x < 0.2]), np.median(length[x > 1.8])]
    assert np.isclose(ends[1] / ends[0], grading ** 0.9, rtol=0.2), ends


def test_graded_rectangle_is_deterministic_per_seed_and_jitters_only_the_interior():
    a, b = graded_rectangle(500, 5.0, seed=1), graded_rectangle(500, 5.0, seed=1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = graded_rectangle(500, 5.0, seed=2)
    assert a[0].shape == c[0].shape and not np.array_equal(a[0], c[0])
    still = graded_rectangle(500, 5.0, jitter=0.0)[0]
    moved = np.abs(a[0] - still).max(axis=1) > 0
    boundary = (np.isin(still[:, 0], [0.0, 2.0])) | (np.isin(still[:, 1], [0.0, 1.25]))
    assert not moved[boundary].any() and moved[~boundary].mean() > 0.99


def test_graded_rectangle_mass_matters_for_its_eigenvalues():
    """The reason it exists: L u = λ M u matches the continuous Neumann eigenvalues, L u = λ u does not."""
    V, F = graded_rectangle(600, 6.0, size=(2.0, 1.25))
    L, M = cotan_laplacian(V, F).toarray(), mass_matrix(V, F).diagonal()
    exact = np.sort([np.pi**2 * ((i / 2.0) ** 2 + (j / 1.25) ** 2) for i in range(6) for j in range(6)])[1:6]
    lowest = dict(eigvals_only=True, subset_by_index=(0, 5))
    with_mass = scipy.linalg.eigh(L / np.sqrt(np.outer(M, M)), **lowest)[1:]
    plain = scipy.linalg.eigh(L / M.mean(), **lowest)[1:]
    assert np.all(np.abs(with_mass / exact - 1) < 0.03), with_mass / exact
    assert np.max(np.abs(plain / exact - 1)) > 0.2, plain / exact


@pytest.mark.parametrize("kwargs, match", [
    ({"n_vertices": 10}, r"n_vertices must be an integer in \[30, 200000\], got 10"),
    ({"n_vertices": 100.0}, "n_vertices must be an integer in"),
    ({"grading": 0.5}, "grading must be a finite number >= 1, got 0.5"),
    ({"grading": np.inf}, "grading must be a finite number"),
    ({"size": (1.0, -1.0)}, "two positive side lengths"),
    ({"size": 3.0}, r"size must be two side lengths \(a, b\), got 3.0"),
    ({"jitter": 0.5}, r"jitter must be a number in \[0, 0.3\], got 0.5"),
])
def test_graded_rectangle_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        graded_rectangle(**kwargs)
