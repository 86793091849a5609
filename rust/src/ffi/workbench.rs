//! The material workbench's numerics on caller-owned arrays: physical
//! validity of Mueller matrices, their repair, and hole filling.

use super::arrays::Arrays;
use super::result::{guard, Fail, PbrdfResult};
use crate::fill::{fill, FillReport, Progress, Shape};
use crate::validity::{cloude_filter, givens_kostinski, Failure};
use rayon::prelude::*;
use std::sync::atomic::AtomicU64;

/// Why a matrix failed the validity criterion (`pbrdf_mueller_validate`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfValidity {
    /// Physically valid within the tolerance.
    Valid = 0,
    /// An entry is NaN or infinite (a missing bin).
    NotFinite = 1,
    /// `G·Mᵀ·G·M` has complex eigenvalues.
    ComplexEigenvalues = 2,
    /// The leading eigenvector is not a physical Stokes vector.
    SpaceLike = 3,
    /// The leading eigenvector leaves with negative intensity.
    NegativeIntensity = 4,
}

fn code(f: Option<Failure>) -> PbrdfValidity {
    match f {
        None => PbrdfValidity::Valid,
        Some(Failure::NotFinite) => PbrdfValidity::NotFinite,
        Some(Failure::ComplexEigenvalues) => PbrdfValidity::ComplexEigenvalues,
        Some(Failure::SpaceLike) => PbrdfValidity::SpaceLike,
        Some(Failure::NegativeIntensity) => PbrdfValidity::NegativeIntensity,
    }
}

fn matrix(m: &[f32]) -> [f64; 16] {
    std::array::from_fn(|k| m[k] as f64)
}

fn check_tol(call: &str, tol: f64) -> Result<(), Fail> {
    if !(tol.is_finite() && (0.0..1.0).contains(&tol)) {
        return Err(Fail::argument(format!("{call}: the tolerance must be in [0, 1), got {tol}")));
    }
    Ok(())
}

/// The Givens–Kostinski test of `count` row-major Mueller matrices
/// (16 floats each), in parallel: per matrix a `PbrdfValidity` in
/// `verdict` and, in `margin`, how far it is from failing (≥ −tol when
/// valid; the smallest of −|Im σ|/‖M‖², Sᵀ·G·S and (M·S)₀ with M scaled to
/// M00 = 1 and S the unit leading eigenvector). `tol` is relative (e.g. 1e-6).
///
/// # Safety
/// `m` must hold `16 * count` floats, `verdict` and `margin` `count` each.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_mueller_validate(m: *const f32, count: usize, tol: f64, verdict: *mut u8, margin: *mut f32) -> PbrdfResult {
    guard("pbrdf_mueller_validate", || {
        check_tol("pbrdf_mueller_validate", tol)?;
        let mut a = Arrays::new("pbrdf_mueller_validate");
        let m = a.input(m, a.count(16, count)?)?;
        let verdict = a.output(verdict, count)?;
        let margin = a.output(margin, count)?;
        m.par_chunks(16).zip(verdict.par_iter_mut().zip(margin.par_iter_mut())).with_min_len(4096).for_each(|(m, (v, g))| {
            let r = givens_kostinski(&matrix(m), tol);
            *v = code(r.failure) as u8;
            *g = r.margin as f32;
        });
        Ok(())
    })
}

