//! `gaze eval drift`: the room changes to states the daemon was never trained on, and the
//! daemon's own continual learning (`service::brain::live`, the room sensor's novelty,
//! `service::brain::retrain`) has to notice, learn and prove it — on tokio's paused clock, with
//! the daemon's own parts, as `gaze eval live` runs them.
//!
//! The script of one seed:
//! 1. A cold first start in E0-B0 whose bootstrap records E0-B0 and E1-B0 only
//!    (`sim.bootstrap_envs`, one body).
//! 2. **E0, unchanged**: looks, an exploration of `explore_s` (as an owner might ask for;
//!    every phase has one, so that each has the samples a run needs), idle time in which
//!    the policy (the daemon's default but `idle_s` 60) may run — else a forced run
//!    (`POST /models/retrain`): the gate must reject either.
//! 3. **E2** (another arrangement of the trained objects, never trained) and **E3**
//!    (objects between the slots, `bootstrap = false` in the scene): the room switches
//!    without telling the daemon; looks "before", the exploration, idle time in which the
//!    policy runs (a candidate, the gate); looks "after".
//! 4. **Sabotage**: the daemon stops, every live trial's embeddings are shuffled among its
//!    samples on disk (views that no longer follow from the joints), the daemon starts
//!    again and a forced run must be rejected; the active model must stay.
//!
//! Only the script reads the simulator's truth (which object a view shows, the line of
//! sight's error); the daemon sees what a real one sees.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::experiment::{Experiment, Instruction};
use super::live::{self, LiveSettings, LookRecord, Running, SampleBase};
use super::plot;
use crate::config::Config;
use crate::service::brain::retrain::{RetrainConfig, RetrainRecord};
use crate::service::events::Event;
use crate::store::Store;

/// How a drift run is set up.
#[derive(Debug, Clone, Serialize)]
pub struct DriftSettings {
    pub quick: bool,
    pub seeds: Vec<u64>,
    /// Looks before and after learning in each phase (the basic experiment's 25
    /// instructions, in random order).
    pub looks: usize,
    /// Bootstrap trial length, seconds.
    pub trial_s: f64,
    /// Most epochs of the bootstrap and of every candidate (`None`: the daemon's default).
    pub epochs: Option<u32>,
    /// The policy under test (`[retrain]`).
    pub retrain: RetrainConfig,
    /// Most simulated seconds to wait for the policy's decision in a new room.
    pub wait_s: f64,
    /// Simulated idle seconds in the unchanged room before its forced run.
    pub unchanged_idle_s: f64,
    /// The exploration of every phase after its "before" looks, seconds.
    pub explore_s: f64,
    /// Least share of the frame the named object must cover to count as framed.
    pub min_share: f32,
    pub threads: i32,
    /// Seeds run at a time, each on a thread of its own with its own daemon (`--jobs`).
    pub jobs: usize,
}

impl DriftSettings {
    pub fn full(seeds: Vec<u64>) -> DriftSettings {
        DriftSettings {
            quick: false,
            seeds,
            looks: 25,
            trial_s: 100.0,
            epochs: None,
            retrain: RetrainConfig { idle_s: 60.0, ..RetrainConfig::default() },
            wait_s: 1800.0,
            unchanged_idle_s: 600.0,
            explore_s: 300.0,
            min_share: 0.01,
            threads: 1,
            jobs: 1,
        }
    }

    pub fn quick(seeds: Vec<u64>) -> DriftSettings {
        let mut s = DriftSettings::full(seeds);
        s.quick = true;
        s.looks = 10;
        s.trial_s = 60.0;
        s.epochs = Some(150);
        s.retrain.epochs = Some(150);
        s
    }
}

/// Looks of one phase, before or after learning.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseLooks {
    pub seed: u64,
    pub state: String,
    /// "before" or "after" (the policy's decision in between).
    pub when: String,
    /// The active model during these looks.
    pub model: String,
    pub looks: usize,
    pub framed: f64,
    pub mean_error_mm: f64,
    pub median_error_mm: f64,
}

