//! Live data: the samples of looks are kept in the live store, shown by `GET /live` and
//! `/metrics`, stop when switched off (a switch that survives a restart), and stay.

use std::time::Duration;

use serde_json::json;

use crate::support::*;

#[test]
fn looks_are_kept_as_live_data_until_switched_off_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    let live = || app.get("/api/v1/live").json();
    assert_eq!(live()["keep"], true, "on by default");
    for i in ["find the mug", "find the clock"] {
        assert_eq!(app.post("/api/v1/look", &json!({ "instruction": i })).status, 200);
    }
    app.wait_until("the looks' samples kept", Duration::from_secs(10), || live()["samples"].as_u64() >= Some(2));
    let l = live();
    assert_eq!(l["trials"].as_array().unwrap().len(), 1, "one contiguous period: {l}");
    assert!(l["bytes"].as_u64().unwrap() > 0 && l["dir"].as_str().unwrap().ends_with("live"), "{l}");
    assert!(l["trials"][0]["name"].as_str().unwrap().starts_with("live-"), "{l}");
    app.wait_until("the metric", Duration::from_secs(5), || {
        app.metric("gaze_live_samples") == live()["samples"].as_u64().unwrap() as f64
    });

    assert_eq!(app.post("/api/v1/live", &json!({ "keep": "yes" })).status, 422);
    let r = app.post("/api/v1/live", &json!({ "keep": false }));
    assert_eq!((r.status, r.json()["keep"].as_bool()), (200, Some(false)));
    std::thread::sleep(Duration::from_secs(1));
    let before = live()["samples"].clone();
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the bottle" })).status, 200);
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(live()["samples"], before, "nothing kept while off");
    app.stop().unwrap();

    let app = spawn_with(Options { cfg, ..Options::default() });
    let live = || app.get("/api/v1/live").json();
    assert_eq!(live()["keep"], false, "the switch survives a restart");
    assert_eq!(live()["samples"], before, "and so does the data");
    assert_eq!(app.post("/api/v1/live", &json!({ "keep": true })).status, 200);
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    app.wait_until("kept again", Duration::from_secs(10), || live()["samples"].as_u64() > before.as_u64());
    assert_eq!(live()["trials"].as_array().unwrap().len(), 2, "a restart begins a new period");
    app.stop().unwrap();
}

#[test]
fn a_retraining_that_cannot_run_fails_its_job_clearly_and_changes_nothing() {
    // The test double brain trains no candidates: the run fails, and says why.
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg, ..Options::default() });
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    let before = app.get("/api/v1/models").json();
    let r = app.post("/api/v1/models/retrain", &json!({}));
    assert_eq!(r.status, 202, "{}", r.json());
    let job = r.json()["job"].as_u64().unwrap();
    app.wait_until("the retraining's job ends", Duration::from_secs(60), || {
        app.get(&format!("/api/v1/jobs/{job}")).json()["status"] == "failed"
    });
    let j = app.get(&format!("/api/v1/jobs/{job}")).json();
    let msg = j["error"]["message"].as_str().unwrap();
    assert!(msg.contains("cannot train candidate"), "the error says why: {j}");
    let after = app.get("/api/v1/models").json();
    assert_eq!(after["active"], before["active"]);
    assert_eq!(after["models"], before["models"], "no model was added");
    assert_eq!(after["retrain"]["running"], false);
    assert_eq!(after["retrain"]["last_error"].as_str(), Some(msg), "{after}");
    assert_eq!(after["retrain"]["enabled"], true);
    app.stop().unwrap();
}
