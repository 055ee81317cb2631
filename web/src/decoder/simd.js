/**
 * The basis projection (docs/format.md §6.6) in WebAssembly SIMD (f64x2), built from the bytes
 * below at load time (no build step, no file to fetch). `projectSimd` returns false where
 * WebAssembly SIMD is unavailable; the caller then runs the plain JS loops.
 *
 * out[t][v][c] = float32((sum_k C[t][c][k] F[k][v]) + (M[v][c] + C[t][c][K])), k summed in
 * pairs (lanes) then the two lanes added: float64 throughout, a different summation order
 * than the JS loop (within the last bits).
 * @module
 */

/**
 * @param {number} n
 * @returns {number[]} unsigned LEB128
 */
function uleb(n) {
  const out = [];
  do {
    let b = n & 0x7f;
    n >>>= 7;
    if (n) b |= 0x80;
    out.push(b);
  } while (n);
  return out;
}

/**
 * @param {number} n
 * @returns {number[]} signed LEB128 (small non-negative constants)
 */
function sleb(n) {
  const out = [];
  for (;;) {
    const b = n & 0x7f;
    n >>= 7;
    if ((n === 0 && !(b & 0x40)) || (n === -1 && b & 0x40)) {
      out.push(b);
      return out;
    }
    out.push(b | 0x80);
  }
}

// params: 0 cf, 1 tr, 2 ft, 3 mean, 4 out, 5 T, 6 Kp, 7 V, 8 B (byte pointers, counts)
// i32 locals: 9 v, 10 t, 11 k, 12 pf, 13 pc, 14 o, 15 rowBytes, 16 vb, 17 vend, 18 pf2
// v128 locals: 19-21 ax ay az (vertex v), 22-24 bx by bz (vertex v + 1), 25-27 x y z
const get = (/** @type {number} */ i) => [0x20, i];
const set = (/** @type {number} */ i) => [0x21, i];
const tee = (/** @type {number} */ i) => [0x22, i];
const i32c = (/** @type {number} */ n) => [0x41, ...sleb(n)];
const ADD = 0x6a;
const MUL = 0x6c;
const SHL = 0x74;
const LTU = 0x49;
const GEU = 0x4f;
const LOOP = [0x03, 0x40];
const BLOCK = [0x02, 0x40];
const IF = [0x04, 0x40];
const END = 0x0b;
const BRIF0 = [0x0d, 0];
const BRIF1 = [0x0d, 1];
const BR0 = [0x0c, 0];
const V128LOAD = [0xfd, 0x00, 0x00, 0x00];
const F64X2ADD = [0xfd, 0xf0, 0x01];
const F64X2MUL = [0xfd, 0xf2, 0x01];
const lane = (/** @type {number} */ l) => [0xfd, 0x21, l];
const f64load = (/** @type {number} */ off) => [0x2b, 0x03, off];
const f32store = (/** @type {number} */ off) => [0x38, 0x02, off];
const ZERO128 = [0xfd, 0x0c, ...new Array(16).fill(0)];

/** acc += a * b for v128 locals */
const mac = (/** @type {number} */ acc, /** @type {number} */ a, /** @type {number} */ b) => [
  ...get(acc), ...get(a), ...get(b), ...F64X2MUL, ...F64X2ADD, ...set(acc),
];

/** load the three coefficient pairs at k into x, y, z */
const LOAD_XYZ = [
  ...get(13), ...get(11), ADD, ...V128LOAD, ...set(25),
  ...get(13), ...get(15), ADD, ...get(11), ADD, ...V128LOAD, ...set(26),
  ...get(13), ...get(15), ...i32c(1), SHL, ADD, ...get(11), ADD, ...V128LOAD, ...set(27),
];

/**
 * f32.store(o + 12 dv + 4c, demote((lane0 + lane1) + (mean[v + dv][c] + tr[t][c])))
 * @param {number} acc
 * @param {number} c
 * @param {number} dv 0 or 1
 * @returns {number[]}
 */
