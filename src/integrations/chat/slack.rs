//! Slack: a slash command (`/look <text>`, or the app's own `/gaze <text>`) posts a form
//! to `POST /api/v1/hooks/slack`. The signature is checked before anything is parsed:
//! `X-Slack-Signature` = `v0=` + hex HMAC-SHA256 with the signing secret over
//! `v0:<X-Slack-Request-Timestamp>:<raw body>`, compared in constant time, and the
//! timestamp must be within 5 minutes of now (both headers are checked before the body is
//! read); a signature already run within that window is refused (409). Slack wants an
//! answer within 3 s: the hook answers at once (an ephemeral "Looking for …"), then posts
//! the result to the command's `response_url`. The photo goes up with the bot token
//! through Slack's upload flow (`files.getUploadURLExternal`, the bytes to the upload URL,
//! `files.completeUploadExternal`), or as an image block pointing at the look's snapshot
//! when `server.public_url` is set and reads need no token.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use hmac::{Hmac, Mac};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::{Http, Out, Platform, Reply, Sender};
use crate::integrations::Secret;
use crate::service::Core;

/// Slack's Web API.
pub const DEFAULT_API_URL: &str = "https://slack.com/api";

/// How far a request's timestamp may be from now, seconds (Slack's advice: 5 minutes).
pub const MAX_SKEW_S: i64 = 300;

/// `[slack]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlackConfig {
    /// The app's signing secret (Basic Information → App Credentials; better
    /// `GAZE_SLACK__SIGNING_SECRET`); Slack is off without it.
    pub signing_secret: Option<Secret>,
    /// The bot token (`xoxb-…`, better `GAZE_SLACK__BOT_TOKEN`), for uploading the photo
    /// (scope `files:write`). Without it (and without `server.public_url`) the reply is
    /// text only.
    pub bot_token: Option<Secret>,
    /// Who may use it: every list that is not empty must hold the request's id.
    pub allowed_users: Vec<String>,
    pub allowed_channels: Vec<String>,
    pub allowed_teams: Vec<String>,
    /// Slack's Web API (for tests).
    pub api_url: String,
}

impl Default for SlackConfig {
    fn default() -> Self {
        SlackConfig {
            signing_secret: None,
            bot_token: None,
            allowed_users: vec![],
            allowed_channels: vec![],
            allowed_teams: vec![],
            api_url: DEFAULT_API_URL.into(),
        }
    }
}

impl SlackConfig {
    pub fn enabled(&self) -> bool {
        self.signing_secret.is_some()
    }

    pub fn validate(&self) -> Result<(), String> {
        let Some(secret) = &self.signing_secret else {
            if self.bot_token.is_some() {
                return Err("slack.bot_token is set without slack.signing_secret".into());
            }
            return Ok(());
        };
        if secret.expose().trim().len() < 8 {
            return Err("slack.signing_secret is too short: copy it from the app's Basic Information page".into());
        }
        if self.allowed_users.is_empty() && self.allowed_channels.is_empty() && self.allowed_teams.is_empty() {
            return Err("slack.allowed_users, slack.allowed_channels and slack.allowed_teams are all empty: list who \
                 may use gaze (the bot tells a refused user their id)"
                .into());
        }
        if let Some(t) = &self.bot_token {
            if !t.expose().starts_with("xox") {
                return Err("slack.bot_token is not a Slack token (xoxb-…)".into());
            }
        }
        let u = url::Url::parse(&self.api_url).map_err(|e| format!("slack.api_url \"{}\": {e}", self.api_url))?;
        if !matches!(u.scheme(), "http" | "https") {
            return Err(format!("slack.api_url \"{}\" must be http:// or https://", self.api_url));
        }
        Ok(())
    }

    fn secrets(&self) -> Vec<String> {
        [&self.signing_secret, &self.bot_token].into_iter().flatten().map(|s| s.expose().to_string()).collect()
    }
}

/// `v0=` + hex HMAC-SHA256 over `v0:<timestamp>:<body>`.
pub fn signature(secret: &str, timestamp: &str, body: &[u8]) -> String {
    let mut mac = Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes()).expect("HMAC takes any key");
    mac.update(b"v0:");
    mac.update(timestamp.as_bytes());
    mac.update(b":");
    mac.update(body);
    format!("v0={}", super::hex(&mac.finalize().into_bytes()))
}

