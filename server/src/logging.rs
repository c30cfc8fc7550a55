//! Structured logs: `tracing` to stderr, human-readable or one JSON object per line, and a request
//! id on every HTTP log line.
//!
//! The format is `[server] log_format` (`human` or `json`), overridden by the environment variable
//! `SPINESWEEP_LOG_FORMAT`; the filter is `RUST_LOG` (default `info,tower_http=warn,sqlx=warn`).
//!
//! Every request gets an id: the client's `x-request-id` if it sent one (a proxy's, say), else a
//! new UUID. It is echoed in the response's `x-request-id` and is a field of the request's span, so
//! each line logged while handling the request carries it (in JSON: `span.request_id`). One line is
//! logged per request when it is answered: method, route path (never the query string, which may
//! hold a patient search), status and latency.
use axum::http::{HeaderName, Request, Response};
use axum::Router;
use std::time::Duration;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;
use tracing::Span;

/// The header that carries the request id.
pub const REQUEST_ID: &str = "x-request-id";

/// The environment variable that overrides `[server] log_format`.
pub const FORMAT_ENV: &str = "SPINESWEEP_LOG_FORMAT";

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    Human,
    Json,
}

impl LogFormat {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "human" => Some(LogFormat::Human),
            "json" => Some(LogFormat::Json),
            _ => None,
        }
    }

    /// The configured format unless `SPINESWEEP_LOG_FORMAT` says otherwise; an unknown value in
    /// the environment is an error naming it.
    pub fn resolve(configured: &str) -> Result<Self, String> {
        match std::env::var(FORMAT_ENV) {
            Ok(v) if !v.is_empty() => {
                Self::parse(&v).ok_or_else(|| format!("{FORMAT_ENV}={v}: expected human or json"))
            }
            _ => Self::parse(configured)
                .ok_or_else(|| format!("log_format '{configured}': expected human or json")),
        }
    }
}

/// Installs the global subscriber (once; later calls do nothing).
pub fn init(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=warn,sqlx=warn"));
    // Colours only on a terminal: a log file or journal gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
}

/// Wraps a router with the request id (set if absent, echoed in the response) and a span per
/// request that carries it.
pub fn layer<S: Clone + Send + Sync + 'static>(router: Router<S>) -> Router<S> {
    let header = HeaderName::from_static(REQUEST_ID);
    // Layers run outermost last-added: set the id, then open the span, then copy it to the
    // response.
    router
        .layer(PropagateRequestIdLayer::new(header.clone()))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &Request<_>| {
                    let id = req
                        .headers()
                        .get(REQUEST_ID)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("");
                    tracing::info_span!(
                        "request",
                        request_id = %id,
                        method = %req.method(),
                        path = %req.uri().path(),
                    )
                })
                .on_request(())
                .on_response(|resp: &Response<_>, latency: Duration, _: &Span| {
                    tracing::info!(
                        status = resp.status().as_u16(),
                        latency_ms = latency.as_secs_f64() * 1e3,
                        "answered"
                    );
                })
                .on_failure(()),
        )
        .layer(SetRequestIdLayer::new(header, MakeRequestUuid))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_parse_and_others_are_refused_by_name() {
        assert_eq!(LogFormat::parse("json"), Some(LogFormat::Json));
        assert_eq!(LogFormat::parse("human"), Some(LogFormat::Human));
        assert_eq!(LogFormat::parse("xml"), None);
    }
}
