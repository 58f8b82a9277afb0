"""The 3D views work where readers use them: JupyterLab in a real (headless) Chromium.

A notebook written here is run from Lab's Run menu; the pythreejs canvases must show WebGL drawings,
dragging a slider must reshape the mesh through a kernel round trip, and the saved notebook must
keep a static ``image/png`` beside each live view.  For the editing notebooks (05, 07) a probe cell
appended to the copy that Lab runs is run again after a slider move, to read from the kernel what the
move did to the mesh's bands.  Skipped when Chromium is missing, unless ``DSM_REQUIRE_BROWSER=1``.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest
from PIL import Image
from browser_util import (  # noqa: F401 -- browser, jupyter_lab and lab_page are fixtures
    browser,
    cell_output_text,
    changed_fraction,
    drag_slider,
    drawn_fraction,
    element_pixels,
    find_slider,
    jupyter_lab,
    lab_page,
    poll,
    press_slider,
    rerun_cell,
    run_notebook_in_lab,
    screenshot_on_failure,
    slider_readout,
    wait_for_change,
    wait_for_drawing,
    widget_canvases,
)

WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"

DEMO_CELLS = [
    """\
import numpy as np
import trimesh
from dsm_lite.viewer import MeshViewer, interactive_mesh

sphere = trimesh.creation.icosphere(subdivisions=3)
V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)""",
    """\
MeshViewer(np.stack([V, V * [1.4, 0.8, 1.0]]), F, scalars=np.stack([V[:, 1], V[:, 0]]),
           titles=["sphere", "ellipsoid"])""",
    """\
def stretch(values):
    W = V * [1.0 + values["stretch"], 1.0, 1.0]
    return W, W[:, 0]

