//! How the service's tasks wait: on the wall clock when serving, or on tokio's paused
//! clock when an experiment drives the daemon's own parts faster than real time
//! (`gaze eval live`).
//!
//! With [`Timing::Virtual`] every task of the service runs on one current-thread runtime
//! whose clock is paused: time moves only when every task waits on a timer, and then jumps
//! to the next one (tokio's auto-advance). The arm actor and the camera loop run as tasks
//! of that runtime (their backends are the simulator, which only computes). A task that
//! waits for the brain, the vision-language thread or a writer thread blocks the runtime's
//! one thread until the reply comes ([`Timing::reply`], [`Timing::blocking`]): the clock
//! stands still while that thread computes, and no other task runs meanwhile. So computing
//! takes no simulated time, the tasks' steps come in an order that does not depend on how
//! fast a thread computed, and a run is reproducible from its seeds. (Waiting in a
//! blocking-pool task held the clock too, but let the other tasks go on in the order the
//! threads happened to answer: two runs of one seed parted within the first minute.)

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
            // The runtime's thread waits: no task runs and the paused clock stands still.
            Timing::Virtual => wait_here(move || rx.blocking_recv().ok()).flatten(),
        }
    }

    /// Waits for a writer thread's answer: when serving at most `max` (`None` after it);
    /// with virtual timing until it comes, the clock standing still.
    pub(crate) async fn reply_within<T: Send + 'static>(
        self,
        rx: oneshot::Receiver<T>,
        max: std::time::Duration,
    ) -> Option<T> {
        match self {
            Timing::Real => tokio::time::timeout(max, rx).await.ok().and_then(Result::ok),
            Timing::Virtual => self.reply(rx).await,
        }
    }

    /// Runs blocking work (a database read): on the blocking pool when serving, on this
    /// thread with virtual timing (see the module docs). `None` when the work panicked.
    pub(crate) async fn blocking<T: Send + 'static>(self, f: impl FnOnce() -> T + Send + 'static) -> Option<T> {
        match self {
            Timing::Real => tokio::task::spawn_blocking(f).await.ok(),
            Timing::Virtual => wait_here(f),
        }
    }
}

/// Runs `f` on a scoped thread and waits for it on this one. A thread of its own, since
/// tokio forbids blocking its primitives from inside the runtime's context.
fn wait_here<T: Send>(f: impl FnOnce() -> T + Send) -> Option<T> {
    std::thread::scope(|s| std::thread::Builder::new().name("virtual-wait".into()).spawn_scoped(s, f).ok()?.join().ok())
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
