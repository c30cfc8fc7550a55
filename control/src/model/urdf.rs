//! Building a [`RobotModel`] from URDF: links merged into the bodies their fixed joints attach them
//! to, one body per movable joint (numbered depth-first as Pinocchio numbers them), every link and
//! joint a named frame, and per-link inertias kept for mass scaling.

use super::{
    Body, Frame, Inertia, JointInfo, JointKind, LinkInertia, ModelError, RobotModel,
    STANDARD_GRAVITY,
};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::Path;

impl RobotModel {
    /// Loads a URDF file.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_urdf_str(&text)
    }

    /// Parses a URDF document.
    pub fn from_urdf_str(text: &str) -> Result<Self, ModelError> {
        let robot =
            urdf_rs::read_from_string(text).map_err(|e| ModelError::Malformed(e.to_string()))?;
        Self::from_urdf(&robot)
    }

    /// Builds the model from a parsed URDF.
    pub fn from_urdf(robot: &urdf_rs::Robot) -> Result<Self, ModelError> {
        let mut child_of: HashMap<&str, &urdf_rs::Joint> = HashMap::new();
        let mut children: HashMap<&str, Vec<&urdf_rs::Joint>> = HashMap::new();
        let links: HashMap<&str, &urdf_rs::Link> =
            robot.links.iter().map(|l| (l.name.as_str(), l)).collect();
        if links.is_empty() {
            return Err(ModelError::Malformed("the robot has no links".into()));
        }
        for j in &robot.joints {
            for l in [&j.parent.link, &j.child.link] {
                if !links.contains_key(l.as_str()) {
                    return Err(ModelError::Malformed(format!(
                        "joint '{}' names unknown link '{}'",
                        j.name, l
                    )));
                }
            }
            if child_of.insert(j.child.link.as_str(), j).is_some() {
                return Err(ModelError::Malformed(format!(
                    "link '{}' has two parent joints",
                    j.child.link
                )));
            }
            children.entry(j.parent.link.as_str()).or_default().push(j);
        }
        let roots: Vec<&str> = robot
            .links
            .iter()
            .map(|l| l.name.as_str())
            .filter(|n| !child_of.contains_key(n))
            .collect();
        let root = match roots.as_slice() {
            [r] => *r,
            [] => {
                return Err(ModelError::Malformed(
                    "the kinematic graph has a cycle (no root link)".into(),
                ))
            }
            many => {
                return Err(ModelError::Malformed(format!(
                    "more than one root link: {}",
                    many.join(", ")
                )))
            }
        };

        let mut model = RobotModel {
            name: robot.name.clone(),
            bodies: Vec::new(),
            joints: Vec::new(),
            frames: Vec::new(),
            frame_index: HashMap::new(),
            link_frames: Default::default(),
            link_inertias: Vec::new(),
            support: Vec::new(),
            gravity: Vector3::new(0.0, 0.0, -STANDARD_GRAVITY),
        };

        // Depth-first from the root: parents get lower body indices than their children.
        // Each stack entry: (link, body it is attached to, its placement in that body).
        type Pending<'a> = Option<(&'a urdf_rs::Joint, JointKind)>;
        let mut stack: Vec<(&str, Option<usize>, Isometry3<f64>, Pending)> =
            vec![(root, None, Isometry3::identity(), None)];
        let mut visited = 0usize;
        while let Some((link_name, parent, origin, pending)) = stack.pop() {
            visited += 1;
            let (body, placement) = match pending {
                Some((j, kind)) => (
                    Some(model.add_body(j, kind, parent, origin)?),
                    Isometry3::identity(),
                ),
                None => (parent, origin),
            };
            let link = links[link_name];
            model.add_frame(link_name, body, placement, true)?;
            let inertial = &link.inertial;
            if inertial.mass.value > 0.0 {
                let local = Inertia::from_com(
                    inertial.mass.value,
                    Vector3::zeros(),
                    inertia_matrix(&inertial.inertia),
                )
                .transformed(&pose_to_iso(&inertial.origin));
                model.link_inertias.push(LinkInertia {
                    link: link_name.to_string(),
                    body,
                    inertia: local.transformed(&placement),
                    scale: 1.0,
                });
            }
            // Push children in reverse so that the first listed joint is numbered first.
            let kids = children.get(link_name).cloned().unwrap_or_default();
            for j in kids.iter().rev() {
                if j.mimic.is_some() {
                    return Err(ModelError::Mimic(j.name.clone()));
                }
                let origin = placement * pose_to_iso(&j.origin);
                let kind = match j.joint_type {
                    urdf_rs::JointType::Fixed => None,
                    urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                        Some(JointKind::Revolute)
                    }
                    urdf_rs::JointType::Prismatic => Some(JointKind::Prismatic),
                    ref other => {
                        return Err(ModelError::UnsupportedJoint {
                            joint: j.name.clone(),
                            kind: format!("{other:?}").to_lowercase(),
                        })
                    }
                };
                match kind {
                    None => {
                        model.add_frame(&j.name, body, origin, false)?;
                        stack.push((j.child.link.as_str(), body, origin, None));
                    }
                    Some(kind) => {
                        // The body is numbered when it is taken off the stack, so that siblings
                        // keep their URDF order (depth-first, as Pinocchio numbers them).
                        stack.push((j.child.link.as_str(), body, origin, Some((*j, kind))));
                    }
                }
            }
        }
        if visited != links.len() {
            return Err(ModelError::Malformed(format!(
                "{} link(s) are not connected to the root '{root}'",
                links.len() - visited
            )));
        }
        model.support = (0..model.bodies.len())
            .map(|i| {
                let mut chain = vec![i];
                let mut k = i;
                while let Some(p) = model.bodies[k].parent {
                    chain.push(p);
                    k = p;
                }
                chain.reverse();
                chain
            })
            .collect();
        model.rebuild_body_inertias();
        Ok(model)
    }

    /// Appends the body moved by joint `j` (a revolute or prismatic joint placed at `origin` in its
    /// parent body) and the joint's frame; returns the body's index.
    fn add_body(
        &mut self,
        j: &urdf_rs::Joint,
        kind: JointKind,
        parent: Option<usize>,
        origin: Isometry3<f64>,
    ) -> Result<usize, ModelError> {
        let axis = Vector3::from(j.axis.xyz.0);
        let norm = axis.norm();
        if norm.is_nan() || norm <= 1e-12 {
            return Err(ModelError::ZeroAxis(j.name.clone()));
        }
        let continuous = j.joint_type == urdf_rs::JointType::Continuous;
        let lim = &j.limit;
        let (lower, upper) =
            if continuous || lim.lower.is_nan() || lim.upper.is_nan() || lim.lower >= lim.upper {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (lim.lower, lim.upper)
            };
        let effort = if lim.effort > 0.0 {
            lim.effort
        } else {
            f64::INFINITY
        };
        let velocity = if lim.velocity > 0.0 {
            lim.velocity
        } else {
            f64::INFINITY
        };
        let (damping, friction) = j
            .dynamics
            .as_ref()
            .map_or((0.0, 0.0), |d| (d.damping, d.friction));
        let index = self.bodies.len();
        self.bodies.push(Body {
            parent,
            tree: origin,
            axis: axis / norm,
            kind,
            inertia: Inertia::zero(),
        });
        self.joints.push(JointInfo {
            name: j.name.clone(),
            kind,
            lower,
            upper,
            effort,
            velocity,
            damping,
            friction,
        });
        self.add_frame(&j.name, Some(index), Isometry3::identity(), false)?;
        Ok(index)
    }

    /// Registers a frame. Link names must be unique; a joint frame never shadows a link of the same
    /// name (some URDFs reuse names across the two), it is then only reachable through `frames()`.
    fn add_frame(
        &mut self,
        name: &str,
        body: Option<usize>,
        placement: Isometry3<f64>,
        is_link: bool,
    ) -> Result<(), ModelError> {
        let index = self.frames.len();
        self.frames.push(Frame {
            name: name.to_string(),
            body,
            placement,
        });
        match self.frame_index.get(name) {
            None => {
                self.frame_index.insert(name.to_string(), index);
            }
            Some(_) if is_link && self.link_frames.insert(name.to_string()) => {
                self.frame_index.insert(name.to_string(), index);
            }
            Some(_) if is_link => {
                return Err(ModelError::Malformed(format!(
                    "link name '{name}' is used twice"
                )))
            }
            Some(_) => {}
        }
        if is_link {
            self.link_frames.insert(name.to_string());
        }
        Ok(())
    }

    pub(super) fn rebuild_body_inertias(&mut self) {
        for b in &mut self.bodies {
            b.inertia = Inertia::zero();
        }
        for li in &self.link_inertias {
            if let Some(b) = li.body {
                self.bodies[b].inertia = self.bodies[b].inertia.add(&li.inertia.scaled(li.scale));
            }
        }
    }
}

fn inertia_matrix(i: &urdf_rs::Inertia) -> Matrix3<f64> {
    Matrix3::new(
        i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
    )
}

/// URDF pose (xyz, fixed-axis roll-pitch-yaw: `R = Rz(y) Ry(p) Rx(r)`) to an isometry.
pub fn pose_to_iso(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [r, pi, ya] = p.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_euler_angles(r, pi, ya)),
    )
}
