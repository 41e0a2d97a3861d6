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
    // An https page on the daemon's own host and port is another origin: the daemon serves
    // plain HTTP (only `public_url` can say https).
    let https_own = format!("https://{h}");
    for origin in ["null", "http://127.0.0.1:1", "https://evil.example", "http://localhost.evil.example", &https_own] {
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

/// Issue 38: behind a port mapping (`docker run -p 8080:8080`, compose) the connection
/// arrives on the container's address while the client wrote the Docker host's
/// `127.0.0.1:8080` or its LAN address. Here the daemon listens on 127.0.0.1 and the
/// requests name other addresses and ports: the API, the page and the WebSocket answer
/// them (a name still gets 421; scripts/check-container.sh does the same through a real
/// port mapping into a network namespace).
#[test]
fn ip_addresses_are_the_daemon_whatever_the_connection_arrived_on() {
    let mut opts = Options::default();
    // An address listed in allowed_hosts loads (it used to be ignored).
    opts.cfg.server.allowed_hosts = vec!["192.168.1.20".into(), "::1".into()];
    let app = spawn_with(opts);
    let ws = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    for host in ["192.168.1.20:8080", "10.0.0.7:8080", "127.0.0.1:8080", "172.17.0.1", "[2001:db8::20]:8080"] {
        let r = app.raw(&get(host, "/api/v1/state", ""));
        assert_eq!(r.status, 200, "{host}: {}", String::from_utf8_lossy(&r.body));
        assert_eq!(app.raw(&get(host, "/", "")).status, 200, "the page by {host}");
        // The page loaded from that address is its own origin.
        let own = format!("Origin: http://{host}\r\n");
        let r = app.raw(&post(host, "/api/v1/look", &format!("{own}Content-Type: application/json\r\n"), LOOK));
        assert_eq!(r.status, 200, "a look from the page at {host}");
        let r = app.raw(&format!("GET /api/v1/ws HTTP/1.1\r\nHost: {host}\r\n{ws}{own}\r\n"));
        assert_eq!(r.status, 101, "the WebSocket at {host}");
    }
    // A page at another address (or port) is another origin.
    let r = app.raw(&post(
        "192.168.1.20:8080",
        "/api/v1/stop",
        "Origin: http://192.168.1.30:8080\r\nContent-Type: application/json\r\n",
        "{}",
    ));
    assert_eq!((r.status, r.code().as_str()), (403, "origin_not_allowed"));
    let r = app.raw(&post("192.168.1.20:8080", "/api/v1/stop", "Origin: http://192.168.1.20:3000\r\n", ""));
    assert_eq!(r.status, 403, "another port of the same address");
    // Names are still held to the list.
    let r = app.raw(&get("rebind.example:8080", "/api/v1/state", ""));
    assert_eq!((r.status, r.code().as_str()), (421, "host_not_allowed"));
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("IP address"));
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
    let app = spawn_with(opts);
    // As the control page sends it: encodeURIComponent("a+b/c==xyz1").
    assert_eq!(app.get("/api/v1/state?access_token=a%2Bb%2Fc%3D%3Dxyz1").status, 200);
    assert_eq!(app.get("/api/v1/snapshot.jpg?x=1&access_token=a%2Bb%2Fc%3D%3Dxyz1").status, 200);
    assert_eq!(app.get("/api/v1/state?access_token=a%2Bb%2Fc%3D%3Dxyz").status, 401);
    assert_eq!(app.get("/api/v1/state?access_token=").status, 401);
    // Trimmed as the header is.
    assert_eq!(app.get("/api/v1/state?access_token=%20a%2Bb%2Fc%3D%3Dxyz1%20").status, 200);
    let header = |v: &str| app.get_with("/api/v1/state", &[("authorization", v)]).status;
    assert_eq!(header("Bearer  a+b/c==xyz1 "), 200);
    // The scheme's name is case-insensitive (RFC 7235).
    for scheme in ["bearer", "BEARER", "BeArEr"] {
        assert_eq!(header(&format!("{scheme} a+b/c==xyz1")), 200, "{scheme}");
    }
    assert_eq!(header("Basic a+b/c==xyz1"), 401);
    // The browser's WebSocket cannot send a header: the query token opens it.
    let h = app.host();
    let ws = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    assert_eq!(app.raw(&format!("GET /api/v1/ws HTTP/1.1\r\nHost: {h}\r\n{ws}\r\n")).status, 401);
    let r = app.raw(&format!("GET /api/v1/ws?access_token=a%2Bb%2Fc%3D%3Dxyz1 HTTP/1.1\r\nHost: {h}\r\n{ws}\r\n"));
    assert_eq!(r.status, 101);
}

