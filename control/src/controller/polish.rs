//! The polish of Clarabel's solution: the inner QP re-solved exactly on the active set Clarabel
//! found, kept only when it is verifiably the QP's optimum.
//!
//! Clarabel stops at a relative duality gap of 1e-7 (`qp.rs`). The objective `½ uᵀPu + qᵀu` is of
//! order 10⁵–10⁶ in contact while `P`'s smallest eigenvalue is about 0.2 (`P = Aᵀ W A` is positive
//! definite: every row of `W` is positive and `A`'s rows `[M⁻¹, M⁻¹ J_cᵀ]` and `[0, I]` give it full
//! column rank, so the minimiser is unique, but along some directions, a pressing force traded
//! against joint torques, the objective is nearly flat). A gap of 1e-7 then leaves `u` off the
//! optimum by up to tenths of a newton (`tests/qp_pinocchio.rs` against ProxQP: 0.38 N of `f_c`
//! where the optimum is at its bound of 0 N). The polish, as OSQP's, removes that:
//! 1. the active set from Clarabel's primal slacks `s` and duals `z`: an inequality row is active
//!    when `z_i > s_i` (on the central path `s_i z_i` is small, so one of the two is far the
//!    larger); the contact rows always are;
//! 2. the equality-constrained QP on that set, `min ½ uᵀPu + qᵀu` s.t. `E u = d`, solved exactly
//!    ([`ActiveSetQp`]): with `P = L Lᵀ`, `w = Lᵀ u`, `Y = L⁻¹ Eᵀ = Q R` (Gram–Schmidt),
//!    `Rᵀ σ = d`, `w = Q σ − (I − Q Qᵀ) L⁻¹ q`, `R λ = −σ − Qᵀ L⁻¹ q`, `u = L⁻ᵀ w`. A row that
//!    depends on the rows before it (the pyramid's four rows and `f_n ≥ 0` all at `f_c = 0`) is left
//!    out, with a zero multiplier: the feasible set is the same;
//! 3. the KKT conditions of the whole QP at that point: every inequality row within `FEAS_TOL` of
//!    its bound (relative to its size), every active row's multiplier `≥ −DUAL_TOL` (relative to the
//!    gradient's size), the contact rows met to `FEAS_TOL` and stationarity `P u + q + Eᵀ λ = 0` to
//!    `STATIONARITY_TOL`. Those make it the optimum of the convex QP. If they fail, rows that are
//!    violated join the set and rows with a negative multiplier leave it, and it is solved again,
//!    at most `PASSES` times (an active-set method warm-started by Clarabel);
//! 4. otherwise Clarabel's solution stays, and the miss is counted ([`Polish::rejected`]).
//!
//! All buffers are made by [`Polish::new`]: no allocation, no panic (every index is inside the
//! sizes fixed there), a few microseconds for the controller's 7- or 9-variable problems.

use nalgebra::{DMatrix, DVector};

/// An inequality row may exceed its bound by this much, relative to `max(1, |h|, Σ|g_j u_j|)`.
const FEAS_TOL: f64 = 1e-9;
/// An active row's multiplier may be this much below zero, relative to `max(1, ‖q‖∞, ‖P u‖∞)`:
/// rounding's share (the multipliers come out of a solve with `L`, condition number about 3e3).
const DUAL_TOL: f64 = 1e-10;
/// `‖P u + q + Eᵀ λ‖∞` relative to `max(1, ‖q‖∞, ‖P u‖∞)`.
const STATIONARITY_TOL: f64 = 1e-9;
/// A row whose part independent of the rows before it (in `L⁻¹`'s metric) is below this fraction of
/// its norm is left out as dependent.
const DEPENDENT_TOL: f64 = 1e-9;
/// Active-set corrections after the first solve.
const PASSES: usize = 4;

