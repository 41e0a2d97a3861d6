//! Outbound webhooks against a local receiver and the `gaze serve` binary: signatures that
//! verify with the recipes of docs/home-assistant.md, retries with the same id, nothing
//! lost at a `kill -9`, a receiver that hangs holding nothing up; and a bad configuration
//! that stops the start naming its key.

use std::collections::BTreeSet;
use std::process::Command;
use std::time::Duration;

use crate::common::*;
use serde_json::{json, Value};

const LONG: Duration = Duration::from_secs(60);
const SECRET: &str = "a-webhook-secret-0123";

fn hook(url: &str, events: &str, extra: &str) -> String {
    format!("[[webhooks]]\nname = \"ha\"\nurl = \"{url}\"\nevents = {events}\n{extra}\n")
}

fn status(g: &Gaze) -> Value {
    g.get("/api/v1/webhooks")["hooks"][0].clone()
}

/// The fenced block after `<!-- verify: NAME -->` in docs/home-assistant.md.
fn doc_snippet(name: &str) -> String {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/home-assistant.md")).unwrap();
    let marker = format!("<!-- verify: {name} -->");
    let at = doc.find(&marker).unwrap_or_else(|| panic!("no {marker} in docs/home-assistant.md"));
    let rest = &doc[at + marker.len()..];
    let start = rest.find("```").unwrap();
    let body = &rest[start..];
    let body = &body[body.find('\n').unwrap() + 1..];
    body[..body.find("```").unwrap()].to_string()
}

/// Runs the documented verification recipes on a received request: both must accept it,
/// and reject it with one byte of the body changed.
fn check_with_documented_recipes(r: &Received) {
    let dir = tempfile::tempdir().unwrap();
    let (ts, sig) = (r.header("x-gaze-timestamp").unwrap(), r.header("x-gaze-signature").unwrap());
    for (tampered, expect) in [(false, true), (true, false)] {
        let mut body = r.body.clone();
        if tampered {
            body[1] ^= 1;
        }
        std::fs::write(dir.path().join("body.json"), &body).unwrap();
        let env = [("SECRET", SECRET), ("TIMESTAMP", ts.as_str()), ("SIGNATURE", sig.as_str())];
        if which("openssl") {
            let out =
                Command::new("sh").arg("-c").arg(doc_snippet("sh")).current_dir(dir.path()).envs(env).output().unwrap();
            let said = String::from_utf8_lossy(&out.stdout).trim().to_string();
            assert_eq!(said, if expect { "valid" } else { "INVALID" }, "shell recipe, tampered {tampered}: {out:?}");
        } else {
            eprintln!("SKIPPED the shell recipe: no openssl");
        }
        if which("python3") {
            let script = format!(
                "{}\nimport os, sys\nok = verify(os.environ['SECRET'], os.environ['TIMESTAMP'], os.environ['SIGNATURE'], open('body.json', 'rb').read())\nprint('valid' if ok else 'INVALID')\n",
                doc_snippet("python")
            );
            let out = Command::new("python3").arg("-c").arg(script).current_dir(dir.path()).envs(env).output().unwrap();
            let said = String::from_utf8_lossy(&out.stdout).trim().to_string();
            assert_eq!(said, if expect { "valid" } else { "INVALID" }, "python recipe, tampered {tampered}: {out:?}");
        } else {
            eprintln!("SKIPPED the python recipe: no python3");
        }
    }
}

fn which(bin: &str) -> bool {
    Command::new("sh").arg("-c").arg(format!("command -v {bin}")).output().is_ok_and(|o| o.status.success())
}

