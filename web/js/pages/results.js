// A scan's results: its status and figures, the reconstruction (coronal image with the measured
// curves, or why there is none), downloads, the probe path, and the event log.
import { api, urls } from '../api.js';
import { endText } from '../faults.js';
import { el, errorBanner, fmt, setTitle, stateBadge } from '../ui.js';

export async function render(view, { id }, ctx) {
  setTitle(`Results of scan #${id}`);
  const scan = await api.scan(id);
  const patient = await api.patient(scan.patient_id).catch(() => null);
  view.append(el('div.row.spread',
    el('h1', `Results of scan #${id} `, stateBadge(scan.state)),
    el('div.row',
      patient ? el('a', { href: `#/patients/${patient.id}` }, `Patient ${patient.pseudonym}`) : null,
      scan.state === 'completed' ? el('a.button', { href: `#/scans/${id}/report` }, 'Report') : null,
      el('a.button', { href: `#/scans/${id}` }, scan.state === 'created' || scan.state === 'running' ? 'Live view' : 'Scan page'))));

  const transitions = await api.transitions(id).catch(() => []);
  const last = transitions[transitions.length - 1];
  const e = endText(scan.state, last && `${last.reason} (${last.actor}).`, scan.result?.faults?.[0]?.code ?? scan.result?.fault_code);
  if (e) view.append(el(`div.banner.${e.kind}`, el('strong', e.title), el('div', e.text)));
  else if (scan.state === 'created' || scan.state === 'running') {
    view.append(el('div.banner.info', el('strong', `The scan is ${scan.state}`), el('div', 'Results appear when it has ended.')));
  }

  const summary = el('section.panel', el('h2', 'Scan'),
    el('dl.kv',
      el('dt', 'Setpoint'), el('dd', `${fmt.n(scan.force_setpoint_n)} N` + (scan.force_override ? ` (override of ${fmt.n(scan.force_policy_n)} N: ${scan.override_reason || ''})` : ' (BMI policy)')),
      el('dt', 'BMI'), el('dd', fmt.n(scan.bmi)),
      el('dt', 'Speed'), el('dd', `${fmt.n(scan.speed_mm_s)} mm/s`),
      el('dt', 'Range'), el('dd', `from ${fmt.n(scan.start_mm, 0)} mm above L5, ${scan.length_mm ? fmt.n(scan.length_mm, 0) + ' mm' : 'to T1'}`),
      el('dt', 'Created'), el('dd', `${fmt.when(scan.created_at)} by ${scan.created_by}`),
      el('dt', 'Started'), el('dd', fmt.when(scan.started_at)),
      el('dt', 'Ended'), el('dd', fmt.when(scan.ended_at))));

  const figs = el('section.panel', el('h2', 'Figures reported by the control thread'), el('div#figures'));
  const showFigures = (result) => {
    const box = figs.querySelector('#figures');
    if (result && typeof result === 'object') {
      box.replaceChildren(el('dl.kv', flatten(result).map(([k, v]) => [el('dt.mono', k), el('dd', formatValue(v))])));
      return true;
    }
    box.replaceChildren(el('p.not-available', scan.state === 'created' || scan.state === 'running'
      ? 'Not available yet: the figures come when the scan ends.'
      : 'Not reported yet: the control thread sends them once the arm has stopped (this page looks again for a few seconds).'));
    return false;
  };
  if (!showFigures(scan.result) && !['created', 'running'].includes(scan.state)) {
    let tries = 0;
    const again = async () => {
      if (!figs.isConnected || tries++ > 8) return;
      const s = await api.scan(id).catch(() => null);
      if (s && showFigures(s.result)) return;
      setTimeout(again, 1500);
    };
    setTimeout(again, 1500);
  }

  const resultFiles = el('ul#result-files');
  const downloads = el('section.panel', el('h2', 'Downloads'),
    el('p.small.muted', 'Every download is recorded in the audit trail as an export.'),
    el('ul',
      el('li', el('a', { href: urls.telemetryCsv(id), download: `scan-${id}-telemetry.csv` }, 'Telemetry (CSV, 50 Hz)')),
      el('li', el('a', { href: urls.recordingMcap(id), download: `scan-${id}.mcap` }, 'Full recording (MCAP: every control tick and the frames; opens in Foxglove)')),
      el('li', el('a', { id: 'coronal-download', href: '#', hidden: true, download: `scan-${id}-path.png` }, 'Probe path and detections (PNG, drawn here)'))),
    resultFiles);

  const recon = el('section.panel', el('h2', 'Reconstruction'), el('p.muted', 'Loading…'));
  const coronal = el('section.panel', el('h2', 'Probe path and detections'), el('p.muted', 'Loading the frame records…'));
  const log = el('section.panel', el('h2', 'Event log'));
  log.append(el('table', el('thead', el('tr', ['When', 'From', 'To', 'Who', 'Why'].map((h) => el('th', { scope: 'col' }, h)))),
    el('tbody', transitions.map((t) => el('tr', el('td', fmt.when(t.at)), el('td', t.from_state || '—'), el('td', t.to_state), el('td', t.actor), el('td', t.reason))))));
  const audit = el('div');
  log.append(el('h3', 'Audit trail'), audit);

  const pacs = el('section.panel#pacs', el('h2', 'PACS'), el('p.muted', 'Loading…'));
  showPacs(id, pacs, scan.pacs);
  view.append(el('div.grid2', el('div.stack', summary, recon, pacs, figs, downloads), el('div.stack', coronal, log)));
  loadResults(id, recon, resultFiles, ['created', 'running'].includes(scan.state));

  api.audit({ target_kind: 'scan', target_id: id, per_page: 100 }).then((res) => {
    const items = res.items || [];
    if (!items.length) { audit.append(el('p.muted', 'No entry.')); return; }
    audit.append(el('table.audit', el('thead', el('tr', ['When', 'Who', 'Action', 'Details'].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', items.map((a) => el('tr', el('td', fmt.when(a.at)), el('td', `${a.actor_kind}:${a.actor_name}`), el('td', a.action),
        el('td.small.mono', a.detail || ''))))));
  }).catch((err) => {
    audit.append(el('p.small.muted', err.status === 403 ? 'The audit trail is for administrators; the state changes above are the scan\u2019s own record.' : 'The audit trail could not be read: ' + err.message));
  });

  loadCoronal(id, coronal);
}

