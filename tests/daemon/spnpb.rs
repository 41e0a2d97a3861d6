//! The daemon with the product's own parts (`build_parts`: simulator, oracle, SPNPB brain):
//! a first start trains a model by itself, and `/look` then points the simulated camera
//! at the named object; samples recorded live mean what the training samples mean; p is
//! stored with its model and comes back at the next start, and nothing sets it from the
//! simulator's room.

use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::daemon::Daemon;
use serde_json::{json, Value};

/// An object this close to the camera's line of sight is well inside the picture (a framed
/// look leaves it 30–60 mm off; at the basic scene's 400–600 mm the frame's half-width is
/// 230–350 mm, and its objects stand 400 mm and more apart). `found: true` must mean the
/// named object is within this and nearer the line of sight than any other. (It was 150 mm:
/// a wrong-p look with the faithful-loss model ended on the mug 155 mm off, the next object
/// 516 mm off, which the live benchmark's rule also counts as framed.)
const IN_VIEW_MM: f64 = 200.0;

/// Farther than this from the line of sight, an object is not what the view shows:
/// `found` must be false. Between the two, the view is ambiguous and nothing is asserted.
const OUT_OF_VIEW_MM: f64 = 300.0;

#[test]
fn first_start_trains_a_model_and_look_finds_the_mug() {
    // Info, but not every HTTP client line: a failure's message must fit CI's excerpt.
    let _ = tracing_subscriber::fmt().with_test_writer().with_env_filter("info,ureq=warn,hyper=warn").try_init();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = dir.path().join("models");
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
    let world = parts.sim.clone().expect("the default arm is the simulator");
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

    // The bootstrap records six trials in a simulated copy of the room and trains.
    let start = Instant::now();
    loop {
        let pb = get("/api/v1/pb");
        if pb["model"].is_string() && pb["trained"].as_array().is_some_and(|t| t.len() == 6) {
            break;
        }
        // A guard against a first start that never trains, not a speed check: the model was
        // ready after about 3.5 min (one minute recording, the rest training) on the 2-core
        // machine with a build beside it; more when other tests share it too.
        assert!(start.elapsed() < Duration::from_secs(900), "no model after {:?}: {pb}", start.elapsed());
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
    // The reply says whether the view seen shows it, and lists the views tried.
    assert_eq!(body["found"], true, "{body}");
    assert!(body["confidence"].as_f64().unwrap() >= 0.5, "{body}");
    let attempts = body["attempts"].as_array().unwrap();
    assert!((1..=3).contains(&attempts.len()), "{body}");

    // Closed loop: with a deliberately wrong p (another room's p_k) the first view may
    // miss; further attempts look elsewhere, and `found` says honestly what the camera saw.
    let post = |path: &str, body: Value| -> (u16, Value) {
        let mut r =
            http.post(&format!("{base}{path}")).header("content-type", "application/json").send_json(body).unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null))
    };
    let (mut missed_first, mut rescued) = (0, 0);
    for object in ["mug", "headphones", "bottle", "tissue box", "clock"] {
        let (status, _) = post("/api/v1/pb/reset", json!({"trial": "E2-B1"}));
        assert_eq!(status, 200);
        let (status, body) = post("/api/v1/look", json!({"instruction": format!("find the {object}")}));
        assert_eq!(status, 200, "{body}");
        let d = world.lock().unwrap().sight_distances();
        let off = d.iter().find(|(n, _)| n == object).unwrap().1;
        let attempts = body["attempts"].as_array().unwrap();
        assert!(attempts.len() <= 3, "{body}");
        if body["found"] == true {
            let nearest = d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
            assert!(
                off < IN_VIEW_MM && nearest.0 == object,
                "found: true, but the {object} is {off:.0} mm off the line of sight: {d:?} {body}"
            );
        }
        if attempts[0]["seen"]["found"] == false {
            missed_first += 1;
            if body["found"] == true {
                rescued += 1;
            }
        }
    }
    eprintln!("wrong p: {missed_first} first views missed, {rescued} of them found by a further attempt");
    assert!(missed_first >= 1, "with another room's p no first view missed: the test shows nothing");
    assert!(rescued >= 1, "no further attempt found what the first view missed");

    // A trial recorded live pairs each u with the view u produced, as the training
    // collection does: |u − θ| distributed like the bootstrap trials'.
    let r = http
        .post(&format!("{base}/api/v1/trials"))
        .header("content-type", "application/json")
        .send_json(json!({"name": "live", "seconds": 20.0}))
        .unwrap();
    assert_eq!(r.status(), 202);
    let start = Instant::now();
    while !get("/api/v1/trials")["trials"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["name"] == "live" && t["recording"] == false)
    {
        assert!(start.elapsed() < Duration::from_secs(60), "the trial did not end");
        std::thread::sleep(Duration::from_millis(300));
    }
    rt.block_on(daemon.stop()).expect("orderly stop");

    let (store, _) = gaze::store::Store::open(cfg.model.dir.join("dataset")).unwrap();
    let gap = |name: &str| -> Vec<f32> {
        let mut g: Vec<f32> = store
            .trial(name)
            .unwrap()
            .samples
            .iter()
            .map(|s| (0..4).map(|j| (s.u[j] - s.joints[j]).abs()).fold(0.0, f32::max))
            .collect();
        g.sort_by(f32::total_cmp);
        g
    };
    let (live, trained) = (gap("live"), gap("E0-B0"));
    assert!(live.len() >= 5, "{} live samples", live.len());
    let q = |g: &[f32], f: f32| g[((g.len() - 1) as f32 * f) as usize];
    for f in [0.5, 0.9] {
        let (a, b) = (q(&live, f), q(&trained, f));
        eprintln!("|u − θ| at {f}: live {a:.3}°, training {b:.3}°");
        assert!(a <= 2.0 * b + 0.5 && b <= 2.0 * a + 0.5, "|u − θ| at quantile {f}: live {a}°, training {b}°");
    }
    assert!(q(&live, 1.0) < 5.0, "a live sample {}° off its target: taken in transit", q(&live, 1.0));

    // p is stored beside the model and comes back at the next start.
    let stored: Value =
        serde_json::from_slice(&std::fs::read(cfg.model.dir.join("bootstrap.pb.json")).unwrap()).unwrap();
    assert_eq!(stored["model"], "bootstrap", "{stored}");
    let p_at_start = |env: &str, body: &str, estimate: usize, drop_stored: bool| -> Value {
        if drop_stored {
            let _ = std::fs::remove_file(cfg.model.dir.join("bootstrap.pb.json"));
        }
        let mut c = cfg.clone();
        c.sim.env = env.into();
        c.sim.body = body.into();
        c.model.estimate_poses = estimate;
        let parts = gaze::service::build_parts(&c).unwrap();
        let d = rt.block_on(Daemon::start(c, parts)).unwrap();
        let url = d.url();
        let start = Instant::now();
        let pb = loop {
            let pb: Value = http.get(&format!("{url}/api/v1/pb")).call().unwrap().body_mut().read_json().unwrap();
            if pb["model"].is_string() {
                break pb;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "no model after a restart: {pb}");
            std::thread::sleep(Duration::from_millis(100));
        };
        rt.block_on(d.stop()).unwrap();
        pb
    };
    let restored = p_at_start("E0", "B0", 0, false);
    assert_eq!(restored["p"], stored["p"], "{restored}");
    assert_eq!(restored["source"], "restored", "{restored}");
    // Nothing reads the simulator's room to set p: without a stored p and without the
    // exploration that estimates it, p starts at the same value in E0-B0 and in E2-B1.
    let a = p_at_start("E0", "B0", 0, true);
    let b = p_at_start("E2", "B1", 0, true);
    assert_eq!(a["p"], b["p"], "E0-B0: {a}; E2-B1: {b}");
    assert_eq!(a["source"], "default", "{a}");

    // A look that arrives the moment the model is active takes the arm from the exploration
    // that estimates p; its views are evidence too, and p is still estimated.
    {
        let _ = std::fs::remove_file(cfg.model.dir.join("bootstrap.pb.json"));
        let mut c = cfg.clone();
        c.sim.env = "E1".into();
        let parts = gaze::service::build_parts(&c).unwrap();
        let d = rt.block_on(Daemon::start(c, parts)).unwrap();
        let url = d.url();
        let start = Instant::now();
        while !http.get(&format!("{url}/api/v1/pb")).call().unwrap().body_mut().read_json::<Value>().unwrap()["model"]
            .is_string()
        {
            assert!(start.elapsed() < Duration::from_secs(30), "no model after a restart");
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut r = http
            .post(&format!("{url}/api/v1/look"))
            .header("content-type", "application/json")
            .send_json(json!({"instruction": "find the mug"}))
            .unwrap();
        assert_eq!(r.status(), 200, "{:?}", r.body_mut().read_to_string());
        let pb = loop {
            let pb: Value = http.get(&format!("{url}/api/v1/pb")).call().unwrap().body_mut().read_json().unwrap();
            let source = pb["source"].as_str().unwrap_or_default().to_string();
            if source.starts_with("estimated:") || source.starts_with("evidence:") {
                break pb;
            }
            assert!(start.elapsed() < Duration::from_secs(120), "p was never estimated after an early look: {pb}");
            std::thread::sleep(Duration::from_millis(200));
        };
        eprintln!("p after a look at once: {pb}");
        rt.block_on(d.stop()).unwrap();
    }

    // With one attempt and another room's p, a view that misses is reported as a miss (the
    // search after a miss is off: it is tested in tests/api/search.rs and measured by
    // `gaze eval search`).
    let mut c = cfg.clone();
    c.spnpb.control.max_attempts = 1;
    c.spnpb.control.search.enabled = false;
    c.model.estimate_poses = 0;
    let parts = gaze::service::build_parts(&c).unwrap();
    let world = parts.sim.clone().unwrap();
    let d = rt.block_on(Daemon::start(c, parts)).unwrap();
    let url = d.url();
    let start = Instant::now();
    while !http.get(&format!("{url}/api/v1/pb")).call().unwrap().body_mut().read_json::<Value>().unwrap()["model"]
        .is_string()
    {
        assert!(start.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(100));
    }
    let post = |path: &str, body: Value| -> Value {
        let mut r =
            http.post(&format!("{url}{path}")).header("content-type", "application/json").send_json(body).unwrap();
        assert_eq!(r.status(), 200);
        r.body_mut().read_json().unwrap()
    };
    let mut misses = 0;
    for object in ["mug", "headphones", "bottle", "tissue box", "clock"] {
        post("/api/v1/pb/reset", json!({"trial": "E2-B1"}));
        let body = post("/api/v1/look", json!({"instruction": format!("find the {object}")}));
        let dists = world.lock().unwrap().sight_distances();
        let off = dists.iter().find(|(n, _)| n == object).unwrap().1;
        assert_eq!(body["attempts"].as_array().unwrap().len(), 1, "{body}");
        if off > OUT_OF_VIEW_MM {
            misses += 1;
            assert_eq!(
                body["found"], false,
                "the {object} is {off:.0} mm off the line of sight, yet the reply says found: {dists:?} {body}"
            );
        }
    }
    assert!(misses >= 1, "no look missed with another room's p: the honesty check saw no miss");
    rt.block_on(d.stop()).unwrap();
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
