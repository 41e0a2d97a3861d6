//! Home Assistant over MQTT as the container ships it (issue 38): compose's broker with the
//! shipped config/mosquitto.conf and config/mosquitto-start.sh, run by a real Mosquitto
//! outside a container (no anonymous client, gaze and Home Assistant log in with the
//! passwords from the secrets), and one device across a change of node id (the old node's
//! retained documents are cleared). Without Mosquitto the tests say SKIPPED (and fail on
//! CI).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::common::*;

const LONG: Duration = Duration::from_secs(60);

/// compose's broker, from the shipped files: start.sh writes the password file from the
/// secrets and runs Mosquitto with mosquitto.conf (its paths moved into `root`, its port a
/// free one on loopback).
struct ShippedBroker {
    child: Child,
    port: u16,
}

impl Drop for ShippedBroker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn shipped_broker(root: &Path, bin: &Path) -> ShippedBroker {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let port = free_port();
    let conf = std::fs::read_to_string(repo.join("config/mosquitto.conf")).unwrap();
    let moved = conf
        .replace("listener 1883", &format!("listener {port} 127.0.0.1"))
        .replace("/mosquitto/", &format!("{}/", root.display()));
    assert_ne!(moved, conf);
    std::fs::create_dir_all(root.join("config")).unwrap();
    std::fs::write(root.join("config/mosquitto.conf"), moved).unwrap();
    // The start script runs `mosquitto` and `mosquitto_passwd` from the PATH, as in the image.
    let mut dirs = vec![bin.parent().unwrap().to_path_buf()];
    dirs.extend(std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()));
    let path = std::env::join_paths(dirs).unwrap();
    let child = Command::new("sh")
        .arg(repo.join("config/mosquitto-start.sh"))
        .env("MOSQUITTO_DIR", root)
        .env("SECRETS_DIR", root.join("secrets"))
        .env("PATH", path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    wait_for("the shipped broker to listen", Duration::from_secs(10), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    ShippedBroker { child, port }
}

/// How the broker answers a client's CONNECT: `Ok` when it is let in, else the refusal.
fn connect_as(port: u16, login: Option<(&str, &str)>) -> Result<(), String> {
    let mut o = rumqttc::MqttOptions::new(format!("probe-{}", free_port()), "127.0.0.1", port);
    o.set_keep_alive(Duration::from_secs(5));
    if let Some((u, p)) = login {
        o.set_credentials(u, p);
    }
    let (client, mut conn) = rumqttc::Client::new(o, 8);
    // An anonymous client's publish: the reproduction moved the arm with it.
    let _ = client.try_publish("gaze/gaze/instruction/set", rumqttc::QoS::AtLeastOnce, false, "look at the door");
    for ev in conn.iter() {
        match ev {
            Ok(rumqttc::Event::Incoming(rumqttc::Packet::ConnAck(a))) => {
                return if a.code == rumqttc::ConnectReturnCode::Success {
                    Ok(())
                } else {
                    Err(format!("{:?}", a.code))
                }
            }
            Ok(_) => {}
            Err(e) => return Err(e.to_string()),
        }
    }
    Err("the connection ended".into())
}

fn write_secret(dir: &Path, name: &str, value: &str) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(name), format!("{value}\n")).unwrap();
}

