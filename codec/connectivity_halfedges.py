"""The set of open (boundary) half-edges both connectivity walks keep (docs/format.md §7.3.3
step 4, §7.6.3): numba kernels over an open-addressing hash table.

The set of open half-edges (a, b) is a hash table of int64 keys a * V + b with linear probing
(-1 = empty, -2 = removed): at most one key is inserted per corner, so a table of >= 2 C
slots is never more than half full and every probe sequence ends.
"""

from __future__ import annotations

import numpy as np

from codec.jit import kernel

_EMPTY = -1
_GONE = -2
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


def open_set(n_corners: int) -> np.ndarray:
    """`(2**m,)` int64 empty hash table with 2**m >= 2 * n_corners (at least 16)."""
    return np.full(max(16, 1 << (2 * n_corners - 1).bit_length()), _EMPTY, dtype=np.int64)


@kernel
def close_or_open(table: np.ndarray, nv: int, a: int, b: int) -> bool:
    """Half-edge (a, b) of a new face: remove the open (b, a) and return True if there is
    one, else add (a, b) to the open set and return False. table: `open_set`."""
    mask = len(table) - 1
    rev = b * nv + a
    h = np.uint64(rev) * _HASH_MUL
    i = np.int64(h ^ (h >> np.uint64(29))) & mask
    while table[i] != _EMPTY:
        if table[i] == rev:
            table[i] = _GONE
            return True
        i = (i + 1) & mask
    key = a * nv + b
    h = np.uint64(key) * _HASH_MUL
    i = np.int64(h ^ (h >> np.uint64(29))) & mask
    while table[i] != _EMPTY and table[i] != key:
        i = (i + 1) & mask
    table[i] = key
    return False


@kernel
def is_open(table: np.ndarray, nv: int, a: int, b: int) -> bool:
    """Whether the half-edge (a, b) is in the open set `table`."""
    mask = len(table) - 1
    key = a * nv + b
    h = np.uint64(key) * _HASH_MUL
    i = np.int64(h ^ (h >> np.uint64(29))) & mask
    while table[i] != _EMPTY:
        if table[i] == key:
            return True
        i = (i + 1) & mask
    return False


@kernel
def add_face(
    table: np.ndarray, oin: np.ndarray, oout: np.ndarray, nv: int, face: np.ndarray
) -> None:
    """Step 4 of docs §7.3.3 for the corners `face` `(k,)`: update the open set `table`
    and the boundary maps oin, oout `(nv,)`."""
    k = len(face)
    for i in range(k):
        a = face[i]
        b = face[i + 1] if i + 1 < k else face[0]
        if close_or_open(table, nv, a, b):
            if oout[b] == a:
                oout[b] = -1
            if oin[a] == b:
                oin[a] = -1
        else:
            oout[a] = b
            oin[b] = a


@kernel
def map_insert(keys: np.ndarray, values: np.ndarray, nv: int, a: int, b: int, value: int) -> bool:
    """Map half-edge (a, b) to `value` in the table keys, values (`open_set`-sized, keys
    -1 = empty); False (and nothing stored) if (a, b) is already there."""
    mask = len(keys) - 1
    key = a * nv + b
    h = np.uint64(key) * _HASH_MUL
    i = np.int64(h ^ (h >> np.uint64(29))) & mask
    while keys[i] != _EMPTY:
        if keys[i] == key:
            return False
        i = (i + 1) & mask
    keys[i] = key
    values[i] = value
    return True


@kernel
def map_get(keys: np.ndarray, values: np.ndarray, nv: int, a: int, b: int) -> int:
    """The value of half-edge (a, b) in the table of `map_insert`, or -1."""
    mask = len(keys) - 1
    key = a * nv + b
    h = np.uint64(key) * _HASH_MUL
    i = np.int64(h ^ (h >> np.uint64(29))) & mask
    while keys[i] != _EMPTY:
        if keys[i] == key:
            return values[i]
        i = (i + 1) & mask
    return -1
