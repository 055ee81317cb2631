/**
 * The `.mwv` container (docs/format.md §2, §3, v1.1 segments, v1.2 quality layers and overlap) and the
 * incremental decoder.
 * @module
 */
import { FormatError } from './errors.js';
import { crc32, u16, u32, f64 } from './bytes.js';
import { decodeConnectivity } from './connectivity.js';
import { buildStencils, noPrediction } from './stencils.js';
import { parentActivity } from './residuals.js';
import { decodeBand, readBasis, readCoefs } from './band.js';
import { readLayerHeader, readBasisHeader, decodeBasisLayer, basisOfLayers, LAYER_BAND, LAYER_BASIS } from './layers.js';
import { subbandLengths, synthesize } from './lifting.js';
import { projectSimd } from './simd.js';

const MAGIC = [0x4d, 0x57, 0x56, 0x31];
const VERSION_MAJOR = 1;
const VERSION_MINOR = 3;
const HEADER = 1;
const CONNECTIVITY = 2;
const LF = 3;
const DETAIL = 4;
const SEGMENT = 5;
const LAYER = 6;
const TYPE_NAMES = ['', 'HEADER', 'CONNECTIVITY', 'LF', 'DETAIL', 'SEGMENT', 'LAYER'];
const SCHEMES = ['', '2,0', '2,2', '4,2', '6,2'];
const MAX_FRAMES = 2 ** 24;
const MAX_VERTICES = 2 ** 26;
const MAX_CORNERS = 2 ** 28;

/**
 * @typedef {object} StreamHeader
 * @property {[number, number]} version [major, minor]
 * @property {number} frames T
 * @property {number} vertices V
 * @property {number} faces F
 * @property {number} corners C
 * @property {number} fps
 * @property {number} schemeId 1..4
 * @property {string} scheme "2,0" | "2,2" | "4,2" | "6,2"
 * @property {number} levels N
 * @property {string} spatial "none" | "parallelogram"
 * @property {boolean} basis v1.0 HEADER basis flag (v1.1: false, see each segment)
 * @property {number} segmentLength S (v1.0: T)
 */

/**
 * @typedef {object} SegmentInfo
 * @property {number} index
 * @property {number} firstFrame
 * @property {number} frames T_s
 * @property {boolean} basis the segment carries a trajectory basis
 * @property {number} levelsAvailable detail levels at hand (-1: not even its LF; a v1.2 basis
 *   segment has every level from its layer 0 on)
 * @property {number} layers its quality layers n (v1.2; v1.0 / v1.1: N + 1, one per LF / DETAIL
 *   chunk; 0 until the first is read)
 * @property {number} layersAvailable layers (or LF / DETAIL chunks) decoded
 * @property {number} overlap O_s: frames of the next segment it also codes (§10.9)
 * @property {number[]} kg v1.2: the KG error (percent) each decoded layer records, else []
 */

/**
 * @typedef {{type: 'header', header: StreamHeader}
 *   | {type: 'connectivity', indices: Uint32Array, faceSizes: Uint32Array, faceIndices: Uint32Array}
 *   | {type: 'unit', segment: number, level: number}
 *   | {type: 'layer', segment: number, layer: number, layers: number, kind: 'band' | 'basis',
 *      kg: number, bytes: number}} DecoderEvent
 * (v1.0 / v1.1 give a `unit` event per LF / DETAIL chunk, v1.2 a `layer` event per LAYER
 * chunk; `bytes`: the stream bytes up to the end of that chunk.)
 */

/**
 * @typedef {object} SegmentState
 * @property {SegmentInfo} info
 * @property {number[]} lens subband lengths, LF then details
 * @property {(Float64Array|null)[]} bands decoded subbands `(n_b, 3V)`, null for a zero one
 * @property {boolean} zero every residual band so far is zero
 * @property {Uint8Array|null} act parent activity for the next band
 * @property {import('./band.js').BasisSection|null} basis
 * @property {Float64Array[]} coefs per band `(n_b, 3, K + 1)` basis coefficients
 * @property {number[]} bytes framed size of each LF / DETAIL / LAYER chunk decoded
 * @property {import('./layers.js').BasisLayers|null} layered v1.2 basis segment: its BASIS layers' state
 * @property {number} basisVersion how many times `basis` changed (once per BASIS layer in v1.2)
 * @property {boolean} stale v1.2: `basis` and `coefs` lag behind the BASIS layers decoded
 * @property {Map<string, Float32Array>} tails its decodes of the next segment's first O_s
 *   frames, by `${levels}:${fullRate}` (held for the next segment's cross-fade, §10.9)
 */

/**
 * The number of levels `min(N, ceil(log2 T))`.
 * @param {number} T
 * @param {number} N
 * @returns {number}
 */
function effectiveLevels(T, N) {
  let bits = 0;
  while (2 ** bits < T) bits++;
  return Math.min(N, bits);
}

/**
 * Fan triangulation of polygons (as codec Faces.triangulate).
 * @param {Uint32Array} sizes
 * @param {Uint32Array} indices
 * @returns {Uint32Array}
 */
export function triangulate(sizes, indices) {
  let n = 0;
  for (let f = 0; f < sizes.length; f++) n += sizes[f] - 2;
  const out = new Uint32Array(3 * n);
  let t = 0;
  let c = 0;
  for (let f = 0; f < sizes.length; f++) {
    for (let i = 0; i < sizes[f] - 2; i++) {
      out[t++] = indices[c];
      out[t++] = indices[c + i + 1];
      out[t++] = indices[c + i + 2];
    }
    c += sizes[f];
  }
  return out;
}

/**
 * @typedef {{key: string, payload: Uint8Array, sizes: Uint32Array, indices: Uint32Array,
 *   triangles: Uint32Array, stencils: import('./stencils.js').Stencils}} Mesh
 */

/** @type {Mesh[]} the last few meshes decoded (a client decodes prefix after prefix) */
const MESH_CACHE = [];
const MESH_CACHE_SIZE = 4;

/**
 * The cache key of a CONNECTIVITY payload's mesh (the payload bytes themselves are compared too).
 * @param {{vertices: number, faces: number, corners: number, spatial: string}} h
 * @param {number} length payload bytes
 * @returns {string}
 */
export function meshKey(h, length) {
  return `${h.vertices}:${h.faces}:${h.corners}:${h.spatial}:${length}`;
}

