//! Live data: the samples the daemon takes in normal use (looks, poses, watches, patrols,
//! explorations — whatever the collector and the looks feed the PB updater), kept on disk
//! for continual learning.
//!
//! They go to a dataset store of their own, `<model.dir>/live/` (`live.dir`), one trial
//! per contiguous period: a new "live" trial begins after `live.gap_s` without a sample,
//! or when the room is noticed as new (`room.novel`, [`LiveKeeper::new_period`]), so that
//! a trial holds one room. (Not at every change of the room sensor's nearest trained
//! state: in one room it moves between neighbouring states now and then, and a trial of a
//! few samples teaches continual learning nothing.) Each trial is labelled `live`,
//! `started=<RFC 3339 UTC>` and `near=<trained state>` (or `near=unknown`); sample times
//! are Unix seconds. The recorded trials (`<model.dir>/dataset/`) are never touched, and a
//! plain `POST /train` never trains on live data: the store is apart so that the disk
//! budget's policy — the oldest live trials are deleted first once `live.max_mb` is
//! exceeded — cannot reach a recorded trial.
//!
//! Appends are the store's (one write and one `fsync` per batch, a torn tail cut at the
//! next open), done on a thread of their own from a bounded channel: a sample that finds
//! the channel full is dropped and counted, so keeping never holds up a look. Live trials
//! are marked complete when they begin, so a trial that was being appended when the
//! daemon died is read back up to its last whole sample. `POST /api/v1/live {"keep":
//! false}` stops keeping (stored in `<model.dir>/live.json`, read at start); privacy mode
//! keeps nothing anyway (its frames never reach the PB updater).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::service::brain::CollectedSample;
use crate::service::ServiceError;
use crate::store::{Sample, Store, StoreError};

/// `[live]`: keeping the samples of normal use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveConfig {
    /// Keep samples (until switched off by `POST /api/v1/live`). Default true.
    pub keep: bool,
    /// Disk the live trials may take, MiB; the oldest go first. Default 500.
    pub max_mb: u64,
    /// Seconds without a sample after which the next one begins a new trial. Default 300.
    pub gap_s: f64,
    /// The live store's folder; `<model.dir>/live` when unset.
    pub dir: Option<PathBuf>,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig { keep: true, max_mb: 500, gap_s: 300.0, dir: None }
    }
}

impl LiveConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=1_000_000).contains(&self.max_mb) {
            return Err(format!("live.max_mb {} must be within 1–1000000", self.max_mb));
        }
        if !(self.gap_s.is_finite() && (1.0..=86_400.0 * 7.0).contains(&self.gap_s)) {
            return Err(format!("live.gap_s {} must be within 1–604800 seconds", self.gap_s));
        }
        Ok(())
    }
}

/// The live store's folder: `live.dir`, else `<model.dir>/live`.
pub fn live_dir(cfg: &crate::service::Settings) -> PathBuf {
    cfg.live.dir.clone().unwrap_or_else(|| cfg.model.dir.join("live"))
}

/// Samples waiting for the writer; one more is dropped.
const CHANNEL: usize = 1024;
/// The writer appends at most this often (one `fsync` per batch).
const BATCH_EVERY: Duration = Duration::from_millis(500);

/// One live trial.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LiveTrial {
    pub name: String,
    /// The trained state the room sensor was nearest when it began.
    pub near: Option<String>,
    /// When it began (RFC 3339, UTC).
    pub started: String,
    pub samples: usize,
    pub bytes: u64,
}

/// `GET /api/v1/live`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, ToSchema)]
pub struct LiveStatus {
    /// Whether samples are kept now.
    pub keep: bool,
    pub dir: String,
    /// Oldest first.
    pub trials: Vec<LiveTrial>,
    pub samples: usize,
    pub bytes: u64,
    /// `live.max_mb` in bytes.
    pub budget_bytes: u64,
    /// Samples dropped since the start (the writer was behind, or the disk refused).
    pub dropped: u64,
    /// Live trials deleted for the budget since the start.
    pub removed: u64,
    /// The last storage error, if any.
    pub error: Option<String>,
}

/// A sample to keep, with what labels its trial.
#[derive(Debug, Clone)]
pub struct LiveSample {
    pub sample: Sample,
    /// Unix seconds.
    pub unix_t: f64,
    pub near: Option<String>,
    /// The room period ([`LiveKeeper::new_period`]): a new one begins a new trial.
    pub period: u64,
}

