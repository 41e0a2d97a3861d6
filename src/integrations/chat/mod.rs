//! Chat bots: "where are my headphones?" typed into Telegram, Slack or Discord, answered
//! with the photo.
//!
//! One command path for the three platforms: a message becomes a [`Command`] (look,
//! snapshot, home, stop, status, help), [`Chat::accept`] checks the per-user rate limit and
//! writes the audit line and the `chat.command` event, and [`execute`] runs the command
//! through the operations layer (`service::ops`: `instruct`, `pose`, `stop`,
//! `set_privacy`, the camera's frame), as HTTP and MQTT do. So a chat look passes the same
//! instruction checks, motion queue, limits and refusals as HTTP, the reply is written
//! from the typed outcome, and a refusal is an `operation.refused` event too. Nothing here
//! calls the arm.
//!
//! Each platform adapter is only transport: receive, verify, check its allow-list,
//! acknowledge, reply (`telegram`, `slack`, `discord`). Outbound HTTP runs on short-lived
//! threads ([`Http`]), so a long poll never holds up the daemon's exit, and its errors are
//! scrubbed of the bot tokens.

pub mod discord;
pub mod slack;
pub mod telegram;

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::time::Instant;

use crate::service::events::Event;
use crate::service::motion::{LookResult, ResolvedAs};
use crate::service::ops::{self, Instructed, Refusal, Via};
use crate::service::schedule::watches::ChatTarget;
use crate::service::Core;
use crate::service::ServiceError;

/// `[chat]`: what the three platforms share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChatConfig {
    /// Commands that move the arm or take a photo (look, snapshot, home) one user may send
    /// per minute, on each platform; more are refused politely. `/stop`, `/status` and
    /// `/help` are never limited.
    pub per_user_per_minute: u32,
    /// The pose of `/home`, joints 1–4, degrees.
    pub home_joints: [f64; 4],
}

impl Default for ChatConfig {
    fn default() -> Self {
        ChatConfig { per_user_per_minute: 4, home_joints: [0.0; 4] }
    }
}

impl ChatConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=600).contains(&self.per_user_per_minute) {
            return Err(format!("chat.per_user_per_minute {} must be within 1–600", self.per_user_per_minute));
        }
        if self.home_joints.iter().any(|j| !j.is_finite()) {
            return Err("chat.home_joints must be four finite angles in degrees".into());
        }
        Ok(())
    }
}

/// The chat bots' sections of the configuration, and what they need of the others.
#[derive(Debug, Clone, Default)]
pub struct ChatSettings {
    pub chat: ChatConfig,
    pub telegram: telegram::TelegramConfig,
    pub slack: slack::SlackConfig,
    pub discord: discord::DiscordConfig,
    /// Where Telegram's long polling keeps its offset (`telegram.offset_file`, else
    /// `<model.dir>/telegram-offset.json`).
    pub telegram_offset: std::path::PathBuf,
    /// The daemon's public URL (`server.public_url`) when anyone may read its snapshots:
    /// Slack then shows a look's photo by its link instead of an upload.
    pub public_snapshots: Option<String>,
    /// Longest instruction (`service.max_instruction_chars`): Discord's option length.
    pub max_instruction_chars: usize,
}

/// Checks `[chat]`, `[telegram]`, `[slack]` and `[discord]`; the message names the key.
pub fn validate(cfg: &ChatSettings) -> Result<(), String> {
    cfg.chat.validate()?;
    cfg.telegram.validate()?;
    cfg.slack.validate()?;
    cfg.discord.validate()
}

/// Where a command came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Platform {
    Telegram,
    Slack,
    Discord,
}

impl Platform {
    pub fn as_str(self) -> &'static str {
        match self {
            Platform::Telegram => "telegram",
            Platform::Slack => "slack",
            Platform::Discord => "discord",
        }
    }
}

/// What a chat message asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// Point the camera (the instruction as typed; the API checks it).
    Look(String),
    Snapshot,
    Home,
    Stop,
    Status,
    Help,
    /// Privacy mode on (`true`), off, or its state (`None`).
    Privacy(Option<bool>),
    /// A slash command gaze does not know (its name).
    Unknown(String),
}

