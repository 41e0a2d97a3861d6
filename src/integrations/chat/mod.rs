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
    /// The daemon's public URL (`server.public_url`): the bot's own address, Discord's
    /// `User-Agent` URL when `discord.bot_url` is not set.
    pub public_url: Option<String>,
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
    /// The watches running.
    Watches,
    /// Cancel a watch (its id; `None`: the id is missing or not a number).
    Unwatch(Option<u64>),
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
            Command::Watches => "watches",
            Command::Unwatch(_) => "unwatch",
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
        "watches" => Command::Watches,
        "unwatch" => Command::Unwatch(args.trim().trim_start_matches('#').parse().ok()),
        other => Command::Unknown(other.chars().take(32).collect()),
    }
}

/// A message's text: `/look <text>` (also `/look@bot <text>`, as Telegram writes commands
/// in groups), `/snapshot`, `/home`, `/stop`, `/status`, `/help`, or plain text, which is
/// a look.
pub fn parse(text: &str) -> Command {
    parse_for(text, None).unwrap_or(Command::Unknown(String::new()))
}

/// [`parse`] for the bot named `me` (Telegram's user name, without `@`): a command
/// addressed to another bot (`/look@other_bot …`, in a group) is `None`, to be ignored.
/// With `me` unknown, every command is taken.
pub fn parse_for(text: &str, me: Option<&str>) -> Option<Command> {
    let t = text.trim();
    match t.strip_prefix('/') {
        Some(rest) => {
            let (word, args) = rest.split_once(char::is_whitespace).unwrap_or((rest, ""));
            let (name, to) = word.split_once('@').unwrap_or((word, ""));
            if let Some(me) = me.filter(|_| !to.is_empty()) {
                if !to.eq_ignore_ascii_case(me.trim_start_matches('@')) {
                    return None;
                }
            }
            Some(command(name, args))
        }
        None => Some(Command::Look(t.to_string())),
    }
}

