/**
 * Temporal lifting synthesis (docs/format.md §5), float64, on frame-major `(n, W)` arrays.
 * @module
 */

/** Predict weights per scheme id (1 [2,0], 2 [2,2], 3 [4,2], 4 [6,2]). */
const PREDICT = /** @type {Record<number, number[]>} */ ({
  1: [1 / 2],
  2: [1 / 2],
  3: [9 / 16, -1 / 16],
  4: [150 / 256, -25 / 256, 3 / 256],
});
const UPDATE = /** @type {Record<number, number>} */ ({ 1: 0, 2: 1 / 4, 3: 1 / 4, 4: 1 / 4 });

/**
 * Whole-sample symmetric fold of p into [0, n-1] (n >= 2).
 * @param {number} p
 * @param {number} n
 * @returns {number}
 */
function fold(p, n) {
  const P = 2 * (n - 1);
  let m = p % P;
  if (m < 0) m += P;
  return m <= n - 1 ? m : P - m;
}

/**
 * One synthesis step: LF `s` (ns frames) and detail `d` (nd frames, or null = zero) of width W
 * give the `(ns + nd, W)` signal.
 * @param {Float64Array} s
 * @param {number} ns
 * @param {Float64Array|null} d
 * @param {number} nd
 * @param {number} W
 * @param {number} scheme
 * @returns {Float64Array}
 */
export function synthesisStep(s, ns, d, nd, W, scheme) {
  const n = ns + nd;
  if (nd === 0) return s.slice(0, ns * W);
  const u = UPDATE[scheme];
  const wts = PREDICT[scheme];
  const out = new Float64Array(n * W);
  // update: e[i] = s[i] - u (D(2i-1) + D(2i+1)), D(p) = d[(fold(p) - 1) / 2]
  for (let i = 0; i < ns; i++) {
    const o = 2 * i * W;
    const si = i * W;
    if (u && d) {
      const a = ((fold(2 * i - 1, n) - 1) / 2) * W;
      const b = ((fold(2 * i + 1, n) - 1) / 2) * W;
      for (let x = 0; x < W; x++) out[o + x] = s[si + x] - u * (d[a + x] + d[b + x]);
    } else {
      for (let x = 0; x < W; x++) out[o + x] = s[si + x];
    }
  }
  // predict: x[2i+1] = d[i] + sum_k w_k (E(2i+2-2k) + E(2i+2k)), E(p) = e[fold(p)/2] = out[fold(p)]
  const K = wts.length;
  const acc = new Float64Array(W);
  for (let i = 0; i < nd; i++) {
    acc.fill(0);
    for (let k = 1; k <= K; k++) {
      const w = wts[k - 1];
      const a = fold(2 * i + 2 - 2 * k, n) * W;
      const b = fold(2 * i + 2 * k, n) * W;
      for (let x = 0; x < W; x++) acc[x] += w * (out[a + x] + out[b + x]);
    }
    const o = (2 * i + 1) * W;
    if (d) {
      const di = i * W;
      for (let x = 0; x < W; x++) out[o + x] = d[di + x] + acc[x];
    } else {
      for (let x = 0; x < W; x++) out[o + x] = 0 + acc[x];
    }
  }
  return out;
}

/**
 * Lengths `[LF, detail 1 (coarsest) .. detail N]` of T frames and N levels (§4).
 * @param {number} T
 * @param {number} N
 * @returns {number[]}
 */
export function subbandLengths(T, N) {
  const lens = [T];
  for (let i = 0; i < N; i++) lens.push(Math.ceil(lens[i] / 2));
  const out = [lens[N]];
  for (let j = N - 1; j >= 0; j--) out.push(Math.floor(lens[j] / 2));
  return out;
}

/**
 * Synthesis of a segment: LF and the first `k` details given, then (fullRate) the finer levels
 * with zero details. Bands are `(n_b, W)` frame-major.
 * @param {(Float64Array|null)[]} bands LF, detail 1..k (null: zero)
 * @param {number[]} lens subband lengths (all N + 1)
 * @param {number} k details applied
 * @param {boolean} fullRate
 * @param {number} W
 * @param {number} scheme
 * @returns {{values: Float64Array, frames: number}}
 */
export function synthesize(bands, lens, k, fullRate, W, scheme) {
  let a = bands[0] ?? new Float64Array(lens[0] * W);
  let n = lens[0];
  const N = lens.length - 1;
  const top = fullRate ? N : k;
  for (let j = 1; j <= top; j++) {
    a = synthesisStep(a, n, j <= k ? bands[j] : null, lens[j], W, scheme);
    n += lens[j];
  }
  return { values: a, frames: n };
}
