"""MeshViewer, slider panels and interactive meshes, checked on the Python side (no browser).

Setting ``slider.value`` fires observers exactly as a browser's message would, and the arrays a
viewer holds are what pythreejs sends to three.js, so both can be checked here.
"""

import io
import re
from pathlib import Path

import matplotlib
import numpy as np
import pytest
import trimesh
from conftest import grid_patch, train_tiny
from IPython.core.formatters import DisplayFormatter
from PIL import Image as PILImage

import dsm_lite.viewer as viewer_module
from dsm_lite.mesh import vertex_normals
from dsm_lite.render import CLAY
from dsm_lite.viewer import InteractiveMesh, MeshViewer, SliderPanel, interactive_mesh, slider_panel


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def attributes(viewer, b=0):
    return viewer.geometries[b].attributes


def png_pixels(image):
    return np.asarray(PILImage.open(io.BytesIO(image.data)).convert("RGB")).astype(np.int16)


def drawn_mask(pixels):
    return (np.abs(pixels - pixels[0, 0]) > 12).any(axis=-1)


# ------------------------------------------------------------------------------------------------
# geometry


def test_geometry_holds_the_given_positions_and_faces(sphere):
    V, F = sphere
    v = MeshViewer(V, F)
    a = attributes(v)
    assert a["position"].array.dtype == np.float32
    np.testing.assert_array_equal(a["position"].array, V.astype(np.float32))
    index = v.geometries[0].index.array
    assert index.dtype == np.uint32 and index.shape == (3 * len(F),)
    np.testing.assert_array_equal(index.reshape(-1, 3), F)
    assert a["normal"].array.shape == V.shape and a["normal"].array.dtype == np.float32
    # No scalars and no colours: every vertex in the neutral clay of the static pictures.
    np.testing.assert_allclose(a["color"].array, np.tile(CLAY, (len(V), 1)), atol=1e-7)
    assert v.n_meshes == 1 and v.renderer.scene is v.scene and v.renderer.camera is v.camera


def test_the_callers_array_is_not_modified_by_updates(sphere):
    V, F = sphere
    original = V.copy()
    v = MeshViewer(V, F)
    v.update(vertices=2.0 * V)
    np.testing.assert_array_equal(V, original)
    np.testing.assert_array_equal(v.vertices[0], 2.0 * V)


def test_normals_are_unit_and_point_outwards_on_a_sphere(sphere):
    V, F = sphere
    N = attributes(MeshViewer(V, F))["normal"].array.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-6)
    # On a unit icosphere each vertex normal is close to the radial direction, the vertex itself.
    assert (np.einsum("ij,ij->i", N, V) > 0.99).all()


def test_normals_match_an_area_weighted_loop_on_an_irregular_patch():
    V, F = grid_patch(n_side=7, seed=3)
    N = attributes(MeshViewer(V, F))["normal"].array
    expected = np.zeros_like(V)
    for f in F:  # naive reference: add each face's cross product (twice its area) to its corners
        expected[f] += np.cross(V[f[1]] - V[f[0]], V[f[2]] - V[f[0]])
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(N, expected, atol=1e-6)


def test_camera_sees_every_vertex_of_every_mesh(sphere):
    V, F = sphere
    stack = np.stack([V, V * [2.0, 0.5, 1.0], V + [0.0, 0.3, 0.0]])
    for width, height, spacing in [(480, 400, None), (300, 600, None), (960, 200, None), (480, 400, 0.5)]:
        v = MeshViewer(stack, F, width=width, height=height, spacing=spacing)
        cam = np.array(v.camera.position)
        P = (stack + v.offsets[:, None, :]).reshape(-1, 3) - cam  # the camera looks down -z
        depth = -P[:, 2]
        tan = np.tan(np.deg2rad(v.camera.fov) / 2)
        assert (depth > v.camera.near).all() and (depth < v.camera.far).all()
        assert (np.abs(P[:, 1]) / depth < tan).all()
        assert (np.abs(P[:, 0]) / depth < tan * width / height).all()
        assert v.camera.aspect == pytest.approx(width / height)


# ------------------------------------------------------------------------------------------------
# in-place updates


def test_update_changes_the_existing_attributes_in_place(sphere):
    V, F = sphere
    v = MeshViewer(V, F, scalars=V[:, 2])
    geometry, before = v.geometries[0], dict(attributes(v))
    scene_children = v.scene.children
    changed = []
    for name, attribute in before.items():
        attribute.observe(lambda change, name=name: changed.append(name), names="array")

    W = V * [1.5, 1.0, 0.5]
    v.update(vertices=W)

    assert v.geometries[0] is geometry and v.scene.children == scene_children
    for name in ("position", "normal", "color"):
        assert attributes(v)[name] is before[name]
    assert sorted(changed) == ["normal", "position"], "colours were not asked to change"
    np.testing.assert_array_equal(attributes(v)["position"].array, W.astype(np.float32))
    N = attributes(v)["normal"].array
    np.testing.assert_allclose(N, vertex_normals(W, F), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-6)
    assert np.abs(N - vertex_normals(V, F)).max() > 0.1, "the shading follows the new shape"

    changed.clear()
    v.update(scalars=V[:, 0])
    assert changed == ["color"]


