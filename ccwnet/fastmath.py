"""exp and tanh for compiled loops (ccwnet.routing, ccwnet.hybrids, ccwnet.matching) that
vectorise them.

numba calls libm once per element for np.exp and np.tanh, and a call in a loop keeps the whole
loop scalar; these are arithmetic the loops vectorise, within an ulp or two of libm's
(tests/test_ccwnet_model.py): exp in float32 (the dtype training runs in) and float64 (the
matching's weights), tanh in float32. Being plain arithmetic, they give the same bits on any
x86-64 CPU, which libm's need not. Other dtypes get libm's. Call them from njit code only.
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
    table of powers of two would cost the exp's loops their vectorisation)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@intrinsic
def _float64_from_bits(typingctx, bits):
    """The float64 whose bits are the int64 `bits` (a bitcast, as above)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


def exp_nonpositive(x):  # pragma: no cover - compiled code takes the overload below
    """exp(x) for x <= 0."""
    return np.exp(x)


@overload(exp_nonpositive, inline="always")
def _exp_overload(x):
    """float32: 2^-n p(r) with r = x + n ln 2 in [-ln 2 / 2, ln 2 / 2] and Cephes' expf
    polynomial (arithmetic the loops vectorise; 0.8 ulp at most, exp(0) = 1 exactly); NaN
    stays NaN. float64: the same reduction with Cephes' exp rational function (down to
    x = -708, below which it returns exp(-708)). Other dtypes: libm's."""
    if x == types.float64:
        return _exp64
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


def _exp64(x):
    x = max(x, -708.0)
    # int32 throughout, not int64: AVX2 converts packed float64 to and from int32 only, and
    # the loop stays vector.
    n = min(max(np.int32(0.5 - x * 1.4426950408889634), np.int32(0)), np.int32(1022))
    fn = np.float64(n)
    r = x + fn * 6.93145751953125e-1 + fn * 1.42860682030941723212e-6
    rr = r * r
    px = r * (
        (1.26177193074810590878e-4 * rr + 3.02994407707441961300e-2) * rr
        + 9.99999999999999999910e-1
    )
    qx = (
        (3.00198505138664455042e-6 * rr + 2.52448340349684104192e-3) * rr
        + 2.27265548208155028766e-1
    ) * rr
    e = 1.0 + 2.0 * px / (qx + 2.0 - px)
    return e * _float64_from_bits(np.int64(np.int32(1023) - n) << 52)  # 2^-n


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
