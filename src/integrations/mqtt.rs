//! Home Assistant over MQTT: discovery documents for one device (text, buttons, images,
//! sensors, binary sensors), its state on retained topics, commands from Home Assistant.
//!
//! Two tasks: the client's event loop (connects, reconnects with a capped, jittered
//! backoff, hands every incoming packet over a channel) and the handler (publishes and
//! executes). Publishing never waits (`try_publish`): a full request queue drops a state
//! update, never holds anything up. A command calls the operations layer ([`execute`]:
//! `service::ops::instruct` without waiting, `pose`, `explore`, `stop`, `reset_pb`,
//! `set_privacy`): the same validation, queue, limits and refusals as over HTTP. A refused
//! command is an `operation.refused` event (with its code and what to do) on
//! `gaze/<node>/event`, as every event is; a malformed payload or a command on an unknown
//! topic, which never reaches an operation, is logged and published as an `error` event.
//!
//! Topics (`<base>` = `gaze/<node_id>`): `<base>/availability` (`online`, and the last
//! will `offline`), `<base>/state` (JSON), `<base>/instruction` and
//! `<base>/instruction/set`, `<base>/button/<home|stop|explore|reset_pb>/press`,
//! `<base>/last_look/image` (JPEG), `<base>/live/image`, `<base>/event`, `<base>/sync` (a
//! marker the daemon sends itself after connecting, see [`ImageCheck`]); discovery under
//! `<discovery_prefix>/<component>/<node_id>/<object>/config`.
//!
//! Home Assistant sees a new picture in every message on the image topic, so the retained
//! last-look image is published on a look, as privacy mode goes on or off, and after a
//! connection only when the broker does not hold it already: not at a birth message, not
//! at a restart of gaze.
//!
//! Privacy mode: as it goes on, the retained `<base>/last_look/image` becomes the privacy
//! frame; while it is on no frame of the room is published (not a look's, not at a
//! (re)connect or Home Assistant's birth message, and `<base>/live/image` is the privacy
//! frame). As it goes off the last look's image is published again.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rand::Rng;
use rumqttc::{AsyncClient, Event as MqttEvent, LastWill, MqttOptions, Packet, QoS, Transport};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::Secret;
use crate::arm::ArmKind;
use crate::service::events::Event;
use crate::service::ops::{self, Via};
use crate::service::{Core, ServiceError, Settings};

/// `[mqtt]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MqttConfig {
    /// The broker, `mqtt://host[:1883]` or `mqtts://host[:8883]`; MQTT is off without it.
    pub url: Option<String>,
    pub username: Option<String>,
    /// Better set with `GAZE_MQTT__PASSWORD` than in a file.
    pub password: Option<Secret>,
    /// Default `gaze-<node_id>`.
    pub client_id: Option<String>,
    /// This daemon's name in the topics (`gaze/<node_id>`) and in Home Assistant; letters,
    /// digits, `_` and `-`. Default: the host name (the container image sets `gaze`: a
    /// container's host name is its id, new at every re-creation). When it changes, the
    /// daemon clears what the old node left on the broker (see [`NODE_RECORD`]).
    pub node_id: Option<String>,
    /// Home Assistant's discovery prefix.
    pub discovery_prefix: String,
    /// Publish the discovery documents (true), or clear them (false: the entities leave
    /// Home Assistant; `gaze mqtt remove` does the same once).
    pub discovery: bool,
    /// PEM file of the CA that signed the broker's certificate (`mqtts://` with a
    /// private CA); without it the public web roots are trusted.
    pub ca_file: Option<PathBuf>,
    /// MQTT keep-alive, seconds.
    pub keep_alive_s: f64,
    /// Longest wait between two connection attempts, seconds (from 0.5 s, doubling, with
    /// jitter).
    pub reconnect_max_s: f64,
    /// How often the state topic is refreshed at most, seconds.
    pub state_interval_s: f64,
    /// Publish the camera's latest frame on `<base>/live/image` this often, seconds; 0:
    /// no "Live" entity. Keep it low: every frame is a message of tens of kilobytes.
    pub live_interval_s: f64,
    /// The pose of the Home button, joints 1–4, degrees.
    pub home_joints: [f64; 4],
    /// How long the Explore button explores, seconds.
    pub explore_s: f64,
}

impl Default for MqttConfig {
    fn default() -> Self {
        MqttConfig {
            url: None,
            username: None,
            password: None,
            client_id: None,
            node_id: None,
            discovery_prefix: "homeassistant".into(),
            discovery: true,
            ca_file: None,
            keep_alive_s: 30.0,
            reconnect_max_s: 10.0,
            state_interval_s: 1.0,
            live_interval_s: 0.0,
            home_joints: [0.0; 4],
            explore_s: 60.0,
        }
    }
}

/// Where the broker is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Broker {
    pub host: String,
    pub port: u16,
    pub tls: bool,
}

