//! Discord: the application's Interactions Endpoint URL is `POST /api/v1/hooks/discord`.
//! Each request is verified first: `X-Signature-Ed25519` (hex) must be the Ed25519
//! signature of `X-Signature-Timestamp` + the raw body under the application's public
//! key, and the timestamp within 5 minutes of now (both headers are checked before the
//! body is read). An interaction id is run once: the ids seen are kept until their
//! timestamp leaves the window, and one seen again is answered 409. A PING (type 1) is
//! answered PONG; an application command (type 2) gets a deferred response (type 5) at
//! once, then the follow-up message with the snapshot attached (multipart: `payload_json`
//! and `files[0]`) on the interaction's webhook. `gaze chat discord register` registers
//! the commands (a bulk overwrite of the application's global commands), and only those
//! ([`REGISTERED`]) are taken.
//!
//! Ed25519 is ring's (already in the tree through rustls) rather than `ed25519-dalek`,
//! which would be a second curve implementation to build.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::{Command, Http, Multipart, Out, Platform, Reply, Sender};
use crate::integrations::Secret;
use crate::service::Core;

/// Discord's API.
pub const DEFAULT_API_URL: &str = "https://discord.com/api/v10";

/// `[discord]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiscordConfig {
    /// The application's public key (hex, General Information); Discord is off without it.
    pub public_key: Option<String>,
    /// The application id (for `gaze chat discord register` and follow-ups).
    pub application_id: Option<String>,
    /// The bot token (better `GAZE_DISCORD__BOT_TOKEN`): for `register`, and to tell a
    /// channel when a watch started there fires.
    pub bot_token: Option<Secret>,
    /// Who may use it: every list that is not empty must hold the interaction's id.
    pub allowed_users: Vec<String>,
    pub allowed_guilds: Vec<String>,
    /// Discord's API (for tests).
    pub api_url: String,
    /// The page about this bot, sent to Discord in every request's `User-Agent`
    /// (`DiscordBot (<bot_url>, <version>)`, as Discord asks of bots): set it to your own
    /// page (a repository, a README). Unset: `server.public_url`, the bot's own address,
    /// and without that [`NO_BOT_URL`], which says that no page was given.
    pub bot_url: Option<String>,
}

/// The `User-Agent`'s URL when neither `discord.bot_url` nor `server.public_url` is set: a
/// reserved name that can never resolve (RFC 2606), so it claims no one's page.
pub const NO_BOT_URL: &str = "https://bot-url-not-set.invalid";

impl Default for DiscordConfig {
    fn default() -> Self {
        DiscordConfig {
            public_key: None,
            application_id: None,
            bot_token: None,
            allowed_users: vec![],
            allowed_guilds: vec![],
            api_url: DEFAULT_API_URL.into(),
            bot_url: None,
        }
    }
}

fn is_snowflake(s: &str) -> bool {
    !s.is_empty() && s.len() <= 20 && s.chars().all(|c| c.is_ascii_digit())
}

impl DiscordConfig {
    pub fn enabled(&self) -> bool {
        self.public_key.is_some()
    }

    pub fn validate(&self) -> Result<(), String> {
        if let Some(url) = &self.bot_url {
            check_bot_url(url)?;
        }
        let Some(key) = &self.public_key else { return Ok(()) };
        if super::unhex(key.trim()).is_none_or(|k| k.len() != 32) {
            return Err("discord.public_key must be the application's public key: 64 hex digits".into());
        }
        if let Some(id) = &self.application_id {
            if !is_snowflake(id) {
                return Err(format!("discord.application_id \"{id}\" must be the application's id (digits)"));
            }
        }
        if self.allowed_users.is_empty() && self.allowed_guilds.is_empty() {
            return Err("discord.allowed_users and discord.allowed_guilds are both empty: list who may use gaze \
                 (the bot tells a refused user their id)"
                .into());
        }
        if let Some(bad) = self.allowed_users.iter().chain(&self.allowed_guilds).find(|s| !is_snowflake(s)) {
            return Err(format!("discord.allowed_users / allowed_guilds: \"{bad}\" is not a Discord id (digits)"));
        }
        let u = url::Url::parse(&self.api_url).map_err(|e| format!("discord.api_url \"{}\": {e}", self.api_url))?;
        if !matches!(u.scheme(), "http" | "https") {
            return Err(format!("discord.api_url \"{}\" must be http:// or https://", self.api_url));
        }
        Ok(())
    }

