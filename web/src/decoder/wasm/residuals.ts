// AssemblyScript source of residuals.wasm: one residual stream (docs/format.md §6.5), range-
// decoded as §7.2.3 says, with u64 arithmetic (no float64 splits). Built by
// `node web/src/decoder/wasm/build.mjs` (AssemblyScript, an npm dev dependency) into
// residuals.wasm and residuals.wasm.js (the same bytes, base64, for a synchronous load).
// web/src/decoder/residuals.js is the caller (its JS loops are the fallback and the reference).
//
// No allocator, no runtime: the caller lays everything out in the memory (byte offsets) and
// grows it. Fixed area at FIXED (see residuals.js, `wasmLayout`):
//   counts0 u64[84 * 42], cdf0 u32[84 * 43], totals0 u64[84], tops0 i32[84]  (initial models)
//   counts  u64[84 * 42], cdf  u32[84 * 43], totals  u64[84], tops  i32[84], stale u8[84],
//   changed u8[84], lut u8[482]
// A trap (out-of-bounds access) can only come from a caller's wrong layout, never from the
// stream's bytes: every read of them is bounds-checked against the lengths given.

const MAX_SYMBOL: i32 = 20;
const ALPHABET: i32 = 42;
const ESCAPE: i32 = 41;
const CDF_W: i32 = 43;
const CONTEXTS: i32 = 14;
const MODELS: i32 = 84;
const COUNT_STEP: u64 = 64;
const LUT_MAX: i32 = 481;
const FREE: u64 = 16777216 - 42; // 2^24 - n
// counts at or above this: c * (2^24 - n) may pass 2^64; the caller decodes the stream in JS
const COUNT_LIMIT: u64 = 1 << 40;
const MAX_ESCAPE_Z: u64 = 1 << 47;

// status codes (the caller turns them into FormatErrors, with errPos)
const OK: i32 = 0;
const INVALID: i32 = 1; // errPos: next word index
const ESC_LONG: i32 = 2; // errPos: escape start (payload offset)
const ESC_TRUNC: i32 = 3;
const ESC_BIG: i32 = 4;
const COUNTS_BIG: i32 = 5; // counts beyond COUNT_LIMIT: decode again with exact big arithmetic
const ESC_LEFT: i32 = 6; // errPos: escape position reached

let errPos: i32 = 0;
let escPos: i32 = 0;

/** The error position of the last call (see the status codes). */
export function errorPosition(): i32 {
  return errPos;
}

/** The escape position after the last call (payload offset). */
export function escapePosition(): i32 {
  return escPos;
}

// fixed-area offsets, from the base given to decode()
const O_COUNTS0: usize = 0;
const O_CDF0: usize = O_COUNTS0 + 8 * 84 * 42;
const O_TOTALS0: usize = O_CDF0 + 4 * 84 * 43;
const O_TOPS0: usize = O_TOTALS0 + 8 * 84;
const O_COUNTS: usize = O_TOPS0 + 4 * 84;
const O_CDF: usize = O_COUNTS + 8 * 84 * 42;
const O_TOTALS: usize = O_CDF + 4 * 84 * 43;
const O_TOPS: usize = O_TOTALS + 8 * 84;
const O_STALE: usize = O_TOPS + 4 * 84;
const O_CHANGED: usize = O_STALE + 84;
const O_LUT: usize = O_CHANGED + 84;
/** Bytes of the fixed area. */
export const FIXED_BYTES: i32 = <i32>(O_LUT + 488);

/** cdf of model m from its counts (§6.5 integer probabilities); false if a count is too big. */
function refresh(fx: usize, m: i32): bool {
  const total = load<u64>(fx + O_TOTALS + 8 * <usize>m);
  if (total >= COUNT_LIMIT) return false;
  const top = load<i32>(fx + O_TOPS + 4 * <usize>m);
  const c = fx + O_COUNTS + 8 * <usize>(m * ALPHABET);
  const cdf = fx + O_CDF + 4 * <usize>(m * CDF_W);
  let acc: u32 = 0;
  store<u32>(cdf, 0);
  for (let j = 0; j < ALPHABET; j++) {
    acc += 1 + <u32>((load<u64>(c + 8 * <usize>j) * FREE) / total);
    store<u32>(cdf + 4 * <usize>(j + 1), acc);
  }
  const extra: u32 = 16777216 - acc;
  for (let j = top + 1; j <= ALPHABET; j++) {
    const p = cdf + 4 * <usize>j;
    store<u32>(p, load<u32>(p) + extra);
  }
  return true;
}

