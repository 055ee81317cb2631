// StreamSource: fetches a meshwave stream and decodes it in a Web Worker, without three.js,
// so that a page can start it before three.js has loaded (see web/pages/player.html), and
// MeshwaveLoader turns what it produces into a Mesh.
//
//   const src = openStream('/v1/animations/ID', { token });
//   src.on((ev) => ...)   // replays past events: header, connectivity, segment, progress,
//                         // complete, error
//
// `url` is an animation (`/v1/animations/{id}`), its manifest (`.../manifest`) or a `.mwv` file.
// Bytes go to the worker in file order, in pushes that end on the manifest's level boundaries
// (at most PIECE bytes each), so the coarse level is decoded and shown before the rest however
// fast the bytes arrive (format 1.2: on every quality layer's boundary, so each layer is shown
// as it lands). The worker answers each push with the data of the segments that got a unit or
// a layer: a basis segment's fields (when they change: once, or in v1.2 after each BASIS layer)
// and its per-frame coefficients at the full frame rate, else its positions at the full frame
// rate (the missing details zero, as `--full-rate`).

export const PIECE = 64 * 1024; // largest push to the worker, bytes

const UNIT_ENDS = new Set([2, 3, 4, 6]); // CONNECTIVITY, LF, DETAIL, LAYER (docs/format.md §2)

/** The chunk framing of a `.mwv` byte stream fed piece by piece: the stream offsets where the
 * chunks that end a streaming unit end (`cuts`, increasing; the decoder checks everything). */
export class ChunkScanner {
  constructor() {
    this.cuts = [];
    this.offset = 0; // bytes fed
    this.head = new Uint8Array(8); // the chunk header being read
    this.fill = 0;
    this.skip = 8; // bytes to pass over: the file header first
    this.type = 0;
  }

  /** @param {Uint8Array} bytes the next bytes of the stream */
  feed(bytes) {
    let i = 0;
    while (i < bytes.length) {
      if (this.skip > 0) {
        const n = Math.min(this.skip, bytes.length - i);
        this.skip -= n;
        i += n;
        if (this.skip === 0 && UNIT_ENDS.has(this.type)) this.cuts.push(this.offset + i);
        continue;
      }
      this.head[this.fill++] = bytes[i++];
      if (this.fill === 8) {
        const h = this.head;
        this.type = h[0];
        this.skip = (h[4] | (h[5] << 8) | (h[6] << 16)) + h[7] * 16777216 + 4; // payload + CRC
        this.fill = 0;
      }
    }
    this.offset += bytes.length;
  }

  /**
   * Feed `bytes` and return them cut into pushes: at most PIECE bytes each, and cut where a
   * unit ends, so that a unit is decoded without waiting for the next bytes.
   * @param {Uint8Array} bytes the next bytes of the stream
   * @returns {Uint8Array[]}
   */
  split(bytes) {
    const received = this.offset;
    this.feed(bytes);
    const out = [];
    let start = 0;
    while (start < bytes.byteLength) {
      const at = received + start;
      let end = Math.min(bytes.byteLength, start + PIECE);
      const cut = this.cuts.find((c) => c > at && c < received + end);
      if (cut !== undefined) end = cut - received;
      out.push(bytes.slice(start, end));
      start = end;
    }
    return out;
  }
}

/** The Error of a worker's error answer (a FormatError's chunk and offset kept). */
function workerError(m) {
  const err = new Error(m.message);
  err.name = m.name || 'Error';
  if (m.chunk !== undefined) err.chunk = m.chunk;
  if (m.offset !== undefined) err.offset = m.offset;
  return err;
}

/** Worker client: request/answer by id. */
export class DecoderClient {
  /**
   * @param {string | URL | Worker} worker the worker script, or a worker already started
   * @param {any[]} [backlog] messages that worker sent before this client took it over
   */
  constructor(worker, backlog = []) {
    this.worker = worker instanceof Worker ? worker : new Worker(worker, { type: 'module' });
    this.pending = new Map();
    this.nextId = 1; // (id 0: the 'stream' request a page's boot script sent)
    this.failed = null;
    this.streamMessages = [];
    this.onStream = null;
    this.worker.onmessage = (e) => this._message(e.data);
    for (const m of backlog.splice(0)) this._message(m);
    this.worker.onerror = (e) => {
      const err = new Error(`meshwave decoder worker failed: ${e.message || 'could not start'}`);
      for (const p of this.pending.values()) p.reject(err);
      this.pending.clear();
      this.failed = err;
      if (this.onStream) this.onStream({ type: 'error', id: 0, message: err.message });
    };
  }

  /** Messages of the boot script's 'stream' request (id 0) go to `fn`, the earlier ones first. */
  streamTo(fn) {
    this.onStream = fn;
    for (const m of this.streamMessages.splice(0)) fn(m);
    if (this.failed) fn({ type: 'error', id: 0, message: this.failed.message });
  }

