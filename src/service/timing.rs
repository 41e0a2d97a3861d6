//! How the service's tasks wait: on the wall clock when serving, or on tokio's paused
//! clock when an experiment drives the daemon's own parts faster than real time
//! (`gaze eval live`).
//!
//! With [`Timing::Virtual`] every task of the service runs on one current-thread runtime
//! whose clock is paused: time moves only when every task waits on a timer, and then jumps
//! to the next one (tokio's auto-advance). The arm actor and the camera loop run as tasks
//! of that runtime (their backends are the simulator, which only computes), and a task
//! that waits for the brain or the vision-language thread waits inside a blocking-pool
//! task, which holds the clock still while that thread computes. So computing takes no
//! simulated time, and a run is reproducible from its seeds.

use tokio::sync::oneshot;

/// The clock the service's tasks wait on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Timing {
    /// The wall clock; the arm and the camera own threads of their own.
    #[default]
    Real,
    /// Tokio's paused clock on a current-thread runtime (see the module docs).
    Virtual,
}

impl Timing {
    /// Waits for the reply of a dedicated thread. `None` when its sender was dropped.
    pub(crate) async fn reply<T: Send + 'static>(self, rx: oneshot::Receiver<T>) -> Option<T> {
        match self {
            Timing::Real => rx.await.ok(),
            // A blocking task in flight keeps the paused clock from advancing.
            Timing::Virtual => tokio::task::spawn_blocking(move || rx.blocking_recv().ok()).await.ok().flatten(),
        }
    }
}

/// The simulator's clock following tokio's (paused or not): seconds since it was made.
/// Reads tokio's clock through the runtime it was made in, from whatever thread.
pub struct TokioClock {
    start: tokio::time::Instant,
    handle: tokio::runtime::Handle,
}

impl TokioClock {
    /// Must be called inside a tokio runtime.
    pub fn new() -> TokioClock {
        TokioClock { start: tokio::time::Instant::now(), handle: tokio::runtime::Handle::current() }
    }
}

impl Default for TokioClock {
    fn default() -> Self {
        Self::new()
    }
}

impl crate::sim::clock::Clock for TokioClock {
    fn now(&self) -> f64 {
        let _g = self.handle.enter();
        tokio::time::Instant::now().saturating_duration_since(self.start).as_secs_f64()
    }
}
