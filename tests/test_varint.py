"""codec/varint.py: LEB128 and zig-zag, scalar and array forms agree; bad varints rejected."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from codec.errors import FormatError
from codec.varint import read_uvarint, unzigzag, write_uvarint, zigzag, zigzag_varints


@given(st.lists(st.integers(-(2**62), 2**62), max_size=50))
def test_array_form_matches_the_scalar_form_and_reads_back(values):
    ref = bytearray()
    for v in values:
        write_uvarint(ref, zigzag(v))
    packed = zigzag_varints(np.array(values, dtype=np.int64))
    assert packed == bytes(ref)
    pos, back = 0, []
    for _ in values:
        z, pos = read_uvarint(packed, pos, limit=2**64, max_bytes=10, chunk="test")
        back.append(unzigzag(z))
    assert back == values and pos == len(packed)


def test_read_uvarint_rejects_truncated_long_and_too_large():
    with pytest.raises(FormatError, match="truncated"):
        read_uvarint(b"\x80\x80", 0, limit=2**40, max_bytes=8, chunk="c")
    with pytest.raises(FormatError, match="longer"):
        read_uvarint(b"\x80" * 9 + b"\x01", 0, limit=2**60, max_bytes=8, chunk="c")
    with pytest.raises(FormatError, match="limit"):
        read_uvarint(bytes([0xFF, 0x01]), 0, limit=100, max_bytes=8, chunk="c")
