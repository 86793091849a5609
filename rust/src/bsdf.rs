//! The measured pBRDF as a BSDF: eval (Mueller matrix on Mitsuba's Stokes
//! bases, times cosθo), pdf and sample of the proxy or of the tabulated
//! distributions (docs/ARCHITECTURE.md).
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use crate::mueller::{rotate_basis, stokes_basis, Rotator};
use crate::rusinkiewicz;
use crate::sampling::Proxy;
use crate::shared;
use crate::spectral::{band_luminance_weights, band_srgb_weights};
use crate::storage::{Layout, Precision};
use crate::table::{validate, Table};
use crate::tabulated::Tabulated;
use glam::DVec3;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

/// What a render's colour channels are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Color {
    /// Four wavelengths per query (Mitsuba's spectral variants).
    Spectral,
    /// Linear sRGB reflectance, integrated over the bands.
    Rgb,
    /// Luminance Y, integrated over the bands.
    Mono,
}

/// The transport mode of a query (which of wi, wo the light comes from).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Light arrives along −wo and leaves along wi (camera paths).
    Radiance,
    /// Light arrives along −wi and leaves along wo (light paths).
    Importance,
}

/// How directions are importance-sampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// The Lambert + GGX proxy (module `sampling`).
    Proxy,
    /// Distributions tabulated from the table (module `tabulated`), built on first use.
    Tabulated,
}

/// How a BSDF is opened.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// GGX roughness of the sampling proxy; `None` fits the proxy to the table.
    pub alpha_sample: Option<f32>,
    /// How directions are sampled.
    pub sampling: Sampling,
    /// Render this one wavelength (nm) in every channel.
    pub wavelength: Option<f32>,
    /// Return 4×4 Mueller matrices (true) or intensities only.
    pub polarized: bool,
    /// What the colour channels are.
    pub color: Color,
    /// How the table is held in memory.
    pub precision: Precision,
}

/// A proxy's roughness (rounded to f32, as the plugins use it) and cosine weight in one word.
fn pack(p: &Proxy) -> u64 {
    ((p.ggx.alpha as f32).to_bits() as u64) << 32 | p.cosine_weight.to_bits() as u64
}

/// The measured pBRDF as a BSDF: a shared table, its options and the sampling proxy.
pub struct Pbrdf {
    table: Arc<Table>,
    options: Options,
    /// The sampling proxy: GGX roughness and cosine weight as f32 bits in one
    /// word, so that a parameter update while other threads query is not a
    /// data race and each query sees one consistent proxy.
    proxy: AtomicU64,
    /// The tabulated distributions (`Sampling::Tabulated`), built on first use.
    tabulated: OnceLock<Arc<Tabulated>>,
    /// Per band, the weights of each colour channel (Rgb/Mono).
    band_weights: Vec<[f64; 3]>,
    warnings: Vec<String>,
}

/// Wavelengths Mitsuba's spectral variants render (nm), which a fixed
/// `wavelength` must lie in.
pub const VISIBLE: (f32, f32) = (360.0, 830.0);

/// A direction as given by the caller, made unit length; `None` for
/// NaN/Inf/zero input. Subnormal components count as zero whatever the
/// thread's floating-point mode (Mitsuba's host threads treat them as zero,
/// JIT kernels do not): every path then agrees.
#[inline]
fn unit(v: [f32; 3]) -> Option<DVec3> {
    let flush = |x: f32| if x.is_subnormal() { 0.0 } else { x as f64 };
    let v = DVec3::new(flush(v[0]), flush(v[1]), flush(v[2]));
    let l2 = v.length_squared();
    (l2.is_finite() && l2 > 0.0).then(|| v / l2.sqrt())
}

