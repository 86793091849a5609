//! Mueller polarimetry of the acquisition rig (paper §3, Eq. 2–4):
//! light → linear polarizer at 0° → QWP at θ → sample → QWP at θ' = 5θ →
//! linear polarizer at 0° → camera. Each retarder setting k gives one
//! intensity `f_k = a_kᵀ M p_k` (a_k: first row of the camera optics, p_k: the
//! Stokes vector leaving the light optics), linear in the 16 entries of M.
//! The per-pixel least-squares solution uses the pseudo-inverse of the
//! K × 16 design matrix, computed once (Jacobi eigen-decomposition of DᵀD).

use crate::linalg::{spd_inverse, symmetric_eigen};
use crate::mueller::{mul, Mueller};

/// Ideal linear polarizer with its transmission axis at `angle` (radians).
pub fn linear_polarizer(angle: f64) -> Mueller {
    let (s, c) = (2.0 * angle).sin_cos();
    let h = 0.5;
    [[h, h * c, h * s, 0.0], [h * c, h * c * c, h * c * s, 0.0], [h * s, h * c * s, h * s * s, 0.0], [0.0, 0.0, 0.0, 0.0]]
}

/// Linear retarder with its fast axis at `angle` and retardance `delta`
/// (π/2: the quarter-wave plate of paper Eq. 2).
pub fn retarder(angle: f64, delta: f64) -> Mueller {
    let (s, c) = (2.0 * angle).sin_cos();
    let (sd, cd) = delta.sin_cos();
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, c * c + s * s * cd, c * s * (1.0 - cd), -s * sd],
        [0.0, c * s * (1.0 - cd), s * s + c * c * cd, c * sd],
        [0.0, s * sd, -c * sd, cd],
    ]
}

/// The rig's optics at one retarder setting.
#[derive(Debug, Clone, Copy)]
pub struct Setting {
    /// Stokes vector of the light after polarizer and QWP (unit unpolarized input).
    pub p: [f64; 4],
    /// First row of the camera-side optics (QWP then polarizer).
    pub a: [f64; 4],
}

impl Setting {
    /// The light- and camera-side optics of the dual-rotating-retarder rig at light QWP angle `theta` (camera QWP at `ratio`·`theta`) with the given retardances.
    pub fn dual_rotating(theta: f64, ratio: f64, delta_light: f64, delta_camera: f64) -> Setting {
        let gen = mul(&retarder(theta, delta_light), &linear_polarizer(0.0));
        let ana = mul(&linear_polarizer(0.0), &retarder(ratio * theta, delta_camera));
        Setting { p: std::array::from_fn(|i| gen[i][0]), a: ana[0] }
    }

    /// The design row: coefficients of the 16 entries of M (row-major) in f.
    pub fn row(&self) -> [f64; 16] {
        std::array::from_fn(|e| self.a[e / 4] * self.p[e % 4])
    }

    /// The intensity this setting records for a sample with Mueller matrix `m`.
    pub fn intensity(&self, m: &Mueller) -> f64 {
        (0..4).map(|i| self.a[i] * (0..4).map(|j| m[i][j] * self.p[j]).sum::<f64>()).sum()
    }
}

/// The least-squares reconstruction for a fixed set of settings.
#[derive(Debug, Clone)]
pub struct Design {
    rows: Vec<[f64; 16]>,
    /// 16 × K pseudo-inverse, row-major.
    pinv: Vec<f64>,
    /// Singular values, descending.
    pub singular_values: [f64; 16],
    /// Rank of the design matrix (16 when every entry of M is determined).
    pub rank: usize,
}

/// Singular values below this fraction of the largest count as zero. They
/// come from the eigenvalues of DᵀD, so an exact zero reads as ~√ε·σ_max.
pub(crate) const RANK_TOLERANCE: f64 = 1e-6;

impl Design {
    /// The least-squares solver of `settings` (plain least squares).
    pub fn new(settings: &[Setting]) -> Design {
        Design::from_rows(settings.iter().map(Setting::row).collect(), RANK_TOLERANCE)
    }

