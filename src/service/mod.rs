//! The daemon's tasks, as the design sketch draws them: the arm actor, the camera task,
//! the vision-language thread, the brain thread (SPNPB), the collector, the motion worker
//! (looks, poses, explorations and trials, one at a time) and the job table. The API
//! (`crate::api`) is a thin layer over [`Core`].
//!
//! Nothing here blocks the async runtime: the arm, the camera, the VLM and the brain each
//! own a dedicated thread and are reached through bounded channels.

pub mod actors;
pub mod brain;
pub mod events;
pub mod jobs;
pub mod memory;
pub mod metrics;
pub mod motion;
pub mod ops;
pub mod schedule;
pub mod settings;
pub mod signals;
pub mod timing;
pub mod views;

use std::collections::VecDeque;
use std::sync::atomic::AtomicUsize;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use tokio::time::Instant;

use axum::body::Bytes;
use tokio::sync::watch;

use crate::arm::ArmKind;
use crate::arm::{Arm, ArmStatus, LimitError};
use crate::camera::CameraKind;
use crate::camera::{Camera, CameraStatus};
use crate::kinematics::ArmModel;
use crate::vlm::VlmKind;
use crate::vlm::{VisionLanguage, VlmError};
use actors::arm::{ActorRun, ArmCommandError, ArmHandle};
use actors::camera::{CameraHandle, CaptureError};
use actors::vlm::{EmbedError, VlmHandle};
use brain::{bootstrap, live, retrain, room};
use brain::{Brain, BrainCallError, BrainError, BrainHandle};
use events::Events;
use jobs::Jobs;
use metrics::{Gauges, Metrics};
use motion::MotionQueue;
use motion::{collector, looks};
use schedule::{patrols, watches};
pub use settings::Settings;
use timing::Timing;

/// Where the HTTP API is mounted: the URLs the service writes into its results (a look's
/// snapshot) and the API's routes share it.
pub const API_PREFIX: &str = "/api/v1";

/// Errors of service operations; each has a stable code the API reports.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    #[error("{0}")]
    Invalid(String),
    /// The instruction is empty, too long or not plain text (`ops::Instruction::parse`).
    #[error("{0}")]
    InvalidInstruction(String),
    /// A trial's or model's name the store cannot use.
    #[error("{0}")]
    InvalidName(String),
    /// A field's value is not allowed (labels, the trials of a training run).
    #[error("{0}")]
    InvalidField(String),
    /// A number out of its range (seconds, epochs).
    #[error("{0}")]
    OutOfRange(String),
    #[error(transparent)]
    Limit(#[from] LimitError),
    #[error("{0}")]
    UnknownConcept(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Busy(String),
    /// The request clashes with what exists (a preset of that name).
    #[error("{0}")]
    Conflict(String),
    /// More of something than the configuration keeps (presets).
    #[error("{0}")]
    TooMany(String),
    /// Privacy mode is on: nothing moves or looks.
    #[error("{0}")]
    Privacy(String),
    #[error(
        "{waiting} motion request(s) are already waiting (the queue holds {capacity}); try again when the arm is free"
    )]
    QueueFull { waiting: usize, capacity: usize },
    #[error("arm is offline: {0}")]
    ArmOffline(String),
    #[error("camera is offline: {0}")]
    CameraOffline(String),
    #[error("{0}")]
    Timeout(String),
    #[error(transparent)]
    Brain(#[from] BrainError),
    /// `POST /stop` cancelled the look or pose (waiting or running).
    #[error("{0}")]
    Stopped(String),
    #[error("the service is shutting down")]
    ShuttingDown,
    #[error("{0}")]
    Internal(String),
}

