//! The visual memory on the service's side: what is remembered, when, and how a question
//! is answered. The database is `store::memory`.
//!
//! - **What.** Every frame the daemon scores anyway: each look's attempts (and the return
//!   to the best view), the views the instruction layer resolved (presets, relative moves,
//!   a patrol's stops, a watch's view), a watch's checks, and the search's views
//!   ([`remember`] is the one function they call). Each with its embedding, the time on the
//!   service's clock as Unix time, the joints, p, the model, the room state the daemon
//!   believed (`RoomState::trial`), the score it got when it was scored, and a thumbnail.
//! - **Off the hot path.** [`remember`] only queues the frame (a bounded channel of
//!   `memory.queue` frames); the `gaze-memory` thread makes the thumbnail and writes
//!   batches in one transaction. A full queue drops the frame and counts it
//!   (`gaze_memory_dropped_total`); it never waits.
//! - **Never in privacy mode.** [`remember`] refuses a frame while privacy mode is on (and
//!   the privacy frame always), and the writer checks the flag again just before writing,
//!   so a frame queued before the switch is not written after it.
//! - **Forgetting** (`DELETE /memory`, optionally `?before=`) deletes the rows, and frames
//!   still queued that were seen before that time are dropped when their turn comes.
//! - **Asking** ([`query`]): the text's embedding against every remembered embedding (brute
//!   force over the one-byte copies, then the best candidates re-scored exactly), each
//!   candidate's score put through the same calibration that decides a look's `found`
//!   (`Brain::confirm`). A frame "counts as seen" when that says found. The answer is
//!   ordered: the sure sightings (confidence ≥ 0.9) newest first, then the other frames
//!   that count as seen newest first, then the rest by score. The
//!   candidates are the best `4 × limit` (at least 64) by score, widened fourfold while
//!   every candidate still counts as seen, so "the last time" is the last among all the
//!   frames that show it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::actors::camera::Captured;
use super::brain::Confirmation;
use super::motion::Joints;
use super::{Core, ServiceError};
use crate::store::memory::{FrameMeta, MemoryDb, MemoryLimits, NewFrame};

/// `[memory]`: the visual memory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    /// Remember the frames the daemon scores. Default on.
    pub enabled: bool,
    /// Most frames kept; past it the oldest go first. Default 100,000.
    pub max_frames: usize,
    /// Most megabytes kept (embeddings and thumbnails, 256 bytes a row besides); past it
    /// the oldest go first. Default 1024 (100,000 frames of 512 values and 3 KB thumbnails
    /// take about 560 MB).
    pub max_mb: u64,
    /// Width of a thumbnail, pixels (the height keeps the frame's proportions). Default 160.
    pub thumbnail_px: u32,
    /// JPEG quality of a thumbnail, 1–100. Default 70.
    pub thumbnail_quality: u8,
    /// Frames waiting for the writer at most; one more is dropped (and counted). Default 64.
    pub queue: usize,
    /// The database file; `<model.dir>/memory.sqlite` when unset.
    pub path: Option<PathBuf>,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        MemoryConfig {
            enabled: true,
            max_frames: 100_000,
            max_mb: 1024,
            thumbnail_px: 160,
            thumbnail_quality: 70,
            queue: 64,
            path: None,
        }
    }
}

impl MemoryConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.max_frames == 0 || self.max_frames > 10_000_000 {
            return Err(format!("memory.max_frames {} must be within 1–10000000", self.max_frames));
        }
        if self.max_mb == 0 {
            return Err("memory.max_mb must be at least 1".into());
        }
        if !(16..=1024).contains(&self.thumbnail_px) {
            return Err(format!("memory.thumbnail_px {} must be within 16–1024", self.thumbnail_px));
        }
        if !(1..=100).contains(&self.thumbnail_quality) {
            return Err(format!("memory.thumbnail_quality {} must be within 1–100", self.thumbnail_quality));
        }
        if self.queue == 0 || self.queue > 100_000 {
            return Err(format!("memory.queue {} must be within 1–100000", self.queue));
        }
        Ok(())
    }
}

/// What the writer is sent: a frame (its thumbnail is made there), or a flush's marker.
enum Queued {
    Frame { frame: Box<NewFrame>, image: Arc<image::RgbImage> },
    Flush(tokio::sync::oneshot::Sender<()>),
}

