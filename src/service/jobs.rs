//! Jobs: long or deferred work (training, trials, explorations, looks that were not waited
//! for) that a client follows through `GET /jobs/{id}`. Bounded: the oldest finished jobs
//! are forgotten first.

use std::collections::{BTreeMap, BTreeSet};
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
}

impl Jobs {
    /// A table that keeps at most `keep` finished jobs.
    pub fn new(keep: usize) -> Jobs {
        Jobs::starting_after(keep, 0)
    }

    /// A table whose first id is `after + 1` (so that look ids, which are job ids, stay
    /// unique across restarts: see `service::looks`).
    pub fn starting_after(keep: usize, after: u64) -> Jobs {
        Jobs { inner: Mutex::new((after, BTreeMap::new())), keep: keep.max(1), cancels: Mutex::new(BTreeSet::new()) }
    }

    /// Registers a new queued job and returns its id.
    pub fn create(&self, kind: JobKind, detail: impl Into<String>) -> u64 {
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
                detail: detail.into(),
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
