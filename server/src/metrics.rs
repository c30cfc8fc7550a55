//! Prometheus metrics at `GET /metrics`, in the text exposition format (version 0.0.4).
//!
//! Written by hand rather than with the `prometheus` or `metrics` crates: a dozen families of
//! counters, gauges and fixed-bucket histograms fit in this file, and the control figures come from
//! the live pump (one thread of updates), so the crates' registries and atomics-everywhere designs
//! buy nothing but build time.
//!
//! Where the figures come from: the live pump's recorder cursor sees every control tick's
//! telemetry sample, and [`Metrics::observe_sample`] takes from it the controller update's compute
//! time (`update_us`), overruns (an update longer than the control period: the definition the
//! loop itself uses at the simulated clock; at the wall clock the loop also counts missed
//! deadlines, which only its end-of-run statistics hold), QP failures (entries into the QP fault
//! code), the force error during the sweep, and samples lost between the loop and the server.
//! HTTP latency is measured by [`track_http`] around every request, labelled by the route's
//! template (`/api/v1/scans/{id}`, never the raw path: no identifier or patient datum ever becomes a
//! label), the method and the status.
//!
//! Access: `/metrics` needs authentication like the API (a session, or an API key as
//! `Authorization: Bearer`, which Prometheus sends with `authorization: credentials_file`), unless
//! `[server] metrics_public = true` opens it for a scraper on a closed internal network. The labels
//! and values carry no patient data either way.
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::robot::{Activity, Sample};
use crate::AppState;
use axum::extract::{MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Buckets of the control tick's compute time, s (the servo period is 4 ms, torque 1 ms).
const TICK_BUCKETS_S: &[f64] = &[
    25e-6, 50e-6, 100e-6, 200e-6, 300e-6, 500e-6, 750e-6, 1e-3, 2e-3, 4e-3, 8e-3,
];
/// Buckets of |measured − reference| contact force, N.
const FORCE_BUCKETS_N: &[f64] = &[0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0];
/// Buckets of HTTP request latency, s.
const HTTP_BUCKETS_S: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
];

/// The server's metrics; one per process, shared through [`AppState`].
pub struct Metrics {
    control_period_s: f64,
    tick: Mutex<Histogram>,
    force_error: Mutex<Histogram>,
    ticks: AtomicU64,
    overruns: AtomicU64,
    qp_failures: AtomicU64,
    faults: AtomicU64,
    /// Samples the server's reader missed (gaps in the tick numbers).
    telemetry_lost: AtomicU64,
    /// What the control thread reports it could not publish (its own count).
    control_dropped: AtomicU64,
    /// Samples and frames the MCAP writer's queue turned away (shared with the recorder).
    pub recording_dropped: Arc<AtomicU64>,
    last: Mutex<Last>,
    http: Mutex<BTreeMap<HttpKey, Histogram>>,
}

#[derive(Default)]
struct Last {
    seq: Option<u64>,
    fault_code: u16,
}

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct HttpKey {
    method: &'static str,
    route: String,
    status: u16,
}

impl Metrics {
    /// `control_period_s`: the control loop's period (an update longer than it is an overrun).
    pub fn new(control_period_s: f64) -> Self {
        Metrics {
            control_period_s,
            tick: Mutex::new(Histogram::new(TICK_BUCKETS_S)),
            force_error: Mutex::new(Histogram::new(FORCE_BUCKETS_N)),
            ticks: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
            qp_failures: AtomicU64::new(0),
            faults: AtomicU64::new(0),
            telemetry_lost: AtomicU64::new(0),
            control_dropped: AtomicU64::new(0),
            recording_dropped: Arc::new(AtomicU64::new(0)),
            last: Mutex::new(Last::default()),
            http: Mutex::new(BTreeMap::new()),
        }
    }