/**
 * Decode one residual stream into out (f64, rows x C, rows in processing order).
 * fx: fixed area; pay: payload (u32 W, W words, u32 E, E escape bytes), payLen its length
 * (checked by the caller: W and E consistent); V rows; C columns; layers: layerStart i32[nl + 1];
 * termPtr i32[V + 1], termRow i32[...]; act: u8[3 V] or 0; acc: f64[C] scratch.
 * Returns a status code (0: ok).
 */
export function decode(fx: usize, pay: usize, payLen: i32, V: i32, C: i32, layers: usize, nl: i32,
  termPtr: usize, termRow: usize, act: usize, out: usize, acc: usize): i32 {
  errPos = 0;
  const nWords: i32 = <i32>load<u32>(pay);
  const words = pay + 4;
  const esc0: i32 = 8 + 4 * nWords;
  const escEnd: i32 = payLen;
  let ep: i32 = esc0;
  escPos = ep;
  if (C <= 0 || V <= 0) return OK;
  memory.copy(fx + O_COUNTS, fx + O_COUNTS0, <usize>(O_COUNTS - O_COUNTS0));
  memory.fill(fx + O_STALE, 0, 2 * 84);
  const lut = fx + O_LUT;
  // range decoder state (§7.2.3)
  let point: u64 = 0;
  if (nWords > 0) point = (<u64>load<u32>(words)) << 32;
  if (nWords > 1) point |= <u64>load<u32>(words + 4);
  let lower: u64 = 0;
  let range: u64 = 0xffffffffffffffff;
  let wp: i32 = 2;
  for (let L = 0; L < nl; L++) {
    const i0 = load<i32>(layers + 4 * <usize>L);
    const i1 = load<i32>(layers + 4 * <usize>(L + 1));
    for (let i = i0; i < i1; i++) {
      const t0 = load<i32>(termPtr + 4 * <usize>i);
      const t1 = load<i32>(termPtr + 4 * <usize>(i + 1));
      const cnt = t1 - t0;
      if (cnt > 0) {
        for (let j = 0; j < C; j++) store<f64>(acc + 8 * <usize>j, 0);
        for (let t = t0; t < t1; t++) {
          const r = out + 8 * <usize>(load<i32>(termRow + 4 * <usize>t) * C);
          for (let j = 0; j < C; j++) {
            const a = acc + 8 * <usize>j;
            store<f64>(a, load<f64>(a) + Math.abs(load<f64>(r + 8 * <usize>j)));
          }
        }
      }
      const row = out + 8 * <usize>(i * C);
      const cap: f64 = <f64>(LUT_MAX * cnt);
      for (let j = 0; j < C; j++) {
        let m: i32 = 0;
        if (cnt > 0) {
          const lev: f64 = 16 * load<f64>(acc + 8 * <usize>j);
          m = lev >= cap ? <i32>load<u8>(lut + LUT_MAX) : <i32>load<u8>(lut + <usize>(<i32>(<i64>lev / <i64>cnt)));
        }
        if (act) {
          const c3 = j % 3;
          m += CONTEXTS * <i32>load<u8>(act + <usize>(3 * i + c3));
        }
        const sp = fx + O_STALE + <usize>m;
        if (load<u8>(sp)) {
          store<u8>(sp, 0);
          if (!refresh(fx, m)) return COUNTS_BIG;
        }
        const cdf = fx + O_CDF + 4 * <usize>(m * CDF_W);
        const scale = range >> 24;
        const quantile = (point - lower) / scale;
        if (quantile >= 16777216) {
          errPos = wp;
          return INVALID;
        }
        const qt = <u32>quantile;
        let sym = MAX_SYMBOL;
        if (qt < load<u32>(cdf + 4 * <usize>sym)) {
          sym--;
          while (qt < load<u32>(cdf + 4 * <usize>sym)) sym--;
        } else {
          while (qt >= load<u32>(cdf + 4 * <usize>(sym + 1))) sym++;
        }
        const lo = load<u32>(cdf + 4 * <usize>sym);
        const q = load<u32>(cdf + 4 * <usize>(sym + 1)) - lo;
        lower += scale * <u64>lo;
        range = scale * <u64>q;
        if (range < 0x100000000) {
          lower <<= 32;
          range <<= 32;
          point <<= 32;
          if (wp < nWords) point |= <u64>load<u32>(words + 4 * <usize>wp);
          wp++;
        }
        const ci = fx + O_COUNTS + 8 * <usize>(m * ALPHABET + sym);
        const grown = load<u64>(ci) + COUNT_STEP;
        store<u64>(ci, grown);
        const tp = fx + O_TOTALS + 8 * <usize>m;
        store<u64>(tp, load<u64>(tp) + COUNT_STEP);
        const topp = fx + O_TOPS + 4 * <usize>m;
        const top = load<i32>(topp);
        const ct = load<u64>(fx + O_COUNTS + 8 * <usize>(m * ALPHABET + top));
        if (grown > ct || (grown == ct && sym < top)) store<i32>(topp, sym);
        store<u8>(fx + O_CHANGED + <usize>m, 1);
        const dst = row + 8 * <usize>j;
        if (sym != ESCAPE) {
          store<f64>(dst, <f64>(sym - MAX_SYMBOL));
          continue;
        }
        // escape: zig-zag LEB128, at most 8 bytes, z <= 2^47
        const start = ep;
        let z: u64 = 0;
        let shift: u64 = 0;
        for (let nb = 0; ; nb++) {
          if (nb >= 8) {
            errPos = start;
            return ESC_LONG;
          }
          if (ep >= escEnd) {
            errPos = start;
            return ESC_TRUNC;
          }
          const b = <u64>load<u8>(pay + <usize>ep);
          ep++;
          z |= (b & 0x7f) << shift;
          shift += 7;
          if (!(b & 0x80)) break;
        }
        if (z > MAX_ESCAPE_Z) {
          errPos = start;
          return ESC_BIG;
        }
        store<f64>(dst, (z & 1) == 0 ? <f64>(z >> 1) : -<f64>((z + 1) >> 1));
      }
    }
    // after the layer: the models coded in it get fresh tables when next used
    for (let m = 0; m < MODELS; m++) {
      const cp = fx + O_CHANGED + <usize>m;
      if (load<u8>(cp)) {
        store<u8>(cp, 0);
        store<u8>(fx + O_STALE + <usize>m, 1);
      }
    }
  }
  escPos = ep;
  if (ep != escEnd) {
    errPos = ep;
    return ESC_LEFT;
  }
  return OK;
}

