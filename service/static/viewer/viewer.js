// pointmill map viewer: jobs and their state, the mosaic's layers as XYZ tiles, a point query.
// Every request to the API carries the bearer token the user gave (kept in this browser's
// localStorage, or passed once as #token=... in the address, which is never sent to the server).
import * as maplibregl from '/static/vendor/maplibre-gl-6.22.0/maplibre-gl.mjs';

const TOKEN_KEY = 'pointmill.token';
const ACTIVE = new Set(['queued', 'running']);
const HAS_MAP = new Set(['running', 'succeeded', 'succeeded_with_warnings', 'partial', 'failed', 'cancelled']);
const NAMES = {dsm: 'DSM', dtm: 'DTM', chm: 'CHM', lambda_p: 'λp', lambda_f_mean: 'λf (mean)', lambda_f: 'λf'};
const $ = (id) => document.getElementById(id);

const state = {
  token: '', jobs: [], job: null, map: null, meta: null, layer: null, direction: null, cmap: null,
  vmin: null, vmax: null, customRange: false, opacity: 0.85, hillshade: true, lastProgress: null, point: null,
  tilesLoaded: 0, errors: [], ready: false,
};
window.pointmillViewer = state;

// -- token --------------------------------------------------------------------------------------------
function takeToken() {
  const m = location.hash.match(/(?:^#|&)token=([^&]+)/);
  if (m) {
    localStorage.setItem(TOKEN_KEY, decodeURIComponent(m[1]));
    const rest = location.hash.replace(/(?:^#|&)token=[^&]+/, '').replace(/^&/, '');
    history.replaceState(null, '', location.pathname + location.search + (rest ? '#' + rest : ''));
  }
  state.token = localStorage.getItem(TOKEN_KEY) || '';
}

function authHeaders() {
  return state.token ? {Authorization: 'Bearer ' + state.token} : {};
}

async function api(path, options = {}) {
  const r = await fetch(path, {...options, headers: {...authHeaders(), ...(options.headers || {})}});
  if (r.status === 401 || r.status === 403) {
    let msg = r.status === 401 ? 'a valid token is needed' : 'the token lacks the read scope';
    try { msg = (await r.json()).message || msg; } catch (e) { /* not JSON */ }
    $('auth-status').textContent = msg;
    $('auth-status').className = 'error';
    throw new Error(msg);
  }
  if (!r.ok) {
    let msg = r.status + ' ' + r.statusText;
    try { msg = (await r.json()).message || msg; } catch (e) { /* not JSON */ }
    throw new Error(msg);
  }
  return r.json();
}

function showMessage(text) { $('message').textContent = text || ''; }

// -- jobs ----------------------------------------------------------------------------------------------------
let pollTimer = null;

async function pollJobs() {
  clearTimeout(pollTimer);
  let delay = 3000;  // idle: a job submitted elsewhere shows up within 3 s
  try {
    const data = await api('/jobs?limit=50');
    state.jobs = data.jobs;
    $('auth-status').textContent = state.token ? 'token in use (stored in this browser)' : 'no token';
    $('auth-status').className = 'muted';
    renderJobs();
    if (state.jobs.some((j) => ACTIVE.has(j.state))) delay = 1500;
    $('jobs-updated').textContent = 'updated ' + new Date().toLocaleTimeString();
    await followSelectedJob();
    if (!state.job) {
      const wanted = new URLSearchParams(location.hash.slice(1)).get('job');
      const first = state.jobs.find((j) => (wanted ? j.id === wanted : HAS_MAP.has(j.state)));
      if (first && HAS_MAP.has(first.state)) await selectJob(first.id);
    }
  } catch (e) {
    showMessage('jobs: ' + e.message);
  }
  pollTimer = setTimeout(pollJobs, delay);
}

function renderJobs() {
  const ul = $('jobs');
  ul.replaceChildren();
  if (!state.jobs.length) {
    const li = document.createElement('li');
    li.className = 'nomap';
    li.textContent = 'no jobs yet';
    ul.append(li);
  }
  for (const j of state.jobs) {
    const li = document.createElement('li');
    li.dataset.job = j.id;
    li.dataset.state = j.state;
    if (state.job === j.id) li.classList.add('selected');
    if (!HAS_MAP.has(j.state)) li.classList.add('nomap');
    const name = document.createElement('div');
    const n = document.createElement('span');
    n.className = 'job-name';
    n.textContent = (j.name || j.output.split('/').pop()) + ' ';
    const s = document.createElement('span');
    s.className = 'state state-' + j.state;
    s.textContent = j.state;
    name.append(n, s);
    const id = document.createElement('div');
    id.className = 'job-id';
    const p = j.progress || {};
    const parts = [j.id];
    if (p.total) parts.push(`${p.done || 0}/${p.total} chunks`);
    if (p.failed) parts.push(`${p.failed} failed`);
    if (j.state === 'running' && p.points_per_s) parts.push(`${(p.points_per_s / 1e6).toFixed(2)} M pts/s`);
    id.textContent = parts.join(' · ');
    li.append(name, id);
    if (p.total) {
      const bar = document.createElement('div');
      bar.className = 'bar';
      const fill = document.createElement('div');
      fill.style.width = `${Math.round(100 * (p.done || 0) / p.total)}%`;
      bar.append(fill);
      li.append(bar);
    }
    if (HAS_MAP.has(j.state)) li.addEventListener('click', () => selectJob(j.id));
    ul.append(li);
  }
}

async function followSelectedJob() {
  if (!state.job) return;
  const j = state.jobs.find((x) => x.id === state.job);
  if (!j) return;
  const p = j.progress || {};
  const key = `${j.state}:${p.done}:${p.failed}`;
  if (key !== state.lastProgress) {
    state.lastProgress = key;
    await loadMeta(!state.meta);  // new chunks landed: new version, fresh tiles (or the mosaic now exists)
  }
}

// -- the map ------------------------------------------------------------------------------------------
function makeMap() {
  state.map = new maplibregl.Map({
    container: 'map',
    style: {version: 8, sources: {}, layers: [
      {id: 'background', type: 'background', paint: {'background-color': '#dde3ea'}}]},
    center: [0, 30], zoom: 1, maxZoom: 24, attributionControl: false,
    canvasContextAttributes: {preserveDrawingBuffer: true},
    transformRequest: (url) => {
      if (state.token && url.startsWith(location.origin + '/')) {
        return {url, headers: {Authorization: 'Bearer ' + state.token}};
      }
      return {url};
    },
  });
  state.map.addControl(new maplibregl.NavigationControl({showCompass: false}), 'top-right');
  state.map.addControl(new maplibregl.ScaleControl({unit: 'metric'}), 'bottom-right');
  state.map.on('data', (e) => {
    if (e.dataType === 'source' && e.sourceId === 'product' && e.tile) state.tilesLoaded += 1;
  });
  state.map.on('error', (e) => {
    state.errors.push(String(e.error && e.error.message || e.error));
    showMessage(String(e.error && e.error.message || e.error));
  });
  state.map.on('click', (e) => queryPoint(e.lngLat));
  return new Promise((resolve) => state.map.on('load', resolve));
}

async function selectJob(id) {
  if (state.job !== id) {
    state.job = id;
    state.layer = null;
    state.meta = null;
    state.lastProgress = null;
  }
  renderJobs();
  await loadMeta(true);
}

async function loadMeta(fit) {
  try {
    const meta = await api(`/tiles/${encodeURIComponent(state.job)}`);
    const first = !state.meta;
    state.meta = meta;
    $('layer-section').hidden = false;
    $('job-title').textContent = `${meta.name || meta.job} (${meta.crs})`;
    if (first) fillLayerSelect();
    else if (!state.customRange) adoptRange();  // chunks landed: the default range may have changed
    if (fit) {
      const [w, s, e, n] = meta.bounds;
      state.map.fitBounds([[w, s], [e, n]], {padding: 30, animate: false});
    }
    showFootprint();
    applyLayer();
    showMessage('');
  } catch (e) {
    showMessage('map: ' + e.message);
  }
}

function showFootprint() {
  const [w, s, e, n] = state.meta.bounds;
  const data = {type: 'Feature', properties: {}, geometry: {type: 'LineString',
    coordinates: [[w, s], [e, s], [e, n], [w, n], [w, s]]}};
  const src = state.map.getSource('footprint');
  if (src) { src.setData(data); return; }
  state.map.addSource('footprint', {type: 'geojson', data});
  state.map.addLayer({id: 'footprint', type: 'line', source: 'footprint',
    paint: {'line-color': '#2f6fde', 'line-width': 1.5, 'line-dasharray': [3, 2]}});
}

function layerMeta() { return state.meta.layers.find((l) => l.name === state.layer); }

function fillLayerSelect() {
  const sel = $('layer-select');
  sel.replaceChildren();
  for (const l of state.meta.layers) {
    const o = document.createElement('option');
    o.value = l.name;
    o.textContent = (NAMES[l.name] ? NAMES[l.name] + ' – ' : '') + l.name + (l.grid === 'morphology' ? ` (${l.cell} m)` : '');
    sel.append(o);
  }
  const wanted = new URLSearchParams(location.hash.slice(1)).get('layer');
  state.layer = state.meta.layers.some((l) => l.name === wanted) ? wanted : state.meta.layers[0].name;
  sel.value = state.layer;
  resetStyle();
}

function adoptRange() {
  const l = layerMeta();
  state.vmin = l.vmin ?? null;
  state.vmax = l.vmax ?? null;
  $('vmin-input').value = state.vmin === null ? '' : +state.vmin.toPrecision(5);
  $('vmax-input').value = state.vmax === null ? '' : +state.vmax.toPrecision(5);
}

function resetStyle() {
  const l = layerMeta();
  state.cmap = l.cmap || null;
  state.customRange = false;
  state.vmin = l.vmin ?? null;
  state.vmax = l.vmax ?? null;
  state.direction = l.directions ? l.directions[0] : null;
  const cs = $('cmap-select');
  cs.replaceChildren();
  for (const c of Object.keys(state.meta.colormaps)) {
    const o = document.createElement('option');
    o.value = c; o.textContent = c;
    cs.append(o);
  }
  if (state.cmap) cs.value = state.cmap;
  const ds = $('direction-select');
  ds.replaceChildren();
  for (const d of l.directions || []) {
    const o = document.createElement('option');
    o.value = d; o.textContent = `${d}°`;
    ds.append(o);
  }
  $('direction-row').hidden = !l.directions;
  $('cmap-row').hidden = $('range-row').hidden = l.kind !== 'continuous';
  $('hillshade-row').hidden = !l.hillshade;
  $('vmin-input').value = state.vmin === null ? '' : +state.vmin.toPrecision(5);
  $('vmax-input').value = state.vmax === null ? '' : +state.vmax.toPrecision(5);
}

function tileUrl(product, withStyle) {
  const q = new URLSearchParams({v: state.meta.version});
  const l = layerMeta();
  if (withStyle && l.kind === 'continuous') {
    q.set('cmap', state.cmap);
    q.set('vmin', state.vmin);
    q.set('vmax', state.vmax);
  }
  if (withStyle && l.directions) q.set('direction', state.direction);
  return `${location.origin}/tiles/${encodeURIComponent(state.job)}/${product}/{z}/{x}/{y}.png?${q}`;
}

function setRaster(id, url, opacity, before) {
  const map = state.map;
  const src = map.getSource(id);
  const [w, s, e, n] = state.meta.bounds;
  if (src) {
    src.setTiles([url]);
  } else {
    map.addSource(id, {type: 'raster', tiles: [url], tileSize: 256, bounds: [w, s, e, n],
      minzoom: state.meta.minzoom, maxzoom: state.meta.maxzoom});
    map.addLayer({id, type: 'raster', source: id,
      paint: {'raster-opacity': opacity, 'raster-fade-duration': 0, 'raster-resampling': 'nearest'}}, before);
  }
  map.setPaintProperty(id, 'raster-opacity', opacity);
}

function removeRaster(id) {
  if (state.map.getLayer(id)) state.map.removeLayer(id);
  if (state.map.getSource(id)) state.map.removeSource(id);
}

function applyLayer() {
  const l = layerMeta();
  if (!l) return;
  setRaster('product', tileUrl(l.name, true), state.opacity, 'footprint');
  if (l.hillshade && state.hillshade) setRaster('hillshade', tileUrl(`${l.name}_hillshade`, false), 1.0, 'product');
  else removeRaster('hillshade');
  $('opacity-value').textContent = `${Math.round(state.opacity * 100)} %`;
  $('layer-description').textContent = l.long_name || '';
  renderLegend(l);
  const h = new URLSearchParams(location.hash.slice(1));
  h.set('job', state.job); h.set('layer', l.name);
  history.replaceState(null, '', location.pathname + location.search + '#' + h);
}

function renderLegend(l) {
  const box = $('legend');
  box.replaceChildren();
  const title = document.createElement('div');
  title.textContent = (NAMES[l.name] || l.name) + (l.units ? ` (${l.units})` : '') +
    (l.directions ? `, wind from ${state.direction}°` : '');
  box.append(title);
  if (l.kind === 'flags') {
    for (const f of l.flags) {
      const row = document.createElement('div');
      const sw = document.createElement('span');
      sw.className = 'swatch';
      sw.style.background = f.color;
      row.append(sw, document.createTextNode(`${f.value}: ${f.label}`));
      box.append(row);
    }
    return;
  }
  const stops = state.meta.colormaps[state.cmap] || [];
  const ramp = document.createElement('div');
  ramp.className = 'ramp';
  ramp.style.background = `linear-gradient(to right, ${stops.join(', ')})`;
  const labels = document.createElement('div');
  labels.className = 'ramp-labels';
  const mid = (state.vmin + state.vmax) / 2;
  for (const v of [state.vmin, mid, state.vmax]) {
    const s = document.createElement('span');
    s.textContent = (+v.toPrecision(4)).toString();
    labels.append(s);
  }
  box.append(ramp, labels);
  const note = document.createElement('div');
  note.className = 'muted';
  note.textContent = 'transparent: no data';
  box.append(note);
}

// -- point query ----------------------------------------------------------------------------------------
function fmt(v, unit) {
  if (v === null || v === undefined) return 'no data';
  if (unit === 'm') return v.toFixed(2) + ' m';
  return (+v.toPrecision(3)).toString() + (unit ? ' ' + unit : '');
}

async function queryPoint(lngLat) {
  if (!state.job) return;
  try {
    const p = await api(`/point/${encodeURIComponent(state.job)}?lon=${lngLat.lng}&lat=${lngLat.lat}`);
    state.point = p;
    const rows = [['DSM', fmt(p.dsm, 'm')], ['DTM', fmt(p.dtm, 'm')], ['CHM', fmt(p.chm, 'm')],
      ['λp', fmt(p.lambda_p)], ['λf mean', fmt(p.lambda_f_mean)]];
    if (p.lambda_f && state.direction !== null && layerMeta().directions) {
      rows.push([`λf ${state.direction}°`, fmt(p.lambda_f[String(state.direction)])]);
    }
    const l = layerMeta();
    if (l && !(l.name in NAMES)) rows.push([l.name, fmt(p.values[l.name], l.units)]);
    const table = $('point-info');
    table.replaceChildren();
    for (const [k, v] of rows) {
      const tr = document.createElement('tr');
      const a = document.createElement('td'); a.textContent = k;
      const b = document.createElement('td'); b.textContent = v; b.className = 'v';
      b.dataset.key = k;
      tr.append(a, b);
      table.append(tr);
    }
    $('point-section').hidden = false;
    const html = document.createElement('table');
    for (const [k, v] of rows.slice(0, 5)) {
      const tr = document.createElement('tr');
      const a = document.createElement('td'); a.textContent = k;
      const b = document.createElement('td'); b.textContent = v;
      tr.append(a, b);
      html.append(tr);
    }
    new maplibregl.Popup({closeOnClick: true}).setLngLat(lngLat).setDOMContent(html).addTo(state.map);
  } catch (e) {
    showMessage('point: ' + e.message);
  }
}

// -- controls -------------------------------------------------------------------------------------------
function wire() {
  $('token-input').value = state.token ? '********' : '';
  $('token-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const v = $('token-input').value.trim();
    if (v && v !== '********') {
      localStorage.setItem(TOKEN_KEY, v);
      state.token = v;
      $('token-input').value = '********';
    }
    pollJobs();
    if (state.job) loadMeta(false);
  });
  $('token-forget').addEventListener('click', () => {
    localStorage.removeItem(TOKEN_KEY);
    state.token = '';
    $('token-input').value = '';
    pollJobs();
  });
  $('layer-select').addEventListener('change', (e) => { state.layer = e.target.value; resetStyle(); applyLayer(); });
  $('cmap-select').addEventListener('change', (e) => { state.cmap = e.target.value; applyLayer(); });
  $('direction-select').addEventListener('change', (e) => { state.direction = +e.target.value; applyLayer(); });
  const range = () => {
    const lo = parseFloat($('vmin-input').value), hi = parseFloat($('vmax-input').value);
    if (Number.isFinite(lo) && Number.isFinite(hi) && hi > lo) {
      state.vmin = lo; state.vmax = hi; state.customRange = true; applyLayer();
    }
  };
  $('vmin-input').addEventListener('change', range);
  $('vmax-input').addEventListener('change', range);
  $('range-reset').addEventListener('click', () => { resetStyle(); applyLayer(); });
  $('opacity').addEventListener('input', (e) => {
    state.opacity = +e.target.value;
    if (state.map.getLayer('product')) state.map.setPaintProperty('product', 'raster-opacity', state.opacity);
    $('opacity-value').textContent = `${Math.round(state.opacity * 100)} %`;
  });
  $('hillshade').addEventListener('change', (e) => { state.hillshade = e.target.checked; applyLayer(); });
}

takeToken();
wire();
makeMap().then(() => { state.ready = true; pollJobs(); });
