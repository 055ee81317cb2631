// Bad bytes give a FormatError, never another exception, a hang or a huge allocation: the
// JS side of tests/test_container.py's mutation tests, over every golden stream.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { decode, FormatError, StreamDecoder } from '../src/decoder/index.js';
import { goldenStreams, splitChunks, assemble, prng } from './streams.js';

const STREAMS = goldenStreams();
const SLOW = 10000; // ms: any single decode of these small inputs must finish well within this (a loaded machine)

/**
 * Decode and classify: 'ok' (a well-formed result), or 'FormatError'; anything else fails.
 * @param {Uint8Array} data
 * @param {string} what
 * @returns {string}
 */
function outcome(data, what) {
  const t0 = performance.now();
  try {
    const a = decode(data);
    assert.equal(a.positions.length, a.frames * a.vertices * 3, `${what}: positions size`);
    for (let i = 0; i < a.positions.length; i++) assert.ok(Number.isFinite(a.positions[i]), `${what}: finite`);
    assert.equal(a.indices.length % 3, 0);
    for (let i = 0; i < a.faceIndices.length; i++) assert.ok(a.faceIndices[i] < a.vertices);
    return 'ok';
  } catch (e) {
    if (e instanceof FormatError) {
      assert.match(e.message, /chunk .*byte offset -?\d+/, `${what}: message names chunk and offset`);
      return 'FormatError';
    }
    throw new Error(`${what}: ${/** @type {Error} */ (e).stack}`);
  } finally {
    const ms = performance.now() - t0;
    assert.ok(ms < SLOW, `${what}: took ${ms.toFixed(0)} ms`);
  }
}

test('truncation at every byte: FormatError unless on a chunk boundary at or after the LF', () => {
  for (const { name, data } of STREAMS) {
    const { chunks } = splitChunks(data);
    const ends = new Set();
    let pos = 8;
    for (const c of chunks) ends.add((pos += 12 + c.payload.length));
    for (let n = 0; n < data.length; n++) {
      const got = outcome(data.subarray(0, n), `${name}[:${n}]`);
      if (!ends.has(n)) assert.equal(got, 'FormatError', `${name}[:${n}] is not chunk-aligned`);
    }
    assert.equal(outcome(data, name), 'ok');
  }
});

test('every single bit flip (CRCs left as they are) is a FormatError', () => {
  for (const { name, data } of STREAMS) {
    const bad = data.slice();
    for (let i = 0; i < data.length; i++) {
      for (let b = 0; b < 8; b++) {
        bad[i] ^= 1 << b;
        const got = outcome(bad, `${name} flip ${i}.${b}`);
        // the minor version byte: 1.2 and 1.3 share their layout (docs/format.md 9.1), so a
        // stream relabelled between them may decode (any other minor is refused)
        const relabelled = i === 5 && data[5] >= 2 && bad[5] >= 2 && bad[5] <= 3;
        if (!relabelled) assert.equal(got, 'FormatError', `${name}: flip of byte ${i} bit ${b}`);
        bad[i] ^= 1 << b;
      }
    }
  }
});

test('bit flips inside payloads with fixed CRCs: FormatError or a well-formed result', () => {
  let errors = 0;
  let decoded = 0;
  for (const { name, data } of STREAMS) {
    const { head, chunks } = splitChunks(data);
    for (let ci = 0; ci < chunks.length; ci++) {
      const p = chunks[ci].payload;
      const stride = Math.max(1, Math.floor(p.length / 40)); // ~40 places per chunk
      for (let i = 0; i < p.length; i += stride) {
        for (let b = i % 8; b < 8; b += 8) {
          const mutated = chunks.map((c, j) => (j === ci ? { ...c, payload: c.payload.slice() } : c));
          mutated[ci].payload[i] ^= 1 << b;
          if (outcome(assemble(head, mutated), `${name} chunk ${ci} byte ${i} bit ${b}`) === 'ok') decoded++;
          else errors++;
        }
      }
    }
  }
  assert.ok(errors > 0 && decoded > 0, `${errors} errors, ${decoded} decodes`);
});

