//! A pBRDF table: grids over (φd, θd, θh, λ) and a 4×4 Mueller matrix per
//! node, with the multilinear lookup of SPEC §3 step 4–5.

use crate::error::{Error, Result};
use crate::grid::{Axis, Cell};
use crate::rusinkiewicz::HalfDiff;
use crate::storage::{Elem, Layout, Precision, Storage};
use crate::tensor_file::{Dtype, Field, TensorFile};
use half::f16;
use rayon::prelude::*;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub struct Table {
    pub path: PathBuf,
    pub phi_d: Axis,
    pub theta_d: Axis,
    pub theta_h: Axis,
    /// Band centres in nm (those kept by the layout).
    pub bands: Axis,
    data: Storage,
    layout: Layout,
    /// Strides (in elements) of φd, θd, θh and band.
    strides: [usize; 4],
    /// The first invalid entry a lookup ran into (checked lazily on mapped
    /// tables); once set, every query through the C ABI reports it.
    error: OnceLock<Error>,
    /// Seconds the conversion into this layout took (None: as stored).
    pub converted_in: Option<f64>,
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
    /// Opens a table as stored: zero-copy when the file holds aligned
    /// little-endian f32 (then infinite entries are found lazily, see
    /// `corners`), converted to f32 otherwise.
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

        let layout = Layout::full(bands.len());
        let row_len = theta_h.len() * bands.len() * 16;
        let data = match tf.to_f32(m) {
            Cow::Borrowed(s) => {
                let offset = s.as_ptr() as usize - tf.mapping().as_ptr() as usize;
                Storage::mapped(tf.mapping(), offset, s.len(), row_len)
            }
            Cow::Owned(v) => Storage::Single(v),
        };
        let table = Table::from_parts(path, [phi_d, theta_d, theta_h, bands], data, layout, warnings);
        if let Storage::Single(v) = &table.data {
            if let Some(i) = v.par_iter().position_any(|v| v.is_infinite()) {
                return Err(table.infinite_entry(i));
            }
        }
        Ok(table)
    }

    /// A table from values in memory (tests and tools).
    pub fn from_vec(phi_d: Axis, theta_d: Axis, theta_h: Axis, bands: Axis, values: Vec<f32>) -> Result<Table> {
        let n = phi_d.len() * theta_d.len() * theta_h.len() * bands.len() * 16;
        if values.len() != n {
            return Err(Error::argument(format!("table needs {n} values, got {}", values.len())));
        }
        let layout = Layout::full(bands.len());
        Ok(Table::from_parts(Path::new("<memory>"), [phi_d, theta_d, theta_h, bands], Storage::Single(values), layout, vec![]))
    }

    fn from_parts(path: &Path, axes: [Axis; 4], data: Storage, layout: Layout, warnings: Vec<String>) -> Table {
        let [phi_d, theta_d, theta_h, bands] = axes;
        let s_band = layout.entries;
        let s_th = s_band * bands.len();
        let s_td = s_th * theta_h.len();
        let s_phi = s_td * theta_d.len();
        Table {
            path: path.to_path_buf(),
            phi_d,
            theta_d,
            theta_h,
            bands,
            data,
            layout,
            strides: [s_phi, s_td, s_th, s_band],
            error: OnceLock::new(),
            converted_in: None,
            warnings,
        }
    }

    /// This table converted to `layout` (relative to this table's bands), in
    /// parallel. Fails on an infinite entry, or one that half precision
    /// cannot hold, naming its index.
    pub fn convert(&self, layout: Layout) -> Result<Table> {
        let (b0, b1) = layout.bands;
        if layout.entries != 1 && layout.entries != 16 || b0 >= b1 || b1 > self.bands.len() || self.layout.entries < layout.entries {
            return Err(Error::argument(format!("invalid layout {layout:?} for a table with {} bands", self.bands.len())));
        }
        let start = std::time::Instant::now();
        let (e_out, nb) = (layout.entries, b1 - b0);
        let n_nodes = self.phi_d.len() * self.theta_d.len() * self.theta_h.len();
        // One parallel pass straight into the target precision; a failure is
        // the source index of an infinite value or one the target cannot hold.
        fn fill<T: Copy + Default + Send>(
            raw: std::result::Result<&[f32], &[f16]>,
            n_nodes: usize,
            (nb, e_out): (usize, usize),
            src: impl Fn(usize, usize) -> usize + Sync,
            to: impl Fn(f32) -> Option<T> + Sync,
        ) -> std::result::Result<Vec<T>, (usize, f32)> {
            let per_node = nb * e_out;
            let mut out = vec![T::default(); n_nodes * per_node];
            out.par_chunks_mut(per_node * 64).enumerate().try_for_each(|(c, chunk)| {
                for (k, node_out) in chunk.chunks_mut(per_node).enumerate() {
                    for b in 0..nb {
                        let base = src(c * 64 + k, b);
                        for e in 0..e_out {
                            let x = match raw {
                                Ok(v) => v[base + e],
                                Err(v) => v[base + e].to_f32(),
                            };
                            node_out[b * e_out + e] = if x.is_infinite() { None } else { to(x) }.ok_or((base + e, x))?;
                        }
                    }
                }
                Ok(())
            })?;
            Ok(out)
        }
        let src = |node: usize, b: usize| node * self.strides[2] + (b0 + b) * self.strides[3];
        let shape = (nb, e_out);
        let data = match layout.precision {
            Precision::Single => fill(self.raw(), n_nodes, shape, src, Some).map(Storage::Single),
            Precision::Half => {
                let max = f16::MAX.to_f32();
                fill(self.raw(), n_nodes, shape, src, |x| (x.abs() <= max || x.is_nan()).then(|| f16::from_f32(x)))
                    .map(Storage::Half)
            }
        }
        .map_err(|(i, x)| {
            if x.is_infinite() {
                self.infinite_entry(i)
            } else {
                Error::table(
                    &self.path,
                    format!(
                        "precision 'half' cannot hold the value {x} of field 'M' at index {:?} (largest: 65504); use precision 'single'",
                        self.unravel(i)
                    ),
                )
            }
        })?;
        let bands = Axis::new(self.bands.values()[b0..b1].to_vec()).expect("a sub-range of a valid grid");
        let axes = [self.phi_d.clone(), self.theta_d.clone(), self.theta_h.clone(), bands];
        let mut t = Table::from_parts(&self.path, axes, data, layout, self.warnings.clone());
        t.converted_in = Some(start.elapsed().as_secs_f64());
        Ok(t)
    }

    pub fn shape(&self) -> [usize; 4] {
        [self.phi_d.len(), self.theta_d.len(), self.theta_h.len(), self.bands.len()]
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// Matrix entries per node kept in memory (16 or 1).
    pub fn entries(&self) -> usize {
        self.layout.entries
    }

    /// Element `i` of the entries in storage order (tests and tools).
    pub fn value(&self, i: usize) -> f32 {
        self.data.get(i)
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.len() == 0
    }

    pub fn is_zero_copy(&self) -> bool {
        self.data.is_mapped()
    }

    /// Bytes the converted entries occupy (0 when read from the mapping).
    pub fn owned_bytes(&self) -> usize {
        self.data.owned_bytes()
    }

    /// (φd, θd) rows of a mapped table read so far.
    pub fn rows_checked(&self) -> usize {
        self.data.rows_checked()
    }

    /// M00 at a node, averaged over the kept bands (NaN if any band is NaN).
    pub fn node_m00(&self, phi_d: usize, theta_d: usize, theta_h: usize) -> f32 {
        let [sp, sd, sh, sb] = self.strides;
        let base = phi_d * sp + theta_d * sd + theta_h * sh;
        let n = self.bands.len();
        (0..n).map(|b| self.data.get(base + b * sb)).sum::<f32>() / n as f32
    }

    /// Checks every entry of a mapped table now (before handing all of it to
    /// another implementation of the lookup, e.g. a JIT backend).
    pub fn check_all(&self) -> Result<()> {
        if let Some(e) = self.error() {
            return Err(e.clone());
        }
        let row = self.strides[1];
        if let Some(i) = (0..self.len().div_ceil(row)).into_par_iter().find_map_first(|r| self.data.check_row(r * row).err()) {
            let _ = self.error.set(self.infinite_entry(i));
            return Err(self.infinite_entry(i));
        }
        Ok(())
    }

    /// See `Storage::release_pages`.
    pub fn release_pages(&self) {
        self.data.release_pages()
    }

    /// Strides (in elements) of φd, θd, θh and band.
    pub fn strides(&self) -> [usize; 4] {
        self.strides
    }

    /// The entries in storage order: f32 (`Ok`) or f16 (`Err`).
    pub fn raw(&self) -> std::result::Result<&[f32], &[f16]> {
        match &self.data {
            Storage::Half(v) => Err(v),
            s => Ok(s.f32_slice().unwrap()),
        }
    }

    /// The invalid entry a lookup ran into, if any.
    pub fn error(&self) -> Option<&Error> {
        self.error.get()
    }

    fn unravel(&self, i: usize) -> Vec<usize> {
        let [sp, std_, sth, sb] = self.strides;
        let mut idx = vec![i / sp, i % sp / std_, i % std_ / sth, i % sth / sb];
        if self.layout.entries == 16 {
            idx.extend([i % 16 / 4, i % 4]);
        }
        idx
    }

    fn infinite_entry(&self, i: usize) -> Error {
        Error::table(&self.path, format!("field 'M' holds an infinite value at index {:?}", self.unravel(i)))
    }

    /// The spatial cell of a Rusinkiewicz triple (shared by all bands). On a
    /// mapped table, the rows it reaches are checked on first use; a row with
    /// an infinite entry gives zero weights and records the error.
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
        // Corners 0, 2, 4, 6 have the lower θh node: they cover the cell's rows.
        for c in [0, 2, 4, 6] {
            if let Err(i) = self.data.check_row(offsets[c]) {
                let _ = self.error.set(self.infinite_entry(i));
                weights = [0.0; 8];
            }
        }
        Corners { offsets, weights }
    }

    /// The matrix of one band (an index into the kept bands) interpolated at
    /// the spatial corners, raw (a NaN anywhere in the cell propagates, as in
    /// the reference). Entries not kept are 0.
    #[inline]
    pub fn band_raw(&self, c: &Corners, band: usize) -> [f32; 16] {
        let base = band * self.strides[3];
        match (&self.data, self.layout.entries) {
            (Storage::Half(v), 16) => gather::<f16, 16>(v, c, base),
            (Storage::Half(v), _) => gather::<f16, 1>(v, c, base),
            (s, 16) => gather::<f32, 16>(s.f32_slice().unwrap(), c, base),
            (s, _) => gather::<f32, 1>(s.f32_slice().unwrap(), c, base),
        }
    }

    /// The matrix at wavelength `lambda` (nm), with the table's validity
    /// rules applied (SPEC §3 step 5).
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

    /// The kept bands (half-open range of this table's band indices) that a
    /// lookup at `lambda` reads.
    pub fn bands_for(&self, lambda: f64) -> (usize, usize) {
        let n = self.bands.len();
        if n == 1 {
            return (0, 1);
        }
        let c = self.bands.locate(lambda);
        match c.t {
            t if t <= 0.0 => (c.index, c.index + 1),
            t if t >= 1.0 => (c.index + 1, c.index + 2),
            _ => (c.index, c.index + 2),
        }
    }
}