/// A run of the policy (or a forced one) and its decision.
#[derive(Debug, Clone, Serialize)]
pub struct Decision {
    pub seed: u64,
    pub state: String,
    /// "policy", "forced" or "sabotage".
    pub kind: String,
    /// Simulated seconds since the phase began when the decision came.
    pub after_s: f64,
    /// Wall seconds the candidate took (training and gate).
    pub wall_s: f64,
    pub record: Option<RetrainRecord>,
    pub error: Option<String>,
}

/// The room sensor, sampled over time.
#[derive(Debug, Clone, Serialize)]
pub struct FitPoint {
    pub seed: u64,
    /// Simulated seconds since the seed began.
    pub t_s: f64,
    pub state: String,
    pub model: String,
    pub familiarity: Option<f64>,
    pub threshold: Option<f64>,
}

/// An event of the continual-learning path, when it came.
#[derive(Debug, Clone, Serialize)]
pub struct EventPoint {
    pub seed: u64,
    pub t_s: f64,
    pub state: String,
    pub event: String,
}

/// Per seed and state: what happened.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseSummary {
    pub seed: u64,
    pub state: String,
    /// Simulated seconds from the switch to `room.novel` (None: not noticed).
    pub novel_after_s: Option<f64>,
    pub decision: Option<String>,
    pub error_before_mm: f64,
    pub error_after_mm: f64,
    pub framed_before: f64,
    pub framed_after: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DriftReport {
    pub settings: DriftSettings,
    pub machine: super::results::Machine,
    pub phases: Vec<PhaseSummary>,
    pub looks: Vec<PhaseLooks>,
    pub decisions: Vec<Decision>,
    pub fit: Vec<FitPoint>,
    pub events: Vec<EventPoint>,
    pub checks: Vec<super::results::Check>,
    pub files: Vec<String>,
    pub wall_s: f64,
}

#[derive(Default)]
struct SeedOut {
    phases: Vec<PhaseSummary>,
    looks: Vec<PhaseLooks>,
    decisions: Vec<Decision>,
    fit: Vec<FitPoint>,
    events: Vec<EventPoint>,
}

