/**
 * CONNECTIVITY payload (docs/format.md §7): RAW, ADJACENCY, TRAVERSAL (format 1.2) and LABELLED
 * (format 1.3) methods.
 * Errors name the byte offset inside the payload.
 * @module
 */
import { FormatError } from './errors.js';
import { readVarint, floorDiv } from './bytes.js';
import { rangeState, rangeDecodeAll, fillCdf } from './rangecoder.js';

const CHUNK = 'CONNECTIVITY';
const MAX_VERTICES = 2 ** 28;
const MAX_CORNERS = 2 ** 30;
const CORNERS_PER_BYTE = 1024;
const EG_ALPHABET = 40;
const MAX_FREQ = 4095;
const NEAR = 16;
const MAX_ROT = 8;
const N_KIND_CTX = 10;
const KIND_ALPHABET = 4 + NEAR;
const S_SIZE = 0;
const S_ROT = 1;
const S_KIND = S_ROT + MAX_ROT - 2;
const S_NEW = S_KIND + N_KIND_CTX;
const S_FAR0 = S_NEW + 1;
const S_FAR1 = S_NEW + 2;
const N_STREAMS = S_FAR1 + 1;

/**
 * @param {string} msg
 * @param {number} offset
 * @returns {FormatError}
 */
function fail(msg, offset) {
  return new FormatError(msg, CHUNK, offset);
}

/**
 * @typedef {object} Faces
 * @property {Uint32Array} sizes corners of each face `(F,)`
 * @property {Uint32Array} indices vertex index of every corner `(C,)`, faces in input order
 */

/**
 * Decode a CONNECTIVITY payload against the header's counts.
 * @param {Uint8Array} payload
 * @param {number} nv vertices V
 * @param {number} nf faces F
 * @param {number} nc corners C
 * @returns {Faces}
 */
export function decodeConnectivity(payload, nv, nf, nc) {
  if (!(nv >= 0 && nv <= MAX_VERTICES)) throw fail(`vertex count ${nv} outside [0, ${MAX_VERTICES}]`, 0);
  if (!(nc >= 0 && nc <= MAX_CORNERS)) throw fail(`corner count ${nc} outside [0, ${MAX_CORNERS}]`, 0);
  if (nf < 0 || 3 * nf > nc || (nf === 0 && nc > 0)) throw fail(`${nf} faces cannot have ${nc} corners in total`, 0);
  if (nc > 0 && nv === 0) throw fail('faces over an empty vertex set', 0);
  if (payload.length === 0) throw fail('empty connectivity payload', 0);
  const method = payload[0];
  if (method === 0) return decodeRaw(payload, nv, nf, nc);
  if (method === 1) return decodeAdjacency(payload, nv, nf, nc);
  if (method === 2) return decodeTraversal(payload, nv, nf, nc);
  if (method === 3) return decodeLabelled(payload, nv, nf, nc);
  throw fail(`unknown connectivity method ${method}`, 0);
}

/**
 * @param {Uint8Array} p
 * @param {number} pos
 * @param {number} w
 * @returns {number}
 */
function uint(p, pos, w) {
  if (w === 1) return p[pos];
  if (w === 2) return p[pos] | (p[pos + 1] << 8);
  return (p[pos] | (p[pos + 1] << 8) | (p[pos + 2] << 16)) + p[pos + 3] * 16777216;
}

/**
 * §7.4 RAW.
 * @param {Uint8Array} p
 * @param {number} nv
 * @param {number} nf
 * @param {number} nc
 * @returns {Faces}
 */
function decodeRaw(p, nv, nf, nc) {
  if (p.length < 3) throw fail('truncated RAW header', p.length);
  const sw = p[1];
  const iw = p[2];
  if (sw !== 0 && sw !== 1 && sw !== 2 && sw !== 4) throw fail(`bad RAW size width ${sw}`, 1);
  if (iw !== 1 && iw !== 2 && iw !== 4) throw fail(`bad RAW index width ${iw}`, 2);
  const need = 3 + sw * nf + iw * nc;
  if (p.length !== need) throw fail(`RAW payload has ${p.length} bytes, expected ${need}`, Math.min(p.length, need));
  let pos = 3;
  const sizes = new Uint32Array(nf);
  if (sw) {
    let sum = 0;
    for (let f = 0; f < nf; f++) {
      const s = uint(p, pos + sw * f, sw);
      if (s < 3) throw fail(`face ${f} has ${s} corners`, pos + sw * f);
      sizes[f] = s;
      sum += s;
    }
    if (sum !== nc) throw fail(`face sizes add up to ${sum}, not ${nc}`, pos);
    pos += sw * nf;
  } else {
    if (3 * nf !== nc) throw fail('RAW says all triangles but the corner count disagrees', 1);
    sizes.fill(3);
  }
  const indices = new Uint32Array(nc);
  for (let c = 0; c < nc; c++) {
    const x = uint(p, pos + iw * c, iw);
    if (x >= nv) throw fail(`index ${x} >= vertex count ${nv}`, pos + iw * c);
    indices[c] = x;
  }
  return { sizes, indices };
}

