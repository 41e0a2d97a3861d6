//! The motion worker: every request that moves the arm goes through one FIFO queue and
//! runs to its end before the next starts, so motions never interleave.
//!
//! Policy (reported in each `/look` reply's `queue`): a `/look` or `/pose` that arrives
//! while the arm is busy with another look or pose waits in a bounded FIFO queue
//! (`service.motion_queue` places); when the queue is full the request answers 429. An
//! exploration or trial occupies the arm for seconds to minutes, so while one runs (or
//! waits) other motion requests answer 409 instead of queueing, and an exploration is
//! only accepted when the arm is idle. `POST /stop` ends an exploration early.

// Beside the worker: the collector that samples while the arm holds a target
// (`collector`), the instruction grammar (`instruction`) and the looks kept (`looks`).
pub mod collector;
pub mod instruction;
pub mod looks;
pub mod search;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::time::Instant;

use base64::Engine;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use tokio::sync::{mpsc, oneshot, watch};
use utoipa::ToSchema;

use crate::arm::N_CONTROLLED;
use crate::service::brain::{CollectedSample, Confirmation, PbStep, TrialInfo, TrialSpec};
use crate::service::events::Event;
use crate::service::jobs::{JobKind, JobStatus};
use crate::service::memory::Source;
use crate::service::{Core, ServiceError};

/// Largest queue the configuration may ask for (channel capacity).
const MAX_QUEUE: usize = 64;

/// How a look's request was queued.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct QueueInfo {
    /// Always "fifo": requests wait in a bounded first-in-first-out queue.
    pub policy: String,
    /// Motion requests ahead of this one when it arrived (0: it ran at once).
    pub position: usize,
    /// Places in the queue.
    pub capacity: usize,
    /// Time spent waiting for the arm, ms.
    pub waited_ms: f64,
}

impl QueueInfo {
    fn fifo(core: &Core, position: usize, waited: Duration) -> QueueInfo {
        QueueInfo { policy: "fifo".into(), position, capacity: core.motion.capacity(), waited_ms: ms(waited) }
    }
}

/// How long each step of a look took, ms.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, ToSchema)]
pub struct LookTimings {
    pub text_embedding_ms: f64,
    pub queue_ms: f64,
    pub optimization_ms: f64,
    /// Moving and settling.
    pub motion_ms: f64,
    /// Waiting for a frame taken after the arm settled.
    pub capture_ms: f64,
    pub total_ms: f64,
}

/// Commanded and measured joints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize, ToSchema)]
pub struct Joints {
    /// Joints 1–4 sent to the arm, deg.
    pub commanded: [f64; N_CONTROLLED],
    /// All six joints as measured after settling, deg.
    pub measured: [f64; 6],
}

/// The prediction behind a look.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct Predicted {
    /// Predicted score q·v̂.
    pub score: f64,
    /// Predicted standard deviation of the score.
    pub sigma: f64,
    /// Final control loss.
    pub loss: f64,
}

/// When a motion ran, seconds since the service started.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct MotionWindow {
    pub started_s: f64,
    pub finished_s: f64,
}

/// One view tried for a look.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Attempt {
    /// Joints 1–4 sent, deg.
    pub commanded: [f64; N_CONTROLLED],
    pub predicted: Predicted,
    /// The view seen there, scored against the instruction.
    pub seen: Confirmation,
    /// The parametric bias p the plan used.
    pub pb: Vec<f32>,
    /// When the plan assumed the room had changed: the training trial whose p_k it used.
    pub hypothesis: Option<String>,
    /// When the view was seen (its frame's capture began), seconds since the service
    /// started.
    pub seen_at_s: f64,
    /// Planning this attempt, ms (compute).
    pub optimization_ms: f64,
    /// Which optimization planned it.
    pub method: String,
    /// Whether the candidates' activations for this p were already computed (p unchanged
    /// since the last plan: the view controller's cheap case).
    pub cached: bool,
    /// Moving and settling, ms.
    pub motion_ms: f64,
    /// Whether this was a view of the search that follows when every attempt missed
    /// (`service::motion::search`), not one the view controller planned.
    pub search: bool,
}

/// The result of a look (`POST /look`).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LookResult {
    pub id: u64,
    pub instruction: String,
    /// How the instruction was understood: `vlm` (the VLM and SPNPB chose the view),
    /// `preset` (a saved view's name), `relative` ("more to the left"), `back` (the
    /// previous view). Only `vlm` looks are judged by the VLM: for the others `found` is
    /// true and `confidence` 1 once the arm is there, and `attempts` is empty.
    pub resolved_as: ResolvedAs,
    /// What was done, in words, for the resolutions other than `vlm` (e.g. "turned the
    /// view 10° left").
    pub action: Option<String>,
    /// Whether the view the camera was left at shows what was asked for, by the
    /// calibrated confidence of the view actually seen (not the prediction).
    pub found: bool,
    /// Estimated probability that it does.
    pub confidence: f64,
    /// Every view tried, in order: the first is the open-loop plan; further ones (up to
    /// `spnpb.control.max_attempts`) follow when a view did not show it, then the search's
    /// views (`search` true) when none did. The camera is left at the best one seen.
    pub attempts: Vec<Attempt>,
    /// What the search did when every attempt missed (`spnpb.control.search`); absent
    /// when an attempt found it, the search is off, or the look is not a `vlm` one.
    pub search: Option<search::SearchReport>,
    /// Which attempt the camera was left at (0-based).
    pub chosen: usize,
    pub joints: Joints,
    pub predicted: Predicted,
    /// The parametric bias p the plan used.
    pub pb: Vec<f32>,
    pub model: Option<String>,
    /// Which optimization the brain ran.
    pub method: String,
    /// The frame taken after the arm settled.
    pub snapshot_url: String,
    /// The same frame inline, when asked for (`inline_jpeg`).
    pub jpeg_base64: Option<String>,
    pub queue: QueueInfo,
    pub timings: LookTimings,
    pub motion: MotionWindow,
}

/// How an instruction was understood (`service::motion::instruction`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ResolvedAs {
    Vlm,
    Preset,
    Relative,
    Back,
    /// A watch's own view (`service::schedule::watches`).
    Watch,
    /// A remembered frame's view (`service::memory`).
    Memory,
}

/// A view the instruction layer resolved without the VLM.
#[derive(Debug, Clone, PartialEq)]
pub enum ViewTarget {
    Preset(String),
    Relative(crate::service::motion::instruction::Direction, crate::service::motion::instruction::Step),
    Back,
    /// Joints a watch keeps coming back to.
    Joints([f64; N_CONTROLLED]),
    /// A remembered frame's joints ("go there": `ops::memory_go`).
    Remembered {
        id: i64,
        joints: [f64; N_CONTROLLED],
    },
    /// A turn by angles through the camera's own axes (`POST /turn`: a tap on the page's
    /// picture): degrees to the right and up, as the relative moves turn.
    Turn {
        right_deg: f64,
        up_deg: f64,
    },
}

