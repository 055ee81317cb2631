#!/usr/bin/env node
/**
 * Coverage-guided, structure-aware fuzzing of the JS decoder (web/src/decoder), in Node alone.
 *
 *   node fuzz/fuzz.js [--seconds 60] [--runs N] [--seed 1] [--out DIR] [--max-len 8192]
 *                     [--timeout-ms 20000] [--no-coverage] [--replay FILE|DIR...]
 *   node fuzz/fuzz.js --replay DIR... --minimize OUT   (the smallest of DIR's inputs reaching
 *                     every block they reach beyond the goldens and the Python corpus, to OUT)
 *
 * Seeds: the golden streams (tests/golden/v1.* /*.mwv), the Python fuzzers' corpus of streams
 * (tests/fuzz/corpus/mwv, mwv_units) and web/fuzz/corpus (the JS reproducers). Each input is a
 * seed mutated by web/fuzz/mutate.js (chunk-level: bit flips, fields set to edge values,
 * truncation, chunk duplication / deletion / reordering / retyping, cross-over, length fields
 * off; the harness re-fixes the CRCs) and run by web/fuzz/harness.js `check` (decode whole and in
 * pieces: only a FormatError naming its chunk and offset may come out, allocations bounded by the
 * input size). Coverage: V8's block coverage (node:inspector, `Profiler.takePreciseCoverage`)
 * of the decoder's modules after each input; an input reaching a new block, or a block a new
 * number of times (log2 buckets), joins the corpus (and DIR/corpus when --out is given).
 * Jazzer.js (@jazzer.js/core 4.0.0) was tried first: its prebuilt addon needs glibc 2.38 (this
 * Debian 12 has 2.36) and building it fetches sources from outside npm.
 *
 * The harness runs in a worker thread; the main thread stops it when one input runs longer than
 * --timeout-ms (a hang) or the worker dies (out of memory), and saves that input. Findings go to
 * DIR/findings (or are only printed), one input per distinct finding. With --runs the run is
 * deterministic (same seed, same inputs): the CI gate. Exit status 1 if anything was found.
 * @module
 */