/// Whether a name may stand in a topic level and in Home Assistant's node id.
fn is_node_id(s: &str) -> bool {
    !s.is_empty() && s.len() <= 64 && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl MqttConfig {
    pub fn enabled(&self) -> bool {
        self.url.is_some()
    }

    /// The node id: the configured one, else the host name made fit for a topic.
    pub fn node(&self) -> String {
        self.node_id.clone().unwrap_or_else(|| {
            let h: String = super::host_name()
                .to_lowercase()
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
                .collect();
            if is_node_id(&h) {
                h
            } else {
                "gaze".into()
            }
        })
    }

    /// `mqtt.url` taken apart.
    pub fn broker(&self) -> Result<Option<Broker>, String> {
        let Some(raw) = &self.url else { return Ok(None) };
        let u = url::Url::parse(raw).map_err(|e| match e {
            url::ParseError::EmptyHost => format!("mqtt.url \"{raw}\" has no host; use mqtt://host:1883"),
            e => format!("mqtt.url \"{raw}\" is not a URL ({e}); use mqtt://host:1883 or mqtts://host:8883"),
        })?;
        let tls = match u.scheme() {
            "mqtt" | "tcp" => false,
            "mqtts" | "ssl" => true,
            other => return Err(format!("mqtt.url must start with mqtt:// or mqtts://, not {other}://")),
        };
        let host = u.host_str().unwrap_or("").trim_matches(['[', ']']).to_string();
        if host.is_empty() {
            return Err(format!("mqtt.url \"{raw}\" has no host; use mqtt://host:1883"));
        }
        if !u.username().is_empty() || u.password().is_some() {
            return Err("mqtt.url must not carry a user name or password: set mqtt.username, and mqtt.password \
                 (or GAZE_MQTT__PASSWORD)"
                .into());
        }
        if !matches!(u.path(), "" | "/") || u.query().is_some() {
            return Err(format!("mqtt.url \"{raw}\" must be just mqtt://host:port, without a path or query"));
        }
        Ok(Some(Broker { host, port: u.port().unwrap_or(if tls { 8883 } else { 1883 }), tls }))
    }

    pub fn validate(&self) -> Result<(), String> {
        let Some(broker) = self.broker()? else { return Ok(()) };
        if let Some(n) = &self.node_id {
            if !is_node_id(n) {
                return Err(format!("mqtt.node_id \"{n}\" must be 1–64 letters, digits, '_' or '-'"));
            }
        }
        if let Some(c) = &self.client_id {
            if c.is_empty() || c.len() > 128 {
                return Err("mqtt.client_id must be 1–128 characters".into());
            }
        }
        let p = &self.discovery_prefix;
        if p.is_empty() || p.contains(['+', '#']) || p.starts_with('/') || p.ends_with('/') {
            return Err(format!("mqtt.discovery_prefix \"{p}\" must be a topic without wildcards, e.g. homeassistant"));
        }
        if self.password.is_some() && self.username.is_none() {
            return Err("mqtt.password is set without mqtt.username".into());
        }
        if let Some(ca) = &self.ca_file {
            if !broker.tls {
                return Err("mqtt.ca_file is for mqtts:// brokers; mqtt.url is mqtt://".into());
            }
            if !ca.is_file() {
                return Err(format!("mqtt.ca_file {} does not exist", ca.display()));
            }
        }
        for (name, v, lo, hi) in [
            ("mqtt.keep_alive_s", self.keep_alive_s, 5.0, 3600.0),
            ("mqtt.reconnect_max_s", self.reconnect_max_s, 0.5, 3600.0),
            ("mqtt.state_interval_s", self.state_interval_s, 0.1, 3600.0),
            ("mqtt.explore_s", self.explore_s, 1.0, 86_400.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(format!("{name} {v} must be within {lo}–{hi}"));
            }
        }
        let live = self.live_interval_s;
        if !(live.is_finite() && (live == 0.0 || (0.2..=3600.0).contains(&live))) {
            return Err(format!("mqtt.live_interval_s {live} must be 0 (off) or within 0.2–3600"));
        }
        Ok(())
    }

    /// The topics of this node.
    pub fn topics(&self) -> Topics {
        Topics::new(&self.node(), &self.discovery_prefix)
    }
}

/// Every topic gaze publishes or listens on.
#[derive(Debug, Clone, PartialEq)]
pub struct Topics {
    pub node: String,
    pub prefix: String,
    pub base: String,
    pub availability: String,
    pub state: String,
    pub instruction: String,
    pub instruction_set: String,
    /// Privacy mode's switch: `ON` / `OFF`.
    pub privacy_set: String,
    pub last_look_image: String,
    pub live_image: String,
    pub event: String,
    /// A marker the daemon sends itself after connecting (see `ImageCheck`).
    pub sync: String,
    /// Home Assistant's birth and will messages.
    pub ha_status: String,
}

/// The buttons, by the object id in their topic.
pub const BUTTONS: [&str; 4] = ["home", "stop", "explore", "reset_pb"];

impl Topics {
    pub fn new(node: &str, prefix: &str) -> Topics {
        let base = format!("gaze/{node}");
        Topics {
            node: node.into(),
            prefix: prefix.into(),
            availability: format!("{base}/availability"),
            state: format!("{base}/state"),
            instruction: format!("{base}/instruction"),
            instruction_set: format!("{base}/instruction/set"),
            privacy_set: format!("{base}/privacy/set"),
            last_look_image: format!("{base}/last_look/image"),
            live_image: format!("{base}/live/image"),
            event: format!("{base}/event"),
            sync: format!("{base}/sync"),
            ha_status: format!("{prefix}/status"),
            base,
        }
    }

    pub fn button(&self, name: &str) -> String {
        format!("{}/button/{name}/press", self.base)
    }

    pub fn discovery(&self, component: &str, object: &str) -> String {
        format!("{}/{component}/{}/{object}/config", self.prefix, self.node)
    }

    /// What the daemon subscribes to.
    pub fn subscriptions(&self) -> Vec<String> {
        vec![format!("{}/+/set", self.base), format!("{}/button/+/press", self.base), self.ha_status.clone()]
    }
}

/// What the device block says about this daemon.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    pub model: String,
    pub manufacturer: String,
    pub sw_version: String,
    /// The control page.
    pub configuration_url: Option<String>,
    /// Longest instruction (the text entity's `max`).
    pub max_instruction: usize,
}

impl DeviceInfo {
    pub fn of(cfg: &Settings, configuration_url: Option<String>) -> DeviceInfo {
        let (model, manufacturer) = match cfg.arm.kind {
            ArmKind::Sim => ("simulator", "gaze"),
            ArmKind::Mycobot => ("MyCobot 280", "Elephant Robotics"),
        };
        DeviceInfo {
            model: model.into(),
            manufacturer: manufacturer.into(),
            sw_version: env!("CARGO_PKG_VERSION").into(),
            configuration_url,
            max_instruction: cfg.service.max_instruction_chars.min(255),
        }
    }
}

/// Lower case, anything but letters and digits as `_`: how Home Assistant makes entity ids.
fn slug(s: &str) -> String {
    let mut out = String::new();
    for c in s.to_lowercase().chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c);
        } else if !out.ends_with('_') {
            out.push('_');
        }
    }
    out.trim_matches('_').to_string()
}

/// The device's name in Home Assistant: `gaze`, or `gaze <node>` for another node id.
pub fn device_name(node: &str) -> String {
    if node == "gaze" {
        "gaze".into()
    } else {
        format!("gaze {node}")
    }
}

/// The entity id Home Assistant gives an entity of this device (`text.gaze_instruction`).
pub fn entity_id(node: &str, component: &str, object: &str) -> String {
    format!("{component}.{}_{object}", slug(&device_name(node)))
}

