//! A MyCobot 280 firmware emulator on a pseudo-terminal, for tests and for trying the
//! driver (and the daemon) without an arm: `gaze emulate mycobot`.
//!
//! It parses request frames, tracks joint targets, moves toward them at the commanded
//! speed and answers reads from its state. A control handle turns on faults: silence,
//! late replies, garbage before replies, truncated replies, babbling, and port loss.
//!
//! The device path it hands out is a symlink to the pseudo-terminal's slave. Port loss
//! closes the pseudo-terminal and removes the symlink, the way a USB adapter's device node
//! vanishes when unplugged; "replugging" opens a fresh pseudo-terminal behind the same
//! symlink, the way udev recreates `/dev/serial/by-id/…`.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::poll::{poll, PollFd, PollFlags};
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::codec::{self, cmd, Command, Decoder, Reply};
use crate::arm::MYCOBOT_HARD_LIMITS;
use crate::kinematics::{deg6_to_rad, ArmModel};

/// Fault knobs. All off by default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Parse requests but never answer.
    pub silent: bool,
    /// Delay every reply by this many ms.
    pub late_ms: u64,
    /// Put noise (bad headers, a truncated copy of the reply, a reply for another
    /// command) before every reply.
    pub garbage: bool,
    /// Send only the first part of every reply.
    pub truncate: bool,
    /// Emit a steady stream of noise and no replies (a babbling servo bus).
    pub babble: bool,
    /// Drop this many of the next replies (one lost reply, or a few), then answer again.
    pub drop_next: u32,
    /// Never answer these command bytes (e.g. `get_angles` unreadable while `is_moving`
    /// answers).
    pub mute: Vec<u8>,
}

/// How to start an emulator.
#[derive(Debug, Clone)]
pub struct EmulatorOptions {
    /// Where to create the device symlink; `None`: a fresh temporary directory.
    pub link: Option<PathBuf>,
    /// Firmware version × 10 reported by `get_system_version`.
    pub firmware_x10: u8,
    /// Patch number reported by `get_modify_version`.
    pub modify_version: u8,
    /// The M5 base's firmware version × 10, reported by `get_basic_version`.
    pub basic_version_x10: u8,
    /// Joint speed at speed 100, degrees per second.
    pub max_speed_dps: f64,
    /// Joint angles at start, degrees.
    pub initial_angles: [f64; 6],
    /// Faults active from the start.
    pub faults: Faults,
    /// Seed of the noise generator.
    pub seed: u64,
}

impl Default for EmulatorOptions {
    fn default() -> Self {
        EmulatorOptions {
            link: None,
            firmware_x10: 0x24,
            modify_version: 1,
            basic_version_x10: 10,
            max_speed_dps: 160.0,
            initial_angles: [0.0; 6],
            faults: Faults::default(),
            seed: 280,
        }
    }
}

/// The emulated arm's state, as tests can inspect it.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmState {
    pub angles: [f64; 6],
    pub targets: [f64; 6],
    /// Current joint speed, degrees per second.
    pub speed_dps: f64,
    pub powered: bool,
    /// Servos released (limp) by `release_all_servos`.
    pub released: bool,
    pub fresh_mode: Option<bool>,
    /// Last colour `set_color` wrote.
    pub led: Option<[u8; 3]>,
    /// Motion frames with an angle beyond the hardware limits (the real firmware's
    /// behaviour there is unspecified; the emulator ignores such frames).
    pub limit_violations: u64,
    /// Frames that did not parse as a known request.
    pub bad_frames: u64,
    /// Requests answered.
    pub replies: u64,
}

