//! What every response and request passes on a hospital LAN (issue 23):
//!
//! - **Origin**: a state-changing request (any method but GET, HEAD, OPTIONS) or a WebSocket
//!   upgrade whose `Origin` is not the server's own is refused with 403, as is one a browser marks
//!   `Sec-Fetch-Site: cross-site`. A cross-site form POST to start or abort a scan carries the
//!   session cookie on a LAN where the console is reached by its IP address (SameSite does not
//!   separate two sites on one host); the browser always says where it came from. Clients that
//!   are not browsers (a tablet's API key, curl) send no Origin and are not affected.
//! - **Headers**: a Content-Security-Policy that lets the console load only its own scripts
//!   (and the hash of its inline import map), styles, images and connections, and never be framed
//!   (`frame-ancestors 'none'`, and `X-Frame-Options: DENY` for old browsers);
//!   `X-Content-Type-Options: nosniff`; `Referrer-Policy: no-referrer` (the setup link carries
//!   its token in the query). With TLS: `Strict-Transport-Security`, and `Secure` on every cookie.
//! - **Body limits**: login and setup bodies at most [`CREDENTIALS_BODY_MAX`] bytes (413), so an
//!   unauthenticated client cannot make the server buffer large bodies before a password check.
use crate::AppState;
use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use base64::Engine;
use sha2::Digest;
use std::path::Path;

/// Login and setup bodies, bytes.
pub const CREDENTIALS_BODY_MAX: usize = 4096;

/// The routes whose bodies are limited to [`CREDENTIALS_BODY_MAX`].
const CREDENTIAL_ROUTES: [&str; 2] = ["/api/v1/session", "/api/v1/setup"];

/// HSTS: a year, the usual for a service that is always HTTPS.
const HSTS: &str = "max-age=31536000";

/// The Content-Security-Policy for a console whose `index.html` is in `web_dir`: the inline
/// import map is allowed by its hash, nothing else inline.
pub fn content_security_policy(web_dir: &Path) -> String {
    let hashes: String = std::fs::read_to_string(web_dir.join("index.html"))
        .map(|html| inline_script_hashes(&html))
        .unwrap_or_default()
        .iter()
        .map(|h| format!(" 'sha256-{h}'"))
        .collect();
    format!(
        "default-src 'self'; script-src 'self'{hashes}; style-src 'self'; \
         img-src 'self' data: blob:; connect-src 'self'; font-src 'self'; object-src 'none'; \
         base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
    )
}

/// Base64 SHA-256 of each inline `<script>` body (CSP's hash source form).
fn inline_script_hashes(html: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = html;
    while let Some(open) = rest.find("<script") {
        let after = &rest[open..];
        let Some(tag_end) = after.find('>') else {
            break;
        };
        let tag = &after[..tag_end];
        let body_start = &after[tag_end + 1..];
        let Some(close) = body_start.find("</script>") else {
            break;
        };
        if !tag.contains("src=") {
            let digest = sha2::Sha256::digest(&body_start.as_bytes()[..close]);
            out.push(base64::engine::general_purpose::STANDARD.encode(digest));
        }
        rest = &body_start[close..];
    }
    out
}

/// The headers, the Origin check and the body limits (see the module docs).
pub async fn layer(State(state): State<AppState>, req: Request, next: Next) -> Response {
    if let Err(why) = same_origin(&req, state.cfg.tls.is_some()) {
        return with_headers(
            crate::error::ApiError::Forbidden(why).into_response(),
            &state,
        );
    }
    let req = match limit_credentials(req) {
        Ok(r) => r,
        Err(resp) => return with_headers(resp, &state),
    };
    with_headers(next.run(req).await, &state)
}

