//! The visual memory's database: every frame the daemon scored, remembered in one SQLite
//! file (`rusqlite`, the library compiled in) — its image embedding, time, joints, p, the
//! room state the daemon believed, the score it got and a small JPEG thumbnail.
//!
//! - **Crash-safe.** WAL journal, `synchronous = NORMAL`, one transaction per batch of
//!   frames: a `kill -9` loses at most the frames of the batch being written, never the
//!   file (`tests/daemon/memory_crash.rs` kills a writing daemon and checks
//!   `PRAGMA integrity_check`).
//! - **Bounded** by count and by bytes (the embedding and thumbnail bytes of the rows, plus
//!   [`ROW_OVERHEAD`] each); past either bound the oldest frames go first, in batches of
//!   1 % of the bound so that pruning is not paid at every frame. Freed pages are given back
//!   to the file system (`auto_vacuum = INCREMENTAL`).
//! - **Queried by brute force** over a copy of the embeddings kept in memory as one byte per
//!   value (a scale per frame: a 512-value embedding is 516 bytes, 100,000 frames 52 MB),
//!   loaded at open; [`MemoryDb::nearest`] screens them by integer dot products and the
//!   caller re-scores the best ones exactly from the stored f32 embeddings
//!   ([`MemoryDb::frames`]). `benches/memory.rs` measures it at 100,000 frames.
//!
//! This module knows nothing of the service: `service::memory` decides what is written,
//! when (never in privacy mode), and how a query is scored.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, RwLock};

use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};

/// Bytes counted per row beside its embedding and thumbnail (its other columns and the
/// b-tree's share), for the megabyte bound.
pub const ROW_OVERHEAD: u64 = 256;

/// Errors of the memory database.
#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error("visual memory database {path}: {source}")]
    Sqlite {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("visual memory: {0}")]
    Invalid(String),
}

/// A frame to remember.
#[derive(Debug, Clone, PartialEq)]
pub struct NewFrame {
    /// When it was seen, seconds since the Unix epoch.
    pub t: f64,
    /// What saw it: `look`, `view`, `watch`, `search`, `patrol`.
    pub source: String,
    /// The instruction it was scored against, when there was one.
    pub instruction: Option<String>,
    /// Joints 1–4 commanded, deg.
    pub commanded: [f64; 4],
    /// All six joints measured, deg.
    pub measured: [f64; 6],
    /// The online parametric bias p then.
    pub p: Vec<f32>,
    /// The active model then.
    pub model: Option<String>,
    /// The room state the daemon believed then (the trained state p settled nearest).
    pub room: Option<String>,
    /// The score and confidence against `instruction`, when it was scored.
    pub score: Option<f64>,
    pub confidence: Option<f64>,
    /// The VLM's image embedding (L2-normalized).
    pub embedding: Vec<f32>,
    /// A small JPEG.
    pub thumbnail: Vec<u8>,
}

impl NewFrame {
    /// The bytes it counts for against the megabyte bound.
    pub fn bytes(&self) -> u64 {
        (self.embedding.len() * 4 + self.thumbnail.len()) as u64 + ROW_OVERHEAD
    }
}

/// A remembered frame without its embedding and thumbnail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub id: i64,
    pub t: f64,
    pub source: String,
    pub instruction: Option<String>,
    pub commanded: [f64; 4],
    pub measured: [f64; 6],
    pub p: Vec<f32>,
    pub model: Option<String>,
    pub room: Option<String>,
    pub score: Option<f64>,
    pub confidence: Option<f64>,
}

/// Bounds of the memory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryLimits {
    pub max_frames: usize,
    pub max_bytes: u64,
}

/// What the memory holds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MemoryStats {
    pub frames: usize,
    /// The rows' bytes as the bound counts them.
    pub bytes: u64,
    /// The database file's size on disk (with its WAL), bytes.
    pub file_bytes: u64,
    pub oldest: Option<f64>,
    pub newest: Option<f64>,
}

/// The in-memory copy of the embeddings, oldest first (ids increase with time written).
#[derive(Debug, Default)]
struct Index {
    dim: usize,
    ids: Vec<i64>,
    t: Vec<f64>,
    bytes: Vec<u64>,
    /// `dim` bytes per frame: round(x · 127 / max|x|).
    codes: Vec<i8>,
    /// max|x| / 127 per frame.
    scales: Vec<f32>,
    total_bytes: u64,
}