impl Pbrdf {
    /// Opens the table at `path` in the layout these options need (shared
    /// with every other BSDF of the process that needs the same).
    pub fn open(path: &std::path::Path, options: Options) -> crate::error::Result<Pbrdf> {
        Self::check(&options)?;
        let stored = shared::open(path)?;
        let mut warnings = stored.warnings.clone();
        if let Some(l) = options.wavelength {
            let b = stored.bands.values();
            let (lo, hi) = (b[0], b[b.len() - 1]);
            if (l as f64) < lo || l as f64 > hi {
                let used = if (l as f64) < lo { lo } else { hi };
                warnings.push(format!(
                    "wavelength {l} nm lies outside the table's bands ({lo}–{hi} nm): the {used} nm band is used (constant extrapolation)"
                ));
            }
        }
        let layout = Layout {
            entries: if options.polarized { 16 } else { 1 },
            bands: options.wavelength.map_or((0, stored.bands.len()), |l| stored.bands_for(l as f64)),
            precision: options.precision,
        };
        let mut bsdf = Pbrdf::new(shared::in_layout(&stored, layout)?, options)?;
        bsdf.warnings = warnings;
        Ok(bsdf)
    }

    fn check(options: &Options) -> crate::error::Result<()> {
        if let Some(a) = options.alpha_sample {
            if !(a.is_finite() && a > 0.0) {
                return Err(crate::error::Error::argument(format!("alpha_sample must be a positive number, got {a}")));
            }
        }
        if let Some(w) = options.wavelength {
            if !(VISIBLE.0..=VISIBLE.1).contains(&w) {
                return Err(crate::error::Error::argument(format!(
                    "wavelength must be in Mitsuba's spectral range {}–{} nm, got {w}",
                    VISIBLE.0, VISIBLE.1
                )));
            }
        }
        Ok(())
    }

    /// A BSDF on a table already in the layout `options` need.
    pub fn new(table: Arc<Table>, options: Options) -> crate::error::Result<Pbrdf> {
        Self::check(&options)?;
        if options.polarized && table.entries() != 16 {
            return Err(crate::error::Error::argument("a polarized BSDF needs all 16 Mueller entries"));
        }
        let band_weights = match options.color {
            Color::Spectral => vec![],
            Color::Rgb => band_srgb_weights(&table.bands),
            Color::Mono => band_luminance_weights(&table.bands).into_iter().map(|y| [y; 3]).collect(),
        };
        let proxy = match (options.alpha_sample, options.sampling) {
            (Some(a), _) => Proxy::new(a as f64),
            (None, Sampling::Proxy) => Proxy::fit(&table)?,
            (None, Sampling::Tabulated) => Proxy::new(0.1),
        };
        let warnings = table.warnings.clone();
        Ok(Pbrdf { proxy: AtomicU64::new(pack(&proxy)), tabulated: OnceLock::new(), table, options, band_weights, warnings })
    }

    /// What the user should know about this BSDF (implicit grids, clamped wavelength).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The sampling proxy in use (a snapshot: one query uses one proxy).
    pub fn proxy(&self) -> Proxy {
        let bits = self.proxy.load(Ordering::Relaxed);
        let mut p = Proxy::new(f32::from_bits((bits >> 32) as u32) as f64);
        p.cosine_weight = f32::from_bits(bits as u32);
        p
    }

    /// The tabulated sampling distributions, built now if they are not yet
    /// (shared by the BSDFs on this table). A table that cannot be read
    /// records its error (reported by every query) and samples uniformly.
    pub fn tabulated(&self) -> &Tabulated {
        self.tabulated.get_or_init(|| {
            shared::tabulated(&self.table).unwrap_or_else(|e| {
                self.table.fail(e);
                Arc::new(Tabulated::uniform())
            })
        })
    }

    /// The tabulated distributions if they have been built.
    pub fn tabulated_if_built(&self) -> Option<&Tabulated> {
        self.tabulated.get().map(|t| &**t)
    }

    /// Changes the sampling proxy (a scene parameter update; queries running
    /// meanwhile see the old proxy or the new one, never a mix).
    pub fn set_proxy(&self, proxy: Proxy) {
        self.proxy.store(pack(&proxy), Ordering::Relaxed);
    }

    /// Per kept band, the weight of each colour channel (Rgb and Mono).
    pub fn band_weights(&self) -> &[[f64; 3]] {
        &self.band_weights
    }

