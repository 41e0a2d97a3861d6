//! The dataset store: trials of (timestamp, commanded u, measured joints, τ, v, metadata)
//! samples on disk, crash-safe, and import/export as safetensors or NumPy `.npz`.
//!
//! Layout of a store directory:
//! ```text
//! <dir>/store.json                   {"format":"gaze-store","version":1,"n_v":512}
//! <dir>/trials/<name>/trial.json     {"name":…,"labels":[…]}   (written atomically)
//! <dir>/trials/<name>/samples.rec    append-only records, see `record`
//! <dir>/removing/<name>/              a trial being deleted (`Store::remove_trial`)
//! ```
//! Every append is written with one `write` and `fsync`ed before it returns, so a process
//! killed at any moment loses at most the sample in flight. A reopened store reports a torn
//! tail ([`OpenReport::torn`]), loads every intact sample before it, and cuts the tail off
//! before the next append to that trial. One process writes a store at a time.
//!
//! A trial is complete once [`Store::finish_trial`] marked it so in its `trial.json`; one
//! whose recording was interrupted (the recorder killed) is never used silently:
//! [`Store::open`] skips it and says so, and the writer's [`Store::open_and_repair`] moves
//! it aside. That open also moves damaged trials (unreadable `trial.json` or `samples.rec`
//! header) to `<dir>/quarantine/` ([`quarantine`]), rebuilds a damaged `store.json` from the
//! trials, and removes temporary files of interrupted atomic writes.
//!
//! Labels (`env=E1`, `body=B0`, …) are free-form notes for people and evaluation; training
//! never reads them.

mod atomic;
mod export;
pub mod memory;
pub mod quarantine;
mod record;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use atomic::{read_json_or_set_aside, write_atomic};

/// Number of commanded joints in a sample (joints 1–4): the joints the controller drives.
pub const N_U: usize = crate::arm::N_CONTROLLED;
/// Number of measured joint angles in a sample.
pub const N_JOINTS: usize = 6;
/// Number of gravity torques in a sample: one per controlled joint (joints 1–4).
pub const N_TAU: usize = crate::arm::N_CONTROLLED;
/// Version of the store's on-disk layout.
pub const STORE_VERSION: u32 = 1;
/// Where `Store::remove_trial` moves a trial before deleting it.
const REMOVING_DIR: &str = "removing";

/// Errors of the dataset store.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0} is not a gaze dataset store (no store.json); create one first, e.g. with Store::create")]
    NotAStore(PathBuf),
    #[error("{0} already holds a store; open it instead")]
    AlreadyExists(PathBuf),
    #[error("trial name {0:?} is invalid: use 1–100 characters from A–Z a–z 0–9 _ - . and do not start with '.'")]
    BadTrialName(String),
    #[error("no trial named {0:?} in this store")]
    NoSuchTrial(String),
    #[error("a trial named {0:?} already exists")]
    TrialExists(String),
    #[error("sample embedding has {got} values, but this store holds embeddings of dimension {expected}")]
    WrongEmbeddingDim { expected: usize, got: usize },
    #[error("sample has a non-finite value in {0}")]
    NotFinite(&'static str),
    #[error("store data is corrupt: {0}")]
    Corrupt(String),
    #[error("import/export failed: {0}")]
    Format(String),
}

impl StoreError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        StoreError::Io { path: path.to_path_buf(), source }
    }

    /// Whether the disk (or a limit on file sizes) refused to take more data.
    pub fn is_out_of_space(&self) -> bool {
        matches!(self, StoreError::Io { source, .. }
            if matches!(source.kind(), std::io::ErrorKind::StorageFull | std::io::ErrorKind::FileTooLarge))
    }
}

