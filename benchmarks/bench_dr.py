"""Benchmark DR encode/decode and DAME at the paper's scale, against a per-vertex loop, in one run.

1. DR: ``DeformationRepresentation.encode`` + ``decode`` of the high bands of 200 aligned synthetic
   faces of about 11,500 vertices (FaceWarehouse's size; high band at k = 4 % of n), decoded plainly
   (``refine=0``), against a straightforward implementation that loops over vertices in Python (``loop_encode``,
   ``loop_decode`` below: one one-ring fit, SVD and rotation conversion per vertex, one sparse
   solve per mesh). The loop runs on a few meshes and its time per mesh is compared; both give
   the same features and meshes (checked here, and in tests/test_dr.py on a small mesh). The
   default decode, with ``DEFAULT_REFINE`` steps, is timed on a tenth of the meshes, against the
   same fixed-point steps taken literally (``refined_the_long_way``: every step re-encodes to
   features and decodes them, where ``decode`` skips the feature round trip wherever it is the
   identity).
2. DAME of 200 mesh pairs (each face against its DR round trip), in one batched call and one
   pair at a time.

Both sides of every ratio are measured in this run, so the ratios stand even on a busy machine;
the absolute times do not. Prints a markdown table.

Usage: ``python benchmarks/bench_dr.py [--n-vertices 11500] [--n-meshes 200] [--loop-meshes 2]``
"""

import argparse
import os
import platform
import time

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.spatial.transform import Rotation

import dsm_lite.dr as dr_module
from dsm_lite.datasets import synthetic_faces
from dsm_lite.dr import DEFAULT_REFINE, DeformationRepresentation
from dsm_lite.mesh import align
from dsm_lite.metrics import dame
from dsm_lite.spectral import SpectralBasis, default_k


# --------------------------------------------------------------------------------------------
# the per-vertex loop reference (also imported by tests/test_dr.py)


class LoopDR:
    """DR done one vertex at a time, the way a first implementation would write it.

    Shares only the reference's edge weights with :class:`DeformationRepresentation`; rings,
    normals, fits, decompositions and right-hand sides are all computed per vertex.
    """

    def __init__(self, V, F, edges, weights, normal_weight):
        self.V, self.F, self.normal_weight = V, F, normal_weight
        n = len(V)
        self.ring = [[] for _ in range(n)]
        self.ring_weights = [[] for _ in range(n)]
        for (i, j), c in zip(edges.tolist(), weights.tolist()):
            self.ring[i].append(j)
            self.ring_weights[i].append(c)
            self.ring[j].append(i)
            self.ring_weights[j].append(c)
        self.ring = [np.array(r) for r in self.ring]
        self.ring_weights = [np.array(w) for w in self.ring_weights]
        self.faces_of = [[] for _ in range(n)]
        for f, face in enumerate(F.tolist()):
            for v in face:
                self.faces_of[v].append(f)
        self.nu = np.array([self.scaled_normal(V, i) for i in range(n)])
        L = sp.lil_matrix((n, n))
        for i in range(n):
            for j, c in zip(self.ring[i], self.ring_weights[i]):
                L[i, j] -= c
                L[i, i] += c
        self.L = sp.csc_matrix(L[1:, 1:])

    def scaled_normal(self, P, i):
        N = np.zeros(3)
        for f in self.faces_of[i]:
            a, b, c = P[self.F[f]]
            N += np.cross(b - a, c - a)
        return N / np.sqrt(np.linalg.norm(N))

    def gradient(self, P, i):
        ring, c = self.ring[i], self.ring_weights[i]
        e = self.V[ring] - self.V[i]
        e_def = P[ring] - P[i]
        c_nu = self.normal_weight * c.mean()
        nu, nu_def = self.nu[i], self.scaled_normal(P, i)
        A = (c[:, None] * e).T @ e + c_nu * np.outer(nu, nu)
        B = (c[:, None] * e_def).T @ e + c_nu * np.outer(nu_def, nu)
        return np.linalg.solve(A.T, B.T).T

    def encode(self, P):
        features = np.empty((len(self.V), 9))
        for i in range(len(self.V)):
            T = self.gradient(P, i)
            U, sigma, Vt = np.linalg.svd(T)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
            R = U @ D @ Vt
            S = Vt.T @ D @ np.diag(sigma) @ Vt
            features[i, :3] = Rotation.from_matrix(R).as_rotvec()
            features[i, 3:] = (S - np.eye(3))[np.triu_indices(3)]
        return features

    def decode(self, features):
        n = len(self.V)
        T = np.empty((n, 3, 3))
        for i in range(n):
            S = np.eye(3)
            S[np.triu_indices(3)] += features[i, 3:]
            S[np.tril_indices(3, -1)] = S.T[np.tril_indices(3, -1)]
            T[i] = Rotation.from_rotvec(features[i, :3]).as_matrix() @ S
        b = np.zeros((n, 3))
        for i in range(n):
            for j, c in zip(self.ring[i], self.ring_weights[i]):
                b[i] += c * 0.5 * (T[i] + T[j]) @ (self.V[i] - self.V[j])
        x = np.zeros((n, 3))
        x[1:] = sla.spsolve(self.L, b[1:])
        return x - x.mean(axis=0) + self.V.mean(axis=0)


