//! Reader for Mitsuba's TensorFile format (`.pbsdf` tables): a magic
//! string, a version, then per field its name, shape, element type and byte
//! offset (see `docs/ARCHITECTURE.md`).
//!
//! The file is read with positioned reads (`pread`) from a handle held open,
//! never memory-mapped: a file truncated or rewritten by another process
//! while a table holds it then gives an error instead of SIGBUS. Each read
//! is followed by a check of the file's identity (device, inode, size and
//! modification time, which every write updates), so bytes read while a
//! writer was at work are never used. A file atomically replaced (renamed
//! over) keeps being read as loaded: the handle holds the old inode. (The
//! status-change time is left out because unlinking the old inode changes
//! it; a rewrite that restores both size and modification time is not seen.) Every offset and
//! size is bounds-checked with overflow-checked arithmetic before any byte
//! is read.

use crate::error::{Error, ErrorKind, Result};
use std::collections::HashSet;
use std::fs::{File, Metadata};
use std::os::unix::fs::{FileExt, MetadataExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const MAGIC: &[u8; 12] = b"tensor_file\0";
/// Headers are a few hundred bytes; a larger one is corrupt.
const MAX_HEADER: u64 = 1 << 24;

/// Element types of the format (Mitsuba's `Struct::Type` numbering).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// uint8
    U8,
    /// int8
    I8,
    /// uint16
    U16,
    /// int16
    I16,
    /// uint32
    U32,
    /// int32
    I32,
    /// uint64
    U64,
    /// int64
    I64,
    /// IEEE half
    F16,
    /// float32
    F32,
    /// float64
    F64,
}

const DTYPES: [(u8, Dtype); 11] = [
    (1, Dtype::U8),
    (2, Dtype::I8),
    (3, Dtype::U16),
    (4, Dtype::I16),
    (5, Dtype::U32),
    (6, Dtype::I32),
    (7, Dtype::U64),
    (8, Dtype::I64),
    (9, Dtype::F16),
    (10, Dtype::F32),
    (11, Dtype::F64),
];

impl Dtype {
    /// The type with Mitsuba's code `code`, if any.
    pub fn from_code(code: u8) -> Option<Dtype> {
        DTYPES.iter().find(|d| d.0 == code).map(|d| d.1)
    }
    /// Mitsuba's code of this type.
    pub fn code(self) -> u8 {
        DTYPES.iter().find(|d| d.1 == self).map_or(0, |d| d.0)
    }
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

/// One field of the header.
#[derive(Debug, Clone)]
pub struct Field {
    /// The field's name.
    pub name: String,
    /// The element type.
    pub dtype: Dtype,
    /// Byte offset of the first element in the file (0 for empty fields).
    pub offset: u64,
    /// The shape (row-major).
    pub shape: Vec<u64>,
    /// Number of elements (product of `shape`, overflow-checked).
    pub len: usize,
}

/// What identifies the contents of a file: any write, truncation or
/// replacement changes at least one of these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Identity {
    /// Device.
    pub dev: u64,
    /// Inode.
    pub ino: u64,
    /// Size in bytes.
    pub size: u64,
    /// Modification time (seconds, nanoseconds).
    pub mtime: (i64, i64),
}

impl Identity {
    /// The identity of the file `meta` describes.
    pub fn of(meta: &Metadata) -> Identity {
        Identity { dev: meta.dev(), ino: meta.ino(), size: meta.size(), mtime: (meta.mtime(), meta.mtime_nsec()) }
    }
}

/// An open file and its identity when it was opened: reads are checked
/// against it.
#[derive(Debug)]
pub struct Source {
    path: PathBuf,
    file: File,
    identity: Identity,
}

impl Source {
    /// Opens `path` for reading and records its identity.
    pub fn open(path: &Path) -> Result<Source> {
        let file = File::open(path).map_err(|e| Error::io(path, &e))?;
        let meta = file.metadata().map_err(|e| Error::io(path, &e))?;
        if meta.is_dir() {
            return Err(Error::new(ErrorKind::Io, Some(path), "is a directory"));
        }
        Ok(Source { path: path.to_path_buf(), file, identity: Identity::of(&meta) })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The identity the file had when it was opened.
    pub fn identity(&self) -> Identity {
        self.identity
    }

    /// Fills `buf` from byte `offset`, then checks that the file is still
    /// what was opened (so the bytes are the loaded contents).
    pub fn read_at(&self, offset: u64, buf: &mut [u8]) -> Result<()> {
        let read = self.file.read_exact_at(buf, offset);
        self.check_unchanged()?;
        read.map_err(|e| Error::io(&self.path, &e))
    }

    /// An error if the file was written, truncated or replaced in place since it was opened.
    pub fn check_unchanged(&self) -> Result<()> {
        let now = self.file.metadata().map_err(|e| Error::io(&self.path, &e))?;
        let now = Identity::of(&now);
        if now == self.identity {
            return Ok(());
        }
        let what = if now.size != self.identity.size {
            format!("its size went from {} to {} bytes", self.identity.size, now.size)
        } else {
            "it was rewritten".to_string()
        };
        Err(Error::new(
            ErrorKind::Changed,
            Some(&self.path),
            format!("changed on disk since it was loaded ({what}); load the scene again to use the new contents"),
        ))
    }
}

/// An opened TensorFile: its header, and the file to read fields from.
/// Cheap to clone (the file handle is shared).
#[derive(Clone)]
pub struct TensorFile {
    source: Arc<Source>,
    fields: Vec<Field>,
}

/// Little-endian cursor over the header bytes read so far.
struct Cursor<'a> {
    bytes: &'a [u8],
    pos: usize,
}

