//! The table handed to another implementation of the lookup (the plugin's
//! JIT kernels), with everything needed to reproduce `pbrdf_eval` exactly.

use super::handle::{PbrdfBsdf, PbrdfPrecision};
use super::result::{guard, Fail, PbrdfResult};
use crate::bsdf::Sampling;
use crate::grid::{Axis, Spacing};
use crate::storage::{integrate_colour, Entries};
use crate::tabulated;

/// How an axis's cell is found (`PbrdfAxis::spacing`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfSpacing {
    /// `i = floor((x − values[0])·inv_step)`.
    Uniform = 0,
    /// Matusik's square mapping, `i = floor(√x·inv_step)`.
    Square = 1,
    /// Binary search.
    Irregular = 2,
}

/// A grid axis of a table view.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfAxis {
    /// `len` node values (owned by the handle).
    pub values: *const f64,
    /// Number of nodes.
    pub len: usize,
    /// A `PbrdfSpacing`. Either O(1) guess (clamped to [0, len − 2]) is
    /// then settled by the rule "largest i ≤ len − 2 with values[i] < x" in
    /// one step each way: the core only reports these spacings where that is
    /// exact for every x.
    pub spacing: u32,
    /// Scale from x (uniform: x − values[0]; square: √x) to a fractional index.
    pub inv_step: f64,
}

/// The table as held by a handle. Pointers stay valid while the handle
/// lives, and `data` until `pbrdf_bsdf_release_table`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfTableView {
    /// φd, θd, θh and the kept bands (nm).
    pub axes: [PbrdfAxis; 4],
    /// Matrix entries per node (16 or 1: M00 only).
    pub entries: usize,
    /// Element strides of φd, θd, θh and band.
    pub strides: [usize; 4],
    /// `len` elements of type `precision` (a `PbrdfPrecision`: f32 or IEEE half).
    pub data: *const core::ffi::c_void,
    /// Number of elements of `data`.
    pub len: usize,
    /// A `PbrdfPrecision`: the element type of `data`.
    pub precision: u32,
    /// Rgb and Mono handles: 3 weights (f64) per kept band, channel-minor;
    /// else null. Null for an Rgb or Mono handle means the view is
    /// pre-integrated (see `pbrdf_bsdf_table`).
    pub band_weights: *const f64,
    /// Approach directions averaged over where the frame is degenerate
    /// (h = n or a = b), at ψ = 2πj/k: `b` = (−sin ψ, cos ψ, 0) when h = n,
    /// `d` = t·cos ψ + b·sin ψ when a = b.
    pub degenerate_samples: usize,
    /// The table the view shows, the same for every handle that shares it
    /// (a file and layout are opened once per process): two views with the
    /// same identity, `len`, `precision` and `band_weights` (null or not)
    /// hold the same values, so a copy made from one serves the others.
    /// Unique among the tables alive: valid while a handle on it lives.
    pub identity: u64,
}

/// Channel indices 0, 1, 2 as the axis of a pre-integrated view.
static CHANNELS: [f64; 3] = [0.0, 1.0, 2.0];

fn channel_axis(channels: usize) -> PbrdfAxis {
    PbrdfAxis { values: CHANNELS.as_ptr(), len: channels, spacing: PbrdfSpacing::Uniform as u32, inv_step: 1.0 }
}

fn axis(a: &Axis) -> PbrdfAxis {
    PbrdfAxis {
        values: a.values().as_ptr(),
        len: a.len(),
        spacing: match a.spacing() {
            Spacing::Uniform => PbrdfSpacing::Uniform,
            Spacing::Square => PbrdfSpacing::Square,
            Spacing::Irregular => PbrdfSpacing::Irregular,
        } as u32,
        inv_step: a.inv_step(),
    }
}

