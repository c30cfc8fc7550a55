//! What the console's 3D view draws besides the arm, from the server's configuration: the robot
//! description the control thread loads (`[server] urdf`), the back of the configured phantom
//! (`[server] phantom`) as a coarse height-field mesh, and a scan's planned sweep on that back.
//!
//! The phantom's spinous-process line is what a scan measures, so it is not published: the back is
//! given as skin points on a regular `(r, s)` grid of the phantom's frame (the skin's shape, as the
//! operator sees a real back), L5 and T1 on the skin, and the straight axis between them. A scan's
//! plan marks the heights it sweeps on the skin over that straight axis (as the scan command plans
//! its reconstruction grid), not over the line the guidance will follow.
use crate::config::ServerConfig;
use crate::error::ApiError;
use control::phantom::{Phantom, PhantomFrame};
use nalgebra::Vector3;
use serde::Serialize;
use utoipa::ToSchema;

/// Rows of the back's mesh, along the spine.
pub const MESH_ROWS: usize = 40;
/// Columns of the back's mesh, across the back.
pub const MESH_COLS: usize = 25;
/// How far the mesh reaches either side of the spine's axis, m.
pub const MESH_HALF_WIDTH_M: f64 = 0.16;
/// How far the mesh reaches below L5 and above T1, m.
pub const MESH_MARGIN_M: f64 = 0.05;
/// Points of a plan along the sweep (both ends included).
pub const PLAN_POINTS: usize = 11;
/// Half-width of the planned band either side of the straight L5–T1 axis, m: the scan's planned
/// reconstruction grid's reach across the back.
pub const PLAN_BAND_HALF_WIDTH_M: f64 = control::experiments::scan::PLAN_LATERAL_M;

/// A point in the robot base frame, m.
pub type Point = [f64; 3];

fn arr(v: &Vector3<f64>) -> Point {
    [v.x, v.y, v.z]
}

/// The phantom's local frame in the base frame.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct FrameView {
    /// The L5 spinous-process tip.
    #[schema(value_type = Vec<f64>)]
    pub origin: Point,
    /// The patient's right.
    #[schema(value_type = Vec<f64>)]
    pub right: Point,
    /// From L5 toward T1.
    #[schema(value_type = Vec<f64>)]
    pub up: Point,
    /// The back's outward normal at the spine (toward the robot).
    #[schema(value_type = Vec<f64>)]
    pub out: Point,
}

/// The back's skin as a height field: `points[i * cols + j]` is the skin at height `s_m[i]` along
/// the spine and `r_m[j]` across it from the straight L5–T1 axis (toward the patient's right), in
/// the phantom's frame.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SkinMesh {
    pub rows: usize,
    pub cols: usize,
    /// Heights of the rows along the spine from L5, m.
    pub s_m: Vec<f64>,
    /// Lateral offsets of the columns from the straight L5–T1 axis, m.
    pub r_m: Vec<f64>,
    /// Skin points, base frame, m, row-major (`rows × cols`).
    #[schema(value_type = Vec<Vec<f64>>)]
    pub points: Vec<Point>,
}

/// The configured phantom as the console shows it.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PhantomView {
    pub name: String,
    pub bmi: f64,
    pub spine_length_m: f64,
}

/// What the probe faces: `GET /api/v1/robot/scene`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SceneView {
    pub phantom: PhantomView,
    pub frame: FrameView,
    pub skin: SkinMesh,
    /// The skin over the L5 spinous-process tip, base frame, m.
    #[schema(value_type = Vec<f64>)]
    pub l5: Point,
    /// The skin over the T1 spinous-process tip, base frame, m.
    #[schema(value_type = Vec<f64>)]
    pub t1: Point,
    /// The straight L5–T1 axis on the skin, `[l5, t1]` (the spine's real line is not published).
    #[schema(value_type = Vec<Vec<f64>>)]
    pub axis: [Point; 2],
}

/// One point of a plan: the skin over the straight axis at a height, and the band's edges there.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlanPoint {
    /// Height along the spine from L5, m.
    pub s_m: f64,
    #[schema(value_type = Vec<f64>)]
    pub centre: Point,
    /// The band's edge toward the patient's left, on the skin.
    #[schema(value_type = Vec<f64>)]
    pub left: Point,
    /// The band's edge toward the patient's right, on the skin.
    #[schema(value_type = Vec<f64>)]
    pub right: Point,
    /// The skin's outward unit normal at `centre`.
    #[schema(value_type = Vec<f64>)]
    pub normal: Point,
}

/// A scan's planned sweep: `GET /api/v1/scans/{id}/plan`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ScanPlan {
    pub scan_id: i64,
    pub phantom: String,
    /// Start height above L5, mm.
    pub start_mm: f64,
    /// Sweep length, mm (the stored one, or to T1).
    pub length_mm: f64,
    /// End height above L5, mm.
    pub end_mm: f64,
    /// The skin over the straight axis at the start and the end heights, base frame, m.
    #[schema(value_type = Vec<f64>)]
    pub start: Point,
    #[schema(value_type = Vec<f64>)]
    pub end: Point,
    /// Half-width of the band the probe is planned to stay in, either side of the axis, m.
    pub band_half_width_m: f64,
    /// [`PLAN_POINTS`] points from the start to the end, evenly spaced in height.
    pub points: Vec<PlanPoint>,
}

