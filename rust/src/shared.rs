//! One table per file and layout per process: BSDFs that reference the same
//! file (the same contents: device, inode, size and times) and need the same
//! layout share one `Table`, opened and converted once. Tables are held
//! weakly, so a table is freed with the last BSDF using it; a file changed
//! on disk is opened anew for new BSDFs, while existing ones keep theirs.

use crate::error::{Error, Result};
use crate::storage::Layout;
use crate::table::Table;
use crate::tabulated::Tabulated;
use crate::tensor_file::Identity;
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};

struct Entry {
    identity: Identity,
    layout: Layout,
    table: Weak<Table>,
}

/// Held while a table is opened or converted, so that each is made once.
static OPEN: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

fn find(open: &[Entry], identity: Identity, layout: Option<Layout>) -> Option<Arc<Table>> {
    open.iter()
        .filter(|e| e.identity == identity && layout.is_none_or(|l| l == e.layout))
        .filter_map(|e| e.table.upgrade())
        .find(|t| layout.is_some() || t.layout() == Layout::full(t.bands.len()))
}

/// The table at `path` as stored, shared with every other user of the same file.
pub fn open(path: &Path) -> Result<Arc<Table>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, &e))?;
    let mut open = OPEN.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(t) = find(&open, Identity::of(&meta), None) {
        return Ok(t);
    }
    let t = Arc::new(Table::open(path)?);
    open.retain(|e| e.table.strong_count() > 0);
    if let Some(identity) = t.identity {
        open.push(Entry { identity, layout: t.layout(), table: Arc::downgrade(&t) });
    }
    Ok(t)
}

/// `raw` (a table as stored, from `open`) in `layout`, converted once and
/// shared; `layout`'s bands index the file's bands.
pub fn in_layout(raw: &Arc<Table>, layout: Layout) -> Result<Arc<Table>> {
    if layout == raw.layout() {
        return Ok(raw.clone());
    }
    let mut open = OPEN.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(t) = raw.identity.and_then(|id| find(&open, id, Some(layout))) {
        return Ok(t);
    }
    let t = Arc::new(raw.convert(layout)?);
    open.retain(|e| e.table.strong_count() > 0);
    if let Some(identity) = t.identity {
        open.push(Entry { identity, layout, table: Arc::downgrade(&t) });
    }
    Ok(t)
}

/// Tabulated sampling distributions, one per shared table.
static TABULATED: Mutex<Vec<(Weak<Table>, Weak<Tabulated>)>> = Mutex::new(Vec::new());

/// The sampling distributions of `table`, built once and shared by every
/// BSDF on it (held weakly, like the tables).
pub fn tabulated(table: &Arc<Table>) -> Result<Arc<Tabulated>> {
    let mut built = TABULATED.lock().unwrap_or_else(|e| e.into_inner());
    built.retain(|(t, d)| t.strong_count() > 0 && d.strong_count() > 0);
    if let Some(d) = built.iter().find(|(t, _)| std::ptr::eq(t.as_ptr(), Arc::as_ptr(table))).and_then(|(_, d)| d.upgrade()) {
        return Ok(d);
    }
    let d = Arc::new(Tabulated::build(table)?);
    built.push((Arc::downgrade(table), Arc::downgrade(&d)));
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::storage::Precision;

    fn spectralon() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf")
    }

    #[test]
    fn opened_once() {
        let p = spectralon();
        let a = open(&p).unwrap();
        let b = open(&p).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        let m00 = Layout { entries: 1, bands: (0, 5), precision: Precision::Single };
        let c = in_layout(&a, m00).unwrap();
        let d = in_layout(&b, m00).unwrap();
        assert!(Arc::ptr_eq(&c, &d) && !Arc::ptr_eq(&a, &c) && c.entries() == 1);
        assert!(Arc::ptr_eq(&in_layout(&a, a.layout()).unwrap(), &a));
        let (s, t) = (tabulated(&a).unwrap(), tabulated(&b).unwrap());
        assert!(Arc::ptr_eq(&s, &t) && !Arc::ptr_eq(&s, &tabulated(&c).unwrap()));
    }

    #[test]
    fn a_file_changed_on_disk_is_opened_anew() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.pbsdf");
        std::fs::copy(spectralon(), &p).unwrap();
        let a = open(&p).unwrap();
        // Replaced atomically by a copy: a new file, a new table; the old one
        // keeps serving what it loaded.
        let q = dir.path().join("new.pbsdf");
        std::fs::copy(spectralon(), &q).unwrap();
        std::fs::rename(&q, &p).unwrap();
        let b = open(&p).unwrap();
        assert!(!Arc::ptr_eq(&a, &b));
        assert!(a.value(12345).is_ok() && b.value(12345).is_ok());
    }
}
