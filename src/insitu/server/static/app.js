// The insitu web viewer: versions, colour modes, picking, search, the user's actions,
// learning, version diffs and jobs, all through the public /api/v1.
import { api, bytes, events, path, token, whenUnauthorized, ApiError } from './api.js';
import { View, COLORS, withBox as box3 } from './view3d.js';
import { LiveView } from './live.js';

const $ = (id) => document.getElementById(id);
const view = new View($('canvas'));
const state = {
  space: null, version: null, versions: [], color: 'rgb', objects: new Map(),
  selection: [], search: null, diff: null, busy: 0, undoable: 0,
  // This tab's own actions ({where, id}), newest last: Undo pops them (kept across reloads).
  mine: JSON.parse(sessionStorage.getItem('insitu-mine') || '[]'),
};
const saveMine = () => sessionStorage.setItem('insitu-mine', JSON.stringify(state.mine.slice(-200)));
// A device streaming into the shown space: its mesh grows, its frustum moves, a search goes
// to the live scene; when the session closes, its new version is listed (and searched for
// the text searched while scanning).
const live = new LiveView(view, (s) => {
  if (s) { status(`live: ${s.fused} frames fused, ${s.dropped} dropped, features every ${s.feature_stride}`); return; }
  const text = state.search?.live ? state.search.text : null;
  task('Loading the new version', async () => { await loadVersions(); if (text) await search(text); });
});
// Each new answer of the live search (the scene grew): its ranked objects replace the list.
live.onHeat = (result) => {
  if (!state.search?.live || state.search.text !== result.text) return;
  state.search = { ...result, live: true };
  renderResults();
  renderSelection();
};
window.insitu = { state, view, live };  // for tests and the curious

// Messages ---------------------------------------------------------------------------------
function say(text, kind = 'ok', ms = 6000) {
  const el = document.createElement('div');
  el.className = `msg ${kind}`;
  el.textContent = text;
  const x = document.createElement('button');
  x.textContent = '×'; x.title = 'dismiss'; x.onclick = () => el.remove();
  el.prepend(x);
  $('messages').append(el);
  if (ms) setTimeout(() => el.remove(), kind === 'error' ? ms * 2 : ms);
}

function explain(e) {
  if (e instanceof ApiError) {
    const what = { 401: 'The token was rejected', 404: 'Not found', 409: 'Not possible now', 413: 'Too large', 422: 'Invalid input', 503: 'A model is missing' }[e.status];
    return `${what ?? e.kind}: ${e.message}`;
  }
  return `Something went wrong: ${e.message ?? e}`;
}
const fail = (e) => { console.error(e); say(explain(e), 'error'); };

// Busy wrapper: shows the status line and turns errors into messages.
async function task(label, fn) {
  state.busy++; status(label + '…');
  try { return await fn(); } catch (e) { fail(e); return undefined; } finally {
    if (--state.busy === 0) status('');
  }
}
function status(text) { $('status').textContent = text; document.body.dataset.busy = String(state.busy); }

// Token ------------------------------------------------------------------------------------
function askToken(problem = '') {
  return new Promise((resolve) => {
    $('token-dialog').hidden = false;
    $('token-error').textContent = problem;
    $('token-input').value = '';
    $('token-input').focus();
    $('token-form').onsubmit = async (ev) => {
      ev.preventDefault();
      const t = $('token-input').value.trim();
      try {
        await api('/version', { auth: t });
        token.set(t);
        $('token-dialog').hidden = true;
        resolve(t);
      } catch (e) {
        $('token-error').textContent = e.status === 401 ? 'This token is not the server\'s: check it and try again.' : explain(e);
      }
    };
  });
}
let asking = null;
whenUnauthorized(() => {
  token.clear();
  asking ??= askToken('The server did not accept the kept token; enter it again.').then(() => { asking = null; start(); });
});

// Spaces and versions --------------------------------------------------------------------
const base = () => `/spaces/${path(state.space)}`;
const vbase = (v = state.version) => `${base()}/versions/${path(v)}`;

