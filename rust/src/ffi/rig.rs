//! The capture rig's Mueller solvers (paper Eq. 4 and Azzam's Fourier
//! method) on per-pixel intensity stacks.

use super::arrays::Arrays;
use super::result::{free_handle, guard, Fail, PbrdfResult};
use crate::polarimetry::{solve_pixels, Azzam, Design, Setting};

/// A least-squares Mueller reconstruction for one set of retarder settings
/// of the dual-rotating-retarder rig (paper Eq. 4).
pub struct PbrdfDesign {
    design: Design,
}

/// Facts about a design.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PbrdfDesignInfo {
    /// Number of retarder settings K.
    pub settings: usize,
    /// Rank of the K × 16 design matrix; below 16 the reconstruction is the
    /// minimum-norm solution and some entries are not determined.
    pub rank: usize,
    /// σ_max / σ_min of the design matrix (infinite when rank-deficient).
    pub condition: f64,
    /// The singular values of the design matrix, largest first.
    pub singular_values: [f64; 16],
}

unsafe fn settings_from(
    call: &str,
    thetas: *const f64,
    k: usize,
    ratio: f64,
    delta_light: f64,
    delta_camera: f64,
) -> Result<Vec<Setting>, Fail> {
    if k == 0 {
        return Err(Fail::argument(format!("{call}: needs at least one retarder setting (k = 0)")));
    }
    let t = Arrays::new(call).input(thetas, k)?;
    if !t.iter().chain([&ratio, &delta_light, &delta_camera]).all(|x| x.is_finite()) {
        return Err(Fail::argument(format!("{call}: angles, ratio and retardances must be finite")));
    }
    Ok(t.iter().map(|&x| Setting::dual_rotating(x, ratio, delta_light, delta_camera)).collect())
}

/// Builds the least-squares solver for K light-side retarder angles
/// `thetas` (radians), camera-side angles `ratio * theta`, and the two
/// retardances (π/2 for ideal quarter-wave plates). Singular directions with
/// σ < `rcond`·σ_max are dropped (truncated SVD); `rcond` ≤ 1e-6 keeps every
/// direction that is not numerically zero (plain least squares).
///
/// # Safety
/// `thetas` must hold `k` doubles; `out` must be valid.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_new(
    thetas: *const f64,
    k: usize,
    ratio: f64,
    delta_light: f64,
    delta_camera: f64,
    rcond: f64,
    out: *mut *mut PbrdfDesign,
) -> PbrdfResult {
    guard("pbrdf_design_new", || {
        let Some(out) = out.as_mut() else { return Err(Fail::null("pbrdf_design_new")) };
        *out = std::ptr::null_mut();
        let s = settings_from("pbrdf_design_new", thetas, k, ratio, delta_light, delta_camera)?;
        if !(rcond.is_finite() && (0.0..1.0).contains(&rcond)) {
            return Err(Fail::argument(format!("pbrdf_design_new: rcond must be in [0, 1), got {rcond}")));
        }
        *out = Box::into_raw(Box::new(PbrdfDesign { design: Design::from_rows(s.iter().map(Setting::row).collect(), rcond) }));
        Ok(())
    })
}

/// Builds the least-squares solver for arbitrary optics settings: `rows`
/// holds K design rows of 16 doubles (row-major), row k's entry 4i + j the
/// coefficient of M_ij in the k-th intensity (aᵢ·pⱼ, with p the Stokes vector
/// the light's optics emit and a the first row of the camera's optics'
/// Mueller matrix). `rcond` as for `pbrdf_design_new`.
///
/// # Safety
/// `rows` must hold `16 * k` doubles; `out` must be valid.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_from_rows(rows: *const f64, k: usize, rcond: f64, out: *mut *mut PbrdfDesign) -> PbrdfResult {
    guard("pbrdf_design_from_rows", || {
        let Some(out) = out.as_mut() else { return Err(Fail::null("pbrdf_design_from_rows")) };
        *out = std::ptr::null_mut();
        if k == 0 {
            return Err(Fail::argument("pbrdf_design_from_rows: needs at least one row (k = 0)".to_string()));
        }
        let mut a = Arrays::new("pbrdf_design_from_rows");
        let r = a.input(rows, a.count(k, 16)?)?;
        if !r.iter().all(|x| x.is_finite()) {
            return Err(Fail::argument("pbrdf_design_from_rows: rows must be finite".to_string()));
        }
        if !(rcond.is_finite() && (0.0..1.0).contains(&rcond)) {
            return Err(Fail::argument(format!("pbrdf_design_from_rows: rcond must be in [0, 1), got {rcond}")));
        }
        let rows = r.chunks_exact(16).map(|c| std::array::from_fn(|i| c[i])).collect();
        *out = Box::into_raw(Box::new(PbrdfDesign { design: Design::from_rows(rows, rcond) }));
        Ok(())
    })
}

