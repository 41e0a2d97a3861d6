//! Telegram: long polling with `getUpdates` (the default for a home: no inbound port), or
//! webhook mode (`POST /api/v1/hooks/telegram`, checked against the secret token given to
//! `setWebhook`; the header is checked before the body is read, and an `update_id` is run
//! once). Replies with `sendPhoto` (multipart) or `sendMessage`.
//!
//! The offset survives restarts: after each batch of updates is accepted (allow-list,
//! rate limit, the command handed to the motion queue), `update_id + 1` of the last one is
//! written atomically to the offset file before the next `getUpdates`, which confirms the
//! batch to Telegram. A message sent while the daemon is down is answered once it is back,
//! and none twice. A crash between accepting a look and sending its photo loses that
//! reply (the look itself is not run again).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::{Http, Multipart, Out, Platform, Reply, Sender};
use crate::integrations::Secret;
use crate::service::Core;

/// Telegram's Bot API.
pub const DEFAULT_API_URL: &str = "https://api.telegram.org";

/// How updates reach gaze.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TelegramMode {
    /// `getUpdates` long polling: no inbound port.
    #[default]
    Poll,
    /// Telegram posts to `<server.public_url>/api/v1/hooks/telegram` (`setWebhook` with
    /// `secret_token`).
    Webhook,
}

/// `[telegram]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelegramConfig {
    /// The bot's token from @BotFather (better `GAZE_TELEGRAM__TOKEN`); Telegram is off
    /// without it.
    pub token: Option<Secret>,
    /// Chat ids allowed to use the bot (a private chat's id is the user's id); anyone else
    /// is refused politely.
    pub allowed_chats: Vec<i64>,
    /// The Bot API server (for tests, and self-hosted Bot API servers).
    pub api_url: String,
    pub mode: TelegramMode,
    /// Webhook mode: the `secret_token` given to `setWebhook`, checked against
    /// `X-Telegram-Bot-Api-Secret-Token` (better `GAZE_TELEGRAM__WEBHOOK_SECRET`).
    pub webhook_secret: Option<Secret>,
    /// Long polling: how long one `getUpdates` waits for a message, seconds.
    pub poll_timeout_s: u64,
    /// Where the offset is kept; `<model.dir>/telegram-offset.json` when unset.
    pub offset_file: Option<PathBuf>,
}

impl Default for TelegramConfig {
    fn default() -> Self {
        TelegramConfig {
            token: None,
            allowed_chats: vec![],
            api_url: DEFAULT_API_URL.into(),
            mode: TelegramMode::Poll,
            webhook_secret: None,
            poll_timeout_s: 25,
            offset_file: None,
        }
    }
}

impl TelegramConfig {
    pub fn enabled(&self) -> bool {
        self.token.is_some()
    }

    pub fn polling(&self) -> bool {
        self.enabled() && self.mode == TelegramMode::Poll
    }

    pub fn validate(&self) -> Result<(), String> {
        let Some(token) = &self.token else { return Ok(()) };
        // "123456789:AA…": digits, a colon, then letters, digits, '_' and '-'.
        let t = token.expose();
        let ok = t.split_once(':').is_some_and(|(id, rest)| {
            !id.is_empty()
                && id.chars().all(|c| c.is_ascii_digit())
                && !rest.is_empty()
                && rest.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        });
        if !ok {
            return Err("telegram.token is not a bot token like 123456789:AAH… (from @BotFather)".into());
        }
        if self.allowed_chats.is_empty() {
            return Err("telegram.allowed_chats is empty: list the chat ids that may use the bot (the bot tells a \
                 refused user their id)"
                .into());
        }
        let u = url::Url::parse(&self.api_url).map_err(|e| format!("telegram.api_url \"{}\": {e}", self.api_url))?;
        if !matches!(u.scheme(), "http" | "https") {
            return Err(format!("telegram.api_url \"{}\" must be http:// or https://", self.api_url));
        }
        if !(1..=50).contains(&self.poll_timeout_s) {
            return Err(format!("telegram.poll_timeout_s {} must be within 1–50", self.poll_timeout_s));
        }
        if self.mode == TelegramMode::Webhook {
            let ok = self.webhook_secret.as_ref().is_some_and(|s| {
                let s = s.expose();
                (1..=256).contains(&s.len()) && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            });
            if !ok {
                return Err("telegram.mode = \"webhook\" needs telegram.webhook_secret: 1–256 letters, digits, '_' \
                     or '-' (the secret_token of setWebhook)"
                    .into());
            }
        }
        Ok(())
    }

