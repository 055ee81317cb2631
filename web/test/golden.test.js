// The JS decoder against the golden vectors (tests/golden/vectors, written by
// tests/golden/make_vectors.py from the Python decoder): every golden stream, every prefix.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync, readdirSync, existsSync } from 'node:fs';
import { fileURLToPath } from 'node:url';
import { join } from 'node:path';
import { checkVectors } from './vectors.js';

const GOLDEN = fileURLToPath(new URL('../../tests/golden/', import.meta.url));
const versions = readdirSync(GOLDEN).filter((d) => /^v\d+\.\d+$/.test(d)).sort();

test('there are golden streams with vectors', () => {
  assert.ok(versions.includes('v1.0'));
  for (const v of versions) {
    for (const f of readdirSync(join(GOLDEN, v)).filter((x) => x.endsWith('.mwv'))) {
      assert.ok(existsSync(join(GOLDEN, 'vectors', v, f.replace(/\.mwv$/, '.json'))), `vectors of ${v}/${f}`);
    }
  }
});

for (const v of versions) {
  for (const f of readdirSync(join(GOLDEN, v)).filter((x) => x.endsWith('.mwv')).sort()) {
    test(`golden ${v}/${f}: every prefix decodes as the reference decoder`, () => {
      const data = new Uint8Array(readFileSync(join(GOLDEN, v, f)));
      const r = checkVectors(data, join(GOLDEN, 'vectors', v, f.replace(/\.mwv$/, '.json')));
      assert.ok(r.decodes > 0);
    });
  }
}
