"""The synthetic face generator: identities x expressions x per-face detail, every parameter known.

The paper's face scans are not public, so ``dsm_lite`` generates faces.  They are built to be as
hard as scans in the ways the method's claims depend on:

* **identity** factors (face width and length, jaw, chin, cheeks, nose size and projection, eye
  spacing, lips, brow, forehead) are broad deformations, some of them parts that move (the eyes,
  the brow ridge), so they are not all linear in the vertex positions; the identity also places
  the wrinkles (the brow carries the forehead lines, the eyes the crow's feet);
* **expressions** are motions: the jaw turns about a hinge (up to ``JAW_MAX_ANGLE`` degrees,
  skinned with smooth weights, through a mouth slit cut between the lips), the mouth corners move
  along curved paths (smile, frown, pucker), the brows rise and knit, the eyes squint and the
  cheeks puff.  Tangential motions slide the skin over the curved head, so they rotate it too;
* **detail** (forehead and glabella lines, crow's feet, nasolabial folds) differs from face to
  face: a few parameters per face place, space, orient, count and deepen each family, and a fresh
  band-limited skin field is drawn per face as a small share of it.  Wavelengths are at least
  about 5.5 edge lengths, within what the deformation representation carries;
* **couplings between the bands**: age removes cheek and jaw volume (low band) and deepens every
  detail (high band), with strength ``age_coupling``; expressions deepen their own wrinkles (a
  brow raise the forehead lines, a frown of the brows the glabella lines, a squint and a smile the
  crow's feet, a smile the nasolabial folds), with strength ``expression_coupling``.

Geometry, in millimetres
------------------------
A fixed set of points in a parameter ellipse (``uv``: horizontal arc length ``s`` and height ``t``)
is triangulated once, with a slit along the line between the lips whose vertices are doubled (one
copy for each lip), so the template is a disc with one hole.  Each mesh places the points on a
*base* surface, a cylinder of radius ``BEND_RADIUS`` around the vertical axis that also curves back
at the top and bottom, and lifts them along the base normal by a height field: a sum of small,
smooth, named facial parts and the details.  Expressions then move the points over the base
surface (a warp of ``(s, t)``), add heights of their own, and finally turn the lower face about
the jaw hinge.  The face is about 140 mm wide and 190 mm tall, looks along +z and has +y up; the
origin lies between the eyes and the tip of the nose.

The facial parts have fixed sizes in millimetres, but the details' wavelengths are set in edge
lengths of the template, so a finer template carries finer wrinkles.  The split at k = 4 % of n
eigenvectors cuts at a wavelength of about 9 edge lengths at every resolution, so "identity and
expression below the split, details above it" holds from 2,500 to 15,000 vertices alike.

Used in: ``00_synthetic_faces.ipynb`` and every later notebook (their default data).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import scipy.spatial

from dsm_lite._checks import check_int
from dsm_lite.laplacian import cotan_laplacian, mass_matrix
from dsm_lite.mesh import edge_face_counts

__all__ = [
    "SyntheticFaceModel",
    "IDENTITY_FACTORS",
    "EXPRESSION_FACTORS",
    "DETAIL_FACTORS",
    "DETAIL_SHAPE",
    "AGE",
    "IDENTITY_EFFECT",
    "DETAIL_DEPTH",
    "DETAIL_WAVELENGTH",
    "AGE_DETAIL_GAIN",
    "EXPRESSION_DETAIL_GAIN",
    "JAW_MAX_ANGLE",
]

#: Identity factors: standard-normal values, broad deformations (low band).
IDENTITY_FACTORS = (
    "face_width",
    "face_length",
    "jaw_width",
    "chin",
    "cheek_fullness",
    "nose_size",
    "nose_projection",
    "eye_spacing",
    "lip_fullness",
    "brow_height",
    "forehead_slope",
)
#: Expression factors: intensities in [0, 1], motions (low band).
EXPRESSION_FACTORS = (
    "jaw_open",
    "smile",
    "frown",
    "pucker",
    "brow_raise",
    "brow_furrow",
    "squint",
    "cheek_puff",
)
#: Detail factors: non-negative depths of each detail family (high band); age and expressions
#: deepen them.
DETAIL_FACTORS = (
    "forehead_lines",
    "glabella_lines",
    "crows_feet",
    "nasolabial_folds",
    "skin_texture",
)
AGE = "age"

#: Shape parameters of the details: ``name: (low, high, default)``, drawn uniformly per face.
#: Spacings are wavelengths in edge lengths of the template; offsets are in mm, angles in degrees;
#: counts are the (continuous) number of lines a family spans; ``wrinkle_irregularity`` scales how
#: far each line strays from the family's regular pattern (0: evenly spaced lines of one length and
#: depth) in the way the integer ``wrinkle_seed`` draws; ``skin_seed`` (an integer) draws the skin
#: field.
DETAIL_SHAPE = {
    "forehead_spacing": (5.5, 7.0, 6.25),
    "forehead_count": (2.0, 3.5, 3.0),
    "forehead_offset": (-6.0, 6.0, 0.0),
    "forehead_tilt": (-8.0, 8.0, 0.0),
    "forehead_bow": (-2.0, 8.0, 4.0),
    "forehead_width": (24.0, 42.0, 34.0),
    "glabella_spacing": (5.5, 7.5, 6.0),
    "glabella_count": (1.0, 2.0, 1.5),
    "glabella_angle": (-15.0, 15.0, 0.0),
    "glabella_offset": (-5.0, 5.0, 0.0),
    "crows_spacing": (5.5, 7.5, 6.0),
    "crows_count": (1.5, 3.5, 2.5),
    "crows_angle": (-20.0, 20.0, 0.0),
    "crows_radius": (14.0, 22.0, 18.0),
    "crows_asymmetry": (-15.0, 15.0, 0.0),
    "nasolabial_spacing": (5.5, 7.0, 6.0),
    "nasolabial_offset": (-4.0, 4.0, 0.0),
    "nasolabial_curve": (-1.0, 1.0, 0.0),
    "nasolabial_length": (0.7, 1.3, 1.0),
    "nasolabial_asymmetry": (-3.0, 3.0, 0.0),
    "wrinkle_irregularity": (0.5, 1.0, 0.75),
}
SKIN_SEED, WRINKLE_SEED = "skin_seed", "wrinkle_seed"

#: Half-extents of the parameter ellipse (mm): horizontal arc length and height.
HALF_WIDTH, HALF_HEIGHT = 82.0, 95.0
#: Radius of the base cylinder around the vertical axis, and of the vertical curvature (mm).
BEND_RADIUS, VERTICAL_RADIUS = 80.0, 150.0
#: The mouth slit: height of the line between the lips and the arc length of each corner (mm).
MOUTH_T, MOUTH_CORNER = -51.5, 24.0
#: The jaw hinge: an axis along x through (y, z) = JAW_HINGE (mm), behind the face.  It lies below
#: the real joint's height because the jaw also glides forward as it opens, which turns the chin
#: more downwards than a rotation about the joint alone would.
JAW_HINGE = (-30.0, -80.0)
#: Jaw opening at ``jaw_open = 1`` (degrees).
JAW_MAX_ANGLE = 25.0
#: What one unit (one standard deviation) of each identity factor does.
IDENTITY_EFFECT = {
    "face_width": 0.05,  # relative widening in x
    "face_length": 0.04,  # relative lengthening in y
    "jaw_width": 0.07,  # relative widening in x of the lower face
    "chin": 3.0,  # mm more chin
    "cheek_fullness": 3.0,  # mm more cheek
    "nose_size": 2.5,  # mm of broad swelling over the lower nose
    "nose_projection": 0.15,  # relative growth of the nose's height
    "eye_spacing": 2.5,  # mm further apart each eye
    "lip_fullness": 1.5,  # mm of broad swelling over the lips
    "brow_height": 2.5,  # mm higher brow ridge (and the forehead lines with it)
    "forehead_slope": 0.12,  # mm tilted back per mm above the brow
}
#: Mean wavelength of the details, in edge lengths of the template lattice.
DETAIL_WAVELENGTH = 6.0
#: Depth (mm) of each detail at factor value 1, age 0 and a neutral expression.
DETAIL_DEPTH = {
    "forehead_lines": 0.5,
    "glabella_lines": 0.5,
    "crows_feet": 0.45,
    "nasolabial_folds": 0.6,
    "skin_texture": 0.055,
}
#: At age 1 and full coupling the details are ``1 + AGE_DETAIL_GAIN`` times deeper than at age 0.
AGE_DETAIL_GAIN = 3.0
#: At full intensity and full coupling an expression makes its wrinkles ``1 + gain`` times deeper:
#: ``detail: {expression: gain}``.
EXPRESSION_DETAIL_GAIN = {
    "forehead_lines": {"brow_raise": 1.5},
    "glabella_lines": {"brow_furrow": 1.5},
    "crows_feet": {"squint": 1.5, "smile": 0.75},
    "nasolabial_folds": {"smile": 1.5},
}
#: Volume (peak depth, mm) that age 1 removes from each cheek and each side of the jaw.
AGE_CHEEK_LOSS, AGE_JAW_LOSS = 3.5, 2.5
#: Largest identity factor ``generate`` accepts, in standard deviations.
MAX_IDENTITY = 5.0
#: Vertex counts a model accepts: fewer cannot hold a face, more is a memory accident.
MIN_VERTICES, MAX_VERTICES = 200, 50_000
#: People and meshes generated at once; they bound the temporary arrays of ``generate``.
_PEOPLE_CHUNK, _CHUNK = 32, 128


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


def _ricker(d):
    """Zero-mean groove profile (a Ricker wavelet): -1 at ``d = 0``, raised shoulders either side.

    Its spectrum peaks at a wavelength of ``2 pi / sqrt(2)`` = 4.44 units of ``d``.
    """
    return -(1.0 - d**2) * np.exp(-0.5 * d**2)


RICKER_WAVELENGTH = 2.0 * np.pi / np.sqrt(2.0)


# --------------------------------------------------------------------------------------------
# facial parts: heights (mm) along the base normal, as functions of the parameter point (s, t)


def _eye_sockets(s, t, spread):
    """Orbits: deep hollows under the brow, each holding an almond-shaped eyeball and lids.

    ``spread`` (mm) moves both eyes away from the midline.
    """
    socket = -11.0 * _pair(s, t, 32.0 + spread, 17.0, 14.0, 10.0)
    eyeball = 6.5 * _pair(s, t, 32.0 + spread, 15.0, 9.5, 4.5)
    lid_crease = -1.5 * _pair(s, t, 31.0 + spread, 21.0, 9.0, 2.5)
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
    """Upper and lower lips tapering to the mouth corners and meeting at the slit, and the fold
    under the lower lip."""
    q = s / MOUTH_CORNER  # 0 on the midline, 1 at the mouth corners
    taper = np.exp(-(q**2) - 1.5 * q**6)
    upper = 3.2 * taper * np.exp(-0.5 * ((t - MOUTH_T - 4.0 + 2.5 * q**2) / 2.8) ** 2)
    lower = 3.8 * taper * np.exp(-0.5 * ((t - MOUTH_T + 5.0 - 3.0 * q**2) / 3.4) ** 2)
    corners = -1.5 * _pair(s, t, MOUTH_CORNER + 1.0, MOUTH_T, 3.0, 3.0)
    sulcus = -2.5 * np.exp(-0.5 * ((t + 67.0) / 4.0) ** 2) * np.exp(-0.5 * (s / 20.0) ** 2)
    return upper + lower + corners + sulcus


def _lip_bulk(s, t):
    """A broad swelling (unit peak) over both lips: fuller lips, kept smooth for the low band like
    the nose's."""
    return _bump(s, t, 0.0, MOUTH_T, 16.0, 9.0)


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
# details: unit-depth patterns placed, spaced, oriented and counted by each face's parameters.
# ``d`` is a wavelength in mm; every parameter broadcasts as (B, 1) against (n,) points.


