/**
 * Residual streams (docs/format.md §6.5): context-adaptive models over the layers of a
 * stencil, range-decoded (§7.2.3), escapes as zig-zag LEB128.
 * @module
 */
import { FormatError } from './errors.js';
import { u32 } from './bytes.js';
import { fillCdf, fillCdfFrom } from './rangecoder.js';
import { WASM_BASE64 } from './wasm/residuals.wasm.js';

const MAX_SYMBOL = 20;
const ALPHABET = 2 * MAX_SYMBOL + 2; // 42
const ESCAPE = ALPHABET - 1;
const CDF_W = ALPHABET + 1;
const CONTEXT_THRESHOLDS = [1, 5, 9, 13, 21, 33, 49, 73, 105, 161, 257, 481];
const CONTEXTS = CONTEXT_THRESHOLDS.length + 2; // 14
const ACTIVITY_THRESHOLDS = [2, 6, 16, 40, 96];
export const MODELS = CONTEXTS * (ACTIVITY_THRESHOLDS.length + 1); // 84
const COUNT_STEP = 64;
const PRIOR_DECAY = [128, 23, 40, 78, 104, 132, 161, 184, 203, 217, 229, 238, 245, 250];
const PRIOR_WEIGHT = 8 * COUNT_STEP;
const MAX_ESCAPE_Z = 2 ** 47; // zig-zag of 2^46
const ONE24 = 16777216;
const INV24 = 1 / 16777216; // exact: multiplying by it is dividing by 2^24
const LUT_MAX = CONTEXT_THRESHOLDS[CONTEXT_THRESHOLDS.length - 1]; // 481

/** Prior counts `(CONTEXTS, ALPHABET)`, integers only. */
export const PRIOR = (() => {
  const out = new Float64Array(CONTEXTS * ALPHABET);
  for (let ctx = 0; ctx < CONTEXTS; ctx++) {
    const num = PRIOR_DECAY[ctx];
    const mag = [2 ** 20];
    for (let i = 0; i <= MAX_SYMBOL; i++) mag.push(Math.floor((mag[i] * num) / 256));
    const shape = [];
    for (let s = -MAX_SYMBOL; s <= MAX_SYMBOL; s++) shape.push(mag[Math.abs(s)]);
    shape.push(Math.floor((mag[MAX_SYMBOL + 1] * 256) / (256 - num)));
    let total = 0;
    for (const x of shape) total += x;
    for (let s = 0; s < ALPHABET; s++) out[ctx * ALPHABET + s] = Math.max(1, Math.floor((shape[s] * PRIOR_WEIGHT) / total));
  }
  return out;
})();

/** Context of a level floor(16 A / m), 0..481 (levels beyond map to 13). */
const CTX_LUT = (() => {
  const lut = new Uint8Array(LUT_MAX + 1);
  for (let l = 0; l <= LUT_MAX; l++) {
    let c = 1;
    for (const t of CONTEXT_THRESHOLDS) if (t <= l) c++;
    lut[l] = c;
  }
  return lut;
})();

/**
 * @param {number} wp
 * @param {string} chunk
 * @param {number} offset
 * @returns {FormatError}
 */
function invalid(wp, chunk, offset) {
  return new FormatError(`invalid range-coded data (word byte ${4 * (wp - 2)})`, chunk, offset);
}

/** Scratch of readEscape: the value read. */
const ESC = new Float64Array(1);

/**
 * One escape value at `ep`: zig-zag LEB128, at most 8 bytes, |r| <= 2^46 (§6.5); the value
 * goes to `res[0]`, the position after it is returned.
 * @param {Uint8Array} payload
 * @param {number} ep
 * @param {number} escEnd
 * @param {number} esc0 start of the escape bytes (for messages)
 * @param {string} chunk
 * @param {number} offset
 * @param {Float64Array} res
 * @returns {number}
 */
