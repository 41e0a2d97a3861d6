//! V4L2 webcams (`/dev/videoN`), MJPEG or YUYV, size and frame rate from `[camera.v4l]`.
//!
//! The device code needs the `v4l` cargo feature (the `v4l` crate generates its kernel
//! bindings with bindgen, which needs libclang at build time: `apt-get install
//! libclang-dev`). The configuration and the pixel conversions build without it, so a
//! config naming a webcam always parses, and a build without the feature says how to get it.
//!
//! A capture thread owns the device and leaves the newest frame for `capture`; when the
//! device is missing, unplugged or stops delivering, the camera is offline with the reason,
//! and the thread reopens it with backoff.

use std::borrow::Cow;
#[cfg(feature = "v4l")]
use std::sync::Arc;
#[cfg(feature = "v4l")]
use std::time::Duration;

use image::RgbImage;
use serde::{Deserialize, Serialize};

#[cfg(feature = "v4l")]
use super::http::FrameSlot;
use super::http::RetryConfig;
use super::CameraError;
#[cfg(feature = "v4l")]
use super::{CameraStatus, Frame};

/// Pixel format to ask the webcam for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum V4lFormat {
    /// MJPEG if the webcam offers it at the size asked (less USB bandwidth), else YUYV.
    #[default]
    Auto,
    Mjpeg,
    Yuyv,
}

/// The `[camera.v4l]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct V4lConfig {
    /// Device node; `/dev/v4l/by-id/…` names survive replugging into another port.
    pub device: String,
    pub width: u32,
    pub height: u32,
    /// Frames per second to ask for (the webcam may pick the nearest it supports).
    pub fps: u32,
    pub format: V4lFormat,
    /// Longest wait for a frame, ms; a device silent this long is reopened.
    pub timeout_ms: u64,
    pub retry: RetryConfig,
}

impl Default for V4lConfig {
    fn default() -> Self {
        V4lConfig {
            device: "/dev/video0".into(),
            width: 640,
            height: 480,
            fps: 30,
            format: V4lFormat::Auto,
            timeout_ms: 2_000,
            retry: RetryConfig::default(),
        }
    }
}

impl V4lConfig {
    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.device.is_empty() {
            return Err("camera.v4l.device must name a device such as /dev/video0".into());
        }
        if self.width == 0
            || self.height == 0
            || self.width > 8192
            || self.height > 8192
            || !self.width.is_multiple_of(2)
        {
            return Err(format!(
                "camera.v4l size {}×{} must be even in width and within 2–8192 pixels",
                self.width, self.height
            ));
        }
        if !(1..=240).contains(&self.fps) {
            return Err(format!("camera.v4l.fps = {} must be within 1–240", self.fps));
        }
        if self.timeout_ms == 0 || self.timeout_ms > 60_000 {
            return Err(format!("camera.v4l.timeout_ms = {} must be within 1–60000", self.timeout_ms));
        }
        self.retry.validate("camera.v4l")
    }
}

/// Converts packed YUYV 4:2:2 (Y0 U Y1 V per two pixels, BT.601 limited range, as UVC
/// webcams send it) to RGB. `stride` is the bytes per row (≥ 2 × width; drivers may pad).
pub fn yuyv_to_rgb(data: &[u8], width: u32, height: u32, stride: usize) -> Result<RgbImage, CameraError> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || w % 2 != 0 {
        return Err(CameraError::Decode(format!("YUYV needs an even, non-zero width; got {width}×{height}")));
    }
    if stride < 2 * w {
        return Err(CameraError::Decode(format!("YUYV stride {stride} is less than 2 × width {w}")));
    }
    let needed = stride * (h - 1) + 2 * w;
    if data.len() < needed {
        return Err(CameraError::Decode(format!(
            "YUYV frame of {} bytes is short of the {needed} a {width}×{height} frame needs",
            data.len()
        )));
    }
    let mut out = vec![0u8; w * h * 3];
    for (y, row_out) in out.chunks_exact_mut(w * 3).enumerate() {
        let row = &data[y * stride..y * stride + 2 * w];
        for (quad, px) in row.chunks_exact(4).zip(row_out.chunks_exact_mut(6)) {
            let (u, v) = (quad[1] as i32 - 128, quad[3] as i32 - 128);
            write_rgb(&mut px[..3], quad[0], u, v);
            write_rgb(&mut px[3..], quad[2], u, v);
        }
    }
    RgbImage::from_raw(width, height, out).ok_or_else(|| CameraError::Decode("YUYV buffer size".into()))
}

