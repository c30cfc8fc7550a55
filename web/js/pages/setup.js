import { api } from '../api.js';
import { el, errorBanner, field, setTitle, showFieldErrors } from '../ui.js';

export async function render(view, { query }, ctx) {
  setTitle('First-run setup');
  const st = await api.setupStatus().catch(() => ({ pending: false }));
  if (!st.pending) {
    view.append(el('div.panel', el('h1', 'Setup is done'),
      el('p', 'An account exists already, so the one-time setup link no longer works.'),
      el('p', el('a.button.primary', { href: '#/login' }, 'Log in'))));
    return;
  }
  const fromLink = query.get('token') || '';
  // Keep the token out of the address bar and the history once it is read.
  if (fromLink) history.replaceState(null, '', '#/setup');
  const msg = el('div', { 'aria-live': 'assertive' });
  const token = el('input', { name: 'token', value: fromLink, autocomplete: 'off', required: true, spellcheck: 'false' });
  const name = el('input', { name: 'name', autocomplete: 'username', required: true, value: 'admin' });
  const password = el('input', { name: 'password', type: 'password', autocomplete: 'new-password', required: true, minlength: '10' });
  const again = el('input', { name: 'password_again', type: 'password', autocomplete: 'new-password', required: true });
  const submit = el('button.primary', { type: 'submit' }, 'Create the admin account');
  const form = el('form.panel',
    el('h1', 'First-run setup'),
    el('p.muted', 'Create the first account (the administrator). The setup link works once.'),
    msg,
    fromLink ? el('input', { type: 'hidden', name: 'token', value: fromLink }) : field('Setup token (from the server log)', token),
    field('Administrator name', name, "Letters, digits, '.', '_' or '-'."),
    field('Password', password, 'At least 10 characters.'),
    field('Password again', again),
    submit);
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    msg.replaceChildren();
    showFieldErrors(form, null);
    if (password.value !== again.value) {
      showFieldErrors(form, { fields: { password_again: 'does not match the password' } });
      return;
    }
    submit.disabled = true;
    try {
      await api.setup(fromLink || token.value.trim(), name.value.trim(), password.value);
      ctx.signedIn(await api.me());
      ctx.go('#/patients');
    } catch (err) {
      if (!showFieldErrors(form, err)) {
        msg.append(errorBanner(err.status === 403 ? 'The setup token is not valid' : 'Setup failed', err));
      }
    } finally {
      submit.disabled = false;
    }
  });
  view.append(form);
  (fromLink ? name : token).focus();
}
