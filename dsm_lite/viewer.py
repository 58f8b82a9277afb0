"""Interactive 3D views of meshes in Jupyter: pythreejs scenes driven by ipywidgets sliders.

This is the only module of the package that imports ipywidgets and pythreejs (pythreejs is no
longer actively maintained, so every line that touches it lives here).  Everything the sliders
compute comes from plain functions elsewhere (``dsm_lite.editing``); this module only shows arrays.

A view is cheap to update: :meth:`MeshViewer.update` assigns new arrays to the existing
``BufferAttribute`` widgets, so a slider callback sends one binary buffer per changed attribute
(12 bytes per vertex) instead of rebuilding the scene.  Every view also leaves a static PNG (drawn
by :func:`dsm_lite.render.render_mesh`) in the notebook, so that a page read without a kernel
(GitHub, nbviewer) still shows the mesh.

:func:`band_editor` is the multi-frequency face editor (the state lives in
:class:`dsm_lite.editing.FaceEditor`), and :func:`mesh_grid` shows a grid of meshes, such as an
interpolation grid, in one scene.

Used in: every notebook with a 3D view (``00_synthetic_faces.ipynb`` to ``03_dr_features.ipynb``);
``05_multifrequency_editing.ipynb`` (:func:`band_editor`, :func:`mesh_grid`).
"""

from __future__ import annotations

import html
import io
import numbers

import ipywidgets as widgets
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pythreejs as three
from IPython.display import Image, display
from matplotlib.figure import Figure

from dsm_lite._checks import check_int
from dsm_lite.mesh import as_real_array, validate_faces, validate_vertices, vertex_normals
from dsm_lite.render import CLAY, LIGHT, check_clim, colormap, default_clim, render_grid, render_mesh, view_rotation

__all__ = ["MeshViewer", "SliderPanel", "slider_panel", "InteractiveMesh", "interactive_mesh", "CHANGE_SHARE",
           "CHANGE_CLIM", "CHANGE_LABEL", "change_clim", "BandEditor", "band_editor", "MeshGrid", "mesh_grid",
           "ERROR_LABEL", "TransferView", "transfer_view", "APP_MODELS", "EditorApp", "editor_app"]

#: Vertical field of view of the camera, in degrees.  A narrow angle keeps perspective distortion
#: small, so the live view looks like the orthographic static picture.
FOV = 30.0


def _label_row(texts, width):
    """Centred labels side by side over ``width`` pixels, one equal share each."""
    labels = [
        widgets.HTML(f"<div style='text-align:center'>{html.escape(str(t))}</div>",
                     layout=widgets.Layout(width=f"{width / len(texts):.0f}px"))
        for t in texts
    ]
    return widgets.HBox(labels, layout=widgets.Layout(width=f"{width}px"))


def _show(widget, snapshot, static):
    """Display a live widget and, if ``static``, the picture ``snapshot()`` returns below it."""
    display(widget)
    if static:
        display(snapshot())