impl ServiceError {
    /// The stable, machine-readable code of the error.
    pub fn code(&self) -> &'static str {
        match self {
            ServiceError::Invalid(_) => "invalid_request",
            ServiceError::InvalidInstruction(_) => "invalid_instruction",
            ServiceError::InvalidName(_) => "invalid_name",
            ServiceError::InvalidField(_) => "invalid_field",
            ServiceError::OutOfRange(_) => "out_of_range",
            ServiceError::Limit(_) => "out_of_range",
            ServiceError::UnknownConcept(_) => "unknown_concept",
            ServiceError::NotFound(_) => "not_found",
            ServiceError::Busy(_) => "busy",
            ServiceError::Conflict(_) => "conflict",
            ServiceError::TooMany(_) => "too_many",
            ServiceError::Privacy(_) => "privacy_mode",
            ServiceError::QueueFull { .. } => "queue_full",
            ServiceError::ArmOffline(_) => "arm_offline",
            ServiceError::CameraOffline(_) => "camera_offline",
            ServiceError::Timeout(_) => "timeout",
            ServiceError::Brain(b) => match b {
                BrainError::NoModel | BrainError::NotReady(_) => "no_model",
                BrainError::UnknownModel { .. } => "unknown_model",
                BrainError::DamagedModel { .. } => "model_damaged",
                BrainError::UnknownTrial { .. } => "unknown_trial",
                BrainError::TrialExists(_) => "trial_exists",
                BrainError::TrialInProgress(_) => "busy",
                BrainError::NoTrial => "no_trial",
                BrainError::Invalid(_) => "invalid_request",
                BrainError::Cancelled => "cancelled",
                BrainError::Unavailable(_) => "brain_unavailable",
                BrainError::Failed(_) => "brain_failed",
                BrainError::Storage(_) => "storage_failed",
            },
            ServiceError::Stopped(_) => "stopped",
            ServiceError::ShuttingDown => "shutting_down",
            ServiceError::Internal(_) => "internal",
        }
    }
}

impl From<ArmCommandError> for ServiceError {
    fn from(e: ArmCommandError) -> Self {
        match e {
            ArmCommandError::Limit(l) => ServiceError::Limit(l),
            ArmCommandError::Offline(d) => ServiceError::ArmOffline(d),
            ArmCommandError::Busy => ServiceError::Busy(e.to_string()),
            ArmCommandError::Timeout(_) => ServiceError::Timeout(e.to_string()),
            ArmCommandError::Failed(d) => ServiceError::ArmOffline(d),
        }
    }
}

impl From<CaptureError> for ServiceError {
    fn from(e: CaptureError) -> Self {
        match e {
            CaptureError::Offline(d) => ServiceError::CameraOffline(d),
            CaptureError::Timeout(_) => ServiceError::Timeout(e.to_string()),
        }
    }
}

impl From<EmbedError> for ServiceError {
    fn from(e: EmbedError) -> Self {
        match e {
            EmbedError::Model(m) => match m.as_ref() {
                VlmError::UnknownConcept(s) => ServiceError::UnknownConcept(s.clone()),
                VlmError::UnsupportedFrame(s) => ServiceError::CameraOffline(s.clone()),
                other => ServiceError::Internal(other.to_string()),
            },
            EmbedError::Busy => ServiceError::Busy(e.to_string()),
            EmbedError::Stopped => ServiceError::ShuttingDown,
        }
    }
}

impl From<BrainCallError> for ServiceError {
    fn from(e: BrainCallError) -> Self {
        match e {
            BrainCallError::Busy(_) => ServiceError::Busy(e.to_string()),
            BrainCallError::Stopped => ServiceError::ShuttingDown,
        }
    }
}

/// The parts a service runs: the hardware (or the simulator's faces of it), the
/// vision-language model, the brain, and the nominal geometric model τ is computed with.
pub struct ServiceParts {
    pub arm: Box<dyn Arm>,
    pub camera: Box<dyn Camera>,
    pub vlm: Box<dyn VisionLanguage>,
    pub brain: Box<dyn Brain>,
    /// The arm's nominal geometric model (gravity torques of the measured angles). It is
    /// the model the learner is allowed to know: the true body state stays hidden.
    pub arm_model: ArmModel,
    /// The simulated world behind a simulated arm and camera, for `POST /sim/state`.
    pub sim: Option<crate::sim::SharedWorld>,
}

