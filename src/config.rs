//! Configuration: defaults in code, then a TOML file, then `GAZE_…` environment variables
//! (nested keys separated by `__`, e.g. `GAZE_SIM__ENV=E1`), then command-line flags.

use std::path::Path;

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};

use crate::arm::JointLimits;
use crate::sim::SimConfig;
// The sections whose owners define them, under their old names here too.
pub use crate::api::server::ServerConfig;
pub use crate::vlm::{VlmConfig, VlmKind};

/// Which arm backend drives the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ArmKind {
    /// The simulated low-rigidity arm (the embedded default).
    #[default]
    Sim,
    /// A MyCobot 280 on a serial port.
    Mycobot,
}

/// `[arm]`: the backend and the limits every motion passes through.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmConfig {
    pub kind: ArmKind,
    /// Limits of every motion; the MyCobot driver enforces the same limits again.
    pub limits: JointLimits,
    /// Speed of motions, 1–100.
    pub speed: u8,
    /// The serial driver (`kind = "mycobot"`); its own `limits` key is replaced by
    /// `arm.limits`, so there is one place to set them.
    pub mycobot: crate::arm::mycobot::MyCobotConfig,
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig {
            kind: ArmKind::Sim,
            limits: JointLimits::default(),
            speed: 60,
            mycobot: crate::arm::mycobot::MyCobotConfig::default(),
        }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub arm: ArmConfig,
    pub sim: SimConfig,
    pub server: ServerConfig,
    pub vlm: VlmConfig,
    pub model: ModelConfig,
    pub service: ServiceConfig,
    pub spnpb: SpnpbConfig,
    pub camera: CameraConfig,
    /// Home Assistant over MQTT (off unless `mqtt.url` is set).
    pub mqtt: crate::integrations::mqtt::MqttConfig,
    /// Outbound webhooks (`[[webhooks]]`).
    pub webhooks: Vec<crate::integrations::webhooks::WebhookConfig>,
    /// The PB as a room-state sensor (`room.changed`).
    pub room: crate::service::room::RoomConfig,
    /// Keeping the samples of normal use for continual learning (`service::live`).
    pub live: crate::service::live::LiveConfig,
    /// Continual learning: guarded retraining on the live data (`service::retrain`).
    pub retrain: crate::service::retrain::RetrainConfig,
    /// What the chat bots share (rate limit, home pose).
    pub chat: crate::integrations::chat::ChatConfig,
    /// Chat bots (each off unless its token, signing secret or public key is set).
    pub telegram: crate::integrations::chat::telegram::TelegramConfig,
    pub slack: crate::integrations::chat::slack::SlackConfig,
    pub discord: crate::integrations::chat::discord::DiscordConfig,
}

/// Which camera the daemon uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CameraKind {
    /// The simulated camera (needs `arm.kind = "sim"`).
    #[default]
    Sim,
    /// A V4L2 webcam (`[camera.v4l]`; build with `--features v4l`).
    V4l,
    /// A still-image or MJPEG URL (`[camera.http]`).
    Http,
}

/// `[camera]`: the camera backend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub kind: CameraKind,
    pub v4l: crate::camera::v4l::V4lConfig,
    pub http: Option<crate::camera::http::HttpCameraConfig>,
}

/// `[spnpb]`: training, the online PB updater and the view controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpnpbConfig {
    pub train: crate::spnpb::TrainConfig,
    pub pb: crate::spnpb::PbConfig,
    pub control: crate::spnpb::ControlConfig,
    /// Torch threads of the brain thread (1 is best on a shared 2-core machine).
    pub threads: i32,
}