function readEscape(payload, ep, escEnd, esc0, chunk, offset, res) {
  const start = ep;
  let z = 0;
  let mul = 1;
  for (let nb = 0; ; nb++) {
    if (nb >= 8) throw new FormatError(`escape varint longer than 8 bytes at escape byte ${start - esc0}`, chunk, offset + start);
    if (ep >= escEnd) throw new FormatError(`truncated escape varint at escape byte ${start - esc0}`, chunk, offset + start);
    const b = payload[ep++];
    z += (b & 0x7f) * mul;
    mul *= 128;
    if (!(b & 0x80)) break;
  }
  if (z > MAX_ESCAPE_Z) throw new FormatError(`escape value above 2^47 at escape byte ${start - esc0}`, chunk, offset + start);
  res[0] = z % 2 === 0 ? z / 2 : -(z + 1) / 2;
  return ep;
}

/**
 * Parent activity classes `(V, 3)` for the next chunk from a chunk's residuals `(V, 3K)`
 * (rows in processing order); null when K = 0 (activity 0 everywhere).
 * @param {Float64Array} resid
 * @param {number} rows
 * @param {number} k fields K of that chunk
 * @returns {Uint8Array|null}
 */
export function parentActivity(resid, rows, k) {
  if (k === 0) return null;
  const out = new Uint8Array(rows * 3);
  const cols = 3 * k;
  for (let i = 0; i < rows; i++) {
    for (let c = 0; c < 3; c++) {
      let tot = 0;
      for (let f = 0; f < k; f++) tot += Math.abs(resid[i * cols + 3 * f + c]);
      const level = Math.floor((16 * tot) / k);
      let a = 0;
      while (a < ACTIVITY_THRESHOLDS.length && ACTIVITY_THRESHOLDS[a] <= level) a++;
      out[i * 3 + c] = a;
    }
  }
  return out;
}

/** @type {{counts: Float64Array, cdf: Int32Array, totals: Float64Array, tops: Int32Array} | null} */
let INITIAL = null;

/**
 * The prior counts of the 84 models and their tables (§6.5), computed once.
 * @returns {{counts: Float64Array, cdf: Int32Array, totals: Float64Array, tops: Int32Array}}
 */
function initialModels() {
  if (INITIAL) return INITIAL;
  const counts = new Float64Array(MODELS * ALPHABET);
  for (let m = 0; m < MODELS; m++) counts.set(PRIOR.subarray((m % CONTEXTS) * ALPHABET, (m % CONTEXTS + 1) * ALPHABET), m * ALPHABET);
  const cdf = new Int32Array(MODELS * CDF_W);
  for (let m = 0; m < MODELS; m++) fillCdf(counts, m * ALPHABET, ALPHABET, cdf, m * CDF_W);
  const totals = new Float64Array(MODELS);
  const tops = new Int32Array(MODELS);
  for (let m = 0; m < MODELS; m++) {
    for (let j = 0; j < ALPHABET; j++) {
      const x = counts[m * ALPHABET + j];
      totals[m] += x;
      if (x > counts[m * ALPHABET + tops[m]]) tops[m] = j;
    }
  }
  INITIAL = { counts, cdf, totals, tops };
  return INITIAL;
}

/** Range decoder state slots of decodeResiduals (one Float64Array, see rangecoder.js). */
const R_H = 0; // range = rH 2^24 + rL while big
const R_L = 1;
const D_H = 2; // diff = dH 2^24 + dL while big
const D_L = 3;
const RNG = 4; // range, diff as plain numbers while range < 2^53
const DIF = 5;
const BIG = 6; // 1: the split form is current
const WP = 7; // next word
const EP = 8; // next escape byte

/**
 * Decode one residual stream: `(V, nCols)` residuals, rows in processing order.
 * @param {Uint8Array} payload the residual stream (u32 W, words, u32 E, escapes), exactly
 * @param {import('./stencils.js').Stencils} st
 * @param {number} nCols columns 3K (or 3 + K, 3n)
 * @param {Uint8Array|null} act parent activity `(V, 3)` or null (0)
 * @param {string} chunk name for errors
 * @param {number} offset stream offset of `payload[0]`
 * @returns {Float64Array}
 */