    fn method_url(&self, method: &str) -> String {
        let token = self.token.as_ref().map(|t| t.expose()).unwrap_or("");
        format!("{}/bot{token}/{method}", self.api_url.trim_end_matches('/'))
    }

    fn secrets(&self) -> Vec<String> {
        [&self.token, &self.webhook_secret].into_iter().flatten().map(|s| s.expose().to_string()).collect()
    }
}

fn load_offset(path: &std::path::Path) -> i64 {
    match std::fs::read(path) {
        Ok(b) => serde_json::from_slice::<Value>(&b).ok().and_then(|v| v["offset"].as_i64()).unwrap_or_else(|| {
            tracing::warn!(
                "telegram: {} is not an offset file; starting from Telegram's oldest update",
                path.display()
            );
            0
        }),
        Err(_) => 0,
    }
}

fn save_offset(path: &std::path::Path, offset: i64) {
    if let Some(dir) = path.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let body = json!({ "offset": offset }).to_string();
    if let Err(e) = crate::store::write_atomic(path, body.as_bytes()) {
        tracing::error!("telegram: could not keep the offset in {}: {e}", path.display());
    }
}

/// One incoming message: update id, chat, sender, text.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub update_id: i64,
    pub chat: i64,
    pub from: i64,
    pub message_id: i64,
    pub text: Option<String>,
}

/// The messages of a `getUpdates` result or a webhook body (other updates are skipped,
/// their ids still counted).
pub fn messages(updates: &[Value]) -> Vec<Message> {
    updates
        .iter()
        .filter_map(|u| {
            let m = u.get("message")?;
            Some(Message {
                update_id: u["update_id"].as_i64()?,
                chat: m["chat"]["id"].as_i64()?,
                from: m["from"]["id"].as_i64().unwrap_or(0),
                message_id: m["message_id"].as_i64().unwrap_or(0),
                text: m["text"].as_str().map(str::to_string),
            })
        })
        .collect()
}

/// The adapter: configuration and its HTTP client.
#[derive(Clone)]
struct Bot {
    cfg: TelegramConfig,
    http: Http,
}

/// The chat layer's state the commands pass (`Integrations::chat`).
type ChatState = Arc<super::Chat>;

impl Bot {
    fn new(cfg: &TelegramConfig, timeout: Duration) -> Bot {
        Bot { http: Http::new(timeout, cfg.secrets()), cfg: cfg.clone() }
    }

    /// Checks the allow-list and the rate limit, and starts the command; the reply is
    /// sent by a task of its own. A command addressed to another bot (`/look@other_bot`,
    /// in a group) is ignored.
    fn accept(&self, core: &Arc<Core>, chat_state: &ChatState, m: &Message) {
        let Some(text) = &m.text else { return };
        let who = Sender { platform: Platform::Telegram, user: m.from.to_string(), place: format!("chat {}", m.chat) };
        let Some(cmd) = super::parse_for(text, chat_state.telegram_me.get().map(String::as_str)) else {
            tracing::debug!("telegram: a command in chat {} is for another bot; ignored", m.chat);
            return;
        };
        let accepted = if self.cfg.allowed_chats.contains(&m.chat) {
            chat_state.accept(core, &who, cmd)
        } else {
            // The allow-list holds chat ids: a group's (negative) is not its users'.
            let id = if m.chat == m.from {
                format!("Your chat id is {}", m.chat)
            } else {
                format!("This chat's id is {} (your user id is {})", m.chat, m.from)
            };
            Err(chat_state.refuse_naming(&who, "telegram.allowed_chats", &id))
        };
        let (bot, core, chat, reply_to) = (self.clone(), core.clone(), m.chat, m.message_id);
        let chat_state = chat_state.clone();
        tokio::spawn(async move {
            let here =
                crate::service::schedule::watches::ChatTarget { platform: "telegram".into(), to: chat.to_string() };
            let reply = match accepted {
                Ok(cmd) => super::execute(&core, &chat_state, &cmd, &here).await,
                Err(r) => r,
            };
            if let Err(e) = bot.reply(chat, Some(reply_to), &reply).await {
                tracing::warn!("telegram: the reply to chat {chat} could not be sent: {e}");
            }
        });
    }

