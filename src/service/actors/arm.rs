//! The arm actor: one dedicated thread owns the `Box<dyn Arm>` (serial I/O and the
//! simulator's integration block), polls the joints and publishes an [`ArmSnapshot`] on a
//! `watch`. Commands arrive on a bounded channel, each with a oneshot for its reply.
//! Joint limits are enforced here, whatever the caller. With [`Timing::Virtual`] the actor
//! is a task of the service's runtime instead of a thread (see `timing`).

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

use crate::service::timing::Timing;

use crate::arm::{Arm, ArmError, ArmStatus, JointLimits, LedState, LimitError, N_CONTROLLED};
use crate::service::events::{Event, Events};

/// What the arm actor last saw.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmSnapshot {
    /// Last target sent (joints 1–4), if any.
    pub commanded: Option<[f64; N_CONTROLLED]>,
    /// Last encoder reading of all six joints; `None` while the arm is offline and until
    /// the first reading after it came back (it may be another arm).
    pub measured: Option<[f64; 6]>,
    /// When `measured` was read.
    pub measured_at: Option<Instant>,
    pub moving: bool,
    /// Counts the targets sent; a waiter knows its motion by this number.
    pub motion_id: u64,
    pub status: ArmStatus,
    /// When this snapshot was taken.
    pub at: Instant,
    /// Since when the arm has held still at its last target: the first poll after a
    /// motion that found it stopped (`None` while it moves or before any target).
    pub still_since: Option<Instant>,
    pub name: String,
}

impl ArmSnapshot {
    /// Whether the arm is online.
    pub fn online(&self) -> bool {
        self.status == ArmStatus::Online
    }
}

/// Errors of arm commands.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ArmCommandError {
    #[error(transparent)]
    Limit(#[from] LimitError),
    #[error("arm is offline: {0}")]
    Offline(String),
    #[error("the arm's command queue is full; try again shortly")]
    Busy,
    #[error("arm did not reach its target within {0:.1} s")]
    Timeout(f64),
    #[error("arm failed: {0}")]
    Failed(String),
}

impl From<ArmError> for ArmCommandError {
    fn from(e: ArmError) -> Self {
        match e {
            ArmError::Limit(l) => ArmCommandError::Limit(l),
            ArmError::Offline(s) => ArmCommandError::Offline(s),
            ArmError::PoweredOff => ArmCommandError::Offline("the servos are powered off".into()),
            other => ArmCommandError::Failed(other.to_string()),
        }
    }
}

enum ArmCommand {
    Move { u: [f64; N_CONTROLLED], speed: u8, reply: oneshot::Sender<Result<u64, ArmCommandError>> },
    Stop { reply: oneshot::Sender<Result<(), ArmCommandError>> },
    Shutdown,
}

/// Commands waiting for the arm thread beyond this answer busy.
const ARM_QUEUE: usize = 8;

/// Cheap, cloneable handle to the arm actor.
#[derive(Clone)]
pub struct ArmHandle {
    tx: mpsc::Sender<ArmCommand>,
    state: watch::Receiver<ArmSnapshot>,
    limits: JointLimits,
    indicator: Arc<AtomicU8>,
}

/// Where a finished motion ended.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionReport {
    pub commanded: [f64; N_CONTROLLED],
    pub measured: [f64; 6],
    /// Seconds from sending the target to the arm having settled.
    pub seconds: f64,
    pub started: Instant,
    pub finished: Instant,
}

/// Where the arm actor runs: its own thread, or (virtual timing) a task.
pub enum ActorRun {
    Thread(JoinHandle<()>),
    Task(tokio::task::JoinHandle<()>),
}

