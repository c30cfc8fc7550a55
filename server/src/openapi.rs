//! The OpenAPI 3.1 description, generated from the handlers' annotations.
use crate::api::{
    admin, clinic, demonstrations, frames, patients, profiles, reports, results, scan_data, scans,
    scene, session,
};
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

#[derive(OpenApi)]
#[openapi(
    info(title = "spinesweep", description = "Robotic ultrasound scanning of the spine: patients, force setpoints, scans and their plans, the robot and the back it faces, live streams, demonstrations and impedance profiles."),
    paths(
        crate::healthz, clinic::clinic,
        session::setup_status, session::setup, session::login, session::logout, session::me,
        session::change_password,
        admin::create_user, admin::list_users, admin::disable_user, admin::enable_user,
        admin::set_password, admin::revoke_sessions, admin::create_key, admin::list_keys,
        admin::revoke_key, admin::list_audit,
        patients::create, patients::list, patients::fetch, patients::update, patients::force_preview,
        patients::progression,
        patients::policy,
        scans::create, scans::list, scans::fetch, scans::start, scans::abort, scans::transitions,
        scan_data::telemetry_csv, frames::frames, frames::frame_png, scans::pacs_resend, scene::plan,
        scene::description, scene::scene,
        results::results, results::coronal_png, results::coronal_annotated_png, results::volume_mha,
        results::coronal_dcm, reports::report_html, reports::signoff, reports::sign,
        demonstrations::record, demonstrations::stop, demonstrations::list, demonstrations::fetch,
        demonstrations::samples_csv,
        profiles::learn, profiles::list, profiles::fetch,
        crate::api::live::scan_live, crate::api::live::robot_live,
        crate::api::recordings::recording_mcap, crate::metrics::metrics,
    ),
    components(schemas(crate::error::ErrorBody, crate::robot::Sample)),
    modifiers(&Security),
    security(("session" = [])),
)]
pub struct ApiDoc;

struct Security;

impl Modify for Security {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        let c = api.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::new(
                crate::auth::SESSION_COOKIE,
            ))),
        );
        c.add_security_scheme(
            "api_key",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        document_bad_request(api);
    }
}

/// Every operation with a parameter or a body answers 400 to one that does not parse (a path
/// segment that is not an `i64`, a malformed query or JSON body: the extractors' rejections, in
/// the API's error shape), and a WebSocket route to a request that is not an upgrade (plain text).
/// The handlers' annotations leave it out; schemathesis found it undocumented on every one.
fn document_bad_request(api: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    for (path, item) in api.paths.paths.iter_mut() {
        let websocket = path.ends_with("/live");
        for op in [
            &mut item.get,
            &mut item.put,
            &mut item.post,
            &mut item.delete,
            &mut item.patch,
        ]
        .into_iter()
        .flatten()
        {
            if !(websocket || op.parameters.is_some() || op.request_body.is_some()) {
                continue;
            }
            let response = if websocket {
                ResponseBuilder::new()
                    .description("Not a WebSocket upgrade request.")
                    .build()
            } else {
                ResponseBuilder::new()
                    .description("A path, query or body that does not parse.")
                    .content(
                        "application/json",
                        ContentBuilder::new()
                            .schema(Some(Ref::from_schema_name("ErrorBody")))
                            .build(),
                    )
                    .build()
            };
            op.responses
                .responses
                .entry("400".to_string())
                .or_insert(response.into());
        }
    }
}

/// `GET /api/openapi.json`.
pub async fn openapi_json() -> axum::Json<utoipa::openapi::OpenApi> {
    axum::Json(ApiDoc::openapi())
}

#[cfg(test)]
mod tests {
    use super::ApiDoc;
    use utoipa::OpenApi;

    /// The telemetry sample's schema (control's `Sample` under its API name) describes what the
    /// live streams send: every wire field with its JSON type, the activity as a string, and not
    /// the simulator's true force.
    #[test]
    fn the_live_sample_schema_is_the_wire_format() {
        let doc = serde_json::to_value(ApiDoc::openapi()).expect("serialises");
        let s = &doc["components"]["schemas"]["LiveSample"];
        let props = s["properties"]
            .as_object()
            .expect("LiveSample has properties");
        let mut names: Vec<&str> = props.keys().map(String::as_str).collect();
        names.sort_unstable();
        let mut want = control::service::SAMPLE_FIELDS.to_vec();
        want.sort_unstable();
        assert_eq!(names, want, "{s:#}");
        assert_eq!(props["activity"]["type"], "string", "{s:#}");
        assert_eq!(props["t"]["type"], "number", "{s:#}");
        assert_eq!(props["q"]["type"], "array", "{s:#}");
        let required = s["required"].as_array().expect("required");
        assert_eq!(required.len(), want.len() - 1, "all but scan_id: {s:#}");
        assert!(!required.iter().any(|r| r == "scan_id"), "{s:#}");
    }
}