def test_scalars_are_coloured_through_the_colormap(sphere):
    V, F = sphere
    s = V[:, 1] ** 3
    v = MeshViewer(V, F, scalars=s, cmap="magma")
    expected = matplotlib.colormaps["magma"]((s - s.min()) / (s.max() - s.min()))[:, :3]
    np.testing.assert_allclose(attributes(v)["color"].array, expected, atol=1e-6)
    assert v.clim == (s.min(), s.max())

    # Limits stay fixed across updates, so a colour keeps meaning one value; outside, it clips.
    v.update(scalars=3.0 * s)
    expected = matplotlib.colormaps["magma"](np.clip((3 * s - s.min()) / (s.max() - s.min()), 0, 1))[:, :3]
    np.testing.assert_allclose(attributes(v)["color"].array, expected, atol=1e-6)


def test_explicit_clim_and_a_constant_field(sphere):
    V, F = sphere
    v = MeshViewer(V, F, scalars=V[:, 0], clim=(0.0, 0.5), cmap="gray")
    gray = attributes(v)["color"].array[:, 0]
    # matplotlib's "gray" is a 256-entry table: exact up to one level, 1/255.
    np.testing.assert_allclose(gray, np.clip(V[:, 0] / 0.5, 0.0, 1.0), atol=1 / 255)
    v.clim = (-1.0, 1.0)
    v.update(scalars=V[:, 0])
    np.testing.assert_allclose(attributes(v)["color"].array[:, 0], (V[:, 0] + 1) / 2, atol=1 / 255)

    flat = MeshViewer(V, F, scalars=np.full(len(V), 7.0), cmap="gray")
    np.testing.assert_allclose(attributes(flat)["color"].array, 0.5, atol=1 / 255)


