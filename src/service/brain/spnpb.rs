//! The product's brain: SPNPB (network, online PB updater, view controller) with its
//! dataset store, behind the service's [`Brain`] trait.
//!
//! Layout under `model.dir`: `<name>.safetensors` checkpoints, `<name>.pb.json` (the
//! online p of that model, written atomically now and then and at shutdown, restored when
//! the model is activated again), `dataset/` (the crash-safe trial store) and
//! `quarantine/` (checkpoints that would not load, moved aside with the reason; the store
//! has its own `dataset/quarantine/`).
//!
//! At start every checkpoint is loaded once: one that fails (truncated, damaged) is moved
//! to quarantine, so that the newest intact one is the newest listed. A trial whose
//! recording fails (a full disk) is closed and moved aside, and the recording job ends
//! with the error; the brain keeps serving.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::arm::{JointLimits, N_CONTROLLED};
use crate::service::brain::{
    Brain, BrainError, CandidateOutcome, CandidateRequest, CandidateRun, CollectedSample, Confirmation, GateFigures,
    HeldOutFit, PbJump, PbReset, PbState, PbStep, PbUpdate, PlanTimings, TrainOutcome, TrainProgress, TrainRequest,
    TrainedPb, TrainingRun, TrialInfo, TrialSpec, ViewPlan,
};
use crate::spnpb::SpnpbConfig;
use crate::spnpb::{self, Spnpb, SpnpbError};
use crate::store::quarantine::{self, Quarantined};
use crate::store::{self, Store, StoreError};

/// SPNPB and the dataset store, owned by the brain thread.
pub struct SpnpbBrain {
    dir: PathBuf,
    cfg: SpnpbConfig,
    limits: JointLimits,
    hold: [f64; 2],
    store: Store,
    active: Option<(String, spnpb::OnlineModel)>,
    /// Names of the checkpoints in `dir` (kept, so that reads do no disk I/O).
    models: Vec<String>,
    trials: Vec<TrialInfo>,
    recording: Option<TrialInfo>,
    /// Why the last recording was closed early (a failed write), for `finish_trial`.
    aborted: Option<String>,
    /// What was moved to quarantine since the brain opened.
    quarantined: Vec<Quarantined>,
    updates: u64,
    /// The active checkpoint's CRC-32: a stored p belongs to exactly this file.
    checkpoint_crc: u32,
    /// Sample time of the last p written to disk, and whether p changed since.
    persisted_t: f64,
    dirty: bool,
    /// Where the active p came from: "default", "restored", "reset", "evidence", "update".
    p_source: String,
    calibration: Option<Calibration>,
    /// The room's fit after the last update: familiarity, and the best trained p_k.
    fit: (Option<f64>, Option<(String, f64)>),
    /// The active model's novelty threshold.
    novelty: Option<crate::service::brain::Novelty>,
    /// The live store (`service::brain::live`), where a retrained model's live trials are.
    live_dir: Option<PathBuf>,
}

/// How often (sample time, s) a changed p is written to disk at most; a jump to a
/// trained p_k and shutdown write it at once.
const PERSIST_EVERY_S: f64 = 10.0;

/// The online p of a model, as stored beside its checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredPb {
    model: String,
    checkpoint_crc32: u32,
    p: Vec<f32>,
    source: String,
}

fn model_err(e: SpnpbError) -> BrainError {
    BrainError::Failed(e.to_string())
}

fn store_err(e: StoreError) -> BrainError {
    BrainError::Failed(format!("dataset store: {e}"))
}

fn labels_to_strings(labels: &BTreeMap<String, String>) -> Vec<String> {
    labels.iter().map(|(k, v)| format!("{k}={v}")).collect()
}

fn labels_from_strings(labels: &[String]) -> BTreeMap<String, String> {
    labels
        .iter()
        .map(|l| match l.split_once('=') {
            Some((k, v)) => (k.to_string(), v.to_string()),
            None => (l.clone(), String::new()),
        })
        .collect()
}

fn info(t: &store::Trial, recording: bool) -> TrialInfo {
    let span = match (t.samples.first(), t.samples.last()) {
        (Some(a), Some(b)) => b.t - a.t,
        _ => 0.0,
    };
    TrialInfo {
        name: t.name.clone(),
        labels: labels_from_strings(&t.labels),
        samples: t.samples.len(),
        seconds: span,
        recording,
    }
}

/// A model name is a file stem: letters, digits, `-`, `_`, `.`; no path tricks.
pub fn valid_model_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

fn list_models(dir: &Path) -> Vec<String> {
    let mut out: Vec<(std::time::SystemTime, String)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let p = e.path();
            let stem = p.file_stem()?.to_str()?.to_string();
            (p.extension()? == "safetensors" && valid_model_name(&stem))
                .then(|| (e.metadata().and_then(|m| m.modified()).unwrap_or(std::time::UNIX_EPOCH), stem))
        })
        .collect();
    // Oldest first, so that "the most recent one" is the last.
    out.sort();
    out.into_iter().map(|(_, n)| n).collect()
}

