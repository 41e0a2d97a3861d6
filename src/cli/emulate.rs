//! `gaze emulate mycobot`: the MyCobot 280 firmware emulator (`arm::mycobot::Emulator`)
//! on a pseudo-terminal until Ctrl-C.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use crate::arm::mycobot::emulator::Faults;
use crate::arm::mycobot::{Emulator, EmulatorOptions};

/// `gaze emulate mycobot` options.
#[derive(Debug, Clone, clap::Args)]
pub struct EmulateArgs {
    /// Device path (symlink) to create, e.g. /tmp/ttyMYCOBOT; default: a temporary path.
    #[arg(long)]
    pub link: Option<PathBuf>,
    /// Parse requests but never answer (an arm that is off or at the wrong baud rate).
    #[arg(long)]
    pub silent: bool,
    /// Answer every request this many ms late.
    #[arg(long, default_value_t = 0)]
    pub late_ms: u64,
    /// Put noise and replies for other commands before every reply.
    #[arg(long)]
    pub garbage: bool,
    /// Cut every reply short.
    #[arg(long)]
    pub truncate: bool,
    /// Send a steady stream of noise instead of replies.
    #[arg(long)]
    pub babble: bool,
    /// Firmware version to report.
    #[arg(long, default_value_t = 3.6)]
    pub firmware: f64,
    /// Joint speed at speed 100, degrees per second.
    #[arg(long, default_value_t = 160.0)]
    pub max_speed_dps: f64,
    /// Unplug and replug the port every this many seconds (tests the driver's recovery).
    #[arg(long)]
    pub flap_s: Option<f64>,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: nix::libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Runs the emulator until Ctrl-C (or SIGTERM), printing the device path. Blocks: call it
/// from the CLI's synchronous code path, not inside the async runtime.
pub fn run_emulator_cli(args: EmulateArgs) -> anyhow::Result<()> {
    use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet, Signal};
    if !(args.firmware > 0.0 && args.firmware <= 25.5) {
        anyhow::bail!("--firmware {} must be within 0.1–25.5 (it is sent as one byte, ×10)", args.firmware);
    }
    if !(args.max_speed_dps > 0.0 && args.max_speed_dps.is_finite()) {
        anyhow::bail!("--max-speed-dps must be a positive number");
    }
    let opts = EmulatorOptions {
        link: args.link.clone(),
        firmware_x10: (args.firmware * 10.0).round() as u8,
        max_speed_dps: args.max_speed_dps,
        faults: Faults {
            silent: args.silent,
            late_ms: args.late_ms,
            garbage: args.garbage,
            truncate: args.truncate,
            babble: args.babble,
            ..Faults::default()
        },
        ..EmulatorOptions::default()
    };
    // Before the device path exists, so that whoever waits for it can already stop us.
    let action = SigAction::new(SigHandler::Handler(on_signal), SaFlags::empty(), SigSet::empty());
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        sigaction(Signal::SIGINT, &action)?;
        sigaction(Signal::SIGTERM, &action)?;
    }
    let (emu, path) =
        Emulator::spawn(opts).map_err(|e| anyhow::anyhow!("cannot open a pseudo-terminal for the emulator: {e}"))?;
    let ctl = emu.control();
    println!("MyCobot 280 emulator listening on {}", path.display());
    println!(
        "  (pseudo-terminal {}; set `port = \"{}\"` under [arm.mycobot]; Ctrl-C stops)",
        ctl.pty_name().map(|p| p.display().to_string()).unwrap_or_default(),
        path.display()
    );
    let mut next_flap = args.flap_s.map(|s| Instant::now() + Duration::from_secs_f64(s));
    while !INTERRUPTED.load(Ordering::SeqCst) {
        thread::sleep(Duration::from_millis(50));
        if let (Some(at), Some(period)) = (next_flap, args.flap_s) {
            if Instant::now() >= at {
                if ctl.pty_name().is_some() {
                    println!("emulator: port unplugged");
                    ctl.unplug();
                } else {
                    println!("emulator: port plugged back in");
                    ctl.replug();
                }
                next_flap = Some(at + Duration::from_secs_f64(period));
            }
        }
    }
    let s = ctl.state();
    println!("emulator stopped; answered {} requests, final angles {:?}", s.replies, s.angles);
    drop(emu);
    Ok(())
}