/// Errors setting the service up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Vlm(#[from] VlmError),
    #[error(transparent)]
    Brain(#[from] BrainError),
    #[error(transparent)]
    Arm(#[from] crate::arm::ArmError),
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    #[error("{0}")]
    Unsupported(String),
}

/// Builds the parts the configuration names: the simulator's arm and camera on the wall
/// clock, the oracle VLM, and the SPNPB brain with its dataset store under `model.dir`.
pub fn build_parts(cfg: impl Into<Settings>) -> Result<ServiceParts, SetupError> {
    build_parts_on(cfg, Arc::new(crate::sim::clock::WallClock::new()))
}

/// [`build_parts`] with the simulator on `clock` (`gaze eval live` runs it on the service's
/// virtual clock, [`timing::TokioClock`]); real hardware ignores it.
pub fn build_parts_on(
    cfg: impl Into<Settings>,
    clock: Arc<dyn crate::sim::clock::Clock>,
) -> Result<ServiceParts, SetupError> {
    let cfg = &cfg.into();
    let sim;
    let (arm, camera, scene): (Box<dyn Arm>, Box<dyn Camera>, _) = match cfg.arm.kind {
        ArmKind::Sim => {
            let world = crate::sim::SimWorld::new(&cfg.sim, clock)?;
            let scene = world.scene.clone();
            let world = world.shared();
            sim = Some(world.clone());
            (
                Box::new(crate::sim::arm::SimArm::new(world.clone(), cfg.arm.limits.clone())),
                Box::new(crate::sim::camera::SimCamera::new(world)),
                Some(scene),
            )
        }
        ArmKind::Mycobot => {
            let mut mc = cfg.arm.mycobot.clone();
            mc.limits = cfg.arm.limits.clone();
            let driver = crate::arm::mycobot::MyCobotDriver::spawn(mc)?;
            let camera: Box<dyn Camera> = match cfg.camera.kind {
                CameraKind::V4l => Box::new(crate::camera::v4l::V4lCamera::new(cfg.camera.v4l.clone())?),
                CameraKind::Http => {
                    let http = cfg.camera.http.clone().ok_or_else(|| {
                        SetupError::Unsupported("camera.kind = \"http\" needs a [camera.http] table".into())
                    })?;
                    Box::new(crate::camera::http::HttpCamera::new(http)?)
                }
                CameraKind::Sim => {
                    return Err(SetupError::Unsupported("camera.kind = \"sim\" needs arm.kind = \"sim\"".into()))
                }
            };
            sim = None;
            (Box::new(driver), camera, None)
        }
    };
    let vlm: Box<dyn VisionLanguage> = match (cfg.vlm.kind, scene) {
        (VlmKind::Oracle, Some(scene)) => Box::new(crate::vlm::oracle::OracleVlm::new(&scene, cfg.vlm.oracle.clone())?),
        (VlmKind::Oracle, None) => {
            return Err(SetupError::Unsupported(
                "vlm.kind = \"oracle\" reads the simulator's object map and works only with arm.kind = \"sim\"; \
                 use vlm.kind = \"clip\" with a real camera"
                    .into(),
            ))
        }
        (VlmKind::Clip, _) => Box::new(
            crate::vlm::clip::Clip::load(&cfg.vlm.clip_dir)
                .map_err(|e| SetupError::Vlm(VlmError::Model(e.to_string())))?,
        ),
    };
    // tch's thread pool is process-wide; the brain is its main user.
    tch::set_num_threads(cfg.spnpb.threads);
    let brain: Box<dyn Brain> = Box::new(
        brain::spnpb::SpnpbBrain::open(&cfg.model.dir, vlm.dim(), cfg.spnpb.clone(), cfg.arm.limits.clone())?
            .with_live_dir(live::live_dir(cfg)),
    );
    Ok(ServiceParts { arm, camera, vlm, brain, arm_model: ArmModel::default(), sim })
}

/// JPEG snapshots of recent looks, for their snapshot URLs. Bounded.
#[derive(Debug)]
pub struct Snapshots {
    inner: Mutex<VecDeque<(u64, Bytes)>>,
    keep: usize,
}

impl Snapshots {
    pub fn new(keep: usize) -> Snapshots {
        Snapshots { inner: Mutex::new(VecDeque::new()), keep: keep.max(1) }
    }
    pub fn put(&self, id: u64, jpeg: Bytes) {
        let mut g = self.inner.lock().expect("snapshots");
        g.push_back((id, jpeg));
        while g.len() > self.keep {
            g.pop_front();
        }
    }
    pub fn get(&self, id: u64) -> Option<Bytes> {
        self.inner.lock().expect("snapshots").iter().find(|(i, _)| *i == id).map(|(_, b)| b.clone())
    }
}

/// Everything the API reaches: the handles of every task and the shared tables.
pub struct Core {
    /// The service's sections of the configuration.
    pub cfg: Settings,
    pub arm: ArmHandle,
    pub camera: CameraHandle,
    pub vlm: VlmHandle,
    pub brain: BrainHandle,
    pub events: Events,
    pub metrics: Metrics,
    pub jobs: Jobs,
    pub snapshots: Snapshots,
    /// The recent looks (`GET /looks`), kept across restarts.
    pub looks: looks::LookHistory,
    pub motion: MotionQueue,
    /// When the service started; sample and motion times count from here.
    pub started: Instant,
    /// The clock the tasks wait on.
    pub timing: Timing,
    /// The arm's nominal geometric model: τ of a sample is its gravity torques at θ.
    pub arm_model: ArmModel,
    /// Turns true once at shutdown; streams and tasks end on it.
    pub shutdown: watch::Receiver<bool>,
    pub ws_clients: AtomicUsize,
    pub stream_clients: AtomicUsize,
    /// The simulated world, when the arm and camera are simulated.
    pub sim: Option<crate::sim::SharedWorld>,
    /// How far the first start's recording and training are (`bootstrap`).
    pub first_start: bootstrap::FirstStart,
    /// The room sensor (`room`).
    pub room: watch::Receiver<room::RoomState>,
    /// The daemon's base URL once it listens (`server.public_url`, else its address): for
    /// absolute snapshot URLs in webhooks and Home Assistant's link to the control page.
    pub public_base: Arc<std::sync::OnceLock<String>>,
    /// Named views (`views`).
    pub presets: views::Presets,
    /// The views the arm was left at, for "back" and "again".
    pub views: views::ViewHistory,
    /// Privacy mode (`views`).
    pub privacy: views::Privacy,
    /// "Tell me when …" (`watches`).
    pub watches: watches::Watches,
    /// Rounds of views on a schedule (`patrols`).
    pub patrols: patrols::Patrols,
    /// The samples of normal use, kept (`live`).
    pub live: live::LiveKeeper,
    /// Guarded retraining (`retrain`).
    pub retrain: retrain::Retrainer,
    /// The visual memory (`memory`).
    pub memory: memory::Memory,
}

impl Core {
    /// Reports one epoch of a training job: its progress in the job table, and an event.
    pub fn report_training(&self, id: u64, model: &str, p: &brain::TrainProgress) {
        let frac = if p.epochs > 0 { f64::from(p.epoch) / f64::from(p.epochs) } else { 0.0 };
        self.jobs.update(id, |j| {
            j.progress = frac.clamp(0.0, 1.0);
            j.detail = format!("epoch {}/{}, loss {:.4}", p.epoch, p.epochs, p.loss);
        });
        self.events.send(events::Event::TrainingProgress {
            job: id,
            model: model.to_string(),
            epoch: p.epoch,
            epochs: p.epochs,
            loss: p.loss,
        });
    }

    /// A look's JPEG (the recent snapshots, then the looks gallery); `Ok(None)`: there is
    /// none. Every frame stored before privacy mode is read through these methods, and
    /// withheld (`423 privacy_mode`) while it is on; the files are kept for when it is off.
    pub fn look_jpeg(&self, id: u64) -> Result<Option<Bytes>, ServiceError> {
        self.privacy.refuse_stored()?;
        Ok(self.snapshots.get(id).or_else(|| self.looks.jpeg(id)))
    }

    /// A preset's thumbnail; withheld while privacy mode is on (see [`Core::look_jpeg`]).
    pub fn preset_thumbnail(&self, name: &str) -> Result<Bytes, ServiceError> {
        self.privacy.refuse_stored()?;
        self.presets.thumbnail(name)
    }

    /// A watch's snapshot; withheld while privacy mode is on (see [`Core::look_jpeg`]).
    pub fn watch_snapshot(&self, id: u64) -> Result<Bytes, ServiceError> {
        self.privacy.refuse_stored()?;
        self.watches.snapshot(id)
    }

    /// A patrol's snapshot; withheld while privacy mode is on (see [`Core::look_jpeg`]).
    pub fn patrol_snapshot(&self, name: &str, id: u64) -> Result<Bytes, ServiceError> {
        self.privacy.refuse_stored()?;
        self.patrols.snapshot(name, id)
    }

    /// Seconds since the service started.
    pub fn uptime(&self, at: Instant) -> f64 {
        at.saturating_duration_since(self.started).as_secs_f64()
    }

    /// The gauges `GET /metrics` shows.
    pub fn gauges(&self) -> Gauges {
        let arm = self.arm.snapshot();
        let view = self.brain.view();
        let live = self.live.status();
        let room = self.room.borrow().clone();
        let memory = self.memory.status();
        Gauges {
            arm_up: arm.status == ArmStatus::Online,
            camera_up: self.camera.status().0 == CameraStatus::Online,
            arm_moving: arm.moving,
            pb_buffer_len: view.pb.buffer_len,
            pb_updates: view.pb.updates,
            model_loaded: view.model.is_some(),
            motion_queue: self.motion.waiting(),
            ws_clients: self.ws_clients.load(std::sync::atomic::Ordering::Relaxed),
            stream_clients: self.stream_clients.load(std::sync::atomic::Ordering::Relaxed),
            live_samples: live.samples,
            live_bytes: live.bytes,
            memory_frames: memory.frames,
            memory_file_bytes: memory.file_bytes,
            memory_written: memory.written,
            memory_dropped: memory.dropped,
            room_familiarity: room.familiarity,
            room_best_nll: room.best_trained_nll,
            room_threshold: room.threshold,
        }
    }
}

/// A running service: the core and the tasks and threads behind it.
pub struct Service {
    core: Arc<Core>,
    shutdown_tx: Arc<watch::Sender<bool>>,
    threads: Vec<(&'static str, JoinHandle<()>)>,
    actors: Vec<(&'static str, ActorRun)>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Service {
    /// Starts every task on the wall clock. Must be called inside a tokio runtime.
    pub fn start(cfg: impl Into<Settings>, parts: ServiceParts) -> Service {
        Service::start_with(cfg, parts, Timing::Real)
    }

    /// Starts every task on the given clock ([`Timing::Virtual`] needs a current-thread
    /// runtime with its clock paused, and simulated parts).
    pub fn start_with(cfg: impl Into<Settings>, parts: ServiceParts, timing: Timing) -> Service {
        Service::start_with_events(cfg, parts, timing, Events::new())
    }

    /// [`Service::start_with`] on `events`, which may be tapped already (the webhooks'
    /// outbox taps them before any task can send one).
    pub fn start_with_events(cfg: impl Into<Settings>, parts: ServiceParts, timing: Timing, events: Events) -> Service {
        let cfg: Settings = cfg.into();
        let room_events = events.subscribe();
        let (room_tx, room_rx) = watch::channel(room::RoomState { familiar: true, ..Default::default() });
        let (shutdown_tx, shutdown) = watch::channel(false);
        let (arm, arm_run) =
            ArmHandle::spawn(parts.arm, cfg.arm.limits.clone(), cfg.service.arm_poll_hz, events.clone(), timing);
        // Read before the camera's first frame: a restart never uncovers it.
        let privacy = views::Privacy::open(&cfg.model.dir);
        let (camera, camera_run) = CameraHandle::spawn(
            parts.camera,
            cfg.service.camera_fps,
            cfg.service.jpeg_quality,
            privacy.flag(),
            events.clone(),
            timing,
        );
        let (vlm, _vlm_thread) = VlmHandle::spawn(parts.vlm, cfg.vlm.text_cache, timing);
        let (brain, brain_thread) = BrainHandle::spawn(parts.brain, timing);
        let (motion, motion_rx) = MotionQueue::new(cfg.service.motion_queue);
        motion.set_privacy_flag(privacy.flag());
        let presets_dir = cfg.model.dir.join("presets");
        let (watches_dir, max_watches) = (cfg.model.dir.join("watches"), cfg.service.max_watches);
        let looks = looks::LookHistory::open(&cfg.looks_dir(), cfg.service.keep_looks);
        let patrols = patrols::Patrols::open(
            &cfg.model.dir.join("patrols"),
            cfg.service.max_patrols,
            cfg.service.patrol_snapshots,
            cfg.service.patrol_snapshots_mb.saturating_mul(1 << 20),
        );
        let live = live::LiveKeeper::start(&cfg);
        let memory = memory::Memory::start(&cfg, privacy.flag());
        let core = Arc::new(Core {
            jobs: Jobs::open(cfg.service.keep_jobs, &cfg.model.dir.join("jobs.json"), looks.last_id()),
            looks,
            snapshots: Snapshots::new(cfg.service.keep_snapshots),
            cfg,
            arm,
            camera,
            vlm,
            brain,
            events,
            metrics: Metrics::default(),
            motion,
            started: Instant::now(),
            timing,
            arm_model: parts.arm_model,
            shutdown,
            ws_clients: AtomicUsize::new(0),
            stream_clients: AtomicUsize::new(0),
            sim: parts.sim,
            first_start: bootstrap::FirstStart::default(),
            room: room_rx,
            public_base: Arc::default(),
            presets: views::Presets::open(&presets_dir),
            views: views::ViewHistory::default(),
            privacy,
            watches: watches::Watches::open(&watches_dir, max_watches),
            patrols,
            retrain: retrain::Retrainer::default(),
            live,
            memory,
        });
        let tasks = vec![
            tokio::spawn(motion::run_worker(core.clone(), motion_rx)),
            tokio::spawn(collector::run(core.clone())),
            tokio::spawn(signals::run(core.clone())),
            tokio::spawn(room::run(core.clone(), room_events, room_tx)),
            tokio::spawn(views::park_if_private(core.clone())),
            tokio::spawn(watches::run(core.clone())),
            tokio::spawn(patrols::run(core.clone())),
            tokio::spawn(retrain::run_policy(core.clone())),
            tokio::spawn(views::run_privacy_hours(core.clone())),
            tokio::spawn(views::run_privacy_store(core.clone())),
        ];
        let threads = vec![("brain", brain_thread)];
        Service {
            core,
            shutdown_tx: Arc::new(shutdown_tx),
            threads,
            actors: vec![("arm", arm_run), ("camera", camera_run)],
            tasks,
        }
    }

    /// The handles the API works with.
    pub fn core(&self) -> Arc<Core> {
        self.core.clone()
    }

    /// A receiver that turns true when shutdown begins.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shutdown_tx.subscribe()
    }

    /// A function that begins shutdown: streams, WebSockets, the motion worker and the
    /// collector end; call [`Service::shutdown`] afterwards to stop the arm and join.
    pub fn shutdown_trigger(&self) -> impl Fn() + Send + Sync + 'static {
        let tx = self.shutdown_tx.clone();
        let core = self.core.clone();
        move || {
            let _ = tx.send(true);
            core.motion.cancel_long();
        }
    }

    /// Stops motion, ends explorations and training, flushes the brain (and its store)
    /// and joins every thread.
    pub async fn shutdown(self) {
        let _ = self.shutdown_tx.send(true);
        self.core.motion.cancel_long();
        for t in self.tasks {
            let _ = t.await;
        }
        self.core.arm.shutdown().await;
        self.core.camera.shutdown();
        self.core.brain.shutdown();
        self.core.live.shutdown();
        self.core.memory.shutdown();
        for (name, a) in self.actors {
            if !a.join().await {
                tracing::error!("the {name} actor panicked");
            }
        }
        let threads = self.threads;
        let joined = tokio::task::spawn_blocking(move || {
            for (name, t) in threads {
                if t.join().is_err() {
                    tracing::error!("the {name} thread panicked");
                }
            }
        });
        if let Err(e) = joined.await {
            tracing::error!("joining the service threads: {e}");
        }
    }
}

/// Resolves once the shutdown signal has turned true (or its sender is gone).
pub async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}