impl Index {
    fn push(&mut self, id: i64, t: f64, bytes: u64, v: &[f32]) {
        if self.dim == 0 {
            self.dim = v.len();
        }
        if v.len() != self.dim {
            // Another embedding size (the VLM changed): not searchable beside the others.
            return;
        }
        let m = v.iter().fold(0f32, |a, x| a.max(x.abs())).max(1e-12);
        let k = 127.0 / m;
        self.codes.extend(v.iter().map(|x| (x * k).round().clamp(-127.0, 127.0) as i8));
        self.scales.push(m / 127.0);
        self.ids.push(id);
        self.t.push(t);
        self.bytes.push(bytes);
        self.total_bytes += bytes;
    }

    fn len(&self) -> usize {
        self.ids.len()
    }

    /// Keeps the frames `keep` says yes to.
    fn retain(&mut self, keep: impl Fn(i64, f64) -> bool) -> usize {
        let n = self.len();
        let mut w = 0;
        for r in 0..n {
            if keep(self.ids[r], self.t[r]) {
                if w != r {
                    self.ids[w] = self.ids[r];
                    self.t[w] = self.t[r];
                    self.bytes[w] = self.bytes[r];
                    self.scales[w] = self.scales[r];
                    self.codes.copy_within(r * self.dim..(r + 1) * self.dim, w * self.dim);
                }
                w += 1;
            } else {
                self.total_bytes -= self.bytes[r];
            }
        }
        self.ids.truncate(w);
        self.t.truncate(w);
        self.bytes.truncate(w);
        self.scales.truncate(w);
        self.codes.truncate(w * self.dim);
        n - w
    }

    /// Drops the `n` oldest frames.
    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.len());
        self.total_bytes -= self.bytes[..n].iter().sum::<u64>();
        self.ids.drain(..n);
        self.t.drain(..n);
        self.bytes.drain(..n);
        self.scales.drain(..n);
        self.codes.drain(..n * self.dim);
    }
}

/// The memory database and its in-memory index.
pub struct MemoryDb {
    path: PathBuf,
    conn: Mutex<Connection>,
    index: RwLock<Index>,
    limits: MemoryLimits,
}

impl std::fmt::Debug for MemoryDb {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MemoryDb").field("path", &self.path).field("limits", &self.limits).finish()
    }
}