/**
 * Adds a mesh decoded elsewhere (e.g. a page's persistent cache of `StreamDecoder.mesh`) to
 * this JS context's cache, so that a stream with the same CONNECTIVITY payload skips decoding
 * it and building its stencils. Refused (false) unless every array has its type and length.
 * @param {Mesh} m
 * @returns {boolean}
 */
export function addMesh(m) {
  try {
    const [V, F, C] = m.key.split(':').map(Number);
    const st = m.stencils;
    const ok = m.payload instanceof Uint8Array && m.sizes instanceof Uint32Array && m.sizes.length === F
      && m.indices instanceof Uint32Array && m.indices.length === C && m.triangles instanceof Uint32Array
      && st.vertices === V && st.order instanceof Int32Array && st.order.length === V
      && st.layerStart instanceof Int32Array && st.layerStart[st.layerStart.length - 1] === V
      && st.termPtr instanceof Int32Array && st.termPtr.length === V + 1
      && st.termRow instanceof Int32Array && st.termRow.length === st.termPtr[V]
      && st.termWeight instanceof Int8Array && st.termWeight.length === st.termPtr[V]
      && st.divisor instanceof Int32Array && st.divisor.length === V
      && st.meanPtr instanceof Int32Array && st.meanPtr.length === V + 1
      && st.meanRow instanceof Int32Array && st.meanRow.length === st.meanPtr[V];
    if (!ok) return false;
    for (const r of [st.termRow, st.meanRow, st.order]) for (let i = 0; i < r.length; i++) if (!(r[i] >= 0 && r[i] < V)) return false;
  } catch {
    return false;
  }
  MESH_CACHE.unshift(m);
  if (MESH_CACHE.length > MESH_CACHE_SIZE) MESH_CACHE.pop();
  return true;
}

/**
 * Faces and stencils of a CONNECTIVITY payload, cached by its bytes and the header's counts.
 * @param {Uint8Array} payload
 * @param {StreamHeader} h
 * @param {Record<string, number>} timings gets `connectivity` and `stencils` ms (0: cached)
 * @returns {Mesh}
 */
function meshOf(payload, h, timings) {
  timings.connectivity = 0;
  timings.stencils = 0;
  const key = meshKey(h, payload.length);
  for (let i = 0; i < MESH_CACHE.length; i++) {
    const m = MESH_CACHE[i];
    if (m.key !== key) continue;
    let same = true;
    for (let j = 0; j < payload.length && same; j++) same = m.payload[j] === payload[j];
    if (same) {
      MESH_CACHE.splice(i, 1);
      MESH_CACHE.unshift(m);
      return m;
    }
  }
  const t0 = performance.now();
  const f = decodeConnectivity(payload, h.vertices, h.faces, h.corners);
  const t1 = performance.now();
  const stencils = h.spatial === 'parallelogram' ? buildStencils(f.sizes, f.indices, h.vertices) : noPrediction(h.vertices);
  timings.connectivity = t1 - t0;
  timings.stencils = performance.now() - t1;
  /** @type {Mesh} */
  const m = { key, payload: payload.slice(), sizes: f.sizes, indices: f.indices, triangles: triangulate(f.sizes, f.indices), stencils };
  MESH_CACHE.unshift(m);
  if (MESH_CACHE.length > MESH_CACHE_SIZE) MESH_CACHE.pop();
  return m;
}

/** Incremental decoder: push the stream's bytes in file order, in pieces of any size. */
export class StreamDecoder {
  constructor() {
    /** @type {Uint8Array} */
    this.buf = new Uint8Array(1024);
    this.len = 0;
    this.pos = 0;
    this.chunks = 0;
    /** @type {StreamHeader|null} */
    this.header = null;
    /** @type {SegmentInfo[]} */
    this.segments = [];
    this.done = false;
    /** @type {{sizes: Uint32Array, indices: Uint32Array, triangles: Uint32Array}|null} */
    this.faces = null;
    /** @type {import('./stencils.js').Stencils|null} */
    this.stencils = null;
    /** @type {SegmentState[]} */
    this.state = [];
    /** @type {{type: number, level: number, offset: number, payload: Uint8Array, name: string, segment: number}[]} */
    this.queue = [];
    /** @type {FormatError|null} */
    this.failed = null;
    /** @type {Record<string, number>} wall ms per step: `connectivity`, `stencils`, then per chunk name */
    this.timings = {};
    /** @type {Mesh|null} the decoded CONNECTIVITY chunk's mesh (shared with the cache: read only) */
    this.mesh = null;
    // order state
    this.expect = HEADER;
    this.segment = -1;
    this.level = -1;
    this.nSegments = 1;
    this.minor = 0;
    this.connBytes = 0;
    this.layer = -1; // v1.2: the last LAYER index of the current segment
    this.layerCount = 0; // its n
    this.maxLayers = Infinity; // decode at most this many layers of every segment (v1.2)
  }

  /**
   * Decode at most `k` layers of every segment of a v1.2 stream (later layers are still
   * checked for order and CRC, not decoded). Call before pushing.
   * @param {number} k
   * @returns {this}
   */
  setMaxLayers(k) {
    if (!(Number.isInteger(k) && k >= 1)) throw new RangeError(`layers must be an integer >= 1, got ${k}`);
    this.maxLayers = k;
    return this;
  }

  /**
   * Append bytes; returns the events of the chunks they completed.
   * @param {Uint8Array} bytes
   * @returns {DecoderEvent[]}
   */
  push(bytes) {
    if (this.failed) throw this.failed;
    try {
      return this._push(bytes);
    } catch (e) {
      if (e instanceof FormatError) this.failed = e;
      throw e;
    }
  }

  /**
   * @param {Uint8Array} bytes
   * @returns {DecoderEvent[]}
   */
  _push(bytes) {
    if (this.len + bytes.length > this.buf.length) {
      let cap = this.buf.length;
      while (cap < this.len + bytes.length) cap *= 2;
      const nb = new Uint8Array(cap);
      nb.set(this.buf.subarray(0, this.len));
      this.buf = nb;
    }
    this.buf.set(bytes, this.len);
    this.len += bytes.length;
    /** @type {DecoderEvent[]} */
    const events = [];
    const b = this.buf;
    if (this.pos === 0) {
      if (this.len < 8) return events;
      this._fileHeader();
      this.pos = 8;
    }
    while (this.len - this.pos >= 8) {
      const at = this.pos;
      const type = b[at];
      if (type < 1 || type > LAYER) throw new FormatError(`unknown chunk type ${type}`, `#${this.chunks}`, at);
      const length = u32(b, at + 4);
      if (this.len - at < 12 + length) break;
      const name = this._name(type, b[at + 1]);
      const crc = u32(b, at + 8 + length);
      if (crc32(b, at, at + 8 + length) !== crc) throw new FormatError('CRC mismatch', name, at);
      if (u16(b, at + 2) !== 0) throw new FormatError('reserved chunk bits set', name, at + 2);
      const payload = b.subarray(at + 8, at + 8 + length);
      this._order(type, b[at + 1], payload, at, name);
      this.queue.push({ type, level: b[at + 1], offset: at, payload, name, segment: this.segment });
      this.pos = at + 12 + length;
      this.chunks++;
    }
    this._process(events);
    return events;
  }

