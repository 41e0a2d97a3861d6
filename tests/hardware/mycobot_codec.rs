//! Codec tests: byte-exact agreement with pymycobot, and decoder robustness properties.

use gaze::arm::mycobot::codec::{
    self, cmd, decode_all, decode_requests, hex, Command, Decoder, Event, Frame, Reply, ReplyShape, SkipReason,
};
use proptest::prelude::*;

/// Bytes pymycobot 4.0.7 (`MyCobot280`) writes for each call, captured from its `_write`
/// with the port replaced by a recorder. The first six are the vectors in `mycobot-280.md`.
const PYMYCOBOT: &[(&str, &str)] = &[
    ("power_on", "fe fe 02 10 fa"),
    ("get_angles", "fe fe 02 20 fa"),
    ("send_angles([10,20,-5,0,0,0],50)", "fe fe 0f 22 03 e8 07 d0 fe 0c 00 00 00 00 00 00 32 fa"),
    ("send_angle(1,-45.5,30)", "fe fe 06 21 01 ee 3a 1e fa"),
    ("set_color(255,0,128)", "fe fe 05 6a ff 00 80 fa"),
    ("get_system_version", "fe fe 02 02 fa"),
    ("get_error_information", "fe fe 02 07 fa"),
    ("power_off", "fe fe 02 11 fa"),
    ("is_power_on", "fe fe 02 12 fa"),
    ("release_all_servos", "fe fe 02 13 fa"),
    ("set_fresh_mode(1)", "fe fe 03 16 01 fa"),
    ("set_fresh_mode(0)", "fe fe 03 16 00 fa"),
    ("send_angle(6,179.99,100)", "fe fe 06 21 06 46 4f 64 fa"),
    ("send_angles([0.29,-0.29,-22.5,-22.5,12.34,-179.99],1)", "fe fe 0f 22 00 1c ff e4 f7 36 f7 36 04 d2 b9 b1 01 fa"),
    ("get_coords", "fe fe 02 23 fa"),
    ("send_coords([45.6,-63.4,412.67,-90,0,-90],20,1)", "fe fe 10 25 01 c8 fd 86 10 1e dc d8 00 00 dc d8 14 01 fa"),
    (
        "send_coords([150.05,-20.19,100.01,179.5,-3.33,45],80,0)",
        "fe fe 10 25 05 dc ff 37 03 e8 46 1e fe b3 11 94 50 00 fa",
    ),
    ("stop", "fe fe 02 29 fa"),
    ("is_in_position([10,20,-5,0,0,0],0)", "fe fe 0f 2a 03 e8 07 d0 fe 0c 00 00 00 00 00 00 00 fa"),
    ("is_in_position([45.6,-63.4,412.67,-90,0,-90],1)", "fe fe 0f 2a 01 c8 fd 86 10 1e dc d8 00 00 dc d8 01 fa"),
    ("is_moving", "fe fe 02 2b fa"),
    ("get_encoders", "fe fe 02 3d fa"),
    ("focus_all_servos", "fe fe 03 57 00 fa"),
    ("set_color(0,10,250)", "fe fe 05 6a 00 0a fa fa"),
    ("get_modify_version", "fe fe 02 01 fa"),
    ("get_basic_version", "fe fe 02 c1 fa"),
    ("get_encoder(1)", "fe fe 03 3b 01 fa"),
    ("release_all_servos(1)", "fe fe 03 13 01 fa"),
    // The pose of issue 16: −2.58° is `fe fe`, and the LEN/CMD-like bytes after it.
    ("send_angles([-2.58,30,-10,-5,0,0],50)", "fe fe 0f 22 fe fe 0b b8 fc 18 fe 0c 00 00 00 00 32 fa"),
];

