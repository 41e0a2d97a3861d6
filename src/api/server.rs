//! The HTTP/1.1 server loop under the router, bounded so that no client can exhaust it:
//!
//! - at most `server.max_connections` open connections, and `server.max_connections_per_client`
//!   (by default an eighth of them) from one IP address; a connection beyond either is
//!   answered `503 too_many_connections` and closed at once, so the listener keeps
//!   accepting and file descriptors stay free;
//! - a request head must arrive within `server.header_read_timeout_s` of the connection
//!   opening or of the previous response ending (hyper's header timer, which is not reset
//!   by each byte): slow, partial and idle keep-alive connections are closed; a head of
//!   more than [`MAX_HEAD_BYTES`], request line included, is answered 431 and closed (its
//!   body's deadline is `guard::edge_layer`'s);
//! - a response whose client reads nothing for `server.write_timeout_s` (a stalled stream,
//!   a WebSocket nobody reads) ends with its connection;
//! - a connection's count is held by its socket, so it lasts as long as the socket does,
//!   a WebSocket after its upgrade included;
//! - a connection the server closes while the client may still be sending (a response sent
//!   before its body was read) lingers briefly, reading out what comes, so that the client
//!   reads the response and a clean close rather than a reset.
//!
//! HTTP/2 is not served: no browser speaks it over plain HTTP, and HTTP/1.1 keeps one
//! request per connection at a time.

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::IpAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::{ConnectInfo, Request};
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};
use tokio::time::Sleep;
use tower::ServiceExt;

use serde::{Deserialize, Serialize};

use super::guard::ConnInfo;

/// `[server]`: where the daemon listens and what it lets a request do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Address to listen on. Anything beyond loopback needs `token`.
    pub bind: String,
    /// Bearer token required by every endpoint that moves the arm or changes state
    /// (set it with `GAZE_SERVER__TOKEN` rather than in a committed file). Always a string,
    /// whatever it looks like: the environment variable is taken verbatim.
    pub token: Option<String>,
    /// With a token set, reads (state, snapshots, the stream, the WebSocket, metrics) need
    /// it as well, unless this is `true`: an explicit opt-out that opens every read to
    /// anyone who can reach the daemon. `/healthz`, `/auth` and the control page's own files
    /// never need the token. Without a token (loopback only) reads are open anyway.
    pub public_reads: bool,
    /// Replaced by `public_reads`; still accepted so that old files load. `protect_reads =
    /// false` no longer opens reads (see [`ServerConfig::warnings`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protect_reads: Option<bool>,
    /// The URL the daemon is reached at when that is not its own address, e.g. behind a
    /// reverse proxy (`https://gaze.home.example`): its host is an allowed `Host`, its
    /// origin an allowed `Origin`.
    pub public_url: Option<String>,
    /// Further names the daemon may be reached by (`Host` header), besides IP addresses
    /// (all are accepted: a port mapping hides the one the client used), `localhost` and
    /// the host of `public_url`; e.g. `["gaze.lan"]`.
    pub allowed_hosts: Vec<String>,
    /// Web origins other than the daemon's own whose pages may call the API (answered with
    /// CORS headers), e.g. `["http://homeassistant.local:8123"]`. Requests from any other
    /// origin are refused with 403.
    pub allowed_origins: Vec<String>,
    /// Serve the control page's files from this folder (read at each request) rather
    /// than the copy built into the binary: for working on `web/` without rebuilding.
    pub web_dir: Option<std::path::PathBuf>,
    /// Largest request body accepted, bytes.
    pub body_limit_bytes: usize,
    /// Time limit of one request (streams and the WebSocket excepted), seconds.
    pub request_timeout_s: f64,
    /// Time a request's body has to arrive in full, counted from the end of its head, on
    /// every route (the chat hooks included); a body still incomplete then is answered
    /// `408 body_timeout` and its connection closed, seconds.
    pub body_read_timeout_s: f64,
    /// Time a connection has to send a complete request head, counted from its opening or
    /// from the end of its previous response; so it is also the keep-alive idle timeout.
    pub header_read_timeout_s: f64,
    /// Time a response (a stream or WebSocket included) may wait for a client that reads
    /// nothing before its connection is closed, seconds.
    pub write_timeout_s: f64,
    /// Most open connections; beyond it a new one is answered 503 and closed.
    pub max_connections: usize,
    /// Most open connections from one client IP address; unset: an eighth of
    /// `max_connections` (at least 1), so that a few addresses cannot take them all.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_connections_per_client: Option<usize>,
    /// Rate of the state messages on the WebSocket, Hz.
    pub ws_state_hz: f64,
    /// Most WebSocket clients at once.
    pub max_ws_clients: usize,
    /// Most WebSocket clients from one IP address.
    pub max_ws_clients_per_client: usize,
    /// A WebSocket client from which nothing (a pong, any frame) came for this long is
    /// dropped; the daemon pings it at a third of this, seconds.
    pub ws_liveness_s: f64,
    /// Most MJPEG stream clients at once.
    pub max_stream_clients: usize,
    /// Most MJPEG stream clients from one IP address.
    pub max_stream_clients_per_client: usize,
    /// Frame rate of the MJPEG stream, Hz.
    pub stream_fps: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: "127.0.0.1:8080".into(),
            token: None,
            public_reads: false,
            protect_reads: None,
            public_url: None,
            allowed_hosts: vec![],
            allowed_origins: vec![],
            web_dir: None,
            body_limit_bytes: 16 * 1024,
            request_timeout_s: 60.0,
            body_read_timeout_s: 10.0,
            header_read_timeout_s: 10.0,
            write_timeout_s: 30.0,
            max_connections: 512,
            max_connections_per_client: None,
            ws_state_hz: 5.0,
            max_ws_clients: 16,
            max_ws_clients_per_client: 4,
            ws_liveness_s: 30.0,
            max_stream_clients: 8,
            max_stream_clients_per_client: 4,
            stream_fps: 10.0,
        }
    }
}

