//! One table per file and layout per process: BSDFs that reference the same
//! file (the same contents: device, inode, size and times) and need the same
//! layout share one `Table`, opened and converted once. The key is the file's
//! identity and, for a conversion, its exact layout (entries, bands kept,
//! precision), so a band subset never stands in for the full table. Tables
//! are held weakly, so a table is freed with the last BSDF using it; a file
//! changed on disk is opened anew for new BSDFs, while existing ones keep
//! theirs.
//!
//! Each key has its own slot: loading one table never waits for another
//! (a scene's BSDFs on different files load in parallel), and concurrent
//! loads of one key wait for the first and share its result.

use crate::error::{Error, Result};
use crate::storage::Layout;
use crate::table::Table;
use crate::tabulated::Tabulated;
use crate::tensor_file::Identity;
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};

/// What a shared table is: a file as stored, or a conversion of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Key {
    Stored(Identity),
    Converted(Identity, Layout),
}

/// One value per key, made once while its slot is locked.
type Slot<T> = Arc<Mutex<Weak<T>>>;

/// Slots by key, locked only to find or add a slot, never while a value is made.
struct Registry<K, T>(Mutex<Vec<(K, Slot<T>)>>);

impl<K, T> Registry<K, T> {
    const fn new() -> Self {
        Registry(Mutex::new(Vec::new()))
    }

    /// The value of the first slot whose key `matches` (else of a new slot
    /// under `key`), made by `make` if the slot holds none. `make` also says
    /// whether its value may be shared under this key.
    fn get(&self, matches: impl Fn(&K) -> bool, key: impl FnOnce() -> K, make: impl FnOnce() -> Result<(Arc<T>, bool)>) -> Result<Arc<T>> {
        let slot = {
            let mut slots = self.0.lock().unwrap_or_else(|e| e.into_inner());
            // A slot only the registry holds is locked by nobody: drop it once its value is gone.
            slots.retain(|(_, s)| Arc::strong_count(s) > 1 || s.lock().unwrap_or_else(|e| e.into_inner()).strong_count() > 0);
            match slots.iter().find(|(k, _)| matches(k)) {
                Some((_, s)) => s.clone(),
                None => {
                    let s = Slot::default();
                    slots.push((key(), s.clone()));
                    s
                }
            }
        };
        let mut held = slot.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = held.upgrade() {
            return Ok(v);
        }
        let (v, share) = make()?;
        if share {
            *held = Arc::downgrade(&v);
        }
        Ok(v)
    }
}

static TABLES: Registry<Key, Table> = Registry::new();

/// The table at `path` as stored, shared with every other user of the same file.
pub fn open(path: &Path) -> Result<Arc<Table>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, &e))?;
    let key = Key::Stored(Identity::of(&meta));
    TABLES.get(
        |k| *k == key,
        || key,
        || {
            let t = Table::open(path)?;
            // Shared only if the file opened is the one looked up (not replaced in between).
            let same_file = t.identity.map(Key::Stored) == Some(key);
            Ok((Arc::new(t), same_file))
        },
    )
}

/// `raw` (a table as stored, from `open`) in `layout`, converted once and
/// shared; `layout`'s bands index the file's bands.
pub fn in_layout(raw: &Arc<Table>, layout: Layout) -> Result<Arc<Table>> {
    if layout == raw.layout() {
        return Ok(raw.clone());
    }
    let Some(identity) = raw.identity else { return Ok(Arc::new(raw.convert(layout)?)) };
    let key = Key::Converted(identity, layout);
    TABLES.get(|k| *k == key, || key, || Ok((Arc::new(raw.convert(layout)?), true)))
}

/// Tabulated sampling distributions, one per shared table (keyed by the
/// table itself, held weakly).
static TABULATED: Registry<Weak<Table>, Tabulated> = Registry::new();

/// The sampling distributions of `table`, built once and shared by every
/// BSDF on it (held weakly, like the tables).
pub fn tabulated(table: &Arc<Table>) -> Result<Arc<Tabulated>> {
    TABULATED.get(
        |t| t.strong_count() > 0 && std::ptr::eq(t.as_ptr(), Arc::as_ptr(table)),
        || Arc::downgrade(table),
        || Ok((Arc::new(Tabulated::build(table)?), true)),
    )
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

    /// A value being made for one key holds up neither other keys nor the
    /// registry; concurrent requests for the same key make it once.
    #[test]
    fn slots_are_locked_per_key() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        use std::sync::mpsc;
        use std::time::Duration;
        static R: Registry<u32, u32> = Registry::new();
        static MADE: AtomicUsize = AtomicUsize::new(0);
        let (started, wait_started) = mpsc::channel();
        let (release, wait_release) = mpsc::channel::<()>();
        std::thread::scope(|s| {
            let slow = s.spawn(move || {
                R.get(
                    |k| *k == 1,
                    || 1,
                    || {
                        started.send(()).unwrap();
                        wait_release.recv_timeout(Duration::from_secs(20)).expect("key 2 waited for key 1");
                        Ok((Arc::new(1), true))
                    },
                )
            });
            wait_started.recv().unwrap();
            let fast = R.get(|k| *k == 2, || 2, || Ok((Arc::new(2), true))).unwrap();
            release.send(()).unwrap();
            let slow = slow.join().unwrap().unwrap();
            assert_eq!((*slow, *fast), (1, 2));
            let same: Vec<_> = (0..4)
                .map(|_| {
                    s.spawn(|| {
                        R.get(
                            |k| *k == 3,
                            || 3,
                            || {
                                MADE.fetch_add(1, Ordering::SeqCst);
                                std::thread::sleep(Duration::from_millis(50));
                                Ok((Arc::new(3), true))
                            },
                        )
                        .unwrap()
                    })
                })
                .collect();
            let values: Vec<Arc<u32>> = same.into_iter().map(|t| t.join().unwrap()).collect();
            assert!(values.iter().all(|v| Arc::ptr_eq(v, &values[0])) && MADE.load(Ordering::SeqCst) == 1);
        });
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
