"""Service settings, read from `MESHWAVE_*` environment variables and validated at start-up."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1", "ip6-localhost"})


def key_id(key: str) -> str:
    """Stable, non-reversible identifier of an API key (what is stored and logged instead)."""
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def is_loopback(host: str) -> bool:
    """True when `host` names only the loopback interface."""
    if host in LOOPBACK_HOSTS:
        return True
    return host.startswith("127.")


class KeyLimits(BaseModel):
    """Limits for one API key (every field optional: unset falls back to the defaults)."""

    max_concurrent_jobs: int | None = Field(default=None, ge=1)
    max_upload_bytes: int | None = Field(default=None, ge=1)
    rate_limit_per_s: float | None = Field(default=None, ge=0)
    """Requests per second (average) for this key; 0 = unlimited (service/ratelimit.py)."""


# URLs may hold passwords
_SECRET_FIELDS = frozenset({"api_keys", "token_secret", "queue_url", "database_url"})


def describe_errors(exc: ValidationError) -> list[str]:
    """One line per invalid setting: `MESHWAVE_<FIELD>=<value>: <reason>` (secrets not shown)."""
    lines = []
    for err in exc.errors():
        loc = [str(part) for part in err.get("loc", ())]
        field = loc[0] if loc else ""
        name = f"MESHWAVE_{field.upper()}" if field else "settings"
        if field and field not in _SECRET_FIELDS and "input" in err:
            value = err["input"]
            name += f"={value}" if isinstance(value, str | int | float | Path) else ""
        reason = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        lines.append(f"{name}: {reason}")
    return lines


def check_data_dir(path: Path) -> None:
    """Create `path` (and its parents) if needed and check that files can be written in it;
    raises ValueError saying why not (used at start-up, before the server binds)."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create the directory {path}: {exc.strerror or exc}") from None
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"cannot write in {path}: {exc.strerror or exc}") from None


