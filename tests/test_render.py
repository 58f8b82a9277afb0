"""Tests of dsm_lite.render: shaded static pictures on the Agg backend, checked pixel by pixel."""

import io

import matplotlib

matplotlib.use("Agg")

import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from dsm_lite.datasets import synthetic_faces
from dsm_lite.features import BandPipeline
from dsm_lite.mesh import align
from dsm_lite.render import BACKSIDE, VIEWS, render_grid, render_mesh, render_pipeline, snapshot, view_rotation
from dsm_lite.synthetic import SyntheticFaceModel


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def face():
    m = SyntheticFaceModel(900)
    return m.template, m.faces


def pixels(png):
    """RGB image (h, w, 3) in [0, 1] decoded from PNG bytes."""
    return matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]


def foreground(image):
    return (image < 0.98).any(axis=-1)


def square(z, size=1.0):
    """Two triangles covering [-size, size]^2 at height z, facing +z."""
    V = np.array([[-size, -size, z], [size, -size, z], [size, size, z], [-size, size, z]], float)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_view_rotation_sends_the_camera_direction_to_z():
    rng = np.random.default_rng(0)
    for elev, azim in rng.uniform(-90, 180, (10, 2)):
        R = view_rotation((elev, azim))
        e, a = np.deg2rad([elev, azim])
        camera = np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
        np.testing.assert_allclose(R @ camera, [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(view_rotation("front"), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(view_rotation("left") @ [1, 0, 0], [0, 0, 1], atol=1e-12)


def test_render_mesh_returns_axes_with_one_collection(face):
    V, F = face
    ax = render_mesh(V, F, title="mean")
    assert len(ax.collections) == 1 and not ax.axison
    assert ax.get_title() == "mean" and ax.get_aspect() == 1.0
    flat = render_mesh(V, F, shading="flat")
    assert isinstance(flat.collections[0], PolyCollection)
    assert len(flat.collections[0].get_paths()) == len(F)


def test_render_fills_the_frame_and_leaves_the_background_white(face):
    image = pixels(snapshot(*face))
    mask = foreground(image)
    assert 0.35 < mask.mean() < 0.9
    assert not mask[:4, :4].any() and not mask[-4:, -4:].any()  # corners outside the oval
    assert image[mask].std() > 0.05  # shaded, not one flat colour


def test_scalars_colour_the_mesh(face):
    V, F = face
    plain = pixels(snapshot(V, F))
    coloured = pixels(snapshot(V, F, scalars=V[:, 0], cmap="coolwarm"))
    mask = foreground(coloured)
    left, right = mask.copy(), mask.copy()
    left[:, coloured.shape[1] // 2 :] = False
    right[:, : coloured.shape[1] // 2] = False
    # coolwarm: low x (left) blue, high x (right) red
    assert coloured[left][:, 2].mean() > coloured[left][:, 0].mean() + 0.1
    assert coloured[right][:, 0].mean() > coloured[right][:, 2].mean() + 0.1
    assert np.abs(coloured - plain).mean() > 0.05


def test_clim_and_colorbar(face):
    V, F = face
    ax = render_mesh(V, F, scalars=V[:, 1], clim=(-10, 10), colorbar=True)
    assert len(ax.figure.axes) == 2 and ax.figure.axes[1].get_ylabel() == ""
    labelled = render_mesh(V, F, scalars=V[:, 1], colorbar="height (mm)")
    assert labelled.figure.axes[1].get_ylabel() == "height (mm)"
    grid = render_grid(np.stack([V, V]), F, scalars=np.stack([V[:, 1]] * 2), colorbar="height (mm)")
    assert [a.get_ylabel() for a in grid.axes if a.get_ylabel()] == ["height (mm)"]
    # with every value far above clim the whole face takes the colour map's top colour
    top = pixels(snapshot(V, F, scalars=np.full(len(V), 50.0), clim=(-10, 10), cmap="Reds"))
    assert top[foreground(top)][:, 0].mean() > 2 * top[foreground(top)][:, 2].mean()


def test_nearer_triangles_hide_farther_ones_whatever_their_order():
    far, F = square(0.0)
    near, _ = square(1.0, size=0.5)
    V = np.concatenate([far, near])
    scalars = np.r_[np.zeros(4), np.ones(4)]
    for faces in (np.r_[F, F + 4], np.r_[F + 4, F]):
        image = pixels(snapshot(V, faces, scalars=scalars, cmap="coolwarm", size=(100, 100)))
        centre, edge = image[50, 50], image[50, 8]
        assert centre[0] > centre[2] + 0.2  # the near square's red
        assert edge[2] > edge[0] + 0.2  # the far square's blue around it


def test_rotating_the_mesh_by_180_degrees_shows_its_back(face):
    V, F = face
    turned = V @ Rotation.from_euler("y", 180, degrees=True).as_matrix().T
    front = pixels(snapshot(V, F))
    back_of_turned = pixels(snapshot(turned, F))
    back_view = pixels(snapshot(V, F, view="back"))
    np.testing.assert_allclose(back_of_turned, back_view, atol=2 / 255)
    # seen from behind, the open face shows its backside colour (blue-grey), not clay
    seen = back_view[foreground(back_view)].mean(axis=0)
    assert seen[2] > seen[0] and BACKSIDE[2] > BACKSIDE[0]
    clay = front[foreground(front)].mean(axis=0)
    assert clay[0] > clay[2]


def test_light_from_the_left_brightens_the_left_side():
    # a hemisphere facing the camera
    u, v = np.meshgrid(np.linspace(-0.95, 0.95, 25), np.linspace(-0.95, 0.95, 25))
    keep = u**2 + v**2 < 0.9
    xy = np.column_stack([u[keep], v[keep]])
    F = Delaunay(xy).simplices
    a, b, c = (xy[F[:, i]] for i in range(3))
    ccw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) > 0
    F[~ccw] = F[~ccw][:, [0, 2, 1]]
    V = np.column_stack([xy, np.sqrt(1 - (xy**2).sum(1))])
    image = pixels(snapshot(V, F, light=(-1, 0, 0.3), size=(100, 100))).mean(axis=-1)
    assert image[50, 30] > image[50, 70] + 0.2


def test_edge_color_draws_the_triangulation_as_a_wireframe(face):
    V, F = face
    ax = render_mesh(V, F, shading="flat", edge_color="black", edge_width=0.4)
    collection = ax.collections[-1]
    np.testing.assert_allclose(collection.get_edgecolor(), [[0, 0, 0, 1]])
    plain = render_mesh(V, F, shading="flat").collections[-1]
    assert len(plain.get_edgecolor()) == len(F)  # each outline in its own face colour
    with pytest.raises(ValueError, match="edge_color needs shading='flat'"):
        render_mesh(V, F, edge_color="black")


def test_render_grid_draws_at_one_scale(face):
    V, F = face
    Vs = np.stack([V, 0.5 * V, V + 100.0])
    fig = render_grid(Vs, F, ncols=2, titles=["a", "b", "c"])
    drawn = [ax for ax in fig.axes if ax.collections]
    assert len(drawn) == 3 and len(fig.axes) == 4
    spans = {round(np.diff(ax.get_xlim())[0], 9) for ax in drawn}
    assert len(spans) == 1  # the half-size face is drawn half as big, not stretched
    assert [ax.get_title() for ax in drawn] == ["a", "b", "c"]
    coloured = render_grid(Vs, F, scalars=Vs[..., 2], colorbar=True)
    assert len(coloured.axes) == 4
    constant = render_grid(Vs, F, scalars=np.ones(Vs.shape[:2]))  # a flat field still draws
    assert len([ax for ax in constant.axes if ax.collections]) == 3


def test_snapshot_is_a_png_of_the_requested_size(face):
    png = snapshot(*face, size=(200, 150))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert pixels(png).shape == (150, 200, 3)
    assert plt.get_fignums() == []  # no pyplot figure left behind


def test_every_named_view_renders(face):
    for view in VIEWS:
        assert foreground(pixels(snapshot(*face, view=view, size=(64, 64)))).any(), view


@pytest.mark.parametrize("kwargs, match", [
    ({"V": np.zeros((4, 2))}, r"shape \(n, 3\)"),
    ({"V": np.zeros((2, 4, 3))}, "one mesh at a time"),
    ({"F": np.array([[0, 1, 9]])}, "outside"),
    ({"scalars": np.zeros(3)}, "one value per vertex"),
    ({"view": "sideways"}, "unknown view"),
    ({"view": (1, 2, 3)}, "elev, azim"),
    ({"clim": (1, 0)}, "vmin < vmax"),
    ({"light": (0, 0, 0)}, "non-zero 3-vector"),
    ({"shading": "phong"}, "smooth"),
    ({"span": -1.0}, "span"),
    ({"scalars": np.zeros(4), "cmap": "no-such-map"}, "cmap must be a matplotlib colormap or its name, got 'no-such-map'"),
])
def test_render_mesh_rejects_bad_input(kwargs, match):
    V, F = square(0.0)
    args = {"V": V, "F": F, **kwargs}
    with pytest.raises(ValueError, match=match):
        render_mesh(args.pop("V"), args.pop("F"), **args)


def test_grid_and_snapshot_reject_bad_input(face):
    V, F = face
    with pytest.raises(ValueError, match=r"stack of meshes"):
        render_grid(V, F)
    with pytest.raises(ValueError, match="one entry per mesh"):
        render_grid(np.stack([V, V]), F, titles=["only one"])
    with pytest.raises(ValueError, match="scalars must have shape"):
        render_grid(np.stack([V, V]), F, scalars=np.zeros(len(V)))
    with pytest.raises(ValueError, match="ncols"):
        render_grid(np.stack([V, V]), F, ncols=0)
    with pytest.raises(ValueError, match="at least 16"):
        snapshot(V, F, size=(4, 4))


def test_zoomed_render_stays_inside_its_axes(face):
    fig = plt.figure(figsize=(4, 4), dpi=50)
    ax = fig.add_axes((0.25, 0.25, 0.5, 0.5))
    render_mesh(*face, ax=ax)
    ax.set_xlim(-10, 10)
    ax.set_ylim(-10, 10)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0
    inside = foreground(image[55:145, 55:145])
    assert inside.all()  # the close-up is covered by the face ...
    image[50:150, 50:150] = 1.0
    assert not foreground(image).any()  # ... and nothing spills over the axes' edges


@pytest.fixture(scope="module")
def pipeline_case():
    """A pipeline fitted on 12 small faces, a held-out face, a stand-in reconstruction, two codes."""
    ds = synthetic_faces(n_meshes=15, n_expressions=1, n_vertices=600, seed=0)
    P, _ = align(ds.vertices)
    pipe = BandPipeline.fit(P[:12], ds.faces, k=20, refine=0)
    rng = np.random.default_rng(0)
    rebuilt = P[12] + 1e-3 * rng.standard_normal(P[12].shape)
    codes = rng.standard_normal((8, 4)), 0.01 * rng.standard_normal((8, 4))
    return pipe, P[12], rebuilt, codes


def test_render_pipeline_draws_the_bands_features_and_codes_it_is_given(pipeline_case):
    pipe, face, rebuilt, codes = pipeline_case
    fig = render_pipeline(pipe, face, rebuilt, codes, exaggerate=5)
    titles = [ax.get_title() for ax in fig.axes]
    assert len(fig.axes) == 10 and titles[0] == "a face $P$" and titles[1] == "rebuilt $P'$"
    images = [ax.images[0] for ax in fig.axes if ax.images]
    assert len(images) == 2
    for image, z in zip(images, codes):                     # each code as drawn, on its own symmetric scale
        assert np.array_equal(image.get_array(), z) and np.isclose(image.norm.vmax, np.abs(z).max())
        assert image.norm.vmin == -image.norm.vmax
    # every mesh panel draws the mesh it names: the high bands exaggerated about the mean
    (low, high), (low_out, high_out) = pipe.split(face), pipe.split(rebuilt)
    lift = lambda band: pipe.mean + 5 * (band - pipe.mean)
    expected = {"a face $P$": face, "rebuilt $P'$": rebuilt, "low band": low, "high band, deviation ×5": lift(high),
                "low band of $P'$": low_out, "high band of $P'$, deviation ×5": lift(high_out),
                "$F_\\mathrm{low}$: standardised $z$": pipe.mean}
    for title, V in expected.items():
        drawn = fig.axes[titles.index(title)].collections[-1]._triangles.reshape(-1, 2)
        np.testing.assert_allclose([drawn.min(axis=0), drawn.max(axis=0)],
                                   [V[:, :2].min(axis=0), V[:, :2].max(axis=0)], atol=1e-12)
    assert sum(isinstance(a, matplotlib.patches.FancyArrowPatch) for a in fig.artists) == 11


def test_the_bands_of_a_reconstruction_are_its_decoded_bands(pipeline_case):
    # render_pipeline draws the bands of P' as the decoders' bands: with X^2 = X, the low band of
    # P' = X P'_low + (I - X) P'_high is the low band of P'_low, its high band that of P'_high
    pipe, face, _, _ = pipeline_case
    rng = np.random.default_rng(1)
    F_low, F_high = (F + 0.05 * rng.standard_normal(F.shape) for F in pipe.encode(face))
    P_low, P_high = pipe.decode_low(F_low), pipe.decode_high(F_high)
    rebuilt = pipe.decode(F_low, F_high)
    np.testing.assert_allclose(pipe.split(rebuilt)[0], pipe.split(P_low)[0], atol=1e-12)
    np.testing.assert_allclose(pipe.split(rebuilt)[1], pipe.split(P_high)[1], atol=1e-12)
    assert np.abs(pipe.split(P_low)[1] - pipe.mean).max() > 1e-4          # P'_low itself has a high band


@pytest.mark.parametrize("change, match", [
    (dict(face=np.zeros((10, 3))), "face must be one mesh of shape"),
    (dict(face=np.full((600, 3), np.nan)), "face must be finite"),
    (dict(rebuilt=np.zeros((2, 600, 3))), "rebuilt must be one mesh of shape"),
    (dict(codes=(np.zeros((8, 4)),)), "codes must be a pair"),
    (dict(codes=(np.zeros((8, 4)), np.zeros((8, 3)))), "codes must be two .* arrays of one shape"),
    (dict(codes=(np.zeros((8, 4)), np.full((8, 4), np.nan))), r"z_high must be finite, got nan at \[0, 0\]"),
    (dict(exaggerate=0), "exaggerate must be a finite positive number, got 0"),
    (dict(exaggerate=True), "exaggerate must be a finite positive number, got True"),
    (dict(exaggerate="3"), "exaggerate must be a finite positive number, got '3'"),
    (dict(exaggerate=np.inf), "exaggerate must be a finite positive number, got inf"),
    (dict(panel_size=-1.0), "panel_size must be a finite positive number, got -1.0"),
])
def test_render_pipeline_rejects_bad_input(pipeline_case, change, match):
    pipe, face, rebuilt, codes = pipeline_case
    args = dict(face=face, rebuilt=rebuilt, codes=codes) | change
    options = {key: args.pop(key) for key in ("exaggerate", "panel_size") if key in args}
    with pytest.raises(ValueError, match=match):
        render_pipeline(pipe, args["face"], args["rebuilt"], args["codes"], **options)
