"""The written GLB/glTF files pass the Khronos glTF validator (npm `gltf-validator`).

Needs node and npm; the validator is installed once into a cache folder outside the repo
(`$MESHWAVE_NODE_CACHE`, default `~/.cache/meshwave-node`). Skips, saying why, otherwise.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codec.animation import Faces
from codec.io import read_animation, write_animation
from tests.fixtures_io import DATA, node_module, polygon_animation, triangle_animation

VALIDATOR = "gltf-validator@2.0.0-dev.3.10"
SCRIPT = """
const v = require(process.argv[2]);
const fs = require('fs');
(async () => {
  const out = [];
  for (const f of process.argv.slice(3)) {
    const r = await v.validateBytes(new Uint8Array(fs.readFileSync(f)), {maxIssues: 50});
    out.push({file: f, issues: r.issues});
  }
  console.log(JSON.stringify(out));
})().catch(e => { console.error(e); process.exit(2); });
"""


@pytest.fixture(scope="module")
def validator() -> Path:
    return node_module(VALIDATOR, "gltf-validator")


def _validate(module: Path, files: list[Path], tmp_path: Path) -> list[dict]:
    script = tmp_path / "validate.js"
    script.write_text(SCRIPT)
    r = subprocess.run(["node", str(script), str(module), *map(str, files)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_written_files_have_no_validator_errors_or_warnings(
    validator: Path, tmp_path: Path, monkeypatch
) -> None:
    import codec.io.gltf as gltf

    files = []
    write_animation(polygon_animation(frames=8), tmp_path / "poly.glb")
    write_animation(polygon_animation(frames=4), tmp_path / "poly.gltf")
    write_animation(triangle_animation(frames=1), tmp_path / "static.glb")
    cloud = triangle_animation(frames=6)
    cloud.faces = Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))
    write_animation(cloud, tmp_path / "points.glb")  # POINTS with morph targets
    files += [tmp_path / "poly.glb", tmp_path / "poly.gltf", tmp_path / "static.glb",
              tmp_path / "points.glb"]
    if (DATA / "walking-cat").is_dir():
        write_animation(read_animation(DATA / "walking-cat"), tmp_path / "cat.glb")
        files.append(tmp_path / "cat.glb")
    monkeypatch.setattr(gltf, "DENSE_WEIGHTS_MAX_BYTES", 0)
    write_animation(triangle_animation(frames=5), tmp_path / "sparse.glb")
    files.append(tmp_path / "sparse.glb")
    reports = _validate(validator, files, tmp_path)
    assert len(reports) == len(files)
    for rep in reports:
        issues = rep["issues"]
        bad = [m for m in issues["messages"] if m["severity"] <= 1]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (rep["file"], bad)


def test_validator_does_report_a_broken_file(validator: Path, tmp_path: Path) -> None:
    write_animation(triangle_animation(frames=3), tmp_path / "ok.glb")
    data = bytearray((tmp_path / "ok.glb").read_bytes())
    bad = tmp_path / "bad.glb"
    bad.write_bytes(bytes(data[: len(data) - 40]))  # truncated binary chunk
    (rep,) = _validate(validator, [bad], tmp_path)
    assert rep["issues"]["numErrors"] > 0