#[test]
fn a_failing_receiver_gets_the_event_once_it_accepts_with_the_same_id_and_a_valid_signature() {
    // 500 three times, then 200.
    let receiver = Receiver::start(0, Box::new(|n| Some(if n < 3 { 500 } else { 200 })));
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = hook(
        &receiver.url("/api/webhook/gaze-test"),
        "[\"pb.reset\"]",
        &format!("secret = \"{SECRET}\"\nbackoff_initial_s = 0.05\nbackoff_max_s = 0.2"),
    ) + "\n[mqtt]\nnode_id = \"gaze-test-node\"\n";
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &[]);
    let (s, b) = g.post("/api/v1/pb/reset", json!({}));
    assert_eq!(s, 200, "{b}");
    wait_for("the delivery", LONG, || status(&g)["delivered"] == 1);
    let got = receiver.received();
    eprintln!("FIGURE failing receiver (500, 500, 500, 200): {} attempts, delivered once", got.len());
    assert_eq!(got.len(), 4, "{got:?}");
    let first = got[0].json();
    assert_eq!(first["event"], "pb.reset");
    assert!(first["id"].as_str().unwrap().starts_with("evt_"), "{first}");
    assert!(first["time"].as_str().unwrap().ends_with('Z'), "{first}");
    assert_eq!(first["node"], "gaze-test-node");
    assert!(first["data"]["p"].is_array(), "{first}");
    for (n, r) in got.iter().enumerate() {
        assert_eq!(r.body, got[0].body, "attempt {n} sent another body");
        assert_eq!(r.header("x-gaze-id").unwrap(), first["id"].as_str().unwrap());
        assert_eq!(r.header("x-gaze-attempt").unwrap(), (n + 1).to_string());
        assert_eq!(r.header("content-type").unwrap(), "application/json");
        let ts = r.header("x-gaze-timestamp").unwrap();
        assert_eq!(
            r.header("x-gaze-signature").unwrap(),
            gaze::integrations::webhooks::signature(SECRET, &ts, &r.body)
        );
    }
    check_with_documented_recipes(&got[3]);
    let st = status(&g);
    assert_eq!(
        (st["pending"].clone(), st["failed"].clone(), st["failed_attempts"].clone()),
        (json!(0), json!(0), json!(3)),
        "{st}"
    );
    assert!(st["last_error"].as_str().unwrap().contains("HTTP 500"), "{st}");
    assert_eq!(st["url"], format!("http://127.0.0.1:{}/…", receiver.port), "the path (HA's webhook id) is not shown");
}

#[test]
fn events_pending_at_a_kill_9_are_delivered_after_the_restart_with_the_same_ids() {
    // The receiver is down while the daemon records and is killed.
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = hook(
        &format!("http://127.0.0.1:{port}/hook"),
        "[\"pb.reset\", \"look.done\"]",
        "backoff_initial_s = 0.2\nbackoff_max_s = 0.5\nmax_attempts = 1000",
    );
    let toml = config_toml(&models, &extra);
    let mut g = Gaze::start(dir.path(), &toml, &[]);
    const N: usize = 20;
    for _ in 0..N - 1 {
        assert_eq!(g.post("/api/v1/pb/reset", json!({})).0, 200);
    }
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the mug" }));
    assert_eq!(s, 200, "{b}");
    // Every event is on disk (the status counts what the outbox wrote).
    wait_for("all events in the outbox", LONG, || status(&g)["pending"] == N);
    let st = status(&g);
    assert!(st["last_error"].as_str().is_some_and(|e| e.contains("refused") || e.contains("connect")), "{st}");
    let pending: Vec<String> =
        st["pending_events"].as_array().unwrap().iter().map(|e| e["id"].as_str().unwrap().to_string()).collect();
    assert_eq!(pending.len(), N);
    g.kill9();

    let receiver = Receiver::start(port, Box::new(|_| Some(200)));
    let g = Gaze::start(dir.path(), &toml, &[]);
    wait_for("every pending event delivered", LONG, || {
        receiver
            .received()
            .iter()
            .map(|r| r.json()["id"].as_str().unwrap_or("").to_string())
            .collect::<BTreeSet<_>>()
            .len()
            >= N
    });
    let got: Vec<Value> = receiver.received().iter().map(Received::json).collect();
    let ids: Vec<String> = got.iter().map(|b| b["id"].as_str().unwrap().to_string()).collect();
    let lost: Vec<&String> = pending.iter().filter(|p| !ids.contains(p)).collect();
    eprintln!(
        "FIGURE kill -9: {} of {N} pending events delivered after the restart, {} lost",
        N - lost.len(),
        lost.len()
    );
    assert!(lost.is_empty(), "lost: {lost:?}");
    assert_eq!(ids[..N], pending[..], "delivered in the order they happened");
    assert_eq!(got.iter().filter(|b| b["event"] == "look.done").count(), 1);
    let look = got.iter().find(|b| b["event"] == "look.done").unwrap();
    assert_eq!(look["data"]["instruction"], "find the mug");
    let url = look["data"]["snapshot_url"].as_str().unwrap();
    assert!(url.starts_with("http://127.0.0.1:") && url.ends_with("/snapshot.jpg"), "{url}");
    wait_for("the status to say so", LONG, || status(&g)["pending"] == 0);
    assert_eq!(status(&g)["delivered"], N);
}

