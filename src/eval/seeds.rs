//! `gaze eval basic|advanced --seeds A..B`: the experiment at each seed, then what holds
//! across them.
//!
//! Each seed runs as `gaze eval --seed N` would, into `<out>/seed-N/` (a folder whose
//! `results.json` was written with the same settings is reused instead of re-run), up to
//! `jobs` seeds at a time. The aggregate reads the seeds' `results.json` back, so it
//! depends only on the file format, and writes `<out>/results.json`, `results.md` and
//! `ablation.png`.
//!
//! Statistics: the unit of an interval is the (seed, object) pair, not the instruction —
//! the five phrasings of one object give nearly the same joints, so 25 instructions are
//! about five independent outcomes per seed. Intervals are 95 % percentile bootstraps
//! over those units (2,000 resamples, a fixed seed, so the figures are reproducible).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_json::Value;

use super::experiment::Condition;
use super::{plot, results, run, EvalSettings, Experiment};
use crate::config::Config;

/// The variants of the ablation, PB+ST first.
pub const VARIANTS: [&str; 4] = ["PB+ST", "ST", "PB", "None"];
const BOOTSTRAP: usize = 2000;

/// A mean with its 95 % interval over `n` units.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Interval {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
}

/// Mean and 95 % percentile-bootstrap interval of `units` (deterministic for equal input).
pub fn bootstrap(units: &[f64], seed: u64) -> Interval {
    let n = units.len();
    let mean = units.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return Interval { mean, lo: mean, hi: mean, n };
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> =
        (0..BOOTSTRAP).map(|_| (0..n).map(|_| units[rng.gen_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (BOOTSTRAP - 1) as f64).round() as usize).min(BOOTSTRAP - 1)];
    Interval { mean, lo: at(0.025), hi: at(0.975), n }
}

/// Spearman's rank correlation (no ties expected; ties get their mean rank).
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    fn ranks(v: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            for &k in &idx[i..=j] {
                r[k] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let n = x.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) = (rx.iter().map(|a| (a - mx).powi(2)).sum(), ry.iter().map(|b| (b - my).powi(2)).sum());
    if vx == 0.0 || vy == 0.0 {
        0.0
    } else {
        cov / (vx * vy).sqrt()
    }
}

/// Per state and variant: the mean error over every (seed, object) unit.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub state: String,
    pub variant: String,
    pub error_mm: Interval,
    /// Share of the instructions whose line of sight passed nearest a target (the eval's
    /// "framed", without the live run's share-of-frame rule).
    pub nearest_is_target: f64,
    /// Per object: its mean error over the seeds.
    pub per_object: Vec<(String, f64)>,
    /// Per seed: the mean error of that seed's run.
    pub per_seed: Vec<(u64, f64)>,
}

/// `variant` (PB+ST, or the daemon's PB+ST) against another in one state ("all" = every
/// state): the other's error minus `variant`'s, per (seed, object).
#[derive(Debug, Clone, Serialize)]
pub struct Paired {
    pub state: String,
    pub variant: String,
    pub against: String,
    pub difference_mm: Interval,
    /// Units where `variant`'s error was lower, of `difference_mm.n`.
    pub wins: usize,
    /// Seeds at which the other's mean error exceeded `variant`'s, and twice it, of `seeds`.
    pub seeds_above: usize,
    pub seeds_above_twice: usize,
    pub seeds: usize,
}

/// The PB map (PCA of PB+ST's trained p_k) of one seed, as numbers.
#[derive(Debug, Clone, Serialize)]
pub struct MapArrangement {
    pub seed: u64,
    pub explained: [f64; 2],
    /// Per principal component: Spearman's ρ of the coordinate against the environment index,
    /// within each body, averaged over the bodies (sign taken so the mean is ≥ 0; the sign of
    /// a component is arbitrary), and whether every body has |ρ| = 1 with one sign.
    pub env_rho: [f64; 2],
    pub env_ordered: [bool; 2],
    /// Per principal component: the bodies' centroids apart in units of the pooled
    /// within-body spread, and whether the bodies fall on either side of a threshold.
    pub body_separation: [f64; 2],
    pub bodies_split: [bool; 2],
}

/// The PB map of one seed read by the experiment's conditions (advanced: person × light).
#[derive(Debug, Clone, Serialize)]
pub struct ConditionArrangement {
    pub seed: u64,
    pub explained: [f64; 2],
    /// Per principal component: Human against None — the groups' centroids apart in pooled
    /// within-group standard deviations, and whether they lie on either side of a threshold.
    pub person_separation: [f64; 2],
    pub person_split: [bool; 2],
    /// The same for Bright against Dark.
    pub light_separation: [f64; 2],
    pub light_split: [bool; 2],
    /// The paper's reading: one component splits the person, the other the light.
    pub arranged: bool,
}

/// The online update of one state and variant across the seeds.
#[derive(Debug, Clone, Serialize)]
pub struct OnlineAcross {
    pub state: String,
    pub variant: String,
    /// Seeds whose update ended nearest an expected trained p_k, of `seeds`.
    pub ends_near_expected: usize,
    pub seeds: usize,
    /// Final distance to the nearest expected p_k: median, least, most.
    pub final_distance: [f64; 3],
    /// Per seed: the trial whose p_k the update ended nearest.
    pub nearest: Vec<(u64, String)>,
}

/// One seed's run as the aggregate saw it.
#[derive(Debug, Clone, Serialize)]
pub struct SeedEntry {
    pub seed: u64,
    pub folder: String,
    pub reused: bool,
    pub wall_s: f64,
    /// The sequence: framed (line of sight nearest a target) of its instructions.
    pub sequence_framed: usize,
    pub sequence_len: usize,
    /// The seed's own sanity checks that failed.
    pub failed_checks: Vec<String>,
}

