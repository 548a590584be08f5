"""Donor pools matched once per dataset and shared by every run trained on it.

Matching reads only covariates and treatments, never a model: every head, regime and seed
trained on one dataset can share the same cross-fitting folds and the same donors, and the
held-out estimates can too. `build_donors` makes them once; `Cohort(..., donors=...)` and
`held_out_metrics(..., pool=donors.test)` read them instead of matching again. Donor indices
are positions in the reference set they were matched against (see `Donors`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ccwnet.dataset import Dataset
from ccwnet.references import DonorPool, ReferenceSet, draw_pool

__all__ = ["Donors", "build_donors", "matching_set"]


class Donors(NamedTuple):
    """The folds and donor pools of one dataset (train, validation and test splits)."""

    folds: tuple[torch.Tensor, torch.Tensor]
    """Train-split row indices of fold 0 and fold 1: the rows with every pair labelled, halved
    at random."""
    train: tuple[DonorPool, DonorPool]
    """Fold k's rows (in `folds[k]`'s order) as queries; donors are positions in fold 1 - k."""
    val: DonorPool
    """Every validation row as a query; donors are positions in fold 0."""
    test: DonorPool | None
    """Every test row as a query; donors are positions among the complete training rows (in
    their order: the rows `final_references` is built from). None: not matched."""


def matching_set(
    covariates: torch.Tensor, treatment: torch.Tensor, caliper: float, tau: float
) -> ReferenceSet:
    """A reference set for matching alone (no concept vectors: matching never reads them)."""
    empty = covariates.new_zeros(len(covariates), 0, 0)
    return ReferenceSet.build(covariates, treatment, empty, caliper, tau)


def build_donors(
    train: Dataset,
    val: Dataset,
    test: Dataset | None,
    caliper: float,
    tau: float,
    pool_size: int,
    seed: int,
) -> Donors:
    """Fold the complete training rows in two at random and draw `pool_size` donors per query
    and pair: each fold's rows against the other fold, validation rows against fold 0, test
    rows against every complete training row (in their order)."""
    x, t = train.x, train.treatment
    gen = torch.Generator(device=x.device).manual_seed(seed)
    complete = torch.nonzero(train.complete).flatten()
    order = complete[torch.randperm(len(complete), generator=gen, device=x.device)]
    folds = (order[: len(order) // 2], order[len(order) // 2 :])
    refs = [matching_set(x[r], t[r], caliper, tau) for r in folds]
    pools = tuple(
        draw_pool(refs[1 - k], x[rows], t[rows], pool_size, gen) for k, rows in enumerate(folds)
    )
    val_pool = draw_pool(refs[0], val.x, val.treatment, pool_size, gen)
    test_pool = None
    if test is not None:
        whole = matching_set(x[complete], t[complete], caliper, tau)
        test_pool = draw_pool(whole, test.x, test.treatment, pool_size, gen)
    return Donors(folds, pools, val_pool, test_pool)  # type: ignore[arg-type]