/**
 * @param {number} s stream id
 * @returns {number} its alphabet size
 */
function alphabet(s) {
  if (s === S_SIZE || s >= S_NEW) return EG_ALPHABET;
  if (s < S_KIND) return s - S_ROT + 3;
  return KIND_ALPHABET;
}

/**
 * §7.2.2: a sparse frequency table turned into a cdf, or null when empty.
 * @param {Uint8Array} buf
 * @param {number} pos
 * @param {number} n alphabet
 * @returns {[Int32Array|null, number]}
 */
function readTable(buf, pos, n) {
  let k;
  [k, pos] = readVarint(buf, pos, n, 9, CHUNK);
  if (k === 0) return [null, pos];
  const freq = new Float64Array(n);
  let idx = -1;
  for (let i = 0; i < k; i++) {
    let at = pos;
    let gap;
    [gap, pos] = readVarint(buf, pos, n, 9, CHUNK);
    idx += gap + 1;
    if (idx >= n) throw fail(`frequency table index ${idx} outside alphabet ${n}`, at);
    at = pos;
    let f;
    [f, pos] = readVarint(buf, pos, MAX_FREQ, 9, CHUNK);
    if (f === 0) throw fail('zero frequency in a sparse table', at);
    freq[idx] = f;
  }
  const free = 16777216 - n;
  let total = 0;
  let top = 0;
  for (let i = 0; i < n; i++) {
    total += freq[i];
    if (freq[i] > freq[top]) top = i;
  }
  const cdf = new Int32Array(n + 1);
  let acc = 0;
  for (let i = 0; i < n; i++) {
    acc += 1 + floorDiv(freq[i] * free, total);
    cdf[i + 1] = acc;
  }
  const extra = 16777216 - acc;
  for (let i = top + 1; i <= n; i++) cdf[i] += extra;
  return [cdf, pos];
}

/** MSB-first raw-bit reader (§7.2.4). */
class BitReader {
  /**
   * @param {Uint8Array} buf
   * @param {number} pos start of the section (to the end of buf)
   */
  constructor(buf, pos) {
    this.buf = buf;
    this.start = pos;
    this.nbytes = buf.length - pos;
    this.used = 0;
  }

  /**
   * Exp-Golomb values `2^b - 1 + (b raw bits)` of the bucket symbols b (each <= 40).
   * @param {Int32Array} b
   * @returns {Float64Array}
   */
  expGolomb(b) {
    const out = new Float64Array(b.length);
    const buf = this.buf;
    const start = this.start;
    const total = 8 * this.nbytes;
    let used = this.used;
    for (let i = 0; i < b.length; i++) {
      const w = b[i];
      if (used + w > total) throw fail('raw-bit section is truncated', start + this.nbytes);
      let v = 0;
      for (let k = 0; k < w; k++) {
        const bit = used + k;
        v = v * 2 + ((buf[start + (bit >> 3)] >> (7 - (bit & 7))) & 1);
      }
      used += w;
      this.used = used;
      out[i] = 2 ** w - 1 + v;
    }
    return out;
  }

  finish() {
    const need = Math.ceil(this.used / 8);
    if (this.nbytes !== need) throw fail(`raw-bit section has ${this.nbytes} bytes, expected ${need}`, this.start);
    if (this.used % 8 && this.buf[this.start + need - 1] & ((1 << (8 - (this.used % 8))) - 1)) {
      throw fail('non-zero padding bits in the raw-bit section', this.start + need - 1);
    }
  }
}

/**
 * §7.3 ADJACENCY.
 * @param {Uint8Array} p
 * @param {number} nv
 * @param {number} nf
 * @param {number} nc
 * @returns {Faces}
 */
