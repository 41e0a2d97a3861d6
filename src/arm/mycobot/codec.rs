//! The MyCobot 280 serial protocol: frames, the commands the driver uses, their replies,
//! and a streaming decoder that finds frames in a noisy byte stream.
//!
//! Frame: `FE FE LEN CMD payload… FA`, LEN = len(payload) + 2, no checksum (see
//! `shared/docs/mycobot-280.md`). Encoding is byte-exact with pymycobot 4.0.7: angles go
//! out as `trunc(deg × 100)`, positions as `trunc(mm × 10)`, both as big-endian i16.
//!
//! Payloads may hold `FE` bytes, even `FE FE` (−2.58° is `fe fe`), so the decoder trusts
//! the LEN byte of a well-formed frame, as pymycobot and the firmware do. It doubts one
//! only when a plausible frame starts inside it (see [`Decoder`]).

use std::fmt;

/// First two bytes of every frame.
pub const HEADER: u8 = 0xFE;
/// Last byte of every frame.
pub const FOOTER: u8 = 0xFA;
/// Largest LEN byte pymycobot accepts; longer frames are noise.
pub const MAX_LEN: u8 = 30;
/// Smallest meaningful LEN byte (CMD and footer, no payload).
pub const MIN_LEN: u8 = 2;
/// Largest payload a frame can carry.
pub const MAX_PAYLOAD: usize = (MAX_LEN - 2) as usize;
/// Most bytes a drained [`Decoder`] keeps: a candidate frame and the bytes after it that
/// decide whether a frame starting inside it is whole.
pub const MAX_PENDING: usize = 2 * (MAX_LEN as usize + 3);

/// Command bytes (the CMD field).
pub mod cmd {
    pub const GET_MODIFY_VERSION: u8 = 0x01;
    pub const GET_SYSTEM_VERSION: u8 = 0x02;
    pub const GET_ERROR_INFORMATION: u8 = 0x07;
    pub const POWER_ON: u8 = 0x10;
    pub const POWER_OFF: u8 = 0x11;
    pub const IS_POWER_ON: u8 = 0x12;
    pub const RELEASE_ALL_SERVOS: u8 = 0x13;
    pub const SET_FRESH_MODE: u8 = 0x16;
    pub const GET_ANGLES: u8 = 0x20;
    pub const SEND_ANGLE: u8 = 0x21;
    pub const SEND_ANGLES: u8 = 0x22;
    pub const GET_COORDS: u8 = 0x23;
    pub const SEND_COORDS: u8 = 0x25;
    pub const STOP: u8 = 0x29;
    pub const IS_IN_POSITION: u8 = 0x2A;
    pub const IS_MOVING: u8 = 0x2B;
    pub const GET_ENCODER: u8 = 0x3B;
    pub const GET_ENCODERS: u8 = 0x3D;
    pub const FOCUS_ALL_SERVOS: u8 = 0x57;
    pub const SET_COLOR: u8 = 0x6A;
    pub const GET_BASIC_VERSION: u8 = 0xC1;
}

/// Errors building or parsing a frame's contents.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("payload of {0} bytes does not fit in a frame (at most {MAX_PAYLOAD})")]
    PayloadTooLong(usize),
    #[error("{what} {value} does not fit the wire format (signed 16-bit after scaling)")]
    OutOfWireRange { what: &'static str, value: f64 },
    #[error("speed {0} is outside 0–100")]
    Speed(u8),
    #[error("joint id {0} is outside 1–6")]
    JointId(u8),
    #[error("unknown command byte {0:#04x}")]
    UnknownCommand(u8),
    #[error("command {cmd:#04x} expects a {expected}-byte payload, got {got}")]
    PayloadLength { cmd: u8, expected: usize, got: usize },
    #[error("command {cmd:#04x}: field value {value} is not allowed")]
    BadField { cmd: u8, value: u8 },
}

/// One frame: a command byte and its payload.
#[derive(Clone, PartialEq, Eq)]
pub struct Frame {
    pub cmd: u8,
    pub payload: Vec<u8>,
}

impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Frame({:#04x}, [{}])", self.cmd, hex(&self.payload))
    }
}

/// Bytes as lower-case hex separated by spaces, as in `mycobot-280.md`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" ")
}

impl Frame {
    /// A frame; fails if the payload cannot fit the LEN byte's range.
    pub fn new(cmd: u8, payload: Vec<u8>) -> Result<Frame, CodecError> {
        if payload.len() > MAX_PAYLOAD {
            return Err(CodecError::PayloadTooLong(payload.len()));
        }
        Ok(Frame { cmd, payload })
    }

    /// Wire bytes: `FE FE LEN CMD payload… FA`.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.payload.len() + 5);
        out.extend_from_slice(&[HEADER, HEADER, (self.payload.len() + 2) as u8, self.cmd]);
        out.extend_from_slice(&self.payload);
        out.push(FOOTER);
        out
    }
}

/// Angle in degrees to wire units, truncated toward zero like pymycobot's `int(deg * 100)`.
pub fn angle_to_wire(deg: f64) -> Result<i16, CodecError> {
    scale(deg, 100.0, "angle")
}

/// Position in millimetres to wire units, truncated toward zero like `int(mm * 10)`.
pub fn position_to_wire(mm: f64) -> Result<i16, CodecError> {
    scale(mm, 10.0, "position")
}

fn scale(v: f64, k: f64, what: &'static str) -> Result<i16, CodecError> {
    let s = (v * k).trunc();
    if !s.is_finite() || s < i16::MIN as f64 || s > i16::MAX as f64 {
        return Err(CodecError::OutOfWireRange { what, value: v });
    }
    Ok(s as i16)
}

