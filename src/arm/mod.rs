//! The arm: one trait for every backend (the MyCobot serial driver, the simulated
//! low-rigidity arm, the driver against the firmware emulator), and the joint limits
//! that every motion passes through.

pub mod mycobot;

use serde::{Deserialize, Serialize};

/// Number of joints the controller drives (joints 1–4; 5 and 6 are held).
pub const N_CONTROLLED: usize = 4;

/// Errors an arm backend reports.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ArmError {
    #[error(transparent)]
    Limit(#[from] LimitError),
    #[error("arm is offline: {0}")]
    Offline(String),
    #[error("arm did not answer {command} within {timeout_ms} ms")]
    Timeout { command: &'static str, timeout_ms: u64 },
    #[error("arm sent an implausible reply to {command}: {detail}")]
    BadReply { command: &'static str, detail: String },
    #[error("arm is powered off; power it on first")]
    PoweredOff,
    #[error("serial I/O error: {0}")]
    Io(String),
    /// Another program holds the port (a running `gaze serve`, a pymycobot script).
    #[error("{0}")]
    PortBusy(String),
}

/// A requested angle that the limits refuse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    #[error("joint {joint} angle {value} is not a finite number")]
    NotFinite { joint: usize, value: f64 },
    #[error("joint {joint} angle {}° is outside its range [{min}°, {max}°]", short_angle(.value))]
    OutOfRange { joint: usize, value: f64, min: f64, max: f64 },
}

/// An angle for a message: `1e308`, not its 309 digits.
fn short_angle(v: &f64) -> String {
    if v.abs() >= 1e6 {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Inclusive range of one joint, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Range {
    pub min: f64,
    pub max: f64,
}

impl Range {
    pub const fn new(min: f64, max: f64) -> Self {
        Range { min, max }
    }
    pub fn contains(&self, v: f64) -> bool {
        v >= self.min && v <= self.max
    }
    pub fn span(&self) -> f64 {
        self.max - self.min
    }
}

/// The working range of joints 1–4 and the fixed angles of joints 5 and 6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointLimits {
    /// Ranges of joints 1–4, degrees. Default: the paper's
    /// J1 [−165, 165], J2 [−45, 45], J3 [−22.5, 0], J4 [−22.5, 0].
    pub working: [Range; N_CONTROLLED],
    /// Angles joints 5 and 6 are held at, degrees.
    pub hold: [f64; 2],
}

impl Default for JointLimits {
    fn default() -> Self {
        JointLimits {
            working: [
                Range::new(-165.0, 165.0),
                Range::new(-45.0, 45.0),
                Range::new(-22.5, 0.0),
                Range::new(-22.5, 0.0),
            ],
            hold: [0.0, 0.0],
        }
    }
}

/// The hardware limits pymycobot enforces (degrees), which no configuration may exceed.
pub const MYCOBOT_HARD_LIMITS: [Range; 6] = [
    Range::new(-168.0, 168.0),
    Range::new(-140.0, 140.0),
    Range::new(-150.0, 150.0),
    Range::new(-150.0, 150.0),
    Range::new(-155.0, 160.0),
    Range::new(-180.0, 180.0),
];

impl JointLimits {
    /// Checks joints 1–4 against the working range; nothing is clamped.
    pub fn check(&self, u: &[f64; N_CONTROLLED]) -> Result<(), LimitError> {
        for (i, (&v, r)) in u.iter().zip(&self.working).enumerate() {
            if !v.is_finite() {
                return Err(LimitError::NotFinite { joint: i + 1, value: v });
            }
            if !r.contains(v) {
                return Err(LimitError::OutOfRange { joint: i + 1, value: v, min: r.min, max: r.max });
            }
        }
        Ok(())
    }

    /// Builds a validated six-joint target from joints 1–4 (5 and 6 held).
    pub fn target(&self, u: &[f64; N_CONTROLLED]) -> Result<JointTarget, LimitError> {
        self.check(u)?;
        Ok(JointTarget([u[0], u[1], u[2], u[3], self.hold[0], self.hold[1]]))
    }

    /// Checks that the configuration itself is sane: finite ranges with min ≤ max,
    /// inside the arm's hardware limits, holds inside theirs.
    pub fn validate(&self) -> Result<(), String> {
        for (i, r) in self.working.iter().enumerate() {
            let hard = MYCOBOT_HARD_LIMITS[i];
            if !(r.min.is_finite() && r.max.is_finite() && r.min <= r.max) {
                return Err(format!("joint {} range [{}, {}] is not a valid range", i + 1, r.min, r.max));
            }
            if r.min < hard.min || r.max > hard.max {
                return Err(format!(
                    "joint {} range [{}, {}] exceeds the arm's hardware limits [{}, {}]",
                    i + 1,
                    r.min,
                    r.max,
                    hard.min,
                    hard.max
                ));
            }
        }
        for (i, &h) in self.hold.iter().enumerate() {
            let hard = MYCOBOT_HARD_LIMITS[4 + i];
            if !h.is_finite() || !hard.contains(h) {
                return Err(format!("joint {} hold angle {h} is outside [{}, {}]", 5 + i, hard.min, hard.max));
            }
        }
        Ok(())
    }
}

/// Six joint angles (degrees) that passed a [`JointLimits`] check. Only
/// [`JointLimits::target`] makes one, so a backend handed a `JointTarget` knows the
/// angles were checked (backends check again against their own limits).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointTarget([f64; 6]);

impl JointTarget {
    pub fn angles(&self) -> &[f64; 6] {
        &self.0
    }
    /// Joints 1–4.
    pub fn controlled(&self) -> [f64; N_CONTROLLED] {
        [self.0[0], self.0[1], self.0[2], self.0[3]]
    }
}

/// Whether the arm can be used now.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "state", content = "detail")]
pub enum ArmStatus {
    Online,
    Offline(String),
}

/// What the status LED shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LedState {
    Idle,
    Moving,
    Learning,
    Error,
    /// Privacy mode (shown over everything else while it is on).
    Privacy,
}

/// One arm backend. Calls block (serial I/O, or the simulator's integration step); the
/// arm actor runs them on a dedicated thread, never on the async runtime.
pub trait Arm: Send {
    /// A short human-readable name ("sim", "mycobot /dev/ttyUSB0").
    fn name(&self) -> String;
    /// Powers the servos on or off.
    fn set_power(&mut self, on: bool) -> Result<(), ArmError>;
    /// Starts a motion toward `target` at `speed` (1–100, percent of the arm's top speed).
    /// Returns once the command is sent; [`Arm::is_moving`] tells when it has finished.
    fn send_target(&mut self, target: &JointTarget, speed: u8) -> Result<(), ArmError>;
    /// Measured angles of all six joints, degrees.
    fn read_angles(&mut self) -> Result<[f64; 6], ArmError>;
    /// Whether the arm is still moving toward its last target.
    fn is_moving(&mut self) -> Result<bool, ArmError>;
    /// Stops any motion where the arm is.
    fn stop(&mut self) -> Result<(), ArmError>;
    /// Online, or offline with the reason.
    fn status(&self) -> ArmStatus;
    /// Shows a state on the status LED, where the arm has one.
    fn set_led(&mut self, _state: LedState) -> Result<(), ArmError> {
        Ok(())
    }
    /// Counts the connections the backend has made to the hardware: when it changes, the
    /// arm behind it may be another one, and readings taken before belong to the old one.
    /// Backends without a link to lose keep 0.
    fn link_epoch(&self) -> u64 {
        0
    }
}

/// Which arm backend drives the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ArmKind {
    /// The simulated low-rigidity arm (the embedded default).
    #[default]
    Sim,
    /// A MyCobot 280 on a serial port.
    Mycobot,
}

/// `[arm]`: the backend and the limits every motion passes through.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmConfig {
    pub kind: ArmKind,
    /// Limits of every motion; the MyCobot driver enforces the same limits again.
    pub limits: JointLimits,
    /// Speed of motions, 1–100.
    pub speed: u8,
    /// The serial driver (`kind = "mycobot"`); its own `limits` key is replaced by
    /// `arm.limits`, so there is one place to set them.
    pub mycobot: mycobot::MyCobotConfig,
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig {
            kind: ArmKind::Sim,
            limits: JointLimits::default(),
            speed: 60,
            mycobot: mycobot::MyCobotConfig::default(),
        }
    }
}
