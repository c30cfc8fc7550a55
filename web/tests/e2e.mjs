// End-to-end test of the operator console in headless Chromium (Debian's /usr/bin/chromium driven
// by playwright-core):
//   node web/tests/e2e.mjs            (SPINESWEEP_BIN: the spinesweep binary, default target/debug/spinesweep)
// Starts `spinesweep serve` on a free port with a temporary data directory and the simulator at
// max speed, completes the first-run setup from the printed link, logs out and in, registers a
// patient, creates and starts a scan after the checklist, sees the force plot update and the 3D view
// render (its pixels sampled), aborts with Esc, sees the scan marked aborted (page and API), opens
// the results; records two demonstrations (one stopped), learns a profile from them, sees its
// figures drawn and creates a scan with it; fails on any console error. Screenshots go to target/console-e2e/ (SPINESWEEP_E2E_OUT).
// Issue 23's console items (web/tests/clinic.mjs) on the same server and browser: the length field
// takes any whole millimetre (120) and refuses out of range; the checklist names the configured
// patient position; the audit table fits at 1280 px and tablet widths; a completed whole-spine scan
// shows PACS "disabled" without a [pacs] table; a clinician's account made on #/admin signs its
// report from a second browser (the printable report's print CSS checked); the admin disables that
// account (its session ends), enables it, and makes, uses and revokes an API key. Then the server
// restarts on the same data directory with another back (right thoracic 25° → 35°), the patient
// prone and a PACS that does not answer: the checklist says prone, the failed send is shown and
// resent, and the patient's follow-up charts both visits with the progression flagged.
import { spawn } from 'node:child_process';
import { mkdirSync, mkdtempSync, readFileSync, rmSync, writeFileSync, existsSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { createServer } from 'node:net';
import { chromium } from 'playwright-core';
import * as clinic from './clinic.mjs';

const repo = resolve(dirname(fileURLToPath(import.meta.url)), '../..');
const bin = process.env.SPINESWEEP_BIN || join(repo, 'target/debug/spinesweep');
const out = process.env.SPINESWEEP_E2E_OUT || join(repo, 'target/console-e2e');
const chromiumPath = process.env.CHROMIUM || '/usr/bin/chromium';
const t0 = Date.now();
const log = (...a) => console.log(`[e2e ${((Date.now() - t0) / 1000).toFixed(1)} s]`, ...a);

function fail(msg) {
  throw new Error(msg);
}

/** config/default.toml with its [server] tables replaced by the test's: the phantom scanned, the
 * patient position the checklist names, and a [pacs] table when `pacs` is given. */
function testConfig(dataDir, { phantom, position, pacs }) {
  const text = readFileSync(join(repo, 'config/default.toml'), 'utf8');
  const kept = [];
  let inServer = false;
  for (const line of text.split('\n')) {
    const m = line.match(/^\s*\[\s*([A-Za-z0-9_.]+)\s*\]/);
    if (m) inServer = m[1] === 'server' || m[1].startsWith('server.');
    if (!inServer) kept.push(line);
  }
  const q = (p) => JSON.stringify(p);
  kept.push('', '[server]',
    'bind = "127.0.0.1:0"',
    `data_dir = ${q(dataDir)}`,
    `web_dir = ${q(join(repo, 'web'))}`,
    `phantom = ${q(join(repo, 'config/phantoms', phantom))}`,
    `urdf = ${q(join(repo, 'config/robots/xarm6.urdf'))}`,
    'speed = "max"',
    'rt_priority = 0',
    `patient_position = ${q(position)}`,
    '');
  if (pacs) {
    kept.push('[pacs]', `host = ${q(pacs.host)}`, `port = ${pacs.port}`, 'called_ae_title = "ORTHANC"',
      `timeout_s = ${pacs.timeout_s}`, 'max_attempts = 1', '');
  }
  return kept.join('\n');
}

/** `spinesweep serve` on `dir`'s data directory; ready once it listens (and, on a first start,
 * has printed the setup link). */
function startServer(dir, name, opts, { firstStart }) {
  const cfg = join(dir, `config-${name}.toml`);
  writeFileSync(cfg, testConfig(join(dir, 'data'), opts));
  if (!existsSync(bin)) fail(`no spinesweep binary at ${bin} (cargo build -p spinesweep-server, or set SPINESWEEP_BIN)`);
  const child = spawn(bin, ['serve', '--config', cfg], { stdio: ['ignore', 'pipe', 'pipe'], env: { ...process.env, RUST_LOG: 'warn' } });
  let stderr = '';
  const ready = new Promise((res, rej) => {
    const timer = setTimeout(() => rej(new Error(`the server (${name}) was not ready within 60 s:\n` + stderr)), 60000);
    child.stderr.on('data', (d) => {
      stderr += d.toString();
      const link = stderr.match(/create the admin account at (http:\/\/\S+\/setup\?token=[0-9a-f]+)/);
      const listening = stderr.match(/listening on (http:\/\/\S+)/);
      if ((link || !firstStart) && listening) { clearTimeout(timer); res({ link: link && link[1], base: listening[1] }); }
    });
    child.on('exit', (code) => { clearTimeout(timer); rej(new Error(`the server (${name}) exited (${code}) before it was ready:\n${stderr}`)); });
  });
  child.stdout.on('data', () => {});
  const exited = new Promise((r) => child.once('exit', r));
  /** SIGTERM, then the log saved; resolves once it has exited (or after 5 s). */
  const stop = async () => {
    if (child.exitCode === null && child.signalCode === null) child.kill('SIGTERM');
    await Promise.race([exited, new Promise((r) => setTimeout(r, 5000))]);
    writeFileSync(join(out, `server-${name}.log`), stderr);
  };
  return { child, ready, stop };
}

/** A TCP port that accepts connections and never answers: a PACS that does not respond, so each
 * send waits for its timeout and then fails (the resend is seen queued first). */
function silentPacs() {
  const held = [];
  const srv = createServer((sock) => { held.push(sock); sock.on('error', () => {}); });
  return new Promise((res) => srv.listen(0, '127.0.0.1', () => res({
    host: '127.0.0.1', port: srv.address().port, timeout_s: 3,
    close: () => { held.forEach((s) => s.destroy()); srv.close(); },
  })));
}

async function main() {
  mkdirSync(out, { recursive: true });
  rmSync(join(out, 'failure.png'), { force: true }); // from an earlier failed run
  const dir = mkdtempSync(join(tmpdir(), 'spinesweep-console-e2e-'));
  // The first visit scans a right thoracic 25° back with the patient standing, and no PACS; the
  // second (the server restarted on the same data directory) a right thoracic 35° one, lying prone,
  // with a PACS that does not answer.
  let server = startServer(dir, 'first', { phantom: 'right-thoracic-25.toml', position: 'standing' }, { firstStart: true });
  let browser, page, pacs;
  const problems = [];
  try {
    const { link, base } = await server.ready;
    log('server at', base);
    browser = await chromium.launch({
      executablePath: chromiumPath,
      headless: true,
      args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
    });
    page = await browser.newPage({ viewport: { width: 1280, height: 800 } });
    let expect401 = false; // the wrong-password step answers 401, which Chromium logs
    /** Fails the run on the page's console errors (but the refusals `refused()` says are expected),
     * uncaught errors and failed requests. */
    const watch = (p, who, refused) => {
      p.on('console', (m) => {
        if (m.type() !== 'error') return;
        if (refused() && /status of 40[13]/.test(m.text())) return;
        problems.push(`${who}: console error: ${m.text()}`);
      });
      p.on('pageerror', (e) => problems.push(`${who}: page error: ${e.message}`));
      p.on('requestfailed', (r) => {
        const f = r.failure();
        // A WebSocket or fetch cut by a navigation is not an error of the page.
        if (f && !/ERR_ABORTED/.test(f.errorText)) problems.push(`${who}: request failed: ${r.url()} ${f.errorText}`);
      });
    };
    watch(page, 'admin', () => expect401);
    const shot = async (name) => { await page.screenshot({ path: join(out, name + '.png') }); log('screenshot', name); };

    // First-run setup from the printed link.
    await page.goto(link);
    await page.waitForURL(/#\/setup$/);
    await page.getByLabel('Administrator name').fill('admin');
    await page.getByLabel('Password', { exact: true }).fill('correct horse battery');
    await page.getByLabel('Password again').fill('correct horse battery');
    await shot('01-setup');
    await page.getByRole('button', { name: 'Create the admin account' }).click();
    await page.waitForURL(/#\/patients$/);
    await page.getByRole('heading', { name: 'Patients' }).waitFor();
    log('setup done');

    // Log out and in again.
    await page.getByRole('button', { name: 'Log out' }).click();
    await page.waitForURL(/#\/login/);
    await page.getByLabel('Name').fill('admin');
    await page.getByLabel('Password').fill('wrong password!');
    expect401 = true;
    await page.getByRole('button', { name: 'Log in' }).click();
    await page.getByText('Wrong name or password').waitFor();
    expect401 = false;
    await page.getByLabel('Password').fill('correct horse battery');
    await shot('02-login');
    await page.getByRole('button', { name: 'Log in' }).click();
    await page.waitForURL(/#\/patients$/);
    log('logged in');

    // Register a patient (keyboard: the form is filled by focus and typing).
    await page.getByRole('link', { name: 'New patient' }).click();
    await page.waitForURL(/#\/patients\/new$/);
    await page.getByLabel('Pseudonym').fill('E2E-001');
    await page.getByLabel('Name', { exact: true }).fill('Test Patient');
    await page.getByLabel('Date of birth').fill('2008-04-12');
    await page.getByLabel('Sex').selectOption('female');
    await page.getByLabel('Height (cm)').fill('165');
    await page.getByLabel('Weight (kg)').fill('55');
    const bmi = await page.locator('#bmi').textContent();
    if (bmi !== '20.2') fail(`BMI shown ${bmi}, expected 20.2`);
    const force = await page.locator('#policy-force').textContent();
    if (force !== '10.0 N') fail(`proposed setpoint ${force}, expected 10.0 N`);
    await page.getByLabel('Weight (kg)').press('Enter');
    await page.waitForURL(/#\/patients\/\d+$/);
    await page.getByRole('heading', { name: 'Patient E2E-001' }).waitFor();
    await page.locator('#policy-force').filter({ hasText: '10.0 N' }).waitFor();
    const patientId = Number(page.url().match(/#\/patients\/(\d+)$/)[1]);
    await shot('03-patient');
    // Issue 23: any whole millimetre of length in range (120 mm was refused); out of range, refused
    // with the range said.
    await clinic.lengthField(page, patientId);
    log('length field: 120 mm taken, 0, 401 and 120.5 refused');
    // The list finds it.
    log('patient registered');

    // Create a scan with the policy's setpoint, slow enough (1 mm/s: a 400 s sweep, several times
    // the wall time the test needs even at max speed) to be still running when it is aborted.
    // An override outside the clamp is refused by the server's preview, and the field says so.
    await page.getByLabel('Force setpoint (N)').fill('25');
    await page.getByText('must be in [3, 20] N').waitFor();
    await page.getByLabel('Force setpoint (N)').fill('');
    await page.getByLabel('Speed (mm/s)').fill('1');
    await page.locator('#new-scan').getByRole('button', { name: 'Create scan' }).click();
    await page.waitForURL(/#\/scans\/\d+$/);
    const scanId = Number(page.url().match(/#\/scans\/(\d+)$/)[1]);
    await page.locator('#robot-view canvas[data-ready="1"]').waitFor({ timeout: 60000 });
    // The 3D view draws what the server configures: the URDF it serves, the phantom's back as a mesh
    // of its height field, the scan's plan (compared with the API's own answers), in skin and band
    // colours on the canvas.
    const served = await page.evaluate(async (id) => {
      const get = async (p) => { const r = await fetch('/api/v1' + p); if (!r.ok) throw new Error(`${p}: ${r.status}`); return r; };
      const sc = await (await get('/robot/scene')).json();
      const pl = await (await get(`/scans/${id}/plan`)).json();
      const f5 = (v) => v.map((x) => x.toFixed(5)).join(',');
      const res = performance.getEntriesByType('resource').map((e) => new URL(e.name).pathname);
      return {
        phantom: sc.phantom.name, points: sc.skin.points.length, triangles: 2 * (sc.skin.rows - 1) * (sc.skin.cols - 1),
        planStart: f5(pl.start), planEnd: f5(pl.end), planPoints: pl.points.length,
        urdfFromApi: res.includes('/api/v1/robot/description'), urdfStatic: res.includes('/robot/xarm6.urdf'),
      };
    }, scanId);
    const drawn = await page.evaluate(() => {
      const v = document.querySelector('#robot-view'), c = v.querySelector('canvas');
      return { ...v.dataset, l5Px: c.dataset.l5Px, t1Px: c.dataset.t1Px, caption: document.querySelector('#view-caption').textContent };
    });
    log('3D scene:', JSON.stringify({ served, drawn }));
    if (served.phantom !== 'right-thoracic-25' || drawn.phantom !== served.phantom) fail(`the 3D view's phantom is ${drawn.phantom}, the server's ${served.phantom}`);
    if (Number(drawn.scenePoints) !== served.points || Number(drawn.backVertices) !== served.points || Number(drawn.backTriangles) !== served.triangles) {
      fail(`the back mesh is not the server's height field: ${JSON.stringify({ served, drawn })}`);
    }
    if (drawn.planStart !== served.planStart || drawn.planEnd !== served.planEnd || Number(drawn.planPoints) !== served.planPoints) {
      fail(`the planned range is not the server's plan: ${JSON.stringify({ served, drawn })}`);
    }
    if (!served.urdfFromApi || served.urdfStatic) fail(`the arm was not built from /api/v1/robot/description: ${JSON.stringify(served)}`);
    if (!/phantom right-thoracic-25/.test(drawn.caption) || !/Planned range 0–400 mm/.test(drawn.caption)) fail(`the view's caption: ${drawn.caption}`);
    await page.waitForTimeout(500);
    const ink = await page.evaluate(() => {
      const c = document.querySelector('#robot-view canvas');
      const W = c.clientWidth, H = c.clientHeight;
      const t = document.createElement('canvas');
      t.width = W; t.height = H;
      const g = t.getContext('2d');
      g.drawImage(c, 0, 0, W, H);
      const d = g.getImageData(0, 0, W, H).data;
      const at = (s) => s.split(',').map(Number);
      const [l5, t1] = [at(c.dataset.l5Px), at(c.dataset.t1Px)];
      let skin = 0, band = 0, bandNearAxis = 0, skinNearAxis = 0;
      const near = (x, y) => {
        // Within 40 px of the segment L5–T1 as drawn.
        const dx = t1[0] - l5[0], dy = t1[1] - l5[1];
        const u = Math.max(0, Math.min(1, ((x - l5[0]) * dx + (y - l5[1]) * dy) / (dx * dx + dy * dy || 1)));
        return Math.hypot(x - l5[0] - u * dx, y - l5[1] - u * dy) < 40;
      };
      for (let y = 0; y < H; y++) {
        for (let x = 0; x < W; x++) {
          const i = 4 * (y * W + x), r = d[i], gg = d[i + 1], b = d[i + 2];
          const isSkin = r > 150 && r - gg > 8 && gg - b > 4 && r - b > 18;
          const isBand = b - r > 40 && b > 120;
          if (isSkin) { skin++; if (near(x, y)) skinNearAxis++; }
          if (isBand) { band++; if (near(x, y)) bandNearAxis++; }
        }
      }
      const inside = (p) => p[0] >= 0 && p[0] <= W && p[1] >= 0 && p[1] <= H;
      return { W, H, skin: skin / (W * H), band: band / (W * H), skinNearAxis, bandNearAxis, l5In: inside(l5), t1In: inside(t1) };
    });
    log('3D ink:', JSON.stringify(ink));
    if (!ink.l5In || !ink.t1In) fail(`L5 or T1 is drawn outside the 3D view: ${JSON.stringify({ ink, drawn })}`);
    if (ink.skin < 0.03 || ink.skinNearAxis < 200) fail(`the back's skin is hardly drawn: ${JSON.stringify(ink)}`);
    if (ink.band < 0.003 || ink.bandNearAxis < 100) fail(`the planned band is hardly drawn along the spine: ${JSON.stringify(ink)}`);
    await page.locator('#robot-view').screenshot({ path: join(out, '04a-scene-back-and-plan.png') });
    log('screenshot', '04a-scene-back-and-plan');
    const start = page.locator('#start');
    if (!(await start.isDisabled())) fail('Start is enabled before the checklist');
    log('checklist:', await clinic.checklistSays(page, 'standing'));
    // The checklist and Start by keyboard: Space ticks, Tab moves on, the focus is visible.
    await page.locator('input[name="check-gel"]').focus();
    await page.keyboard.press('Space');
    await page.keyboard.press('Tab');
    await page.keyboard.press('Space');
    if (!(await start.isDisabled())) fail('Start is enabled with the checklist incomplete');
    await page.keyboard.press('Tab');
    await page.keyboard.press('Space');
    if (await start.isDisabled()) fail('Start is still disabled after the checklist');
    await page.keyboard.press('Tab');
    const focus = await page.evaluate(() => {
      const a = document.activeElement;
      const st = getComputedStyle(a);
      return { id: a.id, outline: st.outlineStyle, width: parseFloat(st.outlineWidth) };
    });
    if (focus.id !== 'start') fail(`Tab after the checklist focused #${focus.id}, not Start`);
    if (focus.outline === 'none' || !(focus.width >= 2)) fail(`the focused Start button shows no focus ring: ${JSON.stringify(focus)}`);
    await shot('04-checklist');
    await page.keyboard.press('Enter');
    await page.locator('[data-state="running"]').first().waitFor({ timeout: 20000 });
    log(`scan ${scanId} running`);
    const fits = await page.evaluate(() => {
      const r = document.querySelector('#abort').getBoundingClientRect();
      return { abortVisible: r.top >= 0 && r.bottom <= innerHeight && r.right <= innerWidth, hscroll: document.documentElement.scrollWidth > innerWidth };
    });
    if (!fits.abortVisible || fits.hscroll) fail(`at 1280×800 the scan page does not fit: ${JSON.stringify(fits)}`);

    // The force plot updates.
    const samples = async () => Number((await page.locator('#force-plot').getAttribute('data-samples')) || 0);
    await page.waitForFunction(() => Number(document.querySelector('#force-plot')?.dataset.samples || 0) > 25, null, { timeout: 60000 });
    const s1 = await samples();
    await page.waitForFunction((n) => Number(document.querySelector('#force-plot')?.dataset.samples || 0) > n + 25, s1, { timeout: 60000 });
    const s2 = await samples();
    log(`force plot: ${s1} → ${s2} samples`);
    const plotInk = await page.evaluate(() => {
      const c = document.querySelector('#force-plot');
      const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      let blue = 0;
      for (let i = 0; i < d.length; i += 4) if (d[i + 2] > 150 && d[i] < 90 && d[i + 3] > 0) blue++;
      return blue;
    });
    if (plotInk < 20) fail(`the force plot has no measured-force line (${plotInk} blue pixels)`);

    // Wait for the probe to be on the back (sweep) if it gets there soon, for a telling screenshot.
    await page.waitForFunction(() => /sweep/.test(document.querySelector('#fig-activity')?.textContent || ''), null, { timeout: 45000 })
      .then(() => log('sweeping'), () => log('not sweeping yet; going on'));
    await page.waitForTimeout(1500);

    // The 3D canvas renders: sample its pixels.
    const px = await page.evaluate(() => {
      const c = document.querySelector('#robot-view canvas');
      const w = 160, h = Math.round((160 * c.height) / c.width);
      const t = document.createElement('canvas');
      t.width = w; t.height = h;
      const g = t.getContext('2d');
      g.drawImage(c, 0, 0, w, h);
      const d = g.getImageData(0, 0, w, h).data;
      const colours = new Set();
      let off = 0;
      for (let i = 0; i < d.length; i += 4) {
        colours.add((d[i] >> 3) << 10 | (d[i + 1] >> 3) << 5 | (d[i + 2] >> 3));
        // Background 0xe9eef4.
        if (Math.abs(d[i] - 0xe9) + Math.abs(d[i + 1] - 0xee) + Math.abs(d[i + 2] - 0xf4) > 24) off++;
      }
      return { colours: colours.size, fraction: off / (w * h), frames: Number(c.dataset.frames || 0) };
    });
    log('3D canvas:', JSON.stringify(px));
    if (px.fraction < 0.05 || px.colours < 20) fail(`the 3D canvas looks blank: ${JSON.stringify(px)}`);
    const usFrames = Number((await page.locator('#us').getAttribute('data-frames')) || 0);
    log(`ultrasound frames shown: ${usFrames}`);
    await shot('05-scan-running');

    // Abort with Esc.
    const state = await page.evaluate(async (id) => (await (await fetch(`/api/v1/scans/${id}`)).json()).state, scanId);
    if (state !== 'running') fail(`the scan is ${state} before the abort (it should still be running)`);
    await page.keyboard.press('Escape');
    await page.locator('#end-banner').filter({ hasText: 'Scan aborted' }).waitFor({ timeout: 20000 });
    await page.locator('h1 [data-state="aborted"]').waitFor();
    const after = await page.evaluate(async (id) => (await (await fetch(`/api/v1/scans/${id}`)).json()).state, scanId);
    if (after !== 'aborted') fail(`the server has the scan ${after} after the abort`);
    log('aborted');
    await page.waitForTimeout(1000);
    await shot('06-scan-aborted');

    // Tablet width.
    await page.setViewportSize({ width: 800, height: 1180 });
    await page.waitForTimeout(500);
    const tablet = await page.evaluate(() => ({ hscroll: document.documentElement.scrollWidth > innerWidth, abortTop: document.querySelector('#abort').getBoundingClientRect().top }));
    if (tablet.hscroll || tablet.abortTop > 600) fail(`at tablet width the scan page scrolls sideways or hides Abort: ${JSON.stringify(tablet)}`);
    await shot('07-scan-tablet');
    await page.setViewportSize({ width: 1280, height: 800 });

    // Results.
    await page.locator('#end-banner').getByRole('link', { name: /results/ }).click();
    await page.waitForURL(/#\/scans\/\d+\/results$/);
    await page.getByRole('heading', { name: `Results of scan #${scanId}` }).waitFor();
    await page.getByRole('cell', { name: 'aborted', exact: true }).first().waitFor();
    // An aborted scan has no reconstruction, and the page says why.
    await page.getByText(/No reconstruction: .*abort/i).waitFor();
    await page.getByRole('link', { name: /Full recording \(MCAP/ }).waitFor();
    await page.waitForTimeout(1500);
    await shot('08-results');
    // Issue 23: the audit trail fits the results page at 1280 px and at tablet widths.
    log('audit table:', JSON.stringify(await clinic.auditFits(page, [[1280, 800], [820, 1180], [768, 1024]])));
    await shot('08a-results-tablet');
    await page.setViewportSize({ width: 1280, height: 800 });

    // A scan that completes (through the API, the whole spine at 10 mm/s): its results page shows
    // the reconstruction made while it ran, and the annotated coronal image loads. It is the first
    // visit of the follow-up and the report signed below.
    const doneId = await page.evaluate(async (abortedId) => {
      const call = async (method, path, body) => {
        const r = await fetch('/api/v1' + path, { method, headers: body ? { 'Content-Type': 'application/json' } : {}, body: body ? JSON.stringify(body) : undefined });
        const j = await r.json().catch(() => null);
        if (!r.ok) throw new Error(`${method} ${path}: ${r.status} ${JSON.stringify(j)}`);
        return j;
      };
      const { patient_id } = await call('GET', `/scans/${abortedId}`);
      const s = await call('POST', '/scans', { patient_id, speed_mm_s: 10, start_mm: 0 });
      await call('POST', `/scans/${s.id}/start`);
      const t = Date.now();
      while (Date.now() - t < 300e3) {
        const r = await call('GET', `/scans/${s.id}/results`);
        if (r.status !== 'pending') return { id: s.id, status: r.status, reason: r.reason, s: (Date.now() - t) / 1000 };
        await new Promise((res) => setTimeout(res, 500));
      }
      return { id: s.id, status: 'pending after 300 s' };
    }, scanId);
    log(`full scan ${doneId.id}: results ${doneId.status} after ${doneId.s} s`);
    if (doneId.status !== 'ready') fail(`the completed scan's results are ${doneId.status}: ${doneId.reason}`);
    await page.goto(`${new URL(page.url()).origin}/#/scans/${doneId.id}/results`);
    await page.getByRole('heading', { name: 'Reconstruction' }).waitFor();
    await page.locator('img.coronal-image').waitFor();
    await page.waitForFunction(() => { const i = document.querySelector('img.coronal-image'); return i && i.complete && i.naturalWidth > 0; }, null, { timeout: 20000 });
    await page.getByRole('link', { name: 'Coronal image (DICOM Secondary Capture)' }).waitFor();
    log('completed scan: results shown');
    await shot('08b-results-reconstruction');
    await clinic.pacsDisabled(page);
    log('PACS: disabled, no resend offered');

    // Issue 23's accounts and report: the admin makes a clinician's account on #/admin; the
    // clinician (a second browser) signs the report; the admin disables and enables the account,
    // and makes, lists and revokes an API key.
    const origin = new URL(page.url()).origin;
    await page.getByRole('link', { name: 'Accounts' }).click();
    await page.getByRole('heading', { name: 'Accounts and API keys' }).waitFor();
    const clinician = { name: 'dr-lee', role: 'operator', password: 'clinician pass 1' };
    await clinic.createAccount(page, clinician.name, clinician.role, clinician.password);
    const clinicianCtx = await browser.newContext({ viewport: { width: 1280, height: 800 } });
    const pc = await clinicianCtx.newPage();
    let clinicianRefused = false;
    watch(pc, 'clinician', () => clinicianRefused);
    await pc.goto(`${origin}/#/login`);
    await clinic.logIn(pc, clinician.name, clinician.password);
    await pc.waitForURL(/#\/patients$/);
    log('report print CSS:', JSON.stringify(await clinic.signReport(pc, doneId.id, clinician)));
    await pc.screenshot({ path: join(out, '08c-report-signed.png') });
    const signed = (await clinic.apiFrom(page, 'GET', `/audit?target_kind=scan&target_id=${doneId.id}&per_page=100`)).items
      .filter((a) => a.action === 'sign').map((a) => a.actor_name);
    if (signed.join() !== clinician.name) fail(`the audit trail's sign-offs of scan ${doneId.id}: ${JSON.stringify(signed)}`);
    await clinic.disableAndEnable(page, pc, clinician, (on) => { clinicianRefused = on; });
    log('account disabled (session ended, login refused) and enabled');
    await clinic.apiKeyListedAndRevoked(page, origin, 'tablet-e2e');
    await shot('08d-accounts');
    await clinicianCtx.close();
    log('API key listed, used and revoked');
    // The follow-up after one visit: each curve a lone marker.
    const visit1 = await clinic.followUp(page, patientId);
    log('follow-up, one visit:', JSON.stringify(visit1));
    if (!visit1.curves.some((c) => c.kind === 'thoracic' && c.side === 'right' && c.angles.length === 1)) fail(`no right thoracic curve at the first visit: ${JSON.stringify(visit1)}`);

    // The patient list and search.
    await page.getByRole('link', { name: 'Patients', exact: true }).click();
    await page.getByLabel('Search patients').fill('E2E');
    await page.getByRole('link', { name: 'E2E-001' }).waitFor();

    // Demonstrations (issue 9): one recorded whole from the keyboard (Enter in the form), a second
    // stopped once the arm has been in manual mode for 4 s (Stop has the focus; Enter), both listed.
    await page.getByRole('link', { name: 'Demonstrations' }).click();
    await page.getByRole('heading', { name: 'Demonstrations', level: 1 }).waitFor();
    await page.getByLabel('Length (mm)').fill('60');
    await page.getByLabel('Length (mm)').press('Enter');
    await page.locator('#record-ended').filter({ hasText: 'recorded' }).waitFor({ timeout: 120000 });
    log('demonstration 1:', await page.locator('#record-ended').textContent());
    await page.getByLabel('Length (mm)').fill('300');
    await page.getByLabel('Pace (mm/s)').fill('2');
    await page.getByLabel('Seed').fill('7');
    await page.keyboard.press('Tab');
    const recFocus = await page.evaluate(() => { const a = document.activeElement, st = getComputedStyle(a); return { id: a.id, outline: st.outlineStyle, width: parseFloat(st.outlineWidth) }; });
    if (recFocus.id !== 'record') fail(`Tab after the seed focused #${recFocus.id}, not Record`);
    if (recFocus.outline === 'none' || !(recFocus.width >= 2)) fail(`the focused Record button shows no focus ring: ${JSON.stringify(recFocus)}`);
    await page.keyboard.press('Enter');
    await page.locator('#live-activity').filter({ hasText: /manual mode for ([4-9]|\d\d)/ }).waitFor({ timeout: 120000 });
    if ((await page.evaluate(() => document.activeElement.id)) !== 'stop') fail('Stop does not have the focus while recording');
    await shot('09-demonstration-recording');
    await page.keyboard.press('Enter');
    await page.locator('#record-ended').filter({ hasText: 'stopped' }).waitFor({ timeout: 30000 });
    log('demonstration 2:', await page.locator('#record-ended').textContent());
    const demos = await page.evaluate(async () => (await (await fetch('/api/v1/demonstrations')).json()).items);
    if (demos.length !== 2 || demos.some((d) => d.state !== 'recorded')) fail(`demonstrations: ${JSON.stringify(demos.map((d) => [d.id, d.state, d.samples]))}`);
    const [second, first] = demos;
    if (second.outcome !== 'stopped' || second.samples < 10) fail(`the stopped demonstration: ${JSON.stringify(second)}`);
    await page.getByRole('link', { name: 'CSV' }).first().waitFor();

    // Learn a profile from both (the checkboxes ticked by keyboard).
    await page.getByLabel(`Use demonstration #${first.id}`).focus();
    await page.keyboard.press('Space');
    await page.getByLabel(`Use demonstration #${second.id}`).focus();
    await page.keyboard.press('Space');
    await page.locator('#chosen').filter({ hasText: `#${first.id}` }).waitFor();
    await page.getByLabel('Profile name').fill('e2e-two-strokes');
    await page.getByLabel('Components per mixture').fill('3');
    await shot('10-demonstrations');
    await page.getByLabel('Components per mixture').press('Enter');
    await page.waitForURL(/#\/profiles\/\d+$/, { timeout: 60000 });
    await page.getByRole('heading', { name: 'Profile e2e-two-strokes' }).waitFor();
    await page.locator('#stiffness svg.figure').nth(1).waitFor();
    const figs = await page.evaluate(() => ({
      position: document.querySelectorAll('#channel-position svg.figure').length,
      demoLines: document.querySelectorAll('#channel-position polyline.demo').length,
      bands: document.querySelectorAll('#channel-position polygon.band').length,
      ellipses: document.querySelectorAll('#channel-position polygon.ellipse').length,
      means: [...document.querySelectorAll('#channel-position polyline.gmr-mean')].map((l) => l.getAttribute('points').split(' ').length),
      stiffness: [...document.querySelectorAll('#stiffness svg.figure')].map((s) => s.querySelectorAll('polyline').length),
      hscroll: document.documentElement.scrollWidth > innerWidth,
    }));
    log('profile figures:', JSON.stringify(figs));
    if (figs.position !== 3 || figs.demoLines !== 6 || figs.bands !== 3 || figs.ellipses !== 9 || figs.means.some((n) => n < 50)) fail(`the position figure is incomplete: ${JSON.stringify(figs)}`);
    if (figs.stiffness.length !== 2 || figs.stiffness.some((n) => n !== 3)) fail(`the stiffness figure is incomplete: ${JSON.stringify(figs)}`);
    if (figs.hscroll) fail('at 1280×800 the profile page scrolls sideways');
    await shot('11-profile');
    await page.locator('#channel-orientation summary').focus();
    await page.keyboard.press('Enter');
    await page.locator('#channel-orientation svg.figure').nth(2).waitFor();
    await page.setViewportSize({ width: 800, height: 1180 });
    await page.waitForTimeout(300);
    if (await page.evaluate(() => document.documentElement.scrollWidth > innerWidth)) fail('at tablet width the profile page scrolls sideways');
    await shot('12-profile-tablet');
    await page.getByRole('link', { name: 'Demonstrations' }).click();
    await page.locator('#demo-list table').waitFor();
    if (await page.evaluate(() => document.documentElement.scrollWidth > innerWidth)) fail('at tablet width the demonstrations page scrolls sideways');
    await shot('13-demonstrations-tablet');
    await page.setViewportSize({ width: 1280, height: 800 });
    // A scan can be created with it from a patient's page.
    await page.getByRole('link', { name: 'Patients', exact: true }).click();
    await page.getByRole('link', { name: 'E2E-001' }).click();
    await page.locator('select[name="profile_id"] option', { hasText: 'e2e-two-strokes' }).waitFor({ state: 'attached' });
    const option = (await page.locator('select[name="profile_id"] option').allTextContents()).find((t) => t.startsWith('e2e-two-strokes'));
    await page.getByLabel('Impedance profile').selectOption({ label: option });
    await page.getByLabel('Length (mm)').fill('120');
    await page.getByLabel('Speed (mm/s)').fill('10');
    await page.locator('#new-scan').getByRole('button', { name: 'Create scan' }).click();
    await page.waitForURL(/#\/scans\/\d+$/);
    const withProfile = await page.evaluate(async () => {
      const id = Number(location.hash.match(/scans\/(\d+)/)[1]);
      const s = await (await fetch(`/api/v1/scans/${id}`)).json();
      const profiles = (await (await fetch('/api/v1/profiles')).json()).items;
      return { scan: s.profile_id, profile: profiles[0].id, length: s.length_mm };
    });
    if (withProfile.scan !== withProfile.profile) fail(`the scan was created with profile ${withProfile.scan}, not ${withProfile.profile}`);
    if (withProfile.length !== 120) fail(`the scan was created ${withProfile.length} mm long, not 120`);
    log('a scan created with the learned profile, 120 mm long');

    // The second visit: the server restarted on the same data directory with another back (a right
    // thoracic curve of 35°), the patient prone, and a PACS that does not answer. The console's
    // checklist says prone; the results page shows the failed send and resends it; the patient's
    // follow-up has two visits of the right thoracic curve, the 10° increase flagged.
    await page.goto('about:blank');
    await server.stop();
    pacs = await silentPacs();
    server = startServer(dir, 'second', { phantom: 'double-rt35-ll30.toml', position: 'prone', pacs }, { firstStart: false });
    const base2 = (await server.ready).base;
    log('server restarted at', base2);
    await page.goto(`${base2}/#/login`);
    await clinic.logIn(page, 'admin', 'correct horse battery');
    await page.waitForURL(/#\/patients$/);
    await page.goto(`${base2}/#/patients/${patientId}`);
    await page.getByLabel('Speed (mm/s)').fill('10');
    await page.locator('#new-scan').getByRole('button', { name: 'Create scan' }).click();
    await page.waitForURL(/#\/scans\/\d+$/);
    const visit2Id = Number(page.url().match(/#\/scans\/(\d+)$/)[1]);
    log('checklist:', await clinic.checklistSays(page, 'prone'));
    for (const c of await page.locator('input[name^="check-"]').all()) await c.check();
    await page.locator('#start').click();
    await page.locator('[data-state="running"]').first().waitFor({ timeout: 20000 });
    // Off the live page while it sweeps (the 3D view's software rendering would slow the simulator).
    await page.getByRole('link', { name: 'Patients', exact: true }).click();
    const t2 = Date.now();
    for (;;) {
      const r = await clinic.apiFrom(page, 'GET', `/scans/${visit2Id}/results`);
      if (r.status === 'ready') break;
      if (r.status !== 'pending' || Date.now() - t2 > 300e3) fail(`the second visit's results: ${JSON.stringify(r)}`);
      await page.waitForTimeout(500);
    }
    log(`second visit: scan ${visit2Id}, results ready after ${(Date.now() - t2) / 1000} s`);
    await page.goto(`${base2}/#/scans/${visit2Id}/results`);
    await page.getByRole('heading', { name: 'Reconstruction' }).waitFor();
    log('PACS:', await clinic.pacsResend(page, visit2Id));
    await shot('14-results-pacs-failed');
    const visit2 = await clinic.followUp(page, patientId);
    log('follow-up, two visits:', JSON.stringify(visit2));
    const thoracic = visit2.curves.find((c) => c.kind === 'thoracic' && c.side === 'right');
    if (!thoracic || thoracic.angles.length !== 2 || !thoracic.progressed) fail(`the right thoracic curve from 25° to 35° is not a progression: ${JSON.stringify(visit2)}`);
    await page.locator('#progression').scrollIntoViewIfNeeded();
    await shot('15-follow-up');

    if (problems.length) fail('the page reported problems:\n  ' + problems.join('\n  '));
    log('passed');
  } catch (e) {
    if (page) await page.screenshot({ path: join(out, 'failure.png') }).catch(() => {});
    if (problems.length) e.message += '\nthe page reported:\n  ' + problems.join('\n  ');
    throw e;
  } finally {
    if (browser) await browser.close().catch(() => {});
    await server.stop();
    if (pacs) pacs.close();
    // SPINESWEEP_E2E_KEEP=1 keeps the data directory (its path is printed), to look at afterwards.
    if (process.env.SPINESWEEP_E2E_KEEP) log('data directory kept:', dir);
    else rmSync(dir, { recursive: true, force: true });
  }
}

main().then(() => process.exit(0), (e) => {
  console.error('[e2e] FAILED:', e.message);
  process.exit(1);
});