    /// Sends `r` to `chat`, as a reply to the message `reply_to` when given. A photo
    /// Telegram refuses (400 or 403: "not enough rights to send photos", a photo it cannot
    /// take) is sent as text, with the photo's URL on the daemon.
    async fn reply(&self, chat: i64, reply_to: Option<i64>, r: &Reply) -> Result<(), String> {
        let reply_parameters = reply_to.map(|m| json!({ "message_id": m, "allow_sending_without_reply": true }));
        if let Some(jpeg) = &r.jpeg {
            // A caption is at most 1024 characters.
            let mut form =
                Multipart::default().text("chat_id", &chat.to_string()).text("caption", &super::short(&r.text, 1000));
            if let Some(rp) = &reply_parameters {
                form = form.text("reply_parameters", &rp.to_string());
            }
            let (ct, body) = form.file("photo", "snapshot.jpg", "image/jpeg", jpeg).finish();
            let why = match self.http.send_retrying(Out::post(self.cfg.method_url("sendPhoto"), &ct, body), 5).await {
                Ok((200, _)) => return Ok(()),
                Ok((s, b)) => format!("HTTP {s} {}", description(&b)),
                Err(e) => e,
            };
            let why = self.http.scrub(&why);
            tracing::warn!("telegram: the photo to chat {chat} was refused ({why}); sending the text instead");
            let link = match &r.url {
                Some(u) => format!("it is at {u}"),
                None => "ask again with /snapshot".into(),
            };
            let text = format!("{}\n\n(Telegram refused the photo: {}; {link}.)", r.text, super::short(&why, 200));
            return self.send_text(chat, reply_parameters, &text).await;
        }
        self.send_text(chat, reply_parameters, &r.text).await
    }

    async fn send_text(&self, chat: i64, reply_parameters: Option<Value>, text: &str) -> Result<(), String> {
        let mut m = json!({ "chat_id": chat, "text": super::short(text, 4000) });
        if let Some(rp) = reply_parameters {
            m["reply_parameters"] = rp;
        }
        match self.http.send_retrying(Out::json("POST", self.cfg.method_url("sendMessage"), &m), 5).await {
            Ok((200, _)) => Ok(()),
            Ok((s, b)) => Err(self.http.scrub(&format!("Telegram refused the message: HTTP {s} {}", description(&b)))),
            Err(e) => Err(e),
        }
    }

    /// The bot's user name (`getMe`), kept in `chat.telegram_me`; commands addressed to
    /// other bots are ignored once it is known.
    async fn learn_name(&self, chat_state: &ChatState) {
        if chat_state.telegram_me.get().is_some() {
            return;
        }
        let out = Out { method: "GET", url: self.cfg.method_url("getMe"), headers: vec![], body: vec![] };
        match self.http.send_retrying(out, 2).await {
            Ok((200, b)) => {
                let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
                if let Some(name) = v["result"]["username"].as_str() {
                    let _ = chat_state.telegram_me.set(name.to_string());
                }
            }
            Ok((s, b)) => tracing::warn!("telegram: getMe answered HTTP {s} {}", self.http.scrub(&description(&b))),
            Err(e) => tracing::warn!("telegram: getMe: {e}"),
        }
        if chat_state.telegram_me.get().is_none() {
            tracing::warn!(
                "telegram: the bot's user name is unknown: commands addressed to other bots are not told apart"
            );
        }
    }
}

/// The `description` of a Bot API error, or the start of the body.
fn description(body: &[u8]) -> String {
    let v: Value = serde_json::from_slice(body).unwrap_or(Value::Null);
    match v["description"].as_str() {
        Some(d) => d.to_string(),
        None => super::short(&String::from_utf8_lossy(body), 200),
    }
}

/// Tells `chat` something gaze noticed (a watch's firing), not as a reply.
pub async fn notify(cfg: &TelegramConfig, chat: i64, r: &Reply) -> Result<(), String> {
    Bot::new(cfg, Duration::from_secs(30)).reply(chat, None, r).await
}

