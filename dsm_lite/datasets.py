"""Data sets of meshes with shared connectivity: synthetic faces, folders of meshes, splits.

The bundled data set is a grid of synthetic identities, each seen in several expressions, every
mesh in a random rigid pose and with every parameter that made it (the generator itself lives in
:mod:`dsm_lite.synthetic`, and so do its factor names and constants: import them from there).
As in FaceWarehouse or FaceScape, one identity's meshes share its shape and its skin detail, and
the default split keeps test identities out of training.

Used in: ``00_synthetic_faces.ipynb`` and every later notebook (their default data).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.spatial
from scipy.spatial.transform import Rotation

from dsm_lite._checks import check_int
from dsm_lite.mesh import MESH_SUFFIXES, check_same_faces, load_mesh
from dsm_lite.synthetic import (AGE, DETAIL_FACTORS, DETAIL_SHAPE, EXPRESSION_FACTORS, IDENTITY_FACTORS, SKIN_SEED,
                                WRINKLE_SEED, SyntheticFaceModel)

__all__ = [
    "FaceDataset",
    "synthetic_faces",
    "load_mesh_folder",
    "mesh_files",
    "check_mesh_sizes",
    "DEFAULT_PATTERN",
    "SIZE_FACTOR",
    "train_val_test_split",
    "sample_identities",
    "sample_expressions",
    "sample_factors",
    "sample_poses",
    "LOW_FACTORS",
    "HIGH_FACTORS",
    "EXCLUSIVE_EXPRESSIONS",
    "graded_rectangle",
]

#: The factors meant for the low band (identity and expression) and for the high band (detail).
LOW_FACTORS = IDENTITY_FACTORS + EXPRESSION_FACTORS
HIGH_FACTORS = DETAIL_FACTORS
#: Expressions that one face does not make at once (they pull the same muscles opposite ways, or
#: one needs the mouth closed): when a draw activates both, one of the two is dropped at random.
EXCLUSIVE_EXPRESSIONS = (
    ("smile", "frown"),
    ("smile", "pucker"),
    ("frown", "pucker"),
    ("pucker", "jaw_open"),
    ("cheek_puff", "jaw_open"),
    ("cheek_puff", "smile"),
    ("cheek_puff", "pucker"),
)
#: Chance that a drawn expression uses each expression factor, and the range of its intensity.
EXPRESSION_RATE, EXPRESSION_RANGE = 0.4, (0.25, 1.0)
#: The files of a data folder that count, from Python (:func:`load_mesh_folder`, :func:`mesh_files`)
#: and from the CLI (``TrainConfig.pattern``, ``FeatureSettings.pattern``) alike: every mesh file in
#: the folder and its subfolders (one subfolder per person).
DEFAULT_PATTERN = "**/*"
#: A mesh more than this factor larger or smaller than the median of its data set is refused
#: (:func:`check_mesh_sizes`): a scan in other units, not a bigger face.
SIZE_FACTOR = 10.0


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
        Ground-truth parameter values (synthetic faces: every name of the model's
        ``parameter_names``); empty for loaded folders.
    identity : (B,) int64 array or None
        Which person each mesh shows (synthetic faces); splits keep one person's meshes together.
    expression : (B,) int64 array or None
        Which of its person's expressions each mesh is (0 is the neutral face).
    rotations : (B, 3, 3) float64 array or None
        Rigid pose of each mesh: ``vertices[b] = unposed[b] @ rotations[b].T + translations[b]``.
    translations : (B, 3) float64 array or None
    model : SyntheticFaceModel or None
        The generator, so that a face can be regenerated from its factors.
    names : list of str
        One name per mesh (``face_0012_expr_3`` for synthetic faces, the file stem for loaded
        folders).
    """

    vertices: np.ndarray
    faces: np.ndarray
    factors: dict = field(default_factory=dict)
    identity: np.ndarray | None = None
    expression: np.ndarray | None = None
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

    def with_factors(self, **values) -> "FaceDataset":
        """The same faces regenerated with some factors changed, each mesh in its own pose.

        Parameters
        ----------
        **values : float or (B,) array_like
            New values by factor name (``SyntheticFaceModel.parameter_names``), e.g.
            ``age=1.0``: the same people and expressions, older.

        Returns
        -------
        FaceDataset
            New ``vertices`` and ``factors``; everything else shared.

        Raises
        ------
        ValueError
            If the data set was not generated (no ``model``), or for a name or value that
            :meth:`SyntheticFaceModel.generate` refuses.
        """
        if self.model is None or not self.factors:
            raise ValueError("only generated faces can be regenerated (this data set has no model)")
        factors = {name: v.copy() for name, v in self.factors.items()}
        for name, value in values.items():
            if name not in factors:
                raise ValueError(f"unknown factor {name!r}; the generator's are {tuple(factors)}")
            factors[name] = np.broadcast_to(np.asarray(value, dtype=np.float64), (len(self),)).copy()
        P = self.model.generate(factors)
        if self.rotations is not None:
            P = P @ np.swapaxes(self.rotations, 1, 2) + self.translations[:, None, :]
        return replace(self, vertices=P, factors=factors)

    def subset(self, index) -> "FaceDataset":
        """The meshes at ``index`` (an int array or slice) as a new data set sharing the faces."""
        index = np.arange(len(self))[index]

        def pick(a):
            return None if a is None else a[index]

        return replace(
            self,
            vertices=self.vertices[index],
            factors={name: v[index] for name, v in self.factors.items()},
            identity=pick(self.identity),
            expression=pick(self.expression),
            rotations=pick(self.rotations),
            translations=pick(self.translations),
            names=[self.names[i] for i in index],
        )


