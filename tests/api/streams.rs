//! The MJPEG stream, the WebSocket, metrics and the OpenAPI document.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::support::*;

/// Reads `n` JPEG parts of the MJPEG stream over a raw socket, as a browser would.
pub(crate) fn read_mjpeg_parts(app: &App, n: usize) -> (String, Vec<Vec<u8>>) {
    let mut s = TcpStream::connect(app.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET /api/v1/stream.mjpg HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    let mut r = BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert!(line.starts_with("HTTP/1.1 200"), "{line}");
    let mut content_type = String::new();
    let mut chunked = false;
    loop {
        line.clear();
        r.read_line(&mut line).unwrap();
        let l = line.trim_end().to_ascii_lowercase();
        if l.is_empty() {
            break;
        }
        if let Some(v) = l.strip_prefix("content-type:") {
            content_type = v.trim().to_string();
        }
        if l == "transfer-encoding: chunked" {
            chunked = true;
        }
    }
    assert!(chunked, "a stream of unknown length is chunked");
    // De-chunk into a byte buffer until n parts have arrived.
    let mut data = Vec::new();
    let mut parts = Vec::new();
    while parts.len() < n {
        line.clear();
        r.read_line(&mut line).unwrap();
        let size = usize::from_str_radix(line.trim(), 16).unwrap();
        let mut chunk = vec![0; size + 2];
        r.read_exact(&mut chunk).unwrap();
        data.extend_from_slice(&chunk[..size]);
        parts = split_parts(&data);
    }
    (content_type, parts)
}

/// Splits a multipart body into its complete JPEG parts.
fn split_parts(data: &[u8]) -> Vec<Vec<u8>> {
    let text_at = |i: usize| String::from_utf8_lossy(&data[i..]).to_string();
    let mut out = Vec::new();
    let mut i = 0;
    while i < data.len() {
        let rest = text_at(i);
        let Some(h_end) = rest.find("\r\n\r\n") else { break };
        let head = &rest[..h_end];
        assert!(head.starts_with("--gazeframe"), "part starts with the boundary: {head:?}");
        assert!(head.to_ascii_lowercase().contains("content-type: image/jpeg"), "{head}");
        let len: usize = head
            .lines()
            .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length: ").map(|v| v.trim().parse().unwrap()))
            .expect("parts have a length");
        let start = i + h_end + 4;
        if start + len + 2 > data.len() {
            break;
        }
        out.push(data[start..start + len].to_vec());
        i = start + len + 2;
    }
    out
}

#[test]
fn mjpeg_stream_sends_fresh_jpegs() {
    let app = spawn_app();
    let (ct, parts) = read_mjpeg_parts(&app, 3);
    assert_eq!(ct, "multipart/x-mixed-replace; boundary=gazeframe");
    for p in &parts {
        let img = image::load_from_memory(p).expect("each part is a JPEG");
        assert_eq!(img.width(), 224);
    }
    assert_ne!(parts[0], parts[1], "new frames, not the same one again");
    // The stream released its client slot when the socket closed.
    app.wait_until("the stream slot to be released", Duration::from_secs(5), || {
        app.core.stream_clients.load(std::sync::atomic::Ordering::SeqCst) == 0
    });
}

#[test]
fn too_many_stream_clients_are_refused() {
    let mut opts = Options::default();
    opts.cfg.server.max_stream_clients = 1;
    let app = spawn_with(opts);
    let mut first = TcpStream::connect(app.addr).unwrap();
    write!(first, "GET /api/v1/stream.mjpg HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    let mut buf = [0u8; 12];
    first.read_exact(&mut buf).unwrap();
    assert_eq!(&buf, b"HTTP/1.1 200");
    let r = app.get("/api/v1/stream.mjpg");
    assert_eq!(r.status, 429);
    assert_eq!(r.code(), "too_many_clients");
}

fn ws_connect(app: &App) -> tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>> {
    let (ws, resp) = tungstenite::connect(format!("ws://{}/api/v1/ws", app.addr)).unwrap();
    assert_eq!(resp.status().as_u16(), 101);
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    ws
}

fn next_json(ws: &mut tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>) -> Value {
    loop {
        match ws.read().expect("a message") {
            tungstenite::Message::Text(t) => return serde_json::from_str(&t).unwrap(),
            tungstenite::Message::Close(_) => panic!("closed"),
            _ => {}
        }
    }
}

#[test]
fn websocket_sends_state_and_look_events() {
    let app = spawn_app();
    let mut ws = ws_connect(&app);
    let first = next_json(&mut ws);
    assert_eq!(first["type"], "state", "{first}");
    assert_eq!(first["state"]["arm"]["status"]["online"], true);
    let look = std::thread::scope(|s| {
        let h = s.spawn(|| app.post("/api/v1/look", &json!({ "instruction": "find the clock" })));
        let mut seen = vec![];
        let mut states = 0;
        let deadline = Instant::now() + Duration::from_secs(20);
        while !seen.contains(&"look_done".to_string()) {
            assert!(Instant::now() < deadline, "no look_done; saw {seen:?}");
            let m = next_json(&mut ws);
            match m["type"].as_str().unwrap() {
                "state" => states += 1,
                "event" => seen.push(m["event"]["type"].as_str().unwrap().to_string()),
                other => panic!("unexpected message {other}: {m}"),
            }
        }
        assert!(seen.contains(&"look_started".to_string()), "{seen:?}");
        assert!(seen.iter().position(|e| e == "look_started") < seen.iter().position(|e| e == "look_done"));
        assert!(states >= 1, "state keeps coming meanwhile");
        h.join().unwrap()
    });
    assert_eq!(look.status, 200);
    // Devices going offline are events too.
    app.camera_offline.store(true, std::sync::atomic::Ordering::SeqCst);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        assert!(Instant::now() < deadline, "no camera_offline event");
        let m = next_json(&mut ws);
        if m["type"] == "event" && m["event"]["type"] == "camera_offline" {
            assert!(m["event"]["detail"].as_str().unwrap().contains("unplugged"));
            break;
        }
    }
    ws.close(None).ok();
}

#[test]
fn websocket_route_refuses_plain_http() {
    let app = spawn_app();
    let r = app.get("/api/v1/ws");
    assert_eq!(r.status, 400);
    assert_eq!(r.code(), "websocket_required");
}

fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series).and_then(|v| v.trim().parse().ok()))
        .unwrap_or_else(|| panic!("no series {series} in\n{text}"))
}

