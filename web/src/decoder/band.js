/**
 * LF / DETAIL payloads (docs/format.md §6): band header, spatial inverse (§6.4), temporal
 * inverse (§6.3), fields (§6.1); the trajectory basis sections (§6.6).
 * @module
 */
import { FormatError } from './errors.js';
import { u16, u32, f64, f32, floorDivBy } from './bytes.js';
import { decodeResiduals, unpredictWasm } from './residuals.js';
import { chainStencils } from './stencils.js';

const BAND_HEADER = 32;
const MAX_Q = 2 ** 52;
const MAX_COMPONENTS = 1024;
const COEF_MAGNITUDE_BITS = 46;
const PARALLELOGRAM = 0; // 1: the blend of both
const MEAN = 2;

/**
 * Inverse spatial prediction in place: `rows[i][j] = resid[i][j] + pred`, rows in processing
 * order, column j with predictor `pred[j]` (§6.4).
 * @param {Float64Array} rows residuals on input, indices on output `(V, C)`
 * @param {import('./stencils.js').Stencils} st
 * @param {number} C columns
 * @param {Uint8Array} predictors `(C,)`
 * @param {string} chunk
 * @param {number} offset
 */
export function unpredict(rows, st, C, predictors, chunk, offset) {
  const w = unpredictWasm(rows, st, C, predictors);
  if (w === 0) return;
  if (w === 1) throw outOfRange(chunk, offset);
  unpredictJs(rows, st, C, predictors, chunk, offset);
}

/**
 * unpredict with the JS loops (the fallback of the WebAssembly one, and its reference).
 * @param {Float64Array} rows
 * @param {import('./stencils.js').Stencils} st
 * @param {number} C
 * @param {Uint8Array} predictors
 * @param {string} chunk
 * @param {number} offset
 */
export function unpredictJs(rows, st, C, predictors, chunk, offset) {
  const { termPtr, termRow, termWeight, divisor, meanPtr, meanRow } = st;
  const V = st.vertices;
  const sPar = new Float64Array(C);
  const sMean = new Float64Array(C);
  // columns by predictor, so that the per-row loops do not branch on it
  const par = [];
  const mean = [];
  const blend = [];
  for (let j = 0; j < C; j++) {
    if (predictors[j] === PARALLELOGRAM) par.push(j);
    else if (predictors[j] === MEAN) mean.push(j);
    else blend.push(j); // 1: blend (larger values are refused with the band flags)
  }
  const parCols = Int32Array.from(par);
  const meanCols = Int32Array.from(mean);
  const blendCols = Int32Array.from(blend);
  const needPar = par.length + blend.length > 0;
  const needMean = mean.length + blend.length > 0;
  // the column ranges whose sums are needed (predictors come in runs)
  let p0 = C;
  let p1 = 0;
  let q0 = C;
  let q1 = 0;
  for (let j = 0; j < C; j++) {
    if (predictors[j] !== MEAN) {
      p0 = Math.min(p0, j);
      p1 = j + 1;
    }
    if (predictors[j] !== PARALLELOGRAM) {
      q0 = Math.min(q0, j);
      q1 = j + 1;
    }
  }
  for (let i = 0; i < V; i++) {
    const t0 = termPtr[i];
    const t1 = termPtr[i + 1];
    const m0 = meanPtr[i];
    const m1 = meanPtr[i + 1];
    const row = i * C;
    if (t1 === t0 && m1 === m0) {
      if (!rowInRange(rows, row, C)) throw outOfRange(chunk, offset);
      continue;
    }
    const nPar = divisor[i];
    const nMean = m1 - m0;
    if (needPar) parSums(sPar, rows, termRow, termWeight, t0, t1, C, p0, p1);
    if (needMean) meanSums(sMean, rows, meanRow, m0, m1, C, q0, q1);
    // pred = floor((2 S + n) / (2 n)) (exact: float estimate, one correction step)
    const dPar = 2 * nPar;
    const iPar = 1 / dPar;
    const dMean = 2 * nMean;
    const iMean = 1 / dMean;
    if (nPar > 0) addRounded(rows, row, parCols, sPar, nPar, dPar, iPar);
    if (nMean > 0) addRounded(rows, row, meanCols, sMean, nMean, dMean, iMean);
    if (blendCols.length) {
      if (nPar > 0 && nMean > 0) addBlend(rows, row, blendCols, sPar, sMean, nPar, nMean);
      else if (nPar > 0) addRounded(rows, row, blendCols, sPar, nPar, dPar, iPar);
      else if (nMean > 0) addRounded(rows, row, blendCols, sMean, nMean, dMean, iMean);
    }
    if (!rowInRange(rows, row, C)) throw outOfRange(chunk, offset);
  }
}

