//! Opening a table as a BSDF handle: options, facts, warnings, the table's
//! sticky error, and the sampling parameters.

use super::result::{boundary, code_of, free_handle, guard, write_message, Fail, PbrdfResult};
use super::{PBRDF_ABI_VERSION, PBRDF_TOOLS_ABI_VERSION};
use crate::bsdf::{Color, Options, Pbrdf, Sampling};
use crate::sampling::Proxy;
use crate::storage::Precision;
use std::ffi::{c_char, CStr, CString};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// What the colour channels of a handle are.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfColor {
    /// Four wavelengths per query.
    Spectral = 0,
    /// Linear sRGB, integrated over the bands (CIE 1931, D65).
    Rgb = 1,
    /// Luminance Y, integrated over the bands.
    Mono = 2,
}

/// How a table is held in memory.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfPrecision {
    /// 32-bit floats (the file as stored is read on demand).
    Single = 0,
    /// 16-bit floats (half the memory; relative error ≤ 2⁻¹¹ per entry).
    Half = 1,
}

/// How a handle importance-samples directions.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfSampling {
    /// The Lambert + GGX proxy (`alpha_sample`).
    Proxy = 0,
    /// Distributions tabulated from the table, conditioned on θi, built on
    /// first use and shared by the handles on the same table.
    Tabulated = 1,
}

/// Options of `pbrdf_bsdf_new`; start from `pbrdf_options_default()`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PbrdfOptions {
    /// GGX roughness of the sampling proxy (> 0), or 0 to fit the proxy's
    /// roughness and lobe weight to the table.
    pub alpha_sample: f32,
    /// A `PbrdfSampling` value (with `Tabulated`, `alpha_sample` is kept
    /// for `pbrdf_bsdf_set_sampling` but not used).
    pub sampling: u32,
    /// With `fixed_wavelength`: render only this wavelength (nm, within
    /// 360–830; outside the table's bands the nearest band is used, with a
    /// warning); anything else is refused. Ignored otherwise.
    pub wavelength: f32,
    /// 1: render one wavelength (`wavelength`) rather than all (0). Flags are
    /// bytes, not `bool`: any other value is refused rather than undefined.
    pub fixed_wavelength: u8,
    /// 1: return 4×4 Mueller matrices; 0: intensities only.
    pub polarized: u8,
    /// A `PbrdfColor` value.
    pub color: u32,
    /// A `PbrdfPrecision` value: how the table is held in memory.
    pub precision: u32,
}

/// Facts about an opened table.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PbrdfInfo {
    /// Grid sizes of φd, θd, θh and wavelength.
    pub shape: [usize; 4],
    /// Colour channels per matrix entry (4, 3 or 1).
    pub channels: usize,
    /// Matrix entries per channel (16 or 1).
    pub entries: usize,
    /// `channels * entries`: floats written per query by eval and sample.
    pub values_per_query: usize,
    /// Whether the matrices are read from the file as lookups first reach
    /// them (the file as stored), rather than converted at load.
    pub read_on_demand: bool,
    /// Matrix entries held per node (16, or 1 when only M00 is needed).
    pub entries_held: usize,
    /// Wavelength bands held (all, or those around a fixed wavelength).
    pub bands_held: usize,
    /// The `PbrdfPrecision` the table is held in.
    pub precision: u32,
    /// Bytes of converted table data in memory (0 when read on demand).
    pub table_bytes: usize,
    /// Seconds the conversion took (negative when there was none).
    pub convert_seconds: f64,
    /// The sampling proxy in use: GGX roughness and cosine-lobe probability.
    pub alpha_sample: f32,
    /// The probability of the cosine lobe (the rest is GGX).
    pub cosine_weight: f32,
    /// The `PbrdfSampling` in use.
    pub sampling: u32,
    /// Bytes of the tabulated distributions (0 until built).
    pub tabulated_bytes: usize,
    /// Seconds their build took (negative until built).
    pub tabulated_seconds: f64,
}

/// An opened table with its evaluation options.
pub struct PbrdfBsdf {
    pub(crate) bsdf: Pbrdf,
    warnings: Vec<CString>,
    /// The copy handed out by `pbrdf_bsdf_table` until its views are released.
    pub(crate) copy: Mutex<super::table_view::Views>,
}

/// Handles made by `pbrdf_bsdf_new` and not yet freed.
static LIVE: AtomicUsize = AtomicUsize::new(0);

