// MeshwaveLoader: a three.js loader for meshwave streams (.mwv), progressive.
//
//   const loader = new MeshwaveLoader().setToken(token);          // or .setRequestHeader({...})
//   loader.load('/v1/animations/ID', (anim) => { scene.add(anim.mesh); anim.controller.play(); });
//   // each frame: anim.update(deltaSeconds)
//
// `url` is an animation (`/v1/animations/{id}`), its manifest (`.../manifest`) or a `.mwv` file.
// `onLoad` fires as soon as the first segment's coarse level is decoded (the animation plays
// from then on); finer levels and later segments swap in as they arrive (`anim.ready` resolves
// when the stream is complete; `anim` dispatches 'level', 'progress' and 'complete' events).
// Decoding runs in a module Web Worker (./worker.js around web/src/decoder). Frames that the
// levels at hand do not cover are synthesized at the full frame rate (as `--full-rate`).

import {
  BufferAttribute, BufferGeometry, EventDispatcher, Loader, Mesh, MeshStandardMaterial,
} from 'three';
import { fieldTexture, patchMaterial } from './basisMaterial.js';
import { vertexNormals } from './normals.js';

const BLEND_S = 0.25; // cross-fade from the previous level to a finer one, seconds
const PIECE = 64 * 1024; // largest push to the worker, bytes

