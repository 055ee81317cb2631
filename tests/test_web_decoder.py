"""The JavaScript decoder (web/src/decoder) against the Python one.

Runs the Node test suite (web/test: golden vectors for every prefix, mutations) and, when
../shared/data is present, encodes real sequences with the Python encoder, writes their
vectors with the Python decoder (tests/golden/make_vectors.py) and has Node compare every
prefix. Also checks that the Python decoder reproduces the committed golden vectors. Skips
the Node parts (with the reason) when `node` is absent.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from codec.coder import decode
from codec.errors import FormatError
from tests.conftest import DATA_DIR

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "golden"))
from make_vectors import VECTOR_DIR, golden_streams, write_vectors  # noqa: E402

DATA = DATA_DIR  # the real sequences (tests.conftest.real_data_dir)
NODE = shutil.which("node")
needs_node = pytest.mark.skipif(NODE is None, reason="node (>= 20) is not installed")


def _node(args: list[str], env: dict[str, str] | None = None, timeout: float = 600) -> None:
    """Run `node --test ARGS` in web/; fail with its output when a test fails."""
    assert NODE is not None
    res = subprocess.run(
        [NODE, "--test", *args],
        cwd=ROOT / "web",
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if res.returncode != 0:
        tail = "\n".join((res.stdout + res.stderr).splitlines()[-80:])
        pytest.fail(f"node --test {' '.join(args)} failed:\n{tail}")


@needs_node
def test_node_version() -> None:
    assert NODE is not None
    out = subprocess.run([NODE, "--version"], capture_output=True, text=True, check=True).stdout
    assert int(out.strip().lstrip("v").split(".")[0]) >= 20, out


@needs_node
def test_node_suite() -> None:
    """web/test: golden vectors of every prefix, mutations, the worker, the stream decoder."""
    _node(["test/"])


TSC = ROOT / "web" / "node_modules" / ".bin" / "tsc"


@needs_node
@pytest.mark.skipif(not TSC.exists(), reason="typescript is not installed (cd web && npm ci)")
def test_decoder_jsdoc_types_check() -> None:
    """`tsc --noEmit` (checkJs, strict) over the decoder, its tests and the benchmark."""
    res = subprocess.run(
        [str(TSC), "--noEmit", "-p", "."], cwd=ROOT / "web", capture_output=True, text=True
    )
    assert res.returncode == 0, res.stdout + res.stderr


def _vector_paths() -> list[Path]:
    return sorted(VECTOR_DIR.glob("v*/*.json"))


def test_every_golden_stream_has_vectors() -> None:
    have = {p.relative_to(VECTOR_DIR).with_suffix("") for p in _vector_paths()}
    want = {s.relative_to(s.parents[1]).with_suffix("") for s in golden_streams()}
    assert want and want <= have, f"missing vectors: {sorted(want - have)}"


@pytest.mark.parametrize("path", _vector_paths(), ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_python_decoder_reproduces_the_vectors(path: Path) -> None:
    rec = json.loads(path.read_text())
    data = (VECTOR_DIR.parent / rec["stream"]).read_bytes()
    blob = np.fromfile(path.with_suffix(".f32"), dtype="<f4")
    checked = 0
    for pre in rec["prefixes"]:
        prefix = data[: pre["bytes"]]
        if "error" in pre:
            with pytest.raises(FormatError):
                decode(prefix)
            continue
        for d in pre["decodes"]:
            anim = decode(prefix, levels=d["levels"], full_rate=d["full_rate"])
            assert anim.positions.shape == (d["frames"], d["vertices"], 3)
            assert anim.fps == pytest.approx(d["fps"], rel=1e-12)
            assert len(anim.faces.sizes) == rec["faces"]["faces"]
            want = blob[d["offset"] : d["offset"] + d["count"]]
            tol = rec["tolerance"] * max(d["bbox_diagonal"], 1e-30)
            np.testing.assert_allclose(anim.positions.reshape(-1), want, rtol=0, atol=tol)
            checked += 1
    assert checked > 0


REAL = [
    # (sequence, encoder options): a basis stream, a plain wavelet one, several segments
    ("walking-cat", ["--kg", "0.1"]),
    ("horse-collapse", ["--kg", "0.05", "--iid"]),
    ("chicken-crossing", ["--kg", "0.3", "--segment-frames", "48"]),
]


@needs_node
@pytest.mark.skipif(not DATA.is_dir(), reason=f"real data {DATA} is absent")
def test_real_sequences_every_prefix(tmp_path: Path) -> None:
    """Real sequences encoded by the Python CLI; the Node decode of every prefix (every
    level, full rate) equals the Python decode within 1e-6 of the bounding-box diagonal."""
    done = 0
    for name, options in REAL:
        if not (DATA / name).is_dir():
            continue
        stream = tmp_path / f"{name}.mwv"
        subprocess.run(
            [sys.executable, "-m", "codec.cli", "encode", str(DATA / name), str(stream), *options],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        write_vectors(stream, tmp_path, stream.name)
        done += 1
    if not done:
        pytest.skip(f"none of {[n for n, _ in REAL]} in {DATA}")
    _node(["test/real.test.js"], env={"MESHWAVE_REAL_VECTORS": str(tmp_path)})
