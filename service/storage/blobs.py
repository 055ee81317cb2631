"""Blob storage: uploads, bitstreams and decode caches, keyed by '/'-separated names
(`service.storage.keys` owns the layout).

The interface streams bytes and never hands out a path into the store, so that the same
callers work on local files (`LocalBlobStore`, the embedded default) and on object storage
(`service.storage.s3.S3BlobStore`). Every write is atomic: a blob is either absent or whole.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol

CHUNK = 64 * 1024

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""No space (or quota) left where the server writes."""
DOWN_ERRNOS = frozenset({errno.EROFS, errno.EIO, errno.EACCES, errno.EPERM})
"""The server's storage refuses writes (read-only, I/O errors, permissions)."""


def storage_failure(exc: BaseException) -> tuple[int, str] | None:
    """(HTTP status, reason) when `exc` (or its explicit `__cause__`) is a storage failure:
    507 for a full disk (ENOSPC, EDQUOT, SQLite's "database or disk is full"); 503 for a
    read-only or failing disk (EROFS, EIO, EACCES, EPERM, a read-only SQLite file) or an
    object store that is unreachable or refusing (any boto3/botocore error). None otherwise.
    The reason never names a path (it may reach clients)."""
    import sqlite3

    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in FULL_ERRNOS:
            return 507, "the server's storage is full"
        if isinstance(cur, OSError) and cur.errno in DOWN_ERRNOS:
            return 503, "the server's storage is " + (
                "read-only" if cur.errno == errno.EROFS else "not writable"
            )
        if isinstance(cur, sqlite3.OperationalError):
            text = str(cur).lower()
            if "disk is full" in text:
                return 507, "the server's storage is full"
            if "readonly" in text or "read-only" in text or "disk i/o error" in text:
                return 503, "the server's metadata file is not writable"
        if type(cur).__module__.startswith(("botocore", "boto3", "s3transfer")):
            return 503, f"the object store is unavailable ({type(cur).__name__})"
        cur = cur.__cause__
    return None


class BlobStore(Protocol):
    """What the service needs from a blob store. Blobs are immutable once written; a missing
    key raises `FileNotFoundError` from `size`, `read`, `read_bytes` and `get_file`."""

    def writer(self, key: str) -> contextlib.AbstractContextManager[BinaryIO]:
        """A file to write `key` into; the blob appears, whole, only when the block exits
        cleanly (nothing is visible on an exception or a crash)."""
        ...

    def put_file(self, key: str, src: Path) -> None:
        """Store the complete local file `src` as `key` (atomically) and consume `src` (it is
        moved or removed: the caller must not use it afterwards)."""
        ...

    def get_file(self, key: str, dest: Path) -> None:
        """Copy blob `key` to the local file `dest` (written whole or not at all)."""
        ...

    def exists(self, key: str) -> bool: ...

    def size(self, key: str) -> int:
        """Length of blob `key`, bytes."""
        ...

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        """The bytes `[start, start + length)` of `key` (to its end when `length` is None),
        in chunks."""
        ...

    def read_bytes(self, key: str, start: int = 0, length: int | None = None) -> bytes:
        """The bytes `[start, start + length)` of `key` at once (for small ranges)."""
        ...

    def delete_prefix(self, prefix: str) -> None:
        """Remove every blob whose key starts with `prefix/` (and `prefix` itself)."""
        ...

    def children(self, prefix: str) -> list[str]:
        """Names of the entries directly under `prefix/` (blobs or sub-prefixes), sorted."""
        ...

    def usable(self) -> bool:
        """True when blobs can be written right now."""
        ...

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        """A URL from which anyone holding it may GET `key` (Range honoured) for `expires_s`
        seconds, without passing through this service; None when the store has none (local
        files)."""
        ...