#[inline(always)]
fn gather<T: Elem, const E: usize>(data: &[T], c: &Corners, base: usize) -> [f32; 16] {
    let mut m = [0f32; 16];
    for k in 0..8 {
        let src = &data[c.offsets[k] + base..c.offsets[k] + base + E];
        let w = c.weights[k];
        for e in 0..E {
            m[e] += w * src[e].f32();
        }
    }
    m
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
        let node = validate(std::array::from_fn(|e| t.value(base + e)));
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
        use crate::storage::{Layout, Precision};
        let dir = tempfile::tempdir().unwrap();
        let ones = vec![1.0f32; 256];
        let p = small_table(dir.path(), &[1.0, 0.5], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("t.pbsdf") && e.contains("theta_h") && e.contains("increasing"), "{e}");

        let p = small_table(dir.path(), &[0.0, 0.5, 1.0], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("has 3 values"), "{e}");

        // An infinite entry is found by the first lookup reaching its
        // (φd, θd) row of the mapping, or at once by a conversion.
        let p = dir.path().join("inf.pbsdf");
        let mut m = vec![1.0f32; 3 * 3 * 2 * 16];
        m[((2 * 3 + 2) * 2 + 1) * 16 + 5] = f32::INFINITY;
        let bytes: Vec<u8> = m.iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("M", Dtype::F32, &[3, 3, 2, 1, 4, 4], &bytes)]).unwrap();
        let t = Table::open(&p).unwrap();
        assert!(t.is_zero_copy() && t.error().is_none() && t.rows_checked() == 0);
        let near = t.corners(&HalfDiff { phi_d: -3.0, theta_d: 0.1, theta_h: 0.5 });
        assert_eq!(t.lookup(&near, 500.0)[0], 1.0);
        assert!(t.error().is_none() && t.rows_checked() == 4);
        let c = t.corners(&HalfDiff { phi_d: 3.0, theta_d: 1.5, theta_h: 0.5 });
        assert_eq!(t.lookup(&c, 500.0), [0.0; 16]);
        let e = t.error().unwrap().to_string();
        assert!(e.contains("inf.pbsdf") && e.contains("infinite") && e.contains("[2, 2, 1, 0, 1, 1]"), "{e}");
        assert_eq!(t.rows_checked(), 7);
        let e = t.convert(Layout { entries: 16, bands: (0, 1), precision: Precision::Half }).err().unwrap().to_string();
        assert!(e.contains("infinite") && e.contains("[2, 2, 1, 0, 1, 1]"), "{e}");
        // M00 alone is finite.
        assert!(t.convert(Layout { entries: 1, bands: (0, 1), precision: Precision::Single }).is_ok());

        let p = small_table(dir.path(), &[0.0, 1.0], &ones);
        assert!(Table::open(&p).unwrap().warnings.is_empty());

        // A file truncated to half its size (the reference loads it and returns NaN).
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}