#[test]
fn metrics_count_requests_looks_and_devices() {
    let app = spawn_app();
    for _ in 0..3 {
        assert_eq!(app.get("/api/v1/state").status, 200);
    }
    assert_eq!(app.post("/api/v1/look", &json!({ "instruction": "find the mug" })).status, 200);
    assert_eq!(app.get("/api/v1/jobs/4242").status, 404);
    let r = app.get("/api/v1/metrics");
    assert_eq!(r.status, 200);
    assert!(r.content_type.starts_with("text/plain"), "{}", r.content_type);
    let t = String::from_utf8(r.body).unwrap();
    assert_eq!(metric(&t, "gaze_http_requests_total{method=\"GET\",route=\"/api/v1/state\",status=\"200\"}"), 3.0);
    assert_eq!(metric(&t, "gaze_http_requests_total{method=\"GET\",route=\"/api/v1/jobs/{id}\",status=\"404\"}"), 1.0);
    assert_eq!(metric(&t, "gaze_http_request_duration_seconds_count{method=\"POST\",route=\"/api/v1/look\"}"), 1.0);
    assert_eq!(metric(&t, "gaze_looks_total"), 1.0);
    assert_eq!(metric(&t, "gaze_control_seconds_count"), 1.0);
    assert_eq!(metric(&t, "gaze_motion_seconds_count"), 1.0);
    assert_eq!(metric(&t, "gaze_arm_up"), 1.0);
    assert_eq!(metric(&t, "gaze_camera_up"), 1.0);
    assert!(metric(&t, "gaze_samples_total") >= 1.0, "the look's motion was sampled");
    assert!(t.contains("# TYPE gaze_pb_update_seconds histogram"));
}