function decodeAdjacency(p, nv, nf, nc) {
  if (nc > CORNERS_PER_BYTE * p.length) throw fail(`${nc} corners cannot come from a ${p.length}-byte ADJACENCY payload`, 0);
  if (p.length < 2) throw fail('truncated ADJACENCY header', p.length);
  if (p[1] !== 0) throw fail(`unknown ADJACENCY flags ${p[1]}`, 1);
  let pos = 2;
  const kindCounts = new Float64Array(N_KIND_CTX);
  let sum = 0;
  for (let c = 0; c < N_KIND_CTX; c++) {
    [kindCounts[c], pos] = readVarint(p, pos, nc, 9, CHUNK);
    sum += kindCounts[c];
  }
  if (sum !== nc) throw fail(`kind counts add up to ${sum}, not ${nc}`, 2);
  /** @type {(Int32Array|null)[]} */
  const tables = [];
  /** @type {number[]} */
  const tablePos = [];
  for (let s = 0; s < N_STREAMS; s++) {
    tablePos.push(pos);
    let t;
    [t, pos] = readTable(p, pos, alphabet(s));
    tables.push(t);
  }
  let words, nbytes;
  [words, nbytes, pos] = readRangeSection(p, pos);
  const rangePos = pos;
  const dec = rangeState(words);
  const bits = new BitReader(p, pos + nbytes);

  /**
   * @param {number} s stream
   * @param {number} count symbols
   * @returns {Int32Array}
   */
  const get = (s, count) => {
    const out = new Int32Array(count);
    if (count === 0) return out;
    const cdf = tables[s];
    if (cdf === null) throw fail(`${count} symbols to decode but the frequency table is empty`, tablePos[s]);
    if (!rangeDecodeAll(dec, words, cdf, 0, alphabet(s), out)) throw fail('invalid range-coded data (quantile outside the model)', tablePos[s]);
    return out;
  };
  /**
   * Exp-Golomb values of bucket symbols, raw bits from the raw-bit section.
   * @param {Int32Array} b
   * @returns {Float64Array}
   */
  const merge = (b) => bits.expGolomb(b);
  /**
   * @param {Float64Array} z
   * @returns {Float64Array}
   */
  const unzigzag = (z) => {
    for (let i = 0; i < z.length; i++) z[i] = z[i] % 2 === 0 ? z[i] / 2 : -(z[i] + 1) / 2;
    return z;
  };

  const sizeB = get(S_SIZE, nf);
  const sizeV = merge(sizeB);
  const sizes = new Uint32Array(nf);
  let total = 0;
  const rotCounts = new Float64Array(MAX_ROT + 1);
  for (let f = 0; f < nf; f++) {
    const s = 3 + sizeV[f];
    if (s > nc) throw fail(`decoded face size ${s} exceeds ${nc} corners`, rangePos);
    sizes[f] = s;
    total += s;
    if (s <= MAX_ROT) rotCounts[s]++;
  }
  if (nf && total !== nc) throw fail(`decoded face sizes add up to ${total}, not ${nc}`, rangePos);
  /** @type {Int32Array[]} */
  const rots = [];
  for (let k = 3; k <= MAX_ROT; k++) rots.push(get(S_ROT + k - 3, rotCounts[k]));
  /** @type {Int32Array[]} */
  const kinds = [];
  let nNew = 0;
  const nFar = new Float64Array(N_KIND_CTX);
  for (let c = 0; c < N_KIND_CTX; c++) {
    const kd = get(S_KIND + c, kindCounts[c]);
    kinds.push(kd);
    nNew += countKind(kd, 0);
    nFar[c] = countKind(kd, 3);
  }
  const nFar0 = nFar[0] + nFar[5];
  let nFar1 = 0;
  for (let c = 0; c < N_KIND_CTX; c++) nFar1 += nFar[c];
  nFar1 -= nFar0;
  const newB = get(S_NEW, nNew);
  const f0B = get(S_FAR0, nFar0);
  const f1B = get(S_FAR1, nFar1);
  const newD = unzigzag(merge(newB));
  const far0 = unzigzag(merge(f0B));
  const far1 = unzigzag(merge(f1B));
  bits.finish();
  const newLabels = new Float64Array(nNew);
  let label = -1;
  for (let i = 0; i < nNew; i++) {
    label += 1 + newD[i];
    if (label < 0 || label >= nv) throw fail('a new-vertex label lies outside the vertex range', rangePos);
    newLabels[i] = label;
  }
  const indices = walk(nv, sizes, rots, kinds, newLabels, far0, far1, nc, rangePos);
  return { sizes, indices };
}

/**
 * @param {Int32Array} kd kind symbols
 * @param {number} kind
 * @returns {number} how many are `kind`
 */
function countKind(kd, kind) {
  let n = 0;
  for (let i = 0; i < kd.length; i++) if (kd[i] === kind) n++;
  return n;
}

/**
 * The corner walk of §7.3.3.
 * @param {number} nv
 * @param {Uint32Array} sizes
 * @param {Int32Array[]} rots ROT_3 .. ROT_8 symbols
 * @param {Int32Array[]} kinds KIND_0 .. KIND_9 symbols
 * @param {Float64Array} newLabels
 * @param {Float64Array} far0
 * @param {Float64Array} far1
 * @param {number} nc
 * @param {number} errPos offset for errors
 * @returns {Uint32Array}
 */
