"""The capsule head's dynamic routing and read-out for rows that need no gradient, compiled.

The per-epoch estimates (alignment targets and validation) run the capsule head on ~10^8
hybrid rows an epoch at the paper profile. In torch each of the routing's ~40 elementwise
passes streams a whole chunk through memory; here the rows are routed a tile of 64 at a time
in a rows-last scratch that stays in cache, every loop running over the tile's lanes
(vectorised), and the estimates' hybrids are built in the tile itself (`route_hybrid_mean`),
never written out, so that a pass holds thousands of queries instead of the ~50 whose
hybrids fit in cache. The arithmetic is the torch path's except where a vectorised form is needed: in
float32, exp and tanh are ccwnet.fastmath's (a libm call per lane kept every loop that held
one scalar), and the squash's scale is taken once per capsule; the two paths agree
to ~1e-7 (tests/test_ccwnet_model.py). `error_model="numpy"` leaves divisions unchecked
(Python's check for a zero divisor keeps every loop scalar). Numba
compiles it once per dtype and caches the machine code beside this file. `ccwnet.Stack` takes
this path on the CPU when grad mode is off; training keeps the torch path, whose autograd it
needs.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from ccwnet.fastmath import exp_nonpositive, tanh

__all__ = ["route_hybrid_mean", "route_rows"]

_LANES = 64
"""Rows per tile: the votes' transpose into the tile (J x K x d x 64, 16 kB in float32) stays in
L1 (the tile sizes tried: docs/results.md, "Measured design choices")."""


@njit(cache=True, error_model="numpy")
def _route_tile(
    u, readout, iters, y, s, v, logits, coupling, acc, top
):  # pragma: no cover - compiled
    """Route a tile's votes u (J, K, d, L) and read out y (A, L) = tanh(P^T v / K)."""
    J, K, d, L = u.shape
    A = readout.shape[2]
    dt = u.dtype.type
    kf, one, eps = dt(K), dt(1.0), dt(1e-8)
    for it in range(iters):
        if it == 0:  # every coupling 1/K: the votes' plain sum over j, over K
            for k in range(K):
                for e in range(d):
                    for lane in range(L):
                        s[k, e, lane] = u[0, k, e, lane]
                    for j in range(1, J):
                        for lane in range(L):
                            s[k, e, lane] += u[j, k, e, lane]
                    for lane in range(L):
                        s[k, e, lane] = s[k, e, lane] / kf
        else:  # coupling: a softmax of the logits over the capsules k, lanes innermost
            for j in range(J):
                for lane in range(L):
                    top[lane] = logits[j, 0, lane]
                for k in range(1, K):
                    for lane in range(L):
                        top[lane] = max(top[lane], logits[j, k, lane])
                for lane in range(L):
                    acc[lane] = dt(0.0)
                for k in range(K):
                    for lane in range(L):
                        ex = exp_nonpositive(logits[j, k, lane] - top[lane])
                        coupling[j, k, lane] = ex
                        acc[lane] += ex
                for k in range(K):
                    for lane in range(L):
                        coupling[j, k, lane] = coupling[j, k, lane] / acc[lane]
            for k in range(K):
                for e in range(d):
                    for lane in range(L):
                        s[k, e, lane] = coupling[0, k, lane] * u[0, k, e, lane]
                    for j in range(1, J):
                        for lane in range(L):
                            s[k, e, lane] += coupling[j, k, lane] * u[j, k, e, lane]
        for k in range(K):  # squash over d, rounded as ccwnet.model.squash
            for lane in range(L):
                acc[lane] = s[k, 0, lane] * s[k, 0, lane]
            for e in range(1, d):
                for lane in range(L):
                    acc[lane] += s[k, e, lane] * s[k, e, lane]
            for lane in range(L):
                q = acc[lane]
                acc[lane] = (q / (one + q)) / np.sqrt(q + eps)
            for e in range(d):
                for lane in range(L):
                    v[k, e, lane] = s[k, e, lane] * acc[lane]
        if it + 1 < iters:  # agreement u_jk . v_k added to the logits
            for j in range(J):
                for k in range(K):
                    for lane in range(L):
                        acc[lane] = u[j, k, 0, lane] * v[k, 0, lane]
                    for e in range(1, d):
                        for lane in range(L):
                            acc[lane] += u[j, k, e, lane] * v[k, e, lane]
                    for lane in range(L):
                        logits[j, k, lane] = (
                            acc[lane] if it == 0 else logits[j, k, lane] + acc[lane]
                        )
    for a in range(A):
        for lane in range(L):
            acc[lane] = dt(0.0)
        for k in range(K):
            for e in range(d):
                w = readout[k, e, a]
                for lane in range(L):
                    acc[lane] += v[k, e, lane] * w
        for lane in range(L):
            y[a, lane] = tanh(acc[lane] / kf)


@njit(cache=True)
def _scratch(like, J, K, d, A, L):  # pragma: no cover - compiled
    """_route_tile's scratch for tiles of L lanes, in like's dtype: the votes u (zeros), s, v,
    logits, coupling, acc, top and the read-out y."""
    dt = like.dtype
    return (
        np.zeros((J, K, d, L), dtype=dt),
        np.empty((K, d, L), dtype=dt),
        np.empty((K, d, L), dtype=dt),
        np.empty((J, K, L), dtype=dt),
        np.empty((J, K, L), dtype=dt),
        np.empty(L, dtype=dt),
        np.empty(L, dtype=dt),
        np.empty((A, L), dtype=dt),
    )


