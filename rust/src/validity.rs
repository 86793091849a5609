//! Physical validity of Mueller matrices and their repair.
//!
//! * `givens_kostinski`: M maps every physical Stokes vector to a physical one
//!   iff, for `N = G·Mᵀ·G·M` with `G = diag(1, −1, −1, −1)`, all eigenvalues
//!   of N are real and the eigenspace of the largest holds a time-like S,
//!   `Sᵀ·G·S ≥ 0`, with positive intensity (Givens & Kostinski 1993; the
//!   paper's §9). The intensity condition is read as: with S signed so that
//!   s0 ≥ 0, `(M·S)_0 ≥ 0` (a sign of an eigenvector alone is arbitrary).
//!   A pure M has `N = c·I`: every vector is an eigenvector, and e0 passes.
//! * `cloude_filter`: the nearest (Frobenius) Mueller matrix that is a
//!   non-negative sum of pure (Jones) Mueller matrices, by clipping the
//!   negative eigenvalues of the coherency matrix (Cloude 1986). The map from
//!   M to its coherency matrix is an isometry, so the clip is the exact
//!   Frobenius projection onto that convex set.

use crate::linalg::symmetric_eigen;

/// Row-major 4×4 matrix.
type M4 = [[f64; 4]; 4];

/// Which condition of the criterion failed (the first, in this order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// A matrix entry is NaN or infinite.
    NotFinite,
    /// `N` has complex eigenvalues.
    ComplexEigenvalues,
    /// The leading eigenvector is space-like (`Sᵀ·G·S < 0`).
    SpaceLike,
    /// The leading eigenvector leaves with negative intensity.
    NegativeIntensity,
}

/// The criterion's verdict on one matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// None when valid within the tolerance.
    pub failure: Option<Failure>,
    /// How far the matrix is from failing (≥ −tol when valid): the smallest of
    /// `−|Im σ|/‖M‖²`, `Sᵀ·G·S` and `(M·S)_0` for S the most time-like unit
    /// vector of the leading eigenspace and M scaled to M00 = 1; −∞ for
    /// non-finite matrices.
    pub margin: f64,
}

impl Verdict {
    /// Whether the matrix passed.
    pub fn is_valid(&self) -> bool {
        self.failure.is_none()
    }
}

fn mul(a: &M4, b: &M4) -> M4 {
    let mut c = [[0.0; 4]; 4];
    for i in 0..4 {
        for k in 0..4 {
            for j in 0..4 {
                c[i][j] += a[i][k] * b[k][j];
            }
        }
    }
    c
}

/// The scale a matrix is judged at: M00, or the largest entry when M00 ≤ 0
/// (such a matrix fails on intensity anyway).
fn scale(m: &[f64; 16]) -> f64 {
    if m[0] > 0.0 {
        m[0]
    } else {
        m.iter().fold(0.0f64, |a, &x| a.max(x.abs()))
    }
}