/// Wire units to degrees.
pub fn wire_to_angle(v: i16) -> f64 {
    v as f64 / 100.0
}

/// Wire units to millimetres.
pub fn wire_to_position(v: i16) -> f64 {
    v as f64 / 10.0
}

/// Six coordinates (x, y, z mm; rx, ry, rz degrees) to wire units.
pub fn coords_to_wire(c: &[f64; 6]) -> Result<[i16; 6], CodecError> {
    Ok([
        position_to_wire(c[0])?,
        position_to_wire(c[1])?,
        position_to_wire(c[2])?,
        angle_to_wire(c[3])?,
        angle_to_wire(c[4])?,
        angle_to_wire(c[5])?,
    ])
}

/// Six wire values of a coordinate list back to mm and degrees.
pub fn wire_to_coords(w: &[i16; 6]) -> [f64; 6] {
    [
        wire_to_position(w[0]),
        wire_to_position(w[1]),
        wire_to_position(w[2]),
        wire_to_angle(w[3]),
        wire_to_angle(w[4]),
        wire_to_angle(w[5]),
    ]
}

/// Six angles in degrees to wire units.
pub fn angles_to_wire(a: &[f64; 6]) -> Result<[i16; 6], CodecError> {
    let mut out = [0i16; 6];
    for (o, &v) in out.iter_mut().zip(a) {
        *o = angle_to_wire(v)?;
    }
    Ok(out)
}

fn push_i16s(out: &mut Vec<u8>, v: &[i16; 6]) {
    for x in v {
        out.extend_from_slice(&x.to_be_bytes());
    }
}

fn read_i16s(b: &[u8]) -> [i16; 6] {
    let mut out = [0i16; 6];
    for (k, o) in out.iter_mut().enumerate() {
        *o = i16::from_be_bytes([b[2 * k], b[2 * k + 1]]);
    }
    out
}

/// A request the driver (or a test) sends to the arm. Values are held in wire units so
/// that encoding and parsing are exact inverses; the `*_deg` constructors do the scaling.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// The firmware's modification (patch) number.
    GetModifyVersion,
    GetSystemVersion,
    /// The M5 base's (Basic's) firmware version × 10.
    GetBasicVersion,
    GetErrorInformation,
    PowerOn,
    PowerOff,
    IsPowerOn,
    /// Servos limp. `undamped`: pymycobot's optional byte (1 = no damping); `None` sends
    /// no payload (the firmware's default, damped).
    ReleaseAllServos {
        undamped: Option<bool>,
    },
    /// `true`: the latest command wins; `false`: commands queue.
    SetFreshMode(bool),
    GetAngles,
    /// Joint id 1–6, angle in centidegrees, speed 0–100.
    SendAngle {
        joint: u8,
        angle: i16,
        speed: u8,
    },
    /// Six angles in centidegrees, speed 0–100.
    SendAngles {
        angles: [i16; 6],
        speed: u8,
    },
    GetCoords,
    /// x, y, z in 0.1 mm, rx, ry, rz in centidegrees; speed 0–100; mode (0 angular, 1 linear).
    SendCoords {
        coords: [i16; 6],
        speed: u8,
        mode: u8,
    },
    Stop,
    /// Six values (angles, or coordinates when `coords`), in wire units.
    IsInPosition {
        values: [i16; 6],
        coords: bool,
    },
    IsMoving,
    /// One joint's encoder count (joint id 1–6; pymycobot also allows 7, the gripper).
    GetEncoder {
        joint: u8,
    },
    GetEncoders,
    FocusAllServos,
    SetColor {
        r: u8,
        g: u8,
        b: u8,
    },
}

/// What a command's reply carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyShape {
    /// The firmware sends nothing the driver needs to wait for.
    None,
    /// One byte (status, flag or version × 10). Motion and LED commands are acknowledged
    /// with one too (pymycobot 4.0.7 waits for it; older firmware sends nothing).
    Byte,
    /// One big-endian i16 (`get_encoder`).
    Int16,
    /// Six big-endian i16 values.
    Six,
}

/// The reply shape of a command byte, `None` for bytes this codec does not know.
pub fn reply_shape(cmd: u8) -> Option<ReplyShape> {
    use cmd::*;
    Some(match cmd {
        GET_MODIFY_VERSION
        | GET_SYSTEM_VERSION
        | GET_BASIC_VERSION
        | GET_ERROR_INFORMATION
        | POWER_ON
        | POWER_OFF
        | IS_POWER_ON
        | RELEASE_ALL_SERVOS
        | SET_FRESH_MODE
        | STOP
        | IS_IN_POSITION
        | IS_MOVING
        | FOCUS_ALL_SERVOS
        | SEND_ANGLE
        | SEND_ANGLES
        | SEND_COORDS
        | SET_COLOR => ReplyShape::Byte,
        GET_ENCODER => ReplyShape::Int16,
        GET_ANGLES | GET_COORDS | GET_ENCODERS => ReplyShape::Six,
        _ => return None,
    })
}

/// The payload lengths a request with command byte `cmd` can have (what [`Command::parse`]
/// accepts); empty for bytes this codec does not know.
pub fn request_payload_lens(cmd: u8) -> &'static [usize] {
    use cmd::*;
    match cmd {
        GET_MODIFY_VERSION
        | GET_SYSTEM_VERSION
        | GET_BASIC_VERSION
        | GET_ERROR_INFORMATION
        | POWER_ON
        | POWER_OFF
        | IS_POWER_ON
        | GET_ANGLES
        | GET_COORDS
        | STOP
        | IS_MOVING
        | GET_ENCODERS => &[0],
        RELEASE_ALL_SERVOS => &[0, 1],
        SET_FRESH_MODE | FOCUS_ALL_SERVOS | GET_ENCODER => &[1],
        SET_COLOR => &[3],
        SEND_ANGLE => &[4],
        SEND_ANGLES | IS_IN_POSITION => &[13],
        SEND_COORDS => &[14],
        _ => &[],
    }
}