async function loadSpaces() {
  const { data } = await api('/spaces');
  const sel = $('space');
  sel.replaceChildren(...data.map((s) => new Option(`${s.name} (${s.n_versions})`, s.name)));
  if (!data.length) { say('No spaces yet: process a capture (insitu process CAPTURE --space NAME --create), upload one (POST /api/v1/spaces/NAME/versions, see /api/v1/docs) or start the server with --demo.', 'info', 0); return; }
  const keep = data.find((s) => s.name === state.space) ?? data.find((s) => s.name === 'demo') ?? data[0];
  sel.value = keep.name;
  await selectSpace(keep.name);
}

async function selectSpace(name) {
  state.space = name;
  live.watch(name);
  await loadVersions();
  pollJobs();
}

async function loadVersions(pick) {
  const { data } = await api(`${base()}/versions`);
  state.versions = data;
  const opts = () => data.map((v) => new Option(`${v.name} · ${v.capture_name} · ${v.n_objects} objects`, v.name));
  $('version').replaceChildren(...opts());
  $('diff-base').replaceChildren(...opts());
  $('diff-version').replaceChildren(...opts());
  if (!data.length) {
    state.version = null; state.selection = []; state.search = null; state.diff = null; state.objects = new Map(); live.search(null);
    renderResults(); renderDiff(); renderSelection(); view.clearOverlays(); view.hover(null); view.select([]); view.setObjects([]); view.clearMesh();
    document.body.dataset.mesh = '';
    status('this space has no version yet (see Jobs)'); return;
  }
  const v = pick ?? (data.some((x) => x.name === state.version) ? state.version : data.at(-1).name);
  $('version').value = v;
  $('diff-base').value = data.at(-2)?.name ?? data[0].name;
  $('diff-version').value = data.at(-1).name;
  await selectVersion(v);
}

async function selectVersion(v) {
  const first = state.version === null;
  state.version = v; state.selection = []; state.search = null; state.diff = null; live.search(null);
  renderResults(); renderDiff(); view.clearOverlays(); view.hover(null); view.select([]);
  applyUp();
  await Promise.all([loadObjects(), loadMesh({ frame: first })]);
  renderSelection();
}

// The version's estimated up (gravity) is the default; versions without one fall back to +z.
function applyUp() {
  const up = state.versions.find((x) => x.name === state.version)?.up ?? null;
  const sel = $('up');
  sel.querySelector('option[value="gravity"]').disabled = !up;
  if (!up && sel.value === 'gravity') { sel.value = 'z'; view.setUp('z'); }
  view.setGravity(up);
}

async function loadObjects() {
  const [{ data }, labels] = await Promise.all([api(`${vbase()}/objects`), api(`${vbase()}/labels`)]);
  state.objects = new Map(data.map((o) => [o.key, o]));
  state.undoable = labels.count;  // active actions: what Undo can take back
  view.setObjects(data);
}

async function loadMesh({ frame = false } = {}) {
  const rel = state.search && !state.search.live
    ? `${vbase()}/search/mesh?text=${encodeURIComponent(state.search.text)}`
    : `${vbase(state.diff?.version ?? state.version)}/mesh?color=${state.color}`;
  const buf = await bytes(rel);
  await view.setMesh(buf, { frame });
  document.body.dataset.mesh = rel;  // what is shown (tests wait on it)
}

// Picking -------------------------------------------------------------------------------------
let down = null;
$('canvas').addEventListener('pointerdown', (e) => { down = { x: e.clientX, y: e.clientY }; });
$('canvas').addEventListener('pointerup', (e) => {
  if (!down || Math.hypot(e.clientX - down.x, e.clientY - down.y) > 4) return;
  const o = view.pick(e.clientX, e.clientY);
  if (o) select(o.key, e.shiftKey || e.ctrlKey || e.metaKey);
  else if (!e.shiftKey) select(null);
});
let hoverQueued = null;
$('canvas').addEventListener('pointermove', (e) => {
  if (hoverQueued) { hoverQueued = e; return; }
  hoverQueued = e;
  requestAnimationFrame(() => {
    const ev = hoverQueued; hoverQueued = null;
    const o = view.pick(ev.clientX, ev.clientY);
    view.hover(o);
    const tip = $('tooltip');
    if (!o) { tip.hidden = true; return; }
    const r = $('view').getBoundingClientRect();
    tip.hidden = false;
    tip.style.left = `${ev.clientX - r.left + 14}px`; tip.style.top = `${ev.clientY - r.top + 10}px`;
    tip.textContent = describe(state.objects.get(o.key) ?? o);
  });
});
$('canvas').addEventListener('pointerleave', () => { view.hover(null); $('tooltip').hidden = true; });

