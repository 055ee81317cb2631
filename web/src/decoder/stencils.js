/**
 * Prediction stencils of docs/format.md §6.4, rebuilt from the connectivity alone.
 * @module
 */

/**
 * @typedef {object} Stencils
 * @property {number} vertices rows V
 * @property {Int32Array} order `(V,)` vertex of each row (processing order)
 * @property {Int32Array} layerStart `(L + 1,)` first row of each layer
 * @property {Int32Array} termPtr `(V + 1,)` CSR pointers of each row's terms
 * @property {Int32Array} termRow rows of the terms
 * @property {Int8Array} termWeight +1 / -1
 * @property {Int32Array} divisor `(V,)` number of predictions averaged (0: predicted as 0)
 * @property {Int32Array} meanPtr `(V + 1,)` CSR pointers of the mean terms (BLEND, MEAN)
 * @property {Int32Array} meanRow rows of the mean terms (weight +1)
 */

import { WASM_BASE64 } from './wasm/stencils.wasm.js';

const NO_PREDICTION_LAYERS = 32;
const MAX_PARTNERS = 8;

/**
 * Stencils without prediction: order 0..V-1, layers of ceil(V / 32) rows.
 * @param {number} n
 * @returns {Stencils}
 */
export function noPrediction(n) {
  const block = Math.max(1, Math.ceil(n / NO_PREDICTION_LAYERS));
  const starts = [];
  for (let i = 0; i < n; i += block) starts.push(i);
  starts.push(n);
  const order = new Int32Array(n);
  for (let i = 0; i < n; i++) order[i] = i;
  return {
    vertices: n,
    order,
    layerStart: Int32Array.from(starts),
    termPtr: new Int32Array(n + 1),
    termRow: new Int32Array(0),
    termWeight: new Int8Array(0),
    divisor: new Int32Array(n),
    meanPtr: new Int32Array(n + 1),
    meanRow: new Int32Array(0),
  };
}

/**
 * Chain stencils of a coefficient section (§6.6): one row per layer, row k's only term row
 * k - 1 (for the contexts), no prediction.
 * @param {number} rows
 * @returns {Stencils}
 */
export function chainStencils(rows) {
  const order = new Int32Array(rows);
  const layerStart = new Int32Array(rows + 1);
  const termPtr = new Int32Array(rows + 1);
  const termRow = new Int32Array(Math.max(rows - 1, 0));
  for (let i = 0; i < rows; i++) {
    order[i] = i;
    layerStart[i + 1] = i + 1;
    termPtr[i + 1] = i;
    if (i > 0) termRow[i - 1] = i - 1;
  }
  return {
    vertices: rows,
    order,
    layerStart,
    termPtr,
    termRow,
    termWeight: new Int8Array(termRow.length).fill(1),
    divisor: new Int32Array(rows),
    meanPtr: new Int32Array(rows + 1),
    meanRow: new Int32Array(0),
  };
}

/**
 * Sort `a[s, e)` ascending in place.
 * @param {Int32Array} a
 * @param {number} s
 * @param {number} e
 */
function sortRun(a, s, e) {
  if (e - s > 32) {
    a.subarray(s, e).sort();
    return;
  }
  for (let i = s + 1; i < e; i++) {
    const x = a[i];
    let j = i;
    while (j > s && a[j - 1] > x) {
      a[j] = a[j - 1];
      j--;
    }
    a[j] = x;
  }
}

/**
 * BFS from the queue's first `tail` entries (already at distance 0 in `dist`).
 * @param {Int32Array} ptr
 * @param {Int32Array} nbr
 * @param {Int32Array} dist -1 = unvisited
 * @param {Int32Array} queue
 * @param {number} head
 * @param {number} tail
 * @returns {number} new tail
 */
function bfs(ptr, nbr, dist, queue, head, tail) {
  while (head < tail) {
    const v = queue[head++];
    const d = dist[v] + 1;
    for (let j = ptr[v]; j < ptr[v + 1]; j++) {
      const u = nbr[j];
      if (dist[u] < 0) {
        dist[u] = d;
        queue[tail++] = u;
      }
    }
  }
  return tail;
}

