//! Beyond one-shot looks: relative moves, back and again, presets, privacy mode — through
//! `/look` and their own routes, on the simulator.

use std::time::Duration;

use serde_json::{json, Value};

use crate::support::*;

/// Where an object appears in the camera's view now: the mean column and row of its
/// pixels in the renderer's object map, and how many there are.
fn centroid(app: &App, object: &str) -> Option<(f64, f64, usize)> {
    let mut w = app.world.lock().unwrap();
    let k = w.scene.spec.objects.iter().position(|o| o.name == object).expect("an object of the scene");
    let r = w.render();
    let width = r.image.width() as usize;
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for (i, &id) in r.ids.iter().enumerate() {
        if id as usize == k + 1 {
            sx += (i % width) as f64;
            sy += (i / width) as f64;
            n += 1;
        }
    }
    (n > 0).then(|| (sx / n as f64, sy / n as f64, n))
}

/// Every event of the daemon from now on, as JSON, read on a thread of its own so that
/// none is lost to the broadcast's backlog while the test waits.
fn record_events(app: &App) -> std::sync::Arc<std::sync::Mutex<Vec<Value>>> {
    let mut rx = app.core.events.subscribe();
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let out = seen.clone();
    std::thread::spawn(move || loop {
        match rx.blocking_recv() {
            Ok(e) => out.lock().unwrap().push(serde_json::to_value(&e).unwrap()),
            Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => panic!("{n} events lost"),
            Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
        }
    });
    seen
}

fn look(app: &App, instruction: &str) -> Value {
    let r = app.post("/api/v1/look", &json!({ "instruction": instruction }));
    assert_eq!(r.status, 200, "{instruction}: {}", String::from_utf8_lossy(&r.body));
    r.json()
}