/// Fills `view` with the handle's table, every entry checked. A table read
/// on demand is read from the file in full now into a copy owned by the
/// handle (free it with `pbrdf_bsdf_release_table` once copied elsewhere);
/// a converted table is handed out in place. Fails with the file's problem
/// (an infinite entry, a file changed on disk).
///
/// Rgb and Mono handles without a fixed wavelength, in single precision, get
/// the bands pre-integrated into their colour channels when that is exact
/// (every entry finite, every M00 ≥ 0): axis 3 then counts the channels
/// (values 0, 1, 2; 3 for Rgb, 1 for Mono), entries are
/// `Σ_b w[b][c]·M_b` (a lookup interpolates a channel like a band and applies
/// no NaN or M00 rule), and `band_weights` is null. A query then reads 3 or
/// 1 slices instead of one per band, and agrees with `pbrdf_eval` up to f32
/// rounding of the sums.
///
/// Lifetime: the view's pointers are owned by the handle. Each successful
/// call opens a view and each `pbrdf_bsdf_release_table` closes one: `data`
/// stays valid until the last open view is released (so one thread's
/// release never invalidates another's view) or `pbrdf_bsdf_free`, the
/// other pointers until `pbrdf_bsdf_free`. While any view is open, a call
/// returns the same view (the same pointers); after the last release, a new
/// copy.
///
/// # Safety
/// `bsdf` and `view` must be valid pointers.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_table(bsdf: *const PbrdfBsdf, view: *mut PbrdfTableView) -> PbrdfResult {
    guard("pbrdf_bsdf_table", || {
        let (Some(b), Some(view)) = (bsdf.as_ref(), view.as_mut()) else { return Err(Fail::null("pbrdf_bsdf_table")) };
        let t = b.bsdf.table();
        let mut views = b.copy.lock().unwrap_or_else(|e| e.into_inner());
        if views.open == 0 {
            views.held = hold(b)?;
        }
        let held = &views.held;
        let (axis3, entries) = (axis(&t.bands), t.entries());
        let w = b.bsdf.band_weights();
        let mut v = PbrdfTableView {
            axes: [axis(&t.phi_d), axis(&t.theta_d), axis(&t.theta_h), axis3],
            entries,
            strides: t.strides(),
            data: std::ptr::null(),
            len: t.len(),
            precision: PbrdfPrecision::Single as u32,
            band_weights: if w.is_empty() { std::ptr::null() } else { w.as_ptr() as *const f64 },
            degenerate_samples: b.bsdf.degenerate_samples(),
            identity: t as *const _ as usize as u64,
        };
        match held.as_ref() {
            Some(Held::Integrated(values)) => {
                let channels = b.bsdf.channels();
                let [_, nd, nh, _] = t.shape();
                v.axes[3] = channel_axis(channels);
                v.strides = [nd * nh * channels * entries, nh * channels * entries, channels * entries, entries];
                v.data = values.as_ptr() as *const core::ffi::c_void;
                v.len = values.len();
                v.band_weights = std::ptr::null();
            }
            Some(Held::Copy(values)) => v.data = values.as_ptr() as *const core::ffi::c_void,
            None => match t.entries_in_memory() {
                Some(Entries::Single(values)) => v.data = values.as_ptr() as *const core::ffi::c_void,
                Some(Entries::Half(values)) => {
                    v.data = values.as_ptr() as *const core::ffi::c_void;
                    v.precision = PbrdfPrecision::Half as u32;
                }
                None => return Err(Fail::argument("pbrdf_bsdf_table: the table is not in memory")),
            },
        }
        *view = v;
        views.open += 1; // a view handed out: only a successful call opens one
        Ok(())
    })
}

/// The views `pbrdf_bsdf_table` opened and not yet released, and the copy
/// they point to.
#[derive(Default)]
pub(crate) struct Views {
    pub(crate) held: Option<Held>,
    pub(crate) open: usize,
}

/// What `pbrdf_bsdf_table` hands out besides the table held in memory.
pub(crate) enum Held {
    /// The whole table read from the file (it was read on demand).
    Copy(Vec<f32>),
    /// The bands integrated into the colour channels.
    Integrated(Vec<f32>),
}

/// The copy a view of `b` needs, if any: always made from the table as held,
/// never from an earlier view.
fn hold(b: &PbrdfBsdf) -> Result<Option<Held>, Fail> {
    let t = b.bsdf.table();
    let copy = t.read_all()?;
    let w = b.bsdf.band_weights();
    if !w.is_empty() && b.bsdf.options().wavelength.is_none() {
        let values = match (copy.as_deref(), t.entries_in_memory()) {
            (Some(v), _) | (None, Some(Entries::Single(v))) => Some(v),
            _ => None,
        };
        if let Some(integrated) = values.and_then(|v| integrate_colour(v, t.entries(), w, b.bsdf.channels())) {
            return Ok(Some(Held::Integrated(integrated)));
        }
    }
    Ok(copy.map(Held::Copy))
}

/// Closes a view `pbrdf_bsdf_table` opened; the last one's release frees the
/// copy they point to (of a table read on demand, or integrated into colour
/// channels), whose `data` is invalid afterwards. A release with no view
/// open does nothing.
///
/// # Safety
/// `bsdf` must be a valid handle.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_release_table(bsdf: *const PbrdfBsdf) -> PbrdfResult {
    guard("pbrdf_bsdf_release_table", || {
        let Some(b) = bsdf.as_ref() else { return Err(Fail::null("pbrdf_bsdf_release_table")) };
        let mut views = b.copy.lock().unwrap_or_else(|e| e.into_inner());
        views.open = views.open.saturating_sub(1);
        if views.open == 0 {
            views.held = None;
        }
        Ok(())
    })
}

