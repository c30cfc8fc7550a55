//! The HTTP API, handler by handler, on a fresh database per test (`#[sqlx::test]`) through
//! `app(state).oneshot(..)`. The robot here is `Offline` (every command refused): these tests cover
//! authentication, roles, validation and the state machine's refusals, which never reach a robot;
//! whole scans on the real control thread are in `server_scan.rs`.
use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::{json, Value};
use spinesweep_server::config::ServerConfig;
use spinesweep_server::robot::Offline;
use spinesweep_server::{app, AppState};
use sqlx::SqlitePool;
use std::sync::Arc;
use tower::ServiceExt;

fn state(pool: SqlitePool) -> AppState {
    let cfg = ServerConfig {
        data_dir: std::env::temp_dir().join("spinesweep-api-test"),
        web_dir: std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../web")),
        ..ServerConfig::default()
    };
    AppState::new(pool, cfg, Arc::new(Offline))
}

enum Auth<'a> {
    None,
    Cookie(&'a str),
    Bearer(&'a str),
}

struct Reply {
    status: StatusCode,
    body: Value,
    set_cookie: Option<String>,
    content_type: Option<String>,
    text: String,
}

async fn call(
    s: &AppState,
    method: Method,
    uri: &str,
    auth: Auth<'_>,
    body: Option<Value>,
) -> Reply {
    let mut req = Request::builder().method(method).uri(uri);
    match auth {
        Auth::None => {}
        Auth::Cookie(c) => req = req.header(header::COOKIE, c),
        Auth::Bearer(k) => req = req.header(header::AUTHORIZATION, format!("Bearer {k}")),
    }
    let req = match body {
        Some(b) => req
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(b.to_string())),
        None => req.body(Body::empty()),
    }
    .expect("request");
    let resp = app(s.clone()).oneshot(req).await.expect("response");
    let status = resp.status();
    let set_cookie = resp
        .headers()
        .get(header::SET_COOKIE)
        .map(|v| v.to_str().expect("ascii").to_string());
    let content_type = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().expect("ascii").to_string());
    let bytes = resp.into_body().collect().await.expect("body").to_bytes();
    let text = String::from_utf8_lossy(&bytes).to_string();
    let body = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
    Reply {
        status,
        body,
        set_cookie,
        content_type,
        text,
    }
}

fn cookie_of(r: &Reply) -> String {
    let c = r.set_cookie.as_deref().expect("a Set-Cookie");
    c.split(';').next().expect("name=value").to_string()
}

