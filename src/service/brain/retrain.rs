//! Continual learning, guarded: when enough new live samples are kept (`service::brain::live`) —
//! or, with `when = "novel"`, enough since the room was noticed as new (`room.novel`) — a
//! candidate model is trained on every recorded trial and the live trials, beside the
//! active model, at low priority; it becomes active only if it passes the gate.
//!
//! **Policy** (`[retrain]`): at most one run at a time (and none while another training
//! runs), never while the arm is in use (no motion and no sample for `idle_s`), only at
//! `quiet_hours` when set, and only with `min_new_samples` samples taken since the last
//! run (`when = "samples"`, the default) or since the room was noticed as new (`novel`).
//! Counts start again at each start of the daemon. With
//! `explore_s` > 0 a room noticed as new is first explored for that long (once per
//! novelty, when idle and quiet), so that the candidate sees more than the looks showed.
//! `POST /api/v1/models/retrain` starts a run at once (arm idle or not: training never
//! moves the arm).
//!
//! **Gate** ([`decide`]): the candidate is measured beside the active model on samples
//! neither was trained on — every live trial's last `holdout_fraction` in time, and every
//! recorded trial's last `spnpb.train.val_fraction` (the early-stopping split) — by the
//! ranking error of its predicted views (`spnpb::gate`: for each sample, the share of the
//! others' predictions more like its view than its own; 0 best, 0.5 chance), each model
//! at the PB value that fits the set best (the active model: its trained p_k and its
//! online p; the candidate: its p_k). It is promoted only if
//! 1. at least `min_holdout` live samples were held out;
//! 2. on them its ranking error is at least `margin` below the active model's;
//! 3. on the recorded trials it is at most `tolerance` higher;
//! 4. its skill on the live samples (0.5 − ranking error) is at least `skill_ratio` of its
//!    skill on the recorded ones: data whose views do not follow from the joints (a
//!    corrupted store, a covered camera) cannot be learnt, only averaged, and an average
//!    ranks at chance — which can still beat an active model that is confidently wrong.
//!
//! A promoted candidate's checkpoint moves into place (`<name>.candidate` →
//! `<name>.safetensors`, one rename) and is activated through `models::activate` (the
//! activations record says why, with the figures); p is set to the candidate's p_k that
//! explains the newest live trial's held-out part best (`room_now`). A rejected one is deleted. Either way its card (`<name>.model.json`) keeps the
//! figures, the decision and why, and an event says so (`model.promoted`,
//! `model.rejected`). Of the promoted models, the newest `keep_versions` keep their
//! checkpoints (never the active one or the one a rollback would go to); older ones are
//! retired (checkpoint deleted, card kept).

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::time::Instant;
use utoipa::ToSchema;

use crate::service::brain::{CandidateRequest, GateFigures, PbReset};
use crate::service::events::Event;
use crate::service::jobs::JobKind;
use crate::service::{Core, ServiceError};

/// What sets a retraining off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RetrainWhen {
    /// `min_new_samples` taken since the room was noticed as new (`room.novel`).
    Novel,
    /// `min_new_samples` taken since the last run, new room or not (the gate decides).
    Samples,
}

