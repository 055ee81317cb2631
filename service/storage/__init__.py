"""Metadata and blob storage behind small interfaces (local SQLite + directory by default)."""

from service.storage.blobs import BlobStore, LocalBlobStore
from service.storage.meta import AnimationRecord, MetadataStore, SQLiteMetadataStore

__all__ = ["AnimationRecord", "BlobStore", "LocalBlobStore", "MetadataStore", "SQLiteMetadataStore"]
