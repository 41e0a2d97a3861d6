//! The dataset store survives crashes: a child process killed with SIGKILL mid-append,
//! torn tails written by hand, a recording cut short, damaged files of every kind.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use gaze::store::quarantine::{self, QUARANTINE_DIR};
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

/// Not a test on its own: the child process of `kill_9_mid_append` and
/// `kill_9_while_recording_leaves_a_trial_that_is_never_used`. It appends samples to the
/// trial named by `GAZE_STORE_CRASH_TRIAL` (creating it when `GAZE_STORE_CRASH_CREATE` is
/// set, as a recorder does) forever and prints how many are durable after each append.
#[test]
#[ignore = "child process of the kill -9 tests"]
fn crash_child_writer() {
    let Ok(dir) = std::env::var(CHILD_ENV) else {
        panic!("run only as the child of kill_9_mid_append ({CHILD_ENV} unset)");
    };
    let trial = std::env::var("GAZE_STORE_CRASH_TRIAL").unwrap_or_else(|_| "run".into());
    let (mut store, _) = Store::open(&dir).unwrap();
    if std::env::var_os("GAZE_STORE_CRASH_CREATE").is_some() {
        store.create_trial(&trial, &["env=E1".into(), "body=B0".into()]).unwrap();
    }
    let mut out = std::io::stdout();
    for i in 0.. {
        store.append(&trial, &sample(i)).unwrap();
        writeln!(out, "{}", i + 1).unwrap();
        out.flush().unwrap();
    }
}

