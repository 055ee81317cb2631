/**
 * Quality layers (docs/format.md §11, format 1.2): the LAYER payload header (§11.3) and the
 * BASIS layers of a trajectory-basis segment (§11.5): bit-plane refinement of the mean shape
 * and fields, components entering layer by layer, their coefficients for every subband.
 * BAND layers are §6 band payloads (band.js decodeBand).
 * @module
 */
import { FormatError } from './errors.js';
import { u16, u32, f64, f32, floorDivBy } from './bytes.js';
import { decodeResiduals } from './residuals.js';
import { unpredict, readCoefRows } from './band.js';

export const LAYER_BAND = 0;
export const LAYER_BASIS = 1;
const LAYER_HEADER = 12;
const MAX_COMPONENTS = 1024;
const MAX_SHIFT = 30;
const MAX_INDEX = 2 ** 52;
const PARALLELOGRAM = 0;
const BLEND = 1;
const MEAN = 2; // the largest Predictor

/**
 * @typedef {object} LayerHeader
 * @property {number} kind LAYER_BAND | LAYER_BASIS
 * @property {number} count n, the segment's number of layers
 * @property {number} kg KG error (percent) of the segment decoded from its layers 0..j
 * @property {Uint8Array} body
 * @property {number} bodyOffset stream offset of body[0]
 */

/**
 * The 12-byte LAYER payload header (§11.3).
 * @param {Uint8Array} p payload
 * @param {string} chunk
 * @param {number} offset stream offset of p[0]
 * @returns {LayerHeader}
 */
export function readLayerHeader(p, chunk, offset) {
  if (p.length < LAYER_HEADER) throw new FormatError(`LAYER payload of ${p.length} bytes, shorter than its 12-byte header`, chunk, offset);
  const kind = p[0];
  const count = p[1];
  if (kind !== LAYER_BAND && kind !== LAYER_BASIS) throw new FormatError(`unknown layer kind ${kind}`, chunk, offset);
  if (count < 1) throw new FormatError('layer count 0', chunk, offset + 1);
  if (u16(p, 2) !== 0) throw new FormatError(`unknown layer flags ${u16(p, 2)}`, chunk, offset + 2);
  const kg = f64(p, 4);
  if (!(Number.isFinite(kg) && kg >= 0)) throw new FormatError(`layer KG ${kg} is not finite and >= 0`, chunk, offset + 4);
  return { kind, count, kg, body: p.subarray(LAYER_HEADER), bodyOffset: offset + LAYER_HEADER };
}

/**
 * @typedef {object} BasisLayers
 * @property {number} K components of the whole segment
 * @property {number} L BASIS layers
 * @property {number} meanStep m
 * @property {number} fieldStep f
 * @property {number} coefStep g
 * @property {Float32Array} scales `(K,)`
 * @property {number} layers BASIS layers decoded so far
 * @property {Int32Array} shifts `(3 + K,)` each present column's shift s[col]
 * @property {number} present K_j: components present
 * @property {Float64Array} idx `(3 + K, V)` indices a, column-major (columns 0..2 the mean,
 *   3 + k field k; a column's rows in processing order: a refinement pass over one group's
 *   columns stays in cache)
 * @property {Float64Array[]} coefs per subband b = 0..N, `(n_b, 3, K + 1)` coefficients at
 *   their final precision (translation at K; components not present yet 0)
 */

/**
 * Layer 0's basis header (§11.5) at body[0].
 * @param {Uint8Array} body
 * @param {number} V
 * @param {number[]} lens subband lengths, LF then details
 * @param {string} chunk
 * @param {number} offset stream offset of body[0]
 * @returns {{state: BasisLayers, end: number}}
 */