/// Runs the first-run setup; returns the admin's session cookie.
async fn admin(s: &AppState) -> String {
    let token = s
        .issue_setup_token()
        .await
        .expect("token")
        .expect("no users yet");
    let r = call(
        s,
        Method::POST,
        "/api/v1/setup",
        Auth::None,
        Some(json!({"token": token, "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    cookie_of(&r)
}

/// Creates an operator through the API and logs in; returns the cookie.
async fn operator(s: &AppState, admin: &str) -> String {
    let r = call(
        s,
        Method::POST,
        "/api/v1/users",
        Auth::Cookie(admin),
        Some(json!({"name": "olga", "role": "operator", "password": "operator password"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let r = call(
        s,
        Method::POST,
        "/api/v1/session",
        Auth::None,
        Some(json!({"name": "olga", "password": "operator password"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    cookie_of(&r)
}

fn patient_body(pseudonym: &str, height_cm: f64, weight_kg: f64) -> Value {
    json!({"pseudonym": pseudonym, "name": "Jo Test", "date_of_birth": "2008-02-29", "sex": "female",
           "height_cm": height_cm, "weight_kg": weight_kg})
}

async fn new_patient(s: &AppState, cookie: &str, pseudonym: &str, h: f64, w: f64) -> i64 {
    let r = call(
        s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(cookie),
        Some(patient_body(pseudonym, h, w)),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    r.body["id"].as_i64().expect("id")
}

fn assert_error(r: &Reply, status: StatusCode, code: &str) {
    assert_eq!(r.status, status, "{}", r.text);
    assert_eq!(r.body["error"]["code"], code, "{}", r.text);
    assert!(r.body["error"]["message"].is_string(), "{}", r.text);
}

#[sqlx::test(migrations = "../migrations")]
async fn the_setup_token_creates_the_admin_once(pool: SqlitePool) {
    let s = state(pool);
    let r = call(&s, Method::GET, "/api/v1/setup", Auth::None, None).await;
    assert_eq!(r.body["pending"], false, "no token issued yet");
    let token = s.issue_setup_token().await.expect("ok").expect("token");
    assert_eq!(token.len(), 64);
    let r = call(&s, Method::GET, "/api/v1/setup", Auth::None, None).await;
    assert_eq!(r.body["pending"], true);

    // Validation comes before the token is used up, naming each field.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/setup",
        Auth::None,
        Some(json!({"token": token, "name": "a b", "password": "short"})),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    assert!(r.body["error"]["fields"]["name"].is_string(), "{}", r.text);
    assert!(
        r.body["error"]["fields"]["password"].is_string(),
        "{}",
        r.text
    );

    let r = call(
        &s,
        Method::POST,
        "/api/v1/setup",
        Auth::None,
        Some(json!({"token": "0".repeat(64), "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_error(&r, StatusCode::FORBIDDEN, "forbidden");

    let r = call(
        &s,
        Method::POST,
        "/api/v1/setup",
        Auth::None,
        Some(json!({"token": token, "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.body["role"], "admin");
    let set = r.set_cookie.clone().expect("cookie");
    assert!(
        set.contains("HttpOnly") && set.contains("SameSite=Strict"),
        "{set}"
    );
    let cookie = cookie_of(&r);
    let me = call(
        &s,
        Method::GET,
        "/api/v1/session",
        Auth::Cookie(&cookie),
        None,
    )
    .await;
    assert_eq!(me.body["name"], "ada");

    // Used once: the same token again is a conflict, and no new token is issued.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/setup",
        Auth::None,
        Some(json!({"token": token, "name": "eve", "password": "correct horse battery"})),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    assert!(s.issue_setup_token().await.expect("ok").is_none());
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users")
        .fetch_one(&s.db)
        .await
        .expect("count");
    assert_eq!(n, 1);
    let hash: String = sqlx::query_scalar("SELECT password_hash FROM users")
        .fetch_one(&s.db)
        .await
        .expect("hash");
    assert!(hash.starts_with("$argon2id$"), "{hash}");
}

#[sqlx::test(migrations = "../migrations")]
async fn login_and_logout(pool: SqlitePool) {
    let s = state(pool);
    let _ = admin(&s).await;
    let r = call(
        &s,
        Method::POST,
        "/api/v1/session",
        Auth::None,
        Some(json!({"name": "ada", "password": "wrong password!"})),
    )
    .await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/session",
        Auth::None,
        Some(json!({"name": "nobody", "password": "wrong password!"})),
    )
    .await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/session",
        Auth::None,
        Some(json!({"name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    let cookie = cookie_of(&r);
    assert_eq!(
        call(
            &s,
            Method::GET,
            "/api/v1/session",
            Auth::Cookie(&cookie),
            None
        )
        .await
        .status,
        StatusCode::OK
    );
    let out = call(
        &s,
        Method::DELETE,
        "/api/v1/session",
        Auth::Cookie(&cookie),
        None,
    )
    .await;
    assert_eq!(out.status, StatusCode::NO_CONTENT);
    assert!(out.set_cookie.expect("cleared").contains("Max-Age=0"));
    let r = call(
        &s,
        Method::GET,
        "/api/v1/session",
        Auth::Cookie(&cookie),
        None,
    )
    .await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    // A forged cookie is not a session.
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients",
        Auth::Cookie("spinesweep_session=abc"),
        None,
    )
    .await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    // An expired session does not authenticate, and the next sign-in purges it.
    let user_id: i64 = sqlx::query_scalar("SELECT id FROM users WHERE name = 'ada'")
        .fetch_one(&s.db)
        .await
        .expect("user");
    sqlx::query("INSERT INTO sessions (token_hash, user_id, expires_at) VALUES ('old', ?, 1)")
        .bind(user_id)
        .execute(&s.db)
        .await
        .expect("an expired session");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/session",
        Auth::None,
        Some(json!({"name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    let left: Vec<String> = sqlx::query_scalar("SELECT token_hash FROM sessions")
        .fetch_all(&s.db)
        .await
        .expect("sessions");
    assert!(
        !left.iter().any(|t| t == "old"),
        "the expired session is left: {left:?}"
    );
    let expired: i64 = sqlx::query_scalar("SELECT count(*) FROM sessions WHERE expires_at <= ?")
        .bind(spinesweep_server::auth::now_unix())
        .fetch_one(&s.db)
        .await
        .expect("count");
    assert_eq!(expired, 0);
    assert!(!left.is_empty(), "the new session is there");
    let actions: Vec<String> = sqlx::query_scalar("SELECT action FROM audit ORDER BY id")
        .fetch_all(&s.db)
        .await
        .expect("audit");
    assert_eq!(
        actions,
        [
            "setup",
            "login_failed",
            "login_failed",
            "login",
            "logout",
            "login"
        ]
    );
}

#[sqlx::test(migrations = "../migrations")]
async fn everything_but_health_login_and_setup_needs_authentication(pool: SqlitePool) {
    let s = state(pool);
    assert_eq!(
        call(&s, Method::GET, "/healthz", Auth::None, None)
            .await
            .status,
        StatusCode::OK
    );
    assert_eq!(
        call(&s, Method::GET, "/api/v1/setup", Auth::None, None)
            .await
            .status,
        StatusCode::OK
    );
    for (m, uri) in [
        (Method::GET, "/api/v1/session"),
        (Method::DELETE, "/api/v1/session"),
        (Method::GET, "/api/v1/users"),
        (Method::POST, "/api/v1/users"),
        (Method::GET, "/api/v1/api-keys"),
        (Method::POST, "/api/v1/api-keys"),
        (Method::DELETE, "/api/v1/api-keys/1"),
        (Method::GET, "/api/v1/audit"),
        (Method::GET, "/api/v1/patients"),
        (Method::POST, "/api/v1/patients"),
        (Method::GET, "/api/v1/patients/1"),
        (Method::PUT, "/api/v1/patients/1"),
        (Method::GET, "/api/v1/patients/1/force-preview"),
        (Method::GET, "/api/v1/force-policy"),
        (Method::GET, "/api/v1/scans"),
        (Method::POST, "/api/v1/scans"),
        (Method::GET, "/api/v1/scans/1"),
        (Method::POST, "/api/v1/scans/1/start"),
        (Method::POST, "/api/v1/scans/1/abort"),
        (Method::GET, "/api/v1/scans/1/transitions"),
        (Method::GET, "/api/v1/scans/1/telemetry.csv"),
        (Method::GET, "/api/v1/scans/1/frames"),
        (Method::GET, "/api/v1/scans/1/frames/0"),
        (Method::GET, "/api/v1/scans/1/live"),
        (Method::GET, "/api/v1/robot/live"),
        (Method::GET, "/api/v1/robot/description"),
        (Method::GET, "/api/v1/robot/scene"),
        (Method::GET, "/api/v1/scans/1/plan"),
    ] {
        let body = matches!(m, Method::POST | Method::PUT).then(|| json!({}));
        let r = call(&s, m.clone(), uri, Auth::None, body).await;
        assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
        let r = call(&s, m.clone(), uri, Auth::Bearer("ssk_not-a-key"), None).await;
        assert_eq!(
            r.status,
            StatusCode::UNAUTHORIZED,
            "{m} {uri} with a bad key: {}",
            r.text
        );
    }
}

#[sqlx::test(migrations = "../migrations")]
async fn roles_are_enforced(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let o = operator(&s, &a).await;
    for (m, uri, body) in [
        (Method::GET, "/api/v1/users", None),
        (
            Method::POST,
            "/api/v1/users",
            Some(json!({"name": "x1", "role": "admin", "password": "0123456789ab"})),
        ),
        (Method::GET, "/api/v1/api-keys", None),
        (
            Method::POST,
            "/api/v1/api-keys",
            Some(json!({"name": "tablet-9"})),
        ),
        (Method::DELETE, "/api/v1/api-keys/1", None),
        (Method::GET, "/api/v1/audit", None),
    ] {
        let r = call(&s, m.clone(), uri, Auth::Cookie(&o), body).await;
        assert_error(&r, StatusCode::FORBIDDEN, "forbidden");
    }
    // An operator works with patients; so does an admin.
    new_patient(&s, &o, "P-1", 170.0, 60.0).await;
    new_patient(&s, &a, "P-2", 170.0, 60.0).await;
    // Duplicate names are a conflict, a bad role a 422 naming the field.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/users",
        Auth::Cookie(&a),
        Some(json!({"name": "olga", "role": "operator", "password": "0123456789ab"})),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/users",
        Auth::Cookie(&a),
        Some(json!({"name": "x2", "role": "boss", "password": "0123456789ab"})),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    assert!(r.body["error"]["fields"]["role"].is_string(), "{}", r.text);
}

#[sqlx::test(migrations = "../migrations")]
async fn an_api_key_reads_scans_only(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let r = call(
        &s,
        Method::POST,
        "/api/v1/api-keys",
        Auth::Cookie(&a),
        Some(json!({"name": "tablet-1"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let key = r.body["key"].as_str().expect("key").to_string();
    let key_id = r.body["id"].as_i64().expect("id");
    let stored: String = sqlx::query_scalar("SELECT key_hash FROM api_keys")
        .fetch_one(&s.db)
        .await
        .expect("hash");
    assert!(
        !stored.contains(&key) && stored.len() == 64,
        "stored hashed"
    );
    let r = call(
        &s,
        Method::POST,
        "/api/v1/api-keys",
        Auth::Cookie(&a),
        Some(json!({"name": "tablet-1"})),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");

    let pid = new_patient(&s, &a, "P-1", 170.0, 60.0).await;
    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&a),
        Some(json!({"patient_id": pid})),
    )
    .await;
    let sid = r.body["id"].as_i64().expect("scan id");

    for uri in [
        "/api/v1/scans".to_string(),
        format!("/api/v1/scans/{sid}"),
        format!("/api/v1/scans/{sid}/transitions"),
        format!("/api/v1/scans/{sid}/frames"),
        format!("/api/v1/scans/{sid}/telemetry.csv"),
        "/api/v1/session".to_string(),
    ] {
        let r = call(&s, Method::GET, &uri, Auth::Bearer(&key), None).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}: {}", r.text);
    }
    for (m, uri, body) in [
        (Method::GET, "/api/v1/patients".to_string(), None),
        (Method::GET, format!("/api/v1/patients/{pid}"), None),
        (
            Method::POST,
            "/api/v1/patients".to_string(),
            Some(patient_body("P-9", 170.0, 60.0)),
        ),
        (
            Method::POST,
            "/api/v1/scans".to_string(),
            Some(json!({"patient_id": pid})),
        ),
        (Method::POST, format!("/api/v1/scans/{sid}/start"), None),
        (Method::POST, format!("/api/v1/scans/{sid}/abort"), None),
        (Method::GET, "/api/v1/audit".to_string(), None),
    ] {
        let r = call(&s, m.clone(), &uri, Auth::Bearer(&key), body).await;
        assert_error(&r, StatusCode::FORBIDDEN, "forbidden");
    }
    // The export by the key is audited under its name.
    let who: String = sqlx::query_scalar("SELECT actor_name FROM audit WHERE action = 'export'")
        .fetch_one(&s.db)
        .await
        .expect("export row");
    assert_eq!(who, "tablet-1");
    // Revoked: 401, and a second revoke is a 404.
    let r = call(
        &s,
        Method::DELETE,
        &format!("/api/v1/api-keys/{key_id}"),
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::NO_CONTENT);
    let r = call(&s, Method::GET, "/api/v1/scans", Auth::Bearer(&key), None).await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    let r = call(
        &s,
        Method::DELETE,
        &format!("/api/v1/api-keys/{key_id}"),
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
}

#[sqlx::test(migrations = "../migrations")]
async fn patients_create_validate_list_search_update(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let o = operator(&s, &a).await;
    let r = call(
        &s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(&o),
        Some(patient_body("P-001", 160.0, 64.0)),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.body["bmi"], 25.0);
    let id = r.body["id"].as_i64().expect("id");

    let r = call(
        &s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(&o),
        Some(patient_body("P-001", 160.0, 64.0)),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");

    let mut bad = patient_body("P-002", 49.0, 301.0);
    bad["date_of_birth"] = json!("2001-02-30");
    bad["pseudonym"] = json!("");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(&o),
        Some(bad),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    let fields = r.body["error"]["fields"].as_object().expect("fields");
    for f in ["height_cm", "weight_kg", "date_of_birth", "pseudonym"] {
        assert!(fields.contains_key(f), "{f} named: {}", r.text);
    }
    // Edges are inside.
    new_patient(&s, &o, "P-edge-lo", 50.0, 10.0).await;
    new_patient(&s, &o, "P-edge-hi", 250.0, 300.0).await;

    // A missing field and a field of the wrong type are 422s naming the field.
    let r = call(&s, Method::POST, "/api/v1/patients", Auth::Cookie(&o),
        Some(json!({"pseudonym": "x", "name": "y", "date_of_birth": "2000-01-01", "sex": "female", "height_cm": 170}))).await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    assert!(
        r.body["error"]["fields"]["weight_kg"].is_string(),
        "{}",
        r.text
    );
    let mut wrong = patient_body("P-3", 170.0, 60.0);
    wrong["height_cm"] = json!("tall");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(&o),
        Some(wrong),
    )
    .await;
    assert!(
        r.body["error"]["fields"]["height_cm"].is_string(),
        "{}",
        r.text
    );
    let mut sex = patient_body("P-3", 170.0, 60.0);
    sex["sex"] = json!("x");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/patients",
        Auth::Cookie(&o),
        Some(sex),
    )
    .await;
    assert!(r.body["error"]["fields"]["sex"].is_string(), "{}", r.text);
    // Not JSON at all: 400 in the same shape.
    let req = Request::post("/api/v1/patients")
        .header(header::COOKIE, &o)
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from("{not json"))
        .expect("req");
    let resp = app(s.clone()).oneshot(req).await.expect("resp");
    assert_eq!(resp.status(), StatusCode::BAD_REQUEST);
    let body: Value =
        serde_json::from_slice(&resp.into_body().collect().await.expect("b").to_bytes())
            .expect("json");
    assert_eq!(body["error"]["code"], "bad_request");

    for i in 0..30 {
        new_patient(&s, &o, &format!("S-{i:02}"), 170.0, 70.0).await;
    }
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients?per_page=10&page=2",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["total"], 33);
    assert_eq!(r.body["items"].as_array().expect("items").len(), 10);
    assert_eq!(r.body["items"][0]["pseudonym"], "S-19");
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients?q=S-1",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["total"], 10, "{}", r.text);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients?q=%25",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["total"], 0, "'%' is literal: {}", r.text);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients?per_page=0",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert!(
        r.body["error"]["fields"]["per_page"].is_string(),
        "{}",
        r.text
    );
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients?page=x",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    assert!(r.body["error"]["fields"]["page"].is_string(), "{}", r.text);

    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/patients/{id}"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["pseudonym"], "P-001");
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients/9999",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients/abc",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::BAD_REQUEST, "bad_request");
    let r = call(
        &s,
        Method::PUT,
        &format!("/api/v1/patients/{id}"),
        Auth::Cookie(&o),
        Some(patient_body("P-001", 180.0, 97.2)),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["bmi"], 30.0);
    let r = call(
        &s,
        Method::PUT,
        "/api/v1/patients/9999",
        Auth::Cookie(&o),
        Some(patient_body("P-x", 180.0, 90.0)),
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(
        &s,
        Method::PUT,
        &format!("/api/v1/patients/{id}"),
        Auth::Cookie(&o),
        Some(patient_body("S-00", 180.0, 90.0)),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let r = call(
        &s,
        Method::PUT,
        &format!("/api/v1/patients/{id}"),
        Auth::Cookie(&o),
        Some(patient_body("P-001", 251.0, 90.0)),
    )
    .await;
    assert!(
        r.body["error"]["fields"]["height_cm"].is_string(),
        "{}",
        r.text
    );

    let rows: Vec<(String, String)> = sqlx::query_as(
        "SELECT actor_name, action FROM audit WHERE target_kind = 'patient' AND target_id = ? ORDER BY id")
        .bind(id).fetch_all(&s.db).await.expect("audit");
    assert_eq!(
        rows,
        [
            ("olga".to_string(), "create".to_string()),
            // GET /patients/{id}: reading a record is audited (issue 23).
            ("olga".to_string(), "read".to_string()),
            ("olga".to_string(), "update".to_string())
        ]
    );
}

#[sqlx::test(migrations = "../migrations")]
async fn the_force_preview_follows_the_bmi_policy(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    // BMI 17.3, 20.8, 27.7, 34.6 → 7, 10, 12, 15 N.
    for (w, expected) in [(50.0, 7.0), (60.0, 10.0), (80.0, 12.0), (100.0, 15.0)] {
        let id = new_patient(&s, &a, &format!("W{w}"), 170.0, w).await;
        let r = call(
            &s,
            Method::GET,
            &format!("/api/v1/patients/{id}/force-preview"),
            Auth::Cookie(&a),
            None,
        )
        .await;
        assert_eq!(r.body["policy_n"], expected, "{}", r.text);
        assert_eq!(r.body["setpoint_n"], expected);
        assert_eq!(r.body["min_n"], 3.0);
        assert_eq!(r.body["max_n"], 20.0);
        let r = call(
            &s,
            Method::GET,
            &format!("/api/v1/patients/{id}/force-preview?override_n=20"),
            Auth::Cookie(&a),
            None,
        )
        .await;
        assert_eq!(r.body["setpoint_n"], 20.0);
        let r = call(
            &s,
            Method::GET,
            &format!("/api/v1/patients/{id}/force-preview?override_n=20.5"),
            Auth::Cookie(&a),
            None,
        )
        .await;
        assert!(
            r.body["error"]["fields"]["override_n"].is_string(),
            "{}",
            r.text
        );
    }
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients/999/force-preview",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(
        &s,
        Method::GET,
        "/api/v1/force-policy",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_eq!(r.body["force_n"], json!([7.0, 10.0, 12.0, 15.0]));
}

#[sqlx::test(migrations = "../migrations")]
async fn scans_validate_and_refuse_illegal_transitions(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let o = operator(&s, &a).await;
    let pid = new_patient(&s, &o, "P-1", 170.0, 80.0).await; // BMI 27.7 → 12 N

    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": 999, "speed_mm_s": 0, "start_mm": -1, "length_mm": 500})),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    for f in ["patient_id", "speed_mm_s", "start_mm", "length_mm"] {
        assert!(r.body["error"]["fields"][f].is_string(), "{f}: {}", r.text);
    }
    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid, "force_n": 14.0})),
    )
    .await;
    assert!(
        r.body["error"]["fields"]["override_reason"].is_string(),
        "{}",
        r.text
    );
    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid, "force_n": 2.5, "override_reason": "thin"})),
    )
    .await;
    assert!(
        r.body["error"]["fields"]["force_n"].is_string(),
        "{}",
        r.text
    );
    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid, "profile_id": 5})),
    )
    .await;
    assert!(
        r.body["error"]["fields"]["profile_id"].is_string(),
        "{}",
        r.text
    );

    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.body["state"], "created");
    assert_eq!(r.body["force_setpoint_n"], 12.0);
    assert_eq!(r.body["force_override"], false);
    let plain = r.body["id"].as_i64().expect("id");
    let r = call(&s, Method::POST, "/api/v1/scans", Auth::Cookie(&o),
        Some(json!({"patient_id": pid, "force_n": 14.0, "override_reason": "guarding", "speed_mm_s": 5, "length_mm": 120}))).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.body["force_setpoint_n"], 14.0);
    assert_eq!(r.body["force_policy_n"], 12.0);
    assert_eq!(r.body["force_override"], true);
    assert_eq!(r.body["override_reason"], "guarding");
    let overridden = r.body["id"].as_i64().expect("id");

    // No control thread: the start is refused (503) and nothing changes.
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{plain}/start"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::SERVICE_UNAVAILABLE, "unavailable");
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{plain}"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["state"], "created");

    // Abort a created scan: it is closed with who and why; then it can neither start nor abort.
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{plain}/abort"),
        Auth::Cookie(&o),
        Some(json!({"reason": "patient left"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["state"], "aborted");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{plain}/abort"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{plain}/start"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{plain}/transitions"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    let t = r.body.as_array().expect("transitions");
    assert_eq!(t.len(), 2);
    assert_eq!(t[1]["from_state"], "created");
    assert_eq!(t[1]["to_state"], "aborted");
    assert_eq!(t[1]["actor"], "user:olga");
    assert_eq!(t[1]["reason"], "patient left");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{overridden}/abort"),
        Auth::Cookie(&o),
        Some(json!({"reason": 5})),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");

    // Only one scan runs at a time.
    sqlx::query("UPDATE scans SET state = 'running' WHERE id = ?")
        .bind(overridden)
        .execute(&s.db)
        .await
        .expect("set");
    let third = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid})),
    )
    .await
    .body["id"]
        .as_i64()
        .expect("id");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{third}/start"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    assert!(r.body["error"]["message"]
        .as_str()
        .expect("m")
        .contains(&overridden.to_string()));

    for uri in [
        "/api/v1/scans/999",
        "/api/v1/scans/999/transitions",
        "/api/v1/scans/999/frames",
        "/api/v1/scans/999/telemetry.csv",
        "/api/v1/scans/999/frames/0",
    ] {
        let r = call(&s, Method::GET, uri, Auth::Cookie(&o), None).await;
        assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    }
    for uri in ["/api/v1/scans/999/start", "/api/v1/scans/999/abort"] {
        let r = call(&s, Method::POST, uri, Auth::Cookie(&o), None).await;
        assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    }
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans?patient_id={pid}&state=created"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["total"], 1, "{}", r.text);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/scans?state=bogus",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");

    // The audit trail has who created and aborted what.
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/audit?target_kind=scan&target_id={plain}"),
        Auth::Cookie(&a),
        None,
    )
    .await;
    let actions: Vec<&str> = r.body["items"]
        .as_array()
        .expect("items")
        .iter()
        .map(|e| e["action"].as_str().expect("a"))
        .collect();
    assert_eq!(actions, ["abort", "start_refused", "create"], "{}", r.text);
    assert!(r.body["items"]
        .as_array()
        .expect("i")
        .iter()
        .all(|e| e["actor_name"] == "olga"));
}

#[sqlx::test(migrations = "../migrations")]
async fn scans_left_running_become_interrupted(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let pid = new_patient(&s, &a, "P-1", 170.0, 60.0).await;
    let id = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&a),
        Some(json!({"patient_id": pid})),
    )
    .await
    .body["id"]
        .as_i64()
        .expect("id");
    sqlx::query("UPDATE scans SET state = 'running' WHERE id = ?")
        .bind(id)
        .execute(&s.db)
        .await
        .expect("set");
    let ids = spinesweep_server::db::interrupt_running_scans(&s.db)
        .await
        .expect("ok");
    assert_eq!(ids, [id]);
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{id}/transitions"),
        Auth::Cookie(&a),
        None,
    )
    .await;
    let last = r.body.as_array().expect("t").last().cloned().expect("one");
    assert_eq!(last["to_state"], "interrupted");
    assert_eq!(last["actor"], "system");
    assert!(spinesweep_server::db::interrupt_running_scans(&s.db)
        .await
        .expect("ok")
        .is_empty());
}

#[sqlx::test(migrations = "../migrations")]
async fn openapi_unknown_routes_and_static_files(pool: SqlitePool) {
    let s = state(pool);
    let r = call(&s, Method::GET, "/api/openapi.json", Auth::None, None).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["openapi"], "3.1.0");
    let paths = r.body["paths"].as_object().expect("paths");
    for p in [
        "/api/v1/patients",
        "/api/v1/patients/{id}",
        "/api/v1/scans/{id}/start",
        "/api/v1/scans/{id}/abort",
        "/api/v1/setup",
        "/api/v1/session",
        "/api/v1/scans/{id}/live",
        "/api/v1/demonstrations",
        "/api/v1/demonstrations/{id}/stop",
        "/api/v1/demonstrations/{id}/samples.csv",
        "/api/v1/profiles",
        "/api/v1/profiles/{id}",
        "/api/v1/robot/description",
        "/api/v1/robot/scene",
        "/api/v1/scans/{id}/plan",
        "/healthz",
    ] {
        assert!(paths.contains_key(p), "{p} described");
    }
    assert!(r.body["components"]["securitySchemes"]["api_key"].is_object());
    // Each operation has its own id (schemathesis found `list`, `create` and `fetch` twice each:
    // patients' and scans'), and documents the 400 its extractors answer to what does not parse.
    let mut ids = std::collections::BTreeMap::new();
    for (p, item) in paths {
        for (method, op) in item.as_object().expect("path item") {
            let id = op["operationId"].as_str().expect("an operationId");
            if let Some(other) = ids.insert(id.to_string(), format!("{method} {p}")) {
                panic!("operationId {id} of both {other} and {method} {p}");
            }
            if op.get("parameters").is_some() || op.get("requestBody").is_some() {
                assert!(op["responses"]["400"].is_object(), "{method} {p}: no 400");
            }
        }
    }
    assert_eq!(ids["list_scans"], "get /api/v1/scans");
    let paging = &paths["/api/v1/patients"]["get"]["parameters"];
    let per_page = paging
        .as_array()
        .and_then(|a| a.iter().find(|x| x["name"] == "per_page"))
        .expect("per_page");
    assert_eq!(per_page["schema"]["maximum"], 200, "{per_page}");
    let a = admin(&s).await;
    let r = call(
        &s,
        Method::GET,
        "/api/v1/patients/9223372036854775808",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST, "{}", r.text);
    let r = call(&s, Method::GET, "/api/v1/nothing-here", Auth::None, None).await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(&s, Method::GET, "/", Auth::None, None).await;
    assert_eq!(r.status, StatusCode::OK, "the console served at /");
    // Only the console's own assets (issue 23): not the README, tests or tools beside them.
    for path in [
        "/README.md",
        "/tests/e2e.mjs",
        "/tools/vendor.mjs",
        "/package.json",
    ] {
        let r = call(&s, Method::GET, path, Auth::None, None).await;
        assert_eq!(r.status, StatusCode::NOT_FOUND, "{path}");
    }
}

/// Stores a recorded demonstration directly (the control thread's part is in server_scan.rs): the
/// CSV of one of the synthetic demonstrations `spinesweep learn --synthetic` uses.
async fn stored_demonstration(s: &AppState, csv: &str, rows: usize, state: &str) -> i64 {
    sqlx::query(
        "INSERT INTO demonstrations (state, length_mm, speed_mm_s, force_n, seed, samples, csv,
            recorded_by) VALUES (?, 100, 10, 10, 1, ?, ?, 'user:ada')",
    )
    .bind(state)
    .bind(rows as i64)
    .bind(csv)
    .execute(&s.db)
    .await
    .expect("insert")
    .last_insert_rowid()
}

#[sqlx::test(migrations = "../migrations")]
async fn demonstrations_and_profiles_validate_refuse_and_learn(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    let o = operator(&s, &a).await;

    // Recording needs the control thread: refused, and nothing is left behind but the audit row.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/demonstrations",
        Auth::Cookie(&o),
        Some(json!({"length_mm": 60})),
    )
    .await;
    assert_error(&r, StatusCode::SERVICE_UNAVAILABLE, "unavailable");
    let rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM demonstrations")
        .fetch_one(&s.db)
        .await
        .expect("count");
    assert_eq!(rows, 0, "a refused recording leaves no record");
    let refused: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM audit WHERE action = 'record_refused' AND actor_name = 'olga'",
    )
    .fetch_one(&s.db)
    .await
    .expect("audit");
    assert_eq!(refused, 1);
    // Field errors name the fields.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/demonstrations",
        Auth::Cookie(&o),
        Some(json!({"length_mm": 0, "speed_mm_s": 80, "force_n": 30, "patient_id": 99})),
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    for field in ["length_mm", "speed_mm_s", "force_n", "patient_id"] {
        assert!(r.body["error"]["fields"][field].is_string(), "{}", r.text);
    }
    // Not during a scan, and no scan starts during a recording.
    let pid = new_patient(&s, &a, "P-1", 170.0, 60.0).await;
    let scan = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid})),
    )
    .await
    .body["id"]
        .as_i64()
        .expect("scan");
    sqlx::query("UPDATE scans SET state = 'running' WHERE id = ?")
        .bind(scan)
        .execute(&s.db)
        .await
        .expect("running");
    let r = call(
        &s,
        Method::POST,
        "/api/v1/demonstrations",
        Auth::Cookie(&o),
        Some(json!({})),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    assert!(
        r.body["error"]["message"]
            .as_str()
            .expect("m")
            .contains(&format!("scan {scan} is running")),
        "{}",
        r.text
    );
    sqlx::query("UPDATE scans SET state = 'aborted' WHERE id = ?")
        .bind(scan)
        .execute(&s.db)
        .await
        .expect("aborted");

    // Five synthetic demonstrations; one still being recorded.
    let synth = control::lfd::synth::synthesize(&control::lfd::synth::SynthConfig::default(), 3);
    let mut ids = Vec::new();
    for d in &synth[..4] {
        ids.push(stored_demonstration(&s, &d.to_csv(), d.len(), "recorded").await);
    }
    let recording = stored_demonstration(&s, &synth[4].to_csv(), 0, "recording").await;
    let scan2 = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid})),
    )
    .await
    .body["id"]
        .as_i64()
        .expect("scan");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/scans/{scan2}/start"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    assert!(r
        .text
        .contains(&format!("demonstration {recording} is being recorded")));
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/demonstrations/{recording}/samples.csv"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");

    // The list and one CSV.
    let r = call(
        &s,
        Method::GET,
        "/api/v1/demonstrations?state=recorded",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["total"], 4);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/demonstrations?state=bogus",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/demonstrations/{}/samples.csv", ids[0]),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK);
    let back = control::lfd::demo::Demonstration::from_csv("back", &r.text).expect("parses");
    assert_eq!(back.len(), synth[0].len());

    // Learning: each bad request is refused, naming why, and stores nothing.
    let learn = |name: &str, ids: Vec<i64>| json!({"name": name, "demonstration_ids": ids});
    for (body, field, why) in [
        (learn("p", vec![ids[0]]), "demonstration_ids", "at least 2"),
        (
            learn("p", vec![ids[0], ids[0]]),
            "demonstration_ids",
            "listed twice",
        ),
        (
            learn("p", vec![ids[0], 9999, 9998]),
            "demonstration_ids",
            "no such demonstration: 9998, 9999",
        ),
        (
            learn("p", vec![ids[0], recording]),
            "demonstration_ids",
            "not recorded",
        ),
        (learn(" ", vec![ids[0], ids[1]]), "name", "1–64"),
    ] {
        let r = call(
            &s,
            Method::POST,
            "/api/v1/profiles",
            Auth::Cookie(&o),
            Some(body),
        )
        .await;
        assert_error(&r, StatusCode::UNPROCESSABLE_ENTITY, "validation");
        let msg = r.body["error"]["fields"][field].as_str().unwrap_or("");
        assert!(msg.contains(why), "{field}: {}", r.text);
    }
    let r = call(
        &s,
        Method::POST,
        "/api/v1/profiles",
        Auth::Cookie(&o),
        Some(json!({"name": "lumbar-soft", "demonstration_ids": ids, "k": 3})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let profile = r.body["id"].as_i64().expect("id");
    assert_eq!(r.body["demonstration_ids"], json!(ids));
    assert_eq!(r.body["learned_by"], "user:olga");
    for g in [
        "position_gmm",
        "velocity_gmm",
        "orientation_gmm",
        "angular_velocity_gmm",
    ] {
        let m = &r.body[g];
        assert_eq!(m["priors"].as_array().expect("priors").len(), 3, "{g}");
        assert_eq!(m["means"][0].as_array().expect("mean").len(), 4, "{g}");
        assert_eq!(m["covariances"][0][0].as_array().expect("cov").len(), 4);
    }
    let schedule = r.body["schedule"].as_array().expect("schedule");
    assert_eq!(
        schedule.len(),
        control::lfd::LearnConfig::default().schedule.samples
    );
    assert!(schedule[0]["ku_p"][0][0].as_f64().expect("k") > 0.0);
    let plots = &r.body["plots"];
    assert_eq!(
        plots["position"]["demos"].as_array().expect("demos").len(),
        4
    );
    assert_eq!(
        plots["stiffness"]["ku_p"][1].as_array().expect("k").len(),
        plots["stiffness"]["distance_mm"]
            .as_array()
            .expect("d")
            .len()
    );
    // Its name is taken now: 409, and still one profile.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/profiles",
        Auth::Cookie(&a),
        Some(json!({"name": "lumbar-soft", "demonstration_ids": [ids[0], ids[1]]})),
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let r = call(&s, Method::GET, "/api/v1/profiles", Auth::Cookie(&a), None).await;
    assert_eq!(r.body["total"], 1, "{}", r.text);
    assert_eq!(r.body["items"][0]["k"], 3);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/profiles/4242",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let learned: (String, String) = sqlx::query_as(
        "SELECT actor_name, detail FROM audit WHERE action = 'learn' AND target_id = ?",
    )
    .bind(profile)
    .fetch_one(&s.db)
    .await
    .expect("audit");
    assert_eq!(learned.0, "olga");
    assert!(learned.1.contains("demonstration_ids"), "{}", learned.1);
    // A scan can be created with it.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/scans",
        Auth::Cookie(&o),
        Some(json!({"patient_id": pid, "profile_id": profile})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.body["profile_id"], profile);

    // Stop: unknown is 404, not recording is 409.
    let r = call(
        &s,
        Method::POST,
        "/api/v1/demonstrations/4242/stop",
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(
        &s,
        Method::POST,
        &format!("/api/v1/demonstrations/{}/stop", ids[0]),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");

    // A tablet's key reads them, and writes none.
    let key = call(
        &s,
        Method::POST,
        "/api/v1/api-keys",
        Auth::Cookie(&a),
        Some(json!({"name": "tablet-1"})),
    )
    .await
    .body["key"]
        .as_str()
        .expect("key")
        .to_string();
    for uri in [
        "/api/v1/demonstrations".to_string(),
        format!("/api/v1/demonstrations/{}", ids[0]),
        format!("/api/v1/demonstrations/{}/samples.csv", ids[0]),
        "/api/v1/profiles".to_string(),
        format!("/api/v1/profiles/{profile}"),
    ] {
        let r = call(&s, Method::GET, &uri, Auth::Bearer(&key), None).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}: {}", r.text);
    }
    for (uri, body) in [
        ("/api/v1/demonstrations".to_string(), json!({})),
        (
            format!("/api/v1/demonstrations/{recording}/stop"),
            json!({}),
        ),
        (
            "/api/v1/profiles".to_string(),
            json!({"name": "tablet", "demonstration_ids": ids}),
        ),
    ] {
        let r = call(&s, Method::POST, &uri, Auth::Bearer(&key), Some(body)).await;
        assert_error(&r, StatusCode::FORBIDDEN, "forbidden");
    }
    let r = call(&s, Method::GET, "/api/v1/profiles", Auth::None, None).await;
    assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");

    // A recording left by a killed server is interrupted at the next start.
    let ids_int = spinesweep_server::db::interrupt_recording_demonstrations(&s.db)
        .await
        .expect("interrupt");
    assert_eq!(ids_int, [recording]);
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/demonstrations/{recording}"),
        Auth::Cookie(&o),
        None,
    )
    .await;
    assert_eq!(r.body["state"], "interrupted", "{}", r.text);
}

