"""Write the decoder test vectors: `python tests/golden/make_vectors.py` (`--all`: every version).

For every golden stream `tests/golden/v*/NAME.mwv` and every chunk-aligned prefix of it, the
reference decoder's output (`codec.coder.decode(prefix, levels=k)` for every k the prefix
holds, and `full_rate=True`) goes to `tests/golden/vectors/v*/NAME.json` (counts, fps, hashes,
statistics) and `NAME.f32` (the float32 positions, little-endian, each distinct result once).
Prefixes the decoder rejects are recorded with their error. Both decoders' tests read these
(tests/test_golden.py side: tests/test_web_decoder.py; the JS side: web/test/). Compare
integers exactly and positions within 1e-6 of the bounding-box diagonal (float results may
differ in the last bits between decoders).
"""

from __future__ import annotations

import hashlib
import json
import struct
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from codec.coder import decode  # noqa: E402
from codec.container import read_stream_info  # noqa: E402
from codec.errors import FormatError  # noqa: E402

GOLDEN_DIR = Path(__file__).resolve().parent
VECTOR_DIR = GOLDEN_DIR / "vectors"
TOLERANCE = 1e-6
"""Positions agree within TOLERANCE times the bounding-box diagonal of the expected ones."""


def chunk_ends(data: bytes) -> list[int]:
    """Byte offsets where each chunk ends (the file header is 8 bytes; chunks are
    8 + length + 4 bytes), stopping at the first chunk that does not fit."""
    ends = []
    pos = 8
    while pos + 8 <= len(data):
        (length,) = struct.unpack_from("<I", data, pos + 4)
        end = pos + 12 + length
        if end > len(data):
            break
        ends.append(end)
        pos = end
    return ends


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def vectors_of(data: bytes, name: str) -> tuple[dict[str, Any], bytes]:
    """The vector record of one stream and its float32 blob."""
    blob = bytearray()
    stored: dict[str, int] = {}
    prefixes = []
    faces_info: dict[str, Any] | None = None
    for end in [8, *chunk_ends(data)]:
        prefix = data[:end]
        entry: dict[str, Any] = {"bytes": end, "decodes": []}
        try:
            first = decode(prefix)
        except FormatError as e:
            entry["error"] = "FormatError"
            entry["message"] = str(e)
            prefixes.append(entry)
            continue
        if faces_info is None:
            sizes = np.asarray(first.faces.sizes, dtype="<u4")
            idx = np.asarray(first.faces.indices, dtype="<u4")
            tri = np.asarray(first.faces.triangulate(), dtype="<u4").reshape(-1)
            faces_info = {
                "faces": int(len(sizes)),
                "corners": int(len(idx)),
                "triangles": int(len(tri) // 3),
                "sha256_face_sizes": _sha(sizes),
                "sha256_face_indices": _sha(idx),
                "sha256_triangles": _sha(tri),
            }
        available = _levels_of(first, prefix)
        runs: list[dict[str, Any]] = [
            {"levels": k, "full_rate": False} for k in range(available + 1)
        ]
        runs.append({"levels": None, "full_rate": True})
        for run in runs:
            anim = decode(prefix, levels=run["levels"], full_rate=run["full_rate"])
            pos = np.ascontiguousarray(anim.positions, dtype="<f4")
            sha = _sha(pos)
            if sha not in stored:
                stored[sha] = len(blob) // 4
                blob += pos.tobytes()
            flat = pos.reshape(-1, 3).astype(np.float64)
            lo, hi = flat.min(axis=0), flat.max(axis=0)
            entry["decodes"].append(
                {
                    **run,
                    "frames": int(pos.shape[0]),
                    "vertices": int(pos.shape[1]),
                    "fps": float(anim.fps),
                    "offset": stored[sha],
                    "count": int(pos.size),
                    "sha256_f32": sha,
                    "bbox_min": lo.tolist(),
                    "bbox_max": hi.tolist(),
                    "bbox_diagonal": float(np.linalg.norm(hi - lo)),
                    "mean": flat.mean(axis=0).tolist(),
                }
            )
        prefixes.append(entry)
    record = {
        "stream": name,
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "tolerance": TOLERANCE,
        "faces": faces_info,
        "prefixes": prefixes,
    }
    return record, bytes(blob)


def _levels_of(anim: Any, prefix: bytes) -> int:
    """Detail levels a default decode applied: N - log2(header fps / decoded fps); v1.2 and later
    (whose default decode is at full rate, docs/format.md 11.6): the lowest any segment of
    the prefix can be decoded at (all N for a basis segment, its BAND layers' otherwise)."""
    info = read_stream_info(prefix)
    h = info.header
    if h.version not in ("1.0", "1.1"):
        from codec.segments import available_levels

        return min(available_levels(s, None, h.levels) for s in info.segments if s.units)
    return h.levels - round(float(np.log2(h.fps / anim.fps)))


def write_vectors(stream: Path, out_dir: Path, name: str | None = None) -> Path:
    """Vectors of one stream into `out_dir/<stem>.json` and `.f32`; returns the JSON path."""
    data = stream.read_bytes()
    record, blob = vectors_of(data, name or stream.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stream.stem}.f32").write_bytes(blob)
    path = out_dir / f"{stream.stem}.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def golden_streams() -> list[Path]:
    """Every stored golden stream, all versions."""
    return sorted(GOLDEN_DIR.glob("v*/*.mwv"))


def write_connectivity_vectors(out_dir: Path) -> list[Path]:
    """CONNECTIVITY payloads alone (TRAVERSAL, docs/format.md 7.6; tests/test_connectivity_
    traversal.py makes the meshes) as NAME.bin, with V, F, C and the Python decoder's faces in
    NAME.json (web/test/connectivity-traversal.test.js decodes them with the JS decoder)."""
    from tests.test_connectivity_traversal import connectivity_vectors

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (payload, record) in connectivity_vectors().items():
        (out_dir / f"{name}.bin").write_bytes(payload)
        path = out_dir / f"{name}.json"
        path.write_text(json.dumps(record) + "\n")
        paths.append(path)
    return paths


def write_labelled_vectors(out_dir: Path) -> list[Path]:
    """LABELLED payloads alone (docs/format.md 7.7; tests/test_connectivity_labels.py makes the
    meshes) as NAME.bin, with V, F, C and the Python decoder's faces in NAME.json
    (web/test/connectivity-labelled.test.js decodes them with the JS decoder)."""
    from tests.test_connectivity_labels import payloads

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (payload, record) in payloads().items():
        (out_dir / f"{name}.bin").write_bytes(payload)
        path = out_dir / f"{name}.json"
        path.write_text(json.dumps(record) + "\n")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    """Write the current version's vectors; `--all` also rewrites the frozen versions' ones
    (their streams never change, but float statistics may move in the last digit with numpy)."""
    from codec.format import VERSION_MAJOR, VERSION_MINOR

    rewrite_all = "--all" in (sys.argv[1:] if argv is None else argv)
    current = f"v{VERSION_MAJOR}.{VERSION_MINOR}"
    for stream in golden_streams():
        version = stream.parent.name
        if version != current and not rewrite_all and (VECTOR_DIR / version).is_dir():
            continue
        path = write_vectors(stream, VECTOR_DIR / version, f"{version}/{stream.name}")
        print(path.relative_to(ROOT))
    for path in write_connectivity_vectors(VECTOR_DIR / "connectivity"):
        print(path.relative_to(ROOT))
    for path in write_labelled_vectors(VECTOR_DIR / "connectivity-labelled"):
        print(path.relative_to(ROOT))


if __name__ == "__main__":
    main()
