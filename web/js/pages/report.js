// A scan's report: the printable page (served by the server, self-contained, printed from the
// browser) and the clinician's sign-off, which is recorded in the audit trail.
import { api, urls } from '../api.js';
import { el, errorBanner, field, fmt, setTitle, toast } from '../ui.js';

export async function render(view, { id }) {
  setTitle(`Report of scan #${id}`);
  const [scan, signoff] = await Promise.all([api.scan(id), api.signoff(id)]);
  const status = el('div#signoff-status', { 'aria-live': 'polite' });
  const msg = el('div', { 'aria-live': 'assertive' });
  const frame = el('p', el('a.button.primary#open-report', { href: urls.reportHtml(id), target: '_blank', rel: 'noopener' }, 'Open the printable report'),
    ' ', el('span.small.muted', 'Opens in a new tab; print it from there (two A4 pages).'));
  const showStatus = (s) => status.replaceChildren(s
    ? el('div.banner.ok', el('strong', `Signed by ${s.user_name} (${s.user_role})`), el('div', `${fmt.when(s.signed_at)}: “${s.statement}”`))
    : el('div.banner.info', el('strong', 'Not signed'), el('div', 'A clinician reviews the report and the images, then signs it here.')));
  showStatus(signoff);
  const statement = el('textarea', { name: 'statement', rows: 2, maxlength: 500, placeholder: 'I have reviewed this report and the images.' });
  const btn = el('button.primary#sign', { type: 'submit' }, 'Sign the report');
  const form = el('form.panel.stack', el('h2', 'Sign-off'), status,
    field('Statement (optional)', statement, 'At most 500 characters. Your account, the time and this statement are recorded in the audit trail.'),
    el('div', btn), msg);
  form.hidden = false;
  btn.disabled = !!signoff || scan.state !== 'completed';
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    msg.replaceChildren();
    btn.disabled = true;
    try {
      showStatus(await api.signReport(id, statement.value.trim()));
      toast('ok', 'Report signed', `Scan #${id}`);
    } catch (err) {
      msg.append(errorBanner('The report was not signed', err));
      btn.disabled = false;
    }
  });
  view.append(el('div.row.spread', el('h1', `Report of scan #${id}`),
    el('a.button', { href: `#/scans/${id}/results` }, 'Results')), frame, form);
}