/// The signature headers of a request, checked before its body is read: both there, the
/// timestamp a Unix time within [`MAX_SKEW_S`] of `now` (Unix seconds). Returns the
/// timestamp as sent, as a number, and the signature.
pub fn signed_headers(headers: &HeaderMap, now: i64) -> Result<(String, i64, String), &'static str> {
    let h = |k: &str| headers.get(k).and_then(|v| v.to_str().ok()).map(str::trim);
    let (Some(ts), Some(sig)) = (h("x-slack-request-timestamp"), h("x-slack-signature")) else {
        return Err("X-Slack-Signature and X-Slack-Request-Timestamp are required");
    };
    let t: i64 = ts.parse().map_err(|_| "X-Slack-Request-Timestamp is not a Unix time")?;
    if (now - t).abs() > MAX_SKEW_S {
        return Err("X-Slack-Request-Timestamp is more than 5 minutes from now (a replayed request?)");
    }
    Ok((ts.to_string(), t, sig.to_string()))
}

/// Checks a request's signature and timestamp against `now` (Unix seconds).
pub fn verify(secret: &str, headers: &HeaderMap, body: &[u8], now: i64) -> Result<(), &'static str> {
    let (ts, _, sig) = signed_headers(headers, now)?;
    if !super::same_bytes(signature(secret, &ts, body).as_bytes(), sig.as_bytes()) {
        return Err("X-Slack-Signature does not match the body");
    }
    Ok(())
}

/// The fields of a slash command gaze reads.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SlashCommand {
    pub team_id: String,
    pub channel_id: String,
    pub user_id: String,
    pub command: String,
    pub text: String,
    pub response_url: String,
}

pub fn parse_form(body: &[u8]) -> SlashCommand {
    let mut c = SlashCommand::default();
    for (k, v) in form_urlencoded::parse(body) {
        let slot = match &*k {
            "team_id" => &mut c.team_id,
            "channel_id" => &mut c.channel_id,
            "user_id" => &mut c.user_id,
            "command" => &mut c.command,
            "text" => &mut c.text,
            "response_url" => &mut c.response_url,
            _ => continue,
        };
        *slot = v.into_owned();
    }
    c
}

fn allowed(list: &[String], id: &str) -> bool {
    list.is_empty() || list.iter().any(|x| x == id)
}

fn ephemeral(text: &str) -> Response {
    axum::Json(json!({ "response_type": "ephemeral", "text": text })).into_response()
}