/// `[retrain]`: continual learning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrainConfig {
    /// Retrain in the background at all. Default true (the gate keeps a worse model out).
    pub enabled: bool,
    /// What sets a run off. Default `samples`: the room sensor's novelty (a mean NLL) is
    /// too blunt to notice every new room (`gaze eval drift` in docs/results.md), and the
    /// gate keeps what does not help out.
    pub when: RetrainWhen,
    /// Samples taken since then that a run needs. Default 200 (a live trial's 80 % of
    /// them train its p_k; 40 are held out for the gate).
    pub min_new_samples: u64,
    /// Seconds without motion and samples before the arm counts as not in use. Default 600.
    pub idle_s: f64,
    /// Local times at which runs may start, `"HH:MM-HH:MM"`; empty (the default): any time.
    pub quiet_hours: Vec<String>,
    /// Seconds of exploration when the room is noticed as new (once per novelty, idle and
    /// quiet). Default 0: off — the arm moves by itself only when asked.
    pub explore_s: f64,
    /// Share of every live trial, its last samples, held out for the gate. Default 0.2.
    pub holdout_fraction: f64,
    /// Live trials with fewer samples are left out. Default 40.
    pub min_trial_samples: usize,
    /// Held-out live samples the gate needs. Default 30.
    pub min_holdout: usize,
    /// How much lower the candidate's held-out live ranking error must be (`spnpb::gate`;
    /// 0 best, 0.5 chance). Default 0.05.
    pub margin: f64,
    /// How many standard errors of the paired difference (active − candidate, over the
    /// held-out live samples ranked) the gain must also reach. Default 2: with the few
    /// dozen samples a room yields, a gain over the margin alone happens by chance.
    pub significance: f64,
    /// How much higher its recorded trials' held-out ranking error may be. Default 0.03.
    pub tolerance: f64,
    /// Share of its skill on the recorded trials (0.5 − ranking error) it must show on the
    /// live samples. Default 0.5.
    pub skill_ratio: f64,
    /// Promoted models that keep their checkpoints (besides the active one and the one a
    /// rollback goes to). Default 5.
    pub keep_versions: usize,
    /// Most epochs of a run; `spnpb.train.max_epochs` when unset.
    pub epochs: Option<u32>,
    /// Torch threads of a run. Default 1 (the rest of the CPU stays with the looks).
    pub threads: i32,
}

impl Default for RetrainConfig {
    fn default() -> Self {
        RetrainConfig {
            enabled: true,
            when: RetrainWhen::Samples,
            min_new_samples: 200,
            idle_s: 600.0,
            quiet_hours: vec![],
            explore_s: 0.0,
            holdout_fraction: 0.2,
            min_trial_samples: 40,
            min_holdout: 30,
            margin: 0.05,
            significance: 2.0,
            tolerance: 0.03,
            skill_ratio: 0.5,
            keep_versions: 5,
            epochs: None,
            threads: 1,
        }
    }
}

impl RetrainConfig {
    pub fn validate(&self) -> Result<(), String> {
        crate::service::views::PrivacyHours::parse(&self.quiet_hours)
            .map_err(|e| format!("retrain.quiet_hours: {e}"))?;
        let share = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(format!("retrain.{name} {v} must be within {lo}–{hi}"))
            }
        };
        share("idle_s", self.idle_s, 0.0, 86_400.0)?;
        share("explore_s", self.explore_s, 0.0, 3600.0)?;
        share("holdout_fraction", self.holdout_fraction, 0.05, 0.5)?;
        share("margin", self.margin, 0.0, 0.5)?;
        share("significance", self.significance, 0.0, 10.0)?;
        share("tolerance", self.tolerance, 0.0, 0.5)?;
        share("skill_ratio", self.skill_ratio, 0.0, 1.0)?;
        if !(1..=1_000_000).contains(&self.min_new_samples) {
            return Err(format!("retrain.min_new_samples {} must be within 1–1000000", self.min_new_samples));
        }
        if !(2..=100_000).contains(&self.min_trial_samples) || !(1..=100_000).contains(&self.min_holdout) {
            return Err("retrain.min_trial_samples (≥ 2) and retrain.min_holdout (≥ 1) must be at most 100000".into());
        }
        if self.epochs.is_some_and(|e| !(1..=10_000).contains(&e)) {
            return Err("retrain.epochs must be within 1–10000".into());
        }
        if !(1..=64).contains(&self.threads) {
            return Err(format!("retrain.threads {} must be within 1–64", self.threads));
        }
        if self.keep_versions > 1000 {
            return Err("retrain.keep_versions must be at most 1000".into());
        }
        Ok(())
    }
}

/// A run's decision, kept in the candidate's card.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RetrainRecord {
    /// What set the run off.
    pub reason: String,
    pub figures: GateFigures,
    pub promoted: bool,
    /// Why, in words (the failed conditions of a rejection).
    pub decision: Vec<String>,
    /// Unix seconds.
    pub decided_at: f64,
    /// Set when its checkpoint was deleted for `retrain.keep_versions` (Unix seconds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retired_at: Option<f64>,
}

