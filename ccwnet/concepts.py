"""Concepts as names in mutually exclusive pairs: the only thing CCW-Net knows of a domain."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["ConceptSpec"]


@dataclass(frozen=True)
class ConceptSpec:
    """Mutually exclusive concept pairs; blocks are ordered pair by pair, first concept first.

    The treatment of a sample is one boolean per pair: True = the pair's first concept is active.
    """

    pairs: tuple[tuple[str, str], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "pairs", tuple(tuple(p) for p in self.pairs))
        names = [n for p in self.pairs for n in p]
        if not self.pairs or any(len(p) != 2 for p in self.pairs) or len(set(names)) != len(names):
            raise ValueError(f"pairs must be distinct (first, second) names, got {self.pairs!r}")

    @property
    def names(self) -> tuple[str, ...]:
        """Concept names in block order."""
        return tuple(n for p in self.pairs for n in p)

    @property
    def num_pairs(self) -> int:
        return len(self.pairs)

    @property
    def num_concepts(self) -> int:
        return 2 * len(self.pairs)

    def active_mask(self, treatment: torch.Tensor) -> torch.Tensor:
        """(B, P) booleans -> (B, J) booleans: which concept block of each pair is active."""
        first = treatment.bool()
        return torch.stack((first, ~first), dim=-1).reshape(len(first), self.num_concepts)
