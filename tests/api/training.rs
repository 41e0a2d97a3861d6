//! Exploration feeding the PB updater, trials → train → activate, PB reset, shutdown.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use serde_json::json;

use crate::support::*;

fn eager_updates() -> Options {
    Options {
        brain: Some(Box::new(|w, cfg| {
            let mut b = DoubleBrain::new(kinematic_planner(w, cfg));
            b.update_threshold = 5;
            b
        })),
        ..Options::default()
    }
}

#[test]
fn exploring_feeds_the_pb_updater_and_holds_other_motion_off() {
    let app = spawn_with(eager_updates());
    let r = app.post("/api/v1/explore", &json!({ "seconds": 8.0 }));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let job = r.json()["job"].as_u64().unwrap();
    // While it explores, looks and other explorations are refused with a reason.
    let busy = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!(busy.status, 409);
    assert_eq!(busy.code(), "busy");
    assert!(busy.json()["error"]["message"].as_str().unwrap().contains("/api/v1/stop"));
    assert_eq!(app.post("/api/v1/explore", &json!({ "seconds": 1.0 })).status, 409);
    let st = app.get("/api/v1/state").json();
    assert_eq!(st["motion"]["exploring"], true);
    let done = app.wait_job(job, Duration::from_secs(25));
    assert_eq!(done["status"], "done", "{done}");
    let res = &done["result"];
    let targets = res["targets"].as_u64().unwrap();
    assert!(targets >= 3, "{res}");
    // Samples only while the arm holds a target, settled: at most three per target, and
    // most targets give one (a loaded machine can starve the 10 Hz collector of a short
    // hold, so not every target is counted on).
    let samples = res["samples"].as_u64().unwrap();
    assert!((targets / 2..=3 * targets).contains(&samples), "{samples} samples at {targets} targets: {res}");
    let pb = app.get("/api/v1/pb").json();
    assert!(pb["buffer_len"].as_u64().unwrap() >= 10, "{pb}");
    assert!(pb["updates"].as_u64().unwrap() >= 1, "{pb}");
    assert!(pb["trajectory"].as_array().unwrap().len() >= 2, "{pb}");
    assert_ne!(pb["p"], json!([0.0, 0.0]), "p moved");
    // The samples pair the commanded target with torques from the measured angles.
    let m = String::from_utf8(app.get("/api/v1/metrics").body).unwrap();
    assert!(m.contains("gaze_pb_update_seconds_count"));
    // After it, the arm is free again.
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    // Reset goes back to 0 and empties the buffer.
    let r = app.post("/api/v1/pb/reset", &json!({}));
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["p"], json!([0.0, 0.0]));
    let pb = app.get("/api/v1/pb").json();
    assert_eq!(pb["updates"], 0);
}

#[test]
fn stop_ends_an_exploration_early() {
    let app = spawn_app();
    let r = app.post("/api/v1/explore", &json!({ "seconds": 30.0 }));
    assert_eq!(r.status, 202);
    let job = r.json()["job"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let t = Instant::now();
    let s = app.post("/api/v1/stop", &json!({}));
    assert_eq!(s.status, 200);
    assert_eq!(s.json()["ended_exploration"], true);
    let done = app.wait_job(job, Duration::from_secs(5));
    assert!(t.elapsed() < Duration::from_secs(5));
    assert_eq!(done["result"]["stopped_early"], true, "{done}");
    app.wait_until("the arm to stop", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["arm"]["moving"] == false
    });
}

