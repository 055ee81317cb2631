/**
 * Structure-aware mutations of `.mwv` streams: the input is read as a file header and chunks
 * (docs/format.md §2), mutated as chunks and fields, and framed again (the harness recomputes
 * the CRCs, so the payload decoders see the mutations). Deterministic for a given PRNG.
 * @module
 */

/** @typedef {{type: number, level: number, reserved: number, payload: Uint8Array}} Chunk */
/** @typedef {(n: number) => number} Rand integers in [0, n) */

/** Field values at the edges: varints, u32 / u16, f64 and f32 (little-endian). */
const f64 = (/** @type {number} */ x) => new Uint8Array(new Float64Array([x]).buffer);
const f32 = (/** @type {number} */ x) => new Uint8Array(new Float32Array([x]).buffer);
const EXTREMES = [
  [0x00], [0x01], [0x7f], [0x80, 0x01], [0xff, 0x7f], [0xff, 0xff, 0xff, 0xff, 0x0f],
  [0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01], [0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x01],
  [0xff, 0xff, 0xff, 0xff], [0x00, 0x00, 0x00, 0x80], [0xff, 0xff, 0xff, 0x7f], [0x00, 0x00, 0x00, 0x00],
  [0x01, 0x00, 0x00, 0x00], [0x00, 0x00, 0x00, 0x01], [0x00, 0x00, 0x00, 0x04], [0xff, 0xff], [0x00, 0x80],
  [...f64(NaN)], [...f64(Infinity)], [...f64(-Infinity)], [...f64(1e308)], [...f64(5e-324)], [...f64(-0)],
  [...f64(0)], [...f64(1e6)], [...f32(NaN)], [...f32(3.4e38)], [...f32(-1e-45)],
].map((a) => Uint8Array.from(a));

/**
 * The header and chunks of `data` as far as its framing goes; `tail` is what follows.
 * @param {Uint8Array} data
 * @returns {{head: Uint8Array, chunks: Chunk[], tail: Uint8Array}}
 */
export function parse(data) {
  const chunks = [];
  let pos = 8;
  const dv = new DataView(data.buffer, data.byteOffset, data.byteLength);
  while (pos + 12 <= data.length) {
    const len = dv.getUint32(pos + 4, true);
    if (pos + 12 + len > data.length) break;
    chunks.push({ type: data[pos], level: data[pos + 1], reserved: dv.getUint16(pos + 2, true), payload: data.slice(pos + 8, pos + 8 + len) });
    pos += 12 + len;
  }
  return { head: data.slice(0, Math.min(8, data.length)), chunks, tail: data.slice(Math.min(pos, data.length)) };
}

/**
 * Frame `chunks` behind `head` (CRCs left zero: the harness computes them), then `tail`.
 * @param {Uint8Array} head
 * @param {Chunk[]} chunks
 * @param {Uint8Array} tail
 * @returns {Uint8Array}
 */
export function frame(head, chunks, tail) {
  let size = head.length + tail.length;
  for (const c of chunks) size += 12 + c.payload.length;
  const out = new Uint8Array(size);
  out.set(head, 0);
  const dv = new DataView(out.buffer);
  let pos = head.length;
  for (const c of chunks) {
    out[pos] = c.type;
    out[pos + 1] = c.level;
    dv.setUint16(pos + 2, c.reserved, true);
    dv.setUint32(pos + 4, c.payload.length, true);
    out.set(c.payload, pos + 8);
    pos += 12 + c.payload.length;
  }
  out.set(tail, pos);
  return out;
}

/**
 * @param {Uint8Array} a
 * @param {number} at
 * @param {Uint8Array} b
 * @param {number} drop bytes of `a` replaced
 * @returns {Uint8Array}
 */
function splice(a, at, b, drop) {
  const out = new Uint8Array(a.length - drop + b.length);
  out.set(a.subarray(0, at), 0);
  out.set(b, at);
  out.set(a.subarray(at + drop), at + b.length);
  return out;
}

/**
 * A position in a payload of `n` bytes, biased to the first bytes (where the fields are).
 * @param {Rand} r
 * @param {number} n
 */
function place(r, n) {
  if (n <= 0) return 0;
  return r(3) === 0 ? r(Math.min(n, 40)) : r(n);
}

/** Names of the mutations, for the statistics. */
export const MUTATIONS = ['flip', 'extreme', 'field', 'truncate', 'duplicate', 'delete', 'swap', 'retype',
  'crossover', 'insert', 'erase', 'length', 'byte', 'tail', 'extend'];

/**
 * One structure-aware mutation of `data` (another corpus input `other` for cross-over).
 * @param {Uint8Array} data
 * @param {Uint8Array} other
 * @param {Rand} r
 * @returns {{out: Uint8Array, op: string}}
 */
