//! The inner loop of METHOD.md: the QP over `u = [τ; f_c]`.
//!
//! `v = A u + b` maps the decision to the task derivatives `v = [q̈, p̈_u/ω̇_E, f_c]`, with
//! ```text
//! A = [ M⁻¹         M⁻¹ J_cᵀ
//!       J_u M⁻¹     J_u M⁻¹ J_cᵀ
//!       0           I           ]     Γ = M⁻¹ (J_uᵀ f_u − c − g)
//! b = [ Γ ;  J_u Γ + J̇_u q̇ ;  0 ]
//! ```
//! and the QP `min ½ uᵀ P u + qᵀ u` with `P = Aᵀ W A`, `q = Aᵀ W (b − v*)` subject to the contact
//! constraint `[J_c M⁻¹, J_c M⁻¹ J_cᵀ] u = a_n − J̇_c q̇ − J_c Γ`, bounds `u_min ≤ u ≤ u_max` and, for
//! `n_c = 3`, the friction pyramid `C f_c ≤ 0`. `a_n` is the commanded acceleration along the
//! constrained directions: zero for METHOD.md's rigid contact, a damping term for a compliant one, or
//! an admittance law in servo actuation.
//!
//! Each tick the problem is first solved with its inequalities left out, in closed form
//! (`equality_qp.rs`): when that minimiser satisfies every bound and the pyramid, it is the QP's
//! solution (all KKT conditions hold with zero multipliers on the inequalities; it is checked
//! against the contact rows too). In contact, pressing well inside `[0, f_max]` with torques inside
//! their limits, that is the usual case. Otherwise an inequality binds and Clarabel solves it, and
//! its solution is polished (`polish.rs`): re-solved exactly on the active set its slacks and duals
//! mark, and kept when that point meets every KKT condition of the QP (Clarabel's relative gap of
//! 1e-7 alone leaves `u` up to tenths of a newton off the optimum where the objective is flat).
//!
//! The Clarabel solver is built once from the first problem and updated in place whenever it is
//! needed, as Clarabel's `data_updating` allows. Nothing here allocates per tick (Clarabel's solve
//! timers are kept from allocating, see `keep_solver_timers`; `controller_no_alloc` pins this
//! down). A solver status other than `Solved` is returned as data, never a panic.

use super::equality_qp::EqualityQp;
use super::polish::{ConstraintRows, Polish};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector};

/// How far the closed-form solution may miss a contact row, relative to the row's size.
const EQUALITY_TOL: f64 = 1e-9;

/// Why the solver could not be built (set-up, not real-time).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QpSetupError {
    #[error("clarabel settings: {0}")]
    Settings(String),
    #[error("clarabel: {0}")]
    Solver(String),
    #[error("first QP: {0:?}")]
    FirstProblem(QpFailure),
}

/// Why the QP did not give a usable solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpFailure {
    /// The solver stopped with this status.
    Status(QpStatus),
    /// The problem data held a non-finite number.
    NonFiniteData,
}

/// Clarabel's termination status, mirrored so that callers need not depend on clarabel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum QpStatus {
    Solved,
    AlmostSolved,
    PrimalInfeasible,
    DualInfeasible,
    MaxIterations,
    MaxTime,
    NumericalError,
    InsufficientProgress,
    Other,
}

impl From<SolverStatus> for QpStatus {
    fn from(s: SolverStatus) -> Self {
        match s {
            SolverStatus::Solved => QpStatus::Solved,
            SolverStatus::AlmostSolved => QpStatus::AlmostSolved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                QpStatus::PrimalInfeasible
            }
            SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
                QpStatus::DualInfeasible
            }
            SolverStatus::MaxIterations => QpStatus::MaxIterations,
            SolverStatus::MaxTime => QpStatus::MaxTime,
            SolverStatus::NumericalError => QpStatus::NumericalError,
            SolverStatus::InsufficientProgress => QpStatus::InsufficientProgress,
            _ => QpStatus::Other,
        }
    }
}

