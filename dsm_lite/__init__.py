"""dsm_lite: Deep Spectral Meshes, taught and reproduced.

Multi-frequency facial mesh processing: Laplacian eigenbases split a mesh's deformation from a mean
into frequency bands, each band gets its own representation, and two mutually conditioned
variational graph autoencoders learn them.  See ``notebooks/`` for the guided tour.
"""

__version__ = "0.1.0"
