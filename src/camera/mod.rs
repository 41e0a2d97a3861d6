//! Cameras: one trait for the webcam, HTTP cameras and the simulated camera.

pub mod http;
pub mod v4l;

use std::sync::Arc;

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Errors a camera reports.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    #[error("camera is offline: {0}")]
    Offline(String),
    #[error("camera gave no frame within {0} ms")]
    Timeout(u64),
    #[error("camera sent a frame that could not be decoded: {0}")]
    Decode(String),
}

/// Whether the camera can be used now.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "state", content = "detail")]
pub enum CameraStatus {
    Online,
    Offline(String),
}

/// What the simulator knows about a frame it rendered: which object each pixel shows and
/// the scene-wide conditions. Only the simulator's oracle vision-language model reads it;
/// the learner and the controller never see it.
#[derive(Debug, Clone)]
pub struct SimView {
    pub width: u32,
    pub height: u32,
    /// Per pixel, row-major: 0 = background, k + 1 = `objects[k]`.
    pub ids: Vec<u16>,
    /// Canonical names of the objects the ids refer to.
    pub objects: Arc<Vec<String>>,
    /// Light level of the scene (1 = bright daylight).
    pub light: f32,
    /// Whether a person is in the scene.
    pub person: bool,
    /// Distance (mm) from each object present to the camera's actual line of sight when
    /// the frame was rendered: the ground truth experiments judge a view by.
    pub sight_mm: Vec<(String, f64)>,
}

impl SimView {
    /// Share of the image each object covers (objects with none are left out).
    pub fn shares(&self) -> Vec<(String, f32)> {
        let mut counts = vec![0u32; self.objects.len() + 1];
        for &id in &self.ids {
            counts[id as usize] += 1;
        }
        let n = self.ids.len().max(1) as f32;
        self.objects
            .iter()
            .enumerate()
            .filter(|(k, _)| counts[k + 1] > 0)
            .map(|(k, name)| (name.clone(), counts[k + 1] as f32 / n))
            .collect()
    }
}

/// One camera frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: Arc<RgbImage>,
    /// Capture time, seconds since the Unix epoch (or since the simulation's start).
    pub timestamp: f64,
    /// Increasing frame counter of the camera that took it.
    pub seq: u64,
    /// Present only for simulated frames.
    pub sim: Option<Arc<SimView>>,
}

/// One camera backend. `capture` blocks until a frame is ready (bounded by the
/// backend's timeout); the camera task runs it off the async runtime.
pub trait Camera: Send {
    fn name(&self) -> String;
    fn capture(&mut self) -> Result<Frame, CameraError>;
    fn status(&self) -> CameraStatus;
}

/// Which camera the daemon uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CameraKind {
    /// The simulated camera (needs `arm.kind = "sim"`).
    #[default]
    Sim,
    /// A V4L2 webcam (`[camera.v4l]`; build with `--features v4l`).
    V4l,
    /// A still-image or MJPEG URL (`[camera.http]`).
    Http,
}

/// `[camera]`: the camera backend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub kind: CameraKind,
    pub v4l: v4l::V4lConfig,
    pub http: Option<http::HttpCameraConfig>,
    /// The real camera's horizontal field of view, degrees, if known: the control page
    /// turns a tap on the picture into angles with it (the simulator's camera uses
    /// `[sim.camera] hfov_deg`).
    pub hfov_deg: Option<f64>,
}

impl CameraConfig {
    /// The field of view, checked: within (5°, 150°) when given.
    pub fn validate(&self) -> Result<(), String> {
        match self.hfov_deg {
            Some(h) if !(h > 5.0 && h < 150.0) => Err(format!("camera.hfov_deg {h} must be within (5, 150)")),
            _ => Ok(()),
        }
    }
}
