//! The plant's helpers: the secant friction, Jacobian products for the implicit step, and the
//! perturbed model's set-up (mass scales, frames, the distal tool).

use super::super::ft300::DistalTool;
use super::super::SimError;
use crate::model::{skew, FrameId, RobotModel};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Vector6};

/// `F_c tanh(q̇/ε)/q̇`, the Coulomb friction's secant slope (its limit `F_c/ε` at rest).
pub(super) fn coulomb_secant(f_c: f64, eps: f64, qd: f64) -> f64 {
    let x = qd / eps;
    if x.abs() < 1e-6 {
        f_c / eps
    } else {
        f_c * x.tanh() / qd
    }
}

/// `J v` for a 6×n Jacobian, without allocating.
pub(super) fn mul_jac(jac: &DMatrix<f64>, v: &DVector<f64>) -> Vector6<f64> {
    let mut out = Vector6::zeros();
    for r in 0..6 {
        let mut s = 0.0;
        for c in 0..jac.ncols() {
            s += jac[(r, c)] * v[c];
        }
        out[r] = s;
    }
    out
}

/// `A += Jᵀ X J` without allocating (`tmp` is 6×n).
pub(super) fn add_jt_x_j(
    a: &mut DMatrix<f64>,
    jac: &DMatrix<f64>,
    x: &Matrix6<f64>,
    tmp: &mut DMatrix<f64>,
) {
    let n = jac.ncols();
    for r in 0..6 {
        for c in 0..n {
            let mut s = 0.0;
            for k in 0..6 {
                s += x[(r, k)] * jac[(k, c)];
            }
            tmp[(r, c)] = s;
        }
    }
    for i in 0..n {
        for j in 0..n {
            let mut s = 0.0;
            for r in 0..6 {
                s += jac[(r, i)] * tmp[(r, j)];
            }
            a[(i, j)] += s;
        }
    }
}

pub(super) fn set_scale(
    model: &mut RobotModel,
    field: &str,
    link: &str,
    s: f64,
) -> Result<(), SimError> {
    if model.link_mass(link).is_none() {
        return Err(SimError::UnknownLink {
            field: field.into(),
            link: link.into(),
        });
    }
    model
        .set_link_mass_scale(link, s)
        .map_err(|_| SimError::UnknownLink {
            field: field.into(),
            link: link.into(),
        })
}

pub(super) fn frame(model: &RobotModel, field: &str, name: &str) -> Result<FrameId, SimError> {
    model.frame_id(name).ok_or_else(|| SimError::UnknownFrame {
        field: field.into(),
        frame: name.into(),
    })
}

/// The inertia of the links beyond the sensing plane, with the plant's masses, in the sensor frame:
/// the body's inertia with and without those links differ by exactly theirs (inertias about a common
/// origin add).
pub(super) fn distal_tool(
    model: &RobotModel,
    sensor: FrameId,
    links: &[String],
) -> Result<DistalTool, SimError> {
    let body = model
        .frame(sensor)
        .body
        .ok_or_else(|| SimError::UnknownFrame {
            field: "ft300.sensor_frame".into(),
            frame: model.frame(sensor).name.clone(),
        })?;
    let mut stripped = model.clone();
    for link in links {
        let id = frame(model, "ft300.distal_links", link)?;
        if model.frame(id).body != Some(body) {
            return Err(SimError::InvalidConfig {
                field: "ft300.distal_links".into(),
                reason: format!(
                    "link '{link}' is not rigidly attached to the sensor's body; the FT300 model \
                     needs a rigid distal tool"
                ),
            });
        }
        if stripped.link_mass(link).is_some() {
            stripped
                .set_link_mass_scale(link, 0.0)
                .map_err(|_| SimError::UnknownLink {
                    field: "ft300.distal_links".into(),
                    link: link.clone(),
                })?;
        }
    }
    let tool = model
        .body_inertia(body)
        .add(&stripped.body_inertia(body).scaled(-1.0));
    let placement = model.frame(sensor).placement;
    let r = placement.rotation.to_rotation_matrix().into_inner();
    let p = placement.translation.vector;
    let com_body = tool.com();
    let cx = skew(&com_body);
    let i_com_body: Matrix3<f64> = tool.rot_origin + tool.mass * cx * cx;
    Ok(DistalTool {
        mass_kg: tool.mass,
        com_m: r.transpose() * (com_body - p),
        inertia_com_kg_m2: r.transpose() * i_com_body * r,
    })
}