function scoreOf(key) { return state.search?.objects.find((r) => r.key === key); }
function describe(o) {
  const s = scoreOf(o.key);
  return `${o.name ? `“${o.name}” · ` : ''}${o.class_name} (${o.key})${s ? ` · score ${s.score.toFixed(3)}` : ''}${o.remembered ? ' · remembered' : ''}`;
}

async function select(key, add = false) {
  if (key === null) state.selection = [];
  else if (add) state.selection = state.selection.includes(key) ? state.selection.filter((k) => k !== key) : [...state.selection, key];
  else state.selection = [key];
  renderSelection();
  renderResults();
  const objs = state.selection.map((k) => view.objects.find((o) => o.key === k)).filter(Boolean);
  await view.select(objs, (k) => bytes(`${vbase()}/objects/${path(k)}/mesh`));
}

function renderSelection() {
  const el = $('selection');
  const objs = state.selection.map((k) => state.objects.get(k)).filter(Boolean);
  if (!objs.length) { el.className = 'muted'; el.textContent = 'Nothing selected.'; }
  else {
    el.className = '';
    el.replaceChildren(...objs.map((o) => {
      const d = document.createElement('div');
      const s = scoreOf(o.key);
      d.innerHTML = `<b></b> <span class="tag"></span> ${o.remembered ? '<span class="tag remembered">remembered</span>' : ''}<br><span class="key"></span> · ${o.n_voxels} voxels${o.members.length > 1 ? ` · ${o.members.length} parts` : ''}${s ? ` · score ${s.score.toFixed(3)}` : ''}`;
      d.querySelector('b').textContent = o.name ?? o.class_name;
      d.querySelector('.tag').textContent = o.class_name;
      d.querySelector('.key').textContent = o.key;
      d.dataset.key = o.key;
      return d;
    }));
  }
  const one = objs.length === 1;
  $('rename').disabled = !one; $('rename-text').disabled = !one;
  $('remember').disabled = !one || objs[0].remembered;
  $('forget').disabled = !one || !objs[0].remembered;
  $('merge').disabled = objs.length < 2;
  // Undo takes back this tab's own last action on this version (another client's is not ours).
  const canUndo = state.undoable > 0 && state.mine.some((a) => a.where === vbase());
  $('undo').disabled = !canUndo;
  $('undo').title = canUndo ? 'Undo your last action on this version' : 'Nothing of yours to undo on this version';
  if (one) $('rename-text').placeholder = objs[0].name ? `rename “${objs[0].name}”` : 'personal name, e.g. my mug';
}

// Search ----------------------------------------------------------------------------------------
$('search-form').addEventListener('submit', (e) => { e.preventDefault(); search($('search-text').value.trim()); });
$('search-clear').onclick = () => task('Back to the mesh', async () => {
  const stored = state.search && !state.search.live;
  state.search = null; $('search-text').value = ''; renderResults(); renderSelection();
  live.search(null);
  if (stored) await loadMesh();
});

// While the space is being scanned, a search goes to the live scene (its heat map painted on
// the growing live mesh, its objects ranked); otherwise to the version shown.
async function search(text) {
  if (!text) return;
  if (live.status) { await searchLive(text); return; }
  if (!state.version) return;
  await task(`Searching “${text}”`, async () => {
    exitDiff(false);
    live.search(null);
    const result = await api(`${vbase()}/search?text=${encodeURIComponent(text)}&top_k=20`);
    state.search = result;
    await loadMesh();
    renderResults();
    renderSelection();
    if (!result.objects.length) say(`No objects for “${text}” (only walls and floors matched).`, 'info');
  });
}

async function searchLive(text) {
  await task(`Searching “${text}” in the live scan`, async () => {
    exitDiff(false);
    const stored = state.search && !state.search.live;
    const result = await live.search(text);
    state.search = { ...result, live: true };
    if (stored && state.version) await loadMesh();  // the version's own colours again
    renderResults();
    renderSelection();
    if (!result.objects.length) say(`No objects for “${text}” in the scan so far.`, 'info');
  });
}

