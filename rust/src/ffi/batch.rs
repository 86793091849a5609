//! Structure-of-arrays queries (the JIT variants' batch path), evaluated in
//! parallel by `crate::batch`.

use super::arrays::Arrays;
use super::handle::PbrdfBsdf;
use super::query::{mode, needs_wavelengths, table_status};
use super::result::{guard, Fail, PbrdfResult};
use crate::batch::{self, Inputs};
use crate::bsdf::Pbrdf;

/// Structure-of-arrays queries of the batch calls. Every non-null pointer
/// points at `n` floats (or `n` bytes for `active`). Inputs may share
/// memory; output arrays must not overlap them or each other (refused).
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

unsafe fn slices<'a, const N: usize>(a: &mut Arrays, p: &[*const f32; N], n: usize) -> Result<[&'a [f32]; N], Fail> {
    let mut out = [&[][..]; N];
    for k in 0..N {
        out[k] = a.input(p[k], n)?;
    }
    Ok(out)
}

unsafe fn inputs<'a>(a: &mut Arrays, b: &Pbrdf, q: &'a PbrdfBatch, need_wo: bool, need_samples: bool) -> Result<Inputs<'a>, Fail> {
    let n = q.n;
    Ok(Inputs {
        n,
        wi: slices(a, &q.wi, n)?,
        wo: if need_wo { Some(slices(a, &q.wo, n)?) } else { None },
        wavelengths: if needs_wavelengths(b) { Some(slices(a, &q.wavelengths, n)?) } else { None },
        sample1: if need_samples { Some(a.input(q.sample1, n)?) } else { None },
        sample2: if need_samples { Some(slices(a, &q.sample2, n)?) } else { None },
        active: if q.active.is_null() { None } else { Some(a.input(q.active, n)?) },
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
        let mut a = Arrays::new("pbrdf_eval_batch");
        let n_out = a.count(b.bsdf.values_per_query(), q.n)?; // every count checked before any slice exists
        let inp = inputs(&mut a, &b.bsdf, q, true, false)?;
        let out = a.output(out, n_out)?;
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
        let mut a = Arrays::new("pbrdf_pdf_batch");
        let inp = inputs(&mut a, &b.bsdf, q, true, false)?;
        batch::pdf(&b.bsdf, &inp, a.output(out, q.n)?);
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
        let mut a = Arrays::new("pbrdf_sample_batch");
        let (n_wo, n_weight) = (a.count(3, q.n)?, a.count(b.bsdf.values_per_query(), q.n)?); // before any slice
        let inp = inputs(&mut a, &b.bsdf, q, false, true)?;
        let wo = a.output(wo_out, n_wo)?;
        let pdf = a.output(pdf_out, q.n)?;
        let weight = a.output(weight_out, n_weight)?;
        batch::sample(&b.bsdf, &inp, m, wo, pdf, weight);
        table_status(b)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::handle::{pbrdf_bsdf_free, pbrdf_options_default};
    use crate::ffi::test_util::{last_error, open, SPECTRALON};

    /// An output overlapping an input, or another output, is refused
    /// before anything is written; so is a count whose arrays overflow.
    #[test]
    fn overlapping_or_oversized_arrays_are_refused() {
        let (r, h, m) = open(SPECTRALON, pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        let n = 4;
        let mut buf = vec![0.5f32; 64 * n + 16 * n];
        let p = buf.as_mut_ptr();
        let col = |k: usize| unsafe { p.add(k * n) as *const f32 };
        let mut q = PbrdfBatch {
            n,
            wi: [col(0), col(1), col(2)],
            wo: [col(3), col(4), col(5)],
            wavelengths: [col(6), col(7), col(8), col(9)],
            sample1: col(10),
            sample2: [col(11), col(12)],
            active: std::ptr::null(),
        };
        unsafe {
            // The output over the inputs' columns 8.. (and past them).
            assert_eq!(pbrdf_eval_batch(h, &q, 0, p.add(8 * n)), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("overlaps"), "{}", last_error());
            assert!(buf[8 * n..].iter().all(|&v| v == 0.5), "nothing written");
            let mut out = vec![0f32; 64 * n];
            assert_eq!(pbrdf_eval_batch(h, &q, 0, out.as_mut_ptr()), PbrdfResult::Ok);
            // Sample outputs: the pdfs inside the weights.
            let mut w = vec![0f32; 64 * n];
            let mut wo = vec![0f32; 3 * n];
            assert_eq!(pbrdf_sample_batch(h, &q, 0, wo.as_mut_ptr(), w.as_mut_ptr().add(n), w.as_mut_ptr()), PbrdfResult::InvalidArgument);
            q.n = usize::MAX / 8;
            assert_eq!(pbrdf_eval_batch(h, &q, 0, out.as_mut_ptr()), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("too large"), "{}", last_error());
            pbrdf_bsdf_free(h);
        }
    }
}