  _message(m) {
    if (m.id === 0) {
      if (this.onStream) this.onStream(m);
      else this.streamMessages.push(m);
      return;
    }
    const p = this.pending.get(m.id);
    if (!p) return;
    this.pending.delete(m.id);
    if (m.type === 'error') p.reject(workerError(m));
    else p.resolve(m);
  }

  request(msg, transfer = []) {
    if (this.failed) return Promise.reject(this.failed);
    const id = this.nextId++;
    return new Promise((resolve, reject) => {
      this.pending.set(id, { resolve, reject });
      this.worker.postMessage({ ...msg, id }, transfer);
    });
  }

  terminate() { this.worker.terminate(); }
}

/**
 * @typedef {object} SourceOptions
 * @property {string|null} [token] read token, sent as `?token=`
 * @property {Record<string,string>} [headers] request headers (e.g. Authorization)
 * @property {boolean} [withCredentials]
 * @property {'stream'|'levels'} [fetchMode] one streamed request, or one per level
 * @property {string} [workerUrl]
 * @property {number} [levels] use at most this many detail levels (default: all that arrive)
 * @property {number} [layers] a v1.2 stream: use at most this many quality layers per segment
 * @property {boolean} [wasm] false: the decoder's residual streams with its JS loops instead of
 *   WebAssembly (a benchmark's baseline; default true where WebAssembly runs)
 * @property {{worker?: Worker, manifest?: Promise<Response>, bitstream?: Promise<Response>,
 *   streamed?: Promise<boolean>, messages?: any[]}} [boot]
 *   a worker and requests a page started before this module loaded (web/pages/player.html):
 *   the manifest of `url` and its bitstream; `streamed`: true if the worker was asked to
 *   request and decode the bitstream itself (a 'stream' request, id 0, with the levels /
 *   layers / wasm options; then `bitstream` is not requested); `messages`: what the worker sent
 *   meanwhile
 */

export class StreamSource {
  /** @param {string} url @param {SourceOptions} [opts] */
  constructor(url, opts = {}) {
    this.url = url;
    this.opts = opts;
    const boot = opts.boot || {};
    this.boot = boot;
    this.client = new DecoderClient(boot.worker || opts.workerUrl || new URL('./worker.js', import.meta.url).href,
      boot.worker ? boot.messages : []);
    this.manifest = null;
    this.header = null;
    this.connectivity = null;
    /** per segment index: {index, firstFrame, frames, levels, layer, layers, kg, data, version} */
    this.segments = [];
    this.stats = {
      bytesLoaded: 0, bytesTotal: 0, decodeMs: 0, synthMs: 0, startedAt: performance.now(),
      marks: { sourceStart: performance.now() }, // ms since the page's navigation start
    };
    this.events = [];
    this.listeners = [];
    this.parts = [];
    this.busy = null;
    this.error = null;
    this.done = this._run().then(
      () => { this.stats.marks.decoded = performance.now(); this._emit({ type: 'complete' }); },
      (err) => { this.error = err; this._emit({ type: 'error', error: err }); },
    );
  }

  /** Calls `fn(event)` for every event so far, then for each new one. */
  on(fn) {
    for (const ev of this.events) fn(ev);
    this.listeners.push(fn);
    return this;
  }

  _emit(ev) {
    if (ev.type !== 'progress') this.events.push(ev);
    for (const fn of this.listeners) fn(ev);
  }

  _withToken(url) {
    const u = new URL(url, location.href);
    if (this.opts.token && !u.searchParams.has('token')) u.searchParams.set('token', this.opts.token);
    return u.href;
  }

  async _fetch(url, early) {
    const res = early ? await early : await fetch(this._withToken(url), {
      headers: this.opts.headers || {},
      credentials: this.opts.withCredentials ? 'include' : 'same-origin',
    });
    if (!res.ok) {
      let detail = res.statusText;
      try { const j = await res.json(); detail = j.detail || j.title || detail; } catch { /* not JSON */ }
      const err = new Error(`GET ${new URL(url, location.href).pathname}: ${res.status} ${detail}`);
      err.status = res.status;
      throw err;
    }
    return res;
  }

