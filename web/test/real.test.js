// Streams encoded from ../shared/data by tests/test_web_decoder.py (which sets
// MESHWAVE_REAL_VECTORS to a folder of NAME.mwv + NAME.json + NAME.f32 written by
// tests/golden/make_vectors.py): every prefix, every level and full rate, against the Python
// decoder. Skipped when the variable is not set (run through pytest).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync, readdirSync } from 'node:fs';
import { join } from 'node:path';
import { checkVectors } from './vectors.js';
import { decode, StreamDecoder } from '../src/decoder/index.js';
import { prng } from './streams.js';

const dir = process.env.MESHWAVE_REAL_VECTORS;
const names = dir ? readdirSync(dir).filter((f) => f.endsWith('.mwv')).sort() : [];

test('real sequences were handed over', { skip: dir ? false : 'MESHWAVE_REAL_VECTORS not set (run by tests/test_web_decoder.py)' }, () => {
  assert.ok(names.length > 0, `no streams in ${dir}`);
});

for (const f of names) {
  const path = join(/** @type {string} */ (dir), f);
  test(`real ${f}: every prefix equals the Python decode`, () => {
    const data = new Uint8Array(readFileSync(path));
    const r = checkVectors(data, path.replace(/\.mwv$/, '.json'));
    assert.ok(r.decodes > 0);
    console.log(`${f}: ${r.decodes} decodes over ${r.prefixes} prefixes, max error ${r.maxError.toExponential(2)} of the bbox diagonal`);
  });
  test(`real ${f}: StreamDecoder fed in random pieces gives decode()'s positions`, () => {
    const data = new Uint8Array(readFileSync(path));
    const whole = decode(data, { fullRate: true });
    const sd = new StreamDecoder();
    const rnd = prng(data.length);
    const kinds = new Set();
    for (let i = 0; i < data.length;) {
      const n = 1 + rnd(4096);
      for (const e of sd.push(data.subarray(i, i + n))) kinds.add(e.type);
      i += n;
    }
    // a unit event per LF / DETAIL chunk (v1.0 / v1.1), a layer event per LAYER chunk (v1.2)
    const units = (sd.header?.version[1] ?? 0) >= 2 ? 'layer' : 'unit';
    assert.deepEqual([...kinds].sort(), ['connectivity', 'header', units]);
    assert.ok(sd.done);
    let o = 0;
    for (const s of sd.segments) {
      const p = sd.positions(s.index, { fullRate: true });
      assert.equal(p.firstFrame, s.firstFrame);
      assert.deepEqual(p.positions, whole.positions.subarray(o, o + p.positions.length));
      o += p.positions.length;
      const b = sd.basis(s.index);
      if (b) {
        // the GPU path's data reproduces the positions: mean + sum_k coef * field
        const coef = b.coefficients({ fullRate: true });
        const V = whole.vertices;
        const R = b.components + 1;
        let worst = 0;
        for (let t = 0; t < p.frames; t += Math.max(1, p.frames >> 3)) {
          for (let v = 0; v < V; v += 7) {
            for (let c = 0; c < 3; c++) {
              let x = b.mean[3 * v + c];
              for (let k = 0; k < R; k++) x += coef[(t * 3 + c) * R + k] * b.fields[k * V + v];
              worst = Math.max(worst, Math.abs(x - p.positions[(t * V + v) * 3 + c]));
            }
          }
        }
        assert.ok(worst < 1e-4, `basis reconstruction off by ${worst}`);
      }
    }
    assert.equal(o, whole.positions.length);
  });
}