/// One observation while the arm moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Timestamp, seconds (the collector's clock, e.g. Unix time or sim time).
    pub t: f64,
    /// Commanded target angles of joints 1–4, degrees.
    pub u: [f32; N_U],
    /// Measured angles of joints 1–6, degrees.
    pub joints: [f32; N_JOINTS],
    /// Gravity-compensation torques of joints 1–4, N·m (from the measured angles).
    pub tau: [f32; N_TAU],
    /// Image embedding of the camera frame (N_v values, L2-normalized by the model).
    pub v: Vec<f32>,
    /// Instruction-independent data needed to re-evaluate the sample later (for the
    /// simulator: the camera pose, the scene state); free-form JSON.
    pub meta: Option<serde_json::Value>,
}

impl Sample {
    fn check(&self, n_v: usize) -> Result<(), StoreError> {
        if self.v.len() != n_v {
            return Err(StoreError::WrongEmbeddingDim { expected: n_v, got: self.v.len() });
        }
        let fin = |x: &[f32]| x.iter().all(|v| v.is_finite());
        if !self.t.is_finite() {
            return Err(StoreError::NotFinite("t"));
        }
        for (name, x) in [("u", &self.u[..]), ("joints", &self.joints[..]), ("tau", &self.tau[..]), ("v", &self.v[..])]
        {
            if !fin(x) {
                return Err(StoreError::NotFinite(name));
            }
        }
        Ok(())
    }
}

/// One trial: one time/environment/body condition, and its samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trial {
    pub name: String,
    /// Free-form labels such as `env=E1`, `body=B0`; never used by training.
    pub labels: Vec<String>,
    pub samples: Vec<Sample>,
}

/// A set of trials in memory: what training reads and what import/export moves.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dataset {
    /// Embedding dimension N_v of every sample.
    pub n_v: usize,
    pub trials: Vec<Trial>,
}

impl Dataset {
    /// An empty dataset for embeddings of dimension `n_v`.
    pub fn new(n_v: usize) -> Self {
        Dataset { n_v, trials: Vec::new() }
    }
    /// Total number of samples over all trials.
    pub fn len(&self) -> usize {
        self.trials.iter().map(|t| t.samples.len()).sum()
    }
    /// Whether the dataset holds no sample.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Checks names, dimensions and finiteness of every sample.
    pub fn validate(&self) -> Result<(), StoreError> {
        let mut seen = std::collections::HashSet::new();
        for t in &self.trials {
            check_name(&t.name)?;
            if !seen.insert(&t.name) {
                return Err(StoreError::TrialExists(t.name.clone()));
            }
            for s in &t.samples {
                s.check(self.n_v)?;
            }
        }
        Ok(())
    }
}

/// A torn or corrupt tail found when opening a trial.
#[derive(Debug, Clone, PartialEq)]
pub struct TornTail {
    pub trial: String,
    /// Where the intact part ends (bytes).
    pub offset: u64,
    /// How many bytes were skipped.
    pub bytes: u64,
    pub reason: String,
}

/// What [`Store::open`] found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OpenReport {
    pub trials: usize,
    pub samples: usize,
    /// Torn tails skipped (a crash mid-append leaves one); cut off at the next append.
    pub torn: Vec<TornTail>,
    /// Trial folders that were skipped, with the reason (damaged, or a recording that did
    /// not finish); [`Store::open_and_repair`] moves them to quarantine instead.
    pub skipped: Vec<(PathBuf, String)>,
    /// What [`Store::open_and_repair`] moved to `quarantine/`.
    pub quarantined: Vec<quarantine::Quarantined>,
    /// Temporary files of interrupted atomic writes that were removed.
    pub removed_temp: Vec<PathBuf>,
    /// `store.json` was damaged or missing and was rebuilt from the trials (why).
    pub rebuilt_info: Option<String>,
}

impl OpenReport {
    /// Whether anything was damaged, torn or cleaned up: worth a warning.
    pub fn has_damage(&self) -> bool {
        !(self.torn.is_empty()
            && self.skipped.is_empty()
            && self.quarantined.is_empty()
            && self.removed_temp.is_empty()
            && self.rebuilt_info.is_none())
    }

