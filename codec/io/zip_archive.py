"""Opening untrusted zip archives safely: entry count, total size and path checks up front.

The end-of-central-directory record is read *before* `zipfile` parses the directory, so an
archive listing 100 000 entries is rejected without building 100 000 `ZipInfo` objects.
Entries whose path has a `..` component or is absolute are rejected, and the declared
uncompressed sizes (which `zipfile` enforces while decompressing) are capped in total.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from pathlib import Path, PurePosixPath

from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits

_EOCD = struct.Struct("<4s4H2LH")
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
    """Reject absolute entry paths, drive letters and `..` components."""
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
            f"{limits.max_zip_entries}"
        )
    if cd_size > limits.max_zip_entries * 1024 + (1 << 20):
        raise InputError(f"{p}: central directory of {cd_size} bytes is implausibly large")
    try:
        zf = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError) as e:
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
                f"{limits.max_uncompressed_bytes}"
            )
    except BaseException:
        zf.close()
        raise
    return zf


def read_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, archive: Path) -> bytes:
    """Decompress one entry (its size bounded by the declared size); errors name the entry."""
    try:
        return zf.read(info)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, NotImplementedError,
            RuntimeError, ValueError) as e:
        raise InputError(f"{archive}: entry {info.filename!r} is unreadable ({e})") from None