/// What a multi-seed run produced (`results.json`).
#[derive(Debug, Clone, Serialize)]
pub struct MultiReport {
    pub experiment: String,
    pub quick: bool,
    /// The variants found in the seeds' reports: the paper's four, then the daemon's PB+ST
    /// (`results::FIX_PREFIX`) where the reports have it.
    pub variants: Vec<String>,
    pub seeds: Vec<SeedEntry>,
    pub machine: results::Machine,
    pub jobs: usize,
    pub wall_s: f64,
    pub cells: Vec<Cell>,
    pub paired: Vec<Paired>,
    pub maps: Vec<MapArrangement>,
    /// The map by condition, where the experiment names conditions (advanced).
    pub condition_maps: Vec<ConditionArrangement>,
    pub online: Vec<OnlineAcross>,
    /// Per stochastic variant: the calibration of σ̂ on the training trials' held-out parts,
    /// over the seeds.
    pub calibration: Vec<CalibrationAcross>,
    pub files: Vec<String>,
}

/// The share of held-out residuals within 1σ̂ and 2σ̂ of one variant, over the seeds, with
/// the held-out error of the mean beside it.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationAcross {
    pub variant: String,
    pub seeds: usize,
    /// Mean, lowest and highest over the seeds.
    pub within_1sigma: [f64; 3],
    pub within_2sigma: [f64; 3],
    /// Mean over the seeds (normalized units).
    pub mean_error: f64,
}

/// Runs `exp` at every seed (reusing finished seeds) and aggregates.
#[allow(clippy::too_many_arguments)]
pub fn run_seeds(
    cfg: &Config,
    exp: &Experiment,
    seeds: &[u64],
    quick: bool,
    threads: i32,
    jobs: usize,
    out: &Path,
    log: impl Fn(&str) + Sync,
) -> Result<MultiReport> {
    if seeds.is_empty() {
        bail!("no seeds to run");
    }
    let started = std::time::Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let settings = |seed: u64| {
        let mut st = if quick { EvalSettings::quick(cfg, seed) } else { EvalSettings::full(cfg, seed) };
        st.threads = threads;
        st
    };
    let next = AtomicUsize::new(0);
    let results: Mutex<BTreeMap<u64, Result<(Value, bool)>>> = Mutex::new(BTreeMap::new());
    let jobs = jobs.clamp(1, seeds.len());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(&seed) = seeds.get(i) else { break };
                let st = settings(seed);
                let dir = out.join(format!("seed-{seed}"));
                let r = match reusable(&dir, exp, &st) {
                    Some(v) => {
                        log(&format!("seed {seed}: reusing {}", dir.display()));
                        Ok((v, true))
                    }
                    None => {
                        log(&format!("seed {seed}: running into {}", dir.display()));
                        run::run(cfg, exp, &st, &dir, |line| log(&format!("seed {seed}: {line}")))
                            .and_then(|r| Ok((serde_json::to_value(&r)?, false)))
                    }
                };
                results.lock().unwrap_or_else(|e| e.into_inner()).insert(seed, r);
            });
        }
    });
    let mut runs = Vec::new();
    for (seed, r) in results.into_inner().unwrap_or_else(|e| e.into_inner()) {
        let (v, reused) = r.with_context(|| format!("seed {seed}"))?;
        runs.push((seed, v, reused));
    }
    let mut report = aggregate(exp, quick, &runs, jobs)?;
    report.wall_s = started.elapsed().as_secs_f64();
    report.files = write(&report, out)?;
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&report)?)?;
    std::fs::write(out.join("results.md"), markdown(&report))?;
    Ok(report)
}

/// A seed folder's results when they were written by a finished run with `st`.
fn reusable(dir: &Path, exp: &Experiment, st: &EvalSettings) -> Option<Value> {
    let v: Value = serde_json::from_slice(&std::fs::read(dir.join("results.json")).ok()?).ok()?;
    let same = v.get("settings") == serde_json::to_value(st).ok().as_ref()
        && v.pointer("/experiment/name").and_then(Value::as_str) == Some(exp.name.as_str());
    same.then_some(v)
}

fn str_of<'a>(v: &'a Value, key: &str) -> &'a str {
    v.get(key).and_then(Value::as_str).unwrap_or("")
}