#: Most lines a family draws: forehead lines, glabella furrows per side, crow's-feet lines per eye.
MAX_LINES = {"forehead": 5, "glabella": 2, "crows": 4}


def _line_variation(seeds, irregularity):
    """Each person's own irregularity of every line, drawn from their ``wrinkle_seed`` and scaled
    by their ``wrinkle_irregularity`` (C, 1): (C, E) arrays of offsets across the line (in
    wavelengths), shifts along it (mm), length factors, depth factors and turns (degrees), for
    each family of ``MAX_LINES``."""
    out = {}
    for family, E in MAX_LINES.items():
        sides = 2 if family != "forehead" else 1
        rows = []
        for seed in seeds:
            rng = np.random.default_rng([int(seed), 11, len(out)])
            rows.append(rng.uniform(0.0, 1.0, (5, sides * E)))
        u = 2.0 * np.stack(rows) - 1.0  # (C, 5, elements), uniform in [-1, 1]
        out[family] = {
            "across": 0.2 * irregularity * u[:, 0],
            "along": 20.0 * irregularity * u[:, 1],
            "length": 1.0 + 0.6 * irregularity * u[:, 2],
            "depth": 1.0 - 0.3 * irregularity * (1.0 + u[:, 3]),
            "turn": 12.0 * irregularity * u[:, 4],
        }
    return out


