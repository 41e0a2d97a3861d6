//! Issue 31's lockout through the chat hooks, against the real `gaze serve` binary: many
//! connections from two loopback addresses POST `/api/v1/hooks/slack` (Slack on, plausible
//! signature headers) with `Content-Length: 16000` and then trickle their bodies, a byte
//! every two seconds. A third address must still be served meanwhile (each address gets
//! only its share of `server.max_connections`), and the slow connections must end with the
//! body deadline (`408`, closed) rather than last for as long as their senders like.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::{config_toml, models_dir, Gaze};
use socket2::{Domain, Socket, Type};

/// Slow connections from each of the two addresses: together more than `MAX_CONNECTIONS`
/// (the whole cap, under the old per-address share of 256).
const PER_SOURCE: usize = 40;
const MAX_CONNECTIONS: usize = 64;
/// The body deadline of this daemon, s.
const BODY_DEADLINE_S: u64 = 8;

fn connect_from(source: &str, to: SocketAddr) -> std::io::Result<TcpStream> {
    let s = Socket::new(Domain::IPV4, Type::STREAM, None)?;
    s.bind(&format!("{source}:0").parse::<SocketAddr>().unwrap().into())?;
    s.connect(&to.into())?;
    Ok(s.into())
}

/// How a slow connection ended.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum End {
    /// Refused at once (`503 too_many_connections`).
    Refused,
    /// Answered `408` (with `Connection: close`) and closed, after this long.
    TimedOut(Duration),
    /// Closed with some other answer (or none).
    Other(String),
    /// Still open when the test gave up on it.
    StillOpen,
}

fn slow_connection(addr: SocketAddr, source: &str, started: &AtomicUsize) -> End {
    let mut s = match connect_from(source, addr) {
        Ok(s) => s,
        Err(e) => return End::Other(format!("connect: {e}")),
    };
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
    let head = format!(
        "POST /api/v1/hooks/slack HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/x-www-form-urlencoded\r\n\
         X-Slack-Request-Timestamp: {now}\r\nX-Slack-Signature: v0={}\r\nContent-Length: 16000\r\n\r\ntoken=",
        "ab".repeat(32)
    );
    let t0 = Instant::now();
    let _ = s.write_all(head.as_bytes());
    started.fetch_add(1, Ordering::SeqCst);
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    loop {
        if t0.elapsed() > Duration::from_secs(BODY_DEADLINE_S + 20) {
            return End::StillOpen;
        }
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                // One more byte of the body, every two seconds.
                if s.write_all(b"x").is_err() {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    let text = String::from_utf8_lossy(&got).to_ascii_lowercase();
    if text.starts_with("http/1.1 503") && text.contains("too_many_connections") {
        End::Refused
    } else if text.starts_with("http/1.1 408") && text.contains("connection: close") {
        End::TimedOut(t0.elapsed())
    } else {
        End::Other(text.lines().next().unwrap_or("(nothing)").to_string())
    }
}

fn healthz_from(addr: SocketAddr, source: &str) -> String {
    let Ok(mut s) = connect_from(source, addr) else { return "connect failed".into() };
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = write!(s, "GET /api/v1/healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).lines().next().unwrap_or("(no answer)").to_string()
}

#[test]
fn slow_bodies_to_a_chat_hook_from_two_addresses_do_not_lock_out_a_third() {
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let max = MAX_CONNECTIONS.to_string();
    let deadline = BODY_DEADLINE_S.to_string();
    let g = Gaze::start(
        dir.path(),
        &config_toml(&models, "[slack]\nallowed_users = [\"U1\"]\n"),
        &[
            ("GAZE_SLACK__SIGNING_SECRET", "slack-signing-secret-made-in-the-test"),
            ("GAZE_SERVER__MAX_CONNECTIONS", &max),
            ("GAZE_SERVER__BODY_READ_TIMEOUT_S", &deadline),
        ],
    );
    let addr: SocketAddr = g.base.trim_start_matches("http://").parse().unwrap();
    assert_eq!(healthz_from(addr, "127.0.0.4"), "HTTP/1.1 200 OK");

    let started = Arc::new(AtomicUsize::new(0));
    let ends = Arc::new(Mutex::new(Vec::new()));
    let flood_start = Instant::now();
    let threads: Vec<_> = (0..2 * PER_SOURCE)
        .map(|i| {
            let (started, ends) = (started.clone(), ends.clone());
            let source = if i % 2 == 0 { "127.0.0.2" } else { "127.0.0.3" };
            std::thread::spawn(move || {
                let end = slow_connection(addr, source, &started);
                ends.lock().unwrap().push(end);
            })
        })
        .collect();
    while started.load(Ordering::SeqCst) < 2 * PER_SOURCE {
        assert!(flood_start.elapsed() < Duration::from_secs(20), "the slow connections did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    // While the admitted slow connections are held (their deadline is BODY_DEADLINE_S
    // away), a third address is served, every time.
    let mut probes = vec![];
    while flood_start.elapsed() < Duration::from_secs(BODY_DEADLINE_S - 3) {
        probes.push(healthz_from(addr, "127.0.0.4"));
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(probes.len() >= 5, "{probes:?}");
    assert!(probes.iter().all(|p| p == "HTTP/1.1 200 OK"), "healthz from a third address: {probes:?}");
    for t in threads {
        t.join().unwrap();
    }
    let ends = ends.lock().unwrap().clone();
    let refused = ends.iter().filter(|e| **e == End::Refused).count();
    let timed_out: Vec<Duration> =
        ends.iter().filter_map(|e| if let End::TimedOut(d) = e { Some(*d) } else { None }).collect();
    let share = MAX_CONNECTIONS / 8;
    // Each address got its share and no more; the rest were refused at once.
    assert_eq!(timed_out.len(), 2 * share, "admitted: {ends:?}");
    assert_eq!(refused, 2 * PER_SOURCE - 2 * share, "{ends:?}");
    // The admitted ones ended by the body deadline, not by anything the sender did.
    assert!(
        timed_out.iter().all(|d| *d >= Duration::from_secs(BODY_DEADLINE_S - 1)),
        "408 before the deadline? {timed_out:?}"
    );
    // And the daemon is still there for everyone.
    assert_eq!(healthz_from(addr, "127.0.0.2"), "HTTP/1.1 200 OK");
}
