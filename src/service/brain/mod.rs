//! The brain: the one thread that owns the SPNPB model (tch tensors are `Send` but not
//! `Sync`, so one thread owns them) and the dataset store it trains from.
//!
//! The service talks to it only through the [`Brain`] trait, on its own thread, through
//! a [`BrainHandle`]. Read-mostly state (current p, trajectory, trained p_k, trials, model
//! names) is republished after every call as a [`BrainView`], so that reads never wait for
//! a long call such as training.
//!
//! The product's brain (`spnpb::SpnpbBrain`) is built in [`crate::service::build_parts_on`];
//! this module does not know it.

// Around the brain: the first start (`bootstrap`), the live data (`live`), the model
// versions (`models`), guarded retraining (`retrain`), the room sensor (`room`), the
// product's brain (`spnpb`) and training jobs (`training`).
pub mod bootstrap;
pub mod live;
pub mod models;
pub mod retrain;
pub mod room;
pub mod spnpb;
pub mod training;

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

use serde::{Deserialize, Serialize};
use tokio::sync::{oneshot, watch};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;

/// Errors the brain reports.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum BrainError {
    /// No model is loaded: train one (`POST /train`) or activate one.
    #[error(
        "no model is active; train one (POST /api/v1/train) or activate one (POST /api/v1/models/{{name}}/activate)"
    )]
    NoModel,
    /// No model yet, and one is on its way (the first start's training): the message says
    /// how far it is.
    #[error("{0}")]
    NotReady(String),
    #[error("unknown model '{name}'; known models: {known}")]
    UnknownModel { name: String, known: String },
    /// The checkpoint does not load (truncated, damaged); it was moved to quarantine.
    #[error("model '{name}' is damaged and cannot be used: {detail}; intact models: {known}")]
    DamagedModel { name: String, detail: String, known: String },
    #[error("unknown trial '{name}'; recorded trials: {known}")]
    UnknownTrial { name: String, known: String },
    #[error("a trial named '{0}' exists already; choose another name")]
    TrialExists(String),
    #[error("trial '{0}' is being recorded; wait for it to finish")]
    TrialInProgress(String),
    #[error("no trial is being recorded")]
    NoTrial,
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error("training was cancelled")]
    Cancelled,
    /// The brain cannot work in this build or setup (the message says why).
    #[error("{0}")]
    Unavailable(String),
    #[error("the model failed: {0}")]
    Failed(String),
    /// Writing the dataset store or a checkpoint failed (e.g. a full disk).
    #[error("{0}")]
    Storage(String),
}

/// One sample of the collector: what was commanded, what the joints and the camera
/// measured, at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectedSample {
    /// Seconds since the service started.
    pub t: f64,
    /// Commanded target of joints 1–4 (the control input u), deg.
    pub u: [f64; N_CONTROLLED],
    /// Measured angles of joints 1–4, deg.
    pub theta: [f64; N_CONTROLLED],
    /// Gravity-compensation torques of joints 1–4 at the measured angles (N·m), from the
    /// arm's nominal geometric model.
    pub tau: [f64; N_CONTROLLED],
    /// Image embedding of the frame (L2-normalized).
    pub v: Vec<f32>,
}

/// Time the brain spent on a view plan.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
pub struct PlanTimings {
    /// Optimizing u for the instruction, ms.
    pub optimization_ms: f64,
}

/// The brain's answer to "where should the camera look for q?".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewPlan {
    /// Joints 1–4, deg, within the limits the brain was built with.
    pub u: [f64; N_CONTROLLED],
    /// Predicted score q·v̂ at u.
    pub score: f64,
    /// Predicted standard deviation of the score (from the network's variance output).
    pub sigma: f64,
    /// Final control loss L_control at u.
    pub loss: f64,
    /// The parametric bias p the plan used.
    pub p: Vec<f32>,
    /// Which optimization ran (e.g. "best of 30000 + 2 line-search epochs").
    pub method: String,
    /// Whether the candidates' activations for `p` were already computed (p unchanged
    /// since the last plan): the cheap case of the view controller.
    pub cached: bool,
    /// When planned under a room hypothesis: the training trial whose p_k it assumed.
    pub hypothesis: Option<String>,
    pub timings: PlanTimings,
}

/// A new parametric bias from the online updater.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PbUpdate {
    pub p: Vec<f32>,
    /// Loss over the buffer after the update.
    pub loss: f64,
    /// Samples in the buffer the update used.
    pub samples: usize,
    /// Whether the step was kept (a step that does not lower the loss is not).
    pub accepted: bool,
    /// Time the update took, ms.
    pub duration_ms: f64,
}

