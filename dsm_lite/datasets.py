"""Data sets of meshes with shared connectivity: synthetic faces, folders of meshes, splits.

The paper's face scans are not public, so ``dsm_lite`` ships a generator of faces whose factors of
variation are known.  It is built to make the method's story measurable:

* **low-frequency identity factors** (face width and length, jaw, chin, cheeks, nose, brow,
  forehead) are broad, smooth deformations: almost all their energy lies in the span of the first
  few per cent of the Laplacian eigenvectors;
* **high-frequency detail factors** (forehead and glabella lines, crow's feet, nasolabial folds,
  skin texture) are narrow and shallow, with wavelengths of about six edge lengths, so that most
  of their energy lies above that band while the deformation representation can still express
  them (it acts as a low-pass filter near the grid scale);
* an **age** factor removes cheek and jaw volume (low band) and deepens every detail (high band);
  ``age_coupling`` sets how strongly, so the two bands share information that a conditioned model
  can exploit.

Geometry, in millimetres
------------------------
A fixed set of points in a parameter ellipse (``uv``: horizontal arc length ``s`` and height ``t``)
is triangulated once.  Each mesh places those points on a *base* surface, a cylinder of radius
``BEND_RADIUS`` around the vertical axis that also curves back at the top and bottom, and lifts
them along the base normal by a height field: a sum of small, smooth, named facial parts.  The
face is about 140 mm wide and 190 mm tall, looks along +z and has +y up; the origin lies between
the eyes and the tip of the nose.

The facial parts have fixed sizes in millimetres, but the details' wavelength is set in edge
lengths of the template (``DETAIL_WAVELENGTH``), so a finer template carries finer wrinkles.  The
split at k = 4 % of n eigenvectors cuts at a wavelength of about 9 edge lengths at every
resolution (9.2 measured on the default template, notebook 02), so this keeps "low factors below
the split, details above it" true from 2,500 to 15,000 vertices alike.

Used in: ``00_synthetic_faces.ipynb`` and every later notebook (their default data).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.spatial
from scipy.spatial.transform import Rotation

from dsm_lite.mesh import MESH_SUFFIXES, load_mesh

__all__ = [
    "FaceDataset",
    "SyntheticFaceModel",
    "synthetic_faces",
    "load_mesh_folder",
    "train_val_test_split",
    "sample_factors",
    "sample_poses",
    "LOW_FACTORS",
    "HIGH_FACTORS",
    "IDENTITY_EFFECT",
    "DETAIL_DEPTH",
    "graded_rectangle",
]

#: Identity factors: standard-normal values, broad deformations (low band).
LOW_FACTORS = (
    "face_width",
    "face_length",
    "jaw_width",
    "chin",
    "cheek_fullness",
    "nose_size",
    "nose_projection",
    "brow_height",
    "forehead_slope",
)
#: Detail factors: non-negative depths, narrow deformations (high band); ``age`` deepens them.
HIGH_FACTORS = (
    "forehead_lines",
    "glabella_lines",
    "crows_feet",
    "nasolabial_folds",
    "skin_texture",
)
AGE = "age"

#: Half-extents of the parameter ellipse (mm): horizontal arc length and height.
HALF_WIDTH, HALF_HEIGHT = 82.0, 95.0
#: Radius of the base cylinder around the vertical axis, and of the vertical curvature (mm).
BEND_RADIUS, VERTICAL_RADIUS = 80.0, 150.0
#: What one unit (one standard deviation) of each identity factor does.
IDENTITY_EFFECT = {
    "face_width": 0.05,  # relative widening in x
    "face_length": 0.04,  # relative lengthening in y
    "jaw_width": 0.07,  # relative widening in x of the lower face
    "chin": 3.0,  # mm more chin
    "cheek_fullness": 3.0,  # mm more cheek
    "nose_size": 2.5,  # mm of broad swelling over the lower nose
    "nose_projection": 0.15,  # relative growth of the nose's height
    "brow_height": 2.5,  # mm higher brow ridge
    "forehead_slope": 0.12,  # mm tilted back per mm above the brow
}
#: Wavelength of the detail factors, in edge lengths of the template lattice.
DETAIL_WAVELENGTH = 6.0
#: Depth (mm) of each detail at factor value 1 and age 0.
DETAIL_DEPTH = {
    "forehead_lines": 0.5,
    "glabella_lines": 0.5,
    "crows_feet": 0.45,
    "nasolabial_folds": 0.7,
    "skin_texture": 0.025,
}
#: At age 1 and full coupling the details are ``1 + AGE_DETAIL_GAIN`` times deeper than at age 0.
AGE_DETAIL_GAIN = 3.0
#: Volume (peak depth, mm) that age 1 removes from each cheek and each side of the jaw.
AGE_CHEEK_LOSS, AGE_JAW_LOSS = 3.5, 2.5
#: Vertex counts a model accepts: fewer cannot hold a face, more is a memory accident.
MIN_VERTICES, MAX_VERTICES = 200, 50_000


# --------------------------------------------------------------------------------------------
# small smooth building blocks (all broadcast over a leading batch axis)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(x))


def _softplus(x):
    return np.logaddexp(0.0, x)


def _bump(s, t, s0, t0, ws, wt):
    """Gaussian bump of unit height centred at (s0, t0) with widths (ws, wt) in mm."""
    return np.exp(-0.5 * (((s - s0) / ws) ** 2 + ((t - t0) / wt) ** 2))


def _pair(s, t, s0, t0, ws, wt):
    """A left-right symmetric pair of bumps at (+-s0, t0)."""
    return _bump(s, t, s0, t0, ws, wt) + _bump(s, t, -s0, t0, ws, wt)


# --------------------------------------------------------------------------------------------
# facial parts: heights (mm) along the base normal, as functions of the parameter point (s, t)


def _eye_sockets(s, t):
    """Orbits: deep hollows under the brow, each holding an almond-shaped eyeball and lids."""
    socket = -11.0 * _pair(s, t, 32.0, 17.0, 14.0, 10.0)
    eyeball = 6.5 * _pair(s, t, 32.0, 15.0, 9.5, 4.5)
    lid_crease = -1.5 * _pair(s, t, 31.0, 21.0, 9.0, 2.5)
    return socket + eyeball + lid_crease


def _brow_ridge(s, t, shift):
    """Two brow lobes peaking above the eyes and merging at the glabella; ``shift`` moves them up."""
    centre = 30.0 + shift - 0.002 * s**2
    across = np.exp(-0.5 * ((t - centre) / 8.5) ** 2)
    along = np.exp(-0.5 * ((s - 28.0) / 20.0) ** 2) + np.exp(-0.5 * ((s + 28.0) / 20.0) ** 2)
    return 4.0 * across * along


def _nose(s, t, gain):
    """Bridge rising from the radix to the tip, the tip itself and the two wings (alae).

    ``gain`` multiplies the nose's height.  Below the tip the nose falls off quickly, along a line
    that curves up towards the wings, which gives the underside its U shape.
    """
    rise = 6.0 * _softplus((24.0 - t) / 6.0) / 42.0
    bridge = (3.0 + 11.0 * rise) * np.exp(-0.5 * (s / (5.5 + 3.5 * rise)) ** 2)
    tip = 8.0 * _bump(s, t, 0.0, -16.0, 7.0, 6.5)
    wings = 6.0 * _pair(s, t, 12.0, -20.0, 5.5, 4.5)
    below = np.minimum(t + 19.0 - 4.0 * (s / 12.0) ** 2, 0.0)
    extent = np.exp(-0.5 * (below / 4.5) ** 2) * _sigmoid((32.0 - t) / 4.0)
    return gain * (bridge + tip + wings) * extent


def _nose_bulk(s, t):
    """A broad swelling (unit peak) over the lower nose: what makes one nose bigger than another.

    Growing the nose by rescaling its own sharp outline would move its steep sides and underside,
    a displacement full of high frequencies; a smooth swelling keeps this identity factor in the
    low band.
    """
    return _bump(s, t, 0.0, -8.0, 9.0, 16.0)


def _cheekbones(s, t):
    """Zygomatic prominences below and outside the eyes."""
    return 5.0 * _pair(s, t, 46.0, 2.0, 14.0, 10.0)


def _muzzle(s, t):
    """The forward bulge of teeth and jaw around the mouth."""
    return 8.0 * _bump(s, t, 0.0, -48.0, 26.0, 20.0)


def _lips(s, t):
    """Upper and lower lips tapering to the mouth corners, the line between them, and the fold
    under the lower lip."""
    q = s / 24.0  # 0 on the midline, 1 at the mouth corners
    taper = np.exp(-(q**2) - 1.5 * q**6)
    upper = 3.2 * taper * np.exp(-0.5 * ((t + 47.5 + 2.5 * q**2) / 2.8) ** 2)
    lower = 3.8 * taper * np.exp(-0.5 * ((t + 56.5 - 3.0 * q**2) / 3.4) ** 2)
    line = -2.0 * np.exp(-(q**4)) * np.exp(-0.5 * ((t + 51.5) / 1.7) ** 2)
    corners = -1.5 * _pair(s, t, 25.0, -51.5, 3.0, 3.0)
    sulcus = -2.5 * np.exp(-0.5 * ((t + 67.0) / 4.0) ** 2) * np.exp(-0.5 * (s / 20.0) ** 2)
    return upper + lower + line + corners + sulcus


def _chin(s, t, extra):
    """Mental protuberance, ``extra`` mm more prominent than the mean's 7 mm."""
    return (7.0 + extra) * _bump(s, t, 0.0, -80.0, 15.0, 10.0)


