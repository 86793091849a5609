//! A pBRDF table: grids over (φd, θd, θh, λ) and a 4×4 Mueller matrix per
//! node, with the multilinear lookup of SPEC §3 step 4–5.

use crate::error::{Error, Result};
use crate::grid::{Axis, Cell};
use crate::rusinkiewicz::HalfDiff;
use crate::tensor_file::{Dtype, Field, TensorFile};
use memmap2::Mmap;
use rayon::prelude::*;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The matrix entries of the table, either borrowed from the file mapping
/// (zero-copy) or converted into memory.
enum Data {
    Mapped { map: Arc<Mmap>, offset: usize, len: usize },
    Owned(Vec<f32>),
}

impl Data {
    #[inline]
    fn as_slice(&self) -> &[f32] {
        match self {
            Data::Owned(v) => v,
            // SAFETY: `offset`/`len` were validated against the mapping and the
            // alignment checked when the view was made (TensorFile::to_f32).
            Data::Mapped { map, offset, len } => unsafe {
                std::slice::from_raw_parts(map.as_ptr().add(*offset) as *const f32, *len)
            },
        }
    }
}

pub struct Table {
    pub path: PathBuf,
    pub phi_d: Axis,
    pub theta_d: Axis,
    pub theta_h: Axis,
    /// Band centres in nm.
    pub bands: Axis,
    data: Data,
    /// Strides (in f32 elements) of φd, θd, θh and band.
    strides: [usize; 4],
    /// Things the user should know about the file (shown in Mitsuba's log).
    pub warnings: Vec<String>,
}

/// The 8 spatial corners of a (φd, θd, θh) cell: element offsets and weights.
#[derive(Debug, Clone, Copy)]
pub struct Corners {
    offsets: [usize; 8],
    weights: [f32; 8],
}

impl Table {
    pub fn open(path: &Path) -> Result<Table> {
        let tf = TensorFile::open(path)?;
        let m = tf
            .field("M")
            .ok_or_else(|| Error::table(path, "no field 'M' (the Mueller matrices); is this a pBRDF table?"))?;
        if m.shape.len() != 6 || m.shape[4] != 4 || m.shape[5] != 4 || m.shape[..4].contains(&0) {
            return Err(Error::table(
                path,
                format!("field 'M' has shape {:?}; expected (Nφd, Nθd, Nθh, Nλ, 4, 4)", m.shape),
            ));
        }
        if !matches!(m.dtype, Dtype::F16 | Dtype::F32 | Dtype::F64) {
            return Err(Error::table(path, format!("field 'M' has dtype {:?}; expected a float type", m.dtype)));
        }
        let dims: Vec<usize> = m.shape[..4].iter().map(|&d| d as usize).collect();
        let mut warnings = Vec::new();
        let mut grid = |name: &str, n: usize, implicit: fn(usize) -> Axis, what: &str| -> Result<Axis> {
            match tf.field(name).filter(|f| f.len > 0) {
                Some(f) => axis_from_field(&tf, f, n, path),
                None => {
                    warnings.push(format!(
                        "grid field '{name}' is {}; using the implicit KAIST grid ({what}, {n} points)",
                        if tf.field(name).is_some() { "empty" } else { "missing" }
                    ));
                    Ok(implicit(n))
                }
            }
        };
        let phi_d = grid("phi_d", dims[0], Axis::kaist_phi_d, "uniform on [-π, π]")?;
        let theta_d = grid("theta_d", dims[1], Axis::kaist_theta_d, "uniform on [0, π/2]")?;
        let theta_h = grid("theta_h", dims[2], Axis::kaist_theta_h, "(i/(N-1))²·π/2")?;
        let bands = grid("wvls", dims[3], kaist_bands, "450–650 nm")?;

        let data = match tf.to_f32(m) {
            Cow::Borrowed(s) => Data::Mapped {
                map: tf.mapping(),
                offset: s.as_ptr() as usize - tf.mapping().as_ptr() as usize,
                len: s.len(),
            },
            Cow::Owned(v) => Data::Owned(v),
        };
        let table = Table::from_parts(path, phi_d, theta_d, theta_h, bands, data, warnings);
        if let Some(i) = table.data.as_slice().par_iter().position_any(|v| v.is_infinite()) {
            let idx = table.unravel(i);
            return Err(Error::table(path, format!("field 'M' holds an infinite value at index {idx:?}")));
        }
        Ok(table)
    }