/// The tabulated sampling distributions of a handle (`PbrdfSampling::Tabulated`),
/// for another implementation of `pbrdf_sample` / `pbrdf_pdf`. Pointers stay
/// valid while the handle lives. Layout and rules (rust/src/tabulated.rs),
/// with vers(v) = (v.x² + v.y²)/(1 + v.z) = 1 − cos θ: a query's
/// t = clamp(√vers(wi)·n_theta_i − ½, 0, n_theta_i − 1) gives the lower
/// slice min(⌊t⌋, n_theta_i − 2) and the upper one's weight t − lower; the
/// half vector's θh bin is k = min(⌊n_theta_h·vers(h)^¼⌋, n_theta_h − 1)
/// and its φh bin (φh in [−π, π) from wi's azimuth)
/// j = min(⌊(φh + π)·n_phi/(2π)⌋, n_phi − 1). Samples keep `margin` (a
/// fraction of the cell) inside their cell; a tabulated sample's pdf is its
/// cell's.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfTabulatedView {
    /// Slices in θi.
    pub n_theta_i: usize,
    /// θh bins.
    pub n_theta_h: usize,
    /// φh bins.
    pub n_phi: usize,
    /// 1 − cos θh at the `n_theta_h + 1` bin edges.
    pub vers_edges: *const f64,
    /// Per slice, the marginal CDF over θh bins (`n_theta_h + 1` values from 0 to 1).
    pub marginal: *const f32,
    /// Per slice and θh bin, the conditional CDF over φh bins (`n_phi + 1` values).
    pub conditional: *const f32,
    /// Per slice, θh bin and φh bin, the density over the half vector's solid angle.
    pub density: *const f32,
    /// Probability of the cosine-weighted lobe.
    pub cosine_weight: f32,
    /// The fraction of a cell a sample keeps from its edges.
    pub margin: f64,
}