#[cfg(test)]
mod layout_tests {
    use super::tests::spectralon;
    use super::*;
    use crate::rusinkiewicz::HalfDiff;
    use proptest::prelude::*;

    fn raw() -> Table {
        Table::open(&spectralon()).unwrap()
    }

    proptest! {
        /// M00-only and band subsets reproduce the full table's lookups
        /// exactly; half precision within its rounding (2⁻¹¹ relative).
        #[test]
        fn converted_layouts_look_up_like_the_full_table(ph in -3.2f64..3.2, td in 0.0f64..1.6, th in 0.0f64..1.6, l in 440.0f64..660.0) {
            let t = raw();
            let a = HalfDiff { phi_d: ph, theta_d: td, theta_h: th };
            let full = t.lookup(&t.corners(&a), l);
            let m00 = t.convert(Layout { entries: 1, bands: (0, 5), precision: Precision::Single }).unwrap();
            prop_assert_eq!(m00.lookup(&m00.corners(&a), l)[0], full[0]);
            let (b0, b1) = t.bands_for(l);
            let sub = t.convert(Layout { entries: 16, bands: (b0, b1), precision: Precision::Single }).unwrap();
            let s = sub.lookup(&sub.corners(&a), l);
            for e in 0..16 { prop_assert!((s[e] - full[e]).abs() <= 1e-6 * full[0].max(1e-3), "entry {}: {} vs {}", e, s[e], full[e]); }
            let half = t.convert(Layout { entries: 16, bands: (0, 5), precision: Precision::Half }).unwrap();
            let h = half.lookup(&half.corners(&a), l);
            // Each node rounds by 2⁻¹¹ of itself; measured entries may exceed M00 (grazing θd).
            let scale = full.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
            for e in 0..16 { prop_assert!((h[e] - full[e]).abs() <= 2f32.powi(-11) * 2.0 * scale, "entry {}: {} vs {}", e, h[e], full[e]); }
        }
    }

