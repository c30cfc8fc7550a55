// Static line figures as SVG (the learned profile's plots, the patient's follow-up): a panel with
// axes, ticks and labels, polylines, point markers, bands (a filled region between two curves) and
// ellipses. Small on purpose, like plot.js: the console draws a handful of paper-style figures, not
// a general charting library.

const NS = 'http://www.w3.org/2000/svg';

function svgEl(name, attrs = {}, text) {
  const n = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) n.setAttribute(k, String(v));
  if (text !== undefined) n.textContent = text;
  return n;
}

function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw || 1));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3 ? 2 : m < 7 ? 5 : 10) * p;
}

function fmtTick(v, step) {
  const d = Math.max(0, -Math.floor(Math.log10(Math.abs(step) || 1)));
  if (d > 6 || Math.abs(v) >= 1e5) return v.toExponential(2);
  return (Math.abs(v) < Math.abs(step) / 1e6 ? 0 : v).toFixed(d);
}

function extent(values) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-12 * Math.max(1, Math.abs(lo))) { const m = Math.abs(lo) * 0.05 || 1; return [lo - m, hi + m]; }
  const pad = (hi - lo) * 0.05;
  return [lo - pad, hi + pad];
}

/**
 * One panel. `layers`: [{ kind: 'line', x, y, color, width?, dash?, opacity? },
 * { kind: 'points', x, y, color, r?, titles?, name? } (a marker per point, each with its title; a
 * single point, which a line does not show, is seen), { kind: 'band', x, lo, hi, color, opacity? },
 * { kind: 'ellipse', cx, cy, rx, ry, angle, color }].
 * `legend`: [{ label, color }]. Returns an <svg role="img"> with `label` as its accessible name.
 */
