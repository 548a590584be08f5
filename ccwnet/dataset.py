"""One split's tensors: the frozen latent, covariates, treatment, the expert's action, labels."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["Dataset"]


class Dataset(NamedTuple):
    """Tensors of one split: latent z, covariates x, treatment (B, P) booleans, expert action y,
    and which pairs are labelled (B, P) booleans (None: every pair of every row).

    A pair that is unlabelled on a row (say, Climb/Dive in level flight) gives that row no
    concept loss for the pair; a row with any pair unlabelled is neither a donor nor scored for
    alignment, since its treatment group is not defined. It still counts for imitation.

    Args:
        z: the policy's latent, (B, latent) floats: what CCW-Net reads.
        x: the covariates matched on, (B, p) floats (the observations).
        treatment: (B, P) booleans, True where the pair's first concept is active.
        y: the policy's actions, (B, A) floats in [-1, 1] (the head ends in tanh).
        labelled: (B, P) booleans, which pairs each row labels; None: all.
    """

    z: torch.Tensor
    """The policy's latent, (B, latent)."""
    x: torch.Tensor
    """The covariates matched on, (B, p)."""
    treatment: torch.Tensor
    """(B, P) booleans: the pair's first concept active."""
    y: torch.Tensor
    """The policy's actions, (B, A)."""
    labelled: torch.Tensor | None = None
    """(B, P) booleans: which pairs each row labels; None: all."""

    @classmethod
    def from_numpy(cls, z, x, treatment, y, device: str = "cpu", labelled=None) -> Dataset:
        """A Dataset of arrays (the fields' meanings as the class's), copied once into
        row-major (C-order) tensors whatever the arrays' order: a DataFrame's to_numpy() is
        column-major, and a minibatch gathers whole rows of the latent.

        Args:
            z, x, treatment, y, labelled: array-likes, as the class's fields.
            device: the torch device of the tensors.

        Returns:
            The Dataset, float32 and bool tensors that share no memory with the arrays.
        """
        f = lambda a: _tensor(a, np.float32, device)  # noqa: E731
        b = lambda a: _tensor(a, bool, device)  # noqa: E731
        return cls(f(z), f(x), b(treatment), f(y), None if labelled is None else b(labelled))

    def __len__(self) -> int:
        return len(self.z)

    @property
    def pair_labelled(self) -> torch.Tensor:
        """(B, P) booleans: the pairs labelled on each row."""
        if self.labelled is None:
            return torch.ones_like(self.treatment, dtype=torch.bool)
        return self.labelled.bool()

    @property
    def complete(self) -> torch.Tensor:
        """(B,) booleans: rows with every pair labelled (a treatment group, a donor, a target)."""
        return self.pair_labelled.all(dim=1)

    def take(self, idx: torch.Tensor) -> Dataset:
        return Dataset(*(None if t is None else t[idx] for t in self))

    def to(self, device: str | torch.device) -> Dataset:
        return Dataset(*(None if t is None else t.to(device) for t in self))


def _tensor(a, dtype, device: str) -> torch.Tensor:
    """a as a row-major tensor of dtype, never sharing the caller's memory, copied once at most."""
    arr = np.ascontiguousarray(a, dtype)
    return torch.from_numpy(arr.copy() if np.may_share_memory(arr, a) else arr).to(device)