struct Inner {
    faults: Mutex<Faults>,
    state: Mutex<ArmState>,
    received: Mutex<Vec<u8>>,
    plugged: AtomicBool,
    stop: AtomicBool,
    /// Bumped each time a pseudo-terminal is opened.
    generation: AtomicU64,
    pty_name: Mutex<Option<PathBuf>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Cloneable control and inspection handle of a running emulator.
#[derive(Clone)]
pub struct EmulatorControl {
    inner: Arc<Inner>,
}

impl EmulatorControl {
    /// Replaces all fault knobs.
    pub fn set_faults(&self, f: Faults) {
        *lock(&self.inner.faults) = f;
    }
    /// The fault knobs now.
    pub fn faults(&self) -> Faults {
        lock(&self.inner.faults).clone()
    }
    pub fn set_silent(&self, on: bool) {
        lock(&self.inner.faults).silent = on;
    }
    pub fn set_late_ms(&self, ms: u64) {
        lock(&self.inner.faults).late_ms = ms;
    }
    pub fn set_garbage(&self, on: bool) {
        lock(&self.inner.faults).garbage = on;
    }
    pub fn set_truncate(&self, on: bool) {
        lock(&self.inner.faults).truncate = on;
    }
    pub fn set_babble(&self, on: bool) {
        lock(&self.inner.faults).babble = on;
    }
    /// Drops the next `n` replies.
    pub fn drop_next_replies(&self, n: u32) {
        lock(&self.inner.faults).drop_next = n;
    }
    /// Stops answering command byte `code` (`None`: answers everything again).
    pub fn set_mute(&self, code: Option<u8>) {
        lock(&self.inner.faults).mute = code.into_iter().collect();
    }
    /// Closes the pseudo-terminal and removes the device path (USB unplugged).
    pub fn unplug(&self) {
        self.inner.plugged.store(false, Ordering::SeqCst);
    }
    /// Opens a fresh pseudo-terminal behind the same device path (plugged back in).
    pub fn replug(&self) {
        self.inner.plugged.store(true, Ordering::SeqCst);
    }
    /// Waits until the emulator thread has acted on the last unplug/replug.
    pub fn wait_plug_settled(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            let want = self.inner.plugged.load(Ordering::SeqCst);
            if lock(&self.inner.pty_name).is_some() == want {
                return true;
            }
            thread::sleep(Duration::from_millis(2));
        }
        false
    }
    /// How many pseudo-terminals have been opened (1 + number of replugs acted on).
    pub fn generation(&self) -> u64 {
        self.inner.generation.load(Ordering::SeqCst)
    }
    /// The pseudo-terminal behind the device path now (`None` while unplugged).
    pub fn pty_name(&self) -> Option<PathBuf> {
        lock(&self.inner.pty_name).clone()
    }
    /// A snapshot of the arm's state.
    pub fn state(&self) -> ArmState {
        lock(&self.inner.state).clone()
    }
    /// Puts the joints somewhere directly (as if moved by hand).
    pub fn set_angles(&self, angles: [f64; 6]) {
        let mut s = lock(&self.inner.state);
        s.angles = angles;
        s.targets = angles;
    }
    /// Every byte received since start (or the last [`EmulatorControl::take_received`]).
    pub fn received(&self) -> Vec<u8> {
        lock(&self.inner.received).clone()
    }
    /// Every byte received, clearing the record.
    pub fn take_received(&self) -> Vec<u8> {
        std::mem::take(&mut *lock(&self.inner.received))
    }
}

/// A running emulator. Dropping it stops the thread and removes the device path.
pub struct Emulator {
    control: EmulatorControl,
    path: PathBuf,
    temp_dir: Option<PathBuf>,
    thread: Option<JoinHandle<()>>,
}

static NEXT_ID: AtomicU64 = AtomicU64::new(0);

impl Emulator {
    /// Opens a pseudo-terminal, creates the device symlink and starts answering. Returns
    /// the emulator and the device path to give the driver.
    pub fn spawn(opts: EmulatorOptions) -> io::Result<(Emulator, PathBuf)> {
        let (path, temp_dir) = match &opts.link {
            Some(p) => (p.clone(), None),
            None => {
                let dir = std::env::temp_dir().join(format!(
                    "gaze-mycobot-emu-{}-{}",
                    std::process::id(),
                    NEXT_ID.fetch_add(1, Ordering::SeqCst)
                ));
                std::fs::create_dir_all(&dir)?;
                (dir.join("ttyMYCOBOT"), Some(dir))
            }
        };
        let inner = Arc::new(Inner {
            faults: Mutex::new(opts.faults.clone()),
            state: Mutex::new(ArmState {
                angles: opts.initial_angles,
                targets: opts.initial_angles,
                speed_dps: opts.max_speed_dps * 0.5,
                powered: false,
                released: false,
                fresh_mode: None,
                led: None,
                limit_violations: 0,
                bad_frames: 0,
                replies: 0,
            }),
            received: Mutex::new(Vec::new()),
            plugged: AtomicBool::new(true),
            stop: AtomicBool::new(false),
            generation: AtomicU64::new(0),
            pty_name: Mutex::new(None),
        });
        // Open the first pseudo-terminal here so that errors reach the caller and the path
        // exists when `spawn` returns.
        let pty = Pty::open(&path)?;
        *lock(&inner.pty_name) = Some(pty.name.clone());
        inner.generation.store(1, Ordering::SeqCst);
        let control = EmulatorControl { inner: inner.clone() };
        let mut firmware = Firmware::new(opts, inner);
        let link = path.clone();
        let thread = thread::Builder::new().name("mycobot-emulator".into()).spawn(move || firmware.run(pty, link))?;
        Ok((Emulator { control, path: path.clone(), temp_dir, thread: Some(thread) }, path))
    }