fn f64_of(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

fn targets_of(v: &Value) -> Vec<String> {
    v.get("targets")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(|t| t.as_str().map(String::from)).collect())
        .unwrap_or_default()
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// (state, variant).
type Key = (String, String);
/// (seed, object): the unit of the intervals.
type Unit = (u64, String);

/// One seed's online update: (seed, ends near an expected p_k, final distance, nearest
/// trained p_k).
type OnlineEnd = (u64, bool, Option<f64>, String);

/// Aggregates the seeds' `results.json` (as values).
pub fn aggregate(exp: &Experiment, quick: bool, runs: &[(u64, Value, bool)], jobs: usize) -> Result<MultiReport> {
    // (state, variant) -> (seed, object) -> errors
    let mut errors: BTreeMap<Key, BTreeMap<Unit, Vec<f64>>> = BTreeMap::new();
    let mut nearest_hits: BTreeMap<Key, (usize, usize)> = BTreeMap::new();
    let mut seeds = Vec::new();
    let mut maps = Vec::new();
    let mut condition_maps = Vec::new();
    let mut online: BTreeMap<Key, Vec<OnlineEnd>> = BTreeMap::new();
    let mut variants: Vec<String> = VARIANTS.iter().map(|v| v.to_string()).collect();
    // variant -> per seed (within 1σ̂, within 2σ̂, error of the mean)
    let mut calib: BTreeMap<String, Vec<(f64, f64, f64)>> = BTreeMap::new();
    for (_, v, _) in runs {
        for t in v.get("training").and_then(Value::as_array).into_iter().flatten() {
            let variant = str_of(t, "variant");
            if variant.starts_with(results::FIX_PREFIX) && !variants.iter().any(|x| x == variant) {
                variants.push(variant.to_string());
            }
            let c = |k: &str| t.pointer(&format!("/held_out/calibration/{k}")).and_then(Value::as_f64);
            if let (Some(c1), Some(c2)) = (c("within_1sigma"), c("within_2sigma")) {
                let me = t.pointer("/held_out/mean_error").and_then(Value::as_f64).unwrap_or(f64::NAN);
                calib.entry(variant.to_string()).or_default().push((c1, c2, me));
            }
        }
    }
    for (seed, v, reused) in runs {
        let control = v.get("control").and_then(Value::as_array).context("results.json without control runs")?;
        for c in control {
            let variant = str_of(c, "variant");
            if !variants.iter().any(|x| x == variant) {
                continue;
            }
            let Some(e) = f64_of(c, "error_mm") else { continue };
            let key = (str_of(c, "state").to_string(), variant.to_string());
            let hit = nearest_hits.entry(key.clone()).or_default();
            hit.1 += 1;
            hit.0 += usize::from(targets_of(c).iter().any(|t| t == str_of(c, "nearest_object")));
            errors.entry(key).or_default().entry((*seed, targets_of(c).join(" + "))).or_default().push(e);
        }
        for o in v.get("online").and_then(Value::as_array).into_iter().flatten() {
            let nearest = o.pointer("/end_distances/0/0").and_then(Value::as_str).unwrap_or("").to_string();
            online.entry((str_of(o, "state").to_string(), str_of(o, "variant").to_string())).or_default().push((
                *seed,
                o.get("ends_near_expected").and_then(Value::as_bool).unwrap_or(false),
                f64_of(o, "expected_distance_end"),
                nearest,
            ));
        }
        if let Some(m) = v.get("pb_map").filter(|m| !m.is_null()) {
            if let Some(a) = map_arrangement(*seed, m) {
                maps.push(a);
            }
            if let Some(a) = condition_arrangement(*seed, m, &exp.conditions) {
                condition_maps.push(a);
            }
        }
        let seq = v.get("sequence").and_then(Value::as_array).cloned().unwrap_or_default();
        let framed = seq.iter().filter(|r| targets_of(r).iter().any(|t| t == str_of(r, "nearest_object"))).count();
        let failed_checks = v
            .get("checks")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
            .filter(|c| c.get("passed").and_then(Value::as_bool) == Some(false))
            .map(|c| str_of(c, "name").to_string())
            .collect();
        seeds.push(SeedEntry {
            seed: *seed,
            folder: format!("seed-{seed}"),
            reused: *reused,
            wall_s: f64_of(v, "wall_s").unwrap_or(f64::NAN),
            sequence_framed: framed,
            sequence_len: seq.len(),
            failed_checks,
        });
    }

    // Unit means: (state, variant) -> (seed, object) -> mean error.
    let units: BTreeMap<Key, BTreeMap<Unit, f64>> = errors
        .iter()
        .map(|(k, m)| (k.clone(), m.iter().map(|(u, e)| (u.clone(), e.iter().sum::<f64>() / e.len() as f64)).collect()))
        .collect();
    let states: Vec<String> = exp.control.iter().map(|s| s.name.clone()).collect();
    let mut cells = Vec::new();
    for (si, state) in states.iter().enumerate() {
        for (vi, variant) in variants.iter().enumerate() {
            let Some(u) = units.get(&(state.clone(), variant.to_string())) else { continue };
            let vals: Vec<f64> = u.values().copied().collect();
            let mut per_object: BTreeMap<String, Vec<f64>> = BTreeMap::new();
            let mut per_seed: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            for ((seed, obj), e) in u {
                per_object.entry(obj.clone()).or_default().push(*e);
                per_seed.entry(*seed).or_default().push(*e);
            }
            let mean = |v: &Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
            cells.push(Cell {
                state: state.clone(),
                variant: variant.to_string(),
                error_mm: bootstrap(&vals, 1000 + (si * 10 + vi) as u64),
                nearest_is_target: nearest_hits
                    .get(&(state.clone(), variant.to_string()))
                    .map(|&(k, n)| k as f64 / n.max(1) as f64)
                    .unwrap_or(f64::NAN),
                per_object: per_object.iter().map(|(o, v)| (o.clone(), mean(v))).collect(),
                per_seed: per_seed.iter().map(|(s, v)| (*s, mean(v))).collect(),
            });
        }
    }
    let mut paired = Vec::new();
    // PB+ST against the other three (the paper's claim), and the daemon's PB+ST against all
    // four.
    let pairs: Vec<(String, String)> = VARIANTS[1..]
        .iter()
        .map(|a| (VARIANTS[0].to_string(), a.to_string()))
        .chain(variants[VARIANTS.len()..].iter().flat_map(|f| VARIANTS.iter().map(move |a| (f.clone(), a.to_string()))))
        .collect();
    if exp.ablation {
        for (ai, (of, against)) in pairs.iter().enumerate() {
            let mut all = Vec::new();
            let (mut all_above, mut all_twice, mut all_seeds) = (0, 0, 0);
            for (si, state) in states.iter().enumerate() {
                let (Some(a), Some(b)) =
                    (units.get(&(state.clone(), of.clone())), units.get(&(state.clone(), against.clone())))
                else {
                    continue;
                };
                let diffs: Vec<f64> = a.iter().filter_map(|(u, ea)| b.get(u).map(|eb| eb - ea)).collect();
                let seed_mean = |m: &BTreeMap<Unit, f64>, s: u64| {
                    let v: Vec<f64> = m.iter().filter(|((x, _), _)| *x == s).map(|(_, e)| *e).collect();
                    v.iter().sum::<f64>() / v.len().max(1) as f64
                };
                let seed_list: Vec<u64> = runs.iter().map(|r| r.0).collect();
                let above = seed_list.iter().filter(|&&s| seed_mean(b, s) > seed_mean(a, s)).count();
                let twice = seed_list.iter().filter(|&&s| seed_mean(b, s) > 2.0 * seed_mean(a, s)).count();
                all_above += above;
                all_twice += twice;
                all_seeds += seed_list.len();
                paired.push(Paired {
                    state: state.clone(),
                    variant: of.clone(),
                    against: against.to_string(),
                    wins: diffs.iter().filter(|d| **d > 0.0).count(),
                    difference_mm: bootstrap(&diffs, 2000 + (ai * 10 + si) as u64),
                    seeds_above: above,
                    seeds_above_twice: twice,
                    seeds: seed_list.len(),
                });
                all.extend(diffs);
            }
            if !all.is_empty() {
                paired.push(Paired {
                    state: "all".into(),
                    variant: of.clone(),
                    against: against.to_string(),
                    wins: all.iter().filter(|d| **d > 0.0).count(),
                    difference_mm: bootstrap(&all, 3000 + ai as u64),
                    seeds_above: all_above,
                    seeds_above_twice: all_twice,
                    seeds: all_seeds,
                });
            }
        }
    }
    let online = online
        .into_iter()
        .filter(|((_, variant), _)| variant == "PB+ST" || variant == "PB" || variant.starts_with(results::FIX_PREFIX))
        .map(|((state, variant), v)| {
            let mut d: Vec<f64> = v.iter().filter_map(|x| x.2).collect();
            let lo = d.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            OnlineAcross {
                state,
                variant,
                ends_near_expected: v.iter().filter(|x| x.1).count(),
                seeds: v.len(),
                final_distance: [median(&mut d), lo, hi],
                nearest: v.iter().map(|x| (x.0, x.3.clone())).collect(),
            }
        })
        .collect();
    let calibration = calib
        .into_iter()
        .map(|(variant, v)| {
            let across = |f: fn(&(f64, f64, f64)) -> f64| {
                let x: Vec<f64> = v.iter().map(f).collect();
                let mean = x.iter().sum::<f64>() / x.len() as f64;
                [
                    mean,
                    x.iter().copied().fold(f64::INFINITY, f64::min),
                    x.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                ]
            };
            CalibrationAcross {
                seeds: v.len(),
                within_1sigma: across(|x| x.0),
                within_2sigma: across(|x| x.1),
                mean_error: across(|x| x.2)[0],
                variant,
            }
        })
        .collect();
    Ok(MultiReport {
        experiment: exp.name.clone(),
        quick,
        variants,
        calibration,
        seeds,
        machine: results::Machine::this(),
        jobs,
        wall_s: 0.0,
        cells,
        paired,
        maps,
        condition_maps,
        online,
        files: Vec::new(),
    })
}

/// The PB map's arrangement, where its trials are named "E<k>-B<l>" (the basic experiment).
fn map_arrangement(seed: u64, m: &Value) -> Option<MapArrangement> {
    let points = m.get("points")?.as_array()?;
    let mut by_body: BTreeMap<String, Vec<(f64, [f64; 2])>> = BTreeMap::new();
    for p in points {
        let name = p.get(0)?.as_str()?;
        let (e, b) = name.split_once('-')?;
        let env: f64 = e.strip_prefix('E')?.parse().ok()?;
        let xy = p.get(1)?.as_array()?;
        by_body.entry(b.to_string()).or_default().push((env, [xy.first()?.as_f64()?, xy.get(1)?.as_f64()?]));
    }
    if by_body.len() != 2 || by_body.values().any(|v| v.len() < 2) {
        return None;
    }
    let explained = m.get("explained")?.as_array()?;
    let explained = [explained.first()?.as_f64()?, explained.get(1)?.as_f64()?];
    let bodies: Vec<&Vec<(f64, [f64; 2])>> = by_body.values().collect();
    let mut env_rho = [0.0; 2];
    let mut env_ordered = [false; 2];
    let mut body_separation = [0.0; 2];
    let mut bodies_split = [false; 2];
    for a in 0..2 {
        let rhos: Vec<f64> = bodies
            .iter()
            .map(|pts| {
                let (x, y): (Vec<f64>, Vec<f64>) = pts.iter().map(|(e, xy)| (*e, xy[a])).unzip();
                spearman(&x, &y)
            })
            .collect();
        let mean = rhos.iter().sum::<f64>() / rhos.len() as f64;
        env_rho[a] = mean.abs();
        env_ordered[a] =
            rhos.iter().all(|r| (r.abs() - 1.0).abs() < 1e-9) && rhos.iter().all(|r| r.signum() == rhos[0].signum());
        let coords: Vec<Vec<f64>> = bodies.iter().map(|pts| pts.iter().map(|p| p.1[a]).collect()).collect();
        (body_separation[a], bodies_split[a]) = separation(&coords[0], &coords[1]);
    }
    Some(MapArrangement { seed, explained, env_rho, env_ordered, body_separation, bodies_split })
}

/// Two groups' centroids apart in pooled within-group standard deviations, and whether the
/// groups lie on either side of a threshold.
fn separation(a: &[f64], b: &[f64]) -> (f64, bool) {
    let centroid = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ca, cb) = (centroid(a), centroid(b));
    let ss: f64 = a.iter().map(|x| (x - ca).powi(2)).sum::<f64>() + b.iter().map(|x| (x - cb).powi(2)).sum::<f64>();
    let dof = (a.len() + b.len()).saturating_sub(2).max(1);
    let pooled = (ss / dof as f64).sqrt();
    let sep = if pooled > 0.0 { (ca - cb).abs() / pooled } else { f64::INFINITY };
    let range = |v: &[f64]| (v.iter().copied().fold(f64::MAX, f64::min), v.iter().copied().fold(f64::MIN, f64::max));
    let ((lo_a, hi_a), (lo_b, hi_b)) = (range(a), range(b));
    (sep, hi_a < lo_b || hi_b < lo_a)
}