function walk(nv, sizes, rots, kinds, newLabels, far0, far1, nc, errPos) {
  const oin = new Int32Array(nv).fill(-1);
  const oout = new Int32Array(nv).fill(-1);
  const open = new OpenSet(nc);
  const out = new Uint32Array(nc);
  const rotPos = new Int32Array(MAX_ROT + 1);
  const kindPos = new Int32Array(N_KIND_CTX);
  const g = new Uint32Array(MAX_ROT);
  let iNew = 0;
  let iFar0 = 0;
  let iFar1 = 0;
  let base = 0;
  /** @type {boolean} */
  let lnew = false;
  /**
   * @param {string} m
   * @param {number} f
   * @returns {FormatError}
   */
  const err = (m, f) => fail(`corrupt corner stream: ${m} (face ${f})`, errPos);
  for (let f = 0; f < sizes.length; f++) {
    const k = sizes[f];
    if (base + k > nc) throw err('faces overrun the corner count', f);
    let r = 0;
    if (k <= MAX_ROT) {
      const rs = rots[k - 3];
      if (rotPos[k] >= rs.length) throw err('a symbol stream ends early', f);
      r = rs[rotPos[k]++];
      if (r < 0 || r >= k) throw err('rotation outside the face', f);
    }
    let pnew = true;
    /** @type {number} */
    const off = lnew ? 5 : 0;
    for (let j = 0; j < k; j++) {
      const c = base + j;
      /** @type {number} */
      const ctx = j === 0 ? off : off + (j < k - 1 ? 1 : 3) + (pnew ? 0 : 1);
      /** @type {Int32Array} */
      const kd = kinds[ctx];
      if (kindPos[ctx] >= kd.length) throw err('a symbol stream ends early', f);
      /** @type {number} */
      const s = kd[kindPos[ctx]++];
      pnew = s === 0;
      let x;
      if (s === 0) {
        if (iNew >= newLabels.length) throw err('a symbol stream ends early', f);
        x = newLabels[iNew++];
      } else if (s === 1) {
        if (c === 0) throw err('IN before any corner', f);
        x = oin[out[c - 1]];
      } else if (s === 2) {
        if (j === 0) throw err('OUT at the first corner of a face', f);
        x = oout[out[base]];
      } else if (s === 3) {
        let d;
        if (j === 0) {
          if (iFar0 >= far0.length) throw err('a symbol stream ends early', f);
          d = far0[iFar0++];
        } else {
          if (iFar1 >= far1.length) throw err('a symbol stream ends early', f);
          d = far1[iFar1++];
        }
        x = (c ? out[c - 1] : 0) + d;
      } else {
        if (s - 3 > c) throw err('NEAR reaches before the first corner', f);
        x = out[c - (s - 3)];
      }
      if (!(x >= 0 && x < nv)) throw fail(`a decoded index lies outside the vertex range (face ${f})`, errPos);
      out[c] = x;
    }
    lnew = pnew;
    if (r) {
      for (let i = 0; i < k; i++) g[i] = out[base + i];
      for (let i = 0; i < k; i++) out[base + i] = g[(i - r + k) % k];
    }
    for (let i = 0; i < k; i++) {
      const a = out[base + i];
      const b = out[base + (i + 1 < k ? i + 1 : 0)];
      if (open.closeOrOpen(a, b, nv)) {
        if (oout[b] === a) oout[b] = -1;
        if (oin[a] === b) oin[a] = -1;
      } else {
        oout[a] = b;
        oin[b] = a;
      }
    }
    base += k;
  }
  let left = base !== nc || iNew !== newLabels.length || iFar0 !== far0.length || iFar1 !== far1.length;
  for (let c = 0; c < N_KIND_CTX; c++) if (kindPos[c] !== kinds[c].length) left = true;
  if (left) throw err('symbols left over after the last face', sizes.length);
  return out;
}

// ------------------------------------------------------------------ §7.6 TRAVERSAL

const T_GATE_MODELS = 7;
const T_KIND_MODELS = 56;
const T_SYMBOLS = 8;
const T_KIND_ALPHABET = 5;
const T_GATE_ESC = 7;
const T_MAX_WALK = 64;
const T_STEP = 32;
const T_LIMIT = 8192;

