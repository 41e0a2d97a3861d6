//! The visual memory over HTTP (`docs/guide/memory.md`): every scored frame remembered,
//! asked by text (`GET /memory?query=`, and "where did you last see …?" to `/look`), the
//! thumbnails, "go there", forgetting (all, or before a time), nothing remembered or shown
//! in privacy mode, and the database kept across a restart.

use std::time::Duration;

use serde_json::{json, Value};

use crate::support::*;

fn look(app: &App, instruction: &str) -> Value {
    let r = app.post("/api/v1/look", &json!({ "instruction": instruction }));
    assert_eq!(r.status, 200, "{instruction}: {}", String::from_utf8_lossy(&r.body));
    r.json()
}

fn frames(app: &App) -> u64 {
    app.get("/api/v1/memory/status").json()["frames"].as_u64().unwrap()
}

fn written(app: &App, at_least: u64) {
    app.wait_until("the memory's writer", Duration::from_secs(20), || frames(app) >= at_least);
}

#[test]
fn looks_are_remembered_asked_by_text_gone_back_to_and_kept_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.model.dir = dir.path().join("models");
    let app = spawn_with(Options { cfg: cfg.clone(), ..Options::default() });
    assert_eq!(frames(&app), 0);
    let q = app.get("/api/v1/memory?query=the+mug");
    assert_eq!(q.status, 200, "{}", String::from_utf8_lossy(&q.body));
    assert_eq!(q.json()["remembered"], 0);
    assert!(q.json()["last_seen"].is_null());

    let mug = look(&app, "find the mug");
    written(&app, 1);
    let clock = look(&app, "find the clock");
    let n = mug["attempts"].as_array().unwrap().len() + clock["attempts"].as_array().unwrap().len();
    written(&app, n as u64);
    let status = app.get("/api/v1/memory/status").json();
    assert!(status["file_bytes"].as_u64().unwrap() > 0 && status["max_frames"] == 100_000, "{status}");

    // The answer: every field the guide names, the newest seen first.
    let a = app.get("/api/v1/memory?query=the%20mug&limit=3").json();
    assert_eq!(a["query"], "the mug");
    assert!(a["frames"].as_array().unwrap().len() <= 3);
    let best = &a["last_seen"];
    assert_eq!(best, &a["frames"][0], "{a}");
    for k in ["id", "t", "at", "age_s", "joints", "score", "confidence", "seen", "thumbnail_url", "room", "model"] {
        assert!(best.get(k).is_some(), "{k} missing: {best}");
    }
    let ts: Vec<f64> = a["frames"].as_array().unwrap().iter().map(|f| f["t"].as_f64().unwrap()).collect();
    assert!(ts.windows(2).all(|w| w[0] >= w[1]), "seen frames newest first: {ts:?}");
    // With the test double every frame counts as seen: the clock's look is the newest.
    assert_eq!(best["joints"]["commanded"], clock["joints"]["commanded"], "{a}");
    // The mug's frames score highest for "the mug" (the oracle's embeddings).
    let by_score = app.get("/api/v1/memory?query=the+mug&limit=100").json();
    let top = by_score["frames"]
        .as_array()
        .unwrap()
        .iter()
        .max_by(|x, y| x["score"].as_f64().unwrap().total_cmp(&y["score"].as_f64().unwrap()))
        .unwrap();
    assert_eq!(top["joints"]["commanded"], mug["joints"]["commanded"], "{by_score}");
    let thumb = app.get(best["thumbnail_url"].as_str().unwrap());
    assert_eq!((thumb.status, thumb.content_type.as_str()), (200, "image/jpeg"));
    let img = image::load_from_memory(&thumb.body).unwrap();
    assert_eq!(img.width(), 160, "memory.thumbnail_px wide");

    // The same question in words, through /look: the memory answers, the arm stays.
    let events = app.core.events.subscribe();
    let before = app.core.arm.snapshot().commanded;
    let r = app.post("/api/v1/look", &json!({ "instruction": "Where did you last see the mug?" }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let r = r.json();
    assert_eq!((r["resolved_as"].as_str(), r["query"].as_str()), (Some("memory"), Some("the mug")), "{r}");
    assert!(r["last_seen"].is_object());
    assert_eq!(app.core.arm.snapshot().commanded, before, "a memory question does not move the arm");
    let mut events = events;
    let mut answered = None;
    while let Ok(e) = events.try_recv() {
        let v = serde_json::to_value(&e).unwrap();
        if v["type"] == "memory_answered" {
            answered = Some(v);
        }
    }
    let answered = answered.expect("a memory_answered event");
    assert_eq!((answered["seen"].as_bool(), answered["via"].as_str()), (Some(true), Some("http")), "{answered}");
    assert!(answered["text"].as_str().unwrap().starts_with("I last saw the mug"), "{answered}");

    // Go there: the mug's frame, through the motion queue.
    let mug_frame = top["id"].as_i64().unwrap();
    let c = frames(&app);
    let g = app.post(&format!("/api/v1/memory/{mug_frame}/go"), &json!({}));
    assert_eq!(g.status, 200, "{}", String::from_utf8_lossy(&g.body));
    assert_eq!(g.json()["resolved_as"], "memory");
    assert_eq!(g.json()["joints"]["commanded"], mug["joints"]["commanded"]);
    let d = app.sight_distances();
    assert_eq!(d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0, "mug", "{d:?}");
    written(&app, c + 1);

    // The refusals.
    for (path, status, code) in [
        ("/api/v1/memory", 422, "invalid_field"),
        ("/api/v1/memory?query=mug&limit=0", 422, "out_of_range"),
        ("/api/v1/memory?query=mug&limit=x", 422, "out_of_range"),
        ("/api/v1/memory?query=%20", 422, "invalid_instruction"),
        ("/api/v1/memory/abc/thumbnail.jpg", 404, "not_found"),
        ("/api/v1/memory/999999/thumbnail.jpg", 404, "not_found"),
    ] {
        let r = app.get(path);
        assert_eq!((r.status, r.code()), (status, code.to_string()), "{path}: {}", String::from_utf8_lossy(&r.body));
    }
    let r = app.post("/api/v1/memory/999999/go", &json!({}));
    assert_eq!((r.status, r.code().as_str()), (404, "not_found"));

    // Kept across a restart.
    let kept = frames(&app);
    app.stop().unwrap();
    let app = spawn_with(Options { cfg, ..Options::default() });
    assert_eq!(frames(&app), kept);
    let a = app.get("/api/v1/memory?query=the+mug").json();
    assert_eq!(a["remembered"].as_u64(), Some(kept));
    assert!(a["last_seen"].is_object(), "{a}");
    app.stop().unwrap();
}

#[test]
fn forgetting_all_or_before_a_time() {
    let app = spawn_app();
    let attempts = |v: &Value| v["attempts"].as_array().unwrap().len() as u64;
    let first = attempts(&look(&app, "find the mug"));
    written(&app, first);
    assert_eq!(frames(&app), first);
    let newest_first = app.get("/api/v1/memory/status").json()["newest"].as_f64().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let total = first + attempts(&look(&app, "find the clock"));
    written(&app, total);

    let bad = app.delete("/api/v1/memory?before=yesterday");
    assert_eq!((bad.status, bad.code().as_str()), (422, "invalid_field"));
    assert_eq!(frames(&app), total, "a bad time forgets nothing");
    // Before a time between the looks (RFC 3339 to the second would not separate them).
    let cut = newest_first + 0.001;
    let r = app.delete(&format!("/api/v1/memory?before={cut}"));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["forgotten"].as_u64(), Some(first));
    assert_eq!(frames(&app), total - first);
    let oldest = app.get("/api/v1/memory/status").json()["oldest"].as_f64().unwrap();
    assert!(oldest >= cut, "{oldest} < {cut}");
    // RFC 3339, a time before everything: nothing.
    let r = app.delete("/api/v1/memory?before=2000-01-01T00:00:00Z");
    assert_eq!(r.json()["forgotten"].as_u64(), Some(0));
    // All.
    let r = app.delete("/api/v1/memory");
    assert_eq!(r.json()["forgotten"].as_u64(), Some(total - first));
    assert_eq!(frames(&app), 0);
    let a = app.get("/api/v1/memory?query=the+clock").json();
    assert!(a["frames"].as_array().unwrap().is_empty() && a["last_seen"].is_null(), "{a}");
    // Remembering goes on afterwards.
    look(&app, "find the mug");
    written(&app, 1);
    app.stop().unwrap();
}