import { Worker, isMainThread, parentPort, workerData } from 'node:worker_threads';
import { readFileSync, readdirSync, mkdirSync, writeFileSync, statSync, existsSync } from 'node:fs';
import { createHash } from 'node:crypto';
import { join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { Session } from 'node:inspector';
import { prng } from '../test/streams.js';

const HERE = fileURLToPath(new URL('.', import.meta.url));
const REPO = resolve(HERE, '../..');
export const JS_CORPUS = join(HERE, 'corpus');

/**
 * Files of the seed directories, sorted: goldens, the Python corpus of streams, the JS corpus.
 * @returns {{name: string, data: Uint8Array}[]}
 */
export function seeds() {
  const out = [];
  const golden = join(REPO, 'tests/golden');
  const dirs = readdirSync(golden).filter((d) => /^v\d+\.\d+$/.test(d)).sort().map((d) => join(golden, d));
  dirs.push(join(REPO, 'tests/fuzz/corpus/mwv'), join(REPO, 'tests/fuzz/corpus/mwv_units'), JS_CORPUS);
  for (const d of dirs) {
    if (!existsSync(d)) continue;
    for (const f of readdirSync(d).sort()) {
      const p = join(d, f);
      if (statSync(p).isFile() && !f.endsWith('.txt') && !f.endsWith('.md')) out.push({ name: p.slice(REPO.length + 1), data: new Uint8Array(readFileSync(p)) });
    }
  }
  return out;
}

/** @param {Uint8Array} b */
const sha1 = (b) => createHash('sha1').update(b).digest('hex');

// -- the worker: the fuzzing loop ---------------------------------------------------------------

async function workerMain() {
  const { opts, shared, resume } = workerData;
  const harness = await import('./harness.js');
  harness.installAllocationCounter();
  const dec = await import('../src/decoder/index.js');
  const { mutate } = await import('./mutate.js');
  const ctl = new Int32Array(shared, 0, 4); // [execs, current length, phase, -]
  const cur = new Uint8Array(shared, 16);
  const r = prng(opts.seed * 2654435761 + resume);
  /** @type {Session|null} */
  let session = null;
  /** @type {Set<number>[]} */
  const seen = Array.from({ length: 8 }, () => new Set());
  /** @type {Map<string, number>} */
  const scriptIds = new Map();
  const post = (/** @type {string} */ m, /** @type {any} */ p = undefined) => {
    let res;
    let err;
    /** @type {Session} */ (session).post(m, p, (e, x) => { err = e; res = x; });
    if (err) throw err;
    return /** @type {any} */ (res);
  };
  if (opts.coverage) {
    session = new Session();
    session.connect();
    post('Profiler.enable');
    post('Profiler.startPreciseCoverage', { callCount: true, detailed: true });
  }
  /** New coverage features since the last call (0 without coverage). */
  const newFeatures = () => {
    if (!session) return 0;
    const res = post('Profiler.takePreciseCoverage').result;
    let fresh = 0;
    for (const sc of res) {
      if (!sc.url.includes('/src/decoder/')) continue;
      let id = scriptIds.get(sc.url);
      if (id === undefined) scriptIds.set(sc.url, (id = scriptIds.size));
      for (const fn of sc.functions) {
        for (const rg of fn.ranges) {
          if (rg.count === 0) continue;
          const b = opts.minimize ? 0 : Math.min(7, 31 - Math.clz32(rg.count)); // minimize: blocks reached
          const key = id * 2 ** 40 + rg.startOffset * 2 ** 20 + (rg.endOffset & 0xfffff);
          if (!seen[b].has(key)) {
            seen[b].add(key);
            fresh++;
          }
        }
      }
    }
    return fresh;
  };
  /** @type {Uint8Array[]} */
  const corpus = [];
  let execs = 0;
  let keeping = !!opts.minimize;
  let findings = 0;
  let ok = 0;
  const t0 = performance.now();
  /** @param {Uint8Array} input @param {boolean} isSeed */
  const runOne = (input, isSeed) => {
    cur.set(input.subarray(0, cur.length));
    Atomics.store(ctl, 1, input.length);
    Atomics.add(ctl, 0, 1);
    execs++;
    try {
      if (harness.check(dec, input) === 'ok') ok++;
    } catch (e) {
      const err = /** @type {any} */ (e);
      if (!(err instanceof harness.Finding)) throw e;
      findings++;
      parentPort?.postMessage({ type: 'finding', kind: err.kind, message: err.message, input });
    }
    const fresh = newFeatures();
    if (isSeed && keeping && fresh > 0) parentPort?.postMessage({ type: 'keep', input, fresh });
    if (isSeed || fresh > 0) corpus.push(input);
    if (!isSeed && fresh > 0) parentPort?.postMessage({ type: 'new', input, fresh });
  };
  if (opts.minimize) { // what the standing seeds reach is not kept again
    keeping = false;
    for (const s of opts.baseData) runOne(s, true);
    keeping = true;
  }
  for (const s of opts.seedData) runOne(s, true);
  const seedCount = corpus.length;
  let last = performance.now();
  const deadline = t0 + opts.seconds * 1000;
  while (opts.runs ? execs < opts.runs : performance.now() < deadline) {
    // newer corpus entries (found by coverage) twice as often as the seeds
    const parent = corpus.length > seedCount && r(3) ? corpus[seedCount + r(corpus.length - seedCount)] : corpus[r(corpus.length)];
    const { out } = mutate(parent, corpus[r(corpus.length)], r, opts.maxLen);
    runOne(out, false);
    if (performance.now() - last > 5000) {
      last = performance.now();
      parentPort?.postMessage({ type: 'stats', execs, corpus: corpus.length, features: seen.reduce((n, s) => n + s.size, 0), ok, findings });
    }
  }
  parentPort?.postMessage({ type: 'done', execs, corpus: corpus.length, features: seen.reduce((n, s) => n + s.size, 0), ok, findings, seeds: seedCount });
}

// -- the main thread: options, watchdog, findings ----------------------------------------------

/** @param {string[]} argv */
function parseArgs(argv) {
  const o = { seconds: 60, runs: 0, seed: 1, out: '', maxLen: 8192, timeoutMs: 20000, coverage: true, replay: /** @type {string[]} */ ([]), quiet: false, minimize: '' };
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    const v = () => argv[++i];
    if (a === '--seconds') o.seconds = Number(v());
    else if (a === '--runs') o.runs = Number(v());
    else if (a === '--seed') o.seed = Number(v());
    else if (a === '--out') o.out = v();
    else if (a === '--max-len') o.maxLen = Number(v());
    else if (a === '--timeout-ms') o.timeoutMs = Number(v());
    else if (a === '--no-coverage') o.coverage = false;
    else if (a === '--quiet') o.quiet = true;
    else if (a === '--minimize') o.minimize = v();
    else if (a === '--replay') while (argv[i + 1] && !argv[i + 1].startsWith('--')) o.replay.push(v());
    else throw new Error(`unknown argument ${a} (see the header of fuzz/fuzz.js)`);
  }
  return o;
}

