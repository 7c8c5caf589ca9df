//! Atomic file writes: write to a temporary name in the same folder, then rename,
//! so a crash or error never leaves a half-written file in place.

use std::path::{Path, PathBuf};

/// `dir/name` → `dir/.name.tmp<pid>` (same folder, so the rename is atomic).
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Writes `bytes` to `path` through [`temp_path`], synced to disk before the rename
/// (a crash right after leaves the old or the new file, never an empty one); the
/// temporary file is removed when writing fails.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let temp = temp_path(path);
    let result = std::fs::write(&temp, bytes).and_then(|()| sync_and_rename(&temp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    result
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
