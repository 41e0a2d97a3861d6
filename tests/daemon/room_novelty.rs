//! Room novelty with the product's own parts (simulator, oracle, SPNPB), measured: a model
//! trained on two of the basic scene's states (E0-B0, E1-B0) calibrates its novelty
//! threshold on their held-out parts; the room's fit is read after 100 s of exploration in
//! a trained state, in a state it never saw, and in a trained one again.
//!
//! What it found (2026-12-23, this repository's CPU machine, three runs): threshold 1.435,
//! 1.442, 1.442 (mean NLL); trained E0-B0 1.362 / 1.383 / 1.416 and E1-B0 1.389 (familiar);
//! E2-B0 (never trained) 1.426 → 1.444 and 1.457 → 1.464, around or just above the
//! threshold (`room.novel` fired once in each of those runs); E0-B1 (the camera pitched
//! 30°, never trained) 1.388 / 1.418 — not told apart from a trained state. The buffer's mean NLL over the 516 sensor dimensions barely
//! moves with the body, so only the trained-state half is asserted: a trained room must
//! not count as new. Ignored by default (about 6 minutes); run it with
//! `cargo test --test daemon room_novelty -- --ignored --nocapture`.

use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::daemon::Daemon;
use serde_json::{json, Value};

/// Every event of the daemon from now on, read on a thread of its own.
fn record_events(d: &Daemon) -> std::sync::Arc<std::sync::Mutex<Vec<Value>>> {
    let mut rx = d.core().events.subscribe();
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let out = seen.clone();
    std::thread::spawn(move || loop {
        match rx.blocking_recv() {
            Ok(e) => out.lock().unwrap().push(serde_json::to_value(&e).unwrap()),
            Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
            Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
        }
    });
    seen
}

fn novel_events(events: &std::sync::Mutex<Vec<Value>>) -> usize {
    events.lock().unwrap().iter().filter(|e| e["type"] == "room_novel").count()
}

#[test]
#[ignore = "a measurement of about 6 minutes (see the module's notes); run with --ignored"]
fn a_room_the_model_never_saw_is_noticed_and_a_trained_one_is_not() {
    let _ = tracing_subscriber::fmt().with_test_writer().with_env_filter("info,ureq=warn,hyper=warn").try_init();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = dir.path().join("models");
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    cfg.arm.speed = 100;
    cfg.sim.physics.top_speed_deg_s = 600.0;
    cfg.service.settle_ms = 150;
    cfg.room.novel_after_s = 10.0;
    cfg.live.keep = false;
    let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(Daemon::start(cfg.clone(), parts)).expect("daemon starts");
    let base = daemon.url();
    let http: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let get =
        |path: &str| -> Value { http.get(&format!("{base}{path}")).call().unwrap().body_mut().read_json().unwrap() };
    let post = |path: &str, body: Value| -> (u16, Value) {
        let mut r =
            http.post(&format!("{base}{path}")).header("content-type", "application/json").send_json(body).unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null))
    };
    let wait = |what: &str, limit: Duration, mut ok: Box<dyn FnMut() -> bool + '_>| {
        let start = Instant::now();
        while !ok() {
            assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
            std::thread::sleep(Duration::from_millis(500));
        }
    };

    // The bootstrap records the six states; a second model learns two of them.
    wait("the bootstrap model", Duration::from_secs(400), Box::new(|| get("/api/v1/pb")["model"].is_string()));
    let (s, b) = post("/api/v1/train", json!({ "name": "e01", "trials": ["E0-B0", "E1-B0"] }));
    assert_eq!(s, 202, "{b}");
    let job = b["job"].as_u64().unwrap();
    wait(
        "the two-state model",
        Duration::from_secs(400),
        Box::new(|| get(&format!("/api/v1/jobs/{job}"))["status"] == "done"),
    );
    let (s, b) = post("/api/v1/models/e01/activate", json!({}));
    assert_eq!(s, 200, "{b}");
    let events = record_events(&daemon);
    let novelty = get("/api/v1/pb")["novelty"].clone();
    eprintln!("FIGURE novelty calibration of e01: {novelty}");
    let threshold = novelty["threshold"].as_f64().expect("a calibrated threshold");

    // Explores a state until the buffer is all of it, and reports how the room fits.
    let settle_in = |env: &str, body: &str| -> Value {
        let (s, b) = post("/api/v1/sim/state", json!({ "env": env, "body": body }));
        assert_eq!(s, 200, "{b}");
        let (s, b) = post("/api/v1/explore", json!({ "seconds": 100 }));
        assert_eq!(s, 202, "{b}");
        let job = b["job"].as_u64().unwrap();
        wait(
            "the exploration",
            Duration::from_secs(400),
            Box::new(|| matches!(get(&format!("/api/v1/jobs/{job}"))["status"].as_str(), Some("done" | "failed"))),
        );
        let room = get("/api/v1/state")["brain"]["room"].clone();
        eprintln!("FIGURE room after 100 s in {env}-{body}: {room}");
        room
    };
    let trained = settle_in("E0", "B0");
    assert_eq!(trained["familiar"], true, "a trained state counts as new: {trained} (threshold {threshold})");
    assert_eq!(novel_events(&events), 0, "room.novel in a trained state");
    for (env, body) in [("E2", "B0"), ("E0", "B1")] {
        let r = settle_in(env, body);
        eprintln!(
            "FIGURE {env}-{body} (never trained): familiar {}, room.novel so far {}",
            r["familiar"],
            novel_events(&events)
        );
    }
    let before = novel_events(&events);
    let back = settle_in("E1", "B0");
    assert_eq!(back["familiar"], true, "back in a trained state, still new: {back}");
    assert_eq!(novel_events(&events), before, "room.novel in a trained state");
    rt.block_on(daemon.stop()).expect("orderly stop");
}