  /**
   * @param {number} type
   * @param {number} level
   * @returns {string}
   */
  _name(type, level) {
    const multi = this.header !== null && this.header.version[1] >= 1;
    if (type === DETAIL) return multi ? `DETAIL ${level} (segment ${this.segment})` : `DETAIL ${level}`;
    if (type === LF) return multi ? `LF (segment ${this.segment})` : 'LF';
    if (type === SEGMENT) return `SEGMENT ${this.segment + 1}`;
    if (type === LAYER) return `LAYER ${level} (segment ${this.segment})`;
    return TYPE_NAMES[type];
  }

  _fileHeader() {
    const b = this.buf;
    for (let i = 0; i < 4; i++) if (b[i] !== MAGIC[i]) throw new FormatError('bad magic, not a .mwv stream', 'file header', 0);
    if (b[4] !== VERSION_MAJOR) throw new FormatError(`unsupported major version ${b[4]} (this decoder reads ${VERSION_MAJOR})`, 'file header', 4);
    if (b[5] > VERSION_MINOR) throw new FormatError(`stream minor version ${b[5]} is newer than this decoder's ${VERSION_MINOR}`, 'file header', 5);
    if (u16(b, 6) !== 0) throw new FormatError(`unknown file flags ${u16(b, 6)}`, 'file header', 6);
    this.minor = b[5];
  }

  /**
   * Check a chunk's place in the order of §1 / v1.1 and parse HEADER / SEGMENT.
   * @param {number} type
   * @param {number} level
   * @param {Uint8Array} payload
   * @param {number} at chunk offset
   * @param {string} name
   */
  _order(type, level, payload, at, name) {
    const h = this.header;
    const bad = (/** @type {string} */ want) => new FormatError(`expected ${want}, found ${TYPE_NAMES[type]} level ${level}`, `#${this.chunks}`, at);
    if (this.expect === HEADER) {
      if (type !== HEADER || level !== 0) throw bad('HEADER');
      this.header = this._parseHeader(payload, at + 8);
      this.expect = CONNECTIVITY;
      return;
    }
    if (!h) throw bad('HEADER');
    if (this.expect === CONNECTIVITY) {
      if (type !== CONNECTIVITY || level !== 0) throw bad('CONNECTIVITY');
      if (h.version[1] === 0) {
        this.expect = LF;
        this.segment = 0;
        const T = h.frames;
        this._addSegment({ index: 0, firstFrame: 0, frames: T, basis: h.basis, levelsAvailable: -1, layers: h.levels + 1, layersAvailable: 0, kg: [], overlap: 0 });
      } else {
        this.expect = SEGMENT;
      }
      return;
    }
    const N = h.levels;
    const minor = h.version[1];
    if (type === SEGMENT && minor === 0) throw new FormatError('SEGMENT chunk in a v1.0 stream', name, at);
    if (type === LAYER && minor < 2) throw new FormatError(`LAYER chunk in a v1.${minor} stream (quality layers are v1.2's)`, name, at);
    if ((type === LF || type === DETAIL) && minor >= 2) {
      throw new FormatError(`${TYPE_NAMES[type]} chunk in a v1.${minor} stream (LAYER chunks are v1.2's, LF and DETAIL chunks v1.0's and v1.1's)`, name, at);
    }
    if (minor >= 2) {
      this._order12(type, level, payload, at, name);
      return;
    }
    if (this.expect === SEGMENT && type === SEGMENT) {
      if (level !== 0) throw bad('SEGMENT level 0');
      this._segmentChunk(payload, at, name);
      this.expect = LF;
      return;
    }
    if (this.expect === LF) {
      if (type !== LF || level !== 0) throw bad(`LF of segment ${this.segment}`);
      this.level = 0;
      this.expect = N > 0 ? DETAIL : SEGMENT;
      this._afterUnit();
      return;
    }
    if (this.expect === DETAIL && type === DETAIL && level === this.level + 1) {
      this.level = level;
      if (level === N) this.expect = SEGMENT;
      this._afterUnit();
      return;
    }
    if (type === DETAIL && level > N) throw new FormatError(`detail level ${level} beyond the header's ${N} levels`, name, at);
    if (this.expect === SEGMENT && h.version[1] === 0) throw new FormatError('chunk after the last detail level', name, at);
    if (this.expect === SEGMENT && this.segment + 1 >= this.nSegments) throw new FormatError('chunk after the last segment', name, at);
    if (this.expect === SEGMENT) throw bad(`SEGMENT ${this.segment + 1}`);
    throw bad(`DETAIL ${this.level + 1}`);
  }