def _count_weight(index, count):
    """How much of element ``index`` (0, 1, ...) a continuous ``count`` draws: 1 for the first
    ``floor(count)``, the fraction for the next, 0 after; so depth varies continuously with count."""
    return np.clip(count - index, 0.0, 1.0)


def _window(x, half_length, soft):
    """1 inside ``|x| < half_length``, falling smoothly to 0 over ``soft`` mm at the ends."""
    return _sigmoid((half_length - np.abs(x)) / soft)


def _grooves(across, along, half_length, d):
    """Line grooves: a Ricker profile (zero mean) across the line, fading out at its two ends."""
    return _ricker(across / (d / RICKER_WAVELENGTH)) * _window(along, half_length, 0.3 * d)


def _forehead_lines(s, t, d, count, offset, tilt, bow, width, brow, vary):
    """Horizontal lines across the forehead, ``count`` of them about ``d`` apart, bowing up at the
    sides, each with its own offset, extent and depth (``vary``).

    ``offset`` and ``brow`` (mm) move them up, ``tilt`` (degrees) turns them, ``bow`` (mm) is how
    far they rise 40 mm from the midline, ``width`` (mm) is their typical half-length.
    """
    E = MAX_LINES["forehead"]
    j = np.arange(E)
    d3, count3 = d[..., None], count[..., None]
    centre = (64.0 + offset + brow)[..., None] + (j[:, None] - 0.5 * (count3 - 1.0) + vary["across"][..., None]) * d3
    angle = np.deg2rad(tilt[..., None] + vary["turn"][..., None] * 0.5)
    across = np.cos(angle) * (t - centre) - np.sin(angle) * s - bow[..., None] * (s / 40.0) ** 2
    along = s - vary["along"][..., None]
    # a line centred too low to clear the brow is left out (as a whole, so every groove keeps a
    # zero mean and nothing leaks into the low band)
    clear = _sigmoid((centre - 44.0 - brow[..., None]) / 3.0)
    weight = (vary["depth"] * _count_weight(j, count))[..., None] * clear
    lines = _grooves(across, along, width[..., None] * vary["length"][..., None], d3)
    return (weight * lines).sum(axis=-2)


def _glabella_lines(s, t, d, count, angle, offset, brow, vary):
    """Vertical furrows between the brows, ``count`` on each side about ``d`` apart, leaning by
    ``angle`` (degrees: positive spreads them upwards), each with its own offset, extent, lean and
    depth (``vary``); ``offset`` and ``brow`` move them up."""
    E = MAX_LINES["glabella"]
    j = np.arange(2 * E) % E
    side = np.where(np.arange(2 * E) < E, 1.0, -1.0)
    d3 = d[..., None]
    t0 = (34.0 + offset + brow)[..., None]
    lean = np.tan(np.deg2rad(side[:, None] * (angle[..., None] + vary["turn"][..., None])))
    position = side[:, None] * (0.35 + j[:, None] + 0.5 * vary["across"][..., None]) * d3
    along = t - t0 - vary["along"][..., None] * 0.25
    across = s - position - lean * along
    weight = (vary["depth"] * _count_weight(j, count))[..., None]
    return (weight * _grooves(across, along, 9.0 * vary["length"][..., None], d3)).sum(axis=-2)


def _crows_feet(s, t, d, count, angle, radius, asymmetry, spread, vary):
    """Fans of ``count`` lines radiating from the outer corner of each eye, from ``radius`` mm out
    (where they are ``d`` apart, and further apart beyond), turned by ``angle`` (degrees; the left
    fan by ``asymmetry`` degrees more), each line with its own turn, extent and depth (``vary``)."""
    E = MAX_LINES["crows"]
    j = np.arange(2 * E) % E
    side = np.where(np.arange(2 * E) < E, 1.0, -1.0)
    d3, r3, count3 = d[..., None], radius[..., None], count[..., None]
    dx = side[:, None] * s - (45.0 + spread)[..., None]
    dy = t - 15.0
    r = np.hypot(dx, dy)
    turn = angle[..., None] + 0.5 * (1.0 - side[:, None]) * asymmetry[..., None] + vary["turn"][..., None]
    ray = np.deg2rad(turn) + (j[:, None] - 0.5 * (count3 - 1.0)) * d3 / r3
    phi = np.arctan2(dy, dx) - ray
    half = 0.4 * r3 * vary["length"][..., None]
    across, along = r * np.sin(phi), r * np.cos(phi) - r3 - half - 0.1 * vary["along"][..., None]
    weight = (vary["depth"] * _count_weight(j, count))[..., None]
    fan = _grooves(across, along, half, d3) * (np.cos(phi) > 0)
    return (weight * fan).sum(axis=-2)


def _nasolabial_folds(s, t, d, offset, curve, length, asymmetry):
    """Creases from each nose wing to the mouth corner, with the cheek bulging over them.

    Across the crease the profile is a Ricker wavelet (a groove with raised shoulders) plus an odd
    part (the bulge on the cheek side); both integrate to zero, so the fold carries no broad
    offset that would leak into the low band.  ``offset`` (mm) moves the crease sideways,
    ``curve`` bends it, ``length`` stretches it down, ``asymmetry`` (mm) moves the left crease
    out and the right one in.
    """
    top = -20.0
    u = (top - t) / 38.0
    bend = 4.0 * (1.0 + 1.5 * curve)
    path = 17.0 + offset - 0.5 * asymmetry * np.tanh(s / 3.0) + 16.0 * u + bend * u * (1.0 - u)
    slope = -(16.0 + bend * (1.0 - 2.0 * u)) / 38.0
    x = (np.abs(s) - path) / np.sqrt(1.0 + slope**2) / (d / RICKER_WAVELENGTH)
    profile = _ricker(x) + 0.15 * x * np.exp(-0.5 * x**2)
    return profile * np.exp(-0.5 * ((t - top + 19.0) / (11.0 * length)) ** 2)


