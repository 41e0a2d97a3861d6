//! Support of the chat-bot tests (`tests/integrations/chat_*.rs`, `tests/api/views.rs`): a
//! local HTTP/1.1 server that stands in for the part of a platform's API gaze calls (the
//! test says what it answers), and a multipart reader. The daemon itself is
//! [`super::Gaze`].

use std::io::{BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One request the fake got.
#[derive(Debug, Clone)]
pub struct Req {
    /// When it came in (for waits asked of the client: a lower bound, never a speed).
    pub at: Instant,
    pub method: String,
    /// Path and query.
    pub target: String,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Req {
    pub fn header(&self, name: &str) -> Option<String> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.clone())
    }
    pub fn path(&self) -> &str {
        self.target.split('?').next().unwrap_or("")
    }
    pub fn query(&self, key: &str) -> Option<String> {
        let q = self.target.split_once('?')?.1;
        q.split('&').find_map(|kv| kv.split_once('=').filter(|(k, _)| *k == key).map(|(_, v)| v.to_string()))
    }
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or(serde_json::Value::Null)
    }
    /// The parts of a multipart body: (name, bytes).
    pub fn parts(&self) -> Vec<(String, Vec<u8>)> {
        let ct = self.header("content-type").unwrap_or_default();
        let boundary = ct.split("boundary=").nth(1).unwrap_or("").trim_matches('"').to_string();
        assert!(!boundary.is_empty(), "not multipart: {ct}");
        let delim = format!("--{boundary}").into_bytes();
        let mut parts = vec![];
        let mut rest = &self.body[..];
        while let Some(at) = find(rest, &delim) {
            rest = &rest[at + delim.len()..];
            if rest.starts_with(b"--") {
                break;
            }
            let Some(head_end) = find(rest, b"\r\n\r\n") else { break };
            let head = String::from_utf8_lossy(&rest[..head_end]).to_string();
            let body_start = head_end + 4;
            let Some(next) = find(&rest[body_start..], &delim) else { break };
            let body = rest[body_start..body_start + next].strip_suffix(b"\r\n").unwrap_or(&[]).to_vec();
            let name = head.split("name=\"").nth(1).and_then(|s| s.split('"').next()).unwrap_or("").to_string();
            parts.push((name, body));
            rest = &rest[body_start..];
        }
        parts
    }
    pub fn part(&self, name: &str) -> Option<Vec<u8>> {
        self.parts().into_iter().find(|(n, _)| n == name).map(|(_, b)| b)
    }
    pub fn part_text(&self, name: &str) -> Option<String> {
        self.part(name).map(|b| String::from_utf8_lossy(&b).into_owned())
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// What the fake answers: status, content type, body; `None`: hold the connection without
/// answering (a server that times out).
pub type Resp = Option<(u16, &'static str, Vec<u8>)>;

pub fn json_resp(status: u16, v: serde_json::Value) -> Resp {
    Some((status, "application/json", v.to_string().into_bytes()))
}

/// An answer with headers of its own (a 429's `Retry-After`); `None`: hold the connection.
pub struct Full {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

/// What [`Fake::start_full`] answers.
pub type FullResp = Option<Full>;

impl From<(u16, &'static str, Vec<u8>)> for Full {
    fn from((status, ct, body): (u16, &'static str, Vec<u8>)) -> Full {
        Full { status, headers: vec![("content-type".into(), ct.into())], body }
    }
}

/// A JSON answer with headers.
pub fn json_with(status: u16, headers: &[(&str, &str)], v: serde_json::Value) -> FullResp {
    let mut h: Vec<(String, String)> = vec![("content-type".into(), "application/json".into())];
    h.extend(headers.iter().map(|(k, v)| (k.to_string(), v.to_string())));
    Some(Full { status, headers: h, body: v.to_string().into_bytes() })
}

/// Telegram's refusal as the Bot API writes it: HTTP `status`, `ok: false`, `error_code`,
/// `description`, and for a 429 `parameters.retry_after` (seconds).
pub fn telegram_error(status: u16, description: &str, retry_after: Option<u64>) -> Resp {
    let mut v = serde_json::json!({ "ok": false, "error_code": status, "description": description });
    if let Some(s) = retry_after {
        v["parameters"] = serde_json::json!({ "retry_after": s });
    }
    json_resp(status, v)
}

/// Slack's rate limit: HTTP 429 with `Retry-After` (seconds) and no body to speak of.
pub fn slack_429(retry_after_s: u64) -> FullResp {
    let s = retry_after_s.to_string();
    json_with(429, &[("retry-after", &s)], serde_json::json!({ "ok": false, "error": "ratelimited" }))
}

/// Discord's rate limit: HTTP 429, the JSON body's `retry_after` (seconds, a float), the
/// `Retry-After` header (whole seconds, rounded up) and the `X-RateLimit-*` headers.
pub fn discord_429(retry_after_s: f64) -> FullResp {
    let whole = (retry_after_s.ceil() as u64).to_string();
    let exact = format!("{retry_after_s:.3}");
    json_with(
        429,
        &[
            ("retry-after", &whole),
            ("x-ratelimit-limit", "5"),
            ("x-ratelimit-remaining", "0"),
            ("x-ratelimit-reset-after", &exact),
            ("x-ratelimit-scope", "user"),
        ],
        serde_json::json!({ "message": "You are being rate limited.", "retry_after": retry_after_s, "global": false }),
    )
}

/// Discord's error body (`{"message", "code"}`): 403 Missing Access is code 50001, Missing
/// Permissions 50013.
pub fn discord_error(status: u16, code: u64, message: &str) -> Resp {
    json_resp(status, serde_json::json!({ "message": message, "code": code }))
}

/// A fake platform API on a free loopback port.
pub struct Fake {
    pub port: u16,
    pub got: Arc<Mutex<Vec<Req>>>,
}

impl Fake {
    pub fn start(handler: impl Fn(&Req, usize) -> Resp + Send + Sync + 'static) -> Fake {
        Fake::start_full(move |r, n| handler(r, n).map(Full::from))
    }

    /// [`Fake::start`] with answers that carry headers of their own.
    pub fn start_full(handler: impl Fn(&Req, usize) -> FullResp + Send + Sync + 'static) -> Fake {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let got: Arc<Mutex<Vec<Req>>> = Arc::default();
        let (g, h) = (got.clone(), Arc::new(handler));
        std::thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                let (g, h) = (g.clone(), h.clone());
                std::thread::spawn(move || serve(stream, g, h));
            }
        });
        Fake { port, got }
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    pub fn requests(&self) -> Vec<Req> {
        self.got.lock().unwrap().clone()
    }

    /// Requests whose path ends with `suffix`.
    pub fn to(&self, suffix: &str) -> Vec<Req> {
        self.requests().into_iter().filter(|r| r.path().ends_with(suffix)).collect()
    }
}

fn serve(stream: TcpStream, got: Arc<Mutex<Vec<Req>>>, handler: Arc<impl Fn(&Req, usize) -> FullResp + ?Sized>) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut stream = stream;
    loop {
        let Some((line, headers, body)) = super::read_request(&mut reader) else { return };
        let mut it = line.split_whitespace();
        let (method, target) = (it.next().unwrap_or("").to_string(), it.next().unwrap_or("").to_string());
        let req = Req { at: Instant::now(), method, target, headers, body };
        let n = {
            let mut g = got.lock().unwrap();
            g.push(req.clone());
            g.len() - 1
        };
        match handler(&req, n) {
            Some(Full { status, headers, body }) => {
                let mut head = format!("HTTP/1.1 {status} X\r\ncontent-length: {}\r\n", body.len());
                for (k, v) in headers {
                    head.push_str(&format!("{k}: {v}\r\n"));
                }
                head.push_str("\r\n");
                if stream.write_all(head.as_bytes()).and_then(|_| stream.write_all(&body)).is_err() {
                    return;
                }
            }
            None => {
                std::thread::sleep(Duration::from_secs(120));
                return;
            }
        }
    }
}

/// Whether `bytes` is a JPEG that decodes, and its size.
pub fn jpeg_size(bytes: &[u8]) -> (u32, u32) {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg).expect("a decodable JPEG");
    (img.width(), img.height())
}

/// Sends only the head of a `POST` that declares a 16,000-byte body, with `headers`, and
/// none of the body: the status the daemon answers without it. Panics when no answer comes
/// within `limit` (a hook that waits for the body: a bound on the test, not a timing
/// assertion).
pub fn status_without_body(base: &str, path: &str, headers: &[(&str, String)], limit: Duration) -> u16 {
    use std::io::{BufRead, Read};
    let addr = base.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(limit)).unwrap();
    let mut head = format!(
        "POST {path} HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/x-www-form-urlencoded\r\ncontent-length: 16000\r\n"
    );
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    let mut line = String::new();
    match BufReader::new((&s).take(1 << 16)).read_line(&mut line) {
        Ok(n) if n > 0 => {}
        Ok(_) => panic!("{path}: the connection closed without an answer"),
        Err(e) => panic!("{path}: no answer within {limit:?} without the body ({e}): the hook waits for the body"),
    }
    line.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or_else(|| panic!("{path}: {line:?}"))
}