/// BT.601 limited-range YCbCr to RGB in 8.8 fixed point.
fn write_rgb(px: &mut [u8], y: u8, u: i32, v: i32) {
    let c = 298 * (y as i32 - 16);
    px[0] = ((c + 409 * v + 128) >> 8).clamp(0, 255) as u8;
    px[1] = ((c - 100 * u - 208 * v + 128) >> 8).clamp(0, 255) as u8;
    px[2] = ((c + 516 * u + 128) >> 8).clamp(0, 255) as u8;
}

/// Many webcams send MJPEG frames without Huffman tables (the MJPEG convention is that
/// the standard ones apply). Marks such a frame with the `AVI1` APP0 segment, which tells
/// the JPEG decoder to use the standard tables; frames that carry tables pass unchanged.
pub fn mjpeg_with_default_tables(jpeg: &[u8]) -> Cow<'_, [u8]> {
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 || has_huffman_tables(jpeg) {
        return Cow::Borrowed(jpeg);
    }
    let mut out = Vec::with_capacity(jpeg.len() + 10);
    out.extend_from_slice(&jpeg[..2]);
    out.extend_from_slice(&[0xFF, 0xE0, 0x00, 0x08, b'A', b'V', b'I', b'1', 0x00, 0x00]);
    out.extend_from_slice(&jpeg[2..]);
    Cow::Owned(out)
}

/// Whether a DHT segment comes before the first scan.
fn has_huffman_tables(jpeg: &[u8]) -> bool {
    let mut i = 2;
    while i + 4 <= jpeg.len() {
        if jpeg[i] != 0xFF {
            return false;
        }
        let marker = jpeg[i + 1];
        match marker {
            0xC4 => return true,
            0xDA | 0xD9 => return false,
            // Fill bytes and markers without a length.
            0xFF => i += 1,
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
                i += 2 + len;
            }
        }
    }
    false
}

/// Decodes one MJPEG frame into RGB.
pub fn mjpeg_to_rgb(jpeg: &[u8]) -> Result<RgbImage, CameraError> {
    super::http::decode_image(&mjpeg_with_default_tables(jpeg))
}

/// A V4L2 webcam. Without the `v4l` feature, [`V4lCamera::new`] explains how to build it in.
pub struct V4lCamera {
    #[cfg(feature = "v4l")]
    cfg: V4lConfig,
    #[cfg(feature = "v4l")]
    slot: Arc<FrameSlot>,
    #[cfg(feature = "v4l")]
    last_seq: u64,
    #[cfg(not(feature = "v4l"))]
    _never: std::convert::Infallible,
}

#[cfg(not(feature = "v4l"))]
impl V4lCamera {
    /// Always fails in this build: webcam support needs the `v4l` feature.
    pub fn new(cfg: V4lConfig) -> Result<V4lCamera, CameraError> {
        cfg.validate().map_err(CameraError::Offline)?;
        Err(CameraError::Offline(format!(
            "this gaze was built without webcam support, so {} cannot be used: install libclang-dev, \
             then rebuild with `cargo build --release --features v4l`",
            cfg.device
        )))
    }
}

// Without the feature no V4lCamera can exist (`new` always fails), so this is never called.
#[cfg(not(feature = "v4l"))]
impl super::Camera for V4lCamera {
    fn name(&self) -> String {
        match self._never {}
    }
    fn capture(&mut self) -> Result<super::Frame, CameraError> {
        match self._never {}
    }
    fn status(&self) -> super::CameraStatus {
        match self._never {}
    }
}

#[cfg(feature = "v4l")]
impl V4lCamera {
    /// Validates `cfg` and starts the capture thread; the camera is offline until the
    /// first frame arrives.
    pub fn new(cfg: V4lConfig) -> Result<V4lCamera, CameraError> {
        cfg.validate().map_err(CameraError::Offline)?;
        let slot = FrameSlot::new(CameraStatus::Offline(format!("opening {}", cfg.device)));
        let (c, s) = (cfg.clone(), slot.clone());
        std::thread::Builder::new()
            .name("camera-v4l".into())
            .spawn(move || device::capture_loop(c, s))
            .map_err(|e| CameraError::Offline(format!("cannot start the camera thread: {e}")))?;
        Ok(V4lCamera { cfg, slot, last_seq: 0 })
    }
}

