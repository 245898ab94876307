// The dashboard's script: renders /api/status, /api/rounds, /api/sites every few seconds and follows
// /api/events (server-sent events) for statuses, results and the live swab's telemetry.
'use strict';

const $ = (s) => document.querySelector(s);
const esc = (v) => String(v ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
const time = (ms) => (ms ? new Date(ms).toLocaleString() : '');
const PAD = 16;
const WINDOW = 600; // samples in the live plots: 12 s at 50 Hz

function say(text, error) {
  const m = $('#message');
  m.textContent = text;
  m.className = error ? 'err' : '';
}

async function api(path, options) {
  const r = await fetch(path, Object.assign({ credentials: 'same-origin', headers: { 'Content-Type': 'application/json' } }, options));
  if (r.status === 401) { location.href = '/login'; throw new Error('logged out'); }
  const reply = await r.json().catch(() => null);
  if (!reply) throw new Error(`${path}: ${r.status} ${r.statusText}`);
  if (reply.status !== 'ok') throw new Error(reply.error);
  return reply.body;
}

function stateOf(s) {
  if (!s) return ['offline', '', '', '', ''];
  const st = s.state;
  if (st.state === 'busy') return ['busy', `${st.task.task_id}#${st.task.attempt}`, '', '', ''];
  if (st.state === 'faulted') return ['faulted', st.task ? st.task.task_id : '', st.fault, time(st.since_ms), st.next_step || ''];
  return ['idle', '', '', '', ''];
}

function renderFleet(status) {
  const rows = status.cells.map((c) => {
    const [state, task, fault, since, next] = stateOf(c.last_status);
    const s = c.last_status;
    const bundle = s && s.bundle ? `${s.bundle.tool_type} v${s.bundle.version}` : '';
    const queue = s ? `${s.queue_len}/${s.queue_capacity}` : '';
    const cls = c.live ? state : 'offline';
    return `<tr class="${cls}" data-cell="${esc(c.plant)}/${esc(c.cell)}"><td>${esc(c.plant)}</td><td>${esc(c.cell)}</td>` +
      `<td>${c.live ? esc(state) : 'offline'}</td><td>${esc(task)}</td><td>${esc(bundle)}</td><td>${esc(queue)}</td>` +
      `<td>${esc(fault)}</td><td>${esc(since)}</td><td>${esc(next)}</td></tr>`;
  });
  $('#fleet tbody').innerHTML = rows.join('');
  const sel = $('#live-cell');
  for (const c of status.cells) {
    const id = `${c.plant}/${c.cell}`;
    if (![...sel.options].some((o) => o.value === id)) sel.add(new Option(id, id));
  }
  if (!$('#dispatch-plants').value) {
    $('#dispatch-plants').value = [...new Set(status.cells.map((c) => c.plant))].join(',');
  }
  $('#rollouts tbody').innerHTML = status.rollouts.map((r) =>
    `<tr><td>${esc(r.tool_type)}</td><td>${r.version}</td><td>${r.from_version}</td><td>${esc(r.state)}</td>` +
    `<td>${esc(r.canary.plant)}/${esc(r.canary.cell)}</td><td>${r.baseline_rmse_n?.toFixed(3) ?? ''}</td>` +
    `<td>${r.canary_rmse_n?.toFixed(3) ?? ''}</td><td>${r.canary_results}</td><td>${esc(r.note)}</td></tr>`).join('');
}

function renderRounds(reply) {
  $('#rounds tbody').innerHTML = reply.rounds.map((r) => {
    const finished = ['done', 'incomplete', 'cancelled'].reduce((n, k) => n + (r.states[k] || 0), 0);
    const states = Object.entries(r.states).map(([k, v]) => `${esc(k)} ${v}`).join(', ');
    const cancel = r.cancelled ? '' : `<button class="cancel" data-round="${esc(r.round_id)}">Cancel</button>`;
    return `<tr data-round="${esc(r.round_id)}"><td><a href="#" class="show" data-round="${esc(r.round_id)}">${esc(r.round_id)}</a></td>` +
      `<td>${time(r.created_ms)}</td><td>${finished}/${r.tasks}</td><td>${states}</td>` +
      `<td>${r.cancelled ? esc(r.cancelled.reason) + ' ' + time(r.cancelled.at_ms) : ''}</td><td>${cancel}</td></tr>`;
  }).join('');
}

let shownRound = null;
async function showRound(id) {
  shownRound = id;
  const d = await api(`/api/rounds/${encodeURIComponent(id)}`);
  $('#round-detail').innerHTML = `<h3>Round ${esc(id)}</h3><table id="round-tasks"><tr><th>task</th><th>plant</th><th>site</th><th>state</th><th>attempts</th><th>cell</th><th>result</th></tr>` +
    d.tasks.map((t) => {
      const r = t.result ? t.result.report : null;
      const res = r ? (r.outcome.outcome === 'complete' ? `complete, RMSE ${r.metrics.force_rmse_n.toFixed(3)} N, coverage ${r.metrics.coverage_pct.toFixed(1)} %` : `${r.outcome.outcome}: ${r.outcome.reason}`) : '';
      return `<tr data-task="${esc(t.task_id)}"><td>${esc(t.task_id)}</td><td>${esc(t.plant)}</td><td>${esc(t.site_id)}</td><td>${esc(t.state)}</td><td>${t.attempts}</td><td>${esc(t.cell)}</td><td>${esc(res)}</td></tr>`;
    }).join('') + '</table>';
}

function renderSites(list) {
  const byPlant = {};
  for (const s of list) (byPlant[s.plant] ||= []).push(s);
  $('#sites').innerHTML = Object.entries(byPlant).map(([plant, sites]) => {
    sites.sort((a, b) => a.site.zone - b.site.zone || a.site.id.localeCompare(b.site.id));
    return `<h3>${esc(plant)}</h3><table><tr><th>zone</th><th>site</th><th>location</th><th>swabs</th><th>last</th><th>force RMSE history (newest first), N</th></tr>` +
      sites.map((s) => {
        const last = s.results[0];
        const hist = s.results.map((r) => r.report.metrics ? r.report.metrics.force_rmse_n.toFixed(2) : r.report.outcome.outcome).join(' ');
        return `<tr><td>${s.site.zone}</td><td>${esc(s.site.id)}</td><td>${esc(s.site.location)}</td><td>${s.results.length}</td>` +
          `<td>${last ? time(last.received_at_ms) : ''}</td><td>${esc(hist)}</td></tr>`;
      }).join('') + '</table>';
  }).join('');
}

async function refresh() {
  try {
    renderFleet(await api('/api/status'));
    renderRounds(await api('/api/rounds'));
    renderSites(await api('/api/sites'));
    if (shownRound) await showRound(shownRound);
  } catch (e) {
    say(e.message, true);
  }
}

// The live swab: the samples of one task attempt, plotted as they arrive.
const live = { key: null, samples: [], count: 0, lost: 0, lastSeq: null, pad: null };

function plot(canvas, series, colours) {
  const c = canvas.getContext('2d');
  const w = canvas.width, h = canvas.height;
  c.clearRect(0, 0, w, h);
  const all = series.flat().filter((v) => v !== null && Number.isFinite(v));
  if (all.length === 0) return;
  let lo = Math.min(...all), hi = Math.max(...all);
  if (hi - lo < 1e-9) { lo -= 1; hi += 1; }
  c.fillStyle = '#666';
  c.font = '10px sans-serif';
  c.fillText(hi.toFixed(2), 2, 10);
  c.fillText(lo.toFixed(2), 2, h - 2);
  series.forEach((s, k) => {
    c.strokeStyle = colours[k];
    c.beginPath();
    let pen = false;
    s.forEach((v, i) => {
      if (v === null || !Number.isFinite(v)) { pen = false; return; }
      const x = (i / Math.max(1, WINDOW - 1)) * w, y = h - ((v - lo) / (hi - lo)) * (h - 4) - 2;
      if (pen) c.lineTo(x, y); else c.moveTo(x, y);
      pen = true;
    });
    c.stroke();
  });
}

function drawPad(pad) {
  const canvas = $('#pad');
  const c = canvas.getContext('2d');
  const cell = canvas.width / PAD;
  const max = Math.max(1e-6, ...pad);
  for (let r = 0; r < PAD; r++) {
    for (let k = 0; k < PAD; k++) {
      const v = pad[r * PAD + k] / max;
      // White (no pressure) to dark red (the frame's maximum).
      c.fillStyle = `rgb(${255 - 115 * v},${255 - 255 * v},${255 - 255 * v})`;
      c.fillRect(k * cell, (PAD - 1 - r) * cell, cell, cell);
    }
  }
  $('#pad-scale').textContent = `to ${max.toFixed(2)}`;
}

function onTelemetry(t) {
  const chosen = $('#live-cell').value;
  const cell = `${t.plant}/${t.cell}`;
  if (chosen && chosen !== cell) return;
  const key = `${cell} ${t.task.task_id}#${t.task.attempt}`;
  if (key !== live.key) {
    if (!chosen && live.key && live.lastAt && Date.now() - live.lastAt < 2000 && !live.key.startsWith(cell + ' ')) return;
    Object.assign(live, { key, samples: [], count: 0, lost: 0, lastSeq: null });
  }
  if (live.lastSeq !== null && t.seq > live.lastSeq + 1) live.lost += t.seq - live.lastSeq - 1;
  live.lastSeq = t.seq;
  live.lastAt = Date.now();
  live.count += 1;
  live.samples.push(t);
  if (live.samples.length > WINDOW) live.samples.shift();
  $('#live-task').textContent = `${cell} ${t.task.task_id}#${t.task.attempt}`;
  $('#live-t').textContent = t.t_s.toFixed(2);
  $('#live-phase').textContent = t.phase;
  $('#live-count').textContent = live.count;
  $('#live-lost').textContent = live.lost;
  if (t.pad_n) drawPad(t.pad_n);
  scheduleDraw();
}

let drawPending = false;
function scheduleDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => {
    drawPending = false;
    const s = live.samples;
    plot($('#plot-force'), [s.map((x) => x.force_ref_n), s.map((x) => x.force_n)], ['#999', '#1f5fbf']);
    plot($('#plot-roll'), [s.map((x) => x.roll_rad)], ['#2a8a2a']);
    plot($('#plot-centroid'), [s.map((x) => x.centroid_error_mm)], ['#b05a00']);
  });
}