impl ServerConfig {
    /// Checks `[server]`: an address to listen on, a token a header can carry, the request
    /// policy's names and origins (`guard::Policy`), and limits a daemon can run with.
    pub fn validate(&self) -> Result<(), String> {
        let s = self;
        if s.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(format!("server.bind \"{}\" is not an address like 127.0.0.1:8080", s.bind));
        }
        s.check_token()?;
        super::guard::Policy::from_config(s)?;
        if !(256..=16 * 1024 * 1024).contains(&s.body_limit_bytes) {
            return Err(format!("server.body_limit_bytes {} must be within 256–16777216", s.body_limit_bytes));
        }
        for (name, v, lo, hi) in [
            ("server.request_timeout_s", s.request_timeout_s, 1.0, 3600.0),
            ("server.body_read_timeout_s", s.body_read_timeout_s, 0.1, 3600.0),
            ("server.ws_liveness_s", s.ws_liveness_s, 0.3, 3600.0),
            ("server.header_read_timeout_s", s.header_read_timeout_s, 0.1, 3600.0),
            ("server.write_timeout_s", s.write_timeout_s, 0.1, 3600.0),
            ("server.ws_state_hz", s.ws_state_hz, 0.1, 50.0),
            ("server.stream_fps", s.stream_fps, 0.1, 60.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(format!("{name} {v} must be within {lo}–{hi}"));
            }
        }
        for (name, v, lo, hi) in [
            ("server.max_ws_clients", s.max_ws_clients, 1, 1024),
            ("server.max_stream_clients", s.max_stream_clients, 1, 1024),
            ("server.max_connections", s.max_connections, 1, 1_000_000),
            ("server.max_connections_per_client", s.per_client_connections(), 1, 1_000_000),
            ("server.max_ws_clients_per_client", s.max_ws_clients_per_client, 1, 1024),
            ("server.max_stream_clients_per_client", s.max_stream_clients_per_client, 1, 1024),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(format!("{name} {v} must be within {lo}–{hi}"));
            }
        }
        Ok(())
    }

    /// Whether reads need the token: whenever one is set, unless `public_reads`.
    pub fn reads_need_token(&self) -> bool {
        self.token.is_some() && !self.public_reads
    }

    /// Most connections from one address (`max_connections_per_client`, else an eighth of
    /// `max_connections`).
    pub fn per_client_connections(&self) -> usize {
        self.max_connections_per_client.unwrap_or((self.max_connections / 8).max(1))
    }

    /// Refuses a token that is too short or that a header could not carry: at least 8
    /// characters, printable ASCII (letters, digits, punctuation, inner spaces), no space at
    /// either end (a header's value is trimmed, so such a token could never match).
    pub fn check_token(&self) -> Result<(), String> {
        let Some(t) = self.token.as_deref() else { return Ok(()) };
        if let Some(c) = t.chars().find(|c| !(' '..='~').contains(c)) {
            return Err(format!(
                "server.token holds {c:?} ({}): a token must be printable ASCII (letters, digits, punctuation), \
                 which is all an Authorization header can carry",
                c.escape_unicode()
            ));
        }
        if t.trim() != t {
            return Err("server.token must not begin or end with a space: a header's value is trimmed".into());
        }
        if t.len() < 8 {
            return Err("server.token must be at least 8 characters".into());
        }
        Ok(())
    }

    /// What in `[server]` is worth a warning at start: the replaced `protect_reads`, reads
    /// opened beyond loopback, a per-address share that lets two addresses take every
    /// connection.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = vec![];
        match self.protect_reads {
            Some(false) if !self.public_reads => w.push(
                "server.protect_reads is replaced by server.public_reads: `protect_reads = false` no longer opens \
                 reads, which need the token whenever one is set; set public_reads = true to open them (not advised)"
                    .to_string(),
            ),
            Some(_) => w.push(
                "server.protect_reads is replaced by server.public_reads (reads need the token unless \
                 public_reads = true); remove protect_reads"
                    .to_string(),
            ),
            None => {}
        }
        let beyond_loopback = self.bind.parse::<std::net::SocketAddr>().is_ok_and(|a| !a.ip().is_loopback());
        if self.public_reads && self.token.is_some() && beyond_loopback {
            w.push(format!(
                "server.public_reads = true: the stream, snapshots, the WebSocket and metrics answer anyone who reaches {} \
                 without the token",
                self.bind
            ));
        }
        let share = self.per_client_connections();
        if share * 2 >= self.max_connections && self.max_connections > 2 {
            w.push(format!(
                "server.max_connections_per_client = {share} lets two addresses hold all {} connections \
                 (server.max_connections); leave it unset for an eighth",
                self.max_connections
            ));
        }
        w
    }
}