#[test]
fn two_host_headers_are_a_bad_request() {
    let app = spawn_app();
    let h = app.host();
    let r = app.raw(&format!("GET /api/v1/state HTTP/1.1\r\nHost: {h}\r\nHost: {h}\r\nConnection: close\r\n\r\n"));
    assert_eq!((r.status, r.code().as_str()), (400, "bad_host"));
    // Even when the second would be refused on its own, or the first.
    let r = app.raw(&format!(
        "GET /api/v1/state HTTP/1.1\r\nHost: {h}\r\nHost: attacker.example\r\nConnection: close\r\n\r\n"
    ));
    assert_eq!(r.status, 400);
    assert_eq!(r.header("connection"), Some("close"));
}

#[test]
fn an_undecodable_path_segment_gets_the_json_error_shape() {
    let app = spawn_app();
    let h = app.host();
    for path in [
        "/api/v1/presets/%FF/thumbnail.jpg",
        "/api/v1/jobs/%C3%28",
        "/api/v1/patrols/a%80/snapshots",
        "/api/v1/looks/%e2%82/snapshot.jpg",
    ] {
        let r = app.raw(&get(&h, path, ""));
        assert_eq!(r.status, 400, "{path}: {}", String::from_utf8_lossy(&r.body));
        assert!(r.header("content-type").unwrap_or("").starts_with("application/json"), "{path}: {:?}", r.headers);
        assert_eq!(r.code(), "bad_path", "{path}");
    }
    // A state change too, before its body is read.
    let r = app.raw(&post(&h, "/api/v1/presets/%FF/go", "Content-Type: application/json\r\n", "{}"));
    assert_eq!((r.status, r.code().as_str()), (400, "bad_path"));
    // Decodable ones go on to their handler.
    assert_eq!(app.raw(&get(&h, "/api/v1/presets/caf%C3%A9/thumbnail.jpg", "")).code(), "not_found");
}

/// A GET whose head is exactly `size` bytes long, request line and final CRLF included.
fn head_of(h: &str, size: usize) -> String {
    let start = format!("GET /api/v1/healthz HTTP/1.1\r\nHost: {h}\r\nConnection: close\r\nX-Pad: ");
    let end = "\r\n\r\n";
    let pad = size - start.len() - end.len();
    format!("{start}{}{end}", "a".repeat(pad))
}

#[test]
fn the_request_head_limit_is_64_kib() {
    let app = spawn_app();
    let h = app.host();
    let limit = gaze::api::server::MAX_HEAD_BYTES;
    assert_eq!(limit, 64 * 1024, "the stated limit (docs/guide/security.md)");
    assert_eq!(app.raw(&head_of(&h, limit)).status, 200, "a head of exactly the limit");
    assert_eq!(app.raw(&head_of(&h, limit - 1000)).status, 200);
    for size in [limit + 1, limit + 2000, 114 * 1024] {
        let mut s = std::net::TcpStream::connect(app.addr).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
        // The server may close while the rest of the head is still being sent.
        let _ = std::io::Write::write_all(&mut s, head_of(&h, size).as_bytes());
        let r = read_reply(&mut s).unwrap_or_else(|e| panic!("{size}: no reply: {e}"));
        assert_eq!(r.status, 431, "a head of {size} bytes");
    }
}