// The heat map's legend, what its numbers mean, and the best objects outlined in the view.
let heatShown = null;
function renderHeat() {
  const r = state.search;
  heatShown = r;
  $('heat-legend').hidden = !r; $('heat-help').hidden = !r;
  if (!r) { view.outlineTop([]); return; }
  const f = (x) => x.toFixed(2);
  $('heat-text').textContent = r.text;
  $('heat-low').textContent = f(r.heat_low); $('heat-low-2').textContent = f(r.heat_low);
  $('heat-high').textContent = `${f(r.heat_high)}+`;
  const best = r.objects.filter((o) => o.relevance >= r.heat_low).slice(0, 3);
  // A live search's objects carry their boxes; a version's are the version's objects.
  view.outlineTop(best.map((o) => (r.live ? box3(o) : view.objects.find((x) => x.key === o.key))).filter(Boolean));
  $('heat-help').textContent = `Coloured: the surface that matches “${r.text}” clearly better than this room's typical surface, `
    + `from relevance ${f(r.heat_low)} (blue) to ${f(r.heat_high)} and above (red); grey is below ${f(r.heat_low)}. `
    + 'Relevance runs from 0 (typical) to 1 (3 standard deviations above typical). '
    + 'Each object\'s score is its mean match in standard deviations above typical'
    + (best.length ? `; the best ${best.length} are outlined and numbered in the view.` : '; none stands out clearly.');
}

function renderResults() {
  const ol = $('results');
  $('search-clear').hidden = !state.search;
  if (state.search !== heatShown) renderHeat();
  if (!state.search) { ol.replaceChildren(); return; }
  const top = Math.max(...state.search.objects.map((r) => r.relevance), 1e-6);
  ol.replaceChildren(...state.search.objects.map((r, i) => {
    const li = document.createElement('li');
    li.className = 'item' + (state.selection.includes(r.key) ? ' selected' : '');
    li.dataset.key = r.key;
    li.innerHTML = `<span>${i + 1}.</span><span class="label"></span><span class="tag"></span><span class="score"><span class="bar"></span> ${r.score.toFixed(3)}</span>`;
    li.querySelector('.label').textContent = r.label;
    li.querySelector('.tag').textContent = r.class_name;
    li.querySelector('.bar').style.width = `${Math.round(40 * r.relevance / top)}px`;
    li.onclick = (e) => (state.search.live ? view.flyTo(box3(r)) : flyAndSelect(r.key, e.shiftKey));
    return li;
  }));
}

function flyAndSelect(key, add) {
  const o = view.objects.find((x) => x.key === key);
  if (o) view.flyTo(o);
  return select(key, add);
}

// Actions -------------------------------------------------------------------------------------
async function act(label, rel, body, done) {
  await task(label, async () => {
    const res = await api(`${vbase()}/objects${rel}`, { method: 'POST', body });
    if (rel !== '/undo' && res.label) { state.mine.push({ where: vbase(), id: res.label.id }); saveMine(); }
    await loadObjects();
    if (state.color === 'object' && !state.search) await loadMesh();
    if (state.search && !state.search.live) await refreshSearchList();
    const keep = state.selection.filter((k) => state.objects.has(k) && !state.objects.get(k).merged_into);
    await select(null); for (const k of keep) await select(k, true);
    say(done(res));
  });
}
async function refreshSearchList() {
  state.search = await api(`${vbase()}/search?text=${encodeURIComponent(state.search.text)}&top_k=20`);
  renderResults();
}
const one = () => state.selection[0];
$('rename').onclick = () => {
  const name = $('rename-text').value.trim();
  if (!name) { say('Type a name first.', 'info'); return; }
  act('Renaming', `/${path(one())}/rename`, { name }, (r) => { $('rename-text').value = ''; return `${r.object.key} is now “${r.object.name}” and remembered: it will be looked for in later versions (Undo reverts both).`; });
};
$('rename-text').addEventListener('keydown', (e) => { if (e.key === 'Enter') $('rename').click(); });
$('remember').onclick = () => act('Remembering', `/${path(one())}/remember`, undefined, (r) => `Remembered ${r.object.name ?? r.object.key}: it will be looked for in later versions.`);
$('forget').onclick = () => act('Forgetting', `/${path(one())}/forget`, undefined, (r) => `Forgot ${r.object.name ?? r.object.key}.`);
$('merge').onclick = () => act('Merging', '/merge', { keys: state.selection }, (r) => `Merged ${r.label.payload.keys.length} objects into ${r.object.key}.`);
$('undo').onclick = () => {
  // Only this page's own actions: another client's last action is not ours to undo.
  const i = state.mine.map((a) => a.where).lastIndexOf(vbase());
  if (i < 0) { say('Nothing of yours to undo on this version.', 'info'); return; }
  const [{ id }] = state.mine.splice(i, 1);
  saveMine();
  act('Undoing', '/undo', { label_id: id }, (r) => `Undid “${r.label.action}” (action ${r.label.id}).`);
};

