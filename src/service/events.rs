//! Events the service publishes to WebSocket clients (and to anything else that
//! subscribes): one `broadcast` channel, so a slow client loses old events rather than
//! holding the service up. A consumer that must see every event (the webhooks' outbox)
//! takes a [`Events::tap`] instead: an unbounded channel that never drops one.

use std::sync::{mpsc, Arc, Mutex};

use serde::Serialize;
use tokio::sync::broadcast;
use utoipa::ToSchema;

use super::brain::TrialInfo;

/// Something that happened in the service. `Quarantined`: a damaged trial or checkpoint
/// was moved to a quarantine folder (`entry`: where it lies now, and why).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    LookStarted {
        id: u64,
        instruction: String,
    },
    /// `score`/`sigma`: the prediction; `found`/`confidence`: the view actually seen;
    /// `optimization_ms`: the brain's compute for all attempts.
    LookDone {
        id: u64,
        instruction: String,
        joints: [f64; 4],
        score: f64,
        sigma: f64,
        found: bool,
        confidence: f64,
        attempts: usize,
        optimization_ms: f64,
        snapshot_url: String,
    },
    LookFailed {
        id: u64,
        code: String,
        message: String,
    },
    /// Every attempt of look `id` missed: the search scans `views` views (`from_memory` of
    /// them where the memory last saw it), for at most `max_s` seconds
    /// (`service::motion::search`).
    SearchStarted {
        id: u64,
        instruction: String,
        views: usize,
        from_memory: usize,
        max_s: f64,
    },
    /// The search of look `id` saw its `n`-th view of `of` (at `joints`): whether it showed
    /// what was asked for.
    SearchView {
        id: u64,
        n: usize,
        of: usize,
        joints: [f64; 4],
        found: bool,
        confidence: f64,
    },
    /// The search's `n`-th view of `of` showed it: the camera stays there.
    SearchFound {
        id: u64,
        n: usize,
        of: usize,
        joints: [f64; 4],
        confidence: f64,
        seconds: f64,
    },
    /// The search ended without finding it (`reason`: its budget, the coverage seen, a new
    /// request it gave way to, privacy mode, a stop), after `views` of `of` views.
    SearchNotFound {
        id: u64,
        views: usize,
        of: usize,
        seconds: f64,
        reason: String,
    },
    /// An operation was refused before it began (`service::ops`): which one, from which
    /// interface, the refusal's code and message, and what the user can do.
    OperationRefused {
        operation: String,
        via: super::ops::Via,
        code: String,
        message: String,
        hint: Option<String>,
    },
    PoseDone {
        id: u64,
        joints: [f64; 4],
    },
    PbUpdated {
        p: Vec<f32>,
        loss: f64,
        samples: usize,
        duration_ms: f64,
    },
    PbReset {
        p: Vec<f32>,
    },
    /// p jumped to the trained p_k of `trial`: the newest samples are explained clearly
    /// better by it (`loss`: their mean NLL there).
    PbJumped {
        trial: String,
        p: Vec<f32>,
        loss: f64,
    },
    ExploreStarted {
        job: u64,
        seconds: f64,
    },
    ExploreDone {
        job: u64,
        targets: usize,
        samples: u64,
    },
    TrialProgress {
        job: u64,
        trial: String,
        samples: usize,
        elapsed_s: f64,
        seconds: f64,
    },
    TrialDone {
        job: u64,
        trial: TrialInfo,
    },
    TrainingProgress {
        job: u64,
        model: String,
        epoch: u32,
        epochs: u32,
        loss: f64,
    },
    TrainingDone {
        job: u64,
        model: String,
        final_loss: f64,
    },
    TrainingFailed {
        job: u64,
        model: String,
        message: String,
    },
    ModelActivated {
        model: String,
    },
    /// A guarded retraining began (`service::brain::retrain`): `reason` says what set it off.
    RetrainStarted {
        job: u64,
        model: String,
        reason: String,
    },
    /// A retrained candidate passed the gate and became the active model.
    ModelPromoted {
        job: u64,
        model: String,
        replaced: String,
        figures: Box<super::brain::GateFigures>,
    },
    /// A retrained candidate failed the gate (`reasons`) and was deleted; the active model
    /// stays.
    CandidateRejected {
        job: u64,
        model: String,
        reasons: Vec<String>,
        figures: Box<super::brain::GateFigures>,
    },
    Quarantined {
        entry: String,
    },
    ArmOnline,
    ArmOffline {
        detail: String,
    },
    CameraOnline,
    CameraOffline {
        detail: String,
    },
    MotionStopped,
    /// The room looks like another trained state than before (`trial`: the trained state
    /// the online p settled nearest), or like none of them (`familiar` false: the mean NLL
    /// of the ring buffer, `familiarity`, crossed `room.unfamiliar_nll`). See
    /// `service::brain::room`.
    RoomChanged {
        previous: Option<String>,
        trial: Option<String>,
        familiar: bool,
        familiarity: Option<f64>,
        reason: String,
    },
    /// The room has looked like no trained state for `room.novel_after_s`: even the best
    /// trained p_k explains the buffer worse than the threshold (`service::brain::room`).
    RoomNovel {
        familiarity: f64,
        best_trained: Option<String>,
        best_trained_nll: Option<f64>,
        threshold: f64,
        for_s: f64,
    },
    /// A preset was saved (`replaced`: one of that name existed), renamed or deleted.
    PresetSaved {
        name: String,
        joints: [f64; 4],
        replaced: bool,
    },
    PresetRenamed {
        from: String,
        to: String,
    },
    PresetDeleted {
        name: String,
    },
    /// A watch's condition came true (`score` ≥ `threshold`); `snapshot_url`: the frame.
    WatchFired {
        id: u64,
        condition: String,
        score: f64,
        threshold: f64,
        fires: u32,
        snapshot_url: String,
    },
    WatchCreated {
        id: u64,
        instruction: String,
        condition: String,
    },
    /// A watch ended (its time or count) or was cancelled (`reason`).
    WatchEnded {
        id: u64,
        reason: String,
    },
    /// A patrol was made (`stops`: how many) or deleted.
    PatrolCreated {
        name: String,
        stops: usize,
    },
    PatrolDeleted {
        name: String,
    },
    /// A patrol's run began (`reason`: "scheduled" or "asked").
    PatrolStarted {
        name: String,
        run: u32,
        stops: usize,
        reason: String,
    },
    /// A direct request took the arm; the run goes on after `service.watch_pause_s`.
    PatrolPaused {
        name: String,
        run: u32,
        reason: String,
    },
    /// A stop's frame was kept (`snapshot_url`).
    PatrolSnapshot {
        name: String,
        run: u32,
        stop: usize,
        instruction: String,
        snapshot_url: String,
    },
    /// A run ended: `snapshots` of `stops` taken; `result` says how it went.
    PatrolFinished {
        name: String,
        run: u32,
        snapshots: usize,
        stops: usize,
        result: String,
    },
    /// Keeping the samples of normal use (`service::brain::live`) was turned on or off.
    LiveKeeping {
        keep: bool,
    },
    /// A question to the visual memory was answered (`service::memory`): `seen` whether a
    /// remembered frame counts as showing it; the newest such frame's id, time (Unix
    /// seconds and RFC 3339), joints, confidence and thumbnail; `text` the answer in words.
    MemoryAnswered {
        query: String,
        via: super::ops::Via,
        seen: bool,
        frame: Option<i64>,
        t: Option<f64>,
        at: Option<String>,
        joints: Option<[f64; 4]>,
        confidence: Option<f64>,
        thumbnail_url: Option<String>,
        text: String,
    },
    /// Remembered frames were forgotten (`before`: those seen before that Unix time; none:
    /// all).
    MemoryForgotten {
        forgotten: usize,
        before: Option<f64>,
    },
    /// Privacy mode turned on (the arm parked, the camera covered) or off.
    PrivacyChanged {
        on: bool,
    },
    /// Privacy mode was switched (`on`: to what) and is in force, but `privacy.json` could
    /// not be written (`message`: why, and what a restart would start with); it is
    /// written again every few seconds.
    PrivacyStoreFailed {
        on: bool,
        message: String,
    },
    /// A chat bot accepted a command (`integrations::chat`): who sent it, where, and what.
    ChatCommand {
        platform: String,
        user: String,
        place: String,
        command: String,
        instruction: Option<String>,
    },
}

/// Events kept for a subscriber that falls behind.
pub const EVENT_BACKLOG: usize = 256;

/// The sending side; cloning it is cheap.
#[derive(Clone)]
pub struct Events {
    tx: broadcast::Sender<Event>,
    taps: Arc<Mutex<Vec<mpsc::Sender<Event>>>>,
}

impl Events {
    pub fn new() -> Events {
        Events { tx: broadcast::channel(EVENT_BACKLOG).0, taps: Arc::default() }
    }
    /// Publishes an event (dropped when nobody listens). Never blocks: a tap is unbounded.
    pub fn send(&self, e: Event) {
        {
            let mut taps = self.taps.lock().expect("event taps");
            if !taps.is_empty() {
                taps.retain(|t| t.send(e.clone()).is_ok());
            }
        }
        let _ = self.tx.send(e);
    }
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.tx.subscribe()
    }
    /// Every event sent from now on, in order, none dropped (a plain thread can block on
    /// it). The tap goes when its receiver is dropped.
    pub fn tap(&self) -> mpsc::Receiver<Event> {
        let (tx, rx) = mpsc::channel();
        self.taps.lock().expect("event taps").push(tx);
        rx
    }
}

impl Default for Events {
    fn default() -> Self {
        Self::new()
    }
}