/// Repairs `count` row-major Mueller matrices into `out`: each that fails
/// the Givens–Kostinski test at `tol` but is finite is replaced by Cloude's
/// filtering of it (the coherency matrix's negative eigenvalues set to
/// zero: the Frobenius-nearest non-negative sum of pure Mueller matrices);
/// valid and non-finite ones are copied unchanged. `changed[i]` is 1 where
/// matrix i was replaced. `m` and `out` may be the same array; other
/// overlaps between the arrays are refused.
///
/// # Safety
/// `m` and `out` must hold `16 * count` floats, `changed` `count` bytes.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_mueller_repair(m: *const f32, count: usize, tol: f64, out: *mut f32, changed: *mut u8) -> PbrdfResult {
    guard("pbrdf_mueller_repair", || {
        check_tol("pbrdf_mueller_repair", tol)?;
        let mut a = Arrays::new("pbrdf_mueller_repair");
        let n = a.count(16, count)?;
        // In place (the same array) is allowed; otherwise the arrays must not overlap.
        let input = if std::ptr::eq(m, out) { None } else { Some(a.input(m, n)?) };
        let out = a.output(out, n)?;
        let changed = a.output(changed, count)?;
        if let Some(m) = input {
            out.copy_from_slice(m);
        }
        out.par_chunks_mut(16).zip(changed.par_iter_mut()).with_min_len(1024).for_each(|(m, c)| {
            let x = matrix(m);
            let r = givens_kostinski(&x, tol);
            *c = (!r.is_valid() && r.failure != Some(Failure::NotFinite)) as u8;
            if *c == 1 {
                for (o, v) in m.iter_mut().zip(cloude_filter(&x)) {
                    *o = v as f32;
                }
            }
        });
        Ok(())
    })
}

/// The geometry of a table for `pbrdf_table_fill`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfFillShape {
    /// Node counts of φd, θd, θh and bands (values φd-major, entries innermost).
    pub nodes: [usize; 4],
    /// Matrix entries per node (16, or 1).
    pub entries: usize,
    /// 1 if the φd grid spans the full circle with both ends included (its
    /// first and last nodes are then the same angle and it wraps), else 0.
    pub periodic_phi: u8,
}

/// What `pbrdf_table_fill` did.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PbrdfFillReport {
    /// Missing bins (any entry NaN), counted per band.
    pub missing: usize,
    /// Missing bins filled.
    pub filled: usize,
    /// Missing bins with no measured bin connected to them (left NaN).
    pub unreachable: usize,
    /// Solver iterations of the slowest band.
    pub iterations: usize,
    /// Whether every band converged within `max_sweeps`.
    pub converged: bool,
    /// Largest distance of a hole from its neighbours' mean at the last
    /// iteration, relative to the band's largest |M00|.
    pub last_update: f64,
    /// Largest residual of the discrete Laplace equation in the holes at the
    /// end, relative to the band's largest |M00|.
    pub residual: f64,
}

/// A band's progress while `pbrdf_table_fill` runs, written by the core
/// after every iteration (as relaxed atomic stores) for a caller that
/// watches from another thread.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PbrdfFillProgress {
    /// Solver iterations done.
    pub sweeps: u64,
    /// The last iteration's largest distance of a hole from its neighbours'
    /// mean, relative to the band's largest |M00|.
    pub last_update: f64,
}

