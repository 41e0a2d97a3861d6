//! Atomic whole-file writes: write a temporary file beside the target, fsync it, rename it
//! over the target, fsync the folder. A reader sees the old file or the new one, never a mix.

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::Path;

use super::StoreError;

/// Replaces `path` with `bytes` atomically (and durably, once this returns).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| StoreError::Format(format!("{} is not a file path", path.display())))?
        .to_string_lossy();
    let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = OpenOptions::new().write(true).create(true).truncate(true).open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        // The rename is durable only once the folder entry is.
        File::open(dir)?.sync_all()
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(StoreError::io(path, e));
    }
    Ok(())
}

/// Reads a JSON file kept with [`write_atomic`]: `Ok(None)` when there is none. One that
/// cannot be read or parsed is moved aside to `<name>.damaged-<unix seconds>` (and logged)
/// and `Err` says why, so the caller starts afresh knowing the old file was not read — and
/// never writes over data it could not read.
pub fn read_json_or_set_aside<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>, String> {
    let why = match fs::read(path) {
        Ok(b) => match serde_json::from_slice(&b) {
            Ok(v) => return Ok(Some(v)),
            Err(e) => format!("is damaged ({e})"),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => format!("cannot be read ({e})"),
    };
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let aside = path.with_file_name(format!("{name}.damaged-{secs}"));
    tracing::error!("{} {why}; moved to {}", path.display(), aside.display());
    let _ = fs::rename(path, &aside);
    Err(why)
}