def _temples(s, t):
    """Shallow hollows at the sides of the forehead."""
    return -3.0 * _pair(s, t, 62.0, 32.0, 10.0, 14.0)


def _cheek_volume(s, t):
    """Soft tissue over the cheeks (unit peak): fullness adds it, age takes it away."""
    return _pair(s, t, 40.0, -22.0, 18.0, 16.0)


def _jaw_volume(s, t):
    """Soft tissue along the lower jaw (unit peak), lost with age."""
    return _pair(s, t, 42.0, -66.0, 15.0, 12.0)


def _forehead_tilt(t):
    """Distance above the brow (mm), smoothly zero below it: the lever arm of the forehead slope."""
    return 8.0 * _softplus((t - 35.0) / 8.0)


def _jaw_weight(t):
    """1 over the lower face, 0 above the cheekbones: where jaw width acts."""
    return _sigmoid(-(t + 30.0) / 15.0)


# --------------------------------------------------------------------------------------------
# details: fixed patterns (unit depth) that factors scale


def _forehead_lines(s, t, wavelength):
    """Horizontal lines, bowing slightly upwards at the sides, across the middle of the forehead."""
    phase = 2.0 * np.pi * (t + 0.003 * s**2) / wavelength
    return np.sin(phase) * _bump(s, t, 0.0, 62.0, 32.0, 11.0)


