//! Data-driven importance sampling: distributions tabulated from the table
//! itself, conditioned on the incident elevation θi, instead of a proxy.
//!
//! The domain is the half vector h, as (θh, φh) with φh measured from wi's
//! azimuth: a reflection lobe of any width, height or shape sits at small
//! θh whatever θi is, and retro-reflection at h ≈ wi, so one fixed grid
//! resolves both. The θh bins are quadratic near the normal (edges at
//! 1 − cos θh = (k/Nh)⁴, i.e. sin(θh/2) ∝ k², the KAIST grid's spacing), so a
//! lobe of roughness 0.02 spans a dozen of them; φh bins are uniform. Within
//! a cell the density is constant over h's solid angle. Bins and slices are
//! found from 1 − cos θ = sin²θ/(1 + cos θ) and square roots; the φh bin by
//! comparing h with the bin edges' directions (no atan2, no normalization).
//!
//! Each of `N_THETA_I` slices (centres uniform in √(1 − cos θi), which is
//! nearly uniform in θi) holds a piecewise-
//! constant 2D distribution: a marginal over θh bins and a conditional over
//! φh bins. A cell's mass is the target times the Jacobian,
//! target(wi, wo)·cosθo·4(wi·h) (dωo/dωh = 1/(4 wi·h)), summed over 3×3
//! stratified points of the cell. The target gives intensity and
//! polarization equal effort: M00 and the polarized energy ‖M without
//! M00‖/√3 (equal to M00 for a pure reflector), band averages interpolated
//! like the table, each divided by its directional albedo at that θi — so a
//! weakly polarizing table's s1..s3 are not under-sampled. With probability
//! `COSINE_WEIGHT` a cosine-weighted direction keeps every direction above
//! the horizon sampled; the tabulated part samples only what that lobe
//! leaves (the target less the lobe's share, clamped at 0), so that the
//! mixture, not the tabulated part alone, follows the target. A query's θi
//! lies between two slice centres; `sample1` picks one with the linear
//! weights, so the pdf is that mixture.
//!
//! Sampling compares the f32 CDFs with the f32 random numbers, and the
//! densities are those of the f32 CDFs: pdf and sampling agree (to the
//! 2·10⁻⁶ of `MARGIN`). The JIT mirror (`cpp_plugin/jit_lookup.h`) samples
//! the same distributions in float32, held to this code within its rounding
//! by `python_tests/test_jit_path.py`: change both.

use crate::error::Result;
use crate::grid::Axis;
use crate::rusinkiewicz::{angles, frame};
use crate::sampling::square_to_cosine_hemisphere;
use crate::table::Table;
use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::{FRAC_1_PI, PI};
use std::sync::LazyLock;

/// θi slices (centres at √(1 − cos θi) = (s + ½)/N).
pub const N_THETA_I: usize = 32;
/// θh bins (edges at 1 − cos θh = (k/N)⁴).
pub const N_THETA_H: usize = 128;
/// φh bins (uniform on [−π, π), relative to wi's azimuth).
pub const N_PHI: usize = 64;
/// Probability of the cosine-weighted lobe.
pub const COSINE_WEIGHT: f32 = 0.05;
/// Points per cell and axis where the target is averaged.
const SUB: usize = 3;

/// Tabulated sampling distributions of one table (`build`).
pub struct Tabulated {
    /// 1 − cos θh at the bin edges (N_THETA_H + 1, increasing from 0;
    /// exact near the normal, where cos θh rounds to 1).
    vers_edges: Vec<f64>,
    /// Per slice, the marginal CDF over θh bins (N_THETA_H + 1 each, 0 … 1).
    marginal: Vec<f32>,
    /// Per slice and θh bin, the conditional CDF over φh bins (N_PHI + 1 each).
    conditional: Vec<f32>,
    /// Per θh bin, φh bin and slice (innermost): the density over h's solid angle.
    density: Vec<f32>,
    /// Seconds the build took.
    pub build_seconds: f64,
}

