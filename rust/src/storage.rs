//! How a table's matrix entries are held in memory: read through a row
//! cache from the file (single-precision files: only the rows lookups reach
//! are read, each checked on first use), or converted once into what a
//! scene needs — intensity only, the bands around a fixed wavelength, half
//! precision — in one parallel pass over the file's rows.

use crate::error::Error;
use crate::row_cache::RowCache;
use half::f16;
use rayon::prelude::*;

/// The element type a table is held in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    /// 32-bit floats.
    Single,
    /// IEEE half floats (half the memory; relative error ≤ 2⁻¹¹).
    Half,
}

/// What a BSDF needs from a table: the part that is kept in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Layout {
    /// Matrix entries kept per node: 16 (polarized) or 1 (M00 only).
    pub entries: usize,
    /// The file's bands kept, as a half-open index range.
    pub bands: (usize, usize),
    /// The element type.
    pub precision: Precision,
}

impl Layout {
    /// Everything, as stored in the file.
    pub fn full(n_bands: usize) -> Layout {
        Layout { entries: 16, bands: (0, n_bands), precision: Precision::Single }
    }
}

/// Why entries cannot be served or converted; element indices are in the
/// source's storage order.
#[derive(Debug)]
pub(crate) enum Fault {
    /// Element `i` is infinite or its magnitude exceeds `MAX_ENTRY`.
    OutOfRange(usize, f32),
    /// Element `i` holds a value the target precision cannot hold.
    Unrepresentable(usize, f32),
    /// The file could not be read as loaded (changed on disk, I/O error).
    Read(Error),
    /// An earlier read of this part failed (its error was reported then).
    Failed,
}

/// The largest magnitude of an entry. Beyond it a lookup's products (the
/// frame rotations sum 4 entries, colour weights reach about 3, a sample
/// weight divides by a pdf ≥ about 0.01) could overflow f32 (3.4·10³⁸):
/// 10³⁰ leaves eight orders of magnitude, far above any measured or
/// tabulated reflectance. NaN (a hole) is not out of range.
pub const MAX_ENTRY: f32 = 1e30;

/// Whether `x` is infinite or beyond `MAX_ENTRY` in magnitude.
#[inline]
pub(crate) fn out_of_range(x: f32) -> bool {
    x.abs() > MAX_ENTRY
}

/// `Err(OutOfRange)` with the index (offset by `start`) of the first value out of range.
pub(crate) fn first_out_of_range(v: &[f32], start: usize) -> Result<(), Fault> {
    match v.iter().position(|&x| out_of_range(x)) {
        Some(k) => Err(Fault::OutOfRange(start + k, v[k])),
        None => Ok(()),
    }
}

pub(crate) enum Storage {
    /// Little-endian f32 rows read from the file on first use.
    Cached(RowCache),
    Single(Vec<f32>),
    Half(Vec<f16>),
}

/// The entries of a table in memory, in storage order.
pub enum Entries<'a> {
    /// 32-bit floats.
    Single(&'a [f32]),
    /// IEEE half floats.
    Half(&'a [f16]),
}

/// An element type of the in-memory forms.
pub(crate) trait Elem: Copy {
    fn f32(self) -> f32;
}
impl Elem for f32 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self
    }
}
impl Elem for f16 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self.to_f32()
    }
}

impl Storage {
    pub(crate) fn len(&self) -> usize {
        match self {
            Storage::Cached(c) => c.len(),
            Storage::Single(v) => v.len(),
            Storage::Half(v) => v.len(),
        }
    }

    /// Makes the part holding element `i` readable (a no-op unless cached).
    #[inline(always)]
    pub(crate) fn ensure(&self, i: usize) -> Result<(), Fault> {
        match self {
            Storage::Cached(c) => c.ensure_row(i),
            _ => Ok(()),
        }
    }

    /// Element `i` as f32.
    pub(crate) fn get(&self, i: usize) -> Result<f32, Fault> {
        Ok(match self {
            Storage::Cached(c) => {
                c.ensure_row(i)?;
                assert!(i < c.len());
                // SAFETY: in bounds, and its row is READY (see RowCache).
                unsafe { *c.ptr().add(i) }
            }
            Storage::Single(v) => v[i],
            Storage::Half(v) => v[i].to_f32(),
        })
    }