impl ActorRun {
    /// Starts `actor` on a thread of its own (with a small runtime for its timers), or as a
    /// task of the present runtime for virtual timing.
    pub(crate) fn start<F>(name: &str, timing: Timing, actor: impl FnOnce() -> F + Send + 'static) -> ActorRun
    where
        F: std::future::Future<Output = ()> + Send + 'static,
    {
        match timing {
            Timing::Virtual => ActorRun::Task(tokio::spawn(async move { actor().await })),
            Timing::Real => {
                let thread = std::thread::Builder::new()
                    .name(name.into())
                    .spawn(move || {
                        let rt = tokio::runtime::Builder::new_current_thread()
                            .enable_time()
                            .build()
                            .expect("a runtime for the actor's timers");
                        rt.block_on(actor());
                    })
                    .unwrap_or_else(|e| panic!("spawning the {name} thread: {e}"));
                ActorRun::Thread(thread)
            }
        }
    }

    /// Waits for the actor to end; false if it panicked.
    pub async fn join(self) -> bool {
        match self {
            ActorRun::Thread(t) => tokio::task::spawn_blocking(move || t.join().is_ok()).await.unwrap_or(false),
            ActorRun::Task(t) => t.await.is_ok(),
        }
    }
}

impl ArmHandle {
    /// Starts the arm actor (a thread of its own, or a task for virtual timing).
    pub fn spawn(
        arm: Box<dyn Arm>,
        limits: JointLimits,
        poll_hz: f64,
        events: Events,
        timing: Timing,
    ) -> (ArmHandle, ActorRun) {
        let (tx, rx) = mpsc::channel(ARM_QUEUE);
        let snap = ArmSnapshot {
            commanded: None,
            measured: None,
            measured_at: None,
            moving: false,
            motion_id: 0,
            status: arm.status(),
            at: Instant::now(),
            still_since: None,
            name: arm.name(),
        };
        let (state_tx, state) = watch::channel(snap);
        let indicator = Arc::new(AtomicU8::new(led_code(LedState::Idle)));
        let actor = ArmActor {
            arm,
            limits: limits.clone(),
            state: state_tx,
            events,
            indicator: indicator.clone(),
            led_sent: None,
            epoch: None,
        };
        let period = Duration::from_secs_f64(1.0 / poll_hz);
        let run = ActorRun::start("arm", timing, move || actor.run(rx, period));
        (ArmHandle { tx, state, limits, indicator }, run)
    }

    /// What the status LED shows while the arm stands still and nothing is wrong with it:
    /// [`LedState::Learning`] (training, recording a trial), [`LedState::Error`] (e.g. the
    /// camera is offline) or [`LedState::Idle`]. The arm actor shows
    /// [`LedState::Moving`] over `Idle` while the arm moves, and `Error` while the joints
    /// cannot be read.
    pub fn set_indicator(&self, state: LedState) {
        self.indicator.store(led_code(state), Ordering::Relaxed);
    }

    /// The joint limits every target is checked against.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    /// The latest snapshot.
    pub fn snapshot(&self) -> ArmSnapshot {
        self.state.borrow().clone()
    }

    /// Subscribes to snapshots.
    pub fn watch(&self) -> watch::Receiver<ArmSnapshot> {
        self.state.clone()
    }

