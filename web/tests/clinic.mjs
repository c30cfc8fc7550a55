// Issue 23's console items, checked in the browser by web/tests/e2e.mjs on its own server and
// pages (no second scan where the first serves): the length field, the audit table's width, the
// checklist's patient position, the PACS panel and its resend, the report's sign-off and print CSS,
// the accounts page (disable, enable, API keys) and the patient's follow-up chart. Each function
// throws with what it saw when the console does not do what it says.

export function fail(msg) {
  throw new Error(msg);
}

/** A fetch of the API from the page (its session), JSON back; throws on an error status. */
export function apiFrom(page, method, path, body) {
  return page.evaluate(async ([m, p, b]) => {
    const r = await fetch('/api/v1' + p, { method: m, headers: b ? { 'Content-Type': 'application/json' } : {}, body: b ? JSON.stringify(b) : undefined });
    const j = await r.json().catch(() => null);
    if (!r.ok) throw new Error(`${m} ${p}: ${r.status} ${JSON.stringify(j)}`);
    return j;
  }, [method, path, body]);
}

/** The patient page's new-scan length: any whole millimetre in [1, 400] (a step of 5 from 1 made
 * 120 invalid, "nearest valid values 116 and 121"); outside it the form is not sent and the field
 * says why. The start too takes any whole millimetre. Leaves the length empty, the start 0. */
