//! The daemon with the real MyCobot driver behind it, against the firmware emulator on a
//! pseudo-terminal: poses whose frames hold `FE FE`, an arm lost mid-move, one lost
//! reply, stale state after a loss, the status LED.

use std::path::Path;
use std::thread;
use std::time::{Duration, Instant};

use gaze::arm::mycobot::MyCobotDriver;
use gaze::arm::mycobot::{BackoffConfig, Emulator, EmulatorControl, EmulatorOptions, LedConfig, MyCobotConfig};
use gaze::service::events::Event;
use serde_json::json;

use crate::support::{spawn_with, test_config, App, Options};

fn driver_config(path: &Path) -> MyCobotConfig {
    MyCobotConfig {
        port: path.to_str().unwrap().to_string(),
        settle_ms: Some(0),
        read_timeout_ms: 150,
        ack_timeout_ms: 60,
        heartbeat_ms: 100,
        reconnect: BackoffConfig { initial_ms: 30, max_ms: 200, max_ms_port_present: 200 },
        ..MyCobotConfig::default()
    }
}

/// A daemon driving the emulated arm (joint speed `dps` at speed 100).
fn spawn_mycobot(dps: f64, tweak: impl FnOnce(&mut gaze::config::Config)) -> (App, Emulator, EmulatorControl) {
    spawn_mycobot_at(None, dps, tweak)
}

fn spawn_mycobot_at(
    link: Option<std::path::PathBuf>,
    dps: f64,
    tweak: impl FnOnce(&mut gaze::config::Config),
) -> (App, Emulator, EmulatorControl) {
    let (emu, path) =
        Emulator::spawn(EmulatorOptions { link, max_speed_dps: dps, ..EmulatorOptions::default() }).unwrap();
    let ctl = emu.control();
    let driver = MyCobotDriver::spawn(driver_config(&path)).unwrap();
    assert_eq!(driver.wait_online(Duration::from_secs(5)), gaze::arm::ArmStatus::Online);
    let mut cfg = test_config();
    cfg.service.settle_ms = 50;
    tweak(&mut cfg);
    let app = spawn_with(Options { cfg, arm: Some(Box::new(driver)), ..Options::default() });
    app.wait_until("the arm online", Duration::from_secs(5), || app.core.arm.snapshot().online());
    (app, emu, ctl)
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 0.011)
}

#[test]
fn poses_whose_frames_hold_fe_fe_are_reached_and_read() {
    let (app, _emu, ctl) = spawn_mycobot(400.0, |_| {});
    // The poses of issue 16: −2.58° is `fe fe` on the wire, followed by bytes that look
    // like a LEN (0b, 03) and a command byte.
    for joints in [[-2.58, 30.0, -10.0, -5.0], [-2.58, 10.0, -0.06, -5.0]] {
        let r = app.post("/api/v1/pose", &json!({ "joints": joints }));
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let measured: Vec<f64> = serde_json::from_value(r.json()["joints"]["measured"].clone()).unwrap();
        assert!(close(&measured[..4], &joints), "{measured:?}");
        let state = app.get("/api/v1/state").json();
        assert_eq!(state["arm"]["status"]["online"], true, "{state}");
        let now: Vec<f64> = serde_json::from_value(state["arm"]["measured"].clone()).unwrap();
        assert!(close(&now[..4], &joints), "{now:?}");
        assert!(state["arm"]["reading_age_ms"].as_f64().is_some_and(|a| a < 1000.0), "{state}");
        assert!(close(&ctl.state().angles[..4], &joints));
    }
}

/// Posts a slow pose on a thread; returns (status, code, seconds from `since`).
fn post_pose_bg(app: &App, joints: [f64; 4], since: Instant) -> thread::JoinHandle<(u16, String, f64)> {
    let url = app.url("/api/v1/pose");
    let http = app.http.clone();
    thread::spawn(move || {
        let mut resp = http
            .post(&url)
            .header("content-type", "application/json")
            .send(serde_json::to_vec(&json!({ "joints": joints })).unwrap().as_slice())
            .unwrap();
        let status = resp.status().as_u16();
        let body: serde_json::Value = serde_json::from_slice(&resp.body_mut().read_to_vec().unwrap()).unwrap();
        (status, body["error"]["code"].as_str().unwrap_or("").to_string(), since.elapsed().as_secs_f64())
    })
}

