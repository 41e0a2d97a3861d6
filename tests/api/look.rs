//! `/look`, `/pose`, `/state`, snapshots, queueing.

use std::time::Duration;

use serde_json::json;

use crate::support::*;

#[test]
fn look_points_the_camera_at_the_named_object() {
    let app = spawn_app();
    for (instruction, object) in
        [("find the mug", "mug"), ("Where are the headphones?", "headphones"), ("Check the clock.", "clock")]
    {
        let r = app.post("/api/v1/look", &json!({ "instruction": instruction }));
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let v = r.json();
        assert_eq!(v["instruction"], instruction);
        assert_eq!(v["joints"]["commanded"].as_array().unwrap().len(), 4);
        assert_eq!(v["joints"]["measured"].as_array().unwrap().len(), 6);
        assert_eq!(v["model"], "double");
        assert_eq!(v["pb"].as_array().unwrap().len(), 2);
        assert!(v["predicted"]["sigma"].as_f64().unwrap() >= 0.0);
        for k in ["text_embedding_ms", "optimization_ms", "motion_ms", "capture_ms", "total_ms"] {
            assert!(v["timings"][k].as_f64().is_some_and(|t| t >= 0.0), "{k} in {v}");
        }
        assert!(v["timings"]["motion_ms"].as_f64().unwrap() >= 300.0, "motion includes the settle delay");
        assert_eq!(v["queue"]["policy"], "fifo");
        assert!(v["jpeg_base64"].is_null());
        // The camera at the arm's actual (sagging) pose looks at the object, closer than at any other.
        let d = app.sight_distances();
        let (nearest, _) = d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
        let target = d.iter().find(|(n, _)| n == object).unwrap().1;
        assert_eq!(nearest, object, "{instruction}: line-of-sight distances {d:?}");
        // Aimed by rigid kinematics, the sagging arm misses by ~45 mm; the other objects
        // are 400 mm and more off the line of sight.
        assert!(target < 100.0, "{instruction}: {object} is {target:.1} mm off the line of sight");
        // The snapshot URL serves the JPEG taken after settling.
        let url = v["snapshot_url"].as_str().unwrap();
        let s = app.get(url);
        assert_eq!(s.status, 200);
        assert_eq!(s.content_type, "image/jpeg");
        let img = image::load_from_memory(&s.body).unwrap();
        assert_eq!((img.width(), img.height()), (224, 224));
    }
}

#[test]
fn look_can_inline_the_jpeg_and_run_as_a_job() {
    let app = spawn_app();
    let r = app.post("/api/v1/look", &json!({ "instruction": "see the bottle", "inline_jpeg": true }));
    assert_eq!(r.status, 200);
    let b64 = r.json()["jpeg_base64"].as_str().unwrap().to_string();
    use base64::Engine;
    let bytes = base64::engine::general_purpose::STANDARD.decode(b64).unwrap();
    assert!(image::load_from_memory(&bytes).is_ok());

    let r = app.post("/api/v1/look", &json!({ "instruction": "look at the tissue box", "wait": false }));
    assert_eq!(r.status, 202);
    let v = r.json();
    assert_eq!(v["kind"], "look");
    let job = app.wait_job(v["job"].as_u64().unwrap(), Duration::from_secs(20));
    assert_eq!(job["status"], "done", "{job}");
    assert_eq!(job["progress"], 1.0);
    let url = job["result"]["snapshot_url"].as_str().unwrap();
    assert_eq!(app.get(url).status, 200);
    let d = app.sight_distances();
    assert_eq!(d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0, "tissue box", "{d:?}");
}