/// Fills `view` with the handle's tabulated sampling distributions, building
/// them now if no handle on the same table has (one parallel pass over the
/// table). Fails with the table's problem (an infinite entry, a file
/// changed on disk) or if the handle samples with the proxy.
///
/// # Safety
/// `bsdf` and `view` must be valid pointers.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_tabulated(bsdf: *const PbrdfBsdf, view: *mut PbrdfTabulatedView) -> PbrdfResult {
    guard("pbrdf_bsdf_tabulated", || {
        let (Some(b), Some(view)) = (bsdf.as_ref(), view.as_mut()) else { return Err(Fail::null("pbrdf_bsdf_tabulated")) };
        if b.bsdf.options().sampling != Sampling::Tabulated {
            return Err(Fail::argument("pbrdf_bsdf_tabulated: the handle samples with the proxy"));
        }
        let d = b.bsdf.tabulated();
        if let Some(e) = b.bsdf.table().error() {
            return Err(e.clone().into());
        }
        let v = d.view();
        *view = PbrdfTabulatedView {
            n_theta_i: tabulated::N_THETA_I,
            n_theta_h: tabulated::N_THETA_H,
            n_phi: tabulated::N_PHI,
            vers_edges: v.vers_edges.as_ptr(),
            marginal: v.marginal.as_ptr(),
            conditional: v.conditional.as_ptr(),
            density: v.density.as_ptr(),
            cosine_weight: tabulated::COSINE_WEIGHT,
            margin: tabulated::MARGIN,
        };
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::handle::{pbrdf_bsdf_free, pbrdf_options_default, PbrdfOptions};
    use crate::ffi::test_util::{last_error, open, SPECTRALON};

    #[test]
    fn tabulated_view_or_an_error() {
        use crate::ffi::handle::PbrdfSampling;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        std::fs::copy(SPECTRALON, &p).unwrap();
        let mut view = std::mem::MaybeUninit::<PbrdfTabulatedView>::uninit();
        let (r, h, m) = open(SPECTRALON, pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        unsafe {
            assert_eq!(pbrdf_bsdf_tabulated(h, view.as_mut_ptr()), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("proxy"));
            pbrdf_bsdf_free(h);
        }
        let opts = PbrdfOptions { sampling: PbrdfSampling::Tabulated as u32, ..pbrdf_options_default() };
        let (r, h, m) = open(p.to_str().unwrap(), opts);
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        unsafe {
            assert_eq!(pbrdf_bsdf_tabulated(h, view.as_mut_ptr()), PbrdfResult::Ok);
            let v = view.assume_init();
            let (ni, nh, np) = (v.n_theta_i, v.n_theta_h, v.n_phi);
            let marginal = std::slice::from_raw_parts(v.marginal, ni * (nh + 1));
            assert!(marginal.chunks(nh + 1).all(|c| c[0] == 0.0 && c[nh] == 1.0));
            assert_eq!(std::slice::from_raw_parts(v.density, ni * nh * np).len(), 32 * 128 * 64);
            assert!(v.cosine_weight > 0.0 && v.margin > 0.0);
            pbrdf_bsdf_free(h);
        }
        // A handle on a file truncated before the build: the error names the file.
        let (_, h, _) = open(p.to_str().unwrap(), opts);
        std::fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(1000).unwrap();
        unsafe {
            assert_eq!(pbrdf_bsdf_tabulated(h, view.as_mut_ptr()), PbrdfResult::FileChanged);
            let e = last_error();
            assert!(e.contains("t.pbsdf") && e.contains("changed on disk"), "{e}");
            pbrdf_bsdf_free(h);
        }
    }

    /// A second call returns the first view (the copy is never integrated
    /// again); after a release, a view equal to the first one.
    #[test]
    fn repeated_calls_return_the_same_view_in_every_colour_mode() {
        use crate::ffi::handle::PbrdfColor;
        for (color, polarized, expect_channels) in
            [(PbrdfColor::Spectral, true, 5), (PbrdfColor::Rgb, true, 3), (PbrdfColor::Mono, true, 1), (PbrdfColor::Rgb, false, 3)]
        {
            let (r, h, m) = open(SPECTRALON, PbrdfOptions { color: color as u32, polarized: polarized as u8, ..pbrdf_options_default() });
            assert_eq!(r, PbrdfResult::Ok, "{m}");
            let view = || unsafe {
                let mut v = std::mem::MaybeUninit::<PbrdfTableView>::uninit();
                assert_eq!(pbrdf_bsdf_table(h, v.as_mut_ptr()), PbrdfResult::Ok, "{}", last_error());
                let v = v.assume_init();
                let data = std::slice::from_raw_parts(v.data as *const f32, v.len).to_vec();
                (v, data)
            };
            let (a, da) = view();
            let (b, db) = view();
            let e = if polarized { 16 } else { 1 };
            assert_eq!((a.axes[3].len, a.len), (expect_channels, 22 * 9 * 9 * expect_channels * e), "{color:?}");
            assert_eq!((a.data, a.len, a.strides, a.axes[3].len), (b.data, b.len, b.strides, b.axes[3].len), "{color:?}");
            assert!(da.iter().zip(&db).all(|(x, y)| x.to_bits() == y.to_bits()));
            unsafe { assert_eq!(pbrdf_bsdf_release_table(h), PbrdfResult::Ok) };
            let (c, dc) = view();
            assert_eq!((c.len, c.strides, c.axes[3].len), (a.len, a.strides, a.axes[3].len), "{color:?}");
            assert!(da.iter().zip(&dc).all(|(x, y)| x.to_bits() == y.to_bits()), "{color:?}");
            unsafe { pbrdf_bsdf_free(h) };
        }
    }

    /// Handles on one file and layout show one table (one identity); another
    /// layout (M00 only) or another file, another.
    #[test]
    fn views_of_one_table_share_its_identity() {
        let identity = |path: &str, polarized: bool| {
            let (r, h, m) = open(path, PbrdfOptions { polarized: polarized as u8, ..pbrdf_options_default() });
            assert_eq!(r, PbrdfResult::Ok, "{m}");
            let mut v = std::mem::MaybeUninit::<PbrdfTableView>::uninit();
            unsafe { assert_eq!(pbrdf_bsdf_table(h, v.as_mut_ptr()), PbrdfResult::Ok, "{}", last_error()) };
            (h, unsafe { v.assume_init() }.identity)
        };
        let dir = tempfile::tempdir().unwrap();
        let other = dir.path().join("other.pbsdf");
        std::fs::copy(SPECTRALON, &other).unwrap();
        let (a, ia) = identity(SPECTRALON, true);
        let (b, ib) = identity(SPECTRALON, true);
        let (c, ic) = identity(SPECTRALON, false);
        let (d, id) = identity(other.to_str().unwrap(), true);
        assert!(ia != 0 && ia == ib && ic != ia && id != ia, "{ia} {ib} {ic} {id}");
        for h in [a, b, c, d] {
            unsafe { pbrdf_bsdf_free(h) };
        }
    }

    #[test]
    fn a_copy_of_the_loaded_contents_or_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        std::fs::copy(SPECTRALON, &p).unwrap();
        let (r, h, m) = open(p.to_str().unwrap(), pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        let expect = std::fs::read(&p).unwrap();
        let mut view = std::mem::MaybeUninit::<PbrdfTableView>::uninit();
        unsafe {
            assert_eq!(pbrdf_bsdf_table(h, view.as_mut_ptr()), PbrdfResult::Ok);
            let v = view.assume_init();
            assert_eq!((v.len, v.entries, v.precision), (22 * 9 * 9 * 5 * 16, 16, 0));
            let data = std::slice::from_raw_parts(v.data as *const f32, v.len);
            // The field M ends the file: the copy is its last bytes.
            let tail: Vec<f32> = expect[expect.len() - 4 * v.len..].chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
            assert!(data.iter().zip(&tail).all(|(a, b)| a.to_bits() == b.to_bits()));
            // A second view (another thread's) keeps the copy when the first is released.
            let mut second = std::mem::MaybeUninit::<PbrdfTableView>::uninit();
            assert_eq!(pbrdf_bsdf_table(h, second.as_mut_ptr()), PbrdfResult::Ok);
            assert_eq!(second.assume_init().data, v.data, "the same view while one is open");
            assert_eq!(pbrdf_bsdf_release_table(h), PbrdfResult::Ok);
            assert!((*h).copy.lock().unwrap().held.is_some(), "released while a view was open");
            assert!(data.iter().zip(&tail).all(|(a, b)| a.to_bits() == b.to_bits()));
            assert_eq!(pbrdf_bsdf_release_table(h), PbrdfResult::Ok);
            assert!((*h).copy.lock().unwrap().held.is_none(), "the last release frees the copy");
            assert_eq!(pbrdf_bsdf_release_table(h), PbrdfResult::Ok, "a release with none open does nothing");
            // Truncated before the upload: an error naming the file, not SIGBUS.
            std::fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(1000).unwrap();
            assert_eq!(pbrdf_bsdf_table(h, view.as_mut_ptr()), PbrdfResult::FileChanged);
            let e = last_error();
            assert!(e.contains("t.pbsdf") && e.contains("changed on disk"), "{e}");
            pbrdf_bsdf_free(h);
        }
    }

    #[test]
    fn colour_handles_get_their_bands_integrated_where_that_is_exact() {
        use crate::ffi::handle::PbrdfColor;
        let mut o = pbrdf_options_default();
        o.color = PbrdfColor::Rgb as u32;
        let (r, h, m) = open(SPECTRALON, o);
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        let mut view = std::mem::MaybeUninit::<PbrdfTableView>::uninit();
        unsafe {
            assert_eq!(pbrdf_bsdf_table(h, view.as_mut_ptr()), PbrdfResult::Ok);
            let v = view.assume_init();
            assert!(v.band_weights.is_null() && v.axes[3].len == 3 && v.len == 22 * 9 * 9 * 3 * 16);
            let data = std::slice::from_raw_parts(v.data as *const f32, v.len);
            // Node (3, 4, 5), channel c, entry e against the per-band values and weights.
            let b = &(*h).bsdf;
            let t = b.table();
            let raw = t.read_all().unwrap().unwrap();
            let node = (3 * 9 + 4) * 9 + 5;
            for c in 0..3 {
                for e in [0, 5, 11] {
                    let expect: f64 = (0..5).map(|k| b.band_weights()[k][c] * raw[(node * 5 + k) * 16 + e] as f64).sum();
                    let got = data[node * v.strides[2] + c * v.strides[3] + e] as f64;
                    assert!((got - expect).abs() <= 1e-7 * expect.abs().max(1e-3), "{c} {e}: {got} vs {expect}");
                }
            }
            pbrdf_bsdf_free(h);
        }
        // A negative M00 somewhere: per-band clamping would differ, so the view keeps the bands.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("neg.pbsdf");
        let mut bytes = std::fs::read(SPECTRALON).unwrap();
        let at = bytes.len() - 4 * 22 * 9 * 9 * 5 * 16 + 4 * 16 * 100;
        bytes[at..at + 4].copy_from_slice(&(-0.5f32).to_le_bytes());
        std::fs::write(&p, bytes).unwrap();
        let (r, h, m) = open(p.to_str().unwrap(), o);
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        unsafe {
            assert_eq!(pbrdf_bsdf_table(h, view.as_mut_ptr()), PbrdfResult::Ok);
            let v = view.assume_init();
            assert!(!v.band_weights.is_null() && v.axes[3].len == 5);
            pbrdf_bsdf_free(h);
        }
    }
}
