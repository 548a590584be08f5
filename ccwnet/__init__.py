"""CCW-Net: causal concept wrappers for frozen policies. Domain-free: concepts arrive as names."""

from ccwnet.concepts import ConceptSpec
from ccwnet.model import HEADS, CCWNet, Forward

__all__ = ["HEADS", "CCWNet", "ConceptSpec", "Forward"]
