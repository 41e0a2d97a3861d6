//! `gaze eval search`: looks for objects that moved where no trained state had them, with
//! the search (`service::motion::search`) off and on — on tokio's paused clock, with the
//! daemon's own parts, as `gaze eval live` runs them.
//!
//! The script of one seed:
//! 1. A cold first start in E0-B0 whose bootstrap records the trained states E0, E1, E2
//!    (one body, B0).
//! 2. Two phases on that model, one daemon start each: the search off, then on
//!    (`spnpb.control.search.enabled`; everything else the daemon's defaults). In each,
//!    the room goes through the scene's states E4–E8 (`bootstrap = false`: one to three
//!    objects moved between or off the slots, the others where E0 has them) in a random
//!    order, unannounced; in each state, looks for every moved object (`moved_looks`
//!    phrasings of the basic experiment's each) and for `unmoved_looks` objects that did
//!    not move, mixed in a random order (the same in both phases).
//!
//! A look's `found: true` is right when the frame it left the camera at shows the named
//! object (at least `min_share` of the frame: the simulator's truth); `framed` is the
//! stricter `gaze eval live` rule (also the object nearest the line of sight). Only the
//! script reads the truth; the daemon sees what a real one sees.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::experiment::{Experiment, Instruction};
use super::live::{self, LiveSettings, PbLog, Running, SampleBase};
use crate::config::Config;
use crate::spnpb::SearchConfig;

/// How a search run is set up.
#[derive(Debug, Clone, Serialize)]
pub struct SearchSettings {
    pub quick: bool,
    pub seeds: Vec<u64>,
    /// The states with moved objects, visited in a random order per seed.
    pub states: Vec<String>,
    /// Looks per moved object per state (phrasings of the basic experiment's).
    pub moved_looks: usize,
    /// Looks for objects that did not move, per state.
    pub unmoved_looks: usize,
    /// Bootstrap trial length, seconds, and most epochs (`None`: the daemon's default).
    pub trial_s: f64,
    pub epochs: Option<u32>,
    /// The search under test (the phase "on"; "off" is the same with `enabled` false).
    pub search: SearchConfig,
    /// Least share of the frame the named object must cover to count as shown.
    pub min_share: f32,
    pub threads: i32,
    /// Seeds run at a time, each on a thread of its own with its own daemon (`--jobs`).
    pub jobs: usize,
}

impl SearchSettings {
    pub fn full(seeds: Vec<u64>) -> SearchSettings {
        SearchSettings {
            quick: false,
            seeds,
            states: ["E4", "E5", "E6", "E7", "E8"].map(String::from).to_vec(),
            moved_looks: 3,
            unmoved_looks: 3,
            trial_s: 100.0,
            epochs: None,
            search: SearchConfig::default(),
            min_share: 0.01,
            threads: 1,
            jobs: 1,
        }
    }

    pub fn quick(seeds: Vec<u64>) -> SearchSettings {
        let mut s = SearchSettings::full(seeds);
        s.quick = true;
        s.states.truncate(3);
        s.moved_looks = 1;
        s.unmoved_looks = 1;
        s.trial_s = 60.0;
        s.epochs = Some(150);
        s
    }
}

/// One look and how it went.
#[derive(Debug, Clone, Serialize)]
pub struct SearchLook {
    pub seed: u64,
    /// "off" or "on".
    pub phase: String,
    pub state: String,
    pub instruction: String,
    pub target: String,
    /// Whether the target is one of the objects this state moved.
    pub moved: bool,
    pub found: bool,
    /// The final frame shows the target (≥ `min_share`), and is framed (`gaze eval live`).
    pub shows: bool,
    pub framed: bool,
    /// Views seen (attempts and search views), of them the search's.
    pub views: usize,
    pub search_views: usize,
    /// Whether the search ran, and whether it found it.
    pub searched: bool,
    pub found_by_search: bool,
    /// Simulated seconds from submission to the final frame.
    pub seconds: f64,
    /// Views whose `found` was true but that did not show the target.
    pub wrong_views: usize,
    /// Every view in turn: whether the search's, its calibrated confidence and z, and the
    /// share of the frame the target covered (the simulator's truth).
    pub trace: Vec<ViewTrace>,
}