    /// Approach directions averaged over at h = n or a = b.
    pub fn degenerate_samples(&self) -> usize {
        (2 * self.table.phi_d.len()).clamp(16, 64)
    }
    /// The table in the layout this BSDF needs.
    pub fn table(&self) -> &Table {
        &self.table
    }
    /// The options the BSDF was opened with.
    pub fn options(&self) -> &Options {
        &self.options
    }

    /// Colour channels per matrix entry.
    pub fn channels(&self) -> usize {
        match self.options.color {
            Color::Spectral => 4,
            Color::Rgb => 3,
            Color::Mono => 1,
        }
    }

    /// Matrix entries per channel: 16 polarized, 1 (intensity) otherwise.
    pub fn entries(&self) -> usize {
        if self.options.polarized {
            16
        } else {
            1
        }
    }

    /// Output values per query, laid out as `out[entry * channels + channel]`.
    pub fn values_per_query(&self) -> usize {
        self.channels() * self.entries()
    }

    /// BSDF value times cosθo. `wavelengths` (nm) is read for spectral
    /// channels; `out` has `values_per_query()` elements and is fully written.
    pub fn eval(&self, wi: [f32; 3], wo: [f32; 3], wavelengths: &[f32; 4], mode: Mode, out: &mut [f32]) {
        out.fill(0.0);
        let (Some(wi), Some(wo)) = (unit(wi), unit(wo)) else { return };
        if wi.z <= 0.0 || wo.z <= 0.0 {
            return;
        }
        self.eval_unit(wi, wo, wavelengths, mode, out);
    }

    fn eval_unit(&self, wi: DVec3, wo: DVec3, wavelengths: &[f32; 4], mode: Mode, out: &mut [f32]) {
        // Light arrives along −a and leaves along b (docs/ARCHITECTURE.md, "Transport modes").
        let (a, b) = match mode {
            Mode::Radiance => (wo, wi),
            Mode::Importance => (wi, wo),
        };
        let nch = self.channels();
        let frame = rusinkiewicz::frame(a, b, 0.0);
        let mut mats = [[0f32; 16]; 4];
        if frame.degenerate {
            // At h = n or a = b the neighbourhood's limit depends on the
            // approach direction wherever the table is not exactly isotropic
            // (measured data at θd = 0 varies with φd): take the mean over
            // approach directions.
            let k = self.degenerate_samples();
            let mut acc = [[0f64; 16]; 4];
            for j in 0..k {
                let psi = 2.0 * std::f64::consts::PI * j as f64 / k as f64;
                let f = rusinkiewicz::frame(a, b, psi);
                self.matrices(a, b, &f, wavelengths, &mut mats);
                for c in 0..nch {
                    for e in 0..16 {
                        acc[c][e] += mats[c][e] as f64 / k as f64;
                    }
                }
            }
            for c in 0..nch {
                mats[c] = std::array::from_fn(|e| acc[c][e] as f32);
            }
        } else {
            self.matrices(a, b, &frame, wavelengths, &mut mats);
        }
        let cos_o = wo.z as f32;
        for (c, m) in mats[..nch].iter().enumerate() {
            for e in 0..self.entries() {
                out[e * nch + c] = m[e] * cos_o;
            }
        }
    }