impl SpnpbBrain {
    /// Opens (or creates) the store under `dir/dataset` for embeddings of size `n_v`.
    pub fn open(dir: &Path, n_v: usize, cfg: SpnpbConfig, limits: JointLimits) -> Result<SpnpbBrain, BrainError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| BrainError::Unavailable(format!("cannot create model folder {}: {e}", dir.display())))?;
        for p in quarantine::remove_atomic_temps(dir) {
            tracing::info!("removed {}, left by an interrupted write", p.display());
        }
        // A candidate the gate had not decided on when the daemon stopped is not kept.
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            if e.path().extension().is_some_and(|x| x == "candidate") {
                match std::fs::remove_file(e.path()) {
                    Ok(()) => tracing::info!("removed {}, a retraining candidate left undecided", e.path().display()),
                    Err(err) => tracing::warn!("cannot remove {}: {err}", e.path().display()),
                }
            }
        }
        let (store, report) = Store::open_or_create(dir.join("dataset"), n_v).map_err(store_err)?;
        if store.n_v() != n_v {
            return Err(BrainError::Unavailable(format!(
                "the dataset in {} holds {}-d embeddings, but the vision-language model gives {n_v}-d ones; \
                 use another model.dir",
                dir.display(),
                store.n_v()
            )));
        }
        if report.has_damage() {
            for f in report.findings() {
                tracing::warn!("dataset store {}: {f}", store.dir().display());
            }
        }
        tracing::info!(
            "dataset store {}: {} trial(s), {} sample(s)",
            store.dir().display(),
            report.trials,
            report.samples
        );
        let trials = store.trials().map(|t| info(t, false)).collect();
        let hold = limits.hold;
        let mut quarantined = report.quarantined.clone();
        let models = list_models(dir)
            .into_iter()
            .filter(|name| {
                let path = dir.join(format!("{name}.safetensors"));
                match Spnpb::load(&path) {
                    Ok(_) => true,
                    Err(e) => {
                        match quarantine_checkpoint(dir, &path, &e.to_string()) {
                            Ok(q) => quarantined.push(q),
                            Err(qe) => {
                                tracing::warn!("checkpoint {} does not load ({e}) and stays: {qe}", path.display())
                            }
                        }
                        false
                    }
                }
            })
            .collect();
        Ok(SpnpbBrain {
            models,
            dir: dir.to_path_buf(),
            cfg,
            limits,
            hold,
            store,
            active: None,
            trials,
            recording: None,
            aborted: None,
            quarantined,
            updates: 0,
            checkpoint_crc: 0,
            persisted_t: f64::NEG_INFINITY,
            dirty: false,
            p_source: "default".into(),
            live_dir: None,
            calibration: None,
            fit: (None, None),
            novelty: None,
        })
    }

    fn pb_file(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.pb.json"))
    }

    /// Writes the active model's p (atomically).
    fn persist_p(&mut self) -> Result<(), BrainError> {
        let Some((name, b)) = &self.active else { return Ok(()) };
        if b.updater().is_none() {
            return Ok(());
        }
        let stored = StoredPb {
            model: name.clone(),
            checkpoint_crc32: self.checkpoint_crc,
            p: b.p(),
            source: self.p_source.clone(),
        };
        let bytes = serde_json::to_vec_pretty(&stored).expect("serializes");
        store::write_atomic(&self.pb_file(name), &bytes).map_err(store_err)?;
        self.dirty = false;
        Ok(())
    }

    /// The p stored for `name`, if it belongs to the checkpoint with this CRC.
    fn stored_p(&self, name: &str, crc: u32, n_p: usize) -> Option<Vec<f32>> {
        let path = self.pb_file(name);
        let bytes = std::fs::read(&path).ok()?;
        match serde_json::from_slice::<StoredPb>(&bytes) {
            Ok(s) if s.checkpoint_crc32 == crc && s.p.len() == n_p && s.p.iter().all(|x| x.is_finite()) => Some(s.p),
            Ok(_) => {
                tracing::info!("{} belongs to another version of model {name}; p starts afresh", path.display());
                None
            }
            Err(e) => {
                tracing::warn!("ignoring {}: {e}", path.display());
                None
            }
        }
    }

    /// What was moved to quarantine since the brain opened (trials and checkpoints).
    pub fn quarantined(&self) -> &[Quarantined] {
        &self.quarantined
    }

    fn to_store_sample(&self, s: &CollectedSample) -> store::Sample {
        store::Sample {
            t: s.t,
            u: s.u.map(|x| x as f32),
            joints: [s.theta[0], s.theta[1], s.theta[2], s.theta[3], self.hold[0], self.hold[1]].map(|x| x as f32),
            tau: s.tau.map(|x| x as f32),
            v: s.v.clone(),
            meta: None,
        }
    }

    fn brain(&mut self) -> Result<&mut spnpb::OnlineModel, BrainError> {
        self.active.as_mut().map(|(_, b)| b).ok_or(BrainError::NoModel)
    }

    fn checkpoint(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.safetensors"))
    }

    /// Where a candidate's checkpoint waits for the gate: not a `.safetensors`, so that
    /// nothing lists or activates it before it is adopted.
    fn candidate_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.candidate"))
    }

    /// Tells the brain where the live store is (a retrained model's live trials).
    pub fn with_live_dir(mut self, dir: PathBuf) -> SpnpbBrain {
        self.live_dir = Some(dir);
        self
    }

    /// Closes the recording after a failed write: the trial is moved aside (it lacks
    /// samples), listed no more, and `finish_trial` reports `why`.
    fn abort_recording(&mut self, name: &str, why: String) {
        self.recording = None;
        self.trials.retain(|t| t.name != name);
        match self.store.quarantine_trial(name, &why) {
            Ok(to) => self.quarantined.push(Quarantined { path: to, reason: why.clone() }),
            Err(e) => tracing::warn!("could not move the failed trial {name} aside: {e}"),
        }
        tracing::warn!("{why}");
        self.aborted = Some(why);
    }
}

