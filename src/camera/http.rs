//! HTTP cameras: a still-image URL (fetched per capture) or an MJPEG stream URL
//! (`multipart/x-mixed-replace`, read continuously by a background thread that keeps the
//! latest frame). IP cameras, an ESP32-CAM, another gaze's `/snapshot`.
//!
//! Plain `http://` only: the client is built without a TLS stack.

use std::io::{BufRead, BufReader, Read};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::{Camera, CameraError, CameraStatus, Frame};

/// How the URL delivers images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HttpMode {
    /// Decide from the first response's `Content-Type`.
    #[default]
    Auto,
    /// One JPEG or PNG per request.
    Still,
    /// An endless `multipart/x-mixed-replace` stream of JPEGs.
    Mjpeg,
}

/// Retry delays while the camera is offline.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetryConfig {
    pub initial_ms: u64,
    pub max_ms: u64,
}

impl Default for RetryConfig {
    fn default() -> Self {
        RetryConfig { initial_ms: 250, max_ms: 5_000 }
    }
}

impl RetryConfig {
    pub(crate) fn validate(&self, table: &str) -> Result<(), String> {
        if self.initial_ms == 0 || self.max_ms < self.initial_ms {
            return Err(format!("{table}.retry: initial_ms must be ≥ 1 and max_ms at least initial_ms"));
        }
        Ok(())
    }
}

/// The `[camera.http]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HttpCameraConfig {
    /// `http://host[:port]/path` of a still image or an MJPEG stream.
    pub url: String,
    #[serde(default)]
    pub mode: HttpMode,
    /// Longest wait for a frame (connect, response, or the next stream part), ms. Also
    /// the stall detector of a stream: a stream silent this long is reconnected.
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
    /// Largest image accepted, bytes.
    #[serde(default = "default_max_bytes")]
    pub max_bytes: usize,
    #[serde(default)]
    pub retry: RetryConfig,
}

fn default_timeout_ms() -> u64 {
    2_000
}

fn default_max_bytes() -> usize {
    16 << 20
}

impl HttpCameraConfig {
    /// A config for `url` with defaults.
    pub fn new(url: impl Into<String>) -> HttpCameraConfig {
        HttpCameraConfig {
            url: url.into(),
            mode: HttpMode::Auto,
            timeout_ms: default_timeout_ms(),
            max_bytes: default_max_bytes(),
            retry: RetryConfig::default(),
        }
    }

    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.url.starts_with("https://") {
            return Err(format!(
                "camera.http.url {}: https is not supported (gaze is built without TLS); use the camera's http:// URL",
                self.url
            ));
        }
        if !self.url.starts_with("http://") {
            return Err(format!("camera.http.url {:?} must start with http://", self.url));
        }
        if self.timeout_ms == 0 || self.timeout_ms > 60_000 {
            return Err(format!("camera.http.timeout_ms = {} must be within 1–60000", self.timeout_ms));
        }
        if self.max_bytes < 1024 {
            return Err("camera.http.max_bytes must be at least 1024".into());
        }
        self.retry.validate("camera.http")
    }
}

/// Seconds since the Unix epoch.
pub(crate) fn now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Where a capture thread leaves its newest frame and its health for `capture` to pick up.
pub(crate) struct FrameSlot {
    state: Mutex<SlotState>,
    fresh: Condvar,
    pub(crate) stop: AtomicBool,
}

pub(crate) struct SlotState {
    pub(crate) latest: Option<Frame>,
    pub(crate) status: CameraStatus,
    pub(crate) seq: u64,
    /// Set once the capture thread has failed: from then on an offline camera fails
    /// captures at once, while before its first attempt they wait for it.
    pub(crate) failed: bool,
}

impl FrameSlot {
    pub(crate) fn new(initial: CameraStatus) -> Arc<FrameSlot> {
        Arc::new(FrameSlot {
            state: Mutex::new(SlotState { latest: None, status: initial, seq: 0, failed: false }),
            fresh: Condvar::new(),
            stop: AtomicBool::new(false),
        })
    }

