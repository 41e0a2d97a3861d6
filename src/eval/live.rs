//! `gaze eval live`: the daemon itself, measured. The daemon's own parts — the first-start
//! bootstrap, the motion worker, the collector, the PB updater, the view controller, the
//! VLM thread — run in the simulator on tokio's paused clock ([`Timing::Virtual`]), through
//! a script of sessions the daemon is not told about: a cold first start, looks in every
//! state of the basic scene (the basic experiment's 25 instructions in random order, with
//! idle periods), room switches in the middle of sessions, and a second start on the
//! persisted model and p. Only the script reads the simulator's ground truth; the daemon
//! sees what a real one sees.
//!
//! A look counts as framed when the named object is the one nearest the camera's actual
//! line of sight and covers at least `min_share` of the frame (both read off the frame
//! the look left the camera at). The open-loop rate judges the first attempt's view the
//! same way.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::experiment::{Experiment, Instruction};
use super::plot;
use crate::camera::SimView;
use crate::config::Config;
use crate::service::events::Event;
use crate::service::timing::{Timing, TokioClock};
use crate::service::{Core, Service};

/// How a live run is set up.
#[derive(Debug, Clone, Serialize)]
pub struct LiveSettings {
    pub quick: bool,
    pub seeds: Vec<u64>,
    /// Looks per state (the basic experiment's 25 instructions, in random order; fewer
    /// with `--quick`).
    pub looks_per_state: usize,
    /// States visited per seed, in a random order: (env, body).
    pub states: Vec<(String, String)>,
    /// Chance of an idle period after a look, and its length range, seconds.
    pub idle_chance: f64,
    pub idle_s: [f64; 2],
    /// Least share of the frame the named object must cover to count as framed.
    pub min_share: f32,
    /// p counts as arrived when within this distance of the state's trained p_k.
    pub p_near: f64,
    /// Torch threads.
    pub threads: i32,
}

impl LiveSettings {
    /// The full run: every basic state, 25 looks each.
    pub fn full(seeds: Vec<u64>) -> LiveSettings {
        let states =
            ["E0", "E1", "E2"].iter().flat_map(|e| ["B0", "B1"].map(|b| (e.to_string(), b.to_string()))).collect();
        LiveSettings {
            quick: false,
            seeds,
            looks_per_state: 25,
            states,
            idle_chance: 0.15,
            idle_s: [5.0, 60.0],
            min_share: 0.01,
            p_near: 0.15,
            threads: 1,
        }
    }

    /// The CI run: three states, 10 looks each (the same first start as the daemon's).
    pub fn quick(seeds: Vec<u64>) -> LiveSettings {
        let mut s = LiveSettings::full(seeds);
        s.quick = true;
        s.looks_per_state = 10;
        s.states.truncate(3);
        s
    }
}

/// One look of the script and how it went.
#[derive(Debug, Clone, Serialize)]
pub struct LookRecord {
    pub seed: u64,
    /// 0: after the cold first start; 1: after the second start.
    pub start: usize,
    pub state: String,
    /// 1-based index of the look since the room entered this state.
    pub since_switch: usize,
    pub instruction: String,
    pub target: String,
    pub framed: bool,
    /// Whether the first attempt's view was framed (the open-loop result).
    pub open_loop_framed: bool,
    /// Whether the first attempt's line of sight passed nearest the target, with no share
    /// rule: the eval's offline "nearest is target" criterion, for a like-for-like
    /// comparison of the open loop.
    pub open_loop_nearest: bool,
    /// Distance from the target to the camera's line of sight, mm, at the end and at the
    /// first attempt.
    pub error_mm: f64,
    pub open_loop_error_mm: f64,
    /// The object nearest the line of sight at the end, and the target's share of the frame.
    pub nearest: String,
    pub share: f32,
    pub attempts: usize,
    pub found: bool,
    pub confidence: f64,
    /// Per attempt: planning compute, ms, and whether the plan found the candidates'
    /// activations for its p cached (p unchanged since the last plan).
    pub compute_ms: Vec<f64>,
    pub cached: Vec<bool>,
    /// Per attempt: confidence and whether that view was framed (for calibration).
    pub attempt_confidence: Vec<f64>,
    pub attempt_framed: Vec<bool>,
    /// p when the look was planned, and its distance to this state's trained p_k.
    pub p: Vec<f32>,
    pub p_distance: f64,
}

