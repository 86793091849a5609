//! Single queries: eval, pdf and sample of one direction pair.

use super::arrays::Arrays;
use super::handle::PbrdfBsdf;
use super::result::{code_of, guard, Fail, PbrdfResult};
use crate::bsdf::{Color, Mode, Pbrdf};

/// The transport mode of a query.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfMode {
    /// Light arrives along −wo and leaves along wi (camera paths).
    Radiance = 0,
    /// Light arrives along −wi and leaves along wo (light paths).
    Importance = 1,
}

/// Transport modes are passed as `PbrdfMode` values in a u32 (an invalid
/// value must not become an invalid Rust enum).
pub(crate) fn mode(m: u32) -> Result<Mode, Fail> {
    match m {
        x if x == PbrdfMode::Radiance as u32 => Ok(Mode::Radiance),
        x if x == PbrdfMode::Importance as u32 => Ok(Mode::Importance),
        _ => Err(Fail::argument(format!("unknown transport mode {m}"))),
    }
}

unsafe fn arr<const N: usize>(p: *const f32) -> Option<[f32; N]> {
    (!p.is_null()).then(|| *(p as *const [f32; N]))
}

pub(crate) fn needs_wavelengths(b: &Pbrdf) -> bool {
    b.options().color == Color::Spectral && b.options().wavelength.is_none()
}

fn wavelengths_or_default(b: &Pbrdf, wl: Option<[f32; 4]>) -> Option<[f32; 4]> {
    match wl {
        Some(w) => Some(w),
        None if !needs_wavelengths(b) => Some([0.0; 4]),
        None => None,
    }
}

/// After a query: the table's error if a lookup ran into one (an infinite
/// entry, the file changed on disk), naming the file.
pub(crate) fn table_status(b: &PbrdfBsdf) -> Result<(), Fail> {
    match b.bsdf.table().error() {
        Some(e) => Err(Fail { code: code_of(&e.kind), message: e.to_string() }),
        None => Ok(()),
    }
}

/// Evaluates BSDF·cosθo for one direction pair. `wavelengths` (4 floats) may
/// be null unless the handle is spectral without a fixed wavelength. Writes
/// `values_per_query` floats to `out`, laid out `out[entry * channels + channel]`
/// with entry = row * 4 + column of the Mueller matrix.
///
/// # Safety
/// Pointers must be valid for the sizes above.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_eval(
    bsdf: *const PbrdfBsdf,
    wi: *const f32,
    wo: *const f32,
    wavelengths: *const f32,
    mode_: u32,
    out: *mut f32,
) -> PbrdfResult {
    guard("pbrdf_eval", || {
        let m = mode(mode_)?;
        let null = || Fail::null("pbrdf_eval");
        let (Some(b), Some(wi), Some(wo)) = (bsdf.as_ref(), arr::<3>(wi), arr::<3>(wo)) else { return Err(null()) };
        let wl = wavelengths_or_default(&b.bsdf, arr::<4>(wavelengths)).ok_or_else(null)?;
        let out = Arrays::new("pbrdf_eval").output(out, b.bsdf.values_per_query())?;
        b.bsdf.eval(wi, wo, &wl, m, out);
        table_status(b)
    })
}

/// Density (solid angle) of `pbrdf_sample` choosing `wo` given `wi`.
///
/// # Safety
/// Pointers must be valid (`wi`, `wo`: 3 floats).
#[no_mangle]
pub unsafe extern "C" fn pbrdf_pdf(bsdf: *const PbrdfBsdf, wi: *const f32, wo: *const f32, pdf: *mut f32) -> PbrdfResult {
    guard("pbrdf_pdf", || {
        let (Some(b), Some(wi), Some(wo), Some(pdf)) = (bsdf.as_ref(), arr::<3>(wi), arr::<3>(wo), pdf.as_mut()) else {
            return Err(Fail::null("pbrdf_pdf"));
        };
        *pdf = b.bsdf.pdf(wi, wo);
        // Tabulated sampling reads the table when its distributions are built.
        table_status(b)
    })
}

