//! Home automation: Home Assistant over MQTT discovery (`mqtt`) and signed outbound
//! webhooks with a durable outbox (`webhooks`).
//!
//! Neither moves the arm on its own: an MQTT command calls the same operation an HTTP
//! client's request does (`service::ops`: `instruct`, `pose`, `explore`, `stop`,
//! `reset_pb`, `set_privacy`), so it passes the same validation, queue, limits and
//! refusals, and a refusal is an `operation.refused` event. What they
//! report comes from the service's events; here is the one naming of those events
//! (`look.done`, `arm.offline`, …) that the webhooks' filters, their bodies and the MQTT
//! event topic share.

pub mod chat;
pub mod mqtt;
pub mod webhooks;

use serde::{Deserialize, Serialize};

use crate::service::events::Event;

/// A secret from the configuration (a password, a signing key): its `Debug` never shows
/// it, so a configuration printed for debugging does not leak it.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Secret(pub String);

impl Secret {
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// The events a webhook can ask for, by name. Progress events (PB updates, trial and
/// training progress) are left out: they come several times a second.
pub const EVENT_NAMES: &[&str] = &[
    "look.started",
    "look.done",
    "look.failed",
    "search.started",
    "search.view",
    "search.found",
    "search.not_found",
    "operation.refused",
    "pose.done",
    "explore.started",
    "explore.done",
    "trial.done",
    "training.done",
    "training.failed",
    "model.activated",
    "pb.reset",
    "pb.jumped",
    "room.changed",
    "room.novel",
    "arm.online",
    "arm.offline",
    "camera.online",
    "camera.offline",
    "motion.stopped",
    "quarantined",
    "chat.command",
    "preset.saved",
    "preset.renamed",
    "preset.deleted",
    "privacy.changed",
    "privacy.store_failed",
    "watch.fired",
    "watch.created",
    "watch.ended",
    "patrol.created",
    "patrol.deleted",
    "patrol.started",
    "patrol.paused",
    "patrol.snapshot",
    "patrol.finished",
    "live.keeping",
    "model.retrain_started",
    "model.promoted",
    "model.rejected",
    "memory.answered",
    "memory.forgotten",
];

/// The name of an event for webhooks and the MQTT event topic; `None` for the progress
/// events that are not forwarded.
pub fn event_name(e: &Event) -> Option<&'static str> {
    Some(match e {
        Event::LookStarted { .. } => "look.started",
        Event::LookDone { .. } => "look.done",
        Event::LookFailed { .. } => "look.failed",
        Event::SearchStarted { .. } => "search.started",
        Event::SearchView { .. } => "search.view",
        Event::SearchFound { .. } => "search.found",
        Event::SearchNotFound { .. } => "search.not_found",
        Event::OperationRefused { .. } => "operation.refused",
        Event::PoseDone { .. } => "pose.done",
        Event::ExploreStarted { .. } => "explore.started",
        Event::ExploreDone { .. } => "explore.done",
        Event::TrialDone { .. } => "trial.done",
        Event::TrainingDone { .. } => "training.done",
        Event::TrainingFailed { .. } => "training.failed",
        Event::ModelActivated { .. } => "model.activated",
        Event::RetrainStarted { .. } => "model.retrain_started",
        Event::ModelPromoted { .. } => "model.promoted",
        Event::CandidateRejected { .. } => "model.rejected",
        Event::PbReset { .. } => "pb.reset",
        Event::PbJumped { .. } => "pb.jumped",
        Event::RoomChanged { .. } => "room.changed",
        Event::RoomNovel { .. } => "room.novel",
        Event::ArmOnline => "arm.online",
        Event::ArmOffline { .. } => "arm.offline",
        Event::CameraOnline => "camera.online",
        Event::CameraOffline { .. } => "camera.offline",
        Event::MotionStopped => "motion.stopped",
        Event::Quarantined { .. } => "quarantined",
        Event::ChatCommand { .. } => "chat.command",
        Event::PresetSaved { .. } => "preset.saved",
        Event::PresetRenamed { .. } => "preset.renamed",
        Event::PresetDeleted { .. } => "preset.deleted",
        Event::PrivacyChanged { .. } => "privacy.changed",
        Event::PrivacyStoreFailed { .. } => "privacy.store_failed",
        Event::WatchFired { .. } => "watch.fired",
        Event::WatchCreated { .. } => "watch.created",
        Event::WatchEnded { .. } => "watch.ended",
        Event::PatrolCreated { .. } => "patrol.created",
        Event::PatrolDeleted { .. } => "patrol.deleted",
        Event::PatrolStarted { .. } => "patrol.started",
        Event::PatrolPaused { .. } => "patrol.paused",
        Event::PatrolSnapshot { .. } => "patrol.snapshot",
        Event::PatrolFinished { .. } => "patrol.finished",
        Event::LiveKeeping { .. } => "live.keeping",
        Event::MemoryAnswered { .. } => "memory.answered",
        Event::MemoryForgotten { .. } => "memory.forgotten",
        Event::PbUpdated { .. } | Event::TrialProgress { .. } | Event::TrainingProgress { .. } => return None,
    })
}

