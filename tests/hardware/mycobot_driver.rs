//! The real driver, through the real `serialport` crate, against the firmware emulator on
//! a pseudo-terminal: motion and read-back, every fault knob, port loss and recovery,
//! limits, probe.

use std::path::Path;
use std::sync::{Mutex, OnceLock};
use std::thread;
use std::time::{Duration, Instant};

use gaze::arm::mycobot::codec::{self, decode_requests, Command};
use gaze::arm::mycobot::{
    probe, BackoffConfig, Emulator, EmulatorControl, EmulatorOptions, LedConfig, MyCobotConfig, MyCobotDriver,
};
use gaze::arm::{Arm, ArmError, ArmStatus, JointLimits, LedState, Range, MYCOBOT_HARD_LIMITS};

fn config(path: &Path) -> MyCobotConfig {
    MyCobotConfig {
        port: path.to_str().unwrap().to_string(),
        settle_ms: Some(0),
        read_timeout_ms: 150,
        ack_timeout_ms: 60,
        heartbeat_ms: 100,
        reconnect: BackoffConfig { initial_ms: 30, max_ms: 200, max_ms_port_present: 200 },
        ..MyCobotConfig::default()
    }
}

fn emulator() -> (Emulator, EmulatorControl, std::path::PathBuf) {
    let (emu, path) = Emulator::spawn(EmulatorOptions { max_speed_dps: 400.0, ..EmulatorOptions::default() }).unwrap();
    let ctl = emu.control();
    (emu, ctl, path)
}

fn wait_for(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if cond() {
            return true;
        }
        thread::sleep(Duration::from_millis(10));
    }
    cond()
}

fn online(path: &Path) -> MyCobotDriver {
    let d = MyCobotDriver::spawn(config(path)).unwrap();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    d
}

fn offline_reason(d: &MyCobotDriver) -> Option<String> {
    match d.status() {
        ArmStatus::Offline(r) => Some(r),
        ArmStatus::Online => None,
    }
}

fn sent_angle_frames(bytes: &[u8]) -> Vec<[f64; 6]> {
    decode_requests(bytes)
        .iter()
        .filter_map(|f| match Command::parse(f) {
            Ok(Command::SendAngles { angles, .. }) => Some(angles.map(codec::wire_to_angle)),
            _ => None,
        })
        .collect()
}

#[test]
fn connect_sequence_powers_on_and_sets_fresh_mode() {
    let (_emu, ctl, path) = emulator();
    let d = online(&path);
    let info = d.handle().connection().unwrap();
    assert_eq!(info.firmware, 3.6);
    let s = ctl.state();
    assert!(s.powered);
    assert_eq!(s.fresh_mode, Some(true));
    assert_eq!(s.led, Some(LedConfig::default().idle));
    // The order on the wire: version, power on, fresh mode, then the idle colour.
    let codes: Vec<u8> = decode_requests(&ctl.received()).iter().map(|f| f.cmd).take(4).collect();
    assert_eq!(
        codes,
        vec![codec::cmd::GET_SYSTEM_VERSION, codec::cmd::POWER_ON, codec::cmd::SET_FRESH_MODE, codec::cmd::SET_COLOR]
    );
}

#[test]
fn moves_and_reads_back() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    let limits = JointLimits::default();
    let target = limits.target(&[30.0, 10.0, -10.5, -5.25]).unwrap();
    d.send_target(&target, 100).unwrap();
    assert!(wait_for(Duration::from_secs(5), || !d.is_moving().unwrap()));
    let a = d.read_angles().unwrap();
    for (got, want) in a.iter().zip(target.angles()) {
        assert!((got - want).abs() < 0.011, "read {a:?}, want {:?}", target.angles());
    }
    assert_eq!(sent_angle_frames(&ctl.received()), vec![*target.angles()]);
    assert_eq!(ctl.state().targets, *target.angles());
    // Encoders and coordinates come from the same state.
    let enc = d.handle().read_encoders().unwrap();
    assert_eq!(enc[0], (2048.0 + 30.0 / 360.0 * 4096.0_f64).round() as i16);
    d.stop().unwrap();
    assert!(d.handle().is_in_position(target.angles()).unwrap());
}