/// Whether `FE FE len cmd` can start a frame of this protocol: a known command byte whose
/// request or reply has that LEN. The decoder doubts a frame only for such a header inside it.
pub fn plausible_header(len: u8, cmd: u8) -> bool {
    let payload = match (len as usize).checked_sub(2) {
        Some(p) => p,
        None => return false,
    };
    let reply = match reply_shape(cmd) {
        Some(ReplyShape::Byte) => Some(1),
        Some(ReplyShape::Int16) => Some(2),
        Some(ReplyShape::Six) => Some(12),
        Some(ReplyShape::None) | None => None,
    };
    reply == Some(payload) || request_payload_lens(cmd).contains(&payload)
}

fn check_speed(speed: u8) -> Result<u8, CodecError> {
    if speed > 100 {
        Err(CodecError::Speed(speed))
    } else {
        Ok(speed)
    }
}

impl Command {
    /// `send_angles` from degrees (pymycobot's `int(deg * 100)`).
    pub fn send_angles_deg(angles: &[f64; 6], speed: u8) -> Result<Command, CodecError> {
        Ok(Command::SendAngles { angles: angles_to_wire(angles)?, speed: check_speed(speed)? })
    }

    /// `send_angle` for one joint (1–6) from degrees.
    pub fn send_angle_deg(joint: u8, angle: f64, speed: u8) -> Result<Command, CodecError> {
        if !(1..=6).contains(&joint) {
            return Err(CodecError::JointId(joint));
        }
        Ok(Command::SendAngle { joint, angle: angle_to_wire(angle)?, speed: check_speed(speed)? })
    }

    /// `send_coords` from mm and degrees.
    pub fn send_coords_mm(coords: &[f64; 6], speed: u8, mode: u8) -> Result<Command, CodecError> {
        Ok(Command::SendCoords { coords: coords_to_wire(coords)?, speed: check_speed(speed)?, mode })
    }

    /// `is_in_position` for six angles (degrees) or six coordinates (mm, degrees).
    pub fn is_in_position(values: &[f64; 6], coords: bool) -> Result<Command, CodecError> {
        let values = if coords { coords_to_wire(values)? } else { angles_to_wire(values)? };
        Ok(Command::IsInPosition { values, coords })
    }

    /// The command byte.
    pub fn code(&self) -> u8 {
        use Command::*;
        match self {
            GetModifyVersion => cmd::GET_MODIFY_VERSION,
            GetSystemVersion => cmd::GET_SYSTEM_VERSION,
            GetBasicVersion => cmd::GET_BASIC_VERSION,
            GetErrorInformation => cmd::GET_ERROR_INFORMATION,
            PowerOn => cmd::POWER_ON,
            PowerOff => cmd::POWER_OFF,
            IsPowerOn => cmd::IS_POWER_ON,
            ReleaseAllServos { .. } => cmd::RELEASE_ALL_SERVOS,
            SetFreshMode(_) => cmd::SET_FRESH_MODE,
            GetAngles => cmd::GET_ANGLES,
            SendAngle { .. } => cmd::SEND_ANGLE,
            SendAngles { .. } => cmd::SEND_ANGLES,
            GetCoords => cmd::GET_COORDS,
            SendCoords { .. } => cmd::SEND_COORDS,
            Stop => cmd::STOP,
            IsInPosition { .. } => cmd::IS_IN_POSITION,
            IsMoving => cmd::IS_MOVING,
            GetEncoder { .. } => cmd::GET_ENCODER,
            GetEncoders => cmd::GET_ENCODERS,
            FocusAllServos => cmd::FOCUS_ALL_SERVOS,
            SetColor { .. } => cmd::SET_COLOR,
        }
    }