/// The arrays of a `Tabulated`, for another implementation of its
/// sampling (the JIT mirror).
pub struct View<'a> {
    /// 1 − cos θh at the bin edges.
    pub vers_edges: &'a [f64],
    /// Marginal CDFs, slice-major.
    pub marginal: &'a [f32],
    /// Conditional CDFs, slice- then θh-bin-major.
    pub conditional: &'a [f32],
    /// Densities over h's solid angle, θh-bin-, then φh-bin-major, the
    /// slices innermost.
    pub density: &'a [f32],
}

/// 1 − cos θ of a unit vector above the horizon, in the form exact near the
/// normal: sin²θ / (1 + cos θ).
#[inline]
fn vers_of(v: DVec3) -> f64 {
    (v.x * v.x + v.y * v.y) / (1.0 + v.z)
}

/// (cos, sin) of wi's azimuth ((1, 0) at the normal).
#[inline]
fn azimuth(wi: DVec3) -> (f64, f64) {
    let r = wi.truncate().length();
    if r > 0.0 {
        (wi.x / r, wi.y / r)
    } else {
        (1.0, 0.0)
    }
}

/// The largest k in [0, n) with cdf[k] ≤ u (cdf[0] = 0), n = cdf.len() − 1:
/// a fixed number of steps, as in the JIT mirror.
#[inline]
fn search(cdf: &[f32], u: f32) -> usize {
    let (mut base, mut len) = (0, cdf.len() - 1);
    while len > 1 {
        let half = len / 2;
        if cdf[base + half] <= u {
            base += half;
        }
        len -= half;
    }
    base
}

/// (cos, sin) of the φh bin edges inside (0, π): m·2π/N_PHI, m = 1 … N_PHI/2 − 1,
/// from angles ≤ π/4 by symmetry, so that the edge at π/2 is exactly (0, 1).
static PHI_EDGES: LazyLock<[(f64, f64); N_PHI / 2 - 1]> = LazyLock::new(|| {
    let step = 2.0 * PI / N_PHI as f64;
    let quarter = N_PHI / 4;
    let first = |m: usize| match m {
        m if 2 * m <= quarter => ((m as f64 * step).cos(), (m as f64 * step).sin()),
        m => (((quarter - m) as f64 * step).sin(), ((quarter - m) as f64 * step).cos()),
    };
    std::array::from_fn(|i| match i + 1 {
        m if m <= quarter => first(m),
        m => {
            let (c, s) = first(N_PHI / 2 - m);
            (-c, s)
        }
    })
});

/// The φh bin of the direction (x, y) at any positive scale:
/// ⌊(atan2(y, x) + π)·N_PHI/2π⌋ (the last bin for φ = π), without the
/// atan2. The angle θ of (x, |y|) in [0, π] passes an edge at β where the
/// cross product of the edge's direction with (x, |y|), |v|·sin(θ − β), is
/// ≥ 0. For y > 0 the bin is N/2 + #{β ≤ θ}; for y < 0 (φ = −θ) it is
/// N/2 − 1 − #{β < θ}. Signed zeros count as +0 (atan2 of +0: y = ±0
/// with x < 0 is φ = π, the last bin).
#[inline]
fn phi_bin(x: f64, y: f64) -> usize {
    let half = N_PHI / 2;
    if y == 0.0 {
        return if x < 0.0 { N_PHI - 1 } else { half };
    }
    let (ay, up) = (y.abs(), y > 0.0);
    let passed = PHI_EDGES
        .iter()
        .filter(|&&(c, s)| {
            let d = c * ay - s * x;
            d > 0.0 || (up && d == 0.0)
        })
        .count();
    if up {
        half + passed
    } else {
        half - 1 - passed
    }
}

/// How far inside its cell a sample stays (a fraction of the cell), far
/// beyond the rounding of the direction it gives: `pdf` finds that cell.
pub const MARGIN: f64 = 1e-6;