/// Inputs of one tick's QP. All matrices are the controller's preallocated buffers.
pub struct QpInputs<'a> {
    /// `M⁻¹`, n × n.
    pub minv: &'a DMatrix<f64>,
    /// `c + g`, n.
    pub nle: &'a DVector<f64>,
    /// `J_c`, n_c × n, and `J̇_c q̇`.
    pub jc: &'a DMatrix<f64>,
    pub jc_dot_qd: &'a [f64],
    /// `J_u`, (6 − n_c) × n, and `J̇_u q̇`.
    pub ju: &'a DMatrix<f64>,
    pub ju_dot_qd: &'a [f64],
    /// Measured forces in the free directions, `f_u`.
    pub fu: &'a [f64],
    /// The virtual input `v*` from the outer loop, n + 6.
    pub v_star: &'a [f64],
    /// Commanded acceleration along the constrained directions, `a_n`, n_c.
    pub a_n: &'a [f64],
    /// Task weights `W`, one per row of `v` (n + 6).
    pub weights: &'a [f64],
    /// Bounds on `u`.
    pub u_min: &'a [f64],
    pub u_max: &'a [f64],
    /// Friction coefficient of the pyramid (n_c = 3 only).
    pub mu: f64,
}

/// The inner QP with its solver and buffers.
pub struct InnerQp {
    n: usize,
    nc: usize,
    m: usize,
    nv: usize,
    n_con: usize,
    a: DMatrix<f64>,
    b: DVector<f64>,
    gamma: DVector<f64>,
    minv_jct: DMatrix<f64>,
    tmp_n: DVector<f64>,
    wa: DMatrix<f64>,
    p: DMatrix<f64>,
    q: Vec<f64>,
    p_vals: Vec<f64>,
    a_vals: Vec<f64>,
    b_con: Vec<f64>,
    eq_row: DMatrix<f64>,
    solver: DefaultSolver<f64>,
    u: Vec<f64>,
    status: QpStatus,
    iterations: u32,
    objective: f64,
    /// `μ/√2` of the last problem's friction pyramid.
    mu_p: f64,
    /// Fault injection's hook: the next solve's pressing-force bounds cross.
    fail_next: bool,
    /// The closed form with the inequalities left out, its candidate, and the last solution's
    /// multipliers (Clarabel's `z`, or `[λ; 0]` from the closed form).
    equality: EqualityQp,
    candidate: Vec<f64>,
    dual: Vec<f64>,
    closed_form: bool,
    closed_form_enabled: bool,
    /// Clarabel's solutions re-solved exactly on their active set (`polish.rs`), and whether the
    /// last one was.
    polish: Polish,
    polished: bool,
    polish_enabled: bool,
}

