//! gaze against a real Home Assistant core: Home Assistant 2024.3.3 from the environment
//! `scripts/ha-venv.sh` makes (`make test-deps` runs it; `GAZE_HA_VENV` names another
//! one), a real Mosquitto and `gaze serve` (simulator). Everything is checked through Home
//! Assistant's own REST and WebSocket APIs.
//!
//! Home Assistant runs from a fresh configuration folder with a minimal
//! `configuration.yaml` (no `default_config`: nothing that reaches beyond the machine, no
//! cloud, no analytics sent, no discovery), is onboarded through
//! `POST /api/onboarding/users` and `/auth/token` only (the later onboarding steps would set
//! up integrations that reach the internet), and gets MQTT through the config-flow REST
//! API. It starts once for the whole scenario, which runs as one test in order: starting
//! Home Assistant takes most of the time.
//!
//! Without the environment the test fails, naming the script; without Mosquitto it says
//! SKIPPED (and fails on CI), as the other MQTT tests do.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::home_assistant_doc::{blocks, to_2024_3};
use crate::common::*;

const LONG: Duration = Duration::from_secs(90);
const WEBHOOK_ID: &str = "gaze-events-test";

/// The Home Assistant environment, or a failure that says how to make it.
fn venv() -> PathBuf {
    let dir = std::env::var_os("GAZE_HA_VENV").map(PathBuf::from).unwrap_or_else(|| {
        let cache = std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").expect("HOME")).join(".cache"));
        cache.join("gaze/ha-2024.3.3")
    });
    assert!(
        dir.join("bin/hass").is_file() && dir.join(".complete").is_file(),
        "no Home Assistant environment at {}: run `bash scripts/ha-venv.sh` (`make test-deps` does)",
        dir.display()
    );
    dir
}

