//! Outbound webhooks: every event a hook asks for is written to a durable outbox on disk
//! before anything is sent, then delivered at least once, in order, with a time limit per
//! attempt, exponential backoff with jitter, and a dead-letter list after
//! `max_attempts`.
//!
//! The outbox is one folder per hook under `service.webhooks_dir` (default
//! `<model.dir>/webhooks`): `pending/<seq>.json` holds one undelivered event (its `id`, its
//! exact body, the attempts so far), written to a temporary file, fsynced and renamed, so
//! that a file either is whole or is not there; a delivery removes it, a give-up moves it
//! to `dead/`. After a crash (`kill -9`) the next start finds the pending files and sends
//! them again with the same `id` and the same body, so a receiver can de-duplicate.
//!
//! Events reach the outbox through [`Events::tap`](crate::service::events::Events::tap)
//! (unbounded, never dropped) on a thread of its own that does the file writes, so no
//! event is lost to a slow consumer and no request of the API waits for a disk or a
//! receiver. An event is on disk a few milliseconds after it happened; one that a
//! `kill -9` hits inside that window is lost.
//!
//! With a `secret`, each request carries `X-Gaze-Timestamp` (Unix seconds) and
//! `X-Gaze-Signature: sha256=<hex HMAC-SHA256 of "<timestamp>.<body>">`.
//!
//! Privacy mode: no frame of the room leaves through a hook while it is on. A `look.done`
//! recorded then carries `data.snapshot_withheld: "privacy_mode"` instead of
//! `snapshot_jpeg`, and a pending body recorded before with a `snapshot_jpeg` is sent
//! without it (and with `snapshot_withheld`) while privacy mode is on; the stored body is
//! kept, so an attempt after privacy mode ends sends it whole (same `id`).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use base64::Engine;
use hmac::{Hmac, Mac};
use rand::Rng;
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use tokio::sync::{watch, Notify};
use tokio::time::Instant;
use utoipa::ToSchema;

use super::Secret;
use crate::service::events::Event;
use crate::service::jobs::unix_now;

/// One `[[webhooks]]` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebhookConfig {
    /// Its name in `GET /api/v1/webhooks` and its outbox folder (letters, digits, `-`, `_`);
    /// by default `hook-` and a digest of the URL, so it stays the same across restarts.
    #[serde(default)]
    pub name: Option<String>,
    /// Where to POST: `http://` or `https://`, e.g. Home Assistant's
    /// `http://homeassistant.local:8123/api/webhook/<id>`.
    pub url: String,
    /// Which events to send (see [`super::EVENT_NAMES`]); `["*"]` for all of them.
    pub events: Vec<String>,
    /// Signs each request (`X-Gaze-Signature`) when given.
    #[serde(default)]
    pub secret: Option<Secret>,
    /// Puts the look's snapshot into `look.done` bodies as base64 JPEG (`data.snapshot_jpeg`).
    #[serde(default)]
    pub include_snapshot: bool,
    /// Time limit of one attempt, seconds.
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    /// Attempts before an event goes to the dead-letter list.
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    /// Wait after the first failed attempt, seconds; it doubles after each further one,
    /// up to `backoff_max_s`, and each wait is drawn between half and all of that (jitter).
    #[serde(default = "default_backoff_initial_s")]
    pub backoff_initial_s: f64,
    #[serde(default = "default_backoff_max_s")]
    pub backoff_max_s: f64,
    /// How long a receiver may answer 404 before an event goes to the dead letters,
    /// seconds: Home Assistant answers 404 for its webhook URLs for a moment while it
    /// starts, so a 404 is retried (with the backoff) until the receiver has answered
    /// nothing but 404 for this long; 0: a 404 is given up on at once, as other 4xx are.
    #[serde(default = "default_not_found_retry_s")]
    pub not_found_retry_s: f64,
}

fn default_timeout_s() -> f64 {
    10.0
}
fn default_max_attempts() -> u32 {
    12
}
fn default_backoff_initial_s() -> f64 {
    1.0
}
fn default_backoff_max_s() -> f64 {
    600.0
}
fn default_not_found_retry_s() -> f64 {
    300.0
}

impl WebhookConfig {
    /// The hook's name: the configured one, or `hook-` and 10 hex digits of the URL's
    /// SHA-256.
    pub fn key(&self) -> String {
        use sha2::Digest;
        self.name.clone().unwrap_or_else(|| format!("hook-{}", &hex(&Sha256::digest(self.url.as_bytes()))[..10]))
    }

    /// Whether the hook wants events of this name.
    pub fn wants(&self, event: &str) -> bool {
        self.events.iter().any(|e| e == "*" || e == event)
    }

