/**
 * The decoder's fuzz harness: one input in, its outcome out, and what must hold for any input.
 *
 * `check(data)` decodes `data` with its chunk CRCs recomputed (so that mutations reach the
 * payload decoders, as tests/fuzz/targets.py does for Python), whole (`decode`) and pushed in
 * pieces through `StreamDecoder`, and returns 'ok' or 'FormatError'. It throws a `Finding` when:
 * - anything but a FormatError is thrown (TypeError, RangeError, ...), or a FormatError's
 *   message does not name its chunk and byte offset;
 * - a decoded result is malformed (sizes, non-finite positions, face indices out of range);
 * - the whole and the incremental decode disagree (one fails, or other positions);
 * - one typed-array allocation exceeds `allocBound(data.length)` bytes, or all of an input's
 *   allocations together exceed 8 times it. The bound follows docs/format.md §3 / §10.1
 *   (`T * V <= 2^14 * size + 2^22` vertex-frames): one float64 (T, V, 3) array, 24 bytes per
 *   vertex-frame. (Time is bounded by the caller: web/fuzz/fuzz.js runs the harness in a
 *   worker thread and stops it when one input takes longer than its time bound.)
 * `installAllocationCounter()` must run before the decoder allocates (it replaces the global
 * typed-array constructors with counting subclasses; importing the decoder allocates nothing).
 * @module
 */
import { crc32 } from '../src/decoder/bytes.js';

/** A broken invariant of the decoder (not a FormatError). */
export class Finding extends Error {
  /**
   * @param {string} kind 'exception' | 'malformed' | 'mismatch' | 'allocation' | 'hang' | 'oom'
   * @param {string} message
   */
  constructor(kind, message) {
    super(`${kind}: ${message}`);
    this.name = 'Finding';
    this.kind = kind;
  }
}

/**
 * Largest single typed-array allocation (bytes) allowed for an input of `n` bytes.
 * @param {number} n
 * @returns {number}
 */
export function allocBound(n) {
  return 24 * (2 ** 14 * n + 2 ** 22);
}

export const alloc = { bytes: 0, max: 0, limit: Infinity, total: Infinity };

const TYPED = ['Int8Array', 'Uint8Array', 'Uint8ClampedArray', 'Int16Array', 'Uint16Array', 'Int32Array',
  'Uint32Array', 'Float32Array', 'Float64Array', 'BigInt64Array', 'BigUint64Array'];
let installed = false;

/** Count (and bound) every typed array the decoder makes from a length or a copy. */
export function installAllocationCounter() {
  if (installed) return;
  installed = true;
  const g = /** @type {any} */ (globalThis);
  for (const name of TYPED) {
    const Base = g[name];
    const size = Base.BYTES_PER_ELEMENT;
    const Counted = class extends Base {
      /** @param {any[]} args */
      constructor(...args) {
        const a = args[0];
        let n = 0;
        if (typeof a === 'number') n = a;
        else if (a && typeof a === 'object' && !(a instanceof ArrayBuffer) && !(a instanceof SharedArrayBuffer)) n = a.length ?? 0;
        if (n > 0) note(n * size, name);
        super(...args);
      }
    };
    Object.defineProperty(Counted, 'name', { value: name });
    g[name] = Counted;
  }
}

/**
 * @param {number} bytes
 * @param {string} what
 */
function note(bytes, what) {
  alloc.bytes += bytes;
  if (bytes > alloc.max) alloc.max = bytes;
  if (bytes > alloc.limit) throw new Finding('allocation', `one ${what} of ${bytes} bytes (bound ${alloc.limit})`);
  if (alloc.bytes > alloc.total) throw new Finding('allocation', `${alloc.bytes} bytes allocated in all (bound ${alloc.total})`);
}

/**
 * `data` with the CRC32 of every complete chunk recomputed (the framing read as it is).
 * @param {Uint8Array} data
 * @returns {Uint8Array}
 */
export function fixCrcs(data) {
  const b = data.slice();
  const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
  let pos = 8;
  while (pos + 8 <= b.length) {
    const len = dv.getUint32(pos + 4, true);
    const end = pos + 8 + len;
    if (end + 4 > b.length) break;
    dv.setUint32(end, crc32(b, pos, end), true);
    pos = end + 4;
  }
  return b;
}

/**
 * Deterministic piece sizes for the incremental decode of an input of `n` bytes.
 * @param {Uint8Array} data
 * @returns {number[]}
 */
function pieces(data) {
  let h = 2166136261;
  for (let i = 0; i < data.length; i += 7) h = Math.imul(h ^ data[i], 16777619) >>> 0;
  const out = [];
  let left = data.length;
  while (left > 0) {
    h = Math.imul(h ^ (h >>> 13), 2654435761) >>> 0;
    const k = Math.min(left, 1 + (h % Math.max(1, Math.ceil(data.length / 3))));
    out.push(k);
    left -= k;
  }
  return out;
}