impl Drop for PbrdfBsdf {
    fn drop(&mut self) {
        LIVE.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The number of `PbrdfBsdf` handles alive in the process (made and not yet
/// freed), for leak checks by the handles' owners.
#[no_mangle]
pub extern "C" fn pbrdf_bsdf_live_count() -> usize {
    LIVE.load(Ordering::Relaxed)
}

/// The library version, e.g. "0.1.0" (static string).
#[no_mangle]
pub extern "C" fn pbrdf_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr() as *const c_char
}

/// The C ABI version (`PBRDF_ABI_VERSION` of the library actually linked).
#[no_mangle]
pub extern "C" fn pbrdf_abi_version() -> u32 {
    PBRDF_ABI_VERSION
}

/// The tools ABI version (`PBRDF_TOOLS_ABI_VERSION` of the library actually linked).
#[no_mangle]
pub extern "C" fn pbrdf_tools_abi_version() -> u32 {
    PBRDF_TOOLS_ABI_VERSION
}

/// Default options: alpha_sample 0.1, all wavelengths, polarized, spectral,
/// single precision.
#[no_mangle]
pub extern "C" fn pbrdf_options_default() -> PbrdfOptions {
    PbrdfOptions {
        alpha_sample: 0.1,
        sampling: PbrdfSampling::Proxy as u32,
        wavelength: 0.0,
        fixed_wavelength: 0,
        polarized: 1,
        color: PbrdfColor::Spectral as u32,
        precision: PbrdfPrecision::Single as u32,
    }
}

/// A flag byte: 0 or 1.
pub(crate) fn flag(name: &str, v: u8) -> Result<bool, Fail> {
    match v {
        0 | 1 => Ok(v == 1),
        _ => Err(Fail::argument(format!("{name} must be 0 or 1, got {v}"))),
    }
}

fn to_options(o: &PbrdfOptions) -> Result<Options, Fail> {
    let color = match o.color {
        x if x == PbrdfColor::Spectral as u32 => Color::Spectral,
        x if x == PbrdfColor::Rgb as u32 => Color::Rgb,
        x if x == PbrdfColor::Mono as u32 => Color::Mono,
        c => return Err(Fail::argument(format!("unknown colour mode {c}"))),
    };
    let precision = match o.precision {
        x if x == PbrdfPrecision::Single as u32 => Precision::Single,
        x if x == PbrdfPrecision::Half as u32 => Precision::Half,
        p => return Err(Fail::argument(format!("unknown precision {p}"))),
    };
    let sampling = match o.sampling {
        x if x == PbrdfSampling::Proxy as u32 => Sampling::Proxy,
        x if x == PbrdfSampling::Tabulated as u32 => Sampling::Tabulated,
        s => return Err(Fail::argument(format!("unknown sampling {s}"))),
    };
    Ok(Options {
        alpha_sample: (o.alpha_sample != 0.0).then_some(o.alpha_sample),
        sampling,
        wavelength: flag("fixed_wavelength", o.fixed_wavelength)?.then_some(o.wavelength),
        polarized: flag("polarized", o.polarized)?,
        color,
        precision,
    })
}

/// A path from the caller's bytes: any bytes on Unix (file names need not be
/// UTF-8), UTF-8 elsewhere.
fn path_of(p: &CStr) -> Result<PathBuf, Fail> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        Ok(std::ffi::OsStr::from_bytes(p.to_bytes()).into())
    }
    #[cfg(not(unix))]
    p.to_str().map(PathBuf::from).map_err(|_| Fail::argument("pbrdf_bsdf_new: path is not valid UTF-8"))
}