test('random edits with fixed CRCs (set, xor, insert, delete, truncate, type/level)', () => {
  const rnd = prng(20261216);
  let errors = 0;
  for (const { name, data } of STREAMS) {
    const { head, chunks } = splitChunks(data);
    for (let round = 0; round < 150; round++) {
      const cs = chunks.map((c) => ({ ...c, payload: c.payload.slice() }));
      const edits = 1 + rnd(4);
      for (let e = 0; e < edits; e++) {
        const c = cs[rnd(cs.length)];
        const p = Array.from(c.payload);
        const i = rnd(p.length + 1);
        const byte = rnd(256);
        switch (rnd(6)) {
          case 0: if (i < p.length) p[i] = byte; break;
          case 1: if (i < p.length) p[i] ^= byte || 1; break;
          case 2: p.splice(i, 0, byte); break;
          case 3: if (i < p.length) p.splice(i, 1); break;
          case 4: p.length = i; break;
          default: if (byte % 2) c.level = byte % 6; else c.type = byte % 7;
        }
        c.payload = Uint8Array.from(p);
      }
      if (outcome(assemble(head, cs), `${name} round ${round}`) === 'FormatError') errors++;
    }
  }
  assert.ok(errors > 0);
});

/**
 * A stream with its HEADER fields changed (valid CRC).
 * @param {Uint8Array} data
 * @param {Record<string, number>} fields
 * @returns {Uint8Array}
 */
function withHeader(data, fields) {
  const { head, chunks } = splitChunks(data);
  const p = chunks[0].payload.slice();
  const dv = new DataView(p.buffer);
  const at = { frames: [0, 4], vertices: [4, 4], faces: [8, 4], corners: [12, 4], fps: [16, 8], scheme: [24, 1], levels: [25, 1], spatial: [26, 1], flags: [27, 1], segment: [28, 4] };
  for (const [k, v] of Object.entries(fields)) {
    const [o, w] = at[/** @type {keyof typeof at} */ (k)];
    if (w === 8) dv.setFloat64(o, v, true);
    else if (w === 4) dv.setUint32(o, v, true);
    else dv.setUint8(o, v);
  }
  chunks[0] = { ...chunks[0], payload: p };
  return assemble(head, chunks);
}

test('absurd and inconsistent header counts fail fast', () => {
  /** @type {Record<string, number>[]} */
  const cases = [
    { frames: 0 }, { vertices: 0 }, { faces: 1000 }, { fps: 0 }, { fps: -24 }, { fps: NaN }, { fps: Infinity },
    { scheme: 0 }, { scheme: 99 }, { levels: 25 }, { spatial: 7 }, { flags: 0x80 },
    { frames: 2 ** 31 }, { frames: 2 ** 32 - 1 }, { frames: 2 ** 24 }, { frames: 2 ** 24, levels: 24 },
    { vertices: 2 ** 26 }, { vertices: 2 ** 32 - 1 }, { faces: 2 ** 26, corners: 2 ** 28 }, { corners: 2 ** 28 },
    { vertices: 2 ** 20, frames: 2 ** 20 }, { corners: 2 ** 30 }, { faces: 1, corners: 2 },
  ];
  for (const { name, data } of STREAMS) {
    for (const f of cases) assert.equal(outcome(withHeader(data, f), `${name} ${JSON.stringify(f)}`), 'FormatError', `${name} ${JSON.stringify(f)}`);
    // count changes the chunks no longer match: an error or (rarely) another valid animation
    for (const f of /** @type {Record<string, number>[]} */ ([{ frames: 8 }, { frames: 10 }, { vertices: 25 }, { vertices: 27 }, { corners: 145 }, { levels: 1 }])) {
      outcome(withHeader(data, f), `${name} ${JSON.stringify(f)}`);
    }
    if (data[5] >= 1) {
      for (const f of /** @type {Record<string, number>[]} */ ([{ segment: 0 }, { segment: 3 }, { segment: 2 ** 32 - 1 }, { flags: 1 }])) {
        outcome(withHeader(data, f), `${name} ${JSON.stringify(f)}`);
      }
    }
  }
});

