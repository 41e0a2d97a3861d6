//! Load and connection-flood figures of a running `gaze serve` (not part of the daemon; see
//! `scripts/flood.sh`, which starts one and runs this):
//!
//! 1. load: `--clients` keep-alive clients GET `/api/v1/state` for `--seconds`;
//! 2. flood: `--idle` silent, `--partial` half-header and `--slow` one-byte-a-second
//!    connections from `--sources` addresses 127.0.1.x, held for `--hold` seconds, with the
//!    same load again meanwhile (its connections opened before the flood);
//! 3. after the flood: the load a third time, from new connections.
//!
//! Prints requests, statuses, errors, latency p50/p99, the daemon's RSS (`--pid`) before,
//! at the peak of and after the flood, and what became of the flood's connections.
//! `cargo run --release --example flood -- --addr 127.0.0.1:8080 --pid <pid>`.
//!
//! The load's clients come from `--load-sources` addresses 127.0.2.x (4: 50 each of the
//! 200, within the default per-address share of 64), the probes of new connections from
//! 127.0.3.1, so that the figures are of the flood and not of the load's own address.
//!
//! Other modes (`--mode`):
//! - `slow-body`: issue 31's lockout. `--slow-body` connections from `--body-sources`
//!   addresses 127.0.4.x POST `/api/v1/hooks/slack` with plausible signature headers and
//!   `Content-Length: 16000`, then send the body a byte every `--body-interval` seconds,
//!   for `--hold` seconds; meanwhile `GET /api/v1/healthz` from 127.0.5.1 every 100 ms.
//!   Prints what the probes got and what became of the slow connections.
//! - `ws`: `--ws` WebSocket clients from `--ws-sources` addresses 127.0.6.x that read
//!   nothing, held for `--hold` seconds; meanwhile a new WebSocket from 127.0.7.1 every
//!   second. Prints how many were admitted, refused, dropped and when.

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

struct Args {
    addr: SocketAddr,
    pid: Option<u32>,
    clients: usize,
    seconds: f64,
    idle: usize,
    partial: usize,
    slow: usize,
    sources: u8,
    hold: f64,
    mode: String,
    load_sources: u8,
    slow_body: usize,
    body_sources: u8,
    body_interval: f64,
    ws: usize,
    ws_sources: u8,
}

fn args() -> Args {
    let mut a = Args {
        addr: "127.0.0.1:8080".parse().unwrap(),
        pid: None,
        clients: 200,
        seconds: 10.0,
        idle: 12000,
        partial: 1500,
        slow: 1500,
        sources: 40,
        hold: 30.0,
        mode: "flood".into(),
        load_sources: 4,
        slow_body: 512,
        body_sources: 2,
        body_interval: 10.0,
        ws: 64,
        ws_sources: 2,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v = it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--addr" => a.addr = v.parse().expect("--addr host:port"),
            "--pid" => a.pid = Some(v.parse().expect("--pid")),
            "--clients" => a.clients = v.parse().expect("--clients"),
            "--seconds" => a.seconds = v.parse().expect("--seconds"),
            "--idle" => a.idle = v.parse().expect("--idle"),
            "--partial" => a.partial = v.parse().expect("--partial"),
            "--slow" => a.slow = v.parse().expect("--slow"),
            "--sources" => a.sources = v.parse().expect("--sources (1-250)"),
            "--hold" => a.hold = v.parse().expect("--hold"),
            "--mode" => a.mode = v,
            "--load-sources" => a.load_sources = v.parse().expect("--load-sources (1-250)"),
            "--slow-body" => a.slow_body = v.parse().expect("--slow-body"),
            "--body-sources" => a.body_sources = v.parse().expect("--body-sources (1-250)"),
            "--body-interval" => a.body_interval = v.parse().expect("--body-interval"),
            "--ws" => a.ws = v.parse().expect("--ws"),
            "--ws-sources" => a.ws_sources = v.parse().expect("--ws-sources (1-250)"),
            _ => panic!("unknown option {k}"),
        }
    }
    a
}

