//! Continual learning survives `kill -9`: a child process runs the daemon's own parts
//! (simulator, oracle, SPNPB brain, live store, `service::brain::retrain`) and retrains in a
//! loop — candidates promoted and rejected — and is killed while training, as a
//! candidate is adopted and activated, and between runs. After every kill: the dataset
//! and live stores open whole, every checkpoint loads (nothing quarantined), no
//! undecided candidate is left once the brain opens, every card reads, and the model last
//! recorded as active exists; a start after the last kill activates exactly that model.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::service::brain::live::{LiveSample, LiveWriter};
use gaze::service::events::Event;
use gaze::service::timing::{Timing, TokioClock};
use gaze::service::{Core, Service};
use gaze::store::Store;

const CHILD_ENV: &str = "GAZE_RETRAIN_CRASH_CHILD";

fn config(models: &Path, envs: &[&str], trial_s: f64, epochs: u32) -> Config {
    let mut cfg = Config::default();
    cfg.model.dir = models.to_path_buf();
    cfg.model.bootstrap_trial_s = trial_s;
    cfg.model.bootstrap_epochs = epochs;
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    cfg.sim.bodies.retain(|k, _| k == "B0");
    cfg.sim.bootstrap_envs = envs.iter().map(|e| e.to_string()).collect();
    cfg.spnpb.threads = 1;
    cfg.retrain.enabled = false; // the child asks for runs itself
    cfg.retrain.epochs = Some(40);
    cfg.retrain.min_holdout = 5;
    cfg
}

async fn start(cfg: &Config) -> (Service, Arc<Core>) {
    let parts = gaze::service::build_parts_on(cfg, Arc::new(TokioClock::new())).unwrap();
    let service = Service::start_with(cfg.clone(), parts, Timing::Virtual);
    let core = service.core();
    gaze::service::brain::bootstrap::ensure_model(core.clone()).await.unwrap();
    (service, core)
}

fn say(line: &str) {
    let mut out = std::io::stdout();
    // On a line of its own (libtest prints the test's name before its first output).
    writeln!(out, "\n@@ {line}").unwrap();
    out.flush().unwrap();
}

/// Not a test on its own: the child of `kill_9_while_retraining`.
#[test]
#[ignore = "child process of the kill -9 test"]
fn retrain_crash_child() {
    let Ok(spec) = std::env::var(CHILD_ENV) else { panic!("run only as the child ({CHILD_ENV} unset)") };
    let (mode, dir) = spec.split_once(':').unwrap();
    let dir = PathBuf::from(dir);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().start_paused(true).build().unwrap();
    rt.block_on(async {
        let cfg = config(&dir.join("models"), &["E0"], 60.0, 30);
        if mode == "setup" {
            // A room the model will not know, recorded apart and kept as live data.
            let (s, _) = start(&config(&dir.join("scratch"), &["E2"], 100.0, 2)).await;
            s.shutdown().await;
            let (s, _) = start(&cfg).await;
            s.shutdown().await;
            let (scratch, _) = Store::open(dir.join("scratch/dataset")).unwrap();
            let e2 = scratch.trial("E2-B0").unwrap();
            let mut w = LiveWriter::open(&dir.join("models/live"), 1 << 30, 300.0).unwrap();
            let batch: Vec<LiveSample> = e2
                .samples
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let t = 1_800_000_000.0 + i as f64;
                    LiveSample {
                        sample: gaze::store::Sample { t, ..s.clone() },
                        unix_t: t,
                        near: Some("E0-B0".into()),
                        period: 0,
                    }
                })
                .collect();
            w.keep(&batch).unwrap();
            say(&format!("ready {}", batch.len()));
            return;
        }
        let (_service, core) = start(&cfg).await;
        say(&format!("active {}", core.brain.view().model.unwrap()));
        // On a thread of its own: with virtual timing the runtime's thread waits while a
        // candidate trains, and the markers must come while it does.
        let mut rx = core.events.subscribe();
        std::thread::spawn(move || loop {
            match rx.blocking_recv() {
                Ok(Event::RetrainStarted { model, .. }) => say(&format!("started {model}")),
                Ok(Event::TrainingProgress { epoch, .. }) => say(&format!("epoch {epoch}")),
                Ok(Event::ModelActivated { model }) => say(&format!("activated {model}")),
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(_) => return,
            }
        });
        loop {
            match gaze::service::brain::retrain::retrain(&core, "crash test".into()).await {
                Ok(r) => say(&format!("decided {}", if r.promoted { "promoted" } else { "rejected" })),
                Err(e) => say(&format!("failed {e}")),
            }
        }
    });
}