/**
 * The stencils of a mesh (§6.4 with spatial mode PARALLELOGRAM).
 * @param {Uint32Array} sizes face sizes
 * @param {Uint32Array} indices corners
 * @param {number} n vertices
 * @returns {Stencils}
 */
export function buildStencils(sizes, indices, n) {
  if (stencilsWasm) {
    const w = buildWasm(sizes, indices, n);
    if (w) return w;
  }
  return buildStencilsJs(sizes, indices, n);
}

/**
 * buildStencils with the JS loops (the fallback of stencils.wasm, and its reference).
 * @param {Uint32Array} sizes face sizes
 * @param {Uint32Array} indices corners
 * @param {number} n vertices
 * @returns {Stencils}
 */
export function buildStencilsJs(sizes, indices, n) {
  // 1. fan triangles
  let ntri = 0;
  for (let f = 0; f < sizes.length; f++) ntri += sizes[f] - 2;
  if (sizes.length === 0 || n === 0) return noPrediction(n);
  const tri = new Int32Array(3 * ntri);
  let t = 0;
  let c = 0;
  for (let f = 0; f < sizes.length; f++) {
    const m = sizes[f];
    for (let i = 0; i < m - 2; i++) {
      tri[t++] = indices[c];
      tri[t++] = indices[c + i + 1];
      tri[t++] = indices[c + i + 2];
    }
    c += m;
  }
  // 2. adjacency: sorted, unique neighbour lists
  const deg = new Int32Array(n + 1);
  for (let i = 0; i < ntri; i++) {
    for (let k = 0; k < 3; k++) {
      const a = tri[3 * i + k];
      const b = tri[3 * i + (k + 1) % 3];
      if (a !== b) {
        deg[a + 1]++;
        deg[b + 1]++;
      }
    }
  }
  for (let v = 0; v < n; v++) deg[v + 1] += deg[v];
  if (deg[n] === 0) return noPrediction(n);
  const raw = new Int32Array(deg[n]);
  const fill = deg.slice(0, n);
  for (let i = 0; i < ntri; i++) {
    for (let k = 0; k < 3; k++) {
      const a = tri[3 * i + k];
      const b = tri[3 * i + (k + 1) % 3];
      if (a !== b) {
        raw[fill[a]++] = b;
        raw[fill[b]++] = a;
      }
    }
  }
  const ptr = new Int32Array(n + 1);
  let m = 0;
  for (let v = 0; v < n; v++) {
    const s = deg[v];
    const e = deg[v + 1];
    sortRun(raw, s, e);
    for (let i = s; i < e; i++) if (i === s || raw[i] !== raw[i - 1]) raw[m++] = raw[i];
    ptr[v + 1] = m;
  }
  const nbr = raw.subarray(0, m);
  // 3. seeds: one central vertex per component (double sweep)
  const comp = new Int32Array(n);
  const dist = new Int32Array(n).fill(-1);
  const queue = new Int32Array(n);
  let ncomp = 0;
  let tail = 0;
  for (let f = 0; f < n; f++) {
    if (dist[f] >= 0) continue;
    const head = tail;
    dist[f] = 0;
    queue[tail++] = f;
    tail = bfs(ptr, nbr, dist, queue, head, tail);
    for (let i = head; i < tail; i++) comp[queue[i]] = ncomp;
    ncomp++;
  }
  /**
   * @param {Int32Array} d
   * @returns {Int32Array}
   */
  const farthest = (d) => {
    const far = new Int32Array(ncomp).fill(-1);
    const best = new Int32Array(ncomp).fill(-1);
    for (let v = 0; v < n; v++) {
      if (d[v] > best[comp[v]]) {
        best[comp[v]] = d[v];
        far[comp[v]] = v;
      }
    }
    return far;
  };
  /**
   * @param {Int32Array} sources
   * @returns {Int32Array}
   */
  const distances = (sources) => {
    const d = new Int32Array(n).fill(-1);
    for (let i = 0; i < sources.length; i++) {
      d[sources[i]] = 0;
      queue[i] = sources[i];
    }
    bfs(ptr, nbr, d, queue, 0, sources.length);
    return d;
  };
  const distA = distances(farthest(dist));
  const distB = distances(farthest(distA));
  const seeds = new Int32Array(ncomp).fill(-1);
  const bestEcc = new Int32Array(ncomp);
  for (let v = 0; v < n; v++) {
    const k = comp[v];
    const ecc = Math.max(distA[v], distB[v]);
    if (seeds[k] < 0 || ecc < bestEcc[k]) {
      bestEcc[k] = ecc;
      seeds[k] = v;
    }
  }
  seeds.sort();
  // 4. visiting order
  const vd = new Int32Array(n).fill(-1);
  for (let i = 0; i < ncomp; i++) {
    vd[seeds[i]] = 0;
    queue[i] = seeds[i];
  }
  bfs(ptr, nbr, vd, queue, 0, ncomp);
  const visit = queue; // visit[i] = vertex at place i
  const pos = new Int32Array(n);
  for (let i = 0; i < n; i++) pos[visit[i]] = i;
  // 5. parallelograms. Edge id of {a, b}: index of max(a, b) in the row of min(a, b).
  /**
   * @param {number} a
   * @param {number} b
   * @returns {number}
   */
  const edgeId = (a, b) => {
    const lo = a < b ? a : b;
    const hi = a < b ? b : a;
    let l = ptr[lo];
    let h = ptr[lo + 1] - 1;
    while (l < h) {
      const mid = (l + h) >> 1;
      if (nbr[mid] < hi) l = mid + 1;
      else h = mid;
    }
    return l;
  };
  const good = new Int32Array(ntri);
  let ng = 0;
  for (let i = 0; i < ntri; i++) {
    const x = tri[3 * i];
    const y = tri[3 * i + 1];
    const z = tri[3 * i + 2];
    if (x !== y && y !== z && x !== z) good[ng++] = i;
  }
  // tedge[3 g + k]: edge (tri[k], tri[k + 1]) of good triangle g
  const tedge = new Int32Array(3 * ng);
  for (let g = 0; g < ng; g++) {
    const i = good[g];
    for (let k = 0; k < 3; k++) tedge[3 * g + k] = edgeId(tri[3 * i + k], tri[3 * i + (k + 1) % 3]);
  }
  const eptr = new Int32Array(m + 1);
  for (let r = 0; r < 3; r++) {
    for (let g = 0; g < ng; g++) {
      const e = tedge[3 * g + (r + 1) % 3];
      if (eptr[e + 1] < MAX_PARTNERS) eptr[e + 1]++;
    }
  }
  for (let e = 0; e < m; e++) eptr[e + 1] += eptr[e];
  const partner = new Int32Array(eptr[m]);
  const efill = eptr.slice(0, m);
  for (let r = 0; r < 3; r++) {
    for (let g = 0; g < ng; g++) {
      const e = tedge[3 * g + (r + 1) % 3];
      if (efill[e] < eptr[e + 1]) partner[efill[e]++] = tri[3 * good[g] + r];
    }
  }
  // tuples (c, a, b) at the last-visited corner v of each good triangle
  const room = new Int32Array(n + 1);
  const last = new Int8Array(ng);
  for (let g = 0; g < ng; g++) {
    const i = good[g];
    let r = 0;
    if (pos[tri[3 * i + 1]] > pos[tri[3 * i + r]]) r = 1;
    if (pos[tri[3 * i + 2]] > pos[tri[3 * i + r]]) r = 2;
    last[g] = r;
    const e = tedge[3 * g + (r + 1) % 3];
    room[tri[3 * i + r] + 1] += eptr[e + 1] - eptr[e];
  }
  for (let v = 0; v < n; v++) room[v + 1] += room[v];
  const cab = new Int32Array(3 * room[n]);
  const tfill = room.slice(0, n);
  for (let g = 0; g < ng; g++) {
    const i = good[g];
    const r = last[g];
    const v = tri[3 * i + r];
    const a = tri[3 * i + (r + 1) % 3];
    const b = tri[3 * i + (r + 2) % 3];
    const e = tedge[3 * g + (r + 1) % 3];
    for (let j = eptr[e]; j < eptr[e + 1]; j++) {
      const cc = partner[j];
      if (cc !== v && pos[cc] < pos[v]) {
        const q = 3 * tfill[v]++;
        cab[q] = cc;
        cab[q + 1] = a;
        cab[q + 2] = b;
      }
    }
  }
  // distinct tuples per vertex: sort lexicographically (small runs), compact
  const tptr = new Int32Array(n + 1);
  let out = 0;
  for (let v = 0; v < n; v++) {
    const s = room[v];
    const e = tfill[v];
    if (e - s > 32) sortTriples(cab, s, e);
    else for (let i = s + 1; i < e; i++) {
      // insertion sort of triples
      let j = i;
      while (j > s && tripleLess(cab, j, j - 1)) {
        for (let k = 0; k < 3; k++) {
          const tmp = cab[3 * j + k];
          cab[3 * j + k] = cab[3 * (j - 1) + k];
          cab[3 * (j - 1) + k] = tmp;
        }
        j--;
      }
    }
    for (let i = s; i < e; i++) {
      if (i === s || tripleLess(cab, out - 1, i)) {
        cab[3 * out] = cab[3 * i];
        cab[3 * out + 1] = cab[3 * i + 1];
        cab[3 * out + 2] = cab[3 * i + 2];
        out++;
      }
    }
    tptr[v + 1] = out;
  }
  // 7. depths, in visiting order; earlier neighbours
  const depth = new Int32Array(n);
  const earlierPtr = new Int32Array(n + 1); // by place in the visiting order
  const earlier = new Int32Array(m / 2 + 1);
  let q = 0;
  let top = 0;
  for (let i = 0; i < n; i++) {
    const v = visit[i];
    let d = -1;
    for (let j = ptr[v]; j < ptr[v + 1]; j++) {
      const u = nbr[j];
      if (pos[u] < i) {
        earlier[q++] = u;
        if (depth[u] > d) d = depth[u];
      }
    }
    earlierPtr[i + 1] = q;
    for (let j = tptr[v]; j < tptr[v + 1]; j++) if (depth[cab[3 * j]] > d) d = depth[cab[3 * j]];
    depth[v] = d + 1;
    if (d + 1 > top) top = d + 1;
  }
  const layerStart = new Int32Array(top + 2);
  for (let v = 0; v < n; v++) layerStart[depth[v] + 1]++;
  for (let d = 0; d <= top; d++) layerStart[d + 1] += layerStart[d];
  const lfill = layerStart.slice(0, top + 1);
  const order = new Int32Array(n);
  const rank = new Int32Array(n);
  for (let i = 0; i < n; i++) {
    const v = visit[i];
    const r = lfill[depth[v]]++;
    order[r] = v;
    rank[v] = r;
  }
  // 5, 6, 8: rows in processing order
  const termPtr = new Int32Array(n + 1);
  const meanPtr = new Int32Array(n + 1);
  const divisor = new Int32Array(n);
  for (let i = 0; i < n; i++) {
    const v = order[i];
    const ne = earlierPtr[pos[v] + 1] - earlierPtr[pos[v]];
    const nt = tptr[v + 1] - tptr[v];
    divisor[i] = nt ? nt : ne;
    termPtr[i + 1] = termPtr[i] + (nt ? 3 * nt : ne);
    meanPtr[i + 1] = meanPtr[i] + ne;
  }
  const termRow = new Int32Array(termPtr[n]);
  const termWeight = new Int8Array(termPtr[n]);
  const meanRow = new Int32Array(meanPtr[n]);
  for (let i = 0; i < n; i++) {
    const v = order[i];
    let k = meanPtr[i];
    for (let j = earlierPtr[pos[v]]; j < earlierPtr[pos[v] + 1]; j++) meanRow[k++] = rank[earlier[j]];
    k = termPtr[i];
    if (tptr[v + 1] > tptr[v]) {
      for (let j = tptr[v]; j < tptr[v + 1]; j++) {
        termRow[k] = rank[cab[3 * j + 1]];
        termWeight[k++] = 1;
        termRow[k] = rank[cab[3 * j + 2]];
        termWeight[k++] = 1;
        termRow[k] = rank[cab[3 * j]];
        termWeight[k++] = -1;
      }
    } else {
      for (let j = meanPtr[i]; j < meanPtr[i + 1]; j++) {
        termRow[k] = meanRow[j];
        termWeight[k++] = 1;
      }
    }
  }
  return { vertices: n, order, layerStart, termPtr, termRow, termWeight, divisor, meanPtr, meanRow };
}