#[cfg(feature = "v4l")]
impl Drop for V4lCamera {
    fn drop(&mut self) {
        self.slot.stop.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

#[cfg(feature = "v4l")]
impl super::Camera for V4lCamera {
    fn name(&self) -> String {
        format!("v4l {}", self.cfg.device)
    }
    fn capture(&mut self) -> Result<Frame, CameraError> {
        let f = self.slot.next_after(self.last_seq, Duration::from_millis(self.cfg.timeout_ms))?;
        self.last_seq = f.seq;
        Ok(f)
    }
    fn status(&self) -> CameraStatus {
        self.slot.status()
    }
}

#[cfg(feature = "v4l")]
mod device {
    use std::io;
    use std::sync::Arc;
    use std::time::Duration;

    use v4l::buffer::Type;
    use v4l::io::traits::CaptureStream;
    use v4l::prelude::*;
    use v4l::video::Capture;
    use v4l::{Format, FourCC, Fraction};

    use super::{mjpeg_to_rgb, yuyv_to_rgb, V4lConfig, V4lFormat};
    use crate::camera::http::{Backoff, FrameSlot};

    const MJPG: &[u8; 4] = b"MJPG";
    const YUYV: &[u8; 4] = b"YUYV";

    pub(super) fn capture_loop(cfg: V4lConfig, slot: Arc<FrameSlot>) {
        let mut backoff = Backoff::new(&cfg.retry);
        while !slot.stop.load(std::sync::atomic::Ordering::SeqCst) {
            let why = match stream(&cfg, &slot, &mut backoff) {
                Ok(()) => return,
                Err(e) if e.kind() == io::ErrorKind::NotFound => {
                    format!("{} does not exist: is the webcam plugged in? (`ls /dev/video*`)", cfg.device)
                }
                Err(e) if e.kind() == io::ErrorKind::PermissionDenied => {
                    format!("no permission to open {}: add your user to the `video` group", cfg.device)
                }
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                    format!("{} delivered no frame for {} ms", cfg.device, cfg.timeout_ms)
                }
                Err(e) => format!("{}: {e}", cfg.device),
            };
            slot.offline(why);
            if !slot.pause(backoff.next()) {
                return;
            }
        }
    }

    /// Opens, configures and streams until an error or a stop request (`Ok`).
    fn stream(cfg: &V4lConfig, slot: &FrameSlot, backoff: &mut Backoff) -> io::Result<()> {
        let dev = Device::with_path(&cfg.device)?;
        let fmt = configure(&dev, cfg)?;
        let mut params = dev.params()?;
        params.interval = Fraction::new(1, cfg.fps);
        if let Err(e) = dev.set_params(&params) {
            tracing::debug!("{}: cannot set {} fps: {e}", cfg.device, cfg.fps);
        }
        let mut stream = MmapStream::with_buffers(&dev, Type::VideoCapture, 4)?;
        stream.set_timeout(Duration::from_millis(cfg.timeout_ms));
        tracing::info!("{}: {}×{} {} at up to {} fps", cfg.device, fmt.width, fmt.height, fmt.fourcc, cfg.fps);
        loop {
            if slot.stop.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(());
            }
            let (buf, meta) = stream.next()?;
            let data = &buf[..(meta.bytesused as usize).min(buf.len())];
            let img = if fmt.fourcc == FourCC::new(MJPG) {
                mjpeg_to_rgb(data)
            } else {
                yuyv_to_rgb(data, fmt.width, fmt.height, fmt.stride as usize)
            };
            match img {
                Ok(img) => {
                    backoff.reset();
                    slot.publish(img);
                }
                // A corrupt frame (USB hiccup) is skipped; a dead device errors in `next`.
                Err(e) => tracing::debug!("{}: skipped a frame: {e}", cfg.device),
            }
        }
    }