fn child(mode: &str, dir: &Path) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", &crate::common::test_path(module_path!(), "retrain_crash_child")])
        .args(["--ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, format!("{mode}:{}", dir.display()))
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The child's own lines (`say`).
fn said(out: std::process::ChildStdout) -> impl Iterator<Item = String> {
    BufReader::new(out).lines().map_while(Result::ok).filter_map(|l| l.strip_prefix("@@ ").map(str::to_string))
}

/// What must hold after a kill, whatever it interrupted.
fn check_intact(models: &Path, round: &str) -> Vec<String> {
    let (_, report) = Store::open(models.join("dataset")).unwrap();
    assert!(report.skipped.is_empty() && report.quarantined.is_empty(), "{round}: dataset {:?}", report.findings());
    let (_, report) = Store::open(models.join("live")).unwrap();
    assert!(report.skipped.is_empty() && report.quarantined.is_empty(), "{round}: live {:?}", report.findings());
    let brain = gaze::service::brain::spnpb::SpnpbBrain::open(
        models,
        gaze::vlm::oracle::ORACLE_DIM,
        Config::default().spnpb,
        Config::default().arm.limits,
    )
    .unwrap();
    use gaze::service::brain::Brain;
    assert!(brain.quarantined().is_empty(), "{round}: a checkpoint did not load: {:?}", brain.quarantined());
    let left: Vec<PathBuf> = std::fs::read_dir(models)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "candidate" || x == "tmp"))
        .collect();
    assert!(left.is_empty(), "{round}: left after the brain opened: {left:?}");
    let card_files = std::fs::read_dir(models)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().ends_with(".model.json"))
        .count();
    assert_eq!(gaze::service::brain::models::cards(models).len(), card_files, "{round}: a card does not read");
    let known = brain.models();
    let last = gaze::service::brain::models::activations(models).last().map(|a| a.model.clone());
    assert!(last.as_ref().is_some_and(|m| known.contains(m)), "{round}: last active {last:?} not among {known:?}");
    known
}

#[test]
fn kill_9_while_retraining() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    let mut setup = child("setup", dir.path());
    let lines: Vec<String> = said(setup.stdout.take().unwrap()).collect();
    assert!(setup.wait().unwrap().success() && lines.iter().any(|l| l.starts_with("ready")), "setup: {lines:?}");
    eprintln!("setup: {lines:?}");
    // Where each round is killed: a marker line, then a delay.
    let rounds: [(&str, &str, u64); 6] = [
        ("mid-training", "epoch 5", 0),
        ("as training ends", "epoch 30", 0),
        ("at the activation", "activated retrained", 0),
        ("at a run's start", "started", 0),
        ("after a decision", "decided", 0),
        ("a while into a run", "started", 1500),
    ];
    let mut hit = Vec::new();
    for (round, marker, delay_ms) in rounds {
        let mut c = child("loop", dir.path());
        let mut out = said(c.stdout.take().unwrap());
        let deadline = Instant::now() + Duration::from_secs(600);
        let mut seen = Vec::new();
        let mut decisions = 0;
        loop {
            let Some(line) = out.next() else { panic!("{round}: the child ended: {seen:?}") };
            decisions += usize::from(line.starts_with("decided"));
            let hit_marker = line.starts_with(marker);
            seen.push(line);
            // A round waiting for a promotion settles for a decision after two rejections.
            if hit_marker || (marker.starts_with("activated") && decisions >= 2) {
                break;
            }
            assert!(Instant::now() < deadline, "{round}: no {marker:?} in {seen:?}");
        }
        std::thread::sleep(Duration::from_millis(delay_ms));
        c.kill().unwrap();
        c.wait().unwrap();
        let known = check_intact(&models, round);
        eprintln!("{round}: killed after {:?}; models now {known:?}", seen.last());
        hit.push((round, seen.last().cloned().unwrap_or_default()));
    }
    // A start after the last kill activates the model last recorded as active.
    let last = gaze::service::brain::models::activations(&models).last().unwrap().model.clone();
    let mut c = child("loop", dir.path());
    let first = said(c.stdout.take().unwrap()).next().unwrap();
    c.kill().unwrap();
    c.wait().unwrap();
    assert_eq!(first, format!("active {last}"));
    eprintln!("kills: {hit:?}");
}