async function loadCoronal(id, box) {
  const frames = [];
  try {
    for (let page = 1; page <= 50; page++) {
      const res = await api.frames(id, { page, per_page: 200 });
      frames.push(...res.items);
      if (frames.length >= res.total || !res.items.length) break;
    }
  } catch (err) {
    box.replaceChildren(el('h2', 'Probe path and detections'), errorBanner('The frame records could not be read', err));
    return;
  }
  box.replaceChildren(el('h2', 'Probe path and detections'));
  if (!frames.length) {
    box.append(el('p.not-available', 'Not available: this scan stored no ultrasound frame.'));
    return;
  }
  box.append(el('p.small.muted', 'From the frame records: the probe path (grey) and the detected spinous processes (gold: confident, hollow: not), ' +
    'each placed across the back from the probe position and the detection\u2019s lateral offset.'));
  const pts = frames.map((f) => {
    const p = f.position, q = f.quaternion;
    // Probe x axis (across the back) in the base frame, from the quaternion [w, x, y, z].
    const [w, x, y, z] = q;
    const ax = [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)];
    const sp = Number.isFinite(f.offset_m) ? [p[0] + ax[0] * f.offset_m, p[1] + ax[1] * f.offset_m, p[2] + ax[2] * f.offset_m] : null;
    return { p, sp, confident: f.confident };
  });
  const W = 520, m = 40;
  const ys = pts.flatMap((o) => [o.p[1], o.sp ? o.sp[1] : o.p[1]]), zs = pts.map((o) => o.p[2]);
  const zMin = Math.min(...zs) - 0.01, zMax = Math.max(...zs) + 0.01;
  const half = Math.max(0.04, ...ys.map(Math.abs)) * 1.2;
  const scale = Math.min((W - 2 * m) / (2 * half), (640 - 2 * m) / (zMax - zMin));
  const H = Math.round(Math.max(220, (zMax - zMin) * scale + 2 * m)); // equal scales, cropped to the data
  const c = el('canvas.coronal', { width: W, height: H, role: 'img', 'aria-label': 'Coronal view: probe path and detected spinous processes' });
  const g = c.getContext('2d');
  const X = (y) => W / 2 - y * scale; // seen from behind the patient: base −y to the right
  const Y = (z) => H - m - (z - zMin) * scale;
  g.fillStyle = '#fff'; g.fillRect(0, 0, W, H);
  g.strokeStyle = '#e3e8ee'; g.fillStyle = '#5b6676'; g.font = '12px system-ui, sans-serif';
  for (let mm = Math.ceil(zMin * 100) * 10; mm <= zMax * 1000; mm += 20) {
    g.beginPath(); g.moveTo(m, Y(mm / 1000)); g.lineTo(W - m, Y(mm / 1000)); g.stroke();
    g.fillText(`z ${mm} mm`, 4, Y(mm / 1000) - 2);
  }
  g.strokeStyle = '#b8c2ce'; g.beginPath(); g.moveTo(X(0), m / 2); g.lineTo(X(0), H - m / 2); g.stroke();
  g.strokeStyle = '#9aa6b5'; g.lineWidth = 2; g.beginPath();
  pts.forEach((o, i) => (i ? g.lineTo(X(o.p[1]), Y(o.p[2])) : g.moveTo(X(o.p[1]), Y(o.p[2]))));
  g.stroke();
  for (const o of pts) {
    if (!o.sp) continue;
    g.beginPath(); g.arc(X(o.sp[1]), Y(o.sp[2]), 3, 0, 2 * Math.PI);
    if (o.confident) { g.fillStyle = '#c99700'; g.fill(); } else { g.strokeStyle = '#c99700'; g.lineWidth = 1; g.stroke(); }
  }
  g.fillStyle = '#1b2330'; g.fillText(`${frames.length} frames · width ±${(half * 1000).toFixed(0)} mm`, m, 16);
  box.append(c);
  const dl = document.getElementById('coronal-download');
  if (dl) { dl.href = c.toDataURL('image/png'); dl.hidden = false; }
  const conf = pts.filter((o) => o.sp && o.confident).length;
  box.append(el('p.small', `${conf} of ${frames.length} frames with a confident detection.`));
  const strip = el('div.frames-strip', { 'aria-label': 'Some frames' });
  const step = Math.max(1, Math.floor(frames.length / 8));
  for (let i = 0; i < frames.length; i += step) {
    const f = frames[i];
    strip.append(el('a', { href: urls.framePng(id, f.index), target: '_blank', rel: 'noopener' },
      el('img', { src: urls.framePng(id, f.index), alt: `Frame ${f.index} at ${fmt.n(f.t, 1)} s`, loading: 'lazy' })));
  }
  box.append(el('h3', 'Frames'), strip);
}