/// The result of a pose (`POST /pose`).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct PoseResult {
    pub id: u64,
    pub joints: Joints,
    pub queue: QueueInfo,
    pub motion: MotionWindow,
    pub motion_ms: f64,
}

/// The result of an exploration or trial.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ExploreResult {
    pub id: u64,
    /// Random targets the arm went to.
    pub targets: usize,
    /// Samples collected meanwhile.
    pub samples: u64,
    pub seconds: f64,
    /// Whether it ended early (`POST /stop` or shutdown).
    pub stopped_early: bool,
    /// The recorded trial, for `POST /trials`.
    pub trial: Option<TrialInfo>,
}

/// A reply that the worker sends when the job ends.
type Reply<T> = Option<oneshot::Sender<Result<T, ServiceError>>>;

/// One request for the arm.
pub enum MotionJob {
    Look {
        id: u64,
        instruction: String,
        q: Vec<f32>,
        text_embedding_ms: f64,
        inline_jpeg: bool,
        submitted: Instant,
        position: usize,
        reply: Reply<LookResult>,
    },
    Pose {
        id: u64,
        u: [f64; N_CONTROLLED],
        submitted: Instant,
        position: usize,
        reply: Reply<PoseResult>,
    },
    /// A view the instruction layer resolved (a preset, a relative move, back).
    View {
        id: u64,
        instruction: String,
        target: ViewTarget,
        inline_jpeg: bool,
        submitted: Instant,
        position: usize,
        reply: Reply<LookResult>,
    },
    Explore {
        id: u64,
        seconds: f64,
        trial: Option<TrialSpec>,
        /// Ends after this many targets, when given.
        max_targets: Option<usize>,
    },
}

/// What the collector should do now.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CollectMode {
    /// An exploration or trial is moving the arm.
    pub exploring: bool,
    /// The trial being recorded, if any.
    pub trial: Option<String>,
}

#[derive(Debug, Default)]
struct QueueState {
    /// Looks and poses sent and not yet started.
    waiting: usize,
    /// A look or pose is running.
    running: bool,
    /// The exploration or trial holding the arm: job id and planned end.
    long: Option<(u64, JobKind, Instant)>,
    /// Whether it gives way to a look or pose (ends early; the request waits for that).
    yields: bool,
    /// Jobs sent into the channel so far, and how many of the first of them a stop
    /// cancelled (the worker drops a job whose number is below it instead of running it).
    sent: u64,
    cancel_before: u64,
}

/// The submitting side of the motion queue.
pub struct MotionQueue {
    tx: mpsc::Sender<MotionJob>,
    state: Mutex<QueueState>,
    capacity: usize,
    cancel: AtomicBool,
    mode_tx: watch::Sender<CollectMode>,
    private: std::sync::OnceLock<Arc<AtomicBool>>,
    /// Counts the stops: the worker ends the look or pose it runs when it changes.
    stops: watch::Sender<u64>,
    /// Counts what a running search gives way to: requests queued, privacy mode's end of
    /// the long jobs (`search::run` watches it).
    give_way: watch::Sender<u64>,
    /// Where a search looks first (the visual memory's "last seen at"), when one is set.
    prior: Mutex<Option<Arc<dyn search::SearchPrior>>>,
}

impl MotionQueue {
    /// A queue with `capacity` waiting places, and its receiving end for the worker.
    pub fn new(capacity: usize) -> (MotionQueue, mpsc::Receiver<MotionJob>) {
        let (tx, rx) = mpsc::channel(MAX_QUEUE + 2);
        let (mode_tx, _) = watch::channel(CollectMode::default());
        (
            MotionQueue {
                tx,
                state: Mutex::new(QueueState::default()),
                capacity: capacity.min(MAX_QUEUE),
                cancel: AtomicBool::new(false),
                mode_tx,
                private: std::sync::OnceLock::new(),
                stops: watch::channel(0).0,
                give_way: watch::channel(0).0,
                prior: Mutex::new(None),
            },
            rx,
        )
    }

    /// Sets where a look's search looks first (the visual memory: where the named thing
    /// was last seen); replaces the one set before.
    pub fn set_search_prior(&self, prior: Arc<dyn search::SearchPrior>) {
        *self.prior.lock().expect("search prior") = Some(prior);
    }

    /// The search's prior, if one is set.
    pub fn search_prior(&self) -> Option<Arc<dyn search::SearchPrior>> {
        self.prior.lock().expect("search prior").clone()
    }

    /// Changes whenever a running search should give way (a request queued, privacy mode).
    pub fn give_way_watch(&self) -> watch::Receiver<u64> {
        self.give_way.subscribe()
    }

    /// Places in the queue.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Requests waiting.
    pub fn waiting(&self) -> usize {
        self.state.lock().expect("motion queue").waiting
    }

    /// Whether anything is moving the arm or waiting to.
    pub fn busy(&self) -> bool {
        let s = self.state.lock().expect("motion queue");
        s.running || s.waiting > 0 || s.long.is_some()
    }

    /// What the collector should do.
    pub fn mode(&self) -> watch::Receiver<CollectMode> {
        self.mode_tx.subscribe()
    }

    fn busy_long(long: &(u64, JobKind, Instant)) -> ServiceError {
        let left = long.2.saturating_duration_since(Instant::now()).as_secs_f64();
        let what = if long.1 == JobKind::Trial { "recording a trial" } else { "exploring" };
        ServiceError::Busy(format!(
            "the arm is {what} (job {}) for another {left:.0} s; wait for it (GET /api/v1/jobs/{}) or end it \
             with POST /api/v1/stop",
            long.0, long.0
        ))
    }

    /// Queues a look or pose. Returns how many requests were ahead of it.
    pub fn submit(&self, make: impl FnOnce(usize) -> MotionJob) -> Result<usize, ServiceError> {
        self.refuse_private()?;
        let mut s = self.state.lock().expect("motion queue");
        if let Some(long) = &s.long {
            if !s.yields {
                return Err(Self::busy_long(long));
            }
            self.cancel.store(true, Ordering::SeqCst);
        }
        let ahead = s.waiting + usize::from(s.running || s.long.is_some());
        // The arm idle: run at once; otherwise wait if a place is free.
        if ahead > 0 && s.waiting >= self.capacity {
            return Err(ServiceError::QueueFull { waiting: s.waiting, capacity: self.capacity });
        }
        self.tx.try_send(make(ahead)).map_err(|_| ServiceError::ShuttingDown)?;
        s.waiting += 1;
        s.sent += 1;
        // A search under way gives way to it.
        self.give_way.send_modify(|n| *n += 1);
        Ok(ahead)
    }