const T_ERRORS = [
  '',
  'a symbol stream ends early',
  "a component starts with 'no face'",
  'more NEW vertices than the vertex count',
  'IN or WALK without a previous corner, or along a missing open half-edge',
  "OUT at a component's first face or without an open half-edge",
  'WALK longer than 64 steps',
  'ABS label outside the vertices decoded so far',
  'faces overrun the corner count',
  'symbols left over after the last face',
  'invalid range-coded data (quantile outside the model)',
  'kind symbol outside its alphabet',
];

/**
 * §7.6 TRAVERSAL: faces in canonical (traversal) order.
 * @param {Uint8Array} p
 * @param {number} nv
 * @param {number} nf
 * @param {number} nc
 * @returns {Faces}
 */
function decodeTraversal(p, nv, nf, nc) {
  if (nc > CORNERS_PER_BYTE * p.length) throw fail(`${nc} corners cannot come from a ${p.length}-byte TRAVERSAL payload`, 0);
  if (p.length < 2) throw fail('truncated TRAVERSAL header', p.length);
  if (p[1] !== 0) throw fail(`unknown TRAVERSAL flags ${p[1]}`, 1);
  let pos = 2;
  const counts = [0, 0, 0];
  for (let s = 0; s < 3; s++) [counts[s], pos] = readVarint(p, pos, nc, 9, CHUNK);
  /** @type {(Int32Array|null)[]} */
  const tables = [];
  /** @type {number[]} */
  const tablePos = [];
  for (let s = 0; s < 3; s++) {
    tablePos.push(pos);
    let t;
    [t, pos] = readTable(p, pos, EG_ALPHABET);
    tables.push(t);
  }
  let words, nbytes;
  [words, nbytes, pos] = readRangeSection(p, pos);
  const rangePos = pos;
  const dec = rangeState(words);
  const bits = new BitReader(p, pos + nbytes);
  /** @type {Int32Array[]} */
  const buckets = [];
  for (let s = 0; s < 3; s++) {
    const b = new Int32Array(counts[s]);
    if (counts[s]) {
      const cdf = tables[s];
      if (cdf === null) throw fail(`${counts[s]} symbols to decode but the frequency table is empty`, tablePos[s]);
      if (!rangeDecodeAll(dec, words, cdf, 0, EG_ALPHABET, b)) throw fail('invalid range-coded data (quantile outside the model)', tablePos[s]);
    }
    buckets.push(b);
  }
  const values = buckets.map((b) => bits.expGolomb(b));
  bits.finish();
  const faces = traverse(nv, nf, nc, dec, words, values[0], values[1], values[2], rangePos);
  const extra = dec[4] - Math.max(words.length, 2); // the next-word index (rangeState slot 4)
  if (extra < 0 || extra > 1) throw fail('corrupt TRAVERSAL stream: the range-coded section does not end with the last face', rangePos);
  return faces;
}

/**
 * A range-coded section (§7.2; ADJACENCY, TRAVERSAL, LABELLED): its byte length (a varint, a multiple of 4,
 * within the payload) and its little-endian u32 words.
 * @param {Uint8Array} p payload
 * @param {number} pos offset of the length varint
 * @returns {[Uint32Array, number, number]} the words, the byte length, the words' offset
 */
function readRangeSection(p, pos) {
  let nbytes;
  [nbytes, pos] = readVarint(p, pos, p.length, 9, CHUNK);
  if (nbytes % 4) throw fail(`range-coded section length ${nbytes} is not a multiple of 4`, pos);
  if (pos + nbytes > p.length) throw fail('range-coded section runs past the end of the payload', pos);
  const words = new Uint32Array(nbytes / 4);
  for (let i = 0; i < words.length; i++) {
    const q = pos + 4 * i;
    words[i] = (p[q] | (p[q + 1] << 8) | (p[q + 2] << 16) | (p[q + 3] << 24)) >>> 0;
  }
  return [words, nbytes, pos];
}

/**
 * One symbol with adaptive model `m` of `width` symbols (§7.6.2; LABELLED's 32-symbol models
 * follow the same rule, §7.7.2): its cdf from the counts, decode, update.
 * @param {Float64Array} dec range decoder state
 * @param {Uint32Array} words
 * @param {Float64Array} counts all models' counts, `width` per model
 * @param {number} m model
 * @param {number} width symbols per model (T_SYMBOLS or L_WIDTH)
 * @param {Int32Array} cdf scratch (width + 1 entries)
 * @param {Int32Array} sym scratch (1 entry)
 * @returns {number} the symbol, or -1 for invalid data
 */
function adaptiveSymbol(dec, words, counts, m, width, cdf, sym) {
  const at = m * width;
  fillCdf(counts, at, width, cdf, 0);
  if (!rangeDecodeAll(dec, words, cdf, 0, width, sym)) return -1;
  const s = sym[0];
  counts[at + s] += T_STEP;
  let total = 0;
  for (let i = 0; i < width; i++) total += counts[at + i];
  if (total > T_LIMIT) for (let i = 0; i < width; i++) counts[at + i] = Math.floor((counts[at + i] + 1) / 2);
  return s;
}