/// One view of a look, as `SearchLook::trace` lists it.
#[derive(Debug, Clone, Serialize)]
pub struct ViewTrace {
    pub search: bool,
    pub method: String,
    pub confidence: f64,
    pub z: f64,
    pub share: f32,
}

/// A question to the visual memory after a patrol ("the mug"), and how it went.
#[derive(Debug, Clone, Serialize)]
pub struct MemoryQuery {
    pub seed: u64,
    pub state: String,
    pub object: String,
    /// The top-1 frame shows the object (at least `min_share` of it: the simulator's truth
    /// for that frame).
    pub right: bool,
    /// The top-1 counts as having seen it (the calibration of `found`).
    pub seen: bool,
    /// What took the top-1 frame (`view`: a patrol stop; `look`, `search`), and whether it
    /// is from the patrol just run.
    pub source: Option<String>,
    pub from_last_patrol: bool,
    /// Seconds (simulated) between the top-1 frame and the question.
    pub age_s: f64,
    pub remembered: usize,
    /// The query's wall time, ms (the text's embedding not included).
    pub ms: f64,
}

/// The memory's figures: top-1 right, ages, query times.
#[derive(Debug, Clone, Serialize, Default)]
pub struct MemoryFigures {
    pub queries: usize,
    pub right: usize,
    pub right_rate: f64,
    pub from_last_patrol: usize,
    pub median_age_s: f64,
    pub median_ms: f64,
    pub max_ms: f64,
    pub most_remembered: usize,
}

impl MemoryFigures {
    fn of(q: &[MemoryQuery]) -> MemoryFigures {
        let med = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let right = q.iter().filter(|x| x.right).count();
        MemoryFigures {
            queries: q.len(),
            right,
            right_rate: if q.is_empty() { f64::NAN } else { right as f64 / q.len() as f64 },
            from_last_patrol: q.iter().filter(|x| x.from_last_patrol).count(),
            median_age_s: med(q.iter().map(|x| x.age_s).collect()),
            median_ms: med(q.iter().map(|x| x.ms).collect()),
            max_ms: q.iter().map(|x| x.ms).fold(f64::NAN, f64::max),
            most_remembered: q.iter().map(|x| x.remembered).max().unwrap_or(0),
        }
    }
}

/// Figures over a set of looks.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Figures {
    pub looks: usize,
    pub found: usize,
    pub found_rate: f64,
    /// Of the looks that said `found: true`, those whose frame shows the target.
    pub found_right: usize,
    pub precision: f64,
    /// Looks whose frame shows the target, whatever `found` said.
    pub shows: usize,
    pub searched: usize,
    pub mean_views: f64,
    pub max_views: usize,
    pub mean_s: f64,
    pub median_s: f64,
    pub max_s: f64,
    /// Views over every look that said `found` but did not show the target.
    pub wrong_views: usize,
}

impl Figures {
    fn of<'a>(looks: impl Iterator<Item = &'a SearchLook>) -> Figures {
        let l: Vec<&SearchLook> = looks.collect();
        let n = l.len();
        let share = |k: usize| if n == 0 { f64::NAN } else { k as f64 / n as f64 };
        let found = l.iter().filter(|x| x.found).count();
        let found_right = l.iter().filter(|x| x.found && x.shows).count();
        let mut secs: Vec<f64> = l.iter().map(|x| x.seconds).collect();
        secs.sort_by(f64::total_cmp);
        Figures {
            looks: n,
            found,
            found_rate: share(found),
            found_right,
            precision: if found == 0 { f64::NAN } else { found_right as f64 / found as f64 },
            shows: l.iter().filter(|x| x.shows).count(),
            searched: l.iter().filter(|x| x.searched).count(),
            mean_views: l.iter().map(|x| x.views as f64).sum::<f64>() / n.max(1) as f64,
            max_views: l.iter().map(|x| x.views).max().unwrap_or(0),
            mean_s: secs.iter().sum::<f64>() / n.max(1) as f64,
            median_s: secs.get(n / 2).copied().unwrap_or(f64::NAN),
            max_s: secs.last().copied().unwrap_or(f64::NAN),
            wrong_views: l.iter().map(|x| x.wrong_views).sum(),
        }
    }
}