impl Command {
    /// The name in the audit line and the event.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Look(_) => "look",
            Command::Snapshot => "snapshot",
            Command::Home => "home",
            Command::Stop => "stop",
            Command::Status => "status",
            Command::Help => "help",
            Command::Privacy(_) => "privacy",
            Command::Unknown(_) => "unknown",
        }
    }

    /// Whether it counts against the rate limit (it moves the arm or takes a photo).
    fn limited(&self) -> bool {
        matches!(self, Command::Look(_) | Command::Snapshot | Command::Home)
    }
}

/// A command by its name (`look`, `snapshot`, …) and its argument text.
pub fn command(name: &str, args: &str) -> Command {
    match name.to_ascii_lowercase().as_str() {
        "look" | "find" => Command::Look(args.trim().to_string()),
        "snapshot" | "photo" => Command::Snapshot,
        "home" => Command::Home,
        "stop" => Command::Stop,
        "status" => Command::Status,
        "help" | "start" => Command::Help,
        "privacy" => Command::Privacy(match args.trim().to_ascii_lowercase().as_str() {
            "on" => Some(true),
            "off" => Some(false),
            _ => None,
        }),
        other => Command::Unknown(other.chars().take(32).collect()),
    }
}

/// A message's text: `/look <text>` (also `/look@bot <text>`, as Telegram writes commands
/// in groups), `/snapshot`, `/home`, `/stop`, `/status`, `/help`, or plain text, which is
/// a look.
pub fn parse(text: &str) -> Command {
    let t = text.trim();
    match t.strip_prefix('/') {
        Some(rest) => {
            let (word, args) = rest.split_once(char::is_whitespace).unwrap_or((rest, ""));
            let name = word.split('@').next().unwrap_or("");
            command(name, args)
        }
        None => Command::Look(t.to_string()),
    }
}

/// The text of one slash command whose name is the app's own (Slack's `/gaze <text>`):
/// a single command word (`snapshot`, `stop`, …) is that command, anything else a look.
pub fn parse_words(text: &str) -> Command {
    let t = text.trim().trim_start_matches('/');
    match command(t, "") {
        Command::Unknown(_) | Command::Look(_) => Command::Look(text.trim().to_string()),
        c => c,
    }
}

/// What gaze answers: text, and the photo when there is one.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub text: String,
    pub jpeg: Option<Vec<u8>>,
    /// The look's id, when the reply is a look's (for a snapshot URL).
    pub look_id: Option<u64>,
}

impl Reply {
    pub fn text(t: impl Into<String>) -> Reply {
        Reply { text: t.into(), jpeg: None, look_id: None }
    }
}

/// Who sent a command: the platform, the user's id there, and where (a chat, channel or
/// guild id) for the audit line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sender {
    pub platform: Platform,
    pub user: String,
    pub place: String,
}

/// The chat layer's state: the per-user rate limit, and what each hook has seen (so that
/// a replayed request runs nothing).
#[derive(Debug)]
pub struct Chat {
    /// The platforms' sections.
    pub cfg: ChatSettings,
    per_minute: usize,
    recent: Mutex<HashMap<(Platform, String), VecDeque<Instant>>>,
    /// Slack: the signatures of the requests run, until their timestamp is too old.
    pub slack_seen: Seen,
    /// Discord: the ids of the interactions run, until their timestamp is too old.
    pub discord_seen: Seen,
    /// Telegram's webhook: the `update_id`s run, for a day.
    pub telegram_seen: Seen,
}

/// Keys a hook has run (a Slack signature, a Discord interaction id, a Telegram
/// `update_id`), each until its expiry (Unix seconds): bounded by the window (an expired
/// key is dropped on the next insert) and by `cap` (the key that expires first goes when
/// it is full; filling it takes `cap` authentic requests within one window).
#[derive(Debug)]
pub struct Seen {
    cap: usize,
    keys: Mutex<HashMap<String, i64>>,
}

impl Seen {
    pub fn new(cap: usize) -> Seen {
        Seen { cap: cap.max(1), keys: Mutex::default() }
    }

    /// Records `key` until `expires` and says whether it is new: `false` for a key seen
    /// before that has not expired at `now` (a replay: run nothing).
    pub fn first_time(&self, key: &str, expires: i64, now: i64) -> bool {
        let mut keys = self.keys.lock().expect("chat replay guard");
        keys.retain(|_, e| *e >= now);
        if keys.contains_key(key) {
            return false;
        }
        if keys.len() >= self.cap {
            if let Some(soonest) = keys.iter().min_by_key(|(_, e)| **e).map(|(k, _)| k.clone()) {
                keys.remove(&soonest);
            }
        }
        keys.insert(key.to_string(), expires);
        true
    }