/// A store error as the owner should read it, with what to do about a full disk.
/// The novelty threshold of `model` (see [`crate::service::brain::Novelty`]): each trained trial's
/// held-out part (its last `val_fraction` of samples, as training holds out) in windows
/// of `Novelty::WINDOW`, scored at the trial's p_k.
fn calibrate_novelty(
    store: &Store,
    live: Option<&Store>,
    model: &Spnpb,
    pb: &spnpb::PbConfig,
    val_fraction: f64,
) -> Option<crate::service::brain::Novelty> {
    let w = crate::service::brain::Novelty::WINDOW;
    let table = model.pb_table();
    let mut values = vec![];
    for (name, pk) in table.names.iter().zip(&table.values) {
        let Some(t) = store.trial(name).or_else(|| live.and_then(|l| l.trial(name))).filter(|_| !pk.is_empty()) else {
            continue;
        };
        let n = t.samples.len();
        // As training splits: the last floor(n·val_fraction) samples in time.
        if n == 0 {
            continue;
        }
        let held = ((n as f64 * val_fraction).floor() as usize).min(n - 1);
        for c in t.samples[n - held..].chunks_exact(w) {
            match spnpb::PbUpdater::loss_of_samples(model, pb, c, pk) {
                Ok(l) => values.push(l),
                Err(e) => tracing::debug!("novelty calibration, trial {name}: {e}"),
            }
        }
    }
    crate::service::brain::Novelty::of(&values, pb.n_max)
}

/// Trains on `data`, reporting every epoch to `progress` (whose `Break` cancels); the
/// model and its final (held-out, else training) loss.
fn train_reporting(
    data: &store::Dataset,
    cfg: &spnpb::TrainConfig,
    progress: crate::service::brain::Progress<'_>,
) -> Result<(spnpb::TrainedModel, f64), BrainError> {
    let epochs = cfg.max_epochs as u32;
    let mut cancelled = false;
    let trained = spnpb::train(data, cfg, |r: spnpb::EpochReport| {
        if cancelled {
            return;
        }
        let p = TrainProgress { epoch: r.epoch as u32, epochs, loss: r.val_loss.unwrap_or(r.train_loss) };
        if progress(&p).is_break() {
            cancelled = true;
        }
    })
    .map_err(model_err)?;
    if cancelled {
        return Err(BrainError::Cancelled);
    }
    let final_loss = trained.history.last().map(|h| h.val_loss.unwrap_or(h.train_loss)).unwrap_or(f64::NAN);
    Ok((trained, final_loss))
}

/// Held-out samples by live trial.
type HeldOut = Vec<(String, Vec<store::Sample>)>;

/// The training data of a candidate: every recorded trial, then each live trial of at
/// least `min_samples` samples without its last `holdout` share in time; and those held-out
/// parts, by trial.
fn split_live(
    live: &Store,
    recorded: &store::Dataset,
    holdout: f64,
    min_samples: usize,
) -> Result<(store::Dataset, HeldOut), BrainError> {
    if live.n_v() != recorded.n_v {
        return Err(BrainError::Invalid(format!(
            "the live data holds {}-d embeddings, the recorded trials {}-d ones",
            live.n_v(),
            recorded.n_v
        )));
    }
    let mut data = recorded.clone();
    let mut held = Vec::new();
    for t in live.trials() {
        if t.samples.len() < min_samples.max(2) {
            continue;
        }
        if data.trials.iter().any(|r| r.name == t.name) {
            return Err(BrainError::Invalid(format!("live trial {} has a recorded trial's name", t.name)));
        }
        let mut samples = t.samples.clone();
        samples.sort_by(|a, b| a.t.total_cmp(&b.t));
        let n_held = ((samples.len() as f64 * holdout).ceil() as usize).clamp(1, samples.len() - 1);
        let rest = samples.split_off(samples.len() - n_held);
        data.trials.push(store::Trial { name: t.name.clone(), labels: t.labels.clone(), samples });
        held.push((t.name.clone(), rest));
    }
    if held.is_empty() {
        return Err(BrainError::Invalid(format!(
            "no live trial holds {min_samples} samples or more yet; nothing new to learn from"
        )));
    }
    Ok((data, held))
}

/// The gate's figures ([`GateFigures`]; the live lists are filled by the caller).
fn gate_figures(
    current: &Spnpb,
    current_name: &str,
    online_p: &[f32],
    candidate: &Spnpb,
    recorded: &store::Dataset,
    held: &[(String, Vec<store::Sample>)],
    val_fraction: f64,
) -> Result<GateFigures, SpnpbError> {
    use spnpb::gate::{best_errors, paired_gain, trained_ps, Errors};
    let mut current_ps = trained_ps(current);
    current_ps.push(("online".into(), online_p.to_vec()));
    let candidate_ps = trained_ps(candidate);
    let (mut la, mut lc) = (Errors::default(), Errors::default());
    let mut room_now = None;
    for (_, h) in held {
        la.add(best_errors(current, h, &current_ps)?.1);
        let (best, e) = best_errors(candidate, h, &candidate_ps)?;
        lc.add(e);
        room_now = Some(best);
    }
    let (mut ra, mut rc) = (Errors::default(), Errors::default());
    let own = |m: &Spnpb, name: &str, all: &[(String, Vec<f32>)]| -> Vec<(String, Vec<f32>)> {
        match m.pb_table().get(name) {
            Some(p) => vec![(name.to_string(), p.to_vec())],
            None => all.to_vec(),
        }
    };
    let current_trained = trained_ps(current);
    for t in &recorded.trials {
        let n = t.samples.len();
        let k = ((n as f64 * val_fraction).floor() as usize).min(n);
        if k == 0 {
            continue;
        }
        let h = &t.samples[n - k..];
        ra.add(best_errors(current, h, &own(current, &t.name, &current_trained))?.1);
        rc.add(best_errors(candidate, h, &own(candidate, &t.name, &candidate_ps))?.1);
    }
    let live_gain_se = paired_gain(&la, &lc).map(|(_, se)| se);
    Ok(GateFigures {
        active: current_name.to_string(),
        live_gain_se,
        live_active: HeldOutFit::of(&la),
        live_candidate: HeldOutFit::of(&lc),
        recorded_active: HeldOutFit::of(&ra),
        recorded_candidate: HeldOutFit::of(&rc),
        live_trials: vec![],
        live_trained: 0,
        room_now: room_now.filter(|n| candidate.pb_table().get(n).is_some()),
    })
}