#[test]
fn motion_takes_time_at_the_commanded_speed() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    let target = JointLimits::default().target(&[160.0, 0.0, 0.0, 0.0]).unwrap();
    // 400°/s at speed 100 → 4°/s at speed 1: far from done right after the command.
    d.send_target(&target, 1).unwrap();
    thread::sleep(Duration::from_millis(100));
    assert!(d.is_moving().unwrap());
    assert!(ctl.state().angles[0] < 10.0);
    d.stop().unwrap();
    assert!(wait_for(Duration::from_secs(1), || !d.is_moving().unwrap()));
}

#[test]
fn coordinates_are_the_flange_pose() {
    let (_emu, _ctl, path) = emulator();
    let d = online(&path);
    let c = d.handle().read_coords().unwrap();
    // FK at all joints zero: flange at (45.6, −63.4, 412.67) mm, sent in 0.1 mm units.
    assert!((c[0] - 45.6).abs() < 0.11 && (c[1] + 63.4).abs() < 0.11 && (c[2] - 412.6).abs() < 0.11, "{c:?}");
}

#[test]
fn silent_arm_goes_offline_and_comes_back() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_silent(true);
    assert!(matches!(d.read_angles(), Err(ArmError::Timeout { command: "get_angles", .. })));
    assert!(wait_for(Duration::from_secs(5), || offline_reason(&d).is_some()));
    assert!(matches!(d.read_angles(), Err(ArmError::Offline(_))));
    ctl.set_silent(false);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    d.read_angles().unwrap();
}

#[test]
fn late_replies_within_the_timeout_are_fine_and_beyond_it_are_timeouts() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_late_ms(40);
    for _ in 0..5 {
        assert_eq!(d.read_angles().unwrap(), [0.0; 6]);
    }
    ctl.set_late_ms(400);
    assert!(matches!(d.read_angles(), Err(ArmError::Timeout { .. })));
    // A late reply to the last request must not be taken as the answer to the next one.
    ctl.set_late_ms(0);
    thread::sleep(Duration::from_millis(450));
    assert!(matches!(d.is_moving(), Ok(false)));
    // Late enough to miss each heartbeat's 150 ms window, early enough to arrive before the
    // next one (every 250 ms) flushes it: a reply 400 ms late would land at the very end of
    // the next window, where it counts as that request's answer when the machine is slow.
    ctl.set_late_ms(200);
    assert!(wait_for(Duration::from_secs(5), || offline_reason(&d).is_some()));
    ctl.set_late_ms(0);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
}

#[test]
fn garbage_before_replies_never_yields_a_wrong_reading() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_angles([12.34, -5.0, -20.0, -1.5, 0.0, 0.0]);
    ctl.set_garbage(true);
    for _ in 0..40 {
        assert_eq!(d.read_angles().unwrap(), [12.34, -5.0, -20.0, -1.5, 0.0, 0.0]);
        assert!(!d.is_moving().unwrap());
    }
    let st = d.handle().stats();
    assert!(st.other_replies >= 40, "{st:?}");
    assert!(st.skipped_bytes > 0);
    assert_eq!(d.status(), ArmStatus::Online);
}

#[test]
fn truncated_replies_are_errors_then_offline_then_recovery() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_angles([10.0, 20.0, -5.0, 0.0, 0.0, 0.0]);
    ctl.set_truncate(true);
    for _ in 0..3 {
        match d.read_angles() {
            Err(ArmError::Timeout { .. } | ArmError::BadReply { .. } | ArmError::Offline(_)) => {}
            other => panic!("a truncated reply gave {other:?}"),
        }
    }
    assert!(wait_for(Duration::from_secs(3), || offline_reason(&d).is_some()));
    ctl.set_truncate(false);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    assert_eq!(d.read_angles().unwrap(), [10.0, 20.0, -5.0, 0.0, 0.0, 0.0]);
}

