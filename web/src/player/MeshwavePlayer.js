// MeshwavePlayer: a canvas, a scene and a render loop around MeshwaveLoader.
//
//   const player = new MeshwavePlayer(canvas, { token });
//   await player.open('/v1/animations/ID');    // resolves at the first drawn frame
//   player.animation.ready.then(...)           // every level decoded
//
// In 'auto' synthesis, a stream coded with the trajectory basis is first drawn on the GPU;
// once the stream is complete the player times both paths (update + render, a few dozen
// frames each) and keeps the faster one (`player.pathTimes`).

import {
  AmbientLight, BufferAttribute, BufferGeometry, Color, DirectionalLight, Mesh, MeshLambertMaterial,
  MeshStandardMaterial, PerspectiveCamera, Scene, WebGLRenderer,
} from 'three';
import { patchMaterial } from '../loader/basisMaterial.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { MeshwaveLoader } from '../loader/MeshwaveLoader.js';

const PROBE_FRAMES = 30;

/** True when WebGL runs on a software rasterizer (SwiftShader, llvmpipe): headless browsers,
 * machines without a GPU. */
export function isSoftwareGL() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    if (!gl) return false;
    const ext = gl.getExtension('WEBGL_debug_renderer_info');
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const lose = gl.getExtension('WEBGL_lose_context');
    if (lose) lose.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(name);
  } catch { return false; }
}

