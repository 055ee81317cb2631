"""Streaming multipart uploads to disk with a size cap, and cheap checks of the files."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from fastapi import Request
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect

from service.problems import STORAGE_RETRY_S, ProblemError, storage_problem

SINGLE_TYPES = (".glb", ".gltf", ".zip", ".obj", ".npz", ".pc2", ".mdd")
MESH_TYPES = (".obj", ".glb", ".gltf", ".npz")
SCHEMES = ("2,0", "2,2", "4,2", "6,2")
TEXT_FIELDS = ("bpvf", "kg", "scheme", "levels", "public", "fps", "segment_frames")
FILE_FIELDS = ("file", "mesh")
MAX_FIELD_BYTES = 256


class UploadParams(BaseModel):
    """The text fields of an upload."""

    bpvf: float | None = Field(default=None, gt=0, le=256, description="Target rate.")
    kg: float | None = Field(default=None, gt=0, le=1000, description="Target KG error, %.")
    scheme: str = Field(default="4,2", description="Temporal lifting scheme.")
    levels: int = Field(default=4, ge=0, le=10, description="Temporal decomposition levels.")
    public: bool = Field(default=False, description="Readable by anyone holding the id.")
    fps: float | None = Field(default=None, gt=0, le=1000, description="Overrides the file's.")
    segment_frames: int | None = Field(
        default=None,
        ge=1,
        le=1 << 16,
        description="Nominal segment length in frames (format v1.1; default 256): a multiple "
        "of 2^levels. Each segment decodes on its own; the encoder's memory follows it.",
    )

    @field_validator("scheme")
    @classmethod
    def _scheme(cls, value: str) -> str:
        value = value.replace(" ", "")
        if value not in SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}")
        return value

    @model_validator(mode="after")
    def _one_target(self) -> UploadParams:
        if self.bpvf is not None and self.kg is not None:
            raise ValueError("give bpvf or kg, not both")
        if self.segment_frames is not None and self.segment_frames % (1 << self.levels):
            unit = 1 << self.levels
            raise ValueError(
                f"segment_frames {self.segment_frames} must be a multiple of 2^levels = {unit} "
                f"(levels {self.levels}), e.g. {-(-self.segment_frames // unit) * unit}"
            )
        return self


@dataclass
class UploadedFile:
    field: str
    filename: str
    """Sanitised base name of the client's file name."""
    path: Path
    size: int = 0

    @property
    def ext(self) -> str:
        return PurePosixPath(self.filename).suffix.lower()


@dataclass
class ParsedUpload:
    fields: dict[str, str]
    files: list[UploadedFile]
    tmpdir: Path
    body_bytes: int = 0
    params: UploadParams = field(default_factory=UploadParams)

    def cleanup(self) -> None:
        shutil.rmtree(self.tmpdir, ignore_errors=True)

    @property
    def frames(self) -> list[UploadedFile]:
        return [f for f in self.files if f.field == "file"]

    @property
    def mesh(self) -> UploadedFile | None:
        return next((f for f in self.files if f.field == "mesh"), None)


_UNSAFE = re.compile(r"[\x00-\x1f\x7f]")


def safe_filename(raw: str, index: int) -> str:
    """The base name of a client-supplied file name, with no path or control characters."""
    name = _UNSAFE.sub("", raw.replace("\\", "/").rsplit("/", 1)[-1]).strip()
    if name in ("", ".", ".."):
        name = f"upload-{index}"
    if len(name) > 128:
        stem, dot, ext = name.rpartition(".")
        name = (stem[: 120 - len(ext)] + dot + ext) if dot and len(ext) <= 8 else name[:128]
    return name


def _too_large(cap: int) -> ProblemError:
    return ProblemError(413, f"upload is larger than the limit of {cap} bytes")


FREE_CHECK_BYTES = 4 << 20
"""While a body arrives, the scratch filesystem's free space is looked at every this many
bytes (one statvfs)."""


