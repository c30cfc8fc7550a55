// Demonstrations and impedance profiles. The console shows what the server offers: it reads the
// OpenAPI document and lists the records when the routes exist, and says exactly what is missing
// when they do not.
import { request, serverPaths } from '../api.js';
import { el, errorBanner, setTitle } from '../ui.js';

const NEEDS = {
  demonstrations: {
    title: 'Demonstrations',
    intro: 'A demonstration is a scan guided by hand (the arm in manual mode) whose motion and force are recorded, to learn an impedance profile from.',
    list: '/api/v1/demonstrations',
    routes: [
      ['POST', '/api/v1/demonstrations', 'start a recording (manual mode) for a patient'],
      ['POST', '/api/v1/demonstrations/{id}/stop', 'stop it'],
      ['GET', '/api/v1/demonstrations', 'list (paged)'],
      ['GET', '/api/v1/demonstrations/{id}.csv', 'download one as CSV'],
    ],
  },
  profiles: {
    title: 'Impedance profiles',
    intro: 'A profile is learned from a set of demonstrations (DTW, GMM/EM, GMR: `spinesweep learn`) and gives the stiffness along the back; a scan can use one.',
    list: '/api/v1/profiles',
    routes: [
      ['POST', '/api/v1/profiles', 'learn a profile from demonstration ids'],
      ['GET', '/api/v1/profiles', 'list'],
      ['GET', '/api/v1/profiles/{id}', 'one profile: its GMMs and gain schedule (for the demonstrations, GMR band and stiffness plots)'],
    ],
  },
};

export async function render(view, { what }) {
  const n = NEEDS[what];
  setTitle(n.title);
  view.append(el('h1', n.title), el('p', n.intro));
  const paths = await serverPaths();
  const alt = what === 'profiles' ? '/api/v1/impedance-profiles' : null;
  const listPath = paths.has(n.list) ? n.list : alt && paths.has(alt) ? alt : null;
  if (!listPath) {
    view.append(el('div.not-available', { role: 'note' },
      el('strong', 'Not available yet: the server has no routes for this.'),
      el('p', 'The page will list them, and its plots will be drawn, once the server offers:'),
      el('ul', n.routes.map(([m, p, why]) => el('li', el('code', `${m} ${p}`), ` — ${why}`))),
      el('p.small', 'Meanwhile the command line does it: ', el('code', 'spinesweep learn --demos DIR --out profile.json --plot DIR'), '.')));
    return;
  }
  const box = el('section.panel', el('p.muted', 'Loading…'));
  view.append(box);
  try {
    const res = await request('GET', listPath.replace('/api/v1', ''));
    const items = Array.isArray(res) ? res : res.items || [];
    if (!items.length) { box.replaceChildren(el('p.muted', 'None yet.')); return; }
    const cols = Object.keys(items[0]).filter((k) => typeof items[0][k] !== 'object');
    box.replaceChildren(el('table', el('thead', el('tr', cols.map((c) => el('th', { scope: 'col' }, c)))),
      el('tbody', items.map((it) => el('tr', cols.map((c) => el('td', String(it[c] ?? '—'))))))));
  } catch (err) {
    box.replaceChildren(errorBanner('Could not be listed', err));
  }
}