#[test]
fn openapi_document_covers_every_route() {
    let app = spawn_app();
    let doc = app.get("/api/v1/openapi.json").json();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let paths: Vec<String> = doc["paths"].as_object().unwrap().keys().cloned().collect();
    let expected = [
        ("post", "/api/v1/look"),
        ("post", "/api/v1/pose"),
        ("post", "/api/v1/explore"),
        ("post", "/api/v1/stop"),
        ("get", "/api/v1/state"),
        ("get", "/api/v1/snapshot.jpg"),
        ("get", "/api/v1/looks/{id}/snapshot.jpg"),
        ("get", "/api/v1/looks"),
        ("get", "/api/v1/auth"),
        ("post", "/api/v1/jobs/{id}/cancel"),
        ("get", "/api/v1/stream.mjpg"),
        ("get", "/api/v1/ws"),
        ("get", "/api/v1/pb"),
        ("post", "/api/v1/pb/reset"),
        ("post", "/api/v1/trials"),
        ("get", "/api/v1/trials"),
        ("post", "/api/v1/train"),
        ("get", "/api/v1/jobs/{id}"),
        ("get", "/api/v1/models"),
        ("post", "/api/v1/models/{name}/activate"),
        ("get", "/api/v1/healthz"),
        ("get", "/api/v1/metrics"),
        ("get", "/api/v1/sim/state"),
        ("post", "/api/v1/sim/state"),
        ("get", "/api/v1/webhooks"),
        ("post", "/api/v1/webhooks/{name}/retry"),
        ("get", "/api/v1/presets"),
        ("post", "/api/v1/presets"),
        ("post", "/api/v1/presets/{name}/go"),
        ("patch", "/api/v1/presets/{name}"),
        ("delete", "/api/v1/presets/{name}"),
        ("get", "/api/v1/presets/{name}/thumbnail.jpg"),
        ("get", "/api/v1/privacy"),
        ("post", "/api/v1/privacy"),
        ("get", "/api/v1/watches"),
        ("post", "/api/v1/watches"),
        ("delete", "/api/v1/watches/{id}"),
        ("get", "/api/v1/watches/{id}/snapshot.jpg"),
        ("get", "/api/v1/patrols"),
        ("post", "/api/v1/patrols"),
        ("get", "/api/v1/patrols/{name}"),
        ("delete", "/api/v1/patrols/{name}"),
        ("post", "/api/v1/patrols/{name}/run"),
        ("get", "/api/v1/patrols/{name}/snapshots"),
        ("get", "/api/v1/patrols/{name}/snapshots/{id}"),
        ("post", "/api/v1/models/rollback"),
        ("post", "/api/v1/models/retrain"),
        ("get", "/api/v1/live"),
        ("post", "/api/v1/live"),
        ("post", "/api/v1/turn"),
        ("get", "/api/v1/memory"),
        ("delete", "/api/v1/memory"),
        ("get", "/api/v1/memory/status"),
        ("get", "/api/v1/memory/{id}/thumbnail.jpg"),
        ("post", "/api/v1/memory/{id}/go"),
    ];
    for (method, path) in expected {
        let op = &doc["paths"][path][method];
        assert!(op.is_object(), "{method} {path} is not documented; documented: {paths:?}");
        assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()), "{method} {path} has no responses");
    }
    let documented: usize = doc["paths"].as_object().unwrap().values().map(|p| p.as_object().unwrap().len()).sum();
    assert_eq!(documented, expected.len(), "every documented operation is in the list: {paths:?}");
    // And every documented path is served (not the 404 fallback); the endless stream has
    // its own test.
    for p in paths.iter().filter(|p| !p.ends_with("stream.mjpg")) {
        let concrete = p.replace("{id}", "1").replace("{name}", "double");
        let r = app.get(&concrete);
        let fallback = r.status == 404 && r.json()["error"]["message"].as_str().unwrap_or("").starts_with("no route");
        assert!(!fallback, "{p} is documented but not routed");
    }
    for schema in ["LookRequest", "LookResult", "ErrorBody", "StateResponse", "Event", "Job"] {
        assert!(doc["components"]["schemas"][schema].is_object(), "schema {schema} missing");
    }
    // The page is served at /.
    let page = app.get("/");
    assert_eq!(page.status, 200);
    let html = String::from_utf8_lossy(&page.body);
    assert!(html.contains("id=\"instruction\"") && html.contains("/static/app.js"), "the control page");
    let js = String::from_utf8(app.get("/static/app.js").body).unwrap();
    assert!(js.contains("/stream.mjpg") && js.contains("\"/pb\""), "the control page's script");
}