fn storage_detail(e: &StoreError, dir: &Path) -> String {
    if e.is_out_of_space() {
        format!("the disk is full (or a file-size limit was reached): {e}; free some space under {}", dir.display())
    } else {
        format!("dataset store: {e}")
    }
}

/// Moves a checkpoint that does not load to `<dir>/quarantine/`, with a warning.
fn quarantine_checkpoint(dir: &Path, path: &Path, why: &str) -> std::io::Result<Quarantined> {
    let reason = format!("checkpoint does not load: {why}");
    let to = quarantine::move_aside(&dir.join(quarantine::QUARANTINE_DIR), path, &reason)?;
    tracing::warn!("moved the damaged checkpoint {} to {}: {why}", path.display(), to.display());
    Ok(Quarantined { path: to, reason })
}

impl Brain for SpnpbBrain {
    fn model_name(&self) -> Option<String> {
        self.active.as_ref().map(|(n, _)| n.clone())
    }

    fn models(&self) -> Vec<String> {
        self.models.clone()
    }

    fn activate(&mut self, name: &str) -> Result<(), BrainError> {
        if !valid_model_name(name) || !self.checkpoint(name).exists() {
            return Err(BrainError::UnknownModel { name: name.into(), known: self.models.join(", ") });
        }
        if self.dirty {
            // The model being replaced keeps its p.
            if let Err(e) = self.persist_p() {
                tracing::warn!("storing p: {e}");
            }
        }
        let path = self.checkpoint(name);
        let crc = std::fs::read(&path).map(|b| crc32fast::hash(&b)).unwrap_or(0);
        let model = match Spnpb::load(&path) {
            Ok(m) => m,
            Err(e) => {
                let detail = match quarantine_checkpoint(&self.dir, &path, &e.to_string()) {
                    Ok(q) => {
                        let to = q.path.display().to_string();
                        self.quarantined.push(q);
                        format!("{e}; it was moved to {to}")
                    }
                    Err(qe) => format!("{e} (and it could not be moved aside: {qe})"),
                };
                self.models.retain(|m| m != name);
                return Err(BrainError::DamagedModel { name: name.into(), detail, known: self.models.join(", ") });
            }
        };
        let n_p = model.n_p();
        let mut brain =
            spnpb::OnlineModel::new(model, self.cfg.pb.clone(), self.cfg.control.clone(), self.limits.clone())
                .map_err(model_err)?;
        self.p_source = "default".into();
        if let Some(p) = self.stored_p(name, crc, n_p) {
            if brain.updater().is_some() {
                brain.set_pb(&p).map_err(model_err)?;
                self.p_source = "restored".into();
                tracing::info!("model {name}: p restored from {}: {p:?}", self.pb_file(name).display());
            }
        }
        // The controller's first plan builds its candidates and reduced-precision weights
        // (hundreds of ms): do it now rather than in the first look.
        let mut probe = vec![0f32; brain.model().n_v()];
        if let Some(x) = probe.first_mut() {
            *x = 1.0;
        }
        if let Err(e) = brain.look(&probe) {
            tracing::debug!("warming up the view controller: {e}");
        }
        // The live store (all of it is read) only for a model trained on live trials.
        let needs_live = brain.model().pb_table().names.iter().any(|n| self.store.trial(n).is_none());
        let live = self
            .live_dir
            .as_ref()
            .filter(|d| needs_live && d.join("store.json").exists())
            .and_then(|d| Store::open(d).ok());
        self.novelty = calibrate_novelty(
            &self.store,
            live.as_ref().map(|l| &l.0),
            brain.model(),
            &self.cfg.pb,
            self.cfg.train.val_fraction,
        );
        match &self.novelty {
            Some(n) => tracing::info!(
                "model {name}: the room counts as new above a mean NLL of {:.3} (held-out windows: {:.3} ± {:.3}, {})",
                n.threshold,
                n.mean,
                n.sd,
                n.windows
            ),
            None => tracing::info!("model {name}: no novelty threshold (its training trials are not in the store)"),
        }
        self.fit = (None, None);
        self.active = Some((name.to_string(), brain));
        self.checkpoint_crc = crc;
        self.updates = 0;
        self.dirty = false;
        self.calibration = None;
        Ok(())
    }

    fn plan_view(
        &mut self,
        q: &[f32],
        exclude: &[[f64; N_CONTROLLED]],
        hypotheses: Option<&[String]>,
    ) -> Result<ViewPlan, BrainError> {
        let window = self.cfg.control.hypothesis_window;
        let b = self.brain()?;
        let p = b.p();
        let hypothesis = match (hypotheses, b.updater()) {
            (Some(tried), Some(u)) if window > 0 && !u.is_empty() => {
                let m = b.model();
                let here = u.recent_loss(m, window).map_err(model_err)?;
                let nearest = m.pb_table().nearest(&p).map(|(n, _)| n.to_string());
                u.rank_trained(m, window)
                    .map_err(model_err)?
                    .into_iter()
                    .find(|(t, _, l)| Some(t) != nearest.as_ref() && !tried.contains(t) && *l < here)
                    .map(|(t, pk, _)| (t, pk))
            }
            _ => None,
        };
        let invalid = |e| match e {
            SpnpbError::Config(m) => BrainError::Invalid(m),
            other => model_err(other),
        };
        let (r, p, hypothesis) = match hypothesis {
            Some((trial, pk)) => (b.look_with_pb(q, &pk, exclude).map_err(invalid)?, pk, Some(trial)),
            None => (b.look_excluding(q, exclude).map_err(invalid)?, p, None),
        };
        Ok(ViewPlan {
            u: r.u,
            score: r.score,
            sigma: r.score_std.unwrap_or(f64::NAN),
            loss: r.loss,
            p,
            method: format!("{:?} / reading {:?}{}", r.method, r.reading, if r.cache_hit { " (cached)" } else { "" }),
            cached: r.cache_hit,
            hypothesis,
            timings: PlanTimings { optimization_ms: r.elapsed.as_secs_f64() * 1e3 },
        })
    }

