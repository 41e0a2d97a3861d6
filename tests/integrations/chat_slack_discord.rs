//! Slack and Discord against the `gaze serve` binary and local fakes of what gaze calls
//! (Slack's `response_url` and upload flow; Discord's follow-up webhook and command
//! registration), with secrets and Ed25519 keys made here: signed requests answered at
//! once and followed by the photo; unsigned, wrongly signed, stale and changed ones
//! answered 401 JSON, and without the signature headers (or the platform off: 404) before
//! the body is read; a replay within the window answered 409 and run once; users not on
//! the allow-lists refused; nothing moves for any of them; the secrets nowhere in the logs.

use std::time::Duration;

use crate::common::chat::*;
use crate::common::{config_toml, models_dir, wait_for, Gaze};
use hmac::Mac;
use ring::signature::KeyPair;
use serde_json::{json, Value};

/// Request headers to send.
type Headers = Vec<(&'static str, String)>;

const LONG: Duration = Duration::from_secs(90);
/// How long a hook may take to answer a request whose body never comes (a bound on the
/// test: the answer needs no body, so it comes at once).
const NO_BODY: Duration = Duration::from_secs(15);
const SIGNING_SECRET: &str = "slack-signing-secret-made-in-the-test";
const BOT_TOKEN: &str = "xoxb-test-bot-token-0123";
const DISCORD_BOT_TOKEN: &str = "discord-bot-token-made-in-the-test";
/// `discord.bot_url`: the bot's page in Discord's `User-Agent`.
const BOT_URL: &str = "https://github.com/someone/their-gaze";

fn now() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64
}

fn slack_sig(ts: i64, body: &str) -> String {
    let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(SIGNING_SECRET.as_bytes()).unwrap();
    mac.update(format!("v0:{ts}:{body}").as_bytes());
    let d = mac.finalize().into_bytes();
    format!("v0={}", d.iter().map(|b| format!("{b:02x}")).collect::<String>())
}

/// POSTs `body` with `headers` to the daemon: status and JSON.
fn post(g: &Gaze, path: &str, ct: &str, headers: &[(&str, String)], body: &str) -> (u16, Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let mut req = agent.post(&format!("{}{path}", g.base)).header("content-type", ct);
    for (k, v) in headers {
        req = req.header(*k, v);
    }
    let mut r = req.send(body).unwrap();
    let text = r.body_mut().read_to_string().unwrap_or_default();
    (r.status().as_u16(), serde_json::from_str(&text).unwrap_or(Value::Null))
}

fn looks(g: &Gaze) -> u64 {
    g.get("/api/v1/looks?limit=1")["total"].as_u64().unwrap()
}

fn slack_form(user: &str, text: &str, response_url: &str) -> String {
    form_urlencoded::Serializer::new(String::new())
        .append_pair("token", "legacy")
        .append_pair("team_id", "T1")
        .append_pair("channel_id", "C1")
        .append_pair("user_id", user)
        .append_pair("command", "/look")
        .append_pair("text", text)
        .append_pair("response_url", response_url)
        .append_pair("trigger_id", "1.2.3")
        .finish()
}

fn slack_fake() -> Fake {
    Fake::start(|r, _| match r.path() {
        "/api/files.getUploadURLExternal" => json_resp(
            200,
            json!({ "ok": true, "upload_url": format!("http://{}/upload/F1", r.header("host").unwrap()), "file_id": "F1" }),
        ),
        "/upload/F1" => Some((200, "text/plain", b"OK - 1234".to_vec())),
        "/api/files.completeUploadExternal" => json_resp(200, json!({ "ok": true, "files": [{ "id": "F1" }] })),
        _ => Some((200, "text/plain", b"ok".to_vec())),
    })
}