/// Opens the table at `path` (a file name's bytes; UTF-8 outside Unix). On success stores a new handle in
/// `*out`; on failure stores null (the message, naming the file and the
/// problem, from `pbrdf_last_error`).
///
/// # Safety
/// `path` must be a NUL-terminated string, `options` and `out` valid pointers.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_new(path: *const c_char, options: *const PbrdfOptions, out: *mut *mut PbrdfBsdf) -> PbrdfResult {
    guard("pbrdf_bsdf_new", || {
        let (Some(o), Some(out)) = (options.as_ref(), out.as_mut()) else { return Err(Fail::null("pbrdf_bsdf_new")) };
        *out = std::ptr::null_mut();
        if path.is_null() {
            return Err(Fail::null("pbrdf_bsdf_new"));
        }
        let path = path_of(CStr::from_ptr(path))?;
        let shown = path.display();
        let opts = to_options(o).map_err(|f| Fail { message: format!("{shown}: {}", f.message), ..f })?;
        let bsdf = Pbrdf::open(&path, opts).map_err(|e| {
            let message = if e.path.is_some() { e.to_string() } else { format!("{shown}: {e}") };
            Fail { code: code_of(&e.kind), message }
        })?;
        let warnings = bsdf.warnings().iter().map(|w| CString::new(w.replace('\0', " ")).unwrap_or_default()).collect();
        LIVE.fetch_add(1, Ordering::Relaxed);
        *out = Box::into_raw(Box::new(PbrdfBsdf { bsdf, warnings, copy: Mutex::new(Default::default()) }));
        Ok(())
    })
}

/// Frees a handle from `pbrdf_bsdf_new` (null is ignored).
///
/// # Safety
/// `bsdf` must come from `pbrdf_bsdf_new` and not be used afterwards.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_free(bsdf: *mut PbrdfBsdf) {
    free_handle("pbrdf_bsdf_free", bsdf)
}

/// # Safety
/// `bsdf` and `info` must be valid pointers.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_info(bsdf: *const PbrdfBsdf, info: *mut PbrdfInfo) -> PbrdfResult {
    guard("pbrdf_bsdf_info", || {
        let (Some(b), Some(info)) = (bsdf.as_ref(), info.as_mut()) else { return Err(Fail::null("pbrdf_bsdf_info")) };
        let (b, t) = (&b.bsdf, b.bsdf.table());
        *info = PbrdfInfo {
            shape: t.shape(),
            channels: b.channels(),
            entries: b.entries(),
            values_per_query: b.values_per_query(),
            read_on_demand: t.is_read_on_demand(),
            entries_held: t.entries(),
            bands_held: t.bands.len(),
            precision: match t.layout().precision {
                Precision::Single => PbrdfPrecision::Single as u32,
                Precision::Half => PbrdfPrecision::Half as u32,
            },
            table_bytes: t.owned_bytes(),
            convert_seconds: t.converted_in.unwrap_or(-1.0),
            alpha_sample: b.proxy().ggx.alpha as f32,
            cosine_weight: b.proxy().cosine_weight,
            sampling: match b.options().sampling {
                Sampling::Proxy => PbrdfSampling::Proxy,
                Sampling::Tabulated => PbrdfSampling::Tabulated,
            } as u32,
            tabulated_bytes: b.tabulated_if_built().map_or(0, |t| t.bytes()),
            tabulated_seconds: b.tabulated_if_built().map_or(-1.0, |t| t.build_seconds),
        };
        Ok(())
    })
}

/// The centres (nm) of the bands the handle holds (`bands_held` of
/// `PbrdfInfo`): stores a pointer to them, owned by the handle, in `*values`.
///
/// # Safety
/// `bsdf` and `values` must be valid pointers.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_bands(bsdf: *const PbrdfBsdf, values: *mut *const f64) -> PbrdfResult {
    guard("pbrdf_bsdf_bands", || {
        let (Some(b), Some(values)) = (bsdf.as_ref(), values.as_mut()) else { return Err(Fail::null("pbrdf_bsdf_bands")) };
        *values = b.bsdf.table().bands.values().as_ptr();
        Ok(())
    })
}

/// The table's error, if a query ran into one: an infinite entry or a file
/// changed on disk, found when a lookup first reaches that part of a table
/// read on demand. From then on every query on every handle sharing the
/// table fails with its code. Writes the message (naming the file) and
/// returns its code, or writes an empty string and returns
/// `PBRDF_RESULT_OK` when there is none.
///
/// # Safety
/// `bsdf` must be a valid handle; `message` must hold `message_len` bytes (or be null).
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_error(bsdf: *const PbrdfBsdf, message: *mut c_char, message_len: usize) -> PbrdfResult {
    boundary("pbrdf_bsdf_error", PbrdfResult::Panic, || {
        let Some(b) = bsdf.as_ref() else { return PbrdfResult::NullArgument };
        let e = b.bsdf.table().error();
        write_message(&e.map(|e| e.to_string()).unwrap_or_default(), message, message_len);
        e.map_or(PbrdfResult::Ok, |e| code_of(&e.kind))
    })
}

