// AssemblyScript source of stencils.wasm: the prediction stencils of docs/format.md §6.4
// (spatial mode PARALLELOGRAM), step for step as buildStencils in ../stencils.js (the JS
// fallback and the reference; test/wasm.test.js compares both). Built by build.mjs.
//
// No runtime: a bump allocator over the memory (reset() before each build). The caller writes
// the face sizes and corners (alloc'd here), calls build(), then reads the result table.

let heapTop: usize = 0;
let heapBase: usize = 0;

/** Start a new build: everything allocated before is dropped. */
export function reset(base: usize): void {
  heapBase = (base + 15) & ~15;
  heapTop = heapBase;
}

/** Allocate `bytes` (16-aligned, zeroed); 0 if the memory cannot grow that far. */
export function alloc(bytes: usize): usize {
  const p = heapTop;
  const end = (p + bytes + 15) & ~15;
  const have = <usize>memory.size() << 16;
  if (end > have) {
    const pages = <i32>((end - have + 65535) >> 16);
    if (memory.grow(pages) < 0) return 0;
  }
  memory.fill(p, 0, end - p);
  heapTop = end;
  return p;
}

// result table: 8 arrays (pointer, length) in this order, then the layer count
// order, layerStart, termPtr, termRow, termWeight (i8), divisor, meanPtr, meanRow
let result: usize = 0;

/** The result table of the last build (pointer). */
export function resultTable(): usize {
  return result;
}

@inline function ld(a: usize, i: i32): i32 {
  return load<i32>(a + (<usize>i << 2));
}
@inline function st(a: usize, i: i32, v: i32): void {
  store<i32>(a + (<usize>i << 2), v);
}

function sortRun(a: usize, s: i32, e: i32): void {
  if (e - s > 32) {
    heapSort(a, s, e);
    return;
  }
  for (let i = s + 1; i < e; i++) {
    const x = ld(a, i);
    let j = i;
    while (j > s && ld(a, j - 1) > x) {
      st(a, j, ld(a, j - 1));
      j--;
    }
    st(a, j, x);
  }
}

function heapSort(a: usize, s: i32, e: i32): void {
  const n = e - s;
  const b = a + (<usize>s << 2);
  for (let i = (n >> 1) - 1; i >= 0; i--) siftDown(b, i, n);
  for (let k = n - 1; k > 0; k--) {
    const t = ld(b, 0);
    st(b, 0, ld(b, k));
    st(b, k, t);
    siftDown(b, 0, k);
  }
}

function siftDown(b: usize, i: i32, n: i32): void {
  for (;;) {
    let c = 2 * i + 1;
    if (c >= n) return;
    if (c + 1 < n && ld(b, c + 1) > ld(b, c)) c++;
    if (ld(b, i) >= ld(b, c)) return;
    const t = ld(b, i);
    st(b, i, ld(b, c));
    st(b, c, t);
    i = c;
  }
}

@inline function tripleLess(x: usize, i: i32, j: i32): bool {
  for (let k = 0; k < 3; k++) {
    const a = ld(x, 3 * i + k);
    const b = ld(x, 3 * j + k);
    if (a != b) return a < b;
  }
  return false;
}

function swapTriple(x: usize, i: i32, j: i32): void {
  for (let k = 0; k < 3; k++) {
    const t = ld(x, 3 * i + k);
    st(x, 3 * i + k, ld(x, 3 * j + k));
    st(x, 3 * j + k, t);
  }
}

function sortTriples(x: usize, s: i32, e: i32): void {
  if (e - s <= 32) {
    for (let i = s + 1; i < e; i++) {
      let j = i;
      while (j > s && tripleLess(x, j, j - 1)) {
        swapTriple(x, j, j - 1);
        j--;
      }
    }
    return;
  }
  const n = e - s;
  for (let i = (n >> 1) - 1; i >= 0; i--) siftTriples(x, s, i, n);
  for (let k = n - 1; k > 0; k--) {
    swapTriple(x, s, s + k);
    siftTriples(x, s, 0, k);
  }
}

function siftTriples(x: usize, s: i32, i: i32, n: i32): void {
  for (;;) {
    let c = 2 * i + 1;
    if (c >= n) return;
    if (c + 1 < n && tripleLess(x, s + c, s + c + 1)) c++;
    if (!tripleLess(x, s + i, s + c)) return;
    swapTriple(x, s + i, s + c);
    i = c;
  }
}

