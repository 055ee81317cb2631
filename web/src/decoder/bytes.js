/**
 * Byte-level helpers: CRC-32 (zlib / ISO-HDLC), little-endian reads, LEB128 varints.
 * @module
 */
import { FormatError } from './errors.js';

const CRC_TABLE = (() => {
  const t = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    t[n] = c >>> 0;
  }
  return t;
})();

/**
 * CRC-32 of `bytes[start, end)` (the zlib polynomial, as `zlib.crc32`).
 * @param {Uint8Array} bytes
 * @param {number} start
 * @param {number} end
 * @returns {number} unsigned 32-bit CRC
 */
export function crc32(bytes, start, end) {
  let c = 0xffffffff;
  for (let i = start; i < end; i++) c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

/**
 * @param {Uint8Array} b
 * @param {number} p
 * @returns {number} u16 at p
 */
export function u16(b, p) {
  return b[p] | (b[p + 1] << 8);
}

/**
 * @param {Uint8Array} b
 * @param {number} p
 * @returns {number} u32 at p
 */
export function u32(b, p) {
  return (b[p] | (b[p + 1] << 8) | (b[p + 2] << 16)) + b[p + 3] * 16777216;
}

/**
 * @param {Uint8Array} b
 * @param {number} p
 * @returns {number} f64 at p
 */
export function f64(b, p) {
  return new DataView(b.buffer, b.byteOffset + p, 8).getFloat64(0, true);
}

/**
 * @param {Uint8Array} b
 * @param {number} p
 * @returns {number} f32 at p
 */
export function f32(b, p) {
  return new DataView(b.buffer, b.byteOffset + p, 4).getFloat32(0, true);
}

/**
 * Unsigned LEB128 of at most `maxBytes` bytes, value at most `limit`.
 * @param {Uint8Array} buf
 * @param {number} pos
 * @param {number} limit
 * @param {number} maxBytes
 * @param {string} chunk chunk name for errors
 * @param {number} base offset of `buf[0]` for errors
 * @returns {[number, number]} value, position after it
 */
export function readVarint(buf, pos, limit, maxBytes, chunk, base = 0) {
  const start = pos;
  let value = 0;
  let mul = 1;
  for (let i = 0; ; i++) {
    if (i >= maxBytes) throw new FormatError(`varint longer than ${maxBytes} bytes`, chunk, base + start);
    if (pos >= buf.length) throw new FormatError('truncated varint', chunk, base + start);
    const b = buf[pos++];
    value += (b & 0x7f) * mul;
    mul *= 128;
    if (!(b & 0x80)) break;
  }
  if (value > limit) throw new FormatError(`value ${value} exceeds the limit ${limit}`, chunk, base + start);
  return [value, pos];
}

/**
 * Exact floor(a / b) for integers |a| < 2^53, 0 < b < 2^53 (correcting the float quotient).
 * @param {number} a
 * @param {number} b
 * @returns {number}
 */
export function floorDiv(a, b) {
  let q = Math.floor(a / b);
  const r = a - q * b;
  if (r < 0) q -= 1;
  else if (r >= b) q += 1;
  return q;
}

/**
 * Exact floor(a / b) for integers |a| < 2^52, 0 < b, |a / b| < 2^52, given inv = 1 / b (the
 * product's estimate is corrected by one step either way; cheaper than a division in loops
 * with one divisor).
 * @param {number} a
 * @param {number} b
 * @param {number} inv
 * @returns {number}
 */
export function floorDivBy(a, b, inv) {
  let q = Math.floor(a * inv);
  const r = a - q * b;
  if (r < 0) q -= 1;
  else if (r >= b) q += 1;
  return q;
}
