// The residual decoder and the stencils in WebAssembly (src/decoder/wasm/*.ts) and their JS
// fallbacks (src/decoder/residuals.js, stencils.js) on the same inputs: the golden vectors with
// the JS paths (the other tests run the default, WebAssembly), the stencils of golden and random
// meshes, and bit-flipped payloads with fixed CRCs, where both residual decoders must give the
// same result or the same FormatError (message, chunk, byte offset).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync, readdirSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { join } from 'node:path';
import { decode, FormatError } from '../src/decoder/index.js';
import { useWasm, wasmActive } from '../src/decoder/residuals.js';
import { buildStencils, buildStencilsJs, useWasmStencils, wasmStencilsActive } from '../src/decoder/stencils.js';
import { WASM_BASE64 } from '../src/decoder/wasm/residuals.wasm.js';
import { WASM_BASE64 as STENCILS_BASE64 } from '../src/decoder/wasm/stencils.wasm.js';
import { checkVectors } from './vectors.js';
import { goldenStreams, splitChunks, assemble, prng } from './streams.js';
import { unpredict, unpredictJs } from '../src/decoder/band.js';

const GOLDEN = fileURLToPath(new URL('../../tests/golden/', import.meta.url));

test('NAME.wasm.js holds the bytes of NAME.wasm (rebuild: node src/decoder/wasm/build.mjs)', () => {
  for (const [name, b64] of [['residuals', WASM_BASE64], ['stencils', STENCILS_BASE64]]) {
    const wasm = readFileSync(fileURLToPath(new URL(`../src/decoder/wasm/${name}.wasm`, import.meta.url)));
    assert.equal(Buffer.from(b64, 'base64').compare(wasm), 0, name);
  }
  useWasm(true);
  assert.ok(wasmActive(), 'residuals.wasm instantiates in Node');
  useWasmStencils(true);
  assert.ok(wasmStencilsActive(), 'stencils.wasm instantiates in Node');
});

/**
 * @param {import('../src/decoder/stencils.js').Stencils} x
 * @param {import('../src/decoder/stencils.js').Stencils} y
 * @param {string} what
 */
function sameStencils(x, y, what) {
  for (const k of /** @type {(keyof typeof x)[]} */ (Object.keys(x))) {
    const a = x[k];
    const b = y[k];
    if (typeof a === 'number') assert.equal(b, a, `${what}: ${k}`);
    else assert.deepEqual(b, a, `${what}: ${k}`);
  }
}

test('stencils: WebAssembly and JS build the same arrays (golden meshes, random meshes)', () => {
  let n = 0;
  for (const v of readdirSync(GOLDEN).filter((d) => /^v\d+\.\d+$/.test(d))) {
    for (const f of readdirSync(join(GOLDEN, v)).filter((x) => x.endsWith('.mwv'))) {
      const a = decode(new Uint8Array(readFileSync(join(GOLDEN, v, f))), { levels: 0 });
      sameStencils(buildStencilsJs(a.faceSizes, a.faceIndices, a.vertices), buildStencils(a.faceSizes, a.faceIndices, a.vertices), `${v}/${f}`);
      n++;
    }
  }
  // random polygon soups: repeated and degenerate corners, a hub vertex of high degree (runs
  // longer than 32: the sorts' other branch), isolated vertices, several components
  const rnd = prng(7);
  for (let round = 0; round < 40; round++) {
    const nv = 1 + rnd(300);
    const nf = rnd(400);
    const sizes = [];
    const idx = [];
    for (let f = 0; f < nf; f++) {
      const m = 3 + (rnd(4) === 0 ? rnd(5) : 0);
      sizes.push(m);
      for (let k = 0; k < m; k++) idx.push(round % 3 === 0 && k === 0 ? 0 : rnd(Math.max(1, nv >> (rnd(3)))));
    }
    const S = Uint32Array.from(sizes);
    const I = Uint32Array.from(idx);
    sameStencils(buildStencilsJs(S, I, nv), buildStencils(S, I, nv), `random mesh ${round}`);
    n++;
  }
  // bad input (a corner out of range): the JS loops take it, no trap
  const bad = buildStencils(Uint32Array.of(3), Uint32Array.of(0, 1, 7), 3);
  assert.equal(bad.vertices, 3);
  assert.ok(n > 40);
});

test('the JS fallback decodes every golden prefix as the reference decoder', () => {
  useWasm(false);
  useWasmStencils(false);
  try {
    assert.ok(!wasmActive() && !wasmStencilsActive());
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
    useWasmStencils(true);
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

test('spatial inverse: WebAssembly and JS give the same indices or the same range error', () => {
  const rnd = prng(5);
  let errors = 0;
  for (let round = 0; round < 30; round++) {
    const nv = 2 + rnd(200);
    const sizes = [];
    const idx = [];
    for (let f = 0; f < 2 * nv; f++) {
      sizes.push(3);
      for (let k = 0; k < 3; k++) idx.push(rnd(nv));
    }
    const st = buildStencils(Uint32Array.from(sizes), Uint32Array.from(idx), nv);
    const C = 1 + rnd(9);
    const pred = Uint8Array.from({ length: C }, () => rnd(3)); // parallelogram, blend, mean
    const big = round % 5 === 4 ? 2 ** 51 : 40; // large values: some rows leave |q| <= 2^52
    const rows = Float64Array.from({ length: nv * C }, () => rnd(2 * big + 1) - big);
    const run = (/** @type {typeof unpredict} */ fn) => {
      const r = rows.slice();
      try {
        fn(r, st, C, pred, 'T', 0);
        return Array.from(r).join(',');
      } catch (e) {
        assert.ok(e instanceof FormatError);
        return e.message;
      }
    };
    const js = run(unpredictJs);
    assert.equal(run(unpredict), js, `round ${round}`);
    if (js.includes('out of range')) errors++;
  }
  assert.ok(errors > 0, 'some rounds leave the range');
});
