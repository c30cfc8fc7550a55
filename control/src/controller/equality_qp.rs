//! The inner QP with its inequalities left out, solved in closed form: the first step of an
//! active-set method. With `P` positive definite and the contact rows `E u = d` of full rank,
//! ```text
//! P u + q + Eᵀ λ = 0,   E u = d   ⇒   λ = −(E P⁻¹ Eᵀ)⁻¹ (d + E P⁻¹ q),   u = −P⁻¹ (q + Eᵀ λ)
//! ```
//! If that `u` satisfies every bound and the friction pyramid, it *is* the solution of the whole
//! QP: with zero multipliers on the inequalities it meets all of its KKT conditions, and a strictly
//! convex QP has one minimiser. Otherwise some inequality binds and Clarabel solves the problem.
//! Two Cholesky factorisations (m × m and n_c × n_c) and a few solves, about a microsecond;
//! preallocated, real-time: no allocation, no panic.

use crate::model::{cholesky_in_place, cholesky_solve_in_place};
use nalgebra::{DMatrix, DVector};

/// Buffers for `m` decision variables and `n_c` equality rows.
#[derive(Debug, Clone)]
pub struct EqualityQp {
    /// The factor of `P`, then of `S = E P⁻¹ Eᵀ`.
    p_factor: DMatrix<f64>,
    s_factor: DMatrix<f64>,
    /// `P⁻¹ q`, and `P⁻¹ Eᵀ` column by column.
    p_inv_q: DVector<f64>,
    p_inv_et: DMatrix<f64>,
    col: DVector<f64>,
    rhs: DVector<f64>,
}

impl EqualityQp {
    pub fn new(m: usize, nc: usize) -> Self {
        Self {
            p_factor: DMatrix::zeros(m, m),
            s_factor: DMatrix::zeros(nc, nc),
            p_inv_q: DVector::zeros(m),
            p_inv_et: DMatrix::zeros(m, nc),
            col: DVector::zeros(m),
            rhs: DVector::zeros(nc),
        }
    }

    /// The minimiser of `½ uᵀ P u + qᵀ u` subject to `E u = d` into `u` and its multipliers into
    /// `lambda` (Clarabel's sign: `P u + q + Eᵀ λ = 0`); `false` if `P` or `E P⁻¹ Eᵀ` is not
    /// positive definite (non-finite data, or contact rows that lost rank).
    pub fn solve(
        &mut self,
        p: &DMatrix<f64>,
        q: &[f64],
        e: &DMatrix<f64>,
        d: &[f64],
        u: &mut [f64],
        lambda: &mut [f64],
    ) -> bool {
        let (m, nc) = (p.nrows(), e.nrows());
        self.p_factor.copy_from(p);
        if !cholesky_in_place(&mut self.p_factor) {
            return false;
        }
        self.p_inv_q.copy_from_slice(q);
        cholesky_solve_in_place(&self.p_factor, &mut self.p_inv_q);
        for c in 0..nc {
            for j in 0..m {
                self.col[j] = e[(c, j)];
            }
            cholesky_solve_in_place(&self.p_factor, &mut self.col);
            self.p_inv_et.set_column(c, &self.col);
        }
        // S = E P⁻¹ Eᵀ and the right-hand side −(d + E P⁻¹ q).
        for a in 0..nc {
            for b in 0..nc {
                let mut s = 0.0;
                for j in 0..m {
                    s += e[(a, j)] * self.p_inv_et[(j, b)];
                }
                self.s_factor[(a, b)] = s;
            }
            let mut s = d[a];
            for j in 0..m {
                s += e[(a, j)] * self.p_inv_q[j];
            }
            self.rhs[a] = -s;
        }
        if !cholesky_in_place(&mut self.s_factor) {
            return false;
        }
        cholesky_solve_in_place(&self.s_factor, &mut self.rhs);
        lambda[..nc].copy_from_slice(self.rhs.as_slice());
        for j in 0..m {
            let mut s = self.p_inv_q[j];
            for c in 0..nc {
                s += self.p_inv_et[(j, c)] * lambda[c];
            }
            u[j] = -s;
        }
        u.iter().chain(lambda.iter()).all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_closed_form_meets_the_kkt_conditions() {
        // P = [[4, 1, 0], [1, 3, 0.5], [0, 0.5, 2]], q = [1, −2, 0.5], one row u₀ + u₁ + u₂ = 1.
        let p = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0]);
        let q = [1.0, -2.0, 0.5];
        let e = DMatrix::from_row_slice(1, 3, &[1.0, 1.0, 1.0]);
        let mut eq = EqualityQp::new(3, 1);
        let (mut u, mut lambda) = ([0.0; 3], [0.0; 1]);
        assert!(eq.solve(&p, &q, &e, &[1.0], &mut u, &mut lambda));
        assert!((u.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{u:?}");
        for i in 0..3 {
            let pu: f64 = (0..3).map(|j| p[(i, j)] * u[j]).sum();
            assert!((pu + q[i] + lambda[0]).abs() < 1e-12, "row {i}");
        }
    }

    #[test]
    fn an_indefinite_problem_is_refused() {
        let p = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        let e = DMatrix::from_row_slice(1, 2, &[1.0, 0.0]);
        let mut eq = EqualityQp::new(2, 1);
        let (mut u, mut l) = ([0.0; 2], [0.0; 1]);
        assert!(!eq.solve(&p, &[0.0, 0.0], &e, &[0.0], &mut u, &mut l));
    }
}
