//! The whole table open path on arbitrary bytes: TensorFile header parsing,
//! grids, the row cache, lookups, layout conversions, the full read and the
//! node pass of the tabulated sampling's build (its slices are arithmetic on
//! the grids, 0.1 s per table: too slow to run per input). Any
//! input must give a table or an error naming the file, never a panic, a
//! crash or a hang.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pbrdf::bsdf::{Color, Mode, Options, Pbrdf, Sampling};
use pbrdf::rusinkiewicz::HalfDiff;
use pbrdf::storage::{Layout, Precision};
use pbrdf::table::Table;
use std::path::PathBuf;
use std::sync::OnceLock;

fn scratch() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let base = if std::path::Path::new("/dev/shm").is_dir() { "/dev/shm".into() } else { std::env::temp_dir() };
        let d = base.join(format!("pbrdf-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    });
    dir.join("input.pbsdf")
}

fuzz_target!(|data: &[u8]| {
    let path = scratch();
    std::fs::write(&path, data).unwrap();
    // Tables of more than 64 MiB of entries are legal but too slow to fuzz.
    let Ok(t) = Table::open(&path) else { return };
    if t.len() > 1 << 24 {
        return;
    }
    for a in [
        HalfDiff { phi_d: 0.3, theta_d: 0.2, theta_h: 0.1 },
        HalfDiff { phi_d: -3.2, theta_d: 1.6, theta_h: 1.6 },
        HalfDiff { phi_d: f64::NAN, theta_d: 0.0, theta_h: 0.0 },
    ] {
        let _ = t.lookup_at(&a, 550.0);
    }
    let _ = t.read_all();
    let _ = t.reduce_nodes(|mats| mats.iter().map(|m| m[0] + m[15]).sum::<f32>());
    let n = t.bands.len();
    let _ = t.convert(Layout { entries: 1, bands: (0, n), precision: Precision::Half });
    let _ = t.convert(Layout { entries: 16, bands: (n - 1, n), precision: Precision::Single });
    for (polarized, color, wavelength, alpha) in [(true, Color::Spectral, None, Some(0.1)), (false, Color::Rgb, Some(600.0), None)] {
        let opts = Options { alpha_sample: alpha, sampling: Sampling::Proxy, wavelength, polarized, color, precision: Precision::Single };
        if let Ok(b) = Pbrdf::open(&path, opts) {
            let mut out = vec![0f32; b.values_per_query()];
            b.eval([0.3, 0.1, 0.9], [-0.2, 0.4, 0.8], &[450.0, 500.0, 550.0, 600.0], Mode::Radiance, &mut out);
            let _ = b.sample([0.3, 0.1, 0.9], 0.5, [0.3, 0.7], &[500.0; 4], Mode::Importance, &mut out);
        }
    }
});
