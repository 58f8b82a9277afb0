"""Regenerate docs/synthetic_faces.png and docs/synthetic_factors.png (run from the repo root)."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from dsm_lite.datasets import synthetic_faces
from dsm_lite.mesh import vertex_normals
from dsm_lite.render import render_mesh

ds = synthetic_faces()  # the default data set: 200 faces, 3,500 vertices, seed 0
model, F = ds.model, ds.faces
faces = ds.unposed()  # undo the random poses so that identities can be compared
span = 0.5 * np.ptp(faces[..., :2], axis=1).max() * 1.03

# ---- docs/synthetic_faces.png: the mean, eleven samples, and one face young and old ---------
fig = plt.figure(figsize=(15.5, 10.6))
grid = fig.add_gridspec(3, 6, hspace=0.1, wspace=0.02, left=0.01, right=0.99, top=0.94, bottom=0.01)
for i in range(12):
    ax = fig.add_subplot(grid[i // 6, i % 6])
    if i == 0:
        render_mesh(model.template, F, ax=ax, span=span, title="mean face (all factors 0)")
    else:
        b = i - 1
        render_mesh(faces[b], F, ax=ax, span=span, title=f"{ds.names[b]},  age {ds.factors['age'][b]:.2f}")

first = np.stack([ds.factors[name][:11] for name in model.high_factors]).sum(axis=0)
b = int(np.argmax(first))  # the face among the eleven with the deepest details
identity = {name: ds.factors[name][b] for name in model.factor_names}
crops = [(None, ""), (((-52, 62), (18, 97)), ": forehead"), (((-48, 48), (-78, 8)), ": mouth")]
for k, (box, what) in enumerate(crops):
    for j, age in enumerate([0.0, 1.0]):
        ax = fig.add_subplot(grid[2, 2 * k + j])
        render_mesh(model.generate({**identity, "age": age}), F, ax=ax, span=span,
                    title=f"{ds.names[b]} at age {age:.0f}{what}")
        if box is not None:
            ax.set_xlim(*box[0])
            ax.set_ylim(*box[1])
fig.suptitle("synthetic_faces(): the mean face and the first eleven faces of the default data set "
             "(poses undone); bottom: one identity at age 0 and age 1 (volume loss, deeper lines)",
             fontsize=11)
fig.savefig("docs/synthetic_faces.png", dpi=90)
plt.close(fig)

# ---- docs/synthetic_factors.png: what each factor does --------------------------------------
N = vertex_normals(model.template, F)
names = model.low_factors + ("age",)
fig = plt.figure(figsize=(20, 12.5))
grid = fig.add_gridspec(4, 10, hspace=0.12, wspace=0.02, left=0.005, right=0.995, top=0.93, bottom=0.01)
view = (5, 40)
for j, name in enumerate(names):
    lo, hi = (0.0, 1.0) if name == "age" else (-2.0, 2.0)
    for i, value in enumerate([lo, hi]):
        ax = fig.add_subplot(grid[i, j])
        render_mesh(model.generate({name: value}), F, ax=ax, view=view, span=span,
                    title=f"{name} = {value:+.0f}")
    ax = fig.add_subplot(grid[2, j])
    along = (model.factor_deformation(name, 1.0) * N).sum(axis=1)
    across = np.linalg.norm(model.factor_deformation(name, 1.0), axis=1)
    scale = max(np.abs(along).max(), 1e-9)
    render_mesh(model.template, F, ax=ax, scalars=along, cmap="RdBu_r", clim=(-scale, scale),
                view="front", span=span, title=f"at +1: ±{scale:.1f} mm")
details = model.high_factors
boxes = {"forehead_lines": ((-55, 55), (30, 97)), "glabella_lines": ((-30, 30), (5, 65)),
         "crows_feet": ((20, 80), (-15, 45)), "nasolabial_folds": ((-50, 50), (-75, 0)),
         "skin_texture": ((-60, 60), (-50, 70))}
for j, name in enumerate(details):
    P = model.generate({name: 1.0, "age": 1.0})
    ax = fig.add_subplot(grid[3, j])
    render_mesh(P, F, ax=ax, view=(5, 25) if name == "crows_feet" else "front",
                title=f"{name} = 1, age 1")
    ax.set_xlim(*boxes[name][0]); ax.set_ylim(*boxes[name][1])
    ax = fig.add_subplot(grid[3, 5 + j])
    along = (P - model.generate({"age": 1.0})) @ np.eye(3)
    along = (along * N).sum(axis=1)
    scale = np.abs(along).max()
    render_mesh(model.template, F, ax=ax, scalars=along, cmap="RdBu_r", clim=(-scale, scale),
                title=f"{name}: ±{scale:.2f} mm")
    ax.set_xlim(*boxes[name][0]); ax.set_ylim(*boxes[name][1])
fig.suptitle("SyntheticFaceModel factors.  Rows 1-2: each identity factor at -2 and +2 standard deviations "
             "(age at 0 and 1), three-quarter view.  Row 3: its displacement along the normal at +1 (red out, "
             "blue in).\nRow 4: the five detail factors at depth 1 and age 1, shaded close-ups and their "
             "displacement along the normal (about 6 edge lengths per wavelength)", fontsize=11)
fig.savefig("docs/synthetic_factors.png", dpi=70)
