//! The MyCobot 280 serial driver.
//!
//! One worker thread owns the port. Callers talk to it through [`MyCobotHandle`] (cheap to
//! clone, blocking and async methods) or through [`MyCobotDriver`], which implements
//! [`Arm`]. The worker connects (open with RTS low, settle, read the firmware version,
//! power on, fresh mode), answers requests, notices a silent or vanished arm, and keeps
//! reconnecting with backoff until the arm is back.
//!
//! Where pymycobot waits 1.5 s and returns −1, this driver waits per command (motion is
//! fire-and-forget, reads wait `read_timeout_ms`), flushes stale input before each request,
//! accepts only a reply of the right command and length whose values are plausible, and
//! reports typed [`ArmError`]s.

use std::io::{self, Read, Write};
use std::sync::{mpsc, Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, SerialPort};

use super::codec::{self, Command, Decoder, Event, Reply, ReplyError, ReplyShape};
use super::config::MyCobotConfig;
use crate::arm::{
    Arm, ArmError, ArmStatus, JointLimits, JointTarget, LedState, LimitError, Range, MYCOBOT_HARD_LIMITS,
};

/// How far past the hardware limits a reading may be before it is treated as garbage:
/// servos overshoot a little, but a joint cannot read 30° beyond its stop.
const READING_MARGIN_DEG: f64 = 5.0;

/// Highest encoder count a servo reports (2048 is zero).
const ENCODER_MAX: i16 = 4096;

/// Silence after a frame that tells the line is quiet: a frame whose payload looks like
/// the start of another frame is trusted once nothing has followed it for this long. The
/// firmware writes a reply in one burst (17 bytes take 1.5 ms at 115200 baud); USB serial
/// adapters pass bytes on within a few ms.
const QUIET_GAP: Duration = Duration::from_millis(15);

/// What the worker should do with a command's reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyPolicy {
    /// Write and return (motion, LED, stop: older firmware does not answer stop).
    FireAndForget,
    /// Wait up to `ack_timeout_ms` for the status byte; a missing one is only logged.
    Ack,
    /// Wait up to `read_timeout_ms`; no reply is an error.
    Read,
}

/// The policy the driver applies to a command.
pub fn reply_policy(c: &Command) -> ReplyPolicy {
    use Command::*;
    match c {
        SendAngle { .. } | SendAngles { .. } | SendCoords { .. } | SetColor { .. } | Stop => ReplyPolicy::FireAndForget,
        PowerOn | PowerOff | ReleaseAllServos { .. } | FocusAllServos | SetFreshMode(_) => ReplyPolicy::Ack,
        GetModifyVersion
        | GetSystemVersion
        | GetBasicVersion
        | GetErrorInformation
        | IsPowerOn
        | GetAngles
        | GetCoords
        | IsInPosition { .. }
        | IsMoving
        | GetEncoder { .. }
        | GetEncoders => ReplyPolicy::Read,
    }
}

/// What the driver learned when it connected.
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectionInfo {
    pub port: String,
    pub baud: u32,
    /// Firmware version as `get_system_version` reports it (0x24 → 3.6).
    pub firmware: f64,
}

/// Counters for diagnostics (`gaze doctor`, logs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DriverStats {
    pub connects: u64,
    pub frames_written: u64,
    pub replies: u64,
    pub timeouts: u64,
    /// Well-formed frames for another command than the one awaited, skipped.
    pub other_replies: u64,
    /// Frames of the right command with a wrong length or implausible values.
    pub bad_replies: u64,
    pub skipped_bytes: u64,
    /// Motion requests refused by the driver's own limit check.
    pub refused_targets: u64,
}

#[derive(Debug)]
struct Shared {
    status: Mutex<ArmStatus>,
    info: Mutex<Option<ConnectionInfo>>,
    stats: Mutex<DriverStats>,
}

impl Shared {
    fn set_status(&self, s: ArmStatus) {
        let mut cur = self.status.lock().unwrap_or_else(|e| e.into_inner());
        if *cur != s {
            match &s {
                ArmStatus::Online => tracing::info!("mycobot online"),
                ArmStatus::Offline(why) => tracing::warn!("mycobot offline: {why}"),
            }
            *cur = s;
        }
    }

    fn stats(&self, f: impl FnOnce(&mut DriverStats)) {
        f(&mut self.stats.lock().unwrap_or_else(|e| e.into_inner()));
    }
}

#[derive(Debug)]
enum Op {
    Power(bool),
    Target([f64; 6], u8),
    Angles,
    Coords,
    Encoders,
    Moving,
    InPosition([f64; 6]),
    Stop,
    Led(LedState),
}

#[derive(Debug)]
enum Answer {
    Done,
    Angles([f64; 6]),
    Flag(bool),
    Counts([i16; 6]),
}

enum ReplyTx {
    Blocking(mpsc::SyncSender<Result<Answer, ArmError>>),
    Async(tokio::sync::oneshot::Sender<Result<Answer, ArmError>>),
}

struct Request {
    op: Op,
    /// Past this the caller has given up: the worker drops the request (a motion command
    /// must not be executed late behind the caller's back).
    deadline: Instant,
    reply: ReplyTx,
}

/// Cheap, cloneable handle to the driver's worker thread, usable from any thread and
/// from async code.
#[derive(Clone)]
pub struct MyCobotHandle {
    tx: mpsc::Sender<Request>,
    shared: Arc<Shared>,
    call_timeout: Duration,
    default_speed: u8,
}