/// Where `u` falls in the bin `k` of `cdf`, in [MARGIN, 1 − MARGIN].
#[inline]
fn remainder(cdf: &[f32], k: usize, u: f32) -> f64 {
    let (lo, hi) = (cdf[k] as f64, cdf[k + 1] as f64);
    // hi = lo only for u ≥ 1 past trailing empty bins (outside [0, 1)).
    if hi > lo {
        ((u as f64 - lo) / (hi - lo)).clamp(MARGIN, 1.0 - MARGIN)
    } else {
        MARGIN
    }
}

/// A CDF (n + 1 values, 0 … 1, rounded to f32) of non-negative masses; uniform when they sum to 0.
fn cdf(masses: &[f64]) -> Vec<f32> {
    let total: f64 = masses.iter().sum();
    let n = masses.len();
    let mut out = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    out.push(0.0);
    for (k, m) in masses.iter().enumerate() {
        acc += m;
        out.push(if k + 1 == n {
            1.0
        } else if total > 0.0 {
            (acc / total) as f32
        } else {
            ((k + 1) as f64 / n as f64) as f32
        });
    }
    out
}

/// 1 − cos θh at the bin edges: (k/N)⁴, i.e. sin(θh/2) = (k/N)²·sin(π/4),
/// which is Matusik's quadratic spacing near the normal.
fn vers_edges() -> Vec<f64> {
    (0..=N_THETA_H).map(|k| (k as f64 / N_THETA_H as f64).powi(4)).collect()
}

/// (cos θ, sin θ) from v = 1 − cos θ (well conditioned near θ = 0).
#[inline]
fn from_vers(v: f64) -> (f64, f64) {
    (1.0 - v, (v * (2.0 - v)).max(0.0).sqrt())
}

/// Cell masses of the uniform distribution over h's hemisphere.
fn uniform_masses(vers_edges: &[f64]) -> Vec<f64> {
    let dphi = 2.0 * PI / N_PHI as f64;
    (0..N_THETA_H * N_PHI).map(|i| (vers_edges[i / N_PHI + 1] - vers_edges[i / N_PHI]) * dphi).collect()
}

/// One slice's marginal CDF, conditional CDFs and densities from its cell masses.
fn distributions(vers_edges: &[f64], masses: &[f64]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let dphi = 2.0 * PI / N_PHI as f64;
    let rows: Vec<f64> = masses.chunks(N_PHI).map(|r| r.iter().sum()).collect();
    let marginal = cdf(&rows);
    let mut conditional = Vec::with_capacity(N_THETA_H * (N_PHI + 1));
    let mut density = Vec::with_capacity(N_THETA_H * N_PHI);
    for k in 0..N_THETA_H {
        let c = cdf(&masses[k * N_PHI..(k + 1) * N_PHI]);
        // The probabilities the f32 CDFs give, so that pdf and sampling agree.
        let p_row = marginal[k + 1] as f64 - marginal[k] as f64;
        let solid_angle = (vers_edges[k + 1] - vers_edges[k]) * dphi;
        for j in 0..N_PHI {
            density.push((p_row * (c[j + 1] as f64 - c[j] as f64) / solid_angle) as f32);
        }
        conditional.extend(c);
    }
    (marginal, conditional, density)
}

/// Per-slice densities (each θh- then φh-bin-major) with the slices innermost.
fn interleave(slices: Vec<&[f32]>) -> Vec<f32> {
    let cells = slices[0].len();
    (0..cells * slices.len()).map(|i| slices[i % slices.len()][i / slices.len()]).collect()
}

/// Trilinear interpolation of per-node values `g` on the table's grids
/// (the lookup's rule, `Table::corners`).
struct NodeGrid<'a> {
    axes: [&'a Axis; 3],
    /// Per node: M00 and the polarized energy.
    g: Vec<[f32; 2]>,
}

