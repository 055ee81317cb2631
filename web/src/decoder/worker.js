/**
 * Module Web Worker wrapping StreamDecoder, so that a page never blocks on decoding:
 * `new Worker(new URL('./worker.js', import.meta.url), {type: 'module'})`.
 *
 * Messages in:  `{type: 'push', bytes: Uint8Array}` (stream bytes in file order, any pieces);
 *               `{type: 'positions', segment, fullRate?, levels?, id?}`;
 *               `{type: 'basis', segment, fullRate?, levels?, id?}`.
 * Messages out: the DecoderEvents of each push (`header`, `connectivity`, `unit`), then
 *               `{type: 'pushed', bytes: <total so far>, done}`;
 *               `{type: 'positions', id, segment, frames, fps, firstFrame, levels, positions}`
 *               (Float32Array, transferred);
 *               `{type: 'basis', id, segment, basis: null | {components, mean, fields, coefficients}}`
 *               (coefficients: the Float32Array for the requested levels / fullRate);
 *               `{type: 'error', id?, name, message, chunk, offset}` on a FormatError or another error.
 * @module
 */
import { StreamDecoder, FormatError } from './index.js';

/** @type {{postMessage: (message: any, transfer?: Transferable[]) => void, onmessage: ((ev: {data: any}) => void) | null}} */
const port = /** @type {any} */ (globalThis).self;
const decoder = new StreamDecoder();

/**
 * @param {unknown} e
 * @param {number|undefined} id
 */
function report(e, id) {
  const err = /** @type {Error} */ (e);
  port.postMessage({
    type: 'error',
    id,
    name: err.name,
    message: err.message,
    chunk: e instanceof FormatError ? e.chunk : null,
    offset: e instanceof FormatError ? e.offset : null,
  });
}

port.onmessage = (ev) => {
  const msg = ev.data;
  try {
    if (msg.type === 'push') {
      const events = decoder.push(msg.bytes);
      for (const e of events) port.postMessage(e);
      port.postMessage({ type: 'pushed', bytes: decoder.len, done: decoder.done });
    } else if (msg.type === 'positions') {
      const r = decoder.positions(msg.segment, { fullRate: msg.fullRate, levels: msg.levels });
      port.postMessage({ type: 'positions', id: msg.id, segment: msg.segment, ...r }, [r.positions.buffer]);
    } else if (msg.type === 'basis') {
      const b = decoder.basis(msg.segment);
      const basis = b && {
        components: b.components,
        mean: b.mean,
        fields: b.fields,
        coefficients: b.coefficients({ fullRate: msg.fullRate, levels: msg.levels }),
      };
      const transfer = basis ? [basis.mean.buffer, basis.fields.buffer, basis.coefficients.buffer] : [];
      port.postMessage({ type: 'basis', id: msg.id, segment: msg.segment, basis }, transfer);
    } else {
      throw new TypeError(`unknown message type ${msg.type}`);
    }
  } catch (e) {
    report(e, msg.id);
  }
};