/// The gate: whether `f` promotes the candidate, and why (each condition, met or not).
pub fn decide(f: &GateFigures, cfg: &RetrainConfig) -> (bool, Vec<String>) {
    let (la, lc, ra, rc) = (&f.live_active, &f.live_candidate, &f.recorded_active, &f.recorded_candidate);
    let mut ok = true;
    let mut why = Vec::new();
    let mut check = |pass: bool, text: String| {
        ok &= pass;
        why.push(format!("{} {text}", if pass { "✓" } else { "✗" }));
    };
    check(
        lc.samples >= cfg.min_holdout,
        format!("{} held-out live samples (at least {} needed)", lc.samples, cfg.min_holdout),
    );
    // The gain must clear the margin and stand out of the held-out samples' noise: a few
    // dozen ranked samples give a gain of 0.05 by chance alone in an unchanged room.
    let gain = la.rank_error - lc.rank_error;
    let noise = f.live_gain_se.map(|se| cfg.significance * se);
    check(
        gain >= cfg.margin && noise.is_none_or(|n| gain >= n),
        match noise {
            Some(n) => format!(
                "held-out live ranking error {:.3} against the active model's {:.3} (at least {:.2} lower needed, \
                 and {:.1} standard errors of the paired difference: {:.3})",
                lc.rank_error, la.rank_error, cfg.margin, cfg.significance, n
            ),
            None => format!(
                "held-out live ranking error {:.3} against the active model's {:.3} (at least {:.2} lower needed)",
                lc.rank_error, la.rank_error, cfg.margin
            ),
        },
    );
    check(
        ra.samples == 0 || rc.rank_error <= ra.rank_error + cfg.tolerance,
        format!(
            "recorded trials' held-out ranking error {:.3} against {:.3} (at most {:.2} higher allowed)",
            rc.rank_error, ra.rank_error, cfg.tolerance
        ),
    );
    let (skill_live, skill_rec) = (0.5 - lc.rank_error, 0.5 - rc.rank_error);
    check(
        skill_live >= cfg.skill_ratio * skill_rec.max(0.0),
        format!(
            "better than chance by {:.3} on the live samples, {:.3} on its recorded ones (at least {:.0} % of it needed)",
            skill_live,
            skill_rec,
            100.0 * cfg.skill_ratio
        ),
    );
    (ok, why)
}

/// What `GET /models` says about retraining.
#[derive(Debug, Clone, PartialEq, Default, Serialize, ToSchema)]
pub struct RetrainStatus {
    pub enabled: bool,
    pub running: bool,
    /// The room was noticed as new and no run has followed yet.
    pub novel_pending: bool,
    /// Samples taken since what counts for the next run (see `retrain.when`).
    pub new_samples: u64,
    pub min_new_samples: u64,
    /// Why no run starts now, when one would otherwise be due.
    pub waiting_for: Option<String>,
    /// The last run's decision (this start).
    pub last: Option<RetrainRecord>,
    pub last_error: Option<String>,
}

#[derive(Debug, Default)]
struct State {
    running: bool,
    /// Samples counter (`metrics.samples`) when the room was noticed as new.
    novel_at: Option<u64>,
    /// An exploration was made for this novelty.
    explored: bool,
    /// Samples counter at the end of the last run.
    last_run_at: u64,
    waiting_for: Option<String>,
    last: Option<RetrainRecord>,
    last_error: Option<String>,
}

/// The retraining policy's state.
#[derive(Debug, Default)]
pub struct Retrainer {
    state: Mutex<State>,
}

impl Retrainer {
    pub fn status(&self, core: &Core) -> RetrainStatus {
        let s = self.state.lock().expect("retrain state");
        let now = core.metrics.samples.load(Ordering::Relaxed);
        RetrainStatus {
            enabled: core.cfg.retrain.enabled,
            running: s.running,
            novel_pending: s.novel_at.is_some(),
            new_samples: now.saturating_sub(since(&s, core.cfg.retrain.when)),
            min_new_samples: core.cfg.retrain.min_new_samples,
            waiting_for: if s.running { None } else { s.waiting_for.clone() },
            last: s.last.clone(),
            last_error: s.last_error.clone(),
        }
    }
}

