"""The CBM and attention heads' action averaged over hybrids, compiled (the capsule head's
hybrids are written out and routed by ccwnet.routing, whose arithmetic is their cost).

A hybrid is a query's block features with some blocks taken from donor rows; the estimates
average the action over S of them per query and swap (~10^8 an epoch at the paper profile). In
torch each hybrid is written out (a gather of tiny rows, ~30 B each, then the head's mixing
over a tensor S times the queries'); here each is read from the query's and its donors'
features where it is combined, and never written; a query's draws are combined side by side,
so that their donors' reads overlap and the loops over them vectorise. The arithmetic is the torch path's, with
ccwnet.fastmath's exp and tanh in float32 and the CBM sum in another order (they agree to
~1e-7, tests/test_ccwnet_model.py). `ccwnet.Stack.hybrid_mean` takes this path on the CPU when
grad mode is off.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from ccwnet.fastmath import exp_nonpositive, tanh

__all__ = ["mean_over_hybrids"]


@njit(cache=True, error_model="numpy")
def _cbm(base, donor, donor_rows, block_pair, bias, out):  # pragma: no cover - compiled
    """tanh(sum_j f_j + b) averaged over draws; f_j the query's own or its donor's. A query's
    draws sit side by side in the scratch: the gathers of its donors overlap, and tanh runs
    vectorised over them."""
    M, B, J, A = base.shape
    S = donor_rows.shape[2]
    dt = base.dtype.type
    pre = np.empty((A, S), dtype=base.dtype)
    for m in range(M):
        for b in range(B):
            for a in range(A):
                own = bias[m, a]
                for j in range(J):
                    if block_pair[j] < 0:
                        own += base[m, b, j, a]
                for s in range(S):
                    pre[a, s] = own
            for j in range(J):
                p = block_pair[j]
                if p >= 0:
                    for s in range(S):
                        r = donor_rows[m, b, s, p]
                        for a in range(A):
                            pre[a, s] += donor[m, r, j, a]
            for a in range(A):
                for s in range(S):  # elementwise first: a sum in the same loop kept it scalar
                    pre[a, s] = tanh(pre[a, s])
                total = dt(0.0)
                for s in range(S):
                    total += pre[a, s]
                out[m, b, a] = total / dt(S)


@njit(cache=True, error_model="numpy")
def _attention(base, donor, donor_rows, block_pair, bias, out):  # pragma: no cover - compiled
    """tanh(sum_j alpha_j v_j + b), alpha a softmax over j of the scores, averaged over draws;
    block features (score_a, ..., value_a, ...). A query's draws side by side, as in _cbm."""
    M, B, J, F = base.shape
    A = F // 2
    S = donor_rows.shape[2]
    dt = base.dtype.type
    x = np.empty((J, F, S), dtype=base.dtype)
    weight = np.empty((J, S), dtype=base.dtype)
    top = np.empty(S, dtype=base.dtype)
    total = np.empty(S, dtype=base.dtype)
    context = np.empty(S, dtype=base.dtype)
    for m in range(M):
        for b in range(B):
            for j in range(J):
                p = block_pair[j]
                if p < 0:
                    for f in range(F):
                        value = base[m, b, j, f]
                        for s in range(S):
                            x[j, f, s] = value
                else:
                    for s in range(S):
                        r = donor_rows[m, b, s, p]
                        for f in range(F):
                            x[j, f, s] = donor[m, r, j, f]
            for a in range(A):
                for s in range(S):
                    top[s] = x[0, a, s]
                for j in range(1, J):
                    for s in range(S):
                        top[s] = max(top[s], x[j, a, s])
                for s in range(S):
                    total[s] = dt(0.0)
                    context[s] = dt(0.0)
                for j in range(J):
                    for s in range(S):
                        weight[j, s] = exp_nonpositive(x[j, a, s] - top[s])
                        total[s] += weight[j, s]
                for j in range(J):
                    for s in range(S):
                        context[s] += weight[j, s] / total[s] * x[j, A + a, s]
                for s in range(S):
                    context[s] = tanh(context[s] + bias[m, a])
                mean = dt(0.0)
                for s in range(S):
                    mean += context[s]
                out[m, b, a] = mean / dt(S)


_KERNELS = {"cbm": _cbm, "attention": _attention}


def mean_over_hybrids(
    head: str,
    features: torch.Tensor,
    donor_features: torch.Tensor,
    donor_rows: torch.Tensor,
    block_pair: torch.Tensor,
    bias: torch.Tensor,
) -> torch.Tensor:
    """The CBM or attention head's action averaged over hybrids: features (M, B, J, F) of the
    queries, donor_features (M, N, J, F), donor_rows (M, B, S, P) the donors of each query's S
    hybrids, block_pair (J,) which of the P donors block j comes from (-1: the query's own),
    bias b (M, A) -> (M, B, A); CPU, no gradient."""
    f = features.detach().contiguous().numpy()
    donor = donor_features.detach().contiguous().numpy()
    b = bias.detach().contiguous().numpy()
    out = np.empty((f.shape[0], f.shape[1], b.shape[1]), dtype=f.dtype)
    _KERNELS[head](
        f, donor, donor_rows.contiguous().numpy(), block_pair.contiguous().numpy(), b, out
    )
    return torch.from_numpy(out)