#[test]
fn a_receiver_that_never_answers_holds_up_no_look() {
    // It reads the request and never answers; an attempt may wait 300 s. Were delivery on
    // the look's path, the look would outlast the request timeout and answer 202.
    let receiver = Receiver::start(0, Box::new(|_| None));
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = hook(&receiver.url("/hook"), "[\"look.started\", \"look.done\"]", "timeout_s = 300");
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &[]);
    for _ in 0..2 {
        let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the mug" }));
        assert_eq!(s, 200, "{b}");
        assert!(b["joints"].is_object(), "{b}");
    }
    // The form Home Assistant's rest_command uses: 202 with a job to follow.
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the clock", "wait": false }));
    assert_eq!(s, 202, "{b}");
    let url = b["status_url"].as_str().unwrap().to_string();
    assert_eq!(url, format!("/api/v1/jobs/{}", b["job"]));
    wait_for("the look to finish", LONG, || g.get(&url)["status"] == "done");
    wait_for("the events to wait in the outbox", LONG, || status(&g)["pending"].as_u64() >= Some(6));
    assert!(!receiver.received().is_empty(), "the receiver was called");
    assert_eq!(status(&g)["delivered"], 0);
}

fn serve_with(dir: &std::path::Path, toml: &str, env: &[(&str, &str)]) -> (bool, String) {
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, toml).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gaze"))
        .arg("--config")
        .arg(&cfg)
        .arg("serve")
        .envs(env.iter().copied())
        .output()
        .unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_bad_configuration_stops_the_start_and_names_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    for (extra, env, key) in [
        (hook("ftp://ha.lan/hook", "[\"look.done\"]", ""), vec![], "webhooks[0].url"),
        (hook("http://ha.lan/hook", "[\"look.finished\"]", ""), vec![], "webhooks[0].events"),
        ("[mqtt]\nurl = \"mqtt://:1883\"\n".to_string(), vec![], "mqtt.url"),
        (String::new(), vec![("GAZE_MQTT__URL", "mqtt://")], "mqtt.url"),
        ("[mqtt]\nurl = \"mqtt://broker\"\nnode_id = \"a/b\"\n".to_string(), vec![], "mqtt.node_id"),
    ] {
        let (ok, stderr) = serve_with(dir.path(), &config_toml(&models, &extra), &env);
        assert!(!ok, "{extra} started");
        assert!(stderr.contains(key), "{key} not named in:\n{stderr}");
        eprintln!("{key}: {}", stderr.lines().last().unwrap_or(""));
    }
}

/// Home Assistant answers 404 for its webhook URLs for a moment while it starts: a 404 is
/// retried (the same event, the same id) and delivered once the receiver accepts, not
/// dead-lettered at once; a refused instruction is a webhook event too.
#[test]
fn a_receiver_answering_404_while_it_starts_gets_the_event_and_refusals_are_events() {
    // 404 twice, then 200.
    let receiver = Receiver::start(0, Box::new(|n| Some(if n < 2 { 404 } else { 200 })));
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = hook(
        &receiver.url("/api/webhook/gaze-test"),
        "[\"operation.refused\"]",
        "backoff_initial_s = 0.05\nbackoff_max_s = 0.2",
    );
    let g = Gaze::start(dir.path(), &config_toml(&models, &extra), &[]);
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the unicorn" }));
    assert_eq!(s, 422, "{b}");
    wait_for("the delivery", LONG, || status(&g)["delivered"] == 1 || status(&g)["failed"] == 1);
    let st = status(&g);
    assert_eq!((st["delivered"].clone(), st["failed"].clone()), (json!(1), json!(0)), "{st}");
    let got = receiver.received();
    assert_eq!(got.len(), 3, "{got:?}");
    assert!(got.iter().all(|r| r.body == got[0].body), "the same event each attempt");
    let refused = got[2].json();
    assert_eq!(refused["event"], "operation.refused");
    assert_eq!(
        (&refused["data"]["operation"], &refused["data"]["via"], &refused["data"]["code"]),
        (&json!("look"), &json!("http"), &json!("unknown_concept")),
        "{refused}"
    );
}
