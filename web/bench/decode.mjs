// JS decoder throughput against the Python decoder on the same streams (not a timed test).
//
//   node web/bench/decode.mjs [--python PY] [--runs N] [--data DIR] [FILE.mwv ...]
//
// Without files: the six real sequences of ../shared/data, encoded once with the Python CLI
// (`PY -m codec.cli encode DATA/NAME /tmp/meshwave-bench/v12/NAME.mwv --kg 0.1`). Measures, per
// stream, CPU time (user + system, best of N warm runs) of decode() in this process and of
// codec.segments.decode (every format version) in one Python process (kernels loaded), in M
// vertex-frames/s, and the whole-process time of decoding the file once (start-up, imports,
// numba cache included). The streams are whatever version the CLI writes (1.2 since issue 10).
import { readFileSync, existsSync, mkdirSync } from 'node:fs';
import { spawnSync } from 'node:child_process';
import { fileURLToPath } from 'node:url';
import { join, basename } from 'node:path';
import os from 'node:os';
import { decode } from '../src/decoder/index.js';
import { useWasm, wasmActive } from '../src/decoder/residuals.js';
import { useWasmStencils } from '../src/decoder/stencils.js';

const ROOT = fileURLToPath(new URL('../../', import.meta.url));
const NAMES = ['chicken-crossing', 'elastic-cow', 'horse-collapse', 'horse-gallop', 'samba', 'walking-cat'];
const args = process.argv.slice(2);
/**
 * @param {string} flag
 * @param {string} dflt
 * @returns {string}
 */
const opt = (flag, dflt) => {
  const i = args.indexOf(flag);
  if (i < 0) return dflt;
  const v = args[i + 1];
  args.splice(i, 2);
  return v;
};
const python = opt('--python', process.env.PYTHON || 'python3');
const runs = Number(opt('--runs', '5'));
const dataDir = opt('--data', join(ROOT, '..', 'shared', 'data'));
let files = args;
if (!files.length) {
  const out = process.env.MESHWAVE_BENCH_DIR || '/tmp/meshwave-bench/v12';
  mkdirSync(out, { recursive: true });
  files = [];
  for (const n of NAMES) {
    const f = join(out, `${n}.mwv`);
    if (!existsSync(f)) {
      if (!existsSync(join(dataDir, n))) continue;
      const r = spawnSync(python, ['-m', 'codec.cli', 'encode', join(dataDir, n), f, '--kg', '0.1'], { cwd: ROOT, stdio: ['ignore', 'ignore', 'inherit'] });
      if (r.status !== 0) throw new Error(`encoding ${n} failed`);
    }
    files.push(f);
  }
}

/** @returns {number} CPU seconds of this process so far */
const cpu = () => {
  const u = process.cpuUsage();
  return (u.user + u.system) / 1e6;
};

const PY_BENCH = `
import sys, time, resource
t_start = time.process_time()
from codec.segments import decode
data = open(sys.argv[1], 'rb').read()
t_first = time.process_time()
a = decode(data)
first = time.process_time() - t_first
whole = time.process_time() - t_start
best = float('inf')
for _ in range(int(sys.argv[2])):
    t0 = time.process_time(); decode(data); best = min(best, time.process_time() - t0)
print(a.positions.shape[0] * a.positions.shape[1], best, first, whole)
`;

const rows = [];
for (const f of files) {
  const data = new Uint8Array(readFileSync(f));
  const a = decode(data, { fullRate: true });
  const vf = a.frames * a.vertices;
  // the residual streams in WebAssembly (the default) and with the JS loops only, interleaved
  let best = Infinity;
  let bestJs = Infinity;
  for (let i = 0; i < runs; i++) {
    useWasm(true);
    useWasmStencils(true);
    let c0 = cpu();
    decode(data, { fullRate: true });
    best = Math.min(best, cpu() - c0);
    useWasm(false);
    useWasmStencils(false);
    c0 = cpu();
    decode(data, { fullRate: true });
    bestJs = Math.min(bestJs, cpu() - c0);
  }
  useWasm(true);
  useWasmStencils(true);
  // whole process, once: node start-up, module load, one decode
  const js = spawnSync(process.execPath, ['--input-type=module', '-e',
    `import {decode} from ${JSON.stringify(join(ROOT, 'web/src/decoder/index.js'))}; import {readFileSync} from 'node:fs';` +
    `const d = new Uint8Array(readFileSync(${JSON.stringify(f)})); const c0 = process.cpuUsage(); decode(d, {fullRate: true});` +
    `const c = process.cpuUsage(c0); const u = process.cpuUsage(); console.log((u.user + u.system) / 1e6, (c.user + c.system) / 1e6);`], { encoding: 'utf8' });
  const [jsProc, jsFirst] = js.stdout.trim().split(/\s+/).map(Number);
  const py = spawnSync(python, ['-c', PY_BENCH, f, String(runs)], { cwd: ROOT, encoding: 'utf8' });
  if (py.status !== 0) throw new Error(py.stderr);
  const [pyVf, pyBest, pyFirst, pyWhole] = py.stdout.trim().split(/\s+/).map(Number);
  if (pyVf !== vf) throw new Error(`${f}: Python decodes ${pyVf} vertex-frames, JS ${vf}`);
  // the Python process time: its own CPU time for imports + first decode (interpreter start excluded)
  rows.push({
    name: basename(f, '.mwv'),
    vf,
    bytes: data.length,
    js: vf / best / 1e6,
    jsOnly: vf / bestJs / 1e6,
    py: vf / pyBest / 1e6,
    jsProc,
    jsFirst,
    pyFirst,
    pyWhole,
  });
}
console.log(`CPU time (user + system), best of ${runs} warm runs, load ${os.loadavg().map((x) => x.toFixed(1)).join(' ')}; JS = the default decoder (residual streams in WebAssembly: ${wasmActive()}), JS-only = its JS fallbacks (residuals, spatial inverse, stencils); first = the first decode in a fresh process (JIT / kernel dispatch cold); process = module load or imports + first decode`);
console.log('| sequence | T x V | bytes | JS M vf/s | JS-only M vf/s | Python M vf/s | JS / Python | JS first decode s | Python first decode s | JS process s | Python imports + first decode s |');
console.log('|---|---|---|---|---|---|---|---|---|---|---|');
for (const r of rows) {
  console.log(`| ${r.name} | ${r.vf} | ${r.bytes} | ${r.js.toFixed(2)} | ${r.jsOnly.toFixed(2)} | ${r.py.toFixed(2)} | ${(r.js / r.py).toFixed(2)} | ${r.jsFirst.toFixed(3)} | ${r.pyFirst.toFixed(3)} | ${r.jsProc.toFixed(2)} | ${r.pyWhole.toFixed(2)} |`);
}
