//! The recent looks, for `GET /looks` and their snapshots: newest last in memory, bounded
//! to `service.keep_looks`, and written to `service.looks_dir` (one JSON record and one JPEG
//! per look) so that they are still there after a restart. A look's id is its job id; the
//! job counter starts after the newest stored look, so ids stay unique across restarts.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use axum::body::Bytes;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::service::motion::{Joints, LookResult};

/// One look as the gallery shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LookRecord {
    pub id: u64,
    pub instruction: String,
    /// When the look ended, Unix time, seconds.
    pub time: f64,
    pub found: bool,
    pub confidence: f64,
    pub joints: Joints,
    /// Predicted score and its σ of the view the camera was left at.
    pub score: f64,
    pub sigma: f64,
    /// The parametric bias the plan used.
    pub pb: Vec<f32>,
    pub model: Option<String>,
    /// Views tried.
    pub attempts: usize,
    pub snapshot_url: String,
}

impl LookRecord {
    /// The record of a finished look, at `time` (Unix seconds).
    pub fn of(r: &LookResult, time: f64) -> LookRecord {
        LookRecord {
            id: r.id,
            instruction: r.instruction.clone(),
            time,
            found: r.found,
            confidence: r.confidence,
            joints: r.joints,
            score: r.predicted.score,
            sigma: r.predicted.sigma,
            pb: r.pb.clone(),
            model: r.model.clone(),
            attempts: r.attempts.len(),
            snapshot_url: r.snapshot_url.clone(),
        }
    }
}

/// The look history: records and their JPEGs.
#[derive(Debug)]
pub struct LookHistory {
    inner: Mutex<VecDeque<(LookRecord, Bytes)>>,
    keep: usize,
    dir: Option<PathBuf>,
}

fn record_path(dir: &Path, id: u64) -> PathBuf {
    dir.join(format!("{id}.json"))
}

fn jpeg_path(dir: &Path, id: u64) -> PathBuf {
    dir.join(format!("{id}.jpg"))
}

/// Writes `bytes` to `path` with the store's atomic write (a temporary file
/// `.<name>.tmp-<pid>`, fsync, rename), so a reader never sees half a file.
fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    crate::store::write_atomic(path, bytes).map_err(std::io::Error::other)
}

impl LookHistory {
    /// A history kept in memory only.
    pub fn in_memory(keep: usize) -> LookHistory {
        LookHistory { inner: Mutex::new(VecDeque::new()), keep: keep.max(1), dir: None }
    }