fn f32_blob(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn blob_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS frames (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    t           REAL NOT NULL,
    source      TEXT NOT NULL,
    instruction TEXT,
    commanded   TEXT NOT NULL,
    measured    TEXT NOT NULL,
    p           BLOB NOT NULL,
    model       TEXT,
    room        TEXT,
    score       REAL,
    confidence  REAL,
    embedding   BLOB NOT NULL,
    thumbnail   BLOB NOT NULL,
    bytes       INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS frames_t ON frames(t);
";

const META_COLUMNS: &str = "id, t, source, instruction, commanded, measured, p, model, room, score, confidence";

fn meta_of(row: &rusqlite::Row<'_>) -> rusqlite::Result<FrameMeta> {
    let commanded: String = row.get(4)?;
    let measured: String = row.get(5)?;
    let p: Vec<u8> = row.get(6)?;
    Ok(FrameMeta {
        id: row.get(0)?,
        t: row.get(1)?,
        source: row.get(2)?,
        instruction: row.get(3)?,
        commanded: serde_json::from_str(&commanded).unwrap_or_default(),
        measured: serde_json::from_str(&measured).unwrap_or_default(),
        p: blob_f32(&p),
        model: row.get(7)?,
        room: row.get(8)?,
        score: row.get(9)?,
        confidence: row.get(10)?,
    })
}

impl MemoryDb {
    /// Opens (or creates) the database at `path` and loads its embeddings.
    pub fn open(path: &Path, limits: MemoryLimits) -> Result<MemoryDb, MemoryError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| MemoryError::Invalid(format!("{}: {e}", dir.display())))?;
        }
        let err = |source| MemoryError::Sqlite { path: path.to_path_buf(), source };
        let conn = Connection::open(path).map_err(err)?;
        // auto_vacuum takes effect only before the first table exists.
        conn.execute_batch("PRAGMA auto_vacuum = INCREMENTAL;").map_err(err)?;
        let mode: String = conn.pragma_update_and_check(None, "journal_mode", "WAL", |r| r.get(0)).map_err(err)?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(MemoryError::Invalid(format!("{}: the WAL journal is not available ({mode})", path.display())));
        }
        conn.pragma_update(None, "synchronous", "NORMAL").map_err(err)?;
        conn.busy_timeout(std::time::Duration::from_secs(5)).map_err(err)?;
        conn.execute_batch(SCHEMA).map_err(err)?;
        let mut index = Index::default();
        {
            let mut st = conn.prepare("SELECT id, t, bytes, embedding FROM frames ORDER BY id").map_err(err)?;
            let mut rows = st.query([]).map_err(err)?;
            while let Some(r) = rows.next().map_err(err)? {
                let (id, t, bytes): (i64, f64, i64) =
                    (r.get(0).map_err(err)?, r.get(1).map_err(err)?, r.get(2).map_err(err)?);
                let e: Vec<u8> = r.get(3).map_err(err)?;
                index.push(id, t, bytes.max(0) as u64, &blob_f32(&e));
            }
        }
        let db = MemoryDb { path: path.to_path_buf(), conn: Mutex::new(conn), index: RwLock::new(index), limits };
        db.prune()?;
        Ok(db)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn limits(&self) -> MemoryLimits {
        self.limits
    }

    fn err(&self, source: rusqlite::Error) -> MemoryError {
        MemoryError::Sqlite { path: self.path.clone(), source }
    }

    /// Writes frames in one transaction, then prunes to the bounds. Their ids.
    pub fn insert(&self, frames: &[NewFrame]) -> Result<Vec<i64>, MemoryError> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        // The index is locked for writing across the transaction: a query sees the
        // database and the index agree (a frame in one is in the other).
        let mut index = self.index.write().expect("memory index");
        let mut conn = self.conn.lock().expect("memory connection");
        let tx = conn.transaction().map_err(|e| self.err(e))?;
        let mut ids = Vec::with_capacity(frames.len());
        {
            let mut st = tx
                .prepare_cached(
                    "INSERT INTO frames (t, source, instruction, commanded, measured, p, model, room, score, \
                     confidence, embedding, thumbnail, bytes) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, \
                     ?12, ?13)",
                )
                .map_err(|e| self.err(e))?;
            for f in frames {
                st.execute(params![
                    f.t,
                    f.source,
                    f.instruction,
                    serde_json::to_string(&f.commanded).expect("numbers"),
                    serde_json::to_string(&f.measured).expect("numbers"),
                    f32_blob(&f.p),
                    f.model,
                    f.room,
                    f.score,
                    f.confidence,
                    f32_blob(&f.embedding),
                    f.thumbnail,
                    f.bytes() as i64,
                ])
                .map_err(|e| self.err(e))?;
                ids.push(tx.last_insert_rowid());
            }
        }
        tx.commit().map_err(|e| self.err(e))?;
        for (f, id) in frames.iter().zip(&ids) {
            index.push(*id, f.t, f.bytes(), &f.embedding);
        }
        drop(conn);
        drop(index);
        self.prune()?;
        Ok(ids)
    }

    /// Deletes the oldest frames past the bounds (down to 99 % of the bound that was
    /// passed, so that pruning is paid once per 1 % of it).
    fn prune(&self) -> Result<usize, MemoryError> {
        let mut index = self.index.write().expect("memory index");
        let MemoryLimits { max_frames, max_bytes } = self.limits;
        if index.len() <= max_frames && index.total_bytes <= max_bytes {
            return Ok(0);
        }
        let mut n = 0;
        if index.len() > max_frames {
            let target = max_frames - max_frames / 100;
            n = index.len() - target;
        }
        if index.total_bytes > max_bytes {
            let target = max_bytes - max_bytes / 100;
            let (mut freed, mut k) = (0u64, 0usize);
            while k < index.len() && index.total_bytes - freed > target {
                freed += index.bytes[k];
                k += 1;
            }
            n = n.max(k);
        }
        if n == 0 {
            return Ok(0);
        }
        let last = index.ids[n - 1];
        let conn = self.conn.lock().expect("memory connection");
        conn.execute("DELETE FROM frames WHERE id <= ?1", [last]).map_err(|e| self.err(e))?;
        conn.execute_batch("PRAGMA incremental_vacuum;").map_err(|e| self.err(e))?;
        index.drop_front(n);
        Ok(n)
    }

    /// Forgets every frame seen before `t` (seconds since the Unix epoch; `None`: all).
    /// How many were forgotten.
    pub fn forget(&self, before: Option<f64>) -> Result<usize, MemoryError> {
        let mut index = self.index.write().expect("memory index");
        let conn = self.conn.lock().expect("memory connection");
        let n = match before {
            None => conn.execute("DELETE FROM frames", []),
            Some(t) => conn.execute("DELETE FROM frames WHERE t < ?1", [t]),
        }
        .map_err(|e| self.err(e))?;
        conn.execute_batch("PRAGMA incremental_vacuum;").map_err(|e| self.err(e))?;
        // The file keeps no copy of what was forgotten in its WAL either.
        let _ = conn.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(()));
        match before {
            None => *index = Index { dim: index.dim, ..Index::default() },
            Some(t) => {
                index.retain(|_, ft| ft >= t);
            }
        }
        Ok(n)
    }

    /// The `k` frames whose embeddings score highest against `q` (approximately: the
    /// one-byte copies), best first: (id, approximate score).
    pub fn nearest(&self, q: &[f32], k: usize) -> Vec<(i64, f32)> {
        let index = self.index.read().expect("memory index");
        let dim = index.dim;
        if dim == 0 || q.len() != dim || k == 0 {
            return Vec::new();
        }
        // The query in bytes too: a dot product of codes, times both scales.
        let m = q.iter().fold(0f32, |a, x| a.max(x.abs())).max(1e-12);
        let qs = m / 127.0;
        let qc: Vec<i8> = q.iter().map(|x| (x / qs).round().clamp(-127.0, 127.0) as i8).collect();
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
        let mut floor = f32::NEG_INFINITY;
        let dot = dot_fn();
        for (r, (codes, scale)) in index.codes.chunks_exact(dim).zip(&index.scales).enumerate() {
            let s = dot(codes, &qc) as f32 * scale * qs;
            if best.len() < k {
                best.push((s, r));
                if best.len() == k {
                    best.sort_by(|a, b| b.0.total_cmp(&a.0));
                    floor = best[k - 1].0;
                }
            } else if s > floor {
                // Insert in order, drop the last.
                let pos = best.partition_point(|x| x.0 >= s);
                best.insert(pos, (s, r));
                best.pop();
                floor = best[k - 1].0;
            }
        }
        best.sort_by(|a, b| b.0.total_cmp(&a.0));
        best.into_iter().map(|(s, r)| (index.ids[r], s)).collect()
    }

    /// The frames with these ids (in that order; missing ones left out), with their
    /// exact embeddings.
    pub fn frames(&self, ids: &[i64]) -> Result<Vec<(FrameMeta, Vec<f32>)>, MemoryError> {
        let conn = self.conn.lock().expect("memory connection");
        let mut st = conn
            .prepare_cached(&format!("SELECT {META_COLUMNS}, embedding FROM frames WHERE id = ?1"))
            .map_err(|e| self.err(e))?;
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            let r = st
                .query_row([id], |row| {
                    let e: Vec<u8> = row.get(11)?;
                    Ok((meta_of(row)?, blob_f32(&e)))
                })
                .optional()
                .map_err(|e| self.err(e))?;
            out.extend(r);
        }
        Ok(out)
    }

    /// One frame's record.
    pub fn frame(&self, id: i64) -> Result<Option<FrameMeta>, MemoryError> {
        Ok(self.frames(&[id])?.into_iter().next().map(|(m, _)| m))
    }

    /// The newest frames, newest first.
    pub fn recent(&self, limit: usize) -> Result<Vec<FrameMeta>, MemoryError> {
        let conn = self.conn.lock().expect("memory connection");
        let mut st = conn
            .prepare_cached(&format!("SELECT {META_COLUMNS} FROM frames ORDER BY id DESC LIMIT ?1"))
            .map_err(|e| self.err(e))?;
        let rows = st.query_map([limit as i64], meta_of).map_err(|e| self.err(e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.err(e))
    }

    /// A frame's thumbnail.
    pub fn thumbnail(&self, id: i64) -> Result<Option<Vec<u8>>, MemoryError> {
        let conn = self.conn.lock().expect("memory connection");
        conn.query_row("SELECT thumbnail FROM frames WHERE id = ?1", [id], |r| r.get(0))
            .optional()
            .map_err(|e| self.err(e))
    }

    /// How many frames, how many bytes, the file's size, the oldest and newest times.
    pub fn stats(&self) -> MemoryStats {
        let index = self.index.read().expect("memory index");
        let file = |p: PathBuf| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        let mut wal = self.path.clone().into_os_string();
        wal.push("-wal");
        MemoryStats {
            frames: index.len(),
            bytes: index.total_bytes,
            file_bytes: file(self.path.clone()) + file(wal.into()),
            oldest: index.t.iter().copied().reduce(f64::min),
            newest: index.t.iter().copied().reduce(f64::max),
        }
    }

    /// `PRAGMA integrity_check`'s answer ("ok" when sound).
    pub fn integrity_check(&self) -> Result<String, MemoryError> {
        let conn = self.conn.lock().expect("memory connection");
        conn.query_row("PRAGMA integrity_check", [], |r| r.get(0)).map_err(|e| self.err(e))
    }
}

