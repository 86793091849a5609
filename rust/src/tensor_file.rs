//! Reader for Mitsuba's TensorFile format (`.pbsdf` tables), SPEC §2.
//!
//! The file is memory-mapped; a field whose bytes already have the in-memory
//! layout (little-endian f32, 4-byte aligned) is handed out without a copy,
//! so pages of a large table are only read when a lookup touches them.
//! Every offset and size is bounds-checked with overflow-checked arithmetic
//! before any byte is read.

use crate::error::{Error, Result};
use memmap2::Mmap;
use std::borrow::Cow;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

const MAGIC: &[u8; 12] = b"tensor_file\0";

/// Element types of the format (Mitsuba's `Struct::Type` numbering).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
}

impl Dtype {
    pub fn from_code(code: u8) -> Option<Dtype> {
        Some(match code {
            1 => Dtype::U8,
            2 => Dtype::I8,
            3 => Dtype::U16,
            4 => Dtype::I16,
            5 => Dtype::U32,
            6 => Dtype::I32,
            7 => Dtype::U64,
            8 => Dtype::I64,
            9 => Dtype::F16,
            10 => Dtype::F32,
            11 => Dtype::F64,
            _ => return None,
        })
    }
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Field {
    pub name: String,
    pub dtype: Dtype,
    pub offset: u64,
    pub shape: Vec<u64>,
    /// Number of elements (product of `shape`, overflow-checked).
    pub len: usize,
}

/// An opened TensorFile. Cheap to clone (the mapping is shared).
#[derive(Clone)]
pub struct TensorFile {
    path: PathBuf,
    map: Arc<Mmap>,
    fields: Vec<Field>,
}

/// Little-endian cursor over the header that reports truncation as an error.
struct Cursor<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or_else(|| {
            Error::format(self.path, format!("header truncated at byte {}", self.pos))
        })?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
}

impl TensorFile {
    pub fn open(path: &Path) -> Result<TensorFile> {
        let io = |e: std::io::Error| Error::new(crate::error::ErrorKind::Io, Some(path), e.to_string());
        let file = File::open(path).map_err(io)?;
        if file.metadata().map_err(io)?.is_dir() {
            return Err(Error::new(crate::error::ErrorKind::Io, Some(path), "is a directory"));
        }
        // SAFETY: the mapping is read-only; a concurrent truncation of the file by
        // another process is outside what any mmap-based reader can defend against.
        let map = unsafe { Mmap::map(&file) }.map_err(io)?;
        let fields = parse_header(&map, path)?;
        Ok(TensorFile { path: path.to_path_buf(), map: Arc::new(map), fields })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn fields(&self) -> &[Field] {
        &self.fields
    }
    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// The raw bytes of a field (already bounds-checked at open).
    pub fn bytes(&self, f: &Field) -> &[u8] {
        let start = f.offset as usize;
        &self.map[start..start + f.len * f.dtype.size()]
    }

    /// The field as f32 values: borrowed from the mapping when the layout
    /// allows, converted otherwise.
    pub fn to_f32(&self, f: &Field) -> Cow<'_, [f32]> {
        let bytes = self.bytes(f);
        if f.dtype == Dtype::F32 && cfg!(target_endian = "little") {
            // SAFETY: f32 has no invalid bit patterns; align_to only yields the
            // middle slice when it is correctly aligned.
            let (head, mid, _) = unsafe { bytes.align_to::<f32>() };
            if head.is_empty() && mid.len() == f.len {
                return Cow::Borrowed(mid);
            }
        }
        Cow::Owned(self.convert_f64(f).into_iter().map(|v| v as f32).collect())
    }

    /// The field converted to f64 (for grids and small fields).
    pub fn convert_f64(&self, f: &Field) -> Vec<f64> {
        let b = self.bytes(f);
        let n = f.dtype.size();
        let el = |i: usize| -> &[u8] { &b[i * n..(i + 1) * n] };
        (0..f.len)
            .map(|i| {
                let e = el(i);
                match f.dtype {
                    Dtype::U8 => e[0] as f64,
                    Dtype::I8 => e[0] as i8 as f64,
                    Dtype::U16 => u16::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::I16 => i16::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::U32 => u32::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::I32 => i32::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::U64 => u64::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::I64 => i64::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::F16 => half::f16::from_le_bytes(e.try_into().unwrap()).to_f64(),
                    Dtype::F32 => f32::from_le_bytes(e.try_into().unwrap()) as f64,
                    Dtype::F64 => f64::from_le_bytes(e.try_into().unwrap()),
                }
            })
            .collect()
    }

    /// Keeps the mapping alive for zero-copy views held elsewhere.
    pub fn mapping(&self) -> Arc<Mmap> {
        self.map.clone()
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Vec<Field>> {
    let mut c = Cursor { bytes, pos: 0, path };
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(Error::format(path, "not a TensorFile (missing 'tensor_file' magic)"));
    }
    c.take(MAGIC.len())?;
    let (major, minor) = (c.u8()?, c.u8()?);
    if major != 1 {
        return Err(Error::format(path, format!("unsupported TensorFile version {major}.{minor}")));
    }
    let count = c.u32()?;
    let mut fields: Vec<Field> = Vec::new();
    for k in 0..count {
        let name_len = c.u16()? as usize;
        let name = String::from_utf8(c.take(name_len)?.to_vec())
            .map_err(|_| Error::format(path, format!("field {k}: name is not UTF-8")))?;
        let ndim = c.u16()? as usize;
        let code = c.u8()?;
        let dtype = Dtype::from_code(code)
            .ok_or_else(|| Error::format(path, format!("field '{name}': unknown dtype code {code}")))?;
        let offset = c.u64()?;
        let mut shape = Vec::with_capacity(ndim.min(16));
        for _ in 0..ndim {
            shape.push(c.u64()?);
        }
        let len = shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d))
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| Error::format(path, format!("field '{name}': shape {shape:?} overflows")))?;
        let end = (len as u64)
            .checked_mul(dtype.size() as u64)
            .and_then(|n| n.checked_add(offset))
            .ok_or_else(|| Error::format(path, format!("field '{name}': size overflows")))?;
        if len > 0 && end > bytes.len() as u64 {
            return Err(Error::format(
                path,
                format!(
                    "field '{name}' (shape {shape:?}) needs bytes {offset}..{end} but the file has {} bytes (truncated or corrupt)",
                    bytes.len()
                ),
            ));
        }
        if fields.iter().any(|f| f.name == name) {
            return Err(Error::format(path, format!("field '{name}' appears twice")));
        }
        fields.push(Field { name, dtype, offset: if len == 0 { 0 } else { offset }, shape, len });
    }
    Ok(fields)
}

