"""Static pictures of meshes with matplotlib: shaded renders, grids of renders, PNG snapshots.

No OpenGL and no 3D axes: the mesh is rotated to the view, projected orthographically and drawn
back to front (the painter's algorithm) as one 2D collection of triangles, Gouraud-shaded from
vertex normals (or flat-shaded from face normals).  That is fast (about 0.05 s for 7,000 faces),
works on every matplotlib backend, Agg included, and is good enough to tell faces apart and to see
wrinkles.  Interactive
views live in :mod:`dsm_lite.viewer`; this module is what leaves a picture on the page.

Used in: every notebook (static figures) and ``docs/``.
"""

from __future__ import annotations

import io
import math
import numbers

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import Collection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch

from dsm_lite._checks import check_int
from dsm_lite.mesh import face_normals, validate_faces, validate_vertices, vertex_normals

__all__ = ["VIEWS", "view_rotation", "shade", "render_mesh", "render_grid", "render_pipeline", "snapshot"]

#: Named views as (elevation, azimuth) in degrees.  The camera sits on the unit vector
#: (sin az cos el, sin el, cos az cos el) and looks at the origin with +y up, so "front" looks
#: down -z at a face that faces +z and "left" shows the side at +x (a face's own left).
VIEWS = {
    "front": (0.0, 0.0),
    "back": (0.0, 180.0),
    "left": (0.0, 90.0),
    "right": (0.0, -90.0),
    "top": (90.0, 0.0),
    "three_quarter": (10.0, 35.0),
}
#: Surface colour without scalars: a light clay, neutral enough to show shape.
CLAY = (0.86, 0.75, 0.67)
#: Colour of triangles seen from behind (their normals point away from the camera).
BACKSIDE = (0.55, 0.62, 0.72)
#: Default light direction in camera coordinates (x right, y up, z towards the viewer).
LIGHT = (-0.45, 0.7, 0.8)


class _GouraudTriangles(Collection):
    """Triangles with one RGBA colour per corner, interpolated by the renderer (Gouraud shading).

    matplotlib's own ``TriMesh`` takes one colour per vertex; here each triangle owns its three
    corner colours, so a triangle seen from behind can be coloured apart from its neighbours.
    """

    def __init__(self, triangles, colors):
        super().__init__()
        self._triangles = triangles
        self._corner_colors = colors

    def get_paths(self):
        return []

    @matplotlib.artist.allow_rasterization
    def draw(self, renderer):
        if not self.get_visible():
            return
        gc = renderer.new_gc()
        if self.get_clip_on():
            gc.set_clip_rectangle(self.get_clip_box())
            gc.set_clip_path(self.get_clip_path())
        renderer.draw_gouraud_triangles(gc, self._triangles, self._corner_colors, self.get_transform().frozen())
        gc.restore()


def _view_angles(view):
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; use one of {sorted(VIEWS)} or (elev, azim) in degrees")
        return VIEWS[view]
    try:
        elev, azim = (float(a) for a in view)
    except (TypeError, ValueError):
        raise ValueError(f"view must be a name or (elev, azim) in degrees, got {view!r}") from None
    return elev, azim


def view_rotation(view="front") -> np.ndarray:
    """Rotation from world to camera coordinates for a view.

    Parameters
    ----------
    view : str or (float, float)
        A name from ``VIEWS`` or (elevation, azimuth) in degrees.

    Returns
    -------
    R : (3, 3) float64 array
        Proper rotation; camera coordinates are ``V @ R.T``: x right, y up, z towards the camera.

    Notes
    -----
    :math:`R = R_x(\\mathrm{el})\\, R_y(-\\mathrm{az})`, which sends the camera direction
    :math:`(\\sin a \\cos e, \\sin e, \\cos a \\cos e)` to :math:`(0, 0, 1)`.
    """
    elev, azim = np.deg2rad(_view_angles(view))
    ce, se, ca, sa = np.cos(elev), np.sin(elev), np.cos(azim), np.sin(azim)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, ce, -se], [0.0, se, ce]])
    Ry = np.array([[ca, 0.0, -sa], [0.0, 1.0, 0.0], [sa, 0.0, ca]])
    return Rx @ Ry