/// The daemon's resident memory, MB.
fn rss_mb(pid: Option<u32>) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{}/status", pid?)).ok()?;
    let kb: f64 =
        s.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb / 1024.0)
}

/// Open descriptors of the daemon.
fn fds(pid: Option<u32>) -> Option<usize> {
    Some(std::fs::read_dir(format!("/proc/{}/fd", pid?)).ok()?.count())
}

#[derive(Default)]
struct LoadReport {
    latencies_ms: Vec<f64>,
    statuses: BTreeMap<u16, u64>,
    /// Connection failures, resets and 5 s timeouts.
    errors: u64,
}

/// One request on a keep-alive connection: the status, and whether the server closes the
/// connection after it.
async fn get_state(s: &mut TcpStream, host: &str, buf: &mut Vec<u8>) -> std::io::Result<(u16, bool)> {
    get(s, host, "/api/v1/state", buf).await
}

/// A connection to `addr` from the local address `source`.
async fn connect_from(addr: SocketAddr, source: Ipv4Addr) -> std::io::Result<TcpStream> {
    let sock = TcpSocket::new_v4()?;
    sock.bind(SocketAddr::V4(SocketAddrV4::new(source, 0)))?;
    sock.connect(addr).await
}

/// The address of the `i`-th of `n` sources in 127.0.`net`.x.
fn source(net: u8, i: usize, n: u8) -> Ipv4Addr {
    Ipv4Addr::new(127, 0, net, 1 + (i % n.max(1) as usize) as u8)
}

async fn get(s: &mut TcpStream, host: &str, path: &str, buf: &mut Vec<u8>) -> std::io::Result<(u16, bool)> {
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n\r\n").as_bytes()).await?;
    buf.clear();
    let mut chunk = [0u8; 8192];
    loop {
        let n = s.read(&mut chunk).await?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        buf.extend_from_slice(&chunk[..n]);
        let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") else { continue };
        let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
        let status: u16 = head.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        let len: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0);
        while buf.len() < end + 4 + len {
            let n = s.read(&mut chunk).await?;
            if n == 0 {
                return Err(std::io::ErrorKind::UnexpectedEof.into());
            }
            buf.extend_from_slice(&chunk[..n]);
        }
        return Ok((status, head.contains("connection: close")));
    }
}

/// `clients` connections opened now from `sources` addresses; then `load` runs them.
async fn connect_clients(addr: SocketAddr, clients: usize, sources: u8) -> Vec<Option<TcpStream>> {
    let mut v = Vec::with_capacity(clients);
    for i in 0..clients {
        let c = tokio::time::timeout(Duration::from_secs(5), connect_from(addr, source(2, i, sources))).await;
        v.push(c.ok().and_then(|r| r.ok()));
    }
    v
}