/// A jump of p to a trained p_k: the newest samples were explained clearly better by it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PbJump {
    /// The training trial whose p_k it is.
    pub trial: String,
    pub p: Vec<f32>,
    /// Mean NLL of the newest samples at the previous p and at p_k.
    pub loss_before: f64,
    pub loss_after: f64,
}

/// What the PB updater did with one sample.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PbStep {
    pub jump: Option<PbJump>,
    pub update: Option<PbUpdate>,
}

/// How well a view seen shows what an instruction asks for, against a calibration: the
/// scores of the instruction against the views of the recorded trials, most of which do
/// not show it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Confirmation {
    /// Similarity q·v of the instruction and the view seen.
    pub score: f64,
    /// Estimated probability that the view shows what was asked for (see
    /// `brain::spnpb::Calibration`).
    pub confidence: f64,
    /// `confidence` ≥ 0.5.
    pub found: bool,
    /// How far above the typical view's score, in that spread's units.
    pub z: f64,
    /// Recorded views the calibration used.
    pub views: usize,
}

/// The online parametric bias: the current p, where it has been, the buffer behind it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
pub struct PbState {
    pub p: Vec<f32>,
    /// Past values of p, oldest first (bounded by the brain).
    pub trajectory: Vec<Vec<f32>>,
    /// Samples in the PB updater's ring buffer.
    pub buffer_len: usize,
    /// Size of the ring buffer (the paper's N_max = 200).
    pub buffer_capacity: usize,
    /// Distinct commanded poses among the buffered samples.
    pub buffer_poses: usize,
    /// Updates kept since the last reset.
    pub updates: u64,
    /// Where p came from: "default" (p = 0, nothing stored), "restored" (stored with the
    /// model), "reset", "evidence:<trial>" (jumped to a trained p_k) or "update".
    pub source: String,
    /// Room familiarity: the mean NLL of the buffer at the online p (the last update's).
    pub familiarity: Option<f64>,
    /// The trained state whose p_k explains the buffer best, and its mean NLL there.
    pub best_trained: Option<String>,
    pub best_trained_nll: Option<f64>,
    /// The active model's novelty threshold (see [`Novelty`]).
    pub novelty: Option<Novelty>,
}

/// When a room counts as new to a model, calibrated on its training data at activation:
/// the mean NLL at p_k of each trained trial's held-out part (its last `val_fraction` in
/// time, which training never fitted), in windows of [`Novelty::WINDOW`] samples. The
/// buffer's mean over n samples varies less than a window's: the threshold for a buffer
/// of n samples is the windows' mean plus 3 standard deviations of a mean of n samples,
/// `mean + 3·sd·√(WINDOW / n)` (as if the samples were independent); `threshold` is that
/// of a full buffer (`n_max`). The room is unfamiliar when even the better of the online p
/// and the best trained p_k explains the buffer worse than that.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Novelty {
    pub threshold: f64,
    /// Mean and standard deviation of the held-out windows' NLL.
    pub mean: f64,
    pub sd: f64,
    pub windows: usize,
}

impl Novelty {
    /// Samples per calibration window.
    pub const WINDOW: usize = 20;

    /// The threshold of window NLLs `values` for a buffer of `n_max` samples (None for
    /// fewer than 3 windows).
    pub fn of(values: &[f64], n_max: usize) -> Option<Novelty> {
        let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.len() < 3 {
            return None;
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let mut n = Novelty { threshold: 0.0, mean, sd, windows: v.len() };
        n.threshold = n.threshold_for(n_max);
        Some(n)
    }

    /// The threshold for a buffer of `samples` samples.
    pub fn threshold_for(&self, samples: usize) -> f64 {
        self.mean + 3.0 * self.sd * (Self::WINDOW as f64 / samples.max(Self::WINDOW) as f64).sqrt()
    }
}

/// What `reset_pb` resets p to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum PbReset {
    /// p = 0, the paper's starting point.
    Zero,
    /// p = p_k of a trial the active model was trained on.
    Trial(String),
}

/// One trial's trained parametric bias p_k.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrainedPb {
    pub trial: String,
    pub labels: BTreeMap<String, String>,
    pub p: Vec<f32>,
}