/// Found by schemathesis (`tests/server_schemathesis.rs`): the offset `(page − 1) · per_page`
/// overflowed for a page near `i64::MAX` — a panic in a debug build (the connection dropped
/// without a response), a wrapped negative offset that SQLite reads as 0 (the first page) in a
/// release build. A page past the last representable row is past the end: empty, like any other.
#[sqlx::test(migrations = "../migrations")]
async fn a_page_far_past_the_end_is_empty(pool: SqlitePool) {
    let s = state(pool);
    let a = admin(&s).await;
    new_patient(&s, &a, "P-1", 170.0, 65.0).await;
    for (uri, page) in [
        (
            "/api/v1/patients?page=361402628027313792",
            361402628027313792i64,
        ),
        (
            "/api/v1/patients?page=9223372036854775807&per_page=200",
            i64::MAX,
        ),
        ("/api/v1/scans?page=361402628027313792", 361402628027313792),
        (
            "/api/v1/audit?page=9223372036854775807&per_page=7",
            i64::MAX,
        ),
    ] {
        let r = call(&s, Method::GET, uri, Auth::Cookie(&a), None).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}: {}", r.text);
        assert_eq!(r.body["page"], page, "{uri}");
        assert_eq!(
            r.body["items"].as_array().map(Vec::len),
            Some(0),
            "{uri}: {}",
            r.text
        );
    }
    let r = call(&s, Method::GET, "/api/v1/patients", Auth::Cookie(&a), None).await;
    assert_eq!(
        r.body["items"].as_array().map(Vec::len),
        Some(1),
        "{}",
        r.text
    );
    let r = call(&s, Method::GET, "/api/v1/audit", Auth::Cookie(&a), None).await;
    assert!(r.body["total"].as_i64() > Some(0), "{}", r.text);
}