    fn secrets(&self) -> Vec<String> {
        self.bot_token.iter().map(|s| s.expose().to_string()).collect()
    }
}

/// How far an interaction's `X-Signature-Timestamp` may be from now, seconds.
pub const MAX_SKEW_S: i64 = 300;

/// The signature headers of an interaction, checked before its body is read: both there,
/// the signature 64 bytes of hex, the timestamp a Unix time within [`MAX_SKEW_S`] of `now`.
/// Returns the timestamp as sent, as a number, and the signature's bytes.
pub fn signed_headers(headers: &HeaderMap, now: i64) -> Result<(String, i64, Vec<u8>), &'static str> {
    let h = |k: &str| headers.get(k).and_then(|v| v.to_str().ok()).map(str::trim);
    let (Some(sig), Some(ts)) = (h("x-signature-ed25519"), h("x-signature-timestamp")) else {
        return Err("X-Signature-Ed25519 and X-Signature-Timestamp are required");
    };
    let sig = super::unhex(sig).filter(|s| s.len() == 64).ok_or("X-Signature-Ed25519 is not 64 bytes of hex")?;
    let t: i64 = ts.parse().map_err(|_| "X-Signature-Timestamp is not a Unix time")?;
    if (now - t).abs() > MAX_SKEW_S {
        return Err("X-Signature-Timestamp is more than 5 minutes from now (a replayed interaction?)");
    }
    Ok((ts.to_string(), t, sig))
}

/// Checks the Ed25519 signature `sig` over `timestamp` + `body` with `public_key`.
pub fn check_signature(public_key: &[u8], timestamp: &str, sig: &[u8], body: &[u8]) -> Result<(), &'static str> {
    let mut msg = timestamp.as_bytes().to_vec();
    msg.extend_from_slice(body);
    ring::signature::UnparsedPublicKey::new(&ring::signature::ED25519, public_key)
        .verify(&msg, sig)
        .map_err(|_| "X-Signature-Ed25519 does not verify with discord.public_key")
}

/// Checks `X-Signature-Ed25519` over `X-Signature-Timestamp` + body with `public_key`, and
/// the timestamp against `now` (Unix seconds).
pub fn verify(public_key: &[u8], headers: &HeaderMap, body: &[u8], now: i64) -> Result<(), &'static str> {
    let (ts, _, sig) = signed_headers(headers, now)?;
    check_signature(public_key, &ts, &sig, body)
}

/// The names of the commands [`commands`] registers: the only ones an interaction can
/// carry (Discord sends nothing else), so the only ones taken.
pub const REGISTERED: [&str; 8] = ["look", "snapshot", "home", "stop", "status", "privacy", "watches", "unwatch"];

/// Checks `discord.bot_url`: an absolute http(s) URL with a host, and none of the
/// characters that would break the `User-Agent`'s `(url, version)` (`,` `(` `)`, spaces).
pub fn check_bot_url(url: &str) -> Result<(), String> {
    let bad = |why: &str| {
        Err(format!(
            "discord.bot_url \"{}\" {why}: it is the page about your bot, sent to Discord in the User-Agent \
             (DiscordBot (<bot_url>, <version>)), e.g. https://github.com/you/your-gaze",
            super::short(url, 200)
        ))
    };
    if url.chars().any(|c| c.is_whitespace() || c.is_control() || matches!(c, ',' | '(' | ')')) {
        return bad("must not hold spaces, commas or parentheses");
    }
    match url::Url::parse(url) {
        Ok(u) if matches!(u.scheme(), "http" | "https") && u.host_str().is_some_and(|h| !h.is_empty()) => Ok(()),
        Ok(_) => bad("must be an http:// or https:// URL with a host"),
        Err(e) => bad(&format!("is not a URL ({e})")),
    }
}