// The per-row loops of unpredict live in small functions: V8 optimizes them after a few calls,
// where they would run interpreted inside unpredict's row loop until an OSR compile (the first
// decode in a page, ~40% of unpredict's time there).

/**
 * Every |rows[row + j]| <= 2^52 for j < C.
 * @param {Float64Array} rows
 * @param {number} row
 * @param {number} C
 * @returns {boolean}
 */
function rowInRange(rows, row, C) {
  let ok = true;
  for (let j = 0; j < C; j++) ok = ok && Math.abs(rows[row + j]) <= MAX_Q;
  return ok;
}

/**
 * BLEND columns: rows[row + j] += floor((2 (sPar nMean + sMean nPar) + 2 ab) / 4 ab), ab = nPar nMean.
 * @param {Float64Array} rows
 * @param {number} row
 * @param {Int32Array} cols
 * @param {Float64Array} sPar
 * @param {Float64Array} sMean
 * @param {number} nPar
 * @param {number} nMean
 */
function addBlend(rows, row, cols, sPar, sMean, nPar, nMean) {
  const ab = nPar * nMean;
  const d = 4 * ab;
  const inv = 1 / d;
  for (let x = 0; x < cols.length; x++) {
    const j = cols[x];
    rows[row + j] += floorDivBy(2 * (sPar[j] * nMean + sMean[j] * nPar) + 2 * ab, d, inv);
  }
}

/**
 * s[j] = sum over the terms t in [t0, t1) of termWeight[t] rows[termRow[t] C + j], j in [j0, j1).
 * @param {Float64Array} s
 * @param {Float64Array} rows
 * @param {Int32Array} termRow
 * @param {Int8Array} termWeight
 * @param {number} t0
 * @param {number} t1
 * @param {number} C
 * @param {number} j0
 * @param {number} j1
 */
function parSums(s, rows, termRow, termWeight, t0, t1, C, j0, j1) {
  s.fill(0, j0, j1);
  for (let t = t0; t < t1; t++) {
    const r = termRow[t] * C;
    if (termWeight[t] > 0) addRow(s, rows, r, j0, j1);
    else subRow(s, rows, r, j0, j1);
  }
}

/**
 * s[j] = sum over t in [m0, m1) of rows[meanRow[t] C + j], j in [j0, j1).
 * @param {Float64Array} s
 * @param {Float64Array} rows
 * @param {Int32Array} meanRow
 * @param {number} m0
 * @param {number} m1
 * @param {number} C
 * @param {number} j0
 * @param {number} j1
 */
function meanSums(s, rows, meanRow, m0, m1, C, j0, j1) {
  s.fill(0, j0, j1);
  for (let t = m0; t < m1; t++) addRow(s, rows, meanRow[t] * C, j0, j1);
}

/**
 * s[j] += rows[r + j] for j in [j0, j1) (unrolled: V8 does not vectorize).
 * @param {Float64Array} s
 * @param {Float64Array} rows
 * @param {number} r
 * @param {number} j0
 * @param {number} j1
 */
function addRow(s, rows, r, j0, j1) {
  let j = j0;
  for (; j + 4 <= j1; j += 4) {
    s[j] += rows[r + j];
    s[j + 1] += rows[r + j + 1];
    s[j + 2] += rows[r + j + 2];
    s[j + 3] += rows[r + j + 3];
  }
  for (; j < j1; j++) s[j] += rows[r + j];
}

/**
 * s[j] -= rows[r + j] for j in [j0, j1).
 * @param {Float64Array} s
 * @param {Float64Array} rows
 * @param {number} r
 * @param {number} j0
 * @param {number} j1
 */
function subRow(s, rows, r, j0, j1) {
  let j = j0;
  for (; j + 4 <= j1; j += 4) {
    s[j] -= rows[r + j];
    s[j + 1] -= rows[r + j + 1];
    s[j + 2] -= rows[r + j + 2];
    s[j + 3] -= rows[r + j + 3];
  }
  for (; j < j1; j++) s[j] -= rows[r + j];
}

/**
 * rows[row + j] += floor((2 s[j] + n) / d) for the columns `cols` (d = 2n, inv = 1 / d).
 * @param {Float64Array} rows
 * @param {number} row
 * @param {Int32Array} cols
 * @param {Float64Array} s
 * @param {number} n
 * @param {number} d
 * @param {number} inv
 */