def test_explicit_colors_are_shown_as_given(sphere):
    V, F = sphere
    rgb = np.abs(V)
    v = MeshViewer(V, F, colors=rgb)
    np.testing.assert_allclose(attributes(v)["color"].array, rgb, atol=1e-7)
    v.update(colors=1.0 - rgb)
    np.testing.assert_allclose(v.colors[0], 1.0 - rgb, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# several meshes


def test_several_meshes_are_laid_out_left_to_right(sphere):
    V, F = sphere
    stack = np.stack([V, V * [1.5, 1.0, 1.0], V * 0.5])
    for meshes in (stack, list(stack)):
        v = MeshViewer(meshes, F, scalars=stack[..., 2], titles=["a", "b", "c"])
        assert v.n_meshes == 3 and len(v.meshes) == 3 and len(v.geometries) == 3
        for b in range(3):
            np.testing.assert_array_equal(attributes(v, b)["position"].array, stack[b].astype(np.float32))
            assert v.meshes[b].position == tuple(v.offsets[b])
        placed = stack + v.offsets[:, None, :]
        left, right = placed[..., 0].min(axis=1), placed[..., 0].max(axis=1)
        assert (right[:-1] < left[1:]).all(), "neighbours do not overlap"
        np.testing.assert_allclose(np.diff(v.offsets[:, 0]), 1.15 * 3.0)  # the widest mesh is 3 wide
        np.testing.assert_allclose(v.offsets[:, 1:], v.offsets[0, 1:] * np.ones((3, 1)))
        titles = v.widget.children[0].children
        assert [re.sub("<[^>]+>", "", t.value) for t in titles] == ["a", "b", "c"]
        # One clim for all meshes: the same value has the same colour in every mesh.
        assert v.clim == (stack[..., 2].min(), stack[..., 2].max())


def test_update_one_mesh_or_all_of_them(sphere):
    V, F = sphere
    v = MeshViewer(np.stack([V, V]), F, spacing=3.0)
    np.testing.assert_allclose(v.offsets[:, 0], [-1.5, 1.5])
    v.update(vertices=2.0 * V, index=1)
    np.testing.assert_array_equal(attributes(v, 0)["position"].array, V.astype(np.float32))
    np.testing.assert_array_equal(attributes(v, 1)["position"].array, (2.0 * V).astype(np.float32))
    v.update(vertices=np.stack([3.0 * V, 4.0 * V]), scalars=np.stack([V[:, 0], V[:, 1]]))
    np.testing.assert_array_equal(v.vertices, np.stack([3.0 * V, 4.0 * V]))
    assert not np.allclose(v.colors[0], v.colors[1])
    v.update(scalars=V[:, 2], index=-1)
    np.testing.assert_allclose(v.colors[1], v.cmap((V[:, 2] - v.clim[0]) / np.ptp(v.clim))[:, :3], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# sliders


def test_setting_a_slider_value_fires_the_callback_with_all_values():
    calls = []
    panel = slider_panel({"alpha": (0.0, 1.0, 0.25, 0.05), "beta": (-2.0, 2.0, 0.0, 0.1)}, calls.append)
    assert isinstance(panel, SliderPanel)
    assert list(panel.sliders) == ["alpha", "beta"] and list(panel.children) == list(panel.sliders.values())
    alpha = panel.sliders["alpha"]
    assert (alpha.min, alpha.max, alpha.value, alpha.step, alpha.description) == (0.0, 1.0, 0.25, 0.05, "alpha")
    assert calls == []
    panel.sliders["beta"].value = 1.5
    assert calls == [{"alpha": 0.25, "beta": 1.5}]
    alpha.value = 0.75
    assert calls[-1] == {"alpha": 0.75, "beta": 1.5} and panel.values == calls[-1]
    alpha.value = 0.75  # no change, no call
    assert len(calls) == 2


def test_continuous_update_is_passed_to_the_sliders():
    panel = slider_panel({"a": (0, 1, 0, 0.1)}, lambda values: None, continuous_update=False)
    assert panel.sliders["a"].continuous_update is False


def test_interactive_mesh_reshapes_the_viewer_when_a_slider_moves(sphere):
    V, F = sphere
    seen = []

    def compute(values):
        seen.append(values)
        W = V * [1.0 + values["stretch"], 1.0, 1.0]
        return W, W[:, 0]

    demo = interactive_mesh(compute, F, {"stretch": (0.0, 1.0, 0.0, 0.1)}, cmap="gray", clim=(-2.0, 2.0))
    assert isinstance(demo, InteractiveMesh) and seen == [{"stretch": 0.0}]
    position = attributes(demo.viewer)["position"]
    demo.sliders["stretch"].value = 0.5
    assert seen[-1] == {"stretch": 0.5}
    assert attributes(demo.viewer)["position"] is position
    np.testing.assert_allclose(position.array, (V * [1.5, 1.0, 1.0]).astype(np.float32))
    np.testing.assert_allclose(demo.viewer.colors[0][:, 0], (1.5 * V[:, 0] + 2.0) / 4.0, atol=1 / 255)
    assert demo.viewer.widget in demo.widget.children and demo.panel in demo.widget.children


def test_a_compute_without_scalars_keeps_the_colours(sphere):
    V, F = sphere
    demo = interactive_mesh(lambda values: (V * (1 + values["s"]), None), F, {"s": (0, 1, 0, 0.1)})
    demo.sliders["s"].value = 1.0
    np.testing.assert_allclose(demo.viewer.vertices[0], 2 * V)
    np.testing.assert_allclose(demo.viewer.colors[0], np.tile(CLAY, (len(V), 1)), atol=1e-7)


# ------------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda V, F: MeshViewer(V, np.column_stack([F, F[:, 0]])), r"faces must have shape \(m, 3\)"),
        (lambda V, F: MeshViewer(V[:, :2], F), r"meshes must have shape"),
        (lambda V, F: MeshViewer(np.where(np.arange(len(V))[:, None] == 5, np.nan, V), F), r"finite"),
        (lambda V, F: MeshViewer(V[:-1], F), r"outside \[0, 161\)"),
        (lambda V, F: MeshViewer([V, V[:-1]], F), r"one shape"),
        (lambda V, F: MeshViewer(V, F, scalars=V[:-1, 0]), r"scalars must have shape \(162,\)"),
        (lambda V, F: MeshViewer(np.stack([V, V]), F, scalars=V[:, 0]), r"scalars must have shape \(2, 162\)"),
        (lambda V, F: MeshViewer(V, F, scalars=np.full(len(V), np.nan)), r"scalars must be finite"),
        (lambda V, F: MeshViewer(V, F, colors=2.0 * np.abs(V)), r"colors must lie in \[0, 1\]"),
        (lambda V, F: MeshViewer(V, F, scalars=V[:, 0], colors=np.abs(V)), r"not both"),
        (lambda V, F: MeshViewer(V, F, titles=["a", "b"]), r"titles must have one entry per mesh \(1\)"),
        (lambda V, F: MeshViewer(V, F, clim=(1.0, 0.0)), r"clim"),
        (lambda V, F: MeshViewer(V, F, cmap="no-such-map"), r"cmap"),
        (lambda V, F: MeshViewer(V, F, width=3), r"width \(in pixels\) must be an integer >= 16, got 3"),
        (lambda V, F: MeshViewer(V, F, spacing=-1.0), r"spacing must be a positive number"),
    ],
)
def test_bad_construction_is_refused_with_a_clear_message(sphere, make, message):
    V, F = sphere
    with pytest.raises(ValueError, match=message):
        make(V, F)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (lambda V: dict(vertices=np.vstack([V, V[:1]])), r"vertices must have shape \(2, 162, 3\)"),
        (lambda V: dict(vertices=np.stack([V, V, V])), r"hold 3 meshes but 2 are being updated"),
        (lambda V: dict(vertices=np.stack([V, V]), index=0), r"vertices hold 2 meshes but 1 is being updated"),
        (lambda V: dict(vertices=V, index=2), r"index must be an integer in \[0, 2\)"),
        (lambda V: dict(vertices=np.stack([V, np.where(V > 0.9, np.inf, V)])), r"vertices must be finite"),
        (lambda V: dict(vertices=np.stack([V, V]), scalars=np.zeros((2, 5))), r"scalars must have shape"),
    ],
)
def test_a_bad_update_is_refused_and_leaves_the_view_unchanged(sphere, kwargs, message):
    V, F = sphere
    v = MeshViewer(np.stack([V, V]), F)
    before = [a.array.copy() for g in v.geometries for a in g.attributes.values()]
    with pytest.raises(ValueError, match=message):
        v.update(**kwargs(V))
    after = [a.array for g in v.geometries for a in g.attributes.values()]
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(v.vertices, np.stack([V, V]))


