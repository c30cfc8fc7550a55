// The console's shell: hash routes, the session, the top bar. Each page module exports
// `render(view, params, ctx)` and may return a cleanup function (called when the route changes).
import { api, setUnauthorizedHandler } from './api.js';
import { clear, el, errorBanner } from './ui.js';

const routes = [
  [/^\/login$/, () => import('./pages/login.js'), { open: true }],
  [/^\/setup$/, () => import('./pages/setup.js'), { open: true }],
  [/^\/patients$/, () => import('./pages/patients.js'), { nav: 'patients' }],
  [/^\/patients\/new$/, () => import('./pages/patient.js'), { nav: 'patients', params: () => ({ id: null }) }],
  [/^\/patients\/(\d+)$/, () => import('./pages/patient.js'), { nav: 'patients', params: (m) => ({ id: Number(m[1]) }) }],
  [/^\/scans$/, () => import('./pages/scans.js'), { nav: 'scans' }],
  [/^\/scans\/(\d+)$/, () => import('./pages/scan.js'), { nav: 'scans', params: (m) => ({ id: Number(m[1]) }) }],
  [/^\/scans\/(\d+)\/results$/, () => import('./pages/results.js'), { nav: 'scans', params: (m) => ({ id: Number(m[1]) }) }],
  [/^\/scans\/(\d+)\/report$/, () => import('./pages/report.js'), { nav: 'scans', params: (m) => ({ id: Number(m[1]) }) }],
  [/^\/demonstrations$/, () => import('./pages/demonstrations.js'), { nav: 'demonstrations' }],
  [/^\/profiles$/, () => import('./pages/profiles.js'), { nav: 'profiles', params: () => ({ id: null }) }],
  [/^\/profiles\/(\d+)$/, () => import('./pages/profiles.js'), { nav: 'profiles', params: (m) => ({ id: Number(m[1]) }) }],
  [/^\/admin$/, () => import('./pages/admin.js'), { nav: 'admin' }],
];

const SIGNED_IN = 'spinesweep.signed-in';

const ctx = {
  me: null,
  signedIn(me) {
    ctx.me = me;
    if (me) localStorage.setItem(SIGNED_IN, '1');
    else localStorage.removeItem(SIGNED_IN);
  },
  go(hash) { if (location.hash === hash) route(); else location.hash = hash; },
};

let cleanup = null;
let seq = 0;

function parseHash() {
  const h = location.hash.replace(/^#/, '') || '/patients';
  const [path, query] = h.split('?');
  return { path, query: new URLSearchParams(query || '') };
}

async function route() {
  const my = ++seq;
  if (cleanup) { try { cleanup(); } catch (e) { console.warn(e); } cleanup = null; }
  const { path, query } = parseHash();
  const view = document.getElementById('view');
  const hit = routes.find(([re]) => re.test(path));
  if (!hit) {
    clear(view, el('h1', 'Not found'), el('p', 'No page at ', el('code', path), '. ', el('a', { href: '#/patients' }, 'Patients')));
    return;
  }
  const [re, load, opt] = hit;
  if (!opt.open && !ctx.me) {
    // Only ask the server who we are when this browser logged in before (the cookie is HttpOnly):
    // a bare visit goes to the login page without a 401 in the console.
    if (localStorage.getItem(SIGNED_IN)) {
      try {
        ctx.me = await api.me();
      } catch {
        ctx.me = null;
      }
    }
    if (my !== seq) return;
    if (!ctx.me) {
      localStorage.removeItem(SIGNED_IN);
      const st = await api.setupStatus().catch(() => ({ pending: false }));
      if (my !== seq) return;
      location.replace(st.pending ? '#/setup' : '#/login?next=' + encodeURIComponent('#' + path));
      return;
    }
  }
  showShell(opt.open ? null : ctx.me, opt.nav);
  view.classList.toggle('narrow', !!opt.open);
  let mod;
  try {
    mod = await load();
  } catch (e) {
    clear(view, errorBanner('This page failed to load', e));
    return;
  }
  if (my !== seq) return;
  clear(view);
  const params = { ...(opt.params ? opt.params(path.match(re)) : {}), query };
  try {
    const c = await mod.render(view, params, ctx);
    if (my !== seq) { if (typeof c === 'function') c(); return; }
    cleanup = typeof c === 'function' ? c : null;
  } catch (e) {
    console.warn(e);
    clear(view, errorBanner('This page could not be shown', e));
  }
  const h1 = view.querySelector('h1');
  if (h1 && !view.contains(document.activeElement)) {
    h1.tabIndex = -1;
    h1.focus({ preventScroll: true });
  }
}

function showShell(me, nav) {
  const top = document.getElementById('top');
  top.hidden = !me;
  if (!me) return;
  document.getElementById('who').textContent = `${me.name} (${me.role || me.kind})`;
  // The accounts page is an admin's; the server refuses its calls to anyone else all the same.
  document.getElementById('nav-admin').hidden = me.role !== 'admin';
  for (const a of top.querySelectorAll('nav a')) {
    if (a.dataset.nav === nav) a.setAttribute('aria-current', 'page');
    else a.removeAttribute('aria-current');
  }
}

setUnauthorizedHandler(() => {
  if (!ctx.me) return;
  ctx.signedIn(null);
  const { path } = parseHash();
  location.hash = '#/login?expired=1&next=' + encodeURIComponent('#' + path);
});

document.getElementById('logout').addEventListener('click', async () => {
  try { await api.logout(); } catch { /* the session may be gone already */ }
  ctx.signedIn(null);
  location.hash = '#/login';
});

window.addEventListener('hashchange', route);
route();

export { ctx };