    /// A table from values in memory (tests and tools).
    pub fn from_vec(phi_d: Axis, theta_d: Axis, theta_h: Axis, bands: Axis, values: Vec<f32>) -> Result<Table> {
        let n = phi_d.len() * theta_d.len() * theta_h.len() * bands.len() * 16;
        if values.len() != n {
            return Err(Error::argument(format!("table needs {n} values, got {}", values.len())));
        }
        Ok(Table::from_parts(Path::new("<memory>"), phi_d, theta_d, theta_h, bands, Data::Owned(values), vec![]))
    }

    fn from_parts(
        path: &Path,
        phi_d: Axis,
        theta_d: Axis,
        theta_h: Axis,
        bands: Axis,
        data: Data,
        warnings: Vec<String>,
    ) -> Table {
        let s_band = 16;
        let s_th = s_band * bands.len();
        let s_td = s_th * theta_h.len();
        let s_phi = s_td * theta_d.len();
        Table { path: path.to_path_buf(), phi_d, theta_d, theta_h, bands, data, strides: [s_phi, s_td, s_th, s_band], warnings }
    }

    pub fn shape(&self) -> [usize; 4] {
        [self.phi_d.len(), self.theta_d.len(), self.theta_h.len(), self.bands.len()]
    }

    pub fn values(&self) -> &[f32] {
        self.data.as_slice()
    }

    pub fn is_zero_copy(&self) -> bool {
        matches!(self.data, Data::Mapped { .. })
    }

    fn unravel(&self, i: usize) -> [usize; 6] {
        let [sp, std_, sth, sb] = self.strides;
        [i / sp, i % sp / std_, i % std_ / sth, i % sth / sb, i % 16 / 4, i % 4]
    }

    /// The spatial cell of a Rusinkiewicz triple (shared by all bands).
    #[inline]
    pub fn corners(&self, a: &HalfDiff) -> Corners {
        let axes = [(&self.phi_d, a.phi_d), (&self.theta_d, a.theta_d), (&self.theta_h, a.theta_h)];
        let cells: [(Cell, usize); 3] = std::array::from_fn(|k| {
            let (axis, x) = axes[k];
            // A single-node axis has stride 0 to its (virtual) upper node.
            let step = if axis.len() > 1 { self.strides[k] } else { 0 };
            (axis.locate(x), step)
        });
        let mut offsets = [0usize; 8];
        let mut weights = [0f32; 8];
        for (c, (o, w)) in offsets.iter_mut().zip(weights.iter_mut()).enumerate() {
            let mut off = 0;
            let mut wt = 1.0f32;
            for (k, (cell, step)) in cells.iter().enumerate() {
                let upper = (c >> (2 - k)) & 1 == 1;
                off += cell.index * self.strides[k] + if upper { *step } else { 0 };
                wt *= if upper { cell.t as f32 } else { 1.0 - cell.t as f32 };
            }
            *o = off;
            *w = wt;
        }
        Corners { offsets, weights }
    }

    /// The matrix of one band interpolated at the spatial corners, raw
    /// (a NaN anywhere in the cell propagates, as in the reference).
    #[inline]
    pub fn band_raw(&self, c: &Corners, band: usize) -> [f32; 16] {
        let data = self.data.as_slice();
        let base = band * self.strides[3];
        let mut m = [0f32; 16];
        for k in 0..8 {
            let src = &data[c.offsets[k] + base..c.offsets[k] + base + 16];
            let w = c.weights[k];
            for e in 0..16 {
                m[e] += w * src[e];
            }
        }
        m
    }

    /// The matrix at `a` and wavelength `lambda` (nm), with the table's
    /// validity rules applied (SPEC §3 step 5).
    pub fn lookup(&self, c: &Corners, lambda: f64) -> [f32; 16] {
        let cell = self.bands.locate(lambda);
        let lo = self.band_raw(c, cell.index);
        let m = if self.bands.len() == 1 {
            lo
        } else {
            let hi = self.band_raw(c, cell.index + 1);
            let t = cell.t as f32;
            std::array::from_fn(|e| (1.0 - t) * lo[e] + t * hi[e])
        };
        validate(m)
    }
}

