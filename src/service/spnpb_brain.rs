//! The product's brain: SPNPB (network, online PB updater, view controller) with its
//! dataset store, behind the service's [`Brain`] trait.
//!
//! Layout under `model.dir`: `<name>.safetensors` checkpoints, `dataset/` (the
//! crash-safe trial store) and `quarantine/` (checkpoints that would not load, moved aside
//! with the reason; the store has its own `dataset/quarantine/`).
//!
//! At start every checkpoint is loaded once: one that fails (truncated, damaged) is moved
//! to quarantine, so that the newest intact one is the newest listed. A trial whose
//! recording fails (a full disk) is closed and moved aside, and the recording job ends
//! with the error; the brain keeps serving.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use super::brain::{
    Brain, BrainError, PbReset, PbState, PbUpdate, PlanTimings, Sample, TrainProgress, TrainRequest, TrainedModel,
    TrainedPb, TrialInfo, TrialSpec, ViewPlan,
};
use crate::arm::JointLimits;
use crate::config::SpnpbConfig;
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
    active: Option<(String, spnpb::Brain)>,
    /// Names of the checkpoints in `dir` (kept, so that reads do no disk I/O).
    models: Vec<String>,
    trials: Vec<TrialInfo>,
    recording: Option<TrialInfo>,
    /// Why the last recording was closed early (a failed write), for `finish_trial`.
    aborted: Option<String>,
    /// What was moved to quarantine since the brain opened.
    quarantined: Vec<Quarantined>,
    updates: u64,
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
        })
    }

    /// What was moved to quarantine since the brain opened (trials and checkpoints).
    pub fn quarantined(&self) -> &[Quarantined] {
        &self.quarantined
    }

    fn to_store_sample(&self, s: &Sample) -> store::Sample {
        store::Sample {
            t: s.t,
            u: s.u.map(|x| x as f32),
            joints: [s.theta[0], s.theta[1], s.theta[2], s.theta[3], self.hold[0], self.hold[1]].map(|x| x as f32),
            tau: s.tau.map(|x| x as f32),
            v: s.v.clone(),
            meta: None,
        }
    }

    fn brain(&mut self) -> Result<&mut spnpb::Brain, BrainError> {
        self.active.as_mut().map(|(_, b)| b).ok_or(BrainError::NoModel)
    }

    fn checkpoint(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.safetensors"))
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
        let model = match Spnpb::load(self.checkpoint(name)) {
            Ok(m) => m,
            Err(e) => {
                let path = self.checkpoint(name);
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
        let brain = spnpb::Brain::new(model, self.cfg.pb.clone(), self.cfg.control.clone(), self.limits.clone())
            .map_err(model_err)?;
        self.active = Some((name.to_string(), brain));
        self.updates = 0;
        Ok(())
    }

    fn plan_view(&mut self, q: &[f32]) -> Result<ViewPlan, BrainError> {
        let b = self.brain()?;
        let p = b.p();
        let r = b.look(q).map_err(|e| match e {
            SpnpbError::Config(m) => BrainError::Invalid(m),
            other => model_err(other),
        })?;
        Ok(ViewPlan {
            u: r.u,
            score: r.score,
            sigma: r.score_std.unwrap_or(f64::NAN),
            loss: r.loss,
            p,
            method: format!("{:?} / reading {:?}{}", r.method, r.reading, if r.cache_hit { " (cached)" } else { "" }),
            timings: PlanTimings { optimization_ms: r.elapsed.as_secs_f64() * 1e3 },
        })
    }

    fn push_sample(&mut self, sample: &Sample) -> Result<Option<PbUpdate>, BrainError> {
        let s = self.to_store_sample(sample);
        let b = self.brain()?;
        let r = b.observe(&s).map_err(model_err)?;
        Ok(r.map(|r| {
            self.updates += 1;
            PbUpdate { p: r.p, loss: r.loss_last, samples: r.n_data, duration_ms: r.elapsed.as_secs_f64() * 1e3 }
        }))
    }

    fn pb(&self) -> PbState {
        let Some((_, b)) = &self.active else { return PbState::default() };
        match b.updater() {
            Some(u) => PbState {
                p: u.p(),
                trajectory: u.trajectory().map(|pt| pt.p.clone()).collect(),
                buffer_len: u.len(),
                buffer_capacity: u.config().n_max,
                updates: self.updates,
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

    fn record_sample(&mut self, sample: &Sample) -> Result<(), BrainError> {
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

    fn train(
        &mut self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
    ) -> Result<TrainedModel, BrainError> {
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
        let epochs = cfg.max_epochs as u32;
        let mut cancelled = false;
        let trained = spnpb::train(&data, &cfg, |r: spnpb::EpochReport| {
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
        trained.model.save(self.checkpoint(&req.name)).map_err(model_err)?;
        self.models = list_models(&self.dir);
        Ok(TrainedModel {
            name: req.name.clone(),
            trials: names.iter().map(|s| s.to_string()).collect(),
            final_loss,
            duration_s: trained.elapsed.as_secs_f64(),
        })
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
        Ok(())
    }
}