  /**
   * The order of a v1.2 stream after CONNECTIVITY (§11.2): SEGMENT s, LAYER 0 .. n-1, ...
   * @param {number} type
   * @param {number} level
   * @param {Uint8Array} payload
   * @param {number} at chunk offset
   * @param {string} name
   */
  _order12(type, level, payload, at, name) {
    if (type === HEADER || type === CONNECTIVITY) throw new FormatError(`another ${TYPE_NAMES[type]} chunk`, name, at);
    if (type === SEGMENT) {
      if (level !== 0) throw new FormatError(`SEGMENT chunk with level ${level} (must be 0)`, name, at + 1);
      if (this.segment >= 0 && this.layer < 0) {
        throw new FormatError(`SEGMENT chunk right after SEGMENT ${this.segment} (its LAYER 0 is missing)`, name, at);
      }
      if (this.segment >= 0 && this.layer + 1 < this.layerCount) {
        throw new FormatError(`segment ${this.segment} has ${this.layer + 1} of its ${this.layerCount} layers: LAYER ${this.layer + 1} missing before the next SEGMENT chunk`, name, at);
      }
      this._segmentChunk(payload, at, name);
      this.layer = -1;
      this.layerCount = 0;
      return;
    }
    // LAYER
    if (this.segment < 0) throw new FormatError('LAYER chunk before the first SEGMENT chunk', name, at);
    if (level > this.layer + 1) throw new FormatError(`LAYER ${level} out of order: expected LAYER ${this.layer + 1}`, name, at + 1);
    if (level <= this.layer) throw new FormatError(`LAYER ${level} duplicated (LAYER ${this.layer} came before)`, name, at + 1);
    if (payload.length < 2) throw new FormatError('LAYER payload truncated', name, at + 8);
    const n = payload[1];
    if (level === 0) {
      if (n < 1) throw new FormatError('layer count 0', name, at + 9);
      this.layerCount = n;
    } else if (n !== this.layerCount) {
      throw new FormatError(`layer count ${n} differs from layer 0's ${this.layerCount}`, name, at + 9);
    }
    if (level >= n) throw new FormatError(`LAYER ${level} beyond its segment's ${n} layers`, name, at + 1);
    this.layer = level;
    const info = this.segments[this.segment];
    info.layers = n;
    if (level === n - 1 && this.segment === this.nSegments - 1) this.done = true;
  }

  /**
   * A SEGMENT chunk (§10.2-§10.3): checked against the segmentation, its segment added.
   * @param {Uint8Array} payload
   * @param {number} at chunk offset
   * @param {string} name
   */
  _segmentChunk(payload, at, name) {
    const h = /** @type {StreamHeader} */ (this.header);
    {
      const s = this.segment + 1;
      if (s >= this.nSegments) throw new FormatError(`segment ${s} beyond the stream's ${this.nSegments} segments`, name, at);
      if (payload.length !== 16) throw new FormatError(`SEGMENT payload is ${payload.length} bytes, expected 16`, name, at + 8);
      const index = u32(payload, 0);
      const first = u32(payload, 4);
      const count = u32(payload, 8);
      const flags = payload[12];
      const overlap = u16(payload, 14);
      const S = h.segmentLength;
      const wantCount = s === this.nSegments - 1 ? h.frames - s * S : S;
      if (index !== s) throw new FormatError(`segment index ${index}, expected ${s}`, name, at + 8);
      if (first !== s * S) throw new FormatError(`segment first frame ${first}, expected ${s * S}`, name, at + 12);
      if (count !== wantCount) throw new FormatError(`segment frame count ${count}, expected ${wantCount}`, name, at + 16);
      if (flags & ~1 || payload[13]) throw new FormatError('unknown segment flags or reserved bytes set', name, at + 20);
      if (overlap) {
        // §10.9: format 1.2, not on the last segment, below S
        const where = `SEGMENT ${s}`;
        if (h.version[1] < 2) throw new FormatError(`SEGMENT reserved bytes set (overlap ${overlap} needs format 1.2, stream is 1.${h.version[1]})`, where, at + 22);
        if (s === this.nSegments - 1) throw new FormatError(`overlap ${overlap} on the last segment (${s}): there is no next segment`, where, at + 22);
        if (overlap >= S) throw new FormatError(`overlap ${overlap} is not below the segment length ${S}`, where, at + 22);
      }
      this.segment = s;
      this._addSegment({ index: s, firstFrame: first, frames: count, basis: (flags & 1) === 1, levelsAvailable: -1, layers: 0, layersAvailable: 0, kg: [], overlap });
    }
  }

  _afterUnit() {
    const h = /** @type {StreamHeader} */ (this.header);
    if (this.level === h.levels && this.segment === this.nSegments - 1) this.done = true;
  }

  /**
   * @param {SegmentInfo} info
   */
  _addSegment(info) {
    const h = /** @type {StreamHeader} */ (this.header);
    this.segments.push(info);
    this.state.push({
      info,
      lens: subbandLengths(info.frames + info.overlap, h.levels),
      bands: [],
      zero: true,
      act: null,
      basis: null,
      coefs: [],
      bytes: [],
      layered: null,
      basisVersion: 0,
      stale: false,
      tails: new Map(),
    });
    if (h.version[1] === 1) info.layers = h.levels + 1;
  }

  /**
   * HEADER payload (§3; v1.1: + u32 S).
   * @param {Uint8Array} p
   * @param {number} off stream offset of p
   * @returns {StreamHeader}
   */
  _parseHeader(p, off) {
    const where = 'HEADER';
    const minor = this.minor ?? 0;
    const size = minor >= 1 ? 32 : 28;
    if (p.length !== size) throw new FormatError(`header payload is ${p.length} bytes, expected ${size}`, where, off);
    const T = u32(p, 0);
    const V = u32(p, 4);
    const F = u32(p, 8);
    const C = u32(p, 12);
    const fps = f64(p, 16);
    const scheme = p[24];
    const N = p[25];
    const spatial = p[26];
    const flags = p[27];
    if (!(T >= 1 && T <= MAX_FRAMES)) throw new FormatError(`frame count ${T} out of range`, where, off);
    if (!(V >= 1 && V <= MAX_VERTICES)) throw new FormatError(`vertex count ${V} out of range`, where, off + 4);
    if (F * 3 > C || C > MAX_CORNERS) throw new FormatError(`face/corner counts ${F}/${C} inconsistent`, where, off + 8);
    if (!(fps > 0 && fps < 1e6)) throw new FormatError(`fps ${fps} out of range`, where, off + 16);
    if (scheme < 1 || scheme > 4) throw new FormatError(`unknown scheme id ${scheme}`, where, off + 24);
    if (N !== effectiveLevels(T, N) || N > 24) throw new FormatError(`${N} levels impossible for ${T} frames`, where, off + 25);
    if (spatial > 1) throw new FormatError(`unknown spatial mode ${spatial}`, where, off + 26);
    if (flags & ~1) throw new FormatError(`unknown header flags ${flags}`, where, off + 27);
    let S = T;
    if (minor >= 1) {
      if (flags & 1) throw new FormatError('v1.1 HEADER with the basis flag set (it belongs to each segment)', where, off + 27);
      S = u32(p, 28);
      if (S < 1) throw new FormatError('segment length 0', where, off + 28);
      if (S < T && S % 2 ** N !== 0) throw new FormatError(`segment length ${S} is not a multiple of 2^${N}`, where, off + 28);
      this.nSegments = T <= S ? 1 : Math.floor(T / S);
    }
    return {
      version: [VERSION_MAJOR, minor],
      frames: T,
      vertices: V,
      faces: F,
      corners: C,
      fps,
      schemeId: scheme,
      scheme: SCHEMES[scheme],
      levels: N,
      spatial: spatial ? 'parallelogram' : 'none',
      basis: (flags & 1) === 1,
      segmentLength: S,
    };
  }

