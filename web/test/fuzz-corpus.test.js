// The fuzz corpora replayed through the fuzz harness (web/fuzz/harness.js): the JS fuzzer's
// reproducers (web/fuzz/corpus, one per bug fixed) and the Python fuzzers' streams
// (tests/fuzz/corpus/mwv, mwv_units). Each gives a decoded result or a FormatError naming its
// chunk and offset, the same whole and in pieces, within the allocation bound of its size.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync, readdirSync, existsSync } from 'node:fs';
import { join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { check, installAllocationCounter, alloc, allocBound } from '../fuzz/harness.js';

installAllocationCounter(); // before the decoder allocates anything
const dec = await import('../src/decoder/index.js');

const ROOT = fileURLToPath(new URL('../../', import.meta.url));
const SLOW = 10000; // ms per input, on a loaded machine (they take milliseconds)

/**
 * @param {string} dir
 * @returns {{name: string, data: Uint8Array}[]}
 */
function files(dir) {
  const d = join(ROOT, dir);
  if (!existsSync(d)) return [];
  return readdirSync(d).filter((f) => !f.endsWith('.txt') && !f.endsWith('.md')).sort()
    .map((f) => ({ name: `${dir}/${f}`, data: new Uint8Array(readFileSync(join(d, f))) }));
}

test('the JS reproducers are there (one per bug the fuzzer found)', () => {
  assert.ok(files('web/fuzz/corpus').length > 0, 'web/fuzz/corpus is empty');
});

for (const dir of ['web/fuzz/corpus', 'tests/fuzz/corpus/mwv', 'tests/fuzz/corpus/mwv_units']) {
  test(`${dir}: FormatError or a well-formed decode, bounded`, { timeout: 300000 }, () => {
    const inputs = files(dir);
    const seen = { ok: 0, FormatError: 0 };
    for (const { name, data } of inputs) {
      const t0 = performance.now();
      const got = check(dec, data); // throws a Finding otherwise
      seen[/** @type {'ok'|'FormatError'} */ (got)]++;
      const ms = performance.now() - t0;
      assert.ok(ms < SLOW, `${name}: ${ms.toFixed(0)} ms`);
      assert.ok(alloc.max <= allocBound(data.length), name);
    }
    assert.equal(seen.ok + seen.FormatError, inputs.length);
  });
}

test('the harness finds what it should: a non-FormatError and an allocation beyond the bound', () => {
  const fake = {
    FormatError: dec.FormatError,
    decode: () => { throw new TypeError('x is undefined'); },
    StreamDecoder: dec.StreamDecoder,
  };
  assert.throws(() => check(fake, new Uint8Array(10)), /exception: decode: TypeError/);
  const greedy = { ...fake, decode: () => new Float64Array(allocBound(10) / 8 + 1) };
  assert.throws(() => check(greedy, new Uint8Array(10)), /allocation: one Float64Array/);
  const vague = { ...fake, decode: () => { throw new dec.FormatError('bad', 'LF', 3); } };
  assert.equal(check(vague, new Uint8Array(10)), 'FormatError');
});