    /// Per channel, the interpolated matrix, on Mitsuba's Stokes bases when
    /// polarized.
    fn matrices(&self, a: DVec3, b: DVec3, frame: &rusinkiewicz::Frame, wavelengths: &[f32; 4], mats: &mut [[f32; 16]; 4]) {
        let nch = self.channels();
        let corners = self.table.corners(&rusinkiewicz::angles(a, b, frame));
        match (self.options.wavelength, self.options.color) {
            (Some(l), _) => {
                let m = self.table.lookup(&corners, l as f64);
                mats[..nch].fill(m);
            }
            (None, Color::Spectral) => {
                for (m, &l) in mats.iter_mut().zip(wavelengths) {
                    *m = self.table.lookup(&corners, l as f64);
                }
            }
            (None, Color::Rgb | Color::Mono) => {
                let mut acc = [[0f64; 16]; 3];
                for (band, w) in self.band_weights.iter().enumerate() {
                    let m = validate(self.table.band_raw(&corners, band));
                    for c in 0..nch {
                        for e in 0..16 {
                            acc[c][e] += w[c] * m[e] as f64;
                        }
                    }
                }
                for c in 0..nch {
                    mats[c] = std::array::from_fn(|e| acc[c][e] as f32);
                }
            }
        }
        if self.options.polarized {
            // Table frames have their vertical axis in the plane of a and b
            // (paper §4), which works out to
            // x = normalize(d × propagation direction) with d ∝ a − b.
            let x_in = frame.d.cross(a).normalize();
            let x_out = frame.d.cross(b).normalize();
            let r_in = Rotator::between(-a, x_in, stokes_basis(-a));
            let r_out = Rotator::between(b, x_out, stokes_basis(b));
            for m in mats[..nch].iter_mut() {
                rotate_basis(m, r_in, r_out);
            }
        }
    }

    /// Density (solid angle) of `sample` choosing `wo` given `wi`.
    pub fn pdf(&self, wi: [f32; 3], wo: [f32; 3]) -> f32 {
        match (unit(wi), unit(wo)) {
            (Some(wi), Some(wo)) => match self.options.sampling {
                Sampling::Proxy => self.proxy().pdf(wi, wo) as f32,
                Sampling::Tabulated => self.tabulated().pdf(wi, wo) as f32,
            },
            _ => 0.0,
        }
    }