/// The figures of one phase.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseFigures {
    pub phase: String,
    pub moved: Figures,
    pub unmoved: Figures,
}

#[derive(Debug, Clone, Serialize)]
pub struct SearchEvalReport {
    pub settings: SearchSettings,
    pub machine: super::results::Machine,
    pub phases: Vec<PhaseFigures>,
    /// Views of the coverage the search draws from (the default limits, B0).
    pub coverage_views: usize,
    /// Unmoved objects' looks that the attempts found in both phases: mean views and
    /// simulated seconds, off and on (the search must not change them).
    pub unmoved_found_by_attempts: [(f64, f64); 2],
    /// After each state's looks with the search on: a patrol, then the memory asked for
    /// every object the patrol showed.
    pub memory: MemoryFigures,
    pub memory_queries: Vec<MemoryQuery>,
    pub looks: Vec<SearchLook>,
    pub checks: Vec<super::results::Check>,
    pub files: Vec<String>,
    pub wall_s: f64,
}

/// The daemon's configuration: the live run's, one body, the trained states E0–E2.
fn config(base: &Config, st: &SearchSettings, seed: u64, dir: &Path, on: bool) -> Config {
    let mut ls = LiveSettings::quick(vec![seed]);
    ls.threads = st.threads;
    let mut cfg = live::config(base, &ls, seed, dir, &("E0".into(), "B0".into()));
    cfg.sim.bodies.retain(|k, _| k == "B0");
    cfg.sim.bootstrap_envs = vec!["E0".into(), "E1".into(), "E2".into()];
    cfg.model.bootstrap_trial_s = st.trial_s;
    if let Some(e) = st.epochs {
        cfg.model.bootstrap_epochs = e;
    }
    cfg.spnpb.control.search = SearchConfig { enabled: on, ..st.search.clone() };
    cfg
}

/// The objects `state` moved from where E0 has them.
fn moved_objects(cfg: &Config, state: &str) -> Result<Vec<String>> {
    let scene = crate::sim::scene::Scene::open(&cfg.sim.scene, &cfg.sim.scenes_dir)?;
    let (e0, s) = (scene.env("E0")?, scene.env(state)?);
    let names = scene.object_names();
    Ok(s.objects
        .iter()
        .filter(|a| e0.objects.iter().find(|b| b.index == a.index).is_none_or(|b| (a.center - b.center).norm() > 1.0))
        .map(|a| names[a.index].clone())
        .collect())
}