/// The Givens–Kostinski test of a row-major Mueller matrix, with tolerance
/// `tol` relative to its scale (e.g. 1e-6). The zero matrix is valid.
pub fn givens_kostinski(m: &[f64; 16], tol: f64) -> Verdict {
    if m.iter().any(|x| !x.is_finite()) {
        return Verdict { failure: Some(Failure::NotFinite), margin: f64::NEG_INFINITY };
    }
    let s = scale(m);
    if s == 0.0 {
        return Verdict { failure: None, margin: 0.0 };
    }
    let mut a = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            a[i][j] = m[4 * i + j] / s;
        }
    }
    // N = G·Mᵀ·G·M: (Mᵀ·G·M)_ij = Σ_k g_k M_ki M_kj, then row i times g_i.
    let g = [1.0, -1.0, -1.0, -1.0];
    let mut n = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            n[i][j] = g[i] * (0..4).map(|k| g[k] * a[k][i] * a[k][j]).sum::<f64>();
        }
    }
    // Eigenvalues are judged on N's scale, ‖M‖² with M00 = 1 (≥ 1), both
    // their imaginary parts and which of them count as the largest: a
    // singular pure M (a polarizer) has N = 0, whose rounding-level
    // eigenvalues are as good as real and as good as equal.
    let size: f64 = a.iter().flatten().map(|x| x * x).sum();
    let ev = eigenvalues(n);
    let imag = ev.iter().fold(0.0f64, |x, &(_, im)| x.max(im.abs())) / size;
    if imag > tol {
        return Verdict { failure: Some(Failure::ComplexEigenvalues), margin: -imag };
    }
    let mut v = leading_vector(&n, &ev, tol * size);
    if v[0] < 0.0 {
        v = v.map(|x| -x);
    }
    let q = v[0] * v[0] - v[1] * v[1] - v[2] * v[2] - v[3] * v[3];
    let out0 = (0..4).map(|j| a[0][j] * v[j]).sum::<f64>();
    let margin = (-imag).min(q).min(out0);
    let failure = if q < -tol {
        Some(Failure::SpaceLike)
    } else if out0 < -tol {
        Some(Failure::NegativeIntensity)
    } else {
        None
    };
    Verdict { failure, margin }
}

/// Eigenvalues (re, im) of a real 4×4 matrix: reduction to Hessenberg form,
/// then explicitly double-shifted QR steps (Francis shifts from the trailing
/// 2×2 block) with deflation. Each step costs a few 4×4 products.
pub fn eigenvalues(a: M4) -> [(f64, f64); 4] {
    let mut h = hessenberg(a);
    let norm = h.iter().flatten().fold(0.0f64, |x, &y| x + y.abs()).max(f64::MIN_POSITIVE);
    let mut out = [(0.0, 0.0); 4];
    let (mut hi, mut its) = (3usize, 0u32);
    loop {
        // The active block is lo..=hi: find where the subdiagonal vanishes.
        let mut lo = hi;
        while lo > 0 {
            let s = h[lo - 1][lo - 1].abs() + h[lo][lo].abs();
            if h[lo][lo - 1].abs() <= f64::EPSILON * if s == 0.0 { norm } else { s } {
                h[lo][lo - 1] = 0.0;
                break;
            }
            lo -= 1;
        }
        if lo == hi {
            out[hi] = (h[hi][hi], 0.0);
            if hi == 0 {
                return out;
            }
            hi -= 1;
            its = 0;
            continue;
        }
        if lo + 1 == hi || its >= 100 {
            // A 2×2 block (or, never seen in practice, no convergence): its eigenvalues.
            let (p, q) = block_eigen(&h, hi);
            out[hi - 1] = p;
            out[hi] = q;
            if hi < 2 {
                return out;
            }
            hi -= 2;
            its = 0;
            continue;
        }
        its += 1;
        // Shifts: the trailing 2×2 block's trace and determinant (exceptional
        // ones every 10 steps break cycles).
        let (tr, det) = if its % 10 == 0 {
            let x = h[hi][hi - 1].abs() + h[hi - 1][hi - 2].abs();
            (1.5 * x, 0.5625 * x * x)
        } else {
            (h[hi - 1][hi - 1] + h[hi][hi], h[hi - 1][hi - 1] * h[hi][hi] - h[hi - 1][hi] * h[hi][hi - 1])
        };
        // On the block: P = H² − tr·H + det·I = Q·R, then H ← Qᵀ·H·Q.
        let n = hi - lo + 1;
        let mut b = [[0.0; 4]; 4];
        for i in 0..n {
            for j in 0..n {
                b[i][j] = h[lo + i][lo + j];
            }
        }
        let mut p = mul(&b, &b);
        for i in 0..n {
            for j in 0..n {
                p[i][j] -= tr * b[i][j];
            }
            p[i][i] += det;
        }
        let size = b.iter().flatten().fold(0.0f64, |x, &y| x.max(y.abs()));
        if p.iter().flatten().all(|x| x.abs() <= 1e-12 * size * size) {
            // The shifts' quadratic annihilates the block (a derogatory block,
            // e.g. two double eigenvalues): its eigenvalues are the quadratic's
            // roots, with the multiplicities that give the block's trace.
            let (r1, r2) = quadratic_roots(tr, det);
            let trace: f64 = (0..n).map(|i| b[i][i]).sum();
            let k1 = if r1.1 != 0.0 || r1.0 == r2.0 {
                n / 2
            } else {
                ((trace - n as f64 * r2.0) / (r1.0 - r2.0)).round().clamp(0.0, n as f64) as usize
            };
            for i in 0..n {
                // Complex roots come in conjugate pairs.
                out[lo + i] = if r1.1 != 0.0 {
                    [r1, r2][i % 2]
                } else if i < k1 {
                    r1
                } else {
                    r2
                };
            }
            if lo == 0 {
                return out;
            }
            hi = lo - 1;
            its = 0;
            continue;
        }
        let q = householder_q(p, n);
        let mut qt = [[0.0; 4]; 4];
        for i in 0..n {
            for j in 0..n {
                qt[i][j] = q[j][i];
            }
        }
        let b = mul(&mul(&qt, &b), &q);
        for i in 0..n {
            for j in 0..n {
                // Below the subdiagonal, only rounding remains: keep the form.
                h[lo + i][lo + j] = if i > j + 1 { 0.0 } else { b[i][j] };
            }
        }
    }
}

