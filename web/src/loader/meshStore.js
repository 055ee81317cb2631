// A page's persistent cache of decoded meshes (faces and prediction stencils), in IndexedDB,
// used by the loader's worker: a second visit to an animation (or another animation of the
// same mesh) skips decoding its CONNECTIVITY chunk and building its stencils, the largest fixed
// cost before the first frame. Entries are keyed by the header counts, the payload length and
// its CRC-32, and hold the payload itself: a hit is used only when the bytes are equal (and the
// decoder re-checks every array, web/src/decoder/stream.js addMesh). At most MAX_ENTRIES meshes,
// the least recently stored dropped. Every failure (no IndexedDB, quota, a blocked database)
// is a miss: the stream then decodes as without a cache.

import { crc32, u32 } from '../decoder/bytes.js';
import { meshKey } from '../decoder/stream.js';

const DB = 'meshwave-meshes';
const STORE = 'meshes';
const MAX_ENTRIES = 4;
const VERSION_TAG = 'stencils-1'; // bump when the cached arrays change meaning
const INDEX = 'index'; // {id: time stored}

let dbPromise = null;

function open() {
  if (!dbPromise) {
    dbPromise = new Promise((resolve) => {
      try {
        const req = indexedDB.open(DB, 1);
        req.onupgradeneeded = () => req.result.createObjectStore(STORE);
        req.onsuccess = () => resolve(req.result);
        req.onerror = () => resolve(null);
        req.onblocked = () => resolve(null);
      } catch {
        resolve(null);
      }
    });
  }
  return dbPromise;
}

/** Starts opening the database (call early: the first lookup then waits less). */
export function warmUp() { open(); }

/**
 * The CONNECTIVITY payload and its cache key when `bytes` (the stream from its start) hold the
 * whole HEADER and CONNECTIVITY chunks, else null.
 * @param {Uint8Array} bytes
 * @returns {{key: string, id: string, payload: Uint8Array} | null}
 */
export function connectivityOf(bytes) {
  if (bytes.length < 8 + 12 + 28) return null;
  const hLen = u32(bytes, 8 + 4);
  const at = 8 + 12 + hLen;
  if (bytes[8] !== 1 || hLen < 28 || bytes.length < at + 8 || bytes[at] !== 2) return null;
  const cLen = u32(bytes, at + 4);
  if (bytes.length < at + 12 + cLen) return null;
  const h = bytes.subarray(8 + 8, 8 + 8 + hLen);
  const header = { vertices: u32(h, 4), faces: u32(h, 8), corners: u32(h, 12), spatial: h[26] ? 'parallelogram' : 'none' };
  const payload = bytes.subarray(at + 8, at + 8 + cLen);
  const key = meshKey(header, cLen);
  return { key, id: `${VERSION_TAG}:${key}:${crc32(payload, 0, cLen)}`, payload };
}

function request(db, mode, fn) {
  return new Promise((resolve) => {
    try {
      const tx = db.transaction(STORE, mode);
      const req = fn(tx.objectStore(STORE));
      tx.oncomplete = () => resolve(req ? req.result : undefined);
      tx.onerror = () => resolve(undefined);
      tx.onabort = () => resolve(undefined);
    } catch {
      resolve(undefined);
    }
  });
}

/**
 * The cached mesh of `conn` (connectivityOf), or null.
 * @returns {Promise<object|null>} a decoder Mesh record
 */
export async function lookup(conn) {
  const db = await open();
  if (!db) return null;
  const rec = await request(db, 'readonly', (s) => s.get(conn.id));
  if (!rec || !rec.mesh || rec.mesh.key !== conn.key) return null;
  const p = rec.mesh.payload;
  if (!(p instanceof Uint8Array) || p.length !== conn.payload.length) return null;
  for (let i = 0; i < p.length; i++) if (p[i] !== conn.payload[i]) return null;
  return rec.mesh;
}

/** Stores `mesh` (a decoder Mesh record) for `conn`, dropping the least recently stored
 * entries beyond MAX_ENTRIES (their times in one small index record). */
export async function store(conn, mesh) {
  const db = await open();
  if (!db) return;
  const index = (await request(db, 'readonly', (s) => s.get(INDEX))) || {};
  index[conn.id] = Date.now();
  const old = Object.keys(index).sort((a, b) => index[a] - index[b]).slice(0, -MAX_ENTRIES);
  for (const k of old) delete index[k];
  await request(db, 'readwrite', (s) => {
    for (const k of old) s.delete(k);
    s.put(index, INDEX);
    return s.put({ mesh }, conn.id);
  });
}
