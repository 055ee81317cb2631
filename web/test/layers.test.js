// Format 1.2 quality layers (docs/format.md §11) on streams re-layered here from the v1.1
// golden with plain-wavelet segments (a plain segment's BAND layers are its LF and DETAIL
// payloads, §11.3-§11.4): decodes equal the v1.1 decodes, events per layer, the order rules.
// The BASIS layers are checked by the v1.2 goldens (golden.test.js).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { decode, FormatError, StreamDecoder } from '../src/decoder/index.js';
import { GOLDEN, splitChunks, assemble } from './streams.js';

const SEGMENTED = new Uint8Array(readFileSync(join(GOLDEN, 'v1.1', 'tube-segments-s16-kg1.mwv')));
const LF = 3;
const DETAIL = 4;
const SEGMENT = 5;
const LAYER = 6;

/**
 * A LAYER payload: kind, n, flags 0, kg, body.
 * @param {number} kind
 * @param {number} n
 * @param {number} kg
 * @param {Uint8Array} body
 * @returns {Uint8Array}
 */
function layerPayload(kind, n, kg, body) {
  const p = new Uint8Array(12 + body.length);
  p[0] = kind;
  p[1] = n;
  new DataView(p.buffer).setFloat64(4, kg, true);
  p.set(body, 12);
  return p;
}

/**
 * The first `segments` (plain) segments of the v1.1 golden as a v1.2 stream: LF / DETAIL k
 * chunks become LAYER k chunks (BAND, n = N + 1, KG 10 / (k + 1)). Segments 0 and 1 of the
 * golden are plain wavelet; its HEADER's T is kept (a prefix of the segments).
 * @param {number} segments
 * @returns {{data: Uint8Array, chunks: import('./streams.js').Chunk[], head: Uint8Array}}
 */
function relayered(segments) {
  const { head, chunks } = splitChunks(SEGMENTED);
  const h = head.slice();
  h[5] = 2;
  const out = [];
  let seg = -1;
  for (const c of chunks) {
    if (c.type === SEGMENT) {
      seg++;
      if (seg >= segments) break;
      assert.equal(c.payload[12] & 1, 0, 'segment must be plain wavelet');
      out.push(c);
    } else if (c.type === LF || c.type === DETAIL) {
      out.push({ type: LAYER, level: c.level, reserved: 0, payload: layerPayload(0, 5, 10 / (c.level + 1), c.payload) });
    } else out.push(c);
  }
  return { data: assemble(h, out), chunks: out, head: h };
}

/**
 * The v1.1 golden's bytes up to the end of segment `s`'s unit `k` (k = 0: its LF).
 * @param {number} s
 * @param {number} k
 * @returns {Uint8Array}
 */
function v11Prefix(s, k) {
  const { chunks } = splitChunks(SEGMENTED);
  let pos = 8;
  let seg = -1;
  for (const c of chunks) {
    pos += 12 + c.payload.length;
    if (c.type === SEGMENT) seg++;
    if (seg === s && (c.type === LF || c.type === DETAIL) && c.level === k) return SEGMENTED.subarray(0, pos);
  }
  throw new Error('no such unit');
}

/**
 * @param {Float32Array} a
 * @param {Float32Array} b
 * @param {string} what
 */
function sameFloats(a, b, what) {
  assert.equal(a.length, b.length, `${what}: length`);
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) assert.fail(`${what}: value ${i} ${a[i]} != ${b[i]}`);
}

test('a v1.2 stream of BAND layers decodes as its v1.1 form, every layer prefix', () => {
  const { data, chunks, head } = relayered(2);
  const whole = decode(data);
  const ref = decode(v11Prefix(1, 4), { fullRate: true });
  assert.deepEqual(whole.version, [1, 2]);
  assert.equal(whole.frames, 32);
  assert.equal(whole.fps, 24);
  sameFloats(whole.positions, ref.positions, 'whole');
  const W = 3 * whole.vertices;
  // segment 1 with layers 0..j: segment 0 complete, segment 1 at j details, full rate
  for (let j = 0; j <= 4; j++) {
    const n = chunks.findIndex((c) => c.type === SEGMENT && c.payload[0] === 1) + 2 + j;
    const got = decode(assemble(head, chunks.slice(0, n)));
    assert.equal(got.frames, 32);
    sameFloats(got.positions.subarray(0, 16 * W), ref.positions.subarray(0, 16 * W), `prefix j=${j}, segment 0`);
    const seg1 = decode(v11Prefix(1, j), { fullRate: true });
    sameFloats(got.positions.subarray(16 * W), seg1.positions.subarray(16 * W), `prefix j=${j}, segment 1`);
  }
  // layers=K: at most K layers of every segment; levels=k: the lower frame rate
  const two = decode(data, { layers: 2 });
  sameFloats(two.positions, decode(v11Prefix(1, 4), { levels: 1, fullRate: true }).positions, 'layers=2');
  const low = decode(data, { levels: 1 });
  assert.equal(low.frames, 4);
  sameFloats(low.positions, decode(v11Prefix(1, 4), { levels: 1 }).positions, 'levels=1');
});