    /// Checks the entry `webhooks[i]`.
    pub fn validate(&self, i: usize) -> Result<(), String> {
        let key = |k: &str| format!("webhooks[{i}].{k}");
        let url = url::Url::parse(&self.url)
            .map_err(|e| format!("{} \"{}\" is not a URL ({e}); use http://host:port/path", key("url"), self.url))?;
        if !matches!(url.scheme(), "http" | "https") {
            return Err(format!("{} must be an http:// or https:// URL, not {}://…", key("url"), url.scheme()));
        }
        if url.host_str().is_none_or(str::is_empty) {
            return Err(format!("{} has no host; use http://host:port/path", key("url")));
        }
        if let Some(n) = &self.name {
            if n.is_empty() || n.len() > 64 || !n.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                return Err(format!("{} \"{n}\" must be 1–64 letters, digits, '-' or '_'", key("name")));
            }
        }
        if self.events.is_empty() {
            return Err(format!(
                "{} is empty: name the events to send (e.g. [\"look.done\"]) or [\"*\"]",
                key("events")
            ));
        }
        for e in &self.events {
            if e != "*" && !super::EVENT_NAMES.contains(&e.as_str()) {
                return Err(format!(
                    "{}: unknown event \"{e}\"; known events: {}, or \"*\" for all",
                    key("events"),
                    super::EVENT_NAMES.join(", ")
                ));
            }
        }
        if self.secret.as_ref().is_some_and(|s| s.expose().len() < 8) {
            return Err(format!("{} must be at least 8 characters", key("secret")));
        }
        for (name, v, lo, hi) in [
            ("timeout_s", self.timeout_s, 0.1, 300.0),
            ("backoff_initial_s", self.backoff_initial_s, 0.001, 3600.0),
            ("backoff_max_s", self.backoff_max_s, 0.001, 86_400.0),
            ("not_found_retry_s", self.not_found_retry_s, 0.0, 86_400.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(format!("{} {v} must be within {lo}–{hi}", key(name)));
            }
        }
        if self.backoff_max_s < self.backoff_initial_s {
            return Err(format!("{} must be at least backoff_initial_s", key("backoff_max_s")));
        }
        if !(1..=1000).contains(&self.max_attempts) {
            return Err(format!("{} {} must be within 1–1000", key("max_attempts"), self.max_attempts));
        }
        Ok(())
    }

    /// The URL as shown in the status and the logs: scheme, host and port only, since
    /// the path often is the secret (Home Assistant's webhook id).
    pub fn shown_url(&self) -> String {
        match url::Url::parse(&self.url) {
            Ok(u) => {
                let port = u.port().map(|p| format!(":{p}")).unwrap_or_default();
                format!("{}://{}{port}/…", u.scheme(), u.host_str().unwrap_or(""))
            }
            Err(_) => "(invalid URL)".into(),
        }
    }
}

/// Checks every `[[webhooks]]` entry, and that their names differ.
pub fn validate_all(hooks: &[WebhookConfig]) -> Result<(), String> {
    let mut names = std::collections::BTreeSet::new();
    for (i, h) in hooks.iter().enumerate() {
        h.validate(i)?;
        if !names.insert(h.key()) {
            return Err(format!(
                "webhooks[{i}].name: two webhooks are named \"{}\" (or have the same URL); give each its own name",
                h.key()
            ));
        }
    }
    Ok(())
}

/// Lower-case hex.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `sha256=<hex>` of HMAC-SHA256(secret, "<timestamp>.<body>"): the `X-Gaze-Signature`.
pub fn signature(secret: &str, timestamp: &str, body: &[u8]) -> String {
    let mut mac = Hmac::<Sha256>::new_from_slice(secret.as_bytes()).expect("HMAC takes a key of any length");
    mac.update(timestamp.as_bytes());
    mac.update(b".");
    mac.update(body);
    format!("sha256={}", hex(&mac.finalize().into_bytes()))
}

/// One event waiting for (or given up on) delivery, as stored in its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Stored {
    id: String,
    event: String,
    /// When it happened, Unix seconds.
    created: f64,
    /// The exact body sent, every attempt.
    body: String,
    attempts: u32,
    last_error: Option<String>,
    /// When it was given up on, Unix seconds.
    #[serde(default)]
    failed_at: Option<f64>,
}

/// One pending or dead event in `GET /api/v1/webhooks`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct EventStatus {
    pub id: String,
    pub event: String,
    /// When it happened (RFC 3339).
    pub time: String,
    pub attempts: u32,
    pub last_error: Option<String>,
}

/// One hook in `GET /api/v1/webhooks`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct HookStatus {
    pub name: String,
    /// Scheme, host and port (the path is not shown: it may be a secret).
    pub url: String,
    pub events: Vec<String>,
    /// Whether requests are signed.
    pub signed: bool,
    /// Events waiting for delivery.
    pub pending: usize,
    /// Events delivered (a 2xx answer), over the outbox's life.
    pub delivered: u64,
    /// Events given up on: the dead-letter list.
    pub failed: usize,
    /// Attempts that failed, since the start.
    pub failed_attempts: u64,
    pub last_error: Option<String>,
    pub last_error_time: Option<String>,
    pub last_delivered_time: Option<String>,
    /// When the next attempt is due, seconds from now (0: now or under way).
    pub next_attempt_in_s: Option<f64>,
    /// The oldest pending events (at most 50), next first.
    pub pending_events: Vec<EventStatus>,
    /// The newest dead letters (at most 50).
    pub dead_letters: Vec<EventStatus>,
}

