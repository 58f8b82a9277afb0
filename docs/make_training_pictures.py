"""Regenerate docs/training/shipped_curves.png and print the README's table of the shipped models.

Run from the repo root after `dsm-lite ship`. Reads the shipped files' histories and recorded
metrics only (no model is rebuilt), so it takes seconds.
"""
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from dsm_lite.checkpoint import load_checkpoint, plot_history
from dsm_lite.metrics import DAME_SCALE, L1_SCALE
from dsm_lite.pretrained import PRETRAINED, PRETRAINED_DIR

shipped = {name: load_checkpoint(PRETRAINED_DIR / f"{name}.pt") for name in PRETRAINED}

fig, axes = plt.subplots(1, len(shipped), figsize=(15, 3.8))
for ax, (name, state) in zip(axes, shipped.items()):
    plot_history(PRETRAINED_DIR / f"{name}.pt", ax=ax, title=f"{name} (kept: epoch {state['epoch']})")
    ax.axvline(state["epoch"], color="0.5", lw=0.8, ls=":")
fig.suptitle("Shipped models: training (solid) and validation (dashed) L1 per epoch; dotted: the epoch kept", fontsize=10)
fig.tight_layout()
fig.savefig("docs/training/shipped_curves.png", dpi=80)

splits = ("train", "test", "unseen")
print("| L1 ×10⁻³ / DAME ×10⁻² | epochs (kept) | " + " | ".join(splits) + " |")
print("|---|---|" + "---|" * len(splits))
cell = lambda r: f"{r['l1'] * L1_SCALE:.2f} / {r['dame'] * DAME_SCALE:.2f}"
for name, state in shipped.items():
    m, meta = state["metrics"], state["meta"]
    print(f"| `{name}` | {meta['epochs_trained']} ({meta['best_epoch']}) | " + " | ".join(cell(m[s]["model"]) for s in splits) + " |")
ref = shipped[PRETRAINED[0]]["metrics"]
print("| mean face | | " + " | ".join(cell(ref[s]["mean"]) for s in splits) + " |")
print(f"| PCA-{ref['pca_components']} (fitted on train) | | " + " | ".join(cell(ref[s]["pca"]) for s in splits) + " |")
print(json.dumps({name: s["meta"]["wall_seconds"] for name, s in shipped.items()}))