/// Every discovery document: (topic, document). `with_live` adds the "Live" image.
pub fn discovery(cfg: &MqttConfig, dev: &DeviceInfo) -> Vec<(String, Value)> {
    let t = cfg.topics();
    let node = t.node.clone();
    let mut device = json!({
        "identifiers": [format!("gaze_{node}")],
        "name": device_name(&node),
        "model": dev.model,
        "manufacturer": dev.manufacturer,
        "sw_version": dev.sw_version,
    });
    if let Some(u) = &dev.configuration_url {
        device["configuration_url"] = json!(u);
    }
    // The state document carries only what is known (`state_json`); a key that is not
    // there renders as Home Assistant's unknown: "None" for a numeric sensor, "unknown"
    // for a text one (whose "None" would be shown as the word).
    let numeric = |key: &str| {
        json!({
            "state_topic": t.state,
            "value_template": format!("{{{{ value_json.{key} if value_json.{key} is defined else 'None' }}}}"),
        })
    };
    let text_state = |key: &str| {
        json!({
            "state_topic": t.state,
            "value_template": format!("{{{{ value_json.{key} if value_json.{key} is defined else 'unknown' }}}}"),
        })
    };
    let binary = |key: &str| {
        json!({
            "state_topic": t.state,
            "value_template": format!("{{{{ 'ON' if value_json.{key} else 'OFF' }}}}"),
        })
    };
    let mut entities: Vec<(&str, String, &str, Value)> = vec![(
        "text",
        "instruction".into(),
        "Instruction",
        json!({
            "command_topic": t.instruction_set,
            "state_topic": t.instruction,
            "min": 1,
            "max": dev.max_instruction,
            "mode": "text",
            "icon": "mdi:eye",
        }),
    )];
    for (b, name, icon) in [
        ("home", "Home", "mdi:home"),
        ("stop", "Stop", "mdi:stop"),
        ("explore", "Explore", "mdi:compass"),
        ("reset_pb", "Reset PB", "mdi:restore"),
    ] {
        let mut doc = json!({ "command_topic": t.button(b), "payload_press": "PRESS", "icon": icon });
        if matches!(b, "explore" | "reset_pb") {
            // They tune the model rather than point the camera.
            doc["entity_category"] = json!("config");
        }
        entities.push(("button", b.into(), name, doc));
    }
    entities.push((
        "switch",
        "privacy".into(),
        "Privacy",
        json!({
            "command_topic": t.privacy_set,
            "state_topic": t.state,
            "value_template": "{{ 'ON' if value_json.privacy else 'OFF' }}",
            "payload_on": "ON",
            "payload_off": "OFF",
            "state_on": "ON",
            "state_off": "OFF",
            "icon": "mdi:eye-off",
        }),
    ));
    entities.push((
        "image",
        "last_look".into(),
        "Last look",
        json!({ "image_topic": t.last_look_image, "content_type": "image/jpeg" }),
    ));
    if cfg.live_interval_s > 0.0 {
        // A camera entity, not an image: an image's state is the time of its last
        // picture, so every frame would be a state change (a logbook row, a recorder row);
        // a camera's state stays "idle".
        entities.push(("camera", "live".into(), "Live", json!({ "topic": t.live_image, "icon": "mdi:cctv" })));
    }
    for j in 1..=4 {
        // Diagnostic and disabled by default: the arm's pose is rarely what an automation
        // wants, and the values have a dead-band (`JointBand`) so an idle arm's jitter
        // writes no rows.
        let mut s = numeric(&format!("j{j}"));
        s["unit_of_measurement"] = json!("°");
        s["state_class"] = json!("measurement");
        s["suggested_display_precision"] = json!(1);
        s["icon"] = json!("mdi:axis-arrow");
        s["entity_category"] = json!("diagnostic");
        s["enabled_by_default"] = json!(false);
        entities.push(("sensor", format!("j{j}"), ["J1", "J2", "J3", "J4"][j - 1], s));
    }
    for (k, name) in [("p1", "PB p1"), ("p2", "PB p2")] {
        let mut s = numeric(k);
        s["state_class"] = json!("measurement");
        s["icon"] = json!("mdi:vector-point");
        s["entity_category"] = json!("diagnostic");
        entities.push(("sensor", format!("pb_{k}"), name, s));
    }
    let mut model = text_state("model");
    model["icon"] = json!("mdi:brain");
    entities.push(("sensor", "model".into(), "Model", model));
    let mut fill = numeric("buffer_fill");
    fill["unit_of_measurement"] = json!("%");
    fill["state_class"] = json!("measurement");
    fill["entity_category"] = json!("diagnostic");
    entities.push(("sensor", "buffer_fill".into(), "Buffer fill", fill));
    // Milliseconds without the duration class: with it Home Assistant 2024.3 showed
    // 13 ms as "0.013".
    let mut compute = numeric("compute_ms");
    compute["unit_of_measurement"] = json!("ms");
    compute["state_class"] = json!("measurement");
    compute["suggested_display_precision"] = json!(1);
    compute["icon"] = json!("mdi:timer-outline");
    compute["entity_category"] = json!("diagnostic");
    entities.push(("sensor", "compute_time".into(), "Compute time", compute));
    let mut fam = numeric("familiarity");
    fam["state_class"] = json!("measurement");
    fam["icon"] = json!("mdi:home-search");
    fam["entity_category"] = json!("diagnostic");
    entities.push(("sensor", "familiarity".into(), "Familiarity", fam));
    // "familiar" or "unfamiliar" (unknown until the first PB update); the trained state p
    // settled nearest is an attribute, not the state.
    let mut room = text_state("room");
    room["icon"] = json!("mdi:floor-plan");
    room["json_attributes_topic"] = json!(t.state);
    room["json_attributes_template"] =
        json!("{{ {'nearest_trained_state': value_json.get('room_nearest')} | tojson }}");
    entities.push(("sensor", "room".into(), "Room", room));
    for (k, name, class) in [
        ("moving", "Moving", "moving"),
        ("arm_online", "Arm online", "connectivity"),
        ("camera_online", "Camera online", "connectivity"),
        ("training", "Training", "running"),
    ] {
        let mut b = binary(k);
        b["device_class"] = json!(class);
        if class == "connectivity" {
            b["entity_category"] = json!("diagnostic");
        }
        entities.push(("binary_sensor", k.into(), name, b));
    }
    // Every event on the event topic, refusals among them (`operation.refused`, with its
    // code and message as attributes), as one Home Assistant event entity.
    let mut types: Vec<&str> = super::EVENT_NAMES.to_vec();
    types.push("error");
    entities.push((
        "event",
        "activity".into(),
        "Activity",
        json!({
            "state_topic": t.event,
            "event_types": types,
            "value_template": "{{ {'event_type': value_json.event, 'code': value_json.data.get('code'), \
                               'message': value_json.data.get('message'), 'operation': value_json.data.get('operation'), \
                               'via': value_json.data.get('via'), 'instruction': value_json.data.get('instruction'), \
                               'query': value_json.data.get('query'), 'text': value_json.data.get('text'), \
                               'at': value_json.data.get('at'), 'frame': value_json.data.get('frame')} \
                               | tojson }}",
            "icon": "mdi:bell-ring",
        }),
    ));
    entities
        .into_iter()
        .map(|(component, object, name, mut doc)| {
            doc["name"] = json!(name);
            doc["unique_id"] = json!(format!("gaze_{node}_{object}"));
            // The names slug to the documented entity ids (`entity_id`) on every release
            // (Home Assistant makes the id from the device's and the entity's names);
            // `default_entity_id` says the same to 2025.10 and later, which prefer it.
            doc["default_entity_id"] = json!(entity_id(&node, component, &object));
            doc["availability"] = json!([{
                "topic": t.availability,
                "payload_available": "online",
                "payload_not_available": "offline",
            }]);
            doc["device"] = device.clone();
            doc["origin"] = json!({ "name": "gaze", "sw_version": dev.sw_version });
            (t.discovery(component, &object), doc)
        })
        .collect()
}

/// Discovery documents earlier versions published that this one does not: cleared at
/// every connection, and by `gaze mqtt remove` (the "Live" view was an image entity).
const LEGACY_DISCOVERY: [(&str, &str); 1] = [("image", "live")];

/// Every discovery topic gaze may have published (the "Live" camera and the documents of
/// earlier versions included).
pub fn all_discovery_topics(cfg: &MqttConfig) -> Vec<String> {
    let mut with_live = cfg.clone();
    with_live.live_interval_s = 1.0;
    let dev = DeviceInfo {
        model: String::new(),
        manufacturer: String::new(),
        sw_version: String::new(),
        configuration_url: None,
        max_instruction: 1,
    };
    let t = cfg.topics();
    let mut topics: Vec<String> = discovery(&with_live, &dev).into_iter().map(|(t, _)| t).collect();
    topics.extend(LEGACY_DISCOVERY.iter().map(|(c, o)| t.discovery(c, o)));
    topics
}

