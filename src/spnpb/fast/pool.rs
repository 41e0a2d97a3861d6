//! One persistent helper thread for splitting a pass in two.
//!
//! The view controller's per-instruction passes are short (0.05–1 ms). Spawning a thread
//! for each half would cost a noticeable share of them, and so does waking a sleeping
//! thread: on the 2-core reference machine a condition variable's wake-up took ~70 µs,
//! more than the half-pass it would hand over. So the helper lives as long as the process,
//! spins for [`SPIN`] after each task (and after [`warm`]) watching for the next one, and
//! only then sleeps on a condition variable. [`join`] hands it one closure and runs the
//! other on the calling thread.

use std::any::Any;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

/// How long the helper (and a caller waiting for it) spins before sleeping. Long enough to
/// bridge the gaps between one instruction's passes, short enough to give the core back
/// soon after the last.
pub const SPIN: Duration = Duration::from_micros(300);

/// A task with its borrows' lifetime erased; [`join`] keeps them alive until it has run.
type Task = Box<dyn FnOnce() + Send + 'static>;

struct Helper {
    /// Held by the one [`join`] that currently uses the helper.
    busy: AtomicBool,
    /// A task is in `slot` (set under the lock).
    posted: AtomicBool,
    /// The posted task has run (set under the lock).
    finished: AtomicBool,
    slot: Mutex<Slot>,
    wake: Condvar,
    done: Condvar,
}

#[derive(Default)]
struct Slot {
    task: Option<Task>,
    panic: Option<Box<dyn Any + Send>>,
    /// Set by [`warm`]: start spinning without a task.
    nudge: bool,
}

impl Helper {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        // A task's panic is caught outside the lock, so poisoning carries no broken state.
        self.slot.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn run(&self) {
        let mut since = Instant::now();
        loop {
            if self.posted.load(Ordering::Acquire) {
                let task = {
                    let mut st = self.lock();
                    self.posted.store(false, Ordering::Relaxed);
                    // A `warm` while spinning or working needs no extra round of spinning.
                    st.nudge = false;
                    st.task.take()
                };
                let panic = task.and_then(|t| catch_unwind(AssertUnwindSafe(t)).err());
                let mut st = self.lock();
                st.panic = panic;
                self.finished.store(true, Ordering::Release);
                self.done.notify_one();
                drop(st);
                since = Instant::now();
            } else if since.elapsed() < SPIN {
                std::hint::spin_loop();
            } else {
                let mut st = self.lock();
                while !self.posted.load(Ordering::Relaxed) && !st.nudge {
                    st = self.wake.wait(st).unwrap_or_else(|e| e.into_inner());
                }
                st.nudge = false;
                since = Instant::now();
            }
        }
    }

    /// Blocks until the posted task has finished; returns its panic, if any.
    fn wait_finished(&self) -> Option<Box<dyn Any + Send>> {
        let start = Instant::now();
        while !self.finished.load(Ordering::Acquire) && start.elapsed() < SPIN {
            std::hint::spin_loop();
        }
        let mut st = self.lock();
        while !self.finished.load(Ordering::Acquire) {
            st = self.done.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        st.panic.take()
    }
}

fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        let h: &'static Helper = Box::leak(Box::new(Helper {
            busy: AtomicBool::new(false),
            posted: AtomicBool::new(false),
            finished: AtomicBool::new(true),
            slot: Mutex::new(Slot::default()),
            wake: Condvar::new(),
            done: Condvar::new(),
        }));
        std::thread::Builder::new().name("gaze-pass".into()).spawn(move || h.run()).ok().map(|_| h)
    })
}

/// Wakes the helper so that it spins, ready for a [`join`] within [`SPIN`]; call it ahead
/// of a burst of short passes.
pub fn warm() {
    if let Some(h) = helper() {
        let mut st = h.lock();
        st.nudge = true;
        h.wake.notify_one();
        drop(st);
    }
}

/// Frees the helper once its task has finished — also while the caller unwinds from a
/// panic of its own half, so that the task never outlives what it borrows.
struct Wait(&'static Helper);

impl Wait {
    /// Waits for the task and frees the helper; returns the task's panic, if any.
    fn finish(self) -> Option<Box<dyn Any + Send>> {
        let panic = self.0.wait_finished();
        self.0.busy.store(false, Ordering::Release);
        std::mem::forget(self);
        panic
    }
}

impl Drop for Wait {
    fn drop(&mut self) {
        let _ = self.0.wait_finished();
        self.0.busy.store(false, Ordering::Release);
    }
}

/// Runs `a` on this thread and `b` on the helper thread at the same time, and returns both
/// results. Where the helper is busy (another caller's pass) or could not be started, both
/// run here, one after the other. A panic in either half is re-raised here after both have
/// finished (where both halves panic, `a`'s).
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA,
    B: FnOnce() -> RB + Send,
    RB: Send,
{
    let Some(h) = helper() else { return (a(), b()) };
    if h.busy.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).is_err() {
        return (a(), b());
    }
    let mut rb: Option<RB> = None;
    let ra = {
        let slot = &mut rb;
        let task: Box<dyn FnOnce() + Send + '_> = Box::new(move || *slot = Some(b()));
        // SAFETY: the task borrows `rb` and whatever `b` borrows. `wait` blocks until the
        // helper has run the task to its end (its `Drop` does so on unwinding too), and the
        // borrows outlive `wait`, so the task never outlives them.
        let task: Task = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + '_>, Task>(task) };
        let wait = Wait(h);
        {
            let mut st = h.lock();
            st.task = Some(task);
            st.panic = None;
            h.finished.store(false, Ordering::Relaxed);
            h.posted.store(true, Ordering::Release);
            h.wake.notify_one();
        }
        let ra = a();
        if let Some(p) = wait.finish() {
            resume_unwind(p);
        }
        ra
    };
    (ra, rb.expect("the helper ran the task"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn join_runs_both_halves_on_borrowed_data() {
        let data: Vec<u64> = (0..10_000).collect();
        let (lo, hi) = data.split_at(5000);
        for _ in 0..100 {
            let (a, b) = join(|| lo.iter().sum::<u64>(), || hi.iter().sum::<u64>());
            assert_eq!(a + b, data.iter().sum::<u64>());
        }
    }

    #[test]
    fn a_panic_in_the_helper_reaches_the_caller_and_the_helper_stays_usable() {
        let r = catch_unwind(|| join(|| 1, || -> u32 { panic!("helper half") }));
        assert!(r.is_err());
        let r = catch_unwind(|| join(|| -> u32 { panic!("caller half") }, || 2));
        assert!(r.is_err());
        assert_eq!(join(|| 3, || 4), (3, 4));
    }

    #[test]
    fn concurrent_callers_fall_back_to_running_inline() {
        let handles: Vec<_> = (0..4)
            .map(|t| {
                std::thread::spawn(move || {
                    for i in 0..200u64 {
                        assert_eq!(join(|| i + t, || i * t), (i + t, i * t));
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
    }
}
