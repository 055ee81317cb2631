"""A stream cut inside a chunk: the error counts the payload and the CRC bytes separately."""

from __future__ import annotations

import pytest

from codec.coder import encode
from codec.container import read_chunks, read_stream_info
from codec.errors import FormatError
from tests.conftest import tube


@pytest.fixture(scope="module")
def stream() -> bytes:
    return encode(tube(9, rings=4, segments=6), kg=1.0, levels=2)


@pytest.mark.parametrize("missing", [1, 3, 4, 5, 13])
def test_cut_inside_the_last_chunk(stream: bytes, missing: int) -> None:
    last = read_stream_info(stream).chunks[-1]
    assert last.offset + last.length == len(stream)
    payload = last.length - 12  # 8 header bytes, payload, 4 CRC bytes
    assert payload > missing
    cut = stream[: len(stream) - missing]
    with pytest.raises(FormatError) as info:
        read_chunks(cut)
    remain = last.length - 8 - missing
    assert str(info.value).startswith(
        f"truncated chunk: it claims {payload} payload bytes + 4 CRC bytes, "
        f"only {remain} remain after its 8-byte header (chunk "
    )
    assert str(info.value).endswith(f", byte offset {last.offset})")
    assert info.value.offset == last.offset


def test_cut_inside_a_chunk_header(stream: bytes) -> None:
    last = read_stream_info(stream).chunks[-1]
    with pytest.raises(FormatError, match=rf"truncated chunk header .*byte offset {last.offset}"):
        read_chunks(stream[: last.offset + 5])
