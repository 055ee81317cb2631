// Module Web Worker used by MeshwaveLoader (web/src/loader/source.js): wraps the decoder's
// StreamDecoder (web/src/decoder/index.js) with the request/answer protocol the loader needs.
// (web/src/decoder/worker.js is the decoder's generic worker; this one answers each request
// by id, times it, and synthesizes what the player shows in the same round trip as the push.)
//
// Requests (each with a numeric `id`; every request gets exactly one answer with the same id):
//   {type:'push', id, bytes: Uint8Array, levels?: number, layers?: number, wasm?: boolean}
//     -> {type:'pushed', id, events, segments: SegmentInfo[], done, data: SegmentData[], ms,
//         received, loadedAt (epoch ms: the push's start, the worker's load), timings (decoder's),
//         meshCached (the mesh came from the page's IndexedDB cache, meshStore.js)}
//     where `events` are the decoder's (the per-layer 'layer' events of a v1.2 stream included;
//     not the v1.0 / v1.1 'unit' ones) and `data` holds, for every segment that got a unit or
//     a layer in this push, what the player shows at the full frame rate (at most `levels`
//     detail levels; a v1.2 stream: at most `layers` layers per segment, given with the first push):
//       {segment, levels, layer, layers, kg, kind:'basis', components,
//        coefficients: Float32Array(frames*3*(K+1)), frames, mean?, fields?}
//        (mean and fields only when they changed since this worker last sent them: the first
//        time, and in v1.2 after every BASIS layer)
//     | {segment, levels, layer, layers, kg, kind:'frames', frames, firstFrame,
//        positions: Float32Array(frames*V*3)}
//     (`layer`: the index of the last layer decoded, v1.0 / v1.1: the detail level; `layers`:
//      the segment's layer count; `kg`: its KG in percent, v1.2 only, else null)
//   {type:'positions', id, segment, levels?} -> {type:'positions', id, ...the 'frames' data}
//   {type:'stream', id, url, headers?, levels?, layers?, wasm?} (or `body`, a ReadableStream
//     instead of `url`): the worker requests the bitstream and reads it itself,
//     cuts it on unit boundaries and pushes it as 'push' does, answering every push with a
//     'pushed' message of this id, {type:'progress', id, loaded, at} per network read, and
//     {type:'streamed', id, bytes} at the end; the page's main thread (busy loading three.js
//     meanwhile) is then not between the network and the decoder.
// A failure answers {type:'error', id, name, message, chunk?, offset?}: a FormatError names the
// chunk and the byte offset. After an error in 'push' the stream is unusable.

import { StreamDecoder } from '../decoder/index.js';
import { addMesh } from '../decoder/stream.js';
import { useWasm } from '../decoder/residuals.js';
import { useWasmStencils } from '../decoder/stencils.js';
import * as meshStore from './meshStore.js';
import { ChunkScanner } from './source.js';
// The decoder's modules, listed here so that the browser requests them all at once with this
// file's imports instead of level by level down the import graph (4 round trips to 2).
import '../decoder/stream.js';
import '../decoder/errors.js';
import '../decoder/bytes.js';
import '../decoder/connectivity.js';
import '../decoder/stencils.js';
import '../decoder/residuals.js';
import '../decoder/band.js';
import '../decoder/lifting.js';
import '../decoder/simd.js';
import '../decoder/rangecoder.js';
import '../decoder/layers.js';
import '../decoder/wasm/residuals.wasm.js';
import '../decoder/wasm/stencils.wasm.js';

// when this module (and so the whole decoder) had loaded: ms since the epoch (timeOrigin based)
const LOADED_AT = performance.timeOrigin + performance.now();

const decoder = new StreamDecoder();
meshStore.warmUp();

function segmentInfo(index) {
  return (decoder.segments || []).find((s) => s.index === index) || null;
}

/** per segment: the basis version whose mean and fields the page has */
const sentBasis = new Map();