export function panel({ label, xLabel, yLabel, layers, legend = [], width = 640, height = 220 }) {
  const L = 64, R = 12, T = 24, B = 36;
  const xs = [], ys = [];
  for (const l of layers) {
    if (l.kind === 'line' || l.kind === 'points') { xs.push(...l.x); ys.push(...l.y); }
    if (l.kind === 'band') { xs.push(...l.x); ys.push(...l.lo, ...l.hi); }
  }
  const [x0, x1] = extent(xs);
  const [y0, y1] = extent(ys);
  const X = (x) => L + ((x - x0) / (x1 - x0)) * (width - L - R);
  const Y = (y) => T + (1 - (y - y0) / (y1 - y0)) * (height - T - B);
  const svg = svgEl('svg', { viewBox: `0 0 ${width} ${height}`, role: 'img', 'aria-label': label, class: 'figure' });
  svg.append(svgEl('title', {}, label));
  const clipId = 'clip-' + Math.random().toString(36).slice(2);
  const defs = svgEl('defs');
  const cp = svgEl('clipPath', { id: clipId });
  cp.append(svgEl('rect', { x: L, y: T, width: width - L - R, height: height - T - B }));
  defs.append(cp);
  svg.append(defs);
  // Grid, ticks.
  const grid = svgEl('g', { class: 'grid' });
  const ys0 = niceStep((y1 - y0) / 4), xs0 = niceStep((x1 - x0) / 5);
  for (let v = Math.ceil(y0 / ys0) * ys0; v <= y1; v += ys0) {
    grid.append(svgEl('line', { x1: L, x2: width - R, y1: Y(v), y2: Y(v) }));
    grid.append(svgEl('text', { x: L - 4, y: Y(v) + 4, 'text-anchor': 'end' }, fmtTick(v, ys0)));
  }
  for (let v = Math.ceil(x0 / xs0) * xs0; v <= x1; v += xs0) {
    grid.append(svgEl('line', { x1: X(v), x2: X(v), y1: T, y2: height - B }));
    grid.append(svgEl('text', { x: X(v), y: height - B + 14, 'text-anchor': 'middle' }, fmtTick(v, xs0)));
  }
  svg.append(grid);
  const g = svgEl('g', { 'clip-path': `url(#${clipId})` });
  for (const l of layers) {
    if (l.kind === 'band') {
      const pts = l.x.map((x, i) => `${X(x).toFixed(1)},${Y(l.hi[i]).toFixed(1)}`)
        .concat(l.x.map((x, i) => `${X(x).toFixed(1)},${Y(l.lo[i]).toFixed(1)}`).reverse());
      g.append(svgEl('polygon', { points: pts.join(' '), fill: l.color, 'fill-opacity': l.opacity ?? 0.25, stroke: 'none', class: 'band' }));
    } else if (l.kind === 'line') {
      const pts = l.x.map((x, i) => `${X(x).toFixed(1)},${Y(l.y[i]).toFixed(1)}`).join(' ');
      g.append(svgEl('polyline', {
        points: pts, fill: 'none', stroke: l.color, 'stroke-width': l.width ?? 1.5,
        'stroke-dasharray': l.dash, 'stroke-opacity': l.opacity ?? 1, class: l.className || 'line',
      }));
    } else if (l.kind === 'points') {
      l.x.forEach((x, i) => {
        const c = svgEl('circle', { cx: X(x).toFixed(1), cy: Y(l.y[i]).toFixed(1), r: l.r ?? 4, fill: l.color, stroke: '#fff', 'stroke-width': 1, class: 'point', 'data-series': l.name });
        if (l.titles) c.append(svgEl('title', {}, l.titles[i]));
        g.append(c);
      });
    } else if (l.kind === 'ellipse') {
      // In data units: drawn as a polygon through the data → pixel map (the axes' scales differ).
      const pts = [];
      for (let k = 0; k <= 48; k++) {
        const a = (k / 48) * 2 * Math.PI;
        const u = l.rx * Math.cos(a), v = l.ry * Math.sin(a);
        const c = Math.cos(l.angle), s = Math.sin(l.angle);
        pts.push(`${X(l.cx + c * u - s * v).toFixed(1)},${Y(l.cy + s * u + c * v).toFixed(1)}`);
      }
      g.append(svgEl('polygon', { points: pts.join(' '), fill: l.color, 'fill-opacity': 0.12, stroke: l.color, 'stroke-width': 1, class: 'ellipse' }));
    }
  }
  svg.append(g);
  svg.append(svgEl('rect', { x: L, y: T, width: width - L - R, height: height - T - B, fill: 'none', stroke: '#5b6676' }));
  svg.append(svgEl('text', { x: L, y: 15, class: 'panel-label' }, label));
  svg.append(svgEl('text', { x: width - R, y: height - 6, 'text-anchor': 'end' }, xLabel));
  const yl = svgEl('text', { x: 12, y: T + (height - T - B) / 2, 'text-anchor': 'middle', transform: `rotate(-90 12 ${T + (height - T - B) / 2})` }, yLabel);
  svg.append(yl);
  let lx = width - R;
  for (const item of [...legend].reverse()) {
    const t = svgEl('text', { x: lx, y: 15, 'text-anchor': 'end', fill: item.color, class: 'legend' }, item.label);
    svg.append(t);
    lx -= 18 + 7.5 * item.label.length;
  }
  return svg;
}

/** The 2σ ellipse of a 2×2 covariance [[a, b], [b, c]] centred at (cx, cy). */
export function ellipse2(cx, cy, a, b, c, color) {
  const tr = (a + c) / 2, det = Math.sqrt(Math.max(0, ((a - c) / 2) ** 2 + b * b));
  const l1 = tr + det, l2 = Math.max(0, tr - det);
  const angle = Math.abs(b) < 1e-300 ? (a >= c ? 0 : Math.PI / 2) : Math.atan2(l1 - a, b);
  return { kind: 'ellipse', cx, cy, rx: 2 * Math.sqrt(l1), ry: 2 * Math.sqrt(l2), angle, color };
}
