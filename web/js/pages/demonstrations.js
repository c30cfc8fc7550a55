// Demonstrations: record one (the arm in manual mode; on the simulator the simulated expert's hand
// guides it up the spine), stop it early, list them with their CSVs, and learn an impedance profile
// from a selection.
import { api, urls } from '../api.js';
import { el, errorBanner, field, fmt, setTitle, showFieldErrors, stateBadge } from '../ui.js';

export async function render(view, _params, ctx) {
  setTitle('Demonstrations');
  const canWrite = !!(ctx.me && ctx.me.role);
  view.append(el('h1', 'Demonstrations'),
    el('p', 'A demonstration is a stroke up the spine guided by hand with the arm in manual mode (gravity compensated), ' +
      'its probe pose and sensed force recorded every 0.05 s. On the simulator, the simulated expert\u2019s hand guides it; ' +
      'their spread is wider over the bony thoracic region than over the soft lumbar one. A profile learned from several ' +
      'gives the stiffness along the back.'));

  const timers = new Set();
  let ws = null;
  const later = (fn, ms) => { const t = setTimeout(() => { timers.delete(t); fn(); }, ms); timers.add(t); };

  // Recording.
  const length = el('input', { name: 'length_mm', type: 'number', min: '10', max: '400', step: '10', value: '100' });
  const speed = el('input', { name: 'speed_mm_s', type: 'number', min: '1', max: '50', step: '1', value: '10' });
  const force = el('input', { name: 'force_n', type: 'number', min: '3', max: '20', step: '0.5', placeholder: '10' });
  const seed = el('input', { name: 'seed', type: 'number', min: '0', step: '1', placeholder: 'the demonstration\u2019s id' });
  const recordBtn = el('button.primary#record', { type: 'submit' }, 'Record');
  const stopBtn = el('button.danger#stop', { type: 'button', hidden: true }, 'Stop');
  const status = el('div#record-status', { 'aria-live': 'polite' });
  const msg = el('div', { 'aria-live': 'assertive' });
  const form = el('form.panel#record-form', { 'aria-labelledby': 'rec-h' },
    el('h2#rec-h', 'Record a demonstration'),
    el('p.small.muted', 'The probe goes to 5 mm above the skin over L5, the arm switches to manual mode, and the stroke is recorded ' +
      'until its end or Stop (what was recorded is kept). Not during a scan.'),
    msg,
    el('div.form-grid',
      field('Length (mm)', length, 'From L5 up the spine.'),
      field('Pace (mm/s)', speed),
      field('Force (N)', force, 'Empty: 10 N.'),
      field('Seed', seed, 'What the simulated expert means to do.')),
    el('div.row', recordBtn, stopBtn),
    status);
  if (!canWrite) {
    for (const i of form.querySelectorAll('input, button')) i.disabled = true;
    msg.append(el('p.small.muted', 'Recording needs an operator\u2019s or an administrator\u2019s account.'));
  }

  let recording = null; // the demonstration being recorded
  function watchLive() {
    if (ws) return;
    let manualFrom = null, lastShown = 0;
    ws = new WebSocket(urls.robotLive());
    ws.onmessage = (ev) => {
      if (typeof ev.data !== 'string') return;
      const m = JSON.parse(ev.data);
      if (m.type !== 'sample' || !recording) return;
      if (m.activity === 'demonstrate' && manualFrom === null) manualFrom = m.t;
      const now = performance.now();
      if (now - lastShown < 400) return;
      lastShown = now;
      const what = m.activity === 'demonstrate'
        ? `manual mode for ${fmt.n(m.t - manualFrom, 1)} s, sensed force ${fmt.n(m.force_measured_n, 1)} N`
        : m.activity === 'transit' ? 'bringing the probe to the start over L5' : m.activity;
      status.replaceChildren(el('p', el('strong', `Recording demonstration #${recording.id}: `), el('span#live-activity', what)));
    };
    ws.onerror = () => {};
  }
  function stopLive() { if (ws) { ws.onmessage = null; ws.close(); ws = null; } }

  function showRecording(d) {
    recording = d;
    recordBtn.disabled = true;
    stopBtn.hidden = false;
    stopBtn.disabled = false;
    status.replaceChildren(el('p', el('strong', `Recording demonstration #${d.id}`), ' \u2026'));
    watchLive();
    poll();
  }

  function ended(d) {
    recording = null;
    stopLive();
    recordBtn.disabled = !canWrite;
    stopBtn.hidden = true;
    const ok = d.state === 'recorded';
    status.replaceChildren(el(`div.banner.${ok ? 'ok' : 'warn'}#record-ended`, { role: 'status' },
      el('strong', `Demonstration #${d.id} ${d.state}`),
      el('span', ` ${d.samples} samples over ${fmt.n(d.duration_s, 1)} s (${d.outcome || 'ended'}: ${d.reason || ''}).`)));
    loadList();
  }

  async function poll() {
    if (!recording || !view.isConnected) return;
    try {
      const d = await api.demonstration(recording.id);
      if (d.state !== 'recording') { ended(d); return; }
    } catch (err) {
      status.replaceChildren(errorBanner('The recording could not be followed', err));
    }
    later(poll, 700);
  }

  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    msg.replaceChildren();
    showFieldErrors(form, null);
    const body = { length_mm: Number(length.value), speed_mm_s: Number(speed.value) };
    if (force.value !== '') body.force_n = Number(force.value);
    if (seed.value !== '') body.seed = Number(seed.value);
    recordBtn.disabled = true;
    try {
      const d = await api.recordDemonstration(body);
      showRecording(d);
      stopBtn.focus();
    } catch (err) {
      recordBtn.disabled = false;
      if (!showFieldErrors(form, err)) msg.append(errorBanner('The recording did not start', err));
    }
  });
  stopBtn.addEventListener('click', async () => {
    if (!recording) return;
    stopBtn.disabled = true;
    try {
      const d = await api.stopDemonstration(recording.id);
      if (d.state !== 'recording') ended(d);
    } catch (err) {
      stopBtn.disabled = false;
      msg.append(errorBanner('The recording was not stopped', err));
    }
    recordBtn.focus();
  });

  // The list, and learning from a selection.
  const listBox = el('div#demo-list', el('p.muted', 'Loading…'));
  const name = el('input', { name: 'name', type: 'text', maxlength: '64', autocomplete: 'off' });
  const k = el('input', { name: 'k', type: 'number', min: '1', max: '10', step: '1', value: '4' });
  const learnBtn = el('button.primary#learn', { type: 'submit', disabled: true }, 'Learn a profile');
  const learnMsg = el('div', { 'aria-live': 'assertive' });
  const chosen = el('p.small#chosen', { 'aria-live': 'polite' }, 'No demonstration selected.');
  const learnForm = el('form.panel#learn-form', { 'aria-labelledby': 'learn-h' },
    el('h2#learn-h', 'Learn an impedance profile'),
    el('p.small.muted', 'From the recorded demonstrations selected in the list: dynamic time warping, one Gaussian mixture per quantity (EM), ' +
      'Gaussian mixture regression and the gain schedule, as ', el('code', 'spinesweep learn'), ' does.'),
    learnMsg,
    el('div.form-grid', field('Profile name', name), field('Components per mixture', k)),
    chosen,
    learnBtn);
  const selected = () => [...listBox.querySelectorAll('input[type=checkbox]:checked')].map((c) => Number(c.value));
  const updateChosen = () => {
    const ids = selected();
    chosen.textContent = ids.length ? `Selected: ${ids.map((i) => '#' + i).join(', ')}.` : 'No demonstration selected.';
    learnBtn.disabled = !canWrite || ids.length === 0;
  };
  listBox.addEventListener('change', updateChosen);
  learnForm.addEventListener('submit', async (e) => {
    e.preventDefault();
    learnMsg.replaceChildren();
    showFieldErrors(learnForm, null);
    const body = { name: name.value.trim(), demonstration_ids: selected(), k: Number(k.value) };
    learnBtn.disabled = true;
    learnBtn.textContent = 'Learning…';
    try {
      const p = await api.learnProfile(body);
      ctx.go(`#/profiles/${p.id}`);
    } catch (err) {
      showFieldErrors(learnForm, err);
      learnMsg.append(errorBanner('No profile was learned', err));
      learnBtn.disabled = false;
    } finally {
      learnBtn.textContent = 'Learn a profile';
    }
  });

  async function loadList() {
    const keep = new Set(selected());
    try {
      const res = await api.demonstrations({ per_page: 200 });
      if (!res.items.length) { listBox.replaceChildren(el('p.muted', 'None yet.')); updateChosen(); return; }
      listBox.replaceChildren(el('div.table-wrap', el('table',
        el('caption.small.muted', `${res.total} demonstration${res.total === 1 ? '' : 's'}, newest first. Select the recorded ones to learn from.`),
        el('thead', el('tr', ['Use', 'Demonstration', 'State', 'Samples', 'Duration', 'Stroke', 'Force (true)', 'Recorded by', 'When', 'Record'].map((h) => el('th', { scope: 'col' }, h)))),
        el('tbody', res.items.map((d) => el('tr',
          el('td', d.state === 'recorded'
            ? el('input', { type: 'checkbox', value: String(d.id), 'aria-label': `Use demonstration #${d.id}`, checked: keep.has(d.id) })
            : ''),
          el('td', `#${d.id}`),
          el('td', stateBadge(d.state), d.outcome && d.outcome !== 'completed' ? el('span.small.muted', ` ${d.outcome}`) : ''),
          el('td', String(d.samples)),
          el('td', d.duration_s === null ? '—' : `${fmt.n(d.duration_s, 1)} s`),
          el('td', d.figures && Number.isFinite(d.figures.reached_mm) ? `${fmt.n(d.figures.reached_mm, 0)} of ${fmt.n(d.length_mm, 0)} mm` : `${fmt.n(d.length_mm, 0)} mm`),
          el('td', d.figures && Number.isFinite(d.figures.force_true_mean_n) ? `${fmt.n(d.figures.force_true_mean_n, 1)} ± ${fmt.n(d.figures.force_true_std_n, 1)} N` : '—'),
          el('td', d.recorded_by),
          el('td', fmt.when(d.created_at)),
          el('td', d.state === 'recording' ? '—' : el('a', { href: urls.demonstrationCsv(d.id), download: `demonstration-${d.id}.csv` }, 'CSV'))))))));
      const live = res.items.find((d) => d.state === 'recording');
      if (live && !recording) showRecording(live);
    } catch (err) {
      listBox.replaceChildren(errorBanner('The demonstrations could not be listed', err));
    }
    updateChosen();
  }

  view.append(el('div.grid2', form, learnForm),
    el('section.panel.wide', { 'aria-labelledby': 'list-h' }, el('h2#list-h', 'Recorded'), listBox,
      el('p.small.muted', 'Each CSV download is recorded in the audit trail as an export. Learned: ', el('a', { href: '#/profiles' }, 'the impedance profiles'), '.')));
  await loadList();
  return () => { stopLive(); for (const t of timers) clearTimeout(t); timers.clear(); recording = null; };
}

