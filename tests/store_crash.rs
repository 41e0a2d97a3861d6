//! The dataset store survives crashes: a child process killed with SIGKILL mid-append,
//! and torn tails written by hand.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

use gaze::store::{Dataset, Sample, Store, Trial};

const N_V: usize = 16;
const CHILD_ENV: &str = "GAZE_STORE_CRASH_CHILD_DIR";

/// Deterministic sample number `i`, so the parent can check what the child wrote.
fn sample(i: usize) -> Sample {
    let f = i as f32;
    Sample {
        t: i as f64 * 0.1,
        u: [f, -f, 0.5 * f, -0.25 * f],
        joints: [f + 0.1, 1.0, 2.0, 3.0, 4.0, 5.0],
        tau: [0.0, 0.01 * f, 0.02, 0.03],
        v: (0..N_V).map(|d| (d as f32 + f).sin()).collect(),
        meta: if i.is_multiple_of(3) { Some(serde_json::json!({"i": i, "scene": "basic"})) } else { None },
    }
}

/// Not a test on its own: the child process of `kill_9_mid_append`. It appends samples
/// forever and prints how many are durable after each append.
#[test]
#[ignore = "child process of kill_9_mid_append"]
fn crash_child_writer() {
    let Ok(dir) = std::env::var(CHILD_ENV) else {
        panic!("run only as the child of kill_9_mid_append ({CHILD_ENV} unset)");
    };
    let (mut store, _) = Store::open(&dir).unwrap();
    let mut out = std::io::stdout();
    for i in 0.. {
        store.append("run", &sample(i)).unwrap();
        writeln!(out, "{}", i + 1).unwrap();
        out.flush().unwrap();
    }
}

#[test]
fn kill_9_mid_append() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("run", &["env=E0".into()]).unwrap();
    drop(store);

    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "crash_child_writer", "--ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, dir.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut durable = 0usize;
    while durable < 200 {
        let Some(line) = lines.next() else { panic!("child exited early after {durable} samples") };
        if let Ok(n) = line.unwrap().trim().parse::<usize>() {
            durable = n;
        }
    }
    // SIGKILL on Unix: no destructors, no flush, most likely in the middle of an append.
    child.kill().unwrap();
    child.wait().unwrap();

    let (store, report) = Store::open(dir.path()).unwrap();
    let trial = store.trial("run").unwrap();
    assert!(trial.samples.len() >= durable, "lost durable samples: {} < {durable}", trial.samples.len());
    for (i, s) in trial.samples.iter().enumerate() {
        assert_eq!(s, &sample(i), "sample {i} differs after the crash");
    }
    assert_eq!(report.samples, trial.samples.len());
    assert_eq!(trial.labels, vec!["env=E0".to_string()]);
}

#[test]
fn torn_tail_is_reported_skipped_and_cut_before_the_next_append() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("a", &[]).unwrap();
    for i in 0..5 {
        store.append("a", &sample(i)).unwrap();
    }
    drop(store);
    let rec = dir.path().join("trials/a/samples.rec");
    let full = std::fs::metadata(&rec).unwrap().len();

    // A half-written record: a plausible header, then fewer bytes than it claims.
    let mut f = std::fs::OpenOptions::new().append(true).open(&rec).unwrap();
    f.write_all(&400u32.to_le_bytes()).unwrap();
    f.write_all(&[7u8; 30]).unwrap();
    drop(f);
    let (mut store, report) = Store::open(dir.path()).unwrap();
    assert_eq!(report.torn.len(), 1, "{report:?}");
    assert_eq!(report.torn[0].offset, full);
    assert_eq!(report.torn[0].bytes, 34);
    assert_eq!(store.trial("a").unwrap().samples.len(), 5);

    store.append("a", &sample(5)).unwrap();
    drop(store);
    let (store, report) = Store::open(dir.path()).unwrap();
    assert!(report.torn.is_empty(), "tail not cut before the append: {report:?}");
    let got = &store.trial("a").unwrap().samples;
    assert_eq!(got.len(), 6);
    assert_eq!(got[5], sample(5));
}

#[test]
fn corrupt_record_is_skipped_with_everything_after_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("a", &[]).unwrap();
    for i in 0..3 {
        store.append("a", &sample(i)).unwrap();
    }
    drop(store);
    let rec = dir.path().join("trials/a/samples.rec");
    let mut bytes = std::fs::read(&rec).unwrap();
    let last = bytes.len() - 5;
    bytes[last] ^= 0xff;
    std::fs::write(&rec, &bytes).unwrap();
    let (store, report) = Store::open(dir.path()).unwrap();
    assert_eq!(store.trial("a").unwrap().samples.len(), 2);
    assert!(report.torn[0].reason.contains("CRC"), "{:?}", report.torn);
}

#[test]
fn export_import_round_trip_safetensors_and_npz() {
    let dir = tempfile::tempdir().unwrap();
    let data = Dataset {
        n_v: N_V,
        trials: vec![
            Trial {
                name: "E0-B0".into(),
                labels: vec!["env=E0".into(), "body=B0".into()],
                samples: (0..7).map(sample).collect(),
            },
            Trial { name: "E1-B1".into(), labels: vec![], samples: (7..10).map(sample).collect() },
        ],
    };
    let st = dir.path().join("d.safetensors");
    data.write_safetensors(&st).unwrap();
    assert_eq!(Dataset::read_safetensors(&st).unwrap(), data);
    let npz = dir.path().join("d.npz");
    data.write_npz(&npz).unwrap();
    assert_eq!(Dataset::read_npz(&npz).unwrap(), data);

    let mut store = Store::create(dir.path().join("s"), N_V).unwrap();
    store.import(&data).unwrap();
    drop(store);
    let (store, _) = Store::open(dir.path().join("s")).unwrap();
    assert_eq!(store.dataset(), data);
}

#[test]
fn user_errors_have_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let err = Store::open(dir.path()).err().unwrap().to_string();
    assert!(err.contains("not a gaze dataset store"), "{err}");
    let mut store = Store::create(dir.path(), N_V).unwrap();
    let err = store.create_trial("../etc", &[]).unwrap_err().to_string();
    assert!(err.contains("invalid"), "{err}");
    store.create_trial("a", &[]).unwrap();
    let mut s = sample(0);
    s.v.pop();
    let err = store.append("a", &s).unwrap_err().to_string();
    assert!(err.contains("dimension 16"), "{err}");
    let err = store.append("b", &sample(0)).unwrap_err().to_string();
    assert!(err.contains("no trial named \"b\""), "{err}");
    assert!(Store::create(dir.path(), N_V).is_err());
}