/// `GET /api/v1/webhooks`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct WebhooksResponse {
    pub hooks: Vec<HookStatus>,
}

/// What `stats.json` keeps across restarts.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Stats {
    delivered: u64,
    last_delivered_at: Option<f64>,
}

#[derive(Debug, Default)]
struct HookState {
    pending: VecDeque<(u64, Stored)>,
    dead: Vec<(u64, Stored)>,
    stats: Stats,
    failed_attempts: u64,
    last_error: Option<(String, f64)>,
    next_attempt: Option<Instant>,
    next_seq: u64,
    /// Since when the receiver has answered nothing but 404 (reset by any other outcome).
    not_found_since: Option<Instant>,
}

/// One hook: its configuration, its outbox folder and what is in it.
#[derive(Debug)]
pub struct Hook {
    pub cfg: WebhookConfig,
    pub name: String,
    dir: PathBuf,
    state: Mutex<HookState>,
    wake: Notify,
}

/// Errors opening the outbox.
#[derive(Debug, thiserror::Error)]
#[error("webhooks outbox {dir}: {source} (set service.webhooks_dir to a writable folder)")]
pub struct OutboxError {
    dir: String,
    source: std::io::Error,
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("x");
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

fn seq_of(path: &Path) -> Option<u64> {
    path.file_stem()?.to_str()?.parse().ok()
}

/// Reads `dir/*.json` (sorted by sequence number), removing leftover temporary files;
/// unreadable files are returned apart.
/// Stored events with their sequence numbers, oldest first.
type Entries = Vec<(u64, Stored)>;

fn read_folder(dir: &Path) -> std::io::Result<(Entries, Vec<PathBuf>)> {
    std::fs::create_dir_all(dir)?;
    let (mut good, mut bad) = (Vec::new(), Vec::new());
    for entry in std::fs::read_dir(dir)?.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.ends_with(".tmp") {
            let _ = std::fs::remove_file(&path);
            continue;
        }
        let parsed =
            seq_of(&path).zip(std::fs::read(&path).ok().and_then(|b| serde_json::from_slice::<Stored>(&b).ok()));
        match parsed {
            Some(x) => good.push(x),
            None => bad.push(path),
        }
    }
    good.sort_by_key(|(s, _)| *s);
    Ok((good, bad))
}