_STREAMS = ("identity", "depth", "shape", "skin", "age", "expression", "pose_axis", "pose_size")


def _streams(seed):
    """Independent random streams of a data set, one per kind of draw (``_STREAMS``).

    Each stream fills one array, one row (identity or mesh) at a time, so the first ``k`` rows do
    not depend on how many are drawn in all.
    """
    children = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(_STREAMS, children)}


def sample_identities(n_identities: int, seed: int = 0) -> dict:
    """Draw the parameters of ``n_identities`` people: shape, detail, skin and age.

    Identity factors are standard normal, detail depths uniform in ``[0.5, 1]``, detail shape
    parameters uniform in their ``DETAIL_SHAPE`` ranges, wrinkle and skin seeds integers and age
    uniform in ``[0, 1]``; the first ``k`` people do not depend on ``n_identities``.

    Parameters
    ----------
    n_identities : int
    seed : int

    Returns
    -------
    parameters : dict of str -> (n_identities,) float64 array
        Identity factors, detail depths and shapes, ``wrinkle_seed``, ``skin_seed`` and ``age``.
    """
    n = check_int(n_identities, "n_identities", 1)
    rng = _streams(seed)
    out = dict(zip(IDENTITY_FACTORS, rng["identity"].standard_normal((n, len(IDENTITY_FACTORS))).T.copy()))
    out.update(zip(DETAIL_FACTORS, rng["depth"].uniform(0.5, 1.0, (n, len(DETAIL_FACTORS))).T.copy()))
    u = rng["shape"].uniform(0.0, 1.0, (n, len(DETAIL_SHAPE)))
    for column, (name, (low, high, _)) in zip(u.T, DETAIL_SHAPE.items()):
        out[name] = low + (high - low) * column
    seeds = rng["skin"].integers(0, 2**31, (n, 2)).astype(np.float64)
    out[WRINKLE_SEED], out[SKIN_SEED] = seeds[:, 0], seeds[:, 1]
    out[AGE] = rng["age"].uniform(0.0, 1.0, n)
    return out