/// A state whose scene is loaded from the shipped URDF and a curved phantom, as `serve` loads it.
fn scene_state(pool: SqlitePool, phantom: &str) -> (AppState, ServerConfig) {
    let root = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let cfg = ServerConfig {
        data_dir: std::env::temp_dir().join("spinesweep-api-test"),
        web_dir: root.join("web"),
        urdf: root.join("config/robots/xarm6.urdf"),
        phantom: root.join("config/phantoms").join(phantom),
        ..ServerConfig::default()
    };
    let mut s = AppState::new(pool, cfg.clone(), Arc::new(Offline));
    s.scene = Some(Arc::new(
        spinesweep_server::scene::Scene::load(&cfg).expect("scene"),
    ));
    (s, cfg)
}

fn point(v: &Value) -> nalgebra::Vector3<f64> {
    let a = v.as_array().expect("[x, y, z]");
    assert_eq!(a.len(), 3, "{v}");
    nalgebra::Vector3::new(
        a[0].as_f64().expect("x"),
        a[1].as_f64().expect("y"),
        a[2].as_f64().expect("z"),
    )
}

/// The skin over the straight L5–T1 tip axis at height `s`, from the phantom itself.
fn skin_on_axis(ph: &control::phantom::Phantom, s: f64, lateral: f64) -> nalgebra::Vector3<f64> {
    let l = ph.spine_length_m();
    let r = ph.lateral_offset_m(l) * s / l + lateral;
    ph.surface().skin_point(r, s).0
}