impl MyCobotHandle {
    fn call(&self, op: Op) -> Result<Answer, ArmError> {
        let (tx, rx) = mpsc::sync_channel(1);
        let deadline = Instant::now() + self.call_timeout;
        self.tx
            .send(Request { op, deadline, reply: ReplyTx::Blocking(tx) })
            .map_err(|_| ArmError::Offline("driver thread has stopped".into()))?;
        match rx.recv_timeout(self.call_timeout + Duration::from_millis(50)) {
            Ok(r) => r,
            Err(mpsc::RecvTimeoutError::Timeout) => Err(ArmError::Timeout {
                command: "driver request (the worker is busy)",
                timeout_ms: self.call_timeout.as_millis() as u64,
            }),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                Err(ArmError::Offline("request dropped: the driver's deadline passed or it stopped".into()))
            }
        }
    }

    async fn call_async(&self, op: Op) -> Result<Answer, ArmError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let deadline = Instant::now() + self.call_timeout;
        self.tx
            .send(Request { op, deadline, reply: ReplyTx::Async(tx) })
            .map_err(|_| ArmError::Offline("driver thread has stopped".into()))?;
        match tokio::time::timeout(self.call_timeout + Duration::from_millis(50), rx).await {
            Ok(Ok(r)) => r,
            Ok(Err(_)) => Err(ArmError::Offline("request dropped: the driver's deadline passed or it stopped".into())),
            Err(_) => Err(ArmError::Timeout {
                command: "driver request (the worker is busy)",
                timeout_ms: self.call_timeout.as_millis() as u64,
            }),
        }
    }

    /// Online, or offline with the reason.
    pub fn status(&self) -> ArmStatus {
        self.shared.status.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// What the driver learned at its last successful connect.
    pub fn connection(&self) -> Option<ConnectionInfo> {
        self.shared.info.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Diagnostic counters.
    pub fn stats(&self) -> DriverStats {
        *self.shared.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The speed from configuration.
    pub fn default_speed(&self) -> u8 {
        self.default_speed
    }

    /// Powers the servos on or off.
    pub fn set_power(&self, on: bool) -> Result<(), ArmError> {
        self.call(Op::Power(on)).map(|_| ())
    }

    /// Writes a motion toward `target` (checked against the driver's own limits).
    pub fn send_target(&self, target: &JointTarget, speed: u8) -> Result<(), ArmError> {
        self.call(Op::Target(*target.angles(), speed)).map(|_| ())
    }

    /// Measured joint angles, degrees.
    pub fn read_angles(&self) -> Result<[f64; 6], ArmError> {
        match self.call(Op::Angles)? {
            Answer::Angles(a) => Ok(a),
            other => Err(unexpected(other)),
        }
    }

    /// Flange pose as the firmware computes it: x, y, z mm and rx, ry, rz degrees.
    pub fn read_coords(&self) -> Result<[f64; 6], ArmError> {
        match self.call(Op::Coords)? {
            Answer::Angles(a) => Ok(a),
            other => Err(unexpected(other)),
        }
    }

    /// Raw servo encoder counts (0–4096, 2048 = zero).
    pub fn read_encoders(&self) -> Result<[i16; 6], ArmError> {
        match self.call(Op::Encoders)? {
            Answer::Counts(c) => Ok(c),
            other => Err(unexpected(other)),
        }
    }

    /// Whether the arm is still moving.
    pub fn is_moving(&self) -> Result<bool, ArmError> {
        match self.call(Op::Moving)? {
            Answer::Flag(f) => Ok(f),
            other => Err(unexpected(other)),
        }
    }

    /// Whether the arm stands at `angles` (the firmware's own tolerance).
    pub fn is_in_position(&self, angles: &[f64; 6]) -> Result<bool, ArmError> {
        match self.call(Op::InPosition(*angles))? {
            Answer::Flag(f) => Ok(f),
            other => Err(unexpected(other)),
        }
    }

    /// Stops where the arm is.
    pub fn stop(&self) -> Result<(), ArmError> {
        self.call(Op::Stop).map(|_| ())
    }

    /// Shows a state on the status LED (no-op when the LED is disabled).
    pub fn set_led(&self, state: LedState) -> Result<(), ArmError> {
        self.call(Op::Led(state)).map(|_| ())
    }

    /// Async [`MyCobotHandle::read_angles`].
    pub async fn read_angles_async(&self) -> Result<[f64; 6], ArmError> {
        match self.call_async(Op::Angles).await? {
            Answer::Angles(a) => Ok(a),
            other => Err(unexpected(other)),
        }
    }

    /// Async [`MyCobotHandle::send_target`].
    pub async fn send_target_async(&self, target: &JointTarget, speed: u8) -> Result<(), ArmError> {
        self.call_async(Op::Target(*target.angles(), speed)).await.map(|_| ())
    }

    /// Async [`MyCobotHandle::is_moving`].
    pub async fn is_moving_async(&self) -> Result<bool, ArmError> {
        match self.call_async(Op::Moving).await? {
            Answer::Flag(f) => Ok(f),
            other => Err(unexpected(other)),
        }
    }

    /// Async [`MyCobotHandle::stop`].
    pub async fn stop_async(&self) -> Result<(), ArmError> {
        self.call_async(Op::Stop).await.map(|_| ())
    }
}

fn unexpected(a: Answer) -> ArmError {
    ArmError::BadReply { command: "driver", detail: format!("internal: unexpected answer {a:?}") }
}

/// The MyCobot 280 as an [`Arm`]. Dropping it (and every handle cloned from it) stops the
/// worker thread and closes the port.
pub struct MyCobotDriver {
    handle: MyCobotHandle,
    name: String,
}

impl MyCobotDriver {
    /// Validates `config` and starts the worker, which connects in the background: the
    /// driver reports [`ArmStatus::Offline`] until the arm has answered.
    pub fn spawn(config: MyCobotConfig) -> Result<MyCobotDriver, ArmError> {
        config.validate().map_err(ArmError::Offline)?;
        let shared = Arc::new(Shared {
            status: Mutex::new(ArmStatus::Offline("connecting".into())),
            info: Mutex::new(None),
            stats: Mutex::new(DriverStats::default()),
        });
        let (tx, rx) = mpsc::channel();
        // A request may wait behind one other request and a reconnect attempt (open plus
        // version read); the caller's bound covers that and no more.
        let call_timeout = Duration::from_millis(4 * config.read_timeout_ms + 2 * config.ack_timeout_ms + 500);
        let name = format!("mycobot {}", config.port());
        let handle = MyCobotHandle { tx, shared: shared.clone(), call_timeout, default_speed: config.speed };
        let worker = Worker::new(config, rx, shared);
        thread::Builder::new()
            .name("mycobot-serial".into())
            .spawn(move || worker.run())
            .map_err(|e| ArmError::Io(format!("cannot start the serial thread: {e}")))?;
        Ok(MyCobotDriver { handle, name })
    }

    /// Waits until the driver is online or `timeout` passes; returns the last status.
    pub fn wait_online(&self, timeout: Duration) -> ArmStatus {
        let end = Instant::now() + timeout;
        loop {
            let s = self.handle.status();
            if s == ArmStatus::Online || Instant::now() >= end {
                return s;
            }
            thread::sleep(Duration::from_millis(10));
        }
    }

    /// A cloneable handle to the same worker.
    pub fn handle(&self) -> MyCobotHandle {
        self.handle.clone()
    }
}

impl Arm for MyCobotDriver {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn set_power(&mut self, on: bool) -> Result<(), ArmError> {
        self.handle.set_power(on)
    }
    fn send_target(&mut self, target: &JointTarget, speed: u8) -> Result<(), ArmError> {
        self.handle.send_target(target, speed)
    }
    fn read_angles(&mut self) -> Result<[f64; 6], ArmError> {
        self.handle.read_angles()
    }
    fn is_moving(&mut self) -> Result<bool, ArmError> {
        self.handle.is_moving()
    }
    fn stop(&mut self) -> Result<(), ArmError> {
        self.handle.stop()
    }
    fn status(&self) -> ArmStatus {
        self.handle.status()
    }
    fn set_led(&mut self, state: LedState) -> Result<(), ArmError> {
        self.handle.set_led(state)
    }
    fn link_epoch(&self) -> u64 {
        self.handle.stats().connects
    }
}

/// Checks six angles for a `send_angles` frame against `limits` (joints 1–4 in their working
/// ranges, 5 and 6 at their hold angles) and the hardware limits, and converts them to wire
/// units such that the values on the wire, read back, satisfy the same check. Truncation
/// toward zero can move a value across a limit that is not a multiple of 0.01°; such a
/// value is moved one unit inward.
pub fn target_to_wire(limits: &JointLimits, angles: &[f64; 6]) -> Result<[i16; 6], LimitError> {
    let ranges = allowed_ranges(limits);
    let mut wire = [0i16; 6];
    for (j, (&v, r)) in angles.iter().zip(&ranges).enumerate() {
        if !v.is_finite() {
            return Err(LimitError::NotFinite { joint: j + 1, value: v });
        }
        let out_of_range = || LimitError::OutOfRange { joint: j + 1, value: v, min: r.min, max: r.max };
        if !r.contains(v) {
            return Err(out_of_range());
        }
        let mut w = codec::angle_to_wire(v).map_err(|_| out_of_range())?;
        if codec::wire_to_angle(w) < r.min {
            w = w.saturating_add(1);
        } else if codec::wire_to_angle(w) > r.max {
            w = w.saturating_sub(1);
        }
        if !r.contains(codec::wire_to_angle(w)) {
            return Err(out_of_range());
        }
        wire[j] = w;
    }
    Ok(wire)
}

/// Per joint, the range an angle written by the driver must lie in: joints 1–4 their working
/// range, 5 and 6 exactly their hold angle, all within the hardware limits.
pub fn allowed_ranges(limits: &JointLimits) -> [Range; 6] {
    let mut r = [Range::new(0.0, 0.0); 6];
    for j in 0..6 {
        let own = if j < 4 { limits.working[j] } else { Range::new(limits.hold[j - 4], limits.hold[j - 4]) };
        let hard = MYCOBOT_HARD_LIMITS[j];
        r[j] = Range::new(own.min.max(hard.min), own.max.min(hard.max));
    }
    r
}

/// Whether a frame the driver is about to write keeps every joint within `limits`. Every
/// write goes through this: a frame that moves the arm and cannot be checked is refused.
pub fn frame_within_limits(limits: &JointLimits, c: &Command) -> bool {
    let ranges = allowed_ranges(limits);
    match c {
        Command::SendAngles { angles, speed } => {
            *speed <= 100 && angles.iter().zip(&ranges).all(|(&w, r)| r.contains(codec::wire_to_angle(w)))
        }
        Command::SendAngle { joint, angle, speed } => {
            (1..=6).contains(joint)
                && *speed <= 100
                && ranges[*joint as usize - 1].contains(codec::wire_to_angle(*angle))
        }
        // Cartesian moves would need the firmware's inverse kinematics to check.
        Command::SendCoords { .. } => false,
        _ => true,
    }
}

/// What [`probe`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeReport {
    pub port: String,
    pub baud: u32,
    pub firmware: f64,
    /// `None` when the arm did not answer `is_power_on`.
    pub powered: Option<bool>,
    /// `None` when the reading was missing or implausible.
    pub angles: Option<[f64; 6]>,
    /// Why the angles could not be read, when they could not.
    pub angles_error: Option<String>,
}

/// Checks a configuration against the machine without moving the arm: the port exists and
/// opens, the firmware answers its version; power state and angles are read if it answers.
/// For `gaze doctor`. Fails if another program (or a running driver) holds the port.
pub fn probe(config: &MyCobotConfig) -> Result<ProbeReport, ArmError> {
    config.validate().map_err(ArmError::Offline)?;
    let mut link = Link::open(config)?;
    thread::sleep(config.settle());
    let firmware = link.firmware_version()?;
    let powered = match link.request(&Command::IsPowerOn)? {
        Some(Reply::Byte(b)) if b <= 1 => Some(b == 1),
        _ => None,
    };
    let (angles, angles_error) = match link.read_angles() {
        Ok(a) => (Some(a), None),
        Err(e) => (None, Some(e.to_string())),
    };
    Ok(ProbeReport { port: config.port().to_string(), baud: config.baud(), firmware, powered, angles, angles_error })
}

/// An open port plus the decoder and timeouts: request/response, no retry policy.
struct Link {
    port: Box<dyn SerialPort>,
    decoder: Decoder,
    read_timeout: Duration,
    ack_timeout: Duration,
    stats: DriverStats,
}

impl Link {
    fn open(config: &MyCobotConfig) -> Result<Link, ArmError> {
        let path = config.port();
        if !std::path::Path::new(path).exists() {
            return Err(ArmError::Offline(format!(
                "serial port {path} does not exist: is the arm plugged in and switched on? \
                 (list ports with `ls /dev/ttyUSB* /dev/ttyACM*`, then set arm.mycobot.port)"
            )));
        }
        let read_timeout = Duration::from_millis(config.read_timeout_ms);
        let mut port = serialport::new(path, config.baud()).timeout(read_timeout).open().map_err(|e| {
            let busy = e.description.contains("lock")
                || matches!(e.kind(), serialport::ErrorKind::Io(io::ErrorKind::ResourceBusy));
            if busy {
                return ArmError::PortBusy(format!(
                    "serial port {path} is held by another program: a running `gaze serve`, or a pymycobot script \
                     ({e})"
                ));
            }
            let hint = match e.kind() {
                serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied) => permission_hint(
                    std::fs::metadata(path).ok().map(|m| std::os::unix::fs::MetadataExt::gid(&m)),
                    &process_groups(),
                    in_container(),
                ),
                serialport::ErrorKind::NoDevice => " (is another program, e.g. a pymycobot script, using it?)".into(),
                _ => String::new(),
            };
            ArmError::Offline(format!("cannot open serial port {path}: {e}{hint}"))
        })?;
        // RTS low as pymycobot does: on the M5 board RTS drives the ESP32's reset/boot pins.
        // Pseudo-terminals and some adapters have no modem lines; that is not an error.
        if let Err(e) = port.write_request_to_send(false) {
            tracing::debug!("could not set RTS low on {path}: {e}");
        }
        Ok(Link {
            port,
            decoder: Decoder::new(),
            read_timeout,
            ack_timeout: Duration::from_millis(config.ack_timeout_ms),
            stats: DriverStats::default(),
        })
    }

    /// Writes `c` and, depending on its reply policy, waits for its reply. `Ok(None)` for
    /// fire-and-forget commands and for acknowledgements that did not come.
    fn request(&mut self, c: &Command) -> Result<Option<Reply>, ArmError> {
        // Stale bytes (late replies to earlier requests, noise) must not be taken as the
        // answer to this one.
        self.port.clear(ClearBuffer::Input).map_err(|e| io_error("flush", e.into()))?;
        self.decoder.clear();
        self.port.write_all(&c.encode()).map_err(|e| io_error(c.name(), e))?;
        self.port.flush().map_err(|e| io_error(c.name(), e))?;
        self.stats.frames_written += 1;
        let wait = match reply_policy(c) {
            ReplyPolicy::FireAndForget => return Ok(None),
            ReplyPolicy::Ack => self.ack_timeout,
            ReplyPolicy::Read => self.read_timeout,
        };
        if c.reply_shape() == ReplyShape::None {
            return Ok(None);
        }
        match self.await_reply(c, wait) {
            Err(ArmError::Timeout { .. }) if reply_policy(c) == ReplyPolicy::Ack => {
                tracing::debug!("no acknowledgement for {} within {} ms", c.name(), wait.as_millis());
                Ok(None)
            }
            r => r.map(Some),
        }
    }

    fn await_reply(&mut self, c: &Command, wait: Duration) -> Result<Reply, ArmError> {
        let deadline = Instant::now() + wait;
        let mut wrong: Option<ReplyError> = None;
        let mut buf = [0u8; 256];
        loop {
            while let Some(ev) = self.decoder.next_event() {
                match ev {
                    Event::Frame(f) => match Reply::decode(c.code(), &f) {
                        Ok(r) => {
                            self.stats.replies += 1;
                            return Ok(r);
                        }
                        Err(e @ ReplyError::OtherCommand { .. }) => {
                            self.stats.other_replies += 1;
                            tracing::debug!("skipped while awaiting {}: {e}", c.name());
                        }
                        Err(e) => {
                            self.stats.bad_replies += 1;
                            wrong = Some(e);
                        }
                    },
                    Event::Skipped { bytes, .. } => self.stats.skipped_bytes += bytes as u64,
                }
            }
            let now = Instant::now();
            if now >= deadline {
                // A frame held back only for what might follow it: nothing did.
                if self.decoder.awaiting_quiet() {
                    self.decoder.quiet();
                    continue;
                }
                return Err(match wrong {
                    Some(e) => ArmError::BadReply { command: c.name(), detail: e.to_string() },
                    None => {
                        self.stats.timeouts += 1;
                        ArmError::Timeout { command: c.name(), timeout_ms: wait.as_millis() as u64 }
                    }
                });
            }
            // A frame that a plausible one overlaps waits for the line to fall quiet (see
            // `codec::Decoder`): read briefly, and call it quiet when nothing comes.
            let doubtful = self.decoder.awaiting_quiet();
            let timeout = if doubtful { (deadline - now).min(QUIET_GAP) } else { deadline - now };
            self.port.set_timeout(timeout).map_err(|e| io_error("set timeout", e.into()))?;
            match self.port.read(&mut buf) {
                // A tty read of 0 bytes after poll said readable means the other end hung up.
                Ok(0) => return Err(ArmError::Io(format!("{}: the port was closed (hang-up)", c.name()))),
                Ok(n) => self.decoder.push(&buf[..n]),
                Err(e) if e.kind() == io::ErrorKind::TimedOut && doubtful => self.decoder.quiet(),
                Err(e) if e.kind() == io::ErrorKind::TimedOut || e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io_error(c.name(), e)),
            }
        }
    }

    fn firmware_version(&mut self) -> Result<f64, ArmError> {
        match self.request(&Command::GetSystemVersion)? {
            Some(Reply::Byte(b)) if b > 0 => Ok(b as f64 / 10.0),
            other => Err(ArmError::BadReply {
                command: "get_system_version",
                detail: format!("implausible version {other:?}"),
            }),
        }
    }

    fn read_six(&mut self, c: Command) -> Result<[i16; 6], ArmError> {
        match self.request(&c)? {
            Some(Reply::Six(v)) => Ok(v),
            other => Err(ArmError::BadReply { command: c.name(), detail: format!("unexpected reply {other:?}") }),
        }
    }

    fn read_angles(&mut self) -> Result<[f64; 6], ArmError> {
        let raw = self.read_six(Command::GetAngles)?;
        let a = raw.map(codec::wire_to_angle);
        for (j, (&v, hard)) in a.iter().zip(&MYCOBOT_HARD_LIMITS).enumerate() {
            if v < hard.min - READING_MARGIN_DEG || v > hard.max + READING_MARGIN_DEG {
                self.stats.bad_replies += 1;
                return Err(ArmError::BadReply {
                    command: "get_angles",
                    detail: format!(
                        "joint {} reads {v}°, outside what it can reach [{}, {}]",
                        j + 1,
                        hard.min,
                        hard.max
                    ),
                });
            }
        }
        Ok(a)
    }

    fn read_flag(&mut self, c: Command) -> Result<bool, ArmError> {
        match self.request(&c)? {
            Some(Reply::Byte(b @ (0 | 1))) => Ok(b == 1),
            other => {
                self.stats.bad_replies += 1;
                Err(ArmError::BadReply { command: c.name(), detail: format!("expected 0 or 1, got {other:?}") })
            }
        }
    }
}