    /// The entries when they are all in memory (`None` for the row cache).
    pub(crate) fn entries(&self) -> Option<Entries<'_>> {
        match self {
            Storage::Cached(_) => None,
            Storage::Single(v) => Some(Entries::Single(v)),
            Storage::Half(v) => Some(Entries::Half(v)),
        }
    }

    pub(crate) fn cache(&self) -> Option<&RowCache> {
        match self {
            Storage::Cached(c) => Some(c),
            _ => None,
        }
    }

    /// Bytes held in memory for converted entries (0 for the row cache,
    /// which commits memory as rows are read: see `rows_read`).
    pub(crate) fn owned_bytes(&self) -> usize {
        match self {
            Storage::Cached(_) => 0,
            Storage::Single(v) => 4 * v.len(),
            Storage::Half(v) => 2 * v.len(),
        }
    }

    /// Rows of the row cache read so far (0 otherwise).
    pub(crate) fn rows_read(&self) -> usize {
        self.cache().map_or(0, RowCache::rows_filled)
    }

    /// Converts full-layout entries (16 per band, nodes of `n_bands` bands
    /// in rows of `row_len` elements) into `layout`, in one parallel pass
    /// over the rows.
    pub(crate) fn convert(&self, row_len: usize, n_bands: usize, layout: Layout) -> Result<Storage, Fault> {
        match layout.precision {
            Precision::Single => self.convert_into(row_len, n_bands, layout, Some).map(Storage::Single),
            Precision::Half => {
                let max = f16::MAX.to_f32();
                self.convert_into(row_len, n_bands, layout, |x| (x.abs() <= max || x.is_nan()).then(|| f16::from_f32(x))).map(Storage::Half)
            }
        }
    }

    fn convert_into<T: Copy + Default + Send>(
        &self,
        row_len: usize,
        n_bands: usize,
        layout: Layout,
        to: impl Fn(f32) -> Option<T> + Sync,
    ) -> Result<Vec<T>, Fault> {
        let (b0, nb, e_out) = (layout.bands.0, layout.bands.1 - layout.bands.0, layout.entries);
        let node_len = 16 * n_bands;
        let row_nodes = row_len / node_len;
        let out_row = row_nodes * nb * e_out;
        let mut out = vec![T::default(); self.len() / row_len * out_row];
        // The first failing row in storage order, so the index reported is the first.
        let failed = out
            .par_chunks_mut(out_row.max(1))
            .enumerate()
            .map_init(Vec::new, |buf, (r, o)| {
                let row = self.row(r, row_len, buf)?;
                for h in 0..row_nodes {
                    for b in 0..nb {
                        for e in 0..e_out {
                            let i = h * node_len + (b0 + b) * 16 + e;
                            let (x, src) = (row[i], r * row_len + i);
                            if out_of_range(x) {
                                return Err(Fault::OutOfRange(src, x));
                            }
                            o[(h * nb + b) * e_out + e] = to(x).ok_or(Fault::Unrepresentable(src, x))?;
                        }
                    }
                }
                Ok(())
            })
            .find_first(Result::is_err);
        match failed {
            Some(Err(f)) => Err(f),
            _ => Ok(out),
        }
    }

    /// `f` applied to every node (its `node_len` consecutive elements, as
    /// f32), in one parallel pass over the rows of `row_len` elements; the
    /// row cache is read around, not filled. Fails on an infinite entry.
    pub(crate) fn reduce_nodes<T: Copy + Default + Send>(
        &self,
        row_len: usize,
        node_len: usize,
        f: impl Fn(&[f32]) -> T + Sync,
    ) -> Result<Vec<T>, Fault> {
        let per_row = row_len / node_len;
        let mut out = vec![T::default(); self.len() / node_len];
        let failed = out
            .par_chunks_mut(per_row.max(1))
            .enumerate()
            .map_init(Vec::new, |buf: &mut Vec<f32>, (r, o)| {
                let row: &[f32] = match self {
                    Storage::Cached(c) => {
                        buf.resize(row_len, 0.0);
                        c.read_rows(r, buf)?;
                        buf
                    }
                    Storage::Single(v) => &v[r * row_len..(r + 1) * row_len],
                    Storage::Half(v) => {
                        buf.clear();
                        buf.extend(v[r * row_len..(r + 1) * row_len].iter().map(|x| x.to_f32()));
                        buf
                    }
                };
                first_out_of_range(row, r * row_len)?;
                for (n, o) in o.iter_mut().enumerate() {
                    *o = f(&row[n * node_len..(n + 1) * node_len]);
                }
                Ok(())
            })
            .find_first(Result::is_err);
        match failed {
            Some(Err(f)) => Err(f),
            _ => Ok(out),
        }
    }

    /// Row `r` (`row_len` elements) of a full-layout source: in place, or
    /// read into `buf`. (Half tables are converted ones, never a source.)
    fn row<'a>(&'a self, r: usize, row_len: usize, buf: &'a mut Vec<f32>) -> Result<&'a [f32], Fault> {
        match self {
            Storage::Cached(c) => {
                buf.resize(row_len, 0.0);
                c.read_rows(r, buf)?;
                Ok(buf)
            }
            Storage::Single(v) => Ok(&v[r * row_len..(r + 1) * row_len]),
            Storage::Half(_) => unreachable!("a converted table is not converted again"),
        }
    }
}

/// The bands of a table integrated into colour channels, node by node:
/// `out[node][c][e] = Σ_b weights[b][c]·values[node][b][e]` (f64 sums
/// rounded once), for `values` laid out node-major, then band, then
/// `entries`. Returns None unless every entry is finite and every M00 ≥ 0:
/// only then does a per-band lookup (which zeroes NaN matrices and clamps
/// M00 at 0 before weighting) equal the integrated one, interpolation being
/// linear.
pub fn integrate_colour(values: &[f32], entries: usize, weights: &[[f64; 3]], channels: usize) -> Option<Vec<f32>> {
    let bands = weights.len();
    let node = bands * entries;
    if bands == 0 || values.len() % node != 0 {
        return None;
    }
    let exact = values.par_chunks(entries).all(|m| m.iter().all(|x| x.is_finite()) && m[0] >= 0.0);
    if !exact {
        return None;
    }
    let mut out = vec![0f32; values.len() / node * channels * entries];
    out.par_chunks_mut(channels * entries).zip(values.par_chunks(node)).for_each(|(o, v)| {
        for c in 0..channels {
            for e in 0..entries {
                o[c * entries + e] = (0..bands).map(|b| weights[b][c] * v[b * entries + e] as f64).sum::<f64>() as f32;
            }
        }
    });
    Some(out)
}
