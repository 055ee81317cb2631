// Module worker of web/bench/decode.html: decodes each stream (all levels, full rate) once
// cold, then `runs` times (`wasm: false`: the JS fallback of the residual decoder), and answers the wall times (ms). Not a test.
import { decode } from '../src/decoder/index.js';
import { useWasm, wasmActive } from '../src/decoder/residuals.js';
import { useWasmStencils } from '../src/decoder/stencils.js';

self.onmessage = async (e) => {
  const { urls, runs, wasm } = e.data;
  useWasm(wasm !== false); // false: the JS loops only (residuals, spatial inverse, stencils)
  useWasmStencils(wasm !== false);
  const out = [];
  for (const url of urls) {
    const data = new Uint8Array(await (await fetch(url)).arrayBuffer());
    const t0 = performance.now();
    const a = decode(data, { fullRate: true });
    const first = performance.now() - t0;
    const times = [];
    for (let i = 0; i < runs; i++) {
      const t = performance.now();
      decode(data, { fullRate: true });
      times.push(performance.now() - t);
    }
    out.push({ url, wasm: wasmActive(), bytes: data.length, frames: a.frames, vertices: a.vertices, first, times });
  }
  self.postMessage(out);
};
