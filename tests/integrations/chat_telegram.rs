//! Telegram against a local fake of the Bot API (`getUpdates`, `sendPhoto`, `sendMessage`)
//! and the `gaze serve` binary: a look answered with the look's own JPEG and a caption;
//! refusals that move nothing (a chat not on the allow-list, an empty or over-long
//! instruction with the REST API's message, a flood from one user); a Bot API that answers
//! 502 and then times out, retried while the daemon keeps serving; the offset kept across
//! a `kill -9`, so a message sent while the daemon is down is answered exactly once; the
//! token nowhere in the logs, `/state` or `/metrics`.
//!
//! The fake keeps every update, confirmed or not (Telegram forgets confirmed ones), so a
//! daemon that lost its offset would answer old messages again and fail here.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::chat::*;
use crate::common::{config_toml, models_dir, wait_for, Gaze};
use serde_json::{json, Value};

const TOKEN: &str = "123456789:AAtest-Token_0123456789abcdef";
const LONG: Duration = Duration::from_secs(90);
const SECRET: &str = "webhook-secret_made-in-the-test";
/// How long the hook may take to answer a request whose body never comes (a bound on the
/// test: the answer needs no body, so it comes at once).
const NO_BODY: Duration = Duration::from_secs(15);

/// The fake Bot API's updates: every one sent so far, confirmed or not.
#[derive(Default)]
struct Bot {
    updates: Vec<Value>,
    next_id: i64,
    next_message: i64,
}

impl Bot {
    /// What `getUpdates` with this request's `offset` answers: the updates from the offset
    /// on, after a short long poll when there are none.
    fn poll(bot: &Mutex<Bot>, r: &Req) -> Resp {
        let offset: i64 = r.query("offset").and_then(|o| o.parse().ok()).unwrap_or(0);
        let pending: Vec<Value> = bot
            .lock()
            .unwrap()
            .updates
            .iter()
            .filter(|u| u["update_id"].as_i64().unwrap() >= offset)
            .cloned()
            .collect();
        if pending.is_empty() {
            std::thread::sleep(Duration::from_millis(200));
        }
        json_resp(200, json!({ "ok": true, "result": pending }))
    }

    /// A message from `from` in `chat`; returns its message id.
    fn send(&mut self, chat: i64, from: i64, text: &str) -> i64 {
        self.next_id += 1;
        self.next_message += 1;
        self.updates.push(json!({
            "update_id": 1000 + self.next_id,
            "message": {
                "message_id": self.next_message,
                "date": 0,
                "chat": { "id": chat, "type": if chat == from { "private" } else { "group" } },
                "from": { "id": from, "is_bot": false, "first_name": "t" },
                "text": text,
            },
        }));
        self.next_message
    }
}

/// The fake Bot API; with `faults`, the first two getUpdates answer 502 and the third never.
fn fake(bot: Arc<Mutex<Bot>>, faults: bool) -> Fake {
    let prefix = format!("/bot{TOKEN}/");
    let polls = Arc::new(Mutex::new(0usize));
    Fake::start(move |r, _| {
        let Some(method) = r.path().strip_prefix(&prefix) else {
            return json_resp(401, json!({ "ok": false, "error_code": 401, "description": "Unauthorized" }));
        };
        match method {
            "getUpdates" => {
                let n = {
                    let mut p = polls.lock().unwrap();
                    *p += 1;
                    *p
                };
                if faults && n <= 2 {
                    return json_resp(502, json!({ "ok": false, "error_code": 502, "description": "Bad Gateway" }));
                }
                if faults && n == 3 {
                    return None;
                }
                Bot::poll(&bot, r)
            }
            "sendPhoto" | "sendMessage" => json_resp(200, json!({ "ok": true, "result": { "message_id": 1 } })),
            "getMe" => {
                json_resp(200, json!({ "ok": true, "result": { "id": 1, "is_bot": true, "username": "gaze_bot" } }))
            }
            _ => json_resp(404, json!({ "ok": false, "description": "Not Found" })),
        }
    })
}

/// A reply: (method, chat id, replied-to message id, text or caption, photo).
type Answer = (String, i64, i64, String, Option<Vec<u8>>);