    /// Takes one control tick's telemetry sample (every tick, in order).
    pub fn observe_sample(&self, s: &Sample) {
        self.ticks.fetch_add(1, Ordering::Relaxed);
        let update_s = s.update_us * 1e-6;
        if update_s.is_finite() {
            lock(&self.tick).observe(update_s);
            if update_s > self.control_period_s {
                self.overruns.fetch_add(1, Ordering::Relaxed);
            }
        }
        if s.activity == Activity::Sweep {
            let e = (s.force_measured_n - s.force_ref_n).abs();
            if e.is_finite() {
                lock(&self.force_error).observe(e);
            }
        }
        self.control_dropped.store(s.dropped, Ordering::Relaxed);
        let mut last = lock(&self.last);
        if let Some(prev) = last.seq {
            if s.seq > prev + 1 {
                self.telemetry_lost
                    .fetch_add(s.seq - prev - 1, Ordering::Relaxed);
            }
        }
        last.seq = Some(s.seq);
        if s.fault_code != last.fault_code && s.fault_code != 0 {
            self.faults.fetch_add(1, Ordering::Relaxed);
            if s.fault_code == control::service::FAULT_QP {
                self.qp_failures.fetch_add(1, Ordering::Relaxed);
            }
        }
        last.fault_code = s.fault_code;
    }

    fn observe_http(&self, method: &'static str, route: String, status: u16, seconds: f64) {
        let key = HttpKey {
            method,
            route,
            status,
        };
        lock(&self.http)
            .entry(key)
            .or_insert_with(|| Histogram::new(HTTP_BUCKETS_S))
            .observe(seconds);
    }

    /// The text exposition of every family; `websocket_clients` is read at scrape time.
    pub fn render(&self, websocket_clients: usize) -> String {
        let mut out = String::with_capacity(8192);
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}"
            );
        };
        let gauge = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        };
        header(
            &mut out,
            "spinesweep_control_tick_seconds",
            "Compute time of the controller update of each control tick.",
            "histogram",
        );
        lock(&self.tick).render(&mut out, "spinesweep_control_tick_seconds", "");
        counter(
            &mut out,
            "spinesweep_control_ticks_total",
            "Control ticks seen in the telemetry.",
            self.ticks.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "spinesweep_control_overruns_total",
            "Control ticks whose update took longer than the control period.",
            self.overruns.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "spinesweep_control_qp_failures_total",
            "Times the controller's QP failed (entries into the QP fault).",
            self.qp_failures.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "spinesweep_control_faults_total",
            "Faults raised on the control thread (any code, aborts included).",
            self.faults.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "spinesweep_telemetry_lost_total",
            "Telemetry samples the server missed (gaps in the tick numbers).",
            self.telemetry_lost.load(Ordering::Relaxed),
        );
        gauge(
            &mut out,
            "spinesweep_control_dropped",
            "Telemetry samples and frames the control thread could not publish since it started.",
            self.control_dropped.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "spinesweep_recording_dropped_total",
            "Samples and frames the MCAP recorder's queue turned away (a slow disk).",
            self.recording_dropped.load(Ordering::Relaxed),
        );
        header(
            &mut out,
            "spinesweep_force_error_newtons",
            "Absolute contact-force error |measured - reference| during the sweep, per tick.",
            "histogram",
        );
        lock(&self.force_error).render(&mut out, "spinesweep_force_error_newtons", "");
        gauge(
            &mut out,
            "spinesweep_websocket_clients",
            "Live-stream WebSocket clients connected.",
            websocket_clients as u64,
        );
        header(
            &mut out,
            "spinesweep_http_request_duration_seconds",
            "HTTP request latency by route template, method and status.",
            "histogram",
        );
        for (k, h) in lock(&self.http).iter() {
            let labels = format!(
                "method=\"{}\",route=\"{}\",status=\"{}\"",
                k.method,
                escape(&k.route),
                k.status
            );
            h.render(
                &mut out,
                "spinesweep_http_request_duration_seconds",
                &labels,
            );
        }
        out
    }
}

fn header(out: &mut String, name: &str, help: &str, kind: &str) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A poisoned lock still holds valid counts: keep counting.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn escape(label: &str) -> String {
    label
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// A fixed-bucket histogram (per-bucket counts, cumulated when rendered).
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    count: u64,
    sum: f64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            count: 0,
            sum: 0.0,
        }
    }

    fn observe(&mut self, v: f64) {
        if let Some(i) = self.bounds.iter().position(|&b| v <= b) {
            self.counts[i] += 1;
        }
        self.count += 1;
        self.sum += v;
    }

    /// `labels`: `k="v",...` without braces, or empty.
    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cum = 0;
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            cum += c;
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

