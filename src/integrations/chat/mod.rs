//! Chat bots: "where are my headphones?" typed into Telegram, Slack or Discord, answered
//! with the photo.
//!
//! One command path for the three platforms: a message becomes a [`Command`] (look,
//! snapshot, home, stop, status, help), [`Chat::accept`] checks the per-user rate limit and
//! writes the audit line and the `chat.command` event, and [`execute`] sends the command
//! in-process through the API's own router with the daemon's token (as MQTT does):
//! `POST /look`, `GET /snapshot.jpg`, `POST /pose`, `POST /stop`, `GET /state`. So a chat look
//! passes the same instruction checks, motion queue, limits and errors as HTTP, and the
//! reply to a refused one is the API's own message. Nothing here calls the arm.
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

use axum::http::Method;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::time::Instant;

use crate::service::events::Event;
use crate::service::watches::ChatTarget;
use crate::service::Core;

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

/// Checks `[chat]`, `[telegram]`, `[slack]` and `[discord]`; the message names the key.
pub fn validate(cfg: &crate::config::Config) -> Result<(), String> {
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
    pub fn new(cfg: &ChatConfig) -> Chat {
        Chat {
            per_minute: cfg.per_user_per_minute as usize,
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

/// A request through the API's router in process, with the daemon's token: status and
/// body bytes.
async fn call(core: &Arc<Core>, method: Method, path: &str, body: Option<Value>) -> (u16, Vec<u8>) {
    use axum::http::header;
    use tower::ServiceExt;
    let mut b = axum::http::Request::builder().method(method).uri(path);
    if let Some(t) = core.cfg.server.token.as_deref() {
        b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    let req = match body {
        Some(v) => b.header(header::CONTENT_TYPE, "application/json").body(axum::body::Body::from(v.to_string())),
        None => b.body(axum::body::Body::empty()),
    };
    let Ok(req) = req else { return (500, b"{}".to_vec()) };
    // A router of its own per command (chat commands are few; the daemon's router is
    // not reachable from here without a reference cycle through `Core`).
    let app = crate::api::router(core.clone());
    let resp = match app.oneshot(req).await {
        Ok(r) => r,
        Err(never) => match never {},
    };
    let status = resp.status().as_u16();
    let bytes = axum::body::to_bytes(resp.into_body(), 16 << 20).await.unwrap_or_default();
    (status, bytes.to_vec())
}

/// The API's message of an error body.
fn api_message(status: u16, body: &[u8]) -> String {
    let v: Value = serde_json::from_slice(body).unwrap_or(Value::Null);
    v["error"]["message"].as_str().map(str::to_string).unwrap_or_else(|| format!("the request failed (HTTP {status})"))
}

async fn call_json(core: &Arc<Core>, method: Method, path: &str, body: Option<Value>) -> Result<(u16, Value), String> {
    let (status, bytes) = call(core, method, path, body).await;
    if (200..300).contains(&status) {
        Ok((status, serde_json::from_slice(&bytes).unwrap_or(Value::Null)))
    } else {
        Err(api_message(status, &bytes))
    }
}

/// Runs an accepted command through the API and shapes the reply.
/// `here`: the chat it came from, told of the firings of a watch it starts.
pub async fn execute(core: &Arc<Core>, cmd: &Command, here: &ChatTarget) -> Reply {
    match run(core, cmd, here).await {
        Ok(r) => r,
        Err(message) => Reply::text(message),
    }
}

async fn run(core: &Arc<Core>, cmd: &Command, here: &ChatTarget) -> Result<Reply, String> {
    let v1 = crate::api::PREFIX;
    match cmd {
        Command::Look(text) => {
            let body = json!({ "instruction": text, "wait": true });
            let (status, mut result) = call_json(core, Method::POST, &format!("{v1}/look"), Some(body)).await?;
            if status == 201 && result["resolved_as"] == "watch" {
                let w = &result["watch"];
                let told = match (w["id"].as_u64(), can_notify(core, here)) {
                    (Some(id), Ok(())) => match core.watches.set_notify(id, here.clone()) {
                        Ok(()) => "I tell you here, with the photo".to_string(),
                        Err(e) => format!("I cannot tell you here ({e})"),
                    },
                    (_, Err(why)) => format!("I cannot tell you here ({why})"),
                    (None, _) => "I cannot tell you here (the watch has no id)".to_string(),
                };
                return Ok(Reply::text(format!(
                    "Watching (watch {}): I check every {} s whether the view shows “{}”; when it does, {told}, and \
                     a watch.fired event goes out (webhooks, MQTT, the page's events).",
                    w["id"],
                    w["every_s"],
                    w["condition"].as_str().unwrap_or_default()
                )));
            }
            if status == 201 {
                // "Save this view as …".
                let name = result["preset"]["name"].as_str().unwrap_or_default().to_string();
                let url = result["preset"]["thumbnail_url"].as_str().unwrap_or_default().to_string();
                let (s, jpeg) = call(core, Method::GET, &url, None).await;
                let again = if result["replaced"].as_bool() == Some(true) { " (it replaces the old one)" } else { "" };
                return Ok(Reply {
                    text: format!("Saved this view as “{name}”{again}; say “{name}” to come back to it."),
                    jpeg: (s == 200).then_some(jpeg),
                    look_id: None,
                });
            }
            if status == 202 {
                result = follow_job(core, result["id"].as_u64().unwrap_or(0)).await?;
            }
            let id = result["id"].as_u64().ok_or("the look answered without an id")?;
            let (s, jpeg) = call(core, Method::GET, &format!("{v1}/looks/{id}/snapshot.jpg"), None).await;
            Ok(Reply { text: caption(&result), jpeg: (s == 200).then_some(jpeg), look_id: Some(id) })
        }
        Command::Snapshot => {
            let (s, jpeg) = call(core, Method::GET, &format!("{v1}/snapshot.jpg"), None).await;
            if s != 200 {
                return Err(api_message(s, &jpeg));
            }
            Ok(Reply { text: "The camera's view now.".into(), jpeg: Some(jpeg), look_id: None })
        }
        Command::Home => {
            let body = json!({ "joints": core.cfg.chat.home_joints, "wait": true });
            call_json(core, Method::POST, &format!("{v1}/pose"), Some(body)).await?;
            Ok(Reply::text("Back at the home pose."))
        }
        Command::Stop => {
            let (_, r) = call_json(core, Method::POST, &format!("{v1}/stop"), None).await?;
            Ok(Reply::text(if r["ended_exploration"].as_bool() == Some(true) {
                "Stopped (the exploration ended)."
            } else {
                "Stopped."
            }))
        }
        Command::Status => {
            let (_, s) = call_json(core, Method::GET, &format!("{v1}/state"), None).await?;
            Ok(Reply::text(status_text(&s)))
        }
        Command::Help => Ok(Reply::text(HELP)),
        Command::Privacy(on) => {
            let r = match on {
                Some(on) => call_json(core, Method::POST, &format!("{v1}/privacy"), Some(json!({ "on": on }))).await?.1,
                None => call_json(core, Method::GET, &format!("{v1}/privacy"), None).await?.1,
            };
            Ok(Reply::text(if r["on"].as_bool() == Some(true) {
                "Privacy mode is on: the arm is parked and the camera covered. /privacy off to end it."
            } else {
                "Privacy mode is off."
            }))
        }
        Command::Unknown(name) => Ok(Reply::text(format!("I don't know /{name}.\n{HELP}"))),
    }
}

/// A look that outlived the request's wait: its job, until it ends.
async fn follow_job(core: &Arc<Core>, id: u64) -> Result<Value, String> {
    let path = format!("{}/jobs/{id}", crate::api::PREFIX);
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let (_, job) = call_json(core, Method::GET, &path, None).await?;
        match job["status"].as_str() {
            Some("done") => return Ok(job["result"].clone()),
            Some("failed") | Some("cancelled") => {
                return Err(job["error"]["message"].as_str().unwrap_or("the look failed").to_string())
            }
            _ => {}
        }
    }
}

/// A look's caption: the instruction, found or not, the joints, the score and σ, the time.
pub fn caption(r: &Value) -> String {
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let joints: Vec<String> = r["joints"]["commanded"]
        .as_array()
        .map(|a| a.iter().map(|j| format!("{:.1}°", f(j))).collect())
        .unwrap_or_default();
    if let Some(action) = r["action"].as_str() {
        // A preset, a relative move or back: no VLM judged the view.
        return format!(
            "“{}”: {action}\njoints {} · {:.1} s",
            r["instruction"].as_str().unwrap_or(""),
            joints.join(", "),
            f(&r["timings"]["total_ms"]) / 1000.0,
        );
    }
    let found = if r["found"].as_bool() == Some(true) { "found" } else { "not sure it is in view" };
    format!(
        "“{}”: {found} (confidence {:.2})\njoints {}\nscore {:.3}, σ {:.3} · {:.1} s",
        r["instruction"].as_str().unwrap_or(""),
        f(&r["confidence"]),
        joints.join(", "),
        f(&r["predicted"]["score"]),
        f(&r["predicted"]["sigma"]),
        f(&r["timings"]["total_ms"]) / 1000.0,
    )
}

fn status_text(s: &Value) -> String {
    let online = |v: &Value| if v["status"]["online"].as_bool() == Some(true) { "online" } else { "offline" };
    let joints = s["arm"]["commanded"]
        .as_array()
        .map(|a| a.iter().map(|j| format!("{:.1}°", j.as_f64().unwrap_or(0.0))).collect::<Vec<_>>().join(", "))
        .unwrap_or_else(|| "unknown".into());
    format!(
        "arm {}{}, joints {joints}\ncamera {}\nmodel {}{}\nqueue {} waiting of {}",
        online(&s["arm"]),
        if s["arm"]["moving"].as_bool() == Some(true) { " (moving)" } else { "" },
        online(&s["camera"]),
        s["brain"]["model"].as_str().unwrap_or("none"),
        if s["brain"]["training"].as_bool() == Some(true) { " (training)" } else { "" },
        s["motion"]["waiting"],
        s["motion"]["capacity"],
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

/// The `401` of a hook whose request does not verify (the one error shape).
pub fn unauthorized(message: &str) -> axum::response::Response {
    use axum::response::IntoResponse;
    crate::api::error::ApiError::new(axum::http::StatusCode::UNAUTHORIZED, "bad_signature", message.to_string())
        .into_response()
}

/// The `409` of a signed request that was already run (a replay): nothing runs again.
pub fn replayed(message: &str) -> axum::response::Response {
    use axum::response::IntoResponse;
    tracing::warn!("chat: refused a replayed request: {message}");
    crate::api::error::ApiError::new(axum::http::StatusCode::CONFLICT, "replayed", message.to_string()).into_response()
}

/// A hook's body, read only once its headers have passed (the platform is on, its
/// signature headers are there and fresh): within `server.body_limit_bytes`, as every
/// route. Errors in the API's one shape.
pub async fn body(req: axum::extract::Request) -> Result<axum::body::Bytes, axum::response::Response> {
    use axum::extract::FromRequest;
    use axum::http::StatusCode;
    use axum::response::IntoResponse;
    axum::body::Bytes::from_request(req, &()).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            crate::api::error::ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "body_too_large",
                "the request body is over the limit",
            )
        } else {
            crate::api::error::ApiError::new(StatusCode::BAD_REQUEST, "bad_body", r.body_text())
        }
        .into_response()
    })
}

/// The Unix time now, seconds.
pub fn unix_s() -> i64 {
    crate::service::jobs::unix_now() as i64
}

/// Starts the tasks of the configured platforms that run on their own (Telegram's long
/// polling, and the watch notifier); the hooks are routes of the API.
pub fn spawn(core: &Arc<Core>) -> Vec<tokio::task::JoinHandle<()>> {
    let mut tasks = vec![];
    if core.cfg.telegram.polling() {
        tasks.push(tokio::spawn(telegram::run(core.clone())));
    }
    if core.cfg.telegram.enabled() || core.cfg.slack.enabled() || core.cfg.discord.enabled() {
        tasks.push(tokio::spawn(notify_watches(core.clone())));
    }
    tasks
}

/// Whether a firing can be told to `to` (Slack and Discord need their bot token to post
/// unasked).
pub fn can_notify(core: &Core, to: &ChatTarget) -> Result<(), String> {
    match to.platform.as_str() {
        "telegram" if core.cfg.telegram.enabled() => Ok(()),
        "slack" if core.cfg.slack.bot_token.is_some() => Ok(()),
        "slack" => Err("set slack.bot_token to be told in Slack".into()),
        "discord" if core.cfg.discord.bot_token.is_some() => Ok(()),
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
async fn notify_watches(core: Arc<Core>) {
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
        let core = core.clone();
        tokio::spawn(async move {
            match to.platform.as_str() {
                "telegram" => match to.to.parse() {
                    Ok(chat) => telegram::notify(&core.cfg.telegram, chat, &reply).await,
                    Err(_) => tracing::warn!("chat: watch {id}: \"{}\" is not a Telegram chat id", to.to),
                },
                "slack" => slack::notify(&core.cfg.slack, &to.to, &reply).await,
                "discord" => discord::notify(&core.cfg.discord, &to.to, &reply).await,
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

    #[test]
    fn the_caption_has_instruction_joints_score_sigma_and_time() {
        let r = json!({
            "instruction": "find the mug", "found": true, "confidence": 0.93,
            "joints": { "commanded": [10.0, -20.5, 30.0, 5.0] },
            "predicted": { "score": 0.312, "sigma": 0.05 },
            "timings": { "total_ms": 1834.0 },
        });
        let c = caption(&r);
        for part in ["find the mug", "found", "10.0°, -20.5°, 30.0°, 5.0°", "score 0.312", "σ 0.050", "1.8 s"] {
            assert!(c.contains(part), "{part} in {c}");
        }
    }
}
