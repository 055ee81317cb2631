/**
 * Residual streams (docs/format.md §6.5): context-adaptive models over the layers of a
 * stencil, range-decoded (§7.2.3), escapes as zig-zag LEB128.
 * @module
 */
import { FormatError } from './errors.js';
import { u32 } from './bytes.js';
import { fillCdf } from './rangecoder.js';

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
  const out = new Float64Array(V * C);
  let ep = esc0;
  if (C > 0 && V > 0) {
    const counts = new Float64Array(MODELS * ALPHABET);
    for (let m = 0; m < MODELS; m++) counts.set(PRIOR.subarray((m % CONTEXTS) * ALPHABET, (m % CONTEXTS + 1) * ALPHABET), m * ALPHABET);
    const cdf = new Int32Array(MODELS * CDF_W);
    for (let m = 0; m < MODELS; m++) fillCdf(counts, m * ALPHABET, ALPHABET, cdf, m * CDF_W);
    const changed = new Uint8Array(MODELS); // coded in this layer
    const stale = new Uint8Array(MODELS); // table older than the counts (refreshed when next used)
    const acc = new Float64Array(C);
    const mrow = new Int32Array(C);
    const { layerStart, termPtr, termRow } = st;
    // range decoder state: diff = dH 2^24 + dL, range = rH 2^24 + rL (see rangecoder.js)
    let rH = 1099511627775;
    let rL = ONE24 - 1;
    const w0 = nWords > 0 ? words[0] : 0;
    const w1 = nWords > 1 ? words[1] : 0;
    let dH = w0 * 256 + (w1 >>> 24);
    let dL = w1 & 0xffffff;
    let wp = 2;
    let big = true;
    let rng = 0;
    let dif = 0;
    for (let L = 0; L + 1 < layerStart.length; L++) {
      const i0 = layerStart[L];
      const i1 = layerStart[L + 1];
      for (let i = i0; i < i1; i++) {
        // model ids of the row
        const t0 = termPtr[i];
        const t1 = termPtr[i + 1];
        const cnt = t1 - t0;
        const a0 = act ? act[3 * i] * CONTEXTS : 0;
        const a1 = act ? act[3 * i + 1] * CONTEXTS : 0;
        const a2 = act ? act[3 * i + 2] * CONTEXTS : 0;
        if (cnt > 0) {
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
          const cap = LUT_MAX * cnt;
          const inv = 1 / cnt;
          for (let j = 0; j < C; j++) {
            const lev = 16 * acc[j];
            let ctx;
            if (lev >= cap) ctx = CTX_LUT[LUT_MAX];
            else {
              let l = Math.floor(lev * inv); // exact floor(lev / cnt) after one correction
              if (l * cnt > lev) l--;
              else if ((l + 1) * cnt <= lev) l++;
              ctx = CTX_LUT[l];
            }
            const c3 = j % 3;
            mrow[j] = (c3 === 0 ? a0 : c3 === 1 ? a1 : a2) + ctx;
          }
        } else {
          for (let j = 0; j < C; j++) {
            const c3 = j % 3;
            mrow[j] = c3 === 0 ? a0 : c3 === 1 ? a1 : a2;
          }
        }
        const row = i * C;
        for (let j = 0; j < C; j++) {
          const m = mrow[j];
          const base = m * CDF_W;
          if (stale[m]) {
            // counts changed in an earlier layer: refresh this model's table before its use
            stale[m] = 0;
            fillCdf(counts, m * ALPHABET, ALPHABET, cdf, base);
          }
          // one symbol of the range decoder (§7.2.3). Two exact representations: while
          // range < 2^53, `rng` and `dif` are plain numbers; above, H * 2^24 + L splits.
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
          counts[m * ALPHABET + sym] += COUNT_STEP;
          changed[m] = 1;
          if (sym !== ESCAPE) {
            out[row + j] = sym - MAX_SYMBOL;
            continue;
          }
          // escape: zig-zag LEB128 (kept out of this loop: rare)
          ep = readEscape(payload, ep, escEnd, esc0, chunk, offset, ESC);
          out[row + j] = ESC[0];
        }
      }
      for (let m = 0; m < MODELS; m++) {
        if (changed[m]) {
          changed[m] = 0;
          stale[m] = 1;
        }
      }
    }
  }
  if (ep !== escEnd) throw new FormatError(`${escEnd - ep} unused escape bytes`, chunk, offset + ep);
  return out;
}