/// The PB map's arrangement by the experiment's conditions (person, light), where it names
/// them for at least two trials of each level.
fn condition_arrangement(seed: u64, m: &Value, conditions: &[Condition]) -> Option<ConditionArrangement> {
    if conditions.is_empty() {
        return None;
    }
    let points = m.get("points")?.as_array()?;
    let mut coords: Vec<(&Condition, [f64; 2])> = Vec::new();
    for p in points {
        let name = p.get(0)?.as_str()?;
        let Some(c) = conditions.iter().find(|c| c.trial == name) else { continue };
        let xy = p.get(1)?.as_array()?;
        coords.push((c, [xy.first()?.as_f64()?, xy.get(1)?.as_f64()?]));
    }
    let explained = m.get("explained")?.as_array()?;
    let explained = [explained.first()?.as_f64()?, explained.get(1)?.as_f64()?];
    let factor = |level: &dyn Fn(&Condition) -> bool| -> Option<([f64; 2], [bool; 2])> {
        let (yes, no): (Vec<_>, Vec<_>) = coords.iter().partition(|(c, _)| level(c));
        if yes.len() < 2 || no.len() < 2 {
            return None;
        }
        let mut sep = [0.0; 2];
        let mut split = [false; 2];
        for a in 0..2 {
            let pick = |v: &[&(&Condition, [f64; 2])]| v.iter().map(|x| x.1[a]).collect::<Vec<f64>>();
            (sep[a], split[a]) = separation(&pick(&yes), &pick(&no));
        }
        Some((sep, split))
    };
    let (person_separation, person_split) = factor(&|c| c.person)?;
    let (light_separation, light_split) = factor(&|c| c.dark)?;
    let arranged = (person_split[0] && light_split[1]) || (person_split[1] && light_split[0]);
    Some(ConditionArrangement {
        seed,
        explained,
        person_separation,
        person_split,
        light_separation,
        light_split,
        arranged,
    })
}