/// What a 409 from `getUpdates` means, and what to do.
pub const CONFLICT: &str = "getUpdates answered HTTP 409 Conflict: Telegram gives the updates of a bot to one \
    poller only. Either a webhook is set for this bot (delete it: curl \
    https://api.telegram.org/bot<token>/deleteWebhook, or use telegram.mode = \"webhook\"), or another program \
    polls with the same token (a second gaze: run one instance per bot, or give each its own bot)";

/// Long polling, until shutdown: `getUpdates` from the kept offset; a failed call (no
/// answer, 5xx, 429) is tried again after a capped, jittered backoff.
pub async fn run(core: Arc<Core>, chat_state: ChatState) {
    let cfg = chat_state.cfg.telegram.clone();
    let bot = Bot::new(&cfg, Duration::from_secs(cfg.poll_timeout_s + 10));
    let path = chat_state.cfg.telegram_offset.clone();
    let mut offset = load_offset(&path);
    let mut shutdown = core.shutdown.clone();
    let mut delay = 0.5f64;
    let mut failing = false;
    let mut waited: Option<f64> = None;
    let mut last_error = String::new();
    bot.learn_name(&chat_state).await;
    tracing::info!("telegram: long polling {} from update {offset}", cfg.api_url);
    loop {
        let url = format!(
            "{}?offset={offset}&timeout={}&allowed_updates=%5B%22message%22%5D",
            cfg.method_url("getUpdates"),
            cfg.poll_timeout_s
        );
        let call = bot.http.send(Out { method: "GET", url, headers: vec![], body: vec![] });
        let answer = tokio::select! {
            a = call => a,
            _ = crate::service::stopped(&mut shutdown) => break,
        };
        let updates = match answer {
            Ok((200, body)) => {
                let v: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
                match v["result"].as_array() {
                    Some(u) if v["ok"].as_bool() == Some(true) => Ok(u.clone()),
                    _ => Err("getUpdates answered without a result".to_string()),
                }
            }
            Ok((401 | 404, _)) => {
                Err("getUpdates: the bot token was refused (HTTP 401/404): check telegram.token".into())
            }
            Ok((409, body)) => Err(format!("{CONFLICT} (Telegram: {})", description(&body))),
            Ok((s, body)) => {
                waited = super::asked_wait(&super::Answer { status: s, body: body.clone(), retry_after: None });
                Err(format!("getUpdates answered HTTP {s} {}", description(&body)))
            }
            Err(e) => Err(format!("getUpdates: {e}")),
        };
        match updates {
            Ok(updates) => {
                if failing {
                    tracing::info!("telegram: getUpdates answers again");
                    failing = false;
                }
                delay = 0.5;
                let last = updates.iter().filter_map(|u| u["update_id"].as_i64()).max();
                for m in messages(&updates) {
                    if m.update_id >= offset {
                        bot.accept(&core, &chat_state, &m);
                    }
                }
                if let Some(last) = last {
                    offset = offset.max(last + 1);
                    save_offset(&path, offset);
                }
            }
            Err(e) => {
                if !failing || e != last_error {
                    tracing::warn!("telegram: {}; trying again with a backoff", bot.http.scrub(&e));
                    failing = true;
                    last_error = e;
                }
                // When Telegram says how long to wait (429's retry_after), at least that.
                let wait = match waited.take() {
                    Some(after) => {
                        tracing::info!("telegram: getUpdates is rate limited; waiting {after} s as Telegram asks");
                        super::at_least(after.min(super::MAX_RATE_WAIT_S))
                    }
                    None => Duration::from_secs_f64(delay * (0.5 + rand::random::<f64>() * 0.5)),
                };
                delay = (delay * 2.0).min(30.0);
                tokio::select! {
                    _ = tokio::time::sleep(wait) => {}
                    _ = crate::service::stopped(&mut shutdown) => break,
                }
            }
        }
    }
}

/// How long the webhook remembers an `update_id` it ran, seconds: Telegram keeps an
/// update (and so may deliver it again) for at most 24 hours.
pub const SEEN_FOR_S: i64 = 86_400;