#[test]
fn compose_s_broker_admits_only_gaze_and_home_assistant_with_their_passwords() {
    let test = "compose_s_broker_admits_only_gaze_and_home_assistant_with_their_passwords";
    let Some(bin) = mosquitto_bin() else {
        assert!(std::env::var_os("CI").is_none(), "{test}: mosquitto is not installed");
        eprintln!("SKIPPED {test}: mosquitto is not installed (bash scripts/install-debian-deps.sh)");
        return;
    };
    let root = tempfile::tempdir().unwrap();
    // Started as root, Mosquitto drops to the user `mosquitto`, which must reach its files.
    std::fs::set_permissions(root.path(), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let secrets = root.path().join("secrets");
    write_secret(&secrets, "mqtt_gaze_password", "gaze-secret-4711");
    write_secret(&secrets, "mqtt_homeassistant_password", "ha-secret-0815");
    let broker = shipped_broker(root.path(), &bin);

    // Before: `allow_anonymous true`; an anonymous publish to instruction/set moved the arm.
    let anon = connect_as(broker.port, None);
    assert!(anon.is_err(), "an anonymous client was let in");
    eprintln!("anonymous: {}", anon.unwrap_err());
    assert!(connect_as(broker.port, Some(("gaze", "wrong"))).is_err(), "a wrong password was let in");
    assert_eq!(connect_as(broker.port, Some(("homeassistant", "ha-secret-0815"))), Ok(()));

    // gaze, as compose starts it: its user name and its password from the secret's file.
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], Some(("homeassistant", "ha-secret-0815")));
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let mqtt =
        format!("[mqtt]\nurl = \"mqtt://127.0.0.1:{}\"\nstate_interval_s = 0.2\nreconnect_max_s = 2.0\n", broker.port);
    let pw_file = secrets.join("mqtt_gaze_password");
    let g = Gaze::start(
        dir.path(),
        &config_toml(&models, &mqtt),
        &[
            ("GAZE_MQTT__USERNAME", "gaze"),
            ("GAZE_MQTT__PASSWORD_FILE", pw_file.to_str().unwrap()),
            ("GAZE_MQTT__NODE_ID", "gaze"),
        ],
    );
    ha.wait("gaze online through the logged-in broker", 0, "gaze/gaze/availability", LONG, |m| m.text() == "online");
    // Home Assistant's press reaches it.
    ha.publish("gaze/gaze/instruction/set", b"look at the clock", false);
    wait_for("a look from Home Assistant", LONG, || {
        g.get("/api/v1/looks")["looks"].as_array().is_some_and(|l| !l.is_empty())
    });
    assert!(!g.output().contains("gaze-secret-4711"), "the password is in the log");
}

/// Item 3: the node id changes (before the fix: a container's host name, new at every
/// `docker compose up --force-recreate`): the daemon clears what the old node left, so Home
/// Assistant keeps one device, not a new one beside an offline one with 23 documents.
#[test]
fn a_changed_node_id_clears_the_old_node_s_documents() {
    let Some(broker) = broker_or_skip("a_changed_node_id_clears_the_old_node_s_documents", &[]) else {
        return;
    };
    let ha = Listener::connect(broker.port, &["homeassistant/#", "gaze/#"], None);
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let section = |node: &str| {
        format!(
            "[mqtt]\nurl = \"{}\"\nnode_id = \"{node}\"\nstate_interval_s = 0.2\nreconnect_max_s = 2.0\n",
            broker.url()
        )
    };
    let docs = |l: &Listener, node: &str| -> usize {
        let mut kept = std::collections::BTreeMap::new();
        for m in l.all() {
            let parts: Vec<&str> = m.topic.split('/').collect();
            if parts.len() == 5 && parts[0] == "homeassistant" && parts[2] == node && parts[4] == "config" {
                kept.insert(m.topic.clone(), !m.payload.is_empty());
            }
        }
        kept.values().filter(|v| **v).count()
    };
    let mut g = Gaze::start(dir.path(), &config_toml(&models, &section("3f2a9c1d0b7e")), &[]);
    wait_for("the first node's documents", LONG, || docs(&ha, "3f2a9c1d0b7e") >= 23);
    g.stop();
    ha.wait("the first node offline", 0, "gaze/3f2a9c1d0b7e/availability", LONG, |m| m.text() == "offline");

    // Re-created with another id: the same volume (model.dir), the record of the old node.
    let _g = Gaze::start(dir.path(), &config_toml(&models, &section("gaze")), &[]);
    wait_for("the new node's documents", LONG, || docs(&ha, "gaze") >= 23);
    wait_for("the old node's documents cleared", LONG, || docs(&ha, "3f2a9c1d0b7e") == 0);
    ha.wait("the old availability cleared", 0, "gaze/3f2a9c1d0b7e/availability", LONG, |m| m.payload.is_empty());
    // What Home Assistant finds when it (re)subscribes: one device.
    // (Subscribed in this order, the retained availabilities come before the documents.)
    let fresh = Listener::connect(broker.port, &["gaze/+/availability", "homeassistant/#"], None);
    wait_for("the retained documents", LONG, || docs(&fresh, "gaze") >= 23);
    assert!(fresh.last("gaze/gaze/availability").is_some_and(|m| m.text() == "online"));
    assert_eq!(docs(&fresh, "3f2a9c1d0b7e"), 0, "the old node's documents are still retained");
    assert!(fresh.last("gaze/3f2a9c1d0b7e/availability").is_none(), "the old node's availability is retained");
}
