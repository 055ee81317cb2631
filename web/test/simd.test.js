// The WebAssembly SIMD basis projection against the plain JS loops (its fallback).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { SIMD, projectSimd } from '../src/decoder/simd.js';
import { project } from '../src/decoder/stream.js';
import { prng } from './streams.js';

test('SIMD projection equals the JS projection (odd and even K, any V)', { skip: SIMD ? false : 'no WebAssembly SIMD here' }, () => {
  const rnd = prng(3);
  for (const [frames, K, V] of [[1, 1, 1], [3, 2, 5], [7, 5, 33], [16, 28, 300], [5, 131, 71], [40, 79, 257]]) {
    const R = K + 1;
    const cf = Float64Array.from({ length: frames * 3 * R }, () => rnd(2000) / 100 - 10);
    const ft = Float64Array.from({ length: V * K }, () => rnd(2000) / 1000 - 1);
    const mean = Float64Array.from({ length: V * 3 }, () => rnd(1000) / 10);
    const a = new Float32Array(frames * V * 3);
    const b = new Float32Array(frames * V * 3);
    assert.ok(projectSimd(cf, frames, K, ft, mean, V, a));
    project(cf, frames, K, ft, mean, V, b);
    let worst = 0;
    for (let i = 0; i < a.length; i++) worst = Math.max(worst, Math.abs(a[i] - b[i]) / (1 + Math.abs(b[i])));
    assert.ok(worst < 1e-6, `frames ${frames} K ${K} V ${V}: ${worst}`);
    // the float64 accumulation through the JS path with a frame buffer gives the same
    const acc = new Float64Array(frames * V * 3);
    project(cf, frames, K, ft, mean, V, acc);
    for (let i = 0; i < b.length; i++) assert.equal(Math.fround(acc[i]), b[i]);
  }
  assert.equal(projectSimd(new Float64Array(3), 1, 0, new Float64Array(0), new Float64Array(3), 1, new Float32Array(3)), false);
});
