"""Cross-check against three.js, a standard glTF viewer engine, run under node.

three.js (npm `three`, installed once into the cache outside the repo) loads each GLB, plays
its first animation with an AnimationMixer at given times and reports world-space vertex
positions (morphing and skinning applied). Our reader must bake the same positions, and a
GLB from our writer must play back our frames. Skips, saying why, without node/npm.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codec.io import read_animation, write_animation
from tests.fixtures_io import morph_gltf, node_module, skinned_gltf, triangle_animation

THREE = "three@0.170.0"
SCRIPT = """
import fs from 'fs';
import path from 'path';
import { pathToFileURL } from 'url';
const [threeDir, file, ...times] = process.argv.slice(2);
const url = (p) => pathToFileURL(path.join(threeDir, p)).href;
const THREE = await import(url('build/three.module.js'));
const { GLTFLoader } = await import(url('examples/jsm/loaders/GLTFLoader.js'));
const data = fs.readFileSync(file);
const ab = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
const gltf = await new Promise((res, rej) => new GLTFLoader().parse(ab, '', res, rej));
const mixer = new THREE.AnimationMixer(gltf.scene);
if (gltf.animations.length) mixer.clipAction(gltf.animations[0]).play();
const meshes = [];
gltf.scene.traverse(o => { if (o.isMesh) meshes.push(o); });
const out = [];
const v = new THREE.Vector3();
for (const t of times.map(Number)) {
  mixer.setTime(t);
  gltf.scene.updateMatrixWorld(true);
  const frame = [];
  for (const m of meshes) {
    if (m.isSkinnedMesh) m.skeleton.update();
    for (let i = 0; i < m.geometry.attributes.position.count; i++) {
      m.getVertexPosition(i, v);
      v.applyMatrix4(m.matrixWorld);
      frame.push([v.x, v.y, v.z]);
    }
  }
  out.push(frame);
}
console.log(JSON.stringify(out));
"""


@pytest.fixture(scope="module")
def three(tmp_path_factory) -> tuple[Path, Path]:
    module = node_module(THREE, "three")
    script = tmp_path_factory.mktemp("three") / "bake.mjs"
    script.write_text(SCRIPT)
    return module, script


def _three_positions(three: tuple[Path, Path], glb: Path, times: np.ndarray) -> np.ndarray:
    module, script = three
    r = subprocess.run(["node", str(script), str(module), str(glb), *map(repr, times.tolist())],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return np.array(json.loads(r.stdout), dtype=np.float64)


@pytest.mark.parametrize("interpolation", ["STEP", "LINEAR", "CUBICSPLINE"])
def test_morph_weights_match_threejs(three, tmp_path: Path, interpolation: str) -> None:
    keys = None
    if interpolation == "CUBICSPLINE":
        keys = np.array([[[0, 0], [0, 0], [2, 0]], [[0.5, 1], [1, 0], [-1, 1]],
                         [[0, 0], [0, 1], [0, 0]]], float)
    p = morph_gltf(tmp_path, interpolation, {"translation": [1, 2, 3]}, key_values=keys)
    ours = read_animation(p, fps=8)
    times = np.arange(ours.frames) / 8
    theirs = _three_positions(three, p, times[:-1])  # three.js loops: t = end shows frame 0
    np.testing.assert_allclose(ours.positions[:-1], theirs, atol=1e-5)


@pytest.mark.parametrize(("rot", "root"), [("LINEAR", "LINEAR"), ("CUBICSPLINE", "STEP"),
                                           ("STEP", "CUBICSPLINE")])
def test_skinning_matches_threejs(three, tmp_path: Path, rot: str, root: str) -> None:
    # three.js applies the skinned mesh node's bind-time transform, which the glTF spec says
    # to ignore; with an identity mesh node both agree
    p, _, _ = skinned_gltf(tmp_path, rot, root, mesh_translation=0.0)
    ours = read_animation(p, fps=10)
    times = np.arange(ours.frames) / 10
    theirs = _three_positions(three, p, times[:-1])  # (looping, as above)
    np.testing.assert_allclose(ours.positions[:-1], theirs, atol=1e-5)


def test_written_glb_plays_our_frames_in_threejs(three, tmp_path: Path) -> None:
    anim = triangle_animation(frames=6)  # no UVs: glTF vertices are our vertices
    write_animation(anim, tmp_path / "w.glb")
    times = np.arange(anim.frames - 1) / anim.fps
    mid = times + 0.5 / anim.fps
    theirs = _three_positions(three, tmp_path / "w.glb", np.concatenate([times, mid]))
    n = len(times)
    np.testing.assert_allclose(theirs[:n], anim.positions[:-1], atol=1e-5)
    halfway = 0.5 * (anim.positions[:-1] + anim.positions[1:])
    np.testing.assert_allclose(theirs[n:], halfway, atol=1e-5)