fn lost_mid_move(lose: impl FnOnce(&EmulatorControl)) -> (f64, f64, f64) {
    // 20°/s: a 100° move takes 5 s. The move timeout is the largest the configuration
    // allows, so a request that waited for it would outlive the HTTP client's 60 s.
    let (app, _emu, ctl) = spawn_mycobot(20.0, |c| c.service.move_timeout_s = 600.0);
    let t0 = Instant::now();
    let first = post_pose_bg(&app, [100.0, 0.0, -10.0, -5.0], t0);
    app.wait_until("the arm moving", Duration::from_secs(5), || ctl.state().angles[0] > 1.0);
    let second = post_pose_bg(&app, [-100.0, 0.0, -10.0, -5.0], t0);
    app.wait_until("the second pose queued", Duration::from_secs(5), || app.core.motion.waiting() == 1);
    let lost = t0.elapsed().as_secs_f64();
    lose(&ctl);
    let (s1, c1, t1) = first.join().unwrap();
    let (s2, c2, t2) = second.join().unwrap();
    assert_eq!((s1, c1.as_str()), (503, "arm_offline"), "the request waiting for its move");
    assert_eq!((s2, c2.as_str()), (503, "arm_offline"), "the request queued behind it");
    let state = app.get("/api/v1/state").json();
    assert_eq!(state["arm"]["status"]["online"], false, "{state}");
    // Nothing stale: no motion, no reading of an arm that is not there.
    assert_eq!(state["arm"]["moving"], false, "{state}");
    assert!(state["arm"]["measured"].is_null() && state["arm"]["reading_age_ms"].is_null(), "{state}");
    (lost, t1 - lost, t2 - lost)
}

#[test]
fn an_arm_unplugged_mid_move_ends_the_waiting_requests_with_503_at_once() {
    let (at, first, second) = lost_mid_move(|ctl| ctl.unplug());
    println!(
        "unplugged at {at:.2} s: the moving request got 503 after {first:.3} s, the queued one after {second:.3} s"
    );
}

#[test]
fn an_arm_gone_silent_mid_move_ends_the_waiting_requests_with_503() {
    let (at, first, second) = lost_mid_move(|ctl| ctl.set_silent(true));
    println!("silent at {at:.2} s: the moving request got 503 after {first:.3} s, the queued one after {second:.3} s");
}

