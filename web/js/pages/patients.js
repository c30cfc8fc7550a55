import { api } from '../api.js';
import { el, errorBanner, fmt, setTitle } from '../ui.js';

const PER_PAGE = 25;

export async function render(view, { query }, ctx) {
  setTitle('Patients');
  let page = Number(query.get('page')) || 1;
  const search = el('input', { type: 'search', name: 'q', placeholder: 'Pseudonym or name', 'aria-label': 'Search patients', value: query.get('q') || '' });
  const body = el('div');
  const pager = el('div.row');
  view.append(
    el('div.row.spread', el('h1', 'Patients'), el('a.button.primary', { href: '#/patients/new' }, 'New patient')),
    el('form.row', { role: 'search', onsubmit: (e) => { e.preventDefault(); page = 1; load(); } },
      el('div', { style: 'flex:1;min-width:220px' }, search), el('button', { type: 'submit' }, 'Search')),
    body, pager);

  let timer = null;
  search.addEventListener('input', () => { clearTimeout(timer); timer = setTimeout(() => { page = 1; load(); }, 250); });

  const policy = await api.forcePolicy().catch(() => null);
  const setpoint = (bmi) => {
    if (!policy) return '—';
    const i = policy.bmi_below.filter((t) => bmi >= t).length;
    const f = Math.min(policy.max_n, Math.max(policy.min_n, policy.force_n[i] ?? policy.max_n));
    return `${fmt.n(f, 1)} N`;
  };

  async function load() {
    let res;
    try {
      res = await api.patients({ q: search.value.trim(), page, per_page: PER_PAGE });
    } catch (err) {
      body.replaceChildren(errorBanner('Patients could not be listed', err));
      return;
    }
    if (!res.items.length) {
      body.replaceChildren(el('p.muted', search.value.trim() ? 'No patient matches.' : 'No patient yet. Register one with “New patient”.'));
    } else {
      const rows = res.items.map((p) => {
        const link = el('a', { href: `#/patients/${p.id}` }, p.pseudonym);
        const tr = el('tr.clickable', { onclick: (e) => { if (e.target !== link) ctx.go(`#/patients/${p.id}`); } },
          el('td', link), el('td', p.name), el('td', p.date_of_birth), el('td', p.sex),
          el('td', fmt.n(p.height_cm, 0)), el('td', fmt.n(p.weight_kg, 1)), el('td', fmt.n(p.bmi, 1)), el('td', setpoint(p.bmi)));
        return tr;
      });
      body.replaceChildren(el('table',
        el('caption.muted.small', { style: 'text-align:left;padding:0.3rem 0' }, `${res.total} patient${res.total === 1 ? '' : 's'}`),
        el('thead', el('tr', ['Pseudonym', 'Name', 'Date of birth', 'Sex', 'Height (cm)', 'Weight (kg)', 'BMI', 'Setpoint (policy)'].map((h) => el('th', { scope: 'col' }, h)))),
        el('tbody', rows)));
    }
    const pages = Math.max(1, Math.ceil(res.total / PER_PAGE));
    pager.replaceChildren(
      el('button', { type: 'button', disabled: page <= 1, onclick: () => { page--; load(); } }, 'Previous'),
      el('span.muted', `Page ${page} of ${pages}`),
      el('button', { type: 'button', disabled: page >= pages, onclick: () => { page++; load(); } }, 'Next'));
  }
  await load();
  return () => clearTimeout(timer);
}