/**
 * Triple i before triple j (lexicographic).
 * @param {Int32Array} x
 * @param {number} i
 * @param {number} j
 * @returns {boolean}
 */
function tripleLess(x, i, j) {
  for (let k = 0; k < 3; k++) {
    if (x[3 * i + k] !== x[3 * j + k]) return x[3 * i + k] < x[3 * j + k];
  }
  return false;
}

/**
 * Sort the triples `x[3 s .. 3 e)` lexicographically (long runs).
 * @param {Int32Array} x
 * @param {number} s
 * @param {number} e
 */
function sortTriples(x, s, e) {
  const idx = Array.from({ length: e - s }, (_, i) => s + i);
  idx.sort((i, j) => x[3 * i] - x[3 * j] || x[3 * i + 1] - x[3 * j + 1] || x[3 * i + 2] - x[3 * j + 2]);
  const copy = x.slice(3 * s, 3 * e);
  for (let k = 0; k < idx.length; k++) {
    const i = idx[k] - s;
    x[3 * (s + k)] = copy[3 * i];
    x[3 * (s + k) + 1] = copy[3 * i + 1];
    x[3 * (s + k) + 2] = copy[3 * i + 2];
  }
}

// ---- the same in WebAssembly (wasm/stencils.ts) ----

let stencilsWasm = true;
/** @type {any} undefined: not tried; null: unavailable */
let SW;