/// Largest request head, its request line included: beyond it, 431. Generous for cookies
/// that other `localhost` apps may have set; with the read buffer (twice this) it bounds the
/// memory one connection can hold.
pub const MAX_HEAD_BYTES: usize = 64 * 1024;

/// How many refused connections may linger at once to read out the client's request, so
/// that the client sees the 503 rather than a reset. Beyond that they are closed at once.
const LINGERING_REFUSALS: usize = 64;

/// How long a refused connection lingers at most.
const LINGER: Duration = Duration::from_secs(2);

/// How long a shutdown waits for open requests to finish.
const DRAIN: Duration = Duration::from_secs(10);

/// Why a connection was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// `server.max_connections` are open.
    Total,
    /// `server.max_connections_per_client` are open from the same address.
    PerClient,
}

#[derive(Debug, Default)]
struct Counts {
    open: usize,
    by_client: HashMap<IpAddr, usize>,
}

/// The open connections, shared by the server loop and `/metrics`.
#[derive(Debug)]
pub struct Connections {
    max: usize,
    per_client: usize,
    counts: Mutex<Counts>,
    accepted: AtomicU64,
    refused_total: AtomicU64,
    refused_per_client: AtomicU64,
}

impl Connections {
    pub fn new(cfg: &ServerConfig) -> Connections {
        Connections {
            max: cfg.max_connections,
            per_client: cfg.per_client_connections(),
            counts: Mutex::default(),
            accepted: AtomicU64::new(0),
            refused_total: AtomicU64::new(0),
            refused_per_client: AtomicU64::new(0),
        }
    }

