//! Rigid-body model of a fixed-base serial or branched robot, loaded from URDF.
//!
//! The model is split the way Pinocchio splits it: [`RobotModel`] is the immutable description
//! (bodies, joints, frames, inertias) and [`ModelData`] is a preallocated workspace. Once a
//! `ModelData` exists, every algorithm here (forward kinematics, frame Jacobians, `J̇q̇`, CRBA, RNEA,
//! forward dynamics) runs without allocating, so the real-time thread can call them every tick.
//!
//! Conventions (those of `METHOD.md`):
//! - one degree of freedom per body; fixed joints are merged into their parent body, and every URDF
//!   link and joint becomes a named frame attached to a body;
//! - Jacobians are world-aligned at the frame origin, linear rows first, then angular;
//! - `J̇q̇` is the classical acceleration of the frame origin at zero joint acceleration;
//! - wrenches are `[force; torque]`, world-aligned, the torque taken about the frame origin.
//!
//! Internally the dynamics use spatial vectors expressed in world coordinates at the world origin
//! (Featherstone's "world frame" formulation): a motion vector is `(ω, v_O)` with `v_O` the velocity of
//! the body point passing through the origin, a force vector is `(n_O, f)`.

mod algorithms;
mod data;
mod inertia;
mod linalg;
mod urdf;

pub use data::ModelData;
pub use inertia::{skew, Inertia};
pub use linalg::{cholesky_in_place, cholesky_solve_in_place, invert_spd_in_place};
pub use urdf::pose_to_iso;

use nalgebra::{Isometry3, Vector3};
use std::collections::HashMap;

/// Standard gravity used by default, m/s², along −z of the base frame.
pub const STANDARD_GRAVITY: f64 = 9.81;

/// Why a robot description could not be turned into a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read URDF {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("malformed URDF: {0}")]
    Malformed(String),
    #[error("joint '{joint}': type {kind} is not supported (revolute, continuous, prismatic and fixed are)")]
    UnsupportedJoint { joint: String, kind: String },
    #[error("joint '{0}' has a zero-length axis")]
    ZeroAxis(String),
    #[error("joint '{0}' is a mimic joint; mimic joints are not supported")]
    Mimic(String),
    #[error("unknown link '{0}'")]
    UnknownLink(String),
}

/// Index of a named frame in a [`RobotModel`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameId(usize);

/// Kind of a movable joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// A movable joint: one degree of freedom, moving the body of the same index.
#[derive(Debug, Clone)]
pub struct JointInfo {
    pub name: String,
    pub kind: JointKind,
    /// Position limits (rad or m); infinite for continuous joints.
    pub lower: f64,
    pub upper: f64,
    /// Effort limit, N·m or N.
    pub effort: f64,
    /// Velocity limit, rad/s or m/s.
    pub velocity: f64,
    /// Viscous damping from the URDF `<dynamics>` tag, N·m·s/rad.
    pub damping: f64,
    /// Coulomb friction from the URDF `<dynamics>` tag, N·m.
    pub friction: f64,
}

/// A named frame: a fixed placement on a body (or on the fixed base, `body == None`).
#[derive(Debug, Clone)]
pub struct Frame {
    pub name: String,
    pub body: Option<usize>,
    /// Placement of the frame in its body's frame.
    pub placement: Isometry3<f64>,
}

#[derive(Debug, Clone)]
struct Body {
    parent: Option<usize>,
    /// Placement of the joint frame in the parent body's frame at q = 0.
    tree: Isometry3<f64>,
    /// Joint axis in the joint (= body) frame, unit length.
    axis: Vector3<f64>,
    kind: JointKind,
    /// Inertia of everything rigidly attached to this body, in the body frame.
    inertia: Inertia,
}

/// A link's own inertia, remembered so that per-link mass scaling can rebuild the body inertias.
#[derive(Debug, Clone)]
struct LinkInertia {
    link: String,
    body: Option<usize>,
    /// In the body frame.
    inertia: Inertia,
    scale: f64,
}