const store = (acc, c, dv) => [
  ...get(14),
  ...get(acc), ...lane(0), ...get(acc), ...lane(1), 0xa0,
  ...get(3), ...get(9), ...i32c(24), MUL, ADD, ...f64load(8 * c + 24 * dv),
  ...get(1), ...get(10), ...i32c(24), MUL, ADD, ...f64load(8 * c),
  0xa0, 0xa0, 0xb6, ...f32store(4 * c + 12 * dv),
];

const SET_O = [...get(4), ...get(10), ...get(7), MUL, ...get(9), ADD, ...i32c(12), MUL, ADD, ...set(14)];
const K_STEP = [...get(11), ...i32c(16), ADD, ...tee(11), ...get(15), LTU, ...BRIF0];

// two vertices: f = ft row of v, g = ft row of v + 1, loaded into the v128 locals 28, 29
const PAIR_BODY = [
  ...get(2), ...get(9), ...get(15), MUL, ADD, ...tee(12), ...get(15), ADD, ...set(18),
  ...ZERO128, ...set(19), ...ZERO128, ...set(20), ...ZERO128, ...set(21),
  ...ZERO128, ...set(22), ...ZERO128, ...set(23), ...ZERO128, ...set(24),
  ...i32c(0), ...set(11),
  ...LOOP,
  ...LOAD_XYZ,
  ...get(12), ...get(11), ADD, ...V128LOAD, ...set(28),
  ...get(18), ...get(11), ADD, ...V128LOAD, ...set(29),
  ...mac(19, 25, 28), ...mac(20, 26, 28), ...mac(21, 27, 28),
  ...mac(22, 25, 29), ...mac(23, 26, 29), ...mac(24, 27, 29),
  ...K_STEP,
  END,
  ...SET_O,
  ...store(19, 0, 0), ...store(20, 1, 0), ...store(21, 2, 0),
  ...store(22, 0, 1), ...store(23, 1, 1), ...store(24, 2, 1),
];

const SINGLE_BODY = [
  ...get(2), ...get(9), ...get(15), MUL, ADD, ...set(12),
  ...ZERO128, ...set(19), ...ZERO128, ...set(20), ...ZERO128, ...set(21),
  ...i32c(0), ...set(11),
  ...LOOP,
  ...LOAD_XYZ,
  ...get(12), ...get(11), ADD, ...V128LOAD, ...set(28),
  ...mac(19, 25, 28), ...mac(20, 26, 28), ...mac(21, 27, 28),
  ...K_STEP,
  END,
  ...SET_O,
  ...store(19, 0, 0), ...store(20, 1, 0), ...store(21, 2, 0),
];

const BODY = [
  ...get(6), ...i32c(3), SHL, ...set(15),
  ...i32c(0), ...set(16),
  ...LOOP, // vertex blocks
  ...get(16), ...get(8), ADD, ...tee(17), ...get(7), ...get(17), ...get(7), LTU, 0x1b, ...set(17),
  ...i32c(0), ...set(10),
  ...LOOP, // frames
  ...get(0), ...get(10), ...i32c(3), MUL, ...get(15), MUL, ADD, ...set(13),
  ...get(16), ...set(9),
  ...BLOCK, // pairs of vertices while v + 1 < vend
  ...LOOP,
  ...get(9), ...i32c(1), ADD, ...get(17), GEU, ...BRIF1,
  ...PAIR_BODY,
  ...get(9), ...i32c(2), ADD, ...set(9),
  ...BR0,
  END,
  END,
  ...get(9), ...get(17), LTU, ...IF, // the last vertex of an odd block
  ...SINGLE_BODY,
  END,
  ...get(10), ...i32c(1), ADD, ...tee(10), ...get(5), LTU, ...BRIF0,
  END,
  ...get(17), ...tee(16), ...get(7), LTU, ...BRIF0,
  END,
  END,
];

/**
 * @param {number} id
 * @param {number[]} content
 * @returns {number[]}
 */