def shade(normals, light=LIGHT, shininess=12.0):
    """Lambert and Blinn-Phong terms of unit normals in camera coordinates, lit from ``light``.

    Parameters
    ----------
    normals : (m, 3) float array
        Unit normals in camera coordinates, oriented towards the camera.
    light : (3,) float array_like
        Direction towards the light in camera coordinates (need not be unit).
    shininess : float
        Exponent of the highlight.

    Returns
    -------
    lambert : (m,) float64 array
        :math:`\\max(0, n\\cdot l)` for the unit light direction :math:`l`.
    highlight : (m,) float64 array
        :math:`\\max(0, n\\cdot h)^{s}` with :math:`h` the unit half-vector of :math:`l` and the
        view direction :math:`(0, 0, 1)`.
    """
    light = np.asarray(light, dtype=np.float64)
    if light.shape != (3,) or not np.all(np.isfinite(light)) or not np.any(light):
        raise ValueError(f"light must be a non-zero 3-vector, got {np.asarray(light).tolist()}")
    light = light / np.linalg.norm(light)
    half = light + np.array([0.0, 0.0, 1.0])
    half = half / np.linalg.norm(half)
    return np.clip(normals @ light, 0.0, None), np.clip(normals @ half, 0.0, None) ** shininess


def _check_mesh(V, F, scalars):
    V = validate_vertices(V)
    if V.ndim != 2:
        raise ValueError(f"render one mesh at a time: vertices must have shape (n, 3), got {V.shape}")
    F = validate_faces(F, V.shape[0])
    if scalars is not None:
        scalars = np.asarray(scalars, dtype=np.float64)
        if scalars.shape != (V.shape[0],):
            raise ValueError(f"scalars must have one value per vertex, shape ({V.shape[0]},), got {scalars.shape}")
        if not np.all(np.isfinite(scalars)):
            raise ValueError("scalars must be finite")
    return V, F, scalars