    /// pymycobot's method name, for messages.
    pub fn name(&self) -> &'static str {
        command_name(self.code())
    }

    /// What the reply carries.
    pub fn reply_shape(&self) -> ReplyShape {
        reply_shape(self.code()).unwrap_or(ReplyShape::None)
    }

    /// The frame to write.
    pub fn to_frame(&self) -> Frame {
        use Command::*;
        let mut p = Vec::with_capacity(14);
        match self {
            SetFreshMode(latest) => p.push(*latest as u8),
            SendAngle { joint, angle, speed } => {
                p.push(*joint);
                p.extend_from_slice(&angle.to_be_bytes());
                p.push(*speed);
            }
            SendAngles { angles, speed } => {
                push_i16s(&mut p, angles);
                p.push(*speed);
            }
            SendCoords { coords, speed, mode } => {
                push_i16s(&mut p, coords);
                p.push(*speed);
                p.push(*mode);
            }
            IsInPosition { values, coords } => {
                push_i16s(&mut p, values);
                p.push(*coords as u8);
            }
            FocusAllServos => p.push(0),
            SetColor { r, g, b } => p.extend_from_slice(&[*r, *g, *b]),
            ReleaseAllServos { undamped } => p.extend(undamped.map(u8::from)),
            GetEncoder { joint } => p.push(*joint),
            GetModifyVersion | GetSystemVersion | GetBasicVersion | GetErrorInformation | PowerOn | PowerOff
            | IsPowerOn | GetAngles | GetCoords | Stop | IsMoving | GetEncoders => {}
        }
        Frame { cmd: self.code(), payload: p }
    }

    /// Wire bytes of this command.
    pub fn encode(&self) -> Vec<u8> {
        self.to_frame().encode()
    }

    /// Parses a request frame (what the firmware, or the emulator, receives).
    pub fn parse(frame: &Frame) -> Result<Command, CodecError> {
        use Command::*;
        let p = &frame.payload;
        let want = |n: usize| {
            if p.len() == n {
                Ok(())
            } else {
                Err(CodecError::PayloadLength { cmd: frame.cmd, expected: n, got: p.len() })
            }
        };
        let flag = |b: u8| match b {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(CodecError::BadField { cmd: frame.cmd, value: v }),
        };
        let plain = |c: Command| want(0).map(|_| c);
        match frame.cmd {
            cmd::GET_MODIFY_VERSION => plain(GetModifyVersion),
            cmd::GET_SYSTEM_VERSION => plain(GetSystemVersion),
            cmd::GET_BASIC_VERSION => plain(GetBasicVersion),
            cmd::GET_ERROR_INFORMATION => plain(GetErrorInformation),
            cmd::POWER_ON => plain(PowerOn),
            cmd::POWER_OFF => plain(PowerOff),
            cmd::IS_POWER_ON => plain(IsPowerOn),
            cmd::RELEASE_ALL_SERVOS => match p.len() {
                0 => Ok(ReleaseAllServos { undamped: None }),
                _ => {
                    want(1)?;
                    Ok(ReleaseAllServos { undamped: Some(flag(p[0])?) })
                }
            },
            cmd::GET_ENCODER => {
                want(1)?;
                // pymycobot allows 7 (a gripper's servo) besides joints 1–6.
                if !(1..=7).contains(&p[0]) {
                    return Err(CodecError::JointId(p[0]));
                }
                Ok(GetEncoder { joint: p[0] })
            }
            cmd::GET_ANGLES => plain(GetAngles),
            cmd::GET_COORDS => plain(GetCoords),
            cmd::STOP => plain(Stop),
            cmd::IS_MOVING => plain(IsMoving),
            cmd::GET_ENCODERS => plain(GetEncoders),
            cmd::SET_FRESH_MODE => {
                want(1)?;
                Ok(SetFreshMode(flag(p[0])?))
            }
            cmd::SEND_ANGLE => {
                want(4)?;
                if !(1..=6).contains(&p[0]) {
                    return Err(CodecError::JointId(p[0]));
                }
                Ok(SendAngle { joint: p[0], angle: i16::from_be_bytes([p[1], p[2]]), speed: check_speed(p[3])? })
            }
            cmd::SEND_ANGLES => {
                want(13)?;
                Ok(SendAngles { angles: read_i16s(p), speed: check_speed(p[12])? })
            }
            cmd::SEND_COORDS => {
                want(14)?;
                Ok(SendCoords { coords: read_i16s(p), speed: check_speed(p[12])?, mode: p[13] })
            }
            cmd::IS_IN_POSITION => {
                want(13)?;
                Ok(IsInPosition { values: read_i16s(p), coords: flag(p[12])? })
            }
            cmd::FOCUS_ALL_SERVOS => {
                want(1)?;
                if p[0] != 0 {
                    return Err(CodecError::BadField { cmd: frame.cmd, value: p[0] });
                }
                Ok(FocusAllServos)
            }
            cmd::SET_COLOR => {
                want(3)?;
                Ok(SetColor { r: p[0], g: p[1], b: p[2] })
            }
            c => Err(CodecError::UnknownCommand(c)),
        }
    }
}

/// pymycobot's method name for a command byte.
pub fn command_name(code: u8) -> &'static str {
    match code {
        cmd::GET_MODIFY_VERSION => "get_modify_version",
        cmd::GET_SYSTEM_VERSION => "get_system_version",
        cmd::GET_BASIC_VERSION => "get_basic_version",
        cmd::GET_ERROR_INFORMATION => "get_error_information",
        cmd::POWER_ON => "power_on",
        cmd::POWER_OFF => "power_off",
        cmd::IS_POWER_ON => "is_power_on",
        cmd::RELEASE_ALL_SERVOS => "release_all_servos",
        cmd::SET_FRESH_MODE => "set_fresh_mode",
        cmd::GET_ANGLES => "get_angles",
        cmd::SEND_ANGLE => "send_angle",
        cmd::SEND_ANGLES => "send_angles",
        cmd::GET_COORDS => "get_coords",
        cmd::SEND_COORDS => "send_coords",
        cmd::STOP => "stop",
        cmd::IS_IN_POSITION => "is_in_position",
        cmd::IS_MOVING => "is_moving",
        cmd::GET_ENCODER => "get_encoder",
        cmd::GET_ENCODERS => "get_encoders",
        cmd::FOCUS_ALL_SERVOS => "focus_all_servos",
        cmd::SET_COLOR => "set_color",
        _ => "unknown command",
    }
}

/// A reply's contents, in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    /// One byte: a status, a flag, or the firmware version × 10.
    Byte(u8),
    /// One i16 (an encoder count).
    Int16(i16),
    /// Six i16: angles (centidegrees), coordinates or encoder counts.
    Six([i16; 6]),
}