@njit(cache=True, error_model="numpy")
def _route_kernel(votes, readout, iters, out):  # pragma: no cover - compiled
    """votes (M, R, J, K, d), readout (M, K, d, A) -> out (M, R, A), tile by tile."""
    M, R, J, K, d = votes.shape
    A = readout.shape[3]
    L = _LANES
    u, s, v, logits, coupling, acc, top, y = _scratch(votes, J, K, d, A, L)
    for m in range(M):
        for r0 in range(0, R, L):
            n = min(L, R - r0)
            if n < L:
                u[:] = 0.0  # the spare lanes of the last tile route zeros, harmlessly
            for lane in range(n):
                row = votes[m, r0 + lane]
                for j in range(J):
                    for k in range(K):
                        for e in range(d):
                            u[j, k, e, lane] = row[j, k, e]
            _route_tile(u, readout[m], iters, y, s, v, logits, coupling, acc, top)
            for lane in range(n):
                for a in range(A):
                    out[m, r0 + lane, a] = y[a, lane]


def route_rows(votes: torch.Tensor, readout: torch.Tensor, iters: int) -> torch.Tensor:
    """The capsule head's action from its votes: votes (M, R, J, K, d), readout P (M, K, d, A)
    -> (M, R, A); CPU tensors, no gradient."""
    v = votes.detach().contiguous().numpy()
    p = readout.detach().contiguous().numpy()
    out = np.empty((v.shape[0], v.shape[1], p.shape[3]), dtype=v.dtype)
    _route_kernel(v, p, iters, out)
    return torch.from_numpy(out)


@njit(cache=True, error_model="numpy")
def _hybrid_kernel(base, donor, donor_rows, block_pair, readout, iters, out):  # pragma: no cover
    """out (M, B, A): mean over draws s of the routed hybrid (b, s), whose block j is the
    query's own (block_pair[j] = -1) or donor row donor_rows[m, b, s, block_pair[j]]'s.
    Returns the sum of the early reads (below), which nobody needs: it keeps them.

    A tile holds whole queries, each query's S draws on adjacent lanes: the query's own blocks
    are one broadcast store per element, and only the swapped blocks are gathered. The donor
    rows of a tile are read once before they are copied, so that their cache misses overlap
    (the copy alone would wait on them one by one)."""
    M, B, J, K, d = base.shape
    S = donor_rows.shape[2]
    A = readout.shape[3]
    dt = base.dtype
    per_tile = max(1, _LANES // S)  # queries per tile
    L = per_tile * S
    u, s, v, logits, coupling, acc, top, y = _scratch(base, J, K, d, A, L)
    draws = dt.type(S)
    touch = dt.type(0.0)
    for m in range(M):
        for b0 in range(0, B, per_tile):
            n = min(per_tile, B - b0)
            if n < per_tile:
                u[:] = 0.0  # the spare lanes of the last tile route zeros, harmlessly
            for q in range(n):
                for j in range(J):
                    if block_pair[j] >= 0:
                        for draw in range(S):
                            r = donor_rows[m, b0 + q, draw, block_pair[j]]
                            touch += donor[m, r, j, 0, 0] + donor[m, r, j, K - 1, d - 1]
            for q in range(n):
                lane0 = q * S
                for j in range(J):
                    p = block_pair[j]
                    if p < 0:
                        for k in range(K):
                            for e in range(d):
                                x = base[m, b0 + q, j, k, e]
                                for lane in range(lane0, lane0 + S):
                                    u[j, k, e, lane] = x
                    else:
                        for draw in range(S):
                            r = donor_rows[m, b0 + q, draw, p]
                            for k in range(K):
                                for e in range(d):
                                    u[j, k, e, lane0 + draw] = donor[m, r, j, k, e]
            _route_tile(u, readout[m], iters, y, s, v, logits, coupling, acc, top)
            for q in range(n):
                for a in range(A):
                    total = dt.type(0.0)
                    for lane in range(q * S, q * S + S):
                        total += y[a, lane]
                    out[m, b0 + q, a] = total / draws
    return touch


def route_hybrid_mean(
    votes: torch.Tensor,
    donor_votes: torch.Tensor,
    donor_rows: torch.Tensor,
    block_pair: torch.Tensor,
    readout: torch.Tensor,
    iters: int,
) -> torch.Tensor:
    """The capsule head's action averaged over hybrids, built in the tile, never written out:
    votes (M, B, J, K, d) of the queries, donor_votes (M, N, J, K, d) of the reference rows,
    donor_rows (M, B, S, P) the donors of each query's S hybrids, block_pair (J,) which of the P
    donors block j comes from (-1: the query's own) -> (M, B, A); CPU, no gradient."""
    v = votes.detach().contiguous().numpy()
    dv = donor_votes.detach().contiguous().numpy()
    rows = donor_rows.contiguous().numpy()
    pairs = block_pair.contiguous().numpy()
    p = readout.detach().contiguous().numpy()
    out = np.empty((v.shape[0], v.shape[1], p.shape[3]), dtype=v.dtype)
    _hybrid_kernel(v, dv, rows, pairs, p, iters, out)
    return torch.from_numpy(out)
