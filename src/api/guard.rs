//! What a request must look like before any handler sees it, so that a web page the user
//! happens to visit cannot drive the arm:
//!
//! - `Host` must name the daemon: any IP address, `localhost`, the host of
//!   `server.public_url` or one of `server.allowed_hosts` (421 otherwise). A DNS rebinding
//!   page always sends its own name, so it is refused here. An IP address cannot be rebound,
//!   and behind a port mapping (Docker's `-p`, a NAT router) the address a client used is
//!   not the connection's local one, so every IP literal is accepted; a page at another
//!   address is another origin, which the `Origin` rule below refuses.
//! - `Origin`, when a browser sends one, must be the daemon's own origin, that of
//!   `server.public_url` or one of `server.allowed_origins` (403 otherwise), for HTTP and
//!   for the WebSocket upgrade. Clients that are not browsers (curl, Home Assistant, `gaze
//!   look`) send none and are not affected.
//! - CORS: a preflight from an allowed foreign origin is answered with the methods and
//!   headers the API takes; one from any other origin gets 403 and no CORS headers.
//! - A request that changes state and carries a body must say `Content-Type:
//!   application/json` (415 otherwise): the bodies a page can send without a preflight
//!   (`text/plain`, forms, untyped blobs, beacons) never reach a handler.
//! - A declared `Content-Length` over `server.body_limit_bytes` is answered 413 at once,
//!   without waiting for the body.
//!
//! Before all of that, [`edge_layer`] holds every request to the protocol's edges: one
//! `Host` header (400 for two, RFC 9112 §3.2), path segments that decode to UTF-8 (400 in
//! the API's error shape), and a body that arrives in full within
//! `server.body_read_timeout_s` of the head (408 otherwise). Any response sent while a
//! declared body is still unread (an early 413, 415, 401, 404, the 408) carries
//! `Connection: close`, and the connection is closed after it: a keep-alive client sees the
//! close rather than losing its next request.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::uri::Authority;
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::server::ServerConfig;

/// The two ends of the TCP connection a request came on (set by the server loop).
#[derive(Debug, Clone, Copy)]
pub struct ConnInfo {
    pub local: SocketAddr,
    pub peer: SocketAddr,
}

/// An origin as browsers send it: scheme, lower-case host, port (the scheme's default when
/// left out).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Origin {
    scheme: String,
    host: String,
    port: u16,
}

impl Origin {
    fn parse(s: &str) -> Option<Origin> {
        let (scheme, rest) = s.split_once("://")?;
        let scheme = scheme.to_ascii_lowercase();
        let default = match scheme.as_str() {
            "http" => 80,
            "https" => 443,
            _ => return None,
        };
        // An origin has no path, query or user part; a trailing '/' is tolerated in
        // configuration.
        let rest = rest.strip_suffix('/').unwrap_or(rest);
        if rest.is_empty() || rest.contains(['/', '?', '#', '@']) {
            return None;
        }
        let a: Authority = rest.parse().ok()?;
        Some(Origin { scheme, host: normal_host(a.host()), port: a.port_u16().unwrap_or(default) })
    }

    fn ascii(&self) -> String {
        let default = if self.scheme == "https" { 443 } else { 80 };
        if self.port == default {
            format!("{}://{}", self.scheme, self.host)
        } else {
            format!("{}://{}:{}", self.scheme, self.host, self.port)
        }
    }
}

/// The origin of a URL: its scheme and authority, without path, query or fragment.
fn url_origin(url: &str) -> Option<Origin> {
    let (scheme, rest) = url.split_once("://")?;
    let end = rest.find(['/', '?', '#']).unwrap_or(rest.len());
    Origin::parse(&url[..scheme.len() + 3 + end])
}

/// Lower case, without a trailing dot (`LOCALHOST.` is `localhost`).
fn normal_host(h: &str) -> String {
    h.trim_end_matches('.').to_ascii_lowercase()
}

/// An IP address written as a host: `127.0.0.1` or `[::1]`.
fn host_ip(host: &str) -> Option<IpAddr> {
    let bare = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
    bare.parse::<IpAddr>().ok().map(|ip| ip.to_canonical())
}

