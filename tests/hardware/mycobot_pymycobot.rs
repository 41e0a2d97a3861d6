//! The firmware emulator against the vendor's own client: pymycobot 4.0.7 drives
//! `gaze emulate mycobot` over a pseudo-terminal and must get what the firmware answers
//! (a reply to every call, so it neither waits 1.5 s nor sends a motion three times).
//!
//! The Python environment comes from `scripts/pymycobot-venv.sh` (`make test` runs it).
//! Where it cannot be made (no python3-venv, no network) the test says SKIPPED loudly; on
//! CI (`CI` set) or with `GAZE_REQUIRE_PYMYCOBOT=1` it fails instead.

use std::path::{Path, PathBuf};
use std::process::Command as Process;

use gaze::arm::mycobot::codec::{self, cmd, decode_requests, Command};
use gaze::arm::mycobot::{Emulator, EmulatorOptions};
use serde_json::Value;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The venv's python, made by the project's script; `Err` says why there is none.
fn python() -> Result<PathBuf, String> {
    let dir = repo().join("target/pymycobot-venv");
    let out = Process::new("bash")
        .arg(repo().join("scripts/pymycobot-venv.sh"))
        .arg(&dir)
        .output()
        .map_err(|e| format!("cannot run scripts/pymycobot-venv.sh: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "scripts/pymycobot-venv.sh failed: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(dir.join("bin/python"))
}

fn required() -> bool {
    std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false" && v != "0")
        || std::env::var("GAZE_REQUIRE_PYMYCOBOT").is_ok_and(|v| v == "1")
}

fn run_pymycobot(python: &Path, port: &Path) -> Vec<Value> {
    let script = repo().join("tests/pymycobot/drive_emulator.py");
    let out = Process::new(python).arg(&script).arg(port).output().expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "pymycobot script failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    stdout.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect()
}

#[test]
fn pymycobot_gets_a_reply_to_every_call() {
    let python = match python() {
        Ok(p) => p,
        Err(why) if !required() => {
            eprintln!("\n*** SKIPPED pymycobot_gets_a_reply_to_every_call: {why} ***");
            eprintln!("*** (set CI=1 or GAZE_REQUIRE_PYMYCOBOT=1 to make this a failure) ***\n");
            return;
        }
        Err(why) => panic!("the pymycobot environment is required here: {why}"),
    };
    let (emu, port) = Emulator::spawn(EmulatorOptions { max_speed_dps: 400.0, ..EmulatorOptions::default() }).unwrap();
    let ctl = emu.control();
    let results = run_pymycobot(&python, &port);
    let ret = |name: &str| -> Value {
        results.iter().find(|r| r["call"] == name).unwrap_or_else(|| panic!("no result for {name}"))["ret"].clone()
    };
    for r in &results {
        // pymycobot's answer to a missing reply is -1 (after 3 tries of 0.5 s each).
        assert_ne!(r["ret"], Value::from(-1), "{} got no reply: {r}", r["call"]);
        assert!(!r["ret"].is_null(), "{} returned None: {r}", r["call"]);
    }
    assert_eq!(ret("get_system_version"), Value::from(3.6));
    assert_eq!(ret("get_modify_version"), Value::from(1));
    assert_eq!(ret("get_basic_version"), Value::from(1.0));
    assert_eq!(ret("is_power_on"), Value::from(1));
    assert_eq!(ret("get_angles_start"), serde_json::json!([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    for motion in ["send_angles", "send_angle", "send_coords", "set_color", "power_on", "stop"] {
        assert_eq!(ret(motion), Value::from(1), "{motion}");
    }
    assert_eq!(ret("get_angles_after_send_angles"), serde_json::json!([-2.58, 30.0, -10.0, -5.0, 0.0, 0.0]));
    assert_eq!(ret("get_angles_after_send_angle"), serde_json::json!([12.5, 30.0, -10.0, -5.0, 0.0, 0.0]));
    let enc = (2048.0 + 12.5 / 360.0 * 4096.0_f64).round();
    assert_eq!(ret("get_encoder"), Value::from(enc as i64));
    assert_eq!(ret("get_encoders")[0], Value::from(enc as i64));
    assert_eq!(ret("get_coords").as_array().map(Vec::len), Some(6));
    assert_eq!(ret("is_in_position"), Value::from(1));
    assert_eq!(ret("get_error_information"), Value::from(0));
    assert_eq!(ret("release_all_servos_undamped"), Value::from(1));
    assert_eq!(ret("is_power_on_after_off"), Value::from(0));
    assert_eq!(ctl.state().led, Some([0, 0, 255]));
    assert_eq!(ctl.state().bad_frames, 0, "the emulator refused a frame pymycobot wrote");

    // Each call went out once: no call waited for a reply and retried.
    let frames = decode_requests(&ctl.received());
    let count = |code: u8| frames.iter().filter(|f| f.cmd == code).count();
    for code in [cmd::SEND_ANGLES, cmd::SEND_ANGLE, cmd::SEND_COORDS, cmd::SET_COLOR, cmd::GET_MODIFY_VERSION] {
        assert_eq!(count(code), 1, "{} written {} times", codec::command_name(code), count(code));
    }
    assert_eq!(count(cmd::GET_BASIC_VERSION), 1);
    assert_eq!(count(cmd::GET_ENCODER), 1);
    assert_eq!(count(cmd::RELEASE_ALL_SERVOS), 2);
    let sent: Vec<Command> = frames.iter().filter_map(|f| Command::parse(f).ok()).collect();
    assert!(sent.contains(&Command::send_angles_deg(&[-2.58, 30.0, -10.0, -5.0, 0.0, 0.0], 100).unwrap()));
    assert!(sent.contains(&Command::ReleaseAllServos { undamped: Some(true) }));
    let slowest = results.iter().map(|r| r["s"].as_f64().unwrap_or(f64::NAN)).fold(0.0, f64::max);
    println!("pymycobot 4.0.7: {} calls answered; slowest call {:.3} s", results.len(), slowest);
}
