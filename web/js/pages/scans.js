import { api } from '../api.js';
import { el, errorBanner, fmt, setTitle, stateBadge } from '../ui.js';

export async function render(view, { query }) {
  setTitle('Scans');
  const stateSel = el('select', { 'aria-label': 'Filter by state' },
    el('option', { value: '' }, 'all states'),
    ['created', 'running', 'completed', 'aborted', 'faulted', 'interrupted'].map((s) => el('option', { value: s, selected: query.get('state') === s }, s)));
  const body = el('div');
  view.append(el('div.row.spread', el('h1', 'Scans'), el('div.row', el('label', { style: 'margin:0' }, 'State'), stateSel)), body,
    el('p.small.muted', 'New scans are created from a patient\u2019s page.'));
  async function load() {
    try {
      const res = await api.scans({ state: stateSel.value, per_page: 100 });
      if (!res.items.length) { body.replaceChildren(el('p.muted', 'No scan.')); return; }
      body.replaceChildren(el('table',
        el('thead', el('tr', ['Scan', 'Patient', 'State', 'Setpoint', 'Speed', 'Created', 'Ended', ''].map((h) => el('th', { scope: 'col' }, h)))),
        el('tbody', res.items.map((s) => el('tr',
          el('td', `#${s.id}`),
          el('td', el('a', { href: `#/patients/${s.patient_id}` }, `patient ${s.patient_id}`)),
          el('td', stateBadge(s.state)),
          el('td', `${fmt.n(s.force_setpoint_n)} N${s.force_override ? ' (override)' : ''}`),
          el('td', `${fmt.n(s.speed_mm_s)} mm/s`),
          el('td', fmt.when(s.created_at)), el('td', fmt.when(s.ended_at)),
          el('td', el('a', { href: `#/scans/${s.id}` }, 'Live'), ' · ', el('a', { href: `#/scans/${s.id}/results` }, 'Results')))))));
    } catch (err) {
      body.replaceChildren(errorBanner('Scans could not be listed', err));
    }
  }
  stateSel.addEventListener('change', load);
  await load();
}
