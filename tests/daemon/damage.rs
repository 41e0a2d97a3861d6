//! A restart of the daemon (the product's parts: simulator, oracle, SPNPB brain and its
//! store) over what crashes and broken disks leave: a first-start recording cut by
//! `kill -9`, one stopped early, damaged trial files and `store.json`, leftover temporary
//! files, a truncated newest checkpoint; and a disk that fills up while recording.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::daemon::Daemon;
use gaze::spnpb::synthetic::SyntheticWorld;
use gaze::spnpb::{self, TrainConfig};
use gaze::store::quarantine::{self, QUARANTINE_DIR};
use gaze::store::{Sample, Store};
use serde_json::{json, Value};

fn config(models: &Path) -> Config {
    let mut cfg = Config::default();
    cfg.server.bind = "127.0.0.1:0".into();
    cfg.model.dir = models.to_path_buf();
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    cfg.service.settle_ms = 50;
    cfg
}

struct Running {
    rt: tokio::runtime::Runtime,
    daemon: Option<Daemon>,
    base: String,
    http: ureq::Agent,
}

impl Running {
    fn start(cfg: Config) -> Running {
        let parts = gaze::service::build_parts(&cfg).expect("the configuration builds");
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let daemon = rt.block_on(Daemon::start(cfg, parts)).expect("daemon starts");
        let base = daemon.url();
        let http = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(120)))
            .build()
            .into();
        Running { rt, daemon: Some(daemon), base, http }
    }
    fn get(&self, path: &str) -> Value {
        self.http.get(&format!("{}{path}", self.base)).call().unwrap().body_mut().read_json().unwrap()
    }
    fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let mut r = self
            .http
            .post(&format!("{}{path}", self.base))
            .header("content-type", "application/json")
            .send_json(body)
            .unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null))
    }
    fn wait(&self, what: &str, limit: Duration, mut cond: impl FnMut(&Running) -> bool) {
        let start = Instant::now();
        while !cond(self) {
            assert!(start.elapsed() < limit, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(d) = self.daemon.take() {
            let _ = self.rt.block_on(d.stop());
        }
    }
}

/// The oracle's embedding size, which every store and checkpoint here must have.
fn n_v(cfg: &Config) -> usize {
    cfg.vlm.oracle.dim
}

/// `n` samples of random motion, 0.1 s apart (what a 10 Hz recording holds).
fn samples(n_v: usize, n: usize, seed: u64) -> Vec<Sample> {
    let d = SyntheticWorld::new(n_v).dataset(&[("x", 0.0)], n, seed);
    d.trials[0].samples.clone()
}

/// A small trained checkpoint at `path`.
fn checkpoint(n_v: usize, path: &Path) {
    let data = SyntheticWorld::new(n_v).dataset(&[("E0-B0", -1.0), ("E1-B0", 1.0)], 40, 3);
    let cfg = TrainConfig { max_epochs: 2, ..TrainConfig::default() };
    spnpb::train(&data, &cfg, |_| {}).unwrap().model.save(path).unwrap();
}

#[test]
fn a_truncated_newest_checkpoint_falls_back_to_the_intact_older_one() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let cfg = config(&models);
    let n_v = n_v(&cfg);
    checkpoint(n_v, &models.join("older.safetensors"));
    std::thread::sleep(Duration::from_millis(20));
    checkpoint(n_v, &models.join("newer.safetensors"));
    let full = std::fs::read(models.join("newer.safetensors")).unwrap();
    std::fs::write(models.join("newer.safetensors"), &full[..full.len() / 2]).unwrap();
    // A write of a third checkpoint that a crash interrupted.
    std::fs::write(models.join(".third.safetensors.tmp-999"), &full[..100]).unwrap();

    let d = Running::start(cfg);
    d.wait("a model", Duration::from_secs(30), |r| r.get("/api/v1/models")["active"].is_string());
    let m = d.get("/api/v1/models");
    assert_eq!(m["active"], "older", "{m}");
    assert_eq!(m["models"], json!(["older"]), "{m}");
    assert!(!models.join(".third.safetensors.tmp-999").exists());
    let q = quarantine::list(&models.join(QUARANTINE_DIR));
    assert_eq!(q.len(), 1, "{q:?}");
    assert!(q[0].path.file_name().unwrap().to_string_lossy().starts_with("newer.safetensors"), "{q:?}");
    assert!(q[0].reason.contains("does not load"), "{q:?}");

    // Damaged after the start: activating it says so (404, not 500), the active model
    // stays, and the file goes to quarantine too.
    let old = std::fs::read(models.join("older.safetensors")).unwrap();
    std::fs::write(models.join("older.safetensors"), &old[..old.len() - 10]).unwrap();
    let (status, body) = d.post("/api/v1/models/older/activate", json!({}));
    assert_eq!(status, 404, "{body}");
    assert_eq!(body["error"]["code"], "model_damaged", "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("quarantine"), "{body}");
    assert_eq!(d.get("/api/v1/models")["active"], "older");
    assert_eq!(quarantine::list(&models.join(QUARANTINE_DIR)).len(), 2);
}

#[test]
fn a_restart_over_a_damaged_store_keeps_what_is_intact_and_records_the_rest_again() {
    let _ = tracing_subscriber::fmt().with_test_writer().with_env_filter("warn").try_init();
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    let mut cfg = config(&models);
    cfg.model.bootstrap_trial_s = 3.0;
    cfg.model.bootstrap_epochs = 3;
    let n_v = n_v(&cfg);
    let data = models.join("dataset");
    let mut store = Store::create(&data, n_v).unwrap();
    // A first start that got this far: E0-B0 whole (3 s at 10 Hz), E1-B0 cut by kill -9
    // after 4 samples (never finished), E2-B0 stopped after 1 s.
    for (name, n, finished) in [("E0-B0", 31, true), ("E1-B0", 4, false), ("E2-B0", 11, true), ("junk", 5, true)] {
        store.create_trial(name, &[]).unwrap();
        store.append_batch(name, &samples(n_v, n, 1)).unwrap();
        if finished {
            store.finish_trial(name).unwrap();
        }
    }
    drop(store);
    // And damage: a samples file whose header was overwritten, a garbled store.json, a
    // temporary file of an interrupted write.
    let rec = data.join("trials/junk/samples.rec");
    let mut b = std::fs::read(&rec).unwrap();
    b[..8].copy_from_slice(b"\0\0\0\0\0\0\0\0");
    std::fs::write(&rec, b).unwrap();
    std::fs::write(data.join("store.json"), b"{\"format\":\"gaze-st").unwrap();
    std::fs::write(data.join("trials/E0-B0/.trial.json.tmp-77"), b"{").unwrap();

    let d = Running::start(cfg);
    d.wait("the bootstrap model", Duration::from_secs(180), |r| r.get("/api/v1/models")["active"] == "bootstrap");
    let trials = d.get("/api/v1/trials")["trials"].as_array().unwrap().clone();
    let names: Vec<&str> = trials.iter().map(|t| t["name"].as_str().unwrap()).collect();
    assert_eq!(names.len(), 6, "{trials:?}");
    assert!(!names.contains(&"junk"), "{names:?}");
    for t in &trials {
        // Every trial the model was trained on is as long as asked.
        assert!(t["seconds"].as_f64().unwrap() >= 2.6, "{t}");
        assert_eq!(t["recording"], false);
    }
    // E0-B0 was kept as it was (31 samples), not recorded again.
    assert_eq!(trials.iter().find(|t| t["name"] == "E0-B0").unwrap()["samples"], 31);
    let q = quarantine::list(&data.join(QUARANTINE_DIR));
    let reasons: Vec<String> = q.iter().map(|e| format!("{}: {}", e.path.display(), e.reason)).collect();
    eprintln!("quarantined at the restart:\n  {}", reasons.join("\n  "));
    let has = |name: &str, why: &str| {
        q.iter().any(|e| e.path.file_name().unwrap().to_string_lossy().starts_with(name) && e.reason.contains(why))
    };
    assert!(has("E1-B0", "was being recorded"), "{reasons:?}");
    assert!(has("E2-B0", "recording it again"), "{reasons:?}");
    assert!(has("junk", "not a gaze samples file"), "{reasons:?}");
    assert!(has("store.json", "not valid"), "{reasons:?}");
    assert!(!data.join("trials/E0-B0/.trial.json.tmp-77").exists());
    let (_, report) = Store::open(&data).unwrap();
    assert!(!report.has_damage(), "{report:?}");
}

const FULL_DISK_CHILD: &str = "GAZE_FULL_DISK_CHILD_DIR";

/// Not a test on its own: the child process of `a_full_disk_ends_the_recording_and_the_daemon_keeps_serving`.
/// It serves the daemon with its model folder on a small tmpfs (mounted by `unshare` for
/// it: a real full disk, ENOSPC), or where that is not possible with no file allowed to
/// grow past 8 KiB (RLIMIT_FSIZE: the write fails with EFBIG), and prints the URL.
#[test]
#[ignore = "child process of a_full_disk_ends_the_recording_and_the_daemon_keeps_serving"]
fn full_disk_child() {
    let Ok(dir) = std::env::var(FULL_DISK_CHILD) else { panic!("{FULL_DISK_CHILD} unset") };
    let mut cfg = config(&Path::new(&dir).join("models"));
    cfg.model.train_on_start = false;
    let d = Running::start(cfg);
    if std::env::var_os("GAZE_FULL_DISK_TMPFS").is_none() {
        // SAFETY: plain libc calls on this process; SIGXFSZ ignored so that the write fails
        // with an error (EFBIG) instead of killing the process.
        unsafe {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let lim = libc::rlimit { rlim_cur: 8192, rlim_max: libc::RLIM_INFINITY };
            assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0);
        }
    }
    println!("URL {}", d.base);
    std::thread::sleep(Duration::from_secs(120));
}