/// Why a reply frame was not accepted as the answer to a request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    #[error("reply is for {got} (cmd {got_code:#04x}), not {expected}")]
    OtherCommand { expected: &'static str, got: &'static str, got_code: u8 },
    #[error("{command} takes no reply")]
    NoReplyExpected { command: &'static str },
    #[error("{command} reply has {got} payload bytes, expected {expected}")]
    Length { command: &'static str, expected: usize, got: usize },
}

impl Reply {
    /// Decodes `frame` as the reply to command byte `expected`. The shape (payload length)
    /// must match exactly; pymycobot's length-driven guessing is what let mixed-up frames
    /// through as positions.
    pub fn decode(expected: u8, frame: &Frame) -> Result<Reply, ReplyError> {
        let command = command_name(expected);
        if frame.cmd != expected {
            return Err(ReplyError::OtherCommand {
                expected: command,
                got: command_name(frame.cmd),
                got_code: frame.cmd,
            });
        }
        let got = frame.payload.len();
        match reply_shape(expected).unwrap_or(ReplyShape::None) {
            ReplyShape::None => Err(ReplyError::NoReplyExpected { command }),
            ReplyShape::Byte if got == 1 => Ok(Reply::Byte(frame.payload[0])),
            ReplyShape::Byte => Err(ReplyError::Length { command, expected: 1, got }),
            ReplyShape::Int16 if got == 2 => Ok(Reply::Int16(i16::from_be_bytes([frame.payload[0], frame.payload[1]]))),
            ReplyShape::Int16 => Err(ReplyError::Length { command, expected: 2, got }),
            ReplyShape::Six if got == 12 => Ok(Reply::Six(read_i16s(&frame.payload))),
            ReplyShape::Six => Err(ReplyError::Length { command, expected: 12, got }),
        }
    }

    /// The reply frame for command byte `cmd` (what the firmware, or the emulator, writes).
    pub fn to_frame(&self, cmd: u8) -> Frame {
        let payload = match self {
            Reply::Byte(b) => vec![*b],
            Reply::Int16(v) => v.to_be_bytes().to_vec(),
            Reply::Six(v) => {
                let mut p = Vec::with_capacity(12);
                push_i16s(&mut p, v);
                p
            }
        };
        Frame { cmd, payload }
    }
}

/// Why the decoder dropped bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipReason {
    /// Bytes before any `FE FE` header.
    NoHeader,
    /// A header whose LEN byte (read as signed, like pymycobot) is outside 2–30.
    BadLength(i8),
    /// A header whose frame does not end in `FA` where LEN says: a truncated frame or noise.
    NoFooter,
    /// A well-formed frame that another plausible frame overlaps: a whole frame that starts
    /// inside it and continues past its end, or one that lies inside it while more bytes
    /// follow. That is the signature of a frame cut short and followed by another (whose
    /// byte happens to sit where the cut one's footer belongs). Without a checksum the
    /// outer reading cannot be trusted, so it is dropped: a retry, never a wrong value.
    Ambiguous,
}

/// What the decoder found next in the stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Event {
    Frame(Frame),
    Skipped { bytes: usize, reason: SkipReason },
}

/// Counts of what a decoder has seen, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    pub frames: u64,
    pub skipped_bytes: u64,
    pub skip_events: u64,
    /// Frames that waited for the line to fall quiet before they were trusted.
    pub waited_for_quiet: u64,
}

/// Which side of the link a [`Decoder`] reads.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Replies from the arm, the noisy direction (servo-bus bytes, cut-off frames): a frame
    /// that a plausible frame overlaps is checked against the bytes that follow it.
    #[default]
    Replies,
    /// Requests to the arm, as the firmware (or the emulator) reads them: every
    /// well-formed frame is taken as it stands, the way the firmware does; requests follow
    /// each other back to back, so the bytes after a frame say nothing about it.
    Requests,
}

/// Streaming frame decoder: push bytes as they arrive, pull events.
///
/// A frame is well-formed when `FE FE` is followed by a LEN in 2–30 and the byte LEN + 2
/// further on is `FA`. Such a frame is trusted on its LEN byte, whatever its payload holds
/// (`FE` bytes included): it is returned at once, except in one case. When a *plausible*
/// header ([`plausible_header`]: a known command with a LEN its request or reply has)
/// starts inside it, the bytes around it decide:
/// - that inner frame is whole and continues past the outer one's end: the outer one was
///   cut short, and is dropped ([`SkipReason::Ambiguous`]); the inner one comes next;
/// - it lies whole inside the outer one and more bytes follow: dropped as well (a cut
///   frame, another frame, then the rest of the stream);
/// - the inner candidate is refuted (no `FA` where its LEN says): the outer is returned;
/// - the line fell quiet before that was decided ([`Decoder::quiet`]): the outer frame is
///   returned. In this request/reply protocol nothing follows a reply, while a cut frame
///   is followed by the rest of what the arm sent.
///
/// Once the events are drained it holds at most [`MAX_PENDING`] bytes.
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    stats: DecoderStats,
    direction: Direction,
    quiet: bool,
}

