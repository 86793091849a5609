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
        1 => PbrdfOptions { polarized: 0, ..d },
        2 => PbrdfOptions { precision: PbrdfPrecision::Half as u32, ..d },
        _ => PbrdfOptions { wavelength: 530.0, fixed_wavelength: 1, ..d },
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

/// Sampling-parameter updates while other threads sample: every sample's
/// pdf is that of the old proxy or the new one for its direction, never of
/// a mix of their roughness and cosine weight.
#[test]
fn set_sampling_while_sampling_is_never_a_mix() {
    use pbrdf::ffi::handle::pbrdf_bsdf_set_sampling;
    use pbrdf::ffi::query::pbrdf_sample;
    use pbrdf::sampling::Proxy;
    let path = CString::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes/data/spectralon_lowres.pbsdf")).unwrap();
    let mut h = std::ptr::null_mut();
    assert_eq!(unsafe { pbrdf_bsdf_new(path.as_ptr(), &pbrdf_options_default(), &mut h) }, PbrdfResult::Ok);
    let proxies = [(0.05f32, 0.1f32), (0.6, 0.8)];
    let proxy = |(a, c): (f32, f32)| {
        let mut p = Proxy::new(a as f64);
        p.cosine_weight = c;
        p
    };
    // Before any sampler runs: the handle's own (fitted) proxy is neither.
    assert_eq!(unsafe { pbrdf_bsdf_set_sampling(h, proxies[0].0, proxies[0].1) }, PbrdfResult::Ok);
    let handle = h as usize;
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        let stop = &stop;
        s.spawn(move || {
            for k in 0.. {
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                let (a, c) = proxies[k % 2];
                assert_eq!(unsafe { pbrdf_bsdf_set_sampling(handle as *const _, a, c) }, PbrdfResult::Ok);
            }
        });
        let samplers: Vec<_> = (0..3)
            .map(|t| {
                s.spawn(move || {
                    let mut out = [0f32; 64];
                    for j in 0..40_000u32 {
                        let u = |k: u32| ((j.wrapping_mul(2654435761).wrapping_add(k * 40503 + t)) % 65521) as f32 / 65521.0;
                        let wi = [0.6 * u(1) - 0.3, 0.6 * u(2) - 0.3, 0.9];
                        let (mut wo, mut pdf) = ([0f32; 3], 0f32);
                        let r = unsafe {
                            pbrdf_sample(
                                handle as *const _,
                                wi.as_ptr(),
                                u(3),
                                [u(4), u(5)].as_ptr(),
                                [500f32; 4].as_ptr(),
                                0,
                                wo.as_mut_ptr(),
                                &mut pdf,
                                out.as_mut_ptr(),
                            )
                        };
                        assert_eq!(r, PbrdfResult::Ok);
                        if pdf == 0.0 {
                            continue;
                        }
                        let d = |v: [f32; 3]| glam::DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64).normalize();
                        // The pdf at the f32-rounded direction: within 1e-3 of
                        // one proxy's (a sharp lobe amplifies the rounding),
                        // and nearer to it than to either mix of the two.
                        let [(a0, c0), (a1, c1)] = proxies;
                        let err = |p| ((proxy(p).pdf(d(wi), d(wo)) as f32) - pdf).abs() / pdf;
                        let pure = err(proxies[0]).min(err(proxies[1]));
                        let mixed = err((a0, c1)).min(err((a1, c0)));
                        assert!(pure <= 1e-3 && pure < mixed, "pdf {pdf} of {wi:?} -> {wo:?}: {pure} from a proxy, {mixed} from a mix");
                    }
                })
            })
            .collect();
        // Stop the toggling thread before reporting a sampler's failure: a
        // panic here first would leave the scope waiting for it forever.
        let results: Vec<_> = samplers.into_iter().map(|t| t.join()).collect();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for r in results {
            if let Err(e) = r {
                std::panic::resume_unwind(e);
            }
        }
    });
    unsafe { pbrdf_bsdf_free(h) };
}