/** The data of one segment, and the buffers to transfer. */
function segmentData(index, cap) {
  const info = segmentInfo(index);
  const avail = info ? info.levelsAvailable : 0;
  const levels = cap !== undefined && cap !== null ? Math.min(cap, avail) : avail;
  const quality = {
    layer: info ? info.layersAvailable - 1 : -1,
    layers: info ? info.layers : 0,
    kg: info && info.kg.length ? info.kg[info.kg.length - 1] : null,
  };
  const b = info && info.basis ? decoder.basis(index) : null;
  if (b) {
    const k1 = b.components + 1;
    const coefficients = b.coefficients({ fullRate: true, levels });
    const d = { segment: index, levels, ...quality, kind: 'basis', components: b.components,
      coefficients, frames: coefficients.length / (3 * k1) };
    const transfer = [coefficients.buffer];
    if (sentBasis.get(index) !== b.version) {
      sentBasis.set(index, b.version);
      d.mean = b.mean;
      d.fields = b.fields;
      transfer.push(b.mean.buffer, b.fields.buffer);
    }
    return [d, transfer];
  }
  sentBasis.delete(index); // (a v1.2 basis segment whose residual bands arrived: positions now)
  const r = decoder.positions(index, { fullRate: true, levels });
  return [{ segment: index, levels, ...quality, kind: 'frames', frames: r.frames,
    firstFrame: r.firstFrame, positions: r.positions }, [r.positions.buffer]];
}

let pushes = 0;
const LOOKUP_MS = 60;
/** the stream's first bytes, until its CONNECTIVITY chunk is complete (then null) */
let head = new Uint8Array(0);
/** the CONNECTIVITY chunk's cache entry, once known */
let conn = null;

/** Before the push that completes the CONNECTIVITY chunk: its mesh from the page's cache. */
async function primeMesh(bytes) {
  if (!head) return;
  const all = new Uint8Array(head.length + bytes.length);
  all.set(head);
  all.set(bytes, head.length);
  head = all;
  conn = meshStore.connectivityOf(head);
  if (!conn && head.length < (1 << 22)) return; // (not complete yet; a head that big: give up)
  head = null;
  if (!conn) return;
  conn = { ...conn, payload: conn.payload.slice() };
  // (a cache slower than LOOKUP_MS is not waited for: decoding is then as fast as a hit)
  const late = new Promise((resolve) => setTimeout(() => resolve(null), LOOKUP_MS));
  const cached = await Promise.race([meshStore.lookup(conn).catch(() => null), late]);
  if (cached) addMesh(cached);
}

// Requests are handled one after the other (a push may wait for the mesh cache); a 'stream'
// reads on its own and puts its pushes in the same chain.
let chain = Promise.resolve();
self.onmessage = (e) => {
  if (e.data && e.data.type === 'stream') stream(e.data);
  else chain = chain.then(() => handle(e.data));
};

/** Decode one push; returns the 'pushed' message and its transfer list. */
async function pushBytes(m, t0) {
  if (pushes === 0 && m.wasm === false) { useWasm(false); useWasmStencils(false); }
  if (pushes++ === 0 && m.layers !== undefined && m.layers !== null) decoder.setMaxLayers(m.layers);
  if (head) await primeMesh(m.bytes);
  const computed = !decoder.mesh;
  const events = decoder.push(m.bytes);
  if (computed && decoder.mesh && conn && decoder.timings.connectivity > 0) {
    const mesh = decoder.mesh; // decoded here: kept for the next visit, after this answer
    setTimeout(() => meshStore.store(conn, mesh).catch(() => {}), 0);
  }
  const grew = events.filter((ev) => ev.type === 'unit' || ev.type === 'layer');
  const changed = [...new Set(grew.map((ev) => ev.segment))];
  const data = [];
  const transfer = [];
  for (const s of changed.sort((a, b) => a - b)) {
    const [d, t] = segmentData(s, m.levels);
    data.push(d);
    transfer.push(...t);
  }
  const segments = (decoder.segments || []).map((s) => ({ ...s }));
  return [{ type: 'pushed', id: m.id, events: events.filter((ev) => ev.type !== 'unit'),
    segments, done: !!decoder.done, data, ms: performance.now() - t0,
    received: performance.timeOrigin + t0, loadedAt: LOADED_AT, timings: { ...decoder.timings },
    meshCached: !!(decoder.mesh && decoder.timings.connectivity === 0) }, transfer];
}

