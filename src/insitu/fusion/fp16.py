"""IEEE half precision inside numba kernels, which have no float16 type on the CPU.

Half-precision arrays are handed to the kernels as their ``uint16`` bit patterns
(``a.view(np.uint16)``); :func:`to_half` and :func:`from_half` convert one value, with the
rounding numpy and torch use (to nearest, ties to even), so a kernel writes the same fp16 value
as ``x.astype(np.float16)`` would. They are LLVM's own conversions (``fptrunc``/``fpext``),
which x86 CPUs with F16C (all since 2012) and ARM run as vector instructions, several values
per cycle; where the JIT cannot link those, a portable bit-level version (a port of numpy's
``npy_floatbits_to_halfbits``) is used instead, at about a tenth of the speed.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic


@intrinsic
def _native_to_half(typingctx, x):
    def codegen(context, builder, signature, args):
        return builder.bitcast(builder.fptrunc(args[0], ir.HalfType()), ir.IntType(16))

    return types.uint16(types.float32), codegen


@intrinsic
def _native_from_half(typingctx, h):
    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], ir.HalfType()), ir.FloatType())

    return types.float32(types.uint16), codegen


@intrinsic
def _bits_of(typingctx, x):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(types.float32), codegen


@intrinsic
def _float_of(typingctx, u):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@nb.njit(inline="always", cache=True)
def _portable_to_half(x):
    f = _bits_of(np.float32(x))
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


@nb.njit(inline="always", cache=True)
def _portable_from_half(h):
    h = np.uint32(h)
    sign = (h & np.uint32(0x8000)) << np.uint32(16)
    e = (h >> np.uint32(10)) & np.uint32(0x1F)
    m = h & np.uint32(0x3FF)
    if e == 0:  # zero or subnormal: m * 2^-24, exact in float32
        v = np.float32(m) * np.float32(5.9604644775390625e-08)
        return _float_of(_bits_of(v) | sign)
    if e == 31:  # infinity or NaN
        return _float_of(sign | np.uint32(0x7F800000) | (m << np.uint32(13)))
    return _float_of(sign | ((e + np.uint32(112)) << np.uint32(23)) | (m << np.uint32(13)))


def _native_links() -> bool:
    """Whether this machine's JIT compiles and links LLVM's half conversions."""

    @nb.njit
    def probe(x, out):
        for i in range(x.shape[0]):
            out[i] = _native_from_half(_native_to_half(x[i]))

    x = np.array([1.0, 1e-6, 1 / 3], np.float32)
    out = np.empty(3, np.float32)
    try:
        probe(x, out)
    except Exception:  # any JIT or linker failure means: use the portable one
        return False
    return bool(np.array_equal(out, x.astype(np.float16).astype(np.float32)))


NATIVE = _native_links()
"""True when :func:`to_half` / :func:`from_half` are the CPU's conversion instructions."""
to_half = _native_to_half if NATIVE else _portable_to_half
"""float32 -> its fp16 bits (uint16), rounded to nearest even; overflow gives infinity."""
from_half = _native_from_half if NATIVE else _portable_from_half
"""fp16 bits (uint16) -> the float32 they encode (exact)."""


@nb.njit(cache=True)
def floats_to_half(x, out):
    """``out[i] = to_half(x[i])`` (x float32, out uint16; 1-D): for tests."""
    for i in range(x.shape[0]):
        out[i] = to_half(x[i])


@nb.njit(cache=True)
def halves_to_float(h, out):
    """``out[i] = from_half(h[i])`` (h uint16, out float32; 1-D): for tests."""
    for i in range(h.shape[0]):
        out[i] = from_half(h[i])


@nb.njit(cache=True)
def portable_round_trip(x, bits, back):
    """The portable conversions, whichever :data:`NATIVE` says (for tests): ``bits[i]`` fp16
    bits of ``x[i]``, ``back[i]`` the float32 of ``bits[i]``."""
    for i in range(x.shape[0]):
        bits[i] = _portable_to_half(x[i])
        back[i] = _portable_from_half(bits[i])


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
def normalize_rows_(bits):
    """Scale every row of fp16 bits (N, D) to unit length in place (float32 arithmetic, one
    rounding to fp16; zero rows stay zero)."""
    for i in nb.prange(bits.shape[0]):
        n = np.float32(0.0)
        for d in range(bits.shape[1]):
            v = from_half(bits[i, d])
            n += v * v
        if n <= 0:
            continue
        inv = np.float32(1.0) / np.float32(np.sqrt(n))
        for d in range(bits.shape[1]):
            bits[i, d] = to_half(from_half(bits[i, d]) * inv)