/// The replies so far.
fn replies(f: &Fake) -> Vec<Answer> {
    f.requests()
        .into_iter()
        .filter_map(|r| {
            let method = r.path().rsplit('/').next().unwrap_or("").to_string();
            match method.as_str() {
                "sendMessage" => {
                    let v = r.json();
                    Some((
                        method,
                        v["chat_id"].as_i64().unwrap(),
                        v["reply_parameters"]["message_id"].as_i64().unwrap_or(0),
                        v["text"].as_str().unwrap_or("").to_string(),
                        None,
                    ))
                }
                "sendPhoto" => {
                    let rp: Value = serde_json::from_str(&r.part_text("reply_parameters").unwrap()).unwrap();
                    Some((
                        method,
                        r.part_text("chat_id").unwrap().parse().unwrap(),
                        rp["message_id"].as_i64().unwrap(),
                        r.part_text("caption").unwrap_or_default(),
                        r.part("photo"),
                    ))
                }
                _ => None,
            }
        })
        .collect()
}

fn reply_to(f: &Fake, message: i64) -> Answer {
    let mut found = None;
    wait_for(&format!("the reply to message {message}"), LONG, || {
        found = replies(f).into_iter().find(|r| r.2 == message);
        found.is_some()
    });
    found.unwrap()
}

fn looks(g: &Gaze) -> usize {
    g.get("/api/v1/looks?limit=100")["looks"].as_array().map(Vec::len).unwrap_or(0)
}

fn toml(models: &std::path::Path, api: &str) -> String {
    config_toml(
        models,
        &format!(
            "[chat]\nper_user_per_minute = 3\n\n[telegram]\nallowed_chats = [42, -100]\napi_url = \"{api}\"\npoll_timeout_s = 1\n"
        ),
    )
}