    /// Counts a new connection from `ip` in, if the limits allow it.
    pub fn admit(self: &Arc<Self>, ip: IpAddr) -> Result<ConnSlot, Refusal> {
        let ip = ip.to_canonical();
        let mut c = self.counts.lock().expect("connection counts");
        let refusal = if c.open >= self.max {
            Some((Refusal::Total, &self.refused_total))
        } else if c.by_client.get(&ip).copied().unwrap_or(0) >= self.per_client {
            Some((Refusal::PerClient, &self.refused_per_client))
        } else {
            None
        };
        if let Some((why, counter)) = refusal {
            counter.fetch_add(1, Ordering::Relaxed);
            return Err(why);
        }
        c.open += 1;
        *c.by_client.entry(ip).or_default() += 1;
        self.accepted.fetch_add(1, Ordering::Relaxed);
        Ok(ConnSlot { conns: self.clone(), ip })
    }

    /// Open connections now.
    pub fn open(&self) -> usize {
        self.counts.lock().expect("connection counts").open
    }

    /// Appends the connection series to a Prometheus text exposition.
    pub fn render(&self, out: &mut String) {
        use std::fmt::Write;
        let (open, clients) = {
            let c = self.counts.lock().expect("connection counts");
            (c.open, c.by_client.len())
        };
        let _ = writeln!(out, "# HELP gaze_http_connections Open HTTP connections, WebSockets included.");
        let _ = writeln!(out, "# TYPE gaze_http_connections gauge\ngaze_http_connections {open}");
        let _ =
            writeln!(out, "# HELP gaze_http_connections_max The limit of open connections (server.max_connections).");
        let _ = writeln!(out, "# TYPE gaze_http_connections_max gauge\ngaze_http_connections_max {}", self.max);
        let _ = writeln!(out, "# HELP gaze_http_clients Client addresses with an open connection.");
        let _ = writeln!(out, "# TYPE gaze_http_clients gauge\ngaze_http_clients {clients}");
        let _ = writeln!(out, "# HELP gaze_http_connections_accepted_total Connections accepted.");
        let _ = writeln!(
            out,
            "# TYPE gaze_http_connections_accepted_total counter\ngaze_http_connections_accepted_total {}",
            self.accepted.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP gaze_http_connections_refused_total Connections answered 503 and closed, by the limit they hit."
        );
        let _ = writeln!(out, "# TYPE gaze_http_connections_refused_total counter");
        let _ = writeln!(
            out,
            "gaze_http_connections_refused_total{{limit=\"total\"}} {}",
            self.refused_total.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "gaze_http_connections_refused_total{{limit=\"per_client\"}} {}",
            self.refused_per_client.load(Ordering::Relaxed)
        );
    }
}

/// One counted connection; dropping it gives the count back.
#[derive(Debug)]
pub struct ConnSlot {
    conns: Arc<Connections>,
    ip: IpAddr,
}

impl Drop for ConnSlot {
    fn drop(&mut self) {
        let mut c = self.conns.counts.lock().expect("connection counts");
        c.open -= 1;
        if let Some(n) = c.by_client.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                c.by_client.remove(&self.ip);
            }
        }
    }
}

/// A socket that carries its connection's count and ends writes that make no progress
/// for the write timeout. Shut down by the server (hyper closing it), it lingers when
/// dropped (see [`linger`]).
struct GuardedIo {
    /// Always `Some` until dropped.
    io: Option<TcpStream>,
    slot: Option<ConnSlot>,
    write_timeout: Duration,
    stalled: Option<Pin<Box<Sleep>>>,
    shut_down: bool,
    lingering: Arc<Semaphore>,
}

impl GuardedIo {
    fn tcp(&mut self) -> Pin<&mut TcpStream> {
        Pin::new(self.io.as_mut().expect("the socket until dropped"))
    }
}

