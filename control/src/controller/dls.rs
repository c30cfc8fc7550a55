//! Damped least squares through the probe Jacobian: `q̇ = Jᵀ (J Jᵀ + λ² I)⁻¹ V`, for the joint
//! reference of the posture task and the safe state's resolved rate. Buffers are preallocated;
//! real-time: no allocation, no panic.

use crate::model::{cholesky_in_place, cholesky_solve_in_place};
use nalgebra::{DMatrix, DVector};

/// The factor of `J Jᵀ + λ² I` and a right-hand side buffer.
#[derive(Debug, Clone)]
pub struct DampedLeastSquares {
    jjt: DMatrix<f64>,
    y: DVector<f64>,
}

impl Default for DampedLeastSquares {
    fn default() -> Self {
        Self::new()
    }
}

impl DampedLeastSquares {
    pub fn new() -> Self {
        Self {
            jjt: DMatrix::zeros(6, 6),
            y: DVector::zeros(6),
        }
    }

    /// Factors `J Jᵀ + λ² I` of the 6 × n Jacobian `jac`; `false` if it is not positive definite
    /// (a non-finite Jacobian).
    pub fn factor(&mut self, jac: &DMatrix<f64>, lambda2: f64) -> bool {
        let n = jac.ncols();
        for a in 0..6 {
            for b in 0..6 {
                let mut s = if a == b { lambda2 } else { 0.0 };
                for j in 0..n {
                    s += jac[(a, j)] * jac[(b, j)];
                }
                self.jjt[(a, b)] = s;
            }
        }
        cholesky_in_place(&mut self.jjt)
    }

    /// `y = (J Jᵀ + λ² I)⁻¹ x` with the last factor.
    pub fn solve(&mut self, x: &[f64; 6]) -> [f64; 6] {
        for k in 0..6 {
            self.y[k] = x[k];
        }
        cholesky_solve_in_place(&self.jjt, &mut self.y);
        let mut y = [0.0; 6];
        for k in 0..6 {
            y[k] = self.y[k];
        }
        y
    }

    /// `out = Jᵀ (J Jᵀ + λ² I)⁻¹ x` with the last factor (one entry per joint of `out`).
    pub fn joint_velocity(&mut self, jac: &DMatrix<f64>, x: &[f64; 6], out: &mut [f64]) {
        let y = self.solve(x);
        for (j, o) in out.iter_mut().enumerate() {
            let mut s = 0.0;
            for k in 0..6 {
                s += jac[(k, j)] * y[k];
            }
            *o = s;
        }
    }
}