/** The 'stream' request: read the body, push it piece by piece (see source.js _pump). */
async function stream(m) {
  const scan = new ChunkScanner();
  const parts = [];
  let received = 0;
  let shown = false; // a push has given data: later pushes take everything that has arrived
  let failed = null;
  let pumping = null;
  const pump = async () => {
    while (parts.length && !failed) {
      let bytes = parts.shift();
      if (shown && parts.length) {
        const all = [bytes, ...parts.splice(0)];
        bytes = new Uint8Array(all.reduce((n, p) => n + p.byteLength, 0));
        let o = 0;
        for (const p of all) { bytes.set(p, o); o += p.byteLength; }
      }
      const t0 = performance.now();
      const [msg, transfer] = await pushBytes({ ...m, bytes }, t0);
      if (msg.data.length) shown = true;
      self.postMessage(msg, transfer);
      // (let the reads that completed meanwhile queue their bytes before the next push)
      await new Promise((resolve) => setTimeout(resolve, 0));
    }
  };
  // pushes go through the request chain (one request at a time, as the page's own)
  const schedule = () => {
    if (pumping) return;
    pumping = chain = chain.then(pump).catch((err) => { failed = err; }).finally(() => { pumping = null; });
  };
  let body = m.body;
  if (!body) { // the worker's own request: no thread but this one between the network and the decoder
    try {
      const res = await fetch(m.url, { headers: m.headers || {} });
      if (!res.ok) {
        let detail = res.statusText;
        try { const j = await res.json(); detail = j.detail || j.title || detail; } catch { /* not JSON */ }
        throw new Error(`GET ${new URL(m.url).pathname}: ${res.status} ${detail}`);
      }
      body = res.body;
    } catch (err) {
      postError(m.id, err);
      return;
    }
  }
  const reader = body.getReader();
  try {
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      self.postMessage({ type: 'progress', id: m.id, loaded: received + value.byteLength, at: performance.timeOrigin + performance.now() });
      for (const piece of scan.split(value)) parts.push(piece);
      received += value.byteLength;
      schedule();
      if (failed) throw failed;
    }
    while (pumping || (parts.length && !failed)) {
      schedule();
      await pumping;
    }
    if (failed) throw failed;
    self.postMessage({ type: 'streamed', id: m.id, bytes: received });
  } catch (err) {
    reader.cancel().catch(() => {});
    postError(m.id, err);
  }
}

function postError(id, err) {
  self.postMessage({ type: 'error', id, name: err && err.name,
    message: String((err && err.message) || err), chunk: err && err.chunk, offset: err && err.offset });
}

async function handle(m) {
  const t0 = performance.now();
  try {
    if (m.type === 'push') {
      const [msg, transfer] = await pushBytes(m, t0);
      self.postMessage(msg, transfer);
    } else if (m.type === 'positions') {
      const info = segmentInfo(m.segment);
      const avail = info ? info.levelsAvailable : 0;
      const levels = m.levels !== undefined ? Math.min(m.levels, avail) : avail;
      const r = decoder.positions(m.segment, { fullRate: true, levels });
      self.postMessage({ type: 'positions', id: m.id, segment: m.segment, levels, kind: 'frames',
        frames: r.frames, firstFrame: r.firstFrame, positions: r.positions,
        ms: performance.now() - t0 }, [r.positions.buffer]);
    } else {
      throw new Error(`unknown request type ${JSON.stringify(m.type)}`);
    }
  } catch (err) {
    postError(m.id, err);
  }
}