    fn lock(&self) -> MutexGuard<'_, SlotState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Publishes a new frame (numbered here) and marks the camera online.
    pub(crate) fn publish(&self, image: RgbImage) {
        let mut s = self.lock();
        s.seq += 1;
        s.latest = Some(Frame { image: Arc::new(image), timestamp: now_s(), seq: s.seq, sim: None });
        if s.status != CameraStatus::Online {
            tracing::info!("camera online");
        }
        s.status = CameraStatus::Online;
        drop(s);
        self.fresh.notify_all();
    }

    /// Marks the camera offline after a failure; waiting captures fail at once with the reason.
    pub(crate) fn offline(&self, reason: String) {
        let mut s = self.lock();
        if s.status != CameraStatus::Offline(reason.clone()) {
            tracing::warn!("camera offline: {reason}");
        }
        s.status = CameraStatus::Offline(reason);
        s.failed = true;
        drop(s);
        self.fresh.notify_all();
    }

    pub(crate) fn status(&self) -> CameraStatus {
        self.lock().status.clone()
    }

    /// The first frame newer than `after`, waiting up to `timeout`. Fails at once while
    /// offline after a failure, so callers get the reason instead of a long wait.
    pub(crate) fn next_after(&self, after: u64, timeout: Duration) -> Result<Frame, CameraError> {
        let end = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if let Some(f) = &s.latest {
                if f.seq > after {
                    return Ok(f.clone());
                }
            }
            if let (CameraStatus::Offline(r), true) = (&s.status, s.failed) {
                return Err(CameraError::Offline(r.clone()));
            }
            let now = Instant::now();
            if now >= end {
                return Err(CameraError::Timeout(timeout.as_millis() as u64));
            }
            s = self.fresh.wait_timeout(s, end - now).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// Sleeps up to `d`, waking early when asked to stop; returns whether to go on.
    pub(crate) fn pause(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        while Instant::now() < end {
            if self.stop.load(Ordering::SeqCst) {
                return false;
            }
            thread::sleep((end - Instant::now()).min(Duration::from_millis(20)));
        }
        !self.stop.load(Ordering::SeqCst)
    }
}

/// Doubling retry delay.
pub(crate) struct Backoff {
    cur: Duration,
    initial: Duration,
    max: Duration,
}

impl Backoff {
    pub(crate) fn new(cfg: &RetryConfig) -> Backoff {
        let initial = Duration::from_millis(cfg.initial_ms);
        Backoff { cur: initial, initial, max: Duration::from_millis(cfg.max_ms) }
    }
    pub(crate) fn next(&mut self) -> Duration {
        let d = self.cur;
        self.cur = (self.cur * 2).min(self.max);
        d
    }
    pub(crate) fn reset(&mut self) {
        self.cur = self.initial;
    }
}

/// Decodes a JPEG or PNG into RGB.
pub fn decode_image(bytes: &[u8]) -> Result<RgbImage, CameraError> {
    image::load_from_memory(bytes).map(|i| i.to_rgb8()).map_err(|e| CameraError::Decode(e.to_string()))
}

/// Why a fetch failed, sorted into the camera's error kinds.
fn classify(url: &str, e: ureq::Error) -> CameraError {
    match e {
        ureq::Error::Timeout(t) => CameraError::Offline(format!("{url}: no answer in time ({t})")),
        ureq::Error::StatusCode(code) => CameraError::Offline(format!("{url} answered HTTP {code}")),
        ureq::Error::Io(io) => CameraError::Offline(format!("{url}: {io}")),
        ureq::Error::HostNotFound => CameraError::Offline(format!("{url}: host not found")),
        ureq::Error::ConnectionFailed => CameraError::Offline(format!("{url}: connection failed")),
        other => CameraError::Offline(format!("{url}: {other}")),
    }
}

/// An HTTP camera.
pub struct HttpCamera {
    cfg: HttpCameraConfig,
    agent: ureq::Agent,
    mode: HttpMode,
    /// Still mode: health, and when the next attempt is allowed while offline.
    still_status: CameraStatus,
    retry_at: Instant,
    backoff: Backoff,
    seq: u64,
    /// Stream mode: the reader thread's slot and the last frame handed out.
    stream: Option<(Arc<FrameSlot>, JoinHandle<()>)>,
    last_seq: u64,
}

impl HttpCamera {
    /// Validates `cfg`; nothing is fetched until the first capture.
    pub fn new(cfg: HttpCameraConfig) -> Result<HttpCamera, CameraError> {
        cfg.validate().map_err(CameraError::Offline)?;
        let agent = agent(&cfg);
        Ok(HttpCamera {
            mode: cfg.mode,
            backoff: Backoff::new(&cfg.retry),
            cfg,
            agent,
            still_status: CameraStatus::Offline("not started".into()),
            retry_at: Instant::now(),
            seq: 0,
            stream: None,
            last_seq: 0,
        })
    }