// Learning and jobs ---------------------------------------------------------------------------
$('learn').onclick = () => task('Starting to learn', async () => {
  const job = await api(`${base()}/learn`, { method: 'POST', body: {} });
  say('Learning started: the progress bar follows it.', 'info');
  follow(job, $('learn-progress'), $('learn-status'));
});

async function follow(job, bar, label) {
  bar.hidden = false; bar.value = job.progress;
  try {
    for await (const { event, data } of events(`/jobs/${path(job.id)}/events`)) {
      if (event === 'error') throw new ApiError(404, data.error, data.detail);
      bar.value = data.progress;
      label.textContent = `${data.stage} · ${Math.round(100 * data.progress)} %`;
      if (data.finished) {
        if (data.state === 'done') { say(`Job ${data.kind} done.`); label.textContent = 'done'; }
        else { say(`Job ${data.kind} ${data.state}: ${data.error ?? ''}`, 'error'); label.textContent = data.state; }
        break;
      }
    }
  } catch (e) { fail(e); } finally { bar.hidden = true; pollJobs(); }
}

let jobTimer = null;
const seenDone = new Set();
async function pollJobs() {
  clearTimeout(jobTimer);
  if (!state.space) return;
  let active = false;
  try {
    const { data } = await api(`/jobs?space=${encodeURIComponent(state.space)}`);
    active = data.some((j) => !j.finished);
    renderJobs(data);
    const fresh = data.filter((j) => j.finished && j.state === 'done' && j.kind === 'process' && !seenDone.has(j.id));
    const first = seenDone.size === 0 && !jobsLoaded;
    for (const j of data) if (j.finished) seenDone.add(j.id);
    jobsLoaded = true;
    if (fresh.length && !first) { say('New version processed.'); await loadVersions(); }
    else if (fresh.length && first && !state.versions.length) await loadVersions();
  } catch (e) { if (!(e instanceof ApiError && e.status === 401)) fail(e); }
  jobTimer = setTimeout(pollJobs, active ? 1000 : 8000);
}
let jobsLoaded = false;

function renderJobs(jobs) {
  const recent = jobs.slice(-8).reverse();
  if (!recent.length) { $('jobs').innerHTML = '<li class="muted">none</li>'; return; }
  $('jobs').replaceChildren(...recent.map((j) => {
    const li = document.createElement('li');
    li.className = `job ${j.state}`;
    li.title = j.error ?? '';
    li.innerHTML = `<span class="kind"></span><progress max="1"></progress><span class="state"></span>`;
    li.querySelector('.kind').textContent = j.kind;
    li.querySelector('progress').value = j.progress;
    li.querySelector('.state').textContent = j.finished ? (j.error ? `${j.state}: ${j.error}` : j.state) : `${j.stage} ${Math.round(100 * j.progress)}%`;
    return li;
  }));
}

// Diff ----------------------------------------------------------------------------------------
$('diff-go').onclick = () => showDiff($('diff-base').value, $('diff-version').value);
$('diff-exit').onclick = () => task('Closing the diff', () => exitDiff(true));

async function exitDiff(reload) {
  if (!state.diff) return;
  state.diff = null; view.clearOverlays(); renderDiff();
  if (reload) await loadMesh();
}

