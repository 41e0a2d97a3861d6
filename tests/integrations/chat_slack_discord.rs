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
    let rng = ring::rand::SystemRandom::new();
    let key = ring::signature::Ed25519KeyPair::from_pkcs8(
        ring::signature::Ed25519KeyPair::generate_pkcs8(&rng).unwrap().as_ref(),
    )
    .unwrap();
    let public: String = key.public_key().as_ref().iter().map(|b| format!("{b:02x}")).collect();
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!(
        "[discord]\npublic_key = \"{public}\"\napplication_id = \"555\"\nallowed_users = [\"77\"]\napi_url = \"{}\"\n",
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
    let other_key = ring::signature::Ed25519KeyPair::from_pkcs8(
        ring::signature::Ed25519KeyPair::generate_pkcs8(&rng).unwrap().as_ref(),
    )
    .unwrap();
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
    wait_for("the follow-up", LONG, || !f.to("/webhooks/555/interaction-token").is_empty());
    let fu = &f.to("/webhooks/555/interaction-token")[0];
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
    wait_for("the next follow-up", LONG, || !f.to("/webhooks/555/next-token").is_empty());
    assert_eq!(looks(&g), before + 2, "the replays ran no look");
    assert_eq!(f.to("/webhooks/555/interaction-token").len(), 1, "one follow-up for the one interaction");
    assert!(f.to("/webhooks/555/old-token").is_empty(), "the old interaction ran nothing");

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
    assert_eq!(reg.header("authorization").as_deref(), Some(&*format!("Bot {DISCORD_BOT_TOKEN}")));
    let names: Vec<String> =
        reg.json().as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(names, ["look", "snapshot", "home", "stop", "status", "privacy"]);
    assert!(!g.output().contains(DISCORD_BOT_TOKEN), "the bot token in the log");
}