    /// The mode in use (resolved after the first response in `auto`).
    pub fn mode(&self) -> HttpMode {
        self.mode
    }

    fn capture_still(&mut self) -> Result<Frame, CameraError> {
        let now = Instant::now();
        if let CameraStatus::Offline(reason) = &self.still_status {
            if now < self.retry_at {
                return Err(CameraError::Offline(format!("{reason}; retrying")));
            }
        }
        match self.fetch() {
            Ok(Fetched::Image(img)) => {
                self.still_status = CameraStatus::Online;
                self.backoff.reset();
                self.seq += 1;
                Ok(Frame { image: Arc::new(img), timestamp: now_s(), seq: self.seq, sim: None })
            }
            Ok(Fetched::Stream(reader, boundary)) => {
                self.start_stream(Some((reader, boundary)));
                self.capture_stream()
            }
            Err(e) => {
                // A frame that does not decode is one bad frame, not a dead camera.
                if !matches!(e, CameraError::Decode(_)) {
                    self.still_status = CameraStatus::Offline(e.to_string());
                    self.retry_at = now + self.backoff.next();
                }
                Err(e)
            }
        }
    }

    fn fetch(&mut self) -> Result<Fetched, CameraError> {
        let resp = self.agent.get(&self.cfg.url).call().map_err(|e| classify(&self.cfg.url, e))?;
        let ctype = resp.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
        if let Some(boundary) = multipart_boundary(&ctype) {
            if self.mode == HttpMode::Still {
                return Err(CameraError::Offline(format!(
                    "{} sends an MJPEG stream, but camera.http.mode is \"still\"; set mode = \"mjpeg\" or \"auto\"",
                    self.cfg.url
                )));
            }
            self.mode = HttpMode::Mjpeg;
            let reader: Box<dyn Read + Send> = Box::new(resp.into_body().into_reader());
            return Ok(Fetched::Stream(BufReader::new(reader), boundary));
        }
        if self.mode == HttpMode::Auto {
            self.mode = HttpMode::Still;
        }
        let bytes = resp
            .into_body()
            .with_config()
            .limit(self.cfg.max_bytes as u64)
            .read_to_vec()
            .map_err(|e| classify(&self.cfg.url, e))?;
        decode_image(&bytes).map(Fetched::Image)
    }

    fn start_stream(&mut self, opened: Option<(StreamReader, String)>) {
        if self.stream.is_some() {
            return;
        }
        let slot = FrameSlot::new(CameraStatus::Offline("connecting to the stream".into()));
        let cfg = self.cfg.clone();
        let agent = self.agent.clone();
        let s = slot.clone();
        let handle = thread::Builder::new()
            .name("camera-http".into())
            .spawn(move || stream_loop(cfg, agent, s, opened))
            .expect("spawning the camera thread");
        self.stream = Some((slot, handle));
    }

    fn capture_stream(&mut self) -> Result<Frame, CameraError> {
        self.start_stream(None);
        let Some((slot, _)) = &self.stream else { unreachable!() };
        let f = slot.next_after(self.last_seq, Duration::from_millis(self.cfg.timeout_ms))?;
        self.last_seq = f.seq;
        Ok(f)
    }
}

impl Drop for HttpCamera {
    fn drop(&mut self) {
        if let Some((slot, handle)) = self.stream.take() {
            slot.stop.store(true, Ordering::SeqCst);
            // The reader notices within one read timeout; do not wait for it here.
            drop(handle);
        }
    }
}

impl Camera for HttpCamera {
    fn name(&self) -> String {
        format!("http {}", self.cfg.url)
    }