#[test]
fn telegram_answers_looks_with_the_photo_refuses_what_rest_refuses_and_survives_a_restart_once() {
    let bot = Arc::new(Mutex::new(Bot::default()));
    let f = fake(bot.clone(), true);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let env = [("GAZE_TELEGRAM__TOKEN", TOKEN)];
    let mut g = Gaze::start(dir.path(), &toml(&models, &f.url()), &env);

    // 502 twice, then a poll that never answers: the daemon keeps serving meanwhile, and
    // polls again once its own timeout ends.
    wait_for("the poll that hangs", LONG, || f.to("/getUpdates").len() >= 3);
    assert_eq!(g.get_text("/api/v1/healthz").0, 200, "the daemon serves while Telegram hangs");
    wait_for("a poll after the hang", LONG, || f.to("/getUpdates").len() >= 4);
    // In polling mode the webhook is off: 404 before the body is read (it never comes).
    let secret = vec![("x-telegram-bot-api-secret-token", SECRET.to_string())];
    assert_eq!(status_without_body(&g.base, "/api/v1/hooks/telegram", &secret, NO_BODY), 404);

    // Listen on the WebSocket as the control page does: the accepted command must show up
    // there as a `chat_command` event.
    let seen: Arc<Mutex<Vec<Value>>> = Arc::default();
    {
        let url = format!("{}/api/v1/ws", g.base.replacen("http://", "ws://", 1));
        let (mut ws, _) = tungstenite::connect(url).expect("the WebSocket");
        let seen = seen.clone();
        std::thread::spawn(move || {
            while let Ok(m) = ws.read() {
                if let Ok(v) = serde_json::from_str::<Value>(m.to_text().unwrap_or_default()) {
                    if v["type"] == "event" && v["event"]["type"] == "chat_command" {
                        seen.lock().unwrap().push(v["event"].clone());
                    }
                }
            }
        });
    }

    // A look: the photo is the look's own snapshot, the caption says what it found.
    let m1 = bot.lock().unwrap().send(42, 42, "/look find the mug");
    let (method, chat, _, caption, photo) = reply_to(&f, m1);
    assert_eq!((method.as_str(), chat), ("sendPhoto", 42), "{caption}");
    let photo = photo.unwrap();
    jpeg_size(&photo);
    let last = g.get("/api/v1/looks?limit=1")["looks"][0].clone();
    assert_eq!(last["instruction"], "find the mug");
    let (s, _) = g.get_text(&format!("/api/v1/looks/{}/snapshot.jpg", last["id"]));
    assert_eq!(s, 200);
    let mut stored = ureq::get(&format!("{}/api/v1/looks/{}/snapshot.jpg", g.base, last["id"])).call().unwrap();
    assert_eq!(stored.body_mut().read_to_vec().unwrap(), photo, "the photo is the look's snapshot");
    for part in ["find the mug", "joints", "score", "σ", " s"] {
        assert!(caption.contains(part), "{part} in {caption}");
    }
    // The chat command is an event and an audit line.
    wait_for("the audit line", LONG, || g.output().contains("chat telegram user 42 in chat 42: look"));
    wait_for("the chat_command event", LONG, || !seen.lock().unwrap().is_empty());
    let event = seen.lock().unwrap()[0].clone();
    assert_eq!(
        (event["platform"].as_str(), event["user"].as_str(), event["command"].as_str()),
        (Some("telegram"), Some("42"), Some("look")),
        "{event}"
    );
    assert_eq!(event["instruction"], "find the mug", "{event}");

    // Someone else: refused politely, nothing moves.
    let before = looks(&g);
    let joints = g.get("/api/v1/state")["arm"]["commanded"].clone();
    let m2 = bot.lock().unwrap().send(99, 99, "/look find the mug");
    let (method, chat, _, text, _) = reply_to(&f, m2);
    assert_eq!((method.as_str(), chat), ("sendMessage", 99));
    assert!(text.starts_with("Sorry") && text.contains("99"), "{text}");

    // An empty and an over-long instruction: the REST API's own message (then its code).
    let rest = |instruction: &str| {
        let (s, v) = g.post("/api/v1/look", json!({ "instruction": instruction }));
        assert_eq!(s, 422);
        v["error"]["message"].as_str().unwrap().to_string()
    };
    let long = "x".repeat(201);
    let m3 = bot.lock().unwrap().send(42, 42, "/look");
    let m4 = bot.lock().unwrap().send(42, 42, &format!("/look {long}"));
    let (r3, r4) = (reply_to(&f, m3).3, reply_to(&f, m4).3);
    assert!(r3.starts_with(&rest("")) && r3.contains("(invalid_instruction)"), "{r3}");
    assert!(r4.starts_with(&rest(&long)) && r4.contains("(invalid_instruction)"), "{r4}");
    assert_eq!(looks(&g), before, "no look for the refused ones");
    assert_eq!(g.get("/api/v1/state")["arm"]["commanded"], joints, "the arm did not move");

    // A flood from one user of a group: three photos a minute, then a polite refusal.
    let flood: Vec<i64> = (0..4).map(|_| bot.lock().unwrap().send(-100, 7, "/snapshot")).collect();
    let answers: Vec<_> = flood.iter().map(|m| reply_to(&f, *m)).collect();
    assert_eq!(answers.iter().filter(|a| a.0 == "sendPhoto").count(), 3);
    let refused = answers.iter().find(|a| a.0 == "sendMessage").expect("one refusal");
    assert!(refused.3.starts_with("Slow down"), "{}", refused.3);

    // Down hard; a message meanwhile; back: it is answered once, and nothing before it again.
    let last_id = bot.lock().unwrap().updates.last().unwrap()["update_id"].as_i64().unwrap();
    wait_for("the offset kept", LONG, || {
        std::fs::read_to_string(models.join("telegram-offset.json"))
            .is_ok_and(|s| s.contains(&(last_id + 1).to_string()))
    });
    g.kill9();
    let polls_before = f.to("/getUpdates").len();
    // A look and a status in the backlog: polling starts before the model is active, and
    // the look is held until it is, not refused with "no model is active".
    let m5 = bot.lock().unwrap().send(42, 42, "/look find the clock");
    let m5b = bot.lock().unwrap().send(42, 42, "/status");
    let g = Gaze::start(dir.path(), &toml(&models, &f.url()), &env);
    let (method, _, _, caption, photo) = reply_to(&f, m5);
    assert_eq!(method, "sendPhoto", "the look in the backlog ran: {caption}");
    assert!(caption.contains("find the clock") && caption.contains("score"), "{caption}");
    jpeg_size(&photo.unwrap());
    let (_, _, _, status, _) = reply_to(&f, m5b);
    assert!(status.contains("arm online"), "{status}");
    let first_poll = f.to("/getUpdates")[polls_before].clone();
    assert_eq!(first_poll.query("offset"), Some((last_id + 1).to_string()), "the kept offset");
    let m6 = bot.lock().unwrap().send(42, 42, "/help");
    assert!(reply_to(&f, m6).3.contains("/snapshot"));
    let mut count: BTreeMap<i64, usize> = BTreeMap::new();
    for r in replies(&f) {
        *count.entry(r.2).or_default() += 1;
    }
    let all: Vec<i64> = (1..=m6).collect();
    assert_eq!(count.keys().copied().collect::<Vec<_>>(), all, "every message answered");
    assert!(count.values().all(|&n| n == 1), "each exactly once: {count:?}");

    // The token is in no log line, state or metrics.
    let (_, metrics) = g.get_text("/api/v1/metrics");
    let state = g.get("/api/v1/state").to_string();
    for (what, text) in [("the log", g.output()), ("/metrics", metrics), ("/state", state)] {
        assert!(!text.contains(TOKEN) && !text.contains("AAtest-Token"), "the bot token in {what}");
    }
}

