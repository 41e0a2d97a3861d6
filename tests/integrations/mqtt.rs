//! Home Assistant over MQTT against real parts: a Mosquitto broker on a free loopback
//! port, the `gaze serve` binary (simulator, SPNPB), and a client that subscribes as Home
//! Assistant does. Without Mosquitto the tests say SKIPPED (and fail on CI).

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::{json, Value};

const LONG: Duration = Duration::from_secs(60);

fn mqtt_section(broker: &Broker, extra: &str) -> String {
    format!(
        "[mqtt]\nurl = \"{}\"\nnode_id = \"gaze\"\nstate_interval_s = 0.2\nreconnect_max_s = 2.0\n{extra}",
        broker.url()
    )
}

/// The keys Home Assistant requires of each component's discovery document, besides
/// what every entity here has.
fn required(component: &str) -> &'static [&'static str] {
    match component {
        "text" | "button" => &["command_topic"],
        "switch" => &["command_topic", "state_topic"],
        "image" => &["image_topic", "content_type"],
        "camera" => &["topic"],
        "sensor" | "binary_sensor" => &["state_topic"],
        "event" => &["state_topic", "event_types"],
        other => panic!("unexpected component {other}"),
    }
}

/// The retained discovery documents of node `gaze` received after `mark`.
fn discovery_docs(ha: &Listener, mark: usize) -> Vec<(String, Value)> {
    let mut seen = std::collections::BTreeMap::new();
    for m in &ha.all()[mark..] {
        if m.topic.starts_with("homeassistant/") && m.topic.ends_with("/config") && !m.payload.is_empty() {
            seen.insert(m.topic.clone(), m.json());
        }
    }
    seen.into_iter().collect()
}

fn doc<'a>(docs: &'a [(String, Value)], component: &str, object: &str) -> &'a Value {
    let topic = format!("homeassistant/{component}/gaze/{object}/config");
    &docs.iter().find(|(t, _)| *t == topic).unwrap_or_else(|| panic!("no {topic}")).1
}