/// Adds a link's counters to the shared ones and zeroes them.
fn merge_into(shared: &Shared, l: &mut DriverStats) {
    let l = std::mem::take(l);
    shared.stats(|s| {
        s.frames_written += l.frames_written;
        s.replies += l.replies;
        s.timeouts += l.timeouts;
        s.other_replies += l.other_replies;
        s.bad_replies += l.bad_replies;
        s.skipped_bytes += l.skipped_bytes;
    });
}

fn io_error(what: &str, e: io::Error) -> ArmError {
    ArmError::Io(format!("{what}: {e}"))
}

/// Whether an error means the link is gone (reopen at once) rather than one bad exchange.
fn is_link_loss(e: &ArmError) -> bool {
    matches!(e, ArmError::Io(_))
}

/// How often the worker looks for a missing port to appear.
const PORT_WATCH: Duration = Duration::from_millis(100);

/// The driver's one health rule. The link is lost, and the arm reported offline, when
/// - the port fails (an I/O error or hang-up: at once), or
/// - `max_failures` exchanges in a row failed (timeouts, implausible replies), or
/// - one command failed `max_failures` times in a row, whatever others answered meanwhile
///   (an arm whose `is_moving` answers while its angles are unreadable is not healthy).
///
/// A single failure is only counted: the caller gets its error, the arm stays online.
#[derive(Debug, Default)]
struct Health {
    in_a_row: u32,
    per_command: std::collections::BTreeMap<u8, u32>,
}

