"""What a concept does to the frozen expert's action: the truth, from its own counterfactuals,
and three estimates of it from the logged data alone (issue 43).

Every effect is in IE_j's sign convention: the action as it is minus the action with the pair
flipped. For a query row (covariates x, treatment group g) and a pair's bit b:

- truth: the expert's action on the row's observation minus its action on the counterfactual
  observation (pipeline.flying.counterfactuals), both by `Backbone.act`;
- `ie` (matching): the row's logged action minus the mean logged action of donors drawn from
  group g ^ b by the calipered-kernel matching every CCW-Net run uses (ccwnet.references, the
  stage's covariates: the observations), `draws` donors per row;
- `naive`: the mean logged action of group g minus that of group g ^ b (no adjustment);
- `reg` (regression adjustment): the row's logged action minus a least-squares linear fit of
  the action on the covariates within group g ^ b, at the row's covariates.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ccwnet.references import ReferenceSet, treatment_codes

__all__ = ["ESTIMATORS", "Pool", "cosines", "estimates", "matched", "sign_agreement"]

ESTIMATORS = ("ie", "naive", "reg")
"""The estimates of a concept's effect, as the columns' prefixes name them."""


class Pool(NamedTuple):
    """The rows the estimates learn from: the complete training rows."""

    x: np.ndarray
    """(N, p) covariates, float32."""
    treatment: np.ndarray
    """(N, P) booleans."""
    y: np.ndarray
    """(N, A) the expert's logged actions."""


def _matching(
    pool: Pool,
    x: np.ndarray,
    codes: np.ndarray,
    bit: int,
    caliper: float,
    tau: float,
    draws: int,
    seed: int,
) -> np.ndarray:
    """The mean action of each query's matched donors in its flipped group, (n, A)."""
    covariates = torch.from_numpy(np.ascontiguousarray(pool.x, dtype=np.float32))
    treatment = torch.from_numpy(pool.treatment)
    reference = ReferenceSet.build(
        covariates, treatment, torch.zeros(len(pool.x), 1, 1), caliper, tau
    )
    generator = torch.Generator().manual_seed(seed)
    queries = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    out = np.full((len(x), pool.y.shape[1]), np.nan)
    for group in sorted(set((codes ^ bit).tolist())):
        mine = np.flatnonzero((codes ^ bit) == group)
        matches = reference.match(queries[mine], group, draws, generator)
        out[mine] = pool.y[matches.donors.numpy()].mean(axis=1)
    return out


def _group_means(pool: Pool) -> np.ndarray:
    """(groups, A): each treatment group's mean action (NaN for a group without rows)."""
    codes = treatment_codes(torch.from_numpy(pool.treatment)).numpy()
    out = np.full((2 ** pool.treatment.shape[1], pool.y.shape[1]), np.nan)
    for g in np.unique(codes):
        out[g] = pool.y[codes == g].mean(axis=0)
    return out


def _regression(pool: Pool, x: np.ndarray, codes: np.ndarray, bit: int) -> np.ndarray:
    """Each query's action as a linear fit within its flipped group predicts it, (n, A)."""
    pool_codes = treatment_codes(torch.from_numpy(pool.treatment)).numpy()
    out = np.full((len(x), pool.y.shape[1]), np.nan)
    for group in sorted(set((codes ^ bit).tolist())):
        rows = pool_codes == group
        design = np.column_stack([np.ones(rows.sum()), pool.x[rows].astype(np.float64)])
        coef, *_ = np.linalg.lstsq(design, pool.y[rows].astype(np.float64), rcond=None)
        mine = np.flatnonzero((codes ^ bit) == group)
        out[mine] = np.column_stack([np.ones(len(mine)), x[mine].astype(np.float64)]) @ coef
    return out


def matched(
    pool: Pool,
    x: np.ndarray,
    treatment: np.ndarray,
    y: np.ndarray,
    pair: int,
    matching: tuple[float, float, int, int],
) -> np.ndarray:
    """The matching estimate alone (`ie`), (n, A)."""
    codes = treatment_codes(torch.from_numpy(treatment)).numpy()
    return y.astype(np.float64) - _matching(pool, x, codes, 1 << pair, *matching)


def estimates(
    pool: Pool,
    x: np.ndarray,
    treatment: np.ndarray,
    y: np.ndarray,
    pair: int,
    matching: tuple[float, float, int, int],
) -> dict[str, np.ndarray]:
    """ESTIMATORS' effects of flipping `pair` for query rows (covariates x, treatment, logged
    action y), each (n, A); matching = (caliper, tau, draws, seed)."""
    codes = treatment_codes(torch.from_numpy(treatment)).numpy()
    bit = 1 << pair
    means = _group_means(pool)
    y = y.astype(np.float64)
    return {
        "ie": matched(pool, x, treatment, y, pair, matching),
        "naive": means[codes] - means[codes ^ bit],
        "reg": y - _regression(pool, x, codes, bit),
    }


def cosines(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Row-wise cosine of two (n, A) arrays; NaN where either row is (near) zero."""
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    out = (a * b).sum(axis=1) / np.maximum(na * nb, eps)
    return np.where((na > eps) & (nb > eps), out, np.nan)


def sign_agreement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise share of the action channels whose signs agree, (n,)."""
    return (np.sign(a) == np.sign(b)).mean(axis=1)