/// The `User-Agent` Discord asks a bot for, `DiscordBot ($url, $versionNumber)`: the URL
/// is `discord.bot_url`, else `server.public_url`, else [`NO_BOT_URL`].
pub fn user_agent(cfg: &super::ChatSettings) -> String {
    let url = cfg
        .discord
        .bot_url
        .as_deref()
        .or(cfg.public_url.as_deref().filter(|u| check_bot_url(u).is_ok()))
        .unwrap_or(NO_BOT_URL);
    format!("DiscordBot ({url}, {})", env!("CARGO_PKG_VERSION"))
}

fn client(cfg: &super::ChatSettings, secrets: Vec<String>) -> Http {
    Http::with_user_agent(Duration::from_secs(30), secrets, user_agent(cfg))
}

/// How long gaze uses an interaction's token for messages after it came: Discord keeps it
/// for 15 minutes.
pub const TOKEN_LIFE: Duration = Duration::from_secs(14 * 60);

/// The command of an application-command interaction: its name and its option (`what` of
/// `/look`, `state` of `/privacy`). A name that is not registered is unknown here, even
/// when another platform takes it (`help`, `find`, `photo`, …).
pub fn command_of(data: &Value) -> Command {
    let name = data["name"].as_str().unwrap_or("");
    if !REGISTERED.contains(&name) {
        return Command::Unknown(name.chars().take(32).collect());
    }
    let option = |key: &str| {
        let v = data["options"].as_array().and_then(|o| o.iter().find(|o| o["name"] == key)).map(|o| &o["value"]);
        match v {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Number(n)) => n.to_string(),
            _ => String::new(),
        }
    };
    let args = match name {
        "privacy" => option("state"),
        "unwatch" => option("id"),
        _ => option("what"),
    };
    super::command(name, &args)
}

fn message(text: &str) -> Response {
    // 4: a message now; flag 64: only the user sees it.
    axum::Json(json!({ "type": 4, "data": { "content": super::short(text, 1900), "flags": 64 } })).into_response()
}

