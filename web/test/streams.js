/** Helpers of the tests: golden streams, chunk lists with re-framing (fixed CRCs), a PRNG. */
import { readFileSync, readdirSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { join } from 'node:path';
import { crc32 } from '../src/decoder/bytes.js';

export const GOLDEN = fileURLToPath(new URL('../../tests/golden/', import.meta.url));

/**
 * Every golden stream `{name, data}` (all versions).
 * @returns {{name: string, data: Uint8Array}[]}
 */
export function goldenStreams() {
  const out = [];
  for (const v of readdirSync(GOLDEN).filter((d) => /^v\d+\.\d+$/.test(d)).sort()) {
    for (const f of readdirSync(join(GOLDEN, v)).filter((x) => x.endsWith('.mwv')).sort()) {
      out.push({ name: `${v}/${f}`, data: new Uint8Array(readFileSync(join(GOLDEN, v, f))) });
    }
  }
  return out;
}

/**
 * @typedef {{type: number, level: number, reserved: number, payload: Uint8Array}} Chunk
 */

/**
 * The file header and chunks of a well-formed stream.
 * @param {Uint8Array} data
 * @returns {{head: Uint8Array, chunks: Chunk[]}}
 */
export function splitChunks(data) {
  const chunks = [];
  let pos = 8;
  const dv = new DataView(data.buffer, data.byteOffset, data.byteLength);
  while (pos < data.length) {
    const len = dv.getUint32(pos + 4, true);
    chunks.push({ type: data[pos], level: data[pos + 1], reserved: dv.getUint16(pos + 2, true), payload: data.slice(pos + 8, pos + 8 + len) });
    pos += 12 + len;
  }
  return { head: data.slice(0, 8), chunks };
}

/**
 * Frame chunks behind a file header, with valid CRCs.
 * @param {Uint8Array} head
 * @param {Chunk[]} chunks
 * @returns {Uint8Array}
 */
export function assemble(head, chunks) {
  let size = head.length;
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
    dv.setUint32(pos + 8 + c.payload.length, crc32(out, pos, pos + 8 + c.payload.length), true);
    pos += 12 + c.payload.length;
  }
  return out;
}

/**
 * Deterministic PRNG (mulberry32): returns a function giving integers in [0, n).
 * @param {number} seed
 * @returns {(n: number) => number}
 */
export function prng(seed) {
  let a = seed >>> 0;
  return (n) => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return Math.floor((((t ^ (t >>> 14)) >>> 0) / 4294967296) * n);
  };
}