export function mutateOnce(data, other, r) {
  const { head, chunks, tail } = parse(data);
  const op = chunks.length ? MUTATIONS[r(MUTATIONS.length)] : (['byte', 'truncate', 'insert', 'flip'])[r(4)];
  const pick = () => r(chunks.length);
  const p = (/** @type {number} */ i) => /** @type {Chunk} */ ({ ...chunks[i], payload: chunks[i].payload.slice() });
  let cs = chunks.slice();
  switch (op) {
    case 'flip': {
      if (!chunks.length) {
        const out = data.slice();
        if (out.length) for (let k = 1 + r(3); k > 0; k--) out[r(out.length)] ^= 1 << r(8);
        return { out, op };
      }
      const i = pick();
      const c = p(i);
      if (c.payload.length) for (let k = 1 + r(3); k > 0; k--) c.payload[place(r, c.payload.length)] ^= 1 << r(8);
      cs[i] = c;
      break;
    }
    case 'extreme': {
      const i = pick();
      const c = p(i);
      const v = EXTREMES[r(EXTREMES.length)];
      const at = place(r, c.payload.length);
      c.payload = r(4) === 0 ? splice(c.payload, at, v, 0) : splice(c.payload, at, v, Math.min(v.length, c.payload.length - at));
      cs[i] = c;
      break;
    }
    case 'field': { // an aligned field of the HEADER or a SEGMENT / LAYER opening set to an edge value
      const idx = chunks.map((c, j) => (c.type === 1 || c.type === 5 || c.type === 6 || c.type === 2 ? j : -1)).filter((j) => j >= 0);
      const i = idx.length ? idx[r(idx.length)] : pick();
      const c = p(i);
      const v = EXTREMES[8 + r(EXTREMES.length - 8)];
      const at = Math.min(4 * r(8), Math.max(0, c.payload.length - 1));
      c.payload = splice(c.payload, at, v, Math.min(v.length, c.payload.length - at));
      cs[i] = c;
      break;
    }
    case 'truncate': {
      const whole = frame(head, chunks, tail);
      let n = r(whole.length + 1);
      if (r(2) && chunks.length) { // near a chunk boundary
        let pos = 8;
        const j = r(chunks.length);
        for (let k = 0; k < j; k++) pos += 12 + chunks[k].payload.length;
        n = Math.max(0, Math.min(whole.length, pos + r(13) - 4));
      }
      return { out: whole.slice(0, n), op };
    }
    case 'duplicate': {
      const i = pick();
      cs.splice(r(cs.length + 1), 0, p(i));
      break;
    }
    case 'delete':
      cs.splice(pick(), 1);
      break;
    case 'extend': { // a copy of a chunk right after it, as the next level / layer (or the same)
      const i = pick();
      const c = p(i);
      c.level = (c.level + [1, 1, 0, 2][r(4)]) & 0xff;
      cs.splice(i + 1, 0, c);
      break;
    }
    case 'swap': {
      const i = pick();
      const j = pick();
      [cs[i], cs[j]] = [cs[j], cs[i]];
      break;
    }
    case 'retype': {
      const i = pick();
      const c = p(i);
      if (r(2)) c.type = r(3) ? 1 + r(6) : r(256);
      else c.level = r(3) ? r(12) : r(256);
      if (r(8) === 0) c.reserved = 1 << r(16);
      cs[i] = c;
      break;
    }
    case 'crossover': {
      const o = parse(other).chunks;
      if (!o.length) break;
      const src = o[r(o.length)];
      const same = cs.map((c, j) => (c.type === src.type ? j : -1)).filter((j) => j >= 0);
      if (same.length && r(2)) cs[same[r(same.length)]] = { ...src, payload: src.payload.slice() };
      else cs.splice(r(cs.length + 1), 0, { ...src, payload: src.payload.slice() });
      break;
    }
    case 'insert': {
      if (!chunks.length) {
        const b = Uint8Array.from({ length: 1 + r(16) }, () => r(256));
        return { out: splice(data, r(data.length + 1), b, 0), op };
      }
      const i = pick();
      const c = p(i);
      const b = r(2) ? Uint8Array.from({ length: 1 + r(16) }, () => r(256)) : c.payload.slice(0, 1 + r(64));
      c.payload = splice(c.payload, r(c.payload.length + 1), b, 0);
      cs[i] = c;
      break;
    }
    case 'erase': {
      const i = pick();
      const c = p(i);
      if (c.payload.length) {
        const at = r(c.payload.length);
        c.payload = splice(c.payload, at, new Uint8Array(0), Math.min(c.payload.length - at, 1 + r(32)));
      }
      cs[i] = c;
      break;
    }
    case 'length': { // a chunk's length field off (the framing broken after it)
      const whole = frame(head, chunks, tail);
      let pos = 8;
      const j = r(chunks.length);
      for (let k = 0; k < j; k++) pos += 12 + chunks[k].payload.length;
      const dv = new DataView(whole.buffer);
      const len = dv.getUint32(pos + 4, true);
      const vals = [0, len - 1, len + 1, len + 4, 0xffffffff, 0x7fffffff, len * 2, r(1 << 16)];
      dv.setUint32(pos + 4, vals[r(vals.length)] >>> 0, true);
      return { out: whole, op };
    }
    case 'byte': {
      const out = frame(head, chunks, tail);
      if (out.length) for (let k = 1 + r(4); k > 0; k--) out[r(out.length)] = r(256);
      return { out, op };
    }
    case 'tail': {
      const b = Uint8Array.from({ length: 1 + r(24) }, () => r(256));
      return { out: frame(head, cs, r(2) ? b : new Uint8Array(0)).slice(0, frame(head, cs, tail).length + b.length), op };
    }
  }
  return { out: frame(head, cs, tail), op };
}

/**
 * 1-4 stacked mutations, the result cut to `maxLen` bytes.
 * @param {Uint8Array} data
 * @param {Uint8Array} other
 * @param {Rand} r
 * @param {number} maxLen
 * @returns {{out: Uint8Array, ops: string[]}}
 */
export function mutate(data, other, r, maxLen) {
  let out = data;
  const ops = [];
  for (let k = 1 + (r(4) === 0 ? r(4) : 0); k > 0; k--) {
    const m = mutateOnce(out, other, r);
    out = m.out;
    ops.push(m.op);
  }
  return { out: out.length > maxLen ? out.slice(0, maxLen) : out, ops };
}