/// A room switch and the recovery after it.
#[derive(Debug, Clone, Serialize)]
pub struct SwitchRecord {
    pub seed: u64,
    pub from: String,
    pub to: String,
    /// Whether the daemon was restarted at the switch (the second start).
    pub with_restart: bool,
    /// Looks after the switch until framing recovered: the first look from which the next
    /// five (or all remaining) are framed; `None` if it never did.
    pub looks_to_recover: Option<usize>,
    /// Framed share of looks 1–10 and 11+ after the switch.
    pub framed_first10: f64,
    pub framed_after10: f64,
    /// Samples taken in the new state until p was first within `p_near` of its p_k, and
    /// p's distance at the state's end.
    pub samples_to_near: Option<u64>,
    pub final_distance: f64,
    /// (samples in the new state, distance of p to its p_k).
    pub distance_curve: Vec<(u64, f64)>,
}

/// One start of the daemon.
#[derive(Debug, Clone, Serialize)]
pub struct StartRecord {
    pub seed: u64,
    pub kind: String,
    pub state: String,
    /// Wall time from starting the service to a model being active and p estimated.
    pub ready_wall_s: f64,
    /// Simulated time it took.
    pub ready_sim_s: f64,
    /// Where p came from, and p's distance to the state's p_k once ready.
    pub p_source: String,
    pub p_distance: f64,
}

/// The figures of one seed.
#[derive(Debug, Clone, Serialize)]
pub struct SeedSummary {
    pub seed: u64,
    pub looks: usize,
    pub framed: f64,
    pub open_loop_framed: f64,
    /// Framed share of looks more than 10 after a switch (the trained states, settled), and
    /// the open-loop share of those.
    pub framed_settled: f64,
    pub open_loop_settled: f64,
    /// The eval's criterion on the open loop: the first attempt's line of sight nearest the
    /// target, over the settled looks, and over the settled looks in the states the eval's
    /// ablation tests (E0-B1, E1-B0, E2-B1).
    pub open_loop_nearest_settled: f64,
    pub open_loop_nearest_eval_states: f64,
    pub mean_attempts: f64,
    pub max_attempts: usize,
    /// Planning compute per attempt, ms: median, 90th percentile, most; then the same over
    /// the attempts whose p was cached, and over those that planned for a new p (the
    /// candidates' hidden layers recomputed: the view controller's "p changed" case).
    pub compute_ms: [f64; 3],
    pub compute_cached_ms: [f64; 3],
    pub compute_new_p_ms: [f64; 3],
    pub attempts_cached: usize,
    pub attempts_new_p: usize,
    pub mean_error_mm: f64,
    /// Of the switches: recovered within 10 looks, and p near its p_k within 200 samples.
    pub recovered_within_10: usize,
    pub p_near_within_200: usize,
    pub switches: usize,
    /// How often `found` agreed with the ground truth, over every attempt.
    pub found_agreement: f64,
    pub wall_s: f64,
}

/// Everything a live run measured (also `results.json`).
#[derive(Debug, Clone, Serialize)]
pub struct LiveReport {
    pub settings: LiveSettings,
    pub machine: super::results::Machine,
    pub looks: Vec<LookRecord>,
    pub switches: Vec<SwitchRecord>,
    pub starts: Vec<StartRecord>,
    pub seeds: Vec<SeedSummary>,
    /// The same figures over every seed's looks and switches.
    pub overall: SeedSummary,
    /// Reliability of the confidence: per bin [lo, hi), attempts and framed share.
    pub calibration: Vec<(f64, f64, usize, f64)>,
    pub checks: Vec<super::results::Check>,
    pub files: Vec<String>,
    pub wall_s: f64,
}

/// The frames the camera published, with their ground truth, by capture time.
#[derive(Default)]
pub(super) struct FrameLog {
    frames: VecDeque<(f64, Arc<SimView>)>,
    /// Every frame's objects and their shares of it (all of the run: the visual memory's
    /// answers may be older than the frames kept above).
    shares: Vec<(f64, Vec<(String, f32)>)>,
}

impl FrameLog {
    pub(super) fn at(&self, t: f64) -> Option<Arc<SimView>> {
        self.frames.iter().find(|(ft, _)| *ft >= t - 1e-9).map(|(_, v)| v.clone())
    }

    /// The objects the first frame captured at or after `t` showed, and their shares.
    pub(super) fn shares_at(&self, t: f64) -> Option<&[(String, f32)]> {
        let k = self.shares.partition_point(|(ft, _)| *ft < t - 1e-3);
        self.shares.get(k).map(|(_, s)| s.as_slice())
    }
}

/// p after each PB event: (samples taken so far, p).
pub(super) type PbLog = Vec<(u64, Vec<f32>)>;

/// Whether `view` frames `target`: nearest to the line of sight, and at least `min_share`
/// of the frame. Returns (framed, distance mm, nearest, share).
pub(super) fn judge(view: &SimView, target: &str, min_share: f32) -> (bool, f64, String, f32) {
    let nearest = view.sight_mm.iter().min_by(|a, b| a.1.total_cmp(&b.1)).map(|x| x.0.clone()).unwrap_or_default();
    let d = view.sight_mm.iter().find(|(n, _)| n == target).map(|x| x.1).unwrap_or(f64::INFINITY);
    let share = view.shares().into_iter().find(|(n, _)| n == target).map(|x| x.1).unwrap_or(0.0);
    (nearest == target && share >= min_share, d, nearest, share)
}