/// Whether this machine lets an unprivileged process mount a tmpfs of its own.
fn can_unshare() -> bool {
    Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs -o size=16k tmpfs /tmp"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn a_full_disk_ends_the_recording_and_the_daemon_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    let exe = std::env::current_exe().unwrap();
    let name = crate::common::test_path(module_path!(), "full_disk_child");
    let child_args = ["--exact", name.as_str(), "--ignored", "--nocapture", "--test-threads=1"];
    let tmpfs = can_unshare();
    let mut cmd = if tmpfs {
        // A 40 KiB disk: store.json fits, a trial of 512-d samples (about 2 KiB each, one to
        // three per target the arm holds) fills it within a few seconds.
        let mut c = Command::new("unshare");
        c.args(["-rm", "sh", "-c", "mount -t tmpfs -o size=40k tmpfs \"$0\" && exec \"$@\""])
            .arg(dir.path())
            .arg(&exe)
            .args(child_args)
            .env("GAZE_FULL_DISK_TMPFS", "1");
        c
    } else {
        let mut c = Command::new(&exe);
        c.args(child_args);
        c
    };
    eprintln!("full disk: {}", if tmpfs { "a 40 KiB tmpfs (ENOSPC)" } else { "RLIMIT_FSIZE 8 KiB (EFBIG)" });
    let mut child = cmd.env(FULL_DISK_CHILD, dir.path()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let base = loop {
        let line = lines.next().expect("the child printed its URL").unwrap();
        // libtest may print "test full_disk_child ... " before it on the same line.
        if let Some((_, u)) = line.split_once("URL ") {
            break u.trim().to_string();
        }
    };
    let http: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into();
    let post = |path: &str, body: Value| -> (u16, Value) {
        let mut r =
            http.post(&format!("{base}{path}")).header("content-type", "application/json").send_json(body).unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap_or(Value::Null))
    };
    let get =
        |path: &str| -> Value { http.get(&format!("{base}{path}")).call().unwrap().body_mut().read_json().unwrap() };
    let wait_job = |id: u64| -> Value {
        let start = Instant::now();
        loop {
            let j = get(&format!("/api/v1/jobs/{id}"));
            if matches!(j["status"].as_str(), Some("done" | "failed" | "cancelled")) {
                return j;
            }
            assert!(start.elapsed() < Duration::from_secs(40), "job {id} never ended: {j}");
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let t0 = Instant::now();
    let (status, body) = post("/api/v1/trials", json!({ "name": "full", "seconds": 30 }));
    assert_eq!(status, 202, "{body}");
    let job = wait_job(body["job"].as_u64().unwrap());
    let took = t0.elapsed().as_secs_f64();
    assert_eq!(job["status"], "failed", "{job}");
    let msg = job["error"]["message"].as_str().unwrap_or_default().to_string();
    // The disk fills while samples are appended, or (on a loaded machine, fewer samples in
    // the 30 s; the live data shares the disk) when the finished trial is marked: either
    // way the recording ends with the disk-full error and is closed.
    assert!(
        msg.contains("recording trial full failed and it was closed")
            || msg.contains("finishing trial full failed and it was closed"),
        "{job}"
    );
    assert!(msg.contains("the disk is full"), "{job}");
    eprintln!("the 30 s trial failed after {took:.1} s: {msg}");
    // The trial is closed (not left "recording"), and a new one is accepted and runs into
    // the same full disk, never into "trial full is being recorded".
    let trials = get("/api/v1/trials");
    assert!(trials["trials"].as_array().unwrap().iter().all(|t| t["recording"] == false), "{trials}");
    let (status, body) = post("/api/v1/trials", json!({ "name": "again", "seconds": 30 }));
    assert_eq!(status, 202, "{body}");
    let job = wait_job(body["job"].as_u64().unwrap());
    assert_eq!(job["status"], "failed", "{job}");
    assert!(!job["error"]["message"].as_str().unwrap_or_default().contains("being recorded"), "{job}");
    // Still serving.
    let (status, body) = post("/api/v1/pose", json!({ "joints": [10.0, 0.0, -5.0, -5.0] }));
    assert_eq!(status, 200, "{body}");
    assert_eq!(get("/api/v1/state")["motion"]["recording_trial"], Value::Null);
    // The cut trials were moved aside, not left half-written in the store (a tmpfs goes
    // with the child's mount namespace: look while it runs).
    assert_eq!(get("/api/v1/trials")["trials"], json!([]));
    if tmpfs {
        child.kill().unwrap();
        child.wait().unwrap();
        return;
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let (store, _) = Store::open(models.join("dataset")).unwrap();
    assert_eq!(store.trials().count(), 0);
    let q = quarantine::list(&models.join("dataset").join(QUARANTINE_DIR));
    assert_eq!(q.len(), 2, "{q:?}");
}