impl InnerQp {
    /// Builds the solver for `n` joints and `n_c` contact forces from a first problem.
    pub fn new(n: usize, nc: usize, first: &QpInputs) -> Result<Self, QpSetupError> {
        let m = n + nc;
        let nv = n + 6;
        let n_pyr = if nc == 3 { 4 } else { 0 };
        let n_con = nc + 2 * m + n_pyr;
        // Pattern of P: the full upper triangle, column by column.
        let mut colptr = vec![0usize];
        let mut rowval = Vec::new();
        for j in 0..m {
            for i in 0..=j {
                rowval.push(i);
            }
            colptr.push(rowval.len());
        }
        let p_nnz = rowval.len();
        let p_csc = CscMatrix::new(m, m, colptr, rowval, vec![1.0; p_nnz]);
        // Pattern of the constraint matrix.
        let mut colptr = vec![0usize];
        let mut rowval = Vec::new();
        for j in 0..m {
            rowval.extend(0..nc);
            rowval.push(nc + j);
            rowval.push(nc + m + j);
            if nc == 3 && j >= n {
                match j - n {
                    0 => rowval.extend([nc + 2 * m, nc + 2 * m + 1]),
                    1 => rowval.extend([nc + 2 * m + 2, nc + 2 * m + 3]),
                    _ => rowval.extend(nc + 2 * m..nc + 2 * m + 4),
                }
            }
            colptr.push(rowval.len());
        }
        let a_nnz = rowval.len();
        let a_csc = CscMatrix::new(n_con, m, colptr, rowval, vec![1.0; a_nnz]);
        let cones = if nc == 3 {
            vec![
                SupportedConeT::ZeroConeT(nc),
                SupportedConeT::NonnegativeConeT(2 * m + n_pyr),
            ]
        } else {
            vec![
                SupportedConeT::ZeroConeT(nc),
                SupportedConeT::NonnegativeConeT(2 * m),
            ]
        };
        // Clarabel's defaults, but for these measured choices (the controller's own QPs along
        // 3,000 ticks of the board run replayed through Clarabel, medians per solve on this
        // machine; `controller_qp` checks the KKT residuals of the solutions either way):
        // - Ruiz equilibration off: these problems are small and their scale is set by the task
        //   weights on purpose; equilibrating them took 9.3 interior-point iterations per tick
        //   against 5.5 without, with the same board figures to the fourth digit.
        // - Gap and feasibility tolerances 1e-7 instead of 1e-8: a newton-metre torque and a
        //   newton force solved to 1e-7 relative is far below the sensor's 0.01 N resolution, and
        //   saves about 0.4 iterations more.
        // - No iterative refinement of the KKT solves: each of the two solves per iteration
        //   otherwise takes one refinement step (a residual and a second solve) for directions
        //   the next iteration corrects anyway: 34.5 → 26.5 µs per solve, the same iterations,
        //   the equality residual 2e-13 instead of 8e-14 relative (the test bound is 1e-7).
        // - Steps to 0.999 of the way to the cone's boundary instead of 0.99: 5.5 → 4.7
        //   iterations, 26.5 → 22.6 µs.
        // The direct solver stays QDLDL ("auto" picks it; faer is for large problems), presolve
        // stays off (it removes infinite bounds, which these problems have none of, and forbids
        // data updates), and the data are updated in place every tick (`update_P/q/A/b`).
        let settings: DefaultSettings<f64> = DefaultSettingsBuilder::default()
            .equilibrate_enable(false)
            .tol_gap_abs(1e-7)
            .tol_gap_rel(1e-7)
            .tol_feas(1e-7)
            .iterative_refinement_enable(false)
            .max_step_fraction(0.999)
            .direct_solve_method("qdldl".to_string())
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(60)
            .build()
            .map_err(|e| QpSetupError::Settings(e.to_string()))?;
        let mut me = Self {
            n,
            nc,
            m,
            nv,
            n_con,
            a: DMatrix::zeros(nv, m),
            b: DVector::zeros(nv),
            gamma: DVector::zeros(n),
            minv_jct: DMatrix::zeros(n, nc),
            tmp_n: DVector::zeros(n),
            wa: DMatrix::zeros(nv, m),
            p: DMatrix::zeros(m, m),
            q: vec![0.0; m],
            p_vals: vec![0.0; p_nnz],
            a_vals: vec![0.0; a_nnz],
            b_con: vec![0.0; n_con],
            eq_row: DMatrix::zeros(nc, m),
            // Placeholder, replaced below once the first problem's data exist.
            solver: DefaultSolver::new(
                &CscMatrix::identity(1),
                &[0.0],
                &CscMatrix::new(1, 1, vec![0, 1], vec![0], vec![1.0]),
                &[1.0],
                &[SupportedConeT::NonnegativeConeT(1)],
                DefaultSettings::default(),
            )
            .map_err(|e| QpSetupError::Solver(e.to_string()))?,
            u: vec![0.0; m],
            status: QpStatus::Other,
            iterations: 0,
            objective: 0.0,
            mu_p: 0.0,
            fail_next: false,
            equality: EqualityQp::new(m, nc),
            candidate: vec![0.0; m],
            dual: vec![0.0; n_con],
            closed_form: false,
            closed_form_enabled: true,
            polish: Polish::new(m, n_con),
            polished: false,
            polish_enabled: true,
        };
        me.build(first).map_err(QpSetupError::FirstProblem)?;
        let p_csc = CscMatrix {
            nzval: me.p_vals.clone(),
            ..p_csc
        };
        let a_csc = CscMatrix {
            nzval: me.a_vals.clone(),
            ..a_csc
        };
        me.solver = DefaultSolver::new(&p_csc, &me.q, &a_csc, &me.b_con, &cones, settings)
            .map_err(|e| QpSetupError::Solver(e.to_string()))?;
        me.keep_solver_timers();
        // One solve now, so that the timers' maps exist before the loop: most ticks need no
        // Clarabel solve, and the first one may come late (the status of this one is not used).
        me.solver.solve();
        Ok(me)
    }