fn with_headers(mut resp: Response, state: &AppState) -> Response {
    let h = resp.headers_mut();
    // A response with a policy of its own (the self-contained printable report) keeps it.
    if !h.contains_key(header::CONTENT_SECURITY_POLICY) {
        if let Ok(v) = HeaderValue::from_str(&state.csp) {
            h.insert(header::CONTENT_SECURITY_POLICY, v);
        }
    }
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    if state.cfg.tls.is_some() {
        h.insert(
            header::STRICT_TRANSPORT_SECURITY,
            HeaderValue::from_static(HSTS),
        );
        let cookies: Vec<HeaderValue> = h
            .get_all(header::SET_COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .map(|v| {
                if v.split(';')
                    .any(|a| a.trim().eq_ignore_ascii_case("secure"))
                {
                    v.to_string()
                } else {
                    format!("{v}; Secure")
                }
            })
            .filter_map(|v| HeaderValue::from_str(&v).ok())
            .collect();
        if !cookies.is_empty() {
            h.remove(header::SET_COOKIE);
            for c in cookies {
                h.append(header::SET_COOKIE, c);
            }
        }
    }
    resp
}

/// Whether the request may act: not state-changing, not an upgrade, or from the server's own
/// origin (or from no browser at all).
fn same_origin(req: &Request, tls: bool) -> Result<(), String> {
    let upgrade = req
        .headers()
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"));
    let safe = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if safe && !upgrade {
        return Ok(());
    }
    let what = if upgrade {
        "a WebSocket from another site"
    } else {
        "a request from another site"
    };
    let fetch_site = req
        .headers()
        .get("sec-fetch-site")
        .and_then(|v| v.to_str().ok());
    if fetch_site == Some("cross-site") {
        return Err(format!("{what} is refused"));
    }
    let Some(origin) = req.headers().get(header::ORIGIN) else {
        return Ok(());
    };
    let origin = origin.to_str().unwrap_or("");
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let scheme = if tls { "https" } else { "http" };
    if !host.is_empty() && origin.eq_ignore_ascii_case(&format!("{scheme}://{host}")) {
        Ok(())
    } else {
        Err(format!("{what} is refused (Origin {origin:?})"))
    }
}

/// Refuses a login or setup body over the limit: by its length when it says it, else while it
/// is read.
#[allow(clippy::result_large_err)]
fn limit_credentials(req: Request) -> Result<Request, Response> {
    if !CREDENTIAL_ROUTES.contains(&req.uri().path()) || req.method() != Method::POST {
        return Ok(req);
    }
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|n| n > CREDENTIALS_BODY_MAX) {
        return Err(too_large());
    }
    let (parts, body) = req.into_parts();
    let limited = http_body_util::Limited::new(body, CREDENTIALS_BODY_MAX);
    Ok(Request::from_parts(parts, Body::new(limited)))
}

fn too_large() -> Response {
    (
        StatusCode::PAYLOAD_TOO_LARGE,
        axum::Json(serde_json::json!({"error": {
            "code": "payload_too_large",
            "message": format!("the body is over {CREDENTIALS_BODY_MAX} bytes"),
        }})),
    )
        .into_response()
}

/// The console's own assets, the only static files served: `/` and `index.html`, the styles,
/// scripts, vendored libraries, robot meshes and the setup page (not the e2e tests, the vendoring
/// tool or the npm files beside them).
pub fn is_console_asset(path: &str) -> bool {
    const DIRS: [&str; 5] = ["/css/", "/js/", "/vendor/", "/robot/", "/setup/"];
    if path
        .split('/')
        .any(|seg| seg == ".." || seg.starts_with('.'))
    {
        return false;
    }
    matches!(path, "/" | "/index.html" | "/setup") || DIRS.iter().any(|d| path.starts_with(d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inline_import_map_is_hashed_and_external_scripts_are_not() {
        let html = "<script type=\"importmap\">{\"a\":1}</script>\n<script type=\"module\" src=\"/js/app.js\"></script>";
        let h = inline_script_hashes(html);
        let want =
            base64::engine::general_purpose::STANDARD.encode(sha2::Sha256::digest(b"{\"a\":1}"));
        assert_eq!(h, vec![want]);
        let csp =
            content_security_policy(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../web")));
        assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
        assert!(csp.contains("'sha256-"), "the console's import map: {csp}");
    }

    #[test]
    fn only_console_assets_are_static_files() {
        for ok in [
            "/",
            "/index.html",
            "/js/app.js",
            "/css/console.css",
            "/vendor/three/three.module.js",
            "/setup/",
        ] {
            assert!(is_console_asset(ok), "{ok}");
        }
        for no in [
            "/tests/e2e.mjs",
            "/tools/vendor.mjs",
            "/package.json",
            "/README.md",
            "/js/../tests/e2e.mjs",
            "/.git/config",
        ] {
            assert!(!is_console_asset(no), "{no}");
        }
    }
}