/// Why a header could not be parsed from the bytes read so far.
enum Short {
    /// The header goes on past the bytes read.
    NeedMore,
    Bad(Error),
}

impl From<Error> for Short {
    fn from(e: Error) -> Short {
        Short::Bad(e)
    }
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], Short> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or(Short::NeedMore)?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> std::result::Result<[u8; N], Short> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
}

impl TensorFile {
    /// Opens `path` and parses its header (reading only the header).
    pub fn open(path: &Path) -> Result<TensorFile> {
        let source = Source::open(path)?;
        let size = source.identity.size;
        let mut n = size.min(4096);
        loop {
            let mut buf = vec![0u8; n as usize];
            source.read_at(0, &mut buf)?;
            match parse_header(&buf, size, path) {
                Ok(fields) => return Ok(TensorFile { source: Arc::new(source), fields }),
                Err(Short::Bad(e)) => return Err(e),
                Err(Short::NeedMore) if n < size && n < MAX_HEADER => n = (n * 16).min(size).min(MAX_HEADER),
                Err(Short::NeedMore) if n >= MAX_HEADER => {
                    return Err(Error::format(path, format!("header larger than {MAX_HEADER} bytes (corrupt)")))
                }
                Err(Short::NeedMore) => return Err(Error::format(path, format!("header truncated at byte {size}"))),
            }
        }
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        self.source.path()
    }
    /// The header's fields, in file order.
    pub fn fields(&self) -> &[Field] {
        &self.fields
    }
    /// The field named `name`, if any.
    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// The file the fields are read from.
    pub fn source(&self) -> Arc<Source> {
        self.source.clone()
    }

    /// The raw bytes of a field (its extent was checked at open).
    pub fn bytes(&self, f: &Field) -> Result<Vec<u8>> {
        let mut buf = vec![0u8; f.len * f.dtype.size()];
        self.source.read_at(f.offset, &mut buf)?;
        Ok(buf)
    }

    /// The field converted to f32 (tables stored in other float types).
    pub fn convert_f32(&self, f: &Field) -> Result<Vec<f32>> {
        Ok(self.convert_f64(f)?.into_iter().map(|v| v as f32).collect())
    }

    /// The field converted to f64 (grids and small fields).
    pub fn convert_f64(&self, f: &Field) -> Result<Vec<f64>> {
        let b = self.bytes(f)?;
        Ok(b.chunks_exact(f.dtype.size()).map(|e| decode(f.dtype, e)).collect())
    }
}

/// One little-endian element as f64.
fn decode(dtype: Dtype, e: &[u8]) -> f64 {
    let a = || -> [u8; 8] { std::array::from_fn(|k| e[k]) };
    match dtype {
        Dtype::U8 => e[0] as f64,
        Dtype::I8 => e[0] as i8 as f64,
        Dtype::U16 => u16::from_le_bytes([e[0], e[1]]) as f64,
        Dtype::I16 => i16::from_le_bytes([e[0], e[1]]) as f64,
        Dtype::U32 => u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as f64,
        Dtype::I32 => i32::from_le_bytes([e[0], e[1], e[2], e[3]]) as f64,
        Dtype::U64 => u64::from_le_bytes(a()) as f64,
        Dtype::I64 => i64::from_le_bytes(a()) as f64,
        Dtype::F16 => half::f16::from_le_bytes([e[0], e[1]]).to_f64(),
        Dtype::F32 => f32::from_le_bytes([e[0], e[1], e[2], e[3]]) as f64,
        Dtype::F64 => f64::from_le_bytes(a()),
    }
}