/// The request policy of `[server]`, parsed once.
#[derive(Debug, Clone)]
pub struct Policy {
    /// Host names (not IP addresses) that name the daemon.
    hosts: Vec<String>,
    /// Foreign origins whose pages may call the API.
    origins: Vec<Origin>,
    body_limit: usize,
}

impl Policy {
    /// Checks and parses `server.public_url`, `allowed_hosts` and `allowed_origins`.
    pub fn from_config(cfg: &ServerConfig) -> Result<Policy, String> {
        let mut hosts = vec!["localhost".to_string()];
        let mut origins = vec![];
        if let Some(url) = &cfg.public_url {
            let o = url_origin(url)
                .ok_or_else(|| format!("server.public_url \"{url}\" is not a URL like https://gaze.example"))?;
            hosts.push(o.host.clone());
            origins.push(o);
        }
        for h in &cfg.allowed_hosts {
            if host_ip(h).is_some() {
                // Every address is accepted anyway (see `host_allowed`).
                continue;
            }
            let ok = !h.is_empty()
                && h.len() <= 253
                && h.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
            if !ok {
                return Err(format!(
                    "server.allowed_hosts: \"{h}\" is not a host name (letters, digits, '.', '-'; no port, no scheme)"
                ));
            }
            hosts.push(normal_host(h));
        }
        for o in &cfg.allowed_origins {
            origins.push(Origin::parse(o).ok_or_else(|| {
                format!("server.allowed_origins: \"{o}\" is not an origin like http://homeassistant.local:8123")
            })?);
        }
        Ok(Policy { hosts, origins, body_limit: cfg.body_limit_bytes })
    }

    /// Whether `host` (the `Host` header's host part) names this daemon.
    ///
    /// Any IP address does: DNS rebinding needs a name, and a browser sends an address only
    /// for a page loaded from that address, whose requests the `Origin` rule holds to that
    /// address and port. The connection's local address says nothing here: behind Docker's
    /// `-p 8080:8080`, a NAT or a proxy, `http://127.0.0.1:8080` or the host's LAN address
    /// arrives on the container's own address.
    fn host_allowed(&self, host: &str) -> bool {
        host_ip(host).is_some() || self.hosts.contains(&normal_host(host))
    }

    /// Whether `origin` is the daemon's own (`http`, same host and port as `host`) or
    /// allowed. The daemon serves plain HTTP: an `https` origin is its own only through
    /// `server.public_url` (TLS at a reverse proxy), which puts it among the allowed ones.
    fn origin_allowed(&self, origin: &Origin, host: Option<&Authority>) -> bool {
        let same = origin.scheme == "http"
            && host.is_some_and(|a| normal_host(a.host()) == origin.host && a.port_u16().unwrap_or(80) == origin.port);
        same || self.foreign_allowed(origin)
    }

    fn foreign_allowed(&self, origin: &Origin) -> bool {
        self.origins.contains(origin)
    }
}

/// The request's authority: `Host`, or the URI's for absolute-form requests.
fn authority(req: &Request) -> Result<Option<Authority>, ApiError> {
    match req.headers().get(header::HOST) {
        Some(v) => {
            let a = v.to_str().ok().and_then(|s| s.parse::<Authority>().ok()).filter(|a| !a.as_str().contains('@'));
            a.map(Some)
                .ok_or_else(|| ApiError::new(StatusCode::BAD_REQUEST, "bad_host", "the Host header is not a host"))
        }
        None => Ok(req.uri().authority().cloned()),
    }
}

/// Whether the request declares a body (a `Content-Length` above 0, or chunked).
pub fn has_body(headers: &HeaderMap) -> bool {
    headers.contains_key(header::TRANSFER_ENCODING)
        || headers
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim().parse::<u64>().map_or(true, |n| n > 0))
}

/// `application/json` or `application/<something>+json`, with any parameters.
pub fn is_json(headers: &HeaderMap) -> bool {
    let ct = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let mime = ct.split(';').next().unwrap_or("").trim();
    mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json"))
}

/// A client's text, kept short for messages.
fn short(s: &str) -> String {
    if s.chars().count() > 100 {
        format!("{}…", s.chars().take(100).collect::<String>())
    } else {
        s.to_string()
    }
}