// ---- the spatial inverse (§6.4), in place: rows[i][j] = resid[i][j] + pred[i][j] ----

const MAX_Q: f64 = 4503599627370496; // 2^52

/** floor(a / b) given inv = 1 / b, exact for |a| < 2^52 (as bytes.js floorDivBy). */
@inline function floorDivBy(a: f64, b: f64, inv: f64): f64 {
  let q = Math.floor(a * inv);
  const r = a - q * b;
  if (r < 0) q -= 1;
  else if (r >= b) q += 1;
  return q;
}

/**
 * rows f64[V C] (residuals in, indices out, rows in processing order); pred u8[C] (0
 * parallelogram, 1 blend, 2 mean); the stencils' termPtr, termRow, termWeight (i8), divisor,
 * meanPtr, meanRow; scratch f64[2 C]. Returns 0, or 1 if an index leaves |q| <= 2^52
 * (errPos: the row).
 */
export function unpredict(rows: usize, V: i32, C: i32, pred: usize, termPtr: usize, termRow: usize,
  termWeight: usize, divisor: usize, meanPtr: usize, meanRow: usize, scratch: usize): i32 {
  const sPar = scratch;
  const sMean = scratch + 8 * <usize>C;
  let p0 = C;
  let p1 = 0;
  let q0 = C;
  let q1 = 0;
  for (let j = 0; j < C; j++) {
    const k = load<u8>(pred + <usize>j);
    if (k != 2) {
      if (j < p0) p0 = j;
      p1 = j + 1;
    }
    if (k != 0) {
      if (j < q0) q0 = j;
      q1 = j + 1;
    }
  }
  for (let i = 0; i < V; i++) {
    const t0 = load<i32>(termPtr + 4 * <usize>i);
    const t1 = load<i32>(termPtr + 4 * <usize>(i + 1));
    const m0 = load<i32>(meanPtr + 4 * <usize>i);
    const m1 = load<i32>(meanPtr + 4 * <usize>(i + 1));
    const row = rows + 8 * <usize>(i * C);
    if (t1 != t0 || m1 != m0) {
      const nPar = <f64>load<i32>(divisor + 4 * <usize>i);
      const nMean = <f64>(m1 - m0);
      if (p1 > p0) {
        for (let j = p0; j < p1; j++) store<f64>(sPar + 8 * <usize>j, 0);
        for (let t = t0; t < t1; t++) {
          const r = rows + 8 * <usize>(load<i32>(termRow + 4 * <usize>t) * C);
          if (load<i8>(termWeight + <usize>t) > 0) {
            for (let j = p0; j < p1; j++) {
              const a = sPar + 8 * <usize>j;
              store<f64>(a, load<f64>(a) + load<f64>(r + 8 * <usize>j));
            }
          } else {
            for (let j = p0; j < p1; j++) {
              const a = sPar + 8 * <usize>j;
              store<f64>(a, load<f64>(a) - load<f64>(r + 8 * <usize>j));
            }
          }
        }
      }
      if (q1 > q0) {
        for (let j = q0; j < q1; j++) store<f64>(sMean + 8 * <usize>j, 0);
        for (let t = m0; t < m1; t++) {
          const r = rows + 8 * <usize>(load<i32>(meanRow + 4 * <usize>t) * C);
          for (let j = q0; j < q1; j++) {
            const a = sMean + 8 * <usize>j;
            store<f64>(a, load<f64>(a) + load<f64>(r + 8 * <usize>j));
          }
        }
      }
      const dPar = 2 * nPar;
      const iPar = 1 / dPar;
      const dMean = 2 * nMean;
      const iMean = 1 / dMean;
      const ab = nPar * nMean;
      const dB = 4 * ab;
      const iB = 1 / dB;
      for (let j = 0; j < C; j++) {
        const k = load<u8>(pred + <usize>j);
        const sp = load<f64>(sPar + 8 * <usize>j);
        const sm = load<f64>(sMean + 8 * <usize>j);
        const x = row + 8 * <usize>j;
        if (k == 0) {
          if (nPar > 0) store<f64>(x, load<f64>(x) + floorDivBy(2 * sp + nPar, dPar, iPar));
        } else if (k == 2) {
          if (nMean > 0) store<f64>(x, load<f64>(x) + floorDivBy(2 * sm + nMean, dMean, iMean));
        } else if (nPar > 0 && nMean > 0) {
          store<f64>(x, load<f64>(x) + floorDivBy(2 * (sp * nMean + sm * nPar) + 2 * ab, dB, iB));
        } else if (nPar > 0) {
          store<f64>(x, load<f64>(x) + floorDivBy(2 * sp + nPar, dPar, iPar));
        } else if (nMean > 0) {
          store<f64>(x, load<f64>(x) + floorDivBy(2 * sm + nMean, dMean, iMean));
        }
      }
    }
    for (let j = 0; j < C; j++) {
      if (!(Math.abs(load<f64>(row + 8 * <usize>j)) <= MAX_Q)) {
        errPos = i;
        return 1;
      }
    }
  }
  return 0;
}