/** The reconstruction's status: the annotated coronal image and the curves when ready, what it
 * waits for while pending (looked at again every 1.5 s for a minute), why there is none if failed. */
async function loadResults(id, box, files, scanRunning) {
  let tries = 0;
  const show = async () => {
    if (!box.isConnected) return;
    let r;
    try {
      r = await api.results(id);
    } catch (err) {
      box.replaceChildren(el('h2', 'Reconstruction'), errorBanner('The results could not be read', err));
      return;
    }
    if (r.status === 'pending') {
      box.replaceChildren(el('h2', 'Reconstruction'), el('p.not-available', scanRunning
        ? 'The volume is built while the scan runs; the coronal image and the curves come when it ends.'
        : 'Finishing the reconstruction…' + (r.reason ? ` (${r.reason})` : '')));
      if (tries++ < 40) setTimeout(show, 1500);
      return;
    }
    if (r.status === 'failed') {
      box.replaceChildren(el('h2', 'Reconstruction'), el('p.not-available', `No reconstruction: ${r.reason || 'the scan did not complete its sweep'}.`));
      return;
    }
    const curves = r.curves || [];
    box.replaceChildren(el('h2', 'Reconstruction'),
      curves.length
        ? el('table#curves',
          el('caption.small.muted', 'Measured on the spinous-process line: the angle between the tangents at the end vertebrae'),
          el('thead', el('tr', ['Curve', 'Apex', 'Angle', 'Convex side', 'End vertebrae'].map((h) => el('th', { scope: 'col' }, h)))),
          el('tbody', curves.map((c) => el('tr', el('td', c.kind), el('td', c.apex), el('td', `${fmt.n(c.angle_deg, 1)}°`), el('td', c.side),
            el('td', `${c.lower_end.level} – ${c.upper_end.level}`)))))
        : el('p', 'No curve of 5° or more.'),
      el('img.coronal-image', { src: urls.resultFile(id, 'coronal_annotated.png'), alt: 'Coronal image with the spinous-process line, the end-vertebra tangents and the angles' }),
      el('p.small.muted', `${r.frames} frames into ${(r.voxels || []).join(' × ')} voxels of ${fmt.n(r.voxel_mm, 1)} mm` +
        (r.ready_after_end_s != null ? `; ready ${fmt.n(r.ready_after_end_s, 2)} s after the scan ended.` : '.')));
    files.replaceChildren(
      el('li', el('a', { href: urls.resultFile(id, 'coronal.png'), download: `scan-${id}-coronal.png` }, 'Coronal image (PNG)')),
      el('li', el('a', { href: urls.resultFile(id, 'coronal_annotated.png'), download: `scan-${id}-coronal-annotated.png` }, 'Coronal image with the curves (PNG)')),
      el('li', el('a', { href: urls.resultFile(id, 'coronal.dcm'), download: `scan-${id}-coronal.dcm` }, 'Coronal image (DICOM Secondary Capture)')),
      el('li', el('a', { href: urls.resultFile(id, 'volume.mha'), download: `scan-${id}-volume.mha` }, 'Volume (MetaImage, opens in 3D Slicer)')));
  };
  show();
}