fn ours(name: &str) -> Command {
    match name {
        "power_on" => Command::PowerOn,
        "get_angles" => Command::GetAngles,
        "send_angles([10,20,-5,0,0,0],50)" => Command::send_angles_deg(&[10.0, 20.0, -5.0, 0.0, 0.0, 0.0], 50).unwrap(),
        "send_angle(1,-45.5,30)" => Command::send_angle_deg(1, -45.5, 30).unwrap(),
        "set_color(255,0,128)" => Command::SetColor { r: 255, g: 0, b: 128 },
        "get_system_version" => Command::GetSystemVersion,
        "get_error_information" => Command::GetErrorInformation,
        "power_off" => Command::PowerOff,
        "is_power_on" => Command::IsPowerOn,
        "release_all_servos" => Command::ReleaseAllServos { undamped: None },
        "release_all_servos(1)" => Command::ReleaseAllServos { undamped: Some(true) },
        "get_modify_version" => Command::GetModifyVersion,
        "get_basic_version" => Command::GetBasicVersion,
        "get_encoder(1)" => Command::GetEncoder { joint: 1 },
        "send_angles([-2.58,30,-10,-5,0,0],50)" => {
            Command::send_angles_deg(&[-2.58, 30.0, -10.0, -5.0, 0.0, 0.0], 50).unwrap()
        }
        "set_fresh_mode(1)" => Command::SetFreshMode(true),
        "set_fresh_mode(0)" => Command::SetFreshMode(false),
        "send_angle(6,179.99,100)" => Command::send_angle_deg(6, 179.99, 100).unwrap(),
        "send_angles([0.29,-0.29,-22.5,-22.5,12.34,-179.99],1)" => {
            Command::send_angles_deg(&[0.29, -0.29, -22.5, -22.5, 12.34, -179.99], 1).unwrap()
        }
        "get_coords" => Command::GetCoords,
        "send_coords([45.6,-63.4,412.67,-90,0,-90],20,1)" => {
            Command::send_coords_mm(&[45.6, -63.4, 412.67, -90.0, 0.0, -90.0], 20, 1).unwrap()
        }
        "send_coords([150.05,-20.19,100.01,179.5,-3.33,45],80,0)" => {
            Command::send_coords_mm(&[150.05, -20.19, 100.01, 179.5, -3.33, 45.0], 80, 0).unwrap()
        }
        "stop" => Command::Stop,
        "is_in_position([10,20,-5,0,0,0],0)" => {
            Command::is_in_position(&[10.0, 20.0, -5.0, 0.0, 0.0, 0.0], false).unwrap()
        }
        "is_in_position([45.6,-63.4,412.67,-90,0,-90],1)" => {
            Command::is_in_position(&[45.6, -63.4, 412.67, -90.0, 0.0, -90.0], true).unwrap()
        }
        "is_moving" => Command::IsMoving,
        "get_encoders" => Command::GetEncoders,
        "focus_all_servos" => Command::FocusAllServos,
        "set_color(0,10,250)" => Command::SetColor { r: 0, g: 10, b: 250 },
        other => panic!("no mapping for {other}"),
    }
}

#[test]
fn every_command_is_byte_exact_with_pymycobot() {
    for (name, bytes) in PYMYCOBOT {
        let c = ours(name);
        assert_eq!(hex(&c.encode()), *bytes, "{name}");
        // The same bytes parse back to the same command (what the emulator relies on).
        let frames = decode_requests(&c.encode());
        assert_eq!(frames.len(), 1, "{name}");
        assert_eq!(Command::parse(&frames[0]).unwrap(), c, "{name}");
    }
}

#[test]
fn reference_reply_vectors() {
    let f = decode_all(&unhex("fe fe 0e 20 03 e8 07 d0 fe 0c 00 00 00 00 00 00 fa"));
    assert_eq!(f.len(), 1);
    let Reply::Six(v) = Reply::decode(cmd::GET_ANGLES, &f[0]).unwrap() else { panic!("not six values") };
    assert_eq!(v.map(codec::wire_to_angle), [10.0, 20.0, -5.0, 0.0, 0.0, 0.0]);
    let f = decode_all(&unhex("fe fe 03 02 24 fa"));
    assert_eq!(Reply::decode(cmd::GET_SYSTEM_VERSION, &f[0]).unwrap(), Reply::Byte(0x24));
}