/// A command from Home Assistant, parsed.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    Look(String),
    /// Privacy mode on or off.
    Privacy(bool),
    Button(&'static str),
    /// Home Assistant (re)started: discovery again.
    HaOnline,
    /// Home Assistant's will (it went away): nothing to do.
    Ignore,
}

/// A command that cannot be run: an error event's code and message.
#[derive(Debug, Clone, PartialEq)]
pub struct Refused {
    pub code: &'static str,
    pub message: String,
}

fn refused(code: &'static str, message: impl Into<String>) -> Refused {
    Refused { code, message: message.into() }
}

/// Largest command payload read.
const MAX_COMMAND_BYTES: usize = 16 * 1024;

/// What a message on a subscribed topic asks for.
pub fn parse_command(t: &Topics, topic: &str, payload: &[u8], retained: bool) -> Result<Command, Refused> {
    if topic == t.ha_status {
        return Ok(if payload == b"online" { Command::HaOnline } else { Command::Ignore });
    }
    if retained {
        // A retained command would run again at every reconnect.
        return Err(refused(
            "retained_command",
            format!("ignored a retained message on {topic}: commands must be sent without the retain flag"),
        ));
    }
    if payload.len() > MAX_COMMAND_BYTES {
        return Err(refused("payload_too_large", format!("the payload on {topic} is over {MAX_COMMAND_BYTES} bytes")));
    }
    let text = std::str::from_utf8(payload)
        .map_err(|_| refused("malformed_payload", format!("the payload on {topic} is not UTF-8 text")))?;
    if topic == t.instruction_set {
        return Ok(Command::Look(text.to_string()));
    }
    if topic == t.privacy_set {
        return match text {
            "ON" => Ok(Command::Privacy(true)),
            "OFF" => Ok(Command::Privacy(false)),
            _ => Err(refused(
                "malformed_payload",
                format!("privacy mode on {topic} is \"ON\" or \"OFF\", not \"{}\"", short(text)),
            )),
        };
    }
    if let Some(b) = BUTTONS.iter().find(|b| topic == t.button(b)) {
        return if text == "PRESS" {
            Ok(Command::Button(b))
        } else {
            Err(refused(
                "malformed_payload",
                format!("a button press on {topic} must be \"PRESS\", not \"{}\"", short(text)),
            ))
        };
    }
    Err(refused(
        "unknown_topic",
        format!(
            "no command on {topic}; the commands are {}, {} and {}/button/<{}>/press",
            t.instruction_set,
            t.privacy_set,
            t.base,
            BUTTONS.join("|")
        ),
    ))
}

fn short(s: &str) -> String {
    match s.char_indices().nth(40) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

/// Runs a command through the operations layer (`service::ops`), as HTTP and chat do. A
/// refusal is an `operation.refused` event (the one event stream publishes it on the event
/// topic, and to webhooks and the page); the look, pose or exploration itself reports on
/// the state and event topics as it goes.
pub async fn execute(core: &Arc<Core>, cfg: &MqttConfig, c: Command) -> Result<Option<&'static str>, ServiceError> {
    let v = Via::Mqtt;
    Ok(Some(match c {
        Command::Look(text) => match ops::instruct(core, v, &text, false).await? {
            // The answer is the `memory.answered` event (Home Assistant's activity entity).
            ops::Instructed::Recalled(_) => "recall",
            _ => "look",
        },
        Command::Privacy(on) => {
            ops::set_privacy(core, v, on).await?;
            "privacy"
        }
        Command::Button("home") => {
            ops::pose(core, v, cfg.home_joints)?;
            "pose"
        }
        Command::Button("stop") => {
            ops::stop(core, v).await?;
            "stop"
        }
        Command::Button("explore") => {
            ops::explore(core, v, cfg.explore_s)?;
            "explore"
        }
        Command::Button("reset_pb") => {
            ops::reset_pb(core, v, None).await?;
            "reset_pb"
        }
        Command::Button(_) | Command::HaOnline | Command::Ignore => return Ok(None),
    }))
}

/// The options of the connection, the last will included.
fn options(cfg: &MqttConfig, broker: &Broker, client_id: String, will: bool) -> Result<MqttOptions, String> {
    let mut o = MqttOptions::new(client_id, broker.host.clone(), broker.port);
    o.set_keep_alive(Duration::from_secs_f64(cfg.keep_alive_s));
    o.set_clean_session(true);
    // Snapshots are tens of kilobytes; rumqttc's default limit is 10 KiB.
    o.set_max_packet_size(1 << 20, 8 << 20);
    if let (Some(u), p) = (&cfg.username, &cfg.password) {
        o.set_credentials(u.clone(), p.as_ref().map(|p| p.expose().to_string()).unwrap_or_default());
    }
    if will {
        o.set_last_will(LastWill::new(cfg.topics().availability, "offline", QoS::AtLeastOnce, true));
    }
    if broker.tls {
        super::install_tls_provider();
        let transport = match &cfg.ca_file {
            Some(ca) => {
                let pem = std::fs::read(ca).map_err(|e| format!("mqtt.ca_file {}: {e}", ca.display()))?;
                Transport::tls(pem, None, None)
            }
            None => {
                let roots = rustls::RootCertStore { roots: webpki_roots::TLS_SERVER_ROOTS.to_vec() };
                let tls = rustls::ClientConfig::builder_with_provider(super::tls_provider())
                    .with_safe_default_protocol_versions()
                    .map_err(|e| format!("mqtts: {e}"))?
                    .with_root_certificates(roots)
                    .with_no_client_auth();
                Transport::tls_with_config(tls.into())
            }
        };
        o.set_transport(transport);
    }
    Ok(o)
}

/// A capped exponential backoff with jitter (from 0.5 s).
struct Backoff {
    next: f64,
    max: f64,
}

impl Backoff {
    fn new(max: f64) -> Backoff {
        Backoff { next: 0.5, max }
    }
    fn reset(&mut self) {
        self.next = 0.5;
    }
    fn delay(&mut self) -> Duration {
        let d = self.next.min(self.max) * rand::thread_rng().gen_range(0.5..=1.0);
        self.next = (self.next * 2.0).min(self.max);
        Duration::from_secs_f64(d)
    }
}

/// The check after a connection of what the broker retains on `<base>/last_look/image`:
/// the image is published only when the broker does not hold it already (a restart of the
/// broker without persistence), so that a restart of gaze, of the broker or of Home
/// Assistant is no new picture in Home Assistant.
struct ImageCheck {
    /// The marker published on `<base>/sync` after subscribing.
    nonce: String,
    /// The retained image the broker delivered, if any.
    held: Option<Vec<u8>>,
    /// Whether the image was published since the connection (a look, privacy switched).
    published: bool,
}

/// What the event-loop task hands over.
enum Incoming {
    Connected,
    Publish { topic: String, payload: Vec<u8>, retain: bool },
    Lost(String),
}

