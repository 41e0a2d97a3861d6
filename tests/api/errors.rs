//! Bad input: every error has the app's JSON shape, the right status and a code.

use std::sync::atomic::Ordering;
use std::time::Duration;

use serde_json::json;

use crate::support::*;

fn assert_error(r: &Reply, status: u16, code: &str) -> String {
    assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
    assert!(r.content_type.starts_with("application/json"), "content type {}", r.content_type);
    assert_eq!(r.code(), code, "{}", String::from_utf8_lossy(&r.body));
    r.json()["error"]["message"].as_str().unwrap().to_string()
}

#[test]
fn malformed_bodies_get_the_apps_error_format() {
    let app = spawn_app();
    let j = "application/json";
    assert_error(&app.post_raw("/api/v1/look", j, b"{\"instruction\": ", &[]), 400, "malformed_json");
    assert_error(&app.post_raw("/api/v1/look", j, b"not json", &[]), 400, "malformed_json");
    assert_error(&app.post_raw("/api/v1/look", j, b"", &[]), 400, "malformed_json");
    let m = assert_error(&app.post("/api/v1/look", &json!({ "instruction": 5 })), 422, "invalid_field");
    assert!(m.contains("string"), "{m}");
    let m = assert_error(&app.post("/api/v1/look", &json!({})), 422, "invalid_field");
    assert!(m.contains("instruction"), "{m}");
    let m = assert_error(
        &app.post("/api/v1/look", &json!({ "instruction": "find the mug", "hurry": true })),
        422,
        "invalid_field",
    );
    assert!(m.contains("hurry") && m.contains("inline_jpeg"), "names the allowed fields: {m}");
    let m = assert_error(&app.post_raw("/api/v1/look", "text/plain", b"{}", &[]), 415, "unsupported_media_type");
    assert!(m.contains("application/json"), "{m}");
}

#[test]
fn instructions_must_be_present_short_and_known() {
    let app = spawn_app();
    let m = assert_error(&app.post("/api/v1/look", &json!({ "instruction": "   " })), 422, "invalid_instruction");
    assert!(m.contains("empty"), "{m}");
    let long = "find the mug ".repeat(20);
    let m = assert_error(&app.post("/api/v1/look", &json!({ "instruction": long })), 422, "invalid_instruction");
    assert!(m.contains("at most 200"), "{m}");
    // The oracle knows only the scene's objects and says which.
    let m =
        assert_error(&app.post("/api/v1/look", &json!({ "instruction": "find the elephant" })), 422, "unknown_concept");
    assert!(m.contains("mug"), "{m}");
}

#[test]
fn angles_must_be_finite_and_within_the_limits() {
    let app = spawn_app();
    let m =
        assert_error(&app.post("/api/v1/pose", &json!({ "joints": [0.0, 50.0, -10.0, -10.0] })), 422, "out_of_range");
    assert!(m.contains("joint 2") && m.contains("-45") && m.contains("45"), "says the range: {m}");
    let m = assert_error(&app.post("/api/v1/pose", &json!({ "joints": [0.0, 0.0, 5.0, 0.0] })), 422, "out_of_range");
    assert!(m.contains("joint 3"), "{m}");
    assert_error(&app.post("/api/v1/pose", &json!({ "joints": [0.0, 0.0, 0.0] })), 422, "invalid_field");
    assert_error(&app.post("/api/v1/pose", &json!({ "joints": ["a", 0.0, 0.0, 0.0] })), 422, "invalid_field");
    // JSON has no NaN or infinity: the literals are malformed, an overflowing number too.
    let j = "application/json";
    assert_error(&app.post_raw("/api/v1/pose", j, b"{\"joints\": [NaN, 0, 0, 0]}", &[]), 400, "malformed_json");
    assert_error(&app.post_raw("/api/v1/pose", j, b"{\"joints\": [Infinity, 0, 0, 0]}", &[]), 400, "malformed_json");
    let r = app.post_raw("/api/v1/pose", j, b"{\"joints\": [1e999, 0, 0, 0]}", &[]);
    assert!(r.status == 400 || r.status == 422, "overflow refused: {}", r.status);
    // The arm did not move for any of them.
    assert!(app.get("/api/v1/state").json()["arm"]["commanded"].is_null());
    assert_error(&app.post("/api/v1/explore", &json!({ "seconds": -1 })), 422, "out_of_range");
    assert_error(&app.post("/api/v1/explore", &json!({ "seconds": 1e6 })), 422, "out_of_range");
}

