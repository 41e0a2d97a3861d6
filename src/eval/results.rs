//! What `gaze eval` produces: its settings, the report written as `results.json`, and the
//! names of the reference runs. `run` fills them in, `report` and `plot` read them.

use std::collections::BTreeMap;

use serde::Serialize;

use super::experiment::Experiment;
use crate::config::Config;
use crate::spnpb::{ControlConfig, HeldOut, PbConfig, TrainConfig};

/// Name of the chance reference: uniformly random joint targets.
pub const RANDOM: &str = "random u";
/// Name of the kinematic reference: rigid-arm aiming that knows the object's position.
pub const RIGID_IK: &str = "rigid IK";
/// Name of the diagnostic run of PB+ST with the state's trained p_k (trained states only).
pub const TRAINED_PK: &str = "PB+ST at trained p_k";
/// Prefix of the PB+ST trained the daemon's way ([`EvalSettings::fix`]): "PB+ST/" and the
/// loss's label, e.g. "PB+ST/faithful".
pub const FIX_PREFIX: &str = "PB+ST/";

/// How one run is sized. [`EvalSettings::full`] is the paper's; [`EvalSettings::quick`]
/// is the reduced run for CI.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSettings {
    pub quick: bool,
    pub seed: u64,
    /// Seconds of random motion per training trial (paper: 100 at 10 Hz).
    pub trial_s: f64,
    /// Seconds of fresh random motion for each online update.
    pub online_s: f64,
    /// Sampling rate, Hz (paper: 10).
    pub hz: f64,
    /// Arm speed for random motion and view control, 1–100.
    pub speed: u8,
    /// Wait after the servos stop before the line of sight is measured, s (the links ring
    /// at 4 Hz with damping 0.2: after 1 s the swing is below 1 % of its start).
    pub settle_s: f64,
    /// Torch threads.
    pub threads: i32,
    pub train: TrainConfig,
    /// The fifth variant's training: PB+ST as the daemon trains it (its loss and stopping
    /// rule from `[spnpb.train]`, the eval's sizes and seed), beside the paper's four.
    pub fix: TrainConfig,
    pub pb: PbConfig,
    pub control: ControlConfig,
}

impl EvalSettings {
    /// The paper's sizes: 100 s trials, 400 epochs at most, the paper's controller schedule.
    pub fn full(cfg: &Config, seed: u64) -> EvalSettings {
        EvalSettings {
            quick: false,
            seed,
            trial_s: 100.0,
            online_s: 60.0,
            hz: 10.0,
            speed: cfg.arm.speed.max(1),
            settle_s: 1.0,
            threads: 1,
            // The paper's training: early stopping on the held-out NLL (`TrainConfig::paper`).
            train: TrainConfig { seed, ..cfg.spnpb.train.clone().paper() },
            fix: TrainConfig { seed, ..cfg.spnpb.train.clone() },
            // The paper's update: the daemon's guards for a resting arm stay off here.
            pb: cfg.spnpb.pb.clone().paper(),
            control: ControlConfig { seed, ..cfg.spnpb.control.clone() },
        }
    }

    /// The CI run: 60 s trials (600 samples each), 150 epochs at most, 40 s online updates.
    pub fn quick(cfg: &Config, seed: u64) -> EvalSettings {
        let mut s = EvalSettings::full(cfg, seed);
        s.quick = true;
        s.trial_s = 60.0;
        s.online_s = 40.0;
        s.train.max_epochs = s.train.max_epochs.min(150);
        s.fix.max_epochs = s.fix.max_epochs.min(150);
        s
    }
}

