//! Atomic file writes: write to a temporary name in the same folder, then rename,
//! so a crash, an error or a full disk never leaves a half-written file in place
//! and never touches the file that was there before.
//!
//! Every file the project writes for a user goes through here ([`AtomicFile`],
//! [`write_atomic`]) or charges its appends with [`charge_write`]. For the tests of a
//! full disk, `PROPHNET_TEST_WRITE_LIMIT=<bytes>` makes this process's writes fail
//! with "no space left on device" once that many bytes have been written (read once,
//! at the first write; unset, nothing is counted).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::OnceLock;

/// The environment variable of the simulated disk size (tests only).
pub const WRITE_LIMIT_ENV: &str = "PROPHNET_TEST_WRITE_LIMIT";

/// Bytes this process may still write under [`WRITE_LIMIT_ENV`] (`None`: no limit).
fn write_budget() -> Option<&'static AtomicU64> {
    static BUDGET: OnceLock<Option<AtomicU64>> = OnceLock::new();
    BUDGET
        .get_or_init(|| {
            std::env::var(WRITE_LIMIT_ENV)
                .ok()
                .and_then(|v| v.parse::<u64>().ok())
                .map(AtomicU64::new)
        })
        .as_ref()
}

/// Accounts for `bytes` about to be written: an error like a full disk's when the
/// simulated limit ([`WRITE_LIMIT_ENV`]) is exhausted, `Ok` otherwise (and always
/// without the variable).
pub fn charge_write(bytes: usize) -> std::io::Result<()> {
    let Some(budget) = write_budget() else {
        return Ok(());
    };
    let wanted = bytes as u64;
    let granted = budget.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |left| {
        left.checked_sub(wanted)
    });
    match granted {
        Ok(_) => Ok(()),
        Err(_) => {
            budget.store(0, Ordering::SeqCst);
            Err(std::io::Error::new(
                std::io::ErrorKind::StorageFull,
                format!("No space left on device (simulated by {WRITE_LIMIT_ENV})"),
            ))
        }
    }
}

/// `dir/name` → `dir/.name.tmp<pid>-<n>`: same folder (so the rename is atomic), a
/// name no other writer — process or thread — uses at the same time.
pub fn temp_path(path: &Path) -> PathBuf {
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp{}-{n}", std::process::id()))
}

/// A file being written under a temporary name: it appears under its own name only
/// at [`AtomicFile::commit`] (synced, renamed, folder synced); dropped uncommitted —
/// after an error, a full disk, a panic — its temporary file is removed.
pub struct AtomicFile {
    path: PathBuf,
    temp: PathBuf,
    file: Option<File>,
}

impl AtomicFile {
    /// Starts writing `path` (its folder must exist).
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let temp = temp_path(path);
        let file = File::create(&temp)?;
        Ok(Self {
            path: path.to_path_buf(),
            temp,
            file: Some(file),
        })
    }

    /// The final name.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary name being written.
    pub fn temp_path(&self) -> &Path {
        &self.temp
    }

    /// The open temporary file (e.g. to lock it).
    pub fn file(&self) -> &File {
        self.file.as_ref().expect("open until commit")
    }

    /// Syncs the bytes to disk and renames the file into place; after a crash the
    /// final name holds the old or the new file, whole.
    pub fn commit(mut self) -> std::io::Result<()> {
        let file = self.file.take().expect("open until commit");
        let result = file.sync_all().and_then(|()| {
            drop(file);
            std::fs::rename(&self.temp, &self.path)
        });
        if result.is_err() {
            let _ = std::fs::remove_file(&self.temp);
        }
        result?;
        sync_parent(&self.path);
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        charge_write(buf.len())?;
        self.file.as_mut().expect("open until commit").write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.as_mut().expect("open until commit").flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

/// Writes `bytes` to `path` through an [`AtomicFile`]: synced before the rename (a
/// crash right after leaves the old or the new file, never an empty one); nothing
/// is left behind when writing fails.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut file = AtomicFile::create(path)?;
    file.write_all(bytes)?;
    file.commit()
}

/// Moves a fully written temporary file into place: syncs its bytes to disk, renames
/// it to `path` and syncs the folder, so that after a crash `path` holds either the
/// old or the new file, whole.
pub fn sync_and_rename(temp: &Path, path: &Path) -> std::io::Result<()> {
    std::fs::OpenOptions::new()
        .write(true)
        .open(temp)?
        .sync_all()?;
    std::fs::rename(temp, path)?;
    sync_parent(path);
    Ok(())
}

/// Syncs the folder of `path` so that a rename into it survives a crash (best effort:
/// not every platform can open a folder).
pub fn sync_parent(path: &Path) {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        if let Ok(folder) = std::fs::File::open(parent) {
            let _ = folder.sync_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_uncommitted_file_leaves_nothing_and_the_old_file_stays() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.txt");
        std::fs::write(&path, b"old").unwrap();
        {
            let mut file = AtomicFile::create(&path).unwrap();
            file.write_all(b"new, unfinished").unwrap();
            assert!(file.temp_path().is_file());
        }
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        assert_ne!(temp_path(&path), temp_path(&path), "unique temporary names");
    }
}