    fn adopt_hypothesis(&mut self, trial: &str, since_t: f64) -> Result<PbJump, BrainError> {
        let b = self.brain()?;
        let model_loss = b.updater().and_then(|u| u.recent_loss(b.model(), usize::MAX).ok()).unwrap_or(f64::NAN);
        let (model, updater) = b.parts_mut();
        let u = updater.ok_or(BrainError::Invalid("this model has no parametric bias".into()))?;
        let p = u.adopt_trained(model, trial, since_t).map_err(model_err)?;
        let after = u.recent_loss(model, usize::MAX).unwrap_or(f64::NAN);
        self.p_source = format!("confirmed:{trial}");
        self.dirty = true;
        if let Err(e) = self.persist_p() {
            tracing::warn!("storing p: {e}");
        }
        Ok(PbJump { trial: trial.to_string(), p, loss_before: model_loss, loss_after: after })
    }

    fn push_sample(&mut self, sample: &CollectedSample) -> Result<PbStep, BrainError> {
        let s = self.to_store_sample(sample);
        let b = self.brain()?;
        let r = b.observe(&s).map_err(model_err)?;
        let jump =
            r.evidence.map(|e| PbJump { trial: e.trial, p: e.p, loss_before: e.loss_before, loss_after: e.loss_after });
        let update = r.update.map(|r| PbUpdate {
            p: r.p,
            loss: if r.loss_after.is_finite() { r.loss_after } else { r.loss_last },
            samples: r.n_data,
            accepted: r.accepted,
            duration_ms: r.elapsed.as_secs_f64() * 1e3,
        });
        if let Some(j) = &jump {
            self.p_source = format!("evidence:{}", j.trial);
            self.dirty = true;
        }
        if update.as_ref().is_some_and(|u| u.accepted) {
            self.updates += 1;
            self.p_source = "update".into();
            self.dirty = true;
        }
        if let Some(u) = &update {
            let b = self.brain()?;
            let best = match b.updater() {
                Some(up) => up.rank_trained(b.model(), up.len()).map_err(model_err)?.into_iter().next(),
                None => None,
            };
            self.fit = (u.loss.is_finite().then_some(u.loss), best.map(|(t, _, l)| (t, l)));
        }
        if self.dirty && (jump.is_some() || sample.t - self.persisted_t >= PERSIST_EVERY_S) {
            self.persisted_t = sample.t;
            if let Err(e) = self.persist_p() {
                tracing::warn!("storing p: {e}");
            }
        }
        Ok(PbStep { jump, update })
    }

    fn estimate_pb(&mut self) -> Result<Option<PbJump>, BrainError> {
        let b = self.brain()?;
        if b.updater().is_none() {
            return Ok(None);
        }
        let Some(e) = b.adopt_best_trained().map_err(model_err)? else { return Ok(None) };
        self.p_source = format!("estimated:{}", e.trial);
        self.persist_p()?;
        Ok(Some(PbJump { trial: e.trial, p: e.p, loss_before: e.loss_before, loss_after: e.loss_after }))
    }

    fn confirm(&mut self, q: &[f32], v: &[f32]) -> Result<Confirmation, BrainError> {
        if q.len() != v.len() || q.is_empty() {
            return Err(BrainError::Invalid(format!(
                "instruction and view embeddings differ in size ({} and {})",
                q.len(),
                v.len()
            )));
        }
        let stamp: Vec<(String, usize)> =
            self.trials.iter().filter(|t| !t.recording).map(|t| (t.name.clone(), t.samples)).collect();
        if self.calibration.as_ref().is_none_or(|c| c.stamp != stamp) {
            self.calibration = Some(Calibration::new(&self.store, stamp));
        }
        Ok(self.calibration.as_mut().expect("just built").confirm(q, v))
    }

    fn score_views(&mut self, q: &[f32], u: &[[f64; N_CONTROLLED]]) -> Result<Vec<f64>, BrainError> {
        let b = self.brain()?;
        let p = b.p();
        let us: Vec<[f32; N_CONTROLLED]> = u.iter().map(|x| x.map(|v| v as f32)).collect();
        let pred = b.model().predict(&us, &p).map_err(model_err)?;
        Ok(pred.iter().map(|pr| pr.v.iter().zip(q).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum()).collect())
    }

    fn pb(&self) -> PbState {
        let Some((_, b)) = &self.active else { return PbState::default() };
        match b.updater() {
            Some(u) => PbState {
                p: u.p(),
                trajectory: u.trajectory().map(|pt| pt.p.clone()).collect(),
                buffer_len: u.len(),
                buffer_capacity: u.config().n_max,
                buffer_poses: u.distinct_poses(),
                updates: self.updates,
                source: self.p_source.clone(),
                familiarity: self.fit.0,
                best_trained: self.fit.1.as_ref().map(|f| f.0.clone()),
                best_trained_nll: self.fit.1.as_ref().map(|f| f.1),
                novelty: self.novelty.clone(),
            },
            None => PbState::default(),
        }
    }

    fn reset_pb(&mut self, to: &PbReset) -> Result<Vec<f32>, BrainError> {
        let b = self.brain()?;
        match to {
            PbReset::Zero => b.reset_pb().map_err(model_err)?,
            PbReset::Trial(t) => {
                if b.model().pb_table().get(t).is_none() {
                    let known = b.model().pb_table().names.join(", ");
                    return Err(BrainError::UnknownTrial { name: t.clone(), known });
                }
                b.reset_pb_to_trial(t).map_err(model_err)?
            }
        }
        if let Some(u) = b.updater_mut() {
            u.clear_buffer();
        }
        self.updates = 0;
        self.fit = (None, None);
        self.p_source = "reset".into();
        self.dirty = true;
        if let Err(e) = self.persist_p() {
            tracing::warn!("storing p: {e}");
        }
        Ok(self.brain()?.p())
    }