impl NodeGrid<'_> {
    fn at(&self, x: [f64; 3]) -> [f64; 2] {
        let cells: [_; 3] = std::array::from_fn(|k| self.axes[k].locate(x[k]));
        let n: [usize; 3] = std::array::from_fn(|k| self.axes[k].len());
        let mut v = [0.0; 2];
        for c in 0..8 {
            let mut idx = 0;
            let mut w = 1.0;
            for k in 0..3 {
                let upper = (c >> (2 - k)) & 1 == 1;
                let i = cells[k].index + (upper && n[k] > 1) as usize;
                idx = idx * n[k] + i;
                w *= if upper { cells[k].t } else { 1.0 - cells[k].t };
            }
            v[0] += w * self.g[idx][0] as f64;
            v[1] += w * self.g[idx][1] as f64;
        }
        v
    }
}

impl Tabulated {
    /// Tabulates the distributions of `table` (in whichever layout it is
    /// held): one parallel pass over its nodes, then the slices in parallel.
    pub fn build(table: &Table) -> Result<Tabulated> {
        let start = std::time::Instant::now();
        let g = table.reduce_nodes(|mats| {
            let mut sum = [0.0f32; 2];
            for m in mats {
                // Σ of the squares but M00's, in four lanes (vectorized).
                let mut lanes = [0.0, m[1] * m[1], m[2] * m[2], m[3] * m[3]];
                for row in m[4..].chunks_exact(4) {
                    for (l, x) in lanes.iter_mut().zip(row) {
                        *l += x * x;
                    }
                }
                let rest = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
                sum[0] += m[0];
                sum[1] += (rest / 3.0).sqrt();
            }
            sum.map(|x| x / mats.len().max(1) as f32)
        })?;
        let grid = NodeGrid { axes: [&table.phi_d, &table.theta_d, &table.theta_h], g };
        let vers_edges = vers_edges();
        let slices: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> =
            (0..N_THETA_I).into_par_iter().map(|s| Self::slice(&grid, &vers_edges, s)).collect();
        let mut t = Tabulated {
            vers_edges,
            marginal: Vec::with_capacity(N_THETA_I * (N_THETA_H + 1)),
            conditional: Vec::with_capacity(N_THETA_I * N_THETA_H * (N_PHI + 1)),
            density: Vec::with_capacity(N_THETA_I * N_THETA_H * N_PHI),
            build_seconds: 0.0,
        };
        for (m, c, _) in &slices {
            t.marginal.extend(m);
            t.conditional.extend(c);
        }
        t.density = interleave(slices.iter().map(|(_, _, d)| &d[..]).collect());
        t.build_seconds = start.elapsed().as_secs_f64();
        Ok(t)
    }

    /// The CDFs and densities of slice `s`.
    fn slice(grid: &NodeGrid, vers_edges: &[f64], s: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (cos_i, sin_i) = from_vers(((s as f64 + 0.5) / N_THETA_I as f64).powi(2));
        let wi = DVec3::new(sin_i, 0.0, cos_i);
        let dphi = 2.0 * PI / N_PHI as f64;
        // At each point: M00 and the polarized energy, and the Jacobian-
        // weighted cosine cosθo·4(wi·h) times the point's share of its
        // cell's solid angle.
        let per_cell = SUB * SUB;
        let mut points = Vec::with_capacity(N_THETA_H * N_PHI * per_cell);
        for k in 0..N_THETA_H {
            let (v0, v1) = (vers_edges[k], vers_edges[k + 1]);
            let share = (v1 - v0) * dphi / per_cell as f64;
            for j in 0..N_PHI {
                for a in 0..SUB {
                    let (cos_t, sin_t) = from_vers(v0 + (a as f64 + 0.5) / SUB as f64 * (v1 - v0));
                    for b in 0..SUB {
                        let phi = -PI + (j as f64 + (b as f64 + 0.5) / SUB as f64) * dphi;
                        let h = DVec3::new(sin_t * phi.cos(), sin_t * phi.sin(), cos_t);
                        let wo = h * (2.0 * wi.dot(h)) - wi;
                        points.push(if wo.z > 0.0 {
                            // Camera paths' convention: light arrives along −wo.
                            let a = angles(wo, wi, &frame(wo, wi, 0.0));
                            let g = grid.at([a.phi_d, a.theta_d, a.theta_h]);
                            (g.map(|x| x.max(0.0)), wo.z * 4.0 * wi.dot(h) * share)
                        } else {
                            ([0.0; 2], 0.0)
                        });
                    }
                }
            }
        }
        // Equal effort for intensity and polarization: the target is the sum
        // of the two, each normalized by its directional albedo here (a
        // weakly polarizing table's polarized part still gets half of the
        // samples; a pure reflector's two parts have one shape).
        let albedo = |e: usize| points.iter().map(|(g, j)| g[e] * j).sum::<f64>();
        let (a0, a1) = (albedo(0), albedo(1));
        let target = |g: [f64; 2]| (if a0 > 0.0 { g[0] / a0 } else { 0.0 }) + (if a1 > 1e-6 * a0 { g[1] / a1 } else { 0.0 });
        // The cosine lobe already gives each direction w·cosθo/π: the
        // tabulated part samples what it leaves, target − w·F/π (F = ∫
        // target·cosθo), so that the mixture follows target·cosθo wherever
        // the target exceeds that floor.
        let total: f64 = points.iter().map(|&(g, j)| target(g) * j).sum();
        let floor = COSINE_WEIGHT as f64 * total * FRAC_1_PI;
        let mut masses: Vec<f64> =
            points.chunks(per_cell).map(|cell| cell.iter().map(|&(g, j)| (target(g) - floor).max(0.0) * j).sum()).collect();
        if masses.iter().all(|&m| !(m > 0.0)) {
            // Nothing reflected at this θi: uniform over h's hemisphere.
            masses = uniform_masses(vers_edges);
        }
        distributions(vers_edges, &masses)
    }

