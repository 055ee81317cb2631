/**
 * Quality layers (docs/format.md §11, format 1.2): the LAYER payload header (§11.3) and the
 * BASIS layers of a trajectory-basis segment (§11.5): bit-plane refinement of the mean shape
 * and fields, components entering layer by layer, their coefficients for every subband.
 * BAND layers are §6 band payloads (band.js decodeBand).
 * @module
 */
import { FormatError } from './errors.js';
import { u16, u32, f64, f32 } from './bytes.js';
import { decodeResiduals } from './residuals.js';
import { unpredict, readCoefRows } from './band.js';

export const LAYER_BAND = 0;
export const LAYER_BASIS = 1;
const LAYER_HEADER = 12;
const MAX_COMPONENTS = 1024;
const MAX_SHIFT = 30;
const MAX_INDEX = 2 ** 52;
const MEAN = 2; // the largest Predictor
const ACTIVITY_THRESHOLDS = [2, 6, 16, 40, 96];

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
 * @property {number} shift b of the last layer decoded
 * @property {number} present K_j: components present
 * @property {Float64Array} idx `(V, 3 + K)` indices a, rows in processing order (columns 0..2
 *   the mean, 3 + k field k)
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
    layers: 0, shift: 0, present: 0,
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
  if (pos + 8 > body.length) throw new FormatError('BASIS layer header truncated', chunk, offset + pos);
  const b = body[pos];
  const Kj = u32(body, pos + 4);
  if (body[pos + 1] || body[pos + 2] || body[pos + 3]) throw new FormatError('BASIS layer reserved bytes set', chunk, offset + pos + 1);
  const prevShift = state.shift;
  const prevK = state.present;
  if (j === 0 && b > MAX_SHIFT) throw new FormatError(`BASIS layer shift ${b} above ${MAX_SHIFT}`, chunk, offset + pos);
  if (j > 0 && b > prevShift) throw new FormatError(`BASIS layer shift ${b} above the previous layer's ${prevShift}`, chunk, offset + pos);
  if (Kj > K || (j > 0 && Kj < prevK)) throw new FormatError(`${Kj} components present after layer ${j} (previous ${j > 0 ? prevK : 0}, segment ${K})`, chunk, offset + pos + 4);
  if (j === state.L - 1 && (b !== 0 || Kj !== K)) {
    throw new FormatError(`the last BASIS layer must have shift 0 and all ${K} components (has ${b}, ${Kj})`, chunk, offset + pos);
  }
  pos += 8;
  const C = 3 + K;
  const idx = state.idx;
  const order = st.order;
  // (a) refinement of the columns present from shift prevShift to b
  const d = j > 0 ? prevShift - b : 0;
  if (d > 0) {
    const P = 3 + prevK;
    const top = 2 ** d;
    const act = new Uint8Array(3 * V);
    for (let g = 0; 3 * g < P; g++) {
      const c0 = 3 * g;
      const w = Math.min(3, P - c0);
      const at = offset + pos;
      const where = `${chunk} refinement group ${g}`;
      if (pos + 4 > body.length) throw new FormatError('refinement section truncated', where, at);
      const len = u32(body, pos);
      pos += 4;
      if (pos + len > body.length) throw new FormatError(`refinement stream of ${len} bytes runs past the layer`, where, at);
      for (let i = 0; i < V; i++) {
        for (let c = 0; c < w; c++) {
          const level = 16 * Math.abs(idx[i * C + c0 + c]);
          let a = 0;
          while (a < ACTIVITY_THRESHOLDS.length && ACTIVITY_THRESHOLDS[a] <= level) a++;
          act[3 * i + c] = a;
        }
      }
      const r = decodeResiduals(body.subarray(pos, pos + len), st, w, act, where, offset + pos);
      for (let i = 0; i < V; i++) {
        for (let c = 0; c < w; c++) {
          const x = r[i * w + c];
          const q = i * C + c0 + c;
          const a = idx[q];
          let next;
          if (a > 0) {
            if (!(x >= 0 && x < top)) throw refineError(x, a, d, where, offset + pos);
            next = a * top + x;
          } else if (a < 0) {
            if (!(x >= 0 && x < top)) throw refineError(x, a, d, where, offset + pos);
            next = a * top - x;
          } else {
            if (!(Math.abs(x) < top)) throw refineError(x, a, d, where, offset + pos);
            next = x;
          }
          if (Math.abs(next) > MAX_INDEX) throw new FormatError('refined index out of range', where, offset + pos);
          idx[q] = next;
        }
      }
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
    for (let i = 0; i < V; i++) for (let c = 0; c < nc; c++) idx[i * C + first + c] = rows[i * nc + c];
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
      const dst = state.coefs[s];
      const src = sec.coefs;
      const rows = ks.length;
      for (let t = 0; t < n; t++) {
        for (let c = 0; c < 3; c++) {
          for (let x = 0; x < rows; x++) dst[(t * 3 + c) * R + ks[x]] = src[(t * 3 + c) * rows + x];
        }
      }
    }
  }
  if (pos !== body.length) throw new FormatError(`${body.length - pos} bytes left at the end of BASIS layer ${j}`, chunk, offset + pos);
  state.layers = j + 1;
  state.shift = b;
  state.present = Kj;
}

/**
 * @param {number} r
 * @param {number} a
 * @param {number} d
 * @param {string} where
 * @param {number} offset
 * @returns {FormatError}
 */
function refineError(r, a, d, where, offset) {
  return new FormatError(`refinement ${r} of index ${a} outside the ${d} bit(s) it may add`, where, offset);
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
  const scale = 2 ** state.shift;
  const mean = new Float64Array(3 * V);
  const fieldsT = new Float64Array(V * Kp);
  const order = st.order;
  const m = state.meanStep;
  const f = state.fieldStep;
  for (let i = 0; i < V; i++) {
    const v = order[i];
    const r = i * C;
    mean[3 * v] = value(state.idx[r], scale) * m;
    mean[3 * v + 1] = value(state.idx[r + 1], scale) * m;
    mean[3 * v + 2] = value(state.idx[r + 2], scale) * m;
    for (let k = 0; k < Kp; k++) fieldsT[v * Kp + k] = value(state.idx[r + 3 + k], scale) * f;
  }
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