#[test]
fn slack_slash_commands_are_verified_acknowledged_and_answered_with_the_upload() {
    let f = slack_fake();
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!("[slack]\nallowed_users = [\"U1\"]\napi_url = \"{}/api\"\n", f.url());
    let env = [("GAZE_SLACK__SIGNING_SECRET", SIGNING_SECRET), ("GAZE_SLACK__BOT_TOKEN", BOT_TOKEN)];
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &env);
    let form = "application/x-www-form-urlencoded";
    let hook = "/api/v1/hooks/slack";
    let respond = format!("{}/respond/1", f.url());
    let signed = |ts: i64, body: &str| {
        vec![("x-slack-request-timestamp", ts.to_string()), ("x-slack-signature", slack_sig(ts, body))]
    };

    // Before the body is read: the platforms that are off answer 404, a request without
    // Slack's signature headers or with a stale timestamp 401; the body never comes.
    for off in ["/api/v1/hooks/discord", "/api/v1/hooks/telegram"] {
        assert_eq!(status_without_body(&g.base, off, &[], NO_BODY), 404, "{off} is off");
    }
    let stale =
        vec![("x-slack-request-timestamp", (now() - 2 * 86_400).to_string()), ("x-slack-signature", "v0=00".into())];
    for (what, headers) in [
        ("no signature headers", vec![]),
        ("no timestamp", vec![("x-slack-signature", "v0=00".to_string())]),
        ("no signature", vec![("x-slack-request-timestamp", now().to_string())]),
        ("a timestamp 2 days old", stale),
    ] {
        assert_eq!(status_without_body(&g.base, hook, &headers, NO_BODY), 401, "{what}");
    }

    // Refused, and nothing moves: no signature, a wrong one, a replay, a changed body.
    let before = looks(&g);
    let body = slack_form("U1", "find the mug", &respond);
    let old = now() - 400;
    let cases: Vec<(&str, Headers, String)> = vec![
        ("unsigned", vec![], body.clone()),
        (
            "wrong signature",
            vec![("x-slack-request-timestamp", now().to_string()), ("x-slack-signature", "v0=00".into())],
            body.clone(),
        ),
        ("replayed", signed(old, &body), body.clone()),
        ("changed after signing", signed(now(), &body), body.replace("mug", "cat")),
    ];
    for (what, headers, sent) in cases {
        let (s, v) = post(&g, hook, form, &headers, &sent);
        assert_eq!(s, 401, "{what}: {v}");
        assert_eq!(v["error"]["code"], "bad_signature", "{what}: {v}");
    }
    // Someone not on the allow-list: a polite refusal, still nothing moves.
    let other = slack_form("U2", "find the mug", &respond);
    let (s, v) = post(&g, hook, form, &signed(now(), &other), &other);
    assert_eq!(s, 200);
    assert!(v["text"].as_str().unwrap().starts_with("Sorry"), "{v}");
    assert_eq!(looks(&g), before, "no look for the refused requests");

    // A signed look: acknowledged at once, then the photo through the upload flow.
    let first = signed(now(), &body);
    let (s, v) = post(&g, hook, form, &first, &body);
    assert_eq!((s, v["response_type"].as_str()), (200, Some("ephemeral")), "{v}");
    assert!(v["text"].as_str().unwrap().contains("find the mug"), "{v}");
    wait_for("the upload to complete", LONG, || !f.to("/files.completeUploadExternal").is_empty());
    let get_url = &f.to("/files.getUploadURLExternal")[0];
    assert_eq!(get_url.header("authorization").as_deref(), Some(&*format!("Bearer {BOT_TOKEN}")));
    let uploaded = &f.to("/upload/F1")[0];
    jpeg_size(&uploaded.body);
    assert_eq!(
        form_urlencoded::parse(&get_url.body).find(|(k, _)| k == "length").unwrap().1,
        uploaded.body.len().to_string()
    );
    let done = f.to("/files.completeUploadExternal")[0].json();
    assert_eq!(done["channel_id"], "C1");
    assert_eq!(done["files"][0]["id"], "F1");
    assert!(done["initial_comment"].as_str().unwrap().contains("find the mug"), "{done}");
    assert_eq!(looks(&g), before + 1);

    // The same request again (same signature, within the 5 minutes): refused, not run.
    let (s, v) = post(&g, hook, form, &first, &body);
    assert_eq!((s, v["error"]["code"].as_str()), (409, Some("replayed")), "{v}");
    // A new request after it is run, and only it: the replay started nothing (the look it
    // would have queued would have run before this one).
    let again = slack_form("U1", "find the mug again", &respond);
    let (s, _) = post(&g, hook, form, &signed(now(), &again), &again);
    assert_eq!(s, 200);
    wait_for("the second upload", LONG, || f.to("/files.completeUploadExternal").len() >= 2);
    assert_eq!(looks(&g), before + 2, "the replay ran no look");
    assert_eq!(f.to("/files.completeUploadExternal").len(), 2, "the replay posted no photo");

    // An empty look: the REST API's message, on the response URL (no photo).
    let empty = slack_form("U1", "", &respond);
    let (s, _) = post(&g, hook, form, &signed(now(), &empty), &empty);
    assert_eq!(s, 200);
    wait_for("the answer on response_url", LONG, || !f.to("/respond/1").is_empty());
    let (_, rest) = g.post("/api/v1/look", json!({ "instruction": "" }));
    let text = f.to("/respond/1")[0].json()["text"].as_str().unwrap().to_string();
    assert!(
        text.starts_with(rest["error"]["message"].as_str().unwrap()) && text.contains("(invalid_instruction)"),
        "{text}"
    );

    let out = g.output();
    assert!(!out.contains(SIGNING_SECRET) && !out.contains(BOT_TOKEN), "a Slack secret in the log");
}