function addRounded(rows, row, cols, s, n, d, inv) {
  for (let x = 0; x < cols.length; x++) {
    const j = cols[x];
    rows[row + j] += floorDivBy(2 * s[j] + n, d, inv);
  }
}

/**
 * @param {string} chunk
 * @param {number} offset
 * @returns {FormatError}
 */
function outOfRange(chunk, offset) {
  return new FormatError('coefficient out of range', chunk, offset);
}

/**
 * @typedef {object} BandData
 * @property {number} mode 0 FRAMES, 1 BASIS
 * @property {number} fields K
 * @property {Float64Array|null} values `(n, V * 3)` the subband, frame-major (float64); null when zero
 * @property {Float64Array} residuals `(V, 3K)` decoded residuals (processing order), for the next chunk's contexts
 * @property {boolean} zero every value is 0
 */

/**
 * Parse and decode the band part (§6) of a LF / DETAIL payload.
 * @param {Uint8Array} p the band bytes (after any basis / coefficient section)
 * @param {import('./stencils.js').Stencils} st mesh stencils
 * @param {number} n subband length
 * @param {Uint8Array|null} act parent activity
 * @param {string} chunk
 * @param {number} offset stream offset of p[0]
 * @returns {BandData}
 */
export function decodeBand(p, st, n, act, chunk, offset) {
  if (p.length < BAND_HEADER) throw new FormatError('band header truncated', chunk, offset);
  const mode = p[0];
  const temporal = p[1];
  const flags = u16(p, 2);
  const K = u32(p, 4);
  if (mode !== 0 && mode !== 1) throw new FormatError(`unknown band mode ${mode}`, chunk, offset);
  if (temporal > 2 || flags > MEAN) throw new FormatError('bad band flags', chunk, offset + 1);
  if ((mode === 0 && K !== n) || (mode === 1 && K > n)) throw new FormatError(`${K} fields for a ${n}-frame band`, chunk, offset + 4);
  const steps = [f64(p, 8), f64(p, 16), f64(p, 24)];
  for (const s of steps) if (!(Number.isFinite(s) && s > 0)) throw new FormatError('quantizer steps must be finite and positive', chunk, offset);
  let pos = BAND_HEADER;
  /** @type {Float64Array|null} */
  let basis = null;
  if (mode === 1) {
    const need = 4 * n * K;
    if (pos + need > p.length) throw new FormatError('basis truncated', chunk, offset + pos);
    basis = new Float64Array(n * K);
    for (let i = 0; i < n * K; i++) {
      const b = f32(p, pos + 4 * i);
      if (!Number.isFinite(b)) throw new FormatError('non-finite basis value', chunk, offset + pos);
      basis[i] = b;
    }
    pos += need;
  }
  const V = st.vertices;
  const rest = p.subarray(pos);
  if (3 * K * V > 2 ** 22 + rest.length * 65536) throw new FormatError('band too large for its payload', chunk, offset + pos);
  const C = 3 * K;
  const resid = decodeResiduals(rest, st, C, act, chunk, offset + pos);
  const rows = resid.slice();
  unpredict(rows, st, C, new Uint8Array(C).fill(flags), chunk, offset + pos);
  // rows (processing order) -> q[k][v][c], temporal inverse along k
  const W = 3 * V;
  const q = new Float64Array(K * W);
  const order = st.order;
  for (let i = 0; i < V; i++) {
    const v = order[i];
    for (let k = 0; k < K; k++) {
      const src = i * C + 3 * k;
      const dst = k * W + 3 * v;
      q[dst] = rows[src];
      q[dst + 1] = rows[src + 1];
      q[dst + 2] = rows[src + 2];
    }
  }
  if (temporal > 0 && K >= 2) {
    // order 2 (K >= 3): d[0] = r[0], d[k] = r[1] + ... + r[k]; then q = cumsum(d) (§6.3)
    if (temporal === 2 && K >= 3) for (let k = 2; k < K; k++) for (let x = 0; x < W; x++) q[k * W + x] += q[(k - 1) * W + x];
    for (let k = 1; k < K; k++) for (let x = 0; x < W; x++) q[k * W + x] += q[(k - 1) * W + x];
  }
  let zero = true;
  for (let i = 0; i < q.length; i++) {
    if (!(Math.abs(q[i]) <= MAX_Q)) throw outOfRange(chunk, offset + pos);
    if (q[i] !== 0) zero = false;
  }
  if (zero) return { mode, fields: K, values: null, residuals: resid, zero };
  // fields -> subband frames
  const values = new Float64Array(n * W);
  if (mode === 0) {
    for (let k = 0; k < K; k++) for (let x = 0; x < W; x += 3) {
      values[k * W + x] = q[k * W + x] * steps[0];
      values[k * W + x + 1] = q[k * W + x + 1] * steps[1];
      values[k * W + x + 2] = q[k * W + x + 2] * steps[2];
    }
  } else if (K > 0 && basis) {
    const f = new Float64Array(W);
    for (let k = 0; k < K; k++) {
      for (let x = 0; x < W; x += 3) {
        f[x] = q[k * W + x] * steps[0];
        f[x + 1] = q[k * W + x + 1] * steps[1];
        f[x + 2] = q[k * W + x + 2] * steps[2];
      }
      for (let t = 0; t < n; t++) {
        const b = basis[t * K + k];
        const o = t * W;
        for (let x = 0; x < W; x++) values[o + x] += b * f[x];
      }
    }
  }
  return { mode, fields: K, values, residuals: resid, zero };
}