/// Writes a TensorFile (used by tests and tools to make tables).
pub fn write(path: &Path, fields: &[(&str, Dtype, &[u64], &[u8])]) -> std::io::Result<()> {
    let mut header = Vec::new();
    header.extend_from_slice(MAGIC);
    header.extend_from_slice(&[1u8, 0u8]);
    header.extend_from_slice(&(fields.len() as u32).to_le_bytes());
    let header_len: usize = header.len()
        + fields.iter().map(|(n, _, s, _)| 2 + n.len() + 2 + 1 + 8 + 8 * s.len()).sum::<usize>();
    let mut offset = header_len.next_multiple_of(8);
    let mut offsets = Vec::new();
    for (name, dtype, shape, data) in fields {
        let code = match dtype {
            Dtype::U8 => 1u8,
            Dtype::I8 => 2,
            Dtype::U16 => 3,
            Dtype::I16 => 4,
            Dtype::U32 => 5,
            Dtype::I32 => 6,
            Dtype::U64 => 7,
            Dtype::I64 => 8,
            Dtype::F16 => 9,
            Dtype::F32 => 10,
            Dtype::F64 => 11,
        };
        header.extend_from_slice(&(name.len() as u16).to_le_bytes());
        header.extend_from_slice(name.as_bytes());
        header.extend_from_slice(&(shape.len() as u16).to_le_bytes());
        header.push(code);
        header.extend_from_slice(&(offset as u64).to_le_bytes());
        for d in shape.iter() {
            header.extend_from_slice(&d.to_le_bytes());
        }
        offsets.push(offset);
        offset = (offset + data.len()).next_multiple_of(8);
    }
    let mut out = header;
    for ((_, _, _, data), off) in fields.iter().zip(offsets) {
        out.resize(off, 0);
        out.extend_from_slice(data);
    }
    std::fs::write(path, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn round_trip_zero_copy() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        let data = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        write(&p, &[("a", Dtype::F32, &[2, 3], &data), ("b", Dtype::U16, &[2], &[7, 0, 9, 0])]).unwrap();
        let tf = TensorFile::open(&p).unwrap();
        let a = tf.field("a").unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        let v = tf.to_f32(a);
        assert!(matches!(v, Cow::Borrowed(_)), "aligned f32 must not be copied");
        assert_eq!(&v[..], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(tf.convert_f64(tf.field("b").unwrap()), vec![7.0, 9.0]);
    }

    #[test]
    fn converts_f16_and_f64() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        let h: Vec<u8> = [0.5f32, -2.0].iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect();
        let d: Vec<u8> = [0.25f64, 8.0].iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("h", Dtype::F16, &[2], &h), ("d", Dtype::F64, &[2], &d)]).unwrap();
        let tf = TensorFile::open(&p).unwrap();
        assert_eq!(&tf.to_f32(tf.field("h").unwrap())[..], &[0.5, -2.0]);
        assert_eq!(&tf.to_f32(tf.field("d").unwrap())[..], &[0.25, 8.0]);
    }

    #[test]
    fn rejects_bad_files_with_the_path_in_the_message() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.pbsdf");
        std::fs::write(&p, b"hello").unwrap();
        let e = TensorFile::open(&p).err().unwrap();
        assert!(e.to_string().contains("bad.pbsdf") && e.to_string().contains("magic"), "{e}");

        // Offset past the end of the file (the reference crashes here).
        let data = f32_bytes(&[1.0; 4]);
        write(&p, &[("a", Dtype::F32, &[4], &data)]).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let off_pos = 12 + 2 + 4 + 2 + 1 + 2 + 1;
        bytes[off_pos..off_pos + 8].copy_from_slice(&1_000_000u64.to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let e = TensorFile::open(&p).err().unwrap();
        assert!(e.to_string().contains("truncated or corrupt"), "{e}");

        // Shape product overflow.
        bytes[off_pos..off_pos + 8].copy_from_slice(&64u64.to_le_bytes());
        bytes[off_pos + 8..off_pos + 16].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        assert!(TensorFile::open(&p).err().unwrap().to_string().contains("overflow"));

        // Truncated header.
        std::fs::write(&p, &bytes[..20]).unwrap();
        assert!(TensorFile::open(&p).err().unwrap().to_string().contains("header truncated"));
    }

    #[test]
    fn reads_the_real_spectralon_header() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf");
        let tf = TensorFile::open(&p).unwrap();
        let m = tf.field("M").unwrap();
        assert_eq!(m.shape, vec![22, 9, 9, 5, 4, 4]);
        assert_eq!(m.dtype, Dtype::F32);
        assert_eq!(tf.convert_f64(tf.field("wvls").unwrap()), vec![450.0, 500.0, 550.0, 600.0, 650.0]);
        assert_eq!(tf.field("theta_h").unwrap().len, 0);
    }
}
