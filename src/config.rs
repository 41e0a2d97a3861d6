//! Configuration: defaults in code, then a TOML file, then `GAZE_…` environment variables
//! (nested keys separated by `__`, e.g. `GAZE_SIM__ENV=E1`), then command-line flags.

use std::path::Path;

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};

// The sections whose owners define them, under their old names here too.
pub use crate::api::server::ServerConfig;
pub use crate::arm::{ArmConfig, ArmKind};
pub use crate::camera::{CameraConfig, CameraKind};
pub use crate::service::settings::{ModelConfig, ServiceConfig, Settings, PRIVACY_JOINTS};
pub use crate::sim::SimConfig;
pub use crate::spnpb::SpnpbConfig;
pub use crate::vlm::{VlmConfig, VlmKind};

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
    pub room: crate::service::brain::room::RoomConfig,
    /// Keeping the samples of normal use for continual learning (`service::brain::live`).
    pub live: crate::service::brain::live::LiveConfig,
    /// Continual learning: guarded retraining on the live data (`service::brain::retrain`).
    pub retrain: crate::service::brain::retrain::RetrainConfig,
    /// The visual memory (`service::memory`).
    pub memory: crate::service::memory::MemoryConfig,
    /// What the chat bots share (rate limit, home pose).
    pub chat: crate::integrations::chat::ChatConfig,
    /// Chat bots (each off unless its token, signing secret or public key is set).
    pub telegram: crate::integrations::chat::telegram::TelegramConfig,
    pub slack: crate::integrations::chat::slack::SlackConfig,
    pub discord: crate::integrations::chat::discord::DiscordConfig,
}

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
/// `GAZE_SERVER__TOKEN_FILE`, `GAZE_MQTT__PASSWORD_FILE`: a file whose first line is the
/// secret (a Docker secret), unless the secret itself is set: the variable, the key it
/// fills, what it holds.
const SECRET_FILE_ENV_KEYS: [(&str, &str, &str); 2] =
    [("SERVER__TOKEN", "server.token", "token"), ("MQTT__PASSWORD", "mqtt.password", "password")];

/// Why a secret file cannot be read, and what to do about it: a file the process may not
/// read is named with its owner and mode and this process's user (uid 10001 in the image).
fn secret_file_error(var: &str, path: &str, what: &str, e: &std::io::Error) -> String {
    use std::os::unix::fs::MetadataExt;
    let mut msg = format!("{var}={path}: cannot read the {what} file: {e}");
    if e.kind() == std::io::ErrorKind::PermissionDenied {
        // SAFETY: geteuid and getegid cannot fail.
        let (uid, gid) = unsafe { (libc::geteuid(), libc::getegid()) };
        let of = std::fs::metadata(path)
            .map(|m| format!(" (it belongs to uid {}, gid {}, mode {:04o})", m.uid(), m.gid(), m.mode() & 0o7777))
            .unwrap_or_default();
        let name = std::path::Path::new(path).file_name().map(|n| n.to_string_lossy().into_owned());
        let name = name.unwrap_or_else(|| path.to_string());
        msg.push_str(&format!(
            "; gaze runs as uid {uid}, gid {gid} and may not read it{of}. A compose or `docker run -v` secret keeps \
             the host file's owner and mode: on the host, `sudo chown {uid} {name} && sudo chmod 0400 {name}` \
             (or scripts/compose-secrets.sh, which makes compose.yaml's secrets so)"
        ));
    }
    msg
}

impl From<&Config> for Settings {
    fn from(c: &Config) -> Settings {
        Settings {
            arm: c.arm.clone(),
            sim: c.sim.clone(),
            camera: c.camera.clone(),
            vlm: c.vlm.clone(),
            model: c.model.clone(),
            service: c.service.clone(),
            spnpb: c.spnpb.clone(),
            room: c.room.clone(),
            live: c.live.clone(),
            retrain: c.retrain.clone(),
            memory: c.memory.clone(),
        }
    }
}

impl From<Config> for Settings {
    fn from(c: Config) -> Settings {
        Settings::from(&c)
    }
}

impl Config {
    /// The service's sections (`service::Settings`).
    pub fn settings(&self) -> Settings {
        Settings::from(self)
    }

    /// The integrations' sections (`integrations::IntegrationsConfig`), with what they
    /// need of the others: the outbox's folder, Telegram's offset file, whether Slack may
    /// link snapshots by the public URL, the longest instruction.
    pub fn integrations(&self) -> crate::integrations::IntegrationsConfig {
        use crate::integrations::chat::ChatSettings;
        crate::integrations::IntegrationsConfig {
            mqtt: self.mqtt.clone(),
            webhooks: self.webhooks.clone(),
            webhooks_dir: self.webhooks_dir(),
            chat: ChatSettings {
                chat: self.chat.clone(),
                telegram: self.telegram.clone(),
                slack: self.slack.clone(),
                discord: self.discord.clone(),
                telegram_offset: self
                    .telegram
                    .offset_file
                    .clone()
                    .unwrap_or_else(|| self.model.dir.join("telegram-offset.json")),
                public_snapshots: self.server.public_url.clone().filter(|_| !self.server.reads_need_token()),
                max_instruction_chars: self.service.max_instruction_chars,
                public_url: self.server.public_url.clone(),
            },
        }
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
        let file_vars: Vec<String> = SECRET_FILE_ENV_KEYS.iter().map(|(v, _, _)| format!("{v}_FILE")).collect();
        ignored.extend(file_vars.iter().map(String::as_str));
        let env = Env::prefixed("GAZE_").filter(|k| k.as_str().contains("__"));
        fig = fig.merge(env.ignore(&ignored).split("__"));
        for (var, key) in VERBATIM_ENV_KEYS {
            if let Some(value) = Env::var(&format!("GAZE_{var}")) {
                fig = fig.merge(Serialized::default(key, value));
            }
        }
        for (var, key, what) in SECRET_FILE_ENV_KEYS {
            let file_var = format!("GAZE_{var}_FILE");
            let (None, Some(path)) = (Env::var(&format!("GAZE_{var}")), Env::var(&file_var)) else { continue };
            // A Docker/compose secret (/run/secrets/…): the file's first line is the secret.
            let text = std::fs::read_to_string(&path)
                .map_err(|e| ConfigError::Invalid(secret_file_error(&file_var, &path, what, &e)))?;
            let secret = text.lines().next().unwrap_or_default().trim().to_string();
            if secret.is_empty() {
                return Err(ConfigError::Invalid(format!("{file_var}={path}: the {what} file is empty")));
            }
            fig = fig.merge(Serialized::default(key, secret));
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
        self.camera.validate().map_err(ConfigError::Invalid)?;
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
        self.memory.validate().map_err(ConfigError::Invalid)?;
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
        crate::integrations::validate(&self.integrations()).map_err(ConfigError::Invalid)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_privacy_window_stops_the_start_and_names_the_key() {
        let mut cfg = Config::default();
        cfg.service.privacy_hours = vec!["22-7".into()];
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("service.privacy_hours") && err.contains("22-7"), "{err}");
    }
}
