// The residual decoder in WebAssembly (src/decoder/wasm/residuals.ts) and its JS fallback
// (src/decoder/residuals.js) on the same inputs: the golden vectors with the JS path (the
// other tests run the default, WebAssembly), and bit-flipped payloads with fixed CRCs, where
// both must give the same residuals or the same FormatError (message, chunk, byte offset).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync, readdirSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { join } from 'node:path';
import { decode, FormatError } from '../src/decoder/index.js';
import { useWasm, wasmActive } from '../src/decoder/residuals.js';
import { WASM_BASE64 } from '../src/decoder/wasm/residuals.wasm.js';
import { checkVectors } from './vectors.js';
import { goldenStreams, splitChunks, assemble, prng } from './streams.js';

const GOLDEN = fileURLToPath(new URL('../../tests/golden/', import.meta.url));

test('residuals.wasm.js holds the bytes of residuals.wasm (rebuild: node src/decoder/wasm/build.mjs)', () => {
  const wasm = readFileSync(fileURLToPath(new URL('../src/decoder/wasm/residuals.wasm', import.meta.url)));
  assert.equal(Buffer.from(WASM_BASE64, 'base64').compare(wasm), 0);
  useWasm(true);
  assert.ok(wasmActive(), 'the module instantiates in Node');
});

test('the JS fallback decodes every golden prefix as the reference decoder', () => {
  useWasm(false);
  try {
    assert.ok(!wasmActive());
    let n = 0;
    for (const v of readdirSync(GOLDEN).filter((d) => /^v\d+\.\d+$/.test(d))) {
      for (const f of readdirSync(join(GOLDEN, v)).filter((x) => x.endsWith('.mwv'))) {
        const data = new Uint8Array(readFileSync(join(GOLDEN, v, f)));
        n += checkVectors(data, join(GOLDEN, 'vectors', v, f.replace(/\.mwv$/, '.json'))).decodes;
      }
    }
    assert.ok(n > 0);
  } finally {
    useWasm(true);
  }
});

/**
 * @param {Uint8Array} data
 * @returns {string} the outcome: the positions' bytes (hex digest of a few) or the error
 */
function outcome(data) {
  try {
    const a = decode(data);
    let h = 0;
    const u = new Uint32Array(a.positions.buffer, a.positions.byteOffset, a.positions.length);
    for (let i = 0; i < u.length; i++) h = (Math.imul(h, 31) + u[i]) | 0;
    return `ok ${a.frames}x${a.vertices} ${h}`;
  } catch (e) {
    if (e instanceof FormatError) return `FormatError ${e.message}`;
    throw e;
  }
}

test('bit flips with fixed CRCs: WebAssembly and JS give the same result or the same error', () => {
  const rnd = prng(11);
  let errors = 0;
  let same = 0;
  for (const { name, data } of goldenStreams()) {
    const { head, chunks } = splitChunks(data);
    for (let round = 0; round < 60; round++) {
      const ci = rnd(chunks.length);
      const p = chunks[ci].payload;
      if (!p.length) continue;
      const cs = chunks.map((c, j) => (j === ci ? { ...c, payload: c.payload.slice() } : c));
      const i = rnd(p.length);
      cs[ci].payload[i] ^= 1 << rnd(8);
      const bad = assemble(head, cs);
      useWasm(false);
      const js = outcome(bad);
      useWasm(true);
      const wasm = outcome(bad);
      assert.equal(wasm, js, `${name} chunk ${ci} byte ${i}`);
      same++;
      if (js.startsWith('FormatError')) errors++;
    }
  }
  assert.ok(errors > 0 && same > errors, `${same} compared, ${errors} errors`);
});