/// What the writer thread is sent.
enum ToWriter {
    Sample(LiveSample),
    /// Write what came before now, then answer.
    Flush(tokio::sync::oneshot::Sender<()>),
}

/// The writing side: the live store, its current trial and the budget. Used by the
/// keeper's thread (and by tests directly).
pub struct LiveWriter {
    dir: PathBuf,
    store: Option<Store>,
    max_bytes: u64,
    gap_s: f64,
    /// The trial being appended: name, room period, Unix time of its last sample.
    current: Option<(String, u64, f64)>,
    pub removed: u64,
}

fn label(labels: &[String], key: &str) -> Option<String> {
    labels.iter().find_map(|l| l.strip_prefix(&format!("{key}=")).map(str::to_string))
}

impl LiveWriter {
    /// Opens (repairing) the live store in `dir` if there is one; it is created at the
    /// first sample, with that sample's embedding size.
    pub fn open(dir: &Path, max_bytes: u64, gap_s: f64) -> Result<LiveWriter, StoreError> {
        let store = if dir.join("store.json").exists() || dir.join("trials").is_dir() {
            let (s, report) = Store::open_and_repair(dir, None)?;
            for f in report.findings() {
                tracing::warn!("live store {}: {f}", dir.display());
            }
            Some(s)
        } else {
            None
        };
        Ok(LiveWriter { dir: dir.to_path_buf(), store, max_bytes, gap_s, current: None, removed: 0 })
    }

    fn store_for(&mut self, n_v: usize) -> Result<&mut Store, StoreError> {
        if self.store.as_ref().is_some_and(|s| s.n_v() != n_v) {
            // Another vision-language model: the old live data cannot be trained with the
            // new embeddings. Kept aside, not deleted.
            let aside = self.dir.with_file_name(format!(
                "{}.{}d-{}",
                self.dir.file_name().and_then(|n| n.to_str()).unwrap_or("live"),
                self.store.as_ref().map(Store::n_v).unwrap_or(0),
                crate::service::jobs::unix_now() as u64
            ));
            tracing::warn!(
                "live store {} holds other embeddings than the VLM's {n_v}-d ones; moved to {}",
                self.dir.display(),
                aside.display()
            );
            self.store = None;
            self.current = None;
            std::fs::rename(&self.dir, &aside).map_err(|e| StoreError::io(&self.dir, e))?;
        }
        if self.store.is_none() {
            self.store = Some(Store::open_or_create(&self.dir, n_v)?.0);
        }
        Ok(self.store.as_mut().expect("opened"))
    }

    /// Appends a batch (one `fsync` per trial it touches), starting trials as periods and
    /// nearest states change, then holds the budget.
    pub fn keep(&mut self, batch: &[LiveSample]) -> Result<(), StoreError> {
        let Some(first) = batch.first() else { return Ok(()) };
        let n_v = first.sample.v.len();
        let mut run: Vec<Sample> = vec![];
        for s in batch {
            let continues =
                self.current.as_ref().is_some_and(|(_, p, last)| *p == s.period && s.unix_t - *last <= self.gap_s);
            if !continues {
                self.flush(&mut run, n_v)?;
                self.begin(s, n_v)?;
            }
            if let Some(c) = self.current.as_mut() {
                c.2 = s.unix_t;
            }
            run.push(s.sample.clone());
        }
        self.flush(&mut run, n_v)?;
        self.hold_budget()
    }

    fn begin(&mut self, s: &LiveSample, n_v: usize) -> Result<(), StoreError> {
        let stamp: String =
            crate::service::jobs::rfc3339(s.unix_t).chars().filter(|c| c.is_ascii_digit()).take(14).collect();
        let store = self.store_for(n_v)?;
        let base = format!("live-{}T{}", &stamp[..8.min(stamp.len())], &stamp[8.min(stamp.len())..]);
        let mut name = base.clone();
        let mut k = 1;
        while store.trial(&name).is_some() {
            k += 1;
            name = format!("{base}-{k}");
        }
        let labels = vec![
            "live".to_string(),
            format!("started={}", crate::service::jobs::rfc3339(s.unix_t)),
            format!("near={}", s.near.as_deref().unwrap_or("unknown")),
        ];
        // Complete from the start: appended to until the period ends, and read back up
        // to its last whole sample after a crash.
        store.create_complete_trial(&name, &labels)?;
        tracing::info!("live data: trial {name} begins (near {})", s.near.as_deref().unwrap_or("unknown"));
        self.current = Some((name, s.period, s.unix_t));
        Ok(())
    }

