//! The HTTP camera against a small HTTP server on 127.0.0.1 (port 0): still images, an
//! MJPEG stream, a stalled stream, a camera that goes away and comes back.

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use gaze::camera::http::{HttpCamera, HttpCameraConfig, HttpMode, RetryConfig};
use gaze::camera::{Camera, CameraError, CameraStatus};
use image::{Rgb, RgbImage};

/// A JPEG whose colour encodes `k`, so tests can tell frames apart.
fn jpeg(k: u8) -> Vec<u8> {
    let img = RgbImage::from_pixel(48, 32, Rgb([k.wrapping_mul(50), 128, 60]));
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img).write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

fn colour_of(img: &RgbImage) -> u8 {
    img.get_pixel(24, 16).0[0]
}

#[derive(Default)]
struct Knobs {
    /// Answer 503 to everything.
    down: AtomicBool,
    /// Stream: stop sending parts (but keep the connection open).
    stall: AtomicBool,
    /// Stream: leave out Content-Length in parts.
    no_length: AtomicBool,
    /// Counter used as the frame colour.
    frame: AtomicU32,
    requests: AtomicU32,
}

struct Server {
    base: String,
    knobs: Arc<Knobs>,
}

fn server() -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let knobs = Arc::new(Knobs::default());
    let k = knobs.clone();
    thread::spawn(move || {
        for conn in listener.incoming().flatten() {
            let k = k.clone();
            thread::spawn(move || {
                let _ = handle(conn, &k);
            });
        }
    });
    Server { base, knobs }
}