/// The rows of the inner QP's constraints, `E u = d` then `G u ≤ h`, as `qp.rs` lays them out for
/// Clarabel: `n_c` contact rows, `u_j ≤ u_max,j` (m rows), `−u_j ≤ −u_min,j` (m rows) and, for
/// `n_c = 3`, the friction pyramid `±f_x − μ_p f_n ≤ 0`, `±f_y − μ_p f_n ≤ 0` (`μ_p = μ/√2`).
pub struct ConstraintRows<'a> {
    /// Joints `n`, contact forces `n_c`.
    pub n: usize,
    pub nc: usize,
    /// The contact rows, `n_c × (n + n_c)`.
    pub eq_rows: &'a DMatrix<f64>,
    /// Right-hand sides of all rows, in order.
    pub rhs: &'a [f64],
    /// `μ/√2` of the pyramid (`n_c = 3`).
    pub mu_p: f64,
}

impl<'a> ConstraintRows<'a> {
    /// The rows of a problem with `n` joints, `n_c` contact forces, the contact rows `eq_rows`,
    /// every row's right-hand side `rhs` and the pyramid's `μ_p`.
    pub fn new(n: usize, nc: usize, eq_rows: &'a DMatrix<f64>, rhs: &'a [f64], mu_p: f64) -> Self {
        Self {
            n,
            nc,
            eq_rows,
            rhs,
            mu_p,
        }
    }

    /// Decision variables `m = n + n_c`.
    pub fn m(&self) -> usize {
        self.n + self.nc
    }

    /// All rows: `n_c + 2m` (+ 4 for the pyramid).
    pub fn len(&self) -> usize {
        self.nc + 2 * self.m() + if self.nc == 3 { 4 } else { 0 }
    }

    /// Never empty (at least the bounds); for clippy's `len_without_is_empty`.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Row `r` into `out` (length `m`); rows past [`len`](Self::len) are zero.
    pub fn row(&self, r: usize, out: &mut [f64]) {
        let (n, nc, m) = (self.n, self.nc, self.m());
        out.fill(0.0);
        if r < nc {
            for (j, o) in out.iter_mut().enumerate().take(m) {
                *o = self.eq_rows[(r, j)];
            }
        } else if r < nc + m {
            out[r - nc] = 1.0;
        } else if r < nc + 2 * m {
            out[r - nc - m] = -1.0;
        } else if nc == 3 && r < nc + 2 * m + 4 {
            let k = r - nc - 2 * m;
            out[n + k / 2] = if k % 2 == 0 { 1.0 } else { -1.0 };
            out[n + 2] = -self.mu_p;
        }
    }
}

/// `min ½ uᵀPu + qᵀu` subject to rows `e_r u = d_r` added one at a time, dependent ones left out.
#[derive(Debug, Clone)]
pub struct ActiveSetQp {
    m: usize,
    /// The Cholesky factor of `P` (lower) and `L⁻¹ q`.
    l: DMatrix<f64>,
    g: DVector<f64>,
    /// The kept rows: an orthonormal basis `Q` of `L⁻¹ Eᵀ` (column by column), `R` (upper), the
    /// right-hand sides and the rows' indices.
    basis: DMatrix<f64>,
    r: DMatrix<f64>,
    d: Vec<f64>,
    index: Vec<usize>,
    kept: usize,
    col: DVector<f64>,
    sigma: Vec<f64>,
    lambda: Vec<f64>,
}

impl ActiveSetQp {
    /// Buffers for `m` variables (at most `m` independent rows).
    pub fn new(m: usize) -> Self {
        Self {
            m,
            l: DMatrix::zeros(m, m),
            g: DVector::zeros(m),
            basis: DMatrix::zeros(m, m),
            r: DMatrix::zeros(m, m),
            d: vec![0.0; m],
            index: vec![0; m],
            kept: 0,
            col: DVector::zeros(m),
            sigma: vec![0.0; m],
            lambda: vec![0.0; m],
        }
    }

    /// Factors `P` (m × m) and takes `q`, with no rows; `false` if `P` is not positive definite.
    pub fn set_objective(&mut self, p: &DMatrix<f64>, q: &[f64]) -> bool {
        self.l.copy_from(p);
        if !crate::model::cholesky_in_place(&mut self.l) {
            return false;
        }
        self.g.copy_from_slice(q);
        self.forward(true);
        self.kept = 0;
        true
    }

    /// Removes every row (the objective stays).
    pub fn clear_rows(&mut self) {
        self.kept = 0;
    }