/// A new Ed25519 key pair, as a Discord application has, and its public key in hex.
fn discord_key() -> (ring::signature::Ed25519KeyPair, String) {
    let rng = ring::rand::SystemRandom::new();
    let key = ring::signature::Ed25519KeyPair::from_pkcs8(
        ring::signature::Ed25519KeyPair::generate_pkcs8(&rng).unwrap().as_ref(),
    )
    .unwrap();
    let public = key.public_key().as_ref().iter().map(|b| format!("{b:02x}")).collect();
    (key, public)
}

fn discord_sign(k: &ring::signature::Ed25519KeyPair, ts: &str, body: &str) -> Vec<(&'static str, String)> {
    let sig = k.sign(format!("{ts}{body}").as_bytes());
    vec![
        ("x-signature-ed25519", sig.as_ref().iter().map(|b| format!("{b:02x}")).collect()),
        ("x-signature-timestamp", ts.to_string()),
    ]
}

#[test]
fn discord_interactions_are_verified_deferred_and_followed_up_with_the_photo() {
    let f = Fake::start(|r, _| {
        if r.path().ends_with("/commands") {
            Some((200, "application/json", r.body.clone()))
        } else {
            json_resp(200, json!({ "id": "1" }))
        }
    });
    let (key, public) = discord_key();
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!(
        "[discord]\npublic_key = \"{public}\"\napplication_id = \"555\"\nallowed_users = [\"77\"]\napi_url = \"{}\"\nbot_url = \"{BOT_URL}\"\n",
        f.url()
    );
    let env = [("GAZE_DISCORD__BOT_TOKEN", DISCORD_BOT_TOKEN)];
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &env);
    let hook = "/api/v1/hooks/discord";
    let js = "application/json";

    // Before the body is read: Slack is off (404); without Discord's signature headers, or
    // with a timestamp 2 days old, 401. The body never comes.
    assert_eq!(status_without_body(&g.base, "/api/v1/hooks/slack", &[], NO_BODY), 404, "Slack is off");
    let sig = "ab".repeat(64);
    for (what, headers) in [
        ("no signature headers", vec![]),
        ("no timestamp", vec![("x-signature-ed25519", sig.clone())]),
        ("no signature", vec![("x-signature-timestamp", now().to_string())]),
        (
            "a timestamp 2 days old",
            vec![("x-signature-ed25519", sig.clone()), ("x-signature-timestamp", (now() - 2 * 86_400).to_string())],
        ),
    ] {
        assert_eq!(status_without_body(&g.base, hook, &headers, NO_BODY), 401, "{what}");
    }

    let ts = || now().to_string();
    let ping = r#"{"type":1,"id":"1","application_id":"555","token":"t"}"#;
    let (s, v) = post(&g, hook, js, &discord_sign(&key, &ts(), ping), ping);
    assert_eq!((s, v), (200, json!({ "type": 1 })));
    let (s, v) = post(&g, hook, js, &discord_sign(&key, &ts(), ping), ping);
    assert_eq!((s, v), (200, json!({ "type": 1 })), "a PING runs nothing: it may come again");

    let interaction = |id: &str, token: &str, user: &str, what: &str| {
        json!({
            "type": 2, "id": id, "application_id": "555", "token": token, "guild_id": "1",
            "channel_id": "2", "member": { "user": { "id": user } },
            "data": { "name": "look", "options": [{ "name": "what", "type": 3, "value": what }] },
        })
        .to_string()
    };
    let look = |user: &str, what: &str| interaction("9", "interaction-token", user, what);
    let before = looks(&g);
    let body = look("77", "find the mug");
    let (other_key, _) = discord_key();
    // Signed with Discord's key 2 days ago (a captured interaction): 401, nothing runs.
    let two_days_ago = (now() - 2 * 86_400).to_string();
    let old = interaction("8", "old-token", "77", "find the mug");
    for (what, headers, sent) in [
        ("unsigned", vec![], body.clone()),
        ("another key", discord_sign(&other_key, &ts(), &body), body.clone()),
        ("changed after signing", discord_sign(&key, &ts(), &body), body.replace("mug", "cat")),
        ("signed 2 days ago", discord_sign(&key, &two_days_ago, &old), old.clone()),
    ] {
        let (s, v) = post(&g, hook, js, &headers, &sent);
        assert_eq!(s, 401, "{what}: {v}");
        assert_eq!(v["error"]["code"], "bad_signature", "{what}");
    }
    let stranger = interaction("10", "stranger-token", "78", "find the mug");
    let (s, v) = post(&g, hook, js, &discord_sign(&key, &ts(), &stranger), &stranger);
    assert_eq!((s, v["type"].as_u64()), (200, Some(4)), "{v}");
    assert!(v["data"]["content"].as_str().unwrap().starts_with("Sorry"), "{v}");
    assert_eq!(looks(&g), before, "nothing moved");

    let fresh = discord_sign(&key, &ts(), &body);
    let (s, v) = post(&g, hook, js, &fresh, &body);
    assert_eq!((s, v), (200, json!({ "type": 5 })), "deferred");
    // The "thinking…" response is edited into the answer (PATCH @original), as Discord
    // documents for a deferred response.
    wait_for("the answer", LONG, || !f.to("/webhooks/555/interaction-token/messages/@original").is_empty());
    let fu = &f.to("/webhooks/555/interaction-token/messages/@original")[0];
    assert_eq!(fu.method, "PATCH");
    // The User-Agent Discord asks of bots, with the page discord.bot_url names.
    let agent = format!("DiscordBot ({BOT_URL}, {})", env!("CARGO_PKG_VERSION"));
    assert_eq!(fu.header("user-agent").as_deref(), Some(&*agent));
    jpeg_size(&fu.part("files[0]").expect("files[0]"));
    let payload: Value = serde_json::from_str(&fu.part_text("payload_json").unwrap()).unwrap();
    assert!(payload["content"].as_str().unwrap().contains("find the mug"), "{payload}");
    assert_eq!(payload["attachments"][0]["id"], 0);
    assert_eq!(looks(&g), before + 1);

    // The same interaction again, fresh and validly signed (a replay within the window),
    // and the same id signed anew: refused, not run again.
    let (s, v) = post(&g, hook, js, &fresh, &body);
    assert_eq!((s, v["error"]["code"].as_str()), (409, Some("replayed")), "{v}");
    let (s, v) = post(&g, hook, js, &discord_sign(&key, &ts(), &body), &body);
    assert_eq!((s, v["error"]["code"].as_str()), (409, Some("replayed")), "the same id: {v}");
    // A new interaction after them runs, and only it (a look the replays had queued would
    // have run before this one).
    let next = interaction("11", "next-token", "77", "find the mug again");
    let (s, _) = post(&g, hook, js, &discord_sign(&key, &ts(), &next), &next);
    assert_eq!(s, 200);
    wait_for("the next answer", LONG, || !f.to("/webhooks/555/next-token/messages/@original").is_empty());
    assert_eq!(looks(&g), before + 2, "the replays ran no look");
    let answers = |token: &str| f.requests().into_iter().filter(|r| r.path().contains(token)).count();
    assert_eq!(answers("/interaction-token"), 1, "one answer for the one interaction");
    assert_eq!(answers("/old-token"), 0, "the old interaction ran nothing");

    // `gaze chat discord register`.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
        .arg("--config")
        .arg(dir.path().join("gaze.toml"))
        .args(["chat", "discord", "register"])
        .env("GAZE_DISCORD__BOT_TOKEN", DISCORD_BOT_TOKEN)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reg = &f.to("/applications/555/commands")[0];
    assert_eq!(reg.method, "PUT");
    assert_eq!(reg.header("user-agent").as_deref(), Some(&*agent), "register's User-Agent");
    assert_eq!(reg.header("authorization").as_deref(), Some(&*format!("Bot {DISCORD_BOT_TOKEN}")));
    let names: Vec<String> =
        reg.json().as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(names, ["look", "snapshot", "home", "stop", "status", "privacy", "watches", "unwatch"]);
    assert!(!g.output().contains(DISCORD_BOT_TOKEN), "the bot token in the log");
}