/// A Home Assistant core as a child process.
struct Hass {
    venv: PathBuf,
    dir: PathBuf,
    port: u16,
    child: Option<Child>,
    log: Arc<Mutex<String>>,
    token: String,
    http: ureq::Agent,
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

impl Hass {
    fn new(venv: PathBuf, dir: &Path, port: u16) -> Hass {
        Hass {
            venv,
            dir: dir.to_path_buf(),
            port,
            child: None,
            log: Arc::default(),
            token: String::new(),
            http: agent(),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    /// Starts `hass` and waits until it runs (its API answers and its state is RUNNING).
    fn start(&mut self) -> Duration {
        let t0 = Instant::now();
        let mut child = Command::new(self.venv.join("bin/hass"))
            .arg("-c")
            .arg(&self.dir)
            .args(["--skip-pip", "--log-no-color"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("hass starts");
        collect_lines(child.stderr.take().unwrap(), self.log.clone());
        self.child = Some(child);
        let started = |h: &Hass| {
            if h.token.is_empty() {
                h.raw_get("/api/onboarding").0 == 200
            } else {
                h.get("/api/config").1["state"] == "RUNNING"
            }
        };
        let limit = Duration::from_secs(180);
        while !started(self) {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                panic!("hass exited ({status}) while starting:\n{}", self.log());
            }
            assert!(t0.elapsed() < limit, "hass did not start in {limit:?}:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(200));
        }
        t0.elapsed()
    }

    /// SIGTERM, and wait for the orderly stop.
    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
            let _ = c.wait();
        }
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    fn raw_get(&self, path: &str) -> (u16, Vec<u8>) {
        let mut req = self.http.get(&self.url(path));
        if !self.token.is_empty() {
            req = req.header("authorization", format!("Bearer {}", self.token));
        }
        match req.call() {
            Ok(mut r) => (r.status().as_u16(), r.body_mut().read_to_vec().unwrap_or_default()),
            Err(_) => (0, Vec::new()),
        }
    }

    fn get(&self, path: &str) -> (u16, Value) {
        let (s, b) = self.raw_get(path);
        (s, serde_json::from_slice(&b).unwrap_or(Value::Null))
    }

    fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let mut req = self.http.post(&self.url(path)).header("content-type", "application/json");
        if !self.token.is_empty() {
            req = req.header("authorization", format!("Bearer {}", self.token));
        }
        let mut r = req.send(body.to_string()).unwrap();
        let text = r.body_mut().read_to_string().unwrap_or_default();
        (r.status().as_u16(), serde_json::from_str(&text).unwrap_or(Value::Null))
    }

    /// The first user, and a token for it (the onboarding's first step only).
    fn onboard(&mut self) {
        let client_id = self.url("/");
        let (s, b) = self.post(
            "/api/onboarding/users",
            json!({ "client_id": client_id, "name": "Test", "username": "test", "password": "test-pass-1234", "language": "en" }),
        );
        assert_eq!(s, 200, "onboarding: {b}");
        let code = b["auth_code"].as_str().expect("an auth code").to_string();
        let form = form_urlencoded::Serializer::new(String::new())
            .append_pair("grant_type", "authorization_code")
            .append_pair("code", &code)
            .append_pair("client_id", &client_id)
            .finish();
        let mut r = self
            .http
            .post(&self.url("/auth/token"))
            .header("content-type", "application/x-www-form-urlencoded")
            .send(form)
            .unwrap();
        let v: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
        self.token = v["access_token"].as_str().unwrap_or_else(|| panic!("no access token: {v}")).to_string();
    }

    /// The MQTT integration for `broker_port`, through the config flow.
    fn add_mqtt(&self, broker_port: u16) {
        let (s, flow) = self.post("/api/config/config_entries/flow", json!({ "handler": "mqtt" }));
        assert_eq!(s, 200, "{flow}");
        let id = flow["flow_id"].as_str().unwrap();
        let (s, done) = self.post(
            &format!("/api/config/config_entries/flow/{id}"),
            json!({ "broker": "127.0.0.1", "port": broker_port }),
        );
        assert_eq!((s, done["type"].as_str()), (200, Some("create_entry")), "{done}");
    }

    fn state(&self, entity: &str) -> Option<Value> {
        let (s, v) = self.get(&format!("/api/states/{entity}"));
        (s == 200).then_some(v)
    }

    fn call(&self, service: &str, data: Value) {
        let (domain, name) = service.split_once('.').unwrap();
        let (s, b) = self.post(&format!("/api/services/{domain}/{name}"), data);
        assert_eq!(s, 200, "{service}: {b}");
    }

    /// One WebSocket command's result.
    fn ws(&self, command: Value) -> Value {
        let (mut ws, _) = tungstenite::connect(format!("ws://127.0.0.1:{}/api/websocket", self.port)).unwrap();
        let mut read = move |send: Option<Value>| -> Value {
            if let Some(v) = send {
                ws.send(tungstenite::Message::Text(v.to_string().into())).unwrap();
            }
            loop {
                if let tungstenite::Message::Text(t) = ws.read().unwrap() {
                    return serde_json::from_str(&t).unwrap();
                }
            }
        };
        assert_eq!(read(None)["type"], "auth_required");
        assert_eq!(read(Some(json!({ "type": "auth", "access_token": self.token })))["type"], "auth_ok");
        let mut cmd = command;
        cmd["id"] = json!(1);
        let mut v = read(Some(cmd));
        while !(v["id"] == 1 && v["type"] == "result") {
            v = read(None);
        }
        assert_eq!(v["success"], true, "{v}");
        v["result"].clone()
    }

    /// The persistent notifications, by id.
    fn notifications(&self) -> Vec<Value> {
        self.ws(json!({ "type": "persistent_notification/get" })).as_array().cloned().unwrap_or_default()
    }
}

impl Drop for Hass {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The docs' door automation as the suite runs it: the simulator's mug for the door, an
/// `input_boolean` for the door sensor, a persistent notification for the phone.
fn tested_door_automation() -> String {
    let door = blocks("yaml").into_iter().find(|b| b.contains("look at the door")).expect("the door automation");
    let door = door
        .replace("binary_sensor.front_door", "input_boolean.front_door")
        .replace("look at the door", "find the mug")
        .replace("notify.mobile_app_my_phone", "notify.persistent_notification")
        .replace("- alias: \"gaze: look at the door when it opens\"", "- id: gaze_door\n  alias: \"gaze: door\"");
    to_2024_3(&door)
}

fn write_config(dir: &Path, port: u16) {
    let webhook = format!(
        r#"- id: gaze_webhook
  alias: "gaze: webhook"
  mode: queued
  trigger:
    - platform: webhook
      webhook_id: {WEBHOOK_ID}
      allowed_methods:
        - POST
      local_only: true
  action:
    - service: persistent_notification.create
      data:
        notification_id: "{{{{ trigger.json.id }}}}"
        title: "{{{{ trigger.json.event }}}}"
        message: "{{{{ trigger.json.node }}}}"
"#
    );
    // Every event of the event entity as a persistent notification, so the test sees each
    // one (the entity's state shows only the latest).
    let events = r#"- id: gaze_events
  alias: "gaze: every event"
  mode: queued
  max: 100
  trigger:
    - platform: state
      entity_id: event.gaze_activity
  condition:
    - condition: template
      value_template: >-
        {{ trigger.from_state is not none and trigger.from_state.state != 'unavailable'
           and trigger.to_state.state not in ['unavailable', 'unknown'] }}
  action:
    - service: persistent_notification.create
      data:
        notification_id: "gaze-event-{{ trigger.to_state.state }}"
        title: "{{ trigger.to_state.attributes.event_type }}"
        message: "{{ trigger.to_state.attributes | tojson }}"
"#;
    std::fs::write(dir.join("automations.yaml"), format!("{webhook}{events}{}", tested_door_automation())).unwrap();
    // Only what the test needs: no default_config (cloud, analytics, zeroconf, …).
    std::fs::write(
        dir.join("configuration.yaml"),
        format!(
            r#"homeassistant:
  name: gaze test
  latitude: 0
  longitude: 0
  elevation: 0
  unit_system: metric
  time_zone: UTC
  currency: EUR
  country: DE
http:
  server_host: 127.0.0.1
  server_port: {port}
api:
config:
onboarding:
websocket_api:
webhook:
notify:
input_boolean:
  front_door:
    name: Front door
automation: !include automations.yaml
logger:
  default: warning
  logs:
    homeassistant.components.webhook: info
"#
        ),
    )
    .unwrap();
}

/// The entity ids the discovery documents name (`default_entity_id`).
fn published_ids(live: bool) -> Vec<String> {
    let mqtt = gaze::integrations::mqtt::MqttConfig {
        url: Some("mqtt://x".into()),
        node_id: Some("gaze".into()),
        live_interval_s: if live { 1.0 } else { 0.0 },
        ..Default::default()
    };
    let cfg = gaze::config::Config::default().settings();
    gaze::integrations::mqtt::discovery(&mqtt, &gaze::integrations::mqtt::DeviceInfo::of(&cfg, None))
        .into_iter()
        .map(|(_, d)| d["default_entity_id"].as_str().unwrap().to_string())
        .collect()
}

/// The events of `event.gaze_activity` of one type Home Assistant has seen (their
/// attributes), oldest first.
fn events(ha: &Hass, event_type: &str) -> Vec<Value> {
    let mut n: Vec<Value> = ha
        .notifications()
        .into_iter()
        .filter(|n| n["notification_id"].as_str().is_some_and(|i| i.starts_with("gaze-event-")))
        .filter(|n| n["title"] == event_type)
        .collect();
    n.sort_by_key(|n| n["notification_id"].as_str().unwrap().to_string());
    n.iter().map(|n| serde_json::from_str(n["message"].as_str().unwrap()).unwrap()).collect()
}

/// Waits until Home Assistant has handled what gaze published before `act` returns: `act`
/// makes gaze send a `pb.reset` event (after what it published), and Home Assistant's event
/// entity shows one more; Mosquitto keeps the order of one client's messages to one
/// subscriber.
fn barrier(ha: &Hass, what: &str, act: impl FnOnce()) {
    let before = events(ha, "pb.reset").len();
    act();
    wait_for(what, LONG, || events(ha, "pb.reset").len() > before);
}

#[test]
fn a_real_home_assistant_discovers_drives_and_hears_from_gaze() {
    let t0 = Instant::now();
    let venv = venv();
    let Some(broker) = broker_or_skip("a_real_home_assistant_discovers_drives_and_hears_from_gaze", &[]) else {
        return;
    };
    let root = tempfile::tempdir().unwrap();
    let ha_dir = root.path().join("ha");
    std::fs::create_dir_all(&ha_dir).unwrap();
    let port = free_port();
    write_config(&ha_dir, port);
    let mut ha = Hass::new(venv, &ha_dir, port);
    let first_start = ha.start();
    ha.onboard();
    ha.add_mqtt(broker.port);
    // Nothing set up that reaches beyond the machine (default_config's cloud and
    // discovery, the onboarding's weather, radio and TTS).
    let components = ha.get("/api/config").1["components"].clone();
    for outside in
        ["cloud", "met", "radio_browser", "google_translate", "zeroconf", "ssdp", "dhcp", "bluetooth", "mobile_app"]
    {
        assert!(!components.as_array().unwrap().iter().any(|c| c == outside), "{outside} is set up: {components}");
    }
    eprintln!("FIGURE Home Assistant 2024.3.3 first start: {:.1} s", first_start.as_secs_f64());

    // gaze, with the live camera and a webhook into Home Assistant's automation.
    let gaze_dir = root.path().join("gaze");
    std::fs::create_dir_all(&gaze_dir).unwrap();
    let models = models_dir(&gaze_dir);
    let toml = config_toml(
        &models,
        &format!(
            "[mqtt]\nurl = \"{}\"\nnode_id = \"gaze\"\nstate_interval_s = 0.2\nreconnect_max_s = 2.0\nlive_interval_s = 1.0\n\n\
             [[webhooks]]\nname = \"home-assistant\"\nurl = \"http://127.0.0.1:{port}/api/webhook/{WEBHOOK_ID}\"\n\
             events = [\"pb.reset\", \"operation.refused\"]\nbackoff_initial_s = 0.2\nbackoff_max_s = 1.0\nmax_attempts = 1000\n",
            broker.url()
        ),
    );
    let mut g = Gaze::start(&gaze_dir, &toml, &[]);
    let mqtt = Listener::connect(broker.port, &["gaze/#"], None);

    // 1. The docs' entity ids, on this release: every one in Home Assistant's registry,
    // one device, the categories and the joints disabled.
    let want = published_ids(true);
    let registry = || -> Vec<Value> {
        ha.ws(json!({ "type": "config/entity_registry/list" }))
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["platform"] == "mqtt")
            .cloned()
            .collect()
    };
    wait_for("every gaze entity in Home Assistant's registry", LONG, || registry().len() >= want.len());
    let entries = registry();
    let mut got: Vec<String> = entries.iter().map(|e| e["entity_id"].as_str().unwrap().to_string()).collect();
    got.sort();
    let mut wanted = want.clone();
    wanted.sort();
    assert_eq!(got, wanted, "the entity ids Home Assistant 2024.3.3 gave");
    let entry = |id: &str| entries.iter().find(|e| e["entity_id"] == id).unwrap().clone();
    for j in 1..=4 {
        let e = entry(&format!("sensor.gaze_j{j}"));
        assert_eq!(
            (e["entity_category"].as_str(), e["disabled_by"].as_str()),
            (Some("diagnostic"), Some("integration"))
        );
    }
    for id in ["sensor.gaze_pb_p1", "sensor.gaze_familiarity", "sensor.gaze_compute_time"] {
        assert_eq!(entry(id)["entity_category"], "diagnostic", "{id}");
    }
    for id in ["button.gaze_explore", "button.gaze_reset_pb"] {
        assert_eq!(entry(id)["entity_category"], "config", "{id}");
    }
    let devices: std::collections::BTreeSet<String> =
        entries.iter().map(|e| e["device_id"].as_str().unwrap().to_string()).collect();
    assert_eq!(devices.len(), 1, "one device");
    for id in ["text.gaze_instruction", "sensor.gaze_model", "switch.gaze_privacy", "camera.gaze_live"] {
        wait_for(&format!("{id} available"), LONG, || ha.state(id).is_some_and(|s| s["state"] != "unavailable"));
    }

    // 2. No "None": what is not known is unknown.
    let states = ha.get("/api/states").1;
    let ours: Vec<&Value> = states
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| want.contains(&s["entity_id"].as_str().unwrap().to_string()))
        .collect();
    for s in &ours {
        assert_ne!(s["state"], "None", "{s}");
    }
    assert_eq!(ha.state("sensor.gaze_model").unwrap()["state"], "small");
    assert_eq!(ha.state("sensor.gaze_compute_time").unwrap()["state"], "unknown", "no look yet");
    let room = ha.state("sensor.gaze_room").unwrap()["state"].as_str().unwrap().to_string();
    assert!(["unknown", "familiar", "unfamiliar"].contains(&room.as_str()), "the room: {room}");

    // 3. A look from text.set_value: the look, the image, the image through HA's proxy.
    let looks = g.get("/api/v1/looks")["total"].as_u64().unwrap();
    let image_before = ha.state("image.gaze_last_look").unwrap()["state"].clone();
    ha.call("text.set_value", json!({ "entity_id": "text.gaze_instruction", "value": "find the mug" }));
    wait_for("the look's image in Home Assistant", LONG, || {
        ha.state("image.gaze_last_look").is_some_and(|s| s["state"] != image_before && s["state"] != "unavailable")
    });
    let look = g.get("/api/v1/looks")["looks"][0].clone();
    assert_eq!(g.get("/api/v1/looks")["total"].as_u64().unwrap(), looks + 1);
    assert_eq!(look["instruction"], "find the mug");
    let (_, jpeg) = ha.raw_get("/api/image_proxy/image.gaze_last_look");
    let gaze_jpeg = {
        let mut r = agent().get(&format!("{}/api/v1/looks/{}/snapshot.jpg", g.base, look["id"])).call().unwrap();
        r.body_mut().read_to_vec().unwrap()
    };
    assert_eq!(jpeg, gaze_jpeg, "the last look's JPEG through Home Assistant's image proxy");
    wait_for("look.done on the event entity", LONG, || {
        events(&ha, "look.done").iter().any(|e| e["instruction"] == "find the mug")
    });
    wait_for("the compute time", LONG, || {
        ha.state("sensor.gaze_compute_time").is_some_and(|s| s["state"].as_str().unwrap().parse::<f64>().is_ok())
    });
    let compute = ha.state("sensor.gaze_compute_time").unwrap();
    assert_eq!(compute["attributes"]["unit_of_measurement"], "ms");

    // 4. A refusal, visible as an event in Home Assistant.
    ha.call("text.set_value", json!({ "entity_id": "text.gaze_instruction", "value": "find the unicorn" }));
    wait_for("the refusal on the event entity", LONG, || {
        events(&ha, "operation.refused").iter().any(|e| e["code"] == "unknown_concept")
    });
    let refused = events(&ha, "operation.refused").into_iter().find(|e| e["code"] == "unknown_concept").unwrap();
    assert_eq!((refused["operation"].as_str(), refused["via"].as_str()), (Some("look"), Some("mqtt")), "{refused}");
    assert_eq!(g.get("/api/v1/looks")["total"].as_u64().unwrap(), looks + 1, "no look");

    // 5. The image changes only on a new look: not at Home Assistant's birth message, not
    // when gaze restarts (the barrier: a PB reset's event, sent after anything else).
    let image = ha.state("image.gaze_last_look").unwrap()["state"].clone();
    let mark = mqtt.mark();
    mqtt.publish("homeassistant/status", b"online", false);
    mqtt.wait("discovery again", mark, "gaze/gaze/availability", LONG, |_| true);
    barrier(&ha, "the PB reset after the birth message", || {
        assert_eq!(g.post("/api/v1/pb/reset", json!({})).0, 200);
    });
    assert_eq!(ha.state("image.gaze_last_look").unwrap()["state"], image, "a birth message changed the image");
    g.stop();
    wait_for("gaze unavailable in Home Assistant", LONG, || {
        ha.state("text.gaze_instruction").is_some_and(|s| s["state"] == "unavailable")
    });
    let mut g = Gaze::start(&gaze_dir, &toml, &[]);
    wait_for("gaze's check of the retained image", LONG, || {
        g.output().contains("the broker holds the last look's image")
    });
    barrier(&ha, "the PB reset after gaze's restart", || {
        assert_eq!(g.post("/api/v1/pb/reset", json!({})).0, 200);
    });
    assert_eq!(ha.state("image.gaze_last_look").unwrap()["state"], image, "a restart of gaze changed the image");

    // The live camera's state does not change with its frames (an image's would, at
    // every frame: a logbook row each).
    let live = ha.state("camera.gaze_live").unwrap();
    assert_eq!(live["state"], "idle", "{live}");

    // 6. The privacy switch both ways.
    ha.call("switch.turn_on", json!({ "entity_id": "switch.gaze_privacy" }));
    wait_for("privacy on in gaze", LONG, || g.get("/api/v1/privacy")["on"] == true);
    wait_for("the switch on", LONG, || ha.state("switch.gaze_privacy").is_some_and(|s| s["state"] == "on"));
    // 7. The docs' door automation: a refused look (privacy mode) is said, not shown.
    ha.call("input_boolean.turn_on", json!({ "entity_id": "input_boolean.front_door" }));
    wait_for("the door automation's refusal notice", LONG, || {
        ha.notifications().iter().any(|n| n["message"].as_str().is_some_and(|m| m.contains("gaze did not look")))
    });
    let notice =
        ha.notifications().into_iter().find(|n| n["message"].as_str().unwrap().contains("did not look")).unwrap();
    assert!(notice["message"].as_str().unwrap().to_lowercase().contains("privacy"), "{notice}");
    ha.call("switch.turn_off", json!({ "entity_id": "switch.gaze_privacy" }));
    wait_for("privacy off in gaze", LONG, || g.get("/api/v1/privacy")["on"] == false);
    wait_for("the switch off", LONG, || ha.state("switch.gaze_privacy").is_some_and(|s| s["state"] == "off"));
    let looks = g.get("/api/v1/looks")["total"].as_u64().unwrap();
    ha.call("input_boolean.turn_off", json!({ "entity_id": "input_boolean.front_door" }));
    ha.call("input_boolean.turn_on", json!({ "entity_id": "input_boolean.front_door" }));
    wait_for("the door automation's picture notice", LONG, || {
        ha.notifications().iter().any(|n| n["message"] == "The front door opened.")
    });
    assert_eq!(g.get("/api/v1/looks")["total"].as_u64().unwrap(), looks + 1, "the automation's look");

    let later = ha.state("camera.gaze_live").unwrap();
    assert_eq!(later["last_changed"], live["last_changed"], "the Live camera's state changed: {later}");

    // 8. Webhooks into an automation, across a restart of Home Assistant and a kill -9
    // of gaze: an event while Home Assistant is down waits in gaze's outbox, survives the
    // kill, and arrives once both are back. (gaze starts after Home Assistant runs: an
    // attempt while Home Assistant starts may meet its unregistered-webhook window, which
    // answers 200 and drops the event; docs/home-assistant.md says so.)
    let hook = |g: &Gaze| g.get("/api/v1/webhooks")["hooks"][0].clone();
    wait_for("the webhook events so far delivered", LONG, || hook(&g)["pending"] == 0);
    assert!(ha.notifications().iter().any(|n| n["title"] == "pb.reset"), "no pb.reset webhook event");
    assert!(ha.notifications().iter().any(|n| n["title"] == "operation.refused"), "no refusal webhook event");
    ha.stop();
    assert_eq!(g.post("/api/v1/pb/reset", json!({})).0, 200);
    wait_for("the event pending while Home Assistant is down", LONG, || {
        hook(&g)["pending"] == 1 && hook(&g)["failed_attempts"].as_u64() > Some(0)
    });
    let id = hook(&g)["pending_events"][0]["id"].as_str().unwrap().to_string();
    g.kill9();
    let restart = ha.start();
    eprintln!("FIGURE Home Assistant 2024.3.3 restart: {:.1} s", restart.as_secs_f64());
    let g = Gaze::start(&gaze_dir, &toml, &[]);
    wait_for("the pending event delivered", LONG, || hook(&g)["pending"] == 0);
    assert_eq!(hook(&g)["failed"], 0, "dead letters: {}", hook(&g));
    wait_for("the event in Home Assistant's automation", LONG, || {
        ha.notifications().iter().any(|n| n["notification_id"] == id.as_str())
    });
    // Home Assistant took every document, state and event as sent: no warning or error
    // of its MQTT integration, its templates or its automations.
    let log = ha.log();
    assert!(log.contains("Skipping pip installation"), "Home Assistant's log is not captured: {log}");
    let problems: Vec<&str> = log
        .lines()
        .filter(|l| l.contains(" WARNING ") || l.contains(" ERROR "))
        .filter(|l| ["mqtt", "template", "automation", "Invalid config"].iter().any(|w| l.contains(w)))
        .collect();
    assert!(problems.is_empty(), "Home Assistant complained:\n{}", problems.join("\n"));
    drop(g);
    eprintln!("FIGURE the real Home Assistant scenario: {:.1} s", t0.elapsed().as_secs_f64());
}

/// The docs' YAML, with the 2024.3 spelling of the footnote, passes Home Assistant's own
/// configuration check.
#[test]
fn the_docs_yaml_passes_home_assistants_check_config() {
    let venv = venv();
    let dir = tempfile::tempdir().unwrap();
    let yamls = blocks("yaml");
    let pick = |needle: &str| yamls.iter().filter(|b| b.contains(needle)).cloned().collect::<Vec<_>>();
    let secrets = pick("gaze_bearer:").concat();
    let rest = pick("rest_command:").concat();
    let automations: String = pick("- alias:").iter().map(|a| to_2024_3(a)).collect();
    assert!(automations.matches("- alias:").count() >= 3, "the docs' three automations");
    std::fs::write(dir.path().join("secrets.yaml"), secrets).unwrap();
    std::fs::write(dir.path().join("automations.yaml"), &automations).unwrap();
    std::fs::write(
        dir.path().join("configuration.yaml"),
        format!(
            "homeassistant:\n  name: check\n  time_zone: UTC\n  country: DE\nwebhook:\ninput_button:\n  look_at_desk:\n\
             automation: !include automations.yaml\n{rest}"
        ),
    )
    .unwrap();
    let out =
        Command::new(venv.join("bin/hass")).args(["--script", "check_config", "-c"]).arg(dir.path()).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    // check_config exits 0 even when it disables an automation: its log says so.
    let bad = ["ERROR", "Invalid config", "Failed config", "could not be validated"];
    assert!(out.status.success() && !bad.iter().any(|b| text.contains(b)), "{text}\n{automations}");
    assert!(text.contains("Testing configuration"), "{text}");
}