pub(super) fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt()
}

/// The trained p_k of the bootstrap trial of `state` ("E1-B0").
fn state_pk(core: &Core, state: &str) -> Option<Vec<f32>> {
    core.brain.view().trained.iter().find(|t| t.trial == state).map(|t| t.p.clone())
}

pub(super) fn set_state(core: &Core, env: &str, body: &str) -> Result<()> {
    let world = core.sim.as_ref().context("the live run needs the simulator")?;
    let state = core.cfg.sim.body_state(body)?;
    let mut w = world.lock().map_err(|_| anyhow::anyhow!("sim world poisoned"))?;
    w.set_env(env)?;
    w.sync();
    w.set_body(body, state);
    Ok(())
}

/// The daemon's configuration for one seed.
pub(super) fn config(base: &Config, st: &LiveSettings, seed: u64, dir: &Path, state: &(String, String)) -> Config {
    let mut cfg = base.clone();
    cfg.arm.kind = crate::config::ArmKind::Sim;
    cfg.vlm.kind = crate::config::VlmKind::Oracle;
    cfg.sim.scene = "basic".into();
    cfg.sim.env = state.0.clone();
    cfg.sim.body = state.1.clone();
    cfg.sim.seed = super::run::seed_of(seed, 11, 0);
    cfg.model.dir = dir.to_path_buf();
    cfg.model.name = None;
    cfg.model.train_on_start = true;
    cfg.spnpb.train.seed = seed;
    cfg.spnpb.threads = st.threads;
    // The benchmark measures the learned views' closed loop (the attempts, their share
    // framed): without the search a look that misses ends there, as in the figures of
    // docs/results.md. `gaze eval search` turns it on to measure it; `gaze eval drift`
    // (which starts from this configuration) measures without it too.
    cfg.spnpb.control.search.enabled = false;
    cfg
}