    fn capture(&mut self) -> Result<Frame, CameraError> {
        match self.mode {
            HttpMode::Mjpeg => self.capture_stream(),
            HttpMode::Still | HttpMode::Auto => self.capture_still(),
        }
    }

    fn status(&self) -> CameraStatus {
        match &self.stream {
            Some((slot, _)) => slot.status(),
            None => self.still_status.clone(),
        }
    }
}

type StreamReader = BufReader<Box<dyn Read + Send>>;

enum Fetched {
    Image(RgbImage),
    Stream(StreamReader, String),
}

fn agent(cfg: &HttpCameraConfig) -> ureq::Agent {
    let t = Some(Duration::from_millis(cfg.timeout_ms));
    ureq::Agent::config_builder()
        .timeout_connect(t)
        .timeout_recv_response(t)
        // Per read, not per body: a stream's body never ends, but must not go quiet.
        .timeout_per_read(t)
        .http_status_as_error(true)
        .build()
        .into()
}

/// The boundary of a `multipart/x-mixed-replace; boundary=…` content type.
pub fn multipart_boundary(content_type: &str) -> Option<String> {
    let lower = content_type.to_ascii_lowercase();
    if !lower.starts_with("multipart/") {
        return None;
    }
    let b = content_type.split(';').map(str::trim).find_map(|p| {
        let (k, v) = p.split_once('=')?;
        k.trim().eq_ignore_ascii_case("boundary").then(|| v.trim().trim_matches('"').to_string())
    })?;
    // Some cameras put the leading dashes into the parameter.
    Some(b.trim_start_matches("--").to_string())
}

/// Reads one part of a multipart stream: skips to the boundary line, reads the part
/// headers, then the body by `Content-Length` or up to the next boundary.
///
/// `pending_boundary` carries state between calls: a part without `Content-Length` ends
/// by reading the next boundary line, so the next call must not look for it again.
pub fn read_mjpeg_part<R: BufRead>(
    r: &mut R,
    boundary: &str,
    max_bytes: usize,
    pending_boundary: &mut bool,
) -> std::io::Result<Vec<u8>> {
    use std::io::{Error, ErrorKind};
    let delim = format!("--{boundary}");
    let mut line = Vec::new();
    let mut skipped = 0usize;
    while !std::mem::take(pending_boundary) {
        line.clear();
        if r.read_until(b'\n', &mut line)? == 0 {
            return Err(Error::new(ErrorKind::UnexpectedEof, "stream ended"));
        }
        if line.starts_with(delim.as_bytes()) {
            break;
        }
        skipped += line.len();
        if skipped > max_bytes {
            return Err(Error::new(ErrorKind::InvalidData, format!("no boundary {delim} in {max_bytes} bytes")));
        }
    }
    let mut length = None;
    loop {
        line.clear();
        if r.read_until(b'\n', &mut line)? == 0 {
            return Err(Error::new(ErrorKind::UnexpectedEof, "stream ended in part headers"));
        }
        let text = String::from_utf8_lossy(&line);
        let text = text.trim();
        if text.is_empty() {
            break;
        }
        if let Some((k, v)) = text.split_once(':') {
            if k.trim().eq_ignore_ascii_case("content-length") {
                length = v.trim().parse::<usize>().ok();
            }
        }
    }
    if let Some(n) = length {
        if n > max_bytes {
            return Err(Error::new(ErrorKind::InvalidData, format!("part of {n} bytes exceeds {max_bytes}")));
        }
        let mut body = vec![0u8; n];
        r.read_exact(&mut body)?;
        return Ok(body);
    }
    // No length: the body runs to the CRLF before the next boundary line. A boundary
    // always starts a line, so whole lines are read and checked; the boundary line is
    // consumed here and `pending_boundary` tells the next call it already passed it.
    let mut body = Vec::new();
    loop {
        line.clear();
        if r.read_until(b'\n', &mut line)? == 0 {
            return Err(Error::new(ErrorKind::UnexpectedEof, "stream ended in a part"));
        }
        if line.starts_with(delim.as_bytes()) {
            if body.ends_with(b"\r\n") {
                body.truncate(body.len() - 2);
            } else if body.ends_with(b"\n") {
                body.truncate(body.len() - 1);
            }
            *pending_boundary = true;
            return Ok(body);
        }
        body.extend_from_slice(&line);
        if body.len() > max_bytes {
            return Err(Error::new(ErrorKind::InvalidData, format!("part exceeds {max_bytes} bytes")));
        }
    }
}

fn stream_loop(
    cfg: HttpCameraConfig,
    agent: ureq::Agent,
    slot: Arc<FrameSlot>,
    mut opened: Option<(StreamReader, String)>,
) {
    let mut backoff = Backoff::new(&cfg.retry);
    while !slot.stop.load(Ordering::SeqCst) {
        let mut pending_boundary = false;
        let (mut reader, boundary) = match opened.take() {
            Some(o) => o,
            None => match open_stream(&cfg, &agent) {
                Ok(o) => o,
                Err(e) => {
                    slot.offline(e.to_string());
                    if !slot.pause(backoff.next()) {
                        return;
                    }
                    continue;
                }
            },
        };
        loop {
            if slot.stop.load(Ordering::SeqCst) {
                return;
            }
            match read_mjpeg_part(&mut reader, &boundary, cfg.max_bytes, &mut pending_boundary) {
                Ok(bytes) => match decode_image(&bytes) {
                    Ok(img) => {
                        backoff.reset();
                        slot.publish(img);
                    }
                    Err(e) => tracing::debug!("camera: skipped an undecodable stream frame: {e}"),
                },
                Err(e) => {
                    let why = if e.kind() == std::io::ErrorKind::TimedOut
                        || e.to_string().to_ascii_lowercase().contains("timeout")
                    {
                        format!("{}: the stream stalled (no data for {} ms)", cfg.url, cfg.timeout_ms)
                    } else {
                        format!("{}: stream broke: {e}", cfg.url)
                    };
                    slot.offline(why);
                    break;
                }
            }
        }
        if !slot.pause(backoff.next()) {
            return;
        }
    }
}

fn open_stream(cfg: &HttpCameraConfig, agent: &ureq::Agent) -> Result<(StreamReader, String), CameraError> {
    let resp = agent.get(&cfg.url).call().map_err(|e| classify(&cfg.url, e))?;
    let ctype = resp.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let Some(boundary) = multipart_boundary(&ctype) else {
        return Err(CameraError::Offline(format!(
            "{} is not an MJPEG stream (Content-Type {ctype:?}); set camera.http.mode = \"still\"",
            cfg.url
        )));
    };
    let reader: Box<dyn Read + Send> = Box::new(resp.into_body().into_reader());
    Ok((BufReader::new(reader), boundary))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundary_is_parsed_from_common_content_types() {
        assert_eq!(multipart_boundary("multipart/x-mixed-replace; boundary=frame").as_deref(), Some("frame"));
        assert_eq!(
            multipart_boundary("multipart/x-mixed-replace;boundary=\"--myboundary\"").as_deref(),
            Some("myboundary")
        );
        assert_eq!(multipart_boundary("image/jpeg"), None);
    }

    #[test]
    fn parts_with_and_without_length() {
        let s = b"--b\r\nContent-Type: image/jpeg\r\nContent-Length: 4\r\n\r\nAB\nC\r\n--b\r\nContent-Type: image/jpeg\r\n\r\nX\r\nY--bZ\r\n--b\r\n";
        let mut r = BufReader::with_capacity(3, &s[..]);
        let mut pending = false;
        assert_eq!(read_mjpeg_part(&mut r, "b", 1000, &mut pending).unwrap(), b"AB\nC");
        assert_eq!(read_mjpeg_part(&mut r, "b", 1000, &mut pending).unwrap(), b"X\r\nY--bZ");
        assert!(pending);
        // The third part starts right after the boundary already read, then the stream ends.
        assert!(read_mjpeg_part(&mut r, "b", 1000, &mut pending).is_err());
    }

    #[test]
    fn oversized_parts_are_refused() {
        let s = b"--b\r\nContent-Length: 5000\r\n\r\n";
        assert!(read_mjpeg_part(&mut &s[..], "b", 1000, &mut false).is_err());
    }

    #[test]
    fn https_urls_get_a_clear_message() {
        let e = HttpCameraConfig::new("https://cam/x.jpg").validate().unwrap_err();
        assert!(e.contains("http://"), "{e}");
    }
}