export function readBasisHeader(body, V, lens, chunk, offset) {
  if (body.length < 32) throw new FormatError('basis header truncated', chunk, offset);
  const K = u32(body, 0);
  const L = body[4];
  if (K > MAX_COMPONENTS) throw new FormatError(`${K} basis components (at most ${MAX_COMPONENTS})`, chunk, offset);
  if (L < 1) throw new FormatError('0 BASIS layers', chunk, offset + 4);
  if (body[5] !== 0 || u16(body, 6) !== 0) throw new FormatError('basis header flags or reserved bytes set', chunk, offset + 5);
  const steps = [f64(body, 8), f64(body, 16), f64(body, 24)];
  for (let i = 0; i < 3; i++) {
    if (!(Number.isFinite(steps[i]) && steps[i] > 0)) throw new FormatError('basis steps must be finite and positive', chunk, offset + 8 + 8 * i);
  }
  let pos = 32;
  if (pos + 4 * K > body.length) throw new FormatError('basis scales truncated', chunk, offset + pos);
  const scales = new Float32Array(K);
  for (let k = 0; k < K; k++) {
    scales[k] = f32(body, pos + 4 * k);
    if (!(Number.isFinite(scales[k]) && scales[k] > 0)) throw new FormatError(`bad basis scale of component ${k}`, chunk, offset + pos + 4 * k);
  }
  pos += 4 * K;
  const W = 3 * (K + 1);
  /** @type {BasisLayers} */
  const state = {
    K, L, meanStep: steps[0], fieldStep: steps[1], coefStep: steps[2], scales,
    layers: 0, shifts: new Int32Array(3 + K), present: 0,
    idx: new Float64Array(V * (3 + K)),
    coefs: lens.map((n) => new Float64Array(n * W)),
  };
  return { state, end: pos };
}

/**
 * Decode BASIS layer j (§11.5) into `state`, from body[pos] to the end of the body.
 * @param {BasisLayers} state updated
 * @param {Uint8Array} body
 * @param {number} pos after the basis header (layer 0) or 0
 * @param {number} j layer index
 * @param {import('./stencils.js').Stencils} st mesh stencils
 * @param {number[]} lens subband lengths
 * @param {string} chunk
 * @param {number} offset stream offset of body[0]
 */
export function decodeBasisLayer(state, body, pos, j, st, lens, chunk, offset) {
  const { K } = state;
  const V = st.vertices;
  if (pos + 16 > body.length) throw new FormatError('BASIS layer header truncated', chunk, offset + pos);
  const b = body[pos];
  const Kj = u32(body, pos + 4);
  const R0 = u32(body, pos + 8);
  const R1 = u32(body, pos + 12);
  if (body[pos + 1] || body[pos + 2] || body[pos + 3]) throw new FormatError('BASIS layer reserved bytes set', chunk, offset + pos + 1);
  const prevK = state.present;
  if (b > MAX_SHIFT) throw new FormatError(`BASIS layer shift ${b} above ${MAX_SHIFT}`, chunk, offset + pos);
  if (Kj > K || (j > 0 && Kj < prevK)) throw new FormatError(`${Kj} components present after layer ${j} (previous ${j > 0 ? prevK : 0}, segment ${K})`, chunk, offset + pos + 4);
  const P = j > 0 ? 3 + prevK : 0;
  if (!(R0 <= R1 && R1 <= P)) throw new FormatError(`refined columns [${R0}, ${R1}) outside the ${P} present`, chunk, offset + pos + 8);
  pos += 16;
  const C = 3 + K;
  const idx = state.idx;
  const shifts = state.shifts;
  // (a) refinement of the columns [R0, R1) from their shifts to b
  if (R1 > R0) {
    const act = new Uint8Array(3 * V);
    for (let g = 0; R0 + 3 * g < R1; g++) {
      const c0 = R0 + 3 * g;
      const w = Math.min(3, R1 - c0);
      const at = offset + pos;
      const where = `${chunk} refinement group ${g}`;
      for (let c = 0; c < w; c++) {
        if (shifts[c0 + c] <= b) throw new FormatError(`column ${c0 + c} at shift ${shifts[c0 + c]} cannot be refined to shift ${b}`, where, at);
      }
      if (pos + w + 4 > body.length) throw new FormatError('refinement section truncated', where, at);
      const predictors = body.slice(pos, pos + w);
      for (let c = 0; c < w; c++) if (predictors[c] > MEAN) throw new FormatError(`unknown predictor ${predictors[c]}`, where, at + c);
      pos += w;
      const len = u32(body, pos);
      pos += 4;
      if (pos + len > body.length) throw new FormatError(`refinement stream of ${len} bytes runs past the layer`, where, at);
      groupActivity(idx, C, c0, w, V, act);
      const ranks = decodeResiduals(body.subarray(pos, pos + len), st, w, act, where, offset + pos);
      refine(idx, C, c0, w, ranks, predictors, shifts, b, st, where, offset + pos);
      for (let c = 0; c < w; c++) shifts[c0 + c] = b;
      pos += len;
    }
  }
  // (b) field section: the new columns, spatially predicted
  const grows = j === 0 || Kj > prevK;
  if (grows) {
    const first = j === 0 ? 0 : 3 + prevK;
    const nc = 3 + Kj - first;
    if (pos + nc + 4 > body.length) throw new FormatError('field section truncated', chunk, offset + pos);
    const predictors = body.slice(pos, pos + nc);
    for (let c = 0; c < nc; c++) if (predictors[c] > MEAN) throw new FormatError(`unknown predictor ${predictors[c]}`, chunk, offset + pos + c);
    pos += nc;
    const len = u32(body, pos);
    pos += 4;
    if (pos + len > body.length) throw new FormatError(`field stream of ${len} bytes runs past the layer`, chunk, offset + pos - 4);
    if (nc * V > 2 ** 22 + len * 65536) throw new FormatError('field section too large for its payload', chunk, offset + pos);
    const rows = decodeResiduals(body.subarray(pos, pos + len), st, nc, null, chunk, offset + pos);
    unpredict(rows, st, nc, predictors, chunk, offset + pos);
    transposeInto(rows, V, nc, idx, first * V);
    for (let c = 0; c < nc; c++) shifts[first + c] = b;
    pos += len;
  }
  // (c) coefficient sections of the new components, every subband
  if (grows) {
    /** @type {number[]} */
    const ks = [];
    for (let k = j === 0 ? 0 : prevK; k < Kj; k++) ks.push(k);
    if (j === 0) ks.push(K); // the translation, last
    const rowScales = Float64Array.from(ks, (k) => (k === K ? Math.sqrt(V) : state.scales[k]));
    const R = K + 1;
    for (let s = 0; s < lens.length; s++) {
      const n = lens[s];
      const sec = readCoefRows(body, pos, n, rowScales, state.coefStep, `${chunk} subband ${s}`, offset);
      pos = sec.end;
      scatterRows(sec.coefs, n * 3, ks, state.coefs[s], R);
    }
  }
  if (pos !== body.length) throw new FormatError(`${body.length - pos} bytes left at the end of BASIS layer ${j}`, chunk, offset + pos);
  state.layers = j + 1;
  state.present = Kj;
  if (j === state.L - 1) {
    let top = 0;
    for (let c = 0; c < C; c++) top = Math.max(top, shifts[c]);
    if (Kj !== K || top !== 0) {
      throw new FormatError(`after the last BASIS layer every column must be at shift 0 with all ${K} components (${Kj} present, a shift ${top} left)`, chunk, offset);
    }
  }
}