/// The immutable description of a robot.
#[derive(Debug, Clone)]
pub struct RobotModel {
    name: String,
    bodies: Vec<Body>,
    joints: Vec<JointInfo>,
    frames: Vec<Frame>,
    frame_index: HashMap<String, usize>,
    link_frames: std::collections::HashSet<String>,
    link_inertias: Vec<LinkInertia>,
    /// For each body, the bodies from the root to it, in order (its support).
    support: Vec<Vec<usize>>,
    gravity: Vector3<f64>,
}

impl RobotModel {
    /// Scales the mass (and with it the first moment and inertia) of one URDF link. Used to build a
    /// plant that differs from the controller's model. Scales are absolute, not cumulative.
    pub fn set_link_mass_scale(&mut self, link: &str, scale: f64) -> Result<(), ModelError> {
        let mut found = self.frame_index.contains_key(link);
        for li in self.link_inertias.iter_mut().filter(|li| li.link == link) {
            li.scale = scale;
            found = true;
        }
        if !found {
            return Err(ModelError::UnknownLink(link.to_string()));
        }
        self.rebuild_body_inertias();
        Ok(())
    }

    /// Names of the links that carry mass, in model order.
    pub fn massive_links(&self) -> impl Iterator<Item = &str> {
        self.link_inertias.iter().map(|l| l.link.as_str())
    }

    /// Mass of one link as the model currently holds it (after scaling), kg.
    pub fn link_mass(&self, link: &str) -> Option<f64> {
        self.link_inertias
            .iter()
            .find(|l| l.link == link)
            .map(|l| l.inertia.mass * l.scale)
    }

    /// Inertia of one URDF link (after scaling) in the frame of the body it is attached to, with that
    /// body (`None`: the fixed base).
    pub fn link_inertia(&self, link: &str) -> Option<(Option<usize>, Inertia)> {
        self.link_inertias
            .iter()
            .find(|l| l.link == link)
            .map(|l| (l.body, l.inertia.scaled(l.scale)))
    }

    /// Total inertia of the named links, expressed in frame `f` (all must sit on `f`'s body).
    pub fn links_inertia_in_frame(
        &self,
        links: &[String],
        f: FrameId,
    ) -> Result<Inertia, ModelError> {
        let fr = &self.frames[f.0];
        let to_frame = fr.placement.inverse();
        let mut total = Inertia::zero();
        for l in links {
            match self.link_inertia(l) {
                Some((body, i)) if body == fr.body => total = total.add(&i.transformed(&to_frame)),
                Some(_) => {
                    return Err(ModelError::Malformed(format!(
                        "link '{l}' does not move with frame '{}'",
                        fr.name
                    )))
                }
                None if self.frame_index.contains_key(l) => {}
                None => return Err(ModelError::UnknownLink(l.clone())),
            }
        }
        Ok(total)
    }

    /// Placement of frame `b` in frame `a`, when both sit on the same body.
    pub fn relative_placement(&self, a: FrameId, b: FrameId) -> Option<Isometry3<f64>> {
        let (fa, fb) = (&self.frames[a.0], &self.frames[b.0]);
        (fa.body == fb.body).then(|| fa.placement.inverse() * fb.placement)
    }

    /// Total mass of the moving bodies, kg.
    pub fn moving_mass(&self) -> f64 {
        self.bodies.iter().map(|b| b.inertia.mass).sum()
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of degrees of freedom.
    pub fn nv(&self) -> usize {
        self.bodies.len()
    }

    pub fn joints(&self) -> &[JointInfo] {
        &self.joints
    }

    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    pub fn frame_id(&self, name: &str) -> Option<FrameId> {
        self.frame_index.get(name).map(|&i| FrameId(i))
    }

    pub fn frame(&self, id: FrameId) -> &Frame {
        &self.frames[id.0]
    }

    /// The gravity vector in the base frame, m/s².
    pub fn gravity(&self) -> Vector3<f64> {
        self.gravity
    }

    pub fn set_gravity(&mut self, g: Vector3<f64>) {
        self.gravity = g;
    }

    /// Parent body of each body (`None` for bodies on the fixed base).
    pub fn parent(&self, body: usize) -> Option<usize> {
        self.bodies[body].parent
    }

    /// Inertia of a body in its own frame.
    pub fn body_inertia(&self, body: usize) -> &Inertia {
        &self.bodies[body].inertia
    }
}
