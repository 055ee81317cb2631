"""Typed job parameters and results: what a job message carries, what an encoder process is
given, and what it reports back (stored as the record's `result`, `JobResult.to_dict()`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal


@dataclass(frozen=True)
class EncodeParams:
    """Encoder parameters of one job (the upload's validated form fields, `public` aside)."""

    bpvf: float | None = None
    """Target bits per vertex per frame (None: the `kg` target, or the codec's default)."""
    kg: float | None = None
    """Target KG error, percent."""
    scheme: str = "4,2"
    levels: int = 4
    fps: float | None = None
    """Frame rate overriding the file's, frames per second."""
    segment_frames: int | None = None
    """Nominal segment length, frames (None: the codec's default)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EncodeParams:
        """From a record's `params` (unknown keys are refused: a typo is not a default)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown encoder parameter(s): {', '.join(unknown)}")
        return cls(**{k: v for k, v in data.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        """The parameters that are set (what the record stores)."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class JobInput:
    """One uploaded file of a job, in blob storage."""

    role: Literal["frame", "mesh"]
    key: str
    """Its blob key (service.storage.keys: under the animation's upload prefix)."""
    filename: str
    """The name it was uploaded with (the OBJ reader orders frames by it)."""

    @classmethod
    def from_dict(cls, data: dict[str, str]) -> JobInput:
        role = data["role"]
        if role not in ("frame", "mesh"):
            raise ValueError(f"unknown input role {role!r}")
        return cls(role=role, key=data["key"], filename=data["filename"])  # type: ignore[arg-type]


@dataclass(frozen=True)
class WorkerSpec:
    """What one encoder process is given: local files in scratch space, never blob keys."""

    frames: list[Path]
    """Frame files (OBJ frames in order, or one file holding every frame)."""
    mesh: Path | None
    """Connectivity of a point cache (`.pc2`/`.mdd`), else None."""
    params: EncodeParams
    out: Path
    """Where the stream is written (scratch space)."""
    input_dir: Path
    """The directory holding the inputs (removed from error messages)."""
    max_unpacked: int
    """Cap on an archive's inflated bytes."""
    memory_budget: int | None
    """Estimated peak above which the job is refused, bytes (None: not checked)."""
    memory_limit: int | None
    """Address-space cap basis, bytes (None: no cap)."""
    jobs: int = 1
    """Processes encoding segments 1.. in parallel."""


@dataclass(frozen=True)
class LevelInfo:
    """A v1.0 temporal level of the stream (segment 0's for a multi-segment stream)."""

    index: int
    offset: int
    length: int
    """Bytes."""
    frames: int
    sha256: str


@dataclass(frozen=True)
class Part:
    """A byte range of the stream and its hash (the head)."""

    offset: int
    length: int
    sha256: str


@dataclass(frozen=True)
class UnitInfo:
    """Unit (segment, level) of a v1.1 or v1.2 stream: offset and length in bytes. v1.2
    (a layer, docs/format.md 11.6) only: its kind (`LayerKind` name), the KG percent recorded
    for the prefix ending with it, and `bytes`: head + units 0..level (cumulative)."""

    level: int
    offset: int
    length: int
    frames: int
    sha256: str
    kind: str | None = None
    kg: float | None = None
    bytes: int | None = None


@dataclass(frozen=True)
class SegmentInfo:
    index: int
    first: int
    """First original frame of the segment."""
    frames: int
    basis: bool
    units: list[UnitInfo] = field(default_factory=list)
    overlap: int = 0
    """Format 1.2 (docs/format.md 10.9): frames after the segment that it also codes; the next
    segment's first `overlap` frames are cross-faded with them (0: none, and before 1.2)."""


@dataclass(frozen=True)
class JobResult:
    """The facts of an encoded stream: what `record.result` holds (as `to_dict()`)."""

    vertices: int
    faces: int
    frames: int
    fps: float
    bytes: int
    """Stream size."""
    bpvf: float
    kg: float | None
    """KG error of the decoded stream against the input, percent (None: not finite)."""
    sha256: str
    """Of the whole stream (the bitstream's ETag)."""
    scheme: str
    levels: int
    level_info: list[LevelInfo]
    head: Part
    segments: list[SegmentInfo]
    segment_frames: int | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobResult:
        return cls(
            **{
                **data,
                "level_info": [LevelInfo(**lv) for lv in data["level_info"]],
                "head": Part(**data["head"]),
                "segments": [
                    SegmentInfo(**{**sg, "units": [UnitInfo(**u) for u in sg.get("units", [])]})
                    for sg in data["segments"]
                ],
            }
        )