export function decodeResiduals(payload, st, nCols, act, chunk, offset) {
  if (payload.length < 4) throw new FormatError('residual stream truncated', chunk, offset);
  const nWords = u32(payload, 0);
  const endWords = 4 + 4 * nWords;
  if (endWords + 4 > payload.length) {
    throw new FormatError(`range-coder word count ${nWords} exceeds the payload`, chunk, offset);
  }
  const words = new Uint32Array(nWords);
  for (let i = 0; i < nWords; i++) words[i] = u32(payload, 4 + 4 * i);
  const nEsc = u32(payload, endWords);
  const esc0 = endWords + 4;
  if (nEsc !== payload.length - esc0) {
    throw new FormatError(
      `escape stream length ${nEsc} does not match the ${payload.length - esc0} bytes left`, chunk, offset + endWords);
  }
  const escEnd = payload.length;
  const V = st.vertices;
  const C = nCols;
  if (wasmWanted && C > 0 && V > 0) {
    const w = decodeWasm(payload, st, C, act, chunk, offset, esc0, escEnd);
    if (w) return w;
  }
  const out = new Float64Array(V * C);
  const s = new Float64Array(9);
  s[EP] = esc0;
  if (C > 0 && V > 0) {
    // every residual stream starts from the same counts and tables: copies of one
    const init = initialModels();
    const counts = init.counts.slice();
    const cdf = init.cdf.slice();
    const totals = init.totals.slice(); // each model's count sum and first largest count, kept
    const tops = init.tops.slice(); // as symbols are coded (the table refresh needs them)
    const changed = new Uint8Array(MODELS); // coded in this layer
    const stale = new Uint8Array(MODELS); // table older than the counts (refreshed when next used)
    const acc = new Float64Array(C);
    const mrow = new Int32Array(C);
    const { layerStart, termPtr, termRow } = st;
    // range decoder state: diff = dH 2^24 + dL, range = rH 2^24 + rL (see rangecoder.js)
    s[R_H] = 1099511627775;
    s[R_L] = ONE24 - 1;
    const w0 = nWords > 0 ? words[0] : 0;
    const w1 = nWords > 1 ? words[1] : 0;
    s[D_H] = w0 * 256 + (w1 >>> 24);
    s[D_L] = w1 & 0xffffff;
    s[WP] = 2;
    s[BIG] = 1;
    // the loops over rows and symbols live in small functions: V8 optimizes those after a
    // few calls, where one large function would run interpreted until an OSR compile
    for (let L = 0; L + 1 < layerStart.length; L++) {
      decodeLayer(s, out, layerStart[L], layerStart[L + 1], C, act, termPtr, termRow, acc, mrow, counts, totals, tops, cdf, stale, changed, words, nWords, payload, escEnd, esc0, chunk, offset);
      endLayer(changed, stale);
    }
  }
  const ep = s[EP];
  if (ep !== escEnd) throw new FormatError(`${escEnd - ep} unused escape bytes`, chunk, offset + ep);
  return out;
}

/**
 * Models of the counts changed in a layer become stale (refreshed when next used).
 * @param {Uint8Array} changed
 * @param {Uint8Array} stale
 */
function endLayer(changed, stale) {
  for (let m = 0; m < MODELS; m++) {
    if (changed[m]) {
      changed[m] = 0;
      stale[m] = 1;
    }
  }
}

/**
 * Magnitude contexts of a row's columns into `mrow` (activity 0).
 * @param {Float64Array} out residuals so far
 * @param {number} C columns
 * @param {Int32Array} termRow
 * @param {number} t0 first term of the row
 * @param {number} t1 end of its terms
 * @param {Float64Array} acc scratch `(C,)`
 * @param {Int32Array} mrow `(C,)` model ids
 */
function rowModels(out, C, termRow, t0, t1, acc, mrow) {
  if (t1 === t0) {
    mrow.fill(0);
    return;
  }
  termSums(out, C, termRow, t0, t1, acc);
  const cnt = t1 - t0;
  const cap = LUT_MAX * cnt;
  const inv = 1 / cnt;
  for (let j = 0; j < C; j++) mrow[j] = context(16 * acc[j], cnt, cap, inv);
}