    /// A least-squares solver for `rows · m = f` (any K ≥ 1). Singular
    /// directions with σ < `rcond`·σ_max are left out of the solution
    /// (truncated SVD, minimum norm): `rank` counts the kept ones.
    pub fn from_rows(rows: Vec<[f64; 16]>, rcond: f64) -> Design {
        let k = rows.len();
        let mut ata = [[0.0f64; 16]; 16];
        for r in &rows {
            for i in 0..16 {
                for j in 0..16 {
                    ata[i][j] += r[i] * r[j];
                }
            }
        }
        let (eig, vecs) = symmetric_eigen(ata);
        let mut order: Vec<usize> = (0..16).collect();
        order.sort_by(|&x, &y| eig[y].partial_cmp(&eig[x]).unwrap());
        let sv: [f64; 16] = std::array::from_fn(|i| eig[order[i]].max(0.0).sqrt());
        let rank = sv.iter().filter(|&&s| s > rcond.max(RANK_TOLERANCE) * sv[0]).count();
        // pinv = V Σ⁻² Vᵀ Dᵀ over the kept singular vectors.
        let mut inv = [[0.0f64; 16]; 16];
        for &o in order.iter().take(rank) {
            let w = 1.0 / eig[o];
            for i in 0..16 {
                for j in 0..16 {
                    inv[i][j] += vecs[i][o] * vecs[j][o] * w;
                }
            }
        }
        let mut pinv = vec![0.0; 16 * k];
        for e in 0..16 {
            for (c, r) in rows.iter().enumerate() {
                pinv[e * k + c] = (0..16).map(|j| inv[e][j] * r[j]).sum();
            }
        }
        Design { rows, pinv, singular_values: sv, rank }
    }

    /// Number of retarder settings K.
    pub fn settings(&self) -> usize {
        self.rows.len()
    }

    /// σ_max / σ_min (∞ when rank-deficient).
    pub fn condition(&self) -> f64 {
        if self.rank < 16 {
            f64::INFINITY
        } else {
            self.singular_values[0] / self.singular_values[15]
        }
    }

    /// Least-squares M (row-major) from the K intensities of one pixel.
    pub fn solve(&self, f: &[f32]) -> [f64; 16] {
        let k = self.rows.len();
        std::array::from_fn(|e| (0..k).map(|c| self.pinv[e * k + c] * f[c] as f64).sum())
    }

    /// Per pixel, M from `f` (pixels × K, pixel-major) into `out` (pixels × 16).
    pub fn solve_many(&self, f: &[f32], out: &mut [f32]) {
        solve_pixels(self.rows.len(), f, out, |fi| self.solve(fi));
    }

    /// Weighted least squares at one pixel: M (row-major) minimizing
    /// Σ w_k (f_k − d_k·m)², with w_k the inverse variance of intensity k (0
    /// leaves it out), and each entry's variance: the diagonal of the
    /// covariance (DᵀWD)⁻¹, or with `frames` (C_outᵀ then C_inᵀ, 4 × 4
    /// row-major each) that of the entries of C_outᵀ·M·C_inᵀ (Eq. 6), whose
    /// vec is T·vec(M) with T[4i+j][4k+l] = C_outᵀ[i][k]·C_inᵀ[l][j].
    /// `None` where the weighted settings do not determine M.
    pub fn solve_weighted(&self, f: &[f32], w: &[f64], frames: Option<&[f64]>) -> Option<([f64; 16], [f64; 16])> {
        let mut normal = [[0.0f64; 16]; 16];
        let mut rhs = [0.0f64; 16];
        for ((r, &fk), &wk) in self.rows.iter().zip(f).zip(w) {
            if wk == 0.0 {
                continue;
            }
            for i in 0..16 {
                let wr = wk * r[i];
                rhs[i] += wr * fk as f64;
                for j in 0..=i {
                    normal[i][j] += wr * r[j];
                }
            }
        }
        for i in 0..16 {
            for j in 0..i {
                normal[j][i] = normal[i][j];
            }
        }
        let cov = spd_inverse(&normal, 1e-12)?;
        let m = std::array::from_fn(|i| (0..16).map(|j| cov[i][j] * rhs[j]).sum());
        let var = match frames {
            None => std::array::from_fn(|i| cov[i][i]),
            Some(t) => {
                let (ro, ri) = (&t[..16], &t[16..32]);
                let tm: [[f64; 16]; 16] =
                    std::array::from_fn(|a| std::array::from_fn(|c| ro[(a / 4) * 4 + c / 4] * ri[(c % 4) * 4 + a % 4]));
                std::array::from_fn(|a| {
                    let row = &tm[a];
                    (0..16).filter(|&b| row[b] != 0.0).map(|b| row[b] * (0..16).map(|c| cov[b][c] * row[c]).sum::<f64>()).sum()
                })
            }
        };
        Some((m, var))
    }