    /// A uniform distribution over h's hemisphere in every slice (what a
    /// table that cannot be read samples while its error is reported).
    pub fn uniform() -> Tabulated {
        let vers_edges = vers_edges();
        let (m, c, d) = distributions(&vers_edges, &uniform_masses(&vers_edges));
        Tabulated {
            marginal: m.repeat(N_THETA_I),
            conditional: c.repeat(N_THETA_I),
            density: interleave(vec![&d[..]; N_THETA_I]),
            vers_edges,
            build_seconds: 0.0,
        }
    }

    /// Bytes the distributions occupy.
    pub fn bytes(&self) -> usize {
        8 * self.vers_edges.len() + 4 * (self.marginal.len() + self.conditional.len() + self.density.len())
    }

    /// The arrays, for the JIT mirror.
    pub fn view(&self) -> View<'_> {
        View { vers_edges: &self.vers_edges, marginal: &self.marginal, conditional: &self.conditional, density: &self.density }
    }

    /// The two slices around wi (slice coordinate √(1 − cos θi), about
    /// θi/√2: nearly uniform in θi) and the weight of the upper one.
    #[inline]
    fn slices(wi: DVec3) -> (usize, f64) {
        let t = (vers_of(wi).sqrt() * N_THETA_I as f64 - 0.5).clamp(0.0, (N_THETA_I - 1) as f64);
        let lo = (t.floor() as usize).min(N_THETA_I - 2);
        (lo, t - lo as f64)
    }

    /// The pdf's mixture of the two slices' densities over h's solid angle
    /// in cell (k, j) (the slices are innermost: one cache line).
    #[inline]
    fn density_at(&self, lo: usize, f: f64, k: usize, j: usize) -> f64 {
        let at = (k * N_PHI + j) * N_THETA_I + lo;
        (1.0 - f) * self.density[at] as f64 + f * self.density[at + 1] as f64
    }

    /// The (θh, φh) bin of the unit half vector `h` for `wi`.
    #[inline]
    fn bin(wi: DVec3, h: DVec3) -> (usize, usize) {
        let k = (vers_of(h).sqrt().sqrt() * N_THETA_H as f64).floor() as usize;
        // h's components along wi's azimuth and across it, scaled by
        // |wi.xy|: the bin needs only their angle, so wi's azimuth is not normalized.
        let (c, s) = if wi.x == 0.0 && wi.y == 0.0 { (1.0, 0.0) } else { (wi.x, wi.y) };
        (k.min(N_THETA_H - 1), phi_bin(h.x * c + h.y * s, h.y * c - h.x * s))
    }

    /// Density (solid angle) of `sample` choosing `wo` given unit `wi`
    /// (0 below the horizon).
    pub fn pdf(&self, wi: DVec3, wo: DVec3) -> f64 {
        if wi.z <= 0.0 || wo.z <= 0.0 {
            return 0.0;
        }
        let h = (wi + wo).normalize();
        let (k, j) = Self::bin(wi, h);
        let (lo, f) = Self::slices(wi);
        Self::mixture(wo, h, self.density_at(lo, f, k, j))
    }

    /// The pdf over ωo of the mixture, given the tabulated density `d` over h.
    #[inline]
    fn mixture(wo: DVec3, h: DVec3, d: f64) -> f64 {
        let w = COSINE_WEIGHT as f64;
        w * wo.z * FRAC_1_PI + (1.0 - w) * d / (4.0 * wo.dot(h))
    }

    /// A direction for unit `wi` (above the horizon) and its pdf, 0 when it
    /// lies below the horizon. A tabulated sample's pdf comes from the cell
    /// it was drawn in (the one `pdf` finds: samples keep clear of edges).
    pub fn sample(&self, wi: DVec3, s1: f32, s2: [f32; 2]) -> (DVec3, f64) {
        if s1 < COSINE_WEIGHT {
            let wo = square_to_cosine_hemisphere([s2[0] as f64, s2[1] as f64]);
            return (wo, self.pdf(wi, wo));
        }
        let (lo, f) = Self::slices(wi);
        let w = COSINE_WEIGHT as f64;
        let s = if (s1 as f64 - w) / (1.0 - w) < f { lo + 1 } else { lo };
        let marginal = &self.marginal[s * (N_THETA_H + 1)..(s + 1) * (N_THETA_H + 1)];
        let k = search(marginal, s2[0]);
        let conditional = &self.conditional[(s * N_THETA_H + k) * (N_PHI + 1)..(s * N_THETA_H + k + 1) * (N_PHI + 1)];
        let j = search(conditional, s2[1]);
        let (v0, v1) = (self.vers_edges[k], self.vers_edges[k + 1]);
        let (cos_t, sin_t) = from_vers(v0 + remainder(marginal, k, s2[0]) * (v1 - v0));
        let phi = -PI + (j as f64 + remainder(conditional, j, s2[1])) * (2.0 * PI / N_PHI as f64);
        let (sp, cp) = phi.sin_cos();
        let (c, s) = azimuth(wi);
        let (x, y) = (sin_t * cp, sin_t * sp);
        let h = DVec3::new(x * c - y * s, x * s + y * c, cos_t);
        let wo = h * (2.0 * wi.dot(h)) - wi;
        if wo.z <= 0.0 {
            return (wo, 0.0);
        }
        (wo, Self::mixture(wo, h, self.density_at(lo, f, k, j)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::TableAxis;
    use crate::sampling::test_util::{integrate, uniform as rng};
    use crate::sampling::Ggx;
    use proptest::prelude::*;

    /// A table c + s·D_α(θh) (+ a retro-reflective lobe r·exp(−θd²/w²) when r > 0) on KAIST grids.
    fn lobe_table(alpha: f64, c: f32, s: f32, r: f32) -> Table {
        let (phi, td, th) =
            (TableAxis::PhiD.implicit(16).unwrap(), TableAxis::ThetaD.implicit(24).unwrap(), TableAxis::ThetaH.implicit(48).unwrap());
        let bands = Axis::new(vec![500.0, 600.0]).unwrap();
        let mut v = Vec::new();
        for _ in phi.values() {
            for &d in td.values() {
                for &h in th.values() {
                    let spec = Ggx { alpha }.d(DVec3::new(h.sin(), 0.0, h.cos()));
                    let retro = (-(d * d) / (0.15f64 * 0.15)).exp();
                    for _ in 0..2 {
                        v.push(c + s * spec as f32 + r * retro as f32);
                        v.extend([0.0; 15]);
                    }
                }
            }
        }
        Table::from_vec(phi, td, th, bands, v).unwrap()
    }

    #[test]
    fn pdf_integrates_to_what_sampling_keeps() {
        for table in [lobe_table(0.05, 0.05, 0.25, 0.0), lobe_table(0.3, 0.2, 0.0, 1.0)] {
            let t = Tabulated::build(&table).unwrap();
            for wi in
                [DVec3::new(0.1, 0.0, 1.0).normalize(), DVec3::new(0.6, 0.3, 0.6).normalize(), DVec3::new(-0.95, 0.0, 0.2).normalize()]
            {
                let total = integrate(1000, |wo| t.pdf(wi, wo));
                let (n, mut u, mut lost) = (400_000, rng(7), 0usize);
                for _ in 0..n {
                    lost += (t.sample(wi, u(), [u(), u()]).0.z <= 0.0) as usize;
                }
                let kept = 1.0 - lost as f64 / n as f64;
                assert!((total - kept).abs() < 5e-3, "wi {wi}: pdf integrates to {total}, sampling keeps {kept}");
            }
        }
    }

    /// Sample histograms against the pdf integrated over the same cells.
    #[test]
    fn samples_follow_the_pdf() {
        let t = Tabulated::build(&lobe_table(0.1, 0.05, 0.25, 0.5)).unwrap();
        let wi = DVec3::new(0.5, -0.2, 0.8).normalize();
        // Cells in (cosθo, φo): 24 × 48.
        let (nz, np) = (24, 48);
        let cell = |w: DVec3| {
            let z = ((w.z * nz as f64) as usize).min(nz - 1);
            let p = (((w.y.atan2(w.x) + PI) / (2.0 * PI) * np as f64) as usize).min(np - 1);
            z * np + p
        };
        let n = 2_000_000;
        let mut hist = vec![0.0f64; nz * np];
        let mut u = rng(11);
        for _ in 0..n {
            let (wo, _) = t.sample(wi, u(), [u(), u()]);
            if wo.z > 0.0 {
                hist[cell(wo)] += 1.0 / n as f64;
            }
        }
        let mut expect = vec![0.0f64; nz * np];
        let m = 16;
        for iz in 0..nz * m {
            let z = (iz as f64 + 0.5) / (nz * m) as f64;
            let r = (1.0 - z * z).sqrt();
            for ip in 0..np * m {
                let p = -PI + 2.0 * PI * (ip as f64 + 0.5) / (np * m) as f64;
                let w = DVec3::new(r * p.cos(), r * p.sin(), z);
                expect[cell(w)] += t.pdf(wi, w) * (2.0 * PI / (nz * np * m * m) as f64);
            }
        }
        for (k, (h, e)) in hist.iter().zip(&expect).enumerate() {
            // Binomial noise (4σ) plus the quadrature's error.
            let sigma = (e / n as f64).sqrt();
            assert!((h - e).abs() <= 4.0 * sigma + 0.02 * e + 1e-6, "cell {k}: sampled {h}, pdf {e}");
        }
    }

    #[test]
    fn the_lobe_is_where_the_table_reflects() {
        // A sharp GGX lobe: most samples land within a few α of the mirror direction.
        let t = Tabulated::build(&lobe_table(0.02, 0.001, 0.25, 0.0)).unwrap();
        let mut u = rng(3);
        for theta_i in [0.2f64, 0.7, 1.2] {
            let wi = DVec3::new(theta_i.sin(), 0.0, theta_i.cos());
            let mirror = DVec3::new(-wi.x, 0.0, wi.z);
            let near = (0..10_000).filter(|_| t.sample(wi, u(), [u(), u()]).0.dot(mirror) > (0.1f64).cos()).count();
            assert!(near > 8_000, "θi {theta_i}: {near} of 10000 samples within 0.1 rad of the mirror");
        }
        // Retro-reflection: samples gather around wi (a cosine lobe would put
        // about 9 % there; the lobe holds about 60 % of the reflected energy).
        let t = Tabulated::build(&lobe_table(0.3, 0.01, 0.0, 1.0)).unwrap();
        let wi = DVec3::new(0.7f64.sin(), 0.0, 0.7f64.cos());
        let near = (0..10_000).filter(|_| t.sample(wi, u(), [u(), u()]).0.dot(wi) > (0.3f64).cos()).count();
        assert!(near > 4_500, "retro: {near} of 10000 samples within 0.3 rad of wi");
    }

    #[test]
    fn zero_tables_sample_uniformly_and_cdfs_end_at_one() {
        let t = Tabulated::build(&lobe_table(0.1, 0.0, 0.0, 0.0)).unwrap();
        let u = Tabulated::uniform();
        assert_eq!(t.density, u.density);
        for c in t.marginal.chunks(N_THETA_H + 1).chain(t.conditional.chunks(N_PHI + 1)) {
            assert!(c[0] == 0.0 && c[c.len() - 1] == 1.0 && c.windows(2).all(|w| w[0] <= w[1]));
        }
        assert_eq!(t.bytes(), 8 * 129 + 4 * (32 * 129 + 32 * 128 * 65 + 32 * 128 * 64));
    }

    #[test]
    fn search_finds_the_bin() {
        let c = [0.0f32, 0.25, 0.25, 0.5, 1.0];
        assert_eq!([0.0f32, 0.1, 0.25, 0.3, 0.5, 0.99].map(|u| search(&c, u)), [0, 0, 2, 2, 3, 3]);
    }

    #[test]
    fn phi_bin_of_the_axes_and_signed_zeros_is_atan2s() {
        let atan2_bin = |x: f64, y: f64| (((y.atan2(x) + PI) * (N_PHI as f64 / (2.0 * PI))).floor() as usize).min(N_PHI - 1);
        for (x, y) in [(1.0, 0.0), (1.0, -0.0), (-1.0, 0.0), (-1.0, -0.0), (0.0, 0.0), (-0.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
            let plus = |v: f64| if v == 0.0 { 0.0 } else { v };
            assert_eq!(phi_bin(x, y), atan2_bin(plus(x), plus(y)), "({x}, {y})");
        }
    }

    proptest! {
        /// The φh bin without atan2 is atan2's bin away from the edges
        /// (within 1e-12 rad of one either is right), at any scale.
        #[test]
        fn phi_bin_is_atan2s_bin(phi in -PI..PI, scale in -300.0f64..300.0) {
            let pos = (phi + PI) * (N_PHI as f64 / (2.0 * PI));
            prop_assume!((pos - pos.round()).abs() > 1e-12 * N_PHI as f64);
            let r = 10f64.powf(scale);
            prop_assert_eq!(phi_bin(r * phi.cos(), r * phi.sin()), (pos.floor() as usize).min(N_PHI - 1));
        }

        /// Every sample above the horizon has a positive pdf, the one `pdf`
        /// gives at its direction.
        #[test]
        fn samples_have_positive_pdf(s1 in 0.0f32..1.0, u in 0.0f32..1.0, v in 0.0f32..1.0, x in -0.95f64..0.95, y in -0.3f64..0.3) {
            thread_local! { static T: Tabulated = Tabulated::build(&lobe_table(0.05, 0.05, 0.25, 0.2)).unwrap(); }
            let wi = DVec3::new(x, y, 1.0 - x * x).normalize();
            T.with(|t| {
                let (wo, pdf) = t.sample(wi, s1, [u, v]);
                prop_assert!((wo.length() - 1.0).abs() < 1e-9);
                if wo.z > 1e-9 {
                    // The sampled cell's pdf is the one `pdf` finds.
                    prop_assert!(pdf > 0.0);
                    prop_assert!((t.pdf(wi, wo) - pdf).abs() <= 1e-12 * pdf, "{} vs {}", t.pdf(wi, wo), pdf);
                }
                Ok(())
            })?;
        }
    }
}