fn unhex(s: &str) -> Vec<u8> {
    s.split_whitespace().map(|h| u8::from_str_radix(h, 16).unwrap()).collect()
}

/// Values whose big-endian bytes often hold `FE` (and `FE FE`, `FA`, LEN- and
/// command-like bytes next to it), the bytes a naive decoder trips over.
fn arb_i16() -> impl Strategy<Value = i16> {
    let tricky = prop::sample::select(vec![0xFEu8, 0xFE, 0xFA, 0x02, 0x03, 0x04, 0x0E, 0x20, 0x2B, 0x12, 0x3B, 0x00]);
    prop_oneof![
        2 => any::<i16>(),
        1 => any::<u8>().prop_map(|lo| i16::from_be_bytes([0xFE, lo])),
        1 => any::<u8>().prop_map(|hi| i16::from_be_bytes([hi, 0xFE])),
        2 => (tricky.clone(), tricky).prop_map(|(hi, lo)| i16::from_be_bytes([hi, lo])),
    ]
}

fn arb_i16x6() -> impl Strategy<Value = [i16; 6]> {
    prop::array::uniform6(arb_i16())
}

fn arb_command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::GetSystemVersion),
        Just(Command::GetErrorInformation),
        Just(Command::PowerOn),
        Just(Command::PowerOff),
        Just(Command::IsPowerOn),
        Just(Command::ReleaseAllServos { undamped: None }),
        any::<bool>().prop_map(|b| Command::ReleaseAllServos { undamped: Some(b) }),
        Just(Command::GetModifyVersion),
        Just(Command::GetBasicVersion),
        (1u8..=7).prop_map(|joint| Command::GetEncoder { joint }),
        any::<bool>().prop_map(Command::SetFreshMode),
        Just(Command::GetAngles),
        (1u8..=6, arb_i16(), 0u8..=100).prop_map(|(joint, angle, speed)| Command::SendAngle { joint, angle, speed }),
        (arb_i16x6(), 0u8..=100).prop_map(|(angles, speed)| Command::SendAngles { angles, speed }),
        Just(Command::GetCoords),
        (arb_i16x6(), 0u8..=100, any::<u8>()).prop_map(|(coords, speed, mode)| Command::SendCoords {
            coords,
            speed,
            mode
        }),
        Just(Command::Stop),
        (arb_i16x6(), any::<bool>()).prop_map(|(values, coords)| Command::IsInPosition { values, coords }),
        Just(Command::IsMoving),
        Just(Command::GetEncoders),
        Just(Command::FocusAllServos),
        (any::<u8>(), any::<u8>(), any::<u8>()).prop_map(|(r, g, b)| Command::SetColor { r, g, b }),
    ]
}

fn arb_reply() -> impl Strategy<Value = (u8, Reply)> {
    prop_oneof![
        (
            prop::sample::select(vec![cmd::GET_SYSTEM_VERSION, cmd::IS_MOVING, cmd::IS_POWER_ON, cmd::POWER_ON]),
            any::<u8>()
        )
            .prop_map(|(c, b)| (c, Reply::Byte(b))),
        (prop::sample::select(vec![cmd::GET_ANGLES, cmd::GET_COORDS, cmd::GET_ENCODERS]), arb_i16x6())
            .prop_map(|(c, v)| (c, Reply::Six(v))),
        arb_i16().prop_map(|v| (cmd::GET_ENCODER, Reply::Int16(v))),
    ]
}

/// Pushes `bytes` in chunks of `chunk`, draining frames after each; then tells the
/// decoder the line is quiet, as the driver does when its read times out.
fn decode_chunked_then_quiet(bytes: &[u8], chunk: usize) -> (Vec<Frame>, Vec<SkipReason>) {
    let mut d = Decoder::new();
    let (mut frames, mut skips) = (vec![], vec![]);
    let mut drain = |d: &mut Decoder| {
        while let Some(ev) = d.next_event() {
            match ev {
                Event::Frame(f) => frames.push(f),
                Event::Skipped { reason, .. } => skips.push(reason),
            }
        }
    };
    for part in bytes.chunks(chunk.max(1)) {
        d.push(part);
        drain(&mut d);
    }
    d.quiet();
    drain(&mut d);
    // Only an incomplete frame may stay buffered.
    if d.pending() > 0 {
        skips.push(SkipReason::NoFooter);
    }
    (frames, skips)
}