impl Decoder {
    /// A decoder for replies (the driver's side).
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// A decoder for requests (the firmware's side: the emulator).
    pub fn requests() -> Decoder {
        Decoder { direction: Direction::Requests, ..Decoder::default() }
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        if !bytes.is_empty() {
            self.quiet = false;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Tells the decoder that no byte has arrived for a while (the caller's read timed
    /// out): a frame waiting only for what follows it is trusted by the next
    /// [`Decoder::next_event`]. Bytes pushed afterwards cancel it.
    pub fn quiet(&mut self) {
        self.quiet = true;
    }

    /// Whether a whole frame is held back until the line falls quiet (or more bytes
    /// decide it); the caller should then read with a short timeout and call
    /// [`Decoder::quiet`] when it expires.
    pub fn awaiting_quiet(&self) -> bool {
        matches!(self.candidate(), Candidate::Doubtful { .. } | Candidate::Stalled)
    }

    /// Drops everything buffered (after flushing the port before a request).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.quiet = false;
    }

    /// Bytes buffered and not yet returned as events.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Running counts.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    fn skip(&mut self, bytes: usize, reason: SkipReason) -> Option<Event> {
        self.buf.drain(..bytes);
        self.stats.skipped_bytes += bytes as u64;
        self.stats.skip_events += 1;
        Some(Event::Skipped { bytes, reason })
    }

    /// What the buffer starts with.
    fn candidate(&self) -> Candidate {
        let b = &self.buf;
        if b.is_empty() {
            return Candidate::NeedMore;
        }
        let start = match b.windows(2).position(|w| w == [HEADER, HEADER]) {
            Some(s) => s,
            // Keep a trailing lone FE: it may be the first half of a header.
            None => {
                let keep = usize::from(b.last() == Some(&HEADER));
                let drop = b.len() - keep;
                return if drop > 0 { Candidate::Skip(drop, SkipReason::NoHeader) } else { Candidate::NeedMore };
            }
        };
        if start > 0 {
            return Candidate::Skip(start, SkipReason::NoHeader);
        }
        if b.len() < 3 {
            return Candidate::NeedMore;
        }
        let len = b[2] as i8;
        if len < MIN_LEN as i8 || len > MAX_LEN as i8 {
            return Candidate::Skip(1, SkipReason::BadLength(len));
        }
        let total = len as usize + 3;
        if b.len() < total {
            // A cut-off frame followed by a whole one: the whole one starts inside the
            // cut one's claimed length, which then waits for bytes that never come. Once
            // the line is quiet the cut one is dropped and the whole one comes out.
            return if whole_frame_inside(b) { Candidate::Stalled } else { Candidate::NeedMore };
        }
        if b[total - 1] != FOOTER {
            return Candidate::Skip(1, SkipReason::NoFooter);
        }
        if self.direction == Direction::Requests {
            return Candidate::Whole(total);
        }
        match overlap(b, total) {
            Overlap::None => Candidate::Whole(total),
            Overlap::Cut => Candidate::Skip(1, SkipReason::Ambiguous),
            Overlap::Undecided => Candidate::Doubtful { total },
        }
    }

    /// The next frame or skipped run, or `None` when more bytes (or quiet) are needed.
    pub fn next_event(&mut self) -> Option<Event> {
        let total = match self.candidate() {
            Candidate::NeedMore => return None,
            Candidate::Skip(n, why) => return self.skip(n, why),
            Candidate::Whole(total) => total,
            Candidate::Doubtful { total } if self.quiet => {
                self.stats.waited_for_quiet += 1;
                total
            }
            Candidate::Doubtful { .. } => return None,
            Candidate::Stalled if self.quiet => return self.skip(1, SkipReason::Ambiguous),
            Candidate::Stalled => return None,
        };
        let b = &self.buf;
        let frame = Frame { cmd: b[3], payload: b[4..total - 1].to_vec() };
        self.buf.drain(..total);
        self.stats.frames += 1;
        Some(Event::Frame(frame))
    }

    /// The next whole frame, dropping skipped bytes; `None` when more bytes are needed.
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            match self.next_event()? {
                Event::Frame(f) => return Some(f),
                Event::Skipped { .. } => continue,
            }
        }
    }
}

/// What the buffer starts with, as [`Decoder::candidate`] sees it.
enum Candidate {
    NeedMore,
    Skip(usize, SkipReason),
    /// A well-formed frame of this many bytes, to be returned.
    Whole(usize),
    /// A well-formed frame that waits for the line to fall quiet (or for more bytes).
    Doubtful {
        total: usize,
    },
    /// An incomplete frame with a whole, plausible frame inside it: dropped once the line
    /// falls quiet.
    Stalled,
}

/// Whether a whole, plausible frame starts after the header of the (incomplete) frame at
/// the start of `b`.
fn whole_frame_inside(b: &[u8]) -> bool {
    (2..b.len().saturating_sub(4)).any(|j| {
        b[j] == HEADER
            && b[j + 1] == HEADER
            && plausible_header(b[j + 2], b[j + 3])
            && b.get(j + b[j + 2] as usize + 2) == Some(&FOOTER)
    })
}

/// How other plausible frames overlap the well-formed candidate `b[..total]`.
enum Overlap {
    /// None does (or every one is refuted by the bytes buffered).
    None,
    /// One shows the candidate to be a cut-off frame: drop it.
    Cut,
    /// Whether one does depends on bytes not yet received, or on whether any come.
    Undecided,
}

fn overlap(b: &[u8], total: usize) -> Overlap {
    let followed = b.len() > total;
    // An implausible frame (unknown command, or a LEN its command never has) hiding a
    // plausible one is the noise, not the other way round.
    let outer_plausible = plausible_header(b[2], b[3]);
    let mut undecided = false;
    // An inner header needs its LEN and CMD inside the candidate, before the footer.
    for j in 3..total.saturating_sub(4) {
        if b[j] != HEADER || b[j + 1] != HEADER || !plausible_header(b[j + 2], b[j + 3]) {
            continue;
        }
        if !outer_plausible {
            return Overlap::Cut;
        }
        let end = j + b[j + 2] as usize + 3;
        match b.get(end - 1) {
            Some(&FOOTER) if end > total => return Overlap::Cut,
            Some(&FOOTER) if followed => return Overlap::Cut,
            Some(&FOOTER) => undecided = true,
            Some(_) => {}
            None => undecided = true,
        }
    }
    if undecided {
        Overlap::Undecided
    } else {
        Overlap::None
    }
}