/**
 * `dst[at + c V + i] = src[i C + c]`: a `(V, C)` row-major block into C columns of the
 * column-major indices (a small function: V8 optimizes it, where the loop inside the large
 * decodeBasisLayer would run interpreted).
 * @param {Float64Array} src
 * @param {number} V
 * @param {number} C
 * @param {Float64Array} dst
 * @param {number} at
 */
function transposeInto(src, V, C, dst, at) {
  for (let c = 0; c < C; c++) {
    const o = at + c * V;
    for (let i = 0; i < V; i++) dst[o + i] = src[i * C + c];
  }
}

/**
 * `dst[x R + ks[r]] = src[x rows + r]` for the `n` rows x of `src` (`rows = ks.length`).
 * @param {Float64Array} src
 * @param {number} n
 * @param {number[]} ks
 * @param {Float64Array} dst
 * @param {number} R
 */
function scatterRows(src, n, ks, dst, R) {
  const rows = ks.length;
  for (let x = 0; x < n; x++) {
    for (let r = 0; r < rows; r++) dst[x * R + ks[r]] = src[x * rows + r];
  }
}

/**
 * Refinement of one group (§11.5 (a)): columns [c0, c0 + w) of `idx` from their shifts to
 * `b`, rebuilt row by row in processing order from the decoded ranks and the clamped §6.4
 * prediction over the term rows' refined indices.
 * @param {Float64Array} idx `(C, V)` indices, column-major, rows in processing order, updated
 * @param {number} C
 * @param {number} c0
 * @param {number} w
 * @param {Float64Array} ranks `(V, w)` decoded symbols
 * @param {Uint8Array} predictors `(w,)`
 * @param {Int32Array} shifts
 * @param {number} b
 * @param {import('./stencils.js').Stencils} st
 * @param {string} where
 * @param {number} offset
 */