    /// `col ← L⁻¹ col`, or with `on_g` the same for `g`.
    fn forward(&mut self, on_g: bool) {
        let v = if on_g { &mut self.g } else { &mut self.col };
        for i in 0..self.m {
            let mut s = v[i];
            for k in 0..i {
                s -= self.l[(i, k)] * v[k];
            }
            v[i] = s / self.l[(i, i)];
        }
    }

    /// Adds row `e u = d` (tagged `index`); `false` if it was left out: it depends on the rows
    /// already kept (or `m` rows are kept already).
    pub fn add_row(&mut self, index: usize, e: &[f64], d: f64) -> bool {
        let (m, k) = (self.m, self.kept);
        if k >= m {
            return false;
        }
        self.col.copy_from_slice(e);
        self.forward(false);
        let norm0 = self.col.norm();
        if !(norm0 > 0.0 && norm0.is_finite()) {
            return false;
        }
        // Gram–Schmidt against the kept columns, twice ("twice is enough").
        for i in 0..k {
            self.r[(i, k)] = 0.0;
        }
        for _ in 0..2 {
            for i in 0..k {
                let mut s = 0.0;
                for j in 0..m {
                    s += self.basis[(j, i)] * self.col[j];
                }
                self.r[(i, k)] += s;
                for j in 0..m {
                    self.col[j] -= s * self.basis[(j, i)];
                }
            }
        }
        let rho = self.col.norm();
        if rho <= DEPENDENT_TOL * norm0 {
            return false;
        }
        self.r[(k, k)] = rho;
        for j in 0..m {
            self.basis[(j, k)] = self.col[j] / rho;
        }
        self.d[k] = d;
        self.index[k] = index;
        self.kept = k + 1;
        true
    }

    /// The minimiser into `u` (length `m`), and `λ_r` of every kept row through `set_dual(r, λ_r)`
    /// (`P u + q + Σ λ_r e_rᵀ = 0`). `false` if the result is not finite.
    pub fn solve(&mut self, u: &mut [f64], mut set_dual: impl FnMut(usize, f64)) -> bool {
        let (m, k) = (self.m, self.kept);
        // Rᵀ σ = d (forward).
        for i in 0..k {
            let mut s = self.d[i];
            for j in 0..i {
                s -= self.r[(j, i)] * self.sigma[j];
            }
            self.sigma[i] = s / self.r[(i, i)];
        }
        // R λ = −σ − Qᵀ g (backward); the projection Qᵀ g kept in `lambda` first.
        for i in 0..k {
            let mut s = 0.0;
            for j in 0..m {
                s += self.basis[(j, i)] * self.g[j];
            }
            self.lambda[i] = s;
        }
        // w = Q (σ + Qᵀ g) − g into col.
        for j in 0..m {
            let mut s = -self.g[j];
            for i in 0..k {
                s += self.basis[(j, i)] * (self.sigma[i] + self.lambda[i]);
            }
            self.col[j] = s;
        }
        for i in (0..k).rev() {
            let mut s = -self.sigma[i] - self.lambda[i];
            for j in (i + 1)..k {
                s -= self.r[(i, j)] * self.lambda[j];
            }
            self.lambda[i] = s / self.r[(i, i)];
        }
        // u = L⁻ᵀ w (backward).
        for i in (0..m).rev() {
            let mut s = self.col[i];
            for j in (i + 1)..m {
                s -= self.l[(j, i)] * u[j];
            }
            u[i] = s / self.l[(i, i)];
        }
        for i in 0..k {
            set_dual(self.index[i], self.lambda[i]);
        }
        u.iter().all(|v| v.is_finite()) && self.lambda[..k].iter().all(|v| v.is_finite())
    }
}

/// The polish step's buffers and its record.
#[derive(Debug, Clone)]
pub struct Polish {
    qp: ActiveSetQp,
    active: Vec<bool>,
    row: Vec<f64>,
    u: Vec<f64>,
    dual: Vec<f64>,
    accepted: u64,
    rejected: u64,
}

impl Polish {
    /// Buffers for `m` variables and `rows` constraint rows.
    pub fn new(m: usize, rows: usize) -> Self {
        Self {
            qp: ActiveSetQp::new(m),
            active: vec![false; rows],
            row: vec![0.0; m],
            u: vec![0.0; m],
            dual: vec![0.0; rows],
            accepted: 0,
            rejected: 0,
        }
    }