    /// Opens the history stored in `dir` (created if missing): the newest `keep` looks whose
    /// record and JPEG are both intact. Older looks, leftovers and unreadable files are
    /// removed, with a warning for the unreadable ones. A folder that cannot be used leaves
    /// the history in memory, with a warning.
    pub fn open(dir: &Path, keep: usize) -> LookHistory {
        let keep = keep.max(1);
        crate::store::quarantine::clear_atomic_temps(dir);
        if let Err(e) = std::fs::create_dir_all(dir) {
            tracing::warn!("looks are kept in memory only: cannot create {}: {e}", dir.display());
            return LookHistory::in_memory(keep);
        }
        let mut found: Vec<(LookRecord, Bytes)> = Vec::new();
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(e) => {
                tracing::warn!("looks are kept in memory only: cannot read {}: {e}", dir.display());
                return LookHistory::in_memory(keep);
            }
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().and_then(|e| e.to_str()) != Some("json") {
                continue;
            }
            let record = std::fs::read(&path)
                .ok()
                .and_then(|b| serde_json::from_slice::<LookRecord>(&b).ok())
                .filter(|r| path.file_stem().and_then(|s| s.to_str()) == Some(r.id.to_string().as_str()));
            let jpeg = record.as_ref().and_then(|r| std::fs::read(jpeg_path(dir, r.id)).ok());
            match (record, jpeg) {
                (Some(r), Some(j)) if j.starts_with(&[0xFF, 0xD8]) => found.push((r, Bytes::from(j))),
                _ => tracing::warn!("dropping the unreadable look record {}", path.display()),
            }
        }
        found.sort_by_key(|(r, _)| r.id);
        let history = LookHistory { inner: Mutex::new(found.into()), keep, dir: Some(dir.to_path_buf()) };
        history.prune();
        // Whatever is not a kept look goes: older looks, unreadable records, images without
        // a record, leftover temporary files (`<id>.tmp` of older versions).
        let kept: std::collections::BTreeSet<String> =
            history.inner.lock().expect("looks").iter().map(|(r, _)| r.id.to_string()).collect();
        for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let path = entry.path();
            let ext = path.extension().and_then(|e| e.to_str());
            let id = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if (matches!(ext, Some("json" | "jpg")) && !kept.contains(id)) || ext == Some("tmp") {
                let _ = std::fs::remove_file(&path);
            }
        }
        history
    }

    /// The newest stored look's id (0 when there is none).
    pub fn last_id(&self) -> u64 {
        self.inner.lock().expect("looks").back().map(|(r, _)| r.id).unwrap_or(0)
    }

    /// Adds a finished look. The files are written in the background (a look forgotten
    /// before its own write ran leaves files that the next [`LookHistory::open`] removes).
    pub fn record(&self, record: LookRecord, jpeg: Bytes) {
        let (id, json) = (record.id, serde_json::to_vec(&record));
        self.inner.lock().expect("looks").push_back((record, jpeg.clone()));
        let removed = self.prune();
        let Some(dir) = self.dir.clone() else { return };
        let write = move || {
            let result = json.map_err(std::io::Error::other).and_then(|json| {
                // The JPEG first: a record on disk always has its image.
                write_atomic(&jpeg_path(&dir, id), &jpeg)?;
                write_atomic(&record_path(&dir, id), &json)
            });
            if let Err(e) = result {
                tracing::warn!("look {id} is not kept across a restart: writing it to {}: {e}", dir.display());
            }
            for old in removed {
                let _ = std::fs::remove_file(record_path(&dir, old));
                let _ = std::fs::remove_file(jpeg_path(&dir, old));
            }
        };
        match tokio::runtime::Handle::try_current() {
            Ok(h) => drop(h.spawn_blocking(write)),
            Err(_) => write(),
        }
    }

    /// Forgets the oldest looks beyond `keep`; returns their ids.
    fn prune(&self) -> Vec<u64> {
        let mut g = self.inner.lock().expect("looks");
        let mut removed = Vec::new();
        while g.len() > self.keep {
            if let Some((r, _)) = g.pop_front() {
                removed.push(r.id);
            }
        }
        removed
    }

    /// Up to `limit` looks older than `before` (all when `None`), newest first, and the
    /// number of looks kept.
    pub fn page(&self, before: Option<u64>, limit: usize) -> (Vec<LookRecord>, usize) {
        let g = self.inner.lock().expect("looks");
        let page = g
            .iter()
            .rev()
            .filter(|(r, _)| before.is_none_or(|b| r.id < b))
            .take(limit)
            .map(|(r, _)| r.clone())
            .collect();
        (page, g.len())
    }

    /// The JPEG of a kept look.
    pub fn jpeg(&self, id: u64) -> Option<Bytes> {
        self.inner.lock().expect("looks").iter().find(|(r, _)| r.id == id).map(|(_, j)| j.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(id: u64) -> LookRecord {
        LookRecord {
            id,
            instruction: format!("look {id}"),
            time: 1.0e9 + id as f64,
            found: true,
            confidence: 0.9,
            joints: Joints { commanded: [1.0, 2.0, 3.0, 4.0], measured: [1.0, 2.0, 3.0, 4.0, 0.0, 0.0] },
            score: 0.3,
            sigma: 0.05,
            pb: vec![0.1, 0.2],
            model: Some("m".into()),
            attempts: 1,
            snapshot_url: format!("/api/v1/looks/{id}/snapshot.jpg"),
        }
    }

    const JPEG: &[u8] = &[0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3];

    #[test]
    fn pages_go_newest_first_and_keep_is_a_bound() {
        let h = LookHistory::in_memory(3);
        for id in 1..=5 {
            h.record(record(id), Bytes::from_static(JPEG));
        }
        let (page, total) = h.page(None, 2);
        assert_eq!(total, 3);
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), vec![5, 4]);
        let (page, _) = h.page(Some(4), 10);
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), vec![3]);
        assert!(h.jpeg(2).is_none(), "look 2 is beyond keep");
        assert_eq!(h.last_id(), 5);
    }

    #[test]
    fn looks_come_back_from_their_folder_and_damaged_ones_go() {
        let dir = tempfile::tempdir().unwrap();
        {
            let h = LookHistory::open(dir.path(), 3);
            for id in 1..=4 {
                h.record(record(id), Bytes::from_static(JPEG));
            }
        }
        // A record without its image, a torn record, a leftover temporary file.
        std::fs::write(dir.path().join("9.json"), serde_json::to_vec(&record(9)).unwrap()).unwrap();
        std::fs::write(dir.path().join("8.json"), b"{\"id\": 8, \"instr").unwrap();
        std::fs::write(dir.path().join("8.jpg"), JPEG).unwrap();
        std::fs::write(dir.path().join("7.tmp"), b"x").unwrap();
        let h = LookHistory::open(dir.path(), 3);
        let (page, total) = h.page(None, 10);
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), vec![4, 3, 2]);
        assert_eq!(total, 3);
        assert_eq!(page[0], record(4));
        assert_eq!(h.jpeg(4).as_deref(), Some(JPEG));
        assert_eq!(h.last_id(), 4);
        let mut left: Vec<String> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(left, ["2.jpg", "2.json", "3.jpg", "3.json", "4.jpg", "4.json"]);
    }
}