/// An event's own fields (as the WebSocket shows them, without `type`), with a look's
/// snapshot URL made absolute against `base` (the daemon's public address) when known.
pub fn event_data(e: &Event, base: Option<&str>) -> serde_json::Value {
    let mut v = serde_json::to_value(e).unwrap_or(serde_json::Value::Null);
    if let Some(m) = v.as_object_mut() {
        m.remove("type");
        if let (Some(base), Some(serde_json::Value::String(url))) = (base, m.get_mut("snapshot_url")) {
            if url.starts_with('/') {
                *url = format!("{}{url}", base.trim_end_matches('/'));
            }
        }
    }
    v
}

/// What the integrations own, beside the service (not in its `Core`): the webhooks'
/// outbox with its recorder thread and delivery tasks, and the chat bots' shared state
/// (rate limit, replay memory). The daemon opens it before the service starts — the outbox
/// taps the events before any task can send one — starts it once the service runs, and
/// shuts it down after the service (the outbox writes the service's last events).
pub struct Integrations {
    /// Their sections of the configuration.
    pub cfg: IntegrationsConfig,
    pub webhooks: Option<std::sync::Arc<webhooks::Outbox>>,
    pub chat: std::sync::Arc<chat::Chat>,
    tap: std::sync::Mutex<Option<std::sync::mpsc::Receiver<crate::service::events::Event>>>,
    recorder: std::sync::Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Integrations {
    /// Opens the outbox (`[[webhooks]]`; off with an error line when it cannot be
    /// opened) and taps `events`.
    pub fn open(cfg: IntegrationsConfig, events: &crate::service::events::Events) -> Integrations {
        let webhooks = match webhooks::Outbox::open(&cfg) {
            Ok(o) => o.map(std::sync::Arc::new),
            Err(e) => {
                tracing::error!("webhooks are off: {e}");
                None
            }
        };
        let tap = webhooks.as_ref().map(|_| events.tap());
        Integrations {
            webhooks,
            chat: std::sync::Arc::new(chat::Chat::new(cfg.chat.clone())),
            cfg,
            tap: std::sync::Mutex::new(tap),
            recorder: std::sync::Mutex::new(None),
        }
    }

    /// Without webhooks (a service run on its own, in tests and `gaze eval`).
    pub fn none(cfg: IntegrationsConfig) -> Integrations {
        Integrations {
            webhooks: None,
            chat: std::sync::Arc::new(chat::Chat::new(cfg.chat.clone())),
            cfg,
            tap: std::sync::Mutex::new(None),
            recorder: std::sync::Mutex::new(None),
        }
    }

    /// Starts the outbox's recorder and delivery (they end with the service's shutdown
    /// signal) and the chat bots' tasks; their handles, for the daemon to await.
    pub fn start(&self, core: &std::sync::Arc<crate::service::Core>) -> Vec<tokio::task::JoinHandle<()>> {
        let mut tasks = vec![];
        if let (Some(outbox), Some(tap)) = (&self.webhooks, self.tap.lock().expect("tap").take()) {
            let t = outbox.start_recorder(tap, webhooks::RecordContext::of(core, self.cfg.mqtt.node()));
            *self.recorder.lock().expect("recorder") = Some(t);
            tasks.extend(outbox.spawn_delivery(core.shutdown.clone(), core.privacy.flag()));
        }
        tasks.extend(chat::spawn(core, &self.chat));
        tasks
    }

    /// Writes the last events and joins the recorder (after the service's shutdown).
    pub async fn shutdown(&self) {
        if let Some(o) = &self.webhooks {
            o.stop_recording();
        }
        let recorder = self.recorder.lock().expect("recorder").take();
        if let Some(t) = recorder {
            if let Err(e) = tokio::task::spawn_blocking(move || t.join()).await.map(|r| r.is_ok()) {
                tracing::error!("joining the outbox thread: {e}");
            }
        }
    }
}

/// The integrations' sections of the configuration (`crate::config::Config::integrations`
/// hands them over), and what they need of the others.
#[derive(Debug, Clone, Default)]
pub struct IntegrationsConfig {
    /// `[mqtt]`: Home Assistant over MQTT.
    pub mqtt: mqtt::MqttConfig,
    /// `[[webhooks]]`.
    pub webhooks: Vec<webhooks::WebhookConfig>,
    /// The webhooks' outbox (`service.webhooks_dir`, else `<model.dir>/webhooks`).
    pub webhooks_dir: std::path::PathBuf,
    /// `[chat]` and the three platforms.
    pub chat: chat::ChatSettings,
}

/// Checks `[mqtt]`, the chat bots and `[[webhooks]]`; the message names the key at fault.
pub fn validate(cfg: &IntegrationsConfig) -> Result<(), String> {
    cfg.mqtt.validate()?;
    chat::validate(&cfg.chat)?;
    webhooks::validate_all(&cfg.webhooks)
}

/// The TLS provider of `mqtts://` and `https://` webhooks: ring. rustls' default,
/// aws-lc-rs, is a large C build (for the 2-core machines and the aarch64 cross build);
/// ring has no post-quantum key exchange, which rustls 0.23.48 marks deprecated: a choice
/// made knowingly for brokers and Home Assistant on a home network.
#[allow(deprecated)]
pub fn tls_provider() -> std::sync::Arc<rustls::crypto::CryptoProvider> {
    std::sync::Arc::new(rustls::crypto::ring::default_provider())
}

/// Makes [`tls_provider`] the process' default (rustls needs one chosen per process; ureq
/// takes it from there).
pub fn install_tls_provider() {
    let _ = tls_provider().as_ref().clone().install_default();
}

pub use crate::service::jobs::rfc3339;

/// This machine's host name (for the MQTT node id), or `gaze` when it has none.
pub fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: `buf` is writable for its whole length, which is what we pass; gethostname
    // writes at most that many bytes.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let name = if rc == 0 {
        let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
        String::from_utf8_lossy(&buf[..end]).into_owned()
    } else {
        String::new()
    };
    let name = name.split('.').next().unwrap_or("").to_string();
    if name.is_empty() {
        "gaze".into()
    } else {
        name
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_rfc3339_utc() {
        assert_eq!(rfc3339(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400.5), "2000-02-29T00:00:00.500Z");
        assert_eq!(rfc3339(1_781_537_913.123), "2026-06-15T15:38:33.123Z");
    }

    #[test]
    fn every_named_event_is_listed_and_progress_is_not_forwarded() {
        let named = [
            Event::ArmOnline,
            Event::MotionStopped,
            Event::LookFailed { id: 1, code: "x".into(), message: "y".into() },
            Event::SearchStarted { id: 1, instruction: "x".into(), views: 3, from_memory: 0, max_s: 60.0 },
            Event::SearchView { id: 1, n: 1, of: 3, joints: [0.0; 4], found: false, confidence: 0.1 },
            Event::SearchFound { id: 1, n: 2, of: 3, joints: [0.0; 4], confidence: 0.9, seconds: 4.0 },
            Event::SearchNotFound { id: 1, views: 3, of: 3, seconds: 9.0, reason: "r".into() },
            Event::RoomChanged { previous: None, trial: None, familiar: false, familiarity: None, reason: "r".into() },
        ];
        for e in &named {
            assert!(EVENT_NAMES.contains(&event_name(e).unwrap()), "{e:?}");
        }
        assert_eq!(event_name(&Event::PbUpdated { p: vec![], loss: 0.0, samples: 0, duration_ms: 0.0 }), None);
    }

    #[test]
    fn snapshot_urls_become_absolute_and_the_type_goes() {
        let e = Event::LookDone {
            id: 7,
            instruction: "find the mug".into(),
            joints: [1.0, 2.0, 3.0, 4.0],
            score: 0.3,
            sigma: 0.1,
            found: true,
            confidence: 0.9,
            attempts: 1,
            optimization_ms: 12.0,
            snapshot_url: "/api/v1/looks/7/snapshot.jpg".into(),
        };
        let d = event_data(&e, Some("http://gaze.lan:8080/"));
        assert_eq!(d["snapshot_url"], "http://gaze.lan:8080/api/v1/looks/7/snapshot.jpg");
        assert_eq!(d["instruction"], "find the mug");
        assert!(d.get("type").is_none());
        assert!(format!("{:?}", Secret("hunter2".into())).find("hunter2").is_none());
    }
}
