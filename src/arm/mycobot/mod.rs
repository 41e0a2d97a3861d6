//! The MyCobot 280 over its serial port: the frame codec, the driver that implements
//! [`Arm`](crate::arm::Arm), a firmware emulator on a pseudo-terminal to test it against,
//! and the configuration the driver reads.
//!
//! Facts about the protocol: `shared/docs/mycobot-280.md` (pymycobot 4.0.7 is the reference
//! client; the codec's tests check its exact bytes).

pub mod codec;
pub mod config;
pub mod driver;
pub mod emulator;

pub use config::{BackoffConfig, LedConfig, MyCobotConfig, Variant};
pub use driver::{probe, MyCobotDriver, MyCobotHandle, ProbeReport};
pub use emulator::{Emulator, EmulatorControl, EmulatorOptions};