/**
 * @typedef {object} BasisSection
 * @property {number} components K
 * @property {Float64Array} mean `(V * 3)` decoded mean shape
 * @property {Float64Array} fieldsT `(V * K)` decoded fields, transposed: `fieldsT[v K + k] = F[k][v]`
 * @property {Float32Array} scales `(K,)`
 * @property {number} coefStep
 * @property {number} end position after the section (LF coefficients included)
 * @property {Float64Array} coefs `(n, 3, K + 1)` decoded LF coefficients
 */

/**
 * The LF payload's basis section (§6.6).
 * @param {Uint8Array} p LF payload
 * @param {import('./stencils.js').Stencils} st
 * @param {number} n LF length
 * @param {string} chunk
 * @param {number} offset stream offset of p[0]
 * @returns {BasisSection}
 */
export function readBasis(p, st, n, chunk, offset) {
  if (p.length < 32) throw new FormatError('basis header truncated', chunk, offset);
  const K = u32(p, 0);
  const flags = p[4];
  const meanStep = f64(p, 8);
  const fieldStep = f64(p, 16);
  const coefStep = f64(p, 24);
  const okStep = (/** @type {number} */ s) => Number.isFinite(s) && s > 0;
  if (K > MAX_COMPONENTS || flags || !okStep(meanStep) || !okStep(fieldStep) || !okStep(coefStep)) {
    throw new FormatError('bad basis header', chunk, offset);
  }
  let pos = 32;
  if (pos + 4 * K + 4 > p.length) throw new FormatError('basis scales truncated', chunk, offset + pos);
  const scales = new Float32Array(K);
  for (let k = 0; k < K; k++) {
    scales[k] = f32(p, pos + 4 * k);
    if (!(Number.isFinite(scales[k]) && scales[k] > 0)) throw new FormatError('bad basis scales', chunk, offset + pos);
  }
  pos += 4 * K;
  if (pos + 3 + K + 4 > p.length) throw new FormatError('basis predictors truncated', chunk, offset + pos);
  const predictors = p.slice(pos, pos + 3 + K);
  for (const x of predictors) if (x > MEAN) throw new FormatError('unknown basis predictor', chunk, offset + pos);
  pos += 3 + K;
  const length = u32(p, pos);
  pos += 4;
  if (pos + length > p.length) throw new FormatError('basis fields truncated', chunk, offset + pos);
  const V = st.vertices;
  if ((3 + K) * V > 2 ** 22 + length * 65536) throw new FormatError('basis fields too large for their payload', chunk, offset + pos);
  const C = 3 + K;
  const rows = decodeResiduals(p.subarray(pos, pos + length), st, C, null, chunk, offset + pos);
  unpredict(rows, st, C, predictors, chunk, offset + pos);
  pos += length;
  const mean = new Float64Array(3 * V);
  const fieldsT = new Float64Array(V * K);
  scatterBasis(rows, st.order, V, K, meanStep, fieldStep, mean, fieldsT);
  const sec = readCoefs(p, pos, n, K, scales, V, coefStep, chunk, offset);
  return { components: K, mean, fieldsT, scales, coefStep, end: sec.end, coefs: sec.coefs };
}

/**
 * Rows (processing order) of the basis block to the mean shape `(V, 3)` and the transposed
 * fields `(V, K)`, dequantized.
 * @param {Float64Array} rows `(V, 3 + K)` indices
 * @param {Int32Array} order
 * @param {number} V
 * @param {number} K
 * @param {number} meanStep
 * @param {number} fieldStep
 * @param {Float64Array} mean
 * @param {Float64Array} fieldsT
 */