def _rim_fade(s, t):
    """1 over the face, falling to 0 just inside the outer rim: no detail reaches the outline."""
    return _sigmoid((0.9 - np.hypot(s / HALF_WIDTH, t / HALF_HEIGHT)) / 0.04)


def _skin_field(s, t, d, seeds, n_waves=32):
    """Band-limited noise of unit RMS per face: plane waves with random directions, wavelengths
    (``d`` to 1.3 ``d``) and phases, drawn from each face's ``skin_seed``."""
    out = np.empty((len(seeds), len(s)))
    for b, seed in enumerate(seeds):
        rng = np.random.default_rng([int(seed), 7])
        direction = rng.uniform(0.0, 2.0 * np.pi, n_waves)
        length = rng.uniform(1.0, 1.3, n_waves) * d
        phase = rng.uniform(0.0, 2.0 * np.pi, n_waves)
        k = (2.0 * np.pi / length)[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=1)
        waves = np.cos(k[:, :1] * s + k[:, 1:] * t + phase[:, None])
        out[b] = np.sqrt(2.0 / n_waves) * waves.sum(axis=0)
    return out


# --------------------------------------------------------------------------------------------
# expressions: warps of the parameter point (mm) and heights (mm), each at intensity a in [0, 1]


def _arc(a, radius, sweep, start, turn):
    """Displacement along a circular arc: ``radius`` mm, ``sweep`` degrees at a = 1, leaving in
    direction ``start`` (degrees from +s) and bending by ``turn`` (+1 left, -1 right)."""
    theta = a * np.deg2rad(sweep)
    c0, s0 = np.cos(np.deg2rad(start)), np.sin(np.deg2rad(start))
    along, across = radius * np.sin(theta), turn * radius * (1.0 - np.cos(theta))
    return along * c0 - across * s0, along * s0 + across * c0


def _expression_shapes(s, t):
    """The fixed spatial fields (n,) that expression intensities scale (computed once per model)."""
    return {
        # how far the skin follows a mouth corner, and which way sideways (odd in s)
        "corner": _bump(np.abs(s), t, MOUTH_CORNER, MOUTH_T, 14.0, 12.0),
        "corner_side": np.tanh(s / 6.0),
        "smile_cheeks": _pair(s, t, 40.0, -30.0, 12.0, 10.0),
        "frown_chin": _bump(s, t, 0.0, -76.0, 12.0, 8.0),
        "lips": _bump(s, t, 0.0, MOUTH_T, 22.0, 10.0),
        "pout": _bump(s, t, 0.0, MOUTH_T, 14.0, 7.0),
        "brows_up": _sigmoid((t - 19.0) / 7.0) * np.exp(-0.5 * ((t - 34.0) / 26.0) ** 2)
        * np.exp(-0.5 * (s / 60.0) ** 2),
        "knit": _bump(np.abs(s), t, 16.0, 30.0, 12.0, 8.0),
        "knit_side": np.tanh(s / 8.0),
        "glabella": _bump(s, t, 0.0, 32.0, 8.0, 6.0),
        "puff_side": np.tanh(s / 10.0),
    }


def _where(active, field, shape):
    """``field(rows)`` on the rows where ``active`` (B,) holds, zeros elsewhere: for the fields
    that depend on more than an intensity, so that neutral rows cost nothing."""
    out = np.zeros(shape)
    rows = np.flatnonzero(active)
    if len(rows):
        out[rows] = field(rows)
    return out


def _expression_fields(shapes, s, t, x, spread):
    """Warp ``(ds, dt)`` and height ``dh`` (B, n) in mm of every expression, summed.

    ``shapes`` are the model's :func:`_expression_shapes`; ``x`` maps expression names to (B, 1)
    intensities; ``spread`` (B, 1) is the eyes' identity shift (mm).
    """
    k = shapes
    shape = (len(spread), len(s))
    # smile: the corners rise and pull back along an arc towards the cheekbones; the cheeks lift.
    smile_s, smile_t = _arc(x["smile"], 14.0, 55.0, 40.0, 1.0)
    # frown: the corners fall outwards and down along an arc; the chin bunches.
    frown_s, frown_t = _arc(x["frown"], 10.0, 45.0, -65.0, -1.0)
    # pucker: the lips gather towards the midline first, then push forward.
    theta = 0.5 * np.pi * x["pucker"]
    ds = ((smile_s + frown_s) * k["corner_side"] * k["corner"]
          - 0.3 * np.sin(theta) * s * k["lips"]
          # brow furrow: the inner brows pull together and down; the skin between them bunches.
          - 4.0 * x["brow_furrow"] * k["knit_side"] * k["knit"]
          # cheek puff: the lips press towards the midline.
          - 2.0 * x["cheek_puff"] * k["puff_side"] * k["lips"])
    dt = ((smile_t + frown_t) * k["corner"]
          # brow raise: brows and forehead skin slide up, most at the brows, none at the hairline.
          + 8.0 * x["brow_raise"] * k["brows_up"]
          - 3.0 * x["brow_furrow"] * k["knit"])
    dh = (3.0 * x["smile"] * k["smile_cheeks"]
          + 1.5 * x["frown"] * k["frown_chin"]
          + 7.0 * (1.0 - np.cos(theta)) * k["pout"]
          + 1.5 * x["brow_furrow"] * k["glabella"])

    # squint: the lower lids and cheeks rise, the upper lids fall over the eyeballs (which follow
    # the person's eye spacing).
    def squint_lift(rows):
        eye, a = 32.0 + spread[rows], x["squint"][rows]
        return a * (4.0 * _bump(np.abs(s), t, eye, 5.0, 12.0, 7.0) - 2.5 * _bump(np.abs(s), t, eye, 25.0, 11.0, 6.0))

    def squint_height(rows):
        eye, a = 32.0 + spread[rows], x["squint"][rows]
        return a * (1.5 * _pair(s, t, eye + 6.0, -2.0, 10.0, 8.0) - 1.5 * _pair(s, t, eye, 15.0, 11.0, 7.0))

    # cheek puff: the cheeks balloon, wider as they fill.
    def puff(rows):
        a = x["cheek_puff"][rows]
        width = 13.0 * (1.0 + 0.25 * a)
        return 7.0 * a * _pair(s, t, 44.0, -44.0, width, width)

    squinting = x["squint"][:, 0] > 0
    dt = dt + _where(squinting, squint_lift, shape)
    dh = dh + _where(squinting, squint_height, shape) + _where(x["cheek_puff"][:, 0] > 0, puff, shape)
    return ds, dt, dh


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