    /// Queues an exploration or trial; only accepted while the arm is idle.
    pub fn submit_long(&self, id: u64, kind: JobKind, seconds: f64, job: MotionJob) -> Result<(), ServiceError> {
        self.submit_long_with(id, kind, seconds, job, false)
    }

    /// Queues an exploration that gives way to the first look or pose that arrives (the
    /// short exploration that estimates p at a start).
    pub fn submit_yielding(&self, id: u64, seconds: f64, job: MotionJob) -> Result<(), ServiceError> {
        self.submit_long_with(id, JobKind::Explore, seconds, job, true)
    }

    fn submit_long_with(
        &self,
        id: u64,
        kind: JobKind,
        seconds: f64,
        job: MotionJob,
        yields: bool,
    ) -> Result<(), ServiceError> {
        self.refuse_private()?;
        let mut s = self.state.lock().expect("motion queue");
        if let Some(long) = &s.long {
            return Err(Self::busy_long(long));
        }
        if s.running || s.waiting > 0 {
            return Err(ServiceError::Busy(
                "the arm is busy with looks or poses; start the exploration when it is idle".into(),
            ));
        }
        self.tx.try_send(job).map_err(|_| ServiceError::ShuttingDown)?;
        s.sent += 1;
        self.cancel.store(false, Ordering::SeqCst);
        s.long = Some((id, kind, Instant::now() + Duration::from_secs_f64(seconds)));
        s.yields = yields;
        Ok(())
    }

    /// Ends a running exploration or trial early. Returns whether one was running.
    /// The id of the exploration or trial that holds the arm, if any.
    pub fn long_job(&self) -> Option<u64> {
        self.state.lock().expect("motion queue").long.as_ref().map(|l| l.0)
    }

    /// `POST /stop` for the queue: every look and pose waiting is cancelled (each answers
    /// `stopped`), and the one running ends where it is. Returns how many were cancelled,
    /// the running one included.
    pub fn cancel_all(&self) -> usize {
        let mut s = self.state.lock().expect("motion queue");
        s.cancel_before = s.sent;
        let n = s.waiting + usize::from(s.running);
        self.stops.send_modify(|n| *n += 1);
        n
    }

    pub fn cancel_long(&self) -> bool {
        let running = self.state.lock().expect("motion queue").long.is_some();
        self.cancel.store(true, Ordering::SeqCst);
        self.give_way.send_modify(|n| *n += 1);
        running
    }

    /// While privacy mode is on nothing is queued (the privacy switch parks the arm
    /// itself, around the queue).
    fn refuse_private(&self) -> Result<(), ServiceError> {
        match self.private.get() {
            Some(p) if p.load(Ordering::SeqCst) => Err(crate::service::views::privacy_error()),
            _ => Ok(()),
        }
    }

    /// The privacy flag the queue refuses by (set once, at the service's start).
    pub fn set_privacy_flag(&self, flag: Arc<AtomicBool>) {
        let _ = self.private.set(flag);
    }

    fn started(&self) {
        let mut s = self.state.lock().expect("motion queue");
        s.waiting = s.waiting.saturating_sub(1);
        s.running = true;
    }

    /// Whether the `n`-th job sent (0-based) was cancelled by a stop before it ran.
    fn cancelled(&self, n: u64) -> bool {
        n < self.state.lock().expect("motion queue").cancel_before
    }

    fn finished(&self) {
        self.state.lock().expect("motion queue").running = false;
    }

    fn finished_long(&self) {
        self.state.lock().expect("motion queue").long = None;
    }
}

/// A look submitted to the motion queue: its job id, how many motion requests were ahead
/// of it, and where its result arrives.
pub struct SubmittedLook {
    pub id: u64,
    pub position: usize,
    pub result: oneshot::Receiver<Result<LookResult, ServiceError>>,
}

/// Submits a look for an instruction (already checked for length and characters): the
/// one path of `POST /look` and every other interface. Refuses at once when the arm or the
/// camera is offline or no model is active.
pub async fn submit_look(core: &Core, instruction: String, inline_jpeg: bool) -> Result<SubmittedLook, ServiceError> {
    if let crate::arm::ArmStatus::Offline(d) = core.arm.snapshot().status {
        return Err(ServiceError::ArmOffline(d));
    }
    if let crate::camera::CameraStatus::Offline(d) = core.camera.status().0 {
        return Err(ServiceError::CameraOffline(d));
    }
    if core.brain.view().model.is_none() {
        return Err(ServiceError::Brain(core.first_start.no_model_error()));
    }
    let t0 = std::time::Instant::now();
    let q = core.vlm.embed_text(&instruction).await?;
    let text_embedding_ms = t0.elapsed().as_secs_f64() * 1e3;
    let id = core.jobs.create(JobKind::Look, format!("look: {instruction}"));
    let (tx, rx) = oneshot::channel();
    let submitted = Instant::now();
    let position = core
        .motion
        .submit(|position| MotionJob::Look {
            id,
            instruction,
            q,
            text_embedding_ms,
            inline_jpeg,
            submitted,
            position,
            reply: Some(tx),
        })
        .inspect_err(|e| core.jobs.failed(id, e.code(), e.to_string()))?;
    Ok(SubmittedLook { id, position, result: rx })
}