#[test]
fn home_assistant_discovers_the_device_and_drives_the_arm_through_it() {
    let Some(broker) = broker_or_skip("home_assistant_discovers_the_device_and_drives_the_arm_through_it", &[]) else {
        return;
    };
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], None);
    // A retained command (left on the broker by a careless client) would run again at
    // every reconnect: the daemon refuses it when it subscribes.
    ha.publish("gaze/gaze/button/explore/press", b"PRESS", true);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let g = Gaze::start(dir.path(), &config_toml(&models, &mqtt_section(&broker, "")), &[]);
    ha.wait("the retained command refused", 0, "gaze/gaze/event", LONG, |m| {
        m.json()["data"]["code"] == "retained_command"
    });
    assert_eq!(g.get("/api/v1/state")["motion"]["exploring"], false);
    ha.publish("gaze/gaze/button/explore/press", b"", true);

    ha.wait("availability online", 0, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    wait_for("23 discovery documents", LONG, || discovery_docs(&ha, 0).len() >= 23);
    let docs = discovery_docs(&ha, 0);
    eprintln!("FIGURE discovery entities: {}", docs.len());
    assert_eq!(docs.len(), 23, "{:?}", docs.iter().map(|(t, _)| t).collect::<Vec<_>>());
    let mut ids = BTreeSet::new();
    for (topic, d) in &docs {
        let parts: Vec<&str> = topic.split('/').collect();
        assert_eq!((parts.len(), parts[2], parts[4]), (5, "gaze", "config"), "{topic}");
        let component = parts[1];
        assert!(d.is_object(), "{topic} is not a JSON object");
        for k in required(component).iter().chain(&["unique_id", "name", "availability", "device"]) {
            assert!(d.get(*k).is_some_and(|v| !v.is_null()), "{topic} lacks {k}: {d}");
        }
        assert!(ids.insert(d["unique_id"].as_str().unwrap().to_string()), "{topic}: unique_id used twice");
        assert_eq!(d["availability"][0]["topic"], "gaze/gaze/availability", "{topic}");
        let dev = &d["device"];
        assert_eq!(dev["identifiers"], json!(["gaze_gaze"]), "{topic}");
        assert_eq!(dev["model"], "simulator");
        assert_eq!(dev["configuration_url"], format!("{}/", g.base));
        assert!(dev["name"].is_string() && dev["manufacturer"].is_string() && dev["sw_version"].is_string());
        for (k, v) in d.as_object().unwrap() {
            if k.ends_with("_topic") {
                assert!(v.as_str().is_some_and(|t| t.starts_with("gaze/gaze/")), "{topic}: {k} = {v}");
            }
        }
    }
    for component in ["text", "button", "switch", "image", "sensor", "binary_sensor"] {
        assert!(docs.iter().any(|(t, _)| t.contains(&format!("/{component}/"))), "no {component}");
    }
    // The state topic carries every sensor's value.
    let state = ha.wait("a state", 0, "gaze/gaze/state", LONG, |m| m.json()["model"] == "small").json();
    // Only what is known (an unknown is left out, never null: Home Assistant 2024.3 showed
    // a text sensor's null as "None"), and no "-0.0".
    for m in ha.since(0, "gaze/gaze/state") {
        let doc = m.json();
        assert!(doc.as_object().unwrap().values().all(|v| !v.is_null()), "a null in the state: {doc}");
        assert!(!m.text().contains("-0.0"), "-0.0 in the state: {doc}");
    }
    assert!(state.get("compute_ms").is_none(), "no look yet, no compute time: {state}");
    assert_eq!((state["arm_online"].clone(), state["camera_online"].clone()), (json!(true), json!(true)), "{state}");

    // Home: the arm goes from where the API put it to the home pose.
    let (s, b) = g.post("/api/v1/pose", json!({ "joints": [30.0, 10.0, -10.0, -10.0] }));
    assert_eq!(s, 200, "{b}");
    let home = doc(&docs, "button", "home");
    ha.publish(home["command_topic"].as_str().unwrap(), home["payload_press"].as_str().unwrap().as_bytes(), false);
    wait_for("the arm at home", LONG, || {
        let st = g.get("/api/v1/state");
        st["arm"]["commanded"] == json!([0.0, 0.0, 0.0, 0.0]) && st["arm"]["moving"] == false
    });

    // An instruction on the text entity: a look, the instruction as its state, a new
    // snapshot on the image topic.
    let looks_before = g.get("/api/v1/looks")["total"].as_u64().unwrap();
    let text = doc(&docs, "text", "instruction");
    let image_topic = doc(&docs, "image", "last_look")["image_topic"].as_str().unwrap().to_string();
    let mark = ha.mark();
    ha.publish(text["command_topic"].as_str().unwrap(), b"find the mug", false);
    let img = ha.wait("a snapshot of the look", mark, &image_topic, LONG, |m| m.payload.len() > 1000);
    assert!(img.payload.starts_with(&[0xFF, 0xD8]), "not a JPEG");
    // Retained: Home Assistant sees it after its own restart (a new subscriber gets it).
    let later = Listener::connect(broker.port, &[image_topic.as_str()], None);
    let kept = later.wait("the retained image", 0, &image_topic, LONG, |m| m.retain);
    assert_eq!(kept.payload, img.payload);
    ha.wait("the instruction as the text's state", mark, text["state_topic"].as_str().unwrap(), LONG, |m| {
        m.text() == "find the mug"
    });
    let looks = g.get("/api/v1/looks");
    assert_eq!(looks["total"].as_u64().unwrap(), looks_before + 1, "{looks}");
    assert_eq!(looks["looks"][0]["instruction"], "find the mug");
    let id = looks["looks"][0]["id"].as_u64().unwrap();
    assert_eq!(g.get_text(&format!("/api/v1/looks/{id}/snapshot.jpg")).0, 200);
    let done =
        ha.wait("look.done on the event topic", mark, "gaze/gaze/event", LONG, |m| m.json()["event"] == "look.done");
    assert_eq!(done.json()["data"]["instruction"], "find the mug");
    ha.wait("the look's compute time", mark, "gaze/gaze/state", LONG, |m| m.json()["compute_ms"].is_number());

    // The privacy switch: ON parks the arm and refuses looks; its state follows the
    // daemon's whichever way it was switched (here OFF through the API).
    let switch = doc(&docs, "switch", "privacy");
    let mark = ha.mark();
    ha.publish(switch["command_topic"].as_str().unwrap(), switch["payload_on"].as_str().unwrap().as_bytes(), false);
    ha.wait("privacy on in the state", mark, "gaze/gaze/state", LONG, |m| m.json()["privacy"] == true);
    ha.wait("privacy.changed on the event topic", mark, "gaze/gaze/event", LONG, |m| {
        m.json()["event"] == "privacy.changed" && m.json()["data"]["on"] == true
    });
    assert_eq!(g.get("/api/v1/privacy")["on"], true);
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the mug" }));
    assert_eq!(s, 423, "{b}");
    let mark = ha.mark();
    let (s, b) = g.post("/api/v1/privacy", json!({ "on": false }));
    assert_eq!(s, 200, "{b}");
    ha.wait("privacy off in the state", mark, "gaze/gaze/state", LONG, |m| m.json()["privacy"] == false);

    // Malformed commands: an error event each (a refused instruction: `operation.refused`,
    // as every interface's refusal is), no move, no look, no crash.
    std::thread::sleep(Duration::from_millis(300));
    let before = g.get("/api/v1/state")["arm"]["commanded"].clone();
    let looks_before = g.get("/api/v1/looks")["total"].clone();
    let mark = ha.mark();
    let bad: [(&str, &[u8]); 6] = [
        ("gaze/gaze/button/home/press", b"push it"),
        ("gaze/gaze/privacy/set", b"maybe"),
        ("gaze/gaze/joints/set", b"[90, 0, 0, 0]"),
        ("gaze/gaze/button/self_destruct/press", b"PRESS"),
        ("gaze/gaze/instruction/set", b"find the unicorn"),
        ("gaze/gaze/instruction/set", &[0xC3, 0x28]),
    ];
    for (topic, payload) in bad {
        ha.publish(topic, payload, false);
    }
    let refusal = |m: &Message| m.json()["event"] == "error" || m.json()["event"] == "operation.refused";
    wait_for("six error events", LONG, || ha.since(mark, "gaze/gaze/event").iter().filter(|m| refusal(m)).count() >= 6);
    let errors: Vec<Value> = ha.since(mark, "gaze/gaze/event").iter().map(Message::json).collect();
    let codes: Vec<&str> = errors.iter().filter_map(|e| e["data"]["code"].as_str()).collect();
    eprintln!("error events: {codes:?}");
    for code in ["malformed_payload", "unknown_topic", "unknown_concept"] {
        assert!(codes.contains(&code), "no {code} in {errors:?}");
    }
    assert!(
        errors.iter().all(|e| e["event"] == "error" || e["event"] == "operation.refused"),
        "something else happened: {errors:?}"
    );
    let refused = errors.iter().find(|e| e["event"] == "operation.refused").expect("the unicorn's refusal");
    assert_eq!(
        (&refused["data"]["operation"], &refused["data"]["via"], &refused["data"]["code"]),
        (&json!("look"), &json!("mqtt"), &json!("unknown_concept")),
        "{refused}"
    );
    assert_eq!(g.get("/api/v1/state")["arm"]["commanded"], before);
    assert_eq!(g.get("/api/v1/looks")["total"], looks_before);
    assert_eq!(g.get("/api/v1/healthz")["status"], "ok");
    assert!(g.get("/api/v1/jobs/999999").is_object(), "still serving");
}