/**
 * Models of a row's columns into `mrow` with the parent activity `act[a .. a + 3)`.
 * @param {Float64Array} out
 * @param {number} C
 * @param {Int32Array} termRow
 * @param {number} t0
 * @param {number} t1
 * @param {Float64Array} acc
 * @param {Int32Array} mrow
 * @param {Uint8Array} act
 * @param {number} a
 */
function rowModelsAct(out, C, termRow, t0, t1, acc, mrow, act, a) {
  if (C <= 3 && t1 > t0) {
    rowModelsActNarrow(out, C, termRow, t0, t1, mrow, act, a);
    return;
  }
  const a0 = act[a] * CONTEXTS;
  const a1 = act[a + 1] * CONTEXTS;
  const a2 = act[a + 2] * CONTEXTS;
  if (t1 === t0) {
    for (let j = 0; j < C; j++) {
      const c3 = j % 3;
      mrow[j] = c3 === 0 ? a0 : c3 === 1 ? a1 : a2;
    }
    return;
  }
  termSums(out, C, termRow, t0, t1, acc);
  const cnt = t1 - t0;
  const cap = LUT_MAX * cnt;
  const inv = 1 / cnt;
  for (let j = 0; j < C; j++) {
    const c3 = j % 3;
    mrow[j] = (c3 === 0 ? a0 : c3 === 1 ? a1 : a2) + context(16 * acc[j], cnt, cap, inv);
  }
}

/**
 * rowModelsAct for at most 3 columns (a v1.2 refinement group: one stream per group, so
 * most rows of such a stream have 1-3 symbols): the sums in locals, no scratch array.
 * @param {Float64Array} out
 * @param {number} C 1..3
 * @param {Int32Array} termRow
 * @param {number} t0
 * @param {number} t1 > t0
 * @param {Int32Array} mrow
 * @param {Uint8Array} act
 * @param {number} a
 */
function rowModelsActNarrow(out, C, termRow, t0, t1, mrow, act, a) {
  let s0 = 0;
  let s1 = 0;
  let s2 = 0;
  for (let t = t0; t < t1; t++) {
    const r = termRow[t] * C;
    s0 += Math.abs(out[r]);
    if (C > 1) s1 += Math.abs(out[r + 1]);
    if (C > 2) s2 += Math.abs(out[r + 2]);
  }
  const cnt = t1 - t0;
  const cap = LUT_MAX * cnt;
  const inv = 1 / cnt;
  mrow[0] = act[a] * CONTEXTS + context(16 * s0, cnt, cap, inv);
  if (C > 1) mrow[1] = act[a + 1] * CONTEXTS + context(16 * s1, cnt, cap, inv);
  if (C > 2) mrow[2] = act[a + 2] * CONTEXTS + context(16 * s2, cnt, cap, inv);
}

/**
 * acc[j] = sum over the terms t of |out[termRow[t] C + j]|.
 * @param {Float64Array} out
 * @param {number} C
 * @param {Int32Array} termRow
 * @param {number} t0
 * @param {number} t1
 * @param {Float64Array} acc
 */
function termSums(out, C, termRow, t0, t1, acc) {
  acc.fill(0);
  for (let t = t0; t < t1; t++) {
    const r = termRow[t] * C;
    let j = 0;
    for (; j + 4 <= C; j += 4) {
      acc[j] += Math.abs(out[r + j]);
      acc[j + 1] += Math.abs(out[r + j + 1]);
      acc[j + 2] += Math.abs(out[r + j + 2]);
      acc[j + 3] += Math.abs(out[r + j + 3]);
    }
    for (; j < C; j++) acc[j] += Math.abs(out[r + j]);
  }
}

/**
 * Context of the level floor(lev / cnt) (exact: float estimate, one correction).
 * @param {number} lev 16 A
 * @param {number} cnt terms m
 * @param {number} cap LUT_MAX m
 * @param {number} inv 1 / m
 * @returns {number}
 */