const PACS_TEXT = {
  disabled: 'No PACS is configured: results stay on this server.',
  queued: 'Queued for the PACS.',
  sent: 'Stored in the PACS: the coronal image, the annotated image and the structured report.',
  failed: 'Not stored in the PACS.',
};

/** Where the results stand with the PACS, looked at again while queued; a resend when it failed
 * or was sent (operators). */
function showPacs(id, box, status) {
  const draw = (st) => {
    box.replaceChildren(el('h2', 'PACS'));
    if (!st) {
      box.append(el('p.not-available', 'Nothing to send yet: the results go to the PACS when they are ready.'));
      return;
    }
    box.append(el('p', el('span.badge', { dataset: { pacs: st.state } }, st.state), ' ', PACS_TEXT[st.state] || ''),
      st.attempts ? el('p.small.muted', `${st.attempts} attempt${st.attempts === 1 ? '' : 's'}.`) : null,
      st.last_error ? el('p.small', el('strong', 'Last error: '), el('span.mono', st.last_error)) : null);
    if (st.state === 'failed' || st.state === 'sent') {
      const btn = el('button', { type: 'button', id: 'pacs-resend' }, 'Send to the PACS again');
      btn.addEventListener('click', async () => {
        btn.disabled = true;
        try { draw(await api.pacsResend(id)); poll(); } catch (err) { box.append(errorBanner('The resend was refused', err)); btn.disabled = false; }
      });
      box.append(btn);
    }
  };
  let tries = 0;
  const poll = () => setTimeout(async () => {
    if (!box.isConnected || tries++ > 60) return;
    const s = await api.scan(id).catch(() => null);
    if (s) draw(s.pacs);
    if (!s || !s.pacs || s.pacs.state === 'queued') poll();
  }, 2000);
  draw(status);
  if (!status || status.state === 'queued') poll();
}

function flatten(o, prefix = '') {
  const out = [];
  for (const [k, v] of Object.entries(o)) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (v && typeof v === 'object' && !Array.isArray(v)) out.push(...flatten(v, key));
    else out.push([key, v]);
  }
  return out;
}

function formatValue(v) {
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toPrecision(4);
  if (Array.isArray(v)) return v.length > 8 ? `[${v.length} values]` : JSON.stringify(v);
  return String(v);
}