/// The mean grey level of a JPEG (the privacy frame is dark: under 50).
fn mean_level(jpeg: &[u8]) -> f64 {
    let img = image::load_from_memory(jpeg).expect("a JPEG").to_rgb8();
    img.pixels().map(|p| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0).sum::<f64>()
        / (img.width() * img.height()) as f64
}

/// Privacy mode on (Home Assistant's switch): the retained last-look image becomes the
/// privacy frame, and no frame of the room is published while it is on — not at Home
/// Assistant's birth message either. Off: the last look's image again.
#[test]
fn privacy_mode_replaces_the_retained_image_and_no_real_frame_is_published_while_on() {
    let Some(broker) =
        broker_or_skip("privacy_mode_replaces_the_retained_image_and_no_real_frame_is_published_while_on", &[])
    else {
        return;
    };
    const IMAGE: &str = "gaze/gaze/last_look/image";
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], None);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let g = Gaze::start(dir.path(), &config_toml(&models, &mqtt_section(&broker, "live_interval_s = 0.2\n")), &[]);
    wait_for("discovery", LONG, || discovery_docs(&ha, 0).len() >= 23);
    let mark = ha.mark();
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the mug" }));
    assert_eq!(s, 200, "{b}");
    let real = ha.wait("the look's image", mark, IMAGE, LONG, |m| m.payload.len() > 1000).payload;
    assert!(mean_level(&real) > 50.0, "a frame of the room");

    let mark = ha.mark();
    ha.publish("gaze/gaze/privacy/set", b"ON", false);
    ha.wait("privacy on in the state", mark, "gaze/gaze/state", LONG, |m| m.json()["privacy"] == true);
    ha.wait("the privacy frame on the image topic", mark, IMAGE, LONG, |m| mean_level(&m.payload) < 50.0);
    // Home Assistant restarting later sees the privacy frame, not the room.
    let later = Listener::connect(broker.port, &[IMAGE], None);
    let kept = later.wait("the retained image", 0, IMAGE, LONG, |m| m.retain);
    assert!(mean_level(&kept.payload) < 50.0, "the retained image is the privacy frame");
    // A birth message while on: discovery again, and no real frame.
    let birth = ha.mark();
    ha.publish("homeassistant/status", b"online", false);
    wait_for("discovery again after HA's birth message", LONG, || discovery_docs(&ha, birth).len() >= 23);
    // The broker retains the image: a birth message republishes none (Home Assistant
    // would take it for a new picture). The instruction is the last thing announced, and
    // a live frame comes after it.
    ha.wait("the instruction after the birth message", birth, "gaze/gaze/instruction", LONG, |_| true);
    let after = ha.mark();
    ha.wait("a live image after the birth message", after, "gaze/gaze/live/image", LONG, |_| true);
    assert!(ha.since(birth, IMAGE).is_empty(), "the image republished at a birth message");
    std::thread::sleep(Duration::from_millis(500));
    for topic in [IMAGE, "gaze/gaze/live/image"] {
        let sent = ha.since(mark, topic);
        let wait_on = sent.iter().position(|m| mean_level(&m.payload) < 50.0).unwrap_or(sent.len());
        // The live image may show the room until the camera is covered; after the first
        // privacy frame nothing else.
        let real: Vec<f64> = sent[wait_on..].iter().map(|m| mean_level(&m.payload)).filter(|&l| l >= 50.0).collect();
        assert!(real.is_empty(), "{topic}: a frame of the room published while privacy mode is on: {real:?}");
        if topic == IMAGE {
            assert_eq!(wait_on, 0, "the last look's image republished after privacy mode went on");
        }
    }
    let id = g.get("/api/v1/looks")["looks"][0]["id"].as_u64().unwrap();
    assert_eq!(g.get_text(&format!("/api/v1/looks/{id}/snapshot.jpg")).0, 423, "the gallery withholds it too");

    let mark = ha.mark();
    let (s, b) = g.post("/api/v1/privacy", json!({ "on": false }));
    assert_eq!(s, 200, "{b}");
    let back = ha.wait("the last look's image again", mark, IMAGE, LONG, |m| mean_level(&m.payload) > 50.0);
    assert_eq!(back.payload, real, "the last look's own frame");
}

