//! The service's own sections of the configuration, and [`Settings`]: the sections the
//! service reads, and nothing else (`[server]`, `[mqtt]`, the webhooks and the chat bots
//! belong to the API and the integrations). `crate::config::Config` is the whole file; it
//! hands each part its own sections (`Settings::from(&config)`).

use serde::{Deserialize, Serialize};

use crate::arm::ArmConfig;
use crate::camera::CameraConfig;
use crate::sim::SimConfig;
use crate::spnpb::SpnpbConfig;
use crate::vlm::VlmConfig;

/// What the service reads of the configuration: the devices' sections (arm, simulator,
/// camera, VLM), the model's and the service's own, and the continual-learning ones.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Settings {
    pub arm: ArmConfig,
    pub sim: SimConfig,
    pub camera: CameraConfig,
    pub vlm: VlmConfig,
    pub model: ModelConfig,
    pub service: ServiceConfig,
    pub spnpb: SpnpbConfig,
    /// The PB as a room-state sensor (`room.changed`).
    pub room: super::brain::room::RoomConfig,
    /// Keeping the samples of normal use (`service::brain::live`).
    pub live: super::brain::live::LiveConfig,
    /// Guarded retraining on the live data (`service::brain::retrain`).
    pub retrain: super::brain::retrain::RetrainConfig,
    /// The visual memory (`service::memory`).
    pub memory: super::memory::MemoryConfig,
}

impl Settings {
    /// The folder of the kept looks (`service.looks_dir`, else `<model.dir>/looks`).
    pub fn looks_dir(&self) -> std::path::PathBuf {
        self.service.looks_dir.clone().unwrap_or_else(|| self.model.dir.join("looks"))
    }
}

impl From<&Settings> for Settings {
    fn from(s: &Settings) -> Settings {
        s.clone()
    }
}

/// `[model]`: where SPNPB models live and which one the daemon starts with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Folder of trained models and the dataset.
    pub dir: std::path::PathBuf,
    /// Model to activate at start; the most recent one when unset.
    pub name: Option<String>,
    /// On a first start with no model: record trials (in the simulator, one per
    /// environment × body state) and train a model named `bootstrap_name`.
    pub train_on_start: bool,
    /// Length of each bootstrap trial, seconds. Default 100, the paper's (see
    /// `docs/results.md`, "The daemon itself", for what shorter trials cost).
    pub bootstrap_trial_s: f64,
    /// Name of the model the bootstrap trains.
    pub bootstrap_name: String,
    /// Most epochs of the bootstrap training (early stopping usually ends it sooner).
    pub bootstrap_epochs: u32,
    /// At a start with no p stored for the active model, the arm explores this many random
    /// poses so that p can be estimated from what the camera sees (the PB updater's evidence
    /// rule). Default 8 (the evidence window's 24 samples at 3 per pose); 0: p starts at 0.
    pub estimate_poses: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            dir: "models".into(),
            name: None,
            train_on_start: true,
            bootstrap_trial_s: 100.0,
            bootstrap_name: "bootstrap".into(),
            bootstrap_epochs: 400,
            estimate_poses: 8,
        }
    }
}

/// `[service]`: timing and bounds of the daemon's tasks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// Wait after the arm reports it stopped, before a frame counts as settled, ms
    /// (the low-rigidity links ring for a while after the servos stop).
    pub settle_ms: u64,
    /// Longest a single motion may take before it counts as failed, seconds.
    pub move_timeout_s: f64,
    /// Motion requests (`/look`, `/pose`) that may wait behind the running one; one more
    /// answers 429.
    pub motion_queue: usize,
    /// Rate of the collector, Hz (the paper's 10 Hz). It samples only while the arm holds a
    /// target, settled (`service::motion::collector`).
    pub collect_hz: f64,
    /// Samples the collector takes at most per target the arm holds. Default 3, as the
    /// training collection's one to three per pose.
    pub samples_per_pose: usize,
    /// Rate the camera task captures at, Hz.
    pub camera_fps: f64,
    /// Rate the arm actor reads the joints at, Hz.
    pub arm_poll_hz: f64,
    /// JPEG quality of snapshots and the stream, 1–100.
    pub jpeg_quality: u8,
    /// Longest instruction accepted, characters.
    pub max_instruction_chars: usize,
    /// Longest exploration or trial one request may ask for, seconds.
    pub max_explore_s: f64,
    /// Snapshots of recent looks kept for their snapshot URLs.
    pub keep_snapshots: usize,
    /// Finished jobs kept for `GET /jobs/{id}`.
    pub keep_jobs: usize,
    /// Recent looks kept for `GET /looks` (record and snapshot), across restarts.
    pub keep_looks: usize,
    /// Folder of the kept looks; `<model.dir>/looks` when unset.
    pub looks_dir: Option<std::path::PathBuf>,
    /// Folder of the webhooks' outbox; `<model.dir>/webhooks` when unset.
    pub webhooks_dir: Option<std::path::PathBuf>,
    /// Where privacy mode parks the arm, joints 1–4, deg. Default [0, −45, −22.5, −22.5]:
    /// the camera faces the desk straight down (nominal kinematics), away from the room.
    pub privacy_joints: [f64; 4],
    /// Watches put their checks off, and patrols pause, for this long after a direct
    /// request (a look, a pose, a preset), seconds.
    pub watch_pause_s: f64,
    /// Most active watches; one more answers 429.
    pub max_watches: usize,
    /// Most patrols; one more answers 429.
    pub max_patrols: usize,
    /// Patrol snapshots kept (all patrols together); the oldest go first.
    pub patrol_snapshots: usize,
    /// Disk the patrol snapshots may take, MiB; the oldest go first.
    pub patrol_snapshots_mb: u64,
    /// Privacy hours, local time of the daemon (its `TZ`), e.g. `["22:00-07:00"]`: privacy
    /// mode turns on as each window begins and off as it ends, unless someone turned it
    /// off meanwhile (then it stays off until the next window). Default none.
    pub privacy_hours: Vec<String>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            settle_ms: 600,
            move_timeout_s: 20.0,
            motion_queue: 4,
            collect_hz: 10.0,
            samples_per_pose: 3,
            camera_fps: 15.0,
            arm_poll_hz: 50.0,
            jpeg_quality: 85,
            max_instruction_chars: 200,
            max_explore_s: 600.0,
            keep_snapshots: 32,
            keep_jobs: 256,
            keep_looks: 64,
            looks_dir: None,
            webhooks_dir: None,
            privacy_joints: PRIVACY_JOINTS,
            watch_pause_s: 30.0,
            max_watches: 8,
            max_patrols: 8,
            patrol_snapshots: 500,
            patrol_snapshots_mb: 200,
            privacy_hours: vec![],
        }
    }
}

/// The default privacy pose (see `ServiceConfig::privacy_joints`).
pub const PRIVACY_JOINTS: [f64; 4] = [0.0, -45.0, -22.5, -22.5];