/// Decodes every complete frame of a reply stream (convenience for tests and
/// recordings); the end of `bytes` counts as the line falling quiet.
pub fn decode_all(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::new();
    d.push(bytes);
    let mut out: Vec<Frame> = std::iter::from_fn(|| d.next_frame()).collect();
    d.quiet();
    out.extend(std::iter::from_fn(|| d.next_frame()));
    out
}

/// Decodes every complete frame of a request stream (what the arm receives).
pub fn decode_requests(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::requests();
    d.push(bytes);
    std::iter::from_fn(|| d.next_frame()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unhex(s: &str) -> Vec<u8> {
        s.split_whitespace().map(|h| u8::from_str_radix(h, 16).unwrap()).collect()
    }

    #[test]
    fn reference_vectors_from_pymycobot() {
        assert_eq!(hex(&Command::PowerOn.encode()), "fe fe 02 10 fa");
        assert_eq!(hex(&Command::GetAngles.encode()), "fe fe 02 20 fa");
        assert_eq!(hex(&Command::GetSystemVersion.encode()), "fe fe 02 02 fa");
        assert_eq!(
            hex(&Command::send_angles_deg(&[10.0, 20.0, -5.0, 0.0, 0.0, 0.0], 50).unwrap().encode()),
            "fe fe 0f 22 03 e8 07 d0 fe 0c 00 00 00 00 00 00 32 fa"
        );
        assert_eq!(hex(&Command::send_angle_deg(1, -45.5, 30).unwrap().encode()), "fe fe 06 21 01 ee 3a 1e fa");
        assert_eq!(hex(&Command::SetColor { r: 255, g: 0, b: 128 }.encode()), "fe fe 05 6a ff 00 80 fa");
    }

    #[test]
    fn reference_replies_decode() {
        let frames = decode_all(&unhex("fe fe 0e 20 03 e8 07 d0 fe 0c 00 00 00 00 00 00 fa"));
        assert_eq!(frames.len(), 1);
        let Reply::Six(v) = Reply::decode(cmd::GET_ANGLES, &frames[0]).unwrap() else { panic!("shape") };
        assert_eq!(v.map(wire_to_angle), [10.0, 20.0, -5.0, 0.0, 0.0, 0.0]);
        let frames = decode_all(&unhex("fe fe 03 02 24 fa"));
        assert_eq!(Reply::decode(cmd::GET_SYSTEM_VERSION, &frames[0]).unwrap(), Reply::Byte(0x24));
    }

    #[test]
    fn truncation_toward_zero_matches_python_int() {
        assert_eq!(angle_to_wire(0.29).unwrap(), 28);
        assert_eq!(angle_to_wire(-0.29).unwrap(), -28);
        assert_eq!(angle_to_wire(-45.5).unwrap(), -4550);
        assert_eq!(position_to_wire(412.67).unwrap(), 4126);
        assert!(angle_to_wire(400.0).is_err());
        assert!(angle_to_wire(f64::NAN).is_err());
    }

    #[test]
    fn other_commands_follow_the_rules() {
        assert_eq!(hex(&Command::PowerOff.encode()), "fe fe 02 11 fa");
        assert_eq!(hex(&Command::IsPowerOn.encode()), "fe fe 02 12 fa");
        assert_eq!(hex(&Command::ReleaseAllServos { undamped: None }.encode()), "fe fe 02 13 fa");
        assert_eq!(hex(&Command::SetFreshMode(true).encode()), "fe fe 03 16 01 fa");
        assert_eq!(hex(&Command::GetCoords.encode()), "fe fe 02 23 fa");
        assert_eq!(hex(&Command::Stop.encode()), "fe fe 02 29 fa");
        assert_eq!(hex(&Command::IsMoving.encode()), "fe fe 02 2b fa");
        assert_eq!(hex(&Command::GetEncoders.encode()), "fe fe 02 3d fa");
        assert_eq!(hex(&Command::FocusAllServos.encode()), "fe fe 03 57 00 fa");
        assert_eq!(hex(&Command::GetErrorInformation.encode()), "fe fe 02 07 fa");
        // send_coords([45.6, -63.4, 412.67, -90, 0, -90], 20, 1): x×10, angles×100.
        assert_eq!(
            hex(&Command::send_coords_mm(&[45.6, -63.4, 412.67, -90.0, 0.0, -90.0], 20, 1).unwrap().encode()),
            "fe fe 10 25 01 c8 fd 86 10 1e dc d8 00 00 dc d8 14 01 fa"
        );
        assert_eq!(
            hex(&Command::is_in_position(&[10.0, 20.0, -5.0, 0.0, 0.0, 0.0], false).unwrap().encode()),
            "fe fe 0f 2a 03 e8 07 d0 fe 0c 00 00 00 00 00 00 00 fa"
        );
    }

    #[test]
    fn decoder_handles_garbage_fe_inside_payloads_and_split_input() {
        let reply = unhex("fe fe 0e 20 03 e8 07 d0 fe 0c 00 00 00 00 00 00 fa");
        let mut stream = unhex("00 fe 13 fe fa fa fe fe 7f fe fe 01");
        stream.extend_from_slice(&reply);
        let mut d = Decoder::new();
        let mut frames = vec![];
        for chunk in stream.chunks(3) {
            d.push(chunk);
            while let Some(f) = d.next_frame() {
                frames.push(f);
            }
        }
        assert_eq!(frames, vec![Frame { cmd: 0x20, payload: reply[4..16].to_vec() }]);
    }

    #[test]
    fn bad_len_is_skipped_and_reported() {
        let mut d = Decoder::new();
        d.push(&unhex("fe fe 1f 20 fa fe fe 02 10 fa"));
        assert_eq!(d.next_event(), Some(Event::Skipped { bytes: 1, reason: SkipReason::BadLength(31) }));
        assert_eq!(d.next_frame(), Some(Frame { cmd: 0x10, payload: vec![] }));
        let mut d = Decoder::new();
        d.push(&unhex("fe fe 80 fe fe 03 02 24 fa"));
        assert_eq!(d.next_event(), Some(Event::Skipped { bytes: 1, reason: SkipReason::BadLength(-128) }));
        assert_eq!(d.next_frame(), Some(Frame { cmd: 0x02, payload: vec![0x24] }));
    }

    #[test]
    fn truncated_frame_then_whole_frame_yields_only_the_whole_one() {
        let whole = unhex("fe fe 0e 20 03 e8 07 d0 fe 0c 00 00 00 00 00 00 fa");
        for cut in 3..whole.len() - 1 {
            let mut s = whole[..cut].to_vec();
            s.extend_from_slice(&whole);
            let frames = decode_all(&s);
            assert_eq!(frames, vec![Frame { cmd: 0x20, payload: whole[4..16].to_vec() }], "cut {cut}");
        }
    }

    #[test]
    fn truncated_frame_whose_footer_slot_holds_fa_is_not_trusted() {
        // Reply for angles [10, 0, 2.5, …]: its byte 9 is FA. Truncated after 7 bytes,
        // then whole: the footer slot of the truncated one lands on that FA.
        let whole = Reply::Six([1000, 0, 250, 0, 0, 0]).to_frame(cmd::GET_ANGLES).encode();
        let mut s = whole[..7].to_vec();
        s.extend_from_slice(&whole);
        assert_eq!(s[16], FOOTER, "test premise: coincidental footer");
        let frames = decode_all(&s);
        assert_eq!(frames, vec![Frame { cmd: 0x20, payload: whole[4..16].to_vec() }]);
    }

    #[test]
    fn the_reply_of_issue_16_is_not_held_back() {
        // `fe fe 0b b8` inside a get_angles reply is no header of this protocol: the frame
        // comes out at once, without waiting for bytes that never come.
        let mut d = Decoder::new();
        d.push(&unhex("fe fe 0e 20 fe fe 0b b8 fc 18 fe 0c 00 00 00 00 fa"));
        assert!(!d.awaiting_quiet());
        let Some(Event::Frame(f)) = d.next_event() else { panic!("no frame") };
        assert_eq!(f.payload, unhex("fe fe 0b b8 fc 18 fe 0c 00 00 00 00"));
    }

    #[test]
    fn a_reply_holding_a_whole_frame_waits_for_quiet_or_for_what_follows() {
        // Angles whose bytes hold `fe fe 03 2b 01 fa`, a whole is_moving reply.
        let frame = unhex("fe fe 0e 20 00 00 00 fe fe 03 2b 01 fa 00 00 00 fa");
        let mut d = Decoder::new();
        d.push(&frame);
        assert!(d.awaiting_quiet());
        assert_eq!(d.next_event(), None);
        d.quiet();
        assert_eq!(d.next_event(), Some(Event::Frame(Frame { cmd: 0x20, payload: frame[4..16].to_vec() })));
        assert_eq!(d.stats().waited_for_quiet, 1);
        // The same bytes followed by more: a cut frame and another one; only the inner one
        // (and whatever follows) is trusted.
        let mut d = Decoder::new();
        d.push(&frame);
        d.push(&[0xFE]);
        assert_eq!(d.next_event(), Some(Event::Skipped { bytes: 1, reason: SkipReason::Ambiguous }));
        assert_eq!(d.next_frame(), Some(Frame { cmd: 0x2B, payload: vec![1] }));
    }

    #[test]
    fn requests_are_taken_as_they_stand() {
        // A request whose payload holds a whole frame, followed at once by the next request.
        let a = Command::SendAngles { angles: [0, -258, 0x032B, 0x01FA, 0, 0], speed: 50 };
        let b = Command::IsMoving;
        let mut s = a.encode();
        s.extend_from_slice(&b.encode());
        let frames = decode_requests(&s);
        assert_eq!(frames.iter().map(|f| Command::parse(f).unwrap()).collect::<Vec<_>>(), vec![a, b]);
    }

    #[test]
    fn reply_for_another_command_or_wrong_length_is_refused() {
        let f = Frame { cmd: cmd::IS_MOVING, payload: vec![1] };
        assert!(matches!(Reply::decode(cmd::GET_ANGLES, &f), Err(ReplyError::OtherCommand { .. })));
        let f = Frame { cmd: cmd::GET_ANGLES, payload: vec![1, 2] };
        assert!(matches!(Reply::decode(cmd::GET_ANGLES, &f), Err(ReplyError::Length { expected: 12, got: 2, .. })));
    }

    #[test]
    fn parse_rejects_malformed_requests() {
        assert_eq!(Command::parse(&Frame { cmd: 0x21, payload: vec![7, 0, 0, 10] }), Err(CodecError::JointId(7)));
        assert_eq!(
            Command::parse(&Frame { cmd: 0x22, payload: vec![0; 13].into_iter().chain([101]).skip(1).collect() }),
            Err(CodecError::Speed(101))
        );
        assert_eq!(Command::parse(&Frame { cmd: 0x99, payload: vec![] }), Err(CodecError::UnknownCommand(0x99)));
        assert!(Frame::new(0x22, vec![0; 29]).is_err());
    }
}