fn slack_gaze(user: &str, text: &str, response_url: &str) -> String {
    slack_form(user, text, response_url).replace("command=%2Flook", "command=%2Fgaze")
}

/// Slack's rate limit as Slack answers it (HTTP 429, `Retry-After`): the upload is asked
/// again at least that long after, and the photo still goes up (not "could not be
/// uploaded"). Every operation the bot offers has its `/gaze` command (privacy, watches),
/// and the answers name those commands, not the HTTP API.
#[test]
fn slack_waits_out_retry_after_keeps_the_photo_and_offers_every_command() {
    const WAIT: u64 = 3;
    let asked = std::sync::Arc::new(std::sync::Mutex::new(0usize));
    let f = Fake::start_full(move |r, _| match r.path() {
        "/api/files.getUploadURLExternal" => {
            let n = {
                let mut a = asked.lock().unwrap();
                *a += 1;
                *a
            };
            if n == 1 {
                return slack_429(WAIT);
            }
            json_with(
                200,
                &[],
                json!({ "ok": true, "upload_url": format!("http://{}/upload/F1", r.header("host").unwrap()), "file_id": "F1" }),
            )
        }
        "/upload/F1" => Some((200, "text/plain", b"OK - 1234".to_vec()).into()),
        "/api/files.completeUploadExternal" => json_with(200, &[], json!({ "ok": true, "files": [{ "id": "F1" }] })),
        _ => Some((200, "text/plain", b"ok".to_vec()).into()),
    });
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!(
        "[chat]\nper_user_per_minute = 20\n\n[slack]\nallowed_users = [\"U1\"]\napi_url = \"{}/api\"\n",
        f.url()
    );
    let env = [("GAZE_SLACK__SIGNING_SECRET", SIGNING_SECRET), ("GAZE_SLACK__BOT_TOKEN", BOT_TOKEN)];
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &env);
    let form = "application/x-www-form-urlencoded";
    let hook = "/api/v1/hooks/slack";
    let mut n = 0;
    // One command; the text it gets on its own response URL.
    let mut ask = |text: &str| -> String {
        n += 1;
        let respond = format!("{}/respond/{n}", f.url());
        let body = slack_gaze("U1", text, &respond);
        let ts = now();
        let h = vec![("x-slack-request-timestamp", ts.to_string()), ("x-slack-signature", slack_sig(ts, &body))];
        let (s, v) = post(&g, hook, form, &h, &body);
        assert_eq!(s, 200, "{text}: {v}");
        let path = format!("/respond/{n}");
        wait_for(&format!("the answer to {text}"), LONG, || !f.to(&path).is_empty());
        f.to(&path)[0].json()["text"].as_str().unwrap_or_default().to_string()
    };

    // Privacy from Slack: `/gaze privacy on` is privacy, not a look; the refusal of a look
    // names Slack's own command to end it.
    let before = looks(&g);
    let on = ask("privacy on");
    assert!(on.contains("Privacy mode is on") && on.contains("/gaze privacy off"), "{on}");
    assert_eq!(g.get("/api/v1/privacy")["on"], true);
    let refused = ask("find the mug");
    assert!(refused.contains("privacy_mode") && refused.contains("/gaze privacy off"), "{refused}");
    assert!(!refused.contains("/api/v1"), "a chat's answer names the chat's way: {refused}");
    assert!(ask("privacy off").contains("Privacy mode is off"));
    assert_eq!(g.get("/api/v1/privacy")["on"], false);
    assert_eq!(looks(&g), before, "no look in privacy mode");

    // Watches: started, listed and ended from Slack.
    let started = ask("tell me when someone is at the desk");
    let id = g.get("/api/v1/watches")["watches"][0]["id"].as_u64().expect("a watch");
    assert!(started.contains(&format!("/gaze unwatch {id}")) && !started.contains("/api/v1"), "{started}");
    let listed = ask("watches");
    assert!(listed.contains(&format!("watch {id}")) && listed.contains("someone is at the desk"), "{listed}");
    let ended = ask(&format!("unwatch {id}"));
    assert!(ended.contains("ended"), "{ended}");
    assert_eq!(g.get("/api/v1/watches")["watches"].as_array().map(Vec::len), Some(0), "the watch is gone");

    // A look whose upload is answered 429 Retry-After: asked again at least that long
    // after, and the photo goes up.
    let body = slack_form("U1", "find the mug", &format!("{}/respond/look", f.url()));
    let ts = now();
    let h = vec![("x-slack-request-timestamp", ts.to_string()), ("x-slack-signature", slack_sig(ts, &body))];
    assert_eq!(post(&g, hook, form, &h, &body).0, 200);
    wait_for("the upload to complete", LONG, || !f.to("/files.completeUploadExternal").is_empty());
    let asks = f.to("/files.getUploadURLExternal");
    assert!(
        asks[1].at.duration_since(asks[0].at) >= Duration::from_secs(WAIT),
        "asked again after {:?}; Slack said Retry-After: {WAIT}",
        asks[1].at.duration_since(asks[0].at)
    );
    jpeg_size(&f.to("/upload/F1")[0].body);
    assert!(
        f.to("/respond/look").iter().all(|r| !r.json()["text"].as_str().unwrap_or_default().contains("could not")),
        "the photo was not dropped"
    );
}