fn handle(mut conn: TcpStream, k: &Knobs) -> std::io::Result<()> {
    conn.set_read_timeout(Some(Duration::from_secs(5)))?;
    let mut reader = BufReader::new(conn.try_clone()?);
    let mut request = String::new();
    reader.read_line(&mut request)?;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line)? == 0 || line.trim().is_empty() {
            break;
        }
    }
    k.requests.fetch_add(1, Ordering::SeqCst);
    let path = request.split_whitespace().nth(1).unwrap_or("/").to_string();
    if k.down.load(Ordering::SeqCst) {
        return conn.write_all(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
    }
    match path.as_str() {
        "/still.jpg" => {
            let body = jpeg(k.frame.fetch_add(1, Ordering::SeqCst) as u8);
            write!(
                conn,
                "HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            )?;
            conn.write_all(&body)
        }
        "/broken.jpg" => conn.write_all(
            b"HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: 9\r\nConnection: close\r\n\r\nnot a jpg",
        ),
        "/hang.jpg" => {
            // Headers, then nothing: a camera that froze mid-answer.
            conn.write_all(b"HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: 5000\r\n\r\n")?;
            thread::sleep(Duration::from_secs(3));
            Ok(())
        }
        "/stream" => {
            conn.write_all(
                b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=frame\r\nConnection: close\r\n\r\n",
            )?;
            loop {
                if k.down.load(Ordering::SeqCst) {
                    return Ok(());
                }
                if k.stall.load(Ordering::SeqCst) {
                    thread::sleep(Duration::from_millis(10));
                    continue;
                }
                let body = jpeg(k.frame.fetch_add(1, Ordering::SeqCst) as u8);
                if k.no_length.load(Ordering::SeqCst) {
                    conn.write_all(b"--frame\r\nContent-Type: image/jpeg\r\n\r\n")?;
                } else {
                    write!(conn, "--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n", body.len())?;
                }
                conn.write_all(&body)?;
                conn.write_all(b"\r\n")?;
                thread::sleep(Duration::from_millis(20));
            }
        }
        _ => conn.write_all(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"),
    }
}

fn cfg(url: String) -> HttpCameraConfig {
    HttpCameraConfig {
        timeout_ms: 400,
        retry: RetryConfig { initial_ms: 30, max_ms: 100 },
        ..HttpCameraConfig::new(url)
    }
}

fn eventually<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() >= end {
            return None;
        }
        thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn still_images_are_fetched_per_capture() {
    let s = server();
    let mut cam = HttpCamera::new(cfg(format!("{}/still.jpg", s.base))).unwrap();
    let a = cam.capture().unwrap();
    let b = cam.capture().unwrap();
    assert_eq!(cam.mode(), HttpMode::Still);
    assert_eq!((a.image.width(), a.image.height()), (48, 32));
    assert!(b.seq > a.seq);
    assert_ne!(colour_of(&a.image), colour_of(&b.image), "a fresh image per capture");
    assert_eq!(cam.status(), CameraStatus::Online);
}

#[test]
fn mjpeg_stream_is_detected_and_yields_new_frames() {
    let s = server();
    let mut cam = HttpCamera::new(cfg(format!("{}/stream", s.base))).unwrap();
    let a = cam.capture().unwrap();
    assert_eq!(cam.mode(), HttpMode::Mjpeg);
    let b = cam.capture().unwrap();
    assert!(b.seq > a.seq);
    assert_ne!(colour_of(&a.image), colour_of(&b.image));
    // Parts without Content-Length are found by their boundary.
    s.knobs.no_length.store(true, Ordering::SeqCst);
    thread::sleep(Duration::from_millis(100));
    for _ in 0..5 {
        assert_eq!(cam.capture().unwrap().image.width(), 48);
    }
    assert_eq!(s.knobs.requests.load(Ordering::SeqCst), 1, "one connection serves the whole stream");
}

#[test]
fn stalled_stream_goes_offline_with_a_clear_error_and_recovers() {
    let s = server();
    let mut c = cfg(format!("{}/stream", s.base));
    c.mode = HttpMode::Mjpeg;
    let mut cam = HttpCamera::new(c).unwrap();
    cam.capture().unwrap();
    s.knobs.stall.store(true, Ordering::SeqCst);
    // The first capture after the stall waits at most the timeout, then reports it.
    let t0 = Instant::now();
    let e = loop {
        match cam.capture() {
            Ok(_) if t0.elapsed() < Duration::from_secs(3) => continue,
            Ok(_) => panic!("frames kept coming from a stalled stream"),
            Err(e) => break e,
        }
    };
    assert!(matches!(e, CameraError::Timeout(400) | CameraError::Offline(_)), "{e:?}");
    let reason = eventually(Duration::from_secs(3), || match cam.status() {
        CameraStatus::Offline(r) => Some(r),
        CameraStatus::Online => None,
    })
    .expect("stall noticed");
    assert!(reason.contains("stall") || reason.contains("broke"), "{reason}");
    assert!(matches!(cam.capture(), Err(CameraError::Offline(_))));
    s.knobs.stall.store(false, Ordering::SeqCst);
    assert!(eventually(Duration::from_secs(5), || cam.capture().ok()).is_some());
    assert_eq!(cam.status(), CameraStatus::Online);
}

#[test]
fn camera_that_goes_away_is_offline_then_recovers() {
    let s = server();
    let mut cam = HttpCamera::new(cfg(format!("{}/still.jpg", s.base))).unwrap();
    cam.capture().unwrap();
    s.knobs.down.store(true, Ordering::SeqCst);
    let e = cam.capture().unwrap_err();
    assert!(e.to_string().contains("503"), "{e}");
    assert!(matches!(cam.status(), CameraStatus::Offline(_)));
    // While backing off, captures fail at once with the reason instead of hammering.
    let e = cam.capture().unwrap_err();
    assert!(e.to_string().contains("retrying") || e.to_string().contains("503"), "{e}");
    s.knobs.down.store(false, Ordering::SeqCst);
    assert!(eventually(Duration::from_secs(3), || cam.capture().ok()).is_some());
    assert_eq!(cam.status(), CameraStatus::Online);
}

#[test]
fn stream_that_goes_away_reconnects() {
    let s = server();
    let mut cam = HttpCamera::new(cfg(format!("{}/stream", s.base))).unwrap();
    cam.capture().unwrap();
    s.knobs.down.store(true, Ordering::SeqCst);
    assert!(
        eventually(Duration::from_secs(3), || matches!(cam.status(), CameraStatus::Offline(_)).then_some(())).is_some()
    );
    s.knobs.down.store(false, Ordering::SeqCst);
    assert!(eventually(Duration::from_secs(5), || cam.capture().ok()).is_some());
    assert!(s.knobs.requests.load(Ordering::SeqCst) >= 2);
}

#[test]
fn nothing_listening_fails_fast_with_a_reason() {
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut cam = HttpCamera::new(cfg(format!("http://127.0.0.1:{port}/still.jpg"))).unwrap();
    let e = cam.capture().unwrap_err();
    assert!(matches!(e, CameraError::Offline(_)), "{e:?}");
    assert!(e.to_string().contains("127.0.0.1"), "{e}");
}

#[test]
fn undecodable_and_hanging_answers_are_errors_not_hangs() {
    let s = server();
    let mut cam = HttpCamera::new(cfg(format!("{}/broken.jpg", s.base))).unwrap();
    assert!(matches!(cam.capture(), Err(CameraError::Decode(_))));
    let mut cam = HttpCamera::new(cfg(format!("{}/hang.jpg", s.base))).unwrap();
    let e = cam.capture().unwrap_err();
    assert!(matches!(e, CameraError::Offline(_)), "{e:?}");
    let mut cam = HttpCamera::new(cfg(format!("{}/missing.jpg", s.base))).unwrap();
    assert!(cam.capture().unwrap_err().to_string().contains("404"));
}

#[test]
fn config_table_parses_with_defaults_and_refuses_typos() {
    let c: HttpCameraConfig = toml::from_str("url = \"http://192.0.2.1/capture\"\nmode = \"still\"").unwrap();
    assert_eq!((c.mode, c.timeout_ms), (HttpMode::Still, 2000));
    assert!(toml::from_str::<HttpCameraConfig>("url = \"http://x/\"\ntimeout = 3").is_err());
    assert!(HttpCamera::new(HttpCameraConfig::new("ftp://x/y")).is_err());
}