function scatterBasis(rows, order, V, K, meanStep, fieldStep, mean, fieldsT) {
  const C = 3 + K;
  for (let i = 0; i < V; i++) {
    const v = order[i];
    const r = i * C;
    mean[3 * v] = rows[r] * meanStep;
    mean[3 * v + 1] = rows[r + 1] * meanStep;
    mean[3 * v + 2] = rows[r + 2] * meanStep;
    const o = v * K;
    for (let k = 0; k < K; k++) fieldsT[o + k] = rows[r + 3 + k] * fieldStep;
  }
}

/**
 * A coefficient section (§6.6) at `pos`: the decoded `(n, 3, K + 1)` coefficients.
 * @param {Uint8Array} p payload
 * @param {number} pos
 * @param {number} n band length
 * @param {number} K components
 * @param {Float32Array} scales
 * @param {number} V vertices
 * @param {number} coefStep g
 * @param {string} chunk
 * @param {number} offset stream offset of p[0]
 * @returns {{coefs: Float64Array, end: number}}
 */
export function readCoefs(p, pos, n, K, scales, V, coefStep, chunk, offset) {
  const rowScales = new Float64Array(K + 1);
  for (let k = 0; k < K; k++) rowScales[k] = scales[k];
  rowScales[K] = Math.sqrt(V);
  return readCoefRows(p, pos, n, rowScales, coefStep, chunk, offset);
}

/**
 * A coefficient section (§6.6, and §11.5 (c) with any rows) at `pos`: the decoded
 * `(n, 3, R)` coefficients of R rows, row r dequantized with `g * factor / rowScales[r]`.
 * @param {Uint8Array} p payload
 * @param {number} pos
 * @param {number} n band length
 * @param {Float64Array} rowScales `(R,)` the scale of each row's component (sqrt(V) for the translation)
 * @param {number} coefStep g
 * @param {string} chunk
 * @param {number} offset stream offset of p[0]
 * @returns {{coefs: Float64Array, end: number}}
 */
export function readCoefRows(p, pos, n, rowScales, coefStep, chunk, offset) {
  if (pos + 12 > p.length) throw new FormatError('basis coefficients truncated', chunk, offset + pos);
  const factor = f64(p, pos);
  const length = u32(p, pos + 8);
  pos += 12;
  if (!(Number.isFinite(factor) && factor > 0) || pos + length + 4 > p.length) {
    throw new FormatError('bad basis coefficient section', chunk, offset + pos);
  }
  const R = rowScales.length;
  const cols = 3 * n;
  if (cols * R > 2 ** 22 + length * 65536) throw new FormatError('coefficient block too large for its payload', chunk, offset + pos);
  const cls = decodeResiduals(p.subarray(pos, pos + length), chainStencils(R), cols, null, chunk, offset + pos);
  pos += length;
  let total = 0;
  for (let i = 0; i < cls.length; i++) {
    const a = Math.abs(cls[i]);
    if (a > COEF_MAGNITUDE_BITS) throw new FormatError('coefficient magnitude class out of range', chunk, offset + pos);
    if (a >= 2) total += a - 1;
  }
  const nRaw = u32(p, pos);
  pos += 4;
  if (pos + nRaw > p.length) throw new FormatError('coefficient mantissas truncated', chunk, offset + pos);
  if (nRaw !== Math.ceil(total / 8)) throw new FormatError(`mantissa bits: ${nRaw} bytes for ${total} bits`, chunk, offset + pos);
  let bit = 0;
  const steps = new Float64Array(R);
  for (let k = 0; k < R; k++) steps[k] = (coefStep * factor) / rowScales[k];
  const coefs = new Float64Array(n * 3 * R);
  for (let k = 0; k < R; k++) {
    for (let j = 0; j < cols; j++) {
      const c = cls[k * cols + j];
      if (c === 0) continue;
      const w = Math.abs(c) - 1;
      let mant = 0;
      for (let b = 0; b < w; b++, bit++) mant = mant * 2 + ((p[pos + (bit >> 3)] >> (7 - (bit & 7))) & 1);
      const mag = 2 ** w + mant;
      const t = Math.floor(j / 3);
      const cc = j % 3;
      coefs[(t * 3 + cc) * R + k] = (c < 0 ? -mag : mag) * steps[k];
    }
  }
  if (total % 8 && p[pos + nRaw - 1] & ((1 << (8 - (total % 8))) - 1)) throw new FormatError('nonzero mantissa padding', chunk, offset + pos);
  return { coefs, end: pos + nRaw };
}
