//! Connections: slow, partial and idle ones are closed, the number open is capped with a
//! clear answer beyond it, client slots of streams and WebSockets come back whatever
//! happens to the handshake, and metric labels stay bounded.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use socket2::{Domain, Socket, Type};

use crate::support::*;

/// Whether the server closes `s` within `limit` (EOF or reset), reading what comes.
fn closed_by_server(s: &mut TcpStream, limit: Duration) -> bool {
    s.set_read_timeout(Some(limit)).unwrap();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) if e.kind() == ErrorKind::ConnectionReset => return true,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => return false,
            Err(e) => panic!("read: {e}"),
        }
    }
}

fn short_timeouts() -> App {
    let mut opts = Options::default();
    opts.cfg.server.header_read_timeout_s = 1.0;
    spawn_with(opts)
}

#[test]
fn silent_partial_and_idle_connections_are_closed() {
    let app = short_timeouts();
    let limit = Duration::from_secs(10);
    // Connected, says nothing.
    let mut silent = TcpStream::connect(app.addr).unwrap();
    // Half a request head, then nothing.
    let mut partial = TcpStream::connect(app.addr).unwrap();
    write!(partial, "GET /api/v1/state HTTP/1.1\r\nHost: {}\r\n", app.addr).unwrap();
    // A finished request on a keep-alive connection, then idle.
    let mut idle = TcpStream::connect(app.addr).unwrap();
    write!(idle, "GET /api/v1/healthz HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    idle.set_read_timeout(Some(limit)).unwrap();
    assert_eq!(read_reply(&mut idle).unwrap().status, 200);
    for (what, s) in [("silent", &mut silent), ("partial", &mut partial), ("idle keep-alive", &mut idle)] {
        assert!(closed_by_server(s, limit), "the {what} connection is still open after {limit:?}");
    }
}

#[test]
fn a_head_sent_one_byte_at_a_time_does_not_keep_its_connection() {
    let app = short_timeouts();
    let mut s = TcpStream::connect(app.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    write!(s, "GET /api/v1/state HTTP/1.1\r\nHost: {}\r\nX-Slow: ", app.addr).unwrap();
    // A byte every 100 ms never finishes the head; the header timer is not reset by bytes.
    let start = Instant::now();
    let closed = loop {
        if start.elapsed() > Duration::from_secs(10) {
            break false;
        }
        if s.write_all(b"a").is_err() {
            break true;
        }
        let mut buf = [0u8; 64];
        match s.read(&mut buf) {
            Ok(0) => break true,
            Err(e) if e.kind() == ErrorKind::ConnectionReset => break true,
            _ => std::thread::sleep(Duration::from_millis(100)),
        }
    };
    assert!(closed, "a one-byte-at-a-time head kept its connection for 10 s");
}

/// A connection from `source` (an address of this machine) to `to`.
fn connect_from(source: &str, to: SocketAddr) -> TcpStream {
    let s = Socket::new(Domain::IPV4, Type::STREAM, None).unwrap();
    s.bind(&format!("{source}:0").parse::<SocketAddr>().unwrap().into()).unwrap();
    s.connect(&to.into()).unwrap();
    s.into()
}

/// Opens a connection and makes sure the server counts it: one request answered, kept alive.
fn held(app: &App, source: &str) -> TcpStream {
    let mut s = connect_from(source, app.addr);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET /api/v1/healthz HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    assert_eq!(read_reply(&mut s).unwrap().status, 200);
    s
}

fn request_from(app: &App, source: &str) -> RawReply {
    let mut s = connect_from(source, app.addr);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET /api/v1/healthz HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n", app.addr).unwrap();
    read_reply(&mut s).unwrap()
}

#[test]
fn connections_over_the_cap_get_503_and_the_count_comes_back() {
    let mut opts = Options::default();
    opts.cfg.server.max_connections = 6;
    opts.cfg.server.max_connections_per_client = Some(4);
    let app = spawn_with(opts);
    // One client may hold 4; the fifth from it is refused, but another client gets in.
    let mine: Vec<TcpStream> = (0..4).map(|_| held(&app, "127.0.0.1")).collect();
    let r = request_from(&app, "127.0.0.1");
    assert_eq!((r.status, r.code().as_str()), (503, "too_many_connections"));
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("max_connections_per_client"));
    assert_eq!(r.header("connection"), Some("close"));
    let theirs: Vec<TcpStream> = (0..2).map(|_| held(&app, "127.0.0.2")).collect();
    // Six open: everyone is refused now, with the total named.
    let r = request_from(&app, "127.0.0.3");
    assert_eq!((r.status, r.code().as_str()), (503, "too_many_connections"));
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("server.max_connections"));
    drop(mine);
    drop(theirs);
    // Closed connections give their count back.
    app.wait_until("connections to be counted out", Duration::from_secs(10), || {
        request_from(&app, "127.0.0.1").status == 200
    });
    // (At least: the retries above may have been refused too, until the count came back.)
    assert!(app.metric("gaze_http_connections_refused_total{limit=\"per_client\"}") >= 1.0);
    assert!(app.metric("gaze_http_connections_refused_total{limit=\"total\"}") >= 1.0);
    assert_eq!(app.metric("gaze_http_connections_max"), 6.0);
    assert!(app.metric("gaze_http_connections") >= 1.0, "the /metrics request's own");
}

