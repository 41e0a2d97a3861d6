//! The first start: make sure a model is active. Activate the configured one, else the
//! one last made active (`activations.json`), else the newest known one, else (with
//! `model.train_on_start`) record trials and train one: in the simulator one trial per
//! environment × body state of the scene (its `bootstrap` ones), as the paper's basic
//! experiment does; with real hardware, one trial in whatever condition the room is in.
//! Progress goes to the log, the job table and the WebSocket like any trial or training.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::service::brain::{BrainError, TrainRequest, TrialSpec};
use crate::service::events::Event;
use crate::service::jobs::{JobKind, JobStatus};
use crate::service::motion::MotionJob;
use crate::service::{Core, ServiceError};

/// How far the first start is, for the answer `/look` gives meanwhile; and whether the
/// start-up's [`ensure_model`] has ended (a model active, or none to be had).
#[derive(Debug, Default)]
pub struct FirstStart(Mutex<Option<Progress>>, Settled);

#[derive(Debug, Default)]
struct Settled {
    done: std::sync::atomic::AtomicBool,
    notify: tokio::sync::Notify,
}

#[derive(Debug, Clone)]
struct Progress {
    trials: usize,
    done: usize,
    trial_s: f64,
    /// Trials recorded in a simulated copy of the room, faster than real time.
    fast: bool,
    started: Instant,
    trial_started: Instant,
    epochs: u32,
    epoch: u32,
    training_started: Option<Instant>,
}

impl FirstStart {
    fn update(&self, f: impl FnOnce(&mut Progress)) {
        if let Some(p) = self.0.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            f(p);
        }
    }

    /// Whether [`ensure_model`] has ended, however it ended.
    pub fn settled(&self) -> bool {
        self.1.done.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Resolves once [`ensure_model`] has ended.
    pub async fn wait_settled(&self) {
        loop {
            let n = self.1.notify.notified();
            if self.settled() {
                return;
            }
            n.await;
        }
    }

    fn settle(&self) {
        self.1.done.store(true, std::sync::atomic::Ordering::SeqCst);
        self.1.notify.notify_waiters();
    }

    /// Whether the first start's recording or training is running.
    pub fn running(&self) -> bool {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).is_some()
    }

    /// What `/look` says while there is no model: how far the first start is and about
    /// when it should be done, or the plain "train one" when none is running.
    pub fn no_model_error(&self) -> BrainError {
        let Some(p) = self.0.lock().unwrap_or_else(|e| e.into_inner()).clone() else { return BrainError::NoModel };
        let s = |x: f64| format!("{:.0} s", x.max(1.0));
        let msg = match p.training_started {
            None => {
                let per_trial = if p.fast {
                    (p.done > 0).then(|| (p.trial_started - p.started).as_secs_f64() / p.done as f64)
                } else {
                    Some(p.trial_s)
                };
                let left = per_trial.map(|t| {
                    (p.trials - p.done) as f64 * t - if p.fast { 0.0 } else { p.trial_started.elapsed().as_secs_f64() }
                });
                format!(
                    "no model yet: the first start is recording trial {} of {}{}, then trains a model (up to {} \
                     epochs){}; /look works once it is done",
                    (p.done + 1).min(p.trials),
                    p.trials,
                    if p.fast { " in a simulated copy of the room" } else { " (the arm moves at random)" },
                    p.epochs,
                    left.map(|l| format!("; the recording should be done in about {}", s(l))).unwrap_or_default()
                )
            }
            Some(t) => {
                let left = (p.epoch > 0).then(|| {
                    t.elapsed().as_secs_f64() / f64::from(p.epoch) * f64::from(p.epochs - p.epoch.min(p.epochs))
                });
                format!(
                    "no model yet: the first start is training it, epoch {} of at most {}{}; /look works once it is done",
                    p.epoch,
                    p.epochs,
                    left.map(|l| format!(", done in at most about {} (early stopping usually ends it sooner)", s(l)))
                        .unwrap_or_default()
                )
            }
        };
        BrainError::NotReady(msg)
    }
}

/// Clears the first start's progress when the bootstrap ends, however it ends.
struct Running(Arc<Core>);