export class MeshwavePlayer {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{token?: string, headers?: Record<string,string>, synthesis?: string,
   *   fetchMode?: string, onUpdate?: (p: MeshwavePlayer) => void}} [opts]
   */
  constructor(canvas, opts = {}) {
    this.canvas = canvas;
    this.opts = opts;
    this.software = opts.software ?? isSoftwareGL();
    // On a software rasterizer (headless, no GPU) every sample costs CPU time: no MSAA there.
    const antialias = opts.antialias ?? !this.software;
    // (no preserveDrawingBuffer: on a software rasterizer it costs a full-frame copy per frame)
    this.renderer = new WebGLRenderer({ canvas, antialias, preserveDrawingBuffer: !!opts.preserveDrawingBuffer });
    this.renderer.setPixelRatio(this.software ? 1 : Math.min(2, window.devicePixelRatio || 1));
    this.scene = new Scene();
    this.scene.background = new Color(0x1d2127);
    this.scene.add(new AmbientLight(0xffffff, 0.55));
    const sun = new DirectionalLight(0xffffff, 2.2);
    sun.position.set(1, 2, 1.5);
    this.scene.add(sun);
    const fill = new DirectionalLight(0x9fb4ff, 0.8);
    fill.position.set(-1.5, -0.5, -1);
    this.scene.add(fill);
    this.camera = new PerspectiveCamera(40, 1, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    if (opts.material) this.materialKind = opts.material;
    this.loader = new MeshwaveLoader()
      .setToken(opts.token || null)
      .setSynthesis(opts.synthesis || 'auto')
      .setFetchMode(opts.fetchMode || 'stream');
    if (opts.headers) this.loader.setRequestHeader(opts.headers);
    const material = opts.material === 'lambert' ? new MeshLambertMaterial({ color: 0xb8c4d6 })
      : new MeshStandardMaterial({ color: 0xb8c4d6, roughness: 0.6, metalness: 0.05 });
    this.loader.setMaterial(material).setFlatShading(!!opts.flat);
    material.flatShading = !!opts.flat;
    // On a software rasterizer the CPU path is the faster one (README): 'auto' starts there
    // (the GPU path is set up and timed once the stream is complete), and the first frame's
    // shader is the plain material's.
    if (this.software && this.loader.synthesis === 'auto') this.loader.setStartPath('cpu');
    else if (this.loader.synthesis !== 'cpu') patchMaterial(material, this.loader.maxCoefficients);
    {
      // compile the first frame's shader now, while the worker decodes the first level
      const warm = new BufferGeometry();
      warm.setAttribute('position', new BufferAttribute(new Float32Array(9), 3));
      warm.setAttribute('normal', new BufferAttribute(new Float32Array(9), 3));
      warm.setIndex(new BufferAttribute(new Uint32Array([0, 1, 2]), 1));
      const mesh = new Mesh(warm, material);
      this.scene.add(mesh);
      const done = () => { this.scene.remove(mesh); warm.dispose(); };
      if (this.renderer.compileAsync) this.renderer.compileAsync(this.scene, this.camera).then(done, done);
      else { this.renderer.compile(this.scene, this.camera); done(); }
    }
    this.animation = null;
    this.frames = 0; // frames drawn
    this.renderMs = 0; // last update + render, ms
    this.frameTimes = []; // recent intervals between drawn frames, ms
    this.pathTimes = {}; // mean update + render ms per synthesis path (auto probing)
    this._probe = null;
    this._last = 0;
    this._raf = 0;
    this._resize();
    window.addEventListener('resize', () => this._resize());
  }

  _resize() {
    const w = this.canvas.clientWidth || 640, h = this.canvas.clientHeight || 480;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  /** Loads `url` (or a StreamSource already started) and resolves with the animation when
   * its first frame has been drawn. */
  open(url) {
    return new Promise((resolve, reject) => {
      const anim = this.loader.loadProgressive(url);
      anim.stats.marks.playerOpen = performance.now();
      this.animation = anim;
      anim.addEventListener('error', (e) => reject(e.error));
      anim.addEventListener('firstframe', () => {
        this.scene.add(anim.mesh);
        this._frame(anim);
        anim.controller.play();
        this._start();
        this._draw(0);
        anim.stats.marks.firstDraw = performance.now();
        anim.stats.firstDrawMs = performance.now() - anim.stats.startedAt;
        anim.stats.firstDrawAt = performance.now(); // since the page's navigation start
        resolve(anim);
      });
      anim.ready.then(() => {
        if (this.loader.synthesis !== 'auto') return;
        if (this.loader.startPath === 'cpu') {
          if (anim.prepareGpu()) this._probe = { path: 'cpu', n: 0, ms: 0 };
        } else if (anim._uniforms) this._probe = { path: 'gpu', n: 0, ms: 0 };
      }, () => {});
    });
  }

  _frame(anim) {
    const sphere = anim.geometry.boundingSphere;
    const r = sphere.radius || 1;
    this.controls.target.copy(sphere.center);
    const d = (0.85 * r) / Math.sin((this.camera.fov * Math.PI) / 360); // (the box sphere is loose)
    this.camera.position.set(sphere.center.x + 0.35 * d, sphere.center.y + 0.25 * d, sphere.center.z + 0.9 * d);
    this.camera.near = d / 100; this.camera.far = d * 100;
    this.camera.updateProjectionMatrix();
    this.controls.update();
  }

  _draw(dt) {
    const anim = this.animation;
    const t0 = performance.now();
    anim.update(dt);
    this.renderer.render(this.scene, this.camera);
    if (this._probe) { // wait for the frame itself: the GL calls only queue work
      const gl = this.renderer.getContext();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, this._px || (this._px = new Uint8Array(4)));
    }
    this.renderMs = performance.now() - t0;
    this.frames++;
    const p = this._probe;
    if (p) {
      if (p.n >= 3) p.ms += this.renderMs; // skip the frames that compile the shader
      if (++p.n === PROBE_FRAMES + 3) {
        this.pathTimes[p.path] = p.ms / PROBE_FRAMES;
        const other = p.path === 'gpu' ? 'cpu' : 'gpu';
        if (!(other in this.pathTimes)) { anim.setPath(other); this._probe = { path: other, n: 0, ms: 0 }; }
        else {
          this._probe = null;
          anim.setPath(this.pathTimes.gpu <= this.pathTimes.cpu ? 'gpu' : 'cpu');
        }
      }
    }
    if (this.opts.onUpdate) this.opts.onUpdate(this);
  }

  _start() {
    const loop = (now) => {
      this._raf = requestAnimationFrame(loop);
      const dt = this._last ? (now - this._last) / 1000 : 0;
      if (this._last) {
        this.frameTimes.push(now - this._last);
        if (this.frameTimes.length > 120) this.frameTimes.shift();
      }
      this._last = now;
      this.controls.update();
      this._draw(Math.min(dt, 0.25));
    };
    this._raf = requestAnimationFrame(loop);
  }

  /** Mean interval between drawn frames over the last ~2 s, ms. */
  meanFrameInterval() {
    const t = this.frameTimes;
    return t.length ? t.reduce((a, b) => a + b, 0) / t.length : 0;
  }

  stop() { cancelAnimationFrame(this._raf); }
}