/// A valid WebSocket (or stream) request, reset before its reply is read.
fn reset_after(app: &App, request: &str) {
    let s = Socket::new(Domain::IPV4, Type::STREAM, None).unwrap();
    s.connect(&app.addr.into()).unwrap();
    s.set_linger(Some(Duration::ZERO)).unwrap();
    let mut s: TcpStream = s.into();
    s.write_all(request.as_bytes()).unwrap();
    drop(s); // SO_LINGER 0: a reset, not a FIN
}

#[test]
fn aborted_websocket_handshakes_give_their_slots_back() {
    let mut opts = Options::default();
    opts.cfg.server.max_ws_clients = 4;
    let app = spawn_with(opts);
    let upgrade = format!(
        "GET /api/v1/ws HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
        app.addr
    );
    for _ in 0..16 {
        reset_after(&app, &upgrade);
    }
    app.wait_until("every WebSocket slot to be free", Duration::from_secs(10), || {
        app.core.ws_clients.load(Ordering::SeqCst) == 0
    });
    // And a real client gets in and is served.
    for _ in 0..4 {
        let (mut ws, resp) = tungstenite::connect(format!("ws://{}/api/v1/ws", app.addr)).expect("a WebSocket slot");
        assert_eq!(resp.status().as_u16(), 101);
        assert!(matches!(ws.read().unwrap(), tungstenite::Message::Text(_)));
    }
}

#[test]
fn stream_slots_come_back_after_resets_and_silent_closes() {
    let mut opts = Options::default();
    opts.cfg.server.max_stream_clients = 2;
    let app = spawn_with(opts);
    let request = format!("GET /api/v1/stream.mjpg HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr);
    for _ in 0..16 {
        reset_after(&app, &request);
    }
    app.wait_until("every stream slot to be free", Duration::from_secs(10), || {
        app.core.stream_clients.load(Ordering::SeqCst) == 0
    });
    // With the camera offline the stream has nothing to send, so only the read side can
    // tell that the client left.
    app.camera_offline.store(true, Ordering::SeqCst);
    app.wait_until("the camera to be offline", Duration::from_secs(5), || {
        app.get("/api/v1/state").json()["camera"]["status"]["online"] == false
    });
    for _ in 0..4 {
        let mut s = TcpStream::connect(app.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        let mut head = [0u8; 12];
        s.read_exact(&mut head).unwrap();
        assert_eq!(&head, b"HTTP/1.1 200");
        drop(s);
        app.wait_until("the silent stream's slot to be free", Duration::from_secs(10), || {
            app.core.stream_clients.load(Ordering::SeqCst) == 0
        });
    }
}

#[test]
fn invented_methods_do_not_grow_the_metrics() {
    let app = spawn_app();
    let before = app.get("/api/v1/metrics").body.len();
    for i in 0..40 {
        let r = app.raw(&format!("XM{i:04} /api/v1/state HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n", app.addr));
        assert_eq!(r.status, 405);
    }
    let text = String::from_utf8(app.get("/api/v1/metrics").body).unwrap();
    assert!(!text.contains("XM00"), "a method as sent became a label");
    let others: f64 = text
        .lines()
        .filter(|l| l.starts_with("gaze_http_requests_total{method=\"other\""))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum();
    assert_eq!(others, 40.0, "counted under one label");
    // Two more series (request count and latency) at most, whatever the methods were.
    assert!(text.len() < before + 4096, "metrics grew from {before} to {} bytes", text.len());
}

#[test]
fn by_default_one_address_gets_an_eighth_of_the_connections() {
    let mut opts = Options::default();
    opts.cfg.server.max_connections = 16;
    let app = spawn_with(opts);
    // 16 / 8 = 2 from one address: two addresses cannot hold them all.
    let mine: Vec<TcpStream> = (0..2).map(|_| held(&app, "127.0.0.2")).collect();
    let theirs: Vec<TcpStream> = (0..2).map(|_| held(&app, "127.0.0.3")).collect();
    for from in ["127.0.0.2", "127.0.0.3"] {
        let r = request_from(&app, from);
        assert_eq!((r.status, r.code().as_str()), (503, "too_many_connections"), "{from}");
        assert!(r.json()["error"]["message"].as_str().unwrap().starts_with("2 connections"), "{:?}", r.json());
    }
    assert_eq!(request_from(&app, "127.0.0.4").status, 200, "a third address is served");
    drop((mine, theirs));
}

/// A WebSocket handshake from `source`: the raw reply (101 or a refusal) and the socket.
fn ws_from(app: &App, source: &str) -> (RawReply, TcpStream) {
    let mut s = connect_from(source, app.addr);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET /api/v1/ws HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
        app.addr
    )
    .unwrap();
    (read_reply(&mut s).unwrap(), s)
}

/// A stream request from `source`: the status line's code and the socket.
fn stream_from(app: &App, source: &str) -> (u16, TcpStream) {
    let mut s = connect_from(source, app.addr);
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET /api/v1/stream.mjpg HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    let mut head = [0u8; 12];
    s.read_exact(&mut head).unwrap();
    (String::from_utf8_lossy(&head[9..12]).parse().unwrap(), s)
}

#[test]
fn websocket_and_stream_slots_are_capped_per_address() {
    let mut opts = Options::default();
    opts.cfg.server.max_ws_clients = 16;
    opts.cfg.server.max_ws_clients_per_client = 3;
    opts.cfg.server.max_stream_clients = 8;
    opts.cfg.server.max_stream_clients_per_client = 2;
    let app = spawn_with(opts);
    let mut held_ws = vec![];
    for _ in 0..3 {
        let (r, s) = ws_from(&app, "127.0.0.2");
        assert_eq!(r.status, 101);
        held_ws.push(s);
    }
    let (r, _) = ws_from(&app, "127.0.0.2");
    assert_eq!((r.status, r.code().as_str()), (429, "too_many_clients"));
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("max_ws_clients_per_client"));
    // Another address still gets in: the owner's page keeps its live state.
    let (r, _other) = ws_from(&app, "127.0.0.3");
    assert_eq!(r.status, 101);
    assert_eq!(app.core.ws_clients.load(Ordering::SeqCst), 4);

    let streams: Vec<TcpStream> = (0..2)
        .map(|_| {
            let (code, s) = stream_from(&app, "127.0.0.2");
            assert_eq!(code, 200);
            s
        })
        .collect();
    assert_eq!(stream_from(&app, "127.0.0.2").0, 429);
    assert_eq!(stream_from(&app, "127.0.0.3").0, 200);
    // Leaving gives the address's slots back.
    drop(held_ws);
    drop(streams);
    app.wait_until("the address's WebSocket slots to come back", Duration::from_secs(10), || {
        ws_from(&app, "127.0.0.2").0.status == 101
    });
    app.wait_until("the address's stream slots to come back", Duration::from_secs(10), || {
        stream_from(&app, "127.0.0.2").0 == 200
    });
}

