//! Jobs: long or deferred work (training, trials, explorations, looks that were not waited
//! for) that a client follows through `GET /jobs/{id}`. Bounded: the oldest finished jobs
//! are forgotten first.
//!
//! Ids are never used twice, across restarts too: the newest id handed out is kept in
//! `<model.dir>/jobs.json` (atomically, before [`Jobs::create`] returns it), and a table
//! opened from that file starts after it, or after the newest stored look if that is
//! newer (a look's id is its job id). Only the counter is kept, not the jobs: a job that
//! was running when the daemon stopped is gone, but its id is not given again.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use utoipa::ToSchema;

/// What kind of work a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    Look,
    Pose,
    Explore,
    Trial,
    Train,
}

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn finished(self) -> bool {
        matches!(self, JobStatus::Done | JobStatus::Failed | JobStatus::Cancelled)
    }
}

/// A job's error, in the API's error shape.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct JobError {
    pub code: String,
    pub message: String,
}

/// One job as `GET /jobs/{id}` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Job {
    pub id: u64,
    pub kind: JobKind,
    pub status: JobStatus,
    /// 0–1.
    pub progress: f64,
    /// What the job is doing now, in words.
    pub detail: String,
    /// The result, once done (the same body the synchronous request would have returned).
    #[schema(value_type = Object)]
    pub result: Option<serde_json::Value>,
    pub error: Option<JobError>,
    /// Unix time, seconds.
    pub created: f64,
    pub updated: f64,
}

/// The wall clock as Unix time, seconds.
pub fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The job table.
#[derive(Debug)]
pub struct Jobs {
    inner: Mutex<(u64, BTreeMap<u64, Job>)>,
    keep: usize,
    /// Jobs asked to stop (`POST /jobs/{id}/cancel`) that have not ended yet.
    cancels: Mutex<BTreeSet<u64>>,
    /// Where the newest id is kept, and the newest id written there.
    counter: Option<Mutex<(PathBuf, u64)>>,
}

/// `jobs.json`: the newest job id handed out.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct CounterFile {
    last_id: u64,
}

impl Jobs {
    /// A table that keeps at most `keep` finished jobs.
    pub fn new(keep: usize) -> Jobs {
        Jobs::starting_after(keep, 0)
    }

    /// A table whose first id is `after + 1`, kept in memory only.
    pub fn starting_after(keep: usize, after: u64) -> Jobs {
        Jobs {
            inner: Mutex::new((after, BTreeMap::new())),
            keep: keep.max(1),
            cancels: Mutex::new(BTreeSet::new()),
            counter: None,
        }
    }

    /// A table whose ids continue after the newest one ever handed out: the one kept in
    /// `file` (`<model.dir>/jobs.json`), or `after` (the newest stored look) when that is
    /// newer or the file is missing. A damaged file is moved aside (and logged), and the
    /// ids go on after `after`.
    pub fn open(keep: usize, file: &Path, after: u64) -> Jobs {
        let kept = crate::store::read_json_or_set_aside::<CounterFile>(file).ok().flatten().map_or(0, |c| c.last_id);
        let last = kept.max(after);
        let mut jobs = Jobs::starting_after(keep, last);
        jobs.counter = Some(Mutex::new((file.to_path_buf(), kept)));
        jobs
    }

    /// Keeps `id` as the newest id handed out (ids are handed out only once it is kept,
    /// so a crash never gives one twice; a failed write is logged and the id still used).
    fn keep_counter(&self, id: u64) {
        let Some(counter) = &self.counter else { return };
        let mut c = counter.lock().expect("job counter");
        if id <= c.1 {
            return;
        }
        if let Some(dir) = c.0.parent().filter(|d| !d.as_os_str().is_empty()) {
            let _ = std::fs::create_dir_all(dir);
        }
        let bytes = serde_json::to_vec(&CounterFile { last_id: id }).expect("serializes");
        match crate::store::write_atomic(&c.0, &bytes) {
            Ok(()) => c.1 = id,
            Err(e) => tracing::warn!("job {id}: the job counter is not kept ({e}); after a restart an id may repeat"),
        }
    }

    /// Registers a new queued job and returns its id.
    pub fn create(&self, kind: JobKind, detail: impl Into<String>) -> u64 {
        let id = self.create_in_memory(kind, detail.into());
        self.keep_counter(id);
        id
    }

    fn create_in_memory(&self, kind: JobKind, detail: String) -> u64 {
        let mut g = self.inner.lock().expect("jobs");
        g.0 += 1;
        let id = g.0;
        let now = unix_now();
        g.1.insert(
            id,
            Job {
                id,
                kind,
                status: JobStatus::Queued,
                progress: 0.0,
                detail,
                result: None,
                error: None,
                created: now,
                updated: now,
            },
        );
        let finished: Vec<u64> = g.1.values().filter(|j| j.status.finished()).map(|j| j.id).collect();
        if finished.len() > self.keep {
            for id in &finished[..finished.len() - self.keep] {
                g.1.remove(id);
            }
        }
        id
    }