def _no_room(what: str) -> ProblemError:
    return ProblemError(
        507, f"the server's storage has no room for {what} right now; nothing was stored, "
        "retry later", {"Retry-After": str(STORAGE_RETRY_S)},
    )  # fmt: skip


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the filesystem holding `path`."""
    return shutil.disk_usage(path).free


async def receive_multipart(
    request: Request,
    scratch: Path,
    cap: int,
    max_files: int,
    max_unpacked: int | None = None,
    min_free: int = 0,
) -> ParsedUpload:
    """Stream a multipart body to files under `scratch`, answering 413 once `cap` is passed.

    Storage: a declared `Content-Length` that would leave less than `min_free` bytes free on
    the scratch filesystem answers 507 before the body is read; so does the free space
    falling below `min_free` while it arrives, or the disk filling up (ENOSPC); a read-only
    or failing scratch directory answers 503. Nothing of a refused upload is kept."""
    ctype, opts = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or not opts.get(b"boundary"):
        raise ProblemError(415, "upload must be multipart/form-data with a boundary")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > cap:
        raise _too_large(cap)
    if declared is not None and declared.isdigit() and (
        int(declared) + min_free > free_bytes(scratch)
    ):
        raise _no_room(f"an upload of {int(declared)} bytes")

    tmpdir = Path(tempfile.mkdtemp(prefix="upload-", dir=scratch))
    out = ParsedUpload(fields={}, files=[], tmpdir=tmpdir)
    state: dict[str, Any] = {"headers": {}, "hname": b"", "hvalue": b"", "cur": None}
    errors: list[ProblemError] = []

    def on_part_begin() -> None:
        state["headers"], state["cur"] = {}, None

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["hname"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["hvalue"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["hname"].lower()] = state["hvalue"]
        state["hname"], state["hvalue"] = b"", b""

    def on_headers_finished() -> None:
        _, disp = parse_options_header(state["headers"].get(b"content-disposition", b""))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        filename = disp.get(b"filename")
        if name in FILE_FIELDS:
            if filename is None:
                errors.append(ProblemError(422, f"form field '{name}' must be a file"))
                state["cur"] = ("skip", None)
                return
            if len(out.files) >= max_files:
                errors.append(ProblemError(413, f"more than {max_files} files in one upload"))
                state["cur"] = ("skip", None)
                return
            idx = len(out.files)
            fn = safe_filename(filename.decode("utf-8", "replace"), idx)
            up = UploadedFile(name, fn, tmpdir / f"{idx:05d}")
            up_fh = open(up.path, "wb")  # noqa: SIM115 - closed in on_part_end / cleanup
            out.files.append(up)
            state["cur"] = ("file", (up, up_fh))
        elif name in TEXT_FIELDS:
            if name in out.fields:
                errors.append(ProblemError(422, f"form field '{name}' given more than once"))
            state["cur"] = ("text", (name, bytearray()))
        else:
            errors.append(ProblemError(422, f"unknown form field '{name}'"))
            state["cur"] = ("skip", None)

    def on_part_data(data: bytes, start: int, end: int) -> None:
        cur: Any = state["cur"] or ("skip", None)
        kind, obj = cur
        if kind == "file":
            up, fh = obj
            fh.write(data[start:end])
            up.size += end - start
        elif kind == "text":
            buf = obj[1]
            buf += data[start:end]
            if len(buf) > MAX_FIELD_BYTES:
                errors.append(ProblemError(422, f"form field '{obj[0]}' is too long"))
                state["cur"] = ("skip", None)

    def on_part_end() -> None:
        cur: Any = state["cur"] or ("skip", None)
        kind, obj = cur
        if kind == "file":
            obj[1].close()
        elif kind == "text":
            out.fields[obj[0]] = obj[1].decode("utf-8", "replace").strip()
        state["cur"] = None

    def on_end() -> None:
        state["ended"] = True

    callbacks: Any = {
        "on_end": on_end,
        "on_part_begin": on_part_begin,
        "on_header_field": on_header_field,
        "on_header_value": on_header_value,
        "on_header_end": on_header_end,
        "on_headers_finished": on_headers_finished,
        "on_part_data": on_part_data,
        "on_part_end": on_part_end,
    }
    parser = MultipartParser(opts[b"boundary"], callbacks)
    check_at = FREE_CHECK_BYTES
    try:
        try:
            async for chunk in request.stream():
                out.body_bytes += len(chunk)
                if out.body_bytes > cap:
                    raise _too_large(cap)
                if min_free and out.body_bytes >= check_at:
                    check_at = out.body_bytes + FREE_CHECK_BYTES
                    if free_bytes(tmpdir) < min_free:
                        raise _no_room("this upload")
                if chunk:
                    parser.write(chunk)
                if errors:
                    raise errors[0]
            parser.finalize()
            if not state.get("ended"):
                raise ProblemError(400, "malformed multipart body: no closing boundary")
        except ProblemError:
            raise
        except ClientDisconnect:
            raise
        except OSError as exc:  # writing the parts to scratch space: disk full, read-only
            found = storage_problem(exc)
            if found is None:
                raise
            raise found from exc
        except Exception as exc:  # the multipart parser's errors
            raise ProblemError(400, f"malformed multipart body: {exc}") from exc
        finally:
            last: Any = state["cur"] or ("skip", None)
            kind, obj = last
            if kind == "file":
                obj[1].close()
        if errors:
            raise errors[0]
        try:
            out.params = UploadParams.model_validate(out.fields)
        except ValidationError as exc:
            msgs = [
                f"{'.'.join(str(x) for x in e['loc']) or 'form'}: {e['msg']}" for e in exc.errors()
            ]
            raise ProblemError(422, "; ".join(msgs)) from exc
        check_files(out, max_unpacked)
    except BaseException:
        out.cleanup()
        raise
    return out


def check_files(up: ParsedUpload, max_unpacked: int | None = None) -> None:
    """Reject what is wrong without parsing the animation (4xx); deeper checks run in the job."""
    frames, mesh = up.frames, up.mesh
    if not frames:
        raise ProblemError(422, "form field 'file' is required")
    if sum(1 for f in up.files if f.field == "mesh") > 1:
        raise ProblemError(422, "form field 'mesh' given more than once")
    if len(frames) > 1:
        bad = [f.filename for f in frames if f.ext != ".obj"]
        if bad:
            raise ProblemError(415, f"several 'file' parts must all be .obj frames; got {bad[0]!r}")
        seen: set[str] = set()
        for f in frames:
            if f.filename in seen:
                raise ProblemError(
                    422,
                    f"{f.filename}: two frames have the same file name (frames are "
                    "ordered by file name)",
                )
            seen.add(f.filename)
    else:
        ext = frames[0].ext
        if ext not in SINGLE_TYPES:
            raise ProblemError(
                415,
                f"{frames[0].filename}: unsupported file type {ext or '(none)'!r}; "
                f"expected one of {', '.join(SINGLE_TYPES)}",
            )
    needs_mesh = len(frames) == 1 and frames[0].ext in (".pc2", ".mdd")
    if needs_mesh and mesh is None:
        raise ProblemError(422, f"{frames[0].filename}: a PC2/MDD upload needs a 'mesh' file")
    if mesh is not None and not needs_mesh:
        raise ProblemError(422, "form field 'mesh' is only used with a PC2 or MDD file")
    if mesh is not None and mesh.ext not in MESH_TYPES:
        raise ProblemError(415, f"{mesh.filename}: mesh must be one of {', '.join(MESH_TYPES)}")
    for f in up.files:
        _sniff(f, max_unpacked)


def _sniff(f: UploadedFile, max_unpacked: int | None) -> None:
    if f.size == 0:
        raise ProblemError(422, f"{f.filename}: empty file")
    if f.ext == ".glb":
        with open(f.path, "rb") as fh:
            head = fh.read(12)
        if len(head) < 12 or head[:4] != b"glTF":
            raise ProblemError(422, f"{f.filename}: not a GLB file (no glTF magic)")
        declared = int.from_bytes(head[8:12], "little")
        if declared != f.size:
            raise ProblemError(
                422,
                f"{f.filename}: truncated or padded GLB (header says {declared} bytes, "
                f"the file has {f.size})",
            )
    elif f.ext == ".gltf":
        try:
            with open(f.path, "rb") as fh:
                json.load(fh)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ProblemError(422, f"{f.filename}: not a glTF JSON document: {exc}") from exc
    elif f.ext in (".zip", ".npz"):
        _check_zip(f, max_unpacked)
    elif f.ext == ".pc2":
        with open(f.path, "rb") as fh:
            if fh.read(12) != b"POINTCACHE2\x00":
                raise ProblemError(422, f"{f.filename}: not a PC2 file (bad signature)")


def _check_zip(f: UploadedFile, max_unpacked: int | None) -> None:
    try:
        with zipfile.ZipFile(f.path) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise ProblemError(422, f"{f.filename}: not a valid zip archive ({exc})") from exc
    total = 0
    for info in infos:
        name = info.filename.replace("\\", "/")
        parts = PurePosixPath(name).parts
        if name.startswith("/") or ".." in parts or (parts and ":" in parts[0]):
            raise ProblemError(422, f"{f.filename}: unsafe entry path {info.filename!r}")
        total += info.file_size
    if max_unpacked is not None and total > max_unpacked:
        raise ProblemError(
            413, f"{f.filename}: unpacks to {total} bytes, over the limit of {max_unpacked}"
        )
    if f.ext == ".zip" and not any(i.filename.lower().endswith(".obj") for i in infos):
        raise ProblemError(422, f"{f.filename}: the archive holds no .obj file")


def upload_openapi() -> dict[str, Any]:
    """The OpenAPI request body of `POST /v1/animations` (parsed by hand, so declared here)."""
    props: dict[str, Any] = {
        "file": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "One GLB/glTF, .zip of OBJ frames, .npz, PC2/MDD (with `mesh`), "
            "or several OBJ frames (repeat the field, in frame order).",
        },
        "mesh": {
            "type": "string",
            "format": "binary",
            "description": "Connectivity for a PC2/MDD upload.",
        },
    }
    props.update(
        {
            "bpvf": {"type": "number", "exclusiveMinimum": 0, "maximum": 256,
                     "description": "Target rate in bits per vertex per frame (or give kg)."},
            "kg": {"type": "number", "exclusiveMinimum": 0, "maximum": 1000,
                   "description": "Target Karni-Gotsman error in percent (or give bpvf)."},
            "scheme": {"type": "string", "enum": list(SCHEMES), "default": "4,2",
                       "description": "Temporal lifting scheme [predict, update] taps."},
            "levels": {"type": "integer", "minimum": 0, "maximum": 10, "default": 4,
                       "description": "Temporal decomposition (detail) levels."},
            "public": {"type": "boolean", "default": False,
                       "description": "Readable by anyone holding the id (else key or token)."},
            "fps": {"type": "number", "exclusiveMinimum": 0, "maximum": 1000,
                    "description": "Frame rate, overriding the file's (OBJ has none)."},
            "segment_frames": {"type": "integer", "minimum": 1, "maximum": 65536,
                               "description": "Nominal segment length in frames (default "
                               "256), a multiple of 2^levels: each segment decodes on its own "
                               "(manifest `segments`)."},
        }
    )  # fmt: skip
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "required": ["file"], "properties": props},
                    "encoding": {"file": {"contentType": "application/octet-stream"}},
                }
            },
        }
    }