/// A reply alone on the line must come out exactly, whatever its payload holds.
fn assert_lone_reply_decodes(c: u8, r: Reply) {
    let bytes = r.to_frame(c).encode();
    for chunk in [bytes.len(), 1, 5] {
        let (frames, skips) = decode_chunked_then_quiet(&bytes, chunk);
        assert!(skips.is_empty(), "{} (chunks of {chunk}): skipped {skips:?}", hex(&bytes));
        assert_eq!(frames.len(), 1, "{} (chunks of {chunk})", hex(&bytes));
        assert_eq!(Reply::decode(c, &frames[0]), Ok(r), "{}", hex(&bytes));
    }
}

/// Every i16 whose big-endian encoding holds an `FE` byte (511 values).
fn fe_values() -> Vec<i16> {
    (i16::MIN..=i16::MAX).filter(|v| v.to_be_bytes().contains(&0xFE)).collect()
}

#[test]
fn the_poses_of_issue_16_decode() {
    // [-2.58, 30, -10, -5]: `fe fe 0b b8` inside read as a header whose frame never ends.
    let f = decode_all(&unhex("fe fe 0e 20 fe fe 0b b8 fc 18 fe 0c 00 00 00 00 fa"));
    assert_eq!(f.len(), 1);
    let Ok(Reply::Six(v)) = Reply::decode(cmd::GET_ANGLES, &f[0]) else { panic!("{f:?}") };
    assert_eq!(v.map(codec::wire_to_angle), [-2.58, 30.0, -10.0, -5.0, 0.0, 0.0]);
    // [-2.58, 10, -0.06, -5]: `fe fe 03 e8 ff fa` inside looks like a whole frame.
    let f = decode_all(&unhex("fe fe 0e 20 fe fe 03 e8 ff fa fe 0c 00 00 00 00 fa"));
    assert_eq!(f.len(), 1);
    let Ok(Reply::Six(v)) = Reply::decode(cmd::GET_ANGLES, &f[0]) else { panic!("{f:?}") };
    assert_eq!(v.map(codec::wire_to_angle), [-2.58, 10.0, -0.06, -5.0, 0.0, 0.0]);
    // Neither has to wait for the line to fall quiet: the bytes after FE FE are not a
    // header of this protocol.
    for s in
        ["fe fe 0e 20 fe fe 0b b8 fc 18 fe 0c 00 00 00 00 fa", "fe fe 0e 20 fe fe 03 e8 ff fa fe 0c 00 00 00 00 fa"]
    {
        let mut d = Decoder::new();
        d.push(&unhex(s));
        assert!(matches!(d.next_event(), Some(Event::Frame(_))), "{s}");
    }
}

#[test]
fn every_angle_value_with_an_fe_byte_decodes_in_every_joint() {
    let values = fe_values();
    assert_eq!(values.len(), 511);
    // The other joints: zero, all `fe fe`, and all the value itself (runs of FE).
    for &v in &values {
        for k in 0..6 {
            for background in [0i16, -258, v, 0x00FE, -2] {
                let mut a = [background; 6];
                a[k] = v;
                assert_lone_reply_decodes(cmd::GET_ANGLES, Reply::Six(a));
            }
        }
        assert_lone_reply_decodes(cmd::GET_ENCODER, Reply::Int16(v));
    }
}

#[test]
fn every_pair_of_fe_values_in_neighbouring_joints_decodes() {
    // Neighbours make `.. FE | FE ..` across the boundary of two values.
    let values = fe_values();
    for &a in &values {
        for &b in &values {
            for k in [0usize, 4] {
                let mut angles = [0i16; 6];
                angles[k] = a;
                angles[k + 1] = b;
                let bytes = Reply::Six(angles).to_frame(cmd::GET_ANGLES).encode();
                let (frames, skips) = decode_chunked_then_quiet(&bytes, bytes.len());
                assert!(skips.is_empty() && frames.len() == 1, "{}", hex(&bytes));
                assert_eq!(Reply::decode(cmd::GET_ANGLES, &frames[0]), Ok(Reply::Six(angles)));
            }
        }
    }
}