function context(lev, cnt, cap, inv) {
  if (lev >= cap) return CTX_LUT[LUT_MAX];
  let l = Math.floor(lev * inv);
  if (l * cnt > lev) l--;
  else if ((l + 1) * cnt <= lev) l++;
  return CTX_LUT[l];
}

/**
 * Range-decode the rows [i0, i1) of a layer (§7.2.3) into `out[i0 C .. i1 C)`. Two exact
 * representations of the state: while range < 2^53, `rng` and `dif` are plain numbers;
 * above, H * 2^24 + L splits.
 * @param {Float64Array} s decoder state (R_H .. EP)
 * @param {Float64Array} out
 * @param {number} i0 first row
 * @param {number} i1 end row
 * @param {number} C
 * @param {Uint8Array|null} act
 * @param {Int32Array} termPtr
 * @param {Int32Array} termRow
 * @param {Float64Array} acc scratch
 * @param {Int32Array} mrow scratch: model ids of a row
 * @param {Float64Array} counts
 * @param {Float64Array} totals per model: sum of its counts
 * @param {Int32Array} tops per model: first index of its largest count
 * @param {Int32Array} cdf
 * @param {Uint8Array} stale
 * @param {Uint8Array} changed
 * @param {Uint32Array} words
 * @param {number} nWords
 * @param {Uint8Array} payload
 * @param {number} escEnd
 * @param {number} esc0
 * @param {string} chunk
 * @param {number} offset
 */