const ALLOW_METHODS: &str = "GET, POST";
const ALLOW_HEADERS: &str = "authorization, content-type";

/// The middleware: refuses what [`Policy`] does not allow, answers CORS preflights, and adds
/// CORS headers to replies to allowed foreign origins.
pub async fn guard_layer(State(policy): State<Arc<Policy>>, req: Request, next: Next) -> Response {
    let host = match authority(&req) {
        Ok(h) => h,
        Err(e) => return e.into_response(),
    };
    if let Some(h) = &host {
        if !policy.host_allowed(h.host()) {
            return ApiError::new(
                StatusCode::MISDIRECTED_REQUEST,
                "host_not_allowed",
                format!(
                    "this daemon does not answer to the name \"{}\"; use an IP address or localhost, or add the name to server.allowed_hosts",
                    short(h.host())
                ),
            )
            .into_response();
        }
    }
    let mut cors = None;
    if let Some(raw) = req.headers().get(header::ORIGIN) {
        let origin = raw.to_str().ok().and_then(Origin::parse);
        let allowed = origin.as_ref().is_some_and(|o| policy.origin_allowed(o, host.as_ref()));
        if !allowed {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                "origin_not_allowed",
                format!(
                    "requests from pages of another origin ({}) are refused; add it to server.allowed_origins to allow it",
                    short(&String::from_utf8_lossy(raw.as_bytes()))
                ),
            )
            .into_response();
        }
        cors = origin.filter(|o| policy.foreign_allowed(o)).map(|o| o.ascii());
        if req.method() == Method::OPTIONS && req.headers().contains_key(header::ACCESS_CONTROL_REQUEST_METHOD) {
            // A preflight (only foreign origins send them; the own origin never needs one).
            let mut resp = StatusCode::NO_CONTENT.into_response();
            let h = resp.headers_mut();
            if let Some(o) = &cors {
                h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, HeaderValue::from_str(o).expect("an origin is ASCII"));
                h.insert(header::ACCESS_CONTROL_ALLOW_METHODS, HeaderValue::from_static(ALLOW_METHODS));
                h.insert(header::ACCESS_CONTROL_ALLOW_HEADERS, HeaderValue::from_static(ALLOW_HEADERS));
                h.insert(header::ACCESS_CONTROL_MAX_AGE, HeaderValue::from_static("600"));
            }
            h.insert(header::VARY, HeaderValue::from_static("origin"));
            return resp;
        }
    }
    let reads = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    // The chat hooks check their platform's signature before reading the body (a page
    // cannot forge one); Slack's slash commands are forms.
    if !reads && has_body(req.headers()) && !is_json(req.headers()) && !super::is_chat_hook(req.uri().path()) {
        return ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "a request body must be JSON, sent with content-type: application/json",
        )
        .into_response();
    }
    let declared = req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > policy.body_limit as u64) {
        return ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("the request body is over the limit of {} bytes", policy.body_limit),
        )
        .into_response();
    }
    let mut resp = next.run(req).await;
    if let Some(o) = cors {
        let h = resp.headers_mut();
        h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, HeaderValue::from_str(&o).expect("an origin is ASCII"));
        h.append(header::VARY, HeaderValue::from_static("origin"));
    }
    resp
}

/// What [`edge_layer`] needs of `[server]`.
#[derive(Debug, Clone, Copy)]
pub struct Edge {
    /// `server.body_read_timeout_s`.
    pub body_read_timeout: Duration,
}

impl Edge {
    pub fn from_config(cfg: &ServerConfig) -> Edge {
        Edge { body_read_timeout: Duration::from_secs_f64(cfg.body_read_timeout_s) }
    }
}

/// Where a request's body stands, shared by the body (which the handler reads) and
/// [`edge_layer`] (which answers after the handler): 0 while it is being (or not yet) read,
/// then [`READ`] or [`TIMED_OUT`].
#[derive(Debug, Default)]
struct BodyState(AtomicU8);

const READ: u8 = 1;
const TIMED_OUT: u8 = 2;

impl BodyState {
    fn get(&self) -> u8 {
        self.0.load(Ordering::SeqCst)
    }
    fn set(&self, v: u8) {
        self.0.store(v, Ordering::SeqCst);
    }
}

