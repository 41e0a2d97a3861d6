//! `GET /looks` (the recent looks, newest first, paged, kept across restarts), `GET /auth`
//! (checking a token), the simulator's vocabulary, and the control page's files.

use serde_json::{json, Value};

use crate::support::*;

fn look(app: &App, instruction: &str) -> Value {
    let r = app.post("/api/v1/look", &json!({ "instruction": instruction }));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    r.json()
}

fn ids(page: &Value) -> Vec<u64> {
    page["looks"].as_array().unwrap().iter().map(|l| l["id"].as_u64().unwrap()).collect()
}

#[test]
fn looks_are_listed_newest_first_a_page_at_a_time_and_kept_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = Options::default();
    opts.cfg.service.looks_dir = Some(dir.path().to_path_buf());
    opts.cfg.service.keep_looks = 3;
    let cfg = opts.cfg.clone();
    let app = spawn_with(opts);
    assert_eq!(app.get("/api/v1/looks").json()["looks"], json!([]));
    let done: Vec<Value> =
        ["find the mug", "the clock", "headphones", "find the bottle"].iter().map(|i| look(&app, i)).collect();
    let all: Vec<u64> = done.iter().map(|l| l["id"].as_u64().unwrap()).collect();

    // Newest first, at most keep_looks, one page at a time.
    let first = app.get("/api/v1/looks?limit=2").json();
    assert_eq!(ids(&first), [all[3], all[2]], "{first}");
    assert_eq!(first["total"], 3);
    assert_eq!(first["keep"], 3);
    assert_eq!(first["next_before"], all[2]);
    let l = &first["looks"][0];
    assert_eq!(l["instruction"], "find the bottle");
    assert_eq!(l["joints"], done[3]["joints"]);
    assert_eq!(l["snapshot_url"], done[3]["snapshot_url"]);
    assert_eq!(l["score"], done[3]["predicted"]["score"]);
    assert!(l["time"].as_f64().unwrap() > 1.7e9, "{l}");
    let second = app.get(&format!("/api/v1/looks?limit=2&before={}", all[2])).json();
    assert_eq!(ids(&second), [all[1]], "{second}");
    assert_eq!(second["next_before"], Value::Null);

    // Bad paging is answered in the API's error shape.
    for q in ["limit=0", "limit=101", "limit=x", "before=-1"] {
        let r = app.get(&format!("/api/v1/looks?{q}"));
        assert_eq!(r.status, 422, "{q}");
        r.code();
    }
    app.stop().unwrap();

    // After a restart: the same looks, their snapshots, and new ids after theirs.
    let app = spawn_with(Options { cfg, ..Options::default() });
    let kept = app.get("/api/v1/looks").json();
    assert_eq!(ids(&kept), [all[3], all[2], all[1]], "{kept}");
    let shot = app.get(kept["looks"][0]["snapshot_url"].as_str().unwrap());
    assert_eq!(shot.status, 200);
    assert_eq!(shot.content_type, "image/jpeg");
    assert!(image::load_from_memory(&shot.body).is_ok());
    let forgotten = app.get(done[0]["snapshot_url"].as_str().unwrap());
    assert_eq!(forgotten.status, 404, "look {} is beyond keep_looks", all[0]);
    let next = look(&app, "find the mug");
    assert!(next["id"].as_u64().unwrap() > all[3], "a new look reuses an old id: {next}");
    assert_eq!(ids(&app.get("/api/v1/looks").json())[0], next["id"].as_u64().unwrap());
    let mut files: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    app.stop().unwrap();
    files.retain(|f| f.ends_with(".json"));
    assert!(files.len() <= 3, "more than keep_looks records on disk: {files:?}");
}

