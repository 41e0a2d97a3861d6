//! `gaze emulate mycobot` as the integrator wires it: flags parse, the device path appears
//! and answers with the flags' settings, SIGTERM stops it and removes the path.
//! The test that raises SIGTERM runs in a process of its own ([`alone`]): the emulator
//! installs process-wide signal handlers, and SIGTERM goes to the whole process.

use std::io::{Read, Write};
use std::thread;
use std::time::{Duration, Instant};

use clap::Parser;
use gaze::arm::mycobot::codec::{cmd, decode_all, Command, Reply};
use gaze::cli::emulate::{run_emulator_cli, EmulateArgs};

use crate::common::alone;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: EmulateArgs,
}

#[test]
fn emulate_cli_serves_until_terminated() {
    if !alone(module_path!(), "emulate_cli_serves_until_terminated") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyCLI");
    let cli = Cli::parse_from(["emulate", "--link", link.to_str().unwrap(), "--firmware", "4.2", "--late-ms", "5"]);
    let runner = thread::spawn(move || run_emulator_cli(cli.args));
    let end = Instant::now() + Duration::from_secs(5);
    while !link.exists() {
        assert!(Instant::now() < end, "device path never appeared");
        thread::sleep(Duration::from_millis(10));
    }
    let mut port = serialport::new(link.to_str().unwrap(), 115_200).timeout(Duration::from_millis(500)).open().unwrap();
    port.write_all(&Command::GetSystemVersion.encode()).unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 64];
    while decode_all(&got).is_empty() && Instant::now() < end {
        if let Ok(n) = port.read(&mut buf) {
            got.extend_from_slice(&buf[..n]);
        }
    }
    let frames = decode_all(&got);
    assert_eq!(Reply::decode(cmd::GET_SYSTEM_VERSION, &frames[0]).unwrap(), Reply::Byte(42));
    drop(port);
    nix::sys::signal::raise(nix::sys::signal::Signal::SIGTERM).unwrap();
    runner.join().unwrap().unwrap();
    assert!(!link.exists(), "device path left behind");
}

#[test]
fn bad_flags_are_refused() {
    assert!(Cli::try_parse_from(["emulate", "--late-ms", "soon"]).is_err());
    let cli = Cli::parse_from(["emulate", "--firmware", "99"]);
    let e = run_emulator_cli(cli.args).unwrap_err();
    assert!(e.to_string().contains("--firmware"), "{e}");
}