fn commanded(v: &Value) -> Vec<f64> {
    v["joints"]["commanded"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// "More to the left" turns the view left: the object in the middle of the picture moves
/// to the right of it; with the camera mounted level (B0) and pitched 30° down (B1).
#[test]
fn more_to_the_left_moves_the_centred_object_right_in_the_picture() {
    for body in ["B0", "B1"] {
        let mut cfg = test_config();
        cfg.sim.body = body.into();
        let app = spawn_with(Options { cfg, ..Options::default() });
        let first = look(&app, "find the clock");
        assert_eq!(first["resolved_as"], "vlm", "{first}");
        let (x0, y0, _) = centroid(&app, "clock").expect("the clock in view");
        let width = app.world.lock().unwrap().render().image.width() as f64;
        assert!(
            (x0 - width / 2.0).abs() < width / 4.0,
            "{body}: the clock is near the middle first ({x0:.0} of {width})"
        );

        let v = look(&app, "a little more to the left");
        assert_eq!(v["resolved_as"], "relative", "{v}");
        assert!(v["action"].as_str().unwrap().contains("5° left"), "{v}");
        assert!(v["attempts"].as_array().unwrap().is_empty());
        let (x1, y1, _) = centroid(&app, "clock").expect("the clock still in view");
        eprintln!("{body}: clock at x {x0:.0} → {x1:.0} (y {y0:.0} → {y1:.0}) after a small turn left");
        assert!(x1 > x0 + 10.0, "{body}: after \"more to the left\" the clock moved from x {x0:.0} to {x1:.0}");
        assert!((y1 - y0).abs() < (x1 - x0), "{body}: mostly sideways: y {y0:.0} → {y1:.0}");

        // "Again" turns once more; "back" walks the views in reverse.
        let again = look(&app, "again");
        assert_eq!(again["resolved_as"], "relative", "{again}");
        let (x2, _, _) = centroid(&app, "clock").expect("the clock still in view");
        assert!(x2 > x1 + 10.0, "{body}: again: x {x1:.0} → {x2:.0}");
        let right = look(&app, "more right");
        let (x3, _, _) = centroid(&app, "clock").expect("the clock in view");
        assert!(x3 < x2 - 10.0, "{body}: more right: x {x2:.0} → {x3:.0} ({right})");
        let back = look(&app, "back");
        assert_eq!(back["resolved_as"], "back", "{back}");
        assert_eq!(commanded(&back), commanded(&again), "back returns to the view before");
        let back = look(&app, "go back");
        let b = commanded(&back);
        let v1 = commanded(&v);
        assert!(b.iter().zip(&v1).all(|(a, c)| (a - c).abs() < 1e-9), "{b:?} vs {v1:?}");
        look(&app, "back");
        let err = app.post("/api/v1/look", &json!({ "instruction": "back" }));
        assert_eq!((err.status, err.code().as_str()), (404, "not_found"), "nothing before the first view");

        // The tilt joints have a narrow working range: a large move stops at a limit and says so.
        let up = look(&app, "a lot more up");
        let up2 = look(&app, "a lot more up");
        let limits = app.core.arm.limits().working;
        for (j, (u, r)) in commanded(&up2).into_iter().zip(limits).enumerate() {
            assert!(r.contains(u), "{body}: joint {} at {u}", j + 1);
        }
        eprintln!("{body}: {} / {}", up["action"], up2["action"]);
        app.stop().unwrap();
    }
}

/// `POST /turn` turns through the camera's own axes by the angles of a point of the picture
/// (the page's tap) and brings that point to the centre, with the camera level (B0) and
/// pitched 30° on its mount (B1); angles out of range are refused.
#[test]
fn a_turn_by_a_points_angles_brings_it_to_the_centre() {
    for body in ["B0", "B1"] {
        let mut cfg = test_config();
        cfg.sim.body = body.into();
        let app = spawn_with(Options { cfg, ..Options::default() });
        look(&app, "find the clock");
        look(&app, "a lot more to the left");
        look(&app, "a little more down");
        let (x0, y0, _) = centroid(&app, "clock").expect("the clock in view");
        let hfov = app.get("/api/v1/state").json()["camera"]["hfov_deg"].as_f64().unwrap();
        let (w, h) = {
            let img = app.world.lock().unwrap().render().image;
            (img.width() as f64, img.height() as f64)
        };
        let (cx, cy) = (w / 2.0, h / 2.0);
        assert!((x0 - cx).hypot(y0 - cy) > 40.0, "{body}: the clock off the centre first ({x0:.0}, {y0:.0})");
        // A pinhole camera: the point's ray, as a turn about up, then about right.
        let f = cx / (hfov.to_radians() / 2.0).tan();
        let (x, y) = ((x0 + 0.5 - cx) / f, (y0 + 0.5 - cy) / f);
        let (right, up) = ((x / (1.0 + y * y).sqrt()).atan().to_degrees(), (-y).atan().to_degrees());
        let r = app.post("/api/v1/turn", &json!({ "right_deg": right, "up_deg": up }));
        assert_eq!(r.status, 200, "{}", r.json());
        let v = r.json();
        assert_eq!(v["resolved_as"], "relative", "{v}");
        assert!(v["action"].as_str().unwrap().starts_with("turned the view "), "{v}");
        let (x1, y1, _) = centroid(&app, "clock").expect("the clock still in view");
        eprintln!("{body}: clock ({x0:.0}, {y0:.0}) → ({x1:.0}, {y1:.0}) after turning {right:.1}° right, {up:.1}° up");
        // Where the tilt joints stop at their working limit (B1 here: the camera pitched on
        // its mount cannot look up any more) the action says so, and only the turn across
        // is whole.
        let clamped = v["action"].as_str().unwrap().contains("stopped at its limit");
        // (12 px of the 224; 16 across where the tilt stopped short, as the turn across then
        // starts from another tilt.)
        let miss = if clamped { (x1 - cx).abs() - 4.0 } else { (x1 - cx).hypot(y1 - cy) };
        assert!(
            miss < 12.0 && (clamped || body == "B0"),
            "{body}: the clock at ({x1:.0}, {y1:.0}), not at the centre ({cx}, {cy}) after the turn ({v})"
        );
        for bad in [json!({ "right_deg": 120.0 }), json!({ "up_deg": -91.0 }), json!({ "right_deg": "left" })] {
            let r = app.post("/api/v1/turn", &bad);
            assert_eq!(r.status, 422, "{bad}: {}", r.json());
        }
        app.stop().unwrap();
    }
}

/// Presets: save (REST and "save this view as …"), list, go (REST and by name in an
/// instruction), rename, delete, thumbnails, the errors, and a restart.
#[test]
fn presets_are_saved_used_renamed_deleted_and_survive_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    let events = record_events(&app);

    let err = app.post("/api/v1/presets/desk/go", &json!({}));
    assert_eq!((err.status, err.code().as_str()), (404, "not_found"));
    assert!(err.json()["error"]["message"].as_str().unwrap().contains("none are saved yet"), "{}", err.json());

    let mug = look(&app, "find the mug");
    let r = app.post("/api/v1/presets", &json!({ "name": "Desk" }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let saved = r.json();
    assert_eq!(saved["preset"]["name"], "Desk");
    assert_eq!(saved["preset"]["commanded"], mug["joints"]["commanded"]);
    assert_eq!(saved["preset"]["pb"].as_array().unwrap().len(), 2);
    let thumb = app.get(saved["preset"]["thumbnail_url"].as_str().unwrap());
    assert_eq!((thumb.status, thumb.content_type.as_str()), (200, "image/jpeg"));
    assert!(image::load_from_memory(&thumb.body).is_ok());

    let clock = look(&app, "find the clock");
    let r = app.post("/api/v1/look", &json!({ "instruction": "Save this view as front door" }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["resolved_as"], "save_preset");
    assert_eq!(r.json()["preset"]["commanded"], clock["joints"]["commanded"]);

    // A name wins over the VLM; the reply says so.
    let v = look(&app, "look at the desk");
    assert_eq!(v["resolved_as"], "preset", "{v}");
    assert_eq!(v["joints"]["commanded"], mug["joints"]["commanded"]);
    let d = app.sight_distances();
    assert_eq!(d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0, "mug", "{d:?}");
    let r = app.post("/api/v1/presets/front%20door/go", &json!({}));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["joints"]["commanded"], clock["joints"]["commanded"]);
    let err = app.post("/api/v1/presets/garage/go", &json!({}));
    assert_eq!(err.status, 404);
    let msg = err.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(msg.contains("\"Desk\"") && msg.contains("\"front door\""), "the 404 names the known presets: {msg}");

    // Bad names.
    for bad in ["", "a/b", "left", &"x".repeat(41)] {
        let r = app.post("/api/v1/presets", &json!({ "name": bad }));
        assert_eq!((r.status, r.code().as_str()), (422, "invalid_request"), "{bad:?}");
    }
    let r = app.post("/api/v1/look", &json!({ "instruction": "save this view as" }));
    assert_eq!(r.status, 422);

    let r = app.patch("/api/v1/presets/desk", &json!({ "name": "front door" }));
    assert_eq!((r.status, r.code().as_str()), (409, "conflict"));
    let r = app.patch("/api/v1/presets/desk", &json!({ "name": "Mug corner" }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(app.get("/api/v1/presets").json()["presets"].as_array().unwrap().len(), 2);
    app.stop().unwrap();

    // After a restart: the same presets, their thumbnails, and the names still win.
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    let list = app.get("/api/v1/presets").json();
    let names: Vec<&str> = list["presets"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["Mug corner", "front door"]);
    assert_eq!(app.get("/api/v1/presets/mug%20corner/thumbnail.jpg").status, 200);
    let v = look(&app, "mug corner");
    assert_eq!((v["resolved_as"].as_str(), &v["joints"]["commanded"]), (Some("preset"), &mug["joints"]["commanded"]));
    let r = app.delete("/api/v1/presets/front%20door");
    assert_eq!(r.status, 200);
    assert_eq!(app.delete("/api/v1/presets/front%20door").status, 404);
    assert_eq!(app.get("/api/v1/presets").json()["presets"].as_array().unwrap().len(), 1);
    app.stop().unwrap();

    let seen: Vec<String> = events.lock().unwrap().iter().map(|v| v["type"].as_str().unwrap().to_string()).collect();
    for t in ["preset_saved", "preset_renamed"] {
        assert!(seen.iter().any(|s| s == t), "{t} in {seen:?}");
    }
}

/// Privacy mode parks the arm, covers the camera (snapshots and the stream show the
/// privacy frame), answers 423 to every look, pose, exploration and preset, survives a
/// restart, and ends when asked.
#[test]
fn privacy_mode_parks_covers_refuses_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    look(&app, "find the mug");
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "desk" })).status, 201);
    // Three looks queued at once; privacy mode turns on while the first runs: the ones
    // still waiting are refused, none starts after it.
    let queued: Vec<u64> = ["find the clock", "find the bottle", "find the headphones"]
        .iter()
        .map(|i| {
            let r = app.post("/api/v1/look", &json!({ "instruction": i, "wait": false }));
            assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
            r.json()["job"].as_u64().unwrap()
        })
        .collect();
    let r = app.post("/api/v1/privacy", &json!({ "on": true }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let ends: Vec<Value> = queued.iter().map(|id| app.wait_job(*id, Duration::from_secs(30))).collect();
    let last = ends.last().unwrap();
    assert_eq!(
        (last["status"].as_str(), last["error"]["code"].as_str()),
        (Some("failed"), Some("privacy_mode")),
        "{last}"
    );
    for j in &ends {
        let refused = j["status"] == "failed" && j["error"]["code"] == "privacy_mode";
        assert!(
            j["status"] == "done" || refused,
            "a queued look ran before privacy mode, or was refused (queued) or stopped (running) by it: {j}"
        );
    }
    let v = r.json();
    assert_eq!((v["on"].as_bool(), v["changed"].as_bool()), (Some(true), Some(true)), "{v}");
    assert_eq!(v["parked_at"], json!(cfg.service.privacy_joints), "{v}");
    let covered = |app: &App| {
        app.wait_until("the privacy frame", Duration::from_secs(5), || {
            app.core.camera.latest().is_some_and(|c| c.private)
        });
        let s = app.get("/api/v1/snapshot.jpg");
        assert_eq!(s.status, 200);
        let img = image::load_from_memory(&s.body).unwrap().to_rgb8();
        let mean: f64 = img.pixels().map(|p| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0).sum::<f64>()
            / (img.width() * img.height()) as f64;
        assert!(mean < 50.0, "the snapshot is the dark privacy frame, mean {mean:.0}");
    };
    covered(&app);
    for (path, body) in [
        ("/api/v1/look", json!({ "instruction": "find the mug" })),
        ("/api/v1/look", json!({ "instruction": "more left" })),
        ("/api/v1/look", json!({ "instruction": "save this view as door" })),
        ("/api/v1/pose", json!({ "joints": [0, 0, 0, 0] })),
        ("/api/v1/explore", json!({ "seconds": 5 })),
        ("/api/v1/presets", json!({ "name": "door" })),
        ("/api/v1/presets/desk/go", json!({})),
    ] {
        let r = app.post(path, &body);
        assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"), "{path} {body}");
        assert!(r.json()["error"]["message"].as_str().unwrap().contains("privacy mode is on"));
    }
    app.stop().unwrap();

    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    assert_eq!(app.get("/api/v1/privacy").json()["on"], true);
    covered(&app);
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 423);
    let r = app.post("/api/v1/privacy", &json!({ "on": false }));
    assert_eq!(r.json()["on"], false);
    app.wait_until("a camera frame", Duration::from_secs(5), || app.core.camera.latest().is_some_and(|c| !c.private));
    look(&app, "find the mug");
    app.stop().unwrap();
}

/// The mean grey level of a JPEG (the privacy frame is dark: under 50).
fn mean_level(jpeg: &[u8]) -> f64 {
    let img = image::load_from_memory(jpeg).unwrap().to_rgb8();
    img.pixels().map(|p| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0).sum::<f64>()
        / (img.width() * img.height()) as f64
}

/// Covering the camera never depends on the disk: with `privacy.json`'s path blocked (a
/// directory in its place) privacy mode goes on anyway — 200 with `on: true` and a
/// warning, a `privacy_store_failed` event, `GET /privacy` on, the snapshot and the stream
/// the privacy frame, looks 423 — and is stored once the path is free. Frames stored before
/// it (the looks gallery, a preset's thumbnail) answer 423 while it is on and are there
/// again, unchanged, once it is off.
#[test]
fn privacy_goes_on_with_its_file_blocked_and_withholds_the_frames_stored_before() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    let events = record_events(&app);
    let gallery = look(&app, "find the mug")["snapshot_url"].as_str().unwrap().to_string();
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "desk" })).status, 201);
    let thumbnail = "/api/v1/presets/desk/thumbnail.jpg";
    let before: Vec<Vec<u8>> = [gallery.as_str(), thumbnail]
        .iter()
        .map(|p| {
            let r = app.get(p);
            assert_eq!(r.status, 200, "{p}");
            assert!(mean_level(&r.body) > 50.0, "{p}: a real frame");
            r.body
        })
        .collect();

    let file = cfg.model.dir.join("privacy.json");
    std::fs::create_dir_all(&file).unwrap();
    let r = app.post("/api/v1/privacy", &json!({ "on": true }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!((v["on"].as_bool(), v["changed"].as_bool()), (Some(true), Some(true)), "{v}");
    let warning = v["warning"].as_str().unwrap_or_else(|| panic!("no warning: {v}"));
    assert!(warning.contains("could not be stored") && warning.contains("privacy.json"), "{warning}");
    let state = app.get("/api/v1/privacy").json();
    assert_eq!(state["on"], true, "{state}");
    assert!(state["warning"].as_str().is_some_and(|w| w.contains("could not be stored")), "{state}");
    let snapshot = app.get("/api/v1/snapshot.jpg");
    assert_eq!(snapshot.status, 200);
    assert!(mean_level(&snapshot.body) < 50.0, "the snapshot is the privacy frame");
    assert!(mean_level(&crate::streams::read_mjpeg_parts(&app, 1).1[0]) < 50.0, "the stream shows the privacy frame");
    let r = app.post("/api/v1/look", &json!({ "instruction": "find the mug" }));
    assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"));
    for path in [gallery.as_str(), thumbnail] {
        let r = app.get(path);
        assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"), "{path}");
        assert!(r.json()["error"]["message"].as_str().unwrap().contains("not shown until it is off"), "{path}");
    }
    app.wait_until("privacy_store_failed", Duration::from_secs(5), || {
        !of_type(&events, "privacy_store_failed").is_empty()
    });
    let failed = of_type(&events, "privacy_store_failed");
    assert_eq!(failed[0]["on"], true, "{failed:?}");
    assert_eq!(of_type(&events, "privacy_changed")[0]["on"], true);

    // The path is free again: the retry stores it.
    std::fs::remove_dir(&file).unwrap();
    app.wait_until("privacy.json written by the retry", Duration::from_secs(30), || file.is_file());
    assert_eq!(app.get("/api/v1/privacy").json()["warning"], Value::Null);
    app.stop().unwrap();

    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    assert_eq!(app.get("/api/v1/privacy").json()["on"], true, "stored by the retry");
    assert_eq!(app.get(thumbnail).status, 423);
    let r = app.post("/api/v1/privacy", &json!({ "on": false }));
    assert_eq!((r.status, r.json()["warning"].clone()), (200, Value::Null));
    for (path, was) in [gallery.as_str(), thumbnail].iter().zip(&before) {
        let r = app.get(path);
        assert_eq!(r.status, 200, "{path}");
        assert_eq!(&r.body, was, "{path}: kept as it was");
    }
    app.stop().unwrap();
}

/// Off with `privacy.json`'s path blocked: off now (the person asked), with a warning that
/// a restart comes back on — and it does (the stored state decides).
#[test]
fn privacy_off_that_cannot_be_stored_is_off_until_a_restart_which_comes_back_on() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": true })).json()["warning"], Value::Null);
    let file = cfg.model.dir.join("privacy.json");
    std::fs::rename(&file, dir.path().join("stored.json")).unwrap();
    std::fs::create_dir(&file).unwrap();
    let r = app.post("/api/v1/privacy", &json!({ "on": false }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["on"], false, "{v}");
    assert!(
        v["warning"].as_str().is_some_and(|w| w.contains("a restart before then comes back with privacy mode on")),
        "{v}"
    );
    look(&app, "find the mug");
    app.stop().unwrap();
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    assert_eq!(app.get("/api/v1/privacy").json()["on"], true, "an unreadable file (a directory) means on");
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 423);
    app.stop().unwrap();
}