  async _run() {
    const u = new URL(this.url, location.href);
    const m = u.pathname.match(/^(.*\/v1\/animations\/[^/]+)(\/manifest)?\/?$/);
    let urls;
    if (m) {
      this.manifest = await (await this._fetch(`${m[1]}/manifest${u.search}`, this.boot.manifest)).json();
      this.stats.marks.manifest = performance.now();
      this.stats.bytesTotal = this.manifest.bytes;
      urls = this.opts.fetchMode === 'levels'
        ? this.manifest.levels.map((l) => l.url) : [this.manifest.bitstream_url];
    } else urls = [u.href];
    // pushes end on unit boundaries: the ends of the CONNECTIVITY, LF, DETAIL and LAYER chunks,
    // found in the bytes themselves (the manifest's units, and a plain .mwv file's too)
    const scan = new ChunkScanner();
    for (const src of urls) {
      const early = this.opts.fetchMode !== 'levels' ? this.boot.bitstream : undefined;
      if (this.opts.fetchMode !== 'levels' && this.boot.streamed) {
        const sent = await this.boot.streamed;
        if (sent) { // the worker requests and reads the bitstream itself
          this.stats.bodyReader = 'worker';
          await this._workerStream();
          continue;
        }
      }
      this.stats.bodyReader = 'page';
      const res = await this._fetch(new URL(src, u).href, early);
      if (!this.stats.bytesTotal) this.stats.bytesTotal = Number(res.headers.get('Content-Length')) || 0;
      const reader = res.body.getReader();
      for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        if (this.error) throw this.error;
        if (!this.stats.bytesLoaded) this.stats.marks.firstBytes = performance.now();
        this.stats.bytesLoaded += value.byteLength;
        this._emit({ type: 'progress', loaded: this.stats.bytesLoaded, total: this.stats.bytesTotal });
        for (const piece of scan.split(value)) this._push(piece);
      }
    }
    while (this.busy) await this.busy;
    if (this.error) throw this.error;
    if (!this.segments.length) throw new Error('the stream ended before its first segment\'s coarse level');
  }

  _push(bytes) {
    this.parts.push(bytes);
    if (!this.busy) this.busy = this._pump();
  }

  async _pump() {
    try {
      while (this.parts.length && !this.error) {
        // Until the first frame, one piece at a time (the coarse level alone); then whatever
        // has arrived meanwhile in one push (a level already superseded is not synthesized).
        let bytes = this.parts.shift();
        if (this.segments.length && this.parts.length) {
          const all = [bytes, ...this.parts.splice(0)];
          bytes = new Uint8Array(all.reduce((n, p) => n + p.byteLength, 0));
          let o = 0;
          for (const p of all) { bytes.set(p, o); o += p.byteLength; }
        }
        const r = await this.client.request({ type: 'push', bytes, levels: this.opts.levels, layers: this.opts.layers,
          wasm: this.opts.wasm },
          [bytes.buffer]);
        this._answer(r);
      }
    } catch (err) {
      this.error = err;
    } finally {
      this.busy = null;
    }
  }

  /** The worker reads the bitstream (the boot script's 'stream' request): its answers. */
  _workerStream() {
    return new Promise((resolve, reject) => {
      this.client.streamTo((m) => {
        if (m.type === 'progress') {
          if (!this.stats.bytesLoaded) this.stats.marks.firstBytes = m.at - performance.timeOrigin;
          this.stats.bytesLoaded = m.loaded;
          this._emit({ type: 'progress', loaded: m.loaded, total: this.stats.bytesTotal });
        } else if (m.type === 'pushed') {
          try { this._answer(m); } catch (err) { reject(err); }
        } else if (m.type === 'streamed') resolve(undefined);
        else if (m.type === 'error') reject(workerError(m));
      });
    });
  }

  /** A push's answer: timings, marks, then the events and the segments' data. */
  _answer(r) {
    this.stats.decodeMs += r.ms;
    const marks = this.stats.marks; // (worker clock: epoch ms; here: ms since navigation)
    if (!marks.workerLoaded) marks.workerLoaded = r.loadedAt - performance.timeOrigin;
    if (!marks.firstPush) marks.firstPush = r.received - performance.timeOrigin;
    this.stats.timings = r.timings;
    if (r.meshCached) this.stats.meshCached = true; // faces and stencils from the page's cache
    this._events(r);
  }

  _events(r) {
    for (const ev of r.events) {
      if (ev.type === 'header') {
        this.header = ev.header;
        this._emit({ type: 'header', header: ev.header });
      } else if (ev.type === 'connectivity') {
        this.connectivity = ev;
        this._emit(ev);
      }
    }
    const infos = new Map((r.segments || []).map((x) => [x.index, x]));
    for (const d of r.data) {
      if (!this.stats.marks.firstUnit) this.stats.marks.firstUnit = performance.now();
      const index = d.segment;
      const info = infos.get(index);
      const prev = this.segments[index];
      if (prev && prev.levels === d.levels && prev.layer === d.layer) continue; // (capped): nothing new
      let data;
      if (d.kind === 'basis') {
        const known = prev && prev.data.kind === 'basis' ? prev.data : null;
        data = { kind: 'basis', mean: d.mean || known.mean, fields: d.fields || known.fields,
          coefficients: d.coefficients, k1: d.components + 1, frames: d.frames };
      } else data = { kind: 'frames', positions: d.positions, frames: d.frames };
      const seg = { index, firstFrame: info ? info.firstFrame : d.firstFrame || 0, frames: d.frames,
        levels: d.levels, layer: d.layer, layers: d.layers, kg: d.kg, data,
        version: (prev ? prev.version : 0) + 1 };
      this.segments[index] = seg;
      this._emit({ type: 'segment', segment: seg, previous: prev || null });
    }
  }

  terminate() { this.client.terminate(); }
}

/** Starts fetching and decoding `url` at once. @param {string} url @param {SourceOptions} [opts] */
export function openStream(url, opts = {}) {
  return new StreamSource(url, opts);
}