/// Sets the sampling proxy: GGX roughness `alpha_sample` (> 0) and the
/// probability `cosine_weight` (in [0, 1]) of the cosine lobe. May be
/// called while other threads query the handle: each query uses the old
/// proxy or the new one, never a mix.
///
/// # Safety
/// `bsdf` must be a valid handle.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_set_sampling(bsdf: *const PbrdfBsdf, alpha_sample: f32, cosine_weight: f32) -> PbrdfResult {
    guard("pbrdf_bsdf_set_sampling", || {
        let Some(b) = bsdf.as_ref() else { return Err(Fail::null("pbrdf_bsdf_set_sampling")) };
        if !(alpha_sample.is_finite() && alpha_sample > 0.0 && (0.0..=1.0).contains(&cosine_weight)) {
            return Err(Fail::argument(format!(
                "pbrdf_bsdf_set_sampling: alpha_sample must be > 0 and cosine_weight in [0, 1], got {alpha_sample} and {cosine_weight}"
            )));
        }
        let mut p = Proxy::new(alpha_sample as f64);
        p.cosine_weight = cosine_weight;
        b.bsdf.set_proxy(p);
        Ok(())
    })
}

/// Number of load warnings (e.g. implicit grids, a clamped wavelength) of a handle.
///
/// # Safety
/// `bsdf` must be a valid handle or null.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_warning_count(bsdf: *const PbrdfBsdf) -> usize {
    boundary("pbrdf_bsdf_warning_count", 0, || bsdf.as_ref().map_or(0, |b| b.warnings.len()))
}

