"""Concepts as names in mutually exclusive pairs: the only thing CCW-Net knows of a domain."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = ["ConceptSpec"]


@dataclass(frozen=True)
class ConceptSpec:
    """Mutually exclusive concept pairs, and the layout of their blocks.

    The treatment of a sample is one boolean per pair: True = the pair's first concept is
    active. Concept blocks (of pre-activations, concept vectors, effects) are ordered pair by
    pair, first concept first: every place that needs the layout asks this class for it.

    Args:
        pairs: the concept names, (first, second) per pair, all distinct, e.g.
            `(("Lead", "Lag"), ("Climb", "Dive"))`.

    Raises:
        ValueError: no pair, a pair of other than two names, or a name used twice.
    """

    pairs: tuple[tuple[str, str], ...]
    """The (first, second) concept names of each pair."""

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

    @property
    def pair_names(self) -> tuple[str, ...]:
        """One name per pair, "First_Second"."""
        return tuple(f"{a}_{b}" for a, b in self.pairs)

    def blocks(self, pair: int) -> slice:
        """The blocks of one pair's two concepts."""
        return slice(2 * pair, 2 * pair + 2)

    @property
    def first_blocks(self) -> list[int]:
        """The block of each pair's first concept, pair by pair."""
        return [2 * p for p in range(self.num_pairs)]

    @property
    def second_blocks(self) -> list[int]:
        """The block of each pair's second concept, pair by pair."""
        return [2 * p + 1 for p in range(self.num_pairs)]

    @property
    def block_pairs(self) -> list[int]:
        """The pair each block belongs to."""
        return [p for p in range(self.num_pairs) for _ in range(2)]

    def active_mask(self, treatment: torch.Tensor) -> torch.Tensor:
        """(B, P) booleans -> (B, J) booleans: which concept block of each pair is active."""
        import torch  # on first use: the settings read this class without loading torch

        first = treatment.bool()
        return torch.stack((first, ~first), dim=-1).reshape(len(first), self.num_concepts)

    def active_blocks(self, treatment: torch.Tensor) -> torch.Tensor:
        """(.., P) booleans -> (.., P) block indices: each pair's active concept (its first
        block where the treatment is true, else its second)."""
        import torch  # on first use: the settings read this class without loading torch

        first = torch.as_tensor(self.first_blocks, device=treatment.device)
        return first + (~treatment.bool()).long()

    def to_active(self, per_pair: torch.Tensor, treatment: torch.Tensor) -> torch.Tensor:
        """(B, P, ...) values per pair -> (B, J, ...): on each pair's active block, 0 on the other."""
        import torch  # on first use: the settings read this class without loading torch

        mask = self.active_mask(treatment)
        mask = mask.view(*mask.shape, *([1] * (per_pair.dim() - 2)))
        return torch.where(mask, per_pair[:, self.block_pairs], 0.0)
