"""The template hierarchy: which vertices survive each pooling, whom they pool, and the coarse graphs.

Computed once from the template's connectivity (never from positions), after the procedure of
Zhou et al. (2020, fully convolutional mesh autoencoders) and its public code:

1. Walk the level's graph breadth-first from a seed vertex; a vertex becomes a *centre* when no
   centre lies within ``stride - 1`` hops of it (with stride 2: no centre among its neighbours).
2. A centre's *pool neighbourhood* is every vertex within ``radius`` hops, the centre first, then by
   hop distance and index, padded to the level's largest with the index ``n_fine`` (a zero vertex).
3. The *unpool neighbourhood* is its transpose: each fine vertex lists the centres that pool it.
4. The next level's graph joins two centres that lie within ``2 * stride - 1`` hops of each other.

Used in: notebooks/04_vgae_training.ipynb
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, shortest_path

from dsm_lite._checks import check_int
from dsm_lite.mesh import validate_faces

__all__ = ["Level", "Hierarchy", "build_hierarchy", "connectivity_hash", "adjacency"]


def connectivity_hash(faces) -> str:
    """SHA-256 hex digest of a face array's int64 bytes and shape: equal exactly for equal faces."""
    F = np.ascontiguousarray(np.asarray(faces, dtype=np.int64))
    return hashlib.sha256(str(F.shape).encode() + F.tobytes()).hexdigest()


def adjacency(faces, n_vertices: int) -> sp.csr_matrix:
    """Vertex adjacency (n, n) of a triangle mesh: symmetric 0/1 csr, zero diagonal."""
    F = np.asarray(faces)
    i = F[:, [0, 1, 2]].ravel()
    j = F[:, [1, 2, 0]].ravel()
    A = sp.coo_matrix((np.ones(i.size), (i, j)), shape=(n_vertices, n_vertices)).tocsr()
    A = ((A + A.T) > 0).astype(np.int8).tocsr()
    A.setdiag(0)
    A.eliminate_zeros()
    return A


def _hops(A, radius: int) -> sp.csr_matrix:
    """Hop distances up to ``radius`` as a csr matrix whose stored entries are distance + 1.

    Entry (i, j) is stored iff j lies within ``radius`` hops of i (the diagonal holds 1, distance 0),
    so that an unstored entry means "farther" and not "distance 0".
    """
    n = A.shape[0]
    reach = sp.identity(n, dtype=np.int8, format="csr")
    dist = sp.identity(n, dtype=np.int32, format="csr")
    step = (A + sp.identity(n, dtype=np.int8, format="csr")).astype(np.int8)
    for d in range(1, radius + 1):
        grown = ((reach @ step) > 0).astype(np.int8)
        new = grown - reach
        dist = dist + (d + 1) * new.astype(np.int32)
        reach = grown
    dist.eliminate_zeros()
    return dist.tocsr()


def _sorted_rows(dist, rows):
    """Per row of ``dist`` (entries distance + 1), the columns ordered by (distance, index)."""
    out = []
    for r in rows:
        lo, hi = dist.indptr[r], dist.indptr[r + 1]
        cols, d = dist.indices[lo:hi], dist.data[lo:hi]
        out.append(cols[np.lexsort((cols, d))])
    return out


def _padded(lists, pad: int) -> np.ndarray:
    width = max(len(x) for x in lists)
    table = np.full((len(lists), width), pad, dtype=np.int64)
    for r, x in enumerate(lists):
        table[r, :len(x)] = x
    return table


def _transpose(pools, centres, dist, n_fine: int) -> np.ndarray:
    """Unpool table: each fine vertex's covering centres, nearest first (ties: lower index)."""
    pc = np.concatenate([np.full(len(row), c) for c, row in enumerate(pools)])
    pv = np.concatenate(pools)
    d = np.asarray(dist[centres[pc], pv]).ravel().astype(np.int64)
    d[d == 0] = np.iinfo(np.int64).max            # beyond the radius (given to its nearest centre)
    order = np.lexsort((pc, d, pv))
    pc, pv = pc[order], pv[order]
    counts = np.bincount(pv, minlength=n_fine)
    if counts.min() == 0:
        raise AssertionError(f"fine vertex {int(np.argmin(counts))} is in no pool neighbourhood")
    return _padded(np.split(pc, np.cumsum(counts)[:-1]), len(pools))


