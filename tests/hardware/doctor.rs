//! `gaze doctor` against the firmware emulator: an arm whose angles cannot be read fails,
//! a port held by a running daemon is asked about through the daemon, and what was moved
//! to quarantine is listed.

use std::sync::Arc;
use std::time::Duration;

use gaze::arm::mycobot::{codec, Emulator, EmulatorOptions, MyCobotConfig, MyCobotDriver};
use gaze::arm::ArmStatus;
use gaze::cli::doctor::{run_with, Check, DoctorOptions};
use gaze::config::{ArmKind, CameraKind, Config, VlmKind};

fn mycobot_config(port: &std::path::Path, models: &std::path::Path) -> Config {
    let mut cfg = Config::default();
    cfg.arm.kind = ArmKind::Mycobot;
    cfg.arm.mycobot = MyCobotConfig {
        port: port.to_str().unwrap().into(),
        settle_ms: Some(0),
        read_timeout_ms: 100,
        ..MyCobotConfig::default()
    };
    cfg.camera.kind = CameraKind::Http;
    cfg.camera.http = Some(toml::from_str("url = \"http://127.0.0.1:9/none\"\ntimeout_ms = 200").unwrap());
    cfg.vlm.kind = VlmKind::Oracle;
    cfg.model.dir = models.to_path_buf();
    cfg
}

fn find<'a>(checks: &'a [Check], what: &str) -> &'a Check {
    checks.iter().find(|c| c.what == what).unwrap_or_else(|| panic!("no {what} check in {checks:?}"))
}

#[test]
fn an_arm_whose_angles_cannot_be_read_fails_the_check() {
    let dir = tempfile::tempdir().unwrap();
    let (emu, port) = Emulator::spawn(EmulatorOptions::default()).unwrap();
    let cfg = mycobot_config(&port, dir.path());
    let arm = find(&run_with(&cfg, &DoctorOptions::default()), "arm").clone();
    assert!(arm.ok, "{arm:?}");
    emu.control().set_mute(Some(codec::cmd::GET_ANGLES));
    let arm = find(&run_with(&cfg, &DoctorOptions::default()), "arm").clone();
    assert!(!arm.ok, "an arm with unreadable angles passed: {arm:?}");
    assert!(arm.detail.contains("angles are unreadable"), "{arm:?}");
}

#[test]
fn a_port_held_by_the_daemon_is_asked_about_through_the_daemon() {
    let dir = tempfile::tempdir().unwrap();
    let (emu, port) =
        Emulator::spawn(EmulatorOptions { initial_angles: [12.0, 3.0, -4.0, -5.0, 0.0, 0.0], ..Default::default() })
            .unwrap();
    let cfg = mycobot_config(&port, dir.path());
    let driver = MyCobotDriver::spawn(cfg.arm.mycobot.clone()).unwrap();
    assert_eq!(driver.wait_online(Duration::from_secs(5)), ArmStatus::Online);

    // Held by a program that is not a gaze daemon: say so, and what to do.
    let opts = DoctorOptions { url: Some("http://127.0.0.1:9".into()) };
    let arm = find(&run_with(&cfg, &opts), "arm").clone();
    assert!(!arm.ok, "{arm:?}");
    assert!(arm.detail.contains("held by another program") && arm.detail.contains("--url"), "{arm:?}");

    // Held by a running daemon: its state says how the arm is.
    let mut dcfg = Config::default();
    dcfg.server.bind = "127.0.0.1:0".into();
    dcfg.model.dir = dir.path().join("daemon-models");
    dcfg.model.train_on_start = false;
    dcfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    let world = gaze::sim::SimWorld::new(&dcfg.sim, Arc::new(gaze::sim::clock::WallClock::new())).unwrap();
    let scene = world.scene.clone();
    let world = world.shared();
    let vlm = gaze::vlm::oracle::OracleVlm::new(&scene, dcfg.vlm.oracle.clone()).unwrap();
    let brain = Box::new(
        gaze::service::brain::spnpb::SpnpbBrain::open(
            &dcfg.model.dir,
            dcfg.vlm.oracle.dim,
            dcfg.spnpb.clone(),
            dcfg.arm.limits.clone(),
        )
        .unwrap(),
    );
    let parts = gaze::service::ServiceParts {
        arm: Box::new(driver),
        camera: Box::new(gaze::sim::camera::SimCamera::new(world.clone())),
        vlm: Box::new(vlm),
        brain,
        arm_model: gaze::kinematics::ArmModel::default(),
        sim: None,
    };
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(gaze::daemon::Daemon::start(dcfg, parts)).unwrap();
    let core = daemon.core();
    let t = std::time::Instant::now();
    while core.arm.snapshot().measured.is_none() || core.camera.latest().is_none() {
        assert!(t.elapsed() < Duration::from_secs(10), "the daemon never read the arm and the camera");
        std::thread::sleep(Duration::from_millis(20));
    }
    let opts = DoctorOptions { url: Some(daemon.url()) };
    let checks = run_with(&cfg, &opts);
    let arm = find(&checks, "arm");
    assert!(arm.ok, "{arm:?}");
    assert!(arm.detail.contains("holds the port (asked it instead)") && arm.detail.contains("12.00"), "{arm:?}");
    let camera = find(&checks, "camera");
    assert!(camera.ok && camera.detail.contains("asked it instead"), "{camera:?}");
    // The daemon's arm unreadable: a failure, as above.
    emu.control().set_mute(Some(codec::cmd::GET_ANGLES));
    std::thread::sleep(Duration::from_millis(2500));
    let arm = find(&run_with(&cfg, &opts), "arm").clone();
    assert!(!arm.ok, "{arm:?}");
    rt.block_on(daemon.stop()).unwrap();
}

#[test]
fn what_was_moved_to_quarantine_is_listed() {
    let dir = tempfile::tempdir().unwrap();
    let (_emu, port) = Emulator::spawn(EmulatorOptions::default()).unwrap();
    let cfg = mycobot_config(&port, dir.path());
    let checks = run_with(&cfg, &DoctorOptions::default());
    assert!(find(&checks, "quarantine").ok);
    assert!(!checks.iter().any(|c| c.warn), "{checks:?}");
    let q = dir.path().join("quarantine");
    let f = dir.path().join("old.safetensors");
    std::fs::write(&f, b"truncated").unwrap();
    gaze::store::quarantine::move_aside(&q, &f, "checkpoint does not load: truncated").unwrap();
    let checks = run_with(&cfg, &DoctorOptions::default());
    let w: Vec<&Check> = checks.iter().filter(|c| c.warn).collect();
    assert_eq!(w.len(), 1, "{checks:?}");
    assert!(w[0].ok && w[0].detail.contains("old.safetensors") && w[0].detail.contains("does not load"), "{w:?}");
}