#[test]
fn unknown_things_are_404_in_json() {
    let app = spawn_app();
    let m = assert_error(&app.post("/api/v1/models/nope/activate", &json!({})), 404, "unknown_model");
    assert!(m.contains("double"), "lists the known models: {m}");
    assert_error(&app.get("/api/v1/jobs/99999"), 404, "not_found");
    assert_error(&app.get("/api/v1/jobs/abc"), 404, "not_found");
    assert_error(&app.get("/api/v1/looks/12345/snapshot.jpg"), 404, "not_found");
    let m = assert_error(&app.get("/api/v1/nothing-here"), 404, "not_found");
    assert!(m.contains("openapi.json"), "{m}");
    assert_error(&app.get("/api/v1/look"), 405, "method_not_allowed");
    assert_error(&app.post("/api/v1/pb/reset", &json!({ "trial": "never-recorded" })), 404, "unknown_trial");
}

#[test]
fn a_body_over_the_limit_is_413() {
    let app = spawn_app();
    let big = format!("{{\"instruction\": \"{}\"}}", "a".repeat(20 * 1024));
    assert_error(&app.post_raw("/api/v1/look", "application/json", big.as_bytes(), &[]), 413, "body_too_large");
}

#[test]
fn offline_arm_or_camera_is_503() {
    let app = spawn_app();
    app.arm_offline.store(true, Ordering::SeqCst);
    app.wait_until("the arm to be offline", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["arm"]["status"]["online"] == false
    });
    assert_error(&app.post("/api/v1/look", &json!({ "instruction": "find the mug" })), 503, "arm_offline");
    assert_error(&app.post("/api/v1/pose", &json!({ "joints": [0, 0, 0, 0] })), 503, "arm_offline");
    assert_eq!(app.get("/api/v1/healthz").json()["status"], "degraded");
    app.arm_offline.store(false, Ordering::SeqCst);
    app.wait_until("the arm to be back", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["arm"]["status"]["online"] == true
    });
    app.camera_offline.store(true, Ordering::SeqCst);
    app.wait_until("the camera to be offline", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["camera"]["status"]["online"] == false
    });
    assert_error(&app.post("/api/v1/look", &json!({ "instruction": "find the mug" })), 503, "camera_offline");
    assert_error(&app.get("/api/v1/snapshot.jpg"), 503, "camera_offline");
    app.camera_offline.store(false, Ordering::SeqCst);
    app.wait_until("the camera to be back", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["camera"]["status"]["online"] == true
    });
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
}

#[test]
fn look_without_a_model_is_409_and_says_what_to_do() {
    let app = spawn_with(Options {
        brain: Some(Box::new(|w, cfg| DoubleBrain::new(kinematic_planner(w, cfg)).without_model())),
        ..Options::default()
    });
    let m = assert_error(&app.post("/api/v1/look", &json!({ "instruction": "find the mug" })), 409, "no_model");
    assert!(m.contains("train"), "{m}");
    assert_eq!(app.get("/api/v1/healthz").json()["status"], "degraded");
}

#[test]
fn a_token_guards_every_state_change() {
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    let app = spawn_with(opts);
    let look = json!({ "instruction": "find the mug" });
    let body = serde_json::to_vec(&look).unwrap();
    let j = "application/json";
    assert_error(&app.post("/api/v1/look", &look), 401, "unauthorized");
    assert_error(
        &app.post_raw("/api/v1/look", j, &body, &[("authorization", "Bearer wrong-token")]),
        401,
        "unauthorized",
    );
    assert_error(&app.post("/api/v1/pb/reset", &json!({})), 401, "unauthorized");
    assert_eq!(app.post_raw("/api/v1/look", j, &body, &[("authorization", "Bearer s3cret-token")]).status, 200);
    // With a token, reads need it too: the camera is not public.
    for read in ["/api/v1/state", "/api/v1/snapshot.jpg", "/api/v1/stream.mjpg", "/api/v1/metrics", "/api/v1/looks"] {
        assert_error(&app.get(read), 401, "unauthorized");
    }
    assert_eq!(app.get_with("/api/v1/state", &[("authorization", "Bearer s3cret-token")]).status, 200);
    assert_eq!(app.get("/api/v1/snapshot.jpg?access_token=s3cret-token").status, 200);
    assert_eq!(app.get("/api/v1/healthz").status, 200, "health stays open");
    assert_eq!(app.get("/api/v1/auth").status, 200, "and /auth");
    assert_eq!(app.get("/").status, 200, "and the page");
    assert_eq!(app.get("/static/app.js").status, 200, "and its files");

    // The old key: `protect_reads = false` no longer opens them.
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    opts.cfg.server.protect_reads = Some(false);
    let app = spawn_with(opts);
    assert_error(&app.get("/api/v1/state"), 401, "unauthorized");
    assert!(app.cfg.server.warnings().iter().any(|w| w.contains("public_reads")));

    // Only the explicit opt-out does.
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    opts.cfg.server.public_reads = true;
    let app = spawn_with(opts);
    assert_eq!(app.get("/api/v1/state").status, 200);
    assert_eq!(app.get("/api/v1/snapshot.jpg").status, 200);
    assert_error(&app.post("/api/v1/look", &look), 401, "unauthorized");
}