function bfs(ptr: usize, nbr: usize, dist: usize, queue: usize, head: i32, tail: i32): i32 {
  while (head < tail) {
    const v = ld(queue, head++);
    const d = ld(dist, v) + 1;
    const e = ld(ptr, v + 1);
    for (let j = ld(ptr, v); j < e; j++) {
      const u = ld(nbr, j);
      if (ld(dist, u) < 0) {
        st(dist, u, d);
        st(queue, tail++, u);
      }
    }
  }
  return tail;
}

function filled(n: i32, v: i32): usize {
  const p = alloc(<usize>n << 2);
  if (p && v != 0) for (let i = 0; i < n; i++) st(p, i, v);
  return p;
}

/**
 * Build the stencils of a mesh: `sizes` u32[nf], `indices` u32[nc] (corners, each < n).
 * Returns 0: built (resultTable()), 1: no prediction (no faces, vertices or edges),
 * 2: out of memory or inconsistent input (the caller builds them in JS).
 */
export function build(sizes: usize, nf: i32, indices: usize, nc: i32, n: i32): i32 {
  if (nf == 0 || n == 0) return 1;
  // 1. fan triangles (input checked: sizes >= 3 summing to nc, corners < n)
  let ntri: i32 = 0;
  let tot: i64 = 0;
  for (let f = 0; f < nf; f++) {
    const m = ld(sizes, f);
    if (m < 3) return 2;
    tot += m;
    ntri += m - 2;
  }
  if (tot != <i64>nc) return 2;
  for (let c = 0; c < nc; c++) if (<u32>ld(indices, c) >= <u32>n) return 2;
  const tri = alloc(<usize>ntri * 12);
  if (!tri) return 2;
  let t = 0;
  let c = 0;
  for (let f = 0; f < nf; f++) {
    const m = ld(sizes, f);
    for (let i = 0; i < m - 2; i++) {
      st(tri, t++, ld(indices, c));
      st(tri, t++, ld(indices, c + i + 1));
      st(tri, t++, ld(indices, c + i + 2));
    }
    c += m;
  }
  // 2. adjacency: sorted, unique neighbour lists
  const deg = alloc(<usize>(n + 1) << 2);
  if (!deg) return 2;
  for (let i = 0; i < ntri; i++) {
    for (let k = 0; k < 3; k++) {
      const a = ld(tri, 3 * i + k);
      const b = ld(tri, 3 * i + (k + 1) % 3);
      if (a != b) {
        st(deg, a + 1, ld(deg, a + 1) + 1);
        st(deg, b + 1, ld(deg, b + 1) + 1);
      }
    }
  }
  for (let v = 0; v < n; v++) st(deg, v + 1, ld(deg, v + 1) + ld(deg, v));
  const degn = ld(deg, n);
  if (degn == 0) return 1;
  const raw = alloc(<usize>degn << 2);
  const fill = alloc(<usize>n << 2);
  if (!raw || !fill) return 2;
  memory.copy(fill, deg, <usize>n << 2);
  for (let i = 0; i < ntri; i++) {
    for (let k = 0; k < 3; k++) {
      const a = ld(tri, 3 * i + k);
      const b = ld(tri, 3 * i + (k + 1) % 3);
      if (a != b) {
        const fa = ld(fill, a);
        st(raw, fa, b);
        st(fill, a, fa + 1);
        const fb = ld(fill, b);
        st(raw, fb, a);
        st(fill, b, fb + 1);
      }
    }
  }
  const ptr = alloc(<usize>(n + 1) << 2);
  if (!ptr) return 2;
  let m = 0;
  for (let v = 0; v < n; v++) {
    const s = ld(deg, v);
    const e = ld(deg, v + 1);
    sortRun(raw, s, e);
    for (let i = s; i < e; i++) if (i == s || ld(raw, i) != ld(raw, i - 1)) st(raw, m++, ld(raw, i));
    st(ptr, v + 1, m);
  }
  const nbr = raw;
  // 3. seeds: one central vertex per component (double sweep)
  const comp = alloc(<usize>n << 2);
  const dist = filled(n, -1);
  const queue = alloc(<usize>n << 2);
  if (!comp || !dist || !queue) return 2;
  let ncomp = 0;
  let tail = 0;
  for (let f = 0; f < n; f++) {
    if (ld(dist, f) >= 0) continue;
    const head = tail;
    st(dist, f, 0);
    st(queue, tail++, f);
    tail = bfs(ptr, nbr, dist, queue, head, tail);
    for (let i = head; i < tail; i++) st(comp, ld(queue, i), ncomp);
    ncomp++;
  }
  const far = filled(ncomp, -1);
  const best = filled(ncomp, -1);
  const distA = filled(n, -1);
  const distB = filled(n, -1);
  if (!far || !best || !distA || !distB) return 2;
  farthest(dist, comp, n, ncomp, far, best);
  distances(far, ncomp, distA, ptr, nbr, queue);
  farthest(distA, comp, n, ncomp, far, best);
  distances(far, ncomp, distB, ptr, nbr, queue);
  const seeds = filled(ncomp, -1);
  const bestEcc = alloc(<usize>ncomp << 2);
  if (!seeds || !bestEcc) return 2;
  for (let v = 0; v < n; v++) {
    const k = ld(comp, v);
    const a = ld(distA, v);
    const b = ld(distB, v);
    const ecc = a > b ? a : b;
    if (ld(seeds, k) < 0 || ecc < ld(bestEcc, k)) {
      st(bestEcc, k, ecc);
      st(seeds, k, v);
    }
  }
  sortRun(seeds, 0, ncomp);
  // 4. visiting order
  const vd = filled(n, -1);
  if (!vd) return 2;
  for (let i = 0; i < ncomp; i++) {
    st(vd, ld(seeds, i), 0);
    st(queue, i, ld(seeds, i));
  }
  bfs(ptr, nbr, vd, queue, 0, ncomp);
  const visit = queue;
  const pos = alloc(<usize>n << 2);
  if (!pos) return 2;
  for (let i = 0; i < n; i++) st(pos, ld(visit, i), i);
  // 5. parallelograms
  const good = alloc(<usize>ntri << 2);
  if (!good) return 2;
  let ng = 0;
  for (let i = 0; i < ntri; i++) {
    const x = ld(tri, 3 * i);
    const y = ld(tri, 3 * i + 1);
    const z = ld(tri, 3 * i + 2);
    if (x != y && y != z && x != z) st(good, ng++, i);
  }
  const tedge = alloc(<usize>ng * 12);
  if (!tedge) return 2;
  for (let g = 0; g < ng; g++) {
    const i = ld(good, g);
    for (let k = 0; k < 3; k++) {
      st(tedge, 3 * g + k, edgeId(ptr, nbr, ld(tri, 3 * i + k), ld(tri, 3 * i + (k + 1) % 3)));
    }
  }
  const eptr = alloc(<usize>(m + 1) << 2);
  if (!eptr) return 2;
  for (let r = 0; r < 3; r++) {
    for (let g = 0; g < ng; g++) {
      const e = ld(tedge, 3 * g + (r + 1) % 3);
      if (ld(eptr, e + 1) < 8) st(eptr, e + 1, ld(eptr, e + 1) + 1);
    }
  }
  for (let e = 0; e < m; e++) st(eptr, e + 1, ld(eptr, e + 1) + ld(eptr, e));
  const partner = alloc(<usize>ld(eptr, m) << 2);
  const efill = alloc(<usize>m << 2);
  if (!partner || !efill) return 2;
  memory.copy(efill, eptr, <usize>m << 2);
  for (let r = 0; r < 3; r++) {
    for (let g = 0; g < ng; g++) {
      const e = ld(tedge, 3 * g + (r + 1) % 3);
      const at = ld(efill, e);
      if (at < ld(eptr, e + 1)) {
        st(partner, at, ld(tri, 3 * ld(good, g) + r));
        st(efill, e, at + 1);
      }
    }
  }
  const room = alloc(<usize>(n + 1) << 2);
  const last = alloc(<usize>ng);
  if (!room || !last) return 2;
  for (let g = 0; g < ng; g++) {
    const i = ld(good, g);
    let r = 0;
    if (ld(pos, ld(tri, 3 * i + 1)) > ld(pos, ld(tri, 3 * i + r))) r = 1;
    if (ld(pos, ld(tri, 3 * i + 2)) > ld(pos, ld(tri, 3 * i + r))) r = 2;
    store<u8>(last + <usize>g, <u8>r);
    const e = ld(tedge, 3 * g + (r + 1) % 3);
    const v1 = ld(tri, 3 * i + r) + 1;
    st(room, v1, ld(room, v1) + ld(eptr, e + 1) - ld(eptr, e));
  }
  for (let v = 0; v < n; v++) st(room, v + 1, ld(room, v + 1) + ld(room, v));
  const cab = alloc(<usize>ld(room, n) * 12);
  const tfill = alloc(<usize>n << 2);
  if (!cab || !tfill) return 2;
  memory.copy(tfill, room, <usize>n << 2);
  for (let g = 0; g < ng; g++) {
    const i = ld(good, g);
    const r = <i32>load<u8>(last + <usize>g);
    const v = ld(tri, 3 * i + r);
    const a = ld(tri, 3 * i + (r + 1) % 3);
    const b = ld(tri, 3 * i + (r + 2) % 3);
    const e = ld(tedge, 3 * g + (r + 1) % 3);
    const pv = ld(pos, v);
    for (let j = ld(eptr, e); j < ld(eptr, e + 1); j++) {
      const cc = ld(partner, j);
      if (cc != v && ld(pos, cc) < pv) {
        const tv = ld(tfill, v);
        st(tfill, v, tv + 1);
        st(cab, 3 * tv, cc);
        st(cab, 3 * tv + 1, a);
        st(cab, 3 * tv + 2, b);
      }
    }
  }
  // distinct tuples per vertex
  const tptr = alloc(<usize>(n + 1) << 2);
  if (!tptr) return 2;
  let out = 0;
  for (let v = 0; v < n; v++) {
    const s = ld(room, v);
    const e = ld(tfill, v);
    sortTriples(cab, s, e);
    for (let i = s; i < e; i++) {
      if (i == s || tripleLess(cab, out - 1, i)) {
        st(cab, 3 * out, ld(cab, 3 * i));
        st(cab, 3 * out + 1, ld(cab, 3 * i + 1));
        st(cab, 3 * out + 2, ld(cab, 3 * i + 2));
        out++;
      }
    }
    st(tptr, v + 1, out);
  }
  // 7. depths in visiting order; earlier neighbours
  const depth = alloc(<usize>n << 2);
  const earlierPtr = alloc(<usize>(n + 1) << 2);
  const earlier = alloc(<usize>((m >> 1) + 1) << 2);
  if (!depth || !earlierPtr || !earlier) return 2;
  let q = 0;
  let top = 0;
  for (let i = 0; i < n; i++) {
    const v = ld(visit, i);
    let d = -1;
    for (let j = ld(ptr, v); j < ld(ptr, v + 1); j++) {
      const u = ld(nbr, j);
      if (ld(pos, u) < i) {
        st(earlier, q++, u);
        if (ld(depth, u) > d) d = ld(depth, u);
      }
    }
    st(earlierPtr, i + 1, q);
    for (let j = ld(tptr, v); j < ld(tptr, v + 1); j++) {
      const dc = ld(depth, ld(cab, 3 * j));
      if (dc > d) d = dc;
    }
    st(depth, v, d + 1);
    if (d + 1 > top) top = d + 1;
  }
  const layerStart = alloc(<usize>(top + 2) << 2);
  const lfill = alloc(<usize>(top + 1) << 2);
  const order = alloc(<usize>n << 2);
  const rank = alloc(<usize>n << 2);
  if (!layerStart || !lfill || !order || !rank) return 2;
  for (let v = 0; v < n; v++) {
    const k = ld(depth, v) + 1;
    st(layerStart, k, ld(layerStart, k) + 1);
  }
  for (let d = 0; d <= top; d++) st(layerStart, d + 1, ld(layerStart, d + 1) + ld(layerStart, d));
  memory.copy(lfill, layerStart, <usize>(top + 1) << 2);
  for (let i = 0; i < n; i++) {
    const v = ld(visit, i);
    const dv = ld(depth, v);
    const r = ld(lfill, dv);
    st(lfill, dv, r + 1);
    st(order, r, v);
    st(rank, v, r);
  }
  // rows in processing order
  const termPtr = alloc(<usize>(n + 1) << 2);
  const meanPtr = alloc(<usize>(n + 1) << 2);
  const divisor = alloc(<usize>n << 2);
  if (!termPtr || !meanPtr || !divisor) return 2;
  for (let i = 0; i < n; i++) {
    const v = ld(order, i);
    const pv = ld(pos, v);
    const ne = ld(earlierPtr, pv + 1) - ld(earlierPtr, pv);
    const nt = ld(tptr, v + 1) - ld(tptr, v);
    st(divisor, i, nt ? nt : ne);
    st(termPtr, i + 1, ld(termPtr, i) + (nt ? 3 * nt : ne));
    st(meanPtr, i + 1, ld(meanPtr, i) + ne);
  }
  const nterm = ld(termPtr, n);
  const nmean = ld(meanPtr, n);
  const termRow = alloc(<usize>nterm << 2);
  const termWeight = alloc(<usize>nterm);
  const meanRow = alloc(<usize>nmean << 2);
  if (!termRow || !termWeight || !meanRow) return 2;
  for (let i = 0; i < n; i++) {
    const v = ld(order, i);
    const pv = ld(pos, v);
    let k = ld(meanPtr, i);
    for (let j = ld(earlierPtr, pv); j < ld(earlierPtr, pv + 1); j++) st(meanRow, k++, ld(rank, ld(earlier, j)));
    k = ld(termPtr, i);
    if (ld(tptr, v + 1) > ld(tptr, v)) {
      for (let j = ld(tptr, v); j < ld(tptr, v + 1); j++) {
        st(termRow, k, ld(rank, ld(cab, 3 * j + 1)));
        store<i8>(termWeight + <usize>(k++), 1);
        st(termRow, k, ld(rank, ld(cab, 3 * j + 2)));
        store<i8>(termWeight + <usize>(k++), 1);
        st(termRow, k, ld(rank, ld(cab, 3 * j)));
        store<i8>(termWeight + <usize>(k++), -1);
      }
    } else {
      for (let j = ld(meanPtr, i); j < ld(meanPtr, i + 1); j++) {
        st(termRow, k, ld(meanRow, j));
        store<i8>(termWeight + <usize>(k++), 1);
      }
    }
  }
  result = alloc(8 * 8 + 8);
  if (!result) return 2;
  st(result, 0, <i32>order); st(result, 1, n);
  st(result, 2, <i32>layerStart); st(result, 3, top + 2);
  st(result, 4, <i32>termPtr); st(result, 5, n + 1);
  st(result, 6, <i32>termRow); st(result, 7, nterm);
  st(result, 8, <i32>termWeight); st(result, 9, nterm);
  st(result, 10, <i32>divisor); st(result, 11, n);
  st(result, 12, <i32>meanPtr); st(result, 13, n + 1);
  st(result, 14, <i32>meanRow); st(result, 15, nmean);
  return 0;
}

function farthest(d: usize, comp: usize, n: i32, ncomp: i32, far: usize, best: usize): void {
  for (let k = 0; k < ncomp; k++) {
    st(far, k, -1);
    st(best, k, -1);
  }
  for (let v = 0; v < n; v++) {
    const k = ld(comp, v);
    if (ld(d, v) > ld(best, k)) {
      st(best, k, ld(d, v));
      st(far, k, v);
    }
  }
}

function distances(sources: usize, ns: i32, d: usize, ptr: usize, nbr: usize, queue: usize): void {
  for (let i = 0; i < ns; i++) {
    const s = ld(sources, i);
    st(d, s, 0);
    st(queue, i, s);
  }
  bfs(ptr, nbr, d, queue, 0, ns);
}

function edgeId(ptr: usize, nbr: usize, a: i32, b: i32): i32 {
  const lo = a < b ? a : b;
  const hi = a < b ? b : a;
  let l = ld(ptr, lo);
  let h = ld(ptr, lo + 1) - 1;
  while (l < h) {
    const mid = (l + h) >> 1;
    if (ld(nbr, mid) < hi) l = mid + 1;
    else h = mid;
  }
  return l;
}