demo = interactive_mesh(stretch, F, {"stretch": (0.0, 1.0, 0.0, 0.05)})
demo""",
]


def write_notebook(path, sources):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}
    nb.cells = [nbformat.v4.new_code_cell(source) for source in sources]
    nbformat.write(nb, path)


def drawn_width(pixels, tol=12):
    """Number of pixel columns holding some drawing (not the background colour)."""
    background = pixels[0, 0].astype(np.int16)
    drawn = (np.abs(pixels.astype(np.int16) - background) > tol).any(axis=-1)
    return int(drawn.any(axis=0).sum())


@pytest.mark.slow
def test_pythreejs_lab_extension_is_installed():
    listing = subprocess.run(
        [sys.executable, "-m", "jupyter", "labextension", "list"], capture_output=True, text=True, timeout=60
    )
    text = listing.stdout + listing.stderr
    line = next((row for row in text.splitlines() if "jupyter-threejs" in row), None)
    assert line is not None, text
    assert "enabled" in line and "OK" in line, line


@pytest.mark.browser
@pytest.mark.slow
def test_views_draw_and_a_slider_reshapes_the_mesh_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    notebook = jupyter_lab.root_dir / "viewer_demo.ipynb"
    write_notebook(notebook, DEMO_CELLS)
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        run = run_notebook_in_lab(page, jupyter_lab.base_url, jupyter_lab.token, notebook.name)
        assert run["prompts"] == ["[1]:", "[2]:", "[3]:"]
        config = json.loads(page.locator("#jupyter-config-data").text_content())
        assert "jupyter-threejs" in {ext["name"] for ext in config["federated_extensions"]}, (
            "Lab did not load pythreejs's extension"
        )

        canvases = widget_canvases(page, expected=2)
        assert canvases.count() == 2, "one canvas per Renderer: the pair and the slider demo"
        pair, demo = canvases.nth(0), canvases.nth(1)
        pair_before = wait_for_drawing(pair)
        demo_before = wait_for_drawing(demo)
        half = pair_before.shape[1] // 2
        assert drawn_fraction(pair_before[:, :half]) > 0.05 and drawn_fraction(pair_before[:, half:]) > 0.05, (
            "both meshes of the pair are drawn, side by side"
        )

        readout = drag_slider(page, "stretch", 0.5)
        assert 0.3 <= float(readout) <= 0.7, readout
        stretched = wait_for_change(demo, demo_before, min_fraction=0.05)
        # The callback ran in the kernel and the new positions reached three.js: x grew by ~1.5.
        poll(
            lambda: drawn_width(element_pixels(demo)) > 1.3 * drawn_width(demo_before),
            20,
            "the sphere to be drawn wider after the drag",
        )
        assert changed_fraction(pair_before, element_pixels(pair)) < 0.005, "the other view must not change"

        # Keyboard: back to the start value, and the picture comes back.
        assert float(press_slider(page, "stretch", "Home")) == 0.0
        wait_for_change(demo, stretched, min_fraction=0.05)
        poll(
            lambda: changed_fraction(demo_before, element_pixels(demo)) < 0.01,
            20,
            "the original picture to come back at stretch = 0",
        )

        # What is saved is what a reader without a kernel sees: a PNG beside each live view.
        page.locator(".lm-MenuBar-itemLabel", has_text="File").first.click()
        page.locator(".lm-Menu-itemLabel").get_by_text("Save Notebook", exact=True).click()

        def saved_outputs():
            try:
                cells = json.loads(notebook.read_text())["cells"]
            except json.JSONDecodeError:   # read while Lab was still writing it: look again
                return None
            outputs = [[list(o.get("data", {})) for o in c.get("outputs", [])] for c in cells]
            return outputs if any(outputs) else None

        outputs = poll(saved_outputs, 20, "the notebook to be saved with its outputs")
        for cell in (1, 2):
            kinds = outputs[cell]
            assert any(WIDGET_VIEW in data for data in kinds), kinds
            assert any("image/png" in data for data in kinds), kinds


NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _local(statement):
    """Names a statement binds for its own use: loop and ``with`` targets, comprehension variables,
    the arguments and body names of functions and lambdas."""
    out = set()
    for n in ast.walk(statement):
        targets = []
        if isinstance(n, (ast.For, ast.comprehension)):
            targets = [n.target]
        elif isinstance(n, ast.withitem) and n.optional_vars is not None:
            targets = [n.optional_vars]
        elif isinstance(n, (ast.FunctionDef, ast.Lambda)):
            out |= {a.arg for a in ast.walk(n.args) if isinstance(a, ast.arg)}
            if isinstance(n, ast.FunctionDef):
                targets = [t for stmt in n.body for t in ast.walk(stmt) if isinstance(t, ast.Name)
                           and isinstance(t.ctx, ast.Store)]
        out |= {t.id for target in targets for t in ast.walk(target) if isinstance(t, ast.Name)}
    return out


def _bound(statement):
    """Names a statement leaves bound in the notebook's namespace (comprehension variables and
    function locals are not)."""
    out = set()
    for n in ast.walk(statement):
        if isinstance(n, ast.Name) and isinstance(n.ctx, (ast.Store, ast.Del)):
            out.add(n.id)
        elif isinstance(n, (ast.Import, ast.ImportFrom)):
            out |= {(a.asname or a.name).split(".")[0] for a in n.names}
        elif isinstance(n, (ast.FunctionDef, ast.ClassDef)):
            out.add(n.name)
    inner = set()
    for n in ast.walk(statement):
        if isinstance(n, ast.comprehension):
            inner |= {t.id for t in ast.walk(n.target) if isinstance(t, ast.Name)}
        elif isinstance(n, ast.FunctionDef):
            inner |= {t.id for stmt in n.body for t in ast.walk(stmt) if isinstance(t, ast.Name)
                      and isinstance(t.ctx, ast.Store)}
    return out - inner


def _names(source):
    """(names a code cell defines, names it reads from earlier cells), by its syntax tree, statement
    by statement: a name the cell bound before reading it is its own. ``%time`` lines count as
    their statement, other IPython magics as nothing.

    A name stored into (``d[k] = v``, ``obj.x = v``) counts as read and defined: the cell changes an
    object an earlier cell made. What a method call changes is not seen, and a cell that binds no
    name (a print, a plot) is never needed by another.
    """
    lines = [line.lstrip()[len("%time "):] if line.lstrip().startswith("%time ")
             else "pass" if line.lstrip().startswith(("%", "!")) else line for line in source.split("\n")]
    defined, read = set(), set()
    for statement in ast.parse("\n".join(lines)).body:
        loads = {n.id for n in ast.walk(statement) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
        changed = set()
        for n in ast.walk(statement):
            if isinstance(n, (ast.Subscript, ast.Attribute)) and isinstance(n.ctx, ast.Store):
                while isinstance(n, (ast.Subscript, ast.Attribute)):
                    n = n.value
                if isinstance(n, ast.Name):
                    changed.add(n.id)
        read |= (loads | changed) - defined - _local(statement)
        defined |= _bound(statement) | changed
    return defined, read


def cells_for_live_views(nb, extra_cells=()):
    """A copy of notebook ``nb`` with the code cells its live views need, and ``extra_cells`` appended.

    Kept: the first code cell (the set-up), every cell whose stored outputs hold a widget view, the
    extra cells, and, transitively, the latest earlier cell that defines each name a kept cell reads;
    markdown cells stay as they are. What a live view needs runs in Lab as it runs in the notebook;
    the rest of the lesson (training runs, tables) is nbval's to execute, once.
    """
    nb = nbformat.from_dict(json.loads(json.dumps(nb)))
    nb.cells += [nbformat.v4.new_code_cell(source) for source in extra_cells]
    code = [i for i, c in enumerate(nb.cells) if c.cell_type == "code"]
    names = {i: _names(nb.cells[i].source) for i in code}
    wanted = [code[0]] + [i for i in code if any(WIDGET_VIEW in o.get("data", {}) for o in nb.cells[i].get("outputs", []))]
    wanted += code[len(code) - len(extra_cells):] if extra_cells else []
    keep, todo = set(), list(wanted)
    while todo:
        i = todo.pop()
        if i in keep:
            continue
        keep.add(i)
        for name in names[i][1]:
            earlier = [j for j in code if j < i and name in names[j][0]]
            if earlier:
                todo.append(earlier[-1])
    nb.cells = [c for i, c in enumerate(nb.cells) if c.cell_type != "code" or i in keep]
    return nb


def run_project_notebook(page, lab, name, n_views, timeout, extra_cells=()):
    """Copy the cells of ``notebooks/<name>`` that its live views need into the server's root, run
    them in Lab, return the live views.

    ``extra_cells`` are code cells appended to the copy (probes the test runs again later; the
    project's notebook itself is not touched); see :func:`cells_for_live_views` for what is kept.
    Each returned canvas has been scrolled into view and has drawn: element screenshots only see
    what is scrolled into view, and a canvas may need a frame to draw after being shown.
    """
    nbformat.write(cells_for_live_views(nbformat.read(NOTEBOOKS / name, as_version=4), extra_cells),
                   lab.root_dir / name)
    run_notebook_in_lab(page, lab.base_url, lab.token, name, timeout=timeout)
    canvases = widget_canvases(page, expected=n_views)
    assert canvases.count() == n_views, f"{name} should have {n_views} live views"
    views = [canvases.nth(i) for i in range(n_views)]
    for view in views:
        view.scroll_into_view_if_needed()
        wait_for_drawing(view, min_fraction=0.2)
    return views


def move_slider(page, label, view, fraction=None, key=None):
    """Drag the slider ``label`` by ``fraction`` of its track (or press ``key`` on it), then
    scroll ``view`` back into sight; returns the slider's readout as a float."""
    find_slider(page, label).scroll_into_view_if_needed()
    readout = drag_slider(page, label, fraction) if key is None else press_slider(page, label, key)
    view.scroll_into_view_if_needed()
    return float(readout)


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_00_factor_sliders_reshape_the_face_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        template_view, demo = run_project_notebook(page, jupyter_lab, "00_synthetic_faces.ipynb", 2, timeout=180)
        template_view.scroll_into_view_if_needed()
        template_before = element_pixels(template_view)
        demo.scroll_into_view_if_needed()
        demo_before = element_pixels(demo)

        readout = move_slider(page, "face_width", demo, fraction=0.4)
        assert 1.5 <= readout <= 3.0, readout
        wait_for_change(demo, demo_before, min_fraction=0.05)
        poll(
            lambda: drawn_width(element_pixels(demo)) > 1.04 * drawn_width(demo_before),
            20,
            "the face to be drawn wider after raising face_width",
        )
        # Scrolled back into view, the canvas may need a frame to redraw; then it must be as before.
        template_view.scroll_into_view_if_needed()
        poll(
            lambda: changed_fraction(template_before, element_pixels(template_view)) < 0.005,
            20,
            "the template view to show the unchanged template face",
        )


def drawn(pixels, tol=12):
    """The pixels (k, 3) as int16 that differ from the background (the top-left pixel's colour)."""
    rgb = pixels.astype(np.int16)
    return rgb[(np.abs(rgb - rgb[0, 0]) > tol).any(axis=-1)]


def red_fraction(pixels):
    """Fraction of the drawn (non-background) pixels that are clearly red rather than blue or white."""
    rgb = drawn(pixels)
    return float((rgb[:, 0] > rgb[:, 2] + 30).mean())


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_01_eigenvector_slider_recolours_the_face_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        (demo,) = run_project_notebook(page, jupyter_lab, "01_laplacian_eigenbases.ipynb", 1, timeout=240)
        before = element_pixels(demo)
        assert 0.2 < red_fraction(before) < 0.8, "u_6 is positive on some of the face and negative elsewhere"

        readout = move_slider(page, "eigenvector", demo, fraction=0.3)
        assert 40 <= readout <= 150, readout
        higher = wait_for_change(demo, before, min_fraction=0.05)

        # Home is eigenvector 0, the constant: the whole face turns the top colour of the map.
        assert move_slider(page, "eigenvector", demo, key="Home") == 0.0
        wait_for_change(demo, higher, min_fraction=0.05)
        poll(lambda: red_fraction(element_pixels(demo)) > 0.97, 20, "the constant eigenvector to paint the face red")


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_02_k_slider_resplits_the_bands_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # The one live view: [face, low band, high band ×10].
        (view,) = run_project_notebook(page, jupyter_lab, "02_band_splitting.ipynb", 1, timeout=180)
        before = element_pixels(view)
        third = before.shape[1] // 3
        face, low, high = (slice(j * third, (j + 1) * third) for j in range(3))

        readout = move_slider(page, "k", view, fraction=-0.25)  # from k = 140 on a track of 4..500
        assert 4 <= readout <= 60, readout
        after = wait_for_change(view, before, min_fraction=0.02)
        # The split moved, the face did not. The low band only loses its finer shading (measured
        # 6 % of its pixels change by more than 4 levels); the high band ×10 gains the broad shape.
        assert changed_fraction(before[:, low], after[:, low], tol=4) > 0.02, "the low band must lose detail"
        assert changed_fraction(before[:, high], after[:, high]) > 0.05, "the high band must gain the broad shape"
        poll(
            lambda: changed_fraction(before[:, face], element_pixels(view)[:, face]) < 0.005,
            20,
            "the face itself to stay as it was",
        )

        # Keyboard: back up to the largest split, where the high band is nearly the mean face.
        assert move_slider(page, "k", view, key="End") == 500.0
        at_500 = wait_for_change(view, after, min_fraction=0.02)
        assert changed_fraction(before[:, face], at_500[:, face]) < 0.005


def brightness(pixels):
    """Mean grey level (0-255) of the drawn (non-background) pixels."""
    return float(drawn(pixels).mean())


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_03_refine_and_noise_sliders_redraw_the_damage_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # The one live view: a test face's decoded high band (deviation ×10), coloured by its DAME
        # against the clean band through magma_r, so light is little damage and dark is much.
        (view,) = run_project_notebook(page, jupyter_lab, "03_dr_features.ipynb", 1, timeout=420)
        before = element_pixels(view)

        # Exact features (sigma = 0), eight refinement steps: the plain decode's damage along the
        # wrinkles fades. (Measured on the static renders: mean grey level 153 -> 183.)
        assert move_slider(page, "refine", view, key="End") == 8.0
        wait_for_change(view, before, min_fraction=0.02)

        def lighter():
            pixels = element_pixels(view)
            return (pixels,) if brightness(pixels) > brightness(before) + 10 else None  # a tuple: truthy

        (refined,) = poll(lighter, 30, "the face to lighten as refinement removes the damage")

        # Noise on top of eight steps: every step restores noise, and the damage darkens the whole
        # face (static renders: 183 -> 84 at sigma = 0.021).
        readout = move_slider(page, "sigma", view, fraction=0.7)  # track 0 .. 0.03
        assert 0.015 <= readout <= 0.03, readout
        wait_for_change(view, refined, min_fraction=0.05)
        poll(
            lambda: brightness(element_pixels(view)) < brightness(refined) - 40,
            30,
            "the face to darken under noise",
        )


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_04_face_slider_shows_another_reconstruction_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # The one live view: [test face, the shipped DSM model's reconstruction, its DAME map].
        (view,) = run_project_notebook(page, jupyter_lab, "04_vgae_training.ipynb", 1, timeout=480)
        before = element_pixels(view)
        third = before.shape[1] // 3
        assert all(drawn_fraction(before[:, j * third:(j + 1) * third]) > 0.05 for j in range(3))
        readout = move_slider(page, "face", view, fraction=0.5)   # track 0 .. 99
        assert 30 <= readout <= 70, readout
        wait_for_change(view, before, min_fraction=0.02)


#: A probe cell appended to a project notebook's copy: defines ``_band_probe(basis, change, **state)``,
#: which prints one line "PROBE {json}" with the high band's share of ``change`` (n, 3) in
#: mass-weighted norms, ||X_high||_M / ||X||_M with X_high from ``basis.split``, its norm and ``state``.
BAND_PROBE = """\
import json as _json
import numpy as _np


def _band_probe(basis, change, **state):
    norm = lambda X: float(_np.sqrt(_np.einsum("nc,n,nc->", X, basis.mass, X)))
    _, high = basis.split(change)
    share = norm(high) / norm(change) if norm(change) > 0 else float("nan")
    print("PROBE " + _json.dumps({"high_share": share, "change": norm(change), **state}))
"""


def read_probe(text):
    """The state a :data:`BAND_PROBE` call printed, from the text of its cell's outputs."""
    lines = [line for line in text.splitlines() if line.startswith("PROBE ")]
    assert len(lines) == 1, f"expected one PROBE line in the probe cell's output, got:\n{text}"
    return json.loads(lines[0][len("PROBE "):])


def keep_picture(pixels, path):
    """Save a canvas's pixels (h, w, 3) as a PNG beside the test's other files (its tmp_path)."""
    Image.fromarray(pixels).save(path)


def grey_spread(pixels):
    """Standard deviation of the grey level over the drawn pixels: 0 for a flat silhouette."""
    return float(drawn(pixels).mean(axis=1).std())


def hue_spread(pixels):
    """Spread of the drawn pixels' chromaticity rgb / (r + g + b): shading scales a colour and keeps
    it, so a mesh in one colour has a small spread and one painted through a colour map a large one."""
    rgb = drawn(pixels).astype(np.float64) + 1.0
    return float(np.linalg.norm((rgb / rgb.sum(axis=1, keepdims=True)).std(axis=0)))


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_05_low_band_slider_moves_the_shape_not_the_detail_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    probe = BAND_PROBE + (
        "\n\n_band_probe(editor.model.basis, editor.positions() - editor.reconstruction(),\n"
        "            low=editor.low.tolist(), high=editor.high.tolist())"
    )
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # The one live view (section 6): [edited face coloured by its change in mm, reconstruction
        # in clay], with the notebook's own edit of low 1 = +2 std already applied.
        (view,) = run_project_notebook(
            page, jupyter_lab, "05_multifrequency_editing.ipynb", 1, timeout=600, extra_cells=[probe]
        )
        before = element_pixels(view)
        keep_picture(before, tmp_path / "05_low1_at_+2.png")
        half = before.shape[1] // 2
        edited, clay = before[:, :half], before[:, half:]
        assert drawn_fraction(edited) > 0.05 and drawn_fraction(clay) > 0.05, "both faces are drawn"
        print(f"05 before: grey spread of the clay face {grey_spread(clay):.1f}; hue spread of the "
              f"edited face {hue_spread(edited):.3f}, of the clay face {hue_spread(clay):.3f}")
        assert grey_spread(clay) > 8, "the reconstruction is shaded, not a flat silhouette"
        assert hue_spread(edited) > 2 * hue_spread(clay), "the edited face is painted by its change, the other in clay"
        assert float(slider_readout(page, "low 1")) == 2.0, "the slider shows the notebook's edit"
        start = read_probe(cell_output_text(page, -1))
        assert start["low"] == [2.0, 0.0, 0.0] and start["high"] == [0.0, 0.0, 0.0], start
        assert start["high_share"] < 0.1, start

        # Home: low 1 from +2 to -3 std, one move, one decode in the kernel.
        assert move_slider(page, "low 1", view, key="Home") == -3.0
        wait_for_change(view, before, min_fraction=0.02)
        poll(
            lambda: changed_fraction(clay, element_pixels(view)[:, half:]) < 0.005,
            20,
            "the reconstruction to stay as it was",
        )

        # The probe, run again after the move: the kernel's editor saw it, and the change from the
        # reconstruction is almost all low band (notebook 05, section 3: about 1-2 % for 2 std).
        state = read_probe(rerun_cell(page, -1, timeout=120))
        print(f"05 probe: before the move {start}; after {state}")
        assert state["low"] == [-3.0, 0.0, 0.0] and state["high"] == [0.0, 0.0, 0.0], state
        assert state["change"] > 0
        assert state["high_share"] < 0.1, f"the high band's share of a low-band edit: {state['high_share']:.3f}"
        view.scroll_into_view_if_needed()
        keep_picture(wait_for_drawing(view, min_fraction=0.2), tmp_path / "05_low1_at_-3.png")


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_07_beta_slider_mixes_the_shape_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    # The change is measured from the face shown at the end of the run (the probe's first call).
    probe = BAND_PROBE + (
        "\n\nif \"_shown_at_start\" not in globals():\n"
        "    _shown_at_start = mixer.viewer.vertices[0]\n"
        "_band_probe(basis, mixer.viewer.vertices[0] - _shown_at_start,\n"
        "            beta=mixer.panel.values[\"beta (low band)\"], alpha=mixer.panel.values[\"alpha (high band)\"])"
    )
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # Two live views: section 1's 3 x 3 grid Z(alpha, beta) (rows beta, columns alpha) and the
        # one face Z(alpha, beta) under its two sliders, left by the notebook at beta = 0.5, alpha = 0.
        grid, view = run_project_notebook(
            page, jupyter_lab, "07_interpolation_and_conditioning.ipynb", 2, timeout=900, extra_cells=[probe]
        )
        grid.scroll_into_view_if_needed()
        grid_before = element_pixels(grid)
        keep_picture(grid_before, tmp_path / "07_grid.png")
        h, w = grid_before.shape[0] // 3, grid_before.shape[1] // 3
        tiles = [[drawn_fraction(grid_before[r * h:(r + 1) * h, c * w:(c + 1) * w]) for c in range(3)]
                 for r in range(3)]
        print(f"07 grid: drawn fraction per tile {np.round(tiles, 2).tolist()}")
        assert min(min(row) for row in tiles) > 0.05, f"all nine faces of the grid are drawn: {tiles}"
        assert grey_spread(grid_before) > 8, "the grid's faces are shaded"

        view.scroll_into_view_if_needed()
        before = element_pixels(view)
        keep_picture(before, tmp_path / "07_beta_0.5.png")
        assert grey_spread(before) > 8, "the face is shaded, not a flat silhouette"
        assert float(slider_readout(page, "beta (low band)")) == 0.5, "the slider shows the notebook's setting"
        start = read_probe(cell_output_text(page, -1))
        assert (start["beta"], start["alpha"]) == (0.5, 0.0), start

        # Home: beta from 0.5 to 0, the low band's code back to face 1's, the high band's kept.
        assert move_slider(page, "beta (low band)", view, key="Home") == 0.0
        wait_for_change(view, before, min_fraction=0.02)
        grid.scroll_into_view_if_needed()
        poll(
            lambda: changed_fraction(grid_before, element_pixels(grid)) < 0.005,
            20,
            "the grid to stay as it was",
        )

        # The probe again: the kernel's slider moved, and the change of the shown face is mostly
        # low band (the high band moves only through the high decoder's conditioning on Z_low).
        state = read_probe(rerun_cell(page, -1, timeout=120))
        print(f"07 probe: before the move {start}; after {state}")
        assert (state["beta"], state["alpha"]) == (0.0, 0.0), state
        assert state["change"] > 0
        assert state["high_share"] < 0.1, f"the high band's share of a low-band mix: {state['high_share']:.3f}"
        view.scroll_into_view_if_needed()
        keep_picture(wait_for_drawing(view, min_fraction=0.2), tmp_path / "07_beta_0.png")


def test_a_cell_s_names_are_read_statement_by_statement():
    assert _names("for P in stack:\n    P = smooth(P)\nif ok:\n    Q = align(Q)") == ({"P", "Q"}, {"stack", "smooth", "ok", "align", "Q"})
    assert _names("squares = [x * x for x in xs]\nf = lambda y: y + z") == ({"squares", "f"}, {"xs", "z"})
    assert _names("%time a = slow(b)\n%matplotlib inline") == ({"a"}, {"slow", "b"})
    assert _names("a = a + 1\nd[k] = a") == ({"a", "d"}, {"a", "d", "k"})


def test_a_live_view_keeps_the_cells_it_reads_and_drops_the_rest():
    cells = ["%config X\nimport numpy as np", "a = np.ones(3)\nunused = 1", "trained = slow()", "b = a * 2",
             "b[0] = 5", "view(b)", "print(trained)"]
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# title")]
                                  + [nbformat.v4.new_code_cell(c) for c in cells])
    nb.cells[6].outputs = [nbformat.v4.new_output("display_data", data={WIDGET_VIEW: {}})]
    kept = cells_for_live_views(nb, extra_cells=["probe(a)"])
    assert [c.source for c in kept.cells] == ["# title", cells[0], cells[1], cells[3], cells[4], cells[5], "probe(a)"]