test('a tiny stream claiming 2^26 vertices x 2^24 frames is refused at once', () => {
  // HEADER(T, V, F=0, C=0, fps 10, [4,2], N, NONE), CONNECTIVITY RAW without faces, LF = band
  // header (FRAMES, K) + an empty residual stream.
  /**
   * @param {number} T
   * @param {number} V
   * @param {number} N
   * @param {number} K
   * @param {number} [mode] 0 FRAMES, 1 BASIS
   * @returns {Uint8Array}
   */
  const tiny = (T, V, N, K, mode = 0) => {
    const h = new Uint8Array(28);
    const dv = new DataView(h.buffer);
    dv.setUint32(0, T, true);
    dv.setUint32(4, V, true);
    dv.setFloat64(16, 10, true);
    h[24] = 3;
    h[25] = N;
    const lf = new Uint8Array(40);
    const lv = new DataView(lf.buffer);
    lf[0] = mode;
    lv.setUint32(4, K, true);
    for (let c = 0; c < 3; c++) lv.setFloat64(8 + 8 * c, 1, true);
    return assemble(Uint8Array.of(0x4d, 0x57, 0x56, 0x31, 1, 0, 0, 0), [
      { type: 1, level: 0, reserved: 0, payload: h },
      { type: 2, level: 0, reserved: 0, payload: Uint8Array.of(0, 0, 1) },
      { type: 3, level: 0, reserved: 0, payload: lf },
    ]);
  };
  // (a BASIS band with K = 0 codes nothing: only the size bounds stop a huge zero subband)
  for (const [T, V, N, K, mode] of [[1, 2 ** 26, 0, 1, 0], [2 ** 24, 2 ** 26, 24, 1, 0], [1, 2 ** 16, 0, 1, 0],
    [2 ** 12, 2 ** 12, 12, 1, 0], [2 ** 12, 2 ** 12, 0, 0, 1], [2 ** 24, 4096, 0, 0, 1], [2 ** 16, 4096, 2, 0, 1]]) {
    const data = tiny(T, V, N, K, mode);
    assert.ok(data.length < 200);
    assert.equal(outcome(data, `tiny ${T}x${V}`), 'FormatError', `tiny ${T} x ${V}`);
  }
  // and a well-formed tiny one decodes (zero positions)
  assert.equal(outcome(tiny(1, 5, 0, 1), 'tiny 1x5'), 'ok');
});

test('random bytes after a valid file header are a FormatError', () => {
  const rnd = prng(7);
  for (let round = 0; round < 2000; round++) {
    const n = rnd(300);
    const data = new Uint8Array(8 + n);
    data.set([0x4d, 0x57, 0x56, 0x31, 1, rnd(2), 0, 0]);
    for (let i = 8; i < data.length; i++) data[i] = rnd(256);
    assert.equal(outcome(data, `random ${round}`), 'FormatError');
  }
});

test('StreamDecoder: bad bytes pushed in pieces throw a FormatError, and keep throwing', () => {
  for (const { name, data } of STREAMS) {
    const bad = data.slice();
    bad[bad.length - 3] ^= 0x10; // the last chunk's CRC
    const sd = new StreamDecoder();
    let thrown = null;
    for (let i = 0; i < bad.length && !thrown; i += 7) {
      try {
        sd.push(bad.subarray(i, i + 7));
      } catch (e) {
        thrown = e;
      }
    }
    assert.ok(thrown instanceof FormatError, name);
    assert.throws(() => sd.push(new Uint8Array(1)), FormatError);
  }
});

test('v1.1: many tiny zero segments, each within its own bound, are refused by the bound on the frames present', () => {
  // T = 64 segments x 1024 frames, V = 4096, N = 0, S = 1024; every LF a BASIS band with K = 0
  const S = 1024;
  const n = 64;
  const V = 4096;
  const h = new Uint8Array(32);
  const dv = new DataView(h.buffer);
  dv.setUint32(0, S * n, true);
  dv.setUint32(4, V, true);
  dv.setFloat64(16, 30, true);
  h[24] = 3;
  h[25] = 0;
  dv.setUint32(28, S, true);
  /** @type {import('./streams.js').Chunk[]} */
  const chunks = [
    { type: 1, level: 0, reserved: 0, payload: h },
    { type: 2, level: 0, reserved: 0, payload: Uint8Array.of(0, 0, 1) },
  ];
  for (let s = 0; s < n; s++) {
    const seg = new Uint8Array(16);
    const sv = new DataView(seg.buffer);
    sv.setUint32(0, s, true);
    sv.setUint32(4, s * S, true);
    sv.setUint32(8, S, true);
    const lf = new Uint8Array(40);
    const lv = new DataView(lf.buffer);
    lf[0] = 1; // BASIS, K = 0: a zero band
    for (let c = 0; c < 3; c++) lv.setFloat64(8 + 8 * c, 1, true);
    chunks.push({ type: 5, level: 0, reserved: 0, payload: seg }, { type: 3, level: 0, reserved: 0, payload: lf });
  }
  const data = assemble(Uint8Array.of(0x4d, 0x57, 0x56, 0x31, 1, 1, 0, 0), chunks);
  assert.ok(data.length < 8000);
  assert.equal(outcome(data, 'tiny segments'), 'FormatError');
  // the first segment alone is a valid (zero) animation
  let end = 8;
  for (const c of chunks.slice(0, 4)) end += 12 + c.payload.length;
  const one = decode(data.subarray(0, end));
  assert.equal(one.frames, S);
  assert.ok(one.positions.every((x) => x === 0));
});