def _split_csv(value: Any) -> Any:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class Settings(BaseSettings):
    """Every knob of the service. Environment: `MESHWAVE_<FIELD>` (case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="MESHWAVE_", extra="ignore")

    data_dir: Path = Path("meshwave-data")
    """Root of all state: the SQLite file, blobs and temporary files."""
    database: Path | None = None
    """SQLite file; default `<data_dir>/meshwave.sqlite3`."""
    database_url: str | None = None
    """Metadata database: unset = the SQLite file `database`; `postgresql://user@host/db`
    (a libpq URL) = PostgreSQL, shared by every API replica and worker; `sqlite:///path`."""
    scratch_dir: Path | None = None
    """Local temporary files of this machine's processes (uploads being received, a job's
    input and output, decodes being written); default `<data_dir>/tmp`. See `scratch_path`."""
    blob_url: str | None = None
    """Where blobs live: unset = files under `<data_dir>/blobs`; `s3://bucket[/prefix]` = S3
    or an S3-compatible store (endpoint from `AWS_ENDPOINT_URL`, credentials and region from
    the standard AWS variables and files, as boto3 reads them)."""
    blob_redirect: bool = False
    """Answer bitstream and decoded-file reads with a 307 to a presigned URL of the object
    store (the bytes do not pass through the API; a client's Range goes with the redirect)
    instead of serving them; ignored for local files."""
    blob_presign_s: int = Field(default=300, ge=10, le=7 * 24 * 3600)
    """Lifetime of a presigned URL, seconds."""

    api_keys: Annotated[list[SecretStr], NoDecode] = []
    """Comma-separated keys. Empty: the server runs open and only binds to loopback."""
    key_limits: dict[str, KeyLimits] = {}
    """JSON object: key id (see `key_id`, first 16 hex of sha256 of the key) -> limits."""
    key_max_concurrent_jobs: int = Field(default=4, ge=1)
    """Default number of queued + running jobs one key (or the open server) may have."""
    key_owners: dict[str, str] = {}
    """JSON object: key id -> the tenant (an older key id) it acts as. Key rotation: the new
    key owns, reads and deletes the old key's animations, under its limits (see SECURITY.md)."""
    admin_key_ids: Annotated[list[str], NoDecode] = []
    """Comma-separated key ids (as in `key_limits`) that list, read and delete every tenant's
    animations; every other key sees only its own (and public ones, and read tokens)."""

    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1, le=256)
    """Encoder worker processes."""
    job_timeout_s: float = Field(default=1800.0, gt=0)
    """A job running longer than this is stopped and marked failed."""
    max_attempts: int = Field(default=2, ge=1)
    """A job interrupted by a restart is re-queued until it has been started this many times."""

    queue_url: str | None = None
    """`redis://...` or `amqp://...`: jobs go through this task queue (Dramatiq) to
    `meshwave worker` processes, and API processes do not encode. Unset: the SQLite file's
    job queue, encoded by the server's own worker processes."""
    queue_name: str = Field(default="meshwave", min_length=1, max_length=100,
                            pattern=r"^[A-Za-z0-9_.:-]+$")  # fmt: skip
    """The queue's name on RabbitMQ, its key prefix on Redis (deployments sharing a broker
    use different names)."""
    queue_lease_s: float = Field(default=30.0, ge=1.0, le=3600.0)
    """A worker silent for this long is taken for dead (stopped, or stalled) and its jobs are
    delivered again; workers renew their leases every quarter of it (at most every 5 s)."""

    @field_validator("queue_url")
    @classmethod
    def _queue_scheme(cls, value: str | None) -> str | None:
        if value is None or not value.strip():
            return None
        scheme = value.split("://", 1)[0].lower() if "://" in value else ""
        if scheme not in ("redis", "rediss", "unix", "amqp", "amqps"):
            raise ValueError("expected a redis://, rediss://, unix://, amqp:// or amqps:// URL")
        return value

    max_upload_bytes: int = Field(default=1 << 30, ge=1024)
    """Cap on one upload request body; passing it answers 413 at once."""
    max_unpacked_bytes: int = Field(default=4 << 30, ge=1024)
    """Cap on the total uncompressed size of an uploaded archive."""
    max_upload_files: int = Field(default=10_000, ge=1)
    min_free_bytes: int = Field(default=64 << 20, ge=0)
    """Free space kept on the scratch filesystem: an upload whose declared length would leave
    less (or during which the free space falls below it) is refused with 507, so that the
    metadata file and running jobs keep room. 0: only a full disk refuses."""
    shutdown_grace_s: float = Field(default=25.0, ge=0, le=3600)
    """On SIGTERM (`meshwave serve` and `meshwave worker`): no new connections or jobs are
    taken, requests in flight and running jobs get this long to finish; jobs still running
    then are stopped and given back to the queue (another worker starts them at once)."""
    worker_memory_bytes: int | None = Field(default=None, ge=256 << 20)
    """Memory one job may need (estimated from the input's real counts before the encode; a
    job over it fails at once with the reason). Default: 80 % of the machine's memory (or its
    cgroup limit) less 512 MiB, divided by `workers`."""
    worker_memory_limit_bytes: int | None = Field(default=None, ge=256 << 20)
    """Hard cap on one worker's resident memory (killed beyond, the job failed; its address
    space is capped near it too). Default: `worker_memory_bytes`."""

    token_secret: SecretStr | None = None
    """HMAC secret for read tokens; default: random, kept in `<data_dir>/token_secret`."""
    token_ttl_s: int = Field(default=7 * 24 * 3600, ge=1)

    stream_cache_bytes: int = Field(default=64 << 20, ge=0)
    """Memory for the bytes of recently streamed levels (LRU; 0 = read each from the blob)."""

    cors_origins: Annotated[list[str], NoDecode] = []
    """Comma-separated origins allowed to read from browsers (`*` for any)."""

    # hostile clients: request rate (service/ratelimit.py), connection limits (service/server.py)
    rate_limit_per_s: float = Field(default=100.0, ge=0)
    """Requests per second one API key (without a key: one client address) may make on
    average; beyond it 429 with Retry-After; 0 = unlimited. /healthz and /readyz are exempt."""
    rate_limit_burst: int = Field(default=1000, ge=1)
    """Requests a caller may make at once before `rate_limit_per_s` applies."""
    header_timeout_s: float = Field(default=10.0, gt=0)
    """A request line and its headers must arrive within this, else 408 and the connection
    closed (also the longest a new connection may stay silent)."""
    body_timeout_s: float = Field(default=30.0, gt=0)
    """Longest silence while a request body is received, else 408 and the connection closed."""
    keep_alive_s: float = Field(default=5.0, gt=0)
    """An idle keep-alive connection is closed after this."""
    max_header_bytes: int = Field(default=32 << 10, ge=1024)
    """Largest request line plus headers, else 431 and the connection closed."""
    max_connections: int = Field(default=1000, ge=8)
    """Open connections beyond this close the longest-idle ones (no request in progress)."""

    log_level: str = "info"

    @field_validator("api_keys", "cors_origins", "admin_key_ids", mode="before")
    @classmethod
    def _csv(cls, value: Any) -> Any:
        return _split_csv(value)

    @field_validator("blob_url")
    @classmethod
    def _blob_url(cls, value: str | None) -> str | None:
        if value is None or value.strip() == "":
            return None
        from urllib.parse import urlsplit

        url = urlsplit(value.strip())
        if url.scheme == "s3":
            if not url.netloc:
                raise ValueError("an s3:// blob URL needs a bucket: s3://bucket[/prefix]")
            return value.strip()
        if url.scheme == "file":
            return value.strip()
        raise ValueError("blob_url must be s3://bucket[/prefix] or file:///path")

    @field_validator("database_url")
    @classmethod
    def _database_url(cls, value: str | None) -> str | None:
        if value is None or value.strip() == "":
            return None
        value = value.strip()
        if not value.startswith(("postgresql://", "postgres://", "sqlite:///")):
            raise ValueError("database_url must be postgresql://... or sqlite:///path")
        return value

    @field_validator("api_keys")
    @classmethod
    def _keys_long_enough(cls, value: list[SecretStr]) -> list[SecretStr]:
        for key in value:
            if len(key.get_secret_value()) < 8:
                raise ValueError("every API key must be at least 8 characters long")
        return value

    @model_validator(mode="after")
    def _limits_name_known_keys(self) -> Settings:
        known = set(self.key_ids)
        unknown = sorted(set(self.key_owners) - known)
        if unknown:
            raise ValueError(f"key_owners names unknown key ids: {', '.join(unknown)}")
        known |= set(self.key_owners.values())  # a rotated key's tenant keeps its limits
        unknown = sorted(set(self.key_limits) - known)
        if unknown:
            raise ValueError(f"key_limits names unknown key ids: {', '.join(unknown)}")
        unknown = sorted(set(self.admin_key_ids) - known)
        if unknown:
            raise ValueError(f"admin_key_ids names unknown key ids: {', '.join(unknown)}")
        return self

    @property
    def key_ids(self) -> list[str]:
        return [key_id(k.get_secret_value()) for k in self.api_keys]

    @property
    def open_mode(self) -> bool:
        """No API key configured: no authentication, loopback only."""
        return not self.api_keys

    @property
    def database_path(self) -> Path:
        return self.database if self.database is not None else self.data_dir / "meshwave.sqlite3"

    @property
    def scratch_path(self) -> Path:
        """The root of scratch space (`scratch_dir`, default `<data_dir>/tmp`)."""
        return self.scratch_dir if self.scratch_dir is not None else self.data_dir / "tmp"

    def limits_for(self, owner: str) -> tuple[int, int]:
        """(max concurrent jobs, max upload bytes) for a key id (or "anonymous")."""
        lim = self.key_limits.get(owner, KeyLimits())
        jobs = lim.max_concurrent_jobs or self.key_max_concurrent_jobs
        size = min(lim.max_upload_bytes or self.max_upload_bytes, self.max_upload_bytes)
        return jobs, size