/// The daemon's configuration for the drift run.
fn config(base: &Config, st: &DriftSettings, seed: u64, dir: &Path) -> Config {
    let mut ls = LiveSettings::quick(vec![seed]);
    ls.threads = st.threads;
    let mut cfg = live::config(base, &ls, seed, dir, &("E0".into(), "B0".into()));
    cfg.sim.bodies.retain(|k, _| k == "B0");
    cfg.sim.bootstrap_envs = vec!["E0".into(), "E1".into()];
    cfg.model.bootstrap_trial_s = st.trial_s;
    if let Some(e) = st.epochs {
        cfg.model.bootstrap_epochs = e;
    }
    cfg.retrain = st.retrain.clone();
    cfg.retrain.threads = st.threads;
    cfg
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// What the script shares with its event listener.
struct Shared {
    t0: tokio::time::Instant,
    state: Mutex<String>,
    events: Mutex<Vec<EventPoint>>,
    seed: u64,
}

impl Shared {
    fn t(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
}

fn listen(r: &Running, sh: &Arc<Shared>) -> tokio::task::JoinHandle<()> {
    let mut rx = r.core.events.subscribe();
    let sh = sh.clone();
    tokio::spawn(async move {
        loop {
            let e = match rx.recv().await {
                Ok(e) => e,
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(_) => return,
            };
            let name = match &e {
                Event::RoomNovel { familiarity, threshold, .. } => {
                    format!("room.novel (familiarity {familiarity:.3}, threshold {threshold:.3})")
                }
                Event::RetrainStarted { model, reason, .. } => format!("retrain started: {model} ({reason})"),
                Event::ModelPromoted { model, .. } => format!("promoted {model}"),
                Event::CandidateRejected { model, .. } => format!("rejected {model}"),
                Event::ModelActivated { model } => format!("activated {model}"),
                Event::ExploreStarted { seconds, .. } => format!("exploring {seconds} s"),
                Event::TrainingFailed { message, .. } => format!("training failed: {message}"),
                _ => continue,
            };
            let state = sh.state.lock().expect("state").clone();
            sh.events.lock().expect("events").push(EventPoint { seed: sh.seed, t_s: sh.t(), state, event: name });
        }
    })
}

fn fit_point(r: &Running, sh: &Shared, out: &mut SeedOut) {
    let room = r.core.room.borrow().clone();
    out.fit.push(FitPoint {
        seed: sh.seed,
        t_s: sh.t(),
        state: sh.state.lock().expect("state").clone(),
        model: r.core.brain.view().model.unwrap_or_default(),
        familiarity: room.familiarity,
        threshold: room.threshold,
    });
}

async fn looks(
    r: &Running,
    ls: &LiveSettings,
    st: &DriftSettings,
    sh: &Shared,
    out: &mut SeedOut,
    rng: &mut ChaCha8Rng,
    (state, when): (&str, &str),
) -> Result<()> {
    let exp = Experiment::basic();
    let mut order: Vec<&Instruction> = exp.instructions.iter().collect();
    order.shuffle(rng);
    order.truncate(st.looks);
    let model = r.core.brain.view().model.unwrap_or_default();
    let mut recs: Vec<LookRecord> = Vec::new();
    for (i, ins) in order.iter().enumerate() {
        recs.push(live::look(r, ls, sh.seed, 0, &format!("{state}-B0"), i + 1, ins).await?);
        fit_point(r, sh, out);
    }
    let n = recs.len();
    out.looks.push(PhaseLooks {
        seed: sh.seed,
        state: state.into(),
        when: when.into(),
        model,
        looks: n,
        framed: recs.iter().filter(|l| l.framed).count() as f64 / n.max(1) as f64,
        mean_error_mm: recs.iter().map(|l| l.error_mm.min(2000.0)).sum::<f64>() / n.max(1) as f64,
        median_error_mm: median(recs.iter().map(|l| l.error_mm).collect()),
    });
    Ok(())
}

/// Idles (the arm untouched) for up to `max_s` simulated seconds, sampling the room
/// sensor, until a decision event comes after `from_event` (the number of events before).
async fn idle_until_decision(r: &Running, sh: &Shared, out: &mut SeedOut, max_s: f64, from_event: usize) -> bool {
    let start = tokio::time::Instant::now();
    loop {
        tokio::time::sleep(Duration::from_secs(30)).await;
        fit_point(r, sh, out);
        let decided = sh.events.lock().expect("events")[from_event..]
            .iter()
            .any(|e| e.event.starts_with("promoted") || e.event.starts_with("rejected"));
        if decided && !r.core.retrain.status(&r.core).running {
            return true;
        }
        if start.elapsed().as_secs_f64() >= max_s {
            return false;
        }
    }
}

async fn forced(r: &Running, sh: &Shared, kind: &str, state: &str) -> Decision {
    let (t, wall) = (tokio::time::Instant::now(), Instant::now());
    let res = crate::service::brain::retrain::retrain(&r.core, format!("gaze eval drift: {kind}")).await;
    Decision {
        seed: sh.seed,
        state: state.into(),
        kind: kind.into(),
        after_s: t.elapsed().as_secs_f64(),
        wall_s: wall.elapsed().as_secs_f64(),
        record: res.as_ref().ok().cloned(),
        error: res.err().map(|e| e.to_string()),
    }
}

/// Shuffles every live trial's embeddings among its samples (the daemon stopped).
fn sabotage(live_dir: &Path, seed: u64) -> Result<usize> {
    let (mut store, _) = Store::open_and_repair(live_dir, None).context("opening the live store")?;
    let trials: Vec<crate::store::Trial> = store.trials().cloned().collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5AB0);
    let mut n = 0;
    for t in trials {
        let mut vs: Vec<Vec<f32>> = t.samples.iter().map(|s| s.v.clone()).collect();
        vs.shuffle(&mut rng);
        let samples: Vec<crate::store::Sample> =
            t.samples.iter().zip(vs).map(|(s, v)| crate::store::Sample { v, ..s.clone() }).collect();
        store.remove_trial(&t.name)?;
        store.create_complete_trial(&t.name, &t.labels)?;
        store.append_batch(&t.name, &samples)?;
        n += samples.len();
    }
    Ok(n)
}

async fn run_seed(
    base: &Config,
    st: &DriftSettings,
    seed: u64,
    dir: &Path,
    log: &(dyn Fn(&str) + Sync),
) -> Result<SeedOut> {
    let mut rng = ChaCha8Rng::seed_from_u64(super::run::seed_of(seed, 13, 0));
    let models = dir.join("models");
    let _ = std::fs::remove_dir_all(&models);
    let cfg = config(base, st, seed, &models);
    let mut ls = LiveSettings::quick(vec![seed]);
    ls.min_share = st.min_share;
    let mut out = SeedOut::default();
    let pb_log: Arc<Mutex<live::PbLog>> = Arc::default();
    let base_n = Arc::new(Mutex::new(SampleBase(0)));
    let sh = Arc::new(Shared {
        t0: tokio::time::Instant::now(),
        state: Mutex::new("E0".into()),
        events: Mutex::default(),
        seed,
    });
    let mut running = live::start(&cfg, pb_log.clone(), &base_n)?;
    let mut listener = listen(&running, &sh);
    log(&format!("seed {seed}: cold start in E0-B0 (bootstrap on E0-B0 and E1-B0)"));
    crate::service::brain::bootstrap::ensure_model(running.core.clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;

    // E0: trained, unchanged. Looks, an exploration (as an owner might ask for, and as
    // every phase has one), idle time in which the policy may run; if it did not, a forced
    // run. The gate must see nothing to gain.
    looks(&running, &ls, st, &sh, &mut out, &mut rng, ("E0", "before")).await?;
    let n_events = sh.events.lock().expect("events").len();
    explore(&running, st.explore_s).await?;
    let (t, wall) = (tokio::time::Instant::now(), Instant::now());
    let unprompted = idle_until_decision(&running, &sh, &mut out, st.unchanged_idle_s, n_events).await;
    let novel_e0 = sh.events.lock().expect("events")[n_events..].iter().any(|e| e.event.starts_with("room.novel"));
    log(&format!(
        "seed {seed}: E0 idle {} s: room.novel {novel_e0}, a run of the policy {unprompted}",
        st.unchanged_idle_s
    ));
    let d = if unprompted {
        Decision {
            seed,
            state: "E0".into(),
            kind: "policy".into(),
            after_s: t.elapsed().as_secs_f64(),
            wall_s: wall.elapsed().as_secs_f64(),
            record: running.core.retrain.status(&running.core).last,
            error: None,
        }
    } else {
        forced(&running, &sh, "forced", "E0").await
    };
    log(&format!("seed {seed}: E0 {} run: {}", d.kind, outcome(&d)));
    out.decisions.push(d);
    looks(&running, &ls, st, &sh, &mut out, &mut rng, ("E0", "after")).await?;
    out.phases.push(summary(&out, seed, "E0", None));

    for state in ["E2", "E3"] {
        // The room changes while nobody uses the camera (longer than `live.gap_s`).
        tokio::time::sleep(Duration::from_secs_f64(running.core.cfg.live.gap_s + 60.0)).await;
        live::set_state(&running.core, state, "B0")?;
        *sh.state.lock().expect("state") = state.into();
        let t_switch = sh.t();
        let n_events = sh.events.lock().expect("events").len();
        log(&format!("seed {seed}: the room switches to {state} (the daemon is not told)"));
        looks(&running, &ls, st, &sh, &mut out, &mut rng, (state, "before")).await?;
        explore(&running, st.explore_s).await?;
        let (t, wall) = (tokio::time::Instant::now(), Instant::now());
        let decided = idle_until_decision(&running, &sh, &mut out, st.wait_s, n_events).await;
        let evs = sh.events.lock().expect("events")[n_events..].to_vec();
        let novel = evs.iter().find(|e| e.event.starts_with("room.novel")).map(|e| e.t_s - t_switch);
        let d = Decision {
            seed,
            state: state.into(),
            kind: "policy".into(),
            after_s: t.elapsed().as_secs_f64(),
            wall_s: wall.elapsed().as_secs_f64(),
            record: if decided { running.core.retrain.status(&running.core).last } else { None },
            error: (!decided).then(|| format!("no decision within {} s of idling", st.wait_s)),
        };
        log(&format!("seed {seed}: {state}: room.novel after {novel:?} s; {}", outcome(&d)));
        out.decisions.push(d);
        looks(&running, &ls, st, &sh, &mut out, &mut rng, (state, "after")).await?;
        out.phases.push(summary(&out, seed, state, novel));
    }

    // Sabotage: the live data corrupted while the daemon was stopped.
    let active_before = running.core.brain.view().model.unwrap_or_default();
    let live_dir = crate::service::brain::live::live_dir(&running.core.cfg);
    listener.abort();
    running.stop(&base_n).await;
    let n = sabotage(&live_dir, seed)?;
    log(&format!("seed {seed}: sabotage: {n} live embeddings shuffled; restarting"));
    running = live::start(&cfg, pb_log, &base_n)?;
    listener = listen(&running, &sh);
    crate::service::brain::bootstrap::ensure_model(running.core.clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut d = forced(&running, &sh, "sabotage", "E3").await;
    let active_after = running.core.brain.view().model.unwrap_or_default();
    if active_after != active_before {
        d.error = Some(format!("the active model changed: {active_before} → {active_after}"));
    }
    log(&format!("seed {seed}: sabotaged run: {}", outcome(&d)));
    out.decisions.push(d);
    listener.abort();
    running.stop(&base_n).await;
    out.events = sh.events.lock().expect("events").clone();
    Ok(out)
}

async fn explore(r: &Running, seconds: f64) -> Result<()> {
    use crate::service::jobs::JobKind;
    let core = &r.core;
    let id = core.jobs.create(JobKind::Explore, format!("explore for {seconds} s"));
    let job = crate::service::motion::MotionJob::Explore { id, seconds, trial: None, max_targets: None };
    core.motion.submit_long(id, JobKind::Explore, seconds, job).map_err(|e| anyhow::anyhow!("explore: {e}"))?;
    loop {
        tokio::time::sleep(Duration::from_secs(1)).await;
        if core.jobs.get(id).is_none_or(|j| j.status.finished()) {
            return Ok(());
        }
    }
}

fn outcome(d: &Decision) -> String {
    match (&d.record, &d.error) {
        (Some(r), None) => format!(
            "{} after {:.0} s (wall {:.0} s): {}",
            if r.promoted { "promoted" } else { "rejected" },
            d.after_s,
            d.wall_s,
            r.decision.join("; ")
        ),
        (_, Some(e)) => format!("no decision: {e}"),
        (None, None) => "no decision".into(),
    }
}

fn summary(out: &SeedOut, seed: u64, state: &str, novel: Option<f64>) -> PhaseSummary {
    let of = |when: &str| out.looks.iter().rev().find(|l| l.seed == seed && l.state == state && l.when == when);
    let (b, a) = (of("before"), of("after"));
    let d = out.decisions.iter().rev().find(|d| d.seed == seed && d.state == state);
    PhaseSummary {
        seed,
        state: state.into(),
        novel_after_s: novel,
        decision: d.map(|d| match &d.record {
            Some(r) => format!("{} ({})", if r.promoted { "promoted" } else { "rejected" }, d.kind),
            None => format!("none ({})", d.error.clone().unwrap_or_default()),
        }),
        error_before_mm: b.map_or(f64::NAN, |l| l.mean_error_mm),
        error_after_mm: a.map_or(f64::NAN, |l| l.mean_error_mm),
        framed_before: b.map_or(f64::NAN, |l| l.framed),
        framed_after: a.map_or(f64::NAN, |l| l.framed),
    }
}

/// Runs the drift experiment for every seed and writes its report to `out`.
pub fn run(base: &Config, st: &DriftSettings, out: &Path, log: impl Fn(&str) + Sync) -> Result<DriftReport> {
    if st.seeds.is_empty() {
        bail!("no seeds to run");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    tch::set_num_threads(st.threads);
    let t0 = Instant::now();
    let one = |seed: u64| -> Result<SeedOut> {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().start_paused(true).build()?;
        rt.block_on(run_seed(base, st, seed, &out.join(format!("seed-{seed}")), &log))
    };
    let mut all = SeedOut::default();
    for o in live::each_seed(&st.seeds, st.jobs, st.threads, one)? {
        all.phases.extend(o.phases);
        all.looks.extend(o.looks);
        all.decisions.extend(o.decisions);
        all.fit.extend(o.fit);
        all.events.extend(o.events);
    }
    let mut r = DriftReport {
        settings: st.clone(),
        machine: super::results::Machine::this(),
        phases: all.phases,
        looks: all.looks,
        decisions: all.decisions,
        fit: all.fit,
        events: all.events,
        checks: vec![],
        files: vec![],
        wall_s: t0.elapsed().as_secs_f64(),
    };
    r.checks = checks(&r);
    write(&mut r, out)?;
    Ok(r)
}

/// The sanity checks (`--quick` in CI fails on them).
fn checks(r: &DriftReport) -> Vec<super::results::Check> {
    use super::results::Check;
    let mut c = Vec::new();
    let promoted = |d: &Decision| d.record.as_ref().is_some_and(|r| r.promoted);
    let e0: Vec<&Decision> = r.decisions.iter().filter(|d| d.state == "E0").collect();
    c.push(Check {
        name: "nothing is promoted in the unchanged room".into(),
        passed: !e0.is_empty() && e0.iter().all(|d| !promoted(d)),
        detail: e0
            .iter()
            .map(|d| format!("seed {} {}: {}", d.seed, d.kind, outcome(d)))
            .collect::<Vec<_>>()
            .join(" | "),
    });
    let sab: Vec<&Decision> = r.decisions.iter().filter(|d| d.kind == "sabotage").collect();
    c.push(Check {
        name: "the sabotaged candidate is rejected and the active model stays".into(),
        passed: !sab.is_empty()
            && sab.iter().all(|d| d.record.as_ref().is_some_and(|r| !r.promoted) && d.error.is_none()),
        detail: sab.iter().map(|d| format!("seed {}: {}", d.seed, outcome(d))).collect::<Vec<_>>().join(" | "),
    });
    let new: Vec<&PhaseSummary> = r.phases.iter().filter(|p| p.state != "E0").collect();
    let learnt: Vec<&&PhaseSummary> =
        new.iter().filter(|p| p.decision.as_deref().is_some_and(|d| d.starts_with("promoted"))).collect();
    c.push(Check {
        name: "a new room is learnt: a candidate promoted in at least one new state per seed".into(),
        passed: r.settings.seeds.iter().all(|s| learnt.iter().any(|p| p.seed == *s)),
        detail: new
            .iter()
            .map(|p| format!("seed {} {}: {:?}", p.seed, p.state, p.decision))
            .collect::<Vec<_>>()
            .join(" | "),
    });
    // Loose, as CI's checks are: one promotion per seed that helped. (Not every one does:
    // docs/results.md has a promotion whose looks framed nothing after it.)
    c.push(Check {
        name: "after a promotion the error in the new state drops (in at least one new state per seed)".into(),
        passed: r
            .settings
            .seeds
            .iter()
            .all(|s| learnt.iter().any(|p| p.seed == *s && p.error_after_mm < p.error_before_mm)),
        detail: learnt
            .iter()
            .map(|p| format!("seed {} {}: {:.0} → {:.0} mm", p.seed, p.state, p.error_before_mm, p.error_after_mm))
            .collect::<Vec<_>>()
            .join(" | "),
    });
    c
}

fn f(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.0}")
    } else {
        "–".into()
    }
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.0} %", 100.0 * x)
    } else {
        "–".into()
    }
}

