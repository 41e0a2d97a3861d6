//! The camera task: one dedicated thread owns the `Box<dyn Camera>`, captures at a steady
//! rate and publishes the latest frame on a `watch`. A frame is encoded to JPEG when it is
//! first asked for, once (snapshots, the MJPEG stream and MQTT share it): frames nobody
//! looks at — most of them, on a daemon that nobody watches, and in the evaluations — cost
//! no encoding. With [`Timing::Virtual`] it is a task of the
//! service's runtime instead (see `timing`).
//!
//! Privacy mode: while the `covered` flag is up the camera is not read and the privacy
//! frame is published instead. [`CameraHandle::cover`] replaces a real latest frame at
//! once (the privacy switch calls it right after raising the flag), and a capture that was
//! under way when the flag went up is dropped, not published: once `cover` returned, no
//! reader of the `watch` (snapshots, the stream, MQTT) gets a camera frame until the flag
//! is down again.

use std::io::Cursor;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock, Weak};
use std::time::Duration;

use tokio::time::Instant;

use axum::body::Bytes;
use image::codecs::jpeg::JpegEncoder;
use tokio::sync::watch;

use crate::camera::{Camera, CameraStatus, Frame};
use crate::service::actors::arm::ActorRun;
use crate::service::events::{Event, Events};
use crate::service::timing::Timing;

/// A captured frame and its JPEG (encoded on the first [`Captured::jpeg`]).
#[derive(Debug, Clone)]
pub struct Captured {
    pub frame: Frame,
    jpeg: OnceLock<Bytes>,
    quality: u8,
    /// When the capture began (a frame counts as taken after a motion only if its capture
    /// began after the motion settled).
    pub requested: Instant,
    /// The privacy frame, not the camera's (privacy mode): nothing may learn from it.
    pub private: bool,
}

/// What the camera task publishes.
#[derive(Debug, Clone)]
pub struct CameraState {
    pub latest: Option<Arc<Captured>>,
    pub status: CameraStatus,
    pub name: String,
}

/// Errors waiting for a frame.
#[derive(Debug, Clone, thiserror::Error)]
pub enum CaptureError {
    #[error("camera is offline: {0}")]
    Offline(String),
    #[error("camera gave no fresh frame within {0:.1} s")]
    Timeout(f64),
}

/// Cheap, cloneable handle to the camera task.
#[derive(Clone)]
pub struct CameraHandle {
    state: watch::Receiver<CameraState>,
    /// The task's sender (weak: the receivers see the channel close when the task ends).
    tx: Weak<watch::Sender<CameraState>>,
    stop: Arc<AtomicBool>,
    covered: Arc<AtomicBool>,
    private: PrivacyFrame,
}

/// The privacy frame and its JPEG, made once per frame size and shared by the task and the
/// handle.
#[derive(Clone)]
struct PrivacyFrame {
    cached: Arc<Mutex<Option<(Frame, Bytes)>>>,
    quality: u8,
}

impl PrivacyFrame {
    fn new(quality: u8) -> PrivacyFrame {
        PrivacyFrame { cached: Arc::default(), quality }
    }

    /// The privacy frame as a capture: as large as `like` (the last frame), else 640×480.
    fn capture(&self, like: Option<&Captured>, seq: u64, requested: Instant) -> Captured {
        let (w, h) = like.map_or((640, 480), |c| c.frame.image.dimensions());
        let mut cached = self.cached.lock().expect("privacy frame");
        // `privacy_image` is at least 16×16.
        if cached.as_ref().is_none_or(|(f, _)| f.image.dimensions() != (w.max(16), h.max(16))) {
            let img = crate::service::views::privacy_image(w, h);
            let jpeg = encode_jpeg(&img, self.quality).unwrap_or_default();
            *cached = Some((Frame { image: Arc::new(img), timestamp: 0.0, seq: 0, sim: None }, jpeg));
        }
        let (frame, jpeg) = cached.as_ref().expect("made above");
        let frame = Frame { timestamp: crate::service::jobs::unix_now(), seq, ..frame.clone() };
        Captured { frame, jpeg: OnceLock::from(jpeg.clone()), quality: self.quality, requested, private: true }
    }
}

impl Captured {
    /// A camera frame, not yet encoded.
    fn new(frame: Frame, quality: u8, requested: Instant) -> Captured {
        Captured { frame, jpeg: OnceLock::new(), quality, requested, private: false }
    }

