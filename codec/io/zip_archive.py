"""Opening untrusted zip archives safely: entry count, total size and path checks up front,
then members streamed with bounded memory.

The end-of-central-directory record is read *before* `zipfile` parses the directory, so an
archive listing 100 000 entries is rejected without building 100 000 `ZipInfo` objects.
Entries whose path has a `..` component or is absolute are rejected, and the declared
uncompressed sizes are capped in total. Declared sizes are never trusted beyond that:
`stream_entry` inflates a member piece by piece (each decompressor call bounded in output, so
a bzip2 block cannot expand to gigabytes at once) and stops as soon as the *real* bytes pass
the member's declared size, the archive's inflated-byte budget (`Inflation`) or the
compression-ratio limit; every error names the archive, the member and the limit.
"""

from __future__ import annotations

import bz2
import lzma
import struct
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits

_EOCD = struct.Struct("<4s4H2LH")
_LOCAL = struct.Struct("<4s5H3L2H")
_ZLIB_TYPE = type(zlib.decompressobj())
CHUNK_BYTES = 1 << 20
"""Largest piece `stream_entry` yields (and inflates per decompressor call), in bytes."""
RATIO_GRACE_BYTES = 16 * 1024**2
"""A member's compression ratio is only checked once it has inflated past this many bytes."""
_ZIP64_LOCATOR = struct.Struct("<4sLQL")
_ZIP64_EOCD = struct.Struct("<4sQ2H2L4Q")