impl Drop for Running {
    fn drop(&mut self) {
        *self.0.first_start.0.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

/// Waits for a job to end; its error becomes the result's.
async fn wait_job(core: &Core, id: u64) -> Result<(), ServiceError> {
    let mut shutdown = core.shutdown.clone();
    loop {
        if *shutdown.borrow() {
            return Err(ServiceError::ShuttingDown);
        }
        match core.jobs.get(id) {
            Some(j) if j.status == JobStatus::Done => return Ok(()),
            Some(j) if j.status.finished() => {
                return Err(ServiceError::Internal(j.error.map(|e| e.message).unwrap_or_else(|| j.detail.clone())))
            }
            None => return Err(ServiceError::Internal(format!("job {id} vanished"))),
            _ => {}
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
            _ = crate::service::stopped(&mut shutdown) => return Err(ServiceError::ShuttingDown),
        }
    }
}

/// The conditions to record: (trial name, env, body); env and body only in the simulator.
fn conditions(core: &Core) -> Vec<(String, Option<String>, Option<String>)> {
    let Some(world) = &core.sim else { return vec![("bootstrap-0".into(), None, None)] };
    let envs = if core.cfg.sim.bootstrap_envs.is_empty() {
        world.lock().map(|w| w.scene.bootstrap_env_names()).unwrap_or_default()
    } else {
        core.cfg.sim.bootstrap_envs.clone()
    };
    let bodies: Vec<String> = core.cfg.sim.bodies.keys().cloned().collect();
    let mut out = vec![];
    for e in &envs {
        for b in &bodies {
            out.push((format!("{e}-{b}"), Some(e.clone()), Some(b.clone())));
        }
    }
    out
}

/// Switches the simulated room and body.
fn set_condition(core: &Core, env: &Option<String>, body: &Option<String>) -> Result<(), ServiceError> {
    let Some(world) = &core.sim else { return Ok(()) };
    let mut w = world.lock().map_err(|_| ServiceError::Internal("sim world poisoned".into()))?;
    if let Some(e) = env {
        w.set_env(e).map_err(|e| ServiceError::Invalid(e.to_string()))?;
    }
    if let Some(b) = body {
        let state = core.cfg.sim.body_state(b).map_err(|e| ServiceError::Invalid(e.to_string()))?;
        w.sync();
        w.set_body(b, state);
    }
    Ok(())
}

/// Marks the start-up settled when [`ensure_model`] ends, however it ends.
struct SettleOnExit(Arc<Core>);

impl Drop for SettleOnExit {
    fn drop(&mut self) {
        self.0.first_start.settle();
    }
}

/// Makes sure a model is active (see the module docs). Returns the active model's name.
pub async fn ensure_model(core: Arc<Core>) -> Result<Option<String>, ServiceError> {
    let _settle = SettleOnExit(core.clone());
    let view = core.brain.view();
    if let Some(m) = view.model {
        crate::service::brain::models::note_active(&core.cfg.model.dir, &m, "at start: it was active");
        return Ok(Some(m));
    }
    // The configured model if it is intact, else the newest intact one (damaged checkpoints
    // were moved to quarantine when the brain opened).
    let configured = core.cfg.model.name.clone();
    if let Some(n) = configured.as_ref().filter(|n| !view.models.contains(n)) {
        tracing::warn!(
            "model.name = {n:?} is not an intact checkpoint in {}; using the newest one",
            core.cfg.model.dir.display()
        );
    }
    // Else the model last made active (a rollback or a promotion survives a restart), else
    // the newest intact one.
    let last_active = crate::service::brain::models::activations(&core.cfg.model.dir)
        .into_iter()
        .rev()
        .map(|a| a.model)
        .find(|m| view.models.contains(m));
    let pick = configured.filter(|n| view.models.contains(n)).or(last_active).or_else(|| view.models.last().cloned());
    if let Some(name) = pick {
        crate::service::brain::models::activate(
            &core,
            &name,
            "at start: the configured model, else the last active, else the newest",
        )
        .await?;
        estimate_p(&core).await;
        return Ok(Some(name));
    }
    if !core.cfg.model.train_on_start {
        tracing::warn!("no model is active and model.train_on_start is off: record trials and POST /api/v1/train");
        return Ok(None);
    }
    let seconds = core.cfg.model.bootstrap_trial_s;
    // A trial shorter than asked (the daemon stopped while recording it) is recorded again,
    // never trained on as it is; one whose recording was cut by a crash was already moved
    // aside when the store opened.
    let conds = conditions(&core);
    let min_s = 0.9 * seconds - 1.0 / core.cfg.service.collect_hz;
    for t in view.trials.iter().filter(|t| !t.recording && t.seconds < min_s && conds.iter().any(|c| c.0 == t.name)) {
        let why =
            format!("bootstrap trial {} holds {:.1} s of the {seconds} s asked; recording it again", t.name, t.seconds);
        tracing::warn!("{why}");
        let (name, reason) = (t.name.clone(), why.clone());
        core.brain.call(move |b| b.discard_trial(&name, &reason)).await??;
    }
    let view = core.brain.view();
    let recorded: Vec<String> = view.trials.iter().filter(|t| !t.recording).map(|t| t.name.clone()).collect();
    let todo: Vec<_> = conds.into_iter().filter(|(n, _, _)| !recorded.contains(n)).collect();
    let (env0, body0) = core
        .sim
        .as_ref()
        .map(|w| w.lock().map(|w| (w.env.env.clone(), w.body.clone())))
        .transpose()
        .ok()
        .flatten()
        .unzip();
    tracing::info!("no model yet: recording {} trial(s) of {seconds} s, then training", todo.len());
    let fast = core.sim.is_some() && core.cfg.vlm.kind == crate::vlm::VlmKind::Oracle;
    let now = Instant::now();
    *core.first_start.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(Progress {
        trials: todo.len(),
        done: 0,
        trial_s: seconds,
        fast,
        started: now,
        trial_started: now,
        epochs: core.cfg.model.bootstrap_epochs,
        epoch: 0,
        training_started: None,
    });
    let _running = Running(core.clone());
    for (k, (name, env, body)) in todo.iter().enumerate().filter(|_| fast) {
        tracing::info!("bootstrap trial {}/{}: {name} (simulated time, faster than real time)", k + 1, todo.len());
        core.first_start.update(|p| {
            p.done = k;
            p.trial_started = Instant::now();
        });
        let id = core.jobs.create(JobKind::Trial, format!("bootstrap trial {name}"));
        core.jobs.running(id, "recording in a simulated copy of the room");
        let samples = {
            let room = FastRoom::of(&core);
            let (name, env, body) = (name.clone(), env.clone(), body.clone());
            // A stop ends the recording at once: the blocking task checks the flag at every
            // step (the runtime's exit waits for blocking tasks; `docker stop` waits 10 s).
            let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
            let flag = stop.clone();
            let mut task =
                tokio::task::spawn_blocking(move || fast_trial(&room, &name, env, body, seconds, k as u64, &flag));
            let mut shutdown = core.shutdown.clone();
            let joined = tokio::select! {
                r = &mut task => r,
                _ = crate::service::stopped(&mut shutdown) => {
                    stop.store(true, std::sync::atomic::Ordering::Relaxed);
                    let _ = task.await;
                    core.jobs.failed(id, "shutting_down", "the daemon stopped while recording");
                    return Err(ServiceError::ShuttingDown);
                }
            };
            let r = joined.map_err(|e| ServiceError::Internal(format!("bootstrap trial task: {e}"))).and_then(|r| r);
            match r {
                Ok(s) => s,
                Err(e) => {
                    core.jobs.failed(id, e.code(), e.to_string());
                    return Err(e);
                }
            }
        };
        let mut labels = std::collections::BTreeMap::new();
        if let Some(e) = env {
            labels.insert("env".to_string(), e.clone());
        }
        if let Some(b) = body {
            labels.insert("body".to_string(), b.clone());
        }
        let spec = TrialSpec { name: name.clone(), labels, seconds, hz: core.cfg.service.collect_hz };
        let r = core
            .brain
            .call(move |b| -> Result<_, BrainError> {
                b.start_trial(&spec)?;
                for s in &samples {
                    // A failed write closes the trial; finishing it reports why.
                    if b.record_sample(s).is_err() {
                        break;
                    }
                }
                b.finish_trial()
            })
            .await
            .map_err(ServiceError::from)
            .and_then(|r| r.map_err(ServiceError::from));
        let info = match r {
            Ok(info) => info,
            Err(e) => {
                core.jobs.failed(id, e.code(), e.to_string());
                return Err(e);
            }
        };
        core.jobs.done(id, serde_json::to_value(&info).unwrap_or_default());
    }
    for (k, (name, env, body)) in todo.iter().enumerate().filter(|_| !fast) {
        set_condition(&core, env, body)?;
        tracing::info!("bootstrap trial {}/{}: {name}", k + 1, todo.len());
        core.first_start.update(|p| {
            p.done = k;
            p.trial_started = Instant::now();
        });
        let mut labels = std::collections::BTreeMap::new();
        if let Some(e) = env {
            labels.insert("env".to_string(), e.clone());
        }
        if let Some(b) = body {
            labels.insert("body".to_string(), b.clone());
        }
        let id = core.jobs.create(JobKind::Trial, format!("bootstrap trial {name}"));
        let spec = TrialSpec { name: name.clone(), labels, seconds, hz: core.cfg.service.collect_hz };
        // The arm may be busy with a request that arrived first: retry until it is free.
        loop {
            let job = MotionJob::Explore { id, seconds, trial: Some(spec.clone()), max_targets: None };
            match core.motion.submit_long(id, JobKind::Trial, seconds, job) {
                Ok(()) => break,
                Err(ServiceError::Busy(_)) => tokio::time::sleep(Duration::from_millis(200)).await,
                Err(e) => return Err(e),
            }
        }
        wait_job(&core, id).await?;
    }
    set_condition(&core, &env0, &body0)?;
    let name = core.cfg.model.bootstrap_name.clone();
    core.first_start.update(|p| {
        p.done = p.trials;
        p.training_started = Some(Instant::now());
    });
    let id = crate::service::brain::training::create_job(&core, format!("train {name} (bootstrap)"));
    let req = TrainRequest { name: name.clone(), trials: vec![], epochs: Some(core.cfg.model.bootstrap_epochs) };
    let progress_core = core.clone();
    let trained = crate::service::brain::training::run(&core, id, req, move |p| {
        progress_core.first_start.update(|f| {
            f.epoch = p.epoch;
            f.epochs = p.epochs;
        });
    })
    .await?;
    crate::service::brain::models::activate(&core, &trained.name, "first start: the bootstrap trained it").await?;
    tracing::info!("model {} trained on {} trial(s) and active", trained.name, trained.trials.len());
    // Nothing here reads the simulator's room to set p: p is found from what the camera
    // sees, as on a real arm.
    estimate_p(&core).await;
    Ok(Some(trained.name))
}

/// With no p stored for the active model, p is estimated from a short exploration: the
/// PB updater's evidence rule jumps to the trained p_k that explains the views best, and
/// the normal update goes on from there (`model.estimate_poses` poses; 0 skips it).
///
/// The exploration gives way to looks, whose views are evidence too. When a look took the
/// arm before the buffer held the poses, the estimate waits (bounded) for the looks to end
/// and explores the poses still missing, at most three times.
async fn estimate_p(core: &Arc<Core>) {
    let poses = core.cfg.model.estimate_poses;
    let view = core.brain.view();
    if poses == 0 || view.pb.source != "default" || view.pb.p.is_empty() {
        return;
    }
    tracing::info!("no p is stored for model {:?}: exploring {poses} poses to estimate it", view.model);
    for round in 0..3 {
        let pb = core.brain.view().pb;
        if pb.source.starts_with("evidence:") || pb.source == "reset" || pb.source == "restored" {
            tracing::info!("p was set meanwhile ({}); no estimate needed", pb.source);
            return;
        }
        let missing = poses.saturating_sub(pb.buffer_poses);
        if missing == 0 {
            break;
        }
        if round > 0 {
            tracing::info!("a look took the arm from the exploration; exploring {missing} more poses");
        }
        if !explore_for_estimate(core, missing).await {
            return;
        }
        // Wait for looks that took the arm, and for their samples to reach the buffer.
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        while core.motion.busy() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    match core.brain.call(|b| b.estimate_pb()).await {
        Ok(Ok(Some(j))) => {
            let n = core.brain.view().pb.buffer_poses;
            tracing::info!("p estimated from {n} poses: the p_k of trial {} ({:?})", j.trial, j.p);
            core.events.send(Event::PbJumped { trial: j.trial, p: j.p, loss: j.loss_after });
        }
        Ok(Ok(None)) => tracing::warn!("no samples from the exploration: p stays at {:?}", core.brain.view().pb.p),
        Ok(Err(e)) => tracing::warn!("estimating p: {e}"),
        Err(e) => tracing::warn!("estimating p: {e}"),
    }
}

/// Runs one yielding exploration of `poses` poses and waits for it. False when it could
/// not run at all.
async fn explore_for_estimate(core: &Arc<Core>, poses: usize) -> bool {
    let id = core.jobs.create(JobKind::Explore, format!("estimate p from {poses} poses"));
    let seconds = core.cfg.service.max_explore_s.min(10.0 * poses as f64);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    loop {
        let job = MotionJob::Explore { id, seconds, trial: None, max_targets: Some(poses) };
        match core.motion.submit_yielding(id, seconds, job) {
            Ok(()) => break,
            Err(ServiceError::Busy(_)) if tokio::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(200)).await
            }
            Err(e) => {
                tracing::warn!("could not explore to estimate p: {e}");
                core.jobs.failed(id, e.code(), e.to_string());
                return false;
            }
        }
    }
    if let Err(e) = wait_job(core, id).await {
        tracing::warn!("exploring to estimate p: {e}");
        return false;
    }
    true
}

/// What a first-start trial in a simulated copy of the room needs of the configuration:
/// the sections it reads, not the whole of it.
struct FastRoom {
    sim: crate::sim::SimConfig,
    oracle: crate::vlm::oracle::OracleConfig,
    limits: crate::arm::JointLimits,
    speed: u8,
    collect_hz: f64,
}

impl FastRoom {
    fn of(core: &Core) -> FastRoom {
        FastRoom {
            sim: core.cfg.sim.clone(),
            oracle: core.cfg.vlm.oracle.clone(),
            limits: core.cfg.arm.limits.clone(),
            speed: core.cfg.arm.speed,
            collect_hz: core.cfg.service.collect_hz,
        }
    }
}

/// Records one bootstrap trial of random motion in a simulated copy of the room on a
/// manual clock (the same physics, scene and oracle as the live simulator, but not tied
/// to the wall clock), so that a first start needs seconds, not minutes.
fn fast_trial(
    cfg: &FastRoom,
    name: &str,
    env: Option<String>,
    body: Option<String>,
    seconds: f64,
    k: u64,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<Vec<crate::service::brain::CollectedSample>, ServiceError> {
    let mut sim = cfg.sim.clone();
    if let Some(e) = env {
        sim.env = e;
    }
    if let Some(b) = body {
        sim.body = b;
    }
    sim.seed = sim.seed.wrapping_add(1000 + k);
    let clock = Arc::new(crate::sim::clock::ManualClock::new());
    let world = crate::sim::SimWorld::new(&sim, clock.clone()).map_err(|e| ServiceError::Internal(e.to_string()))?;
    let mut vlm = crate::vlm::oracle::OracleVlm::new(&world.scene, cfg.oracle.clone())
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
    let shared = world.shared();
    let collect = crate::collect::CollectConfig {
        seconds,
        hz: cfg.collect_hz,
        speed: cfg.speed,
        seed: sim.seed,
        ..Default::default()
    };
    let samples = crate::collect::collect_random_motion_until(&shared, &clock, &mut vlm, &cfg.limits, &collect, stop)
        .map_err(|e| match e {
        crate::collect::CollectError::Stopped => ServiceError::ShuttingDown,
        e => ServiceError::Internal(format!("bootstrap trial {name}: {e}")),
    })?;
    Ok(samples
        .into_iter()
        .map(|s| crate::service::brain::CollectedSample {
            t: s.t,
            u: s.u.map(f64::from),
            theta: [s.joints[0], s.joints[1], s.joints[2], s.joints[3]].map(f64::from),
            tau: s.tau.map(f64::from),
            v: s.v,
        })
        .collect())
}