    /// Makes Clarabel's solves allocation-free after the first one.
    ///
    /// Clarabel 0.11 times every solve in a tree of hash maps. Each solve starts by resetting the
    /// root timer `"solve"` (`DefaultInfo::reset`), which drops its nested timers and their maps,
    /// so the next solve re-creates one of them: one heap allocation per solve, and no setting
    /// turns the timers off. With a timer of our own left running at the root, every solve's
    /// `"solve"` timer is created under it and is never reset, so after the first solve all the
    /// maps exist and stay. The reset still hits the (empty) root `"solve"`. The one thing lost
    /// is `info.solve_time` (it sums the root timers, which now stay zero): the controller never
    /// reads it and sets no `time_limit` (it bounds iterations instead).
    fn keep_solver_timers(&mut self) {
        if let Some(t) = self.solver.timers.as_mut() {
            t.start_as_current("spinesweep");
        }
    }

    /// Fills `A`, `b`, `P`, `q` and the constraint data from the inputs (no solve).
    fn build(&mut self, x: &QpInputs) -> Result<(), QpFailure> {
        self.build_task_map(x);
        self.build_objective(x);
        self.build_contact_rows(x);
        self.build_constraint_data(x);
        let finite = self
            .p_vals
            .iter()
            .chain(&self.q)
            .chain(&self.a_vals)
            .chain(&self.b_con)
            .all(|v| v.is_finite());
        if finite {
            Ok(())
        } else {
            Err(QpFailure::NonFiniteData)
        }
    }

    /// `v = A u + b`: `Γ`, `M⁻¹ J_cᵀ`, `A` and `b`.
    fn build_task_map(&mut self, x: &QpInputs) {
        let (n, nc) = (self.n, self.nc);
        let nu = 6 - nc;
        // Γ = M⁻¹ (J_uᵀ f_u − c − g)
        for i in 0..n {
            let mut s = -x.nle[i];
            for k in 0..nu {
                s += x.ju[(k, i)] * x.fu[k];
            }
            self.tmp_n[i] = s;
        }
        x.minv.mul_to(&self.tmp_n, &mut self.gamma);
        // M⁻¹ J_cᵀ
        for i in 0..n {
            for c in 0..nc {
                let mut s = 0.0;
                for k in 0..n {
                    s += x.minv[(i, k)] * x.jc[(c, k)];
                }
                self.minv_jct[(i, c)] = s;
            }
        }
        self.a.fill(0.0);
        self.a.view_mut((0, 0), (n, n)).copy_from(x.minv);
        self.a.view_mut((0, n), (n, nc)).copy_from(&self.minv_jct);
        for k in 0..nu {
            for j in 0..n {
                let mut s = 0.0;
                for i in 0..n {
                    s += x.ju[(k, i)] * x.minv[(i, j)];
                }
                self.a[(n + k, j)] = s;
            }
            for c in 0..nc {
                let mut s = 0.0;
                for i in 0..n {
                    s += x.ju[(k, i)] * self.minv_jct[(i, c)];
                }
                self.a[(n + k, n + c)] = s;
            }
        }
        for c in 0..nc {
            self.a[(n + nu + c, n + c)] = 1.0;
        }
        // b
        for i in 0..n {
            self.b[i] = self.gamma[i];
        }
        for k in 0..nu {
            let mut s = x.ju_dot_qd[k];
            for i in 0..n {
                s += x.ju[(k, i)] * self.gamma[i];
            }
            self.b[n + k] = s;
        }
        for c in 0..nc {
            self.b[n + nu + c] = 0.0;
        }
    }

