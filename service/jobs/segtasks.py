"""A long job as segment tasks: what runs in the worker processes, and the task names.

With a task queue (`MESHWAVE_QUEUE_URL`), a job whose stream has more than one segment
(format 1.1+, docs/format.md 10.3) is split, so that every `meshwave worker` can take a part
of it (the supervisor's side is in service/jobs/runner.py):

1. The job message (`<id>`): `plan_job` reads the upload's counts and writes the stream head
   (codec.segments.SegmentPlan); with a bpvf target it encodes segment 0 too (the others
   start their rate search from where its search ended: the hint). The supervisor stores
   the head (and segment 0) under service.storage.keys, records the split in the metadata
   store (`split`: one task row per segment and one for the assemble) and enqueues one
   message per remaining segment (`<id>/segment/<s>`); then the job message is done.
2. Each segment message: `segment_job` encodes that segment's frame range (read by range
   from the upload); the supervisor stores its chunks (`keys.segment_key`) and marks the
   task done (`task_done`: once, however often it is delivered). The one that makes the
   count complete enqueues the assemble message (`<id>/assemble`).
3. The assemble message: `assemble_job` joins head + segments in order (each checked
   against the hash its task recorded), verifies the stream by decoding it against the
   upload and returns its facts; the supervisor stores the stream and finishes the record.

A one-segment job runs as one job, as before (`plan_job` encodes it whole). Without a queue
URL (the embedded default) jobs are not split: their segments encode in child processes of
the one worker (codec.segments `jobs`).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from service.jobs.spec import EncodeParams, JobResult, WorkerSpec

Kind = Literal["job", "segment", "assemble"]


@dataclass(frozen=True)
class TaskId:
    """What a queue message names: a job, one of its segments, or its assemble step."""

    anim_id: str
    kind: Kind = "job"
    index: int = -1
    """The segment (kind "segment"), else -1 (service.storage.meta.ASSEMBLE)."""

    def __str__(self) -> str:
        if self.kind == "job":
            return self.anim_id
        if self.kind == "segment":
            return f"{self.anim_id}/segment/{self.index}"
        return f"{self.anim_id}/assemble"


def segment_task(anim_id: str, index: int) -> str:
    """The message name of segment `index` of `anim_id`'s split job."""
    return str(TaskId(anim_id, "segment", index))


def assemble_task(anim_id: str) -> str:
    """The message name of the assemble step of `anim_id`'s split job."""
    return str(TaskId(anim_id, "assemble"))


def parse_task(name: str) -> TaskId:
    """The `TaskId` a message names (ValueError for a name of none of the three forms;
    animation ids never hold a `/`)."""
    parts = name.split("/")
    if len(parts) == 1 and parts[0]:
        return TaskId(parts[0])
    if len(parts) == 3 and parts[0] and parts[1] == "segment" and parts[2].isdigit():
        return TaskId(parts[0], "segment", int(parts[2]))
    if len(parts) == 2 and parts[0] and parts[1] == "assemble":
        return TaskId(parts[0], "assemble")
    raise ValueError(f"not a meshwave task name: {name!r}")


@dataclass(frozen=True)
class Split:
    """What `plan_job` reports for a job of several segments."""

    total: int
    """Segments of the stream."""
    head: Path
    """The stream head, written in scratch space."""
    hint: dict[str, Any] | None = None
    """Segment 0's bpvf search end (codec.segments.hint_to_dict) when it was encoded here."""
    done: dict[int, Path] = field(default_factory=dict)
    """Segments encoded here (bpvf: segment 0), their chunks in scratch space."""


@dataclass(frozen=True)
class SegmentOut:
    """What `segment_job` reports: the segment's chunks, in scratch space."""

    index: int
    path: Path
    bytes: int
    sha256: str


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _plan(src: Any, params: EncodeParams) -> Any:
    """The codec's plan of the job's stream: the options `encode_job` gives `encode_to`."""
    from codec.segments import SegmentPlan

    return SegmentPlan(
        src,
        bpvf=params.bpvf,
        kg=params.kg,
        scheme=params.scheme,
        levels=params.levels,
        segment_frames=params.segment_frames,
        layers=True,
    )


def plan_job(spec: WorkerSpec, send: Any) -> JobResult | Split:
    """A job's first step when jobs may be split: a one-segment job is encoded whole here
    (`encode_job`, its `JobResult`); a longer one gives a `Split` (the head written next to
    `spec.out`, and with a bpvf target segment 0 encoded)."""
    from codec.segments import hint_to_dict
    from service.jobs.worker import _check_budget, _open_source, encode_job

    if spec.memory_budget:
        _check_budget(spec, spec.memory_budget)
    with _open_source(spec) as src:
        plan = _plan(src, spec.params)
        if plan.count > 1:
            send(("segments", 0, plan.count))
            head = spec.out.parent / "head.bin"
            _write(head, plan.head)
            done: dict[int, Path] = {}
            hint = None
            if spec.params.bpvf is not None:  # the others start from where its search ends
                body, ended = plan.encode(0)
                done[0] = spec.out.parent / "segment-0.bin"
                _write(done[0], body)
                hint = hint_to_dict(ended)
            return Split(plan.count, head, hint, done)
    return encode_job(replace(spec, memory_budget=None), send)  # (its budget checked above)


def segment_job(spec: WorkerSpec, send: Any, *, index: int, hint: dict[str, Any] | None
                ) -> SegmentOut:  # fmt: skip
    """Encode segment `index` of the job's stream (its frames read by range from the upload;
    `hint`: segment 0's bpvf search end) into `spec.out`."""
    from codec.segments import hint_from_dict
    from service.jobs.worker import _open_source

    with _open_source(spec) as src:
        plan = _plan(src, spec.params)
        if not 0 <= index < plan.count:
            raise RuntimeError(f"segment {index} of a stream of {plan.count} segments")
        first, stop = plan.frames(index)
        send(("segments", index, plan.count))
        try:
            body, _ = plan.encode(index, hint_from_dict(hint))
        except ValueError as exc:
            if str(exc).startswith("segment "):
                raise
            raise ValueError(f"segment {index} (frames {first}:{stop}): {exc}") from None
    _write(spec.out, body)
    return SegmentOut(index, spec.out, len(body), hashlib.sha256(body).hexdigest())


def assemble_job(spec: WorkerSpec, send: Any, *, head: Path, parts: list[tuple[Path, str]]
                 ) -> JobResult:  # fmt: skip
    """Join `head` and the segments' chunks (`parts`: (file, expected sha256) in segment
    order) into `spec.out`, then verify the stream against the upload (`verify_stream`)."""
    from codec.segments import assemble
    from service.jobs.worker import verify_stream

    def bodies() -> Any:
        for s, (path, sha) in enumerate(parts):
            data = path.read_bytes()
            if hashlib.sha256(data).hexdigest() != sha:
                raise RuntimeError(f"segment {s}'s stored chunks do not match their hash")
            yield data

    with open(spec.out, "wb") as fh:
        assemble(head.read_bytes(), bodies(), fh)
        fh.flush()
        os.fsync(fh.fileno())
    send(("progress", 0.9))
    return verify_stream(spec, spec.out.read_bytes(), send)