export async function lengthField(page, patientId) {
  const len = page.locator('#new-scan').getByLabel('Length (mm)');
  const probe = async (v) => {
    await len.fill(String(v));
    return len.evaluate((i) => ({ valid: i.validity.valid, message: i.validationMessage }));
  };
  for (const v of [120, 1, 233, 400]) {
    const s = await probe(v);
    if (!s.valid) fail(`the length field refuses ${v} mm: “${s.message}”`);
  }
  for (const [v, says] of [[0, /greater than or equal to 1\b/], [401, /less than or equal to 400\b/], [120.5, /valid value/]]) {
    const s = await probe(v);
    if (s.valid || !says.test(s.message)) fail(`the length field takes ${v} mm or says no clear why: ${JSON.stringify(s)}`);
  }
  const start = page.locator('#new-scan').getByLabel('Start above L5 (mm)');
  await start.fill('117');
  if (!(await start.evaluate((i) => i.validity.valid))) fail('the start field refuses 117 mm');
  await start.fill('0');
  const scans = async () => (await apiFrom(page, 'GET', `/scans?patient_id=${patientId}`)).total;
  const before = await scans();
  await probe(401);
  await page.locator('#new-scan').getByRole('button', { name: 'Create scan' }).click();
  await page.waitForTimeout(400);
  if (!/#\/patients\/\d+$/.test(page.url()) || (await scans()) !== before) fail(`a scan of 401 mm was sent: ${page.url()}`);
  const shown = await len.evaluate((i) => ({ focused: document.activeElement === i, message: i.validationMessage }));
  if (!shown.focused || !/400/.test(shown.message)) fail(`the refused length is not pointed out: ${JSON.stringify(shown)}`);
  await len.fill('');
}

/** The checklist names the configured patient position, not the other one. */
export async function checklistSays(page, position) {
  const text = await page.locator('label', { has: page.locator('input[name="check-positioned"]') }).textContent();
  const other = position === 'standing' ? 'prone' : 'standing';
  if (!text.includes(position) || text.includes(other)) fail(`with patient_position = "${position}" the checklist says “${text}”`);
  return text;
}

/** The results page's audit table fits: no sideways scroll of the page, the table inside its panel,
 * at each viewport size. Leaves the viewport at the last size. */
export async function auditFits(page, sizes) {
  await page.locator('table.audit tbody tr').first().waitFor();
  const seen = [];
  for (const [width, height] of sizes) {
    await page.setViewportSize({ width, height });
    await page.waitForTimeout(300);
    const m = await page.evaluate(() => {
      const d = document.documentElement, t = document.querySelector('table.audit'), p = t.closest('.panel');
      const tr = t.getBoundingClientRect(), pr = p.getBoundingClientRect();
      const cells = [...t.querySelectorAll('td')].map((c) => c.textContent.length);
      return { scrollWidth: d.scrollWidth, clientWidth: d.clientWidth, tableRight: Math.round(tr.right), panelRight: Math.round(pr.right),
        rows: t.tBodies[0].rows.length, longestCell: Math.max(...cells) };
    });
    seen.push({ width, height, ...m });
    if (m.scrollWidth > m.clientWidth || m.tableRight > m.panelRight || m.tableRight > m.clientWidth) {
      fail(`at ${width}×${height} the audit table does not fit the results page: ${JSON.stringify(m)}`);
    }
  }
  return seen;
}

/** Without a [pacs] table the results page says the results stay here, and offers no resend. */
export async function pacsDisabled(page) {
  const box = page.locator('#pacs');
  await box.locator('[data-pacs="disabled"]').waitFor();
  const text = await box.textContent();
  if (!/No PACS is configured/.test(text)) fail(`the PACS panel says: ${text}`);
  if (await box.locator('#pacs-resend').count()) fail('a resend is offered with no PACS configured');
}

/** With a PACS that refuses the connection: the page shows the failure and its error, and the
 * resend queues the results again (seen queued, then failed again, and in the audit trail). */
export async function pacsResend(page, scanId) {
  const box = page.locator('#pacs');
  await box.locator('[data-pacs="failed"]').waitFor({ timeout: 30000 });
  const failed = await box.textContent();
  if (!/Not stored in the PACS/.test(failed) || !/Last error:/.test(failed) || !/1 attempt\b/.test(failed)) fail(`the failed PACS send shows: ${failed}`);
  const resends = async () => (await apiFrom(page, 'GET', `/audit?target_kind=scan&target_id=${scanId}&per_page=100`)).items
    .filter((a) => a.action === 'pacs_resend').length;
  const before = await resends();
  await box.getByRole('button', { name: 'Send to the PACS again' }).click();
  await box.locator('[data-pacs="queued"]').waitFor({ timeout: 10000 });
  await box.locator('[data-pacs="failed"]').waitFor({ timeout: 30000 });
  const after = await resends();
  if (after !== before + 1) fail(`the audit trail has ${after - before} resends of scan ${scanId} from the button`);
  return failed;
}

/** The report page signed from a clinician's account (`pc`): not signed, signed, who signed shown
 * (and after a reload), no second signature; the printable report carries the signature and its
 * print CSS (A4 @page, the second page breaking before, no screen width). */
export async function signReport(pc, scanId, who) {
  await pc.goto(`${new URL(pc.url()).origin}/#/scans/${scanId}/report`);
  await pc.getByRole('heading', { name: `Report of scan #${scanId}` }).waitFor();
  const status = pc.locator('#signoff-status');
  await status.getByText('Not signed').waitFor();
  await pc.getByLabel('Statement (optional)').fill('Reviewed with the images in the console test.');
  await pc.getByRole('button', { name: 'Sign the report' }).click();
  const signedBy = `Signed by ${who.name} (${who.role})`;
  await status.getByText(signedBy).waitFor();
  if (!(await pc.locator('#sign').isDisabled())) fail('the report can be signed again');
  await pc.reload();
  await status.getByText(signedBy).waitFor();
  if (!/Reviewed with the images in the console test/.test(await status.textContent())) fail(`the statement is not shown: ${await status.textContent()}`);
  const [doc] = await Promise.all([pc.waitForEvent('popup'), pc.locator('#open-report').click()]);
  await doc.waitForLoadState();
  const body = await doc.locator('body').textContent();
  if (!body.includes(`Signed by ${who.name}`) || !body.includes(`scan #${scanId}`)) fail(`the printable report: ${body.slice(0, 400)}`);
  const css = async () => doc.evaluate(() => {
    const rules = [...document.styleSheets].flatMap((s) => [...s.cssRules]);
    const page = rules.find((r) => r instanceof CSSPageRule);
    return { page: page ? page.style.size : null, breakBefore: getComputedStyle(document.querySelector('.page2')).breakBefore,
      maxWidth: getComputedStyle(document.body).maxWidth, coronal: !!document.querySelector('img.coronal') };
  });
  await doc.emulateMedia({ media: 'print' });
  const print = await css();
  if (String(print.page).toLowerCase() !== 'a4' || print.breakBefore !== 'page' || print.maxWidth !== 'none' || !print.coronal) fail(`the report's print CSS: ${JSON.stringify(print)}`);
  await doc.close();
  return print;
}

/** Creates an account from the admin page. */
export async function createAccount(page, name, role, password) {
  const form = page.locator('#new-user');
  await form.getByLabel('Name').fill(name);
  await form.getByLabel('Role').selectOption(role);
  await form.getByLabel('Password').fill(password);
  await form.getByRole('button', { name: 'Create' }).click();
  await page.locator(`tr[data-user="${name}"]`).waitFor();
}

/** Logs in from the login page. */
export async function logIn(page, name, password) {
  await page.getByLabel('Name').fill(name);
  await page.getByLabel('Password').fill(password);
  await page.getByRole('button', { name: 'Log in' }).click();
}

/** The admin (`page`, on #/admin) disables `who`, logged in on `pc`: their session ends (the next
 * call is refused, the console goes to the login page and says so), they cannot log in; enabled
 * again, they can. `allowRefusals(on)` tells the caller's console-error filter that the 401s and the
 * 403 that follow are expected. */
export async function disableAndEnable(page, pc, who, allowRefusals) {
  await page.reload(); // the table as it is now, with the session `pc` opened
  const row = page.locator(`tr[data-user="${who.name}"]`);
  await row.waitFor();
  if (!/active/.test(await row.textContent()) || (await row.locator('td.num').textContent()) === '0') fail(`before: ${await row.textContent()}`);
  await row.getByRole('button', { name: 'Disable' }).click();
  await row.locator('.badge', { hasText: 'disabled' }).waitFor();
  if ((await row.locator('td.num').textContent()) !== '0') fail(`the disabled account keeps sessions: ${await row.textContent()}`);
  allowRefusals(true);
  await pc.getByRole('link', { name: 'Scans' }).click();
  await pc.waitForURL(/#\/login\?expired=1/);
  await pc.getByText('Your session ended').waitFor();
  const status = await pc.evaluate(async () => (await fetch('/api/v1/session')).status);
  if (status !== 401) fail(`the disabled account's session answers ${status}`);
  await logIn(pc, who.name, who.password);
  await pc.getByText(/account is disabled/).waitFor();
  allowRefusals(false);
  await row.getByRole('button', { name: 'Enable' }).click();
  await row.locator('.badge', { hasText: 'active' }).waitFor();
  await logIn(pc, who.name, who.password);
  await pc.waitForURL(/#\/scans$/);
  await pc.locator('#who', { hasText: `${who.name} (${who.role})` }).waitFor();
}

/** An API key made on the admin page is listed and works; revoked there, it is refused. */
export async function apiKeyListedAndRevoked(page, base, holder) {
  const form = page.locator('#new-key');
  await form.getByLabel('Holder').fill(holder);
  await form.getByRole('button', { name: 'Create' }).click();
  const key = (await form.locator('code').textContent()).trim();
  const row = page.locator(`tr[data-key="${holder}"]`);
  await row.waitFor();
  if (!/active/.test(await row.textContent())) fail(`the new key's row: ${await row.textContent()}`);
  const use = async () => (await fetch(`${base}/api/v1/scans`, { headers: { Authorization: `Bearer ${key}` } })).status;
  const before = await use();
  if (before !== 200) fail(`the new key is refused (${before})`);
  await row.getByRole('button', { name: 'Revoke' }).click();
  await row.getByText(/^revoked /).waitFor();
  if (await row.getByRole('button', { name: 'Revoke' }).count()) fail('a revoked key still offers Revoke');
  const after = await use();
  if (after !== 401) fail(`the revoked key answers ${after}`);
}

/** The patient page's follow-up: for each curve of the API's progression, a marker per visit at its
 * angle (higher angle, higher up), the table's visits and change, a progression flagged exactly
 * where the API says so. Returns what was drawn. */
export async function followUp(page, patientId) {
  await page.goto(`${new URL(page.url()).origin}/#/patients/${patientId}`);
  await page.locator('#progression svg.figure').waitFor();
  const want = await apiFrom(page, 'GET', `/patients/${patientId}/progression`);
  const drawn = await page.evaluate(() => {
    const box = document.querySelector('#progression');
    const markers = {};
    for (const c of box.querySelectorAll('svg.figure circle.point')) (markers[c.dataset.series] ||= []).push(Number(c.getAttribute('cy')));
    const rows = [...box.querySelectorAll('tbody tr')].map((r) => ({ progressed: r.dataset.progressed, cells: [...r.cells].map((c) => c.textContent) }));
    return { markers, rows, legend: [...box.querySelectorAll('svg .legend')].map((t) => t.textContent) };
  });
  if (drawn.rows.length !== want.curves.length) fail(`follow-up: ${want.curves.length} curves, ${drawn.rows.length} rows: ${JSON.stringify(drawn)}`);
  want.curves.forEach((c, i) => {
    const ys = drawn.markers[`${c.kind} ${c.side}`] || [];
    if (ys.length !== c.points.length) fail(`the ${c.kind} ${c.side} curve has ${c.points.length} visits, ${ys.length} markers drawn: ${JSON.stringify(drawn)}`);
    for (let a = 0; a < ys.length; a++) {
      for (let b = 0; b < ys.length; b++) {
        if (c.points[a].angle_deg > c.points[b].angle_deg + 0.5 && !(ys[a] < ys[b])) fail(`the ${c.kind} ${c.side} markers are not placed by angle: ${JSON.stringify({ c, ys })}`);
      }
    }
    const row = drawn.rows[i];
    const flagged = row.cells.some((t) => /Progressed \(≥ 5°\)/.test(t));
    if (row.progressed !== String(c.progressed) || flagged !== c.progressed) fail(`the ${c.kind} ${c.side} row's flag: ${JSON.stringify({ c, row })}`);
    if (row.cells[1] !== String(c.points.length)) fail(`the ${c.kind} ${c.side} row's visits: ${JSON.stringify(row)}`);
    if (c.progressed !== drawn.legend.some((t) => t === `${c.kind} ${c.side} (progressed)`)) fail(`the legend: ${JSON.stringify(drawn.legend)}`);
  });
  return { curves: want.curves.map((c) => ({ kind: c.kind, side: c.side, angles: c.points.map((q) => q.angle_deg), change: c.change_deg, progressed: c.progressed })), markers: drawn.markers };
}
