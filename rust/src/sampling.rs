//! The importance-sampling proxy: with probability 0.1 a
//! cosine-weighted direction, otherwise the mirror direction about a GGX
//! visible normal (Heitz 2018, as Mitsuba's `MicrofacetDistribution`).
//! The warps follow Mitsuba's so that the same random numbers give the same
//! direction as the built-in `measured_polarized`. `Proxy::fit` chooses the
//! roughness and the lobe weight from the table instead.
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use crate::table::Table;
use glam::DVec3;
use std::f64::consts::{FRAC_1_PI, PI};

/// Probability of the cosine lobe (the reference's COSINE_HEMISPHERE_PDF_WEIGHT).
pub const COSINE_WEIGHT: f32 = 0.1;

/// Shirley–Chiu concentric square-to-disk map (Dave Cline's branch-free form).
pub fn square_to_disk_concentric(u: [f64; 2]) -> (f64, f64) {
    let x = 2.0 * u[0] - 1.0;
    let y = 2.0 * u[1] - 1.0;
    if x == 0.0 && y == 0.0 {
        return (0.0, 0.0);
    }
    let (r, phi) = if x.abs() < y.abs() { (y, 0.5 * PI - 0.25 * PI * x / y) } else { (x, 0.25 * PI * y / x) };
    let (s, c) = phi.sin_cos();
    (r * c, r * s)
}

/// Mitsuba's cosine-weighted hemisphere warp (concentric disk, then lifted).
pub fn square_to_cosine_hemisphere(u: [f64; 2]) -> DVec3 {
    let (x, y) = square_to_disk_concentric(u);
    DVec3::new(x, y, (1.0 - x * x - y * y).max(0.0).sqrt())
}

/// Isotropic GGX with visible-normal sampling.
#[derive(Debug, Clone, Copy)]
pub struct Ggx {
    /// The roughness.
    pub alpha: f64,
}

/// D(m)·cosθm below this counts as 0 (no overflow at grazing normals).
pub const PBRDF_GGX_D_MIN: f64 = 1e-20;
/// sin²θ of the stretched direction below which its azimuth is taken as 0
/// (2·f32::EPSILON, Mitsuba's threshold).
pub const PBRDF_VNDF_STRAIGHT_SIN2: f64 = 2.384185791015625e-7;
/// The floor of the VNDF slope's denominator on the disk's rim.
pub const PBRDF_VNDF_NORM_MIN: f64 = 1e-30;

impl Ggx {
    /// Normal distribution D(m).
    pub fn d(&self, m: DVec3) -> f64 {
        let a2 = self.alpha * self.alpha;
        let k = (m.x * m.x + m.y * m.y) / a2 + m.z * m.z;
        let d = 1.0 / (PI * a2 * k * k);
        if d * m.z > PBRDF_GGX_D_MIN {
            d
        } else {
            0.0
        }
    }

    /// Smith's masking G1(v, m).
    pub fn g1(&self, v: DVec3, m: DVec3) -> f64 {
        if v.dot(m) * v.z <= 0.0 {
            return 0.0;
        }
        let xy = self.alpha * self.alpha * (v.x * v.x + v.y * v.y);
        if xy == 0.0 {
            return 1.0;
        }
        2.0 / (1.0 + (1.0 + xy / (v.z * v.z)).sqrt())
    }

    /// Density of visible normals D_wi(m) = G1(wi, m)·|wi·m|·D(m)/cosθi.
    pub fn pdf_visible(&self, wi: DVec3, m: DVec3) -> f64 {
        self.d(m) * self.g1(wi, m) * wi.dot(m).abs() / wi.z
    }