# --------------------------------------------------------------------------------------------


def timed(f, *args, **kwargs):
    t = time.perf_counter()
    out = f(*args, **kwargs)
    return out, time.perf_counter() - t


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-vertices", type=int, default=11500)
    parser.add_argument("--n-meshes", type=int, default=200)
    parser.add_argument("--loop-meshes", type=int, default=2, help="meshes the per-vertex loop runs on")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the fast side (median taken)")
    args = parser.parse_args()
    load_start = os.getloadavg()

    ds = synthetic_faces(n_meshes=args.n_meshes, n_vertices=args.n_vertices, seed=0)
    P, _ = align(ds.vertices)
    mean, F = P.mean(axis=0), ds.faces
    n, B = mean.shape[0], args.n_meshes
    k = default_k(n)
    basis = SpectralBasis.from_mesh(mean, F, k)
    low, high_dev = basis.split(P - mean)
    high = high_dev + mean

    # ---- 1. DR ---------------------------------------------------------------------------------
    dr, t_setup = timed(DeformationRepresentation, mean, F)
    enc_runs, dec_runs = [], []
    for _ in range(args.repeat):
        features, t = timed(dr.encode, high)
        enc_runs.append(t)
        rec, t = timed(dr.decode, features, refine=0)
        dec_runs.append(t)
    t_enc, t_dec = float(np.median(enc_runs)) / B, float(np.median(dec_runs)) / B
    few = max(1, B // 10)
    rec_refined, t_refine = timed(dr.decode, features[:few], refine=DEFAULT_REFINE)
    t_refine /= few
    rec_long, t_long = timed(refined_the_long_way, dr, features[:few])
    t_long /= few
    long_diff = float(np.abs(rec_long - rec_refined).max())

    loop, t_loop_setup = timed(LoopDR, mean, F, dr.edges, dr.weights, dr.normal_weight)
    loop_enc, loop_dec, feat_diff, rec_diff = [], [], 0.0, 0.0
    for b in range(args.loop_meshes):
        f_loop, t = timed(loop.encode, high[b])
        loop_enc.append(t)
        r_loop, t = timed(loop.decode, f_loop)
        loop_dec.append(t)
        feat_diff = max(feat_diff, float(np.abs(f_loop - features[b]).max()))
        rec_diff = max(rec_diff, float(np.abs(r_loop - rec[b]).max()))
    t_loop_enc, t_loop_dec = float(np.mean(loop_enc)), float(np.mean(loop_dec))

    # ---- 2. DAME ------------------------------------------------------------------------------
    # Each face with its high band replaced by DR's round trip (placed at the band's centroid).
    rebuilt = low + (rec - rec.mean(axis=1, keepdims=True) + high.mean(axis=1, keepdims=True))
    dame(P[0], rebuilt[0], F)                       # builds and caches the edge tables
    dame_runs = [timed(dame, P, rebuilt, F)[1] for _ in range(args.repeat)]
    values = dame(P, rebuilt, F)
    t_dame_batch = float(np.median(dame_runs)) / B
    single = [timed(dame, P[b], rebuilt[b], F)[1] for b in range(min(B, 50))]
    t_dame_single = float(np.median(single))

    # ---- report -------------------------------------------------------------------------------
    load_end = os.getloadavg()
    # decode places meshes at the reference's centroid; compare at each band's own
    high_err = np.linalg.norm(rebuilt - P) / np.linalg.norm(high - mean)
    rec_refined += high[:few].mean(axis=1, keepdims=True) - rec_refined.mean(axis=1, keepdims=True)
    refined_err = np.linalg.norm(rec_refined - high[:few]) / np.linalg.norm(high[:few] - mean)
    print(f"# bench_dr: {B} aligned synthetic faces, n = {n} vertices, m = {len(F)} faces; "
          f"DR of the high band (k = {k})\n")
    print(f"machine: {os.cpu_count()} CPUs, load average {load_start[0]:.1f} at start and "
          f"{load_end[0]:.1f} at end; Python {platform.python_version()}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}\n")
    ms = 1e3
    loop_total, ours_total = t_loop_enc + t_loop_dec, t_enc + t_dec
    rows = [
        ("set-up, once per reference (s)", f"{t_loop_setup:.2f}", f"{t_setup:.2f}", ""),
        ("DR encode, per mesh (ms)", f"{ms * t_loop_enc:.0f}", f"{ms * t_enc:.1f}",
         f"{t_loop_enc / t_enc:.0f}× faster"),
        ("DR decode, plain (refine=0), per mesh (ms)", f"{ms * t_loop_dec:.0f}", f"{ms * t_dec:.1f}",
         f"{t_loop_dec / t_dec:.0f}× faster"),
        ("DR encode + decode, per mesh (ms)", f"{ms * loop_total:.0f}", f"{ms * ours_total:.1f}",
         f"{loop_total / ours_total:.0f}× faster"),
        (f"DR encode + decode, {B} meshes (s)", f"{B * loop_total:.0f} (extrapolated)",
         f"{B * ours_total:.2f}", ""),
        (f"decode with refine={DEFAULT_REFINE} (the default), per mesh (ms); baseline: every step re-encodes "
         f"through the features", f"{ms * t_long:.1f}", f"{ms * t_refine:.1f}", f"{t_long / t_refine:.0f}× faster"),
        ("refined decode, the long way vs dsm_lite: max position difference", "", f"{long_diff:.1e}", ""),
        ("loop vs vectorised: max feature / position difference", "", f"{feat_diff:.1e} / {rec_diff:.1e}", ""),
        (f"DAME, {B} pairs in one call, per pair (ms)", "", f"{ms * t_dame_batch:.2f}", ""),
        ("DAME, one pair per call (ms)", "", f"{ms * t_dame_single:.2f}", ""),
    ]
    print("| quantity | per-vertex loop | dsm_lite | ratio |")
    print("|---|---:|---:|---:|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(f"\nThe loop ran on {args.loop_meshes} meshes (encode {', '.join(f'{t:.1f}' for t in loop_enc)} s, "
          f"decode {', '.join(f'{t:.1f}' for t in loop_dec)} s); dsm_lite on all {B}, {args.repeat} times "
          f"(median used). High-band round trip: {100 * high_err:.1f} % of the high band's deviation "
          f"from the mean without refinement, {100 * refined_err:.1f} % with refine={DEFAULT_REFINE} on "
          f"the first {few} meshes. DAME × 10² of the faces rebuilt with that round trip: "
          f"mean {100 * values.mean():.3f}, max {100 * values.max():.3f}.")


def refined_the_long_way(dr, features):
    """The default decode with every refinement step re-encoding to features and decoding them at
    every vertex (``dsm_lite.dr._feature_round_trip``), as the fixed point is written: the baseline."""
    fast = dr_module._re_encoded_gradients
    dr_module._re_encoded_gradients = dr_module._feature_round_trip
    try:
        return dr.decode(features, refine=DEFAULT_REFINE)
    finally:
        dr_module._re_encoded_gradients = fast


if __name__ == "__main__":
    main()
