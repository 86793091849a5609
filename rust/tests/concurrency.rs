//! Threads that load, evaluate and free BSDFs of the same file at once, in
//! every layout (the process-wide table sharing and the row cache under
//! contention): every evaluation equals the single-threaded one.

use pbrdf::ffi::handle::{pbrdf_bsdf_free, pbrdf_bsdf_new, pbrdf_options_default, PbrdfOptions, PbrdfPrecision};
use pbrdf::ffi::query::pbrdf_eval;
use pbrdf::ffi::result::PbrdfResult;
use std::ffi::CString;

fn options(k: usize) -> PbrdfOptions {
    let d = pbrdf_options_default();
    match k % 4 {
        0 => d,
        1 => PbrdfOptions { polarized: false, ..d },
        2 => PbrdfOptions { precision: PbrdfPrecision::Half as u32, ..d },
        _ => PbrdfOptions { wavelength: 530.0, fixed_wavelength: true, ..d },
    }
}

/// Opens, evaluates 64 direction pairs (spread over the table's rows), frees.
fn evaluate(path: &CString, k: usize) -> Vec<f32> {
    let mut h = std::ptr::null_mut();
    assert_eq!(unsafe { pbrdf_bsdf_new(path.as_ptr(), &options(k), &mut h) }, PbrdfResult::Ok);
    let mut all = Vec::new();
    for j in 0..64 {
        let t = j as f32 / 64.0;
        let wi = [0.9 * (6.0 * t).cos(), 0.9 * (6.0 * t).sin(), 0.3 + 0.7 * t];
        let wo = [-0.5 * (11.0 * t).sin(), 0.6 * (3.0 * t).cos(), 1.0 - 0.9 * t];
        let mut out = [0f32; 64];
        let wl = [450f32, 510.0, 570.0, 640.0];
        assert_eq!(unsafe { pbrdf_eval(h, wi.as_ptr(), wo.as_ptr(), wl.as_ptr(), 0, out.as_mut_ptr()) }, PbrdfResult::Ok);
        all.extend_from_slice(&out);
    }
    unsafe { pbrdf_bsdf_free(h) };
    all
}

#[test]
fn load_evaluate_free_from_many_threads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.pbsdf");
    std::fs::copy(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes/data/spectralon_lowres.pbsdf"), &p).unwrap();
    let path = CString::new(p.to_str().unwrap()).unwrap();
    let expect: Vec<Vec<f32>> = (0..4).map(|k| evaluate(&path, k)).collect();
    std::thread::scope(|s| {
        for thread in 0..8 {
            let (path, expect) = (&path, &expect);
            s.spawn(move || {
                for i in 0..150 {
                    let k = thread + i;
                    let got = evaluate(path, k);
                    assert!(got.iter().zip(&expect[k % 4]).all(|(a, b)| a.to_bits() == b.to_bits()), "thread {thread}, iteration {i}");
                }
            });
        }
    });
}
