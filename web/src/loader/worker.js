// Module Web Worker used by MeshwaveLoader: wraps the decoder's StreamDecoder
// (web/src/decoder/index.js) with the request/answer protocol the loader needs.
//
// Requests (each with a numeric `id`; every request gets exactly one answer with the same id):
//   {type:'push', id, bytes: Uint8Array}       -> {type:'pushed', id, events, ms}
//   {type:'positions', id, segment, levels?}   -> {type:'positions', id, segment, frames, fps,
//        firstFrame, positions: Float32Array (frames*V*3, transferred), ms}   (full rate)
//   {type:'basis', id, segment, coefficientsOnly?} -> {type:'basis', id, segment, basis: null |
//        {components, mean?, fields?, coefficients: Float32Array(frames*3*(K+1)), frames}, ms}
// A failure answers {type:'error', id, name, message, chunk?, offset?}: a FormatError names the
// chunk and the byte offset. After an error in 'push' the stream is unusable.

import { StreamDecoder } from '../decoder/index.js';

const decoder = new StreamDecoder();

/** Events as plain, cloneable data (typed arrays are copied by postMessage). */
function plain(ev) {
  if (ev.type === 'unit') {
    const seg = typeof ev.segment === 'object' && ev.segment !== null ? ev.segment.index : ev.segment;
    return { type: 'unit', segment: seg, level: ev.level };
  }
  return ev;
}

function segmentInfo(index) {
  const segs = decoder.segments || [];
  return segs.find((s) => s.index === index) || null;
}

self.onmessage = (e) => {
  const m = e.data;
  const t0 = performance.now();
  try {
    if (m.type === 'push') {
      const events = decoder.push(m.bytes).map(plain);
      const segments = (decoder.segments || []).map((s) => ({ ...s }));
      self.postMessage({ type: 'pushed', id: m.id, events, segments, done: !!decoder.done,
        ms: performance.now() - t0 });
    } else if (m.type === 'positions') {
      const opts = { fullRate: true };
      if (m.levels !== undefined) opts.levels = m.levels;
      const r = decoder.positions(m.segment, opts);
      const info = segmentInfo(m.segment);
      self.postMessage({ type: 'positions', id: m.id, segment: m.segment, frames: r.frames,
        fps: r.fps, firstFrame: r.firstFrame, positions: r.positions,
        levels: m.levels !== undefined ? m.levels : info ? info.levelsAvailable : undefined,
        ms: performance.now() - t0 }, [r.positions.buffer]);
    } else if (m.type === 'basis') {
      const b = decoder.basis(m.segment);
      let basis = null;
      const transfer = [];
      if (b) {
        const copts = { fullRate: true };
        if (m.levels !== undefined) copts.levels = m.levels;
        const coefficients = b.coefficients(copts).slice(); // ours to transfer
        const k1 = b.components + 1;
        basis = { components: b.components, coefficients, frames: coefficients.length / (3 * k1) };
        transfer.push(coefficients.buffer);
        if (!m.coefficientsOnly) { // the fields do not change between levels of a segment
          basis.mean = b.mean;
          basis.fields = b.fields;
          transfer.push(b.mean.buffer, b.fields.buffer);
        }
      }
      const info = segmentInfo(m.segment);
      const levels = m.levels !== undefined ? m.levels : info ? info.levelsAvailable : undefined;
      self.postMessage({ type: 'basis', id: m.id, segment: m.segment, basis, levels,
        ms: performance.now() - t0 }, transfer);
    } else {
      throw new Error(`unknown request type ${JSON.stringify(m.type)}`);
    }
  } catch (err) {
    self.postMessage({ type: 'error', id: m.id, name: err && err.name, message: String(err && err.message || err),
      chunk: err && err.chunk, offset: err && err.offset });
  }
};