/**
 * The traversal of §7.6.3.
 * @param {number} nv
 * @param {number} nf
 * @param {number} nc
 * @param {Float64Array} dec range decoder state after the SIZE, WALK and ABS buckets
 * @param {Uint32Array} words
 * @param {Float64Array} sizeV SIZE values
 * @param {Float64Array} walkV WALK values
 * @param {Float64Array} absV ABS values
 * @param {number} errPos offset for errors
 * @returns {Faces}
 */
function traverse(nv, nf, nc, dec, words, sizeV, walkV, absV, errPos) {
  const oin = new Int32Array(nv).fill(-1);
  const oout = new Int32Array(nv).fill(-1);
  const open = new OpenSet(nc);
  const sizes = new Uint32Array(nf);
  const out = new Uint32Array(nc);
  const counts = new Float64Array((T_GATE_MODELS + T_KIND_MODELS) * T_SYMBOLS).fill(1);
  for (let m = T_GATE_MODELS; m < T_GATE_MODELS + T_KIND_MODELS; m++) {
    for (let s = T_KIND_ALPHABET; s < T_SYMBOLS; s++) counts[m * T_SYMBOLS + s] = 0;
  }
  const cdf = new Int32Array(T_SYMBOLS + 1);
  const sym = new Int32Array(1);
  const stU = new Int32Array(nc + 1);
  const stV = new Int32Array(nc + 1);
  let iSize = 0;
  let iWalk = 0;
  let iAbs = 0;
  let nNew = 0;
  let sp = 0;
  let nd = 0;
  let base = 0;
  let t = 0;
  /**
   * @param {number} code
   * @param {number} f
   * @returns {FormatError}
   */
  const err = (code, f) => fail(`corrupt TRAVERSAL stream: ${T_ERRORS[code]} (face ${f})`, errPos);
  while (nd < nf) {
    let gctx = 0;
    let u = -1;
    let v = -1;
    if (sp > 0) {
      sp--;
      u = stU[sp];
      v = stV[sp];
      if (!open.has(u, v)) continue;
      gctx = 1 + t;
    }
    const g = adaptiveSymbol(dec, words, counts, gctx, T_SYMBOLS, cdf, sym);
    if (g < 0) throw err(10, nd);
    if (g === 0) {
      if (gctx === 0) throw err(2, nd);
      t = 0;
      continue;
    }
    let k;
    if (g === T_GATE_ESC) {
      if (iSize >= sizeV.length) throw err(1, nd);
      k = 9 + sizeV[iSize++];
    } else {
      k = g + 2;
    }
    if (k > nc - base) throw err(8, nd);
    let first = 0;
    if (gctx) {
      out[base] = v;
      out[base + 1] = u;
      first = 2;
    }
    let lk = t;
    for (let j = first; j < k; j++) {
      const prev = j ? out[base + j - 1] : -1;
      let ctx;
      if (gctx === 0) {
        ctx = j === 0 ? 0 : 1;
      } else {
        const pp = k === 3 ? 0 : j < k - 1 ? 1 : 2;
        const w = oin[prev] < 0 ? 0 : oin[prev] === oout[v] ? 2 : 1;
        ctx = 2 + (pp * 6 + lk) * 3 + w;
      }
      const s = adaptiveSymbol(dec, words, counts, T_GATE_MODELS + ctx, T_SYMBOLS, cdf, sym);
      if (s < 0) throw err(10, nd);
      if (s >= T_KIND_ALPHABET) throw err(11, nd);
      let x;
      if (s === 0) {
        if (nNew >= nv) throw err(3, nd);
        x = nNew++;
      } else if (s === 1) {
        x = prev >= 0 ? oin[prev] : -1;
        if (x < 0) throw err(4, nd);
      } else if (s === 2) {
        x = gctx ? oout[v] : -1;
        if (x < 0) throw err(5, nd);
      } else if (s === 3) {
        if (iWalk >= walkV.length) throw err(1, nd);
        const m = 2 + walkV[iWalk++];
        if (m > T_MAX_WALK) throw err(6, nd);
        x = prev;
        for (let i = 0; i < m && x >= 0; i++) x = oin[x];
        if (x < 0) throw err(4, nd);
      } else {
        if (iAbs >= absV.length) throw err(1, nd);
        const z = absV[iAbs++];
        x = (prev >= 0 ? prev : nNew - 1) + (z % 2 === 0 ? z / 2 : -(z + 1) / 2);
        if (x < 0 || x >= nNew) throw err(7, nd);
      }
      out[base + j] = x;
      lk = 1 + s;
    }
    t = gctx === 0 ? 0 : lk;
    sizes[nd++] = k;
    let top = sp;
    for (let i = 0; i < k; i++) {
      const a = out[base + i];
      const b = out[base + (i + 1 < k ? i + 1 : 0)];
      if (open.closeOrOpen(a, b, nv)) {
        if (oout[b] === a) oout[b] = -1;
        if (oin[a] === b) oin[a] = -1;
      } else {
        oout[a] = b;
        oin[b] = a;
        stU[top] = a;
        stV[top] = b;
        top++;
      }
    }
    stU.subarray(sp, top).reverse();
    stV.subarray(sp, top).reverse();
    sp = top;
    base += k;
  }
  if (base !== nc || iSize !== sizeV.length || iWalk !== walkV.length || iAbs !== absV.length) throw err(9, nf);
  return { sizes, indices: out };
}