async fn look(
    r: &Running,
    st: &SearchSettings,
    seed: u64,
    phase: &str,
    state: &str,
    ins: &Instruction,
    moved: bool,
) -> Result<SearchLook> {
    let sub = crate::service::motion::submit_look(&r.core, ins.text.clone(), false)
        .await
        .map_err(|e| anyhow::anyhow!("look {:?}: {e}", ins.text))?;
    let res = sub.result.await.context("the motion worker stopped")?.map_err(|e| anyhow::anyhow!("{e}"))?;
    let target = ins.targets[0].clone();
    let frames = r.frames.lock().expect("frame log");
    let share = |v: &crate::camera::SimView| v.shares().into_iter().find(|(n, _)| *n == target).map_or(0.0, |(_, s)| s);
    let shows = |v: &crate::camera::SimView| share(v) >= st.min_share;
    let end = frames.at(res.motion.finished_s).context("no frame after the look")?;
    let mut wrong_views = 0;
    let mut trace = Vec::new();
    for a in &res.attempts {
        let v = frames.at(a.seen_at_s).context("no frame of a view")?;
        if a.seen.found && !shows(&v) {
            wrong_views += 1;
        }
        trace.push(ViewTrace {
            search: a.search,
            method: a.method.clone(),
            confidence: a.seen.confidence,
            z: a.seen.z,
            share: share(&v),
        });
    }
    let (framed, ..) = live::judge(&end, &target, st.min_share);
    let shown = shows(&end);
    let search_views = res.attempts.iter().filter(|a| a.search).count();
    Ok(SearchLook {
        seed,
        phase: phase.into(),
        state: state.into(),
        instruction: ins.text.clone(),
        target,
        moved,
        found: res.found,
        shows: shown,
        framed,
        views: res.attempts.len(),
        search_views,
        searched: res.search.is_some(),
        found_by_search: res.search.as_ref().is_some_and(|s| s.found_at.is_some()),
        seconds: res.timings.total_ms / 1e3,
        wrong_views,
        trace,
    })
}

/// The patrol's stops (those of `tests/daemon/memory_recall.rs`): the base turned all
/// round, the camera on the desk.
fn patrol_stops() -> Vec<[f64; 4]> {
    (0..16).map(|i| [-150.0 + 20.0 * f64::from(i), -15.0, -12.0, -12.0]).collect()
}

/// A patrol of [`patrol_stops`] (each a view the memory remembers, as a patrol's stops
/// are), then the memory asked for every object one of its stops showed.
async fn patrol_and_ask(r: &Running, st: &SearchSettings, seed: u64, state: &str) -> Result<Vec<MemoryQuery>> {
    let started = r.core.uptime(tokio::time::Instant::now());
    let mut shown: std::collections::BTreeSet<String> = Default::default();
    for (i, j) in patrol_stops().into_iter().enumerate() {
        let sub = crate::service::motion::submit_view(
            &r.core,
            format!("patrol stop {}", i + 1),
            crate::service::motion::ViewTarget::Joints(j),
            false,
        )
        .map_err(|e| anyhow::anyhow!("patrol stop {}: {e}", i + 1))?;
        let res = sub.result.await.context("the motion worker stopped")?.map_err(|e| anyhow::anyhow!("{e}"))?;
        let frames = r.frames.lock().expect("frame log");
        let s = frames.shares_at(res.motion.finished_s).context("no frame of a patrol stop")?;
        shown.extend(s.iter().filter(|(_, x)| *x >= st.min_share).map(|(n, _)| n.clone()));
    }
    r.core.memory.flush(r.core.timing, std::time::Duration::from_secs(30)).await;
    let now = r.core.memory.now(&r.core);
    let epoch = now - r.core.uptime(tokio::time::Instant::now());
    let mut out = Vec::new();
    for name in shown {
        let text = format!("the {name}");
        let q = r.core.vlm.embed_text(&text).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let t0 = Instant::now();
        let a = crate::service::memory::query(&r.core, &text, q, 5, 0.0).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let top = a.frames.first();
        let frames = r.frames.lock().expect("frame log");
        let right = top.is_some_and(|m| {
            frames.shares_at(m.t - epoch).is_some_and(|s| s.iter().any(|(n, x)| *n == name && *x >= st.min_share))
        });
        out.push(MemoryQuery {
            seed,
            state: state.into(),
            object: name,
            right,
            seen: top.is_some_and(|m| m.seen),
            source: top.map(|m| m.source.clone()),
            from_last_patrol: top.is_some_and(|m| m.source == "view" && m.t - epoch >= started - 1e-3),
            age_s: top.map_or(f64::NAN, |m| now - m.t),
            remembered: a.remembered,
            ms,
        });
    }
    Ok(out)
}