#[test]
fn babbling_arm_goes_offline_and_recovers() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_babble(true);
    for _ in 0..3 {
        assert!(d.read_angles().is_err());
    }
    assert!(wait_for(Duration::from_secs(3), || offline_reason(&d).is_some()));
    ctl.set_babble(false);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    d.read_angles().unwrap();
}

#[test]
fn port_loss_is_reported_and_the_driver_reconnects_by_itself() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.unplug();
    assert!(ctl.wait_plug_settled(Duration::from_secs(2)));
    assert!(!path.exists());
    // The heartbeat notices without any request.
    assert!(wait_for(Duration::from_secs(3), || offline_reason(&d).is_some()));
    assert!(matches!(d.read_angles(), Err(ArmError::Offline(_))));
    assert!(wait_for(Duration::from_secs(2), || offline_reason(&d).unwrap_or_default().contains("does not exist")));
    ctl.replug();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    assert_eq!(ctl.generation(), 2);
    assert!(ctl.state().powered);
    d.read_angles().unwrap();
    let target = JointLimits::default().target(&[5.0, 0.0, 0.0, 0.0]).unwrap();
    d.send_target(&target, 100).unwrap();
    assert!(wait_for(Duration::from_secs(3), || (ctl.state().angles[0] - 5.0).abs() < 0.01));
}

#[test]
fn a_port_that_appears_later_is_picked_up() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyLATER");
    let d = MyCobotDriver::spawn(config(&link)).unwrap();
    assert!(wait_for(Duration::from_secs(2), || offline_reason(&d).unwrap_or_default().contains("does not exist")));
    let (_emu, _path) = Emulator::spawn(EmulatorOptions { link: Some(link.clone()), ..Default::default() }).unwrap();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
}

#[test]
fn out_of_limit_targets_are_refused_and_never_written() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    // Targets checked against wider limits than the driver's own (the paper's) ones.
    let wide = JointLimits {
        working: [MYCOBOT_HARD_LIMITS[0], MYCOBOT_HARD_LIMITS[1], MYCOBOT_HARD_LIMITS[2], MYCOBOT_HARD_LIMITS[3]],
        hold: [0.0, 0.0],
    };
    let err = d.send_target(&wide.target(&[0.0, 60.0, -10.0, -10.0]).unwrap(), 50).unwrap_err();
    assert!(matches!(err, ArmError::Limit(_)), "{err:?}");
    assert!(err.to_string().contains("joint 2"), "{err}");
    // Held joints at other angles than configured are refused too.
    let other_hold = JointLimits { hold: [10.0, 0.0], ..JointLimits::default() };
    assert!(matches!(d.send_target(&other_hold.target(&[0.0, 0.0, -1.0, -1.0]).unwrap(), 50), Err(ArmError::Limit(_))));
    assert!(sent_angle_frames(&ctl.received()).is_empty());
    assert_eq!(d.handle().stats().refused_targets, 2);
}

#[test]
fn powered_off_arm_refuses_motion() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    d.set_power(false).unwrap();
    assert!(!ctl.state().powered);
    let t = JointLimits::default().target(&[1.0, 0.0, 0.0, 0.0]).unwrap();
    assert!(matches!(d.send_target(&t, 50), Err(ArmError::PoweredOff)));
    d.set_power(true).unwrap();
    d.send_target(&t, 50).unwrap();
}