/// The eigenvalues of the 2×2 block ending at `hi`.
fn block_eigen(h: &M4, hi: usize) -> ((f64, f64), (f64, f64)) {
    let (a, b, c, d) = (h[hi - 1][hi - 1], h[hi - 1][hi], h[hi][hi - 1], h[hi][hi]);
    // The discriminant from the difference of the diagonal (no cancellation
    // of the trace's square against the determinant).
    let p = 0.5 * (a - d);
    roots(0.5 * (a + d), p * p + b * c, a * d - b * c)
}

/// The roots of x² − tr·x + det.
fn quadratic_roots(tr: f64, det: f64) -> ((f64, f64), (f64, f64)) {
    roots(0.5 * tr, 0.25 * tr * tr - det, det)
}

/// The roots m ± √disc of a monic quadratic with constant term `det`.
fn roots(m: f64, disc: f64, det: f64) -> ((f64, f64), (f64, f64)) {
    if disc >= 0.0 {
        // The root of larger magnitude first, the other from the determinant.
        let r = m + disc.sqrt().copysign(m);
        let other = if r != 0.0 { det / r } else { 0.0 };
        ((r, 0.0), (other, 0.0))
    } else {
        let w = (-disc).sqrt();
        ((m, w), (m, -w))
    }
}

/// Orthogonal reduction of `a` to upper Hessenberg form (Householder).
fn hessenberg(mut a: M4) -> M4 {
    for k in 0..2 {
        let x: Vec<f64> = (k + 1..4).map(|i| a[i][k]).collect();
        let alpha = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        if alpha == 0.0 {
            continue;
        }
        let mut v = x.clone();
        v[0] += x[0].signum() * alpha + if x[0] == 0.0 { alpha } else { 0.0 };
        let vv = v.iter().map(|t| t * t).sum::<f64>();
        if vv == 0.0 {
            continue;
        }
        // A ← (I − 2vvᵀ/vᵀv)·A·(I − 2vvᵀ/vᵀv) on rows/columns k+1..4.
        for j in 0..4 {
            let d: f64 = (0..v.len()).map(|t| v[t] * a[k + 1 + t][j]).sum::<f64>() * 2.0 / vv;
            for t in 0..v.len() {
                a[k + 1 + t][j] -= d * v[t];
            }
        }
        for i in 0..4 {
            let d: f64 = (0..v.len()).map(|t| a[i][k + 1 + t] * v[t]).sum::<f64>() * 2.0 / vv;
            for t in 0..v.len() {
                a[i][k + 1 + t] -= d * v[t];
            }
        }
    }
    a
}