/// `POST /api/v1/hooks/telegram` (webhook mode). In this order, so that nobody without
/// the secret can hold a connection open by sending a slow body: the webhook off → 404,
/// `X-Telegram-Bot-Api-Secret-Token` missing or wrong → 401, both before the body is read;
/// then the body (within the body limit), and each message is accepted as in long
/// polling. Telegram gets 200 at once. An `update_id` already run (Telegram delivers an
/// update again when it did not get the 200 in time, and a captured request may be sent
/// again) gets 200 too, so Telegram stops, but runs nothing.
pub async fn hook(
    State(core): State<Arc<Core>>,
    axum::Extension(ints): axum::Extension<Arc<crate::integrations::Integrations>>,
    req: Request,
) -> Response {
    let cfg = &ints.chat.cfg.telegram;
    let expected = match (&cfg.token, cfg.mode, &cfg.webhook_secret) {
        (Some(_), TelegramMode::Webhook, Some(s)) => s.expose(),
        _ => {
            return super::error_response(
                axum::http::StatusCode::NOT_FOUND,
                "not_found",
                "Telegram's webhook is off: set telegram.mode = \"webhook\" and telegram.webhook_secret",
            )
        }
    };
    let given = req.headers().get("x-telegram-bot-api-secret-token").map(|v| v.as_bytes()).unwrap_or_default();
    if !super::same_bytes(&sha(given), &sha(expected.as_bytes())) {
        tracing::warn!("telegram: refused a webhook request: the secret token is missing or wrong");
        return super::unauthorized("the X-Telegram-Bot-Api-Secret-Token header is missing or wrong");
    }
    let body = match super::body(req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let Ok(update) = serde_json::from_slice::<Value>(&body) else {
        return super::error_response(
            axum::http::StatusCode::UNPROCESSABLE_ENTITY,
            "malformed_update",
            "the body is not a Telegram update",
        );
    };
    let now = super::unix_s();
    if let Some(id) = update["update_id"].as_i64() {
        if !ints.chat.telegram_seen.first_time(&id.to_string(), now + SEEN_FOR_S, now) {
            tracing::warn!("telegram: update {id} came again; it is not run again");
            return axum::Json(json!({ "ok": true, "duplicate": true })).into_response();
        }
    }
    let bot = Bot::new(cfg, Duration::from_secs(30));
    bot.learn_name(&ints.chat).await;
    for m in messages(std::slice::from_ref(&update)) {
        bot.accept(&core, &ints.chat, &m);
    }
    axum::Json(json!({ "ok": true })).into_response()
}

fn sha(b: &[u8]) -> Vec<u8> {
    use sha2::Digest;
    sha2::Sha256::digest(b).to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> TelegramConfig {
        TelegramConfig { token: Some(Secret("123456:AAbc-_x".into())), allowed_chats: vec![42], ..Default::default() }
    }

    #[test]
    fn configuration_is_checked_and_names_the_key() {
        assert!(TelegramConfig::default().validate().is_ok(), "off unless configured");
        assert!(cfg().validate().is_ok());
        let e = TelegramConfig { token: Some(Secret("nope".into())), ..cfg() }.validate().unwrap_err();
        assert!(e.starts_with("telegram.token") && !e.contains("nope"), "{e}");
        assert!(TelegramConfig { allowed_chats: vec![], ..cfg() }
            .validate()
            .unwrap_err()
            .starts_with("telegram.allowed_chats"));
        assert!(TelegramConfig { mode: TelegramMode::Webhook, ..cfg() }
            .validate()
            .unwrap_err()
            .contains("telegram.webhook_secret"));
        assert!(TelegramConfig { api_url: "ftp://x".into(), ..cfg() }
            .validate()
            .unwrap_err()
            .starts_with("telegram.api_url"));
    }

    #[test]
    fn updates_are_read_as_telegram_writes_them() {
        let u = json!([
            { "update_id": 7, "message": { "message_id": 3, "chat": { "id": 42, "type": "private" },
              "from": { "id": 42, "is_bot": false }, "text": "/look the mug" } },
            { "update_id": 8, "edited_message": { "message_id": 3 } },
        ]);
        let m = messages(u.as_array().unwrap());
        assert_eq!(
            m,
            vec![Message { update_id: 7, chat: 42, from: 42, message_id: 3, text: Some("/look the mug".into()) }]
        );
    }

    #[test]
    fn the_offset_is_kept_in_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/offset.json");
        assert_eq!(load_offset(&p), 0);
        save_offset(&p, 1234);
        assert_eq!(load_offset(&p), 1234);
    }
}
