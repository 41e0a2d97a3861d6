//! `/look` while a guarded retraining runs (`cargo bench --bench retrain`): the daemon's
//! own parts on the wall clock (simulated arm and camera, oracle, SPNPB brain), looks
//! through the motion queue as `POST /look` makes them, first with nothing else running,
//! then while `service::brain::retrain` trains a candidate beside the active model (its own
//! thread, nice +10, `retrain.threads` torch threads). Reports the looks' latency and
//! their planning compute, median and 90th percentile, and the ratios.
//!
//! Setup (not measured): a model bootstrapped on E0-B0 and live data of E2-B0, recorded
//! in a simulated copy of the room, so that the candidate has something to learn.

use std::sync::Arc;
use std::time::{Duration, Instant};

use gaze::config::Config;
use gaze::service::brain::live::{LiveSample, LiveWriter};
use gaze::service::timing::{Timing, TokioClock};
use gaze::service::Service;
use gaze::store::Store;

const INSTRUCTIONS: [&str; 5] =
    ["find the mug", "look at the clock", "show me the bottle", "where are my headphones?", "the tissue box"];

fn config(dir: &std::path::Path, envs: &[&str]) -> Config {
    let mut cfg = Config::default();
    cfg.model.dir = dir.to_path_buf();
    cfg.model.bootstrap_trial_s = 100.0;
    cfg.sim.scenes_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenes").into();
    cfg.sim.bodies.retain(|k, _| k == "B0");
    cfg.sim.bootstrap_envs = envs.iter().map(|e| e.to_string()).collect();
    cfg.model.bootstrap_epochs = 60;
    cfg.retrain.enabled = false;
    cfg.retrain.min_holdout = 5;
    // A retraining long enough for a dozen looks: all 400 epochs, no early stop.
    cfg.retrain.epochs = Some(400);
    cfg.spnpb.train.patience = 100_000;
    cfg
}

/// Bootstraps `cfg` on the paused clock (fast) and stops.
fn bootstrap(cfg: &Config) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().start_paused(true).build().unwrap();
    rt.block_on(async {
        let parts = gaze::service::build_parts_on(cfg, Arc::new(TokioClock::new())).unwrap();
        let s = Service::start_with(cfg.clone(), parts, Timing::Virtual);
        gaze::service::brain::bootstrap::ensure_model(s.core()).await.unwrap();
        s.shutdown().await;
    });
}

fn quantiles(mut v: Vec<f64>) -> [f64; 2] {
    v.sort_by(f64::total_cmp);
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    [q(0.5), q(0.9)]
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("look_during_retrain: bench");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    bootstrap(&config(&dir.path().join("scratch"), &["E2"]));
    let cfg = config(&models, &["E0"]);
    bootstrap(&cfg);
    let (scratch, _) = Store::open(dir.path().join("scratch/dataset")).unwrap();
    let mut w = LiveWriter::open(&models.join("live"), 1 << 30, 300.0).unwrap();
    let batch: Vec<LiveSample> = scratch
        .trial("E2-B0")
        .unwrap()
        .samples
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let t = 1_800_000_000.0 + i as f64;
            LiveSample { sample: gaze::store::Sample { t, ..s.clone() }, unix_t: t, near: None, period: 0 }
        })
        .collect();
    w.keep(&batch).unwrap();
    drop(w);

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let parts = gaze::service::build_parts(&cfg).unwrap();
        let s = Service::start(cfg.clone(), parts);
        let core = s.core();
        gaze::service::brain::bootstrap::ensure_model(core.clone()).await.unwrap();
        let look = |k: usize| {
            let core = core.clone();
            async move {
                let t = Instant::now();
                let sub = gaze::service::motion::submit_look(&core, INSTRUCTIONS[k % 5].into(), false).await.unwrap();
                let r = sub.result.await.unwrap().unwrap();
                (t.elapsed().as_secs_f64() * 1e3, r.attempts.iter().map(|a| a.optimization_ms).sum::<f64>())
            }
        };
        let mut idle = Vec::new();
        for k in 0..10 {
            idle.push(look(k).await);
        }
        gaze::service::brain::retrain::start(&core, "cargo bench --bench retrain".into()).unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        let mut busy = Vec::new();
        let mut k = 0;
        while core.retrain.status(&core).running && k < 40 {
            busy.push(look(k).await);
            k += 1;
        }
        let wait = Instant::now();
        while core.retrain.status(&core).running {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let st = core.retrain.status(&core);
        let [il, il9] = quantiles(idle.iter().map(|x| x.0).collect());
        let [ic, ic9] = quantiles(idle.iter().map(|x| x.1).collect());
        println!("look_during_retrain ({} cores)", std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
        println!("  idle:       {} looks, latency median {il:.0} ms p90 {il9:.0} ms, planning median {ic:.1} ms p90 {ic9:.1} ms", idle.len());
        if busy.len() >= 2 {
            let [bl, bl9] = quantiles(busy.iter().map(|x| x.0).collect());
            let [bc, bc9] = quantiles(busy.iter().map(|x| x.1).collect());
            println!("  retraining: {} looks, latency median {bl:.0} ms p90 {bl9:.0} ms, planning median {bc:.1} ms p90 {bc9:.1} ms", busy.len());
            println!(
                "  ratio retraining/idle: latency median {:.2} p90 {:.2}, planning median {:.2} p90 {:.2}",
                bl / il,
                bl9 / il9,
                bc / ic,
                bc9 / ic9
            );
        } else {
            println!("  retraining ended before two looks were done ({} looks)", busy.len());
        }
        println!(
            "  the run: {} ({:.0} s after the last look)",
            st.last.map(|r| if r.promoted { "promoted" } else { "rejected" }).or(st.last_error.as_deref().map(|_| "failed")).unwrap_or("?"),
            wait.elapsed().as_secs_f64()
        );
        s.shutdown().await;
    });
}
