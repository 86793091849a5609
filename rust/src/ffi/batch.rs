//! Structure-of-arrays queries (the JIT variants' batch path), evaluated in
//! parallel by `crate::batch`.

use super::handle::PbrdfBsdf;
use super::query::{mode, needs_wavelengths, table_status};
use super::result::{guard, Fail, PbrdfResult};
use crate::batch::{self, Inputs};
use crate::bsdf::Pbrdf;

/// Structure-of-arrays queries of the batch calls. Every non-null pointer
/// points at `n` floats (or `n` bytes for `active`).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfBatch {
    /// Number of queries.
    pub n: usize,
    /// Incident directions, one array per component.
    pub wi: [*const f32; 3],
    /// Used by eval and pdf.
    pub wo: [*const f32; 3],
    /// Used by spectral handles without a fixed wavelength.
    pub wavelengths: [*const f32; 4],
    /// Used by sample.
    pub sample1: *const f32,
    /// Used by sample.
    pub sample2: [*const f32; 2],
    /// Null: all queries active; otherwise 0 marks an inactive query (zero output).
    pub active: *const u8,
}

unsafe fn slices<'a, const N: usize>(p: &[*const f32; N], n: usize) -> Option<[&'a [f32]; N]> {
    if p.iter().any(|x| x.is_null()) {
        return None;
    }
    Some(std::array::from_fn(|k| std::slice::from_raw_parts(p[k], n)))
}

unsafe fn inputs<'a>(call: &str, b: &Pbrdf, q: &'a PbrdfBatch, need_wo: bool, need_samples: bool) -> Result<Inputs<'a>, Fail> {
    let n = q.n;
    let null = || Fail::null(call);
    let wavelengths = if needs_wavelengths(b) { Some(slices(&q.wavelengths, n).ok_or_else(null)?) } else { None };
    Ok(Inputs {
        n,
        wi: slices(&q.wi, n).ok_or_else(null)?,
        wo: if need_wo { Some(slices(&q.wo, n).ok_or_else(null)?) } else { None },
        wavelengths,
        sample1: if need_samples { Some(slices(&[q.sample1], n).ok_or_else(null)?[0]) } else { None },
        sample2: if need_samples { Some(slices(&q.sample2, n).ok_or_else(null)?) } else { None },
        active: (!q.active.is_null()).then(|| std::slice::from_raw_parts(q.active, n)),
    })
}

/// Batch eval: writes `values_per_query * n` floats, component-major
/// (`out[k * n + i]` is value k of query i).
///
/// # Safety
/// `batch` must describe valid arrays; `out` must hold the floats above.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_eval_batch(bsdf: *const PbrdfBsdf, batch: *const PbrdfBatch, mode_: u32, out: *mut f32) -> PbrdfResult {
    guard("pbrdf_eval_batch", || {
        let m = mode(mode_)?;
        let (Some(b), Some(q)) = (bsdf.as_ref(), batch.as_ref()) else { return Err(Fail::null("pbrdf_eval_batch")) };
        let inp = inputs("pbrdf_eval_batch", &b.bsdf, q, true, false)?;
        if out.is_null() {
            return Err(Fail::null("pbrdf_eval_batch"));
        }
        let out = std::slice::from_raw_parts_mut(out, b.bsdf.values_per_query() * q.n);
        batch::eval(&b.bsdf, &inp, m, out);
        table_status(b)
    })
}

/// Batch pdf: writes `n` floats.
///
/// # Safety
/// `batch` must describe valid arrays; `out` must hold `n` floats.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_pdf_batch(bsdf: *const PbrdfBsdf, batch: *const PbrdfBatch, out: *mut f32) -> PbrdfResult {
    guard("pbrdf_pdf_batch", || {
        let (Some(b), Some(q)) = (bsdf.as_ref(), batch.as_ref()) else { return Err(Fail::null("pbrdf_pdf_batch")) };
        let inp = inputs("pbrdf_pdf_batch", &b.bsdf, q, true, false)?;
        if out.is_null() {
            return Err(Fail::null("pbrdf_pdf_batch"));
        }
        batch::pdf(&b.bsdf, &inp, std::slice::from_raw_parts_mut(out, q.n));
        table_status(b)
    })
}

/// Batch sample: writes `3n` floats of directions (component-major), `n`
/// pdfs and `values_per_query * n` weights (component-major).
///
/// # Safety
/// `batch` must describe valid arrays; outputs must hold the floats above.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_sample_batch(
    bsdf: *const PbrdfBsdf,
    batch: *const PbrdfBatch,
    mode_: u32,
    wo_out: *mut f32,
    pdf_out: *mut f32,
    weight_out: *mut f32,
) -> PbrdfResult {
    guard("pbrdf_sample_batch", || {
        let m = mode(mode_)?;
        let (Some(b), Some(q)) = (bsdf.as_ref(), batch.as_ref()) else { return Err(Fail::null("pbrdf_sample_batch")) };
        let inp = inputs("pbrdf_sample_batch", &b.bsdf, q, false, true)?;
        if wo_out.is_null() || pdf_out.is_null() || weight_out.is_null() {
            return Err(Fail::null("pbrdf_sample_batch"));
        }
        let n = q.n;
        batch::sample(
            &b.bsdf,
            &inp,
            m,
            std::slice::from_raw_parts_mut(wo_out, 3 * n),
            std::slice::from_raw_parts_mut(pdf_out, n),
            std::slice::from_raw_parts_mut(weight_out, b.bsdf.values_per_query() * n),
        );
        table_status(b)
    })
}