impl Hook {
    fn open(cfg: WebhookConfig, root: &Path) -> Result<Hook, OutboxError> {
        let name = cfg.key();
        let dir = root.join(&name);
        let err = |source| OutboxError { dir: dir.display().to_string(), source };
        let (pending, bad) = read_folder(&dir.join("pending")).map_err(err)?;
        let (mut dead, bad_dead) = read_folder(&dir.join("dead")).map_err(err)?;
        for b in bad.iter().chain(&bad_dead) {
            tracing::warn!("webhook {name}: {} is not an outbox entry; it is left where it is", b.display());
        }
        dead.sort_by_key(|(s, _)| *s);
        let stats: Stats = std::fs::read(dir.join("stats.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        let newest = pending.iter().chain(&dead).map(|(s, _)| *s).max().unwrap_or(0);
        // Sequence numbers go on from the newest stored, or from the clock, whichever is
        // later, so that they grow across restarts even when the outbox was empty.
        let next_seq = (newest + 1).max((unix_now() * 1e6) as u64);
        if !pending.is_empty() {
            tracing::info!("webhook {name}: {} event(s) from before the restart are pending", pending.len());
        }
        let state = HookState { pending: pending.into(), dead, stats, next_seq, ..HookState::default() };
        Ok(Hook { cfg, name, dir, state: Mutex::new(state), wake: Notify::new() })
    }

    fn pending_path(&self, seq: u64) -> PathBuf {
        self.dir.join("pending").join(format!("{seq:020}.json"))
    }

    fn dead_path(&self, seq: u64) -> PathBuf {
        self.dir.join("dead").join(format!("{seq:020}.json"))
    }

    /// Writes a new event to the outbox (durably) and wakes the delivery task.
    fn enqueue(&self, stored: Stored) -> std::io::Result<()> {
        let seq = {
            let mut s = self.state.lock().expect("hook state");
            s.next_seq += 1;
            s.next_seq - 1
        };
        write_synced(&self.pending_path(seq), &serde_json::to_vec(&stored).map_err(std::io::Error::other)?)?;
        let mut s = self.state.lock().expect("hook state");
        // Kept in sequence order (another enqueue cannot overtake: one recorder thread).
        s.pending.push_back((seq, stored));
        drop(s);
        self.wake.notify_one();
        Ok(())
    }

    fn status(&self) -> HookStatus {
        let s = self.state.lock().expect("hook state");
        let show = |(_, e): &(u64, Stored)| EventStatus {
            id: e.id.clone(),
            event: e.event.clone(),
            time: super::rfc3339(e.created),
            attempts: e.attempts,
            last_error: e.last_error.clone(),
        };
        HookStatus {
            name: self.name.clone(),
            url: self.cfg.shown_url(),
            events: self.cfg.events.clone(),
            signed: self.cfg.secret.is_some(),
            pending: s.pending.len(),
            delivered: s.stats.delivered,
            failed: s.dead.len(),
            failed_attempts: s.failed_attempts,
            last_error: s.last_error.as_ref().map(|(e, _)| e.clone()),
            last_error_time: s.last_error.as_ref().map(|(_, t)| super::rfc3339(*t)),
            last_delivered_time: s.stats.last_delivered_at.map(super::rfc3339),
            next_attempt_in_s: (!s.pending.is_empty()).then(|| {
                s.next_attempt.map(|t| t.saturating_duration_since(Instant::now()).as_secs_f64()).unwrap_or(0.0)
            }),
            pending_events: s.pending.iter().take(50).map(show).collect(),
            dead_letters: s.dead.iter().rev().take(50).map(show).collect(),
        }
    }

    /// Moves every dead letter back to pending, attempts reset. Returns how many.
    fn retry_dead(&self) -> std::io::Result<usize> {
        let dead = std::mem::take(&mut self.state.lock().expect("hook state").dead);
        let n = dead.len();
        let mut back = Vec::new();
        for (seq, mut e) in dead {
            e.attempts = 0;
            e.failed_at = None;
            write_synced(&self.pending_path(seq), &serde_json::to_vec(&e).map_err(std::io::Error::other)?)?;
            let _ = std::fs::remove_file(self.dead_path(seq));
            back.push((seq, e));
        }
        let mut s = self.state.lock().expect("hook state");
        s.pending.extend(back);
        s.pending.make_contiguous().sort_by_key(|(q, _)| *q);
        s.next_attempt = None;
        drop(s);
        self.wake.notify_one();
        Ok(n)
    }

    /// The delay before attempt `failed + 1`, after `failed` failures: initial × 2^(failed−1),
    /// at most the maximum, times a random factor within [0.5, 1].
    fn backoff(&self, failed: u32, rng: &mut impl Rng) -> Duration {
        let base = self.cfg.backoff_initial_s * 2f64.powi(failed.saturating_sub(1).min(40) as i32);
        Duration::from_secs_f64(base.min(self.cfg.backoff_max_s) * rng.gen_range(0.5..=1.0))
    }

    /// Records the outcome of an attempt at the head of the queue.
    fn settle(&self, seq: u64, outcome: Result<(), Failure>, rng: &mut impl Rng) {
        let now = unix_now();
        let mut s = self.state.lock().expect("hook state");
        let Some(pos) = s.pending.iter().position(|(q, _)| *q == seq) else { return };
        if outcome.as_ref().is_err_and(|f| f.not_found) {
            s.not_found_since.get_or_insert_with(Instant::now);
        } else {
            s.not_found_since = None;
        }
        match outcome {
            Ok(()) => {
                let _ = s.pending.remove(pos);
                s.stats.delivered += 1;
                s.stats.last_delivered_at = Some(now);
                s.next_attempt = None;
                let stats = serde_json::to_vec(&s.stats).unwrap_or_default();
                drop(s);
                if let Err(e) = std::fs::remove_file(self.pending_path(seq)) {
                    tracing::warn!("webhook {}: removing a delivered event: {e}", self.name);
                }
                let _ = write_synced(&self.dir.join("stats.json"), &stats);
            }
            Err(f) => {
                s.failed_attempts += 1;
                s.last_error = Some((f.message.clone(), now));
                let attempts = {
                    let (_, e) = &mut s.pending[pos];
                    e.attempts += 1;
                    e.last_error = Some(f.message.clone());
                    e.attempts
                };
                // A 404 is permanent once the receiver has answered 404 for
                // `not_found_retry_s` (Home Assistant starting answers 404 for a moment).
                let gone = f.not_found
                    && s.not_found_since.is_some_and(|t| t.elapsed().as_secs_f64() >= self.cfg.not_found_retry_s);
                if f.permanent || gone || attempts >= self.cfg.max_attempts {
                    let (_, mut e) = s.pending.remove(pos).expect("found above");
                    e.failed_at = Some(now);
                    tracing::warn!(
                        "webhook {}: giving up on event {} ({}) after {attempts} attempt(s): {}",
                        self.name,
                        e.id,
                        e.event,
                        f.message
                    );
                    s.dead.push((seq, e.clone()));
                    s.next_attempt = None;
                    drop(s);
                    let moved = serde_json::to_vec(&e)
                        .map_err(std::io::Error::other)
                        .and_then(|b| write_synced(&self.dead_path(seq), &b))
                        .and_then(|()| std::fs::remove_file(self.pending_path(seq)));
                    if let Err(err) = moved {
                        tracing::warn!("webhook {}: moving event {} to the dead letters: {err}", self.name, e.id);
                    }
                } else {
                    let delay = self.backoff(attempts, rng);
                    s.next_attempt = Some(Instant::now() + delay);
                    let copy = s.pending[pos].1.clone();
                    drop(s);
                    tracing::info!(
                        "webhook {}: attempt {attempts} for event {} failed ({}); next in {:.1} s",
                        self.name,
                        copy.id,
                        f.message,
                        delay.as_secs_f64()
                    );
                    // The attempt count survives a restart (best effort: a lost update
                    // only means one attempt more).
                    let _ = serde_json::to_vec(&copy)
                        .map_err(std::io::Error::other)
                        .and_then(|b| write_synced(&self.pending_path(seq), &b));
                }
            }
        }
    }

    /// The next event to attempt and when: `None` when nothing is pending.
    fn head(&self) -> Option<(u64, Stored, Option<Instant>)> {
        let s = self.state.lock().expect("hook state");
        s.pending.front().map(|(q, e)| (*q, e.clone(), s.next_attempt))
    }
}

/// Why an attempt failed; a permanent failure goes to the dead letters at once.
#[derive(Debug, Clone)]
struct Failure {
    permanent: bool,
    /// A 404: permanent only after `not_found_retry_s` of nothing but 404s.
    not_found: bool,
    message: String,
}

/// The outbox of every configured hook.
#[derive(Debug)]
pub struct Outbox {
    hooks: Vec<Arc<Hook>>,
    /// Tells the recorder thread to write what is left and end (at shutdown, after the
    /// actors' last events).
    stop: Arc<AtomicBool>,
}

impl Outbox {
    /// Opens (creating) the outbox folders of the configured hooks; `None` without hooks.
    pub fn open(cfg: &super::IntegrationsConfig) -> Result<Option<Outbox>, OutboxError> {
        if cfg.webhooks.is_empty() {
            return Ok(None);
        }
        let root = cfg.webhooks_dir.clone();
        let hooks =
            cfg.webhooks.iter().map(|h| Hook::open(h.clone(), &root).map(Arc::new)).collect::<Result<Vec<_>, _>>()?;
        Ok(Some(Outbox { hooks, stop: Arc::new(AtomicBool::new(false)) }))
    }

    /// Creates the outbox folders of the configured hooks and checks that a file can be
    /// written there (what a start checks before it serves).
    pub fn preflight(cfg: &super::IntegrationsConfig) -> Result<(), OutboxError> {
        for h in &cfg.webhooks {
            let dir = cfg.webhooks_dir.join(h.key());
            let err = |source| OutboxError { dir: dir.display().to_string(), source };
            for sub in ["pending", "dead"] {
                std::fs::create_dir_all(dir.join(sub)).map_err(err)?;
            }
            let probe = dir.join(".probe.tmp");
            std::fs::write(&probe, b"").and_then(|()| std::fs::remove_file(&probe)).map_err(err)?;
        }
        Ok(())
    }

    /// The status of every hook.
    pub fn status(&self) -> WebhooksResponse {
        WebhooksResponse { hooks: self.hooks.iter().map(|h| h.status()).collect() }
    }

    /// Moves a hook's dead letters back to pending; `None` when there is no such hook.
    pub fn retry(&self, name: &str) -> Option<std::io::Result<usize>> {
        self.hooks.iter().find(|h| h.name == name).map(|h| h.retry_dead())
    }

    /// Names of the hooks.
    pub fn names(&self) -> Vec<String> {
        self.hooks.iter().map(|h| h.name.clone()).collect()
    }

    /// Asks the recorder to write what it has and end.
    pub fn stop_recording(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Starts the recorder thread: every event from `tap` that a hook wants becomes one
    /// outbox entry per hook (same `id`), written before the next is looked at.
    pub fn start_recorder(
        &self,
        tap: std::sync::mpsc::Receiver<Event>,
        context: RecordContext,
    ) -> std::thread::JoinHandle<()> {
        let hooks = self.hooks.clone();
        let stop = self.stop.clone();
        std::thread::Builder::new()
            .name("gaze-outbox".into())
            .spawn(move || {
                use std::sync::mpsc::RecvTimeoutError;
                loop {
                    match tap.recv_timeout(Duration::from_millis(100)) {
                        Ok(e) => record(&hooks, &context, &e),
                        Err(RecvTimeoutError::Timeout) if stop.load(Ordering::SeqCst) => break,
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => break,
                    }
                }
                while let Ok(e) = tap.try_recv() {
                    record(&hooks, &context, &e);
                }
            })
            .expect("spawning the outbox thread")
    }

    /// Starts one delivery task per hook; they end at shutdown. While `private` (privacy
    /// mode's flag) is up, a body's `data.snapshot_jpeg` is left out of what is sent
    /// ([`without_snapshot`]); the outbox keeps the body as it was.
    pub fn spawn_delivery(
        &self,
        shutdown: watch::Receiver<bool>,
        private: Arc<AtomicBool>,
    ) -> Vec<tokio::task::JoinHandle<()>> {
        super::install_tls_provider();
        self.hooks.iter().map(|h| tokio::spawn(deliver(h.clone(), shutdown.clone(), private.clone()))).collect()
    }
}

/// What the recorder needs besides the event: the daemon's address for absolute snapshot
/// URLs, and the look snapshots for `include_snapshot`.
pub struct RecordContext {
    /// The daemon's public base URL, once it listens.
    pub base: Arc<OnceLock<String>>,
    /// The JPEG of a look by id; `Err` while privacy mode withholds it.
    #[allow(clippy::type_complexity)]
    pub snapshot: Box<dyn Fn(u64) -> Result<Option<axum::body::Bytes>, crate::service::ServiceError> + Send>,
    /// The node id, in every body (`node`).
    pub node: String,
}

impl RecordContext {
    /// The context of a running service.
    pub fn of(core: &Arc<crate::service::Core>, node: String) -> RecordContext {
        let c = core.clone();
        RecordContext { base: core.public_base.clone(), snapshot: Box::new(move |id| c.look_jpeg(id)), node }
    }
}

fn new_event_id() -> String {
    format!("evt_{:032x}", rand::random::<u128>())
}

fn record(hooks: &[Arc<Hook>], ctx: &RecordContext, e: &Event) {
    let Some(name) = super::event_name(e) else { return };
    let wanted: Vec<&Arc<Hook>> = hooks.iter().filter(|h| h.cfg.wants(name)).collect();
    if wanted.is_empty() {
        return;
    }
    let (id, created) = (new_event_id(), unix_now());
    let data = super::event_data(e, ctx.base.get().map(String::as_str));
    let snapshot = match e {
        Event::LookDone { id, .. } if wanted.iter().any(|h| h.cfg.include_snapshot) => (ctx.snapshot)(*id),
        _ => Ok(None),
    };
    for h in wanted {
        let mut data = data.clone();
        match (h.cfg.include_snapshot, &snapshot, data.as_object_mut()) {
            (true, Ok(Some(jpeg)), Some(m)) => {
                m.insert("snapshot_jpeg".into(), base64::engine::general_purpose::STANDARD.encode(jpeg).into());
            }
            (true, Err(_), Some(m)) => {
                m.insert("snapshot_withheld".into(), WITHHELD.into());
            }
            _ => {}
        }
        let body = serde_json::json!({
            "id": id,
            "event": name,
            "time": super::rfc3339(created),
            "node": ctx.node,
            "data": data,
        });
        let stored = Stored {
            id: id.clone(),
            event: name.into(),
            created,
            body: body.to_string(),
            attempts: 0,
            last_error: None,
            failed_at: None,
        };
        if let Err(err) = h.enqueue(stored) {
            tracing::error!("webhook {}: event {id} ({name}) could not be written to the outbox: {err}", h.name);
        }
    }
}

/// What `data.snapshot_withheld` says when privacy mode kept a look's frame out of a body.
pub const WITHHELD: &str = "privacy_mode";

/// `body` without its `data.snapshot_jpeg`, and `data.snapshot_withheld` saying why
/// (privacy mode is on: no frame of the room leaves the daemon, also none recorded before
/// it); `None` when it has none.
pub fn without_snapshot(body: &str) -> Option<String> {
    let mut v: serde_json::Value = serde_json::from_str(body).ok()?;
    let m = v.get_mut("data")?.as_object_mut()?;
    m.remove("snapshot_jpeg")?;
    m.insert("snapshot_withheld".into(), WITHHELD.into());
    Some(v.to_string())
}

/// The delivery task of one hook: the oldest pending event first, one at a time.
async fn deliver(hook: Arc<Hook>, mut shutdown: watch::Receiver<bool>, private: Arc<AtomicBool>) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs_f64(hook.cfg.timeout_s)))
        .http_status_as_error(false)
        .max_redirects(0)
        .max_redirects_will_error(false)
        .user_agent(format!("gaze/{}", env!("CARGO_PKG_VERSION")))
        .build()
        .into();
    let mut rng = rand::rngs::StdRng::from_entropy();
    loop {
        let Some((seq, stored, due)) = hook.head() else {
            tokio::select! {
                _ = hook.wake.notified() => continue,
                _ = crate::service::stopped(&mut shutdown) => return,
            }
        };
        if let Some(due) = due.filter(|d| *d > Instant::now()) {
            tokio::select! {
                _ = tokio::time::sleep_until(due) => {}
                _ = hook.wake.notified() => {}
                _ = crate::service::stopped(&mut shutdown) => return,
            }
            continue;
        }
        let (a, h) = (agent.clone(), hook.clone());
        let body = match private.load(Ordering::SeqCst).then(|| without_snapshot(&stored.body)).flatten() {
            Some(stripped) => stripped,
            None => stored.body.clone(),
        };
        let attempt = tokio::task::spawn_blocking(move || post(&a, &h.cfg, &stored, &body));
        let outcome = tokio::select! {
            r = attempt => r.unwrap_or_else(|e| Err(Failure { permanent: false, not_found: false, message: format!("attempt panicked: {e}") })),
            _ = crate::service::stopped(&mut shutdown) => return,
        };
        hook.settle(seq, outcome, &mut rng);
    }
}