def _bfs_centres(A, stride: int, seed: int) -> np.ndarray:
    """Centres in breadth-first order: no two within ``stride - 1`` hops (a maximal such set)."""
    n = A.shape[0]
    order = []
    seen = np.zeros(n, dtype=bool)
    for start in [seed] + list(range(n)):
        if not seen[start]:
            comp = breadth_first_order(A, start, directed=False, return_predecessors=False)
            seen[comp] = True
            order.extend(comp.tolist())
    blocked = np.zeros(n, dtype=bool)
    near = _hops(A, stride - 1) if stride > 1 else sp.identity(n, dtype=np.int32, format="csr")
    centres = []
    for v in order:
        if not blocked[v]:
            centres.append(v)
            blocked[near.indices[near.indptr[v]:near.indptr[v + 1]]] = True
    return np.asarray(centres, dtype=np.int64)


def _medoid_centres(D, count: int, iterations: int = 50) -> np.ndarray:
    """``count`` centres that split a set of points into compact patches, given their distances D.

    Farthest-point sampling seeds them (it alone would put them all on the rim); then k-medoids
    alternates giving every point to its nearest centre and moving each centre to the member
    with the least summed distance to its patch. Ties go to the lowest index.
    """
    chosen = [int(np.argmin(D.max(axis=1)))]      # start at the least eccentric point
    nearest = D[chosen[0]].copy()
    for _ in range(count - 1):
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, D[nxt])
    centres = np.asarray(chosen, dtype=np.int64)
    for _ in range(iterations):
        owner = np.argmin(D[centres], axis=0)
        moved = np.array([np.flatnonzero(owner == j)[np.argmin(D[np.ix_(owner == j, owner == j)].sum(axis=1))]
                          for j in range(count)])
        if np.array_equal(moved, centres):
            break
        centres = moved
    return centres


def _template_hops(A0, sources) -> np.ndarray:
    """Hop distances on the template graph from each of ``sources``: (len(sources), n_template)."""
    D = shortest_path(A0, unweighted=True, directed=False, indices=sources)
    D[np.isinf(D)] = np.nanmax(D[np.isfinite(D)]) + 1
    return D


@dataclass(frozen=True)
class Level:
    """One pooling step of a :class:`Hierarchy`, from a fine level to the coarse level it makes.

    Attributes
    ----------
    n_fine, n_coarse : int
        Vertex counts before and after the pooling.
    centres : (n_coarse,) int64 array
        Which fine vertices survive, in the coarse level's order.
    pool : (n_coarse, K) int64 array
        Each centre's pool neighbourhood (fine indices, centre first), padded with ``n_fine``.
    unpool : (n_fine, K') int64 array
        Each fine vertex's covering centres (coarse indices, nearest first), padded with ``n_coarse``.
    graph : (n_coarse, n_coarse) scipy.sparse.csr_matrix
        The coarse level's adjacency.
    """

    n_fine: int
    n_coarse: int
    centres: np.ndarray
    pool: np.ndarray
    unpool: np.ndarray
    graph: sp.csr_matrix


class Hierarchy:
    """The levels of a template, finest first, with the neighbourhoods every layer gathers over.

    Build one with :func:`build_hierarchy`.

    Attributes
    ----------
    graphs : list of scipy.sparse.csr_matrix
        Adjacency of every level, ``graphs[0]`` the template's (``len(levels) + 1`` entries).
    levels : list of Level
        ``levels[i]`` pools level ``i`` into level ``i + 1``.
    stride, radius : int
        The settings it was built with.
    faces_hash : str
        :func:`connectivity_hash` of the template faces.
    """

    def __init__(self, graphs, levels, stride, radius, faces_hash):
        self.graphs, self.levels = graphs, levels
        self.stride, self.radius, self.faces_hash = stride, radius, faces_hash

    @property
    def sizes(self) -> list[int]:
        """Vertex count of every level, finest first."""
        return [g.shape[0] for g in self.graphs]

    def conv_neighbourhood(self, level: int, radius: int | None = None) -> np.ndarray:
        """Neighbourhoods for a convolution that keeps level ``level``: (n, K) int64, padded with n.

        Each vertex first, then every vertex within ``radius`` hops (``self.radius`` by default)
        ordered by hop distance and index.
        """
        A = self.graphs[level]
        dist = _hops(A, self.radius if radius is None else radius)
        return _padded(_sorted_rows(dist, range(A.shape[0])), A.shape[0])

    def template_vertices(self, level: int) -> np.ndarray:
        """The template vertex each vertex of ``level`` stands for, (n_level,) int64 (for drawing)."""
        idx = np.arange(self.sizes[0])
        for lev in self.levels[:level]:
            idx = idx[lev.centres]
        return idx

    def patches(self, level: int) -> np.ndarray:
        """For every template vertex, the vertex of ``level`` nearest to it in template hops: (n_template,) int64.

        The patches a level's vertices summarise, for drawing (ties: the lower index).
        """
        return np.argmin(_template_hops(self.graphs[0], self.template_vertices(level)), axis=0)

    def receptive_field(self, level: int, vertex: int) -> np.ndarray:
        """Template vertices that can reach ``vertex`` of ``level`` through the pool neighbourhoods.

        Returns a (n_template,) bool mask: the union of pool neighbourhoods, composed down to the
        template, i.e. every input vertex the encoder's pooling layers let influence that vertex.
        """
        current = np.array([vertex])
        for lev in reversed(self.levels[:level]):
            rows = lev.pool[current].ravel()
            current = np.unique(rows[rows < lev.n_fine])
        mask = np.zeros(self.sizes[0], dtype=bool)
        mask[current] = True
        return mask

    def __repr__(self):
        sizes = " -> ".join(f"{s:,}" for s in self.sizes)
        return f"Hierarchy({sizes} vertices; stride={self.stride}, radius={self.radius})"