def check_clim(clim):
    """Colour limits as ``(lo, hi)`` floats, or None; ValueError naming a bad value."""
    if clim is None:
        return None
    try:
        lo, hi = (float(c) for c in clim)
    except (TypeError, ValueError):
        raise ValueError(f"clim must be (vmin, vmax), got {clim!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"clim must be (vmin, vmax) with finite vmin < vmax, got {clim!r}")
    return lo, hi


def default_clim(scalars):
    """The scalars' range; a constant field is centred in the colour map."""
    lo, hi = float(np.min(scalars)), float(np.max(scalars))
    return (lo - 0.5, hi + 0.5) if hi <= lo else (lo, hi)


def colormap(cmap):
    """A matplotlib Colormap from itself or its name; ValueError naming a bad one."""
    if isinstance(cmap, matplotlib.colors.Colormap):
        return cmap
    try:
        return matplotlib.colormaps[cmap]
    except (KeyError, TypeError):
        raise ValueError(f"cmap must be a matplotlib colormap or its name, got {cmap!r}") from None


def _norm(clim, scalars):
    return matplotlib.colors.Normalize(*(default_clim(scalars) if clim is None else clim))


def render_mesh(
    V,
    F,
    ax=None,
    scalars=None,
    cmap="viridis",
    clim=None,
    colorbar=False,
    view="front",
    title=None,
    light=LIGHT,
    color=CLAY,
    span=None,
    shading="smooth",
    edge_width=0.5,
    edge_color=None,
):
    """Draw a shaded, orthographic picture of a mesh into matplotlib axes.

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles, counter-clockwise seen from the side that counts as the front.
    ax : matplotlib Axes, optional
        Where to draw (2D axes); a new figure is made if omitted.
    scalars : (n,) float array, optional
        Per-vertex values, coloured by ``cmap`` and modulated by the shading (with flat shading
        each face takes the mean of its corners).
    cmap : str or Colormap
    clim : (float, float), optional
        Colour limits; default: the scalars' range.
    colorbar : bool or str
        Add a colour bar (only with scalars); a string is its label (the values' name and unit).
    view : str or (float, float)
        A name from ``VIEWS`` or (elevation, azimuth) in degrees.
    title : str, optional
    light : (3,) float array_like
        Direction towards the light, in camera coordinates.
    color : matplotlib colour
        Surface colour when there are no scalars.
    span : float, optional
        Half the side of the square window, in mesh units, centred on the mesh; pass the same
        value to several renders to draw them at one scale.  Default: fit the mesh.
    shading : {"smooth", "flat"}
        "smooth" interpolates colours computed at the corners from vertex normals (Gouraud);
        "flat" gives each triangle one colour from its face normal, showing the tessellation.
    edge_width : float
        With flat shading, the width (points) of each triangle's outline in its own colour, which
        hides the hairline seams anti-aliasing leaves between neighbours; 0 for none.
    edge_color : matplotlib colour, optional
        With flat shading, outline every triangle in this colour instead, to show the
        triangulation as a wireframe over the shaded surface.

    Returns
    -------
    ax : matplotlib Axes
        Holding the triangles as one collection, ``ax.collections[-1]``.

    Notes
    -----
    Triangles are sorted by the depth of their centroids and drawn far to near.  A triangle whose
    normal points away from the camera shows its back side, drawn in ``BACKSIDE`` so that an open
    surface seen from behind is not mistaken for its front.  Colour from :func:`shade`:
    :math:`c\\,(0.25 + 0.65 \\max(0, n\\cdot l)) + 0.12 \\max(0, n\\cdot h)^{12}` for a
    surface colour :math:`c`; colour-mapped scalars use :math:`0.55 + 0.45 \\max(0, n\\cdot l)`
    and a weaker highlight, so that the shading does not hide the values.

    Used in: every notebook.
    """
    V, F, scalars = _check_mesh(V, F, scalars)
    clim = check_clim(clim)
    if span is not None and not (np.isscalar(span) and span > 0):
        raise ValueError(f"span must be a positive number, got {span!r}")
    if shading not in ("smooth", "flat"):
        raise ValueError(f"shading must be 'smooth' or 'flat', got {shading!r}")
    if edge_color is not None and shading != "flat":
        raise ValueError(f"edge_color needs shading='flat', got shading={shading!r}")
    C = V @ view_rotation(view).T
    if ax is None:
        _, ax = plt.subplots(figsize=(4.0, 4.5))

    front = face_normals(C, F)[:, 2] >= 0.0
    side = np.where(front, 1.0, -1.0)[:, None, None]
    if shading == "smooth":
        normals = vertex_normals(C, F)[F] * side  # (m, 3, 3): one normal per corner
    else:
        normals = np.repeat(face_normals(C, F)[:, None, :], 3, axis=1) * side
    lambert, highlight = shade(normals.reshape(-1, 3), light)
    lambert, highlight = lambert.reshape(-1, 3, 1), highlight.reshape(-1, 3, 1)

    if scalars is None:
        base = np.where(front[:, None, None], matplotlib.colors.to_rgb(color), BACKSIDE)
        lit, glint = 0.25 + 0.65 * lambert, 0.12 * highlight
    else:
        norm = _norm(clim, scalars)
        cm = colormap(cmap)
        corner = scalars[F] if shading == "smooth" else np.repeat(scalars[F].mean(axis=1, keepdims=True), 3, 1)
        base = cm(norm(corner))[..., :3]
        # The colours carry the information, so they are shaded more gently than bare clay.
        lit, glint = 0.55 + 0.45 * lambert, 0.08 * highlight
    rgba = np.concatenate([np.clip(base * lit + glint, 0.0, 1.0), np.ones(lit.shape)], axis=-1)

    order = np.argsort(C[F].mean(axis=1)[:, 2], kind="stable")
    triangles = C[F[order]][:, :, :2]
    if shading == "smooth":
        collection = _GouraudTriangles(triangles, rgba[order])
    else:
        flat = rgba[order, 0]
        edges = flat if edge_color is None else edge_color
        collection = PolyCollection(triangles, facecolors=flat, edgecolors=edges, linewidths=edge_width)
    ax.add_collection(collection)

    lo, hi = C[:, :2].min(axis=0), C[:, :2].max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo).max() * 1.03 if span is None else float(span)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_axis_off()
    if title is not None:
        ax.set_title(title, fontsize=9)
    if colorbar and scalars is not None:
        mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
        bar = ax.figure.colorbar(mappable, ax=ax, shrink=0.8)
        if isinstance(colorbar, str):
            bar.set_label(colorbar)
    return ax