use rand::SeedableRng;

/// One attempt: POST the stored body, signed when the hook has a secret.
fn post(agent: &ureq::Agent, cfg: &WebhookConfig, stored: &Stored, body: &str) -> Result<(), Failure> {
    let mut req = agent
        .post(&cfg.url)
        .header("content-type", "application/json")
        .header("x-gaze-event", &stored.event)
        .header("x-gaze-id", &stored.id)
        .header("x-gaze-attempt", (stored.attempts + 1).to_string());
    if let Some(secret) = &cfg.secret {
        let ts = (unix_now() as u64).to_string();
        req = req
            .header("x-gaze-signature", signature(secret.expose(), &ts, body.as_bytes()))
            .header("x-gaze-timestamp", ts);
    }
    match req.send(body.as_bytes()) {
        Ok(resp) => {
            let status = resp.status();
            let code = status.as_u16();
            if status.is_success() {
                Ok(())
            } else {
                let why = format!("HTTP {code} {}", status.canonical_reason().unwrap_or(""));
                let message = why.trim_end().to_string();
                // A redirect is not followed, and a client error other than 404, 408 and 429
                // will not go away by trying again: both go to the dead letters at once. A
                // 404 is retried for a while (`settle`): Home Assistant answers 404 while it
                // starts.
                let not_found = code == 404;
                let permanent =
                    status.is_redirection() || (status.is_client_error() && !matches!(code, 404 | 408 | 429));
                Err(Failure { permanent, not_found, message })
            }
        }
        Err(e) => Err(Failure { permanent: false, not_found: false, message: describe(&e, cfg) }),
    }
}