    /// Polishes a solution whose slacks `s` and duals `z` (Clarabel's, one per row of `rows`)
    /// mark the active set. `true`: [`u`](Self::u) and [`dual`](Self::dual) hold the QP's optimum,
    /// verified as the module describes; `false`: counted, and the caller keeps its solution.
    pub fn run(
        &mut self,
        p: &DMatrix<f64>,
        q: &[f64],
        rows: &ConstraintRows,
        s: &[f64],
        z: &[f64],
    ) -> bool {
        let sized = rows.len() == self.active.len()
            && s.len() == self.active.len()
            && z.len() == self.active.len();
        if sized {
            for (r, a) in self.active.iter_mut().enumerate() {
                *a = r < rows.nc || z[r] > s[r];
            }
        }
        let ok = sized && self.polish(p, q, rows);
        if ok {
            self.accepted += 1;
        } else {
            self.rejected += 1;
        }
        ok
    }

    /// From the active set `run` marked: solve, check, correct, at most `PASSES` times.
    fn polish(&mut self, p: &DMatrix<f64>, q: &[f64], rows: &ConstraintRows) -> bool {
        if !self.qp.set_objective(p, q) {
            return false;
        }
        for _ in 0..=PASSES {
            if !self.solve_on_active_set(rows) {
                return false;
            }
            match self.check(p, q, rows) {
                Check::Optimal => return true,
                Check::Changed => {}
                Check::Failed => return false,
            }
        }
        false
    }

    /// The equality-constrained QP on the active rows into `u`, `dual`.
    fn solve_on_active_set(&mut self, rows: &ConstraintRows) -> bool {
        self.qp.clear_rows();
        for r in 0..self.active.len() {
            if !self.active[r] {
                continue;
            }
            rows.row(r, &mut self.row);
            // A contact row that depends on the others: the contact lost rank, no polish.
            if !self.qp.add_row(r, &self.row, rows.rhs[r]) && r < rows.nc {
                return false;
            }
        }
        self.dual.fill(0.0);
        let dual = &mut self.dual;
        self.qp.solve(&mut self.u, |r, l| dual[r] = l)
    }

    /// The KKT conditions at `u`, `dual`; on a violated row or a negative multiplier the active
    /// set is corrected for the next pass.
    fn check(&mut self, p: &DMatrix<f64>, q: &[f64], rows: &ConstraintRows) -> Check {
        let (m, nc) = (rows.m(), rows.nc);
        // Stationarity P u + q + Σ λ_r e_rᵀ, and the gradient's scale.
        let mut scale: f64 = 1.0;
        let mut residual = [0.0; MAX_VARIABLES];
        if m > MAX_VARIABLES {
            return Check::Failed;
        }
        for i in 0..m {
            let mut pu = 0.0;
            for j in 0..m {
                pu += p[(i, j)] * self.u[j];
            }
            scale = scale.max(pu.abs()).max(q[i].abs());
            residual[i] = pu + q[i];
        }
        let mut changed = false;
        for r in 0..self.active.len() {
            rows.row(r, &mut self.row);
            let (mut gu, mut size) = (0.0, rows.rhs[r].abs().max(1.0));
            for j in 0..m {
                gu += self.row[j] * self.u[j];
                size += (self.row[j] * self.u[j]).abs();
                residual[j] += self.dual[r] * self.row[j];
            }
            let miss = gu - rows.rhs[r];
            if r < nc {
                if miss.abs() > FEAS_TOL * size {
                    return Check::Failed;
                }
            } else if miss > FEAS_TOL * size {
                if self.active[r] {
                    // An active row off its bound: left out as dependent, inconsistent.
                    return Check::Failed;
                }
                self.active[r] = true;
                changed = true;
            }
        }
        for r in nc..self.active.len() {
            if self.active[r] && self.dual[r] < -DUAL_TOL * scale {
                self.active[r] = false;
                changed = true;
            }
        }
        if changed {
            return Check::Changed;
        }
        if residual[..m]
            .iter()
            .any(|v| v.abs() > STATIONARITY_TOL * scale)
        {
            return Check::Failed;
        }
        Check::Optimal
    }

    /// The polished solution of the last successful [`run`](Self::run).
    pub fn u(&self) -> &[f64] {
        &self.u
    }