/**
 * @param {any} dec the decoder module (web/src/decoder/index.js)
 * @param {unknown} e
 * @param {string} how
 * @returns {string}
 */
function classify(dec, e, how) {
  if (e instanceof Finding) throw e;
  if (e instanceof dec.FormatError) {
    const fe = /** @type {{message: string, chunk: unknown, offset: unknown}} */ (e);
    if (!/\(chunk .+, byte offset -?\d+\)$/.test(fe.message)) throw new Finding('exception', `${how}: FormatError without chunk/offset: ${fe.message}`);
    if (typeof fe.chunk !== 'string' || !Number.isInteger(fe.offset)) throw new Finding('exception', `${how}: FormatError fields ${fe.chunk} ${fe.offset}`);
    return 'FormatError';
  }
  const err = /** @type {Error} */ (e);
  throw new Finding('exception', `${how}: ${err && err.stack ? err.stack.split('\n').slice(0, 6).join(' | ') : String(e)}`);
}

/**
 * @param {any} a a DecodedAnimation
 * @param {string} how
 */
function wellFormed(a, how) {
  const bad = (/** @type {string} */ m) => { throw new Finding('malformed', `${how}: ${m}`); };
  if (a.positions.length !== a.frames * a.vertices * 3) bad(`positions ${a.positions.length} != ${a.frames} x ${a.vertices} x 3`);
  for (let i = 0; i < a.positions.length; i++) if (!Number.isFinite(a.positions[i])) bad(`position ${i} is ${a.positions[i]}`);
  if (a.indices.length % 3) bad(`${a.indices.length} triangle indices`);
  for (let i = 0; i < a.faceIndices.length; i++) if (a.faceIndices[i] >= a.vertices) bad(`face index ${a.faceIndices[i]} >= ${a.vertices}`);
  for (let i = 0; i < a.indices.length; i++) if (a.indices[i] >= a.vertices) bad(`triangle index ${a.indices[i]} >= ${a.vertices}`);
}

/**
 * The decode of `bytes` pushed in pieces, as decode() would give it (one segment after another).
 * @param {any} dec
 * @param {Uint8Array} bytes
 * @returns {Float32Array}
 */
function incremental(dec, bytes) {
  const sd = new dec.StreamDecoder();
  let o = 0;
  for (const k of pieces(bytes)) {
    sd.push(bytes.subarray(o, o + k));
    o += k;
  }
  sd.finish();
  const h = sd.header;
  const segs = sd.segments.filter((/** @type {any} */ s) => s.levelsAvailable >= 0);
  let common = h.levels;
  for (const s of segs) common = Math.min(common, s.levelsAvailable);
  const layered = h.version[1] >= 2;
  const parts = segs.map((/** @type {any} */ s) => sd.positions(s.index, layered ? { fullRate: true } : { fullRate: false, levels: common }).positions);
  const out = new Float32Array(parts.reduce((/** @type {number} */ n, /** @type {Float32Array} */ p) => n + p.length, 0));
  let at = 0;
  for (const p of parts) {
    out.set(p, at);
    at += p.length;
  }
  return out;
}

/**
 * Run one input; 'ok' or 'FormatError', else a thrown Finding.
 * @param {any} dec the decoder module (web/src/decoder/index.js)
 * @param {Uint8Array} raw
 * @returns {string}
 */
export function check(dec, raw) {
  const data = fixCrcs(raw);
  alloc.bytes = 0;
  alloc.max = 0;
  alloc.limit = allocBound(data.length);
  alloc.total = 8 * alloc.limit;
  /** @type {any} */
  let whole = null;
  let got;
  try {
    whole = dec.decode(data);
    wellFormed(whole, 'decode');
    got = 'ok';
  } catch (e) {
    got = classify(dec, e, 'decode');
  }
  let inc = null;
  let got2;
  try {
    inc = incremental(dec, data);
    got2 = 'ok';
  } catch (e) {
    got2 = classify(dec, e, 'StreamDecoder');
  }
  if (got !== got2) throw new Finding('mismatch', `decode() gives ${got}, StreamDecoder in pieces ${got2}`);
  if (whole && inc) {
    if (whole.positions.length !== inc.length) throw new Finding('mismatch', `positions ${whole.positions.length} vs ${inc.length} in pieces`);
    for (let i = 0; i < inc.length; i++) {
      if (Math.fround(whole.positions[i]) !== inc[i]) throw new Finding('mismatch', `position ${i}: ${whole.positions[i]} vs ${inc[i]} in pieces`);
    }
  }
  return got;
}
