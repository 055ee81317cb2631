"""Request and response bodies of the HTTP API."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

Status = Literal["queued", "running", "done", "failed"]


class Created(BaseModel):
    """Answer to an accepted upload (202)."""

    id: str
    status_url: str
    """Where to poll the job (absolute path of `GET /v1/animations/{id}`)."""
    public: bool
    read_token: str | None = None
    """For a private animation: a signed token granting read access (`?token=`)."""
    read_token_expires: int | None = None
    """Unix time when `read_token` stops working."""


class LevelSummary(BaseModel):
    index: int
    frames: int
    """Frames that the prefix up to and including this level decodes to."""
    bytes: int
    """Byte length of this level alone."""


class AnimationStatus(BaseModel):
    """An animation and its encoding job."""

    id: str
    status: Status
    progress: float = Field(ge=0.0, le=1.0)
    error: str | None = None
    segments_done: int | None = None
    """Segments encoded so far (a running job, once it has read its input; when done, all)."""
    segments_total: int | None = None
    """Segments of the stream (format v1.1; None before the job knows them)."""
    public: bool
    created_at: float
    finished_at: float | None = None
    vertices: int | None = None
    faces: int | None = None
    frames: int | None = None
    fps: float | None = None
    scheme: str | None = None
    levels: int | None = None
    """Number of detail levels (the stream has `levels + 1` parts)."""
    bytes: int | None = None
    bpvf: float | None = None
    """Achieved rate, bits per vertex per frame."""
    kg: float | None = None
    """Achieved Karni-Gotsman error of the full stream, percent."""
    level_info: list[LevelSummary] | None = None


class AnimationList(BaseModel):
    data: list[AnimationStatus]
    count: int
    """Total number of the caller's animations (every tenant's for an admin key)."""
    offset: int
    limit: int


class ManifestLevel(BaseModel):
    index: int
    offset: int
    length: int
    frames: int
    url: str
    """Path of `GET /v1/animations/{id}/levels/{index}`."""


class ManifestUnit(BaseModel):
    """A streaming unit (docs/format.md 10.7, 11.6). Format 1.2: unit j is quality layer j
    (level 0 = the segment's SEGMENT and LAYER 0 chunks, level j = LAYER j); the head and
    units 0..j decode every frame of the segment at the stream's fps, each layer adding
    quality. Format 1.1: level 0 = SEGMENT and LF chunks, level k = DETAIL k; units 0..k
    decode the segment with k details at a lower rate. Either way the head and units
    0..level are what `codec.segments.decode_units` takes."""

    segment: int
    level: int
    offset: int
    length: int
    frames: int
    """Frames segment `segment` decodes to with units 0..level (1.2: all of its frames)."""
    fps: float
    """Frame rate of that decode: 1.2 the stream's fps; 1.1 fps / 2^(levels - level)."""
    url: str
    """Path of `GET /v1/animations/{id}/segments/{segment}/units/{level}`."""
    layer: int | None = None
    """Format 1.2: the layer index j (= level); None for a 1.0/1.1 unit."""
    kind: str | None = None
    """Format 1.2: the layer's kind, `BAND` or `BASIS` (docs/format.md 11.3)."""
    kg: float | None = None
    """Format 1.2: KG error in percent of the segment decoded from its layers 0..level, as
    the encoder recorded it (the segment's own normalization)."""
    bytes: int | None = None
    """Format 1.2: head + units 0..level of this segment, bytes: what showing the segment at
    this layer costs (for segment 0, the stream prefix's length)."""


class ManifestSegment(BaseModel):
    index: int
    first: int
    """First original frame."""
    frames: int
    """Original frames [first, first + frames)."""
    start_time: float
    """first / fps, seconds."""
    end_time: float
    """(first + frames) / fps, seconds."""
    basis: bool
    """The segment is coded with a trajectory basis."""
    overlap: int = 0
    """Format 1.2 (docs/format.md 10.9): the segment also codes the next segment's first
    `overlap` frames, which a decoder cross-fades with that segment's own: decoding them needs
    both segments (0: no overlap, and every stream before 1.2)."""
    units: list[ManifestUnit]


class ManifestHead(BaseModel):
    """Bytes [0, end of CONNECTIVITY): what every segment needs."""

    offset: int
    length: int
    url: str
    """Path of `GET /v1/animations/{id}/head`."""


class Manifest(BaseModel):
    id: str
    fps: float
    frames: int
    """Frame count of the full-rate animation."""
    vertices: int
    faces: int
    scheme: str
    bytes: int
    levels: list[ManifestLevel]
    """The v1.0 levels; for a stream of several segments, segment 0's (level 0 = head +
    unit (0, 0)), so a client that knows only levels shows the first segment."""
    bitstream_url: str
    segment_frames: int | None = None
    """Nominal segment length S (format v1.1); None for a stream encoded before segments."""
    head: ManifestHead | None = None
    segments: list[ManifestSegment] | None = None
    """Every segment with its units (None for a stream encoded before segments)."""
    units: list[ManifestUnit] | None = None
    """All units in file order: head + these concatenated = the bitstream."""


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready", "unavailable"]
    storage: bool
    metadata: bool
    workers: bool
    open_mode: bool


def json_body(model: BaseModel) -> bytes:
    """`model` as JSON, the bytes FastAPI sends for a `response_model` (Pydantic's serializer),
    for bodies built once and cached."""
    return model.model_dump_json(by_alias=True).encode()