/// # Safety
/// `design` must come from `pbrdf_design_new` or `pbrdf_design_from_rows` and not be used afterwards.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_free(design: *mut PbrdfDesign) {
    free_handle("pbrdf_design_free", design)
}

/// # Safety
/// Pointers must be valid.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_info(design: *const PbrdfDesign, info: *mut PbrdfDesignInfo) -> PbrdfResult {
    guard("pbrdf_design_info", || {
        let (Some(d), Some(info)) = (design.as_ref(), info.as_mut()) else { return Err(Fail::null("pbrdf_design_info")) };
        let d = &d.design;
        *info = PbrdfDesignInfo { settings: d.settings(), rank: d.rank, condition: d.condition(), singular_values: d.singular_values };
        Ok(())
    })
}

/// Reconstructs M (16 floats per pixel, row-major) from `f` (K intensities
/// per pixel, pixel-major), in parallel over pixels.
///
/// # Safety
/// `f` must hold `pixels * K` floats and `out` `pixels * 16`.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_solve(design: *const PbrdfDesign, pixels: usize, f: *const f32, out: *mut f32) -> PbrdfResult {
    guard("pbrdf_design_solve", || {
        let Some(d) = design.as_ref() else { return Err(Fail::null("pbrdf_design_solve")) };
        let mut a = Arrays::new("pbrdf_design_solve");
        let (n_f, n_out) = (a.count(pixels, d.design.settings())?, a.count(pixels, 16)?);
        let f = a.input(f, n_f)?;
        d.design.solve_many(f, a.output(out, n_out)?);
        Ok(())
    })
}

/// Weighted least squares per pixel: M (16 floats per pixel, row-major)
/// from `f` (K intensities per pixel) with weights `w` (K doubles per pixel:
/// the intensities' inverse variances, 0 leaving one out), and each entry's
/// variance into `var` (16 floats per pixel): the diagonal of the covariance
/// (DᵀWD)⁻¹, or where `frames` is not null (32 doubles per pixel: C_outᵀ then
/// C_inᵀ, 4 × 4 row-major each) that of the entries of C_outᵀ·M·C_inᵀ (paper
/// Eq. 6). A pixel whose weighted settings do not determine M gets NaN in
/// both. In parallel over pixels.
///
/// # Safety
/// `f` must hold `pixels * K` floats, `w` `pixels * K` doubles, `frames`
/// (unless null) `pixels * 32` doubles, `m` and `var` `pixels * 16` floats each.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_design_solve_weighted(
    design: *const PbrdfDesign,
    pixels: usize,
    f: *const f32,
    w: *const f64,
    frames: *const f64,
    m: *mut f32,
    var: *mut f32,
) -> PbrdfResult {
    const CALL: &str = "pbrdf_design_solve_weighted";
    guard(CALL, || {
        let Some(d) = design.as_ref() else { return Err(Fail::null(CALL)) };
        let mut a = Arrays::new(CALL);
        let (n, n_frames, n_out) = (a.count(pixels, d.design.settings())?, a.count(pixels, 32)?, a.count(pixels, 16)?);
        let (f, w) = (a.input(f, n)?, a.input(w, n)?);
        let frames = if frames.is_null() { None } else { Some(a.input(frames, n_frames)?) };
        let (m, var) = (a.output(m, n_out)?, a.output(var, n_out)?);
        if !w.iter().all(|x| x.is_finite() && *x >= 0.0) {
            return Err(Fail::argument(format!("{CALL}: weights must be finite and not negative")));
        }
        d.design.solve_weighted_many(f, w, frames, m, var);
        Ok(())
    })
}

