//! The contact model of METHOD.md: which body-frame directions of the probe are constrained by the
//! contact (`B_c`) and which are free (`B_u`), and the maps built from them every tick:
//! `G = Ad·B_c`, `G_u = Ad·B_u`, `J_c = Gᵀ J`, `J_u = G_uᵀ J` and their bias terms `J̇_c q̇`, `J̇_u q̇`.
//!
//! Sign convention: the normal column of `B_c` is `−e_z`, the direction in which the back pushes
//! the probe. The plant reads `M q̈ + c + g = τ + J_cᵀ f_c + …`, so the normal contact force `f_c` is
//! the pressing force and lies in `[0, f_max]` as METHOD.md states.

use nalgebra::{DMatrix, Matrix3, Vector3, Vector6};

/// Number of contact force components.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ContactKind {
    /// `n_c = 1`: the normal force only (default; the probe slides).
    #[serde(rename = "normal")]
    Normal,
    /// `n_c = 3`: normal plus two tangential forces bounded by a four-sided friction pyramid (the probe
    /// sticks).
    #[serde(rename = "sticking")]
    Sticking,
}

impl ContactKind {
    pub fn nc(self) -> usize {
        match self {
            ContactKind::Normal => 1,
            ContactKind::Sticking => 3,
        }
    }
}

/// A body-frame direction of the probe: linear (0..3) or angular (3..6), with a sign.
#[derive(Debug, Clone, Copy)]
struct Axis {
    index: usize,
    sign: f64,
}

/// `B_c`, `B_u` and the per-tick maps, preallocated.
#[derive(Debug, Clone)]
pub struct ContactMaps {
    kind: ContactKind,
    n: usize,
    constrained: Vec<Axis>,
    free: Vec<Axis>,
    /// `J_c`, n_c × n.
    pub jc: DMatrix<f64>,
    /// `J_u`, (6 − n_c) × n.
    pub ju: DMatrix<f64>,
    /// `J̇_c q̇`, n_c.
    pub jc_dot_qd: Vec<f64>,
    /// `J̇_u q̇`, 6 − n_c.
    pub ju_dot_qd: Vec<f64>,
    /// Body-frame twist of the probe `Adᵀ J q̇` (`[v; ω]`, body axes).
    pub body_twist: Vector6<f64>,
}

impl ContactMaps {
    pub fn new(kind: ContactKind, n: usize) -> Self {
        let z_normal = Axis {
            index: 2,
            sign: -1.0,
        };
        let (constrained, free) = match kind {
            ContactKind::Normal => (
                vec![z_normal],
                vec![
                    Axis {
                        index: 0,
                        sign: 1.0,
                    },
                    Axis {
                        index: 1,
                        sign: 1.0,
                    },
                    Axis {
                        index: 3,
                        sign: 1.0,
                    },
                    Axis {
                        index: 4,
                        sign: 1.0,
                    },
                    Axis {
                        index: 5,
                        sign: 1.0,
                    },
                ],
            ),
            ContactKind::Sticking => (
                vec![
                    Axis {
                        index: 0,
                        sign: 1.0,
                    },
                    Axis {
                        index: 1,
                        sign: 1.0,
                    },
                    z_normal,
                ],
                vec![
                    Axis {
                        index: 3,
                        sign: 1.0,
                    },
                    Axis {
                        index: 4,
                        sign: 1.0,
                    },
                    Axis {
                        index: 5,
                        sign: 1.0,
                    },
                ],
            ),
        };
        let nc = kind.nc();
        Self {
            kind,
            n,
            constrained,
            free,
            jc: DMatrix::zeros(nc, n),
            ju: DMatrix::zeros(6 - nc, n),
            jc_dot_qd: vec![0.0; nc],
            ju_dot_qd: vec![0.0; 6 - nc],
            body_twist: Vector6::zeros(),
        }
    }