  /**
   * Decode the queued chunks that can be decoded now.
   * @param {DecoderEvent[]} events
   */
  _process(events) {
    while (this.queue.length) {
      const c = this.queue[0];
      const h = /** @type {StreamHeader} */ (this.header);
      if (c.type === HEADER) {
        events.push({ type: 'header', header: h });
      } else if (c.type === CONNECTIVITY) {
        if (h.vertices > 64 * this.len + 4096) return; // not decodable yet (§3 bound): wait for bytes
        const mesh = meshOf(c.payload, h, this.timings);
        this.mesh = mesh;
        // the cache's arrays stay private: callers get their own copies
        this.faces = { sizes: mesh.sizes.slice(), indices: mesh.indices.slice(), triangles: mesh.triangles.slice() };
        this.connBytes = c.payload.length + 12;
        this.stencils = mesh.stencils;
        events.push({ type: 'connectivity', indices: this.faces.triangles, faceSizes: this.faces.sizes, faceIndices: this.faces.indices });
      } else if (c.type === LF || c.type === DETAIL) {
        // the §3 / §10.1 size bounds come before any allocation for the unit's frames: a
        // prefix that does not meet them yet waits for more bytes (decode() then fails)
        if (this._sizeError(c.segment)) return;
        const t0 = performance.now();
        this._unit(c.segment, c.level, c.payload, c.offset, c.name);
        this.timings[c.name] = performance.now() - t0;
        events.push({ type: 'unit', segment: c.segment, level: c.level });
      } else if (c.type === LAYER) {
        if (this._sizeError(c.segment)) return;
        if (c.level < this.maxLayers) {
          const t0 = performance.now();
          const ev = this._layer(c.segment, c.level, c.payload, c.offset, c.name);
          this.timings[c.name] = performance.now() - t0;
          events.push(ev);
        }
      }
      this.queue.shift();
    }
  }

  /**
   * Decode one LF / DETAIL chunk of a segment.
   * @param {number} s
   * @param {number} level
   * @param {Uint8Array} payload
   * @param {number} at chunk offset
   * @param {string} name
   */
  _unit(s, level, payload, at, name) {
    const seg = this.state[s];
    const st = /** @type {import('./stencils.js').Stencils} */ (this.stencils);
    const n = seg.lens[level];
    const off = at + 8;
    let pos = 0;
    if (seg.info.basis) {
      if (level === 0) {
        seg.basis = readBasis(payload, st, n, name, off);
        seg.basisVersion++;
        seg.coefs.push(seg.basis.coefs);
        pos = seg.basis.end;
      } else {
        const b = /** @type {import('./band.js').BasisSection} */ (seg.basis);
        const r = readCoefs(payload, 0, n, b.components, b.scales, st.vertices, b.coefStep, name, off);
        seg.coefs.push(r.coefs);
        pos = r.end;
      }
    }
    const band = decodeBand(payload.subarray(pos), st, n, seg.act, name, off + pos);
    seg.act = parentActivity(band.residuals, st.vertices, band.fields);
    seg.bands.push(band.values);
    if (!band.zero) seg.zero = false;
    seg.bytes.push(payload.length + 12);
    seg.info.levelsAvailable = level;
    seg.info.layersAvailable = level + 1;
  }

  /**
   * Decode LAYER j of segment s (§11.3-§11.5).
   * @param {number} s
   * @param {number} j
   * @param {Uint8Array} payload
   * @param {number} at chunk offset
   * @param {string} name
   * @returns {DecoderEvent}
   */
  _layer(s, j, payload, at, name) {
    const h = /** @type {StreamHeader} */ (this.header);
    const seg = this.state[s];
    const info = seg.info;
    const st = /** @type {import('./stencils.js').Stencils} */ (this.stencils);
    const N = h.levels;
    const lh = readLayerHeader(payload, name, at + 8);
    const { body, bodyOffset } = lh;
    let L = 0; // BASIS layers of the segment
    if (info.basis) {
      if (j === 0) {
        if (lh.kind !== LAYER_BASIS) throw new FormatError('layer 0 of a basis segment must be a BASIS layer', name, at + 8);
        const r = readBasisHeader(body, st.vertices, seg.lens, name, bodyOffset);
        if (r.state.L > lh.count) throw new FormatError(`${r.state.L} BASIS layers in a segment of ${lh.count} layers`, name, bodyOffset + 4);
        if (lh.count !== r.state.L && lh.count !== r.state.L + N + 1) {
          throw new FormatError(`a basis segment has L = ${r.state.L} or L + N + 1 = ${r.state.L + N + 1} layers, not ${lh.count}`, name, at + 9);
        }
        seg.layered = r.state;
        decodeBasisLayer(r.state, body, r.end, 0, st, seg.lens, name, bodyOffset);
      } else {
        const lay = /** @type {import('./layers.js').BasisLayers} */ (seg.layered);
        L = lay.L;
        const want = j < L ? LAYER_BASIS : LAYER_BAND;
        if (lh.kind !== want) throw new FormatError(`layer ${j} of a basis segment with ${L} BASIS layers must be a ${want === LAYER_BASIS ? 'BASIS' : 'BAND'} layer`, name, at + 8);
        if (j < L) decodeBasisLayer(lay, body, 0, j, st, seg.lens, name, bodyOffset);
      }
      const lay = /** @type {import('./layers.js').BasisLayers} */ (seg.layered);
      L = lay.L;
      if (j < L) {
        seg.stale = true; // seg.basis / seg.coefs rebuilt from the layers when next needed (_basisOf)
        seg.basisVersion++;
        info.levelsAvailable = N;
      } else {
        this._bandLayer(seg, j - L, body, bodyOffset, name);
      }
    } else {
      if (lh.kind !== LAYER_BAND) throw new FormatError('a plain-wavelet segment has BAND layers only', name, at + 8);
      if (lh.count !== N + 1) throw new FormatError(`a plain-wavelet segment has N + 1 = ${N + 1} layers, not ${lh.count}`, name, at + 9);
      this._bandLayer(seg, j, body, bodyOffset, name);
      info.levelsAvailable = j;
    }
    seg.bytes.push(payload.length + 12);
    info.layersAvailable = j + 1;
    info.layers = lh.count;
    info.kg.push(lh.kg);
    return { type: 'layer', segment: s, layer: j, layers: lh.count, kind: lh.kind === LAYER_BASIS ? 'basis' : 'band', kg: lh.kg, bytes: at + 12 + payload.length };
  }