    /// Changes a job in place (nothing happens for a forgotten id).
    pub fn update(&self, id: u64, f: impl FnOnce(&mut Job)) {
        let finished = match self.inner.lock().expect("jobs").1.get_mut(&id) {
            Some(j) => {
                f(j);
                j.updated = unix_now();
                j.status.finished()
            }
            None => true,
        };
        if finished {
            self.cancels.lock().expect("jobs").remove(&id);
        }
    }

    /// Marks a job running with a detail.
    pub fn running(&self, id: u64, detail: impl Into<String>) {
        let d = detail.into();
        self.update(id, |j| {
            j.status = JobStatus::Running;
            j.detail = d;
        });
    }

    /// Marks a job done with its result.
    pub fn done(&self, id: u64, result: serde_json::Value) {
        self.update(id, |j| {
            j.status = JobStatus::Done;
            j.progress = 1.0;
            j.detail = "done".into();
            j.result = Some(result);
        });
    }

    /// Marks a job failed.
    pub fn failed(&self, id: u64, code: &str, message: impl Into<String>) {
        let message = message.into();
        self.update(id, |j| {
            j.status = if code == "cancelled" { JobStatus::Cancelled } else { JobStatus::Failed };
            j.detail = message.clone();
            j.error = Some(JobError { code: code.into(), message });
        });
    }

    /// Asks job `id` to stop; the work that runs it checks [`Jobs::cancel_requested`].
    pub fn request_cancel(&self, id: u64) {
        self.cancels.lock().expect("jobs").insert(id);
        self.update(id, |j| j.detail = "cancelling".into());
    }

    /// Whether job `id` was asked to stop.
    pub fn cancel_requested(&self, id: u64) -> bool {
        self.cancels.lock().expect("jobs").contains(&id)
    }

    pub fn get(&self, id: u64) -> Option<Job> {
        self.inner.lock().expect("jobs").1.get(&id).cloned()
    }

    /// The most recent jobs, newest first.
    pub fn recent(&self, n: usize) -> Vec<Job> {
        self.inner.lock().expect("jobs").1.values().rev().take(n).cloned().collect()
    }
}

/// RFC 3339 UTC time of a Unix time in seconds, with milliseconds
/// (`2026-12-15T15:38:33.123Z`).
pub fn rfc3339(unix_s: f64) -> String {
    let ms_total = (unix_s * 1000.0).round().max(0.0) as i64;
    let (secs, ms) = (ms_total.div_euclid(1000), ms_total.rem_euclid(1000));
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z", sod / 3600, sod % 3600 / 60, sod % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_continue_after_a_restart_past_jobs_that_left_no_look() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("jobs.json");
        {
            let jobs = Jobs::open(8, &file, 0);
            for _ in 0..13 {
                jobs.create(JobKind::Look, "a look");
            }
            // A retraining, killed while it ran: no look, no record of it beyond its id.
            assert_eq!(jobs.create(JobKind::Train, "retraining"), 14);
        }
        // The newest stored look was 13.
        let jobs = Jobs::open(8, &file, 13);
        assert_eq!(jobs.create(JobKind::Train, "retraining again"), 15, "not 14 again");
        drop(jobs);
        // Looks newer than the file (an older daemon that kept no counter) win.
        let jobs = Jobs::open(8, &file, 40);
        assert_eq!(jobs.create(JobKind::Look, "a look"), 41);
    }

    #[test]
    fn a_missing_or_damaged_counter_starts_after_the_looks() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("sub/jobs.json");
        assert_eq!(Jobs::open(8, &file, 5).create(JobKind::Pose, "a pose"), 6, "no file yet");
        assert_eq!(Jobs::open(8, &file, 0).create(JobKind::Pose, "a pose"), 7, "the file was made");
        std::fs::write(&file, b"{\"last_id\": 9").unwrap();
        assert_eq!(Jobs::open(8, &file, 3).create(JobKind::Pose, "a pose"), 4, "damaged: after the looks");
        let aside = std::fs::read_dir(file.parent().unwrap())
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("jobs.json.damaged-"))
            .count();
        assert_eq!(aside, 1, "the damaged file is kept aside");
    }

    #[test]
    fn a_table_in_memory_keeps_no_file() {
        let jobs = Jobs::starting_after(4, 7);
        assert_eq!(jobs.create(JobKind::Look, "a look"), 8);
    }
}