/// Σ a·b over bytes, in i32: the portable version (the compiler may vectorize it in an
/// optimized build).
fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    let mut acc = [0i32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, a), b) in acc.iter_mut().zip(x).zip(y) {
            *s += i32::from(*a) * i32::from(*b);
        }
    }
    let mut s: i32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += i32::from(*x) * i32::from(*y);
    }
    s
}

/// [`dot_i8`] with AVX2: 16 bytes at a time widened to i16, multiplied and summed in
/// pairs (`vpmaddwd`) into eight i32 lanes. A 512-value row cannot overflow them
/// (32 steps of at most 2 · 127²).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let mut acc = _mm256_setzero_si256();
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: i + 16 ≤ n, the length of both slices: 16 bytes are readable at each
        // pointer; the loads are unaligned ones.
        let (x, y) = unsafe { (_mm_loadu_si128(a.as_ptr().add(i).cast()), _mm_loadu_si128(b.as_ptr().add(i).cast())) };
        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_cvtepi8_epi16(x), _mm256_cvtepi8_epi16(y)));
        i += 16;
    }
    let mut lanes = [0i32; 8];
    // SAFETY: `lanes` is 32 writable bytes; the store is an unaligned one.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), acc) };
    let mut s: i32 = lanes.iter().sum();
    for (x, y) in a[i..n].iter().zip(&b[i..n]) {
        s += i32::from(*x) * i32::from(*y);
    }
    s
}

