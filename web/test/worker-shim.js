// Runs src/decoder/worker.js in a Node worker thread: `self` over worker_threads' parentPort.
import { parentPort } from 'node:worker_threads';

// (node --test also runs this file directly, outside a worker: then it does nothing)
if (parentPort) {
const port = parentPort;
/** @type {any} */ (globalThis).self = {
  /**
   * @param {any} m
   * @param {any[]} [transfer]
   */
  postMessage: (m, transfer) => port.postMessage(m, transfer),
  /** @param {(ev: {data: any}) => void} f */
  set onmessage(f) {
    port.on('message', (data) => f({ data }));
  },
};
await import('../src/decoder/worker.js');
}
