"""Blobs in S3 or an S3-compatible object store (MinIO, Ceph, R2...), through boto3.

`MESHWAVE_BLOB_URL=s3://bucket/prefix`; the endpoint comes from `AWS_ENDPOINT_URL` and the
credentials and region from the standard AWS variables and files, as boto3 reads them.

No partial object is ever visible: a blob is written to a local temporary file first and
uploaded once complete (boto3's managed transfer: one PUT, or a multipart upload that is
completed only after its last part, and aborted on failure). Reads are ranged GETs.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import urlsplit

from service.storage.blobs import safe_key

CHUNK = 1 << 20
_MISSING = frozenset({"NoSuchKey", "404", "NotFound", "NoSuchBucket"})


def _missing(exc: Exception) -> bool:
    response = getattr(exc, "response", None)
    code = str((response or {}).get("Error", {}).get("Code", ""))
    return code in _MISSING


class S3BlobStore:
    """Blobs as objects `<prefix>/<key>` in `bucket`. Thread-safe; a forked process makes its
    own client (boto3 clients must not cross a fork)."""

    def __init__(self, bucket: str, prefix: str = "", tmp_dir: Path | None = None) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.tmp_dir = tmp_dir
        """Where `writer` keeps a blob until it is complete (default: the system's temp)."""
        self._client: Any = None
        self._pid = -1
        self._lock = threading.Lock()

    @classmethod
    def from_url(cls, url: str, tmp_dir: Path | None = None) -> S3BlobStore:
        """The store of `s3://bucket[/prefix]`."""
        parts = urlsplit(url)
        if parts.scheme != "s3" or not parts.netloc:
            raise ValueError(f"not an s3://bucket[/prefix] URL: {url!r}")
        return cls(parts.netloc, parts.path, tmp_dir)

    @property
    def client(self) -> Any:
        """The boto3 S3 client of this process."""
        if self._client is None or self._pid != os.getpid():
            with self._lock:
                if self._client is None or self._pid != os.getpid():
                    import boto3
                    from botocore.config import Config

                    config = Config(
                        max_pool_connections=64,
                        retries={"mode": "standard", "max_attempts": 4},
                        connect_timeout=5,
                        read_timeout=60,
                    )
                    self._client = boto3.session.Session().client("s3", config=config)
                    self._pid = os.getpid()
        return self._client

    def init(self) -> None:
        """Check that the bucket exists and can be reached (raises with the reason)."""
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except Exception as exc:
            raise RuntimeError(f"S3 bucket {self.bucket!r} is not usable: {exc}") from exc

    def _key(self, key: str) -> str:
        safe_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    # -- writes ---------------------------------------------------------------------------

    def _transfer(self) -> Any:
        from boto3.s3.transfer import TransferConfig

        return TransferConfig(multipart_threshold=16 << 20, multipart_chunksize=16 << 20)

    @contextlib.contextmanager
    def writer(self, key: str) -> Iterator[BinaryIO]:
        name = self._key(key)
        with tempfile.TemporaryFile(dir=self.tmp_dir, prefix="s3w-") as fh:
            yield fh  # type: ignore[misc]
            fh.flush()
            fh.seek(0)
            self.client.upload_fileobj(fh, self.bucket, name, Config=self._transfer())

    def put_file(self, key: str, src: Path) -> None:
        self.client.upload_file(str(src), self.bucket, self._key(key), Config=self._transfer())
        os.unlink(src)

    def get_file(self, key: str, dest: Path) -> None:
        dest = Path(dest)
        part = dest.with_name(dest.name + ".part")
        try:
            self.client.download_file(
                self.bucket, self._key(key), str(part), Config=self._transfer()
            )
            os.replace(part, dest)
        except Exception as exc:
            part.unlink(missing_ok=True)
            if _missing(exc):
                raise FileNotFoundError(f"no blob {key!r}") from None
            raise

    # -- reads ----------------------------------------------------------------------------

    def _head(self, key: str) -> dict[str, Any]:
        try:
            head: dict[str, Any] = self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except Exception as exc:
            if _missing(exc):
                raise FileNotFoundError(f"no blob {key!r}") from None
            raise
        return head

    def exists(self, key: str) -> bool:
        try:
            self._head(key)
        except FileNotFoundError:
            return False
        return True

    def size(self, key: str) -> int:
        return int(self._head(key)["ContentLength"])

    def _get(self, key: str, start: int, length: int | None) -> Any:
        if start < 0 or (length is not None and length < 0):
            raise ValueError(f"invalid range {start}+{length} of blob {key!r}")
        rng = f"bytes={start}-" if length is None else f"bytes={start}-{start + length - 1}"
        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key), Range=rng)
        except Exception as exc:
            if _missing(exc):
                raise FileNotFoundError(f"no blob {key!r}") from None
            code = str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))
            if code == "InvalidRange":  # at or past the end: nothing there
                return None
            raise

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        if length == 0:
            if not self.exists(key):
                raise FileNotFoundError(f"no blob {key!r}")
            return iter(())
        obj = self._get(key, start, length)
        if obj is None:
            return iter(())
        body = obj["Body"]

        def chunks() -> Iterator[bytes]:
            try:
                yield from body.iter_chunks(CHUNK)
            finally:
                body.close()

        return chunks()

    def read_bytes(self, key: str, start: int = 0, length: int | None = None) -> bytes:
        if length == 0:
            if not self.exists(key):
                raise FileNotFoundError(f"no blob {key!r}")
            return b""
        obj = self._get(key, start, length)
        if obj is None:
            return b""
        body = obj["Body"]
        try:
            data: bytes = body.read()
        finally:
            body.close()
        return data

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        url: str = self.client.generate_presigned_url(
            "get_object",
            Params={"Bucket": self.bucket, "Key": self._key(key)},
            ExpiresIn=int(expires_s),
        )
        return url

    # -- listing and deletion -------------------------------------------------------------

    def _list(self, prefix: str, delimiter: str | None) -> Iterator[dict[str, Any]]:
        args: dict[str, Any] = {"Bucket": self.bucket, "Prefix": prefix}
        if delimiter:
            args["Delimiter"] = delimiter
        yield from self.client.get_paginator("list_objects_v2").paginate(**args)

    def delete_prefix(self, prefix: str) -> None:
        base = self._key(prefix)
        names = [base] + [
            obj["Key"] for page in self._list(base + "/", None) for obj in page.get("Contents", [])
        ]
        for i in range(0, len(names), 1000):
            batch = [{"Key": n} for n in names[i : i + 1000]]
            self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})

    def children(self, prefix: str) -> list[str]:
        base = self._key(prefix) + "/"
        out: set[str] = set()
        for page in self._list(base, "/"):
            out.update(p["Prefix"][len(base) :].rstrip("/") for p in page.get("CommonPrefixes", []))
            out.update(o["Key"][len(base) :] for o in page.get("Contents", []))
        return sorted(n for n in out if n)

    def usable(self) -> bool:
        try:
            self.client.head_bucket(Bucket=self.bucket)
            return True
        except Exception:
            return False