def _glabella_lines(s, t, wavelength):
    """Two vertical furrows between the brows, half a wavelength either side of the midline."""
    return np.cos(2.0 * np.pi * s / wavelength) * _bump(s, t, 0.0, 34.0, 0.75 * wavelength, 8.0)


def _crows_feet(s, t, wavelength):
    """Fans of lines radiating from the outer corner of each eye."""
    radius = 16.0  # mm from the eye corner to the middle of the fan, where the lines are a
    # wavelength apart; the ring is narrow so that they stay close to that spacing
    total = 0.0
    for side in (1.0, -1.0):
        dx, dy = side * s - 45.0, t - 15.0
        r, angle = np.hypot(dx, dy), np.arctan2(dy, dx)
        fan = np.sin(2.0 * np.pi * radius * angle / wavelength)
        total = total + fan * np.exp(-0.5 * ((r - radius) / 4.0) ** 2) * np.exp(-0.5 * (angle / 0.6) ** 2)
    return total


def _nasolabial_folds(s, t, wavelength):
    """Creases from each nose wing to the mouth corner, with the cheek bulging over them.

    Across the crease the profile is a Ricker wavelet (a groove with raised shoulders) plus an odd
    part (the bulge on the cheek side); both integrate to zero, so the fold carries no broad
    offset that would leak into the low band.
    """
    u = (-20.0 - t) / 38.0
    curve = 17.0 + 16.0 * u + 4.0 * u * (1.0 - u)
    slope = -(16.0 + 4.0 * (1.0 - 2.0 * u)) / 38.0
    d = (np.abs(s) - curve) / np.sqrt(1.0 + slope**2) / (wavelength / 4.44)
    profile = (-(1.0 - d**2) + 0.3 * d) * np.exp(-0.5 * d**2)
    return profile * np.exp(-0.5 * ((t + 39.0) / 11.0) ** 2)


def _skin_texture(s, t, wavelength, rng, n_waves=64):
    """Band-limited noise: a sum of plane waves with random directions and phases, unit RMS."""
    direction = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    length = rng.uniform(0.75, 1.0, n_waves) * wavelength
    phase = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    k = (2.0 * np.pi / length)[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=1)
    waves = np.cos(k[:, 0, None] * s + k[:, 1, None] * t + phase[:, None])
    rim = np.hypot(s / HALF_WIDTH, t / HALF_HEIGHT)
    return np.sqrt(2.0 / n_waves) * waves.sum(axis=0) * _sigmoid((0.9 - rim) / 0.04)


# --------------------------------------------------------------------------------------------
# template connectivity


def _ellipse_perimeter(a, b):
    h = ((a - b) / (a + b)) ** 2
    return np.pi * (a + b) * (1.0 + 3.0 * h / (10.0 + np.sqrt(4.0 - 3.0 * h)))


def _hex_lattice(spacing, a, b, margin):
    """Points of a triangular lattice strictly inside the ellipse shrunk by ``margin``."""
    row_step = spacing * np.sqrt(3.0) / 2.0
    # An irrational offset breaks the lattice's mirror symmetry, so the point count grows one at
    # a time with the spacing and any vertex count can be met exactly.
    rows = np.arange(-b - 0.137 * spacing, b, row_step)
    cols = np.arange(-a - 0.291 * spacing, a + spacing, spacing)
    S, T = np.meshgrid(cols, rows)
    S = S + 0.5 * spacing * (np.arange(len(rows)) % 2)[:, None]
    pts = np.column_stack([S.ravel(), T.ravel()])
    inside = (pts[:, 0] / (a - margin)) ** 2 + (pts[:, 1] / (b - margin)) ** 2 < 1.0
    return pts[inside]


def _ellipse_boundary(count, a, b):
    """``count`` points equally spaced in arc length along the ellipse."""
    theta = np.linspace(0.0, 2.0 * np.pi, 20 * count + 1)
    xy = np.column_stack([a * np.cos(theta), b * np.sin(theta)])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    wanted = np.arange(count) * arc[-1] / count
    angle = np.interp(wanted, arc, theta)
    return np.column_stack([a * np.cos(angle), b * np.sin(angle)])


def _template_points(n, rng):
    """Exactly ``n`` points in the parameter ellipse: a jittered lattice plus a boundary ring.

    Returns the points (n, 2) and the lattice spacing (mm).
    """
    a, b = HALF_WIDTH, HALF_HEIGHT
    perimeter = _ellipse_perimeter(a, b)

    def total(spacing):
        return len(_hex_lattice(spacing, a, b, 0.6 * spacing)) + round(perimeter / spacing)

    lo, hi = 0.2, 40.0  # spacings (mm) giving far more and far fewer than MAX/MIN_VERTICES
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if total(mid) >= n:
            lo = mid
        else:
            hi = mid
    spacing = lo
    interior = _hex_lattice(spacing, a, b, 0.6 * spacing)
    interior = interior + rng.uniform(-0.15, 0.15, interior.shape) * spacing
    boundary = _ellipse_boundary(n - len(interior), a, b)
    return np.concatenate([interior, boundary]), spacing