    /// A visible normal for `wi` (Heitz 2018) from `u` in [0, 1)²: Mitsuba's VNDF sampling, in f64.
    pub fn sample_visible(&self, wi: DVec3, u: [f64; 2]) -> DVec3 {
        let a = self.alpha;
        // Stretch, sample the unit-roughness slope, rotate back, unstretch.
        let wp = DVec3::new(a * wi.x, a * wi.y, wi.z).normalize();
        let sin2 = wp.x * wp.x + wp.y * wp.y;
        let (sin_phi, cos_phi) = if sin2 <= PBRDF_VNDF_STRAIGHT_SIN2 {
            (0.0, 1.0)
        } else {
            let inv = 1.0 / sin2.sqrt();
            ((wp.y * inv).clamp(-1.0, 1.0), (wp.x * inv).clamp(-1.0, 1.0))
        };
        let cos_t = wp.z;
        let (px, py) = square_to_disk_concentric(u);
        let s = 0.5 * (1.0 + cos_t);
        let py = (1.0 - s) * (1.0 - px * px).max(0.0).sqrt() + s * py;
        let pz = (1.0 - px * px - py * py).max(0.0).sqrt();
        let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
        // On the disk's rim at normal incidence the slope is infinite: keep it
        // finite (a horizontal normal, whose reflection then has pdf 0).
        let norm = 1.0 / (sin_t * py + cos_t * pz).max(PBRDF_VNDF_NORM_MIN);
        let (sx, sy) = ((cos_t * py - sin_t * pz) * norm, px * norm);
        let (sx, sy) = ((cos_phi * sx - sin_phi * sy) * a, (sin_phi * sx + cos_phi * sy) * a);
        DVec3::new(-sx, -sy, 1.0).normalize()
    }
}

/// The mixture proxy. Directions are in the local frame (normal = +z).
#[derive(Debug, Clone, Copy)]
pub struct Proxy {
    /// The GGX lobe.
    pub ggx: Ggx,
    /// Probability of the cosine lobe (compared in f32 against the sample,
    /// as the reference does).
    pub cosine_weight: f32,
}

/// Bounds of a fitted cosine weight: neither lobe is ever left out, so that
/// the proxy covers the whole hemisphere and the table's peak.
const FIT_COSINE_WEIGHT: (f32, f32) = (0.05, 0.95);
const FIT_ALPHA: (f64, f64) = (2e-3, 1.0);

impl Proxy {
    /// The reference's proxy: cosine weight 0.1, GGX roughness `alpha`.
    pub fn new(alpha: f64) -> Proxy {
        Proxy { ggx: Ggx { alpha }, cosine_weight: COSINE_WEIGHT }
    }

    /// Fits the proxy to the table's intensity: M00 near θd = 0 (averaged
    /// over bands) as `c + s·D_α(θh)`, by least squares of the relative error
    /// in (c, s) for each α of a log-spaced grid. Leaving out microfacet theory's 1/(4 cosθi cosθo)
    /// makes α err towards a broader lobe, the safe side for variance. The
    /// GGX weight is the lobe's share of the reflectance at normal incidence.
    /// Reads a coarse subset of the nodes (≤ 16 φd × the θd ≤ 0.2 rad nodes ×
    /// θh ≤ 1.2 rad), so it touches a small part of a mapped table.
    pub fn fit(table: &Table) -> crate::error::Result<Proxy> {
        let (np, nd, nh) = (table.phi_d.len(), table.theta_d.len(), table.theta_h.len());
        let mut samples = Vec::new();
        let nd_fit = table.theta_d.values().iter().take_while(|&&t| t <= 0.2).count().clamp(1, nd);
        for p in (0..np).step_by(np.div_ceil(16)) {
            for d in 0..nd_fit {
                for h in 0..nh {
                    let th = table.theta_h.values()[h];
                    let m = table.node_m00(p, d, h)? as f64;
                    if th <= 1.2 && m.is_finite() {
                        samples.push((th.cos(), m.max(0.0)));
                    }
                }
            }
        }
        let d_ggx = |cos_h: f64, a: f64| {
            let a2 = a * a;
            let k = cos_h * cos_h * (a2 - 1.0) + 1.0;
            a2 / (PI * k * k)
        };
        // Relative errors, so that the diffuse floor counts as much as the peak.
        let floor = 1e-3 * samples.iter().map(|s| s.1).fold(0.0, f64::max);
        let steps = 96;
        let mut best = (f64::INFINITY, 0.1, 0.0, 0.0);
        for i in 0..steps {
            let a = FIT_ALPHA.0 * (FIT_ALPHA.1 / FIT_ALPHA.0).powf(i as f64 / (steps - 1) as f64);
            let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
            for &(ch, m) in &samples {
                let (x, w) = (d_ggx(ch, a), 1.0 / (m * m + floor * floor));
                n += w;
                sx += w * x;
                sy += w * m;
                sxx += w * x * x;
                sxy += w * x * m;
                syy += w * m * m;
            }
            if n == 0.0 {
                break;
            }
            // Weighted least squares of y ≈ c + s·x with c, s ≥ 0.
            let det = n * sxx - sx * sx;
            let (mut c, mut s) = if det > 0.0 { ((sy * sxx - sx * sxy) / det, (n * sxy - sx * sy) / det) } else { (sy / n, 0.0) };
            if s < 0.0 {
                (c, s) = (sy / n, 0.0);
            } else if c < 0.0 {
                (c, s) = (0.0, if sxx > 0.0 { sxy / sxx } else { 0.0 });
            }
            let sse = syy - 2.0 * c * sy - 2.0 * s * sxy + c * c * n + 2.0 * c * s * sx + s * s * sxx;
            if sse < best.0 {
                best = (sse, a, c, s);
            }
        }
        let (_, alpha, c, s) = best;
        // Rounded to f32, the precision the C ABI reports it in (the JIT path uses that value).
        let alpha = alpha as f32 as f64;
        // Reflectance of s·D at normal incidence: wo at 2θh, dωo = 4 cosθh dωh.
        let n = 2048;
        let spec: f64 = (0..n)
            .map(|k| {
                let th = (k as f64 + 0.5) / n as f64 * std::f64::consts::FRAC_PI_4;
                d_ggx(th.cos(), alpha) * (2.0 * th).cos() * 4.0 * th.cos() * 2.0 * PI * th.sin()
            })
            .sum::<f64>()
            * std::f64::consts::FRAC_PI_4
            / n as f64
            * s;
        let diffuse = PI * c;
        let w = if spec + diffuse > 0.0 { diffuse / (spec + diffuse) } else { 1.0 };
        let cosine_weight = (w as f32).clamp(FIT_COSINE_WEIGHT.0, FIT_COSINE_WEIGHT.1);
        Ok(Proxy { ggx: Ggx { alpha }, cosine_weight })
    }

