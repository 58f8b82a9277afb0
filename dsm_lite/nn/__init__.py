"""Graph neural network parts: the template hierarchy, vcConv blocks and the single-band VGAE."""

from dsm_lite.nn.hierarchy import Hierarchy, Level, adjacency, build_hierarchy, connectivity_hash
from dsm_lite.nn.layers import MeshBlock, VcConv, gather
from dsm_lite.nn.vgae import PAPER_BASIS, PAPER_CHANNELS, VGAE, check_batch, kl_divergence

__all__ = ["Hierarchy", "Level", "adjacency", "build_hierarchy", "connectivity_hash", "MeshBlock",
           "VcConv", "gather", "PAPER_BASIS", "PAPER_CHANNELS", "VGAE", "check_batch", "kl_divergence"]
