//! Time for the simulator: the wall clock when serving, a manual clock in experiments
//! and tests so that runs are fast and reproducible.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// A source of time, in seconds.
pub trait Clock: Send + Sync {
    fn now(&self) -> f64;
}

/// Seconds since the clock was made.
#[derive(Debug)]
pub struct WallClock(Instant);

impl WallClock {
    pub fn new() -> Self {
        WallClock(Instant::now())
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for WallClock {
    fn now(&self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// A clock that moves only when told to.
#[derive(Debug, Default)]
pub struct ManualClock(AtomicU64);

impl ManualClock {
    pub fn new() -> Self {
        ManualClock(AtomicU64::new(0f64.to_bits()))
    }
    /// Moves the clock forward by `dt` seconds.
    pub fn advance(&self, dt: f64) {
        let t = f64::from_bits(self.0.load(Ordering::SeqCst)) + dt.max(0.0);
        self.0.store(t.to_bits(), Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> f64 {
        f64::from_bits(self.0.load(Ordering::SeqCst))
    }
}
