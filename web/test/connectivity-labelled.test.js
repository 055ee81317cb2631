// LABELLED connectivity (docs/format.md §7.7, format 1.3): the JS decoder against the Python
// decoder's faces (tests/golden/vectors/connectivity-labelled, written by
// tests/golden/make_vectors.py; plus the folder MESHWAVE_LABELLED_VECTORS names, where
// tests/test_connectivity_labels.py puts the real meshes and mutated payloads), and bad bytes:
// every truncation is a FormatError naming the offset, every bit flip a FormatError or valid faces.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readdirSync, readFileSync, existsSync } from 'node:fs';
import { join, dirname } from 'node:path';
import { fileURLToPath } from 'node:url';
import { decodeConnectivity } from '../src/decoder/connectivity.js';
import { FormatError } from '../src/decoder/errors.js';

const HERE = dirname(fileURLToPath(import.meta.url));
const COMMITTED = join(HERE, '..', '..', 'tests', 'golden', 'vectors', 'connectivity-labelled');

/**
 * @param {string} dir
 * @returns {{name: string, payload: Uint8Array, rec: {vertices: number, faces: number, corners: number, sizes: number[] | null, indices: number[] | null}}[]}
 */
function load(dir) {
  if (!existsSync(dir)) return [];
  return readdirSync(dir)
    .filter((f) => f.endsWith('.json'))
    .sort()
    .map((f) => {
      const name = f.slice(0, -5);
      return {
        name,
        payload: new Uint8Array(readFileSync(join(dir, `${name}.bin`))),
        rec: JSON.parse(readFileSync(join(dir, f), 'utf8')),
      };
    });
}

const VECTORS = load(COMMITTED);

/**
 * 'ok' for valid faces of the declared shape, 'error' for a FormatError naming the offset.
 * @param {Uint8Array} p
 * @param {{vertices: number, faces: number, corners: number}} rec
 * @param {string} what
 * @returns {string}
 */
function outcome(p, rec, what) {
  const t0 = performance.now();
  try {
    const f = decodeConnectivity(p, rec.vertices, rec.faces, rec.corners);
    assert.equal(f.sizes.length, rec.faces, what);
    assert.equal(f.indices.length, rec.corners, what);
    for (const x of f.indices) assert.ok(x < rec.vertices, what);
    return 'ok';
  } catch (e) {
    if (e instanceof FormatError) {
      assert.match(e.message, /byte offset \d+/, `${what}: names the offset`);
      return 'error';
    }
    throw new Error(`${what}: ${/** @type {Error} */ (e).stack}`);
  } finally {
    assert.ok(performance.now() - t0 < 5000, `${what}: too slow`);
  }
}

test('committed LABELLED vectors exist', () => {
  assert.ok(VECTORS.length >= 4, `vectors in ${COMMITTED}`);
  for (const { payload } of VECTORS) assert.equal(payload[0], 3, 'method byte LABELLED');
});

test("the JS decoder gives the Python decoder's faces", () => {
  const extra = process.env.MESHWAVE_LABELLED_VECTORS ? load(process.env.MESHWAVE_LABELLED_VECTORS) : [];
  for (const { name, payload, rec } of [...VECTORS, ...extra]) {
    if (rec.sizes === null) {
      assert.equal(outcome(payload, rec, name), 'error', `${name}: the Python decoder rejects it`);
      continue;
    }
    const f = decodeConnectivity(payload, rec.vertices, rec.faces, rec.corners);
    assert.deepEqual(Array.from(f.sizes), rec.sizes, `${name}: sizes`);
    assert.deepEqual(Array.from(f.indices), rec.indices, `${name}: indices`);
  }
});

test('every truncation of a LABELLED payload is a FormatError', () => {
  for (const { name, payload, rec } of VECTORS) {
    for (let n = 0; n < payload.length; n++) {
      assert.equal(outcome(payload.subarray(0, n), rec, `${name}[:${n}]`), 'error', `${name}[:${n}]`);
    }
  }
});

test('every bit flip of a LABELLED payload: FormatError or valid faces', () => {
  for (const { name, payload, rec } of VECTORS) {
    const bad = payload.slice();
    for (let i = 0; i < bad.length; i++) {
      for (let b = 0; b < 8; b++) {
        bad[i] ^= 1 << b;
        outcome(bad, rec, `${name} flip ${i}.${b}`);
        bad[i] ^= 1 << b;
      }
    }
  }
});

test('wrong counts, flags and a non-TRAVERSAL inner payload are FormatErrors', () => {
  const { payload, rec } = VECTORS[0];
  assert.equal(outcome(payload, { ...rec, faces: rec.faces + 1, corners: rec.corners + 3 }, 'F+1'), 'error');
  assert.throws(() => decodeConnectivity(payload, rec.vertices, 2 ** 28, 2 ** 30), /cannot come from/);
  const flags = payload.slice();
  flags[1] = 1;
  assert.throws(() => decodeConnectivity(flags, rec.vertices, rec.faces, rec.corners), /flags/);
  const inner = payload.slice();
  inner[3] = 1;
  assert.throws(() => decodeConnectivity(inner, rec.vertices, rec.faces, rec.corners), /not a TRAVERSAL payload/);
});
