"""Blob storage: uploads, bitstreams and decode caches, keyed by '/'-separated names."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol

CHUNK = 64 * 1024


class BlobStore(Protocol):
    """What the service needs from a blob store. Blobs are immutable once written."""

    def writer(self, key: str) -> contextlib.AbstractContextManager[BinaryIO]:
        """A file to write `key` into; it appears atomically when the block exits cleanly."""
        ...

    def put_file(self, key: str, src: Path) -> None:
        """Move the local file `src` in as `key` (atomically)."""
        ...

    def exists(self, key: str) -> bool: ...

    def size(self, key: str) -> int: ...

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        """The bytes `[start, start + length)` of `key`, in chunks."""
        ...

    def read_bytes(self, key: str, start: int = 0, length: int | None = None) -> bytes:
        """The bytes `[start, start + length)` of `key` at once (for small ranges)."""
        ...

    def local_path(self, key: str) -> Path:
        """A local filesystem path of `key` (the local job runner hands these to workers)."""
        ...

    def scratch_dir(self) -> Path:
        """A directory for temporary files on the same filesystem as the blobs."""
        ...

    def delete_prefix(self, prefix: str) -> None:
        """Remove every blob whose key starts with `prefix/` (and `prefix` itself)."""
        ...

    def children(self, prefix: str) -> list[str]:
        """Names of the entries directly under `prefix/` (blobs or sub-prefixes)."""
        ...

    def usable(self) -> bool:
        """True when blobs can be written right now."""
        ...


def _safe_key(key: str) -> str:
    parts = key.split("/")
    if not key or any(p in ("", ".", "..") or "\\" in p or "\x00" in p for p in parts):
        raise ValueError(f"invalid blob key {key!r}")
    return key


class LocalBlobStore:
    """Blobs as files under `root`; writes go to `root/.tmp` and are renamed into place."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._tmp = self.root / ".tmp"

    def init(self) -> None:
        """Create the directories and remove temp files left by a crash."""
        self.root.mkdir(parents=True, exist_ok=True)
        if self._tmp.exists():
            shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / _safe_key(key)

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
        os.replace(src, dest)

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

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def scratch_dir(self) -> Path:
        return self._tmp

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
