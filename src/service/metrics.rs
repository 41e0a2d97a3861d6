//! Counters and histograms the service keeps, rendered in the Prometheus text format
//! (`GET /metrics`). Hand-rolled: a handful of series do not justify a metrics stack.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Upper bounds of the latency buckets, seconds.
const BUCKETS: [f64; 14] = [0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

/// A cumulative histogram of durations in seconds.
#[derive(Debug, Clone, Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, s: f64) {
        for (c, b) in self.counts.iter_mut().zip(BUCKETS) {
            if s <= b {
                *c += 1;
            }
        }
        self.count += 1;
        self.sum += s;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (c, b) in self.counts.iter().zip(BUCKETS) {
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}", self.count);
        let braces = if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

/// The service's metrics.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    latency: Mutex<BTreeMap<(String, String), Histogram>>,
    control: Mutex<Histogram>,
    pb_update: Mutex<Histogram>,
    motion: Mutex<Histogram>,
    /// Looks that finished with a pose.
    pub looks_done: AtomicU64,
    /// Looks that failed after they were accepted.
    pub looks_failed: AtomicU64,
    /// Samples the collector handed to the brain.
    pub samples: AtomicU64,
    /// Samples the collector dropped (brain busy, no frame, VLM error).
    pub samples_dropped: AtomicU64,
}

/// Gauges read from the service when the metrics are rendered.
#[derive(Debug, Clone, Default)]
pub struct Gauges {
    pub arm_up: bool,
    pub camera_up: bool,
    pub arm_moving: bool,
    pub pb_buffer_len: usize,
    pub pb_updates: u64,
    pub model_loaded: bool,
    pub motion_queue: usize,
    pub ws_clients: usize,
    pub stream_clients: usize,
    pub live_samples: usize,
    pub live_bytes: u64,
    /// The visual memory: frames kept, the file's bytes, frames written and dropped
    /// (the writer behind) since the start.
    pub memory_frames: usize,
    pub memory_file_bytes: u64,
    pub memory_written: u64,
    pub memory_dropped: u64,
    /// Room familiarity (mean NLL of the PB buffer at the online p), the best trained
    /// p_k's, and the threshold above which the room counts as new.
    pub room_familiarity: Option<f64>,
    pub room_best_nll: Option<f64>,
    pub room_threshold: Option<f64>,
}

impl Metrics {
    /// Counts one HTTP request and its latency.
    pub fn request(&self, method: &str, route: &str, status: u16, seconds: f64) {
        *self.requests.lock().expect("metrics").entry((method.into(), route.into(), status)).or_default() += 1;
        self.latency.lock().expect("metrics").entry((method.into(), route.into())).or_default().observe(seconds);
    }
    /// Records the time of one view optimization.
    pub fn control(&self, seconds: f64) {
        self.control.lock().expect("metrics").observe(seconds);
    }
    /// Records the time of one PB update.
    pub fn pb_update(&self, seconds: f64) {
        self.pb_update.lock().expect("metrics").observe(seconds);
    }
    /// Records the time of one motion (move and settle).
    pub fn motion(&self, seconds: f64) {
        self.motion.lock().expect("metrics").observe(seconds);
    }

    /// The Prometheus text exposition of every series.
    pub fn render(&self, g: &Gauges) -> String {
        let mut out = String::new();
        out.push_str("# HELP gaze_http_requests_total HTTP requests by method, route and status.\n");
        out.push_str("# TYPE gaze_http_requests_total counter\n");
        for ((m, r, s), n) in self.requests.lock().expect("metrics").iter() {
            let _ = writeln!(out, "gaze_http_requests_total{{method=\"{m}\",route=\"{r}\",status=\"{s}\"}} {n}");
        }
        out.push_str("# HELP gaze_http_request_duration_seconds HTTP request latency by method and route.\n");
        out.push_str("# TYPE gaze_http_request_duration_seconds histogram\n");
        for ((m, r), h) in self.latency.lock().expect("metrics").iter() {
            h.render(&mut out, "gaze_http_request_duration_seconds", &format!("method=\"{m}\",route=\"{r}\""));
        }
        for (name, help, h) in [
            ("gaze_control_seconds", "Time the brain took to optimize a view.", &self.control),
            ("gaze_pb_update_seconds", "Time one online PB update took.", &self.pb_update),
            ("gaze_motion_seconds", "Time a motion took to reach its target and settle.", &self.motion),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
            h.lock().expect("metrics").render(&mut out, name, "");
        }
        let counters = [
            ("gaze_looks_total", "Looks that finished with a pose.", self.looks_done.load(Ordering::Relaxed)),
            ("gaze_looks_failed_total", "Looks that failed.", self.looks_failed.load(Ordering::Relaxed)),
            ("gaze_samples_total", "Samples the collector handed to the brain.", self.samples.load(Ordering::Relaxed)),
            (
                "gaze_samples_dropped_total",
                "Samples the collector dropped.",
                self.samples_dropped.load(Ordering::Relaxed),
            ),
            ("gaze_pb_updates_total", "Online PB updates since the last reset.", g.pb_updates),
            ("gaze_memory_written_total", "Frames the visual memory wrote.", g.memory_written),
            ("gaze_memory_dropped_total", "Frames the visual memory dropped (its writer behind).", g.memory_dropped),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
        let gauges = [
            ("gaze_arm_up", "Whether the arm is online.", u64::from(g.arm_up)),
            ("gaze_camera_up", "Whether the camera is online.", u64::from(g.camera_up)),
            ("gaze_arm_moving", "Whether the arm is moving.", u64::from(g.arm_moving)),
            ("gaze_model_loaded", "Whether an SPNPB model is active.", u64::from(g.model_loaded)),
            ("gaze_pb_buffer_samples", "Samples in the PB updater's buffer.", g.pb_buffer_len as u64),
            ("gaze_motion_queue", "Motion requests waiting.", g.motion_queue as u64),
            ("gaze_ws_clients", "Connected WebSocket clients.", g.ws_clients as u64),
            ("gaze_stream_clients", "Connected MJPEG stream clients.", g.stream_clients as u64),
            ("gaze_live_samples", "Samples of normal use kept in the live store.", g.live_samples as u64),
            ("gaze_live_bytes", "Bytes the live store's trials take.", g.live_bytes),
            ("gaze_memory_frames", "Frames the visual memory holds.", g.memory_frames as u64),
            ("gaze_memory_file_bytes", "Bytes of the visual memory's database on disk.", g.memory_file_bytes),
        ];
        for (name, help, v) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
        let floats = [
            ("gaze_room_familiarity", "Mean NLL of the PB buffer at the online p.", g.room_familiarity),
            ("gaze_room_best_trained_nll", "Mean NLL of the PB buffer at the best trained p_k.", g.room_best_nll),
            ("gaze_room_novel_threshold", "Mean NLL above which the room counts as new.", g.room_threshold),
        ];
        for (name, help, v) in floats {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
            }
        }
        out
    }
}