fn write(r: &MultiReport, out: &Path) -> Result<Vec<String>> {
    let states: Vec<String> = {
        let mut s: Vec<String> = r.cells.iter().map(|c| c.state.clone()).collect();
        s.dedup();
        s
    };
    let series: Vec<String> = r.variants.clone();
    let bars: Vec<Vec<plot::IntervalBar>> = states
        .iter()
        .map(|st| {
            r.variants
                .iter()
                .map(|v| match r.cells.iter().find(|c| &c.state == st && &c.variant == v) {
                    Some(c) => plot::IntervalBar {
                        mean: c.error_mm.mean,
                        lo: c.error_mm.lo,
                        hi: c.error_mm.hi,
                        dots: c.per_seed.iter().map(|x| x.1).collect(),
                    },
                    None => plot::IntervalBar { mean: f64::NAN, lo: f64::NAN, hi: f64::NAN, dots: Vec::new() },
                })
                .collect()
        })
        .collect();
    let title = format!(
        "{}: error per variant, {} seeds (95 % interval over seed × object; dots: seeds)",
        r.experiment,
        r.seeds.len()
    );
    plot::interval_bars_png(&out.join("ablation.png"), &title, "error, mm", &states, &series, &bars)?;
    Ok(vec!["results.json".into(), "results.md".into(), "ablation.png".into()])
}

fn iv(i: &Interval) -> String {
    format!("{:.0} [{:.0}, {:.0}]", i.mean, i.lo, i.hi)
}