    /// `P = Aᵀ W A` (and its upper triangle, Clarabel's), `q = Aᵀ W (b − v*)`.
    fn build_objective(&mut self, x: &QpInputs) {
        let m = self.m;
        for r in 0..self.nv {
            for j in 0..m {
                self.wa[(r, j)] = x.weights[r] * self.a[(r, j)];
            }
        }
        self.a.tr_mul_to(&self.wa, &mut self.p);
        for j in 0..m {
            let mut s = 0.0;
            for r in 0..self.nv {
                s += self.wa[(r, j)] * (self.b[r] - x.v_star[r]);
            }
            self.q[j] = s;
        }
        let mut k = 0;
        for j in 0..m {
            for i in 0..=j {
                self.p_vals[k] = self.p[(i, j)];
                k += 1;
            }
        }
    }

    /// The contact constraint's rows and right-hand side.
    fn build_contact_rows(&mut self, x: &QpInputs) {
        let (n, nc) = (self.n, self.nc);
        // Contact constraint rows: [J_c M⁻¹, J_c M⁻¹ J_cᵀ] u = a_n − J̇_c q̇ − J_c Γ.
        for c in 0..nc {
            for j in 0..n {
                let mut s = 0.0;
                for i in 0..n {
                    s += x.jc[(c, i)] * x.minv[(i, j)];
                }
                self.eq_row[(c, j)] = s;
            }
            for c2 in 0..nc {
                let mut s = 0.0;
                for i in 0..n {
                    s += x.jc[(c, i)] * self.minv_jct[(i, c2)];
                }
                self.eq_row[(c, n + c2)] = s;
            }
            let mut rhs = x.a_n[c] - x.jc_dot_qd[c];
            for i in 0..n {
                rhs -= x.jc[(c, i)] * self.gamma[i];
            }
            self.b_con[c] = rhs;
        }
    }

    /// The constraint matrix's values in Clarabel's pattern (contact rows, bounds, pyramid) and
    /// the right-hand sides of the bounds (crossed once for fault injection's hook).
    fn build_constraint_data(&mut self, x: &QpInputs) {
        let (n, nc, m) = (self.n, self.nc, self.m);
        let mu_p = x.mu / std::f64::consts::SQRT_2;
        self.mu_p = mu_p;
        let mut k = 0;
        for j in 0..m {
            for c in 0..nc {
                self.a_vals[k] = self.eq_row[(c, j)];
                k += 1;
            }
            self.a_vals[k] = 1.0;
            self.a_vals[k + 1] = -1.0;
            k += 2;
            if nc == 3 && j >= n {
                match j - n {
                    0 | 1 => {
                        self.a_vals[k] = 1.0;
                        self.a_vals[k + 1] = -1.0;
                        k += 2;
                    }
                    _ => {
                        for _ in 0..4 {
                            self.a_vals[k] = -mu_p;
                            k += 1;
                        }
                    }
                }
            }
        }
        for j in 0..m {
            self.b_con[nc + j] = x.u_max[j];
            self.b_con[nc + m + j] = -x.u_min[j];
        }
        if std::mem::take(&mut self.fail_next) {
            // f_max + 1 ≤ f_c ≤ f_max: no solution, and Clarabel finds none.
            self.b_con[nc + 2 * m - 1] = -(x.u_max[m - 1] + 1.0);
        }
        for r in nc + 2 * m..self.n_con {
            self.b_con[r] = 0.0;
        }
    }