#[test]
fn a_bad_telegram_configuration_stops_the_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let cfg = dir.path().join("gaze.toml");
    for (extra, env, key) in [
        ("[telegram]\nallowed_chats = [1]\n", "not-a-token", "telegram.token"),
        ("[telegram]\n", TOKEN, "telegram.allowed_chats"),
        ("[telegram]\nallowed_chats = [1]\nmode = \"webhook\"\n", TOKEN, "telegram.webhook_secret"),
    ] {
        std::fs::write(&cfg, config_toml(&models, extra)).unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
            .arg("--config")
            .arg(&cfg)
            .arg("serve")
            .env("GAZE_TELEGRAM__TOKEN", env)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{extra}");
        assert!(err.contains(key), "{key} in {err}");
        assert!(!err.contains(TOKEN) && !err.contains("not-a-token"), "the token in the message: {err}");
    }
}

/// POSTs a webhook update with `secret` (none: no header): status and JSON.
fn deliver(g: &Gaze, secret: Option<&str>, update: &Value) -> (u16, Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let mut req = agent.post(&format!("{}/api/v1/hooks/telegram", g.base)).header("content-type", "application/json");
    if let Some(s) = secret {
        req = req.header("x-telegram-bot-api-secret-token", s);
    }
    let mut r = req.send(update.to_string()).unwrap();
    let text = r.body_mut().read_to_string().unwrap_or_default();
    (r.status().as_u16(), serde_json::from_str(&text).unwrap_or(Value::Null))
}

#[test]
fn the_webhook_checks_its_secret_before_the_body_and_runs_each_update_once() {
    let bot = Arc::new(Mutex::new(Bot::default()));
    let f = fake(bot.clone(), false);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let toml = config_toml(
        &models,
        &format!("[telegram]\nallowed_chats = [42]\napi_url = \"{}\"\nmode = \"webhook\"\n", f.url()),
    );
    let env = [("GAZE_TELEGRAM__TOKEN", TOKEN), ("GAZE_TELEGRAM__WEBHOOK_SECRET", SECRET)];
    let g = Gaze::start(dir.path(), &toml, &env);
    let hook = "/api/v1/hooks/telegram";

    // Without the secret token, or with a wrong one: 401 before the body is read (it
    // never comes).
    assert_eq!(status_without_body(&g.base, hook, &[], NO_BODY), 401, "no secret token");
    let wrong = vec![("x-telegram-bot-api-secret-token", "not-the-secret".to_string())];
    assert_eq!(status_without_body(&g.base, hook, &wrong, NO_BODY), 401, "a wrong secret token");

    let m = bot.lock().unwrap().send(42, 42, "/status");
    let update = bot.lock().unwrap().updates.last().unwrap().clone();
    let (s, v) = deliver(&g, None, &update);
    assert_eq!((s, v["error"]["code"].as_str()), (401, Some("bad_signature")), "{v}");
    let (s, v) = deliver(&g, Some("not-the-secret"), &update);
    assert_eq!(s, 401, "{v}");
    assert!(replies(&f).is_empty(), "nothing answered for the refused deliveries");

    // With the secret: run, answered.
    let (s, v) = deliver(&g, Some(SECRET), &update);
    assert_eq!((s, v["ok"].as_bool()), (200, Some(true)), "{v}");
    assert!(reply_to(&f, m).3.contains("arm online"));
    // The same update_id again (Telegram redelivering, or a replay): 200, so Telegram
    // stops, and not run again.
    let (s, v) = deliver(&g, Some(SECRET), &update);
    assert_eq!((s, v["ok"].as_bool(), v["duplicate"].as_bool()), (200, Some(true), Some(true)), "{v}");
    // A new update after it is answered, and only it (the replay's reply would have been
    // started first).
    let m2 = bot.lock().unwrap().send(42, 42, "/help");
    let update2 = bot.lock().unwrap().updates.last().unwrap().clone();
    assert_eq!(deliver(&g, Some(SECRET), &update2).0, 200);
    assert!(reply_to(&f, m2).3.contains("/snapshot"));
    let answers: Vec<i64> = replies(&f).into_iter().map(|r| r.2).collect();
    assert_eq!(answers, [m, m2], "each update answered once");
    assert!(f.to("/getUpdates").is_empty(), "webhook mode does not poll");
}