def build_hierarchy(faces, n_vertices: int, n_levels: int = 4, *, stride: int = 2, radius: int = 2,
                    n_latent: int | None = 8, seed_vertex: int = 0) -> Hierarchy:
    """The pooling hierarchy of a template's connectivity.

    Parameters
    ----------
    faces : (m, 3) int array
        Template connectivity.
    n_vertices : int
        Template vertex count.
    n_levels : int
        Pooling steps (the paper's encoder pools four times).
    stride : int
        Centres are at least ``stride`` hops apart (module docstring, step 1).
    radius : int
        Pool neighbourhood radius in hops.
    n_latent : int or None
        Vertex count of the last level. ``None`` applies the breadth-first rule there too (6
        vertices at 3,500 template vertices, 20 at 11,500). An integer instead picks that many
        centres by graph k-medoids in hop distance on the last-but-one level (seeded by
        farthest-point sampling, which alone would put them all on the rim), pools the vertices
        within ``radius`` hops of each, and gives any vertex left uncovered to its nearest centre. The default, 8, is the paper's latent vertex count, reached for any
        template size.
    seed_vertex : int
        Where the breadth-first walk starts.

    Returns
    -------
    hierarchy : Hierarchy

    Raises
    ------
    ValueError
        For bad faces, a count or setting out of range, or a level that would not shrink.
    """
    n = check_int(n_vertices, "n_vertices", 1)
    F = validate_faces(faces, n)
    n_levels = check_int(n_levels, "n_levels", 1)
    stride = check_int(stride, "stride", 1)
    radius = check_int(radius, "radius", 1)
    seed_vertex = check_int(seed_vertex, "seed_vertex", 0, n - 1)
    if n_latent is not None:
        n_latent = check_int(n_latent, "n_latent", 1)
    graphs, levels = [adjacency(F, n)], []
    for step in range(n_levels):
        A = graphs[-1]
        n_fine = A.shape[0]
        last = step == n_levels - 1
        dist = _hops(A, radius)
        if last and n_latent is not None:
            if n_latent >= n_fine:
                raise ValueError(f"n_latent={n_latent} must be below the {n_fine} vertices of level "
                                 f"{step}; use fewer levels or a smaller n_latent")
            # hop distances measured on the template, between the vertices this level stands for:
            # the coarse graphs are nearly complete, so their own hop counts say little
            stand_for = np.arange(n)
            for lev in levels:
                stand_for = stand_for[lev.centres]
            D = _template_hops(graphs[0], stand_for)[:, stand_for]
            centres = _medoid_centres(D, n_latent)
            owner = centres[np.argmin(D[centres], axis=0)]    # each vertex's nearest centre
            pools = []
            for c, row in zip(centres, _sorted_rows(dist, centres)):
                extra = np.setdiff1d(np.flatnonzero(owner == c), row)
                pools.append(np.concatenate([row, extra[np.lexsort((extra, D[c, extra]))]]))
        else:
            centres = _bfs_centres(A, stride, seed_vertex if step == 0 else 0)
            pools = _sorted_rows(dist, centres)
        if centres.size >= n_fine:
            raise ValueError(f"level {step} ({n_fine} vertices) does not shrink with stride={stride}; "
                             "use a stride of at least 2")
        n_coarse = centres.size
        pool = _padded(pools, n_fine)
        unpool = _transpose(pools, centres, dist, n_fine)
        far = _hops(A, 2 * stride - 1)[centres][:, centres]
        graph = ((far > 0).astype(np.int8)).tocsr()
        graph.setdiag(0)
        graph.eliminate_zeros()
        levels.append(Level(n_fine, n_coarse, centres, pool, unpool, graph))
        graphs.append(graph)
    return Hierarchy(graphs, levels, stride, radius, connectivity_hash(F))