#[test]
fn trials_then_training_then_activation() {
    let app = spawn_app();
    let mut ws = tungstenite::connect(format!("ws://{}/api/v1/ws", app.addr)).unwrap().0;
    // Two conditions of the simulated room, as the paper's E0 and E1.
    for (env, name) in [("E0", "E0-B0"), ("E1", "E1-B0")] {
        let r = app.post("/api/v1/sim/state", &json!({ "env": env }));
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(r.json()["env"], env);
        let r = app
            .post("/api/v1/trials", &json!({ "name": name, "labels": { "env": env, "body": "B0" }, "seconds": 6.0 }));
        assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
        let job = app.wait_job(r.json()["job"].as_u64().unwrap(), Duration::from_secs(25));
        assert_eq!(job["status"], "done", "{job}");
        assert_eq!(job["result"]["trial"]["name"], name);
    }
    let trials = app.get("/api/v1/trials").json();
    let list = trials["trials"].as_array().unwrap();
    assert_eq!(list.len(), 2);
    for t in list {
        assert_eq!(t["recording"], false);
        assert!(t["samples"].as_u64().unwrap() >= 3, "one to three samples per target in 6 s: {t}");
        assert_eq!(t["labels"]["body"], "B0");
    }
    // Names are checked, duplicates refused.
    let r = app.post("/api/v1/trials", &json!({ "name": "E0-B0", "seconds": 1.0 }));
    assert_eq!((r.status, r.code()), (409, "trial_exists".to_string()));
    let r = app.post("/api/v1/trials", &json!({ "name": "../etc", "seconds": 1.0 }));
    assert_eq!((r.status, r.code()), (422, "invalid_name".to_string()));
    let r = app.post("/api/v1/train", &json!({ "name": "m1", "trials": ["E9-B9"] }));
    assert_eq!((r.status, r.code()), (404, "unknown_trial".to_string()));

    let r = app.post("/api/v1/train", &json!({ "name": "m1", "epochs": 40 }));
    assert_eq!(r.status, 202);
    let job = r.json()["job"].as_u64().unwrap();
    // Training runs beside the active model: looks keep working meanwhile, and a second
    // training is refused until the first ends.
    let look = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!(look.status, 200, "{}", String::from_utf8_lossy(&look.body));
    assert_eq!(app.get(&format!("/api/v1/jobs/{job}")).json()["status"], "running", "the look ran while training");
    let again = app.post("/api/v1/train", &json!({ "name": "m2", "epochs": 1 }));
    assert_eq!((again.status, again.code()), (409, "busy".to_string()));
    let done = app.wait_job(job, Duration::from_secs(15));
    assert_eq!(done["status"], "done", "{done}");
    assert_eq!(done["result"]["trials"], json!(["E0-B0", "E1-B0"]));
    // Progress went out on the WebSocket.
    let mut progress = 0;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        assert!(Instant::now() < deadline, "no training_done event");
        let tungstenite::Message::Text(t) = ws.read().unwrap() else { continue };
        let m: serde_json::Value = serde_json::from_str(&t).unwrap();
        match m["event"]["type"].as_str() {
            Some("training_progress") => progress += 1,
            Some("training_done") => break,
            _ => {}
        }
    }
    assert_eq!(progress, 40, "one progress event per epoch");

    assert_eq!(app.get("/api/v1/models").json()["models"], json!(["double", "m1"]));
    let r = app.post("/api/v1/models/m1/activate", &json!({}));
    assert_eq!(r.status, 200);
    assert_eq!(app.get("/api/v1/state").json()["brain"]["model"], "m1");
    let pb = app.get("/api/v1/pb").json();
    assert_eq!(pb["model"], "m1");
    let trained = pb["trained"].as_array().unwrap();
    assert_eq!(trained.len(), 2);
    assert_eq!(trained[1]["trial"], "E1-B0");
    // p can start from a trial's p_k.
    let r = app.post("/api/v1/pb/reset", &json!({ "trial": "E1-B0" }));
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["p"], trained[1]["p"]);
    // And the new model looks.
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);

    // Versions: m1's card says what it was trained on; the activations say when and why;
    // a rollback goes back to the model active before.
    let models = app.get("/api/v1/models").json();
    let m1 = models["versions"].as_array().unwrap().iter().find(|v| v["name"] == "m1").unwrap().clone();
    assert_eq!((m1["active"].as_bool(), m1["card"]["trials"].clone()), (Some(true), json!(["E0-B0", "E1-B0"])), "{m1}");
    assert!(m1["activations"][0]["reason"].as_str().unwrap().starts_with("asked"), "{m1}");
    let r = app.post("/api/v1/models/rollback", &json!({}));
    assert_eq!((r.status, r.json()["model"].as_str()), (200, Some("double")), "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(app.get("/api/v1/state").json()["brain"]["model"], "double");
    let r = app.post("/api/v1/models/rollback", &json!({}));
    assert_eq!(r.json()["model"], "m1", "a second rollback undoes the first");
}