/// A request body that fails once it has not arrived in full by its deadline, however
/// slowly its bytes trickle in (hyper's header timer ends with the head).
struct DeadlineBody {
    inner: Body,
    deadline: Pin<Box<tokio::time::Sleep>>,
    limit: Duration,
    state: Arc<BodyState>,
}

impl hyper::body::Body for DeadlineBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<hyper::body::Frame<Bytes>, axum::Error>>> {
        let this = self.get_mut();
        if this.state.get() == TIMED_OUT {
            return Poll::Ready(Some(Err(axum::Error::new(body_timeout_error(this.limit)))));
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(None) => {
                this.state.set(READ);
                Poll::Ready(None)
            }
            Poll::Ready(Some(Ok(frame))) => {
                if this.inner.is_end_stream() {
                    this.state.set(READ);
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(Some(Err(e))) => Poll::Ready(Some(Err(e))),
            Poll::Pending => match this.deadline.as_mut().poll(cx) {
                Poll::Ready(()) => {
                    this.state.set(TIMED_OUT);
                    Poll::Ready(Some(Err(axum::Error::new(body_timeout_error(this.limit)))))
                }
                Poll::Pending => Poll::Pending,
            },
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> hyper::body::SizeHint {
        self.inner.size_hint()
    }
}

fn body_timeout_error(limit: Duration) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::TimedOut,
        format!("the request body did not arrive in full within {} s", limit.as_secs_f64()),
    )
}

/// The first path segment that does not percent-decode to UTF-8, if any (what axum's
/// `Path` extractor would refuse in plain text).
fn undecodable_segment(path: &str) -> Option<&str> {
    path.split('/').find(|seg| {
        let b = seg.as_bytes();
        let mut out = Vec::with_capacity(b.len());
        let mut i = 0;
        while i < b.len() {
            let hex = |c: u8| (c as char).to_digit(16);
            if b[i] == b'%' && i + 2 < b.len() {
                if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                    out.push((h * 16 + l) as u8);
                    i += 3;
                    continue;
                }
            }
            out.push(b[i]);
            i += 1;
        }
        std::str::from_utf8(&out).is_err()
    })
}

/// A response that closes its connection.
fn closing(mut resp: Response) -> Response {
    resp.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    resp
}