function refine(idx, C, c0, w, ranks, predictors, shifts, b, st, where, offset) {
  const { termPtr, termRow, termWeight, divisor, meanPtr, meanRow } = st;
  const top = new Float64Array(3);
  const pred = new Int32Array(3);
  for (let c = 0; c < w; c++) {
    top[c] = 2 ** (shifts[c0 + c] - b);
    pred[c] = predictors[c];
  }
  const bad = refineGroup(idx, C, c0, w, st.vertices, top, pred, ranks, termPtr, termRow, termWeight, divisor, meanPtr, meanRow);
  if (bad === 1) throw new FormatError('refined index out of range', where, offset);
  if (bad === 2) throw new FormatError('negative refinement rank', where, offset);
  if (bad === 3) throw new FormatError('refinement rank beyond the values of its interval', where, offset);
}

/**
 * The rows of `refine`, in processing order, the group's w columns in each: returns 0, or 1
 * (index out of range), 2 (negative rank), 3 (rank beyond the interval). The §6.4 prediction
 * reads the term rows: earlier rows, which hold refined indices already.
 * @param {Float64Array} idx
 * @param {number} C
 * @param {number} c0
 * @param {number} w
 * @param {number} V
 * @param {Float64Array} top `(3,)` 2^d per column
 * @param {Int32Array} pred `(3,)` predictor per column
 * @param {Float64Array} ranks `(V, w)`
 * @param {Int32Array} termPtr
 * @param {Int32Array} termRow
 * @param {Int8Array} termWeight
 * @param {Int32Array} divisor
 * @param {Int32Array} meanPtr
 * @param {Int32Array} meanRow
 * @returns {number}
 */
function refineGroup(idx, C, c0, w, V, top, pred, ranks, termPtr, termRow, termWeight, divisor, meanPtr, meanRow) {
  const sPar = new Float64Array(3);
  const sMean = new Float64Array(3);
  const o0 = c0 * V;
  const o1 = o0 + V;
  const o2 = o1 + V;
  for (let i = 0; i < V; i++) {
    const nPar = divisor[i];
    const t0 = termPtr[i];
    const t1 = termPtr[i + 1];
    const m0 = meanPtr[i];
    const m1 = meanPtr[i + 1];
    // the sums of the group's columns over the term rows, in one pass (adjacent columns)
    let p0 = 0;
    let p1 = 0;
    let p2 = 0;
    if (nPar > 0) {
      for (let t = t0; t < t1; t++) {
        const r = termRow[t];
        const wt = termWeight[t];
        p0 += wt * idx[o0 + r];
        if (w > 1) p1 += wt * idx[o1 + r];
        if (w > 2) p2 += wt * idx[o2 + r];
      }
    }
    let q0 = 0;
    let q1 = 0;
    let q2 = 0;
    for (let t = m0; t < m1; t++) {
      const r = meanRow[t];
      q0 += idx[o0 + r];
      if (w > 1) q1 += idx[o1 + r];
      if (w > 2) q2 += idx[o2 + r];
    }
    sPar[0] = p0;
    sPar[1] = p1;
    sPar[2] = p2;
    sMean[0] = q0;
    sMean[1] = q1;
    sMean[2] = q2;
    const nMeanAll = m1 - m0;
    for (let c = 0; c < w; c++) {
      const q = (c0 + c) * V + i;
      const a = idx[q];
      const tp = top[c];
      if (Math.abs(a) * tp > MAX_INDEX) return 1;
      let lo;
      let hi;
      if (a > 0) {
        lo = a * tp;
        hi = lo + tp - 1;
      } else if (a < 0) {
        hi = a * tp;
        lo = hi - tp + 1;
      } else {
        lo = 1 - tp;
        hi = tp - 1;
      }
      const pc = pred[c];
      const np = pc !== MEAN ? nPar : 0;
      const nm = pc !== PARALLELOGRAM ? nMeanAll : 0;
      let p = 0;
      if (np > 0 && nm > 0) {
        const ab = np * nm;
        p = floorDivBy(2 * (sPar[c] * nm + sMean[c] * np) + 2 * ab, 4 * ab, 1 / (4 * ab));
      } else if (np > 0) p = floorDivBy(2 * sPar[c] + np, 2 * np, 1 / (2 * np));
      else if (nm > 0) p = floorDivBy(2 * sMean[c] + nm, 2 * nm, 1 / (2 * nm));
      if (p < lo) p = lo;
      else if (p > hi) p = hi;
      const up = hi - p;
      const down = p - lo;
      const m = up < down ? up : down;
      const r = ranks[i * w + c];
      if (r < 0) return 2;
      if (r > up + down) return 3;
      let delta;
      if (r <= 2 * m) delta = r % 2 === 1 ? (r + 1) / 2 : -r / 2;
      else if (up > down) delta = r - down;
      else delta = up - r;
      idx[q] = p + delta;
    }
  }
  return 0;
}