pub fn markdown(r: &DriftReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "# gaze eval drift{}\n\nSeeds {:?}; {} looks before and after; machine: {}, {} cores; wall {:.0} s.\n\n",
        if r.settings.quick { " --quick" } else { "" },
        r.settings.seeds,
        r.settings.looks,
        r.machine.cpu,
        r.machine.cores,
        r.wall_s
    ));
    s.push_str("| seed | state | room.novel after | decision | error before → after (mm) | framed before → after |\n");
    s.push_str("|---|---|---|---|---|---|\n");
    for p in &r.phases {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} → {} | {} → {} |\n",
            p.seed,
            p.state,
            p.novel_after_s.map(|x| format!("{x:.0} s")).unwrap_or_else(|| "not noticed".into()),
            p.decision.clone().unwrap_or_else(|| "–".into()),
            f(p.error_before_mm),
            f(p.error_after_mm),
            pct(p.framed_before),
            pct(p.framed_after)
        ));
    }
    s.push_str("\n## Decisions\n\n| seed | state | kind | live ranking error active → candidate | recorded ranking error active → candidate | live squared error active → candidate | outcome |\n|---|---|---|---|---|---|---|\n");
    for d in &r.decisions {
        let (a, b, e) = match &d.record {
            Some(rec) => {
                let g = &rec.figures;
                (
                    format!("{:.3} → {:.3}", g.live_active.rank_error, g.live_candidate.rank_error),
                    format!("{:.3} → {:.3}", g.recorded_active.rank_error, g.recorded_candidate.rank_error),
                    format!("{:.4} → {:.4}", g.live_active.mse, g.live_candidate.mse),
                )
            }
            None => ("–".into(), "–".into(), "–".into()),
        };
        s.push_str(&format!("| {} | {} | {} | {a} | {b} | {e} | {} |\n", d.seed, d.state, d.kind, outcome(d)));
    }
    s.push_str("\n## Checks\n\n");
    for c in &r.checks {
        s.push_str(&format!("- {} {}: {}\n", if c.passed { "✓" } else { "✗" }, c.name, c.detail));
    }
    s
}