    /// `solve_weighted` per pixel, in parallel: `f` (pixels × K), `w` (pixels
    /// × K), `frames` (pixels × 32, or none) into `m` and `var` (pixels × 16
    /// each; NaN where the pixel's weighted settings do not determine M).
    pub fn solve_weighted_many(&self, f: &[f32], w: &[f64], frames: Option<&[f64]>, m: &mut [f32], var: &mut [f32]) {
        use rayon::prelude::*;
        let k = self.rows.len();
        m.par_chunks_mut(16).zip(var.par_chunks_mut(16)).enumerate().for_each(|(p, (mo, vo))| {
            let fr = frames.map(|t| &t[32 * p..32 * (p + 1)]);
            match self.solve_weighted(&f[k * p..k * (p + 1)], &w[k * p..k * (p + 1)], fr) {
                Some((sol, v)) => {
                    for e in 0..16 {
                        mo[e] = sol[e] as f32;
                        vo[e] = v[e] as f32;
                    }
                }
                None => {
                    mo.fill(f32::NAN);
                    vo.fill(f32::NAN);
                }
            }
        });
    }
}

/// Applies a per-pixel solver in parallel: `f` holds K values per pixel,
/// `out` 16.
pub fn solve_pixels(k: usize, f: &[f32], out: &mut [f32], solve: impl Fn(&[f32]) -> [f64; 16] + Sync) {
    use rayon::prelude::*;
    out.par_chunks_mut(16).zip(f.par_chunks(k)).for_each(|(o, fi)| {
        for (o, m) in o.iter_mut().zip(solve(fi)) {
            *o = m as f32;
        }
    });
}

/// Azzam's Fourier method for the dual-rotating-retarder polarimeter
/// (Azzam 1978): with θ' = 5θ the intensity is a Fourier series in 2θ with 12
/// harmonics; its 25 coefficients, estimated by discrete Fourier sums that
/// assume uniformly spaced angles on [0, π), determine M linearly.
#[derive(Debug, Clone)]
pub struct Azzam {
    /// Fourier coefficients (a0, a1, b1, …, a12, b12) → M, as a solver.
    coefficients_to_m: Design,
}

pub(crate) const AZZAM_HARMONICS: usize = 12;

impl Azzam {
    /// Azzam's method for camera angles `ratio`·θ and the given retardances.
    pub fn new(ratio: f64, delta_light: f64, delta_camera: f64) -> Azzam {
        // The exact map from M to the coefficients, by Fourier sums over
        // enough uniform samples that they are exact for degree 12.
        let n = 64;
        let settings: Vec<Setting> =
            uniform_angles(n).into_iter().map(|t| Setting::dual_rotating(t, ratio, delta_light, delta_camera)).collect();
        let thetas = uniform_angles(n);
        let mut c = vec![[0.0f64; 16]; 2 * AZZAM_HARMONICS + 1];
        for (s, &t) in settings.iter().zip(&thetas) {
            let row = s.row();
            for (h, w) in fourier_weights(t, n).into_iter().enumerate() {
                for e in 0..16 {
                    c[h][e] += w * row[e];
                }
            }
        }
        Azzam { coefficients_to_m: Design::from_rows(c, RANK_TOLERANCE) }
    }