def _slit_distance(points):
    """Distance (mm) of parameter points from the mouth slit, the segment between the corners."""
    s = np.clip(points[:, 0], -MOUTH_CORNER, MOUTH_CORNER)
    return np.hypot(points[:, 0] - s, points[:, 1] - MOUTH_T)


#: Lattice points closer than this many spacings to the slit are dropped, so that the slit's own
#: points (0.9 spacings apart) form Delaunay edges: their diametral circles hold no other point.
_SLIT_CLEARANCE = 0.75


def _lattice(spacing):
    lattice = _hex_lattice(spacing, HALF_WIDTH, HALF_HEIGHT, 0.6 * spacing)
    segments = max(2, int(np.ceil(2.0 * MOUTH_CORNER / (0.9 * spacing))))
    return lattice, segments


def _template_points(n, rng):
    """Exactly ``n`` parameter points: a jittered lattice, the slit (inner points doubled) and a
    boundary ring.

    Returns the points (n, 2) in the order lattice, slit from corner to corner, lower copies of
    the slit's inner points, boundary; the number of lattice points; the number of slit segments;
    and the lattice spacing (mm).
    """
    perimeter = _ellipse_perimeter(HALF_WIDTH, HALF_HEIGHT)

    def total(spacing):
        lattice, segments = _lattice(spacing)
        kept = np.count_nonzero(_slit_distance(lattice) > _SLIT_CLEARANCE * spacing)
        return kept + 2 * segments + round(perimeter / spacing)

    lo, hi = 0.2, 40.0  # spacings (mm) giving far more and far fewer than MAX/MIN_VERTICES
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if total(mid) >= n:
            lo = mid
        else:
            hi = mid
    spacing = lo
    lattice, segments = _lattice(spacing)
    lattice = lattice + rng.uniform(-0.15, 0.15, lattice.shape) * spacing
    lattice = lattice[_slit_distance(lattice) > _SLIT_CLEARANCE * spacing]
    s = np.linspace(-MOUTH_CORNER, MOUTH_CORNER, segments + 1)
    slit = np.column_stack([s, np.full_like(s, MOUTH_T)])
    boundary = _ellipse_boundary(n - len(lattice) - 2 * segments, HALF_WIDTH, HALF_HEIGHT)
    return np.concatenate([lattice, slit, slit[1:-1], boundary]), len(lattice), segments, spacing


