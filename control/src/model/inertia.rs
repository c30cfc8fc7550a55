//! Inertial parameters and the spatial-inertia helpers the algorithms share.

use nalgebra::{Isometry3, Matrix3, Vector3};

/// Inertial parameters about a frame's origin: mass, first moment `h = m c`, and the rotational
/// inertia about that origin (not about the centre of mass), all in that frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inertia {
    pub mass: f64,
    pub first_moment: Vector3<f64>,
    pub rot_origin: Matrix3<f64>,
}

impl Inertia {
    pub fn zero() -> Self {
        Self {
            mass: 0.0,
            first_moment: Vector3::zeros(),
            rot_origin: Matrix3::zeros(),
        }
    }

    /// From mass, centre of mass and the inertia tensor about the centre of mass, all in one frame.
    pub fn from_com(mass: f64, com: Vector3<f64>, inertia_com: Matrix3<f64>) -> Self {
        let cx = skew(&com);
        Self {
            mass,
            first_moment: mass * com,
            rot_origin: inertia_com - mass * cx * cx,
        }
    }

    /// The same body expressed in a parent frame, where `x` is this frame's placement in the parent.
    pub fn transformed(&self, x: &Isometry3<f64>) -> Self {
        let r = x.rotation.to_rotation_matrix().into_inner();
        let p = x.translation.vector;
        let m = self.mass;
        // Move to the centre of mass, rotate, then shift to the new origin.
        let com_local = if m > 0.0 {
            self.first_moment / m
        } else {
            Vector3::zeros()
        };
        let cx = skew(&com_local);
        let i_com = self.rot_origin + m * cx * cx;
        let com_new = r * com_local + p;
        Inertia::from_com(m, com_new, r * i_com * r.transpose())
    }

    pub fn add(&self, other: &Inertia) -> Self {
        Self {
            mass: self.mass + other.mass,
            first_moment: self.first_moment + other.first_moment,
            rot_origin: self.rot_origin + other.rot_origin,
        }
    }

    pub fn scaled(&self, s: f64) -> Self {
        Self {
            mass: s * self.mass,
            first_moment: s * self.first_moment,
            rot_origin: s * self.rot_origin,
        }
    }

    /// Centre of mass in this frame (zero for a massless body).
    pub fn com(&self) -> Vector3<f64> {
        if self.mass > 0.0 {
            self.first_moment / self.mass
        } else {
            Vector3::zeros()
        }
    }
}

/// Applies a spatial inertia `(m, h, I_O)` (world coordinates at the origin) to a motion `(ω, v)`:
/// returns the momentum `(I_O ω + h × v, m v − h × ω)`.
#[inline]
pub(super) fn inertia_apply(
    m: f64,
    h: &Vector3<f64>,
    irot: &Matrix3<f64>,
    w: &Vector3<f64>,
    v: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    (irot * w + h.cross(v), m * v - h.cross(w))
}

/// The cross-product matrix `[v]×`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}
