//! Configuration of the MyCobot driver, deserialized from the `[arm.mycobot]` table.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::arm::{JointLimits, LedState};

/// Which MyCobot 280 board drives the arm: it decides the usual port and baud rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// 280 M5 (M5Stack Basic): `/dev/ttyUSB0`, 115200 baud.
    #[default]
    M5,
    /// 280 Arduino: `/dev/ttyACM0`, 115200 baud; the board resets when the port opens.
    Arduino,
    /// 280 Pi (the arm's own Raspberry Pi): `/dev/ttyAMA0`, 1000000 baud.
    Pi,
    /// 280 Jetson Nano: `/dev/ttyTHS1`, 1000000 baud.
    JetsonNano,
}

impl Variant {
    /// The baud rate the firmware of this variant talks at.
    pub fn baud(self) -> u32 {
        match self {
            Variant::M5 | Variant::Arduino => 115_200,
            Variant::Pi | Variant::JetsonNano => 1_000_000,
        }
    }

    /// Where the port usually appears.
    pub fn usual_port(self) -> &'static str {
        match self {
            Variant::M5 => "/dev/ttyUSB0",
            Variant::Arduino => "/dev/ttyACM0",
            Variant::Pi => "/dev/ttyAMA0",
            Variant::JetsonNano => "/dev/ttyTHS1",
        }
    }

    /// How long to wait after opening the port before talking. The Arduino board resets
    /// on open and needs about 1.5 s (pymycobot sleeps 1.5 s for every variant).
    pub fn settle_ms(self) -> u64 {
        match self {
            Variant::Arduino => 1_500,
            Variant::M5 => 500,
            Variant::Pi | Variant::JetsonNano => 100,
        }
    }
}

/// Colours of the status LED on the arm's top (the Atom's matrix), RGB.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LedConfig {
    /// `false` leaves the LED alone.
    pub enabled: bool,
    pub idle: [u8; 3],
    pub moving: [u8; 3],
    pub learning: [u8; 3],
    pub error: [u8; 3],
    /// Privacy mode: the camera is parked and covered.
    pub privacy: [u8; 3],
}

impl Default for LedConfig {
    fn default() -> Self {
        LedConfig {
            enabled: true,
            idle: [0, 40, 0],
            moving: [0, 0, 255],
            learning: [255, 160, 0],
            error: [255, 0, 0],
            privacy: [120, 0, 160],
        }
    }
}

impl LedConfig {
    /// The colour for a state.
    pub fn color(&self, state: LedState) -> [u8; 3] {
        match state {
            LedState::Idle => self.idle,
            LedState::Moving => self.moving,
            LedState::Learning => self.learning,
            LedState::Error => self.error,
            LedState::Privacy => self.privacy,
        }
    }
}

/// How the driver retries opening the port while the arm is offline.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackoffConfig {
    /// First retry delay, ms.
    pub initial_ms: u64,
    /// Delays double up to this, ms, while the port is missing (the driver also watches
    /// for it and retries the moment it appears).
    pub max_ms: u64,
    /// Delays double only up to this, ms, while the port exists but the arm does not answer
    /// (switched off, or booting): it may come back any moment.
    pub max_ms_port_present: u64,
}

impl Default for BackoffConfig {
    fn default() -> Self {
        BackoffConfig { initial_ms: 250, max_ms: 5_000, max_ms_port_present: 1_000 }
    }
}

/// Everything the MyCobot driver reads from configuration (`[arm.mycobot]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MyCobotConfig {
    /// Serial device. Empty: the variant's usual port.
    pub port: String,
    /// Which board: sets the baud rate and the settle delay unless they are given.
    pub variant: Variant,
    /// Baud rate override.
    pub baud: Option<u32>,
    /// Wait after opening the port before the first request, ms (override).
    pub settle_ms: Option<u64>,
    /// How long a read (get_angles, is_moving, …) waits for its reply, ms. pymycobot waits
    /// up to 1.5 s; a healthy arm answers in a few ms.
    pub read_timeout_ms: u64,
    /// How long an acknowledged command (power, fresh mode) waits for its status byte, ms;
    /// a missing acknowledgement is logged, not an error.
    pub ack_timeout_ms: u64,
    /// Failed exchanges (timeouts, implausible replies) after which the arm is declared
    /// offline and the port reopened: this many in a row, or this many in a row of one
    /// command whatever others answered. One failure alone never marks it offline.
    pub max_failures: u32,
    /// When idle this long, ms, the driver asks `is_power_on` to notice a silent arm;
    /// 0 turns it off.
    pub heartbeat_ms: u64,
    /// Motion speed used when the caller gives none, 1–100.
    pub speed: u8,
    /// Joint limits the driver enforces on every frame it writes.
    pub limits: JointLimits,
    /// Status LED colours.
    pub led: LedConfig,
    /// Reconnect delays.
    pub reconnect: BackoffConfig,
}

