//! Configuration: defaults in code, then a TOML file, then `GAZE_…` environment variables
//! (nested keys separated by `__`, e.g. `GAZE_SIM__ENV=E1`), then command-line flags.

use std::path::Path;

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};

use crate::arm::JointLimits;
use crate::sim::SimConfig;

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
    pub limits: JointLimits,
    /// Speed of motions, 1–100.
    pub speed: u8,
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig { kind: ArmKind::Sim, limits: JointLimits::default(), speed: 60 }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub arm: ArmConfig,
    pub sim: SimConfig,
}

/// Errors reading the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("configuration file {0} does not exist")]
    Missing(String),
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

impl Config {
    /// Defaults, then `file` (if given), then `GAZE_…` environment variables.
    pub fn load(file: Option<&Path>) -> Result<Config, ConfigError> {
        let mut fig = Figment::from(Serialized::defaults(Config::default()));
        if let Some(f) = file {
            if !f.exists() {
                return Err(ConfigError::Missing(f.display().to_string()));
            }
            fig = fig.merge(Toml::file(f));
        }
        let cfg: Config =
            fig.merge(Env::prefixed("GAZE_").split("__")).extract().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.arm.limits.validate().map_err(ConfigError::Invalid)?;
        if !(1..=100).contains(&self.arm.speed) {
            return Err(ConfigError::Invalid(format!("arm.speed {} must be within 1–100", self.arm.speed)));
        }
        self.sim.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        Ok(())
    }
}