#[test]
fn binding_beyond_loopback_needs_a_token() {
    let mut cfg = test_config();
    cfg.server.bind = "0.0.0.0:0".into();
    let e = gaze::api::checked_bind(&cfg.server).unwrap_err().to_string();
    assert!(e.contains("token"), "{e}");
    cfg.server.token = Some("long-enough-token".into());
    assert!(gaze::api::checked_bind(&cfg.server).is_ok());
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.server.token = None;
    assert!(gaze::api::checked_bind(&cfg.server).is_ok());
    cfg.server.allowed_origins = vec!["*".into()];
    let e = gaze::api::checked_bind(&cfg.server).unwrap_err().to_string();
    assert!(e.contains("allowed_origins"), "{e}");
}

#[test]
fn only_json_objects_are_request_bodies() {
    let app = spawn_app();
    let j = "application/json";
    let env_before = app.get("/api/v1/sim/state").json()["env"].clone();
    for (path, body) in [
        ("/api/v1/look", r#"["find the mug"]"#),
        ("/api/v1/pose", "[[0,0,0,0]]"),
        ("/api/v1/sim/state", r#"["E1"]"#),
        ("/api/v1/trials", r#"["x",{},1]"#),
        ("/api/v1/pb/reset", "[]"),
        ("/api/v1/explore", "5"),
        ("/api/v1/look", r#""find the mug""#),
        ("/api/v1/pb/reset", "null"),
    ] {
        let m = assert_error(&app.post_raw(path, j, body.as_bytes(), &[]), 422, "invalid_field");
        assert!(m.contains("must be a JSON object"), "{path} {body}: {m}");
    }
    // Still malformed when it is not JSON at all.
    assert_error(&app.post_raw("/api/v1/look", j, b"[\"find", &[]), 400, "malformed_json");
    assert!(!app.arm_commanded(), "no look or pose ran");
    assert_eq!(app.get("/api/v1/sim/state").json()["env"], env_before, "the room did not change");
    assert!(app.get("/api/v1/trials").json()["trials"].as_array().unwrap().is_empty(), "no trial started");
}

#[test]
fn joint_counts_other_than_four_are_named() {
    let app = spawn_app();
    for joints in [json!([0, 0, 0, 0, 0]), json!([0, 0, 0, 0, 0, 0])] {
        let n = joints.as_array().unwrap().len();
        let m = assert_error(&app.post("/api/v1/pose", &json!({ "joints": joints })), 422, "invalid_field");
        assert!(m.contains("4 angles") && m.contains(&format!("not {n}")), "{m}");
        assert!(m.contains("joints 5 and 6 are held"), "{m}");
    }
    let m = assert_error(&app.post("/api/v1/pose", &json!({ "joints": [0, 0, 0] })), 422, "invalid_field");
    assert!(m.contains("not 3") && !m.contains("held"), "{m}");
    assert!(!app.arm_commanded());
}

#[test]
fn huge_numbers_make_short_messages() {
    let app = spawn_app();
    let j = "application/json";
    let m = assert_error(&app.post_raw("/api/v1/pose", j, b"{\"joints\": [1e308, 0, 0, 0]}", &[]), 422, "out_of_range");
    assert!(m.contains("1e308") && m.len() < 120, "{m}");
    let m = assert_error(&app.post_raw("/api/v1/explore", j, b"{\"seconds\": 1e300}", &[]), 422, "out_of_range");
    assert!(m.contains("1e300") && m.len() < 120, "{m}");
    // Whatever serde quotes (a number of the wrong type, a long unknown field), a message
    // stays short.
    let m = assert_error(&app.post_raw("/api/v1/look", j, b"{\"instruction\": 1e308}", &[]), 422, "invalid_field");
    assert!(m.chars().count() <= 401, "{} characters", m.chars().count());
    let long = format!("{{\"{}\": 1}}", "x".repeat(5000));
    let m = assert_error(&app.post_raw("/api/v1/look", j, long.as_bytes(), &[]), 422, "invalid_field");
    assert!(m.chars().count() <= 401, "{} characters", m.chars().count());
}