  /**
   * Brings a v1.2 basis segment's `basis` and `coefs` up to its BASIS layers (once per change,
   * not per layer: a whole stream's decode rebuilds them once).
   * @param {SegmentState} seg
   */
  _basisOf(seg) {
    if (!seg.stale || !seg.layered) return;
    const r = basisOfLayers(seg.layered, /** @type {import('./stencils.js').Stencils} */ (this.stencils));
    seg.basis = r.basis;
    seg.coefs = r.coefs;
    seg.stale = false;
  }

  /**
   * A BAND layer's body (§11.4): subband b, its parent activity from subband b - 1.
   * @param {SegmentState} seg
   * @param {number} b subband
   * @param {Uint8Array} body
   * @param {number} off stream offset of body[0]
   * @param {string} name
   */
  _bandLayer(seg, b, body, off, name) {
    const st = /** @type {import('./stencils.js').Stencils} */ (this.stencils);
    const band = decodeBand(body, st, seg.lens[b], seg.act, name, off);
    seg.act = parentActivity(band.residuals, st.vertices, band.fields);
    seg.bands.push(band.values);
    if (!band.zero) seg.zero = false;
  }

  /**
   * Complete-stream checks (decode()): no partial chunk at the end, an LF present, §3 bounds.
   */
  finish() {
    if (this.failed) throw this.failed;
    if (this.len < 8) throw new FormatError('stream shorter than the file header', 'file header', 0);
    if (this.pos < this.len) {
      const rest = this.len - this.pos;
      if (rest < 8) throw new FormatError('truncated chunk header', `#${this.chunks}`, this.pos);
      throw new FormatError(`chunk claims ${u32(this.buf, this.pos + 4)} payload bytes, only ${rest - 8} remain`, `#${this.chunks}`, this.pos);
    }
    const h = this.header;
    if (!h) throw new FormatError('stream has no chunks', 'HEADER', 8);
    if (h.vertices > 64 * this.len + 4096) throw new FormatError(`${h.vertices} vertices cannot be coded in ${this.len} bytes`, 'HEADER', 16);
    this._checkSize();
    if (h.version[1] >= 1) {
      let present = 0;
      for (const sg of this.segments) present += sg.frames;
      if (present * h.vertices > 2 ** 14 * this.len + 2 ** 22) {
        throw new FormatError(`${present} x ${h.vertices} vertex-frames cannot be coded in ${this.len} bytes`, 'HEADER', 12);
      }
    }
    for (const c of this.queue) {
      if (c.type === LF || c.type === DETAIL || c.type === LAYER) {
        const e = this._sizeError(c.segment);
        if (e) throw e;
      }
    }
    const last = this.segments.length - 1;
    if (last < 0 || this.segments[last].levelsAvailable < 0) {
      const first = h.version[1] >= 2 ? 'LAYER 0' : 'LF';
      const name = h.version[1] >= 1 ? `${first} of segment ${Math.max(last, 0)}` : 'LF';
      throw new FormatError(`stream prefix ends before ${name} (a prefix must end on a unit boundary)`, name, this.len);
    }
  }

  /**
   * The size-bound error decoding the next unit of `segment` would hit now, or null: v1.0
   * `T V <= 2^14 size + 2^22` on the bytes received; v1.1 (§10.1) the frames of the segments
   * present on the bytes received, and per segment on the file header, a 28-byte HEADER,
   * CONNECTIVITY and the segment's chunks.
   * @param {number} segment
   * @returns {FormatError|null}
   */
  _sizeError(segment) {
    const h = /** @type {StreamHeader} */ (this.header);
    if (h.version[1] === 0) {
      if (h.frames * h.vertices > 2 ** 14 * this.len + 2 ** 22) {
        return new FormatError(`${h.frames} x ${h.vertices} vertex-frames cannot be coded in ${this.len} bytes`, 'HEADER', 12);
      }
      return null;
    }
    // the frames of all segments present, against the bytes received (§10.1)
    let present = 0;
    for (const sg of this.segments) present += sg.frames;
    if (present * h.vertices > 2 ** 14 * this.len + 2 ** 22) {
      return new FormatError(`${present} x ${h.vertices} vertex-frames cannot be coded in ${this.len} bytes`, 'HEADER', 12);
    }
    const seg = this.state[segment];
    // the segment's chunks received so far: decoded ones and those queued (this one included)
    let size = 48 + this.connBytes;
    for (const b of seg.bytes) size += b;
    for (const c of this.queue) if (c.segment === segment && (c.type === LF || c.type === DETAIL || c.type === LAYER)) size += c.payload.length + 12;
    const coded = seg.info.frames + seg.info.overlap;
    if (h.vertices > 64 * size + 4096 || coded * h.vertices > 2 ** 14 * size + 2 ** 22) {
      return new FormatError(`${coded} x ${h.vertices} vertex-frames cannot be coded in segment ${segment}'s ${size} bytes`, `LF of segment ${segment}`, 0);
    }
    return null;
  }

  /**
   * The §3 size bounds: v1.0 on the stream received; v1.1 (§10.1) per segment on the bytes of
   * the file header, a 28-byte HEADER, CONNECTIVITY and the segment's chunks up to DETAIL k.
   * @param {number} [segment]
   * @param {number} [k]
   */
  _checkSize(segment, k) {
    const h = /** @type {StreamHeader} */ (this.header);
    if (h.version[1] === 0 || segment === undefined || k === undefined) {
      if (h.version[1] === 0 && h.frames * h.vertices > 2 ** 14 * this.len + 2 ** 22) {
        throw new FormatError(`${h.frames} x ${h.vertices} vertex-frames cannot be coded in ${this.len} bytes`, 'HEADER', 12);
      }
      return;
    }
    const seg = this.state[segment];
    let size = 48 + this.connBytes;
    const used = h.version[1] >= 2 ? seg.bytes.length - 1 : k; // v1.2: every layer decoded
    for (let j = 0; j <= used; j++) size += seg.bytes[j];
    const coded = seg.info.frames + seg.info.overlap;
    if (h.vertices > 64 * size + 4096 || coded * h.vertices > 2 ** 14 * size + 2 ** 22) {
      throw new FormatError(`${coded} x ${h.vertices} vertex-frames cannot be coded in segment ${segment}'s ${size} bytes`, `LF of segment ${segment}`, 0);
    }
  }