/**
 * Build the stencils in WebAssembly (true, default, where it instantiates) or in JS (false).
 * @param {boolean} on
 */
export function useWasmStencils(on) {
  stencilsWasm = !!on;
}

/** @returns {boolean} whether buildStencils runs in WebAssembly */
export function wasmStencilsActive() {
  return stencilsWasm && !!loadStencilsWasm();
}

function loadStencilsWasm() {
  if (SW !== undefined) return SW;
  SW = null;
  try {
    if (typeof WebAssembly !== 'object' || typeof atob !== 'function') return null;
    const bin = atob(WASM_BASE64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    SW = new WebAssembly.Instance(new WebAssembly.Module(bytes), {}).exports;
  } catch {
    SW = null;
  }
  return SW;
}

/**
 * @param {Uint32Array} sizes
 * @param {Uint32Array} indices
 * @param {number} n
 * @returns {Stencils|null} null: not available, out of memory or input the JS loops handle
 */
function buildWasm(sizes, indices, n) {
  const e = loadStencilsWasm();
  if (!e) return null;
  e.reset(16);
  const ps = e.alloc(4 * sizes.length);
  const pi = e.alloc(4 * indices.length);
  if (!ps || !pi) return null;
  new Uint32Array(e.memory.buffer, ps, sizes.length).set(sizes);
  new Uint32Array(e.memory.buffer, pi, indices.length).set(indices);
  const status = e.build(ps, sizes.length, pi, indices.length, n);
  if (status === 1) return noPrediction(n);
  if (status !== 0) return null;
  const buf = e.memory.buffer;
  const tab = new Int32Array(buf, e.resultTable(), 16);
  const i32 = (/** @type {number} */ k) => new Int32Array(buf, tab[2 * k], tab[2 * k + 1]).slice();
  return {
    vertices: n,
    order: i32(0),
    layerStart: i32(1),
    termPtr: i32(2),
    termRow: i32(3),
    termWeight: new Int8Array(buf, tab[8], tab[9]).slice(),
    divisor: i32(5),
    meanPtr: i32(6),
    meanRow: i32(7),
  };
}