function follow() {
  const es = new EventSource('/api/events');
  es.onopen = () => { $('#stream').textContent = 'live stream: connected'; };
  es.onerror = () => { $('#stream').textContent = 'live stream: reconnecting'; };
  es.addEventListener('telemetry', (e) => onTelemetry(JSON.parse(e.data)));
  let pending = null;
  const soon = () => { if (!pending) pending = setTimeout(() => { pending = null; refresh(); }, 300); };
  es.addEventListener('status', soon);
  es.addEventListener('result', soon);
}

$('#dispatch-submit').addEventListener('click', async () => {
  const zone = $('#dispatch-zone').value;
  const body = {
    round_id: $('#dispatch-round-id').value.trim() || null,
    plants: $('#dispatch-plants').value.split(',').map((p) => p.trim()).filter((p) => p),
    tool_type: $('#dispatch-tool').value.trim(),
    target_force_n: Number($('#dispatch-force').value),
    zone: zone ? Number(zone) : null,
  };
  try {
    const r = await api('/api/rounds', { method: 'POST', body: JSON.stringify(body) });
    say(`round ${r.round_id} dispatched: ${r.tasks} swabs`);
    refresh();
  } catch (e) {
    say(`dispatch refused: ${e.message}`, true);
  }
});

document.addEventListener('click', async (e) => {
  const t = e.target;
  if (t.matches('button.cancel')) {
    const id = t.dataset.round;
    try {
      const r = await api(`/api/rounds/${encodeURIComponent(id)}/cancel`, { method: 'POST', body: JSON.stringify({ reason: $('#cancel-reason').value }) });
      say(`round ${id} cancelled (${r.rounds[0].states.cancelled || 0} tasks withdrawn)`);
      refresh();
    } catch (err) {
      say(`cancel refused: ${err.message}`, true);
    }
  } else if (t.matches('a.show')) {
    e.preventDefault();
    showRound(t.dataset.round).catch((err) => say(err.message, true));
  }
});

refresh();
setInterval(refresh, 5000);
follow();
