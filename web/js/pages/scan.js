// The scan page: pre-scan checklist and Start, the live 3D view, force and lateral-offset plots,
// the ultrasound image with the detected spinous process, progress, Abort (button, Esc, Space)
// and fault banners.
import { api, urls } from '../api.js';
import { ACTIVITY, SAFE_STATE, endText, faultText } from '../faults.js';
import { LiveSocket } from '../live.js';
import { StripChart } from '../plot.js';
import { el, errorBanner, fmt, setTitle, stateBadge, toast } from '../ui.js';

/** The simulated probe's image geometry (control::ultrasound::ProbeGeometry defaults). */
const APERTURE_M = 0.08;

export async function render(view, { id }, ctx) {
  setTitle(`Scan #${id}`);
  view.classList.add('scan-page');
  let scan = await api.scan(id);
  const [patient, clinic] = await Promise.all([
    api.patient(scan.patient_id).catch(() => null),
    api.clinic().catch(() => null),
  ]);
  // How the patient is placed comes from the configuration ([server] patient_position): the
  // shipped backs stand vertical before the robot.
  const position = clinic && clinic.patient_position === 'prone'
    ? 'Patient lying prone, back bare, still'
    : 'Patient standing facing away from the robot, back bare, still';

  // --- head -----------------------------------------------------------------------------------
  const badgeBox = el('span', stateBadge(scan.state));
  const banners = el('div.stack#banners', { 'aria-live': 'assertive' });
  const head = el('section.scan-head.stack',
    el('div.row.spread',
      el('h1', `Scan #${id}`, ' ', badgeBox),
      el('div.row',
        patient ? el('a', { href: `#/patients/${patient.id}` }, `Patient ${patient.pseudonym} · BMI ${fmt.n(patient.bmi)}`) : null,
        el('a.button', { href: `#/scans/${id}/results` }, 'Results'))),
    banners);

  // --- controls -------------------------------------------------------------------------------
  const checks = [
    ['gel', 'Gel applied along the spine'],
    ['positioned', position],
    ['setpoint', `Force setpoint confirmed: ${fmt.n(scan.force_setpoint_n)} N` +
      (scan.force_override ? ` (override of the policy's ${fmt.n(scan.force_policy_n)} N: ${scan.override_reason || ''})` : ' (BMI policy)')],
  ].map(([name, text]) => {
    const box = el('input', { type: 'checkbox', name: 'check-' + name });
    return { box, label: el('label', box, el('span', text)) };
  });
  const startBtn = el('button.primary.start#start', { type: 'button', disabled: true }, 'Start scan');
  const checklist = el('fieldset.checklist', { style: 'border:1px solid var(--line);border-radius:6px;margin:0' },
    el('legend', el('strong', 'Pre-scan checklist')),
    el('div.row', { style: 'align-items:center;gap:1.5rem' },
      el('div', checks.map((c) => c.label)),
      el('div', startBtn, el('div.small.muted', 'Enabled once every item is ticked.'))));
  const updateStart = () => { startBtn.disabled = !checks.every((c) => c.box.checked) || scan.state !== 'created' || starting; };
  checks.forEach((c) => c.box.addEventListener('change', updateStart));

  const abortBtn = el('button.abort#abort', { type: 'button', 'aria-keyshortcuts': 'Escape Space' }, 'ABORT');
  const progressBar = el('div', { style: 'width:0%' });
  const progress = el('div.progress', { role: 'progressbar', 'aria-valuemin': '0', 'aria-valuemax': '100', 'aria-valuenow': '0', 'aria-label': 'Sweep progress' }, progressBar);
  const progressText = el('div.small', { id: 'progress-text' }, 'Not started.');
  const figures = {
    activity: el('b#fig-activity', '—'), force: el('b#fig-force', '—'), ref: el('b#fig-ref', '—'),
    lateral: el('b#fig-lateral', '—'), t: el('b#fig-t', '—'),
  };
  const linkStatus = el('span.small.muted#link-status', 'live: not connected');
  const ctrl = el('section.scan-ctrl.panel.stack',
    el('div.ctrl-row',
      el('div.grow.stack',
        progress, progressText,
        el('div.live-figures',
          el('span', 'Activity ', figures.activity), el('span', 'Force ', figures.force, ' N'),
          el('span', 'Setpoint ', figures.ref, ' N'), el('span', 'Lateral ', figures.lateral, ' mm'),
          el('span', 't ', figures.t, ' s')),
        linkStatus),
      el('div.stack', { style: 'text-align:center' }, abortBtn,
        el('div.small.muted', 'or press ', el('span.kbd', 'Esc'), ' / ', el('span.kbd', 'Space'), ' while the scan runs'))),
    checklist);

  // --- 3D, plots, ultrasound ------------------------------------------------------------------
  const robotBox = el('div#robot-view', el('div.overlay', 'Drag to orbit, wheel to zoom (or focus and use the arrow keys). Skin: the configured back; blue band: planned range; red: probe path; dashed: the spine\u2019s straight line L5–T1.'));
  const viewCaption = el('div.small.muted#view-caption', 'Loading the robot description and the back…');
  const viewPanel = el('section.scan-view.panel', el('h2', 'Arm and back'), robotBox, viewCaption);
  const forceCanvas = el('canvas.plot#force-plot', { role: 'img', 'aria-label': 'Force against setpoint over the last 30 s' });
  const latCanvas = el('canvas.plot#lateral-plot', { role: 'img', 'aria-label': 'Lateral offset of the spinous process over the last 30 s' });
  const plots = el('section.scan-plots.panel.stack',
    el('div', el('h2', 'Force against setpoint'),
      el('div.legend', el('span', el('i', { style: 'background:#1f66c1' }), 'measured'), el('span', el('i', { style: 'background:#e07b00' }), 'setpoint')), forceCanvas),
    el('div', el('h2', 'Lateral offset of the spinous process'), latCanvas));
  const usCanvas = el('canvas#us', { width: 640, height: 480, role: 'img', 'aria-label': 'Live ultrasound image' });
  const usPlaceholder = el('div.placeholder', 'No ultrasound frame yet: frames arrive at 10 per second once the probe images.');
  const usCaption = el('div.small.muted#us-caption', '');
  const usPanel = el('section.scan-us.panel', el('h2', 'Ultrasound'), el('div.us-wrap', usCanvas, usPlaceholder), usCaption);

  view.append(el('div.scan-layout', head, viewPanel, plots, usPanel, ctrl));

  const forceChart = new StripChart(forceCanvas, {
    series: [{ label: 'measured', color: '#1f66c1' }, { label: 'setpoint', color: '#e07b00', dash: [6, 4] }],
    windowS: 30, minSpan: 2, unit: 'N', fixedMin: 0,
  });
  const latChart = new StripChart(latCanvas, { series: [{ label: 'lateral', color: '#7b3fb3' }], windowS: 30, minSpan: 4, unit: 'mm' });
  forceChart.draw();
  latChart.draw();

  let robot = null;
  const robotReady = import('../robot3d.js').then(async ({ RobotView }) => {
    robot = new RobotView(robotBox);
    // The back and the plan come from the server's configuration (the phantom the control thread
    // scans); a plan that does not fit it is said, the rest still drawn.
    const [sceneData, plan] = await Promise.all([api.robotScene(), api.scanPlan(id).catch((e) => e)]);
    robot.setScene(sceneData);
    let caption = `Back: phantom ${sceneData.phantom.name} (BMI ${fmt.n(sceneData.phantom.bmi)}, spine ${fmt.n(sceneData.phantom.spine_length_m * 1000, 0)} mm L5–T1).`;
    if (plan instanceof Error) {
      caption += ` Planned range not shown: ${plan.message}.`;
    } else {
      robot.setPlan(plan);
      caption += ` Planned range ${fmt.n(plan.start_mm, 0)}–${fmt.n(plan.end_mm, 0)} mm above L5, ±${fmt.n(plan.band_half_width_m * 1000, 0)} mm.`;
    }
    viewCaption.textContent = caption;
    await robot.load(urls.robotDescription);
    robot.canvas.dataset.ready = '1';
    if (lastQ) robot.setJoints(lastQ);
  }).catch((e) => {
    viewCaption.textContent = '';
    robotBox.append(errorBanner('The 3D view could not be built', e));
  });

  // --- state ----------------------------------------------------------------------------------
  let starting = false, aborting = false, disposed = false;
  let lastQ = null, lastSample = null, lastFault = 0, shownFault = 0, lastEnded = null;
  let scanSocket = null, robotSocket = null;
  const usCtx = usCanvas.getContext('2d');

  function setState(s) {
    scan = s;
    badgeBox.replaceChildren(stateBadge(s.state));
    const live = s.state === 'created' || s.state === 'running';
    abortBtn.disabled = !live || aborting;
    checklist.hidden = s.state !== 'created';
    updateStart();
    if (!live) {
      showEnd();
      // The scan's stream carries only its own samples: once it has ended, follow the arm (backing
      // off, holding) on the robot's stream, and close the scan's a little later.
      if (!robotSocket && !disposed) {
        robotSocket = new LiveSocket(urls.robotLive(), {
          sample: (x) => onSample(x, true),
          status: (t) => { linkStatus.textContent = 'live (arm, the scan has ended): ' + t; },
        });
      }
      setTimeout(() => { if (scanSocket) { scanSocket.close(); scanSocket = null; } }, 5000);
    }
  }

  function showEnd() {
    const e = endText(scan.state, lastEnded?.reason || transitionReason, lastFault);
    if (!e) return;
    const id2 = 'end-banner';
    banners.querySelector('#' + id2)?.remove();
    banners.prepend(el(`div.banner.${e.kind}#${id2}`, { role: 'alert' },
      el('strong', e.title), el('div', e.text), el('div', el('em', 'What the robot did: '), e.robot),
      el('div', el('a', { href: `#/scans/${id}/results` }, 'See the results and the event log'))));
    progressText.textContent = e.title + '.';
  }

  let transitionReason = null;
  async function refreshReason() {
    try {
      const tr = await api.transitions(id);
      const last = tr[tr.length - 1];
      if (last) transitionReason = `${last.reason} (${last.actor}).`;
    } catch { /* the banner says what it can */ }
  }

  function onSample(s, fromRobotStream) {
    if (fromRobotStream && s.scan_id !== null && s.scan_id !== undefined) return; // the scan stream has those
    lastSample = s;
    lastQ = s.q;
    if (robot) {
      robot.setJoints(s.q);
      if (!fromRobotStream && s.scan_id === id && ['approach', 'settle', 'sweep', 'lift', 'safe'].includes(s.activity)) robot.addPathPoint(s.position);
    }
    if (!fromRobotStream) {
      forceChart.push(s.t, [s.force_measured_n, s.force_ref_n]);
      latChart.push(s.t, [s.lateral_offset_m * 1000]);
    }
    if (s.fault_code && s.fault_code !== shownFault && s.scan_id === id) showFault(s.fault_code, s.activity);
    lastFault = s.fault_code || lastFault;
    scheduleFigures();
  }

  function showFault(code, activity) {
    shownFault = code;
    if (code === 0xab) return; // the operator's own abort: the end banner says it
    banners.querySelector('#fault-banner')?.remove();
    banners.prepend(el('div.banner.error#fault-banner', { role: 'alert' },
      el('strong', 'Fault'), el('div', faultText(code)),
      el('div', el('em', 'What the robot did: '), activity === 'safe' ? SAFE_STATE : SAFE_STATE + ' (in progress)')));
  }

  let figRaf = 0;
  function scheduleFigures() {
    if (figRaf) return;
    figRaf = requestAnimationFrame(() => {
      figRaf = 0;
      const s = lastSample;
      if (!s) return;
      figures.activity.textContent = ACTIVITY[s.activity] || s.activity;
      figures.force.textContent = fmt.n(s.force_measured_n, 1);
      figures.ref.textContent = fmt.n(s.force_ref_n, 1);
      figures.lateral.textContent = fmt.n(s.lateral_offset_m * 1000, 1);
      figures.t.textContent = fmt.n(s.t, 1);
      if (s.scan_id === id) {
        const pct = Math.max(0, Math.min(100, (s.progress || 0) * 100));
        progressBar.style.width = pct.toFixed(1) + '%';
        progress.setAttribute('aria-valuenow', pct.toFixed(0));
        if (scan.state === 'running') {
          progressText.textContent = `${pct.toFixed(0)} % of the planned range · ${ACTIVITY[s.activity] || s.activity} · time left ${fmt.duration(s.eta_s)}`;
        }
      }
    });
  }

  let framesShown = 0;
  async function onFrame(meta, blob) {
    if (meta && meta.scan_id !== id) return;
    let bmp;
    try { bmp = await createImageBitmap(blob); } catch { return; }
    if (disposed) { bmp.close(); return; }
    usCanvas.width = bmp.width; usCanvas.height = bmp.height;
    usCtx.drawImage(bmp, 0, 0);
    bmp.close();
    usPlaceholder.hidden = true;
    framesShown++;
    usCanvas.dataset.frames = String(framesShown);
    const W = usCanvas.width, H = usCanvas.height;
    if (meta && Number.isFinite(meta.offset_m)) {
      const u = (meta.offset_m / APERTURE_M + 0.5) * W;
      usCtx.save();
      usCtx.strokeStyle = meta.confident ? '#ffd400' : '#9aa6b5';
      usCtx.fillStyle = usCtx.strokeStyle;
      usCtx.lineWidth = 3;
      usCtx.setLineDash([10, 8]);
      usCtx.beginPath(); usCtx.moveTo(u, 26); usCtx.lineTo(u, H); usCtx.stroke();
      usCtx.setLineDash([]);
      usCtx.beginPath(); usCtx.moveTo(u - 12, 2); usCtx.lineTo(u + 12, 2); usCtx.lineTo(u, 24); usCtx.closePath(); usCtx.fill();
      usCtx.font = 'bold 20px system-ui, sans-serif';
      usCtx.fillText(meta.confident ? 'spinous process' : 'spinous process (low confidence)', Math.min(u + 16, W - 320), 20);
      usCtx.restore();
      usCaption.textContent = `Frame ${meta.index} · t ${fmt.n(meta.t, 2)} s · spinous process ${fmt.n(meta.offset_m * 1000, 1)} mm from the image centre${meta.confident ? '' : ' (low confidence)'}.`;
    } else {
      usCaption.textContent = meta ? `Frame ${meta.index} · t ${fmt.n(meta.t, 2)} s · no spinous process detected.` : 'Frame (its description was lost on a slow link).';
    }
  }

  function connect() {
    if (!scanSocket && (scan.state === 'created' || scan.state === 'running')) {
      scanSocket = new LiveSocket(urls.scanLive(id), {
        sample: (s) => onSample(s, false),
        frame: onFrame,
        ended: async (m) => {
          if (m.scan_id !== id) return;
          lastEnded = m;
          await refreshReason();
          setState(await api.scan(id));
        },
        lagged: (n) => { linkStatus.textContent = `live: connected (slow link: ${n} messages skipped)`; },
        status: (t) => { linkStatus.textContent = 'live (scan): ' + t; },
      });
    }
    if (!robotSocket && scan.state === 'created') {
      robotSocket = new LiveSocket(urls.robotLive(), { sample: (s) => onSample(s, true) });
    }
  }

  // --- actions --------------------------------------------------------------------------------
  startBtn.addEventListener('click', async () => {
    if (startBtn.disabled) return;
    starting = true;
    updateStart();
    banners.querySelector('#start-error')?.remove();
    try {
      forceChart.reset(); latChart.reset(); robot?.clearPath();
      const s = await api.startScan(id);
      if (robotSocket) { robotSocket.close(); robotSocket = null; }
      setState(s);
      progressText.textContent = 'Started: moving to the start point…';
      abortBtn.focus();
    } catch (err) {
      const b = errorBanner('The scan did not start', err);
      b.id = 'start-error';
      if (err.status === 503) b.append(el('div', 'Nothing moved: the control thread did not take the command.'));
      else if (err.status === 409) b.append(el('div', 'Nothing moved.'));
      banners.prepend(b);
    } finally {
      starting = false;
      updateStart();
    }
  });

  async function abort(source) {
    if (aborting || !(scan.state === 'running' || scan.state === 'created')) return;
    aborting = true;
    abortBtn.disabled = true;
    abortBtn.textContent = 'ABORTING…';
    try {
      const s = await api.abortScan(id, `aborted by the operator (${source})`);
      transitionReason = `aborted by the operator (${source}).`;
      setState(s);
      toast('warn', 'Scan aborted', 'The probe backs off.');
    } catch (err) {
      // The scan may have ended by itself meanwhile (409): show what it is now.
      try { setState(await api.scan(id)); } catch { /* keep the old state */ }
      if (scan.state === 'running' || scan.state === 'created') {
        banners.prepend(errorBanner('ABORT FAILED: use the hardware emergency stop', err));
      }
    } finally {
      aborting = false;
      abortBtn.textContent = 'ABORT';
      abortBtn.disabled = !(scan.state === 'running' || scan.state === 'created');
    }
  }
  abortBtn.addEventListener('click', () => abort('button'));

  const onKey = (e) => {
    if (scan.state !== 'running' && !starting) return;
    if (e.key === 'Escape' || e.key === ' ' || e.code === 'Space') {
      e.preventDefault();
      e.stopPropagation();
      abort(e.key === 'Escape' ? 'Esc key' : 'Space key');
    }
  };
  window.addEventListener('keydown', onKey, true);

  // A slow poll of the status, in case a stream message is lost.
  const poll = setInterval(async () => {
    if (!(scan.state === 'running' || scan.state === 'created')) return;
    try {
      const s = await api.scan(id);
      if (s.state !== scan.state) { await refreshReason(); setState(s); }
    } catch { /* next time */ }
  }, 2000);

  setState(scan);
  if (scan.state !== 'created' && scan.state !== 'running') await refreshReason().then(showEnd);
  connect();

  return () => {
    disposed = true;
    view.classList.remove('scan-page');
    window.removeEventListener('keydown', onKey, true);
    clearInterval(poll);
    if (figRaf) cancelAnimationFrame(figRaf);
    scanSocket?.close();
    robotSocket?.close();
    forceChart.dispose();
    latChart.dispose();
    robot?.dispose();
  };
}