fn since(s: &State, when: RetrainWhen) -> u64 {
    match when {
        RetrainWhen::Novel => s.novel_at.map_or(u64::MAX, |n| n.max(s.last_run_at)),
        RetrainWhen::Samples => s.last_run_at,
    }
}

/// How often the policy looks.
const TICK: Duration = Duration::from_secs(5);

/// The policy: watches `room.novel`, the arm's use and the clock, and starts runs.
pub async fn run_policy(core: Arc<Core>) {
    let cfg = core.cfg.retrain.clone();
    let quiet = crate::service::views::PrivacyHours::parse(&cfg.quiet_hours).unwrap_or_default();
    let mut events = core.events.subscribe();
    let mut shutdown = core.shutdown.clone();
    let mut last_active = Instant::now();
    let mut last_samples = core.metrics.samples.load(Ordering::Relaxed);
    let mut tick = tokio::time::interval(TICK);
    loop {
        tokio::select! {
            _ = crate::service::stopped(&mut shutdown) => return,
            e = events.recv() => {
                match e {
                    Ok(Event::RoomNovel { .. }) => {
                        core.live.new_period();
                        let mut s = core.retrain.state.lock().expect("retrain state");
                        if s.novel_at.is_none() {
                            s.novel_at = Some(core.metrics.samples.load(Ordering::Relaxed));
                            s.explored = false;
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                    _ => {}
                }
                continue;
            }
            _ = tick.tick() => {}
        }
        if !cfg.enabled {
            continue;
        }
        let samples = core.metrics.samples.load(Ordering::Relaxed);
        if core.motion.busy() || samples != last_samples {
            last_active = Instant::now();
            last_samples = samples;
        }
        let wait = |why: String| core.retrain.state.lock().expect("retrain state").waiting_for = Some(why);
        let due = {
            let s = core.retrain.state.lock().expect("retrain state");
            let from = since(&s, cfg.when);
            match cfg.when {
                RetrainWhen::Novel if s.novel_at.is_none() => None,
                _ => Some((samples.saturating_sub(from), s.novel_at.is_some() && !s.explored, s.running)),
            }
        };
        let Some((new, explore, running)) = due else {
            core.retrain.state.lock().expect("retrain state").waiting_for = None;
            continue;
        };
        if running {
            continue;
        }
        if !core.live.keeping() {
            wait("live data is not kept (POST /api/v1/live)".into());
            continue;
        }
        let exploring = explore && cfg.explore_s > 0.0;
        if !exploring && new < cfg.min_new_samples {
            wait(format!("{new} of {} new samples", cfg.min_new_samples));
            continue;
        }
        let idle_for = last_active.elapsed().as_secs_f64();
        if idle_for < cfg.idle_s {
            wait(format!("the arm was in use {idle_for:.0} s ago (retrain.idle_s {})", cfg.idle_s));
            continue;
        }
        if !quiet.is_empty() && !quiet.contains(crate::service::views::local_time().0) {
            wait("outside retrain.quiet_hours".into());
            continue;
        }
        if core.brain.is_training() || core.privacy.is_on() {
            wait("a training run or privacy mode".into());
            continue;
        }
        if exploring {
            core.retrain.state.lock().expect("retrain state").explored = true;
            explore_new_room(&core, cfg.explore_s).await;
            last_active = Instant::now();
            continue;
        }
        if new < cfg.min_new_samples {
            wait(format!("{new} of {} new samples", cfg.min_new_samples));
            continue;
        }
        let reason = match cfg.when {
            RetrainWhen::Novel => format!("the room was noticed as new; {new} samples since"),
            RetrainWhen::Samples => format!("{new} samples since the last run"),
        };
        let _ = retrain(&core, reason).await;
        last_active = Instant::now();
    }
}

/// A short exploration of a room noticed as new (yields to looks).
async fn explore_new_room(core: &Arc<Core>, seconds: f64) {
    let id = core.jobs.create(JobKind::Explore, format!("explore the new room for {seconds} s"));
    let job = crate::service::motion::MotionJob::Explore { id, seconds, trial: None, max_targets: None };
    if let Err(e) = core.motion.submit_yielding(id, seconds, job) {
        tracing::info!("retraining: could not explore the new room: {e}");
        core.jobs.failed(id, e.code(), e.to_string());
        return;
    }
    tracing::info!("retraining: exploring the new room for {seconds} s");
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        if core.jobs.get(id).is_none_or(|j| j.status.finished()) {
            return;
        }
    }
}

fn candidate_name(core: &Core) -> String {
    let t = crate::service::jobs::unix_now() as i64;
    let known = core.brain.view().models;
    let cards = crate::service::brain::models::cards(&core.cfg.model.dir);
    let base = format!("retrained-{t}");
    let taken = |n: &str| known.iter().any(|k| k == n) || cards.iter().any(|c| c.name == n);
    (0..).map(|k| if k == 0 { base.clone() } else { format!("{base}-{k}") }).find(|n| !taken(n)).expect("a free name")
}

/// Starts a run in the background (`POST /models/retrain`); returns its job id.
pub fn start(core: &Arc<Core>, reason: String) -> Result<u64, ServiceError> {
    {
        let mut s = core.retrain.state.lock().expect("retrain state");
        if s.running || core.brain.is_training() {
            return Err(ServiceError::Busy("a model is being trained already; follow its job".into()));
        }
        s.running = true;
    }
    let id = core.jobs.create(JobKind::Train, "retrain (guarded)".to_string());
    let core2 = core.clone();
    tokio::spawn(async move {
        let _ = run_job(&core2, id, reason).await;
    });
    Ok(id)
}

/// Runs one guarded retraining to its end.
pub async fn retrain(core: &Arc<Core>, reason: String) -> Result<RetrainRecord, ServiceError> {
    {
        let mut s = core.retrain.state.lock().expect("retrain state");
        if s.running {
            return Err(ServiceError::Busy("a retraining runs already".into()));
        }
        s.running = true;
    }
    let id = core.jobs.create(JobKind::Train, "retrain (guarded)".to_string());
    run_job(core, id, reason).await
}

async fn run_job(core: &Arc<Core>, id: u64, reason: String) -> Result<RetrainRecord, ServiceError> {
    let r = run_inner(core, id, &reason).await;
    let mut s = core.retrain.state.lock().expect("retrain state");
    s.running = false;
    s.waiting_for = None;
    s.novel_at = None;
    s.last_run_at = core.metrics.samples.load(Ordering::Relaxed);
    match &r {
        Ok(rec) => {
            s.last = Some(rec.clone());
            s.last_error = None;
        }
        Err(e) => {
            s.last_error = Some(e.to_string());
            core.jobs.failed(id, e.code(), e.to_string());
        }
    }
    r
}

async fn run_inner(core: &Arc<Core>, id: u64, reason: &str) -> Result<RetrainRecord, ServiceError> {
    let cfg = &core.cfg.retrain;
    let name = candidate_name(core);
    core.jobs.running(id, format!("training candidate {name}"));
    core.events.send(Event::RetrainStarted { job: id, model: name.clone(), reason: reason.to_string() });
    tracing::info!("retraining: candidate {name} ({reason})");
    // Every sample counted so far is in the store the candidate reads.
    core.live.flush(core.timing, Duration::from_secs(5)).await;
    let req = CandidateRequest {
        name: name.clone(),
        live_dir: crate::service::brain::live::live_dir(&core.cfg),
        holdout_fraction: cfg.holdout_fraction,
        min_trial_samples: cfg.min_trial_samples,
        epochs: cfg.epochs,
        threads: cfg.threads,
    };
    let progress_core = core.clone();
    let model = name.clone();
    let out = core
        .brain
        .train_candidate(req, move |p| {
            if p.epoch == 1 || p.epoch % 25 == 0 {
                tracing::info!("retraining {model}: epoch {}/{}, loss {:.4}", p.epoch, p.epochs, p.loss);
            }
            progress_core.report_training(id, &model, p);
            if progress_core.jobs.cancel_requested(id) {
                std::ops::ControlFlow::Break(())
            } else {
                std::ops::ControlFlow::Continue(())
            }
        })
        .await;
    let out = match out {
        Ok(Ok(o)) => o,
        Ok(Err(e)) => {
            let e = ServiceError::from(e);
            tracing::info!("retraining: no candidate: {e}");
            core.events.send(Event::TrainingFailed { job: id, model: name, message: e.to_string() });
            return Err(e);
        }
        Err(e) => return Err(ServiceError::from(e)),
    };
    let (promote, decision) = decide(&out.gate, cfg);
    let mut record = RetrainRecord {
        reason: reason.to_string(),
        figures: out.gate.clone(),
        promoted: false,
        decision,
        decided_at: crate::service::jobs::unix_now(),
        retired_at: None,
    };
    let dir = &core.cfg.model.dir;
    let card = |rec: &RetrainRecord| crate::service::brain::models::ModelCard {
        name: name.clone(),
        trained_at: crate::service::jobs::unix_now(),
        trials: out.train.trials.clone(),
        final_loss: out.train.final_loss,
        duration_s: out.train.duration_s,
        retrain: Some(rec.clone()),
    };
    let replaced = out.gate.active.clone();
    if promote {
        record.promoted = true;
        // The card first: a crash after the rename leaves a model whose card says why.
        crate::service::brain::models::save_card(dir, &card(&record));
        let n = name.clone();
        core.brain.call(move |b| b.adopt_candidate(&n)).await??;
        let why = format!(
            "retrained ({reason}): held-out live ranking error {:.3} against {:.3}",
            out.gate.live_candidate.rank_error, out.gate.live_active.rank_error
        );
        crate::service::brain::models::activate(core, &name, &why).await?;
        // The room now: the p_k that explains the newest live trial's held-out part best.
        if let Some(newest) = out.gate.room_now.clone() {
            let r = core.brain.call(move |b| b.reset_pb(&PbReset::Trial(newest))).await?;
            if let Err(e) = r {
                tracing::warn!("retraining: p stays where activation put it: {e}");
            }
        }
        tracing::info!("retraining: {name} promoted; {}", record.decision.join("; "));
        core.events.send(Event::ModelPromoted {
            job: id,
            model: name.clone(),
            replaced,
            figures: Box::new(out.gate.clone()),
        });
        retire_old(core).await;
    } else {
        let n = name.clone();
        if let Err(e) = core.brain.call(move |b| b.delete_model(&n)).await? {
            tracing::warn!("retraining: the rejected candidate {name} stays on disk: {e}");
        }
        crate::service::brain::models::save_card(dir, &card(&record));
        tracing::info!("retraining: {name} rejected; {}", record.decision.join("; "));
        core.events.send(Event::CandidateRejected {
            job: id,
            model: name.clone(),
            reasons: record.decision.iter().filter(|d| d.starts_with('✗')).cloned().collect(),
            figures: Box::new(out.gate.clone()),
        });
    }
    core.jobs.done(id, serde_json::to_value(&record).unwrap_or_default());
    Ok(record)
}

/// Deletes the checkpoints of promoted models beyond `retrain.keep_versions` (oldest
/// first; never the active one or the one a rollback goes to); their cards say so.
async fn retire_old(core: &Arc<Core>) {
    let dir = &core.cfg.model.dir;
    let v = core.brain.view();
    let keep_back = crate::service::brain::models::previous(dir, v.model.as_deref(), &v.models);
    let mut promoted: Vec<crate::service::brain::models::ModelCard> = crate::service::brain::models::cards(dir)
        .into_iter()
        .filter(|c| c.retrain.as_ref().is_some_and(|r| r.promoted && r.retired_at.is_none()))
        .filter(|c| v.models.contains(&c.name))
        .filter(|c| Some(&c.name) != v.model.as_ref() && Some(&c.name) != keep_back.as_ref())
        .collect();
    promoted.sort_by(|a, b| b.trained_at.total_cmp(&a.trained_at));
    for mut c in promoted.into_iter().skip(core.cfg.retrain.keep_versions) {
        let n = c.name.clone();
        match core.brain.call(move |b| b.delete_model(&n)).await {
            Ok(Ok(())) => {
                if let Some(r) = c.retrain.as_mut() {
                    r.retired_at = Some(crate::service::jobs::unix_now());
                }
                crate::service::brain::models::save_card(dir, &c);
                tracing::info!("retraining: retired {} (retrain.keep_versions)", c.name);
            }
            Ok(Err(e)) => tracing::warn!("retraining: cannot retire {}: {e}", c.name),
            Err(e) => tracing::warn!("retraining: cannot retire {}: {e}", c.name),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::brain::HeldOutFit;

    fn figures(la: f64, lc: f64, ra: f64, rc: f64, n: usize) -> GateFigures {
        let f = |rank_error, samples| HeldOutFit { rank_error, mse: 0.04, explained: 0.0, samples };
        GateFigures {
            active: "a".into(),
            live_active: f(la, n),
            live_candidate: f(lc, n),
            recorded_active: f(ra, 100),
            recorded_candidate: f(rc, 100),
            live_trials: vec!["live-1".into()],
            live_trained: 4 * n,
            room_now: Some("live-1".into()),
            live_gain_se: None,
        }
    }

    #[test]
    fn the_gate_promotes_only_a_clear_gain_that_costs_nothing_and_shows_skill() {
        let cfg = RetrainConfig::default();
        // A new room learnt: ranking error 0.40 → 0.20, recorded unchanged.
        let (ok, why) = decide(&figures(0.40, 0.20, 0.15, 0.16, 40), &cfg);
        assert!(ok, "{why:?}");
        assert!(why.iter().all(|w| w.starts_with('✓')), "{why:?}");
        // Only 0.02 better: rejected by the margin.
        let (ok, why) = decide(&figures(0.22, 0.20, 0.15, 0.15, 40), &cfg);
        assert!(!ok && why[1].starts_with('✗'), "{why:?}");
        // The recorded trials 0.05 worse: rejected.
        let (ok, why) = decide(&figures(0.40, 0.20, 0.15, 0.20, 40), &cfg);
        assert!(!ok && why[2].starts_with('✗'), "{why:?}");
        // Better than a confidently wrong active model, but at chance itself (corrupted data).
        let (ok, why) = decide(&figures(0.60, 0.48, 0.15, 0.15, 40), &cfg);
        assert!(!ok && why[3].starts_with('✗'), "{why:?}");
        // Too few held-out samples.
        let (ok, why) = decide(&figures(0.40, 0.20, 0.15, 0.15, 10), &cfg);
        assert!(!ok && why[0].starts_with('✗'), "{why:?}");
        // A gain over the margin that the held-out samples' noise explains: rejected (the
        // unchanged room of a CI run: 0.252 → 0.199 on 15 ranked samples).
        let noisy = GateFigures { live_gain_se: Some(0.045), ..figures(0.252, 0.199, 0.28, 0.27, 45) };
        let (ok, why) = decide(&noisy, &cfg);
        assert!(!ok && why[1].starts_with('✗') && why[1].contains("standard errors"), "{why:?}");
        let clear = GateFigures { live_gain_se: Some(0.03), ..figures(0.367, 0.158, 0.27, 0.21, 155) };
        let (ok, why) = decide(&clear, &cfg);
        assert!(ok, "{why:?}");
        // NaN figures (nothing measured) never promote.
        let (ok, _) = decide(&figures(f64::NAN, f64::NAN, 0.15, 0.15, 40), &cfg);
        assert!(!ok);
    }

    #[test]
    fn the_config_is_checked() {
        assert!(RetrainConfig::default().validate().is_ok());
        let bad = [
            RetrainConfig { quiet_hours: vec!["25:00-01:00".into()], ..Default::default() },
            RetrainConfig { margin: -0.1, ..Default::default() },
            RetrainConfig { holdout_fraction: 0.9, ..Default::default() },
            RetrainConfig { min_new_samples: 0, ..Default::default() },
            RetrainConfig { threads: 0, ..Default::default() },
        ];
        for c in bad {
            assert!(c.validate().is_err(), "{c:?}");
        }
    }
}