#[test]
fn a_payload_holding_any_header_of_the_protocol_decodes() {
    // The doubtful case: `FE FE LEN CMD` of a real command inside a reply, at every
    // offset, with the inner frame's footer inside, at the outer footer, or nowhere.
    let mut headers = vec![];
    for c in 0..=255u8 {
        for len in 2..=30u8 {
            if codec::plausible_header(len, c) {
                headers.push((len, c));
            }
        }
    }
    assert!(headers.len() > 30, "{headers:?}");
    for &(len, c) in &headers {
        for at in 0..=8usize {
            for fill in [0x00u8, 0xFA, 0xFE, 0x01] {
                let mut p = [fill; 12];
                p[at..at + 4].copy_from_slice(&[0xFE, 0xFE, len, c]);
                let inner_end = at + len as usize + 3; // in payload coordinates
                if inner_end <= 12 {
                    p[inner_end - 1] = 0xFA;
                }
                let v = std::array::from_fn(|k| i16::from_be_bytes([p[2 * k], p[2 * k + 1]]));
                assert_lone_reply_decodes(cmd::GET_ANGLES, Reply::Six(v));
            }
        }
    }
}

/// Noise that cannot contain a header (no FE byte), so frames around it stay findable.
fn arb_noise() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(any::<u8>().prop_filter("no header byte", |b| *b != 0xFE), 0..20)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn random_streams_never_panic_and_stay_bounded(stream in prop::collection::vec(any::<u8>(), 0..400),
                                                   chunk in 1usize..40) {
        let mut d = Decoder::new();
        let mut consumed = 0usize;
        for part in stream.chunks(chunk) {
            d.push(part);
            while let Some(ev) = d.next_event() {
                match ev {
                    Event::Frame(f) => {
                        prop_assert!(f.payload.len() <= codec::MAX_PAYLOAD);
                        consumed += f.payload.len() + 5;
                        // Whatever the noise, a frame's shape check never panics either.
                        for c in [cmd::GET_ANGLES, cmd::IS_MOVING, f.cmd] {
                            let _ = Reply::decode(c, &f);
                        }
                        let _ = Command::parse(&f);
                    }
                    Event::Skipped { bytes, .. } => {
                        prop_assert!(bytes > 0);
                        consumed += bytes;
                    }
                }
            }
            // Only an incomplete candidate frame may stay buffered.
            prop_assert!(d.pending() <= codec::MAX_PENDING);
        }
        prop_assert_eq!(consumed + d.pending(), stream.len());
    }

    #[test]
    fn commands_round_trip(c in arb_command()) {
        let bytes = c.encode();
        prop_assert_eq!(bytes.len(), bytes[2] as usize + 3);
        prop_assert!(codec::plausible_header(bytes[2], bytes[3]));
        let frames = decode_requests(&bytes);
        prop_assert_eq!(frames.len(), 1);
        prop_assert_eq!(Command::parse(&frames[0]).unwrap(), c);
    }

    #[test]
    fn replies_round_trip_after_noise((c, r) in arb_reply(), before in arb_noise(), chunk in 1usize..8) {
        let mut s = before.clone();
        s.extend_from_slice(&r.to_frame(c).encode());
        let (frames, _) = decode_chunked_then_quiet(&s, chunk);
        prop_assert_eq!(frames.len(), 1);
        prop_assert_eq!(Reply::decode(c, &frames[0]).unwrap(), r);
        prop_assert_eq!(codec::reply_shape(c).unwrap() == ReplyShape::Six, matches!(r, Reply::Six(_)));
    }

    /// Noise after a reply (no header byte in it): the reply comes out unless a whole
    /// frame of the protocol lies inside its payload (then it is dropped, never misread).
    #[test]
    fn replies_followed_by_noise_are_never_misread((c, r) in arb_reply(), before in arb_noise(),
                                                   after in prop::collection::vec(0u8..0xFA, 1..20), chunk in 1usize..8) {
        let frame = r.to_frame(c).encode();
        let mut s = before.clone();
        s.extend_from_slice(&frame);
        s.extend_from_slice(&after);
        let (frames, _) = decode_chunked_then_quiet(&s, chunk);
        let mine: Vec<Reply> = frames.iter().filter_map(|f| Reply::decode(c, f).ok()).collect();
        prop_assert!(mine.iter().all(|got| *got == r), "misread {:?} as {:?}", r, mine);
        if !frame[3..frame.len() - 1].windows(2).any(|w| w == [0xFE, 0xFE]) {
            prop_assert_eq!(mine.len(), 1);
        }
    }

    /// Noise with header bytes (`FE`, LEN- and command-like bytes) before a reply: it may
    /// swallow the reply (a retry), never turn it into a wrong value. The noise has no `FA`,
    /// so that no frame can lie wholly inside it.
    #[test]
    fn noise_with_headers_before_a_reply_never_yields_a_wrong_value(
        (c, r) in arb_reply(),
        before in prop::collection::vec(
            prop_oneof![3 => Just(0xFEu8), 1 => Just(0x0E), 1 => Just(0x03), 1 => Just(0x20), 4 => 0u8..0xFA],
            0..24,
        ),
        chunk in 1usize..8,
    ) {
        let mut s = before.clone();
        s.extend_from_slice(&r.to_frame(c).encode());
        let (frames, _) = decode_chunked_then_quiet(&s, chunk);
        for f in frames {
            if let Ok(got) = Reply::decode(c, &f) {
                prop_assert_eq!(got, r);
            }
        }
    }

    #[test]
    fn truncated_reply_then_whole_reply_never_yields_a_wrong_value((c, r) in arb_reply(), cut in 3usize..16) {
        let whole = r.to_frame(c).encode();
        let cut = cut.min(whole.len() - 1);
        let mut s = whole[..cut].to_vec();
        s.extend_from_slice(&whole);
        let mut got_whole = false;
        for f in decode_all(&s) {
            if let Ok(got) = Reply::decode(c, &f) {
                prop_assert_eq!(got, r);
                got_whole = true;
            }
        }
        prop_assert!(got_whole, "the whole reply was lost");
    }

    #[test]
    fn truncated_reply_then_other_frames_never_yields_a_wrong_value(
        (c, r) in arb_reply(), (c2, r2) in arb_reply(), cut in 3usize..16, fe in any::<bool>(), chunk in 1usize..8,
    ) {
        let whole = r.to_frame(c).encode();
        let cut = cut.min(whole.len() - 1);
        let mut s = whole[..cut].to_vec();
        s.extend_from_slice(&r2.to_frame(c2).encode());
        if fe {
            s.push(0xFE);
        }
        s.extend_from_slice(&whole);
        let (frames, _) = decode_chunked_then_quiet(&s, chunk);
        let mut got_whole = false;
        for f in frames {
            if let Ok(got) = Reply::decode(c, &f) {
                prop_assert!(got == r || (c2 == c && got == r2), "wrong value {:?}", got);
                got_whole |= got == r;
            }
        }
        prop_assert!(got_whole, "the whole reply was lost");
    }

    #[test]
    fn frames_in_sequence_all_come_out(cs in prop::collection::vec(arb_command(), 1..10)) {
        let mut s = vec![];
        for c in &cs {
            s.extend_from_slice(&c.encode());
        }
        let got: Vec<Command> = decode_requests(&s).iter().map(|f| Command::parse(f).unwrap()).collect();
        prop_assert_eq!(got, cs);
    }
}

#[test]
fn frame_new_refuses_oversized_payload() {
    assert!(Frame::new(0x20, vec![0; 28]).is_ok());
    assert!(Frame::new(0x20, vec![0; 29]).is_err());
}