/// The client's event loop in a task of its own: reconnects after a capped, jittered
/// wait; ends when `stop` is set and the connection is closed or lost.
async fn run_event_loop(
    mut el: rumqttc::EventLoop,
    tx: mpsc::UnboundedSender<Incoming>,
    stop: Arc<AtomicBool>,
    max_backoff: f64,
) {
    let mut backoff = Backoff::new(max_backoff);
    loop {
        match el.poll().await {
            Ok(MqttEvent::Incoming(Packet::ConnAck(_))) => {
                backoff.reset();
                let _ = tx.send(Incoming::Connected);
            }
            Ok(MqttEvent::Incoming(Packet::Publish(p))) => {
                let _ = tx.send(Incoming::Publish {
                    topic: p.topic.clone(),
                    payload: p.payload.to_vec(),
                    retain: p.retain,
                });
            }
            Ok(MqttEvent::Outgoing(rumqttc::Outgoing::Disconnect)) if stop.load(Ordering::SeqCst) => return,
            Ok(_) => {}
            Err(e) => {
                if stop.load(Ordering::SeqCst) {
                    return;
                }
                let _ = tx.send(Incoming::Lost(e.to_string()));
                tokio::time::sleep(backoff.delay()).await;
            }
        }
    }
}

/// `x` rounded to `step`, never −0 (which Home Assistant would show as "-0.0").
fn round_to(x: f64, step: f64) -> f64 {
    (x / step).round() * step + 0.0
}

/// The joints' dead-band, degrees: a published joint changes only when the arm moved at
/// least this far from it, so an idle arm's jitter (±0.1°) publishes nothing and writes
/// no rows in Home Assistant's recorder.
pub const JOINT_DEAD_BAND: f64 = 0.5;

/// The joint values last published, each moved only past [`JOINT_DEAD_BAND`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JointBand {
    shown: Option<[f64; 4]>,
}

impl JointBand {
    /// The values to publish for the joints read now (`None`: not known).
    pub fn update(&mut self, now: Option<[f64; 4]>) -> Option<[f64; 4]> {
        let now = now?;
        let shown = self.shown.get_or_insert(now.map(|x| round_to(x, 0.1)));
        for (s, x) in shown.iter_mut().zip(now) {
            if (x - *s).abs() >= JOINT_DEAD_BAND {
                *s = round_to(x, 0.1);
            }
        }
        Some(*shown)
    }
}

/// The state topic's document: only what is known (a key left out is unknown to Home
/// Assistant, see `discovery`).
fn state_json(core: &Core, compute_ms: Option<f64>, band: &mut JointBand) -> Value {
    let arm = core.arm.snapshot();
    let view = core.brain.view();
    let room = core.room.borrow().clone();
    let mut doc = serde_json::Map::new();
    let mut put = |k: &str, v: Option<Value>| {
        if let Some(v) = v {
            doc.insert(k.into(), v);
        }
    };
    let joints = band.update(arm.measured.map(|m| [m[0], m[1], m[2], m[3]]).or(arm.commanded));
    for i in 0..4 {
        put(&format!("j{}", i + 1), joints.map(|j| json!(j[i])));
    }
    // The PB and the room belong to the active model: unknown without one.
    let active = view.model.is_some();
    for i in 0..2 {
        put(&format!("p{}", i + 1), view.pb.p.get(i).filter(|_| active).map(|x| json!(round_to(f64::from(*x), 1e-4))));
    }
    put("model", view.model.clone().map(Value::from));
    put(
        "buffer_fill",
        (active && view.pb.buffer_capacity > 0)
            .then(|| json!((100.0 * view.pb.buffer_len as f64 / view.pb.buffer_capacity as f64).round())),
    );
    put("compute_ms", compute_ms.map(|m| json!(round_to(m, 0.1))));
    let familiarity = room.familiarity.filter(|_| active);
    put("familiarity", familiarity.map(|f| json!(round_to(f, 1e-3))));
    let room_state = match (active, room.familiar, familiarity) {
        (false, _, _) => None,
        (true, false, _) => Some("unfamiliar"),
        (true, true, Some(_)) => Some("familiar"),
        (true, true, None) => None,
    };
    put("room", room_state.map(Value::from));
    put("room_nearest", room.trial.clone().filter(|_| active).map(Value::from));
    put("moving", Some(json!(arm.moving)));
    put("arm_online", Some(json!(arm.online())));
    put("camera_online", Some(json!(core.camera.status().0 == crate::camera::CameraStatus::Online)));
    put("training", Some(json!(core.brain.is_training())));
    put("privacy", Some(json!(core.privacy.is_on())));
    Value::Object(doc)
}