#[test]
fn auth_says_whether_a_token_is_needed_and_whether_it_is_right() {
    let app = spawn_app();
    assert_eq!(
        app.get("/api/v1/auth").json(),
        json!({ "token_required": false, "protect_reads": false, "authorized": true })
    );
    drop(app);

    let mut opts = Options::default();
    // (A token of at least 8 printable characters: the server refuses others at start.)
    opts.cfg.server.token = Some("s3cret-token".into());
    let app = spawn_with(opts);
    assert_eq!(
        app.get("/api/v1/auth").json(),
        json!({ "token_required": true, "protect_reads": true, "authorized": false })
    );
    let wrong = app.get_with("/api/v1/auth", &[("authorization", "Bearer nope")]);
    assert_eq!(wrong.status, 401);
    assert_eq!(wrong.code(), "unauthorized");
    let right = app.get_with("/api/v1/auth", &[("authorization", "Bearer s3cret-token")]);
    assert_eq!(right.json()["authorized"], true);
    assert_eq!(app.get("/api/v1/auth?access_token=s3cret-token").json()["authorized"], true);
    assert_eq!(app.get("/api/v1/auth?access_token=s3cret-toke").status, 401);
    // The page's files need no token (the page asks for it); the API behind does.
    for path in ["/", "/static/app.js", "/static/api.js", "/static/pbmap.js", "/static/style.css"] {
        assert_eq!(app.get(path).status, 200, "{path}");
    }
    assert_eq!(app.get("/api/v1/looks").status, 401);
    // Only the page's own files are public: anything else under /static is behind the token.
    assert_eq!(app.get("/static/secrets.txt").status, 401);
}

#[test]
fn the_page_is_built_in_with_its_policy_and_a_folder_can_stand_in() {
    let app = spawn_app();
    let page = app.get("/");
    assert!(page.content_type.starts_with("text/html"), "{}", page.content_type);
    let html = String::from_utf8(page.body).unwrap();
    assert!(html.contains("/static/app.js"));
    let js = app.get_with("/static/app.js", &[]);
    assert!(js.content_type.starts_with("text/javascript"), "{}", js.content_type);
    assert_eq!(js.body, include_bytes!("../../web/app.js"));
    let raw = app.raw(&format!("GET /static/app.js HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n", app.host()));
    let csp = raw.header("content-security-policy").expect("a content security policy");
    assert!(csp.contains("default-src 'self'") && csp.contains("frame-ancestors 'none'"), "{csp}");
    assert_eq!(raw.header("x-content-type-options"), Some("nosniff"));
    for path in ["/static/", "/static/../Cargo.toml", "/static/%2e%2e%2fCargo.toml", "/static/index.htm"] {
        let r = app.get(path);
        assert_eq!(r.status, 404, "{path}");
        r.code();
    }
    drop(app);

    // server.web_dir: the same names from a folder, read at each request.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("index.html"), "<!doctype html><title>dev copy</title>").unwrap();
    let mut opts = Options::default();
    opts.cfg.server.web_dir = Some(dir.path().to_path_buf());
    let app = spawn_with(opts);
    assert!(String::from_utf8(app.get("/").body).unwrap().contains("dev copy"));
    std::fs::write(dir.path().join("index.html"), "<!doctype html><title>edited</title>").unwrap();
    assert!(String::from_utf8(app.get("/").body).unwrap().contains("edited"));
    let missing = app.get("/static/app.js");
    assert_eq!(missing.status, 404, "a file the folder lacks");
    assert!(missing.json()["error"]["message"].as_str().unwrap().contains("web_dir"));
}

#[test]
fn the_simulator_names_what_can_be_asked_for() {
    let app = spawn_app();
    let s = app.get("/api/v1/sim/state").json();
    let objects: Vec<&str> = s["objects"].as_array().unwrap().iter().map(|o| o.as_str().unwrap()).collect();
    assert_eq!(objects, BASIC_OBJECTS, "{s}");
}

#[test]
fn the_openapi_document_describes_looks_and_auth() {
    let app = spawn_app();
    let doc = app.get("/api/v1/openapi.json").json();
    let looks = &doc["paths"]["/api/v1/looks"]["get"];
    assert!(looks.is_object(), "no GET /looks in {}", doc["paths"]);
    let params: Vec<&str> =
        looks["parameters"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(params, ["limit", "before"]);
    assert!(doc["components"]["schemas"]["LooksResponse"].is_object());
    assert!(doc["components"]["schemas"]["LookRecord"].is_object());
    assert!(doc["paths"]["/api/v1/auth"]["get"].is_object());
    assert!(doc["components"]["schemas"]["SimStateResponse"]["properties"]["objects"].is_object());
}
