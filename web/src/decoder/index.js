/**
 * meshwave `.mwv` decoder (docs/format.md): `decode(bytes)` and the incremental `StreamDecoder`.
 * ES module, typed arrays only; runs in Node >= 20, browsers and Web Workers.
 * @module
 */
import { FormatError } from './errors.js';
import { StreamDecoder, triangulate, frameRate } from './stream.js';
import { u32 } from './bytes.js';

export { FormatError, StreamDecoder, triangulate };

/**
 * @typedef {import('./stream.js').SegmentInfo} SegmentInfo
 * @typedef {import('./stream.js').StreamHeader} StreamHeader
 * @typedef {import('./stream.js').DecoderEvent} DecoderEvent
 */

/**
 * @typedef {object} DecodedAnimation
 * @property {[number, number]} version [major, minor]
 * @property {number} frames decoded frame count
 * @property {number} vertices V
 * @property {number} fps of the decoded frames
 * @property {number} levels detail levels applied (the common level of the segments)
 * @property {number} totalLevels N
 * @property {number} totalFrames T
 * @property {Uint32Array} faceSizes `(F,)`
 * @property {Uint32Array} faceIndices `(C,)` polygon corners, input order
 * @property {Uint32Array} indices fan-triangulated, 3 per triangle
 * @property {Float32Array} positions `(frames, V, 3)` frame-major
 * @property {SegmentInfo[]} segments the segments decoded
 */

/**
 * Decode a `.mwv` stream, or a prefix ending on a chunk boundary (at or after the first LF,
 * v1.2: the first LAYER 0).
 * levels: detail levels to apply (default: all present; for several segments, the smallest
 * number any decoded segment holds); fullRate: all frames of every decoded segment, the
 * missing finer details taken as zero. v1.2 (quality layers, §11.6): without `levels`, every
 * segment is decoded at full rate from all the layers it holds (`layers`: at most that many
 * of them). Throws FormatError on malformed input.
 * @param {Uint8Array} bytes
 * @param {{levels?: number, fullRate?: boolean, layers?: number}} [opts]
 * @returns {DecodedAnimation}
 */
export function decode(bytes, opts = {}) {
  framing(bytes);
  const sd = new StreamDecoder();
  if (opts.layers !== undefined) sd.setMaxLayers(opts.layers);
  sd.push(bytes);
  sd.finish();
  const h = /** @type {StreamHeader} */ (sd.header);
  const faces = sd.faces;
  if (!faces) throw new FormatError('connectivity not decoded', 'CONNECTIVITY', 8);
  const segs = sd.segments.filter((s) => s.levelsAvailable >= 0);
  let common = h.levels;
  for (const s of segs) common = Math.min(common, s.levelsAvailable);
  const k = opts.levels ?? common;
  if (!(Number.isInteger(k) && k >= 0 && k <= h.levels)) throw new RangeError(`levels must lie in [0, ${h.levels}], got ${k}`);
  // v1.2 without levels: every segment at full rate with all its layers (§11.6)
  const layered = h.version[1] >= 2 && opts.levels === undefined;
  const fullRate = layered || !!opts.fullRate;
  /** @type {Float32Array[]} */
  const parts = [];
  let frames = 0;
  for (const s of segs) {
    // every segment at the common level k, also at full rate (as the reference decoder;
    // StreamDecoder.positions synthesizes one segment with all its details)
    const r = sd.positions(s.index, layered ? { fullRate } : { fullRate, levels: k });
    parts.push(r.positions);
    frames += r.frames;
  }
  let positions;
  if (parts.length === 1) positions = parts[0];
  else {
    positions = new Float32Array(frames * 3 * h.vertices);
    let o = 0;
    for (const p of parts) {
      positions.set(p, o);
      o += p.length;
    }
  }
  return {
    version: h.version,
    frames,
    vertices: h.vertices,
    fps: frameRate(h, k, fullRate),
    levels: layered ? common : k,
    totalLevels: h.levels,
    totalFrames: h.frames,
    faceSizes: faces.sizes,
    faceIndices: faces.indices,
    indices: faces.triangles,
    positions,
    segments: segs.map((s) => ({ ...s })),
  };
}

/**
 * Reject a stream whose chunks do not tile the bytes (a partial chunk or garbage at the end)
 * before decoding anything (the CRCs and the order are checked as the chunks are read).
 * @param {Uint8Array} b
 */
function framing(b) {
  let pos = 8;
  let i = 0;
  while (pos < b.length) {
    if (pos + 8 > b.length) throw new FormatError('truncated chunk header', `#${i}`, pos);
    const len = u32(b, pos + 4);
    if (pos + 12 + len > b.length) throw new FormatError(`chunk claims ${len} payload bytes, only ${b.length - pos - 8} remain`, `#${i}`, pos);
    pos += 12 + len;
    i++;
  }
}