/// The service's memory: the database (when on and opened), the writer's queue, counters.
pub struct Memory {
    db: Option<Arc<MemoryDb>>,
    tx: Mutex<Option<SyncSender<Queued>>>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    privacy: Arc<AtomicBool>,
    /// Frames seen before this (Unix seconds, as bits) are not written: a forgetting's time.
    forgotten_before: Arc<AtomicU64>,
    /// Why the memory is off, when it is.
    off: Option<String>,
    pub written: Arc<AtomicU64>,
    pub dropped: AtomicU64,
    pub failed: Arc<AtomicU64>,
    /// Unix time of the service clock's zero (`Core::started`).
    epoch: f64,
}

impl std::fmt::Debug for Memory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Memory").field("db", &self.db).field("off", &self.off).finish()
    }
}

/// What `GET /memory` without a query answers: what the memory holds.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct MemoryStatus {
    pub enabled: bool,
    /// Why it is off, when it is.
    pub off: Option<String>,
    pub frames: usize,
    /// The rows' bytes as the bound counts them.
    pub bytes: u64,
    /// The database's size on disk (with its WAL).
    pub file_bytes: u64,
    pub max_frames: usize,
    pub max_bytes: u64,
    /// The oldest and newest frames, Unix seconds.
    pub oldest: Option<f64>,
    pub newest: Option<f64>,
    pub written: u64,
    /// Frames dropped because the writer was behind.
    pub dropped: u64,
    pub failed: u64,
}

impl Memory {
    /// Opens the database (`memory.enabled`) and starts its writer thread. A database that
    /// does not open leaves the memory off, with an error line; the daemon runs on.
    pub fn start(cfg: &super::Settings, privacy: Arc<AtomicBool>) -> Memory {
        let m = &cfg.memory;
        let epoch = super::jobs::unix_now();
        let mut memory = Memory {
            db: None,
            tx: Mutex::new(None),
            thread: Mutex::new(None),
            privacy,
            forgotten_before: Arc::new(AtomicU64::new(0f64.to_bits())),
            off: None,
            written: Arc::default(),
            dropped: AtomicU64::new(0),
            failed: Arc::default(),
            epoch,
        };
        if !m.enabled {
            memory.off = Some("memory.enabled = false".into());
            return memory;
        }
        let path = memory_path(cfg);
        let limits = MemoryLimits { max_frames: m.max_frames, max_bytes: m.max_mb.saturating_mul(1 << 20) };
        let db = match MemoryDb::open(&path, limits) {
            Ok(db) => Arc::new(db),
            Err(e) => {
                tracing::error!("the visual memory is off: {e}");
                memory.off = Some(e.to_string());
                return memory;
            }
        };
        let (tx, rx) = mpsc::sync_channel(m.queue);
        let w = Writer {
            db: db.clone(),
            privacy: memory.privacy.clone(),
            forgotten_before: memory.forgotten_before.clone(),
            written: memory.written.clone(),
            failed: memory.failed.clone(),
            px: m.thumbnail_px,
            quality: m.thumbnail_quality,
        };
        match std::thread::Builder::new().name("gaze-memory".into()).spawn(move || w.run(rx)) {
            Ok(t) => {
                *memory.thread.lock().expect("memory thread") = Some(t);
                *memory.tx.lock().expect("memory queue") = Some(tx);
                memory.db = Some(db);
            }
            Err(e) => memory.off = Some(format!("the memory's writer thread did not start: {e}")),
        }
        memory
    }

    /// The database, or why there is none.
    pub fn db(&self) -> Result<&Arc<MemoryDb>, ServiceError> {
        self.db.as_ref().ok_or_else(|| {
            ServiceError::Conflict(format!(
                "the visual memory is off ({}); set memory.enabled = true and restart",
                self.off.as_deref().unwrap_or("not opened")
            ))
        })
    }

    /// Unix time of a service instant.
    pub fn unix_of(&self, core: &Core, at: tokio::time::Instant) -> f64 {
        self.epoch + core.uptime(at)
    }

    /// Unix time now on the service's clock.
    pub fn now(&self, core: &Core) -> f64 {
        self.unix_of(core, tokio::time::Instant::now())
    }

    /// Queues a frame for the writer; false when it was not (off, privacy, queue full).
    fn offer(&self, q: Queued) -> bool {
        if self.privacy.load(Ordering::SeqCst) {
            return false;
        }
        let tx = self.tx.lock().expect("memory queue");
        let Some(tx) = tx.as_ref() else { return false };
        match tx.try_send(q) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }

    /// Forgets the frames seen before `before` (Unix seconds; `None`: all of them, up to now).
    pub fn forget(&self, core: &Core, before: Option<f64>) -> Result<usize, ServiceError> {
        let db = self.db()?;
        // Never past now: a forgetting "before tomorrow" must not stop today's frames.
        let now = self.now(core).max(super::jobs::unix_now()) + 1e-3;
        let cut = before.unwrap_or(now).min(now);
        self.forgotten_before.fetch_max(cut.to_bits(), Ordering::SeqCst);
        let n = db.forget(before).map_err(|e| ServiceError::Internal(e.to_string()))?;
        Ok(n)
    }

    pub fn status(&self) -> MemoryStatus {
        let s = self.db.as_ref().map(|d| d.stats()).unwrap_or_default();
        let l = self.db.as_ref().map(|d| d.limits());
        MemoryStatus {
            enabled: self.db.is_some(),
            off: self.off.clone(),
            frames: s.frames,
            bytes: s.bytes,
            file_bytes: s.file_bytes,
            max_frames: l.map_or(0, |l| l.max_frames),
            max_bytes: l.map_or(0, |l| l.max_bytes),
            oldest: s.oldest,
            newest: s.newest,
            written: self.written.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
        }
    }

    /// Waits until the frames queued so far are written (tests, `gaze eval`), at most `max`
    /// when serving; with virtual timing until they are (the clock stands still meanwhile).
    pub async fn flush(&self, timing: super::timing::Timing, max: Duration) {
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let sent = {
            let g = self.tx.lock().expect("memory queue");
            g.as_ref().map(|t| t.send(Queued::Flush(tx)).is_ok()).unwrap_or(false)
        };
        if !sent {
            return;
        }
        let _ = timing.reply_within(rx, max).await;
    }

    /// Ends the writer after what is queued (service shutdown).
    pub fn shutdown(&self) {
        self.tx.lock().expect("memory queue").take();
        if let Some(t) = self.thread.lock().expect("memory thread").take() {
            let _ = t.join();
        }
    }
}

/// The database's file: `memory.path`, else `<model.dir>/memory.sqlite`.
pub fn memory_path(cfg: &super::Settings) -> PathBuf {
    cfg.memory.path.clone().unwrap_or_else(|| cfg.model.dir.join("memory.sqlite"))
}

struct Writer {
    db: Arc<MemoryDb>,
    privacy: Arc<AtomicBool>,
    forgotten_before: Arc<AtomicU64>,
    written: Arc<AtomicU64>,
    failed: Arc<AtomicU64>,
    px: u32,
    quality: u8,
}

impl Writer {
    fn run(self, rx: Receiver<Queued>) {
        while let Ok(first) = rx.recv() {
            let mut batch = vec![first];
            while batch.len() < 32 {
                match rx.try_recv() {
                    Ok(q) => batch.push(q),
                    Err(_) => break,
                }
            }
            let mut frames = Vec::with_capacity(batch.len());
            let mut flushes = Vec::new();
            for q in batch {
                match q {
                    Queued::Frame { mut frame, image } => {
                        frame.thumbnail = thumbnail(&image, self.px, self.quality);
                        frames.push(*frame);
                    }
                    Queued::Flush(tx) => flushes.push(tx),
                }
            }
            // Checked just before writing: a frame queued before privacy mode went on, or
            // seen before a forgetting, is not written.
            let cut = f64::from_bits(self.forgotten_before.load(Ordering::SeqCst));
            frames.retain(|f| f.t >= cut);
            if self.privacy.load(Ordering::SeqCst) {
                frames.clear();
            }
            if !frames.is_empty() {
                match self.db.insert(&frames) {
                    Ok(ids) => {
                        self.written.fetch_add(ids.len() as u64, Ordering::Relaxed);
                    }
                    Err(e) => {
                        self.failed.fetch_add(frames.len() as u64, Ordering::Relaxed);
                        tracing::warn!("visual memory: {e}");
                    }
                }
            }
            for tx in flushes {
                let _ = tx.send(());
            }
        }
    }
}

