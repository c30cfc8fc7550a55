//! The printable scan report (issue 23): one self-contained HTML page (its styles inline, the
//! annotated coronal image as a `data:` URI, no script) that a browser prints to two A4 pages:
//! the first with the patient, the scan, the setpoint and why, the angles, the force and tracking
//! figures and the sign-off; the second with the annotated coronal image and the events. Pure:
//! [`crate::api::reports`] gathers what goes in.
use base64::Engine;
use std::fmt::Write;

/// The report's own Content-Security-Policy: nothing but its inline styles and its inline image.
pub const REPORT_CSP: &str =
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

/// What a report shows.
#[derive(Debug, Clone)]
pub struct ReportData {
    pub scan_id: i64,
    pub patient_name: String,
    pub pseudonym: String,
    pub date_of_birth: String,
    pub sex: String,
    pub height_cm: f64,
    pub weight_kg: f64,
    pub bmi: f64,
    /// The scan's start (or creation), RFC 3339.
    pub date: String,
    /// Who started the scan (`user:NAME`).
    pub operator: String,
    pub state: String,
    pub force_setpoint_n: f64,
    /// Why this setpoint: the BMI band of the policy, or the operator's override and reason.
    pub setpoint_why: String,
    pub speed_mm_s: f64,
    pub range: String,
    pub curves: Vec<ReportCurve>,
    /// `(label, value)` rows: force error, lateral error, duration, frames.
    pub figures: Vec<(String, String)>,
    /// `(when, from → to, who, why)`.
    pub events: Vec<[String; 4]>,
    /// The annotated coronal image (PNG), when the results are ready.
    pub annotated_png: Option<Vec<u8>>,
    pub signoff: Option<Signoff>,
    /// When the report was made, RFC 3339.
    pub printed_at: String,
}

/// One measured curve.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct ReportCurve {
    pub kind: String,
    pub apex: String,
    /// The Cobb-angle estimate.
    pub angle_deg: f64,
    #[serde(default)]
    pub spinous_angle_deg: Option<f64>,
    pub side: String,
}

/// A clinician's sign-off.
#[derive(Debug, Clone, serde::Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Signoff {
    pub user_name: String,
    pub user_role: String,
    pub statement: String,
    pub signed_at: String,
}

/// HTML-escapes text for element content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