  /**
   * One segment's frames from the units at hand (missing details zero with fullRate): its own
   * frames, those after the boundary with the previous segment cross-faded with the previous
   * segment's decode of them (§10.9; held from the previous call for that segment at the same
   * options, else synthesized again). Its decode of the next segment's first O_s frames is
   * held for the next segment's call.
   * @param {number} segment
   * @param {{fullRate?: boolean, levels?: number}} [opts]
   * @returns {{frames: number, fps: number, firstFrame: number, positions: Float32Array, levels: number}}
   */
  positions(segment, opts = {}) {
    const r = this._synthesize(segment, opts);
    const h = /** @type {StreamHeader} */ (this.header);
    const seg = this.state[segment];
    const W = 3 * h.vertices;
    const step = r.fullRate ? 1 : 2 ** (h.levels - r.levels);
    const own = Math.ceil(seg.info.frames / step);
    let positions = r.positions;
    if (seg.info.overlap) {
      seg.tails.clear(); // the latest options only: a player asks one level after another
      seg.tails.set(tailKey(seg, r.levels, r.fullRate), positions.slice(own * W));
      positions = positions.slice(0, own * W);
    }
    const prev = segment > 0 ? this.state[segment - 1] : null;
    if (prev && prev.info.overlap) {
      // the previous segment as this output decodes it: at full rate from what it holds (or
      // the levels asked for), else on the same grid (the same levels)
      const pk = r.fullRate ? Math.min(opts.levels ?? prev.info.levelsAvailable, prev.info.levelsAvailable) : r.levels;
      const key = tailKey(prev, pk, r.fullRate);
      let tail = prev.tails.get(key);
      if (!tail) {
        const p = this._synthesize(segment - 1, { fullRate: r.fullRate, levels: pk });
        tail = p.positions.slice(Math.ceil(prev.info.frames / step) * W);
        prev.tails.clear();
        prev.tails.set(key, tail);
      }
      crossfade(tail, positions, prev.info.overlap, step);
    }
    return { frames: own, fps: r.fps, firstFrame: seg.info.firstFrame, positions, levels: r.levels };
  }

  /**
   * Synthesize all of one segment's coded frames (its own and the overlap), not cross-faded.
   * @param {number} segment
   * @param {{fullRate?: boolean, levels?: number}} opts
   * @returns {{frames: number, fps: number, positions: Float32Array, levels: number, fullRate: boolean}}
   */
  _synthesize(segment, opts) {
    const h = this.header;
    const seg = this.state[segment];
    if (!h || !seg || seg.info.levelsAvailable < 0) throw new FormatError(`segment ${segment} has no LF yet`, 'LF', this.len);
    const avail = seg.info.levelsAvailable;
    const k = opts.levels ?? avail;
    if (!(k >= 0 && k <= h.levels)) throw new RangeError(`levels must lie in [0, ${h.levels}], got ${k}`);
    if (k > avail) throw new FormatError(`${k} detail levels asked for, segment ${segment} holds ${avail}`, `DETAIL ${avail + 1}`, this.len);
    this._checkSize(segment, k);
    this._basisOf(seg);
    const fullRate = !!opts.fullRate;
    const fps = frameRate(h, k, fullRate);
    const V = h.vertices;
    const W = 3 * V;
    /** @type {Float64Array|null} */
    let acc = null;
    /** @type {Float32Array|null} */
    let positions = null;
    let frames = 0;
    if (!(seg.info.basis && seg.zero)) {
      const r = synthesize(seg.bands, seg.lens, k, fullRate, W, h.schemeId);
      acc = r.values;
      frames = r.frames;
    }
    if (seg.info.basis && seg.basis) {
      const b = seg.basis;
      const R = b.components + 1;
      const r = synthesize(seg.coefs, seg.lens, k, fullRate, 3 * R, h.schemeId);
      frames = r.frames;
      const cf = r.values;
      if (acc) project(cf, frames, b.components, b.fieldsT, b.mean, V, acc);
      else {
        // pure basis: positions straight into float32, no float64 frame buffer
        positions = new Float32Array(frames * W);
        if (!projectSimd(cf, frames, b.components, b.fieldsT, b.mean, V, positions)) {
          project(cf, frames, b.components, b.fieldsT, b.mean, V, positions);
        }
        if (!allFinite(positions)) throw notFinite(segment);
      }
    }
    if (!positions) positions = toFloat32(/** @type {Float64Array} */ (acc), segment);
    return { frames, fps, positions, levels: k, fullRate };
  }

  /**
   * The GPU path's data of a basis-coded segment whose residual bands are all zero and whose
   * frames are not cross-faded with the previous segment's (§10.9), else null; the
   * coefficients are those of its own frames.
   * @param {number} segment
   * @returns {null | {components: number, mean: Float32Array, fields: Float32Array, version: number,
   *   coefficients: (opts?: {fullRate?: boolean, levels?: number}) => Float32Array}}
   */
  basis(segment) {
    const h = this.header;
    const seg = this.state[segment];
    if (seg) this._basisOf(seg);
    if (!h || !seg || !seg.info.basis || !seg.zero || !seg.basis) return null;
    if (segment > 0 && this.state[segment - 1].info.overlap) return null;
    const b = seg.basis;
    const V = h.vertices;
    const K = b.components;
    const fields = new Float32Array((K + 1) * V);
    for (let v = 0; v < V; v++) for (let k = 0; k < K; k++) fields[k * V + v] = b.fieldsT[v * K + k];
    fields.fill(1, K * V);
    return {
      components: K,
      version: seg.basisVersion, // mean and fields change with it (v1.2: every BASIS layer)
      mean: Float32Array.from(b.mean),
      fields,
      coefficients: (opts = {}) => {
        const avail = seg.info.levelsAvailable;
        const k = opts.levels ?? avail;
        if (!(k >= 0 && k <= avail)) throw new RangeError(`levels must lie in [0, ${avail}], got ${k}`);
        const r = synthesize(seg.coefs, seg.lens, k, !!opts.fullRate, 3 * (K + 1), h.schemeId);
        const own = Math.ceil(seg.info.frames / (opts.fullRate ? 1 : 2 ** (h.levels - k)));
        return Float32Array.from(r.values.subarray(0, own * 3 * (K + 1)));
      },
    };
  }
}