    fn trained_pbs(&self) -> Vec<TrainedPb> {
        let Some((_, b)) = &self.active else { return vec![] };
        let table = b.model().pb_table();
        table
            .names
            .iter()
            .zip(&table.values)
            .filter(|(_, v)| !v.is_empty())
            .map(|(n, v)| TrainedPb {
                trial: n.clone(),
                labels: self.trials.iter().find(|t| &t.name == n).map(|t| t.labels.clone()).unwrap_or_default(),
                p: v.clone(),
            })
            .collect()
    }

    fn start_trial(&mut self, spec: &TrialSpec) -> Result<(), BrainError> {
        if let Some(r) = &self.recording {
            return Err(BrainError::TrialInProgress(r.name.clone()));
        }
        if !valid_model_name(&spec.name) {
            return Err(BrainError::Invalid(format!(
                "trial name '{}' must be 1–64 letters, digits, '-', '_' or '.'",
                spec.name
            )));
        }
        if self.store.trial(&spec.name).is_some() {
            return Err(BrainError::TrialExists(spec.name.clone()));
        }
        self.store.create_trial(&spec.name, &labels_to_strings(&spec.labels)).map_err(store_err)?;
        self.aborted = None;
        self.recording = Some(TrialInfo {
            name: spec.name.clone(),
            labels: spec.labels.clone(),
            samples: 0,
            seconds: 0.0,
            recording: true,
        });
        self.trials.push(self.recording.clone().expect("just set"));
        Ok(())
    }

    fn record_sample(&mut self, sample: &CollectedSample) -> Result<(), BrainError> {
        let name = self.recording.as_ref().ok_or(BrainError::NoTrial)?.name.clone();
        let s = self.to_store_sample(sample);
        if let Err(e) = self.store.append(&name, &s) {
            let why = format!("recording trial {name} failed and it was closed: {}", storage_detail(&e, &self.dir));
            self.abort_recording(&name, why.clone());
            return Err(BrainError::Storage(why));
        }
        let t = self.store.trial(&name).expect("trial exists");
        let i = info(t, true);
        if let Some(slot) = self.trials.iter_mut().find(|t| t.name == name) {
            *slot = i.clone();
        }
        self.recording = Some(i);
        Ok(())
    }

    fn finish_trial(&mut self) -> Result<TrialInfo, BrainError> {
        let Some(r) = self.recording.take() else {
            return Err(match self.aborted.take() {
                Some(why) => BrainError::Storage(why),
                None => BrainError::NoTrial,
            });
        };
        if let Err(e) = self.store.finish_trial(&r.name) {
            let why = format!("finishing trial {} failed and it was closed: {}", r.name, storage_detail(&e, &self.dir));
            self.abort_recording(&r.name, why.clone());
            self.aborted = None;
            return Err(BrainError::Storage(why));
        }
        let t = self.store.trial(&r.name).expect("trial exists");
        let i = info(t, false);
        if let Some(slot) = self.trials.iter_mut().find(|t| t.name == r.name) {
            *slot = i.clone();
        }
        Ok(i)
    }

    fn trials(&self) -> Vec<TrialInfo> {
        self.trials.clone()
    }