    /// The frame as JPEG, encoded on the first call (later calls and other readers share
    /// it). An image the encoder refuses (over 65,535 pixels a side) gives no bytes.
    pub fn jpeg(&self) -> Bytes {
        self.jpeg
            .get_or_init(|| {
                encode_jpeg(&self.frame.image, self.quality).unwrap_or_else(|e| {
                    tracing::warn!("camera: encoding JPEG: {e}");
                    Bytes::new()
                })
            })
            .clone()
    }
}

/// Encodes an RGB image as JPEG.
pub fn encode_jpeg(img: &image::RgbImage, quality: u8) -> Result<Bytes, image::ImageError> {
    let mut buf = Cursor::new(Vec::with_capacity(32 * 1024));
    JpegEncoder::new_with_quality(&mut buf, quality).encode_image(img)?;
    Ok(Bytes::from(buf.into_inner()))
}

impl CameraHandle {
    /// Starts the camera loop (a thread of its own, or a task for virtual timing),
    /// capturing at `fps`.
    pub fn spawn(
        camera: Box<dyn Camera>,
        fps: f64,
        quality: u8,
        covered: Arc<AtomicBool>,
        events: Events,
        timing: Timing,
    ) -> (CameraHandle, ActorRun) {
        let (tx, state) = watch::channel(CameraState { latest: None, status: camera.status(), name: camera.name() });
        let tx = Arc::new(tx);
        let stop = Arc::new(AtomicBool::new(false));
        let private = PrivacyFrame::new(quality);
        let handle =
            CameraHandle { state, tx: Arc::downgrade(&tx), stop: stop.clone(), covered: covered.clone(), private };
        let task = Task { covered, tx, events, stop, private: handle.private.clone() };
        let period = Duration::from_secs_f64(1.0 / fps);
        let run = ActorRun::start("camera", timing, move || run(camera, period, task));
        (handle, run)
    }

    /// Privacy mode just went on (the `covered` flag is up): a camera frame still held as
    /// the latest is replaced by the privacy frame now, not at the next capture.
    pub fn cover(&self) {
        let Some(tx) = self.tx.upgrade() else { return };
        tx.send_if_modified(|s| {
            if !self.covered.load(Ordering::SeqCst) || s.latest.as_ref().is_none_or(|c| c.private) {
                return false;
            }
            let seq = s.latest.as_ref().map_or(0, |c| c.frame.seq);
            s.latest = Some(Arc::new(self.private.capture(s.latest.as_deref(), seq, Instant::now())));
            true
        });
    }

    /// The privacy frame's JPEG, as large as the camera's frames (what MQTT's image
    /// topics show while privacy mode is on).
    pub fn privacy_jpeg(&self) -> Bytes {
        let latest = self.latest();
        self.private.capture(latest.as_deref(), 0, Instant::now()).jpeg()
    }

    /// The latest frame, if any.
    pub fn latest(&self) -> Option<Arc<Captured>> {
        self.state.borrow().latest.clone()
    }

    /// Status and name.
    pub fn status(&self) -> (CameraStatus, String) {
        let s = self.state.borrow();
        (s.status.clone(), s.name.clone())
    }

    /// Subscribes to new frames.
    pub fn watch(&self) -> watch::Receiver<CameraState> {
        self.state.clone()
    }

    /// Waits for a frame whose capture began at or after `after`.
    pub async fn frame_after(&self, after: Instant, timeout: Duration) -> Result<Arc<Captured>, CaptureError> {
        let mut rx = self.state.clone();
        let r = tokio::time::timeout(
            timeout,
            rx.wait_for(|s| {
                matches!(s.status, CameraStatus::Offline(_)) || s.latest.as_ref().is_some_and(|c| c.requested >= after)
            }),
        )
        .await
        .map_err(|_| CaptureError::Timeout(timeout.as_secs_f64()))?
        .map_err(|_| CaptureError::Offline("the camera task has stopped".into()))?;
        match (&r.status, &r.latest) {
            (CameraStatus::Offline(d), _) => Err(CaptureError::Offline(d.clone())),
            (_, Some(c)) => Ok(c.clone()),
            (_, None) => Err(CaptureError::Offline("no frame".into())),
        }
    }