/// NaN marks an invalid measurement: a NaN intensity zeroes the matrix, any
/// other NaN entry counts as 0, and the intensity is clamped to be ≥ 0.
#[inline]
pub fn validate(mut m: [f32; 16]) -> [f32; 16] {
    if m[0].is_nan() {
        return [0.0; 16];
    }
    for v in &mut m {
        if v.is_nan() {
            *v = 0.0;
        }
    }
    m[0] = m[0].max(0.0);
    m
}

fn kaist_bands(n: usize) -> Axis {
    let v: Vec<f64> = if n == 5 {
        vec![450.0, 500.0, 550.0, 600.0, 650.0]
    } else {
        (0..n).map(|i| 450.0 + 200.0 * i as f64 / (n.max(2) - 1) as f64).collect()
    };
    Axis::new(v).expect("valid band grid")
}

fn axis_from_field(tf: &TensorFile, f: &Field, n: usize, path: &Path) -> Result<Axis> {
    if f.len != n {
        return Err(Error::table(
            path,
            format!("grid field '{}' has {} values (shape {:?}) but 'M' has {n} along that axis", f.name, f.len, f.shape),
        ));
    }
    Axis::new(tf.convert_f64(f)).map_err(|e| Error::table(path, format!("grid field '{}': {e}", f.name)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rusinkiewicz::HalfDiff;
    use crate::tensor_file::write;

    pub fn spectralon() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf")
    }

    #[test]
    fn spectralon_loads_zero_copy_with_implicit_grids() {
        let t = Table::open(&spectralon()).unwrap();
        assert_eq!(t.shape(), [22, 9, 9, 5]);
        assert!(t.is_zero_copy());
        assert_eq!(t.warnings.len(), 3, "{:?}", t.warnings);
        assert!(t.warnings[0].contains("implicit KAIST grid"));
        assert_eq!(t.theta_h.spacing(), crate::grid::Spacing::Square);
    }

    #[test]
    fn lookup_at_a_node_returns_the_node() {
        let t = Table::open(&spectralon()).unwrap();
        let (p, d, h, b) = (7, 3, 4, 2);
        let a = HalfDiff { phi_d: t.phi_d.values()[p], theta_d: t.theta_d.values()[d], theta_h: t.theta_h.values()[h] };
        let m = t.lookup(&t.corners(&a), t.bands.values()[b]);
        let base = ((p * 9 + d) * 9 + h) * 5 * 16 + b * 16;
        let node = validate(t.values()[base..base + 16].try_into().unwrap());
        for e in 0..16 {
            assert!((m[e] - node[e]).abs() <= 1e-6 * node[e].abs().max(1.0), "entry {e}: {} vs {}", m[e], node[e]);
        }
    }

    #[test]
    fn lookup_between_nodes_is_multilinear() {
        // A table linear in every coordinate is reproduced exactly.
        let phi = Axis::kaist_phi_d(5);
        let td = Axis::kaist_theta_d(4);
        let th = Axis::kaist_theta_h(6);
        let bands = Axis::new(vec![450.0, 550.0, 650.0]).unwrap();
        let f = |p: f64, d: f64, h: f64, l: f64, e: usize| (p + 2.0 * d - h + 0.01 * l) * (e as f64 + 1.0);
        let mut v = Vec::new();
        for &p in phi.values() {
            for &d in td.values() {
                for &h in th.values() {
                    for &l in bands.values() {
                        for e in 0..16 {
                            v.push(f(p, d, h, l, e) as f32 + 10.0);
                        }
                    }
                }
            }
        }
        let t = Table::from_vec(phi, td, th.clone(), bands, v).unwrap();
        // θh is linear only within a cell, so test inside one cell of θh.
        let h0 = th.values()[2] * 0.3 + th.values()[3] * 0.7;
        let a = HalfDiff { phi_d: 0.3, theta_d: 0.4, theta_h: h0 };
        let m = t.lookup(&t.corners(&a), 512.0);
        for e in 0..16 {
            let expect = f(0.3, 0.4, h0, 512.0, e) + 10.0;
            assert!((m[e] as f64 - expect).abs() < 1e-3, "entry {e}: {} vs {expect}", m[e]);
        }
        // Outside the grid the value is clamped to the boundary.
        let out = t.lookup(&t.corners(&HalfDiff { phi_d: 9.0, theta_d: -1.0, theta_h: h0 }), 900.0);
        let edge = t.lookup(&t.corners(&HalfDiff { phi_d: std::f64::consts::PI, theta_d: 0.0, theta_h: h0 }), 650.0);
        for e in 0..16 {
            assert!((out[e] - edge[e]).abs() < 1e-4 * edge[e].abs(), "entry {e}");
        }
    }

    #[test]
    fn validity_rules() {
        let mut m = [1.0f32; 16];
        m[3] = f32::NAN;
        let v = validate(m);
        assert_eq!(v[3], 0.0);
        m[0] = f32::NAN;
        assert_eq!(validate(m), [0.0; 16]);
        m[0] = -0.5;
        m[3] = 0.2;
        assert_eq!(validate(m)[0], 0.0);
    }

    fn small_table(dir: &Path, grid_th: &[f32], m: &[f32]) -> PathBuf {
        let p = dir.join("t.pbsdf");
        let b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let wv: Vec<u8> = [450u16, 650].iter().flat_map(|x| x.to_le_bytes()).collect();
        write(
            &p,
            &[
                ("phi_d", Dtype::F32, &[1, 2], &b(&[-3.0, 3.0])),
                ("theta_d", Dtype::F32, &[1, 2], &b(&[0.0, 1.5])),
                ("theta_h", Dtype::F32, &[1, grid_th.len() as u64], &b(grid_th)),
                ("wvls", Dtype::U16, &[2], &wv),
                ("M", Dtype::F32, &[2, 2, 2, 2, 4, 4], &b(m)),
            ],
        )
        .unwrap();
        p
    }

    #[test]
    fn rejects_invalid_tables_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let ones = vec![1.0f32; 256];
        let p = small_table(dir.path(), &[1.0, 0.5], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("t.pbsdf") && e.contains("theta_h") && e.contains("increasing"), "{e}");

        let p = small_table(dir.path(), &[0.0, 0.5, 1.0], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("has 3 values"), "{e}");

        let mut inf = ones.clone();
        inf[17] = f32::INFINITY;
        let p = small_table(dir.path(), &[0.0, 1.0], &inf);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("infinite") && e.contains("[0, 0, 0, 1, 0, 1]"), "{e}");

        let p = small_table(dir.path(), &[0.0, 1.0], &ones);
        assert!(Table::open(&p).unwrap().warnings.is_empty());

        // A file truncated to half its size (the reference loads it and returns NaN).
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}