/// `POST /api/v1/hooks/slack`. In this order, so that nobody without the signing secret
/// can hold a connection open by sending a slow body: Slack off → 404, the signature
/// headers missing or the timestamp stale → 401, all before the body is read; then the
/// body (within the body limit), its signature (401), and a signature already run within
/// the window → 409, nothing run again.
pub async fn hook(
    State(core): State<Arc<Core>>,
    axum::Extension(ints): axum::Extension<Arc<crate::integrations::Integrations>>,
    req: Request,
) -> Response {
    let cfg = &ints.chat.cfg.slack;
    let Some(secret) = &cfg.signing_secret else {
        return super::error_response(
            axum::http::StatusCode::NOT_FOUND,
            "not_found",
            "Slack is off: set slack.signing_secret",
        );
    };
    let now = super::unix_s();
    let (ts, t, sig) = match signed_headers(req.headers(), now) {
        Ok(h) => h,
        Err(why) => {
            tracing::warn!("slack: refused a request: {why}");
            return super::unauthorized(why);
        }
    };
    let body = match super::body(req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    if !super::same_bytes(signature(secret.expose(), &ts, &body).as_bytes(), sig.as_bytes()) {
        let why = "X-Slack-Signature does not match the body";
        tracing::warn!("slack: refused a request: {why}");
        return super::unauthorized(why);
    }
    // The signature covers the timestamp and the body: the same one again within the
    // window is the same request again.
    if !ints.chat.slack_seen.first_time(&sig, t + MAX_SKEW_S, now) {
        return super::replayed(
            "this Slack request was already received (the same X-Slack-Signature within 5 minutes); it is not run again",
        );
    }
    // The Events API's handshake, should the app's Request URL point here.
    if let Ok(v) = serde_json::from_slice::<Value>(&body) {
        if v["type"] == "url_verification" {
            return axum::Json(json!({ "challenge": v["challenge"] })).into_response();
        }
    }
    let c = parse_form(&body);
    let who = Sender {
        platform: Platform::Slack,
        user: c.user_id.clone(),
        place: format!("team {} channel {}", c.team_id, c.channel_id),
    };
    let ok = allowed(&cfg.allowed_users, &c.user_id)
        && allowed(&cfg.allowed_channels, &c.channel_id)
        && allowed(&cfg.allowed_teams, &c.team_id);
    if !ok {
        return ephemeral(&ints.chat.refuse(&who, "slack.allowed_users / allowed_channels / allowed_teams").text);
    }
    let name = c.command.trim_start_matches('/');
    let cmd = match super::command(name, &c.text) {
        super::Command::Unknown(_) => super::parse_words(&c.text),
        cmd => cmd,
    };
    let cmd = match ints.chat.accept(&core, &who, cmd) {
        Ok(cmd) => cmd,
        Err(r) => return ephemeral(&r.text),
    };
    let ack = match &cmd {
        super::Command::Look(t) if !t.trim().is_empty() => format!("Looking for “{}”…", super::short(t.trim(), 100)),
        super::Command::Snapshot => "Taking a photo…".into(),
        _ => "On it…".into(),
    };
    let (core2, chat) = (core.clone(), ints.chat.clone());
    tokio::spawn(async move {
        let here = crate::service::schedule::watches::ChatTarget { platform: "slack".into(), to: c.channel_id.clone() };
        let reply = super::execute(&core2, &chat, &cmd, &here).await;
        deliver(&chat.cfg, &c, &reply).await;
    });
    ephemeral(&ack)
}

/// Posts a reply: the photo by upload (bot token) or image block (public URL), the text to
/// `response_url`.
async fn deliver(settings: &super::ChatSettings, c: &SlashCommand, r: &Reply) {
    let cfg = &settings.slack;
    let http = Http::new(Duration::from_secs(30), cfg.secrets());
    let public = settings.public_snapshots.as_deref();
    let mut message = json!({ "response_type": "in_channel", "text": r.text });
    match (&r.jpeg, r.look_id, public, &cfg.bot_token) {
        (Some(_), Some(id), Some(base), _) => {
            let url = format!("{}{}/looks/{id}/snapshot.jpg", base.trim_end_matches('/'), crate::service::API_PREFIX);
            message["blocks"] = json!([
                { "type": "section", "text": { "type": "plain_text", "text": super::short(&r.text, 2900) } },
                { "type": "image", "image_url": url, "alt_text": "the camera's view" },
            ]);
        }
        (Some(jpeg), _, _, Some(token)) => match upload(&http, cfg, token.expose(), &c.channel_id, &r.text, jpeg).await
        {
            Ok(()) => return,
            Err(e) => {
                tracing::warn!("slack: uploading the photo failed: {e}");
                message["text"] = json!(format!("{}\n(the photo could not be uploaded: {e})", r.text));
            }
        },
        _ => {}
    }
    match http.send_retrying(Out::json("POST", &c.response_url, &message), 4).await {
        Ok((200, _)) => {}
        Ok((s, _)) => tracing::warn!("slack: response_url answered HTTP {s}"),
        Err(e) => tracing::warn!("slack: the reply could not be posted: {e}"),
    }
}

/// Tells `channel` something gaze noticed (a watch's firing): the photo by upload, or the
/// text by `chat.postMessage`; both need `slack.bot_token`. The error says why it could not.
pub async fn notify(cfg: &SlackConfig, channel: &str, r: &Reply) -> Result<(), String> {
    let Some(token) = &cfg.bot_token else {
        return Err("slack.bot_token is not set".into());
    };
    let http = Http::new(Duration::from_secs(30), cfg.secrets());
    let mut text = r.text.clone();
    if let Some(jpeg) = &r.jpeg {
        match upload(&http, cfg, token.expose(), channel, &r.text, jpeg).await {
            Ok(()) => return Ok(()),
            Err(e) => {
                tracing::warn!("slack: uploading the photo failed: {e}; sending the text");
                text = format!("{text}\n(the photo could not be uploaded: {e})");
            }
        }
    }
    let api = cfg.api_url.trim_end_matches('/');
    let out = Out::json("POST", format!("{api}/chat.postMessage"), &json!({ "channel": channel, "text": text }))
        .header("authorization", format!("Bearer {}", token.expose()));
    match http.send_retrying(out, 4).await {
        Ok((200, b)) if serde_json::from_slice::<Value>(&b).is_ok_and(|v| v["ok"] == true) => Ok(()),
        Ok((s, b)) => {
            let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
            let why = match v["error"].as_str() {
                Some("not_in_channel") => "the bot is not in this channel (/invite @gaze)".to_string(),
                Some(e) => e.to_string(),
                None => format!("HTTP {s}"),
            };
            Err(format!("Slack refused chat.postMessage: {}", http.scrub(&why)))
        }
        Err(e) => Err(format!("chat.postMessage failed: {e}")),
    }
}

/// Slack's upload flow: an upload URL, the bytes, then the file shared in the channel with
/// the caption.
async fn upload(
    http: &Http,
    cfg: &SlackConfig,
    token: &str,
    channel: &str,
    caption: &str,
    jpeg: &[u8],
) -> Result<(), String> {
    let api = cfg.api_url.trim_end_matches('/');
    let auth = format!("Bearer {token}");
    let form: String = form_urlencoded::Serializer::new(String::new())
        .append_pair("filename", "snapshot.jpg")
        .append_pair("length", &jpeg.len().to_string())
        .finish();
    let out =
        Out::post(format!("{api}/files.getUploadURLExternal"), "application/x-www-form-urlencoded", form.into_bytes())
            .header("authorization", auth.clone());
    let (_, b) = http.send_retrying(out, 3).await?;
    let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
    let (Some(url), Some(file_id)) = (v["upload_url"].as_str(), v["file_id"].as_str()) else {
        return Err(format!("files.getUploadURLExternal: {}", v["error"].as_str().unwrap_or("no upload_url")));
    };
    let (s, _) = http.send_retrying(Out::post(url, "application/octet-stream", jpeg.to_vec()), 3).await?;
    if s != 200 {
        return Err(format!("the upload URL answered HTTP {s}"));
    }
    let done = json!({
        "files": [{ "id": file_id, "title": "gaze" }],
        "channel_id": channel,
        "initial_comment": super::short(caption, 3000),
    });
    let out = Out::json("POST", format!("{api}/files.completeUploadExternal"), &done).header("authorization", auth);
    let (_, b) = http.send_retrying(out, 3).await?;
    let v: Value = serde_json::from_slice(&b).unwrap_or(Value::Null);
    if v["ok"].as_bool() != Some(true) {
        return Err(format!("files.completeUploadExternal: {}", v["error"].as_str().unwrap_or("not ok")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The example request of Slack's "Verifying requests from Slack".
    const DOC_SECRET: &str = "8f742231b10e8888abcd99yyyzzz85a5";
    const DOC_TS: &str = "1531420618";
    const DOC_BODY: &str = "token=xyzz0WbapA4vBCDEFasx0q6G&team_id=T1DC2JH3J&team_domain=testteamnow&channel_id=G8PSS9T3V&channel_name=foobar&user_id=U2CERLKJA&user_name=roadrunner&command=%2Fwebhook-collect&text=&response_url=https%3A%2F%2Fhooks.slack.com%2Fcommands%2FT1DC2JH3J%2F397700885554%2F96rGlfmibIGlgcZRskXaIFfN&trigger_id=398738663015.47445629121.803a0bc887a14d10d2c447fce8b6703c";
    const DOC_SIG: &str = "v0=a2114d57b48eac39b9ad189dd8316235a7b4a8d21a10bd27519666489c69b503";

    fn headers(ts: &str, sig: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert("x-slack-request-timestamp", ts.parse().unwrap());
        h.insert("x-slack-signature", sig.parse().unwrap());
        h
    }

    #[test]
    fn slacks_documented_example_verifies() {
        assert_eq!(signature(DOC_SECRET, DOC_TS, DOC_BODY.as_bytes()), DOC_SIG);
        let now = 1_531_420_618;
        assert_eq!(verify(DOC_SECRET, &headers(DOC_TS, DOC_SIG), DOC_BODY.as_bytes(), now), Ok(()));
        let c = parse_form(DOC_BODY.as_bytes());
        assert_eq!(
            (c.user_id.as_str(), c.team_id.as_str(), c.command.as_str()),
            ("U2CERLKJA", "T1DC2JH3J", "/webhook-collect")
        );
        assert!(c.response_url.starts_with("https://hooks.slack.com/commands/"));
    }

    #[test]
    fn tampered_replayed_or_unsigned_requests_are_refused() {
        let now = 1_531_420_618;
        let mut body = DOC_BODY.as_bytes().to_vec();
        body[10] ^= 1;
        assert!(verify(DOC_SECRET, &headers(DOC_TS, DOC_SIG), &body, now).unwrap_err().contains("does not match"));
        assert!(verify(DOC_SECRET, &headers(DOC_TS, DOC_SIG), DOC_BODY.as_bytes(), now + 301)
            .unwrap_err()
            .contains("5 minutes"));
        assert!(verify("another-secret", &headers(DOC_TS, DOC_SIG), DOC_BODY.as_bytes(), now).is_err());
        assert!(verify(DOC_SECRET, &HeaderMap::new(), DOC_BODY.as_bytes(), now).unwrap_err().contains("required"));
        // The timestamp is part of what is signed.
        assert!(verify(DOC_SECRET, &headers("1531420619", DOC_SIG), DOC_BODY.as_bytes(), now).is_err());
    }

    #[test]
    fn configuration_is_checked_and_names_the_key() {
        assert!(SlackConfig::default().validate().is_ok(), "off unless configured");
        let on = SlackConfig { signing_secret: Some(Secret(DOC_SECRET.into())), ..Default::default() };
        assert!(on.validate().unwrap_err().starts_with("slack.allowed_users"));
        let ok = SlackConfig { allowed_users: vec!["U1".into()], ..on };
        assert!(ok.validate().is_ok());
        let e = SlackConfig { bot_token: Some(Secret("nope".into())), ..ok }.validate().unwrap_err();
        assert!(e.starts_with("slack.bot_token") && !e.contains("nope"));
    }
}
