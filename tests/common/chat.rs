//! Support of the chat-bot tests (`tests/integrations/chat_*.rs`, `tests/api/views.rs`): a
//! local HTTP/1.1 server that stands in for the part of a platform's API gaze calls (the
//! test says what it answers), and a multipart reader. The daemon itself is
//! [`super::Gaze`].

use std::io::{BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// One request the fake got.
#[derive(Debug, Clone)]
pub struct Req {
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

/// A fake platform API on a free loopback port.
pub struct Fake {
    pub port: u16,
    pub got: Arc<Mutex<Vec<Req>>>,
}

impl Fake {
    pub fn start(handler: impl Fn(&Req, usize) -> Resp + Send + Sync + 'static) -> Fake {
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

fn serve(stream: TcpStream, got: Arc<Mutex<Vec<Req>>>, handler: Arc<impl Fn(&Req, usize) -> Resp + ?Sized>) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut stream = stream;
    loop {
        let Some((line, headers, body)) = super::read_request(&mut reader) else { return };
        let mut it = line.split_whitespace();
        let (method, target) = (it.next().unwrap_or("").to_string(), it.next().unwrap_or("").to_string());
        let req = Req { method, target, headers, body };
        let n = {
            let mut g = got.lock().unwrap();
            g.push(req.clone());
            g.len() - 1
        };
        match handler(&req, n) {
            Some((status, ct, body)) => {
                let head =
                    format!("HTTP/1.1 {status} X\r\ncontent-length: {}\r\ncontent-type: {ct}\r\n\r\n", body.len());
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