/// Warning `index` as a NUL-terminated string owned by the handle, or null.
///
/// # Safety
/// `bsdf` must be a valid handle or null.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_bsdf_warning(bsdf: *const PbrdfBsdf, index: usize) -> *const c_char {
    boundary("pbrdf_bsdf_warning", std::ptr::null(), || {
        bsdf.as_ref().and_then(|b| b.warnings.get(index)).map_or(std::ptr::null(), |w| w.as_ptr())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffi::test_util::{open, SPECTRALON};

    #[test]
    fn open_info_free() {
        let (r, h, m) = open(SPECTRALON, pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        unsafe {
            let mut info = PbrdfInfo::default();
            assert_eq!(pbrdf_bsdf_info(h, &mut info), PbrdfResult::Ok);
            assert_eq!((info.shape, info.values_per_query, info.read_on_demand), ([22, 9, 9, 5], 64, true));
            // One line says that the grids are implicit.
            assert_eq!(pbrdf_bsdf_warning_count(h), 1);
            let w = CStr::from_ptr(pbrdf_bsdf_warning(h, 0)).to_str().unwrap();
            assert!(w.contains("implicit KAIST grid") && w.contains("phi_d") && w.contains("theta_h"), "{w}");
            assert!(pbrdf_bsdf_warning(h, 1).is_null());
            let mut bands = std::ptr::null();
            assert_eq!(pbrdf_bsdf_bands(h, &mut bands), PbrdfResult::Ok);
            assert_eq!(std::slice::from_raw_parts(bands, info.bands_held), &[450.0, 500.0, 550.0, 600.0, 650.0]);
            pbrdf_bsdf_free(h);
        }
    }

    #[test]
    fn errors_name_the_file() {
        let (r, h, m) = open("/nonexistent/x.pbsdf", pbrdf_options_default());
        assert_eq!(r, PbrdfResult::Io);
        assert!(h.is_null() && m.contains("/nonexistent/x.pbsdf"), "{m}");
        let (r, _, m) = open(SPECTRALON, PbrdfOptions { alpha_sample: -1.0, ..pbrdf_options_default() });
        assert_eq!(r, PbrdfResult::InvalidArgument);
        assert!(m.contains("alpha_sample") && m.contains("spectralon_lowres"), "{m}");
        let (r, _, m) = open(SPECTRALON, PbrdfOptions { precision: 7, ..pbrdf_options_default() });
        assert!(r == PbrdfResult::InvalidArgument && m.contains("precision") && m.contains("spectralon_lowres"), "{m}");
        let mut out = std::ptr::null_mut();
        assert_eq!(unsafe { pbrdf_bsdf_new(std::ptr::null(), &pbrdf_options_default(), &mut out) }, PbrdfResult::NullArgument);
    }

    #[test]
    fn flags_other_than_0_or_1_are_refused() {
        for o in
            [PbrdfOptions { polarized: 2, ..pbrdf_options_default() }, PbrdfOptions { fixed_wavelength: 255, ..pbrdf_options_default() }]
        {
            let (r, h, m) = open(SPECTRALON, o);
            assert!(r == PbrdfResult::InvalidArgument && h.is_null(), "{r:?}");
            assert!(m.contains("must be 0 or 1") && m.contains("spectralon_lowres"), "{m}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn paths_need_not_be_utf8() {
        use std::os::unix::ffi::OsStrExt;
        let dir = tempfile::tempdir().unwrap();
        let name = std::ffi::OsStr::from_bytes(b"t\xff\xfe.pbsdf");
        std::fs::copy(SPECTRALON, dir.path().join(name)).unwrap();
        let mut bytes = dir.path().as_os_str().as_bytes().to_vec();
        bytes.extend_from_slice(b"/t\xff\xfe.pbsdf");
        let p = CString::new(bytes).unwrap();
        let mut h = std::ptr::null_mut();
        unsafe {
            assert_eq!(pbrdf_bsdf_new(p.as_ptr(), &pbrdf_options_default(), &mut h), PbrdfResult::Ok);
            pbrdf_bsdf_free(h);
        }
    }

    #[test]
    fn wavelengths_are_validated_not_reinterpreted() {
        for bad in [0.0f32, -5.0, 2000.0, 100.0, f32::NAN, f32::INFINITY] {
            let (r, h, m) = open(SPECTRALON, PbrdfOptions { wavelength: bad, fixed_wavelength: 1, ..pbrdf_options_default() });
            assert!(r == PbrdfResult::InvalidArgument && h.is_null(), "{bad}: {r:?}");
            assert!(m.contains("wavelength") && m.contains("360") && m.contains("spectralon_lowres"), "{m}");
        }
        // In Mitsuba's range but outside the bands: the edge band, with a warning saying so.
        let (r, h, m) = open(SPECTRALON, PbrdfOptions { wavelength: 700.0, fixed_wavelength: 1, ..pbrdf_options_default() });
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        unsafe {
            let w = CStr::from_ptr(pbrdf_bsdf_warning(h, 1)).to_str().unwrap();
            assert!(w.contains("700 nm") && w.contains("650 nm band is used"), "{w}");
            let mut info = PbrdfInfo::default();
            pbrdf_bsdf_info(h, &mut info);
            assert_eq!(info.bands_held, 1);
            pbrdf_bsdf_free(h);
        }
    }

    #[test]
    fn layouts_and_fitted_proxy_are_reported() {
        let opts = PbrdfOptions {
            alpha_sample: 0.0,
            polarized: 0,
            wavelength: 520.0,
            fixed_wavelength: 1,
            precision: PbrdfPrecision::Half as u32,
            ..pbrdf_options_default()
        };
        let (r, h, m) = open(SPECTRALON, opts);
        assert_eq!(r, PbrdfResult::Ok, "{m}");
        let mut info = PbrdfInfo::default();
        unsafe {
            assert_eq!(pbrdf_bsdf_info(h, &mut info), PbrdfResult::Ok);
            let mut msg = [1 as c_char; 64];
            assert_eq!(pbrdf_bsdf_error(h, msg.as_mut_ptr(), msg.len()), PbrdfResult::Ok);
            assert_eq!(msg[0], 0);
            pbrdf_bsdf_free(h);
        }
        assert_eq!((info.entries_held, info.bands_held, info.precision, info.read_on_demand), (1, 2, 1, false));
        assert_eq!(info.table_bytes, 22 * 9 * 9 * 2 * 2);
        assert!(info.convert_seconds >= 0.0);
        // The proxy reported is the one fitted to the table held (M00 of the two bands around 520 nm).
        let raw = crate::shared::open(std::path::Path::new(SPECTRALON)).unwrap();
        let held = raw.convert(crate::storage::Layout { entries: 1, bands: (1, 3), precision: Precision::Half }).unwrap();
        let fit = Proxy::fit(&held).unwrap();
        assert_eq!((info.alpha_sample, info.cosine_weight), (fit.ggx.alpha as f32, fit.cosine_weight));
    }
}
