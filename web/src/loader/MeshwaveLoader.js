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
import { StreamSource, openStream } from './source.js';

export { StreamSource, openStream };

const BLEND_S = 0.25; // cross-fade from the previous level to a finer one, seconds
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
  constructor(loader, source) {
    super();
    this.loader = loader;
    this.source = source;
    this.manifest = null;
    this.header = null;
    this.indices = null;
    this.vertices = 0;
    this.segments = []; // per segment: {index, firstFrame, frames, levels, data, version}
    this.controller = null;
    this.mesh = null;
    this.geometry = null;
    this.synthesis = loader.synthesis; // 'auto' | 'cpu' | 'gpu'
    this.path = 'cpu'; // the one in use
    this.error = null;
    // the source's counters (bytes, decode time, marks) plus what is shown
    // level: detail levels shown; layer / layers / kg: a v1.2 stream's quality layer shown
    // (the least over the segments at hand), its segment's layer count and the KG (percent,
    // the largest over the segments shown) the encoder recorded for it; step / steps: what
    // the indicator counts (v1.2 layers 0..n-1, else levels 0..N), stepsSeen: in order
    this.stats = Object.assign(source.stats, {
      level: -1, totalLevels: 0, fps: 0, levelFps: 0, firstFrameMs: null, completeMs: null,
      frameMs: 0, path: 'cpu', layer: -1, layers: 0, kg: null, step: -1, steps: 0,
    });
    this._shownFrame = -1;
    this._shownKey = '';
    this._blend = null;
    this._uniforms = null;
    this.ready = new Promise((res, rej) => { this._resolveReady = res; this._rejectReady = rej; });
    this.ready.catch(() => {}); // rejections are reported through 'error' and onError
    // (next microtask: a source started earlier replays its past events, and the caller's
    // listeners must be on by then)
    queueMicrotask(() => source.on((ev) => this._onSource(ev)));
  }

  _onSource(ev) {
    const stats = this.stats;
    if (ev.type === 'header') {
      this.header = ev.header;
      this.manifest = this.source.manifest;
      stats.fps = ev.header.fps;
      stats.totalLevels = ev.header.levels;
      this.controller = new AnimationController(ev.header.fps, ev.header.frames);
    } else if (ev.type === 'connectivity') {
      this._buildMesh(ev);
    } else if (ev.type === 'segment') {
      this._segment(ev.segment, ev.previous);
    } else if (ev.type === 'progress') {
      this.dispatchEvent({ type: 'progress', loaded: ev.loaded, total: ev.total });
    } else if (ev.type === 'complete') {
      stats.completeMs = performance.now() - stats.startedAt;
      stats.completeAt = performance.now();
      this.dispatchEvent({ type: 'complete' });
      this._resolveReady(this);
    } else if (ev.type === 'error') {
      this.error = ev.error;
      this.dispatchEvent({ type: 'error', error: ev.error });
      this._rejectReady(ev.error);
    }
  }

  _segment(seg, prev) {
    if (seg.data.kind === 'basis') this._gpuSetup(seg, prev);
    if (prev && prev.data) this._blend = { segment: seg.index, prev: prev.data, start: performance.now() };
    this.segments[seg.index] = seg;
    // frames playable: the segments decoded so far, from the start
    let n = 0;
    for (const s of this.segments) { if (!s || !s.data) break; n = s.firstFrame + s.frames; }
    const firstTime = this.controller.available === 0;
    this.controller.available = n;
    const lv = this.levelShown();
    const N = this.stats.totalLevels;
    this.stats.level = lv;
    const seen = this.stats.levelsSeen || (this.stats.levelsSeen = []);
    if (seen[seen.length - 1] !== lv) seen.push(lv); // the levels shown, in order
    this.stats.levelFps = this.stats.fps / 2 ** Math.max(0, N - lv);
    const q = this.layerShown();
    Object.assign(this.stats, q);
    const layered = this.header.version[1] >= 2;
    this.stats.step = layered ? q.layer : lv;
    this.stats.steps = layered ? q.layers - 1 : N;
    const steps = this.stats.stepsSeen || (this.stats.stepsSeen = []);
    if (steps[steps.length - 1] !== this.stats.step) steps.push(this.stats.step);
    this.stats.path = this.path;
    if (firstTime) {
      const marks = this.stats.marks; // (ms since navigation: the first frame's own cost)
      marks.firstSegment = performance.now();
      this._setBounds();
      this.update(0);
      marks.firstUpdate = performance.now();
      this.dispatchEvent({ type: 'firstframe' });
    }
    this.dispatchEvent({ type: 'level', segment: seg.index, level: seg.levels, levelShown: lv });
  }

  _gpuSetup(seg, prev, select = true) {
    const d = seg.data;
    d.gpu = false;
    if (this.synthesis === 'cpu') return;
    // 'auto' on a software rasterizer starts on the CPU path (faster there): the field
    // texture and the patched shader wait for the probe (prepareGpu), off the first frame
    if (this.synthesis === 'auto' && this.loader.startPath === 'cpu' && !this._gpuReady) return;
    const limit = this.loader.maxCoefficients;
    if (d.k1 > limit) return; // more fields than the uniform array holds: CPU
    // the fields do not change between the levels of a segment: keep the texture
    const pd = prev && prev.data;
    const same = pd && pd.texture && pd.fields === d.fields;
    d.texture = same ? pd.texture : fieldTexture(d.fields, d.k1, this.vertices);
    if (pd && pd.texture && !same) pd.texture.texture.dispose(); // (a v1.2 BASIS layer: new fields)
    if (!this._uniforms) this._uniforms = patchMaterial(this.mesh.material, limit);
    d.gpu = true;
    if (!prev && select) this.setPath('gpu');
  }

  /** Sets up the GPU path of every basis segment at hand (deferred by startPath 'cpu');
   * returns whether any segment can use it. */
  prepareGpu() {
    this._gpuReady = true;
    let any = false;
    for (const s of this.segments) {
      if (!s || !s.data || s.data.kind !== 'basis') continue;
      if (!s.data.gpu) this._gpuSetup(s, null, false);
      any = any || s.data.gpu;
    }
    if (this.mesh && this.path === 'cpu') this.mesh.material.flatShading = this.loader.flatShading;
    return any;
  }

  /** The segment holding frame `f`, or null. */
  segmentOf(f) {
    for (const s of this.segments) if (s && f >= s.firstFrame && f < s.firstFrame + s.frames) return s;
    return null;
  }

  /** The quality layer shown everywhere (v1.2): the least layer index over the segments
   * received so far, the layer count of that segment, and the largest KG (percent) of the
   * layers shown (null before v1.2). */
  layerShown() {
    let layer = Infinity;
    let layers = 0;
    let kg = null;
    for (const s of this.segments) {
      if (!s || !s.data) continue;
      if (s.layer < layer) { layer = s.layer; layers = s.layers; }
      if (s.kg !== null && s.kg !== undefined) kg = Math.max(kg ?? 0, s.kg);
    }
    return layer === Infinity ? { layer: -1, layers: 0, kg: null } : { layer, layers, kg };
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
      this.mesh.material.flatShading = gpu || this.loader.flatShading;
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
    // (a cross-fade between different fields, a v1.2 BASIS layer, is done on the CPU path)
    const crossFields = a < 1 && blend.prev && blend.prev.kind === 'basis' && blend.prev.fields !== s.data.fields;
    if (this.path === 'gpu' && s.data.gpu && this._uniforms && !crossFields) {
      const u = this._uniforms;
      u.uFields.value = s.data.texture.texture;
      u.uK1.value = s.data.k1; u.uJ.value = s.data.texture.J; u.uW.value = s.data.texture.W;
      if (this._meanShown !== s.data.mean) { // the position attribute holds the segment's mean
        this.geometry.getAttribute('position').array.set(s.data.mean);
        this.geometry.getAttribute('position').needsUpdate = true;
        this._meanShown = s.data.mean;
      }
      u.uBasis.value = 1;
      const coef = this._coefOf(s, f, u.uCoef.value);
      if (a < 1 && blend.prev && blend.prev.kind === 'basis' && blend.prev.fields === s.data.fields) { // linear in the coefficients
        const old = this._coefOf({ data: blend.prev, firstFrame: s.firstFrame }, f, new Float32Array(coef.length));
        for (let i = 0; i < 3 * s.data.k1; i++) coef[i] = old[i] + (coef[i] - old[i]) * a;
      }
    } else {
      if (this._uniforms) this._uniforms.uBasis.value = 0;
      this._meanShown = null;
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
    this.source.terminate();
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
    this.flatShading = false;
    this.maxCoefficients = 200; // K+1 the vertex shader's uniform array holds (vec3 each)
    this.startPath = 'gpu'; // 'auto' synthesis: the path of the first frames ('cpu': GPU set up on prepareGpu)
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
  /** 'auto' synthesis: start on 'gpu' (default) or 'cpu' (the GPU path set up only when
   * `anim.prepareGpu()` is called, e.g. by the player's probe). */
  setStartPath(path) { this.startPath = path === 'cpu' ? 'cpu' : 'gpu'; return this; }
  /** 'stream' (one request, parsed as bytes arrive) or 'levels' (one request per level). */
  setFetchMode(mode) { this.fetchMode = mode; return this; }
  /** Flat shading on the CPU path too (the GPU path always shades flat). */
  setFlatShading(flat) { this.flatShading = !!flat; return this; }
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

  /** Starts loading; returns the MeshwaveAnimation at once (it fills in as bytes arrive).
   * `url` may also be a StreamSource already started (openStream). */
  loadProgressive(url, { onProgress } = {}) {
    const source = url instanceof StreamSource ? url : openStream(url, {
      token: this.token, headers: this.requestHeader, withCredentials: this.withCredentials,
      fetchMode: this.fetchMode, workerUrl: this.workerUrl,
    });
    const anim = new MeshwaveAnimation(this, source);
    if (onProgress) {
      anim.addEventListener('progress', (e) => onProgress({ loaded: e.loaded, total: e.total, lengthComputable: !!e.total }));
    }
    return anim;
  }
}