def _directory_size(path: Path) -> tuple[int, int]:
    """(entry count, central directory bytes) from the end records, without parsing entries."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            tail_len = min(size, _EOCD.size + 65535)
            f.seek(size - tail_len)
            tail = f.read(tail_len)
            at = tail.rfind(b"PK\x05\x06")
            if at < 0 or at + _EOCD.size > len(tail):
                raise InputError(f"{path}: not a zip archive (no end-of-directory record)")
            _, _, _, _, entries, cd_size, cd_off, _ = _EOCD.unpack_from(tail, at)
            if entries == 0xFFFF or cd_size == 0xFFFFFFFF or cd_off == 0xFFFFFFFF:
                loc = at - _ZIP64_LOCATOR.size
                if loc >= 0 and tail[loc : loc + 4] == b"PK\x06\x07":
                    _, _, z64_off, _ = _ZIP64_LOCATOR.unpack_from(tail, loc)
                    if 0 <= z64_off <= size - _ZIP64_EOCD.size:
                        f.seek(z64_off)
                        rec = f.read(_ZIP64_EOCD.size)
                        if rec[:4] == b"PK\x06\x06":
                            fields = _ZIP64_EOCD.unpack(rec)
                            entries, cd_size = fields[7], fields[8]
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    return int(entries), int(cd_size)


def check_entry_name(name: str, archive: Path) -> None:
    """Reject empty and absolute entry paths, drive letters and `..` components."""
    if not name:
        raise InputError(f"{archive}: an entry has an empty name")
    norm = name.replace("\\", "/")
    parts = PurePosixPath(norm).parts
    if norm.startswith("/") or (len(norm) > 1 and norm[1] == ":") or ".." in parts:
        raise InputError(f"{archive}: entry {name!r} has an unsafe path (absolute or '..')")


def open_zip(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> zipfile.ZipFile:
    """Open a zip after checking entry count, entry paths and the declared total size."""
    p = Path(path)
    entries, cd_size = _directory_size(p)
    if entries > limits.max_zip_entries:
        raise InputError(
            f"{p}: archive lists {entries} entries, more than the limit of "
            f"{limits.max_zip_entries} (limit max_zip_entries)"
        )
    if cd_size > limits.max_zip_entries * 1024 + (1 << 20):
        raise InputError(f"{p}: central directory of {cd_size} bytes is implausibly large")
    try:
        zf = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError,
            struct.error, NotImplementedError) as e:  # e.g. 'zip file version 25.5'
        raise InputError(f"{p}: not a readable zip archive ({e})") from None
    try:
        infos = zf.infolist()
        if len(infos) > limits.max_zip_entries:
            raise InputError(
                f"{p}: archive lists {len(infos)} entries, more than the limit of "
                f"{limits.max_zip_entries}"
            )
        total = 0
        for info in infos:
            check_entry_name(info.filename, p)
            total += info.file_size
        if total > limits.max_uncompressed_bytes:
            raise InputError(
                f"{p}: entries declare {total} uncompressed bytes, more than the limit of "
                f"{limits.max_uncompressed_bytes} (limit max_uncompressed_bytes)"
            )
    except BaseException:
        zf.close()
        raise
    return zf


class Inflation:
    """The inflated-byte budget of one archive read (shared by all its members).

    `limit` is `Limits.max_uncompressed_bytes`, charged with the real bytes members inflate to.
    """

    def __init__(self, archive: Path, limits: Limits = DEFAULT_LIMITS) -> None:
        self.archive = archive
        self.limits = limits
        self.used = 0

    def charge(self, nbytes: int, member: str) -> None:
        self.used += nbytes
        if self.used > self.limits.max_uncompressed_bytes:
            raise InputError(
                f"{self.archive}: entry {member!r} inflates the archive past "
                f"{self.limits.max_uncompressed_bytes} bytes (limit max_uncompressed_bytes)"
            )


class _Stored:
    eof = False

    def decompress(self, data: bytes, max_length: int) -> bytes:
        return data

    @property
    def unconsumed_tail(self) -> bytes:
        return b""

    @property
    def needs_input(self) -> bool:
        return True


def _decompressor(info: zipfile.ZipInfo, head: bytes, where: str) -> tuple[object, int]:
    """(decompressor, bytes of `head` it consumed as method-specific header)."""
    method = info.compress_type
    if method == zipfile.ZIP_STORED:
        return _Stored(), 0
    if method == zipfile.ZIP_DEFLATED:
        return zlib.decompressobj(-15), 0
    if method == zipfile.ZIP_BZIP2:
        return bz2.BZ2Decompressor(), 0
    if method == zipfile.ZIP_LZMA:  # 2-byte version, 2-byte properties size, properties
        if len(head) < 4:
            raise InputError(f"{where}: truncated LZMA header")
        psize = struct.unpack("<H", head[2:4])[0]
        if len(head) < 4 + psize:
            raise InputError(f"{where}: truncated LZMA header")
        try:
            filt = lzma._decode_filter_properties(  # type: ignore[attr-defined]
                lzma.FILTER_LZMA1, head[4 : 4 + psize])
            return lzma.LZMADecompressor(lzma.FORMAT_RAW, filters=[filt]), 4 + psize
        except (lzma.LZMAError, ValueError) as e:
            raise InputError(f"{where}: bad LZMA header ({e})") from None
    raise InputError(f"{where}: unsupported compression method {method}")


def _pieces(dec: object, data: bytes, chunk: int) -> Iterator[bytes]:
    """Everything `dec` outputs for input `data`, each call bounded to `chunk` bytes."""
    if isinstance(dec, _Stored):
        for k in range(0, len(data), chunk):
            yield data[k : k + chunk]
        return
    if isinstance(dec, _ZLIB_TYPE):
        z: Any = dec
        while data and not z.eof:
            piece = z.decompress(data, chunk)
            data = z.unconsumed_tail
            yield piece
        return
    d: Any = dec  # bz2 / lzma: unconsumed input is kept inside, `needs_input` tells
    piece = d.decompress(data, chunk)
    yield piece
    while not d.eof and not d.needs_input:
        yield d.decompress(b"", chunk)


def stream_entry(
    archive: Path, info: zipfile.ZipInfo, inflation: Inflation | None = None,
    limits: Limits = DEFAULT_LIMITS, chunk: int = CHUNK_BYTES,
) -> Iterator[bytes]:
    """The inflated bytes of one member, in pieces of at most `chunk` bytes, CRC checked.

    Stops with an InputError naming the member as soon as the real output passes its declared
    size, the archive budget `inflation` or `limits.max_compression_ratio` (checked past
    RATIO_GRACE_BYTES); a truncated, corrupt or encrypted member is an InputError too.
    """
    where = f"{archive}: entry {info.filename!r}"
    if info.flag_bits & 0x1:
        raise InputError(f"{where} is encrypted")
    declared = info.file_size
    try:
        f = open(archive, "rb")  # noqa: SIM115 (closed in finally, across yields)
    except OSError as e:
        raise InputError(f"{archive}: cannot read ({e.strerror or e})") from None
    try:
        f.seek(info.header_offset)
        local = f.read(_LOCAL.size)
        if len(local) < _LOCAL.size or local[:4] != b"PK\x03\x04":
            raise InputError(f"{where}: bad local header at byte offset {info.header_offset}")
        fields = _LOCAL.unpack(local)
        f.seek(fields[9] + fields[10], 1)  # name, extra
        remaining = info.compress_size
        data = f.read(min(remaining, 1 << 16))
        remaining -= len(data)
        dec, skip = _decompressor(info, data, where)
        data = data[skip:]
        consumed = skip
        out_total = 0
        crc = 0
        while True:
            consumed += len(data)
            try:
                for piece in _pieces(dec, data, chunk):
                    if not piece:
                        continue
                    out_total += len(piece)
                    if out_total > declared:
                        raise InputError(f"{where}: inflates to more than the {declared} bytes "
                                         "its header declares (a lying or corrupt entry)")
                    if inflation is not None:
                        inflation.charge(len(piece), info.filename)
                    if (out_total > RATIO_GRACE_BYTES
                            and out_total > limits.max_compression_ratio * consumed):
                        raise InputError(
                            f"{where}: compression ratio above {limits.max_compression_ratio}:1"
                            f" ({out_total} bytes inflated from {consumed}; limit "
                            "max_compression_ratio)")
                    crc = zlib.crc32(piece, crc)
                    yield piece
            except (zlib.error, EOFError, lzma.LZMAError, ValueError) as e:
                raise InputError(f"{where}: corrupt compressed data ({e})") from None
            if remaining <= 0 or getattr(dec, "eof", False):
                break
            data = f.read(min(remaining, 1 << 16))
            if not data:
                raise InputError(f"{where}: truncated (the archive ends inside the entry)")
            remaining -= len(data)
        if out_total != declared:
            raise InputError(f"{where}: inflates to {out_total} bytes, its header declares "
                             f"{declared}")
        if crc != info.CRC:
            raise InputError(f"{where}: CRC mismatch (corrupt entry)")
    except OSError as e:
        raise InputError(f"{where}: unreadable ({e.strerror or e})") from None
    finally:
        f.close()


def read_entry_bytes(archive: Path, info: zipfile.ZipInfo, inflation: Inflation | None = None,
                     limits: Limits = DEFAULT_LIMITS) -> bytes:
    """A whole (small) member via `stream_entry`: same checks, joined."""
    return b"".join(stream_entry(archive, info, inflation, limits))