/// An attempt's error in words, without the URL's path (it may be the secret).
fn describe(e: &ureq::Error, cfg: &WebhookConfig) -> String {
    let text = match e {
        ureq::Error::Timeout(_) => format!("no answer within {} s", cfg.timeout_s),
        ureq::Error::ConnectionFailed => "could not connect".into(),
        ureq::Error::HostNotFound => "host not found".into(),
        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::ConnectionRefused => "connection refused".into(),
        other => other.to_string(),
    };
    let path = url::Url::parse(&cfg.url).map(|u| u.path().to_string()).unwrap_or_default();
    let mut text = text.replace(&cfg.url, &cfg.shown_url());
    if path.len() > 1 {
        text = text.replace(&path, "/…");
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hook(url: &str, events: &[&str]) -> WebhookConfig {
        WebhookConfig {
            name: None,
            url: url.into(),
            events: events.iter().map(|s| s.to_string()).collect(),
            secret: None,
            include_snapshot: false,
            timeout_s: 10.0,
            max_attempts: 3,
            backoff_initial_s: 1.0,
            backoff_max_s: 8.0,
            not_found_retry_s: 300.0,
        }
    }

    #[test]
    fn bad_entries_name_their_key() {
        let e = hook("ftp://x/y", &["look.done"]).validate(2).unwrap_err();
        assert!(e.starts_with("webhooks[2].url") && e.contains("http"), "{e}");
        let e = hook("http://x/y", &["look.dne"]).validate(0).unwrap_err();
        assert!(e.starts_with("webhooks[0].events") && e.contains("look.dne"), "{e}");
        let e = hook("http://x/y", &[]).validate(0).unwrap_err();
        assert!(e.starts_with("webhooks[0].events"), "{e}");
        assert!(hook("not a url", &["*"]).validate(0).unwrap_err().starts_with("webhooks[0].url"));
        hook("https://ha.example:8123/api/webhook/abc", &["*"]).validate(0).unwrap();
        let twice = [hook("http://x/y", &["*"]), hook("http://x/y", &["*"])];
        assert!(validate_all(&twice).unwrap_err().contains("webhooks[1].name"));
    }

    /// In privacy mode a body is sent without its frame, and says why; others go as they are.
    #[test]
    fn a_body_loses_its_snapshot_in_privacy_mode() {
        let body = serde_json::json!({
            "id": "evt_1", "event": "look.done", "node": "gaze",
            "data": { "id": 7, "snapshot_url": "/api/v1/looks/7/snapshot.jpg", "snapshot_jpeg": "/9j/4AAQ" },
        })
        .to_string();
        let v: serde_json::Value = serde_json::from_str(&without_snapshot(&body).unwrap()).unwrap();
        assert_eq!(v["data"].get("snapshot_jpeg"), None, "{v}");
        assert_eq!(v["data"]["snapshot_withheld"], WITHHELD);
        assert_eq!((v["id"].clone(), v["data"]["id"].clone()), (serde_json::json!("evt_1"), serde_json::json!(7)));
        let plain = serde_json::json!({ "id": "evt_2", "event": "arm.online", "data": {} }).to_string();
        assert_eq!(without_snapshot(&plain), None);
        assert_eq!(without_snapshot("not json"), None);
    }

    #[test]
    fn the_signature_is_hmac_sha256_of_timestamp_dot_body() {
        // printf '1700000000.{"id":"evt_1"}' | openssl dgst -sha256 -hmac 'a-secret-key'
        assert_eq!(
            signature("a-secret-key", "1700000000", br#"{"id":"evt_1"}"#),
            "sha256=68e15aeecae122e477d1f385ab8825326e34011944de7b06e587592a72e10721"
        );
    }

    #[test]
    fn shown_urls_hide_the_path() {
        let h = hook("http://homeassistant.local:8123/api/webhook/s3cret-id?x=1", &["*"]);
        assert_eq!(h.shown_url(), "http://homeassistant.local:8123/…");
    }

    #[test]
    fn backoff_doubles_with_jitter_up_to_the_cap() {
        let dir = tempfile::tempdir().unwrap();
        let h = Hook::open(hook("http://x/y", &["*"]), dir.path()).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        for (failed, lo, hi) in [(1, 0.5, 1.0), (2, 1.0, 2.0), (3, 2.0, 4.0), (4, 4.0, 8.0), (9, 4.0, 8.0)] {
            for _ in 0..20 {
                let d = h.backoff(failed, &mut rng).as_secs_f64();
                assert!((lo..=hi).contains(&d), "after {failed} failures: {d}");
            }
        }
    }

    fn stored(id: &str) -> Stored {
        Stored {
            id: id.into(),
            event: "look.done".into(),
            created: 1.0,
            body: format!("{{\"id\":\"{id}\"}}"),
            attempts: 0,
            last_error: None,
            failed_at: None,
        }
    }

    #[test]
    fn pending_events_survive_a_reopen_in_order_and_dead_letters_stay_dead() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = hook("http://x/y", &["*"]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        {
            let h = Hook::open(cfg.clone(), dir.path()).unwrap();
            for id in ["a", "b", "c", "d"] {
                h.enqueue(stored(id)).unwrap();
            }
            let (seq, _, _) = h.head().unwrap();
            h.settle(seq, Ok(()), &mut rng);
            let (seq, _, _) = h.head().unwrap();
            h.settle(seq, Err(Failure { permanent: false, not_found: false, message: "HTTP 500".into() }), &mut rng);
            let (seq2, e, due) = h.head().unwrap();
            assert_eq!((seq2, e.attempts, e.id.as_str()), (seq, 1, "b"));
            assert!(due.is_some());
            h.settle(seq, Err(Failure { permanent: true, not_found: false, message: "HTTP 410".into() }), &mut rng);
        }
        // A write cut short by a crash leaves a temporary file, which goes.
        let pending = dir.path().join(cfg.key()).join("pending");
        std::fs::write(pending.join(".000.json.tmp"), b"{").unwrap();
        let h = Hook::open(cfg, dir.path()).unwrap();
        let st = h.status();
        assert_eq!(st.pending_events.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), ["c", "d"]);
        assert_eq!((st.delivered, st.failed), (1, 1));
        assert_eq!(st.dead_letters[0].id, "b");
        assert_eq!(st.dead_letters[0].last_error.as_deref(), Some("HTTP 410"));
        assert!(!pending.join(".000.json.tmp").exists());
        assert_eq!(h.retry_dead().unwrap(), 1);
        assert_eq!(h.head().unwrap().1.id, "b", "a retried letter keeps its place");
    }

    /// Home Assistant answers 404 for its webhook URLs while it starts: a 404 is retried
    /// until the receiver has answered nothing but 404 for `not_found_retry_s`.
    #[test]
    fn a_404_is_retried_for_a_while_before_it_is_given_up_on() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let not_found = || Err(Failure { permanent: false, not_found: true, message: "HTTP 404 Not Found".into() });
        let cfg = WebhookConfig { max_attempts: 100, ..hook("http://x/y", &["*"]) };
        let h = Hook::open(cfg.clone(), dir.path()).unwrap();
        h.enqueue(stored("a")).unwrap();
        for _ in 0..3 {
            let (seq, _, _) = h.head().unwrap();
            h.settle(seq, not_found(), &mut rng);
        }
        let st = h.status();
        assert_eq!((st.pending, st.failed), (1, 0), "three 404s within the window: still pending");
        let (seq, _, _) = h.head().unwrap();
        h.settle(seq, Ok(()), &mut rng);
        assert_eq!(h.status().delivered, 1);

        // With no window a 404 is given up on at once, as before.
        let cfg = WebhookConfig { name: Some("strict".into()), not_found_retry_s: 0.0, ..cfg };
        let h = Hook::open(cfg, dir.path()).unwrap();
        h.enqueue(stored("b")).unwrap();
        let (seq, _, _) = h.head().unwrap();
        h.settle(seq, not_found(), &mut rng);
        let st = h.status();
        assert_eq!((st.pending, st.failed), (0, 1));
    }
}