test('StreamDecoder emits one layer event per LAYER chunk, with its KG', () => {
  const { data } = relayered(2);
  const sd = new StreamDecoder();
  const events = [];
  for (let i = 0; i < data.length; i += 97) events.push(...sd.push(data.subarray(i, i + 97)));
  const layers = events.filter((e) => e.type === 'layer');
  assert.equal(layers.length, 10);
  assert.deepEqual(layers.map((e) => e.type === 'layer' && [e.segment, e.layer, e.layers, e.kind]),
    [0, 1].flatMap((s) => [0, 1, 2, 3, 4].map((j) => [s, j, 5, 'band'])));
  const e4 = layers[4];
  assert.ok(e4.type === 'layer' && Math.abs(e4.kg - 2) < 1e-12);
  assert.ok(!sd.done); // segment 2 of 3 is not in this stream
  assert.deepEqual(sd.segments.map((s) => [s.layers, s.layersAvailable, s.levelsAvailable]), [[5, 5, 4], [5, 5, 4]]);
  // cut inside a chunk: the layers before it are decoded, nothing more
  const cut = new StreamDecoder();
  const at = layers[6].type === 'layer' ? layers[6].bytes - 5 : 0;
  const got = cut.push(data.subarray(0, at)).filter((e) => e.type === 'layer');
  assert.equal(got.length, 6);
  assert.equal(cut.segments[1].layersAvailable, 1);
});

/**
 * The FormatError of decoding `chunks` (re-framed), checked to name a chunk and an offset.
 * @param {Uint8Array} head
 * @param {import('./streams.js').Chunk[]} chunks
 * @param {RegExp} message
 */
function rejects(head, chunks, message) {
  const data = assemble(head, chunks);
  assert.throws(() => decode(data), (/** @type {unknown} */ e) => {
    assert.ok(e instanceof FormatError, String(e));
    assert.match(e.message, message);
    assert.match(e.message, /\(chunk .+, byte offset \d+\)$/);
    return true;
  });
}

test('v1.2 order and layer errors name the chunk and the offset', () => {
  const { chunks, head } = relayered(2);
  const s1 = chunks.findIndex((c) => c.type === SEGMENT && c.payload[0] === 1);
  const dup = [...chunks.slice(0, 4), chunks[3], ...chunks.slice(4)];
  rejects(head, dup, /LAYER 0 duplicated/);
  rejects(head, [...chunks.slice(0, 3), ...chunks.slice(4)], /LAYER 1 out of order/);
  rejects(head, [...chunks.slice(0, s1 - 1), ...chunks.slice(s1)], /LAYER 4 missing/);
  rejects(head, [...chunks.slice(0, 2), ...chunks.slice(3)], /LAYER chunk before the first SEGMENT/);
  rejects(head, [...chunks.slice(0, 3), chunks[s1], ...chunks.slice(s1 + 1)], /right after SEGMENT 0/);
  const lf = { ...chunks[3], type: LF, level: 0, payload: chunks[3].payload.slice(12) };
  rejects(head, [...chunks.slice(0, 3), lf, ...chunks.slice(4)], /LF chunk in a v1.2 stream/);
  const badCount = { ...chunks[4], payload: chunks[4].payload.slice() };
  badCount.payload[1] = 6;
  rejects(head, [...chunks.slice(0, 4), badCount, ...chunks.slice(5)], /layer count 6 differs/);
  const basisKind = { ...chunks[3], payload: chunks[3].payload.slice() };
  basisKind.payload[0] = 1;
  rejects(head, [...chunks.slice(0, 3), basisKind, ...chunks.slice(4)], /BAND layers only/);
  const flags = { ...chunks[3], payload: chunks[3].payload.slice() };
  flags.payload[2] = 1;
  rejects(head, [...chunks.slice(0, 3), flags, ...chunks.slice(4)], /layer flags/);
  const kg = { ...chunks[3], payload: chunks[3].payload.slice() };
  new DataView(kg.payload.buffer).setFloat64(4, NaN, true);
  rejects(head, [...chunks.slice(0, 3), kg, ...chunks.slice(4)], /layer KG/);
  const short = { ...chunks[3], payload: layerPayload(0, 4, 1, chunks[3].payload.slice(12)) };
  const shortAll = chunks.map((c) => (c.type === LAYER ? { ...c, payload: layerPayload(0, 4, 1, c.payload.slice(12)) } : c));
  rejects(head, [...chunks.slice(0, 3), short, ...chunks.slice(4)], /layer count 5 differs from layer 0's 4/);
  rejects(head, shortAll, /LAYER 4 beyond its segment's 4 layers/);
  // a LAYER chunk in a v1.1 stream
  const v11 = splitChunks(SEGMENTED);
  const withLayer = [...v11.chunks.slice(0, 4), { ...chunks[4] }, ...v11.chunks.slice(4)];
  rejects(v11.head, withLayer, /LAYER chunk in a v1.1 stream/);
});