#[test]
fn nothing_is_remembered_or_shown_in_privacy_mode() {
    let app = spawn_app();
    look(&app, "find the mug");
    written(&app, 1);
    let before = frames(&app);
    let id = app.get("/api/v1/memory?query=the+mug").json()["frames"][0]["id"].as_i64().unwrap();
    // A camera frame taken before privacy mode, offered to the memory after it went on.
    let shot = app.core.camera.latest().unwrap();
    assert!(!shot.private);
    let r = app.post("/api/v1/privacy", &json!({ "on": true }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = vec![1.0 / (app.core.vlm.dim() as f32).sqrt(); app.core.vlm.dim()];
    let joints = gaze::service::motion::Joints { commanded: [0.0; 4], measured: [0.0; 6] };
    gaze::service::memory::remember(&app.core, gaze::service::memory::Source::Look, &shot, &v, joints, None);
    // And the privacy frame itself.
    let covered = app.core.camera.latest().unwrap();
    gaze::service::memory::remember(&app.core, gaze::service::memory::Source::Look, &covered, &v, joints, None);
    for (path, what) in [
        ("/api/v1/memory?query=the+mug".to_string(), "a question"),
        (format!("/api/v1/memory/{id}/thumbnail.jpg"), "a thumbnail"),
    ] {
        let r = app.get(&path);
        assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"), "{what}");
    }
    let r = app.post("/api/v1/look", &json!({ "instruction": "where did you last see the mug?" }));
    assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"));
    let r = app.post(&format!("/api/v1/memory/{id}/go"), &json!({}));
    assert_eq!((r.status, r.code().as_str()), (423, "privacy_mode"));
    // Give a writer every chance to write what it should not.
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(frames(&app), before, "nothing was written in privacy mode");
    assert_eq!(app.core.memory.status().written, before);
    // Forgetting works in privacy mode too.
    assert_eq!(app.delete("/api/v1/memory").json()["forgotten"].as_u64(), Some(before));
    app.post("/api/v1/privacy", &json!({ "on": false }));
    look(&app, "find the mug");
    written(&app, 1);
    app.stop().unwrap();
}
