"""exp and tanh for compiled loops (ccwnet.routing, ccwnet.hybrids) that vectorise them.

numba calls libm once per element for np.exp and np.tanh, and a call in a loop keeps the whole
loop scalar; these are arithmetic the loops vectorise, in float32 (the dtype training runs in),
within an ulp of libm's (tests/test_ccwnet_model.py). Other dtypes get libm's. Call them from
njit code only.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic, overload

__all__ = ["exp_nonpositive", "tanh"]

@intrinsic
def _float32_from_bits(typingctx, bits):
    """The float32 whose bits are the int32 `bits` (a bitcast, which vector loops keep: a
    table of powers of two cost the exp's loops their vectorisation, measured 1.2x slower)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


def exp_nonpositive(x):  # pragma: no cover - compiled code takes the overload below
    """exp(x) for x <= 0."""
    return np.exp(x)


@overload(exp_nonpositive, inline="always")
def _exp_overload(x):
    """float32: 2^-n p(r) with r = x + n ln 2 in [-ln 2 / 2, ln 2 / 2] and Cephes' expf
    polynomial (arithmetic the loops vectorise; 0.8 ulp at most, exp(0) = 1 exactly); NaN
    stays NaN. Other dtypes: libm's."""
    if x != types.float32:
        return lambda x: np.exp(x)

    def exp32(x):
        x = max(x, np.float32(-87.0))
        n = min(max(np.int32(np.float32(0.5) - x * np.float32(1.44269504)), 0), 127)
        fn = np.float32(n)
        r = x + fn * np.float32(0.693359375) - fn * np.float32(2.12194440e-4)
        p = np.float32(1.9875691500e-4)
        p = p * r + np.float32(1.3981999507e-3)
        p = p * r + np.float32(8.3334519073e-3)
        p = p * r + np.float32(4.1665795894e-2)
        p = p * r + np.float32(1.6666665459e-1)
        p = p * r + np.float32(5.0000001201e-1)
        p = p * r * r + r + np.float32(1.0)
        return p * _float32_from_bits(np.int32((127 - n) << 23))  # 2^-n

    return exp32


def tanh(x):  # pragma: no cover - compiled code takes the overload below
    """tanh(x)."""
    return np.tanh(x)


@overload(tanh, inline="always")
def _tanh_overload(x):
    """float32: (1 - e) / (1 + e) with e = exp(-2|x|), the sign of x; other dtypes: libm's."""
    if x != types.float32:
        return lambda x: np.tanh(x)

    def tanh32(x):
        e = exp_nonpositive(np.float32(-2.0) * abs(x))
        t = (np.float32(1.0) - e) / (np.float32(1.0) + e)
        return t if x >= 0 else -t

    return tanh32