    /// Keys remembered now.
    pub fn len(&self) -> usize {
        self.keys.lock().expect("chat replay guard").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Most keys each hook's replay guard keeps.
pub const SEEN_CAP: usize = 4096;

/// The help text every platform shows.
pub const HELP: &str = "Tell me what to look at and I send the photo:\n\
    /look where are my headphones? (or just the text)\n\
    /snapshot: the camera's view now\n\
    /home: back to the home pose\n\
    /stop: stop the arm\n\
    /status: arm, camera and model\n\
    /privacy on|off: park the arm and cover the camera, or uncover it\n\
    Also: \"more to the left\", \"a little up\", \"back\", \"again\", \"save this view as door\", \"door\"";

impl Chat {
    pub fn new(cfg: ChatSettings) -> Chat {
        Chat {
            per_minute: cfg.chat.per_user_per_minute as usize,
            cfg,
            recent: Mutex::default(),
            slack_seen: Seen::new(SEEN_CAP),
            discord_seen: Seen::new(SEEN_CAP),
            telegram_seen: Seen::new(SEEN_CAP),
        }
    }

    /// A command from someone on the platform's allow-list: refused (with the reply) when
    /// the user is over the rate limit; otherwise logged (the audit line), published as a
    /// `chat.command` event and handed back to run with [`execute`].
    pub fn accept(&self, core: &Core, who: &Sender, cmd: Command) -> Result<Command, Reply> {
        if cmd.limited() {
            let now = Instant::now();
            let mut recent = self.recent.lock().expect("chat rate limit");
            let times = recent.entry((who.platform, who.user.clone())).or_default();
            while times.front().is_some_and(|t| now.duration_since(*t) >= Duration::from_secs(60)) {
                times.pop_front();
            }
            if times.len() >= self.per_minute {
                let wait = times.front().map(|t| 60u64.saturating_sub(now.duration_since(*t).as_secs())).unwrap_or(60);
                tracing::warn!(
                    target: "gaze::audit",
                    "chat {} user {} in {}: {} refused, over {} a minute",
                    who.platform.as_str(), who.user, who.place, cmd.name(), self.per_minute
                );
                return Err(Reply::text(format!(
                    "Slow down, please: at most {} looks or photos a minute. Try again in {} s.",
                    self.per_minute,
                    wait.max(1)
                )));
            }
            times.push_back(now);
        }
        let instruction = match &cmd {
            Command::Look(t) => Some(t.clone()),
            _ => None,
        };
        tracing::info!(
            target: "gaze::audit",
            "chat {} user {} in {}: {}{}",
            who.platform.as_str(),
            who.user,
            who.place,
            cmd.name(),
            instruction.as_deref().map(|t| format!(" {:?}", short(t, 80))).unwrap_or_default()
        );
        core.events.send(Event::ChatCommand {
            platform: who.platform.as_str().into(),
            user: who.user.clone(),
            place: who.place.clone(),
            command: cmd.name().into(),
            instruction,
        });
        Ok(cmd)
    }

    /// The refusal for someone not on the allow-list (logged; nothing moves).
    pub fn refuse(&self, who: &Sender, key: &str) -> Reply {
        tracing::warn!(
            target: "gaze::audit",
            "chat {} user {} in {}: refused, not in {key}",
            who.platform.as_str(), who.user, who.place
        );
        Reply::text(format!(
            "Sorry, this gaze answers only the people it was set up for. (Your {} id is {}; the owner can add it to {key}.)",
            who.platform.as_str(),
            who.user
        ))
    }
}

/// The first `n` characters of `s`, with `…` when cut.
pub fn short(s: &str, n: usize) -> String {
    match s.char_indices().nth(n) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

impl Platform {
    /// The interface an operation from this platform comes through.
    pub fn via(self) -> Via {
        match self {
            Platform::Telegram => Via::Telegram,
            Platform::Slack => Via::Slack,
            Platform::Discord => Via::Discord,
        }
    }

    fn of(name: &str) -> Option<Platform> {
        match name {
            "telegram" => Some(Platform::Telegram),
            "slack" => Some(Platform::Slack),
            "discord" => Some(Platform::Discord),
            _ => None,
        }
    }
}

/// A refusal as a chat reply: the message, and what the user can do.
pub fn refusal_text(e: &ServiceError) -> String {
    match Refusal::hint(e) {
        Some(h) => format!("{e} ({}) — {h}", e.code()),
        None => format!("{e} ({})", e.code()),
    }
}

/// Runs an accepted command through the operations layer (`service::ops`) and shapes the
/// reply from its typed outcome. `here`: the chat it came from, told of the firings of a
/// watch it starts.
pub async fn execute(core: &Arc<Core>, chat: &Chat, cmd: &Command, here: &ChatTarget) -> Reply {
    match run(core, chat, cmd, here).await {
        Ok(r) => r,
        Err(e) => Reply::text(refusal_text(&e)),
    }
}

async fn run(core: &Arc<Core>, chat: &Chat, cmd: &Command, here: &ChatTarget) -> Result<Reply, ServiceError> {
    let via = Platform::of(&here.platform).map_or(Via::Daemon, Platform::via);
    match cmd {
        Command::Look(text) => match ops::instruct(core, via, text, false).await? {
            Instructed::Watching(w) => {
                let told = match can_notify(&chat.cfg, here) {
                    Ok(()) => match core.watches.set_notify(w.id, here.clone()) {
                        Ok(()) => "I tell you here, with the photo".to_string(),
                        Err(e) => format!("I cannot tell you here ({e})"),
                    },
                    Err(why) => format!("I cannot tell you here ({why})"),
                };
                Ok(Reply::text(format!(
                    "Watching (watch {}): I check every {} s whether the view shows “{}”; when it does, {told}, and \
                     a watch.fired event goes out (webhooks, MQTT, the page's events).",
                    w.id, w.spec.every_s, w.spec.condition
                )))
            }
            Instructed::Saved { preset, replaced } => {
                let again = if replaced { " (it replaces the old one)" } else { "" };
                let name = preset.name;
                Ok(Reply {
                    text: format!("Saved this view as “{name}”{again}; say “{name}” to come back to it."),
                    jpeg: core.preset_thumbnail(&name).ok().map(|b| b.to_vec()),
                    look_id: None,
                })
            }
            Instructed::Look(pending) => {
                let r = pending.result().await?;
                let jpeg = core.look_jpeg(r.id).ok().flatten().map(|b| b.to_vec());
                Ok(Reply { text: caption(&r), jpeg, look_id: Some(r.id) })
            }
        },
        Command::Snapshot => {
            let jpeg = ops::camera_frame(core)?;
            Ok(Reply { text: "The camera's view now.".into(), jpeg: Some(jpeg.to_vec()), look_id: None })
        }
        Command::Home => {
            ops::pose(core, via, chat.cfg.chat.home_joints)?.result().await?;
            Ok(Reply::text("Back at the home pose."))
        }
        Command::Stop => {
            let s = ops::stop(core, via).await?;
            Ok(Reply::text(if s.ended_exploration { "Stopped (the exploration ended)." } else { "Stopped." }))
        }
        Command::Status => Ok(Reply::text(status_text(core))),
        Command::Help => Ok(Reply::text(HELP)),
        Command::Privacy(on) => {
            let on = match on {
                Some(on) => ops::set_privacy(core, via, *on).await?.on,
                None => core.privacy.state().on,
            };
            Ok(Reply::text(if on {
                "Privacy mode is on: the arm is parked and the camera covered. /privacy off to end it."
            } else {
                "Privacy mode is off."
            }))
        }
        Command::Unknown(name) => Ok(Reply::text(format!("I don't know /{name}.\n{HELP}"))),
    }
}

/// A look's caption from its typed result: the instruction, found or not (or what was
/// done, for a preset, a relative move or back, which no VLM judged), the joints, the score
/// and σ, the time.
pub fn caption(r: &LookResult) -> String {
    let joints: Vec<String> = r.joints.commanded.iter().map(|j| format!("{j:.1}°")).collect();
    let secs = r.timings.total_ms / 1000.0;
    if r.resolved_as != ResolvedAs::Vlm {
        let action = r.action.as_deref().unwrap_or("done");
        return format!("“{}”: {action}\njoints {} · {secs:.1} s", r.instruction, joints.join(", "));
    }
    let found = if r.found { "found" } else { "not sure it is in view" };
    format!(
        "“{}”: {found} (confidence {:.2}, {} view(s) tried)\njoints {}\nscore {:.3}, σ {:.3} · {secs:.1} s",
        r.instruction,
        r.confidence,
        r.attempts.len(),
        joints.join(", "),
        r.predicted.score,
        r.predicted.sigma,
    )
}

fn status_text(core: &Core) -> String {
    let arm = core.arm.snapshot();
    let joints = arm
        .commanded
        .map(|c| c.iter().map(|j| format!("{j:.1}°")).collect::<Vec<_>>().join(", "))
        .unwrap_or_else(|| "unknown".into());
    let camera = matches!(core.camera.status().0, crate::camera::CameraStatus::Online);
    let brain = core.brain.view();
    let (waiting, capacity) = (core.motion.waiting(), core.motion.capacity());
    format!(
        "arm {}{}, joints {joints}\ncamera {}\nmodel {}{}\nqueue {waiting} waiting of {capacity}{}",
        if arm.online() { "online" } else { "offline" },
        if arm.moving { " (moving)" } else { "" },
        if camera { "online" } else { "offline" },
        brain.model.as_deref().unwrap_or("none"),
        if core.brain.is_training() { " (training)" } else { "" },
        if core.privacy.state().on { "\nprivacy mode on" } else { "" },
    )
}

/// One outbound request.
#[derive(Debug, Clone)]
pub struct Out {
    pub method: &'static str,
    pub url: String,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Out {
    pub fn post(url: impl Into<String>, content_type: &str, body: Vec<u8>) -> Out {
        Out { method: "POST", url: url.into(), headers: vec![("content-type".into(), content_type.into())], body }
    }
    pub fn json(method: &'static str, url: impl Into<String>, v: &Value) -> Out {
        Out {
            method,
            url: url.into(),
            headers: vec![("content-type".into(), "application/json; charset=utf-8".into())],
            body: v.to_string().into_bytes(),
        }
    }
    pub fn header(mut self, k: &str, v: impl Into<String>) -> Out {
        self.headers.push((k.into(), v.into()));
        self
    }
}

/// Outbound HTTP of a platform adapter: blocking ureq on a thread of its own per request
/// (a long poll must not hold up the daemon's exit, which waits for tokio's blocking
/// pool), errors scrubbed of the secrets (a Telegram token is part of its URLs).
#[derive(Clone)]
pub struct Http {
    agent: ureq::Agent,
    secrets: Arc<Vec<String>>,
}

impl Http {
    pub fn new(timeout: Duration, secrets: Vec<String>) -> Http {
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(timeout))
            .http_status_as_error(false)
            .max_redirects(0)
            .user_agent(format!("gaze/{}", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        Http { agent, secrets: Arc::new(secrets.into_iter().filter(|s| !s.is_empty()).collect()) }
    }

    /// Scrubs the secrets from a text.
    pub fn scrub(&self, s: &str) -> String {
        self.secrets.iter().fold(s.to_string(), |acc, secret| acc.replace(secret.as_str(), "***"))
    }

    /// Sends one request: status and body, or the transport error in words.
    pub async fn send(&self, out: Out) -> Result<(u16, Vec<u8>), String> {
        let agent = self.agent.clone();
        let (tx, rx) = tokio::sync::oneshot::channel();
        std::thread::Builder::new()
            .name("gaze-chat-http".into())
            .spawn(move || {
                let _ = tx.send(send_blocking(&agent, out));
            })
            .map_err(|e| format!("could not start a thread: {e}"))?;
        rx.await.unwrap_or_else(|_| Err("the request thread ended".into())).map_err(|e| self.scrub(&e))
    }

    /// [`Http::send`], tried again with a capped, jittered backoff while the answer is a
    /// transport error, 429 or 5xx (`attempts` in all).
    pub async fn send_retrying(&self, out: Out, attempts: u32) -> Result<(u16, Vec<u8>), String> {
        let mut delay = 0.5f64;
        let mut last = String::new();
        for i in 0..attempts.max(1) {
            if i > 0 {
                let jitter = 0.5 + rand::random::<f64>() * 0.5;
                tokio::time::sleep(Duration::from_secs_f64(delay * jitter)).await;
                delay = (delay * 2.0).min(30.0);
            }
            match self.send(out.clone()).await {
                Ok((s, b)) if s == 429 || s >= 500 => {
                    // Telegram and Discord say how long to wait.
                    let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
                    if let Some(after) = v["parameters"]["retry_after"].as_f64().or(v["retry_after"].as_f64()) {
                        delay = after.clamp(0.0, 60.0);
                    }
                    last = format!("HTTP {s}");
                }
                Ok(r) => return Ok(r),
                Err(e) => last = e,
            }
        }
        Err(last)
    }
}

fn send_blocking(agent: &ureq::Agent, out: Out) -> Result<(u16, Vec<u8>), String> {
    let result = match out.method {
        "GET" => {
            let mut r = agent.get(&out.url);
            for (k, v) in &out.headers {
                r = r.header(k, v);
            }
            r.call()
        }
        m => {
            let mut r = match m {
                "PUT" => agent.put(&out.url),
                "PATCH" => agent.patch(&out.url),
                _ => agent.post(&out.url),
            };
            for (k, v) in &out.headers {
                r = r.header(k, v);
            }
            r.send(&out.body[..])
        }
    };
    match result {
        Ok(mut resp) => {
            let status = resp.status().as_u16();
            let body = resp.body_mut().with_config().limit(16 << 20).read_to_vec().unwrap_or_default();
            Ok((status, body))
        }
        Err(ureq::Error::Timeout(_)) => Err("no answer in time".into()),
        Err(ureq::Error::ConnectionFailed) => Err("could not connect".into()),
        Err(ureq::Error::HostNotFound) => Err("host not found".into()),
        Err(e) => Err(e.to_string()),
    }
}

/// A `multipart/form-data` body.
pub struct Multipart {
    boundary: String,
    body: Vec<u8>,
}

impl Default for Multipart {
    fn default() -> Self {
        Multipart { boundary: format!("gaze-{:032x}", rand::random::<u128>()), body: Vec::new() }
    }
}

impl Multipart {
    pub fn text(mut self, name: &str, value: &str) -> Multipart {
        self.body.extend_from_slice(
            format!("--{}\r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\n", self.boundary).as_bytes(),
        );
        self.body.extend_from_slice(value.as_bytes());
        self.body.extend_from_slice(b"\r\n");
        self
    }

    pub fn file(mut self, name: &str, filename: &str, content_type: &str, bytes: &[u8]) -> Multipart {
        self.body.extend_from_slice(
            format!(
                "--{}\r\ncontent-disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\ncontent-type: {content_type}\r\n\r\n",
                self.boundary
            )
            .as_bytes(),
        );
        self.body.extend_from_slice(bytes);
        self.body.extend_from_slice(b"\r\n");
        self
    }

    /// The content type and the body.
    pub fn finish(mut self) -> (String, Vec<u8>) {
        self.body.extend_from_slice(format!("--{}--\r\n", self.boundary).as_bytes());
        (format!("multipart/form-data; boundary={}", self.boundary), self.body)
    }
}

/// Lower-case hex.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex to bytes, `None` when it is not hex.
pub fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect()
}

/// Equal, in time that does not depend on where they differ.
pub fn same_bytes(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A hook's error in the API's one shape, `{"error": {"code", "message"}}` (the hooks are
/// HTTP routes the API mounts; `integrations` sits below `api` and does not reach into it).
pub fn error_response(status: axum::http::StatusCode, code: &str, message: &str) -> axum::response::Response {
    use axum::response::IntoResponse;
    (status, axum::Json(serde_json::json!({ "error": { "code": code, "message": message } }))).into_response()
}

/// The `401` of a hook whose request does not verify (the one error shape).
pub fn unauthorized(message: &str) -> axum::response::Response {
    error_response(axum::http::StatusCode::UNAUTHORIZED, "bad_signature", message)
}

/// The `409` of a signed request that was already run (a replay): nothing runs again.
pub fn replayed(message: &str) -> axum::response::Response {
    tracing::warn!("chat: refused a replayed request: {message}");
    error_response(axum::http::StatusCode::CONFLICT, "replayed", message)
}

/// A hook's body, read only once its headers have passed (the platform is on, its
/// signature headers are there and fresh): within `server.body_limit_bytes`, as every
/// route. Errors in the API's one shape.
pub async fn body(req: axum::extract::Request) -> Result<axum::body::Bytes, axum::response::Response> {
    use axum::extract::FromRequest;
    use axum::http::StatusCode;
    axum::body::Bytes::from_request(req, &()).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            error_response(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", "the request body is over the limit")
        } else {
            error_response(StatusCode::BAD_REQUEST, "bad_body", &r.body_text())
        }
    })
}

/// The Unix time now, seconds.
pub fn unix_s() -> i64 {
    crate::service::jobs::unix_now() as i64
}

/// Starts the tasks of the configured platforms that run on their own (Telegram's long
/// polling, and the watch notifier); the hooks are routes of the API.
pub fn spawn(core: &Arc<Core>, chat: &Arc<Chat>) -> Vec<tokio::task::JoinHandle<()>> {
    let mut tasks = vec![];
    let cfg = &chat.cfg;
    if cfg.telegram.polling() {
        tasks.push(tokio::spawn(telegram::run(core.clone(), chat.clone())));
    }
    if cfg.telegram.enabled() || cfg.slack.enabled() || cfg.discord.enabled() {
        tasks.push(tokio::spawn(notify_watches(core.clone(), chat.clone())));
    }
    tasks
}

/// Whether a firing can be told to `to` (Slack and Discord need their bot token to post
/// unasked).
pub fn can_notify(cfg: &ChatSettings, to: &ChatTarget) -> Result<(), String> {
    match to.platform.as_str() {
        "telegram" if cfg.telegram.enabled() => Ok(()),
        "slack" if cfg.slack.bot_token.is_some() => Ok(()),
        "slack" => Err("set slack.bot_token to be told in Slack".into()),
        "discord" if cfg.discord.bot_token.is_some() => Ok(()),
        "discord" => Err("set discord.bot_token to be told in Discord".into()),
        other => Err(format!("{other} is not configured")),
    }
}

/// The text of a watch's firing in a chat.
pub fn fired_text(id: u64, condition: &str, fires: u32, score: f64, threshold: f64) -> String {
    format!(
        "Watch {id}: “{condition}” — it is in view now (firing {fires}; score {score:.3}, threshold {threshold:.3}). \
         Cancel it with DELETE /api/v1/watches/{id}."
    )
}

/// Tells each watch's firing, with its frame, to the chat that started the watch, until
/// shutdown.
async fn notify_watches(core: Arc<Core>, chat: Arc<Chat>) {
    let mut events = core.events.subscribe();
    let mut shutdown = core.shutdown.clone();
    loop {
        let e = tokio::select! {
            e = events.recv() => e,
            _ = crate::service::stopped(&mut shutdown) => return,
        };
        let (id, text) = match e {
            Ok(Event::WatchFired { id, condition, fires, score, threshold, .. }) => {
                (id, fired_text(id, &condition, fires, score, threshold))
            }
            Ok(_) => continue,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                tracing::warn!("chat: {n} events passed unseen (a watch's firing may not be told)");
                continue;
            }
            Err(_) => return,
        };
        let Some(to) = core.watches.get(id).ok().and_then(|w| w.notify) else { continue };
        let reply = Reply { text, jpeg: core.watch_snapshot(id).ok().map(|b| b.to_vec()), look_id: None };
        let chat = chat.clone();
        tokio::spawn(async move {
            let cfg = &chat.cfg;
            match to.platform.as_str() {
                "telegram" => match to.to.parse() {
                    Ok(id) => telegram::notify(&cfg.telegram, id, &reply).await,
                    Err(_) => tracing::warn!("chat: watch {id}: \"{}\" is not a Telegram chat id", to.to),
                },
                "slack" => slack::notify(&cfg.slack, &to.to, &reply).await,
                "discord" => discord::notify(&cfg.discord, &to.to, &reply).await,
                other => tracing::warn!("chat: watch {id}: unknown platform {other}"),
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_become_commands() {
        assert_eq!(parse("/look where are my headphones?"), Command::Look("where are my headphones?".into()));
        assert_eq!(parse("/look@gaze_bot the mug"), Command::Look("the mug".into()));
        assert_eq!(parse("  find the red cup "), Command::Look("find the red cup".into()));
        assert_eq!(parse("/look"), Command::Look(String::new()));
        assert_eq!(parse("/snapshot"), Command::Snapshot);
        assert_eq!(parse("/STOP"), Command::Stop);
        assert_eq!(parse("/start"), Command::Help);
        assert_eq!(parse("/selfdestruct now"), Command::Unknown("selfdestruct".into()));
        assert_eq!(parse_words("stop"), Command::Stop);
        assert_eq!(parse_words("the stop sign"), Command::Look("the stop sign".into()));
    }

    #[test]
    fn a_key_is_new_once_within_its_window_and_the_memory_is_bounded() {
        let seen = Seen::new(3);
        assert!(seen.first_time("a", 1_300, 1_000));
        assert!(!seen.first_time("a", 1_300, 1_100), "seen again within the window");
        assert!(!seen.first_time("a", 1_300, 1_300), "still at its expiry");
        assert!(seen.first_time("b", 1_400, 1_100));
        // Past its expiry a key is forgotten (its timestamp would be refused as stale anyway).
        assert!(seen.first_time("a", 1_601, 1_301));
        assert_eq!(seen.len(), 2, "b and the new a");
        // Expired keys go on the next insert: the memory is the window's, not all time's.
        assert!(seen.first_time("c", 3_000, 2_000));
        assert_eq!(seen.len(), 1);
        // Full: the key that expires first makes room.
        assert!(seen.first_time("d", 2_500, 2_000) && seen.first_time("e", 2_900, 2_000));
        assert!(seen.first_time("f", 2_950, 2_000));
        assert_eq!(seen.len(), 3);
        assert!(seen.first_time("d", 2_500, 2_000), "d, the soonest to expire, made room");
    }

    #[test]
    fn hex_round_trips_and_compares_whole() {
        assert_eq!(hex(&[0, 0xab, 0xff]), "00abff");
        assert_eq!(unhex("00abff").unwrap(), vec![0, 0xab, 0xff]);
        assert!(unhex("0g").is_none() && unhex("abc").is_none());
        assert!(same_bytes(b"abc", b"abc") && !same_bytes(b"abc", b"abd") && !same_bytes(b"ab", b"abc"));
    }

    #[test]
    fn secrets_are_scrubbed_from_errors() {
        let h = Http::new(Duration::from_secs(1), vec!["123:SECRET".into()]);
        assert_eq!(
            h.scrub("GET https://api/bot123:SECRET/getUpdates failed"),
            "GET https://api/bot***/getUpdates failed"
        );
    }

    fn look(resolved_as: ResolvedAs, action: Option<&str>) -> LookResult {
        use crate::service::motion::*;
        LookResult {
            id: 7,
            instruction: "find the mug".into(),
            resolved_as,
            action: action.map(str::to_string),
            found: true,
            confidence: 0.93,
            attempts: vec![],
            chosen: 0,
            joints: Joints { commanded: [10.0, -20.5, 30.0, 5.0], measured: [0.0; 6] },
            predicted: Predicted { score: 0.312, sigma: 0.05, loss: 0.0 },
            pb: vec![],
            model: Some("m".into()),
            method: "fast".into(),
            snapshot_url: String::new(),
            jpeg_base64: None,
            queue: QueueInfo { policy: "fifo".into(), position: 0, capacity: 8, waited_ms: 0.0 },
            timings: LookTimings { total_ms: 1834.0, ..Default::default() },
            motion: MotionWindow { started_s: 0.0, finished_s: 1.0 },
        }
    }

    #[test]
    fn the_caption_has_instruction_joints_score_sigma_and_time() {
        let c = caption(&look(ResolvedAs::Vlm, None));
        for part in ["find the mug", "found", "10.0°, -20.5°, 30.0°, 5.0°", "score 0.312", "σ 0.050", "1.8 s"] {
            assert!(c.contains(part), "{part} in {c}");
        }
    }

    #[test]
    fn a_view_the_instruction_layer_resolved_is_captioned_by_what_was_done() {
        let c = caption(&look(ResolvedAs::Relative, Some("turned the view 10° left; joint 4 stopped at its limit")));
        assert!(c.contains("joint 4 stopped at its limit") && c.contains("10.0°"), "{c}");
        assert!(!c.contains("score") && !c.contains("confidence"), "no VLM judged it: {c}");
    }

    #[test]
    fn a_refusal_says_its_code_and_what_to_do() {
        let t = refusal_text(&ServiceError::Privacy("privacy mode is on".into()));
        assert!(t.contains("privacy_mode") && t.contains("/privacy off"), "{t}");
    }
}