    fn flush(&mut self, run: &mut Vec<Sample>, n_v: usize) -> Result<(), StoreError> {
        if run.is_empty() {
            return Ok(());
        }
        let Some((name, ..)) = self.current.clone() else { return Ok(()) };
        let r = self.store_for(n_v)?.append_batch(&name, run);
        run.clear();
        r
    }

    /// Deletes the oldest live trials while the store is over its budget; the current
    /// trial goes last (then a new one begins with the next sample).
    fn hold_budget(&mut self) -> Result<(), StoreError> {
        let Some(store) = self.store.as_mut() else { return Ok(()) };
        loop {
            let names: Vec<String> = store.trials().map(|t| t.name.clone()).collect();
            let total: u64 = names.iter().filter_map(|n| store.trial_bytes(n)).sum();
            if total <= self.max_bytes || names.is_empty() {
                return Ok(());
            }
            let cur = self.current.as_ref().map(|c| c.0.clone());
            // Names sort by their start time; the current trial is the newest.
            let victim = names.iter().find(|n| Some(*n) != cur.as_ref()).or(names.first()).cloned().expect("not empty");
            let r = store.remove_trial(&victim);
            if Some(&victim) == cur.as_ref() {
                // Gone or half gone: the next sample begins a new trial either way.
                self.current = None;
            }
            r?;
            self.removed += 1;
            tracing::info!("live data: trial {victim} deleted (live.max_mb)");
        }
    }

    /// What is kept.
    pub fn status(&self) -> (Vec<LiveTrial>, usize, u64) {
        let Some(store) = &self.store else { return (vec![], 0, 0) };
        let trials: Vec<LiveTrial> = store
            .trials()
            .map(|t| LiveTrial {
                name: t.name.clone(),
                near: label(&t.labels, "near").filter(|n| n != "unknown"),
                started: label(&t.labels, "started").unwrap_or_default(),
                samples: t.samples.len(),
                bytes: store.trial_bytes(&t.name).unwrap_or(0),
            })
            .collect();
        let samples = trials.iter().map(|t| t.samples).sum();
        let bytes = trials.iter().map(|t| t.bytes).sum();
        (trials, samples, bytes)
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct KeepFile {
    keep: bool,
}

/// The keeper: the switch, the channel to the writer thread, and its status.
pub struct LiveKeeper {
    keep: AtomicBool,
    /// Held while the switch is stored and set, so that disk and memory agree.
    switching: Mutex<()>,
    switch_file: PathBuf,
    tx: Mutex<Option<SyncSender<ToWriter>>>,
    status: Arc<Mutex<LiveStatus>>,
    dropped: Arc<AtomicU64>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// The ends of the joints the controller does not drive (θ5, θ6 of the samples).
    hold: [f64; 2],
    /// The room period: bumped when the room is noticed as new.
    period: AtomicU64,
    /// Sample times: Unix seconds at the start plus the service's clock since (tokio's, so
    /// that a run on the paused clock, `gaze eval`, has its gaps in simulated time).
    t0: (f64, tokio::time::Instant),
}

impl std::fmt::Debug for LiveKeeper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveKeeper").field("keep", &self.keep).finish_non_exhaustive()
    }
}

impl LiveKeeper {
    /// Starts the writer thread on `cfg.live` (the switch as stored in
    /// `<model.dir>/live.json`, else `live.keep`).
    pub fn start(cfg: &crate::service::Settings) -> LiveKeeper {
        let lc = &cfg.live;
        let dir = live_dir(cfg);
        let switch_file = cfg.model.dir.join("live.json");
        let keep = std::fs::read(&switch_file)
            .ok()
            .and_then(|b| serde_json::from_slice::<KeepFile>(&b).ok())
            .map(|k| k.keep)
            .unwrap_or(lc.keep);
        let max_bytes = lc.max_mb.saturating_mul(1 << 20);
        let status = Arc::new(Mutex::new(LiveStatus {
            keep,
            dir: dir.display().to_string(),
            budget_bytes: max_bytes,
            ..Default::default()
        }));
        let dropped = Arc::new(AtomicU64::new(0));
        let (tx, rx) = std::sync::mpsc::sync_channel(CHANNEL);
        let (st, dr, gap) = (status.clone(), dropped.clone(), lc.gap_s);
        let thread = std::thread::Builder::new()
            .name("live".into())
            .spawn(move || write_loop(&dir, max_bytes, gap, rx, &st, &dr))
            .expect("spawns the live thread");
        LiveKeeper {
            keep: AtomicBool::new(keep),
            switching: Mutex::new(()),
            switch_file,
            tx: Mutex::new(Some(tx)),
            status,
            dropped,
            thread: Mutex::new(Some(thread)),
            hold: cfg.arm.limits.hold,
            period: AtomicU64::new(0),
            t0: (crate::service::jobs::unix_now(), tokio::time::Instant::now()),
        }
    }