impl Default for SpnpbConfig {
    fn default() -> Self {
        SpnpbConfig { train: Default::default(), pb: Default::default(), control: Default::default(), threads: 1 }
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
    /// target, settled (`service::collector`).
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

/// Errors reading the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("configuration file {0} does not exist")]
    Missing(String),
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

/// Variables taken verbatim as strings, whatever they look like (without `GAZE_`), and
/// their keys: the token, the MQTT user name and password, the chat bots' secrets.
const VERBATIM_ENV_KEYS: [(&str, &str); 8] = [
    ("SERVER__TOKEN", "server.token"),
    ("MQTT__USERNAME", "mqtt.username"),
    ("MQTT__PASSWORD", "mqtt.password"),
    ("TELEGRAM__TOKEN", "telegram.token"),
    ("TELEGRAM__WEBHOOK_SECRET", "telegram.webhook_secret"),
    ("SLACK__SIGNING_SECRET", "slack.signing_secret"),
    ("SLACK__BOT_TOKEN", "slack.bot_token"),
    ("DISCORD__BOT_TOKEN", "discord.bot_token"),
];
/// `GAZE_SERVER__TOKEN_FILE`: a file whose first line is the token (a Docker secret).
const TOKEN_FILE_ENV_KEY: &str = "SERVER__TOKEN_FILE";

impl Config {
    /// The folder of the kept looks (`service.looks_dir`, else `<model.dir>/looks`).
    pub fn looks_dir(&self) -> std::path::PathBuf {
        self.service.looks_dir.clone().unwrap_or_else(|| self.model.dir.join("looks"))
    }

    /// The folder of the webhooks' outbox (`service.webhooks_dir`, else `<model.dir>/webhooks`).
    pub fn webhooks_dir(&self) -> std::path::PathBuf {
        self.service.webhooks_dir.clone().unwrap_or_else(|| self.model.dir.join("webhooks"))
    }

    /// Defaults, then `file` (if given), then `GAZE_…` environment variables.
    pub fn load(file: Option<&Path>) -> Result<Config, ConfigError> {
        let mut fig = Figment::from(Serialized::defaults(Config::default()));
        if let Some(f) = file {
            if !f.exists() {
                return Err(ConfigError::Missing(f.display().to_string()));
            }
            fig = fig.merge(Toml::file(f));
        }
        // Environment values are parsed as TOML-like values (`1234567890` is a number), but a
        // token or a password is a string whatever it looks like, so they are taken verbatim.
        // Only `GAZE_<TABLE>__<KEY>` variables are configuration (every key is in a table);
        // the others (GAZE_CONFIG, GAZE_URL, GAZE_CLIP_ENDPOINT, GAZE_NO_AMX, GAZE_SPNPB_BACKEND, …) belong to
        // commands and scripts, and must not fail the load as unknown keys.
        let mut ignored: Vec<&str> = VERBATIM_ENV_KEYS.iter().map(|(v, _)| *v).collect();
        ignored.push(TOKEN_FILE_ENV_KEY);
        let env = Env::prefixed("GAZE_").filter(|k| k.as_str().contains("__"));
        fig = fig.merge(env.ignore(&ignored).split("__"));
        for (var, key) in VERBATIM_ENV_KEYS {
            if let Some(value) = Env::var(&format!("GAZE_{var}")) {
                fig = fig.merge(Serialized::default(key, value));
            }
        }
        if let (None, Some(path)) = (Env::var("GAZE_SERVER__TOKEN"), Env::var(&format!("GAZE_{TOKEN_FILE_ENV_KEY}"))) {
            // A Docker/compose secret (/run/secrets/…): the file's first line is the token.
            let text = std::fs::read_to_string(&path).map_err(|e| {
                ConfigError::Invalid(format!("GAZE_{TOKEN_FILE_ENV_KEY}={path}: cannot read the token file: {e}"))
            })?;
            let token = text.lines().next().unwrap_or_default().trim().to_string();
            if token.is_empty() {
                return Err(ConfigError::Invalid(format!("GAZE_{TOKEN_FILE_ENV_KEY}={path}: the token file is empty")));
            }
            fig = fig.merge(Serialized::default("server.token", token));
        }
        let cfg: Config = fig.extract().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.arm.limits.validate().map_err(ConfigError::Invalid)?;
        if !(1..=100).contains(&self.arm.speed) {
            return Err(ConfigError::Invalid(format!("arm.speed {} must be within 1–100", self.arm.speed)));
        }
        self.sim.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if self.arm.kind == ArmKind::Mycobot {
            self.arm.mycobot.validate().map_err(|e| ConfigError::Invalid(format!("arm.mycobot: {e}")))?;
        }
        match (self.arm.kind, self.camera.kind) {
            (ArmKind::Sim, CameraKind::Sim) | (ArmKind::Mycobot, CameraKind::V4l | CameraKind::Http) => {}
            (ArmKind::Sim, _) => {
                return Err(ConfigError::Invalid(
                    "camera.kind must be \"sim\" with arm.kind = \"sim\" (the simulated camera renders the simulated arm's view)".into(),
                ))
            }
            (ArmKind::Mycobot, CameraKind::Sim) => {
                return Err(ConfigError::Invalid(
                    "camera.kind = \"sim\" needs arm.kind = \"sim\"; with a real arm use \"v4l\" or \"http\"".into(),
                ))
            }
        }
        if self.camera.kind == CameraKind::Http && self.camera.http.is_none() {
            return Err(ConfigError::Invalid("camera.kind = \"http\" needs a [camera.http] table with a url".into()));
        }
        if self.spnpb.threads < 1 || self.spnpb.threads > 64 {
            return Err(ConfigError::Invalid(format!("spnpb.threads {} must be within 1–64", self.spnpb.threads)));
        }
        self.validate_service()?;
        self.room.validate().map_err(ConfigError::Invalid)?;
        self.live.validate().map_err(ConfigError::Invalid)?;
        self.retrain.validate().map_err(ConfigError::Invalid)?;
        if let Some(d) = &self.live.dir {
            let dataset = self.model.dir.join("dataset");
            if d.starts_with(&dataset) || *d == self.model.dir {
                return Err(ConfigError::Invalid(format!(
                    "live.dir {} must be a folder of its own, not model.dir or its dataset ({})",
                    d.display(),
                    dataset.display()
                )));
            }
        }
        crate::integrations::validate(self).map_err(ConfigError::Invalid)?;
        Ok(())
    }
}

impl Config {
    /// Checks `[server]` (its own [`ServerConfig::validate`]) and `[service]`: rates, limits
    /// and sizes a daemon can run with.
    fn validate_service(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        self.server.validate().map_err(ConfigError::Invalid)?;
        for (name, v, lo, hi) in [
            ("service.move_timeout_s", self.service.move_timeout_s, 0.1, 600.0),
            ("service.watch_pause_s", self.service.watch_pause_s, 0.0, 86_400.0),
            ("service.collect_hz", self.service.collect_hz, 0.1, 100.0),
            ("service.camera_fps", self.service.camera_fps, 0.1, 120.0),
            ("service.arm_poll_hz", self.service.arm_poll_hz, 1.0, 1000.0),
            ("service.max_explore_s", self.service.max_explore_s, 1.0, 86400.0),
            ("model.bootstrap_trial_s", self.model.bootstrap_trial_s, 0.1, 3600.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return bad(format!("{name} {v} must be within {lo}–{hi}"));
            }
        }
        let sv = &self.service;
        for (name, v, lo, hi) in [
            ("service.motion_queue", sv.motion_queue, 0, 64),
            ("service.max_instruction_chars", sv.max_instruction_chars, 1, 10_000),
            ("service.keep_snapshots", sv.keep_snapshots, 1, 10_000),
            ("service.keep_looks", sv.keep_looks, 1, 10_000),
            ("service.keep_jobs", sv.keep_jobs, 1, 100_000),
            ("service.samples_per_pose", sv.samples_per_pose, 1, 1000),
            ("service.max_watches", sv.max_watches, 1, 1000),
            ("service.max_patrols", sv.max_patrols, 1, 1000),
            ("service.patrol_snapshots", sv.patrol_snapshots, 1, 1_000_000),
            ("service.patrol_snapshots_mb", sv.patrol_snapshots_mb as usize, 1, 1_000_000),
            ("vlm.text_cache", self.vlm.text_cache, 1, 1_000_000),
        ] {
            if !(lo..=hi).contains(&v) {
                return bad(format!("{name} {v} must be within {lo}–{hi}"));
            }
        }
        if !(1..=100).contains(&sv.jpeg_quality) {
            return bad(format!("service.jpeg_quality {} must be within 1–100", sv.jpeg_quality));
        }
        if let Err(e) = crate::service::views::PrivacyHours::parse(&sv.privacy_hours) {
            return bad(format!("service.privacy_hours: {e}"));
        }
        if let Err(e) = self.arm.limits.check(&sv.privacy_joints) {
            return bad(format!("service.privacy_joints: {e}"));
        }
        if sv.settle_ms > 60_000 {
            return bad(format!("service.settle_ms {} must be at most 60000", sv.settle_ms));
        }
        Ok(())
    }
}