    /// M from intensities at `thetas` (taken as uniformly spaced on [0, π)).
    pub fn solve(&self, thetas: &[f64], f: &[f32]) -> [f64; 16] {
        let k = thetas.len();
        let mut coef = [0f32; 2 * AZZAM_HARMONICS + 1];
        for (&t, &fk) in thetas.iter().zip(f) {
            for (h, w) in fourier_weights(t, k).into_iter().enumerate() {
                coef[h] += (w * fk as f64) as f32;
            }
        }
        self.coefficients_to_m.solve(&coef)
    }
}

/// Weights of one sample in the discrete Fourier sums of K uniform samples:
/// a0 = Σf/K, a_n = 2Σf·cos(2nθ)/K, b_n = 2Σf·sin(2nθ)/K.
fn fourier_weights(theta: f64, k: usize) -> [f64; 2 * AZZAM_HARMONICS + 1] {
    let mut w = [0.0; 2 * AZZAM_HARMONICS + 1];
    w[0] = 1.0 / k as f64;
    for n in 1..=AZZAM_HARMONICS {
        let (s, c) = (2.0 * n as f64 * theta).sin_cos();
        w[2 * n - 1] = 2.0 * c / k as f64;
        w[2 * n] = 2.0 * s / k as f64;
    }
    w
}