impl Drop for GuardedIo {
    fn drop(&mut self) {
        let (Some(tcp), Some(slot)) = (self.io.take(), self.slot.take()) else { return };
        if !self.shut_down {
            return;
        }
        // Whatever the client sent and nobody read makes the kernel answer the close with a
        // reset, which can destroy the response before the client reads it. Read it out
        // now; if more may come, for a while in the background (holding the count).
        let mut sink = [0u8; 4096];
        loop {
            match tcp.try_read(&mut sink) {
                Ok(0) => return,
                Ok(_) => continue,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(_) => return,
            }
        }
        if let Ok(permit) = self.lingering.clone().try_acquire_owned() {
            if let Ok(handle) = tokio::runtime::Handle::try_current() {
                handle.spawn(linger(tcp, slot, permit));
            }
        }
    }
}

/// Reads out a closed connection's remaining input until the client closes its end too,
/// for at most [`LINGER`].
async fn linger(mut tcp: TcpStream, _slot: ConnSlot, _permit: tokio::sync::OwnedSemaphorePermit) {
    use tokio::io::AsyncReadExt;
    let mut sink = [0u8; 4096];
    let _ = tokio::time::timeout(LINGER, async { while tcp.read(&mut sink).await.is_ok_and(|n| n > 0) {} }).await;
}

impl GuardedIo {
    /// Turns a pending write into an error once it has been pending for the write timeout.
    fn stall<T>(&mut self, cx: &mut Context<'_>, r: Poll<io::Result<T>>) -> Poll<io::Result<T>> {
        match r {
            Poll::Pending => {
                let limit = self.write_timeout;
                let timer = self.stalled.get_or_insert_with(|| Box::pin(tokio::time::sleep(limit)));
                match timer.as_mut().poll(cx) {
                    Poll::Ready(()) => Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the client read nothing for the write timeout",
                    ))),
                    Poll::Pending => Poll::Pending,
                }
            }
            done => {
                self.stalled = None;
                done
            }
        }
    }
}

impl AsyncRead for GuardedIo {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        self.tcp().poll_read(cx, buf)
    }
}

impl AsyncWrite for GuardedIo {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        let r = self.tcp().poll_write(cx, buf);
        self.stall(cx, r)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let r = self.tcp().poll_write_vectored(cx, bufs);
        self.stall(cx, r)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.as_ref().is_some_and(|t| t.is_write_vectored())
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = self.tcp().poll_flush(cx);
        self.stall(cx, r)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = self.tcp().poll_shutdown(cx);
        if r.is_ready() {
            self.shut_down = true;
        }
        r
    }
}

/// The reply to a connection over a limit: a complete HTTP/1.1 response in the API's
/// error shape, then the connection closes.
fn refusal_response(why: Refusal, cfg: &ServerConfig) -> Vec<u8> {
    let message = match why {
        Refusal::Total => format!(
            "{} connections are open (server.max_connections); close idle ones or retry shortly",
            cfg.max_connections
        ),
        Refusal::PerClient => format!(
            "{} connections are open from your address (server.max_connections_per_client); close idle ones or retry shortly",
            cfg.per_client_connections()
        ),
    };
    let body = serde_json::json!({ "error": { "code": "too_many_connections", "message": message } }).to_string();
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Answers a refused connection and closes it. With a lingering permit it half-closes and
/// reads out what the client sent (for up to [`LINGER`]) so the client reads the 503 rather
/// than a reset; without one it writes what the socket takes now and drops it.
async fn refuse(mut tcp: TcpStream, response: Vec<u8>, linger: Option<tokio::sync::OwnedSemaphorePermit>) {
    if linger.is_none() {
        let _ = tcp.try_write(&response);
        return;
    }
    let _ = tokio::time::timeout(LINGER, async {
        tcp.write_all(&response).await?;
        tcp.shutdown().await?;
        let mut sink = [0u8; 4096];
        loop {
            use tokio::io::AsyncReadExt;
            if tcp.read(&mut sink).await? == 0 {
                return io::Result::Ok(());
            }
        }
    })
    .await;
}

/// Errors of `accept` that concern one connection only (the client went away first).
fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused | io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset
    )
}