/// The middleware at the edge (outside the policy): one `Host`, decodable path segments,
/// the body deadline, and `Connection: close` on a response sent before its body was read.
pub async fn edge_layer(State(edge): State<Edge>, req: Request, next: Next) -> Response {
    let body = has_body(req.headers());
    let early = |e: ApiError| if body { closing(e.into_response()) } else { e.into_response() };
    if req.headers().get_all(header::HOST).iter().nth(1).is_some() {
        // RFC 9112 §3.2: a request with more than one Host is answered 400.
        return closing(
            ApiError::new(StatusCode::BAD_REQUEST, "bad_host", "the request has more than one Host header")
                .into_response(),
        );
    }
    if let Some(seg) = undecodable_segment(req.uri().path()) {
        return early(ApiError::new(
            StatusCode::BAD_REQUEST,
            "bad_path",
            format!("the path segment \"{}\" does not decode to UTF-8 text", short(seg)),
        ));
    }
    if !body {
        return next.run(req).await;
    }
    let state = Arc::new(BodyState::default());
    let (parts, inner) = req.into_parts();
    let deadline = Box::pin(tokio::time::sleep(edge.body_read_timeout));
    let wrapped = DeadlineBody { inner, deadline, limit: edge.body_read_timeout, state: state.clone() };
    let resp = next.run(Request::from_parts(parts, Body::new(wrapped))).await;
    match state.get() {
        READ => resp,
        TIMED_OUT => closing(
            ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "body_timeout",
                format!(
                    "the request body did not arrive in full within {} s (server.body_read_timeout_s)",
                    edge.body_read_timeout.as_secs_f64()
                ),
            )
            .into_response(),
        ),
        // Answered before the body was read (or while it was): the connection cannot carry
        // another request, and says so.
        _ => closing(resp),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undecodable_path_segments_are_found() {
        assert_eq!(undecodable_segment("/api/v1/presets/%FF/go"), Some("%FF"));
        assert_eq!(undecodable_segment("/api/v1/presets/caf%C3%A9"), None);
        assert_eq!(undecodable_segment("/api/v1/presets/100%/go"), None, "a lone % is literal");
        assert_eq!(undecodable_segment("/api/v1/presets/%e2%82"), Some("%e2%82"), "cut short");
        assert_eq!(undecodable_segment("/"), None);
    }

    fn policy(f: impl FnOnce(&mut ServerConfig)) -> Policy {
        let mut cfg = ServerConfig::default();
        f(&mut cfg);
        Policy::from_config(&cfg).unwrap()
    }

    #[test]
    fn origins_parse_to_scheme_host_and_effective_port() {
        let o = Origin::parse("HTTP://LocalHost:8080").unwrap();
        assert_eq!((o.scheme.as_str(), o.host.as_str(), o.port), ("http", "localhost", 8080));
        assert_eq!(Origin::parse("https://gaze.example").unwrap().port, 443);
        assert_eq!(Origin::parse("http://[::1]:8080").unwrap().host, "[::1]");
        for bad in ["null", "file://", "ftp://x", "http://a/b", "http://u@h", "http://", "x"] {
            assert!(Origin::parse(bad).is_none(), "{bad}");
        }
        assert_eq!(Origin::parse("http://h:80").unwrap().ascii(), "http://h");
    }

    #[test]
    fn hosts_are_ip_addresses_localhost_or_configured() {
        let p = policy(|c| {
            c.public_url = Some("https://gaze.example/ui/".into());
            c.allowed_hosts = vec!["Gaze.LAN".into(), "192.168.1.5".into()];
        });
        // Any address, whatever the connection's local one is (a port mapping: the Docker
        // host's 127.0.0.1 or LAN address arrives on the container's).
        for ok in [
            "127.0.0.1",
            "localhost",
            "LOCALHOST.",
            "gaze.example",
            "gaze.lan",
            "[::1]",
            "127.0.0.2",
            "192.168.1.5",
            "10.0.0.1",
            "[2001:db8::1]",
        ] {
            assert!(p.host_allowed(ok), "{ok}");
        }
        for bad in
            ["attacker.example", "localhost.attacker.example", "gaze.example.evil", "192.168.1.5.nip.io", "0x7f.1"]
        {
            assert!(!p.host_allowed(bad), "{bad}");
        }
    }

    #[test]
    fn the_own_origin_is_same_host_and_port() {
        let p = policy(|c| c.allowed_origins = vec!["http://ha.local:8123/".into()]);
        let host: Authority = "localhost:8080".parse().unwrap();
        let o = |s: &str| Origin::parse(s).unwrap();
        assert!(p.origin_allowed(&o("http://localhost:8080"), Some(&host)));
        assert!(!p.origin_allowed(&o("http://localhost:8081"), Some(&host)));
        assert!(!p.origin_allowed(&o("http://evil.example"), Some(&host)));
        assert!(p.origin_allowed(&o("http://ha.local:8123"), Some(&host)));
        // The daemon serves plain HTTP: an https origin on its host and port is not its own…
        let plain: Authority = "gaze.example".parse().unwrap();
        assert!(!p.origin_allowed(&o("https://gaze.example"), Some(&plain)));
        assert!(!p.origin_allowed(&o("https://localhost:8080"), Some(&host)));
        // …unless public_url says so (TLS at a reverse proxy).
        let p = policy(|c| c.public_url = Some("https://gaze.example".into()));
        assert!(p.origin_allowed(&o("https://gaze.example"), Some(&plain)), "TLS at a proxy");
        assert!(!p.origin_allowed(&o("https://localhost:8080"), Some(&host)));
    }

    #[test]
    fn bad_configuration_is_named() {
        let err = |cfg: ServerConfig| Policy::from_config(&cfg).unwrap_err();
        let d = ServerConfig::default;
        assert!(err(ServerConfig { allowed_origins: vec!["homeassistant.local".into()], ..d() })
            .contains("allowed_origins"));
        assert!(err(ServerConfig { allowed_hosts: vec!["http://x".into()], ..d() }).contains("allowed_hosts"));
        assert!(err(ServerConfig { public_url: Some("gaze.example".into()), ..d() }).contains("public_url"));
    }
}
