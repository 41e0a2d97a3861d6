//! The visual memory's database survives `kill -9`: a child process writes frames through
//! `store::memory::MemoryDb` in batches (one transaction each) with a small bound, so the
//! oldest are deleted as it goes, and is killed mid-write; the reopened database passes
//! `PRAGMA integrity_check`, holds every batch the child reported committed (those the
//! bound did not age out), each frame exactly as written, with no gap, and takes the next
//! write. (The daemon itself is not killed here: its writer is this `MemoryDb`.)

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

use gaze::store::memory::{MemoryDb, MemoryLimits, NewFrame};

const CHILD_ENV: &str = "GAZE_MEMORY_CRASH_CHILD_DB";
const BOUND: usize = 300;
const BATCH: usize = 7;

/// Frame `i`, all of it a function of `i`.
fn frame(i: usize) -> NewFrame {
    NewFrame {
        t: 1_800_000_000.0 + i as f64,
        source: "look".into(),
        instruction: i.is_multiple_of(3).then(|| format!("thing {i}")),
        commanded: [i as f64, 1.0, 2.0, 3.0],
        measured: [i as f64, 1.0, 2.0, 3.0, 4.0, 5.0],
        p: vec![i as f32, -(i as f32)],
        model: Some("m".into()),
        room: Some("E0-B0".into()),
        score: Some(i as f64 / 1000.0),
        confidence: None,
        embedding: (0..64).map(|d| ((d * 7 + i) as f32).sin()).collect(),
        thumbnail: (0..2048 + i % 500).map(|k| (k * 31 + i) as u8).collect(),
    }
}

fn limits() -> MemoryLimits {
    MemoryLimits { max_frames: BOUND, max_bytes: u64::MAX }
}

/// Not a test on its own: the child of `kill_9_while_remembering`.
#[test]
#[ignore = "child process of the kill -9 test"]
fn memory_crash_child() {
    let Ok(path) = std::env::var(CHILD_ENV) else { panic!("run only as the child ({CHILD_ENV} unset)") };
    let db = MemoryDb::open(std::path::Path::new(&path), limits()).unwrap();
    let mut out = std::io::stdout();
    for i in (0..).step_by(BATCH) {
        let batch: Vec<NewFrame> = (i..i + BATCH).map(frame).collect();
        db.insert(&batch).unwrap();
        writeln!(out, "{}", i + BATCH).unwrap();
        out.flush().unwrap();
    }
}

#[test]
fn kill_9_while_remembering() {
    for (round, kill_after) in [(0, 140usize), (1, 700), (2, 2100)] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("memory.sqlite");
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &crate::common::test_path(module_path!(), "memory_crash_child")])
            .args(["--ignored", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &path)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let mut durable = 0usize;
        while durable < kill_after {
            let Some(line) = lines.next() else { panic!("the child exited after {durable} frames") };
            if let Ok(k) = line.unwrap().trim().parse::<usize>() {
                durable = k;
            }
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();

        let db = MemoryDb::open(&path, limits()).unwrap();
        assert_eq!(db.integrity_check().unwrap(), "ok", "round {round}");
        let metas = db.recent(10 * BOUND).unwrap();
        assert!(!metas.is_empty() && metas.len() <= BOUND, "round {round}: {} frames", metas.len());
        let idx: Vec<usize> = metas.iter().rev().map(|m| (m.t - 1_800_000_000.0).round() as usize).collect();
        let (first, last) = (idx[0], *idx.last().unwrap());
        assert!(last + 1 >= durable, "round {round}: committed frame {} lost (newest kept {last})", durable - 1);
        assert_eq!(idx, (first..=last).collect::<Vec<_>>(), "round {round}: a gap");
        let ids: Vec<i64> = metas.iter().map(|m| m.id).collect();
        for (m, e) in db.frames(&ids).unwrap() {
            let i = (m.t - 1_800_000_000.0).round() as usize;
            let want = frame(i);
            assert_eq!(
                (m.commanded, m.measured, m.p.clone(), m.instruction.clone(), m.score, e),
                (
                    want.commanded,
                    want.measured,
                    want.p.clone(),
                    want.instruction.clone(),
                    want.score,
                    want.embedding.clone()
                ),
                "round {round}: frame {i} changed"
            );
            assert_eq!(db.thumbnail(m.id).unwrap().unwrap(), want.thumbnail, "round {round}: thumbnail {i}");
        }
        // The search sees exactly what is there, and the next write goes in.
        let probe = frame(last);
        assert!(ids.contains(&db.nearest(&probe.embedding, 1)[0].0));
        db.insert(&[frame(last + 1)]).unwrap();
        assert_eq!(db.integrity_check().unwrap(), "ok");
        eprintln!("round {round}: killed after {durable}; {} frames kept ({first}–{last})", metas.len());
    }
}

/// The daemon itself under `kill -9`: `gaze serve` looks again and again (every view is
/// remembered) and is killed while its writer is busy; restarted on the same folder, its
/// memory opens whole, holds every frame its status counted before the kill, answers a
/// question with thumbnails that load, and remembers the next look's views.
#[test]
fn the_daemon_killed_while_remembering_keeps_its_memory() {
    use crate::common::{config_toml, models_dir, wait_for, Gaze};
    use std::time::Duration;
    let dir = tempfile::tempdir().unwrap();
    let models = models_dir(dir.path());
    let toml = config_toml(&models, "");
    let mut g = Gaze::start(dir.path(), &toml, &[]);
    let frames = |g: &Gaze| g.get("/api/v1/memory/status")["frames"].as_u64().unwrap_or(0);
    // Looks on a thread of their own until the kill ends them.
    let (base, stop) = (g.base.clone(), std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)));
    let looker = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let http: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .timeout_global(Some(Duration::from_secs(30)))
                .build()
                .into();
            for k in 0.. {
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                let what = ["find the mug", "find the clock", "look at the plant"][k % 3];
                let r = http
                    .post(&format!("{base}/api/v1/look"))
                    .header("content-type", "application/json")
                    .send(serde_json::json!({ "instruction": what }).to_string());
                if r.is_err() {
                    break; // the daemon is gone
                }
            }
        })
    };
    wait_for("frames remembered", Duration::from_secs(120), || frames(&g) >= 8);
    // Kill it in the middle of a look (a view being scored and queued for the writer).
    let counted = frames(&g);
    g.kill9();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    looker.join().unwrap();
    assert!(models.join("memory.sqlite").exists());

    let g = Gaze::start(dir.path(), &toml, &[]);
    let st = g.get("/api/v1/memory/status");
    assert_eq!(st["enabled"], true, "{st}\n{}", g.output());
    let kept = st["frames"].as_u64().unwrap();
    assert!(kept >= counted, "frames counted before the kill: {counted}, kept: {kept}");
    let a = g.get("/api/v1/memory?query=the+mug&limit=5");
    assert_eq!(a["remembered"].as_u64(), Some(kept), "{a}");
    let listed = a["frames"].as_array().unwrap();
    assert!(!listed.is_empty(), "{a}");
    for f in listed {
        let url = f["thumbnail_url"].as_str().unwrap();
        let (status, _) = g.get_text(url);
        assert_eq!(status, 200, "{url}");
    }
    // The writer works after the restart.
    let (status, look) = g.post("/api/v1/look", serde_json::json!({ "instruction": "find the mug" }));
    assert_eq!(status, 200, "{look}");
    let n = look["attempts"].as_array().unwrap().len() as u64;
    wait_for("the next look remembered", Duration::from_secs(20), || frames(&g) >= kept + n);
}