    #[test]
    fn layouts_report_their_memory() {
        let t = raw();
        assert_eq!(t.owned_bytes(), 0);
        let n = 22 * 9 * 9 * 5;
        let m00 = t.convert(Layout { entries: 1, bands: (0, 5), precision: Precision::Half }).unwrap();
        assert_eq!((m00.owned_bytes(), m00.len(), m00.entries()), (2 * n, n, 1));
        assert_eq!(t.bands_for(300.0), (0, 1));
        assert_eq!(t.bands_for(900.0), (4, 5));
        assert_eq!(t.bands_for(520.0), (1, 3));
        let one = t.convert(Layout { entries: 16, bands: (4, 5), precision: Precision::Single }).unwrap();
        assert_eq!((one.shape(), one.owned_bytes()), ([22, 9, 9, 1], 4 * 16 * n / 5));
    }

    #[test]
    fn half_rejects_what_it_cannot_hold() {
        let axis = || Axis::new(vec![0.0, 1.0]).unwrap();
        let mut v = vec![1.0f32; 256];
        v[5] = 1e5;
        let t = Table::from_vec(axis(), axis(), axis(), axis(), v).unwrap();
        let e = t.convert(Layout { entries: 16, bands: (0, 2), precision: Precision::Half }).err().unwrap().to_string();
        assert!(e.contains("100000") && e.contains("[0, 0, 0, 0, 1, 1]") && e.contains("single"), "{e}");
        // The intensity alone fits.
        assert!(t.convert(Layout { entries: 1, bands: (0, 2), precision: Precision::Half }).is_ok());
    }
}