def _triangulate(uv):
    """Delaunay triangles of the parameter points, counter-clockwise (normals towards +z)."""
    F = scipy.spatial.Delaunay(uv).simplices.astype(np.int64)
    a, b, c = (uv[F[:, i]] for i in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    F[cross < 0] = F[cross < 0][:, [0, 2, 1]]
    return F


# --------------------------------------------------------------------------------------------
# the model


class SyntheticFaceModel:
    """A parametric face: one template connectivity and a generator of meshes from factors.

    Parameters
    ----------
    n_vertices : int
        Vertex count of the template, in ``[200, 50000]``.  At the default 3,500 the lattice
        spacing is about 2.8 mm and the details have a wavelength of about 6 edges.
    seed : int
        Fixes the lattice jitter and the skin-texture pattern (not the factors of a data set).
    age_coupling : float
        In ``[0, 1]``: how much age deepens the details.  0 makes the high band independent of
        age; 1 makes details at age 1 ``1 + AGE_DETAIL_GAIN`` times deeper than at age 0.  Age's
        volume loss in the low band does not depend on it.

    Attributes
    ----------
    faces : (m, 3) int64 array
        Shared triangles, counter-clockwise seen from the front (+z).
    uv : (n, 2) float64 array
        Parameter coordinates of each vertex (mm): horizontal arc length ``s`` and height ``t``.
    template : (n, 3) float64 array
        The mean face: every factor 0.
    edge_length : float
        Spacing of the template lattice (mm); the details' wavelength is
        ``DETAIL_WAVELENGTH * edge_length``.
    low_factors, high_factors : tuple of str
        Identity and detail factor names; ``factor_names`` is both plus ``"age"``.
    age_coupling : float

    Notes
    -----
    What one unit of each identity factor does is listed in ``IDENTITY_EFFECT``; one unit of a
    detail is ``DETAIL_DEPTH`` mm deep; age 1 removes ``AGE_CHEEK_LOSS`` and ``AGE_JAW_LOSS`` mm of
    cheek and jaw volume and deepens the details as below.

    A mesh is :math:`p(s,t) = b(s,t) + h(s,t)\\,\\hat n(s,t)` followed by the width, length and jaw
    scalings of :math:`x` and :math:`y`, where :math:`b` is the base surface

    .. math:: b(s,t) = \\big(R\\sin\\tfrac sR,\\; t,\\; R(\\cos\\tfrac sR - 1) - \\tfrac{t^2}{2R_v}\\big),

    :math:`\\hat n` its unit normal and :math:`h` the sum of the facial parts and the details.
    Detail :math:`i` with factor value :math:`d_i` has depth
    :math:`d_i\\, D_i\\, (1 + g\\, c\\, \\mathrm{age})` with :math:`D_i` = ``DETAIL_DEPTH``,
    :math:`g` = ``AGE_DETAIL_GAIN`` and :math:`c` = ``age_coupling``.

    Used in: ``00_synthetic_faces.ipynb``.
    """

    low_factors = LOW_FACTORS
    high_factors = HIGH_FACTORS
    factor_names = LOW_FACTORS + HIGH_FACTORS + (AGE,)

    def __init__(self, n_vertices: int = 3500, seed: int = 0, age_coupling: float = 0.8):
        if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)):
            raise ValueError(f"n_vertices must be an integer, got {n_vertices!r}")
        if not MIN_VERTICES <= n_vertices <= MAX_VERTICES:
            raise ValueError(f"n_vertices must be in [{MIN_VERTICES}, {MAX_VERTICES}], got {n_vertices}")
        if not (np.isscalar(age_coupling) and 0.0 <= float(age_coupling) <= 1.0):
            raise ValueError(f"age_coupling must be a number in [0, 1], got {age_coupling!r}")
        self.n_vertices = int(n_vertices)
        self.seed = seed
        self.age_coupling = float(age_coupling)
        rng = np.random.default_rng(seed)
        self.uv, self.edge_length = _template_points(self.n_vertices, rng)
        self.faces = _triangulate(self.uv)

        s, t = self.uv.T
        phi = s / BEND_RADIUS
        self._base = np.column_stack(
            [BEND_RADIUS * np.sin(phi), t, BEND_RADIUS * (np.cos(phi) - 1.0) - t**2 / (2 * VERTICAL_RADIUS)]
        )
        normal = np.column_stack([np.sin(phi), t * np.cos(phi) / VERTICAL_RADIUS, np.cos(phi)])
        self._normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        self._fixed_height = _eye_sockets(s, t) + _cheekbones(s, t) + _muzzle(s, t) + _lips(s, t) + _temples(s, t)
        self._nose_bulk = _nose_bulk(s, t)
        self._cheek = _cheek_volume(s, t)
        self._jaw = _jaw_volume(s, t)
        self._tilt = _forehead_tilt(t)
        self._jaw_weight = _jaw_weight(t)

        wavelength = DETAIL_WAVELENGTH * self.edge_length
        patterns = {
            "forehead_lines": _forehead_lines(s, t, wavelength),
            "glabella_lines": _glabella_lines(s, t, wavelength),
            "crows_feet": _crows_feet(s, t, wavelength),
            "nasolabial_folds": _nasolabial_folds(s, t, wavelength),
            "skin_texture": _skin_texture(s, t, wavelength, np.random.default_rng([seed, 1])),
        }
        self._details = np.stack([DETAIL_DEPTH[name] * patterns[name] for name in HIGH_FACTORS])
        self.template = self.generate({})

    def __repr__(self):
        return (
            f"SyntheticFaceModel(n_vertices={self.n_vertices}, seed={self.seed}, "
            f"age_coupling={self.age_coupling})"
        )

    def _parse(self, factors):
        """Factor values as (B, 1) arrays (B = 1 for scalars) and whether any was an array."""
        if factors is None:
            factors = {}
        if not isinstance(factors, dict):
            raise ValueError(f"factors must be a dict of name -> value, got {type(factors).__name__}")
        unknown = sorted(set(factors) - set(self.factor_names))
        if unknown:
            raise ValueError(f"unknown factor names {unknown}; known factors are {list(self.factor_names)}")
        arrays = {}
        for name, value in factors.items():
            try:
                value = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"factor {name!r} must be a number or a 1-D array, got {value!r}") from None
            if value.ndim > 1:
                raise ValueError(f"factor {name!r} must be a scalar or have shape (B,), got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"factor {name!r} must be finite, got {value}")
            arrays[name] = value
        lengths = {name: v.shape[0] for name, v in arrays.items() if v.ndim == 1}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"factor arrays must share one length B, got lengths {lengths}")
        batch = next(iter(lengths.values()), None)
        if batch == 0:
            raise ValueError("factor arrays must hold at least one mesh, got length 0")
        age = arrays.get(AGE, np.zeros(()))
        if np.any((age < 0.0) | (age > 1.0)):
            raise ValueError(f"age must lie in [0, 1], got {age}")
        full = {
            name: np.broadcast_to(arrays.get(name, np.zeros(())), (batch or 1,))[:, None]
            for name in self.factor_names
        }
        return full, batch is not None

    def generate(self, factors=None) -> np.ndarray:
        """Meshes from factor values, vectorised over meshes.

        Parameters
        ----------
        factors : dict of str -> float or (B,) array_like, optional
            Values by name (``factor_names``); a missing factor is 0, the mean.  Identity factors
            are in standard deviations; detail factors are depths (1 = the ``DETAIL_DEPTH``);
            ``age`` lies in ``[0, 1]``.

        Returns
        -------
        P : (n, 3) float64 array if every value is a scalar, else (B, n, 3)
            Vertex positions (mm) on the template connectivity, un-posed (facing +z).

        Raises
        ------
        ValueError
            For an unknown factor name, a non-finite value, arrays of different lengths, or an
            age outside ``[0, 1]``.
        """
        f, batched = self._parse(factors)
        e = {name: IDENTITY_EFFECT[name] * f[name] for name in LOW_FACTORS}
        s, t = self.uv.T
        age = f[AGE]
        height = (
            self._fixed_height
            + _brow_ridge(s, t, e["brow_height"])
            + _nose(s, t, 1.0 + e["nose_projection"])
            + e["nose_size"] * self._nose_bulk
            + _chin(s, t, e["chin"])
            + (e["cheek_fullness"] - AGE_CHEEK_LOSS * age) * self._cheek
            - AGE_JAW_LOSS * age * self._jaw
            - e["forehead_slope"] * self._tilt
        )
        depth = np.concatenate([f[name] for name in HIGH_FACTORS], axis=1)
        depth = depth * (1.0 + AGE_DETAIL_GAIN * self.age_coupling * age)
        height = height + depth @ self._details

        P = self._base + height[..., None] * self._normal
        P[..., 0] *= (1.0 + e["face_width"]) * (1.0 + e["jaw_width"] * self._jaw_weight)
        P[..., 1] *= 1.0 + e["face_length"]
        return P if batched else P[0]

    def factor_deformation(self, name: str, value: float = 1.0) -> np.ndarray:
        """Displacement from the mean face that one factor makes on its own.

        Parameters
        ----------
        name : str
            One of ``factor_names``.
        value : float
            The factor's value; every other factor stays 0.

        Returns
        -------
        D : (n, 3) float64 array
            ``generate({name: value}) - template``.
        """
        if name not in self.factor_names:
            raise ValueError(f"unknown factor name {name!r}; known factors are {list(self.factor_names)}")
        if not np.isscalar(value):
            raise ValueError(f"value must be a scalar, got {value!r}")
        return self.generate({name: value}) - self.template