#[test]
fn led_shows_states_and_can_be_off() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    d.set_led(LedState::Moving).unwrap();
    assert!(wait_for(Duration::from_secs(1), || ctl.state().led == Some(LedConfig::default().moving)));
    d.set_led(LedState::Error).unwrap();
    assert!(wait_for(Duration::from_secs(1), || ctl.state().led == Some(LedConfig::default().error)));
    drop(d);

    let (_emu2, ctl2, path2) = emulator();
    let mut cfg = config(&path2);
    cfg.led.enabled = false;
    let mut d = MyCobotDriver::spawn(cfg).unwrap();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    d.set_led(LedState::Learning).unwrap();
    d.read_angles().unwrap();
    assert!(decode_requests(&ctl2.received()).iter().all(|f| f.cmd != codec::cmd::SET_COLOR));
}

#[test]
fn probe_reports_firmware_and_explains_a_missing_port() {
    let (_emu, _ctl, path) = emulator();
    let r = probe(&config(&path)).unwrap();
    assert_eq!(r.firmware, 3.6);
    assert_eq!(r.powered, Some(false));
    assert_eq!(r.angles, Some([0.0; 6]));
    let e = probe(&config(Path::new("/dev/does-not-exist-gaze"))).unwrap_err();
    assert!(e.to_string().contains("does not exist"), "{e}");
}

#[test]
fn silent_arm_at_connect_explains_itself() {
    let (emu, path) = Emulator::spawn(EmulatorOptions {
        faults: gaze::arm::mycobot::emulator::Faults { silent: true, ..Default::default() },
        ..Default::default()
    })
    .unwrap();
    let d = MyCobotDriver::spawn(config(&path)).unwrap();
    assert!(wait_for(Duration::from_secs(3), || offline_reason(&d).unwrap_or_default().contains("baud rate")));
    emu.control().set_silent(false);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
}

#[tokio::test]
async fn async_handle_works_from_the_runtime() {
    let (_emu, ctl, path) = emulator();
    let d = tokio::task::spawn_blocking(move || online(&path)).await.unwrap();
    let h = d.handle();
    ctl.set_angles([1.0, 2.0, -3.0, -4.0, 0.0, 0.0]);
    assert_eq!(h.read_angles_async().await.unwrap(), [1.0, 2.0, -3.0, -4.0, 0.0, 0.0]);
    let t = JointLimits::default().target(&[2.0, 2.0, -3.0, -4.0]).unwrap();
    h.send_target_async(&t, 100).await.unwrap();
    assert!(h.is_moving_async().await.is_ok());
    h.stop_async().await.unwrap();
}

/// An angle the emulator holds so that it goes out as exactly `wire` (the firmware's
/// reading truncates toward zero).
fn angle_for_wire(wire: i16) -> f64 {
    (wire as f64 + 0.5 * (wire as f64).signum()) / 100.0
}

#[test]
fn every_angle_value_with_an_fe_byte_reads_back_over_the_port() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    // The poses of issue 16 first: `fe fe 0b b8 …` and `fe fe 03 e8 ff fa …` in the reply.
    for pose in [[-2.58, 30.0, -10.0, -5.0, 0.0, 0.0], [-2.58, 10.0, -0.06, -5.0, 0.0, 0.0]] {
        ctl.set_angles(pose.map(|a| angle_for_wire(codec::angle_to_wire(a).unwrap())));
        assert_eq!(d.read_angles().unwrap(), pose);
    }
    // Every i16 with an FE byte that a joint can read (within its hardware limits plus the
    // driver's margin), each in turn in every joint, the other joints at −2.58° (`fe fe`).
    let mut n = 0;
    for wire in (i16::MIN..=i16::MAX).filter(|v| v.to_be_bytes().contains(&0xFE)) {
        for j in 0..6 {
            let deg = codec::wire_to_angle(wire);
            let hard = MYCOBOT_HARD_LIMITS[j];
            if deg < hard.min - 5.0 || deg > hard.max + 5.0 {
                continue;
            }
            let mut a = [angle_for_wire(-258); 6];
            a[j] = angle_for_wire(wire);
            ctl.set_angles(a);
            let mut want = [-2.58; 6];
            want[j] = deg;
            assert_eq!(d.read_angles().unwrap(), want, "joint {} at wire {wire} ({:02x?})", j + 1, wire.to_be_bytes());
            n += 1;
        }
    }
    assert!(n > 2000, "{n} readings");
    let st = d.handle().stats();
    assert_eq!((st.timeouts, st.bad_replies), (0, 0), "{st:?}");
    assert_eq!(d.status(), ArmStatus::Online);
}

