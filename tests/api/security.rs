//! The request policy over plain HTTP: Host, Origin, CORS, content type, early 413, and
//! the token's edge cases. The same attacks from a real browser page are in `browser.rs`.

use serde_json::json;

use crate::support::*;

const LOOK: &str = r#"{"instruction":"look at the clock"}"#;

fn post(host: &str, path: &str, extra: &str, body: &str) -> String {
    format!(
        "POST {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
}

fn get(host: &str, path: &str, extra: &str) -> String {
    format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n")
}

#[test]
fn requests_from_other_origins_are_refused() {
    let app = spawn_app();
    let h = app.host();
    let json_type = "Content-Type: application/json\r\n";
    // The issue's reproduction: a typed or untyped body from another origin.
    for extra in
        ["Origin: http://evil.example\r\n", "Origin: http://evil.example\r\nContent-Type: application/json\r\n"]
    {
        let r = app.raw(&post(&h, "/api/v1/look", extra, LOOK));
        assert_eq!((r.status, r.code().as_str()), (403, "origin_not_allowed"), "{extra:?}");
        assert!(r.json()["error"]["message"].as_str().unwrap().contains("allowed_origins"));
        assert!(r.header("access-control-allow-origin").is_none(), "no CORS for others");
    }
    // Sandboxed frames and file pages send `null`; a page on the daemon's own port but
    // another host is another origin.
    for origin in ["null", "http://127.0.0.1:1", "https://evil.example", "http://localhost.evil.example"] {
        let r =
            app.raw(&post(&h, "/api/v1/pose", &format!("Origin: {origin}\r\n{json_type}"), r#"{"joints":[10,0,0,0]}"#));
        assert_eq!(r.status, 403, "{origin}");
    }
    let r = app.raw(&post(&h, "/api/v1/stop", "Origin: http://evil.example\r\n", ""));
    assert_eq!(r.status, 403, "a body-less state change too");
    let r = app.raw(&get(&h, "/api/v1/state", "Origin: http://evil.example\r\n"));
    assert_eq!(r.status, 403, "reads from another origin too");
    // The WebSocket upgrade, before any slot is taken.
    let ws = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    let r = app.raw(&format!("GET /api/v1/ws HTTP/1.1\r\nHost: {h}\r\n{ws}Origin: http://evil.example\r\n\r\n"));
    assert_eq!((r.status, r.code().as_str()), (403, "origin_not_allowed"));
    assert!(!app.arm_commanded(), "nothing moved the arm");
    assert_eq!(app.metric("gaze_looks_total"), 0.0);

    // The daemon's own page: same host and port.
    let own = format!("Origin: http://{h}\r\n");
    let r = app.raw(&format!("GET /api/v1/ws HTTP/1.1\r\nHost: {h}\r\n{ws}{own}\r\n"));
    assert_eq!(r.status, 101);
    let r = app.raw(&post(&h, "/api/v1/look", &format!("{own}{json_type}"), LOOK));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert!(app.arm_commanded());
    // Without an Origin (curl, Home Assistant, `gaze look`) nothing changes.
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
}

#[test]
fn bodies_must_say_they_are_json() {
    let app = spawn_app();
    let h = app.host();
    // `curl -H 'Content-Type:'`, a beacon's or a blob's untyped body, a form.
    for extra in
        ["", "Content-Type: text/plain;charset=UTF-8\r\n", "Content-Type: application/x-www-form-urlencoded\r\n"]
    {
        let r = app.raw(&post(&h, "/api/v1/look", extra, LOOK));
        assert_eq!((r.status, r.code().as_str()), (415, "unsupported_media_type"), "{extra:?}");
        assert!(r.json()["error"]["message"].as_str().unwrap().contains("application/json"));
    }
    let chunked = format!(
        "POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n{:x}\r\n{LOOK}\r\n0\r\n\r\n",
        LOOK.len()
    );
    assert_eq!(app.raw(&chunked).status, 415, "a chunked body too");
    assert!(!app.arm_commanded());
    // No body needs no type; parameters and +json are fine.
    assert_eq!(app.raw(&post(&h, "/api/v1/stop", "", "")).status, 200);
    assert_eq!(app.raw(&post(&h, "/api/v1/pb/reset", "", "")).status, 200);
    let r = app.raw(&post(&h, "/api/v1/look", "Content-Type: application/json; charset=utf-8\r\n", LOOK));
    assert_eq!(r.status, 200);
}

#[test]
fn foreign_host_names_are_misdirected() {
    let mut opts = Options::default();
    opts.cfg.server.allowed_hosts = vec!["gaze.lan".into()];
    opts.cfg.server.public_url = Some("https://gaze.example/".into());
    let app = spawn_with(opts);
    let port = app.addr.port();
    // DNS rebinding: the attacker's name now points at the daemon; the browser sends it.
    for host in ["attacker.example".to_string(), format!("attacker.example:{port}"), format!("gaze.lan.evil:{port}")] {
        for req in [
            get(&host, "/api/v1/state", ""),
            get(&host, "/", ""),
            post(&host, "/api/v1/look", "Content-Type: application/json\r\n", LOOK),
        ] {
            let r = app.raw(&req);
            assert_eq!((r.status, r.code().as_str()), (421, "host_not_allowed"), "{req:?}");
        }
    }
    // Same-origin requests of a rebound page are refused by their Host as well.
    let r = app.raw(&post(
        &format!("attacker.example:{port}"),
        "/api/v1/look",
        &format!("Origin: http://attacker.example:{port}\r\nContent-Type: application/json\r\n"),
        LOOK,
    ));
    assert_eq!(r.status, 421);
    assert!(!app.arm_commanded());
    for host in [app.host(), format!("localhost:{port}"), "LOCALHOST".into(), "gaze.lan".into(), "gaze.example".into()]
    {
        assert_eq!(app.raw(&get(&host, "/api/v1/state", "")).status, 200, "{host}");
    }
    // A page served through the public URL is the daemon's own.
    let r = app.raw(&post(
        "gaze.example",
        "/api/v1/look",
        "Origin: https://gaze.example\r\nContent-Type: application/json\r\n",
        LOOK,
    ));
    assert_eq!(r.status, 200);
    // A malformed Host is a bad request.
    assert_eq!(app.raw(&get("user@localhost", "/api/v1/state", "")).status, 400);
}

#[test]
fn cors_answers_allowed_origins_only() {
    let mut opts = Options::default();
    opts.cfg.server.allowed_origins = vec!["http://ha.local:8123".into()];
    let app = spawn_with(opts);
    let h = app.host();
    let preflight = |origin: &str| {
        app.raw(&format!(
            "OPTIONS /api/v1/look HTTP/1.1\r\nHost: {h}\r\nOrigin: {origin}\r\nAccess-Control-Request-Method: POST\r\nAccess-Control-Request-Headers: content-type\r\nConnection: close\r\n\r\n"
        ))
    };
    let ok = preflight("http://ha.local:8123");
    assert_eq!(ok.status, 204);
    assert_eq!(ok.header("access-control-allow-origin"), Some("http://ha.local:8123"));
    assert!(ok.header("access-control-allow-methods").unwrap().contains("POST"));
    assert!(ok.header("access-control-allow-headers").unwrap().contains("content-type"));
    let no = preflight("http://evil.example");
    assert_eq!((no.status, no.code().as_str()), (403, "origin_not_allowed"));
    assert!(no.headers.iter().all(|(k, _)| !k.starts_with("access-control-")), "nothing for others: {:?}", no.headers);
    // The allowed origin's own requests get the header, and work.
    let r =
        app.raw(&post(&h, "/api/v1/look", "Origin: http://ha.local:8123\r\nContent-Type: application/json\r\n", LOOK));
    assert_eq!(r.status, 200);
    assert_eq!(r.header("access-control-allow-origin"), Some("http://ha.local:8123"));
    // Requests without an Origin get no CORS headers at all.
    let r = app.raw(&get(&h, "/api/v1/state", ""));
    assert!(r.header("access-control-allow-origin").is_none());
}

#[test]
fn a_declared_body_over_the_limit_is_413_at_once() {
    let app = spawn_app();
    let h = app.host();
    // Headers only: the body never comes. The reply must not wait for it (10 s read limit).
    let r = app.raw(&format!(
        "POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n"
    ));
    assert_eq!((r.status, r.code().as_str()), (413, "body_too_large"));
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("16384"));
}

#[test]
fn query_tokens_are_url_decoded() {
    let mut opts = Options::default();
    opts.cfg.server.token = Some("a+b/c==xyz1".into());
    opts.cfg.server.protect_reads = true;
    let app = spawn_with(opts);
    // As the control page sends it: encodeURIComponent("a+b/c==xyz1").
    assert_eq!(app.get("/api/v1/state?access_token=a%2Bb%2Fc%3D%3Dxyz1").status, 200);
    assert_eq!(app.get("/api/v1/snapshot.jpg?x=1&access_token=a%2Bb%2Fc%3D%3Dxyz1").status, 200);
    assert_eq!(app.get("/api/v1/state?access_token=a%2Bb%2Fc%3D%3Dxyz").status, 401);
    assert_eq!(app.get("/api/v1/state?access_token=").status, 401);
    // The browser's WebSocket cannot send a header: the query token opens it.
    let h = app.host();
    let ws = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    assert_eq!(app.raw(&format!("GET /api/v1/ws HTTP/1.1\r\nHost: {h}\r\n{ws}\r\n")).status, 401);
    let r = app.raw(&format!("GET /api/v1/ws?access_token=a%2Bb%2Fc%3D%3Dxyz1 HTTP/1.1\r\nHost: {h}\r\n{ws}\r\n"));
    assert_eq!(r.status, 101);
}