def _triangulate(uv, n_lattice, segments):
    """Delaunay triangles of the parameter points, counter-clockwise (normals towards +z), cut
    open along the slit: faces below it use the lower copies of the slit's inner points."""
    n_slit = segments + 1
    lower = np.arange(n_lattice + n_slit, n_lattice + n_slit + segments - 1)
    unique = np.delete(np.arange(len(uv)), lower)
    F = unique[scipy.spatial.Delaunay(uv[unique]).simplices].astype(np.int64)
    a, b, c = (uv[F[:, i]] for i in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    F[cross < 0] = F[cross < 0][:, [0, 2, 1]]

    slit = np.arange(n_lattice, n_lattice + n_slit)
    edges, _ = edge_face_counts(F)
    have = {(int(i), int(j)) for i, j in edges}
    missing = [k for k in range(segments) if (int(slit[k]), int(slit[k + 1])) not in have]
    if missing:  # the clearance rule guarantees these edges; this guards that reasoning
        raise RuntimeError(f"mouth slit segments {missing} are not edges of the triangulation")
    below = uv[F].mean(axis=1)[:, 1] < MOUTH_T
    to_lower = np.arange(len(uv))
    to_lower[slit[1:-1]] = lower
    F[below] = to_lower[F[below]]
    return F


#: Length (mm) of lip next to each mouth corner whose jaw weight is left free.
_CORNER_FREE = 8.0


def _jaw_skinning(uv, F, side):
    """Smooth jaw skinning weights: 1 on the lower lip and chin, 0 above the mouth, biharmonic in
    between (on the flat parameter mesh, so they do not depend on the face's shape), free near
    the mouth corners.

    ``side`` is +1 on the slit's upper copies, -1 on its lower copies and 0 elsewhere.  Biharmonic
    weights join the fixed regions with continuous slopes (harmonic ones would kink there); they
    overshoot [0, 1] by a few per cent at most near the mouth corners, and are clipped.
    """
    s, t = uv.T
    V = np.column_stack([uv, np.zeros(len(uv))])
    L = cotan_laplacian(V, F)
    Q = (L @ scipy.sparse.diags(1.0 / mass_matrix(V, F).diagonal()) @ L).tocsr()
    # The lips are pinned only away from the corners, so that the weight turns round each corner
    # over several edges rather than jumping at the corner vertex (a strain no surface
    # representation could carry).
    inside = np.abs(s) < MOUTH_CORNER - _CORNER_FREE
    beyond = np.maximum(np.abs(s) - MOUTH_CORNER, 0.0)
    one = (inside & ((side < 0) | ((side == 0) & (t < MOUTH_T)))) | (t < MOUTH_T - 8.0 - 0.8 * beyond)
    zero = (inside & ((side > 0) | ((side == 0) & (t > MOUTH_T)))) | (t > -28.0)
    fixed = one | zero
    w = one.astype(np.float64)
    free = ~fixed
    rhs = -(Q[free][:, fixed] @ w[fixed])
    w[free] = scipy.sparse.linalg.spsolve(Q[free][:, free].tocsc(), rhs)
    return np.clip(w, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# the model


def _rotation_about_x(angle):
    """(B, 3, 3) rotations by ``angle`` (B,) radians about +x: positive turns +y towards +z."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2] = c, -s
    R[..., 2, 1], R[..., 2, 2] = s, c
    return R


class SyntheticFaceModel:
    """A parametric face: one template connectivity and a generator of meshes from parameters.

    Parameters
    ----------
    n_vertices : int
        Vertex count of the template, in ``[200, 50000]``.  At the default 3,500 the lattice
        spacing is about 2.9 mm and the details have wavelengths of 5.5 to 7.5 edges.
    seed : int
        Fixes the lattice jitter (not the parameters of a data set).
    age_coupling : float
        In ``[0, 1]``: how much age deepens the details.  0 makes the high band independent of
        age; 1 makes details at age 1 ``1 + AGE_DETAIL_GAIN`` times deeper than at age 0.  Age's
        volume loss in the low band does not depend on it.
    expression_coupling : float
        In ``[0, 1]``: how much expressions deepen their own wrinkles
        (``EXPRESSION_DETAIL_GAIN``); 0 leaves the details independent of the expression.

    Attributes
    ----------
    faces : (m, 3) int64 array
        Shared triangles, counter-clockwise seen from the front (+z).
    uv : (n, 2) float64 array
        Parameter coordinates of each vertex (mm): horizontal arc length ``s`` and height ``t``.
        The two copies of a slit vertex share their ``uv``.
    slit_upper, slit_lower : (q,) int64 arrays
        The slit's inner vertices on the upper and on the lower lip, pairwise: at rest (mouth
        closed) ``template[slit_upper] == template[slit_lower]``.
    slit_corners : (2,) int64 array
        The two mouth-corner vertices, shared by both lips.
    rim : (r,) int64 array
        The vertices of the outer boundary, in order around it.
    jaw_weights : (n,) float64 array
        Skinning weights of the jaw rotation, in ``[0, 1]``.
    template : (n, 3) float64 array
        The template face: every factor 0, no details, mouth closed.
    edge_length : float
        Spacing of the template lattice (mm); detail spacings are multiples of it.
    identity_factors, expression_factors, detail_factors : tuple of str
        The factor names by family; ``factor_names`` is all three plus ``"age"``.
    low_factors : tuple of str
        The factors meant for the low band: identity and expression (the details are meant for the
        high band).
    detail_parameters : tuple of str
        The details' shape parameters (``DETAIL_SHAPE`` and ``"skin_seed"``).
    parameter_names : tuple of str
        Everything ``generate`` accepts: ``factor_names + detail_parameters``.

    Notes
    -----
    A mesh is built in four steps, vectorised over meshes.  With :math:`(s, t)` a vertex's
    parameter point, :math:`b` the base surface

    .. math:: b(s,t) = \\big(R\\sin\\tfrac sR,\\; t,\\; R(\\cos\\tfrac sR - 1) - \\tfrac{t^2}{2R_v}\\big)

    and :math:`\\hat n` its unit normal:

    1. heights: :math:`h = h_\\text{identity}(s,t) + h_\\text{detail}(s,t) + h_\\text{expression}(s,t)`;
    2. expressions slide the skin: :math:`(s', t') = (s, t) + \\Delta_\\text{expression}(s, t)`,
       :math:`p = b(s', t') + h\\,\\hat n(s', t')`;
    3. identity scalings of :math:`x` (face and jaw width) and :math:`y` (face length);
    4. the jaw: :math:`p \\leftarrow p + w_\\text{jaw} \\big(R_x(\\theta)(p - c) + c - p\\big)` with
       :math:`\\theta` = ``JAW_MAX_ANGLE`` :math:`\\cdot` ``jaw_open`` about the hinge :math:`c`
       (linear blend skinning).

    Detail family :math:`i` with depth :math:`d_i` has amplitude
    :math:`d_i D_i (1 + g\\,c_a\\,\\mathrm{age}) \\prod_e (1 + g_{ie}\\, c_e\\, x_e)` with
    :math:`D_i` = ``DETAIL_DEPTH``, :math:`g` = ``AGE_DETAIL_GAIN``, :math:`g_{ie}` =
    ``EXPRESSION_DETAIL_GAIN``, :math:`c_a, c_e` the couplings and :math:`x_e` the expression
    intensities.  What one unit of each identity factor does is listed in ``IDENTITY_EFFECT``.

    Used in: ``00_synthetic_faces.ipynb``.
    """

    identity_factors = IDENTITY_FACTORS
    expression_factors = EXPRESSION_FACTORS
    detail_factors = DETAIL_FACTORS
    low_factors = IDENTITY_FACTORS + EXPRESSION_FACTORS
    factor_names = IDENTITY_FACTORS + EXPRESSION_FACTORS + DETAIL_FACTORS + (AGE,)
    detail_parameters = tuple(DETAIL_SHAPE) + (WRINKLE_SEED, SKIN_SEED)
    parameter_names = factor_names + detail_parameters

    def __init__(self, n_vertices: int = 3500, seed: int = 0, age_coupling: float = 0.8,
                 expression_coupling: float = 0.8):
        n_vertices = check_int(n_vertices, "n_vertices", MIN_VERTICES, MAX_VERTICES)
        for name, value in (("age_coupling", age_coupling), ("expression_coupling", expression_coupling)):
            if not (np.isscalar(value) and 0.0 <= float(value) <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        self.n_vertices = int(n_vertices)
        self.seed = seed
        self.age_coupling = float(age_coupling)
        self.expression_coupling = float(expression_coupling)
        rng = np.random.default_rng(seed)
        self.uv, n_lattice, segments, self.edge_length = _template_points(self.n_vertices, rng)
        self.faces = _triangulate(self.uv, n_lattice, segments)
        self.slit_upper = np.arange(n_lattice + 1, n_lattice + segments, dtype=np.int64)
        self.slit_lower = np.arange(n_lattice + segments + 1, n_lattice + 2 * segments, dtype=np.int64)
        self.slit_corners = np.array([n_lattice, n_lattice + segments], dtype=np.int64)
        self.rim = np.arange(n_lattice + 2 * segments, self.n_vertices, dtype=np.int64)
        side = np.zeros(self.n_vertices)
        side[self.slit_upper], side[self.slit_lower] = 1.0, -1.0
        self.jaw_weights = _jaw_skinning(self.uv, self.faces, side)

        s, t = self.uv.T
        self._fixed_height = _cheekbones(s, t) + _muzzle(s, t) + _temples(s, t) + _lips(s, t)
        self._lip_bulk = _lip_bulk(s, t)
        self._nose_bulk = _nose_bulk(s, t)
        self._cheek = _cheek_volume(s, t)
        self._jaw = _jaw_volume(s, t)
        self._tilt = _forehead_tilt(t)
        self._jaw_width_weight = _jaw_weight(t)
        self._expression_shapes = _expression_shapes(s, t)
        self._rim_fade = _rim_fade(s, t)
        self.template = self.generate({})

    def __repr__(self):
        return (
            f"SyntheticFaceModel(n_vertices={self.n_vertices}, seed={self.seed}, "
            f"age_coupling={self.age_coupling}, expression_coupling={self.expression_coupling})"
        )

    # ----------------------------------------------------------------------------------------
    # parameters

    def defaults(self) -> dict:
        """The value ``generate`` uses for each parameter it is not given: 0 for every factor (the
        mean identity, a neutral expression, no detail, age 0), each detail shape parameter's
        default (the third entry of ``DETAIL_SHAPE``) and wrinkle and skin seeds 0."""
        values = {name: 0.0 for name in self.factor_names}
        values.update({name: spec[2] for name, spec in DETAIL_SHAPE.items()})
        values[SKIN_SEED] = values[WRINKLE_SEED] = 0.0
        return values

    def _parse(self, factors):
        """Every parameter as a (B, 1) array (B = 1 for scalars) and whether any was an array."""
        if factors is None:
            factors = {}
        if not isinstance(factors, dict):
            raise ValueError(f"factors must be a dict of name -> value, got {type(factors).__name__}")
        unknown = sorted(set(factors) - set(self.parameter_names))
        if unknown:
            raise ValueError(f"unknown factor names {unknown}; known parameters are {list(self.parameter_names)}")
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
        for name in (AGE,) + EXPRESSION_FACTORS:
            if name in arrays and np.any((arrays[name] < 0.0) | (arrays[name] > 1.0)):
                raise ValueError(f"{name} must lie in [0, 1], got {arrays[name]}")
        for name in DETAIL_FACTORS:
            if name in arrays and np.any(arrays[name] < 0.0):
                raise ValueError(f"detail depth {name} must be >= 0, got {arrays[name]}")
        for name in IDENTITY_FACTORS:
            if name in arrays and np.any(np.abs(arrays[name]) > MAX_IDENTITY):
                raise ValueError(f"identity factor {name} must lie in [-{MAX_IDENTITY:g}, {MAX_IDENTITY:g}] "
                                 f"standard deviations (further out the surface can fold), got {arrays[name]}")
        for name in DETAIL_SHAPE:
            if (name.endswith(("_spacing", "_count", "_radius", "_length", "_width"))
                    and name in arrays and np.any(arrays[name] <= 0.0)):
                raise ValueError(f"{name} must be > 0, got {arrays[name]}")
        for family, most in MAX_LINES.items():
            name = f"{family}_count"
            if name in arrays and np.any(arrays[name] > most):
                raise ValueError(f"{name} must be at most {most} (the lines the family draws), got {arrays[name]}")
        irregularity = arrays.get("wrinkle_irregularity")
        if irregularity is not None and np.any((irregularity < 0.0) | (irregularity > 1.0)):
            raise ValueError(f"wrinkle_irregularity must lie in [0, 1], got {irregularity}")
        for name in (SKIN_SEED, WRINKLE_SEED):
            seed = arrays.get(name)
            if seed is not None and np.any((seed < 0) | (seed != np.round(seed))):
                raise ValueError(f"{name} must hold non-negative integers, got {seed}")
        defaults = self.defaults()
        full = {
            name: np.broadcast_to(arrays.get(name, np.asarray(defaults[name])), (batch or 1,))[:, None]
            for name in self.parameter_names
        }
        return full, batch is not None

    # ----------------------------------------------------------------------------------------
    # generation

    def _detail_patterns(self, f):
        """Unit-depth height fields (C, n) of every detail family with a non-zero depth, for the
        parameters ``f`` ((C, 1) arrays) of C people."""
        s, t = self.uv.T
        e = {name: IDENTITY_EFFECT[name] * f[name] for name in ("brow_height", "eye_spacing")}
        h = self.edge_length
        families = {
            "forehead_lines": lambda g: _forehead_lines(
                s, t, h * g["forehead_spacing"], g["forehead_count"], g["forehead_offset"],
                g["forehead_tilt"], g["forehead_bow"], g["forehead_width"], g["brow_height"], vary["forehead"]),
            "glabella_lines": lambda g: _glabella_lines(
                s, t, h * g["glabella_spacing"], g["glabella_count"], g["glabella_angle"],
                g["glabella_offset"], g["brow_height"], vary["glabella"]),
            "crows_feet": lambda g: _crows_feet(
                s, t, h * g["crows_spacing"], g["crows_count"], g["crows_angle"], g["crows_radius"],
                g["crows_asymmetry"], g["eye_spacing"], vary["crows"]),
            "nasolabial_folds": lambda g: _nasolabial_folds(
                s, t, h * g["nasolabial_spacing"], g["nasolabial_offset"], g["nasolabial_curve"],
                g["nasolabial_length"], g["nasolabial_asymmetry"]),
            "skin_texture": lambda g: _skin_field(s, t, h * DETAIL_WAVELENGTH * 0.95, g[SKIN_SEED][:, 0]),
        }
        g = {**{name: f[name] for name in self.detail_parameters}, **e}
        vary = _line_variation(f[WRINKLE_SEED][:, 0], f["wrinkle_irregularity"])
        patterns = {}
        for name, family in families.items():
            if np.any(f[name] != 0.0):
                patterns[name] = np.broadcast_to(family(g) * self._rim_fade, (len(f[name]), len(s)))
        return patterns

    def detail_amplitude(self, factors) -> dict:
        """Depth (mm) of every detail family once age and expression have deepened it.

        Parameters
        ----------
        factors : dict of str -> float or (B,) array_like
            As for :meth:`generate`.

        Returns
        -------
        amplitude : dict of str -> (B,) float64 array
            ``depth * DETAIL_DEPTH * (1 + AGE_DETAIL_GAIN * age_coupling * age) *
            prod(1 + gain * expression_coupling * intensity)`` for each of ``detail_factors``.
        """
        f, _ = self._parse(factors)
        return {name: a[:, 0] for name, a in self._amplitudes(f).items()}

    def _amplitudes(self, f):
        aging = 1.0 + AGE_DETAIL_GAIN * self.age_coupling * f[AGE]
        out = {}
        for name in DETAIL_FACTORS:
            gain = aging
            for expression, g in EXPRESSION_DETAIL_GAIN.get(name, {}).items():
                gain = gain * (1.0 + g * self.expression_coupling * f[expression])
            out[name] = DETAIL_DEPTH[name] * f[name] * gain
        return out

    def _heights(self, f):
        """Identity heights (B, n) along the base normal, before details and expressions."""
        s, t = self.uv.T
        e = {name: IDENTITY_EFFECT[name] * f[name] for name in IDENTITY_FACTORS}
        age = f[AGE]
        return (
            self._fixed_height
            + _eye_sockets(s, t, e["eye_spacing"])
            + _brow_ridge(s, t, e["brow_height"])
            + _nose(s, t, 1.0 + e["nose_projection"])
            + e["nose_size"] * self._nose_bulk
            + e["lip_fullness"] * self._lip_bulk
            + _chin(s, t, e["chin"])
            + (e["cheek_fullness"] - AGE_CHEEK_LOSS * age) * self._cheek
            - AGE_JAW_LOSS * age * self._jaw
            - e["forehead_slope"] * self._tilt
        )

    def _person_fields(self, f):
        """What a person's meshes share: identity heights (C, n) and unit detail patterns."""
        return self._heights(f), self._detail_patterns(f)

    def _mesh_positions(self, f, heights, patterns):
        """Positions (B, n, 3) of meshes with parameters ``f`` ((B, 1) arrays), given their
        people's identity ``heights`` (B, n) and detail ``patterns``."""
        s, t = self.uv.T
        height = heights
        amplitude = self._amplitudes(f)
        for name, pattern in patterns.items():
            height = height + amplitude[name] * pattern
        if any(np.any(f[name] != 0.0) for name in EXPRESSION_FACTORS):
            x = {name: f[name] for name in EXPRESSION_FACTORS}
            ds, dt, dh = _expression_fields(self._expression_shapes, s, t, x,
                                            IDENTITY_EFFECT["eye_spacing"] * f["eye_spacing"])
            s, t, height = s + ds, t + dt, height + dh
        s, t = np.broadcast_to(s, height.shape), np.broadcast_to(t, height.shape)
        phi = s / BEND_RADIUS
        cos, sin = np.cos(phi), np.sin(phi)
        P = np.empty(height.shape + (3,))
        # p = b(s, t) + h n(s, t), the normal n = (sin, t cos / R_v, cos) / |.| written out
        norm = height / np.sqrt(1.0 + (t * cos / VERTICAL_RADIUS) ** 2)
        P[..., 0] = BEND_RADIUS * sin + norm * sin
        P[..., 1] = t + norm * t * cos / VERTICAL_RADIUS
        P[..., 2] = BEND_RADIUS * (cos - 1.0) - t**2 / (2 * VERTICAL_RADIUS) + norm * cos
        e = {name: IDENTITY_EFFECT[name] * f[name] for name in ("face_width", "face_length", "jaw_width")}
        P[..., 0] *= (1.0 + e["face_width"]) * (1.0 + e["jaw_width"] * self._jaw_width_weight)
        P[..., 1] *= 1.0 + e["face_length"]
        # only the meshes whose jaw opens are turned, so that a closed jaw is bit for bit the
        # same whatever else is in the batch
        rows = np.flatnonzero(f["jaw_open"][:, 0])
        if len(rows):
            angle = np.deg2rad(JAW_MAX_ANGLE) * f["jaw_open"][rows, 0]
            hinge = np.array([0.0, *JAW_HINGE])
            turned = (P[rows] - hinge) @ np.swapaxes(_rotation_about_x(angle), 1, 2) + hinge
            P[rows] += self.jaw_weights[:, None] * (turned - P[rows])
        return P

    def generate(self, factors=None) -> np.ndarray:
        """Meshes from parameter values, vectorised over meshes.

        Parameters
        ----------
        factors : dict of str -> float or (B,) array_like, optional
            Values by name (``parameter_names``); a missing one takes its default
            (:meth:`defaults`: the mean identity, a neutral expression, no detail).  Identity
            factors are in standard deviations; expressions and ``age`` lie in ``[0, 1]``; detail
            factors are depths (1 = the ``DETAIL_DEPTH``) and the detail shape parameters are in
            the units of ``DETAIL_SHAPE``.

        Returns
        -------
        P : (n, 3) float64 array if every value is a scalar, else (B, n, 3)
            Vertex positions (mm) on the template connectivity, un-posed (facing +z).

        Raises
        ------
        ValueError
            For an unknown name, a non-finite value, arrays of different lengths, an identity
            factor beyond ``MAX_IDENTITY`` standard deviations, an age, expression or
            ``wrinkle_irregularity`` outside ``[0, 1]``, a negative depth, a non-positive spacing,
            count, radius, length or width, a count above the family's ``MAX_LINES``, or a skin or
            wrinkle seed that is not a non-negative integer.
        """
        f, batched = self._parse(factors)
        B = next(iter(f.values())).shape[0]
        # A person's identity heights and detail patterns are computed once for all of their
        # meshes (the expensive part); then meshes are posed a chunk of people at a time.
        shared = [name for name in self.parameter_names if name not in EXPRESSION_FACTORS]
        table = np.concatenate([f[name] for name in shared], axis=1)
        people, person = np.unique(table, axis=0, return_inverse=True)
        person = person.ravel()
        P = np.empty((B, self.n_vertices, 3))
        for start in range(0, len(people), _PEOPLE_CHUNK):
            stop = min(start + _PEOPLE_CHUNK, len(people))
            g = {name: people[start:stop, [i]] for i, name in enumerate(shared)}
            heights, patterns = self._person_fields(g)
            meshes = np.flatnonzero((person >= start) & (person < stop))
            for first in range(0, len(meshes), _CHUNK):
                rows = meshes[first:first + _CHUNK]
                local = person[rows] - start
                P[rows] = self._mesh_positions(
                    {name: v[rows] for name, v in f.items()},
                    heights[local],
                    {name: p[local] for name, p in patterns.items()},
                )
        return P if batched else P[0]

    def factor_deformation(self, name: str, value: float = 1.0) -> np.ndarray:
        """Displacement from the mean face that one factor makes on its own.

        Parameters
        ----------
        name : str
            One of ``factor_names``.  A detail factor uses the default shape (:meth:`defaults`).
        value : float
            The factor's value; every other parameter keeps its default.

        Returns
        -------
        D : (n, 3) float64 array
            ``generate({name: value}) - template``.
        """
        if name not in self.factor_names:
            hint = " (a detail shape parameter: it changes nothing at depth 0)" if name in self.detail_parameters else ""
            raise ValueError(f"unknown factor name {name!r}{hint}; factors are {list(self.factor_names)}")
        if not np.isscalar(value):
            raise ValueError(f"value must be a scalar, got {value!r}")
        return self.generate({name: value}) - self.template
