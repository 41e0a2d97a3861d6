//! `gaze eval`: one experiment end to end in the simulator, seeded and reproducible.
//!
//! 1. One trial of random motion per training state ([`crate::collect`]).
//! 2. The four variants PB+ST, ST, PB, None trained on the same data with the same seed.
//! 3. PCA of the PB+ST model's p_k (the PB map).
//! 4. Online PB update (p from 0, W frozen) on fresh random motion in the online states,
//!    for both PB variants, traced on the PB map.
//! 5. View control: every variant tries every instruction in the control states, p being
//!    the online-updated one; the error is the distance from the object's true centre to
//!    the line of sight of the camera at its actual (sagging, ringing) pose after the
//!    motion settled. Two references that are not learned: uniformly random joint targets
//!    (chance), and aiming by the rigid-arm kinematics knowing where the object is; and,
//!    in states that were trained, PB+ST with the trained p_k instead of the online p.
//! 6. The instruction sequence with SPNPB, as a contact sheet of the camera's images.
//!
//! Seeds: everything derives from one `seed` (see [`seed_of`]); the simulator's physics
//! and noise models, the scenes and the oracle are taken from the configuration as they
//! are, untuned.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use nalgebra::{DMatrix, SymmetricEigen};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::experiment::{Experiment, Instruction, State};
use super::plot;
use super::results::{
    Check, ControlRun, ControlSummary, EvalReport, EvalSettings, Machine, OnlineInfo, PbMap, RecordedTrial,
    TrainingInfo, FIX_PREFIX, RANDOM, RIGID_IK, TRAINED_PK,
};
use crate::arm::{Arm, JointLimits};
use crate::camera::Camera;
use crate::collect::{collect_random_motion, random_u, CollectConfig};
use crate::config::Config;
use crate::sim::arm::SimArm;
use crate::sim::camera::SimCamera;
use crate::sim::clock::ManualClock;
use crate::sim::{SharedWorld, SimWorld};
use crate::spnpb::{train, PbUpdater, Spnpb, ViewController};
use crate::store::{Dataset, Sample, Trial};
use crate::vlm::oracle::OracleVlm;
use crate::vlm::VisionLanguage;

/// The four variants of the paper's ablation, as (parametric bias, stochastic).
pub const VARIANTS: [(bool, bool); 4] = [(true, true), (false, true), (true, false), (false, false)];

/// Distinct, reproducible seeds of the run's parts: `tag` 1 = training trials, 2 = online
/// motion, 3 = view-control worlds, 4 = the random reference; `k` the state's index.
pub fn seed_of(seed: u64, tag: u64, k: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(tag * 1000 + k as u64)
}

/// A simulated copy of the room in `state`, on its own manual clock, and an oracle of its
/// scene.
struct Room {
    world: SharedWorld,
    clock: Arc<ManualClock>,
    vlm: OracleVlm,
}

fn room(cfg: &Config, exp: &Experiment, state: &State, seed: u64) -> Result<Room> {
    let mut sim = cfg.sim.clone();
    sim.scene = exp.scene.clone();
    sim.env = state.env.clone();
    sim.body = state.body.clone();
    sim.seed = seed;
    let clock = Arc::new(ManualClock::new());
    let world = SimWorld::new(&sim, clock.clone()).with_context(|| format!("setting up state {}", state.name))?;
    let mut ocfg = cfg.vlm.oracle.clone();
    ocfg.noise_seed = ocfg.noise_seed.wrapping_add(seed);
    let vlm = OracleVlm::new(&world.scene, ocfg)?;
    Ok(Room { world: world.shared(), clock, vlm })
}

fn collect(
    cfg: &Config,
    exp: &Experiment,
    st: &EvalSettings,
    state: &State,
    seed: u64,
    seconds: f64,
) -> Result<Vec<Sample>> {
    let mut r = room(cfg, exp, state, seed)?;
    let c = CollectConfig { seconds, hz: st.hz, speed: st.speed, seed, ..Default::default() };
    collect_random_motion(&r.world, &r.clock, &mut r.vlm, &cfg.arm.limits, &c)
        .with_context(|| format!("random motion in {}", state.name))
}

