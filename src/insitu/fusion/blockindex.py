"""Block addressing: integer block coordinates <-> rows of the volume's block arrays.

Blocks are cubes of ``B^3`` voxels identified by integer block coordinates. The canonical record
is the volume's ``block_coords`` tensor (rows in allocation order); the indexes here are derived
state that can always be rebuilt from it:

- :class:`HashBlockIndex` (CPU): an open-addressing hash table in numpy arrays, probed and grown
  inside numba kernels, so allocation costs tens of nanoseconds per lookup.
- :func:`sorted_lookup` (any torch device): binary search over sorted packed keys, the CUDA path.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import torch

# Block coordinates are packed into one int64 key, 21 bits per axis (about +-1M blocks, i.e.
# +-80 km at 1 cm voxels), so a key is a single integer comparison.
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
EMPTY_KEY = np.int64(-1)


@nb.njit(inline="always", cache=True)
def pack_key(x: int, y: int, z: int) -> np.int64:
    return (
        (np.int64(x + _OFFSET) << np.int64(2 * _BITS))
        | (np.int64(y + _OFFSET) << np.int64(_BITS))
        | np.int64(z + _OFFSET)
    )


def pack_keys_torch(coords: torch.Tensor) -> torch.Tensor:
    """(N, 3) int block coordinates -> (N,) int64 keys (same packing as the numba kernels)."""
    c = coords.to(torch.int64) + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys_torch(keys: torch.Tensor) -> torch.Tensor:
    """(N,) int64 keys -> (N, 3) int32 block coordinates."""
    x = (keys >> (2 * _BITS)) & _MASK
    y = (keys >> _BITS) & _MASK
    z = keys & _MASK
    return (torch.stack([x, y, z], dim=1) - _OFFSET).to(torch.int32)


@nb.njit(inline="always", cache=True)
def _hash(key: np.int64, mask: np.int64) -> np.int64:
    # splitmix64 finaliser: spreads neighbouring block keys over the whole table.
    h = np.uint64(key)
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return np.int64(h & np.uint64(mask))


@nb.njit(cache=True)
def hash_find(table_keys, table_vals, key) -> int:
    """Row of ``key``, or -1 when absent."""
    mask = np.int64(table_keys.shape[0] - 1)
    slot = _hash(key, mask)
    while True:
        k = table_keys[slot]
        if k == key:
            return table_vals[slot]
        if k == -1:
            return -1
        slot = (slot + 1) & mask


@nb.njit(cache=True)
def hash_insert(table_keys, table_vals, key, row) -> None:
    mask = np.int64(table_keys.shape[0] - 1)
    slot = _hash(key, mask)
    while table_keys[slot] != -1:
        slot = (slot + 1) & mask
    table_keys[slot] = key
    table_vals[slot] = row


@nb.njit(cache=True)
def _build(table_keys, table_vals, keys) -> None:
    for i in range(keys.shape[0]):
        hash_insert(table_keys, table_vals, keys[i], i)


@nb.njit(cache=True)
def _lookup_many(table_keys, table_vals, keys, out) -> None:
    for i in range(keys.shape[0]):
        out[i] = hash_find(table_keys, table_vals, keys[i])


class HashBlockIndex:
    """CPU hash index from packed block keys to block rows (load factor kept under 1/2)."""

    def __init__(self, keys: np.ndarray | None = None) -> None:
        keys = np.zeros(0, np.int64) if keys is None else np.ascontiguousarray(keys, np.int64)
        self.size = 0
        self._alloc(max(1024, _next_pow2(4 * len(keys))))
        if len(keys):
            _build(self.table_keys, self.table_vals, keys)
            self.size = len(keys)

    def _alloc(self, capacity: int) -> None:
        self.table_keys = np.full(capacity, EMPTY_KEY, dtype=np.int64)
        self.table_vals = np.full(capacity, -1, dtype=np.int32)

    @property
    def capacity(self) -> int:
        return int(self.table_keys.shape[0])

    def reserve(self, extra: int, all_keys: np.ndarray) -> None:
        """Make room for ``extra`` more keys; ``all_keys`` are the current keys by row."""
        if 2 * (self.size + extra) <= self.capacity:
            return
        self._alloc(_next_pow2(4 * (self.size + extra)))
        _build(self.table_keys, self.table_vals, np.ascontiguousarray(all_keys[: self.size]))

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        out = np.empty(len(keys), dtype=np.int32)
        _lookup_many(self.table_keys, self.table_vals, np.ascontiguousarray(keys, np.int64), out)
        return out


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def sorted_lookup(
    sorted_keys: torch.Tensor, order: torch.Tensor, keys: torch.Tensor
) -> torch.Tensor:
    """Rows of ``keys`` given ``sorted_keys = all_keys[order]``; -1 where absent."""
    if sorted_keys.numel() == 0:
        return torch.full_like(keys, -1, dtype=torch.int64)
    pos = torch.searchsorted(sorted_keys, keys).clamp_(max=sorted_keys.numel() - 1)
    found = sorted_keys[pos] == keys
    return torch.where(found, order[pos], torch.full_like(pos, -1))
