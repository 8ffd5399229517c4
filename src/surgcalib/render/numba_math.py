"""A branch-free, vectorisable ``exp(-x)`` for the numba kernels, specialised per float type.

``exp(-x) = 2^-n 2^-r`` with ``y = x log2(e)``, ``n = floor(y)``, ``r = y - n``; ``2^-r =
2^-1/2 exp(-s)`` with ``s = (r - 1/2) ln 2`` in ``[-0.35, 0.35]`` (Taylor, Horner: degree 7 for
float32, 12 for float64: relative error about 1e-8 / 1e-16 before rounding) and ``2^-n`` built from
its exponent bits. Valid for ``0 <= x <= 80`` (callers clamp at ``SIGMA_MAX`` = 40); loops over
pixels that call it vectorise (no libm call, no branch).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic, overload


@intrinsic
def _int_bits_as_float(typingctx, i):  # pragma: no cover - compiled
    """Reinterpret an int32 (int64) as a float32 (float64)."""
    if i == types.int32:
        return types.float32(types.int32), lambda ctx, b, sig, args: b.bitcast(args[0], ir.FloatType())
    if i == types.int64:
        return types.float64(types.int64), lambda ctx, b, sig, args: b.bitcast(args[0], ir.DoubleType())
    return None


_F32 = np.float32
_LOG2E = 1.4426950408889634
_LN2 = 0.6931471805599453
_RSQRT2 = 0.7071067811865476


@numba.njit(inline="always", fastmath=True, cache=True, error_model="numpy")
def _exp_neg_f32(x):  # pragma: no cover - compiled
    y = min(x, _F32(80.0)) * _F32(_LOG2E)
    n = np.int32(y)  # y >= 0: truncation is floor
    s = (y - _F32(n) - _F32(0.5)) * _F32(_LN2)
    # exp(-s), Taylor degree 7
    p = _F32(1.0) - s * _F32(1.0 / 7.0)
    p = _F32(1.0) - s * _F32(1.0 / 6.0) * p
    p = _F32(1.0) - s * _F32(1.0 / 5.0) * p
    p = _F32(1.0) - s * _F32(1.0 / 4.0) * p
    p = _F32(1.0) - s * _F32(1.0 / 3.0) * p
    p = _F32(1.0) - s * _F32(1.0 / 2.0) * p
    p = _F32(1.0) - s * p
    return p * _F32(_RSQRT2) * _int_bits_as_float(np.int32((127 - n) << 23))


@numba.njit(inline="always", fastmath=True, cache=True, error_model="numpy")
def _exp_neg_f64(x):  # pragma: no cover - compiled
    y = min(x, 80.0) * _LOG2E
    n = np.int64(y)
    s = (y - np.float64(n) - 0.5) * _LN2
    p = 1.0 - s * (1.0 / 12.0)
    p = 1.0 - s * (1.0 / 11.0) * p
    p = 1.0 - s * (1.0 / 10.0) * p
    p = 1.0 - s * (1.0 / 9.0) * p
    p = 1.0 - s * (1.0 / 8.0) * p
    p = 1.0 - s * (1.0 / 7.0) * p
    p = 1.0 - s * (1.0 / 6.0) * p
    p = 1.0 - s * (1.0 / 5.0) * p
    p = 1.0 - s * (1.0 / 4.0) * p
    p = 1.0 - s * (1.0 / 3.0) * p
    p = 1.0 - s * (1.0 / 2.0) * p
    p = 1.0 - s * p
    return p * _RSQRT2 * _int_bits_as_float((np.int64(1023) - n) << np.int64(52))


def exp_neg(x):
    """``exp(-x)`` for ``0 <= x <= 80`` in ``x``'s float type (numba only)."""
    raise NotImplementedError("numba only")


@overload(exp_neg, inline="always")
def _exp_neg_impl(x):  # pragma: no cover - compiled
    if x == types.float32:
        return lambda x: _exp_neg_f32(x)
    if x == types.float64:
        return lambda x: _exp_neg_f64(x)
    return None
