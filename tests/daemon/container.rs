//! The container without a Docker engine.
//!
//! `scripts/check-container.sh` builds the image's runtime file set (scripts/runtime-root.sh,
//! the Dockerfile's last stage) into a temporary root and runs this build's `gaze` in it with
//! chroot, as the Dockerfile's USER resolved the way Docker resolves it and with only its
//! ENV, in a network namespace behind a port mapping where `ip netns` works: it must refuse
//! to start without a token and with a token file it cannot read (saying what to do), start
//! with a readable one, pass the HEALTHCHECK, keep the groups dialout and video, answer the
//! API and the page by the Docker host's addresses through the mapping, write only into its
//! volume, log without ANSI colours and stop on SIGTERM. Needs root (chroot); says SKIPPED
//! without it, and fails on CI.
//!
//! The other tests read the Dockerfile, compose.yaml and the broker's configuration as
//! Docker and compose would take them (issue 38).

use std::path::Path;

use serde_yaml::Value as Yaml;

fn repo_file(rel: &str) -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn compose() -> Yaml {
    serde_yaml::from_str(&repo_file("compose.yaml")).expect("compose.yaml parses")
}

/// The Dockerfile's last stage, continuation lines joined.
fn last_stage() -> Vec<String> {
    let text = repo_file("Dockerfile").replace("\\\n", " ");
    let lines: Vec<String> = text.lines().map(str::to_string).collect();
    let last = lines.iter().rposition(|l| l.starts_with("FROM ")).expect("a FROM");
    lines[last..].to_vec()
}

fn env_of(service: &Yaml) -> std::collections::BTreeMap<String, String> {
    service["environment"]
        .as_mapping()
        .map(|m| {
            m.iter()
                .map(|(k, v)| (k.as_str().unwrap().to_string(), v.as_str().unwrap_or_default().to_string()))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn the_image_file_set_starts_as_its_user_with_its_environment() {
    let out = std::process::Command::new("bash")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/check-container.sh"))
        .arg(env!("CARGO_BIN_EXE_gaze"))
        .output()
        .expect("bash runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("{text}");
    assert!(out.status.success(), "scripts/check-container.sh failed:\n{text}");
}

/// Item 2: `USER uid:gid` makes Docker skip the supplementary groups (dialout, video), so
/// `--device /dev/ttyUSB0` is refused; the image names the uid alone, and compose does not
/// override it with a user:group.
#[test]
fn the_image_user_keeps_its_device_groups() {
    let stage = last_stage();
    let user = stage.iter().find_map(|l| l.strip_prefix("USER ")).expect("a USER").trim().to_string();
    assert!(!user.contains(':'), "USER {user} names a group: Docker would drop dialout and video");
    let useradd = stage.iter().find(|l| l.contains("useradd")).expect("the image creates its user");
    assert!(useradd.contains(&format!("--uid {user}")), "USER {user} is not the user made by: {useradd}");
    assert!(useradd.contains("--groups dialout,video"), "{useradd}");
    let gaze = &compose()["services"]["gaze"];
    if let Some(u) = gaze["user"].as_str() {
        assert!(!u.contains(':'), "compose's user: {u} drops the image's groups");
    }
}

/// Item 3: one Home Assistant device across re-creations: a stable node id in the image and
/// in compose (the host name would be the container's id).
#[test]
fn the_image_and_compose_set_a_stable_node_id() {
    let stage = last_stage();
    let image = stage.iter().find_map(|l| l.strip_prefix("ENV GAZE_MQTT__NODE_ID=")).map(str::trim);
    assert_eq!(image, Some("gaze"), "the Dockerfile sets no stable node id");
    let env = env_of(&compose()["services"]["gaze"]);
    assert_eq!(env.get("GAZE_MQTT__NODE_ID").map(String::as_str), Some("gaze"), "{env:?}");
}

/// Item 4: compose's broker takes no anonymous client and is published on the Docker host's
/// loopback only; gaze logs in with a password from a secret. (That the shipped files do
/// this with a real Mosquitto is tests/integrations/compose_broker.rs.)
#[test]
fn compose_s_broker_needs_a_login_and_stays_on_the_docker_host() {
    let c = compose();
    let mosq = &c["services"]["mosquitto"];
    let ports = mosq["ports"].as_sequence().cloned().unwrap_or_default();
    for p in &ports {
        let p = p.as_str().expect("a short port mapping");
        assert!(p.starts_with("127.0.0.1:"), "the broker's port {p} is published beyond the Docker host");
    }
    let conf = repo_file("config/mosquitto.conf");
    let lines: Vec<&str> = conf.lines().map(str::trim).filter(|l| !l.starts_with('#')).collect();
    assert!(lines.contains(&"allow_anonymous false"), "{conf}");
    assert!(lines.iter().any(|l| l.starts_with("password_file ")), "{conf}");
    assert!(!lines.contains(&"allow_anonymous true"));
    let volumes: Vec<String> =
        mosq["volumes"].as_sequence().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect();
    assert!(volumes.iter().any(|v| v.starts_with("./config/mosquitto.conf:")), "{volumes:?}");
    assert!(volumes.iter().any(|v| v.starts_with("./config/mosquitto-start.sh:/mosquitto/config/start.sh")));
    assert_eq!(mosq["entrypoint"][1].as_str(), Some("/mosquitto/config/start.sh"));

    let gaze = &c["services"]["gaze"];
    let env = env_of(gaze);
    assert_eq!(env.get("GAZE_MQTT__USERNAME").map(String::as_str), Some("gaze"));
    assert_eq!(env.get("GAZE_MQTT__PASSWORD_FILE").map(String::as_str), Some("/run/secrets/mqtt_gaze_password"));
    let secrets = |s: &Yaml| -> Vec<String> {
        s["secrets"].as_sequence().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect()
    };
    assert!(secrets(gaze).contains(&"mqtt_gaze_password".to_string()));
    for s in ["mqtt_gaze_password", "mqtt_homeassistant_password"] {
        assert!(secrets(mosq).contains(&s.to_string()), "the broker lacks {s}");
    }
    // The secrets stay out of the build context and the repository.
    for ignore in [".dockerignore", ".gitignore"] {
        let text = repo_file(ignore);
        for s in c["secrets"].as_mapping().unwrap().values() {
            let file = s["file"].as_str().unwrap().trim_start_matches("./");
            assert!(text.lines().any(|l| l.trim() == format!("/{file}")), "{ignore} does not leave out {file}");
        }
    }
}
