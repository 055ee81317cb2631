"""Metadata and blob storage behind small interfaces (local SQLite + directory by default)."""

from pathlib import Path

from service.storage.blobs import BlobStore, LocalBlobStore
from service.storage.meta import AnimationRecord, MetadataStore
from service.storage.sql import SQLiteMetadataStore


def open_blob_store(url: str | None, default_root: Path, scratch: Path | None = None) -> BlobStore:
    """The blob store named by `url` (`Settings.blob_url`), ready to use: local files under
    `default_root` when None, under the path of a `file://` URL, or S3 for `s3://bucket/prefix`
    (its writers keep a blob in `scratch` until it is complete)."""
    if url is not None and url.startswith("s3://"):
        from service.storage.s3 import S3BlobStore

        s3 = S3BlobStore.from_url(url, scratch)
        s3.init()
        return s3
    root = default_root
    if url is not None and url.startswith("file://"):
        from urllib.parse import unquote, urlsplit

        root = Path(unquote(urlsplit(url).path))
    local = LocalBlobStore(root)
    local.init()
    return local


__all__ = [
    "AnimationRecord",
    "BlobStore",
    "LocalBlobStore",
    "MetadataStore",
    "SQLiteMetadataStore",
    "open_blob_store",
]
