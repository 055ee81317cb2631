// StreamDecoder (pieces of any size, events, positions per segment, basis) and the worker.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { Worker } from 'node:worker_threads';
import { decode, StreamDecoder, FormatError } from '../src/decoder/index.js';
import { goldenStreams, prng } from './streams.js';

const STREAMS = goldenStreams();

test('StreamDecoder: byte by byte and in random pieces, events in order, same positions as decode()', () => {
  for (const { name, data } of STREAMS) {
    const whole = decode(data, { fullRate: true });
    for (const piece of [1, 0]) {
      const sd = new StreamDecoder();
      const rnd = prng(data.length + piece);
      /** @type {string[]} */
      const seen = [];
      for (let i = 0; i < data.length;) {
        const n = piece || 1 + rnd(64);
        for (const e of sd.push(data.subarray(i, i + n))) {
          seen.push(e.type === 'unit' ? `unit ${e.segment}.${e.level}` : e.type === 'layer' ? `layer ${e.segment}.${e.layer}` : e.type);
          if (e.type === 'connectivity') assert.deepEqual(e.indices, whole.indices, name);
        }
        i += n;
      }
      assert.equal(seen[0], 'header');
      assert.equal(seen[1], 'connectivity');
      const N = /** @type {import('../src/decoder/stream.js').StreamHeader} */ (sd.header).levels;
      // v1.0 / v1.1: a unit event per LF / DETAIL chunk; v1.2: a layer event per LAYER chunk
      const layered = (sd.header?.version[1] ?? 0) >= 2;
      const units = sd.segments.flatMap((s) => (layered
        ? Array.from({ length: s.layers }, (_, j) => `layer ${s.index}.${j}`)
        : Array.from({ length: N + 1 }, (_, k) => `unit ${s.index}.${k}`)));
      assert.deepEqual(seen.slice(2), units, name);
      assert.ok(sd.done, name);
      let o = 0;
      for (const s of sd.segments) {
        assert.equal(s.levelsAvailable, N);
        const p = sd.positions(s.index, { fullRate: true });
        assert.equal(p.frames, s.frames);
        assert.deepEqual(p.positions, whole.positions.subarray(o, o + p.positions.length), name);
        o += p.positions.length;
        const low = sd.positions(s.index, { levels: 0 });
        assert.equal(low.frames, Math.ceil(s.frames / 2 ** N));
        assert.equal(low.fps, whole.fps / 2 ** N);
      }
    }
  }
});

test('StreamDecoder: a unit is usable as soon as it arrives; asking for more levels is a FormatError', () => {
  for (const { name, data } of STREAMS) {
    const sd = new StreamDecoder();
    let units = 0;
    for (let i = 0; i < data.length; i += 16) {
      for (const e of sd.push(data.subarray(i, i + 16))) {
        if (e.type !== 'unit' && e.type !== 'layer') continue;
        units++;
        const p = sd.positions(e.segment, { fullRate: true });
        assert.equal(p.frames, sd.segments[e.segment].frames, name);
        const more = sd.segments[e.segment].levelsAvailable + 1; // (a v1.2 basis segment has all N)
        assert.throws(() => sd.positions(e.segment, { levels: more }), more <= (sd.header?.levels ?? 0) ? FormatError : RangeError);
      }
    }
    assert.ok(units > 0);
  }
});

test('basis(): null for plain segments; for basis segments, mean + fields x coefficients = positions', () => {
  let basisSegments = 0;
  for (const { name, data } of STREAMS) {
    const sd = new StreamDecoder();
    sd.push(data);
    for (const s of sd.segments) {
      const b = sd.basis(s.index);
      if (!s.basis) {
        assert.equal(b, null, name);
        continue;
      }
      if (!b) continue; // residual bands present: CPU synthesis only
      basisSegments++;
      const V = /** @type {import('../src/decoder/stream.js').StreamHeader} */ (sd.header).vertices;
      const R = b.components + 1;
      assert.equal(b.fields.length, R * V);
      for (const opts of [{ fullRate: true }, { levels: 0 }]) {
        const p = sd.positions(s.index, opts);
        const coef = b.coefficients(opts);
        assert.equal(coef.length, p.frames * 3 * R);
        for (let t = 0; t < p.frames; t++) {
          for (let v = 0; v < V; v++) {
            for (let c = 0; c < 3; c++) {
              let x = b.mean[3 * v + c];
              for (let k = 0; k < R; k++) x += coef[(t * 3 + c) * R + k] * b.fields[k * V + v];
              assert.ok(Math.abs(x - p.positions[(t * V + v) * 3 + c]) < 1e-5, `${name} t ${t} v ${v}`);
            }
          }
        }
      }
    }
  }
  assert.ok(basisSegments > 0, 'a golden stream has a pure basis segment');
});

test('worker: push in pieces, events posted back, positions transferred', async () => {
  const { name, data } = STREAMS[STREAMS.length - 1];
  const whole = decode(data, { fullRate: true });
  const w = new Worker(new URL('./worker-shim.js', import.meta.url));
  /** @type {any[]} */
  const got = [];
  /** @type {(v?: any) => void} */
  let wake = () => {};
  w.on('message', (m) => {
    got.push(m);
    wake();
  });
  const until = async (/** @type {(m: any) => boolean} */ pred) => {
    while (!got.some(pred)) await new Promise((r) => (wake = r));
    return got.find(pred);
  };
  try {
    for (let i = 0; i < data.length; i += 300) w.postMessage({ type: 'push', bytes: data.slice(i, i + 300) });
    await until((m) => m.type === 'pushed' && m.bytes === data.length);
    assert.ok(got.find((m) => m.type === 'header'));
    assert.ok(got.find((m) => m.type === 'connectivity').indices instanceof Uint32Array);
    const nseg = got.filter((m) => (m.type === 'unit' && m.level === 0) || (m.type === 'layer' && m.layer === 0)).length;
    let o = 0;
    for (let s = 0; s < nseg; s++) {
      w.postMessage({ type: 'positions', segment: s, fullRate: true, id: s });
      const r = await until((m) => m.type === 'positions' && m.id === s);
      assert.ok(r.positions instanceof Float32Array, name);
      assert.deepEqual(r.positions, whole.positions.subarray(o, o + r.positions.length));
      o += r.positions.length;
    }
    assert.equal(o, whole.positions.length);
    // basis data of every segment: null for plain ones, arrays for a pure-basis one
    let basis = 0;
    for (let s = 0; s < nseg; s++) {
      w.postMessage({ type: 'basis', segment: s, fullRate: true, id: `b${s}` });
      const r = await until((m) => m.type === 'basis' && m.id === `b${s}`);
      if (r.basis) {
        basis++;
        assert.ok(r.basis.fields instanceof Float32Array && r.basis.coefficients instanceof Float32Array);
        assert.equal(r.basis.fields.length, (r.basis.components + 1) * whole.vertices);
      }
    }
    assert.ok(basis > 0, `${name} has a pure-basis segment`);
    w.postMessage({ type: 'positions', segment: 99, id: 'bad' });
    const err = await until((m) => m.type === 'error' && m.id === 'bad');
    assert.equal(err.name, 'FormatError');
  } finally {
    await w.terminate();
  }
});
