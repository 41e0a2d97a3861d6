//! The dataset store: trials of (timestamp, commanded u, measured joints, τ, v, metadata)
//! samples on disk, crash-safe, and import/export as safetensors or NumPy `.npz`.
//!
//! Layout of a store directory:
//! ```text
//! <dir>/store.json                   {"format":"gaze-store","version":1,"n_v":512}
//! <dir>/trials/<name>/trial.json     {"name":…,"labels":[…]}   (written atomically)
//! <dir>/trials/<name>/samples.rec    append-only records, see `record`
//! ```
//! Every append is written with one `write` and `fsync`ed before it returns, so a process
//! killed at any moment loses at most the sample in flight. A reopened store reports a torn
//! tail ([`OpenReport::torn`]), loads every intact sample before it, and cuts the tail off
//! before the next append to that trial. One process writes a store at a time.
//!
//! Labels (`env=E1`, `body=B0`, …) are free-form notes for people and evaluation; training
//! never reads them.

mod atomic;
mod export;
mod record;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use atomic::write_atomic;

/// Number of commanded joints in a sample (joints 1–4).
pub const N_U: usize = 4;
/// Number of measured joint angles in a sample.
pub const N_JOINTS: usize = 6;
/// Number of gravity torques in a sample (joints 1–4).
pub const N_TAU: usize = 4;
/// Version of the store's on-disk layout.
pub const STORE_VERSION: u32 = 1;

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
    /// Trial folders that were skipped, with the reason (e.g. a crash while creating one).
    pub skipped: Vec<(PathBuf, String)>,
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
}

struct TrialState {
    trial: Trial,
    good_len: u64,
    appender: Option<record::Appender>,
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

    /// Opens the store in `dir`, loading every intact sample; reports torn tails.
    pub fn open(dir: impl AsRef<Path>) -> Result<(Store, OpenReport), StoreError> {
        let dir = dir.as_ref().to_path_buf();
        let info_path = dir.join("store.json");
        let bytes = match fs::read(&info_path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(StoreError::NotAStore(dir)),
            Err(e) => return Err(StoreError::io(&info_path, e)),
        };
        let info: StoreInfo =
            serde_json::from_slice(&bytes).map_err(|e| StoreError::Corrupt(format!("{}: {e}", info_path.display())))?;
        if info.format != "gaze-store" || info.version != STORE_VERSION {
            return Err(StoreError::Corrupt(format!(
                "{} is format {:?} version {}; this gaze reads gaze-store version {STORE_VERSION}",
                info_path.display(),
                info.format,
                info.version
            )));
        }
        let mut report = OpenReport::default();
        let mut trials = BTreeMap::new();
        let tdir = dir.join("trials");
        let mut entries: Vec<_> = fs::read_dir(&tdir)
            .map_err(|e| StoreError::io(&tdir, e))?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        entries.sort();
        for path in entries {
            let tj = path.join("trial.json");
            let ti: TrialInfo = match fs::read(&tj) {
                Ok(b) => match serde_json::from_slice(&b) {
                    Ok(ti) => ti,
                    Err(e) => {
                        report.skipped.push((path, format!("trial.json is not valid: {e}")));
                        continue;
                    }
                },
                Err(e) => {
                    report.skipped.push((path, format!("no readable trial.json ({e})")));
                    continue;
                }
            };
            let rec = path.join("samples.rec");
            let rr = record::read_all(&rec, info.n_v)?;
            if let Some((bytes, reason)) = rr.torn {
                report.torn.push(TornTail { trial: ti.name.clone(), offset: rr.good_len, bytes, reason });
            }
            report.samples += rr.samples.len();
            let trial = Trial { name: ti.name.clone(), labels: ti.labels, samples: rr.samples };
            trials.insert(ti.name, TrialState { trial, good_len: rr.good_len, appender: None });
        }
        report.trials = trials.len();
        Ok((Store { dir, n_v: info.n_v, trials }, report))
    }

    /// Opens the store in `dir`, or creates it with dimension `n_v` where there is none.
    /// An existing store must have the same `n_v`.
    pub fn open_or_create(dir: impl AsRef<Path>, n_v: usize) -> Result<(Store, OpenReport), StoreError> {
        let dir = dir.as_ref();
        if dir.join("store.json").exists() {
            let (s, r) = Store::open(dir)?;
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

    /// Creates an empty trial.
    pub fn create_trial(&mut self, name: &str, labels: &[String]) -> Result<(), StoreError> {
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
        let ti = TrialInfo { name: name.to_string(), labels: labels.to_vec() };
        // trial.json last: a trial exists once it is there.
        write_atomic(&td.join("trial.json"), &serde_json::to_vec_pretty(&ti).expect("serializes"))?;
        let trial = Trial { name: name.to_string(), labels: labels.to_vec(), samples: Vec::new() };
        self.trials.insert(name.to_string(), TrialState { trial, good_len: record::HEADER_LEN, appender: None });
        Ok(())
    }

    /// Replaces a trial's labels (written atomically).
    pub fn set_labels(&mut self, name: &str, labels: &[String]) -> Result<(), StoreError> {
        let td = self.trial_dir(name);
        let st = self.trials.get_mut(name).ok_or_else(|| StoreError::NoSuchTrial(name.to_string()))?;
        let ti = TrialInfo { name: name.to_string(), labels: labels.to_vec() };
        write_atomic(&td.join("trial.json"), &serde_json::to_vec_pretty(&ti).expect("serializes"))?;
        st.trial.labels = labels.to_vec();
        Ok(())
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
        }
        Ok(())
    }
}
