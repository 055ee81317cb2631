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
  const free = ONE24 - n;
  let total = 0;
  let top = 0;
  for (let j = 0; j < n; j++) {
    total += c[at + j];
    if (c[at + j] > c[at + top]) top = j;
  }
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

/** Range decoder over u32 words (words past the end read as 0). */
export class RangeDecoder {
  /**
   * @param {Uint32Array} words
   */
  constructor(words) {
    this.words = words;
    const w0 = words.length > 0 ? words[0] : 0;
    const w1 = words.length > 1 ? words[1] : 0;
    /** next word index */
    this.next = 2;
    /** range = rH * 2^24 + rL, initially 2^64 - 1 */
    this.rH = 1099511627775; // 2^40 - 1
    this.rL = ONE24 - 1;
    /** diff = point - lower = dH * 2^24 + dL */
    this.dH = w0 * 256 + (w1 >>> 24);
    this.dL = w1 & 0xffffff;
  }

  /**
   * Decode one symbol with the cdf at `cdf[at .. at + n]`.
   * @param {Int32Array} cdf
   * @param {number} at
   * @param {number} n alphabet size
   * @returns {number} the symbol, or -1 if the data is invalid (quantile >= 2^24)
   */
  decode(cdf, at, n) {
    const scale = this.rH;
    const dH = this.dH;
    const dL = this.dL;
    if (dH >= scale) return -1;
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
    this.advance(scale, rem, quantile - cdf[at + lo], cdf[at + lo + 1] - cdf[at + lo]);
    return lo;
  }

  /**
   * State update after a symbol: diff = t * scale + rem, range = q * scale, then renormalize.
   * @param {number} scale
   * @param {number} rem
   * @param {number} t quantile - cdf[s]
   * @param {number} q probability of the symbol
   */
  advance(scale, rem, t, q) {
    const sh = Math.floor(scale / ONE24);
    const sl = scale - sh * ONE24;
    const x = q * sl;
    const xh = Math.floor(x / ONE24);
    let rH = q * sh + xh;
    let rL = x - xh * ONE24;
    const y = t * sl + rem;
    const yh = Math.floor(y / ONE24);
    let dH = t * sh + yh;
    let dL = y - yh * ONE24;
    if (rH < 256) {
      const r = rH * ONE24 + rL;
      const d = dH * ONE24 + dL;
      const w = this.next < this.words.length ? this.words[this.next] : 0;
      this.next++;
      rH = r * 256;
      rL = 0;
      dH = d * 256 + (w >>> 24);
      dL = w & 0xffffff;
    }
    this.rH = rH;
    this.rL = rL;
    this.dH = dH;
    this.dL = dL;
  }
}