async fn load(addr: SocketAddr, conns: Vec<Option<TcpStream>>, seconds: f64, sources: u8) -> LoadReport {
    let report = Arc::new(Mutex::new(LoadReport::default()));
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let host = addr.to_string();
    let mut tasks = vec![];
    for (i, conn) in conns.into_iter().enumerate() {
        let report = report.clone();
        let host = host.clone();
        let from = source(2, i, sources);
        tasks.push(tokio::spawn(async move {
            let mut conn = conn;
            let mut buf = Vec::new();
            let mut mine = LoadReport::default();
            while Instant::now() < end {
                let mut s = match conn.take() {
                    Some(s) => s,
                    None => match tokio::time::timeout(Duration::from_secs(5), connect_from(addr, from)).await {
                        Ok(Ok(s)) => s,
                        _ => {
                            mine.errors += 1;
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            continue;
                        }
                    },
                };
                let t = Instant::now();
                match tokio::time::timeout(Duration::from_secs(5), get_state(&mut s, &host, &mut buf)).await {
                    Ok(Ok((status, closes))) => {
                        mine.latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
                        *mine.statuses.entry(status).or_default() += 1;
                        if closes {
                            // Refused (503): back off a little before a new connection.
                            tokio::time::sleep(Duration::from_millis(100)).await;
                        } else {
                            conn = Some(s);
                        }
                    }
                    _ => mine.errors += 1,
                }
            }
            let mut r = report.lock().unwrap();
            r.latencies_ms.extend(mine.latencies_ms);
            r.errors += mine.errors;
            for (k, v) in mine.statuses {
                *r.statuses.entry(k).or_default() += v;
            }
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
    Arc::try_unwrap(report).ok().unwrap().into_inner().unwrap()
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn summary(name: &str, r: &mut LoadReport, seconds: f64) -> String {
    r.latencies_ms.sort_by(f64::total_cmp);
    let n: u64 = r.statuses.values().sum();
    let ok: u64 = r.statuses.iter().filter(|(s, _)| (200..300).contains(*s)).map(|(_, n)| n).sum();
    let e5: u64 = r.statuses.iter().filter(|(s, _)| (500..600).contains(*s)).map(|(_, n)| n).sum();
    let statuses = r.statuses.iter().map(|(s, n)| format!("{s}×{n}")).collect::<Vec<_>>().join(" ");
    format!(
        "| {name} | {n} | {:.0} | {ok} | {e5} | {} | {:.1} | {:.1} | {statuses} |",
        n as f64 / seconds,
        r.errors,
        pct(&r.latencies_ms, 0.5),
        pct(&r.latencies_ms, 0.99)
    )
}

#[derive(Default)]
struct FloodReport {
    attempted: AtomicU64,
    connect_failed: AtomicU64,
    refused_503: AtomicU64,
    closed_by_server: AtomicU64,
    still_open: AtomicU64,
    close_times_ms: Mutex<Vec<f64>>,
}

/// One flood connection: says nothing, half a head, or a byte a second; watches what the
/// server does with it until `until`.
async fn flood_one(
    addr: SocketAddr,
    source: Ipv4Addr,
    kind: u8,
    until: Instant,
    r: Arc<FloodReport>,
    stop: Arc<AtomicBool>,
) {
    r.attempted.fetch_add(1, Ordering::Relaxed);
    let sock = match TcpSocket::new_v4() {
        Ok(s) => s,
        Err(_) => {
            r.connect_failed.fetch_add(1, Ordering::Relaxed);
            return;
        }
    };
    let _ = sock.bind(SocketAddr::V4(SocketAddrV4::new(source, 0)));
    let t0 = Instant::now();
    let mut s = match tokio::time::timeout(Duration::from_secs(5), sock.connect(addr)).await {
        Ok(Ok(s)) => s,
        _ => {
            r.connect_failed.fetch_add(1, Ordering::Relaxed);
            return;
        }
    };
    if kind == 1 {
        let _ = s.write_all(format!("GET /api/v1/state HTTP/1.1\r\nHost: {addr}\r\n").as_bytes()).await;
    } else if kind == 2 {
        let _ = s.write_all(format!("GET /api/v1/state HTTP/1.1\r\nHost: {addr}\r\nX-Slow: ").as_bytes()).await;
    }
    let mut buf = [0u8; 512];
    let mut got = Vec::new();
    let mut next_byte = Instant::now() + Duration::from_secs(1);
    loop {
        if Instant::now() >= until || stop.load(Ordering::Relaxed) {
            r.still_open.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let wait = if kind == 2 { next_byte.min(until) } else { until };
        match tokio::time::timeout_at(wait.into(), s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => {
                if got.starts_with(b"HTTP/1.1 503") {
                    r.refused_503.fetch_add(1, Ordering::Relaxed);
                } else {
                    r.closed_by_server.fetch_add(1, Ordering::Relaxed);
                    r.close_times_ms.lock().unwrap().push(t0.elapsed().as_secs_f64() * 1e3);
                }
                return;
            }
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => {
                if kind == 2 && s.write_all(b"a").await.is_err() {
                    r.closed_by_server.fetch_add(1, Ordering::Relaxed);
                    r.close_times_ms.lock().unwrap().push(t0.elapsed().as_secs_f64() * 1e3);
                    return;
                }
                next_byte += Duration::from_secs(1);
            }
        }
    }
}

/// Opens a new connection every 100 ms for `length` and counts what each one got.
async fn probe_new_connections(addr: SocketAddr, length: Duration) -> BTreeMap<String, u64> {
    probe(addr, Ipv4Addr::new(127, 0, 3, 1), "/api/v1/state", length).await
}

/// What became of the slow-body or WebSocket connections.
#[derive(Default)]
struct Ends {
    attempted: AtomicU64,
    connect_failed: AtomicU64,
    /// Refused at once: 503 (connections) or 429 (WebSocket slots).
    refused: Mutex<BTreeMap<u16, u64>>,
    /// Admitted (a 101, or a body being sent).
    admitted: AtomicU64,
    /// Admitted, then answered (the status) and closed by the server, after that long (ms).
    closed: Mutex<Vec<(u16, f64)>>,
    still_open: AtomicU64,
}

impl Ends {
    fn print(&self, what: &str) {
        let g = |x: &AtomicU64| x.load(Ordering::Relaxed);
        let refused = self.refused.lock().unwrap().iter().map(|(s, n)| format!("{s}×{n}")).collect::<Vec<_>>();
        let closed = self.closed.lock().unwrap().clone();
        let mut by: BTreeMap<u16, Vec<f64>> = BTreeMap::new();
        for (s, t) in closed {
            by.entry(s).or_default().push(t);
        }
        let closed = by
            .iter_mut()
            .map(|(s, ts)| {
                ts.sort_by(f64::total_cmp);
                let st = if *s == 0 { "no answer".to_string() } else { s.to_string() };
                format!("{st}×{} (median after {:.1} s, max {:.1} s)", ts.len(), pct(ts, 0.5) / 1e3, pct(ts, 1.0) / 1e3)
            })
            .collect::<Vec<_>>();
        println!(
            "  {what}: {} attempted · refused at once: {} · admitted: {} · closed by the server: {} · still open at the end: {} · connect failed: {}",
            g(&self.attempted),
            if refused.is_empty() { "none".into() } else { refused.join(" ") },
            g(&self.admitted),
            if closed.is_empty() { "none".into() } else { closed.join(", ") },
            g(&self.still_open),
            g(&self.connect_failed)
        );
    }
}

fn status_of(got: &[u8]) -> u16 {
    String::from_utf8_lossy(got).split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
}

/// One slow-body connection: the head of a Slack slash command, then its body a byte each
/// `interval`, until the server answers and closes or `until`.
async fn slow_body_one(addr: SocketAddr, from: Ipv4Addr, interval: Duration, until: Instant, r: Arc<Ends>) {
    r.attempted.fetch_add(1, Ordering::Relaxed);
    let t0 = Instant::now();
    let mut s = match tokio::time::timeout(Duration::from_secs(5), connect_from(addr, from)).await {
        Ok(Ok(s)) => s,
        _ => {
            r.connect_failed.fetch_add(1, Ordering::Relaxed);
            return;
        }
    };
    let ts = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
    let head = format!(
        "POST /api/v1/hooks/slack HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/x-www-form-urlencoded\r\n\
         X-Slack-Request-Timestamp: {ts}\r\nX-Slack-Signature: v0={}\r\nContent-Length: 16000\r\n\r\n",
        "ab".repeat(32)
    );
    let _ = s.write_all(head.as_bytes()).await;
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    let mut next = Instant::now() + interval;
    loop {
        if Instant::now() >= until {
            if got.is_empty() {
                r.admitted.fetch_add(1, Ordering::Relaxed);
                r.still_open.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
        match tokio::time::timeout_at(next.min(until).into(), s.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => got.extend_from_slice(&buf[..n]),
            Ok(_) => break,
            Err(_) => {
                if Instant::now() >= next {
                    if s.write_all(b"x").await.is_err() {
                        break;
                    }
                    next += interval;
                }
            }
        }
    }
    let status = status_of(&got);
    if status == 503 {
        *r.refused.lock().unwrap().entry(503).or_default() += 1;
    } else {
        r.admitted.fetch_add(1, Ordering::Relaxed);
        r.closed.lock().unwrap().push((status, t0.elapsed().as_secs_f64() * 1e3));
    }
}

/// GETs `path` on a new connection from `from` every 100 ms for `length`: the statuses.
async fn probe(addr: SocketAddr, from: Ipv4Addr, path: &str, length: Duration) -> BTreeMap<String, u64> {
    let end = Instant::now() + length;
    let mut seen = BTreeMap::new();
    let mut buf = Vec::new();
    while Instant::now() < end {
        let outcome = async {
            let mut s = connect_from(addr, from).await.map_err(|_| "connect failed".to_string())?;
            let (status, _) =
                get(&mut s, &addr.to_string(), path, &mut buf).await.map_err(|_| "no reply".to_string())?;
            Ok::<_, String>(format!("{status}"))
        };
        let k = match tokio::time::timeout(Duration::from_secs(5), outcome).await {
            Ok(Ok(k)) | Ok(Err(k)) => k,
            Err(_) => "timed out".into(),
        };
        *seen.entry(k).or_default() += 1;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    seen
}

async fn slow_body_mode(a: &Args) {
    println!(
        "\nslow bodies: {} connections from {} addresses, POST /api/v1/hooks/slack, Content-Length: 16000, a byte every {} s, held {} s",
        a.slow_body, a.body_sources, a.body_interval, a.hold
    );
    let ends = Arc::new(Ends::default());
    let until = Instant::now() + Duration::from_secs_f64(a.hold);
    let mut tasks = vec![];
    for i in 0..a.slow_body {
        let from = source(4, i, a.body_sources);
        tasks.push(tokio::spawn(slow_body_one(
            a.addr,
            from,
            Duration::from_secs_f64(a.body_interval),
            until,
            ends.clone(),
        )));
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let probed =
        probe(a.addr, Ipv4Addr::new(127, 0, 5, 1), "/api/v1/healthz", Duration::from_secs_f64(a.hold - 2.0)).await;
    for t in tasks {
        let _ = t.await;
    }
    let probes = probed.iter().map(|(k, n)| format!("{k}×{n}")).collect::<Vec<_>>().join(" · ");
    println!("  GET /api/v1/healthz from a third address meanwhile (one each 100 ms): {probes}");
    ends.print("slow connections");
}

/// One WebSocket client that reads nothing after its handshake.
async fn silent_ws_one(addr: SocketAddr, from: Ipv4Addr, until: Instant, r: Arc<Ends>) {
    r.attempted.fetch_add(1, Ordering::Relaxed);
    let t0 = Instant::now();
    let mut s = match tokio::time::timeout(Duration::from_secs(5), connect_from(addr, from)).await {
        Ok(Ok(s)) => s,
        _ => {
            r.connect_failed.fetch_add(1, Ordering::Relaxed);
            return;
        }
    };
    let req = format!(
        "GET /api/v1/ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
    );
    let _ = s.write_all(req.as_bytes()).await;
    let mut head = [0u8; 12];
    if tokio::time::timeout(Duration::from_secs(5), s.read_exact(&mut head)).await.map_or(true, |r| r.is_err()) {
        r.connect_failed.fetch_add(1, Ordering::Relaxed);
        return;
    }
    let status = status_of(&head);
    if status != 101 {
        *r.refused.lock().unwrap().entry(status).or_default() += 1;
        return;
    }
    r.admitted.fetch_add(1, Ordering::Relaxed);
    // Reads nothing (so it answers no ping); once a second it asks the kernel whether the
    // server closed its end (POLLRDHUP), without reading.
    loop {
        if Instant::now() >= until {
            r.still_open.fetch_add(1, Ordering::Relaxed);
            return;
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
        if peer_closed(&s) {
            r.closed.lock().unwrap().push((0, t0.elapsed().as_secs_f64() * 1e3));
            return;
        }
    }
}

/// Whether the other end closed (or reset) `s`, whatever unread data is still queued.
fn peer_closed(s: &TcpStream) -> bool {
    use std::os::fd::AsRawFd;
    let mut p = libc::pollfd { fd: s.as_raw_fd(), events: libc::POLLRDHUP, revents: 0 };
    // SAFETY: one pollfd of a descriptor this function borrows; timeout 0.
    let n = unsafe { libc::poll(&mut p, 1, 0) };
    n > 0 && p.revents & (libc::POLLRDHUP | libc::POLLHUP | libc::POLLERR) != 0
}

async fn ws_mode(a: &Args) {
    println!("\nsilent WebSockets: {} clients from {} addresses, held {} s", a.ws, a.ws_sources, a.hold);
    let ends = Arc::new(Ends::default());
    let until = Instant::now() + Duration::from_secs_f64(a.hold);
    let mut tasks = vec![];
    for i in 0..a.ws {
        tasks.push(tokio::spawn(silent_ws_one(a.addr, source(6, i, a.ws_sources), until, ends.clone())));
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    // The owner's page from another address: a fresh WebSocket every second.
    let owner = Arc::new(Ends::default());
    while Instant::now() + Duration::from_secs(2) < until {
        let o = owner.clone();
        let probe_until = Instant::now() + Duration::from_millis(500);
        tokio::spawn(silent_ws_one(a.addr, Ipv4Addr::new(127, 0, 7, 1), probe_until, o)).await.ok();
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    for t in tasks {
        let _ = t.await;
    }
    ends.print("silent WebSockets (no reads, so no pongs; a byte peeked once a second)");
    owner.print("a new WebSocket from a third address each second");
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let a = args();
    println!("# {} of {} (pid {:?})", a.mode, a.addr, a.pid);
    match a.mode.as_str() {
        "flood" => {}
        "slow-body" | "ws" => {
            let rss_before = rss_mb(a.pid);
            if a.mode == "ws" {
                ws_mode(&a).await
            } else {
                slow_body_mode(&a).await
            }
            let mb = |x: Option<f64>| x.map(|v| format!("{v:.0} MB")).unwrap_or("?".into());
            println!("  daemon RSS before {} · after {}", mb(rss_before), mb(rss_mb(a.pid)));
            return;
        }
        m => panic!("--mode {m}: flood, slow-body or ws"),
    }
    println!("\nthe daemon before: RSS {:.0} MB, {:?} open files", rss_mb(a.pid).unwrap_or(f64::NAN), fds(a.pid));
    let header = "| phase | requests | req/s | 2xx | 5xx | errors | p50 ms | p99 ms | statuses |\n|---|---|---|---|---|---|---|---|---|";
    let mut lines = vec![];
    let conns = connect_clients(a.addr, a.clients, a.load_sources).await;
    let mut before = load(a.addr, conns, a.seconds, a.load_sources).await;
    lines.push(summary("before the flood", &mut before, a.seconds));
    let rss_before = rss_mb(a.pid);

    // The load's connections for during the flood, opened before it (clients already there).
    let conns = connect_clients(a.addr, a.clients, a.load_sources).await;
    let report = Arc::new(FloodReport::default());
    let stop = Arc::new(AtomicBool::new(false));
    let until = Instant::now() + Duration::from_secs_f64(a.hold);
    let total = a.idle + a.partial + a.slow;
    let mut flood = vec![];
    let opening = Instant::now();
    for i in 0..total {
        let kind = if i < a.idle {
            0
        } else if i < a.idle + a.partial {
            1
        } else {
            2
        };
        let source = Ipv4Addr::new(127, 0, 1, 1 + (i % a.sources.max(1) as usize) as u8);
        flood.push(tokio::spawn(flood_one(a.addr, source, kind, until, report.clone(), stop.clone())));
        if i % 500 == 499 {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let opened_s = opening.elapsed().as_secs_f64();
    // Peak memory while the flood is held, sampled through the load.
    let peak = Arc::new(Mutex::new((rss_mb(a.pid).unwrap_or(0.0), fds(a.pid).unwrap_or(0))));
    let sampler = {
        let peak = peak.clone();
        let pid = a.pid;
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(250)).await;
                let mut p = peak.lock().unwrap();
                p.0 = p.0.max(rss_mb(pid).unwrap_or(0.0));
                p.1 = p.1.max(fds(pid).unwrap_or(0));
            }
        })
    };
    let load_seconds = a.seconds.min((a.hold - opened_s - 1.0).max(1.0));
    // New clients meanwhile: a fresh connection every 100 ms.
    let probe = tokio::spawn(probe_new_connections(a.addr, Duration::from_secs_f64(load_seconds)));
    let mut during = load(a.addr, conns, load_seconds, a.load_sources).await;
    let probed = probe.await.unwrap_or_default();
    lines.push(summary("during the flood", &mut during, load_seconds));
    for f in flood {
        let _ = f.await;
    }
    sampler.abort();
    let (rss_peak, fds_peak) = *peak.lock().unwrap();
    stop.store(true, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_secs(5)).await;
    let rss_after = rss_mb(a.pid);
    let conns = connect_clients(a.addr, a.clients, a.load_sources).await;
    let mut after = load(a.addr, conns, a.seconds, a.load_sources).await;
    lines.push(summary("after the flood", &mut after, a.seconds));

    println!("\n{header}");
    for l in &lines {
        println!("{l}");
    }
    let mut closes = report.close_times_ms.lock().unwrap().clone();
    closes.sort_by(f64::total_cmp);
    let g = |x: &AtomicU64| x.load(Ordering::Relaxed);
    println!(
        "\nflood: {} connections ({} silent, {} half-header, {} one byte/s) from {} addresses, opened in {opened_s:.1} s, held {:.0} s",
        g(&report.attempted),
        a.idle,
        a.partial,
        a.slow,
        a.sources,
        a.hold
    );
    println!(
        "  refused with 503: {} · closed by the server: {} (median after {:.1} s, p99 {:.1} s) · still open at the end: {} · connect failed: {}",
        g(&report.refused_503),
        g(&report.closed_by_server),
        pct(&closes, 0.5) / 1e3,
        pct(&closes, 0.99) / 1e3,
        g(&report.still_open),
        g(&report.connect_failed)
    );
    let probes = probed.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(" · ");
    println!("  new connections during the flood (one each 100 ms): {probes}");
    // The daemon's own count (a daemon without the connection series shows none).
    let mut m = TcpStream::connect(a.addr).await.expect("the daemon answers after the flood");
    let mut buf = Vec::new();
    m.write_all(format!("GET /api/v1/metrics HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n", a.addr).as_bytes())
        .await
        .unwrap();
    let _ = m.read_to_end(&mut buf).await;
    let text = String::from_utf8_lossy(&buf);
    let series: Vec<&str> =
        text.lines().filter(|l| l.starts_with("gaze_http_connections") && !l.contains("_max")).collect();
    println!("  the daemon's count after: {}", if series.is_empty() { "(none)".into() } else { series.join(" · ") });
    let mb = |x: Option<f64>| x.map(|v| format!("{v:.0} MB")).unwrap_or("?".into());
    println!(
        "  daemon RSS: before {} · peak during {} · 5 s after {} · peak open files {fds_peak}",
        mb(rss_before),
        mb(Some(rss_peak)),
        mb(rss_after)
    );
}