    pub fn kind(&self) -> ContactKind {
        self.kind
    }
    pub fn nc(&self) -> usize {
        self.kind.nc()
    }
    /// Number of free directions, `6 − n_c`.
    pub fn nu(&self) -> usize {
        6 - self.kind.nc()
    }
    /// Index in the body twist `[v; ω]` of free direction `k`.
    pub fn free_axis(&self, k: usize) -> usize {
        self.free[k].index
    }
    /// Index in the body twist of constrained direction `k` and its sign.
    pub fn constrained_axis(&self, k: usize) -> (usize, f64) {
        (self.constrained[k].index, self.constrained[k].sign)
    }

    /// Fills `J_c`, `J_u` and the bias terms from the world-aligned Jacobian `J`, `J̇q̇` and the probe
    /// rotation `R_E`, at joint velocity `q̇`.
    ///
    /// With `Ad = blkdiag(R, R)`, the body twist is `Adᵀ J q̇`, and its derivative at `q̈ = 0` is
    /// `Adᵀ J̇q̇ + Ȧdᵀ J q̇ = [Rᵀ(a + v × ω); Rᵀ α]`, where `(a, α) = J̇q̇` and `(v, ω) = J q̇` are
    /// world-aligned.
    pub fn update(
        &mut self,
        r: &Matrix3<f64>,
        jac: &DMatrix<f64>,
        djdq: &Vector6<f64>,
        qd: &[f64],
    ) {
        let n = self.n;
        let (v, w) = frame_velocity(jac, qd);
        let rt = r.transpose();
        let a = Vector3::new(djdq[0], djdq[1], djdq[2]) + v.cross(&w);
        let alpha = Vector3::new(djdq[3], djdq[4], djdq[5]);
        let bias_lin = rt * a;
        let bias_ang = rt * alpha;
        let bias = Vector6::new(
            bias_lin.x, bias_lin.y, bias_lin.z, bias_ang.x, bias_ang.y, bias_ang.z,
        );
        let vb = rt * v;
        let wb = rt * w;
        self.body_twist = Vector6::new(vb.x, vb.y, vb.z, wb.x, wb.y, wb.z);
        // Row `index` of Adᵀ J: the body axis (column of R) dotted with the linear or angular rows.
        let body_row = |index: usize, col: usize| -> f64 {
            let (axis, off) = if index < 3 {
                (index, 0)
            } else {
                (index - 3, 3)
            };
            r[(0, axis)] * jac[(off, col)]
                + r[(1, axis)] * jac[(off + 1, col)]
                + r[(2, axis)] * jac[(off + 2, col)]
        };
        for (k, ax) in self.constrained.iter().enumerate() {
            for col in 0..n {
                self.jc[(k, col)] = ax.sign * body_row(ax.index, col);
            }
            self.jc_dot_qd[k] = ax.sign * bias[ax.index];
        }
        for (k, ax) in self.free.iter().enumerate() {
            for col in 0..n {
                self.ju[(k, col)] = ax.sign * body_row(ax.index, col);
            }
            self.ju_dot_qd[k] = ax.sign * bias[ax.index];
        }
    }

    /// Splits a body-frame wrench on the probe (`[f; m]`, body axes) into its components along the
    /// constrained and the free directions.
    pub fn split_wrench(&self, body_wrench: &Vector6<f64>, fc: &mut [f64], fu: &mut [f64]) {
        for (k, ax) in self.constrained.iter().enumerate() {
            fc[k] = ax.sign * body_wrench[ax.index];
        }
        for (k, ax) in self.free.iter().enumerate() {
            fu[k] = ax.sign * body_wrench[ax.index];
        }
    }
}

/// The world-aligned twist `J q̇ = (v, ω)` of the frame whose 6 × n Jacobian is `jac`.
pub fn frame_velocity(jac: &DMatrix<f64>, qd: &[f64]) -> (Vector3<f64>, Vector3<f64>) {
    let mut v = Vector3::zeros();
    let mut w = Vector3::zeros();
    for (j, qd_j) in qd.iter().enumerate().take(jac.ncols()) {
        for k in 0..3 {
            v[k] += jac[(k, j)] * qd_j;
            w[k] += jac[(k + 3, j)] * qd_j;
        }
    }
    (v, w)
}