    /// Ends the camera thread after its current capture.
    pub fn shutdown(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// What the camera loop owns besides the camera.
struct Task {
    covered: Arc<AtomicBool>,
    tx: Arc<watch::Sender<CameraState>>,
    events: Events,
    stop: Arc<AtomicBool>,
    private: PrivacyFrame,
}

async fn run(mut camera: Box<dyn Camera>, period: Duration, task: Task) {
    let Task { covered, tx, events, stop, private } = task;
    let quality = private.quality;
    let mut online = matches!(camera.status(), CameraStatus::Online);
    let mut seq = 0;
    while !stop.load(Ordering::SeqCst) {
        let requested = Instant::now();
        seq += 1;
        let result = if covered.load(Ordering::SeqCst) {
            // Privacy mode: the camera is not read at all; everyone gets the privacy frame.
            Ok(private.capture(tx.borrow().latest.as_deref(), seq, requested))
        } else {
            camera.capture().map_err(|e| e.to_string()).map(|frame| Captured::new(frame, quality, requested))
        };
        match result {
            Ok(c) => {
                if !online {
                    events.send(Event::CameraOnline);
                    online = true;
                }
                tx.send_modify(|s| {
                    // A capture under way when privacy mode went on is not published (the
                    // flag is read under the channel's lock, as `cover` does).
                    let c = if !c.private && covered.load(Ordering::SeqCst) {
                        private.capture(Some(&c), seq, requested)
                    } else {
                        c
                    };
                    s.latest = Some(Arc::new(c));
                    s.status = CameraStatus::Online;
                });
            }
            Err(detail) => {
                if online {
                    tracing::warn!("camera: {detail}");
                    events.send(Event::CameraOffline { detail: detail.clone() });
                    online = false;
                }
                tx.send_modify(|s| s.status = CameraStatus::Offline(detail));
            }
        }
        // A failing camera is retried once a second rather than at full rate.
        let pause = if online { period } else { period.max(Duration::from_secs(1)) };
        tokio::time::sleep_until(requested + pause).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    /// A camera whose every capture waits until the test lets it finish (a bright frame).
    struct Gated {
        capturing: mpsc::Sender<()>,
        finish: mpsc::Receiver<()>,
        seq: u64,
    }

    impl Camera for Gated {
        fn name(&self) -> String {
            "gated".into()
        }
        fn capture(&mut self) -> Result<Frame, crate::camera::CameraError> {
            let _ = self.capturing.send(());
            self.finish.recv().map_err(|_| crate::camera::CameraError::Offline("the test ended".into()))?;
            self.seq += 1;
            let image = image::RgbImage::from_pixel(32, 24, image::Rgb([250, 250, 250]));
            Ok(Frame { image: Arc::new(image), timestamp: 0.0, seq: self.seq, sim: None })
        }
        fn status(&self) -> CameraStatus {
            CameraStatus::Online
        }
    }

    /// Once privacy mode's flag is up and `cover` returned, no reader sees a camera frame:
    /// the latest one is replaced at once, and a capture that was under way is dropped.
    #[tokio::test]
    async fn no_camera_frame_is_shown_once_covered() {
        let ((capturing, started), (finish, gate)) = (mpsc::channel(), mpsc::channel());
        let covered = Arc::new(AtomicBool::new(false));
        let camera = Box::new(Gated { capturing, finish: gate, seq: 0 });
        let (cam, run) = CameraHandle::spawn(camera, 100.0, 80, covered.clone(), Events::new(), Timing::Real);
        let mut rx = cam.watch();
        started.recv().unwrap();
        finish.send(()).unwrap();
        rx.wait_for(|s| s.latest.is_some()).await.unwrap();
        assert!(!cam.latest().unwrap().private, "a camera frame first");
        // The next capture is under way as privacy mode goes on.
        started.recv().unwrap();
        covered.store(true, Ordering::SeqCst);
        cam.cover();
        let now = cam.latest().unwrap();
        assert!(now.private && now.frame.image.dimensions() == (32, 24), "covered at once, as large as the camera's");
        assert_eq!(cam.privacy_jpeg(), now.jpeg());
        rx.borrow_and_update();
        finish.send(()).unwrap();
        for _ in 0..3 {
            rx.changed().await.unwrap();
            assert!(rx.borrow_and_update().latest.as_ref().unwrap().private, "a camera frame after the cover");
        }
        // Uncovered: camera frames again.
        covered.store(false, Ordering::SeqCst);
        started.recv().unwrap();
        finish.send(()).unwrap();
        rx.wait_for(|s| s.latest.as_ref().is_some_and(|c| !c.private)).await.unwrap();
        cam.shutdown();
        drop(finish);
        assert!(run.join().await);
    }
}
