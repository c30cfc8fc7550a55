// The live WebSocket streams: JSON text messages (`sample` at 50 Hz, `frame` followed by its PNG as
// a binary message, `ended`, `lagged`) with a reconnect when the connection drops. While open it
// sends the operator's heartbeat every 500 ms: a running scan faults (and the probe backs off) when
// the server has heard none for its heartbeat_timeout_s (2 s by default).

export class LiveSocket {
  constructor(url, handlers) {
    this.url = url;
    this.h = handlers; // { sample, frame(meta, blob), ended, lagged, status(text, ok) }
    this.closed = false;
    this.backoff = 500;
    this.pendingFrame = null;
    this.beat = setInterval(() => {
      if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send('{"type":"heartbeat"}');
    }, 500);
    this.open();
  }

  open() {
    if (this.closed) return;
    const ws = (this.ws = new WebSocket(this.url));
    ws.binaryType = 'blob';
    ws.onopen = () => { this.backoff = 500; this.h.status?.('connected', true); };
    ws.onmessage = (ev) => {
      if (typeof ev.data !== 'string') {
        const meta = this.pendingFrame;
        this.pendingFrame = null;
        this.h.frame?.(meta, ev.data);
        return;
      }
      let m;
      try { m = JSON.parse(ev.data); } catch { return; }
      switch (m.type) {
        case 'sample': this.h.sample?.(m); break;
        case 'frame': this.pendingFrame = m; break;
        case 'ended': this.h.ended?.(m); break;
        case 'lagged': this.h.lagged?.(m.lost); break;
        default: break;
      }
    };
    ws.onclose = () => {
      if (this.closed) return;
      this.h.status?.('disconnected: reconnecting…', false);
      setTimeout(() => this.open(), this.backoff);
      this.backoff = Math.min(5000, this.backoff * 2);
    };
    ws.onerror = () => { /* onclose follows */ };
  }

  close() {
    this.closed = true;
    clearInterval(this.beat);
    if (this.ws) {
      this.ws.onclose = null;
      try { this.ws.close(); } catch { /* already closed */ }
    }
  }
}