/// A trial to record: random motion under one condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialSpec {
    pub name: String,
    /// Free-form labels (e.g. env = E0, body = B1). Training never sees them; they name
    /// the p_k in plots.
    pub labels: BTreeMap<String, String>,
    /// Planned length, seconds.
    pub seconds: f64,
    /// Sampling rate, Hz.
    pub hz: f64,
}

/// A recorded (or recording) trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrialInfo {
    pub name: String,
    pub labels: BTreeMap<String, String>,
    pub samples: usize,
    /// Time span the samples cover, seconds.
    pub seconds: f64,
    /// Whether it is still being recorded.
    pub recording: bool,
}

/// A training run: a new model from recorded trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRequest {
    /// Name of the new model.
    pub name: String,
    /// Trials to train on; all recorded trials when empty.
    pub trials: Vec<String>,
    /// Epochs; the brain's default when unset.
    pub epochs: Option<u32>,
}

/// Progress of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrainProgress {
    pub epoch: u32,
    pub epochs: u32,
    pub loss: f64,
}

/// The outcome of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrainOutcome {
    pub name: String,
    pub trials: Vec<String>,
    pub final_loss: f64,
    pub duration_s: f64,
}

/// A guarded retraining run (`service::brain::retrain`): a candidate trained on every recorded
/// trial and the live trials' earlier parts, then measured beside the active model.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateRequest {
    /// Name of the candidate model.
    pub name: String,
    /// The live store (`service::brain::live`).
    pub live_dir: std::path::PathBuf,
    /// Share of every live trial, its last samples in time, held out for the gate.
    pub holdout_fraction: f64,
    /// Live trials with fewer samples are left out.
    pub min_trial_samples: usize,
    /// Epochs; the brain's default when unset.
    pub epochs: Option<u32>,
    /// Torch threads of the run.
    pub threads: i32,
}

/// How well one model explains one held-out set (`spnpb::gate`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HeldOutFit {
    /// Ranking error of the predicted views (0: each view's own prediction is the most
    /// like it; 0.5: chance), what the gate decides on.
    pub rank_error: f64,
    /// Mean squared error of the predicted image embedding, per sample.
    pub mse: f64,
    /// Share of the set's variance explained, 1 − SSE/SST.
    pub explained: f64,
    pub samples: usize,
}

impl HeldOutFit {
    pub fn of(e: &crate::spnpb::gate::Errors) -> HeldOutFit {
        HeldOutFit { rank_error: e.rank_error(), mse: e.mse(), explained: e.explained(), samples: e.n }
    }
}

/// The figures the gate decides on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GateFigures {
    /// The model the candidate is measured against.
    pub active: String,
    /// On the live trials' held-out last parts: the active model (at the best of its trained
    /// p_k and its online p) and the candidate (at the best of its p_k).
    pub live_active: HeldOutFit,
    pub live_candidate: HeldOutFit,
    /// On the recorded trials' held-out last parts (`spnpb.train.val_fraction`), each at
    /// its own trial's p_k.
    pub recorded_active: HeldOutFit,
    pub recorded_candidate: HeldOutFit,
    /// The live trials trained on, and their samples trained on.
    pub live_trials: Vec<String>,
    pub live_trained: usize,
    /// The candidate's trained p_k that explains the newest live trial's held-out part
    /// best: the room as it is now, where p goes when the candidate is promoted.
    pub room_now: Option<String>,
    /// Standard error of the live ranking error's gain (active − candidate), from the
    /// held-out live samples' paired differences; `None` when it could not be measured
    /// (cards written before it was).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_gain_se: Option<f64>,
}

/// A candidate trained and measured; its checkpoint waits beside the models until it is
/// adopted ([`Brain::adopt_candidate`]) or deleted ([`Brain::delete_model`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateOutcome {
    pub train: TrainOutcome,
    pub gate: GateFigures,
}