/// The orthogonal factor Q of the QR decomposition of the leading n×n block.
fn householder_q(mut r: M4, n: usize) -> M4 {
    let mut q = [[0.0; 4]; 4];
    for i in 0..n {
        q[i][i] = 1.0;
    }
    for k in 0..n.saturating_sub(1) {
        let alpha = (k..n).map(|i| r[i][k] * r[i][k]).sum::<f64>().sqrt();
        if alpha == 0.0 {
            continue;
        }
        let mut v = [0.0; 4];
        for i in k..n {
            v[i] = r[i][k];
        }
        v[k] += if r[k][k] >= 0.0 { alpha } else { -alpha };
        let vv = (k..n).map(|i| v[i] * v[i]).sum::<f64>();
        for j in 0..n {
            let d = (k..n).map(|i| v[i] * r[i][j]).sum::<f64>() * 2.0 / vv;
            for i in k..n {
                r[i][j] -= d * v[i];
            }
            // Q ← Q·Hₖ.
            let e = (k..n).map(|i| q[j][i] * v[i]).sum::<f64>() * 2.0 / vv;
            for i in k..n {
                q[j][i] -= e * v[i];
            }
        }
    }
    q
}

/// The most time-like unit vector of the eigenspace of N's largest
/// eigenvalue σ1, taken as all eigenvalues within `width` of it: rounding
/// splits a multiple eigenvalue (a pure M in f32 has N = c·I only nearly),
/// and its eigenvectors are then directions picked by rounding, space-like
/// as often as not. With `B = G·N = Mᵀ·G·M` symmetric, that eigenspace is the
/// null space of `B − σ̄·G` (σ̄ the cluster's mean; N − σ̄·I = G·(B − σ̄·G)),
/// spanned by as many of its (orthonormal) eigenvectors, those of the
/// eigenvalues nearest zero; in an orthonormal basis, the most time-like
/// unit vector is the normalized projection of e0 (Sᵀ·G·S = 2·s0² − 1).
fn leading_vector(n: &M4, ev: &[(f64, f64); 4], width: f64) -> [f64; 4] {
    let sigma = ev.iter().fold(f64::NEG_INFINITY, |x, &(re, _)| x.max(re));
    let (count, sum) = ev.iter().filter(|&&(re, _)| sigma - re <= width).fold((0, 0.0), |(c, s), &(re, _)| (c + 1, s + re));
    if count == 4 {
        // The eigenspace is the whole space (a pure M): e0 itself.
        return [1.0, 0.0, 0.0, 0.0];
    }
    let mean = sum / count as f64;
    let g = [1.0, -1.0, -1.0, -1.0];
    let c: M4 = std::array::from_fn(|i| std::array::from_fn(|j| g[i] * (n[i][j] - if i == j { mean } else { 0.0 })));
    let (w, u) = symmetric_eigen(c);
    let mut order = [0, 1, 2, 3];
    order.sort_by(|&i, &j| w[i].abs().total_cmp(&w[j].abs()));
    let basis = &order[..count];
    let mut s = [0.0; 4];
    for &k in basis {
        for (i, x) in s.iter_mut().enumerate() {
            *x += u[0][k] * u[i][k];
        }
    }
    let len = s.iter().map(|x| x * x).sum::<f64>().sqrt();
    if len > 0.0 {
        s.map(|x| x / len)
    } else {
        // e0 is orthogonal to the eigenspace: all of it is equally space-like.
        std::array::from_fn(|i| u[i][basis[0]])
    }
}

// ----------------------------------------------------------------- Cloude

/// Complex number as (re, im).
type C = (f64, f64);

