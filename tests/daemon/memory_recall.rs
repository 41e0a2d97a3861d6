//! The visual memory's measurement (issue 35): after a patrol over the simulated room,
//! each object seen in it is asked for by name; is the memory's top-1 frame one that shows
//! it (the simulator's ground truth: the object's share of the picture at that stop), and
//! how old is it. The daemon runs the product's parts (simulator, oracle, SPNPB brain after
//! a short first start, so a question is scored by the same calibration as a look's
//! `found`). Two patrols: one in E0, then the room changes to E1 (every object moves one
//! place along) and the patrol runs again, so the memory also holds frames showing each
//! object where it no longer is: the top-1 must be the newest that shows it, from the last
//! patrol. Target: ≥ 90 % (it prints the figure; `cargo test --test daemon memory_recall::
//! -- --nocapture`).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::daemon::Daemon;
use serde_json::{json, Value};

/// An object covering at least this share of a stop's picture counts as shown there.
const SHOWN: f32 = 0.01;

#[test]
fn memory_top1_after_a_patrol_shows_the_named_object() {
    let _ = tracing_subscriber::fmt().with_test_writer().with_env_filter("warn").try_init();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = dir.path().join("models");
    cfg.model.bootstrap_trial_s = 20.0;
    cfg.model.bootstrap_epochs = 40;
    cfg.model.estimate_poses = 0;
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    cfg.service.watch_pause_s = 0.5;
    cfg.service.settle_ms = 200;
    cfg.retrain.enabled = false;
    let parts = gaze::service::build_parts(&cfg).expect("the default configuration builds");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let daemon = rt.block_on(Daemon::start(cfg.clone(), parts)).expect("daemon starts");
    let core = daemon.core();
    let base = daemon.url();
    let http: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let get =
        |path: &str| -> Value { http.get(&format!("{base}{path}")).call().unwrap().body_mut().read_json().unwrap() };
    let post = |path: &str, body: Value| -> (u16, Value) {
        let mut r = http.post(&format!("{base}{path}")).send_json(body).unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null))
    };

    let start = Instant::now();
    while !get("/api/v1/pb")["model"].is_string() {
        assert!(start.elapsed() < Duration::from_secs(900), "no model after {:?}", start.elapsed());
        std::thread::sleep(Duration::from_millis(500));
    }
    eprintln!("first start: {:.0} s", start.elapsed().as_secs_f64());

    // The stops: the base turned all round, the camera on the desk.
    let stops: Vec<[f64; 4]> = (0..16).map(|i| [-150.0 + 20.0 * i as f64, -15.0, -12.0, -12.0]).collect();
    // What each stop shows (the simulator's ground truth), in one room state: the arm
    // held at the stop by a pose (which the memory does not remember), a frame taken
    // after it settled.
    let truth = |env: &str| -> Vec<BTreeMap<String, f32>> {
        let (s, _) = post("/api/v1/sim/state", json!({ "env": env }));
        assert_eq!(s, 200);
        stops
            .iter()
            .map(|j| {
                let (s, v) = post("/api/v1/pose", json!({ "joints": j }));
                assert_eq!(s, 200, "{v}");
                let shot =
                    rt.block_on(core.camera.frame_after(tokio::time::Instant::now(), Duration::from_secs(5))).unwrap();
                shot.frame.sim.as_ref().unwrap().shares().into_iter().collect()
            })
            .collect()
    };
    let truth_e0 = truth("E0");
    for (i, j) in stops.iter().enumerate() {
        let (s, v) = post("/api/v1/pose", json!({ "joints": j }));
        assert_eq!(s, 200, "{v}");
        let (s, v) = post("/api/v1/presets", json!({ "name": format!("stop {i}") }));
        assert_eq!(s, 201, "{v}");
    }
    let names: Vec<String> = (0..stops.len()).map(|i| format!("stop {i}")).collect();
    let (s, v) = post("/api/v1/patrols", json!({ "name": "round", "stops": names, "dwell_s": 1.0 }));
    assert_eq!(s, 201, "{v}");
    let run = |n: u64| {
        let (s, v) = post("/api/v1/patrols/round/run", json!({}));
        assert!(s == 200 || s == 202, "{s} {v}");
        let t0 = Instant::now();
        loop {
            let p = get("/api/v1/patrols/round");
            if p["runs"].as_u64() == Some(n) && p["state"] == "idle" {
                eprintln!("patrol run {n}: {:.0} s, {}", t0.elapsed().as_secs_f64(), p["last_result"]);
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(600), "patrol run {n} did not end: {p}");
            std::thread::sleep(Duration::from_millis(300));
        }
        rt.block_on(core.memory.flush(core.timing, Duration::from_secs(10)));
    };
    run(1);
    let first_patrol_end = core.memory.now(&core);
    let truth_e1 = truth("E1");
    run(2);
    let status = get("/api/v1/memory/status");
    eprintln!("memory: {status}");

    // Each object the last patrol saw, by name.
    let objects = ["mug", "headphones", "bottle", "tissue box", "clock"];
    let (mut asked, mut shows, mut newest, mut ages) = (0, 0, 0, Vec::new());
    for o in objects {
        let seen_last = truth_e1.iter().any(|t| t.get(o).copied().unwrap_or(0.0) >= SHOWN);
        if !seen_last {
            eprintln!("{o}: not in the last patrol's views");
            continue;
        }
        asked += 1;
        let a = get(&format!("/api/v1/memory?query={}&limit=5", o.replace(' ', "+")));
        let top = &a["frames"][0];
        let commanded: Vec<f64> =
            top["joints"]["commanded"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let stop = stops.iter().position(|s| s.iter().zip(&commanded).all(|(a, b)| (a - b).abs() < 0.01));
        let t = top["t"].as_f64().unwrap();
        let last = t > first_patrol_end;
        let truth = if last { &truth_e1 } else { &truth_e0 };
        let share = stop.map(|i| truth[i].get(o).copied().unwrap_or(0.0)).unwrap_or(0.0);
        let ok = share >= SHOWN;
        shows += usize::from(ok);
        newest += usize::from(ok && last);
        ages.push(top["age_s"].as_f64().unwrap());
        eprintln!(
            "{o}: top-1 frame {} at stop {stop:?} ({} patrol), share {share:.3}, seen {}, confidence {:.2}, {:.0} s old",
            top["id"],
            if last { "last" } else { "first" },
            top["seen"],
            top["confidence"].as_f64().unwrap(),
            top["age_s"].as_f64().unwrap()
        );
    }
    let rate = shows as f64 / asked.max(1) as f64;
    eprintln!(
        "memory top-1 shows the object: {shows}/{asked} ({:.0} %); from the last patrol: {newest}/{asked}; ages {:?} s",
        100.0 * rate,
        ages.iter().map(|a| a.round()).collect::<Vec<_>>()
    );
    assert!(asked >= 4, "the patrol saw only {asked} of the objects");
    assert!(rate >= 0.9, "memory top-1 showed the named object in {shows} of {asked} queries");
    assert!(newest as f64 >= 0.9 * asked as f64, "the top-1 was the last patrol's in {newest} of {asked}");
    rt.block_on(daemon.stop()).expect("orderly stop");
}