    pub fn keeping(&self) -> bool {
        self.keep.load(Ordering::SeqCst)
    }

    /// The room was noticed as new: the next sample begins a new live trial, so that one
    /// trial holds one room (what continual learning gives one p_k).
    pub fn new_period(&self) {
        self.period.fetch_add(1, Ordering::SeqCst);
    }

    /// Offers a sample of normal use (never blocks; dropped and counted when the writer is
    /// behind).
    pub fn offer(&self, s: &CollectedSample, near: Option<String>) {
        if !self.keeping() {
            return;
        }
        let sample = Sample {
            t: self.t0.0 + self.t0.1.elapsed().as_secs_f64(),
            u: s.u.map(|x| x as f32),
            joints: [s.theta[0], s.theta[1], s.theta[2], s.theta[3], self.hold[0], self.hold[1]].map(|x| x as f32),
            tau: s.tau.map(|x| x as f32),
            v: s.v.clone(),
            meta: None,
        };
        let ls = LiveSample { unix_t: sample.t, sample, near, period: self.period.load(Ordering::SeqCst) };
        if let Some(tx) = self.tx.lock().expect("live channel").as_ref() {
            if let Err(TrySendError::Full(_)) = tx.try_send(ToWriter::Sample(ls)) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Turns keeping on or off (stored first). Returns whether it changed.
    pub fn set_keep(&self, keep: bool) -> Result<bool, ServiceError> {
        let _one_at_a_time = self.switching.lock().expect("live switch");
        if let Some(d) = self.switch_file.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        crate::store::write_atomic(&self.switch_file, &serde_json::to_vec(&KeepFile { keep }).expect("serializes"))
            .map_err(|e| ServiceError::Internal(format!("storing the live switch: {e}")))?;
        let was = self.keep.swap(keep, Ordering::SeqCst);
        self.status.lock().expect("live status").keep = keep;
        Ok(was != keep)
    }

    pub fn status(&self) -> LiveStatus {
        let mut s = self.status.lock().expect("live status").clone();
        s.keep = self.keeping();
        s.dropped = self.dropped.load(Ordering::Relaxed);
        s
    }

    /// Waits until the samples offered so far are in the store (a run reads it next). With
    /// virtual timing the clock stands still meanwhile, so what a run trains on does not
    /// depend on how far the writer got; when serving, at most `max`.
    pub async fn flush(&self, timing: crate::service::timing::Timing, max: Duration) {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let sent = self.tx.lock().expect("live channel").as_ref().is_some_and(|t| t.send(ToWriter::Flush(tx)).is_ok());
        if !sent {
            return;
        }
        let _ = timing.reply_within(rx, max).await;
    }

    /// Writes what is queued and stops the thread (at shutdown).
    pub fn shutdown(&self) {
        self.tx.lock().expect("live channel").take();
        if let Some(t) = self.thread.lock().expect("live thread").take() {
            let _ = t.join();
        }
    }
}

fn write_loop(
    dir: &Path,
    max_bytes: u64,
    gap_s: f64,
    rx: Receiver<ToWriter>,
    status: &Mutex<LiveStatus>,
    dropped: &AtomicU64,
) {
    let mut w = match LiveWriter::open(dir, max_bytes, gap_s) {
        Ok(w) => w,
        Err(e) => {
            tracing::error!("live data is off: the live store {} cannot be opened: {e}", dir.display());
            status.lock().expect("live status").error = Some(e.to_string());
            // Drain, so that senders never block.
            for m in rx {
                match m {
                    ToWriter::Sample(_) => drop(dropped.fetch_add(1, Ordering::Relaxed)),
                    ToWriter::Flush(tx) => drop(tx.send(())),
                }
            }
            return;
        }
    };
    let publish = |w: &LiveWriter, error: Option<String>| {
        let (trials, samples, bytes) = w.status();
        let mut s = status.lock().expect("live status");
        s.trials = trials;
        s.samples = samples;
        s.bytes = bytes;
        s.removed = w.removed;
        if error.is_some() {
            s.error = error;
        }
    };
    publish(&w, None);
    let mut open = true;
    while open {
        let (mut batch, mut flushes) = (vec![], vec![]);
        let mut next = match rx.recv() {
            Ok(m) => m,
            Err(_) => break,
        };
        let until = std::time::Instant::now() + BATCH_EVERY;
        loop {
            match next {
                ToWriter::Sample(s) => batch.push(s),
                ToWriter::Flush(tx) => flushes.push(tx),
            }
            // Once a flush is asked for, only what is queued already joins the batch.
            let m = if flushes.is_empty() {
                rx.recv_timeout(until.saturating_duration_since(std::time::Instant::now()))
            } else {
                rx.try_recv().map_err(|e| match e {
                    TryRecvError::Empty => RecvTimeoutError::Timeout,
                    TryRecvError::Disconnected => RecvTimeoutError::Disconnected,
                })
            };
            match m {
                Ok(m) => next = m,
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => {
                    open = false;
                    break;
                }
            }
        }
        let n = batch.len() as u64;
        match w.keep(&batch) {
            Ok(()) => publish(&w, None),
            Err(e) => {
                tracing::warn!("live data: {n} sample(s) not kept: {e}");
                dropped.fetch_add(n, Ordering::Relaxed);
                publish(&w, Some(e.to_string()));
            }
        }
        for tx in flushes {
            let _ = tx.send(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t: f64, near: Option<&str>) -> LiveSample {
        let period = u64::from(near == Some("E1-B0"));
        LiveSample {
            sample: Sample {
                t,
                u: [t as f32, 0.0, 0.0, 0.0],
                joints: [0.0; 6],
                tau: [0.0; 4],
                v: vec![0.5; 8],
                meta: None,
            },
            unix_t: t,
            near: near.map(str::to_string),
            period,
        }
    }

    #[test]
    fn periods_and_new_rooms_make_trials_and_the_budget_deletes_the_oldest() {
        let dir = tempfile::tempdir().unwrap();
        let live = dir.path().join("live");
        let mut w = LiveWriter::open(&live, 1 << 20, 60.0).unwrap();
        let t0 = 1_800_000_000.0;
        // Two samples, a gap of 61 s, two more, then the room is noticed as new (a new period).
        w.keep(&[s(t0, Some("E0-B0")), s(t0 + 1.0, Some("E0-B0"))]).unwrap();
        w.keep(&[s(t0 + 62.0, Some("E0-B0")), s(t0 + 63.0, Some("E0-B0")), s(t0 + 64.0, Some("E1-B0"))]).unwrap();
        let (trials, samples, bytes) = w.status();
        let counts: Vec<usize> = trials.iter().map(|t| t.samples).collect();
        assert_eq!(counts, vec![2, 2, 1], "{trials:?}");
        assert_eq!(samples, 5);
        assert_eq!(trials[2].near.as_deref(), Some("E1-B0"));
        assert!(trials[0].started.starts_with("2027-01-15T08:00:00"), "{}", trials[0].started);
        assert!(trials[0].name < trials[1].name && trials[1].name < trials[2].name, "names sort by time");
        // Reopened after a stop: everything is there, and a new sample begins a trial.
        let per = bytes / 5;
        drop(w);
        let mut w = LiveWriter::open(&live, 3 * per + per / 2, 60.0).unwrap();
        assert_eq!(w.status().1, 5);
        w.keep(&[s(t0 + 65.0, Some("E1-B0"))]).unwrap();
        // Over the budget of 3.5 samples: the oldest trials go, the current one stays.
        let (trials, samples, _) = w.status();
        assert_eq!(samples, 2, "{trials:?}");
        assert_eq!(w.removed, 2);
        assert!(trials.iter().all(|t| t.near.as_deref() == Some("E1-B0")));
        assert!(
            std::fs::read_dir(live.join("removing")).map_or(true, |mut d| d.next().is_none()),
            "nothing half-deleted"
        );
        // Another embedding size: the old store is kept aside, a new one begins.
        let mut other = s(t0 + 66.0, None);
        other.sample.v = vec![0.1; 4];
        w.keep(&[other]).unwrap();
        assert_eq!(w.status().1, 1);
        let aside =
            std::fs::read_dir(dir.path()).unwrap().filter(|e| e.as_ref().unwrap().file_name() != "live").count();
        assert_eq!(aside, 1, "the 8-d live store moved aside");
    }
}