/// A watch for "a person at the desk" in the advanced scene fires after the room switches
/// to a Human state and not before, once per arrival; it gives way to a direct look and
/// comes back to its view afterwards; it is listed, survives in the store, and is
/// cancelled.
#[test]
fn a_watch_fires_once_per_arrival_and_gives_way_to_a_look() {
    let mut cfg = test_config();
    cfg.sim.scene = "advanced".into();
    cfg.sim.env = "E0".into();
    cfg.service.watch_pause_s = 3.0;
    let app = spawn_with(Options { cfg, ..Options::default() });
    let set_env = |env: &str| assert_eq!(app.post("/api/v1/sim/state", &json!({ "env": env })).status, 200);
    look(&app, "find the person");
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "seat" })).status, 201);
    set_env("E1"); // None/Bright: nobody at the desk
    let events = record_events(&app);
    for bad in [
        json!({ "instruction": "seat", "condition": "a person", "every_s": 0.5 }),
        json!({ "instruction": "", "condition": "a person" }),
    ] {
        let r = app.post("/api/v1/watches", &bad);
        assert_eq!((r.status, r.code().as_str()), (422, "invalid_request"), "{bad}");
    }
    let r = app
        .post("/api/v1/watches", &json!({ "instruction": "seat", "condition": "a person at the desk", "every_s": 2 }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_u64().unwrap();
    let watch = || {
        app.get("/api/v1/watches").json()["watches"]
            .as_array()
            .unwrap()
            .iter()
            .find(|w| w["id"] == id)
            .cloned()
            .unwrap()
    };
    app.wait_until("the watch's calibration", Duration::from_secs(40), || watch()["threshold"].is_number());
    let w = watch();
    assert_eq!(w["fires"], 0, "nothing fires while nobody is there: {w}");
    let joints = w["joints"].clone();
    assert_eq!(
        joints,
        app.get("/api/v1/presets").json()["presets"][0]["commanded"],
        "the watch looks where its instruction says"
    );

    // A direct look takes the arm; the watch waits, then goes back to its view.
    let mug = look(&app, "find the mug");
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(
        app.core.arm.snapshot().commanded.map(|c| json!(c)),
        Some(mug["joints"]["commanded"].clone()),
        "the watch gave way"
    );
    app.wait_until("the watch back at its view", Duration::from_secs(20), || {
        app.core.arm.snapshot().commanded.map(|c| json!(c)) == Some(joints.clone())
    });

    set_env("E0"); // Human/Bright: someone sits down
    app.wait_until("the watch to fire", Duration::from_secs(20), || watch()["fires"] == 1);
    let checks_after = |n: usize| std::thread::sleep(Duration::from_secs_f64(2.0 * n as f64 + 1.0));
    checks_after(3);
    let w = watch();
    assert_eq!(
        (w["fires"].as_u64(), w["armed"].as_bool()),
        (Some(1), Some(false)),
        "once per arrival, not per frame: {w}"
    );
    let s = app.get(w["snapshot_url"].as_str().unwrap());
    assert_eq!((s.status, s.content_type.as_str()), (200, "image/jpeg"));
    set_env("E1"); // they leave
    app.wait_until("the watch to re-arm", Duration::from_secs(20), || watch()["armed"] == true);
    assert_eq!(watch()["fires"], 1);
    set_env("E0"); // and come back
    app.wait_until("the second firing", Duration::from_secs(20), || watch()["fires"] == 2);
    // The store counts a firing just before its event goes out.
    app.wait_until("the second watch_fired event", Duration::from_secs(5), || {
        of_type(&events, "watch_fired").len() >= 2
    });

    let mut fired = 0;
    for v in events.lock().unwrap().iter() {
        if v["type"] == "watch_fired" {
            fired += 1;
            assert_eq!(v["condition"], "a person at the desk");
            assert!(v["score"].as_f64().unwrap() >= v["threshold"].as_f64().unwrap(), "{v}");
        }
    }
    assert_eq!(fired, 2);
    eprintln!("watch after two arrivals: {}", watch());

    // The sentence form, as a chat would send it.
    let r = app.post("/api/v1/look", &json!({ "instruction": "Tell me when someone is at the desk" }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(
        (r.json()["resolved_as"].as_str(), r.json()["watch"]["condition"].as_str()),
        (Some("watch"), Some("someone is at the desk"))
    );
    let second = r.json()["watch"]["id"].as_u64().unwrap();
    assert_eq!(app.delete(&format!("/api/v1/watches/{second}")).status, 200);
    assert_eq!(app.delete(&format!("/api/v1/watches/{id}")).status, 200);
    assert_eq!(app.delete(&format!("/api/v1/watches/{id}")).status, 404);
    assert_eq!(app.get("/api/v1/watches").json()["watches"].as_array().unwrap().len(), 0);
    app.stop().unwrap();
}

/// The events of `kind` recorded so far.
fn of_type(events: &std::sync::Mutex<Vec<Value>>, kind: &str) -> Vec<Value> {
    events.lock().unwrap().iter().filter(|v| v["type"] == kind).cloned().collect()
}

/// Patrols: made and checked, run on request with a snapshot per stop, paused by a direct
/// look (the interrupted stop is taken again), refused in privacy mode, bounded in their
/// history, run by their schedule, kept across a restart, deleted.
#[test]
fn patrols_run_pause_for_a_look_keep_a_bounded_history_and_follow_their_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    cfg.service.watch_pause_s = 2.0;
    cfg.service.patrol_snapshots = 3;
    cfg.service.max_patrols = 2;
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    let events = record_events(&app);
    let mug = look(&app, "find the mug");
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "mug" })).status, 201);
    let clock = look(&app, "find the clock");
    assert_eq!(app.post("/api/v1/presets", &json!({ "name": "clock" })).status, 201);

    // Made first: its first run comes a minute later, by the schedule alone.
    let r = app.post("/api/v1/patrols", &json!({ "name": "minutely", "stops": ["mug"], "dwell_s": 1, "every_min": 1 }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    let made = std::time::Instant::now();
    for bad in [
        json!({ "name": "x", "stops": ["mug"], "every_min": 0.5 }),
        json!({ "name": "x", "stops": ["mug"], "dwell_s": 0 }),
        json!({ "name": "x", "stops": [] }),
        json!({ "name": "x", "stops": ["a little more to the left"] }),
        json!({ "name": "x", "stops": ["tell me when someone is here"] }),
        json!({ "name": "x", "stops": ["mug"], "at": ["25:00"] }),
        json!({ "name": "a/b", "stops": ["mug"] }),
        json!({ "name": "x", "stops": ["mug"], "every": 5 }),
    ] {
        let r = app.post("/api/v1/patrols", &bad);
        assert_eq!(r.status, 422, "{bad}: {}", String::from_utf8_lossy(&r.body));
    }
    let r = app.post("/api/v1/patrols", &json!({ "name": "round", "stops": ["mug", "clock"], "dwell_s": 3 }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(app.post("/api/v1/patrols", &json!({ "name": "Round", "stops": ["mug"] })).status, 409);
    let r = app.post("/api/v1/patrols", &json!({ "name": "third", "stops": ["mug"] }));
    assert_eq!((r.status, r.code().as_str()), (429, "too_many"), "{}", String::from_utf8_lossy(&r.body));
    let r = app.get("/api/v1/patrols/kitchen");
    assert_eq!(r.status, 404);
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("\"round\""), "names the known ones");

    // Run now; a direct look during the second stop pauses the round, which takes that
    // stop again afterwards.
    assert_eq!(app.post("/api/v1/patrols/round/run", &json!({})).status, 202);
    assert_eq!(app.post("/api/v1/patrols/round/run", &json!({})).status, 409, "queued already");
    app.wait_until("the first stop's snapshot", Duration::from_secs(30), || {
        of_type(&events, "patrol_snapshot").iter().any(|v| v["name"] == "round" && v["stop"] == 0)
    });
    look(&app, "find the bottle");
    app.wait_until("the round to finish", Duration::from_secs(60), || {
        of_type(&events, "patrol_finished").iter().any(|v| v["name"] == "round")
    });
    let paused = of_type(&events, "patrol_paused");
    assert!(paused.iter().any(|v| v["name"] == "round" && v["run"] == 1), "the look paused it: {paused:?}");
    let done = of_type(&events, "patrol_finished")[0].clone();
    assert_eq!((done["snapshots"].as_u64(), done["stops"].as_u64()), (Some(2), Some(2)), "{done}");
    let snaps = app.get("/api/v1/patrols/round/snapshots").json()["snapshots"].as_array().unwrap().clone();
    assert_eq!(snaps.len(), 2);
    assert_eq!((snaps[0]["stop"].as_u64(), snaps[1]["stop"].as_u64()), (Some(1), Some(0)), "newest first");
    assert_eq!(snaps[1]["joints"], mug["joints"]["commanded"]);
    assert_eq!(snaps[0]["joints"], clock["joints"]["commanded"], "the interrupted stop taken again, at its view");
    for s in &snaps {
        let img = app.get(s["url"].as_str().unwrap());
        assert_eq!((img.status, img.content_type.as_str()), (200, "image/jpeg"));
    }
    let p = app.get("/api/v1/patrols/round").json();
    assert_eq!((p["runs"].as_u64(), p["state"].as_str()), (Some(1), Some("idle")), "{p}");

    // A second run: the history keeps the newest 3 (service.patrol_snapshots).
    assert_eq!(app.post("/api/v1/patrols/round/run", &json!({})).status, 202);
    app.wait_until("the second run", Duration::from_secs(60), || {
        of_type(&events, "patrol_finished").iter().filter(|v| v["name"] == "round").count() == 2
    });
    let all = app.get("/api/v1/patrols").json();
    assert_eq!(all["snapshots"], 3, "{all}");
    let oldest = snaps[1]["url"].as_str().unwrap();
    assert_eq!(app.get(oldest).status, 404, "the oldest snapshot aged out");

    // Privacy mode: no run, no new patrol.
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": true })).status, 200);
    for (path, body) in
        [("/api/v1/patrols/round/run", json!({})), ("/api/v1/patrols", json!({ "name": "night", "stops": ["mug"] }))]
    {
        let r = app.post(path, &body);
        assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"), "{path}");
    }
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": false })).status, 200);

    // The schedule: "minutely" runs about a minute after it was made, unasked.
    app.wait_until("the scheduled run", Duration::from_secs(150), || {
        of_type(&events, "patrol_finished").iter().any(|v| v["name"] == "minutely")
    });
    let started = of_type(&events, "patrol_started").into_iter().find(|v| v["name"] == "minutely").unwrap();
    assert_eq!(started["reason"], "scheduled");
    eprintln!("scheduled run {:.0} s after the patrol was made", made.elapsed().as_secs_f64());
    assert!(made.elapsed() >= Duration::from_secs(59), "not before its minute");
    app.stop().unwrap();

    // Kept across a restart; deleted.
    let app = spawn_with(Options { cfg, ..Options::default() });
    let all = app.get("/api/v1/patrols").json();
    let names: Vec<&str> = all["patrols"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, vec!["minutely", "round"], "{all}");
    assert_eq!(all["snapshots"], 3);
    assert_eq!(app.get("/api/v1/patrols/round").json()["runs"], 2);
    assert_eq!(app.delete("/api/v1/patrols/round").status, 200);
    assert_eq!(app.get("/api/v1/patrols/round").status, 404);

    let events = record_events(&app);
    // Deleted during a run: the run ends at its next step, and says so.
    let r = app.post("/api/v1/patrols", &json!({ "name": "gone", "stops": ["mug", "clock"], "dwell_s": 30 }));
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(app.post("/api/v1/patrols/gone/run", &json!({})).status, 202);
    app.wait_until("its run", Duration::from_secs(30), || {
        of_type(&events, "patrol_started").iter().any(|v| v["name"] == "gone")
    });
    assert_eq!(app.delete("/api/v1/patrols/gone").status, 200);
    let deleted = std::time::Instant::now();
    app.wait_until("the deleted run to end", Duration::from_secs(20), || {
        of_type(&events, "patrol_finished").iter().any(|v| v["name"] == "gone")
    });
    let end = of_type(&events, "patrol_finished").into_iter().find(|v| v["name"] == "gone").unwrap();
    assert!(end["result"].as_str().unwrap().starts_with("deleted"), "{end}");
    assert!(deleted.elapsed() < Duration::from_secs(20), "not after its 30 s dwell");

    app.stop().unwrap();
}

/// A local fake of Telegram's Bot API that accepts every message and photo.
fn telegram_fake() -> crate::common::chat::Fake {
    use crate::common::chat::{json_resp, Fake};
    Fake::start(|r, _| {
        if r.path().ends_with("/sendPhoto") || r.path().ends_with("/sendMessage") {
            json_resp(200, json!({ "ok": true, "result": { "message_id": 1 } }))
        } else {
            json_resp(404, json!({ "ok": false }))
        }
    })
}

/// Telegram on `fake`, in webhook mode (secret `hook-secret`), chat 42 allowed.
fn telegram_webhook(cfg: &mut gaze::config::Config, fake: &crate::common::chat::Fake) {
    const TOKEN: &str = "123456789:AAtest-Token_0123456789abcdef";
    cfg.telegram.token = Some(gaze::integrations::Secret(TOKEN.into()));
    cfg.telegram.allowed_chats = vec![42];
    cfg.telegram.api_url = fake.url();
    cfg.telegram.mode = gaze::integrations::chat::telegram::TelegramMode::Webhook;
    cfg.telegram.webhook_secret = Some(gaze::integrations::Secret("hook-secret".into()));
}

/// A message from chat 42 by Telegram's webhook route (secret `hook-secret`).
fn telegram_update(app: &App, update_id: u64, text: &str) {
    let update = json!({ "update_id": update_id, "message": {
        "message_id": update_id, "date": 0, "chat": { "id": 42, "type": "private" },
        "from": { "id": 42, "is_bot": false, "first_name": "t" }, "text": text } });
    let r = app.post_raw(
        "/api/v1/hooks/telegram",
        "application/json",
        update.to_string().as_bytes(),
        &[("x-telegram-bot-api-secret-token", "hook-secret")],
    );
    assert_eq!(r.status, 200);
}

/// The requests the fake got for a Bot API method (`/sendMessage`, `/sendPhoto`).
fn sent_to(fake: &crate::common::chat::Fake, method: &str) -> Vec<crate::common::chat::Req> {
    fake.requests().into_iter().filter(|r| r.path().ends_with(method)).collect()
}

/// "Tell me when …" from Telegram: the chat is told, with the photo, when the watch fires
/// (a local fake of the Bot API; the update comes by the webhook route).
#[test]
fn a_watch_started_in_telegram_tells_that_chat_when_it_fires() {
    let fake = telegram_fake();
    let mut cfg = test_config();
    cfg.sim.scene = "advanced".into();
    cfg.sim.env = "E0".into();
    cfg.service.watch_pause_s = 1.0;
    telegram_webhook(&mut cfg, &fake);
    // The kinematic double plans for objects in the room only; this one keeps its last
    // plan for a person who left (as a learned model would still point at the seat).
    let brain: MakeBrain = Box::new(|world, cfg| {
        let mut plan = kinematic_planner(world, cfg);
        let mut last = None;
        DoubleBrain::new(move |q| match plan(q) {
            Ok(u) => {
                last = Some(u);
                Ok(u)
            }
            Err(e) => last.ok_or(e),
        })
    });
    let app = spawn_with(Options { cfg, brain: Some(brain), ..Options::default() });
    look(&app, "find the person");
    assert_eq!(app.post("/api/v1/sim/state", &json!({ "env": "E1" })).status, 200); // they leave
    telegram_update(&app, 1, "tell me when someone is at the desk");
    let sent = |method: &str| sent_to(&fake, method);
    app.wait_until("the reply", Duration::from_secs(30), || !sent("/sendMessage").is_empty());
    let reply = sent("/sendMessage")[0].json();
    assert_eq!(reply["chat_id"], 42);
    assert!(reply["text"].as_str().unwrap().contains("I tell you here"), "{reply}");
    let w = &app.get("/api/v1/watches").json()["watches"][0];
    assert_eq!(w["notify"], json!({ "platform": "telegram", "to": "42" }), "{w}");
    let id = w["id"].as_u64().unwrap();
    app.wait_until("the calibration", Duration::from_secs(60), || {
        app.get("/api/v1/watches").json()["watches"][0]["threshold"].is_number()
    });
    assert!(sent("/sendPhoto").is_empty(), "nothing is told before the person comes");
    assert_eq!(app.post("/api/v1/sim/state", &json!({ "env": "E0" })).status, 200);
    app.wait_until("the chat told", Duration::from_secs(40), || !sent("/sendPhoto").is_empty());
    let told = &sent("/sendPhoto")[0];
    assert_eq!(told.part_text("chat_id").as_deref(), Some("42"));
    assert!(told.part_text("reply_parameters").is_none(), "told unasked, not as a reply");
    let caption = told.part_text("caption").unwrap();
    assert!(caption.contains(&format!("Watch {id}")) && caption.contains("someone is at the desk"), "{caption}");
    let frame = app.get(&format!("/api/v1/watches/{id}/snapshot.jpg"));
    assert_eq!(told.part("photo").unwrap(), frame.body.to_vec(), "the frame of the firing");
    app.stop().unwrap();
}

/// One operations layer: an instruction refused over HTTP and one refused from a chat are
/// both `operation_refused` events on the one event stream (with the interface, the code
/// and what to do), the chat's reply says the code and what to do, and a relative move
/// asked in a chat is captioned by what was done (its clamp included), not by a VLM score.
#[test]
fn refusals_from_every_interface_are_events_and_chat_replies_come_from_typed_outcomes() {
    let fake = telegram_fake();
    let mut cfg = test_config();
    telegram_webhook(&mut cfg, &fake);
    let app = spawn_with(Options { cfg, ..Options::default() });
    let (mut ws, _) = tungstenite::connect(format!("ws://{}/api/v1/ws", app.addr)).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    let mut refusals = move |n: usize| -> Vec<Value> {
        let mut seen = vec![];
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        while seen.len() < n {
            assert!(std::time::Instant::now() < deadline, "only {seen:?}");
            if let Ok(tungstenite::Message::Text(t)) = ws.read() {
                let m: Value = serde_json::from_str(&t).unwrap();
                if m["type"] == "event" && m["event"]["type"] == "operation_refused" {
                    seen.push(m["event"].clone());
                }
            }
        }
        seen
    };
    let telegram = |update_id: u64, text: &str| telegram_update(&app, update_id, text);
    let sent = |method: &str| sent_to(&fake, method);

    // Over HTTP: 422, and the event.
    let r = app.post("/api/v1/look", &json!({ "instruction": "find the unicorn" }));
    assert_eq!((r.status, r.code()), (422, "unknown_concept".to_string()), "{}", r.json());
    let e = &refusals(1)[0];
    assert_eq!(
        (&e["operation"], &e["via"], &e["code"]),
        (&json!("look"), &json!("http"), &json!("unknown_concept")),
        "{e}"
    );
    assert!(e["hint"].as_str().unwrap().contains("other words"), "{e}");

    // From Telegram, in privacy mode: the reply says so and what to do; the same event.
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": true })).status, 200);
    telegram(1, "find the clock");
    let e = &refusals(1)[0];
    assert_eq!((&e["via"], &e["code"]), (&json!("telegram"), &json!("privacy_mode")), "{e}");
    app.wait_until("the reply", Duration::from_secs(20), || !sent("/sendMessage").is_empty());
    let text = sent("/sendMessage")[0].json()["text"].as_str().unwrap().to_string();
    assert!(text.contains("privacy_mode") && text.contains("/privacy off"), "{text}");
    assert_eq!(app.post("/api/v1/privacy", &json!({ "on": false })).status, 200);

    // A relative move from Telegram: captioned by what was done.
    look(&app, "find the clock");
    telegram(2, "a little more to the left");
    app.wait_until("the photo", Duration::from_secs(30), || !sent("/sendPhoto").is_empty());
    let caption = sent("/sendPhoto")[0].part_text("caption").unwrap();
    assert!(caption.contains("a little more to the left") && caption.contains("turned"), "{caption}");
    assert!(!caption.contains("score") && !caption.contains("confidence"), "no VLM judged it: {caption}");
    app.stop().unwrap();
}
