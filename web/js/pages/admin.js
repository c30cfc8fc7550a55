// Accounts and API keys (admin only): create an account, disable or enable it, set its password,
// end its sessions; create, list and revoke the tablets' read-only API keys. Each action is in the
// audit trail; disabling an account or changing its password ends its sessions and live sockets.
import { api } from '../api.js';
import { clear, el, errorBanner, field, fmt, setTitle, showFieldErrors, toast } from '../ui.js';

export async function render(view, _params, ctx) {
  setTitle('Accounts');
  view.append(el('h1', 'Accounts and API keys'));
  if (!ctx.me || ctx.me.role !== 'admin') {
    view.append(el('p', 'This page needs an administrator\u2019s account.'));
    return;
  }
  const users = el('div#users');
  const keys = el('div#keys');
  view.append(el('section.panel', { 'aria-labelledby': 'users-h' }, el('h2#users-h', 'Accounts'), users, newUserForm()),
    el('section.panel', { 'aria-labelledby': 'keys-h' }, el('h2#keys-h', 'API keys'),
      el('p.small.muted', 'Read-only keys for tablets. A key sees pseudonymised DICOM unless it was created with health data allowed.'),
      keys, newKeyForm()));

  async function act(what, fn) {
    try {
      await fn();
      toast('ok', what);
    } catch (e) {
      toast('error', what + ' failed', e.message);
    }
    await load();
  }

  function userRow(u) {
    const self = u.id === ctx.me.id;
    const disabled = !!u.disabled_at;
    const pw = el('input', { type: 'password', autocomplete: 'new-password', 'aria-label': `New password for ${u.name}`, placeholder: 'new password' });
    const setPw = el('button', { type: 'button', onclick: () => act(`Password of ${u.name} changed`, async () => {
      await api.setUserPassword(u.id, pw.value);
      if (self) { ctx.signedIn(null); location.hash = '#/login'; }
    }) }, 'Set password');
    const toggle = el('button' + (disabled ? '' : '.danger'), {
      type: 'button', disabled: self, title: self ? 'You cannot disable your own account' : null,
      onclick: () => act(`${u.name} ${disabled ? 'enabled' : 'disabled'}`, () => (disabled ? api.enableUser(u.id) : api.disableUser(u.id))),
    }, disabled ? 'Enable' : 'Disable');
    const revoke = el('button', { type: 'button', disabled: u.sessions === 0,
      onclick: () => act(`Sessions of ${u.name} ended`, async () => {
        await api.revokeUserSessions(u.id);
        if (self) { ctx.signedIn(null); location.hash = '#/login'; }
      }) }, 'End sessions');
    return el('tr', { dataset: { user: u.name } },
      el('td', u.name, self ? el('span.small.muted', ' (you)') : null),
      el('td', u.role),
      el('td', disabled ? el('span.badge.faulted', 'disabled') : el('span.badge.completed', 'active')),
      el('td.num', String(u.sessions)),
      el('td', fmt.when(u.created_at)),
      el('td.actions', el('div.row', pw, setPw, toggle, revoke)));
  }

  function keyRow(k) {
    return el('tr', { dataset: { key: k.name } },
      el('td', k.name),
      el('td', k.phi ? 'yes' : 'no'),
      el('td', fmt.when(k.created_at)),
      el('td', k.revoked_at ? `revoked ${fmt.when(k.revoked_at)}` : 'active'),
      el('td.actions', k.revoked_at ? null : el('button.danger', { type: 'button',
        onclick: () => act(`Key ${k.name} revoked`, () => api.revokeApiKey(k.id)) }, 'Revoke')));
  }

  function newUserForm() {
    const name = el('input#user-name', { name: 'name', required: true, autocomplete: 'off' });
    const role = el('select#user-role', { name: 'role' }, el('option', { value: 'operator' }, 'operator'), el('option', { value: 'admin' }, 'admin'));
    const password = el('input#user-password', { name: 'password', type: 'password', required: true, autocomplete: 'new-password', minlength: '10' });
    const form = el('form#new-user', el('h3', 'New account'),
      el('div.form-grid', field('Name', name), field('Role', role), field('Password', password, 'At least 10 characters.')),
      el('button.primary', { type: 'submit' }, 'Create'));
    form.addEventListener('submit', async (ev) => {
      ev.preventDefault();
      try {
        await api.createUser({ name: name.value, role: role.value, password: password.value });
        toast('ok', `Account ${name.value} created`);
        form.reset();
        await load();
      } catch (e) {
        showFieldErrors(form, e);
      }
    });
    return form;
  }

  function newKeyForm() {
    // Ids of their own: field() would name both forms' `name` inputs f-name, and the Holder label
    // would point at the account's name.
    const name = el('input#key-name', { name: 'name', required: true, autocomplete: 'off', placeholder: 'tablet-1' });
    const phi = el('input#key-phi', { name: 'phi', type: 'checkbox' });
    const shown = el('div', { 'aria-live': 'polite' });
    const form = el('form#new-key', el('h3', 'New API key'),
      el('div.form-grid', field('Holder', name), field('Health data', el('label', phi, ' names and birth dates in DICOM'))),
      el('button.primary', { type: 'submit' }, 'Create'), shown);
    form.addEventListener('submit', async (ev) => {
      ev.preventDefault();
      try {
        const k = await api.createApiKey({ name: name.value, phi: phi.checked });
        clear(shown, el('p', 'The key, shown this once: ', el('code', k.key)));
        form.reset();
        await load();
      } catch (e) {
        showFieldErrors(form, e);
      }
    });
    return form;
  }

  async function load() {
    try {
      const [us, ks] = await Promise.all([api.users(), api.apiKeys()]);
      clear(users, el('table.data',
        el('thead', el('tr', ['Name', 'Role', 'State', 'Sessions', 'Created', ''].map((h) => el('th', h)))),
        el('tbody', us.map(userRow))));
      clear(keys, ks.length === 0 ? el('p.muted', 'No API keys.') : el('table.data',
        el('thead', el('tr', ['Holder', 'Health data', 'Created', 'State', ''].map((h) => el('th', h)))),
        el('tbody', ks.map(keyRow))));
    } catch (e) {
      clear(users, errorBanner('The accounts could not be loaded', e));
    }
  }
  await load();
}