class MeshViewer:
    """A live 3D view of one mesh or of several meshes that share faces.

    Parameters
    ----------
    meshes : (n, 3) or (B, n, 3) float array_like, or a list of B (n, 3) arrays
        Vertex positions.  Several meshes are laid out left to right in one scene.
    faces : (m, 3) int array_like
        Shared triangles, counter-clockwise seen from the front.
    scalars : (n,) or (B, n) float array_like, optional
        Per-vertex values coloured through ``cmap``; one set of colour limits for all meshes.
    colors : (n, 3) or (B, n, 3) float array_like, optional
        Explicit per-vertex RGB colours in [0, 1] (instead of ``scalars``).
    cmap : str or matplotlib Colormap
    clim : (float, float), optional
        Colour limits.  Default: the range of the scalars first shown, kept fixed afterwards so
        that a colour means the same value while a slider moves.
    width : int, optional
        Canvas width in pixels.  Default: 480 for one mesh, 320 per mesh (at most 960) for several.
    height : int
        Canvas height in pixels.
    titles : list of B str, optional
        Shown above the canvas, one over each mesh.
    spacing : float, optional
        Distance between the centres of neighbouring meshes, along a row and down a column.
        Default: 1.15 times the widest mesh along rows and 1.15 times the tallest down columns.
    background : str
        Background colour (any CSS colour pythreejs accepts).
    columns : int, optional
        Lay the meshes out in rows of ``columns``, filled left to right and top to bottom (the last
        row may be short).  Default: all B in one row.  Titles need a single row (for a grid,
        :func:`mesh_grid` labels rows and columns).

    Attributes
    ----------
    widget : ipywidgets.VBox
        The titles (if any) above the ``pythreejs.Renderer``.
    geometries : list of B pythreejs.BufferGeometry
        With attributes ``position``, ``normal`` (float32, (n, 3)) and ``color`` (float32, (n, 3))
        and an ``index`` of (3 m,) uint32.
    meshes : list of B pythreejs.Mesh
        Each placed by its ``position`` offset; the geometry holds the given vertices unchanged.
    renderer, scene, camera, controls : pythreejs widgets
    faces : (m, 3) int64 array
    offsets : (B, 3) float64 array
        Where each mesh is placed in the scene (see Notes).
    columns : int
        Meshes per row.
    cmap : matplotlib Colormap
    clim : (float, float) or None
        Colour limits of the scalars; may be set.
    width, height : int
        Canvas size in pixels, also the size of the static picture.
    titles : list of B str or None

    Notes
    -----
    The meshes share one scene, one camera and one ``OrbitControls``, so they turn together when
    the reader drags, and a notebook with many views uses one WebGL context per view (browsers
    drop contexts beyond about sixteen).  Mesh :math:`b`, in row :math:`r` and column :math:`q` of
    :math:`R` rows of :math:`Q` columns, is shifted by
    :math:`((q - (Q-1)/2)\\,s_x, ((R-1)/2 - r)\\,s_y, 0) - c` with :math:`s_x, s_y` the spacings and
    :math:`c` the centre of the bounding box of all meshes; in one row,
    :math:`((b - (B-1)/2)\\,s_x, 0, 0) - c`.  Normals are area-weighted vertex normals
    (:func:`dsm_lite.mesh.vertex_normals`), recomputed on every update.  A light is attached to
    the camera from the same direction as :data:`dsm_lite.render.LIGHT`, so the live view and the
    static picture are lit alike.

    Displaying the viewer (the last expression of a cell, or :meth:`show`) outputs the live widget
    and then a static PNG of the same meshes as a separate ``image/png`` output.  A separate output,
    rather than a PNG alternative inside the widget's own output, because JupyterLab and VS Code
    show "model not found" for a widget output reopened without its kernel instead of falling back
    to the PNG; GitHub and nbviewer skip the widget output and show the picture.

    Used in: ``00_synthetic_faces.ipynb`` and every notebook with a 3D view.
    """

    def __init__(
        self,
        meshes,
        faces,
        scalars=None,
        colors=None,
        cmap="viridis",
        clim=None,
        width=None,
        height=400,
        titles=None,
        spacing=None,
        background="white",
        columns=None,
    ):
        if isinstance(meshes, (list, tuple)):
            shapes = {np.shape(m) for m in meshes}
            if len(shapes) != 1:
                raise ValueError(f"meshes in a list must all have one shape (n, 3), got {sorted(shapes)}")
            meshes = np.stack(meshes)
        V = validate_vertices(meshes, "meshes")
        # A private copy: updates write into it, and the caller's array must not change.
        self._vertices = np.array(V[None] if V.ndim == 2 else V)
        B, n = self._vertices.shape[:2]
        self.faces = validate_faces(faces, n)
        self.cmap = colormap(cmap)
        self._clim = None if clim is None else check_clim(clim)
        self.columns = B if columns is None else check_int(columns, "columns", 1, B)
        rows = -(-B // self.columns)
        if titles is not None and len(titles) != B:
            raise ValueError(f"titles must have one entry per mesh ({B}), got {len(titles)}")
        if titles is not None and rows > 1:
            raise ValueError(f"titles label one row of meshes, got {rows} rows of {self.columns}; "
                             f"mesh_grid labels the rows and columns of a grid")
        if width is None:
            width = 480 if B == 1 else min(320 * self.columns, 960)
        width, height = (check_int(value, f"{name} (in pixels)", 16) for name, value in
                         (("width", width), ("height", height)))

        lo, hi = self._vertices.min(axis=(0, 1)), self._vertices.max(axis=(0, 1))
        if spacing is None:
            extent = (self._vertices[..., :2].max(axis=1) - self._vertices[..., :2].min(axis=1)).max(axis=0)
            spacings = np.where(extent > 0, 1.15 * extent, 1.0)    # widest, tallest
        elif not (isinstance(spacing, numbers.Real) and np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing must be a positive number, got {spacing!r}")
        else:
            spacings = np.full(2, float(spacing))
        row, column = np.divmod(np.arange(B), self.columns)
        slots = np.column_stack([(column - (self.columns - 1) / 2.0) * spacings[0],
                                 ((rows - 1) / 2.0 - row) * spacings[1], np.zeros(B)])
        self.offsets = slots - 0.5 * (lo + hi)

        normals = vertex_normals(self._vertices, self.faces)
        index = self.faces.astype(np.uint32).ravel()
        self.geometries = [
            three.BufferGeometry(
                index=three.BufferAttribute(index, normalized=False),
                attributes={
                    "position": three.BufferAttribute(self._vertices[b].astype(np.float32), normalized=False),
                    "normal": three.BufferAttribute(normals[b].astype(np.float32), normalized=False),
                    "color": three.BufferAttribute(np.tile(np.float32(CLAY), (n, 1)), normalized=False),
                },
            )
            for b in range(B)
        ]
        self._painted = np.zeros(B, dtype=bool)  # which meshes carry scalars or colours
        if scalars is not None or colors is not None:
            self.update(scalars=scalars, colors=colors)

        material = three.MeshPhongMaterial(
            vertexColors="VertexColors", side="DoubleSide", shininess=20, specular="#1a1a1a"
        )
        # frustumCulled=False: three.js computes a bounding sphere once, and a mesh moved by an
        # update could otherwise be clipped against the stale sphere.
        self.meshes = [
            three.Mesh(geometry=g, material=material, position=tuple(self.offsets[b]), frustumCulled=False)
            for b, g in enumerate(self.geometries)
        ]

        # Frame the placed meshes, seen from +z: the nearest points sit half[2] in front of z = 0.
        half = np.abs(self._vertices + self.offsets[:, None, :]).max(axis=(0, 1))
        half = np.where(half > 0, half, 1.0)
        tan = np.tan(np.deg2rad(FOV) / 2.0)
        distance = 1.1 * max(half[1] / tan, half[0] / (tan * width / height)) + half[2]
        # Light and its target both ride on the camera, so the light keeps the direction LIGHT
        # in camera coordinates (as in the static pictures) while the reader orbits.
        aim = three.Object3D()
        light = three.DirectionalLight(
            color="#ffffff", intensity=0.55, position=tuple(np.array(LIGHT) * distance), target=aim
        )
        self.camera = three.PerspectiveCamera(
            fov=FOV,
            aspect=width / height,
            near=distance / 100.0,
            far=distance * 100.0,
            position=(0.0, 0.0, float(distance)),
            up=(0.0, 1.0, 0.0),
            children=[light, aim],
        )
        self.scene = three.Scene(
            children=[*self.meshes, self.camera, three.AmbientLight(color="#ffffff", intensity=0.5)],
            background=background,
        )
        self.controls = three.OrbitControls(controlling=self.camera, target=(0.0, 0.0, 0.0))
        self.renderer = three.Renderer(
            scene=self.scene,
            camera=self.camera,
            controls=[self.controls],
            width=width,
            height=height,
            antialias=True,
        )
        children = [self.renderer]
        if titles is not None:
            children.insert(0, _label_row(titles, width))
        self.widget = widgets.VBox(children)
        self.width, self.height, self.titles = width, height, None if titles is None else [str(t) for t in titles]

    @property
    def n_meshes(self) -> int:
        """Number of meshes B in the view."""
        return self._vertices.shape[0]

    @property
    def vertices(self) -> np.ndarray:
        """(B, n, 3) float64 array: a copy of the vertex positions shown now."""
        return self._vertices.copy()

    @property
    def colors(self) -> np.ndarray:
        """(B, n, 3) float32 array: a copy of the per-vertex colours shown now."""
        return np.stack([g.attributes["color"].array for g in self.geometries])

    @property
    def clim(self):
        """(vmin, vmax) of the scalar colouring, or None before any scalars were shown."""
        return self._clim

    @clim.setter
    def clim(self, value):
        self._clim = check_clim(value)

    def _stack(self, values, targets, tail, name):
        """Check ``values`` against (len(targets), n, *tail); (n, *tail) stands for one mesh."""
        n = self._vertices.shape[1]
        try:
            values = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be a numeric array: {err}") from None
        one, many = (n, *tail), (len(targets), n, *tail)
        if values.shape == one and len(targets) == 1:
            values = values[None]
        elif values.ndim == len(many) and values.shape[1:] == one:
            if values.shape[0] != len(targets):
                raise ValueError(
                    f"{name} hold {values.shape[0]} meshes but {len(targets)} "
                    f"{'is' if len(targets) == 1 else 'are'} being updated "
                    f"(the viewer shows {self.n_meshes}; index= picks one)"
                )
        else:
            shapes = f"{one}" if len(targets) == 1 else f"{many}"
            raise ValueError(
                f"{name} must have shape {shapes} to match the viewer's {n} vertices, got {values.shape}"
            )
        bad = ~np.isfinite(values)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} must be finite, got {values[where]} at index {where}")
        return values

    def update(self, vertices=None, scalars=None, colors=None, index=None):
        """Change what the view shows, in place: the scene is not rebuilt.

        Parameters
        ----------
        vertices : (n, 3) or (k, n, 3) float array_like, optional
            New positions of the meshes being updated (k of them).
        scalars : (n,) or (k, n) float array_like, optional
            New per-vertex values, coloured through the viewer's ``cmap`` and ``clim``.
        colors : (n, 3) or (k, n, 3) float array_like, optional
            New per-vertex RGB colours in [0, 1] (instead of ``scalars``).
        index : int, optional
            Update only mesh ``index``; default: all B meshes (then k = B).

        Notes
        -----
        Each new array replaces the ``.array`` of the existing ``BufferAttribute`` widget, which
        pythreejs sends to the browser as one binary message; normals follow new vertices.  All
        inputs are checked before anything changes, so a bad call leaves the view as it was.
        Arguments left as None keep what is shown.
        """
        B = self.n_meshes
        if index is None:
            targets = list(range(B))
        elif isinstance(index, numbers.Integral) and not isinstance(index, bool) and -B <= index < B:
            targets = [int(index) % B]
        else:
            raise ValueError(f"index must be an integer in [0, {B}) or None, got {index!r}")
        if scalars is not None and colors is not None:
            raise ValueError("pass scalars or colors, not both")

        V = None if vertices is None else self._stack(vertices, targets, (3,), "vertices")
        rgb = None
        if scalars is not None:
            s = self._stack(scalars, targets, (), "scalars")
            if self._clim is None:
                self._clim = default_clim(s)
            lo, hi = self._clim
            rgb = self.cmap(np.clip((s - lo) / (hi - lo), 0.0, 1.0))[..., :3]
        elif colors is not None:
            rgb = self._stack(colors, targets, (3,), "colors")
            if rgb.min() < 0.0 or rgb.max() > 1.0:
                raise ValueError(f"colors must lie in [0, 1], got values in [{rgb.min():.3g}, {rgb.max():.3g}]")

        if V is not None:
            normals = vertex_normals(V, self.faces).astype(np.float32)
            self._vertices[targets] = V
            for k, b in enumerate(targets):
                attributes = self.geometries[b].attributes
                attributes["position"].array = V[k].astype(np.float32)
                attributes["normal"].array = normals[k]
        if rgb is not None:
            self._painted[targets] = True
            for k, b in enumerate(targets):
                self.geometries[b].attributes["color"].array = rgb[k].astype(np.float32)

    def snapshot(self, view="front", dpi=100, caption=None, **kwargs) -> Image:
        """A static picture of what the view shows now, drawn by :mod:`dsm_lite.render`.

        Parameters
        ----------
        view : str or (float, float)
            A name from :data:`dsm_lite.render.VIEWS` or (elevation, azimuth) in degrees; "front"
            matches the live view's initial camera.
        dpi : int
            Resolution of the figure (the title font size is in points).
        caption : str, optional
            A line under the meshes (what :class:`InteractiveMesh` writes there: its sliders' values).
        **kwargs
            Passed on to :func:`dsm_lite.render.render_mesh` (``light``, ``shading``, ...).

        Returns
        -------
        image : IPython.display.Image
            PNG of ``width`` x ``height`` pixels, the meshes laid out as in the live view, at one
            scale, under their titles, in the colours the live view shows; displaying it leaves
            an ``image/png`` output in the notebook.

        Notes
        -----
        ``render_mesh`` colours through a colour map, so each painted mesh is drawn with a listed
        map holding its vertices' current colours, indexed by vertex number: scalar :math:`i` with
        limits :math:`(-1/2, n - 1/2)` picks entry :math:`i` exactly.
        """
        B, n = self._vertices.shape[:2]
        C = self._vertices @ view_rotation(view).T
        span = 0.5 * float((C[..., :2].max(axis=1) - C[..., :2].min(axis=1)).max()) * 1.03
        colors = self.colors.astype(np.float64)
        fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        top = 1.0 if self.titles is None else 1.0 - 24.0 / self.height
        bottom = 0.0 if caption is None else 22.0 / self.height
        if caption is not None:
            fig.text(0.5, 5.0 / self.height, caption, ha="center", va="bottom", fontsize=9)
        Q = self.columns
        R = -(-B // Q)
        for b in range(B):
            r, q = divmod(b, Q)
            ax = fig.add_axes((q / Q, bottom + (top - bottom) * (R - 1 - r) / R, 1.0 / Q, (top - bottom) / R))
            paint = {}
            if self._painted[b]:
                paint = dict(
                    scalars=np.arange(n, dtype=np.float64),
                    cmap=matplotlib.colors.ListedColormap(colors[b]),
                    clim=(-0.5, n - 0.5),
                )
            title = None if self.titles is None else self.titles[b]
            render_mesh(self._vertices[b], self.faces, ax=ax, view=view, span=span, title=title, **paint, **kwargs)
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=dpi)
        return Image(data=buffer.getvalue(), format="png")

    def show(self, static=True):
        """Display the live view and, below it, a static PNG of the same meshes.

        Parameters
        ----------
        static : bool
            Also output the static picture (what a reader without a kernel sees).
        """
        _show(self.widget, self.snapshot, static)

    def _ipython_display_(self):
        self.show()


class SliderPanel(widgets.VBox):
    """Labelled float sliders in a column, calling one callback with all their values.

    Built by :func:`slider_panel`.

    Attributes
    ----------
    sliders : dict of str -> ipywidgets.FloatSlider
        In the order given; setting ``sliders[name].value`` fires the callback, browser or not.
    callback : callable
        ``callback(values)`` with ``values`` a dict of str -> float.
    """

    def __init__(self, sliders, callback, continuous_update=True, description_width="8em"):
        if not callable(callback):
            raise ValueError(f"callback must be callable, got {callback!r}")
        if not isinstance(sliders, dict) or not sliders:
            raise ValueError(f"sliders must be a non-empty dict name -> (min, max, value, step), got {sliders!r}")
        built = {}
        for name, spec in sliders.items():
            try:
                lo, hi, value, step = (float(x) for x in spec)
            except (TypeError, ValueError):
                raise ValueError(f"slider {name!r} must be (min, max, value, step), got {spec!r}") from None
            if not (np.isfinite([lo, hi, value, step]).all() and lo < hi and lo <= value <= hi and step > 0):
                raise ValueError(
                    f"slider {name!r} needs finite min < max, min <= value <= max and step > 0, got {spec!r}"
                )
            built[str(name)] = widgets.FloatSlider(
                value=value,
                min=lo,
                max=hi,
                step=step,
                description=str(name),
                continuous_update=continuous_update,
                readout_format=".3g",
                style={"description_width": description_width},
                layout=widgets.Layout(width="min(100%, 36em)"),
            )
        super().__init__(children=list(built.values()))
        self.sliders = built
        self.callback = callback
        for slider in built.values():
            slider.observe(self._changed, names="value")

    def describe(self) -> str:
        """The sliders' current values as one line: ``"k = 140, sigma = 0.01"``."""
        return ", ".join(f"{name} = {value:g}" for name, value in self.values.items())

    @property
    def values(self) -> dict:
        """dict of str -> float: the sliders' current values."""
        return {name: slider.value for name, slider in self.sliders.items()}

    def _changed(self, change):
        self.callback(self.values)


def slider_panel(sliders, callback, continuous_update=True, description_width="8em") -> SliderPanel:
    """Float sliders in a column, each change calling ``callback`` with all the values.

    Parameters
    ----------
    sliders : dict of str -> (float, float, float, float)
        ``name -> (min, max, value, step)``, shown in this order with ``name`` as the label.
    callback : callable
        ``callback(values)``, ``values`` a dict of str -> float, after every change of any slider.
        The computation belongs to the caller (e.g. a function of ``dsm_lite.editing``).
    continuous_update : bool
        Call back while a slider is dragged; False waits for the release (for slow callbacks).
    description_width : str
        CSS width of the labels, so that the sliders line up.

    Returns
    -------
    panel : SliderPanel
        An ``ipywidgets.VBox``; ``panel.sliders[name]`` is each slider, ``panel.values`` the values.

    Used in: ``00_synthetic_faces.ipynb``, ``01_laplacian_eigenbases.ipynb``, ``02_band_splitting.ipynb``.
    """
    return SliderPanel(sliders, callback, continuous_update=continuous_update, description_width=description_width)


class InteractiveMesh:
    """A :class:`MeshViewer` above a :class:`SliderPanel` that reshapes it.

    Built by :func:`interactive_mesh`.

    Attributes
    ----------
    viewer : MeshViewer
    panel : SliderPanel
    sliders : dict of str -> ipywidgets.FloatSlider
        ``panel.sliders``.
    log : ipywidgets.Output
        Where an error raised by ``compute`` is shown (in a kernel, an observer's traceback would
        otherwise go only to the log console).
    widget : ipywidgets.VBox
        Viewer, sliders and log.
    """

    def __init__(self, compute, faces, sliders, continuous_update=True, **viewer_kwargs):
        if not callable(compute):
            raise ValueError(f"compute must be callable (the order is compute, faces, sliders), "
                             f"got {type(compute).__name__}")
        self.compute = compute
        self.panel = slider_panel(sliders, self._changed, continuous_update=continuous_update)
        vertices, scalars = self._evaluate(self.panel.values)
        self.viewer = MeshViewer(vertices, faces, scalars=scalars, **viewer_kwargs)
        self.log = widgets.Output()
        self.widget = widgets.VBox([self.viewer.widget, self.panel, self.log])

    @property
    def sliders(self) -> dict:
        return self.panel.sliders

    def _evaluate(self, values):
        result = self.compute(dict(values))
        if not (isinstance(result, tuple) and len(result) == 2):
            raise ValueError(f"compute must return (vertices, scalars or None), got {type(result).__name__}")
        return result

    def _changed(self, values):
        self.log.outputs = ()
        # Inside a kernel the Output widget shows a traceback and swallows it; elsewhere
        # (pytest) the exception propagates.
        with self.log:
            vertices, scalars = self._evaluate(values)
            self.viewer.update(vertices=vertices, scalars=scalars)

    def show(self, static=True):
        """Display viewer and sliders and, below them (unless ``static=False``), a static PNG of the
        meshes, as :meth:`MeshViewer.show` does, captioned with the sliders' values."""
        _show(self.widget, self.snapshot, static)

    def snapshot(self, **kwargs) -> Image:
        """The static picture of what the view shows now, its sliders' values written under it
        (:meth:`MeshViewer.snapshot`)."""
        return self.viewer.snapshot(caption=f"static picture of the view at {self.panel.describe()}", **kwargs)

    def _ipython_display_(self):
        self.show()


def interactive_mesh(compute, faces, sliders, continuous_update=True, **viewer_kwargs) -> InteractiveMesh:
    """A live mesh view reshaped by sliders: ``compute(values) -> (vertices, scalars)``.

    Parameters
    ----------
    compute : callable
        ``compute(values)`` with ``values`` a dict of str -> float returns ``(vertices, scalars)``:
        vertices (n, 3) or (B, n, 3) float array, scalars (n,) or (B, n) float array or None (keep
        the colours).  Called once with the initial values to build the view.  It comes first
        because it gives the vertices, and vertices come before faces throughout the package.
    faces : (m, 3) int array_like
        Shared triangles.
    sliders : dict of str -> (float, float, float, float)
        ``name -> (min, max, value, step)``, as for :func:`slider_panel`.
    continuous_update : bool
        Recompute while a slider is dragged; False waits for the release.
    **viewer_kwargs
        Passed on to :class:`MeshViewer` (``cmap``, ``clim``, ``titles``, ``width``, ...).

    Returns
    -------
    demo : InteractiveMesh
        ``demo.viewer``, ``demo.sliders``, ``demo.widget``; displaying it shows the widget and a
        static PNG.

    Used in: ``00_synthetic_faces.ipynb``, ``01_laplacian_eigenbases.ipynb``, ``02_band_splitting.ipynb``,
    ``03_dr_features.ipynb``.
    """
    return InteractiveMesh(compute, faces, sliders, continuous_update=continuous_update, **viewer_kwargs)


#: The upper colour limit of :func:`band_editor`'s change map, as a share of the model's mean face's
#: bounding-box diagonal in the raw meshes' units, before :func:`change_clim` rounds it.  On the
#: synthetic faces (a diagonal of about 240 mm) it gives 5 mm: three standard deviations along a
#: shipped DSM model's first low-band directions move a face by up to about 7-13 mm, along its
#: high-band ones by 1-1.5 mm, and 5 mm shows both, a large shape edit saturating first.
CHANGE_SHARE = 0.02

#: :func:`change_clim` of the synthetic faces, in mm.
CHANGE_CLIM = (0.0, 5.0)


def change_clim(model) -> tuple:
    """Colour limits of a change map for meshes of ``model``'s size: (0, a round share of their size).

    Parameters
    ----------
    model : dsm_lite.model.MeshModel
        Its training mean face (``model.mean``, aligned frame) and alignment scale give the size
        of its raw meshes.

    Returns
    -------
    clim : (float, float)
        ``(0, x)`` in the raw meshes' units, ``x`` the :data:`CHANGE_SHARE` of the raw mean face's
        bounding-box diagonal rounded to 1, 2 or 5 times a power of ten: :data:`CHANGE_CLIM`
        (5 mm) on the synthetic faces, 0.005 on the same faces in metres.

    Notes
    -----
    With :math:`d = \\lVert \\max_i \\bar p_i - \\min_i \\bar p_i \\rVert / s` the diagonal of the
    mean face :math:`\\bar p` in raw units (:math:`s` the alignment's scale) and
    :math:`t = \\text{CHANGE\\_SHARE}\\, d = m\\, 10^e` with :math:`1 \\le m < 10`, the limit is
    :math:`10^e` times the one of 1, 2, 5, 10 nearest to :math:`m` on a log scale.
    """
    mean = np.asarray(model.mean, dtype=np.float64)
    target = CHANGE_SHARE * float(np.linalg.norm(mean.max(axis=0) - mean.min(axis=0))) / model.alignment.scale
    power = 10.0 ** np.floor(np.log10(target))
    steps = np.array([1.0, 2.0, 5.0, 10.0])
    return 0.0, float(steps[np.argmin(np.abs(np.log(target / power) - np.log(steps)))] * power)


def _colour_bar(cmap, clim, label) -> str:
    """HTML of a horizontal colour bar: ``clim[0]``, the map's colours, ``clim[1]``, then ``label``."""
    stops = ", ".join(matplotlib.colors.to_hex(cmap(t)) for t in np.linspace(0.0, 1.0, 11))
    return (f'<div style="display:flex; align-items:center; gap:0.5em">{clim[0]:g}'
            f'<div style="width:10em; height:0.9em; background:linear-gradient(to right, {stops})"></div>'
            f'{clim[1]:g} {html.escape(label)}</div>')


#: The label of :func:`band_editor`'s colour bar.
CHANGE_LABEL = "how far each vertex moved from the reconstruction, in the raw meshes' units (mm for the synthetic faces)"


class BandEditor:
    """A live view of a :class:`dsm_lite.editing.FaceEditor`: the edited face beside its reconstruction.

    Built by :func:`band_editor`.

    Attributes
    ----------
    editor : FaceEditor
        The session's state; the widgets only set it and show it.
    viewer : MeshViewer
        Two meshes: the edited face, coloured by its change from the reconstruction (raw units,
        ``editor.change(raw=True)``), and the reconstruction (all amounts zero), in clay.
    colour_bar : ipywidgets.HTML
        Under the meshes: the change map's colours from ``viewer.clim[0]`` to ``viewer.clim[1]``,
        labelled :data:`CHANGE_LABEL`.
    sliders : dict of str -> ipywidgets.FloatSlider
        ``"low 1"`` ... ``"low k"`` then ``"high 1"`` ... ``"high k"``: the amount of each band
        along its principal direction of that rank (1 the largest variance), in standard deviations.
    reset_button : ipywidgets.Button
        All amounts back to zero.
    path_box : ipywidgets.Text
        A mesh file's path, for the two buttons beside it.
    open_button, save_button : ipywidgets.Button
        Open the file as a new starting face (:meth:`FaceEditor.open`: the models' connectivity
        only), or save the edited face there as OBJ or PLY in its raw frame (:meth:`FaceEditor.save`).
    file_status : ipywidgets.HTML
        What the last open or save did.
    face_menu : ipywidgets.Dropdown
        The starting face (``editor.face_names``); its value is the face index.
    model_buttons : ipywidgets.ToggleButtons
        The model (``editor.model_names``).
    log : ipywidgets.Output
        Where an error raised while updating is shown (as in :class:`InteractiveMesh`).
    widget : ipywidgets.VBox
        Viewer and its colour bar, model and face choice with the reset button, the file box with
        its two buttons, the two bands' sliders, and the log.

    Notes
    -----
    Every change costs at most one decode (none while all amounts are zero) and updates the
    viewer in place (:meth:`MeshViewer.update`).  Resetting, or a failed switch of face or model,
    sets the widgets back to the editor's state with their callbacks held off, then draws once.
    """

    def __init__(self, editor, amount_range=3.0, step=0.1, continuous_update=True, **viewer_kwargs):
        from dsm_lite.editing import FaceEditor  # here, not at the top: it imports torch

        if not isinstance(editor, FaceEditor):
            raise ValueError(f"editor must be a dsm_lite.editing.FaceEditor, got {type(editor).__name__}")
        for name, value in (("amount_range", amount_range), ("step", step)):
            if not (isinstance(value, numbers.Real) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number (standard deviations), got {value!r}")
        self.editor = editor
        self._quiet = False
        k, r = editor.n_directions, float(amount_range)
        panels = {}
        for band, amounts in (("low", editor.low), ("high", editor.high)):
            specs = {f"{band} {i + 1}": (-r, r, float(np.clip(a, -r, r)), step) for i, a in enumerate(amounts)}
            panels[band] = slider_panel(specs, self._moved, continuous_update=continuous_update,
                                        description_width="4em")
        self.sliders = {**panels["low"].sliders, **panels["high"].sliders}
        self.reset_button = widgets.Button(description="Reset", tooltip="all amounts back to zero")
        self.reset_button.on_click(lambda button: self.reset())
        self.face_menu = widgets.Dropdown(options=[(name, i) for i, name in enumerate(editor.face_names)],
                                          value=editor.face_index, description="start face")
        self.face_menu.observe(lambda change: self._choose(face=change["new"]), names="value")
        self.model_buttons = widgets.ToggleButtons(options=editor.model_names, value=editor.model_name)
        self.model_buttons.observe(lambda change: self._choose(model=change["new"]), names="value")
        self.path_box = widgets.Text(placeholder="edited_face.obj", description="mesh file")
        self.open_button = widgets.Button(description="Open", tooltip="open this file as the face to edit")
        self.save_button = widgets.Button(description="Save", tooltip="save the edited face to this file (OBJ or PLY)")
        self.open_button.on_click(lambda button: self.open(self.path_box.value))
        self.save_button.on_click(lambda button: self.save(self.path_box.value))
        self.file_status = widgets.HTML("")

        viewer_kwargs.setdefault("clim", change_clim(editor.model))
        viewer_kwargs.setdefault("titles", ["edited", "reconstruction"])
        self.viewer = MeshViewer(np.stack([editor.positions(), editor.reconstruction()]), editor.model.faces,
                                 **viewer_kwargs)
        self.viewer.update(scalars=editor.change(raw=True), index=0)
        self._bar_clim = self.viewer.clim
        self.colour_bar = widgets.HTML(_colour_bar(self.viewer.cmap, self._bar_clim, CHANGE_LABEL))
        self.log = widgets.Output()
        heading = "<b>{} band</b> ({}): standard deviations along principal directions 1-{}"
        columns = [widgets.VBox([widgets.HTML(heading.format(band, meaning, k)), panels[band]])
                   for band, meaning in (("low", "shape"), ("high", "detail"))]
        self.widget = widgets.VBox([
            self.viewer.widget,
            self.colour_bar,
            widgets.HBox([self.model_buttons, self.face_menu, self.reset_button]),
            widgets.HBox([self.path_box, self.open_button, self.save_button, self.file_status]),
            widgets.HBox(columns),
            self.log,
        ])

    def _amounts(self, band):
        return [self.sliders[f"{band} {i + 1}"].value for i in range(self.editor.n_directions)]

    def _moved(self, values):
        if not self._quiet:
            self._run(lambda: self.editor.set_amounts(low=self._amounts("low"), high=self._amounts("high")))

    def _choose(self, **choice):
        if not self._quiet:
            self._run(lambda: self.editor.select(**choice), resync=True, both=True)

    def reset(self):
        """All amounts back to zero, sliders included, with one update of the view."""
        self._run(self.editor.reset, resync=True)

    def open(self, path):
        """Open a mesh file as a new starting face (the face menu gains it) and show it."""
        def load():
            self.file_status.value = ""
            self.editor.open(path)
            self._quiet = True
            try:
                self.face_menu.options = [(name, i) for i, name in enumerate(self.editor.face_names)]
            finally:
                self._quiet = False
            self.file_status.value = html.escape(f"opened {path} as '{self.editor.face_names[-1]}'")
        self._run(load, resync=True, both=True)

    def save(self, path):
        """Save the edited face to ``path`` (OBJ or PLY), in the frame of the mesh it came from."""
        self.log.outputs = ()
        self.file_status.value = ""
        with self.log:
            written = self.editor.save(path)
            self.file_status.value = html.escape(f"saved the edited face to {written}")

    def _run(self, change, resync=False, both=False):
        """Apply ``change()`` to the editor, then draw the edited face (and, if ``both``, the
        reconstruction); with ``resync``, first set the widgets to the editor's state, even if
        ``change`` failed."""
        self.log.outputs = ()
        # Inside a kernel the Output widget shows a traceback and swallows it; elsewhere
        # (pytest) the exception propagates.
        with self.log:
            try:
                change()
            finally:
                if resync:
                    self._sync()
            P, scalars = self.editor.positions(), self.editor.change(raw=True)
            if both:
                self.viewer.update(vertices=self.editor.reconstruction(), index=1)
            self.viewer.update(vertices=P, scalars=scalars, index=0)
            if self.viewer.clim != self._bar_clim:      # viewer.clim set since: the bar follows the colours
                self._bar_clim = self.viewer.clim
                self.colour_bar.value = _colour_bar(self.viewer.cmap, self.viewer.clim, CHANGE_LABEL)

    def _sync(self):
        """Set every widget to the editor's state, with the callbacks held off."""
        self._quiet = True
        try:
            for band, amounts in (("low", self.editor.low), ("high", self.editor.high)):
                for i, a in enumerate(amounts):
                    self.sliders[f"{band} {i + 1}"].value = float(a)
            self.face_menu.value = self.editor.face_index
            self.model_buttons.value = self.editor.model_name
        finally:
            self._quiet = False

    def show(self, static=True):
        """Display the editor and, below it (unless ``static=False``), a static PNG of the two
        meshes, as :meth:`MeshViewer.show` does."""
        _show(self.widget, self.viewer.snapshot, static)

    def _ipython_display_(self):
        self.show()


def band_editor(editor, amount_range=3.0, step=0.1, continuous_update=True, **viewer_kwargs) -> BandEditor:
    """The multi-frequency face editor: sliders for each band's principal directions, a face and a model choice.

    Parameters
    ----------
    editor : dsm_lite.editing.FaceEditor
        The models, the starting faces and the principal directions; it holds the state.
    amount_range : float
        Each slider spans ``[-amount_range, amount_range]`` standard deviations.
    step : float
        Slider step, in standard deviations.
    continuous_update : bool
        Decode while a slider is dragged; False waits for the release (for a slow model).
    **viewer_kwargs
        Passed on to :class:`MeshViewer`; ``clim`` defaults to :func:`change_clim` of the first
        model (raw units: :data:`CHANGE_CLIM`, 0-5 mm, on the synthetic faces; a round share of the
        mean face's size on any other data), fixed so that a colour means one distance while
        sliding, and ``titles`` to ``["edited", "reconstruction"]``.

    Returns
    -------
    demo : BandEditor
        ``demo.widget``, ``demo.viewer``, ``demo.sliders``; displaying it shows the widget and a
        static PNG.

    Used in: ``05_multifrequency_editing.ipynb``.
    """
    return BandEditor(editor, amount_range=amount_range, step=step, continuous_update=continuous_update,
                      **viewer_kwargs)


class MeshGrid:
    """Meshes in rows and columns of one live scene (an interpolation grid, say), with row and column titles.

    Built by :func:`mesh_grid`.

    Attributes
    ----------
    viewer : MeshViewer
        The R x C meshes in one scene, row by row (``viewer.columns == C``); mesh ``r * C + c`` is
        row ``r``, column ``c``.
    shape : (int, int)
        (R, C).
    row_titles : list of R str or None
        Shown left of the canvas, one beside each row.
    col_titles : list of C str or None
        Shown above the canvas, one over each column.
    widget : ipywidgets.VBox
    """

    def __init__(self, meshes, faces, row_titles=None, col_titles=None, scalars=None, **viewer_kwargs):
        V = as_real_array(meshes, "meshes")
        if V.ndim != 4 or V.shape[-1] != 3 or 0 in V.shape:
            raise ValueError(f"meshes must have shape (R, C, n, 3): rows and columns of meshes, got {V.shape}")
        R, C, n = V.shape[:3]
        for name, titles, count in (("row_titles", row_titles, R), ("col_titles", col_titles, C)):
            if titles is not None and (isinstance(titles, str) or len(titles) != count):
                raise ValueError(f"{name} must have one entry per {name[:3]} ({count}), got {titles!r}")
        if scalars is not None:
            scalars = as_real_array(scalars, "scalars")
            if scalars.shape != (R, C, n):
                raise ValueError(f"scalars must have shape (R, C, n) = {(R, C, n)}, got {scalars.shape}")
            scalars = scalars.reshape(R * C, n)
        viewer_kwargs.setdefault("width", min(240 * C, 960))
        viewer_kwargs.setdefault("height", int(round(viewer_kwargs["width"] / C * R * 1.1)))
        self.viewer = MeshViewer(V.reshape(R * C, n, 3), faces, scalars=scalars, columns=C, **viewer_kwargs)
        self.shape = (R, C)
        self.row_titles = None if row_titles is None else [str(t) for t in row_titles]
        self.col_titles = None if col_titles is None else [str(t) for t in col_titles]

        width, height = self.viewer.width, self.viewer.height
        canvas = [self.viewer.renderer]
        if self.col_titles is not None:
            canvas.insert(0, _label_row(self.col_titles, width))
        body = widgets.VBox(canvas)
        if self.row_titles is not None:
            rows = [widgets.HTML(f"<div style='text-align:right'>{html.escape(t)}</div>",
                                 layout=widgets.Layout(height=f"{height / R:.0f}px", display="flex",
                                                       align_items="center"))
                    for t in self.row_titles]
            # The spacer lifts the row titles over the column titles, so each sits beside its row.
            spacer = [widgets.HTML("<div>&nbsp;</div>")] if self.col_titles is not None else []
            body = widgets.HBox([widgets.VBox(spacer + rows, layout=widgets.Layout(width="7em")), body])
        self.widget = widgets.VBox([body])

    def _panel_titles(self):
        """One title per mesh for the static picture: "row title · column title"."""
        R, C = self.shape
        if self.row_titles is None and self.col_titles is None:
            return None
        rows = self.row_titles or [""] * R
        cols = self.col_titles or [""] * C
        return [" · ".join(t for t in (rows[r], cols[c]) if t) for r in range(R) for c in range(C)]

    def snapshot(self, view="front", dpi=100, **kwargs) -> Image:
        """A static picture of the grid, drawn by :func:`dsm_lite.render.render_grid`.

        Parameters
        ----------
        view : str or (float, float)
            A name from :data:`dsm_lite.render.VIEWS` or (elevation, azimuth) in degrees.
        dpi : int
        **kwargs
            Passed on to :func:`dsm_lite.render.render_mesh` (``light``, ``shading``, ...).

        Returns
        -------
        image : IPython.display.Image
            PNG about ``viewer.width`` pixels wide, R rows of C panels at one scale, each titled
            with its row's and column's titles, in the colours the live view shows.

        Notes
        -----
        The live colours of all R C meshes go into one listed colour map, indexed by mesh and
        vertex (the trick of :meth:`MeshViewer.snapshot`), as ``render_grid`` takes one map for
        the grid; a view without any scalars or colours is drawn in clay.
        """
        B, n = self.viewer.n_meshes, self.viewer.vertices.shape[1]
        paint = {}
        if self.viewer._painted.any():
            paint = dict(
                scalars=np.arange(B * n, dtype=np.float64).reshape(B, n),
                cmap=matplotlib.colors.ListedColormap(self.viewer.colors.reshape(-1, 3).astype(np.float64)),
                clim=(-0.5, B * n - 0.5),
            )
        R, C = self.shape
        fig = render_grid(self.viewer.vertices, self.viewer.faces, ncols=C, titles=self._panel_titles(),
                          view=view, panel_size=self.viewer.width / (C * dpi), **paint, **kwargs)
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=dpi)
        plt.close(fig)  # render_grid draws on a pyplot figure: without this, inline backends show it twice
        return Image(data=buffer.getvalue(), format="png")

    def show(self, static=True):
        """Display the live grid and, below it (unless ``static=False``), its static PNG."""
        _show(self.widget, self.snapshot, static)

    def _ipython_display_(self):
        self.show()


def mesh_grid(meshes, faces, row_titles=None, col_titles=None, scalars=None, **kwargs) -> MeshGrid:
    """A live grid of meshes, R rows of C columns in one scene, that also leaves a static picture.

    Parameters
    ----------
    meshes : (R, C, n, 3) float array_like
        The meshes, for example :func:`dsm_lite.editing.interpolation_grid`'s (one row per
        shape weight β, one column per detail weight α).
    faces : (m, 3) int array_like
        Shared triangles.
    row_titles : list of R str, optional
    col_titles : list of C str, optional
    scalars : (R, C, n) float array_like, optional
        Per-vertex values, coloured with one set of colour limits for the whole grid.
    **kwargs
        Passed on to :class:`MeshViewer` (``cmap``, ``clim``, ``spacing``, ...); ``width``
        defaults to 240 pixels a column (at most 960) and ``height`` to the panels' width a row,
        plus a tenth.

    Returns
    -------
    grid : MeshGrid
        ``grid.viewer`` (a :class:`MeshViewer` with ``columns=C``), ``grid.widget``; displaying it
        shows the widget and a static PNG.

    Used in: ``07_interpolation_and_conditioning.ipynb``.
    """
    return MeshGrid(meshes, faces, row_titles=row_titles, col_titles=col_titles, scalars=scalars, **kwargs)


#: The label of :func:`transfer_view`'s colour bar.
ERROR_LABEL = "each vertex's distance from the true face, in the raw meshes' units (mm for the synthetic faces)"


class TransferView:
    """A live view of a :class:`dsm_lite.transfer.TransferChoice`: the problem and each method's answer.

    Built by :func:`transfer_view`.

    Attributes
    ----------
    choice : TransferChoice
        The state; the menus only set it.
    problem_viewer : MeshViewer
        Four meshes in clay: the source neutral and with the expression, the target neutral, and the
        truth (the target with the expression).
    viewer : MeshViewer
        One mesh per method, coloured by its distance from the truth (``choice.errors()``), on one
        colour scale fixed when the view is built.
    colour_bar, readout : ipywidgets.HTML
        The colour scale (:data:`ERROR_LABEL`), and each method's L1 and DAME on this triple.
    source_menu, target_menu, expression_menu : ipywidgets.Dropdown
        Values are indices into ``choice.people_names`` and ``choice.expression_names``.
    log : ipywidgets.Output
        Where an error raised while updating is shown.
    widget : ipywidgets.VBox
    """

    def __init__(self, choice, **viewer_kwargs):
        from dsm_lite.transfer import TransferChoice  # here, not at the top: it imports torch

        if not isinstance(choice, TransferChoice):
            raise ValueError(f"choice must be a dsm_lite.transfer.TransferChoice, got {type(choice).__name__}")
        self.choice = choice
        self._quiet = False
        people = [(name, i) for i, name in enumerate(choice.people_names)]
        self.source_menu = widgets.Dropdown(options=people, value=choice.source, description="source")
        self.target_menu = widgets.Dropdown(options=people, value=choice.target, description="target")
        self.expression_menu = widgets.Dropdown(options=[(name, i) for i, name in enumerate(choice.expression_names)],
                                                value=choice.expression, description="expression",
                                                layout=widgets.Layout(width="26em"))
        for menu, name in ((self.source_menu, "source"), (self.target_menu, "target"),
                           (self.expression_menu, "expression")):
            menu.observe(lambda change, name=name: self._choose(**{name: change["new"]}), names="value")
        kwargs = dict(width=960, height=260)
        self.problem_viewer = MeshViewer(choice.inputs(), choice.faces, titles=[
            "source", "source, expression", "target", "truth: target, expression"], **kwargs)
        errors = choice.errors()
        viewer_kwargs.setdefault("clim", (0.0, float(np.percentile(errors, 99))))
        viewer_kwargs.setdefault("cmap", "magma_r")
        self.viewer = MeshViewer(np.stack(list(choice.results.values())), choice.faces, scalars=errors,
                                 titles=list(choice.methods), **{**kwargs, **viewer_kwargs})
        self.colour_bar = widgets.HTML(_colour_bar(self.viewer.cmap, self.viewer.clim, ERROR_LABEL))
        self.readout = widgets.HTML(self._readout())
        self.log = widgets.Output()
        self.widget = widgets.VBox([
            widgets.HBox([self.source_menu, self.target_menu, self.expression_menu]),
            self.problem_viewer.widget,
            self.viewer.widget,
            self.colour_bar,
            self.readout,
            self.log,
        ])

    def _readout(self) -> str:
        cells = ", ".join(f"{m} {l1:.2f} / {d:.2f}" for m, (l1, d) in self.choice.scores().items())
        return f"L1 ×10⁻³ / DAME ×10⁻² of this transfer: {html.escape(cells)}"

    def _choose(self, **choice):
        if self._quiet:
            return
        self.log.outputs = ()
        with self.log:
            try:
                self.choice.select(**choice)
            finally:
                self._quiet = True
                try:
                    self.source_menu.value, self.target_menu.value = self.choice.source, self.choice.target
                    self.expression_menu.value = self.choice.expression
                finally:
                    self._quiet = False
            self.problem_viewer.update(vertices=self.choice.inputs())
            self.viewer.update(vertices=np.stack(list(self.choice.results.values())), scalars=self.choice.errors())
            self.readout.value = self._readout()

    def snapshot(self, **kwargs):
        """Static pictures of both rows (a list of two images), captioned with the choice."""
        c = self.choice
        caption = (f"{c.people_names[c.source]}'s '{c.expression_names[c.expression]}' onto "
                   f"{c.people_names[c.target]}")
        lo, hi = self.viewer.clim
        scale = f"colour: distance from the truth, {lo:g} (light) to {hi:.2g} (dark) in the raw meshes' units"
        return [self.problem_viewer.snapshot(caption=caption, **kwargs), self.viewer.snapshot(caption=scale, **kwargs)]

    def show(self, static=True):
        """Display the view and, below it (unless ``static=False``), static pictures of both rows."""
        display(self.widget)
        for image in self.snapshot() if static else ():
            display(image)

    def _ipython_display_(self):
        self.show()


def transfer_view(choice, **viewer_kwargs) -> TransferView:
    """The deformation transfer view: source, target and expression menus over the problem's faces
    and each method's answer, coloured by its distance from the truth on one scale.

    Parameters
    ----------
    choice : dsm_lite.transfer.TransferChoice
    **viewer_kwargs
        Passed on to the answers' :class:`MeshViewer`: ``clim`` defaults to (0, the 99th percentile
        of the first triple's errors), fixed so that a colour means one distance for every choice;
        ``cmap`` to ``"magma_r"`` (light is close, dark is far).

    Returns
    -------
    view : TransferView

    Used in: ``09_deformation_transfer.ipynb``.
    """
    return TransferView(choice, **viewer_kwargs)


#: The models :func:`editor_app` offers when it is given no run.
APP_MODELS = ("dsm-gamma1.0", "dsm-gamma0.4")


class EditorApp:
    """The editor and the transfer view on one page: what ``make app`` serves (built by :func:`editor_app`).

    Attributes
    ----------
    editor : BandEditor
    transfer : TransferView or None
        None for a model trained on a folder of meshes (the transfer's true faces need the generator).
    widget : ipywidgets.VBox
    """

    def __init__(self, editor, transfer, widget):
        self.editor, self.transfer, self.widget = editor, transfer, widget

    def _ipython_display_(self):
        display(self.widget)


def editor_app(run=None, n_faces: int = 12, n_train: int = 200, n_directions: int = 3) -> EditorApp:
    """The face editor (models, faces, band sliders, open and save) and the transfer view, as one page.

    Parameters
    ----------
    run : str, optional
        A run folder or checkpoint (``dsm-lite train``'s); default: the shipped :data:`APP_MODELS`.
    n_faces : int
        Starting faces: people no model saw (:func:`dsm_lite.pretrained.unseen_dataset`, each in its
        raw pose, so a saved edit lines up with it), or a folder run's first test meshes.
    n_train : int
        Training meshes whose codes give the editing directions (the first, by person).
    n_directions : int
        Sliders per band.

    Returns
    -------
    EditorApp

    Used in: ``apps/editor.ipynb`` (``make app``).
    """
    from dsm_lite.config import TrainConfig
    from dsm_lite.editing import EDITOR_ANDERSON, EDITOR_REFINE, FaceEditor
    from dsm_lite.pretrained import load_pretrained, unseen_dataset
    from dsm_lite.train import run_meshes
    from dsm_lite.transfer import TransferChoice

    n_faces, n_train = check_int(n_faces, "n_faces", 1), check_int(n_train, "n_train", 2)
    models = {str(run): load_pretrained(run)} if run is not None else {name: load_pretrained(name) for name in APP_MODELS}
    first = next(iter(models.values()))
    data = run_meshes(first)
    synthetic = TrainConfig.from_dict(first.config).data is None
    if synthetic:
        unseen = unseen_dataset(first, n_faces)
        faces, frames = first.alignment.align_new(unseen.vertices)
        names = unseen.names
    else:
        faces, frames = data.meshes["test"][:n_faces], None
        names = [f"test face {i}" for i in range(len(faces))]
    face_editor = FaceEditor(models, faces, data.meshes["train"][:n_train], n_directions, EDITOR_REFINE, names,
                             EDITOR_ANDERSON, frames)
    editor = BandEditor(face_editor)
    parts = [widgets.HTML("<h2>Multi-frequency face editor</h2>"), editor.widget]
    transfer = None
    if synthetic:
        transfer = TransferView(TransferChoice(first))
        parts += [widgets.HTML("<h2>Deformation transfer</h2>"), transfer.widget]
    return EditorApp(editor, transfer, widgets.VBox(parts))