    /// A direction for `wi`; may lie below the horizon (then its pdf is 0).
    pub fn sample(&self, wi: DVec3, s1: f32, s2: [f32; 2]) -> DVec3 {
        let u = [s2[0] as f64, s2[1] as f64];
        if s1 < self.cosine_weight {
            square_to_cosine_hemisphere(u)
        } else {
            let m = self.ggx.sample_visible(wi, u);
            m * (2.0 * wi.dot(m)) - wi
        }
    }

    /// Density (solid angle) of `sample` choosing `wo` given `wi` (0 below the horizon).
    pub fn pdf(&self, wi: DVec3, wo: DVec3) -> f64 {
        if wi.z <= 0.0 || wo.z <= 0.0 {
            return 0.0;
        }
        let h = (wi + wo).normalize();
        let cosine = wo.z * FRAC_1_PI;
        let ggx = self.ggx.pdf_visible(wi, h) / (4.0 * wo.dot(h));
        let w = self.cosine_weight as f64;
        w * cosine + (1.0 - w) * ggx
    }
}

/// Helpers of this module's and `tabulated`'s tests.
#[cfg(test)]
pub(crate) mod test_util {
    use glam::DVec3;
    use std::f64::consts::PI;

    /// Integrates a density over the hemisphere with an n × n midpoint rule
    /// in (t, φ), cosθ = 1 − t², which resolves lobes near the normal.
    pub fn integrate(n: usize, f: impl Fn(DVec3) -> f64) -> f64 {
        let mut s = 0.0;
        for i in 0..n {
            let t = (i as f64 + 0.5) / n as f64;
            let z = 1.0 - t * t;
            let r = (1.0 - z * z).sqrt();
            for j in 0..n {
                let p = 2.0 * PI * (j as f64 + 0.5) / n as f64;
                s += 2.0 * t * f(DVec3::new(r * p.cos(), r * p.sin(), z));
            }
        }
        s * 2.0 * PI / (n * n) as f64
    }

