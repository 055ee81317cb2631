// Format 1.2 overlapping segments (docs/format.md §10.9) in the JS decoder: StreamDecoder
// holds the previous segment's overlap frames and cross-fades, whatever the order segments
// are asked in; malformed overlap fields are FormatErrors naming SEGMENT s and the offset.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { decode, StreamDecoder, FormatError } from '../src/decoder/index.js';
import { crossfade } from '../src/decoder/stream.js';
import { GOLDEN, splitChunks, assemble } from './streams.js';

const DATA = new Uint8Array(readFileSync(join(GOLDEN, 'v1.2', 'overlap-tube-s16-o4-kg1.mwv')));
const O = 4;

/** @param {Uint8Array} data */
function pushed(data) {
  const sd = new StreamDecoder();
  for (let i = 0; i < data.length; i += 37) sd.push(data.subarray(i, i + 37));
  return sd;
}

test('overlap golden: segments list their overlap; per-segment positions concatenate to decode()', () => {
  const sd = pushed(DATA);
  assert.deepEqual(sd.segments.map((s) => [s.firstFrame, s.frames, s.overlap]), [[0, 16, O], [16, 16, O], [32, 28, 0]]);
  const N = /** @type {any} */ (sd.header).levels;
  for (const opts of [{ fullRate: true }, { levels: N }, { levels: 1 }, { levels: 0, fullRate: true }]) {
    const whole = decode(DATA, opts);
    const W = 3 * whole.vertices;
    let o = 0;
    for (const s of sd.segments) {
      const p = sd.positions(s.index, opts);
      const step = opts.fullRate ? 1 : 2 ** (N - (opts.levels ?? N));
      assert.equal(p.frames, Math.ceil(s.frames / step));
      assert.equal(p.positions.length, p.frames * W);
      assert.deepEqual(p.positions, whole.positions.subarray(o, o + p.positions.length));
      o += p.positions.length;
    }
    assert.equal(o, whole.positions.length);
  }
});

test('a segment asked for first (no held overlap frames) is cross-faded all the same', () => {
  const whole = decode(DATA, { fullRate: true });
  const W = 3 * whole.vertices;
  const sd = pushed(DATA);
  const p1 = sd.positions(1, { fullRate: true });
  assert.deepEqual(p1.positions, whole.positions.subarray(16 * W, 32 * W));
  const p0 = sd.positions(0, { fullRate: true });
  assert.deepEqual(p0.positions, whole.positions.subarray(0, 16 * W));
  const p2 = sd.positions(2, { levels: 1 }); // segment 1 held at full rate only: synthesized again
  const low = decode(DATA, { levels: 1 });
  assert.deepEqual(p2.positions, low.positions.subarray(low.positions.length - p2.positions.length));
});

test('crossfade: (1 - w) tail + w head, w = (j step + 1) / (O + 1), rounded to float32', () => {
  const tail = Float32Array.from([1, 2, 3, 10, 20, 30]); // two frames of one vertex
  const head = Float32Array.from([4, 5, 6, 40, 50, 60, 7, 8, 9]);
  crossfade(tail, head, 3, 2); // ceil(3 / 2) = 2 frames, at offsets 0 and 2
  const w0 = 1 / 4;
  const w1 = 3 / 4;
  assert.deepEqual(Array.from(head), [
    Math.fround((1 - w0) * 1 + w0 * 4), Math.fround((1 - w0) * 2 + w0 * 5), Math.fround((1 - w0) * 3 + w0 * 6),
    Math.fround((1 - w1) * 10 + w1 * 40), Math.fround((1 - w1) * 20 + w1 * 50), Math.fround((1 - w1) * 30 + w1 * 60),
    7, 8, 9,
  ]);
});

/**
 * The golden with bytes of segment `seg`'s SEGMENT payload replaced.
 * @param {number} seg
 * @param {number} at payload offset
 * @param {number[]} bytes
 * @param {number} [minor] file header minor version
 */
function withSegmentBytes(seg, at, bytes, minor) {
  const { head, chunks } = splitChunks(DATA);
  let n = 0;
  let offset = 8;
  let where = -1;
  for (const c of chunks) {
    if (c.type === 5) {
      if (n === seg) {
        c.payload.set(bytes, at);
        where = offset;
      }
      n++;
    }
    offset += 12 + c.payload.length;
  }
  if (minor !== undefined) head[5] = minor;
  return { data: assemble(head, chunks), chunkAt: where };
}

test('bad overlap fields are FormatErrors naming the SEGMENT chunk and the byte offset', () => {
  for (const [seg, at, bytes, minor, re] of /** @type {[number, number, number[], number|undefined, RegExp][]} */ ([
    [2, 14, [4, 0], undefined, /last segment/],
    [0, 14, [16, 0], undefined, /not below the segment length 16/],
    [1, 14, [0, 1], undefined, /not below the segment length/],
    [0, 14, [4, 0], 1, /needs format 1\.2/],
    [0, 13, [1], undefined, /reserved/],
  ])) {
    const { data, chunkAt } = withSegmentBytes(seg, at, bytes, minor);
    assert.throws(() => decode(data), (e) => {
      assert.ok(e instanceof FormatError, String(e));
      assert.match(e.message, re);
      assert.equal(e.offset, chunkAt + (at === 14 ? 22 : 20), e.message);
      assert.match(String(e.chunk), new RegExp(`SEGMENT ${seg}`));
      return true;
    });
  }
});

test('basis(): no GPU data for a segment whose first frames are cross-faded', () => {
  const sd = pushed(DATA);
  for (const s of sd.segments) {
    if (s.index > 0 && sd.segments[s.index - 1].overlap) assert.equal(sd.basis(s.index), null);
  }
});