#[test]
fn shutdown_stops_the_arm_and_flushes_the_brain() {
    let app = spawn_app();
    let r = app.post("/api/v1/explore", &json!({ "seconds": 30.0 }));
    assert_eq!(r.status, 202);
    std::thread::sleep(Duration::from_millis(300));
    let flushed = app.flushed.clone();
    let world = app.world.clone();
    let addr = app.addr;
    let t = Instant::now();
    app.stop().expect("orderly stop");
    assert!(t.elapsed() < Duration::from_secs(10), "stopping took {:?}", t.elapsed());
    assert!(flushed.load(Ordering::SeqCst), "the brain was flushed");
    let mut w = world.lock().unwrap();
    w.sync();
    assert!(!w.joints.is_moving(), "the arm was stopped");
    drop(w);
    assert!(std::net::TcpStream::connect(addr).is_err(), "the port is closed");
}

#[test]
fn a_first_start_without_a_model_records_trials_and_trains_one() {
    let mut opts = Options {
        brain: Some(Box::new(|w, cfg| DoubleBrain::new(kinematic_planner(w, cfg)).without_model())),
        ..Options::default()
    };
    opts.cfg.model.train_on_start = true;
    opts.cfg.model.bootstrap_trial_s = 0.5;
    let app = spawn_with(opts);
    // Meanwhile a look is refused with what to do.
    let r = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!((r.status, r.code()), (409, "no_model".to_string()));
    app.wait_until("the bootstrap model", Duration::from_secs(30), || {
        app.get("/api/v1/state").json()["brain"]["model"] == "bootstrap"
    });
    // One trial per environment (E0–E2) × body (B0, B1) state of the basic scene.
    let trials = app.get("/api/v1/trials").json();
    let mut names: Vec<String> =
        trials["trials"].as_array().unwrap().iter().map(|t| t["name"].as_str().unwrap().to_string()).collect();
    names.sort();
    assert_eq!(names, ["E0-B0", "E0-B1", "E1-B0", "E1-B1", "E2-B0", "E2-B1"]);
    assert_eq!(app.get("/api/v1/pb").json()["trained"].as_array().unwrap().len(), 6);
    // The room is back in its configured state, and the model looks.
    let sim = app.get("/api/v1/sim/state").json();
    assert_eq!((sim["env"].as_str(), sim["body"].as_str()), (Some("E0"), Some("B0")));
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
}

#[test]
fn training_and_trials_can_be_cancelled_and_motions_cannot() {
    let app = spawn_app();
    let r = app.post("/api/v1/trials", &json!({ "name": "long", "seconds": 60.0 }));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let trial = r.json()["job"].as_u64().unwrap();
    app.wait_until("the trial to record", Duration::from_secs(30), || {
        app.get("/api/v1/trials").json()["trials"][0]["samples"].as_u64().is_some_and(|n| n >= 2)
    });
    let r = app.post(&format!("/api/v1/jobs/{trial}/cancel"), &json!({}));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let done = app.wait_job(trial, Duration::from_secs(20));
    assert_eq!(done["status"], "done", "{done}");
    assert_eq!(done["result"]["stopped_early"], true, "{done}");
    assert!(done["result"]["trial"]["samples"].as_u64().unwrap() >= 2, "what it recorded is kept: {done}");

    let r = app.post("/api/v1/train", &json!({ "name": "never", "epochs": 2000 }));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let job = r.json()["job"].as_u64().unwrap();
    app.wait_until("an epoch", Duration::from_secs(30), || {
        app.get(&format!("/api/v1/jobs/{job}")).json()["progress"].as_f64().unwrap() > 0.0
    });
    let r = app.post(&format!("/api/v1/jobs/{job}/cancel"), &json!({}));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let ended = app.wait_job(job, Duration::from_secs(20));
    assert_eq!(ended["status"], "cancelled", "{ended}");
    assert_eq!(ended["error"]["code"], "cancelled", "{ended}");
    assert!(!app.get("/api/v1/models").json()["models"].as_array().unwrap().iter().any(|m| m == "never"));
    let again = app.post(&format!("/api/v1/jobs/{job}/cancel"), &json!({}));
    assert_eq!((again.status, again.code()), (409, "job_finished".to_string()));

    let look = app.post("/api/v1/look", &json!({ "instruction": "find the mug", "wait": false }));
    let id = look.json()["job"].as_u64().unwrap();
    let r = app.post(&format!("/api/v1/jobs/{id}/cancel"), &json!({}));
    // Refused whether it still runs (a motion) or has ended already.
    assert_eq!(r.status, 409);
    assert!(["not_cancellable", "job_finished"].contains(&r.code().as_str()));
    assert_eq!(app.post("/api/v1/jobs/99999/cancel", &json!({})).status, 404);
}