/// The running daemon of one start, and the logs the script keeps of it.
pub(super) struct Running {
    service: Service,
    pub(super) core: Arc<Core>,
    pub(super) frames: Arc<Mutex<FrameLog>>,
    pb: Arc<Mutex<PbLog>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

/// Samples taken in previous starts (the counter restarts with the service).
pub(super) struct SampleBase(pub(super) u64);

pub(super) fn start(cfg: &Config, pb_log: Arc<Mutex<PbLog>>, base: &Arc<Mutex<SampleBase>>) -> Result<Running> {
    let parts = crate::service::build_parts_on(cfg, Arc::new(TokioClock::new()))?;
    let service = Service::start_with(cfg.clone(), parts, Timing::Virtual);
    let core = service.core();
    let frames = Arc::new(Mutex::new(FrameLog::default()));
    let mut tasks = Vec::new();
    {
        let (core, frames) = (core.clone(), frames.clone());
        let mut rx = core.camera.watch();
        tasks.push(tokio::spawn(async move {
            while rx.changed().await.is_ok() {
                let latest = rx.borrow_and_update().latest.clone();
                if let Some(c) = latest {
                    if let Some(v) = c.frame.sim.clone() {
                        let t = core.uptime(c.requested);
                        let shares = v.shares();
                        let mut f = frames.lock().expect("frame log");
                        if f.shares.last().is_none_or(|(last, _)| *last < t) {
                            f.shares.push((t, shares));
                        }
                        f.frames.push_back((t, v));
                        while f.frames.len() > 400 {
                            f.frames.pop_front();
                        }
                    }
                }
            }
        }));
    }
    {
        let core2 = core.clone();
        let base = base.clone();
        let mut rx = core.events.subscribe();
        tasks.push(tokio::spawn(async move {
            loop {
                let p = match rx.recv().await {
                    Ok(Event::PbUpdated { p, .. } | Event::PbJumped { p, .. } | Event::PbReset { p }) => p,
                    Ok(_) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(_) => break,
                };
                let n = base.lock().expect("sample base").0
                    + core2.metrics.samples.load(std::sync::atomic::Ordering::Relaxed);
                pb_log.lock().expect("pb log").push((n, p));
            }
        }));
    }
    Ok(Running { service, core, frames, pb: Arc::new(Mutex::new(Vec::new())), tasks })
}

impl Running {
    pub(super) async fn stop(self, base: &Arc<Mutex<SampleBase>>) {
        base.lock().expect("sample base").0 += self.core.metrics.samples.load(std::sync::atomic::Ordering::Relaxed);
        let _ = self.pb;
        self.service.shutdown().await;
        for t in self.tasks {
            t.abort();
        }
    }
}

fn samples_now(core: &Core, base: &Arc<Mutex<SampleBase>>) -> u64 {
    base.lock().expect("sample base").0 + core.metrics.samples.load(std::sync::atomic::Ordering::Relaxed)
}

/// Gets the daemon ready as `gaze serve` does (activate or bootstrap, estimate p).
async fn ready(r: &Running, seed: u64, kind: &str, state: &str) -> Result<StartRecord> {
    let (wall, sim) = (Instant::now(), tokio::time::Instant::now());
    crate::service::brain::bootstrap::ensure_model(r.core.clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let pb = r.core.brain.view().pb;
    let pk = state_pk(&r.core, state).context("the bootstrap model has no p_k for this state")?;
    Ok(StartRecord {
        seed,
        kind: kind.into(),
        state: state.into(),
        ready_wall_s: wall.elapsed().as_secs_f64(),
        ready_sim_s: sim.elapsed().as_secs_f64(),
        p_source: pb.source.clone(),
        p_distance: dist(&pb.p, &pk),
    })
}

/// One look of the script.
pub(super) async fn look(
    r: &Running,
    st: &LiveSettings,
    seed: u64,
    start_k: usize,
    state: &str,
    since_switch: usize,
    ins: &Instruction,
) -> Result<LookRecord> {
    let sub = crate::service::motion::submit_look(&r.core, ins.text.clone(), false)
        .await
        .map_err(|e| anyhow::anyhow!("look {:?}: {e}", ins.text))?;
    let res = sub.result.await.context("the motion worker stopped")?.map_err(|e| anyhow::anyhow!("{e}"))?;
    let target = ins.targets[0].clone();
    let frames = r.frames.lock().expect("frame log");
    let judged = |t: f64| frames.at(t).map(|v| judge(&v, &target, st.min_share));
    let end = judged(res.motion.finished_s).context("no frame after the look")?;
    let per: Vec<(bool, f64, String, f32)> =
        res.attempts.iter().map(|a| judged(a.seen_at_s).context("no frame of an attempt")).collect::<Result<_>>()?;
    drop(frames);
    let pk = state_pk(&r.core, state).unwrap_or_default();
    let open_loop_nearest = per[0].2 == target;
    Ok(LookRecord {
        seed,
        start: start_k,
        state: state.into(),
        since_switch,
        instruction: ins.text.clone(),
        target,
        framed: end.0,
        open_loop_framed: per[0].0,
        open_loop_nearest,
        error_mm: end.1,
        open_loop_error_mm: per[0].1,
        nearest: end.2,
        share: end.3,
        attempts: res.attempts.len(),
        found: res.found,
        confidence: res.confidence,
        compute_ms: res.attempts.iter().map(|a| a.optimization_ms).collect(),
        cached: res.attempts.iter().map(|a| a.cached).collect(),
        attempt_confidence: res.attempts.iter().map(|a| a.seen.confidence).collect(),
        attempt_framed: per.iter().map(|x| x.0).collect(),
        p_distance: dist(&res.attempts[0].pb, &pk),
        p: res.attempts[0].pb.clone(),
    })
}

/// The script of one seed.
async fn run_seed(base: &Config, st: &LiveSettings, seed: u64, dir: &Path, log: &dyn Fn(&str)) -> Result<SeedOut> {
    let mut rng = ChaCha8Rng::seed_from_u64(super::run::seed_of(seed, 12, 0));
    let mut states = st.states.clone();
    states.shuffle(&mut rng);
    let exp = Experiment::basic();
    let models = dir.join("models");
    let _ = std::fs::remove_dir_all(&models);
    let mut out = SeedOut::default();
    let pb_log: Arc<Mutex<PbLog>> = Arc::default();
    let base_n: Arc<Mutex<SampleBase>> = Arc::new(Mutex::new(SampleBase(0)));
    let name = |s: &(String, String)| format!("{}-{}", s.0, s.1);
    let cfg = config(base, st, seed, &models, &states[0]);
    let mut running = start(&cfg, pb_log.clone(), &base_n)?;
    log(&format!("seed {seed}: cold start in {}", name(&states[0])));
    out.starts.push(ready(&running, seed, "cold", &name(&states[0])).await?);
    // The second start comes with the switch into the middle state.
    let restart_at = states.len() / 2;
    let mut start_k = 0;
    for (k, state) in states.iter().enumerate() {
        let sname = name(state);
        let mut with_restart = false;
        let mut switch_samples = samples_now(&running.core, &base_n);
        if k > 0 {
            let prev = name(&states[k - 1]);
            if k == restart_at {
                // The daemon stops, the room changes meanwhile, the daemon starts again.
                running.stop(&base_n).await;
                let cfg = config(base, st, seed, &models, state);
                running = start(&cfg, pb_log.clone(), &base_n)?;
                start_k = 1;
                with_restart = true;
                log(&format!("seed {seed}: second start, room now {sname}"));
                out.starts.push(ready(&running, seed, "restart", &sname).await?);
                switch_samples = samples_now(&running.core, &base_n);
            } else {
                set_state(&running.core, &state.0, &state.1)?;
                log(&format!("seed {seed}: the room switches {prev} → {sname} (the daemon is not told)"));
            }
        }
        let pk = state_pk(&running.core, &sname).context("no p_k for the state")?;
        let pb_from = pb_log.lock().expect("pb log").len();
        let mut order: Vec<&Instruction> = exp.instructions.iter().collect();
        order.shuffle(&mut rng);
        order.truncate(st.looks_per_state);
        let first = out.looks.len();
        for (i, ins) in order.iter().enumerate() {
            let rec = look(&running, st, seed, start_k, &sname, i + 1, ins).await?;
            out.looks.push(rec);
            if rng.gen_bool(st.idle_chance) {
                let idle = rng.gen_range(st.idle_s[0]..=st.idle_s[1]);
                tokio::time::sleep(Duration::from_secs_f64(idle)).await;
            }
        }
        let looks = &out.looks[first..];
        let framed = |r: &[LookRecord]| {
            if r.is_empty() {
                f64::NAN
            } else {
                r.iter().filter(|l| l.framed).count() as f64 / r.len() as f64
            }
        };
        let recover =
            (0..looks.len()).find(|&i| looks[i..(i + 5).min(looks.len())].iter().all(|l| l.framed)).map(|i| i + 1);
        let curve: Vec<(u64, f64)> = pb_log.lock().expect("pb log")[pb_from..]
            .iter()
            .map(|(n, p)| (n.saturating_sub(switch_samples), dist(p, &pk)))
            .collect();
        let p_end = running.core.brain.view().pb.p;
        let start_d = dist(&looks[0].p, &pk);
        let samples_to_near =
            if start_d <= st.p_near { Some(0) } else { curve.iter().find(|c| c.1 <= st.p_near).map(|c| c.0) };
        let rec = SwitchRecord {
            seed,
            from: if k == 0 { "(cold start)".into() } else { name(&states[k - 1]) },
            to: sname.clone(),
            with_restart,
            looks_to_recover: recover,
            framed_first10: framed(&looks[..looks.len().min(10)]),
            framed_after10: framed(&looks[looks.len().min(10)..]),
            samples_to_near,
            final_distance: dist(&p_end, &pk),
            distance_curve: curve,
        };
        log(&format!(
            "seed {seed}: {sname}: framed {}/{} (open loop {}), recovered after {:?} looks, p near p_k after {:?} samples, final distance {:.3}",
            looks.iter().filter(|l| l.framed).count(),
            looks.len(),
            looks.iter().filter(|l| l.open_loop_framed).count(),
            rec.looks_to_recover,
            rec.samples_to_near,
            rec.final_distance
        ));
        out.switches.push(rec);
    }
    running.stop(&base_n).await;
    Ok(out)
}

#[derive(Default)]
struct SeedOut {
    looks: Vec<LookRecord>,
    switches: Vec<SwitchRecord>,
    starts: Vec<StartRecord>,
}

fn share(n: usize, of: usize) -> f64 {
    if of == 0 {
        f64::NAN
    } else {
        n as f64 / of as f64
    }
}

fn summarize(seed: u64, o: &SeedOut, wall_s: f64) -> SeedSummary {
    let l = &o.looks;
    let n = l.len();
    let settled: Vec<&LookRecord> = l.iter().filter(|r| r.since_switch > 10).collect();
    let (cached, new_p) = (compute_where(l, true), compute_where(l, false));
    let (agree, total) = l.iter().fold((0, 0), |(a, t), r| {
        let found: Vec<bool> = r.attempt_confidence.iter().map(|c| *c >= 0.5).collect();
        (a + found.iter().zip(&r.attempt_framed).filter(|(f, g)| f == g).count(), t + found.len())
    });
    let switches: Vec<&SwitchRecord> = o.switches.iter().filter(|s| !s.from.starts_with('(')).collect();
    SeedSummary {
        seed,
        looks: n,
        framed: share(l.iter().filter(|r| r.framed).count(), n),
        open_loop_framed: share(l.iter().filter(|r| r.open_loop_framed).count(), n),
        framed_settled: share(settled.iter().filter(|r| r.framed).count(), settled.len()),
        open_loop_settled: share(settled.iter().filter(|r| r.open_loop_framed).count(), settled.len()),
        open_loop_nearest_settled: share(settled.iter().filter(|r| r.open_loop_nearest).count(), settled.len()),
        open_loop_nearest_eval_states: {
            let eval_states = Experiment::basic().control;
            let in_eval: Vec<&&LookRecord> =
                settled.iter().filter(|r| eval_states.iter().any(|e| e.name == r.state)).collect();
            share(in_eval.iter().filter(|r| r.open_loop_nearest).count(), in_eval.len())
        },
        mean_attempts: l.iter().map(|r| r.attempts as f64).sum::<f64>() / n.max(1) as f64,
        max_attempts: l.iter().map(|r| r.attempts).max().unwrap_or(0),
        compute_ms: quantiles(l.iter().flat_map(|r| r.compute_ms.iter().copied()).collect()),
        attempts_cached: cached.len(),
        attempts_new_p: new_p.len(),
        compute_cached_ms: quantiles(cached),
        compute_new_p_ms: quantiles(new_p),
        mean_error_mm: l.iter().map(|r| r.error_mm).sum::<f64>() / n.max(1) as f64,
        recovered_within_10: switches.iter().filter(|s| s.looks_to_recover.is_some_and(|k| k <= 10)).count(),
        p_near_within_200: switches.iter().filter(|s| s.samples_to_near.is_some_and(|k| k <= 200)).count(),
        switches: switches.len(),
        found_agreement: share(agree, total),
        wall_s,
    }
}

/// Median, 90th percentile and most of `c` (NaN when empty).
fn quantiles(mut c: Vec<f64>) -> [f64; 3] {
    c.sort_by(f64::total_cmp);
    let q = |f: f64| c.get(((c.len().max(1) - 1) as f64 * f).round() as usize).copied().unwrap_or(f64::NAN);
    [q(0.5), q(0.9), q(1.0)]
}

/// The planning compute of the attempts whose p was cached (or not).
fn compute_where(l: &[LookRecord], cached: bool) -> Vec<f64> {
    l.iter().flat_map(|r| r.compute_ms.iter().zip(&r.cached).filter(|(_, c)| **c == cached).map(|(m, _)| *m)).collect()
}

/// Runs the live benchmark for every seed and writes its report to `out`.
pub fn run(base: &Config, st: &LiveSettings, out: &Path, log: impl Fn(&str)) -> Result<LiveReport> {
    if st.seeds.is_empty() {
        bail!("no seeds to run");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    tch::set_num_threads(st.threads);
    let t0 = Instant::now();
    let mut all = SeedOut::default();
    let mut seeds = Vec::new();
    for &seed in &st.seeds {
        let t = Instant::now();
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().start_paused(true).build()?;
        let dir = out.join(format!("seed-{seed}"));
        let o = rt.block_on(run_seed(base, st, seed, &dir, &log))?;
        seeds.push(summarize(seed, &o, t.elapsed().as_secs_f64()));
        all.looks.extend(o.looks);
        all.switches.extend(o.switches);
        all.starts.extend(o.starts);
    }
    let overall = summarize(u64::MAX, &all, t0.elapsed().as_secs_f64());
    let mut report = LiveReport {
        overall,
        settings: st.clone(),
        machine: super::results::Machine::this(),
        calibration: calibration(&all.looks),
        checks: Vec::new(),
        files: Vec::new(),
        looks: all.looks,
        switches: all.switches,
        starts: all.starts,
        seeds,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    report.checks = checks(&report);
    write(&mut report, out)?;
    Ok(report)
}

/// Reliability of the confidence over every attempt: bins of confidence, attempts in each,
/// and the share of them whose view was framed.
fn calibration(looks: &[LookRecord]) -> Vec<(f64, f64, usize, f64)> {
    let edges = [0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.000_001];
    edges
        .windows(2)
        .map(|w| {
            let inside: Vec<bool> = looks
                .iter()
                .flat_map(|l| l.attempt_confidence.iter().zip(&l.attempt_framed))
                .filter(|(c, _)| **c >= w[0] && **c < w[1])
                .map(|(_, f)| *f)
                .collect();
            (w[0], w[1].min(1.0), inside.len(), share(inside.iter().filter(|f| **f).count(), inside.len()))
        })
        .collect()
}

/// Sanity checks: loose for `--quick` (CI), the targets otherwise.
fn checks(r: &LiveReport) -> Vec<super::results::Check> {
    let q = r.settings.quick;
    let n = r.looks.len();
    let framed = share(r.looks.iter().filter(|l| l.framed).count(), n);
    let settled: Vec<&LookRecord> = r.looks.iter().filter(|l| l.since_switch > 10).collect();
    let settled_rate = share(settled.iter().filter(|l| l.framed).count(), settled.len());
    let max_attempts = r.looks.iter().map(|l| l.attempts).max().unwrap_or(0);
    let limit = 3;
    let mut c = vec![
        super::results::Check {
            name: "looks frame what they are asked for".into(),
            passed: framed >= if q { 0.6 } else { 0.9 },
            detail: format!("{:.1} % of {n} looks framed (needs ≥ {} %)", 100.0 * framed, if q { 60 } else { 90 }),
        },
        super::results::Check {
            name: "no look takes more than max_attempts".into(),
            passed: max_attempts <= limit,
            detail: format!("most attempts in one look: {max_attempts} (max_attempts {limit})"),
        },
        super::results::Check {
            name: "p survives a restart".into(),
            passed: r.starts.iter().filter(|s| s.kind == "restart").all(|s| s.p_source == "restored"),
            detail: r
                .starts
                .iter()
                .map(|s| format!("{} start: p {}", s.kind, s.p_source))
                .collect::<Vec<_>>()
                .join(", "),
        },
    ];
    if !q {
        c.push(super::results::Check {
            name: "settled states frame ≥ 95 %".into(),
            passed: settled_rate >= 0.95,
            detail: format!("{:.1} % of {} looks more than 10 after a switch", 100.0 * settled_rate, settled.len()),
        });
    }
    c
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.1} %", 100.0 * x)
    } else {
        "–".into()
    }
}

/// `results.md` of a live run.
pub fn markdown(r: &LiveReport) -> String {
    let mut s = String::new();
    s.push_str("# gaze eval live\n\n");
    s.push_str(&format!(
        "The daemon's own parts on a virtual clock in the simulator's basic scene; seeds {:?}; {} looks per state; \
         framed = the named object nearest the camera's actual line of sight and ≥ {:.0} % of the frame. Run on {} \
         ({} cores) in {:.0} s.\n\n",
        r.settings.seeds,
        r.settings.looks_per_state,
        100.0 * r.settings.min_share,
        r.machine.cpu,
        r.machine.cores,
        r.wall_s
    ));
    s.push_str("## Per seed\n\n| seed | looks | framed | open loop (1st attempt) | framed > 10 looks after a switch (open loop) | open loop nearest the target, settled (in E0-B1/E1-B0/E2-B1) | mean attempts | most attempts | plan ms: median / p90 / max | mean error, mm | recovered ≤ 10 looks | p near p_k ≤ 200 samples | found = truth |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    let rows = r.seeds.iter().map(|x| (x.seed.to_string(), x)).chain(std::iter::once(("all".to_string(), &r.overall)));
    for (label, x) in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} ({}) | {} ({}) | {:.2} | {} | {:.1} / {:.1} / {:.1} | {:.0} | {}/{} | {}/{} | {} |\n",
            label,
            x.looks,
            pct(x.framed),
            pct(x.open_loop_framed),
            pct(x.framed_settled),
            pct(x.open_loop_settled),
            pct(x.open_loop_nearest_settled),
            pct(x.open_loop_nearest_eval_states),
            x.mean_attempts,
            x.max_attempts,
            x.compute_ms[0],
            x.compute_ms[1],
            x.compute_ms[2],
            x.mean_error_mm,
            x.recovered_within_10,
            x.switches,
            x.p_near_within_200,
            x.switches,
            pct(x.found_agreement)
        ));
    }
    s.push_str("\n## Planning compute per attempt, ms\n\nCached: the candidates' activations for the plan's p were kept from the last plan (p unchanged); new p: recomputed (the view controller's \"p changed\" case: `cargo bench --bench spnpb -- control`).\n\n| seed | cached: attempts | median / p90 / max | new p: attempts | median / p90 / max |\n|---|---|---|---|---|\n");
    let rows = r.seeds.iter().map(|x| (x.seed.to_string(), x)).chain(std::iter::once(("all".to_string(), &r.overall)));
    for (label, x) in rows {
        let [a, b, c] = x.compute_cached_ms;
        let [d, e, f] = x.compute_new_p_ms;
        s.push_str(&format!(
            "| {label} | {} | {a:.1} / {b:.1} / {c:.1} | {} | {d:.1} / {e:.1} / {f:.1} |\n",
            x.attempts_cached, x.attempts_new_p
        ));
    }
    s.push_str("\n## Starts\n\n| seed | start | state | ready (wall) | ready (simulated) | p from | distance of p to the state's p_k |\n|---|---|---|---|---|---|---|\n");
    for x in &r.starts {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} s | {:.1} s | {} | {:.3} |\n",
            x.seed, x.kind, x.state, x.ready_wall_s, x.ready_sim_s, x.p_source, x.p_distance
        ));
    }
    s.push_str("\n## Room switches\n\n| seed | from | to | restart | looks to recover | framed, looks 1–10 | framed, looks 11+ | samples until p within 0.15 | final distance |\n|---|---|---|---|---|---|---|---|---|\n");
    for x in &r.switches {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.3} |\n",
            x.seed,
            x.from,
            x.to,
            if x.with_restart { "yes" } else { "" },
            x.looks_to_recover.map(|k| k.to_string()).unwrap_or_else(|| "never".into()),
            pct(x.framed_first10),
            pct(x.framed_after10),
            x.samples_to_near.map(|k| k.to_string()).unwrap_or_else(|| "never".into()),
            x.final_distance
        ));
    }
    s.push_str(
        "\n## Confidence against the truth (every attempt)\n\n| confidence | attempts | framed |\n|---|---|---|\n",
    );
    for (lo, hi, n, f) in &r.calibration {
        s.push_str(&format!("| {lo:.1}–{hi:.1} | {n} | {} |\n", pct(*f)));
    }
    s.push_str("\n## Checks\n\n");
    for c in &r.checks {
        s.push_str(&format!("- {} **{}**: {}\n", if c.passed { "✓" } else { "✗" }, c.name, c.detail));
    }
    s
}