/**
 * The frame rate of frames decoded with `k` detail levels: every frame (fullRate) or every
 * 2^(N - k)-th.
 * @param {StreamHeader} h
 * @param {number} k
 * @param {boolean} fullRate
 * @returns {number}
 */
export function frameRate(h, k, fullRate) {
  return fullRate ? h.fps : h.fps / 2 ** (h.levels - k);
}

/**
 * The key of a segment's held overlap frames: its levels, rate and the units it had.
 * @param {SegmentState} seg
 * @param {number} levels
 * @param {boolean} fullRate
 * @returns {string}
 */
function tailKey(seg, levels, fullRate) {
  return `${levels}:${fullRate}:${seg.info.layersAvailable}`;
}

/**
 * Cross-fade a boundary's frames in place (§10.9): `head` starts with segment s+1's decode of
 * its first frames, `tail` is segment s's decode of the same ceil(O / step) frames; frame j
 * (at original offset j * step after the boundary) becomes `(1 - w) * tail + w * head`,
 * `w = (j * step + 1) / (O + 1)`, in float64, rounded to float32.
 * @param {Float32Array} tail `(ceil(O / step), V, 3)`
 * @param {Float32Array} head `(frames, V, 3)`, frames >= ceil(O / step)
 * @param {number} overlap O
 * @param {number} step original frames per decoded frame
 */
export function crossfade(tail, head, overlap, step) {
  const n = Math.ceil(overlap / step);
  const W = tail.length / n;
  for (let j = 0; j < n; j++) {
    const w = (j * step + 1) / (overlap + 1);
    const u = 1 - w;
    const o = j * W;
    for (let i = o; i < o + W; i++) head[i] = u * tail[i] + w * head[i];
  }
}

/**
 * Basis positions added into `acc` `(frames, V, 3)`:
 * `acc[t][v][c] += sum_k coef[t][c][k] F[k][v] + (mean[v][c] + coef[t][c][K])` (§6.6),
 * with the fields transposed `(V, K)` so that each output is a dot product in registers, and
 * blocked over vertices so that a block of fields stays in cache.
 * @param {Float64Array} cf `(frames, 3, K + 1)` synthesized coefficients
 * @param {number} frames
 * @param {number} K
 * @param {Float64Array} ft `(V, K)` fields, transposed
 * @param {Float64Array} mean `(V, 3)`
 * @param {number} V
 * @param {Float64Array|Float32Array} acc the band part (float64), or a zeroed float32 array
 *   (a pure basis segment: 0 + x is x, so the positions come out as if written)
 */
export function project(cf, frames, K, ft, mean, V, acc) {
  const B = Math.max(8, Math.floor(8192 / Math.max(K, 1)));
  for (let v0 = 0; v0 < V; v0 += B) {
    const v1 = Math.min(V, v0 + B);
    for (let t = 0; t < frames; t++) projectBlock(cf, t, K, ft, mean, V, v0, v1, acc);
  }
}

/**
 * One frame of `project` over vertices [v0, v1).
 * @param {Float64Array} cf
 * @param {number} t
 * @param {number} K
 * @param {Float64Array} ft
 * @param {Float64Array} mean
 * @param {number} V
 * @param {number} v0
 * @param {number} v1
 * @param {Float64Array|Float32Array} acc
 */
function projectBlock(cf, t, K, ft, mean, V, v0, v1, acc) {
  const R = K + 1;
  const cx = t * 3 * R;
  const cy = cx + R;
  const cz = cy + R;
  const tx = cf[cx + K];
  const ty = cf[cy + K];
  const tz = cf[cz + K];
  const o = t * 3 * V;
  let v = v0;
  for (; v + 1 < v1; v += 2) {
    // two vertices at once: 5 loads for 6 multiply-adds
    let ax = 0;
    let ay = 0;
    let az = 0;
    let bx = 0;
    let by = 0;
    let bz = 0;
    const fa = v * K;
    const fb = fa + K;
    for (let k = 0; k < K; k++) {
      const x = cf[cx + k];
      const y = cf[cy + k];
      const z = cf[cz + k];
      const f = ft[fa + k];
      const g = ft[fb + k];
      ax += x * f;
      ay += y * f;
      az += z * f;
      bx += x * g;
      by += y * g;
      bz += z * g;
    }
    const p = o + 3 * v;
    acc[p] += ax + (mean[3 * v] + tx);
    acc[p + 1] += ay + (mean[3 * v + 1] + ty);
    acc[p + 2] += az + (mean[3 * v + 2] + tz);
    acc[p + 3] += bx + (mean[3 * v + 3] + tx);
    acc[p + 4] += by + (mean[3 * v + 4] + ty);
    acc[p + 5] += bz + (mean[3 * v + 5] + tz);
  }
  for (; v < v1; v++) {
    let sx = 0;
    let sy = 0;
    let sz = 0;
    const fb = v * K;
    for (let k = 0; k < K; k++) {
      const f = ft[fb + k];
      sx += cf[cx + k] * f;
      sy += cf[cy + k] * f;
      sz += cf[cz + k] * f;
    }
    const p = o + 3 * v;
    acc[p] += sx + (mean[3 * v] + tx);
    acc[p + 1] += sy + (mean[3 * v + 1] + ty);
    acc[p + 2] += sz + (mean[3 * v + 2] + tz);
  }
}

/**
 * Every value finite (branch-free: x * 0 is NaN for an infinity or a NaN, else 0).
 * @param {Float32Array} a
 * @returns {boolean}
 */
function allFinite(a) {
  let s0 = 0;
  let s1 = 0;
  let i = 0;
  for (; i + 2 <= a.length; i += 2) {
    s0 += a[i] * 0;
    s1 += a[i + 1] * 0;
  }
  for (; i < a.length; i++) s0 += a[i] * 0;
  return s0 + s1 === 0;
}

/**
 * @param {number} segment
 * @returns {FormatError}
 */
function notFinite(segment) {
  return new FormatError(`decoded positions of segment ${segment} are not finite`, 'LF', 0);
}

/**
 * float64 -> float32 positions; non-finite results are a FormatError.
 * @param {Float64Array} values
 * @param {number} segment
 * @returns {Float32Array}
 */
function toFloat32(values, segment) {
  const out = new Float32Array(values.length);
  for (let i = 0; i < values.length; i++) {
    const f = Math.fround(values[i]);
    if (f - f !== 0) throw notFinite(segment);
    out[i] = f;
  }
  return out;
}