/// K retarder angles uniformly on [0, π).
pub fn uniform_angles(k: usize) -> Vec<f64> {
    (0..k).map(|i| std::f64::consts::PI * i as f64 / k as f64).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn design(k: usize) -> Design {
        let s: Vec<Setting> = uniform_angles(k)
            .into_iter()
            .map(|t| Setting::dual_rotating(t, 5.0, std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2))
            .collect();
        Design::new(&s)
    }

    #[test]
    fn condition_and_rank_match_the_spec() {
        // K = 36 on [0, π) has condition ≈ 13.0; K = 16, 20, 21 are
        // rank-deficient (rank 14, 12, 14).
        let d = design(36);
        assert_eq!(d.rank, 16);
        assert!((d.condition() - 13.0).abs() < 0.1, "{}", d.condition());
        for (k, r) in [(16, 14), (20, 12), (21, 14)] {
            assert_eq!(design(k).rank, r, "K = {k}: {:?}", design(k).singular_values);
        }
    }

    #[test]
    fn reconstructs_a_matrix_exactly() {
        let d = design(36);
        let m = mul(&retarder(0.3, 1.1), &linear_polarizer(0.7));
        let settings: Vec<Setting> = uniform_angles(36)
            .into_iter()
            .map(|t| Setting::dual_rotating(t, 5.0, std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2))
            .collect();
        let f: Vec<f32> = settings.iter().map(|s| s.intensity(&m) as f32).collect();
        let r = d.solve(&f);
        for e in 0..16 {
            assert!((r[e] - m[e / 4][e % 4]).abs() < 1e-5, "entry {e}");
        }
    }

    #[test]
    fn weighted_least_squares_is_exact_on_exact_data_and_its_variance_is_the_covariance() {
        let d = design(36);
        let m = mul(&retarder(0.3, 1.1), &linear_polarizer(0.7));
        let f: Vec<f32> = d.rows.iter().map(|r| (0..16).map(|e| r[e] * m[e / 4][e % 4]).sum::<f64>() as f32).collect();
        // Weights from 0.5 to 2, and two intensities left out.
        let mut w: Vec<f64> = (0..36).map(|k| 0.5 + 1.5 * ((k * 7) % 36) as f64 / 35.0).collect();
        w[3] = 0.0;
        w[20] = 0.0;
        let (sol, var) = d.solve_weighted(&f, &w, None).unwrap();
        let cov = covariance(&d, &w);
        for e in 0..16 {
            assert!((sol[e] - m[e / 4][e % 4]).abs() < 1e-5, "entry {e}");
            assert!((var[e] - cov[e][e]).abs() < 1e-9 * cov[e][e], "entry {e}");
        }
        // Equal weights: the covariance is (DᵀD)⁻¹ = pinv·pinvᵀ.
        let (_, v1) = d.solve_weighted(&f, &[1.0; 36], None).unwrap();
        for e in 0..16 {
            let want: f64 = (0..36).map(|c| d.pinv[e * 36 + c].powi(2)).sum();
            assert!((v1[e] - want).abs() < 1e-10 * want, "entry {e}: {} vs {want}", v1[e]);
        }
        // In rotated frames: an entry of Ro·M·Ri is g·vec(M), so its variance is gᵀ·cov·g.
        let rot = |t: f64| [1.0, 0.0, 0.0, 0.0, 0.0, t.cos(), t.sin(), 0.0, 0.0, -t.sin(), t.cos(), 0.0, 0.0, 0.0, 0.0, 1.0];
        let frames: Vec<f64> = rot(0.7).into_iter().chain(rot(-1.9)).collect();
        let (_, vr) = d.solve_weighted(&f, &w, Some(&frames)).unwrap();
        let (ro, ri) = (&frames[..16], &frames[16..]);
        for i in 0..4 {
            for j in 0..4 {
                // g[4k+l] = Ro[i][k]·Ri[l][j]
                let g: [f64; 16] = std::array::from_fn(|c| ro[i * 4 + c / 4] * ri[(c % 4) * 4 + j]);
                let mut want = 0.0;
                for (b, &gb) in g.iter().enumerate() {
                    for (c, &gc) in g.iter().enumerate() {
                        want += gb * gc * cov[b][c];
                    }
                }
                assert!((vr[4 * i + j] - want).abs() < 1e-9 * want.abs().max(1e-12), "({i}, {j})");
            }
        }
        assert!(d.solve_weighted(&f, &[0.0; 36], None).is_none(), "nothing weighted: not determined");
    }

    /// (DᵀWD)⁻¹ by the Jacobi eigen-decomposition: an independent route.
    fn covariance(d: &Design, w: &[f64]) -> [[f64; 16]; 16] {
        let mut n = [[0.0; 16]; 16];
        for (r, &wk) in d.rows.iter().zip(w) {
            for i in 0..16 {
                for j in 0..16 {
                    n[i][j] += wk * r[i] * r[j];
                }
            }
        }
        let (e, v) = symmetric_eigen(n);
        std::array::from_fn(|i| std::array::from_fn(|j| (0..16).map(|k| v[i][k] * v[j][k] / e[k]).sum()))
    }

    #[test]
    fn azzam_is_exact_with_enough_uniform_samples() {
        let az = Azzam::new(5.0, std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
        assert_eq!(az.coefficients_to_m.rank, 16);
        let m = mul(&retarder(1.3, 0.4), &linear_polarizer(-0.2));
        for k in [25, 36] {
            let t = uniform_angles(k);
            let f: Vec<f32> = t
                .iter()
                .map(|&x| Setting::dual_rotating(x, 5.0, std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2).intensity(&m) as f32)
                .collect();
            let r = az.solve(&t, &f);
            for e in 0..16 {
                assert!((r[e] - m[e / 4][e % 4]).abs() < 1e-5, "K = {k}, entry {e}");
            }
        }
    }

    #[test]
    fn optics_behave() {
        // Malus: two polarizers at 0 and φ transmit cos²φ / 2 of unpolarized light.
        let m = mul(&linear_polarizer(0.4), &linear_polarizer(0.0));
        assert!((m[0][0] - 0.5 * 0.4f64.cos().powi(2)).abs() < 1e-12);
        // A QWP at 45° turns horizontal light circular.
        let q = retarder(std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_2);
        let s: Vec<f64> = (0..4).map(|i| q[i][0] + q[i][1]).collect();
        assert!((s[3].abs() - 1.0).abs() < 1e-12 && s[1].abs() < 1e-12, "{s:?}");
    }
}
