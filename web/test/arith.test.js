// Exact integer arithmetic of docs/format.md 6.5 / 7.2.2 (the count products pass 2^53).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { fillCdf, scaledCount } from '../src/decoder/rangecoder.js';
import { prng } from './streams.js';

/**
 * Reference: the spec's integer formula in BigInt.
 * @param {bigint[]} c
 * @returns {bigint[]}
 */
function cdfRef(c) {
  const n = BigInt(c.length);
  const free = (1n << 24n) - n;
  const total = c.reduce((a, b) => a + b, 0n);
  let top = 0;
  for (let i = 1; i < c.length; i++) if (c[i] > c[top]) top = i;
  const q = c.map((x) => 1n + (x * free) / total);
  q[top] += (1n << 24n) - q.reduce((a, b) => a + b, 0n);
  const cdf = [0n];
  for (const x of q) cdf.push(cdf[cdf.length - 1] + x);
  return cdf;
}

test('scaledCount is exact where float64 is not', () => {
  const free = 2 ** 24 - 42;
  // c * free just above 2^53: a float product rounds
  const c = 2 ** 29 + 12345;
  const total = c + 999;
  const exact = Number((BigInt(c) * BigInt(free)) / BigInt(total));
  assert.equal(scaledCount(c, free, total), exact);
  const rnd = prng(1);
  let naiveWrong = 0;
  for (let i = 0; i < 20000; i++) {
    const t = 2 ** 30 + rnd(2 ** 30) * 64 * 1024 + rnd(1 << 20); // totals up to ~2^46
    const x = Math.min(t, rnd(2) ? t - rnd(1 << 20) : Math.floor(t / (1 + rnd(40))));
    const want = Number((BigInt(x) * BigInt(free)) / BigInt(t));
    assert.equal(scaledCount(x, free, t), want, `c ${x} T ${t}`);
    if (Math.floor((x * free) / t) !== want) naiveWrong++;
  }
  assert.ok(naiveWrong > 0, 'plain float64 arithmetic does go wrong on these counts');
});

test('fillCdf equals the BigInt formula for small and huge counts', () => {
  const rnd = prng(2);
  for (let round = 0; round < 300; round++) {
    const big = round % 2 === 1;
    const c = new Float64Array(42);
    for (let i = 0; i < 42; i++) c[i] = 1 + (big ? rnd(2 ** 20) * 2 ** 20 + rnd(2 ** 20) : rnd(5000)) * (rnd(4) ? 1 : 0);
    const cdf = new Int32Array(43);
    fillCdf(c, 0, 42, cdf, 0);
    const ref = cdfRef(Array.from(c, (x) => BigInt(x)));
    assert.deepEqual(Array.from(cdf), ref.map(Number));
    assert.equal(cdf[42], 2 ** 24);
  }
});