async fn run_seed(
    base: &Config,
    st: &SearchSettings,
    seed: u64,
    dir: &Path,
    log: &dyn Fn(&str),
) -> Result<(Vec<SearchLook>, usize, Vec<MemoryQuery>)> {
    let models = dir.join("models");
    let _ = std::fs::remove_dir_all(&models);
    let mut rng = ChaCha8Rng::seed_from_u64(super::run::seed_of(seed, 31, 0));
    let mut states = st.states.clone();
    states.shuffle(&mut rng);
    let exp = Experiment::basic();
    // The same looks, in the same order, in both phases.
    let mut script: Vec<(String, Vec<(Instruction, bool)>)> = Vec::new();
    let cfg0 = config(base, st, seed, &models, false);
    for s in &states {
        let moved = moved_objects(&cfg0, s)?;
        let mut looks: Vec<(Instruction, bool)> = Vec::new();
        for m in &moved {
            let mut of: Vec<&Instruction> = exp.instructions.iter().filter(|i| i.targets[0] == *m).collect();
            of.shuffle(&mut rng);
            looks.extend(of.into_iter().take(st.moved_looks).map(|i| (i.clone(), true)));
        }
        let mut others: Vec<&Instruction> =
            exp.instructions.iter().filter(|i| !moved.contains(&i.targets[0])).collect();
        others.shuffle(&mut rng);
        looks.extend(others.into_iter().take(st.unmoved_looks).map(|i| (i.clone(), false)));
        looks.shuffle(&mut rng);
        script.push((s.clone(), looks));
    }
    let pb_log: Arc<Mutex<PbLog>> = Arc::default();
    let base_n: Arc<Mutex<SampleBase>> = Arc::new(Mutex::new(SampleBase(0)));
    let mut out = Vec::new();
    let mut asked = Vec::new();
    let mut coverage = 0;
    for (phase, on) in [("off", false), ("on", true)] {
        let cfg = config(base, st, seed, &models, on);
        // Each phase starts with an empty visual memory: the memory's times are the wall
        // clock at the daemon's start plus its (simulated, faster) uptime, so the off
        // phase's frames would read as newer than the on phase's first ones.
        let db = crate::service::memory::memory_path(&crate::service::Settings::from(cfg.clone()));
        for suffix in ["", "-wal", "-shm"] {
            let mut f = db.clone().into_os_string();
            f.push(suffix);
            let _ = std::fs::remove_file(std::path::PathBuf::from(f));
        }
        let running = live::start(&cfg, pb_log.clone(), &base_n)?;
        live::set_state(&running.core, "E0", "B0")?;
        crate::service::brain::bootstrap::ensure_model(running.core.clone())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        coverage = crate::service::motion::search::coverage(&running.core).len();
        log(&format!("seed {seed}: search {phase}: the daemon is ready; the coverage has {coverage} views"));
        for (state, looks) in &script {
            live::set_state(&running.core, state, "B0")?;
            let first = out.len();
            for (ins, moved) in looks {
                out.push(look(&running, st, seed, phase, state, ins, *moved).await?);
            }
            let l = &out[first..];
            let moved: Vec<&SearchLook> = l.iter().filter(|x| x.moved).collect();
            log(&format!(
                "seed {seed}: search {phase}, {state}: moved objects found {}/{} (right {}), views {:.1} on average, {:.1} s",
                moved.iter().filter(|x| x.found).count(),
                moved.len(),
                moved.iter().filter(|x| x.found && x.shows).count(),
                moved.iter().map(|x| x.views as f64).sum::<f64>() / moved.len().max(1) as f64,
                moved.iter().map(|x| x.seconds).sum::<f64>() / moved.len().max(1) as f64,
            ));
            if on {
                let q = patrol_and_ask(&running, st, seed, state).await?;
                log(&format!(
                    "seed {seed}: {state}: after a patrol, the memory's top-1 showed {}/{} objects",
                    q.iter().filter(|x| x.right).count(),
                    q.len()
                ));
                asked.extend(q);
            }
        }
        running.stop(&base_n).await;
    }
    Ok((out, coverage, asked))
}

