// Module Web Worker used by MeshwaveLoader (web/src/loader/source.js): wraps the decoder's
// StreamDecoder (web/src/decoder/index.js) with the request/answer protocol the loader needs.
// (web/src/decoder/worker.js is the decoder's generic worker; this one answers each request
// by id, times it, and synthesizes what the player shows in the same round trip as the push.)
//
// Requests (each with a numeric `id`; every request gets exactly one answer with the same id):
//   {type:'push', id, bytes: Uint8Array, known?: number[], levels?: number}
//     -> {type:'pushed', id, events, segments: SegmentInfo[], done, data: SegmentData[], ms,
//         received, loadedAt (epoch ms: the push's start, the worker's load), timings (decoder's)}
//     where `data` holds, for every segment that got a unit in this push, what the player
//     shows at the full frame rate (at most `levels` detail levels):
//       {segment, levels, kind:'basis', components, coefficients: Float32Array(frames*3*(K+1)),
//        frames, mean?, fields?}   (mean and fields left out for the segments in `known`)
//     | {segment, levels, kind:'frames', frames, firstFrame, positions: Float32Array(frames*V*3)}
//   {type:'positions', id, segment, levels?} -> {type:'positions', id, ...the 'frames' data}
// A failure answers {type:'error', id, name, message, chunk?, offset?}: a FormatError names the
// chunk and the byte offset. After an error in 'push' the stream is unusable.

import { StreamDecoder } from '../decoder/index.js';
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

// when this module (and so the whole decoder) had loaded: ms since the epoch (timeOrigin based)
const LOADED_AT = performance.timeOrigin + performance.now();

const decoder = new StreamDecoder();

function segmentInfo(index) {
  return (decoder.segments || []).find((s) => s.index === index) || null;
}

/** The data of one segment, and the buffers to transfer. */
function segmentData(index, known, cap) {
  const info = segmentInfo(index);
  const avail = info ? info.levelsAvailable : 0;
  const levels = cap !== undefined && cap !== null ? Math.min(cap, avail) : avail;
  const b = info && info.basis ? decoder.basis(index) : null;
  if (b) {
    const k1 = b.components + 1;
    const coefficients = b.coefficients({ fullRate: true, levels });
    const d = { segment: index, levels, kind: 'basis', components: b.components, coefficients,
      frames: coefficients.length / (3 * k1) };
    const transfer = [coefficients.buffer];
    if (!known.has(index)) { // the fields do not change between the levels of a segment
      d.mean = b.mean;
      d.fields = b.fields;
      transfer.push(b.mean.buffer, b.fields.buffer);
    }
    return [d, transfer];
  }
  const r = decoder.positions(index, { fullRate: true, levels });
  return [{ segment: index, levels, kind: 'frames', frames: r.frames, firstFrame: r.firstFrame,
    positions: r.positions }, [r.positions.buffer]];
}

self.onmessage = (e) => {
  const m = e.data;
  const t0 = performance.now();
  try {
    if (m.type === 'push') {
      const events = decoder.push(m.bytes);
      const changed = [...new Set(events.filter((ev) => ev.type === 'unit').map((ev) => ev.segment))];
      const known = new Set(m.known || []);
      const data = [];
      const transfer = [];
      for (const s of changed.sort((a, b) => a - b)) {
        const [d, t] = segmentData(s, known, m.levels);
        data.push(d);
        transfer.push(...t);
      }
      const segments = (decoder.segments || []).map((s) => ({ ...s }));
      self.postMessage({ type: 'pushed', id: m.id, events: events.filter((ev) => ev.type !== 'unit'),
        segments, done: !!decoder.done, data, ms: performance.now() - t0,
        received: performance.timeOrigin + t0, loadedAt: LOADED_AT, timings: { ...decoder.timings } }, transfer);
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
    self.postMessage({ type: 'error', id: m.id, name: err && err.name,
      message: String((err && err.message) || err), chunk: err && err.chunk, offset: err && err.offset });
  }
};
