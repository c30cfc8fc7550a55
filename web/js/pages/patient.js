// One patient: create or edit the record, the BMI and the force setpoint the server's policy
// proposes, the patient's scans, and a new scan.
import { api } from '../api.js';
import { panel } from '../figure.js';
import { el, errorBanner, field, fmt, setTitle, showFieldErrors, stateBadge, toast } from '../ui.js';

function policyForce(policy, bmi) {
  if (!policy || !Number.isFinite(bmi)) return null;
  const i = policy.bmi_below.filter((t) => bmi >= t).length;
  const f = policy.force_n[i] ?? policy.max_n;
  return Math.min(policy.max_n, Math.max(policy.min_n, f));
}

export async function render(view, { id }, ctx) {
  const isNew = id === null;
  let policyN = null;
  let setpointInput = null;
  setTitle(isNew ? 'New patient' : 'Patient');
  const [patient, policy] = await Promise.all([
    isNew ? null : api.patient(id),
    api.forcePolicy().catch(() => null),
  ]);
  const v = patient || { pseudonym: '', name: '', date_of_birth: '', sex: 'unknown', height_cm: '', weight_kg: '' };

  const inputs = {
    pseudonym: el('input', { name: 'pseudonym', value: v.pseudonym, required: true, autocomplete: 'off' }),
    name: el('input', { name: 'name', value: v.name, required: true, autocomplete: 'off' }),
    date_of_birth: el('input', { name: 'date_of_birth', type: 'date', value: v.date_of_birth, required: true, min: '1900-01-01', max: '2100-12-31' }),
    sex: el('select', { name: 'sex' }, ['female', 'male', 'other', 'unknown'].map((s) => el('option', { value: s, selected: s === v.sex }, s))),
    height_cm: el('input', { name: 'height_cm', type: 'number', step: '0.1', min: '50', max: '250', value: v.height_cm, required: true, inputmode: 'decimal' }),
    weight_kg: el('input', { name: 'weight_kg', type: 'number', step: '0.1', min: '10', max: '300', value: v.weight_kg, required: true, inputmode: 'decimal' }),
  };
  const bmiOut = el('output.setpoint', { id: 'bmi', 'aria-live': 'polite' }, '—');
  const forceOut = el('output.setpoint', { id: 'policy-force', 'aria-live': 'polite' }, '—');
  const forceNote = el('p.small.muted');
  const msg = el('div', { 'aria-live': 'assertive' });
  const submit = el('button.primary', { type: 'submit' }, isNew ? 'Register patient' : 'Save changes');

  function updateBmi() {
    const h = Number(inputs.height_cm.value), w = Number(inputs.weight_kg.value);
    const bmi = h > 0 && w > 0 ? w / (h / 100) ** 2 : NaN;
    bmiOut.textContent = Number.isFinite(bmi) ? bmi.toFixed(1) : '—';
    const f = policyForce(policy, bmi);
    forceOut.textContent = f === null ? '—' : `${f.toFixed(1)} N`;
    forceNote.textContent = policy
      ? `From the server's BMI policy (BMI below ${policy.bmi_below.join(' / ')} → ${policy.force_n.join(' / ')} N, clamped to ${policy.min_n}–${policy.max_n} N).`
      : 'The force policy could not be read.';
  }
  inputs.height_cm.addEventListener('input', updateBmi);
  inputs.weight_kg.addEventListener('input', updateBmi);
  updateBmi();

  const form = el('form.panel',
    el('h2', 'Record'),
    msg,
    el('div.form-grid',
      field('Pseudonym', inputs.pseudonym, 'The study id, unique.'),
      field('Name', inputs.name),
      field('Date of birth', inputs.date_of_birth),
      field('Sex', inputs.sex),
      field('Height (cm)', inputs.height_cm, '50–250'),
      field('Weight (kg)', inputs.weight_kg, '10–300')),
    el('div.row', submit, el('a.button', { href: '#/patients' }, 'Back to patients')));
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    msg.replaceChildren();
    showFieldErrors(form, null);
    const body = {
      pseudonym: inputs.pseudonym.value.trim(),
      name: inputs.name.value.trim(),
      date_of_birth: inputs.date_of_birth.value,
      sex: inputs.sex.value,
      height_cm: Number(inputs.height_cm.value),
      weight_kg: Number(inputs.weight_kg.value),
    };
    submit.disabled = true;
    try {
      const saved = isNew ? await api.createPatient(body) : await api.updatePatient(id, body);
      toast('ok', isNew ? 'Patient registered' : 'Patient saved', `${saved.pseudonym}: BMI ${fmt.n(saved.bmi)}`);
      if (isNew) ctx.go(`#/patients/${saved.id}`);
      else await refreshPreview();
    } catch (err) {
      if (!showFieldErrors(form, err)) msg.append(errorBanner('Not saved', err));
    } finally {
      submit.disabled = false;
    }
  });

  const bmiPanel = el('section.panel', { 'aria-labelledby': 'bmi-h' },
    el('h2#bmi-h', 'BMI and force setpoint'),
    el('div.row', { style: 'gap:2rem' },
      el('div', el('div.small.muted', 'BMI'), bmiOut),
      el('div', el('div.small.muted', 'Proposed force setpoint'), forceOut)),
    forceNote);

  view.append(el('h1', isNew ? 'New patient' : `Patient ${patient.pseudonym}`),
    el('div.grid2', form, el('div.stack', bmiPanel, isNew ? null : newScanPanel(), isNew ? null : scansPanel())),
    isNew ? null : progressionPanel());

  async function refreshPreview() {
    if (isNew) return;
    try {
      const p = await api.forcePreview(id);
      bmiOut.textContent = fmt.n(p.bmi, 1);
      forceOut.textContent = `${fmt.n(p.policy_n, 1)} N`;
      forceNote.textContent = `The server's policy preview for this patient (clamp ${p.min_n}–${p.max_n} N).`;
      if (!setpointInput) return;
      setpointInput.placeholder = `${fmt.n(p.policy_n, 1)} (policy)`;
      setpointInput.min = p.min_n;
      setpointInput.max = p.max_n;
      policyN = p.policy_n;
    } catch (err) {
      forceNote.replaceChildren(errorBanner('No force preview', err));
    }
  }

  function newScanPanel() {
    setpointInput = el('input', { name: 'force_n', type: 'number', step: '0.5', inputmode: 'decimal' });
    const reason = el('input', { name: 'override_reason', autocomplete: 'off' });
    const reasonField = field('Why the override', reason, 'Recorded with the scan.');
    reasonField.hidden = true;
    const speed = el('input', { name: 'speed_mm_s', type: 'number', step: '0.5', min: '0.5', max: '10', value: '3' });
    // Any whole millimetre in range (a step of 5 from min 1 made 120 invalid: "nearest 116 and 121").
    const start = el('input', { name: 'start_mm', type: 'number', step: '1', min: '0', max: '400', value: '0' });
    const length = el('input', { name: 'length_mm', type: 'number', step: '1', min: '1', max: '400', placeholder: 'to T1' });
    const profile = el('select', { name: 'profile_id' }, el('option', { value: '' }, 'none (the configured gains)'));
    api.profiles({ per_page: 200 }).then((res) => {
      for (const p of res.items) profile.append(el('option', { value: String(p.id) }, `${p.name} (#${p.id})`));
    }).catch(() => { /* the scan can still be created without one */ });
    const m = el('div', { 'aria-live': 'assertive' });
    const btn = el('button.primary', { type: 'submit' }, 'Create scan');
    const overrideNote = el('div.small', { 'aria-live': 'polite' });
    let previewTimer = null;
    setpointInput.addEventListener('input', () => {
      const v = setpointInput.value;
      reasonField.hidden = v === '' || Number(v) === policyN;
      clearTimeout(previewTimer);
      overrideNote.textContent = '';
      if (v === '') return;
      // The clamp the server's preview gave: outside it, say so without asking (a 422 would show in
      // the browser's console); inside it, the server confirms the setpoint a scan would use.
      const lo = Number(setpointInput.min), hi = Number(setpointInput.max);
      if (setpointInput.min !== '' && !(Number(v) >= lo && Number(v) <= hi)) {
        overrideNote.textContent = `must be in [${lo}, ${hi}] N`;
        overrideNote.style.color = 'var(--bad)';
        return;
      }
      previewTimer = setTimeout(async () => {
        try {
          const p = await api.forcePreview(id, Number(v));
          overrideNote.textContent = Number(v) === p.policy_n ? 'The policy’s setpoint.' : `Override: ${fmt.n(p.setpoint_n)} N instead of the policy’s ${fmt.n(p.policy_n)} N.`;
          overrideNote.style.color = '';
        } catch (err) {
          overrideNote.textContent = err.fields ? Object.values(err.fields).join('; ') : err.message;
          overrideNote.style.color = 'var(--bad)';
        }
      }, 300);
    });
    const spField = field('Force setpoint (N)', setpointInput, 'Empty: the policy\u2019s setpoint.');
    spField.append(overrideNote);
    const f = el('form.panel#new-scan', { 'aria-labelledby': 'ns-h' },
      el('h2#ns-h', 'New scan'),
      el('p.small.muted', 'Nothing moves until the scan is started from its page, after the pre-scan checklist.'),
      m,
      el('div.form-grid',
        spField,
        reasonField,
        field('Speed (mm/s)', speed, 'Up the spine, at most 10.'),
        field('Start above L5 (mm)', start),
        field('Length (mm)', length, 'Whole millimetres, 1–400; empty: to T1.'),
        field('Impedance profile', profile, 'Learned from demonstrations.')),
      btn);
    f.addEventListener('submit', async (e) => {
      e.preventDefault();
      m.replaceChildren();
      showFieldErrors(f, null);
      const body = { patient_id: id, speed_mm_s: Number(speed.value), start_mm: Number(start.value) };
      if (setpointInput.value !== '') body.force_n = Number(setpointInput.value);
      if (reason.value.trim()) body.override_reason = reason.value.trim();
      if (length.value !== '') body.length_mm = Number(length.value);
      if (profile.value !== '') body.profile_id = Number(profile.value);
      btn.disabled = true;
      try {
        const s = await api.createScan(body);
        ctx.go(`#/scans/${s.id}`);
      } catch (err) {
        if (err.fields && err.fields.override_reason) reasonField.hidden = false;
        if (!showFieldErrors(f, err)) m.append(errorBanner('The scan was not created', err));
      } finally {
        btn.disabled = false;
      }
    });
    return f;
  }

  /** Follow-up: each curve's angle against the visit's date, progressions (an increase of at
   * least 5°) flagged. */
  function progressionPanel() {
    const box = el('section.panel#progression', { 'aria-labelledby': 'pp-h' }, el('h2#pp-h', 'Follow-up'), el('p.muted', 'Loading…'));
    const COLORS = ['#1f66c1', '#e07b00', '#2a8f4a', '#8e44ad'];
    api.progression(id).then((p) => {
      box.replaceChildren(el('h2#pp-h', 'Follow-up'));
      if (!p.curves.length) { box.append(el('p.not-available', 'No curve measured yet: completed scans with results appear here.')); return; }
      const t0 = Math.min(...p.curves.flatMap((c) => c.points.map((q) => Date.parse(q.date))));
      const days = (d) => (Date.parse(d) - t0) / 86400e3;
      // Each visit's angle as a marker (a curve seen at one visit is a lone point, which a line
      // alone would not show), joined by a line from visit to visit.
      const layers = p.curves.flatMap((c, i) => {
        const x = c.points.map((q) => days(q.date)), y = c.points.map((q) => q.angle_deg), color = COLORS[i % COLORS.length];
        const titles = c.points.map((q) => `${c.kind} ${c.side}: ${fmt.n(q.angle_deg, 1)}° (apex ${q.apex}), scan #${q.scan_id}, ${fmt.when(q.date)}`);
        return [{ kind: 'line', x, y, color, width: c.progressed ? 3 : 2 }, { kind: 'points', x, y, color, titles, name: `${c.kind} ${c.side}` }];
      });
      const legend = p.curves.map((c, i) => ({ label: `${c.kind} ${c.side}${c.progressed ? ' (progressed)' : ''}`, color: COLORS[i % COLORS.length] }));
      box.append(panel({ label: 'Curve angles against the visit date', xLabel: 'days since the first visit', yLabel: 'angle (°)', layers, legend, height: 240 }));
      box.append(el('table.progression',
        el('thead', el('tr', ['Curve', 'Visits', 'First → last', 'Change', ''].map((h) => el('th', { scope: 'col' }, h)))),
        el('tbody', p.curves.map((c) => {
          const first = c.points[0], last = c.points[c.points.length - 1];
          return el('tr', { dataset: { progressed: String(c.progressed) } },
            el('td', `${c.kind}, ${c.side} (apex ${last.apex})`),
            el('td', String(c.points.length)),
            el('td', `${fmt.n(first.angle_deg, 1)}° → ${fmt.n(last.angle_deg, 1)}°`),
            el('td', `${c.change_deg >= 0 ? '+' : ''}${fmt.n(c.change_deg, 1)}°`),
            el('td', c.progressed ? el('strong.flag', 'Progressed (≥ 5°)') : ''));
        }))));
    }).catch((err) => box.replaceChildren(el('h2', 'Follow-up'), errorBanner('The follow-up could not be read', err)));
    return box;
  }

  function scansPanel() {
    const box = el('section.panel', { 'aria-labelledby': 'ps-h' }, el('h2#ps-h', 'Scans'), el('p.muted', 'Loading…'));
    api.scans({ patient_id: id, per_page: 20 }).then((res) => {
      box.replaceChildren(el('h2#ps-h', 'Scans'));
      if (!res.items.length) { box.append(el('p.muted', 'No scan yet.')); return; }
      box.append(el('table', el('thead', el('tr', ['Scan', 'State', 'Setpoint', 'Created'].map((h) => el('th', { scope: 'col' }, h)))),
        el('tbody', res.items.map((s) => el('tr',
          el('td', el('a', { href: s.state === 'created' || s.state === 'running' ? `#/scans/${s.id}` : `#/scans/${s.id}/results` }, `#${s.id}`)),
          el('td', stateBadge(s.state)), el('td', `${fmt.n(s.force_setpoint_n)} N`), el('td', fmt.when(s.created_at)))))));
    }).catch((err) => box.replaceChildren(el('h2', 'Scans'), errorBanner('Scans could not be listed', err)));
    return box;
  }

  await refreshPreview();
}