/// `results.md` of a multi-seed run.
pub fn markdown(r: &MultiReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let seeds: Vec<u64> = r.seeds.iter().map(|x| x.seed).collect();
    let _ = writeln!(
        s,
        "# gaze eval {}{} over {} seeds\n\nSeeds {}; each seed's own report is in `seed-N/`. Intervals: 95 % bootstrap \
         over (seed, object) units. Machine: {} ({} cores), {} seed(s) at a time; wall time {:.0} s.\n",
        r.experiment,
        if r.quick { " --quick" } else { "" },
        seeds.len(),
        seed_span(&seeds),
        r.machine.cpu,
        r.machine.cores,
        r.jobs,
        r.wall_s
    );
    let _ = writeln!(s, "## Error per state and variant, mm\n");
    let mut states: Vec<String> = r.cells.iter().map(|c| c.state.clone()).collect();
    states.dedup();
    variant_table(&mut s, r, &states, |c| iv(&c.error_mm));
    let _ = writeln!(s, "\nLine of sight nearest a target (every instruction of every seed):\n");
    variant_table(&mut s, r, &states, |c| format!("{:.1} %", 100.0 * c.nearest_is_target));
    let _ = writeln!(s, "\n### Per object (mean over seeds), mm\n");
    for st in &states {
        let objects: Vec<String> = r
            .cells
            .iter()
            .find(|c| &c.state == st)
            .map(|c| c.per_object.iter().map(|o| o.0.clone()).collect())
            .unwrap_or_default();
        let _ = writeln!(s, "| {st} | {} |\n|---|{}", r.variants.join(" | "), "---|".repeat(r.variants.len()));
        for o in &objects {
            let row: Vec<String> = r
                .variants
                .iter()
                .map(|v| {
                    r.cells
                        .iter()
                        .find(|c| &c.state == st && &c.variant == v)
                        .and_then(|c| c.per_object.iter().find(|x| &x.0 == o))
                        .map(|x| format!("{:.0}", x.1))
                        .unwrap_or_default()
                })
                .collect();
            let _ = writeln!(s, "| {o} | {} |", row.join(" | "));
        }
        let _ = writeln!(s);
    }
    if !r.paired.is_empty() {
        let _ = writeln!(
            s,
            "## Paired comparisons\n\nDifference = the other's error − the variant's (positive: the variant better), \
             per (seed, object); wins = units where the variant was better; seeds above = seeds whose mean error \
             exceeded the variant's (and twice it).\n"
        );
        let _ = writeln!(
            s,
            "| state | variant | against | difference, mm [95 %] | wins | seeds above | seeds above twice |\n\
             |---|---|---|---|---|---|---|"
        );
        for p in &r.paired {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {}/{} | {}/{} | {}/{} |",
                p.state,
                p.variant,
                p.against,
                iv(&p.difference_mm),
                p.wins,
                p.difference_mm.n,
                p.seeds_above,
                p.seeds,
                p.seeds_above_twice,
                p.seeds
            );
        }
        let _ = writeln!(s);
    }
    if !r.calibration.is_empty() {
        let _ = writeln!(
            s,
            "## Calibration of σ̂ (training trials' held-out parts)\n\nShare of held-out residuals within 1σ̂ and 2σ̂ over \
             every sample and sensor dimension (a Gaussian: 68.3 % / 95.4 %): mean over the seeds [lowest, highest]; \
             the held-out error of the mean in normalized units.\n\n| variant | seeds | within 1σ̂ | within 2σ̂ | error \
             of the mean |\n|---|---|---|---|---|"
        );
        for c in &r.calibration {
            let pc = |x: [f64; 3]| format!("{:.1} % [{:.1}, {:.1}]", 100.0 * x[0], 100.0 * x[1], 100.0 * x[2]);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {:.4} |",
                c.variant,
                c.seeds,
                pc(c.within_1sigma),
                pc(c.within_2sigma),
                c.mean_error
            );
        }
        let _ = writeln!(s);
    }
    if !r.maps.is_empty() {
        let mark = |b: bool| if b { " ✓" } else { "" };
        let rows = r.maps.iter().map(|m| {
            let cells = [
                format!("{:.2}{}", m.env_rho[0], mark(m.env_ordered[0])),
                format!("{:.2}{}", m.env_rho[1], mark(m.env_ordered[1])),
                format!("{:.1}{}", m.body_separation[0], mark(m.bodies_split[0])),
                format!("{:.1}{}", m.body_separation[1], mark(m.bodies_split[1])),
            ];
            (m.seed, m.explained, cells, m.env_ordered[0] && m.bodies_split[1])
        });
        map_table(
            &mut s,
            "## The PB map (PCA of PB+ST's p_k)\n\nρ: Spearman's rank correlation of the component with the environment \
             index within each body (mean over bodies; \"ordered\" = |ρ| = 1 in every body, one sign). Separation: \
             the bodies' centroids apart, in pooled within-body standard deviations; \"split\" = the bodies lie on \
             either side of a threshold.",
            ["ρ env, PC1", "ρ env, PC2", "separation PC1", "separation PC2"],
            "PC1 orders the environments, PC2 splits the bodies",
            rows,
        );
    }
    if !r.condition_maps.is_empty() {
        let mark = |b: bool| if b { " ✓" } else { "" };
        let rows = r.condition_maps.iter().map(|m| {
            let cells = [
                format!("{:.1}{}", m.person_separation[0], mark(m.person_split[0])),
                format!("{:.1}{}", m.person_separation[1], mark(m.person_split[1])),
                format!("{:.1}{}", m.light_separation[0], mark(m.light_split[0])),
                format!("{:.1}{}", m.light_separation[1], mark(m.light_split[1])),
            ];
            (m.seed, m.explained, cells, m.arranged)
        });
        map_table(
            &mut s,
            "## The PB map by condition (PCA of PB+ST's p_k)\n\nSeparation: the groups' centroids apart along the \
             component, in pooled within-group standard deviations (Human against None; Bright against Dark); \
             ✓ = the groups lie on either side of a threshold.",
            ["person, PC1", "person, PC2", "light, PC1", "light, PC2"],
            "One component splits the person, the other the light",
            rows,
        );
    }
    let _ = writeln!(
        s,
        "## Online update\n\n| state | variant | ends nearest an expected p_k | final distance: median [least, most] | nearest p_k per seed |\n|---|---|---|---|---|"
    );
    for o in &r.online {
        let nearest: Vec<String> = o.nearest.iter().map(|(sd, n)| format!("{sd}: {n}")).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {}/{} | {:.3} [{:.3}, {:.3}] | {} |",
            o.state,
            o.variant,
            o.ends_near_expected,
            o.seeds,
            o.final_distance[0],
            o.final_distance[1],
            o.final_distance[2],
            nearest.join(", ")
        );
    }
    let _ = writeln!(s, "\n## Per seed\n\n| seed | wall time | sequence framed | failed checks |\n|---|---|---|---|");
    for x in &r.seeds {
        let _ = writeln!(
            s,
            "| {} | {:.0} s{} | {}/{} | {} |",
            x.seed,
            x.wall_s,
            if x.reused { " (reused)" } else { "" },
            x.sequence_framed,
            x.sequence_len,
            if x.failed_checks.is_empty() { "–".to_string() } else { x.failed_checks.join("; ") }
        );
    }
    s
}