fn write(r: &mut LiveReport, out: &Path) -> Result<()> {
    let mut files = vec!["results.json".to_string(), "results.md".to_string()];
    let curves: Vec<(String, Vec<(f64, f64)>)> = r
        .switches
        .iter()
        .filter(|s| !s.from.starts_with('(') && !s.distance_curve.is_empty())
        .map(|s| {
            let pts = s.distance_curve.iter().map(|(n, d)| (*n as f64, *d)).collect();
            (format!("seed {} {}→{}", s.seed, s.from, s.to), pts)
        })
        .collect();
    if !curves.is_empty() {
        let f = "pb-after-switch.png";
        plot::line_chart_png(
            &out.join(f),
            "distance of p to the new state's p_k after a room switch",
            ["samples in the new state", "distance"],
            &curves,
        )?;
        files.push(f.into());
    }
    let max_k = r.looks.iter().map(|l| l.since_switch).max().unwrap_or(0);
    if max_k > 0 {
        let rate = |k: usize, f: fn(&LookRecord) -> bool| {
            let at: Vec<&LookRecord> = r.looks.iter().filter(|l| l.since_switch == k).collect();
            (k as f64, 100.0 * share(at.iter().filter(|l| f(l)).count(), at.len()))
        };
        let series = vec![
            ("framed".to_string(), (1..=max_k).map(|k| rate(k, |l| l.framed)).collect()),
            ("open loop (first attempt)".to_string(), (1..=max_k).map(|k| rate(k, |l| l.open_loop_framed)).collect()),
        ];
        let f = "framing-after-switch.png";
        plot::line_chart_png(
            &out.join(f),
            "looks framed, by look index since the room entered its state",
            ["look since the switch", "% framed"],
            &series,
        )?;
        files.push(f.into());
    }
    r.files = files;
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&*r)?)?;
    std::fs::write(out.join("results.md"), markdown(r))?;
    Ok(())
}