function decodeLayer(s, out, i0, i1, C, act, termPtr, termRow, acc, mrow, counts, totals, tops, cdf, stale, changed, words, nWords, payload, escEnd, esc0, chunk, offset) {
  let rH = s[R_H];
  let rL = s[R_L];
  let dH = s[D_H];
  let dL = s[D_L];
  let rng = s[RNG];
  let dif = s[DIF];
  let big = s[BIG] === 1;
  let wp = s[WP];
  for (let i = i0; i < i1; i++) {
    const t0 = termPtr[i];
    const t1 = termPtr[i + 1];
    if (act) rowModelsAct(out, C, termRow, t0, t1, acc, mrow, act, 3 * i);
    else rowModels(out, C, termRow, t0, t1, acc, mrow);
    const row = i * C;
    for (let j = 0; j < C; j++) {
      const m = mrow[j];
      const base = m * CDF_W;
      if (stale[m]) {
        // counts changed in an earlier layer: refresh this model's table before its use
        stale[m] = 0;
        fillCdfFrom(counts, m * ALPHABET, ALPHABET, totals[m], tops[m], cdf, base);
      }
      let scale;
      let quantile;
      let rem;
      if (big) {
        scale = rH;
        if (dH >= scale) throw invalid(wp, chunk, offset);
        if (dH < 536870912) {
          const num = dH * ONE24 + dL;
          quantile = Math.floor(num / scale);
          rem = num - quantile * scale;
          if (rem < 0) { quantile--; rem += scale; } else if (rem >= scale) { quantile++; rem -= scale; }
        } else {
          const num1 = dH * 4096 + (dL >>> 12);
          let q1 = Math.floor(num1 / scale);
          rem = num1 - q1 * scale;
          if (rem < 0) { q1--; rem += scale; } else if (rem >= scale) { q1++; rem -= scale; }
          const num2 = rem * 4096 + (dL & 4095);
          let q2 = Math.floor(num2 / scale);
          rem = num2 - q2 * scale;
          if (rem < 0) { q2--; rem += scale; } else if (rem >= scale) { q2++; rem -= scale; }
          quantile = q1 * 4096 + q2;
        }
      } else {
        scale = Math.floor(rng * INV24);
        if (dif >= scale * ONE24) throw invalid(wp, chunk, offset);
        quantile = Math.floor(dif / scale);
        rem = dif - quantile * scale;
        if (rem < 0) { quantile--; rem += scale; } else if (rem >= scale) { quantile++; rem -= scale; }
      }
      let sym = MAX_SYMBOL;
      if (quantile < cdf[base + sym]) {
        sym--;
        while (quantile < cdf[base + sym]) sym--;
      } else {
        while (quantile >= cdf[base + sym + 1]) sym++;
      }
      const lo = cdf[base + sym];
      const q = cdf[base + sym + 1] - lo;
      const tq = quantile - lo;
      if (big) {
        const sh = Math.floor(scale * INV24);
        const sl = scale - sh * ONE24;
        const x = q * sl;
        const xh = Math.floor(x * INV24);
        rH = q * sh + xh;
        rL = x - xh * ONE24;
        const y = tq * sl + rem;
        const yh = Math.floor(y * INV24);
        dH = tq * sh + yh;
        dL = y - yh * ONE24;
        if (rH < 536870912) {
          big = false;
          rng = rH * ONE24 + rL;
          dif = dH * ONE24 + dL;
        }
      } else {
        dif = tq * scale + rem;
        rng = q * scale;
      }
      if (!big && rng < 4294967296) {
        const w = wp < nWords ? words[wp] : 0;
        wp++;
        if (rng < 2097152) {
          rng *= 4294967296;
          dif = dif * 4294967296 + w;
        } else {
          big = true;
          rH = rng * 256;
          rL = 0;
          dH = dif * 256 + (w >>> 24);
          dL = w & 0xffffff;
        }
      }
      const ci = m * ALPHABET + sym;
      const grown = counts[ci] + COUNT_STEP;
      counts[ci] = grown;
      totals[m] += COUNT_STEP;
      const tp = tops[m];
      if (grown > counts[m * ALPHABET + tp] || (grown === counts[m * ALPHABET + tp] && sym < tp)) tops[m] = sym;
      changed[m] = 1;
      if (sym !== ESCAPE) {
        out[row + j] = sym - MAX_SYMBOL;
        continue;
      }
      // escape: zig-zag LEB128 (kept out of this loop: rare)
      s[EP] = readEscape(payload, s[EP], escEnd, esc0, chunk, offset, ESC);
      out[row + j] = ESC[0];
    }
  }
  s[R_H] = rH;
  s[R_L] = rL;
  s[D_H] = dH;
  s[D_L] = dL;
  s[RNG] = rng;
  s[DIF] = dif;
  s[BIG] = big ? 1 : 0;
  s[WP] = wp;
}

// ---- the same decoding in WebAssembly (wasm/residuals.ts; the JS above is the fallback) ----

/** 'auto': WebAssembly where it loads, else JS; false: JS only (tests, benchmarks). */
let wasmWanted = true;
/** @type {{memory: WebAssembly.Memory, decode: Function, unpredict: Function, errorPosition: Function, escapePosition: Function, fixed: number} | null | undefined} */
let WASM; // undefined: not tried yet; null: unavailable
/** @type {import('./stencils.js').Stencils | null} the stencils in the wasm memory */
let wasmStencils = null;
let wasmDyn = 0; // first byte after them

const W_FIXED = 64; // the fixed area's offset (act = 0 means none, so nothing lives at 0)

/**
 * Choose the residual decoder: true (default) WebAssembly where it can be instantiated, false
 * the JS loops. Both decode the same streams to the same residuals (test/wasm.test.js).
 * @param {boolean} on
 */
export function useWasm(on) {
  wasmWanted = !!on;
}

/** @returns {boolean} whether residual streams are decoded in WebAssembly */
export function wasmActive() {
  return wasmWanted && !!loadWasm();
}