/// The robot description and the phantom, loaded once at start.
#[derive(Debug, Clone)]
pub struct Scene {
    urdf: String,
    phantom: Phantom,
    view: SceneView,
}

impl Scene {
    /// Reads the configured URDF and phantom (the files the control thread loads).
    pub fn load(cfg: &ServerConfig) -> Result<Self, String> {
        let urdf = std::fs::read_to_string(&cfg.urdf)
            .map_err(|e| format!("{}: {e}", cfg.urdf.display()))?;
        let phantom = Phantom::from_file(&cfg.phantom)
            .map_err(|e| format!("{}: {e}", cfg.phantom.display()))?;
        Ok(Self::new(urdf, phantom))
    }

    pub fn new(urdf: String, phantom: Phantom) -> Self {
        let view = scene_view(&phantom);
        Self {
            urdf,
            phantom,
            view,
        }
    }

    /// The URDF text.
    pub fn urdf(&self) -> &str {
        &self.urdf
    }

    pub fn phantom(&self) -> &Phantom {
        &self.phantom
    }

    pub fn view(&self) -> &SceneView {
        &self.view
    }

    /// The planned sweep of a scan stored with `start_mm` and `length_mm` (`None`: to T1); 409 when
    /// the range does not fit the configured phantom's spine (the control thread would refuse it).
    pub fn plan(
        &self,
        scan_id: i64,
        start_mm: f64,
        length_mm: Option<f64>,
    ) -> Result<ScanPlan, ApiError> {
        let ph = &self.phantom;
        let spine_mm = ph.spine_length_m() * 1000.0;
        let length_mm = length_mm.unwrap_or(spine_mm - start_mm);
        let end_mm = start_mm + length_mm;
        if !(start_mm >= 0.0 && start_mm < spine_mm && length_mm > 0.0 && end_mm <= spine_mm + 1e-6)
        {
            return Err(ApiError::Conflict(format!(
                "the scan's range ({start_mm} mm over {length_mm} mm from L5) does not fit the \
                 configured phantom's {spine_mm} mm spine"
            )));
        }
        let points: Vec<PlanPoint> = (0..PLAN_POINTS)
            .map(|k| {
                let s = (start_mm + length_mm * k as f64 / (PLAN_POINTS - 1) as f64) / 1000.0;
                plan_point(ph, s)
            })
            .collect();
        Ok(ScanPlan {
            scan_id,
            phantom: ph.name().to_string(),
            start_mm,
            length_mm,
            end_mm,
            start: points[0].centre,
            end: points[PLAN_POINTS - 1].centre,
            band_half_width_m: PLAN_BAND_HALF_WIDTH_M,
            points,
        })
    }
}

/// Lateral position of the straight axis from the L5 tip to the T1 tip at height `s`, m.
pub fn axis_lateral_m(ph: &Phantom, s: f64) -> f64 {
    let l = ph.spine_length_m();
    ph.lateral_offset_m(l) * s / l
}

fn plan_point(ph: &Phantom, s: f64) -> PlanPoint {
    let r = axis_lateral_m(ph, s);
    let surface = ph.surface();
    let (centre, normal) = surface.skin_point(r, s);
    let (left, _) = surface.skin_point(r - PLAN_BAND_HALF_WIDTH_M, s);
    let (right, _) = surface.skin_point(r + PLAN_BAND_HALF_WIDTH_M, s);
    PlanPoint {
        s_m: s,
        centre: arr(&centre),
        left: arr(&left),
        right: arr(&right),
        normal: arr(&normal),
    }
}

fn frame_view(f: &PhantomFrame) -> FrameView {
    FrameView {
        origin: arr(&f.origin),
        right: arr(&f.right),
        up: arr(&f.up),
        out: arr(&f.out),
    }
}

fn scene_view(ph: &Phantom) -> SceneView {
    let l = ph.spine_length_m();
    let surface = ph.surface();
    let s_m: Vec<f64> = (0..MESH_ROWS)
        .map(|i| -MESH_MARGIN_M + (l + 2.0 * MESH_MARGIN_M) * i as f64 / (MESH_ROWS - 1) as f64)
        .collect();
    let r_m: Vec<f64> = (0..MESH_COLS)
        .map(|j| -MESH_HALF_WIDTH_M + 2.0 * MESH_HALF_WIDTH_M * j as f64 / (MESH_COLS - 1) as f64)
        .collect();
    let mut points = Vec::with_capacity(MESH_ROWS * MESH_COLS);
    for &s in &s_m {
        for &r in &r_m {
            // Across the straight axis, so that the mesh is centred on the back.
            points.push(arr(&surface.skin_point(axis_lateral_m(ph, s) + r, s).0));
        }
    }
    let l5 = arr(&surface.skin_point(0.0, 0.0).0);
    let t1 = arr(&surface.skin_point(axis_lateral_m(ph, l), l).0);
    SceneView {
        phantom: PhantomView {
            name: ph.name().to_string(),
            bmi: ph.bmi(),
            spine_length_m: l,
        },
        frame: frame_view(ph.frame()),
        skin: SkinMesh {
            rows: MESH_ROWS,
            cols: MESH_COLS,
            s_m,
            r_m,
            points,
        },
        l5,
        t1,
        axis: [l5, t1],
    }
}