def choose_option(page, label, option):
    """Pick ``option`` (its text) in the ipywidgets dropdown whose description is ``label``, as a
    reader does with the mouse's menu; returns the option now shown (ipywidgets writes its spaces as
    no-break spaces, read back as plain ones)."""
    menu = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .widget-dropdown").filter(
        has=page.locator(".widget-label").get_by_text(label, exact=True)).first.locator("select")
    menu.scroll_into_view_if_needed()
    menu.select_option(label=option)
    return menu.evaluate("select => select.options[select.selectedIndex].text").replace("\xa0", " ")


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_09_target_menu_transfers_onto_another_face_in_jupyterlab(jupyter_lab, lab_page, tmp_path):
    page = lab_page
    probe = ("import json as _json\n"
             "print('PROBE ' + _json.dumps({'source': view.choice.source, 'target': view.choice.target,\n"
             "                              'truth': view.choice.inputs()[3].tolist()}))")
    with screenshot_on_failure(page, tmp_path / "failure.png", jupyter_lab):
        # One live view, two canvases: the problem [source, source with the expression, target,
        # true face] and each method's transfer coloured by its distance from the true face.
        problem, answers = run_project_notebook(page, jupyter_lab, "09_deformation_transfer.ipynb", 2, timeout=480,
                                                extra_cells=[probe])
        start = read_probe(cell_output_text(page, -1))
        assert (start["source"], start["target"]) == (0, 1), start
        before_problem, before_answers = element_pixels(problem), element_pixels(answers)
        keep_picture(before_answers, tmp_path / "09_person_2.png")
        quarter = before_answers.shape[1] // 4
        assert all(drawn_fraction(before_answers[:, j * quarter:(j + 1) * quarter]) > 0.05 for j in range(4))
        assert hue_spread(before_answers) > 2 * hue_spread(before_problem), "transfers painted by error, the problem in clay"

        assert choose_option(page, "target", "person 3") == "person 3"
        problem.scroll_into_view_if_needed()
        wait_for_change(problem, before_problem, min_fraction=0.02)
        answers.scroll_into_view_if_needed()
        keep_picture(wait_for_change(answers, before_answers, min_fraction=0.02), tmp_path / "09_person_3.png")
        state = read_probe(rerun_cell(page, -1, timeout=120))
        assert (state["source"], state["target"]) == (0, 2), state
        assert np.abs(np.array(state["truth"]) - np.array(start["truth"])).max() > 1e-3, "another true face"


