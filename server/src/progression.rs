//! Follow-up: a patient's curves across visits (issue 23), the reason for radiation-free scoliosis
//! follow-up. The curves of the patient's completed scans with results are matched by region
//! (`kind`: thoracic, thoracolumbar, lumbar) and convex side; each matched curve's angle over the
//! visits, its change from the first visit to the last, and whether that is a progression: an
//! increase of at least [`PROGRESSION_DEG`], the clinical threshold (the usual Cobb-angle
//! measurement error is about 3–5°, so smaller changes are not taken as real). A curve decreasing
//! by as much is not a progression. A visit where a curve was not found (under 5°, no curve) adds
//! no point to it.
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The increase of a curve's angle taken as progression, degrees.
pub const PROGRESSION_DEG: f64 = 5.0;

/// One visit's measurement of a curve.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ProgressionPoint {
    pub scan_id: i64,
    /// When the scan was made (its start, UTC, RFC 3339).
    pub date: String,
    pub angle_deg: f64,
    pub apex: String,
}

/// One curve followed over the visits.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct CurveProgression {
    pub kind: String,
    pub side: String,
    /// Oldest first.
    pub points: Vec<ProgressionPoint>,
    /// Last angle minus first, degrees (0 with one point).
    pub change_deg: f64,
    /// `change_deg` ≥ 5°.
    pub progressed: bool,
}

/// `GET /api/v1/patients/{id}/progression`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Progression {
    pub curves: Vec<CurveProgression>,
}

/// A curve as the results record it (only what follow-up needs).
#[derive(Debug, Clone, Deserialize)]
pub struct MeasuredCurve {
    pub kind: String,
    pub side: String,
    pub apex: String,
    pub angle_deg: f64,
}

/// One visit: a completed scan with ready results.
#[derive(Debug, Clone)]
pub struct Visit {
    pub scan_id: i64,
    pub date: String,
    pub curves: Vec<MeasuredCurve>,
}

/// Where a region lies along the spine, for a stable order (top down).
fn region_order(kind: &str) -> u8 {
    match kind {
        "thoracic" => 0,
        "thoracolumbar" => 1,
        "lumbar" => 2,
        _ => 3,
    }
}

/// Matches the visits' curves by region and side (`visits` in any order).
pub fn follow(mut visits: Vec<Visit>) -> Progression {
    visits.sort_by(|a, b| a.date.cmp(&b.date).then(a.scan_id.cmp(&b.scan_id)));
    let mut curves: Vec<CurveProgression> = Vec::new();
    for v in &visits {
        // Two curves of one visit on the same region and side (rare): the larger is the curve.
        let mut seen: Vec<(&str, &str, &MeasuredCurve)> = Vec::new();
        for c in v.curves.iter().filter(|c| c.angle_deg.is_finite()) {
            match seen
                .iter_mut()
                .find(|(k, s, _)| *k == c.kind && *s == c.side)
            {
                Some(entry) if entry.2.angle_deg < c.angle_deg => entry.2 = c,
                Some(_) => {}
                None => seen.push((&c.kind, &c.side, c)),
            }
        }
        for (kind, side, c) in seen {
            let point = ProgressionPoint {
                scan_id: v.scan_id,
                date: v.date.clone(),
                angle_deg: c.angle_deg,
                apex: c.apex.clone(),
            };
            match curves.iter_mut().find(|p| p.kind == kind && p.side == side) {
                Some(p) => p.points.push(point),
                None => curves.push(CurveProgression {
                    kind: kind.to_string(),
                    side: side.to_string(),
                    points: vec![point],
                    change_deg: 0.0,
                    progressed: false,
                }),
            }
        }
    }
    for c in &mut curves {
        let (first, last) = (&c.points[0], &c.points[c.points.len() - 1]);
        c.change_deg = last.angle_deg - first.angle_deg;
        c.progressed = c.change_deg >= PROGRESSION_DEG;
    }
    curves.sort_by(|a, b| {
        region_order(&a.kind)
            .cmp(&region_order(&b.kind))
            .then(a.side.cmp(&b.side))
    });
    Progression { curves }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(kind: &str, side: &str, apex: &str, angle_deg: f64) -> MeasuredCurve {
        MeasuredCurve {
            kind: kind.into(),
            side: side.into(),
            apex: apex.into(),
            angle_deg,
        }
    }

    fn visit(scan_id: i64, date: &str, curves: Vec<MeasuredCurve>) -> Visit {
        Visit {
            scan_id,
            date: date.into(),
            curves,
        }
    }

    #[test]
    fn curves_are_matched_by_region_and_side_and_progress_at_five_degrees() {
        let p = follow(vec![
            visit(
                9,
                "2027-07-01T09:00:00Z",
                vec![
                    c("thoracic", "right", "T8", 31.0),
                    c("lumbar", "left", "L2", 22.0),
                ],
            ),
            visit(
                3,
                "2027-01-01T09:00:00Z",
                vec![
                    c("thoracic", "right", "T8", 26.0),
                    c("lumbar", "left", "L2", 20.0),
                ],
            ),
            // A thoracic curve to the other side is another curve, not this one's change.
            visit(
                5,
                "2027-04-01T09:00:00Z",
                vec![c("thoracic", "left", "T9", 12.0)],
            ),
        ]);
        let summary: Vec<_> = p
            .curves
            .iter()
            .map(|c| {
                (
                    c.kind.as_str(),
                    c.side.as_str(),
                    c.points.iter().map(|p| p.scan_id).collect::<Vec<_>>(),
                    c.change_deg,
                    c.progressed,
                )
            })
            .collect();
        assert_eq!(
            summary,
            vec![
                ("thoracic", "left", vec![5], 0.0, false),
                ("thoracic", "right", vec![3, 9], 5.0, true),
                ("lumbar", "left", vec![3, 9], 2.0, false),
            ]
        );
    }

    #[test]
    fn a_decrease_is_not_a_progression_and_no_visit_gives_no_curve() {
        let p = follow(vec![
            visit(
                1,
                "2026-01-01T00:00:00Z",
                vec![c("lumbar", "left", "L3", 30.0)],
            ),
            visit(2, "2026-06-01T00:00:00Z", vec![]),
            visit(
                3,
                "2027-01-01T00:00:00Z",
                vec![c("lumbar", "left", "L2", 22.0)],
            ),
        ]);
        assert_eq!(p.curves.len(), 1);
        assert_eq!(p.curves[0].change_deg, -8.0);
        assert!(!p.curves[0].progressed);
        assert_eq!(p.curves[0].points[1].apex, "L2");
        assert!(follow(vec![]).curves.is_empty());
    }
}