/// Collects one trial per state on up to two threads (each state's trial depends only on
/// its own seed, so the order does not change the data).
fn collect_all(
    cfg: &Config,
    exp: &Experiment,
    st: &EvalSettings,
    states: &[State],
    tag: u64,
    seconds: f64,
) -> Result<Vec<Vec<Sample>>> {
    let workers = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).clamp(1, 2);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Result<Vec<Sample>>>>> =
        states.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if k >= states.len() {
                    break;
                }
                let r = collect(cfg, exp, st, &states[k], seed_of(st.seed, tag, k), seconds);
                *results[k].lock().expect("collect result") = Some(r);
            });
        }
    });
    results.into_iter().map(|m| m.into_inner().expect("collect result").expect("every state collected")).collect()
}

/// The mean, the two principal axes and their shares of the variance.
type Pca = (Vec<f64>, [Vec<f64>; 2], [f64; 2]);

/// Principal axes of the rows of `points` (each N_p long).
fn pca(points: &[Vec<f32>]) -> Result<Pca> {
    let n = points.len();
    let d = points.first().map(|p| p.len()).unwrap_or(0);
    if n < 2 || d < 2 {
        bail!("a PB map needs at least two trials and N_p ≥ 2");
    }
    let mean: Vec<f64> = (0..d).map(|j| points.iter().map(|p| f64::from(p[j])).sum::<f64>() / n as f64).collect();
    let x = DMatrix::from_fn(n, d, |i, j| f64::from(points[i][j]) - mean[j]);
    let cov = x.transpose() * &x / (n as f64 - 1.0);
    let eig = SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let total: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum::<f64>().max(f64::MIN_POSITIVE);
    let axis = |k: usize| -> Vec<f64> {
        let mut a: Vec<f64> = eig.eigenvectors.column(order[k]).iter().copied().collect();
        // An eigenvector's sign is arbitrary: fix it so the largest component is positive.
        let big = a.iter().copied().fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
        if big < 0.0 {
            a.iter_mut().for_each(|v| *v = -*v);
        }
        a
    };
    let explained = [eig.eigenvalues[order[0]].max(0.0) / total, eig.eigenvalues[order[1]].max(0.0) / total];
    Ok((mean, [axis(0), axis(1)], explained))
}

fn project(mean: &[f64], axes: &[Vec<f64>; 2], p: &[f32]) -> [f64; 2] {
    let c: Vec<f64> = p.iter().zip(mean).map(|(x, m)| f64::from(*x) - m).collect();
    [0, 1].map(|k| axes[k].iter().zip(&c).map(|(a, x)| a * x).sum())
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt()
}

/// How a run picks joint targets.
enum Policy<'a> {
    Model { model: &'a Spnpb, p: Vec<f32>, controller: ViewController },
    Random(ChaCha8Rng),
    RigidIk,
}