/// Runs the child writer on `dir` until `n` samples are durable, then SIGKILLs it.
fn kill_child_after(dir: &Path, n: usize, trial: &str, create: bool) -> usize {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", &crate::common::test_path(module_path!(), "crash_child_writer")])
        .args(["--ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, dir)
        .env("GAZE_STORE_CRASH_TRIAL", trial)
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    if create {
        cmd.env("GAZE_STORE_CRASH_CREATE", "1");
    }
    let mut child = cmd.spawn().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut durable = 0usize;
    while durable < n {
        let Some(line) = lines.next() else { panic!("child exited early after {durable} samples") };
        if let Ok(k) = line.unwrap().trim().parse::<usize>() {
            durable = k;
        }
    }
    // SIGKILL on Unix: no destructors, no flush, most likely in the middle of an append.
    child.kill().unwrap();
    child.wait().unwrap();
    durable
}

#[test]
fn kill_9_mid_append() {
    // Appends to a finished trial (as a reopened store allows): the durability of every
    // append is what is tested here. A recording cut short is the next test.
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("run", &["env=E0".into()]).unwrap();
    store.finish_trial("run").unwrap();
    drop(store);
    let durable = kill_child_after(dir.path(), 200, "run", false);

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
fn kill_9_while_recording_leaves_a_trial_that_is_never_used() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("E0-B0", &[]).unwrap();
    store.append_batch("E0-B0", &(0..50).map(sample).collect::<Vec<_>>()).unwrap();
    store.finish_trial("E0-B0").unwrap();
    drop(store);
    // The recorder of E1-B0 is killed 4 samples in (issue 16: the bootstrap then trained
    // on a 4-sample trial).
    let durable = kill_child_after(dir.path(), 4, "E1-B0", true);
    assert!(durable >= 4);

    // Reading: the cut recording is skipped and says why; the finished trial is there.
    let (store, report) = Store::open(dir.path()).unwrap();
    assert!(store.trial("E1-B0").is_none());
    assert_eq!(store.trial("E0-B0").unwrap().samples.len(), 50);
    assert_eq!(report.skipped.len(), 1, "{report:?}");
    assert!(report.skipped[0].1.contains("was being recorded"), "{report:?}");
    assert!(dir.path().join("trials/E1-B0").exists(), "a read-only open moved it");
    drop(store);

    // The writer's open moves it aside, samples and all; the next open is clean.
    let (store, report) = Store::open_and_repair(dir.path(), None).unwrap();
    assert!(store.trial("E1-B0").is_none());
    assert_eq!(report.quarantined.len(), 1, "{report:?}");
    let moved = &report.quarantined[0].path;
    assert!(moved.starts_with(dir.path().join(QUARANTINE_DIR)), "{moved:?}");
    assert!(moved.join("samples.rec").exists() && moved.join("trial.json").exists());
    assert!(!dir.path().join("trials/E1-B0").exists());
    let listed = quarantine::list(&dir.path().join(QUARANTINE_DIR));
    assert!(listed.iter().any(|q| q.reason.contains("E1-B0")), "{listed:?}");
    drop(store);
    let (mut store, report) = Store::open_and_repair(dir.path(), None).unwrap();
    assert!(!report.has_damage(), "{report:?}");
    // The name is free to record again.
    store.create_trial("E1-B0", &[]).unwrap();
}

/// A store with trials `good` (3 samples) and the damage a real disk or crash leaves.
fn damaged_store(dir: &Path) {
    let mut store = Store::create(dir, N_V).unwrap();
    for name in ["good", "badheader", "badjson", "otherdim"] {
        store.create_trial(name, &[]).unwrap();
        store.append_batch(name, &(0..3).map(sample).collect::<Vec<_>>()).unwrap();
        store.finish_trial(name).unwrap();
    }
    drop(store);
    let t = dir.join("trials");
    let mut rec = std::fs::read(t.join("badheader/samples.rec")).unwrap();
    rec[0..8].copy_from_slice(b"NOTGAZE!");
    std::fs::write(t.join("badheader/samples.rec"), rec).unwrap();
    std::fs::write(t.join("badjson/trial.json"), b"{\"name\": \"badjson\", \"lab").unwrap();
    let mut rec = std::fs::read(t.join("otherdim/samples.rec")).unwrap();
    rec[8..12].copy_from_slice(&7u32.to_le_bytes());
    std::fs::write(t.join("otherdim/samples.rec"), rec).unwrap();
    // A crash between creating a trial's folder and writing its trial.json.
    std::fs::create_dir(t.join("leftover")).unwrap();
    std::fs::write(t.join("leftover/samples.rec"), b"GZSAMP01\x10\0\0\0").unwrap();
    // Temporary files of atomic writes a crash interrupted.
    std::fs::write(dir.join(".store.json.tmp-4242"), b"{").unwrap();
    std::fs::write(t.join("good/.trial.json.tmp-4242"), b"{").unwrap();
}

#[test]
fn damaged_trials_are_skipped_when_reading_and_moved_aside_by_the_writer() {
    let dir = tempfile::tempdir().unwrap();
    damaged_store(dir.path());
    // Reading: the intact trial loads, each damaged one is named with its reason, and
    // nothing on disk changes.
    let (store, report) = Store::open(dir.path()).unwrap();
    assert_eq!(store.trials().map(|t| t.name.as_str()).collect::<Vec<_>>(), vec!["good"]);
    let why = |name: &str| report.skipped.iter().find(|(p, _)| p.ends_with(name)).map(|(_, w)| w.clone());
    assert!(why("badheader").unwrap().contains("not a gaze samples file"), "{report:?}");
    assert!(why("badjson").unwrap().contains("trial.json is not valid"), "{report:?}");
    assert!(why("otherdim").unwrap().contains("dimension 7"), "{report:?}");
    assert!(why("leftover").is_some(), "{report:?}");
    assert!(dir.path().join(".store.json.tmp-4242").exists());
    assert!(!dir.path().join(QUARANTINE_DIR).exists());
    drop(store);

    // The writer's open: the damaged trials are moved to quarantine with their reasons,
    // the empty leftover and the temporary files are removed, the good trial is intact.
    let (store, report) = Store::open_and_repair(dir.path(), Some(N_V)).unwrap();
    assert_eq!(store.trial("good").unwrap().samples, (0..3).map(sample).collect::<Vec<_>>());
    assert_eq!(report.quarantined.len(), 3, "{report:?}");
    assert_eq!(report.removed_temp.len(), 2, "{report:?}");
    assert!(!dir.path().join(".store.json.tmp-4242").exists());
    assert!(!dir.path().join("trials/leftover").exists());
    let listed = quarantine::list(&dir.path().join(QUARANTINE_DIR));
    assert_eq!(listed.len(), 3, "{listed:?}");
    assert!(listed.iter().any(|q| q.reason.contains("not a gaze samples file")), "{listed:?}");
    assert!(report.findings().len() >= 5, "{:?}", report.findings());
    drop(store);
    let (_, report) = Store::open_and_repair(dir.path(), Some(N_V)).unwrap();
    assert!(!report.has_damage(), "{report:?}");
}

#[test]
fn a_damaged_or_missing_store_json_is_rebuilt_from_the_trials() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("a", &[]).unwrap();
    store.append_batch("a", &(0..4).map(sample).collect::<Vec<_>>()).unwrap();
    store.finish_trial("a").unwrap();
    drop(store);
    std::fs::write(dir.path().join("store.json"), b"\0\0\0garbage").unwrap();
    // Reading works around it.
    let (store, report) = Store::open(dir.path()).unwrap();
    assert_eq!((store.n_v(), store.trial("a").unwrap().samples.len()), (N_V, 4));
    assert!(report.rebuilt_info.as_deref().is_some_and(|w| w.contains("not valid")), "{report:?}");
    drop(store);
    // The writer rebuilds it and keeps the damaged one in quarantine.
    let (store, report) = Store::open_or_create(dir.path(), N_V).unwrap();
    assert_eq!(store.trial("a").unwrap().samples.len(), 4);
    assert_eq!(report.quarantined.len(), 1, "{report:?}");
    drop(store);
    let (_, report) = Store::open(dir.path()).unwrap();
    assert!(!report.has_damage(), "{report:?}");
    // Gone altogether: rebuilt too, never an empty store over existing trials.
    std::fs::remove_file(dir.path().join("store.json")).unwrap();
    let (store, report) = Store::open_or_create(dir.path(), N_V).unwrap();
    assert_eq!(store.trial("a").unwrap().samples.len(), 4, "{report:?}");
    assert!(report.rebuilt_info.as_deref().is_some_and(|w| w.contains("missing")), "{report:?}");
}

#[test]
fn torn_and_crc_damaged_tails_count_as_damage() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("a", &[]).unwrap();
    store.append_batch("a", &(0..3).map(sample).collect::<Vec<_>>()).unwrap();
    store.finish_trial("a").unwrap();
    drop(store);
    let rec = dir.path().join("trials/a/samples.rec");
    let mut bytes = std::fs::read(&rec).unwrap();
    let last = bytes.len() - 5;
    bytes[last] ^= 0xff;
    std::fs::write(&rec, &bytes).unwrap();
    let (_, report) = Store::open(dir.path()).unwrap();
    // The daemon logs what has_damage reports as warnings.
    assert!(report.has_damage());
    assert!(report.findings().iter().any(|f| f.contains("CRC")), "{:?}", report.findings());
}

#[test]
fn torn_tail_is_reported_skipped_and_cut_before_the_next_append() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::create(dir.path(), N_V).unwrap();
    store.create_trial("a", &[]).unwrap();
    for i in 0..5 {
        store.append("a", &sample(i)).unwrap();
    }
    store.finish_trial("a").unwrap();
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
    store.finish_trial("a").unwrap();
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
