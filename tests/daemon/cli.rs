//! The `gaze` binary as a new user meets it: run outside the checkout, piped into `head`,
//! with RUST_BACKTRACE=1 set, and `gaze train` writing to a log file.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::thread;

fn gaze() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gaze"))
}

#[test]
fn sim_render_works_outside_the_checkout() {
    let dir = tempfile::tempdir().unwrap();
    for scene in ["basic", "advanced"] {
        let out = gaze()
            .current_dir(dir.path())
            .args(["sim", "render", "--scene", scene, "--env", "E1", "--body", "B0", "--joints=30,-20,-10,-5"])
            .args(["-o", "view.png"])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{scene}: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
        assert!(stdout.contains(&format!("scene {scene} env E1")), "{stdout}");
        assert!(image::open(dir.path().join("view.png")).is_ok());
    }
    let out = gaze().current_dir(dir.path()).args(["sim", "render", "--scene", "kitchen"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("no scene named 'kitchen'") && stderr.contains("basic, advanced"), "{stderr}");
}

/// A daemon stand-in that answers one `POST /look`, then the snapshot once `go` says so.
fn fake_daemon(go: std::sync::mpsc::Receiver<()>) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    thread::spawn(move || {
        for stream in listener.incoming().take(2) {
            let mut s = stream.unwrap();
            let mut reader = BufReader::new(s.try_clone().unwrap());
            let mut request = String::new();
            reader.read_line(&mut request).unwrap();
            let mut len = 0;
            loop {
                let mut h = String::new();
                reader.read_line(&mut h).unwrap();
                if let Some(v) = h.to_ascii_lowercase().strip_prefix("content-length:") {
                    len = v.trim().parse().unwrap();
                }
                if h == "\r\n" || h.is_empty() {
                    break;
                }
            }
            let mut body = vec![0; len];
            reader.read_exact(&mut body).unwrap();
            let (ctype, reply) = if request.starts_with("POST") {
                let j = serde_json::json!({
                    "instruction": "find the mug", "joints": {"commanded": [1.0, 2.0, -3.0, -4.0]},
                    "predicted": {"score": 0.3, "sigma": 0.05}, "model": "m", "pb": [0.0, 0.0],
                    "timings": {"total_ms": 1.0}, "snapshot_url": "/api/v1/looks/1/snapshot.jpg"
                });
                ("application/json", j.to_string().into_bytes())
            } else {
                let _ = go.recv();
                ("image/jpeg", vec![0xFF, 0xD8, 0xFF, 0xD9])
            };
            let head = format!("HTTP/1.1 200 OK\r\ncontent-type: {ctype}\r\ncontent-length: {}\r\n\r\n", reply.len());
            s.write_all(head.as_bytes()).unwrap();
            s.write_all(&reply).unwrap();
        }
    });
    url
}

#[test]
fn a_closed_stdout_ends_gaze_look_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let (go, wait) = std::sync::mpsc::channel();
    let url = fake_daemon(wait);
    // `gaze look … | head -1`: the reader goes away after the first line.
    let mut child = gaze()
        .current_dir(dir.path())
        .args(["look", "find the mug", "--url", &url])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut first).unwrap();
    assert!(first.contains("looking at"), "{first}");
    // The pipe is closed now; "snapshot saved to …" comes after this.
    go.send(()).unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe"), "{stderr}");
}

#[test]
fn errors_are_messages_even_with_rust_backtrace_set() {
    let dir = tempfile::tempdir().unwrap();
    let out = gaze()
        .current_dir(dir.path())
        .env("RUST_BACKTRACE", "1")
        .args(["train", "--data", "nowhere", "--out", "m.safetensors"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("not a gaze dataset store"), "{stderr}");
    assert!(!stderr.contains("stack backtrace") && !stderr.contains("Stack backtrace"), "{stderr}");
    assert!(stderr.lines().count() < 8, "{stderr}");
}

#[test]
fn train_help_speaks_the_users_language_and_names_its_default_threads() {
    let out = gaze().args(["train", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(!help.contains("Store::"), "{help}");
    assert!(help.contains("[default: 1]"), "{help}");
}

#[test]
fn train_prints_progress_lines_when_not_on_a_terminal() {
    use gaze::spnpb::synthetic::SyntheticWorld;
    let dir = tempfile::tempdir().unwrap();
    let mut store = gaze::store::Store::create(dir.path().join("data"), 8).unwrap();
    store.import(&SyntheticWorld::new(8).dataset(&[("E0-B0", -1.0), ("E1-B0", 1.0)], 40, 1)).unwrap();
    drop(store);
    let out = gaze()
        .current_dir(dir.path())
        .args(["train", "--data", "data", "--out", "m.safetensors", "--epochs", "20"])
        .stdout(Stdio::piped())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let epochs: Vec<&str> = stdout.lines().filter(|l| l.trim_start().starts_with("epoch")).collect();
    assert!(epochs.len() >= 2, "no progress lines in a pipe: {stdout}");
    assert!(epochs[0].contains("/20"), "{stdout}");
}