@pytest.mark.parametrize(
    "sliders, callback, message",
    [
        ({"a": (1.0, 0.0, 0.5, 0.1)}, print, r"slider 'a' needs finite min < max"),
        ({"a": (0.0, 1.0, 2.0, 0.1)}, print, r"min <= value <= max"),
        ({"a": (0.0, 1.0, 0.5, 0.0)}, print, r"step > 0"),
        ({"a": (0.0, 1.0)}, print, r"slider 'a' must be \(min, max, value, step\)"),
        ({}, print, r"non-empty dict"),
        ({"a": (0.0, 1.0, 0.5, 0.1)}, "not callable", r"callback must be callable"),
    ],
)
def test_bad_sliders_are_refused(sliders, callback, message):
    with pytest.raises(ValueError, match=message):
        slider_panel(sliders, callback)


def test_compute_must_return_vertices_and_scalars(sphere):
    V, F = sphere
    with pytest.raises(ValueError, match=r"compute must return \(vertices, scalars or None\), got ndarray"):
        interactive_mesh(lambda values: V, F, {"a": (0, 1, 0, 0.1)})


def test_faces_before_compute_is_refused_naming_the_order(sphere):
    V, F = sphere
    with pytest.raises(ValueError, match=r"compute must be callable \(the order is compute, faces, sliders\), "
                                         r"got ndarray"):
        interactive_mesh(F, lambda values: (V, None), {"a": (0, 1, 0, 0.1)})


def test_an_error_in_compute_reaches_the_caller_outside_a_kernel(sphere):
    V, F = sphere

    def compute(values):
        if values["a"] > 0.5:
            raise RuntimeError("boom")
        return V, None

    demo = interactive_mesh(compute, F, {"a": (0, 1, 0, 0.1)})
    with pytest.raises(RuntimeError, match="boom"):
        demo.sliders["a"].value = 1.0


# ------------------------------------------------------------------------------------------------
# the static picture


def test_displaying_outputs_the_live_widget_then_a_png(sphere, monkeypatch):
    V, F = sphere
    shown = []
    monkeypatch.setattr(viewer_module, "display", shown.append)
    v = MeshViewer(np.stack([V, V]), F, scalars=np.stack([V[:, 0], V[:, 1]]), width=400, height=240)
    v._ipython_display_()
    assert len(shown) == 2 and shown[0] is v.widget
    bundle, _ = DisplayFormatter().format(shown[1])
    assert "image/png" in bundle
    assert png_pixels(shown[1]).shape == (240, 400, 3)

    shown.clear()
    v.show(static=False)
    assert shown == [v.widget]

    shown.clear()
    demo = interactive_mesh(lambda values: (V, None), F, {"a": (0, 1, 0, 0.1)})
    demo._ipython_display_()
    assert shown[0] is demo.widget and "image/png" in DisplayFormatter().format(shown[1])[0]


def test_the_static_picture_follows_updates(sphere):
    V, F = sphere
    v = MeshViewer(V, F, width=200, height=200)
    before = drawn_mask(png_pixels(v.snapshot()))
    v.update(vertices=V * [1.0, 0.5, 1.0])
    after = drawn_mask(png_pixels(v.snapshot()))
    # The picture keeps the mesh's width and halves its height (render fits the larger extent).
    assert after.any(axis=1).sum() < 0.6 * before.any(axis=1).sum()
    assert after.any(axis=0).sum() == pytest.approx(before.any(axis=0).sum(), rel=0.05)


def test_the_static_picture_of_a_slider_view_states_its_values(sphere, monkeypatch):
    V, F = sphere
    demo = interactive_mesh(lambda values: (V * (1 + values["s"]), None), F, {"s": (0, 1, 0.25, 0.05), "t": (0, 2, 1, 1)},
                            width=300, height=240)
    assert demo.panel.describe() == "s = 0.25, t = 1"
    captions = []
    monkeypatch.setattr(matplotlib.figure.Figure, "text", lambda fig, x, y, s, **kw: captions.append(s))
    demo.snapshot()
    assert captions == ["static picture of the view at s = 0.25, t = 1"]
    monkeypatch.undo()
    # the caption is drawn in its own strip, so the meshes are drawn a little smaller
    captioned, plain = png_pixels(demo.snapshot()), png_pixels(demo.viewer.snapshot())
    assert captioned.shape == plain.shape == (240, 300, 3)
    assert (drawn_mask(captioned[-18:]) != drawn_mask(plain[-18:])).any()
    widest = lambda px: drawn_mask(px[:200]).sum(axis=1).max()           # the sphere's widest row
    assert widest(captioned) < 0.97 * widest(plain)