/// What the Bot API says when a bot is asked too often, cannot post a photo, or is polled by
/// two at once, answered as Telegram documents it: gaze waits at least `retry_after`
/// (getUpdates and sendPhoto), keeps the photo until it is sent, falls back to text with
/// the snapshot's URL when the photo is refused (403 "not enough rights"), explains a 409
/// (a webhook set, or a second instance); in a group it ignores commands addressed to
/// another bot and tells a refused group its chat id.
#[test]
fn telegram_honours_retry_after_falls_back_to_text_and_explains_a_conflict() {
    const POLL_WAIT: u64 = 3;
    const PHOTO_WAIT: u64 = 2;
    let bot = Arc::new(Mutex::new(Bot::default()));
    let prefix = format!("/bot{TOKEN}/");
    let (polls, photos) = (Arc::new(Mutex::new(0usize)), Arc::new(Mutex::new(0usize)));
    let b = bot.clone();
    let f = Fake::start(move |r, _| {
        let method = r.path().strip_prefix(&prefix)?;
        let count = |c: &Arc<Mutex<usize>>| {
            let mut n = c.lock().unwrap();
            *n += 1;
            *n
        };
        match method {
            "getMe" => {
                json_resp(200, json!({ "ok": true, "result": { "id": 1, "is_bot": true, "username": "gaze_bot" } }))
            }
            "getUpdates" => match count(&polls) {
                1 => telegram_error(
                    409,
                    "Conflict: terminated by other getUpdates request; make sure that only one bot instance is running",
                    None,
                ),
                2 => telegram_error(429, &format!("Too Many Requests: retry after {POLL_WAIT}"), Some(POLL_WAIT)),
                _ => Bot::poll(&b, r),
            },
            "sendPhoto" => match count(&photos) {
                1 => telegram_error(429, &format!("Too Many Requests: retry after {PHOTO_WAIT}"), Some(PHOTO_WAIT)),
                2 => json_resp(200, json!({ "ok": true, "result": { "message_id": 1 } })),
                _ => telegram_error(400, "Bad Request: not enough rights to send photos", None),
            },
            "sendMessage" => json_resp(200, json!({ "ok": true, "result": { "message_id": 1 } })),
            _ => json_resp(404, json!({ "ok": false, "description": "Not Found" })),
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let g = Gaze::start(dir.path(), &toml(&models, &f.url()), &[("GAZE_TELEGRAM__TOKEN", TOKEN)]);

    // 409: said what it means and how to fix it.
    wait_for("the conflict explained", LONG, || g.output().contains("deleteWebhook"));
    assert!(g.output().contains("one instance"), "the 409's explanation");
    // 429 with retry_after: the next getUpdates at least that long after.
    wait_for("a poll after the rate limit", LONG, || f.to("/getUpdates").len() >= 3);
    let p = f.to("/getUpdates");
    assert!(
        p[2].at.duration_since(p[1].at) >= Duration::from_secs(POLL_WAIT),
        "getUpdates again after {:?}, Telegram said {POLL_WAIT} s",
        p[2].at.duration_since(p[1].at)
    );

    // sendPhoto answered 429: sent again at least retry_after later, the photo kept.
    let m1 = bot.lock().unwrap().send(42, 42, "/snapshot");
    wait_for("the photo sent again", LONG, || f.to("/sendPhoto").len() >= 2);
    let sp = f.to("/sendPhoto");
    assert!(
        sp[1].at.duration_since(sp[0].at) >= Duration::from_secs(PHOTO_WAIT),
        "sendPhoto again after {:?}, Telegram said {PHOTO_WAIT} s",
        sp[1].at.duration_since(sp[0].at)
    );
    jpeg_size(&sp[1].part("photo").expect("the same photo again"));
    assert_eq!(sp[0].part("photo"), sp[1].part("photo"));
    assert_eq!(reply_to(&f, m1).0, "sendPhoto");

    // The photo refused (400 "not enough rights to send photos"): the text, with the URL.
    let m2 = bot.lock().unwrap().send(42, 42, "/look find the mug");
    let mut text = String::new();
    wait_for("the text instead of the photo", LONG, || {
        text = replies(&f).into_iter().find(|r| r.2 == m2 && r.0 == "sendMessage").map(|r| r.3).unwrap_or_default();
        !text.is_empty()
    });
    let id = g.get("/api/v1/looks?limit=1")["looks"][0]["id"].as_u64().unwrap();
    assert!(text.contains("find the mug") && text.contains("not enough rights"), "{text}");
    assert!(text.contains(&format!("{}/api/v1/looks/{id}/snapshot.jpg", g.base)), "the snapshot's URL: {text}");

    // A group: a command for another bot is ignored, one for this bot is answered.
    let before = looks(&g);
    let ignored = bot.lock().unwrap().send(-100, 7, "/look@other_bot find the mug");
    let mine = bot.lock().unwrap().send(-100, 7, "/status@gaze_bot");
    assert!(reply_to(&f, mine).3.contains("arm online"));
    assert!(replies(&f).iter().all(|r| r.2 != ignored), "no answer to a command for another bot");
    assert_eq!(looks(&g), before, "and no look");
    // A group not on the allow-list: told its chat id (what the list needs), not only the user's.
    let refused = bot.lock().unwrap().send(-200, 7, "/status");
    let text = reply_to(&f, refused).3;
    assert!(text.starts_with("Sorry") && text.contains("chat's id is -200"), "{text}");
}

/// A memory question in plain text ("where did you last see …?") is answered from the
/// visual memory without moving the arm: the remembered frame as the photo, when and where
/// it was seen as the caption.
#[test]
fn telegram_answers_a_memory_question_with_the_remembered_frame() {
    let bot = Arc::new(Mutex::new(Bot::default()));
    let f = fake(bot.clone(), false);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let env = [("GAZE_TELEGRAM__TOKEN", TOKEN)];
    let g = Gaze::start(dir.path(), &toml(&models, &f.url()), &env);
    let m1 = bot.lock().unwrap().send(42, 42, "/look find the mug");
    assert_eq!(reply_to(&f, m1).0, "sendPhoto");
    wait_for("the look remembered", LONG, || g.get("/api/v1/memory/status")["frames"].as_u64().unwrap_or(0) > 0);
    let joints = g.get("/api/v1/state")["arm"]["commanded"].clone();
    let looked = looks(&g);

    let m2 = bot.lock().unwrap().send(42, 42, "Where did you last see the mug?");
    let (method, chat, _, caption, photo) = reply_to(&f, m2);
    assert_eq!((method.as_str(), chat), ("sendPhoto", 42), "{caption}");
    let a = g.get("/api/v1/memory?query=the+mug");
    let best = if a["last_seen"].is_object() { &a["last_seen"] } else { &a["frames"][0] };
    let id = best["id"].as_i64().unwrap();
    assert!(caption.contains("the mug") && caption.contains(&format!("frame {id}")), "{caption}");
    if best["seen"] == true {
        assert!(caption.starts_with("I last saw the mug"), "{caption}");
    }
    let mut thumb = ureq::get(&format!("{}/api/v1/memory/{id}/thumbnail.jpg", g.base)).call().unwrap();
    assert_eq!(Some(thumb.body_mut().read_to_vec().unwrap()), photo, "the photo is the remembered frame's");
    assert_eq!(looks(&g), looked, "a memory question is not a look");
    assert_eq!(g.get("/api/v1/state")["arm"]["commanded"], joints, "the arm did not move");
}