#[test]
fn the_device_comes_back_after_restarts_and_goes_offline_when_killed() {
    let Some(mut broker) = broker_or_skip("the_device_comes_back_after_restarts_and_goes_offline_when_killed", &[])
    else {
        return;
    };
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], None);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let mut g = Gaze::start(dir.path(), &config_toml(&models, &mqtt_section(&broker, "")), &[]);
    ha.wait("availability online", 0, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    wait_for("discovery", LONG, || discovery_docs(&ha, 0).len() >= 23);

    // Home Assistant restarts: its birth message brings the discovery documents again.
    let mark = ha.mark();
    ha.publish("homeassistant/status", b"online", false);
    wait_for("discovery again after HA's birth message", LONG, || discovery_docs(&ha, mark).len() >= 23);

    // The broker restarts and forgets every retained message: the daemon reconnects and
    // publishes availability, discovery and state again.
    broker.stop();
    std::thread::sleep(Duration::from_secs(2));
    let mark = ha.mark();
    broker.restart();
    let restarted = Instant::now();
    let online =
        ha.wait("online after the broker restart", mark, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    wait_for("discovery after the broker restart", LONG, || discovery_docs(&ha, mark).len() >= 23);
    eprintln!(
        "FIGURE reconnect: availability online {:.2} s after the broker came back (broker down 2 s, reconnect_max_s 2)",
        online.at.saturating_duration_since(restarted).as_secs_f64()
    );
    assert!(!ha.since(mark, "gaze/gaze/state").is_empty(), "no state after the restart");

    // kill -9: the broker publishes the last will.
    let mark = ha.mark();
    g.kill9();
    let off = ha.wait("the last will", mark, "gaze/gaze/availability", LONG, |m| m.text() == "offline");
    let later = Listener::connect(broker.port, &["gaze/gaze/availability"], None);
    let kept = later.wait("the retained will", 0, "gaze/gaze/availability", LONG, |m| m.retain);
    assert_eq!(kept.text(), "offline", "the will is retained, so Home Assistant sees it after its own restart");
    drop(off);

    // `gaze mqtt remove` clears the retained discovery documents.
    let cfg = dir.path().join("gaze.toml");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
        .arg("--config")
        .arg(&cfg)
        .args(["mqtt", "remove"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fresh = Listener::connect(broker.port, &["homeassistant/#"], None);
    std::thread::sleep(Duration::from_millis(500));
    assert!(discovery_docs(&fresh, 0).is_empty(), "retained discovery left: {:?}", discovery_docs(&fresh, 0));
}

#[test]
fn secrets_never_show_in_logs_state_metrics_or_errors() {
    const PASSWORD: &str = "mqtt-pa55-wordXYZ";
    const SECRET: &str = "hook-s3cret-ABCDEF";
    const TOKEN: &str = "api-t0ken-QWERTY12";
    let Some(broker) = broker_or_skip("secrets_never_show_in_logs_state_metrics_or_errors", &[("gaze", PASSWORD)])
    else {
        return;
    };
    let ha = Listener::connect(broker.port, &["#"], Some(("gaze", PASSWORD)));
    let receiver = Receiver::start(0, Box::new(|_| Some(500)));
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let extra = format!(
        "{}username = \"gaze\"\n\n[[webhooks]]\nurl = \"{}\"\nevents = [\"*\"]\nsecret = \"{SECRET}\"\nbackoff_initial_s = 0.05\nmax_attempts = 2\n",
        mqtt_section(&broker, ""),
        receiver.url("/api/webhook/hook-id")
    );
    let mut g = Gaze::start(
        dir.path(),
        &config_toml(&models, &extra),
        &[("GAZE_MQTT__PASSWORD", PASSWORD), ("GAZE_SERVER__TOKEN", TOKEN), ("RUST_LOG", "trace")],
    );
    ha.wait("online", 0, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    // Things that produce log lines, error bodies and events.
    let mut seen = String::new();
    for (path, body, token) in [
        ("/api/v1/look", json!({ "instruction": "" }), Some(TOKEN)),
        ("/api/v1/look", json!({ "instruction": "find the mug" }), Some("wrong-token-0000")),
        ("/api/v1/pb/reset", json!({}), None),
        ("/api/v1/pb/reset", json!({}), Some(TOKEN)),
        ("/api/v1/webhooks/nope/retry", json!({}), Some(TOKEN)),
    ] {
        seen.push_str(&g.post_with(path, body, token).1);
    }
    ha.publish("gaze/gaze/instruction/set", b"", false);
    ha.publish("gaze/gaze/nonsense/set", b"x", false);
    wait_for("the webhook to give up", LONG, || g.get("/api/v1/webhooks")["hooks"][0]["failed"].as_u64() >= Some(1));
    for path in [
        "/api/v1/state",
        "/api/v1/metrics",
        "/api/v1/webhooks",
        "/api/v1/healthz",
        "/api/v1/openapi.json",
        "/api/v1/nope",
    ] {
        seen.push_str(&g.get_text(path).1);
    }
    std::thread::sleep(Duration::from_millis(500));
    g.stop();
    let logs = g.output();
    let mqtt: String = ha.all().iter().map(|m| format!("{} {}\n", m.topic, m.text())).collect();
    // The logs tell of the failed commands and attempts (so there was something to leak).
    assert!(logs.contains("MQTT command on gaze/gaze/nonsense/set") && logs.contains("attempt 1"), "{logs}");
    assert!(receiver.received().len() >= 2, "the hook was called");
    let lines_with = |text: &str, s: &str| text.lines().filter(|l| l.contains(s)).collect::<Vec<_>>().join("\n");
    for secret in [PASSWORD, SECRET, TOKEN] {
        assert!(!logs.contains(secret), "a secret in the logs:\n{}", lines_with(&logs, secret));
        assert!(!seen.contains(secret), "a secret in a response:\n{}", lines_with(&seen, secret));
        assert!(!mqtt.contains(secret), "a secret on MQTT:\n{}", lines_with(&mqtt, secret));
    }
    // The path of a Home Assistant webhook is its secret.
    assert!(!seen.contains("hook-id"), "the webhook's path in a response:\n{}", lines_with(&seen, "hook-id"));
    assert!(!logs.contains("hook-id"), "the webhook's path in the logs:\n{}", lines_with(&logs, "hook-id"));
}

/// The retained last-look image is published once per look: not again at Home
/// Assistant's birth message or at a restart of gaze (the broker holds it, and Home
/// Assistant takes every image message for a new picture), only after a restart of a
/// broker that forgot it.
#[test]
fn the_last_look_image_is_published_once_per_look_not_at_every_connection() {
    let Some(mut broker) =
        broker_or_skip("the_last_look_image_is_published_once_per_look_not_at_every_connection", &[])
    else {
        return;
    };
    const IMAGE: &str = "gaze/gaze/last_look/image";
    const LIVE: &str = "gaze/gaze/live/image";
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], None);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let toml = config_toml(&models, &mqtt_section(&broker, "live_interval_s = 0.2\n"));
    let mut g = Gaze::start(dir.path(), &toml, &[]);
    wait_for("discovery", LONG, || discovery_docs(&ha, 0).len() >= 23);
    let mark = ha.mark();
    let (s, b) = g.post("/api/v1/look", json!({ "instruction": "find the mug" }));
    assert_eq!(s, 200, "{b}");
    let image = ha.wait("the look's image", mark, IMAGE, LONG, |m| m.payload.len() > 1000).payload;

    // Home Assistant restarts.
    let birth = ha.mark();
    ha.publish("homeassistant/status", b"online", false);
    ha.wait("the instruction after the birth message", birth, "gaze/gaze/instruction", LONG, |_| true);
    let after = ha.mark();
    ha.wait("a live image after it", after, LIVE, LONG, |_| true);
    assert!(ha.since(birth, IMAGE).is_empty(), "the image republished at a birth message");

    // gaze restarts: the broker holds the image, so it is not published again.
    g.stop();
    let restart = ha.mark();
    let g = Gaze::start(dir.path(), &toml, &[]);
    ha.wait("online again", restart, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    wait_for("the check of the retained image", LONG, || g.output().contains("the broker holds the last look's image"));
    let after = ha.mark();
    ha.wait("a live image after the check", after, LIVE, LONG, |_| true);
    assert!(ha.since(restart, IMAGE).is_empty(), "the image republished at a restart of gaze");

    // The broker restarts and forgets it: published again, the same bytes, once.
    broker.stop();
    let back = ha.mark();
    broker.restart();
    let again = ha.wait("the image after the broker restart", back, IMAGE, LONG, |_| true);
    assert_eq!(again.payload, image, "the last look's own image");
    let after = ha.mark();
    ha.wait("a live image after it", after, LIVE, LONG, |_| true);
    assert_eq!(ha.since(back, IMAGE).len(), 1, "the image published more than once after the broker restart");
}