/// Azzam's Fourier reconstruction (12 harmonics, angles taken as uniformly
/// spaced on [0, π)), for comparison with least squares (paper Fig. 14).
///
/// # Safety
/// `thetas` must hold `k` doubles, `f` `pixels * k` floats, `out` `pixels * 16`.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_azzam_solve(
    thetas: *const f64,
    k: usize,
    ratio: f64,
    delta_light: f64,
    delta_camera: f64,
    pixels: usize,
    f: *const f32,
    out: *mut f32,
) -> PbrdfResult {
    guard("pbrdf_azzam_solve", || {
        settings_from("pbrdf_azzam_solve", thetas, k, ratio, delta_light, delta_camera)?;
        let mut a = Arrays::new("pbrdf_azzam_solve");
        let (n_f, n_out) = (a.count(pixels, k)?, a.count(pixels, 16)?);
        let t = a.input(thetas, k)?;
        let f = a.input(f, n_f)?;
        let out = a.output(out, n_out)?;
        let az = Azzam::new(ratio, delta_light, delta_camera);
        solve_pixels(k, f, out, |fi| az.solve(t, fi));
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::test_util::last_error;

    #[test]
    fn bad_designs_say_why() {
        let mut d = std::ptr::null_mut();
        let t = [0.0f64, 0.5];
        unsafe {
            assert_eq!(pbrdf_design_new(t.as_ptr(), 0, 5.0, 1.57, 1.57, 0.0, &mut d), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("k = 0"));
            assert_eq!(pbrdf_design_new(t.as_ptr(), 2, 5.0, 1.57, 1.57, 2.0, &mut d), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("rcond"));
            assert_eq!(pbrdf_design_new(t.as_ptr(), 2, f64::NAN, 1.57, 1.57, 0.0, &mut d), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("finite") && d.is_null());
            assert_eq!(pbrdf_design_new(t.as_ptr(), 2, 5.0, 1.57, 1.57, 0.0, &mut d), PbrdfResult::Ok);
            let mut info = PbrdfDesignInfo::default();
            assert_eq!(pbrdf_design_info(d, &mut info), PbrdfResult::Ok);
            assert!(info.settings == 2 && info.rank <= 2);
            pbrdf_design_free(d);
        }
    }

    #[test]
    fn designs_from_rows_match_the_dual_rotating_ones() {
        let thetas = crate::polarimetry::uniform_angles(36);
        let rows: Vec<f64> = thetas.iter().flat_map(|&t| Setting::dual_rotating(t, 5.0, 1.5, 1.6).row()).collect();
        let (mut a, mut b) = (std::ptr::null_mut(), std::ptr::null_mut());
        unsafe {
            assert_eq!(pbrdf_design_from_rows(rows.as_ptr(), 0, 0.0, &mut a), PbrdfResult::InvalidArgument);
            let mut bad = rows.clone();
            bad[3] = f64::NAN;
            assert_eq!(pbrdf_design_from_rows(bad.as_ptr(), 36, 0.0, &mut a), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("finite") && a.is_null());
            assert_eq!(pbrdf_design_from_rows(rows.as_ptr(), 36, 0.0, &mut a), PbrdfResult::Ok);
            assert_eq!(pbrdf_design_new(thetas.as_ptr(), 36, 5.0, 1.5, 1.6, 0.0, &mut b), PbrdfResult::Ok);
            let f: Vec<f32> = (0..36).map(|i| (i as f32 * 0.37).sin() + 2.0).collect();
            let (mut ma, mut mb) = ([0f32; 16], [0f32; 16]);
            assert_eq!(pbrdf_design_solve(a, 1, f.as_ptr(), ma.as_mut_ptr()), PbrdfResult::Ok);
            assert_eq!(pbrdf_design_solve(b, 1, f.as_ptr(), mb.as_mut_ptr()), PbrdfResult::Ok);
            assert_eq!(ma, mb);
            pbrdf_design_free(a);
            pbrdf_design_free(b);
        }
    }
}