    fn configure(dev: &Device, cfg: &V4lConfig) -> io::Result<Format> {
        let wanted: &[&[u8; 4]] = match cfg.format {
            V4lFormat::Auto => &[MJPG, YUYV],
            V4lFormat::Mjpeg => &[MJPG],
            V4lFormat::Yuyv => &[YUYV],
        };
        for code in wanted {
            let mut fmt = dev.format()?;
            fmt.width = cfg.width;
            fmt.height = cfg.height;
            fmt.fourcc = FourCC::new(code);
            let got = dev.set_format(&fmt)?;
            if got.fourcc == fmt.fourcc {
                if (got.width, got.height) != (cfg.width, cfg.height) {
                    tracing::warn!(
                        "{}: asked for {}×{}, the webcam gives {}×{}",
                        cfg.device,
                        cfg.width,
                        cfg.height,
                        got.width,
                        got.height
                    );
                }
                return Ok(got);
            }
        }
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            format!("the webcam offers neither of the formats asked for ({:?}); try format = \"auto\"", cfg.format),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_primaries_and_greys() {
        // Black, white, and BT.601 red / green / blue, two pixels each.
        let cases: [([u8; 4], [u8; 3]); 5] = [
            ([16, 128, 16, 128], [0, 0, 0]),
            ([235, 128, 235, 128], [255, 255, 255]),
            ([81, 90, 81, 240], [255, 0, 0]),
            ([145, 54, 145, 34], [0, 255, 0]),
            ([41, 240, 41, 110], [0, 0, 255]),
        ];
        for (yuyv, rgb) in cases {
            let img = yuyv_to_rgb(&yuyv, 2, 1, 4).unwrap();
            for px in img.pixels() {
                for k in 0..3 {
                    assert!((px.0[k] as i32 - rgb[k] as i32).abs() <= 2, "{yuyv:?} → {:?}, want {rgb:?}", px.0);
                }
            }
        }
    }

    #[test]
    fn yuyv_uses_each_pixels_own_luma_and_honours_stride() {
        // 2×2 with 2 bytes of padding per row; left pixels dark, right bright.
        let data = [16, 128, 235, 128, 0, 0, 235, 128, 16, 128, 9, 9];
        let img = yuyv_to_rgb(&data, 2, 2, 6).unwrap();
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(0, 1).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(1, 1).0, [0, 0, 0]);
    }

    #[test]
    fn yuyv_size_errors_are_reported() {
        assert!(yuyv_to_rgb(&[0; 8], 2, 2, 4).is_ok());
        assert!(matches!(yuyv_to_rgb(&[0; 7], 2, 2, 4), Err(CameraError::Decode(_))));
        assert!(yuyv_to_rgb(&[0; 8], 3, 1, 6).is_err());
        assert!(yuyv_to_rgb(&[0; 8], 2, 1, 2).is_err());
    }

    fn test_jpeg() -> Vec<u8> {
        let img = RgbImage::from_fn(32, 16, |x, y| image::Rgb([(x * 8) as u8, (y * 16) as u8, 128]));
        let mut out = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb8(img).write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    /// Removes every DHT segment, as webcams that rely on the standard tables send frames.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut i = 2;
        while jpeg[i + 1] != 0xDA {
            let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
            if jpeg[i + 1] != 0xC4 {
                out.extend_from_slice(&jpeg[i..i + 2 + len]);
            }
            i += 2 + len;
        }
        out.extend_from_slice(&jpeg[i..]);
        out
    }

    #[test]
    fn mjpeg_frames_without_huffman_tables_decode() {
        let full = test_jpeg();
        let reference = mjpeg_to_rgb(&full).unwrap();
        assert!(matches!(mjpeg_with_default_tables(&full), Cow::Borrowed(_)));
        let bare = strip_dht(&full);
        assert!(bare.len() < full.len() && !has_huffman_tables(&bare));
        assert!(crate::camera::http::decode_image(&bare).is_err(), "premise: a plain decoder refuses it");
        let img = mjpeg_to_rgb(&bare).unwrap();
        assert_eq!(img, reference, "image's encoder uses the standard tables");
    }

    #[test]
    fn v4l_config_parses_and_checks() {
        let c: V4lConfig = toml::from_str("device = \"/dev/video2\"\nformat = \"yuyv\"\nfps = 15").unwrap();
        assert_eq!((c.width, c.format), (640, V4lFormat::Yuyv));
        c.validate().unwrap();
        assert!(toml::from_str::<V4lConfig>("devcie = \"/dev/video0\"").is_err());
        let c: V4lConfig = toml::from_str("width = 641").unwrap();
        assert!(c.validate().is_err());
    }

    #[cfg(not(feature = "v4l"))]
    #[test]
    fn without_the_feature_the_error_says_how_to_get_it() {
        let e = V4lCamera::new(V4lConfig::default()).err().expect("no webcam support in this build");
        assert!(e.to_string().contains("--features v4l"), "{e}");
    }
}
