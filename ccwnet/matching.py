"""Calipered kernel matching, compiled: the donor draws of `ReferenceSet.match`.

For every query, the squared standardised distance D to each row of the target group (mean
over covariates), weights exp(-D / 2 tau^2) on the rows within the caliper (D <= caliper^2; none:
the nearest row alone), and `samples` i.i.d. draws from those weights by inverse CDF on
uniforms drawn beforehand. A query's rows are visited once, its distances and weights computed
where they are used and never kept beyond a scratch row (the torch path this replaced wrote
the (queries x rows) distances, masks and weights out: docs/results.md, "Measured design
choices"). Every sum runs in row order, and the draws come from uniforms drawn beforehand, so
the donors do not depend on the number of threads.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from ccwnet.fastmath import exp_nonpositive

__all__ = ["DISTANCE_ROWS", "match_rows"]

DISTANCE_ROWS = 256
"""Distances kept for the diagnostics' quantiles: of every 8th query, at most this many rows
of the group (evenly strided), those within the caliper."""


@njit(cache=True, fastmath={"nnan", "nsz"})
def _eligible(dist, delta_sq):  # pragma: no cover - compiled
    """Rows within the caliper, and the smallest distance among them (inf: none). A minimum is
    exact in any order, so the flags that let its loop vectorise change no bit (distances are
    never NaN, and never -0)."""
    count, closest = 0, _FAR
    for j in range(len(dist)):
        d = dist[j]
        inside = d <= delta_sq
        count += inside
        closest = min(closest, d if inside else _FAR)
    return count, closest if count else np.inf


_FAR = 1e300


@njit(cache=True, parallel=True, error_model="numpy")
def _match(
    ref_t, queries, uniforms, delta_sq, inv_two_tau_sq, stride, draws, accepts, ess, closest, kept
):  # pragma: no cover - compiled
    p, n = ref_t.shape
    B, S = uniforms.shape
    blocks = (B + 63) // 64
    for blk in prange(blocks):
        dist = np.empty(n)
        cum = np.empty(n)
        for b in range(blk * 64, min(B, (blk + 1) * 64)):
            dist[:] = 0.0
            for k in range(p):
                qk = queries[b, k]
                for j in range(n):
                    diff = qk - ref_t[k, j]
                    dist[j] += diff * diff
            inv_p = 1.0 / p
            for j in range(n):
                dist[j] *= inv_p
            count, d_elig = _eligible(dist, delta_sq)
            accepts[b] = count
            closest[b] = d_elig
            if b % 8 == 0:
                row = b // 8
                for i in range(kept.shape[1]):
                    j = i * stride
                    kept[row, i] = dist[j] if j < n and dist[j] <= delta_sq else np.nan
            if count == 0:  # nearest-neighbour fallback
                nearest = np.argmin(dist)
                for s in range(S):
                    draws[b, s] = nearest
                ess[b] = 1.0
                continue
            for j in range(n):  # elementwise first: the sums below keep their loop scalar
                d = dist[j]
                cum[j] = exp_nonpositive((d_elig - d) * inv_two_tau_sq) if d <= delta_sq else 0.0
            total, squares, last = 0.0, 0.0, 0
            for j in range(n):
                w = cum[j]
                total += w
                squares += w * w
                if w > 0.0:
                    last = j
                cum[j] = total
            ess[b] = total * total / squares
            for s in range(S):
                target = uniforms[b, s] * total
                lo, hi = 0, n  # the first row whose cumulative weight exceeds the target
                while lo < hi:
                    mid = (lo + hi) // 2
                    if cum[mid] > target:
                        hi = mid
                    else:
                        lo = mid + 1
                draws[b, s] = lo if lo < n else last


def match_rows(
    reference: np.ndarray,
    queries: np.ndarray,
    uniforms: np.ndarray,
    caliper: float,
    tau: float,
    threads: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Draws (B, S) as row positions in reference (N, p), for queries (B, p), both standardised
    within the group, one draw per uniform in [0, 1) of uniforms (B, S); with (B,) eligible rows,
    ESS 1 / sum w^2 of the normalised weights, the smallest eligible distance (inf: none) and
    the kept distances (see DISTANCE_ROWS), float64 throughout."""
    n = len(reference)
    stride = max(1, -(-n // DISTANCE_ROWS))
    B, S = uniforms.shape
    draws = np.empty((B, S), np.int64)
    accepts = np.empty(B, np.int64)
    ess, closest = np.empty(B), np.empty(B)
    kept = np.empty(((B + 7) // 8, -(-n // stride)))
    ref_t = np.ascontiguousarray(reference.T, dtype=np.float64)
    q = np.ascontiguousarray(queries, dtype=np.float64)
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        _match(
            ref_t,
            q,
            np.ascontiguousarray(uniforms, dtype=np.float64),
            caliper**2,
            1.0 / (2.0 * tau**2),
            stride,
            draws,
            accepts,
            ess,
            closest,
            kept,
        )
    finally:
        numba.set_num_threads(previous)
    kept = kept.ravel()
    return draws, accepts, ess, closest, kept[~np.isnan(kept)]