/// One PB-map table: per seed the explained variance, four figures and whether `claim`
/// holds, then how many seeds it holds at.
fn map_table(
    s: &mut String,
    intro: &str,
    columns: [&str; 4],
    claim: &str,
    rows: impl Iterator<Item = (u64, [f64; 2], [String; 4], bool)>,
) {
    use std::fmt::Write;
    let _ = writeln!(s, "{intro}\n");
    let _ = writeln!(
        s,
        "| seed | explained PC1 / PC2 | {} | {claim} |\n|---|---|---|---|---|---|---|",
        columns.join(" | ")
    );
    let (mut holds, mut n) = (0, 0);
    for (seed, explained, cells, yes) in rows {
        let _ = writeln!(
            s,
            "| {seed} | {:.0} % / {:.0} % | {} | {} |",
            100.0 * explained[0],
            100.0 * explained[1],
            cells.join(" | "),
            if yes { "yes" } else { "no" }
        );
        holds += usize::from(yes);
        n += 1;
    }
    let _ = writeln!(s, "\n\"{claim}\" holds at {holds} of {n} seeds.\n");
}

/// A table of one figure per state (rows) and variant (columns).
fn variant_table(s: &mut String, r: &MultiReport, states: &[String], figure: impl Fn(&Cell) -> String) {
    use std::fmt::Write;
    let _ = writeln!(s, "| state | {} |\n|---|{}", r.variants.join(" | "), "---|".repeat(r.variants.len()));
    for st in states {
        let row: Vec<String> = r
            .variants
            .iter()
            .map(|v| r.cells.iter().find(|c| &c.state == st && &c.variant == v).map(&figure).unwrap_or_default())
            .collect();
        let _ = writeln!(s, "| {st} | {} |", row.join(" | "));
    }
}

fn seed_span(seeds: &[u64]) -> String {
    match (seeds.first(), seeds.last()) {
        (Some(a), Some(b)) if seeds.len() > 2 && seeds.windows(2).all(|w| w[1] == w[0] + 1) => format!("{a}–{b}"),
        _ => seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
    }
}