/// The Stokes transform A (s = A·(E ⊗ E*)), rows s0..s3; A/√2 is unitary.
const A: [[C; 4]; 4] = [
    [(1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (1.0, 0.0)],
    [(1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (-1.0, 0.0)],
    [(0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (0.0, 0.0)],
    [(0.0, 0.0), (0.0, 1.0), (0.0, -1.0), (0.0, 0.0)],
];

fn cmul(a: C, b: C) -> C {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

/// The coherency matrix H of M (Hermitian, trace 2·M00): with
/// `K = A⁻¹·M·A` (which is `J ⊗ J*` for a pure M), `H_(pq),(rs) = K_(pr),(qs)`,
/// so that a pure M has `H = vec(J)·vec(J)ᴴ`.
pub fn coherency(m: &[f64; 16]) -> [[C; 4]; 4] {
    // K = Aᴴ·M·A / 2.
    let mut k = [[(0.0, 0.0); 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            let mut s = (0.0, 0.0);
            for a in 0..4 {
                for b in 0..4 {
                    let ca = (A[a][i].0, -A[a][i].1);
                    let t = cmul(cmul(ca, (m[4 * a + b], 0.0)), A[b][j]);
                    s = (s.0 + t.0, s.1 + t.1);
                }
            }
            k[i][j] = (0.5 * s.0, 0.5 * s.1);
        }
    }
    let mut h = [[(0.0, 0.0); 4]; 4];
    for p in 0..2 {
        for q in 0..2 {
            for r in 0..2 {
                for s in 0..2 {
                    h[2 * p + q][2 * r + s] = k[2 * p + r][2 * q + s];
                }
            }
        }
    }
    h
}

/// The Mueller matrix of a coherency matrix (the inverse of `coherency`).
pub fn from_coherency(h: &[[C; 4]; 4]) -> [f64; 16] {
    let mut k = [[(0.0, 0.0); 4]; 4];
    for p in 0..2 {
        for q in 0..2 {
            for r in 0..2 {
                for s in 0..2 {
                    k[2 * p + r][2 * q + s] = h[2 * p + q][2 * r + s];
                }
            }
        }
    }
    // M = A·K·Aᴴ / 2 (real up to rounding).
    let mut m = [0.0; 16];
    for i in 0..4 {
        for j in 0..4 {
            let mut s = 0.0;
            for a in 0..4 {
                for b in 0..4 {
                    let cb = (A[j][b].0, -A[j][b].1);
                    s += cmul(cmul(A[i][a], k[a][b]), cb).0;
                }
            }
            m[4 * i + j] = 0.5 * s;
        }
    }
    m
}

/// The eigenvalues of the coherency matrix of M, ascending (each once).
pub fn coherency_eigenvalues(m: &[f64; 16]) -> [f64; 4] {
    let (mut w, _) = symmetric_eigen(embed(&coherency(m)));
    w.sort_by(f64::total_cmp);
    // The real embedding doubles each eigenvalue.
    [w[0], w[2], w[4], w[6]]
}

/// `[[Re H, −Im H], [Im H, Re H]]`: real symmetric with H's eigenvalues twice.
fn embed(h: &[[C; 4]; 4]) -> [[f64; 8]; 8] {
    let mut s = [[0.0; 8]; 8];
    for i in 0..4 {
        for j in 0..4 {
            // Symmetrize: rounding may leave H a hair from Hermitian.
            let re = 0.5 * (h[i][j].0 + h[j][i].0);
            let im = 0.5 * (h[i][j].1 - h[j][i].1);
            s[i][j] = re;
            s[i + 4][j + 4] = re;
            s[i + 4][j] = im;
            s[i][j + 4] = -im;
        }
    }
    s
}

/// Cloude's filter: M with its coherency matrix's negative eigenvalues set
/// to zero, the Frobenius-nearest non-negative sum of pure Mueller matrices.
pub fn cloude_filter(m: &[f64; 16]) -> [f64; 16] {
    let (w, v) = symmetric_eigen(embed(&coherency(m)));
    let mut s = [[0.0; 8]; 8];
    for k in 0..8 {
        let l = w[k].max(0.0);
        if l == 0.0 {
            continue;
        }
        for i in 0..8 {
            for j in 0..8 {
                s[i][j] += l * v[i][k] * v[j][k];
            }
        }
    }
    let mut h = [[(0.0, 0.0); 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            h[i][j] = (s[i][j], s[i + 4][j]);
        }
    }
    from_coherency(&h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn to16(m: M4) -> [f64; 16] {
        std::array::from_fn(|k| m[k / 4][k % 4])
    }

    /// LU with partial pivoting, to hide a spectrum by a similarity.
    struct Lu {
        a: M4,
        perm: [usize; 4],
    }

    impl Lu {
        fn new(mut a: M4) -> Lu {
            let mut perm = [0, 1, 2, 3];
            for k in 0..4 {
                let p = (k..4).max_by(|&i, &j| a[i][k].abs().total_cmp(&a[j][k].abs())).unwrap_or(k);
                a.swap(k, p);
                perm.swap(k, p);
                for i in k + 1..4 {
                    let f = a[i][k] / a[k][k];
                    a[i][k] = f;
                    for j in k + 1..4 {
                        a[i][j] -= f * a[k][j];
                    }
                }
            }
            Lu { a, perm }
        }

        fn solve(&self, b: [f64; 4]) -> [f64; 4] {
            let mut x = [0.0; 4];
            for i in 0..4 {
                x[i] = b[self.perm[i]] - (0..i).map(|j| self.a[i][j] * x[j]).sum::<f64>();
            }
            for i in (0..4).rev() {
                x[i] = (x[i] - (i + 1..4).map(|j| self.a[i][j] * x[j]).sum::<f64>()) / self.a[i][i];
            }
            x
        }
    }

    fn polarizer(angle: f64) -> [f64; 16] {
        to16(crate::polarimetry::linear_polarizer(angle))
    }

    fn retarder(angle: f64, delta: f64) -> [f64; 16] {
        to16(crate::polarimetry::retarder(angle, delta))
    }

    fn matmul(a: &[f64; 16], b: &[f64; 16]) -> [f64; 16] {
        std::array::from_fn(|k| (0..4).map(|t| a[4 * (k / 4) + t] * b[4 * t + k % 4]).sum())
    }

    #[test]
    fn eigenvalues_of_known_matrices() {
        // A rotation block (±i) and two real eigenvalues, hidden by a similarity.
        let d = [[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, -3.0]];
        let p = [[1.0, 2.0, 0.0, 1.0], [0.0, 1.0, 3.0, 0.0], [1.0, 0.0, 1.0, 2.0], [0.0, 1.0, 0.0, 1.0]];
        let lu = Lu::new(p);
        // P·D·P⁻¹, column by column.
        let pd = mul(&p, &d);
        let mut pinv = [[0.0; 4]; 4];
        for j in 0..4 {
            let mut e = [0.0; 4];
            e[j] = 1.0;
            let c = lu.solve(e);
            for i in 0..4 {
                pinv[i][j] = c[i];
            }
        }
        let mut ev = eigenvalues(mul(&pd, &pinv)).to_vec();
        ev.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let expect = [(-3.0, 0.0), (0.0, -1.0), (0.0, 1.0), (2.0, 0.0)];
        for (a, b) in ev.iter().zip(expect) {
            assert!((a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9, "{ev:?}");
        }
    }

    #[test]
    fn physical_optics_are_valid() {
        let id = to16([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]);
        let depol = to16([[0.3, 0.0, 0.0, 0.0], [0.0, 0.1, 0.0, 0.0], [0.0, 0.0, 0.1, 0.0], [0.0, 0.0, 0.0, 0.05]]);
        for m in [id, depol, polarizer(0.3), retarder(0.7, 1.2), matmul(&polarizer(0.2), &retarder(1.1, 0.5)), [0.0; 16]] {
            let v = givens_kostinski(&m, 1e-6);
            assert!(v.is_valid(), "{m:?}: {v:?}");
        }
    }

    #[test]
    fn unphysical_matrices_fail_and_say_why() {
        // Gains polarization beyond 1: s1 out > s0 out for s1 light.
        let over = to16([[1.0, 0.0, 0.0, 0.0], [0.0, 1.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]);
        assert_eq!(givens_kostinski(&over, 1e-6).failure, Some(Failure::SpaceLike));
        let negative = polarizer(0.1).map(|x| -x);
        assert!(!givens_kostinski(&negative, 1e-6).is_valid());
        let mut nan = polarizer(0.1);
        nan[5] = f64::NAN;
        assert_eq!(givens_kostinski(&nan, 1e-6).failure, Some(Failure::NotFinite));
        // Diattenuation above 1: m01 > m00.
        let mut d = [0.0; 16];
        (d[0], d[1], d[4], d[5]) = (1.0, 1.2, 1.2, 1.0);
        assert!(!givens_kostinski(&d, 1e-6).is_valid());
    }

    /// The Stokes frame rotated by `angle`.
    fn rotator(angle: f64) -> [f64; 16] {
        let (s, c) = (2.0 * angle).sin_cos();
        to16([[1.0, 0.0, 0.0, 0.0], [0.0, c, s, 0.0], [0.0, -s, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    }

    /// A linear diattenuator with amplitude transmittances `p` along `angle` and `q` across it.
    fn diattenuator(angle: f64, p: f64, q: f64) -> [f64; 16] {
        let (a, b, c) = (0.5 * (p * p + q * q), 0.5 * (p * p - q * q), p * q);
        let d = to16([[a, b, 0.0, 0.0], [b, a, 0.0, 0.0], [0.0, 0.0, c, 0.0], [0.0, 0.0, 0.0, c]]);
        matmul(&matmul(&rotator(-angle), &d), &rotator(angle))
    }

    /// A pure Mueller matrix from 10 numbers in [0, 1): a product of a rotator,
    /// diattenuators and retarders, from neutral to nearly a polarizer, with
    /// every factor and partial product passed through `round`.
    fn pure(x: &[f64; 10], round: fn(f64) -> f64) -> [f64; 16] {
        let t = std::f64::consts::TAU;
        let parts = [
            rotator(x[0] * t),
            diattenuator(x[1] * t, 0.1 + 0.9 * x[2], x[3]),
            retarder(x[4] * t, x[5] * t),
            diattenuator(x[6] * t, 1.0, x[7]),
            retarder(x[8] * t, x[9] * t),
        ]
        .map(|p| p.map(round));
        parts.iter().skip(1).fold(parts[0], |m, p| matmul(&m, p).map(round))
    }

    fn f32_rounding(v: f64) -> f64 {
        v as f32 as f64
    }

    // Rank one (an ideal polarizer in the chain, which random draws never
    // hit): N = 0, whose rounding-level eigenvalues are as good as equal.
    #[test]
    fn ideal_polarizer_chains_in_f32_pass_and_perturbed_ones_fail() {
        for k in 0..400 {
            let x: [f64; 10] = std::array::from_fn(|i| ((k * 7 + i * 13) as f64 * 0.618034).fract());
            let m = matmul(&pure(&x, |v| v), &diattenuator(x[3] * 6.0, 1.0, 0.0)).map(f32_rounding);
            assert!(givens_kostinski(&m, 1e-6).is_valid(), "{k}: {m:?}: {:?}", givens_kostinski(&m, 1e-6));
            let mut low = m;
            low[0] *= 1.0 - 1e-4;
            assert!(!givens_kostinski(&low, 1e-6).is_valid(), "{k}: {low:?}");
        }
    }

    // What the f32 test below relies on: the generator's matrices are pure.
    #[test]
    fn the_generated_matrices_have_rank_one_coherency() {
        for x in [[0.1, 0.2, 0.9, 0.3, 0.4, 0.1, 0.7, 0.05, 0.3, 0.6], [0.5; 10], [0.9, 0.5, 0.2, 0.99, 0.1, 0.5, 0.4, 1e-3, 0.8, 0.25]] {
            let w = coherency_eigenvalues(&pure(&x, |v| v));
            assert!(w[..3].iter().all(|v| v.abs() < 1e-12 * w[3]), "{w:?}");
        }
    }

    #[test]
    fn coherency_is_an_isometry_and_pure_matrices_have_rank_one() {
        let m = matmul(&polarizer(0.4), &retarder(0.2, 0.9));
        let back = from_coherency(&coherency(&m));
        assert!(m.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-12));
        let h = coherency(&m);
        let fro_h: f64 = h.iter().flatten().map(|c| c.0 * c.0 + c.1 * c.1).sum();
        let fro_m: f64 = m.iter().map(|x| x * x).sum();
        assert!((fro_h - fro_m).abs() < 1e-12);
        let w = coherency_eigenvalues(&m);
        assert!(w[..3].iter().all(|x| x.abs() < 1e-12) && (w[3] - 2.0 * m[0]).abs() < 1e-12, "{w:?}");
    }

    proptest! {
        // Mixtures of pure matrices are realizable: the filter leaves them.
        #[test]
        fn the_filter_keeps_realizable_matrices(a in 0.0..3.2f64, b in 0.0..3.2f64, d in 0.0..3.2f64, w in 0.0..1.0f64) {
            let m1 = matmul(&polarizer(a), &retarder(b, d));
            let m2 = retarder(a + b, d * 0.5);
            let m: [f64; 16] = std::array::from_fn(|k| w * m1[k] + (1.0 - w) * 0.3 * m2[k]);
            let f = cloude_filter(&m);
            prop_assert!(m.iter().zip(&f).all(|(x, y)| (x - y).abs() < 1e-9));
            prop_assert!(givens_kostinski(&m, 1e-6).is_valid());
        }

        // The filter's output is realizable and passes the criterion.
        #[test]
        fn filtered_matrices_are_valid(e in proptest::array::uniform16(-1.0..1.0f64)) {
            let mut m = e;
            m[0] = 1.0 + e[0].abs();
            let f = cloude_filter(&m);
            prop_assert!(coherency_eigenvalues(&f)[0] > -1e-9);
            let v = givens_kostinski(&f, 1e-6);
            prop_assert!(v.is_valid(), "{:?} -> {:?}: {:?}", m, f, v);
        }
    }

    proptest! {
        // A leading eigenvector picked by rounding fails about 4 % of these:
        // enough cases that such a test cannot pass.
        #![proptest_config(ProptestConfig::with_cases(4096))]

        // Pure matrices lie on the boundary of the physical set (N = c·I);
        // stored in f32 (as a table holds them) they are off it by ~1e-7 of
        // M00, out as often as in, and N's eigenvectors are directions picked
        // by rounding: within the tolerance every one passes, while lowering M00 by 1e-4 (light would leave more
        // than fully polarized) is caught. (Composed in f32, a chain whose
        // M00 is a small difference of large terms is off by far more than
        // 1e-6 of M00, beyond any tolerance this test could claim.)
        #[test]
        fn pure_matrices_in_f32_pass_and_perturbed_ones_fail(x in proptest::array::uniform10(0.0..1.0f64)) {
            let m = pure(&x, |v| v).map(f32_rounding);
            let v = givens_kostinski(&m, 1e-6);
            prop_assert!(v.is_valid(), "{:?}: {:?}", m, v);
            let mut low = m;
            low[0] *= 1.0 - 1e-4;
            prop_assert!(!givens_kostinski(&low, 1e-6).is_valid(), "{:?}", low);
        }
    }
}