# --------------------------------------------------------------------------------------------
# data sets


@dataclass
class FaceDataset:
    """A stack of meshes sharing one connectivity, with whatever is known about how they were made.

    Attributes
    ----------
    vertices : (B, n, 3) float64 array
        Vertex positions of each mesh, in its own pose (mm for synthetic faces).
    faces : (m, 3) int64 array
        Shared triangles.
    factors : dict of str -> (B,) float64 array
        Ground-truth factor values (synthetic faces); empty for loaded folders.
    rotations : (B, 3, 3) float64 array or None
        Rigid pose of each mesh: ``vertices[b] = unposed[b] @ rotations[b].T + translations[b]``.
    translations : (B, 3) float64 array or None
    model : SyntheticFaceModel or None
        The generator, so that a face can be regenerated from its factors.
    names : list of str
        One name per mesh (the file stem for loaded folders).
    """

    vertices: np.ndarray
    faces: np.ndarray
    factors: dict = field(default_factory=dict)
    rotations: np.ndarray | None = None
    translations: np.ndarray | None = None
    model: SyntheticFaceModel | None = None
    names: list = field(default_factory=list)

    def __len__(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[1]

    def unposed(self) -> np.ndarray:
        """Undo each mesh's rigid pose: (B, n, 3) positions in the generator's frame."""
        if self.rotations is None:
            raise ValueError("this data set stores no rigid poses (it was not generated)")
        return (self.vertices - self.translations[:, None, :]) @ self.rotations

    def subset(self, index) -> "FaceDataset":
        """The meshes at ``index`` (an int array or slice) as a new data set sharing the faces."""
        index = np.arange(len(self))[index]
        return replace(
            self,
            vertices=self.vertices[index],
            factors={name: v[index] for name, v in self.factors.items()},
            rotations=None if self.rotations is None else self.rotations[index],
            translations=None if self.translations is None else self.translations[index],
            names=[self.names[i] for i in index],
        )


def _streams(seed):
    """Independent random streams of a data set: identity, details, age, pose axes, pose sizes.

    Every stream is filled one mesh (one row) at a time, so the first ``k`` meshes drawn do not
    depend on how many are drawn in all.
    """
    return [np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(5)]


def sample_factors(n_meshes: int, seed: int = 0) -> dict:
    """Draw factor values for ``n_meshes`` faces.

    Identity factors are standard normal, detail depths uniform in ``[0.5, 1]`` and age uniform in
    ``[0, 1]``; the first ``k`` faces do not depend on ``n_meshes``.

    Parameters
    ----------
    n_meshes : int
    seed : int

    Returns
    -------
    factors : dict of str -> (n_meshes,) float64 array, in ``SyntheticFaceModel.factor_names`` order
    """
    low, high, age, _, _ = _streams(seed)
    identity = low.standard_normal((n_meshes, len(LOW_FACTORS)))
    depth = high.uniform(0.5, 1.0, (n_meshes, len(HIGH_FACTORS)))
    factors = dict(zip(LOW_FACTORS, identity.T.copy()))
    factors.update(zip(HIGH_FACTORS, depth.T.copy()))
    factors[AGE] = age.uniform(0.0, 1.0, n_meshes)
    return factors


def sample_poses(n_meshes: int, seed: int = 0, max_angle: float = 30.0, max_shift: float = 40.0):
    """Random rigid poses for ``n_meshes`` meshes; the first ``k`` do not depend on ``n_meshes``.

    Parameters
    ----------
    n_meshes : int
    seed : int
    max_angle : float
        Rotations turn about a uniformly random axis by an angle uniform in ``[0, max_angle]``
        degrees.
    max_shift : float
        Translations are uniform in ``[-max_shift, max_shift]`` along each axis.

    Returns
    -------
    rotations : (n_meshes, 3, 3) float64 array
        Proper rotations.
    translations : (n_meshes, 3) float64 array
    """
    *_, axes, sizes = _streams(seed)
    axis = axes.standard_normal((n_meshes, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    u = sizes.uniform(0.0, 1.0, (n_meshes, 4))
    rotations = Rotation.from_rotvec(axis * np.deg2rad(max_angle) * u[:, :1]).as_matrix()
    return rotations, max_shift * (2.0 * u[:, 1:] - 1.0)


def synthetic_faces(
    n_meshes: int = 200,
    n_vertices: int = 3500,
    seed: int = 0,
    age_coupling: float = 0.8,
    rigid: bool = True,
    max_angle: float = 30.0,
    max_shift: float = 40.0,
    model_seed: int = 0,
) -> FaceDataset:
    """A data set of synthetic faces with their ground-truth factors, each in a random pose.

    Parameters
    ----------
    n_meshes : int
        Number of faces, at least 1.
    n_vertices : int
        Template resolution, in ``[200, 50000]``.
    seed : int
        Seeds the factors and poses: the same seed gives the same arrays, and the first ``k``
        faces do not depend on ``n_meshes``.
    age_coupling : float
        In ``[0, 1]``; see :class:`SyntheticFaceModel`.
    rigid : bool
        Give every mesh a random rigid pose (the alignment step's work); otherwise all face +z.
    max_angle : float
        Largest rotation angle (degrees), about a uniformly random axis.
    max_shift : float
        Largest translation along each axis (mm).
    model_seed : int
        Seed of the template (lattice jitter, skin texture), kept apart from ``seed`` so that data
        sets drawn with different seeds share one connectivity.

    Returns
    -------
    FaceDataset
        ``vertices`` (B, n, 3) in mm, ``factors`` from :func:`sample_factors`, ``rotations`` and
        ``translations`` from :func:`sample_poses`, the ``model`` and ``names`` ``face_0000``, ...

    Notes
    -----
    Posed mesh :math:`b`: :math:`P_b = G(z_b) R_b^\\top + t_b` with :math:`G` the generator,
    :math:`R_b` a rotation by an angle uniform in ``[0, max_angle]`` about a uniform axis and
    :math:`t_b` uniform in ``[-max_shift, max_shift]^3``.

    Used in: ``00_synthetic_faces.ipynb`` and the default data of every later notebook.
    """
    if isinstance(n_meshes, bool) or not isinstance(n_meshes, (int, np.integer)) or n_meshes < 1:
        raise ValueError(f"n_meshes must be an integer >= 1, got {n_meshes!r}")
    if not 0.0 <= max_angle <= 180.0:
        raise ValueError(f"max_angle must be in [0, 180] degrees, got {max_angle}")
    if not max_shift >= 0.0:
        raise ValueError(f"max_shift must be >= 0, got {max_shift}")
    model = SyntheticFaceModel(n_vertices, seed=model_seed, age_coupling=age_coupling)
    factors = sample_factors(int(n_meshes), seed)
    P = model.generate(factors)
    if rigid:
        rotations, translations = sample_poses(int(n_meshes), seed, max_angle, max_shift)
        P = P @ np.swapaxes(rotations, 1, 2) + translations[:, None, :]
    else:
        rotations = np.broadcast_to(np.eye(3), (n_meshes, 3, 3)).copy()
        translations = np.zeros((n_meshes, 3))
    return FaceDataset(
        vertices=P,
        faces=model.faces,
        factors=factors,
        rotations=rotations,
        translations=translations,
        model=model,
        names=[f"face_{i:04d}" for i in range(n_meshes)],
    )


def load_mesh_folder(path, pattern: str = "*") -> FaceDataset:
    """Load a folder of OBJ/PLY/OFF meshes that share one connectivity, sorted by file name.

    Parameters
    ----------
    path : str or os.PathLike
        The folder.
    pattern : str
        Glob pattern the file names must match (e.g. ``"*.obj"``); only mesh suffixes count.

    Returns
    -------
    FaceDataset
        ``vertices`` (B, n, 3), the shared ``faces``, ``names`` the file stems; no factors, poses
        or model.

    Raises
    ------
    FileNotFoundError
        If the folder does not exist.
    NotADirectoryError
        If ``path`` is a file.
    ValueError
        If no mesh file matches, or a mesh's vertex count or faces differ from the first file's
        (naming that file).

    Used in: ``00_synthetic_faces.ipynb`` (bring your own data).
    """
    folder = Path(path)
    if not folder.exists():
        raise FileNotFoundError(f"no folder at {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder} is a file, not a folder of meshes")
    files = sorted(p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise ValueError(f"no {'/'.join(MESH_SUFFIXES)} files matching {pattern!r} in {folder}")
    V0, F0 = load_mesh(files[0])
    stack = [V0]
    for file in files[1:]:
        V, F = load_mesh(file)
        if V.shape[0] != V0.shape[0]:
            raise ValueError(
                f"{file.name} has {V.shape[0]} vertices but {files[0].name} has {V0.shape[0]}; "
                "all meshes must share one connectivity"
            )
        if F.shape != F0.shape or not np.array_equal(F, F0):
            if F.shape != F0.shape:
                what = f"{F.shape[0]} faces against {F0.shape[0]}"
            else:
                f = int(np.flatnonzero((F != F0).any(axis=1))[0])
                what = f"face {f} is {F[f].tolist()} there and {F0[f].tolist()} in {files[0].name}"
            raise ValueError(
                f"{file.name} has different faces from {files[0].name} ({what}); "
                "all meshes must share one connectivity"
            )
        stack.append(V)
    return FaceDataset(vertices=np.stack(stack), faces=F0, names=[p.stem for p in files])


def train_val_test_split(n: int, fractions=(0.85, 0.05, 0.10), seed: int = 0):
    """Deterministic random split of ``n`` items into training, validation and test indices.

    Parameters
    ----------
    n : int
        Number of items, at least 1.
    fractions : 3 floats
        Non-negative shares of (train, val, test), summing to 1.
    seed : int

    Returns
    -------
    train_idx, val_idx, test_idx : int64 arrays, each sorted
        Disjoint and together ``0 .. n-1``.  The validation and test sizes are
        ``round(fraction * n)``; training gets the rest (200 -> 170 / 10 / 20).

    Used in: ``00_synthetic_faces.ipynb``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    fractions = np.asarray(fractions, dtype=np.float64)
    if fractions.shape != (3,) or np.any(~np.isfinite(fractions)) or np.any(fractions < 0):
        raise ValueError(f"fractions must be three non-negative numbers, got {fractions.tolist()}")
    if abs(fractions.sum() - 1.0) > 1e-9:
        raise ValueError(f"fractions must sum to 1, got {fractions.tolist()} (sum {fractions.sum():.6g})")
    n_val, n_test = (int(np.floor(f * n + 0.5)) for f in fractions[1:])
    if n_val + n_test > n:
        raise ValueError(f"fractions {fractions.tolist()} leave no room for {n} items")
    order = np.random.default_rng(seed).permutation(n)
    val, test, train = np.split(order, [n_val, n_val + n_test])
    return np.sort(train), np.sort(val), np.sort(test)


# --------------------------------------------------------------------------------------------
# a deliberately irregular test mesh


def _graded_columns(n_columns, grading, a, b):
    """Lattice points of a graded rectangle before jitter: (points (n, 2), local spacing (n,))."""
    s = np.linspace(0.0, 1.0, n_columns + 1)
    if grading == 1.0:
        x = a * s
        gap = np.full(s.shape, a / n_columns)
    else:
        log_g = np.log(grading)
        x = -a * np.log1p(-s * (1.0 - 1.0 / grading)) / log_g
        x[-1] = a  # log1p leaves it a rounding away from the corner
        gap = a * (1.0 - 1.0 / grading) / (n_columns * log_g) * grading ** (x / a)
    spacing = gap * 2.0 / np.sqrt(3.0)  # columns a triangle's height apart: near-equilateral
    rows = np.maximum(1, np.rint(b / spacing)).astype(np.int64)
    odd = np.arange(n_columns + 1) % 2
    # Odd columns sit half a row off (staggered lattice) and add both corners back: r + 2 points.
    counts = rows + 1 + odd
    column = np.repeat(np.arange(n_columns + 1), counts)
    j = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    step = b / rows[column]
    y = np.where(odd[column] == 1, np.clip((j - 0.5) * step, 0.0, b), j * step)
    y[j == counts[column] - 1] = b  # the top corner exactly, not a rounding below it
    return np.column_stack([x[column], y]), spacing[column]


def graded_rectangle(n_vertices: int = 1500, grading: float = 6.0, size=(2.0, 1.25),
                     jitter: float = 0.15, seed: int = 0):
    """A flat rectangle whose triangles grow steadily from one end to the other.

    A test mesh for anything that should not depend on the tessellation, such as the eigenvalues
    of the Laplacian: the continuous answers on a rectangle are known in closed form.

    Parameters
    ----------
    n_vertices : int
        About this many vertices, in ``[30, 200000]``: the count is the nearest a whole number
        of lattice columns gives, within 3 % from a few hundred vertices up (coarser below).
    grading : float
        Ratio, at least 1, of the local edge length at ``x = a`` to that at ``x = 0``; vertex
        density falls by ``grading**2`` from left to right.  1 gives a uniform lattice.
    size : (float, float)
        Side lengths ``(a, b)``, positive.
    jitter : float
        Random displacement of each interior vertex, in each coordinate, up to this fraction of
        the local edge length; in ``[0, 0.3]``.
    seed : int
        Seed of the jitter.

    Returns
    -------
    V : (n, 3) float64 array
        Vertex positions in the plane ``z = 0``, with ``0 <= x <= a`` and ``0 <= y <= b``; the four
        corners and the straight sides are kept exactly.
    F : (m, 3) int64 array
        Delaunay triangles, counter-clockwise seen from ``+z``.

    Notes
    -----
    The local edge length is :math:`h(x) = h_0\\, g^{x/a}` with :math:`g` the grading: vertical
    columns of points sit at :math:`x(s) = -\\tfrac{a}{\\ln g} \\ln\\!\\big(1 - s (1 - g^{-1})\\big)`
    for equally spaced :math:`s \\in [0, 1]` (so that :math:`dx/ds \\propto g^{x/a}`), a triangle's
    height :math:`\\tfrac{\\sqrt3}{2} h` apart, each holding points :math:`\\approx h` apart in
    :math:`y`, every other column staggered by half a step.  Interior points are jittered, and the
    whole set is Delaunay-triangulated.

    With free (Neumann) boundary conditions the Laplacian eigenvalues of the rectangle are
    :math:`\\lambda_{ij} = \\pi^2 \\big((i/a)^2 + (j/b)^2\\big)`, with eigenfunctions
    :math:`\\cos(i\\pi x / a) \\cos(j \\pi y / b)`, whatever the tessellation.

    Used in: ``01_laplacian_eigenbases.ipynb`` (why the mass matrix matters).
    """
    if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)):
        raise ValueError(f"n_vertices must be an integer, got {n_vertices!r}")
    if not 30 <= n_vertices <= 200_000:
        raise ValueError(f"n_vertices must be in [30, 200000], got {n_vertices}")
    if not (np.isscalar(grading) and np.isfinite(grading) and grading >= 1.0):
        raise ValueError(f"grading must be a finite number >= 1, got {grading!r}")
    try:
        a, b = (float(side) for side in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be two side lengths (a, b), got {size!r}") from None
    if not (np.isfinite(a) and np.isfinite(b) and a > 0 and b > 0):
        raise ValueError(f"size must be two positive side lengths, got {size!r}")
    if not (np.isscalar(jitter) and 0.0 <= jitter <= 0.3):
        raise ValueError(f"jitter must be a number in [0, 0.3], got {jitter!r}")
    grading = float(grading)

    def count(columns):
        return len(_graded_columns(columns, grading, a, b)[0])

    lo, hi = 1, 2
    while count(hi) < n_vertices:
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if count(mid) < n_vertices else (lo, mid)
    columns = min((lo, hi), key=lambda c: abs(count(c) - n_vertices))
    uv, spacing = _graded_columns(columns, grading, a, b)

    eps = 1e-9 * max(a, b)
    interior = (uv[:, 0] > eps) & (uv[:, 0] < a - eps) & (uv[:, 1] > eps) & (uv[:, 1] < b - eps)
    shift = np.random.default_rng(seed).uniform(-jitter, jitter, uv.shape) * spacing[:, None]
    uv[interior] += shift[interior]

    F = scipy.spatial.Delaunay(uv).simplices.astype(np.int64)
    p, q, r = (uv[F[:, c]] for c in range(3))
    cross = (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])
    # Points along a straight side are collinear; qhull may close three of them into a sliver of
    # zero area, which carries no geometry and would break the cotangents.
    keep = np.abs(cross) > 1e-9 * spacing[F].min(axis=1) ** 2
    F, cross = F[keep], cross[keep]
    F[cross < 0] = F[cross < 0][:, [0, 2, 1]]
    V = np.column_stack([uv, np.zeros(len(uv))])
    return V, F
