"""Regenerate docs/synthetic_faces.png and docs/synthetic_factors.png (run from the repo root)."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from dsm_lite.datasets import sample_identities, synthetic_faces
from dsm_lite.mesh import vertex_normals
from dsm_lite.render import render_mesh

ds = synthetic_faces()  # the default data set: 40 people x 5 expressions, 3,500 vertices, seed 0
model, F = ds.model, ds.faces
faces = ds.unposed()  # undo the random poses so that people can be compared
span = 0.5 * np.ptp(faces[..., :2], axis=1).max() * 1.03


def active(b):
    values = [(name, ds.factors[name][b]) for name in model.expression_factors if ds.factors[name][b] > 0]
    return ", ".join(f"{name} {value:.1f}" for name, value in values) or "neutral"


# ---- docs/synthetic_faces.png: five people, each in their five expressions ------------------
people = 5
fig = plt.figure(figsize=(15.5, 3.35 * people))
grid = fig.add_gridspec(people, 5, hspace=0.16, wspace=0.02, left=0.01, right=0.99, top=0.925, bottom=0.01)
for p in range(people):
    for e in range(5):
        b = 5 * p + e
        ax = fig.add_subplot(grid[p, e])
        title = f"person {p}, age {ds.factors['age'][b]:.2f}: " if e == 0 else ""
        render_mesh(faces[b], F, ax=ax, span=span, title=title + active(b))
        ax.title.set_fontsize(8)
fig.suptitle("synthetic_faces(): the first five people of the default data set in their five expressions "
             "(expression 0 is neutral; poses undone).\nA person keeps their shape and wrinkles; expressions "
             "move the jaw, mouth corners, brows, lids and cheeks, and deepen their own wrinkles", fontsize=11)
fig.savefig("docs/synthetic_faces.png", dpi=80)
plt.close(fig)

# ---- docs/synthetic_factors.png: what each factor does --------------------------------------
N = vertex_normals(model.template, F)
identity = model.identity_factors
expressions = model.expression_factors
fig = plt.figure(figsize=(20, 15.5))
grid = fig.add_gridspec(5, 12, hspace=0.14, wspace=0.02, left=0.005, right=0.995, top=0.945, bottom=0.01)
view = (5, 40)
for j, name in enumerate(identity):
    for i, value in enumerate([-2.0, 2.0]):
        ax = fig.add_subplot(grid[i, j])
        render_mesh(model.generate({name: value}), F, ax=ax, view=view, span=span, title=f"{name} = {value:+.0f}")
        ax.title.set_fontsize(8)
for j, name in enumerate(expressions + ("age",)):
    ax = fig.add_subplot(grid[2, j])
    render_mesh(model.generate({name: 1.0}), F, ax=ax, view=view, span=span, title=f"{name} = 1")
    ax.title.set_fontsize(8)
    ax = fig.add_subplot(grid[3, j])
    D = model.factor_deformation(name, 1.0)
    moved = np.linalg.norm(D, axis=1)
    render_mesh(model.template, F, ax=ax, scalars=moved, cmap="magma", clim=(0.0, moved.max()),
                view="front", span=span, title=f"{name}: up to {moved.max():.1f} mm")
    ax.title.set_fontsize(8)
# detail: the same depth on three people (identity and expression at the mean), as normal heights
draws = sample_identities(3, seed=4)
detail = {name: draws[name] for name in model.detail_parameters} | {name: np.ones(3) for name in model.detail_factors}
P = model.generate(detail) - model.template
for j in range(3):
    ax = fig.add_subplot(grid[4, 4 * j:4 * j + 2])
    render_mesh(model.template + P[j], F, ax=ax, span=span, title=f"detail of person {j} (every depth 1, age 0)")
    ax = fig.add_subplot(grid[4, 4 * j + 2:4 * j + 4])
    height = (P[j] * N).sum(axis=1)
    scale = np.abs(height).max()
    render_mesh(model.template, F, ax=ax, scalars=height, cmap="RdBu_r", clim=(-scale, scale), span=span,
                title=f"its height along the normal: ±{scale:.2f} mm")
fig.suptitle("SyntheticFaceModel.  Rows 1-2: each identity factor at -2 and +2 standard deviations, three-quarter "
             "view.  Rows 3-4: each expression at full intensity, and age 1, with how far each vertex moves.\n"
             "Row 5: the detail families of three people at the same depths: position, spacing, orientation, count "
             "and each line's course differ from person to person", fontsize=11)
fig.savefig("docs/synthetic_factors.png", dpi=65)