/// The MQTT side of the daemon, started by the daemon (`api::daemon::Daemon`) once it
/// listens; ends at shutdown after publishing `offline`.
pub async fn run(core: Arc<Core>, cfg: MqttConfig) {
    let broker = match cfg.broker() {
        Ok(Some(b)) => b,
        _ => return,
    };
    let t = cfg.topics();
    let client_id = cfg.client_id.clone().unwrap_or_else(|| format!("gaze-{}", t.node));
    let opts = match options(&cfg, &broker, client_id, true) {
        Ok(o) => o,
        Err(e) => {
            tracing::error!("MQTT is off: {e}");
            return;
        }
    };
    let (client, el) = AsyncClient::new(opts, 1024);
    let (tx, mut rx) = mpsc::unbounded_channel();
    let stop = Arc::new(AtomicBool::new(false));
    let el_task = tokio::spawn(run_event_loop(el, tx, stop.clone(), cfg.reconnect_max_s));
    let dev = DeviceInfo::of(&core.cfg, core.public_base.get().map(|b| format!("{}/", b.trim_end_matches('/'))));
    let docs = discovery(&cfg, &dev);
    let mut events = core.events.subscribe();
    let mut shutdown = core.shutdown.clone();
    let mut state_tick = tokio::time::interval(Duration::from_secs_f64(cfg.state_interval_s));
    let live_every = Duration::from_secs_f64(if cfg.live_interval_s > 0.0 { cfg.live_interval_s } else { 3600.0 });
    let mut live_tick = tokio::time::interval(live_every);
    let (mut connected, mut last_state, mut compute_ms) = (false, String::new(), None::<f64>);
    let mut band = JointBand::default();
    let mut lost_at: Option<Instant> = None;
    // The check of the retained image after a connection (`ImageCheck`).
    let mut check: Option<ImageCheck> = None;
    let publish = |topic: &str, payload: Vec<u8>, retain: bool| {
        if let Err(e) = client.try_publish(topic, QoS::AtLeastOnce, retain, payload) {
            tracing::debug!("MQTT: not published on {topic}: {e}");
        }
    };
    let publish_error = |topic: &str, r: &Refused| {
        tracing::warn!("MQTT command on {topic}: {} ({})", r.message, r.code);
        let body = json!({
            "event": "error",
            "time": super::rfc3339(crate::service::jobs::unix_now()),
            "data": { "topic": topic, "code": r.code, "message": r.message },
        });
        if let Err(e) = client.try_publish(&t.event, QoS::AtLeastOnce, false, body.to_string()) {
            tracing::debug!("MQTT: error event not published: {e}");
        }
    };
    // What the retained image should be: the last look's, or while privacy mode is on the
    // privacy frame (no frame of the room is published then).
    let wanted_image = || -> Option<Vec<u8>> {
        if core.privacy.is_on() {
            Some(core.camera.privacy_jpeg().to_vec())
        } else {
            let last = core.looks.page(None, 1).0.into_iter().next()?;
            core.look_jpeg(last.id).ok().flatten().map(|j| j.to_vec())
        }
    };
    let publish_last_look = || {
        if let Some(jpeg) = wanted_image() {
            publish(&t.last_look_image, jpeg, true);
        }
    };
    let announce = |last_state: &mut String, compute_ms: Option<f64>, band: &mut JointBand| {
        for topic in t.subscriptions() {
            if let Err(e) = client.try_subscribe(topic.clone(), QoS::AtLeastOnce) {
                tracing::warn!("MQTT: subscribing to {topic}: {e}");
            }
        }
        for (topic, doc) in &docs {
            let payload = if cfg.discovery { doc.to_string().into_bytes() } else { Vec::new() };
            publish(topic, payload, true);
        }
        let current: Vec<&String> = docs.iter().map(|(t, _)| t).collect();
        for topic in all_discovery_topics(&cfg) {
            if !cfg.discovery || !current.contains(&&topic) {
                publish(&topic, Vec::new(), true);
            }
        }
        publish(&t.availability, b"online".to_vec(), true);
        let s = state_json(&core, compute_ms, band).to_string();
        publish(&t.state, s.clone().into_bytes(), true);
        *last_state = s;
        if let Some(last) = core.looks.page(None, 1).0.first() {
            publish(&t.instruction, last.instruction.clone().into_bytes(), true);
        }
        // Not the image: the broker keeps it retained, and Home Assistant takes every
        // image message for a new picture. A connection checks what the broker holds
        // (`ImageCheck`); a birth message needs nothing.
    };
    // After a connection: subscribe to the image topic to see what the broker retains,
    // then to a marker of our own; the broker delivers the retained image (if any) before
    // the marker, so at the marker we know whether it holds the image already.
    let start_check = || -> ImageCheck {
        let nonce = format!("{:016x}", rand::random::<u64>());
        for topic in [&t.last_look_image, &t.sync] {
            if let Err(e) = client.try_subscribe(topic.clone(), QoS::AtLeastOnce) {
                tracing::warn!("MQTT: subscribing to {topic}: {e}");
            }
        }
        publish(&t.sync, nonce.clone().into_bytes(), false);
        ImageCheck { nonce, held: None, published: false }
    };
    // A node this daemon announced before under another id: cleared at the first connection.
    let model_dir = core.cfg.model.dir.clone();
    let mut previous = previous_node(&model_dir, &cfg);
    let mut recorded = false;
    tracing::info!("MQTT: connecting to {}:{} as node {}", broker.host, broker.port, t.node);
    loop {
        tokio::select! {
            m = rx.recv() => match m {
                Some(Incoming::Connected) => {
                    connected = true;
                    match lost_at.take() {
                        Some(at) => tracing::info!(
                            "MQTT: connected to {}:{} again after {:.1} s",
                            broker.host, broker.port, at.elapsed().as_secs_f64()
                        ),
                        None => tracing::info!("MQTT: connected to {}:{}", broker.host, broker.port),
                    }
                    announce(&mut last_state, compute_ms, &mut band);
                    check = Some(start_check());
                    if let Some(old) = previous.take() {
                        let topics = retained_topics(&old);
                        tracing::info!(
                            "MQTT: the node id was {} and is now {}: clearing the old node's {} retained topics \
                             (its Home Assistant device goes away)",
                            old.node(), t.node, topics.len()
                        );
                        for topic in &topics {
                            publish(topic, Vec::new(), true);
                        }
                    }
                    if !recorded {
                        match record_node(&model_dir, &cfg) {
                            Ok(()) => recorded = true,
                            Err(e) => tracing::warn!(
                                "MQTT: cannot record the node id in {}: {e} (a later change of id would leave this \
                                 node's documents behind)",
                                model_dir.join(NODE_RECORD).display()
                            ),
                        }
                    }
                }
                Some(Incoming::Lost(e)) => {
                    check = None;
                    if connected || lost_at.is_none() {
                        tracing::warn!("MQTT: connection to {}:{} lost or refused: {e}; retrying", broker.host, broker.port);
                        lost_at = Some(Instant::now());
                    }
                    connected = false;
                }
                Some(Incoming::Publish { topic, payload, retain }) if topic == t.last_look_image || topic == t.sync => {
                    let Some(c) = check.as_mut() else { continue };
                    if topic == t.last_look_image {
                        if retain {
                            c.held = Some(payload);
                        }
                        continue;
                    }
                    if payload != c.nonce.as_bytes() {
                        continue;
                    }
                    let c = check.take().expect("checked above");
                    let wanted = wanted_image();
                    if !c.published && wanted.is_some() && c.held != wanted {
                        tracing::info!("MQTT: the broker does not hold the last look's image; publishing it");
                        publish_last_look();
                    } else if wanted.is_some() {
                        tracing::info!("MQTT: the broker holds the last look's image; not published again");
                    }
                    for topic in [&t.last_look_image, &t.sync] {
                        let _ = client.try_unsubscribe(topic.clone());
                    }
                }
                Some(Incoming::Publish { topic, payload, retain }) => {
                    match parse_command(&t, &topic, &payload, retain) {
                        Ok(Command::HaOnline) => {
                            tracing::info!("MQTT: Home Assistant is online; publishing discovery again");
                            announce(&mut last_state, compute_ms, &mut band);
                        }
                        Ok(Command::Ignore) => {}
                        Ok(c) => {
                            let (core, cfg) = (core.clone(), cfg.clone());
                            tokio::spawn(async move {
                                match execute(&core, &cfg, c).await {
                                    Ok(Some(op)) => tracing::info!("MQTT command on {topic}: {op} began"),
                                    Ok(None) => {}
                                    // Refused: the operations layer logged it and sent
                                    // `operation.refused`.
                                    Err(_) => {}
                                }
                            });
                        }
                        Err(r) => publish_error(&topic, &r),
                    }
                }
                None => break,
            },
            e = events.recv() => {
                let e = match e {
                    Ok(e) => e,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(_) => break,
                };
                if let Event::LookDone { optimization_ms, .. } = &e {
                    compute_ms = Some(*optimization_ms);
                }
                if !connected {
                    continue;
                }
                match &e {
                    Event::LookStarted { instruction, .. } => publish(&t.instruction, instruction.clone().into_bytes(), true),
                    Event::PrivacyChanged { .. } => {
                        // As privacy mode is now, whatever the event said (another switch
                        // may have followed it).
                        publish_last_look();
                        if let Some(c) = check.as_mut() {
                            c.published = true;
                        }
                        let s = state_json(&core, compute_ms, &mut band).to_string();
                        publish(&t.state, s.clone().into_bytes(), true);
                        last_state = s;
                    }
                    Event::LookDone { id, .. } => {
                        // Withheld while privacy mode is on (the privacy frame stays).
                        if let Ok(Some(jpeg)) = core.look_jpeg(*id) {
                            publish(&t.last_look_image, jpeg.to_vec(), true);
                            if let Some(c) = check.as_mut() {
                                c.published = true;
                            }
                        }
                        let s = state_json(&core, compute_ms, &mut band).to_string();
                        publish(&t.state, s.clone().into_bytes(), true);
                        last_state = s;
                    }
                    _ => {}
                }
                if let Some(name) = super::event_name(&e) {
                    let body = json!({
                        "event": name,
                        "time": super::rfc3339(crate::service::jobs::unix_now()),
                        "data": super::event_data(&e, core.public_base.get().map(String::as_str)),
                    });
                    publish(&t.event, body.to_string().into_bytes(), false);
                }
            }
            _ = state_tick.tick() => {
                if connected {
                    let s = state_json(&core, compute_ms, &mut band).to_string();
                    if s != last_state {
                        publish(&t.state, s.clone().into_bytes(), true);
                        last_state = s;
                    }
                }
            }
            _ = live_tick.tick() => {
                if connected && cfg.live_interval_s > 0.0 {
                    if core.privacy.is_on() {
                        publish(&t.live_image, core.camera.privacy_jpeg().to_vec(), false);
                    } else if let Some(shot) = core.camera.latest() {
                        publish(&t.live_image, shot.jpeg().to_vec(), false);
                    }
                }
            }
            _ = crate::service::stopped(&mut shutdown) => break,
        }
    }
    // An orderly stop says offline itself (the will is for a crash).
    stop.store(true, Ordering::SeqCst);
    if connected {
        publish(&t.availability, b"offline".to_vec(), true);
        let _ = client.try_disconnect();
    }
    if tokio::time::timeout(Duration::from_secs(2), el_task).await.is_err() {
        tracing::debug!("MQTT: the event loop did not end in time");
    }
}