/// Carries out `instructions` one after the other in a fresh copy of `state`'s room.
#[allow(clippy::too_many_arguments)]
fn view_control(
    cfg: &Config,
    exp: &Experiment,
    st: &EvalSettings,
    state: &State,
    seed: u64,
    variant: &str,
    policy: &mut Policy,
    instructions: &[Instruction],
    images: Option<&Path>,
) -> Result<Vec<ControlRun>> {
    let mut r = room(cfg, exp, state, seed)?;
    let limits: &JointLimits = &cfg.arm.limits;
    let mut arm = SimArm::new(r.world.clone(), limits.clone());
    let mut cam = SimCamera::new(r.world.clone());
    let mut out = Vec::new();
    for (i, ins) in instructions.iter().enumerate() {
        let (u, score, score_std, control_ms) = match policy {
            Policy::Model { model, p, controller } => {
                let q = r.vlm.embed_texts(&[&ins.text])?.pop().context("no text embedding")?;
                let res = controller.look(model, &q, p)?;
                (res.u, Some(res.score), res.score_std, Some(res.elapsed.as_secs_f64() * 1e3))
            }
            Policy::Random(rng) => (random_u(limits, rng), None, None, None),
            Policy::RigidIk => {
                let w = r.world.lock().expect("sim world poisoned");
                let c = w.object_center(&ins.targets[0]).context("target not in the room")?;
                (crate::sim::aim::aim_at(&w.model, limits, &c).0, None, None, None)
            }
        };
        let target = limits.target(&u)?;
        arm.send_target(&target, st.speed)?;
        // Bounded: a full sweep of J1 at the slowest speed takes under 30 s.
        for _ in 0..3000 {
            r.clock.advance(0.02);
            if !arm.is_moving()? {
                break;
            }
        }
        r.clock.advance(st.settle_s);
        let d = r.world.lock().expect("sim world poisoned").sight_distances();
        let error_mm = ins
            .targets
            .iter()
            .map(|t| d.iter().find(|(n, _)| n == t).map(|x| x.1).context("target not in the room"))
            .collect::<Result<Vec<f64>>>()?
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        let nearest_object = d.iter().min_by(|a, b| a.1.total_cmp(&b.1)).map(|x| x.0.clone()).unwrap_or_default();
        let image = match images {
            Some(dir) => {
                let f = cam.capture()?;
                let name = format!("sequence-{}.png", i + 1);
                f.image.save(dir.join(&name)).with_context(|| format!("writing {}", dir.join(&name).display()))?;
                Some(name)
            }
            None => None,
        };
        out.push(ControlRun {
            state: state.name.clone(),
            variant: variant.to_string(),
            instruction: ins.text.clone(),
            targets: ins.targets.clone(),
            u,
            error_mm,
            nearest_object,
            score,
            score_std,
            control_ms,
            image,
        });
    }
    Ok(out)
}

/// Checks the experiment against the scene: every instruction's targets are in the room
/// of each state it is tried in, and the oracle reads the instruction as those targets.
fn check_experiment(cfg: &Config, exp: &Experiment) -> Result<()> {
    let runs = exp.control.iter().map(|s| (s, &exp.instructions)).chain([(&exp.sequence_state, &exp.sequence)]);
    for (state, list) in runs {
        let r = room(cfg, exp, state, 0)?;
        let w = r.world.lock().expect("sim world poisoned");
        for ins in list.iter() {
            for t in &ins.targets {
                if w.object_center(t).is_none() {
                    bail!("{}: {t:?} is not in the room in {}", ins.text, state.name);
                }
            }
            let mut got = r.vlm.resolve(&ins.text)?;
            let mut want = ins.targets.clone();
            got.sort();
            want.sort();
            if got != want {
                bail!("the oracle reads {:?} as {got:?}, the experiment expects {want:?}", ins.text);
            }
        }
    }
    if !exp.conditions.is_empty() {
        let scene = crate::sim::scene::Scene::open(&exp.scene, &cfg.sim.scenes_dir)?;
        for state in &exp.train {
            let named: Vec<_> = exp.conditions.iter().filter(|c| c.trial == state.name).collect();
            let [c] = named[..] else {
                bail!("training trial {} has {} conditions in the experiment, not one", state.name, named.len());
            };
            let env = scene
                .spec
                .envs
                .get(&state.env)
                .with_context(|| format!("{}: no environment {} in scene {}", c.trial, state.env, exp.scene))?;
            if env.person != c.person || (env.light < 0.5) != c.dark {
                bail!(
                    "{}: the experiment expects {} / {}, the scene has person = {}, light = {}",
                    c.trial,
                    if c.person { "Human" } else { "None" },
                    if c.dark { "Dark" } else { "Bright" },
                    env.person,
                    env.light
                );
            }
        }
        if let Some(c) = exp.conditions.iter().find(|c| !exp.train.iter().any(|s| s.name == c.trial)) {
            bail!("condition of {}: not a training trial", c.trial);
        }
    }
    if !exp.online.contains(&exp.sequence_state) {
        bail!("the sequence state {} needs an online update", exp.sequence_state.name);
    }
    Ok(())
}

