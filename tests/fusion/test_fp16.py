"""fp16 conversions inside numba kernels: bit-exact against numpy's."""

from __future__ import annotations

import numpy as np
import pytest

from insitu.fusion import fp16


@pytest.fixture(scope="module")
def floats() -> np.ndarray:
    """Random float32 bit patterns (every exponent: subnormals, overflow, NaN) and edge cases."""
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**32, 500_000, dtype=np.uint64).astype(np.uint32)
    edges = np.array(
        [0.0, -0.0, 1.0, 65504.0, 65519.99, 65520.0, np.inf, -np.inf, np.nan, 6.1035156e-05,
         6.0e-05, 5.9604645e-08, 2.9802322e-08, 2.9802326e-08, 1e-8, 0.1, 1 / 3, -0.5],
        np.float32,
    )  # fmt: skip
    return np.concatenate([bits.view(np.float32), edges])


def _numpy_half(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return x.astype(np.float16)


def test_to_half_rounds_as_numpy(floats):
    out = np.empty(len(floats), np.uint16)
    fp16.floats_to_half(floats, out)
    ref = _numpy_half(floats).view(np.uint16)
    nan = np.isnan(floats)
    np.testing.assert_array_equal(out[~nan], ref[~nan])
    assert np.isnan(out[nan].view(np.float16)).all()


def test_from_half_decodes_every_pattern():
    h = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    out = np.empty(len(h), np.float32)
    fp16.halves_to_float(h, out)
    np.testing.assert_array_equal(out, h.view(np.float16).astype(np.float32))


def test_portable_conversions_match_numpy_too(floats):
    # The fallback for JITs that cannot link LLVM's half conversions, tested wherever they can.
    bits = np.empty(len(floats), np.uint16)
    back = np.empty(len(floats), np.float32)
    fp16.portable_round_trip(floats, bits, back)
    ref = _numpy_half(floats)
    nan = np.isnan(floats)
    np.testing.assert_array_equal(bits[~nan], ref.view(np.uint16)[~nan])
    np.testing.assert_array_equal(back[~nan], ref.astype(np.float32)[~nan])
    assert np.isnan(back[nan]).all()


def test_rows_are_normalised_in_place():
    x = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]], np.float16)
    fp16.normalize_rows_(x.view(np.uint16))
    want = np.array([[0.6, 0.8, 0], [0, 0, 0], [1, 0, 0]], np.float16)
    np.testing.assert_array_equal(x, want)
    np.testing.assert_array_equal(fp16.nonzero_rows(x.view(np.uint16)), [True, False, True])