def test_the_static_picture_shows_the_live_colours(sphere):
    V, F = sphere
    red, blue = np.tile([1.0, 0.0, 0.0], (len(V), 1)), np.tile([0.0, 0.0, 1.0], (len(V), 1))
    v = MeshViewer(np.stack([V, V]), F, colors=np.stack([red, blue]), width=400, height=200)
    pixels = png_pixels(v.snapshot())
    left, right = pixels[:, :200][drawn_mask(pixels[:, :200])], pixels[:, 200:][drawn_mask(pixels[:, 200:])]
    assert len(left) > 1000 and len(right) > 1000
    assert (left[:, 0] > left[:, 2] + 60).mean() > 0.95, "the left mesh is drawn red"
    assert (right[:, 2] > right[:, 0] + 60).mean() > 0.95, "the right mesh is drawn blue"


def test_only_the_viewer_imports_widget_libraries():
    package = Path(viewer_module.__file__).parent
    imports_widgets = re.compile(r"^\s*(from|import)\s+(ipywidgets|pythreejs)\b", re.M)
    others = [path for path in package.rglob("*.py") if path.name != "viewer.py"]
    assert [path.name for path in others if imports_widgets.search(path.read_text())] == []


# ------------------------------------------------------------------------------------------------
# rows and columns of meshes


def test_meshes_in_rows_of_columns_fill_left_to_right_then_downwards(sphere):
    V, F = sphere
    stack = np.stack([V * (1.0 + 0.1 * b) for b in range(5)])
    v = MeshViewer(stack, F, columns=2)
    assert v.columns == 2 and v.width == 640
    placed = stack + v.offsets[:, None, :]
    centres = 0.5 * (placed.min(axis=1) + placed.max(axis=1))
    np.testing.assert_allclose(centres[[0, 2, 4], 0], centres[0, 0])       # the first column
    np.testing.assert_allclose(centres[[1, 3], 0], centres[1, 0])
    assert centres[1, 0] > centres[0, 0]
    assert centres[0, 1] > centres[2, 1] > centres[4, 1], "rows go down the screen"
    np.testing.assert_allclose(np.diff(v.offsets[[0, 2, 4], 1]), -1.15 * 2.8)  # the tallest mesh is 2.8 tall
    with pytest.raises(ValueError, match=r"titles label one row of meshes, got 3 rows of 2"):
        MeshViewer(stack, F, columns=2, titles=list("abcde"))
    with pytest.raises(ValueError, match=r"columns must be an integer in \[1, 5\], got 6"):
        MeshViewer(stack, F, columns=6)