/**
 * Parent activity of a refinement group from its columns' indices before the refinement:
 * `act[3 i + c] = #{t in (2, 6, 16, 40, 96) : t <= 16 |a|}`, i.e. 0 for a = 0, 3 for |a| < 3,
 * 4 for |a| < 6, else 5.
 * @param {Float64Array} idx
 * @param {number} C
 * @param {number} c0
 * @param {number} w
 * @param {number} V
 * @param {Uint8Array} act
 */
function groupActivity(idx, C, c0, w, V, act) {
  for (let i = 0; i < V; i++) {
    for (let c = 0; c < w; c++) {
      const a = Math.abs(idx[(c0 + c) * V + i]);
      act[3 * i + c] = a === 0 ? 0 : a < 3 ? 3 : a < 6 ? 4 : 5;
    }
  }
}

/**
 * value(a) of §11.5 at shift b: the midpoint of the final indices a coarse index stands for.
 * @param {number} a
 * @param {number} scale 2^b
 * @returns {number}
 */
function value(a, scale) {
  if (a === 0) return 0;
  if (scale === 1) return a;
  return a > 0 ? (a + 0.5) * scale - 0.5 : -((-a + 0.5) * scale - 0.5);
}

/**
 * Mean `(V, 3)` and transposed fields `(V, Kp)` from the indices (column-major, rows in
 * processing order) at their columns' shifts: value(a, s) * step.
 * @param {Float64Array} idx `(C, V)`
 * @param {Int32Array} order
 * @param {number} V
 * @param {number} C
 * @param {number} Kp fields present
 * @param {Float64Array} scale `(C,)` 2^s[col]
 * @param {number} m mean step
 * @param {number} f field step
 * @param {Float64Array} mean
 * @param {Float64Array} fieldsT
 */
function scatterValues(idx, order, V, C, Kp, scale, m, f, mean, fieldsT) {
  for (let i = 0; i < V; i++) {
    const v = order[i];
    for (let c = 0; c < 3; c++) mean[3 * v + c] = value(idx[c * V + i], scale[c]) * m;
    const o = v * Kp;
    for (let k = 0; k < Kp; k++) fieldsT[o + k] = value(idx[(3 + k) * V + i], scale[3 + k]) * f;
  }
}

/**
 * The basis the layers decoded so far reconstruct (§11.5 "Reconstruction of a prefix"), in
 * the form of band.js's BasisSection: the `K_j` components present.
 * @param {BasisLayers} state
 * @param {import('./stencils.js').Stencils} st
 * @returns {{basis: import('./band.js').BasisSection, coefs: Float64Array[]}}
 */
export function basisOfLayers(state, st) {
  const V = st.vertices;
  const { K } = state;
  const Kp = state.present;
  const C = 3 + K;
  const scale = new Float64Array(C);
  for (let c = 0; c < C; c++) scale[c] = 2 ** state.shifts[c];
  const mean = new Float64Array(3 * V);
  const fieldsT = new Float64Array(V * Kp);
  scatterValues(state.idx, st.order, V, C, Kp, scale, state.meanStep, state.fieldStep, mean, fieldsT);
  // coefficients of the present components and the translation: (n_b, 3, Kp + 1)
  const R = K + 1;
  const Rp = Kp + 1;
  const coefs = state.coefs.map((full) => {
    if (Rp === R) return full;
    const rows = full.length / R;
    const out = new Float64Array(rows * Rp);
    for (let x = 0; x < rows; x++) {
      for (let k = 0; k < Kp; k++) out[x * Rp + k] = full[x * R + k];
      out[x * Rp + Kp] = full[x * R + K];
    }
    return out;
  });
  const scales = state.scales.slice(0, Kp);
  return { basis: { components: Kp, mean, fieldsT, scales, coefStep: state.coefStep, end: 0, coefs: coefs[0] }, coefs };
}