/// The worker: runs motion jobs one after the other until shutdown.
pub async fn run_worker(core: Arc<Core>, mut rx: mpsc::Receiver<MotionJob>) {
    let mut shutdown = core.shutdown.clone();
    let mut stops = core.motion.stops.subscribe();
    let mut taken = 0u64;
    loop {
        let job = tokio::select! {
            j = rx.recv() => match j { Some(j) => j, None => break },
            _ = crate::service::stopped(&mut shutdown) => break,
        };
        taken += 1;
        stops.borrow_and_update();
        // A stop came while it waited.
        if core.motion.cancelled(taken - 1) {
            if matches!(job, MotionJob::Look { .. } | MotionJob::View { .. } | MotionJob::Pose { .. }) {
                core.motion.started();
                core.motion.finished();
            }
            fail_job(&core, job, stopped_error(false));
            continue;
        }
        // Privacy mode turned on while it waited.
        if core.privacy.is_on() {
            if matches!(job, MotionJob::Look { .. } | MotionJob::View { .. } | MotionJob::Pose { .. }) {
                core.motion.started();
                core.motion.finished();
            }
            fail_job(&core, job, crate::service::views::privacy_error());
            continue;
        }
        match job {
            MotionJob::Look { id, instruction, q, text_embedding_ms, inline_jpeg, submitted, position, reply } => {
                core.motion.started();
                let r = tokio::select! {
                    r = look(&core, id, &instruction, q, text_embedding_ms, inline_jpeg, submitted, position) => r,
                    _ = stops.changed() => Err(stopped_error(true)),
                    _ = crate::service::stopped(&mut shutdown) => Err(ServiceError::ShuttingDown),
                };
                core.motion.finished();
                finish(&core, id, r, reply, |r| look_done(id, r));
            }
            MotionJob::Pose { id, u, submitted, position, reply } => {
                core.motion.started();
                let r = tokio::select! {
                    r = pose(&core, id, u, submitted, position) => r,
                    _ = stops.changed() => Err(stopped_error(true)),
                    _ = crate::service::stopped(&mut shutdown) => Err(ServiceError::ShuttingDown),
                };
                core.motion.finished();
                finish(&core, id, r, reply, |r| Event::PoseDone { id, joints: r.joints.commanded });
            }
            MotionJob::View { id, instruction, target, inline_jpeg, submitted, position, reply } => {
                core.motion.started();
                let r = tokio::select! {
                    r = view(&core, id, &instruction, target, inline_jpeg, submitted, position) => r,
                    _ = stops.changed() => Err(stopped_error(true)),
                    _ = crate::service::stopped(&mut shutdown) => Err(ServiceError::ShuttingDown),
                };
                core.motion.finished();
                finish(&core, id, r, reply, |r| look_done(id, r));
            }
            MotionJob::Explore { id, seconds, trial, max_targets } => {
                let kind = if trial.is_some() { JobKind::Trial } else { JobKind::Explore };
                let r = explore(&core, id, seconds, trial, max_targets).await;
                core.motion.finished_long();
                let _ = core.motion.mode_tx.send(CollectMode::default());
                finish(&core, id, r, None, |r| match (&r.trial, kind) {
                    (Some(t), _) => Event::TrialDone { job: id, trial: t.clone() },
                    _ => Event::ExploreDone { job: id, targets: r.targets, samples: r.samples },
                });
            }
        }
    }
    // Whatever was queued ends with the service.
    rx.close();
    while let Ok(job) = rx.try_recv() {
        fail_job(&core, job, ServiceError::ShuttingDown);
    }
}

/// What a look or pose that a stop ended answers.
fn stopped_error(running: bool) -> ServiceError {
    ServiceError::Stopped(if running {
        "stopped: a stop request ended it before it finished (the arm stays where it stopped)".into()
    } else {
        "stopped: a stop request cancelled it before it started".into()
    })
}

/// Ends a job that will not run.
fn fail_job(core: &Core, job: MotionJob, e: ServiceError) {
    match job {
        MotionJob::Look { id, reply, .. } | MotionJob::View { id, reply, .. } => {
            finish::<LookResult>(core, id, Err(e), reply, |_| unreachable!())
        }
        MotionJob::Pose { id, reply, .. } => finish::<PoseResult>(core, id, Err(e), reply, |_| unreachable!()),
        MotionJob::Explore { id, .. } => {
            core.motion.finished_long();
            core.jobs.failed(id, e.code(), e.to_string())
        }
    }
}

fn look_done(id: u64, r: &LookResult) -> Event {
    Event::LookDone {
        id,
        instruction: r.instruction.clone(),
        joints: r.joints.commanded,
        score: r.predicted.score,
        sigma: r.predicted.sigma,
        found: r.found,
        confidence: r.confidence,
        attempts: r.attempts.len(),
        optimization_ms: r.timings.optimization_ms,
        snapshot_url: r.snapshot_url.clone(),
    }
}