/**
 * A finding's signature: its kind and where it was thrown (numbers dropped), so that one input
 * is kept per distinct bug.
 * @param {string} kind
 * @param {string} message
 */
function signature(kind, message) {
  const at = message.match(/at [^|]*?\(([^)]*)\)|at (\S+:\d+:\d+)/);
  const where = at ? (at[1] || at[2]).replace(/^.*\/web\//, '') : message.replace(/-?\d+(\.\d+)?(e[+-]?\d+)?/g, 'N');
  return `${kind} ${message.split(':').slice(0, 2).join(':').replace(/-?\d+/g, 'N').slice(0, 120)} @ ${where}`;
}

async function main() {
  const o = parseArgs(process.argv.slice(2));
  const all = seeds();
  const baseData = o.minimize ? all.filter((s) => !s.name.startsWith('web/fuzz/corpus')).map((s) => s.data) : [];
  if (o.replay.length) {
    const files = o.replay.flatMap((p) => (statSync(p).isDirectory() ? readdirSync(p).sort().map((f) => join(p, f)) : [p]));
    o.runs = 0;
    o.seconds = 0;
    all.length = 0;
    for (const f of files) if (!f.endsWith('.txt') && !f.endsWith('.md')) all.push({ name: f, data: new Uint8Array(readFileSync(f)) });
    if (o.minimize) all.sort((a, b) => a.data.length - b.data.length || (a.name < b.name ? -1 : 1));
  }
  if (o.minimize) mkdirSync(o.minimize, { recursive: true });
  const seedData = all.map((s) => (s.data.length > o.maxLen ? s.data.slice(0, o.maxLen) : s.data));
  if (o.out) {
    mkdirSync(join(o.out, 'findings'), { recursive: true });
    mkdirSync(join(o.out, 'corpus'), { recursive: true });
  }
  const shared = new SharedArrayBuffer(16 + Math.max(o.maxLen, ...seedData.map((d) => d.length)));
  const ctl = new Int32Array(shared, 0, 4);
  const cur = new Uint8Array(shared, 16);
  /** @type {Map<string, {count: number, file: string, message: string}>} */
  const found = new Map();
  let totals = { execs: 0, corpus: 0, features: 0, ok: 0, findings: 0, seeds: seedData.length };
  const cpu0 = process.cpuUsage();
  const t0 = performance.now();
  const log = (/** @type {string} */ s) => { if (!o.quiet) console.log(s); };
  /** @param {string} kind @param {string} message @param {Uint8Array} input */
  const record = (kind, message, input) => {
    const sig = signature(kind, message);
    const f = found.get(sig);
    if (f) {
      f.count++;
      return;
    }
    const name = `${kind}-${sha1(input).slice(0, 16)}.mwv`;
    found.set(sig, { count: 1, file: name, message });
    console.log(`FINDING ${name}: ${message.slice(0, 400)}`);
    if (o.out) {
      writeFileSync(join(o.out, 'findings', name), input);
      writeFileSync(join(o.out, 'findings', name + '.txt'), `${message}\n`);
    }
  };
  let resume = 0;
  let remaining = o.runs;
  let remainingS = o.seconds;
  let seedsLeft = seedData;
  for (;;) {
    const started = performance.now();
    const w = new Worker(fileURLToPath(import.meta.url), {
      workerData: { opts: { ...o, runs: remaining, seconds: remainingS, seedData: seedsLeft, baseData }, shared, resume },
      resourceLimits: { maxOldGenerationSizeMb: 2048 },
    });
    const end = await new Promise((done) => {
      let lastExecs = -1;
      let since = performance.now();
      const timer = setInterval(() => {
        const e = Atomics.load(ctl, 0);
        if (e !== lastExecs) {
          lastExecs = e;
          since = performance.now();
        } else if (performance.now() - since > o.timeoutMs) {
          clearInterval(timer);
          const input = cur.slice(0, Atomics.load(ctl, 1));
          record('hang', `one input ran over ${o.timeoutMs} ms`, input);
          w.terminate().then(() => done({ type: 'restart' }));
        }
      }, 100);
      w.on('message', (m) => {
        if (m.type === 'finding') record(m.kind, m.message, m.input);
        else if (m.type === 'keep') writeFileSync(join(o.minimize, sha1(m.input)), m.input);
        else if (m.type === 'new' && o.out) writeFileSync(join(o.out, 'corpus', sha1(m.input)), m.input);
        else if (m.type === 'stats') log(`  ${((performance.now() - t0) / 1000).toFixed(0)} s: ${totals.execs + m.execs} execs, corpus ${m.corpus}, ${m.features} features, ${m.ok} decoded ok, ${totals.findings + m.findings} findings`);
        else if (m.type === 'done') {
          clearInterval(timer);
          done(m);
        }
      });
      w.on('error', (err) => {
        clearInterval(timer);
        const input = cur.slice(0, Atomics.load(ctl, 1));
        record(/out of memory/i.test(String(err)) ? 'oom' : 'exception', `worker died: ${String(err).slice(0, 300)}`, input);
        done({ type: 'restart' });
      });
    });
    const m = /** @type {any} */ (end);
    if (m.type === 'done') {
      totals = { ...m, execs: totals.execs + m.execs, findings: totals.findings + m.findings, seeds: seedData.length };
      break;
    }
    // a hang or a dead worker: go on where it stopped, with the seeds not re-run
    const done = Atomics.load(ctl, 0);
    totals.execs += done;
    Atomics.store(ctl, 0, 0);
    resume++;
    seedsLeft = done < seedsLeft.length ? seedsLeft.slice(done + 1) : [];
    if (o.runs) remaining = Math.max(0, remaining - done);
    else remainingS = Math.max(0, remainingS - (performance.now() - started) / 1000);
    if ((o.runs && remaining === 0) || (!o.runs && remainingS === 0 && !seedsLeft.length)) break;
  }
  const cpu = process.cpuUsage(cpu0);
  const wall = (performance.now() - t0) / 1000;
  const summary = {
    executions: totals.execs, seeds: totals.seeds, corpus: totals.corpus, features: totals.features,
    decodedOk: totals.ok, wallSeconds: +wall.toFixed(1), cpuSeconds: +((cpu.user + cpu.system) / 1e6).toFixed(1),
    execsPerSecond: +(totals.execs / wall).toFixed(1), coverage: o.coverage, seed: o.seed, maxLen: o.maxLen,
    findings: [...found.entries()].map(([sig, f]) => ({ signature: sig, count: f.count, file: f.file, message: f.message.slice(0, 300) })),
  };
  if (o.out) writeFileSync(join(o.out, 'summary.json'), JSON.stringify(summary, null, 1));
  console.log(`fuzz: ${summary.executions} executions in ${summary.wallSeconds} s (${summary.cpuSeconds} s CPU), ${summary.seeds} seeds, corpus ${summary.corpus}, ${summary.features} coverage features, ${summary.decodedOk} decoded ok, ${found.size} distinct findings`);
  for (const f of summary.findings) console.log(`  ${f.count} x ${f.signature} (${f.file})`);
  process.exitCode = found.size ? 1 : 0;
}

if (isMainThread) await main();
else await workerMain();