/// Discord: a rate-limited answer (429, `retry_after` in the body, `Retry-After`) is sent
/// again at least that long after; privacy and watches have their own commands.
#[test]
fn discord_waits_out_retry_after_and_offers_every_command() {
    const WAIT: f64 = 2.5;
    let answered = std::sync::Arc::new(std::sync::Mutex::new(0usize));
    let f = Fake::start_full(move |r, _| {
        if r.path().ends_with("/messages/@original") {
            let n = {
                let mut a = answered.lock().unwrap();
                *a += 1;
                *a
            };
            if n == 1 {
                return discord_429(WAIT);
            }
        }
        json_with(200, &[], json!({ "id": "1" }))
    });
    let (key, public) = discord_key();
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!(
        "[chat]\nper_user_per_minute = 20\n\n[discord]\npublic_key = \"{public}\"\napplication_id = \"555\"\nallowed_users = [\"77\"]\napi_url = \"{}\"\n",
        f.url()
    );
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &[("GAZE_DISCORD__BOT_TOKEN", DISCORD_BOT_TOKEN)]);
    let mut n = 100;
    // One interaction (`data`); the content of its answer.
    let mut ask = |data: Value, tries: usize| -> (Req, String) {
        n += 1;
        let token = format!("tok{n}");
        let body = json!({
            "type": 2, "id": n.to_string(), "application_id": "555", "token": token, "guild_id": "1",
            "channel_id": "2", "member": { "user": { "id": "77" } }, "data": data.clone(),
        })
        .to_string();
        let (s, v) = post(
            &g,
            "/api/v1/hooks/discord",
            "application/json",
            &discord_sign(&key, &now().to_string(), &body),
            &body,
        );
        assert_eq!((s, v["type"].as_u64()), (200, Some(5)), "{v}");
        let path = format!("/webhooks/555/{token}/messages/@original");
        let mut got = None;
        wait_for(&format!("the answer to {data}"), LONG, || {
            let sent: Vec<Req> = f.to(&path).into_iter().filter(|r| r.method == "PATCH").collect();
            got = sent.last().cloned().filter(|_| sent.len() >= tries);
            got.is_some()
        });
        let r = got.unwrap();
        let multipart = r.header("content-type").unwrap_or_default().starts_with("multipart/");
        let content = match multipart.then(|| r.part_text("payload_json")).flatten() {
            Some(p) => serde_json::from_str::<Value>(&p).unwrap()["content"].as_str().unwrap_or_default().to_string(),
            None => r.json()["content"].as_str().unwrap_or_default().to_string(),
        };
        (r, content)
    };

    // The first answer is rate limited: sent again at least retry_after later.
    let (_, content) = ask(json!({ "name": "status" }), 2);
    assert!(content.contains("arm online"), "{content}");
    let tries = f.to("/webhooks/555/tok101/messages/@original");
    assert_eq!(tries.len(), 2, "the 429, then the answer");
    assert!(
        tries[1].at.duration_since(tries[0].at) >= Duration::from_secs_f64(WAIT),
        "sent again after {:?}; Discord said retry_after {WAIT}",
        tries[1].at.duration_since(tries[0].at)
    );
    // No discord.bot_url and no server.public_url: a URL that claims no one's page.
    let agent = format!("DiscordBot (https://bot-url-not-set.invalid, {})", env!("CARGO_PKG_VERSION"));
    assert!(
        tries.iter().all(|t| t.header("user-agent").as_deref() == Some(&*agent)),
        "{:?}",
        tries[1].header("user-agent")
    );

    // Privacy and the watches, each by its registered command.
    let privacy =
        |state: &str| json!({ "name": "privacy", "options": [{ "name": "state", "type": 3, "value": state }] });
    let (_, on) = ask(privacy("on"), 1);
    assert!(on.contains("Privacy mode is on") && on.contains("/privacy state:off"), "{on}");
    assert_eq!(g.get("/api/v1/privacy")["on"], true);
    let (_, refused) =
        ask(json!({ "name": "look", "options": [{ "name": "what", "type": 3, "value": "find the mug" }] }), 1);
    assert!(refused.contains("/privacy state:off") && !refused.contains("/api/v1"), "{refused}");
    ask(privacy("off"), 1);
    assert_eq!(g.get("/api/v1/privacy")["on"], false);
    let (_, started) = ask(
        json!({ "name": "look", "options": [{ "name": "what", "type": 3, "value": "tell me when someone is at the desk" }] }),
        1,
    );
    let id = g.get("/api/v1/watches")["watches"][0]["id"].as_u64().expect("a watch");
    assert!(started.contains(&format!("/unwatch id:{id}")), "{started}");
    let (_, listed) = ask(json!({ "name": "watches" }), 1);
    assert!(listed.contains(&format!("watch {id}")), "{listed}");
    let (_, ended) = ask(json!({ "name": "unwatch", "options": [{ "name": "id", "type": 4, "value": id }] }), 1);
    assert!(ended.contains("ended"), "{ended}");
    assert_eq!(g.get("/api/v1/watches")["watches"].as_array().map(Vec::len), Some(0));
}

