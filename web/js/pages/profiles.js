// Impedance profiles: the list, and one profile with the paper-style figures drawn from the data
// the server keeps with it: the aligned demonstrations with the GMM's 2σ ellipses and the GMR mean
// ± 2σ band per quantity, and the stiffness along the back.
import { api } from '../api.js';
import { ellipse2, panel } from '../figure.js';
import { el, errorBanner, fmt, setTitle } from '../ui.js';

const AXES = ['x', 'y', 'z'];
const COLOURS = ['#1f77b4', '#d62728', '#2ca02c'];
const CHANNELS = [
  ['position', 'Position', 'position_gmm'],
  ['orientation', 'Orientation ωθ = Log(R R_refᵀ)', 'orientation_gmm'],
  ['velocity', 'Velocity', 'velocity_gmm'],
  ['angular_velocity', 'Angular velocity', 'angular_velocity_gmm'],
];

export async function render(view, { id }) {
  if (id) return detail(view, id);
  setTitle('Impedance profiles');
  view.append(el('h1', 'Impedance profiles'),
    el('p', 'A profile is learned from a set of demonstrations and gives the stiffness along the back; a scan uses one when it is chosen in a patient\u2019s New scan form. ',
      el('a', { href: '#/demonstrations' }, 'Record demonstrations and learn one'), '.'));
  const box = el('section.panel', el('p.muted', 'Loading…'));
  view.append(box);
  try {
    const res = await api.profiles({ per_page: 200 });
    if (!res.items.length) { box.replaceChildren(el('p.muted', 'None yet.')); return; }
    box.replaceChildren(el('div.table-wrap', el('table',
      el('thead', el('tr', ['Profile', 'Demonstrations', 'Components', 'Time base', 'Learned by', 'When'].map((h) => el('th', { scope: 'col' }, h)))),
      el('tbody', res.items.map((p) => el('tr',
        el('td', el('a', { href: `#/profiles/${p.id}` }, p.name)),
        el('td', p.demonstration_ids.map((d) => '#' + d).join(', ') || '—'),
        el('td', String(p.k)),
        el('td', `${fmt.n(p.d_range[1] - p.d_range[0], 1)} s`),
        el('td', p.learned_by || '—'),
        el('td', fmt.when(p.created_at))))))));
  } catch (err) {
    box.replaceChildren(errorBanner('The profiles could not be listed', err));
  }
}

async function detail(view, id) {
  const p = await api.profile(id);
  setTitle(`Profile ${p.name}`);
  view.append(el('h1', `Profile ${p.name}`),
    el('section.panel', el('dl.kv',
      el('dt', 'Learned from'), el('dd', p.demonstration_ids.map((d) => '#' + d).join(', ') || '—'),
      el('dt', 'Components per mixture'), el('dd', String(p.k)),
      el('dt', 'Time base'), el('dd', `${fmt.n(p.d_range[0], 2)} – ${fmt.n(p.d_range[1], 2)} s`),
      el('dt', 'Learned'), el('dd', `${fmt.when(p.created_at)} by ${p.learned_by || '—'}` + (p.fit_ms ? ` (EM fits ${fmt.n(p.fit_ms, 0)} ms)` : '')),
      el('dt', 'Schedule'), el('dd', `${p.schedule.length} samples of K_u^P, K_u^D, K_R^P, K_R^D along d`),
      el('dt', 'Use'), el('dd', 'Choose it in a patient\u2019s New scan form (', el('a', { href: '#/patients' }, 'Patients'), ').'))));
  if (!p.plots) {
    view.append(el('p.not-available', 'This profile was stored without the figures\u2019 data.'));
    return;
  }
  const s = p.plots.stiffness;
  const stiff = el('section.panel#stiffness', { 'aria-labelledby': 'st-h' },
    el('h2#st-h', 'Stiffness along the back'),
    el('p.small.muted', 'The diagonal of the translational and rotational stiffness (base frame) against the distance travelled by the GMR mean position: low where the demonstrations spread.'),
    el('div.figures',
      panel({
        label: 'K_u^P diagonal (1/s²)', xLabel: 'distance along the back (mm)', yLabel: '1/s²',
        layers: AXES.map((a, j) => ({ kind: 'line', x: s.distance_mm, y: s.ku_p[j], color: COLOURS[j], width: 2 })),
        legend: AXES.map((a, j) => ({ label: a, color: COLOURS[j] })),
      }),
      panel({
        label: 'K_R^P diagonal (1/s²)', xLabel: 'distance along the back (mm)', yLabel: '1/s²',
        layers: AXES.map((a, j) => ({ kind: 'line', x: s.distance_mm, y: s.kr_p[j], color: COLOURS[j], width: 2 })),
        legend: AXES.map((a, j) => ({ label: a, color: COLOURS[j] })),
      })));
  const channels = CHANNELS.map(([key, title, gmmKey], i) => {
    const c = p.plots[key];
    const figs = el('div.figures', AXES.map((a, j) => channelPanel(`${title} ${a} (${c.unit})`, c, p[gmmKey], j)));
    const body = [el('p.small.muted', 'Grey: the demonstrations after time warping; green: the GMM\u2019s 2σ ellipses; red: the GMR mean, orange: ± 2σ.'), figs];
    if (i === 0) return el('section.panel#channel-position', { 'aria-labelledby': 'ch-h-0' }, el('h2#ch-h-0', `${title}: demonstrations and GMR`), ...body);
    return el('details.panel', { id: `channel-${key}` }, el('summary', el('strong', `${title}: demonstrations and GMR`)), ...body);
  });
  view.append(el('div.stack', channels[0], stiff, ...channels.slice(1)));
}

function channelPanel(label, c, gmm, j) {
  const mean = c.gmr_mean[j], sd = c.gmr_sd[j];
  const layers = [
    { kind: 'band', x: c.gmr_d, lo: mean.map((m, k) => m - 2 * sd[k]), hi: mean.map((m, k) => m + 2 * sd[k]), color: '#ff7f0e', opacity: 0.3 },
    ...c.demos.map((d) => ({ kind: 'line', x: c.d, y: d[j], color: '#777', width: 0.9, className: 'demo' })),
    ...(gmm ? gmm.means.map((m, k) => {
      const cov = gmm.covariances[k];
      return ellipse2(m[0], m[j + 1], cov[0][0], cov[0][j + 1], cov[j + 1][j + 1], '#2ca02c');
    }) : []),
    { kind: 'line', x: c.gmr_d, y: mean, color: '#d62728', width: 2, className: 'gmr-mean' },
  ];
  return panel({
    label, xLabel: 'd (s)', yLabel: c.unit, layers,
    legend: [{ label: 'demonstrations', color: '#777' }, { label: 'GMR ± 2σ', color: '#d62728' }],
  });
}