    /// Builds and solves this tick's QP; on success the solution is in [`u`](Self::u).
    pub fn solve(&mut self, x: &QpInputs) -> Result<(), QpFailure> {
        self.build(x)?;
        self.closed_form = self.closed_form_enabled && self.solve_without_inequalities();
        self.polished = false;
        if self.closed_form {
            return Ok(());
        }
        let updated = self
            .solver
            .update_P(&self.p_vals)
            .and_then(|_| self.solver.update_q(&self.q))
            .and_then(|_| self.solver.update_A(&self.a_vals))
            .and_then(|_| self.solver.update_b(&self.b_con));
        if updated.is_err() {
            self.status = QpStatus::Other;
            return Err(QpFailure::Status(QpStatus::Other));
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        self.status = sol.status.into();
        self.iterations = sol.iterations;
        self.objective = sol.obj_val;
        if self.status != QpStatus::Solved || !sol.x.iter().all(|v| v.is_finite()) {
            return Err(QpFailure::Status(self.status));
        }
        self.u.copy_from_slice(&sol.x);
        self.dual.copy_from_slice(&sol.z);
        if self.polish_enabled {
            self.polish_solution();
        }
        Ok(())
    }

    /// Clarabel's solution re-solved exactly on its active set and kept if it passes the KKT
    /// checks of `polish.rs` (otherwise Clarabel's stays; [`polish_counts`](Self::polish_counts)).
    fn polish_solution(&mut self) {
        let rows = ConstraintRows::new(self.n, self.nc, &self.eq_row, &self.b_con, self.mu_p);
        let sol = &self.solver.solution;
        self.polished = self.polish.run(&self.p, &self.q, &rows, &sol.s, &sol.z);
        if !self.polished {
            return;
        }
        // The bounds exactly (the polished point meets them to rounding; `max`/`min`, not
        // `clamp`, which panics on crossed bounds).
        let (nc, m) = (self.nc, self.m);
        for (j, (u, v)) in self.u.iter_mut().zip(self.polish.u()).enumerate() {
            *u = v.max(-self.b_con[nc + m + j]).min(self.b_con[nc + j]);
        }
        self.dual.copy_from_slice(self.polish.dual());
        self.objective = objective(&self.p, &self.q, &self.u);
    }

    /// The closed-form minimiser with the inequalities left out, taken as the solution when it
    /// meets the contact rows and satisfies every inequality.
    fn solve_without_inequalities(&mut self) -> bool {
        let nc = self.nc;
        let mut lambda = [0.0; 3];
        let solved = self.equality.solve(
            &self.p,
            &self.q,
            &self.eq_row,
            &self.b_con[..nc],
            &mut self.candidate,
            &mut lambda[..nc],
        );
        if !(solved && self.meets_contact_rows() && self.within_inequalities()) {
            return false;
        }
        self.u.copy_from_slice(&self.candidate);
        self.dual.fill(0.0);
        self.dual[..nc].copy_from_slice(&lambda[..nc]);
        self.status = QpStatus::Solved;
        self.iterations = 0;
        self.objective = objective(&self.p, &self.q, &self.u);
        true
    }

    /// The candidate on the contact rows `E u = d`, to `EQUALITY_TOL` of each row's size.
    fn meets_contact_rows(&self) -> bool {
        let u = &self.candidate;
        (0..self.nc).all(|c| {
            let (mut eu, mut size) = (0.0, self.b_con[c].abs());
            for j in 0..self.m {
                eu += self.eq_row[(c, j)] * u[j];
                size += (self.eq_row[(c, j)] * u[j]).abs();
            }
            (eu - self.b_con[c]).abs() <= EQUALITY_TOL * size.max(1.0)
        })
    }

    /// The candidate inside the bounds (as this tick's constraint data state them) and, for
    /// `n_c = 3`, inside the friction pyramid `|f_x|, |f_y| ≤ μ/√2 · f_n`.
    fn within_inequalities(&self) -> bool {
        let (n, nc, m) = (self.n, self.nc, self.m);
        let u = &self.candidate;
        let bounded = (0..m).all(|j| u[j] <= self.b_con[nc + j] && -u[j] <= self.b_con[nc + m + j]);
        if !bounded || nc != 3 {
            return bounded;
        }
        let limit = self.mu_p * u[n + 2];
        [u[n], -u[n], u[n + 1], -u[n + 1]]
            .iter()
            .all(|f| *f <= limit)
    }

    /// For checks and benchmarks: with `false`, every problem goes to Clarabel (as before the
    /// closed form existed); `true` (the default) tries the closed form first.
    pub fn set_closed_form(&mut self, enabled: bool) {
        self.closed_form_enabled = enabled;
    }

    /// Whether the last solution came from the closed form (no inequality bound), not Clarabel.
    pub fn solved_in_closed_form(&self) -> bool {
        self.closed_form
    }

    /// For checks and benchmarks: with `false`, Clarabel's solutions are taken as it returns them
    /// (as before the polish existed); `true` (the default) polishes them.
    pub fn set_polish(&mut self, enabled: bool) {
        self.polish_enabled = enabled;
    }

    /// Whether the last solution is Clarabel's polished on its active set (`polish.rs`).
    pub fn polished(&self) -> bool {
        self.polished
    }

    /// Clarabel's solutions polished so far, and those whose polish failed its checks (Clarabel's
    /// kept).
    pub fn polish_counts(&self) -> (u64, u64) {
        (self.polish.accepted(), self.polish.rejected())
    }

    /// Fault injection's solver-failure hook: the next solve is given crossing bounds on the
    /// pressing force (`f_max + 1 ≤ f_c ≤ f_max`), so that Clarabel finds it infeasible and the
    /// failure path runs exactly as for a real one. The bounds are the caller's again after it.
    pub fn fail_next_solve(&mut self) {
        self.fail_next = true;
    }

    /// The pressing force of the last solution, N (the last entry of `u`).
    pub fn pressing_force_n(&self) -> f64 {
        self.u[self.m - 1]
    }

    /// The last solution `u = [τ; f_c]`.
    pub fn u(&self) -> &[f64] {
        &self.u
    }
    /// `v = A u + b` row `r` at the last solution: the task derivatives the QP chose.
    pub fn task_value(&self, r: usize) -> f64 {
        let mut s = self.b[r];
        for j in 0..self.m {
            s += self.a[(r, j)] * self.u[j];
        }
        s
    }
    pub fn status(&self) -> QpStatus {
        self.status
    }
    /// Clarabel's interior-point iterations for the last solution (0: the closed form).
    pub fn iterations(&self) -> u32 {
        self.iterations
    }
    /// Objective `½ uᵀPu + qᵀu` at the last solution.
    pub fn objective(&self) -> f64 {
        self.objective
    }
    /// The last problem's data, for checks: `(P dense, q, constraint rows as dense matrix, b_con, n_eq)`.
    pub fn problem(&self) -> (DMatrix<f64>, Vec<f64>, DMatrix<f64>, Vec<f64>, usize) {
        let rows = ConstraintRows::new(self.n, self.nc, &self.eq_row, &self.b_con, self.mu_p);
        let mut a = DMatrix::zeros(self.n_con, self.m);
        let mut row = vec![0.0; self.m];
        for r in 0..self.n_con {
            rows.row(r, &mut row);
            for (j, v) in row.iter().enumerate() {
                a[(r, j)] = *v;
            }
        }
        (
            self.p.clone(),
            self.q.clone(),
            a,
            self.b_con.clone(),
            self.nc,
        )
    }
    /// The dual solution `z` (Clarabel's sign convention: `P u + q + Aᵀ z = 0`).
    pub fn dual(&self) -> &[f64] {
        &self.dual
    }
}

/// `½ uᵀPu + qᵀu`.
fn objective(p: &DMatrix<f64>, q: &[f64], u: &[f64]) -> f64 {
    let mut objective = 0.0;
    for i in 0..u.len() {
        let mut pu = 0.0;
        for j in 0..u.len() {
            pu += p[(i, j)] * u[j];
        }
        objective += u[i] * (0.5 * pu + q[i]);
    }
    objective
}