/// A watch's firing in a Discord channel the bot may not post in (403 Missing Access,
/// 50001: installed without the bot scope): sent through the channel's last interaction
/// while its token lives, and otherwise said in the next answer there, with what to do.
#[test]
fn a_discord_firing_the_bot_may_not_post_goes_by_the_interaction_or_is_said_next_time() {
    use gaze::integrations::chat::{self, Chat, ChatSettings, Reply};
    use gaze::service::schedule::watches::ChatTarget;
    let f = Fake::start(|r, _| {
        if r.path().starts_with("/channels/") {
            discord_error(403, 50001, "Missing Access")
        } else {
            json_resp(200, json!({ "id": "1" }))
        }
    });
    let mut cfg = ChatSettings::default();
    cfg.discord.public_key = Some("ab".repeat(32));
    cfg.discord.allowed_users = vec!["77".into()];
    cfg.discord.application_id = Some("555".into());
    cfg.discord.bot_token = Some(gaze::integrations::Secret(DISCORD_BOT_TOKEN.into()));
    cfg.discord.api_url = f.url();
    let chat = Chat::new(cfg);
    let to = ChatTarget { platform: "discord".into(), to: "2".into() };
    let reply = Reply::text(chat::fired_text(chat::Platform::Discord, 8, "someone is at the desk", 1, 0.3, 0.2));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();

    // No interaction from the channel lately: refused, and kept for the next answer there.
    rt.block_on(chat::tell(&chat, &to, 8, "someone is at the desk", &reply));
    let posted = f.to("/channels/2/messages");
    assert_eq!(posted.len(), 1, "one try: a 403 is not retried");
    assert_eq!(posted[0].header("authorization").as_deref(), Some(&*format!("Bot {DISCORD_BOT_TOKEN}")));
    let missed = chat.take_undelivered(&to);
    assert_eq!(missed.len(), 1, "{missed:?}");
    assert!(
        missed[0].contains("watch 8") && missed[0].contains("50001") && missed[0].contains("bot scope"),
        "{missed:?}"
    );
    assert!(!missed[0].contains(DISCORD_BOT_TOKEN));

    // An interaction from the channel a minute ago: the firing goes as its follow-up.
    chat.discord_tokens
        .lock()
        .unwrap()
        .insert("2".into(), ("555".into(), "live-token".into(), tokio::time::Instant::now()));
    rt.block_on(chat::tell(&chat, &to, 8, "someone is at the desk", &reply));
    let fu = f.to("/webhooks/555/live-token");
    assert_eq!(fu.len(), 1, "told by the interaction's follow-up");
    assert!(fu[0].json()["content"].as_str().unwrap().contains("Watch 8"), "{:?}", fu[0].json());
    assert!(chat.take_undelivered(&to).is_empty(), "nothing left to say");
}

/// `discord.bot_url` that is not an http(s) URL (or would break the `User-Agent`) stops the
/// start with a message naming the key.
#[test]
fn a_bad_discord_bot_url_stops_the_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let cfg = dir.path().join("gaze.toml");
    for url in ["github.com/someone/their-gaze", "ftp://gaze.example/bot", "https://gaze.example/a, b"] {
        let extra =
            format!("[discord]\npublic_key = \"{}\"\nallowed_users = [\"77\"]\nbot_url = \"{url}\"\n", "ab".repeat(32));
        std::fs::write(&cfg, config_toml(&models, &extra)).unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
            .arg("--config")
            .arg(&cfg)
            .arg("serve")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{url}");
        assert!(err.contains("discord.bot_url") && err.contains(url), "{url}: {err}");
    }
}