def render_grid(
    Vs,
    F,
    ncols=4,
    titles=None,
    scalars=None,
    view="front",
    cmap="viridis",
    clim=None,
    colorbar=False,
    panel_size=2.4,
    **kwargs,
) -> Figure:
    """A grid of renders of meshes that share faces, all at one scale.

    Parameters
    ----------
    Vs : (B, n, 3) float array
        The meshes.
    F : (m, 3) int array
        Shared triangles.
    ncols : int
        Panels per row.
    titles : list of B str, optional
    scalars : (B, n) float array, optional
        Per-vertex values of each mesh, coloured with one shared ``clim``.
    view : str or (float, float)
    cmap : str or Colormap
    clim : (float, float), optional
        Shared colour limits; default: the range over all meshes.
    colorbar : bool or str
        One colour bar for the whole grid (only with scalars); a string is its label.
    panel_size : float
        Width of one panel in inches.
    **kwargs
        Passed on to :func:`render_mesh` (``light``, ``color``, ``edge_width``).

    Returns
    -------
    fig : matplotlib Figure

    Used in: ``00_synthetic_faces.ipynb``, ``01_laplacian_eigenbases.ipynb``, ``02_band_splitting.ipynb``.
    """
    Vs = validate_vertices(Vs)
    if Vs.ndim != 3:
        raise ValueError(f"render_grid takes a stack of meshes (B, n, 3), got {Vs.shape}")
    B = Vs.shape[0]
    ncols = check_int(ncols, "ncols", 1)
    if titles is not None and len(titles) != B:
        raise ValueError(f"titles must have one entry per mesh ({B}), got {len(titles)}")
    if scalars is not None:
        scalars = np.asarray(scalars, dtype=np.float64)
        if scalars.shape != Vs.shape[:2]:
            raise ValueError(f"scalars must have shape {Vs.shape[:2]}, got {scalars.shape}")
        norm = _norm(check_clim(clim), scalars)
        clim = (norm.vmin, norm.vmax)
    ncols = min(int(ncols), B)
    nrows = -(-B // ncols)

    C = Vs @ view_rotation(view).T
    span = 0.5 * (C[..., :2].max(axis=1) - C[..., :2].min(axis=1)).max() * 1.03
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(panel_size * ncols, panel_size * nrows * 1.08), squeeze=False
    )
    for b, ax in enumerate(axes.ravel()):
        if b >= B:
            ax.set_axis_off()
            continue
        render_mesh(
            Vs[b],
            F,
            ax=ax,
            scalars=None if scalars is None else scalars[b],
            cmap=cmap,
            clim=clim,
            view=view,
            title=None if titles is None else titles[b],
            span=span,
            **kwargs,
        )
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.95 if titles is not None else 0.99,
                        wspace=0.02, hspace=0.08)
    if colorbar and scalars is not None:
        mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
        bar = fig.colorbar(mappable, ax=axes.ravel().tolist(), shrink=0.6)
        if isinstance(colorbar, str):
            bar.set_label(colorbar)
    return fig


def _arrow(fig, start, end, label=None, offset=(0.0, 0.012), **kwargs):
    """A labelled arrow between two points in figure coordinates."""
    style = dict(arrowstyle="-|>", mutation_scale=12, color="0.35", lw=1.2, transform=fig.transFigure)
    fig.add_artist(FancyArrowPatch(start, end, **{**style, **kwargs}))
    if label:
        x, y = 0.5 * (start[0] + end[0]) + offset[0], 0.5 * (start[1] + end[1]) + offset[1]
        fig.text(x, y, label, ha="center", va="bottom", fontsize=8, color="0.25")


