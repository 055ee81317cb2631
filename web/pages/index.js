// The index page: the caller's animations, an upload form (drag and drop, upload and encoding
// progress, encoder options) and links to each player. The API key (if the server needs one)
// is kept in this browser's localStorage.

const $ = (id) => document.getElementById(id);
const keyInput = $('key');
keyInput.value = localStorage.getItem('meshwave.key') || '';
keyInput.onchange = () => { localStorage.setItem('meshwave.key', keyInput.value.trim()); refresh(); };

let chosen = [];

function authHeaders() {
  const k = keyInput.value.trim();
  return k ? { Authorization: `Bearer ${k}` } : {};
}

async function api(path, init = {}) {
  const res = await fetch(path, { ...init, headers: { ...authHeaders(), ...(init.headers || {}) } });
  const text = await res.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch { body = text; }
  if (!res.ok) throw new Error((body && body.detail) || `${res.status} ${res.statusText}`);
  return body;
}

function fmtBytes(n) {
  if (n === null || n === undefined) return '';
  if (n < 1024) return `${n} B`;
  if (n < 1 << 20) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / (1 << 20)).toFixed(2)} MiB`;
}

function message(el, text, error = false) {
  el.textContent = text;
  el.classList.toggle('error', error);
}

async function openPlayer(id, a) {
  try {
    const link = await api(`/v1/animations/${encodeURIComponent(id)}/player_link`);
    a.href = link.url;
    location.href = link.url;
  } catch (err) { message($('listmsg'), `player link: ${err.message}`, true); }
}

function row(st) {
  const tr = document.createElement('tr');
  tr.dataset.id = st.id;
  const cells = [
    st.id,
    st.status === 'running' ? `running ${(100 * st.progress).toFixed(0)} %` : st.status,
    st.frames ?? '', st.vertices ?? '', fmtBytes(st.bytes), st.bpvf !== undefined && st.bpvf !== null ? st.bpvf.toFixed(2) : '',
    st.created_at ? new Date(st.created_at * 1000).toLocaleString() : '',
  ];
  cells.forEach((c, i) => {
    const td = document.createElement('td');
    td.textContent = String(c);
    if (i >= 2 && i <= 5) td.className = 'num';
    if (i === 1) td.className = `status-${st.status}`;
    if (i === 1 && st.error) td.title = st.error;
    tr.appendChild(td);
  });
  const td = document.createElement('td');
  if (st.status === 'done') {
    const a = document.createElement('a');
    a.textContent = 'play';
    a.className = 'play';
    a.href = `/v1/animations/${encodeURIComponent(st.id)}/player`;
    a.onclick = (e) => { e.preventDefault(); openPlayer(st.id, a); };
    td.appendChild(a);
  }
  tr.appendChild(td);
  return tr;
}

async function refresh() {
  try {
    const page = await api('/v1/animations?limit=200');
    const body = $('list');
    body.replaceChildren(...page.data.map(row));
    message($('listmsg'), page.count > page.data.length ? `${page.data.length} of ${page.count} shown` : '');
  } catch (err) { message($('listmsg'), `cannot list animations: ${err.message}`, true); }
}

function choose(files) {
  chosen = [...files];
  $('upload').disabled = chosen.length === 0;
  const total = chosen.reduce((n, f) => n + f.size, 0);
  $('drop').firstChild.textContent = chosen.length
    ? `${chosen.length} file(s), ${fmtBytes(total)}: ${chosen.slice(0, 3).map((f) => f.name).join(', ')}${chosen.length > 3 ? ', …' : ''} `
    : 'Drop files here ';
}

const drop = $('drop');
drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (e) => {
  e.preventDefault();
  drop.classList.remove('over');
  choose(e.dataTransfer.files);
});
$('files').onchange = (e) => choose(e.target.files);
$('refresh').onclick = refresh;

function form() {
  const fd = new FormData();
  for (const f of chosen) fd.append('file', f, f.name);
  const mesh = $('mesh').files[0];
  if (mesh) fd.append('mesh', mesh, mesh.name);
  const target = $('target').value, value = $('value').value;
  if (target && value !== '') fd.append(target, value);
  if ($('scheme').value) fd.append('scheme', $('scheme').value);
  if ($('levels').value !== '') fd.append('levels', $('levels').value);
  if ($('fps').value !== '') fd.append('fps', $('fps').value);
  fd.append('public', $('public').checked ? 'true' : 'false');
  return fd;
}

function send(fd) {
  // XMLHttpRequest: fetch() reports no upload progress
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open('POST', '/v1/animations');
    for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
    xhr.upload.onprogress = (e) => {
      if (!e.lengthComputable) return;
      $('upbar').value = e.loaded / e.total;
      $('uptext').textContent = `${(100 * e.loaded / e.total).toFixed(0)} %`;
    };
    xhr.onload = () => {
      let body = null;
      try { body = JSON.parse(xhr.responseText); } catch { body = null; }
      if (xhr.status === 202) resolve(body);
      else reject(new Error((body && body.detail) || `upload failed: ${xhr.status}`));
    };
    xhr.onerror = () => reject(new Error('upload failed: the connection broke'));
    xhr.send(fd);
  });
}

async function waitJob(created) {
  const q = created.read_token ? `?token=${encodeURIComponent(created.read_token)}` : '';
  for (;;) {
    const st = await api(`${created.status_url}${q}`);
    $('jobbar').value = st.status === 'done' ? 1 : st.progress;
    $('jobtext').textContent = st.status === 'running' ? `${(100 * st.progress).toFixed(0)} %` : st.status;
    if (st.status === 'done' || st.status === 'failed') return st;
    await new Promise((r) => setTimeout(r, 250));
  }
}

$('upload').onclick = async () => {
  const msg = $('msg');
  $('upload').disabled = true;
  $('upbar').value = 0; $('jobbar').value = 0; $('jobtext').textContent = 'queued';
  message(msg, 'uploading…');
  try {
    const created = await send(form());
    window.meshwaveCreated = created; // (for scripts and tests: id, status_url, read_token)
    $('upbar').value = 1; $('uptext').textContent = '100 %';
    message(msg, `uploaded as ${created.id}; encoding…`);
    refresh();
    const st = await waitJob(created);
    if (st.status === 'failed') throw new Error(`encoding failed: ${st.error}`);
    const url = `/v1/animations/${encodeURIComponent(created.id)}/player` +
      (created.read_token ? `?token=${encodeURIComponent(created.read_token)}` : '');
    msg.replaceChildren(`done: ${st.frames} frames, ${fmtBytes(st.bytes)}, ${st.bpvf.toFixed(2)} bpvf — `);
    const a = document.createElement('a');
    a.id = 'player-link';
    a.href = url;
    a.textContent = 'open the player (shareable link)';
    msg.appendChild(a);
    msg.classList.remove('error');
    refresh();
  } catch (err) {
    message(msg, err.message, true);
  } finally {
    $('upload').disabled = chosen.length === 0;
  }
};

refresh();
