//! Small dense linear algebra shared by the rig's solvers and the validity
//! tools.

/// Eigen-decomposition of a symmetric matrix by cyclic Jacobi rotations:
/// eigenvalues and eigenvectors (as columns), for the small matrices here.
pub fn symmetric_eigen<const N: usize>(mut a: [[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut v = [[0.0f64; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..N).flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
        let diag: f64 = (0..N).map(|i| a[i][i] * a[i][i]).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..N {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    (std::array::from_fn(|i| a[i][i]), v)
}

/// The inverse of a symmetric positive-definite matrix through its Cholesky
/// factor L (A = L·Lᵀ, A⁻¹ = L⁻ᵀ·L⁻¹); `None` where A is not positive
/// definite (a pivot not above `eps`·its diagonal entry).
pub fn spd_inverse<const N: usize>(a: &[[f64; N]; N], eps: f64) -> Option<[[f64; N]; N]> {
    let mut l = [[0.0f64; N]; N];
    for j in 0..N {
        let d = a[j][j] - (0..j).map(|k| l[j][k] * l[j][k]).sum::<f64>();
        if !(d > eps * a[j][j].abs()) || !d.is_finite() {
            return None;
        }
        l[j][j] = d.sqrt();
        for i in j + 1..N {
            l[i][j] = (a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>()) / l[j][j];
        }
    }
    // L⁻¹ by forward substitution, column by column (lower triangular).
    let mut li = [[0.0f64; N]; N];
    for c in 0..N {
        li[c][c] = 1.0 / l[c][c];
        for i in c + 1..N {
            li[i][c] = -(c..i).map(|k| l[i][k] * li[k][c]).sum::<f64>() / l[i][i];
        }
    }
    let mut inv = [[0.0f64; N]; N];
    for i in 0..N {
        for j in 0..=i {
            let v: f64 = (i..N).map(|k| li[k][i] * li[k][j]).sum();
            inv[i][j] = v;
            inv[j][i] = v;
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigenpairs_of_a_symmetric_matrix() {
        let a = [[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 1.0]];
        let (w, v) = symmetric_eigen(a);
        for k in 0..3 {
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| a[i][j] * v[j][k]).sum();
                assert!((av - w[k] * v[i][k]).abs() < 1e-12);
            }
        }
        assert!((w.iter().sum::<f64>() - 8.0).abs() < 1e-12);
    }

    #[test]
    fn the_inverse_of_a_positive_definite_matrix_and_none_of_a_singular_one() {
        let a = [[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 1.0]];
        let inv = spd_inverse(&a, 1e-12).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let p: f64 = (0..3).map(|k| a[i][k] * inv[k][j]).sum();
                assert!((p - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
            }
        }
        assert!(spd_inverse(&[[1.0, 1.0], [1.0, 1.0]], 1e-12).is_none());
        assert!(spd_inverse(&[[1.0, 0.0], [0.0, -1.0]], 1e-12).is_none());
        assert!(spd_inverse(&[[1.0, 0.0], [0.0, f64::NAN]], 1e-12).is_none());
    }
}