/** Set of open directed half-edges (a, b): open addressing on two u32 keys. */
class OpenSet {
  /**
   * @param {number} nc corners (at most one insertion each)
   */
  constructor(nc) {
    let size = 16;
    while (size < 2 * nc) size *= 2;
    this.mask = size - 1;
    this.ka = new Int32Array(size).fill(-1); // -1 empty, -2 removed
    this.kb = new Int32Array(size);
  }

  /**
   * @param {number} a
   * @param {number} b
   * @returns {number}
   */
  slot(a, b) {
    return (Math.imul(a, 0x9e3779b1) ^ Math.imul(b + 0x7f4a7c15, 0x85ebca6b)) >>> 0 & this.mask;
  }

  /**
   * Whether (a, b) is in the set.
   * @param {number} a
   * @param {number} b
   * @returns {boolean}
   */
  has(a, b) {
    const { ka, kb, mask } = this;
    let i = this.slot(a, b);
    while (ka[i] !== -1) {
      if (ka[i] === a && kb[i] === b) return true;
      i = (i + 1) & mask;
    }
    return false;
  }

  /**
   * Remove (b, a) and return true if present, else add (a, b) and return false.
   * @param {number} a
   * @param {number} b
   * @param {number} _nv
   * @returns {boolean}
   */
  closeOrOpen(a, b, _nv) {
    const { ka, kb, mask } = this;
    let i = this.slot(b, a);
    while (ka[i] !== -1) {
      if (ka[i] === b && kb[i] === a) {
        ka[i] = -2;
        return true;
      }
      i = (i + 1) & mask;
    }
    i = this.slot(a, b);
    while (ka[i] !== -1 && !(ka[i] === a && kb[i] === b)) i = (i + 1) & mask;
    ka[i] = a;
    kb[i] = b;
    return false;
  }
}

// ------------------------------------------------------------------ §7.7 LABELLED

const L_WIDTH = 32;
const L_MAX_ROT_SIZE = 8;
const L_ROT_MODELS = L_MAX_ROT_SIZE - 3;
const L_CONTEXTS = 16;

/**
 * `w` raw bits, MSB first, from a BitReader (w <= 32).
 * @param {BitReader} bits
 * @param {number} w
 * @returns {number}
 */
function rawBits(bits, w) {
  const total = 8 * bits.nbytes;
  if (bits.used + w > total) throw fail('raw-bit section is truncated', bits.start + bits.nbytes);
  let v = 0;
  for (let k = 0; k < w; k++) {
    const bit = bits.used + k;
    v = v * 2 + ((bits.buf[bits.start + (bit >> 3)] >> (7 - (bit & 7))) & 1);
  }
  bits.used += w;
  return v;
}

/**
 * §7.7 LABELLED: the TRAVERSAL faces (§7.6) with the input vertex labels and the first
 * corners of faces of 4 or more corners; faces in the traversal's order.
 * @param {Uint8Array} p
 * @param {number} nv
 * @param {number} nf
 * @param {number} nc
 * @returns {Faces}
 */