def sample_expressions(n_meshes: int, n_expressions: int = 5, seed: int = 0) -> dict:
    """Draw expression intensities: mesh ``b`` is expression ``b % n_expressions`` of its person.

    Expression 0 of every person is neutral (all intensities 0).  Any other uses each expression
    factor with probability ``EXPRESSION_RATE`` at an intensity uniform in ``EXPRESSION_RANGE``,
    drops one of each pair in ``EXCLUSIVE_EXPRESSIONS`` that it drew together, and uses one factor
    at least, so combined expressions (a smile with an open jaw, raised and knitted brows) are
    common.  The first ``k`` meshes do not depend on ``n_meshes``.

    Parameters
    ----------
    n_meshes : int
    n_expressions : int
        Expressions per person, at least 1 (1: every mesh neutral).
    seed : int

    Returns
    -------
    intensities : dict of str -> (n_meshes,) float64 array in [0, 1], one per ``EXPRESSION_FACTORS``
    """
    n = check_int(n_meshes, "n_meshes", 1)
    per_person = check_int(n_expressions, "n_expressions", 1)
    E = len(EXPRESSION_FACTORS)
    u = _streams(seed)["expression"].uniform(0.0, 1.0, (n, 2 * E + len(EXCLUSIVE_EXPRESSIONS) + 1))
    active = u[:, :E] < EXPRESSION_RATE
    low, high = EXPRESSION_RANGE
    intensity = low + (high - low) * u[:, E:2 * E]
    column = {name: i for i, name in enumerate(EXPRESSION_FACTORS)}
    for p, (a, b) in enumerate(EXCLUSIVE_EXPRESSIONS):
        both = active[:, column[a]] & active[:, column[b]]
        drop_a = u[:, 2 * E + p] < 0.5
        active[both & drop_a, column[a]] = False
        active[both & ~drop_a, column[b]] = False
    none = ~active.any(axis=1)
    active[none, np.minimum((u[none, -1] * E).astype(int), E - 1)] = True
    values = np.where(active, intensity, 0.0)
    values[np.arange(n) % per_person == 0] = 0.0
    return dict(zip(EXPRESSION_FACTORS, values.T.copy()))


def sample_factors(n_meshes: int, n_expressions: int = 5, seed: int = 0) -> dict:
    """Every parameter of ``n_meshes`` faces: ``n_expressions`` meshes per person, in person order.

    Mesh ``b`` shows person ``b // n_expressions`` (:func:`sample_identities`) in expression
    ``b % n_expressions`` (:func:`sample_expressions`); the first ``k`` meshes do not depend on
    ``n_meshes``.

    Returns
    -------
    factors : dict of str -> (n_meshes,) float64 array, in ``SyntheticFaceModel.parameter_names`` order
    """
    n = check_int(n_meshes, "n_meshes", 1)
    per_person = check_int(n_expressions, "n_expressions", 1)
    person = np.arange(n) // per_person
    people = sample_identities(int(person[-1]) + 1, seed)
    expressions = sample_expressions(n, per_person, seed)
    values = {name: v[person] for name, v in people.items()} | expressions
    return {name: values[name] for name in SyntheticFaceModel.parameter_names}