    /// Uniform f32 numbers in [0, 1) from a xorshift generator.
    pub fn uniform(seed: u64) -> impl FnMut() -> f32 {
        let mut state = seed;
        move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::{integrate, uniform};
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn exported_thresholds_are_what_they_say() {
        assert_eq!(PBRDF_VNDF_STRAIGHT_SIN2, 2.0 * f32::EPSILON as f64);
    }

    #[test]
    fn proxy_pdf_integrates_to_one() {
        for alpha in [0.1, 0.5] {
            for wi in [DVec3::Z, DVec3::new(0.6, 0.0, 0.8), DVec3::new(0.0, -0.8, 0.6)] {
                let p = Proxy::new(alpha);
                let total = integrate(800, |wo| p.pdf(wi, wo));
                // What sampling loses: GGX reflections below the horizon
                // (the lobe's tails), counted over 2·10⁶ random samples.
                let (n, mut u, mut lost) = (2_000_000usize, uniform(0x9e37_79b9_7f4a_7c15), 0usize);
                for _ in 0..n {
                    lost += (p.sample(wi, u(), [u(), u()]).z <= 0.0) as usize;
                }
                let kept = 1.0 - lost as f64 / n as f64;
                assert!((total - kept).abs() < 1e-3, "alpha {alpha} wi {wi}: pdf integrates to {total}, sampling keeps {kept}");
            }
        }
    }

    proptest! {
        #[test]
        fn samples_are_unit_and_match_their_pdf_support(s1 in 0.0f32..1.0, u in 0.0f32..1.0, v in 0.0f32..1.0, x in -0.9f64..0.9) {
            let wi = DVec3::new(x, 0.2, 1.0).normalize();
            let p = Proxy::new(0.3);
            let wo = p.sample(wi, s1, [u, v]);
            prop_assert!((wo.length() - 1.0).abs() < 1e-9);
            if wo.z > 1e-6 { prop_assert!(p.pdf(wi, wo) > 0.0); }
        }
    }

    /// A table c + s·D_α(θh) on the KAIST grids.
    fn lobe_table(alpha: f64, c: f32, s: f32) -> Table {
        use crate::grid::{Axis, TableAxis};
        let (phi, td, th) =
            (TableAxis::PhiD.implicit(8).unwrap(), TableAxis::ThetaD.implicit(12).unwrap(), TableAxis::ThetaH.implicit(40).unwrap());
        let bands = Axis::new(vec![500.0, 600.0]).unwrap();
        let mut v = Vec::new();
        for _ in phi.values() {
            for _ in td.values() {
                for &h in th.values() {
                    let d = Ggx { alpha }.d(DVec3::new(h.sin(), 0.0, h.cos()));
                    for _ in 0..2 {
                        v.push(c + s * d as f32);
                        v.extend([0.0; 15]);
                    }
                }
            }
        }
        Table::from_vec(phi, td, th, bands, v).unwrap()
    }

    #[test]
    fn fit_recovers_a_ggx_lobe_and_its_weight() {
        for alpha in [0.01, 0.05, 0.2, 0.6] {
            // s·D_α reflects ≈ 4s at normal incidence (wo = 2θh): s = 0.25
            // reflects ≈ 1 (less for broad lobes, which lose wo below the
            // horizon), against the diffuse term's 0.05π ≈ 0.16.
            let p = Proxy::fit(&lobe_table(alpha, 0.05, 0.25)).unwrap();
            assert!((p.ggx.alpha / alpha - 1.0).abs() < 0.05, "alpha {alpha}: fitted {}", p.ggx.alpha);
            assert!(p.cosine_weight > 0.12 && p.cosine_weight < 0.3, "alpha {alpha}: weight {}", p.cosine_weight);
        }
        // Purely diffuse: the cosine lobe takes the largest weight allowed.
        assert_eq!(Proxy::fit(&lobe_table(0.1, 0.3, 0.0)).unwrap().cosine_weight, FIT_COSINE_WEIGHT.1);
        assert_eq!(Proxy::fit(&lobe_table(0.1, 0.0, 1.0)).unwrap().cosine_weight, FIT_COSINE_WEIGHT.0);
    }

    #[test]
    fn rim_samples_at_normal_incidence_stay_finite() {
        let p = Proxy::new(0.02);
        let wo = p.sample(DVec3::Z, 0.5, [0.97549653, 0.0]);
        assert!(wo.is_finite() && (wo.length() - 1.0).abs() < 1e-9, "{wo}");
    }

    #[test]
    fn concentric_map_covers_the_disk() {
        for (u, v) in [(0.0, 0.0), (1.0, 1.0), (0.5, 0.5), (0.9, 0.1)] {
            let (x, y) = square_to_disk_concentric([u, v]);
            assert!(x * x + y * y <= 1.0 + 1e-12);
        }
        assert_eq!(square_to_disk_concentric([0.5, 0.5]), (0.0, 0.0));
    }
}