/** Worker client: request/answer by id. */
class DecoderClient {
  constructor(workerUrl) {
    this.worker = new Worker(workerUrl, { type: 'module' });
    this.pending = new Map();
    this.nextId = 1;
    this.worker.onmessage = (e) => {
      const m = e.data;
      const p = this.pending.get(m.id);
      if (!p) return;
      this.pending.delete(m.id);
      if (m.type === 'error') {
        const err = new Error(m.message);
        err.name = m.name || 'Error';
        if (m.chunk !== undefined) err.chunk = m.chunk;
        if (m.offset !== undefined) err.offset = m.offset;
        p.reject(err);
      } else p.resolve(m);
    };
    this.worker.onerror = (e) => {
      const err = new Error(`meshwave decoder worker failed: ${e.message || 'could not start'}`);
      for (const p of this.pending.values()) p.reject(err);
      this.pending.clear();
      this.failed = err;
    };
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
 * Playback clock: play, pause, seek, loop, speed; frame = floor(time * fps).
 */
export class AnimationController extends EventDispatcher {
  constructor(fps, frames) {
    super();
    this.fps = fps;
    this.frames = frames; // total frames of the animation
    this.available = 0; // frames playable so far (segments decoded, from the start)
    this.time = 0;
    this.playing = false;
    this.loop = true;
    this.speed = 1;
  }

  play() { this.playing = true; this.dispatchEvent({ type: 'play' }); return this; }
  pause() { this.playing = false; this.dispatchEvent({ type: 'pause' }); return this; }
  /** @param {number} frame a frame index (0..frames-1) */
  seek(frame) { this.time = Math.max(0, Math.min(frame, this.frames - 1)) / this.fps; return this; }
  setLoop(loop) { this.loop = !!loop; return this; }
  setSpeed(speed) { this.speed = Number(speed) || 0; return this; }

  /** The frame shown now. */
  get frame() {
    const n = Math.max(1, this.available);
    const f = Math.floor(this.time * this.fps + 1e-6);
    return Math.min(f, n - 1);
  }

  /** Advances the clock by `dt` seconds (when playing). */
  update(dt) {
    if (!this.playing || this.available <= 0) return;
    const n = this.available;
    this.time += dt * this.speed;
    const dur = n / this.fps;
    if (this.time >= dur || this.time < 0) {
      if (this.loop || n < this.frames) this.time = ((this.time % dur) + dur) % dur;
      else { this.time = (n - 1) / this.fps; this.pause(); this.dispatchEvent({ type: 'finished' }); }
    }
  }
}

/**
 * A loaded (or loading) animation: `mesh`, `geometry`, `controller`, `stats`, `ready`.
 */
export class MeshwaveAnimation extends EventDispatcher {
  constructor(loader, client) {
    super();
    this.loader = loader;
    this.client = client;
    this.manifest = null;
    this.header = null;
    this.indices = null;
    this.vertices = 0;
    this.segments = []; // per segment: {index, firstFrame, frames, levels, data}
    this.controller = null;
    this.mesh = null;
    this.geometry = null;
    this.synthesis = loader.synthesis; // 'auto' | 'cpu' | 'gpu'
    this.path = 'cpu'; // the one in use
    this.stats = {
      bytesLoaded: 0, bytesTotal: 0, decodeMs: 0, synthMs: 0, level: -1, totalLevels: 0,
      fps: 0, levelFps: 0, startedAt: performance.now(), firstFrameMs: null, completeMs: null,
      frameMs: 0, path: 'cpu',
      marks: {}, // performance.now() (ms since the page's navigation start) of the milestones
    };
    this._shownFrame = -1;
    this._shownKey = '';
    this._blend = null;
    this._uniforms = null;
    this.ready = new Promise((res, rej) => { this._resolveReady = res; this._rejectReady = rej; });
  }

  /** The segment holding frame `f`, or null. */
  segmentOf(f) {
    for (const s of this.segments) if (s && f >= s.firstFrame && f < s.firstFrame + s.frames) return s;
    return null;
  }

  /** The detail level shown everywhere: the least over the segments received so far. */
  levelShown() {
    let lv = Infinity;
    for (const s of this.segments) if (s && s.data) lv = Math.min(lv, s.levels);
    return lv === Infinity ? -1 : lv;
  }

  _buildMesh(connectivity) {
    const V = this.vertices = this.header.vertices;
    const geom = new BufferGeometry();
    this.indices = connectivity.indices;
    geom.setIndex(new BufferAttribute(this.indices, 1));
    const pos = new BufferAttribute(new Float32Array(V * 3), 3);
    pos.setUsage(35048); // DynamicDrawUsage
    const nrm = new BufferAttribute(new Float32Array(V * 3), 3);
    nrm.setUsage(35048);
    geom.setAttribute('position', pos);
    geom.setAttribute('normal', nrm);
    const material = this.loader.material || new MeshStandardMaterial({
      color: 0xb8c4d6, roughness: 0.6, metalness: 0.05,
    });
    this.geometry = geom;
    this.mesh = new Mesh(geom, material);
    this.mesh.frustumCulled = false; // the geometry moves; bounds follow the first frame only
    this.mesh.name = 'meshwave';
  }

  /** Bounds of the frames at hand (up to 9 of them sampled): the camera frames these. */
  _setBounds() {
    const n = this.controller.available;
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    const tmp = new Float32Array(this.vertices * 3);
    for (let i = 0; i < 9; i++) {
      const p = this.framePositions(Math.min(n - 1, Math.round((i * (n - 1)) / 8)), tmp);
      for (let j = 0; j < p.length; j += 3) {
        for (let c = 0; c < 3; c++) {
          const x = p[j + c];
          if (x < lo[c]) lo[c] = x;
          if (x > hi[c]) hi[c] = x;
        }
      }
    }
    this.geometry.computeBoundingBox();
    this.geometry.boundingBox.min.fromArray(lo);
    this.geometry.boundingBox.max.fromArray(hi);
    this.geometry.computeBoundingSphere();
    this.geometry.boundingBox.getBoundingSphere(this.geometry.boundingSphere);
  }

  /** 'gpu' (basis segments synthesized in the vertex shader, flat shading from screen-space
   * derivatives) or 'cpu' (positions and vertex normals computed here). */
  setPath(path) {
    const gpu = path === 'gpu' && !!this._uniforms;
    this.path = gpu ? 'gpu' : 'cpu';
    this.stats.path = this.path;
    if (this.mesh && this._uniforms) {
      this.mesh.material.flatShading = gpu;
      this.mesh.material.needsUpdate = true;
      if (!gpu) this._uniforms.uBasis.value = 0;
    }
    this._shownKey = '';
    return this;
  }

  /** Positions of frame `f` (V*3 floats) from the data at hand, synthesized on the CPU for
   * a basis segment. Returns null when the frame has not arrived. */
  framePositions(f, out) {
    const s = this.segmentOf(f);
    if (!s || !s.data) return null;
    const V = this.vertices;
    const dst = out || new Float32Array(V * 3);
    const t = f - s.firstFrame;
    if (s.data.kind === 'frames') {
      dst.set(s.data.positions.subarray(t * V * 3, (t + 1) * V * 3));
      return dst;
    }
    const { mean, fields, coefficients, k1 } = s.data;
    const c = coefficients.subarray(t * 3 * k1, (t + 1) * 3 * k1);
    const acc = this._acc && this._acc.length === V * 3 ? this._acc : (this._acc = new Float64Array(V * 3));
    acc.set(mean); // float64 sums, one rounding at the end (as the decoder does)
    for (let k = 0; k < k1; k++) {
      const cx = c[k], cy = c[k1 + k], cz = c[2 * k1 + k];
      const row = k * V;
      for (let v = 0; v < V; v++) {
        const w = fields[row + v];
        acc[3 * v] += w * cx; acc[3 * v + 1] += w * cy; acc[3 * v + 2] += w * cz;
      }
    }
    dst.set(acc);
    return dst;
  }

  /** All frames received so far at the current levels, frame-major (frames*V*3). */
  positions() {
    const n = this.controller ? this.controller.available : 0;
    const V = this.vertices;
    const out = new Float32Array(n * V * 3);
    const tmp = new Float32Array(V * 3);
    for (let f = 0; f < n; f++) out.set(this.framePositions(f, tmp), f * V * 3);
    return out;
  }

  _coefOf(s, f, out) {
    const { coefficients, k1 } = s.data;
    const t = f - s.firstFrame;
    const c = coefficients.subarray(t * 3 * k1, (t + 1) * 3 * k1);
    for (let k = 0; k < k1; k++) { out[3 * k] = c[k]; out[3 * k + 1] = c[k1 + k]; out[3 * k + 2] = c[2 * k1 + k]; }
    return out;
  }

  /** Draws frame `controller.frame` into the geometry (or the GPU uniforms); call per frame. */
  update(dt = 0) {
    if (!this.controller || !this.mesh) return;
    const t0 = performance.now();
    this.controller.update(dt);
    const f = this.controller.frame;
    const s = this.segmentOf(f);
    if (!s || !s.data) return;
    const blend = this._blend;
    let a = 1;
    if (blend) {
      a = Math.min(1, (performance.now() - blend.start) / (BLEND_S * 1000));
      if (a >= 1 || blend.segment !== s.index) this._blend = null;
    }
    const key = `${f}:${s.version}:${a}`;
    if (key === this._shownKey) return;
    this._shownKey = key;
    const V = this.vertices;
    if (this.path === 'gpu' && s.data.kind === 'basis' && this._uniforms) {
      const u = this._uniforms;
      if (u.uFields.value !== s.data.texture.texture) {
        u.uFields.value = s.data.texture.texture;
        u.uK1.value = s.data.k1; u.uJ.value = s.data.texture.J; u.uW.value = s.data.texture.W;
        this.geometry.getAttribute('position').array.set(s.data.mean);
        this.geometry.getAttribute('position').needsUpdate = true;
      }
      u.uBasis.value = 1;
      const coef = this._coefOf(s, f, u.uCoef.value);
      if (a < 1 && blend.prev && blend.prev.kind === 'basis' && blend.prev.k1 === s.data.k1) {
        const old = this._coefOf({ data: blend.prev, firstFrame: s.firstFrame }, f, new Float32Array(coef.length));
        for (let i = 0; i < 3 * s.data.k1; i++) coef[i] = old[i] + (coef[i] - old[i]) * a;
      }
    } else {
      if (this._uniforms) this._uniforms.uBasis.value = 0;
      const pos = this.geometry.getAttribute('position');
      this.framePositions(f, pos.array);
      if (a < 1 && blend.prev) {
        const old = this._prevFrame || (this._prevFrame = new Float32Array(V * 3));
        const prevSeg = { ...s, data: blend.prev };
        const saved = this.segments[s.index];
        this.segments[s.index] = prevSeg;
        this.framePositions(f, old);
        this.segments[s.index] = saved;
        const p = pos.array;
        for (let i = 0; i < p.length; i++) p[i] = old[i] + (p[i] - old[i]) * a;
      }
      pos.needsUpdate = true;
      const nrm = this.geometry.getAttribute('normal');
      vertexNormals(pos.array, this.indices, nrm.array);
      nrm.needsUpdate = true;
    }
    this._shownFrame = f;
    this.stats.frameMs = performance.now() - t0;
    if (this.stats.firstFrameMs === null) {
      this.stats.firstFrameMs = performance.now() - this.stats.startedAt;
      this.stats.firstFrameAt = performance.now(); // since the page's navigation start
    }
  }

  dispose() {
    this.client.terminate();
    if (this.geometry) this.geometry.dispose();
    for (const s of this.segments) if (s && s.data && s.data.texture) s.data.texture.texture.dispose();
  }
}

/** Loader for meshwave streams, in the manner of three.js's DRACOLoader and GLTFLoader. */
export class MeshwaveLoader extends Loader {
  constructor(manager) {
    super(manager);
    this.workerUrl = new URL('./worker.js', import.meta.url).href;
    this.token = null;
    this.synthesis = 'auto';
    this.fetchMode = 'stream';
    this.material = null;
  }

  /** Folder holding the decoder worker (`worker.js`), like DRACOLoader.setDecoderPath. */
  setDecoderPath(path) {
    this.workerUrl = new URL('worker.js', new URL(path.endsWith('/') ? path : `${path}/`, location.href)).href;
    return this;
  }

  /** The worker script itself. */
  setWorkerUrl(url) { this.workerUrl = url; return this; }
  /** A read token: sent as `?token=` on every request (no API key needed). */
  setToken(token) { this.token = token || null; return this; }
  /** 'auto' (measure, keep the faster), 'cpu' or 'gpu' synthesis of basis segments. */
  setSynthesis(mode) { this.synthesis = mode; return this; }
  /** 'stream' (one request, parsed as bytes arrive) or 'levels' (one request per level). */
  setFetchMode(mode) { this.fetchMode = mode; return this; }
  /** The material of the mesh (default a MeshStandardMaterial). */
  setMaterial(material) { this.material = material; return this; }

  load(url, onLoad, onProgress, onError) {
    this.manager.itemStart(url);
    const anim = this.loadProgressive(url, { onProgress });
    let first = true;
    anim.addEventListener('firstframe', () => {
      if (first) { first = false; if (onLoad) onLoad(anim); }
    });
    anim.ready.then(() => this.manager.itemEnd(url), (err) => {
      if (onError) onError(err); else console.error(err);
      this.manager.itemError(url);
      this.manager.itemEnd(url);
    });
    return anim;
  }

  _withToken(url) {
    const u = new URL(url, location.href);
    if (this.token && !u.searchParams.has('token')) u.searchParams.set('token', this.token);
    return u.href;
  }

  async _fetch(url) {
    const res = await fetch(this._withToken(url), {
      headers: this.requestHeader, credentials: this.withCredentials ? 'include' : 'same-origin',
    });
    if (!res.ok) {
      let detail = res.statusText;
      try { const j = await res.json(); detail = j.detail || j.title || detail; } catch { /* not json */ }
      throw new Error(`GET ${url}: ${res.status} ${detail}`);
    }
    return res;
  }

  /** Starts loading; returns the MeshwaveAnimation at once (it fills in as bytes arrive). */
  loadProgressive(url, { onProgress } = {}) {
    const anim = new MeshwaveAnimation(this, new DecoderClient(this.workerUrl));
    this._run(anim, url, onProgress).then(
      () => {
        anim.stats.completeMs = performance.now() - anim.stats.startedAt;
        anim.stats.completeAt = performance.now();
        anim.dispatchEvent({ type: 'complete' });
        anim._resolveReady(anim);
      },
      (err) => { anim.error = err; anim.dispatchEvent({ type: 'error', error: err }); anim._rejectReady(err); },
    );
    return anim;
  }

  async _run(anim, url, onProgress) {
    const u = new URL(url, location.href);
    const m = u.pathname.match(/^(.*\/v1\/animations\/[^/]+)(\/manifest)?\/?$/);
    let sources;
    if (m) {
      const manifest = await (await this._fetch(`${m[1]}/manifest${u.search}`)).json();
      anim.manifest = manifest;
      anim.stats.marks.manifest = performance.now();
      anim.stats.bytesTotal = manifest.bytes;
      sources = this.fetchMode === 'levels' ? manifest.levels.map((l) => l.url) : [manifest.bitstream_url];
    } else sources = [u.href];
    const queue = new PushQueue(anim, this);
    // Pushes end on level boundaries (the manifest's offsets) or every PIECE bytes, so that
    // the coarse level is decoded and drawn before the rest, however fast the bytes come.
    const cuts = anim.manifest ? anim.manifest.levels.map((l) => l.offset + l.length) : [];
    let received = 0;
    const feed = (value) => {
      let start = 0;
      while (start < value.byteLength) {
        const at = received + start;
        let end = Math.min(value.byteLength, start + PIECE);
        const cut = cuts.find((c) => c > at && c < received + end);
        if (cut !== undefined) end = cut - received;
        queue.push(value.subarray(start, end));
        start = end;
      }
      received += value.byteLength;
    };
    for (const src of sources) {
      const res = await this._fetch(new URL(src, u).href);
      if (!anim.stats.bytesTotal) anim.stats.bytesTotal = Number(res.headers.get('Content-Length')) || 0;
      const reader = res.body.getReader();
      for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        if (!anim.stats.bytesLoaded) anim.stats.marks.firstBytes = performance.now();
        anim.stats.bytesLoaded += value.byteLength;
        if (onProgress) onProgress({ loaded: anim.stats.bytesLoaded, total: anim.stats.bytesTotal, lengthComputable: !!anim.stats.bytesTotal });
        anim.dispatchEvent({ type: 'progress', loaded: anim.stats.bytesLoaded, total: anim.stats.bytesTotal });
        feed(value);
      }
    }
    await queue.drain();
    if (!anim.controller) throw new Error('the stream ended before its first segment\'s coarse level');
  }
}

/** Pushes bytes to the worker in order and turns its events into geometry updates. Bytes
 * arriving while the worker is busy are batched into the next push. */
class PushQueue {
  constructor(anim, loader) {
    this.anim = anim;
    this.loader = loader;
    this.parts = [];
    this.busy = null;
    this.error = null;
  }