def _check_pose_limits(max_angle, max_shift):
    for name, value, high in (("max_angle", max_angle, 180.0), ("max_shift", max_shift, np.inf)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not (np.isfinite(value) and 0.0 <= value <= high):
            limit = "in [0, 180] degrees" if high == 180.0 else "finite and >= 0"
            raise ValueError(f"{name} must be {limit}, got {value}")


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
    n_meshes = check_int(n_meshes, "n_meshes", 1)
    _check_pose_limits(max_angle, max_shift)
    rng = _streams(seed)
    axis = rng["pose_axis"].standard_normal((n_meshes, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    u = rng["pose_size"].uniform(0.0, 1.0, (n_meshes, 4))
    rotations = Rotation.from_rotvec(axis * np.deg2rad(max_angle) * u[:, :1]).as_matrix()
    return rotations, max_shift * (2.0 * u[:, 1:] - 1.0)


def synthetic_faces(
    n_meshes: int = 200,
    n_vertices: int = 3500,
    seed: int = 0,
    n_expressions: int = 5,
    age_coupling: float = 0.8,
    expression_coupling: float = 0.8,
    rigid: bool = True,
    max_angle: float = 30.0,
    max_shift: float = 40.0,
    model_seed: int = 0,
) -> FaceDataset:
    """A data set of synthetic people, each in several expressions, every mesh in a random pose.

    Parameters
    ----------
    n_meshes : int
        Number of meshes, at least 1: ``ceil(n_meshes / n_expressions)`` people.
    n_vertices : int
        Template resolution, in ``[200, 50000]``.
    seed : int
        Seeds the parameters and poses: the same seed gives the same arrays, and the first ``k``
        meshes do not depend on ``n_meshes``.
    n_expressions : int
        Meshes per person, at least 1; the first of each person is the neutral face.
    age_coupling, expression_coupling : float
        In ``[0, 1]``; see :class:`SyntheticFaceModel`.
    rigid : bool
        Give every mesh a random rigid pose (the alignment step's work); otherwise all face +z.
    max_angle : float
        Largest rotation angle (degrees), about a uniformly random axis.
    max_shift : float
        Largest translation along each axis (mm).
    model_seed : int
        Seed of the template (lattice jitter), kept apart from ``seed`` so that data sets drawn
        with different seeds share one connectivity.

    Returns
    -------
    FaceDataset
        ``vertices`` (B, n, 3) in mm, ``factors`` from :func:`sample_factors`, ``identity`` and
        ``expression`` indices, ``rotations`` and ``translations`` from :func:`sample_poses`, the
        ``model`` and ``names`` ``face_0000_expr_0``, ...

    Notes
    -----
    Posed mesh :math:`b`: :math:`P_b = G(z_b) R_b^\\top + t_b` with :math:`G` the generator,
    :math:`R_b` a rotation by an angle uniform in ``[0, max_angle]`` about a uniform axis and
    :math:`t_b` uniform in ``[-max_shift, max_shift]^3``.  The default 200 meshes are 40 people in
    5 expressions each, which the default split divides 34 / 2 / 4 (170 / 10 / 20 meshes).

    Used in: ``00_synthetic_faces.ipynb`` and the default data of every later notebook.
    """
    n_meshes = check_int(n_meshes, "n_meshes", 1)
    n_expressions = check_int(n_expressions, "n_expressions", 1)
    _check_pose_limits(max_angle, max_shift)
    model = SyntheticFaceModel(n_vertices, seed=model_seed, age_coupling=age_coupling,
                               expression_coupling=expression_coupling)
    factors = sample_factors(n_meshes, n_expressions, seed)
    P = model.generate(factors)
    if rigid:
        rotations, translations = sample_poses(n_meshes, seed, max_angle, max_shift)
        P = P @ np.swapaxes(rotations, 1, 2) + translations[:, None, :]
    else:
        rotations = np.broadcast_to(np.eye(3), (n_meshes, 3, 3)).copy()
        translations = np.zeros((n_meshes, 3))
    identity, expression = np.divmod(np.arange(n_meshes, dtype=np.int64), n_expressions)
    return FaceDataset(
        vertices=P,
        faces=model.faces,
        factors=factors,
        identity=identity,
        expression=expression,
        rotations=rotations,
        translations=translations,
        model=model,
        names=[f"face_{i:04d}_expr_{e}" for i, e in zip(identity, expression)],
    )


def mesh_files(folder, pattern: str = DEFAULT_PATTERN) -> list:
    """The mesh files (OBJ/PLY/OFF) of a folder that match ``pattern``, as paths relative to it.

    Parameters
    ----------
    folder : str or os.PathLike
    pattern : str
        Glob pattern relative to ``folder`` (:data:`DEFAULT_PATTERN`, every mesh file in it and its
        subfolders; ``"*.ply"`` for the PLY files at its top); only mesh suffixes count.

    Returns
    -------
    files : list of str
        POSIX paths relative to ``folder`` (``"person_3/face_01.ply"``), sorted as paths.

    Raises
    ------
    FileNotFoundError
        If the folder does not exist.
    NotADirectoryError
        If ``folder`` is a file.
    ValueError
        If no mesh file matches, or two differ only in their suffix (the same mesh in two formats,
        which would count twice).
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"no folder at {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder} is a file, not a folder of meshes")
    files = sorted(p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise ValueError(f"no {'/'.join(MESH_SUFFIXES)} files matching {pattern!r} in {folder}")
    relative = [p.relative_to(folder) for p in files]
    first_with = {}
    for r in relative:
        name = r.with_suffix("").as_posix()
        if first_with.setdefault(name, r) != r:
            raise ValueError(f"{first_with[name]} and {r} would both be named {name!r} (the same mesh in two "
                             "formats?); pick one with pattern= (--pattern), or move one out of the folder")
    return [r.as_posix() for r in relative]


def check_mesh_sizes(sizes, names, max_factor: float = SIZE_FACTOR) -> None:
    """Refuse a data set in which one mesh's size is far from the others': a scan in other units.

    Parameters
    ----------
    sizes : (B,) float array_like
        Each mesh's size: the root-mean-square distance of its vertices from its centroid, or any
        fixed multiple of it (the store passes the norm of the centred vertices, which is
        :math:`\\sqrt n` times as large for every mesh of ``n`` vertices).
    names : sequence of B str
        The meshes' names (file paths), for the message.
    max_factor : float
        The most a mesh may be larger or smaller than the median mesh (:data:`SIZE_FACTOR`).

    Raises
    ------
    ValueError
        Naming the mesh furthest from the median, its factor, and how many meshes are beyond
        ``max_factor``; or a mesh whose vertices all lie at one point.

    Notes
    -----
    Alignment scales the whole data set by one factor, so a mesh at :math:`10^6` times the others'
    size stays :math:`10^6` times larger, and its features :math:`10^6` times the others'. A mesh
    :math:`b` is refused when :math:`\\max(r_b, 1 / r_b) > \\texttt{max\\_factor}`, with
    :math:`r_b = s_b / \\operatorname{median}(s)`.

    Used in: :func:`load_mesh_folder` and :func:`dsm_lite.store.build_store`.
    """
    sizes = np.asarray(sizes, dtype=np.float64)
    if (sizes <= 0).any():
        raise ValueError(f"{names[int(np.argmax(sizes <= 0))]} has all its vertices at one point; nothing to align")
    factor = sizes / np.median(sizes)
    off = np.maximum(factor, 1.0 / factor)
    far = off > max_factor
    if far.any():
        b = int(np.argmax(off))
        how = f"{factor[b]:.3g} times" if factor[b] > 1 else f"1/{1.0 / factor[b]:.3g} of"
        raise ValueError(f"{names[b]} is {how} the median mesh's size (the root-mean-square distance of the "
                         f"vertices from their centroid); {int(far.sum())} of {len(sizes)} meshes are more than "
                         f"{max_factor:g} times larger or smaller than the median: a mesh in other units (mm "
                         "against m)? Rescale it to the others' units, or leave it out")


def load_mesh_folder(path, pattern: str = DEFAULT_PATTERN, *, fix_winding: bool = False) -> FaceDataset:
    """Load a folder of OBJ/PLY/OFF meshes that share one connectivity, sorted by file path.

    Parameters
    ----------
    path : str or os.PathLike
        The folder.
    pattern : str
        Glob pattern, relative to the folder, the files must match: :data:`DEFAULT_PATTERN` (the
        CLI's too), every mesh file in the folder and its subfolders; ``"*.obj"`` for the OBJ files
        at its top. Only mesh suffixes count.
    fix_winding : bool
        Repair inconsistently wound faces on load instead of refusing them
        (:func:`dsm_lite.mesh.load_mesh`); every file is repaired alike, so the faces stay shared.

    Returns
    -------
    FaceDataset
        ``vertices`` (B, n, 3), the shared ``faces``, ``names`` each file's path relative to the
        folder without its suffix (``"face_01"``, ``"person_3/face_01"``), so that files of two
        subfolders never share a name; no factors, poses or model.

    Raises
    ------
    FileNotFoundError
        If the folder does not exist.
    NotADirectoryError
        If ``path`` is a file.
    ValueError
        If no mesh file matches, two files would get one name (the same mesh in two formats,
        :func:`mesh_files`), a mesh fails :func:`dsm_lite.mesh.load_mesh` (inconsistent winding
        included, unless ``fix_winding``), its vertex count or faces differ from the first file's
        (naming that file), or its size is far from the others' (:func:`check_mesh_sizes`).

    Used in: ``00_synthetic_faces.ipynb`` (bring your own data).
    """
    folder = Path(path)
    relative = mesh_files(folder, pattern)
    V0, F0 = load_mesh(folder / relative[0], fix_winding=fix_winding)
    stack = [V0]
    for r in relative[1:]:
        V, F = load_mesh(folder / r, fix_winding=fix_winding)
        if V.shape[0] != V0.shape[0]:
            raise ValueError(
                f"{r} has {V.shape[0]} vertices but {relative[0]} has {V0.shape[0]}; "
                "all meshes must share one connectivity"
            )
        try:
            check_same_faces(F, F0, relative[0])
        except ValueError as error:
            raise ValueError(f"{r}: {error}; all meshes must share one connectivity") from None
        stack.append(V)
    P = np.stack(stack)
    centred = P - P.mean(axis=1, keepdims=True)
    check_mesh_sizes(np.sqrt((centred ** 2).sum(axis=-1).mean(axis=-1)), relative)
    return FaceDataset(vertices=P, faces=F0, names=[Path(r).with_suffix("").as_posix() for r in relative])


def _people_needed(share: float) -> int:
    """The fewest people of whom ``share`` rounds (halves up) to one person at least."""
    n = max(1, math.ceil(0.5 / share) - 1)
    while math.floor(share * n + 0.5) < 1:
        n += 1
    return n


def _part_sizes(shares, n: int) -> list:
    """People in the validation and test parts: ``floor(share * n + 0.5)`` each (halves up)."""
    return [math.floor(f * n + 0.5) for f in shares]


def _split_advice(fractions, n: int) -> str:
    """How many people ``fractions`` need, and a split of ``n`` people that gives every non-zero part one."""
    shares = fractions[1:]
    needs = [(name, f, _people_needed(f)) for name, f in zip(("validation", "test"), shares) if f > 0]
    least = max([k for _, _, k in needs], default=1)
    limit = least + 10_000                               # a training share of (nearly) 0 leaves none at any size
    while sum(_part_sizes(shares, least)) >= least and least < limit:    # and one person left for training
        least += 1
    each = ", ".join(f"{name} {f:g}: {k}" for name, f, k in needs)
    if least < limit:
        text = f"at these shares the split needs {least} people at least ({each})"
    else:
        text = f"a training share of {fractions[0]:g} leaves no one to train on at any size ({each})"
    wanted = [max(1, c) if f > 0 else 0 for c, f in zip(_part_sizes(shares, n), shares)]
    if sum(wanted) >= n:                                 # shares that leave no training: one person each
        wanted = [min(c, 1) for c in wanted]
    if sum(wanted) >= n:
        return f"{text}; {n} people are too few to leave one for training beside the others: add people"
    for digits in range(3, 10):                          # the shortest shares that still give these parts
        suggested = [float(f"{c / n:.{digits}g}") for c in wanted]
        if _part_sizes(suggested, n) == wanted:
            break
    split = [round(1.0 - sum(suggested), 10)] + suggested
    return (f"{text}; for {n} people try --split {' '.join(f'{f:g}' for f in split)} "
            f"(split=({', '.join(f'{f:g}' for f in split)}) from Python)")


def train_val_test_split(data, fractions=(0.85, 0.05, 0.10), seed: int = 0):
    """Deterministic random split into training, validation and test indices, by person.

    Parameters
    ----------
    data : FaceDataset, (B,) int array_like or int
        A data set (its ``identity`` says which meshes show one person; a data set without one,
        such as a loaded folder, counts every mesh as its own person), the identity of each item
        directly, or a number of items that are all independent.
    fractions : 3 floats
        Non-negative shares of (train, val, test), summing to 1, applied to the **people**.
    seed : int

    Returns
    -------
    train_idx, val_idx, test_idx : int64 arrays of item indices, each sorted
        Disjoint and together ``0 .. B-1``; no person has meshes in two of them, so the test
        people are unseen in training, as in the paper's data sets.  The validation and test parts
        get ``floor(fraction * people + 0.5)`` people (rounding halves up), training the rest (the
        default 40 people in 5 expressions: 34 / 2 / 4 people, 170 / 10 / 20 meshes).

    Raises
    ------
    ValueError
        For bad fractions, or fractions that leave the training part, or a part with a non-zero
        share, without a single person: then saying how many people the shares need and
        suggesting shares for the people there are (``--split 0.75 0.125 0.125`` for 8 people).

    Used in: ``00_synthetic_faces.ipynb`` and every notebook that trains or evaluates.
    """
    if isinstance(data, FaceDataset):
        groups = np.arange(len(data)) if data.identity is None else np.asarray(data.identity)
    elif isinstance(data, (int, np.integer)) and not isinstance(data, bool):
        if data < 1:
            raise ValueError(f"n must be an integer >= 1, got {data!r}")
        groups = np.arange(int(data))
    else:
        groups = np.asarray(data)
        if groups.ndim != 1 or groups.size == 0 or groups.dtype.kind not in "iu":
            what = f"dtype {groups.dtype}, shape {groups.shape}" if groups.ndim else repr(data)
            raise ValueError(f"data must be a FaceDataset, a non-empty 1-D int array of identities or an "
                             f"integer n >= 1, got {what}")
    fractions = np.asarray(fractions, dtype=np.float64)
    if fractions.shape != (3,) or np.any(~np.isfinite(fractions)) or np.any(fractions < 0):
        raise ValueError(f"fractions must be three non-negative numbers, got {fractions.tolist()}")
    if abs(fractions.sum() - 1.0) > 1e-9:
        raise ValueError(f"fractions must sum to 1, got {fractions.tolist()} (sum {fractions.sum():.6g})")
    people, person = np.unique(groups, return_inverse=True)
    n = len(people)
    n_val, n_test = _part_sizes(fractions[1:], n)
    for name, count, share in (("validation", n_val, fractions[1]), ("test", n_test, fractions[2])):
        if share > 0 and count == 0:
            raise ValueError(f"a {name} share of {share:g} of {n} people rounds to none; "
                             f"{_split_advice(fractions.tolist(), n)}")
    if n_val + n_test >= n:
        raise ValueError(f"fractions {fractions.tolist()} leave no training people out of {n}; "
                         f"{_split_advice(fractions.tolist(), n)}")
    order = np.random.default_rng(seed).permutation(n)
    parts = np.split(order, [n_val, n_val + n_test])
    val, test, train = (np.flatnonzero(np.isin(person, part)).astype(np.int64) for part in parts)
    return train, val, test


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
    n_vertices = check_int(n_vertices, "n_vertices", 30, 200_000)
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
