//! Small dense linear algebra that runs on the real-time path without allocating: Cholesky
//! factorisation and solves in place, and the inverse of a symmetric positive-definite matrix.

use nalgebra::{DMatrix, DVector};

/// In-place Cholesky factorisation `A = L Lᵀ` of a symmetric positive-definite matrix; `L` is left in
/// the lower triangle and the strict upper triangle is zeroed. Returns `false` if `A` is not
/// positive definite (or holds a non-finite value).
pub fn cholesky_in_place(a: &mut DMatrix<f64>) -> bool {
    let n = a.nrows();
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if d.is_nan() || d <= 0.0 || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[(j, j)] = d;
        for i in (j + 1)..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = s / d;
        }
        for i in 0..j {
            a[(i, j)] = 0.0;
        }
    }
    true
}

/// Solves `L Lᵀ x = b` in place, `L` from [`cholesky_in_place`].
pub fn cholesky_solve_in_place(l: &DMatrix<f64>, b: &mut DVector<f64>) {
    let n = l.nrows();
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[(i, k)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= l[(k, i)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
}

/// Inverts a symmetric positive-definite matrix through its Cholesky factor; `a` is overwritten by
/// the factor. Returns `false` if `a` is not positive definite.
pub fn invert_spd_in_place(a: &mut DMatrix<f64>, inv: &mut DMatrix<f64>) -> bool {
    if !cholesky_in_place(a) {
        return false;
    }
    let n = a.nrows();
    for c in 0..n {
        // Solve L Lᵀ x = e_c column by column, in place in `inv`.
        for i in 0..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in 0..i {
                s -= a[(i, k)] * inv[(k, c)];
            }
            inv[(i, c)] = s / a[(i, i)];
        }
        for i in (0..n).rev() {
            let mut s = inv[(i, c)];
            for k in (i + 1)..n {
                s -= a[(k, i)] * inv[(k, c)];
            }
            inv[(i, c)] = s / a[(i, i)];
        }
    }
    true
}