/// Records a job's outcome in the job table, the events and the metrics, and replies.
fn finish<T: Serialize>(
    core: &Core,
    id: u64,
    r: Result<T, ServiceError>,
    reply: Reply<T>,
    event: impl FnOnce(&T) -> Event,
) {
    match &r {
        Ok(v) => {
            core.events.send(event(v));
            core.jobs.done(id, serde_json::to_value(v).unwrap_or(serde_json::Value::Null));
        }
        Err(e) => {
            if core.jobs.get(id).is_some_and(|j| j.kind == JobKind::Look) {
                core.metrics.looks_failed.fetch_add(1, Ordering::Relaxed);
                core.events.send(Event::LookFailed { id, code: e.code().into(), message: e.to_string() });
            }
            core.jobs.failed(id, e.code(), e.to_string());
        }
    }
    if let Some(tx) = reply {
        let _ = tx.send(r);
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Reports what the PB updater did with a sample: metrics and events.
pub(crate) fn report_pb_step(core: &Core, step: &PbStep) {
    if let Some(j) = &step.jump {
        tracing::info!(
            "p jumped to the p_k of trial {} (mean NLL of the newest samples {:.3} → {:.3})",
            j.trial,
            j.loss_before,
            j.loss_after
        );
        core.events.send(Event::PbJumped { trial: j.trial.clone(), p: j.p.clone(), loss: j.loss_after });
    }
    if let Some(up) = &step.update {
        core.metrics.pb_update(up.duration_ms / 1e3);
        if up.accepted {
            core.events.send(Event::PbUpdated {
                p: up.p.clone(),
                loss: up.loss,
                samples: up.samples,
                duration_ms: up.duration_ms,
            });
        }
    }
}

/// The sample of a settled view: u commanded, θ measured, τ of the nominal model at θ.
fn settled_sample(
    core: &Core,
    report: &crate::service::actors::arm::MotionReport,
    at: Instant,
    v: Vec<f32>,
) -> CollectedSample {
    let m = report.measured;
    let q = m.map(f64::to_radians);
    CollectedSample {
        t: core.uptime(at),
        u: report.commanded,
        theta: [m[0], m[1], m[2], m[3]],
        tau: core.arm_model.gravity_torques(&q),
        v,
    }
}

/// One attempt: plan away from the views tried, move, settle, look, feed the PB buffer
/// with what was seen, score it.
async fn attempt(
    core: &Core,
    instruction: &str,
    q: &[f32],
    tried: &[[f64; N_CONTROLLED]],
    hypotheses: Option<Vec<String>>,
) -> Result<
    (Attempt, crate::service::actors::arm::MotionReport, std::sync::Arc<crate::service::actors::camera::Captured>),
    ServiceError,
> {
    let (qq, ex) = (q.to_vec(), tried.to_vec());
    let plan = core.brain.call(move |b| b.plan_view(&qq, &ex, hypotheses.as_deref())).await??;
    core.metrics.control(plan.timings.optimization_ms / 1e3);
    let (report, shot, seen) = visit(core, instruction, Source::Look, q, plan.u).await?;
    let a = Attempt {
        commanded: plan.u,
        predicted: Predicted { score: plan.score, sigma: plan.sigma, loss: plan.loss },
        seen,
        pb: plan.p,
        hypothesis: plan.hypothesis,
        seen_at_s: core.uptime(shot.requested),
        optimization_ms: plan.timings.optimization_ms,
        method: plan.method,
        cached: plan.cached,
        motion_ms: report.seconds * 1e3,
        search: false,
    };
    Ok((a, report, shot))
}

/// Moves to `u`, waits for a frame taken after the arm settled, embeds it, feeds it to the
/// PB buffer, scores it against `q` (the embedding of `instruction`) and remembers it with
/// that score (as `source`: a look's attempt or the search's view).
async fn visit(
    core: &Core,
    instruction: &str,
    source: Source,
    q: &[f32],
    u: [f64; N_CONTROLLED],
) -> Result<
    (crate::service::actors::arm::MotionReport, std::sync::Arc<crate::service::actors::camera::Captured>, Confirmation),
    ServiceError,
> {
    let report = move_with_service_timing(core, u).await?;
    core.metrics.motion(report.seconds);
    let shot = core.camera.frame_after(report.finished, Duration::from_secs(5)).await?;
    if shot.private {
        // Privacy mode turned on while the look ran: the frame is the cover, which nothing
        // may learn from or be scored by.
        return Err(ServiceError::Privacy(
            "privacy mode turned on while this look ran: the camera is covered, so the view was not checked".into(),
        ));
    }
    let v = core.vlm.embed_frame(shot.frame.clone()).await?;
    let sample = settled_sample(core, &report, shot.requested, v.clone());
    core.live.offer(&sample, core.room.borrow().trial.clone());
    core.metrics.samples.fetch_add(1, Ordering::Relaxed);
    let joints = Joints { commanded: report.commanded, measured: report.measured };
    let (qq, vv) = (q.to_vec(), v.clone());
    let (step, seen) = core.brain.call(move |b| (b.push_sample(&sample), b.confirm(&qq, &vv))).await?;
    match step {
        Ok(step) => report_pb_step(core, &step),
        Err(e) => tracing::debug!("PB update: {e}"),
    }
    let seen = seen?;
    crate::service::memory::remember(core, source, &shot, &v, joints, Some((instruction, &seen)));
    Ok((report, shot, seen))
}

#[allow(clippy::too_many_arguments)]
async fn look(
    core: &Core,
    id: u64,
    instruction: &str,
    q: Vec<f32>,
    text_embedding_ms: f64,
    inline_jpeg: bool,
    submitted: Instant,
    position: usize,
) -> Result<LookResult, ServiceError> {
    let start = Instant::now();
    core.events.send(Event::LookStarted { id, instruction: instruction.to_string() });
    let max = core.cfg.spnpb.control.max_attempts.max(1);
    let mut attempts: Vec<Attempt> = Vec::new();
    let mut best: Option<(
        usize,
        crate::service::actors::arm::MotionReport,
        std::sync::Arc<crate::service::actors::camera::Captured>,
    )> = None;
    let mut tried = Vec::new();
    let mut hypotheses: Vec<String> = Vec::new();
    let since_t = core.uptime(start);
    let mut optimization_ms = 0.0;
    let mut motion_ms = 0.0;
    let mut method = String::new();
    while attempts.len() < max {
        let k = attempts.len();
        core.jobs.running(id, format!("attempt {}/{max}: planning and moving", k + 1));
        // Further attempts may assume the room has changed (see `Brain::plan_view`).
        let h = (k > 0).then(|| hypotheses.clone());
        let (a, report, shot) = match attempt(core, instruction, &q, &tried, h).await {
            Ok(x) => x,
            // No candidate left away from the views tried: keep the best seen.
            Err(ServiceError::Brain(e)) if k > 0 => {
                tracing::debug!("look {id}: no further attempt ({e})");
                break;
            }
            Err(e) => return Err(e),
        };
        optimization_ms += a.optimization_ms;
        motion_ms += a.motion_ms;
        if k == 0 {
            method = a.method.clone();
        }
        tried.push(a.commanded);
        if let Some(h) = &a.hypothesis {
            hypotheses.push(h.clone());
            if a.seen.found {
                // The room is as that trial's: p follows the view that proved it.
                let (trial, t0) = (h.clone(), since_t);
                match core.brain.call(move |b| b.adopt_hypothesis(&trial, t0)).await? {
                    Ok(j) => {
                        tracing::info!("look {id}: the room is as in trial {}: p is its p_k now", j.trial);
                        core.events.send(Event::PbJumped { trial: j.trial, p: j.p, loss: j.loss_after });
                    }
                    Err(e) => tracing::warn!("look {id}: adopting room hypothesis {h}: {e}"),
                }
            }
        }
        let better = best.as_ref().is_none_or(|(b, _, _)| a.seen.score > attempts[*b].seen.score);
        let found = a.seen.found;
        attempts.push(a);
        if better {
            best = Some((k, report, shot));
        }
        if found {
            break;
        }
    }
    // Every attempt missed: the search scans the room.
    let search_cfg = &core.cfg.spnpb.control.search;
    let mut searched = None;
    if !attempts.iter().any(|a| a.seen.found) && search_cfg.enabled {
        let first = attempts.len();
        let out = search::run(core, id, instruction, &q, &tried, search_cfg).await?;
        for (a, report, shot) in out.visited {
            motion_ms += a.motion_ms;
            optimization_ms += a.optimization_ms;
            let k = attempts.len();
            let better = best.as_ref().is_none_or(|(b, _, _)| a.seen.score > attempts[*b].seen.score);
            // A view that showed it is where the camera stays, whatever the scores.
            if better || a.seen.found {
                best = Some((k, report, shot));
            }
            attempts.push(a);
        }
        let mut report = out.report;
        report.found_at = report.found_at.map(|k| k + first);
        searched = Some(report);
    }
    let gave_way = searched.as_ref().is_some_and(|s| s.ended == search::SearchEnd::GaveWay);
    let (chosen, mut report, mut shot) = best.expect("one attempt at least");
    let mut seen = attempts[chosen].seen;
    // Giving way, the arm is left for the next request: the best view is reported as seen.
    if chosen + 1 != attempts.len() && !gave_way {
        // The camera goes back to the best view it saw.
        core.jobs.running(id, "returning to the best view seen");
        let (r, s, c) = visit(core, instruction, Source::Look, &q, attempts[chosen].commanded).await?;
        motion_ms += r.seconds * 1e3;
        (report, shot, seen) = (r, s, c);
    }
    let captured = Instant::now();
    let model = core.brain.view().model;
    let plan = &attempts[chosen];
    core.views.visited(report.commanded);
    let result = LookResult {
        id,
        instruction: instruction.to_string(),
        resolved_as: ResolvedAs::Vlm,
        action: None,
        found: seen.found,
        confidence: seen.confidence,
        chosen,
        joints: Joints { commanded: report.commanded, measured: report.measured },
        predicted: plan.predicted,
        pb: plan.pb.clone(),
        model,
        method,
        snapshot_url: format!("/api/v1/looks/{id}/snapshot.jpg"),
        jpeg_base64: inline_jpeg.then(|| base64::engine::general_purpose::STANDARD.encode(shot.jpeg())),
        queue: QueueInfo::fifo(core, position, start - submitted),
        timings: LookTimings {
            text_embedding_ms,
            queue_ms: ms(start - submitted),
            optimization_ms,
            motion_ms,
            capture_ms: ms(captured.saturating_duration_since(report.finished)),
            total_ms: ms(captured - submitted) + text_embedding_ms,
        },
        motion: MotionWindow { started_s: core.uptime(start), finished_s: core.uptime(report.finished) },
        attempts,
        search: searched,
    };
    keep_look(core, &result, &shot.jpeg());
    Ok(result)
}

/// A finished look's frame for its snapshot URL, the metric, and the look history.
fn keep_look(core: &Core, result: &LookResult, jpeg: &axum::body::Bytes) {
    core.snapshots.put(result.id, jpeg.clone());
    core.metrics.looks_done.fetch_add(1, Ordering::Relaxed);
    core.looks
        .record(crate::service::motion::looks::LookRecord::of(result, crate::service::jobs::unix_now()), jpeg.clone());
}

/// Where a view target points, from the arm's present view: joints 1–4 and what it means
/// in words. Relative moves start from the commanded joints 1–4 (the nominal kinematics
/// knows nothing of the sag, and the turn is a difference) and the measured joints 5–6.
fn resolve_view(core: &Core, target: &ViewTarget) -> Result<([f64; N_CONTROLLED], String), ServiceError> {
    match target {
        ViewTarget::Preset(name) => {
            let p = core.presets.get(name)?;
            Ok((p.commanded, format!("went to the preset \"{}\"", p.name)))
        }
        ViewTarget::Back => Ok((core.views.back()?, "went back to the previous view".into())),
        ViewTarget::Joints(u) => {
            core.arm.limits().check(u)?;
            Ok((*u, "went back to the watch's view".into()))
        }
        ViewTarget::Remembered { id, joints } => {
            core.arm.limits().check(joints)?;
            Ok((*joints, format!("went to the view of remembered frame {id}")))
        }
        ViewTarget::Relative(dir, step) => {
            use crate::service::motion::instruction::Direction;
            let deg = step.degrees();
            let (right, up) = match dir {
                Direction::Left => (-deg, 0.0),
                Direction::Right => (deg, 0.0),
                Direction::Up => (0.0, deg),
                Direction::Down => (0.0, -deg),
            };
            turned(core, right, up, format!("turned the view {deg:.0}° {} ({} step)", dir.as_str(), step.as_str()))
        }
        ViewTarget::Turn { right_deg, up_deg } => {
            let mut parts = Vec::new();
            if right_deg.abs() >= 0.05 {
                parts.push(format!("{:.1}° {}", right_deg.abs(), if *right_deg < 0.0 { "left" } else { "right" }));
            }
            if up_deg.abs() >= 0.05 {
                parts.push(format!("{:.1}° {}", up_deg.abs(), if *up_deg < 0.0 { "down" } else { "up" }));
            }
            let what = if parts.is_empty() {
                "did not turn the view (0°)".into()
            } else {
                format!("turned the view {}", parts.join(" and "))
            };
            turned(core, *right_deg, *up_deg, what)
        }
    }
}

/// How far what a turn brings to the centre is taken to be, mm: a desk arm's camera frames
/// things about this far away. The joints do not turn about the camera's optical centre,
/// so a near point seen at an angle needs less turn than the angle (parallax: aimed as for
/// a point far away, a tap on an object 30 cm off overshot the centre by as much again in
/// the simulator).
pub const AIM_DISTANCE_MM: f64 = 400.0;

/// The joints of the present view turned by `right`° and `up`° through the camera's axes
/// (aimed through the point [`AIM_DISTANCE_MM`] away in that direction),
/// clamped to the working range (the action says which joint stopped at its limit).
fn turned(core: &Core, right: f64, up: f64, mut action: String) -> Result<([f64; N_CONTROLLED], String), ServiceError> {
    let arm = core.arm.snapshot();
    let measured = arm.measured.ok_or_else(|| ServiceError::ArmOffline("no joint reading yet".into()))?;
    let c = arm.commanded.unwrap_or([measured[0], measured[1], measured[2], measured[3]]);
    let joints = [c[0], c[1], c[2], c[3], measured[4], measured[5]];
    let wanted = core.arm_model.aimed_view(&joints, right, up, Some(AIM_DISTANCE_MM));
    let limits = &core.arm.limits().working;
    let mut u = wanted;
    let mut clamped = Vec::new();
    for j in 0..N_CONTROLLED {
        let r = limits[j];
        if wanted[j] < r.min || wanted[j] > r.max {
            u[j] = wanted[j].clamp(r.min, r.max);
            clamped.push(format!("joint {} stopped at its limit of {:.0}°", j + 1, u[j]));
        }
    }
    if !clamped.is_empty() {
        action.push_str(&format!("; {}", clamped.join(", ")));
    }
    Ok((u, action))
}

/// A view the instruction layer resolved: move there, take the settled frame, feed it to
/// the PB buffer like any settled view, and answer like a look.
#[allow(clippy::too_many_arguments)]
async fn view(
    core: &Core,
    id: u64,
    instruction: &str,
    target: ViewTarget,
    inline_jpeg: bool,
    submitted: Instant,
    position: usize,
) -> Result<LookResult, ServiceError> {
    let start = Instant::now();
    core.events.send(Event::LookStarted { id, instruction: instruction.to_string() });
    core.jobs.running(id, "moving");
    let (u, action) = resolve_view(core, &target)?;
    let report = move_with_service_timing(core, u).await?;
    core.metrics.motion(report.seconds);
    let shot = core.camera.frame_after(report.finished, Duration::from_secs(5)).await?;
    if shot.private {
        return Err(ServiceError::Privacy(
            "privacy mode turned on while the arm went to this view: the camera is covered".into(),
        ));
    }
    if core.brain.view().model.is_some() {
        let v = core.vlm.embed_frame(shot.frame.clone()).await?;
        let joints = Joints { commanded: report.commanded, measured: report.measured };
        crate::service::memory::remember(core, Source::View, &shot, &v, joints, None);
        let sample = settled_sample(core, &report, shot.requested, v);
        core.metrics.samples.fetch_add(1, Ordering::Relaxed);
        match core.brain.call(move |b| b.push_sample(&sample)).await? {
            Ok(step) => report_pb_step(core, &step),
            Err(e) => tracing::debug!("PB update: {e}"),
        }
    }
    if !matches!(target, ViewTarget::Back | ViewTarget::Joints(_)) {
        core.views.visited(report.commanded);
    }
    let captured = Instant::now();
    let view = core.brain.view();
    let result = LookResult {
        id,
        instruction: instruction.to_string(),
        resolved_as: match target {
            ViewTarget::Preset(_) => ResolvedAs::Preset,
            ViewTarget::Relative(..) | ViewTarget::Turn { .. } => ResolvedAs::Relative,
            ViewTarget::Back => ResolvedAs::Back,
            ViewTarget::Joints(_) => ResolvedAs::Watch,
            ViewTarget::Remembered { .. } => ResolvedAs::Memory,
        },
        action: Some(action),
        found: true,
        confidence: 1.0,
        attempts: vec![],
        search: None,
        chosen: 0,
        joints: Joints { commanded: report.commanded, measured: report.measured },
        predicted: Predicted { score: 0.0, sigma: 0.0, loss: 0.0 },
        pb: view.pb.p,
        model: view.model,
        method: "instruction layer".into(),
        snapshot_url: format!("/api/v1/looks/{id}/snapshot.jpg"),
        jpeg_base64: inline_jpeg.then(|| base64::engine::general_purpose::STANDARD.encode(shot.jpeg())),
        queue: QueueInfo::fifo(core, position, start - submitted),
        timings: LookTimings {
            text_embedding_ms: 0.0,
            queue_ms: ms(start - submitted),
            optimization_ms: 0.0,
            motion_ms: report.seconds * 1e3,
            capture_ms: ms(captured.saturating_duration_since(report.finished)),
            total_ms: ms(captured - submitted),
        },
        motion: MotionWindow { started_s: core.uptime(start), finished_s: core.uptime(report.finished) },
    };
    keep_look(core, &result, &shot.jpeg());
    Ok(result)
}

/// What an instruction came to at submission.
pub enum Submitted {
    /// A look or a view, queued.
    Look(SubmittedLook),
    /// "Save this view as …": saved at once.
    Saved { preset: crate::service::views::Preset, replaced: bool },
    /// "Tell me when …": a watch started.
    Watching(crate::service::schedule::watches::Watch),
}

/// The one path of an instruction from every interface: the instruction layer first
/// (`service::motion::instruction`), then the VLM look for everything it does not recognize.
pub async fn submit_instruction(core: &Core, text: String, inline_jpeg: bool) -> Result<Submitted, ServiceError> {
    submit_instruction_as(core, text, inline_jpeg, true).await
}

/// [`submit_instruction`]; `direct`: a person asked (watches give way to it for a while),
/// not a watch.
pub async fn submit_instruction_as(
    core: &Core,
    text: String,
    inline_jpeg: bool,
    direct: bool,
) -> Result<Submitted, ServiceError> {
    use crate::service::motion::instruction::{parse, Parsed};
    core.privacy.refuse()?;
    if direct {
        core.views.touch_direct();
    }
    let names = core.presets.names();
    let mut parsed =
        parse(&text, names.iter().map(String::as_str)).map_err(|e| ServiceError::Invalid(e.to_string()))?;
    let mut resolved_text = text.clone();
    if parsed == Parsed::Again {
        let last = core.views.last_instruction().ok_or_else(|| {
            ServiceError::NotFound("there is no earlier instruction to do again (none since the start)".into())
        })?;
        parsed = parse(&last, names.iter().map(String::as_str)).map_err(|e| ServiceError::Invalid(e.to_string()))?;
        resolved_text = last;
    }
    let is_back = parsed == Parsed::Back;
    let target = match parsed {
        Parsed::Look(t) => {
            let s = submit_look(core, t, inline_jpeg).await?;
            core.views.set_last_instruction(&resolved_text);
            return Ok(Submitted::Look(s));
        }
        Parsed::SavePreset(name) => {
            let (preset, replaced) = save_preset(core, &name).await?;
            return Ok(Submitted::Saved { preset, replaced });
        }
        Parsed::Watch(what) => {
            let spec = crate::service::schedule::watches::WatchSpec {
                instruction: what.clone(),
                condition: what,
                every_s: 10.0,
                for_s: None,
                max_fires: None,
            };
            return Ok(Submitted::Watching(crate::service::schedule::watches::start(core, spec)?));
        }
        Parsed::Again => unreachable!("resolved above"),
        Parsed::Preset(name) => ViewTarget::Preset(name),
        Parsed::Relative(d, s) => ViewTarget::Relative(d, s),
        Parsed::Back => ViewTarget::Back,
    };
    let s = submit_view(core, text, target, inline_jpeg)?;
    // "Again" after "back" repeats what came before it, not the walk back.
    if !is_back {
        core.views.set_last_instruction(&resolved_text);
    }
    Ok(Submitted::Look(s))
}

/// Queues a view the instruction layer resolved.
pub fn submit_view(
    core: &Core,
    instruction: String,
    target: ViewTarget,
    inline_jpeg: bool,
) -> Result<SubmittedLook, ServiceError> {
    if let crate::arm::ArmStatus::Offline(d) = core.arm.snapshot().status {
        return Err(ServiceError::ArmOffline(d));
    }
    if let ViewTarget::Preset(name) = &target {
        core.presets.get(name)?;
    }
    let id = core.jobs.create(JobKind::Look, format!("look: {instruction}"));
    let (tx, rx) = oneshot::channel();
    let submitted = Instant::now();
    let position = core
        .motion
        .submit(|position| MotionJob::View {
            id,
            instruction,
            target,
            inline_jpeg,
            submitted,
            position,
            reply: Some(tx),
        })
        .inspect_err(|e| core.jobs.failed(id, e.code(), e.to_string()))?;
    Ok(SubmittedLook { id, position, result: rx })
}

/// Saves the present view as a preset: the commanded and measured joints, the PB and
/// model, and the latest frame as its thumbnail.
pub async fn save_preset(core: &Core, name: &str) -> Result<(crate::service::views::Preset, bool), ServiceError> {
    core.privacy.refuse()?;
    let name = crate::service::motion::instruction::check_preset_name(name)
        .map_err(|e| ServiceError::Invalid(e.to_string()))?;
    let arm = core.arm.snapshot();
    let measured = arm.measured.ok_or_else(|| ServiceError::ArmOffline("no joint reading yet".into()))?;
    let commanded = arm.commanded.unwrap_or([measured[0], measured[1], measured[2], measured[3]]);
    let shot = core.camera.latest().ok_or_else(|| ServiceError::CameraOffline("no frame yet".into()))?;
    let view = core.brain.view();
    let preset = crate::service::views::Preset {
        name,
        commanded,
        measured,
        pb: view.pb.p,
        model: view.model,
        saved_at: crate::service::jobs::unix_now(),
        thumbnail_url: String::new(),
    };
    let (preset, replaced) = core.presets.save(preset, &shot.jpeg())?;
    core.events.send(Event::PresetSaved { name: preset.name.clone(), joints: preset.commanded, replaced });
    Ok((preset, replaced))
}

/// Moves to `u` at the configured speed, with the service's move timeout and settle time.
async fn move_with_service_timing(
    core: &Core,
    u: [f64; N_CONTROLLED],
) -> Result<crate::service::actors::arm::MotionReport, ServiceError> {
    let svc = &core.cfg.service;
    Ok(core
        .arm
        .move_and_settle(
            u,
            core.cfg.arm.speed,
            Duration::from_secs_f64(svc.move_timeout_s),
            Duration::from_millis(svc.settle_ms),
        )
        .await?)
}

async fn pose(
    core: &Core,
    id: u64,
    u: [f64; N_CONTROLLED],
    submitted: Instant,
    position: usize,
) -> Result<PoseResult, ServiceError> {
    let start = Instant::now();
    core.jobs.running(id, "moving");
    let report = move_with_service_timing(core, u).await?;
    core.metrics.motion(report.seconds);
    core.views.visited(report.commanded);
    Ok(PoseResult {
        id,
        joints: Joints { commanded: report.commanded, measured: report.measured },
        queue: QueueInfo::fifo(core, position, start - submitted),
        motion: MotionWindow { started_s: core.uptime(report.started), finished_s: core.uptime(report.finished) },
        motion_ms: report.seconds * 1e3,
    })
}

/// A uniformly random target within the working range.
pub fn random_target(limits: &crate::arm::JointLimits, rng: &mut impl Rng) -> [f64; N_CONTROLLED] {
    std::array::from_fn(|j| {
        let r = limits.working[j];
        if r.span() > 0.0 {
            rng.gen_range(r.min..=r.max)
        } else {
            r.min
        }
    })
}

/// Hold time at each exploration target after it settled, seconds (uniform in this
/// range): as the training collection (`crate::collect`), one to three samples per pose at
/// 10 Hz, so that every sample pairs u with the view u produced.
const EXPLORE_HOLD_S: [f64; 2] = [0.1, 0.3];

/// Random motion for `seconds` (recording a trial when `trial` is given), ending early on
/// `POST /stop` or shutdown, or after `max_targets` targets. The arm holds each target,
/// once settled, for a moment; the collector samples then.
async fn explore(
    core: &Core,
    id: u64,
    seconds: f64,
    trial: Option<TrialSpec>,
    max_targets: Option<usize>,
) -> Result<ExploreResult, ServiceError> {
    let trial_name = trial.as_ref().map(|t| t.name.clone());
    let samples_before = core.metrics.samples.load(Ordering::Relaxed);
    if let Some(spec) = trial {
        core.brain.call(move |b| b.start_trial(&spec)).await??;
    }
    core.jobs.running(id, "exploring");
    core.events.send(Event::ExploreStarted { job: id, seconds });
    let _ = core.motion.mode_tx.send(CollectMode { exploring: true, trial: trial_name.clone() });
    let start = Instant::now();
    let deadline = start + Duration::from_secs_f64(seconds);
    // Drawn afresh when serving; from the simulator's seed and the job with virtual timing
    // (`gaze eval`), so that a run is reproducible from its seeds.
    let mut rng = match core.timing {
        crate::service::timing::Timing::Real => rand_chacha::ChaCha8Rng::from_entropy(),
        crate::service::timing::Timing::Virtual => {
            rand_chacha::ChaCha8Rng::seed_from_u64(core.cfg.sim.seed ^ id.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        }
    };
    let mut targets = 0;
    let mut last_report = start;
    let mut failure = None;
    let settle = Duration::from_millis(core.cfg.service.settle_ms);
    let stopping = || core.motion.cancel.load(Ordering::SeqCst) || *core.shutdown.borrow();
    while Instant::now() < deadline && !stopping() && max_targets.is_none_or(|m| targets < m) {
        let u = random_target(core.arm.limits(), &mut rng);
        let moved = match core.arm.send_target(u, core.cfg.arm.speed).await {
            Ok(motion) => {
                targets += 1;
                // Wait for this target (or the deadline), checking for a stop every 100 ms.
                let arrived = loop {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() || stopping() {
                        break Ok(());
                    }
                    match core.arm.wait_stopped(motion, left.min(Duration::from_millis(100))).await {
                        Ok(_) => break Ok(()),
                        Err(crate::service::actors::arm::ArmCommandError::Timeout(_)) => {}
                        Err(e) => break Err(e),
                    }
                };
                arrived.map(|()| settle + Duration::from_secs_f64(rng.gen_range(EXPLORE_HOLD_S[0]..=EXPLORE_HOLD_S[1])))
            }
            Err(e) => Err(e),
        };
        match moved {
            Ok(hold) => {
                // Hold the target, settled, while the collector samples (checking for a stop).
                let until = (Instant::now() + hold).min(deadline);
                while Instant::now() < until && !stopping() {
                    tokio::time::sleep(until.saturating_duration_since(Instant::now()).min(Duration::from_millis(100)))
                        .await;
                }
            }
            Err(e) => {
                failure = Some(ServiceError::from(e));
                break;
            }
        }
        if last_report.elapsed() >= Duration::from_millis(500) {
            last_report = Instant::now();
            let elapsed = start.elapsed().as_secs_f64();
            core.jobs.update(id, |j| {
                j.progress = (elapsed / seconds).min(1.0);
                j.status = JobStatus::Running;
            });
            if let Some(name) = &trial_name {
                let view = core.brain.view();
                let recording = view.trials.iter().find(|t| &t.name == name && t.recording);
                // The brain closed the trial (a write failed, e.g. a full disk): stop here;
                // finishing it below ends the job with the reason.
                let Some(samples) = recording.map(|t| t.samples) else { break };
                core.events.send(Event::TrialProgress {
                    job: id,
                    trial: name.clone(),
                    samples,
                    elapsed_s: elapsed,
                    seconds,
                });
            }
        }
    }
    let stopped_early = Instant::now() < deadline;
    if let Err(e) = core.arm.stop().await {
        tracing::warn!("stopping the arm after exploring: {e}");
    }
    let _ = core.motion.mode_tx.send(CollectMode::default());
    let trial = match trial_name {
        Some(_) => Some(core.brain.call(|b| b.finish_trial()).await??),
        None => None,
    };
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(ExploreResult {
        id,
        targets,
        samples: core.metrics.samples.load(Ordering::Relaxed) - samples_before,
        seconds: start.elapsed().as_secs_f64(),
        stopped_early,
        trial,
    })
}
