//! The daemon with the product's own parts (`build_parts`: simulator, oracle, SPNPB brain):
//! a first start trains a model by itself, and `/look` then points the simulated camera
//! at the named object.

use std::time::{Duration, Instant};

use gaze::api::daemon::Daemon;
use gaze::config::Config;
use serde_json::{json, Value};

#[test]
fn first_start_trains_a_model_and_look_finds_the_mug() {
    let _ = tracing_subscriber::fmt().with_test_writer().with_env_filter("info").try_init();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = dir.path().join("models");
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
    let world = parts.sim.clone().expect("the default arm is the simulator");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(Daemon::start(cfg, parts)).expect("daemon starts");
    let base = daemon.url();
    let http: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let get =
        |path: &str| -> Value { http.get(&format!("{base}{path}")).call().unwrap().body_mut().read_json().unwrap() };

    // The bootstrap records six trials in a simulated copy of the room and trains.
    let start = Instant::now();
    loop {
        let pb = get("/api/v1/pb");
        if pb["model"].is_string() && pb["trained"].as_array().is_some_and(|t| t.len() == 6) {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(240), "no model after {:?}: {pb}", start.elapsed());
        std::thread::sleep(Duration::from_millis(500));
    }
    let trials = get("/api/v1/trials");
    assert_eq!(trials["trials"].as_array().map(Vec::len), Some(6), "{trials}");

    let mut r = http
        .post(&format!("{base}/api/v1/look"))
        .header("content-type", "application/json")
        .send_json(json!({"instruction": "find the mug"}))
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: Value = r.body_mut().read_json().unwrap();
    assert_eq!(body["model"], "bootstrap", "{body}");
    let snapshot = body["snapshot_url"].as_str().expect("a snapshot url").to_string();

    let distances = world.lock().unwrap().sight_distances();
    let nearest = distances.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    assert_eq!(nearest.0, "mug", "the camera's line of sight passes nearest the mug: {distances:?} ({body})");
    eprintln!("line-of-sight distances after \"find the mug\": {distances:?}");

    let mut jpeg = http.get(&format!("{base}{snapshot}")).call().unwrap();
    assert_eq!(jpeg.headers().get("content-type").unwrap(), "image/jpeg");
    let bytes = jpeg.body_mut().read_to_vec().unwrap();
    assert!(image::load_from_memory(&bytes).is_ok());
    rt.block_on(daemon.stop()).expect("orderly stop");
}

#[test]
fn look_during_the_first_start_says_that_training_runs_and_when_it_ends() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = dir.path().join("models");
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    let parts = gaze::service::build_parts(&cfg).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(Daemon::start(cfg, parts)).expect("daemon starts");
    let core = daemon.core();
    let url = format!("{}/api/v1/look", daemon.url());
    let http: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let start = Instant::now();
    while !core.first_start.running() {
        assert!(start.elapsed() < Duration::from_secs(30), "the first start never began");
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut r = http
        .post(&url)
        .header("content-type", "application/json")
        .send_json(json!({"instruction": "find the mug"}))
        .unwrap();
    let body: Value = r.body_mut().read_json().unwrap();
    assert_eq!(r.status(), 409, "{body}");
    assert_eq!(body["error"]["code"], "no_model", "{body}");
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(msg.contains("the first start is"), "{msg}");
    assert!(msg.contains("/look works once it is done"), "{msg}");
    assert!(!msg.contains("POST /api/v1/train"), "{msg}");
    eprintln!("/look during the first start: {msg}");
    // Once a trial is done it can tell when the rest should be.
    loop {
        let mut r = http
            .post(&url)
            .header("content-type", "application/json")
            .send_json(json!({"instruction": "mug"}))
            .unwrap();
        let body: Value = r.body_mut().read_json().unwrap();
        let msg = body["error"]["message"].as_str().unwrap_or_default().to_string();
        if msg.contains(" in about ") || msg.contains("at most about") {
            eprintln!("later: {msg}");
            break;
        }
        assert!(r.status() == 409 && start.elapsed() < Duration::from_secs(120), "{body}");
        std::thread::sleep(Duration::from_millis(200));
    }
    rt.block_on(daemon.stop()).expect("orderly stop");
}