    /// The control and inspection handle.
    pub fn control(&self) -> EmulatorControl {
        self.control.clone()
    }

    /// The device path (a symlink to the current pseudo-terminal).
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.control.inner.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(dir) = &self.temp_dir {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

/// One pseudo-terminal pair and the symlink pointing at its slave.
struct Pty {
    master: OwnedFd,
    /// Held open so the master does not read EIO while no client has the port open.
    _slave: OwnedFd,
    name: PathBuf,
    link: PathBuf,
}

impl Pty {
    fn open(link: &Path) -> io::Result<Pty> {
        let r = nix::pty::openpty(None, None)?;
        // SAFETY: openpty just returned these descriptors and nothing else owns them.
        let (master, slave) = unsafe { (OwnedFd::from_raw_fd(r.master), OwnedFd::from_raw_fd(r.slave)) };
        // Raw line discipline from the start: until a client configures the port, the
        // default one would translate CR/LF and echo.
        let mut t = tcgetattr(slave.as_raw_fd())?;
        cfmakeraw(&mut t);
        tcsetattr(slave.as_raw_fd(), SetArg::TCSANOW, &t)?;
        // A full slave input queue (nobody reading) must not block the emulator.
        fcntl(master.as_raw_fd(), FcntlArg::F_SETFL(OFlag::O_NONBLOCK))?;
        let name = nix::unistd::ttyname(slave.as_raw_fd())?;
        if std::fs::symlink_metadata(link).is_ok() {
            if std::fs::symlink_metadata(link)?.file_type().is_symlink() {
                std::fs::remove_file(link)?;
            } else {
                return Err(io::Error::new(
                    io::ErrorKind::AlreadyExists,
                    format!("{} exists and is not a symlink; choose another --link path", link.display()),
                ));
            }
        }
        std::os::unix::fs::symlink(&name, link)?;
        Ok(Pty { master, _slave: slave, name, link: link.to_path_buf() })
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        if std::fs::read_link(&self.link).ok().as_deref() == Some(self.name.as_path()) {
            let _ = std::fs::remove_file(&self.link);
        }
    }
}

struct Firmware {
    opts: EmulatorOptions,
    inner: Arc<Inner>,
    decoder: Decoder,
    outbox: Vec<(Instant, Vec<u8>)>,
    rng: ChaCha8Rng,
    model: ArmModel,
    last_tick: Instant,
}

impl Firmware {
    fn new(opts: EmulatorOptions, inner: Arc<Inner>) -> Firmware {
        let rng = ChaCha8Rng::seed_from_u64(opts.seed);
        Firmware {
            opts,
            inner,
            decoder: Decoder::requests(),
            outbox: Vec::new(),
            rng,
            model: ArmModel::default(),
            last_tick: Instant::now(),
        }
    }

    fn run(&mut self, first: Pty, link: PathBuf) {
        let mut pty = Some(first);
        let mut buf = [0u8; 512];
        while !self.inner.stop.load(Ordering::SeqCst) {
            let want = self.inner.plugged.load(Ordering::SeqCst);
            if !want && pty.is_some() {
                pty = None;
                self.outbox.clear();
                self.decoder.clear();
                *lock(&self.inner.pty_name) = None;
            } else if want && pty.is_none() {
                match Pty::open(&link) {
                    Ok(p) => {
                        *lock(&self.inner.pty_name) = Some(p.name.clone());
                        self.inner.generation.fetch_add(1, Ordering::SeqCst);
                        pty = Some(p);
                    }
                    Err(e) => tracing::warn!("emulator cannot reopen its pseudo-terminal: {e}"),
                }
            }
            if let Some(p) = &pty {
                let fd = p.master.as_raw_fd();
                let mut fds = [PollFd::new(fd, PollFlags::POLLIN)];
                if matches!(poll(&mut fds, 2), Ok(n) if n > 0) {
                    match nix::unistd::read(fd, &mut buf) {
                        Ok(n) if n > 0 => self.receive(&buf[..n]),
                        _ => {}
                    }
                }
                self.tick();
                self.emit(fd);
            } else {
                thread::sleep(Duration::from_millis(2));
                self.tick();
            }
        }
    }

    fn receive(&mut self, bytes: &[u8]) {
        lock(&self.inner.received).extend_from_slice(bytes);
        self.decoder.push(bytes);
        while let Some(frame) = self.decoder.next_frame() {
            let reply = match Command::parse(&frame) {
                Ok(c) => Some(self.apply(&c).to_frame(c.code()).encode()),
                Err(e) => {
                    tracing::debug!("emulator: unparsed frame {frame:?}: {e}");
                    lock(&self.inner.state).bad_frames += 1;
                    None
                }
            };
            if let Some(r) = reply {
                self.queue_reply(r, frame.cmd);
            }
        }
    }

    /// Applies a request to the state and returns the reply the firmware gives. Every request the firmware knows is answered with a frame of its own command byte,
    /// as pymycobot 4.0.7 expects (it waits for one after every call): reads with their
    /// values, everything else with the status byte 1.
    fn apply(&mut self, c: &Command) -> Reply {
        let max = self.opts.max_speed_dps;
        let mut s = lock(&self.inner.state);
        let wire = |a: &[f64; 6]| a.map(|v| codec::angle_to_wire(v).unwrap_or(0));
        let encoder = |a: f64| (2048.0 + a / 360.0 * 4096.0).round().clamp(0.0, 4096.0) as i16;
        match c {
            Command::GetModifyVersion => Reply::Byte(self.opts.modify_version),
            Command::GetSystemVersion => Reply::Byte(self.opts.firmware_x10),
            Command::GetBasicVersion => Reply::Byte(self.opts.basic_version_x10),
            Command::GetErrorInformation => Reply::Byte(0),
            Command::PowerOn => {
                s.powered = true;
                s.released = false;
                Reply::Byte(1)
            }
            Command::PowerOff => {
                s.powered = false;
                s.targets = s.angles;
                Reply::Byte(1)
            }
            Command::IsPowerOn => Reply::Byte(s.powered as u8),
            Command::ReleaseAllServos { .. } => {
                s.released = true;
                s.targets = s.angles;
                Reply::Byte(1)
            }
            Command::FocusAllServos => {
                s.released = false;
                Reply::Byte(1)
            }
            Command::SetFreshMode(latest) => {
                s.fresh_mode = Some(*latest);
                Reply::Byte(1)
            }
            Command::GetAngles => Reply::Six(wire(&s.angles)),
            Command::SendAngles { angles, speed } => {
                let deg = angles.map(codec::wire_to_angle);
                if deg.iter().zip(&MYCOBOT_HARD_LIMITS).any(|(v, r)| !r.contains(*v)) {
                    s.limit_violations += 1;
                } else if s.powered && !s.released {
                    s.targets = deg;
                    s.speed_dps = max * (*speed).max(1) as f64 / 100.0;
                }
                Reply::Byte(1)
            }
            Command::SendAngle { joint, angle, speed } => {
                let j = *joint as usize - 1;
                let v = codec::wire_to_angle(*angle);
                if !MYCOBOT_HARD_LIMITS[j].contains(v) {
                    s.limit_violations += 1;
                } else if s.powered && !s.released {
                    s.targets[j] = v;
                    s.speed_dps = max * (*speed).max(1) as f64 / 100.0;
                }
                Reply::Byte(1)
            }
            // Cartesian moves need the firmware's inverse kinematics; the emulator
            // acknowledges them and does not move.
            Command::SendCoords { .. } => Reply::Byte(1),
            Command::GetCoords => Reply::Six(codec::coords_to_wire(&self.flange_coords(&s.angles)).unwrap_or([0; 6])),
            Command::Stop => {
                s.targets = s.angles;
                Reply::Byte(1)
            }
            Command::IsInPosition { values, coords } => {
                let inside = if *coords {
                    let want = codec::wire_to_coords(values);
                    let have = self.flange_coords(&s.angles);
                    (0..3).map(|k| (want[k] - have[k]).powi(2)).sum::<f64>().sqrt() <= 5.0
                } else {
                    values.iter().zip(&s.angles).all(|(&w, &a)| (codec::wire_to_angle(w) - a).abs() <= 1.0)
                };
                Reply::Byte(inside as u8)
            }
            Command::IsMoving => Reply::Byte(moving(&s) as u8),
            // Joint 7 is a gripper's servo, which the emulated arm does not have: centred.
            Command::GetEncoder { joint } => {
                Reply::Int16(s.angles.get(*joint as usize - 1).map_or(2048, |&a| encoder(a)))
            }
            Command::GetEncoders => Reply::Six(s.angles.map(encoder)),
            Command::SetColor { r, g, b } => {
                s.led = Some([*r, *g, *b]);
                Reply::Byte(1)
            }
        }
    }

    fn flange_coords(&self, angles: &[f64; 6]) -> [f64; 6] {
        let iso = self.model.flange(&deg6_to_rad(angles));
        let t = iso.translation.vector;
        let (rx, ry, rz) = iso.rotation.euler_angles();
        [t.x, t.y, t.z, rx.to_degrees(), ry.to_degrees(), rz.to_degrees()]
    }

    fn queue_reply(&mut self, mut bytes: Vec<u8>, code: u8) {
        let f = {
            let mut g = lock(&self.inner.faults);
            let f = g.clone();
            if !(f.silent || f.babble || f.mute.contains(&code)) && g.drop_next > 0 {
                g.drop_next -= 1;
                return;
            }
            f
        };
        if f.silent || f.babble || f.mute.contains(&code) {
            return;
        }
        lock(&self.inner.state).replies += 1;
        if f.truncate {
            let keep = self.rng.gen_range(3..bytes.len());
            bytes.truncate(keep);
        }
        if f.garbage {
            let mut noise = self.noise(&bytes, code);
            noise.extend_from_slice(&bytes);
            bytes = noise;
        }
        self.outbox.push((Instant::now() + Duration::from_millis(f.late_ms), bytes));
    }

    /// Noise a real bus produces before a reply: stray bytes, headers with impossible
    /// lengths, a truncated copy of the reply itself, a whole frame for another command.
    fn noise(&mut self, reply: &[u8], code: u8) -> Vec<u8> {
        let mut out = Vec::new();
        let stray = self.rng.gen_range(1..12);
        out.extend((0..stray).map(|_| self.rng.gen_range(0..0xFEu8)));
        out.extend_from_slice(&[0xFE, 0xFE, self.rng.gen_range(31..=255u8)]);
        if reply.len() > 4 {
            let cut = self.rng.gen_range(3..reply.len() - 1);
            out.extend_from_slice(&reply[..cut]);
        }
        let other = if code == cmd::IS_MOVING { cmd::IS_POWER_ON } else { cmd::IS_MOVING };
        out.extend_from_slice(&Reply::Byte(1).to_frame(other).encode());
        out.push(0xFE);
        out
    }

    fn tick(&mut self) {
        let now = Instant::now();
        let dt = (now - self.last_tick).as_secs_f64();
        self.last_tick = now;
        let mut s = lock(&self.inner.state);
        let step = s.speed_dps * dt;
        for j in 0..6 {
            let d = s.targets[j] - s.angles[j];
            s.angles[j] += d.clamp(-step, step);
        }
    }

    fn emit(&mut self, fd: i32) {
        let now = Instant::now();
        let (due, later): (Vec<_>, Vec<_>) = std::mem::take(&mut self.outbox).into_iter().partition(|(t, _)| *t <= now);
        self.outbox = later;
        for (_, bytes) in due {
            // Nobody reading and the queue full: the bytes are lost, as on a real wire.
            let _ = nix::unistd::write(fd, &bytes);
        }
        if lock(&self.inner.faults).babble {
            let n = self.rng.gen_range(1..8);
            let noise: Vec<u8> = (0..n).map(|_| self.rng.gen()).collect();
            let _ = nix::unistd::write(fd, &noise);
        }
    }
}

fn moving(s: &ArmState) -> bool {
    s.targets.iter().zip(&s.angles).any(|(t, a)| (t - a).abs() > 0.05)
}