/// Parses `--seeds`: `N`, `A..B` (A to B, both included) or a comma list.
/// Runs `one` for every seed, in turn or `jobs` at a time on threads of their own (a
/// counter hands the seeds out; each thread with `threads` torch threads), and returns the
/// results in seed order, each with the seed's context. A seed's run is the same either
/// way (virtual timing).
pub(super) fn each_seed<T: Send>(
    seeds: &[u64],
    jobs: usize,
    threads: i32,
    one: impl Fn(u64) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let jobs = jobs.clamp(1, seeds.len().max(1));
    let results: Vec<Mutex<Option<Result<T>>>> = seeds.iter().map(|_| Mutex::new(None)).collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(&seed) = seeds.get(k) else { break };
                tch::set_num_threads(threads);
                *results[k].lock().expect("seed result") = Some(one(seed));
            });
        }
    });
    results
        .into_iter()
        .zip(seeds)
        .map(|(r, seed)| {
            r.into_inner()
                .expect("seed result")
                .with_context(|| format!("seed {seed} did not run"))?
                .with_context(|| format!("seed {seed}"))
        })
        .collect()
}

pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let s = s.trim();
    if let Some((a, b)) = s.split_once("..") {
        let a: u64 = a.trim().parse().with_context(|| format!("--seeds {s:?}: not A..B"))?;
        let b: u64 = b.trim().trim_start_matches('=').parse().with_context(|| format!("--seeds {s:?}: not A..B"))?;
        if b < a || b - a >= 1000 {
            bail!("--seeds {s:?}: need A ≤ B and at most 1000 seeds");
        }
        return Ok((a..=b).collect());
    }
    s.split(',')
        .map(|x| x.trim().parse::<u64>().with_context(|| format!("--seeds {s:?}: {x:?} is not a seed")))
        .collect()
}

/// Default output folder.
pub fn default_out(quick: bool) -> PathBuf {
    PathBuf::from(if quick { "reports/live-quick" } else { "reports/live" })
}