impl Default for MyCobotConfig {
    fn default() -> Self {
        MyCobotConfig {
            port: String::new(),
            variant: Variant::default(),
            baud: None,
            settle_ms: None,
            read_timeout_ms: 200,
            ack_timeout_ms: 100,
            max_failures: 3,
            heartbeat_ms: 1_000,
            speed: 50,
            limits: JointLimits::default(),
            led: LedConfig::default(),
            reconnect: BackoffConfig::default(),
        }
    }
}

impl MyCobotConfig {
    /// The port to open.
    pub fn port(&self) -> &str {
        if self.port.is_empty() {
            self.variant.usual_port()
        } else {
            &self.port
        }
    }

    /// The baud rate to open it at.
    pub fn baud(&self) -> u32 {
        self.baud.unwrap_or(self.variant.baud())
    }

    /// The settle delay after opening.
    pub fn settle(&self) -> Duration {
        Duration::from_millis(self.settle_ms.unwrap_or(self.variant.settle_ms()))
    }

    /// Checks values serde cannot: ranges, limits inside the hardware's.
    pub fn validate(&self) -> Result<(), String> {
        self.limits.validate().map_err(|e| format!("arm.mycobot.limits: {e}"))?;
        if !(1..=100).contains(&self.speed) {
            return Err(format!("arm.mycobot.speed = {} must be within 1–100", self.speed));
        }
        if self.read_timeout_ms == 0 || self.read_timeout_ms > 5_000 {
            return Err(format!(
                "arm.mycobot.read_timeout_ms = {} must be within 1–5000 (a healthy arm answers in a few ms)",
                self.read_timeout_ms
            ));
        }
        if self.ack_timeout_ms > 5_000 {
            return Err(format!("arm.mycobot.ack_timeout_ms = {} must be at most 5000", self.ack_timeout_ms));
        }
        if self.max_failures == 0 {
            return Err("arm.mycobot.max_failures must be at least 1".into());
        }
        let r = &self.reconnect;
        if r.initial_ms == 0 || r.max_ms < r.initial_ms || r.max_ms_port_present < r.initial_ms {
            return Err(format!(
                "arm.mycobot.reconnect: initial_ms = {} must be ≥ 1, and max_ms = {} and max_ms_port_present = {} \
                 at least that",
                r.initial_ms, r.max_ms, r.max_ms_port_present
            ));
        }
        if self.baud() == 0 {
            return Err("arm.mycobot.baud must not be 0".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_variant() {
        let c: MyCobotConfig = toml::from_str("variant = \"pi\"").unwrap();
        assert_eq!(c.port(), "/dev/ttyAMA0");
        assert_eq!(c.baud(), 1_000_000);
        let c: MyCobotConfig = toml::from_str("variant = \"arduino\"\nbaud = 9600\nport = \"/dev/x\"").unwrap();
        assert_eq!((c.port(), c.baud(), c.settle()), ("/dev/x", 9600, Duration::from_millis(1500)));
        c.validate().unwrap();
    }

    #[test]
    fn unknown_fields_and_bad_values_are_refused() {
        assert!(toml::from_str::<MyCobotConfig>("prot = \"/dev/ttyUSB0\"").is_err());
        assert!(toml::from_str::<MyCobotConfig>("[led]\nidle = [1, 2, 3]\nblink = true").is_err());
        let c: MyCobotConfig = toml::from_str("speed = 0").unwrap();
        assert!(c.validate().unwrap_err().contains("speed"));
        let c: MyCobotConfig =
            toml::from_str("[limits]\nworking = [{min=-170.0,max=165.0},{min=-45.0,max=45.0},{min=-22.5,max=0.0},{min=-22.5,max=0.0}]\nhold = [0.0, 0.0]").unwrap();
        assert!(c.validate().unwrap_err().contains("hardware limits"));
    }
}
