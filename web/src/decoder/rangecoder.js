/**
 * The range decoder of docs/format.md §7.2.3 (constriction's queue RangeEncoder: u32 words, u64
 * state, 24-bit precision) and the exact integer probability tables of §6.5 / §7.2.2.
 *
 * The u64 state is kept exactly in float64 numbers without BigInt: the decoder tracks
 * `diff = (point - lower) mod 2^64` and `range`, each split as `H * 2^24 + L` (H < 2^40,
 * L < 2^24). A valid step never wraps diff (it stays in [0, range)), so the modular arithmetic
 * of the spec reduces to exact products below 2^53 (see §7.2.3's note on exact arithmetic).
 * @module
 */

import { floorDivBy } from './bytes.js';

export const PRECISION = 24;
const ONE24 = 16777216; // 2^24
const ONE12 = 4096;

/**
 * Exact `floor(c * free / total)` for integers 0 <= c <= total < 2^64 and free < 2^24.
 * Uses float64 when every intermediate is below 2^52, BigInt otherwise (counts above ~2^28:
 * millions of symbols in one model).
 * @param {number} c
 * @param {number} free
 * @param {number} total
 * @returns {number}
 */
export function scaledCount(c, free, total) {
  const num = c * free;
  if (num < 4503599627370496 && total < 4503599627370496) {
    let q = Math.floor(num / total);
    const r = num - q * total;
    if (r < 0) q -= 1;
    else if (r >= total) q += 1;
    return q;
  }
  return Number((BigInt(c) * BigInt(free)) / BigInt(total));
}

/**
 * cdf (n + 1 entries at `cdf[out .. out + n]`) of the integer probabilities of counts
 * `c[at .. at + n)`: `q[i] = 1 + floor(c[i] (2^24 - n) / T)`, the remainder added to the first
 * largest count (docs/format.md §6.5 and §7.2.2).
 * @param {Float64Array|Int32Array|number[]} c counts (integers, each >= 0, sum > 0)
 * @param {number} at first count
 * @param {number} n alphabet size
 * @param {Int32Array} cdf output
 * @param {number} out first cdf entry
 */
export function fillCdf(c, at, n, cdf, out) {
  let total = 0;
  let top = 0;
  for (let j = 0; j < n; j++) {
    total += c[at + j];
    if (c[at + j] > c[at + top]) top = j;
  }
  fillCdfFrom(c, at, n, total, top, cdf, out);
}

/**
 * fillCdf given the counts' sum `total` and `top`, the first index of the largest count
 * (a caller that updates counts one symbol at a time keeps both as it goes).
 * @param {Float64Array|Int32Array|number[]} c
 * @param {number} at
 * @param {number} n
 * @param {number} total
 * @param {number} top
 * @param {Int32Array} cdf
 * @param {number} out
 */
export function fillCdfFrom(c, at, n, total, top, cdf, out) {
  const free = ONE24 - n;
  let acc = 0;
  cdf[out] = 0;
  if (total * free < 4503599627370496) {
    // every product c * free and k * total below 2^52: float estimate, exact correction
    const inv = 1 / total;
    for (let j = 0; j < n; j++) {
      acc += 1 + floorDivBy(c[at + j] * free, total, inv);
      cdf[out + j + 1] = acc;
    }
  } else {
    for (let j = 0; j < n; j++) {
      acc += 1 + scaledCount(c[at + j], free, total);
      cdf[out + j + 1] = acc;
    }
  }
  const extra = ONE24 - acc;
  for (let j = top + 1; j <= n; j++) cdf[out + j] += extra;
}

/** Slots of a range decoder state (rangeState): range = rH 2^24 + rL, diff = dH 2^24 + dL. */
const S_RH = 0;
const S_RL = 1;
const S_DH = 2;
const S_DL = 3;
const S_NEXT = 4; // next word index

/**
 * A range decoder over u32 words (words past the end read as 0): its state, initially
 * range = 2^64 - 1 and diff = the first two words. A Float64Array rather than an object's
 * fields: V8's optimized code then keeps one shape for every call (the fields changing
 * representation from small integers to doubles deoptimized it in a fresh JS context).
 * @param {Uint32Array} words
 * @returns {Float64Array}
 */
export function rangeState(words) {
  const s = new Float64Array(5);
  const w0 = words.length > 0 ? words[0] : 0;
  const w1 = words.length > 1 ? words[1] : 0;
  s[S_RH] = 1099511627775; // 2^40 - 1
  s[S_RL] = ONE24 - 1;
  s[S_DH] = w0 * 256 + (w1 >>> 24);
  s[S_DL] = w1 & 0xffffff;
  s[S_NEXT] = 2;
  return s;
}

/**
 * Decode `out.length` symbols with one cdf (`cdf[at .. at + n]`) into `out`.
 * @param {Float64Array} st state (rangeState), updated
 * @param {Uint32Array} words
 * @param {Int32Array} cdf
 * @param {number} at
 * @param {number} n alphabet size
 * @param {Int32Array} out
 * @returns {boolean} false if the data is invalid (quantile >= 2^24); out is then partial
 */
export function rangeDecodeAll(st, words, cdf, at, n, out) {
  let next = st[S_NEXT];
  let rH = st[S_RH];
  let rL = st[S_RL];
  let dH = st[S_DH];
  let dL = st[S_DL];
  let ok = true;
  for (let i = 0; i < out.length; i++) {
    const scale = rH;
    if (dH >= scale) {
      ok = false;
      break;
    }
    const num1 = dH * ONE12 + (dL >>> 12);
    let q1 = Math.floor(num1 / scale);
    let rem = num1 - q1 * scale;
    if (rem < 0) { q1 -= 1; rem += scale; } else if (rem >= scale) { q1 += 1; rem -= scale; }
    const num2 = rem * ONE12 + (dL & 4095);
    let q2 = Math.floor(num2 / scale);
    rem = num2 - q2 * scale;
    if (rem < 0) { q2 -= 1; rem += scale; } else if (rem >= scale) { q2 += 1; rem -= scale; }
    const quantile = q1 * ONE12 + q2;
    let lo = 0;
    let hi = n;
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (cdf[at + mid] <= quantile) lo = mid;
      else hi = mid;
    }
    out[i] = lo;
    // diff = t * scale + rem, range = q * scale, then renormalize
    const t = quantile - cdf[at + lo];
    const q = cdf[at + lo + 1] - cdf[at + lo];
    const sh = Math.floor(scale / ONE24);
    const sl = scale - sh * ONE24;
    const x = q * sl;
    const xh = Math.floor(x / ONE24);
    rH = q * sh + xh;
    rL = x - xh * ONE24;
    const y = t * sl + rem;
    const yh = Math.floor(y / ONE24);
    dH = t * sh + yh;
    dL = y - yh * ONE24;
    if (rH < 256) {
      const r = rH * ONE24 + rL;
      const d = dH * ONE24 + dL;
      const w = next < words.length ? words[next] : 0;
      next++;
      rH = r * 256;
      rL = 0;
      dH = d * 256 + (w >>> 24);
      dL = w & 0xffffff;
    }
  }
  st[S_NEXT] = next;
  st[S_RH] = rH;
  st[S_RL] = rL;
  st[S_DH] = dH;
  st[S_DL] = dL;
  return ok;
}