def _positive(value, name):
    """A finite positive number (not a bool), or ValueError naming ``value``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return float(value)


def render_pipeline(pipeline, face, rebuilt, codes, *, exaggerate=10.0, panel_size=2.1) -> Figure:
    """Deep Spectral Meshes in one picture, drawn from real data.

    A face, its two band meshes, their features (one channel each), the two codes, the two bands
    of the reconstruction and the reconstruction itself, joined by labelled arrows. The bands of
    ``rebuilt`` stand for the decoders' outputs: since :math:`X^2 = X`, the low band of
    :math:`P' = X P'_\text{low} + (I - X) P'_\text{high}` is the low band of the decoded
    :math:`P'_\text{low}`, and its high band that of the decoded :math:`P'_\text{high}`.

    Parameters
    ----------
    pipeline : BandPipeline
        The fitted pipeline (mean, basis, representations): ``split`` and ``encode`` are used.
    face : (n, 3) float array
        An aligned face.
    rebuilt : (n, 3) float array
        Its reconstruction (for instance ``MeshModel.reconstruct``).
    codes : (z_low, z_high), each (n_latent, c) float array
        Its two codes (``MeshModel.encode``), drawn as images, each on its own symmetric colour scale.
    exaggerate : float
        Both high bands are drawn as the mean plus this multiple of their deviation from it.
    panel_size : float
        Width of one mesh panel in inches.

    Returns
    -------
    fig : matplotlib Figure

    Used in: ``04_vgae_training.ipynb``, ``08_what_we_learned.ipynb``.
    """
    n = pipeline.n_vertices
    face, rebuilt = validate_vertices(face, "face"), validate_vertices(rebuilt, "rebuilt")
    for name, M in (("face", face), ("rebuilt", rebuilt)):
        if M.shape != (n, 3):
            raise ValueError(f"{name} must be one mesh of shape ({n}, 3), got {M.shape}")
    if len(codes) != 2:
        raise ValueError(f"codes must be a pair (z_low, z_high), got {len(codes)} arrays")
    codes = [np.asarray(z, dtype=np.float64) for z in codes]
    if codes[0].ndim != 2 or codes[0].shape != codes[1].shape:
        raise ValueError(f"codes must be two (n_latent, c) arrays of one shape, got shapes {[z.shape for z in codes]}")
    for name, z in zip(("z_low", "z_high"), codes):
        if not np.isfinite(z).all():
            raise ValueError(f"{name} must be finite, got {z[~np.isfinite(z)][0]} at {np.argwhere(~np.isfinite(z))[0].tolist()}")
    exaggerate, panel_size = _positive(exaggerate, "exaggerate"), _positive(panel_size, "panel_size")

    F, mean = pipeline.faces, pipeline.mean
    names = ("low", "high")
    lift = lambda P: [mean + scale * (band - mean) for band, scale in zip(pipeline.split(P), (1.0, exaggerate))]
    lifted, lifted_out = lift(face), lift(rebuilt)          # the high bands' deviations exaggerated
    F_low, F_high = pipeline.encode(face)
    features = [(F_low[:, 2], "$F_\\mathrm{low}$: standardised $z$"),
                (F_high[:, 0], "$F_\\mathrm{high}$: DR, $\\log R$ x")]
    C = face @ view_rotation("front").T
    span = 0.5 * (C[:, :2].max(axis=0) - C[:, :2].min(axis=0)).max() * 1.06

    widths = [1.25, 1.0, 1.0, 0.75, 1.0, 1.25]
    fig = plt.figure(figsize=(panel_size * sum(widths) * 1.25, panel_size * 2.35))
    grid = fig.add_gridspec(2, 6, width_ratios=widths, left=0.01, right=0.99, bottom=0.02, top=0.86,
                            wspace=0.35, hspace=0.3)
    face_ax = render_mesh(face, F, ax=fig.add_subplot(grid[:, 0]), span=span, title="a face $P$")
    rebuilt_ax = render_mesh(rebuilt, F, ax=fig.add_subplot(grid[:, 5]), span=span, title="rebuilt $P'$")
    rows = []
    for i, band in enumerate(names):
        deviation = "" if i == 0 else f", deviation ×{exaggerate:g}"
        band_ax = render_mesh(lifted[i], F, ax=fig.add_subplot(grid[i, 1]), span=span, title=f"{band} band{deviation}")
        values, title = features[i]
        top = float(np.percentile(np.abs(values), 99)) or 1.0
        feature_ax = render_mesh(mean, F, ax=fig.add_subplot(grid[i, 2]), span=span, scalars=values,
                                 cmap="RdBu_r", clim=(-top, top), title=title)
        code_ax = fig.add_subplot(grid[i, 3])
        limit = float(np.abs(codes[i]).max()) or 1.0
        code_ax.imshow(codes[i], cmap="PuOr_r", vmin=-limit, vmax=limit)
        code_ax.set_title(f"$z_\\mathrm{{{band}}}$: {codes[i].shape[0]} × {codes[i].shape[1]}", fontsize=9)
        code_ax.set_xticks([])
        code_ax.set_yticks([])
        out_ax = render_mesh(lifted_out[i], F, ax=fig.add_subplot(grid[i, 4]), span=span,
                             title=f"{band} band of $P'${deviation}")
        rows.append([ax.get_position() for ax in (band_ax, feature_ax, code_ax, out_ax)])

    left_col, right_col = face_ax.get_position(), rebuilt_ax.get_position()
    for i, (b, f_ax, c, o) in enumerate(rows):
        y = 0.5 * (b.y0 + b.y1)
        _arrow(fig, (left_col.x1, 0.5 * (left_col.y0 + left_col.y1)), (b.x0, y),
               "$X\\hat P$" if i == 0 else "$(I - X)\\hat P$", offset=(0.0, 0.02 if i == 0 else -0.05))
        _arrow(fig, (b.x1, y), (f_ax.x0, y), "standardise" if i == 0 else "DR, normalise")
        _arrow(fig, (f_ax.x1, y), (c.x0, y), f"$E_\\mathrm{{{names[i]}}}$")
        _arrow(fig, (c.x1, y), (o.x0, y), f"$D_\\mathrm{{{names[i]}}}$")
        _arrow(fig, (o.x1, y), (right_col.x0, 0.5 * (right_col.y0 + right_col.y1)),
               "$X P'_\\mathrm{low}$" if i == 0 else "$(I - X) P'_\\mathrm{high}$",
               offset=(0.0, 0.02 if i == 0 else -0.05))
    top_code, bottom_code = rows[0][2], rows[1][2]
    x = top_code.x1 + 0.012
    _arrow(fig, (x, top_code.y0), (x, bottom_code.y1), arrowstyle="<|-|>")
    fig.text(x + 0.006, 0.5 * (top_code.y0 + bottom_code.y1), "each decoder\nreads both\ncodes (γ)",
             ha="left", va="center", fontsize=7.5, color="0.25")
    fig.suptitle("Deep Spectral Meshes: split a face into two bands, learn each band's features with its "
                 "own VGAE, assemble the decoded bands", fontsize=10)
    return fig


def snapshot(V, F, scalars=None, view="front", size=(320, 360), dpi=100, **kwargs) -> bytes:
    """A PNG picture of one mesh, made without touching pyplot's global state.

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
    scalars : (n,) float array, optional
    view : str or (float, float)
    size : (int, int)
        Width and height in pixels.
    dpi : int
    **kwargs
        Passed on to :func:`render_mesh`.

    Returns
    -------
    png : bytes
        The encoded image; ``IPython.display.Image(png)`` shows it.

    Used in: :mod:`dsm_lite.viewer` (the static picture an interactive view leaves behind).
    """
    try:
        width, height = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height) in pixels, got {size!r}") from None
    if width < 16 or height < 16:
        raise ValueError(f"size must be at least 16 x 16 pixels, got {size!r}")
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    render_mesh(V, F, ax=ax, scalars=scalars, view=view, **kwargs)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()