#[test]
fn one_lost_reply_does_not_mark_the_arm_offline() {
    let (app, _emu, ctl) = spawn_mycobot(400.0, |_| {});
    let mut events = app.core.events.subscribe();
    for _ in 0..5 {
        ctl.drop_next_replies(1);
        thread::sleep(Duration::from_millis(300));
    }
    while let Ok(e) = events.try_recv() {
        assert!(!matches!(e, Event::ArmOffline { .. }), "one lost reply marked the arm offline: {e:?}");
    }
    assert!(app.core.arm.snapshot().online());
    let r = app.post("/api/v1/pose", &json!({ "joints": [5.0, 0.0, -1.0, -1.0] }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
}

#[test]
fn readings_of_a_lost_arm_are_not_shown_for_the_next_one() {
    let dir = tempfile::tempdir().unwrap();
    let (app, emu, ctl) = spawn_mycobot_at(Some(dir.path().join("ttyARM")), 400.0, |_| {});
    let r = app.post("/api/v1/pose", &json!({ "joints": [40.0, 10.0, -5.0, -5.0] }));
    assert_eq!(r.status, 200);
    let path = emu.path().to_path_buf();
    ctl.unplug();
    assert!(ctl.wait_plug_settled(Duration::from_secs(2)));
    app.wait_until("offline", Duration::from_secs(5), || !app.core.arm.snapshot().online());
    let state = app.get("/api/v1/state").json();
    assert!(state["arm"]["measured"].is_null(), "{state}");
    assert_eq!(state["arm"]["moving"], false);
    // Another arm at the same port, standing elsewhere.
    drop(emu);
    let (other, _) = Emulator::spawn(EmulatorOptions {
        link: Some(path),
        initial_angles: [-20.0, 5.0, -3.0, -2.0, 0.0, 0.0],
        ..EmulatorOptions::default()
    })
    .unwrap();
    app.wait_until("online again", Duration::from_secs(5), || app.core.arm.snapshot().online());
    // From now on every reading is the new arm's.
    for _ in 0..20 {
        let state = app.get("/api/v1/state").json();
        if let Some(m) = state["arm"]["measured"].as_array() {
            let m: Vec<f64> = m.iter().map(|v| v.as_f64().unwrap()).collect();
            assert!(close(&m[..4], &[-20.0, 5.0, -3.0, -2.0]), "an old reading after the reconnect: {m:?}");
        }
        thread::sleep(Duration::from_millis(20));
    }
    drop(other);
}

#[test]
fn the_led_shows_moving_learning_and_error() {
    let (app, _emu, ctl) = spawn_mycobot(40.0, |_| {});
    let led = LedConfig::default();
    let shows = |c: [u8; 3]| ctl.state().led == Some(c);
    app.wait_until("idle colour", Duration::from_secs(3), || shows(led.idle));
    let url = app.url("/api/v1/pose");
    let http = app.http.clone();
    let mover = thread::spawn(move || {
        http.post(&url)
            .header("content-type", "application/json")
            .send(br#"{"joints":[60.0,0.0,-1.0,-1.0]}"#.as_slice())
            .unwrap()
            .status()
            .as_u16()
    });
    app.wait_until("moving colour", Duration::from_secs(3), || shows(led.moving));
    assert_eq!(mover.join().unwrap(), 200);
    app.wait_until("idle colour after the move", Duration::from_secs(3), || shows(led.idle));
    // Recording a trial: the learning colour.
    let r = app.post("/api/v1/trials", &json!({ "name": "led", "seconds": 1.5 }));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    app.wait_until("learning colour", Duration::from_secs(3), || shows(led.learning));
    app.wait_job(r.json()["job"].as_u64().unwrap(), Duration::from_secs(20));
    app.wait_until("idle colour after the trial", Duration::from_secs(3), || shows(led.idle));
    // The camera offline: the error colour until it is back.
    app.camera_offline.store(true, std::sync::atomic::Ordering::SeqCst);
    app.wait_until("error colour", Duration::from_secs(5), || shows(led.error));
    app.camera_offline.store(false, std::sync::atomic::Ordering::SeqCst);
    app.wait_until("idle colour again", Duration::from_secs(5), || shows(led.idle));
}

/// The figures of issue 16's closing note, with the default driver and service settings
/// (read timeout 200 ms, max_failures 3, M5 settle 500 ms, reconnect 250 ms–5 s / 1 s).
/// A measurement, not a check: `cargo test --test api figures -- --ignored --nocapture`.
#[test]
#[ignore = "measurement: cargo test --test api figures -- --ignored --nocapture"]
fn figures_with_the_default_settings() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyARM");
    let (emu, path) =
        Emulator::spawn(EmulatorOptions { link: Some(link), max_speed_dps: 20.0, ..Default::default() }).unwrap();
    let ctl = emu.control();
    let driver =
        MyCobotDriver::spawn(MyCobotConfig { port: path.to_str().unwrap().into(), ..MyCobotConfig::default() })
            .unwrap();
    assert_eq!(driver.wait_online(Duration::from_secs(5)), gaze::arm::ArmStatus::Online);
    let app = spawn_with(Options { arm: Some(Box::new(driver)), ..Options::default() });
    app.wait_until("online", Duration::from_secs(5), || app.core.arm.snapshot().online());
    for (what, lose, back) in [
        (
            "unplugged",
            (|c: &EmulatorControl| c.unplug()) as fn(&EmulatorControl),
            (|c: &EmulatorControl| c.replug()) as fn(&EmulatorControl),
        ),
        ("silent", |c: &EmulatorControl| c.set_silent(true), |c: &EmulatorControl| c.set_silent(false)),
    ] {
        for hold_s in [1.0, 10.0] {
            let t0 = Instant::now();
            let first = post_pose_bg(&app, [if hold_s > 5.0 { -100.0 } else { 100.0 }, 0.0, -10.0, -5.0], t0);
            app.wait_until("moving", Duration::from_secs(5), || app.core.arm.snapshot().moving);
            thread::sleep(Duration::from_millis(300));
            let lost = Instant::now();
            lose(&ctl);
            let (status, code, _) = first.join().unwrap();
            let to_503 = lost.elapsed().as_secs_f64();
            thread::sleep(Duration::from_secs_f64(hold_s));
            let t = Instant::now();
            back(&ctl);
            app.wait_until("online again", Duration::from_secs(30), || app.core.arm.snapshot().online());
            let recovered = t.elapsed().as_secs_f64();
            app.wait_until("a reading", Duration::from_secs(5), || app.core.arm.snapshot().measured.is_some());
            println!(
                "{what}: the waiting /pose got {status} {code} {:.3} s after the loss; back {hold_s:.0} s later: online {recovered:.2} s after",
                to_503
            );
        }
    }
}