/// Runs the search experiment for every seed and writes its report to `out`.
pub fn run(base: &Config, st: &SearchSettings, out: &Path, log: impl Fn(&str) + Sync) -> Result<SearchEvalReport> {
    if st.seeds.is_empty() {
        bail!("no seeds to run");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    tch::set_num_threads(st.threads);
    let t0 = Instant::now();
    let (mut looks, mut coverage_views, mut memory_queries) = (Vec::new(), 0, Vec::new());
    type Seed = (Vec<SearchLook>, usize, Vec<MemoryQuery>);
    let one = |seed: u64| -> Result<Seed> {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().start_paused(true).build()?;
        rt.block_on(run_seed(base, st, seed, &out.join(format!("seed-{seed}")), &log))
    };
    // Seeds in turn, or `jobs` at a time; the looks in seed order.
    for (l, c, m) in super::live::each_seed(&st.seeds, st.jobs, st.threads, one)? {
        looks.extend(l);
        coverage_views = c;
        memory_queries.extend(m);
    }
    let phases: Vec<PhaseFigures> = ["off", "on"]
        .iter()
        .map(|p| PhaseFigures {
            phase: p.to_string(),
            moved: Figures::of(looks.iter().filter(|l| l.phase == *p && l.moved)),
            unmoved: Figures::of(looks.iter().filter(|l| l.phase == *p && !l.moved)),
        })
        .collect();
    // The unmoved looks the attempts found in both phases (the same script position).
    let off: Vec<&SearchLook> = looks.iter().filter(|l| l.phase == "off" && !l.moved).collect();
    let on: Vec<&SearchLook> = looks.iter().filter(|l| l.phase == "on" && !l.moved).collect();
    let both: Vec<(&SearchLook, &SearchLook)> =
        off.iter().zip(&on).filter(|(a, b)| a.found && b.found && !b.searched).map(|(a, b)| (*a, *b)).collect();
    let mean =
        |f: &dyn Fn(&(&SearchLook, &SearchLook)) -> f64| both.iter().map(f).sum::<f64>() / both.len().max(1) as f64;
    let unmoved_found_by_attempts =
        [(mean(&|x| x.0.views as f64), mean(&|x| x.0.seconds)), (mean(&|x| x.1.views as f64), mean(&|x| x.1.seconds))];
    let mut report = SearchEvalReport {
        settings: st.clone(),
        machine: super::results::Machine::this(),
        phases,
        coverage_views,
        unmoved_found_by_attempts,
        memory: MemoryFigures::of(&memory_queries),
        memory_queries,
        looks,
        checks: Vec::new(),
        files: Vec::new(),
        wall_s: t0.elapsed().as_secs_f64(),
    };
    report.checks = checks(&report);
    report.files = vec!["results.json".into(), "results.md".into()];
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&report)?)?;
    std::fs::write(out.join("results.md"), markdown(&report))?;
    Ok(report)
}

