"""Job and animation metadata: one record per animation, its job state included, and the
interface of a metadata store (implemented on SQLite and PostgreSQL by service/storage/sql.py)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

ACTIVE = ("queued", "running")
ASSEMBLE = -1
"""The task index of a split job's assemble step (segment tasks are 0 .. total - 1)."""


@dataclass
class AnimationRecord:
    """One uploaded animation and the state of its encoding job."""

    id: str
    owner: str
    public: bool
    params: dict[str, Any]
    """Encoder parameters (bpvf, kg, scheme, levels, fps)."""
    inputs: list[dict[str, str]]
    """Uploaded files: `{"role": "frame" | "mesh", "key": blob key, "filename": original}`."""
    status: str = "queued"
    progress: float = 0.0
    error: str | None = None
    attempts: int = 0
    worker_pid: int | None = None
    result: dict[str, Any] | None = None
    """When done: `service.jobs.spec.JobResult.to_dict()` (vertices, faces, frames, fps,
    bytes, bpvf, kg, sha256, scheme, levels, level_info, head, segments, segment_frames)."""
    created_at: float = field(default_factory=time.time)
    updated_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    segments_done: int | None = None
    """Segments of the stream encoded so far (None before the job knows its segments)."""
    segments_total: int | None = None
    """Segments of the stream (format v1.1, docs/format.md 10.3)."""
    lease_holder: str | None = None
    """The worker running the job (`service.jobs.queue.worker_identity`), while running."""
    lease_token: str | None = None
    """The job message that worker runs it for (`Claim.token`)."""
    lease_until: float | None = None
    """Unix time the worker's lease on the job lapses unless renewed."""


@dataclass
class TaskRow:
    """One task of a job split into segment tasks (service/jobs/segtasks.py)."""

    idx: int
    """Segment index, or ASSEMBLE."""
    status: str
    """"queued", "running" or "done"."""
    attempts: int = 0
    holder: str | None = None
    token: str | None = None
    lease_until: float | None = None
    bytes: int | None = None
    """Size of the segment's stored chunks (done), bytes."""
    sha256: str | None = None


@dataclass
class SegmentPlanRow:
    """The split of a long job: `total` segment tasks and an assemble task."""

    anim_id: str
    total: int
    hint: dict[str, Any] | None
    """Segment 0's bpvf search end (codec.segments.hint_to_dict), for segments 1.."""
    enqueued: bool
    tasks: dict[int, TaskRow]


class MetadataStore(Protocol):
    """What the service and the job runner need from a metadata store."""

    def init(self) -> None: ...

    def create(self, rec: AnimationRecord) -> None: ...

    def get(self, anim_id: str) -> AnimationRecord | None: ...

    def page(
        self, offset: int, limit: int, owner: str | None = None
    ) -> tuple[list[AnimationRecord], int]:
        """A page in creation order (newest first), and the total count; only `owner`'s
        records when given."""
        ...

    def delete(self, anim_id: str) -> bool: ...

    def count_active(self, owner: str) -> int:
        """Queued + running jobs of `owner`."""
        ...

    def count_queued(self) -> int:
        """Jobs waiting for a worker (every tenant's)."""
        ...

    def start(
        self, anim_id: str, holder: str, token: str, lease_s: float
    ) -> AnimationRecord | None:
        """Start (or take over) the job of `anim_id` for `holder`, delivered by the message
        `token`: queued -> running (attempts + 1, progress and segments reset, leased for
        `lease_s` seconds). A running job is taken over when its lease has lapsed or it runs
        for the same message (a redelivery: the queue found its worker gone). None when the
        job is gone, finished, or running for another message under a live lease (a
        duplicate message)."""
        ...

    def renew(self, anim_id: str, holder: str, token: str, lease_s: float) -> bool:
        """Extend `holder`'s lease by `lease_s` seconds from now; False when the job was
        deleted, is no longer running or was taken over (the holder must stop)."""
        ...

    def set_worker(self, anim_id: str, pid: int | None) -> None: ...

    def set_progress(self, anim_id: str, progress: float) -> None: ...

    def set_segments(self, anim_id: str, done: int, total: int) -> None:
        """Segments encoded so far out of `total` (a running job's)."""
        ...

    def finish(self, anim_id: str, result: dict[str, Any]) -> bool:
        """Running -> done with `result`; False if the job was no longer running."""
        ...

    def fail(self, anim_id: str, error: str) -> bool:
        """Queued/running -> failed with `error`; False if it was not active."""
        ...

    # segment tasks of a split job (service/jobs/segtasks.py; see SQLMetadataStore)

    def split(
        self,
        anim_id: str,
        holder: str,
        token: str,
        total: int,
        hint: dict[str, Any] | None,
        done: dict[int, tuple[int, str]],
    ) -> bool: ...

    def split_enqueued(self, anim_id: str) -> None: ...

    def segment_plan(self, anim_id: str) -> SegmentPlanRow | None: ...

    def start_task(
        self, anim_id: str, idx: int, holder: str, token: str, lease_s: float
    ) -> TaskRow | None: ...

    def renew_task(
        self, anim_id: str, idx: int, holder: str, token: str, lease_s: float
    ) -> bool: ...

    def release_task(self, anim_id: str, idx: int, holder: str, token: str) -> None: ...

    def task_done(
        self, anim_id: str, idx: int, holder: str, token: str, size: int, sha256: str
    ) -> tuple[str, int, int]: ...

    def drop_tasks(self, anim_id: str) -> None: ...

    def usable(self) -> bool: ...


# The stores (SQLite, PostgreSQL: one SQL code path) live in service/storage/sql.py.
from service.storage.sql import SQLiteMetadataStore  # noqa: E402

__all__ = [
    "ACTIVE",
    "ASSEMBLE",
    "AnimationRecord",
    "MetadataStore",
    "SQLiteMetadataStore",
    "SegmentPlanRow",
    "TaskRow",
]