#[cfg(target_arch = "x86_64")]
fn dot_i8_avx2_detected(a: &[i8], b: &[i8]) -> i32 {
    // SAFETY: `dot_fn` hands this out only where the CPU has AVX2.
    unsafe { dot_i8_avx2(a, b) }
}

/// The byte dot product for this CPU (chosen once per scan).
fn dot_fn() -> fn(&[i8], &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            return dot_i8_avx2_detected;
        }
    }
    dot_i8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(dim: usize, seed: u64) -> Vec<f32> {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..dim).map(|_| r.gen_range(-1.0f32..1.0)).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    fn frame(t: f64, e: Vec<f32>) -> NewFrame {
        NewFrame {
            t,
            source: "look".into(),
            instruction: Some("the mug".into()),
            commanded: [1.0, 2.0, 3.0, 4.0],
            measured: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            p: vec![0.5, -0.5],
            model: Some("m".into()),
            room: Some("E0-B0".into()),
            score: Some(0.3),
            confidence: Some(0.9),
            embedding: e,
            thumbnail: vec![0xFF, 0xD8, 1, 2, 3],
        }
    }

    fn limits(n: usize) -> MemoryLimits {
        MemoryLimits { max_frames: n, max_bytes: u64::MAX }
    }

    #[test]
    fn frames_come_back_as_written_and_after_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("memory.sqlite");
        let db = MemoryDb::open(&path, limits(100)).unwrap();
        let ids = db.insert(&[frame(10.0, unit(8, 1)), frame(20.0, unit(8, 2))]).unwrap();
        let (m, e) = db.frames(&ids[1..]).unwrap().remove(0);
        assert_eq!(
            (m.t, m.room.as_deref(), m.commanded, m.p.clone()),
            (20.0, Some("E0-B0"), [1.0, 2.0, 3.0, 4.0], vec![0.5, -0.5])
        );
        assert_eq!(e, unit(8, 2));
        assert_eq!(db.thumbnail(ids[0]).unwrap().unwrap(), vec![0xFF, 0xD8, 1, 2, 3]);
        drop(db);
        let db = MemoryDb::open(&path, limits(100)).unwrap();
        assert_eq!(db.stats().frames, 2);
        assert_eq!(db.nearest(&unit(8, 2), 1)[0].0, ids[1]);
        assert_eq!(db.integrity_check().unwrap(), "ok");
    }

    #[test]
    fn the_screen_finds_the_exact_best_among_many() {
        let dir = tempfile::tempdir().unwrap();
        let db = MemoryDb::open(&dir.path().join("m.sqlite"), limits(10_000)).unwrap();
        let frames: Vec<NewFrame> = (0..2000).map(|i| frame(i as f64, unit(64, i))).collect();
        db.insert(&frames).unwrap();
        for probe in [3u64, 777, 1999] {
            let q = unit(64, probe);
            let exact = frames
                .iter()
                .enumerate()
                .max_by(|a, b| {
                    let d = |f: &NewFrame| f.embedding.iter().zip(&q).map(|(x, y)| x * y).sum::<f32>();
                    d(a.1).total_cmp(&d(b.1))
                })
                .unwrap()
                .0;
            let got = db.nearest(&q, 5);
            assert_eq!(got.len(), 5);
            assert_eq!(got[0].0, exact as i64 + 1, "probe {probe}");
            assert!((got[0].1 - 1.0).abs() < 0.02, "{}", got[0].1);
            assert!(got.windows(2).all(|w| w[0].1 >= w[1].1));
        }
    }

    #[test]
    fn the_byte_dot_products_agree() {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [0usize, 5, 16, 31, 512, 515] {
            let a: Vec<i8> = (0..n).map(|_| r.gen_range(-127i8..=127)).collect();
            let b: Vec<i8> = (0..n).map(|_| r.gen_range(-127i8..=127)).collect();
            let want: i32 = a.iter().zip(&b).map(|(x, y)| i32::from(*x) * i32::from(*y)).sum();
            assert_eq!(dot_i8(&a, &b), want, "{n}");
            assert_eq!(dot_fn()(&a, &b), want, "{n}");
        }
    }

    #[test]
    fn the_oldest_go_first_past_the_count_and_the_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let db = MemoryDb::open(&dir.path().join("m.sqlite"), limits(100)).unwrap();
        for i in 0..250 {
            db.insert(&[frame(i as f64, unit(8, i))]).unwrap();
        }
        let s = db.stats();
        assert!(s.frames <= 100 && s.frames >= 99, "{s:?}");
        assert_eq!(s.newest, Some(249.0));
        assert_eq!(s.oldest, Some(249.0 - s.frames as f64 + 1.0));
        let one = frame(0.0, unit(8, 0)).bytes();
        let db = MemoryDb::open(&dir.path().join("b.sqlite"), MemoryLimits { max_frames: 1000, max_bytes: one * 20 })
            .unwrap();
        for i in 0..50 {
            db.insert(&[frame(i as f64, unit(8, i))]).unwrap();
        }
        let s = db.stats();
        assert!(s.bytes <= one * 20 && s.frames >= 19, "{s:?}");
        assert_eq!(s.newest, Some(49.0));
        // Reopened with a smaller bound: pruned at once.
        drop(db);
        let db = MemoryDb::open(&dir.path().join("b.sqlite"), limits(5)).unwrap();
        assert!(db.stats().frames <= 5);
        assert_eq!(db.recent(1).unwrap()[0].t, 49.0);
    }

    #[test]
    fn forgetting_all_or_before_a_time() {
        let dir = tempfile::tempdir().unwrap();
        let db = MemoryDb::open(&dir.path().join("m.sqlite"), limits(100)).unwrap();
        let ids = db.insert(&(0..10).map(|i| frame(i as f64, unit(8, i))).collect::<Vec<_>>()).unwrap();
        assert_eq!(db.forget(Some(4.0)).unwrap(), 4);
        assert_eq!(db.stats().frames, 6);
        assert_eq!(db.stats().oldest, Some(4.0));
        assert!(db.frame(ids[3]).unwrap().is_none() && db.frame(ids[4]).unwrap().is_some());
        assert!(db.nearest(&unit(8, 0), 10).iter().all(|(id, _)| *id >= ids[4]));
        assert_eq!(db.forget(None).unwrap(), 6);
        assert_eq!(db.stats().frames, 0);
        assert!(db.nearest(&unit(8, 5), 3).is_empty());
        assert_eq!(db.recent(10).unwrap().len(), 0);
    }
}