  push(bytes) {
    if (this.error) throw this.error;
    this.parts.push(bytes);
    if (!this.busy) this.busy = this._pump();
  }

  async drain() {
    while (this.busy) await this.busy;
    if (this.error) throw this.error;
  }

  async _pump() {
    try {
      while (this.parts.length) {
        const bytes = this.parts.shift().slice(); // a copy of its own, to transfer
        const r = await this.anim.client.request({ type: 'push', bytes }, [bytes.buffer]);
        this.anim.stats.decodeMs += r.ms;
        await this._events(r);
      }
    } catch (err) {
      this.error = err;
    } finally {
      this.busy = null;
    }
  }

  async _events(r) {
    const anim = this.anim;
    const changed = new Set();
    for (const ev of r.events) {
      if (ev.type === 'header') {
        anim.header = ev.header;
        anim.stats.fps = ev.header.fps;
        anim.stats.totalLevels = ev.header.levels;
        anim.controller = new AnimationController(ev.header.fps, ev.header.frames);
      } else if (ev.type === 'connectivity') {
        anim._buildMesh(ev);
      } else if (ev.type === 'unit') {
        changed.add(ev.segment);
        if (!anim.stats.marks.firstUnit) anim.stats.marks.firstUnit = performance.now();
      }
    }
    const infos = new Map((r.segments || []).map((s) => [s.index, s]));
    for (const index of [...changed].sort((a, b) => a - b)) {
      await this._refresh(index, infos.get(index));
    }
  }