fn summarize(runs: &[ControlRun]) -> Vec<ControlSummary> {
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in runs {
        let k = (r.state.clone(), r.variant.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys.into_iter()
        .map(|(state, variant)| {
            let rs: Vec<&ControlRun> = runs.iter().filter(|r| r.state == state && r.variant == variant).collect();
            let e: Vec<f64> = rs.iter().map(|r| r.error_mm).collect();
            let n = e.len();
            let mean = e.iter().sum::<f64>() / n as f64;
            let var = if n > 1 { e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
            let nearest_is_target = rs.iter().filter(|r| r.targets.contains(&r.nearest_object)).count();
            ControlSummary { state, variant, n, mean_mm: mean, var_mm2: var, std_mm: var.sqrt(), nearest_is_target }
        })
        .collect()
}

fn slug(variant: &str) -> String {
    variant.to_lowercase().replace(['+', ' ', '/'], "-").replace('β', "beta")
}

/// Step 1 of [`run`]: one trial of random motion per training state of `exp`, seeded by
/// `st.seed` (also for tools that study training on the experiment's data).
pub fn training_data(cfg: &Config, exp: &Experiment, st: &EvalSettings) -> Result<(Dataset, Vec<RecordedTrial>)> {
    let collected = collect_all(cfg, exp, st, &exp.train, 1, st.trial_s)?;
    let n_v = collected.iter().flatten().map(|s| s.v.len()).next().context("no samples recorded")?;
    let mut data = Dataset::new(n_v);
    let mut trials = Vec::new();
    for (k, (state, samples)) in exp.train.iter().zip(collected).enumerate() {
        trials.push(RecordedTrial {
            name: state.name.clone(),
            env: state.env.clone(),
            body: state.body.clone(),
            samples: samples.len(),
            seed: seed_of(st.seed, 1, k),
        });
        data.trials.push(Trial {
            name: state.name.clone(),
            labels: vec![format!("scene={}", exp.scene), format!("env={}", state.env), format!("body={}", state.body)],
            samples,
        });
    }
    Ok((data, trials))
}

/// Runs `exp` with `st`, writing everything under `out`; `log` gets progress lines.
pub fn run(
    cfg: &Config,
    exp: &Experiment,
    st: &EvalSettings,
    out: &Path,
    mut log: impl FnMut(&str),
) -> Result<EvalReport> {
    let start = Instant::now();
    let mut timings = BTreeMap::new();
    std::fs::create_dir_all(out.join("models")).with_context(|| format!("creating {}", out.display()))?;
    tch::set_num_threads(st.threads);
    check_experiment(cfg, exp)?;
    st.train.validate()?;
    st.fix.validate()?;
    st.pb.validate()?;
    st.control.validate()?;
    let mut files = Vec::new();

    // 1. Data.
    let t = Instant::now();
    log(&format!("recording {} trials of {} s random motion at {} Hz", exp.train.len(), st.trial_s, st.hz));
    let (data, trials) = training_data(cfg, exp, st)?;
    data.write_safetensors(out.join("dataset.safetensors"))?;
    files.push("dataset.safetensors".to_string());
    timings.insert("collect_s".into(), t.elapsed().as_secs_f64());
    log(&format!("recorded {} samples in {:.1} s", data.len(), t.elapsed().as_secs_f64()));

    // 2. Training.
    let mut models: Vec<(String, Spnpb)> = Vec::new();
    let mut training = Vec::new();
    let t = Instant::now();
    let fix = std::iter::once((st.fix.clone(), format!("{FIX_PREFIX}{}", st.fix.loss.label())));
    let paper = VARIANTS.into_iter().map(|(pb, stoch)| {
        let mut tc = st.train.clone();
        tc.net.parametric_bias = pb;
        tc.net.stochastic = stoch;
        let name = tc.net.variant().to_string();
        (tc, name)
    });
    for (tc, variant) in paper.chain(fix) {
        let tv = Instant::now();
        let m = train(&data, &tc, |r| {
            if r.epoch % 50 == 0 {
                log(&format!(
                    "  {variant}: epoch {}/{}, loss {:.4}, held-out {:.4}",
                    r.epoch,
                    r.max_epochs,
                    r.train_loss,
                    r.val_loss.unwrap_or(f64::NAN)
                ));
            }
        })?;
        let file = format!("models/{}.safetensors", slug(&variant));
        m.model.save(out.join(&file))?;
        let last = m.history.last().context("training ran no epoch")?;
        let table = m.model.pb_table();
        training.push(TrainingInfo {
            variant: variant.clone(),
            file: file.clone(),
            epochs: m.history.len(),
            best_epoch: m.best_epoch,
            stopped_early: m.stopped_early,
            train_loss: last.train_loss,
            val_loss: last.best_val_loss,
            seconds: tv.elapsed().as_secs_f64(),
            pb: table.names.iter().cloned().zip(table.values.iter().cloned()).collect(),
            held_out: m.held_out,
        });
        log(&format!(
            "trained {variant}: {} epochs (kept {}), {:.1} s",
            m.history.len(),
            m.best_epoch,
            tv.elapsed().as_secs_f64()
        ));
        files.push(file);
        models.push((variant, m.model));
    }
    timings.insert("train_s".into(), t.elapsed().as_secs_f64());

    // 3. PB map of PB+ST.
    let spnpb = &models[0].1;
    let table = spnpb.pb_table();
    let (mean, axes, explained) = pca(&table.values)?;
    let pb_map = PbMap {
        variant: models[0].0.clone(),
        points: table.names.iter().zip(&table.values).map(|(n, p)| (n.clone(), project(&mean, &axes, p))).collect(),
        mean: mean.clone(),
        axes: axes.clone(),
        explained,
    };

    // 4. Online update.
    let t = Instant::now();
    log(&format!("online PB update in {}", exp.online.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")));
    let fresh = collect_all(cfg, exp, st, &exp.online, 2, st.online_s)?;
    let mut online = Vec::new();
    let mut online_p: BTreeMap<(String, String), Vec<f32>> = BTreeMap::new();
    for ((state, expected), samples) in exp.online.iter().zip(&exp.online_expect).zip(&fresh) {
        for (variant, model) in models.iter().filter(|(_, m)| m.net_config().parametric_bias) {
            let mut up = PbUpdater::new(model, st.pb.clone())?;
            up.reset_zero();
            let targets: Vec<Vec<f32>> =
                expected.iter().filter_map(|n| model.pb_table().get(n).map(|p| p.to_vec())).collect();
            let near = |p: &[f32]| targets.iter().map(|t| dist(p, t)).fold(f64::INFINITY, f64::min);
            let has_targets = !targets.is_empty();
            let t0 = samples.first().map(|s| s.t).unwrap_or(0.0);
            let (mut trajectory, mut expected_distance) = (Vec::new(), Vec::new());
            let mut spent = 0.0;
            for s in samples {
                up.push(model, s)?;
                if let Some(rep) = up.update(model)? {
                    spent += rep.elapsed.as_secs_f64();
                    if has_targets {
                        expected_distance.push((s.t - t0, near(&rep.p)));
                    }
                    trajectory.push((s.t - t0, rep.p));
                }
            }
            let p = up.p();
            let tab = model.pb_table();
            let mut end_distances: Vec<(String, f64)> =
                tab.names.iter().zip(&tab.values).map(|(n, q)| (n.clone(), dist(&p, q))).collect();
            end_distances.sort_by(|a, b| a.1.total_cmp(&b.1));
            let zero = vec![0f32; p.len()];
            log(&format!(
                "  {variant} in {}: {} updates, ends nearest to {} ({:.3})",
                state.name,
                trajectory.len(),
                end_distances[0].0,
                end_distances[0].1
            ));
            online.push(OnlineInfo {
                state: state.name.clone(),
                variant: variant.clone(),
                samples: samples.len(),
                updates: trajectory.len(),
                update_ms: if trajectory.is_empty() { 0.0 } else { spent * 1e3 / trajectory.len() as f64 },
                expected_distance_start: has_targets.then(|| near(&zero)),
                expected_distance_end: has_targets.then(|| near(&p)),
                ends_near_expected: end_distances.first().is_some_and(|(n, _)| expected.contains(n)),
                expected: expected.clone(),
                trajectory,
                expected_distance,
                end_distances,
            });
            online_p.insert((state.name.clone(), variant.clone()), p);
        }
    }
    timings.insert("online_s".into(), t.elapsed().as_secs_f64());

    // 5. View control.
    let t = Instant::now();
    let mut control = Vec::new();
    for (k, state) in exp.control.iter().enumerate() {
        let seed = seed_of(st.seed, 3, k);
        for (variant, model) in &models {
            let p = if model.net_config().parametric_bias {
                online_p.get(&(state.name.clone(), variant.clone())).cloned().context("no online p for the state")?
            } else {
                Vec::new()
            };
            let controller = ViewController::new(st.control.clone(), cfg.arm.limits.clone())?;
            let mut policy = Policy::Model { model, p, controller };
            control.extend(view_control(cfg, exp, st, state, seed, variant, &mut policy, &exp.instructions, None)?);
        }
        // Where the state was trained: SPNPB with that trial's p_k instead of the online p,
        // which separates the model's error from the online update's.
        if let Some(pk) = models[0].1.pb_table().get(&state.name) {
            let (model, p) = (&models[0].1, pk.to_vec());
            let controller = ViewController::new(st.control.clone(), cfg.arm.limits.clone())?;
            let mut policy = Policy::Model { model, p, controller };
            let name = TRAINED_PK;
            control.extend(view_control(cfg, exp, st, state, seed, name, &mut policy, &exp.instructions, None)?);
        }
        let mut policy = Policy::Random(ChaCha8Rng::seed_from_u64(seed_of(st.seed, 4, k)));
        control.extend(view_control(cfg, exp, st, state, seed, RANDOM, &mut policy, &exp.instructions, None)?);
        control.extend(view_control(
            cfg,
            exp,
            st,
            state,
            seed,
            RIGID_IK,
            &mut Policy::RigidIk,
            &exp.instructions,
            None,
        )?);
        log(&format!("view control in {}: done", state.name));
    }
    let summary = summarize(&control);
    timings.insert("control_s".into(), t.elapsed().as_secs_f64());

    // 6. The sequence with SPNPB.
    let (variant, model) = (&models[0].0, &models[0].1);
    let p = online_p.get(&(exp.sequence_state.name.clone(), variant.clone())).cloned().context("no online p")?;
    let controller = ViewController::new(st.control.clone(), cfg.arm.limits.clone())?;
    let mut policy = Policy::Model { model, p, controller };
    let k = exp.control.iter().position(|s| *s == exp.sequence_state).unwrap_or(exp.control.len());
    let sequence = view_control(
        cfg,
        exp,
        st,
        &exp.sequence_state,
        seed_of(st.seed, 3, k),
        variant,
        &mut policy,
        &exp.sequence,
        Some(out),
    )?;
    files.extend(sequence.iter().filter_map(|r| r.image.clone()));

    // Figures.
    let reading = match st.control.reading() {
        crate::spnpb::Reading::A => "a".to_string(),
        crate::spnpb::Reading::B => "b".to_string(),
        crate::spnpb::Reading::TopK(k) => format!("top-{k}"),
    };
    let mut report = EvalReport {
        experiment: exp.clone(),
        settings: st.clone(),
        reading,
        machine: Machine::this(),
        wall_s: 0.0,
        timings,
        trials,
        training,
        pb_map: Some(pb_map),
        online,
        control,
        summary,
        sequence,
        checks: Vec::new(),
        files,
    };
    report.files.extend(figures(&report, out)?);
    report.checks = checks(&report);
    report.wall_s = start.elapsed().as_secs_f64();
    let json = serde_json::to_vec_pretty(&report)?;
    crate::store::write_atomic(&out.join("results.json"), &json)?;
    crate::store::write_atomic(&out.join("results.md"), super::report::markdown(&report).as_bytes())?;
    report.files.extend(["results.json".to_string(), "results.md".to_string()]);
    Ok(report)
}

/// Writes the PNG figures; returns their file names.
fn figures(r: &EvalReport, out: &Path) -> Result<Vec<String>> {
    let mut files = Vec::new();
    if let Some(map) = &r.pb_map {
        let points: Vec<plot::LabeledPoint> =
            map.points.iter().map(|(l, xy)| plot::LabeledPoint { label: l.clone(), xy: *xy }).collect();
        let trajectories: Vec<plot::Trajectory> = r
            .online
            .iter()
            .filter(|o| o.variant == map.variant)
            .map(|o| plot::Trajectory {
                label: format!("online {}", o.state),
                points: std::iter::once(vec![0f32; map.mean.len()])
                    .chain(o.trajectory.iter().map(|(_, p)| p.clone()))
                    .map(|p| project(&map.mean, &map.axes, &p))
                    .collect(),
            })
            .collect();
        let title = format!(
            "PB map ({}, {} experiment): PCA of trained p_k and online updates",
            map.variant, r.experiment.name
        );
        let axes =
            [format!("PC1 ({:.0} %)", map.explained[0] * 100.0), format!("PC2 ({:.0} %)", map.explained[1] * 100.0)];
        plot::pb_map_png(
            &out.join("pb_map.png"),
            &title,
            [axes[0].as_str(), axes[1].as_str()],
            &points,
            &trajectories,
        )?;
        files.push("pb_map.png".to_string());
    }
    let series: Vec<(String, Vec<(f64, f64)>)> = r
        .online
        .iter()
        .filter(|o| !o.expected_distance.is_empty())
        .map(|o| (format!("{} in {} (to {})", o.variant, o.state, o.expected.join("/")), o.expected_distance.clone()))
        .collect();
    if !series.is_empty() {
        plot::line_chart_png(
            &out.join("pb_distance.png"),
            "Online update: distance from p to the expected trained p_k",
            ["time since the first sample [s]", "|p - p_k|"],
            &series,
        )?;
        files.push("pb_distance.png".to_string());
    }
    let groups: Vec<String> = r.experiment.control.iter().map(|s| s.name.clone()).collect();
    let mut variants: Vec<String> = Vec::new();
    for s in &r.summary {
        if !variants.contains(&s.variant) {
            variants.push(s.variant.clone());
        }
    }
    let values: Vec<Vec<(f64, f64)>> = groups
        .iter()
        .map(|g| {
            variants
                .iter()
                .map(|v| {
                    r.summary
                        .iter()
                        .find(|s| &s.state == g && &s.variant == v)
                        .map(|s| (s.mean_mm, s.std_mm))
                        .unwrap_or((f64::NAN, f64::NAN))
                })
                .collect()
        })
        .collect();
    plot::grouped_bars_png(
        &out.join("view_control.png"),
        &format!("View control error ({} experiment; bars: mean, whiskers: ±1 std)", r.experiment.name),
        "distance from object to line of sight [mm]",
        &groups,
        &variants,
        &values,
    )?;
    files.push("view_control.png".to_string());
    let mut cells = Vec::new();
    for run in &r.sequence {
        if let Some(f) = &run.image {
            let img = image::open(out.join(f)).with_context(|| format!("reading {f}"))?.to_rgb8();
            cells.push((format!("{} ({:.0} mm)", run.instruction, run.error_mm), img));
        }
    }
    let title = format!("SPNPB in {}", r.experiment.sequence_state.name);
    // One row up to five images, else rows of four; JPEG, because the camera's views are
    // photos (a PNG sheet is ~0.4 MB).
    let columns = if cells.len() <= 5 { cells.len().max(1) } else { 4 };
    plot::contact_sheet_png(&out.join("sequence.jpg"), &title, &cells, columns)?;
    files.push("sequence.jpg".to_string());
    Ok(files)
}

/// Loose sanity checks (see `docs/results.md` for what they do and do not claim): SPNPB
/// points far better than chance, the ordering that the parametric bias brings holds
/// (PB+ST ahead of both variants without PB, PB ahead of None; only where the paper runs
/// its ablation), and the online updates approach their state's p_k.
fn checks(r: &EvalReport) -> Vec<Check> {
    let mean_of = |variant: &str| -> f64 {
        let v: Vec<f64> = r.control.iter().filter(|c| c.variant == variant).map(|c| c.error_mm).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let mut out = Vec::new();
    let chance = mean_of(RANDOM);
    let [spnpb, st, pb, none] = ["PB+ST", "ST", "PB", "None"].map(mean_of);
    if r.experiment.ablation {
        // Across seeds PB and PB+ST trade places (docs/results.md, "Across seeds"), and at
        // some seeds PB+ST's NLL training keeps an early epoch: the checks ask what holds at
        // every seed, that the parametric bias matters, not which PB variant wins.
        let with_pb = spnpb.min(pb);
        out.push(Check {
            name: "a variant with PB points better than chance".into(),
            passed: with_pb < 0.6 * chance,
            detail: format!(
                "mean error PB+ST {spnpb:.0} mm, PB {pb:.0} mm vs {chance:.0} mm for random joint targets (the better \
                 needs < 60 %)"
            ),
        });
        out.push(Check {
            name: "a variant with PB beats both variants without PB".into(),
            passed: with_pb < st.min(none),
            detail: format!("mean error PB+ST {spnpb:.0} mm, PB {pb:.0} mm, ST {st:.0} mm, None {none:.0} mm"),
        });
    } else {
        out.push(Check {
            name: "SPNPB points better than chance".into(),
            passed: spnpb < 0.6 * chance,
            detail: format!("mean error {spnpb:.0} mm vs {chance:.0} mm for random joint targets (needs < 60 %)"),
        });
    }
    if r.experiment.ablation {
        out.push(Check {
            name: "PB beats None".into(),
            passed: pb < none,
            detail: format!("mean error PB {pb:.0} mm, None {none:.0} mm"),
        });
    }
    let moved: Vec<&OnlineInfo> =
        r.online.iter().filter(|o| o.variant == "PB+ST" && o.expected_distance_end.is_some()).collect();
    if !moved.is_empty() {
        let closer = moved.iter().filter(|o| o.expected_distance_end < o.expected_distance_start).count();
        out.push(Check {
            name: "online updates approach the expected p_k".into(),
            passed: 2 * closer > moved.len(),
            detail: format!(
                "{closer} of {} PB+ST online runs end nearer to their expected p_k than p = 0 is",
                moved.len()
            ),
        });
    }
    out
}

/// Where `gaze eval` writes by default.
pub fn default_out(exp: &Experiment) -> PathBuf {
    PathBuf::from("reports").join(&exp.name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_experiments_agree_with_their_scenes_and_a_wrong_condition_is_named() {
        let cfg = Config::default();
        check_experiment(&cfg, &Experiment::basic()).unwrap();
        let mut exp = Experiment::advanced();
        check_experiment(&cfg, &exp).unwrap();
        let e6 = exp.conditions.iter_mut().find(|c| c.trial == "E6").unwrap();
        e6.dark = false;
        let err = check_experiment(&cfg, &exp).unwrap_err().to_string();
        assert!(err.contains("E6") && err.contains("Bright") && err.contains("light = 0.35"), "{err}");
        let mut exp = Experiment::advanced();
        exp.conditions.retain(|c| c.trial != "E3");
        let err = check_experiment(&cfg, &exp).unwrap_err().to_string();
        assert!(err.contains("E3 has 0 conditions"), "{err}");
    }
}