    fn send(&self, cmd: ArmCommand) -> Result<(), ArmCommandError> {
        self.tx.try_send(cmd).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => ArmCommandError::Busy,
            mpsc::error::TrySendError::Closed(_) => ArmCommandError::Offline("the arm actor has stopped".into()),
        })
    }

    /// Sends a target (checked against the limits first) and returns its motion id.
    pub async fn send_target(&self, u: [f64; N_CONTROLLED], speed: u8) -> Result<u64, ArmCommandError> {
        self.limits.check(&u)?;
        let (reply, rx) = oneshot::channel();
        self.send(ArmCommand::Move { u, speed, reply })?;
        rx.await.map_err(|_| ArmCommandError::Offline("the arm actor has stopped".into()))?
    }

    /// Waits until motion `id` has finished (the arm reports it is not moving), bounded by
    /// `timeout`.
    pub async fn wait_stopped(&self, id: u64, timeout: Duration) -> Result<ArmSnapshot, ArmCommandError> {
        let mut rx = self.state.clone();
        // A lost arm ends the wait at once (503), not after the move timeout.
        let r = tokio::time::timeout(
            timeout,
            rx.wait_for(|s| s.motion_id > id || (s.motion_id == id && !s.moving) || !s.online()),
        )
        .await
        .map_err(|_| ArmCommandError::Timeout(timeout.as_secs_f64()))?;
        let snap = r.map_err(|_| ArmCommandError::Offline("the arm actor has stopped".into()))?.clone();
        if let ArmStatus::Offline(d) = &snap.status {
            return Err(ArmCommandError::Offline(d.clone()));
        }
        Ok(snap)
    }

    /// Moves to `u`, waits until the arm stops, then waits `settle` more for the links to
    /// ring down. Returns where the arm ended.
    pub async fn move_and_settle(
        &self,
        u: [f64; N_CONTROLLED],
        speed: u8,
        timeout: Duration,
        settle: Duration,
    ) -> Result<MotionReport, ArmCommandError> {
        let started = Instant::now();
        let id = self.send_target(u, speed).await?;
        self.wait_stopped(id, timeout).await?;
        tokio::time::sleep(settle).await;
        // The first reading taken after the settle delay is the settled one.
        let mut rx = self.state.clone();
        let after = Instant::now();
        let snap = tokio::time::timeout(
            Duration::from_secs(2),
            rx.wait_for(|s| s.measured_at.is_some_and(|t| t >= after) || !s.online()),
        )
        .await
        .map_err(|_| ArmCommandError::Timeout(2.0))?
        .map_err(|_| ArmCommandError::Offline("the arm actor has stopped".into()))?
        .clone();
        if let ArmStatus::Offline(d) = &snap.status {
            return Err(ArmCommandError::Offline(d.clone()));
        }
        let measured = snap.measured.ok_or_else(|| ArmCommandError::Offline("no joint reading".into()))?;
        let finished = Instant::now();
        Ok(MotionReport { commanded: u, measured, seconds: (finished - started).as_secs_f64(), started, finished })
    }

    /// Stops any motion where the arm is.
    pub async fn stop(&self) -> Result<(), ArmCommandError> {
        let (reply, rx) = oneshot::channel();
        self.send(ArmCommand::Stop { reply })?;
        rx.await.map_err(|_| ArmCommandError::Offline("the arm actor has stopped".into()))?
    }

    /// Stops the arm and ends the actor (used at shutdown).
    pub async fn shutdown(&self) {
        let _ = self.tx.send(ArmCommand::Shutdown).await;
    }
}

struct ArmActor {
    arm: Box<dyn Arm>,
    limits: JointLimits,
    state: watch::Sender<ArmSnapshot>,
    events: Events,
    /// The LED state asked for by the service ([`ArmHandle::set_indicator`]).
    indicator: Arc<AtomicU8>,
    /// What the LED was last set to on this link.
    led_sent: Option<LedState>,
    /// The backend's [`Arm::link_epoch`] at the last poll.
    epoch: Option<u64>,
}

/// A joint reading older than this while the arm is online means the joints cannot be
/// read: the LED shows the error colour.
const STALE_READING: Duration = Duration::from_secs(1);

fn led_code(s: LedState) -> u8 {
    match s {
        LedState::Idle => 0,
        LedState::Moving => 1,
        LedState::Learning => 2,
        LedState::Error => 3,
        LedState::Privacy => 4,
    }
}

fn led_from_code(c: u8) -> LedState {
    match c {
        1 => LedState::Moving,
        2 => LedState::Learning,
        3 => LedState::Error,
        4 => LedState::Privacy,
        _ => LedState::Idle,
    }
}

impl ArmActor {
    async fn run(mut self, mut rx: mpsc::Receiver<ArmCommand>, period: Duration) {
        let mut next_poll = Instant::now();
        loop {
            let cmd = tokio::select! {
                biased;
                c = rx.recv() => c,
                _ = tokio::time::sleep_until(next_poll) => {
                    self.poll();
                    next_poll = Instant::now() + period;
                    continue;
                }
            };
            match cmd {
                Some(ArmCommand::Move { u, speed, reply }) => {
                    let r = self.move_to(u, speed);
                    let _ = reply.send(r);
                }
                Some(ArmCommand::Stop { reply }) => {
                    let r = self.arm.stop().map_err(ArmCommandError::from);
                    self.poll();
                    let _ = reply.send(r);
                }
                Some(ArmCommand::Shutdown) | None => {
                    if let Err(e) = self.arm.stop() {
                        tracing::warn!("stopping the arm at shutdown: {e}");
                    }
                    return;
                }
            }
        }
    }

