//! The snippets of docs/home-assistant.md match the code: every TOML block is a valid
//! configuration, every YAML block parses, every gaze URL in them is a route of the API
//! with that method, every entity id and topic is one the discovery documents publish, the
//! `rest_command` payload is a valid look request that does not wait, the webhook trigger's
//! id is the configured hook's, and every event name is one gaze sends.

use std::collections::BTreeSet;

use gaze::config::Config;
use gaze::integrations::mqtt::{discovery, entity_id, DeviceInfo};
use serde_yaml::Value as Yaml;

const DOC: &str = include_str!("../../docs/home-assistant.md");
const GAZE: &str = "http://gaze.local:8080";

/// The fenced blocks of a language.
pub fn blocks(lang: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = DOC;
    let fence = format!("```{lang}\n");
    while let Some(at) = rest.find(&fence) {
        let body = &rest[at + fence.len()..];
        let end = body.find("```").unwrap();
        out.push(body[..end].to_string());
        rest = &body[end + 3..];
    }
    out
}

/// An automation as Home Assistant before 2024.10 spells it: the replacements the doc's
/// footnote names (`triggers:` → `trigger:`, `- trigger: <type>` → `- platform: <type>`,
/// `conditions:` → `condition:`, `actions:` → `action:`, `- action: <service>` →
/// `- service: <service>`), line by line.
pub fn to_2024_3(yaml: &str) -> String {
    yaml.lines()
        .map(|line| {
            let body = line.trim_start();
            let indent = &line[..line.len() - body.len()];
            let swapped = [
                ("triggers:", "trigger:"),
                ("- trigger: ", "- platform: "),
                ("conditions:", "condition:"),
                ("actions:", "action:"),
                ("- action: ", "- service: "),
            ]
            .iter()
            .find_map(|(old, new)| body.strip_prefix(old).map(|rest| format!("{indent}{new}{rest}")));
            swapped.unwrap_or_else(|| line.to_string()) + "\n"
        })
        .collect()
}

/// Every string in a YAML value (tags such as `!secret` are looked through), with the
/// key it stands under.
fn strings(v: &Yaml, key: &str, out: &mut Vec<(String, String)>) {
    match v {
        Yaml::String(s) => out.push((key.to_string(), s.clone())),
        Yaml::Sequence(xs) => xs.iter().for_each(|x| strings(x, key, out)),
        Yaml::Mapping(m) => {
            for (k, x) in m {
                strings(x, k.as_str().unwrap_or(key), out);
            }
        }
        Yaml::Tagged(t) => strings(&t.value, key, out),
        _ => {}
    }
}

fn load_toml(text: &str) -> Config {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("snippet.toml");
    std::fs::write(&path, text).unwrap();
    Config::load(Some(&path)).unwrap_or_else(|e| panic!("a TOML snippet does not load: {e}\n{text}"))
}

/// Whether `path` matches an OpenAPI path template (`/looks/{id}/snapshot.jpg`).
fn matches_template(template: &str, path: &str) -> bool {
    let (t, p): (Vec<&str>, Vec<&str>) = (template.split('/').collect(), path.split('/').collect());
    t.len() == p.len() && t.iter().zip(&p).all(|(a, b)| (a.starts_with('{') && a.ends_with('}')) || a == b)
}