#[sqlx::test(migrations = "../migrations")]
async fn the_description_scene_and_plans_come_from_the_configured_files(pool: SqlitePool) {
    use control::sim::Surface;
    let (s, cfg) = scene_state(pool, "right-thoracic-25.toml");
    let ph = control::phantom::Phantom::from_file(&cfg.phantom).expect("phantom");
    let a = admin(&s).await;
    let r = call(
        &s,
        Method::POST,
        "/api/v1/api-keys",
        Auth::Cookie(&a),
        Some(json!({"name": "tablet-3d"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    let key = r.body["key"].as_str().expect("key").to_string();

    // The description is the configured file, as XML, for a session and an API key.
    let urdf = std::fs::read_to_string(&cfg.urdf).expect("urdf");
    for auth in [Auth::Cookie(&a), Auth::Bearer(&key)] {
        let r = call(&s, Method::GET, "/api/v1/robot/description", auth, None).await;
        assert_eq!(r.status, StatusCode::OK, "{}", r.text);
        assert_eq!(r.content_type.as_deref(), Some("application/xml"));
        assert_eq!(r.text, urdf);
    }

    // The scene: the phantom's skin, L5 and T1, nothing of its spinous-process line.
    let r = call(
        &s,
        Method::GET,
        "/api/v1/robot/scene",
        Auth::Bearer(&key),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    let mut keys: Vec<&str> = r
        .body
        .as_object()
        .expect("object")
        .keys()
        .map(String::as_str)
        .collect();
    keys.sort_unstable();
    assert_eq!(keys, ["axis", "frame", "l5", "phantom", "skin", "t1"]);
    assert_eq!(r.body["phantom"]["name"], "right-thoracic-25");
    assert_eq!(r.body["phantom"]["spine_length_m"], 0.4);
    let skin = &r.body["skin"];
    let (rows, cols) = (
        skin["rows"].as_u64().expect("rows") as usize,
        skin["cols"].as_u64().expect("cols") as usize,
    );
    assert!(rows >= 20 && cols >= 10, "{rows} × {cols}");
    let pts = skin["points"].as_array().expect("points");
    assert_eq!(pts.len(), rows * cols);
    assert_eq!(skin["s_m"].as_array().expect("s").len(), rows);
    assert_eq!(skin["r_m"].as_array().expect("r").len(), cols);
    let frame = ph.frame();
    let (mut s_lo, mut s_hi, mut n_lo, mut n_hi, mut r_lo, mut r_hi) =
        (f64::MAX, f64::MIN, f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in pts {
        let p = point(p);
        let d = ph.surface().query(&p).signed_distance_m;
        assert!(d.abs() < 1e-9, "a mesh point {d} m off the skin: {p:?}");
        let l = frame.to_local(&p);
        (s_lo, s_hi) = (s_lo.min(l.y), s_hi.max(l.y));
        (n_lo, n_hi) = (n_lo.min(l.z), n_hi.max(l.z));
        (r_lo, r_hi) = (r_lo.min(l.x), r_hi.max(l.x));
    }
    assert!(
        s_lo <= 0.0 && s_hi >= 0.4,
        "the mesh covers L5..T1: {s_lo}..{s_hi}"
    );
    assert!(
        r_lo < -0.1 && r_hi > 0.1,
        "and the back's width: {r_lo}..{r_hi}"
    );
    assert!(
        n_hi - n_lo > 0.005,
        "a curved back, not a plane: {n_lo}..{n_hi}"
    );
    let l5 = ph.probe_pose(&control::phantom::ProbePlacement::default());
    let t1 = ph.probe_pose(&control::phantom::ProbePlacement {
        s_m: 0.4,
        ..Default::default()
    });
    assert!((point(&r.body["l5"]) - l5.translation.vector).norm() < 1e-9);
    assert!((point(&r.body["t1"]) - t1.translation.vector).norm() < 1e-9);
    assert_eq!(r.body["axis"][0], r.body["l5"]);
    assert_eq!(r.body["axis"][1], r.body["t1"]);
    assert!((point(&r.body["frame"]["origin"]) - frame.origin).norm() < 1e-12);

    // A plan: the skin over the straight axis at the start and the end, for an API key.
    let pid = new_patient(&s, &a, "P-3D", 170.0, 60.0).await;
    let mut ids = Vec::new();
    for body in [
        json!({"patient_id": pid, "start_mm": 50.0, "length_mm": 200.0}),
        json!({"patient_id": pid}),
        json!({"patient_id": pid, "start_mm": 390.0, "length_mm": 50.0}),
    ] {
        let r = call(
            &s,
            Method::POST,
            "/api/v1/scans",
            Auth::Cookie(&a),
            Some(body),
        )
        .await;
        assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
        ids.push(r.body["id"].as_i64().expect("id"));
    }
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{}/plan", ids[0]),
        Auth::Bearer(&key),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["scan_id"], ids[0]);
    assert_eq!(r.body["start_mm"], 50.0);
    assert_eq!(r.body["end_mm"], 250.0);
    assert!((point(&r.body["start"]) - skin_on_axis(&ph, 0.05, 0.0)).norm() < 1e-9);
    assert!((point(&r.body["end"]) - skin_on_axis(&ph, 0.25, 0.0)).norm() < 1e-9);
    let w = r.body["band_half_width_m"].as_f64().expect("band");
    assert!(w > 0.0 && w < 0.1, "{w}");
    let plan_pts = r.body["points"].as_array().expect("points");
    assert!(plan_pts.len() >= 3);
    let mut last_s = f64::MIN;
    for p in plan_pts {
        let sm = p["s_m"].as_f64().expect("s");
        assert!(
            sm > last_s && (0.05 - 1e-12..=0.25 + 1e-12).contains(&sm),
            "{sm}"
        );
        last_s = sm;
        for (k, lateral) in [("centre", 0.0), ("left", -w), ("right", w)] {
            let q = point(&p[k]);
            assert!(
                (q - skin_on_axis(&ph, sm, lateral)).norm() < 1e-9,
                "{k} at {sm}"
            );
            assert!(ph.surface().query(&q).signed_distance_m.abs() < 1e-9);
        }
        let n = point(&p["normal"]);
        assert!(
            (n.norm() - 1.0).abs() < 1e-9 && n.dot(&frame.out) > 0.8,
            "{n:?}"
        );
    }
    // A scan to T1 from L5 starts and ends on the phantom's L5 and T1 skin points.
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{}/plan", ids[1]),
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["length_mm"], 400.0);
    assert!((point(&r.body["start"]) - l5.translation.vector).norm() < 1e-9);
    assert!((point(&r.body["end"]) - t1.translation.vector).norm() < 1e-9);
    // A range past T1 does not fit the phantom; an unknown scan is 404; no credentials 401.
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/scans/{}/plan", ids[2]),
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    assert!(r.text.contains("400 mm spine"), "{}", r.text);
    let r = call(
        &s,
        Method::GET,
        "/api/v1/scans/999/plan",
        Auth::Bearer(&key),
        None,
    )
    .await;
    assert_error(&r, StatusCode::NOT_FOUND, "not_found");
    let r = call(
        &s,
        Method::GET,
        "/api/v1/scans/abc/plan",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::BAD_REQUEST, "bad_request");
    for uri in ["/api/v1/robot/description", "/api/v1/robot/scene"] {
        let r = call(&s, Method::GET, uri, Auth::None, None).await;
        assert_error(&r, StatusCode::UNAUTHORIZED, "unauthorized");
    }
}

#[sqlx::test(migrations = "../migrations")]
async fn the_scene_follows_the_configured_phantom_and_is_503_without_one(pool: SqlitePool) {
    // Another phantom, another back: nothing of the console's old constants.
    let (s, cfg) = scene_state(pool.clone(), "high-bmi-35.toml");
    let ph = control::phantom::Phantom::from_file(&cfg.phantom).expect("phantom");
    let a = admin(&s).await;
    let r = call(
        &s,
        Method::GET,
        "/api/v1/robot/scene",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    assert_eq!(r.body["phantom"]["name"], ph.name());
    let l5 = ph.surface().skin_point(0.0, 0.0).0;
    assert!((point(&r.body["l5"]) - l5).norm() < 1e-9);

    let plain = state(pool);
    let r = call(
        &plain,
        Method::GET,
        "/api/v1/robot/scene",
        Auth::Cookie(&a),
        None,
    )
    .await;
    assert_error(&r, StatusCode::SERVICE_UNAVAILABLE, "unavailable");
}

#[sqlx::test(migrations = "../migrations")]
async fn the_setup_link_expires_and_dies_once_an_admin_exists(pool: SqlitePool) {
    // Expiry (24 h in service; shortened here).
    let mut s = state(pool.clone());
    s.setup_token_lifetime = std::time::Duration::from_millis(200);
    let token = s.issue_setup_token().await.expect("ok").expect("token");
    let r = call(&s, Method::GET, "/api/v1/setup", Auth::None, None).await;
    assert_eq!(r.body["pending"], true, "{}", r.text);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let r = call(&s, Method::GET, "/api/v1/setup", Auth::None, None).await;
    assert_eq!(r.body["pending"], false, "expired: {}", r.text);
    let body = json!({"token": token, "name": "ada", "password": "correct horse battery"});
    let r = call(&s, Method::POST, "/api/v1/setup", Auth::None, Some(body)).await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");

    // An admin made by `spinesweep user add` (another process, the same database) kills it.
    let s = state(pool.clone());
    let token = s.issue_setup_token().await.expect("ok").expect("token");
    spinesweep_server::auth::create_user(
        &pool,
        &s.passwords,
        "root",
        spinesweep_server::auth::Role::Admin,
        "correct horse battery",
    )
    .await
    .expect("user add");
    let r = call(&s, Method::GET, "/api/v1/setup", Auth::None, None).await;
    assert_eq!(r.body["pending"], false, "{}", r.text);
    let body = json!({"token": token, "name": "mallory", "password": "correct horse battery"});
    let r = call(&s, Method::POST, "/api/v1/setup", Auth::None, Some(body)).await;
    assert_error(&r, StatusCode::CONFLICT, "conflict");
    let users: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users")
        .fetch_one(&pool)
        .await
        .expect("count");
    assert_eq!(users, 1, "no second admin through the old link");
}

#[sqlx::test(migrations = "../migrations")]
async fn the_audit_trail_is_append_only_and_its_chain_shows_tampering(pool: SqlitePool) {
    use spinesweep_server::audit;
    let s = state(pool.clone());
    let cookie = admin(&s).await;
    let id = new_patient(&s, &cookie, "AUD-1", 170.0, 65.0).await;
    // Reading a patient's record is audited.
    let r = call(
        &s,
        Method::GET,
        &format!("/api/v1/patients/{id}"),
        Auth::Cookie(&cookie),
        None,
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text);
    let reads: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM audit WHERE action = 'read' AND target_kind = 'patient' AND target_id = ?",
    )
    .bind(id)
    .fetch_one(&pool)
    .await
    .expect("count");
    assert_eq!(reads, 1);
    let before = audit::verify(&pool).await.expect("verify");
    assert!(
        before.ok && before.unsealed_rows == before.rows && before.rows >= 3,
        "{before:?}"
    );
    assert_eq!(
        audit::seal(&pool).await.expect("seal"),
        before.rows as usize
    );
    let sealed = audit::verify(&pool).await.expect("verify");
    assert!(sealed.ok && sealed.unsealed_rows == 0, "{sealed:?}");
    assert_eq!(
        audit::seal(&pool).await.expect("seal"),
        0,
        "sealing is done once"
    );

    // The triggers refuse changes and removals, sealed or not.
    for sql in [
        "UPDATE audit SET actor_name = 'mallory' WHERE id = 1",
        "UPDATE audit SET hash = 'x' WHERE id = 1",
        "DELETE FROM audit WHERE id = 2",
    ] {
        let e = sqlx::query(sql).execute(&pool).await.expect_err(sql);
        assert!(e.to_string().contains("append-only"), "{sql}: {e}");
    }
    audit::record(&pool, &audit::Actor::system(), "late", "scan", None, None)
        .await
        .expect("row");
    let e = sqlx::query("UPDATE audit SET detail = 'x' WHERE hash IS NULL")
        .execute(&pool)
        .await
        .expect_err("an unsealed row's fields");
    assert!(e.to_string().contains("append-only"), "{e}");
    audit::seal(&pool).await.expect("seal");

    // With the triggers dropped (someone with the database file), the chain still tells: a row
    // removed from the middle, then a row's field changed.
    sqlx::query("DROP TRIGGER audit_no_delete")
        .execute(&pool)
        .await
        .expect("drop");
    sqlx::query("DROP TRIGGER audit_no_update")
        .execute(&pool)
        .await
        .expect("drop");
    let last: i64 = sqlx::query_scalar("SELECT MAX(id) FROM audit")
        .fetch_one(&pool)
        .await
        .expect("max");
    sqlx::query("DELETE FROM audit WHERE id = ?")
        .bind(last - 1)
        .execute(&pool)
        .await
        .expect("delete");
    let gap = audit::verify(&pool).await.expect("verify");
    assert_eq!((gap.ok, gap.first_bad_id), (false, Some(last)), "{gap:?}");
    sqlx::query("UPDATE audit SET actor_name = 'mallory' WHERE id = 2")
        .execute(&pool)
        .await
        .expect("tamper");
    let broken = audit::verify(&pool).await.expect("verify");
    assert_eq!(
        (broken.ok, broken.first_bad_id),
        (false, Some(2)),
        "{broken:?}"
    );
    assert!(
        broken
            .reason
            .as_deref()
            .unwrap_or("")
            .contains("do not match"),
        "{broken:?}"
    );
}