#[test]
fn state_reports_joints_devices_pb_and_model() {
    let app = spawn_app();
    let r = app.post("/api/v1/pose", &json!({ "joints": [30.0, -20.0, -10.0, -5.0] }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let p = r.json();
    assert_eq!(p["joints"]["commanded"], json!([30.0, -20.0, -10.0, -5.0]));
    let measured = p["joints"]["measured"].as_array().unwrap();
    assert!((measured[0].as_f64().unwrap() - 30.0).abs() < 1.0, "{p}");
    let s = app.get("/api/v1/state");
    assert_eq!(s.status, 200);
    let v = s.json();
    assert_eq!(v["arm"]["status"]["online"], true);
    assert_eq!(v["arm"]["commanded"], json!([30.0, -20.0, -10.0, -5.0]));
    assert!((v["arm"]["measured"][1].as_f64().unwrap() + 20.0).abs() < 1.0, "{v}");
    assert_eq!(v["arm"]["limits"]["working"][2], json!([-22.5, 0.0]));
    assert_eq!(v["camera"]["status"]["online"], true);
    assert!(v["camera"]["frame_seq"].as_u64().unwrap() >= 1);
    assert_eq!(v["brain"]["model"], "double");
    assert_eq!(v["brain"]["buffer_capacity"], 200);
    assert_eq!(v["brain"]["vlm"], "oracle");
    assert_eq!(v["motion"]["capacity"], 4);
    let h = app.get("/api/v1/healthz").json();
    assert_eq!(h["status"], "ok");
}

#[test]
fn snapshot_is_the_latest_jpeg() {
    let app = spawn_app();
    let r = app.get("/api/v1/snapshot.jpg");
    assert_eq!(r.status, 200);
    assert_eq!(r.content_type, "image/jpeg");
    assert_eq!(&r.body[..2], &[0xFF, 0xD8], "JPEG magic");
    let img = image::load_from_memory(&r.body).unwrap();
    assert_eq!(img.width(), 224);
}

/// Motion windows of the successful replies never overlap.
fn assert_serialized(windows: &mut [(f64, f64)]) {
    windows.sort_by(|a, b| a.0.total_cmp(&b.0));
    for w in windows.windows(2) {
        assert!(w[0].1 <= w[1].0, "motions interleaved: {w:?}");
    }
}

#[test]
fn concurrent_looks_are_queued_in_order_and_never_interleave() {
    let app = spawn_app();
    let instructions = ["find the mug", "find the clock", "find the bottle"];
    let replies: Vec<(String, serde_json::Value, u16)> = std::thread::scope(|s| {
        let hs: Vec<_> = instructions
            .iter()
            .map(|i| {
                let app = &app;
                s.spawn(move || {
                    let r = app.post("/api/v1/look", &json!({ "instruction": i }));
                    (i.to_string(), r.json(), r.status)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut windows = vec![];
    let mut positions = vec![];
    for (i, v, status) in &replies {
        assert_eq!(*status, 200, "{i}: {v}");
        windows.push((v["motion"]["started_s"].as_f64().unwrap(), v["motion"]["finished_s"].as_f64().unwrap()));
        positions.push(v["queue"]["position"].as_u64().unwrap());
    }
    positions.sort();
    assert_eq!(positions, [0, 1, 2], "each waited behind the ones before it");
    assert_serialized(&mut windows);
}

#[test]
fn a_full_motion_queue_answers_429() {
    let mut opts = Options::default();
    opts.cfg.service.motion_queue = 1;
    let app = spawn_with(opts);
    let replies: Vec<(serde_json::Value, u16)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..5)
            .map(|k| {
                let app = &app;
                s.spawn(move || {
                    let obj = BASIC_OBJECTS[k % 5];
                    let r = app.post("/api/v1/look", &json!({ "instruction": format!("find the {obj}") }));
                    (r.json(), r.status)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok: Vec<_> = replies.iter().filter(|(_, s)| *s == 200).collect();
    let full: Vec<_> = replies.iter().filter(|(_, s)| *s == 429).collect();
    assert_eq!(ok.len() + full.len(), 5, "only 200 or 429: {replies:?}");
    assert!(!full.is_empty() && !ok.is_empty(), "{replies:?}");
    assert!(ok.len() <= 2 + 1, "one running and one queued at a time (plus one that arrived after): {replies:?}");
    for (v, _) in &full {
        assert_eq!(v["error"]["code"], "queue_full");
    }
    let mut windows: Vec<(f64, f64)> = ok
        .iter()
        .map(|(v, _)| (v["motion"]["started_s"].as_f64().unwrap(), v["motion"]["finished_s"].as_f64().unwrap()))
        .collect();
    assert_serialized(&mut windows);
}

/// `POST /stop` ends the look that runs and cancels those that wait: each answers 409
/// `stopped`, the stop's reply counts them, and the arm is free for the next look.
#[test]
fn stop_cancels_the_looks_running_and_waiting() {
    let app = spawn_app();
    let replies: Vec<(serde_json::Value, u16)> = std::thread::scope(|s| {
        let hs: Vec<_> = ["find the mug", "find the clock", "find the bottle"]
            .iter()
            .map(|i| {
                let app = &app;
                s.spawn(move || {
                    let r = app.post("/api/v1/look", &json!({ "instruction": i }));
                    (r.json(), r.status)
                })
            })
            .collect();
        // Two wait behind the one running, then the stop.
        let start = std::time::Instant::now();
        while app.get("/api/v1/state").json()["motion"]["waiting"].as_u64() != Some(2) {
            assert!(start.elapsed() < std::time::Duration::from_secs(60), "the looks never queued");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let stop = app.post("/api/v1/stop", &json!({}));
        assert_eq!(stop.status, 200, "{}", stop.json());
        assert_eq!(stop.json()["cancelled"], 3, "{}", stop.json());
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (v, status) in &replies {
        assert_eq!(*status, 409, "{v}");
        assert_eq!(v["error"]["code"], "stopped", "{v}");
    }
    let state = app.get("/api/v1/state").json();
    assert_eq!(state["motion"]["waiting"], 0, "{state}");
    let r = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!(r.status, 200, "a look after the stop runs: {}", r.json());
}

#[test]
fn gaze_look_cli_prints_the_result_and_saves_the_snapshot() {
    let app = spawn_app();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mug.jpg");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
        .args(["look", "find the mug", "--url", &app.base, "-o"])
        .env_remove("GAZE_SERVER__BIND")
        .env_remove("GAZE_SERVICE__SETTLE_MS")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    assert!(stdout.contains("looking at \"find the mug\": joints ["), "{stdout}");
    assert!(stdout.contains("predicted score"), "{stdout}");
    assert!(image::open(&out).is_ok(), "the snapshot is a JPEG");
    let d = app.sight_distances();
    assert_eq!(d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0, "mug");
    // Errors come back as the daemon's message, and a failing exit status.
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_gaze"))
        .args(["look", "find the elephant", "--url", &app.base])
        .env_remove("GAZE_SERVER__BIND")
        .env_remove("GAZE_SERVICE__SETTLE_MS")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(stderr.contains("422 unknown_concept"), "{stderr}");
}

#[test]
fn config_file_environment_and_defaults_layer() {
    let cfg = gaze::config::Config::load(Some(std::path::Path::new("config/default.toml"))).unwrap();
    assert_eq!(cfg.server.bind, "127.0.0.1:8080", "loopback by default");
    assert_eq!(cfg.service.motion_queue, 4);
    assert_eq!(cfg.vlm.kind, gaze::config::VlmKind::Oracle);
    // Only this test sets GAZE_ variables; the other tests build their config in code.
    std::env::set_var("GAZE_SERVICE__SETTLE_MS", "250");
    std::env::set_var("GAZE_SERVER__BIND", "nonsense");
    let e = gaze::config::Config::load(Some(std::path::Path::new("config/default.toml"))).unwrap_err().to_string();
    assert!(e.contains("server.bind") && e.contains("nonsense"), "{e}");
    std::env::set_var("GAZE_SERVER__BIND", "127.0.0.1:9090");
    let cfg = gaze::config::Config::load(Some(std::path::Path::new("config/default.toml"))).unwrap();
    std::env::remove_var("GAZE_SERVICE__SETTLE_MS");
    std::env::remove_var("GAZE_SERVER__BIND");
    assert_eq!(cfg.server.bind, "127.0.0.1:9090");
    assert_eq!(cfg.service.settle_ms, 250);
}