/// `POST /api/v1/hooks/discord`. In this order, so that nobody without Discord's key can
/// hold a connection open by sending a slow body or replay an old interaction: Discord off
/// → 404, the signature headers missing or the timestamp more than 5 minutes from now →
/// 401, all before the body is read; then the body (within the body limit), its signature
/// (401), and an interaction id already run within the window → 409, nothing run again.
pub async fn hook(
    State(core): State<Arc<Core>>,
    axum::Extension(ints): axum::Extension<Arc<crate::integrations::Integrations>>,
    req: Request,
) -> Response {
    let cfg = &ints.chat.cfg.discord;
    let Some(key) = cfg.public_key.as_deref().and_then(|k| super::unhex(k.trim())) else {
        return super::error_response(
            axum::http::StatusCode::NOT_FOUND,
            "not_found",
            "Discord is off: set discord.public_key",
        );
    };
    let now = super::unix_s();
    let (ts, t, sig) = match signed_headers(req.headers(), now) {
        Ok(h) => h,
        Err(why) => {
            tracing::warn!("discord: refused a request: {why}");
            return super::unauthorized(why);
        }
    };
    let body = match super::body(req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    if let Err(why) = check_signature(&key, &ts, &sig, &body) {
        tracing::warn!("discord: refused a request: {why}");
        return super::unauthorized(why);
    }
    let Ok(i) = serde_json::from_slice::<Value>(&body) else {
        return super::error_response(
            axum::http::StatusCode::UNPROCESSABLE_ENTITY,
            "malformed_interaction",
            "the body is not an interaction",
        );
    };
    // A PING runs nothing and is answered the same each time; anything else runs once.
    if i["type"].as_u64() != Some(1) {
        let id = match &i["id"] {
            Value::String(s) => s.clone(),
            Value::Number(n) => n.to_string(),
            _ => String::new(),
        };
        if id.is_empty() {
            return super::error_response(
                axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                "malformed_interaction",
                "the interaction has no id",
            );
        }
        if !ints.chat.discord_seen.first_time(&id, t + MAX_SKEW_S, now) {
            return super::replayed(&format!(
                "interaction {} was already received; it is not run again",
                super::short(&id, 24)
            ));
        }
    }
    match i["type"].as_u64() {
        Some(1) => return axum::Json(json!({ "type": 1 })).into_response(),
        Some(2) => {}
        _ => return message("gaze answers its slash commands only."),
    }
    let user = i["member"]["user"]["id"].as_str().or(i["user"]["id"].as_str()).unwrap_or("").to_string();
    let guild = i["guild_id"].as_str().unwrap_or("").to_string();
    let channel = i["channel_id"].as_str().or(i["channel"]["id"].as_str()).unwrap_or("");
    let who = Sender {
        platform: Platform::Discord,
        user: user.clone(),
        place: if guild.is_empty() { format!("DM {channel}") } else { format!("guild {guild} channel {channel}") },
    };
    let ok = (cfg.allowed_users.is_empty() || cfg.allowed_users.contains(&user))
        && (cfg.allowed_guilds.is_empty() || cfg.allowed_guilds.contains(&guild));
    if !ok {
        return message(&ints.chat.refuse(&who, "discord.allowed_users / allowed_guilds").text);
    }
    let cmd = match ints.chat.accept(&core, &who, command_of(&i["data"])) {
        Ok(c) => c,
        Err(r) => return message(&r.text),
    };
    let app = i["application_id"].as_str().map(str::to_string).or_else(|| cfg.application_id.clone());
    let token = i["token"].as_str().unwrap_or("").to_string();
    let (Some(app), false) = (app.filter(|a| is_snowflake(a)), token.is_empty()) else {
        return message("the interaction has no application id or token to answer on");
    };
    if is_snowflake(channel) {
        let mut tokens = ints.chat.discord_tokens.lock().expect("discord tokens");
        tokens.retain(|_, (_, _, at)| at.elapsed() < TOKEN_LIFE);
        tokens.insert(channel.to_string(), (app.clone(), token.clone(), tokio::time::Instant::now()));
    }
    let (core2, chat) = (core.clone(), ints.chat.clone());
    let here = crate::service::schedule::watches::ChatTarget { platform: "discord".into(), to: channel.to_string() };
    tokio::spawn(async move {
        let reply = super::execute(&core2, &chat, &cmd, &here).await;
        finish(&chat.cfg, &app, &token, &reply).await;
    });
    // 5: deferred; the follow-up brings the answer.
    axum::Json(json!({ "type": 5 })).into_response()
}

/// A message to `url` (`method` POST for a new one, PATCH to edit one): the text, with the
/// photo as `files[0]`.
fn message_out(method: &'static str, url: String, r: &Reply) -> Out {
    let content = super::short(&r.text, 1900);
    let mut out = match &r.jpeg {
        Some(jpeg) => {
            let payload = json!({ "content": content, "attachments": [{ "id": 0, "filename": "snapshot.jpg" }] });
            let (ct, body) = Multipart::default()
                .text("payload_json", &payload.to_string())
                .file("files[0]", "snapshot.jpg", "image/jpeg", jpeg)
                .finish();
            Out::post(url, &ct, body)
        }
        None => Out::json("POST", url, &json!({ "content": content })),
    };
    out.method = method;
    out
}

/// Finishes a deferred interaction: edits the "thinking…" response into the answer
/// (`PATCH /webhooks/{application_id}/{token}/messages/@original`), with the photo as
/// `files[0]`.
async fn finish(settings: &super::ChatSettings, app: &str, token: &str, r: &Reply) {
    let cfg = &settings.discord;
    let mut secrets = cfg.secrets();
    secrets.push(token.to_string());
    let http = client(settings, secrets);
    let url = format!("{}/webhooks/{app}/{token}/messages/@original", cfg.api_url.trim_end_matches('/'));
    match http.send_retrying(message_out("PATCH", url, r), 4).await {
        Ok((200..=299, _)) => {}
        Ok((s, b)) => tracing::warn!(
            "discord: the answer to the interaction was refused: HTTP {s} {}",
            http.scrub(&super::short(&String::from_utf8_lossy(&b), 200))
        ),
        Err(e) => tracing::warn!("discord: the answer to the interaction could not be sent: {e}"),
    }
}

/// What a Discord refusal means for a bot's message: its JSON `code` in words.
fn refusal(status: u16, body: &[u8]) -> String {
    let v: Value = serde_json::from_slice(body).unwrap_or(Value::Null);
    match v["code"].as_u64() {
        Some(50001) => format!(
            "Discord answered HTTP {status} Missing Access (50001): the bot is not in this server or cannot see the \
             channel; add it with the bot scope (docs/chat.md, Discord step 3)"
        ),
        Some(50013) => format!(
            "Discord answered HTTP {status} Missing Permissions (50013): the bot needs View Channel, Send Messages \
             and Attach Files in this channel"
        ),
        Some(c) => format!("Discord answered HTTP {status} ({c}: {})", v["message"].as_str().unwrap_or("")),
        None => format!("Discord answered HTTP {status}"),
    }
}

/// Tells `channel` something gaze noticed (a watch's firing), as the bot (`discord.bot_token`;
/// the bot must be in the server, with Send Messages and Attach Files). When the bot may not
/// post there but a command came from the channel within the last 14 minutes, the message
/// goes as a follow-up of that interaction instead. The error says why it could not be told.
pub async fn notify(chat: &super::Chat, channel: &str, r: &Reply) -> Result<(), String> {
    let cfg = &chat.cfg.discord;
    if !is_snowflake(channel) {
        return Err(format!("\"{channel}\" is not a channel id"));
    }
    let why = match &cfg.bot_token {
        None => "discord.bot_token is not set".to_string(),
        Some(bot) => {
            let http = client(&chat.cfg, cfg.secrets());
            let url = format!("{}/channels/{channel}/messages", cfg.api_url.trim_end_matches('/'));
            let out = message_out("POST", url, r).header("authorization", format!("Bot {}", bot.expose()));
            match http.send_retrying(out, 4).await {
                Ok((200..=299, _)) => return Ok(()),
                Ok((s, b)) => http.scrub(&refusal(s, &b)),
                Err(e) => e,
            }
        }
    };
    tracing::warn!("discord: the message to channel {channel} was not posted: {why}");
    let live = chat
        .discord_tokens
        .lock()
        .expect("discord tokens")
        .get(channel)
        .filter(|(_, _, at)| at.elapsed() < TOKEN_LIFE)
        .map(|(app, token, _)| (app.clone(), token.clone()));
    let Some((app, token)) = live else { return Err(why) };
    let mut secrets = cfg.secrets();
    secrets.push(token.clone());
    let http = client(&chat.cfg, secrets);
    let url = format!("{}/webhooks/{app}/{token}", cfg.api_url.trim_end_matches('/'));
    match http.send_retrying(message_out("POST", url, r), 4).await {
        Ok((200..=299, _)) => {
            tracing::info!("discord: told channel {channel} through its last interaction instead");
            Ok(())
        }
        Ok((s, b)) => Err(format!("{why}; the interaction's follow-up too: {}", http.scrub(&refusal(s, &b)))),
        Err(e) => Err(format!("{why}; the interaction's follow-up too: {e}")),
    }
}

/// The commands `register` installs.
pub fn commands(max_instruction: usize) -> Value {
    json!([
        { "name": "look", "type": 1, "description": "Point the camera where you say and get the photo",
          "options": [{ "type": 3, "name": "what", "description": "What to look at, e.g. where are my headphones?",
                        "required": true, "max_length": max_instruction.min(6000) }] },
        { "name": "snapshot", "type": 1, "description": "The camera's view now" },
        { "name": "home", "type": 1, "description": "Move the arm to its home pose" },
        { "name": "stop", "type": 1, "description": "Stop the arm" },
        { "name": "status", "type": 1, "description": "Arm, camera and model" },
        { "name": "privacy", "type": 1, "description": "Park the arm and cover the camera, uncover it, or say which",
          "options": [{ "type": 3, "name": "state", "description": "on: cover the camera; off: uncover it; \
                        left out: say which", "required": false,
                        "choices": [{ "name": "on", "value": "on" }, { "name": "off", "value": "off" }] }] },
        { "name": "watches", "type": 1, "description": "The watches running (\"tell me when …\")" },
        { "name": "unwatch", "type": 1, "description": "End a watch",
          "options": [{ "type": 4, "name": "id", "description": "The watch's number (/watches lists them)",
                        "required": true, "min_value": 1 }] },
    ])
}

/// Errors of `gaze chat discord register`.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("{0} is not set: `gaze chat discord register` needs discord.application_id and discord.bot_token")]
    Missing(&'static str),
    #[error("Discord refused the commands: {0}")]
    Refused(String),
}

/// `gaze chat discord register`: overwrites the application's global commands with
/// [`commands`]; returns their names.
pub async fn register(cfg: &super::ChatSettings) -> Result<Vec<String>, RegisterError> {
    let d = &cfg.discord;
    let app = d.application_id.as_deref().ok_or(RegisterError::Missing("discord.application_id"))?;
    let token = d.bot_token.as_ref().ok_or(RegisterError::Missing("discord.bot_token"))?;
    let http = client(cfg, d.secrets());
    let url = format!("{}/applications/{app}/commands", d.api_url.trim_end_matches('/'));
    let out = Out::json("PUT", url, &commands(cfg.max_instruction_chars))
        .header("authorization", format!("Bot {}", token.expose()));
    match http.send_retrying(out, 3).await {
        Ok((200..=299, b)) => {
            let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
            Ok(v.as_array()
                .map(|a| a.iter().filter_map(|c| c["name"].as_str().map(str::to_string)).collect())
                .unwrap_or_default())
        }
        Ok((s, b)) => Err(RegisterError::Refused(format!(
            "HTTP {s} {}",
            http.scrub(&super::short(&String::from_utf8_lossy(&b), 300))
        ))),
        Err(e) => Err(RegisterError::Refused(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ring::signature::KeyPair;

    fn keypair() -> ring::signature::Ed25519KeyPair {
        let rng = ring::rand::SystemRandom::new();
        let pkcs8 = ring::signature::Ed25519KeyPair::generate_pkcs8(&rng).unwrap();
        ring::signature::Ed25519KeyPair::from_pkcs8(pkcs8.as_ref()).unwrap()
    }

    fn signed(k: &ring::signature::Ed25519KeyPair, ts: &str, body: &[u8]) -> HeaderMap {
        let mut msg = ts.as_bytes().to_vec();
        msg.extend_from_slice(body);
        let mut h = HeaderMap::new();
        h.insert("x-signature-ed25519", super::super::hex(k.sign(&msg).as_ref()).parse().unwrap());
        h.insert("x-signature-timestamp", ts.parse().unwrap());
        h
    }

    #[test]
    fn signatures_verify_and_changes_do_not() {
        let k = keypair();
        let pk = k.public_key().as_ref().to_vec();
        let body = br#"{"type":1}"#;
        let now = 1_700_000_000;
        let h = signed(&k, "1700000000", body);
        assert_eq!(verify(&pk, &h, body, now), Ok(()));
        assert!(verify(&pk, &h, br#"{"type":2}"#, now).is_err(), "body changed");
        let mut later = h.clone();
        later.insert("x-signature-timestamp", "1700000001".parse().unwrap());
        assert!(verify(&pk, &later, body, now).is_err(), "timestamp changed");
        assert!(verify(keypair().public_key().as_ref(), &h, body, now).is_err(), "another key");
        assert!(verify(&pk, &HeaderMap::new(), body, now).unwrap_err().contains("required"));
    }

    #[test]
    fn timestamps_more_than_five_minutes_away_are_refused_before_the_signature() {
        let k = keypair();
        let pk = k.public_key().as_ref().to_vec();
        let body = br#"{"type":2}"#;
        let h = signed(&k, "1700000000", body);
        assert_eq!(verify(&pk, &h, body, 1_700_000_000 + MAX_SKEW_S), Ok(()), "at the edge of the window");
        assert_eq!(verify(&pk, &h, body, 1_700_000_000 - MAX_SKEW_S), Ok(()), "a clock a little behind");
        for now in [1_700_000_000 + MAX_SKEW_S + 1, 1_700_000_000 + 2 * 86_400, 1_700_000_000 - MAX_SKEW_S - 1] {
            let e = verify(&pk, &h, body, now).unwrap_err();
            assert!(e.contains("5 minutes"), "{now}: {e}");
            assert!(signed_headers(&h, now).is_err(), "refused from the headers alone");
        }
        let mut bad = h.clone();
        bad.insert("x-signature-timestamp", "soon".parse().unwrap());
        assert!(signed_headers(&bad, 1_700_000_000).unwrap_err().contains("Unix time"));
    }

    #[test]
    fn options_become_commands() {
        let d = json!({ "name": "look", "options": [{ "name": "what", "type": 3, "value": "the mug" }] });
        assert_eq!(command_of(&d), Command::Look("the mug".into()));
        assert_eq!(command_of(&json!({ "name": "stop" })), Command::Stop);
        let privacy = |state: &str| json!({ "name": "privacy", "options": [{ "name": "state", "value": state }] });
        assert_eq!(command_of(&privacy("off")), Command::Privacy(Some(false)));
        assert_eq!(command_of(&privacy("on")), Command::Privacy(Some(true)));
        assert_eq!(command_of(&json!({ "name": "privacy" })), Command::Privacy(None));
    }

    #[test]
    fn discord_takes_exactly_the_commands_it_registers() {
        let registered: Vec<String> =
            commands(200).as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
        assert_eq!(registered, REGISTERED);
        for name in REGISTERED {
            assert!(!matches!(command_of(&json!({ "name": name })), Command::Unknown(_)), "{name} is taken");
        }
        // Names the shared parser takes on other platforms, but Discord never registered.
        for name in ["help", "start", "find", "photo", "selfdestruct"] {
            assert_eq!(command_of(&json!({ "name": name })), Command::Unknown(name.into()), "{name}");
        }
    }

    #[test]
    fn configuration_is_checked_and_names_the_key() {
        assert!(DiscordConfig::default().validate().is_ok(), "off unless configured");
        let on = DiscordConfig { public_key: Some("ab".repeat(32)), ..Default::default() };
        assert!(on.validate().unwrap_err().starts_with("discord.allowed_users"));
        assert!(DiscordConfig { public_key: Some("xyz".into()), ..on.clone() }
            .validate()
            .unwrap_err()
            .starts_with("discord.public_key"));
        let ok = DiscordConfig { allowed_guilds: vec!["123".into()], ..on };
        assert!(ok.validate().is_ok());
        assert!(DiscordConfig { application_id: Some("app".into()), ..ok.clone() }
            .validate()
            .unwrap_err()
            .starts_with("discord.application_id"));
        // bot_url: an http(s) URL with a host, checked whether Discord is on or not.
        let with_url = |u: &str, c: &DiscordConfig| DiscordConfig { bot_url: Some(u.into()), ..c.clone() }.validate();
        for good in ["https://github.com/me/gaze", "http://gaze.example:8080/about"] {
            assert_eq!(with_url(good, &ok), Ok(()), "{good}");
        }
        for bad in ["", "github.com/me/gaze", "ftp://gaze.example", "https://", "mailto:me@gaze.example"] {
            let e = with_url(bad, &ok).unwrap_err();
            assert!(e.starts_with("discord.bot_url") && e.contains("http"), "{bad}: {e}");
        }
        for bad in ["https://gaze.example/a,b", "https://gaze.example/(x)", "https://gaze.example/a b"] {
            let e = with_url(bad, &DiscordConfig::default()).unwrap_err();
            assert!(e.starts_with("discord.bot_url") && e.contains("commas"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_user_agent_names_the_configured_page_else_the_public_url_else_none() {
        let version = env!("CARGO_PKG_VERSION");
        let mut cfg = crate::integrations::chat::ChatSettings::default();
        assert_eq!(user_agent(&cfg), format!("DiscordBot ({NO_BOT_URL}, {version})"));
        cfg.public_url = Some("https://gaze.example".into());
        assert_eq!(user_agent(&cfg), format!("DiscordBot (https://gaze.example, {version})"));
        cfg.discord.bot_url = Some("https://github.com/me/gaze".into());
        assert_eq!(user_agent(&cfg), format!("DiscordBot (https://github.com/me/gaze, {version})"));
        assert!(url::Url::parse(NO_BOT_URL).unwrap().host_str().unwrap().ends_with(".invalid"));
    }
}
