//! A visual-memory query at 100,000 remembered frames (target: ≤ 50 ms on the 2-core
//! development machine), the text's embedding excluded: the screen over the one-byte
//! copies of every embedding (`MemoryDb::nearest`), then the best 64 read back and
//! re-scored exactly from their f32 blobs (`MemoryDb::frames`), as `service::memory::query`
//! does before the calibration (a handful of dot products on the brain thread). Also the
//! database's size on disk and the time to open it (loading the embeddings).
//!
//! `cargo bench --bench memory` (`GAZE_BENCH_FRAMES` sets the count, default 100000; the
//! filled database is kept in `target/bench-memory/` and reused while its count matches).

use std::time::Instant;

use gaze::store::memory::{MemoryDb, MemoryLimits, NewFrame};
use rand::{Rng, SeedableRng};

const DIM: usize = 512;

fn unit(r: &mut impl Rng) -> Vec<f32> {
    let v: Vec<f32> = (0..DIM).map(|_| r.gen_range(-1.0f32..1.0)).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.into_iter().map(|x| x / n).collect()
}

fn main() {
    let n: usize = std::env::var("GAZE_BENCH_FRAMES").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-memory");
    std::fs::create_dir_all(&dir).expect("bench folder");
    let path = dir.join("memory.sqlite");
    let limits = MemoryLimits { max_frames: n, max_bytes: u64::MAX };
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    // A thumbnail-sized JPEG-like blob (~3 KB of noise; its content does not matter here).
    let thumb: Vec<u8> = (0..3072).map(|_| r.gen()).collect();
    {
        let db = MemoryDb::open(&path, limits).expect("open");
        let have = db.stats().frames;
        if have != n {
            drop(db);
            for ext in ["", "-wal", "-shm"] {
                let _ = std::fs::remove_file(format!("{}{ext}", path.display()));
            }
            let db = MemoryDb::open(&path, limits).expect("open");
            let t0 = Instant::now();
            let mut batch = Vec::with_capacity(1000);
            for i in 0..n {
                batch.push(NewFrame {
                    t: 1.7e9 + i as f64,
                    source: "look".into(),
                    instruction: None,
                    commanded: [0.0, -20.0, -10.0, -10.0],
                    measured: [0.0, -20.0, -10.0, -10.0, 0.0, 0.0],
                    p: vec![0.0; 2],
                    model: Some("bootstrap".into()),
                    room: Some("E0-B0".into()),
                    score: None,
                    confidence: None,
                    embedding: unit(&mut r),
                    thumbnail: thumb.clone(),
                });
                if batch.len() == 1000 {
                    db.insert(&batch).expect("insert");
                    batch.clear();
                }
            }
            db.insert(&batch).expect("insert");
            println!("filled {n} frames in {:.1} s", t0.elapsed().as_secs_f64());
        }
    }
    let t0 = Instant::now();
    let db = MemoryDb::open(&path, limits).expect("open");
    let open_s = t0.elapsed().as_secs_f64();
    let s = db.stats();
    println!(
        "{} frames, {:.1} MB on disk ({:.0} bytes a frame), opened (embeddings loaded) in {:.2} s",
        s.frames,
        s.file_bytes as f64 / 1e6,
        s.file_bytes as f64 / s.frames.max(1) as f64,
        open_s
    );
    let queries: Vec<Vec<f32>> = (0..30).map(|_| unit(&mut r)).collect();
    let (mut screen, mut exact) = (Vec::new(), Vec::new());
    for (i, q) in queries.iter().enumerate() {
        let t = Instant::now();
        let ids: Vec<i64> = db.nearest(q, 64).into_iter().map(|(id, _)| id).collect();
        let t1 = Instant::now();
        let frames = db.frames(&ids).expect("frames");
        let best = frames
            .iter()
            .map(|(_, e)| e.iter().zip(q).map(|(a, b)| a * b).sum::<f32>())
            .fold(f32::NEG_INFINITY, f32::max);
        let t2 = Instant::now();
        assert!(best.is_finite() && frames.len() == 64.min(s.frames));
        // The first query warms the page cache; it is reported apart.
        if i == 0 {
            println!("first query: {:.1} ms", (t2 - t).as_secs_f64() * 1e3);
            continue;
        }
        screen.push((t1 - t).as_secs_f64() * 1e3);
        exact.push((t2 - t1).as_secs_f64() * 1e3);
    }
    let stat = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[v.len() * 9 / 10], v[v.len() - 1])
    };
    let total: Vec<f64> = screen.iter().zip(&exact).map(|(a, b)| a + b).collect();
    let (s50, s90, _) = stat(&mut screen);
    let (e50, e90, _) = stat(&mut exact);
    let (t50, t90, tmax) = stat(&mut total.clone());
    println!("screen (one-byte copies, {n} × {DIM}): median {s50:.1} ms, p90 {s90:.1} ms");
    println!("re-score the best 64 from their blobs: median {e50:.1} ms, p90 {e90:.1} ms");
    println!("query (text embedding excluded): median {t50:.1} ms, p90 {t90:.1} ms, max {tmax:.1} ms (target ≤ 50 ms)");
}
