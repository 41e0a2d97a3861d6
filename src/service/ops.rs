//! The operations layer: every thing a user can ask of the daemon, written once, with a
//! typed outcome and a typed refusal ([`ServiceError`]: a stable code, a message, and
//! [`Refusal::hint`], what the user can do about it). The HTTP handlers (`crate::api`),
//! the MQTT commands and the chat commands (`crate::integrations`) call these functions
//! directly; none of them builds a request to its own daemon. How a refusal is shown is
//! each interface's business — the HTTP status of a code is decided in `api/error.rs`
//! alone — but every refusal is also an [`Event::OperationRefused`] on the one event
//! stream, so the page, webhooks, MQTT and the chat that asked all see it.
//!
//! Reads (state, snapshots, lists) are not operations: they cannot be refused for
//! anything but a missing object and are read from the handles directly.

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use tokio::sync::oneshot;
use utoipa::ToSchema;

use super::brain::{BrainError, PbReset, TrainRequest, TrialSpec};
use super::events::Event;
use super::jobs::JobKind;
use super::motion::{LookResult, MotionJob, PoseResult};
use super::{Core, ServiceError};
use crate::arm::{ArmStatus, N_CONTROLLED};
use crate::camera::CameraStatus;

/// The interface an operation came from (for its events and log lines).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Via {
    /// `/api/v1` (curl, the control page, `gaze look`, Home Assistant's REST commands).
    Http,
    /// An MQTT command topic (Home Assistant's entities).
    Mqtt,
    Telegram,
    Slack,
    Discord,
    /// The daemon itself (privacy hours, a watch, the retraining policy).
    Daemon,
}

impl Via {
    pub fn as_str(self) -> &'static str {
        match self {
            Via::Http => "http",
            Via::Mqtt => "mqtt",
            Via::Telegram => "telegram",
            Via::Slack => "slack",
            Via::Discord => "discord",
            Via::Daemon => "daemon",
        }
    }
}

/// A refused operation as every interface shows it: what was asked, the code, the
/// message and what the user can do.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Refusal {
    pub operation: String,
    pub code: String,
    pub message: String,
    /// What the user can do about it, when there is something.
    pub hint: Option<String>,
}

impl Refusal {
    pub fn of(operation: &str, e: &ServiceError) -> Refusal {
        Refusal { operation: operation.into(), code: e.code().into(), message: e.to_string(), hint: Refusal::hint(e) }
    }

    /// What the user can do about a refusal, in words every interface can show.
    pub fn hint(e: &ServiceError) -> Option<String> {
        let s = match e {
            ServiceError::Privacy(_) => {
                "turn privacy mode off: /privacy off in a chat, Home Assistant's privacy switch, or \
                 POST /api/v1/privacy {\"on\": false}"
            }
            ServiceError::QueueFull { .. } => "wait for the arm to finish what it is doing, then ask again",
            ServiceError::Busy(_) => "wait for the running job to finish (or stop it), then ask again",
            ServiceError::ArmOffline(_) => "check the arm's cable and power; the daemon reconnects by itself",
            ServiceError::CameraOffline(_) => "check the camera; the daemon reconnects by itself",
            ServiceError::UnknownConcept(_) => "say it with other words, or name an object the camera can see",
            ServiceError::Limit(_) => "ask for angles within the joints' limits (GET /api/v1/state lists them)",
            ServiceError::Brain(BrainError::NoModel | BrainError::NotReady(_)) => {
                "wait for the first start to finish training, or train a model (POST /api/v1/train)"
            }
            _ => return None,
        };
        Some(s.to_string())
    }
}

/// An instruction checked once, at the edge: trimmed, 1 to `max` characters, no control
/// characters. Every interface parses the text it got into one before asking.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Instruction(String);

