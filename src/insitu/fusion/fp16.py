"""IEEE half precision inside numba kernels, which have no float16 type on the CPU.

Half-precision arrays are handed to the kernels as their ``uint16`` bit patterns
(``a.view(np.uint16)``): :data:`HALF_TO_FLOAT` decodes them by table look-up and
:func:`float_bits_to_half` encodes float32 bit patterns (``b.view(np.uint32)``) with the
rounding numpy and torch use (to nearest, ties to even), so a kernel writes the same fp16 value
as ``x.astype(np.float16)`` would.
"""

from __future__ import annotations

import numba as nb
import numpy as np

HALF_TO_FLOAT = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
HALF_TO_FLOAT = HALF_TO_FLOAT.astype(np.float32)
"""(65536,) float32 value of every fp16 bit pattern (256 KiB: stays in cache)."""


@nb.njit(inline="always", cache=True)
def float_bits_to_half(f):
    """uint16 fp16 bits of the float32 with bits ``f`` (uint32), rounded to nearest even;
    overflow gives infinity, NaN a quiet NaN (a port of numpy's ``npy_floatbits_to_halfbits``)."""
    f = np.uint32(f)
    sign = np.uint32((f & np.uint32(0x80000000)) >> np.uint32(16))
    f_exp = f & np.uint32(0x7F800000)
    if f_exp >= np.uint32(0x47800000):  # overflow, infinity or NaN
        if f_exp == np.uint32(0x7F800000) and (f & np.uint32(0x007FFFFF)) != 0:
            return np.uint16(sign | np.uint32(0x7E00))
        return np.uint16(sign | np.uint32(0x7C00))
    if f_exp <= np.uint32(0x38000000):  # a subnormal half or zero
        if f_exp < np.uint32(0x33000000):
            return np.uint16(sign)
        e = f_exp >> np.uint32(23)
        sig = np.uint32(0x00800000) + (f & np.uint32(0x007FFFFF))
        sig = sig >> (np.uint32(113) - e)
        if (sig & np.uint32(0x3FFF)) != np.uint32(0x1000) or (f & np.uint32(0x7FF)) != 0:
            sig += np.uint32(0x1000)
        return np.uint16(sign + (sig >> np.uint32(13)))
    h_exp = (f_exp - np.uint32(0x38000000)) >> np.uint32(13)
    sig = f & np.uint32(0x007FFFFF)
    if (sig & np.uint32(0x3FFF)) != np.uint32(0x1000):
        sig += np.uint32(0x1000)
    return np.uint16(sign + h_exp + (sig >> np.uint32(13)))


@nb.njit(cache=True)
def floats_to_half(x, out):
    """``out[i] = x[i]`` rounded to fp16 bits (x float32, out uint16; 1-D): a reference for
    tests of :func:`float_bits_to_half`."""
    bits = x.view(np.uint32)
    for i in range(x.shape[0]):
        out[i] = float_bits_to_half(bits[i])


@nb.njit(parallel=True, cache=True)
def nonzero_rows(bits):
    """(N,) bool: whether row i of fp16 bits (N, D) holds a non-zero value (-0 counts as 0)."""
    out = np.zeros(bits.shape[0], dtype=np.bool_)
    for i in nb.prange(bits.shape[0]):
        for d in range(bits.shape[1]):
            if bits[i, d] & np.uint16(0x7FFF):
                out[i] = True
                break
    return out


@nb.njit(parallel=True, cache=True)
def normalize_rows_(bits, half_to_float):
    """Scale every row of fp16 bits (N, D) to unit length in place (float32 arithmetic, one
    rounding to fp16; zero rows stay zero)."""
    for i in nb.prange(bits.shape[0]):
        row = np.empty(bits.shape[1], dtype=np.float32)
        row_bits = row.view(np.uint32)
        n = np.float32(0.0)
        for d in range(bits.shape[1]):
            row[d] = half_to_float[bits[i, d]]
            n += row[d] * row[d]
        if n <= 0:
            continue
        inv = np.float32(1.0) / np.float32(np.sqrt(n))
        for d in range(bits.shape[1]):
            row[d] *= inv
            bits[i, d] = float_bits_to_half(row_bits[d])