const STYLE: &str = r#"
@page { size: A4; margin: 16mm 14mm; }
* { box-sizing: border-box; }
body { font: 10.5pt/1.35 "DejaVu Sans", "Liberation Sans", Arial, sans-serif; color: #111; margin: 0; }
header { border-bottom: 2px solid #111; padding-bottom: 4mm; margin-bottom: 4mm; }
h1 { font-size: 16pt; margin: 0 0 1mm; }
h2 { font-size: 12pt; margin: 5mm 0 2mm; border-bottom: 1px solid #999; padding-bottom: 1mm; }
.muted { color: #555; }
table { border-collapse: collapse; width: 100%; }
th, td { text-align: left; padding: 1.2mm 2mm; border-bottom: 1px solid #ccc; vertical-align: top; }
dl { display: grid; grid-template-columns: 48mm 1fr; gap: 1mm 4mm; margin: 0; }
dt { font-weight: 600; }
dd { margin: 0; }
section { break-inside: avoid; }
.page2 { break-before: page; }
.coronal { display: block; max-width: 100%; max-height: 170mm; margin: 0 auto 4mm; }
.sign { margin-top: 6mm; border: 1px solid #111; padding: 4mm; }
.sign .line { margin-top: 12mm; border-top: 1px solid #111; width: 80mm; padding-top: 1mm; }
footer { margin-top: 6mm; font-size: 8.5pt; color: #555; }
@media screen { body { max-width: 190mm; margin: 8mm auto; } .page2 { border-top: 3px dashed #bbb; margin-top: 10mm; padding-top: 6mm; } }
"#;

fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".into()
    }
}

/// The report as an HTML page.
pub fn render(r: &ReportData) -> String {
    let e = escape;
    let mut h = String::with_capacity(64 * 1024);
    let _ = write!(
        h,
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>Scan report #{id} · {pseudo}</title><style>{STYLE}</style></head><body>\
         <header><h1>Spine ultrasound scan report</h1>\
         <div class=\"muted\">Scan #{id} · {date} · robotic freehand ultrasound (spinesweep)</div></header>",
        id = r.scan_id,
        pseudo = e(&r.pseudonym),
        date = e(&r.date),
    );
    let _ = write!(
        h,
        "<section><h2>Patient</h2><dl>\
         <dt>Name</dt><dd>{name}</dd><dt>Patient ID</dt><dd>{pseudo}</dd>\
         <dt>Date of birth</dt><dd>{dob}</dd><dt>Sex</dt><dd>{sex}</dd>\
         <dt>Height, weight, BMI</dt><dd>{hcm} cm, {wkg} kg, BMI {bmi}</dd></dl></section>",
        name = e(&r.patient_name),
        pseudo = e(&r.pseudonym),
        dob = e(&r.date_of_birth),
        sex = e(&r.sex),
        hcm = num(r.height_cm, 1),
        wkg = num(r.weight_kg, 1),
        bmi = num(r.bmi, 1),
    );
    let _ = write!(
        h,
        "<section><h2>Scan</h2><dl>\
         <dt>Date</dt><dd>{date}</dd><dt>Operator</dt><dd>{op}</dd><dt>Outcome</dt><dd>{state}</dd>\
         <dt>Force setpoint</dt><dd>{f} N: {why}</dd><dt>Speed, range</dt><dd>{v} mm/s, {range}</dd>\
         </dl></section>",
        date = e(&r.date),
        op = e(&r.operator),
        state = e(&r.state),
        f = num(r.force_setpoint_n, 1),
        why = e(&r.setpoint_why),
        v = num(r.speed_mm_s, 1),
        range = e(&r.range),
    );
    h.push_str("<section><h2>Curves</h2>");
    if r.curves.is_empty() {
        h.push_str("<p>No curve of 5° or more.</p>");
    } else {
        h.push_str(
            "<table><thead><tr><th>Curve</th><th>Apex</th><th>Convex side</th>\
             <th>Cobb angle (estimate)</th><th>Spinous-process angle</th></tr></thead><tbody>",
        );
        for c in &r.curves {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}°</td><td>{}</td></tr>",
                e(&c.kind),
                e(&c.apex),
                e(&c.side),
                num(c.angle_deg, 1),
                c.spinous_angle_deg
                    .map_or("—".to_string(), |a| format!("{}°", num(a, 1))),
            );
        }
        h.push_str("</tbody></table>");
    }
    h.push_str(
        "<p class=\"muted\">Estimated from the reconstructed ultrasound volume (coronal projection, \
         spinous-process line and vertebral features); not a radiograph.</p></section>",
    );
    h.push_str("<section><h2>Force and tracking</h2><dl>");
    for (k, v) in &r.figures {
        let _ = write!(h, "<dt>{}</dt><dd>{}</dd>", e(k), e(v));
    }
    h.push_str("</dl></section>");
    h.push_str("<section class=\"sign\"><h2>Sign-off</h2>");
    match &r.signoff {
        Some(s) => {
            let _ = write!(
                h,
                "<p><strong>Signed by {name}</strong> ({role}) on {at}.</p><p>“{stmt}”</p>",
                name = e(&s.user_name),
                role = e(&s.user_role),
                at = e(&s.signed_at),
                stmt = e(&s.statement),
            );
        }
        None => h.push_str(
            "<p><strong>Not signed.</strong> This report has not been reviewed by a clinician.</p>\
             <div class=\"line\">Signature, name, date</div>",
        ),
    }
    h.push_str("</section>");
    h.push_str("<div class=\"page2\"><section><h2>Coronal image with the measured curves</h2>");
    match &r.annotated_png {
        Some(png) => {
            let b64 = base64::engine::general_purpose::STANDARD.encode(png);
            let _ = write!(
                h,
                "<img class=\"coronal\" alt=\"Coronal image with the spinous-process line, the end vertebrae and the angles\" src=\"data:image/png;base64,{b64}\">",
            );
        }
        None => h.push_str("<p>No coronal image: the scan has no results.</p>"),
    }
    h.push_str("</section><section><h2>Events</h2><table><thead><tr><th>When</th><th>State</th><th>Who</th><th>Why</th></tr></thead><tbody>");
    for ev in &r.events {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            e(&ev[0]),
            e(&ev[1]),
            e(&ev[2]),
            e(&ev[3])
        );
    }
    let _ = write!(
        h,
        "</tbody></table></section><footer>Printed {} · scan #{} · spinesweep</footer></div></body></html>",
        e(&r.printed_at),
        r.scan_id
    );
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped() {
        assert_eq!(
            escape("<b>\"O'Neil\" & co</b>"),
            "&lt;b&gt;&quot;O&#39;Neil&quot; &amp; co&lt;/b&gt;"
        );
        let r = ReportData {
            scan_id: 1,
            patient_name: "<script>alert(1)</script>".into(),
            pseudonym: "P".into(),
            date_of_birth: "1990-01-01".into(),
            sex: "other".into(),
            height_cm: 170.0,
            weight_kg: 65.0,
            bmi: 22.5,
            date: "2027-01-01T10:00:00Z".into(),
            operator: "user:ada".into(),
            state: "completed".into(),
            force_setpoint_n: 10.0,
            setpoint_why: "BMI policy".into(),
            speed_mm_s: 3.0,
            range: "L5 to T1".into(),
            curves: vec![],
            figures: vec![],
            events: vec![],
            annotated_png: None,
            signoff: None,
            printed_at: "now".into(),
        };
        let html = render(&r);
        assert!(!html.contains("<script>"), "{html}");
        assert!(html.contains("Not signed"));
    }
}
