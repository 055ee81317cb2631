"""Exceptions raised by the codec and the file readers."""

from __future__ import annotations


class MeshwaveError(Exception):
    """Base class of every error meshwave raises on bad input."""


class FormatError(MeshwaveError):
    """A `.mwv` bitstream is malformed, truncated, unsupported or corrupted.

    The message names the chunk and the byte offset where the problem was found.
    """

    def __init__(self, message: str, *, chunk: str | None = None, offset: int | None = None):
        where = []
        if chunk is not None:
            where.append(f"chunk {chunk}")
        if offset is not None:
            where.append(f"byte offset {offset}")
        super().__init__(f"{message} ({', '.join(where)})" if where else message)
        self.chunk = chunk
        self.offset = offset


class InputError(MeshwaveError):
    """An input animation file is unreadable or invalid (names the file, frame, line)."""