    /// Samples a direction; writes the weight (value / pdf) to `out` and
    /// returns `(wo, pdf)`. A failed sample has pdf 0 and weight 0.
    pub fn sample(&self, wi: [f32; 3], s1: f32, s2: [f32; 2], wavelengths: &[f32; 4], mode: Mode, out: &mut [f32]) -> ([f32; 3], f32) {
        out.fill(0.0);
        let Some(wi) = unit(wi) else { return ([0.0; 3], 0.0) };
        if wi.z <= 0.0 || !(s1.is_finite() && s2[0].is_finite() && s2[1].is_finite()) {
            return ([0.0; 3], 0.0);
        }
        let (wo, pdf) = match self.options.sampling {
            Sampling::Proxy => {
                let proxy = self.proxy();
                let wo = proxy.sample(wi, s1, s2);
                (wo, proxy.pdf(wi, wo))
            }
            Sampling::Tabulated => self.tabulated().sample(wi, s1, s2),
        };
        if !wo.is_finite() {
            return ([0.0; 3], 0.0);
        }
        let wo32 = [wo.x as f32, wo.y as f32, wo.z as f32];
        if !(pdf > 0.0) {
            return (wo32, 0.0);
        }
        self.eval_unit(wi, wo, wavelengths, mode, out);
        let inv = (1.0 / pdf) as f32;
        out.iter_mut().for_each(|v| *v *= inv);
        (wo32, pdf as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rusinkiewicz::{to_directions, HalfDiff};
    use proptest::prelude::*;

    fn spectralon(polarized: bool, color: Color) -> Pbrdf {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf");
        let options = Options {
            alpha_sample: Some(0.1),
            sampling: Sampling::Proxy,
            wavelength: None,
            polarized,
            color,
            precision: Precision::Single,
        };
        Pbrdf::open(&p, options).unwrap()
    }

    const WL: [f32; 4] = [450.0, 520.0, 580.0, 640.0];

    fn eval(b: &Pbrdf, wi: DVec3, wo: DVec3, mode: Mode) -> Vec<f32> {
        let mut out = vec![0.0; b.values_per_query()];
        let f = |v: DVec3| [v.x as f32, v.y as f32, v.z as f32];
        b.eval(f(wi), f(wo), &WL, mode, &mut out);
        out
    }

    fn sph(theta: f64, phi: f64) -> DVec3 {
        DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos())
    }

    proptest! {
        /// Finite over the whole sphere of directions, zero below the horizon.
        #[test]
        fn finite_everywhere(t1 in 0.0f64..std::f64::consts::PI, p1 in -3.2f64..3.2, t2 in 0.0f64..std::f64::consts::PI, p2 in -3.2f64..3.2, imp in any::<bool>()) {
            let b = spectralon(true, Color::Spectral);
            let (wi, wo) = (sph(t1, p1), sph(t2, p2));
            let out = eval(&b, wi, wo, if imp { Mode::Importance } else { Mode::Radiance });
            prop_assert!(out.iter().all(|v| v.is_finite()));
            if wi.z <= 0.0 || wo.z <= 0.0 { prop_assert!(out.iter().all(|&v| v == 0.0)); }
        }

        /// Rotating the whole configuration about the normal changes nothing:
        /// the Stokes bases rotate along (they are defined by the directions).
        #[test]
        fn m00_isotropic(th in 0.05f64..1.0, td in 0.05f64..1.0, pd in -3.0f64..3.0, ph in -3.0f64..3.0) {
            let b = spectralon(true, Color::Spectral);
            let (i0, o0) = to_directions(HalfDiff { theta_h: th, theta_d: td, phi_d: pd }, 0.0);
            let (i1, o1) = to_directions(HalfDiff { theta_h: th, theta_d: td, phi_d: pd }, ph);
            prop_assume!(i0.z > 0.01 && o0.z > 0.01);
            let (x, y) = (eval(&b, o0, i0, Mode::Radiance), eval(&b, o1, i1, Mode::Radiance));
            for c in 0..4 { prop_assert!((x[c] - y[c]).abs() < 1e-5); }
        }
    }

    #[test]
    fn unpolarized_is_m00_and_rgb_is_weighted_bands() {
        let pol = spectralon(true, Color::Spectral);
        let unp = spectralon(false, Color::Spectral);
        let (wi, wo) = (sph(0.5, 0.3), sph(0.7, 2.5));
        let a = eval(&pol, wi, wo, Mode::Radiance);
        let b = eval(&unp, wi, wo, Mode::Radiance);
        assert_eq!(&a[..4], &b[..]);
        let rgb_bsdf = spectralon(false, Color::Rgb);
        let rgb = eval(&rgb_bsdf, wi, wo, Mode::Radiance);
        // Each channel is the band weights applied to M00 at the band centres.
        let bands = rgb_bsdf.table().bands.values().to_vec();
        let mut m00 = Vec::new();
        for chunk in bands.chunks(4) {
            let wl: [f32; 4] = std::array::from_fn(|k| chunk.get(k).copied().unwrap_or(chunk[0]) as f32);
            let mut out = vec![0.0; 4];
            let f = |v: DVec3| [v.x as f32, v.y as f32, v.z as f32];
            unp.eval(f(wi), f(wo), &wl, Mode::Radiance, &mut out);
            m00.extend_from_slice(&out[..chunk.len()]);
        }
        for c in 0..3 {
            let expect: f64 = rgb_bsdf.band_weights().iter().zip(&m00).map(|(w, &m)| w[c] * m as f64).sum();
            assert!((rgb[c] as f64 - expect).abs() <= 1e-5 * expect.abs().max(1e-3), "channel {c}: {} vs {expect}", rgb[c]);
        }
        assert!(rgb.iter().all(|&v| v > 0.0), "{rgb:?}");
    }

    #[test]
    fn degenerate_directions_are_continuous() {
        let b = spectralon(true, Color::Spectral);
        let n = DVec3::Z;
        // (wi, wo, the approach direction that the degenerate choice takes).
        let w = sph(0.6, 1.0);
        let t_w = DVec3::Z.cross(w).normalize().cross(w);
        let mirror = (sph(0.5, 0.0), sph(0.5, std::f64::consts::PI));
        for (wi, wo, along) in [(n, n, DVec3::X), (w, w, t_w), (mirror.0, mirror.1, DVec3::X)] {
            let at = eval(&b, wi, wo, Mode::Radiance);
            assert!(at.iter().all(|v| v.is_finite()) && at[0] > 0.0);
            // The limits from different approach directions (both directions
            // perturbed) differ by the table's own inconsistency at the
            // degenerate node; the value lies among them, near their mean.
            let perturb = |w: DVec3, p: f64, eps: f64| {
                let (u, v) = (along, w.cross(along).normalize());
                (w + (u * p.cos() + v * p.sin()) * eps).normalize()
            };
            let mut around = Vec::new();
            for k in 0..8 {
                for l in 0..8 {
                    let (p, q) = (k as f64 * std::f64::consts::FRAC_PI_4, l as f64 * std::f64::consts::FRAC_PI_4 + 0.1);
                    for eps in [0.3e-6, 3e-6] {
                        around.push(eval(&b, perturb(wi, p, 1e-6), perturb(wo, q, eps), Mode::Radiance));
                    }
                }
            }
            for e in 0..64 {
                let lo = around.iter().map(|x| x[e]).fold(f32::MAX, f32::min);
                let hi = around.iter().map(|x| x[e]).fold(f32::MIN, f32::max);
                let mean = around.iter().map(|x| x[e]).sum::<f32>() / around.len() as f32;
                assert!(at[e] >= lo - 1e-4 && at[e] <= hi + 1e-4, "{wi} {wo} entry {e}: {} not in [{lo}, {hi}]", at[e]);
                assert!((at[e] - mean).abs() <= 1e-4 + 0.5 * (hi - lo), "{wi} {wo} entry {e}: {} vs mean {mean}", at[e]);
            }
        }
        // Non-normalized input evaluates like the normalized direction.
        let (wi, wo) = (sph(0.4, 0.2), sph(0.9, -1.0));
        let (x, y) = (eval(&b, wi * 3.0, wo * 0.01, Mode::Radiance), eval(&b, wi, wo, Mode::Radiance));
        assert!(x.iter().zip(&y).all(|(p, q)| (p - q).abs() <= 1e-6 * q.abs().max(1e-3)));
        // NaN and Inf inputs give zeros.
        let mut out = vec![1.0; 64];
        b.eval([f32::NAN, 0.0, 1.0], [0.0, 0.0, 1.0], &WL, Mode::Radiance, &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
        b.eval([f32::INFINITY, 0.0, 1.0], [0.0, 0.0, 1.0], &WL, Mode::Radiance, &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn sample_weight_is_value_over_pdf() {
        let b = spectralon(true, Color::Spectral);
        let wi = [0.3f32, 0.1, 0.9];
        let mut w = vec![0.0; 64];
        let (wo, pdf) = b.sample(wi, 0.5, [0.3, 0.7], &WL, Mode::Radiance, &mut w);
        assert!(pdf > 0.0);
        let mut v = vec![0.0; 64];
        b.eval(wi, wo, &WL, Mode::Radiance, &mut v);
        assert!((b.pdf(wi, wo) - pdf).abs() < 1e-6 * pdf);
        for e in 0..64 {
            assert!((w[e] * pdf - v[e]).abs() < 1e-5, "{e}");
        }
    }

    /// BSDFs on one file share tables only where the layouts are the same:
    /// whichever options opened the file first, each BSDF answers as if it
    /// were alone (here: on its own copy of the file, which nothing shares).
    #[test]
    fn every_pair_of_option_sets_on_one_file_answers_as_alone() {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf");
        let base = Options {
            alpha_sample: Some(0.1),
            sampling: Sampling::Proxy,
            wavelength: None,
            polarized: true,
            color: Color::Spectral,
            precision: Precision::Single,
        };
        let sets = [
            base,
            Options { wavelength: Some(450.0), ..base },
            Options { wavelength: Some(600.0), ..base },
            Options { wavelength: Some(520.0), polarized: false, ..base },
            Options { precision: Precision::Half, ..base },
            Options { sampling: Sampling::Tabulated, ..base },
            Options { polarized: false, ..base },
            Options { polarized: false, color: Color::Rgb, ..base },
            Options { color: Color::Mono, precision: Precision::Half, ..base },
        ];
        let dir = tempfile::tempdir().unwrap();
        let queries = [(0.3, 0.2, 0.5, 2.0), (1.1, 0.0, 0.2, 0.1), (0.05, 1.0, 1.3, -2.5)];
        let answers = |b: &Pbrdf| {
            let mut v = Vec::new();
            for &(ti, pi, to, po) in &queries {
                v.extend(eval(b, sph(ti, pi), sph(to, po), Mode::Radiance));
                let f = |d: DVec3| [d.x as f32, d.y as f32, d.z as f32];
                v.push(b.pdf(f(sph(ti, pi)), f(sph(to, po))));
            }
            v
        };
        let alone: Vec<Vec<f32>> = sets
            .iter()
            .enumerate()
            .map(|(k, o)| {
                let p = dir.path().join(format!("alone{k}.pbsdf"));
                std::fs::copy(&src, &p).unwrap();
                answers(&Pbrdf::open(&p, *o).unwrap())
            })
            .collect();
        for (i, a) in sets.iter().enumerate() {
            for (j, b) in sets.iter().enumerate() {
                let p = dir.path().join(format!("pair{i}_{j}.pbsdf"));
                std::fs::copy(&src, &p).unwrap();
                let first = Pbrdf::open(&p, *a).unwrap();
                let second = Pbrdf::open(&p, *b).unwrap();
                assert_eq!(answers(&second), alone[j], "options {b:?} opened after {a:?}");
                assert_eq!(answers(&first), alone[i], "options {a:?} opened before {b:?}");
            }
        }
    }

    /// Entries at the largest magnitude a table may hold keep every value
    /// and sample weight finite, in every colour mode and sampler.
    #[test]
    fn entries_at_the_limit_give_finite_values_and_weights() {
        use crate::grid::Axis;
        use std::f64::consts::PI;
        let axis = |n: usize, hi: f64| Axis::new((0..n).map(|i| hi * i as f64 / (n - 1) as f64).collect()).unwrap();
        let n = 4 * 4 * 4 * 2;
        let lim = crate::storage::MAX_ENTRY;
        let values: Vec<f32> = (0..n * 16)
            .map(|i| {
                if i % 16 == 0 {
                    lim
                } else if i % 3 == 0 {
                    -lim
                } else {
                    lim
                }
            })
            .collect();
        let table = Arc::new(
            Table::from_vec(axis(4, 2.0 * PI), axis(4, PI / 2.0), axis(4, PI / 2.0), Axis::new(vec![450.0, 650.0]).unwrap(), values)
                .unwrap(),
        );
        let mut rng = 1u64;
        let mut u = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((rng >> 40) as f32 + 0.5) / (1u64 << 24) as f32
        };
        for color in [Color::Spectral, Color::Rgb, Color::Mono] {
            for (sampling, alpha) in [(Sampling::Proxy, Some(0.01)), (Sampling::Proxy, Some(1.0)), (Sampling::Tabulated, None)] {
                let o = Options { alpha_sample: alpha, sampling, wavelength: None, polarized: true, color, precision: Precision::Single };
                let b = Pbrdf::new(table.clone(), o).unwrap();
                let mut out = vec![0.0; b.values_per_query()];
                for _ in 0..2000 {
                    let wi = sph(1.55 * u() as f64, 2.0 * PI * u() as f64);
                    let wi = [wi.x as f32, wi.y as f32, wi.z as f32];
                    let (wo, pdf) = b.sample(wi, u(), [u(), u()], &WL, Mode::Radiance, &mut out);
                    assert!(pdf.is_finite() && out.iter().all(|v| v.is_finite()), "{color:?} {sampling:?} {alpha:?}: {wi:?} -> {wo:?}");
                    b.eval(wi, wo, &WL, Mode::Importance, &mut out);
                    assert!(out.iter().all(|v| v.is_finite()), "{color:?}: eval {wi:?} {wo:?}");
                }
            }
        }
    }
}