function decodeLabelled(p, nv, nf, nc) {
  if (nc > CORNERS_PER_BYTE * p.length) throw fail(`${nc} corners cannot come from a ${p.length}-byte LABELLED payload`, 0);
  if (p.length < 2) throw fail('truncated LABELLED header', p.length);
  if (p[1] !== 0) throw fail(`unknown LABELLED flags ${p[1]}`, 1);
  let pos = 2;
  const at0 = pos;
  let nInner;
  [nInner, pos] = readVarint(p, pos, p.length - pos, 9, CHUNK);
  if (pos + nInner > p.length) throw fail('LABELLED: the TRAVERSAL part runs past the end of the payload', at0);
  if (nInner === 0 || p[pos] !== 2) throw fail('LABELLED: the embedded payload is not a TRAVERSAL payload', pos);
  let canon;
  try {
    canon = decodeTraversal(p.subarray(pos, pos + nInner), nv, nf, nc);
  } catch (e) {
    if (!(e instanceof FormatError)) throw e;
    const msg = e.message.replace(/ \(chunk [^)]*\)$/, '');
    throw fail(`LABELLED: ${msg}`, pos + (e.offset ?? 0));
  }
  pos += nInner;
  const sizes = canon.sizes;
  const cidx = canon.indices;
  let nLabels = 0;
  for (let i = 0; i < cidx.length; i++) if (cidx[i] + 1 > nLabels) nLabels = cidx[i] + 1;
  const at = pos;
  let words, nbytes;
  [words, nbytes, pos] = readRangeSection(p, pos);
  const dec = rangeState(words);
  const counts = new Float64Array((L_ROT_MODELS + L_CONTEXTS) * L_WIDTH).fill(1);
  for (let m = 0; m < L_ROT_MODELS; m++) for (let s = m + 4; s < L_WIDTH; s++) counts[m * L_WIDTH + s] = 0;
  const cdf = new Int32Array(L_WIDTH + 1);
  const sym = new Int32Array(1);
  const rot = new Int32Array(nf);
  const invalid = 'corrupt LABELLED stream: invalid range-coded data (quantile outside the model)';
  const badRot = "corrupt LABELLED stream: a rotation not below its face's size";
  for (let f = 0; f < nf; f++) {
    const k = sizes[f];
    if (k >= 4 && k <= L_MAX_ROT_SIZE) {
      const s = adaptiveSymbol(dec, words, counts, k - 4, L_WIDTH, cdf, sym);
      if (s < 0) throw fail(invalid, pos);
      if (s >= k) throw fail(badRot, pos);
      rot[f] = s;
    }
  }
  const buckets = new Int32Array(nLabels);
  let prev = 0;
  for (let c = 0; c < nLabels; c++) {
    const s = adaptiveSymbol(dec, words, counts, L_ROT_MODELS + Math.min(prev, L_CONTEXTS - 1), L_WIDTH, cdf, sym);
    if (s < 0) throw fail(invalid, pos);
    if (s >= 30) throw fail('corrupt LABELLED stream: a label bucket above 29', pos);
    buckets[c] = s;
    prev = s;
  }
  const extra = dec[4] - Math.max(words.length, 2);
  if (extra < 0 || extra > 1) throw fail('corrupt LABELLED stream: the range-coded section does not end with the last label', at);
  const bits = new BitReader(p, pos + nbytes);
  for (let f = 0; f < nf; f++) {
    const k = sizes[f];
    if (k > L_MAX_ROT_SIZE) {
      let w = 0;
      for (let v = k - 1; v; v = Math.floor(v / 2)) w++;
      const r = rawBits(bits, w);
      if (r >= k) throw fail(badRot, bits.start);
      rot[f] = r;
    }
  }
  const z = bits.expGolomb(buckets);
  bits.finish();
  // input labels from the ranks among the unlabelled input indices (a Fenwick tree)
  const tree = new Int32Array(nv + 1);
  let top = 1;
  while (top * 2 <= nv) top *= 2;
  const x = new Uint32Array(nLabels);
  let pnext = 0;
  for (let c = 0; c < nLabels; c++) {
    const zc = z[c];
    const r = zc % 2 === 0 ? zc / 2 : -(zc + 1) / 2;
    let below = 0;
    for (let i = pnext; i > 0; i -= i & -i) below += tree[i];
    const q = pnext - below + r;
    if (q < 0 || q >= nv - c) throw fail(`corrupt LABELLED stream: label ${c}'s rank lies outside the unlabelled vertices`, bits.start);
    let posf = 0;
    let rem = q + 1;
    for (let step = top; step; step >>= 1) {
      const nxt = posf + step;
      if (nxt <= nv && step - tree[nxt] < rem) {
        posf = nxt;
        rem -= step - tree[nxt];
      }
    }
    x[c] = posf;
    for (let i = posf + 1; i <= nv; i += i & -i) tree[i]++;
    pnext = posf + 1;
  }
  const out = new Uint32Array(cidx.length);
  let base = 0;
  for (let f = 0; f < nf; f++) {
    const k = sizes[f];
    const r = rot[f];
    for (let j = 0; j < k; j++) out[base + j] = x[cidx[base + ((j + r) % k)]];
    base += k;
  }
  return { sizes, indices: out };
}