/// Where a multi-seed run writes by default: reports/<experiment>-seeds[-quick].
pub fn default_out(exp: &Experiment, quick: bool) -> PathBuf {
    PathBuf::from("reports").join(format!("{}-seeds{}", exp.name, if quick { "-quick" } else { "" }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bootstrap_brackets_the_mean_and_is_reproducible() {
        let v: Vec<f64> = (0..20).map(|i| i as f64).collect();
        let a = bootstrap(&v, 1);
        assert_eq!(a.mean, 9.5);
        assert!(a.lo < 9.5 && a.hi > 9.5 && a.lo > 5.0 && a.hi < 14.0, "{a:?}");
        let b = bootstrap(&v, 1);
        assert_eq!((a.lo, a.hi), (b.lo, b.hi));
        let one = bootstrap(&[3.0], 1);
        assert_eq!((one.lo, one.hi, one.n), (3.0, 3.0, 1));
    }

    #[test]
    fn spearman_of_orders() {
        assert!((spearman(&[0.0, 1.0, 2.0], &[0.1, 0.5, 3.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[0.0, 1.0, 2.0], &[3.0, 0.5, 0.1]) + 1.0).abs() < 1e-12);
        assert!((spearman(&[0.0, 1.0, 2.0], &[0.5, 0.1, 3.0]) - 0.5).abs() < 1e-12);
    }

    fn point(name: &str, x: f64, y: f64) -> Value {
        serde_json::json!([name, [x, y]])
    }

    #[test]
    fn the_map_arrangement_reads_order_and_split() {
        // PC1 orders E0 < E1 < E2 in both bodies; PC2 puts B0 above B1.
        let m = serde_json::json!({
            "explained": [0.7, 0.2],
            "points": [point("E0-B0", -1.0, 1.0), point("E1-B0", 0.0, 1.2), point("E2-B0", 1.0, 0.9),
                       point("E0-B1", -0.9, -1.0), point("E1-B1", 0.1, -1.1), point("E2-B1", 1.2, -0.8)]
        });
        let a = map_arrangement(0, &m).unwrap();
        assert!(a.env_ordered[0] && !a.env_ordered[1], "{a:?}");
        assert!(a.bodies_split[1] && !a.bodies_split[0], "{a:?}");
        assert!(a.body_separation[1] > 5.0 && a.body_separation[0] < 1.0, "{a:?}");
        // Opposite orders in the two bodies are not an ordering.
        let m = serde_json::json!({
            "explained": [0.7, 0.2],
            "points": [point("E0-B0", -1.0, 1.0), point("E1-B0", 0.0, 1.2), point("E2-B0", 1.0, 0.9),
                       point("E0-B1", 1.0, -1.0), point("E1-B1", 0.1, -1.1), point("E2-B1", -1.2, -0.8)]
        });
        let a = map_arrangement(0, &m).unwrap();
        assert!(!a.env_ordered[0] && a.env_rho[0] < 1e-9, "{a:?}");
    }

    #[test]
    fn the_condition_arrangement_reads_which_component_splits_what() {
        let conds: Vec<Condition> =
            [("E0", true, false), ("E1", false, false), ("E2", true, true), ("E3", false, true)]
                .map(|(t, person, dark)| Condition { trial: t.into(), person, dark })
                .into();
        let map = |pts: &[(&str, f64, f64)]| {
            serde_json::json!({
                "explained": [0.6, 0.4],
                "points": pts.iter().map(|(n, x, y)| point(n, *x, *y)).collect::<Vec<_>>(),
            })
        };
        // PC1 splits the person (Human left), PC2 the light (Dark below).
        let m = map(&[("E0", -1.0, 0.5), ("E1", 1.0, 0.6), ("E2", -0.9, -0.5), ("E3", 1.1, -0.4)]);
        let a = condition_arrangement(3, &m, &conds).unwrap();
        assert_eq!((a.person_split, a.light_split, a.arranged), ([true, false], [false, true], true));
        assert!(a.person_separation[0] > 5.0 && a.light_separation[1] > 5.0);
        // Both along PC1 (light mixed into the person's axis): not the paper's arrangement.
        let m = map(&[("E0", -1.0, 0.1), ("E1", 1.0, -0.1), ("E2", -2.0, 0.0), ("E3", 2.0, 0.05)]);
        let a = condition_arrangement(3, &m, &conds).unwrap();
        assert!(a.person_split[0] && !a.light_split[1] && !a.arranged);
        // No conditions named (basic), or too few trials of a level: nothing to read.
        assert!(condition_arrangement(3, &m, &[]).is_none());
        assert!(condition_arrangement(3, &m, &conds[..3]).is_none());
    }

    fn run_value(seed: u64, errors: &[(&str, &str, &str, f64)]) -> Value {
        let control: Vec<Value> = errors
            .iter()
            .map(|(state, variant, object, e)| {
                serde_json::json!({"state": state, "variant": variant, "targets": [object], "error_mm": e,
                                   "nearest_object": object, "instruction": format!("Find the {object}.")})
            })
            .collect();
        serde_json::json!({"control": control, "online": [], "pb_map": null, "sequence": [],
                           "checks": [{"name": "x", "passed": seed != 1, "detail": ""}], "wall_s": 1.0})
    }

    #[test]
    fn paired_comparisons_count_units_and_seeds() {
        let exp = Experiment::basic();
        let runs: Vec<(u64, Value, bool)> = (0..2)
            .map(|seed| {
                let mut e = Vec::new();
                for (k, o) in ["mug", "clock"].iter().enumerate() {
                    // Two phrasings per object: one unit each.
                    for _ in 0..2 {
                        e.push(("E0-B1", "PB+ST", *o, 10.0 + k as f64));
                        e.push(("E0-B1", "ST", *o, if seed == 0 { 30.0 } else { 5.0 }));
                        e.push(("E0-B1", "PB", *o, 12.0));
                        e.push(("E0-B1", "None", *o, 50.0));
                    }
                }
                (seed, run_value(seed, &e), false)
            })
            .collect();
        let r = aggregate(&exp, true, &runs, 1).unwrap();
        let pbst = r.cells.iter().find(|c| c.variant == "PB+ST").unwrap();
        assert_eq!(pbst.error_mm.n, 4);
        assert_eq!(pbst.error_mm.mean, 10.5);
        let st = r.paired.iter().find(|p| p.state == "E0-B1" && p.against == "ST").unwrap();
        assert_eq!((st.wins, st.difference_mm.n, st.seeds_above, st.seeds_above_twice), (2, 4, 1, 1));
        let none = r.paired.iter().find(|p| p.state == "all" && p.against == "None").unwrap();
        assert_eq!((none.wins, none.seeds_above_twice, none.seeds), (4, 2, 2));
        assert_eq!(r.seeds[1].failed_checks, ["x"]);
        assert!(markdown(&r).contains("| E0-B1 | PB+ST | ST |"));
        assert_eq!(r.variants, VARIANTS, "no fifth variant in these reports");
    }

    /// The daemon's PB+ST (a fifth variant in newer reports) is compared with all four, and
    /// the stochastic variants' calibration is gathered over the seeds.
    #[test]
    fn the_daemons_pbst_is_paired_with_every_paper_variant() {
        let exp = Experiment::basic();
        let fix = format!("{}faithful", results::FIX_PREFIX);
        let runs: Vec<(u64, Value, bool)> = (0..2)
            .map(|seed| {
                let mut e = Vec::new();
                for o in ["mug", "clock"] {
                    e.push(("E0-B1", "PB+ST", o, 40.0));
                    e.push(("E0-B1", "ST", o, 90.0));
                    e.push(("E0-B1", "PB", o, 20.0 + seed as f64));
                    e.push(("E0-B1", "None", o, 95.0));
                    e.push(("E0-B1", fix.as_str(), o, 21.0));
                    e.push(("E0-B1", results::TRAINED_PK, o, 1.0));
                }
                let mut v = run_value(seed, &e);
                let cal = |c1: f64| serde_json::json!({"calibration": {"within_1sigma": c1, "within_2sigma": 0.95, "n": 10}, "mean_error": 0.5});
                v["training"] = serde_json::json!([
                    {"variant": "PB+ST", "held_out": cal(0.60 + 0.02 * seed as f64)},
                    {"variant": "PB", "held_out": {"mean_error": 0.4, "nll": null, "calibration": null}},
                    {"variant": fix, "held_out": cal(0.70)},
                ]);
                (seed, v, false)
            })
            .collect();
        let r = aggregate(&exp, true, &runs, 1).unwrap();
        assert_eq!(r.variants.last(), Some(&fix));
        assert!(!r.variants.iter().any(|v| v == results::TRAINED_PK));
        let against: Vec<&str> =
            r.paired.iter().filter(|p| p.variant == fix && p.state == "all").map(|p| p.against.as_str()).collect();
        assert_eq!(against, VARIANTS);
        let pb = r.paired.iter().find(|p| p.variant == fix && p.state == "all" && p.against == "PB").unwrap();
        // PB 20 and 21 against 21: the fix is 0.5 mm worse on average, better at no unit.
        assert_eq!((pb.difference_mm.mean, pb.wins, pb.seeds_above), (-0.5, 0, 0));
        let st = r.paired.iter().find(|p| p.variant == fix && p.state == "all" && p.against == "ST").unwrap();
        assert_eq!(st.seeds_above_twice, 2);
        let c = r.calibration.iter().find(|c| c.variant == "PB+ST").unwrap();
        assert_eq!(c.seeds, 2);
        assert!((c.within_1sigma[0] - 0.61).abs() < 1e-9 && c.within_1sigma[1] == 0.60 && c.within_1sigma[2] == 0.62);
        assert!(r.calibration.iter().all(|c| c.variant != "PB"), "no σ̂ without ST");
        let md = markdown(&r);
        assert!(md.contains(&format!("| all | {fix} | PB |")) && md.contains("## Calibration of σ̂"), "{md}");
    }
}
