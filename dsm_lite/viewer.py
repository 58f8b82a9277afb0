"""Interactive 3D views of meshes in Jupyter: pythreejs scenes driven by ipywidgets sliders.

This is the only module of the package that imports ipywidgets and pythreejs (pythreejs is no
longer actively maintained, so every line that touches it lives here).  Everything the sliders
compute comes from plain functions elsewhere (``dsm_lite.editing``); this module only shows arrays.

A view is cheap to update: :meth:`MeshViewer.update` assigns new arrays to the existing
``BufferAttribute`` widgets, so a slider callback sends one binary buffer per changed attribute
(12 bytes per vertex) instead of rebuilding the scene.  Every view also leaves a static PNG (drawn
by :func:`dsm_lite.render.render_mesh`) in the notebook, so that a page read without a kernel
(GitHub, nbviewer) still shows the mesh.

Used in: every notebook with a 3D view (``00_synthetic_faces.ipynb`` to ``03_dr_features.ipynb``).
"""

from __future__ import annotations

import html
import io
import numbers

import ipywidgets as widgets
import matplotlib
import numpy as np
import pythreejs as three
from IPython.display import Image, display
from matplotlib.figure import Figure

from dsm_lite._checks import check_int
from dsm_lite.mesh import validate_faces, validate_vertices, vertex_normals
from dsm_lite.render import CLAY, LIGHT, check_clim, colormap, default_clim, render_mesh, view_rotation

__all__ = ["MeshViewer", "SliderPanel", "slider_panel", "InteractiveMesh", "interactive_mesh"]

#: Vertical field of view of the camera, in degrees.  A narrow angle keeps perspective distortion
#: small, so the live view looks like the orthographic static picture.
FOV = 30.0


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
        Distance between the centres of neighbouring meshes.  Default: 1.15 times the widest mesh.
    background : str
        Background colour (any CSS colour pythreejs accepts).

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
    drop contexts beyond about sixteen).  Mesh :math:`b` of :math:`B` is shifted by
    :math:`((b - (B-1)/2)\\,s, 0, 0) - c` with :math:`s` the spacing and :math:`c` the centre of the
    bounding box of all meshes.  Normals are area-weighted vertex normals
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
        if titles is not None and len(titles) != B:
            raise ValueError(f"titles must have one entry per mesh ({B}), got {len(titles)}")
        if width is None:
            width = 480 if B == 1 else min(320 * B, 960)
        width, height = (check_int(value, f"{name} (in pixels)", 16) for name, value in
                         (("width", width), ("height", height)))

        lo, hi = self._vertices.min(axis=(0, 1)), self._vertices.max(axis=(0, 1))
        widest = float((self._vertices[..., 0].max(axis=1) - self._vertices[..., 0].min(axis=1)).max())
        if spacing is None:
            spacing = 1.15 * widest if widest > 0 else 1.0
        elif not (isinstance(spacing, numbers.Real) and np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing must be a positive number, got {spacing!r}")
        slots = (np.arange(B) - (B - 1) / 2.0) * float(spacing)
        self.offsets = np.column_stack([slots, np.zeros(B), np.zeros(B)]) - 0.5 * (lo + hi)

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
            labels = [
                widgets.HTML(
                    f"<div style='text-align:center'>{html.escape(str(t))}</div>",
                    layout=widgets.Layout(width=f"{width / B:.0f}px"),
                )
                for t in titles
            ]
            children.insert(0, widgets.HBox(labels, layout=widgets.Layout(width=f"{width}px")))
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

    def snapshot(self, view="front", dpi=100, **kwargs) -> Image:
        """A static picture of what the view shows now, drawn by :mod:`dsm_lite.render`.

        Parameters
        ----------
        view : str or (float, float)
            A name from :data:`dsm_lite.render.VIEWS` or (elevation, azimuth) in degrees; "front"
            matches the live view's initial camera.
        dpi : int
            Resolution of the figure (the title font size is in points).
        **kwargs
            Passed on to :func:`dsm_lite.render.render_mesh` (``light``, ``shading``, ...).

        Returns
        -------
        image : IPython.display.Image
            PNG of ``width`` x ``height`` pixels, the meshes side by side at one scale under their
            titles, in the colours the live view shows; displaying it leaves an ``image/png``
            output in the notebook.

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
        for b in range(B):
            ax = fig.add_axes((b / B, 0.0, 1.0 / B, top))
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
        meshes, as :meth:`MeshViewer.show` does."""
        _show(self.widget, self.viewer.snapshot, static)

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