/// The node id and discovery prefix the daemon last announced, in `model.dir`: at the next
/// connection under another id (or prefix) it clears the old node's retained discovery
/// documents, state, image and availability, so Home Assistant keeps one device (issue 38:
/// a container's host name changed at every `docker compose up --force-recreate`).
pub const NODE_RECORD: &str = "mqtt-node.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct NodeRecord {
    node_id: String,
    discovery_prefix: String,
}

/// The retained topics a node leaves on the broker: its discovery documents (every one it may
/// have published), state, instruction, last look image and availability.
pub fn retained_topics(cfg: &MqttConfig) -> Vec<String> {
    let t = cfg.topics();
    let mut topics = all_discovery_topics(cfg);
    topics.extend([t.state, t.instruction, t.last_look_image, t.availability]);
    topics
}

/// The configuration of the node recorded in `dir` when it is not this one (`cfg`'s), if any.
pub fn previous_node(dir: &Path, cfg: &MqttConfig) -> Option<MqttConfig> {
    let text = std::fs::read_to_string(dir.join(NODE_RECORD)).ok()?;
    let rec: NodeRecord = match serde_json::from_str(&text) {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!("MQTT: {} is not a node record ({e}); it is replaced", dir.join(NODE_RECORD).display());
            return None;
        }
    };
    if !is_node_id(&rec.node_id) || (rec.node_id == cfg.node() && rec.discovery_prefix == cfg.discovery_prefix) {
        return None;
    }
    Some(MqttConfig { node_id: Some(rec.node_id), discovery_prefix: rec.discovery_prefix, ..cfg.clone() })
}

/// Records `cfg`'s node in `dir` (written whole, then renamed into place).
pub fn record_node(dir: &Path, cfg: &MqttConfig) -> std::io::Result<()> {
    let rec = NodeRecord { node_id: cfg.node(), discovery_prefix: cfg.discovery_prefix.clone() };
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!("{NODE_RECORD}.tmp"));
    std::fs::write(&tmp, serde_json::to_vec(&rec).expect("a record serializes"))?;
    std::fs::rename(tmp, dir.join(NODE_RECORD))
}

/// Errors of `gaze mqtt remove`.
#[derive(Debug, thiserror::Error)]
pub enum MqttError {
    #[error("MQTT is not configured: set mqtt.url (or GAZE_MQTT__URL)")]
    NotConfigured,
    #[error("{0}")]
    Config(String),
    #[error("the broker {0} did not confirm the removal within 10 s: {1}")]
    Broker(String, String),
}

