//! Moving damaged files aside instead of deleting them or refusing to start: a damaged
//! trial folder or checkpoint goes to a `quarantine/` folder beside it, with a
//! `<name>.reason.txt` that says why, so that nothing is lost and `gaze doctor` can list it.
//! Also the clean-up of temporary files that interrupted atomic writes leave behind.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Name of the folder damaged files are moved to.
pub const QUARANTINE_DIR: &str = "quarantine";

/// Suffix of the file that says why an entry was quarantined.
pub const REASON_SUFFIX: &str = ".reason.txt";

/// One entry of a quarantine folder.
#[derive(Debug, Clone, PartialEq)]
pub struct Quarantined {
    /// Where it lies now.
    pub path: PathBuf,
    /// Why it was moved there.
    pub reason: String,
}

/// Moves `path` (a file or a folder) into `quarantine_dir` (created if missing) as
/// `<name>.<unix seconds>[-n]`, and writes the reason beside it. Returns the new path. The
/// move is a rename (no space needed, so it works on a full disk); the reason file is
/// best-effort.
pub fn move_aside(quarantine_dir: &Path, path: &Path, reason: &str) -> io::Result<PathBuf> {
    fs::create_dir_all(quarantine_dir)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "entry".into());
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let mut target = quarantine_dir.join(format!("{name}.{secs}"));
    let mut n = 1;
    while fs::symlink_metadata(&target).is_ok() {
        target = quarantine_dir.join(format!("{name}.{secs}-{n}"));
        n += 1;
    }
    fs::rename(path, &target)?;
    let reason_path = reason_file(&target);
    if let Err(e) = fs::write(&reason_path, format!("{}\nwas: {}\n", reason.trim_end(), path.display())) {
        tracing::warn!("could not write {}: {e}", reason_path.display());
    }
    if let Ok(d) = fs::File::open(quarantine_dir) {
        let _ = d.sync_all();
    }
    Ok(target)
}

fn reason_file(entry: &Path) -> PathBuf {
    let mut s = entry.as_os_str().to_owned();
    s.push(REASON_SUFFIX);
    PathBuf::from(s)
}

/// What `quarantine_dir` holds (empty when it does not exist), oldest first.
pub fn list(quarantine_dir: &Path) -> Vec<Quarantined> {
    let Ok(rd) = fs::read_dir(quarantine_dir) else { return vec![] };
    let mut out: Vec<(SystemTime, Quarantined)> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| !p.to_string_lossy().ends_with(REASON_SUFFIX))
        .map(|p| {
            let reason = fs::read_to_string(reason_file(&p))
                .ok()
                .and_then(|r| r.lines().next().map(str::to_string))
                .unwrap_or_else(|| "(no reason recorded)".into());
            let at = fs::symlink_metadata(&p).and_then(|m| m.modified()).unwrap_or(UNIX_EPOCH);
            (at, Quarantined { path: p, reason })
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.path.cmp(&b.1.path)));
    out.into_iter().map(|(_, q)| q).collect()
}

/// Whether `name` is a temporary file of [`super::write_atomic`]: `.<file>.tmp-<pid>`.
pub fn is_atomic_temp(name: &str) -> bool {
    name.starts_with('.')
        && name
            .rsplit_once(".tmp-")
            .is_some_and(|(head, pid)| head.len() > 1 && !pid.is_empty() && pid.chars().all(|c| c.is_ascii_digit()))
}

/// Removes the temporary files interrupted atomic writes left in `dir` (not recursive).
/// Only the one writer of a folder may call this (its own writes are never in flight
/// then). Returns what was removed.
pub fn remove_atomic_temps(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = fs::read_dir(dir) else { return vec![] };
    let mut removed = vec![];
    for e in rd.flatten() {
        let p = e.path();
        let is_file = e.file_type().is_ok_and(|t| t.is_file());
        if is_file && is_atomic_temp(&e.file_name().to_string_lossy()) {
            match fs::remove_file(&p) {
                Ok(()) => removed.push(p),
                Err(err) => tracing::warn!("could not remove the leftover temporary file {}: {err}", p.display()),
            }
        }
    }
    removed
}

/// [`remove_atomic_temps`] as a store opens its folder (before anything writes there), each
/// removal logged: what a `kill -9` during a save left does not pile up.
pub fn clear_atomic_temps(dir: &Path) {
    for p in remove_atomic_temps(dir) {
        tracing::info!("removed {}, left by an interrupted write", p.display());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_of_write_atomic_only() {
        assert!(is_atomic_temp(".store.json.tmp-1234"));
        assert!(is_atomic_temp(".basic.safetensors.tmp-7"));
        assert!(!is_atomic_temp("store.json"));
        assert!(!is_atomic_temp(".store.json.tmp-"));
        assert!(!is_atomic_temp(".store.json.tmp-12a"));
        assert!(!is_atomic_temp("trial.tmp-12"));
    }

    #[test]
    fn move_aside_keeps_the_entry_and_says_why() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("a.safetensors");
        fs::write(&f, b"x").unwrap();
        let q = dir.path().join(QUARANTINE_DIR);
        let to = move_aside(&q, &f, "truncated").unwrap();
        assert!(!f.exists() && to.exists());
        fs::write(&f, b"y").unwrap();
        let to2 = move_aside(&q, &f, "again").unwrap();
        assert_ne!(to, to2);
        let l = list(&q);
        assert_eq!(l.len(), 2);
        assert!(l.iter().any(|e| e.reason == "truncated" && e.path == to), "{l:?}");
    }
}