/** Instantiate the module once (synchronously: 1.6 KB, allowed in workers and Node). */
function loadWasm() {
  if (WASM !== undefined) return WASM;
  WASM = null;
  try {
    if (typeof WebAssembly !== 'object' || typeof atob !== 'function') return null;
    const bin = atob(WASM_BASE64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const inst = new WebAssembly.Instance(new WebAssembly.Module(bytes), {});
    const e = /** @type {any} */ (inst.exports);
    const fixed = W_FIXED;
    const memory = /** @type {WebAssembly.Memory} */ (e.memory);
    if (e.FIXED_BYTES.value !== FIXED_BYTES_JS) return null; // (a module built from another layout)
    const need = fixed + e.FIXED_BYTES.value;
    if (memory.buffer.byteLength < need) memory.grow(Math.ceil((need - memory.buffer.byteLength) / 65536));
    // the initial models (counts0 u64, cdf0 u32, totals0 u64, tops0 i32) and the context LUT
    const init = initialModels();
    const buf = memory.buffer;
    const n = MODELS * ALPHABET;
    // u64 little-endian: the low words (the prior counts and totals are below 2^32), high 0
    const counts0 = new Uint32Array(buf, fixed, 2 * n);
    for (let i = 0; i < n; i++) counts0[2 * i] = init.counts[i];
    let at = fixed + 8 * n;
    new Uint32Array(buf, at, MODELS * CDF_W).set(init.cdf);
    at += 4 * MODELS * CDF_W;
    const totals0 = new Uint32Array(buf, at, 2 * MODELS);
    for (let m = 0; m < MODELS; m++) totals0[2 * m] = init.totals[m];
    at += 8 * MODELS;
    new Int32Array(buf, at, MODELS).set(init.tops);
    at += 4 * MODELS;
    // counts, cdf, totals, tops (copied from the above per stream), stale, changed, then the LUT
    at += 8 * n + 4 * MODELS * CDF_W + 8 * MODELS + 4 * MODELS + 2 * MODELS;
    new Uint8Array(buf, at, CTX_LUT.length).set(CTX_LUT);
    WASM = { memory, decode: e.decode, unpredict: e.unpredict, errorPosition: e.errorPosition, escapePosition: e.escapePosition, fixed };
  } catch {
    WASM = null;
  }
  return WASM;
}

/**
 * @param {WebAssembly.Memory} memory
 * @param {number} end bytes needed
 * @returns {boolean} false if the memory cannot grow that far
 */
function ensure(memory, end) {
  const have = memory.buffer.byteLength;
  if (end <= have) return true;
  try {
    memory.grow(Math.ceil((end - have) / 65536));
    return true;
  } catch {
    return false;
  }
}

/** @param {number} x @returns {number} x rounded up to a multiple of 8 */
const align8 = (x) => (x + 7) & ~7;

/**
 * decodeResiduals in WebAssembly (same checks, same messages); null if the module is not
 * available, the memory cannot hold the stream, or a model's counts pass 2^40 (then the JS
 * loops decode it with exact wide arithmetic).
 * @param {Uint8Array} payload
 * @param {import('./stencils.js').Stencils} st
 * @param {number} C
 * @param {Uint8Array|null} act
 * @param {string} chunk
 * @param {number} offset
 * @param {number} esc0
 * @param {number} escEnd
 * @returns {Float64Array|null}
 */
function decodeWasm(payload, st, C, act, chunk, offset, esc0, escEnd) {
  const w = loadWasm();
  if (!w) return null;
  const V = st.vertices;
  const nl = st.layerStart.length - 1;
  const sp = wasmStencilsIn(w, st);
  if (!sp) return null;
  const pLayers = sp.layerStart;
  const pTermPtr = sp.termPtr;
  const pTermRow = sp.termRow;
  const pOut = wasmDyn;
  const pAcc = pOut + 8 * V * C;
  const pAct = pAcc + 8 * C;
  const pPay = pAct + (act ? 3 * V : 0);
  if (!ensure(w.memory, pPay + payload.length + 8)) return null;
  const buf = w.memory.buffer;
  if (act) new Uint8Array(buf, pAct, 3 * V).set(act.subarray(0, 3 * V));
  new Uint8Array(buf, pPay, payload.length).set(payload);
  const status = w.decode(w.fixed, pPay, payload.length, V, C, pLayers, nl, pTermPtr, pTermRow, act ? pAct : 0, pOut, pAcc);
  if (status === 0) return new Float64Array(buf, pOut, V * C).slice();
  const pos = w.errorPosition();
  if (status === 1) throw invalid(pos, chunk, offset);
  if (status === 2) throw new FormatError(`escape varint longer than 8 bytes at escape byte ${pos - esc0}`, chunk, offset + pos);
  if (status === 3) throw new FormatError(`truncated escape varint at escape byte ${pos - esc0}`, chunk, offset + pos);
  if (status === 4) throw new FormatError(`escape value above 2^47 at escape byte ${pos - esc0}`, chunk, offset + pos);
  if (status === 6) throw new FormatError(`${escEnd - pos} unused escape bytes`, chunk, offset + pos);
  return null; // 5: counts beyond the u64 fast path
}

/** @type {Record<string, number>} byte offsets of the stencils' arrays in the wasm memory */
let wasmStencilPtrs = {};
const STENCIL_ARRAYS = /** @type {const} */ (['layerStart', 'termPtr', 'termRow', 'termWeight', 'divisor', 'meanPtr', 'meanRow']);

/**
 * The stencils' arrays in the wasm memory (copied once per stencils object, after the fixed
 * area); sets wasmDyn to the first free byte after them.
 * @param {NonNullable<typeof WASM>} w
 * @param {import('./stencils.js').Stencils} st
 * @returns {Record<string, number>|null} byte offsets, or null if the memory cannot hold them
 */
function wasmStencilsIn(w, st) {
  if (wasmStencils === st) return wasmStencilPtrs;
  wasmStencils = null;
  let at = align8(w.fixed + FIXED_BYTES_JS);
  /** @type {Record<string, number>} */
  const ptrs = {};
  for (const k of STENCIL_ARRAYS) {
    ptrs[k] = at;
    at = align8(at + st[k].byteLength);
  }
  if (!ensure(w.memory, at + 8)) return null;
  const buf = w.memory.buffer;
  for (const k of STENCIL_ARRAYS) {
    const a = st[k];
    new Uint8Array(buf, ptrs[k], a.byteLength).set(new Uint8Array(a.buffer, a.byteOffset, a.byteLength));
  }
  wasmDyn = at;
  wasmStencilPtrs = ptrs;
  wasmStencils = st;
  return ptrs;
}

/**
 * The spatial inverse of band.js `unpredict` in WebAssembly, in place on `rows`.
 * @param {Float64Array} rows `(V, C)` residuals in, indices out
 * @param {import('./stencils.js').Stencils} st
 * @param {number} C
 * @param {Uint8Array} predictors `(C,)`
 * @returns {number} 0: done; 1: an index out of range; -1: not available (run the JS loops)
 */
export function unpredictWasm(rows, st, C, predictors) {
  if (!wasmWanted || C <= 0) return -1;
  const w = loadWasm();
  if (!w) return -1;
  const V = st.vertices;
  const sp = wasmStencilsIn(w, st);
  if (!sp) return -1;
  const pRows = wasmDyn;
  const pScratch = pRows + 8 * V * C;
  const pPred = pScratch + 16 * C;
  if (!ensure(w.memory, pPred + C + 8)) return -1;
  const buf = w.memory.buffer;
  const view = new Float64Array(buf, pRows, V * C);
  view.set(rows.subarray(0, V * C));
  new Uint8Array(buf, pPred, C).set(predictors.subarray(0, C));
  const status = w.unpredict(pRows, V, C, pPred, sp.termPtr, sp.termRow, sp.termWeight, sp.divisor, sp.meanPtr, sp.meanRow, pScratch);
  rows.set(new Float64Array(w.memory.buffer, pRows, V * C));
  return status;
}

/** Bytes of the module's fixed area (wasm/residuals.ts FIXED_BYTES). */
const FIXED_BYTES_JS = 8 * MODELS * ALPHABET * 2 + 4 * MODELS * CDF_W * 2 + 8 * MODELS * 2 + 4 * MODELS * 2 + 2 * MODELS + 488;