#[test]
fn the_home_assistant_snippets_match_the_router_and_the_discovery_documents() {
    // The configuration snippets.
    let tomls = blocks("toml");
    assert!(tomls.len() >= 2, "the doc has its [mqtt] and [[webhooks]] snippets");
    let configs: Vec<Config> = tomls.iter().map(|t| load_toml(t)).collect();
    let mqtt = configs.iter().find(|c| c.mqtt.enabled()).expect("an [mqtt] snippet").mqtt.clone();
    let hooks: Vec<_> = configs.iter().flat_map(|c| c.webhooks.clone()).collect();
    assert!(!hooks.is_empty(), "a [[webhooks]] snippet");

    // What the discovery documents of that configuration publish.
    let cfg = Config { mqtt: mqtt.clone(), ..Config::default() };
    let docs = discovery(&mqtt, &DeviceInfo::of(&cfg.settings(), None));
    let mut entities = BTreeSet::new();
    let mut command_topics = BTreeSet::new();
    for (topic, d) in &docs {
        let parts: Vec<&str> = topic.split('/').collect();
        let id = entity_id(&mqtt.node(), parts[1], parts[3]);
        assert_eq!(d["default_entity_id"], id.as_str());
        entities.insert(id);
        if let Some(t) = d["command_topic"].as_str() {
            command_topics.insert(t.to_string());
        }
    }
    let mut live = mqtt.clone();
    live.live_interval_s = 1.0;
    for (topic, _) in discovery(&live, &DeviceInfo::of(&cfg.settings(), None)) {
        let parts: Vec<&str> = topic.split('/').collect();
        entities.insert(entity_id(&mqtt.node(), parts[1], parts[3]));
    }
    // The doc's table and prose name them.
    for e in ["text.gaze_instruction", "image.gaze_last_look", "button.gaze_home", "sensor.gaze_familiarity"] {
        assert!(entities.contains(e), "{e} not published");
    }

    // The API's routes and methods.
    let api = serde_json::to_value(gaze::api::openapi()).unwrap();
    let paths = api["paths"].as_object().unwrap();
    let route = |method: &str, url: &str| {
        let path = url.strip_prefix(GAZE).unwrap().split('?').next().unwrap();
        assert!(path.starts_with("/api/v1/"), "{url} is not under /api/v1");
        assert!(
            paths.iter().any(|(t, ops)| matches_template(t, path) && ops.get(method).is_some()),
            "{method} {url} is not a route of the API"
        );
    };

    let yamls = blocks("yaml");
    assert!(yamls.len() >= 5, "secrets, rest_command, camera, two automations, webhook trigger");
    let mut gaze_urls = 0;
    let mut looked = false;
    for text in &yamls {
        let y: Yaml =
            serde_yaml::from_str(text).unwrap_or_else(|e| panic!("a YAML snippet does not parse: {e}\n{text}"));
        let mut all = Vec::new();
        strings(&y, "", &mut all);
        for (key, s) in &all {
            if s.starts_with(GAZE) {
                gaze_urls += 1;
                // A rest_command's method is its `method`; the camera's URLs are reads.
                let method = if key == "url" { "post" } else { "get" };
                route(method, s);
                // The camera cannot send a header, and a token protects reads.
                if method == "get" {
                    assert!(s.contains("?access_token="), "the camera's {key} carries no token: {s}");
                }
            }
            for word in s.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '.')) {
                let domain = word.split('.').next().unwrap_or("");
                if ["text", "image", "button", "sensor", "binary_sensor", "switch", "event", "camera"].contains(&domain)
                    && word.contains(".gaze_")
                {
                    assert!(entities.contains(word), "{word} is not an entity gaze publishes ({key}: {s})");
                }
            }
            if key == "value_template" {
                if let Some(at) = s.find("trigger.json.event == '") {
                    let name = s[at + 23..].split('\'').next().unwrap();
                    assert!(gaze::integrations::EVENT_NAMES.contains(&name), "unknown event {name}");
                    assert!(hooks.iter().any(|h| h.wants(name)), "no hook sends {name}");
                }
            }
            if key == "webhook_id" {
                assert!(
                    hooks.iter().any(|h| h.url.ends_with(&format!("/api/webhook/{s}"))),
                    "webhook_id {s} is not the path of a [[webhooks]] url"
                );
            }
        }
        // rest_command: the payload, filled in as Home Assistant does, is a look request
        // that answers at once.
        if let Some(rc) = y.get("rest_command") {
            let look = &rc["gaze_look"];
            assert_eq!(look["method"].as_str(), Some("post"));
            assert_eq!(look["content_type"].as_str(), Some("application/json"));
            let auth = &look["headers"]["authorization"];
            assert!(matches!(auth, Yaml::Tagged(t) if t.tag == "!secret"), "the token comes from secrets.yaml");
            // `to_json` quotes the instruction: one with quotes and a backslash stays one
            // valid JSON string (a bare `"{{ instruction }}"` broke on them).
            let template = look["payload"].as_str().unwrap();
            assert!(template.contains("{{ instruction | to_json }}"), "the instruction is not quoted: {template}");
            for instruction in ["look at the desk", r#"find the "tissue box""#, r"a back\slash"] {
                let payload =
                    template.replace("{{ instruction | to_json }}", &serde_json::to_string(instruction).unwrap());
                let req: gaze::api::types::LookRequest =
                    serde_json::from_str(&payload).unwrap_or_else(|e| panic!("{payload}: not a POST /look body: {e}"));
                assert!(!req.wait, "rest_command must not wait for the arm");
                assert_eq!(req.instruction, instruction);
            }
            looked = true;
        }
        if let Some(secret) = y.get("gaze_bearer") {
            assert!(secret.as_str().unwrap().starts_with("Bearer "), "the header value is `Bearer <token>`");
        }
    }
    assert!(looked, "no rest_command snippet");
    assert!(gaze_urls >= 3, "the rest_command and both camera URLs");
    // The automations call the rest_command the doc defines.
    assert!(DOC.contains("action: rest_command.gaze_look"));
    // The footnote for Home Assistant before 2024.10 names every key that changed (the
    // suite's check against 2024.3.3 makes exactly these replacements), and bursts.
    for key in [
        "`triggers:`",
        "`trigger: <type>`",
        "`conditions:`",
        "`actions:`",
        "`condition:`",
        "`platform: <type>`",
        "`service:`",
    ] {
        assert!(DOC.contains(key), "the footnote does not name {key}");
    }
    assert!(DOC.contains("mode: queued"), "bursts need mode: queued");
    // The door automation waits for the look's outcome, refusals included, not the image.
    let door = yamls.iter().find(|b| b.contains("look at the door")).expect("the door automation");
    assert!(door.contains("event.gaze_activity") && door.contains("operation.refused"), "{door}");
    assert!(!door.contains("entity_id: image.gaze_last_look\n"), "waits for the image: {door}");

    // Shell snippets that publish by hand use a command topic.
    for sh in blocks("sh") {
        if let Some(at) = sh.find(" -t ") {
            let topic = sh[at + 4..].split_whitespace().next().unwrap();
            assert!(command_topics.contains(topic), "{topic} is not a command topic");
        }
    }

    // The example body: the keys a webhook body has.
    let body: serde_json::Value = serde_json::from_str(&blocks("json")[0]).unwrap();
    for k in ["id", "event", "time", "node", "data"] {
        assert!(body.get(k).is_some(), "the example body lacks {k}");
    }
    assert!(gaze::integrations::EVENT_NAMES.contains(&body["event"].as_str().unwrap()));
    // The doc's list of events is the code's.
    for name in gaze::integrations::EVENT_NAMES {
        assert!(DOC.contains(&format!("`{name}`")), "the doc does not list {name}");
    }
}
