// The player page: /v1/animations/{id}/player[?token=...&synthesis=auto|cpu|gpu&fetch=stream|levels
// &levels=k (use at most k detail levels)&layers=k (a v1.2 stream: at most k quality layers per
// segment)&material=lambert&aa=0|1&flat=1]
// Exposes `window.meshwave` for scripts and tests: {player, animation, stats(), positions(),
// positionsBase64(), ready}.

import { MeshwavePlayer } from '../src/player/MeshwavePlayer.js';

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const m = location.pathname.match(/\/v1\/animations\/([^/]+)\/player\/?$/);
const id = m ? decodeURIComponent(m[1]) : params.get('id');
const token = params.get('token');

function fmtBytes(n) {
  if (!n) return '0 B';
  if (n < 1024) return `${n} B`;
  if (n < 1 << 20) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / (1 << 20)).toFixed(2)} MiB`;
}
const ms = (x) => (x === null || x === undefined ? '–' : `${x.toFixed(0)} ms`);

function fail(err) {
  const box = $('error');
  box.textContent = String(err && err.message ? err.message : err);
  box.style.display = 'flex';
  window.meshwave.error = box.textContent;
}

const state = { seeking: false };
window.meshwave = { id, error: null, firstDraw: null };

function hud(player) {
  const anim = player.animation;
  if (!anim) return;
  const s = anim.stats;
  const N = s.totalLevels;
  $('level').textContent = s.level < 0 ? '–' : `${s.level} / ${N}${s.level === N ? ' (full)' : ''}`;
  // the indicator the page's users (and tests) read: v1.2 layers, else levels
  $('level').dataset.level = String(s.step);
  $('level').dataset.total = String(s.steps);
  $('layer').textContent = s.layer < 0 || s.kg === null ? '–' // (v1.0 / v1.1: levels only)
    : `${s.layer + 1} of ${s.layers}${s.layer === s.layers - 1 ? ' (all)' : ''}, KG ${s.kg.toFixed(3)} %`;
  $('layer').dataset.layer = String(s.layer);
  $('fps').textContent = s.level < 0 ? '–'
    : `${s.levelFps.toFixed(2)} fps${s.level < N ? ` (shown at ${s.fps} fps)` : ''}`;
  $('bytes').textContent = `${fmtBytes(s.bytesLoaded)} / ${fmtBytes(s.bytesTotal)}`;
  $('decode').textContent = `${s.decodeMs.toFixed(1)} ms`;
  $('first').textContent = ms(s.firstDrawAt); // since the page was opened
  $('complete').textContent = ms(s.completeAt);
  const c = anim.controller;
  $('frame').textContent = `${c.frame + 1} / ${c.frames}${c.available < c.frames ? ` (${c.available} here)` : ''}`;
  const iv = player.meanFrameInterval();
  $('draw').textContent = `${iv ? (1000 / iv).toFixed(0) : '–'} fps, ${player.renderMs.toFixed(1)} ms`;
  $('path').textContent = `synthesis: ${anim.path}`;
  const seek = $('seek');
  seek.max = String(c.frames - 1);
  if (!state.seeking) seek.value = String(c.frame);
  $('play').textContent = c.playing ? 'Pause' : 'Play';
}

async function main() {
  if (!id) throw new Error('no animation id in the page address');
  $('title').textContent = id;
  const canvas = $('canvas');
  const player = new MeshwavePlayer(canvas, {
    token,
    synthesis: params.get('synthesis') || 'auto',
    fetchMode: params.get('fetch') || 'stream',
    material: params.get('material') || undefined,
    flat: params.get('flat') === '1',
    antialias: params.has('aa') ? params.get('aa') === '1' : undefined,
    onUpdate: hud,
  });
  const base = `/v1/animations/${encodeURIComponent(id)}`;
  const opened = performance.now();
  const anim = await player.open(window.meshwaveEarly || base);
  Object.assign(window.meshwave, {
    player,
    animation: anim,
    firstDraw: performance.now() - opened,
    ready: anim.ready,
    stats: () => ({ ...anim.stats, frames: anim.controller.frames, available: anim.controller.available,
      frame: anim.controller.frame, drawn: player.frames, meanFrameMs: player.meanFrameInterval(),
      renderMs: player.renderMs, pathTimes: { ...player.pathTimes }, path: anim.path }),
    positions: () => anim.positions(),
    positionsBase64: () => {
      const b = new Uint8Array(anim.positions().buffer);
      let s = '';
      for (let i = 0; i < b.length; i += 0x8000) s += String.fromCharCode.apply(null, b.subarray(i, i + 0x8000));
      return btoa(s);
    },
  });
  anim.ready.catch(fail);

  const c = anim.controller;
  $('play').onclick = () => (c.playing ? c.pause() : c.play());
  $('seek').oninput = (e) => { state.seeking = true; c.seek(Number(e.target.value)); };
  $('seek').onchange = () => { state.seeking = false; };
  $('loop').onchange = (e) => c.setLoop(e.target.checked);
  $('speed').onchange = (e) => c.setSpeed(Number(e.target.value));
}

/** The animation is still encoding (409): show its progress, reload once it is done. */
async function waitEncoding() {
  const box = $('error');
  box.style.display = 'flex';
  box.style.color = 'var(--fg)';
  const url = `/v1/animations/${encodeURIComponent(id)}${token ? `?token=${encodeURIComponent(token)}` : ''}`;
  for (;;) {
    const res = await fetch(url);
    const st = await res.json();
    if (!res.ok) throw new Error(st.detail || `${res.status}`);
    if (st.status === 'done') { location.reload(); return; }
    if (st.status === 'failed') throw new Error(`encoding failed: ${st.error}`);
    box.textContent = `encoding… ${(100 * st.progress).toFixed(0)} %`;
    await new Promise((r) => setTimeout(r, 500));
  }
}

main().catch((err) => {
  if (err && err.status === 409) waitEncoding().catch(fail);
  else fail(err);
});