/// Raises the soft limit of open files towards what `max_connections` needs (the hard limit
/// allowing), and says so when it cannot: past the limit, `accept` fails for everyone.
fn fit_open_file_limit(max_connections: usize) {
    #[cfg(unix)]
    {
        // The connections, plus the daemon's own files, threads' wake-ups, the serial port,
        // the camera and refusals lingering.
        let needed = (max_connections + LINGERING_REFUSALS + 256) as libc::rlim_t;
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit/setrlimit only read and write the struct passed.
        unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 || lim.rlim_cur >= needed {
                return;
            }
            let want = libc::rlimit { rlim_cur: needed.min(lim.rlim_max), rlim_max: lim.rlim_max };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &want) == 0 {
                lim.rlim_cur = want.rlim_cur;
            }
        }
        if lim.rlim_cur < needed {
            tracing::warn!(
                "server.max_connections = {max_connections} needs about {needed} open files but the limit is {} \
                 (ulimit -n); lower server.max_connections or raise the limit",
                lim.rlim_cur
            );
        }
    }
}

/// Serves `app` on `listener` until `shutdown` resolves; then stops accepting, lets open
/// requests finish (at most [`DRAIN`]) and returns.
pub async fn run(
    listener: TcpListener,
    app: Router,
    conns: Arc<Connections>,
    cfg: &ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> io::Result<()> {
    fit_open_file_limit(cfg.max_connections);
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(Duration::from_secs_f64(cfg.header_read_timeout_s))
        // The head's limit exactly (hyper answers 431 and closes); the read buffer, which
        // hyper lets grow somewhat past its own limit, twice that.
        .max_header_size(MAX_HEAD_BYTES)
        .max_buf_size(2 * MAX_HEAD_BYTES)
        .keep_alive(true);
    let write_timeout = Duration::from_secs_f64(cfg.write_timeout_s);
    let lingering = Arc::new(Semaphore::new(LINGERING_REFUSALS));
    let local = listener.local_addr()?;
    // Connection tasks hold a receiver: `closed()` tells when the last one ended.
    let (stop_tx, stop_rx) = watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let (tcp, peer) = tokio::select! {
            biased;
            _ = &mut shutdown => break,
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) if is_connection_error(&e) => continue,
                Err(e) => {
                    // Out of files or memory: back off briefly instead of spinning.
                    tracing::error!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let slot = match conns.admit(peer.ip()) {
            Ok(s) => s,
            Err(why) => {
                tracing::debug!("refusing a connection from {peer}: {why:?}");
                let permit = lingering.clone().try_acquire_owned().ok();
                tokio::spawn(refuse(tcp, refusal_response(why, cfg), permit));
                continue;
            }
        };
        let _ = tcp.set_nodelay(true);
        let info = ConnInfo { local: tcp.local_addr().unwrap_or(local), peer };
        let io = TokioIo::new(GuardedIo {
            io: Some(tcp),
            slot: Some(slot),
            write_timeout,
            stalled: None,
            shut_down: false,
            lingering: lingering.clone(),
        });
        let svc = TowerToHyperService::new(app.clone().map_request(move |mut req: Request<Incoming>| {
            req.extensions_mut().insert(info);
            req.extensions_mut().insert(ConnectInfo(peer));
            req
        }));
        let http = http.clone();
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            let conn = http.serve_connection(io, svc).with_upgrades();
            tokio::pin!(conn);
            let stopping = async move {
                // (`wait_for`'s guard is dropped here, before anything else awaits.)
                let _ = stop.wait_for(|s| *s).await.map(|_| ());
                stop
            };
            let (r, _stop) = tokio::select! {
                r = conn.as_mut() => (r, None),
                stop = stopping => {
                    conn.as_mut().graceful_shutdown();
                    (conn.await, Some(stop))
                }
            };
            if let Err(e) = r {
                tracing::debug!("connection from {peer} ended: {e}");
            }
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    drop(stop_rx);
    if tokio::time::timeout(DRAIN, stop_tx.closed()).await.is_err() {
        tracing::warn!("some requests were still open {} s after the shutdown began", DRAIN.as_secs());
    }
    Ok(())
}
