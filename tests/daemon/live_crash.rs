//! The live store survives `kill -9`: a child process keeps samples through
//! `service::brain::live::LiveWriter` (new trials at gaps, the oldest deleted for a small disk
//! budget) and is killed mid-append or mid-deletion; the reopened store loads whole,
//! with nothing quarantined, every durable sample of the newest trial kept, and within
//! its budget after the next append.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

use gaze::service::brain::live::{LiveSample, LiveWriter};
use gaze::store::{Sample, Store};

const CHILD_ENV: &str = "GAZE_LIVE_CRASH_CHILD_DIR";
const BUDGET: u64 = 64 * 1024;

fn sample(i: usize) -> LiveSample {
    let t = 1_800_000_000.0 + i as f64 * 0.5 + (i / 50) as f64 * 100.0; // a gap every 50
    LiveSample {
        sample: Sample {
            t,
            u: [i as f32, 0.0, 1.0, 2.0],
            joints: [i as f32, 0.0, 1.0, 2.0, 0.0, 0.0],
            tau: [0.1, 0.2, 0.3, 0.4],
            v: (0..64).map(|d| ((d + i) as f32).cos()).collect(),
            meta: None,
        },
        unix_t: t,
        near: Some(if (i / 200).is_multiple_of(2) { "E0-B0" } else { "E1-B0" }.into()),
        period: (i / 200) as u64,
    }
}

/// Not a test on its own: the child of `kill_9_while_keeping_live_data`.
#[test]
#[ignore = "child process of the kill -9 test"]
fn live_crash_child() {
    let Ok(dir) = std::env::var(CHILD_ENV) else { panic!("run only as the child ({CHILD_ENV} unset)") };
    let mut w = LiveWriter::open(std::path::Path::new(&dir), BUDGET, 60.0).unwrap();
    let mut out = std::io::stdout();
    for i in (0..).step_by(5) {
        let batch: Vec<LiveSample> = (i..i + 5).map(sample).collect();
        w.keep(&batch).unwrap();
        writeln!(out, "{}", i + 5).unwrap();
        out.flush().unwrap();
    }
}

#[test]
fn kill_9_while_keeping_live_data() {
    for (round, kill_after) in [(0, 137usize), (1, 420), (2, 905)] {
        let dir = tempfile::tempdir().unwrap();
        let live = dir.path().join("live");
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &crate::common::test_path(module_path!(), "live_crash_child")])
            .args(["--ignored", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &live)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let mut durable = 0usize;
        while durable < kill_after {
            let Some(line) = lines.next() else { panic!("the child exited after {durable} samples") };
            if let Ok(k) = line.unwrap().trim().parse::<usize>() {
                durable = k;
            }
        }
        child.kill().unwrap();
        child.wait().unwrap();

        // The reader's open: nothing damaged (a torn tail at most), nothing skipped.
        let (store, report) = Store::open(&live).unwrap();
        assert!(report.skipped.is_empty() && report.quarantined.is_empty(), "round {round}: {:?}", report.findings());
        let kept: Vec<&Sample> = store.trials().flat_map(|t| &t.samples).collect();
        let i_last = kept.iter().map(|s| s.u[0] as usize).max().unwrap();
        assert!(i_last + 1 >= durable, "round {round}: durable sample {} lost (newest kept {i_last})", durable - 1);
        for s in &kept {
            assert_eq!(*s, &sample(s.u[0] as usize).sample, "round {round}: a sample changed");
        }
        // The newest trial with samples holds everything since it began, in order.
        let newest = store.trials().filter(|t| !t.samples.is_empty()).last().unwrap();
        let first = newest.samples[0].u[0] as usize;
        let idx: Vec<usize> = newest.samples.iter().map(|s| s.u[0] as usize).collect();
        assert_eq!(idx, (first..=i_last).collect::<Vec<_>>(), "round {round}: a gap in the newest trial");
        drop(store);
        // The writer's open repairs; the next append holds the budget again.
        let mut w = LiveWriter::open(&live, BUDGET, 60.0).unwrap();
        w.keep(&[sample(i_last + 1)]).unwrap();
        let (trials, samples, bytes) = w.status();
        assert!(bytes <= BUDGET, "round {round}: {bytes} bytes over the budget {BUDGET}");
        assert!(samples > 0 && !trials.is_empty());
        assert!(
            std::fs::read_dir(live.join("removing")).map_or(true, |mut d| d.next().is_none()),
            "round {round}: a half-deleted trial was left"
        );
        eprintln!(
            "round {round}: killed after {durable}; {} live trials, {samples} samples, {bytes} bytes",
            trials.len()
        );
    }
}
