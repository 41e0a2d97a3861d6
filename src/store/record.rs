//! The append-only record file that holds one trial's samples.
//!
//! Layout: an 8-byte magic `GZSAMP01`, a little-endian `u32` embedding dimension N_v,
//! then records. Each record is `len: u32 LE`, `crc32(payload): u32 LE`, `payload`.
//! A record is written with one `write_all` and made durable with `fsync` before the
//! append returns, so a killed process leaves at most one partial record at the end,
//! which the CRC (or the missing bytes) exposes on the next open.
//!
//! Sample payload: `t: f64`, `u: 4×f32`, `joints: 6×f32`, `tau: 4×f32`, `v: N_v×f32`,
//! `meta_len: u32`, `meta: meta_len bytes of JSON` (0 bytes: no metadata). All LE.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

use super::{Sample, StoreError};

/// Magic at the start of every samples file; the digits are the format version.
pub const MAGIC: &[u8; 8] = b"GZSAMP01";
/// Bytes before the first record: magic + N_v.
pub const HEADER_LEN: u64 = 12;
/// Largest payload a reader accepts; anything longer is treated as corruption.
const MAX_PAYLOAD: u32 = 64 << 20;

/// Encodes one sample as a record payload.
pub fn encode_sample(s: &Sample, n_v: usize) -> Result<Vec<u8>, StoreError> {
    if s.v.len() != n_v {
        return Err(StoreError::WrongEmbeddingDim { expected: n_v, got: s.v.len() });
    }
    let meta = match &s.meta {
        Some(m) => {
            serde_json::to_vec(m).map_err(|e| StoreError::Corrupt(format!("metadata does not serialize: {e}")))?
        }
        None => Vec::new(),
    };
    let mut out = Vec::with_capacity(8 + 14 * 4 + n_v * 4 + 4 + meta.len());
    out.extend_from_slice(&s.t.to_le_bytes());
    for x in s.u.iter().chain(&s.joints).chain(&s.tau).chain(&s.v) {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    out.extend_from_slice(&meta);
    Ok(out)
}

/// Decodes a record payload written by [`encode_sample`].
pub fn decode_sample(p: &[u8], n_v: usize) -> Result<Sample, String> {
    let fixed = 8 + (4 + 6 + 4 + n_v) * 4 + 4;
    if p.len() < fixed {
        return Err(format!("record of {} bytes is shorter than a sample ({fixed} bytes)", p.len()));
    }
    let f = |i: usize| f32::from_le_bytes(p[8 + 4 * i..12 + 4 * i].try_into().expect("4 bytes"));
    let t = f64::from_le_bytes(p[0..8].try_into().expect("8 bytes"));
    let u = [f(0), f(1), f(2), f(3)];
    let joints = [f(4), f(5), f(6), f(7), f(8), f(9)];
    let tau = [f(10), f(11), f(12), f(13)];
    let v = (0..n_v).map(|i| f(14 + i)).collect();
    let ml = u32::from_le_bytes(p[fixed - 4..fixed].try_into().expect("4 bytes")) as usize;
    if p.len() != fixed + ml {
        return Err(format!("record length {} does not match its metadata length {ml}", p.len()));
    }
    let meta = if ml == 0 {
        None
    } else {
        Some(serde_json::from_slice(&p[fixed..]).map_err(|e| format!("metadata is not JSON: {e}"))?)
    };
    Ok(Sample { t, u, joints, tau, v, meta })
}

/// Frames a payload as a record.
pub fn frame(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + payload.len());
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// What reading a samples file found.
pub struct ReadResult {
    pub samples: Vec<Sample>,
    /// Byte offset just past the last intact record.
    pub good_len: u64,
    /// Bytes after `good_len` (a torn or corrupt tail), and why they were rejected.
    pub torn: Option<(u64, String)>,
}

/// Creates a new samples file with its header, durable before returning.
pub fn create(path: &Path, n_v: usize) -> Result<(), StoreError> {
    let mut f = OpenOptions::new().write(true).create_new(true).open(path).map_err(|e| StoreError::io(path, e))?;
    let mut h = MAGIC.to_vec();
    h.extend_from_slice(&(n_v as u32).to_le_bytes());
    f.write_all(&h).map_err(|e| StoreError::io(path, e))?;
    f.sync_all().map_err(|e| StoreError::io(path, e))?;
    Ok(())
}

/// The embedding size in a samples file's header, if the header is intact.
pub fn header_n_v(path: &Path) -> Option<usize> {
    let mut h = [0u8; HEADER_LEN as usize];
    File::open(path).and_then(|mut f| f.read_exact(&mut h)).ok()?;
    (&h[..8] == MAGIC).then(|| u32::from_le_bytes(h[8..12].try_into().expect("4 bytes")) as usize)
}

/// Reads every intact record; stops at the first torn or corrupt one.
pub fn read_all(path: &Path, n_v: usize) -> Result<ReadResult, StoreError> {
    let mut buf = Vec::new();
    File::open(path).and_then(|mut f| f.read_to_end(&mut buf)).map_err(|e| StoreError::io(path, e))?;
    if buf.len() < HEADER_LEN as usize || &buf[..8] != MAGIC {
        return Err(StoreError::Corrupt(format!(
            "{} is not a gaze samples file (bad or missing header; expected magic {:?})",
            path.display(),
            std::str::from_utf8(MAGIC).unwrap_or("?")
        )));
    }
    let file_nv = u32::from_le_bytes(buf[8..12].try_into().expect("4 bytes")) as usize;
    if file_nv != n_v {
        return Err(StoreError::Corrupt(format!(
            "{} holds embeddings of dimension {file_nv}, but its trial says {n_v}",
            path.display()
        )));
    }
    let mut pos = HEADER_LEN as usize;
    let mut samples = Vec::new();
    let mut torn = None;
    while pos < buf.len() {
        let rest = buf.len() - pos;
        if rest < 8 {
            torn = Some(((rest) as u64, format!("{rest} bytes, shorter than a record header")));
            break;
        }
        let len = u32::from_le_bytes(buf[pos..pos + 4].try_into().expect("4 bytes"));
        let crc = u32::from_le_bytes(buf[pos + 4..pos + 8].try_into().expect("4 bytes"));
        if len > MAX_PAYLOAD || (len as usize) > rest - 8 {
            torn = Some((rest as u64, format!("record at byte {pos} claims {len} bytes, {} remain", rest - 8)));
            break;
        }
        let payload = &buf[pos + 8..pos + 8 + len as usize];
        if crc32fast::hash(payload) != crc {
            torn = Some((rest as u64, format!("record at byte {pos} fails its CRC check")));
            break;
        }
        match decode_sample(payload, n_v) {
            Ok(s) => samples.push(s),
            Err(why) => {
                torn = Some((rest as u64, format!("record at byte {pos}: {why}")));
                break;
            }
        }
        pos += 8 + len as usize;
    }
    Ok(ReadResult { samples, good_len: pos as u64, torn })
}

/// An open samples file positioned for appending.
pub struct Appender {
    file: File,
}

impl Appender {
    /// Opens for appending after `good_len`, cutting off any torn tail first so that new
    /// records never follow garbage.
    pub fn open(path: &Path, good_len: u64) -> Result<Appender, StoreError> {
        let mut file = OpenOptions::new().read(true).write(true).open(path).map_err(|e| StoreError::io(path, e))?;
        let len = file.metadata().map_err(|e| StoreError::io(path, e))?.len();
        if len != good_len {
            file.set_len(good_len).map_err(|e| StoreError::io(path, e))?;
            file.sync_all().map_err(|e| StoreError::io(path, e))?;
        }
        file.seek(SeekFrom::Start(good_len)).map_err(|e| StoreError::io(path, e))?;
        Ok(Appender { file })
    }

    /// Writes framed records in one write and fsyncs.
    pub fn append(&mut self, bytes: &[u8], path: &Path) -> Result<(), StoreError> {
        self.file.write_all(bytes).map_err(|e| StoreError::io(path, e))?;
        self.file.sync_data().map_err(|e| StoreError::io(path, e))
    }
}