def panels_drawn(pixels, rows, cols):
    """(rows, cols) bool array: whether each cell of the picture has drawn pixels."""
    mask = drawn_mask(pixels)
    h, w = mask.shape
    return np.array([[mask[r * h // rows:(r + 1) * h // rows, c * w // cols:(c + 1) * w // cols].sum() > 200
                      for c in range(cols)] for r in range(rows)])


def test_the_static_picture_of_rows_follows_the_layout(sphere):
    V, F = sphere
    v = MeshViewer(np.stack([V, V, V]), F, columns=2, width=300, height=300)
    assert (panels_drawn(png_pixels(v.snapshot()), 2, 2) == [[True, True], [True, False]]).all()


def test_mesh_grid_places_rows_and_columns_and_labels_them(sphere):
    from dsm_lite.viewer import MeshGrid, mesh_grid
    V, F = sphere
    meshes = np.stack([np.stack([V * [1.0 + 0.2 * c, 1.0 - 0.1 * r, 1.0] for c in range(3)]) for r in range(2)])
    grid = mesh_grid(meshes, F, row_titles=["β = 0", "β = 1"], col_titles=["α = 0", "α = 0.5", "α = 1"],
                     scalars=meshes[..., 2])
    assert isinstance(grid, MeshGrid) and grid.shape == (2, 3) and grid.viewer.columns == 3
    for r in range(2):
        for c in range(3):
            np.testing.assert_array_equal(attributes(grid.viewer, 3 * r + c)["position"].array,
                                          meshes[r, c].astype(np.float32))
    placed = meshes.reshape(6, *V.shape) + grid.viewer.offsets[:, None, :]
    lo, hi = placed.min(axis=1), placed.max(axis=1)
    overlap = ((lo[:, None, :2] < hi[None, :, :2]) & (lo[None, :, :2] < hi[:, None, :2])).all(axis=-1)
    np.testing.assert_array_equal(overlap, np.eye(6, dtype=bool))          # six distinct places
    assert len({tuple(o) for o in grid.viewer.offsets}) == 6
    assert lo[:3, 1].min() > hi[3:, 1].max(), "row 0 above row 1"
    assert (np.diff(0.5 * (lo + hi)[:3, 0]) > 0).all(), "columns left to right"
    texts = [re.sub("<[^>]+>", "", w.value) for w in grid.widget.children[0].children[0].children]
    assert texts[1:] == ["β = 0", "β = 1"]
    columns = grid.widget.children[0].children[1].children[0].children
    assert [re.sub("<[^>]+>", "", w.value) for w in columns] == ["α = 0", "α = 0.5", "α = 1"]
    assert grid.viewer.renderer in grid.widget.children[0].children[1].children
    assert grid.viewer.clim == (meshes[..., 2].min(), meshes[..., 2].max())

    pixels = png_pixels(grid.snapshot())
    assert pixels.shape[1] == pytest.approx(grid.viewer.width, abs=2)
    assert panels_drawn(pixels, 2, 3).all()
    colourful = np.ptp(pixels[drawn_mask(pixels)], axis=1)
    assert np.median(colourful) > 60, "the panels carry the colour map, not grey clay"


def test_mesh_grid_display_and_bad_input(sphere, monkeypatch):
    from dsm_lite.viewer import mesh_grid
    V, F = sphere
    meshes = np.stack([np.stack([V, V])])
    shown = []
    monkeypatch.setattr(viewer_module, "display", shown.append)
    grid = mesh_grid(meshes, F)
    grid._ipython_display_()
    assert shown[0] is grid.widget and "image/png" in DisplayFormatter().format(shown[1])[0]
    assert panels_drawn(png_pixels(shown[1]), 1, 2).all()
    with pytest.raises(ValueError, match=r"meshes must have shape \(R, C, n, 3\)"):
        mesh_grid(np.stack([V, V]), F)
    with pytest.raises(ValueError, match=r"row_titles must have one entry per row \(1\)"):
        mesh_grid(meshes, F, row_titles=["a", "b"])
    with pytest.raises(ValueError, match=r"col_titles must have one entry per col \(2\)"):
        mesh_grid(meshes, F, col_titles="ab")
    with pytest.raises(ValueError, match=r"scalars must have shape \(R, C, n\) = \(1, 2, 162\)"):
        mesh_grid(meshes, F, scalars=V[:, 0])


# ------------------------------------------------------------------------------------------------
# the multi-frequency face editor


@pytest.fixture(scope="module")
def editing_models(tmp_path_factory):
    """A tiny trained DSM model, a copy with its weights scaled (another model on the same
    connectivity), and aligned training and test faces."""
    import copy

    import torch

    from dsm_lite.train import prepare_data

    m, cfg = train_tiny(tmp_path_factory.mktemp("run"))
    other = copy.deepcopy(m)
    with torch.no_grad():
        for p in other.net.parameters():
            p.mul_(1.1)
    data = prepare_data(cfg, m.pipeline, m.representation, features=False)
    return {"one": m, "other": other}, data.meshes["train"], data.meshes["test"]


@pytest.fixture
def demo(editing_models):
    from dsm_lite.editing import FaceEditor
    from dsm_lite.viewer import band_editor
    models, train_meshes, test = editing_models
    editor = FaceEditor(models, test, train_meshes, n_directions=2, face_names=["ann", "bob", "cy", "di"])
    return band_editor(editor, amount_range=2.0, step=0.25)


def counting(monkeypatch, obj, name):
    """Count the calls of ``obj.name`` (still calling it)."""
    calls = []
    original = getattr(obj, name)
    monkeypatch.setattr(obj, name, lambda *args, **kwargs: calls.append(1) or original(*args, **kwargs))
    return calls


def change_colours(demo):
    lo, hi = demo.viewer.clim
    return demo.viewer.cmap(np.clip((demo.editor.change(raw=True) - lo) / (hi - lo), 0, 1))[:, :3]


@pytest.mark.slow
def test_band_editor_shows_the_edit_beside_the_reconstruction(demo):
    from dsm_lite.viewer import CHANGE_CLIM, BandEditor
    editor = demo.editor
    assert isinstance(demo, BandEditor) and demo.viewer.n_meshes == 2
    assert list(demo.sliders) == ["low 1", "low 2", "high 1", "high 2"]
    assert all((s.min, s.max, s.step, s.value) == (-2.0, 2.0, 0.25, 0.0) for s in demo.sliders.values())
    assert demo.sliders["high 2"].description == "high 2"
    assert [label for label, _ in demo.face_menu.options] == ["ann", "bob", "cy", "di"]
    assert demo.model_buttons.options == ("one", "other") and demo.model_buttons.value == "one"
    assert demo.viewer.clim == CHANGE_CLIM and demo.viewer.titles == ["edited", "reconstruction"]
    np.testing.assert_allclose(demo.viewer.vertices, np.stack([editor.positions(), editor.reconstruction()]))
    np.testing.assert_allclose(demo.viewer.colors[1], np.tile(CLAY, (len(editor.start()), 1)), atol=1e-7)
    assert demo.viewer.widget in demo.widget.children and demo.log in demo.widget.children


@pytest.mark.slow
def test_a_slider_moves_the_edited_face_in_place(demo, monkeypatch):
    editor = demo.editor
    position, reconstruction = attributes(demo.viewer, 0)["position"], attributes(demo.viewer, 1)["position"]
    before = reconstruction.array.copy()
    decodes = counting(monkeypatch, editor.model, "decode")
    demo.sliders["low 2"].value = 1.5
    np.testing.assert_array_equal(editor.low, [0.0, 1.5])
    assert len(decodes) == 1
    assert attributes(demo.viewer, 0)["position"] is position
    np.testing.assert_allclose(position.array, editor.positions().astype(np.float32))
    assert np.abs(position.array - before).max() > 1e-5, "the face moved"
    np.testing.assert_array_equal(reconstruction.array, before)
    np.testing.assert_allclose(demo.viewer.colors[0], change_colours(demo), atol=1e-6)
    demo.sliders["high 1"].value = -0.75
    np.testing.assert_array_equal(editor.high, [-0.75, 0.0])
    np.testing.assert_allclose(position.array, editor.positions().astype(np.float32))
    assert len(decodes) == 2


@pytest.mark.slow
def test_reset_zeroes_every_slider_with_one_update(demo, monkeypatch):
    editor = demo.editor
    for name, value in (("low 1", 1.0), ("low 2", -0.5), ("high 2", 2.0)):
        demo.sliders[name].value = value
    positions = counting(monkeypatch, editor, "positions")
    decodes = counting(monkeypatch, editor.model, "decode")
    demo.reset_button.click()
    assert [s.value for s in demo.sliders.values()] == [0.0] * 4
    assert not editor.low.any() and not editor.high.any()
    assert len(positions) == 1, "one update for the reset, none per slider"
    assert decodes == [], "the reconstruction at zero amounts is cached"
    np.testing.assert_allclose(demo.viewer.vertices[0], editor.reconstruction())
    np.testing.assert_allclose(demo.viewer.colors[0], change_colours(demo), atol=1e-6)


@pytest.mark.slow
def test_switching_face_or_model_redraws_both_meshes_and_keeps_the_amounts(demo, monkeypatch):
    editor = demo.editor
    demo.sliders["low 1"].value = 1.0
    attrs = [attributes(demo.viewer, b)["position"] for b in range(2)]
    positions = counting(monkeypatch, editor, "positions")
    for widget, value in ((demo.face_menu, 2), (demo.model_buttons, "other"), (demo.face_menu, 0)):
        previous, updates = demo.viewer.vertices, len(positions)
        widget.value = value
        assert len(positions) == updates + 1, "one update per switch"
        assert (editor.face_index if widget is demo.face_menu else editor.model_name) == value
        np.testing.assert_array_equal(editor.low, [1.0, 0.0])
        assert demo.sliders["low 1"].value == 1.0
        assert [attributes(demo.viewer, b)["position"] for b in range(2)] == attrs
        np.testing.assert_allclose(attrs[0].array, editor.positions().astype(np.float32))
        np.testing.assert_allclose(attrs[1].array, editor.reconstruction().astype(np.float32))
        assert np.abs(demo.viewer.vertices - previous).max(axis=(1, 2)).min() > 1e-5, "both meshes changed"
    np.testing.assert_array_equal(editor.start(), editor.meshes[0])


@pytest.mark.slow
def test_a_failed_switch_puts_the_menu_back_and_reports(demo, monkeypatch):
    def refuse(**choice):
        raise RuntimeError("no such face today")

    monkeypatch.setattr(demo.editor, "select", refuse)
    before = demo.viewer.vertices
    with pytest.raises(RuntimeError, match="no such face today"):
        demo.face_menu.value = 3
    assert demo.face_menu.value == 0 and demo.editor.face_index == 0
    np.testing.assert_array_equal(demo.viewer.vertices, before)


@pytest.mark.slow
def test_displaying_the_editor_outputs_the_widget_then_a_png(demo, monkeypatch):
    shown = []
    monkeypatch.setattr(viewer_module, "display", shown.append)
    demo._ipython_display_()
    assert len(shown) == 2 and shown[0] is demo.widget
    assert "image/png" in DisplayFormatter().format(shown[1])[0]
    assert png_pixels(shown[1]).shape == (demo.viewer.height, demo.viewer.width, 3)
    assert panels_drawn(png_pixels(shown[1]), 1, 2).all()


@pytest.mark.slow
def test_band_editor_refuses_bad_arguments(demo):
    from dsm_lite.viewer import band_editor
    with pytest.raises(ValueError, match=r"editor must be a dsm_lite.editing.FaceEditor, got dict"):
        band_editor({"one": demo.editor.model})
    with pytest.raises(ValueError, match=r"amount_range must be a positive number \(standard deviations\), got 0"):
        band_editor(demo.editor, amount_range=0)
    with pytest.raises(ValueError, match=r"step must be a positive number"):
        band_editor(demo.editor, step=-0.1)


@pytest.mark.slow
def test_the_change_scale_follows_the_meshes_size_and_its_bar_says_so(editing_models):
    import copy
    import dataclasses
    import html

    from dsm_lite.editing import FaceEditor
    from dsm_lite.viewer import CHANGE_CLIM, CHANGE_LABEL, band_editor, change_clim
    models, train_meshes, test = editing_models
    mm = models["one"]
    # the same model for meshes a thousandth the size (mm read as metres): raw = aligned / scale
    metres = copy.copy(mm)
    metres.alignment = dataclasses.replace(mm.alignment, scale=mm.alignment.scale * 1e3)
    assert change_clim(mm) == CHANGE_CLIM                              # the synthetic faces' look, unchanged
    assert change_clim(metres) == pytest.approx((0.0, 5e-3))
    big, small = (band_editor(FaceEditor({"m": m}, test, train_meshes, n_directions=2)) for m in (mm, metres))
    for demo in (big, small):
        demo.sliders["low 1"].value = 1.5
    np.testing.assert_allclose(small.editor.change(raw=True), 1e-3 * big.editor.change(raw=True), rtol=1e-9)
    assert small.viewer.clim == pytest.approx((0.0, 5e-3))
    np.testing.assert_allclose(small.viewer.colors[0], big.viewer.colors[0], atol=1e-6)
    assert len(np.unique(small.viewer.colors[0].round(2), axis=0)) > 5, "the changes take several colours"
    assert ">0.005 " in small.colour_bar.value and ">5 " in big.colour_bar.value
    assert html.escape(CHANGE_LABEL) in small.colour_bar.value and small.colour_bar in small.widget.children
    big.viewer.clim = (0.0, 8.0)                                       # a scale set later: the bar follows
    big.sliders["low 1"].value = 1.0
    assert ">8 " in big.colour_bar.value


@pytest.fixture(scope="module")
def transfer_demo(tmp_path_factory):
    from dsm_lite.transfer import TransferChoice
    from dsm_lite.viewer import transfer_view
    model = train_tiny(tmp_path_factory.mktemp("transfer"))[0]
    return transfer_view(TransferChoice(model, n_people=3, n_expressions=2))


@pytest.mark.slow
def test_transfer_view_shows_the_problem_and_each_answer_by_its_error(transfer_demo, monkeypatch):
    demo = transfer_demo
    choice = demo.choice
    assert demo.problem_viewer.titles[3].startswith("truth") and demo.viewer.titles == list(choice.methods)
    np.testing.assert_allclose(demo.problem_viewer.vertices, choice.inputs())
    clim = demo.viewer.clim
    assert clim[0] == 0.0 and clim[1] == pytest.approx(np.percentile(choice.errors(), 99))
    positions = [attributes(demo.viewer, b)["position"] for b in range(len(choice.methods))]
    select = counting(monkeypatch, choice, "select")
    demo.target_menu.value = 2
    assert len(select) == 1 and choice.target == 2
    assert [attributes(demo.viewer, b)["position"] for b in range(len(choice.methods))] == positions, "updated in place"
    np.testing.assert_allclose(positions[0].array, choice.results["offsets"].astype(np.float32))
    np.testing.assert_allclose(demo.problem_viewer.vertices, choice.inputs())
    assert demo.viewer.clim == clim, "one colour scale for every choice"
    expected = demo.viewer.cmap(np.clip(choice.errors() / clim[1], 0, 1))[..., :3]
    np.testing.assert_allclose(demo.viewer.colors, expected, atol=1e-6)
    assert "offsets" in demo.readout.value and "DAME" in demo.readout.value
    with pytest.raises(ValueError, match="source must be an integer"):
        demo._choose(source=7)
    assert demo.source_menu.value == choice.source == 0, "a refused choice puts the menu back"


@pytest.mark.slow
def test_displaying_the_transfer_view_outputs_the_widget_then_two_pngs(transfer_demo, monkeypatch):
    shown = []
    monkeypatch.setattr(viewer_module, "display", shown.append)
    transfer_demo._ipython_display_()
    assert len(shown) == 3 and shown[0] is transfer_demo.widget
    assert all("image/png" in DisplayFormatter().format(image)[0] for image in shown[1:])


@pytest.mark.slow
def test_the_editors_open_and_save_buttons_take_a_face_in_and_out(editing_models, tmp_path):
    from dsm_lite.editing import FaceEditor
    from dsm_lite.mesh import load_mesh, save_mesh
    from dsm_lite.viewer import band_editor
    models, train_meshes, test = editing_models
    demo = band_editor(FaceEditor(models, test, train_meshes, n_directions=2, face_names=["ann", "bob", "cy", "di"]))
    assert demo.path_box in demo.widget.children[3].children and demo.save_button.description == "Save"
    model = demo.editor.model
    raw = test[2] / model.alignment.scale @ np.eye(3) + [5.0, -3.0, 2.0]        # a face placed somewhere in mm
    demo.path_box.value = str(save_mesh(tmp_path / "scan.obj", raw, model.faces))
    before = demo.viewer.vertices
    demo.open_button.click()
    assert [label for label, _ in demo.face_menu.options][-1] == "scan" and demo.face_menu.value == 4
    assert demo.editor.face_index == 4 and "opened" in demo.file_status.value
    assert np.abs(demo.viewer.vertices - before).max() > 0, "the view shows the opened face"
    demo.sliders["low 1"].value = 1.0
    demo.path_box.value = str(tmp_path / "edited.ply")
    demo.save_button.click()
    V, F = load_mesh(tmp_path / "edited.ply")
    np.testing.assert_array_equal(F, model.faces)
    np.testing.assert_allclose(V, demo.editor.raw_positions(), atol=1e-12)
    assert "saved the edited face to" in demo.file_status.value
    with pytest.raises(FileNotFoundError):           # a button's handler reports into the log; called, it raises
        demo.open(str(tmp_path / "missing.obj"))
    assert len(demo.face_menu.options) == 5 and demo.face_menu.value == 4, "a failed open adds no face"