#[test]
fn a_websocket_client_that_answers_nothing_is_dropped() {
    let mut opts = Options::default();
    opts.cfg.server.ws_liveness_s = 1.0;
    let app = spawn_with(opts);
    // Reads nothing, so it answers no ping (its socket buffers would take minutes to fill).
    let (r, _silent) = ws_from(&app, "127.0.0.2");
    assert_eq!(r.status, 101);
    // A client that reads (tungstenite answers pings as it reads) stays.
    let (mut live, _) = tungstenite::connect(format!("ws://{}/api/v1/ws", app.addr)).unwrap();
    assert_eq!(app.core.ws_clients.load(Ordering::SeqCst), 2);
    let mut pings = 0;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(4) {
        match live.read().expect("the reading client stays connected") {
            tungstenite::Message::Ping(_) => pings += 1,
            tungstenite::Message::Close(_) => panic!("the reading client was closed"),
            _ => {}
        }
    }
    assert!(pings >= 2, "pinged at a third of the deadline: {pings}");
    app.wait_until("the silent client to be dropped", Duration::from_secs(10), || {
        app.core.ws_clients.load(Ordering::SeqCst) == 1
    });
    assert!(live.read().is_ok(), "the reading one is still served");
}

#[test]
fn a_stream_client_that_takes_nothing_is_dropped_after_the_write_timeout() {
    let mut opts = Options::default();
    opts.cfg.server.write_timeout_s = 1.0;
    opts.cfg.server.stream_fps = 60.0;
    opts.cfg.service.camera_fps = 60.0;
    let app = spawn_with(opts);
    // A small receive window, and nothing read: the server's writes stall.
    let s = Socket::new(Domain::IPV4, Type::STREAM, None).unwrap();
    s.set_recv_buffer_size(4096).unwrap();
    s.connect(&app.addr.into()).unwrap();
    let mut s: TcpStream = s.into();
    write!(s, "GET /api/v1/stream.mjpg HTTP/1.1\r\nHost: {}\r\n\r\n", app.addr).unwrap();
    app.wait_until("the stream to start", Duration::from_secs(10), || {
        app.core.stream_clients.load(Ordering::SeqCst) == 1
    });
    app.wait_until("the stalled stream to be dropped", Duration::from_secs(90), || {
        app.core.stream_clients.load(Ordering::SeqCst) == 0
    });
    drop(s);
}