/// The targets (loose for `--quick`).
fn checks(r: &SearchEvalReport) -> Vec<super::results::Check> {
    let on = &r.phases[1].moved;
    let min_rate = if r.settings.quick { 0.5 } else { 0.95 };
    let min_memory = if r.settings.quick { 0.6 } else { 0.9 };
    // Mean views of the unmoved looks the attempts found, off against on (a quick run has
    // three such looks: one extra attempt in one phase moves the mean by 0.67).
    let max_cost = if r.settings.quick { 1.0 } else { 0.5 };
    vec![
        super::results::Check {
            name: format!("with the search on, at least {:.0} % of moved-object looks end found", min_rate * 100.0),
            passed: on.found_rate >= min_rate,
            detail: format!("{} of {} ({:.1} %)", on.found, on.looks, on.found_rate * 100.0),
        },
        super::results::Check {
            name: if r.settings.quick {
                "at most one found: true of a moved-object look with the search on is wrong (a handful of looks: \
                 the attempts' calibration errs about once in a hundred)"
                    .into()
            } else {
                "every found: true of a moved-object look with the search on is right".into()
            },
            passed: on.found_right + usize::from(r.settings.quick) >= on.found,
            detail: format!("{} of {} found looks show the object", on.found_right, on.found),
        },
        super::results::Check {
            name: format!(
                "after a patrol, the memory's top-1 frame shows the object asked for in at least {:.0} % of questions",
                min_memory * 100.0
            ),
            passed: r.memory.right_rate >= min_memory,
            detail: format!("{} of {} ({:.1} %)", r.memory.right, r.memory.queries, r.memory.right_rate * 100.0),
        },
        super::results::Check {
            name: "the unmoved objects' looks the attempts found cost the same with the search on".into(),
            passed: (r.unmoved_found_by_attempts[0].0 - r.unmoved_found_by_attempts[1].0).abs() < max_cost + 1e-9,
            detail: format!(
                "views {:.2} off, {:.2} on; {:.1} s off, {:.1} s on",
                r.unmoved_found_by_attempts[0].0,
                r.unmoved_found_by_attempts[1].0,
                r.unmoved_found_by_attempts[0].1,
                r.unmoved_found_by_attempts[1].1
            ),
        },
    ]
}

/// The report as Markdown.
pub fn markdown(r: &SearchEvalReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "# gaze eval search{}\n\nSeeds {:?}; states {:?}; {} look(s) per moved object and {} for unmoved objects per state; \
         search: at most {} views, {} s, overlap {} (a coverage of {} views).\n\n",
        if r.settings.quick { " (quick)" } else { "" },
        r.settings.seeds,
        r.settings.states,
        r.settings.moved_looks,
        r.settings.unmoved_looks,
        r.settings.search.max_views,
        r.settings.search.max_s,
        r.settings.search.overlap,
        r.coverage_views
    ));
    s.push_str("| search | objects | looks | found | found right | shows it | searched | views (mean, most) | seconds (mean, median, most) |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|\n");
    for p in &r.phases {
        for (what, f) in [("moved", &p.moved), ("unmoved", &p.unmoved)] {
            s.push_str(&format!(
                "| {} | {what} | {} | {} ({:.1} %) | {} of {} | {} | {} | {:.1}, {} | {:.1}, {:.1}, {:.1} |\n",
                p.phase,
                f.looks,
                f.found,
                f.found_rate * 100.0,
                f.found_right,
                f.found,
                f.shows,
                f.searched,
                f.mean_views,
                f.max_views,
                f.mean_s,
                f.median_s,
                f.max_s
            ));
        }
    }
    let u = &r.unmoved_found_by_attempts;
    s.push_str(&format!(
        "\nUnmoved objects' looks the attempts found in both phases: {:.2} views, {:.1} s with the search off; \
         {:.2} views, {:.1} s with it on.\n\n",
        u[0].0, u[0].1, u[1].0, u[1].1
    ));
    let m = &r.memory;
    s.push_str(&format!(
        "The visual memory, after a patrol of {} stops in each state (search on): asked for each of the {} objects \
         the patrol showed, its top-1 frame showed it in {} ({:.1} %; {} from the patrol just run); the top-1 was \
         {:.0} s old (median); a question took {:.1} ms (median), {:.1} ms at most, over at most {} frames.\n\n",
        patrol_stops().len(),
        m.queries,
        m.right,
        m.right_rate * 100.0,
        m.from_last_patrol,
        m.median_age_s,
        m.median_ms,
        m.max_ms,
        m.most_remembered
    ));
    s.push_str("## Checks\n\n");
    for c in &r.checks {
        s.push_str(&format!("- [{}] {}: {}\n", if c.passed { "x" } else { " " }, c.name, c.detail));
    }
    s.push_str(&format!("\nWall time {:.0} s.\n", r.wall_s));
    s
}

/// Default output folder.
pub fn default_out(quick: bool) -> PathBuf {
    PathBuf::from(if quick { "reports/search-quick" } else { "reports/search" })
}