impl Health {
    fn answered(&mut self, code: u8) {
        self.in_a_row = 0;
        self.per_command.remove(&code);
    }

    /// Counts a failure; returns why the link counts as lost, if it does now.
    fn failed(&mut self, code: u8, max: u32) -> Option<String> {
        self.in_a_row += 1;
        let n = {
            let n = self.per_command.entry(code).or_insert(0);
            *n += 1;
            *n
        };
        if self.in_a_row >= max {
            Some(format!("{} failed exchanges in a row", self.in_a_row))
        } else if n >= max {
            Some(format!("{} failed {n} times in a row while other requests were answered", codec::command_name(code)))
        } else {
            None
        }
    }
}

/// Whether an error counts toward `max_failures`.
fn is_exchange_failure(e: &ArmError) -> bool {
    matches!(e, ArmError::Timeout { .. } | ArmError::BadReply { .. })
}

enum Conn {
    /// `port_missing`: the device path did not exist when the link went down; the worker
    /// then watches for it and retries as soon as it appears.
    Down {
        retry_at: Instant,
        reason: String,
        port_missing: bool,
    },
    Settling {
        link: Link,
        until: Instant,
    },
    Up {
        link: Link,
    },
}

struct Worker {
    cfg: MyCobotConfig,
    rx: mpsc::Receiver<Request>,
    shared: Arc<Shared>,
    conn: Conn,
    backoff: Duration,
    health: Health,
    last_exchange: Instant,
    powered: bool,
    led: Option<LedState>,
}