    fn move_to(&mut self, u: [f64; N_CONTROLLED], speed: u8) -> Result<u64, ArmCommandError> {
        let target = self.limits.target(&u)?;
        self.arm.send_target(&target, speed).map_err(|e| self.fail(e))?;
        let mut id = 0;
        self.state.send_modify(|s| {
            s.motion_id += 1;
            id = s.motion_id;
            s.commanded = Some(u);
            // Moving until a poll says otherwise, so a waiter never sees the old "stopped".
            s.moving = true;
            s.still_since = None;
        });
        self.poll();
        Ok(id)
    }

    /// Records an error; offline errors change the published status.
    fn fail(&mut self, e: ArmError) -> ArmCommandError {
        if let ArmError::Offline(d) = &e {
            self.set_status(ArmStatus::Offline(d.clone()));
        }
        ArmCommandError::from(e)
    }

    fn set_status(&mut self, status: ArmStatus) {
        let old = self.state.borrow().status.clone();
        if old != status {
            match &status {
                ArmStatus::Online => self.events.send(Event::ArmOnline),
                ArmStatus::Offline(d) => self.events.send(Event::ArmOffline { detail: d.clone() }),
            }
            self.state.send_modify(|s| s.status = status);
        }
    }

    /// Reads the joints. Whether the arm is online is the backend's call
    /// ([`Arm::status`]; the MyCobot driver's health rule): one failed read is logged and
    /// leaves the last reading (with its age) in place. While the arm is offline, and after
    /// it reconnected, the snapshot holds no reading until a new one comes.
    fn poll(&mut self) {
        let angles = self.arm.read_angles();
        let moving = self.arm.is_moving();
        let offline_error =
            [angles.as_ref().err(), moving.as_ref().err()].into_iter().flatten().find_map(|e| match e {
                ArmError::Offline(d) => Some(d.clone()),
                _ => None,
            });
        let status = match (self.arm.status(), offline_error) {
            (ArmStatus::Offline(d), _) => ArmStatus::Offline(d),
            (ArmStatus::Online, Some(d)) => ArmStatus::Offline(d),
            (ArmStatus::Online, None) => ArmStatus::Online,
        };
        for e in [angles.as_ref().err(), moving.as_ref().err()].into_iter().flatten() {
            if status == ArmStatus::Online {
                tracing::debug!("arm poll: {e}");
            }
        }
        let epoch = self.arm.link_epoch();
        let relinked = self.epoch.is_some_and(|e| e != epoch);
        self.epoch = Some(epoch);
        let now = Instant::now();
        self.set_status(status.clone());
        self.state.send_modify(|s| {
            if status != ArmStatus::Online || relinked {
                s.measured = None;
                s.measured_at = None;
                s.moving = false;
                s.still_since = None;
            }
            if status == ArmStatus::Online {
                if let Ok(a) = &angles {
                    s.measured = Some(*a);
                    s.measured_at = Some(now);
                }
                if let Ok(m) = &moving {
                    s.moving = *m;
                }
                // Still since the first poll that found the arm stopped at its target.
                s.still_since = match (s.moving, s.still_since) {
                    (true, _) => None,
                    (false, Some(t)) => Some(t),
                    (false, None) => s.commanded.map(|_| now),
                };
            }
            s.at = now;
        });
        self.show_led(&status);
    }

    /// Sets the LED to what the service asks for, moving over idle, error while the
    /// joints cannot be read; only when that changes (or the link is new).
    fn show_led(&mut self, status: &ArmStatus) {
        if *status != ArmStatus::Online {
            self.led_sent = None;
            return;
        }
        let snap = self.state.borrow().clone();
        let stale = snap.measured_at.is_none_or(|t| t.elapsed() > STALE_READING);
        let want = match led_from_code(self.indicator.load(Ordering::Relaxed)) {
            LedState::Privacy => LedState::Privacy,
            _ if stale => LedState::Error,
            LedState::Idle | LedState::Moving if snap.moving => LedState::Moving,
            other => other,
        };
        if self.led_sent != Some(want) {
            match self.arm.set_led(want) {
                Ok(()) => self.led_sent = Some(want),
                Err(e) => tracing::debug!("setting the LED: {e}"),
            }
        }
    }
}