/// A small JPEG of the frame: `px` wide, the frame's proportions.
pub fn thumbnail(image: &image::RgbImage, px: u32, quality: u8) -> Vec<u8> {
    let (w, h) = image.dimensions();
    let tw = px.min(w).max(1);
    let th = ((u64::from(h) * u64::from(tw)) / u64::from(w.max(1))).max(1) as u32;
    let small = image::imageops::resize(image, tw, th, image::imageops::FilterType::Triangle);
    let mut out = Vec::new();
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
    if enc.encode_image(&small).is_err() {
        out.clear();
    }
    out
}

/// What saw a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// One of a look's attempts (or its return to the best view).
    Look,
    /// A view the instruction layer resolved (a preset, a relative move, a patrol's stop).
    View,
    /// A watch's check.
    Watch,
    /// One of the search's views (when a look's attempts missed).
    Search,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Look => "look",
            Source::View => "view",
            Source::Watch => "watch",
            Source::Search => "search",
        }
    }
}

/// Remembers a frame the daemon scored (the one function every scorer calls): the shot,
/// its embedding, where the arm was, and the score against the instruction when there was
/// one. Never waits; never in privacy mode (nor the privacy frame).
pub fn remember(
    core: &Core,
    source: Source,
    shot: &Captured,
    embedding: &[f32],
    joints: Joints,
    scored: Option<(&str, &Confirmation)>,
) {
    if shot.private || core.privacy.is_on() || embedding.is_empty() {
        return;
    }
    let view = core.brain.view();
    let frame = NewFrame {
        t: core.memory.unix_of(core, shot.requested),
        source: source.as_str().into(),
        instruction: scored.map(|(i, _)| i.to_string()),
        commanded: joints.commanded,
        measured: joints.measured,
        p: view.pb.p.clone(),
        model: view.model.clone(),
        room: core.room.borrow().trial.clone(),
        score: scored.map(|(_, c)| c.score),
        confidence: scored.map(|(_, c)| c.confidence),
        embedding: embedding.to_vec(),
        thumbnail: Vec::new(),
    };
    core.memory.offer(Queued::Frame { frame: Box::new(frame), image: shot.frame.image.clone() });
}

/// One remembered frame as a question's answer shows it.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct MemoryMatch {
    pub id: i64,
    /// When it was seen: Unix seconds, and RFC 3339 (UTC).
    pub t: f64,
    pub at: String,
    /// Seconds before the answer.
    pub age_s: f64,
    /// What saw it: `look`, `view`, `watch`, `search`.
    pub source: String,
    /// The instruction it was looking for then.
    pub instruction: Option<String>,
    pub joints: Joints,
    /// The room state the daemon believed then, and the model.
    pub room: Option<String>,
    pub model: Option<String>,
    /// The question's text against this frame: q·v, and the calibrated probability that
    /// the frame shows it (the calibration of a look's `found`).
    pub score: f64,
    pub confidence: f64,
    /// `confidence` ≥ 0.5: the frame counts as having seen it.
    pub seen: bool,
    pub thumbnail_url: String,
}

/// A question's answer.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct MemoryAnswer {
    pub query: String,
    /// The sure sightings (confidence ≥ 0.9) newest first, then the other frames that count
    /// as seen newest first, then the rest by score.
    pub frames: Vec<MemoryMatch>,
    /// The newest frame that counts as seen, when one does (the first of `frames`).
    pub last_seen: Option<MemoryMatch>,
    /// Frames remembered, all of which the question was scored against.
    pub remembered: usize,
    /// Frames re-scored exactly and put through the calibration.
    pub candidates: usize,
    /// Searching, ms (the text's embedding not included).
    pub search_ms: f64,
    pub text_embedding_ms: f64,
}

impl MemoryAnswer {
    /// The answer in one sentence ("seen 3 min ago (2026-…), joints …" or "not seen").
    pub fn sentence(&self) -> String {
        match &self.last_seen {
            Some(m) => format!(
                "I last saw {} {} ({}), at joints [{}] (frame {}, confidence {:.2}).",
                self.query,
                ago(m.age_s),
                m.at,
                m.joints.commanded.iter().map(|j| format!("{j:.0}")).collect::<Vec<_>>().join(", "),
                m.id,
                m.confidence
            ),
            None if self.remembered == 0 => "I remember nothing yet: the memory is empty.".to_string(),
            None => format!(
                "I have not seen {} in the {} frames I remember{}.",
                self.query,
                self.remembered,
                self.frames
                    .first()
                    .map(|m| format!(" (the best match, frame {}, has confidence {:.2})", m.id, m.confidence))
                    .unwrap_or_default()
            ),
        }
    }
}