impl Worker {
    fn new(cfg: MyCobotConfig, rx: mpsc::Receiver<Request>, shared: Arc<Shared>) -> Worker {
        let backoff = Duration::from_millis(cfg.reconnect.initial_ms);
        Worker {
            cfg,
            rx,
            shared,
            conn: Conn::Down { retry_at: Instant::now(), reason: "connecting".into(), port_missing: false },
            backoff,
            health: Health::default(),
            last_exchange: Instant::now(),
            powered: false,
            led: None,
        }
    }

    fn run(mut self) {
        loop {
            self.advance_connection();
            let now = Instant::now();
            let wake = match &self.conn {
                Conn::Down { retry_at, port_missing: true, .. } => (*retry_at).min(now + PORT_WATCH),
                Conn::Down { retry_at, .. } => *retry_at,
                Conn::Settling { until, .. } => *until,
                Conn::Up { .. } if self.cfg.heartbeat_ms > 0 => {
                    self.last_exchange + Duration::from_millis(self.cfg.heartbeat_ms)
                }
                Conn::Up { .. } => now + Duration::from_secs(3600),
            };
            match self.rx.recv_timeout(wake.saturating_duration_since(now)) {
                Ok(req) => self.serve(req),
                Err(mpsc::RecvTimeoutError::Timeout) => self.heartbeat(),
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
        tracing::debug!("mycobot driver stopped; closing {}", self.cfg.port());
    }

    /// Opens the port when a retry is due, and runs the connect sequence once settled.
    fn advance_connection(&mut self) {
        let now = Instant::now();
        let appeared = || std::path::Path::new(self.cfg.port()).exists();
        match &self.conn {
            Conn::Down { retry_at, port_missing, .. } if now >= *retry_at || (*port_missing && appeared()) => {
                match Link::open(&self.cfg) {
                    Ok(link) => self.conn = Conn::Settling { link, until: now + self.cfg.settle() },
                    Err(e) => self.down(e.to_string()),
                }
            }
            Conn::Settling { until, .. } if now >= *until => {
                let Conn::Settling { link, .. } = std::mem::replace(
                    &mut self.conn,
                    Conn::Down { retry_at: now, reason: String::new(), port_missing: false },
                ) else {
                    unreachable!()
                };
                self.handshake(link);
            }
            _ => {}
        }
    }

    fn handshake(&mut self, mut link: Link) {
        let result = (|| {
            // The first request after a reset may meet a half-booted board: one retry.
            let firmware = link.firmware_version().or_else(|_| link.firmware_version())?;
            link.request(&Command::PowerOn)?;
            link.request(&Command::SetFreshMode(true))?;
            if self.cfg.led.enabled {
                let [r, g, b] = self.cfg.led.color(LedState::Idle);
                link.request(&Command::SetColor { r, g, b })?;
            }
            Ok::<f64, ArmError>(firmware)
        })();
        self.merge_stats(&mut link);
        match result {
            Ok(firmware) => {
                *self.shared.info.lock().unwrap_or_else(|e| e.into_inner()) =
                    Some(ConnectionInfo { port: self.cfg.port().to_string(), baud: self.cfg.baud(), firmware });
                self.shared.stats(|s| s.connects += 1);
                tracing::info!("mycobot on {} at {} baud, firmware {firmware}", self.cfg.port(), self.cfg.baud());
                self.conn = Conn::Up { link };
                self.backoff = Duration::from_millis(self.cfg.reconnect.initial_ms);
                self.health = Health::default();
                self.powered = true;
                self.led = self.cfg.led.enabled.then_some(LedState::Idle);
                self.last_exchange = Instant::now();
                self.shared.set_status(ArmStatus::Online);
            }
            Err(e) => {
                let hint = match &e {
                    ArmError::Timeout { .. } => format!(
                        " (is the arm switched on, is the baud rate {} right for this board, \
                         and is the firmware's serial mode (Transponder/USB UART) selected?)",
                        self.cfg.baud()
                    ),
                    _ => String::new(),
                };
                self.down(format!("connected to {} but the handshake failed: {e}{hint}", self.cfg.port()));
            }
        }
    }

    /// Drops the link and schedules a reconnect with exponential backoff: up to
    /// `reconnect.max_ms` while the port is missing (it is watched, and tried the moment
    /// it appears), up to `reconnect.max_ms_port_present` while it exists (an arm switched
    /// off and on again, or a board that is still booting, answers any moment).
    fn down(&mut self, reason: String) {
        let port_missing = !std::path::Path::new(self.cfg.port()).exists();
        let cap = if port_missing { self.cfg.reconnect.max_ms } else { self.cfg.reconnect.max_ms_port_present };
        let delay = self.backoff.min(Duration::from_millis(cap));
        let retry_at = Instant::now() + delay;
        self.backoff = (self.backoff * 2).min(Duration::from_millis(self.cfg.reconnect.max_ms));
        self.shared.set_status(ArmStatus::Offline(format!("{reason}; retrying")));
        self.conn = Conn::Down { retry_at, reason, port_missing };
        self.led = None;
    }

    fn merge_stats(&self, link: &mut Link) {
        merge_into(&self.shared, &mut link.stats);
    }

    fn merge_stats_up(&mut self) {
        if let Conn::Up { link } = &mut self.conn {
            merge_into(&self.shared, &mut link.stats);
        }
    }

    fn heartbeat(&mut self) {
        if !matches!(self.conn, Conn::Up { .. }) || self.cfg.heartbeat_ms == 0 {
            return;
        }
        if self.last_exchange.elapsed() < Duration::from_millis(self.cfg.heartbeat_ms) {
            return;
        }
        let _ = self.exchange(codec::cmd::IS_POWER_ON, |link| link.read_flag(Command::IsPowerOn));
    }

    /// Runs one exchange of command `code` on the live link and applies the health rule
    /// ([`Health`]) to its result.
    fn exchange<T>(&mut self, code: u8, f: impl FnOnce(&mut Link) -> Result<T, ArmError>) -> Result<T, ArmError> {
        let Conn::Up { link } = &mut self.conn else {
            return Err(self.offline_error());
        };
        let r = f(link);
        self.merge_stats_up();
        self.last_exchange = Instant::now();
        match &r {
            Ok(_) => self.health.answered(code),
            Err(e) if is_link_loss(e) => self.down(format!("lost the serial link: {e}")),
            Err(e) if is_exchange_failure(e) => {
                if let Some(why) = self.health.failed(code, self.cfg.max_failures) {
                    self.down(format!("{why}, last: {e}"));
                }
            }
            Err(_) => {}
        }
        r
    }

    fn offline_error(&self) -> ArmError {
        match &self.conn {
            Conn::Down { reason, .. } => ArmError::Offline(format!("{reason}; retrying")),
            Conn::Settling { .. } => ArmError::Offline("connecting: waiting for the board to start".into()),
            Conn::Up { .. } => ArmError::Offline("connected".into()),
        }
    }

    fn serve(&mut self, req: Request) {
        if Instant::now() > req.deadline {
            tracing::debug!("dropping {:?}: its caller has given up", req.op);
            return;
        }
        let result = self.execute(req.op);
        match req.reply {
            ReplyTx::Blocking(tx) => {
                let _ = tx.try_send(result);
            }
            ReplyTx::Async(tx) => {
                let _ = tx.send(result);
            }
        }
    }

    fn execute(&mut self, op: Op) -> Result<Answer, ArmError> {
        if let Op::Target(angles, _) = &op {
            // Refuse before anything else, even offline: a bad target is the caller's bug.
            if let Err(e) = self.check_target(angles) {
                self.shared.stats(|s| s.refused_targets += 1);
                return Err(e.into());
            }
        }
        if !matches!(self.conn, Conn::Up { .. }) {
            return Err(self.offline_error());
        }
        match op {
            Op::Power(on) => {
                let c = if on { Command::PowerOn } else { Command::PowerOff };
                self.exchange(c.code(), |l| l.request(&c))?;
                self.powered = on;
                Ok(Answer::Done)
            }
            Op::Target(angles, speed) => {
                if !self.powered {
                    return Err(ArmError::PoweredOff);
                }
                let wire = target_to_wire(&self.cfg.limits, &angles)?;
                let c = Command::SendAngles { angles: wire, speed: speed.clamp(1, 100) };
                self.write_checked(c)
            }
            Op::Angles => self.exchange(codec::cmd::GET_ANGLES, |l| l.read_angles()).map(Answer::Angles),
            Op::Coords => self
                .exchange(codec::cmd::GET_COORDS, |l| l.read_six(Command::GetCoords))
                .map(|w| Answer::Angles(codec::wire_to_coords(&w))),
            Op::Encoders => self
                .exchange(codec::cmd::GET_ENCODERS, |l| {
                    let c = l.read_six(Command::GetEncoders)?;
                    if c.iter().any(|&v| !(0..=ENCODER_MAX).contains(&v)) {
                        l.stats.bad_replies += 1;
                        return Err(ArmError::BadReply {
                            command: "get_encoders",
                            detail: format!("counts {c:?} outside 0–{ENCODER_MAX}"),
                        });
                    }
                    Ok(c)
                })
                .map(Answer::Counts),
            Op::Moving => self.exchange(codec::cmd::IS_MOVING, |l| l.read_flag(Command::IsMoving)).map(Answer::Flag),
            Op::InPosition(a) => {
                let c = Command::is_in_position(&a, false).map_err(|e| ArmError::BadReply {
                    command: "is_in_position",
                    detail: format!("cannot encode {a:?}: {e}"),
                })?;
                self.exchange(c.code(), |l| l.read_flag(c)).map(Answer::Flag)
            }
            Op::Stop => self.write_checked(Command::Stop),
            Op::Led(state) => {
                if !self.cfg.led.enabled || self.led == Some(state) {
                    return Ok(Answer::Done);
                }
                let [r, g, b] = self.cfg.led.color(state);
                self.write_checked(Command::SetColor { r, g, b })?;
                self.led = Some(state);
                Ok(Answer::Done)
            }
        }
    }

    /// The driver's own limit check on a requested target: joints 1–4 in the configured
    /// working ranges, joints 5 and 6 at the configured hold angles.
    fn check_target(&self, angles: &[f64; 6]) -> Result<(), LimitError> {
        target_to_wire(&self.cfg.limits, angles).map(|_| ())
    }

    /// The one place motion frames are written: the frame is checked again as it will go out.
    fn write_checked(&mut self, c: Command) -> Result<Answer, ArmError> {
        if !frame_within_limits(&self.cfg.limits, &c) {
            self.shared.stats(|s| s.refused_targets += 1);
            let detail = match &c {
                Command::SendAngles { angles, .. } => {
                    target_to_wire(&self.cfg.limits, &angles.map(codec::wire_to_angle)).err().map(|e| e.to_string())
                }
                _ => None,
            };
            return Err(ArmError::Offline(format!(
                "refused to write {}: {} (driver bug; nothing was sent)",
                c.name(),
                detail.unwrap_or_else(|| "it cannot be checked against the joint limits".into())
            )));
        }
        self.exchange(c.code(), |l| l.request(&c)).map(|_| Answer::Done)
    }
}

/// Whether this process runs in the container image (its `GAZE_CONTAINER=1`) or another
/// container (Docker's `/.dockerenv`, Podman's `/run/.containerenv`).
pub fn in_container() -> bool {
    std::env::var_os("GAZE_CONTAINER").is_some_and(|v| v == "1")
        || std::path::Path::new("/.dockerenv").exists()
        || std::path::Path::new("/run/.containerenv").exists()
}

/// The process's effective gid and supplementary groups.
fn process_groups() -> Vec<u32> {
    // SAFETY: getgroups with size 0 returns the count; then it fills at most `n` entries of a
    // buffer that long.
    let mut groups = unsafe {
        let n = libc::getgroups(0, std::ptr::null_mut());
        let mut g = vec![0 as libc::gid_t; n.max(0) as usize];
        let got = libc::getgroups(n, g.as_mut_ptr());
        g.truncate(got.max(0) as usize);
        g
    };
    // SAFETY: getegid cannot fail.
    groups.push(unsafe { libc::getegid() });
    groups.sort_unstable();
    groups.dedup();
    groups
}

/// What to do about a serial port this process may not open: on a machine, join the port's
/// group; in a container, give the container that group (a `--user uid:gid` drops the
/// image's dialout group, issue 38).
fn permission_hint(port_gid: Option<u32>, groups: &[u32], container: bool) -> String {
    let list = groups.iter().map(u32::to_string).collect::<Vec<_>>().join(", ");
    match (container, port_gid) {
        (true, Some(gid)) if !groups.contains(&gid) => format!(
            " (no permission: the port belongs to group {gid} and this container's process has groups {list}; \
             start the container with `--group-add {gid}` (compose: group_add: [\"{gid}\"]), and without a \
             `--user`/`user:` that names a group, which drops the image's dialout group)"
        ),
        (true, _) => format!(
            " (no permission, though the process has groups {list}: check the device's mode on the host, \
             e.g. `ls -l` it; a udev rule may give it 0600)"
        ),
        (false, Some(gid)) if !groups.contains(&gid) => format!(
            " (no permission: the port belongs to group {gid}, which your user is not in; add your user to it \
             (usually `dialout`: sudo usermod -aG dialout $USER) and log in again)"
        ),
        (false, _) => " (no permission: add your user to the `dialout` group and log in again)".into(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_refused_port_says_what_to_do_where_gaze_runs() {
        // In the container, as `--user 10001:10001` leaves it: only its own group.
        let h = super::permission_hint(Some(20), &[10001], true);
        assert!(h.contains("--group-add 20") && h.contains("group_add") && !h.contains("usermod"), "{h}");
        // On a machine: the group to join.
        let h = super::permission_hint(Some(20), &[1000], false);
        assert!(h.contains("dialout") && h.contains("log in again") && !h.contains("--group-add"), "{h}");
        // In the group and still refused: the device's own mode.
        assert!(super::permission_hint(Some(20), &[20, 10001], true).contains("mode"));
    }

    use super::*;

    #[test]
    fn wire_values_stay_inside_non_integral_limits() {
        let mut limits = JointLimits::default();
        limits.working[0] = Range::new(10.005, 20.0);
        let w = target_to_wire(&limits, &[10.005, 0.0, -1.0, -1.0, 0.0, 0.0]).unwrap();
        assert_eq!(w[0], 1001, "10.005 truncates to 10.00 < min, moved inward");
        assert!(target_to_wire(&limits, &[10.0, 0.0, -1.0, -1.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn held_joints_must_match_configuration() {
        let limits = JointLimits::default();
        let e = target_to_wire(&limits, &[0.0, 0.0, -1.0, -1.0, 5.0, 0.0]).unwrap_err();
        assert!(matches!(e, LimitError::OutOfRange { joint: 5, .. }), "{e:?}");
        assert!(target_to_wire(&limits, &[0.0, 46.0, -1.0, -1.0, 0.0, 0.0]).is_err());
        assert!(target_to_wire(&limits, &[f64::NAN, 0.0, -1.0, -1.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn cartesian_moves_are_never_written() {
        let c = Command::send_coords_mm(&[150.0, 0.0, 200.0, 0.0, 0.0, 0.0], 50, 0).unwrap();
        assert!(!frame_within_limits(&JointLimits::default(), &c));
        let c = Command::send_angle_deg(2, 60.0, 50).unwrap();
        assert!(!frame_within_limits(&JointLimits::default(), &c));
    }

    #[test]
    fn reply_policy_waits_only_for_reads() {
        assert_eq!(reply_policy(&Command::GetAngles), ReplyPolicy::Read);
        assert_eq!(reply_policy(&Command::SendAngles { angles: [0; 6], speed: 1 }), ReplyPolicy::FireAndForget);
        assert_eq!(reply_policy(&Command::PowerOn), ReplyPolicy::Ack);
    }
}