/// Samples an outgoing direction for `wi` from `sample1` and `sample2`
/// (2 floats) in [0, 1). Writes the direction (3 floats), its pdf (0 when the
/// sample failed) and the weight value/pdf (`values_per_query` floats).
///
/// # Safety
/// Pointers must be valid for the sizes above.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_sample(
    bsdf: *const PbrdfBsdf,
    wi: *const f32,
    sample1: f32,
    sample2: *const f32,
    wavelengths: *const f32,
    mode_: u32,
    wo_out: *mut f32,
    pdf_out: *mut f32,
    weight_out: *mut f32,
) -> PbrdfResult {
    guard("pbrdf_sample", || {
        let m = mode(mode_)?;
        let null = || Fail::null("pbrdf_sample");
        let (Some(b), Some(wi), Some(s2)) = (bsdf.as_ref(), arr::<3>(wi), arr::<2>(sample2)) else { return Err(null()) };
        let wl = wavelengths_or_default(&b.bsdf, arr::<4>(wavelengths)).ok_or_else(null)?;
        let mut a = Arrays::new("pbrdf_sample");
        let (wo_out, pdf_out) = (a.output(wo_out, 3)?, a.output(pdf_out, 1)?);
        let w = a.output(weight_out, b.bsdf.values_per_query())?;
        let (wo, p) = b.bsdf.sample(wi, sample1, s2, &wl, m, w);
        wo_out.copy_from_slice(&wo);
        pdf_out[0] = p;
        table_status(b)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::handle::{pbrdf_bsdf_error, pbrdf_bsdf_free, pbrdf_options_default};
    use crate::ffi::test_util::{last_error, open, SPECTRALON};
    use std::ffi::{c_char, CStr};

    #[test]
    fn eval_and_refusals() {
        let (r, h, _) = open(SPECTRALON, pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok);
        unsafe {
            let mut out = [0f32; 64];
            let (wi, wo, wl) = ([0.2f32, 0.0, 1.0], [-0.3f32, 0.1, 1.0], [450f32, 500.0, 550.0, 600.0]);
            assert_eq!(pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), PbrdfMode::Radiance as u32, out.as_mut_ptr()), PbrdfResult::Ok);
            assert!(out[0] > 0.0);
            // Spectral without wavelengths is refused, not guessed.
            assert_eq!(pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), std::ptr::null(), 0, out.as_mut_ptr()), PbrdfResult::NullArgument);
            assert!(last_error().contains("pbrdf_eval"));
            assert_eq!(pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), 9, out.as_mut_ptr()), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("transport mode 9"));
            assert_eq!(pbrdf_eval(std::ptr::null(), wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), 0, out.as_mut_ptr()), PbrdfResult::NullArgument);
            pbrdf_bsdf_free(h);
        }
    }

    #[test]
    fn an_infinite_entry_is_reported_by_the_query_that_reaches_it() {
        use crate::tensor_file::{write, Dtype};
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("inf.pbsdf");
        // Infinite entries in the θd = π/2 rows only (3 × 3 × 2 nodes, implicit grids).
        let mut m = vec![0.5f32; 3 * 3 * 2 * 16];
        for p in 0..3 {
            m[((p * 3 + 2) * 2 + 1) * 16] = f32::INFINITY;
        }
        let b: Vec<u8> = m.iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("M", Dtype::F32, &[3, 3, 2, 1, 4, 4], &b)]).unwrap();
        let (r, h, msg) = open(p.to_str().unwrap(), pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok, "{msg}");
        let wl = [500f32; 4];
        let mut out = [0f32; 64];
        unsafe {
            // Near θd = 0 the lookup stays in rows with finite entries.
            let (wi, wo) = ([0.01f32, 0.0, 1.0], [-0.01f32, 0.0, 1.0]);
            assert_eq!(pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), 0, out.as_mut_ptr()), PbrdfResult::Ok);
            assert!((out[0] - 0.5).abs() < 1e-4, "{}", out[0]);
            // A grazing pair reaches θd = π/2 in the last φd row.
            let (wi, wo) = ([0.0f32, 1.0, 0.05], [0.0f32, -1.0, 0.05]);
            let r = pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), 0, out.as_mut_ptr());
            assert_eq!(r, PbrdfResult::InvalidTable);
            assert!(out.iter().all(|v| v.is_finite()));
            let mut buf = [0 as c_char; 512];
            assert_eq!(pbrdf_bsdf_error(h, buf.as_mut_ptr(), buf.len()), PbrdfResult::InvalidTable);
            let e = CStr::from_ptr(buf.as_ptr()).to_string_lossy().into_owned();
            assert!(e.contains("inf.pbsdf") && e.contains("infinite") && e.contains(", 2, 1, 0, 0, 0]"), "{e}");
            assert_eq!(last_error(), e);
            pbrdf_bsdf_free(h);
        }
    }
}