@pytest.mark.browser
@pytest.mark.slow
def test_the_editor_app_edits_and_saves_a_face_in_voila(browser, tmp_path):
    from browser_util import require_chromium, start_voila, stop_lab
    from dsm_lite.mesh import load_mesh
    from dsm_lite.viewer import editor_app
    require_chromium()
    app = start_voila(NOTEBOOKS.parent / "apps" / "editor.ipynb", tmp_path / "voila")
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    page.set_default_timeout(30_000)
    try:
        with screenshot_on_failure(page, tmp_path / "failure.png", app):
            page.goto(f"{app.base_url}/?token={app.token}", wait_until="commit")   # Voila streams the page while it runs
            canvases = page.locator(".jupyter-widgets canvas")
            poll(lambda: sum(c.is_visible() for c in canvases.all()) >= 3, 480, "the editor's and the transfer view's canvases")
            view = canvases.nth(0)
            view.scroll_into_view_if_needed()
            before = wait_for_drawing(view, min_fraction=0.2)
            slider = page.locator(".widget-slider").filter(has=page.locator(".widget-label").get_by_text("low 1", exact=True))
            handle = slider.first.locator(".noUi-handle")
            handle.focus()
            for _ in range(10):                     # ten steps of 0.1: one standard deviation
                handle.press("ArrowRight")
            poll(lambda: slider.first.locator(".widget-readout").inner_text().strip() == "1.00", 30, "the slider at 1")
            view.scroll_into_view_if_needed()
            wait_for_change(view, before, min_fraction=0.02, timeout=60)
            target = tmp_path / "edited.ply"
            box = page.locator(".widget-text").filter(has=page.locator(".widget-label").get_by_text("mesh file", exact=True))
            box.first.locator("input").fill(str(target))
            page.get_by_role("button", name="Save").click()
            poll(lambda: target.exists() and "saved the edited face" in page.content(), 60, "the file to be saved")
    finally:
        context.close()
        stop_lab(app)
    # the same edit computed here: the shipped models, the same faces, low 1 at one standard deviation
    here = editor_app()
    here.editor.sliders["low 1"].value = 1.0
    V, F = load_mesh(target)
    np.testing.assert_array_equal(F, here.editor.editor.model.faces)
    np.testing.assert_allclose(V, here.editor.editor.raw_positions(), atol=1e-6)
