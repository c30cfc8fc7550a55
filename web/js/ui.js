// Small DOM helpers shared by the pages.

/** el('div.panel#x', {attrs}, children...) */
export function el(spec, attrs, ...children) {
  if (attrs === null || typeof attrs !== 'object' || attrs instanceof Node || Array.isArray(attrs)) {
    if (attrs !== undefined && attrs !== null) children.unshift(attrs);
    attrs = {};
  }
  const m = spec.match(/^([a-z0-9]+)?((?:[.#][\w-]+)*)$/i);
  const node = document.createElement((m && m[1]) || 'div');
  if (m && m[2]) {
    for (const part of m[2].match(/[.#][\w-]+/g)) {
      if (part[0] === '.') node.classList.add(part.slice(1));
      else node.id = part.slice(1);
    }
  }
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith('on') && typeof v === 'function') node.addEventListener(k.slice(2), v);
    else if (k === 'text') node.textContent = v;
    else if (k === 'dataset') Object.assign(node.dataset, v);
    // Through the CSSOM: the Content-Security-Policy refuses style attributes (style-src 'self').
    else if (k === 'style') node.style.cssText = v;
    else if (v === true) node.setAttribute(k, '');
    else node.setAttribute(k, v);
  }
  append(node, children);
  return node;
}

function append(node, children) {
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export function clear(node, ...children) {
  node.replaceChildren();
  append(node, children);
  return node;
}

export function toast(kind, title, text, ms = 6000) {
  const box = document.getElementById('toasts');
  const t = el('div.banner.' + kind, el('strong', title), text ? el('span', text) : null);
  box.append(t);
  setTimeout(() => t.remove(), ms);
}

/** A banner that names what went wrong with an API call. */
export function errorBanner(title, err) {
  return el('div.banner.error', { role: 'alert' }, el('strong', title), el('span', describeError(err)));
}

export function describeError(err) {
  if (!err) return '';
  if (err.fields) {
    return err.message + ': ' + Object.entries(err.fields).map(([k, v]) => `${k} ${v}`).join('; ');
  }
  return err.message || String(err);
}

/** Shows 422 field errors next to their inputs (inputs named like the API's fields). */
export function showFieldErrors(form, err) {
  for (const f of form.querySelectorAll('.field')) {
    f.classList.remove('invalid');
    const e = f.querySelector('.err');
    if (e) e.remove();
  }
  if (!err || !err.fields) return false;
  let first = null;
  for (const [name, why] of Object.entries(err.fields)) {
    const input = form.querySelector(`[name="${CSS.escape(name)}"]`);
    if (!input) continue;
    const f = input.closest('.field');
    f.classList.add('invalid');
    const id = 'err-' + name;
    f.append(el('div.err', { id }, why));
    input.setAttribute('aria-describedby', id);
    input.setAttribute('aria-invalid', 'true');
    first = first || input;
  }
  if (first) first.focus();
  return true;
}

export function field(label, input, hint) {
  const id = input.id || ('f-' + (input.name || Math.random().toString(36).slice(2)));
  input.id = id;
  return el('div.field', el('label', { for: id }, label), input, hint ? el('div.small.muted', hint) : null);
}

export const fmt = {
  n: (x, d = 1) => (x === null || x === undefined || !Number.isFinite(Number(x)) ? '—' : Number(x).toFixed(d)),
  when: (s) => (s ? new Date(s).toLocaleString() : '—'),
  duration: (s) => {
    if (!Number.isFinite(s) || s < 0) return '—';
    const m = Math.floor(s / 60), r = Math.round(s % 60);
    return m > 0 ? `${m} min ${String(r).padStart(2, '0')} s` : `${r} s`;
  },
};

export function stateBadge(state) {
  return el('span.badge.' + state, { 'data-state': state }, state);
}

export function setTitle(t) { document.title = t + ' · spinesweep'; }
