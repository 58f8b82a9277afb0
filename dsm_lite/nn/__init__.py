"""Graph neural network parts: the template hierarchy, vcConv blocks and the single-band VGAE."""

from .hierarchy import Hierarchy, Level, adjacency, build_hierarchy, connectivity_hash
from .layers import MeshBlock, VcConv, gather
from .vgae import PAPER_BASIS, PAPER_CHANNELS, VGAE, kl_divergence

__all__ = ["Hierarchy", "Level", "adjacency", "build_hierarchy", "connectivity_hash", "MeshBlock",
           "VcConv", "gather", "PAPER_BASIS", "PAPER_CHANNELS", "VGAE", "kl_divergence"]