impl Instruction {
    pub fn parse(text: &str, max: usize) -> Result<Instruction, ServiceError> {
        let t = text.trim();
        let n = t.chars().count();
        if n == 0 {
            return Err(ServiceError::InvalidInstruction(format!(
                "the instruction is empty; say what to look at, e.g. \"find the mug\" (1–{max} characters)"
            )));
        }
        if n > max {
            return Err(ServiceError::InvalidInstruction(format!(
                "the instruction has {n} characters; at most {max} are allowed"
            )));
        }
        if super::motion::instruction::has_control(t) {
            return Err(ServiceError::InvalidInstruction(
                "the instruction contains control characters; send plain text".into(),
            ));
        }
        Ok(Instruction(t.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn into_string(self) -> String {
        self.0
    }
}

/// A motion job queued: its id, its place in the queue, and its result to come.
pub struct Pending<T> {
    pub id: u64,
    pub kind: JobKind,
    pub position: usize,
    result: oneshot::Receiver<Result<T, ServiceError>>,
}

/// A queued job after waiting for it.
pub enum Waited<T> {
    Done(T),
    /// Still running when the wait ended: follow the job.
    Running {
        id: u64,
        kind: JobKind,
        position: usize,
    },
}

impl<T> Pending<T> {
    pub fn new(id: u64, kind: JobKind, position: usize, result: oneshot::Receiver<Result<T, ServiceError>>) -> Self {
        Pending { id, kind, position, result }
    }

    /// Waits for the result, at most `budget` (`None`: until it ends).
    pub async fn wait(self, budget: Option<Duration>) -> Result<Waited<T>, ServiceError> {
        let Pending { id, kind, position, result } = self;
        let r = match budget {
            Some(b) => match tokio::time::timeout(b, result).await {
                Ok(r) => r,
                Err(_) => return Ok(Waited::Running { id, kind, position }),
            },
            None => result.await,
        };
        match r {
            Ok(Ok(v)) => Ok(Waited::Done(v)),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(ServiceError::ShuttingDown),
        }
    }

    /// Waits until it ends.
    pub async fn result(self) -> Result<T, ServiceError> {
        match self.wait(None).await? {
            Waited::Done(v) => Ok(v),
            Waited::Running { .. } => unreachable!("an unbounded wait ends with the job"),
        }
    }
}

/// What an instruction came to.
pub enum Instructed {
    /// A look (the VLM's), or a view the instruction layer resolved (a preset, a relative
    /// move, back): queued.
    Look(Pending<LookResult>),
    /// "Save this view as …": saved at once (`replaced`: a preset of that name was there).
    Saved { preset: super::views::Preset, replaced: bool },
    /// "Tell me when …": a watch started.
    Watching(super::schedule::watches::Watch),
    /// "Where did you last see …?": the visual memory's answer.
    Recalled(super::memory::MemoryAnswer),
}

/// A refusal made visible: an [`Event::OperationRefused`] and a log line, then the error
/// back to the caller.
fn refused<T>(core: &Core, via: Via, operation: &str, r: Result<T, ServiceError>) -> Result<T, ServiceError> {
    if let Err(e) = &r {
        if !matches!(e, ServiceError::ShuttingDown) {
            tracing::info!("{operation} refused ({}): {} [{}]", via.as_str(), e, e.code());
            let r = Refusal::of(operation, e);
            core.events.send(Event::OperationRefused {
                operation: r.operation,
                via,
                code: r.code,
                message: r.message,
                hint: r.hint,
            });
        }
    }
    r
}

fn arm_ready(core: &Core) -> Result<(), ServiceError> {
    match core.arm.snapshot().status {
        ArmStatus::Online => Ok(()),
        ArmStatus::Offline(d) => Err(ServiceError::ArmOffline(d)),
    }
}

fn camera_ready(core: &Core) -> Result<(), ServiceError> {
    match core.camera.status().0 {
        CameraStatus::Online => Ok(()),
        CameraStatus::Offline(d) => Err(ServiceError::CameraOffline(d)),
    }
}

/// A name of a trial or model: 1–64 letters, digits, '.', '_' or '-', not starting with '.'.
pub fn check_name(what: &str, name: &str) -> Result<(), ServiceError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok {
        Ok(())
    } else {
        Err(ServiceError::InvalidName(format!(
            "{what} name \"{name}\" is not allowed: use 1–64 letters, digits, '.', '_' or '-' (not starting with '.')"
        )))
    }
}

/// A duration in seconds within (0, max].
pub fn check_seconds(seconds: f64, max: f64) -> Result<(), ServiceError> {
    if seconds.is_finite() && seconds > 0.0 && seconds <= max {
        Ok(())
    } else {
        Err(ServiceError::OutOfRange(format!("seconds {} must be a number in (0, {max}]", short_number(seconds))))
    }
}

/// A number as a message shows it: exponent notation when very large or small.
pub fn short_number(x: f64) -> String {
    if x.is_finite() && x != 0.0 && !(1e-4..1e9).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Labels: at most 16, keys and values 1–64 characters.
pub fn check_labels(labels: &std::collections::BTreeMap<String, String>) -> Result<(), ServiceError> {
    if labels.len() > 16 {
        return Err(ServiceError::InvalidField(format!("{} labels given; at most 16 are allowed", labels.len())));
    }
    for (k, v) in labels {
        if k.is_empty() || k.chars().count() > 64 || v.chars().count() > 64 {
            return Err(ServiceError::InvalidField(format!(
                "label \"{k}\": keys must be 1–64 characters and values at most 64"
            )));
        }
    }
    Ok(())
}

/// The camera's latest frame (the privacy frame while privacy mode is on): a read every
/// interface shares.
pub fn camera_frame(core: &Core) -> Result<axum::body::Bytes, ServiceError> {
    camera_ready(core)?;
    let shot = core.camera.latest().ok_or_else(|| ServiceError::CameraOffline("no frame yet".into()))?;
    Ok(shot.jpeg())
}

// ---- looking -------------------------------------------------------------------------

/// An instruction in words ("look at the mug", "a little more to the left", a preset's
/// name, "save this view as door", "tell me when …"): the instruction layer first, then the
/// VLM's look.
pub async fn instruct(core: &Arc<Core>, via: Via, text: &str, inline_jpeg: bool) -> Result<Instructed, ServiceError> {
    let r = async {
        let instruction = Instruction::parse(text, core.cfg.service.max_instruction_chars)?;
        if let Some(what) = super::motion::instruction::memory_question(instruction.as_str()) {
            return Ok(Instructed::Recalled(recall_answer(core, via, &what, RECALL_LIMIT).await?));
        }
        use super::motion::{submit_instruction, Submitted};
        Ok(match submit_instruction(core, instruction.into_string(), inline_jpeg).await? {
            Submitted::Look(s) => Instructed::Look(Pending::new(s.id, JobKind::Look, s.position, s.result)),
            Submitted::Saved { preset, replaced } => Instructed::Saved { preset, replaced },
            Submitted::Watching(w) => Instructed::Watching(w),
        })
    }
    .await;
    refused(core, via, "look", r)
}

/// Goes to a preset (like the instruction "look at <name>").
/// The largest turn `POST /turn` takes, degrees each way (a tap on the picture asks for
/// at most half the field of view).
pub const MAX_TURN_DEG: f64 = 90.0;

/// Turns the view by angles through the camera's own axes: `right_deg` to the right
/// (negative: left), `up_deg` up (negative: down), clamped to the joints' working range as
/// the relative moves are, aimed through the point `motion::AIM_DISTANCE_MM` away in that
/// direction (parallax). The control page's tap on the picture.
pub fn turn(
    core: &Arc<Core>,
    via: Via,
    right_deg: f64,
    up_deg: f64,
    inline_jpeg: bool,
) -> Result<Pending<LookResult>, ServiceError> {
    let r = (|| {
        use super::motion::{submit_view, ViewTarget};
        for (name, v) in [("right_deg", right_deg), ("up_deg", up_deg)] {
            if !v.is_finite() || v.abs() > MAX_TURN_DEG {
                return Err(ServiceError::OutOfRange(format!(
                    "{name} must be a number of degrees within ±{MAX_TURN_DEG:.0} (it is {v})"
                )));
            }
        }
        core.privacy.refuse()?;
        core.views.touch_direct();
        let side = |v: f64, pos: &str, neg: &str| format!("{:.1}° {}", v.abs(), if v < 0.0 { neg } else { pos });
        let instruction = format!("turn {}, {}", side(right_deg, "right", "left"), side(up_deg, "up", "down"));
        let s = submit_view(core, instruction, ViewTarget::Turn { right_deg, up_deg }, inline_jpeg)?;
        Ok(Pending::new(s.id, JobKind::Look, s.position, s.result))
    })();
    refused(core, via, "turn", r)
}

pub fn go_preset(
    core: &Arc<Core>,
    via: Via,
    name: &str,
    inline_jpeg: bool,
) -> Result<Pending<LookResult>, ServiceError> {
    let r = (|| {
        use super::motion::{submit_view, ViewTarget};
        core.privacy.refuse()?;
        core.views.touch_direct();
        let p = core.presets.get(name)?;
        let instruction = format!("look at {}", p.name);
        let s = submit_view(core, instruction, ViewTarget::Preset(p.name), inline_jpeg)?;
        Ok(Pending::new(s.id, JobKind::Look, s.position, s.result))
    })();
    refused(core, via, "go_preset", r)
}

/// Moves the arm to joint angles (checked against the limits first).
pub fn pose(core: &Arc<Core>, via: Via, joints: [f64; N_CONTROLLED]) -> Result<Pending<PoseResult>, ServiceError> {
    let r = (|| {
        core.arm.limits().check(&joints)?;
        arm_ready(core)?;
        core.views.touch_direct();
        let id = core.jobs.create(JobKind::Pose, format!("pose {joints:?}"));
        let (tx, rx) = oneshot::channel();
        let submitted = tokio::time::Instant::now();
        let position = core
            .motion
            .submit(|position| MotionJob::Pose { id, u: joints, submitted, position, reply: Some(tx) })
            .inspect_err(|e| core.jobs.failed(id, e.code(), e.to_string()))?;
        Ok(Pending::new(id, JobKind::Pose, position, rx))
    })();
    refused(core, via, "pose", r)
}

/// Moves at random for `seconds`; the samples feed the PB updater. The job's id.
pub fn explore(core: &Arc<Core>, via: Via, seconds: f64) -> Result<u64, ServiceError> {
    let r = (|| {
        check_seconds(seconds, core.cfg.service.max_explore_s)?;
        arm_ready(core)?;
        let id = core.jobs.create(JobKind::Explore, format!("explore for {seconds} s"));
        core.motion
            .submit_long(
                id,
                JobKind::Explore,
                seconds,
                MotionJob::Explore { id, seconds, trial: None, max_targets: None },
            )
            .inspect_err(|e| core.jobs.failed(id, e.code(), e.to_string()))?;
        Ok(id)
    })();
    refused(core, via, "explore", r)
}

/// What stopping did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stopped {
    /// An exploration or trial was running and ended.
    pub ended_exploration: bool,
    /// Looks and poses cancelled: those waiting in the queue and the one running.
    pub cancelled: usize,
}

/// Ends an exploration or trial, cancels every look and pose running or waiting, and
/// stops the arm where it is.
pub async fn stop(core: &Arc<Core>, via: Via) -> Result<Stopped, ServiceError> {
    let r = async {
        let cancelled = core.motion.cancel_all();
        let ended = core.motion.cancel_long();
        core.arm.stop().await?;
        core.events.send(Event::MotionStopped);
        Ok(Stopped { ended_exploration: ended, cancelled })
    }
    .await;
    refused(core, via, "stop", r)
}

/// Resets p to 0 (`None`) or to a training trial's p_k. The new p.
pub async fn reset_pb(core: &Arc<Core>, via: Via, trial: Option<String>) -> Result<Vec<f32>, ServiceError> {
    let r = async {
        let to = match trial {
            Some(t) => PbReset::Trial(t),
            None => PbReset::Zero,
        };
        let p = core.brain.call(move |b| b.reset_pb(&to)).await??;
        core.events.send(Event::PbReset { p: p.clone() });
        Ok(p)
    }
    .await;
    refused(core, via, "reset_pb", r)
}

// ---- views: presets, privacy, watches, patrols ---------------------------------------

/// Saves the present view under a name (replacing a preset of that name).
pub async fn save_preset(core: &Arc<Core>, via: Via, name: &str) -> Result<(super::views::Preset, bool), ServiceError> {
    let r = super::motion::save_preset(core, name).await;
    refused(core, via, "save_preset", r)
}

/// Renames a preset.
pub fn rename_preset(core: &Arc<Core>, via: Via, name: &str, to: &str) -> Result<super::views::Preset, ServiceError> {
    let r = (|| {
        let to = super::motion::instruction::check_preset_name(to).map_err(|e| ServiceError::Invalid(e.to_string()))?;
        let old = core.presets.get(name)?;
        let p = core.presets.rename(name, &to)?;
        core.events.send(Event::PresetRenamed { from: old.name, to: p.name.clone() });
        Ok(p)
    })();
    refused(core, via, "rename_preset", r)
}

/// Deletes a preset; the preset as it was.
pub fn delete_preset(core: &Arc<Core>, via: Via, name: &str) -> Result<super::views::Preset, ServiceError> {
    let r = core.presets.delete(name).inspect(|p| core.events.send(Event::PresetDeleted { name: p.name.clone() }));
    refused(core, via, "delete_preset", r)
}

/// Turns privacy mode on (park the arm, cover the camera, refuse looks) or off.
pub async fn set_privacy(core: &Arc<Core>, via: Via, on: bool) -> Result<super::views::PrivacyReply, ServiceError> {
    let r = super::views::switch_privacy(core, on).await;
    refused(core, via, "privacy", r)
}

/// Starts a watch ("tell me when …").
pub fn add_watch(
    core: &Arc<Core>,
    via: Via,
    spec: super::schedule::watches::WatchSpec,
) -> Result<super::schedule::watches::Watch, ServiceError> {
    let r = super::schedule::watches::start(core, spec);
    refused(core, via, "add_watch", r)
}

/// Cancels a watch; the watch as it was.
pub fn cancel_watch(core: &Arc<Core>, via: Via, id: u64) -> Result<super::schedule::watches::Watch, ServiceError> {
    let r = core.watches.cancel(id).inspect(|_| core.events.send(Event::WatchEnded { id, reason: "cancelled".into() }));
    refused(core, via, "cancel_watch", r)
}

/// Makes a patrol.
pub fn add_patrol(
    core: &Arc<Core>,
    via: Via,
    spec: super::schedule::patrols::PatrolSpec,
) -> Result<super::schedule::patrols::Patrol, ServiceError> {
    let r = super::schedule::patrols::create(core, spec);
    refused(core, via, "add_patrol", r)
}

/// Deletes a patrol; the patrol as it was.
pub fn delete_patrol(core: &Arc<Core>, via: Via, name: &str) -> Result<super::schedule::patrols::Patrol, ServiceError> {
    let r = core.patrols.delete(name).inspect(|p| core.events.send(Event::PatrolDeleted { name: p.spec.name.clone() }));
    refused(core, via, "delete_patrol", r)
}

/// Runs a patrol now (after the one running, if any).
pub fn run_patrol(core: &Arc<Core>, via: Via, name: &str) -> Result<super::schedule::patrols::Patrol, ServiceError> {
    let r = core.privacy.refuse().and_then(|()| core.patrols.request_run(name));
    refused(core, via, "run_patrol", r)
}

// ---- learning: trials, training, models, live data -----------------------------------

/// Starts recording a trial (random motion for `seconds`). The job's id.
pub fn record_trial(
    core: &Arc<Core>,
    via: Via,
    name: String,
    labels: std::collections::BTreeMap<String, String>,
    seconds: f64,
) -> Result<u64, ServiceError> {
    let r = (|| {
        check_name("trial", &name)?;
        check_labels(&labels)?;
        check_seconds(seconds, core.cfg.service.max_explore_s)?;
        arm_ready(core)?;
        camera_ready(core)?;
        if core.brain.view().trials.iter().any(|t| t.name == name) {
            return Err(ServiceError::Brain(BrainError::TrialExists(name)));
        }
        let id = core.jobs.create(JobKind::Trial, format!("trial {name}"));
        let spec = TrialSpec { name, labels, seconds, hz: core.cfg.service.collect_hz };
        core.motion
            .submit_long(
                id,
                JobKind::Trial,
                seconds,
                MotionJob::Explore { id, seconds, trial: Some(spec), max_targets: None },
            )
            .inspect_err(|e| core.jobs.failed(id, e.code(), e.to_string()))?;
        Ok(id)
    })();
    refused(core, via, "record_trial", r)
}

/// Trains a new model from recorded trials, in the background. The job's id.
pub fn train(core: &Arc<Core>, via: Via, request: TrainRequest) -> Result<u64, ServiceError> {
    let r = (|| {
        check_name("model", &request.name)?;
        for t in &request.trials {
            check_name("trial", t)?;
        }
        if request.trials.len() > 10_000 {
            return Err(ServiceError::InvalidField("at most 10000 trials per training run".into()));
        }
        if request.epochs.is_some_and(|e| !(1..=100_000).contains(&e)) {
            return Err(ServiceError::OutOfRange("epochs must be within 1–100000".into()));
        }
        let view = core.brain.view();
        let known: Vec<&str> = view.trials.iter().filter(|t| !t.recording).map(|t| t.name.as_str()).collect();
        if let Some(missing) = request.trials.iter().find(|t| !known.contains(&t.as_str())) {
            return Err(ServiceError::Brain(BrainError::UnknownTrial {
                name: missing.clone(),
                known: if known.is_empty() {
                    "none (record one with POST /api/v1/trials)".into()
                } else {
                    known.join(", ")
                },
            }));
        }
        if known.is_empty() {
            return Err(ServiceError::Brain(BrainError::NoTrial));
        }
        if core.brain.is_training() {
            return Err(ServiceError::Busy("a model is being trained already; wait for its job to finish".into()));
        }
        let id = super::brain::training::create_job(core, format!("train {}", request.name));
        super::brain::training::spawn(core.clone(), id, request);
        Ok(id)
    })();
    refused(core, via, "train", r)
}

/// Starts a guarded retraining now. The job's id.
pub fn retrain(core: &Arc<Core>, via: Via, reason: &str) -> Result<u64, ServiceError> {
    let r = super::brain::retrain::start(core, reason.into());
    refused(core, via, "retrain", r)
}

/// Makes a trained model the active one (p restarts at 0).
pub async fn activate(core: &Arc<Core>, via: Via, name: &str, reason: &str) -> Result<(), ServiceError> {
    let r = async {
        check_name("model", name).map_err(|e| ServiceError::NotFound(e.to_string()))?;
        super::brain::models::activate(core, name, reason).await
    }
    .await;
    refused(core, via, "activate", r)
}

/// Makes the model that was active before the present one active again. Its name.
pub async fn rollback(core: &Arc<Core>, via: Via, reason: &str) -> Result<String, ServiceError> {
    let r = async {
        let v = core.brain.view();
        let name =
            super::brain::models::previous(&core.cfg.model.dir, v.model.as_deref(), &v.models).ok_or_else(|| {
                ServiceError::NotFound(
                    "there is no earlier model to go back to (GET /api/v1/models lists the activations)".into(),
                )
            })?;
        super::brain::models::activate(core, &name, reason).await?;
        Ok(name)
    }
    .await;
    refused(core, via, "rollback", r)
}

/// Turns keeping the samples of normal use on or off (stored; what is kept stays).
pub fn set_live(core: &Arc<Core>, via: Via, keep: bool) -> Result<super::brain::live::LiveStatus, ServiceError> {
    let r = core.live.set_keep(keep).map(|changed| {
        if changed {
            tracing::info!("live data: keeping {}", if keep { "on" } else { "off" });
            core.events.send(Event::LiveKeeping { keep });
        }
        core.live.status()
    });
    refused(core, via, "live", r)
}

// ---- the visual memory ---------------------------------------------------------------

/// Frames a memory question in words answers with ("where did you last see …?").
pub const RECALL_LIMIT: usize = 5;

/// Most frames `GET /memory?query=` answers with.
pub const MAX_RECALL_LIMIT: usize = 100;

/// Asks the visual memory where and when something was seen: the best-matching
/// remembered frames (`service::memory::query`: the frames that count as seen newest
/// first, then the rest by score), and a `memory.answered` event with the answer.
pub async fn recall(
    core: &Arc<Core>,
    via: Via,
    query: &str,
    limit: usize,
) -> Result<super::memory::MemoryAnswer, ServiceError> {
    let r = async {
        let q = Instruction::parse(query, core.cfg.service.max_instruction_chars)?;
        recall_answer(core, via, q.as_str(), limit).await
    }
    .await;
    refused(core, via, "recall", r)
}

async fn recall_answer(
    core: &Arc<Core>,
    via: Via,
    query: &str,
    limit: usize,
) -> Result<super::memory::MemoryAnswer, ServiceError> {
    if limit == 0 || limit > MAX_RECALL_LIMIT {
        return Err(ServiceError::OutOfRange(format!("limit {limit} must be within 1–{MAX_RECALL_LIMIT}")));
    }
    core.privacy.refuse_stored()?;
    core.memory.db()?;
    let t0 = std::time::Instant::now();
    let q = core.vlm.embed_text(query).await?;
    let text_ms = t0.elapsed().as_secs_f64() * 1e3;
    let a = super::memory::query(core, query, q, limit, text_ms).await?;
    let best = a.last_seen.as_ref();
    core.events.send(Event::MemoryAnswered {
        query: a.query.clone(),
        via,
        seen: best.is_some(),
        frame: best.map(|m| m.id),
        t: best.map(|m| m.t),
        at: best.map(|m| m.at.clone()),
        joints: best.map(|m| m.joints.commanded),
        confidence: best.map(|m| m.confidence),
        thumbnail_url: best.map(|m| m.thumbnail_url.clone()),
        text: a.sentence(),
    });
    Ok(a)
}

/// "Go there": moves to a remembered frame's joints (through the motion queue, as a
/// preset; the arm's limits are checked).
pub fn memory_go(core: &Arc<Core>, via: Via, id: i64, inline_jpeg: bool) -> Result<Pending<LookResult>, ServiceError> {
    let r = (|| {
        use super::motion::{submit_view, ViewTarget};
        core.privacy.refuse()?;
        let db = core.memory.db()?;
        let f = db.frame(id).map_err(|e| ServiceError::Internal(e.to_string()))?.ok_or_else(|| {
            ServiceError::NotFound(format!("there is no remembered frame {id} (forgotten, or never seen)"))
        })?;
        core.arm.limits().check(&f.commanded)?;
        core.views.touch_direct();
        let s = submit_view(
            core,
            format!("go to remembered frame {id}"),
            ViewTarget::Remembered { id, joints: f.commanded },
            inline_jpeg,
        )?;
        Ok(Pending::new(s.id, JobKind::Look, s.position, s.result))
    })();
    refused(core, via, "memory_go", r)
}

/// What forgetting did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct Forgotten {
    /// Frames deleted.
    pub forgotten: usize,
    /// Those seen before this Unix time (none: all of them).
    pub before: Option<f64>,
}

/// Forgets remembered frames: all, or those seen before `before` (Unix seconds). Works in
/// privacy mode too.
pub fn forget_memory(core: &Arc<Core>, via: Via, before: Option<f64>) -> Result<Forgotten, ServiceError> {
    let r = core.memory.forget(core, before).map(|forgotten| {
        tracing::info!(
            "visual memory: forgot {forgotten} frame(s){}",
            before.map(|b| format!(" seen before {}", super::memory::rfc3339(b))).unwrap_or_default()
        );
        core.events.send(Event::MemoryForgotten { forgotten, before });
        Forgotten { forgotten, before }
    });
    refused(core, via, "forget_memory", r)
}

/// The operations, by the name their refusals carry, and the interfaces that expose each
/// (`docs/ARCHITECTURE.md`'s table; a test here checks every one is in it).
pub const EXPOSED: &[(&str, &[Via])] = &[
    ("look", &[Via::Http, Via::Mqtt, Via::Telegram, Via::Slack, Via::Discord]),
    ("go_preset", &[Via::Http]),
    ("turn", &[Via::Http]),
    ("pose", &[Via::Http, Via::Mqtt, Via::Telegram, Via::Slack, Via::Discord]),
    ("explore", &[Via::Http, Via::Mqtt]),
    ("stop", &[Via::Http, Via::Mqtt, Via::Telegram, Via::Slack, Via::Discord]),
    ("reset_pb", &[Via::Http, Via::Mqtt]),
    ("save_preset", &[Via::Http]),
    ("rename_preset", &[Via::Http]),
    ("delete_preset", &[Via::Http]),
    ("privacy", &[Via::Http, Via::Mqtt, Via::Telegram, Via::Slack, Via::Discord]),
    ("add_watch", &[Via::Http]),
    ("cancel_watch", &[Via::Http, Via::Telegram, Via::Slack, Via::Discord]),
    ("add_patrol", &[Via::Http]),
    ("delete_patrol", &[Via::Http]),
    ("run_patrol", &[Via::Http]),
    ("record_trial", &[Via::Http]),
    ("train", &[Via::Http]),
    ("retrain", &[Via::Http]),
    ("activate", &[Via::Http]),
    ("rollback", &[Via::Http]),
    ("live", &[Via::Http]),
    ("recall", &[Via::Http, Via::Mqtt, Via::Telegram, Via::Slack, Via::Discord]),
    ("memory_go", &[Via::Http]),
    ("forget_memory", &[Via::Http]),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_instruction_is_checked_once_and_kept_trimmed() {
        assert_eq!(Instruction::parse("  look at the mug ", 100).unwrap().as_str(), "look at the mug");
        for bad in ["", "   ", "look\u{7}", &"x".repeat(101)] {
            let e = Instruction::parse(bad, 100).unwrap_err();
            assert_eq!(e.code(), "invalid_instruction", "{bad:?}");
        }
    }

    #[test]
    fn refusals_say_what_the_user_can_do() {
        let r = Refusal::of("look", &ServiceError::Privacy("privacy mode is on".into()));
        assert_eq!(r.code, "privacy_mode");
        assert!(r.hint.unwrap().contains("privacy"));
        assert_eq!(Refusal::of("look", &ServiceError::QueueFull { waiting: 8, capacity: 8 }).code, "queue_full");
        assert!(Refusal::of("train", &ServiceError::Internal("x".into())).hint.is_none());
    }

    #[test]
    fn every_operation_is_in_the_architecture_table() {
        let doc = include_str!("../../docs/ARCHITECTURE.md");
        let start = doc.find("## Operations").expect("the Operations section");
        let section = &doc[start..start + doc[start..].find("\n## ").unwrap_or(doc.len() - start)];
        for (name, _) in EXPOSED {
            // The refusals' names for the functions `instruct`, `set_privacy` and `set_live`.
            let op = match *name {
                "look" => "instruct",
                "privacy" => "set_privacy",
                "live" => "set_live",
                other => other,
            };
            assert!(section.contains(&format!("`{op}`")), "{op} is not in docs/ARCHITECTURE.md's operations table");
        }
    }

    #[test]
    fn names_and_seconds_are_checked() {
        assert!(check_name("trial", "E0-B0").is_ok());
        assert_eq!(check_name("trial", ".hidden").unwrap_err().code(), "invalid_name");
        assert_eq!(check_seconds(f64::NAN, 10.0).unwrap_err().code(), "out_of_range");
        assert!(check_seconds(10.0, 10.0).is_ok());
    }
}