/// Reads a reply on a keep-alive connection, then whether the server closed it cleanly
/// (EOF, not a reset) without another request being sent.
fn reply_then_clean_close(s: &mut std::net::TcpStream) -> (RawReply, bool) {
    use std::io::Read;
    let r = read_reply(s).expect("a reply");
    let mut rest = [0u8; 64];
    let closed = matches!(s.read(&mut rest), Ok(0));
    (r, closed)
}

#[test]
fn early_answers_say_connection_close_and_close_cleanly() {
    let mut opts = Options::default();
    opts.cfg.server.token = Some("s3cret-token".into());
    let app = spawn_with(opts);
    let h = app.host();
    let auth = "Authorization: Bearer s3cret-token\r\n";
    let json_type = "Content-Type: application/json\r\n";
    // Keep-alive requests whose bodies are not (all) sent yet: each answer comes before
    // the body is read.
    let cases = [
        ("413", format!("POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\n{auth}{json_type}Content-Length: 100000\r\n\r\n{{\"in")),
        ("415", format!("POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\n{auth}Content-Type: text/plain\r\nContent-Length: 40\r\n\r\n")),
        ("401", format!("POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\n{json_type}Content-Length: 40\r\n\r\n{{")),
        ("404", format!("POST /api/v1/nowhere HTTP/1.1\r\nHost: {h}\r\n{auth}{json_type}Content-Length: 40\r\n\r\n")),
    ];
    for (status, req) in cases {
        let mut s = std::net::TcpStream::connect(app.addr).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
        std::io::Write::write_all(&mut s, req.as_bytes()).unwrap();
        let (r, closed) = reply_then_clean_close(&mut s);
        assert_eq!(r.status.to_string(), status, "{req:?}");
        assert_eq!(r.header("connection"), Some("close"), "{status}: the client is told before it sends again");
        assert!(closed, "{status}: the connection ends with a clean close");
    }
    // A request whose body was read keeps its connection.
    let mut s = std::net::TcpStream::connect(app.addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
    for _ in 0..2 {
        std::io::Write::write_all(
            &mut s,
            format!("POST /api/v1/pb/reset HTTP/1.1\r\nHost: {h}\r\n{auth}{json_type}Content-Length: 2\r\n\r\n{{}}")
                .as_bytes(),
        )
        .unwrap();
        let r = read_reply(&mut s).unwrap();
        assert_eq!(r.status, 200);
        assert_ne!(r.header("connection"), Some("close"));
    }
}

#[test]
fn a_body_that_does_not_arrive_in_time_is_408_and_closed() {
    let mut opts = Options::default();
    opts.cfg.server.body_read_timeout_s = 1.0;
    let app = spawn_with(opts);
    let h = app.host();
    // Half a body, then nothing; and a body trickled a byte at a time (each byte well
    // within any idle timeout, the whole far beyond the deadline).
    for trickle in [false, true] {
        let mut s = std::net::TcpStream::connect(app.addr).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_millis(300))).unwrap();
        std::io::Write::write_all(
            &mut s,
            format!("POST /api/v1/look HTTP/1.1\r\nHost: {h}\r\nContent-Type: application/json\r\nContent-Length: 400\r\n\r\n{{\"instruction\":").as_bytes(),
        )
        .unwrap();
        let start = std::time::Instant::now();
        let mut got = Vec::new();
        let mut buf = [0u8; 1024];
        let closed = loop {
            assert!(start.elapsed() < std::time::Duration::from_secs(20), "still open after 20 s: {got:?}");
            if trickle && std::io::Write::write_all(&mut s, b" ").is_err() {
                break true;
            }
            match std::io::Read::read(&mut s, &mut buf) {
                Ok(0) => break true,
                Ok(n) => got.extend_from_slice(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => break true,
                Err(_) => {}
            }
        };
        assert!(closed);
        let text = String::from_utf8_lossy(&got).to_ascii_lowercase();
        assert!(text.starts_with("http/1.1 408"), "trickle {trickle}: {text}");
        assert!(text.contains("connection: close") && text.contains("body_timeout"), "{text}");
    }
    assert!(!app.arm_commanded());
}