#[test]
fn motion_to_a_pose_whose_frames_hold_fe_fe_works() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    let target = JointLimits::default().target(&[-2.58, 30.0, -10.0, -5.0]).unwrap();
    d.send_target(&target, 100).unwrap();
    assert!(wait_for(Duration::from_secs(5), || !d.is_moving().unwrap()));
    assert_eq!(ctl.state().targets, *target.angles());
    let a = d.read_angles().unwrap();
    assert!(a.iter().zip(target.angles()).all(|(g, w)| (g - w).abs() < 0.011), "{a:?}");
}

#[test]
fn one_lost_reply_is_an_error_not_an_offline_arm() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.drop_next_replies(1);
    assert!(matches!(d.read_angles(), Err(ArmError::Timeout { .. })));
    assert_eq!(d.status(), ArmStatus::Online);
    assert_eq!(d.read_angles().unwrap(), [0.0; 6]);
    // Two lost in a row: still online (max_failures = 3).
    ctl.drop_next_replies(2);
    assert!(d.read_angles().is_err());
    assert!(d.is_moving().is_err());
    assert_eq!(d.status(), ArmStatus::Online);
    assert!(!d.is_moving().unwrap());
}

#[test]
fn unreadable_angles_mark_the_arm_offline_even_while_is_moving_answers() {
    let (_emu, ctl, path) = emulator();
    let mut d = online(&path);
    ctl.set_mute(Some(codec::cmd::GET_ANGLES));
    for _ in 0..3 {
        assert!(matches!(d.read_angles(), Err(ArmError::Timeout { command: "get_angles", .. })));
        // The arm actor polls both; is_moving answering must not hide the failing reads.
        assert!(d.is_moving().is_ok() || offline_reason(&d).is_some());
    }
    let why = offline_reason(&d).expect("offline after three unreadable get_angles");
    assert!(why.contains("get_angles failed 3 times in a row"), "{why}");
    ctl.set_mute(None);
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
}

#[test]
fn a_replugged_port_is_picked_up_as_soon_as_it_appears() {
    let (_emu, ctl, path) = emulator();
    let mut cfg = config(&path);
    // Backoff that would keep the driver away for seconds after a few failed attempts.
    cfg.reconnect = BackoffConfig { initial_ms: 30, max_ms: 20_000, max_ms_port_present: 20_000 };
    let d = MyCobotDriver::spawn(cfg).unwrap();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    ctl.unplug();
    assert!(ctl.wait_plug_settled(Duration::from_secs(2)));
    // Attempts at about 0.03, 0.09, 0.21, 0.45, 0.93, 1.9 and 3.8 s; the next would come
    // 7.7 s after that.
    thread::sleep(Duration::from_millis(4500));
    assert!(offline_reason(&d).unwrap_or_default().contains("does not exist"));
    ctl.replug();
    let t = Instant::now();
    assert_eq!(d.wait_online(Duration::from_secs(3)), ArmStatus::Online, "not back within 3 s of the replug");
    println!("back online {:.0} ms after the replug (settle 0 ms)", t.elapsed().as_secs_f64() * 1e3);
}

#[test]
fn an_arm_switched_on_again_is_retried_within_the_present_port_cap() {
    let (_emu, ctl, path) = emulator();
    let mut cfg = config(&path);
    cfg.reconnect = BackoffConfig { initial_ms: 30, max_ms: 20_000, max_ms_port_present: 300 };
    let d = MyCobotDriver::spawn(cfg).unwrap();
    assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
    ctl.set_silent(true);
    assert!(wait_for(Duration::from_secs(3), || offline_reason(&d).is_some()));
    // Long enough for an uncapped backoff to reach many seconds.
    thread::sleep(Duration::from_millis(4000));
    ctl.set_silent(false);
    let t = Instant::now();
    assert_eq!(d.wait_online(Duration::from_secs(3)), ArmStatus::Online, "not back within 3 s");
    println!("back online {:.0} ms after the arm answered again", t.elapsed().as_secs_f64() * 1e3);
}