mod shared {
    use super::Table;
    use crate::error::{Error, ErrorKind, Result};
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};
    use std::sync::{Arc, Mutex, Weak};
    use std::time::SystemTime;

    type Key = (PathBuf, u64, Option<SystemTime>);
    static OPEN: Mutex<Option<HashMap<Key, Weak<Table>>>> = Mutex::new(None);

    impl Table {
        /// Opens a table once per process: BSDFs referencing the same file
        /// (same path, size and modification time) share one table.
        pub fn open_shared(path: &Path) -> Result<Arc<Table>> {
            let io = |e: std::io::Error| Error::new(ErrorKind::Io, Some(path), e.to_string());
            let canonical = path.canonicalize().map_err(io)?;
            let meta = std::fs::metadata(&canonical).map_err(io)?;
            let key = (canonical, meta.len(), meta.modified().ok());
            let mut open = OPEN.lock().unwrap_or_else(|e| e.into_inner());
            let map = open.get_or_insert_with(HashMap::new);
            if let Some(t) = map.get(&key).and_then(Weak::upgrade) {
                return Ok(t);
            }
            let t = Arc::new(Table::open(path)?);
            map.retain(|_, w| w.strong_count() > 0);
            map.insert(key, Arc::downgrade(&t));
            Ok(t)
        }
    }

    #[cfg(test)]
    #[test]
    fn opened_once() {
        let p = super::tests::spectralon();
        let a = Table::open_shared(&p).unwrap();
        let b = Table::open_shared(&p).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
    }
}
