"""dsm_lite: Deep Spectral Meshes, taught and reproduced.

Multi-frequency facial mesh processing: Laplacian eigenbases split a mesh's deformation from a mean
into frequency bands, each band gets its own representation, and two mutually conditioned
variational graph autoencoders learn them.  See ``notebooks/`` for the guided tour.

Module map, in layers: a module imports only from its own layer and the layers listed before it
(lower ones; ``tests/test_layers.py`` holds it, with the rules below).

=============  ==================================================================================
geometry       ``mesh`` (validation, I/O, normals, alignment), ``laplacian`` (cotangent Laplacian,
               mass), ``spectral`` (eigenbasis, band split), ``dr`` (deformation representation),
               ``metrics`` (L1, DAME and the paper's units), ``linear`` (PCA, ridge)
data           ``synthetic`` (the face generator), ``datasets`` (data sets, folders, splits),
               ``difficulty`` (how hard a data set is for linear models)
features       ``features`` (representations, the two-band pipeline), ``store`` (a folder's
               features on disk)
learning       ``nn`` (hierarchy, vcConv, VGAE), ``model`` (DSM and the baseline, one interface),
               ``config`` (TrainConfig), ``distributed`` (torchrun), ``checkpoint`` (run files),
               ``train`` (the loop)
experiments    ``evaluation`` (scores, tables, the comparison), ``pretrained`` (the shipped models),
               ``editing`` (codes, band edits, the editor's logic), ``factors`` (factor probes,
               band swaps), ``transfer`` (deformation transfer against ground truth), ``splitting``
               (choosing the split k),
               ``exercises`` (the notebooks' graders)
interface      ``render`` (matplotlib pictures), ``viewer`` (ipywidgets and pythreejs),
               ``cli`` (the ``dsm-lite`` command)
=============  ==================================================================================

Rules besides the order: the geometry layer never imports torch, matplotlib or widgets; only
``viewer`` imports ipywidgets and pythreejs; no module imports another module's private
(underscored) name. ``_checks``, ``_io`` and ``_memory`` are shared helpers below every layer.
"""

__version__ = "0.1.0"

#: The layers of the module map above, lowest first (``tests/test_layers.py`` checks the imports).
LAYERS = {
    "geometry": ("mesh", "laplacian", "spectral", "dr", "metrics", "linear"),
    "data": ("synthetic", "datasets", "difficulty"),
    "features": ("features", "store"),
    "learning": ("nn", "model", "config", "distributed", "checkpoint", "train"),
    "experiments": ("evaluation", "pretrained", "editing", "factors", "transfer", "splitting", "exercises"),
    "interface": ("render", "viewer", "cli"),
}
#: Helper modules that every layer may use.
HELPERS = ("_checks", "_io", "_memory")