async function showDiff(b, v) {
  if (!b || !v) return;
  if (b === v) { say('Pick two different versions to compare.', 'info'); return; }
  await task(`Comparing ${b} and ${v}`, async () => {
    const q = `base=${encodeURIComponent(b)}&version=${encodeURIComponent(v)}`;
    const diff = await api(`${base()}/diff?${q}`);
    // The objects found keep what the user taught on the base: names, merges, labels.
    const carried = await api(`${base()}/diff/carry-over?${q}`, { method: 'POST' });
    const kept = carried.added.filter((l) => l.action === 'remember').length;
    if (kept) say(`${kept} object${kept === 1 ? '' : 's'} of ${v} keep their names and labels from ${b}.`, 'info');
    const [old, now] = await Promise.all([b, v].map((x) => api(`${vbase(x)}/objects`).then((r) => new Map(r.data.map((o) => [o.key, o])))));
    state.search = null; live.search(null); renderResults();
    state.diff = { ...diff, data: diffEntries(diff), base: b, version: v, old, now };
    if (state.version !== v) { state.version = v; $('version').value = v; await loadObjects(); }
    await loadMesh();
    await drawDiff();
    renderDiff();
  });
}

// One row per remembered object (key: its key in the later version, base_key: in the base)
// and per new object, from the server's diff (objects / new).
function diffEntries(diff) {
  const rows = diff.objects.map((o) => ({ state: o.state, key: o.matched, base_key: o.key, name: o.name, label: o.label, distance_m: o.distance_m }));
  for (const n of diff.new) rows.push({ state: 'new', key: n.key, base_key: null, name: null, label: null });
  return rows;
}

async function drawDiff() {
  view.clearOverlays();
  const d = state.diff;
  for (const e of d.data) {
    const o = e.key && d.now.get(e.key), was = e.base_key && d.old.get(e.base_key);
    if (e.state === 'unchanged' && o) view.addBox(box3(o).box3, COLORS.unchanged);
    else if (e.state === 'moved' && o) {
      view.addBox(box3(o).box3, COLORS.moved);
      if (was) view.addArrow(was.centroid, o.centroid, COLORS.moved);
    } else if (e.state === 'new' && o) view.addPin(box3(o), COLORS.new);
    else if (e.state === 'missing' && was) {
      try { await view.addContour(await bytes(`${vbase(d.base)}/objects/${path(e.base_key)}/mesh`), COLORS.missing); }
      catch { view.addBox(box3(was).box3, COLORS.missing); }
    }
  }
}

function renderDiff() {
  const d = state.diff;
  $('diff-exit').hidden = !d; $('diff-legend').hidden = !d;
  if (!d) { $('diff-list').replaceChildren(); return; }
  const order = { missing: 0, moved: 1, new: 2, unchanged: 3, untrained: 4 };
  const rows = [...d.data].sort((a, b) => order[a.state] - order[b.state]);
  if (!rows.length) { $('diff-list').innerHTML = '<li class="muted">no remembered objects to compare: remember some first</li>'; return; }
  $('diff-list').replaceChildren(...rows.map((e) => {
    const li = document.createElement('li');
    li.className = 'item';
    li.dataset.state = e.state;
    const o = (e.key && d.now.get(e.key)) || (e.base_key && d.old.get(e.base_key));
    li.innerHTML = `<span class="dot ${e.state}"></span><span class="label"></span><span class="score"></span>`;
    li.querySelector('.label').textContent = e.name ?? o?.name ?? o?.class_name ?? e.key ?? e.base_key;
    li.querySelector('.score').textContent = e.state === 'moved' ? `moved ${Math.round(100 * e.distance_m)} cm` : e.state;
    li.onclick = () => { if (o) view.flyTo(box3(o)); if (e.key && state.objects.has(e.key)) select(e.key); };
    return li;
  }));
}

// Controls ------------------------------------------------------------------------------------
$('space').onchange = (e) => task('Opening the space', () => { state.version = null; return selectSpace(e.target.value); });
$('version').onchange = (e) => task('Opening the version', () => selectVersion(e.target.value));
$('color').onchange = (e) => task('Colouring', async () => { state.color = e.target.value; state.search = null; live.search(null); renderResults(); renderSelection(); await loadMesh(); });
$('up').onchange = (e) => view.setUp(e.target.value);
$('change-token').onclick = () => { token.clear(); askToken().then(start); };
View.arSupported().then((ok) => {
  $('ar').hidden = !ok;
  $('ar').onclick = () => view.enterAR().catch(fail);
});

async function start() {
  if (!token.get()) await askToken();
  await task('Loading', loadSpaces);
  document.body.dataset.ready = 'yes';
}
start();