    /// One line per finding, for logs and `gaze doctor`.
    pub fn findings(&self) -> Vec<String> {
        let mut out = vec![];
        if let Some(why) = &self.rebuilt_info {
            out.push(format!("store.json rebuilt from the trials: {why}"));
        }
        for t in &self.torn {
            out.push(format!(
                "trial {}: {} damaged byte(s) at byte {} skipped ({}); its {} intact sample(s) are used",
                t.trial, t.bytes, t.offset, t.reason, "earlier"
            ));
        }
        for (p, why) in &self.skipped {
            out.push(format!("skipped {}: {why}", p.display()));
        }
        for q in &self.quarantined {
            out.push(format!("moved to {}: {}", q.path.display(), q.reason));
        }
        for p in &self.removed_temp {
            out.push(format!("removed {} (left by an interrupted write)", p.display()));
        }
        out
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoreInfo {
    format: String,
    version: u32,
    n_v: usize,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrialInfo {
    name: String,
    labels: Vec<String>,
    /// `false` while recording, `true` once finished; absent in stores written before this
    /// flag existed (taken as finished).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    complete: Option<bool>,
}

struct TrialState {
    trial: Trial,
    good_len: u64,
    appender: Option<record::Appender>,
    complete: bool,
}

/// An open dataset store (one writer at a time).
pub struct Store {
    dir: PathBuf,
    n_v: usize,
    trials: BTreeMap<String, TrialState>,
}

fn check_name(name: &str) -> Result<(), StoreError> {
    let ok = !name.is_empty()
        && name.len() <= 100
        && !name.starts_with('.')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(StoreError::BadTrialName(name.to_string()))
    }
}

/// Why a trial folder could not be loaded.
enum TrialDamage {
    /// A folder left by a crash during `create_trial`, holding no sample.
    Leftover,
    /// Unreadable or inconsistent: the reason.
    Damaged(String),
    /// The disk failed: the open fails.
    Io(StoreError),
}

fn load_trial(path: &Path, n_v: usize) -> Result<(TrialInfo, record::ReadResult), TrialDamage> {
    let tj = path.join("trial.json");
    let rec = path.join("samples.rec");
    let ti: TrialInfo = match fs::read(&tj) {
        Ok(b) => {
            serde_json::from_slice(&b).map_err(|e| TrialDamage::Damaged(format!("trial.json is not valid: {e}")))?
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let len = fs::metadata(&rec).map(|m| m.len()).unwrap_or(0);
            return Err(if len <= record::HEADER_LEN {
                TrialDamage::Leftover
            } else {
                TrialDamage::Damaged(format!("no trial.json beside {len} bytes of samples"))
            });
        }
        Err(e) => return Err(TrialDamage::Damaged(format!("trial.json cannot be read: {e}"))),
    };
    if check_name(&ti.name).is_err() {
        return Err(TrialDamage::Damaged(format!("trial.json names it {:?}, not a valid trial name", ti.name)));
    }
    match record::read_all(&rec, n_v) {
        Ok(rr) => Ok((ti, rr)),
        Err(StoreError::Corrupt(why)) => Err(TrialDamage::Damaged(why)),
        Err(StoreError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Err(TrialDamage::Damaged("samples.rec is missing".into()))
        }
        Err(e @ StoreError::Io { .. }) => Err(TrialDamage::Io(e)),
        Err(other) => Err(TrialDamage::Damaged(other.to_string())),
    }
}

/// The embedding size most trials' `samples.rec` headers give.
fn infer_n_v(trial_dirs: &[PathBuf]) -> Option<usize> {
    let mut counts: BTreeMap<usize, usize> = BTreeMap::new();
    for d in trial_dirs {
        if let Some(n) = record::header_n_v(&d.join("samples.rec")) {
            *counts.entry(n).or_default() += 1;
        }
    }
    counts.into_iter().max_by_key(|&(n, c)| (c, std::cmp::Reverse(n))).map(|(n, _)| n)
}

/// Skips a trial folder (read-only open) or moves it to quarantine (repairing open).
fn set_aside(report: &mut OpenReport, qdir: &Path, path: &Path, why: String, repair: bool) -> Result<(), StoreError> {
    if !repair {
        report.skipped.push((path.to_path_buf(), why));
        return Ok(());
    }
    let to = quarantine::move_aside(qdir, path, &why).map_err(|e| StoreError::io(path, e))?;
    report.quarantined.push(quarantine::Quarantined { path: to, reason: why });
    Ok(())
}

impl Store {
    /// Creates a new, empty store in `dir` (created if missing; must not hold a store).
    pub fn create(dir: impl AsRef<Path>, n_v: usize) -> Result<Store, StoreError> {
        let dir = dir.as_ref().to_path_buf();
        let info_path = dir.join("store.json");
        if info_path.exists() {
            return Err(StoreError::AlreadyExists(dir));
        }
        fs::create_dir_all(dir.join("trials")).map_err(|e| StoreError::io(&dir, e))?;
        let info = StoreInfo { format: "gaze-store".into(), version: STORE_VERSION, n_v };
        write_atomic(&info_path, &serde_json::to_vec_pretty(&info).expect("serializes"))?;
        Ok(Store { dir, n_v, trials: BTreeMap::new() })
    }

    /// Opens the store in `dir` to read it, loading every intact sample; reports torn
    /// tails. Changes nothing on disk: trials that are damaged or whose recording did not
    /// finish are skipped and reported ([`OpenReport::skipped`]); a damaged `store.json`
    /// is worked around (the embedding size read from the trials) and reported.
    pub fn open(dir: impl AsRef<Path>) -> Result<(Store, OpenReport), StoreError> {
        Store::load(dir.as_ref(), None, false)
    }

    /// Opens the store in `dir` as its one writer (the daemon at start), repairing what a
    /// crash or a damaged disk left: damaged trials and trials whose recording did not
    /// finish go to `<dir>/quarantine/`, a damaged or missing `store.json` is moved there
    /// and rebuilt from the trials (`n_v` when there are none), and temporary files of
    /// interrupted atomic writes are removed. The report says what was done.
    pub fn open_and_repair(dir: impl AsRef<Path>, n_v: Option<usize>) -> Result<(Store, OpenReport), StoreError> {
        Store::load(dir.as_ref(), n_v, true)
    }

    fn load(dir: &Path, n_v_hint: Option<usize>, repair: bool) -> Result<(Store, OpenReport), StoreError> {
        let dir = dir.to_path_buf();
        let mut report = OpenReport::default();
        let info_path = dir.join("store.json");
        let tdir = dir.join("trials");
        let qdir = dir.join(quarantine::QUARANTINE_DIR);
        if repair {
            report.removed_temp.extend(quarantine::remove_atomic_temps(&dir));
            // Trials a crash left half-deleted (`remove_trial`).
            let gone = dir.join(REMOVING_DIR);
            if gone.is_dir() {
                fs::remove_dir_all(&gone).map_err(|e| StoreError::io(&gone, e))?;
            }
        }
        // store.json: its n_v, or why it cannot be trusted.
        let info: Result<StoreInfo, String> = match fs::read(&info_path) {
            Ok(b) => serde_json::from_slice::<StoreInfo>(&b)
                .map_err(|e| format!("{} is not valid: {e}", info_path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                if !(repair && tdir.is_dir()) {
                    return Err(StoreError::NotAStore(dir));
                }
                Err(format!("{} is missing", info_path.display()))
            }
            Err(e) => return Err(StoreError::io(&info_path, e)),
        };
        if let Ok(i) = &info {
            if i.format != "gaze-store" || i.version != STORE_VERSION {
                return Err(StoreError::Corrupt(format!(
                    "{} is format {:?} version {}; this gaze reads gaze-store version {STORE_VERSION}",
                    info_path.display(),
                    i.format,
                    i.version
                )));
            }
        }
        let mut entries: Vec<_> = match fs::read_dir(&tdir) {
            Ok(rd) => rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && info.is_err() => vec![],
            Err(e) => return Err(StoreError::io(&tdir, e)),
        };
        entries.sort();
        let n_v = match &info {
            Ok(i) => i.n_v,
            Err(why) => {
                let n = infer_n_v(&entries).or(n_v_hint).ok_or_else(|| {
                    StoreError::Corrupt(format!(
                        "{why}, and no trial tells the embedding size to rebuild it from; move the folder aside \
                         or remove store.json's damage by hand"
                    ))
                })?;
                if repair {
                    if info_path.exists() {
                        match quarantine::move_aside(&qdir, &info_path, why) {
                            Ok(to) => {
                                report.quarantined.push(quarantine::Quarantined { path: to, reason: why.clone() })
                            }
                            Err(e) => return Err(StoreError::io(&info_path, e)),
                        }
                    }
                    fs::create_dir_all(&tdir).map_err(|e| StoreError::io(&tdir, e))?;
                    let rebuilt = StoreInfo { format: "gaze-store".into(), version: STORE_VERSION, n_v: n };
                    write_atomic(&info_path, &serde_json::to_vec_pretty(&rebuilt).expect("serializes"))?;
                }
                report.rebuilt_info = Some(why.clone());
                n
            }
        };
        let mut trials = BTreeMap::new();
        for path in entries {
            if repair {
                report.removed_temp.extend(quarantine::remove_atomic_temps(&path));
            }
            match load_trial(&path, n_v) {
                Ok((ti, rr)) if ti.complete == Some(false) => {
                    let why = format!(
                        "trial {} was being recorded when the recorder stopped ({} sample(s)); it is not used",
                        ti.name,
                        rr.samples.len()
                    );
                    set_aside(&mut report, &qdir, &path, why, repair)?;
                }
                Ok((ti, rr)) => {
                    if let Some((bytes, reason)) = rr.torn {
                        report.torn.push(TornTail { trial: ti.name.clone(), offset: rr.good_len, bytes, reason });
                    }
                    report.samples += rr.samples.len();
                    let trial = Trial { name: ti.name.clone(), labels: ti.labels, samples: rr.samples };
                    trials.insert(ti.name, TrialState { trial, good_len: rr.good_len, appender: None, complete: true });
                }
                Err(TrialDamage::Leftover) => {
                    // A crash between creating the folder and writing trial.json: no data.
                    if repair {
                        fs::remove_dir_all(&path).map_err(|e| StoreError::io(&path, e))?;
                    } else {
                        report.skipped.push((path, "an unfinished trial folder without samples".into()));
                    }
                }
                Err(TrialDamage::Damaged(why)) => set_aside(&mut report, &qdir, &path, why, repair)?,
                Err(TrialDamage::Io(e)) => return Err(e),
            }
        }
        report.trials = trials.len();
        Ok((Store { dir, n_v, trials }, report))
    }

    /// Opens the store in `dir` as its writer ([`Store::open_and_repair`]), or creates it
    /// with dimension `n_v` where there is none. An existing store must have the same `n_v`.
    pub fn open_or_create(dir: impl AsRef<Path>, n_v: usize) -> Result<(Store, OpenReport), StoreError> {
        let dir = dir.as_ref();
        let has_trials = fs::read_dir(dir.join("trials")).is_ok_and(|mut rd| rd.next().is_some());
        if dir.join("store.json").exists() || has_trials {
            let (s, r) = Store::open_and_repair(dir, Some(n_v))?;
            if s.n_v != n_v {
                return Err(StoreError::WrongEmbeddingDim { expected: s.n_v, got: n_v });
            }
            Ok((s, r))
        } else {
            Ok((Store::create(dir, n_v)?, OpenReport::default()))
        }
    }

    /// The store's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// Embedding dimension N_v of every sample.
    pub fn n_v(&self) -> usize {
        self.n_v
    }

    fn trial_dir(&self, name: &str) -> PathBuf {
        self.dir.join("trials").join(name)
    }

    /// Creates an empty trial, a recording until [`Store::finish_trial`].
    pub fn create_trial(&mut self, name: &str, labels: &[String]) -> Result<(), StoreError> {
        self.create_trial_as(name, labels, false)
    }

    /// Creates an empty trial that is complete from the start: data kept as it comes (the
    /// live data), where every durable sample counts even if the writer dies.
    pub fn create_complete_trial(&mut self, name: &str, labels: &[String]) -> Result<(), StoreError> {
        self.create_trial_as(name, labels, true)
    }

    fn create_trial_as(&mut self, name: &str, labels: &[String], complete: bool) -> Result<(), StoreError> {
        check_name(name)?;
        if self.trials.contains_key(name) {
            return Err(StoreError::TrialExists(name.to_string()));
        }
        let td = self.trial_dir(name);
        if td.exists() {
            // Left by a crash between creating the folder and writing trial.json.
            fs::remove_dir_all(&td).map_err(|e| StoreError::io(&td, e))?;
        }
        fs::create_dir_all(&td).map_err(|e| StoreError::io(&td, e))?;
        record::create(&td.join("samples.rec"), self.n_v)?;
        let ti = TrialInfo { name: name.to_string(), labels: labels.to_vec(), complete: Some(complete) };
        // trial.json last: a trial exists once it is there.
        write_atomic(&td.join("trial.json"), &serde_json::to_vec_pretty(&ti).expect("serializes"))?;
        let trial = Trial { name: name.to_string(), labels: labels.to_vec(), samples: Vec::new() };
        self.trials
            .insert(name.to_string(), TrialState { trial, good_len: record::HEADER_LEN, appender: None, complete });
        Ok(())
    }

    /// Replaces a trial's labels (written atomically).
    pub fn set_labels(&mut self, name: &str, labels: &[String]) -> Result<(), StoreError> {
        let td = self.trial_dir(name);
        let st = self.trials.get_mut(name).ok_or_else(|| StoreError::NoSuchTrial(name.to_string()))?;
        let ti = TrialInfo { name: name.to_string(), labels: labels.to_vec(), complete: Some(st.complete) };
        write_atomic(&td.join("trial.json"), &serde_json::to_vec_pretty(&ti).expect("serializes"))?;
        st.trial.labels = labels.to_vec();
        Ok(())
    }

    /// Marks a trial as completely recorded (written atomically). Until then it counts as a
    /// recording in progress: if the recorder dies, the next open does not use it.
    pub fn finish_trial(&mut self, name: &str) -> Result<(), StoreError> {
        let td = self.trial_dir(name);
        let st = self.trials.get_mut(name).ok_or_else(|| StoreError::NoSuchTrial(name.to_string()))?;
        let ti = TrialInfo { name: name.to_string(), labels: st.trial.labels.clone(), complete: Some(true) };
        write_atomic(&td.join("trial.json"), &serde_json::to_vec_pretty(&ti).expect("serializes"))?;
        st.complete = true;
        st.appender = None;
        Ok(())
    }

    /// Whether a trial was completely recorded ([`Store::finish_trial`]).
    pub fn is_complete(&self, name: &str) -> Option<bool> {
        self.trials.get(name).map(|s| s.complete)
    }

    /// Moves a trial out of the store into `<dir>/quarantine/` (with `reason` beside it)
    /// and forgets it. Returns where it went.
    pub fn quarantine_trial(&mut self, name: &str, reason: &str) -> Result<PathBuf, StoreError> {
        if !self.trials.contains_key(name) {
            return Err(StoreError::NoSuchTrial(name.to_string()));
        }
        let td = self.trial_dir(name);
        let to = quarantine::move_aside(&self.dir.join(quarantine::QUARANTINE_DIR), &td, reason)
            .map_err(|e| StoreError::io(&td, e))?;
        self.trials.remove(name);
        Ok(to)
    }

    /// Deletes a trial for good. Its folder leaves `trials/` first by one rename (into
    /// `removing/`), then is deleted, so a crash leaves the whole trial or none of it; what
    /// a crash left in `removing/` the next writer's open deletes.
    pub fn remove_trial(&mut self, name: &str) -> Result<(), StoreError> {
        if !self.trials.contains_key(name) {
            return Err(StoreError::NoSuchTrial(name.to_string()));
        }
        let td = self.trial_dir(name);
        let gone = self.dir.join(REMOVING_DIR);
        fs::create_dir_all(&gone).map_err(|e| StoreError::io(&gone, e))?;
        let to = gone.join(name);
        if to.exists() {
            fs::remove_dir_all(&to).map_err(|e| StoreError::io(&to, e))?;
        }
        fs::rename(&td, &to).map_err(|e| StoreError::io(&td, e))?;
        self.trials.remove(name);
        fs::remove_dir_all(&to).map_err(|e| StoreError::io(&to, e))?;
        Ok(())
    }

    /// Bytes a trial's samples take on disk.
    pub fn trial_bytes(&self, name: &str) -> Option<u64> {
        self.trials.get(name).map(|s| s.good_len)
    }

    /// Appends one sample; durable (fsynced) when this returns.
    pub fn append(&mut self, name: &str, sample: &Sample) -> Result<(), StoreError> {
        self.append_batch(name, std::slice::from_ref(sample))
    }

    /// Appends samples with one write and one fsync; durable when this returns. A crash
    /// during the call may keep any prefix of the batch.
    pub fn append_batch(&mut self, name: &str, samples: &[Sample]) -> Result<(), StoreError> {
        let n_v = self.n_v;
        let path = self.trial_dir(name).join("samples.rec");
        let st = self.trials.get_mut(name).ok_or_else(|| StoreError::NoSuchTrial(name.to_string()))?;
        let mut bytes = Vec::new();
        for s in samples {
            s.check(n_v)?;
            bytes.extend(record::frame(&record::encode_sample(s, n_v)?));
        }
        if st.appender.is_none() {
            st.appender = Some(record::Appender::open(&path, st.good_len)?);
        }
        let app = st.appender.as_mut().expect("just opened");
        if let Err(e) = app.append(&bytes, &path) {
            // The file may now end in a partial write; reopen (and cut) before the next one.
            st.appender = None;
            return Err(e);
        }
        st.good_len += bytes.len() as u64;
        st.trial.samples.extend_from_slice(samples);
        Ok(())
    }

    /// One trial, by name.
    pub fn trial(&self, name: &str) -> Option<&Trial> {
        self.trials.get(name).map(|s| &s.trial)
    }
    /// All trials, ordered by name.
    pub fn trials(&self) -> impl Iterator<Item = &Trial> {
        self.trials.values().map(|s| &s.trial)
    }
    /// A copy of the whole store as a [`Dataset`] (trials ordered by name).
    pub fn dataset(&self) -> Dataset {
        Dataset { n_v: self.n_v, trials: self.trials().cloned().collect() }
    }
    /// A copy of the named trials as a [`Dataset`].
    pub fn select(&self, names: &[&str]) -> Result<Dataset, StoreError> {
        let trials = names
            .iter()
            .map(|n| self.trial(n).cloned().ok_or_else(|| StoreError::NoSuchTrial(n.to_string())))
            .collect::<Result<_, _>>()?;
        Ok(Dataset { n_v: self.n_v, trials })
    }

    /// Adds every trial of `data` as a new trial (names must not exist yet).
    pub fn import(&mut self, data: &Dataset) -> Result<(), StoreError> {
        if data.n_v != self.n_v {
            return Err(StoreError::WrongEmbeddingDim { expected: self.n_v, got: data.n_v });
        }
        data.validate()?;
        if let Some(t) = data.trials.iter().find(|t| self.trials.contains_key(&t.name)) {
            return Err(StoreError::TrialExists(t.name.clone()));
        }
        for t in &data.trials {
            self.create_trial(&t.name, &t.labels)?;
            self.append_batch(&t.name, &t.samples)?;
            self.finish_trial(&t.name)?;
        }
        Ok(())
    }
}