fn write(r: &mut DriftReport, out: &Path) -> Result<()> {
    let mut files = vec!["results.json".to_string(), "results.md".to_string()];
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for &seed in &r.settings.seeds {
        let pts: Vec<&FitPoint> = r.fit.iter().filter(|p| p.seed == seed).collect();
        series.push((
            format!("seed {seed} familiarity"),
            pts.iter().map(|p| (p.t_s / 60.0, p.familiarity.unwrap_or(f64::NAN))).collect(),
        ));
        series.push((
            format!("seed {seed} threshold"),
            pts.iter().map(|p| (p.t_s / 60.0, p.threshold.unwrap_or(f64::NAN))).collect(),
        ));
    }
    if r.fit.iter().any(|p| p.familiarity.is_some()) {
        let f = "familiarity.png";
        plot::line_chart_png(
            &out.join(f),
            "room familiarity (mean NLL of the buffer) and the active model's threshold",
            ["simulated minutes", "mean NLL"],
            &series,
        )?;
        files.push(f.into());
    }
    r.files = files;
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&*r)?)?;
    std::fs::write(out.join("results.md"), markdown(r))?;
    Ok(())
}

/// Default output folder.
pub fn default_out(quick: bool) -> PathBuf {
    PathBuf::from(if quick { "reports/drift-quick" } else { "reports/drift" })
}