/// What a run produced (also written as `results.json`).
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub experiment: Experiment,
    pub settings: EvalSettings,
    /// The controller reading the runs used ("a", "b" or "top-K").
    pub reading: String,
    pub machine: Machine,
    pub wall_s: f64,
    /// Seconds per step of the run.
    pub timings: BTreeMap<String, f64>,
    pub trials: Vec<RecordedTrial>,
    pub training: Vec<TrainingInfo>,
    pub pb_map: Option<PbMap>,
    pub online: Vec<OnlineInfo>,
    pub control: Vec<ControlRun>,
    pub summary: Vec<ControlSummary>,
    pub sequence: Vec<ControlRun>,
    pub checks: Vec<Check>,
    /// Files written, relative to the output folder.
    pub files: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub os: String,
}

impl Machine {
    pub fn this() -> Machine {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Machine { cpu, cores, os: std::env::consts::OS.to_string() }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordedTrial {
    pub name: String,
    pub env: String,
    pub body: String,
    pub samples: usize,
    pub seed: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainingInfo {
    pub variant: String,
    pub file: String,
    pub epochs: usize,
    pub best_epoch: usize,
    pub stopped_early: bool,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    pub seconds: f64,
    /// The learned p_k per trial (empty without PB).
    pub pb: Vec<(String, Vec<f32>)>,
    /// The kept weights on the training trials' held-out parts: the mean's error and, for
    /// the stochastic variants, the NLL and the calibration of σ̂.
    pub held_out: Option<HeldOut>,
}

/// The PCA of the PB+ST model's p_k.
#[derive(Debug, Clone, Serialize)]
pub struct PbMap {
    pub variant: String,
    pub mean: Vec<f64>,
    /// The two principal axes (unit vectors in p space), largest variance first.
    pub axes: [Vec<f64>; 2],
    /// Share of the p_k's variance along each axis.
    pub explained: [f64; 2],
    pub points: Vec<(String, [f64; 2])>,
}

/// One online update run.
#[derive(Debug, Clone, Serialize)]
pub struct OnlineInfo {
    pub state: String,
    pub variant: String,
    pub samples: usize,
    pub updates: usize,
    /// Time since the first sample, s, and p after each update.
    pub trajectory: Vec<(f64, Vec<f32>)>,
    /// The trained states whose p_k the update should approach (the state itself when it
    /// was trained).
    pub expected: Vec<String>,
    /// Distance from p to the nearest expected p_k after each update.
    pub expected_distance: Vec<(f64, f64)>,
    /// That distance from p = 0, and at the end.
    pub expected_distance_start: Option<f64>,
    pub expected_distance_end: Option<f64>,
    /// Whether the nearest trained p_k at the end is an expected one.
    pub ends_near_expected: bool,
    /// Distance from the final p to every trained p_k, nearest first.
    pub end_distances: Vec<(String, f64)>,
    /// Mean time of one update, ms.
    pub update_ms: f64,
}

/// One instruction carried out by one variant (or reference).
#[derive(Debug, Clone, Serialize)]
pub struct ControlRun {
    pub state: String,
    pub variant: String,
    pub instruction: String,
    pub targets: Vec<String>,
    /// Commanded joints 1–4, degrees.
    pub u: [f64; 4],
    /// Distance from the nearest target's centre to the actual line of sight, mm.
    pub error_mm: f64,
    /// The object the line of sight passed nearest to.
    pub nearest_object: String,
    /// The model's predicted score q·v̂ and its σ (learned variants only).
    pub score: Option<f64>,
    pub score_std: Option<f64>,
    /// Time the controller took, ms (learned variants only).
    pub control_ms: Option<f64>,
    /// Contact-sheet image, relative to the output folder (the sequence only).
    pub image: Option<String>,
}

/// Mean and variance of the error of one variant in one state.
#[derive(Debug, Clone, Serialize)]
pub struct ControlSummary {
    pub state: String,
    pub variant: String,
    pub n: usize,
    pub mean_mm: f64,
    /// Sample variance (n − 1), mm².
    pub var_mm2: f64,
    pub std_mm: f64,
    /// Runs whose line of sight passed nearest to one of the instruction's targets.
    pub nearest_is_target: usize,
}

/// A sanity check of the results (`gaze eval` fails when one does not hold).
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub passed: bool,
    pub detail: String,
}