def safe_key(key: str) -> str:
    """`key` when it is a valid blob key (no empty, `.` or `..` part, no backslash or NUL);
    ValueError otherwise."""
    parts = key.split("/")
    if not key or any(p in ("", ".", "..") or "\\" in p or "\x00" in p for p in parts):
        raise ValueError(f"invalid blob key {key!r}")
    return key


class LocalBlobStore:
    """Blobs as files under `root`; writes go to a temp directory of this process under
    `root/.tmp` (the same filesystem) and are renamed into place. Several processes may share
    `root` (an API server and `meshwave worker`s on one machine): each has its own temp
    directory, and removes only its own and those of processes that died."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._tmp = self.root / ".tmp"

    def init(self) -> None:
        """Create the directories and this process's temp directory (removing those of dead
        processes, and loose temp files of an older layout)."""
        from service.storage.scratch import open_scratch

        self.root.mkdir(parents=True, exist_ok=True)
        shared = self.root / ".tmp"
        if shared.is_dir():
            for entry in shared.iterdir():
                if entry.is_file() and entry.name.startswith(("w-", "probe-")):
                    entry.unlink(missing_ok=True)
        self._tmp = open_scratch(shared)

    def close(self) -> None:
        """Remove this process's temp directory (not part of `BlobStore`)."""
        if self._tmp != self.root / ".tmp":
            shutil.rmtree(self._tmp, ignore_errors=True)

    def _path(self, key: str) -> Path:
        return self.root / safe_key(key)

    @contextlib.contextmanager
    def writer(self, key: str) -> Iterator[BinaryIO]:
        dest = self._path(key)
        fd, tmp = tempfile.mkstemp(dir=self._tmp, prefix="w-")
        try:
            with os.fdopen(fd, "wb") as fh:
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp, dest)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise

    def put_file(self, key: str, src: Path) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(src, dest)  # same filesystem: a rename
        except OSError as exc:
            if exc.errno != errno.EXDEV:
                raise
            with open(src, "rb") as fh, self.writer(key) as out:  # another filesystem
                shutil.copyfileobj(fh, out, 1 << 20)
            os.unlink(src)

    def get_file(self, key: str, dest: Path) -> None:
        src = self._path(key)
        dest = Path(dest)
        part = dest.with_name(dest.name + ".part")
        part.unlink(missing_ok=True)
        try:
            try:
                os.link(src, part)  # blobs are immutable: a hard link is a copy
            except FileNotFoundError:
                raise
            except OSError:
                shutil.copyfile(src, part)
            os.replace(part, dest)
        except BaseException:
            part.unlink(missing_ok=True)
            raise

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def size(self, key: str) -> int:
        return self._path(key).stat().st_size

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        with open(self._path(key), "rb") as fh:
            fh.seek(start)
            remaining = length
            while remaining is None or remaining > 0:
                n = CHUNK if remaining is None else min(CHUNK, remaining)
                data = fh.read(n)
                if not data:
                    return
                if remaining is not None:
                    remaining -= len(data)
                yield data

    def read_bytes(self, key: str, start: int = 0, length: int | None = None) -> bytes:
        with open(self._path(key), "rb", buffering=0) as fh:
            if length is None:
                fh.seek(start)
                return fh.read()
            parts: list[bytes] = []
            got = 0
            while got < length:  # pread returns less only at the end of the file (or > 2 GiB)
                data = os.pread(fh.fileno(), length - got, start + got)
                if not data:
                    break
                parts.append(data)
                got += len(data)
            return parts[0] if len(parts) == 1 else b"".join(parts)

    def delete_prefix(self, prefix: str) -> None:
        path = self._path(prefix)
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()

    def children(self, prefix: str) -> list[str]:
        path = self._path(prefix)
        return sorted(p.name for p in path.iterdir()) if path.is_dir() else []

    def usable(self) -> bool:
        try:
            fd, tmp = tempfile.mkstemp(dir=self._tmp, prefix="probe-")
            os.close(fd)
            os.unlink(tmp)
            return True
        except OSError:
            return False

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        return None