  async _refresh(index, info) {
    const anim = this.anim;
    const client = anim.client;
    const t0 = performance.now();
    let data = null;
    let levels = info ? info.levelsAvailable : 0;
    const wantBasis = info ? info.basis : true;
    const prevData = anim.segments[index] && anim.segments[index].data;
    if (wantBasis) {
      // a basis segment: only its coefficients are synthesized here; the frames are summed
      // from the fields per drawn frame (vertex shader, or CPU in framePositions)
      const known = prevData && prevData.kind !== 'frames' ? prevData : null;
      const b = await client.request({ type: 'basis', segment: index, coefficientsOnly: !!known });
      anim.stats.decodeMs += b.ms;
      if (b.basis) {
        const k1 = b.basis.components + 1;
        data = { kind: 'basis', mean: known ? known.mean : b.basis.mean,
          fields: known ? known.fields : b.basis.fields,
          coefficients: b.basis.coefficients, k1, frames: b.basis.frames };
        if (b.levels !== undefined) levels = b.levels;
      }
    }
    if (!data) {
      const p = await client.request({ type: 'positions', segment: index });
      anim.stats.decodeMs += p.ms;
      data = { kind: 'frames', positions: p.positions, frames: p.frames };
      if (p.levels !== undefined) levels = p.levels;
      info = info || { index, firstFrame: p.firstFrame, frames: p.frames };
    }
    const prev = anim.segments[index];
    const seg = {
      index, firstFrame: info ? info.firstFrame : 0, frames: data.frames, levels,
      data, version: (prev ? prev.version : 0) + 1,
    };
    if (data.kind === 'basis') this._gpuSetup(seg, prev);
    if (prev && prev.data) anim._blend = { segment: index, prev: prev.data, start: performance.now() };
    anim.segments[index] = seg;
    anim.stats.synthMs += performance.now() - t0;
    // frames playable: the segments decoded so far, from the start
    let n = 0;
    for (const s of anim.segments) { if (!s || !s.data) break; n = s.firstFrame + s.frames; }
    const firstTime = anim.controller.available === 0;
    anim.controller.available = n;
    const lv = anim.levelShown();
    const N = anim.stats.totalLevels;
    anim.stats.level = lv;
    anim.stats.levelFps = anim.stats.fps / 2 ** Math.max(0, N - lv);
    anim.stats.path = anim.path;
    if (firstTime) {
      anim._setBounds();
      anim.update(0);
      anim.dispatchEvent({ type: 'firstframe' });
    }
    anim.dispatchEvent({ type: 'level', segment: index, level: levels, levelShown: lv });
  }

  _gpuSetup(seg, prev) {
    const anim = this.anim;
    const d = seg.data;
    if (anim.synthesis === 'cpu') { d.kind = 'basis-cpu'; return; }
    // fields do not change between levels of a segment: reuse the texture
    if (prev && prev.data && prev.data.kind === 'basis' && prev.data.k1 === d.k1 && prev.data.texture) {
      d.texture = prev.data.texture;
    } else d.texture = fieldTexture(d.fields, d.k1, anim.vertices);
    if (!anim._uniforms) {
      anim._uniforms = patchMaterial(anim.mesh.material, Math.max(d.k1, anim.loader.maxComponents || 64));
    }
    if (d.k1 > anim._uniforms.uCoef.value.length / 3) d.kind = 'basis-cpu';
    else if (!prev) anim.setPath('gpu');
  }
}