    fn prepare_training(&mut self, req: &TrainRequest) -> Result<TrainingRun, BrainError> {
        if !valid_model_name(&req.name) {
            return Err(BrainError::Invalid(format!(
                "model name '{}' must be 1–64 letters, digits, '-', '_' or '.'",
                req.name
            )));
        }
        let names: Vec<&str> = if req.trials.is_empty() {
            self.trials.iter().filter(|t| !t.recording).map(|t| t.name.as_str()).collect()
        } else {
            req.trials.iter().map(String::as_str).collect()
        };
        for n in &names {
            if !self.trials.iter().any(|t| t.name == *n) {
                let known = self.trials.iter().map(|t| t.name.clone()).collect::<Vec<_>>().join(", ");
                return Err(BrainError::UnknownTrial { name: n.to_string(), known });
            }
        }
        let data = self.store.select(&names).map_err(store_err)?;
        if data.len() < 10 {
            return Err(BrainError::Invalid(format!(
                "training needs recorded samples; the chosen trials hold {} (record trials with POST /api/v1/trials)",
                data.len()
            )));
        }
        let mut cfg = self.cfg.train.clone();
        if let Some(e) = req.epochs {
            cfg.max_epochs = e as usize;
        }
        let trials: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        let (name, path) = (req.name.clone(), self.checkpoint(&req.name));
        let threads = self.cfg.threads;
        Ok(Box::new(move |progress: crate::service::brain::Progress<'_>| {
            // A new thread starts with libtorch's default thread count.
            tch::set_num_threads(threads);
            let (trained, final_loss) = train_reporting(&data, &cfg, progress)?;
            trained.model.save(&path).map_err(model_err)?;
            Ok(TrainOutcome { name, trials, final_loss, duration_s: trained.elapsed.as_secs_f64() })
        }))
    }

    fn prepare_candidate(&mut self, req: &CandidateRequest) -> Result<CandidateRun, BrainError> {
        if !valid_model_name(&req.name) || self.checkpoint(&req.name).exists() {
            return Err(BrainError::Invalid(format!("candidate name '{}' is not free", req.name)));
        }
        let (active, b) = self.active.as_ref().ok_or(BrainError::NoModel)?;
        let (active, online_p) = (active.clone(), b.p());
        let active_path = self.checkpoint(&active);
        let names: Vec<&str> = self.trials.iter().filter(|t| !t.recording).map(|t| t.name.as_str()).collect();
        let recorded = self.store.select(&names).map_err(store_err)?;
        let mut cfg = self.cfg.train.clone();
        if let Some(e) = req.epochs {
            cfg.max_epochs = e as usize;
        }
        let (req, path) = (req.clone(), self.candidate_path(&req.name));
        Ok(Box::new(move |progress: crate::service::brain::Progress<'_>| {
            tch::set_num_threads(req.threads.max(1));
            let (live, _) = Store::open(&req.live_dir)
                .map_err(|e| BrainError::Invalid(format!("no live data to learn from ({e})")))?;
            let (mut data, held) = split_live(&live, &recorded, req.holdout_fraction, req.min_trial_samples)?;
            let live_trials: Vec<String> = held.iter().map(|(n, _)| n.clone()).collect();
            let live_trained: usize = data.trials[recorded.trials.len()..].iter().map(|t| t.samples.len()).sum();
            data.n_v = recorded.n_v;
            let (trained, final_loss) = train_reporting(&data, &cfg, progress)?;
            let candidate = trained.model;
            let current = Spnpb::load(&active_path).map_err(model_err)?;
            let gate = gate_figures(&current, &active, &online_p, &candidate, &recorded, &held, cfg.val_fraction)
                .map_err(model_err)?;
            candidate.save(&path).map_err(model_err)?;
            let trials = data.trials.iter().map(|t| t.name.clone()).collect();
            Ok(CandidateOutcome {
                train: TrainOutcome {
                    name: req.name.clone(),
                    trials,
                    final_loss,
                    duration_s: trained.elapsed.as_secs_f64(),
                },
                gate: GateFigures { live_trials, live_trained, ..gate },
            })
        }))
    }

    fn adopt_candidate(&mut self, name: &str) -> Result<(), BrainError> {
        let from = self.candidate_path(name);
        if !valid_model_name(name) || !from.exists() {
            return Err(BrainError::UnknownModel { name: name.into(), known: self.models.join(", ") });
        }
        let to = self.checkpoint(name);
        std::fs::rename(&from, &to)
            .and_then(|()| std::fs::File::open(&self.dir)?.sync_all())
            .map_err(|e| BrainError::Storage(format!("adopting candidate {name}: {e}")))?;
        self.models = list_models(&self.dir);
        Ok(())
    }

    fn delete_model(&mut self, name: &str) -> Result<(), BrainError> {
        if !valid_model_name(name) {
            return Err(BrainError::UnknownModel { name: name.into(), known: self.models.join(", ") });
        }
        if self.model_name().as_deref() == Some(name) {
            return Err(BrainError::Invalid(format!("model '{name}' is active; activate another one first")));
        }
        let mut removed = false;
        for p in [self.candidate_path(name), self.checkpoint(name), self.pb_file(name)] {
            match std::fs::remove_file(&p) {
                Ok(()) => removed = true,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(BrainError::Storage(format!("deleting {}: {e}", p.display()))),
            }
        }
        self.models = list_models(&self.dir);
        if removed {
            Ok(())
        } else {
            Err(BrainError::UnknownModel { name: name.into(), known: self.models.join(", ") })
        }
    }

    fn trained(&mut self, _model: &TrainOutcome) -> Result<(), BrainError> {
        self.models = list_models(&self.dir);
        Ok(())
    }

    fn discard_trial(&mut self, name: &str, reason: &str) -> Result<(), BrainError> {
        if self.recording.as_ref().is_some_and(|r| r.name == name) {
            return Err(BrainError::TrialInProgress(name.into()));
        }
        let to = self.store.quarantine_trial(name, reason).map_err(|e| match e {
            StoreError::NoSuchTrial(_) => BrainError::UnknownTrial {
                name: name.into(),
                known: self.trials.iter().map(|t| t.name.clone()).collect::<Vec<_>>().join(", "),
            },
            other => store_err(other),
        })?;
        self.trials.retain(|t| t.name != name);
        self.quarantined.push(Quarantined { path: to, reason: reason.into() });
        Ok(())
    }

    fn quarantined(&self) -> Vec<String> {
        self.quarantined.iter().map(|q| format!("{}: {}", q.path.display(), q.reason)).collect()
    }

    fn flush(&mut self) -> Result<(), BrainError> {
        // Every append is already fsynced; finish an open trial so that it is listed as done.
        if self.recording.is_some() {
            self.finish_trial()?;
        }
        // p is stored whatever it is, so that the next start resumes from it.
        self.persist_p()
    }
}

/// The calibration of closed-loop confirmation. For an instruction q, the scores q·v of
/// the recorded views (random motion through the room: most of them do not show what q
/// names) form a large "not shown" mode and a tail of views that show it. They are fitted
/// with two Gaussians: the "not shown" one is started from the median and the spread
/// below it (which views of the named thing rarely reach), the "shown" one from the views
/// more than 3 of those spreads above; a few EM steps refine both. A view's confidence is
/// the posterior probability of the "shown" component at its score (kept non-decreasing in
/// the score above that component's mean). Without any such views in the data the "shown"
/// component is a prior: 6 spreads above the median, 2 wide, 2 % of views.
pub struct Calibration {
    stamp: Vec<(String, usize)>,
    /// The recorded views' embeddings [N, n_v] (at most `MAX_CALIBRATION_VIEWS`, evenly
    /// spaced through the trials).
    views: tch::Tensor,
    n: usize,
    /// Fitted mixtures of recent instructions.
    fits: Vec<(Vec<u32>, Mixture)>,
}

/// Views the calibration keeps at most.
const MAX_CALIBRATION_VIEWS: usize = 12_000;

/// A two-component Gaussian mixture over scores.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mixture {
    pub m0: f64,
    pub s0: f64,
    pub m1: f64,
    pub s1: f64,
    pub pi1: f64,
}