/// "3 min ago", "2 h ago", "just now".
pub fn ago(s: f64) -> String {
    let s = s.max(0.0);
    if s < 10.0 {
        "just now".into()
    } else if s < 90.0 {
        format!("{s:.0} s ago")
    } else if s < 90.0 * 60.0 {
        format!("{:.0} min ago", s / 60.0)
    } else if s < 36.0 * 3600.0 {
        format!("{:.1} h ago", s / 3600.0)
    } else {
        format!("{:.1} days ago", s / 86400.0)
    }
}

/// Unix seconds as RFC 3339, UTC, to the millisecond.
pub use super::jobs::rfc3339;

/// A time as `?before=` takes it: Unix seconds, or RFC 3339 (`2026-12-24T18:00:00Z`, an
/// offset `+01:00`, fractional seconds).
pub fn parse_time(s: &str) -> Result<f64, String> {
    let s = s.trim();
    if let Ok(x) = s.parse::<f64>() {
        return if x.is_finite() && x >= 0.0 { Ok(x) } else { Err(format!("{s} is not a time")) };
    }
    let bad = || format!("\"{s}\" is neither Unix seconds nor an RFC 3339 time such as 2026-12-24T18:00:00Z");
    let b = s.as_bytes();
    if b.len() < 20
        || b[4] != b'-'
        || b[7] != b'-'
        || !matches!(b[10], b'T' | b't' | b' ')
        || b[13] != b':'
        || b[16] != b':'
    {
        return Err(bad());
    }
    let num = |r: std::ops::Range<usize>| s.get(r).and_then(|x| x.parse::<i64>().ok()).ok_or_else(bad);
    let (y, mo, d, h, mi, se) = (num(0..4)?, num(5..7)?, num(8..10)?, num(11..13)?, num(14..16)?, num(17..19)?);
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || se > 60 {
        return Err(bad());
    }
    let mut rest = &s[19..];
    let mut frac = 0.0;
    if let Some(r) = rest.strip_prefix('.') {
        let n = r.find(|c: char| !c.is_ascii_digit()).unwrap_or(r.len());
        frac = format!("0.{}", &r[..n]).parse::<f64>().map_err(|_| bad())?;
        rest = &r[n..];
    }
    let offset = match rest {
        "Z" | "z" => 0,
        o if o.len() == 6 && (o.starts_with('+') || o.starts_with('-')) && &o[3..4] == ":" => {
            let hh = o[1..3].parse::<i64>().map_err(|_| bad())?;
            let mm = o[4..6].parse::<i64>().map_err(|_| bad())?;
            let v = hh * 3600 + mm * 60;
            if o.starts_with('-') {
                -v
            } else {
                v
            }
        }
        _ => return Err(bad()),
    };
    // Days from civil.
    let (yy, mm) = if mo <= 2 { (y - 1, mo + 9) } else { (y, mo - 3) };
    let era = yy.div_euclid(400);
    let yoe = yy - era * 400;
    let doy = (153 * mm + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Ok((days * 86_400 + h * 3600 + mi * 60 + se - offset) as f64 + frac)
}

/// The first screen's size for a question asking for `limit` frames.
fn first_candidates(limit: usize) -> usize {
    (4 * limit).max(64)
}

/// Answers a question: the best-matching remembered frames, scored as a look's `found` is.
/// `q` is the text's embedding.
pub async fn query(
    core: &Core,
    text: &str,
    q: Vec<f32>,
    limit: usize,
    text_embedding_ms: f64,
) -> Result<MemoryAnswer, ServiceError> {
    let db = core.memory.db()?.clone();
    let t0 = std::time::Instant::now();
    // The frames queued so far are part of the answer (a look that just saw it), and with
    // virtual timing the answer must not depend on how far the writer got.
    core.memory.flush(core.timing, Duration::from_secs(1)).await;
    let remembered = db.stats().frames;
    let mut k = first_candidates(limit).min(remembered.max(1));
    let internal = |e: crate::store::memory::MemoryError| ServiceError::Internal(e.to_string());
    let scored: Vec<(FrameMeta, Confirmation)> = loop {
        let (db2, q2) = (db.clone(), q.clone());
        let frames = core
            .timing
            .blocking(move || {
                let ids: Vec<i64> = db2.nearest(&q2, k).into_iter().map(|(id, _)| id).collect();
                db2.frames(&ids)
            })
            .await
            .ok_or_else(|| ServiceError::Internal("the memory's read panicked".into()))?
            .map_err(internal)?;
        let q3 = q.clone();
        let (metas, embeddings): (Vec<FrameMeta>, Vec<Vec<f32>>) = frames.into_iter().unzip();
        let confirmations = core
            .brain
            .call(move |b| embeddings.iter().map(|v| b.confirm(&q3, v)).collect::<Result<Vec<_>, _>>())
            .await??;
        let all_seen = confirmations.iter().all(|c| c.found);
        if all_seen && k < remembered && !metas.is_empty() {
            k = (k * 4).min(remembered);
            continue;
        }
        break metas.into_iter().zip(confirmations).collect();
    };
    let now = core.memory.now(core);
    let mut matches: Vec<MemoryMatch> = scored
        .into_iter()
        .map(|(m, c)| MemoryMatch {
            id: m.id,
            t: m.t,
            at: rfc3339(m.t),
            age_s: (now - m.t).max(0.0),
            source: m.source,
            instruction: m.instruction,
            joints: Joints { commanded: m.commanded, measured: m.measured },
            room: m.room,
            model: m.model,
            score: c.score,
            confidence: c.confidence,
            seen: c.found,
            thumbnail_url: format!("{}/memory/{}/thumbnail.jpg", super::API_PREFIX, m.id),
        })
        .collect();
    let candidates = matches.len();
    order(&mut matches);
    matches.truncate(limit);
    let last_seen = matches.first().filter(|m| m.seen).cloned();
    Ok(MemoryAnswer {
        query: text.to_string(),
        frames: matches,
        last_seen,
        remembered,
        candidates,
        search_ms: t0.elapsed().as_secs_f64() * 1e3,
        text_embedding_ms,
    })
}

/// Confidence at which a remembered frame is a sure sighting. Over hundreds of frames a few
/// that do not show the thing pass the calibration's 0.5 by chance (0.55–0.75 in
/// `gaze eval search` and `memory_recall`, where frames that showed it scored 0.9–1.0), so
/// "last seen" is the newest sure frame where there is one.
pub const SURE: f64 = 0.9;

/// The answer's order: the sure sightings (seen, confidence ≥ [`SURE`]) newest first, then
/// the other frames that count as seen newest first, then the rest by score, best first.
pub fn order(m: &mut [MemoryMatch]) {
    let tier = |x: &MemoryMatch| match (x.seen, x.confidence >= SURE) {
        (true, true) => 0,
        (true, false) => 1,
        (false, _) => 2,
    };
    m.sort_by(|a, b| {
        tier(a).cmp(&tier(b)).then_with(|| {
            if tier(a) == 2 {
                b.score.total_cmp(&a.score)
            } else {
                b.t.total_cmp(&a.t).then(b.id.cmp(&a.id))
            }
        })
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_read_as_unix_seconds_or_rfc3339() {
        assert_eq!(parse_time("1766600000").unwrap(), 1_766_600_000.0);
        assert_eq!(parse_time("1970-01-01T00:00:00Z").unwrap(), 0.0);
        assert_eq!(parse_time("2026-12-24T18:00:00Z").unwrap(), 1_798_135_200.0);
        assert_eq!(parse_time("2026-12-24T19:00:00+01:00").unwrap(), 1_798_135_200.0);
        assert_eq!(parse_time("2026-12-24T18:00:00.5Z").unwrap(), 1_798_135_200.5);
        assert_eq!(parse_time(&rfc3339(1_798_135_200.25)).unwrap(), 1_798_135_200.25);
        for bad in ["yesterday", "2026-13-01T00:00:00Z", "2026-12-24", "-5", "2026-12-24T18:00:00"] {
            assert!(parse_time(bad).is_err(), "{bad}");
        }
    }

    fn m(id: i64, t: f64, score: f64, seen: bool) -> MemoryMatch {
        m_at(id, t, score, if seen { 0.9 } else { 0.1 })
    }

    fn m_at(id: i64, t: f64, score: f64, confidence: f64) -> MemoryMatch {
        MemoryMatch {
            id,
            t,
            at: String::new(),
            age_s: 0.0,
            source: "look".into(),
            instruction: None,
            joints: Joints { commanded: [0.0; 4], measured: [0.0; 6] },
            room: None,
            model: None,
            score,
            confidence,
            seen: confidence >= 0.5,
            thumbnail_url: String::new(),
        }
    }

    #[test]
    fn seen_frames_come_newest_first_then_the_rest_by_score() {
        let mut v = vec![
            m(1, 10.0, 0.9, true),
            m(2, 30.0, 0.6, true),
            m(3, 40.0, 0.5, false),
            m(4, 5.0, 0.55, false),
            m(5, 20.0, 0.7, true),
        ];
        order(&mut v);
        assert_eq!(v.iter().map(|x| x.id).collect::<Vec<_>>(), vec![2, 5, 1, 4, 3]);
    }

    /// A newer frame that only just passed the calibration comes after an older sure one.
    #[test]
    fn sure_sightings_come_before_newer_doubtful_ones() {
        let mut v =
            vec![m_at(1, 10.0, 0.8, 1.0), m_at(2, 30.0, 0.6, 0.56), m_at(3, 20.0, 0.7, 0.95), m_at(4, 40.0, 0.5, 0.2)];
        order(&mut v);
        assert_eq!(v.iter().map(|x| x.id).collect::<Vec<_>>(), vec![3, 1, 2, 4]);
    }

    #[test]
    fn the_config_is_checked() {
        assert!(MemoryConfig::default().validate().is_ok());
        assert!(MemoryConfig { max_frames: 0, ..Default::default() }.validate().is_err());
        assert!(MemoryConfig { thumbnail_quality: 0, ..Default::default() }.validate().is_err());
    }

    fn queued(t: f64) -> Queued {
        Queued::Frame {
            frame: Box::new(NewFrame {
                t,
                source: "look".into(),
                instruction: None,
                commanded: [0.0; 4],
                measured: [0.0; 6],
                p: vec![],
                model: None,
                room: None,
                score: None,
                confidence: None,
                embedding: vec![1.0, 0.0],
                thumbnail: Vec::new(),
            }),
            image: Arc::new(image::RgbImage::new(64, 48)),
        }
    }

    /// The writer's own checks: a frame queued before privacy mode went on, or seen before
    /// a forgetting's time, is not written when its turn comes.
    #[test]
    fn the_writer_drops_what_privacy_mode_or_a_forgetting_overtook() {
        let dir = tempfile::tempdir().unwrap();
        let limits = MemoryLimits { max_frames: 100, max_bytes: u64::MAX };
        let db = Arc::new(MemoryDb::open(&dir.path().join("m.sqlite"), limits).unwrap());
        let privacy = Arc::new(AtomicBool::new(false));
        let forgotten = Arc::new(AtomicU64::new(0f64.to_bits()));
        let writer = || Writer {
            db: db.clone(),
            privacy: privacy.clone(),
            forgotten_before: forgotten.clone(),
            written: Arc::default(),
            failed: Arc::default(),
            px: 32,
            quality: 50,
        };
        let (tx, rx) = mpsc::sync_channel(8);
        tx.send(queued(1.0)).unwrap();
        tx.send(queued(2.0)).unwrap();
        privacy.store(true, Ordering::SeqCst);
        drop(tx);
        writer().run(rx);
        assert_eq!(db.stats().frames, 0, "written in privacy mode");

        privacy.store(false, Ordering::SeqCst);
        forgotten.store(5f64.to_bits(), Ordering::SeqCst);
        let (tx, rx) = mpsc::sync_channel(8);
        for t in [3.0, 6.0] {
            tx.send(queued(t)).unwrap();
        }
        drop(tx);
        writer().run(rx);
        let s = db.stats();
        assert_eq!((s.frames, s.oldest), (1, Some(6.0)), "a frame seen before the forgetting was written");
        let thumb = db.thumbnail(db.recent(1).unwrap()[0].id).unwrap().unwrap();
        assert_eq!(image::load_from_memory(&thumb).unwrap().width(), 32);
    }

    #[test]
    fn a_thumbnail_is_a_small_jpeg() {
        let img = image::RgbImage::from_fn(640, 480, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 128]));
        let j = thumbnail(&img, 160, 70);
        assert_eq!(&j[..2], &[0xFF, 0xD8]);
        let back = image::load_from_memory(&j).unwrap();
        assert_eq!((back.width(), back.height()), (160, 120));
    }
}
