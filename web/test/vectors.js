/**
 * Test-vector checks shared by the golden and the real-data tests: the JS decode of every
 * chunk-aligned prefix against the reference decoder's recorded output
 * (tests/golden/make_vectors.py): integers exactly, positions within `tolerance` times the
 * bounding-box diagonal.
 */
import assert from 'node:assert/strict';
import { createHash } from 'node:crypto';
import { readFileSync } from 'node:fs';
import { decode, FormatError } from '../src/decoder/index.js';

/**
 * @param {ArrayBufferView} a
 * @returns {string}
 */
function sha(a) {
  return createHash('sha256').update(new Uint8Array(a.buffer, a.byteOffset, a.byteLength)).digest('hex');
}

/**
 * Check one stream against its vector record.
 * @param {Uint8Array} data the stream
 * @param {string} jsonPath vector JSON (its .f32 beside it)
 * @returns {{decodes: number, prefixes: number, maxError: number}}
 */
export function checkVectors(data, jsonPath) {
  const rec = JSON.parse(readFileSync(jsonPath, 'utf8'));
  const blob = readFileSync(jsonPath.replace(/\.json$/, '.f32'));
  const expectedAll = new Float32Array(blob.buffer, blob.byteOffset, blob.byteLength / 4);
  assert.equal(data.length, rec.bytes, 'stream size');
  assert.equal(createHash('sha256').update(data).digest('hex'), rec.sha256, 'stream hash');
  let decodes = 0;
  let maxError = 0;
  for (const pre of rec.prefixes) {
    const prefix = data.subarray(0, pre.bytes);
    if (pre.error) {
      assert.throws(() => decode(prefix), FormatError, `prefix ${pre.bytes} must fail: ${pre.message}`);
      continue;
    }
    for (const d of pre.decodes) {
      const where = `${rec.stream} prefix ${pre.bytes} levels ${d.levels} fullRate ${d.full_rate}`;
      /** @type {{levels?: number, fullRate?: boolean}} */
      const opts = { fullRate: d.full_rate };
      if (d.levels !== null) opts.levels = d.levels;
      const out = decode(prefix, opts);
      assert.equal(out.frames, d.frames, `${where}: frames`);
      assert.equal(out.vertices, d.vertices, `${where}: vertices`);
      assert.ok(Math.abs(out.fps - d.fps) <= 1e-12 * d.fps, `${where}: fps ${out.fps} vs ${d.fps}`);
      assert.equal(out.positions.length, d.count, `${where}: positions`);
      assert.equal(out.faceSizes.length, rec.faces.faces, `${where}: faces`);
      assert.equal(sha(out.faceSizes), rec.faces.sha256_face_sizes, `${where}: face sizes`);
      assert.equal(sha(out.faceIndices), rec.faces.sha256_face_indices, `${where}: face indices`);
      assert.equal(sha(out.indices), rec.faces.sha256_triangles, `${where}: triangles`);
      const exp = expectedAll.subarray(d.offset, d.offset + d.count);
      const tol = rec.tolerance * Math.max(d.bbox_diagonal, 1e-30);
      let worst = 0;
      let at = -1;
      for (let i = 0; i < exp.length; i++) {
        const e = Math.abs(out.positions[i] - exp[i]);
        if (!(e <= worst)) {
          worst = e;
          at = i;
        }
      }
      assert.ok(worst <= tol, `${where}: position ${at} off by ${worst} (> ${tol}): ${out.positions[at]} vs ${exp[at]}`);
      maxError = Math.max(maxError, worst / Math.max(d.bbox_diagonal, 1e-30));
      decodes++;
    }
  }
  return { decodes, prefixes: rec.prefixes.length, maxError };
}