mod shared {
    use super::Table;
    use crate::error::{Error, ErrorKind, Result};
    use crate::storage::Layout;
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};
    use std::sync::{Arc, Mutex, Weak};
    use std::time::SystemTime;

    type Key = (PathBuf, u64, Option<SystemTime>, Layout);
    static OPEN: Mutex<Option<HashMap<Key, Weak<Table>>>> = Mutex::new(None);

    impl Table {
        /// Opens a table once per process in the layout a BSDF needs: BSDFs
        /// referencing the same file (same path, size and modification time)
        /// with the same layout share one table, converted once. `layout`
        /// is `None` for the file as stored; its bands index the file's bands.
        pub fn open_shared(path: &Path, layout: Option<Layout>) -> Result<Arc<Table>> {
            let io = |e: std::io::Error| Error::new(ErrorKind::Io, Some(path), e.to_string());
            let canonical = path.canonicalize().map_err(io)?;
            let meta = std::fs::metadata(&canonical).map_err(io)?;
            let key = |l: Layout| (canonical.clone(), meta.len(), meta.modified().ok(), l);
            let mut open = OPEN.lock().unwrap_or_else(|e| e.into_inner());
            let map = open.get_or_insert_with(HashMap::new);
            // The file as stored is cached under the full layout, which the
            // grids only tell once it is open.
            let stored = map.iter().find(|(k, w)| k.0 == canonical && k.1 == meta.len() && k.2 == meta.modified().ok()
                && k.3 == Layout::full(k.3.bands.1) && w.strong_count() > 0);
            let raw = match stored.and_then(|(_, w)| w.upgrade()) {
                Some(t) => t,
                None => {
                    let t = Arc::new(Table::open(path)?);
                    map.insert(key(t.layout()), Arc::downgrade(&t));
                    t
                }
            };
            let layout = layout.unwrap_or(raw.layout());
            if layout == raw.layout() {
                return Ok(raw);
            }
            if let Some(t) = map.get(&key(layout)).and_then(Weak::upgrade) {
                return Ok(t);
            }
            let t = Arc::new(raw.convert(layout)?);
            map.retain(|_, w| w.strong_count() > 0);
            map.insert(key(layout), Arc::downgrade(&t));
            Ok(t)
        }
    }

    #[cfg(test)]
    #[test]
    fn opened_once() {
        let p = super::tests::spectralon();
        let a = Table::open_shared(&p, None).unwrap();
        let b = Table::open_shared(&p, None).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        let m00 = Layout { entries: 1, bands: (0, 5), precision: crate::storage::Precision::Single };
        let c = Table::open_shared(&p, Some(m00)).unwrap();
        let d = Table::open_shared(&p, Some(m00)).unwrap();
        assert!(Arc::ptr_eq(&c, &d) && !Arc::ptr_eq(&a, &c) && c.entries() == 1);
    }
}
