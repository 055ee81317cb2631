"""The fuzz harnesses: one per decoder of untrusted bytes, each a function of one input.

A harness feeds its bytes to a decoder and returns normally or raises the decoder's documented
error (`FormatError` for `.mwv` streams, `InputError` for the animation readers); anything else
escaping `run(target, data)` -- another exception, a warning (turned into an error) or a
MemoryError -- is a bug. Hangs and huge allocations are caught by the driver (tests/fuzz/run.py:
libFuzzer's per-input timeout and RSS limit) and by the replay test (time and tracemalloc peak).

Targets:
    mwv        a whole stream (v1.0 or v1.1), CRCs recomputed so mutations reach the payload
               decoders; codec.segments.decode (all levels; full rate on odd lengths)
    mwv_units  the same streams cut into head + units as a client fetches them
               (codec.segments.decode_units for every segment)
    band       an LF chunk payload (band header, basis, residuals: the entropy and prediction
               kernels) after the HEADER and CONNECTIVITY of a golden stream (byte 0 picks it)
    connectivity  a CONNECTIVITY payload after 6 bytes of counts (codec.connectivity)
    obj zip npz gltf glb pc2 mdd   the readers of codec.io (read_animation, then probe)
    upload_probe  the service's size probe of an upload (service/jobs/budget.py; MeshwaveError:
               InputError or OverBudget), the file type from byte 0
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import shutil
import struct
import tempfile
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from codec.errors import FormatError, InputError, MeshwaveError

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "golden"
CORPUS = Path(__file__).resolve().parent / "corpus"

MAX_LEN = 8192
"""Largest fuzz input (bytes): every seed fits; the decoders' per-byte bounds keep allocations
of an input this size to a few hundred MB at most."""


@dataclass(frozen=True)
class Target:
    """One harness: `fn(data)`, the exception it may raise, where its seeds come from."""

    name: str
    fn: Callable[[bytes], None]
    allowed: type[Exception]
    seeds: Callable[[], list[bytes]]


# ----------------------------------------------------------------------------- .mwv streams

_FILE_HEADER = 8
_CHUNK_HEADER = struct.Struct("<BBHI")


def fix_crcs(data: bytes) -> bytes:
    """`data` with the CRC32 of every complete chunk recomputed (the framing read as
    codec.container does), so that a mutated payload is decoded instead of refused."""
    b = bytearray(data)
    pos = _FILE_HEADER
    while pos + _CHUNK_HEADER.size <= len(b):
        length = _CHUNK_HEADER.unpack_from(b, pos)[3]
        end = pos + _CHUNK_HEADER.size + length
        if end + 4 > len(b):
            break
        b[end : end + 4] = struct.pack("<I", zlib.crc32(bytes(b[pos:end])))
        pos = end + 4
    return bytes(b)


def _chunk(kind: int, level: int, payload: bytes) -> bytes:
    head = _CHUNK_HEADER.pack(kind, level, 0, len(payload))
    return head + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(head)))


def fuzz_mwv(data: bytes) -> None:
    from codec.segments import decode

    decode(fix_crcs(data), full_rate=len(data) % 2 == 1)


def fuzz_mwv_units(data: bytes) -> None:
    from codec.container import read_stream_info
    from codec.segments import decode_units

    data = fix_crcs(data)
    info = read_stream_info(data)
    if not info.header.segmented:
        return
    head = data[: info.head]
    for seg in info.segments:
        units = [data[u.offset : u.offset + u.length] for u in seg.units]
        if units:
            decode_units(head, units)


def golden_streams() -> list[bytes]:
    """Every golden stream (tests/golden/v1.*/), in name order."""
    return [p.read_bytes() for p in sorted(GOLDEN.glob("v1.*/*.mwv"))]


def _generated_streams() -> list[bytes]:
    """A few small streams in modes the goldens may not hold (basis, no spatial prediction,
    segments with details)."""
    from codec.coder import encode
    from codec.container import read_stream_info
    from codec.sample import sample_animation
    from codec.segments import encode as encode_segments
    from tests.conftest import lowrank_animation

    anim = sample_animation(frames=9, rings=4, segments=5)
    long = sample_animation(frames=20, rings=3, segments=4)
    makers: list[Callable[[], bytes]] = [
        lambda: encode(anim, kg=1.0),
        lambda: encode(anim, bpvf=30.0),
        lambda: encode(anim, kg=1.0, spatial=False),
        lambda: encode(lowrank_animation(), kg=1.0),  # a trajectory-basis stream
        lambda: encode_segments(long, kg=1.0, levels=2, segment_frames=8),
        lambda: encode_segments(anim, kg=1.0),  # the segment encoder's format (1.2: layers)
        lambda: encode_segments(lowrank_animation(), kg=1.0, levels=2, segment_frames=12),
    ]
    out = []
    for make in makers:  # extras: an encoder that does not work (yet) just gives fewer seeds
        try:
            data = make()
            read_stream_info(data)
        except Exception:  # noqa: BLE001
            continue
        out.append(data)
    return out


@functools.lru_cache(maxsize=1)
def _mwv_seeds() -> tuple[bytes, ...]:
    return tuple(golden_streams() + _generated_streams())


def mwv_seeds() -> list[bytes]:
    return list(_mwv_seeds())


def _split_v10(data: bytes) -> tuple[bytes, list[bytes]] | None:
    """(file header + HEADER + CONNECTIVITY chunks, payloads of the band chunks) of a v1.0
    stream."""
    from codec.container import read_stream_info

    info = read_stream_info(data)
    if info.header.segmented:
        return None
    return data[: info.head], [c.payload for c in info.chunks[2:]]


def _band_heads() -> list[bytes]:
    heads = []
    for s in mwv_seeds():
        split = _split_v10(s)
        if split is not None:
            heads.append(split[0])
    return heads


_HEADS: list[bytes] = []


def fuzz_band(data: bytes) -> None:
    from codec.coder import decode

    if not _HEADS:
        _HEADS.extend(_band_heads())
    if not data:
        return
    head = _HEADS[data[0] % len(_HEADS)]
    decode(head + _chunk(3, 0, data[1:]))  # ChunkType.LF = 3


def band_seeds() -> list[bytes]:
    out = []
    heads = _band_heads()
    for s in mwv_seeds():
        split = _split_v10(s)
        if split is not None:
            out.append(bytes([heads.index(split[0])]) + split[1][0])
    return out


_COUNTS = struct.Struct("<HHH")


def fuzz_connectivity(data: bytes) -> None:
    from codec.connectivity import decode_connectivity

    if len(data) < _COUNTS.size:
        return
    nv, nf, nc = _COUNTS.unpack_from(data)
    if nv == 0 or 3 * nf > nc:  # what codec.container.read_header lets through
        return
    decode_connectivity(data[_COUNTS.size :], nv, nf, nc)


def connectivity_seeds() -> list[bytes]:
    from codec.container import read_stream_info

    out = []
    for s in mwv_seeds():
        info = read_stream_info(s)
        h = info.header
        if max(h.vertices, h.faces, h.corners) < 1 << 16:
            out.append(_COUNTS.pack(h.vertices, h.faces, h.corners) + info.chunks[1].payload)
    # LABELLED payloads (docs/format.md 7.7) of shuffled meshes: TRAVERSAL inside, ranks,
    # rotations of quads, a pentagon and a 10-gon
    folder = Path(__file__).resolve().parents[1] / "golden" / "vectors" / "connectivity-labelled"
    for path in sorted(folder.glob("*.json")):
        rec = json.loads(path.read_text())
        payload = path.with_suffix(".bin").read_bytes()
        out.append(_COUNTS.pack(rec["vertices"], rec["faces"], rec["corners"]) + payload)
    return out


# ----------------------------------------------------------------------------- input readers

_LIMITS_KW = dict(max_file_bytes=1 << 24, max_position_bytes=1 << 27, max_frames=10_000,
                  max_uncompressed_bytes=1 << 25, max_json_bytes=1 << 20, max_vertices=1 << 20,
                  max_faces=1 << 20, max_corners=1 << 22, max_decoded_bytes=1 << 27,
                  max_gltf_items=10_000)
_DIR: list[Path] = []


def scratch() -> Path:
    """A per-process scratch folder for the reader inputs: `use_scratch`'s, else a new one in
    /dev/shm when there is one (removed at exit)."""
    if not _DIR:
        base = "/dev/shm" if os.path.isdir("/dev/shm") else None
        d = Path(tempfile.mkdtemp(prefix="meshwave-fuzz-", dir=base))
        atexit.register(shutil.rmtree, d, True)
        _DIR.append(d)
    return _DIR[0]


def use_scratch(folder: Path) -> None:
    """Put the reader inputs in `folder` (the fuzz driver's, removed by whoever made it)."""
    folder.mkdir(parents=True, exist_ok=True)
    _DIR[:] = [folder]


def _mesh() -> Path:
    p = scratch() / "mesh.npz"
    if not p.exists():
        from codec.io import write_animation
        from tests.fixtures_io import polygon_animation

        write_animation(polygon_animation(frames=1), p)
    return p


def _reader(ext: str) -> Callable[[bytes], None]:
    def fuzz_reader(data: bytes) -> None:
        from codec.io import Limits, probe, read_animation

        limits = Limits(**_LIMITS_KW)
        p = scratch() / f"case.{ext}"
        p.write_bytes(data)
        mesh = _mesh() if ext in ("pc2", "mdd") else None
        anim = read_animation(p, mesh=mesh, limits=limits)
        anim.validate()
        probe(p, mesh=mesh, limits=limits)

    fuzz_reader.__name__ = f"fuzz_{ext}"
    return fuzz_reader


def _reader_seeds(ext: str) -> Callable[[], list[bytes]]:
    def seeds() -> list[bytes]:
        from codec.io import write_animation
        from tests.fixtures_io import (
            morph_gltf,
            polygon_animation,
            skinned_gltf,
            triangle_animation,
        )

        d = Path(tempfile.mkdtemp(prefix="meshwave-seeds-"))
        out = []
        for i, anim in enumerate([polygon_animation(frames=4), triangle_animation(frames=3)]):
            if ext == "obj":
                write_animation(anim, d / f"f{i}")
                out.append(sorted((d / f"f{i}").iterdir())[0].read_bytes())
            else:
                write_animation(anim, d / f"s{i}.{ext}")
                out.append((d / f"s{i}.{ext}").read_bytes())
        if ext == "glb":
            out.append(morph_gltf(d, "CUBICSPLINE").read_bytes())
            out.append(skinned_gltf(d)[0].read_bytes())
        shutil.rmtree(d, ignore_errors=True)
        out += real_seeds(ext)
        return [s for s in out if len(s) <= MAX_LEN]

    return seeds


def real_seeds(ext: str) -> list[bytes]:
    """Small real files of this kind from the shared data folder (the head of its first OBJ
    frame, cut to whole lines, for OBJ); none when the folder is absent."""
    from tests.conftest import real_data_dir

    data = real_data_dir()
    if ext != "obj" or not data.is_dir():
        return []
    out = []
    for seq in sorted(p for p in data.iterdir() if p.is_dir()):
        frames = sorted(seq.rglob("*.obj"))
        if frames:
            text = frames[0].read_bytes()[:MAX_LEN]
            out.append(text[: text.rfind(b"\n") + 1])
    return out


_PROBE_EXTS = ("obj", "zip", "npz", "gltf", "glb", "pc2", "mdd")


def fuzz_upload_probe(data: bytes) -> None:
    """The service's pre-encode size probe of an upload (service/jobs/budget.py), which reads
    the same untrusted files before the readers do: byte 0 picks the file type."""
    from service.jobs.budget import probe

    if not data:
        return
    ext = _PROBE_EXTS[data[0] % len(_PROBE_EXTS)]
    p = scratch() / f"probe.{ext}"
    p.write_bytes(data[1:])
    mesh = _mesh() if ext in ("pc2", "mdd") else None
    probe([p], mesh, budget=1 << 30, base=64 << 20, max_unpacked=1 << 26)


def upload_probe_seeds() -> list[bytes]:
    out = []
    for i, ext in enumerate(_PROBE_EXTS):
        out += [bytes([i]) + s for s in _reader_seeds(ext)() if len(s) < MAX_LEN]
    return out


# ----------------------------------------------------------------------------- registry

TARGETS: dict[str, Target] = {
    t.name: t
    for t in [
        Target("mwv", fuzz_mwv, FormatError, mwv_seeds),
        Target("mwv_units", fuzz_mwv_units, FormatError, mwv_seeds),
        Target("band", fuzz_band, FormatError, band_seeds),
        Target("connectivity", fuzz_connectivity, FormatError, connectivity_seeds),
        *(Target(ext, _reader(ext), InputError, _reader_seeds(ext))
          for ext in ("obj", "zip", "npz", "gltf", "glb", "pc2", "mdd")),
        Target("upload_probe", fuzz_upload_probe, MeshwaveError, upload_probe_seeds),
    ]
}


def run(target: Target, data: bytes) -> None:
    """One input through `target`: returns, or raises only `target.allowed` (warnings are
    errors: a decoder must not warn on bad input, it must refuse it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            target.fn(data)
        except target.allowed as e:
            if not str(e):
                raise AssertionError(f"{type(e).__name__} without a message") from e