/// `gaze mqtt remove`: clears this node's retained discovery documents, state, image and
/// availability, so the device leaves Home Assistant. Returns the topics cleared.
pub async fn remove(cfg: &MqttConfig) -> Result<Vec<String>, MqttError> {
    let broker = cfg.broker().map_err(MqttError::Config)?.ok_or(MqttError::NotConfigured)?;
    let t = cfg.topics();
    // Its own client id: the daemon's would push a running daemon off the broker.
    let id = format!("{}-remove", cfg.client_id.clone().unwrap_or_else(|| format!("gaze-{}", t.node)));
    let (client, mut el) = AsyncClient::new(options(cfg, &broker, id, false).map_err(MqttError::Config)?, 256);
    let topics = retained_topics(cfg);
    let addr = format!("{}:{}", broker.host, broker.port);
    for topic in &topics {
        client
            .try_publish(topic.clone(), QoS::AtLeastOnce, true, Vec::new())
            .map_err(|e| MqttError::Broker(addr.clone(), e.to_string()))?;
    }
    let mut acked = 0;
    let deadline = Instant::now() + Duration::from_secs(10);
    while acked < topics.len() {
        match tokio::time::timeout_at(deadline, el.poll()).await {
            Ok(Ok(MqttEvent::Incoming(Packet::PubAck(_)))) => acked += 1,
            Ok(Ok(_)) => {}
            Ok(Err(e)) => return Err(MqttError::Broker(addr, e.to_string())),
            Err(_) => return Err(MqttError::Broker(addr, format!("{acked} of {} confirmed", topics.len()))),
        }
    }
    let _ = client.try_disconnect();
    let _ = tokio::time::timeout(Duration::from_secs(1), el.poll()).await;
    Ok(topics)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(url: &str) -> MqttConfig {
        MqttConfig { url: Some(url.into()), node_id: Some("gaze".into()), ..MqttConfig::default() }
    }

    #[test]
    fn broker_urls_are_checked_and_name_the_key() {
        assert_eq!(
            cfg("mqtt://127.0.0.1:1883").broker().unwrap(),
            Some(Broker { host: "127.0.0.1".into(), port: 1883, tls: false })
        );
        assert_eq!(cfg("mqtts://broker.lan").broker().unwrap().unwrap().port, 8883);
        for bad in ["mqtt://:1883", "mqtt://", "http://broker:1883", "mqtt://u:p@broker", "broker:1883"] {
            let e = cfg(bad).validate().unwrap_err();
            assert!(e.starts_with("mqtt.url"), "{bad}: {e}");
        }
        assert!(MqttConfig::default().validate().is_ok(), "off unless configured");
        let mut c = cfg("mqtt://b");
        c.node_id = Some("a/b".into());
        assert!(c.validate().unwrap_err().starts_with("mqtt.node_id"));
    }

    #[test]
    fn discovery_documents_have_what_home_assistant_needs() {
        let c = cfg("mqtt://b");
        let dev = DeviceInfo {
            model: "simulator".into(),
            manufacturer: "gaze".into(),
            sw_version: "0".into(),
            configuration_url: Some("http://127.0.0.1:8080/".into()),
            max_instruction: 200,
        };
        let docs = discovery(&c, &dev);
        assert_eq!(docs.len(), 23);
        let mut ids = std::collections::BTreeSet::new();
        for (topic, d) in &docs {
            assert!(ids.insert(d["unique_id"].as_str().unwrap().to_string()), "{topic}");
            assert_eq!(d["availability"][0]["topic"], "gaze/gaze/availability");
            assert_eq!(d["device"]["identifiers"][0], "gaze_gaze");
        }
        let text = &docs.iter().find(|(t, _)| t == "homeassistant/text/gaze/instruction/config").unwrap().1;
        assert_eq!(text["command_topic"], "gaze/gaze/instruction/set");
        assert_eq!(text["default_entity_id"], "text.gaze_instruction");
        let mut live = c.clone();
        live.live_interval_s = 2.0;
        let switch = &docs.iter().find(|(t, _)| t == "homeassistant/switch/gaze/privacy/config").unwrap().1;
        assert_eq!(switch["command_topic"], "gaze/gaze/privacy/set");
        assert_eq!(switch["default_entity_id"], "switch.gaze_privacy");
        assert_eq!(discovery(&live, &dev).len(), 24);
        assert_eq!(all_discovery_topics(&c).len(), 25, "with the Live image of earlier versions, to clear");
        assert!(all_discovery_topics(&c).contains(&"homeassistant/image/gaze/live/config".to_string()));
        let cam = &discovery(&live, &dev).into_iter().find(|(t, _)| t == "homeassistant/camera/gaze/live/config");
        assert_eq!(cam.as_ref().expect("the Live camera").1["topic"], "gaze/gaze/live/image");
    }

    /// Home Assistant before 2025.10 ignores `default_entity_id` and makes the entity id
    /// from the device's name and the entity's (`slugify("gaze Privacy")`): the names
    /// must slug to the documented ids on their own.
    #[test]
    fn the_names_slug_to_the_documented_entity_ids() {
        let dev = DeviceInfo {
            model: "simulator".into(),
            manufacturer: "gaze".into(),
            sw_version: "0".into(),
            configuration_url: None,
            max_instruction: 200,
        };
        for node in ["gaze", "kitchen"] {
            let c = MqttConfig { node_id: Some(node.into()), live_interval_s: 1.0, ..cfg("mqtt://b") };
            for (topic, d) in discovery(&c, &dev) {
                let component = topic.split('/').nth(1).unwrap();
                let from_names = format!(
                    "{component}.{}",
                    slug(&format!("{} {}", d["device"]["name"].as_str().unwrap(), d["name"].as_str().unwrap()))
                );
                assert_eq!(from_names, d["default_entity_id"].as_str().unwrap(), "{topic}");
            }
        }
    }

    #[test]
    fn joints_move_only_past_the_dead_band_and_are_never_minus_zero() {
        let mut band = JointBand::default();
        assert_eq!(band.update(None), None);
        assert_eq!(band.update(Some([10.04, -0.04, 0.0, -20.0])), Some([10.0, 0.0, 0.0, -20.0]));
        assert!(band.update(Some([10.04, -0.04, 0.0, -20.0])).unwrap()[1].is_sign_positive(), "-0.0 shown");
        // Jitter of ±0.3°: nothing changes.
        for jitter in [0.3, -0.3, 0.1, -0.2] {
            assert_eq!(
                band.update(Some([10.0 + jitter, jitter, -jitter, -20.0 + jitter])),
                Some([10.0, 0.0, 0.0, -20.0])
            );
        }
        // A real move.
        assert_eq!(band.update(Some([12.26, 0.2, 0.0, -20.0])), Some([12.3, 0.0, 0.0, -20.0]));
        assert_eq!(round_to(-0.04, 0.1).to_string(), "0");
    }

    #[test]
    fn commands_are_parsed_and_bad_ones_refused() {
        let t = Topics::new("gaze", "homeassistant");
        assert_eq!(
            parse_command(&t, "gaze/gaze/instruction/set", b"find the mug", false),
            Ok(Command::Look("find the mug".into()))
        );
        assert_eq!(parse_command(&t, "gaze/gaze/button/home/press", b"PRESS", false), Ok(Command::Button("home")));
        assert_eq!(parse_command(&t, "homeassistant/status", b"online", false), Ok(Command::HaOnline));
        assert_eq!(parse_command(&t, "gaze/gaze/privacy/set", b"ON", false), Ok(Command::Privacy(true)));
        assert_eq!(parse_command(&t, "gaze/gaze/privacy/set", b"OFF", false), Ok(Command::Privacy(false)));
        assert_eq!(parse_command(&t, "gaze/gaze/privacy/set", b"on", false).unwrap_err().code, "malformed_payload");
        assert_eq!(
            parse_command(&t, "gaze/gaze/button/home/press", b"push", false).unwrap_err().code,
            "malformed_payload"
        );
        assert_eq!(
            parse_command(&t, "gaze/gaze/button/self_destruct/press", b"PRESS", false).unwrap_err().code,
            "unknown_topic"
        );
        assert_eq!(parse_command(&t, "gaze/gaze/joints/set", b"1", false).unwrap_err().code, "unknown_topic");
        assert_eq!(
            parse_command(&t, "gaze/gaze/instruction/set", &[0xff, 0xfe], false).unwrap_err().code,
            "malformed_payload"
        );
        assert_eq!(
            parse_command(&t, "gaze/gaze/button/stop/press", b"PRESS", true).unwrap_err().code,
            "retained_command"
        );
    }

    #[test]
    fn a_changed_node_id_names_the_old_node_to_clear() {
        let dir = tempfile::tempdir().unwrap();
        let old = cfg("mqtt://broker");
        assert_eq!(previous_node(dir.path(), &old), None, "nothing recorded yet");
        record_node(dir.path(), &old).unwrap();
        assert_eq!(previous_node(dir.path(), &old), None, "the same node");
        let new = MqttConfig { node_id: Some("kitchen".into()), ..old.clone() };
        let prev = previous_node(dir.path(), &new).expect("the old node");
        assert_eq!(prev.node(), "gaze");
        let topics = retained_topics(&prev);
        assert!(topics.contains(&"homeassistant/text/gaze/instruction/config".to_string()), "{topics:?}");
        assert!(topics.contains(&"gaze/gaze/availability".to_string()));
        assert!(topics.iter().all(|t| !t.contains("kitchen")));
        // Another discovery prefix is another set of documents.
        let moved = MqttConfig { discovery_prefix: "ha".into(), ..old.clone() };
        assert_eq!(previous_node(dir.path(), &moved).unwrap().discovery_prefix, "homeassistant");
        std::fs::write(dir.path().join(NODE_RECORD), "not json").unwrap();
        assert_eq!(previous_node(dir.path(), &new), None, "a damaged record is replaced, not trusted");
    }
}