    /// Its multipliers, one per row (zero off the active set).
    pub fn dual(&self) -> &[f64] {
        &self.dual
    }

    /// Polishes kept, and polishes that failed their checks (Clarabel's solution kept), so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }
    pub fn rejected(&self) -> u64 {
        self.rejected
    }
}

/// The largest problem the stationarity check's stack buffer holds (6 joints and 3 forces here;
/// `MAX_JOINTS` + 3 in general).
const MAX_VARIABLES: usize = crate::hardware::MAX_JOINTS + 3;

enum Check {
    Optimal,
    Changed,
    Failed,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `min ½‖u − c‖²` over a box: the projection of `c`, with multipliers `u − c` on the
    /// clipped coordinates.
    #[test]
    fn the_active_set_solve_meets_its_rows_and_stationarity() {
        let p = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0]);
        let q = [1.0, -2.0, 0.5];
        let mut qp = ActiveSetQp::new(3);
        assert!(qp.set_objective(&p, &q));
        assert!(qp.add_row(0, &[1.0, 1.0, 1.0], 1.0));
        assert!(qp.add_row(1, &[0.0, 1.0, 0.0], 0.25));
        // Dependent on the two before it.
        assert!(!qp.add_row(2, &[2.0, 3.0, 2.0], 2.25));
        let mut u = [0.0; 3];
        let mut lambda = [0.0; 3];
        assert!(qp.solve(&mut u, |r, l| lambda[r] = l));
        assert!((u.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{u:?}");
        assert!((u[1] - 0.25).abs() < 1e-12, "{u:?}");
        assert_eq!(lambda[2], 0.0);
        for i in 0..3 {
            let pu: f64 = (0..3).map(|j| p[(i, j)] * u[j]).sum();
            let et_l = lambda[0] + if i == 1 { lambda[1] } else { 0.0 };
            assert!((pu + q[i] + et_l).abs() < 1e-12, "row {i}");
        }
    }

    #[test]
    fn a_wrong_active_set_is_corrected_and_the_optimum_verified() {
        // n = 1 joint, n_c = 1 force: u = [τ, f]; one contact row τ + f = 1, bounds
        // −5 ≤ τ ≤ 5, 0 ≤ f ≤ 0.2; objective ½(τ² + f²) − 3f. Without the bounds f = 2, τ = −1;
        // the optimum has f at its upper bound 0.2 and τ = 0.8.
        let p = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 1.0]);
        let q = [0.0, -3.0];
        let eq = DMatrix::from_row_slice(1, 2, &[1.0, 1.0]);
        let rhs = [1.0, 5.0, 0.2, 5.0, 0.0];
        let rows = ConstraintRows::new(1, 1, &eq, &rhs, 0.0);
        let mut polish = Polish::new(2, rows.len());
        // Slacks and duals that mark f ≥ 0 (row 4) active instead of f ≤ 0.2 (row 2).
        let s = [0.0, 1.0, 1.0, 1.0, 0.0];
        let z = [0.0, 0.0, 0.0, 0.0, 1.0];
        assert!(polish.run(&p, &q, &rows, &s, &z));
        let u = polish.u();
        assert!(
            (u[0] - 0.8).abs() < 1e-12 && (u[1] - 0.2).abs() < 1e-12,
            "{u:?}"
        );
        let d = polish.dual();
        assert!(d[2] > 0.0 && d[4] == 0.0, "{d:?}");
        assert_eq!((polish.accepted(), polish.rejected()), (1, 0));
    }

    #[test]
    fn an_infeasible_problem_is_refused_and_counted() {
        // τ + f = 1 with τ ≤ 0 and f ≤ 0: no point is feasible.
        let p = DMatrix::identity(2, 2);
        let eq = DMatrix::from_row_slice(1, 2, &[1.0, 1.0]);
        let rhs = [1.0, 0.0, 0.0, 5.0, 5.0];
        let rows = ConstraintRows::new(1, 1, &eq, &rhs, 0.0);
        let mut polish = Polish::new(2, rows.len());
        assert!(!polish.run(&p, &[0.0, 0.0], &rows, &[0.0; 5], &[0.0; 5]));
        assert_eq!((polish.accepted(), polish.rejected()), (0, 1));
    }
}
