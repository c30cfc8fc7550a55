import { api } from '../api.js';
import { el, errorBanner, field, setTitle } from '../ui.js';

export async function render(view, { query }, ctx) {
  setTitle('Log in');
  const st = await api.setupStatus().catch(() => ({ pending: false }));
  if (st.pending) {
    view.append(el('div.banner.info', el('strong', 'First-run setup is pending'),
      el('span', 'No account exists yet. Open the setup link the server printed at its start, or ',
        el('a', { href: '#/setup' }, 'enter the setup token'), '.')));
  }
  const msg = el('div', { 'aria-live': 'assertive' });
  if (query.get('expired')) msg.append(el('div.banner.warn', el('strong', 'Your session ended'), el('span', 'Log in again to go on.')));
  const name = el('input', { name: 'name', autocomplete: 'username', required: true, autofocus: true });
  const password = el('input', { name: 'password', type: 'password', autocomplete: 'current-password', required: true });
  const submit = el('button.primary', { type: 'submit' }, 'Log in');
  const form = el('form.panel', { 'aria-labelledby': 'login-h' },
    el('h1#login-h', 'spinesweep: log in'), msg, field('Name', name), field('Password', password), submit);
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    submit.disabled = true;
    msg.replaceChildren();
    try {
      await api.login(name.value.trim(), password.value);
      ctx.signedIn(await api.me());
      const next = query.get('next');
      ctx.go(next && next.startsWith('#/') && !next.startsWith('#/login') ? next : '#/patients');
    } catch (err) {
      msg.append(errorBanner(err.status === 401 ? 'Wrong name or password' : 'Could not log in',
        err.status === 401 ? { message: 'Check both and try again.' } : err));
      password.select();
      password.focus();
    } finally {
      submit.disabled = false;
    }
  });
  view.append(form);
  name.focus();
}