/// A candidate's run, prepared by [`Brain::prepare_candidate`], for a thread of its own.
pub type CandidateRun = Box<dyn FnOnce(Progress<'_>) -> Result<CandidateOutcome, BrainError> + Send>;

/// The operations the service needs from SPNPB, its PB updater, view controller and
/// dataset store. Calls block (tch work, disk I/O); the service makes them only on the
/// brain thread.
pub trait Brain: Send {
    /// Name of the active model, `None` when none is loaded.
    fn model_name(&self) -> Option<String>;
    /// Names of the models that can be activated.
    fn models(&self) -> Vec<String>;
    /// Loads a model by name and makes it the active one (p restarts at 0).
    fn activate(&mut self, name: &str) -> Result<(), BrainError>;
    /// Plans a view for a text embedding `q` with the current p, away from the views
    /// `exclude` already tried for it (see `control.attempt_separation_deg`). With
    /// `hypotheses` (a further attempt of a look; the room hypotheses tried so far), the
    /// plan may assume another trained p_k instead, when the newest samples favour it: the
    /// room may have changed since p was last right.
    fn plan_view(
        &mut self,
        q: &[f32],
        exclude: &[[f64; N_CONTROLLED]],
        hypotheses: Option<&[String]>,
    ) -> Result<ViewPlan, BrainError>;
    /// A view planned under room hypothesis `trial` showed what was asked for: p becomes
    /// that p_k and the samples older than `since_t` (the look's start) are dropped.
    fn adopt_hypothesis(&mut self, trial: &str, since_t: f64) -> Result<PbJump, BrainError>;
    /// Pushes a sample into the PB updater's buffer (200 samples) and runs the evidence
    /// rule and an update when one is due.
    fn push_sample(&mut self, sample: &CollectedSample) -> Result<PbStep, BrainError>;
    /// Sets p to the trained p_k that explains the buffered samples best (the estimate of
    /// p after a short exploration at a start with no p stored). `None`: nothing buffered,
    /// or a model without PB.
    fn estimate_pb(&mut self) -> Result<Option<PbJump>, BrainError>;
    /// Scores the image embedding `v` of a view seen against the instruction `q`.
    fn confirm(&mut self, q: &[f32], v: &[f32]) -> Result<Confirmation, BrainError>;
    /// The score q·v̂ the model predicts at each of the views `u` (joints 1–4) with the
    /// current p: how the search orders its views (`service::motion::search`). Empty: no
    /// prediction (the search keeps the coverage's order).
    fn score_views(&mut self, _q: &[f32], _u: &[[f64; N_CONTROLLED]]) -> Result<Vec<f64>, BrainError> {
        Ok(Vec::new())
    }
    /// The current p, its trajectory and the buffer's fill.
    fn pb(&self) -> PbState;
    /// Resets p (and empties the buffer); returns the new p.
    fn reset_pb(&mut self, to: &PbReset) -> Result<Vec<f32>, BrainError>;
    /// The active model's trained p_k, one per training trial.
    fn trained_pbs(&self) -> Vec<TrainedPb>;
    /// Starts recording a trial; samples follow through [`Brain::record_sample`].
    fn start_trial(&mut self, spec: &TrialSpec) -> Result<(), BrainError>;
    /// Appends a sample to the trial being recorded.
    fn record_sample(&mut self, sample: &CollectedSample) -> Result<(), BrainError>;
    /// Ends the trial being recorded and writes it to the store.
    fn finish_trial(&mut self) -> Result<TrialInfo, BrainError>;
    /// Every recorded trial.
    fn trials(&self) -> Vec<TrialInfo>;
    /// Prepares a training run from recorded trials: checks the request and copies the
    /// data out. The run itself goes on another thread, beside the active model.
    fn prepare_training(&mut self, req: &TrainRequest) -> Result<TrainingRun, BrainError>;
    /// Takes note of a model a training run wrote.
    fn trained(&mut self, model: &TrainOutcome) -> Result<(), BrainError>;
    /// Writes anything pending to disk (called at shutdown).
    fn flush(&mut self) -> Result<(), BrainError>;
    /// Moves a recorded trial out of use (the product keeps it in a quarantine folder),
    /// e.g. a first-start trial shorter than asked, before it is recorded again.
    fn discard_trial(&mut self, name: &str, _reason: &str) -> Result<(), BrainError> {
        Err(BrainError::Unavailable(format!("this brain cannot discard trial '{name}'")))
    }
    /// Prepares a guarded retraining run ([`CandidateRequest`]); like
    /// [`Brain::prepare_training`], the run goes on another thread.
    fn prepare_candidate(&mut self, req: &CandidateRequest) -> Result<CandidateRun, BrainError> {
        Err(BrainError::Unavailable(format!("this brain cannot train candidate '{}'", req.name)))
    }
    /// Makes a candidate a model that can be activated (its checkpoint moves into place).
    fn adopt_candidate(&mut self, name: &str) -> Result<(), BrainError> {
        Err(BrainError::Unavailable(format!("this brain cannot adopt candidate '{name}'")))
    }
    /// Deletes a model's checkpoint, or a candidate's; never the active model's.
    fn delete_model(&mut self, name: &str) -> Result<(), BrainError> {
        Err(BrainError::Unavailable(format!("this brain cannot delete model '{name}'")))
    }
    /// What was moved to quarantine (damaged trials and checkpoints), one line each.
    fn quarantined(&self) -> Vec<String> {
        vec![]
    }
}

/// Progress callback of a training run; `Break` stops it with [`BrainError::Cancelled`].
pub type Progress<'a> = &'a mut dyn FnMut(&TrainProgress) -> ControlFlow<()>;

/// A training run prepared by [`Brain::prepare_training`]: it owns its data and writes the
/// new checkpoint itself, so it runs on a thread of its own.
pub type TrainingRun = Box<dyn FnOnce(Progress<'_>) -> Result<TrainOutcome, BrainError> + Send>;

/// What the rest of the service can read about the brain without waiting for it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BrainView {
    pub model: Option<String>,
    pub models: Vec<String>,
    pub pb: PbState,
    pub trained: Vec<TrainedPb>,
    pub trials: Vec<TrialInfo>,
    /// What the brain moved to quarantine ([`Brain::quarantined`]), oldest first.
    pub quarantined: Vec<String>,
}

impl BrainView {
    fn of(b: &dyn Brain) -> BrainView {
        BrainView {
            model: b.model_name(),
            models: b.models(),
            pb: b.pb(),
            trained: b.trained_pbs(),
            trials: b.trials(),
            quarantined: b.quarantined(),
        }
    }
}

/// A call for the brain thread: it runs on the brain and returns the delivery of its
/// reply, which the thread makes after republishing the [`BrainView`] (so a caller that has
/// its answer never reads an older view).
type BrainJob = Box<dyn FnOnce(&mut dyn Brain) -> Box<dyn FnOnce() + Send> + Send>;

/// Why a call could not reach the brain.
#[derive(Debug, Clone, thiserror::Error)]
pub enum BrainCallError {
    #[error("the brain is busy ({0}); try again shortly")]
    Busy(String),
    #[error("the brain has stopped")]
    Stopped,
}

/// Cheap, cloneable handle to the brain thread.
#[derive(Clone)]
pub struct BrainHandle {
    tx: mpsc::SyncSender<BrainJob>,
    timing: crate::service::timing::Timing,
    view: watch::Receiver<BrainView>,
    training: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
}

/// Calls waiting for the brain beyond this answer "busy" rather than piling up.
const BRAIN_QUEUE: usize = 32;

impl BrainHandle {
    /// Starts the brain thread; it ends at [`BrainHandle::shutdown`] or when every handle
    /// is dropped, and flushes the brain on its way out.
    pub fn spawn(brain: Box<dyn Brain>, timing: crate::service::timing::Timing) -> (BrainHandle, JoinHandle<()>) {
        let (tx, rx) = mpsc::sync_channel::<BrainJob>(BRAIN_QUEUE);
        let (view_tx, view) = watch::channel(BrainView::of(brain.as_ref()));
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = stop.clone();
        let thread = std::thread::Builder::new()
            .name("brain".into())
            .spawn(move || {
                let mut brain = brain;
                while let Ok(job) = rx.recv() {
                    if stopping.load(Ordering::SeqCst) {
                        break;
                    }
                    let deliver = job(brain.as_mut());
                    let v = BrainView::of(brain.as_ref());
                    view_tx.send_if_modified(|old| {
                        let changed = *old != v;
                        *old = v;
                        changed
                    });
                    deliver();
                }
                if let Err(e) = brain.flush() {
                    tracing::error!("flushing the brain at shutdown: {e}");
                }
            })
            .expect("spawning the brain thread");
        (BrainHandle { tx, timing, view, training: Arc::new(AtomicBool::new(false)), stop }, thread)
    }

    /// Tells the brain thread to flush and end after the call it is running; a training
    /// run sees it at its next progress report and stops.
    pub fn shutdown(&self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wakes the thread if it is idle; if the queue is full it wakes on the next job.
        let _ = self.tx.try_send(Box::new(|_| Box::new(|| {})));
    }

    /// Whether [`BrainHandle::shutdown`] was called.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Runs `f` on the brain thread and returns its result.
    pub async fn call<R: Send + 'static>(
        &self,
        f: impl FnOnce(&mut dyn Brain) -> R + Send + 'static,
    ) -> Result<R, BrainCallError> {
        let (tx, rx) = oneshot::channel();
        let job: BrainJob = Box::new(move |b| {
            let r = f(b);
            Box::new(move || {
                let _ = tx.send(r);
            })
        });
        self.tx.try_send(job).map_err(|e| match e {
            mpsc::TrySendError::Full(_) => BrainCallError::Busy(format!("{BRAIN_QUEUE} calls are waiting")),
            mpsc::TrySendError::Disconnected(_) => BrainCallError::Stopped,
        })?;
        self.timing.reply(rx).await.ok_or(BrainCallError::Stopped)
    }

    /// Trains a new model on a thread of its own, beside the active model: looks, samples
    /// and trials go on meanwhile. Only one training runs at a time.
    pub async fn train(
        &self,
        req: TrainRequest,
        progress: impl FnMut(&TrainProgress) -> ControlFlow<()> + Send + 'static,
    ) -> Result<Result<TrainOutcome, BrainError>, BrainCallError> {
        if self.training.swap(true, Ordering::SeqCst) {
            return Err(BrainCallError::Busy("a model is being trained already".into()));
        }
        let r = self.train_beside(req, progress).await;
        self.training.store(false, Ordering::SeqCst);
        r
    }

    async fn train_beside(
        &self,
        req: TrainRequest,
        progress: impl FnMut(&TrainProgress) -> ControlFlow<()> + Send + 'static,
    ) -> Result<Result<TrainOutcome, BrainError>, BrainCallError> {
        let trained = match self.run_beside(move |b| b.prepare_training(&req), progress).await? {
            Ok(m) => m,
            Err(e) => return Ok(Err(e)),
        };
        let m = trained.clone();
        Ok(self.call(move |b| b.trained(&m)).await?.map(|()| trained))
    }

    /// Trains and measures a candidate ([`CandidateRequest`]) on a thread of its own, at
    /// low priority; one training run at a time, like [`BrainHandle::train`].
    pub async fn train_candidate(
        &self,
        req: CandidateRequest,
        progress: impl FnMut(&TrainProgress) -> ControlFlow<()> + Send + 'static,
    ) -> Result<Result<CandidateOutcome, BrainError>, BrainCallError> {
        if self.training.swap(true, Ordering::SeqCst) {
            return Err(BrainCallError::Busy("a model is being trained already".into()));
        }
        let r = self
            .run_beside(
                move |b| {
                    b.prepare_candidate(&req).map(|run| -> CandidateRun {
                        Box::new(move |p: Progress<'_>| {
                            lower_priority();
                            run(p)
                        })
                    })
                },
                progress,
            )
            .await;
        self.training.store(false, Ordering::SeqCst);
        r
    }

    /// Prepares a run on the brain thread and runs it on a thread of its own.
    async fn run_beside<T: Send + 'static>(
        &self,
        prepare: impl FnOnce(&mut dyn Brain) -> Result<Box<dyn FnOnce(Progress<'_>) -> Result<T, BrainError> + Send>, BrainError>
            + Send
            + 'static,
        mut progress: impl FnMut(&TrainProgress) -> ControlFlow<()> + Send + 'static,
    ) -> Result<Result<T, BrainError>, BrainCallError> {
        let run = match self.call(prepare).await? {
            Ok(run) => run,
            Err(e) => return Ok(Err(e)),
        };
        let (tx, rx) = oneshot::channel();
        let stop = self.stop.clone();
        let spawned = std::thread::Builder::new().name("train".into()).spawn(move || {
            let mut report = |p: &TrainProgress| {
                if stop.load(Ordering::SeqCst) {
                    ControlFlow::Break(())
                } else {
                    progress(p)
                }
            };
            let _ = tx.send(run(&mut report));
        });
        if let Err(e) = spawned {
            return Ok(Err(BrainError::Unavailable(format!("cannot start a training thread: {e}"))));
        }
        Ok(match self.timing.reply(rx).await {
            Some(r) => r,
            None => Err(BrainError::Failed("the training thread ended without an answer".into())),
        })
    }

    /// Whether a training run is going on.
    pub fn is_training(&self) -> bool {
        self.training.load(Ordering::SeqCst)
    }

    /// The brain's state as of its last call.
    pub fn view(&self) -> BrainView {
        self.view.borrow().clone()
    }

    /// Subscribes to changes of the brain's state.
    pub fn watch(&self) -> watch::Receiver<BrainView> {
        self.view.clone()
    }
}

/// Lowers the calling thread's scheduling priority (nice +10 on Linux), so that a
/// background retraining gives way to looks.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority on the calling thread, no pointers.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, tid, 10) != 0 {
            tracing::debug!("could not lower the retraining thread's priority");
        }
    }
}
