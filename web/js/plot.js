// A strip chart on a 2D canvas: a few series over the last `windowS` seconds of a time axis, the
// y range fitted to what is shown (with a minimum span). Small on purpose: the console plots two
// charts of 2 series at 50 Hz, which a plotting library would not do better.

export class StripChart {
  constructor(canvas, { series, windowS = 30, minSpan = 1, unit = '', fixedMin = null, capacity = 20000 }) {
    this.canvas = canvas;
    this.ctx = canvas.getContext('2d');
    this.series = series; // [{ label, color, dash? }]
    this.windowS = windowS;
    this.minSpan = minSpan;
    this.unit = unit;
    this.fixedMin = fixedMin;
    this.cap = capacity;
    this.t = new Float64Array(capacity);
    this.v = series.map(() => new Float64Array(capacity));
    this.start = 0;
    this.len = 0;
    this.count = 0; // samples ever pushed
    this.dirty = true;
    this.raf = 0;
  }

  push(t, values) {
    if (this.len > 0 && t < this.t[(this.start + this.len - 1) % this.cap]) this.reset(); // a new clock
    const i = (this.start + this.len) % this.cap;
    this.t[i] = t;
    for (let k = 0; k < this.v.length; k++) this.v[k][i] = values[k];
    if (this.len < this.cap) this.len++;
    else this.start = (this.start + 1) % this.cap;
    // Drop what has left the window.
    while (this.len > 1 && this.t[this.start] < t - this.windowS - 1) {
      this.start = (this.start + 1) % this.cap;
      this.len--;
    }
    this.count++;
    this.schedule();
  }

  reset() { this.start = 0; this.len = 0; this.schedule(); }

  schedule() {
    if (this.raf) return;
    this.raf = requestAnimationFrame(() => { this.raf = 0; this.draw(); });
  }

  dispose() { if (this.raf) cancelAnimationFrame(this.raf); this.raf = 0; }

  draw() {
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    const g = this.ctx;
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    const W = w / dpr, H = h / dpr;
    const L = 44, R = 16, T = 8, B = 20;
    g.clearRect(0, 0, W, H);
    g.font = '11px system-ui, sans-serif';
    g.fillStyle = '#5b6676';
    const n = this.len;
    const tEnd = n ? this.t[(this.start + n - 1) % this.cap] : 0;
    const t0 = tEnd - this.windowS;
    let lo = Infinity, hi = -Infinity;
    for (let j = 0; j < n; j++) {
      const i = (this.start + j) % this.cap;
      if (this.t[i] < t0) continue;
      for (const v of this.v) { const x = v[i]; if (Number.isFinite(x)) { if (x < lo) lo = x; if (x > hi) hi = x; } }
    }
    if (this.fixedMin !== null) lo = Math.min(this.fixedMin, Number.isFinite(lo) ? lo : this.fixedMin);
    if (!Number.isFinite(lo)) { lo = 0; hi = this.minSpan; }
    if (hi - lo < this.minSpan) { const m = (hi + lo) / 2; lo = this.fixedMin !== null ? lo : m - this.minSpan / 2; hi = lo + this.minSpan; }
    const pad = (hi - lo) * 0.08; lo -= this.fixedMin !== null && lo === this.fixedMin ? 0 : pad; hi += pad;
    const X = (t) => L + ((t - t0) / this.windowS) * (W - L - R);
    const Y = (v) => T + (1 - (v - lo) / (hi - lo)) * (H - T - B);
    // Grid and labels.
    g.strokeStyle = '#e3e8ee'; g.lineWidth = 1;
    const step = niceStep((hi - lo) / 4);
    g.textAlign = 'right'; g.textBaseline = 'middle';
    for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      const y = Math.round(Y(v)) + 0.5;
      g.beginPath(); g.moveTo(L, y); g.lineTo(W - R, y); g.stroke();
      g.fillText(fmtTick(v, step), L - 4, y);
    }
    g.textAlign = 'center'; g.textBaseline = 'top';
    for (let s = 0; s <= this.windowS; s += 5) {
      const x = Math.round(X(t0 + s)) + 0.5;
      g.beginPath(); g.moveTo(x, T); g.lineTo(x, H - B); g.stroke();
      g.fillText(s === this.windowS ? 'now' : `−${this.windowS - s} s`, x, H - B + 4);
    }
    g.save(); g.translate(10, T + (H - T - B) / 2); g.rotate(-Math.PI / 2); g.textAlign = 'center'; g.textBaseline = 'middle';
    g.fillText(this.unit, 0, 0); g.restore();
    // Series.
    g.save();
    g.beginPath(); g.rect(L, T, W - L - R, H - T - B); g.clip();
    this.series.forEach((s, k) => {
      g.strokeStyle = s.color; g.lineWidth = s.width || 1.6; g.setLineDash(s.dash || []);
      g.beginPath();
      let pen = false;
      for (let j = 0; j < n; j++) {
        const i = (this.start + j) % this.cap;
        const v = this.v[k][i];
        if (!Number.isFinite(v)) { pen = false; continue; }
        const x = X(this.t[i]), y = Y(v);
        if (pen) g.lineTo(x, y); else { g.moveTo(x, y); pen = true; }
      }
      g.stroke();
    });
    g.restore();
    c.dataset.samples = String(this.count);
  }
}

function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw || 1));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3 ? 2 : m < 7 ? 5 : 10) * p;
}

function fmtTick(v, step) {
  const d = Math.max(0, -Math.floor(Math.log10(step)));
  return (Math.abs(v) < step / 1e6 ? 0 : v).toFixed(d);
}