/// Fills the missing (NaN) bins of a table in place with the smoothest
/// interpolant: Laplace's equation over the angular dimensions (in grid
/// index space), the measured bins as boundary values, solved per band and
/// Mueller entry (never mixing them) by BiCGSTAB with an aggregation
/// multigrid preconditioner until every hole is within `tol` of its
/// neighbours' mean (relative to the band's largest |M00|) or `max_sweeps`
/// iterations have run. Bands run in parallel.
/// `progress` is null or holds one `PbrdfFillProgress` per band, which the
/// core updates during the call.
///
/// # Safety
/// `values` must hold the product of `shape.nodes` times `shape.entries`
/// floats; `shape` and `report` must be valid; `progress`, where not null,
/// must hold `shape.nodes[3]` entries that stay valid during the call.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_table_fill(
    values: *mut f32,
    shape: *const PbrdfFillShape,
    tol: f64,
    max_sweeps: usize,
    progress: *mut PbrdfFillProgress,
    report: *mut PbrdfFillReport,
) -> PbrdfResult {
    guard("pbrdf_table_fill", || {
        let (Some(s), Some(report)) = (shape.as_ref(), report.as_mut()) else { return Err(Fail::null("pbrdf_table_fill")) };
        check_tol("pbrdf_table_fill", tol)?;
        let n = s.nodes.iter().try_fold(s.entries, |a, &b| a.checked_mul(b));
        let Some(n) = n.filter(|&n| n > 0) else {
            return Err(Fail::argument(format!("pbrdf_table_fill: bad shape {:?} × {}", s.nodes, s.entries)));
        };
        let values = Arrays::new("pbrdf_table_fill").output(values, n)?;
        if !progress.is_null() && (progress as usize) % std::mem::align_of::<AtomicU64>() != 0 {
            return Err(Fail::argument("pbrdf_table_fill: progress is not aligned as an atomic 64-bit integer needs"));
        }
        // SAFETY: the caller holds `nodes[3]` slots valid for the call, each
        // aligned as AtomicU64 needs (checked above; the struct holds only
        // 8-byte fields, so one aligned slot aligns them all).
        let watch: Vec<Progress> = if progress.is_null() {
            Vec::new()
        } else {
            (0..s.nodes[3])
                .map(|b| {
                    let slot = progress.add(b);
                    Progress {
                        sweeps: AtomicU64::from_ptr(std::ptr::addr_of_mut!((*slot).sweeps)),
                        update: AtomicU64::from_ptr(std::ptr::addr_of_mut!((*slot).last_update).cast::<u64>()),
                    }
                })
                .collect()
        };
        let r: FillReport = fill(
            values,
            Shape { nodes: s.nodes, entries: s.entries, periodic_phi: super::handle::flag("periodic_phi", s.periodic_phi)? },
            tol,
            max_sweeps,
            &watch,
        );
        *report = PbrdfFillReport {
            missing: r.missing,
            filled: r.filled,
            unreachable: r.unreachable,
            iterations: r.iterations,
            converged: r.converged,
            last_update: r.last_update,
            residual: r.residual,
        };
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::test_util::last_error;

    #[test]
    fn bad_arguments_say_why() {
        let m = [0f32; 16];
        let (mut v, mut g) = (0u8, 0f32);
        unsafe {
            assert_eq!(pbrdf_mueller_validate(m.as_ptr(), 1, 2.0, &mut v, &mut g), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("tolerance"));
            assert_eq!(pbrdf_mueller_validate(std::ptr::null(), 1, 1e-6, &mut v, &mut g), PbrdfResult::NullArgument);
            let shape = PbrdfFillShape { nodes: [0, 1, 1, 1], entries: 16, periodic_phi: 0 };
            let mut r = PbrdfFillReport::default();
            let mut x = [0f32; 16];
            assert_eq!(pbrdf_table_fill(x.as_mut_ptr(), &shape, 1e-6, 10, std::ptr::null_mut(), &mut r), PbrdfResult::InvalidArgument);
            assert!(last_error().contains("bad shape"));
        }
    }

    #[test]
    fn repair_changes_only_invalid_finite_matrices() {
        let mut m = [0f32; 48];
        m[0] = 1.0; // valid: an ideal depolarizer
        (m[16], m[21]) = (1.0, 1.5); // invalid: polarization gain
        m[32] = f32::NAN; // missing
        let mut out = [0f32; 48];
        let mut changed = [9u8; 3];
        let mut verdict = [9u8; 3];
        let mut margin = [0f32; 3];
        unsafe {
            assert_eq!(pbrdf_mueller_repair(m.as_ptr(), 3, 1e-6, out.as_mut_ptr(), changed.as_mut_ptr()), PbrdfResult::Ok);
            assert_eq!(changed, [0, 1, 0]);
            assert!(out[..16] == m[..16] && out[32].is_nan());
            assert_eq!(pbrdf_mueller_validate(out.as_ptr(), 3, 1e-6, verdict.as_mut_ptr(), margin.as_mut_ptr()), PbrdfResult::Ok);
            assert_eq!(verdict, [0, 0, PbrdfValidity::NotFinite as u8]);
        }
    }
}