/// One emulator and driver shared by all cases of the property test (opening a PTY per
/// case would dominate its run time).
fn shared_rig() -> &'static Mutex<(Emulator, MyCobotDriver)> {
    static RIG: OnceLock<Mutex<(Emulator, MyCobotDriver)>> = OnceLock::new();
    RIG.get_or_init(|| {
        let (emu, path) = Emulator::spawn(EmulatorOptions::default()).unwrap();
        let mut cfg = config(&path);
        cfg.limits = JointLimits {
            working: [
                Range::new(-100.0, 120.5),
                Range::new(-30.25, 45.0),
                Range::new(-22.5, 0.0),
                Range::new(-22.5, 0.001),
            ],
            hold: [3.5, -7.25],
        };
        let d = MyCobotDriver::spawn(cfg).unwrap();
        assert_eq!(d.wait_online(Duration::from_secs(5)), ArmStatus::Online);
        Mutex::new((emu, d))
    })
}

use proptest::prelude::*;

/// Angles for one joint: mostly near the driver's range (inside, and just beyond either
/// end), sometimes anywhere in the hardware's.
fn joint(min: f64, max: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => (min - 0.5)..(max + 0.5),
        1 => (max - 0.02)..(max + 0.02),
        1 => (min - 0.02)..(min + 0.02),
        1 => -170.0f64..170.0,
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Whatever targets a caller builds (with any limits inside the hardware's, holds
    /// anywhere), no frame on the wire leaves the driver's configured limits.
    #[test]
    fn no_written_frame_leaves_the_limits(
        seq in prop::collection::vec(
            ((joint(-100.0, 120.5), joint(-30.25, 45.0), joint(-22.5, 0.0), joint(-22.5, 0.001)), -10.0f64..10.0, 1u8..=100),
            1..12,
        ),
    ) {
        let rig = shared_rig().lock().unwrap_or_else(|e| e.into_inner());
        let (emu, d) = &*rig;
        let ctl = emu.control();
        let h = d.handle();
        let driver_limits = JointLimits {
            working: [Range::new(-100.0, 120.5), Range::new(-30.25, 45.0), Range::new(-22.5, 0.0), Range::new(-22.5, 0.001)],
            hold: [3.5, -7.25],
        };
        ctl.take_received();
        let mut accepted = 0;
        for ((j1, j2, j3, j4), hold5, speed) in seq {
            let u = [j1, j2, j3, j4];
            let caller = JointLimits {
                working: [MYCOBOT_HARD_LIMITS[0], MYCOBOT_HARD_LIMITS[1], MYCOBOT_HARD_LIMITS[2], MYCOBOT_HARD_LIMITS[3]],
                // Sometimes the caller's hold agrees with the driver's, sometimes not.
                hold: if hold5 > 0.0 { [3.5, -7.25] } else { [hold5, -7.25] },
            };
            let Ok(t) = caller.target(&u) else { continue };
            match h.send_target(&t, speed) {
                Ok(()) => accepted += 1,
                Err(ArmError::Limit(_)) => {}
                Err(e) => panic!("unexpected error {e}"),
            }
        }
        // Let the emulator read everything written.
        h.read_angles().unwrap();
        let frames = sent_angle_frames(&ctl.received());
        prop_assert_eq!(frames.len(), accepted);
        for f in frames {
            for j in 0..4 {
                prop_assert!(driver_limits.working[j].contains(f[j]), "joint {} at {} in {:?}", j + 1, f[j], f);
            }
            prop_assert_eq!([f[4], f[5]], driver_limits.hold);
        }
    }
}