const section = (id, content) => [id, ...uleb(content.length), ...content];
const name = (/** @type {string} */ s) => [s.length, ...Array.from(s, (ch) => ch.charCodeAt(0))];
const locals = [2, ...uleb(10), 0x7f, ...uleb(11), 0x7b];
const func = [...locals, ...BODY];
const BYTES = new Uint8Array([
  0x00, 0x61, 0x73, 0x6d, 0x01, 0x00, 0x00, 0x00,
  ...section(1, [1, 0x60, 9, ...new Array(9).fill(0x7f), 0]),
  ...section(3, [1, 0]),
  ...section(5, [1, 0x00, 1]),
  ...section(7, [2, ...name('p'), 0x00, 0, ...name('m'), 0x02, 0]),
  ...section(10, [1, ...uleb(func.length), ...func]),
]);

/** @type {{p: Function, m: WebAssembly.Memory} | null} */
let inst = null;
try {
  if (WebAssembly.validate(BYTES)) {
    inst = /** @type {any} */ (new WebAssembly.Instance(new WebAssembly.Module(BYTES))).exports;
  }
} catch {
  inst = null;
}

/** @type {{ft: Float64Array|null, mean: Float64Array|null, kp: number, buffer: ArrayBuffer|null}} */
let resident = { ft: null, mean: null, kp: 0, buffer: null };

/** WebAssembly SIMD is available (the projection runs there). */
export const SIMD = inst !== null;

/**
 * Pure-basis positions into `out` (float32 `(frames, V, 3)`) with WebAssembly SIMD.
 * @param {Float64Array} cf `(frames, 3, K + 1)` coefficients
 * @param {number} frames
 * @param {number} K
 * @param {Float64Array} ft `(V, K)` fields
 * @param {Float64Array} mean `(V, 3)`
 * @param {number} V
 * @param {Float32Array} out
 * @returns {boolean} false if SIMD is unavailable (or K = 0): nothing written
 */
export function projectSimd(cf, frames, K, ft, mean, V, out) {
  if (!inst || K === 0 || frames === 0 || V === 0) return false;
  const Kp = K + (K & 1);
  const R = K + 1;
  const need = 8 * (frames * 3 * Kp + frames * 3 + V * Kp + V * 3) + 4 * frames * V * 3 + 64;
  const mem = inst.m;
  if (need > 2 ** 31) return false;
  if (mem.buffer.byteLength < need) mem.grow(Math.ceil((need - mem.buffer.byteLength) / 65536));
  const buf = mem.buffer;
  // the segment's fields and mean first: kept in memory for the next call on the same ones
  let at = 0;
  const ftP = at;
  const ftA = new Float64Array(buf, ftP, V * Kp);
  at += 8 * ftA.length;
  const meanP = at;
  at += 8 * V * 3;
  const cfP = at;
  const cfA = new Float64Array(buf, cfP, frames * 3 * Kp);
  at += 8 * cfA.length;
  const trP = at;
  const trA = new Float64Array(buf, trP, frames * 3);
  at += 8 * trA.length;
  const outP = at;
  const fresh = resident.ft !== ft || resident.mean !== mean || resident.kp !== Kp || resident.buffer !== buf;
  for (let row = 0; row < frames * 3; row++) {
    cfA.set(cf.subarray(row * R, row * R + K), row * Kp);
    if (Kp > K) cfA[row * Kp + K] = 0;
    trA[row] = cf[row * R + K];
  }
  if (fresh) {
    if (Kp === K) ftA.set(ft);
    else for (let v = 0; v < V; v++) {
      ftA.set(ft.subarray(v * K, v * K + K), v * Kp);
      ftA[v * Kp + K] = 0;
    }
    new Float64Array(buf, meanP, V * 3).set(mean);
    resident = { ft, mean, kp: Kp, buffer: buf };
  }
  const B = Math.max(4, Math.floor(4096 / Kp));
  inst.p(cfP, trP, ftP, meanP, outP, frames, Kp, V, B);
  out.set(new Float32Array(buf, outP, frames * V * 3));
  return true;
}