/// Parses the header from its first bytes; `size` is the file's length.
fn parse_header(bytes: &[u8], size: u64, path: &Path) -> std::result::Result<Vec<Field>, Short> {
    let mut c = Cursor { bytes, pos: 0 };
    let magic = c.take(MAGIC.len()).map_err(|_| Error::format(path, "not a TensorFile (missing 'tensor_file' magic)"))?;
    if magic != MAGIC {
        return Err(Error::format(path, "not a TensorFile (missing 'tensor_file' magic)").into());
    }
    let [major, minor] = c.array()?;
    if major != 1 {
        return Err(Error::format(path, format!("unsupported TensorFile version {major}.{minor}")).into());
    }
    let count = u32::from_le_bytes(c.array()?);
    let mut fields: Vec<Field> = Vec::new();
    let mut names = HashSet::new();
    for k in 0..count {
        let name_len = u16::from_le_bytes(c.array()?) as usize;
        let name =
            String::from_utf8(c.take(name_len)?.to_vec()).map_err(|_| Error::format(path, format!("field {k}: name is not UTF-8")))?;
        let ndim = u16::from_le_bytes(c.array()?) as usize;
        let [code] = c.array()?;
        let dtype = Dtype::from_code(code).ok_or_else(|| Error::format(path, format!("field '{name}': unknown dtype code {code}")))?;
        let offset = u64::from_le_bytes(c.array()?);
        let mut shape = Vec::with_capacity(ndim.min(16));
        for _ in 0..ndim {
            shape.push(u64::from_le_bytes(c.array()?));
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
        if len > 0 && end > size {
            return Err(Error::format(
                path,
                format!(
                    "field '{name}' (shape {shape:?}) needs bytes {offset}..{end} but the file has {size} bytes (truncated or corrupt)"
                ),
            )
            .into());
        }
        if !names.insert(name.clone()) {
            return Err(Error::format(path, format!("field '{name}' appears twice")).into());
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
    let header_len: usize = header.len() + fields.iter().map(|(n, _, s, _)| 2 + n.len() + 2 + 1 + 8 + 8 * s.len()).sum::<usize>();
    let mut offset = header_len.next_multiple_of(8);
    let mut offsets = Vec::new();
    for (name, dtype, shape, data) in fields {
        let code = dtype.code();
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
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        let data = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        write(&p, &[("a", Dtype::F32, &[2, 3], &data), ("b", Dtype::U16, &[2], &[7, 0, 9, 0])]).unwrap();
        let tf = TensorFile::open(&p).unwrap();
        let a = tf.field("a").unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(tf.convert_f32(a).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(tf.convert_f64(tf.field("b").unwrap()).unwrap(), vec![7.0, 9.0]);
    }

    #[test]
    fn converts_f16_and_f64() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        let h: Vec<u8> = [0.5f32, -2.0].iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect();
        let d: Vec<u8> = [0.25f64, 8.0].iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("h", Dtype::F16, &[2], &h), ("d", Dtype::F64, &[2], &d)]).unwrap();
        let tf = TensorFile::open(&p).unwrap();
        assert_eq!(tf.convert_f32(tf.field("h").unwrap()).unwrap(), vec![0.5, -2.0]);
        assert_eq!(tf.convert_f32(tf.field("d").unwrap()).unwrap(), vec![0.25, 8.0]);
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
    fn reads_after_a_change_on_disk_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        write(&p, &[("a", Dtype::F32, &[4], &f32_bytes(&[1.0; 4]))]).unwrap();
        let tf = TensorFile::open(&p).unwrap();
        let a = tf.field("a").unwrap().clone();
        // Atomic replacement: the open handle keeps the loaded contents.
        let q = dir.path().join("new.pbsdf");
        write(&q, &[("a", Dtype::F32, &[4], &f32_bytes(&[2.0; 4]))]).unwrap();
        std::fs::rename(&q, &p).unwrap();
        assert_eq!(tf.convert_f32(&a).unwrap(), vec![1.0; 4]);
        // Rewritten in place (same size) or truncated: an error naming the file.
        let tf = TensorFile::open(&p).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        write(&p, &[("a", Dtype::F32, &[4], &f32_bytes(&[3.0; 4]))]).unwrap();
        let e = tf.convert_f32(&a).unwrap_err();
        assert!(e.kind == ErrorKind::Changed && e.to_string().contains("t.pbsdf: changed on disk since it was loaded"), "{e}");
        let tf = TensorFile::open(&p).unwrap();
        std::fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(10).unwrap();
        let e = tf.convert_f32(&a).unwrap_err().to_string();
        assert!(e.contains("changed on disk") && e.contains("to 10 bytes"), "{e}");
    }

    #[test]
    fn reads_the_real_spectralon_header() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf");
        let tf = TensorFile::open(&p).unwrap();
        let m = tf.field("M").unwrap();
        assert_eq!(m.shape, vec![22, 9, 9, 5, 4, 4]);
        assert_eq!(m.dtype, Dtype::F32);
        assert_eq!(tf.convert_f64(tf.field("wvls").unwrap()).unwrap(), vec![450.0, 500.0, 550.0, 600.0, 650.0]);
        assert_eq!(tf.field("theta_h").unwrap().len, 0);
    }
}