/// Middleware: the latency of every request by route template, method and status.
pub async fn track_http(State(metrics): State<Arc<Metrics>>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    // Requests no route matched (static files, unknown paths) share one label: a raw path must
    // never become a label.
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let method = match req.method().as_str() {
        "GET" => "GET",
        "POST" => "POST",
        "PUT" => "PUT",
        "PATCH" => "PATCH",
        "DELETE" => "DELETE",
        "HEAD" => "HEAD",
        "OPTIONS" => "OPTIONS",
        _ => "other",
    };
    let resp = next.run(req).await;
    metrics.observe_http(
        method,
        route,
        resp.status().as_u16(),
        start.elapsed().as_secs_f64(),
    );
    resp
}

/// Prometheus metrics (text exposition format 0.0.4).
#[utoipa::path(get, path = "/metrics", tag = "meta",
    responses((status = 200, content_type = "text/plain", body = String),
        (status = 401, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn metrics(
    State(state): State<AppState>,
    caller: Result<Caller, ApiError>,
) -> ApiResult<Response> {
    if !state.cfg.metrics_public {
        caller?;
    }
    let text = state.metrics.render(state.live.receivers());
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, update_us: f64, fault_code: u16) -> Sample {
        Sample {
            seq,
            t: seq as f64 * 0.004,
            scan_id: Some(1),
            activity: Activity::Sweep,
            fault_code,
            q: [0.0; 6],
            position: [0.0; 3],
            quaternion: [1.0, 0.0, 0.0, 0.0],
            force_measured_n: 9.0,
            force_ref_n: 10.0,
            force_true_n: f64::NAN,
            lateral_offset_m: 0.0,
            progress: 0.0,
            eta_s: 0.0,
            update_us,
            dropped: 0,
            ft_wrench: [0.0; 6],
            stiffness_estimate_n_per_m: 0.0,
        }
    }

    fn value(text: &str, line_start: &str) -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(line_start))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("no '{line_start}' in\n{text}"))
    }

    #[test]
    fn samples_become_ticks_overruns_faults_and_force_errors() {
        let m = Metrics::new(0.004);
        m.observe_sample(&sample(10, 80.0, 0));
        m.observe_sample(&sample(11, 5000.0, 0)); // longer than the 4 ms period
        m.observe_sample(&sample(14, 90.0, control::service::FAULT_QP)); // 12 and 13 missed
        m.observe_sample(&sample(15, 90.0, control::service::FAULT_QP)); // the same fault
        let t = m.render(3);
        assert_eq!(value(&t, "spinesweep_control_ticks_total "), 4.0);
        assert_eq!(value(&t, "spinesweep_control_overruns_total "), 1.0);
        assert_eq!(value(&t, "spinesweep_control_qp_failures_total "), 1.0);
        assert_eq!(value(&t, "spinesweep_telemetry_lost_total "), 2.0);
        assert_eq!(value(&t, "spinesweep_websocket_clients "), 3.0);
        assert_eq!(
            value(&t, "spinesweep_control_tick_seconds_bucket{le=\"0.0001\"} "),
            3.0
        );
        assert_eq!(
            value(&t, "spinesweep_control_tick_seconds_bucket{le=\"+Inf\"} "),
            4.0
        );
        assert_eq!(
            value(&t, "spinesweep_force_error_newtons_bucket{le=\"1\"} "),
            4.0
        );
        assert!((value(&t, "spinesweep_force_error_newtons_sum ") - 4.0).abs() < 1e-9);
    }

    #[test]
    fn http_latency_is_labelled_by_route_template_method_and_status() {
        let m = Metrics::new(0.004);
        m.observe_http("GET", "/api/v1/scans/{id}".into(), 200, 0.003);
        m.observe_http("GET", "/api/v1/scans/{id}".into(), 200, 0.02);
        m.observe_http("GET", "/api/v1/scans/{id}".into(), 404, 0.001);
        let t = m.render(0);
        let l = "method=\"GET\",route=\"/api/v1/scans/{id}\",status=\"200\"";
        assert_eq!(
            value(
                &t,
                &format!("spinesweep_http_request_duration_seconds_bucket{{{l},le=\"0.005\"}} ")
            ),
            1.0
        );
        assert_eq!(
            value(
                &t,
                &format!("spinesweep_http_request_duration_seconds_count{{{l}}} ")
            ),
            2.0
        );
        assert!(t.contains("status=\"404\""));
    }
}