/// The text of one slash command whose name is the app's own (Slack's `/gaze <text>`):
/// a command word alone (`snapshot`, `stop`, `watches`, …) is that command, `privacy on|off`
/// and `unwatch <id>` are theirs, anything else a look ("the stop sign").
pub fn parse_words(text: &str) -> Command {
    let t = text.trim().trim_start_matches('/');
    let (word, args) = t.split_once(char::is_whitespace).unwrap_or((t, ""));
    let takes_args = matches!(word.to_ascii_lowercase().as_str(), "privacy" | "unwatch");
    if !args.trim().is_empty() && !takes_args {
        return Command::Look(text.trim().to_string());
    }
    match command(word, args) {
        Command::Unknown(_) => Command::Look(text.trim().to_string()),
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
    /// Where the photo can be read on the daemon (`server.public_url` or the bound
    /// address), for a platform that refuses the photo itself.
    pub url: Option<String>,
}

impl Reply {
    pub fn text(t: impl Into<String>) -> Reply {
        Reply { text: t.into(), jpeg: None, look_id: None, url: None }
    }
}

/// The daemon's URL of `path` under the API (`/looks/7/snapshot.jpg`), when it is known.
pub fn api_url(core: &Core, path: &str) -> Option<String> {
    core.public_base.get().map(|b| format!("{}{}{path}", b.trim_end_matches('/'), crate::service::API_PREFIX))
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
    /// What could not be told to a chat (a watch's firing the platform refused), by
    /// platform and chat: said with the next reply there.
    undelivered: Mutex<HashMap<(String, String), Vec<String>>>,
    /// Discord: the last interaction's application id and token in each channel, and when
    /// it came (a token lasts 15 minutes): a firing the bot may not post goes there.
    pub discord_tokens: Mutex<HashMap<String, (String, String, Instant)>>,
    /// Telegram: the bot's user name (`getMe`), to ignore commands addressed to other bots.
    pub telegram_me: std::sync::OnceLock<String>,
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

/// How a command is typed on a platform: `/privacy off` (Telegram), `/gaze privacy off`
/// (Slack: the app's `/gaze`), `/privacy state:off` (Discord: the option's name).
pub fn way(platform: Platform, name: &str, arg: &str) -> String {
    let arg = arg.trim();
    match platform {
        Platform::Telegram if arg.is_empty() => format!("/{name}"),
        Platform::Telegram => format!("/{name} {arg}"),
        Platform::Slack if arg.is_empty() => format!("/gaze {name}"),
        Platform::Slack => format!("/gaze {name} {arg}"),
        Platform::Discord => match (name, arg) {
            (_, "") => format!("/{name}"),
            ("privacy", a) => format!("/privacy state:{a}"),
            ("unwatch", a) => format!("/unwatch id:{a}"),
            (n, a) => format!("/{n} what:{a}"),
        },
    }
}

/// The help text, in the platform's own spelling of each command.
pub fn help(platform: Platform) -> String {
    let w = |n: &str, a: &str| way(platform, n, a);
    format!(
        "Tell me what to look at and I send the photo:\n\
         {} (or just the text)\n\
         {}: the camera's view now\n\
         {}: back to the home pose\n\
         {}: stop the arm\n\
         {}: arm, camera and model\n\
         {} | {}: park the arm and cover the camera, or uncover it\n\
         {}: the watches (\"tell me when …\"); {} ends watch 3\n\
         Also: \"more to the left\", \"a little up\", \"back\", \"again\", \"save this view as door\", \"door\", \
         \"tell me when someone is at the desk\"",
        w("look", "where are my headphones?"),
        w("snapshot", ""),
        w("home", ""),
        w("stop", ""),
        w("status", ""),
        w("privacy", "on"),
        w("privacy", "off"),
        w("watches", ""),
        w("unwatch", "3"),
    )
}

impl Chat {
    pub fn new(cfg: ChatSettings) -> Chat {
        Chat {
            per_minute: cfg.chat.per_user_per_minute as usize,
            cfg,
            recent: Mutex::default(),
            slack_seen: Seen::new(SEEN_CAP),
            discord_seen: Seen::new(SEEN_CAP),
            telegram_seen: Seen::new(SEEN_CAP),
            undelivered: Mutex::default(),
            discord_tokens: Mutex::default(),
            telegram_me: std::sync::OnceLock::new(),
        }
    }

    /// Notes that `what` could not be told to `to`; the next reply there says it.
    pub fn undelivered(&self, to: &ChatTarget, what: String) {
        let mut u = self.undelivered.lock().expect("chat undelivered");
        let list = u.entry((to.platform.clone(), to.to.clone())).or_default();
        if list.len() < 5 {
            list.push(what);
        }
    }

    /// What could not be told to `to`, since its last reply.
    pub fn take_undelivered(&self, to: &ChatTarget) -> Vec<String> {
        self.undelivered
            .lock()
            .expect("chat undelivered")
            .remove(&(to.platform.clone(), to.to.clone()))
            .unwrap_or_default()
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
        self.refuse_naming(who, key, &format!("Your {} id is {}", who.platform.as_str(), who.user))
    }

    /// [`Chat::refuse`], naming the id the allow-list needs in `id` ("This chat's id is
    /// -100…" for a Telegram group).
    pub fn refuse_naming(&self, who: &Sender, key: &str, id: &str) -> Reply {
        tracing::warn!(
            target: "gaze::audit",
            "chat {} user {} in {}: refused, not in {key}",
            who.platform.as_str(), who.user, who.place
        );
        Reply::text(format!(
            "Sorry, this gaze answers only the people it was set up for. ({id}; the owner can add it to {key}.)"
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

    pub fn of(name: &str) -> Option<Platform> {
        match name {
            "telegram" => Some(Platform::Telegram),
            "slack" => Some(Platform::Slack),
            "discord" => Some(Platform::Discord),
            _ => None,
        }
    }
}

/// A refusal as a chat reply: the message, its code, and what the user can do, in the
/// chat's own words (its commands, not the HTTP API's).
pub fn refusal_text(e: &ServiceError, platform: Platform) -> String {
    use crate::service::brain::BrainError;
    let message = match e {
        // The service's own messages name the HTTP API (POST /api/v1/train, /privacy).
        ServiceError::Brain(BrainError::NoModel) => "no model is active yet".to_string(),
        ServiceError::Privacy(_) => "privacy mode is on: the arm is parked and the camera covered".to_string(),
        e => e.to_string(),
    };
    let hint = match e {
        ServiceError::Privacy(_) => Some(format!("turn privacy mode off with {}", way(platform, "privacy", "off"))),
        ServiceError::Limit(_) => {
            Some(format!("ask for angles within the joints' limits ({} shows the joints)", way(platform, "status", "")))
        }
        ServiceError::Brain(BrainError::NoModel | BrainError::NotReady(_)) => {
            Some("wait for the first start to finish training; the owner can train a model on the control page".into())
        }
        ServiceError::NotFound(_) => Some(format!("{} lists the watches", way(platform, "watches", ""))),
        e => Refusal::hint(e),
    };
    match hint {
        Some(h) => format!("{message} ({}) — {h}", e.code()),
        None => format!("{message} ({})", e.code()),
    }
}

/// How long a command that needs the model waits for the start-up to activate it.
pub const MODEL_WAIT: Duration = Duration::from_secs(120);

/// Waits (at most [`MODEL_WAIT`]) until the model is active, or the start-up has ended
/// without one, or a first start is recording one (its refusal then says how far it is):
/// a look that waited at Telegram while gaze was down is run, not refused, when polling
/// starts the moment before the model is active.
pub async fn model_ready(core: &Core) {
    let mut brain = core.brain.watch();
    let ready =
        |core: &Core| core.brain.view().model.is_some() || core.first_start.settled() || core.first_start.running();
    if ready(core) {
        return;
    }
    tracing::info!("chat: a look waits for the model to be active");
    let until = Instant::now() + MODEL_WAIT;
    while !ready(core) && Instant::now() < until {
        tokio::select! {
            changed = brain.changed() => if changed.is_err() { return },
            _ = core.first_start.wait_settled() => {}
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
    }
}

/// Runs an accepted command through the operations layer (`service::ops`) and shapes the
/// reply from its typed outcome. `here`: the chat it came from, told of the firings of a
/// watch it starts (and, first, of any firing that could not be told to it).
pub async fn execute(core: &Arc<Core>, chat: &Chat, cmd: &Command, here: &ChatTarget) -> Reply {
    let platform = Platform::of(&here.platform).unwrap_or(Platform::Telegram);
    if matches!(cmd, Command::Look(_)) {
        model_ready(core).await;
    }
    let mut reply = match run(core, chat, cmd, here, platform).await {
        Ok(r) => r,
        Err(e) => Reply::text(refusal_text(&e, platform)),
    };
    let missed = chat.take_undelivered(here);
    if !missed.is_empty() {
        reply.text = format!("{}\n\n{}", missed.join("\n"), reply.text);
    }
    reply
}

async fn run(
    core: &Arc<Core>,
    chat: &Chat,
    cmd: &Command,
    here: &ChatTarget,
    platform: Platform,
) -> Result<Reply, ServiceError> {
    let via = platform.via();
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
                     a watch.fired event goes out (webhooks, MQTT, the page's events). {} ends it.",
                    w.id,
                    w.spec.every_s,
                    w.spec.condition,
                    way(platform, "unwatch", &w.id.to_string())
                )))
            }
            Instructed::Saved { preset, replaced } => {
                let again = if replaced { " (it replaces the old one)" } else { "" };
                let name = preset.name;
                Ok(Reply {
                    text: format!("Saved this view as “{name}”{again}; say “{name}” to come back to it."),
                    jpeg: core.preset_thumbnail(&name).ok().map(|b| b.to_vec()),
                    look_id: None,
                    url: api_url(core, &format!("/presets/{name}/thumbnail.jpg")),
                })
            }
            Instructed::Recalled(a) => {
                // The newest frame that counts as seen, else the best match, as the photo.
                let best = a.last_seen.as_ref().or(a.frames.first());
                let jpeg = match best {
                    Some(m) => core.memory.db().ok().and_then(|db| db.thumbnail(m.id).ok().flatten()),
                    None => None,
                };
                let text = match best {
                    Some(m) if !m.seen => {
                        format!(
                            "{} The closest frame (seen {}) is below.",
                            a.sentence(),
                            crate::service::memory::ago(m.age_s)
                        )
                    }
                    _ => a.sentence(),
                };
                Ok(Reply {
                    text,
                    jpeg,
                    look_id: None,
                    url: best.and_then(|m| api_url(core, &format!("/memory/{}/thumbnail.jpg", m.id))),
                })
            }
            Instructed::Look(pending) => {
                let r = pending.result().await?;
                let jpeg = core.look_jpeg(r.id).ok().flatten().map(|b| b.to_vec());
                Ok(Reply {
                    text: caption(&r),
                    jpeg,
                    look_id: Some(r.id),
                    url: api_url(core, &format!("/looks/{}/snapshot.jpg", r.id)),
                })
            }
        },
        Command::Snapshot => {
            let jpeg = ops::camera_frame(core)?;
            Ok(Reply {
                text: "The camera's view now.".into(),
                jpeg: Some(jpeg.to_vec()),
                look_id: None,
                url: api_url(core, "/snapshot.jpg"),
            })
        }
        Command::Home => {
            ops::pose(core, via, chat.cfg.chat.home_joints)?.result().await?;
            Ok(Reply::text("Back at the home pose."))
        }
        Command::Stop => {
            let s = ops::stop(core, via).await?;
            Ok(Reply::text(stopped_text(&s)))
        }
        Command::Status => Ok(Reply::text(status_text(core))),
        Command::Help => Ok(Reply::text(help(platform))),
        Command::Privacy(on) => {
            let on = match on {
                Some(on) => ops::set_privacy(core, via, *on).await?.on,
                None => core.privacy.state().on,
            };
            Ok(Reply::text(if on {
                format!(
                    "Privacy mode is on: the arm is parked and the camera covered. {} to end it.",
                    way(platform, "privacy", "off")
                )
            } else {
                format!("Privacy mode is off. {} covers the camera.", way(platform, "privacy", "on"))
            }))
        }
        Command::Watches => {
            let list = core.watches.list();
            if list.is_empty() {
                return Ok(Reply::text("No watch is running. Say “tell me when …” to start one."));
            }
            let lines: Vec<String> = list
                .iter()
                .map(|w| {
                    let told = match &w.notify {
                        Some(t) if t == here => " (told here)",
                        Some(_) => " (told in another chat)",
                        None => "",
                    };
                    format!("watch {}: “{}”, every {} s{told}", w.id, w.spec.condition, w.spec.every_s)
                })
                .collect();
            Ok(Reply::text(format!(
                "{}\n{} ends one.",
                lines.join("\n"),
                way(platform, "unwatch", &list[0].id.to_string())
            )))
        }
        Command::Unwatch(None) => Ok(Reply::text(format!(
            "Which watch? {} ends watch 3; {} lists them.",
            way(platform, "unwatch", "3"),
            way(platform, "watches", "")
        ))),
        Command::Unwatch(Some(id)) => {
            let w = ops::cancel_watch(core, via, *id)?;
            Ok(Reply::text(format!("Watch {}: “{}” ended.", w.id, w.spec.condition)))
        }
        Command::Unknown(name) => Ok(Reply::text(format!("I don't know /{name}.\n{}", help(platform)))),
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
    // The search after the attempts missed (`service::motion::search`).
    let searched = match &r.search {
        Some(s) if s.found_at.is_some() => format!("\nsearched the room: found at view {} of {}", s.views, s.planned),
        Some(s) => format!("\nsearched the room: {} of {} view(s), not found", s.views, s.planned),
        None => String::new(),
    };
    format!(
        "“{}”: {found} (confidence {:.2}, {} view(s) tried){searched}\njoints {}\nscore {:.3}, σ {:.3} · {secs:.1} s",
        r.instruction,
        r.confidence,
        r.attempts.len(),
        joints.join(", "),
        r.predicted.score,
        r.predicted.sigma,
    )
}

/// The reply to `/stop`: what it ended.
fn stopped_text(s: &ops::Stopped) -> String {
    let mut ended = Vec::new();
    if s.ended_exploration {
        ended.push("the exploration ended".to_string());
    }
    match s.cancelled {
        0 => {}
        1 => ended.push("1 look cancelled".into()),
        n => ended.push(format!("{n} looks cancelled")),
    }
    if ended.is_empty() {
        "Stopped.".into()
    } else {
        format!("Stopped ({}).", ended.join(", "))
    }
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

/// One answer: the status, the body, and the `Retry-After` header in seconds.
#[derive(Debug, Clone)]
pub struct Answer {
    pub status: u16,
    pub body: Vec<u8>,
    pub retry_after: Option<f64>,
}

/// The longest wait a platform may ask for that gaze waits out (longer: it gives up).
pub const MAX_RATE_WAIT_S: f64 = 900.0;

/// How many rate-limited answers one request waits out, besides its own attempts.
pub const MAX_RATE_LIMITED: u32 = 8;

/// How long a platform asks to wait before the request again, seconds: a 429's (or 5xx's)
/// `retry_after` in Telegram's `parameters` or Discord's body, or the `Retry-After` header
/// (Slack's, Discord's); the longest when several are given.
pub fn asked_wait(a: &Answer) -> Option<f64> {
    if a.status != 429 && a.status < 500 {
        return None;
    }
    let v: Value = serde_json::from_slice(&a.body).unwrap_or(Value::Null);
    [v["parameters"]["retry_after"].as_f64(), v["retry_after"].as_f64(), a.retry_after]
        .into_iter()
        .flatten()
        .filter(|s| s.is_finite() && *s >= 0.0)
        .reduce(f64::max)
}

/// The wait for a platform's `after` seconds: at least that, with jitter upwards only (up
/// to 10 % and 250 ms more), so that gaze never asks again before the platform said.
pub fn at_least(after: f64) -> Duration {
    let extra = (after * 0.1).min(2.0) * rand::random::<f64>() + 0.05 + 0.2 * rand::random::<f64>();
    Duration::from_secs_f64(after.max(0.0) + extra)
}

impl Http {
    pub fn new(timeout: Duration, secrets: Vec<String>) -> Http {
        Http::with_user_agent(timeout, secrets, format!("gaze/{}", env!("CARGO_PKG_VERSION")))
    }

    /// [`Http::new`] with another `User-Agent` (Discord wants `DiscordBot (url, version)`).
    pub fn with_user_agent(timeout: Duration, secrets: Vec<String>, user_agent: String) -> Http {
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(timeout))
            .http_status_as_error(false)
            .max_redirects(0)
            .user_agent(user_agent)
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
        self.answer(out).await.map(|a| (a.status, a.body))
    }

    /// Sends one request: the whole [`Answer`], or the transport error in words.
    pub async fn answer(&self, out: Out) -> Result<Answer, String> {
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

    /// [`Http::send`], tried again while the answer is a transport error, 429 or 5xx
    /// (`attempts` in all): after a capped, jittered backoff, or, when the platform says
    /// how long to wait ([`asked_wait`]), after at least that long; such a wait is not
    /// one of the attempts (up to [`MAX_RATE_LIMITED`] of them, each at most
    /// [`MAX_RATE_WAIT_S`]), so what is sent (a photo) is kept until it can be.
    pub async fn send_retrying(&self, out: Out, attempts: u32) -> Result<(u16, Vec<u8>), String> {
        let mut delay = 0.5f64;
        let (mut tried, mut limited) = (0u32, 0u32);
        loop {
            let last = match self.answer(out.clone()).await {
                Ok(a) if a.status == 429 || a.status >= 500 => {
                    let last = format!("HTTP {}", a.status);
                    if let Some(after) = asked_wait(&a) {
                        limited += 1;
                        if limited > MAX_RATE_LIMITED || after > MAX_RATE_WAIT_S {
                            return Err(format!("{last} (rate limited: asked to wait {after} s, {limited} times)"));
                        }
                        tracing::info!(
                            "chat: rate limited (HTTP {}); waiting {after} s as the platform asks",
                            a.status
                        );
                        tokio::time::sleep(at_least(after)).await;
                        continue;
                    }
                    last
                }
                Ok(a) => return Ok((a.status, a.body)),
                Err(e) => e,
            };
            tried += 1;
            if tried >= attempts.max(1) {
                return Err(last);
            }
            let jitter = 0.5 + rand::random::<f64>() * 0.5;
            tokio::time::sleep(Duration::from_secs_f64(delay * jitter)).await;
            delay = (delay * 2.0).min(30.0);
        }
    }
}

fn send_blocking(agent: &ureq::Agent, out: Out) -> Result<Answer, String> {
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
            let retry_after = resp
                .headers()
                .get("retry-after")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.trim().parse::<f64>().ok());
            let body = resp.body_mut().with_config().limit(16 << 20).read_to_vec().unwrap_or_default();
            Ok(Answer { status, body, retry_after })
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

/// The text of a watch's firing in a chat, with the chat's own way to end it.
pub fn fired_text(platform: Platform, id: u64, condition: &str, fires: u32, score: f64, threshold: f64) -> String {
    format!(
        "Watch {id}: “{condition}” — it is in view now (firing {fires}; score {score:.3}, threshold {threshold:.3}). \
         {} ends it.",
        way(platform, "unwatch", &id.to_string())
    )
}

/// Tells each watch's firing, with its frame, to the chat that started the watch, until
/// shutdown. One the platform refuses is logged with the reason and said in that chat's
/// next reply.
async fn notify_watches(core: Arc<Core>, chat: Arc<Chat>) {
    let mut events = core.events.subscribe();
    let mut shutdown = core.shutdown.clone();
    loop {
        let e = tokio::select! {
            e = events.recv() => e,
            _ = crate::service::stopped(&mut shutdown) => return,
        };
        let (id, condition, fires, score, threshold) = match e {
            Ok(Event::WatchFired { id, condition, fires, score, threshold, .. }) => {
                (id, condition, fires, score, threshold)
            }
            Ok(_) => continue,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                tracing::warn!("chat: {n} events passed unseen (a watch's firing may not be told)");
                continue;
            }
            Err(_) => return,
        };
        let Some(to) = core.watches.get(id).ok().and_then(|w| w.notify) else { continue };
        let Some(platform) = Platform::of(&to.platform) else {
            tracing::warn!("chat: watch {id}: unknown platform {}", to.platform);
            continue;
        };
        let reply = Reply {
            text: fired_text(platform, id, &condition, fires, score, threshold),
            jpeg: core.watch_snapshot(id).ok().map(|b| b.to_vec()),
            look_id: None,
            url: api_url(&core, &format!("/watches/{id}/snapshot.jpg")),
        };
        let chat = chat.clone();
        tokio::spawn(async move { tell(&chat, &to, id, &condition, &reply).await });
    }
}

/// Tells watch `id`'s firing (`reply`) to the chat `to`; when the platform refuses, logs
/// why and keeps it for that chat's next reply ([`Chat::take_undelivered`]).
pub async fn tell(chat: &Chat, to: &ChatTarget, id: u64, condition: &str, reply: &Reply) {
    let cfg = &chat.cfg;
    let told = match Platform::of(&to.platform) {
        Some(Platform::Telegram) => match to.to.parse() {
            Ok(chat_id) => telegram::notify(&cfg.telegram, chat_id, reply).await,
            Err(_) => Err(format!("\"{}\" is not a Telegram chat id", to.to)),
        },
        Some(Platform::Slack) => slack::notify(&cfg.slack, &to.to, reply).await,
        Some(Platform::Discord) => discord::notify(chat, &to.to, reply).await,
        None => Err(format!("unknown platform {}", to.platform)),
    };
    if let Err(why) = told {
        tracing::warn!("chat: watch {id}'s firing could not be told to {} {}: {why}", to.platform, to.to);
        chat.undelivered(
            to,
            format!("(A firing of watch {id}, “{}”, could not be told here: {why}.)", short(condition, 80)),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `/stop` says what it ended: the exploration and the looks it cancelled.
    #[test]
    fn stop_says_what_it_ended() {
        let s = |ended_exploration, cancelled| stopped_text(&ops::Stopped { ended_exploration, cancelled });
        assert_eq!(s(false, 0), "Stopped.");
        assert_eq!(s(false, 1), "Stopped (1 look cancelled).");
        assert_eq!(s(true, 3), "Stopped (the exploration ended, 3 looks cancelled).");
    }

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
            search: None,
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
    fn a_refusal_says_its_code_and_the_chats_own_way_out() {
        let privacy = ServiceError::Privacy("privacy mode is on".into());
        for (p, way) in [
            (Platform::Telegram, "/privacy off"),
            (Platform::Slack, "/gaze privacy off"),
            (Platform::Discord, "/privacy state:off"),
        ] {
            let t = refusal_text(&privacy, p);
            assert!(t.contains("privacy_mode") && t.contains(way), "{t}");
            assert!(!t.contains("/api/v1") && !t.contains("POST"), "no HTTP API in a chat: {t}");
        }
        let t = refusal_text(&ServiceError::Brain(crate::service::brain::BrainError::NoModel), Platform::Slack);
        assert!(!t.contains("/api/v1") && t.contains("no_model"), "{t}");
    }

    #[test]
    fn every_chat_command_is_typed_as_its_platform_takes_it() {
        // Slack's one command, /gaze: privacy and unwatch with their argument.
        assert_eq!(parse_words("privacy on"), Command::Privacy(Some(true)));
        assert_eq!(parse_words("privacy off"), Command::Privacy(Some(false)));
        assert_eq!(parse_words("privacy"), Command::Privacy(None));
        assert_eq!(parse_words("unwatch 8"), Command::Unwatch(Some(8)));
        assert_eq!(parse_words("watches"), Command::Watches);
        assert_eq!(parse_words("stop the arm now"), Command::Look("stop the arm now".into()));
        assert_eq!(parse("/unwatch 8"), Command::Unwatch(Some(8)));
        assert_eq!(parse("/unwatch"), Command::Unwatch(None));
        // What help and the firings tell is what each platform's parser takes.
        for p in [Platform::Telegram, Platform::Slack] {
            let parsed = |w: String| match p {
                Platform::Slack => parse_words(w.trim_start_matches("/gaze ")),
                _ => parse(&w),
            };
            assert_eq!(parsed(way(p, "unwatch", "8")), Command::Unwatch(Some(8)), "{p:?}");
            assert_eq!(parsed(way(p, "privacy", "off")), Command::Privacy(Some(false)), "{p:?}");
            let h = help(p);
            assert!(h.contains(&way(p, "unwatch", "3")) && h.contains(&way(p, "privacy", "on")), "{h}");
        }
        let fired = fired_text(Platform::Discord, 8, "someone at the desk", 1, 0.3, 0.2);
        assert!(fired.contains("/unwatch id:8") && !fired.contains("/api/v1"), "{fired}");
    }

    #[test]
    fn commands_for_another_bot_are_ignored() {
        assert_eq!(parse_for("/look@gaze_bot the mug", Some("gaze_bot")), Some(Command::Look("the mug".into())));
        assert_eq!(parse_for("/look@Gaze_Bot the mug", Some("gaze_bot")), Some(Command::Look("the mug".into())));
        assert_eq!(parse_for("/look@other_bot the mug", Some("gaze_bot")), None);
        assert_eq!(parse_for("/stop@other_bot", Some("gaze_bot")), None);
        assert_eq!(parse_for("/stop", Some("gaze_bot")), Some(Command::Stop));
    }

    #[test]
    fn the_wait_a_platform_asks_for_is_read_where_it_says_it_and_never_shortened() {
        let a = |status, body: &str, header| Answer { status, body: body.as_bytes().to_vec(), retry_after: header };
        let telegram = r#"{"ok":false,"error_code":429,"description":"Too Many Requests: retry after 8","parameters":{"retry_after":8}}"#;
        assert_eq!(asked_wait(&a(429, telegram, None)), Some(8.0));
        let discord = r#"{"message":"You are being rate limited.","retry_after":4.5,"global":false}"#;
        assert_eq!(asked_wait(&a(429, discord, Some(5.0))), Some(5.0), "the longer of header and body");
        assert_eq!(asked_wait(&a(429, "", Some(10.0))), Some(10.0), "Slack's Retry-After");
        assert_eq!(asked_wait(&a(429, "", None)), None);
        assert_eq!(asked_wait(&a(400, telegram, None)), None, "only a 429 or 5xx asks to wait");
        for after in [0.0, 4.5, 8.0, 10.0] {
            for _ in 0..200 {
                assert!(at_least(after) >= Duration::from_secs_f64(after), "{after}");
            }
        }
    }
}