fn normal_pdf(x: f64, m: f64, s: f64) -> f64 {
    (-0.5 * ((x - m) / s).powi(2)).exp() / s
}

impl Mixture {
    /// Fits the mixture to scores `s` (see [`Calibration`]).
    pub fn fit(s: &[f64]) -> Mixture {
        let mut v = s.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len().max(1) as f64;
        let m0 = v.get(v.len() / 2).copied().unwrap_or(0.0);
        let below: Vec<f64> = v.iter().filter(|x| **x < m0).map(|x| (x - m0).powi(2)).collect();
        let s0 = (below.iter().sum::<f64>() / below.len().max(1) as f64).sqrt().max(1e-6);
        let tail: Vec<f64> = v.iter().copied().filter(|x| (x - m0) / s0 > 3.0).collect();
        let mut mix = if tail.len() >= 5 {
            let m1 = tail.iter().sum::<f64>() / tail.len() as f64;
            let s1 = (tail.iter().map(|x| (x - m1).powi(2)).sum::<f64>() / tail.len() as f64).sqrt();
            Mixture { m0, s0, m1, s1: s1.max(0.5 * s0), pi1: (tail.len() as f64 / n).clamp(0.005, 0.5) }
        } else {
            return Mixture { m0, s0, m1: m0 + 6.0 * s0, s1: 2.0 * s0, pi1: 0.02 };
        };
        let floor = 0.25 * s0;
        for _ in 0..20 {
            let (mut w1, mut a0, mut a1, mut b0, mut b1) = (0.0, 0.0, 0.0, 0.0, 0.0);
            let r: Vec<f64> = v.iter().map(|&x| mix.posterior_raw(x)).collect();
            for (&x, &ri) in v.iter().zip(&r) {
                w1 += ri;
                a1 += ri * x;
                a0 += (1.0 - ri) * x;
            }
            let w0 = n - w1;
            if w1 < 1.0 || w0 < 1.0 {
                break;
            }
            let (m0, m1) = (a0 / w0, a1 / w1);
            for (&x, &ri) in v.iter().zip(&r) {
                b1 += ri * (x - m1).powi(2);
                b0 += (1.0 - ri) * (x - m0).powi(2);
            }
            if m1 <= m0 {
                break;
            }
            mix = Mixture {
                m0,
                s0: (b0 / w0).sqrt().max(floor),
                m1,
                s1: (b1 / w1).sqrt().max(floor),
                pi1: (w1 / n).clamp(0.005, 0.6),
            };
        }
        mix
    }

    fn posterior_raw(&self, x: f64) -> f64 {
        let a = self.pi1 * normal_pdf(x, self.m1, self.s1);
        let b = (1.0 - self.pi1) * normal_pdf(x, self.m0, self.s0);
        if a + b > 0.0 {
            a / (a + b)
        } else if x > self.m1 {
            1.0
        } else {
            0.0
        }
    }

    /// Probability that a view with score `x` shows what was asked for.
    pub fn confidence(&self, x: f64) -> f64 {
        let p = self.posterior_raw(x);
        if x > self.m1 {
            p.max(self.posterior_raw(self.m1))
        } else {
            p
        }
    }
}

impl Calibration {
    fn new(store: &Store, stamp: Vec<(String, usize)>) -> Calibration {
        let total: usize = stamp.iter().map(|(_, n)| n).sum();
        let stride = total.div_ceil(MAX_CALIBRATION_VIEWS).max(1);
        let mut flat = Vec::new();
        let mut n = 0;
        let mut dim = 0;
        for (name, _) in &stamp {
            let Some(t) = store.trial(name) else { continue };
            for s in t.samples.iter().step_by(stride) {
                if dim == 0 {
                    dim = s.v.len();
                }
                if s.v.len() == dim && dim > 0 {
                    flat.extend_from_slice(&s.v);
                    n += 1;
                }
            }
        }
        let views = if n > 0 {
            tch::Tensor::from_slice(&flat).view([n as i64, dim as i64])
        } else {
            tch::Tensor::zeros([0, 1], (tch::Kind::Float, tch::Device::Cpu))
        };
        Calibration { stamp, views, n, fits: Vec::new() }
    }

    fn mixture(&mut self, q: &[f32]) -> Mixture {
        let key: Vec<u32> = q.iter().map(|x| x.to_bits()).collect();
        if let Some((_, m)) = self.fits.iter().find(|(k, _)| *k == key) {
            return *m;
        }
        let mix = if self.n == 0 || self.views.size()[1] as usize != q.len() {
            // No recorded views: nothing to calibrate against but the score's own scale.
            Mixture { m0: 0.0, s0: 0.05, m1: 0.3, s1: 0.1, pi1: 0.02 }
        } else {
            let _g = tch::no_grad_guard();
            let scores: Vec<f32> = Vec::try_from(self.views.mv(&tch::Tensor::from_slice(q))).expect("float scores");
            Mixture::fit(&scores.iter().map(|&x| f64::from(x)).collect::<Vec<_>>())
        };
        if self.fits.len() >= 64 {
            self.fits.remove(0);
        }
        self.fits.push((key, mix));
        mix
    }

    fn confirm(&mut self, q: &[f32], v: &[f32]) -> Confirmation {
        let norm = |x: &[f32]| x.iter().map(|a| f64::from(*a).powi(2)).sum::<f64>().sqrt().max(1e-12);
        let (nq, nv) = (norm(q), norm(v));
        let qn: Vec<f32> = q.iter().map(|x| (f64::from(*x) / nq) as f32).collect();
        let score = q.iter().zip(v).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum::<f64>() / (nq * nv);
        let mix = self.mixture(&qn);
        let confidence = mix.confidence(score);
        Confirmation { score, confidence, found: confidence >= 0.5, z: (score - mix.m0) / mix.s0, views: self.n }
    }
}
